//! OpenIGTLink: a client that receives transforms from a PLUS server as a
//! tracker, and a server that streams corrected poses to 3D Slicer, both on
//! top of the I/O-free [`codec`].

pub mod client;
pub mod codec;
pub mod server;

pub use client::{IgtlClock, IgtlOptions, IgtlTracker};
pub use server::{CorrectedPose, IgtlServer, ServerOptions, VersionPolicy};

/// Whether a socket read error only means "no data yet" (timeout, would
/// block, interrupted), as opposed to a broken connection.
pub fn is_quiet_read_error(e: &std::io::Error) -> bool {
    matches!(
        e.kind(),
        std::io::ErrorKind::WouldBlock | std::io::ErrorKind::TimedOut | std::io::ErrorKind::Interrupted
    )
}
