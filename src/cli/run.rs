//! `emcal run`: the whole guided calibration through the wizard, headless
//! (`--headless`) or in the GUI.

use crate::devices::sim::{FieldKind, Pattern, SweepStyle};
use anyhow::bail;
use std::path::PathBuf;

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
    /// Highest polynomial degree tried.
    #[arg(long, default_value_t = 4)]
    pub max_degree: u32,
    /// Output directory: model.json, report.json and the raw recordings.
    #[arg(long)]
    pub out: Option<PathBuf>,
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
    opts.max_degree = args.max_degree;
    let o = crate::app::headless::run_simulated(&opts)?;
    eprintln!(
        "latency {:.1} +- {:.1} ms; chosen degree {}; estimated accuracy {:.2} mm; {} points",
        o.latency_ms,
        o.latency_sigma_ms,
        o.chosen_position.label(),
        o.estimated_accuracy_mm,
        o.points
    );
    for w in &o.warnings {
        eprintln!("warning: {w}");
    }
    eprintln!("wrote {} and {}", o.model.display(), o.report.display());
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
