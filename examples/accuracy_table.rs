//! Accuracy experiment on the simulator: for every sweep pattern x field x
//! sweep style x seed, two sweeps V and V' and the truth grid (10 mm over
//! the whole 200 x 200 x 20 mm volume, the paper's protocol), scored as the
//! mean position error over the grid against the simulator's true poses:
//!
//! - uncorrected;
//! - every polynomial degree 0-4 fitted freely on all pairs of both sweeps
//!   (true latency, no guard) -> the best one and its degree;
//! - the paper's method: the same free polynomials, the degree picked by
//!   plain 2-fold cross-validation over all held-out pairs (true latency,
//!   no guard);
//! - emcal's default pipeline (`calibrate` with the latency estimated from
//!   the sweeps, default options): the error with the guard on
//!   (`model.correct`) and off (`correct_unlimited`), the share of grid
//!   nodes flagged inside, the report's estimated accuracy and the chosen
//!   degree;
//! - with `--one-sweep`, the same pipeline on the first sweep alone (what
//!   the 2-fold CV's held-out errors judge), scored on the same grid;
//! - with `--noise-truth`, the pairs' own noise (all they carry beyond a
//!   function of place) from the simulator's truth, against what emcal's
//!   noise estimator finds in the same pairs.
//!
//! Prints a Markdown table (median and min-max over the seeds) on stdout,
//! progress on stderr, and one JSON object per run and per table row to
//! `--json PATH` (or `$EMCAL_ACCURACY_JSON`).
//!
//! `cargo run --release --example accuracy_table -- --seeds 3` (60 runs,
//! ~20 s on two cores). An example links the dev-dependencies, so the first
//! release build also compiles the GUI test stack; `cargo run --profile test
//! --example accuracy_table` reuses the test build and is about as fast.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use anyhow::Context;
use clap::Parser;
use emcal::core::calibration::{CalibrationOptions, LatencySource, calibrate};
use emcal::core::hybrid::{Pair, SetupUncertainty};
use emcal::core::selection::pair_noise_rms;
use emcal::devices::sim::{
    FieldKind, Pattern, ReferencePolynomial, Rig, SimOptions, SimulatedRecording, SweepStyle, paper_method,
    spearman,
};
use serde::Serialize;
use std::path::PathBuf;
use std::time::Instant;

