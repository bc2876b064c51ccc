//! Temporal calibration: the latency (and clock drift) between the magnetic
//! and optical streams (`docs/METHOD.md` section 2), from a
//! dedicated recording (metal-free or in-place strokes) or from the
//! calibration sweeps. One report out, whichever way in.
//!
//! By phase (private submodules): `track` interpolates the optical truth,
//! `problem` gathers the magnetic samples with their distortion design,
//! `equations` costs one candidate lag, `search` finds the lag, `report`
//! words the result.

mod equations;
mod problem;
mod report;
mod search;
mod track;

pub use crate::core::clock::ClockCorrection;
use crate::core::hybrid::Setup;
use crate::core::sample::Recording;
use problem::{Design, Problem};
use report::report;
use search::{GRID_STEP_S, search, search_with};
use serde::{Deserialize, Serialize};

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
    /// None: the poses came already paired (`fit --pairs`).
    Paired,
}

/// Outcome of temporal calibration, as written into the fit report.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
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
    /// A latency given by the user: exact, no drift, nothing measured yet.
    pub fn fixed(latency_ms: f64) -> Self {
        Self {
            method: LatencyMethod::Fixed,
            latency_ms,
            sigma_ms: 0.0,
            drift_ppm: 0.0,
            drift_sigma_ppm: 0.0,
            t_ref_s: 0.0,
            identifiable: true,
            speed_mm_s: 0.0,
            implied_position_error_mm: 0.0,
            points: 0,
            notes: vec!["latency given by the user".into()],
        }
    }

    /// Poses paired by the reference itself: no latency to estimate.
    pub fn paired() -> Self {
        Self {
            method: LatencyMethod::Paired,
            notes: vec!["poses given already paired: no latency estimated".into()],
            ..Self::fixed(0.0)
        }
    }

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

/// Lag uncertainty (ms) above which the data are said not to pin the lag down.
pub const IDENTIFIABLE_SIGMA_MS: f64 = 10.0;
/// Median tool speed (mm/s, from a noise-robust optical velocity) below
/// which a recording has too little motion for any lag estimate.
pub const MIN_SPEED_MM_S: f64 = 5.0;
/// Fewest usable magnetic samples.
pub const MIN_POINTS: usize = 30;
/// Shortest recording (s) on which the clock drift is estimated.
pub const MIN_DRIFT_DURATION_S: f64 = 15.0;
/// 90th percentile of the fitted distortion offsets (mm) above which a
/// dedicated recording is taken to be in-place (inside the distortion).
const IN_PLACE_OFFSET_MM: f64 = 5.0;
/// Degree of the whole-sweep distortion polynomial of the from-sweep estimator.
const SWEEP_DEGREE: u32 = 4;
/// Degree of the cheap model the from-sweep grid runs on.
const SWEEP_GRID_DEGREE: u32 = 2;
/// The from-sweep grid is this many times coarser than [`GRID_STEP_S`].
const SWEEP_GRID_COARSENING: f64 = 4.0;
/// From a sweep the lag's error is dominated by the polynomial's model
/// error, which no residual-based variance captures fully (it is
/// systematic and spatially correlated). The statistical sigma is therefore
/// expanded by this factor, so that the reported sigma covers the true lag
/// in at least 9 of 10 runs (checked on seeded synthetic sweeps).
const SWEEP_COVERAGE_FACTOR: f64 = 2.0;
/// Degree of the whole-recording polynomial tried on dedicated recordings.
const DEDICATED_DEGREE: u32 = 3;
/// The polynomial is adequate when its residual variance is within this
/// factor of the local windows'.
const ADEQUATE_VARIANCE_RATIO: f64 = 1.15;

/// Median of a slice (reorders it); NaN-free input expected.
fn median(v: &mut [f64]) -> f64 {
    quantile(v, 0.5)
}

/// The `q` quantile of a slice, nearest rank (reorders it); NaN when empty.
fn quantile(v: &mut [f64], q: f64) -> f64 {
    if v.is_empty() {
        return f64::NAN;
    }
    v.sort_by(|a, b| a.total_cmp(b));
    let i = ((v.len() - 1) as f64 * q).round() as usize;
    v[i.min(v.len() - 1)]
}

