//! Criterion benches of the engine: the full `fit` (pairs, every CV fit and
//! the final fit) on ~3,200 points, the wizard's running estimate on 3,000
//! pairs, and `correct` throughput (poses/s).
//!
//! Data come from a small synthetic rig defined here (a smooth dipole-like
//! distortion, EM at 40 Hz, optical at 20 Hz, 28 ms latency), so the bench
//! does not depend on the simulator.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use criterion::{BatchSize, Criterion, Throughput, criterion_group, criterion_main};
use emcal::core::calibration::{CalibrationOptions, LatencySource, calibrate};
use emcal::core::hybrid::{Pair, Setup, build_pairs};
use emcal::core::pose::{Pose, pose_from_parts};
use emcal::core::sample::{Device, Recording, Sample, Tool};
use emcal::core::temporal::ClockCorrection;
use nalgebra::{Translation3, UnitQuaternion, Vector3};
use std::hint::black_box;

const CENTRE: [f64; 3] = [20.0, -10.0, 280.0];
const LATENCY_S: f64 = 0.028;

fn measure(truth: &Pose) -> Pose {
    let p = truth.translation.vector;
    let src = Vector3::new(CENTRE[0] + 40.0, CENTRE[1] - 30.0, CENTRE[2] + 350.0);
    let m = Vector3::new(0.3, -0.2, 1.0);
    let r = p - src;
    let d = r.norm();
    let rh = r / d;
    let dip = (3.0 * m.dot(&rh) * rh - m) * (4.0e8 / d.powi(3));
    let q = p - Vector3::from(CENTRE);
    let rot =
        UnitQuaternion::from_scaled_axis(Vector3::new(0.8, 0.5, 0.2).normalize() * (0.04 + 0.0004 * q.x));
    Pose::from_parts(Translation3::from(p + dip), rot * truth.rotation)
}

/// Raster sweep over 200 x 200 mm at 50 mm/s, lines 40 mm apart, with wander.
fn path(across: bool, t: f64) -> Pose {
    let speed = 50.0;
    let line = 208.0;
    let step = 41.6;
    let per = line + step;
    let s = (speed * t) % (6.0 * per);
    let k = (s / per).floor();
    let f = s - k * per;
    let (u, v) = if f < line {
        let u = if (k as i64) % 2 == 0 {
            -104.0 + f
        } else {
            104.0 - f
        };
        (u, -104.0 + k * step)
    } else {
        let u = if (k as i64) % 2 == 0 { 104.0 } else { -104.0 };
        (u, -104.0 + k * step + (f - line))
    };
    let (u, v) = (u + 3.0 * (0.9 * t).sin(), v + 3.0 * (0.7 * t).cos());
    let z = 7.0 * (2.1 * t).sin() + 4.0 * (3.7 * t + 1.0).sin();
    let (x, y) = if across { (v, u) } else { (u, v) };
    Pose::from_parts(
        Translation3::new(CENTRE[0] + x, CENTRE[1] + y, CENTRE[2] + z),
        UnitQuaternion::from_euler_angles(0.3 * (0.2 * t).sin(), 0.2 * (0.17 * t).cos(), 0.5 * t.sin()),
    )
}

fn setup() -> Setup {
    Setup {
        transmitter_in_generator_marker: pose_from_parts([12.0, -40.0, 85.0], [0.9, 0.1, -0.3, 0.3]).unwrap(),
        receiver_in_stylus_marker: pose_from_parts([0.5, 2.0, -150.0], [0.95, 0.0, 0.3, 0.1]).unwrap(),
    }
}