#[derive(Debug, Parser)]
#[command(about = "Accuracy of emcal and of the paper's method on the simulator's truth grid")]
struct Args {
    /// Cross-validate emcal's fit by spatial blocks of both sweeps pooled
    /// (instead of the paper's 2-fold scheme).
    #[arg(long)]
    pool: bool,
    /// Seeds 1..=N of the rig (set-up errors, grid orientations, sweeps).
    #[arg(long, default_value_t = 3)]
    seeds: u64,
    /// Patterns to run.
    #[arg(
        long,
        value_enum,
        value_delimiter = ',',
        ignore_case = true,
        default_value = "a,b,c,d,e"
    )]
    patterns: Vec<Pattern>,
    /// Fields to run.
    #[arg(
        long,
        value_enum,
        value_delimiter = ',',
        ignore_case = true,
        default_value = "default,harder"
    )]
    fields: Vec<FieldKind>,
    /// Sweep styles to run.
    #[arg(
        long,
        value_enum,
        value_delimiter = ',',
        ignore_case = true,
        default_value = "swaying,straight"
    )]
    styles: Vec<SweepStyle>,
    /// Hand speed (mm/s).
    #[arg(long, default_value_t = 40.0)]
    speed: f64,
    /// Straight style: height of the passes above and below the mid-plane,
    /// alternating pass by pass (mm; 0 = every pass on the mid-plane).
    #[arg(long, default_value_t = SimOptions::default().straight_pass_z_mm)]
    pass_z_mm: f64,
    /// Straight style: amplitude of the hand's slow up-and-down motion (mm).
    #[arg(long, default_value_t = SimOptions::default().straight_bob_mm)]
    bob_mm: f64,
    /// Scale of every sensor noise, EM and optical, position and
    /// orientation (1 = the simulator's defaults).
    #[arg(long, default_value_t = 1.0)]
    noise_scale: f64,
    /// The optical marker noise instead (position mm RMS, orientation
    /// deg), e.g. `--optical-noise 0.1,0.12` for the independent rig's.
    #[arg(long, value_delimiter = ',')]
    optical_noise: Option<Vec<f64>>,
    /// Scale of the errors in the two fixed transforms of the set-up the
    /// fit is given (1 = the simulator's 0.3 mm and 0.2 deg each).
    #[arg(long, default_value_t = 1.0)]
    setup_error_scale: f64,
    /// Give emcal the simulator's true latency instead of estimating it
    /// from the sweeps (how much the estimate costs).
    #[arg(long)]
    latency_given: bool,
    /// Also calibrate on the first sweep alone and score that model on
    /// the grid (`one_sweep_mm` in the JSON): how much worse a model
    /// fitted on half the data is, which is what the 2-fold CV's
    /// held-out errors judge.
    #[arg(long)]
    one_sweep: bool,
    /// Fit every power of the slab's thickness freely, as the paper does
    /// (emcal's thin-axis rule off; what the rule gains).
    #[arg(long)]
    free_thin_axis: bool,
    /// Tell emcal how well the set-up is known, as a rig step would (its
    /// standard errors = the simulator's set-up error scale), so the
    /// estimate includes the set-up's share.
    #[arg(long)]
    setup_sigma_known: bool,
    /// Also measure the pairs' own noise against the simulator's truth
    /// (`noise_true_mm`: the RMS of each pair's error, built with the true
    /// clock and set-up, less the noise-free reading's at the same instant,
    /// i.e. tracker noise, tremor and motion the optical interpolation
    /// misses, stamp jitter) and what emcal's estimator makes of the pairs
    /// (`noise_estimated_mm`).
    #[arg(long)]
    noise_truth: bool,
    /// EM tracker sample rate (Hz).
    #[arg(long, default_value_t = SimOptions::default().em_rate_hz)]
    em_rate_hz: f64,
    /// Optical tracker sample rate (Hz).
    #[arg(long, default_value_t = SimOptions::default().optical_rate_hz)]
    optical_rate_hz: f64,
    /// Standard deviation of both trackers' host timestamp jitter (ms).
    #[arg(long, default_value_t = 1000.0 * SimOptions::default().timestamp_jitter_s)]
    jitter_ms: f64,
    /// Truth grid spacing (mm).
    #[arg(long, default_value_t = 10.0)]
    grid_spacing_mm: f64,
    /// Highest polynomial degree (reference fits and emcal).
    #[arg(long, default_value_t = 4)]
    max_degree: u32,
    /// JSON lines output (default: $EMCAL_ACCURACY_JSON, else none).
    #[arg(long)]
    json: Option<PathBuf>,
    /// Worker threads.
    #[arg(long, default_value_t = 2)]
    jobs: usize,
}

/// One run: one pattern, field, style and seed.
#[derive(Debug, Clone, Serialize)]
struct Run {
    kind: &'static str,
    pattern: String,
    field: String,
    style: String,
    seed: u64,
    grid_nodes: usize,
    grid_failed: usize,
    pairs: usize,
    uncorrected_mm: f64,
    /// Free polynomial of degree 0..=max on all pairs, grid error (mm).
    poly_mm: Vec<f64>,
    best_poly_mm: f64,
    best_poly_degree: u32,
    paper_mm: f64,
    paper_degree: u32,
    /// The paper method's 2-fold CV error per degree (mm).
    paper_cv_mm: Vec<f64>,
    emcal_mm: f64,
    emcal_unguarded_mm: f64,
    emcal_inside_share: f64,
    emcal_estimate_mm: f64,
    emcal_degree: u32,
    /// The chosen position candidate's label.
    emcal_candidate: String,
    /// Spearman rank correlation of the expected error per pose with the true per-node error.
    emcal_rank_corr: f64,
    /// 90th percentile of true / expected error over the grid nodes.
    emcal_p90_ratio: f64,
    /// How many times the map's model error a pose is told.
    emcal_pose_factor: f64,
    emcal_latency_ms: f64,
    /// Error message when emcal's pipeline refused the data.
    emcal_error: Option<String>,
    /// `--one-sweep`: grid error of emcal's model fitted on the first
    /// sweep alone (NaN when not asked or refused).
    one_sweep_mm: f64,
    /// `--noise-truth`: RMS of what the pairs carry beyond a function of
    /// place (mm, 3-D; NaN when not asked).
    noise_true_mm: f64,
    /// `--noise-truth`: `selection::pair_noise_rms` of the same pairs (mm).
    noise_estimated_mm: f64,
    /// Time of the run (s), without the `--one-sweep` fit.
    seconds: f64,
}

