//! Temporal calibration: the latency (and clock drift) between the magnetic
//! and optical streams, METHOD.md eqs. 6-11, plus emcal's in-place and
//! from-sweep estimators. One report out, whichever way in.

use crate::core::hybrid::Setup;
use crate::core::sample::Recording;
use serde::{Deserialize, Serialize};

/// Maps magnetic host timestamps onto the optical time base.
///
/// Convention: a magnetic sample stamped `t_m` shows the physical state that
/// the optical tracker stamped `t_o = t_m - latency_s - drift_ppm * 1e-6 * (t_m - t_ref_s)`.
/// A positive latency means the EM data arrive later than the optical data
/// of the same instant (28 ms in the paper).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ClockCorrection {
    pub latency_s: f64,
    pub drift_ppm: f64,
    /// Reference time at which the drift term is zero (s, magnetic clock).
    pub t_ref_s: f64,
}

impl ClockCorrection {
    pub const ZERO: ClockCorrection = ClockCorrection {
        latency_s: 0.0,
        drift_ppm: 0.0,
        t_ref_s: 0.0,
    };

    pub fn from_latency_s(latency_s: f64) -> Self {
        Self {
            latency_s,
            ..Self::ZERO
        }
    }

    /// The optical timestamp of the instant a magnetic sample stamped `t_magnetic_s` shows.
    pub fn magnetic_to_optical_s(&self, t_magnetic_s: f64) -> f64 {
        t_magnetic_s - self.latency_s - self.drift_ppm * 1e-6 * (t_magnetic_s - self.t_ref_s)
    }
}

/// How the latency was obtained.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum LatencyMethod {
    /// Dedicated recording in a metal-free place, eqs. 7-11.
    MetalFree,
    /// Dedicated recording of quick strokes inside the distorted volume.
    InPlace,
    /// Jointly with the distortion from the calibration sweep(s).
    FromSweep,
    /// Given by the user (`--latency-ms`).
    Fixed,
}

/// Outcome of temporal calibration, as written into the fit report.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LatencyReport {
    pub method: LatencyMethod,
    pub latency_ms: f64,
    /// One-sigma uncertainty of `latency_ms`.
    pub sigma_ms: f64,
    pub drift_ppm: f64,
    pub drift_sigma_ppm: f64,
    /// Reference time of the drift term (s, magnetic clock).
    pub t_ref_s: f64,
    /// False when the data do not pin the lag down (slow sweeps); then the
    /// latency is set to the best guess and `sigma_ms` says how loose it is.
    pub identifiable: bool,
    /// Median tool speed during the recording (mm/s).
    pub speed_mm_s: f64,
    /// Position error that `sigma_ms` implies at that speed (mm).
    pub implied_position_error_mm: f64,
    /// Magnetic samples used.
    pub points: usize,
    /// Plain-language remarks (e.g. "lag not identifiable at 12 mm/s").
    pub notes: Vec<String>,
}

impl LatencyReport {
    pub fn clock(&self) -> ClockCorrection {
        ClockCorrection {
            latency_s: self.latency_ms * 1e-3,
            drift_ppm: self.drift_ppm,
            t_ref_s: self.t_ref_s,
        }
    }
}

#[derive(Debug, Clone, PartialEq)]
pub struct LatencyOptions {
    /// Search range of the lag (ms), both signs.
    pub max_abs_latency_ms: f64,
    /// Estimate the clock drift too (needs >= ~20 s of data).
    pub estimate_drift: bool,
}

impl Default for LatencyOptions {
    fn default() -> Self {
        Self {
            max_abs_latency_ms: 200.0,
            estimate_drift: true,
        }
    }
}

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum TemporalError {
    #[error(transparent)]
    Hybrid(#[from] crate::core::hybrid::HybridError),
    #[error("too little motion to estimate the latency: {0}")]
    TooLittleMotion(String),
}

/// Latency from a dedicated recording: metal-free (eqs. 7-11) or in-place
/// quick strokes inside the distorted volume. Copes with distortion being
/// present (smooth distortion is modelled locally), so the caller need not
/// say which kind it is; `method` in the report says what it looked like.
pub fn estimate_dedicated(
    _recording: &Recording,
    _setup: &Setup,
    _options: &LatencyOptions,
) -> Result<LatencyReport, TemporalError> {
    todo!("core::temporal::estimate_dedicated")
}

/// Latency from the calibration sweep(s) themselves, jointly with the
/// distortion. Reports `identifiable = false` with an honest sigma when the
/// sweep is too slow for the lag to matter or be seen.
pub fn estimate_from_sweeps(
    _sweeps: &[&Recording],
    _setup: &Setup,
    _options: &LatencyOptions,
) -> Result<LatencyReport, TemporalError> {
    todo!("core::temporal::estimate_from_sweeps")
}
