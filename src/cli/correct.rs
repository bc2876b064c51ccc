//! `emcal correct`.

#[derive(Debug, clap::Args)]
pub struct CorrectArgs {}

pub fn run(_args: CorrectArgs) -> anyhow::Result<()> {
    anyhow::bail!("emcal correct is not implemented yet")
}
