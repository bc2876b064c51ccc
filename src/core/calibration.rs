//! The whole fit, from recordings to a model and a report: temporal
//! calibration -> hybrid pairs -> cross-validated selection -> final model,
//! with coverage and warnings. Both the CLI `fit` and the wizard's compute
//! step call [`calibrate`].

use crate::core::basis::Normalisation;
use crate::core::coverage::{RegionOptions, SampledRegion, TargetVolume};
use crate::core::hybrid::{HybridOptions, Pair, Setup, build_pairs};
use crate::core::model::{
    DistortionModel, VectorField, measured_position, orientation_error, position_error,
    vector_rotation_angle_deg,
};
use crate::core::sample::Recording;
use crate::core::selection::{CvReport, SelectionError, SelectionOptions, select, spatial_folds};
use crate::core::temporal::{self, LatencyMethod, LatencyOptions, LatencyReport};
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
    /// With two sweeps, select the degrees by spatial K-fold on their union
    /// instead of the paper's 2-fold scheme. The 2-fold scheme judges models
    /// fitted on one sweep alone, which is very pessimistic for the higher
    /// degrees when each sweep is sparse (a few rows); the pooled estimate
    /// judges models close to the final one. Default false (the paper's).
    pub pool_two_sweeps: bool,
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
            pool_two_sweeps: false,
        }
    }
}

/// Counts of the data that went into the fit.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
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
pub struct FitReport {
    pub latency: LatencyReport,
    pub cv: CvReport,
    pub points: PointCounts,
    pub volume: TargetVolume,
    /// Fraction of the target volume the sweeps went through: voxels that
    /// hold the rod's true (optical) positions or lie between them on every
    /// side. Physical positions, not the EM readings, because the distortion
    /// moves the readings (by ~20 mm on the simulator's plate) and the
    /// volume is where the operator swept. The model's own guard
    /// ([`DistortionModel::region`]) is, and must be, in measured
    /// coordinates.
    pub coverage_fraction: f64,
    /// Mean |e_p| of the pairs before correction (mm).
    pub uncorrected_mean_mm: f64,
    /// Mean training residual of the final model (mm).
    pub corrected_residual_mean_mm: f64,
    pub warnings: Vec<String>,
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

/// The default target volume: the paper's size centred on the centroid of
/// the given positions (the calibration uses the rod's true, optical ones).
pub fn default_volume(points_mm: &[[f64; 3]]) -> TargetVolume {
    let n = points_mm.len().max(1) as f64;
    let c = points_mm
        .iter()
        .fold([0.0; 3], |acc, p| [acc[0] + p[0], acc[1] + p[1], acc[2] + p[2]]);
    TargetVolume {
        centre_mm: c.map(|v| v / n),
        size_mm: TargetVolume::DEFAULT_SIZE_MM,
    }
}

fn spread_mm(points: &[[f64; 3]]) -> f64 {
    (0..3)
        .map(|a| {
            let (lo, hi) = points
                .iter()
                .fold((f64::INFINITY, f64::NEG_INFINITY), |(l, h), p| {
                    (l.min(p[a]), h.max(p[a]))
                });
            hi - lo
        })
        .fold(0.0, f64::max)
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
    fit_pairs(per_sweep, latency_report, dropped, invalid, options)
}

/// The fit from ready-made pairs (one or two sweeps), given the latency
/// report they were built with. `calibrate` calls this after building the
/// pairs; tests and tools with pairs at hand may call it directly.
pub fn fit_pairs(
    per_sweep: Vec<Vec<Pair>>,
    mut latency_report: LatencyReport,
    dropped: usize,
    invalid: usize,
    options: &CalibrationOptions,
) -> Result<Calibration, CalibrationError> {
    let all: Vec<Pair> = per_sweep.iter().flatten().copied().collect();
    let points: Vec<[f64; 3]> = all.iter().map(measured_position).collect();
    check_coverage(&points)?;
    // two sweeps, one of them too small to fit on (or pooling asked for):
    // pool them (spatial K-fold)
    let too_small = per_sweep.iter().any(|s| s.len() < MIN_PAIRS);
    let sweeps_for_cv: Vec<&[Pair]> = if per_sweep.len() == 2 && (too_small || options.pool_two_sweeps) {
        vec![&all[..]]
    } else {
        per_sweep.iter().map(Vec::as_slice).collect()
    };
    if latency_report.method == LatencyMethod::Fixed {
        latency_report.points = all.len();
        latency_report.speed_mm_s = median_speed_mm_s(&all);
    }
    // where the rod truly went (optical), for the volume and its coverage
    let true_points: Vec<[f64; 3]> = all
        .iter()
        .map(|p| {
            let v = p.truth.translation.vector;
            [v.x, v.y, v.z]
        })
        .collect();
    let volume = options.volume.unwrap_or_else(|| default_volume(&true_points));
    let normalisation = Normalisation::from_points(&points)
        .ok_or_else(|| CalibrationError::Invalid("no finite measured position".into()))?;
    let sel_options = SelectionOptions {
        max_degree: options.max_degree,
        k_folds: options.k_folds,
        held_out_region: Some((volume, options.region)),
        ..SelectionOptions::default()
    };
    let selection = select(&sweeps_for_cv, &normalisation, &sel_options).map_err(|e| match e {
        SelectionError::TooFewPoints(m) => CalibrationError::PoorCoverage(m),
        SelectionError::Sweeps(_) => CalibrationError::Invalid(e.to_string()),
    })?;
    let cv = selection.report.clone();
    let system = selection
        .all()
        .ok_or_else(|| CalibrationError::Invalid("no least-squares system".into()))?;
    let solve = |d: u32| {
        system.solve(d).ok_or_else(|| {
            CalibrationError::PoorCoverage(format!("{} points cannot support degree {d}", all.len()))
        })
    };
    let pos_sol = solve(cv.chosen_position_degree)?;
    let ori_sol = solve(cv.chosen_orientation_degree)?;
    let region = SampledRegion::from_points(&points, volume, &options.region);
    let model = DistortionModel {
        position: VectorField::from_solution(&pos_sol, 0, normalisation),
        orientation: VectorField::from_solution(&ori_sol, 3, normalisation),
        region,
    };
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

    let mut warnings = vec![];
    if coverage_fraction < POOR_COVERAGE {
        warnings.push(format!(
            "poor coverage: only {:.0}% of the target volume is surrounded by data; sweep the missing parts",
            100.0 * coverage_fraction
        ));
    }
    if coverage_fraction < 0.75 {
        warnings.push(format!(
            "extrapolation: {:.0}% of the target volume lies outside the sampled region; poses there are \
             flagged inside=0 and their corrections limited to what the model does at the region's edge",
            100.0 * (1.0 - coverage_fraction)
        ));
    }
    if cv.chosen_position_degree == 0 {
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
            "few points: {} calibration pairs; a longer sweep gives a more reliable model",
            all.len()
        ));
    }
    if sweeps_for_cv.len() != per_sweep.len() && too_small {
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
        volume,
        coverage_fraction,
        uncorrected_mean_mm,
        corrected_residual_mean_mm,
        warnings,
    };
    Ok(Calibration {
        model,
        report,
        residuals,
    })
}

