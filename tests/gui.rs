//! The egui face driven by egui_kittest (no display): the real app on
//! simulated devices replayed as fast as possible, clicked through by the
//! labels an operator sees. Asserts on wizard state, on files, and on what
//! is shown, never on pixels.
#![cfg(feature = "gui")]

use egui_kittest::Harness;
use egui_kittest::kittest::Queryable;
use emcal::app::gui::{AppConfig, EmcalApp, SaveDialog};
use emcal::app::wizard::{Capture, RunState, Step};
use emcal::devices::replay::{Pacing, Replay};
use emcal::devices::sim::Pattern;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::{Duration, Instant};

/// A dialog that "picks" a fixed path, like a user in a native dialog.
struct Picks(PathBuf);

impl SaveDialog for Picks {
    fn pick(&self, _suggested: &Path) -> Option<PathBuf> {
        Some(self.0.clone())
    }
}

fn harness(config: AppConfig) -> Harness<'static, EmcalApp> {
    Harness::builder()
        .with_size(egui::vec2(1280.0, 800.0))
        .build_ui_state(|ui, app: &mut EmcalApp| app.show(ui), EmcalApp::new(config))
}

/// Step frames until `done` holds (the timeout is an upper bound only).
fn until(h: &mut Harness<'static, EmcalApp>, what: &str, done: impl Fn(&EmcalApp) -> bool) {
    let start = Instant::now();
    while !done(h.state()) {
        assert!(
            start.elapsed() < Duration::from_secs(60),
            "timed out waiting for {what}"
        );
        h.step();
        std::thread::yield_now();
    }
    h.step();
}

/// Whether some node's label contains `text`.
fn shows(h: &Harness<'static, EmcalApp>, text: &str) -> bool {
    h.query_all_by_label_contains(text).next().is_some()
}

fn step(app: &EmcalApp) -> Step {
    app.wizard().map_or(Step::SetUp, |w| w.step())
}

fn click(h: &mut Harness<'static, EmcalApp>, label: &str) {
    h.get_by_role_and_label(egui::accesskit::Role::Button, label)
        .click();
    h.step();
    h.step();
}

/// Click the last button with this label (the page's own, not the top bar's link).
fn click_last(h: &mut Harness<'static, EmcalApp>, label: &str) {
    h.query_all_by_role_and_label(egui::accesskit::Role::Button, label)
        .last()
        .expect("a button")
        .click();
    h.step();
    h.step();
}

fn segments(app: &EmcalApp) -> usize {
    app.session()
        .and_then(|s| s.sim())
        .map_or(0, |o| o.script.progress.finished_segments())
}

/// Start, let the simulated operator play the whole capture, stop.
fn record_capture(h: &mut Harness<'static, EmcalApp>) {
    let before = segments(h.state());
    click(h, "Start");
    until(h, "the simulated operator", |a| segments(a) > before);
    if let Some(s) = h.state_mut().session_mut() {
        s.drain();
    }
    h.step();
    click(h, "Stop");
}

fn config(dir: &Path) -> AppConfig {
    let mut c = AppConfig::fast(&dir.join("session"));
    c.pattern = Pattern::C;
    c.seed = 2;
    c
}

/// From a fresh window to the save step, by clicking.
fn calibrate_to_save(h: &mut Harness<'static, EmcalApp>, with_latency: bool) {
    h.step();
    assert_eq!(step(h.state()), Step::SetUp);
    assert!(shows(h, "Simulated hybrid rig"));
    click(h, "Continue");
    assert_eq!(step(h.state()), Step::Latency);
    if with_latency {
        record_capture(h);
        until(h, "the latency estimate", |a| {
            a.wizard().is_some_and(|w| w.latency_report.is_some())
        });
        assert!(shows(h, "Latency estimate"));
        click(h, "Continue");
    } else {
        click(h, "Skip latency");
    }
    assert_eq!(step(h.state()), Step::SweepV);
    record_capture(h);
    assert_eq!(step(h.state()), Step::SweepW);
    record_capture(h);
    until(h, "the compute step", |a| step(a) == Step::Review);
    assert!(shows(h, "Estimated accuracy"));
    assert!(shows(h, "« chosen"));
    assert!(shows(h, "Latency used"));
    click(h, "Continue");
    assert_eq!(step(h.state()), Step::Save);
}

