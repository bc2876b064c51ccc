//! NDI Combined API codec: command framing and reply parsing (CRC-16,
//! ERROR replies, TX and BX tracking replies). Bytes in, messages out; no I/O.
