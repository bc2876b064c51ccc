//! The rig step (`core::handeye`, `emcal rig`) against the simulator's
//! truth: the two fixed transforms from 20 s of turns near the transmitter
//! on both fields and several seeds, the whole calibration with them
//! against the one with the true transforms, turns about one axis only
//! flagged as too poor, and the command line (setup JSON that `fit` reads,
//! no overwrite without `--force`, poor rotations refused).

use crate::common::{emcal, p, stderr};
use emcal::core::handeye::{RigOptions, estimate_rig, pose_difference};
use emcal::core::hybrid::Setup;
use emcal::devices::sim::{FieldKind, Pattern, Rig, RigTurns, SimOptions};

fn rig_on(field: FieldKind, seed: u64) -> Rig {
    Rig::new(&SimOptions {
        seed,
        metal: field.metal(),
        ..SimOptions::default()
    })
}

/// Errors of an estimated set-up against the rig's true one: (mm, deg) of
/// the transmitter in the generator marker and of the receiver in the stylus marker.
fn errors(rig: &Rig, s: &Setup) -> [(f64, f64); 2] {
    let t = rig.true_setup();
    [
        pose_difference(
            &s.transmitter_in_generator_marker,
            &t.transmitter_in_generator_marker,
        ),
        pose_difference(&s.receiver_in_stylus_marker, &t.receiver_in_stylus_marker),
    ]
}

#[test]
fn twenty_seconds_of_turns_give_both_transforms_within_0_3_mm_and_0_15_deg() {
    let mut worst = (0.0f64, 0.0f64);
    for field in [FieldKind::Default, FieldKind::Harder] {
        for seed in 1..=4 {
            let rig = rig_on(field, seed);
            let rec = rig.rig_recording(RigTurns::All, 1000 + seed, 0.0);
            let est = estimate_rig(&rec, &RigOptions::default()).unwrap();
            let r = &est.report;
            assert!(!r.poor, "{field:?} seed {seed}: {:?}", r.warnings);
            assert!(r.duration_s > 19.0, "{}", r.duration_s);
            assert!((r.latency_ms - 28.0).abs() < 0.5, "latency {}", r.latency_ms);
            assert!(r.missing_axes.is_empty(), "{:?}", r.axis_spread_deg);
            for (mm, deg) in errors(&rig, &est.setup) {
                eprintln!("{field:?} seed {seed}: {mm:.3} mm {deg:.3} deg");
                worst = (worst.0.max(mm), worst.1.max(deg));
                assert!(
                    mm <= 0.3 && deg <= 0.15,
                    "{field:?} seed {seed}: {mm} mm, {deg} deg"
                );
            }
            // residuals at the trackers' noise (EM 1.8 mm, 0.3 deg RMS)
            assert!(r.residual_rms_mm < 2.5 && r.residual_rms_deg < 0.45, "{r:?}");
        }
    }
    eprintln!("worst: {:.3} mm, {:.3} deg", worst.0, worst.1);
}

#[test]
fn turns_about_one_axis_are_flagged_too_poor_not_answered_silently() {
    for seed in [1, 2] {
        let rig = rig_on(FieldKind::Default, seed);
        let rec = rig.rig_recording(RigTurns::One, 2000 + seed, 0.0);
        let est = estimate_rig(&rec, &RigOptions::default()).unwrap();
        let r = &est.report;
        assert!(r.poor, "seed {seed}: {r:?}");
        assert!(r.warnings[0].contains("too poor"), "{:?}", r.warnings);
        assert!(r.missing_axes.contains(&"x".to_string()) && r.missing_axes.contains(&"y".to_string()));
        assert!(
            !r.missing_axes.contains(&"z".to_string()),
            "{:?}",
            r.axis_spread_deg
        );
        assert!(r.principal_spread_deg[2] < 5.0, "{:?}", r.principal_spread_deg);
        // the standard errors say how loose the transforms are: beyond the
        // flag's limits, and the actual errors within three of them
        let [x, y] = errors(&rig, &est.setup);
        assert!(
            r.transmitter_sigma_mm > 0.3 && x.0 <= 3.0 * r.transmitter_sigma_mm,
            "{r:?} {x:?}"
        );
        assert!(
            r.receiver_sigma_deg > 0.1 && y.1 <= 3.0 * r.receiver_sigma_deg,
            "{r:?} {y:?}"
        );
    }
}

fn grid_error(rig: &Rig, setup: &Setup, seed: u64) -> f64 {
    rig.calibrated_grid_error_mm(setup, Pattern::C, seed).unwrap()
}

#[test]
fn the_calibration_with_the_rig_transforms_is_within_10_percent_of_the_one_with_the_true_ones() {
    for (field, seed) in [
        (FieldKind::Default, 1),
        (FieldKind::Default, 3),
        (FieldKind::Harder, 2),
    ] {
        let rig = rig_on(field, seed);
        let rec = rig.rig_recording(RigTurns::All, 1000 + seed, 0.0);
        let est = estimate_rig(&rec, &RigOptions::default()).unwrap();
        let with_estimate = grid_error(&rig, &est.setup, seed);
        let with_truth = grid_error(&rig, &rig.true_setup(), seed);
        eprintln!(
            "{field:?} seed {seed}: {with_estimate:.3} mm with the rig's transforms, {with_truth:.3} with the true ones"
        );
        assert!(
            with_estimate <= 1.1 * with_truth,
            "{field:?} seed {seed}: {with_estimate} mm against {with_truth} mm"
        );
    }
}

