//! `emcal fit`: one or two calibration sweeps (+ optional latency recording
//! or fixed latency), or one or two pairs CSVs of poses a reference already
//! paired (`--pairs`: no latency, no set-up) -> model JSON (and report
//! JSON); a short human summary on stderr. Poor coverage fails with a plain
//! message (exit 1).

use crate::cli::progress;
use crate::core::calibration::{
    Calibration, CalibrationOptions, FitReport, LatencySource, calibrate, fit_paired, reference_volume,
};
use crate::core::coverage::TargetVolume;
use crate::core::model::{DistortionModel, FieldFamily};
use crate::core::sample::{Recording, Tool, receiver_centroid_mm};
use crate::core::temporal::LatencyMethod;
use crate::io::model::{ModelFile, model_to_json, report_to_json};
use crate::io::pairs_csv::read_pairs;
use crate::io::recording::read_recording;
use crate::io::setup::read_setup_with_uncertainty;
use anyhow::Context;
use clap::ArgAction;
use std::path::PathBuf;

#[derive(Debug, clap::Args)]
pub struct FitArgs {
    /// Setup JSON with the two fixed transforms.
    #[arg(long, required_unless_present = "pairs")]
    pub setup: Option<PathBuf>,
    /// Calibration sweep recording; give it twice (V and V') for the paper's 2-fold scheme.
    #[arg(long = "recording", value_name = "CSV", required_unless_present = "pairs", action = ArgAction::Append)]
    pub recordings: Vec<PathBuf>,
    /// Pairs CSV of measured and reference poses already paired (a robot, a phantom grid),
    /// instead of recordings and set-up; give it twice for the 2-fold scheme.
    #[arg(long = "pairs", value_name = "CSV", action = ArgAction::Append,
          conflicts_with_all = ["setup", "recordings", "latency_recording", "latency_ms"])]
    pub pairs: Vec<PathBuf>,
    /// Dedicated latency recording (metal-free or in-place strokes).
    #[arg(long, value_name = "CSV", conflicts_with = "latency_ms")]
    pub latency_recording: Option<PathBuf>,
    /// Use this latency (ms) instead of estimating it (may be negative: `--latency-ms -28`).
    #[arg(long, value_name = "MS", allow_negative_numbers = true)]
    pub latency_ms: Option<f64>,
    /// Highest polynomial degree tried (0..=N, at most 10).
    #[arg(long, default_value_t = 4, value_parser = clap::value_parser!(u32).range(0..=crate::core::basis::MAX_DEGREE as i64))]
    pub max_degree: u32,
    /// Polynomials only: do not let smoothing splines compete.
    #[arg(long)]
    pub no_splines: bool,
    /// Save the model even when it is no better than no correction.
    #[arg(long)]
    pub allow_worse: bool,
    /// Centre of the target volume, `x,y,z` in mm (default: centroid of the sweeps;
    /// with --pairs, centre of the reference positions' bounding box).
    #[arg(long, value_name = "X,Y,Z", value_parser = parse_triple, allow_hyphen_values = true)]
    pub volume_centre: Option<[f64; 3]>,
    /// Size of the target volume, `x,y,z` in mm (default 200,200,20; with --pairs,
    /// the reference positions' bounding box).
    #[arg(long, value_name = "X,Y,Z", value_parser = parse_size)]
    pub volume_size: Option<[f64; 3]>,
    /// Folds of single-sweep cross-validation.
    #[arg(long, default_value_t = 5, value_parser = clap::value_parser!(u64).range(2..=50))]
    pub k_folds: u64,
    /// Model JSON to write.
    #[arg(long)]
    pub out: PathBuf,
    /// Report JSON to write.
    #[arg(long)]
    pub report: Option<PathBuf>,
}

/// Parse `x,y,z` (finite numbers).
pub fn parse_triple(s: &str) -> Result<[f64; 3], String> {
    let v: Vec<&str> = s.split(',').map(str::trim).collect();
    let [a, b, c] = v.as_slice() else {
        return Err(format!("expected x,y,z, found `{s}`"));
    };
    let mut out = [0.0; 3];
    for (o, t) in out.iter_mut().zip([a, b, c]) {
        *o = t.parse::<f64>().map_err(|_| format!("`{t}` is not a number"))?;
        if !o.is_finite() {
            return Err(format!("`{t}` is not finite"));
        }
    }
    Ok(out)
}

fn parse_size(s: &str) -> Result<[f64; 3], String> {
    let v = parse_triple(s)?;
    if v.iter().any(|&x| x <= 0.0) {
        return Err("sizes must be positive".into());
    }
    Ok(v)
}

