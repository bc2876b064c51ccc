//! The whole fit, from recordings to a model and a report: temporal
//! calibration -> hybrid pairs -> cross-validated selection -> final model,
//! with coverage and warnings. Both the CLI `fit` and the wizard's compute
//! step call [`calibrate`].

use crate::core::alarm::WitnessReference;
use crate::core::basis::Normalisation;
use crate::core::coverage::{MEAN_OVER_RMS_3D, RegionOptions, SampledRegion, TargetVolume};
use crate::core::hybrid::{HybridOptions, Pair, Setup, SetupUncertainty, build_pairs};
use crate::core::model::{
    DistortionModel, FieldFamily, PowerCap, measured_position, orientation_error, pair_targets,
    position_error, vector_rotation_angle_deg,
};
use crate::core::robust::{self, Rejections};
use crate::core::sample::Recording;
use crate::core::selection::{
    CvReport, HeldOutPoint, SPLINE_SMOOTHINGS, SPLINE_SPACINGS_MM, Selection, SelectionError,
    SelectionOptions, fit_candidate, pooled_held_out, select,
};
use crate::core::temporal::{self, LatencyMethod, LatencyOptions, LatencyReport};
use nalgebra::DMatrix;
use serde::{Deserialize, Serialize};

/// Where the latency comes from.
#[derive(Debug, Clone, Copy)]
pub enum LatencySource<'a> {
    /// A dedicated recording (metal-free or in-place strokes).
    Dedicated(&'a Recording),
    /// Given by the user.
    FixedMs(f64),
    /// Estimated from the calibration sweeps themselves (the default).
    FromSweeps,
    /// Already estimated (e.g. by the wizard's latency step): used as is,
    /// not estimated again.
    Report(&'a LatencyReport),
}

#[derive(Debug, Clone, PartialEq)]
pub struct CalibrationOptions {
    /// Highest polynomial degree tried (0..=max_degree).
    pub max_degree: u32,
    /// Target volume; None = default size centred on the sweep's centroid.
    pub volume: Option<TargetVolume>,
    /// Folds for single-sweep cross-validation.
    pub k_folds: usize,
    pub latency: LatencyOptions,
    pub hybrid: HybridOptions,
    /// How the extrapolation guard is built.
    pub region: RegionOptions,
    /// Let smoothing splines compete with the polynomials (default true).
    pub splines: bool,
    /// With two sweeps, select the degrees by spatial K-fold on their union
    /// instead of the paper's 2-fold scheme. The 2-fold scheme judges models
    /// fitted on one sweep alone, which is very pessimistic for the higher
    /// degrees when each sweep is sparse (a few rows); the pooled estimate
    /// judges models close to the final one. Default false (the paper's).
    pub pool_two_sweeps: bool,
    /// Gate spikes against neighbours in time (default true; off for
    /// pairs that are no time series, [`fit_paired`]).
    pub spike_gate: bool,
    /// Fit along a thin axis of the target volume only what the sweeps'
    /// span of it supports (the thin-axis rule, [`MIN_THIN_AXIS_SPAN_CURVED`];
    /// default true). False fits every power of it freely, as the paper
    /// does (for comparison).
    pub thin_axis_rule: bool,
    /// How well the set-up's two fixed transforms are known (the rig
    /// step's standard errors), None when unknown (typed in): its share of
    /// the error, which no held-out point shows, is added to the
    /// expected-error map and the estimate.
    pub setup_uncertainty: Option<SetupUncertainty>,
}

impl Default for CalibrationOptions {
    fn default() -> Self {
        Self {
            max_degree: 4,
            volume: None,
            k_folds: 5,
            latency: LatencyOptions::default(),
            hybrid: HybridOptions::default(),
            region: RegionOptions::default(),
            splines: true,
            pool_two_sweeps: false,
            spike_gate: true,
            thin_axis_rule: true,
            setup_uncertainty: None,
        }
    }
}

/// Counts of the data that went into the fit.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PointCounts {
    /// Hybrid pairs per sweep.
    pub per_sweep: Vec<usize>,
    /// Pairs in the final model.
    pub total: usize,
    /// Valid magnetic samples without a usable optical bracket.
    pub dropped: usize,
    /// Magnetic samples flagged invalid.
    pub invalid: usize,
}

/// The fit report (report JSON).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FitReport {
    pub latency: LatencyReport,
    pub cv: CvReport,
    pub points: PointCounts,
    /// Pairs the robust gates removed, by reason.
    #[serde(default)]
    pub rejected: Rejections,
    pub volume: TargetVolume,
    /// Fraction of the target volume the sweeps went through: voxels that
    /// hold the rod's true (optical) positions or lie between them on every
    /// side. Physical positions, not the EM readings, because the distortion
    /// moves the readings (by ~20 mm on the simulator's plate) and the
    /// volume is where the operator swept. The model's own guard
    /// ([`DistortionModel::region`]) is, and must be, in measured
    /// coordinates.
    pub coverage_fraction: f64,
    /// Fraction of the target volume (10 mm lattice) whose EM readings the
    /// model's guard counts as inside (interpolated, not extrapolated).
    #[serde(default = "crate::core::selection::one")]
    pub inside_fraction: f64,
    /// Mean |e_p| of the pairs before correction (mm).
    pub uncorrected_mean_mm: f64,
    /// Mean training residual of the final model (mm).
    pub corrected_residual_mean_mm: f64,
    /// The model's held-out error is below the uncorrected error of the
    /// pairs; when false, `fit` refuses to save and the wizard asks.
    #[serde(default = "yes")]
    pub better_than_uncorrected: bool,
    pub warnings: Vec<String>,
    /// The witness receiver's reading during the sweeps, when they carry
    /// one ([`crate::core::sample::Tool::Witness`]): what the
    /// stale-calibration alarm watches it against.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub witness: Option<WitnessReference>,
}

fn yes() -> bool {
    true
}

/// One pair's residual after the final model, for plots.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Residual {
    pub measured_mm: [f64; 3],
    /// Where the receiver truly was (optical, transmitter frame).
    #[serde(default)]
    pub true_mm: [f64; 3],
    pub before_mm: f64,
    pub after_mm: f64,
    pub after_deg: f64,
}

