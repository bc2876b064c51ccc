//! The wizard state machine driven through a session with the simulated rig
//! replayed as fast as possible: the full flow to a saved model, skipping
//! the latency step, discarding a sweep, a device closing mid-sweep, and the
//! verify step against a still rod.
//! Truth comes from the simulator (what the operator's recordings were, and
//! the static truth grid), not from the wizard itself.

use crate::common::mean_grid_error_mm;
use emcal::app::headless::{Driver, HeadlessOptions, run_simulated, sim_options};
use emcal::app::session::SimOperator;
use emcal::app::wizard::{Action, Capture, Cue, Level, RunState, Step, Wizard};
use emcal::core::pose::Pose;
use emcal::core::sample::{Recording, Tool};
use emcal::core::temporal::LatencyMethod;
use emcal::devices::replay::{Pacing, Replay};
use emcal::devices::sim::{Pattern, Rig};
use emcal::io::recording::read_recording;
use std::sync::Arc;
use std::time::Duration;

const TIMEOUT: Duration = Duration::from_secs(60);

/// Same samples, in order (poses compared on valid rows only: an invalid
/// row's pose is meaningless and files may store it as identity).
fn assert_same(a: &[emcal::core::sample::Sample], b: &[emcal::core::sample::Sample]) {
    assert_eq!(a.len(), b.len());
    for (x, y) in a.iter().zip(b) {
        assert_eq!((x.device, x.tool, x.valid), (y.device, y.tool, y.valid));
        assert_eq!(x.t_host_s, y.t_host_s);
        if x.valid {
            assert!(
                (x.tool_in_device.translation.vector - y.tool_in_device.translation.vector).norm() < 1e-9
            );
        }
    }
}

/// Mean truth-grid error (mm) before and after `correct`.
fn mean_grid_error(rig: &Rig, correct: impl Fn(&Pose) -> Pose) -> (f64, f64) {
    let grid = rig.truth_grid(20.0);
    (
        mean_grid_error_mm(&grid, |m| *m),
        mean_grid_error_mm(&grid, correct),
    )
}

/// A driver on the simulated rig, set up and at the latency step.
fn driver_at_latency(
    dir: &std::path::Path,
    seed: u64,
) -> (Driver, Arc<Rig>, emcal::devices::replay::ScriptHandle) {
    let opts = sim_options(seed);
    let rig = Arc::new(Rig::new(&opts));
    let mut d = Driver::new(Wizard::new(opts.volume), dir, TIMEOUT);
    let script = d
        .session
        .add_simulated_rig(rig.clone(), Pattern::C, 40.0, seed, Pacing::AsFastAsPossible);
    d.session.act(Action::SetSetup(rig.nominal_setup()));
    d.session.act(Action::Continue);
    assert_eq!(d.session.step(), Step::Latency);
    (d, rig, script)
}

/// What the simulated operator records for `cue` when started now.
fn expected_recording(d: &Driver, cue: Cue) -> Recording {
    let op = d.session.sim().unwrap();
    let t0 = op.script.progress.last_t_s() + 0.1;
    op.recording_for(cue, t0).unwrap()
}

/// The same sweep with the simulator's ground truth of every EM sample.
fn expected_truth(d: &Driver, cue: Cue) -> emcal::devices::sim::SimulatedRecording {
    let op = d.session.sim().unwrap();
    let t0 = op.script.progress.last_t_s() + 0.1;
    let seed = SimOperator::seed_for(op.seed, cue);
    op.rig.sweep_with_truth(op.pattern, op.speed_mm_s, seed, t0)
}