/// A sweep recording with `em_samples` magnetic samples at 40 Hz.
fn record(across: bool, em_samples: usize) -> Recording {
    let s = setup();
    let g = pose_from_parts([-300.0, 150.0, -1800.0], [0.7, 0.7, 0.1, 0.0]).unwrap();
    let duration = em_samples as f64 * 0.025 + 0.2;
    let mut samples = vec![];
    let mut t = 0.0;
    while t < duration {
        let stylus =
            g * s.transmitter_in_generator_marker * path(across, t) * s.receiver_in_stylus_marker.inverse();
        for (tool, pose) in [(Tool::Generator, g), (Tool::Stylus, stylus)] {
            samples.push(Sample {
                device: Device::Optical,
                tool,
                t_host_s: t,
                valid: true,
                tool_in_device: pose,
                frame: None,
            });
        }
        t += 0.05;
    }
    for i in 0..em_samples {
        let t = 0.05 + i as f64 * 0.025;
        // deterministic pseudo-noise of ~0.8 mm
        let n = Vector3::new(
            (i as f64 * 12.9898).sin(),
            (i as f64 * 78.233).sin(),
            (i as f64 * 37.719).sin(),
        ) * 1.4;
        let m = measure(&path(across, t));
        samples.push(Sample {
            device: Device::Magnetic,
            tool: Tool::Receiver,
            t_host_s: t + LATENCY_S,
            valid: true,
            tool_in_device: Pose::from_parts(Translation3::from(m.translation.vector + n), m.rotation),
            frame: None,
        });
    }
    samples.sort_by(|a, b| a.t_host_s.total_cmp(&b.t_host_s));
    Recording { samples }
}

fn pairs(rec: &Recording) -> Vec<Pair> {
    build_pairs(
        rec,
        &setup(),
        &ClockCorrection::from_latency_s(LATENCY_S),
        &Default::default(),
    )
    .unwrap()
    .pairs
}

fn bench_fit(c: &mut Criterion) {
    let v = record(false, 1600);
    let w = record(true, 1600);
    let opts = CalibrationOptions::default();
    let mut g = c.benchmark_group("fit");
    g.sample_size(20);
    g.bench_function("calibrate_2x1600_fixed_latency", |b| {
        b.iter(|| {
            calibrate(
                &[black_box(&v), black_box(&w)],
                &setup(),
                LatencySource::FixedMs(28.0),
                &opts,
            )
            .unwrap()
        })
    });
    g.bench_function("calibrate_1x3200_kfold_fixed_latency", |b| {
        let one = record(false, 3200);
        b.iter(|| calibrate(&[black_box(&one)], &setup(), LatencySource::FixedMs(28.0), &opts).unwrap())
    });
    {
        // the default of `emcal fit`: latency from the sweeps themselves, on
        // the simulator's two pattern C sweeps (~3,200 EM samples in all)
        use emcal::devices::sim::{Pattern, Rig, SimOptions};
        let rig = Rig::new(&SimOptions::default());
        let sv = rig.sweep(Pattern::C, 40.0, 2, 0.0);
        let sw = rig.sweep(Pattern::C, 40.0, 3, 60.0);
        let setup = rig.nominal_setup();
        g.bench_function("calibrate_sim_c_2_sweeps_latency_from_sweeps", |b| {
            b.iter(|| {
                calibrate(
                    &[black_box(&sv), black_box(&sw)],
                    &setup,
                    LatencySource::FromSweeps,
                    &opts,
                )
                .unwrap()
            })
        });
    }
    {
        // the spline family competing: the harder field's two straight
        // pattern D sweeps (~2 x 2,000 pairs), latency given
        use emcal::devices::sim::{FieldKind, Pattern, Rig, SimOptions, SweepStyle};
        let rig = Rig::new(&SimOptions {
            metal: FieldKind::Harder.metal(),
            sweep_style: SweepStyle::Straight,
            ..SimOptions::default()
        });
        let sv = rig.sweep(Pattern::D, 40.0, 2, 0.0);
        let sw = rig.sweep(Pattern::D, 40.0, 3, 80.0);
        let setup = rig.nominal_setup();
        g.bench_function("calibrate_harder_straight_d_with_splines", |b| {
            b.iter(|| {
                calibrate(
                    &[black_box(&sv), black_box(&sw)],
                    &setup,
                    LatencySource::FixedMs(28.0),
                    &opts,
                )
                .unwrap()
            })
        });
    }
    g.bench_function("build_pairs_2x1600", |b| {
        b.iter(|| (pairs(black_box(&v)), pairs(black_box(&w))))
    });
    g.finish();
}

