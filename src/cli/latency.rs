//! `emcal latency`.

#[derive(Debug, clap::Args)]
pub struct LatencyArgs {}

pub fn run(_args: LatencyArgs) -> anyhow::Result<()> {
    anyhow::bail!("emcal latency is not implemented yet")
}
