//! Issue 9's checks of the guard, the spline family and the expected error
//! on the simulator's sweep styles and fields (seed 1; the README gives the
//! spread over seeds 1-3 from `examples/accuracy_table.rs`). The truth is
//! the simulator's static 10 mm grid over the whole volume, and the
//! reference is the best freely fitted polynomial of degree 0-4 on that
//! grid (an oracle: `ReferencePolynomial`, not the engine's code).

use emcal::core::calibration::{Calibration, CalibrationOptions, LatencySource, calibrate};
use emcal::core::pose::Pose;
use emcal::devices::sim::{
    FieldKind, Pattern, ReferencePolynomial, Rig, SimOptions, SweepStyle, TruthGrid, spearman,
};
use nalgebra::{Translation3, UnitQuaternion};

struct Case {
    rig: Rig,
    cal: Calibration,
    grid: TruthGrid,
    /// emcal, guard on and off (mm).
    guarded_mm: f64,
    unguarded_mm: f64,
    inside_share: f64,
    best_poly_mm: f64,
}

fn case(field: FieldKind, style: SweepStyle, pattern: Pattern) -> Case {
    let d = SimOptions::default();
    case_at_heights(field, style, pattern, d.straight_pass_z_mm, d.straight_bob_mm)
}

/// [`case`] with the straight style's pass heights (+-`pass_z_mm` about
/// the mid-plane, alternating) and slow bob (`bob_mm`) given.
fn case_at_heights(
    field: FieldKind,
    style: SweepStyle,
    pattern: Pattern,
    pass_z_mm: f64,
    bob_mm: f64,
) -> Case {
    let options = SimOptions {
        seed: 1,
        sweep_style: style,
        metal: field.metal(),
        straight_pass_z_mm: pass_z_mm,
        straight_bob_mm: bob_mm,
        ..SimOptions::default()
    };
    case_of(&options, pattern)
}

/// [`case`] on a rig of any options (its seed also seeds the sweeps).
fn case_of(options: &SimOptions, pattern: Pattern) -> Case {
    let rig = Rig::new(options);
    let grid = rig.truth_grid(10.0);
    let [v, w] = rig.sweep_pair(pattern, 40.0, options.seed);
    let pairs: Vec<_> = rig
        .true_clock_pairs(&v)
        .into_iter()
        .chain(rig.true_clock_pairs(&w))
        .collect();
    let half = options.volume.size_mm.map(|s| 0.5 * s);
    let best_poly_mm = (0..=4)
        .filter_map(|d| ReferencePolynomial::fit(&pairs, d, options.volume.centre_mm, half))
        .map(|m| grid.mean_error_mm(|p| m.correct(p)))
        .fold(f64::INFINITY, f64::min);
    let cal = calibrate(
        &[&v.recording, &w.recording],
        &rig.nominal_setup(),
        LatencySource::FromSweeps,
        &CalibrationOptions::default(),
    )
    .unwrap();
    let guarded_mm = grid.mean_error_mm(|m| cal.model.correct(m).receiver_in_transmitter);
    let unguarded_mm = grid.mean_error_mm(|m| cal.model.correct_unlimited(m).receiver_in_transmitter);
    let inside = grid
        .measured
        .iter()
        .filter(|m| cal.model.correct(m).inside)
        .count();
    let inside_share = inside as f64 / grid.measured.len() as f64;
    eprintln!(
        "{:?} {pattern:?} seed {}: {guarded_mm:.3} mm (guard off {unguarded_mm:.3}), inside {:.0}%, \
         best polynomial {best_poly_mm:.3}, chosen {}, estimate {:.3}, follow {} mm",
        options.sweep_style,
        options.seed,
        100.0 * inside_share,
        cal.report.cv.chosen_position.label(),
        cal.report.cv.estimated_accuracy_mm,
        cal.model.region.follow_mm()
    );
    Case {
        rig,
        cal,
        grid,
        guarded_mm,
        unguarded_mm,
        inside_share,
        best_poly_mm,
    }
}

