//! `emcal record`.

#[derive(Debug, clap::Args)]
pub struct RecordArgs {}

pub fn run(_args: RecordArgs) -> anyhow::Result<()> {
    anyhow::bail!("emcal record is not implemented yet")
}
