//! Issue 2's accuracy checks on the simulator (paper's set-up: two sweeps
//! at ~40 mm/s, latency estimated from the sweeps): the truth grid's error
//! after correction per pattern A-E, the trend of the paper's Table 2, the
//! estimated accuracy against the true error, and pattern A's guard. The
//! truth is the simulator's own grid (true receiver poses), not the engine.

use crate::common::mean_grid_error_mm;
use emcal::core::calibration::{Calibration, CalibrationOptions, LatencySource, calibrate};
use emcal::devices::sim::{Pattern, Rig, SimOptions, TruthGrid};

struct Outcome {
    cal: Calibration,
    before_mm: f64,
    after_mm: f64,
}

fn distance(a: &emcal::core::pose::Pose, b: &emcal::core::pose::Pose) -> f64 {
    (a.translation.vector - b.translation.vector).norm()
}

/// The check: the estimated accuracy within 50% of the true error.
fn assert_fair_estimate(cal: &Calibration, true_mm: f64, what: &str) {
    let est = cal.report.cv.estimated_accuracy_mm;
    assert!(
        (est - true_mm).abs() <= 0.5 * true_mm,
        "{what}: estimate {est} vs true {true_mm}"
    );
}

fn run(rig: &Rig, grid: &TruthGrid, pattern: Pattern, seed: u64) -> Outcome {
    let v = rig.sweep(pattern, 40.0, 2 * seed, 0.0);
    let t1 = v.samples.iter().map(|s| s.t_host_s).fold(0.0, f64::max) + 5.0;
    let w = rig.sweep(pattern, 40.0, 2 * seed + 1, t1);
    let cal = calibrate(
        &[&v, &w],
        &rig.nominal_setup(),
        LatencySource::FromSweeps,
        &CalibrationOptions::default(),
    )
    .unwrap();
    let before_mm = mean_grid_error_mm(grid, |m| *m);
    let after_mm = mean_grid_error_mm(grid, |m| cal.model.correct(m).receiver_in_transmitter);
    eprintln!(
        "pattern {pattern:?}: {before_mm:.2} -> {after_mm:.3} mm, degree {}, estimate {:.3} mm (eq. 18 {:.3}), \
         latency {:.1} +/- {:.1} ms",
        cal.report.cv.chosen_position.polynomial_degree(),
        cal.report.cv.estimated_accuracy_mm,
        cal.report.cv.eq18_position_mm,
        cal.report.latency.latency_ms,
        cal.report.latency.sigma_ms
    );
    Outcome {
        cal,
        before_mm,
        after_mm,
    }
}

#[test]
fn patterns_a_to_e_follow_the_papers_trend_and_c_meets_the_target() {
    let rig = Rig::new(&SimOptions::default());
    let grid = rig.truth_grid(20.0);
    let out: Vec<Outcome> = [Pattern::A, Pattern::B, Pattern::C, Pattern::D, Pattern::E]
        .map(|p| run(&rig, &grid, p, 1))
        .into();
    let [a, b, c, d, e] = [&out[0], &out[1], &out[2], &out[3], &out[4]];
    // the paper's headline: 15-30 mm uncorrected, <= 1.2 mm after a 35 s pattern C, >= 15x better
    assert!(
        (15.0..=30.0).contains(&c.before_mm),
        "uncorrected {}",
        c.before_mm
    );
    assert!(c.after_mm <= 1.2, "pattern C corrected {} mm", c.after_mm);
    assert!(c.before_mm / c.after_mm >= 15.0);
    // more coverage: lower error (Table 2), allowing 0.1 mm of noise among the dense patterns
    assert!(a.after_mm > b.after_mm && b.after_mm > c.after_mm);
    assert!(d.after_mm <= c.after_mm + 0.1 && e.after_mm <= d.after_mm + 0.1);
    // ... and a chosen degree that does not fall
    let deg = |o: &Outcome| o.cal.report.cv.chosen_position.polynomial_degree();
    assert!(
        deg(b) <= deg(c) && deg(c) <= deg(d) && deg(d) <= deg(e),
        "degrees {:?}",
        out.iter().map(deg).collect::<Vec<_>>()
    );
    assert!(deg(e) >= 3);
    // the estimated accuracy is a fair guide for the dense patterns (within 50%)
    for (o, what) in [(c, "C"), (d, "D"), (e, "E")] {
        assert_fair_estimate(&o.cal, o.after_mm, what);
    }
}

#[test]
fn pattern_c_meets_the_target_on_more_seeds() {
    // seed 1 is checked above with the other patterns; seeds 2-4 here
    // (README gives seeds 1-8: 1.00-1.09 mm, estimate 1.01-1.63x)
    let rig = Rig::new(&SimOptions::default());
    let grid = rig.truth_grid(20.0);
    for seed in 2..=4 {
        let c = run(&rig, &grid, Pattern::C, seed);
        assert!(c.after_mm <= 1.2, "seed {seed}: corrected {} mm", c.after_mm);
        assert!(c.before_mm / c.after_mm >= 15.0, "seed {seed}");
        assert_fair_estimate(&c.cal, c.after_mm, &format!("C seed {seed}"));
    }
}