#[test]
fn straight_passes_100_mm_apart_are_interpolated_not_extrapolated() {
    // a careful operator's pattern C: three straight passes per sweep; the
    // old guard flagged more than half of the volume between them
    let c = case(FieldKind::Default, SweepStyle::Straight, Pattern::C);
    assert!(c.inside_share >= 0.85, "inside {}", c.inside_share);
    assert!(
        c.guarded_mm <= 1.03 * c.unguarded_mm,
        "{} vs {}",
        c.guarded_mm,
        c.unguarded_mm
    );
    assert!(
        c.guarded_mm <= 1.05 * c.best_poly_mm,
        "{} vs oracle {}",
        c.guarded_mm,
        c.best_poly_mm
    );
    // and no node it calls inside is made worse than uncorrected
    for (m, t) in c.grid.measured.iter().zip(&c.grid.truth) {
        let corr = c.cal.model.correct(m);
        if corr.inside {
            let after = (corr.receiver_in_transmitter.translation.vector - t.translation.vector).norm();
            let before = (m.translation.vector - t.translation.vector).norm();
            assert!(after < before, "node {m:?}: {after} mm after, {before} before");
        }
    }
}

/// How the expected error per corrected pose agrees with the true error
/// over the truth grid: Spearman's rank correlation and the 90th
/// percentile of true / expected.
fn per_pose_agreement(c: &Case) -> (f64, f64) {
    let (truth, expected): (Vec<f64>, Vec<f64>) = c
        .grid
        .measured
        .iter()
        .zip(&c.grid.truth)
        .map(|(m, t)| {
            let k = c.cal.model.correct(m);
            (
                (k.receiver_in_transmitter.translation.vector - t.translation.vector).norm(),
                k.expected_error_mm,
            )
        })
        .unzip();
    let rho = spearman(&truth, &expected);
    let mut ratio: Vec<f64> = truth.iter().zip(&expected).map(|(t, x)| t / x).collect();
    ratio.sort_by(f64::total_cmp);
    let p90 = ratio[ratio.len() * 9 / 10];
    eprintln!("expected error: rank correlation {rho:.2}, 90th percentile of true/expected {p90:.2}");
    (rho, p90)
}

#[test]
fn on_straight_passes_the_expected_error_per_pose_knows_where_the_data_pin_the_field_least() {
    // small, even errors on the default field: what held-out points show is
    // mostly noise, and where the error grows (the volume's corners and
    // faces, the gaps between passes) they do not look; the leverage of
    // the data's design says where (before it: rank correlation 0.02 and
    // 0.09, 90th percentile of true / expected 1.84 and 2.63)
    for pattern in [Pattern::D, Pattern::C] {
        let c = case(FieldKind::Default, SweepStyle::Straight, pattern);
        let (rho, p90) = per_pose_agreement(&c);
        assert!(rho >= 0.4, "{pattern:?}: rank correlation {rho}");
        // sparse passes: a pose is told the held-out level where the pairs
        // lie, grown with the leverage, above the map's own level
        // (1.38x on D, 2x on C here; without it the 90th percentile was
        // 1.22 and 1.49 on this seed, 1.5-2.5 on C's seeds 2-6)
        let factor = c.cal.model.region.pose_factor();
        assert!(
            factor > 1.0 && factor <= emcal::core::calibration::POSE_FACTOR_LIMIT,
            "{pattern:?}: pose factor {factor}"
        );
        assert!(p90 <= 1.5, "{pattern:?}: p90 {p90}");
        // the map is only reshaped: the estimate stays within 30% of the truth
        let ratio = c.cal.report.cv.estimated_accuracy_mm / c.guarded_mm;
        assert!(
            (0.7..=1.3).contains(&ratio),
            "{pattern:?}: estimate / true {ratio}"
        );
    }
}

#[test]
fn splines_beat_the_best_polynomial_near_metal_and_say_where_they_err() {
    let e = case(FieldKind::Harder, SweepStyle::Swaying, Pattern::E);
    assert!(e.cal.report.cv.chosen_position.family_name() == "spline");
    assert!(
        e.guarded_mm <= 0.75 * e.best_poly_mm,
        "{} vs oracle {}",
        e.guarded_mm,
        e.best_poly_mm
    );
    // the expected error per pose ranks the true per-node error
    let (rho, p90) = per_pose_agreement(&e);
    assert!(rho >= 0.4, "rank correlation {rho}");
    assert!(p90 <= 1.6, "p90 {p90}");
    // straight passes near metal: the spline still beats the oracle polynomial
    let c = case(FieldKind::Harder, SweepStyle::Straight, Pattern::C);
    assert!(
        c.guarded_mm <= 0.85 * c.best_poly_mm,
        "{} vs oracle {}",
        c.guarded_mm,
        c.best_poly_mm
    );
}

