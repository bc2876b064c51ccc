//! emcal: electromagnetic tracker distortion calibration with a
//! magneto-optic hybrid tracker (Nakada et al. 2004, see `docs/METHOD.md`).
//!
//! Layers, arrows pointing down (see README "Architecture"):
//! - [`app`]: the calibration wizard (UI-agnostic state machine) and its faces
//!   (headless, and the egui GUI behind the `gui` feature);
//! - [`cli`]: the command-line face (`emcal <subcommand>`);
//! - [`devices`]: trackers producing timestamped [`core::sample::Sample`]s
//!   (simulator, replay, NDI, Flock of Birds, OpenIGTLink);
//! - [`io`]: file formats (recording CSV, setup/model/report JSON, pose CSV, PLUS);
//! - [`core`]: pure numerics and data types, no I/O.
#![cfg_attr(test, allow(clippy::unwrap_used, clippy::expect_used))]

pub mod app;
pub mod cli;
pub mod core;
pub mod devices;
pub mod io;