fn set_path(h: &mut Harness<'static, EmcalApp>, path: &Path) {
    let field = h.get_by_label("Model file");
    field.focus();
    h.step();
    h.get_by_label("Model file")
        .set_text_value_accesskit(&path.display().to_string());
    h.step();
}

#[test]
fn a_full_calibration_by_clicking_ends_in_a_saved_model() {
    let dir = tempfile::tempdir().unwrap();
    let target = dir.path().join("out").join("model.json");
    let mut c = config(dir.path());
    c.dialog = Arc::new(Picks(target.clone()));
    let mut h = harness(c);
    calibrate_to_save(&mut h, true);
    click(&mut h, "Choose file…");
    until(&mut h, "the dialog", |a| !a.save_dialog_open());
    h.step();
    assert_eq!(h.state().save_path(), target.display().to_string());
    click(&mut h, "Save");
    until(&mut h, "saving", |a| {
        a.wizard().is_some_and(|w| w.saved.is_some())
    });
    assert!(shows(&h, "Saved model to"));
    let model = emcal::io::model::load_model(&target).unwrap();
    assert_eq!(
        model.report.latency.method,
        emcal::core::temporal::LatencyMethod::InPlace
    );
    // The report and the raw recordings are alongside.
    let out = target.parent().unwrap();
    assert!(out.join("report.json").is_file());
    for f in ["model.V.csv", "model.W.csv", "model.latency.csv"] {
        assert!(out.join(f).is_file(), "{f}");
    }
}

#[test]
fn without_a_dialog_the_path_field_saves() {
    let dir = tempfile::tempdir().unwrap();
    let mut h = harness(config(dir.path()));
    calibrate_to_save(&mut h, false);
    click(&mut h, "Choose file…");
    until(&mut h, "the dialog to give up", |a| !a.save_dialog_open());
    h.step();
    assert!(shows(&h, "type the path"));
    let target = dir.path().join("typed.json");
    set_path(&mut h, &target);
    assert_eq!(h.state().save_path(), target.display().to_string());
    click(&mut h, "Save");
    until(&mut h, "saving", |a| {
        a.wizard().is_some_and(|w| w.saved.is_some())
    });
    let model = emcal::io::model::load_model(&target).unwrap();
    assert_eq!(
        model.report.latency.method,
        emcal::core::temporal::LatencyMethod::FromSweep
    );
    assert!(dir.path().join("typed.report.json").is_file());
}

#[test]
fn skip_latency_goes_straight_to_sweep_v() {
    let dir = tempfile::tempdir().unwrap();
    let mut h = harness(config(dir.path()));
    h.step();
    click(&mut h, "Continue");
    click(&mut h, "Skip latency");
    assert_eq!(step(h.state()), Step::SweepV);
    assert!(h.state().wizard().unwrap().latency_skipped());
    assert!(shows(&h, "Sweep V: sweep the rod"));
    assert!(h.query_by_label("Start").is_some());
}

#[test]
fn discarding_a_sweep_clears_it_and_offers_start_again() {
    let dir = tempfile::tempdir().unwrap();
    let mut h = harness(config(dir.path()));
    h.step();
    click(&mut h, "Continue");
    click(&mut h, "Skip latency");
    let before = segments(h.state());
    click(&mut h, "Start");
    until(&mut h, "samples", |a| segments(a) > before);
    assert!(
        h.state()
            .wizard()
            .unwrap()
            .capture(Capture::V)
            .unwrap()
            .magnetic_valid
            > 0
    );
    // Discard asks first: the samples stay until the yes.
    click(&mut h, "Discard");
    assert!(shows(&h, "Discard the sweep V recorded so far?"));
    assert!(
        h.state()
            .wizard()
            .unwrap()
            .capture(Capture::V)
            .unwrap()
            .magnetic_valid
            > 0
    );
    click(&mut h, "Cancel");
    assert!(
        h.state()
            .wizard()
            .unwrap()
            .capture(Capture::V)
            .unwrap()
            .magnetic_valid
            > 0
    );
    click(&mut h, "Discard");
    click(&mut h, "Yes, discard");
    let v = h.state().wizard().unwrap().capture(Capture::V).unwrap();
    assert_eq!((v.run, v.magnetic_valid, v.discarded), (RunState::Ready, 0, 1));
    assert!(h.query_by_label("Start").is_some());
    assert!(h.query_by_label("Discard").is_none());
}

