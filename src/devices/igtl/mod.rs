//! OpenIGTLink: a client that receives transforms from a PLUS server as a
//! tracker, and a server that streams corrected poses to 3D Slicer, both on
//! top of the I/O-free [`codec`].

pub mod client;
pub mod codec;
pub mod server;

pub use client::{IgtlClock, IgtlOptions, IgtlTracker};
pub use server::{CorrectedPose, IgtlServer, ServerOptions, VersionPolicy};
