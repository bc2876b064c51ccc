//! The simulated hybrid rig against its own ground truth: reproducibility,
//! the size and smoothness of the distortion, noise statistics, rates,
//! latency and drift conventions, pattern durations and the tracker's
//! dipole solve.

use emcal::core::hybrid::{HybridOptions, build_pairs};
use emcal::core::pose::Pose;
use emcal::core::sample::{Recording, Tool};
use emcal::core::temporal::ClockCorrection;
use emcal::devices::sim::{
    LatencyKind, MagneticTruth, Pattern, ReferencePolynomial, Rig, SimOptions, SweepPath,
};
use nalgebra::{Translation3, UnitQuaternion, Vector3};
use std::time::Instant;

fn rig(options: SimOptions) -> Rig {
    Rig::new(&options)
}

fn mean(v: impl IntoIterator<Item = f64>) -> f64 {
    let (s, n) = v.into_iter().fold((0.0, 0usize), |(s, n), x| (s + x, n + 1));
    s / n.max(1) as f64
}

fn position_error(a: &Pose, b: &Pose) -> f64 {
    (a.translation.vector - b.translation.vector).norm()
}

fn truth_at(truth: &[MagneticTruth], t_host_s: f64) -> &MagneticTruth {
    let i = truth.partition_point(|m| m.t_host_s < t_host_s);
    assert!(i < truth.len() && truth[i].t_host_s == t_host_s);
    &truth[i]
}

fn speeds_mm_s(truth: &[MagneticTruth]) -> Vec<f64> {
    let mut v: Vec<f64> = truth
        .windows(2)
        .map(|w| {
            position_error(&w[1].receiver_in_transmitter, &w[0].receiver_in_transmitter)
                / (w[1].t_physical_s - w[0].t_physical_s)
        })
        .collect();
    v.sort_by(f64::total_cmp);
    v
}

fn percentile(sorted: &[f64], p: f64) -> f64 {
    sorted[((sorted.len() - 1) as f64 * p).round() as usize]
}

#[test]
fn same_seed_gives_the_same_recording_and_another_seed_another() {
    let a = rig(SimOptions::default());
    let b = rig(SimOptions::default());
    let r1 = a.sweep(Pattern::C, 40.0, 7, 0.0);
    assert_eq!(r1, b.sweep(Pattern::C, 40.0, 7, 0.0));
    assert_eq!(a.truth_grid(20.0), b.truth_grid(20.0));
    assert_eq!(a.nominal_setup(), b.nominal_setup());
    assert_ne!(r1, a.sweep(Pattern::C, 40.0, 9, 0.0));
    let other = rig(SimOptions {
        seed: 2,
        ..SimOptions::default()
    });
    assert_ne!(r1, other.sweep(Pattern::C, 40.0, 7, 0.0));
    assert_ne!(a.nominal_setup(), other.nominal_setup());
    // the recording is time-ordered and every stream carries frame counters
    assert!(r1.samples.windows(2).all(|w| w[0].t_host_s <= w[1].t_host_s));
    assert!(r1.samples.iter().all(|s| s.frame.is_some()));
}

#[test]
fn uncorrected_grid_error_is_the_papers_with_metal_and_nil_without() {
    let grid = rig(SimOptions::default()).truth_grid(20.0);
    assert_eq!(grid.measured.len(), 11 * 11 * 2);
    let err = crate::common::mean_grid_error_mm(&grid, |m| *m);
    assert!((15.0..=30.0).contains(&err), "mean uncorrected error {err:.2} mm");
    let rot = mean(
        grid.measured
            .iter()
            .zip(&grid.truth)
            .map(|(m, t)| m.rotation.angle_to(&t.rotation).to_degrees()),
    );
    assert!(rot > 1.0, "metal distorts orientation too: {rot:.2} deg");

    let clean = rig(SimOptions {
        metal_scale: 0.0,
        ..SimOptions::noise_free()
    })
    .truth_grid(20.0);
    let worst = clean
        .measured
        .iter()
        .zip(&clean.truth)
        .map(|(m, t)| position_error(m, t))
        .fold(0.0, f64::max);
    assert!(worst < 1e-6, "metal-free noise-free grid error {worst:e} mm");

    // with noise, the static average of 50 readings leaves ~1.8/sqrt(50) mm
    let noisy = rig(SimOptions {
        metal_scale: 0.0,
        ..SimOptions::default()
    })
    .truth_grid(20.0);
    let err = crate::common::mean_grid_error_mm(&noisy, |m| *m);
    assert!((0.1..0.5).contains(&err), "averaged static noise {err:.3} mm");
}

