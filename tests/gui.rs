//! The egui face driven by egui_kittest (no display): the real app on
//! simulated devices replayed as fast as possible, clicked through by the
//! labels an operator sees. Asserts on wizard state, on files, and on what
//! is shown, never on pixels.
#![cfg(feature = "gui")]

use egui_kittest::Harness;
use egui_kittest::kittest::Queryable;
use emcal::app::gui::{AppConfig, EmcalApp, SaveDialog, Source};
use emcal::app::wizard::{Capture, RunState, Step};
use emcal::devices::replay::{Pacing, Replay};
use emcal::devices::sim::{FieldKind, Pattern, SweepStyle};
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
    // by the button's own action, not a pointer at where it was drawn: on
    // a live screen the text above a button reflows as data arrive, and a
    // pointer press at the last frame's position can land beside it (the
    // replay test's Continue did once on CI, 2026-12-25)
    h.get_by_role_and_label(egui::accesskit::Role::Button, label)
        .click_accesskit();
    h.step();
    h.step();
}

/// Click a button with the pointer, where the last frame drew it: for
/// what a pointer click does besides pressing (the focus it leaves).
fn click_pointer(h: &mut Harness<'static, EmcalApp>, label: &str) {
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
        .click_accesskit();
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
    calibrate_to_results(h, with_latency);
    click(h, "Continue");
    assert_eq!(step(h.state()), Step::Save);
}

