//! Flock of Birds codec: commands and phasing-bit framed data records
//! (POSITION/QUATERNION), 14-bit unpacking and scaling. Bytes in, records out; no I/O.
