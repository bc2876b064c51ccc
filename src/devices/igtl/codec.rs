//! OpenIGTLink codec: 58-byte header (v1/v2/v3), CRC-64, TRANSFORM, STATUS,
//! TDATA bodies and v3 metadata. Bytes in, messages out; no I/O.