fn name<T: clap::ValueEnum>(v: &T) -> String {
    v.to_possible_value()
        .map(|p| p.get_name().to_string())
        .unwrap_or_default()
}

fn one_run(args: &Args, pattern: Pattern, field: FieldKind, style: SweepStyle, seed: u64) -> Run {
    let t = Instant::now();
    let d = SimOptions::default();
    let k = args.noise_scale;
    let options = SimOptions {
        seed,
        sweep_style: style,
        metal: field.metal(),
        straight_pass_z_mm: args.pass_z_mm,
        straight_bob_mm: args.bob_mm,
        em_rate_hz: args.em_rate_hz,
        optical_rate_hz: args.optical_rate_hz,
        em_position_noise_rms_mm: k * d.em_position_noise_rms_mm,
        em_orientation_noise_deg: k * d.em_orientation_noise_deg,
        optical_position_noise_rms_mm: args
            .optical_noise
            .as_ref()
            .and_then(|v| v.first().copied())
            .unwrap_or(k * d.optical_position_noise_rms_mm),
        optical_orientation_noise_deg: args
            .optical_noise
            .as_ref()
            .and_then(|v| v.get(1).copied())
            .unwrap_or(k * d.optical_orientation_noise_deg),
        timestamp_jitter_s: 1e-3 * args.jitter_ms,
        setup_error_mm: args.setup_error_scale * d.setup_error_mm,
        setup_error_deg: args.setup_error_scale * d.setup_error_deg,
        ..d
    };
    let rig = Rig::new(&options);
    let grid = rig.truth_grid(args.grid_spacing_mm);
    let [v, w] = rig.sweep_pair(pattern, args.speed, seed);
    let centre = options.volume.centre_mm;
    let half = options.volume.size_mm.map(|s| 0.5 * s);
    let pv = rig.true_clock_pairs(&v);
    let pw = rig.true_clock_pairs(&w);
    let all: Vec<_> = pv.iter().chain(&pw).copied().collect();
    let uncorrected_mm = grid.mean_error_mm(|m| *m);
    let poly_mm: Vec<f64> = (0..=args.max_degree)
        .map(|d| {
            ReferencePolynomial::fit(&all, d, centre, half)
                .map_or(f64::NAN, |m| grid.mean_error_mm(|p| m.correct(p)))
        })
        .collect();
    let (best_poly_degree, best_poly_mm) = poly_mm
        .iter()
        .enumerate()
        .filter(|(_, e)| e.is_finite())
        .min_by(|a, b| a.1.total_cmp(b.1))
        .map_or((0, f64::NAN), |(d, e)| (d as u32, *e));
    let (paper_mm, paper_degree, paper_cv_mm) = match paper_method(&pv, &pw, args.max_degree, centre, half) {
        Some((m, cv)) => (grid.mean_error_mm(|p| m.correct(p)), m.degree, cv),
        None => (f64::NAN, 0, vec![]),
    };
    let mut run = Run {
        kind: "run",
        pattern: format!("{pattern:?}"),
        field: name(&field),
        style: name(&style),
        seed,
        grid_nodes: grid.truth.len(),
        grid_failed: grid.failed,
        pairs: all.len(),
        uncorrected_mm,
        poly_mm,
        best_poly_mm,
        best_poly_degree,
        paper_mm,
        paper_degree,
        paper_cv_mm,
        emcal_mm: f64::NAN,
        emcal_unguarded_mm: f64::NAN,
        emcal_inside_share: f64::NAN,
        emcal_estimate_mm: f64::NAN,
        emcal_degree: 0,
        emcal_candidate: String::new(),
        emcal_rank_corr: f64::NAN,
        emcal_p90_ratio: f64::NAN,
        emcal_pose_factor: f64::NAN,
        emcal_latency_ms: f64::NAN,
        emcal_error: None,
        one_sweep_mm: f64::NAN,
        noise_true_mm: f64::NAN,
        noise_estimated_mm: f64::NAN,
        seconds: 0.0,
    };
    let cal_options = CalibrationOptions {
        max_degree: args.max_degree,
        pool_two_sweeps: args.pool,
        thin_axis_rule: !args.free_thin_axis,
        setup_uncertainty: args.setup_sigma_known.then_some(SetupUncertainty {
            transmitter_sigma_mm: options.setup_error_mm,
            transmitter_sigma_deg: options.setup_error_deg,
            receiver_sigma_mm: options.setup_error_mm,
            receiver_sigma_deg: options.setup_error_deg,
        }),
        ..CalibrationOptions::default()
    };
    let latency = || {
        if args.latency_given {
            LatencySource::FixedMs(1000.0 * options.latency_s)
        } else {
            LatencySource::FromSweeps
        }
    };
    match calibrate(
        &[&v.recording, &w.recording],
        &rig.nominal_setup(),
        latency(),
        &cal_options,
    ) {
        Ok(cal) => {
            run.emcal_mm = grid.mean_error_mm(|m| cal.model.correct(m).receiver_in_transmitter);
            run.emcal_unguarded_mm =
                grid.mean_error_mm(|m| cal.model.correct_unlimited(m).receiver_in_transmitter);
            let inside = grid
                .measured
                .iter()
                .filter(|m| cal.model.correct(m).inside)
                .count();
            run.emcal_inside_share = inside as f64 / grid.measured.len().max(1) as f64;
            run.emcal_estimate_mm = cal.report.cv.estimated_accuracy_mm;
            run.emcal_degree = cal.report.cv.chosen_position.polynomial_degree();
            run.emcal_candidate = cal.report.cv.chosen_position.label();
            run.emcal_pose_factor = cal.model.region.pose_factor();
            let (true_mm, expected_mm): (Vec<f64>, Vec<f64>) = grid
                .measured
                .iter()
                .zip(&grid.truth)
                .map(|(m, t)| {
                    let c = cal.model.correct(m);
                    (
                        (c.receiver_in_transmitter.translation.vector - t.translation.vector).norm(),
                        c.expected_error_mm,
                    )
                })
                .unzip();
            run.emcal_rank_corr = spearman(&true_mm, &expected_mm);
            let mut ratio: Vec<f64> = true_mm
                .iter()
                .zip(&expected_mm)
                .map(|(t, e)| t / e)
                .filter(|r| r.is_finite())
                .collect();
            ratio.sort_by(f64::total_cmp);
            run.emcal_p90_ratio = ratio.get(ratio.len() * 9 / 10).copied().unwrap_or(f64::NAN);
            run.emcal_latency_ms = cal.report.latency.latency_ms;
        }
        Err(e) => run.emcal_error = Some(e.to_string()),
    }
    run.seconds = t.elapsed().as_secs_f64();
    if args.noise_truth
        && let Some((true_mm, estimated_mm)) = noise_against_truth(&rig, &[&v, &w])
    {
        run.noise_true_mm = true_mm;
        run.noise_estimated_mm = estimated_mm;
    }
    if args.one_sweep
        && let Ok(cal) = calibrate(&[&v.recording], &rig.nominal_setup(), latency(), &cal_options)
    {
        run.one_sweep_mm = grid.mean_error_mm(|m| cal.model.correct(m).receiver_in_transmitter);
    }
    run
}

