//! The fitting core end to end on synthetic data with a known truth:
//! polynomial recovery, identity on undistorted data, order independence,
//! degree selection, spatial folds, the extrapolation guard (pattern A),
//! orientation recovery, bad input, and `calibrate` on recordings.
//!
//! The synthetic rig here is our own (independent of `devices::sim`): a
//! smooth non-polynomial distortion (a dipole-like source below the volume
//! plus a gentle rotation field), EM at 40 Hz and optical at 20 Hz with a
//! known latency, small noise, and non-trivial fixed transforms.

use emcal::core::basis::{Normalisation, exponents, n_terms};
use emcal::core::calibration::{CalibrationError, CalibrationOptions, LatencySource, calibrate, fit_pairs};
use emcal::core::coverage::{SampledRegion, TargetVolume};
use emcal::core::hybrid::{Pair, Setup};
use emcal::core::model::{VectorField, orientation_error, position_error};
use emcal::core::pose::{Pose, pose_from_parts};
use emcal::core::sample::{Device, Recording, Sample, Tool};
use emcal::core::selection::{CvScheme, MIN_BLOCK_MM, SelectionOptions, select, spatial_folds};
use nalgebra::{Translation3, UnitQuaternion, Vector3};
use proptest::prelude::*;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};

const CENTRE: [f64; 3] = [20.0, -10.0, 280.0];
const VOLUME: TargetVolume = TargetVolume {
    centre_mm: CENTRE,
    size_mm: TargetVolume::DEFAULT_SIZE_MM,
};
const LATENCY_S: f64 = 0.028;

/// The synthetic distortion: where the EM tracker reports a receiver that
/// truly is at `p` (mm), and the rotation error it adds.
#[derive(Clone, Copy)]
struct Field {
    /// Scales the dipole; 0 = undistorted.
    strength: f64,
    /// Scales the rotation error; 0 = none.
    rotation: f64,
}

impl Field {
    /// Displacement `p_meas - p_true` at true position `p`: a dipole field
    /// of a source 180 mm below the volume centre plus a smooth sine term.
    fn displacement(&self, p: Vector3<f64>) -> Vector3<f64> {
        let src = Vector3::new(CENTRE[0] + 40.0, CENTRE[1] - 30.0, CENTRE[2] + 350.0);
        let m = Vector3::new(0.3, -0.2, 1.0);
        let r = p - src;
        let d = r.norm();
        let rh = r / d;
        let dip = (3.0 * m.dot(&rh) * rh - m) * (4.0e8 / d.powi(3));
        let wave = Vector3::new(
            3.0 * (p.y * 0.012).sin(),
            2.0 * (p.x * 0.015).cos(),
            1.5 * ((p.x + p.y) * 0.01).sin(),
        );
        (dip + wave) * self.strength
    }
    /// Rotation error `R_meas * R_true^T` at true position `p`.
    fn rotation_error(&self, p: Vector3<f64>) -> UnitQuaternion<f64> {
        let q = p - Vector3::from(CENTRE);
        let axis = Vector3::new(0.02 * q.y.sin() + 1.0, 0.5 + 0.003 * q.x, 0.2);
        let angle = self.rotation * (0.04 + 0.0004 * q.x + 0.0002 * q.y + 0.00001 * q.x * q.y / 10.0);
        UnitQuaternion::from_scaled_axis(axis.normalize() * angle)
    }
    fn measure(&self, truth: &Pose) -> Pose {
        let p = truth.translation.vector;
        Pose::from_parts(
            Translation3::from(p + self.displacement(p)),
            self.rotation_error(p) * truth.rotation,
        )
    }
}

fn setup() -> Setup {
    Setup {
        transmitter_in_generator_marker: pose_from_parts([12.0, -40.0, 85.0], [0.9, 0.1, -0.3, 0.3]).unwrap(),
        receiver_in_stylus_marker: pose_from_parts([0.5, 2.0, -150.0], [0.95, 0.0, 0.3, 0.1]).unwrap(),
    }
}

fn generator_in_camera() -> Pose {
    pose_from_parts([-300.0, 150.0, -1800.0], [0.7, 0.7, 0.1, 0.0]).unwrap()
}

/// A sweep path: (position relative to the centre, at time t).
type Path = dyn Fn(f64) -> Vector3<f64>;

/// A raster sweep at `speed` mm/s: lines 40 mm apart along x (`across =
/// false`) or along y, with a little lateral and vertical wander, back and
/// forth over the volume (slightly beyond its edges, as an operator would).
fn raster(across: bool, speed: f64) -> Box<Path> {
    let mut vertices: Vec<[f64; 2]> = vec![];
    for (k, c) in [-104.0f64, -62.4, -20.8, 20.8, 62.4, 104.0].iter().enumerate() {
        let (a, b) = if k % 2 == 0 {
            (-104.0, 104.0)
        } else {
            (104.0, -104.0)
        };
        vertices.push([a, *c]);
        vertices.push([b, *c]);
    }
    let mut lengths = vec![0.0];
    for w in vertices.windows(2) {
        let d = ((w[1][0] - w[0][0]).powi(2) + (w[1][1] - w[0][1]).powi(2)).sqrt();
        lengths.push(lengths.last().unwrap() + d);
    }
    let total = *lengths.last().unwrap();
    Box::new(move |t: f64| {
        // there and back again
        let mut s = (speed * t) % (2.0 * total);
        if s > total {
            s = 2.0 * total - s;
        }
        let i = lengths.partition_point(|&l| l <= s).clamp(1, vertices.len() - 1);
        let f = (s - lengths[i - 1]) / (lengths[i] - lengths[i - 1]).max(1e-9);
        let (a, b) = (vertices[i - 1], vertices[i]);
        let u = a[0] + f * (b[0] - a[0]) + 3.0 * (0.9 * t).sin();
        let v = a[1] + f * (b[1] - a[1]) + 3.0 * (0.7 * t).cos();
        let z = 7.0 * (2.1 * t).sin() + 4.0 * (3.7 * t + 1.0).sin();
        if across {
            Vector3::new(v, u, z)
        } else {
            Vector3::new(u, v, z)
        }
    })
}

/// One straight line through the volume (the paper's pattern A) with a
/// little hand tremor.
fn straight_line(phase: f64) -> Box<Path> {
    Box::new(move |t: f64| {
        Vector3::new(
            -95.0 + 190.0 * (0.5 - 0.5 * (0.45 * t + phase).cos()),
            0.6 * (7.0 * t).sin(),
            0.4 * (5.0 * t + 1.0).sin(),
        )
    })
}