#[test]
fn dipole_solve_reads_the_truth_without_metal_and_noise() {
    let sim = rig(SimOptions {
        metal_scale: 0.0,
        ..SimOptions::noise_free()
    });
    let rec = sim.sweep_with_truth(Pattern::B, 60.0, 3, 0.0);
    assert!(rec.magnetic_truth.len() > 100);
    for (m, s) in rec
        .magnetic_truth
        .iter()
        .zip(rec.recording.samples.iter().filter(|s| s.tool == Tool::Receiver))
    {
        assert!(s.valid);
        assert!(position_error(&s.tool_in_device, &m.receiver_in_transmitter) < 1e-6);
        assert!(
            s.tool_in_device
                .rotation
                .angle_to(&m.receiver_in_transmitter.rotation)
                < 1e-8
        );
    }
}

#[test]
fn distortion_is_smooth_but_not_a_polynomial() {
    let sim = rig(SimOptions::noise_free());
    let o = sim.options().clone();
    let centre = Vector3::from(o.volume.centre_mm);
    let half = Vector3::from(o.volume.size_mm) * 0.5;
    // dense noise-free data over the volume (the reading depends on the
    // position only, so one orientation is enough for the fit)
    let rotation = UnitQuaternion::from_euler_angles(2.9, 0.2, 0.4);
    let mut train = Vec::new();
    for iz in 0..5 {
        for iy in 0..21 {
            for ix in 0..21 {
                let p = centre
                    + Vector3::new(
                        -half.x + 10.0 * ix as f64,
                        -half.y + 10.0 * iy as f64,
                        -half.z + 5.0 * iz as f64,
                    );
                let truth = Pose::from_parts(Translation3::from(p), rotation);
                let meas = sim.reading_noise_free(&truth, true).unwrap();
                train.push((meas.translation.vector, p));
            }
        }
    }
    let grid = sim.truth_grid(20.0);
    let mut errors = Vec::new();
    for degree in 0..=5 {
        let fit = ReferencePolynomial::fit(&train, degree, centre.into(), half.into()).unwrap();
        errors.push(grid.mean_error_mm(|m| fit.correct(m)));
    }
    eprintln!("noise-free polynomial residual per degree (mm): {errors:.3?}");
    assert!(errors.windows(2).all(|w| w[1] < w[0]), "{errors:?}");
    // the paper's pattern C reaches 1.11 mm at degree 3 with noise, so the
    // noise-free field must be well below that at degree 3, yet no
    // polynomial of low degree is exact
    assert!(
        (0.25..=0.8).contains(&errors[3]),
        "degree-3 residual {:.3} mm",
        errors[3]
    );
    assert!(
        (0.1..=0.9).contains(&errors[4]),
        "degree-4 residual {:.3} mm",
        errors[4]
    );
    assert!(errors[5] > 0.05, "not a polynomial of degree 5 either");
}

#[test]
fn noise_statistics_match_the_options() {
    let sim = rig(SimOptions::default());
    let still = Pose::from_parts(
        Translation3::new(10.0, -20.0, 200.0),
        UnitQuaternion::from_euler_angles(3.0, 0.1, 0.2),
    );
    let rec = sim.static_recording(&still, 60.0, 5, 0.0);
    let rms_about_mean = |poses: &[Pose]| {
        let m = poses.iter().map(|p| p.translation.vector).sum::<Vector3<f64>>() / poses.len() as f64;
        mean(poses.iter().map(|p| (p.translation.vector - m).norm_squared())).sqrt()
    };
    let valid = |tool| {
        let s = rec.recording.stream(tool);
        s.poses
            .iter()
            .zip(&s.valid)
            .filter(|(_, v)| **v)
            .map(|(p, _)| *p)
            .collect::<Vec<_>>()
    };
    let em = valid(Tool::Receiver);
    let em_rms = rms_about_mean(&em);
    assert!((em_rms - 1.8).abs() < 0.12, "EM RMS {em_rms:.3} mm");
    let mean_rotation = rec.magnetic_truth[0].reading_noise_free.rotation;
    let em_deg = mean(
        em.iter()
            .map(|p| p.rotation.angle_to(&mean_rotation).to_degrees().powi(2)),
    )
    .sqrt();
    assert!((0.2..0.5).contains(&em_deg), "EM orientation RMS {em_deg:.3} deg");
    let optical = valid(Tool::Stylus);
    let op_rms = rms_about_mean(&optical);
    assert!((op_rms - 0.35).abs() < 0.03, "optical RMS {op_rms:.3} mm");
    let generator = valid(Tool::Generator);
    let g_rms = rms_about_mean(&generator);
    assert!((g_rms - 0.35).abs() < 0.03, "generator RMS {g_rms:.3} mm");

    // rates: 40 Hz and 20 Hz by default, and as configured
    let (n_em, _) = rec.recording.count(Tool::Receiver);
    let (n_op, _) = rec.recording.count(Tool::Stylus);
    assert!((n_em as f64 - 2400.0).abs() <= 1.0, "{n_em}");
    assert!((n_op as f64 - 1200.0).abs() <= 1.0, "{n_op}");
    let fast = rig(SimOptions {
        em_rate_hz: 100.0,
        optical_rate_hz: 60.0,
        ..SimOptions::default()
    })
    .static_recording(&still, 10.0, 5, 0.0);
    assert!((fast.recording.count(Tool::Receiver).0 as f64 - 1000.0).abs() <= 1.0);
    assert!((fast.recording.count(Tool::Stylus).0 as f64 - 600.0).abs() <= 1.0);

    // host timestamps: regular grid plus ~1 ms jitter
    let t = rec.recording.stream(Tool::Receiver).t_s;
    let dev = t.windows(2).map(|w| w[1] - w[0] - 0.025).map(|d| d * d);
    let jitter = (mean(dev) / 2.0).sqrt();
    assert!((jitter - 0.001).abs() < 0.0002, "jitter {jitter:.5} s");
}