#[test]
fn a_given_latency_is_used_as_is() {
    let rig = rig_on(FieldKind::Default, 5);
    let rec = rig.rig_recording(RigTurns::All, 1005, 0.0);
    let options = RigOptions {
        clock: Some(emcal::core::clock::ClockCorrection::from_latency_s(0.028)),
        ..RigOptions::default()
    };
    let est = estimate_rig(&rec, &options).unwrap();
    assert!(!est.report.latency_estimated);
    assert_eq!(est.report.latency_ms, 28.0);
    for (mm, deg) in errors(&rig, &est.setup) {
        assert!(mm <= 0.3 && deg <= 0.15, "{mm} mm, {deg} deg");
    }
}

#[test]
fn emcal_rig_writes_a_setup_that_fit_reads_and_never_overwrites_without_force() {
    let dir = tempfile::tempdir().unwrap();
    let sim = dir.path().join("sim");
    let o = emcal(&["simulate", "--pattern", "C", "--seed", "3", "--out", p(&sim)]);
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    let out = dir.path().join("setup.json");
    let report = dir.path().join("rig.json");
    let rig_csv = sim.join("rig.csv");
    let args = [
        "rig",
        "--recording",
        p(&rig_csv),
        "--out",
        p(&out),
        "--report",
        p(&report),
    ];
    let o = emcal(&args);
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    let text = stderr(&o);
    assert!(
        text.contains("residuals:") && text.contains("rotation spread"),
        "{text}"
    );
    let estimated = emcal::io::setup::read_setup(&out).unwrap();
    let truth = emcal::io::setup::read_setup(&sim.join("truth").join("setup_true.json")).unwrap();
    for (a, b) in [
        (
            estimated.transmitter_in_generator_marker,
            truth.transmitter_in_generator_marker,
        ),
        (
            estimated.receiver_in_stylus_marker,
            truth.receiver_in_stylus_marker,
        ),
    ] {
        let (mm, deg) = pose_difference(&a, &b);
        assert!(mm <= 0.3 && deg <= 0.15, "{mm} mm, {deg} deg");
    }
    let r: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&report).unwrap()).unwrap();
    assert_eq!(r["poor"], serde_json::Value::Bool(false));
    // the file is a setup `fit` reads
    let model = dir.path().join("model.json");
    let o = emcal(&[
        "fit",
        "--setup",
        p(&out),
        "--recording",
        p(&sim.join("V.csv")),
        "--recording",
        p(&sim.join("W.csv")),
        "--out",
        p(&model),
    ]);
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    // an existing output is refused, and kept, unless --force
    let before = std::fs::read(&out).unwrap();
    std::fs::write(&out, "keep me").unwrap();
    let o = emcal(&args);
    assert_eq!(o.status.code(), Some(1));
    assert!(stderr(&o).contains("already exists"), "{}", stderr(&o));
    assert_eq!(std::fs::read_to_string(&out).unwrap(), "keep me");
    let mut forced = args.to_vec();
    forced.push("--force");
    let o = emcal(&forced);
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    assert_eq!(std::fs::read(&out).unwrap(), before, "same recording, same setup");
}

#[test]
fn emcal_rig_refuses_turns_about_one_axis_unless_allowed() {
    let dir = tempfile::tempdir().unwrap();
    let sim = dir.path().join("sim");
    let o = emcal(&[
        "simulate",
        "--pattern",
        "A",
        "--seed",
        "4",
        "--rig-turns",
        "one",
        "--out",
        p(&sim),
    ]);
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    let out = dir.path().join("setup.json");
    let rig_csv = sim.join("rig.csv");
    let args = ["rig", "--recording", p(&rig_csv), "--out", p(&out)];
    let o = emcal(&args);
    assert_eq!(o.status.code(), Some(1));
    let text = stderr(&o);
    assert!(
        text.contains("too poor") && text.contains("--allow-poor"),
        "{text}"
    );
    assert!(!out.exists());
    let mut allowed = args.to_vec();
    allowed.push("--allow-poor");
    let o = emcal(&allowed);
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    assert!(emcal::io::setup::read_setup(&out).is_ok());
    // a recording without optical data is named
    let em_only = dir.path().join("em.csv");
    let text = std::fs::read_to_string(sim.join("rig.csv")).unwrap();
    let kept: Vec<&str> = text.lines().filter(|l| !l.contains("optical")).collect();
    std::fs::write(&em_only, kept.join("\n") + "\n").unwrap();
    let o = emcal(&[
        "rig",
        "--recording",
        p(&em_only),
        "--out",
        p(&dir.path().join("x.json")),
    ]);
    assert_eq!(o.status.code(), Some(1));
    assert!(stderr(&o).contains("em.csv"), "{}", stderr(&o));
}