/// A quick accuracy estimate during a sweep (for the wizard's live display).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct RunningEstimate {
    /// Cross-validated mean position error of the best degree (mm).
    pub accuracy_mm: f64,
    pub degree: u32,
    /// Pairs the estimate is based on.
    pub points: usize,
}

/// Most pairs the running estimate looks at (evenly thinned beyond that).
pub const RUNNING_ESTIMATE_MAX_PAIRS: usize = 1500;

/// A cheap K-fold (spatial blocks) estimate of the achievable position
/// accuracy from the pairs collected so far; None until there are enough
/// pairs spread over enough space. Thins long sweeps to
/// [`RUNNING_ESTIMATE_MAX_PAIRS`], so it stays at a few milliseconds.
pub fn running_estimate(pairs: &[Pair], volume: &TargetVolume) -> Option<RunningEstimate> {
    let finite: Vec<Pair> = pairs
        .iter()
        .filter(|p| finite_pose(&p.measured) && finite_pose(&p.truth))
        .copied()
        .collect();
    let stride = finite.len().div_ceil(RUNNING_ESTIMATE_MAX_PAIRS).max(1);
    let used: Vec<Pair> = finite.iter().step_by(stride).copied().collect();
    let points: Vec<[f64; 3]> = used.iter().map(measured_position).collect();
    check_coverage(&points).ok()?;
    let (_, k) = spatial_folds(&points, 5);
    let normalisation =
        Normalisation::from_points(&points).unwrap_or_else(|| Normalisation::from_volume(volume));
    let sel = select(
        &[&used[..]],
        &normalisation,
        &SelectionOptions {
            max_degree: 4,
            k_folds: k,
            held_out_region: Some((*volume, RegionOptions::default())),
            ..SelectionOptions::default()
        },
    )
    .ok()?;
    Some(RunningEstimate {
        accuracy_mm: sel.report.estimated_accuracy_mm,
        degree: sel.report.chosen_position_degree,
        points: finite.len(),
    })
}