/// The estimate is the expected-error map's mean over the target volume
/// (a 10 mm lattice of cell centres), at the places where the volume's
/// points read on the EM tracker. The fit finds those places by inverting
/// its own correction; here they are the simulator's noise-free readings,
/// so a fit that inverted its field extrapolated far beyond the data (and
/// so averaged the map hundreds of mm away) disagrees: such a fit
/// estimated 3.87 mm here, where the map's mean at the readings is 2.44.
/// The inverse is only as good as the model (2.4 mm off on average here,
/// tens of mm by the corner object), hence the 15%.
#[test]
fn the_estimate_is_the_maps_mean_where_the_volume_truly_reads() {
    let e = case(FieldKind::Harder, SweepStyle::Swaying, Pattern::E);
    let v = &e.rig.options().volume;
    let steps = v.size_mm.map(|s| (s / 10.0).round() as usize);
    let mut values = Vec::new();
    for iz in 0..steps[2] {
        for iy in 0..steps[1] {
            for ix in 0..steps[0] {
                let idx = [ix, iy, iz];
                let p: [f64; 3] = std::array::from_fn(|a| {
                    v.centre_mm[a] - 0.5 * v.size_mm[a]
                        + (idx[a] as f64 + 0.5) * v.size_mm[a] / steps[a] as f64
                });
                let truth = Pose::from_parts(Translation3::new(p[0], p[1], p[2]), UnitQuaternion::identity());
                let reading = e
                    .rig
                    .reading_noise_free(&truth, true)
                    .expect("a reading inside the volume");
                let t = reading.translation.vector;
                values.push(e.cal.model.region.mean_error_mm([t.x, t.y, t.z]));
            }
        }
    }
    assert!(values.iter().all(|x| x.is_finite()));
    let map_mean = values.iter().sum::<f64>() / values.len() as f64;
    let estimate = e.cal.report.cv.estimated_accuracy_mm;
    eprintln!("estimate {estimate:.3}, map's mean where the lattice reads {map_mean:.3}");
    assert!(
        (estimate / map_mean - 1.0).abs() <= 0.15,
        "estimate {estimate} against the map's mean {map_mean} where the lattice reads"
    );
}

/// How far the limiter follows the model beyond its region is chosen by
/// cross-validation between the sweeps. At low noise a smooth field is
/// pinned well enough to be followed: on free-hand pattern B (a loop round
/// the edge that leaves a third of the volume outside) the default
/// field's median over six seeds was 46% worse than the best free
/// polynomial while the limiter held a few mm out; it must now be within
/// 3% of it. And a single line, which pins nothing across itself, is
/// still held.
#[test]
fn the_limiter_follows_the_model_as_far_as_the_sweeps_show_it_pays() {
    let d = SimOptions::default();
    let (mut emcal, mut oracle) = (vec![], vec![]);
    for seed in 1..=6 {
        let options = SimOptions {
            seed,
            sweep_style: SweepStyle::Swaying,
            metal: FieldKind::Default.metal(),
            em_position_noise_rms_mm: 0.11 * d.em_position_noise_rms_mm,
            em_orientation_noise_deg: 0.11 * d.em_orientation_noise_deg,
            optical_position_noise_rms_mm: 0.11 * d.optical_position_noise_rms_mm,
            optical_orientation_noise_deg: 0.11 * d.optical_orientation_noise_deg,
            ..SimOptions::default()
        };
        let b = case_of(&options, Pattern::B);
        emcal.push(b.guarded_mm);
        oracle.push(b.best_poly_mm);
    }
    let median = |v: &mut Vec<f64>| {
        v.sort_by(f64::total_cmp);
        0.5 * (v[2] + v[3])
    };
    let (e, o) = (median(&mut emcal), median(&mut oracle));
    assert!(
        e <= 1.03 * o,
        "median {e:.3} mm against the best polynomial's {o:.3}"
    );
    // the A line: nothing across it is followed further than the data's rule
    let a = case(FieldKind::Default, SweepStyle::Swaying, Pattern::A);
    let follow = a.cal.model.region.follow_mm();
    assert!(follow <= 1.0, "A line followed {follow} mm");
}