/// The pairs' own noise (3-D RMS, mm) against the simulator's truth, and
/// emcal's estimate of it from the pairs the user's set-up gives: each
/// pair built with the rig's true clock and set-up, its error less the
/// error of the noise-free reading at its magnetic sample (matched by
/// host stamp).
fn noise_against_truth(rig: &Rig, recordings: &[&SimulatedRecording]) -> Option<(f64, f64)> {
    let (mut sum2, mut n) = (0.0, 0usize);
    let mut per_sweep: Vec<Vec<Pair>> = Vec::new();
    for rec in recordings {
        // through the true set-up (whose error is a function of place, not
        // noise); the estimator sees the pairs the user's set-up gives
        let exact = rig.true_clock_hybrid_pairs(rec, &rig.true_setup());
        let stamps: Vec<f64> = rec.magnetic_truth.iter().map(|m| m.t_host_s).collect();
        for p in &exact {
            // the magnetic samples are in time order
            let k = stamps.partition_point(|t| *t < p.t_s - 1e-9);
            let Some(mt) = rec
                .magnetic_truth
                .get(k)
                .filter(|m| (m.t_host_s - p.t_s).abs() <= 1e-9)
            else {
                continue;
            };
            let d = (p.measured.translation.vector - p.truth.translation.vector)
                - (mt.reading_noise_free.translation.vector - mt.receiver_in_transmitter.translation.vector);
            if d.iter().all(|v| v.is_finite()) {
                sum2 += d.norm_squared();
                n += 1;
            }
        }
        per_sweep.push(rig.true_clock_hybrid_pairs(rec, &rig.nominal_setup()));
    }
    let sweeps: Vec<&[Pair]> = per_sweep.iter().map(Vec::as_slice).collect();
    let (estimated_mm, _) = pair_noise_rms(&sweeps)?;
    (n > 0).then(|| ((sum2 / n as f64).sqrt(), estimated_mm))
}