fn bench_correct(c: &mut Criterion) {
    let v = record(false, 1600);
    let w = record(true, 1600);
    let cal = calibrate(
        &[&v, &w],
        &setup(),
        LatencySource::FixedMs(28.0),
        &CalibrationOptions::default(),
    )
    .unwrap();
    let mut model = cal.model;
    // measure the most expensive case: degree 4 for both fields
    for (field, first) in [(&mut model.position, 0usize), (&mut model.orientation, 3)] {
        let all = pairs(&v);
        let pts: Vec<[f64; 3]> = all.iter().map(emcal::core::model::measured_position).collect();
        let vals: Vec<[f64; 3]> = all
            .iter()
            .map(|p| {
                let t = emcal::core::model::pair_targets(p);
                [t[first], t[first + 1], t[first + 2]]
            })
            .collect();
        let norm = emcal::core::basis::Normalisation::from_points(&pts).unwrap();
        *field = emcal::core::model::VectorField::fit(&pts, &vals, 4, norm).unwrap();
    }
    let poses: Vec<Pose> = (0..10_000)
        .map(|i| measure(&path(i % 2 == 0, i as f64 * 0.0041)))
        .collect();
    // the spline family for both fields (the harder field's pattern E)
    let spline_model = {
        use emcal::devices::sim::{FieldKind, Pattern, Rig, SimOptions};
        let rig = Rig::new(&SimOptions {
            metal: FieldKind::Harder.metal(),
            ..SimOptions::default()
        });
        let sv = rig.sweep(Pattern::E, 40.0, 2, 0.0);
        let sw = rig.sweep(Pattern::E, 40.0, 3, 120.0);
        let mut m = calibrate(
            &[&sv, &sw],
            &rig.nominal_setup(),
            LatencySource::FixedMs(28.0),
            &CalibrationOptions::default(),
        )
        .unwrap()
        .model;
        let fit_spline = |first: usize| {
            let cal_pairs: Vec<Pair> = [&sv, &sw]
                .iter()
                .flat_map(|r| {
                    emcal::core::hybrid::build_pairs(
                        r,
                        &rig.nominal_setup(),
                        &emcal::core::temporal::LatencyReport::fixed(28.0).clock(),
                        &Default::default(),
                    )
                    .unwrap()
                    .pairs
                })
                .collect();
            let pts: Vec<[f64; 3]> = cal_pairs
                .iter()
                .map(emcal::core::model::measured_position)
                .collect();
            let vals: Vec<[f64; 6]> = cal_pairs.iter().map(emcal::core::model::pair_targets).collect();
            let norm = emcal::core::basis::Normalisation::from_points(&pts).unwrap();
            let family = emcal::core::model::FieldFamily::Spline {
                centre_spacing_mm: 25.0,
                smoothing: 1e-5,
                tail_degree: 4,
            };
            emcal::core::selection::fit_candidate(&family, &pts, &vals, first, &norm, None).unwrap()
        };
        m.position = fit_spline(0);
        m.orientation = fit_spline(3);
        m
    };
    let sim_poses: Vec<Pose> = (0..10_000)
        .map(|i| {
            let t = i as f64 * 0.0041;
            let mut p = measure(&path(i % 2 == 0, t));
            // the harder rig's volume is centred at (0, 0, 200) mm
            p.translation.vector +=
                nalgebra::Vector3::from(CENTRE) * -1.0 + nalgebra::Vector3::new(0.0, 0.0, 200.0);
            p
        })
        .collect();
    let mut g = c.benchmark_group("correct");
    g.throughput(Throughput::Elements(poses.len() as u64));
    g.bench_function("spline_both_fields_10k_poses", |b| {
        b.iter_batched_ref(
            || vec![0.0f64; 1],
            |acc| {
                let mut inside = 0usize;
                for p in &sim_poses {
                    let c = spline_model.correct(black_box(p));
                    inside += usize::from(c.inside);
                    acc[0] += c.receiver_in_transmitter.translation.x;
                }
                inside
            },
            BatchSize::SmallInput,
        )
    });
    g.bench_function("degree4_10k_poses", |b| {
        b.iter_batched_ref(
            || vec![0.0f64; 1],
            |acc| {
                let mut inside = 0usize;
                for p in &poses {
                    let c = model.correct(black_box(p));
                    inside += usize::from(c.inside);
                    acc[0] += c.receiver_in_transmitter.translation.x;
                }
                inside
            },
            BatchSize::SmallInput,
        )
    });
    g.finish();
}

criterion_group!(benches, bench_fit, bench_correct);
criterion_main!(benches);
