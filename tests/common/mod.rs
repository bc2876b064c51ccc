//! Helpers shared by the integration tests.
#![allow(dead_code)]

use std::path::PathBuf;

/// Path of the built `emcal` binary.
pub fn emcal_bin() -> PathBuf {
    PathBuf::from(env!("CARGO_BIN_EXE_emcal"))
}