#[test]
fn occlusions_and_invalid_samples_occur_in_short_bursts() {
    let sim = rig(SimOptions {
        em_invalid_fraction: 0.01,
        ..SimOptions::default()
    });
    let rec = sim.sweep(Pattern::E, 40.0, 2, 0.0);
    let stylus = rec.stream(Tool::Stylus);
    let invalid = stylus.valid.iter().filter(|v| !**v).count();
    assert!(invalid > 0, "a ~48 s sweep has some occlusions");
    assert!((invalid as f64) < 0.15 * stylus.len() as f64);
    // bursts: no run of invalid frames longer than 0.6 s at 20 Hz
    let mut run = 0;
    for v in &stylus.valid {
        run = if *v { 0 } else { run + 1 };
        assert!(run <= 13);
    }
    let (n, v) = rec.count(Tool::Receiver);
    assert!(n > v && ((n - v) as f64) < 0.03 * n as f64, "{n} {v}");
    // the generator stays visible
    let (ng, vg) = rec.count(Tool::Generator);
    assert_eq!(ng, vg);
}

/// Mean distance between the pairs' optical truth and the simulator's truth.
fn pair_truth_error(
    rec: &Recording,
    truth: &[MagneticTruth],
    setup_of: &Rig,
    clock: &ClockCorrection,
) -> f64 {
    let pairs = build_pairs(rec, &setup_of.nominal_setup(), clock, &HybridOptions::default()).unwrap();
    assert!(pairs.pairs.len() > truth.len() / 2);
    mean(
        pairs
            .pairs
            .iter()
            .map(|p| position_error(&p.truth, &truth_at(truth, p.t_s).receiver_in_transmitter)),
    )
}

#[test]
fn hybrid_pairs_with_the_true_clock_give_the_truth() {
    let sim = rig(SimOptions::default());
    let rec = sim.latency_recording_with_truth(LatencyKind::InPlace, 4, 0.0);
    let speeds = speeds_mm_s(&rec.magnetic_truth);
    let median = percentile(&speeds, 0.5);
    assert!(
        (180.0..=400.0).contains(&median),
        "in-place median speed {median:.0} mm/s"
    );
    let with_clock = pair_truth_error(
        &rec.recording,
        &rec.magnetic_truth,
        &sim,
        &ClockCorrection::from_latency_s(0.028),
    );
    let without = pair_truth_error(&rec.recording, &rec.magnetic_truth, &sim, &ClockCorrection::ZERO);
    // truth within optical noise and the set-up errors; 28 ms at ~180 mm/s is ~5 mm
    assert!(with_clock < 1.2, "{with_clock:.3} mm");
    assert!(without > 2.5 * with_clock, "{without:.3} vs {with_clock:.3} mm");
}

#[test]
fn clock_drift_follows_the_clock_correction_convention() {
    let sim = rig(SimOptions {
        drift_ppm: 50.0,
        ..SimOptions::noise_free()
    });
    let t0 = 1000.0;
    let rec = sim.latency_recording_with_truth(LatencyKind::MetalFree, 1, t0);
    let clock = ClockCorrection {
        latency_s: 0.028,
        drift_ppm: 50.0,
        t_ref_s: 0.0,
    };
    for m in &rec.magnetic_truth {
        assert!((clock.magnetic_to_optical_s(m.t_host_s) - m.t_physical_s).abs() < 1e-9);
    }
    let right = pair_truth_error(&rec.recording, &rec.magnetic_truth, &sim, &clock);
    let latency_only = pair_truth_error(
        &rec.recording,
        &rec.magnetic_truth,
        &sim,
        &ClockCorrection::from_latency_s(0.028),
    );
    // interpolation error of the 20 Hz optical stream only (fast motion,
    // median ~175 mm/s: linear interpolation between 50 ms samples)
    assert!(right < 1.0, "{right:.3} mm");
    assert!(latency_only > 3.0 * right, "{latency_only:.3} vs {right:.3} mm");
}