/// Latency from a dedicated recording: metal-free (eqs. 7-11) or in-place
/// quick strokes inside the distorted volume. Copes with distortion being
/// present (smooth distortion is modelled locally), so the caller need not
/// say which kind it is; `method` in the report says what it looked like.
///
/// The optical stream (never the noisier magnetic one) is interpolated,
/// cubically, at the magnetic timestamps shifted by the lag, never across
/// gaps. The displacement between the two (the distortion, zero in a
/// metal-free place, plus errors of the fixed transforms) is modelled
/// either per one-second window as an offset plus a linear term in the
/// measured position, or, when it fits as well, by one degree-3 polynomial
/// over the recording; the lag (and drift) are shared. The lag is found on
/// a 5 ms grid of the profile cost (rejecting lags whose distortion model
/// would have to mirror the motion, the alias of periodic strokes), then
/// refined by Newton steps on instrumented estimating equations; sigma is
/// the larger of the curvature-based and the cluster-robust estimate.
pub fn estimate_dedicated(
    recording: &Recording,
    setup: &Setup,
    options: &LatencyOptions,
) -> Result<LatencyReport, TemporalError> {
    let max_s = options.max_abs_latency_ms.abs() * 1e-3;
    // Local windows cope with anything smooth but throw away the lag signal
    // of slow components; one low-degree polynomial keeps it when it fits
    // as well (residual variance within 15% of the windows').
    let windowed = Problem::new(&[recording], setup, Design::Windowed, max_s)?;
    let ow = search(&windowed, options)?;
    let poly = Problem::new(&[recording], setup, Design::Polynomial(DEDICATED_DEGREE), max_s)
        .and_then(|p| search(&p, options));
    let mut o = match poly {
        Ok(mut op) if op.fit.sigma2_mm2 <= ADEQUATE_VARIANCE_RATIO * ow.fit.sigma2_mm2 => {
            op.notes.push(format!(
                "distortion modelled by one degree-{DEDICATED_DEGREE} polynomial (fits as well as 1 s local models)"
            ));
            op
        }
        _ => {
            let mut ow = ow;
            ow.notes
                .push("distortion modelled per 1 s window (offset + linear term)".into());
            ow
        }
    };
    let off = o.fit.offset_p90_mm;
    let method = if off >= IN_PLACE_OFFSET_MM {
        o.notes.push(format!(
            "distortion present (90% of local offsets up to {off:.1} mm): in-place recording"
        ));
        LatencyMethod::InPlace
    } else {
        o.notes.push(format!(
            "no distortion to speak of (90% of local offsets below {off:.1} mm): metal-free recording"
        ));
        LatencyMethod::MetalFree
    };
    Ok(report(method, o, 0.0))
}

/// Latency from the calibration sweep(s) themselves, jointly with the
/// distortion. Reports `identifiable = false` with an honest sigma when the
/// sweep is too slow for the lag to matter or be seen.
///
/// The distortion is a polynomial of degree 4 in the measured position over
/// all sweeps (one field, one transmitter frame); the lag is shared. Sigma
/// is cluster-robust over 50 mm spatial cells, expanded by
/// `SWEEP_COVERAGE_FACTOR`, and includes how much the lag moves when the
/// distortion model changes (degree 4 against degree 3), since the field
/// is not a polynomial.
pub fn estimate_from_sweeps(
    sweeps: &[&Recording],
    setup: &Setup,
    options: &LatencyOptions,
) -> Result<LatencyReport, TemporalError> {
    if sweeps.is_empty() {
        return Err(TemporalError::TooLittleMotion("no sweep given".into()));
    }
    let max_s = options.max_abs_latency_ms.abs() * 1e-3;
    let problem = Problem::new(sweeps, setup, Design::Polynomial(SWEEP_DEGREE), max_s)?;
    // The same points under a lower-degree polynomial: the leading columns
    // of this problem's, or built afresh if they cannot be shared.
    let of_degree = |degree: u32| match problem.reduced(degree) {
        Some(p) => Ok(p),
        None => Problem::new(sweeps, setup, Design::Polynomial(degree), max_s),
    };
    // Slow sweeps make a broad cost valley: a 20 ms grid on a degree-2
    // model finds it; the Newton steps then use the full model.
    let coarse = of_degree(SWEEP_GRID_DEGREE)?;
    let mut o = search_with(&problem, &coarse, SWEEP_GRID_COARSENING * GRID_STEP_S, options)?;
    o.fit.var_naive[0] *= SWEEP_COVERAGE_FACTOR.powi(2);
    o.fit.var_sandwich[0] *= SWEEP_COVERAGE_FACTOR.powi(2);
    // Model dependence: the same refinement with one degree less.
    let mut model_dependence_s = 0.0;
    if let Ok(lower) = of_degree(SWEEP_DEGREE - 1) {
        let mut sc = lower.scratch();
        if let Some(f) = lower.refine(o.fit.latency_s, o.drift_estimated, &mut sc) {
            model_dependence_s = f.latency_s - o.fit.latency_s;
        }
    }
    o.notes.push(format!(
        "lag from the sweep jointly with a degree-{SWEEP_DEGREE} distortion polynomial \
         ({:.2} ms away at degree {})",
        model_dependence_s * 1e3,
        SWEEP_DEGREE - 1
    ));
    Ok(report(LatencyMethod::FromSweep, o, model_dependence_s))
}
