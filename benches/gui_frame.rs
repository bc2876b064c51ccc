//! Per-frame work of the sweep and results screens with 5,000 sweep points
//! (egui_kittest Harness steps, no rendering). Target: < 4 ms per frame.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use criterion::{Criterion, criterion_group, criterion_main};
use egui_kittest::Harness;
use emcal::app::gui::{AppConfig, EmcalApp};
use emcal::app::wizard::{Action, Capture, Step};

fn at_sweep_with_points(dir: &std::path::Path) -> Harness<'static, EmcalApp> {
    let mut h = Harness::builder()
        .with_size(egui::vec2(1280.0, 800.0))
        .build_ui_state(
            |ui, app: &mut EmcalApp| app.show(ui),
            EmcalApp::new(AppConfig::fast(dir)),
        );
    h.step();
    let rig = h.state().rig().unwrap().clone();
    let s = h.state_mut().session_mut().unwrap();
    s.clear_devices();
    s.act(Action::SetSetup(rig.nominal_setup()));
    s.act(Action::Continue);
    s.act(Action::SkipRig);
    s.act(Action::SkipLatency);
    s.act(Action::Start);
    assert_eq!(s.wizard.step(), Step::SweepV, "the bench must reach sweep V");
    // 5,000 EM points (plus their optical samples), fed as they would arrive.
    let mut t0 = 0.0;
    let mut seed = 1;
    while s.wizard.capture(Capture::V).map_or(0, |c| c.magnetic_valid) < 5000 {
        let rec = rig.sweep(emcal::devices::sim::Pattern::E, 40.0, seed, t0);
        t0 = rec.samples.last().map_or(t0, |x| x.t_host_s) + 0.1;
        seed += 1;
        assert!(seed < 40, "sweep V does not take the samples fed to it");
        for chunk in rec.samples.chunks(64) {
            s.handle(emcal::app::wizard::Event::Samples(chunk.to_vec()));
        }
    }
    h.step();
    h
}

fn bench(c: &mut Criterion) {
    let dir = tempfile::tempdir().unwrap();
    let mut h = at_sweep_with_points(dir.path());
    assert_eq!(h.state().wizard().unwrap().step(), Step::SweepV);
    c.bench_function("sweep screen frame (5,000 points)", |b| b.iter(|| h.step()));
    // Results: finish both sweeps with the same data and compute.
    let s = h.state_mut().session_mut().unwrap();
    s.act(Action::Stop);
    let v = s.wizard.capture(Capture::V).unwrap().recording.clone();
    s.act(Action::Start);
    s.handle(emcal::app::wizard::Event::Samples(v.samples));
    s.act(Action::Stop);
    let start = std::time::Instant::now();
    while h.state().wizard().unwrap().step() != Step::Review && start.elapsed().as_secs() < 60 {
        h.step();
    }
    c.bench_function("results screen frame (5,000 points)", |b| b.iter(|| h.step()));
}

criterion_group!(benches, bench);
criterion_main!(benches);
