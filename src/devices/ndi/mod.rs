//! NDI Combined API trackers (Polaris, Aurora, Vega) over a serial port:
//! transport, initialisation and tracking on top of the I/O-free [`codec`].

pub mod codec;