#[test]
fn on_the_default_field_the_candidates_cost_nothing_against_the_polynomials() {
    for style in [SweepStyle::Swaying, SweepStyle::Straight] {
        let e = case(FieldKind::Default, style, Pattern::E);
        assert!(
            e.guarded_mm <= 1.03 * e.best_poly_mm,
            "{style:?}: {} vs {}",
            e.guarded_mm,
            e.best_poly_mm
        );
    }
}

#[test]
fn sweeps_at_one_height_are_warned_of_fitted_without_height_and_the_warning_is_real() {
    let thin = |c: &Case| {
        c.cal
            .report
            .warnings
            .iter()
            .any(|w| w.contains("span only") && w.contains("z"))
    };
    // every straight pass on the mid-plane, the hand bobbing +-1 mm: the
    // model cannot learn how the field changes through the 20 mm slab
    let flat = case_at_heights(FieldKind::Default, SweepStyle::Straight, Pattern::D, 0.0, 1.0);
    assert!(thin(&flat), "{:?}", flat.cal.report.warnings);
    // and the warning is about something real: the whole-volume error is
    // well above what the held-out points (all on the plane) promise
    let estimate = flat.cal.report.cv.estimated_accuracy_mm;
    assert!(
        flat.guarded_mm > 2.0 * estimate,
        "grid {:.2} mm, estimate {estimate:.2} mm",
        flat.guarded_mm
    );
    // without a dependence on the height it cannot see, the model still
    // beats every polynomial fitted freely in x, y and z (the oracle)
    assert!(
        flat.guarded_mm < 0.75 * flat.best_poly_mm,
        "{:.2} mm against the best free polynomial's {:.2}",
        flat.guarded_mm,
        flat.best_poly_mm
    );
    // passes at two heights, or a hand bobbing through the slab: no warning,
    // and the grid error is far smaller
    let two = case(FieldKind::Default, SweepStyle::Straight, Pattern::D);
    assert!(!thin(&two), "{:?}", two.cal.report.warnings);
    assert!(
        two.guarded_mm < 0.5 * flat.guarded_mm,
        "{:.2} vs {:.2}",
        two.guarded_mm,
        flat.guarded_mm
    );
    let swaying = case(FieldKind::Default, SweepStyle::Swaying, Pattern::D);
    assert!(!thin(&swaying), "{:?}", swaying.cal.report.warnings);
}

#[test]
fn straight_passes_at_a_few_heights_are_fitted_linear_through_the_slab_and_its_faces_gain() {
    // a careful operator's straight raster: passes at +-5 mm (+-3 mm bob)
    // span ~80% of the 20 mm slab, each height tied to a place, and the
    // grid's faces at +-10 mm lie beyond them. Fitted freely in z (the
    // paper's way), the curvature through the slab is a guess the faces
    // pay for; linear in z (the thin-axis rule) they gain, and so does
    // the whole grid. Same sweeps, same truth, the rule on and off.
    for (field, pattern) in [(FieldKind::Default, Pattern::E), (FieldKind::Harder, Pattern::D)] {
        let options = SimOptions {
            seed: 1,
            sweep_style: SweepStyle::Straight,
            metal: field.metal(),
            ..SimOptions::default()
        };
        let rig = Rig::new(&options);
        let grid = rig.truth_grid(10.0);
        let [v, w] = rig.sweep_pair(pattern, 40.0, 1);
        let fit = |thin_axis_rule: bool| {
            calibrate(
                &[&v.recording, &w.recording],
                &rig.nominal_setup(),
                LatencySource::FromSweeps,
                &CalibrationOptions {
                    thin_axis_rule,
                    ..CalibrationOptions::default()
                },
            )
            .unwrap()
        };
        let centre_z = options.volume.centre_mm[2];
        // (whole grid, the two faces) mean error (mm)
        let errors = |cal: &Calibration| {
            let (mut all, mut faces, mut n_faces) = (0.0, 0.0, 0.0);
            for (m, t) in grid.measured.iter().zip(&grid.truth) {
                let c = cal.model.correct(m).receiver_in_transmitter;
                let e = (c.translation.vector - t.translation.vector).norm();
                all += e;
                if (t.translation.vector.z - centre_z).abs() > 9.0 {
                    faces += e;
                    n_faces += 1.0;
                }
            }
            (all / grid.truth.len() as f64, faces / n_faces)
        };
        let (ruled, free) = (fit(true), fit(false));
        let ((all_r, faces_r), (all_f, faces_f)) = (errors(&ruled), errors(&free));
        eprintln!(
            "{field:?} straight {pattern:?}: rule {all_r:.3} mm (faces {faces_r:.3}, {}), free {all_f:.3} \
             (faces {faces_f:.3}, {})",
            ruled.report.cv.chosen_position.label(),
            free.report.cv.chosen_position.label()
        );
        assert!(
            faces_r < 0.9 * faces_f,
            "{field:?} {pattern:?}: faces {faces_r:.3} vs {faces_f:.3} mm"
        );
        assert!(
            all_r < 0.9 * all_f,
            "{field:?} {pattern:?}: grid {all_r:.3} vs {all_f:.3} mm"
        );
    }
}

