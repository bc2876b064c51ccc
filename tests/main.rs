//! All integration tests in one binary (one link, shared helpers).
#![allow(clippy::unwrap_used, clippy::expect_used)]

mod accuracy;
mod alarm;
mod cli;
mod common;
mod core_fit;
mod export;
mod families;
mod file_safety;
mod fob;
mod gui;
mod igtl;
mod io;
mod ndi;
mod plus;
mod record;
mod report;
mod rig;
mod robust;
mod sim;
mod streaming;
mod streams;
mod temporal;
mod wizard;