/// Fail, naming the file, when a recording lacks valid samples of a tool
/// the hybrid needs (the reader accepts such files; the fit cannot use them).
pub fn require_all_tools(path: &std::path::Path, recording: &Recording) -> anyhow::Result<()> {
    let missing: Vec<&str> = [Tool::Receiver, Tool::Generator, Tool::Stylus]
        .into_iter()
        .filter(|&t| recording.count(t).1 == 0)
        .map(|t| t.as_str())
        .collect();
    if !missing.is_empty() {
        anyhow::bail!(
            "{}: no valid {} samples (the hybrid needs the magnetic receiver and the optical generator \
             and stylus markers)",
            path.display(),
            missing.join(", ")
        );
    }
    Ok(())
}

/// The short human summary printed to stderr.
pub fn summary(report: &FitReport) -> String {
    let mut s = String::new();
    let l = &report.latency;
    let paired = l.method == LatencyMethod::Paired;
    if paired {
        s.push_str("latency: none (poses given paired)\n");
    } else {
        s.push_str(&format!(
            "latency: {:.1} +/- {:.1} ms ({:?}{}), drift {:.1} ppm; implied position error {:.2} mm\n",
            l.latency_ms,
            l.sigma_ms,
            l.method,
            if l.identifiable { "" } else { ", not identifiable" },
            l.drift_ppm,
            l.implied_position_error_mm
        ));
    }
    s.push_str(&format!(
        "points: {} in the model ({} per {}), {} dropped, {} invalid; coverage {:.0}% of {}x{}x{} mm\n",
        report.points.total,
        report
            .points
            .per_sweep
            .iter()
            .map(|n| n.to_string())
            .collect::<Vec<_>>()
            .join(" + "),
        if paired { "file" } else { "sweep" },
        report.points.dropped,
        report.points.invalid,
        100.0 * report.coverage_fraction,
        report.volume.size_mm[0],
        report.volume.size_mm[1],
        report.volume.size_mm[2]
    ));
    s.push_str(&format!(
        "candidate                          CV position (mm)  CV orientation (deg)  eq. 18 all points (mm)\n\
         (CV scores the {:.0}% of held-out points inside their training sweep's region)\n",
        100.0 * report.cv.held_out_inside_fraction
    ));
    for r in &report.cv.rows {
        let mark = |chosen: &FieldFamily| if *chosen == r.candidate { "*" } else { " " };
        s.push_str(&format!(
            "{:<33}  {:>15.3}{} {:>19.3}{} {:>23.3}\n",
            r.candidate.label(),
            r.position_mm,
            mark(&report.cv.chosen_position),
            r.orientation_deg,
            mark(&report.cv.chosen_orientation),
            r.all_position_mm
        ));
    }
    s.push_str(&format!(
        "chosen: position {}, orientation {}; estimated accuracy {:.2} mm, {:.2} deg \
         (uncorrected mean {:.2} mm)\n{}\n",
        report.cv.chosen_position.label(),
        report.cv.chosen_orientation.label(),
        report.cv.estimated_accuracy_mm,
        report.cv.estimated_accuracy_deg,
        report.uncorrected_mean_mm,
        report.cv.reason
    ));
    for w in &report.warnings {
        s.push_str(&format!("warning: {w}\n"));
    }
    s
}