#[test]
fn a_device_dropping_out_mid_sweep_is_shown_and_its_data_kept() {
    let dir = tempfile::tempdir().unwrap();
    let mut h = harness(config(dir.path()));
    h.step();
    click(&mut h, "Continue");
    click(&mut h, "Skip latency");
    // Swap the simulated rig for a device that delivers part of a sweep, then unplugs.
    let rig = h.state().rig().unwrap().clone();
    let mut rec = rig.sweep(Pattern::C, 40.0, 99, 1000.0);
    rec.samples.truncate(400);
    let s = h.state_mut().session_mut().unwrap();
    s.clear_devices();
    s.act(emcal::app::wizard::Action::Start);
    s.add_device(Box::new(Replay::recording(
        "Test tracker",
        rec.clone(),
        Pacing::AsFastAsPossible,
    )));
    until(&mut h, "the device to close", |a| {
        a.session().is_some_and(|s| !s.any_device_open())
    });
    assert!(shows(&h, "stopped during sweep V"));
    assert!(h.query_by_label("Resume").is_some());
    let app = h.state();
    let v = app.wizard().unwrap().capture(Capture::V).unwrap();
    assert_eq!(v.recording.samples.len(), 400);
    let path = app.session().unwrap().recording_path(Capture::V);
    let on_disk = emcal::io::recording::read_recording(&path).unwrap();
    assert_eq!(on_disk.samples.len(), 400);
}

#[test]
fn the_theme_toggles_and_the_keyboard_drives_a_sweep() {
    let dir = tempfile::tempdir().unwrap();
    let mut h = harness(config(dir.path()));
    h.step();
    let dark = h.ctx.theme() == egui::Theme::Dark;
    click(&mut h, if dark { "Light theme" } else { "Dark theme" });
    assert_ne!(h.ctx.theme() == egui::Theme::Dark, dark);
    h.key_press(egui::Key::Enter);
    h.step();
    assert_eq!(step(h.state()), Step::Latency);
    h.key_press(egui::Key::K);
    h.step();
    assert_eq!(step(h.state()), Step::SweepV);
    h.key_press(egui::Key::Space);
    h.step();
    let run = h.state().wizard().unwrap().capture(Capture::V).unwrap().run;
    assert_eq!(run, RunState::Running);
    h.key_press(egui::Key::Space);
    h.step();
    let run = h.state().wizard().unwrap().capture(Capture::V).unwrap().run;
    assert_eq!(run, RunState::Paused);
}

fn type_into(h: &mut Harness<'static, EmcalApp>, label: &str, text: &str) {
    h.get_by_label(label).focus();
    h.step();
    h.get_by_label(label).set_text_value_accesskit(text);
    h.step();
}

#[test]
fn real_trackers_are_chosen_by_spec_and_a_missing_port_is_reported_without_blocking() {
    let dir = tempfile::tempdir().unwrap();
    let mut h = harness(config(dir.path()));
    h.step();
    h.get_by_label("Real trackers (serial or OpenIGTLink)").click();
    h.step();
    h.step();
    // a typo in a spec is caught at once, before any device is touched
    type_into(&mut h, "Magnetic tracker", "flock:/dev/ttyUSB0");
    click(&mut h, "Connect");
    assert!(shows(&h, "unknown device kind"), "no spec error shown");
    // a port that does not exist: the open fails on the device thread and
    // the status says why; the window kept drawing frames meanwhile
    let port = dir.path().join("no-such-port");
    type_into(&mut h, "Magnetic tracker", &format!("fob:{}", port.display()));
    type_into(&mut h, "Optical tracker", &format!("ndi:{}", port.display()));
    click(&mut h, "Connect");
    until(&mut h, "both devices to report the missing port", |app| {
        app.wizard()
            .is_some_and(|w| w.devices.len() == 2 && w.devices.iter().all(|d| d.closed.is_some()))
    });
    assert!(shows(&h, "stopped:"));
    assert_eq!(step(h.state()), Step::SetUp);
}

