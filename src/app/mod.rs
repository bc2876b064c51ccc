//! The calibration workflow and its faces: the UI-agnostic [`wizard`] state
//! machine, the [`session`] that wires it to live device streams, the
//! [`headless`] driver used by `emcal run --headless`, the HTML
//! [`report`], and (feature `gui`)
//! the egui face in [`gui`], the only module that imports GUI crates.

pub mod headless;
pub mod report;
pub mod session;
pub mod wizard;

#[cfg(feature = "gui")]
pub mod gui;
