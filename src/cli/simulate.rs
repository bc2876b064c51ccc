//! `emcal simulate`: run the simulated hybrid rig and write what a real
//! session would leave behind: two calibration sweeps (`V.csv`, `W.csv`),
//! a metal-free and an in-place latency recording, the rig step's turns
//! near the transmitter (`rig.csv`, for `emcal rig`), the setup as the user
//! calibrated it, and the static truth grid and true set-up for `emcal evaluate`.

use crate::cli::progress;
use crate::core::pose::Pose;
use crate::core::sample::Recording;
use crate::devices::sim::{FieldKind, LatencyKind, Pattern, Rig, RigTurns, SimOptions, SweepStyle};
use crate::io::pose_csv::{PoseRow, write_poses};
use crate::io::recording::write_recording;
use crate::io::setup::write_setup;
use anyhow::Context;
use std::path::{Path, PathBuf};

#[derive(Debug, clap::Args)]
pub struct SimulateArgs {
    /// Sweep pattern of the paper (A: one straight line ... E: dense).
    #[arg(long, value_enum, ignore_case = true, default_value = "c")]
    pub pattern: Pattern,
    /// How the operator sweeps: `swaying` (a free hand, +-12 mm off its
    /// lines) or `straight` (careful straight passes edge to edge).
    #[arg(
        long,
        value_enum,
        ignore_case = true,
        default_value = "swaying",
        hide_possible_values = true
    )]
    pub style: SweepStyle,
    /// The metal near the volume: `default` (a plate to the side) or
    /// `harder` (a nearer plate and an object by a corner).
    #[arg(
        long,
        value_enum,
        ignore_case = true,
        default_value = "default",
        hide_possible_values = true
    )]
    pub field: FieldKind,
    /// Target hand speed of the sweeps (mm/s).
    #[arg(long = "speed", value_name = "MM_PER_S", default_value_t = 40.0)]
    pub speed_mm_s: f64,
    /// Seed of the whole simulation (same seed, same files).
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Output directory (created if missing).
    #[arg(long, value_name = "DIR")]
    pub out: PathBuf,
    /// Latency of the EM tracker behind the optical one (ms).
    #[arg(long, default_value_t = 28.0)]
    pub latency_ms: f64,
    /// EM clock drift (ppm).
    #[arg(long, default_value_t = 0.0)]
    pub drift_ppm: f64,
    /// Spacing of the truth grid nodes (mm).
    #[arg(long, default_value_t = 20.0)]
    pub grid_spacing_mm: f64,
    /// The rig step's turns in `rig.csv`: `all` (about x, y and z in
    /// turn) or `one` (about z only: too poor to pin the transforms).
    #[arg(
        long,
        value_enum,
        ignore_case = true,
        default_value = "all",
        hide_possible_values = true
    )]
    pub rig_turns: RigTurns,
    /// Put a witness EM receiver on the table beside the volume (30 mm
    /// beyond its -x, -y corner): `witness` rows in every recording, which
    /// `fit` keeps as the reference the stale-calibration alarm watches.
    #[arg(long)]
    pub witness: bool,
}

/// A seed for part `k` of a simulation seeded `seed`.
fn sub_seed(seed: u64, k: u64) -> u64 {
    seed.wrapping_mul(0x9E37_79B9_7F4A_7C15)
        .wrapping_add(k.wrapping_mul(0xD1B5_4A32_D192_ED03))
}

/// Host time just after the last sample of a recording, plus a pause.
fn after(rec: &Recording, pause_s: f64) -> f64 {
    rec.samples.iter().map(|s| s.t_host_s).fold(0.0, f64::max) + pause_s
}

fn grid_rows(poses: &[Pose]) -> Vec<PoseRow> {
    poses
        .iter()
        .enumerate()
        .map(|(i, p)| PoseRow {
            t_s: i as f64,
            valid: true,
            receiver_in_transmitter: *p,
            inside: None,
            expected_error_mm: None,
        })
        .collect()
}

