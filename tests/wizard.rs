//! The wizard state machine driven through a session with the simulated rig
//! replayed as fast as possible: the full flow to a saved model, skipping
//! the latency step, discarding a sweep, a device closing mid-sweep, and the
//! verify step against a still rod.
//! Truth comes from the simulator (what the operator's recordings were, and
//! the static truth grid), not from the wizard itself.

use crate::common::mean_grid_error_mm;
use emcal::app::headless::{Driver, HeadlessOptions, run_simulated, sim_options};
use emcal::app::session::{
    SaveOutcome, SimOperator, new_session_dir, next_session_dir, save_outputs, sessions_root,
};
use emcal::app::wizard::{
    Action, Capture, Confirm, Cue, Effect, EstimateJob, Event, Level, RunState, RunningAccuracy, SaveJob,
    Step, Wizard,
};
use emcal::core::pose::Pose;
use emcal::core::sample::{Recording, Tool};
use emcal::core::temporal::LatencyMethod;
use emcal::devices::replay::{Pacing, Replay};
use emcal::devices::sim::{Pattern, Rig};
use emcal::io::recording::read_recording;
use std::path::PathBuf;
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
    assert_eq!(d.session.step(), Step::Rig);
    d.session.act(Action::SkipRig);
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
    // Sweep V alone has no accuracy estimate: it is scored as the final fit
    // is, each sweep predicting the other, so it starts in sweep V'.
    assert!(v.estimate.is_none());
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
    // Discard asks first; until the yes nothing is lost.
    d.session.act(Action::Discard);
    assert!(matches!(
        d.session.wizard.pending,
        Some(Confirm::Discard(Capture::V))
    ));
    assert!(d.session.wizard.capture(Capture::V).unwrap().magnetic_valid > 100);
    d.session.act(Action::Cancel);
    assert!(d.session.wizard.pending.is_none());
    assert!(d.session.wizard.capture(Capture::V).unwrap().magnetic_valid > 100);
    d.session.act(Action::Discard);
    d.session.act(Action::Confirm);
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
    d.session.act(Action::SkipRig);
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
        Cue::RigTurns,
    ]
    .map(|c| SimOperator::seed_for(1, c));
    for i in 0..s.len() {
        for j in 0..i {
            assert_ne!(s[i], s[j], "cues {i} and {j}");
        }
    }
}

#[test]
fn verify_compares_the_corrected_pose_with_the_optical_truth_of_a_still_rod() {
    let dir = tempfile::tempdir().unwrap();
    let (mut d, rig, script) = driver_at_latency(dir.path(), 8);
    d.session.act(Action::SkipLatency);
    d.capture(&script).unwrap();
    d.capture(&script).unwrap();
    d.until("the compute step", |s| !s.wizard.computing()).unwrap();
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
    // the optical truth it shows is where the rod is (optical noise 0.35 mm
    // per axis on one sample, plus the held rod's own offset: the mean over
    // a second sits 1.3 mm from the node on this seed)
    let o = v.optical_mm.unwrap();
    let at = node.translation.vector;
    let off = ((o[0] - at.x).powi(2) + (o[1] - at.y).powi(2) + (o[2] - at.z).powi(2)).sqrt();
    assert!(off < 2.0, "optical truth {off} mm away");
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
    // The still rod gave one verified point (static detection), with the
    // same honest numbers: near the optical truth, far better than without.
    let points = &d.session.wizard.verify.points;
    assert_eq!(points.len(), 1, "{points:?}");
    let p = points[0];
    let off = ((p.optical_mm[0] - at.x).powi(2)
        + (p.optical_mm[1] - at.y).powi(2)
        + (p.optical_mm[2] - at.z).powi(2))
    .sqrt();
    assert!(off < 1.5, "point {off} mm from the node");
    assert!(p.inside);
    assert!(
        p.error_mm < 2.0,
        "mean corrected error of a still reading {}",
        p.error_mm
    );
    assert!(p.uncorrected_error_mm > 10.0);
    d.session.act(Action::FinishVerify);
    assert_eq!(d.session.step(), Step::Save);
    // ... and the points are saved with the model.
    let model_path = dir.path().join("saved").join("model.json");
    d.session.act(Action::Save {
        model_path: model_path.clone(),
    });
    d.until("saving", |s| s.wizard.saved.is_some()).unwrap();
    let csv = std::fs::read_to_string(dir.path().join("saved").join("model.verify.csv")).unwrap();
    let rows: Vec<&str> = csv.lines().collect();
    assert_eq!(rows.len(), 2, "{csv}");
    assert!(rows[1].starts_with("1,"));
}

