//! All integration tests in one binary (one link, shared helpers).

mod cli;
mod common;
mod fob;
mod igtl;
mod io;
mod ndi;
mod plus;
mod temporal;