#[test]
fn a_setup_with_its_uncertainty_makes_the_estimate_include_the_setups_own_error() {
    // at the independent rig's low noise, most of the true error is the
    // set-up's own (each fixed transform 0.3 mm and 0.2 deg off), which no
    // held-out point shows: told how well the set-up is known (as the rig
    // step says), the estimate and the per-pose expected error include it
    let d = SimOptions::default();
    let k = 0.11;
    let options = SimOptions {
        seed: 1,
        sweep_style: SweepStyle::Swaying,
        em_position_noise_rms_mm: k * d.em_position_noise_rms_mm,
        em_orientation_noise_deg: k * d.em_orientation_noise_deg,
        optical_position_noise_rms_mm: k * d.optical_position_noise_rms_mm,
        optical_orientation_noise_deg: k * d.optical_orientation_noise_deg,
        ..d
    };
    let rig = Rig::new(&options);
    let grid = rig.truth_grid(10.0);
    let [v, w] = rig.sweep_pair(Pattern::D, 40.0, 1);
    let fit = |setup_uncertainty| {
        calibrate(
            &[&v.recording, &w.recording],
            &rig.nominal_setup(),
            LatencySource::FromSweeps,
            &CalibrationOptions {
                setup_uncertainty,
                ..CalibrationOptions::default()
            },
        )
        .unwrap()
    };
    let sigma = emcal::core::hybrid::SetupUncertainty {
        transmitter_sigma_mm: options.setup_error_mm,
        transmitter_sigma_deg: options.setup_error_deg,
        receiver_sigma_mm: options.setup_error_mm,
        receiver_sigma_deg: options.setup_error_deg,
    };
    // (estimate / true grid error, 90th percentile of true / expected per node)
    let judge = |cal: &Calibration| {
        let mut ratios: Vec<f64> = grid
            .measured
            .iter()
            .zip(&grid.truth)
            .map(|(m, t)| {
                let c = cal.model.correct(m);
                (c.receiver_in_transmitter.translation.vector - t.translation.vector).norm()
                    / c.expected_error_mm
            })
            .collect();
        ratios.sort_by(f64::total_cmp);
        let true_mm = grid.mean_error_mm(|m| cal.model.correct(m).receiver_in_transmitter);
        (
            cal.report.cv.estimated_accuracy_mm / true_mm,
            ratios[ratios.len() * 9 / 10],
        )
    };
    let (without, with) = (fit(None), fit(Some(sigma)));
    let ((est0, p90_0), (est1, p90_1)) = (judge(&without), judge(&with));
    eprintln!("estimate / true {est0:.2} -> {est1:.2}; p90 true / expected {p90_0:.2} -> {p90_1:.2}");
    assert!(
        est0 < 0.7,
        "without the set-up's uncertainty the estimate was optimistic: {est0:.2}"
    );
    assert!((0.8..2.0).contains(&est1), "{est1:.2}");
    assert!(p90_0 > 2.0 && p90_1 <= 1.5, "{p90_0:.2} -> {p90_1:.2}");
    // the model itself is the same; the alarm's share of the map is not changed
    let m = grid.measured[grid.measured.len() / 2].translation.vector;
    let p = [m.x, m.y, m.z];
    assert_eq!(
        with.model.region.model_error_mm(p),
        without.model.region.model_error_mm(p)
    );
    assert!(with.model.region.setup_error_mm() > 0.3 && without.model.region.setup_error_mm() == 0.0);
}