#[test]
fn full_headless_flow_saves_a_model_that_corrects_the_truth_grid() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("run");
    let mut opts = HeadlessOptions::new(&out);
    opts.seed = 3;
    opts.timeout = TIMEOUT;
    let o = run_simulated(&opts).unwrap();
    for f in ["model.json", "report.json", "V.csv", "W.csv", "latency.csv"] {
        assert!(out.join(f).is_file(), "{f} missing");
    }
    let model = emcal::io::model::load_model(&o.model).unwrap();
    // The latency came from the in-place strokes; the simulator's is 28 ms.
    assert_eq!(model.report.latency.method, LatencyMethod::InPlace);
    assert!((o.latency_ms - 28.0).abs() < 2.0, "latency {}", o.latency_ms);
    // The recordings on disk are what the simulated operator did, sample for sample.
    let rig = Rig::new(&sim_options(3));
    let v = read_recording(&out.join("V.csv")).unwrap();
    let (n_rx, _) = v.count(Tool::Receiver);
    assert!(n_rx > 300, "{n_rx} receiver samples in V");
    let w = read_recording(&out.join("W.csv")).unwrap();
    assert_ne!(
        v.samples.first().map(|s| s.t_host_s),
        w.samples.first().map(|s| s.t_host_s)
    );
    // The model corrects the simulator's static truth grid.
    let (before, after) = mean_grid_error(&rig, |m| model.model.correct(m).receiver_in_transmitter);
    assert!(before > 10.0, "uncorrected {before}");
    assert!(after < before / 4.0, "corrected {after} vs uncorrected {before}");
    // ... exactly as well as the engine does on the same recordings without the wizard.
    let latency = read_recording(&out.join("latency.csv")).unwrap();
    let options = emcal::core::calibration::CalibrationOptions {
        volume: Some(sim_options(3).volume),
        ..Default::default()
    };
    let direct = emcal::core::calibration::calibrate(
        &[&v, &w],
        &rig.nominal_setup(),
        emcal::core::calibration::LatencySource::Dedicated(&latency),
        &options,
    )
    .unwrap();
    let (_, after_direct) = mean_grid_error(&rig, |m| direct.model.correct(m).receiver_in_transmitter);
    assert!(
        (after - after_direct).abs() < 1e-6,
        "wizard {after} vs direct {after_direct}"
    );
}

#[test]
fn sweeps_record_exactly_what_the_operator_did_and_show_live_measures() {
    let dir = tempfile::tempdir().unwrap();
    let (mut d, _rig, script) = driver_at_latency(dir.path(), 5);
    d.session.act(Action::SkipLatency);
    assert_eq!(d.session.step(), Step::SweepV);
    let expected = expected_recording(&d, Cue::Sweep(Capture::V));
    let truth = expected_truth(&d, Cue::Sweep(Capture::V));
    assert_eq!(truth.recording.samples, expected.samples);
    d.capture(&script).unwrap();
    assert_eq!(d.session.step(), Step::SweepW);
    let v = d.session.wizard.capture(Capture::V).unwrap();
    assert_eq!(v.run, RunState::Finished);
    assert_eq!(v.recording.samples, expected.samples);
    let on_disk = read_recording(&d.session.recording_path(Capture::V)).unwrap();
    assert_same(&on_disk.samples, &expected.samples);
    // Live measures: elapsed time spans the recording, the speed is near the operator's 40 mm/s,
    // the volume is covered and a running estimate was made.
    let span = expected.samples.last().unwrap().t_host_s - expected.samples[0].t_host_s;
    assert!(
        (v.elapsed_s - span).abs() < 0.5,
        "elapsed {} vs {span}",
        v.elapsed_s
    );
    let speed = v.speed.speed_mm_s.unwrap();
    assert!((15.0..100.0).contains(&speed), "speed {speed}");
    // Coverage shows where the rod truly went (the simulator's ground truth),
    // not where the distorted EM readings put it (~20 mm off on this rig).
    let covered = |points: &mut dyn Iterator<Item = [f64; 3]>| {
        let mut grid = emcal::core::coverage::CoverageGrid::new(
            v.coverage.volume,
            emcal::core::coverage::CoverageGrid::DEFAULT_CELL_MM,
        );
        for p in points {
            grid.add(p);
        }
        grid.counts.iter().map(|c| *c > 0).collect::<Vec<bool>>()
    };
    let jaccard = |a: &[bool], b: &[bool]| {
        let both = a.iter().zip(b).filter(|(x, y)| **x && **y).count() as f64;
        let either = a.iter().zip(b).filter(|(x, y)| **x || **y).count() as f64;
        both / either.max(1.0)
    };
    let shown: Vec<bool> = v.coverage.counts.iter().map(|c| *c > 0).collect();
    let truth = covered(&mut truth.magnetic_truth.iter().map(|m| {
        let p = m.receiver_in_transmitter.translation.vector;
        [p.x, p.y, p.z]
    }));
    let readings = covered(
        &mut expected
            .samples
            .iter()
            .filter(|s| s.tool == Tool::Receiver && s.valid)
            .map(|s| {
                let p = s.tool_in_device.translation.vector;
                [p.x, p.y, p.z]
            }),
    );
    let (j_truth, j_readings) = (jaccard(&shown, &truth), jaccard(&shown, &readings));
    eprintln!("coverage cells: Jaccard {j_truth:.2} with the truth, {j_readings:.2} with the EM readings");
    // (0.86 here: cells the path only grazes differ between the 20 Hz optical
    // and 40 Hz truth samples)
    assert!(j_truth > 0.8, "cells shown vs truly swept: {j_truth:.2}");
    assert!(
        j_readings < j_truth - 0.2,
        "vs EM readings {j_readings:.2}, truth {j_truth:.2}"
    );
    assert!(v.coverage_fraction() > 0.05, "coverage {}", v.coverage_fraction());
    let est = v.estimate.expect("a running estimate");
    assert!(est.accuracy_mm > 0.0 && est.accuracy_mm < 10.0, "{est:?}");
    assert!(v.pairs > 300);
}