fn true_pose(path: &Path, t: f64) -> Pose {
    let p = Vector3::from(CENTRE) + path(t);
    let r = UnitQuaternion::from_euler_angles(0.3 * (0.2 * t).sin(), 0.2 * (0.17 * t).cos(), 0.5 * t.sin());
    Pose::from_parts(Translation3::from(p), r)
}

struct RecOptions {
    duration_s: f64,
    em_noise_mm: f64,
    optical_noise_mm: f64,
    seed: u64,
    t0_s: f64,
}

fn noisy(p: &Pose, sd: f64, rng: &mut ChaCha8Rng) -> Pose {
    if sd == 0.0 {
        return *p;
    }
    let n = Normal::new(0.0, sd).unwrap();
    let d = Vector3::new(n.sample(rng), n.sample(rng), n.sample(rng));
    let r =
        UnitQuaternion::from_scaled_axis(Vector3::new(n.sample(rng), n.sample(rng), n.sample(rng)) * 1e-3);
    Pose::from_parts(Translation3::from(p.translation.vector + d), r * p.rotation)
}

/// A recording of a sweep along `path`: EM at 40 Hz (stamped LATENCY_S
/// after the instant it shows), optical at 20 Hz, both with jitter.
fn record(path: &Path, field: Field, o: &RecOptions) -> Recording {
    let mut rng = ChaCha8Rng::seed_from_u64(o.seed);
    let s = setup();
    let g = generator_in_camera();
    let mut samples = vec![];
    let mut t = 0.0;
    while t < o.duration_s {
        let jitter = rng.random_range(-0.002..0.002);
        let x = true_pose(path, t);
        let stylus = g * s.transmitter_in_generator_marker * x * s.receiver_in_stylus_marker.inverse();
        for (tool, pose) in [(Tool::Generator, g), (Tool::Stylus, stylus)] {
            samples.push(Sample {
                device: Device::Optical,
                tool,
                t_host_s: o.t0_s + t + jitter,
                valid: true,
                tool_in_device: noisy(&pose, o.optical_noise_mm, &mut rng),
                frame: None,
            });
        }
        t += 0.05;
    }
    let mut t = 0.05;
    while t < o.duration_s - 0.1 {
        let x = true_pose(path, t);
        samples.push(Sample {
            device: Device::Magnetic,
            tool: Tool::Receiver,
            t_host_s: o.t0_s + t + LATENCY_S,
            valid: true,
            tool_in_device: noisy(&field.measure(&x), o.em_noise_mm, &mut rng),
            frame: None,
        });
        t += 0.025;
    }
    // samples arrive interleaved in time
    samples.sort_by(|a, b| a.t_host_s.total_cmp(&b.t_host_s));
    Recording { samples }
}

/// Static truth grid over the target volume: (measured, true) poses.
fn truth_grid(field: Field, spacing_mm: f64) -> Vec<(Pose, Pose)> {
    let mut out = vec![];
    let n = |s: f64| (s / spacing_mm).round() as i32;
    for i in 0..=n(200.0) {
        for j in 0..=n(200.0) {
            for k in 0..=n(20.0).max(1) {
                let p = Vector3::new(
                    CENTRE[0] - 100.0 + 200.0 * i as f64 / n(200.0) as f64,
                    CENTRE[1] - 100.0 + 200.0 * j as f64 / n(200.0) as f64,
                    CENTRE[2] - 10.0 + 20.0 * k as f64 / n(20.0).max(1) as f64,
                );
                let truth = Pose::from_parts(
                    Translation3::from(p),
                    UnitQuaternion::from_euler_angles(0.1, -0.2, 0.3),
                );
                out.push((field.measure(&truth), truth));
            }
        }
    }
    out
}

fn fixed() -> LatencySource<'static> {
    LatencySource::FixedMs(LATENCY_S * 1e3)
}

fn two_sweeps(
    path: fn(usize) -> Box<Path>,
    field: Field,
    duration_s: f64,
    noise_mm: f64,
) -> (Recording, Recording) {
    let opts = |seed, t0_s| RecOptions {
        duration_s,
        em_noise_mm: noise_mm,
        optical_noise_mm: noise_mm * 0.2,
        seed,
        t0_s,
    };
    (
        record(&*path(0), field, &opts(1, 0.0)),
        record(&*path(1), field, &opts(2, 100.0)),
    )
}

#[test]
fn calibrate_corrects_a_smooth_non_polynomial_field_and_estimates_its_accuracy() {
    let field = Field {
        strength: 1.0,
        rotation: 1.0,
    };
    let (v, w) = two_sweeps(|i| raster(i == 1, 50.0), field, 28.0, 0.8);
    let cal = calibrate(&[&v, &w], &setup(), fixed(), &CalibrationOptions::default()).unwrap();
    let r = &cal.report;
    assert_eq!(r.cv.scheme, CvScheme::TwoFold);
    assert_eq!(r.points.per_sweep.len(), 2);
    assert_eq!(r.points.total, cal.residuals.len());
    let grid = truth_grid(field, 20.0);
    let (mut before, mut after, mut before_deg, mut after_deg) = (0.0, 0.0, 0.0, 0.0);
    let mut inside = 0;
    for (meas, truth) in &grid {
        let c = cal.model.correct(meas);
        inside += usize::from(c.inside);
        before += (meas.translation.vector - truth.translation.vector).norm();
        after += (c.receiver_in_transmitter.translation.vector - truth.translation.vector).norm();
        before_deg += meas.rotation.angle_to(&truth.rotation).to_degrees();
        after_deg += c
            .receiver_in_transmitter
            .rotation
            .angle_to(&truth.rotation)
            .to_degrees();
    }
    let n = grid.len() as f64;
    let (before, after) = (before / n, after / n);
    let (before_deg, after_deg) = (before_deg / n, after_deg / n);
    eprintln!(
        "grid {before:.2} -> {after:.3} mm, {before_deg:.2} -> {after_deg:.3} deg; est {:.3} mm; inside {inside}/{}; \
         degrees {} {}; rows {:?}",
        r.cv.estimated_accuracy_mm,
        grid.len(),
        r.cv.chosen_position.polynomial_degree(),
        r.cv.chosen_orientation.polynomial_degree(),
        r.cv.rows
    );
    assert!(before > 10.0, "the field should distort by > 10 mm, got {before}");
    assert!(after < before / 15.0, "{before} -> {after}");
    assert!(after_deg < before_deg / 5.0, "{before_deg} -> {after_deg}");
    assert!(r.cv.chosen_position.polynomial_degree() >= 3);
    // eq. 18 (the raw CV error) includes the held-out points' EM noise, so it
    // compares with the noise-free grid's error plus the noise in quadrature;
    // the estimated accuracy takes that noise out and compares with the grid.
    let noisy_truth = (after.powi(2) + (0.8f64 * 1.6).powi(2)).sqrt();
    let eq18 = r.cv.eq18_position_mm;
    assert!(
        eq18 > 0.5 * noisy_truth && eq18 < 1.5 * noisy_truth,
        "{eq18} vs {noisy_truth}"
    );
    let est = r.cv.estimated_accuracy_mm;
    assert!(est > 0.5 * after && est < 1.5 * after, "{est} vs {after}");
    // the white noise estimate recovers the 0.8 mm per-axis noise of this rig
    let noise_per_axis = r.cv.noise_position_rms_mm / 3f64.sqrt();
    assert!((noise_per_axis - 0.8).abs() < 0.15, "noise {noise_per_axis}");
    assert!((r.uncorrected_mean_mm - before).abs() < 0.3 * before);
    assert!(r.corrected_residual_mean_mm < eq18);
    assert!(r.coverage_fraction > 0.6, "{}", r.coverage_fraction);
    assert!(
        inside > grid.len() * 3 / 4,
        "{inside} of {} grid nodes inside",
        grid.len()
    );
    assert!(r.warnings.is_empty(), "{:?}", r.warnings);
    assert_eq!(r.latency.latency_ms, 28.0);
    assert!(r.latency.speed_mm_s > 10.0);
}

