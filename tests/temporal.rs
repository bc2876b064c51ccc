//! Temporal calibration (`core::temporal`) against a synthetic hybrid rig
//! defined here (independent of the simulator): known latency and drift,
//! EM 40 Hz with 1 mm noise, optical 20 Hz with 0.2 mm noise, timestamp
//! jitter, optical drop-outs and a smooth non-polynomial distortion field.

use emcal::core::hybrid::Setup;
use emcal::core::pose::Pose;
use emcal::core::sample::{Device, Recording, Sample, Tool};
use emcal::core::temporal::{
    LatencyMethod, LatencyOptions, LatencyReport, TemporalError, estimate_dedicated, estimate_from_sweeps,
};
use nalgebra::{Translation3, UnitQuaternion, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};
use std::time::Instant;

type V3 = [f64; 3];

/// A smooth, non-polynomial field of 15-30 mm in the volume around the
/// origin (transmitter frame, mm): sinusoids plus a dipole-like term.
fn distortion(p: V3) -> V3 {
    let [x, y, z] = p;
    let q = [350.0, -250.0, 200.0];
    let d = [x - q[0], y - q[1], z - q[2]];
    let r = (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt();
    let k = 4.0e6 / (r * r * r);
    [
        12.0 * (x / 90.0 + 0.3).sin() + 6.0 * (y / 70.0).cos() + k * d[0],
        10.0 * (x / 110.0 - 0.5).cos() + 8.0 * ((y + z) / 80.0).sin() + k * d[1],
        7.0 * (y / 100.0 + z / 60.0).sin() + k * d[2],
    ]
}

#[derive(Clone)]
struct Rig {
    latency_s: f64,
    drift_ppm: f64,
    em_hz: f64,
    optical_hz: f64,
    jitter_s: f64,
    em_noise_mm: f64,
    optical_noise_mm: f64,
    distorted: bool,
    /// Chance per optical sample that a drop-out (1-8 samples) starts.
    dropout: f64,
    seed: u64,
}

impl Rig {
    fn new(seed: u64) -> Self {
        Rig {
            latency_s: 0.028,
            drift_ppm: 0.0,
            em_hz: 40.0,
            optical_hz: 20.0,
            jitter_s: 0.001,
            em_noise_mm: 1.0,
            optical_noise_mm: 0.2,
            distorted: false,
            dropout: 0.01,
            seed,
        }
    }

    fn generator_in_camera() -> Pose {
        Pose::from_parts(
            Translation3::new(120.0, -60.0, 1400.0),
            UnitQuaternion::from_scaled_axis(Vector3::new(0.3, -0.2, 0.1)),
        )
    }

    fn true_setup() -> Setup {
        Setup {
            transmitter_in_generator_marker: Pose::from_parts(
                Translation3::new(20.0, 35.0, -60.0),
                UnitQuaternion::from_scaled_axis(Vector3::new(0.0, 0.1, 1.2)),
            ),
            receiver_in_stylus_marker: Pose::from_parts(
                Translation3::new(3.0, -2.0, -160.0),
                UnitQuaternion::from_scaled_axis(Vector3::new(0.05, 0.0, 0.0)),
            ),
        }
    }

    /// The fixed transforms as the user calibrated them (small errors).
    fn nominal_setup() -> Setup {
        let s = Self::true_setup();
        let err = |p: Pose, t: V3, r: V3| {
            Pose::from_parts(
                Translation3::new(t[0], t[1], t[2]),
                UnitQuaternion::from_scaled_axis(r.into()),
            ) * p
        };
        Setup {
            transmitter_in_generator_marker: err(
                s.transmitter_in_generator_marker,
                [0.4, -0.3, 0.5],
                [0.003, 0.0, -0.002],
            ),
            receiver_in_stylus_marker: err(
                s.receiver_in_stylus_marker,
                [-0.3, 0.2, 0.4],
                [0.0, 0.002, 0.003],
            ),
        }
    }

    /// Record `duration_s` of the receiver following `traj` (transmitter
    /// frame, true physical time), starting at host time `t0_s`.
    fn record(&self, traj: &dyn Fn(f64) -> V3, t0_s: f64, duration_s: f64) -> Recording {
        let mut rng = ChaCha8Rng::seed_from_u64(self.seed);
        let em = Normal::new(0.0, self.em_noise_mm).unwrap();
        let opt = Normal::new(0.0, self.optical_noise_mm).unwrap();
        let setup = Self::true_setup();
        let gen_cam = Self::generator_in_camera();
        let pose_at = |t: f64| {
            let p = traj(t);
            let rot = UnitQuaternion::from_scaled_axis(Vector3::new(
                0.25 * (0.4 * t).sin(),
                0.2 * (0.3 * t + 1.0).cos(),
                0.3 * (0.2 * t).sin(),
            ));
            Pose::from_parts(Translation3::new(p[0], p[1], p[2]), rot)
        };
        let mut samples = vec![];
        let garbage = Pose::from_parts(Translation3::new(9e3, -9e3, 9e3), UnitQuaternion::identity());
        // optical: stamps define the physical time base
        let n_opt = (duration_s * self.optical_hz) as usize;
        let mut drop_left: u32 = 0;
        for k in 0..n_opt {
            let t_state = t0_s + k as f64 / self.optical_hz;
            let stamp = t_state + rng.random_range(-1.0..=1.0) * self.jitter_s;
            if drop_left == 0 && rng.random::<f64>() < self.dropout {
                drop_left = rng.random_range(1..=8);
            }
            let visible = drop_left == 0;
            drop_left = drop_left.saturating_sub(1);
            let receiver = pose_at(t_state);
            let stylus = gen_cam
                * setup.transmitter_in_generator_marker
                * receiver
                * setup.receiver_in_stylus_marker.inverse();
            let noisy = |p: Pose, s: f64, rng: &mut ChaCha8Rng| {
                let n = Vector3::new(opt.sample(rng), opt.sample(rng), opt.sample(rng)) * s;
                Pose::from_parts(Translation3::from(p.translation.vector + n), p.rotation)
            };
            let g = noisy(gen_cam, 0.5, &mut rng);
            let s = noisy(stylus, 1.0, &mut rng);
            samples.push(sample(Tool::Generator, stamp, true, g));
            samples.push(sample(
                Tool::Stylus,
                stamp,
                visible,
                if visible { s } else { garbage },
            ));
        }
        // magnetic: state at t_state, stamped per ClockCorrection's convention
        let n_em = (duration_s * self.em_hz) as usize;
        let d = self.drift_ppm * 1e-6;
        for k in 0..n_em {
            let t_state = t0_s + k as f64 / self.em_hz;
            // t_state = t_m - L - d (t_m - 0)  =>  t_m = (t_state + L) / (1 - d)
            let stamp = (t_state + self.latency_s) / (1.0 - d) + rng.random_range(-1.0..=1.0) * self.jitter_s;
            let truth = pose_at(t_state);
            let p = truth.translation.vector;
            let dist = if self.distorted {
                distortion([p.x, p.y, p.z])
            } else {
                [0.0; 3]
            };
            let meas = Vector3::new(
                p.x + dist[0] + em.sample(&mut rng),
                p.y + dist[1] + em.sample(&mut rng),
                p.z + dist[2] + em.sample(&mut rng),
            );
            let valid = rng.random::<f64>() > 0.01;
            let pose = Pose::from_parts(Translation3::from(meas), truth.rotation);
            samples.push(sample(
                Tool::Receiver,
                stamp,
                valid,
                if valid { pose } else { garbage },
            ));
        }
        // interleave by host time, as a real recording would
        samples.sort_by(|a, b| a.t_host_s.total_cmp(&b.t_host_s));
        Recording { samples }
    }

    /// The latency the report should give at its reference time.
    fn latency_at_ms(&self, t_ref_s: f64) -> f64 {
        (self.latency_s + self.drift_ppm * 1e-6 * t_ref_s) * 1e3
    }
}

fn sample(tool: Tool, t: f64, valid: bool, pose: Pose) -> Sample {
    Sample {
        device: tool.device(),
        tool,
        t_host_s: t,
        valid,
        tool_in_device: pose,
        frame: None,
    }
}

/// Fast varied motion: incommensurate sinusoids, ~100-400 mm/s.
fn varied(seed: u64) -> impl Fn(f64) -> V3 {
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0xabc);
    let terms: Vec<[f64; 3]> = (0..9)
        .map(|_| {
            [
                rng.random_range(25.0..55.0),
                rng.random_range(0.3..1.4),
                rng.random_range(0.0..6.3),
            ]
        })
        .collect();
    move |t| {
        std::array::from_fn(|ax| {
            let base = [0.0, 0.0, 250.0][ax];
            base + terms[ax * 3..ax * 3 + 3]
                .iter()
                .map(|[a, f, ph]| a * (std::f64::consts::TAU * f * t + ph).sin())
                .sum::<f64>()
        })
    }
}