/// From a fresh window to the results step, by clicking.
fn calibrate_to_results(h: &mut Harness<'static, EmcalApp>, with_latency: bool) {
    h.step();
    assert_eq!(step(h.state()), Step::SetUp);
    assert!(shows(h, "Simulated hybrid rig"));
    click(h, "Continue");
    assert_eq!(step(h.state()), Step::Rig);
    click(h, "Skip rig");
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
    // the rig step skipped, the simulator's set-up comes without standard errors
    assert!(shows(h, "leaves out the set-up's own error"));
    assert!(shows(h, "« chosen"));
    assert!(shows(h, "Latency used"));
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
    click(&mut h, "Skip rig");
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
    click(&mut h, "Skip rig");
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
    click(&mut h, "Skip rig");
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
    assert_eq!(step(h.state()), Step::Rig);
    h.key_press(egui::Key::K);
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
    assert_eq!(step(h.state()), Step::Rig);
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
    s.act(emcal::app::wizard::Action::SkipRig);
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
    click(&mut h, "Skip rig");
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
    click(&mut h, "Skip rig");
    click(&mut h, "Skip latency");
    click_pointer(&mut h, "Start");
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
    click_pointer(&mut h, "Start");
    let w_run = |h: &Harness<'static, EmcalApp>| h.state().wizard().unwrap().capture(Capture::W).unwrap().run;
    // (once, under the load of a whole CI run, the click did not pause
    // within two frames while samples streamed; the cause is not known:
    // up to three tries, since what is under test is the Space that follows)
    for _ in 0..3 {
        if w_run(&h) == RunState::Paused {
            break;
        }
        click_pointer(&mut h, "Pause");
    }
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
fn verify_shows_the_calibration_holding_then_stale_after_the_plate_moved() {
    use emcal::core::alarm::AlarmState;
    use emcal::devices::sim::WorldChange;
    let dir = tempfile::tempdir().unwrap();
    // calibrated as in tests/alarm.rs (pattern D), where its rates are measured
    let mut c = config(dir.path());
    c.pattern = Pattern::D;
    let mut h = harness(c);
    calibrate_to_save(&mut h, false);
    click_last(&mut h, "Verify");
    assert_eq!(step(h.state()), Step::Verify);
    // the operator sweeps on; at 5 s into verification the plate moves 20 mm
    let rig = h.state().rig().unwrap().clone();
    // on the sweeps' clock, just after them (the latency and drift were
    // estimated there)
    let w = h.state().wizard().unwrap();
    let end = w
        .capture(Capture::W)
        .unwrap()
        .recording
        .samples
        .iter()
        .map(|s| s.t_host_s)
        .fold(0.0, f64::max);
    let (t0, t_change) = (end + 2.0, end + 7.0);
    let after = rig.changed(WorldChange::PlateMoved, 1);
    let samples: Vec<_> = rig
        .live_changing(&after, t_change, Pattern::E, 40.0, 31, t0)
        .take_while(|s| s.t_host_s < t_change + 6.0)
        .collect();
    let s = h.state_mut().session_mut().unwrap();
    s.clear_devices();
    s.add_device(Box::new(Replay::recording(
        "plate moved during verify",
        emcal::core::sample::Recording { samples },
        Pacing::AsFastAsPossible,
    )));
    // both alarms: the rod's (corrected EM against optical) and the
    // simulated table's witness receiver's
    until(&mut h, "the alarm", |a| {
        a.wizard().is_some_and(|w| {
            w.verify.alarm.is_some_and(|s| s.state == AlarmState::Stale)
                && w.verify.alarm_summary().is_some_and(|s| s.raised > 0)
                && w.verify.witness_summary().is_some_and(|s| s.raised > 0)
        })
    });
    assert!(shows(&h, "STALE calibration: "));
    let witness = h.state().wizard().unwrap().verify.witness_summary().unwrap();
    let raised = witness
        .events
        .iter()
        .find(|e| e.status.state == AlarmState::Stale)
        .unwrap()
        .t_s;
    assert!(raised >= t_change && raised <= t_change + 3.0, "{witness:?}");
    let summary = h.state().wizard().unwrap().verify.alarm_summary().unwrap();
    let states: Vec<_> = summary
        .events
        .iter()
        .map(|e| {
            (
                e.status.state,
                e.t_s,
                e.status.residual_mm,
                e.status.expected_mm,
                e.status.pairs,
            )
        })
        .collect();
    assert_eq!(states[0].0, AlarmState::Holds, "{states:?}");
    assert!(states[0].1 < t_change);
    let raised = states.iter().find(|s| s.0 == AlarmState::Stale).unwrap().1;
    assert!(raised >= t_change && raised <= t_change + 3.0, "{states:?}");
}

#[test]
fn a_reconnecting_device_is_shown_large_during_a_sweep() {
    let dir = tempfile::tempdir().unwrap();
    let mut h = harness(config(dir.path()));
    h.step();
    click(&mut h, "Continue");
    click(&mut h, "Skip rig");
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

#[test]
fn a_replay_is_read_off_the_ui_thread_and_a_bad_file_keeps_the_simulator_streaming() {
    let dir = tempfile::tempdir().unwrap();
    let mut h = harness(config(dir.path()));
    h.step();
    let rig = h.state().rig().unwrap().clone();
    let rec = rig.sweep(Pattern::C, 40.0, 7, 1000.0);
    let good = dir.path().join("sweep.csv");
    emcal::io::recording::write_recording(&good, &rec).unwrap();
    let bad = dir.path().join("bad.csv");
    std::fs::write(&bad, "not,a,recording\n1,2\n").unwrap();
    h.get_by_label("Replay a recording file").click();
    h.step();
    h.step();
    // a malformed file: its error is shown, and the session keeps the
    // simulator it had (no devices torn down for nothing)
    type_into(&mut h, "Recording file", bad.to_str().unwrap());
    click(&mut h, "Connect");
    until(&mut h, "the bad file to be read", |a| a.loading().is_none());
    assert!(
        h.state()
            .source_error
            .as_deref()
            .is_some_and(|e| e.contains("bad.csv"))
    );
    assert_eq!(h.state().connected, Some(Source::Simulated));
    assert!(h.state().session().unwrap().any_device_open());
    // a good one: replayed, and the volume is centred on its receiver data
    type_into(&mut h, "Recording file", good.to_str().unwrap());
    click(&mut h, "Connect");
    until(&mut h, "the recording to be read", |a| a.loading().is_none());
    assert_eq!(h.state().source_error, None);
    assert_eq!(h.state().connected, Some(Source::Replay(good.clone())));
    let centre = emcal::core::sample::receiver_centroid_mm([&rec]).unwrap();
    assert!(shows(&h, "Streaming from: a replay of"));
    until(&mut h, "the replay to be the one device", |a| {
        a.wizard().is_some_and(|w| {
            w.devices.iter().map(|d| d.name.as_str()).collect::<Vec<_>>() == ["Replay of sweep.csv"]
        })
    });
    click(&mut h, "Continue");
    let volume = h.state().wizard().unwrap().volume;
    for a in 0..3 {
        assert!(
            (volume.centre_mm[a] - centre[a]).abs() < 1e-9,
            "volume {volume:?} vs centroid {centre:?}"
        );
    }
}

/// A dialog that opens one fixed file, like a user picking it.
struct Opens(PathBuf);

impl SaveDialog for Opens {
    fn pick(&self, _suggested: &Path) -> Option<PathBuf> {
        None
    }

    fn pick_open(&self, _what: &str, _extensions: &[&str], _start: Option<&Path>) -> Option<PathBuf> {
        Some(self.0.clone())
    }
}

#[test]
fn browse_fills_the_recording_field_and_the_simulation_choices_reach_the_rig() {
    let dir = tempfile::tempdir().unwrap();
    let picked = dir.path().join("picked.csv");
    let mut c = config(dir.path());
    c.dialog = Arc::new(Opens(picked.clone()));
    let mut h = harness(c);
    h.step();
    // the simulated rig: straight passes in the harder field, chosen on the
    // form, are what the session simulates after Continue (no Connect needed)
    assert_eq!(
        h.state().rig().unwrap().options().sweep_style,
        SweepStyle::Swaying
    );
    for (shown, choice) in [
        ("Sweep style", "straight passes"),
        ("Metal", "a nearer plate and an object by a corner"),
    ] {
        h.get_by_label(shown).click();
        h.step();
        h.step();
        h.get_by_label(choice).click();
        h.step();
        h.step();
    }
    assert!(shows(&h, "press Connect to use this choice"));
    click(&mut h, "Continue");
    assert_eq!(step(h.state()), Step::Rig);
    let opts = h.state().rig().unwrap().options();
    assert_eq!(opts.sweep_style, SweepStyle::Straight);
    assert_eq!(opts.metal, FieldKind::Harder.metal());
    // back to set-up: the recording's "Browse…" puts the picked path in its field
    click(&mut h, "‹ Back");
    h.get_by_label("Replay a recording file").click();
    h.step();
    h.step();
    let browse: Vec<_> = h.query_all_by_label("Browse…").collect();
    assert_eq!(browse.len(), 2, "recording and setup file each have one");
    browse[0].click();
    until(&mut h, "the dialog's path in the field", |a| {
        a.replay_path_field() == picked.display().to_string()
    });
}

#[test]
fn the_rig_step_shows_a_gauge_per_axis_and_its_transforms_fill_the_set_up() {
    let dir = tempfile::tempdir().unwrap();
    let mut h = harness(config(dir.path()));
    h.step();
    click(&mut h, "Continue");
    assert_eq!(step(h.state()), Step::Rig);
    assert!(shows(&h, "Rig: measure the two fixed transforms"));
    assert!(shows(&h, "Press Start, then turn the rod"));
    // every axis turned for 20 s: the capture stops by itself
    click(&mut h, "Start");
    until(&mut h, "the turns to stop by themselves", |a| {
        a.wizard()
            .and_then(|w| w.capture(Capture::Rig))
            .is_some_and(|c| c.run == RunState::Finished)
    });
    assert!(h.query_by_label("Stop").is_none());
    until(&mut h, "the rig estimate", |a| {
        a.wizard().is_some_and(|w| w.rig_result.is_some())
    });
    // every axis turned about: three full gauges, the result and its figures
    let w = h.state().wizard().unwrap();
    let spread = &w.capture(Capture::Rig).unwrap().rotations;
    assert!(
        spread.gauges().iter().all(|g| *g >= 1.0),
        "{:?}",
        spread.axis_spread_deg()
    );
    assert!(shows(&h, "All three axes turned"));
    assert!(shows(&h, "Residuals (RMS)"));
    assert!(shows(&h, "transmitter in generator marker"));
    assert!(shows(&h, "standard error"));
    let e = w.usable_rig_estimate().expect("usable").clone();
    let rig = h.state().rig().unwrap().clone();
    let (mm, deg) = emcal::core::handeye::pose_difference(
        &e.setup.receiver_in_stylus_marker,
        &rig.true_setup().receiver_in_stylus_marker,
    );
    assert!(mm <= 0.3 && deg <= 0.15, "{mm} mm {deg} deg");
    click(&mut h, "Use these transforms");
    assert_eq!(step(h.state()), Step::Latency);
    assert_eq!(h.state().wizard().unwrap().setup, Some(e.setup));
    // the set-up form shows them, so going back and on keeps them
    click(&mut h, "‹ Back");
    click(&mut h, "‹ Back");
    assert_eq!(step(h.state()), Step::SetUp);
    click(&mut h, "Continue");
    let w = h.state().wizard().unwrap();
    assert!(w.setup_from_rig, "the form lost the rig's transforms");
    let (mm, _) = emcal::core::handeye::pose_difference(
        &w.setup.unwrap().transmitter_in_generator_marker,
        &e.setup.transmitter_in_generator_marker,
    );
    assert!(mm < 0.01);
}

#[test]
fn turns_about_one_axis_show_the_missing_axes_and_a_red_warning() {
    let dir = tempfile::tempdir().unwrap();
    let mut h = harness(config(dir.path()));
    h.step();
    click(&mut h, "Continue");
    if let Some(op) = h.state_mut().session_mut().unwrap().sim_mut() {
        op.rig_turns = emcal::devices::sim::RigTurns::One;
    }
    record_capture(&mut h);
    until(&mut h, "the rig estimate", |a| {
        a.wizard().is_some_and(|w| w.rig_result.is_some())
    });
    assert!(shows(&h, "Turn more about the transmitter's x and y axes"));
    assert!(shows(&h, "Rotations too poor to pin the transforms"));
    assert!(h.query_by_label("Use these transforms").is_none());
    h.key_press(egui::Key::Enter);
    h.step();
    assert_eq!(step(h.state()), Step::Rig, "Enter must not take poor transforms");
    click(&mut h, "Skip rig");
    assert_eq!(step(h.state()), Step::Latency);
}

/// The number after `key` in `text` (e.g. "x " -> the x value).
fn number_after(text: &str, key: &str) -> f64 {
    numbers_after(text, key, 1)[0]
}

/// `n` numbers separated by ", " after `key` in `text`.
fn numbers_after(text: &str, key: &str, n: usize) -> Vec<f64> {
    let i = text.find(key).unwrap_or_else(|| panic!("no {key:?} in {text:?}")) + key.len();
    let mut rest = &text[i..];
    let mut out = vec![];
    for _ in 0..n {
        let end = rest
            .find(|c: char| !(c.is_ascii_digit() || c == '.' || c == '-'))
            .unwrap_or(rest.len());
        out.push(
            rest[..end]
                .parse()
                .unwrap_or_else(|_| panic!("no number after {key:?} in {text:?}")),
        );
        rest = rest[end..].strip_prefix(", ").unwrap_or(&rest[end..]);
    }
    out
}

#[test]
fn the_results_show_the_distortion_picture_and_hovering_reads_the_models_correction() {
    use egui_kittest::kittest::NodeT;
    use emcal::core::pose::Pose;
    use nalgebra::{Translation3, UnitQuaternion};
    let dir = tempfile::tempdir().unwrap();
    // tall enough that the picture below the CV and residual plots is on screen
    let mut h = Harness::builder()
        .with_size(egui::vec2(1280.0, 1900.0))
        .build_ui_state(
            |ui, app: &mut EmcalApp| app.show(ui),
            EmcalApp::new(config(dir.path())),
        );
    calibrate_to_results(&mut h, false);
    until(&mut h, "the distortion picture", |a| {
        a.wizard().is_some_and(|w| w.distortion.is_some())
    });
    assert!(shows(&h, "Distortion over the target volume"));
    assert!(
        shows(&h, "position correction (mm)"),
        "the legend names quantity and unit"
    );
    let w = h.state().wizard().unwrap();
    let model = w.model().unwrap().clone();
    let volume = w.calibration.as_ref().unwrap().report.volume;
    let z_layers: Vec<f64> = w
        .distortion
        .as_ref()
        .unwrap()
        .layers
        .iter()
        .map(|l| l.z_mm)
        .collect();
    assert_eq!(z_layers.len(), 2, "a 20 mm slab in two 10 mm layers");
    let rig = h.state().rig().unwrap().clone();
    let lo = [
        volume.centre_mm[0] - 0.5 * volume.size_mm[0],
        volume.centre_mm[1] - 0.5 * volume.size_mm[1],
    ];
    let read_at = |h: &mut Harness<'static, EmcalApp>, fx: f32, fy: f32| -> String {
        let rect = h.get_by_label("Distortion map").rect();
        h.hover_at(rect.left_top() + egui::vec2(fx * rect.width(), fy * rect.height()));
        h.step();
        h.step();
        let text = h
            .get_by_label_contains("At x ")
            .accesskit_node()
            .value()
            .unwrap_or_default();
        // the place read is the one under the pointer (equal axes: the map spans the volume)
        let x_want = lo[0] + f64::from(fx) * volume.size_mm[0];
        let y_want = lo[1] + f64::from(1.0 - fy) * volume.size_mm[1];
        let px_mm = volume.size_mm[0] / f64::from(rect.width());
        assert!(
            (number_after(&text, "At x ") - x_want).abs() < 2.0 * px_mm + 0.05,
            "{text}"
        );
        assert!(
            (number_after(&text, ", y ") - y_want).abs() < 2.0 * px_mm + 0.05,
            "{text}"
        );
        text
    };
    let mut inside_seen = 0;
    for (layer, (fx, fy)) in [
        (0, (0.3, 0.4)),
        (0, (0.55, 0.7)),
        (1, (0.7, 0.25)),
        (1, (0.02, 0.97)),
    ] {
        if layer == 1 {
            click(&mut h, &format!("z = {:.0} mm", z_layers[1]));
        }
        let text = read_at(&mut h, fx, fy);
        let place = numbers_after(&text, "At x ", 1)[0];
        let place = [place, number_after(&text, ", y "), number_after(&text, ", z ")];
        assert!((place[2] - z_layers[layer]).abs() < 0.05, "{text}");
        let reading = numbers_after(&text, "EM reads ", 3);
        // the model corrects the reading shown to the place pointed at (the
        // label rounds to 0.1 mm; the correction changes < 0.5 mm per mm)
        let pose = Pose::from_parts(
            Translation3::new(reading[0], reading[1], reading[2]),
            UnitQuaternion::identity(),
        );
        let c = model.correct(&pose);
        let corrected = c.receiver_in_transmitter.translation.vector;
        for a in 0..3 {
            assert!(
                (corrected[a] - place[a]).abs() < 0.15,
                "{text}: corrected to {corrected:?}"
            );
        }
        let d = corrected - pose.translation.vector;
        let tol = 0.01 + 0.05 * 1.5;
        assert!(
            (number_after(&text, "position correction ") - d.norm()).abs() < tol,
            "{text} vs {d:?}"
        );
        assert!((number_after(&text, "(dx ") - d.x).abs() < tol, "{text}");
        assert!((number_after(&text, "dy ") - d.y).abs() < tol, "{text}");
        let angle = c.receiver_in_transmitter.rotation.angle().to_degrees();
        assert!(
            (number_after(&text, "orientation correction ") - angle).abs() < 0.02,
            "{text}"
        );
        assert!(
            (number_after(&text, "expected error ") - c.expected_error_mm).abs() < 0.03,
            "{text}"
        );
        assert_eq!(text.contains("inside (interpolated)"), c.inside, "{text}");
        // where the model interpolates, the reading it implies is the
        // simulator's own (noise-free) reading at that place, to within
        // the model's error there
        if c.inside {
            inside_seen += 1;
            let truth = rig
                .reading_noise_free(
                    &Pose::from_parts(
                        Translation3::new(place[0], place[1], place[2]),
                        UnitQuaternion::identity(),
                    ),
                    true,
                )
                .unwrap()
                .translation
                .vector;
            let off = (truth - pose.translation.vector).norm();
            assert!(
                off < 2.0,
                "{text}: the simulator reads {truth:?} there ({off:.2} mm off)"
            );
            assert!(
                (truth - pose.translation.vector).norm() < 0.3 * d.norm(),
                "{text}"
            );
        }
    }
    assert!(inside_seen >= 2, "{inside_seen}");
    // the toggles switch the map and its legend
    click(&mut h, "Expected error");
    assert!(shows(&h, "expected error (mm)"));
    click(&mut h, "Orientation correction");
    assert!(shows(&h, "orientation correction (deg)"));
}

#[test]
fn a_setup_file_with_its_uncertainty_is_used_while_its_transforms_are_unedited() {
    let dir = tempfile::tempdir().unwrap();
    let setup_path = dir.path().join("setup_rig.json");
    let rig = emcal::devices::sim::Rig::new(&emcal::app::headless::sim_options(2));
    let u = emcal::core::hybrid::SetupUncertainty {
        transmitter_sigma_mm: 0.11,
        transmitter_sigma_deg: 0.05,
        receiver_sigma_mm: 0.07,
        receiver_sigma_deg: 0.04,
    };
    emcal::io::setup::write_setup_with(&setup_path, &rig.nominal_setup(), Some(&u)).unwrap();
    let mut h = harness(config(dir.path()));
    h.step();
    h.get_by_label("Setup file").focus();
    h.step();
    h.get_by_label("Setup file")
        .type_text(&setup_path.display().to_string());
    h.step();
    click(&mut h, "Load");
    until(&mut h, "the file read", |a| a.setup_form_uncertainty() == Some(u));
    click(&mut h, "Continue");
    assert_eq!(step(h.state()), Step::Rig);
    assert_eq!(h.state().wizard().unwrap().setup_uncertainty, Some(u));
    // edited, the transforms are no longer the file's: nothing is claimed
    click(&mut h, "‹ Back");
    h.get_by_label("Transmitter in generator marker").focus();
    h.step();
    h.get_by_label("Transmitter in generator marker").type_text(" ");
    h.step();
    click(&mut h, "Continue");
    assert_eq!(step(h.state()), Step::Rig);
    assert_eq!(h.state().wizard().unwrap().setup_uncertainty, None);
}