#[test]
fn undistorted_data_gives_identity_corrections() {
    let field = Field {
        strength: 0.0,
        rotation: 0.0,
    };
    // exact pairs: every correction is the identity to rounding
    let pairs = pairs_of(field, 900, 0.0, 4);
    let cal = fit_pairs(vec![pairs], latency(), 0, 0, &CalibrationOptions::default()).unwrap();
    for (meas, _) in truth_grid(field, 25.0) {
        let c = cal.model.correct(&meas);
        let d = (c.receiver_in_transmitter.translation.vector - meas.translation.vector).norm();
        assert!(d < 1e-9, "moved by {d} mm");
        assert!(c.receiver_in_transmitter.rotation.angle_to(&meas.rotation) < 1e-12);
    }
    // with nothing to correct, the lowest degree ties with the rest and wins
    assert_eq!(cal.report.cv.chosen_position.polynomial_degree(), 0);
    assert_eq!(cal.report.cv.chosen_orientation.polynomial_degree(), 0);
    // from recordings (optical at 20 Hz with timestamp jitter, interpolated): the
    // interpolation error is all that is left, microns
    let (v, w) = two_sweeps(|i| raster(i == 1, 50.0), field, 28.0, 0.0);
    let cal = calibrate(&[&v, &w], &setup(), fixed(), &CalibrationOptions::default()).unwrap();
    for (meas, _) in truth_grid(field, 25.0) {
        let c = cal.model.correct(&meas);
        let d = (c.receiver_in_transmitter.translation.vector - meas.translation.vector).norm();
        assert!(d < 0.02, "moved by {d} mm");
        assert!(c.receiver_in_transmitter.rotation.angle_to(&meas.rotation) < 1e-4);
    }
    // optical timestamp jitter (+-2 ms at ~50 mm/s) is what the estimate sees
    assert!(cal.report.cv.estimated_accuracy_mm < 0.1, "{:?}", cal.report.cv);
}

#[test]
fn point_order_does_not_change_the_fit() {
    let field = Field {
        strength: 1.0,
        rotation: 1.0,
    };
    let v = record(
        &*raster(false, 50.0),
        field,
        &RecOptions {
            duration_s: 30.0,
            em_noise_mm: 0.5,
            optical_noise_mm: 0.1,
            seed: 7,
            t0_s: 0.0,
        },
    );
    let a = calibrate(&[&v], &setup(), fixed(), &CalibrationOptions::default()).unwrap();
    let mut shuffled = v.clone();
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    for i in (1..shuffled.samples.len()).rev() {
        let j = rng.random_range(0..=i);
        shuffled.samples.swap(i, j);
    }
    let b = calibrate(&[&shuffled], &setup(), fixed(), &CalibrationOptions::default()).unwrap();
    assert_eq!(a.report.cv.rows.len(), b.report.cv.rows.len());
    assert_eq!(
        a.report.cv.chosen_position.polynomial_degree(),
        b.report.cv.chosen_position.polynomial_degree()
    );
    for (x, y) in a.report.cv.rows.iter().zip(&b.report.cv.rows) {
        assert!((x.position_mm - y.position_mm).abs() < 1e-9);
    }
    for (x, y) in a
        .model
        .position
        .as_polynomial()
        .unwrap()
        .coefficients
        .iter()
        .zip(&b.model.position.as_polynomial().unwrap().coefficients)
    {
        for c in 0..3 {
            assert!((x[c] - y[c]).abs() < 1e-9 * (1.0 + x[c].abs()));
        }
    }
    // and the pairs themselves in any order give the same fit
    let mut pairs = pairs_of(field, 800, 0.5, 11);
    let f1 = fit_pairs(
        vec![pairs.clone()],
        latency(),
        0,
        0,
        &CalibrationOptions::default(),
    )
    .unwrap();
    pairs.reverse();
    pairs.rotate_left(123);
    let f2 = fit_pairs(vec![pairs], latency(), 0, 0, &CalibrationOptions::default()).unwrap();
    assert_eq!(f1.model.position.degree(), f2.model.position.degree());
    for (x, y) in f1
        .model
        .orientation
        .as_polynomial()
        .unwrap()
        .coefficients
        .iter()
        .zip(&f2.model.orientation.as_polynomial().unwrap().coefficients)
    {
        for c in 0..3 {
            assert!((x[c] - y[c]).abs() < 1e-9 * (1.0 + x[c].abs()));
        }
    }
}

fn latency() -> emcal::core::temporal::LatencyReport {
    emcal::core::temporal::LatencyReport::fixed(0.0)
}

/// Pairs at random true positions in the volume (time-ordered along a
/// random walk so folds see realistic neighbours).
fn pairs_of(field: Field, n: usize, noise_mm: f64, seed: u64) -> Vec<Pair> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let path = raster(seed % 2 == 1, 50.0);
    (0..n)
        .map(|i| {
            let t = i as f64 * 0.05;
            let truth = true_pose(&*path, t);
            let measured = noisy(&field.measure(&truth), noise_mm, &mut rng);
            Pair {
                t_s: t,
                measured,
                truth,
                optical_frame: f64::NAN,
            }
        })
        .collect()
}