// ---- The wizard alone, driven through `Wizard::handle` (no threads) ----

/// Carry out the effects a session would, inline: the jobs run at once and
/// their events are fed back. Returns the running estimates made.
fn run_effects(w: &mut Wizard, fx: Vec<Effect>, estimates: &mut Vec<(EstimateJob, RunningAccuracy)>) {
    let mut queue: std::collections::VecDeque<Effect> = fx.into();
    while let Some(e) = queue.pop_front() {
        let ev = match e {
            Effect::EstimateLatency(job) => Event::LatencyEstimated(job.run()),
            Effect::EstimateRig(job) => Event::RigEstimated(job.run()),
            Effect::StartCompute(job) => Event::ComputeFinished(job.run().map(Box::new)),
            Effect::EstimateRunning(job) => {
                let result = job.run();
                if let Some(r) = result {
                    estimates.push(((*job).clone(), r));
                }
                Event::RunningEstimated {
                    generation: job.generation,
                    result,
                }
            }
            _ => continue,
        };
        queue.extend(w.handle(ev));
    }
}

fn act(w: &mut Wizard, a: Action) -> Vec<Effect> {
    w.handle(Event::User(a))
}

/// Feed a recording in batches of `batch` samples as a device would.
fn feed(w: &mut Wizard, rec: &Recording, batch: usize, estimates: &mut Vec<(EstimateJob, RunningAccuracy)>) {
    for chunk in rec.samples.chunks(batch) {
        let fx = w.handle(Event::Samples(chunk.to_vec()));
        run_effects(w, fx, estimates);
    }
}

fn wizard_on(rig: &Rig, volume: emcal::core::coverage::TargetVolume) -> Wizard {
    let mut w = Wizard::new(volume);
    act(&mut w, Action::SetSetup(rig.nominal_setup()));
    act(&mut w, Action::SetVolume(volume));
    w
}

#[test]
fn handle_walks_the_steps_forward_back_and_into_a_new_calibration() {
    let opts = sim_options(11);
    let rig = Rig::new(&opts);
    let mut w = wizard_on(&rig, opts.volume).with_running_estimate(false);
    let mut est = vec![];
    // Nothing to go back to, and no way forward past what is missing.
    act(&mut w, Action::GoTo(Step::SweepW));
    assert_eq!(w.step(), Step::SetUp);
    act(&mut w, Action::Continue);
    assert_eq!(w.step(), Step::Rig);
    act(&mut w, Action::SkipRig);
    assert_eq!(w.step(), Step::Latency);
    act(&mut w, Action::Back);
    assert_eq!(w.step(), Step::Rig);
    act(&mut w, Action::Back);
    assert_eq!(w.step(), Step::SetUp);
    act(&mut w, Action::Continue);
    act(&mut w, Action::SkipRig);
    act(&mut w, Action::SkipLatency);
    assert_eq!(w.step(), Step::SweepV);
    // sweep V
    let fx = act(&mut w, Action::Start);
    assert!(
        fx.iter()
            .any(|e| matches!(e, Effect::Cue(Cue::Sweep(Capture::V))))
    );
    let v = rig.sweep(Pattern::C, 40.0, 111, 0.0);
    feed(&mut w, &v, 64, &mut est);
    act(&mut w, Action::Stop);
    assert_eq!(w.step(), Step::SweepW);
    // back to V: it is kept, finished; and forward again
    act(&mut w, Action::Back);
    assert_eq!(w.step(), Step::SweepV);
    assert_eq!(w.capture(Capture::V).unwrap().recording.samples, v.samples);
    act(&mut w, Action::Continue);
    assert_eq!(w.step(), Step::SweepW);
    // going away from a running sweep pauses it (and tells the operator)
    act(&mut w, Action::Start);
    let fx = act(&mut w, Action::Back);
    assert!(fx.iter().any(|e| matches!(e, Effect::Cue(Cue::Idle))));
    assert_eq!(w.capture(Capture::W).unwrap().run, RunState::Paused);
    act(&mut w, Action::GoTo(Step::SweepW));
    assert_eq!(w.step(), Step::SweepW);
    act(&mut w, Action::Resume);
    let t0 = v.samples.last().unwrap().t_host_s + 1.0;
    let sweep_w = rig.sweep(Pattern::C, 40.0, 112, t0);
    feed(&mut w, &sweep_w, 64, &mut est);
    let fx = act(&mut w, Action::Stop);
    assert_eq!(w.step(), Step::Compute);
    assert!(w.computing());
    run_effects(&mut w, fx, &mut est);
    assert_eq!(w.step(), Step::Review);
    assert!(w.calibration.is_some());
    // results -> back to V' -> jump to the results again (no recompute)
    act(&mut w, Action::Back);
    assert_eq!(w.step(), Step::SweepW);
    let fx = act(&mut w, Action::GoTo(Step::Review));
    assert!(!fx.iter().any(|e| matches!(e, Effect::StartCompute(_))));
    assert_eq!(w.step(), Step::Review);
    act(&mut w, Action::Continue);
    assert_eq!(w.step(), Step::Save);
    // A new calibration with unsaved results asks first, then starts clean
    // in a new session folder with the same set-up.
    let fx = act(&mut w, Action::NewCalibration);
    assert!(fx.is_empty());
    assert_eq!(w.pending, Some(Confirm::NewCalibration));
    act(&mut w, Action::Continue); // ignored while the question is open
    assert_eq!(w.step(), Step::Save);
    let fx = act(&mut w, Action::Confirm);
    assert!(fx.iter().any(|e| matches!(e, Effect::NewSession)));
    assert_eq!(w.step(), Step::Latency);
    assert!(w.sweep_v.is_none() && w.sweep_w.is_none() && w.calibration.is_none());
    assert!(w.setup.is_some());
}