#[test]
fn latency_recordings_have_the_intended_motion() {
    let sim = rig(SimOptions::default());
    let free = sim.latency_recording_with_truth(LatencyKind::MetalFree, 3, 0.0);
    let duration = free.magnetic_truth.last().unwrap().t_host_s - free.magnetic_truth[0].t_host_s;
    assert!((39.0..=41.0).contains(&duration));
    let s = speeds_mm_s(&free.magnetic_truth);
    let (p05, p95) = (percentile(&s, 0.05), percentile(&s, 0.95));
    eprintln!(
        "metal-free speeds: 5% {p05:.0}, 50% {:.0}, 95% {p95:.0} mm/s",
        percentile(&s, 0.5)
    );
    assert!(p05 < 60.0 && p95 > 300.0 && p95 < 700.0, "{p05} {p95}");
    // metal-free: the readings are the truth but for noise
    let pairs: Vec<f64> = free
        .magnetic_truth
        .iter()
        .map(|m| position_error(&m.reading_noise_free, &m.receiver_in_transmitter))
        .collect();
    assert!(pairs.iter().all(|e| *e < 1e-6));
    let in_place = sim.latency_recording_with_truth(LatencyKind::InPlace, 3, 0.0);
    let duration = in_place.magnetic_truth.last().unwrap().t_host_s - in_place.magnetic_truth[0].t_host_s;
    assert!((14.5..=15.5).contains(&duration));
    let distorted = mean(
        in_place
            .magnetic_truth
            .iter()
            .map(|m| position_error(&m.reading_noise_free, &m.receiver_in_transmitter)),
    );
    assert!(
        distorted > 5.0,
        "in-place recording is inside the distorted volume: {distorted:.2} mm"
    );
}

#[test]
fn pattern_durations_and_point_counts_are_the_papers() {
    let sim = rig(SimOptions::default());
    // paper: points for the final model and acquisition time of both sweeps
    let paper = [
        (Pattern::A, 231.0, 7.0),
        (Pattern::B, 658.0, 20.0),
        (Pattern::C, 1160.0, 35.0),
        (Pattern::D, 1922.0, 58.0),
        (Pattern::E, 3242.0, 97.0),
    ];
    let volume = sim.options().volume;
    for (pattern, points, seconds) in paper {
        let v = sim.sweep_with_truth(pattern, 40.0, 10, 0.0);
        let w = sim.sweep_with_truth(pattern, 40.0, 11, 100.0);
        let span = |r: &emcal::devices::sim::SimulatedRecording| {
            r.magnetic_truth.last().unwrap().t_host_s - r.magnetic_truth[0].t_host_s
        };
        let duration = span(&v) + span(&w);
        let valid = v.recording.count(Tool::Receiver).1 + w.recording.count(Tool::Receiver).1;
        eprintln!("pattern {pattern:?}: {duration:.1} s, {valid} valid EM samples");
        assert!(
            (duration / seconds - 1.0).abs() < 0.15,
            "{pattern:?}: {duration:.1} s"
        );
        let ratio = valid as f64 / points;
        assert!((0.9..1.45).contains(&ratio), "{pattern:?}: {valid} points");
        // half the speed, twice the time
        let slow = sim.sweep_with_truth(pattern, 20.0, 10, 0.0);
        // (the hand's speed varies by +-30% over several seconds, so short
        // sweeps average it less well)
        let tolerance = if matches!(pattern, Pattern::A | Pattern::B) {
            0.4
        } else {
            0.2
        };
        let ratio = span(&slow) / span(&v);
        assert!((ratio - 2.0).abs() < tolerance, "{pattern:?}: {ratio:.2}");
        // the truth stays near the volume (the hand overshoots the edges and
        // sways off its lines by up to ~20 mm)
        for m in v.magnetic_truth.iter().chain(&w.magnetic_truth) {
            let p = m.receiver_in_transmitter.translation.vector;
            for a in 0..3 {
                let off = (p[a] - volume.centre_mm[a]).abs() - 0.5 * volume.size_mm[a];
                assert!(off < 25.0, "{pattern:?} leaves the volume by {off:.1} mm");
            }
        }
    }
}