/// Pairs whose position error is an exact function of the measured position.
fn pairs_with_error(
    points: &[[f64; 3]],
    e: impl Fn([f64; 3]) -> [f64; 3],
    noise_mm: f64,
    seed: u64,
) -> Vec<Pair> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let n = Normal::new(0.0, noise_mm.max(1e-300)).unwrap();
    points
        .iter()
        .enumerate()
        .map(|(i, p)| {
            let d = e(*p);
            let mut noise = || if noise_mm > 0.0 { n.sample(&mut rng) } else { 0.0 };
            let measured = pose_from_parts(*p, [1.0, 0.0, 0.0, 0.0]).unwrap();
            let truth = pose_from_parts(
                [
                    p[0] + d[0] + noise(),
                    p[1] + d[1] + noise(),
                    p[2] + d[2] + noise(),
                ],
                [1.0, 0.0, 0.0, 0.0],
            )
            .unwrap();
            Pair {
                t_s: i as f64 * 0.025,
                measured,
                truth,
                optical_frame: f64::NAN,
            }
        })
        .collect()
}

fn sweep_points(n: usize, across: bool) -> Vec<[f64; 3]> {
    let path = raster(across, 50.0);
    (0..n)
        .map(|i| {
            let p = Vector3::from(CENTRE) + path(i as f64 * 0.025);
            [p.x, p.y, p.z]
        })
        .collect()
}

#[test]
fn cv_picks_a_low_degree_for_a_linear_field_and_a_higher_one_for_a_cubic() {
    let norm = Normalisation::from_volume(&VOLUME);
    let opts = SelectionOptions::default();
    let v = sweep_points(1200, false);
    let w = sweep_points(1200, true);
    let lin = |p: [f64; 3]| [2.0 + 0.05 * (p[0] - CENTRE[0]), -0.03 * (p[1] - CENTRE[1]), 1.0];
    let a = pairs_with_error(&v, lin, 1.0, 1);
    let b = pairs_with_error(&w, lin, 1.0, 2);
    let sel = select(&[&a, &b], &norm, &opts).unwrap();
    assert!(
        sel.report.chosen_position.polynomial_degree() <= 1,
        "{:?}",
        sel.report
    );
    assert_eq!(sel.report.scheme, CvScheme::TwoFold);
    // eq. 18: mean |noise| of 3-D N(0,1) is ~1.6 mm; with that noise taken
    // out, what is left is the small error of the fitted plane itself
    assert!(
        (sel.report.eq18_position_mm - 1.6).abs() < 0.2,
        "{:?}",
        sel.report
    );
    assert!(sel.report.estimated_accuracy_mm < 0.5, "{:?}", sel.report);
    let cubic = |p: [f64; 3]| {
        let (x, y, z) = (
            (p[0] - CENTRE[0]) / 100.0,
            (p[1] - CENTRE[1]) / 100.0,
            (p[2] - CENTRE[2]) / 10.0,
        );
        [
            8.0 * x * x * y - 5.0 * y.powi(3),
            6.0 * x.powi(3) + 2.0 * z,
            3.0 * x * y * z,
        ]
    };
    let a = pairs_with_error(&v, cubic, 1.0, 3);
    let b = pairs_with_error(&w, cubic, 1.0, 4);
    let sel = select(&[&a, &b], &norm, &opts).unwrap();
    assert_eq!(
        sel.report.chosen_position.polynomial_degree(),
        3,
        "{:?}",
        sel.report
    );
    // one sweep: K-fold on blocks agrees
    let sel = select(&[&a], &norm, &opts).unwrap();
    assert!(matches!(sel.report.scheme, CvScheme::KFold { k: 5 }));
    assert!(
        sel.report.chosen_position.polynomial_degree() >= 3,
        "{:?}",
        sel.report
    );
}

#[test]
fn held_out_points_outside_their_training_region_are_not_scored() {
    // V samples only the half x < centre; W the whole volume. The field is
    // linear where V is and bends sharply beyond it, so a plane fitted on
    // V is right on V's half and wrong on the other, where the deployed
    // model would flag inside=0 and limit, not extrapolate.
    let norm = Normalisation::from_volume(&VOLUME);
    let v: Vec<[f64; 3]> = sweep_points(2400, false)
        .into_iter()
        .filter(|p| p[0] < CENTRE[0])
        .collect();
    let w = sweep_points(1200, true);
    let field = |p: [f64; 3]| {
        let dx = p[0] - CENTRE[0];
        [
            1.0 + 0.02 * dx + 0.002 * dx.max(0.0).powi(2),
            0.5,
            -0.01 * (p[1] - CENTRE[1]),
        ]
    };
    let a = pairs_with_error(&v, field, 0.0, 1);
    let b = pairs_with_error(&w, field, 0.0, 2);
    let paper = select(&[&a, &b], &norm, &SelectionOptions::default()).unwrap();
    assert_eq!(paper.report.held_out_inside_fraction, 1.0);
    for row in &paper.report.rows {
        assert_eq!(row.position_mm, row.all_position_mm);
    }
    let opts = SelectionOptions {
        held_out_region: Some((VOLUME, Default::default())),
        ..SelectionOptions::default()
    };
    let scored = select(&[&a, &b], &norm, &opts).unwrap();
    // scored: the held-out points inside the region of the other sweep's
    // points (the region type is tested on its own in coverage tests);
    // about half of W lies where V sampled
    let region_of = |pairs: &[Pair]| {
        let pts: Vec<[f64; 3]> = pairs.iter().map(emcal::core::model::measured_position).collect();
        SampledRegion::from_points(&pts, VOLUME, &Default::default())
    };
    let inside_of = |held: &[Pair], train: &[Pair]| {
        let r = region_of(train);
        held.iter()
            .filter(|p| r.inside(emcal::core::model::measured_position(p)))
            .count()
    };
    let expected = (inside_of(&a, &b) + inside_of(&b, &a)) as f64 / (a.len() + b.len()) as f64;
    let f = scored.report.held_out_inside_fraction;
    assert!((f - expected).abs() < 1e-12, "fraction {f} vs {expected}");
    assert!((0.5..0.8).contains(&f), "fraction {f}");
    assert!(inside_of(&b, &a) < b.len() * 6 / 10);
    let row1 = |s: &emcal::core::selection::Selection| {
        *s.report
            .rows
            .iter()
            .find(|r| r.candidate.degree() == Some(1))
            .unwrap()
    };
    // same all-points eq. 18 either way; the scored error leaves out W's
    // bent half, where V's plane is off by up to 0.002 * 100^2 = 20 mm
    assert!((row1(&scored).all_position_mm - row1(&paper).all_position_mm).abs() < 1e-9);
    assert!(
        row1(&scored).position_mm < 0.7 * row1(&scored).all_position_mm,
        "{:?}",
        row1(&scored)
    );
    // a training sweep with almost no overlap: that fold is scored on all
    // of its points, and the report says so
    let tiny: Vec<Pair> = a.iter().take(40).copied().collect();
    let sel = select(&[&tiny, &b], &norm, &opts).unwrap();
    assert!(
        sel.notes.iter().any(|n| n.contains("scored on all")),
        "{:?}",
        sel.notes
    );
}