pub fn run(args: SimulateArgs) -> anyhow::Result<()> {
    if !(args.speed_mm_s.is_finite() && args.speed_mm_s > 0.0) {
        anyhow::bail!("--speed must be a positive number of mm/s");
    }
    if !(args.grid_spacing_mm.is_finite() && args.grid_spacing_mm > 0.0) {
        anyhow::bail!("--grid-spacing-mm must be positive");
    }
    if !args.latency_ms.is_finite() || !args.drift_ppm.is_finite() {
        anyhow::bail!("--latency-ms and --drift-ppm must be finite");
    }
    let out = &args.out;
    let truth_dir = out.join("truth");
    std::fs::create_dir_all(&truth_dir).with_context(|| format!("cannot create {}", truth_dir.display()))?;
    let options = SimOptions {
        seed: args.seed,
        latency_s: args.latency_ms * 1e-3,
        drift_ppm: args.drift_ppm,
        sweep_style: args.style,
        metal: args.field.metal(),
        ..SimOptions::default()
    };
    let options = SimOptions {
        witness_mm: args.witness.then(|| options.witness_beside_volume()),
        ..options
    };
    let pb = progress::bar(7, "simulating");
    let rig = Rig::new(&options);
    let write = |name: &str, rec: &Recording| -> anyhow::Result<()> {
        let p = out.join(name);
        write_recording(&p, rec).with_context(|| format!("cannot write {}", p.display()))
    };
    let setup_path = out.join("setup.json");
    write_setup(&setup_path, &rig.nominal_setup())
        .with_context(|| format!("cannot write {}", setup_path.display()))?;
    pb.inc(1);
    let v = rig.sweep(args.pattern, args.speed_mm_s, sub_seed(args.seed, 1), 0.0);
    write("V.csv", &v)?;
    pb.inc(1);
    let w = rig.sweep(
        args.pattern,
        args.speed_mm_s,
        sub_seed(args.seed, 2),
        after(&v, 5.0),
    );
    write("W.csv", &w)?;
    pb.inc(1);
    let lf = rig.latency_recording(LatencyKind::MetalFree, sub_seed(args.seed, 3), after(&w, 5.0));
    write("latency_metal_free.csv", &lf)?;
    pb.inc(1);
    let li = rig.latency_recording(LatencyKind::InPlace, sub_seed(args.seed, 4), after(&lf, 5.0));
    write("latency_in_place.csv", &li)?;
    pb.inc(1);
    let turns = rig.rig_recording(args.rig_turns, sub_seed(args.seed, 5), after(&li, 5.0));
    write("rig.csv", &turns)?;
    let true_setup = truth_dir.join("setup_true.json");
    write_setup(&true_setup, &rig.true_setup())
        .with_context(|| format!("cannot write {}", true_setup.display()))?;
    pb.inc(1);
    let grid = rig.truth_grid(args.grid_spacing_mm);
    write_grid(&truth_dir, &grid.measured, &grid.truth)?;
    pb.finish_and_clear();
    eprintln!(
        "emcal simulate: pattern {:?} ({:?} style, {:?} field) at {} mm/s, seed {}: V {} + W {} samples, \
         grid {} nodes -> {}",
        args.pattern,
        args.style,
        args.field,
        args.speed_mm_s,
        args.seed,
        v.samples.len(),
        w.samples.len(),
        grid.truth.len(),
        out.display()
    );
    Ok(())
}

fn write_grid(dir: &Path, measured: &[Pose], truth: &[Pose]) -> anyhow::Result<()> {
    let pm = dir.join("grid_measured.csv");
    write_poses(&pm, &grid_rows(measured), false)
        .with_context(|| format!("cannot write {}", pm.display()))?;
    let pt = dir.join("grid_true.csv");
    write_poses(&pt, &grid_rows(truth), false).with_context(|| format!("cannot write {}", pt.display()))
}
