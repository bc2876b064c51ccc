//! `emcal fit`.

#[derive(Debug, clap::Args)]
pub struct FitArgs {}

pub fn run(_args: FitArgs) -> anyhow::Result<()> {
    anyhow::bail!("emcal fit is not implemented yet")
}
