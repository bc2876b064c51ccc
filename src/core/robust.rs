//! Robustness of the fit to bad samples: optical spikes, a swapped or
//! mis-identified marker, EM glitches. Two gates, both counted in the
//! report:
//!
//! 1. **Non-physical pairs**: a measured or true position beyond
//!    [`MAX_COORDINATE_MM`] of the transmitter, or a position error beyond
//!    [`MAX_ERROR_MM`] (no metal bends an EM tracker by a metre).
//! 2. **Spikes**: along each sweep in time, a pair whose error `[e_p; q_e]`
//!    departs from the running median of its neighbours by more than
//!    [`SPIKE_FACTOR`] times the sweep's median departure. The distortion
//!    is smooth along the rod's path, so its running median follows it,
//!    while a spike (one bad optical frame interpolated into one or two
//!    pairs) stands out whatever the model.
//!
//! [`residual_outliers`] is the third gate, applied after a first fit: the
//! pairs the model leaves far from its own residual scale. Those that come
//! in runs along a sweep ([`in_runs`]) are where the field changes faster
//! than the model can follow (metal close by): left out of the fit, they
//! still tell the expected-error map how poor the model is there.

use crate::core::hybrid::Pair;
use crate::core::model::{orientation_error, position_error};
use serde::{Deserialize, Serialize};

/// Largest plausible coordinate of a measured or true position (mm): 10 m.
pub const MAX_COORDINATE_MM: f64 = 1.0e4;
/// Largest plausible position error of a pair (mm).
pub const MAX_ERROR_MM: f64 = 1.0e3;
/// Neighbours on each side of the running median (pairs).
pub const SPIKE_HALF_WINDOW: usize = 7;
/// A pair departing from the running median by more than this many times
/// the median departure is a spike.
pub const SPIKE_FACTOR: f64 = 8.0;
/// Residuals beyond this many times the median residual are outliers.
///
/// Where a fit's residuals are noise (a 3-D Gaussian error: Maxwell
/// distributed, median 1.54 sigma), 4x the median is 6.2 sigma, which
/// about two pairs in 10^8 exceed: hardly a clean pair is lost (on the
/// simulator's default field one pair of ~106,000 in 60 runs, patterns A-E,
/// both sweep styles, six seeds, at noise x1 and again at x2; 0-0.9% at
/// x0.11, where the model's own misfit outweighs the noise). What it
/// removes is the pairs the smooth model cannot follow, by metal close to
/// the volume, which otherwise pull the fit everywhere else: on the
/// simulator's harder field it removes 1-9% of the pairs (up to 15% at low
/// noise), and against the 6x used until 2026-12-24 the mean error over
/// the volume (medians over six seeds) fell by 2-27% on seven of the eight
/// B-E x sweep-style rows and rose by 3% on swaying E (README, "Accuracy").
/// Those that come in runs ([`in_runs`]) still speak for their place in
/// the error map.
pub const RESIDUAL_FACTOR: f64 = 4.0;

/// The residual gate never takes more than this share of the pairs (the
/// largest residuals). Beyond it the first fit is too poor to judge by;
/// the simulator's harder field at low noise, the most it has needed, is
/// 15%.
pub const MAX_RESIDUAL_OUTLIER_SHARE: f64 = 0.2;
/// Departures below this never count as spikes (mm; deg for orientation).
pub const SPIKE_FLOOR_MM: f64 = 0.5;
/// Neighbours further apart in time than this (s) are not compared.
const MAX_GAP_S: f64 = 0.5;

/// What the gates removed.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Rejections {
    /// Pairs with non-physical coordinates or errors.
    pub non_physical: usize,
    /// Spikes against their neighbours in time.
    pub spikes: usize,
    /// Pairs far outside the first fit's residual scale.
    pub residual_outliers: usize,
    /// Of the residual outliers, those in runs along a sweep ([`in_runs`]):
    /// a place the model cannot follow rather than bad samples; their
    /// errors under the final model go into the expected-error map.
    #[serde(default)]
    pub misfit: usize,
}

impl Rejections {
    pub fn total(&self) -> usize {
        self.non_physical + self.spikes + self.residual_outliers
    }
}

/// A pair whose coordinates and error are physically possible.
pub fn physical(pair: &Pair) -> bool {
    let m = pair.measured.translation.vector;
    let t = pair.truth.translation.vector;
    let e = position_error(pair);
    m.iter()
        .chain(t.iter())
        .all(|v| v.is_finite() && v.abs() <= MAX_COORDINATE_MM)
        && (e[0] * e[0] + e[1] * e[1] + e[2] * e[2]).sqrt() <= MAX_ERROR_MM
}

