//! All integration tests in one binary (one link, shared helpers).

mod common;
mod fob;
mod plus;
