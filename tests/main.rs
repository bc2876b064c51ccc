//! All integration tests in one binary (one link, shared helpers).

mod cli;
mod common;
mod fob;
mod io;
mod temporal;
mod igtl;
mod io;
mod ndi;
mod sim;
mod core_fit;
mod record;
mod temporal;
mod plus;
mod igtl;
mod io;