/// Quick back-and-forth strokes (2-2.8 Hz, ~30 mm amplitude) whose
/// direction turns slowly, around a slowly wandering centre in the volume.
fn strokes(seed: u64) -> impl Fn(f64) -> V3 {
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x5eed);
    let c0 = [
        rng.random_range(-60.0..60.0),
        rng.random_range(-60.0..60.0),
        250.0,
    ];
    let ph: f64 = rng.random_range(0.0..6.3);
    move |t| {
        // phase of a stroke frequency f(t) = 2.4 + 0.4 sin(0.9 t + ph)
        let phase = std::f64::consts::TAU * (2.4 * t - 0.4 / 0.9 * ((0.9 * t + ph).cos() - ph.cos()));
        let dir = 0.35 * t + ph;
        let a = 30.0 * phase.sin();
        [
            c0[0] + 15.0 * (0.2 * t).sin() + a * dir.cos(),
            c0[1] + 15.0 * (0.17 * t + 1.0).cos() + a * dir.sin(),
            c0[2] + 5.0 * (0.3 * t).sin() + 0.2 * a,
        ]
    }
}

/// A slow free-hand raster sweep of the 200 x 200 x 20 mm volume at about
/// `speed` mm/s (speed varying +-30%, tremor); `along_y` swaps the axes.
fn raster(speed: f64, along_y: bool, seed: u64) -> impl Fn(f64) -> V3 {
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x7a57);
    let ph: f64 = rng.random_range(0.0..6.3);
    // path: lines 200 mm long, 25 mm apart, joined by half circles
    let mut path: Vec<[f64; 2]> = vec![];
    let r = 12.5;
    for line in 0..9 {
        let y = -100.0 + 25.0 * line as f64;
        let (x0, x1) = if line % 2 == 0 {
            (-100.0, 100.0)
        } else {
            (100.0, -100.0)
        };
        for j in 0..=40 {
            path.push([x0 + (x1 - x0) * j as f64 / 40.0, y]);
        }
        let side = if line % 2 == 0 { 1.0 } else { -1.0 };
        for j in 1..20 {
            let a = std::f64::consts::PI * j as f64 / 20.0;
            path.push([x1 + side * r * a.sin(), y + r - r * a.cos()]);
        }
    }
    let mut cum = vec![0.0];
    for w in path.windows(2) {
        let d = ((w[1][0] - w[0][0]).powi(2) + (w[1][1] - w[0][1]).powi(2)).sqrt();
        cum.push(cum.last().unwrap() + d);
    }
    move |t| {
        let s =
            (speed * (t + 0.3 / 0.7 * ((ph).cos() - (0.7 * t + ph).cos()))).rem_euclid(*cum.last().unwrap());
        let j = cum.partition_point(|&c| c <= s).clamp(1, cum.len() - 1);
        let a = (s - cum[j - 1]) / (cum[j] - cum[j - 1]);
        let u = path[j - 1][0] + a * (path[j][0] - path[j - 1][0]) + 0.3 * (50.0 * t).sin();
        let v = path[j - 1][1] + a * (path[j][1] - path[j - 1][1]) + 1.5 * (0.8 * t + ph).sin();
        let z = 250.0 + 8.0 * (0.25 * t + ph).sin() + 0.2 * (43.0 * t).cos();
        if along_y { [v, u, z] } else { [u, v, z] }
    }
}