#[test]
fn skipping_latency_lets_the_sweeps_estimate_it() {
    let dir = tempfile::tempdir().unwrap();
    let mut opts = HeadlessOptions::new(dir.path());
    opts.seed = 4;
    opts.skip_latency = true;
    opts.timeout = TIMEOUT;
    let o = run_simulated(&opts).unwrap();
    let model = emcal::io::model::load_model(&o.model).unwrap();
    assert_eq!(model.report.latency.method, LatencyMethod::FromSweep);
    assert!(!dir.path().join("latency.csv").exists());
    assert_eq!(o.recordings.len(), 2);
}

#[test]
fn discarding_a_sweep_starts_it_again_with_an_empty_file() {
    let dir = tempfile::tempdir().unwrap();
    let (mut d, _rig, script) = driver_at_latency(dir.path(), 6);
    d.session.act(Action::SkipLatency);
    // First attempt: record it all, then discard while still running.
    let before = script.progress.finished_segments();
    d.session.act(Action::Start);
    d.until("the first attempt", |_| {
        script.progress.finished_segments() > before
    })
    .unwrap();
    d.session.drain();
    assert!(d.session.wizard.capture(Capture::V).unwrap().magnetic_valid > 100);
    d.session.act(Action::Discard);
    let v = d.session.wizard.capture(Capture::V).unwrap();
    assert_eq!(
        (v.run, v.recording.samples.len(), v.discarded),
        (RunState::Ready, 0, 1)
    );
    let path = d.session.recording_path(Capture::V);
    assert_eq!(read_recording(&path).unwrap().samples.len(), 0);
    // Second attempt: the file holds exactly that attempt.
    let expected = expected_recording(&d, Cue::Sweep(Capture::V));
    d.capture(&script).unwrap();
    assert_same(&read_recording(&path).unwrap().samples, &expected.samples);
    assert_eq!(d.session.step(), Step::SweepW);
}