/// Median, min and max of the finite values (NaN when none).
fn spread(values: impl IntoIterator<Item = f64>) -> (f64, f64, f64) {
    let mut v: Vec<f64> = values.into_iter().filter(|x| x.is_finite()).collect();
    if v.is_empty() {
        return (f64::NAN, f64::NAN, f64::NAN);
    }
    v.sort_by(f64::total_cmp);
    let n = v.len();
    let median = if n % 2 == 1 {
        v[n / 2]
    } else {
        0.5 * (v[n / 2 - 1] + v[n / 2])
    };
    (median, v[0], v[n - 1])
}

/// `median (min-max)` with `digits` decimals and `unit`; just the median
/// when all seeds agree to those decimals.
fn cell(values: impl IntoIterator<Item = f64>, digits: usize, unit: &str) -> String {
    let (m, lo, hi) = spread(values);
    let (lo_s, hi_s) = (format!("{lo:.digits$}"), format!("{hi:.digits$}"));
    if m.is_nan() {
        "-".into()
    } else if lo_s == hi_s {
        format!("{m:.digits$}{unit}")
    } else {
        format!("{m:.digits$}{unit} ({lo_s}-{hi_s})")
    }
}

fn degrees(runs: &[&Run], f: impl Fn(&Run) -> u32) -> String {
    runs.iter()
        .map(|r| f(r).to_string())
        .collect::<Vec<_>>()
        .join(",")
}

/// One row of the table, for the JSON output.
#[derive(Debug, Serialize)]
struct Summary {
    kind: &'static str,
    pattern: String,
    field: String,
    style: String,
    seeds: usize,
    /// [median, min, max] of each measure over the seeds.
    uncorrected_mm: [f64; 3],
    best_poly_mm: [f64; 3],
    paper_mm: [f64; 3],
    emcal_mm: [f64; 3],
    emcal_unguarded_mm: [f64; 3],
    emcal_inside_share: [f64; 3],
    emcal_estimate_mm: [f64; 3],
}

fn triple(values: impl IntoIterator<Item = f64>) -> [f64; 3] {
    let (m, lo, hi) = spread(values);
    [m, lo, hi]
}