#[test]
fn discarding_a_finished_sweep_after_the_results_asks_and_drops_them() {
    let opts = sim_options(12);
    let rig = Rig::new(&opts);
    let mut w = wizard_on(&rig, opts.volume).with_running_estimate(false);
    let mut est = vec![];
    act(&mut w, Action::Continue);
    act(&mut w, Action::SkipRig);
    act(&mut w, Action::SkipLatency);
    act(&mut w, Action::Start);
    let v = rig.sweep(Pattern::C, 40.0, 121, 0.0);
    feed(&mut w, &v, 64, &mut est);
    act(&mut w, Action::Stop);
    act(&mut w, Action::Start);
    feed(&mut w, &rig.sweep(Pattern::C, 40.0, 122, 100.0), 64, &mut est);
    let fx = act(&mut w, Action::Stop);
    run_effects(&mut w, fx, &mut est);
    assert!(w.calibration.is_some());
    act(&mut w, Action::GoTo(Step::SweepV));
    let fx = act(&mut w, Action::Discard);
    assert!(!fx.iter().any(|e| matches!(e, Effect::DiscardRecording { .. })));
    assert!(w.calibration.is_some(), "nothing lost before the yes");
    let fx = act(&mut w, Action::Confirm);
    assert!(
        fx.iter()
            .any(|e| matches!(e, Effect::DiscardRecording { capture: Capture::V }))
    );
    assert!(w.calibration.is_none(), "results of the discarded sweep are gone");
    assert_eq!(w.capture(Capture::V).unwrap().run, RunState::Ready);
    assert!(!w.reachable(Step::Review) && !w.reachable(Step::SweepW));
}

/// Mean error (mm) of `cal` on the simulator's static truth grid, over the
/// nodes inside the fitted region (where the estimate speaks).
fn truth_error_inside_mm(rig: &Rig, cal: &emcal::core::calibration::Calibration) -> f64 {
    let grid = rig.truth_grid(20.0);
    let errs: Vec<f64> = grid
        .measured
        .iter()
        .zip(&grid.truth)
        .filter_map(|(m, t)| {
            let c = cal.model.correct(m);
            c.inside
                .then(|| (c.receiver_in_transmitter.translation.vector - t.translation.vector).norm())
        })
        .collect();
    errs.iter().sum::<f64>() / errs.len().max(1) as f64
}