/// Median of a slice (reorders it); NaN when empty.
pub(crate) fn median(v: &mut [f64]) -> f64 {
    if v.is_empty() {
        return f64::NAN;
    }
    let mid = v.len() / 2;
    let (_, m, _) = v.select_nth_unstable_by(mid, f64::total_cmp);
    *m
}

/// Error of a pair as `[e_p (mm); q_e as degrees]`.
fn error_row(pair: &Pair) -> [f64; 6] {
    let e = position_error(pair);
    let q = orientation_error(pair);
    let to_deg = 2.0f64.to_degrees();
    [e[0], e[1], e[2], q[0] * to_deg, q[1] * to_deg, q[2] * to_deg]
}

/// Spikes of one sweep (pairs in time order): true where a pair departs
/// from the running median of its neighbours (within `MAX_GAP_S`) by
/// more than [`SPIKE_FACTOR`] times the sweep's median departure, in
/// position or in orientation.
pub fn spikes(pairs: &[Pair]) -> Vec<bool> {
    let n = pairs.len();
    let rows: Vec<[f64; 6]> = pairs.iter().map(error_row).collect();
    let mut dev = vec![[f64::NAN; 2]; n];
    let mut window = Vec::with_capacity(2 * SPIKE_HALF_WINDOW + 1);
    for i in 0..n {
        let lo = i.saturating_sub(SPIKE_HALF_WINDOW);
        let hi = (i + SPIKE_HALF_WINDOW + 1).min(n);
        let near: Vec<usize> = (lo..hi)
            .filter(|&j| (pairs[j].t_s - pairs[i].t_s).abs() <= MAX_GAP_S)
            .collect();
        if near.len() < 5 {
            continue;
        }
        let mut med = [0.0; 6];
        for (c, m) in med.iter_mut().enumerate() {
            window.clear();
            window.extend(near.iter().map(|&j| rows[j][c]));
            *m = median(&mut window);
        }
        let d = |r: std::ops::Range<usize>| r.map(|c| (rows[i][c] - med[c]).powi(2)).sum::<f64>().sqrt();
        dev[i] = [d(0..3), d(3..6)];
    }
    let scale = |k: usize| {
        let mut v: Vec<f64> = dev.iter().map(|d| d[k]).filter(|v| v.is_finite()).collect();
        median(&mut v)
    };
    let (sp, sq) = (scale(0), scale(1));
    dev.iter()
        .map(|d| {
            let over =
                |v: f64, s: f64| v.is_finite() && s.is_finite() && v > (SPIKE_FACTOR * s).max(SPIKE_FLOOR_MM);
            over(d[0], sp) || over(d[1], sq)
        })
        .collect()
}

/// Residual outliers: true where a residual (mm) exceeds
/// [`RESIDUAL_FACTOR`] times the median residual (and 1 mm), or is not
/// finite; of the finite ones at most [`MAX_RESIDUAL_OUTLIER_SHARE`] of
/// all, the largest.
pub fn residual_outliers(residuals_mm: &[f64]) -> Vec<bool> {
    let mut v: Vec<f64> = residuals_mm.iter().copied().filter(|r| r.is_finite()).collect();
    let m = median(&mut v);
    let mut limit = (RESIDUAL_FACTOR * m).max(1.0);
    let most = (MAX_RESIDUAL_OUTLIER_SHARE * residuals_mm.len() as f64).floor() as usize;
    if v.len() > most && most > 0 {
        // the residual the largest `most` lie above
        let k = v.len() - most - 1;
        let (_, at, _) = v.select_nth_unstable_by(k, f64::total_cmp);
        limit = limit.max(*at);
    }
    residuals_mm
        .iter()
        .map(|r| !r.is_finite() || (m.is_finite() && *r > limit))
        .collect()
}

/// Pairs a run of this many or more flagged pairs (of one sweep, in time
/// order, gaps of one allowed) belongs to mark a place the model cannot
/// follow; a lone flagged pair is a bad sample.
pub const MISFIT_RUN: usize = 3;

