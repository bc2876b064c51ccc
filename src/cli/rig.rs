//! `emcal rig`: the two fixed transforms of the set-up (transmitter in the
//! generator marker, receiver in the stylus marker) from a recording of the
//! rod turned about several axes near the transmitter (`core::handeye`),
//! written as setup JSON in the format `fit` and `run` read. The report
//! (residuals, rotation spread per axis, standard errors, warnings) is
//! printed on stderr; `--report` also writes it as JSON. Rotations too poor
//! to pin the transforms are refused (exit 1) unless `--allow-poor`.

use crate::cli::progress;
use crate::core::clock::ClockCorrection;
use crate::core::handeye::{RigOptions, estimate_rig, summary};
use crate::io::recording::read_recording;
use crate::io::setup::setup_to_json_with;
use anyhow::Context;
use std::path::{Path, PathBuf};

#[derive(Debug, clap::Args)]
pub struct RigArgs {
    /// Recording CSV of the rod turned about several axes near the transmitter (~20 s).
    #[arg(long, value_name = "CSV")]
    pub recording: PathBuf,
    /// Setup JSON to write (the two fixed transforms).
    #[arg(long, value_name = "JSON")]
    pub out: PathBuf,
    /// Also write the rig report as JSON.
    #[arg(long, value_name = "JSON")]
    pub report: Option<PathBuf>,
    /// Use this latency (ms) instead of estimating it from the turns.
    #[arg(long, value_name = "MS", allow_negative_numbers = true)]
    pub latency_ms: Option<f64>,
    /// Search range of the latency, both signs (ms).
    #[arg(long, default_value_t = 200.0)]
    pub max_latency_ms: f64,
    /// Write the transforms even when the rotations are too poor to pin them.
    #[arg(long)]
    pub allow_poor: bool,
    /// Replace existing output files.
    #[arg(long)]
    pub force: bool,
}

fn refuse_output_over_input(args: &RigArgs) -> anyhow::Result<()> {
    let outputs = std::iter::once(("--out", &args.out)).chain(args.report.iter().map(|r| ("--report", r)));
    for (flag, out) in outputs {
        if out == &args.recording || crate::io::same_file(out, &args.recording) {
            anyhow::bail!(
                "{flag} {} is the input recording; choose another output file",
                out.display()
            );
        }
    }
    if let Some(r) = &args.report
        && (r == &args.out || crate::io::same_file(r, &args.out))
    {
        anyhow::bail!("--report and --out are the same file {}", r.display());
    }
    Ok(())
}

pub fn run(args: RigArgs) -> anyhow::Result<()> {
    if let Some(ms) = args.latency_ms
        && !ms.is_finite()
    {
        anyhow::bail!("--latency-ms must be a finite number");
    }
    if !(args.max_latency_ms.is_finite() && args.max_latency_ms > 0.0) {
        anyhow::bail!("--max-latency-ms must be positive");
    }
    refuse_output_over_input(&args)?;
    let outputs: Vec<&Path> = std::iter::once(args.out.as_path())
        .chain(args.report.as_deref())
        .collect();
    for o in &outputs {
        crate::io::refuse_existing(o, args.force, "setup files")?;
    }
    let recording = read_recording(&args.recording)?;
    crate::cli::fit::require_all_tools(&args.recording, &recording)?;
    let options = RigOptions {
        clock: args
            .latency_ms
            .map(|ms| ClockCorrection::from_latency_s(ms * 1e-3)),
        max_abs_latency_ms: args.max_latency_ms,
        ..RigOptions::default()
    };
    let pb = progress::spinner("rig");
    let result = estimate_rig(&recording, &options);
    pb.finish_and_clear();
    let est = result.map_err(|e| anyhow::anyhow!("{}: {e}", args.recording.display()))?;
    eprint!("{}", summary(&est.report, &est.setup));
    if est.report.poor && !args.allow_poor {
        anyhow::bail!(
            "not saved: the rotations in {} are too poor to pin the transforms (see the warning above); \
             record again turning the rod about all three axes, or pass --allow-poor",
            args.recording.display()
        );
    }
    let setup_text = setup_to_json_with(&est.setup, Some(&est.report.uncertainty()));
    let mut files: Vec<(&Path, &[u8])> = vec![(&args.out, setup_text.as_bytes())];
    let report_text;
    if let Some(rp) = &args.report {
        report_text =
            serde_json::to_string_pretty(&est.report).context("cannot serialise the rig report")? + "\n";
        files.push((rp, report_text.as_bytes()));
    }
    crate::io::write_all_or_nothing(&files).with_context(|| {
        let names: Vec<String> = files.iter().map(|(p, _)| p.display().to_string()).collect();
        format!("cannot write {} (no file was changed)", names.join(" and "))
    })?;
    eprintln!("setup written to {}", args.out.display());
    Ok(())
}