fn main() -> anyhow::Result<()> {
    let args = Args::parse();
    let json = args
        .json
        .clone()
        .or_else(|| std::env::var_os("EMCAL_ACCURACY_JSON").map(PathBuf::from));
    let mut jobs = vec![];
    for &field in &args.fields {
        for &style in &args.styles {
            for &pattern in &args.patterns {
                for seed in 1..=args.seeds {
                    jobs.push((pattern, field, style, seed));
                }
            }
        }
    }
    let started = Instant::now();
    let next = std::sync::atomic::AtomicUsize::new(0);
    let results = std::sync::Mutex::new(vec![None; jobs.len()]);
    std::thread::scope(|s| {
        for _ in 0..args.jobs.max(1) {
            s.spawn(|| {
                loop {
                    let i = next.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
                    let Some(&(pattern, field, style, seed)) = jobs.get(i) else {
                        break;
                    };
                    let run = one_run(&args, pattern, field, style, seed);
                    eprintln!(
                        "[{:>3}/{}] {:?} {} {} seed {}: uncorrected {:.2}, best poly {:.2} (deg {}), paper {:.2} \
                         (deg {}), emcal {:.2} ({}, inside {:.0}%, estimate {:.2}){} in {:.1} s",
                        i + 1,
                        jobs.len(),
                        pattern,
                        run.field,
                        run.style,
                        seed,
                        run.uncorrected_mm,
                        run.best_poly_mm,
                        run.best_poly_degree,
                        run.paper_mm,
                        run.paper_degree,
                        run.emcal_mm,
                        run.emcal_candidate,
                        100.0 * run.emcal_inside_share,
                        run.emcal_estimate_mm,
                        run.emcal_error
                            .as_ref()
                            .map(|e| format!(" [emcal: {e}]"))
                            .unwrap_or_default(),
                        run.seconds
                    );
                    if let Ok(mut r) = results.lock() {
                        r[i] = Some(run);
                    }
                }
            });
        }
    });
    let runs: Vec<Run> = results
        .into_inner()
        .map_err(|_| anyhow::anyhow!("a worker panicked"))?
        .into_iter()
        .flatten()
        .collect();
    let elapsed_s = started.elapsed().as_secs_f64();

    let mut out = String::new();
    out.push_str(&format!(
        "Mean position error (mm) over the {} mm truth grid of the whole volume; median (min-max) over \
         seeds 1-{}; two sweeps at {} mm/s; noise x{}, set-up error x{}, EM {} Hz, optical {} Hz. Best poly / paper: free \
         polynomials, true latency, no guard. emcal: default pipeline, latency {}.\n\n",
        args.grid_spacing_mm,
        args.seeds,
        args.speed,
        args.noise_scale,
        args.setup_error_scale,
        args.em_rate_hz,
        args.optical_rate_hz,
        if args.latency_given { "given (the true one)" } else { "from the sweeps" }
    ));
    out.push_str(
        "| field | style | pattern | uncorrected | best poly | best deg | paper method | paper deg | emcal | \
         emcal, no guard | inside | estimate | emcal poly deg | spline chosen | rank corr. expected | p90 true/expected |\n",
    );
    out.push_str("|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|\n");
    let mut summaries = vec![];
    for &field in &args.fields {
        for &style in &args.styles {
            for &pattern in &args.patterns {
                let rs: Vec<&Run> = runs
                    .iter()
                    .filter(|r| {
                        r.pattern == format!("{pattern:?}")
                            && r.field == name(&field)
                            && r.style == name(&style)
                    })
                    .collect();
                if rs.is_empty() {
                    continue;
                }
                let col = |f: fn(&Run) -> f64| rs.iter().map(|r| f(r)).collect::<Vec<f64>>();
                out.push_str(&format!(
                    "| {} | {} | {:?} | {} | {} | {} | {} | {} | {} | {} | {} | {} | {} | {}/{} | {} | {} |\n",
                    name(&field),
                    name(&style),
                    pattern,
                    cell(col(|r| r.uncorrected_mm), 1, ""),
                    cell(col(|r| r.best_poly_mm), 2, ""),
                    degrees(&rs, |r| r.best_poly_degree),
                    cell(col(|r| r.paper_mm), 2, ""),
                    degrees(&rs, |r| r.paper_degree),
                    cell(col(|r| r.emcal_mm), 2, ""),
                    cell(col(|r| r.emcal_unguarded_mm), 2, ""),
                    cell(col(|r| 100.0 * r.emcal_inside_share), 0, "%"),
                    cell(col(|r| r.emcal_estimate_mm), 2, ""),
                    degrees(&rs, |r| r.emcal_degree),
                    rs.iter().filter(|r| r.emcal_candidate.starts_with("spline")).count(),
                    rs.len(),
                    cell(col(|r| r.emcal_rank_corr), 2, ""),
                    cell(col(|r| r.emcal_p90_ratio), 2, ""),
                ));
                summaries.push(Summary {
                    kind: "summary",
                    pattern: format!("{pattern:?}"),
                    field: name(&field),
                    style: name(&style),
                    seeds: rs.len(),
                    uncorrected_mm: triple(col(|r| r.uncorrected_mm)),
                    best_poly_mm: triple(col(|r| r.best_poly_mm)),
                    paper_mm: triple(col(|r| r.paper_mm)),
                    emcal_mm: triple(col(|r| r.emcal_mm)),
                    emcal_unguarded_mm: triple(col(|r| r.emcal_unguarded_mm)),
                    emcal_inside_share: triple(col(|r| r.emcal_inside_share)),
                    emcal_estimate_mm: triple(col(|r| r.emcal_estimate_mm)),
                });
            }
        }
    }
    let failed: usize = runs.iter().map(|r| r.grid_failed).sum();
    if failed > 0 {
        out.push_str(&format!(
            "\nWARNING: the tracker's solve failed at {failed} grid nodes\n"
        ));
    }
    out.push_str(&format!(
        "\n{} runs in {elapsed_s:.0} s ({} threads)\n",
        runs.len(),
        args.jobs.max(1)
    ));
    print!("{out}");

    if let Some(path) = json {
        emcal::io::write_atomic(&path, |w| {
            for r in &runs {
                serde_json::to_writer(&mut *w, r)?;
                writeln!(w)?;
            }
            for s in &summaries {
                serde_json::to_writer(&mut *w, s)?;
                writeln!(w)?;
            }
            Ok(())
        })
        .with_context(|| format!("cannot write {}", path.display()))?;
        eprintln!("wrote {}", path.display());
    }
    Ok(())
}