#[test]
fn the_running_estimate_is_the_final_scoring_and_honest_along_sweep_v_prime() {
    let opts = sim_options(13);
    let rig = Rig::new(&opts);
    let mut w = wizard_on(&rig, opts.volume);
    let mut est = vec![];
    act(&mut w, Action::Continue);
    act(&mut w, Action::SkipRig);
    act(&mut w, Action::SkipLatency);
    act(&mut w, Action::Start);
    let v = rig.sweep(Pattern::C, 40.0, 131, 0.0);
    feed(&mut w, &v, 32, &mut est);
    // no number during sweep V
    assert!(est.is_empty() && w.capture(Capture::V).unwrap().estimate.is_none());
    act(&mut w, Action::Stop);
    act(&mut w, Action::Start);
    let sweep_w = rig.sweep(Pattern::C, 40.0, 132, 100.0);
    feed(&mut w, &sweep_w, 32, &mut est);
    let fx = act(&mut w, Action::Stop);
    run_effects(&mut w, fx, &mut est);
    assert!(est.len() >= 5, "{} running estimates", est.len());
    let cal = w.calibration.clone().unwrap();
    // the last estimate before the stop is the final fit on (almost) the
    // same data: scored the same way, so it agrees with the final number
    let (_, last) = est.last().unwrap();
    let fin = cal.report.cv.estimated_accuracy_mm;
    assert!(
        (last.accuracy_mm - fin).abs() < 0.25 * fin,
        "last {last:?} vs final {fin}"
    );
    // and along the sweep, against the simulator's truth for the model
    // fitted on the data of that moment, it is never far too optimistic
    // (the old per-sweep estimate said 0.26 mm where the truth was ~2 mm)
    for (job, e) in &est {
        let cal_then = job.job.run().unwrap();
        let truth = truth_error_inside_mm(&rig, &cal_then);
        eprintln!(
            "at {:5.1} s: estimate {:.2} mm, truth {:.2} mm, coverage {:.0}%",
            e.at_elapsed_s,
            e.accuracy_mm,
            truth,
            100.0 * e.coverage_fraction
        );
        assert!(
            e.accuracy_mm >= 0.5 * truth,
            "estimate {e:?} vs truth {truth:.2} mm"
        );
    }
    // live coverage of both sweeps is the report's coverage (one definition)
    let live = w.both.fraction;
    assert!(
        (live - cal.report.coverage_fraction).abs() < 0.05,
        "live {live} vs report {}",
        cal.report.coverage_fraction
    );
}

#[test]
fn a_model_no_better_than_uncorrected_is_never_saved_without_a_yes() {
    let opts = sim_options(14);
    let rig = Rig::new(&opts);
    let mut w = wizard_on(&rig, opts.volume).with_running_estimate(false);
    let mut est = vec![];
    act(&mut w, Action::Continue);
    act(&mut w, Action::SkipRig);
    act(&mut w, Action::SkipLatency);
    // metal-free latency recordings given as the two sweeps
    let kind = emcal::devices::sim::LatencyKind::MetalFree;
    act(&mut w, Action::Start);
    feed(&mut w, &rig.latency_recording(kind, 141, 0.0), 64, &mut est);
    act(&mut w, Action::Stop);
    act(&mut w, Action::Start);
    feed(&mut w, &rig.latency_recording(kind, 142, 200.0), 64, &mut est);
    let fx = act(&mut w, Action::Stop);
    run_effects(&mut w, fx, &mut est);
    assert_eq!(w.step(), Step::Review, "{:?}", w.compute_error());
    let r = &w.calibration.as_ref().unwrap().report;
    eprintln!(
        "eq18 {:.2} mm, estimate {:.2} mm, uncorrected {:.2} mm",
        r.cv.eq18_position_mm, r.cv.estimated_accuracy_mm, r.uncorrected_mean_mm
    );
    // without distortion there is nothing to correct: the held-out error is
    // the noise, as large as the error without correction
    let (cv, unc) = w.no_better().expect("flagged no better");
    assert!(cv >= (1.0 - emcal::app::wizard::MIN_IMPROVEMENT) * unc);
    act(&mut w, Action::Continue);
    let path = PathBuf::from("/nonexistent/model.json");
    let fx = act(
        &mut w,
        Action::Save {
            model_path: path.clone(),
        },
    );
    assert!(!fx.iter().any(|e| matches!(e, Effect::Save(_))), "saved silently");
    assert!(matches!(w.pending, Some(Confirm::SaveNoBetter { .. })));
    act(&mut w, Action::Cancel);
    let fx = act(
        &mut w,
        Action::Save {
            model_path: path.clone(),
        },
    );
    assert!(!fx.iter().any(|e| matches!(e, Effect::Save(_))));
    let fx = act(&mut w, Action::Confirm);
    assert!(
        fx.iter()
            .any(|e| matches!(e, Effect::Save(j) if j.model_path == path))
    );
}