#[test]
fn real_trackers_chosen_but_not_connected_never_calibrate_on_the_simulator() {
    let dir = tempfile::tempdir().unwrap();
    let mut h = harness(config(dir.path()));
    h.step();
    assert!(shows(&h, "Streaming from: the simulated hybrid rig"));
    h.get_by_label("Real trackers (serial or OpenIGTLink)").click();
    h.step();
    h.step();
    click(&mut h, "Continue");
    assert_eq!(step(h.state()), Step::SetUp, "left set-up on the simulator");
    assert!(shows(&h, "press Connect first"));
    // Enter does not get round it either
    h.key_press(egui::Key::Enter);
    h.step();
    assert_eq!(step(h.state()), Step::SetUp);
    // back to the simulator (the connected source): now it continues
    h.get_by_label("Simulated hybrid rig").click();
    h.step();
    click(&mut h, "Continue");
    assert_eq!(step(h.state()), Step::Latency);
}

#[test]
fn save_defaults_to_the_session_folder_and_asks_before_overwriting() {
    let dir = tempfile::tempdir().unwrap();
    let mut h = harness(config(dir.path()));
    calibrate_to_save(&mut h, false);
    let session_dir = h.state().session().unwrap().recordings_dir().to_path_buf();
    assert_eq!(
        h.state().save_path(),
        session_dir.join("model.json").display().to_string(),
        "default path not in the session folder"
    );
    // an earlier calibration's model and its latency recording are there
    let out = dir.path().join("earlier");
    std::fs::create_dir_all(&out).unwrap();
    let target = out.join("model.json");
    std::fs::write(&target, b"earlier model").unwrap();
    std::fs::write(out.join("model.latency.csv"), b"earlier strokes").unwrap();
    set_path(&mut h, &target);
    click(&mut h, "Save");
    until(&mut h, "the question", |a| {
        a.wizard().is_some_and(|w| w.pending.is_some())
    });
    assert!(shows(&h, "Overwrite?"));
    assert!(shows(&h, "model.latency.csv"));
    assert_eq!(std::fs::read(&target).unwrap(), b"earlier model");
    click(&mut h, "Overwrite");
    until(&mut h, "saving", |a| {
        a.wizard().is_some_and(|w| w.saved.is_some())
    });
    assert!(emcal::io::model::load_model(&target).is_ok());
    // this calibration skipped the strokes: the old ones are not left beside it
    assert!(!out.join("model.latency.csv").exists());
}

#[test]
fn a_model_no_better_than_uncorrected_is_shown_and_saved_only_after_a_yes() {
    let dir = tempfile::tempdir().unwrap();
    let mut h = harness(config(dir.path()));
    h.step();
    // Metal-free recordings given as the two sweeps, as a device would send them.
    let rig = h.state().rig().unwrap().clone();
    let kind = emcal::devices::sim::LatencyKind::MetalFree;
    let s = h.state_mut().session_mut().unwrap();
    s.clear_devices();
    s.act(emcal::app::wizard::Action::SetSetup(rig.nominal_setup()));
    s.act(emcal::app::wizard::Action::Continue);
    s.act(emcal::app::wizard::Action::SkipLatency);
    for (seed, t0) in [(141, 0.0), (142, 200.0)] {
        s.act(emcal::app::wizard::Action::Start);
        s.handle(emcal::app::wizard::Event::Samples(
            rig.latency_recording(kind, seed, t0).samples,
        ));
        s.act(emcal::app::wizard::Action::Stop);
    }
    until(&mut h, "the results", |a| step(a) == Step::Review);
    assert!(shows(&h, "no better than no correction"));
    click(&mut h, "Continue");
    let target = dir.path().join("bad.json");
    set_path(&mut h, &target);
    click(&mut h, "Save");
    assert!(shows(&h, "Save it anyway?"));
    h.step();
    assert!(!target.exists(), "saved without a yes");
    click(&mut h, "Save anyway");
    until(&mut h, "saving", |a| {
        a.wizard().is_some_and(|w| w.saved.is_some())
    });
    assert!(target.exists());
}

