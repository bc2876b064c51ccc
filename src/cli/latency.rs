//! `emcal latency`: the latency (and clock drift) between the trackers from
//! a dedicated recording, metal-free or in-place strokes; the
//! `LatencyReport` as JSON on stdout.

use crate::cli::progress;
use crate::core::temporal::{LatencyOptions, estimate_dedicated};
use crate::io::recording::read_recording;
use crate::io::setup::read_setup;
use std::path::PathBuf;

#[derive(Debug, clap::Args)]
pub struct LatencyArgs {
    /// Setup JSON with the two fixed transforms.
    #[arg(long)]
    pub setup: PathBuf,
    /// Recording CSV of the latency sweep.
    #[arg(long)]
    pub recording: PathBuf,
    /// Search range of the lag, both signs (ms).
    #[arg(long, default_value_t = 200.0)]
    pub max_latency_ms: f64,
    /// Do not estimate a clock drift (latency only).
    #[arg(long)]
    pub no_drift: bool,
}

pub fn run(args: LatencyArgs) -> anyhow::Result<()> {
    if !(args.max_latency_ms.is_finite() && args.max_latency_ms > 0.0) {
        anyhow::bail!("--max-latency-ms must be positive");
    }
    let setup = read_setup(&args.setup)?;
    let recording = read_recording(&args.recording)?;
    crate::cli::fit::require_all_tools(&args.recording, &recording)?;
    let options = LatencyOptions {
        max_abs_latency_ms: args.max_latency_ms,
        estimate_drift: !args.no_drift,
    };
    let pb = progress::spinner("latency");
    let report = estimate_dedicated(&recording, &setup, &options);
    pb.finish_and_clear();
    let report = report.map_err(|e| anyhow::anyhow!("{}: {e}", args.recording.display()))?;
    progress::print_json(&report)
}
