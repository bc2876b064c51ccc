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
    assert!(h.state().wizard().unwrap().latency_skipped);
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
    click(&mut h, "Discard");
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