#[test]
fn the_two_sweeps_of_a_raster_cover_the_volume_along_different_paths() {
    let sim = rig(SimOptions::default());
    let v = sim.sweep_path(Pattern::C, SweepPath::V, 40.0, 1, 0.0);
    let w = sim.sweep_path(Pattern::C, SweepPath::VPrime, 40.0, 1, 0.0);
    // V runs its rows along x, V' along y: compare the mean |velocity| per axis
    let axis_motion = |r: &emcal::devices::sim::SimulatedRecording| {
        let mut acc = Vector3::zeros();
        for m in r.magnetic_truth.windows(2) {
            acc += (m[1].receiver_in_transmitter.translation.vector
                - m[0].receiver_in_transmitter.translation.vector)
                .abs();
        }
        acc
    };
    let (a, b) = (axis_motion(&v), axis_motion(&w));
    assert!(a.x > 1.5 * a.y && b.y > 1.5 * b.x, "{a:?} {b:?}");
    // both reach all four quadrants of the x-y area
    for r in [&v, &w] {
        let c = sim.options().volume.centre_mm;
        let mut quadrants = [false; 4];
        for m in &r.magnetic_truth {
            let p = m.receiver_in_transmitter.translation.vector;
            let q = usize::from(p.x > c[0] + 50.0) + 2 * usize::from(p.y > c[1] + 50.0);
            if (p.x - c[0]).abs() > 50.0 && (p.y - c[1]).abs() > 50.0 {
                quadrants[q] = true;
            }
        }
        assert!(quadrants.iter().all(|q| *q), "{quadrants:?}");
    }
    // the rod tilts by tens of degrees during a sweep
    let r0 = v.magnetic_truth[0].receiver_in_transmitter.rotation;
    let max_tilt = v
        .magnetic_truth
        .iter()
        .map(|m| m.receiver_in_transmitter.rotation.angle_to(&r0).to_degrees())
        .fold(0.0, f64::max);
    assert!((10.0..=70.0).contains(&max_tilt), "{max_tilt:.1} deg");
}

#[test]
fn live_samples_are_endless_time_ordered_and_continuous() {
    let sim = rig(SimOptions::default());
    let samples: Vec<_> = sim.live(Pattern::A, 80.0, 5, 10.0).take(80 * 30).collect();
    assert!(samples.windows(2).all(|w| w[0].t_host_s <= w[1].t_host_s));
    assert!(samples[0].t_host_s >= 10.0 - 0.01);
    let last = samples.last().unwrap().t_host_s;
    // pattern A's sweep lasts under 2 s at 80 mm/s: many rounds were joined
    assert!(last > 10.0 + 15.0, "{last}");
    let em: Vec<_> = samples
        .iter()
        .filter(|s| s.tool == Tool::Receiver && s.valid)
        .collect();
    for w in em.windows(2) {
        let step = position_error(&w[0].tool_in_device, &w[1].tool_in_device);
        assert!(step < 25.0, "jump of {step:.1} mm at {}", w[1].t_host_s);
        assert!(w[1].frame > w[0].frame);
    }
}

#[test]
fn a_polynomial_fitted_on_two_pattern_c_sweeps_reaches_the_papers_accuracy() {
    let sim = rig(SimOptions::default());
    let o = sim.options().clone();
    let clock = ClockCorrection::from_latency_s(o.latency_s);
    let mut train = Vec::new();
    for (seed, t0) in [(0, 0.0), (1, 40.0)] {
        let rec = sim.sweep(Pattern::C, 40.0, seed, t0);
        let pairs = build_pairs(&rec, &sim.nominal_setup(), &clock, &HybridOptions::default()).unwrap();
        train.extend(
            pairs
                .pairs
                .iter()
                .map(|p| (p.measured.translation.vector, p.truth.translation.vector)),
        );
    }
    let grid = sim.truth_grid(20.0);
    let centre = Vector3::from(o.volume.centre_mm);
    let half = Vector3::from(o.volume.size_mm) * 0.5;
    let errors: Vec<f64> = (0..=4)
        .map(|degree| {
            let fit = ReferencePolynomial::fit(&train, degree, centre.into(), half.into()).unwrap();
            grid.mean_error_mm(|m| fit.correct(m))
        })
        .collect();
    eprintln!("{} pairs; grid error per degree (mm): {errors:.3?}", train.len());
    // the paper: 23.3 mm -> 1.11 mm (degree 3) / 1.08 mm (degree 4) for pattern C
    let best = errors[3].min(errors[4]);
    assert!((0.6..=1.3).contains(&best), "{errors:?}");
    assert!(errors[0] > 10.0 * best);
}

#[test]
fn simulation_is_fast() {
    let sim = rig(SimOptions::default());
    let t = Instant::now();
    let rec = sim.sweep(Pattern::C, 40.0, 1, 0.0);
    let sweep_s = t.elapsed().as_secs_f64();
    let t = Instant::now();
    let grid = sim.truth_grid(20.0);
    let grid_s = t.elapsed().as_secs_f64();
    eprintln!(
        "pattern C sweep ({} samples): {:.1} ms; truth grid ({} nodes): {:.1} ms",
        rec.samples.len(),
        sweep_s * 1e3,
        grid.truth.len(),
        grid_s * 1e3
    );
    // generous bounds for the unoptimised test profile on a loaded machine
    assert!(sweep_s < 2.0 && grid_s < 2.0);
}