fn err_ms(rig: &Rig, rep: &LatencyReport) -> f64 {
    rep.latency_ms - rig.latency_at_ms(rep.t_ref_s)
}

fn opts(drift: bool) -> LatencyOptions {
    LatencyOptions {
        estimate_drift: drift,
        ..LatencyOptions::default()
    }
}

#[test]
fn metal_free_fast_motion_gives_the_latency_within_half_a_millisecond() {
    for seed in 1..=3 {
        let rig = Rig::new(seed);
        let rec = rig.record(&varied(seed), 5.0, 12.0);
        let rep = estimate_dedicated(&rec, &Rig::nominal_setup(), &opts(true)).unwrap();
        let e = err_ms(&rig, &rep);
        println!(
            "metal-free seed {seed}: err {e:+.3} ms sigma {:.3} ms speed {:.0} mm/s n {} notes {:?}",
            rep.sigma_ms, rep.speed_mm_s, rep.points, rep.notes
        );
        assert!(e.abs() < 0.5, "error {e} ms");
        assert_eq!(rep.method, LatencyMethod::MetalFree);
        assert!(rep.identifiable);
        assert!(rep.sigma_ms < 0.5 && rep.sigma_ms > 0.0);
        assert!(rep.speed_mm_s > 80.0, "{}", rep.speed_mm_s);
        let implied = rep.speed_mm_s * rep.sigma_ms * 1e-3;
        assert!((rep.implied_position_error_mm - implied).abs() < 1e-9);
    }
}

