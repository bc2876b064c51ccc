//! `emcal evaluate`: error of a model on the simulator's truth grid
//! (`DIR/grid_measured.csv` corrected and compared with `DIR/grid_true.csv`),
//! before and after correction, overall and over the nodes flagged inside
//! the fitted region; JSON on stdout.

use crate::cli::progress;
use crate::core::model::DistortionModel;
use crate::core::pose::Pose;
use crate::io::FormatError;
use crate::io::model::load_model;
use crate::io::pose_csv::{PoseRow, read_poses};
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

#[derive(Debug, clap::Args)]
pub struct EvaluateArgs {
    /// Model JSON written by `emcal fit`.
    #[arg(long)]
    pub model: PathBuf,
    /// Truth directory with grid_measured.csv and grid_true.csv (from `emcal simulate`, DIR/truth).
    #[arg(long, value_name = "DIR")]
    pub truth: PathBuf,
}

/// Mean, root-mean-square and maximum of a set of errors.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Stats {
    pub mean: f64,
    pub rms: f64,
    pub max: f64,
    pub count: usize,
}

impl Stats {
    pub fn of(v: &[f64]) -> Self {
        let n = v.len();
        if n == 0 {
            return Self {
                mean: 0.0,
                rms: 0.0,
                max: 0.0,
                count: 0,
            };
        }
        Self {
            mean: v.iter().sum::<f64>() / n as f64,
            rms: (v.iter().map(|x| x * x).sum::<f64>() / n as f64).sqrt(),
            max: v.iter().copied().fold(0.0, f64::max),
            count: n,
        }
    }
}

/// Errors before and after correction, over all nodes and inside-only.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct BeforeAfter {
    pub before: Stats,
    pub after: Stats,
    pub before_inside: Stats,
    pub after_inside: Stats,
}

/// What `emcal evaluate` prints.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Evaluation {
    /// Grid nodes compared (both rows valid).
    pub points: usize,
    /// Fraction of them the model flags as inside its fitted region.
    pub inside_fraction: f64,
    pub position_mm: BeforeAfter,
    pub orientation_deg: BeforeAfter,
    /// Mean position error before / after (all nodes).
    pub improvement_factor: f64,
}

fn angle_deg(a: &Pose, b: &Pose) -> f64 {
    a.rotation.angle_to(&b.rotation).to_degrees()
}

/// One node's error: (before, after, inside).
type NodeError = (f64, f64, bool);

fn split(errors: &[NodeError]) -> BeforeAfter {
    let pick = |inside_only: bool, after: bool| -> Stats {
        let v: Vec<f64> = errors
            .iter()
            .filter(|e| e.2 || !inside_only)
            .map(|e| if after { e.1 } else { e.0 })
            .collect();
        Stats::of(&v)
    };
    BeforeAfter {
        before: pick(false, false),
        after: pick(false, true),
        before_inside: pick(true, false),
        after_inside: pick(true, true),
    }
}

/// Compare a model's corrections of `measured` with `truth`, row by row.
pub fn evaluate(model: &DistortionModel, measured: &[PoseRow], truth: &[PoseRow]) -> Evaluation {
    let mut pos = Vec::with_capacity(measured.len());
    let mut ori = Vec::with_capacity(measured.len());
    for (m, t) in measured.iter().zip(truth) {
        if !(m.valid && t.valid) {
            continue;
        }
        let c = model.correct(&m.receiver_in_transmitter);
        let p_true = t.receiver_in_transmitter.translation.vector;
        pos.push((
            (m.receiver_in_transmitter.translation.vector - p_true).norm(),
            (c.receiver_in_transmitter.translation.vector - p_true).norm(),
            c.inside,
        ));
        ori.push((
            angle_deg(&m.receiver_in_transmitter, &t.receiver_in_transmitter),
            angle_deg(&c.receiver_in_transmitter, &t.receiver_in_transmitter),
            c.inside,
        ));
    }
    let n = pos.len();
    let position_mm = split(&pos);
    Evaluation {
        points: n,
        inside_fraction: pos.iter().filter(|e| e.2).count() as f64 / n.max(1) as f64,
        improvement_factor: if position_mm.after.mean > 0.0 {
            position_mm.before.mean / position_mm.after.mean
        } else {
            f64::INFINITY
        },
        position_mm,
        orientation_deg: split(&ori),
    }
}

/// Read the two grid files of a truth directory (same number of rows).
pub fn read_truth_dir(dir: &Path) -> Result<(Vec<PoseRow>, Vec<PoseRow>), FormatError> {
    let pm = dir.join("grid_measured.csv");
    let pt = dir.join("grid_true.csv");
    let measured = read_poses(&pm)?;
    let truth = read_poses(&pt)?;
    if measured.len() != truth.len() {
        return Err(FormatError::new(
            &pt,
            None,
            format!(
                "{} rows, but {} has {}",
                truth.len(),
                pm.display(),
                measured.len()
            ),
        ));
    }
    if measured.is_empty() {
        return Err(FormatError::new(&pm, None, "no grid rows"));
    }
    Ok((measured, truth))
}

pub fn run(args: EvaluateArgs) -> anyhow::Result<()> {
    let model = load_model(&args.model)?.model;
    let (measured, truth) = read_truth_dir(&args.truth)?;
    let e = evaluate(&model, &measured, &truth);
    if e.points == 0 {
        anyhow::bail!("{}: no grid node is valid in both files", args.truth.display());
    }
    progress::print_json(&e)
}
