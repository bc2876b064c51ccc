//! From what the search found to the report the user reads: the final
//! sigma, whether the lag is identifiable, and the plain-language notes.

use super::search::Outcome;
use super::{IDENTIFIABLE_SIGMA_MS, LatencyMethod, LatencyReport};

/// The report of `outcome`, with `extra_sigma_s` (e.g. the model
/// dependence of a from-sweep lag) added in quadrature to its sigma.
pub(super) fn report(method: LatencyMethod, outcome: Outcome, extra_sigma_s: f64) -> LatencyReport {
    let f = outcome.fit;
    let sigma_ms = (f.sigma_s().powi(2) + extra_sigma_s.powi(2)).sqrt() * 1e3;
    let identifiable = sigma_ms <= IDENTIFIABLE_SIGMA_MS && outcome.ambiguous.is_none();
    let implied_mm = f.speed_mm_s * sigma_ms * 1e-3;
    let mut notes = outcome.notes;
    if !identifiable {
        notes.push(format!(
            "lag not identifiable at {:.0} mm/s (sigma {:.1} ms); it matters little at this speed: \
             a lag error of sigma moves points by only {:.2} mm (error = speed x lag error)",
            f.speed_mm_s, sigma_ms, implied_mm
        ));
    } else if implied_mm < f.sigma2_mm2.sqrt() {
        notes.push(format!(
            "lag uncertainty of {sigma_ms:.2} ms implies {implied_mm:.2} mm at {:.0} mm/s, below the EM noise",
            f.speed_mm_s
        ));
    }
    let drift = outcome.drift_estimated;
    LatencyReport {
        method,
        latency_ms: f.latency_s * 1e3,
        sigma_ms,
        drift_ppm: if drift { f.drift_ppm } else { 0.0 },
        drift_sigma_ppm: if drift { f.drift_sigma_ppm() } else { 0.0 },
        t_ref_s: outcome.t_ref_s,
        identifiable,
        speed_mm_s: f.speed_mm_s,
        implied_position_error_mm: implied_mm,
        points: f.points,
        notes,
    }
}