#[test]
fn kfold_blocks_are_spatially_contiguous() {
    let pts = sweep_points(3000, false);
    let (folds, k) = spatial_folds(&pts, 5);
    assert_eq!(k, 5);
    let mut counts = [0usize; 5];
    for &f in &folds {
        counts[f] += 1;
    }
    assert!(counts.iter().all(|&c| c > 300), "{counts:?}");
    // points closer than a fraction of the block edge in the same block share a fold:
    // so neighbours in time mostly share a fold (folds are not random points)
    let same_in_time = folds.windows(2).filter(|w| w[0] == w[1]).count() as f64 / (folds.len() - 1) as f64;
    assert!(same_in_time > 0.9, "{same_in_time}");
    // spatially close points share a fold (blocks, not random points)...
    let mut close = 0;
    let mut close_same = 0;
    for i in (0..pts.len()).step_by(7) {
        for j in (i + 1..pts.len()).step_by(5) {
            let d: f64 = (0..3)
                .map(|a| (pts[i][a] - pts[j][a]).powi(2))
                .sum::<f64>()
                .sqrt();
            if d < MIN_BLOCK_MM / 10.0 {
                close += 1;
                close_same += usize::from(folds[i] == folds[j]);
            }
        }
    }
    assert!(
        close > 50 && close_same as f64 > 0.8 * close as f64,
        "{close_same}/{close}"
    );
    // ...and every fold is spread over the whole volume (interleaved blocks, not slabs)
    for f in 0..5 {
        for a in 0..2 {
            let v: Vec<f64> = pts
                .iter()
                .zip(&folds)
                .filter(|(_, g)| **g == f)
                .map(|(p, _)| p[a])
                .collect();
            let span = v.iter().cloned().fold(f64::NEG_INFINITY, f64::max)
                - v.iter().cloned().fold(f64::INFINITY, f64::min);
            assert!(span > 150.0, "fold {f} spans {span} mm along axis {a}");
        }
    }
    // a random assignment would put neighbours in time in the same fold only 20% of the time
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    let random: Vec<usize> = (0..folds.len()).map(|_| rng.random_range(0..5)).collect();
    let r = random.windows(2).filter(|w| w[0] == w[1]).count() as f64 / (folds.len() - 1) as f64;
    assert!(r < 0.3);
}

#[test]
fn pattern_a_is_never_worse_than_uncorrected_where_inside_and_the_report_warns() {
    let field = Field {
        strength: 1.0,
        rotation: 1.0,
    };
    let (v, w) = two_sweeps(|i| straight_line(i as f64), field, 7.0, 1.0);
    let cal = calibrate(&[&v, &w], &setup(), fixed(), &CalibrationOptions::default()).unwrap();
    let r = &cal.report;
    eprintln!(
        "pattern A: degree {} rows {:?} warnings {:?}",
        r.cv.chosen_position.polynomial_degree(),
        r.cv.rows,
        r.warnings
    );
    assert!(
        r.warnings.iter().any(|w| w.contains("poor coverage")),
        "{:?}",
        r.warnings
    );
    assert!(
        r.warnings.iter().any(|w| w.contains("extrapolation")),
        "{:?}",
        r.warnings
    );
    let grid = truth_grid(field, 10.0);
    let mut n_inside = 0;
    let mut worst_out = 0.0f64;
    for (meas, truth) in &grid {
        let c = cal.model.correct(meas);
        let before = (meas.translation.vector - truth.translation.vector).norm();
        let after = (c.receiver_in_transmitter.translation.vector - truth.translation.vector).norm();
        if c.inside {
            n_inside += 1;
            assert!(
                after <= before,
                "inside but worse: {before} -> {after} at {:?}",
                meas.translation
            );
        } else {
            worst_out = worst_out.max(after - before);
        }
        // outside: the correction is one the model makes somewhere inside its region
        let d = (c.receiver_in_transmitter.translation.vector - meas.translation.vector).norm();
        assert!(d < 60.0, "correction of {d} mm");
    }
    assert!(
        n_inside > 0 && n_inside < grid.len() / 4,
        "{n_inside} of {}",
        grid.len()
    );
    // the limited corrections outside stay bounded by the model at the region's edge
    let limited_max = grid
        .iter()
        .filter(|(m, _)| {
            !cal.model
                .region
                .inside([m.translation.x, m.translation.y, m.translation.z])
        })
        .map(|(m, _)| {
            (cal.model.correct(m).receiver_in_transmitter.translation.vector - m.translation.vector).norm()
        })
        .fold(0.0, f64::max);
    let edge_max = cal
        .model
        .region
        .sampled_voxel_corners()
        .flat_map(|c| {
            let v = cal.model.region.voxel_mm();
            (0..8).map(move |b| {
                [
                    c[0] + v * f64::from(b & 1) * 0.999,
                    c[1] + v * f64::from((b >> 1) & 1) * 0.999,
                    c[2] + v * f64::from((b >> 2) & 1) * 0.999,
                ]
            })
        })
        .map(|p| {
            let e = cal.model.predict(p).0;
            (e[0] * e[0] + e[1] * e[1] + e[2] * e[2]).sqrt()
        })
        .fold(0.0, f64::max);
    assert!(
        limited_max <= edge_max * 1.05 + 1e-9,
        "{limited_max} vs {edge_max}"
    );
    eprintln!("worst outside degradation {worst_out:.2} mm");
}

#[test]
fn a_known_rotation_field_is_recovered() {
    // orientation error: rotation about a fixed axis by an angle linear in x
    let pts = sweep_points(1500, true);
    let rot = |p: [f64; 3]| {
        UnitQuaternion::from_scaled_axis(Vector3::new(0.0, 0.6, 0.8) * (0.05 + 0.0005 * (p[0] - CENTRE[0])))
    };
    let pairs: Vec<Pair> = pts
        .iter()
        .enumerate()
        .map(|(i, p)| {
            let measured = pose_from_parts(*p, [0.8, 0.2, 0.4, -0.4]).unwrap();
            let truth = Pose::from_parts(measured.translation, rot(*p) * measured.rotation);
            Pair {
                t_s: i as f64 * 0.025,
                measured,
                truth,
                optical_frame: f64::NAN,
            }
        })
        .collect();
    let cal = fit_pairs(vec![pairs], latency(), 0, 0, &CalibrationOptions::default()).unwrap();
    // the quaternion's vector part is sin(angle/2) * axis: not a polynomial, but close to
    // a low-degree one; the recovered rotation must match within a few thousandths of a degree
    for x in [-90.0, -30.0, 0.0, 45.0, 90.0] {
        let p = [CENTRE[0] + x, CENTRE[1] + 20.0, CENTRE[2]];
        let meas = pose_from_parts(p, [0.0, 1.0, 0.0, 0.0]).unwrap();
        let c = cal.model.correct(&meas);
        let want = rot(p) * meas.rotation;
        let err = c.receiver_in_transmitter.rotation.angle_to(&want).to_degrees();
        assert!(err < 0.001, "{err} deg at x = {x}");
        assert!(c.inside);
    }
    assert!(cal.report.cv.estimated_accuracy_deg < 0.005);
}