#[test]
fn saving_never_replaces_files_without_a_yes_and_removes_stale_companions() {
    let dir = tempfile::tempdir().unwrap();
    let rec_dir = dir.path().join("session");
    std::fs::create_dir_all(&rec_dir).unwrap();
    let opts = sim_options(15);
    let rig = Rig::new(&opts);
    let v = rig.sweep(Pattern::C, 40.0, 151, 0.0);
    let w = rig.sweep(Pattern::C, 40.0, 152, 100.0);
    let lat = rig.latency_recording(emcal::devices::sim::LatencyKind::InPlace, 153, 200.0);
    for (c, r) in [(Capture::V, &v), (Capture::W, &w), (Capture::Latency, &lat)] {
        emcal::io::recording::write_recording(&rec_dir.join(c.file_name()), r).unwrap();
    }
    let cal = emcal::core::calibration::calibrate(
        &[&v, &w],
        &rig.nominal_setup(),
        emcal::core::calibration::LatencySource::FromSweeps,
        &Default::default(),
    )
    .unwrap();
    let model = dir.path().join("out").join("model.json");
    let job = |captures: Vec<Capture>, overwrite| SaveJob {
        model_path: model.clone(),
        calibration: Box::new(cal.clone()),
        captures,
        verify_points: vec![],
        rig_setup: None,
        rig_setup_uncertainty: None,
        overwrite,
        report: Default::default(),
    };
    let all = vec![Capture::Latency, Capture::V, Capture::W];
    let SaveOutcome::Saved(first) = save_outputs(&job(all, false), &rec_dir).unwrap() else {
        panic!("a first save into an empty folder needs no yes");
    };
    assert_eq!(first.recordings.len(), 3);
    let out = dir.path().join("out");
    let before = std::fs::read(&model).unwrap();
    // A second calibration without latency strokes, saved under the same name.
    match save_outputs(&job(vec![Capture::V, Capture::W], false), &rec_dir).unwrap() {
        SaveOutcome::WouldReplace(existing) => {
            for f in [
                "model.json",
                "report.json",
                "model.V.csv",
                "model.W.csv",
                "model.latency.csv",
            ] {
                assert!(existing.contains(&out.join(f)), "{f} not listed in {existing:?}");
            }
        }
        other => panic!("replaced without asking: {other:?}"),
    }
    assert_eq!(
        std::fs::read(&model).unwrap(),
        before,
        "nothing written before the yes"
    );
    assert!(out.join("model.latency.csv").exists());
    let SaveOutcome::Saved(second) =
        save_outputs(&job(vec![Capture::V, Capture::W], true), &rec_dir).unwrap()
    else {
        panic!("overwrite was allowed");
    };
    assert_eq!(second.recordings.len(), 2);
    // the stale strokes of the first save are not left beside the new model
    assert!(!out.join("model.latency.csv").exists());
    assert!(emcal::io::model::load_model(&model).is_ok());
}

#[test]
fn sessions_go_to_a_dated_folder_under_the_data_directory() {
    let root = sessions_root();
    assert!(root.ends_with("emcal/sessions"), "{}", root.display());
    let d = new_session_dir();
    assert_eq!(d.parent(), Some(root.as_path()));
    let name = d.file_name().unwrap().to_string_lossy().into_owned();
    // YYYY-MM-DD_HHMMSS
    assert_eq!(name.len(), 17, "{name}");
    assert!(
        chrono::NaiveDateTime::parse_from_str(&name, "%Y-%m-%d_%H%M%S").is_ok(),
        "{name}"
    );
    // the next session never reuses a taken folder
    let tmp = tempfile::tempdir().unwrap();
    let a = emcal::app::session::dated_dir_in(tmp.path());
    std::fs::create_dir_all(&a).unwrap();
    let b = next_session_dir(&a);
    assert_ne!(a, b);
    assert_eq!(b.parent(), Some(tmp.path()));
}