#[test]
fn in_place_strokes_inside_the_distortion_give_the_latency_within_half_a_millisecond() {
    for seed in 1..=3 {
        let mut rig = Rig::new(seed);
        rig.distorted = true;
        let rec = rig.record(&strokes(seed), 2.0, 10.0);
        let rep = estimate_dedicated(&rec, &Rig::nominal_setup(), &opts(true)).unwrap();
        let e = err_ms(&rig, &rep);
        println!(
            "in-place seed {seed}: err {e:+.3} ms sigma {:.3} ms speed {:.0} mm/s n {} notes {:?}",
            rep.sigma_ms, rep.speed_mm_s, rep.points, rep.notes
        );
        assert!(e.abs() < 0.5, "error {e} ms");
        assert_eq!(rep.method, LatencyMethod::InPlace);
        assert!(rep.identifiable);
    }
}

#[test]
fn clock_drift_of_50_ppm_is_recovered_within_10_ppm() {
    let mut rig = Rig::new(11);
    rig.drift_ppm = 50.0;
    let rec = rig.record(&varied(11), 100.0, 90.0);
    let rep = estimate_dedicated(&rec, &Rig::nominal_setup(), &opts(true)).unwrap();
    println!(
        "drift: {:.1} +- {:.1} ppm, latency err {:+.3} ms",
        rep.drift_ppm,
        rep.drift_sigma_ppm,
        err_ms(&rig, &rep)
    );
    assert!((rep.drift_ppm - 50.0).abs() < 10.0, "drift {}", rep.drift_ppm);
    assert!(err_ms(&rig, &rep).abs() < 0.5);
    // the clock maps magnetic stamps like the truth does, across the recording
    let clock = rep.clock();
    for t_m in [100.0, 145.0, 190.0] {
        let truth = t_m - rig.latency_s - rig.drift_ppm * 1e-6 * t_m;
        assert!((clock.magnetic_to_optical_s(t_m) - truth).abs() < 1e-3);
    }
    // without drift estimation the report says drift 0
    let rep0 = estimate_dedicated(&rec, &Rig::nominal_setup(), &opts(false)).unwrap();
    assert_eq!(rep0.drift_ppm, 0.0);
}