#[test]
fn nan_input_is_flagged_outside_and_does_not_panic() {
    let pairs = pairs_of(
        Field {
            strength: 1.0,
            rotation: 1.0,
        },
        600,
        0.5,
        5,
    );
    let cal = fit_pairs(vec![pairs], latency(), 0, 0, &CalibrationOptions::default()).unwrap();
    for p in [
        Pose::from_parts(Translation3::new(f64::NAN, 0.0, 0.0), UnitQuaternion::identity()),
        Pose::from_parts(
            Translation3::new(CENTRE[0], CENTRE[1], f64::INFINITY),
            UnitQuaternion::identity(),
        ),
    ] {
        assert!(!cal.model.correct(&p).inside);
        assert!(!cal.model.correct_unlimited(&p).inside);
    }
    let q = nalgebra::Quaternion::new(f64::NAN, 0.0, 0.0, 0.0);
    let p = Pose::from_parts(
        Translation3::new(CENTRE[0], CENTRE[1], CENTRE[2]),
        UnitQuaternion::new_unchecked(q),
    );
    assert!(!cal.model.correct(&p).inside);
}

#[test]
fn too_little_data_is_refused_in_plain_words() {
    let field = Field {
        strength: 1.0,
        rotation: 0.0,
    };
    let few = pairs_of(field, 12, 0.5, 1);
    let err = fit_pairs(vec![few], latency(), 0, 0, &CalibrationOptions::default()).unwrap_err();
    assert!(
        matches!(&err, CalibrationError::PoorCoverage(m) if m.contains("only 12")),
        "{err}"
    );
    // many points, all in one small cluster (the rod held still)
    let still: Vec<Pair> = pairs_with_error(
        &(0..400)
            .map(|i| [CENTRE[0] + (i % 7) as f64, CENTRE[1], CENTRE[2] + (i % 3) as f64])
            .collect::<Vec<_>>(),
        |_| [1.0, 2.0, 3.0],
        0.5,
        2,
    );
    let err = fit_pairs(vec![still], latency(), 0, 0, &CalibrationOptions::default()).unwrap_err();
    assert!(
        matches!(&err, CalibrationError::PoorCoverage(m) if m.contains("within")),
        "{err}"
    );
    let err = calibrate(&[], &setup(), fixed(), &CalibrationOptions::default()).unwrap_err();
    assert!(matches!(err, CalibrationError::Invalid(_)));
}

fn coefficients_strategy() -> impl Strategy<Value = (u32, Vec<[f64; 3]>)> {
    (0u32..=3).prop_flat_map(|r| {
        (
            Just(r),
            proptest::collection::vec(proptest::array::uniform3(-5.0..5.0f64), n_terms(r)),
        )
    })
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(32))]

    /// A noise-free polynomial field of degree r is recovered exactly by every degree >= r.
    #[test]
    fn noise_free_polynomials_are_recovered_by_every_degree_at_least_theirs(
        (r, coef) in coefficients_strategy(),
        seed in 0u64..1000,
        centre in proptest::array::uniform3(-500.0..500.0f64),
    ) {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let half = [100.0, 100.0, 10.0];
        let pts: Vec<[f64; 3]> = (0..150)
            .map(|_| std::array::from_fn(|a| centre[a] + rng.random_range(-half[a]..half[a])))
            .collect();
        // the truth: sum_j c_j x^s y^t z^u in coordinates scaled to the box
        let ex = exponents(r);
        let truth = |p: [f64; 3]| -> [f64; 3] {
            let u: [f64; 3] = std::array::from_fn(|a| (p[a] - centre[a]) / half[a]);
            let mut out = [0.0; 3];
            for (c, e) in coef.iter().zip(&ex) {
                let m = u[0].powi(e[0] as i32) * u[1].powi(e[1] as i32) * u[2].powi(e[2] as i32);
                for a in 0..3 {
                    out[a] += c[a] * m;
                }
            }
            out
        };
        let vals: Vec<[f64; 3]> = pts.iter().map(|p| truth(*p)).collect();
        let norm = Normalisation::from_points(&pts).unwrap();
        for degree in r..=4 {
            let f = VectorField::fit(&pts, &vals, degree, norm).unwrap();
            for _ in 0..10 {
                let q: [f64; 3] = std::array::from_fn(|a| centre[a] + rng.random_range(-half[a]..half[a]));
                let (got, want) = (f.eval(q), truth(q));
                for a in 0..3 {
                    prop_assert!((got[a] - want[a]).abs() < 1e-7, "degree {} fit of degree {}: {:?} vs {:?}", degree, r, got, want);
                }
            }
        }
    }

    /// Permuting the points leaves the fit unchanged.
    #[test]
    fn fit_is_independent_of_point_order(seed in 0u64..1000, degree in 0u32..=4) {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let pts: Vec<[f64; 3]> = (0..120)
            .map(|_| [rng.random_range(-100.0..100.0), rng.random_range(0.0..200.0), rng.random_range(-10.0..10.0)])
            .collect();
        let vals: Vec<[f64; 3]> = pts.iter().map(|p| [(p[0] * 0.03).sin() * 5.0, p[1].sqrt(), (p[2] * 0.2).cos()]).collect();
        let norm = Normalisation::from_points(&pts).unwrap();
        let a = VectorField::fit(&pts, &vals, degree, norm).unwrap();
        let mut idx: Vec<usize> = (0..pts.len()).collect();
        for i in (1..idx.len()).rev() {
            idx.swap(i, rng.random_range(0..=i));
        }
        let p2: Vec<_> = idx.iter().map(|&i| pts[i]).collect();
        let v2: Vec<_> = idx.iter().map(|&i| vals[i]).collect();
        let b = VectorField::fit(&p2, &v2, degree, norm).unwrap();
        for (x, y) in a.as_polynomial().unwrap().coefficients.iter().zip(&b.as_polynomial().unwrap().coefficients) {
            for c in 0..3 {
                prop_assert!((x[c] - y[c]).abs() < 1e-9 * (1.0 + x[c].abs()));
            }
        }
    }
}