#[test]
fn sweep_v_prime_shows_both_sweeps_and_the_done_cue_comes_from_coverage() {
    let dir = tempfile::tempdir().unwrap();
    let mut h = harness(config(dir.path()));
    h.step();
    click(&mut h, "Continue");
    click(&mut h, "Skip latency");
    // no accuracy number in sweep V: it could only be an optimistic guess
    assert!(shows(&h, "after sweep V'"));
    record_capture(&mut h);
    assert_eq!(step(h.state()), Step::SweepW);
    let w = h.state().wizard().unwrap();
    let v_cov = w.capture(Capture::V).unwrap().coverage_fraction();
    assert!(v_cov > 0.3, "sweep V covers {v_cov}");
    // before V' starts, the map and the number already show what V covered
    assert!((w.both.fraction - v_cov).abs() < 1e-9);
    assert!(shows(&h, &format!("both sweeps {:.0}%", 100.0 * v_cov)));
    let map_v: u32 = w.combined_grid().unwrap().counts.iter().sum();
    assert!(map_v > 0, "the map of sweep V' starts empty");
    record_capture(&mut h);
    until(&mut h, "the results", |a| step(a) == Step::Review);
    let w = h.state().wizard().unwrap();
    let report = w.calibration.as_ref().unwrap().report.coverage_fraction;
    // one definition: the live number of both sweeps is the report's
    assert!(
        (w.both.fraction - report).abs() < 0.05,
        "live {} vs report {report}",
        w.both.fraction
    );
    assert!(shows(&h, &format!("coverage {:.0}%", 100.0 * report)));
}

#[test]
fn after_clicking_a_button_enter_is_the_shortcut_not_that_button() {
    let dir = tempfile::tempdir().unwrap();
    let mut h = harness(config(dir.path()));
    h.step();
    click(&mut h, "Continue");
    click(&mut h, "Skip latency");
    click(&mut h, "Start");
    let run = |h: &Harness<'static, EmcalApp>| h.state().wizard().unwrap().capture(Capture::V).unwrap().run;
    assert_eq!(run(&h), RunState::Running);
    until(&mut h, "some samples", |a| {
        a.wizard()
            .is_some_and(|w| w.capture(Capture::V).is_some_and(|c| c.magnetic_valid > 0))
    });
    // The clicked button sits where "Pause" is now; Enter must stop (the
    // shortcut), not press that button.
    h.key_press(egui::Key::Enter);
    h.step();
    h.step();
    assert_eq!(step(h.state()), Step::SweepW, "Enter pressed the focused button");
    assert_eq!(run(&h), RunState::Finished);
    // Space after clicking Pause resumes (the shortcut), once.
    click(&mut h, "Start");
    let w_run = |h: &Harness<'static, EmcalApp>| h.state().wizard().unwrap().capture(Capture::W).unwrap().run;
    click(&mut h, "Pause");
    assert_eq!(w_run(&h), RunState::Paused);
    h.key_press(egui::Key::Space);
    h.step();
    assert_eq!(w_run(&h), RunState::Running, "Space pressed the focused button");
}

