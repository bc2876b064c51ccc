//! The mapping between the magnetic and the optical clock (latency and
//! drift). Its own module because both the hybrid pairs (which apply it)
//! and the temporal calibration (which estimates it) need it, and neither
//! should depend on the other for it.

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