/// Corrected mean grid error (mm) and the fit's report after calibrating
/// with emcal's core on two simulated sweeps of `pattern`.
fn calibrate_on(
    sim: &Rig,
    pattern: Pattern,
    latency: Option<f64>,
) -> (f64, f64, emcal::core::calibration::FitReport) {
    use emcal::core::calibration::{CalibrationOptions, LatencySource, calibrate};
    let v = sim.sweep(pattern, 40.0, 10, 0.0);
    let w = sim.sweep(pattern, 40.0, 11, 120.0);
    let options = CalibrationOptions {
        volume: Some(sim.options().volume),
        ..CalibrationOptions::default()
    };
    let source = match latency {
        Some(ms) => LatencySource::FixedMs(ms),
        None => LatencySource::FromSweeps,
    };
    let cal = calibrate(&[&v, &w], &sim.nominal_setup(), source, &options).unwrap();
    let grid = sim.truth_grid(20.0);
    let corrected =
        crate::common::mean_grid_error_mm(&grid, |m| cal.model.correct(m).receiver_in_transmitter);
    let uncorrected = crate::common::mean_grid_error_mm(&grid, |m| *m);
    (corrected, uncorrected, cal.report)
}

#[test]
fn emcal_core_calibrates_the_simulated_pattern_c_to_the_papers_accuracy() {
    let sim = rig(SimOptions::default());
    let (corrected, uncorrected, report) = calibrate_on(&sim, Pattern::C, Some(28.0));
    eprintln!(
        "pattern C: {uncorrected:.2} -> {corrected:.3} mm, degree {} (estimate {:.3} mm), {} pairs",
        report.cv.chosen_position.polynomial_degree(),
        report.cv.estimated_accuracy_mm,
        report.points.total
    );
    assert!(corrected <= 1.2 && uncorrected >= 15.0 * corrected);
}

#[test]
fn more_coverage_gives_a_higher_degree_and_a_lower_error() {
    let sim = rig(SimOptions::default());
    let mut rows = Vec::new();
    for pattern in [Pattern::B, Pattern::C, Pattern::E] {
        let (corrected, _, report) = calibrate_on(&sim, pattern, Some(28.0));
        eprintln!(
            "pattern {pattern:?}: {corrected:.3} mm, degree {}, estimate {:.3} mm, {} pairs",
            report.cv.chosen_position.polynomial_degree(),
            report.cv.estimated_accuracy_mm,
            report.points.total
        );
        rows.push((corrected, report.cv.chosen_position.polynomial_degree()));
    }
    assert!(rows[0].0 > rows[1].0 && rows[1].0 > rows[2].0, "{rows:?}");
    assert!(rows[0].1 <= rows[1].1 && rows[1].1 <= rows[2].1, "{rows:?}");
}

/// Positions of the true receiver across the passes of a sweep: for the
/// samples in the middle part of the passes (more than 25 mm from both ends
/// along the pass direction `along`), the coordinate across (`across`),
/// relative to the volume's centre.
fn across_in_the_middle(
    r: &emcal::devices::sim::SimulatedRecording,
    centre: [f64; 3],
    half: [f64; 3],
    along: usize,
    across: usize,
) -> Vec<f64> {
    r.magnetic_truth
        .iter()
        .map(|m| m.receiver_in_transmitter.translation.vector)
        .filter(|p| (p[along] - centre[along]).abs() < half[along] - 25.0)
        .map(|p| p[across] - centre[across])
        .collect()
}

/// Gaps over `gap_mm` split sorted values into clusters: (centre, spread) of each.
fn clusters(mut v: Vec<f64>, gap_mm: f64) -> Vec<(f64, f64)> {
    v.sort_by(f64::total_cmp);
    let mut out: Vec<Vec<f64>> = vec![];
    for x in v {
        match out.last_mut() {
            Some(c) if x - c[c.len() - 1] <= gap_mm => c.push(x),
            _ => out.push(vec![x]),
        }
    }
    out.iter()
        .map(|c| (0.5 * (c[0] + c[c.len() - 1]), c[c.len() - 1] - c[0]))
        .collect()
}