#[test]
fn phase_locked_40_and_20_hz_streams_do_not_bias_the_latency() {
    let mut errs = vec![];
    for seed in 21..=24 {
        let mut rig = Rig::new(seed);
        rig.jitter_s = 0.0;
        rig.dropout = 0.0;
        // slower motion makes the interpolation-noise bias larger
        let rec = rig.record(&varied(seed), 0.0, 15.0);
        let rep = estimate_dedicated(&rec, &Rig::nominal_setup(), &opts(false)).unwrap();
        let e = err_ms(&rig, &rep);
        println!(
            "phase-locked seed {seed}: err {e:+.3} ms sigma {:.3}",
            rep.sigma_ms
        );
        assert!(e.abs() < 0.5, "error {e} ms");
        errs.push(e);
    }
    let mean = errs.iter().sum::<f64>() / errs.len() as f64;
    assert!(mean.abs() < 0.25, "mean error {mean} ms");
}

#[test]
fn from_sweeps_the_sigma_covers_the_true_lag_in_nine_of_ten_seeds() {
    let mut covered = 0;
    let mut worst_ms = 0.0f64;
    for seed in 100..110 {
        let mut rig = Rig::new(seed);
        rig.distorted = true;
        let v = rig.record(&raster(40.0, false, seed), 0.0, 20.0);
        rig.seed += 1000;
        let w = rig.record(&raster(40.0, true, seed + 1), 30.0, 20.0);
        let t = Instant::now();
        let rep = estimate_from_sweeps(&[&v, &w], &Rig::nominal_setup(), &opts(true)).unwrap();
        let el = t.elapsed();
        let e = err_ms(&rig, &rep);
        println!(
            "sweep seed {seed}: err {e:+.2} ms sigma {:.2} ms ident {} speed {:.0} n {} in {:.1} ms; {:?}",
            rep.sigma_ms,
            rep.identifiable,
            rep.speed_mm_s,
            rep.points,
            el.as_secs_f64() * 1e3,
            rep.notes
        );
        assert_eq!(rep.method, LatencyMethod::FromSweep);
        if e.abs() <= rep.sigma_ms {
            covered += 1;
        }
        worst_ms = worst_ms.max(e.abs());
    }
    println!("coverage {covered}/10, worst {worst_ms:.2} ms");
    assert!(covered >= 9, "sigma covered the truth in {covered} of 10");
}

#[test]
fn a_still_tool_gives_too_little_motion_never_a_confident_number() {
    let rig = Rig::new(5);
    let rec = rig.record(&|_| [10.0, -20.0, 250.0], 0.0, 10.0);
    match estimate_dedicated(&rec, &Rig::nominal_setup(), &opts(true)) {
        Err(TemporalError::TooLittleMotion(_)) => {}
        Ok(rep) => assert!(
            !rep.identifiable && (err_ms(&rig, &rep)).abs() <= rep.sigma_ms,
            "{rep:?}"
        ),
        Err(e) => panic!("{e}"),
    }
    // barely moving (a few mm/s drift): not identifiable, sigma honest
    let rec = rig.record(&|t| [10.0 + 1.5 * t, -20.0, 250.0], 0.0, 10.0);
    match estimate_dedicated(&rec, &Rig::nominal_setup(), &opts(true)) {
        Err(TemporalError::TooLittleMotion(_)) => {}
        Ok(rep) => assert!(!rep.identifiable, "{rep:?}"),
        Err(e) => panic!("{e}"),
    }
}