/// Which flagged pairs of one sweep (in time order) belong to a run of at
/// least [`MISFIT_RUN`] flagged pairs, a single unflagged pair between two
/// flagged ones not breaking the run.
pub fn in_runs(flagged: &[bool]) -> Vec<bool> {
    let mut out = vec![false; flagged.len()];
    let mut start = 0;
    while start < flagged.len() {
        if !flagged[start] {
            start += 1;
            continue;
        }
        // extend the run while the next flagged pair is at most two ahead
        let mut end = start;
        let mut count = 1;
        loop {
            match (flagged.get(end + 1), flagged.get(end + 2)) {
                (Some(true), _) => end += 1,
                (Some(false), Some(true)) => end += 2,
                _ => break,
            }
            count += 1;
        }
        if count >= MISFIT_RUN {
            for (i, f) in flagged.iter().enumerate().take(end + 1).skip(start) {
                out[i] = *f;
            }
        }
        start = end + 1;
    }
    out
}

/// The first two gates on every sweep: the kept pairs and what was removed.
/// `spike_gate` false skips the second (pairs that are no time series).
pub fn clean(per_sweep: Vec<Vec<Pair>>, spike_gate: bool) -> (Vec<Vec<Pair>>, Rejections) {
    let mut rej = Rejections::default();
    let out = per_sweep
        .into_iter()
        .map(|sweep| {
            let before = sweep.len();
            let sweep: Vec<Pair> = sweep.into_iter().filter(physical).collect();
            rej.non_physical += before - sweep.len();
            let bad = if spike_gate {
                spikes(&sweep)
            } else {
                vec![false; sweep.len()]
            };
            rej.spikes += bad.iter().filter(|b| **b).count();
            sweep
                .into_iter()
                .zip(bad)
                .filter(|(_, b)| !b)
                .map(|(p, _)| p)
                .collect()
        })
        .collect();
    (out, rej)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::core::pose::pose_from_parts;

    fn sweep(n: usize) -> Vec<Pair> {
        (0..n)
            .map(|i| {
                let t = i as f64 * 0.025;
                let x = -100.0 + 40.0 * t;
                // a smooth distortion of ~20 mm plus a little deterministic "noise"
                let e = [20.0 + 0.05 * x + 0.3 * (i as f64 * 1.7).sin(), 0.01 * x, -3.0];
                Pair {
                    t_s: t,
                    measured: pose_from_parts([x, 0.0, 200.0], [1.0, 0.0, 0.0, 0.0]).unwrap(),
                    truth: pose_from_parts([x + e[0], e[1], 200.0 + e[2]], [1.0, 0.0, 0.0, 0.0]).unwrap(),
                    optical_frame: f64::NAN,
                }
            })
            .collect()
    }

    #[test]
    fn spikes_are_found_and_smooth_distortion_is_kept() {
        let mut s = sweep(400);
        assert!(!spikes(&s).iter().any(|b| *b), "a clean sweep has no spike");
        // an optical spike of 40 mm and a swapped marker (a 30 deg turn)
        s[100].truth.translation.vector.y += 40.0;
        s[250].truth.rotation =
            nalgebra::UnitQuaternion::from_axis_angle(&nalgebra::Vector3::x_axis(), 30f64.to_radians());
        let bad = spikes(&s);
        assert!(bad[100] && bad[250]);
        assert_eq!(bad.iter().filter(|b| **b).count(), 2);
    }

    #[test]
    fn flagged_pairs_in_runs_are_told_from_lone_ones() {
        let f = |s: &str| s.chars().map(|c| c == 'x').collect::<Vec<bool>>();
        // a run of three; three with single gaps; two; a lone one
        let flagged = f(".xxx..x.x.x...xx...x.");
        let runs = f(".xxx..x.x.x..........");
        assert_eq!(in_runs(&flagged), runs);
        // a gap of two breaks a run
        assert_eq!(in_runs(&f("xx..x")), f("....."));
        assert_eq!(in_runs(&f("")), f(""));
        assert_eq!(in_runs(&f("xxxxx")), f("xxxxx"));
    }

    #[test]
    fn non_physical_pairs_and_residual_outliers_are_rejected() {
        let mut s = sweep(50);
        s[3].measured.translation.vector.x = 1.8e19;
        let (kept, rej) = clean(vec![s], true);
        assert_eq!((kept[0].len(), rej.non_physical), (49, 1));
        let mut r = vec![0.5; 100];
        r[7] = 9.0;
        r[8] = f64::NAN;
        let out = residual_outliers(&r);
        assert!(out[7] && out[8] && !out[0]);
        // 30 of 100 far off: only the largest 20 go
        let r: Vec<f64> = (0..100)
            .map(|i| if i < 30 { 10.0 + i as f64 } else { 0.5 })
            .collect();
        let out = residual_outliers(&r);
        assert_eq!(out.iter().filter(|b| **b).count(), 20);
        assert!(out[10..30].iter().all(|b| *b) && !out[9]);
    }
}
