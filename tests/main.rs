//! All integration tests in one binary (one link, shared helpers).
#![allow(clippy::unwrap_used, clippy::expect_used)]

mod accuracy;
mod cli;
mod common;
mod core_fit;
mod families;
mod file_safety;
mod fob;
mod gui;
mod igtl;
mod io;
mod ndi;
mod plus;
mod record;
mod robust;
mod sim;
mod streaming;
mod streams;
mod temporal;
mod wizard;
