//! `emcal plus import|export`: PLUS sequence files <-> recordings.

#[derive(Debug, clap::Subcommand)]
pub enum PlusCommand {}

pub fn run(c: PlusCommand) -> anyhow::Result<()> {
    match c {}
}
