//! Setup JSON: the two fixed transforms of the rig.

use crate::core::hybrid::Setup;
use crate::io::FormatError;
use std::path::Path;

pub fn read_setup(_path: &Path) -> Result<Setup, FormatError> {
    todo!("io::setup::read_setup")
}

/// Write atomically.
pub fn write_setup(_path: &Path, _setup: &Setup) -> std::io::Result<()> {
    todo!("io::setup::write_setup")
}