#[test]
fn the_rig_step_guides_by_axis_and_its_transforms_become_the_set_up() {
    let opts = sim_options(21);
    let rig = Rig::new(&opts);
    let mut w = wizard_on(&rig, opts.volume).with_running_estimate(false);
    let mut est = vec![];
    act(&mut w, Action::Continue);
    assert_eq!(w.step(), Step::Rig);
    // nothing to use yet: Continue says so and stays
    act(&mut w, Action::Continue);
    assert_eq!(w.step(), Step::Rig);
    assert!(w.notices.last().unwrap().text.contains("Record the turns first"));
    let fx = act(&mut w, Action::Start);
    assert!(fx.iter().any(|e| matches!(e, Effect::Cue(Cue::RigTurns))));
    // the turns go about one axis after the other: the live gauges fill in turn
    let rec = rig.rig_recording(emcal::devices::sim::RigTurns::All, 31, 0.0);
    let quarter = rec.samples.iter().position(|s| s.t_host_s > 5.5).unwrap();
    feed(
        &mut w,
        &Recording {
            samples: rec.samples[..quarter].to_vec(),
        },
        64,
        &mut est,
    );
    let spread = &w.capture(Capture::Rig).unwrap().rotations;
    let first = spread.gauges();
    assert_eq!(
        first.iter().filter(|g| **g >= 1.0).count(),
        1,
        "one axis turned after a quarter: {:?}",
        spread.axis_spread_deg()
    );
    assert_eq!(spread.missing_axes().len(), 2);
    assert!(spread.guidance().contains("Turn more about"));
    feed(
        &mut w,
        &Recording {
            samples: rec.samples[quarter..].to_vec(),
        },
        64,
        &mut est,
    );
    let spread = &w.capture(Capture::Rig).unwrap().rotations;
    assert!(spread.missing_axes().is_empty(), "{:?}", spread.axis_spread_deg());
    // every axis turned for 20 s: the capture stopped by itself, and the
    // estimate ran as a job and came back
    assert_eq!(w.capture(Capture::Rig).unwrap().run, RunState::Finished);
    assert!(!w.rig_estimating());
    let e = w.usable_rig_estimate().expect("a usable estimate").clone();
    for (a, b) in [
        (
            e.setup.transmitter_in_generator_marker,
            rig.true_setup().transmitter_in_generator_marker,
        ),
        (
            e.setup.receiver_in_stylus_marker,
            rig.true_setup().receiver_in_stylus_marker,
        ),
    ] {
        let (mm, deg) = emcal::core::handeye::pose_difference(&a, &b);
        assert!(mm <= 0.3 && deg <= 0.15, "{mm} mm {deg} deg");
    }
    act(&mut w, Action::UseRigSetup);
    assert_eq!(w.step(), Step::Latency);
    assert_eq!(w.setup, Some(e.setup));
    assert!(w.setup_from_rig);
    // later captures see the rod through the new transforms
    act(&mut w, Action::SkipLatency);
    act(&mut w, Action::Start);
    let v = rig.sweep(Pattern::C, 40.0, 2, 100.0);
    feed(&mut w, &v, 64, &mut est);
    assert!(w.capture(Capture::V).unwrap().coverage_fraction() > 0.3);
    // back in the rig step, discarding the capture drops its estimate
    act(&mut w, Action::GoTo(Step::Rig));
    assert_eq!(w.step(), Step::Rig);
    act(&mut w, Action::Discard);
    act(&mut w, Action::Confirm);
    assert!(w.rig_result.is_none() && w.capture(Capture::Rig).unwrap().recording.samples.is_empty());
    // turns about one axis only: flagged, not usable, the set-up unchanged
    act(&mut w, Action::Start);
    let one = rig.rig_recording(emcal::devices::sim::RigTurns::One, 32, 200.0);
    feed(&mut w, &one, 64, &mut est);
    let spread = &w.capture(Capture::Rig).unwrap().rotations;
    assert_eq!(spread.missing_axes(), vec!["x".to_string(), "y".to_string()]);
    let fx = act(&mut w, Action::Stop);
    run_effects(&mut w, fx, &mut est);
    let Some(Ok(poor)) = &w.rig_result else {
        panic!("no estimate")
    };
    assert!(poor.report.poor);
    assert!(w.notices.last().unwrap().text.contains("too poor"));
    act(&mut w, Action::UseRigSetup);
    assert_eq!(w.step(), Step::Rig);
    assert_eq!(w.setup, Some(e.setup));
    // skipping keeps the set-up's transforms
    act(&mut w, Action::SkipRig);
    assert_eq!(w.step(), Step::Latency);
    assert_eq!(w.setup, Some(e.setup));
}

