//! Accuracy of the rig step on the simulator: for each field and seed, the
//! simulator's 20 s rig recording (turns about the three transmitter axes
//! near the transmitter), the two fixed transforms estimated from it
//! (`core::handeye::estimate_rig`, latency estimated too) against the true
//! ones, and the whole calibration (`calibrate` on the same two pattern C
//! sweeps, latency from the sweeps) scored on the 10 mm truth grid with the
//! estimated, the true and the nominal (user-typed, 0.3 mm / 0.2 deg off)
//! transforms.
//!
//! `cargo run --profile test --example rig_table -- --seeds 5`
#![allow(clippy::unwrap_used, clippy::expect_used)]

use clap::Parser;
use emcal::core::handeye::{RigOptions, estimate_rig, pose_difference};
use emcal::core::hybrid::Setup;
use emcal::devices::sim::{FieldKind, Pattern, Rig, RigTurns, SimOptions};

#[derive(Debug, Parser)]
struct Args {
    /// Seeds 1..=N.
    #[arg(long, default_value_t = 5)]
    seeds: u64,
    #[arg(long, value_enum, value_delimiter = ',', default_value = "default,harder")]
    fields: Vec<FieldKind>,
    #[arg(long, value_enum, default_value = "all")]
    turns: RigTurns,
    /// Also run the calibration with each set-up (slower).
    #[arg(long)]
    calibrate: bool,
    /// Where the rod is turned (z above the transmitter, mm).
    #[arg(long, default_value_t = 30.0)]
    rig_z_mm: f64,
    /// Strength of the metal (1 = the field's own, 0 = metal-free).
    #[arg(long, default_value_t = 1.0)]
    metal_scale: f64,
    /// No noise, jitter or drop-outs.
    #[arg(long)]
    noise_free: bool,
    /// Sweep pattern of the calibration.
    #[arg(long, value_enum, default_value = "c")]
    pattern: Pattern,
}

fn grid_error(rig: &Rig, setup: &Setup, pattern: Pattern, seed: u64) -> f64 {
    rig.calibrated_grid_error_mm(setup, pattern, seed).unwrap()
}

fn main() {
    let args = Args::parse();
    println!(
        "| field | seed | X mm | X deg | Y mm | Y deg | lag ms | res mm | res deg | min spread | sigma X mm/deg | sigma Y mm/deg | poor | grid est | grid true | grid nominal |"
    );
    println!("|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|");
    for &field in &args.fields {
        for seed in 1..=args.seeds {
            let base = if args.noise_free {
                SimOptions {
                    setup_error_mm: 0.3,
                    setup_error_deg: 0.2,
                    ..SimOptions::noise_free()
                }
            } else {
                SimOptions::default()
            };
            let opts = SimOptions {
                seed,
                metal: field.metal(),
                metal_scale: args.metal_scale,
                rig_centre_mm: [0.0, 0.0, args.rig_z_mm],
                ..base
            };
            let rig = Rig::new(&opts);
            let rec = rig.rig_recording(args.turns, 1000 + seed, 0.0);
            let t = std::time::Instant::now();
            let est = estimate_rig(&rec, &RigOptions::default()).unwrap();
            let ms = t.elapsed().as_secs_f64() * 1e3;
            let truth = rig.true_setup();
            let (xt, xr) = pose_difference(
                &est.setup.transmitter_in_generator_marker,
                &truth.transmitter_in_generator_marker,
            );
            let (yt, yr) = pose_difference(
                &est.setup.receiver_in_stylus_marker,
                &truth.receiver_in_stylus_marker,
            );
            let r = &est.report;
            let (ge, gt, gn) = if args.calibrate {
                (
                    grid_error(&rig, &est.setup, args.pattern, seed),
                    grid_error(&rig, &truth, args.pattern, seed),
                    grid_error(&rig, &rig.nominal_setup(), args.pattern, seed),
                )
            } else {
                (f64::NAN, f64::NAN, f64::NAN)
            };
            println!(
                "| {field:?} | {seed} | {xt:.3} | {xr:.3} | {yt:.3} | {yr:.3} | {:.2}+-{:.2} | {:.2} | {:.3} | {:.1} | {:.3}/{:.3} | {:.3}/{:.3} | {} | {ge:.3} | {gt:.3} | {gn:.3} |",
                r.latency_ms,
                r.latency_sigma_ms,
                r.residual_rms_mm,
                r.residual_rms_deg,
                r.principal_spread_deg[2],
                r.transmitter_sigma_mm,
                r.transmitter_sigma_deg,
                r.receiver_sigma_mm,
                r.receiver_sigma_deg,
                r.poor,
            );
            eprintln!(
                "  ({ms:.0} ms; axis spread {:?}; warnings {:?})",
                r.axis_spread_deg, r.warnings
            );
        }
    }
}
