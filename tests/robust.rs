//! Issue 9's robustness checks: bad optical samples (1% spikes of 30-80 mm,
//! one swapped marker) barely move the fit, and the report counts what was
//! rejected. The truth is the simulator's static grid, not the engine.

use crate::common::mean_grid_error_mm;
use emcal::core::calibration::{Calibration, CalibrationOptions, LatencySource, calibrate};
use emcal::core::pose::Pose;
use emcal::core::sample::{Recording, Tool};
use emcal::devices::sim::{Pattern, Rig, SimOptions};
use nalgebra::{Translation3, Vector3};
use rand::{Rng, SeedableRng};

fn sweeps(rig: &Rig, pattern: Pattern) -> (Recording, Recording) {
    let v = rig.sweep(pattern, 40.0, 2, 0.0);
    let t1 = v.samples.iter().map(|s| s.t_host_s).fold(0.0, f64::max) + 5.0;
    (v.clone(), rig.sweep(pattern, 40.0, 3, t1))
}

fn fit(rig: &Rig, v: &Recording, w: &Recording) -> Calibration {
    calibrate(
        &[v, w],
        &rig.nominal_setup(),
        LatencySource::FixedMs(28.0),
        &CalibrationOptions::default(),
    )
    .unwrap()
}

/// Shift a random 1% of the stylus samples by 30-80 mm in a random direction.
fn spike(rec: &mut Recording, seed: u64) -> usize {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let mut n = 0;
    for s in rec
        .samples
        .iter_mut()
        .filter(|s| s.tool == Tool::Stylus && s.valid)
    {
        if rng.random_bool(0.01) {
            let dir = Vector3::new(
                rng.random_range(-1.0..1.0),
                rng.random_range(-1.0..1.0),
                rng.random_range(-1.0..1.0),
            )
            .normalize();
            let len = rng.random_range(30.0..80.0);
            let t = s.tool_in_device.translation.vector + dir * len;
            s.tool_in_device = Pose::from_parts(Translation3::from(t), s.tool_in_device.rotation);
            n += 1;
        }
    }
    n
}

#[test]
fn optical_spikes_and_a_swapped_marker_cost_under_ten_percent() {
    let rig = Rig::new(&SimOptions::default());
    let grid = rig.truth_grid(10.0);
    let (v, w) = sweeps(&rig, Pattern::C);
    let clean = fit(&rig, &v, &w);
    let clean_mm = mean_grid_error_mm(&grid, |m| clean.model.correct(m).receiver_in_transmitter);
    assert_eq!(
        clean.report.rejected.total(),
        clean.report.rejected.residual_outliers
    );

    // 1% optical spikes of 30-80 mm in both sweeps
    let (mut vs, mut ws) = (v.clone(), w.clone());
    let injected = spike(&mut vs, 7) + spike(&mut ws, 8);
    let spiked = fit(&rig, &vs, &ws);
    let spiked_mm = mean_grid_error_mm(&grid, |m| spiked.model.correct(m).receiver_in_transmitter);
    eprintln!(
        "clean {clean_mm:.3} mm; {injected} spikes -> {spiked_mm:.3} mm, rejected {:?}",
        spiked.report.rejected
    );
    assert!(
        spiked_mm <= 1.1 * clean_mm,
        "spikes: {spiked_mm} vs clean {clean_mm}"
    );
    assert!(
        spiked.report.rejected.total() >= injected,
        "{:?}",
        spiked.report.rejected
    );
    assert!(spiked.report.warnings.iter().any(|w| w.contains("rejected")));

    // one stylus row that is really the generator marker (a swapped marker)
    let mut vm = v.clone();
    let generator = vm
        .samples
        .iter()
        .find(|s| s.tool == Tool::Generator && s.valid)
        .map(|s| s.tool_in_device)
        .unwrap();
    let i = vm
        .samples
        .iter()
        .enumerate()
        .filter(|(_, s)| s.tool == Tool::Stylus && s.valid)
        .nth(300)
        .map(|(i, _)| i)
        .unwrap();
    vm.samples[i].tool_in_device = generator;
    let swapped = fit(&rig, &vm, &w);
    let swapped_mm = mean_grid_error_mm(&grid, |m| swapped.model.correct(m).receiver_in_transmitter);
    eprintln!(
        "swapped marker -> {swapped_mm:.3} mm, rejected {:?}",
        swapped.report.rejected
    );
    assert!(
        swapped_mm <= 1.1 * clean_mm,
        "swap: {swapped_mm} vs clean {clean_mm}"
    );
    assert!(swapped.report.rejected.total() > 0);
}

#[test]
fn an_absurd_em_coordinate_is_rejected_not_fitted() {
    let rig = Rig::new(&SimOptions::default());
    let (mut v, w) = sweeps(&rig, Pattern::C);
    let i = v
        .samples
        .iter()
        .position(|s| s.tool == Tool::Receiver && s.valid)
        .unwrap()
        + 40;
    let mut t = v.samples[i].tool_in_device.translation.vector;
    t.x = 1.8e19;
    v.samples[i].tool_in_device =
        Pose::from_parts(Translation3::from(t), v.samples[i].tool_in_device.rotation);
    let cal = fit(&rig, &v, &w);
    assert!(cal.report.rejected.non_physical >= 1, "{:?}", cal.report.rejected);
    let grid = rig.truth_grid(20.0);
    let after = mean_grid_error_mm(&grid, |m| cal.model.correct(m).receiver_in_transmitter);
    assert!(after < 2.0, "corrected {after} mm");
}
