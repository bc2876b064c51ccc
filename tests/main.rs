//! All integration tests in one binary (one link, shared helpers).

mod cli;
mod common;
mod io;
mod temporal;
mod igtl;
mod ndi;
mod record;
