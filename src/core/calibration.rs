//! The whole fit, from recordings to a model and a report: temporal
//! calibration -> hybrid pairs -> cross-validated selection -> final model,
//! with coverage and warnings. Both the CLI `fit` and the wizard's compute
//! step call [`calibrate`].

use crate::core::coverage::TargetVolume;
use crate::core::hybrid::{HybridOptions, Setup};
use crate::core::model::DistortionModel;
use crate::core::sample::Recording;
use crate::core::selection::CvReport;
use crate::core::temporal::{LatencyOptions, LatencyReport};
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
}

impl Default for CalibrationOptions {
    fn default() -> Self {
        Self {
            max_degree: 4,
            volume: None,
            k_folds: 5,
            latency: LatencyOptions::default(),
            hybrid: HybridOptions::default(),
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
    /// Fraction of the target volume's cells that hold data.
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

/// Run the whole fit on one or two sweeps.
pub fn calibrate(
    _sweeps: &[&Recording],
    _setup: &Setup,
    _latency: LatencySource<'_>,
    _options: &CalibrationOptions,
) -> Result<Calibration, CalibrationError> {
    todo!("core::calibration::calibrate")
}
