//! Ascension Flock of Birds family trackers (miniBIRD, Flock of Birds) over a
//! serial port: transport on top of the I/O-free [`codec`].

pub mod codec;