/// `--out` or `--report` naming an input file (or each other) would
/// destroy data: refused before anything is read.
fn refuse_output_over_input(args: &FitArgs) -> anyhow::Result<()> {
    let mut inputs: Vec<&std::path::Path> = args.setup.iter().map(PathBuf::as_path).collect();
    inputs.extend(args.recordings.iter().map(PathBuf::as_path));
    inputs.extend(args.pairs.iter().map(PathBuf::as_path));
    inputs.extend(args.latency_recording.as_deref());
    let outputs = std::iter::once(("--out", &args.out)).chain(args.report.iter().map(|r| ("--report", r)));
    for (flag, out) in outputs {
        if let Some(i) = inputs.iter().find(|i| crate::io::same_file(out, i)) {
            anyhow::bail!(
                "{flag} {} is the input {}; fit never overwrites its inputs, choose another output file",
                out.display(),
                i.display()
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

/// Write the model and the report both or neither (the texts are made
/// first, so a value JSON cannot hold fails before any file is touched).
fn write_outputs(args: &FitArgs, model: &DistortionModel, report: &FitReport) -> anyhow::Result<()> {
    let model_text = model_to_json(&ModelFile::new(model, report))
        .with_context(|| format!("cannot write {}", args.out.display()))?;
    let mut files: Vec<(&std::path::Path, &[u8])> = vec![(&args.out, model_text.as_bytes())];
    let report_text;
    if let Some(rp) = &args.report {
        report_text = report_to_json(report).with_context(|| format!("cannot write {}", rp.display()))?;
        files.push((rp, report_text.as_bytes()));
    }
    crate::io::write_all_or_nothing(&files).with_context(|| {
        let names: Vec<String> = files.iter().map(|(p, _)| p.display().to_string()).collect();
        format!("cannot write {} (no file was changed)", names.join(" and "))
    })?;
    Ok(())
}

/// Refuse a model no better than no correction (unless `--allow-worse`),
/// else write both files and print the summary.
fn finish(args: &FitArgs, cal: &Calibration) -> anyhow::Result<()> {
    if !cal.report.better_than_uncorrected && !args.allow_worse {
        eprint!("{}", summary(&cal.report));
        anyhow::bail!(
            "not saved: the model is no better than no correction on its own data (see the warning \
             above); check the inputs (recordings and set-up, or pairs), or pass --allow-worse to save it anyway"
        );
    }
    write_outputs(args, &cal.model, &cal.report)?;
    eprint!("{}", summary(&cal.report));
    eprintln!("model written to {}", args.out.display());
    Ok(())
}

fn options_of(args: &FitArgs, volume: Option<TargetVolume>) -> CalibrationOptions {
    CalibrationOptions {
        max_degree: args.max_degree,
        volume,
        k_folds: usize::try_from(args.k_folds).unwrap_or(5),
        splines: !args.no_splines,
        ..CalibrationOptions::default()
    }
}

/// `fit --pairs`: the same fit on pairs read from one or two pairs CSVs.
fn run_pairs(args: &FitArgs) -> anyhow::Result<()> {
    if args.pairs.len() > 2 {
        anyhow::bail!("give one or two --pairs files, not {}", args.pairs.len());
    }
    refuse_output_over_input(args)?;
    let per_set = args
        .pairs
        .iter()
        .map(|p| read_pairs(p))
        .collect::<Result<Vec<_>, _>>()?;
    for (p, set) in args.pairs.iter().zip(&per_set) {
        if set.is_empty() {
            anyhow::bail!("{}: no pairs after the header", p.display());
        }
    }
    let volume = match (args.volume_centre, args.volume_size) {
        (None, None) => None,
        (centre, size) => {
            let reference =
                reference_volume(&per_set).context("no reference position to build the volume on")?;
            Some(TargetVolume {
                centre_mm: centre.unwrap_or(reference.centre_mm),
                size_mm: size.unwrap_or(reference.size_mm),
            })
        }
    };
    let pb = progress::spinner("fitting");
    let result = fit_paired(per_set, &options_of(args, volume));
    pb.finish_and_clear();
    finish(args, &result.map_err(|e| anyhow::anyhow!("{e}"))?)
}

pub fn run(args: FitArgs) -> anyhow::Result<()> {
    if !args.pairs.is_empty() {
        return run_pairs(&args);
    }
    let Some(setup_path) = args.setup.as_deref() else {
        anyhow::bail!("--setup is required with --recording");
    };
    if args.recordings.len() > 2 {
        anyhow::bail!(
            "give one or two --recording sweeps, not {}",
            args.recordings.len()
        );
    }
    if let Some(ms) = args.latency_ms
        && !ms.is_finite()
    {
        anyhow::bail!("--latency-ms must be a finite number");
    }
    refuse_output_over_input(&args)?;
    // (a set-up from `emcal rig` says how well it is known: the estimate includes that)
    let (setup, setup_uncertainty) = read_setup_with_uncertainty(setup_path)?;
    let sweeps = args
        .recordings
        .iter()
        .map(|p| read_recording(p))
        .collect::<Result<Vec<_>, _>>()?;
    for (p, r) in args.recordings.iter().zip(&sweeps) {
        require_all_tools(p, r)?;
    }
    let latency_recording = args
        .latency_recording
        .as_deref()
        .map(read_recording)
        .transpose()?;
    if let (Some(p), Some(r)) = (&args.latency_recording, &latency_recording) {
        require_all_tools(p, r)?;
    }
    let latency = match (&latency_recording, args.latency_ms) {
        (Some(r), _) => LatencySource::Dedicated(r),
        (None, Some(ms)) => LatencySource::FixedMs(ms),
        (None, None) => LatencySource::FromSweeps,
    };
    let volume = match (args.volume_centre, args.volume_size) {
        (None, None) => None,
        (centre, size) => {
            let centre_mm = match centre {
                Some(c) => c,
                None => receiver_centroid_mm(&sweeps)
                    .context("no valid receiver sample to centre the target volume on")?,
            };
            Some(TargetVolume {
                centre_mm,
                size_mm: size.unwrap_or(TargetVolume::DEFAULT_SIZE_MM),
            })
        }
    };
    let options = CalibrationOptions {
        setup_uncertainty,
        ..options_of(&args, volume)
    };
    let refs: Vec<&Recording> = sweeps.iter().collect();
    let pb = progress::spinner("fitting");
    let result = calibrate(&refs, &setup, latency, &options);
    pb.finish_and_clear();
    finish(&args, &result.map_err(|e| anyhow::anyhow!("{e}"))?)
}