#[test]
fn verify_captures_still_points_into_a_table_and_saves_them() {
    let dir = tempfile::tempdir().unwrap();
    let mut h = harness(config(dir.path()));
    calibrate_to_save(&mut h, false);
    click_last(&mut h, "Verify");
    assert_eq!(step(h.state()), Step::Verify);
    // the rod held still at two grid nodes, 40 mm apart
    let rig = h.state().rig().unwrap().clone();
    let grid = rig.truth_grid(20.0);
    let cal = h.state().wizard().unwrap().calibration.clone().unwrap();
    let nodes: Vec<_> = grid
        .measured
        .iter()
        .zip(&grid.truth)
        .filter(|(m, _)| cal.model.correct(m).inside)
        .map(|(_, t)| *t)
        .collect();
    let a = nodes[nodes.len() / 3];
    let b = *nodes
        .iter()
        .find(|t| (t.translation.vector - a.translation.vector).norm() > 40.0)
        .unwrap();
    let mut still = rig.static_recording(&a, 2.0, 91, 5000.0).recording;
    still
        .samples
        .extend(rig.static_recording(&b, 2.0, 92, 5003.0).recording.samples);
    let s = h.state_mut().session_mut().unwrap();
    s.clear_devices();
    s.add_device(Box::new(Replay::recording(
        "rod held still",
        still,
        Pacing::AsFastAsPossible,
    )));
    until(&mut h, "two points", |a| {
        a.wizard().is_some_and(|w| w.verify.points.len() >= 2)
    });
    h.step();
    assert_eq!(h.state().wizard().unwrap().verify.points.len(), 2);
    assert!(shows(&h, "Error corrected (mm)"));
    assert!(shows(&h, "mean over 2 point(s)"));
    click(&mut h, "Finish verify");
    assert_eq!(step(h.state()), Step::Save);
    assert!(shows(&h, "2 verified point(s) will be saved"));
    let target = dir.path().join("v").join("model.json");
    set_path(&mut h, &target);
    click(&mut h, "Save");
    until(&mut h, "saving", |a| {
        a.wizard().is_some_and(|w| w.saved.is_some())
    });
    let csv = std::fs::read_to_string(dir.path().join("v").join("model.verify.csv")).unwrap();
    assert_eq!(csv.lines().count(), 3, "{csv}");
}

#[test]
fn a_reconnecting_device_is_shown_large_during_a_sweep() {
    let dir = tempfile::tempdir().unwrap();
    let mut h = harness(config(dir.path()));
    h.step();
    click(&mut h, "Continue");
    click(&mut h, "Skip latency");
    let s = h.state_mut().session_mut().unwrap();
    s.handle(emcal::app::wizard::Event::DeviceStatus {
        name: "Aurora".into(),
        status: emcal::devices::DeviceStatus {
            connected: true,
            message: "reconnecting (2/5)".into(),
            ..Default::default()
        },
    });
    h.step();
    assert!(shows(&h, "Aurora: reconnecting (2/5)"));
    let s = h.state_mut().session_mut().unwrap();
    s.handle(emcal::app::wizard::Event::DeviceStatus {
        name: "Aurora".into(),
        status: emcal::devices::DeviceStatus {
            connected: true,
            message: "tracking".into(),
            ..Default::default()
        },
    });
    h.step();
    assert!(!shows(&h, "Aurora: reconnecting"));
}

#[test]
fn back_through_the_steps_and_a_new_calibration_in_a_new_folder() {
    let dir = tempfile::tempdir().unwrap();
    let mut h = harness(config(dir.path()));
    calibrate_to_save(&mut h, false);
    click(&mut h, "‹ Back");
    assert_eq!(step(h.state()), Step::Review);
    click(&mut h, "‹ Back");
    assert_eq!(step(h.state()), Step::SweepW);
    assert!(shows(&h, "Finished"));
    // the results are one click away in the top bar (no recompute)
    click(&mut h, "Results");
    assert_eq!(step(h.state()), Step::Review);
    let first = h.state().session().unwrap().recordings_dir().to_path_buf();
    click(&mut h, "New calibration");
    assert!(
        shows(&h, "Start a new calibration?"),
        "unsaved results dropped without asking"
    );
    click(&mut h, "Yes, start again");
    assert_eq!(step(h.state()), Step::Latency);
    let w = h.state().wizard().unwrap();
    assert!(w.calibration.is_none() && w.sweep_v.is_none());
    let second = h.state().session().unwrap().recordings_dir().to_path_buf();
    assert_ne!(
        first, second,
        "a new calibration must not write over the last one's recordings"
    );
    assert!(
        first.join("V.csv").is_file(),
        "the first session's recordings are kept"
    );
    assert_eq!(
        h.state().save_path(),
        second.join("model.json").display().to_string()
    );
}