#[test]
fn a_headless_run_with_the_rig_step_saves_its_transforms_beside_the_model() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("run");
    let mut opts = HeadlessOptions::new(&out);
    opts.seed = 3;
    opts.rig = true;
    opts.skip_latency = true;
    let o = run_simulated(&opts).unwrap();
    let setup = emcal::io::setup::read_setup(&out.join("model.setup.json")).unwrap();
    let rig = Rig::new(&sim_options(3));
    let (mm, deg) = emcal::core::handeye::pose_difference(
        &setup.transmitter_in_generator_marker,
        &rig.true_setup().transmitter_in_generator_marker,
    );
    assert!(mm <= 0.3 && deg <= 0.15, "{mm} mm {deg} deg");
    assert!(out.join("rig.csv").is_file());
    assert!(
        o.recordings.iter().any(|r| r.ends_with("rig.csv")),
        "{:?}",
        o.recordings
    );
}

#[test]
fn a_setup_files_uncertainty_reaches_the_fit_and_its_estimate() {
    // a set-up that says how well it is known (as a file from `emcal rig`
    // does): the compute job carries it, and the fit's estimate includes
    // the set-up's share; without it, the same sweeps give a smaller one
    let opts = sim_options(11);
    let rig = Rig::new(&opts);
    let u = emcal::core::hybrid::SetupUncertainty {
        transmitter_sigma_mm: 0.3,
        transmitter_sigma_deg: 0.2,
        receiver_sigma_mm: 0.3,
        receiver_sigma_deg: 0.2,
    };
    let v = rig.sweep(Pattern::C, 40.0, 111, 0.0);
    let t0 = v.samples.last().unwrap().t_host_s + 1.0;
    let sweep_w = rig.sweep(Pattern::C, 40.0, 112, t0);
    let fit = |uncertainty: Option<emcal::core::hybrid::SetupUncertainty>| {
        let mut w = wizard_on(&rig, opts.volume).with_running_estimate(false);
        act(&mut w, Action::SetSetupUncertainty(uncertainty));
        let mut est = vec![];
        act(&mut w, Action::Continue);
        act(&mut w, Action::SkipRig);
        act(&mut w, Action::SkipLatency);
        act(&mut w, Action::Start);
        feed(&mut w, &v, 64, &mut est);
        act(&mut w, Action::Stop);
        act(&mut w, Action::Start);
        feed(&mut w, &sweep_w, 64, &mut est);
        let fx = act(&mut w, Action::Stop);
        let job = fx.iter().find_map(|e| match e {
            Effect::StartCompute(j) => Some(j.options.setup_uncertainty),
            _ => None,
        });
        assert_eq!(job, Some(uncertainty));
        run_effects(&mut w, fx, &mut est);
        let cal = w.calibration.clone().unwrap();
        (
            cal.report.cv.estimated_accuracy_mm,
            cal.model.region.setup_error_mm(),
        )
    };
    let (with_mm, setup_mm) = fit(Some(u));
    let (without_mm, none_mm) = fit(None);
    assert_eq!(none_mm, 0.0);
    // 0.92 * sqrt(0.3^2 + 0.3^2 + 2/3 (0.2 deg * ~200 mm)^2) ~ 0.65 mm
    assert!((0.5..0.8).contains(&setup_mm), "{setup_mm}");
    assert!(with_mm > without_mm + 0.1, "{with_mm} vs {without_mm}");
}