#[test]
fn a_device_closing_mid_sweep_warns_and_keeps_the_samples() {
    let dir = tempfile::tempdir().unwrap();
    let opts = sim_options(7);
    let rig = Rig::new(&opts);
    let mut d = Driver::new(Wizard::new(opts.volume), dir.path(), TIMEOUT);
    d.session.act(Action::SetSetup(rig.nominal_setup()));
    d.session.act(Action::Continue);
    d.session.act(Action::SkipLatency);
    d.session.act(Action::Start);
    // The device delivers half a sweep, then its stream ends (unplugged).
    let mut rec = rig.sweep(Pattern::C, 40.0, 70, 0.0);
    rec.samples.truncate(rec.samples.len() / 2);
    d.session.add_device(Box::new(Replay::recording(
        "EM + optical replay",
        rec.clone(),
        Pacing::AsFastAsPossible,
    )));
    d.until("the device to close", |s| !s.any_device_open()).unwrap();
    let w = &d.session.wizard;
    assert_eq!(w.step(), Step::SweepV);
    let v = w.capture(Capture::V).unwrap();
    assert_eq!(v.run, RunState::Paused);
    assert_eq!(v.recording.samples, rec.samples);
    let warning = w
        .notices
        .iter()
        .find(|n| n.level == Level::Error)
        .expect("a warning");
    assert!(
        warning.text.contains("stopped during sweep V"),
        "{}",
        warning.text
    );
    assert!(warning.text.contains("kept"), "{}", warning.text);
    let on_disk = read_recording(&d.session.recording_path(Capture::V)).unwrap();
    assert_same(&on_disk.samples, &rec.samples);
    // The operator can still finish with what was kept.
    d.session.act(Action::Stop);
    assert_eq!(d.session.step(), Step::SweepW);
}

#[test]
fn the_operator_seeds_differ_per_cue() {
    let s = [
        Cue::LatencyStrokes,
        Cue::Sweep(Capture::V),
        Cue::Sweep(Capture::W),
    ]
    .map(|c| SimOperator::seed_for(1, c));
    assert!(s[0] != s[1] && s[1] != s[2] && s[0] != s[2]);
}

#[test]
fn verify_compares_the_corrected_pose_with_the_optical_truth_of_a_still_rod() {
    let dir = tempfile::tempdir().unwrap();
    let (mut d, rig, script) = driver_at_latency(dir.path(), 8);
    d.session.act(Action::SkipLatency);
    d.capture(&script).unwrap();
    d.capture(&script).unwrap();
    d.until("the compute step", |s| !s.wizard.computing).unwrap();
    assert_eq!(d.session.step(), Step::Review);
    d.session.act(Action::Verify);
    assert_eq!(d.session.step(), Step::Verify);
    // The rod clamped at the interior grid node where the distortion is
    // largest; the simulator knows where it truly is.
    let grid = rig.truth_grid(20.0);
    let cal = d.session.wizard.calibration.clone().unwrap();
    let (node, uncorrected) = grid
        .measured
        .iter()
        .zip(&grid.truth)
        .filter(|(m, _)| cal.model.correct(m).inside)
        .map(|(m, t)| (t, (m.translation.vector - t.translation.vector).norm()))
        .max_by(|a, b| a.1.total_cmp(&b.1))
        .unwrap();
    assert!(uncorrected > 10.0, "{uncorrected}");
    let t0 = script.progress.last_t_s() + 1.0;
    let still = rig.static_recording(node, 3.0, 81, t0).recording;
    d.session.add_device(Box::new(Replay::recording(
        "rod held still",
        still,
        Pacing::AsFastAsPossible,
    )));
    d.until("40 verified readings", |s| {
        s.wizard.verify.recent_errors_mm.len() >= 40
    })
    .unwrap();
    let v = &d.session.wizard.verify;
    // the optical truth it shows is where the rod is (optical noise 0.35 mm)
    let o = v.optical_mm.unwrap();
    let at = node.translation.vector;
    let off = ((o[0] - at.x).powi(2) + (o[1] - at.y).powi(2) + (o[2] - at.z).powi(2)).sqrt();
    assert!(off < 1.5, "optical truth {off} mm away");
    assert_eq!(v.inside, Some(true));
    // corrected readings: within EM noise (1.8 mm RMS) of the truth, and far
    // better than uncorrected there
    let mean = v.mean_recent_error_mm().unwrap();
    assert!(mean < 4.0, "corrected {mean} mm");
    assert!(
        mean < 0.25 * v.uncorrected_error_mm.unwrap(),
        "{mean} vs {:?}",
        v.uncorrected_error_mm
    );
    d.session.act(Action::FinishVerify);
    assert_eq!(d.session.step(), Step::Save);
}