#[test]
fn one_sweep_k_fold_estimates_the_accuracy_within_half() {
    // a single sweep is cross-validated on spatial blocks (K-fold); its
    // estimate must be as fair a guide as the 2-fold one
    let rig = Rig::new(&SimOptions::default());
    let grid = rig.truth_grid(20.0);
    for pattern in [Pattern::D, Pattern::E] {
        let v = rig.sweep(pattern, 40.0, 2, 0.0);
        let cal = calibrate(
            &[&v],
            &rig.nominal_setup(),
            LatencySource::FromSweeps,
            &CalibrationOptions::default(),
        )
        .unwrap();
        assert!(matches!(
            cal.report.cv.scheme,
            emcal::core::selection::CvScheme::KFold { .. }
        ));
        let after = mean_grid_error_mm(&grid, |m| cal.model.correct(m).receiver_in_transmitter);
        eprintln!(
            "one sweep {pattern:?}: true {after:.3} mm, estimate {:.3} mm",
            cal.report.cv.estimated_accuracy_mm
        );
        assert!(after < 1.5, "{pattern:?}: {after} mm");
        assert_fair_estimate(&cal, after, &format!("one sweep {pattern:?}"));
    }
}

#[test]
fn pattern_a_is_never_worse_than_uncorrected_where_it_claims_validity_and_warns() {
    let rig = Rig::new(&SimOptions::default());
    let grid = rig.truth_grid(20.0);
    let a = run(&rig, &grid, Pattern::A, 1);
    let mut inside = 0;
    for (m, t) in grid.measured.iter().zip(&grid.truth) {
        let c = a.cal.model.correct(m);
        if c.inside {
            inside += 1;
            assert!(distance(&c.receiver_in_transmitter, t) <= distance(m, t) + 1e-9);
        }
    }
    assert!(
        inside < grid.truth.len() / 4,
        "{inside} of {} grid nodes claimed inside",
        grid.truth.len()
    );
    assert!(
        a.cal.report.warnings.iter().any(|w| w.contains("coverage")),
        "warnings: {:?}",
        a.cal.report.warnings
    );
}

#[test]
fn latency_from_the_sweeps_alone_costs_under_ten_percent_of_accuracy() {
    let rig = Rig::new(&SimOptions::default());
    let grid = rig.truth_grid(20.0);
    let v = rig.sweep(Pattern::C, 40.0, 2, 0.0);
    let t1 = v.samples.iter().map(|s| s.t_host_s).fold(0.0, f64::max) + 5.0;
    let w = rig.sweep(Pattern::C, 40.0, 3, t1);
    let error_with = |latency: LatencySource| {
        let cal = calibrate(
            &[&v, &w],
            &rig.nominal_setup(),
            latency,
            &CalibrationOptions::default(),
        )
        .unwrap();
        let after = mean_grid_error_mm(&grid, |m| cal.model.correct(m).receiver_in_transmitter);
        (after, cal.report.latency)
    };
    // the simulator's true latency (28 ms, no drift) against the sweeps' own estimate
    let (truth_mm, _) = error_with(LatencySource::FixedMs(28.0));
    let (sweep_mm, report) = error_with(LatencySource::FromSweeps);
    eprintln!(
        "true latency: {truth_mm:.3} mm; from the sweeps ({:.1} +/- {:.1} ms): {sweep_mm:.3} mm",
        report.latency_ms, report.sigma_ms
    );
    assert!(sweep_mm <= 1.1 * truth_mm, "{sweep_mm} vs {truth_mm}");
    // and the reported uncertainty covers the truth
    assert!((report.latency_ms - 28.0).abs() <= 2.0 * report.sigma_ms.max(0.5));
}

#[test]
fn a_long_metal_free_recording_recovers_a_50_ppm_clock_drift_within_10_ppm() {
    use emcal::core::temporal::{LatencyOptions, estimate_dedicated};
    use emcal::devices::sim::LatencyKind;
    // drift needs a long baseline: 90 s of fast varied motion without metal
    let rig = Rig::new(&SimOptions {
        drift_ppm: 50.0,
        metal_free_latency_s: 90.0,
        ..SimOptions::default()
    });
    let rec = rig.latency_recording(LatencyKind::MetalFree, 7, 0.0);
    let r = estimate_dedicated(&rec, &rig.nominal_setup(), &LatencyOptions::default()).unwrap();
    eprintln!(
        "drift {:.1} +/- {:.1} ppm, latency {:.3} ms at t_ref {:.1} s",
        r.drift_ppm, r.drift_sigma_ppm, r.latency_ms, r.t_ref_s
    );
    assert!((r.drift_ppm - 50.0).abs() <= 10.0, "drift {}", r.drift_ppm);
    // the lag at t = 0, the simulator's reference time, is the true 28 ms
    let lag_at_0_ms = r.latency_ms - r.drift_ppm * 1e-6 * r.t_ref_s * 1e3;
    assert!((lag_at_0_ms - 28.0).abs() <= 0.5, "{lag_at_0_ms}");
}
