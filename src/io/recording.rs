//! Recording CSV (`device,tool,t,valid,x,y,z,qw,qx,qy,qz`): read with file/line errors, write, and append sample by sample.

use crate::core::sample::{Recording, Sample};
use crate::io::FormatError;
use std::path::Path;

/// The header line of a recording CSV.
pub const HEADER: &str = "device,tool,t,valid,x,y,z,qw,qx,qy,qz";

/// Read a whole recording CSV (comments `#`, blank lines allowed).
pub fn read_recording(_path: &Path) -> Result<Recording, FormatError> {
    todo!("io::recording::read_recording")
}

/// Write a whole recording atomically.
pub fn write_recording(_path: &Path, _recording: &Recording) -> std::io::Result<()> {
    todo!("io::recording::write_recording")
}

/// Appends samples to a recording file as they arrive (flushed on every
/// `append`), so a crash or an unplugged device loses nothing received.
pub struct RecordingWriter {
    _private: (),
}

impl RecordingWriter {
    /// Create (truncate) `path` and write the header.
    pub fn create(_path: &Path) -> std::io::Result<Self> {
        todo!("io::recording::RecordingWriter::create")
    }
    /// Append and flush.
    pub fn append(&mut self, _samples: &[Sample]) -> std::io::Result<()> {
        todo!("io::recording::RecordingWriter::append")
    }
}