#[test]
fn pair_error_helpers_agree_with_the_synthetic_truth() {
    let field = Field {
        strength: 1.0,
        rotation: 1.0,
    };
    let truth = true_pose(&*raster(false, 50.0), 3.0);
    let measured = field.measure(&truth);
    let pair = Pair {
        t_s: 0.0,
        measured,
        truth,
        optical_frame: f64::NAN,
    };
    let e = position_error(&pair);
    let d = -field.displacement(truth.translation.vector);
    assert!((Vector3::from(e) - d).norm() < 1e-12);
    // R_err = R_true R_meas^T is the inverse of the field's added rotation
    let q = orientation_error(&pair);
    let want = field.rotation_error(truth.translation.vector).inverse();
    let w = if want.w < 0.0 {
        -want.into_inner()
    } else {
        want.into_inner()
    };
    assert!((Vector3::from(q) - w.vector()).norm() < 1e-12);
}

// ------------------------------------------------------------ with the simulator

mod with_sim {
    use emcal::core::calibration::{CalibrationOptions, LatencySource, calibrate};
    use emcal::devices::sim::{Pattern, Rig, SimOptions};

    /// Mean position error (mm) of the corrected truth grid: (before, after, inside fraction).
    fn grid_errors(rig: &Rig, model: &emcal::core::model::DistortionModel) -> (f64, f64, f64, f64, f64) {
        let g = rig.truth_grid(20.0);
        let (mut b, mut a, mut n_in, mut a_in, mut a_out) = (0.0, 0.0, 0usize, 0.0, 0.0);
        for (m, t) in g.measured.iter().zip(&g.truth) {
            let c = model.correct(m);
            b += (m.translation.vector - t.translation.vector).norm();
            let e = (c.receiver_in_transmitter.translation.vector - t.translation.vector).norm();
            a += e;
            if c.inside {
                n_in += 1;
                a_in += e;
            } else {
                a_out += e;
            }
        }
        let n = g.measured.len() as f64;
        let n_out = (g.measured.len() - n_in).max(1) as f64;
        (
            b / n,
            a / n,
            n_in as f64 / n,
            a_in / n_in.max(1) as f64,
            a_out / n_out,
        )
    }

    #[test]
    #[ignore = "diagnostic: prints grid errors per pattern and degree"]
    fn sim_patterns_diagnostic() {
        let rig = Rig::new(&SimOptions::default());
        let setup = rig.nominal_setup();
        for pattern in [Pattern::B, Pattern::C, Pattern::D, Pattern::E] {
            let v = rig.sweep(pattern, 40.0, 10, 0.0);
            let w = rig.sweep(pattern, 40.0, 11, 200.0);
            let cal = calibrate(
                &[&v, &w],
                &setup,
                LatencySource::FixedMs(28.0),
                &CalibrationOptions::default(),
            )
            .unwrap();
            let (before, after, inside, a_in, a_out) = grid_errors(&rig, &cal.model);
            let r = &cal.report;
            eprintln!(
                "{pattern:?} 2-fold: grid {before:.2} -> {after:.3} mm (inside {inside:.2}: {a_in:.3}, outside \
                 {a_out:.3}); est {:.3}; degrees {} {}; pts {:?}",
                r.cv.estimated_accuracy_mm,
                r.cv.chosen_position.polynomial_degree(),
                r.cv.chosen_orientation.polynomial_degree(),
                r.points.per_sweep,
            );
            let opts = CalibrationOptions {
                pool_two_sweeps: true,
                ..Default::default()
            };
            let cal = calibrate(&[&v, &w], &setup, LatencySource::FixedMs(28.0), &opts).unwrap();
            let (before, after, inside, a_in, a_out) = grid_errors(&rig, &cal.model);
            let r = &cal.report;
            eprintln!(
                "{pattern:?} pooled: grid {before:.2} -> {after:.3} mm (inside {inside:.2}: {a_in:.3}, outside \
                 {a_out:.3}); est {:.3}; degrees {} {}",
                r.cv.estimated_accuracy_mm,
                r.cv.chosen_position.polynomial_degree(),
                r.cv.chosen_orientation.polynomial_degree(),
            );
        }
    }
}

/// Pairs along a straight pass at 40 Hz whose EM readings carry white
/// noise `em_sigma` and whose truths are interpolated between optical
/// readings at 20 Hz (first reading `phase_s` into the pass) that carry
/// `optical_sigma` (mm per axis); with each pair's optical bracket. The
/// distortion is smooth, plus a steep bump of `bump_mm` (a place the
/// model cannot follow) across y = 0, which the pass (at most 8 mm/s
/// across it) crosses in about half a second, as a 40 mm/s pass crosses a
/// 20 mm feature.
fn pairs_with_shared_optical_noise(
    em_sigma: f64,
    optical_sigma: f64,
    phase_s: f64,
    bump_mm: f64,
    seed: u64,
) -> Vec<Pair> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let (em, opt) = (
        Normal::new(0.0, em_sigma).unwrap(),
        Normal::new(0.0, optical_sigma).unwrap(),
    );
    let optical: Vec<[f64; 3]> = (0..4001)
        .map(|_| std::array::from_fn(|_| opt.sample(&mut rng)))
        .collect();
    (2..7900)
        .map(|i| {
            let t = 0.025 * i as f64;
            let frame = (t - phase_s) / 0.05;
            let (k, w) = (frame.floor() as usize, frame - frame.floor());
            let path = [-100.0 + 20.0 * (0.3 * t).sin(), 40.0 * (0.2 * t).cos(), 200.0];
            // a smooth distortion (what is smooth along the path cancels)
            // and the bump
            let bump = bump_mm * (-(path[1] / 1.5).powi(2)).exp();
            let distortion = [5.0 + 0.02 * path[0] + bump, -3.0 + 0.01 * path[1], 2.0];
            let truth: [f64; 3] =
                std::array::from_fn(|a| path[a] + (1.0 - w) * optical[k][a] + w * optical[k + 1][a]);
            let measured: [f64; 3] = std::array::from_fn(|a| path[a] - distortion[a] + em.sample(&mut rng));
            Pair {
                t_s: t,
                measured: pose_from_parts(measured, [1.0, 0.0, 0.0, 0.0]).unwrap(),
                truth: pose_from_parts(truth, [1.0, 0.0, 0.0, 0.0]).unwrap(),
                optical_frame: frame,
            }
        })
        .collect()
}

/// The 3-D RMS noise of [`pairs_with_shared_optical_noise`]'s pairs: 3
/// axes of EM noise plus optical noise weighted `(1 - w)^2 + w^2` by each
/// pair's interpolation.
fn pairs_noise_truth(pairs: &[Pair], em_sigma: f64, optical_sigma: f64) -> f64 {
    let share = pairs
        .iter()
        .map(|p| {
            let w = p.optical_frame - p.optical_frame.floor();
            (1.0 - w).powi(2) + w * w
        })
        .sum::<f64>()
        / pairs.len() as f64;
    (3.0 * (em_sigma * em_sigma + optical_sigma * optical_sigma * share)).sqrt()
}