#[test]
fn optical_gaps_are_never_interpolated_across() {
    // Long drop-outs whose invalid rows carry garbage poses, plus whole
    // missing stretches: bridging either would wreck the estimate.
    let mut rig = Rig::new(8);
    rig.dropout = 0.08;
    let full = rig.record(&varied(8), 0.0, 14.0);
    let mut rec = full.clone();
    // remove optical rows in 2.0-2.6 s and 7.0-7.3 s entirely (no rows at all)
    rec.samples.retain(|s| {
        s.device == Device::Magnetic
            || !((2.0..2.6).contains(&s.t_host_s) || (7.0..7.3).contains(&s.t_host_s))
    });
    let rep = estimate_dedicated(&rec, &Rig::nominal_setup(), &opts(false)).unwrap();
    let e = err_ms(&rig, &rep);
    println!(
        "gaps: err {e:+.3} ms points {} of {}",
        rep.points,
        rec.count(Tool::Receiver).1
    );
    assert!(e.abs() < 0.5, "error {e} ms");
    assert!(rep.points < rec.count(Tool::Receiver).1 * 9 / 10);
}

#[test]
fn a_missing_tool_is_an_error_not_a_panic() {
    let rig = Rig::new(3);
    let mut rec = rig.record(&varied(3), 0.0, 5.0);
    rec.samples.retain(|s| s.tool != Tool::Stylus);
    assert!(matches!(
        estimate_dedicated(&rec, &Rig::nominal_setup(), &opts(true)),
        Err(TemporalError::Hybrid(_))
    ));
    let mut rec = rig.record(&varied(3), 0.0, 5.0);
    rec.samples.retain(|s| s.tool != Tool::Receiver);
    assert!(estimate_from_sweeps(&[&rec], &Rig::nominal_setup(), &opts(true)).is_err());
    assert!(estimate_from_sweeps(&[], &Rig::nominal_setup(), &opts(true)).is_err());
}

#[test]
fn from_sweeps_on_3200_points_is_fast_and_pins_a_slow_sweep_loosely() {
    let mut rig = Rig::new(77);
    rig.distorted = true;
    let v = rig.record(&raster(40.0, false, 77), 0.0, 40.0);
    rig.seed += 1;
    let w = rig.record(&raster(40.0, true, 78), 50.0, 40.0);
    let setup = Rig::nominal_setup();
    let t = Instant::now();
    let rep = estimate_from_sweeps(&[&v, &w], &setup, &opts(true)).unwrap();
    let el = t.elapsed().as_secs_f64();
    println!(
        "3200-point sweep fit: {:.1} ms, err {:+.2} ms sigma {:.2} ms points {}",
        el * 1e3,
        err_ms(&rig, &rep),
        rep.sigma_ms,
        rep.points
    );
    assert!(rep.points > 2800);
    // an upper bound only (shared, loaded CI machines, unoptimised test profile)
    assert!(el < 5.0, "took {el} s");
    // a very slow sweep: the lag is loose, and the report says so honestly
    let mut rig = Rig::new(78);
    rig.distorted = true;
    let slow = rig.record(&raster(8.0, false, 79), 0.0, 30.0);
    match estimate_from_sweeps(&[&slow], &setup, &opts(true)) {
        Err(TemporalError::TooLittleMotion(_)) => {}
        Ok(rep) => {
            println!(
                "slow sweep: err {:+.2} ms sigma {:.2} ms ident {} notes {:?}",
                err_ms(&rig, &rep),
                rep.sigma_ms,
                rep.identifiable,
                rep.notes
            );
            assert!(err_ms(&rig, &rep).abs() <= rep.sigma_ms || !rep.identifiable);
            assert!((rep.implied_position_error_mm - rep.speed_mm_s * rep.sigma_ms * 1e-3).abs() < 1e-9);
            if !rep.identifiable {
                assert!(rep.notes.iter().any(|n| n.contains("matters little")));
            }
        }
        Err(e) => panic!("{e}"),
    }
}

/// The same checks on the project's simulator (`devices::sim`).
mod on_the_simulator {
    use super::opts;
    use emcal::core::temporal::{LatencyMethod, estimate_dedicated, estimate_from_sweeps};
    use emcal::devices::sim::{LatencyKind, Pattern, Rig, SimOptions};

    fn rig(seed: u64, drift_ppm: f64) -> (Rig, SimOptions) {
        let o = SimOptions {
            seed,
            drift_ppm,
            ..SimOptions::default()
        };
        (Rig::new(&o), o)
    }

