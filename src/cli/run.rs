//! `emcal run`: the whole guided calibration through the wizard, headless
//! (`--headless`) or in the GUI. A headless run never replaces the files of
//! an earlier run in its output directory unless `--force`, and an
//! interrupted one leaves that directory as it was.

use crate::devices::sim::{FieldKind, Pattern, SweepStyle};
use crate::io::TempFile;
use anyhow::{Context, bail};
use std::path::{Path, PathBuf};

#[derive(Debug, clap::Args)]
pub struct RunArgs {
    /// Run without a window: the wizard driven step by step from the CLI.
    #[arg(long)]
    pub headless: bool,
    /// Use the simulated hybrid rig (the only devices `--headless` supports so far).
    #[arg(long)]
    pub sim: bool,
    /// Sweep pattern of the simulated operator (A: one line ... E: dense).
    #[arg(long, value_enum, default_value = "c", ignore_case = true)]
    pub pattern: Pattern,
    /// How the simulated operator sweeps: `swaying` (a free hand) or
    /// `straight` (careful straight passes edge to edge).
    #[arg(
        long,
        value_enum,
        default_value = "swaying",
        ignore_case = true,
        hide_possible_values = true
    )]
    pub style: SweepStyle,
    /// The simulated metal: `default` (a plate to the side) or `harder`
    /// (a nearer plate and an object by a corner).
    #[arg(
        long,
        value_enum,
        default_value = "default",
        ignore_case = true,
        hide_possible_values = true
    )]
    pub field: FieldKind,
    /// Seed of the simulation.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Hand speed of the simulated operator (mm/s).
    #[arg(long, default_value_t = 40.0)]
    pub speed: f64,
    /// Skip the in-place latency step (the sweeps estimate the latency).
    #[arg(long)]
    pub skip_latency: bool,
    /// Measure the two fixed transforms in the rig step (turns near the
    /// transmitter) instead of using the set-up's (writes rig.csv and
    /// model.setup.json too).
    #[arg(long)]
    pub rig: bool,
    /// Highest polynomial degree tried.
    #[arg(long, default_value_t = 4)]
    pub max_degree: u32,
    /// Output directory: model.json, report.json, report.html and the raw recordings
    /// (refused if it holds any of them already, unless --force).
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Replace model, report and recordings of an earlier run in --out.
    #[arg(long)]
    pub force: bool,
}

/// Files a headless run writes into its output directory.
const RUN_OUTPUTS: [&str; 8] = [
    "model.json",
    "report.json",
    "report.html",
    "latency.csv",
    "V.csv",
    "W.csv",
    "rig.csv",
    "model.setup.json",
];

/// A headless run into `out` that never leaves a partial or mixed set of
/// files there: existing outputs are refused unless `force`; the run writes
/// into a hidden staging directory inside `out` (removed on error, Ctrl-C or
/// SIGTERM), and only a finished run's files are renamed into `out`.
fn run_staged(
    out: &Path,
    force: bool,
    opts: &mut crate::app::headless::HeadlessOptions,
) -> anyhow::Result<crate::app::headless::HeadlessOutcome> {
    let existing: Vec<&str> = RUN_OUTPUTS
        .into_iter()
        .filter(|n| std::fs::symlink_metadata(out.join(n)).is_ok())
        .collect();
    if !existing.is_empty() && !force {
        bail!(
            "{} already holds {} of an earlier run; emcal never overwrites recordings or models              (choose another --out directory, or pass --force to replace them)",
            out.display(),
            existing.join(", ")
        );
    }
    std::fs::create_dir_all(out).with_context(|| format!("cannot create {}", out.display()))?;
    let stage_path = out.join(format!(".emcal-run-{}", std::process::id()));
    // registered before it exists: a signal from here on removes it
    let stage = TempFile::new(stage_path.clone());
    let staged: Vec<TempFile> = RUN_OUTPUTS
        .into_iter()
        .map(|n| TempFile::new(stage_path.join(n)))
        .collect();
    std::fs::create_dir(&stage_path).with_context(|| format!("cannot create {}", stage_path.display()))?;
    opts.out_dir = stage_path.clone();
    let mut o = crate::app::headless::run_simulated(opts)?;
    let moved = |p: &Path| out.join(p.file_name().unwrap_or_default());
    for f in &staged {
        if f.path().exists() {
            let to = moved(f.path());
            std::fs::rename(f.path(), &to)
                .with_context(|| format!("cannot move the result to {}", to.display()))?;
        }
    }
    o.model = moved(&o.model);
    o.report = moved(&o.report);
    o.html_report = moved(&o.html_report);
    o.recordings = o.recordings.iter().map(|r| moved(r)).collect();
    drop(staged);
    drop(stage);
    Ok(o)
}

pub fn run(args: RunArgs) -> anyhow::Result<()> {
    if !args.headless {
        return open_gui();
    }
    if !args.sim {
        bail!("--headless needs --sim (real devices are chosen in the GUI's set-up step)");
    }
    let Some(out) = args.out else {
        bail!("--headless needs --out DIR");
    };
    if !(args.speed.is_finite() && args.speed > 0.0) {
        bail!("--speed must be a positive number of mm/s");
    }
    let mut opts = crate::app::headless::HeadlessOptions::new(&out);
    opts.pattern = args.pattern;
    opts.seed = args.seed;
    opts.speed_mm_s = args.speed;
    opts.sweep_style = args.style;
    opts.field = args.field;
    opts.skip_latency = args.skip_latency;
    opts.rig = args.rig;
    opts.max_degree = args.max_degree;
    let o = run_staged(&out, args.force, &mut opts)?;
    eprintln!(
        "latency {:.1} +- {:.1} ms; chosen {}; estimated accuracy {:.2} mm; {} points",
        o.latency_ms,
        o.latency_sigma_ms,
        o.chosen_position.label(),
        o.estimated_accuracy_mm,
        o.points
    );
    for w in &o.warnings {
        eprintln!("warning: {w}");
    }
    eprintln!(
        "wrote {}, {} and {}",
        o.model.display(),
        o.report.display(),
        o.html_report.display()
    );
    for r in &o.recordings {
        eprintln!("wrote {}", r.display());
    }
    Ok(())
}

/// No subcommand: the GUI on simulated trackers, or a clear error when the
/// binary was built without the `gui` feature.
pub fn open_gui() -> anyhow::Result<()> {
    #[cfg(feature = "gui")]
    {
        crate::app::gui::run_gui()
    }
    #[cfg(not(feature = "gui"))]
    {
        anyhow::bail!("this emcal was built without the `gui` feature; see `emcal --help` for the CLI")
    }
}