#[test]
fn the_pairs_noise_counts_the_optical_noise_their_truths_share() {
    use emcal::core::selection::pair_noise_rms;
    // (EM, optical) per-axis noise: optical dominant (an independent rig's
    // mix), EM dominant (the simulator's default), equal
    for (k, (em, opt)) in [(0.02, 0.1), (0.5, 0.1), (0.1, 0.1)].into_iter().enumerate() {
        // optical phases: the pairs' weights alternate 0.4 / 0.9, 0.1 / 0.6, 0.35 / 0.85
        for phase_s in [0.005, 0.02, 0.0325] {
            let pairs = pairs_with_shared_optical_noise(em, opt, phase_s, 0.0, 40 + k as u64);
            let truth = pairs_noise_truth(&pairs, em, opt);
            let (got, _) = pair_noise_rms(&[&pairs]).unwrap();
            assert!(
                (got / truth - 1.0).abs() < 0.1,
                "em {em} optical {opt} phase {phase_s}: {got:.4} mm against {truth:.4}"
            );
            // without the brackets too: a stencil's pairs lie two optical
            // readings apart or more, so they share none
            let unknown: Vec<Pair> = pairs
                .iter()
                .map(|p| Pair {
                    optical_frame: f64::NAN,
                    ..*p
                })
                .collect();
            let (blind, _) = pair_noise_rms(&[&unknown]).unwrap();
            assert!(
                (blind / truth - 1.0).abs() < 0.1,
                "brackets unknown: {blind:.4} against {truth:.4}"
            );
            // neighbouring pairs share optical readings: their second
            // differences keep only part of the optical noise, which is
            // what the triplets' spacing avoids
            if em < opt {
                let d2 = pairs
                    .windows(3)
                    .map(|w| {
                        let e = |p: &Pair| p.truth.translation.vector - p.measured.translation.vector;
                        (e(&w[0]) - 2.0 * e(&w[1]) + e(&w[2])).norm_squared()
                    })
                    .sum::<f64>()
                    / (pairs.len() - 2) as f64;
                let neighbours = (d2 / 6.0).sqrt();
                assert!(neighbours < 0.8 * truth, "{neighbours:.4} against {truth:.4}");
            }
        }
    }
}

#[test]
fn the_pairs_noise_counts_a_tremor_the_optical_frames_cannot_follow() {
    use emcal::core::selection::pair_noise_rms;
    // a hand's tremor at 8-12 Hz, which 20 Hz optical frames cannot
    // follow, is in every pair's error and in no static pose's: it is the
    // pairs' noise as much as the trackers' (the simulator's tremor is two
    // sinusoids of 0.03-0.2 mm per axis)
    let (em, opt, amplitude) = (0.05, 0.02, 0.1);
    for (k, hz) in [8.0, 9.0, 10.0, 11.0, 12.0].into_iter().enumerate() {
        let pairs: Vec<Pair> = pairs_with_shared_optical_noise(em, opt, 0.02, 0.0, 60 + k as u64)
            .into_iter()
            .map(|p| {
                let tremor: [f64; 3] = std::array::from_fn(|a| {
                    amplitude * (2.0 * std::f64::consts::PI * hz * p.t_s + 2.1 * a as f64).sin()
                });
                let m = p.measured.translation.vector;
                Pair {
                    measured: pose_from_parts(
                        [m.x + tremor[0], m.y + tremor[1], m.z + tremor[2]],
                        [1.0, 0.0, 0.0, 0.0],
                    )
                    .unwrap(),
                    ..p
                }
            })
            .collect();
        let noise = pairs_noise_truth(&pairs, em, opt);
        let tremor2 = 3.0 * amplitude * amplitude / 2.0;
        let (got, _) = pair_noise_rms(&[&pairs]).unwrap();
        // what of the tremor's variance the estimate counts
        let share = (got * got - noise * noise) / tremor2;
        eprintln!("{hz} Hz: {got:.4} mm, trackers' {noise:.4}, tremor's share {share:.2}");
        assert!(
            (0.3..1.5).contains(&share),
            "{hz} Hz: {got:.4} mm against trackers' {noise:.4}: {share:.2} of the tremor's variance"
        );
    }
}

#[test]
fn the_pairs_noise_takes_a_sweep_in_order_of_time() {
    use emcal::core::selection::pair_noise_rms;
    let pairs = pairs_with_shared_optical_noise(0.1, 0.1, 0.02, 0.0, 9);
    let in_order = pair_noise_rms(&[&pairs]).unwrap();
    // reversed, with a pair repeated and one at a time that is no time
    let mut shuffled: Vec<Pair> = pairs.iter().rev().copied().collect();
    shuffled.push(pairs[100]);
    shuffled.push(Pair {
        t_s: f64::NAN,
        ..pairs[200]
    });
    assert_eq!(pair_noise_rms(&[&shuffled]).unwrap(), in_order);
}

#[test]
fn a_place_the_model_cannot_follow_does_not_count_as_the_pairs_noise() {
    use emcal::core::selection::{NOISE_LAGS_S, pair_noise_rms};
    let (em, opt) = (0.1, 0.1);
    let pairs = pairs_with_shared_optical_noise(em, opt, 0.02, 15.0, 7);
    let truth = pairs_noise_truth(&pairs, em, opt);
    let (got, _) = pair_noise_rms(&[&pairs]).unwrap();
    assert!((got / truth - 1.0).abs() < 0.1, "{got:.4} mm against {truth:.4}");
    // the bump bends the stencils where the pass crosses it: the mean of
    // their squared differences would take it for noise
    let lag = (NOISE_LAGS_S[1] / 0.025).round() as usize;
    let e = |p: &Pair| p.truth.translation.vector - p.measured.translation.vector;
    let (w_near, w_far) = (2.0 / 3.0, -1.0 / 6.0);
    let c = 1.0 + 2.0 * (w_near * w_near + w_far * w_far);
    let mean_d2 = (2 * lag..pairs.len() - 2 * lag)
        .map(|i| {
            let cubic = w_far * (e(&pairs[i - 2 * lag]) + e(&pairs[i + 2 * lag]))
                + w_near * (e(&pairs[i - lag]) + e(&pairs[i + lag]));
            (e(&pairs[i]) - cubic).norm_squared()
        })
        .sum::<f64>()
        / (pairs.len() - 4 * lag) as f64;
    let from_mean = (mean_d2 / c).sqrt();
    assert!(from_mean > 1.3 * truth, "{from_mean:.4} against {truth:.4}");
}