#[derive(Debug, Clone)]
pub struct Calibration {
    pub model: DistortionModel,
    pub report: FitReport,
    pub residuals: Vec<Residual>,
}

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum CalibrationError {
    #[error(transparent)]
    Temporal(#[from] crate::core::temporal::TemporalError),
    #[error(transparent)]
    Hybrid(#[from] crate::core::hybrid::HybridError),
    #[error("coverage too poor for any model: {0}")]
    PoorCoverage(String),
    #[error("{0}")]
    Invalid(String),
}

/// Fewest pairs any model is fitted on.
pub const MIN_PAIRS: usize = 20;
/// Smallest extent (mm, largest side of the bounding box of the measured
/// positions) a set of pairs must span to support any model.
pub const MIN_SPREAD_MM: f64 = 20.0;
/// Below this many pairs the report warns.
pub const FEW_PAIRS: usize = 500;
/// Below this coverage fraction of the target volume the report warns.
pub const POOR_COVERAGE: f64 = 0.5;
/// Above this position error implied by the latency's uncertainty (mm) the
/// report warns.
pub const LATENCY_ERROR_WARN_MM: f64 = 0.5;

fn finite_pose(p: &crate::core::pose::Pose) -> bool {
    p.translation.vector.iter().all(|v| v.is_finite()) && p.rotation.coords.iter().all(|v| v.is_finite())
}

/// Median speed of the measured receiver between consecutive pairs (mm/s).
pub fn median_speed_mm_s(pairs: &[Pair]) -> f64 {
    let mut v: Vec<f64> = pairs
        .windows(2)
        .filter_map(|w| {
            let dt = w[1].t_s - w[0].t_s;
            (dt > 0.0 && dt < 0.5)
                .then(|| (w[1].measured.translation.vector - w[0].measured.translation.vector).norm() / dt)
        })
        .filter(|s| s.is_finite())
        .collect();
    if v.is_empty() {
        return 0.0;
    }
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

fn fixed_latency_report(latency_ms: f64, pairs: usize, speed_mm_s: f64) -> LatencyReport {
    LatencyReport {
        points: pairs,
        speed_mm_s,
        ..LatencyReport::fixed(latency_ms)
    }
}

/// Largest side of the finite points' bounding box (mm), 0 with none.
fn spread_mm(points: &[[f64; 3]]) -> f64 {
    crate::core::coverage::bounding_box(points)
        .map_or(0.0, |(lo, hi)| (0..3).map(|a| hi[a] - lo[a]).fold(0.0, f64::max))
}

/// Refuse data no model can be built on, in plain words.
fn check_coverage(points: &[[f64; 3]]) -> Result<(), CalibrationError> {
    if points.len() < MIN_PAIRS {
        return Err(CalibrationError::PoorCoverage(format!(
            "only {} calibration points (need at least {MIN_PAIRS}); sweep the rod through the volume \
             with both trackers seeing it",
            points.len()
        )));
    }
    let spread = spread_mm(points);
    if spread < MIN_SPREAD_MM {
        return Err(CalibrationError::PoorCoverage(format!(
            "all {} points lie within {spread:.1} mm of each other; sweep the rod through the whole volume",
            points.len()
        )));
    }
    Ok(())
}

/// Run the whole fit on one or two sweeps: latency -> pairs (per sweep,
/// with that clock) -> cross-validated degrees -> final fit on all pairs ->
/// extrapolation guard -> report.
pub fn calibrate(
    sweeps: &[&Recording],
    setup: &Setup,
    latency: LatencySource<'_>,
    options: &CalibrationOptions,
) -> Result<Calibration, CalibrationError> {
    if sweeps.is_empty() || sweeps.len() > 2 {
        return Err(CalibrationError::Invalid(format!(
            "calibration takes one or two sweeps, got {}",
            sweeps.len()
        )));
    }
    let latency_report = match latency {
        LatencySource::Dedicated(rec) => temporal::estimate_dedicated(rec, setup, &options.latency)?,
        LatencySource::FromSweeps => temporal::estimate_from_sweeps(sweeps, setup, &options.latency)?,
        LatencySource::Report(report) => report.clone(),
        LatencySource::FixedMs(ms) => {
            if !ms.is_finite() {
                return Err(CalibrationError::Invalid(format!(
                    "latency must be a finite number, got {ms}"
                )));
            }
            fixed_latency_report(ms, 0, 0.0)
        }
    };
    let clock = latency_report.clock();
    let mut per_sweep: Vec<Vec<Pair>> = vec![];
    let (mut dropped, mut invalid) = (0, 0);
    for rec in sweeps {
        let hp = build_pairs(rec, setup, &clock, &options.hybrid)?;
        dropped += hp.dropped;
        invalid += hp.invalid;
        let before = hp.pairs.len();
        let pairs: Vec<Pair> = hp
            .pairs
            .into_iter()
            .filter(|p| finite_pose(&p.measured) && finite_pose(&p.truth) && p.t_s.is_finite())
            .collect();
        dropped += before - pairs.len();
        per_sweep.push(pairs);
    }
    let mut cal = fit_pairs(per_sweep, latency_report, dropped, invalid, options)?;
    cal.report.witness = WitnessReference::from_samples(sweeps.iter().flat_map(|r| &r.samples));
    if let Some(w) = cal.report.witness.filter(|w| !w.is_valid()) {
        cal.report.warnings.push(format!(
            "the witness receiver's readings spread {:.1} mm RMS during the sweeps (it moved, or its \
             readings are unstable): it is not watched",
            w.noise_rms_mm
        ));
    }
    Ok(cal)
}

/// A model fitted on clean pairs, with the selection behind it.
struct Fitted {
    selection: Selection,
    /// CV ran 2-fold by sweep (so the error map may also come from
    /// spatial K-fold over both sweeps pooled, [`held_out_schemes`]).
    cv_by_sweep: bool,
    /// The polynomials' normalisation and the selection's options, for
    /// that second scheme.
    normalisation: Normalisation,
    sel_options: SelectionOptions,
    model: DistortionModel,
    sweeps_pooled: bool,
}

/// Cross-validated selection on `per_sweep` and the final fit of the chosen
/// candidates on all their pairs.
fn fit_once(
    per_sweep: &[Vec<Pair>],
    volume: TargetVolume,
    options: &CalibrationOptions,
) -> Result<Fitted, CalibrationError> {
    let all: Vec<Pair> = per_sweep.iter().flatten().copied().collect();
    let points: Vec<[f64; 3]> = all.iter().map(measured_position).collect();
    check_coverage(&points)?;
    // two sweeps, one of them too small to fit on (or pooling asked for):
    // pool them (spatial K-fold)
    let too_small = per_sweep.iter().any(|s| s.len() < MIN_PAIRS);
    let sweeps_pooled = per_sweep.len() == 2 && (too_small || options.pool_two_sweeps);
    let sweeps_for_cv: Vec<&[Pair]> = if sweeps_pooled {
        vec![&all[..]]
    } else {
        per_sweep.iter().map(Vec::as_slice).collect()
    };
    let normalisation = Normalisation::from_points(&points)
        .ok_or_else(|| CalibrationError::Invalid("no finite measured position".into()))?;
    // sweeps that span too little of a thin axis say little of how the
    // field changes along it: the polynomials (and the splines' tails)
    // leave the higher powers of it out, and on the thinnest data the
    // splines (whose kernels would extrapolate it) sit out
    let rule = if options.thin_axis_rule {
        thin_axis_rule(&true_of(&all), &volume, &options.region)
    } else {
        ThinAxisRule::FREE
    };
    let power_cap = rule.cap;
    let (spline_spacings_mm, spline_smoothings) = if options.splines && rule.splines {
        (SPLINE_SPACINGS_MM.to_vec(), SPLINE_SMOOTHINGS.to_vec())
    } else {
        (vec![], vec![])
    };
    let sel_options = SelectionOptions {
        max_degree: options.max_degree,
        k_folds: options.k_folds,
        held_out_region: Some((volume, options.region)),
        spline_spacings_mm,
        spline_smoothings,
        power_cap,
        ..SelectionOptions::default()
    };
    let selection = select(&sweeps_for_cv, &normalisation, &sel_options).map_err(|e| match e {
        SelectionError::TooFewPoints(m) => CalibrationError::PoorCoverage(m),
        SelectionError::Sweeps(_) => CalibrationError::Invalid(e.to_string()),
    })?;
    let targets: Vec<[f64; 6]> = all.iter().map(pair_targets).collect();
    let fit = |c: &FieldFamily, col: usize| {
        fit_candidate(c, &points, &targets, col, &normalisation, power_cap).ok_or_else(|| {
            CalibrationError::PoorCoverage(format!("{} points cannot support {}", all.len(), c.label()))
        })
    };
    let position = fit(&selection.report.chosen_position, 0)?;
    let orientation = fit(&selection.report.chosen_orientation, 3)?;
    let region = SampledRegion::from_points(&points, volume, &options.region);
    Ok(Fitted {
        selection,
        cv_by_sweep: sweeps_for_cv.len() == 2,
        normalisation,
        sel_options,
        model: DistortionModel {
            position,
            orientation,
            region,
        },
        sweeps_pooled,
    })
}

/// Smoothing of the expected-error map (mm). Once the pairs' noise was
/// measured whole ([`crate::core::selection::pair_noise_rms`], 2026-12-24),
/// what is left of a held-out error near the data is small against that
/// noise and scatters; over ten simulator variants (`accuracy_table`:
/// the paper's noise with and without set-up errors, x0.11 with and
/// without, the independent rig's noise, x2, 100 / 60 Hz, latency given,
/// 20 and 80 mm/s; patterns C-E, both fields and styles, six seeds: 720
/// runs) the per-pose 90th percentile of true / expected <= 1.5 held on
/// 422 runs with 25 mm and 469 with 40, the estimate within +-30% on 546
/// and 564 (before the noise's two-standard-error discount; with it and
/// 40 mm, 521 and 565; with the old noise and 25 mm, 499 and 538). 55 mm
/// took the estimate at x0.11 from 34 to 27 of 72.
pub const ERROR_MAP_SIGMA_MM: f64 = 40.0;
/// The error map's factor from held-out RMS error (a model fitted without
/// the point's fold, the pairs' noise and the noise that fit passes on to
/// its prediction taken out, the final fit's own put back:
/// [`crate::core::variance`]) to the mean error of the final model
/// (fitted on all folds) at that place.
pub const ERROR_MAP_FACTOR: f64 = 0.92;
/// Width of the Gaussian weights of the misfit pairs in the error map
/// (mm; [`robust::in_runs`]). Narrower than [`ERROR_MAP_SIGMA_MM`]: they
/// lie where the field is steepest, and its error falls off within a few
/// cm. On the simulator's harder field (C-E, six seeds, both styles; 36
/// runs) the estimate is within +-30% of the true error on 28 runs
/// without them, 31 / 28 / 16 / 9 with 10 / 15 / 20 / 25 mm; the per-pose
/// 90th percentile of true / expected <= 1.5 on 13 without, 14 / 19 / 22
/// / 25 with (the pose then told the map's mean, not yet the RMS); the
/// rod-alone stale alarm's false alarms on the straight sweeps (rigs 1-2)
/// 11% before the residual gate at 4x, 27 / 15 / 7% with 10 / 15 / 20 mm.
/// 15 mm keeps the estimate as it was and makes the map's local values
/// more honest. (All measured with the other held-out points' weights at
/// 25 mm, before [`ERROR_MAP_SIGMA_MM`] went to 40.)
pub const MISFIT_SIGMA_MM: f64 = 15.0;
/// Smallest value of the error map (mm).
pub const ERROR_MAP_FLOOR_MM: f64 = 0.05;
/// Degree of the polynomial basis whose leverage shapes the error map
/// (the shape `fit_pairs` gives the map between and beyond the data).
pub const ERROR_MAP_LEVERAGE_DEGREE: u32 = 4;
/// Most a fit raises the map's level for a pose
/// ([`SampledRegion::set_pose_factor`]): the held-out error where the
/// pairs lie, grown by the leverage away from them, but at most twice the
/// level whose mean over the volume is the estimate. On the simulator the
/// unbounded factor is 1.0-1.44 on swaying D-E, 1.2-2.0 on straight D-E,
/// 1.2-4.1 on C and 2.6-7.7 on B (paper and rig noise, six seeds); over
/// ten variants (720 C-E runs) the per-pose 90th percentile of true /
/// expected is <= 1.5 on 521 runs without it, 671 / 681 / 685 bounded at
/// 1.5 / 2 / unbounded, the estimate and the rank correlation unchanged.
/// Above 2 a pose would be told more than twice what the estimate says on
/// average, where the estimate is within +-30% on most runs.
pub const POSE_FACTOR_LIMIT: f64 = 2.0;
/// Power of the relative leverage in the shape: between the standard
/// error's own (1/2) and its square root (1/4), both of which were better
/// than no shape on the simulator (README, "Expected error per pose").
const LEVERAGE_SHAPE_EXPONENT: f64 = 0.375;
/// Bounds of the leverage shape, relative to its median over the volume.
const LEVERAGE_SHAPE_RANGE: (f64, f64) = (0.25, 4.0);

/// How fast the squared held-out error grows with the distance to the
/// training data (mm^2 per mm^2): the least-squares slope of
/// `error^2 - noise^2` against `distance^2` over the held-out points,
/// never negative.
fn distance_growth(held: &[&HeldOutPoint], noise2: f64) -> f64 {
    let n = held.len() as f64;
    if held.len() < MIN_PAIRS {
        return 0.0;
    }
    let xs: Vec<f64> = held.iter().map(|h| h.distance_mm * h.distance_mm).collect();
    let ys: Vec<f64> = held
        .iter()
        .map(|h| h.error_mm * h.error_mm - noise2 * (1.0 + h.leverage))
        .collect();
    let (mx, my) = (xs.iter().sum::<f64>() / n, ys.iter().sum::<f64>() / n);
    let sxx: f64 = xs.iter().map(|x| (x - mx).powi(2)).sum();
    let sxy: f64 = xs.iter().zip(&ys).map(|(x, y)| (x - mx) * (y - my)).sum();
    if sxx <= 0.0 {
        return 0.0;
    }
    (sxy / sxx).max(0.0)
}

/// Mean growth of the position correction per mm of displacement,
/// `|J|_F / sqrt(3)` of the position field, over (up to 400 of) the points:
/// how fast an error grows where the limiter holds the correction.
fn correction_slope(model: &DistortionModel, points: &[[f64; 3]]) -> f64 {
    let stride = points.len().div_ceil(400).max(1);
    let h = 2.0;
    let mut v: Vec<f64> = points
        .iter()
        .step_by(stride)
        .map(|p| {
            let mut f2 = 0.0;
            for a in 0..3 {
                let (mut lo, mut hi) = (*p, *p);
                lo[a] -= h;
                hi[a] += h;
                let (el, eh) = (model.position.eval(lo), model.position.eval(hi));
                f2 += (0..3).map(|c| ((eh[c] - el[c]) / (2.0 * h)).powi(2)).sum::<f64>();
            }
            (f2 / 3.0).sqrt()
        })
        .filter(|v| v.is_finite())
        .collect();
    if v.is_empty() {
        return 0.0;
    }
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

/// How weakly the data pin a smooth field at a place, relative to the
/// target volume's median: `(q(x) / median q)^(3/8)`, bounded by
/// [`LEVERAGE_SHAPE_RANGE`], where `q(x) = phi(x)^T (Phi^T Phi)^-1 phi(x)`
/// is the leverage of the data positions' degree-4 monomial design
/// (normalised to the volume; `sigma^2 q` is the variance a least-squares
/// fit leaves at `x`). High at the volume's corners, its faces off a thin
/// slab of passes and in wide gaps between passes, where the held-out
/// errors (measured at the data) do not look. On the simulator (36
/// pattern C-E runs, both fields and styles, paper noise) it lifted the
/// error map's rank correlation with the true per-node error from 0.02-0.41
/// to 0.16-0.55 on the default field (README, "Expected error per pose").
struct LeverageShape {
    /// The degree-4 monomials of positions normalised to the volume.
    design: crate::core::variance::Design,
    /// `(Phi^T Phi + ridge)^-1` of the data positions.
    inverse: DMatrix<f64>,
    median_q: f64,
}

impl LeverageShape {
    fn new(points_mm: &[[f64; 3]], volume: &TargetVolume, lattice_mm: &[[f64; 3]]) -> Option<Self> {
        let degree = ERROR_MAP_LEVERAGE_DEGREE;
        let n = crate::core::basis::n_terms(degree);
        if points_mm.len() < 2 * n {
            return None;
        }
        let design = crate::core::variance::Design::new(
            &FieldFamily::Polynomial { degree },
            points_mm,
            &Normalisation::from_volume(volume),
            None,
        )?;
        let finite: Vec<[f64; 3]> = points_mm
            .iter()
            .filter(|p| p.iter().all(|v| v.is_finite()))
            .copied()
            .collect();
        let rows = design.rows(&finite);
        let mut info = rows.tr_mul(&rows);
        let ridge = 1e-6 * info.trace() / n as f64;
        if !(ridge.is_finite() && ridge > 0.0) {
            return None;
        }
        for a in 0..n {
            info[(a, a)] += ridge;
        }
        let inverse = info.cholesky()?.inverse();
        let mut q: Vec<f64> = crate::core::variance::leverages(&design.rows(lattice_mm), &inverse)
            .into_iter()
            .filter(|v| v.is_finite() && *v > 0.0)
            .collect();
        if q.is_empty() {
            return None;
        }
        q.sort_by(f64::total_cmp);
        let median_q = q[q.len() / 2];
        Some(Self {
            design,
            inverse,
            median_q,
        })
    }

    /// The shape at each of `points_mm`.
    fn at_all(&self, points_mm: &[[f64; 3]]) -> Vec<f64> {
        crate::core::variance::leverages(&self.design.rows(points_mm), &self.inverse)
            .into_iter()
            .map(|q| self.shape_of(q))
            .collect()
    }

    fn shape_of(&self, q: f64) -> f64 {
        let r = (q / self.median_q).powf(LEVERAGE_SHAPE_EXPONENT);
        if r.is_finite() {
            r.clamp(LEVERAGE_SHAPE_RANGE.0, LEVERAGE_SHAPE_RANGE.1)
        } else {
            1.0
        }
    }
}

/// Follow distances of the limiter the sweeps choose between
/// (`region.follow_mm`, mm): hold (0), the data's own rule
/// ([`crate::core::coverage::follow_distance_mm`]) and these, as far as
/// the data's narrowest span across the volume's plane (at most
/// [`crate::core::coverage::LARGEST_FOLLOW_MM`]).
pub const FOLLOW_CANDIDATES_MM: [f64; 4] = [10.0, 20.0, 40.0, 80.0];

/// Fewest held-out pairs outside their training sweep's region for the
/// fit to choose the limiter's follow distance by cross-validation
/// between the sweeps (else the data's rule stays).
pub const MIN_FOLLOW_PAIRS: usize = 50;

/// How far beyond its region the limiter follows the model, by 2-fold CV
/// between the sweeps: each sweep's fit of the chosen candidate, limited
/// by that sweep's own region at each candidate distance (hold, the
/// data's rule, [`FOLLOW_CANDIDATES_MM`] up to the narrowest span of both
/// sweeps' positions across the volume's plane), is scored by its mean
/// error on the other sweep's pairs outside that region; the least wins.
/// None (keep the data's rule) with one sweep, or fewer than
/// [`MIN_FOLLOW_PAIRS`] such pairs (sweeps that each cover the other's
/// ground). The span bounds it because held-out pairs test only the
/// distances they lie at: two sweeps along one line test the model along
/// it, never across, where a line pins nothing. How far a smooth field
/// may be followed depends on how well the data pin it, which the data
/// show: on the simulator's free-hand pattern B (a loop round the edge,
/// 26-40% of the volume outside) at the independent rig's EM noise
/// (x0.11), the default field's error went from 1.26 to 0.85 mm (six
/// seeds, median; the best free polynomial 0.86), at the paper's noise
/// from 1.76 to 1.70, while on the harder field it rose from 5.19 to 5.53
/// (the best polynomial 6.26); the A line holds (9.00 mm at the paper's
/// noise, 7.01 -> 6.79 at low noise), and no C-E median moved by more
/// than 0.02 mm (1%; the paper's noise, x0.11, the rig's noise, x2, 100 /
/// 60 Hz, latency given, 20 and 80 mm/s; seeds 1-3).
fn cross_validated_follow(
    fitted: &Fitted,
    per_sweep: &[Vec<Pair>],
    volume: TargetVolume,
    options: &CalibrationOptions,
) -> Option<f64> {
    if per_sweep.len() != 2 || per_sweep.iter().any(|s| s.len() < MIN_PAIRS) {
        return None;
    }
    let all: Vec<[f64; 3]> = per_sweep.iter().flatten().map(measured_position).collect();
    let span =
        crate::core::coverage::narrowest_span_mm(&all, &volume.thin_axes(options.region.thin_axis_fraction));
    let mut candidates = vec![0.0, fitted.model.region.follow_mm()];
    candidates.extend(
        FOLLOW_CANDIDATES_MM
            .into_iter()
            .filter(|f| *f <= span.min(crate::core::coverage::LARGEST_FOLLOW_MM)),
    );
    let candidate = fitted.selection.report.chosen_position;
    let cap = fitted.sel_options.power_cap;
    let mut sums = vec![0.0; candidates.len()];
    let mut n = 0usize;
    for f in 0..2 {
        let (train, test) = (&per_sweep[f], &per_sweep[1 - f]);
        let points: Vec<[f64; 3]> = train.iter().map(measured_position).collect();
        let targets: Vec<[f64; 6]> = train.iter().map(pair_targets).collect();
        let field = fit_candidate(&candidate, &points, &targets, 0, &fitted.normalisation, cap)?;
        let mut region = SampledRegion::from_points(&points, volume, &options.region);
        let outside: Vec<&Pair> = test
            .iter()
            .filter(|p| !region.inside(measured_position(p)))
            .collect();
        for (sum, follow) in sums.iter_mut().zip(&candidates) {
            region.set_follow_mm(*follow);
            for p in &outside {
                let (_, at) = region.limit(measured_position(p));
                let (e, v) = (position_error(p), field.eval(at));
                let err = (0..3).map(|a| (e[a] - v[a]).powi(2)).sum::<f64>().sqrt();
                if err.is_finite() {
                    *sum += err;
                }
            }
        }
        n += outside.len();
    }
    if n < MIN_FOLLOW_PAIRS {
        return None;
    }
    let best = (0..candidates.len()).min_by(|a, b| sums[*a].total_cmp(&sums[*b]))?;
    Some(candidates[best])
}

/// Mean of a region's expected-error map over measured positions (its
/// finite values; None when there are none): the estimate.
fn map_mean_mm(region: &SampledRegion, measured_mm: &[[f64; 3]]) -> Option<f64> {
    let (sum, n) = measured_mm
        .iter()
        .map(|m| region.mean_error_mm(*m))
        .filter(|v| v.is_finite())
        .fold((0.0, 0usize), |(s, n), v| (s + v, n + 1));
    (n > 0).then(|| sum / n as f64)
}

/// Lattice of the target volume (10 mm steps, cell centres), in true coordinates.
fn volume_lattice(volume: &TargetVolume) -> Vec<[f64; 3]> {
    let steps = volume
        .size_mm
        .map(|s| ((s / 10.0).round() as usize).clamp(1, 200));
    let mut out = Vec::with_capacity(steps[0] * steps[1] * steps[2]);
    for iz in 0..steps[2] {
        for iy in 0..steps[1] {
            for ix in 0..steps[0] {
                let idx = [ix, iy, iz];
                out.push(std::array::from_fn(|a| {
                    volume.centre_mm[a] - 0.5 * volume.size_mm[a]
                        + (idx[a] as f64 + 0.5) * volume.size_mm[a] / steps[a] as f64
                }));
            }
        }
    }
    out
}

/// The fit from ready-made pairs (one or two sweeps), given the latency
/// report they were built with. `calibrate` calls this after building the
/// pairs; tests and tools with pairs at hand may call it directly.
///
/// Bad pairs are gated first ([`crate::core::robust`]: non-physical, spikes
/// along each sweep), then after a first fit the pairs far outside its
/// residual scale, and the fit is repeated without them.
pub fn fit_pairs(
    per_sweep: Vec<Vec<Pair>>,
    mut latency_report: LatencyReport,
    dropped: usize,
    invalid: usize,
    options: &CalibrationOptions,
) -> Result<Calibration, CalibrationError> {
    let (mut per_sweep, mut rejected) = robust::clean(per_sweep, options.spike_gate);
    let all: Vec<Pair> = per_sweep.iter().flatten().copied().collect();
    check_coverage(&all.iter().map(measured_position).collect::<Vec<_>>())?;
    let volume = options
        .volume
        .unwrap_or_else(|| TargetVolume::paper_size_around(&true_of(&all)));
    let mut fitted = fit_once(&per_sweep, volume, options)?;
    // third gate: far outside the first fit's own residual scale
    let residual_of = |model: &DistortionModel, p: &Pair| {
        let (e_hat, _) = model.predict(measured_position(p));
        let e = position_error(p);
        ((e[0] - e_hat[0]).powi(2) + (e[1] - e_hat[1]).powi(2) + (e[2] - e_hat[2]).powi(2)).sqrt()
    };
    let flagged: Vec<Vec<bool>> = {
        let all_res: Vec<f64> = per_sweep
            .iter()
            .flatten()
            .map(|p| residual_of(&fitted.model, p))
            .collect();
        let out = robust::residual_outliers(&all_res);
        let mut it = out.into_iter();
        per_sweep
            .iter()
            .map(|s| s.iter().map(|_| it.next().unwrap_or(false)).collect())
            .collect()
    };
    let n_flagged: usize = flagged.iter().flatten().filter(|b| **b).count();
    // the rejected pairs that come in runs along a sweep mark a place the
    // model cannot follow (not a bad sample): their errors under the final
    // model, which never saw them, go into the error map
    let misfit: Vec<Pair> = per_sweep
        .iter()
        .zip(&flagged)
        .flat_map(|(s, f)| {
            robust::in_runs(f)
                .into_iter()
                .zip(s)
                .filter(|(run, _)| *run)
                .map(|(_, p)| *p)
        })
        .collect();
    if n_flagged > 0 {
        per_sweep = per_sweep
            .into_iter()
            .zip(&flagged)
            .map(|(s, f)| {
                s.into_iter()
                    .zip(f)
                    .filter(|(_, b)| !**b)
                    .map(|(p, _)| p)
                    .collect()
            })
            .collect();
        rejected.residual_outliers = n_flagged;
        rejected.misfit = misfit.len();
        fitted = fit_once(&per_sweep, volume, options)?;
    }
    let map_held_out = held_out_schemes(&fitted, &per_sweep);
    let voxel_leverage = final_leverage(&fitted, &per_sweep);
    let follow = cross_validated_follow(&fitted, &per_sweep, volume, options);
    let Fitted {
        selection,
        mut model,
        sweeps_pooled,
        ..
    } = fitted;
    if let Some(f) = follow {
        model.region.set_follow_mm(f);
    }
    let all: Vec<Pair> = per_sweep.iter().flatten().copied().collect();
    let points: Vec<[f64; 3]> = all.iter().map(measured_position).collect();
    let true_points = true_of(&all);
    match latency_report.method {
        LatencyMethod::Fixed => {
            latency_report.points = all.len();
            latency_report.speed_mm_s = median_speed_mm_s(&all);
        }
        LatencyMethod::Paired => latency_report.points = all.len(),
        _ => {}
    }
    let mut cv = selection.report.clone();
    if let Some(f) = follow {
        cv.reason.push_str(&if f > 0.0 {
            format!(
                " Beyond the sampled region the correction follows the model for {f:.1} mm, then holds \
                 (the distance whose corrections were best on each sweep's pairs outside the other's region)."
            )
        } else {
            " Beyond the sampled region the correction holds the model's value at its edge \
             (following it was worse on each sweep's pairs outside the other's region)."
                .to_string()
        });
    }
    // the expected-error map, from the held-out errors inside their
    // training regions (all of them when too few are): their squared
    // error less the pairs' own noise (and what the fold's fit passes on
    // of it, its leverage) splits into a local part and one that grows
    // with the distance to the training data; the final fit's own noise
    // at each voxel goes back in. Each scheme of
    // held-out points judges models fitted on less data than the final
    // one (pessimistic in its own way); the map of the smaller mean is kept
    let noise2 = cv.noise_position_rms_mm.powi(2);
    let slope = correction_slope(&model, &points);
    let misfit_points: Vec<[f64; 3]> = misfit.iter().map(measured_position).collect();
    let misfit_held: Vec<HeldOutPoint> = misfit
        .iter()
        .zip(crate::core::coverage::nearest_distances_mm(
            &points,
            &misfit_points,
            200.0,
        ))
        .map(|(p, d)| HeldOutPoint {
            measured_mm: measured_position(p),
            error_mm: residual_of(&model, p),
            scored: true,
            distance_mm: d,
            leverage: 0.0,
        })
        .collect();
    // the estimate: the error map's mean over the target volume, where
    // the truth grid of the paper's protocol lies
    let lattice: Vec<[f64; 3]> = volume_lattice(&volume)
        .into_iter()
        // through the limited correction: the raw field's inverse can
        // land hundreds of mm away where it extrapolates (a spline on the
        // harder field put a lattice point by the volume's edge at (707,
        // -773, 293) mm, whose map value, 329 mm, lifted the estimate
        // from 3.3 to 6.4 mm)
        .map(|t| crate::core::inverse_field::limited_reading_of(&model, t))
        .collect();
    // per scheme: the map, its mean over the volume, and its inside values
    let mut best: Option<(SampledRegion, f64, Vec<f64>)> = None;
    for scheme in &map_held_out {
        let held: Vec<&HeldOutPoint> = {
            let scored: Vec<&HeldOutPoint> = scheme.iter().filter(|h| h.scored).collect();
            if scored.len() >= MIN_PAIRS {
                scored
            } else {
                scheme.iter().collect()
            }
        };
        let g2 = distance_growth(&held, noise2);
        let sample = |h: &HeldOutPoint| {
            let model_sq =
                h.error_mm * h.error_mm - noise2 * (1.0 + h.leverage) - g2 * h.distance_mm * h.distance_mm;
            (h.measured_mm, model_sq)
        };
        let samples: Vec<([f64; 3], f64)> = held.iter().map(|h| sample(h)).collect();
        let local: Vec<([f64; 3], f64)> = misfit_held.iter().map(sample).collect();
        let mut region = model.region.clone();
        let Some(base) = region.error_map_base(
            &samples,
            &local,
            &points,
            ERROR_MAP_SIGMA_MM,
            MISFIT_SIGMA_MM,
            g2,
            ERROR_MAP_FLOOR_MM,
            ERROR_MAP_FACTOR,
        ) else {
            continue;
        };
        // the final fit's own noise variance at each voxel, which the
        // held-out errors (of fits on fewer pairs) had taken out
        let base: Vec<f64> = match &voxel_leverage {
            Some(h) if h.len() == base.len() => base
                .iter()
                .zip(h)
                .map(|(b, h)| (b * b + ERROR_MAP_FACTOR * ERROR_MAP_FACTOR * noise2 * h).sqrt())
                .collect(),
            _ => base,
        };
        region.apply_error_map(&base, slope, None);
        let mean = map_mean_mm(&region, &lattice).unwrap_or(f64::INFINITY);
        if best.as_ref().is_none_or(|(_, b, _)| mean < *b) {
            best = Some((region, mean, base));
        }
    }
    if let Some((mut region, mean, base)) = best {
        // the map's shape between and beyond the data from the leverage,
        // scaled so that its mean over the volume (the estimate) stays
        if mean.is_finite()
            && let Some(leverage) = LeverageShape::new(&points, &volume, &lattice)
        {
            let shape = leverage.at_all(&region.voxel_centres());
            let mut k = 1.0;
            for _ in 0..3 {
                let scaled: Vec<f64> = shape.iter().map(|s| k * s).collect();
                region.apply_error_map(&base, slope, Some(&scaled));
                let Some(m) = map_mean_mm(&region, &lattice).filter(|m| *m > 0.0) else {
                    break;
                };
                k *= mean / m;
            }
            let scaled: Vec<f64> = shape.iter().map(|s| k * s).collect();
            region.apply_error_map(&base, slope, Some(&scaled));
            // a pose is told the shape relative to its mean at the pairs,
            // where the held-out errors were measured, when that is higher
            let at_pairs = leverage.at_all(&points);
            let mean_at_pairs = at_pairs.iter().sum::<f64>() / at_pairs.len().max(1) as f64;
            if mean_at_pairs.is_finite() && mean_at_pairs > 0.0 && k > 0.0 {
                region.set_pose_factor((1.0 / (mean_at_pairs * k)).min(POSE_FACTOR_LIMIT));
            }
        }
        model.region = region;
        if let Some(m) = map_mean_mm(&model.region, &lattice) {
            cv.estimated_accuracy_mm = m;
        }
    }
    // the set-up's own error, the same for every pair at a place (so in no
    // held-out error): its mean over the target volume, in quadrature
    if let Some(u) = options.setup_uncertainty.filter(SetupUncertainty::is_valid)
        && model.region.has_error_map()
    {
        let lattice_true = volume_lattice(&volume);
        let rms2 = lattice_true
            .iter()
            .map(|p| u.position_rms_mm(*p).powi(2))
            .sum::<f64>()
            / lattice_true.len().max(1) as f64;
        // mean over RMS of a 3-D Gaussian error, sqrt(8 / (3 pi))
        model.region.set_setup_error(MEAN_OVER_RMS_3D * rms2.sqrt());
        if let Some(mean) = map_mean_mm(&model.region, &lattice) {
            cv.estimated_accuracy_mm = mean;
        }
        cv.reason.push_str(&format!(
            " The estimate includes the set-up's own error ({:.2} mm over the volume, from its standard errors).",
            model.region.setup_error_mm()
        ));
    } else if model.region.has_error_map() {
        cv.reason.push_str(
            " The estimate leaves out the set-up's own error: every pair carries it alike, so no held-out \
             point shows it (give the set-up's standard errors, from the rig step or as \"uncertainty\" in \
             the set-up file, to include it).",
        );
    }
    if model.region.pose_factor() > 1.0 {
        cv.reason.push_str(&format!(
            " A pose is told {:.2}x the map's model error: the held-out error where the pairs lie, \
             grown with the leverage away from them (the map's own level over the volume is the estimate).",
            model.region.pose_factor()
        ));
    }
    let inside_fraction =
        lattice.iter().filter(|m| model.region.inside(**m)).count() as f64 / lattice.len().max(1) as f64;
    let residuals: Vec<Residual> = all
        .iter()
        .map(|p| {
            let m = measured_position(p);
            let (e_hat, q_hat) = model.predict(m);
            let e = position_error(p);
            let t = p.truth.translation.vector;
            Residual {
                measured_mm: m,
                true_mm: [t.x, t.y, t.z],
                before_mm: (e[0].powi(2) + e[1].powi(2) + e[2].powi(2)).sqrt(),
                after_mm: ((e[0] - e_hat[0]).powi(2) + (e[1] - e_hat[1]).powi(2) + (e[2] - e_hat[2]).powi(2))
                    .sqrt(),
                after_deg: vector_rotation_angle_deg(orientation_error(p), q_hat),
            }
        })
        .collect();
    let n = residuals.len().max(1) as f64;
    let uncorrected_mean_mm = residuals.iter().map(|r| r.before_mm).sum::<f64>() / n;
    let corrected_residual_mean_mm = residuals.iter().map(|r| r.after_mm).sum::<f64>() / n;
    let coverage_fraction =
        SampledRegion::occupancy_of(&true_points, volume, &options.region).fraction_inside(&volume);
    // better than no correction, judged on held-out data (noise included on both sides)
    let held_out_mm = cv
        .row(&cv.chosen_position)
        .map_or(f64::NAN, |r| r.all_position_mm);
    let better_than_uncorrected = held_out_mm < uncorrected_mean_mm;

    let mut warnings = vec![];
    if !better_than_uncorrected {
        warnings.push(format!(
            "the model is no better than no correction: held-out error {held_out_mm:.2} mm against \
             {uncorrected_mean_mm:.2} mm uncorrected; is this a calibration sweep (not a latency recording), \
             with the right set-up?"
        ));
    }
    if rejected.total() > 0 {
        warnings.push(format!(
            "{} pairs rejected, left out of the fit: {} non-physical, {} spikes against their neighbours in time, \
             {} far outside the model's residuals{}",
            rejected.total(),
            rejected.non_physical,
            rejected.spikes,
            rejected.residual_outliers,
            if rejected.misfit > 0 {
                format!(
                    " ({} of them in runs along a sweep: a place the model cannot follow, such as metal close \
                     by; the error map counts them there)",
                    rejected.misfit
                )
            } else {
                String::new()
            }
        ));
    }
    if coverage_fraction < POOR_COVERAGE {
        warnings.push(format!(
            "poor coverage: only {:.0}% of the target volume is surrounded by data; sweep the missing parts",
            100.0 * coverage_fraction
        ));
    }
    if inside_fraction < 0.75 {
        warnings.push(format!(
            "extrapolation: {:.0}% of the target volume lies outside the sampled region; poses there are \
             flagged inside=0 and their corrections limited to what the model does at the region's edge",
            100.0 * (1.0 - inside_fraction)
        ));
    }
    if cv.chosen_position.degree() == Some(0) {
        warnings.push(
            "degree 0 chosen for position: the data support only a constant offset; sweep more of the volume"
                .into(),
        );
    }
    if !latency_report.identifiable || latency_report.implied_position_error_mm > LATENCY_ERROR_WARN_MM {
        warnings.push(format!(
            "latency uncertain: {:.1} +- {:.1} ms, which at {:.0} mm/s means up to {:.2} mm of position error",
            latency_report.latency_ms,
            latency_report.sigma_ms,
            latency_report.speed_mm_s,
            latency_report.implied_position_error_mm
        ));
    }
    if all.len() < FEW_PAIRS {
        warnings.push(format!(
            "few points: {} calibration pairs; a longer sweep (or more pairs) gives a more reliable model",
            all.len()
        ));
    }
    if let Some(w) = thin_axis_warning(&true_points, &volume, &options.region) {
        warnings.push(w);
    }
    if sweeps_pooled && per_sweep.iter().any(|s| s.len() < MIN_PAIRS) {
        warnings.push("one sweep had too few points; both were pooled and cross-validated by blocks".into());
    }
    warnings.extend(selection.notes.iter().cloned());

    let report = FitReport {
        latency: latency_report,
        cv,
        points: PointCounts {
            per_sweep: per_sweep.iter().map(Vec::len).collect(),
            total: all.len(),
            dropped,
            invalid,
        },
        rejected,
        volume,
        coverage_fraction,
        inside_fraction,
        uncorrected_mean_mm,
        corrected_residual_mean_mm,
        better_than_uncorrected,
        warnings,
        witness: None,
    };
    Ok(Calibration {
        model,
        report,
        residuals,
    })
}

/// Schemes of held-out points of the chosen position candidate the error
/// map may be built from: the selection's own and, when CV ran 2-fold by
/// sweep, spatial K-fold over both sweeps pooled (a scheme that cannot be
/// run leaves the selection's own). Run once, on the final fit.
fn held_out_schemes(fitted: &Fitted, per_sweep: &[Vec<Pair>]) -> Vec<Vec<HeldOutPoint>> {
    let mut schemes = vec![fitted.selection.held_out.clone()];
    if fitted.cv_by_sweep {
        let sweeps: Vec<&[Pair]> = per_sweep.iter().map(Vec::as_slice).collect();
        if let Ok(pooled) = pooled_held_out(
            &sweeps,
            &fitted.selection.report.chosen_position,
            &fitted.normalisation,
            &fitted.sel_options,
        ) {
            schemes.push(pooled);
        }
    }
    schemes
}

/// The final fit's leverage at each voxel centre of its region
/// ([`crate::core::variance`]): the chosen position candidate fitted on
/// every pair. None where the design or its system fails.
fn final_leverage(fitted: &Fitted, per_sweep: &[Vec<Pair>]) -> Option<Vec<f64>> {
    let points: Vec<[f64; 3]> = per_sweep.iter().flatten().map(measured_position).collect();
    crate::core::variance::leverages_at(
        &fitted.selection.report.chosen_position,
        &points,
        &points,
        &fitted.model.region.voxel_centres(),
        &fitted.normalisation,
        fitted.sel_options.power_cap,
    )
}

/// Where the rod truly went (optical positions of the pairs, mm).
fn true_of(pairs: &[Pair]) -> Vec<[f64; 3]> {
    pairs
        .iter()
        .map(|p| {
            let v = p.truth.translation.vector;
            [v.x, v.y, v.z]
        })
        .collect()
}

/// Share of a thin axis of the target volume the rod's true positions
/// must span (5th to 95th percentile) for the model's dependence on that
/// axis to be fitted rather than guessed.
pub const MIN_THIN_AXIS_SPAN: f64 = 0.5;

/// Below this share of a thin axis spanned, not even a linear dependence
/// on it is fitted (power cap 0; between this and [`MIN_THIN_AXIS_SPAN`],
/// 1).
pub const MIN_THIN_AXIS_SPAN_LINEAR: f64 = 0.25;

/// Below this share of a thin axis spanned, the data do not reach its
/// faces and the fit is linear along it (polynomials and spline tails;
/// `thin_axis_rule`). Free-hand sweeps that sway through the slab span
/// 0.97-1.07 of it on the simulator, straight passes at alternating
/// heights 0.76-0.85.
pub const MIN_THIN_AXIS_SPAN_CURVED: f64 = 0.9;

/// The thin axis of the target volume (the rule of
/// [`RegionOptions::thin_axis_fraction`]), its thickness, and the span
/// (5th to 95th percentile) of the rod's true positions along it; None
/// when no axis is thin or there are fewer than 20 finite points.
fn thin_axis_span(
    true_points: &[[f64; 3]],
    volume: &TargetVolume,
    region: &RegionOptions,
) -> Option<(usize, f64, f64)> {
    let thin = volume.thin_axes(region.thin_axis_fraction);
    let axis = (0..3).find(|&a| thin[a])?;
    let mut v: Vec<f64> = true_points
        .iter()
        .map(|p| p[axis])
        .filter(|x| x.is_finite())
        .collect();
    if v.len() < 20 {
        return None;
    }
    v.sort_by(f64::total_cmp);
    let span = v[v.len() * 95 / 100] - v[v.len() * 5 / 100];
    Some((axis, volume.size_mm[axis], span))
}

/// The power cap on the thin axis, and whether the splines may run, for
/// sweeps that do not reach the thin axis's faces:
/// - span below [`MIN_THIN_AXIS_SPAN_LINEAR`]: power 0, no splines;
/// - below [`MIN_THIN_AXIS_SPAN`]: power 1, no splines. A polynomial fitted
///   on points at nearly one height has its terms in that coordinate set by
///   the noise, and they grow without bound away from the data: on the
///   simulator's straight passes all at mid-height (+-1 mm) the grid error
///   over the 20 mm slab is 2.7 mm with the cap against 4.3-5.4 mm without;
/// - below [`MIN_THIN_AXIS_SPAN_CURVED`]: power 1 in the polynomials and
///   the splines' tails. Passes at a few heights (a careful operator's
///   straight raster) tie each height to a place, so the curvature along
///   the axis is confounded with the field across it, and the slab's faces,
///   beyond the data, are reached by extrapolating it: on the simulator's
///   straight passes (span 0.76-0.85 of the slab) the error on the faces was
///   2-3x that on the mid-plane (0.97 against 0.34 mm on pattern C at low
///   noise). Linear along the axis, the grid error on straight D / E went
///   from 0.51 / 0.24 to 0.28 / 0.13 mm at low noise and 0.78 / 1.13 to
///   0.78 / 0.89 mm at the paper's noise (README, "Accuracy").
fn thin_axis_rule(true_points: &[[f64; 3]], volume: &TargetVolume, region: &RegionOptions) -> ThinAxisRule {
    let Some((axis, thickness, span)) = thin_axis_span(true_points, volume, region) else {
        return ThinAxisRule::FREE;
    };
    let (cap, splines) = if span < MIN_THIN_AXIS_SPAN_LINEAR * thickness {
        (0, false)
    } else if span < MIN_THIN_AXIS_SPAN * thickness {
        (1, false)
    } else if span < MIN_THIN_AXIS_SPAN_CURVED * thickness {
        (1, true)
    } else {
        return ThinAxisRule::FREE;
    };
    ThinAxisRule {
        cap: Some((axis, cap)),
        splines,
    }
}

/// What the sweeps' span of the thin axis allows the fit: [`thin_axis_rule`].
#[derive(Debug, Clone, Copy, PartialEq)]
struct ThinAxisRule {
    /// The highest power of the thin axis in the polynomials and the
    /// splines' tails (None: no cap).
    cap: PowerCap,
    /// Whether the splines are candidates.
    splines: bool,
}

impl ThinAxisRule {
    /// Every power fitted, the splines among the candidates.
    const FREE: Self = Self {
        cap: None,
        splines: true,
    };
}

/// A warning when the sweeps span too little of a thin axis of the target
/// volume (e.g. every pass at one height of the 20 mm slab): the guard
/// counts the whole thickness as covered, but above and below the data
/// the model can only guess how the field changes (it is fitted without
/// that dependence, [`thin_axis_rule`]), and no held-out point (so neither
/// the estimate) sees it.
fn thin_axis_warning(
    true_points: &[[f64; 3]],
    volume: &TargetVolume,
    region: &RegionOptions,
) -> Option<String> {
    let (axis, thickness, span) = thin_axis_span(true_points, volume, region)?;
    (span < MIN_THIN_AXIS_SPAN * thickness).then(|| {
        format!(
            "the sweeps span only {span:.1} mm of the volume's {thickness:.0} mm {} (5th-95th percentile): above and below them the model cannot tell how the field changes, and the estimate does not show it; sweep at several heights through the volume",
            ["x", "y", "z"][axis]
        )
    })
}

/// The target volume of pairs without a given one: the bounding box of
/// the reference positions, each side at least [`MIN_SPREAD_MM`] (a
/// planar grid still has a thickness).
pub fn reference_volume(per_set: &[Vec<Pair>]) -> Option<TargetVolume> {
    let points: Vec<[f64; 3]> = per_set
        .iter()
        .flatten()
        .map(|p| {
            let v = p.truth.translation.vector;
            [v.x, v.y, v.z]
        })
        .collect();
    let (lo, hi) = crate::core::coverage::bounding_box(&points)?;
    Some(TargetVolume {
        centre_mm: std::array::from_fn(|a| 0.5 * (lo[a] + hi[a])),
        size_mm: std::array::from_fn(|a| (hi[a] - lo[a]).max(MIN_SPREAD_MM)),
    })
}

/// The fit from pairs a reference has already paired (a robot, a phantom
/// grid, a measuring arm): no latency, no set-up. The same candidates,
/// cross-validation, gates and report as [`calibrate`]: one set is
/// cross-validated by spatial K-fold, two by the paper's 2-fold scheme.
/// The spike gate is off (the rows are no time series; each pair's
/// `t_s` is its row number); the non-physical and residual gates apply.
/// Every pair is a deliberate measurement, so one in a voxel samples it
/// (`region.min_count` 1: a grid has one point per voxel, and the sweeps'
/// rule of two would leave it no region at all).
/// Without `options.volume`, the target volume is [`reference_volume`].
pub fn fit_paired(
    per_set: Vec<Vec<Pair>>,
    options: &CalibrationOptions,
) -> Result<Calibration, CalibrationError> {
    if per_set.is_empty() || per_set.len() > 2 {
        return Err(CalibrationError::Invalid(format!(
            "a paired fit takes one or two sets of pairs, got {}",
            per_set.len()
        )));
    }
    let options = CalibrationOptions {
        spike_gate: false,
        volume: options.volume.or_else(|| reference_volume(&per_set)),
        region: RegionOptions {
            min_count: 1,
            ..options.region
        },
        ..options.clone()
    };
    fit_pairs(per_set, LatencyReport::paired(), 0, 0, &options)
}