    /// Latency at the report's reference time (the simulator's drift is
    /// referred to t = 0).
    fn truth_ms(o: &SimOptions, t_ref_s: f64) -> f64 {
        (o.latency_s + o.drift_ppm * 1e-6 * t_ref_s) * 1e3
    }

    /// Issue 2's check on the simulator's default dedicated recordings
    /// (40 s of fast metal-free motion, 15 s of in-place strokes, the
    /// paper's 1.8 mm EM noise): the latency within 0.5 ms, the method
    /// recognised. (Over 72 recordings of each kind, 6 rigs x 12 seeds, the
    /// RMS errors are 0.16 and 0.14 ms, the worst 0.44 and 0.39 ms.)
    #[test]
    fn metal_free_and_in_place_recordings_give_the_latency_within_half_a_millisecond() {
        for seed in 1..=4 {
            let (sim, o) = rig(seed, 0.0);
            for (kind, method) in [
                (LatencyKind::MetalFree, LatencyMethod::MetalFree),
                (LatencyKind::InPlace, LatencyMethod::InPlace),
            ] {
                let rec = sim.latency_recording(kind, seed, 3.0);
                let rep = estimate_dedicated(&rec, &sim.nominal_setup(), &opts(true)).unwrap();
                let e = rep.latency_ms - truth_ms(&o, rep.t_ref_s);
                println!(
                    "sim {kind:?} seed {seed}: err {e:+.3} ms sigma {:.3} ms speed {:.0} {:?}",
                    rep.sigma_ms, rep.speed_mm_s, rep.notes
                );
                assert!(e.abs() <= 0.5, "{kind:?}: error {e} ms");
                assert_eq!(rep.method, method);
                assert!(rep.identifiable);
            }
        }
    }

    #[test]
    fn drift_of_50_ppm_from_the_simulator_lies_within_the_reported_sigma() {
        let (sim, o) = rig(3, 50.0);
        let rec = sim.latency_recording(LatencyKind::MetalFree, 3, 100.0);
        let rep = estimate_dedicated(&rec, &sim.nominal_setup(), &opts(true)).unwrap();
        let e = rep.latency_ms - truth_ms(&o, rep.t_ref_s);
        println!(
            "sim drift: {:.1} +- {:.1} ppm, latency err {e:+.3} ms sigma {:.3}, notes {:?}",
            rep.drift_ppm, rep.drift_sigma_ppm, rep.sigma_ms, rep.notes
        );
        assert!(e.abs() <= 3.0 * rep.sigma_ms, "error {e} ms");
        // 20 s pin the drift only loosely: the truth must lie within the
        // reported uncertainty (or the drift was not estimated at all)
        if rep.drift_sigma_ppm > 0.0 {
            assert!((rep.drift_ppm - 50.0).abs() <= 3.0 * rep.drift_sigma_ppm);
        }
    }

    #[test]
    fn from_pattern_c_sweeps_the_sigma_covers_the_true_lag() {
        let mut covered = 0;
        for seed in 1..=10u64 {
            let (sim, o) = rig(seed, 0.0);
            let v = sim.sweep(Pattern::C, 40.0, 2 * seed, 0.0);
            let w = sim.sweep(Pattern::C, 40.0, 2 * seed + 1, 40.0);
            let rep = estimate_from_sweeps(&[&v, &w], &sim.nominal_setup(), &opts(true)).unwrap();
            let e = rep.latency_ms - truth_ms(&o, rep.t_ref_s);
            println!(
                "sim sweep seed {seed}: err {e:+.2} ms sigma {:.2} ms ident {} speed {:.0} n {}",
                rep.sigma_ms, rep.identifiable, rep.speed_mm_s, rep.points
            );
            if e.abs() <= rep.sigma_ms {
                covered += 1;
            }
        }
        println!("sim sweep coverage {covered}/10");
        assert!(covered >= 9, "covered {covered} of 10");
    }
}