#[test]
fn straight_sweeps_make_evenly_spaced_passes_edge_to_edge_without_sway() {
    use emcal::devices::sim::SweepStyle;
    let straight = rig(SimOptions {
        sweep_style: SweepStyle::Straight,
        ..SimOptions::default()
    });
    let volume = straight.options().volume;
    let (c, half) = (volume.centre_mm, volume.size_mm.map(|s| 0.5 * s));
    for (pattern, passes) in [(Pattern::B, 2), (Pattern::C, 3), (Pattern::D, 5), (Pattern::E, 9)] {
        for (path, along, across) in [(SweepPath::V, 0, 1), (SweepPath::VPrime, 1, 0)] {
            let r = straight.sweep_path(pattern, path, 40.0, 3, 0.0);
            let found = clusters(across_in_the_middle(&r, c, half, along, across), 8.0);
            let what = format!("{pattern:?} {path:?}");
            assert_eq!(found.len(), passes, "{what}: passes at {found:.1?}");
            // from edge to edge (the hand's slow wander and a row shift of a few mm)
            let spacing = 2.0 * half[across] / (passes - 1) as f64;
            for (k, (at, width)) in found.iter().enumerate() {
                let planned = -half[across] + spacing * k as f64;
                assert!((at - planned).abs() < 10.0, "{what}: pass {k} at {at:.1} mm");
                // straight: the hand stays within a few mm of its line
                assert!(*width < 12.0, "{what}: pass {k} spreads over {width:.1} mm");
            }
            // the passes run the whole length of the volume
            let reach = r
                .magnetic_truth
                .iter()
                .map(|m| m.receiver_in_transmitter.translation.vector[along] - c[along]);
            let (lo, hi) = reach.fold((f64::INFINITY, f64::NEG_INFINITY), |(l, h), x| {
                (l.min(x), h.max(x))
            });
            assert!(
                lo < -half[along] + 5.0 && hi > half[along] - 5.0,
                "{what}: {lo:.1}..{hi:.1}"
            );
            // and stay in the slab, at more than one height
            let z: Vec<f64> = r
                .magnetic_truth
                .iter()
                .map(|m| m.receiver_in_transmitter.translation.vector.z - c[2])
                .collect();
            let (zlo, zhi) = z.iter().fold((f64::INFINITY, f64::NEG_INFINITY), |(l, h), x| {
                (l.min(*x), h.max(*x))
            });
            assert!(
                zlo > -half[2] - 2.0 && zhi < half[2] + 2.0,
                "{what}: z {zlo:.1}..{zhi:.1}"
            );
            assert!(zhi - zlo > 8.0, "{what}: z {zlo:.1}..{zhi:.1}");
        }
    }
    // the free hand's sway blurs the passes of the same pattern together
    let swaying = rig(SimOptions::default());
    let r = swaying.sweep_path(Pattern::E, SweepPath::V, 40.0, 3, 0.0);
    let found = clusters(across_in_the_middle(&r, c, half, 0, 1), 8.0);
    assert!(
        found.len() < 9,
        "swaying passes should not be straight: {found:.1?}"
    );
}

/// Grid error (mm) per degree 0..=4 of free polynomials fitted on all pairs
/// (true clock) of two sweeps of `pattern`, on the rig's 10 mm truth grid,
/// with the uncorrected error and the grid.
fn free_polynomials_on(
    sim: &Rig,
    pattern: Pattern,
    seed: u64,
) -> (Vec<f64>, f64, emcal::devices::sim::TruthGrid) {
    let o = sim.options();
    let [v, w] = sim.sweep_pair(pattern, 40.0, seed);
    let mut pairs = sim.true_clock_pairs(&v);
    pairs.extend(sim.true_clock_pairs(&w));
    let grid = sim.truth_grid(10.0);
    let half = o.volume.size_mm.map(|s| 0.5 * s);
    let errors = (0..=4)
        .map(|d| {
            let fit = ReferencePolynomial::fit(&pairs, d, o.volume.centre_mm, half).unwrap();
            grid.mean_error_mm(|m| fit.correct(m))
        })
        .collect();
    let uncorrected = grid.mean_error_mm(|m| *m);
    (errors, uncorrected, grid)
}

