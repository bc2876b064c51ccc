//! All integration tests in one binary (one link, shared helpers).

mod cli;
mod common;
mod igtl;
mod io;