#[test]
fn the_harder_field_defeats_polynomials_on_pattern_e_but_not_the_tracker() {
    use emcal::devices::sim::{FieldKind, SweepStyle};
    for style in [SweepStyle::Swaying, SweepStyle::Straight] {
        let options = |field: FieldKind| SimOptions {
            sweep_style: style,
            metal: field.metal(),
            ..SimOptions::default()
        };
        let harder = rig(options(FieldKind::Harder));
        let (errors, uncorrected, grid) = free_polynomials_on(&harder, Pattern::E, 1);
        let best = errors.iter().copied().fold(f64::INFINITY, f64::min);
        eprintln!("harder field, {style:?} E: uncorrected {uncorrected:.2} mm, polynomials {errors:.2?}");
        // the tracker's solve converged at every node of the whole volume
        assert_eq!(grid.failed, 0);
        assert!((20.0..=30.0).contains(&uncorrected), "{uncorrected}");
        assert!(best >= 3.0, "best polynomial {best:.2} mm");
        // the same sweeps on the default field: polynomials do follow it
        let default = rig(options(FieldKind::Default));
        let (errors, _, _) = free_polynomials_on(&default, Pattern::E, 1);
        let best_default = errors.iter().copied().fold(f64::INFINITY, f64::min);
        assert!(best_default < 1.5, "default field: {errors:.2?}");
    }
    // the distortion stays continuous up to the corner by the object (the
    // solve finds one smooth minimum, no jumps to another)
    let sim = rig(SimOptions {
        metal: FieldKind::Harder.metal(),
        ..SimOptions::noise_free()
    });
    let o = sim.options().clone();
    let rotation = UnitQuaternion::from_euler_angles(2.9, 0.2, 0.4);
    let corner = Vector3::new(
        o.volume.centre_mm[0] - 0.5 * o.volume.size_mm[0],
        o.volume.centre_mm[1] + 0.5 * o.volume.size_mm[1],
        o.volume.centre_mm[2] + 0.5 * o.volume.size_mm[2],
    );
    let centre = Vector3::from(o.volume.centre_mm);
    let n = 150;
    let step_mm = (corner - centre).norm() / n as f64;
    let mut previous: Option<Vector3<f64>> = None;
    let mut steepest: f64 = 0.0;
    for k in 0..=n {
        let p = centre + (corner - centre) * (k as f64 / n as f64);
        let truth = Pose::from_parts(Translation3::from(p), rotation);
        let error = sim.reading_noise_free(&truth, true).unwrap().translation.vector - p;
        if let Some(e) = previous {
            steepest = steepest.max((error - e).norm() / step_mm);
        }
        previous = Some(error);
    }
    eprintln!(
        "harder field: error {:.1} mm at the corner, steepest change {steepest:.2} mm/mm",
        previous.unwrap().norm()
    );
    // (a jump to another minimum would move the reading by tens of mm at once)
    assert!(steepest < 12.0, "{steepest}");
    assert!(
        previous.unwrap().norm() > 30.0,
        "the object distorts its corner strongly"
    );
}

#[test]
fn simulate_and_headless_run_take_the_sweep_style_and_the_field() {
    use emcal::devices::sim::FieldKind;
    use emcal::io::pose_csv::read_poses;
    use std::process::Command;
    let dir = tempfile::tempdir().unwrap();
    let simulate = |style: &str, field: &str| {
        let out = dir.path().join(format!("{style}-{field}"));
        let o = Command::new(crate::common::emcal_bin())
            .args([
                "simulate",
                "--pattern",
                "B",
                "--seed",
                "4",
                "--style",
                style,
                "--field",
                field,
            ])
            .arg("--out")
            .arg(&out)
            .output()
            .unwrap();
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        out
    };
    let straight_harder = simulate("straight", "harder");
    let swaying_harder = simulate("swaying", "harder");
    let straight_default = simulate("straight", "default");
    let grid = |dir: &std::path::Path| read_poses(&dir.join("truth/grid_measured.csv")).unwrap();
    // the field reaches the rig: the grid is the harder rig's own truth grid
    let expected = rig(SimOptions {
        seed: 4,
        metal: FieldKind::Harder.metal(),
        ..SimOptions::default()
    })
    .truth_grid(20.0);
    let written = grid(&straight_harder);
    assert_eq!(written.len(), expected.measured.len());
    for (row, m) in written.iter().zip(&expected.measured) {
        assert!(position_error(&row.receiver_in_transmitter, m) < 1e-6);
    }
    assert!(
        position_error(
            &grid(&straight_default)[0].receiver_in_transmitter,
            &expected.measured[0]
        ) > 0.1
    );
    // the style reaches the operator (and only the sweeps)
    let sweep = |dir: &std::path::Path| std::fs::read(dir.join("V.csv")).unwrap();
    assert_ne!(sweep(&straight_harder), sweep(&swaying_harder));
    assert_eq!(grid(&straight_harder), grid(&swaying_harder));
    // bad names are usage errors naming the choices
    let o = Command::new(crate::common::emcal_bin())
        .args(["simulate", "--style", "wobbly", "--out"])
        .arg(dir.path().join("x"))
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&o.stderr).contains("straight"));
    // the headless wizard runs on the same options
    let out = dir.path().join("run");
    let o = Command::new(crate::common::emcal_bin())
        .args(["run", "--headless", "--sim", "--skip-latency", "--pattern", "C"])
        .args(["--style", "straight", "--field", "harder", "--out"])
        .arg(&out)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert!(out.join("model.json").is_file());
}
