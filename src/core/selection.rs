//! Model selection by cross-validation (`docs/METHOD.md` section 4; the paper's section 2.5): the paper's
//! 2-fold scheme for two sweeps, K-fold on spatially contiguous blocks for
//! one, and the estimated accuracy of eq. 18.
//!
//! Two sweeps V, V': fit every degree on V, take the mean held-out error
//! `eps` on V'; swap for `eps'`; pick the degree with least `eps + eps'`;
//! `(eps + eps')/2` is the estimated accuracy.
//!
//! Held-out points count where the model would be used on them: with
//! [`SelectionOptions::held_out_region`] set (as [`crate::core::calibration`]
//! does), a held-out point is scored only if it lies inside the region
//! sampled by its fold's training points. Outside it, the deployed model
//! flags a pose `inside=0` and limits its correction, so a polynomial's
//! extrapolation there is not what the operator gets, and scoring it both
//! misjudges the degree (it punishes degrees that interpolate best) and
//! makes the estimate pessimistic by the extrapolated part of a half-data
//! fit. The paper's all-points eq. 18 stays in every row and the report.
//!
//! One sweep: the points are split into cubic blocks (about 20-40 mm, i.e.
//! about a second of hand motion) assigned to K folds in an interleaved
//! pattern, so each held-out fold is whole pieces of the volume rather
//! than random samples, whose neighbours in time (with correlated errors)
//! would sit in the training set and make the estimate optimistic. Position and orientation degrees
//! are chosen independently; when a lower degree is within a small relative
//! tolerance of the best, the lower one wins (the paper's preference).

use crate::core::basis::{self, MAX_DEGREE, Normalisation, n_terms};
use crate::core::coverage::{RegionOptions, SampledRegion, TargetVolume};
use crate::core::hybrid::Pair;
use crate::core::model::{
    FieldFamily, LeastSquares, PowerCap, Solution, VectorField, measured_position, pair_targets,
    vector_rotation_angle_deg,
};
use crate::core::spline::{SplineBasis, SplineScale, SplineSystem};
use crate::core::variance::{Design, leverages};
use serde::{Deserialize, Serialize};

/// Cross-validation scheme used.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum CvScheme {
    /// Two sweeps V and V' (paper, steps 1-6).
    TwoFold,
    /// One sweep, K folds on spatially contiguous blocks.
    KFold { k: usize },
}

/// Cross-validated error of one candidate (a family and its hyper-parameters).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CvRow {
    pub candidate: FieldFamily,
    /// Mean held-out position error (mm), `(eps + eps')/2` for two sweeps,
    /// over the held-out points inside their training region when a region
    /// is used (the selection criterion).
    pub position_mm: f64,
    /// Mean held-out orientation error (deg), same points.
    pub orientation_deg: f64,
    /// The paper's eq. 18 over every held-out point (mm).
    #[serde(default)]
    pub all_position_mm: f64,
    /// Same for orientation (deg).
    #[serde(default)]
    pub all_orientation_deg: f64,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CvReport {
    pub scheme: CvScheme,
    /// Every candidate tried, simplest first.
    pub rows: Vec<CvRow>,
    pub chosen_position: FieldFamily,
    pub chosen_orientation: FieldFamily,
    /// Why the chosen candidates won, in words (e.g. the tie rule).
    #[serde(default)]
    pub reason: String,
    /// Estimated accuracy of the chosen position candidate (mm): see
    /// [`crate::core::calibration`] for how it is made (the mean of the
    /// expected-error map over the target volume).
    pub estimated_accuracy_mm: f64,
    /// Same for orientation (deg): eq. 18 of the chosen candidate with the
    /// held-out points' own noise taken out ([`noise_corrected`]).
    pub estimated_accuracy_deg: f64,
    /// Eq. 18 as the paper defines it, `(eps + eps')/2` over every
    /// held-out point, of the chosen position candidate, noise included (mm).
    #[serde(default)]
    pub eq18_position_mm: f64,
    /// Same for orientation (deg).
    #[serde(default)]
    pub eq18_orientation_deg: f64,
    /// RMS noise of one hybrid pair's position error (3-D, mm): what it
    /// carries beyond a function of place ([`pair_noise_rms`]).
    #[serde(default)]
    pub noise_position_rms_mm: f64,
    /// Same for the orientation error (deg).
    #[serde(default)]
    pub noise_orientation_rms_deg: f64,
    /// Fraction of the held-out points that were scored (inside their
    /// training region; 1 without a region).
    #[serde(default = "one")]
    pub held_out_inside_fraction: f64,
}

impl CvReport {
    /// The row of a candidate.
    pub fn row(&self, candidate: &FieldFamily) -> Option<&CvRow> {
        self.rows.iter().find(|r| r.candidate == *candidate)
    }

    /// The best polynomial row by held-out position error.
    pub fn best_polynomial(&self) -> Option<&CvRow> {
        self.rows
            .iter()
            .filter(|r| r.candidate.degree().is_some())
            .min_by(|a, b| a.position_mm.total_cmp(&b.position_mm))
    }
}

/// Serde default of a fraction that is 1 unless stated (older files).
pub fn one() -> f64 {
    1.0
}

/// Times from a noise stencil's middle pair to its neighbours, which lie
/// one and two such times away on either side (s; [`pair_noise_rms`]). At
/// least two optical readings apart at 20 Hz, so that no two of the five
/// truths share an optical reading; spread over 0.125 s, one period of an
/// 8 Hz tremor, so that a periodic motion at 8-16 Hz (which a 20 Hz
/// optical tracker cannot follow, so the pairs carry it) is neither
/// cancelled nor doubled by one lag: averaged over the lags, the
/// stencil's response to a sinusoid at 8-12 Hz is 0.72-1.17x its response
/// to white noise (0.03-1.30x with the lags 0.10, 0.125 and 0.15 s used
/// until 2026-12-25, 0.03x at 8 Hz); short enough that the stencil spans
/// little of the field (16-36 mm at 40 mm/s). Measured on the simulator
/// (its tremor: two sinusoids at 8-12 Hz per axis, 0.03-0.2 mm), see
/// [`pair_noise_rms`].
pub const NOISE_LAGS_S: [f64; 6] = [0.100, 0.125, 0.150, 0.175, 0.200, 0.225];

/// Median of the chi-square distribution with one degree of freedom.
const CHI2_1_MEDIAN: f64 = 0.454_936_423_119_572_7;
/// Standard error of the median of `n` chi-square(1) draws, times
/// `sqrt n`, relative to that median: `1 / (2 f(m) m)`, `f` the density.
const MEDIAN_SE_CHI2_1: f64 = 2.332_774_6;

/// How many of its standard errors [`pair_noise_rms`] takes off the
/// noise's variance. Where a pair's noise is most of its held-out error
/// (the default field: 1.8 mm of noise against a model error of ~0.7 mm)
/// the part of the error left to the model is a small difference of
/// large numbers. Pattern D's ~2,300 pairs (C-E: 1,500-3,900) give a
/// standard error of ~2.8% of the noise's variance (by the formula
/// below), 0.09 mm^2 at 1.8 mm: 16% of the square of a 0.7 mm model
/// error, 8% of the estimate, either way, and more where the model's
/// error is smaller against the noise. What is taken off is what the data are sure of, so that the
/// estimate errs on the pessimistic side. Over ten simulator variants (720 runs,
/// see [`crate::core::calibration::ERROR_MAP_SIGMA_MM`]) the estimate was
/// within +-30% on 565 runs with the discount and 564 without, the
/// per-pose 90th percentile <= 1.5 on 521 and 469.
pub const NOISE_STANDARD_ERRORS: f64 = 2.0;

/// Fewest stencils [`pair_noise_rms`] estimates from.
pub const MIN_NOISE_STENCILS: usize = 30;

/// The pairs' own noise: the RMS (3-D, position mm and orientation deg) of
/// what a pair's error carries beyond a function of place, from five pairs
/// at a time along each sweep: the middle one, at `t`, against the cubic
/// in time through the pairs nearest `t -+ 2L` and `t -+ L` (each within
/// `L / 8`; `L` each of [`NOISE_LAGS_S`]). Its difference `D` cancels
/// whatever the path makes of the distortion up to its third derivative
/// in time, and keeps the whole noise of each pair (a sweep's pairs are
/// taken in order of time; pairs at a non-finite or repeated time are
/// left out):
///
/// - the EM reading's, one per pair;
/// - the optical truth's, interpolated between two optical readings: the
///   five pairs' brackets ([`Pair::optical_frame`], where known) must not
///   share a reading, so none of it cancels (second differences of
///   neighbouring pairs share readings and lose part of it);
/// - what the interpolation misses of the hand's motion between optical
///   readings (its tremor), which a static reading does not carry either.
///
/// Per axis `a`, `E D_a^2 = c s_a^2` with `c = 1 + sum w_m^2` of the
/// cubic's weights, and `s_a^2` is the median of `D_a^2 / c` over the
/// chi-square median (Gaussian noise, any covariance): where the model
/// cannot follow the field (a metal object's steep corner) the stencils
/// bend, which would lift their mean, not their median. The variance
/// returned is the axes' sum less [`NOISE_STANDARD_ERRORS`] of its
/// standard errors. Measured against a noise-free twin of each simulated
/// session (the same hand, no tracker noise; patterns C-E, both fields
/// and styles, seeds 1-2), the result is 0.94-1.00x the trackers' noise
/// at the paper's noise and at twice it, and 0.96-1.13x with the
/// independent rig's (EM 0.2 mm, optical 0.1 mm + 0.12 deg; above 1, the
/// tremor between 20 Hz optical frames, which the pairs carry too); the
/// second differences of neighbouring pairs used until 2026-12-24 gave
/// 0.96-1.01x and 0.59-2.27x. Against all that the pairs carry beyond a
/// function of place (each pair's error, built with the true clock and
/// set-up, less the noise-free reading's at its instant: tracker noise,
/// tremor, motion between optical frames, stamp jitter;
/// `accuracy_table --noise-truth`, C-E, both fields and styles, six seeds,
/// medians per cell) the variance returned is 0.94-0.97x at the paper's
/// noise (0.94-0.95x with the three lags used until 2026-12-25), 0.89-0.96x
/// at the independent rig's (0.87-0.91x), 0.74-0.97x at noise x0.11
/// (0.69-0.91x) and 0.94-1.02x at 80 mm/s (0.91-0.96x), the discount
/// included (the simulated hand then still jumped at the corners; since
/// its sway is continuous, 0.91-0.98x at the rig's noise and 0.90-1.04x at
/// x0.11). Without tracker noise the pairs carry 0.14 mm RMS at 20 Hz
/// optical (swaying and straight alike; the stencils find 0.11), of which
/// motion slower than the lags is what no stencil sees. Of a tremor's variance (one sinusoid per axis at 8-12 Hz)
/// it counts 0.36-0.84 (0.02 at 8 Hz with the old lags).
/// None with fewer than [`MIN_NOISE_STENCILS`] stencils.
pub fn pair_noise_rms(sweeps: &[&[Pair]]) -> Option<(f64, f64)> {
    // per target: D_a^2 / c of every stencil
    let mut scaled: [Vec<f64>; 6] = Default::default();
    for sweep in sweeps {
        let mut order: Vec<&Pair> = sweep.iter().filter(|p| p.t_s.is_finite()).collect();
        order.sort_by(|a, b| a.t_s.total_cmp(&b.t_s));
        order.dedup_by(|a, b| a.t_s == b.t_s);
        let sweep = order;
        let r: Vec<[f64; 6]> = sweep.iter().map(|p| pair_targets(p)).collect();
        let t: Vec<f64> = sweep.iter().map(|p| p.t_s).collect();
        if t.len() < 5 {
            continue;
        }
        let nearest = |at: f64| -> usize {
            let k = t.partition_point(|v| *v < at);
            if k > 0 && (k == t.len() || at - t[k - 1] < t[k] - at) {
                k - 1
            } else {
                k
            }
        };
        let apart = |a: usize, b: usize| {
            let (fa, fb) = (sweep[a].optical_frame, sweep[b].optical_frame);
            !(fa.is_finite() && fb.is_finite()) || fb.floor() >= fa.floor() + 2.0
        };
        for i in 0..t.len() {
            for lag in NOISE_LAGS_S {
                let Some(idx) = stencil(&t, i, lag, nearest) else {
                    continue;
                };
                if !(apart(idx[0], idx[1]) && apart(idx[1], i) && apart(i, idx[2]) && apart(idx[2], idx[3])) {
                    continue;
                }
                // Lagrange weights of the cubic through the four at t_i
                let tau: [f64; 4] = std::array::from_fn(|m| t[idx[m]] - t[i]);
                let w: [f64; 4] = std::array::from_fn(|m| {
                    (0..4)
                        .filter(|&n| n != m)
                        .map(|n| -tau[n] / (tau[m] - tau[n]))
                        .product()
                });
                let c = 1.0 + w.iter().map(|v| v * v).sum::<f64>();
                for (a, out) in scaled.iter_mut().enumerate() {
                    let d = r[i][a] - (0..4).map(|m| w[m] * r[idx[m]][a]).sum::<f64>();
                    if d.is_finite() {
                        out.push(d * d / c);
                    }
                }
            }
        }
    }
    if scaled.iter().any(|v| v.len() < MIN_NOISE_STENCILS) {
        return None;
    }
    // per axis: the variance and its standard error (the median of n
    // draws of s^2 chi2_1 has a relative standard error of 2.33 / sqrt n;
    // a pair is the middle of one stencil per lag)
    let mut variance = |a: usize| -> (f64, f64) {
        let v = &mut scaled[a];
        let n = (v.len() / NOISE_LAGS_S.len()).max(1) as f64;
        let mid = v.len() / 2;
        let (_, m, _) = v.select_nth_unstable_by(mid, f64::total_cmp);
        let s2 = *m / CHI2_1_MEDIAN;
        (s2, MEDIAN_SE_CHI2_1 * s2 / n.sqrt())
    };
    let mut lower = |axes: std::ops::Range<usize>| -> f64 {
        let (sum, se2) = axes
            .map(&mut variance)
            .fold((0.0, 0.0), |(s, e), (v, se)| (s + v, e + se * se));
        (sum - NOISE_STANDARD_ERRORS * se2.sqrt()).max(0.0)
    };
    let position = lower(0..3);
    let orientation = lower(3..6);
    // quaternion vector part -> angle: theta ~ 2 |v| (rad)
    let rad_to_deg = 2.0 * 180.0 / std::f64::consts::PI;
    Some((position.sqrt(), orientation.sqrt() * rad_to_deg))
}

/// The pairs nearest `t_i - 2 lag`, `t_i - lag`, `t_i + lag`, `t_i + 2 lag`
/// (sorted times `t`), each within `lag / 8` of its time; None where one
/// is missing (the sweep's ends, a gap).
fn stencil(t: &[f64], i: usize, lag: f64, nearest: impl Fn(f64) -> usize) -> Option<[usize; 4]> {
    let mut idx = [0usize; 4];
    for (m, offset) in [-2.0, -1.0, 1.0, 2.0].into_iter().enumerate() {
        let at = t[i] + offset * lag;
        let j = nearest(at);
        if (t.get(j)? - at).abs() > 0.125 * lag {
            return None;
        }
        idx[m] = j;
    }
    Some(idx)
}

/// Take the held-out points' own noise out of a cross-validated mean
/// error: `mean * sqrt(1 - noise^2 / mean_square)`, never below a fifth
/// of the raw value (so a noise estimate cannot claim a perfect model).
pub fn noise_corrected(mean: f64, mean_square: f64, noise_rms: f64) -> f64 {
    if mean_square.is_nan() || mean_square <= 0.0 || !noise_rms.is_finite() {
        return mean;
    }
    let keep = (1.0 - noise_rms * noise_rms / mean_square).max(0.04);
    mean * keep.sqrt()
}

/// Options of [`select`].
#[derive(Debug, Clone, PartialEq)]
pub struct SelectionOptions {
    /// Highest candidate degree (0..=max_degree are tried).
    pub max_degree: u32,
    /// Folds for single-sweep cross-validation.
    pub k_folds: usize,
    /// A degree is tried only if every training fold has at least this many
    /// points per basis term.
    pub min_points_per_term: f64,
    /// A lower degree whose CV error is within this fraction of the best
    /// one is preferred.
    pub tie_tolerance: f64,
    /// Score held-out points only inside the region their training points
    /// sample (built with these options); None scores every point, as in
    /// the paper.
    pub held_out_region: Option<(TargetVolume, RegionOptions)>,
    /// Centre spacings (mm) of the spline candidates; empty = polynomials only.
    pub spline_spacings_mm: Vec<f64>,
    /// Relative smoothings of the spline candidates.
    pub spline_smoothings: Vec<f64>,
    /// A cap on one coordinate's power in every polynomial candidate
    /// (none by default).
    pub power_cap: PowerCap,
}

/// Default centre spacings of the spline candidates (mm).
pub const SPLINE_SPACINGS_MM: [f64; 3] = [40.0, 25.0, 18.0];
/// Default relative smoothings of the spline candidates, heaviest first.
pub const SPLINE_SMOOTHINGS: [f64; 5] = [1e-2, 1e-3, 1e-4, 1e-5, 1e-6];

/// A fold whose held-out points fall inside their training region fewer
/// than this many times (or for less than [`MIN_INSIDE_FRACTION`] of its
/// points) is scored on all of its points instead: too few to judge by.
pub const MIN_INSIDE_POINTS: usize = 30;
/// See [`MIN_INSIDE_POINTS`].
pub const MIN_INSIDE_FRACTION: f64 = 0.1;

impl Default for SelectionOptions {
    fn default() -> Self {
        Self {
            max_degree: 4,
            k_folds: 5,
            min_points_per_term: 3.0,
            tie_tolerance: 0.005,
            held_out_region: None,
            spline_spacings_mm: SPLINE_SPACINGS_MM.to_vec(),
            spline_smoothings: SPLINE_SMOOTHINGS.to_vec(),
            power_cap: None,
        }
    }
}

/// The outcome of [`select`]: the CV table and every held-out point's
/// error under the chosen position candidate (for the error map).
#[derive(Debug, Clone)]
pub struct Selection {
    pub report: CvReport,
    /// Held-out points of every fold (measured position, position error of
    /// the chosen position candidate in mm, whether it was scored).
    pub held_out: Vec<HeldOutPoint>,
    /// Candidates not tried because a training fold had too few points
    /// (or could not be solved).
    pub skipped: Vec<FieldFamily>,
    /// Plain-language remarks (skipped candidates, under-determined fits).
    pub notes: Vec<String>,
}

/// One held-out point of the cross-validation.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct HeldOutPoint {
    pub measured_mm: [f64; 3],
    /// Position error of the chosen candidate fitted without this point's fold (mm).
    pub error_mm: f64,
    /// Inside its training fold's region (scored).
    pub scored: bool,
    /// Distance to the nearest training point (mm, capped at 200).
    pub distance_mm: f64,
    /// Variance of the fold's prediction here per unit of the pairs' noise
    /// variance ([`crate::core::variance`]): how much of `error_mm` is the
    /// noise of the fewer pairs the fold was fitted on (0 when unknown).
    pub leverage: f64,
}

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum SelectionError {
    #[error("{0}")]
    TooFewPoints(String),
    #[error("cross-validation needs one or two sweeps, got {0}")]
    Sweeps(usize),
}

/// Smallest block edge of single-sweep folds (mm): about half a second of
/// hand motion at the usual sweep speed.
pub const MIN_BLOCK_MM: f64 = 20.0;

/// Fold of every point for single-sweep K-fold cross-validation: cubic
/// blocks over the points' bounding box (edge `max(MIN_BLOCK_MM,
/// cbrt(box volume / 4k))`), block `(i, j, l)` in fold `(i + 2j + 4l) mod k`
/// (`(i + j + l) mod 2` for k = 2), so face-adjacent blocks sit in different
/// folds. If that leaves fewer than two non-empty folds, equal-count slabs
/// along the longest axis are used instead. Returns (folds, k used).
pub fn spatial_folds(points_mm: &[[f64; 3]], k: usize) -> (Vec<usize>, usize) {
    let k = k.max(2);
    let n = points_mm.len();
    if n == 0 {
        return (vec![], k);
    }
    let (lo, hi) = crate::core::coverage::bounding_box(points_mm).unwrap_or(([0.0; 3], [0.0; 3]));
    let ext: [f64; 3] = std::array::from_fn(|a| (hi[a] - lo[a]).max(1.0));
    let block = (ext[0] * ext[1] * ext[2] / (4 * k) as f64)
        .cbrt()
        .max(MIN_BLOCK_MM);
    let mult: [usize; 3] = if k == 2 { [1, 1, 1] } else { [1, 2, 4] };
    let folds: Vec<usize> = points_mm
        .iter()
        .map(|p| {
            (0..3)
                .map(|a| {
                    let i = ((p[a] - lo[a]) / block).floor();
                    let i = if i.is_finite() { i.max(0.0) as usize } else { 0 };
                    i * mult[a]
                })
                .sum::<usize>()
                % k
        })
        .collect();
    let mut used = vec![false; k];
    for &f in &folds {
        used[f] = true;
    }
    if used.iter().filter(|u| **u).count() >= 2 {
        return (folds, k);
    }
    // slabs of equal counts along the longest axis
    let axis = (0..3).max_by(|&a, &b| ext[a].total_cmp(&ext[b])).unwrap_or(0);
    let mut order: Vec<usize> = (0..n).collect();
    order.sort_by(|&a, &b| points_mm[a][axis].total_cmp(&points_mm[b][axis]));
    let mut folds = vec![0; n];
    for (rank, &i) in order.iter().enumerate() {
        folds[i] = rank * k / n;
    }
    (folds, k)
}

/// Held-out error sums of one fold for one candidate.
#[derive(Debug, Clone, Copy, Default)]
struct HeldOut {
    position_mm: f64,
    orientation_deg: f64,
    position_sq: f64,
    orientation_sq: f64,
    points: usize,
}

impl HeldOut {
    fn add(&mut self, position_mm: f64, orientation_deg: f64) {
        self.position_mm += position_mm;
        self.orientation_deg += orientation_deg;
        self.position_sq += position_mm * position_mm;
        self.orientation_sq += orientation_deg * orientation_deg;
        self.points += 1;
    }
}

/// The cross-validation folds: their pairs, positions and targets.
struct Folds {
    scheme: CvScheme,
    points: Vec<Vec<[f64; 3]>>,
    targets: Vec<Vec<[f64; 6]>>,
}

impl Folds {
    fn of(sweeps: &[&[Pair]], k_folds: usize) -> Result<Self, SelectionError> {
        let (fold_pairs, scheme): (Vec<Vec<Pair>>, CvScheme) = match sweeps {
            [one] => {
                let pts: Vec<[f64; 3]> = one.iter().map(measured_position).collect();
                let (folds, k) = spatial_folds(&pts, k_folds);
                let mut out = vec![vec![]; k];
                for (pair, f) in one.iter().zip(folds) {
                    out[f].push(*pair);
                }
                out.retain(|f| !f.is_empty());
                let k = out.len();
                (out, CvScheme::KFold { k })
            }
            [a, b] => (vec![a.to_vec(), b.to_vec()], CvScheme::TwoFold),
            _ => return Err(SelectionError::Sweeps(sweeps.len())),
        };
        let total: usize = fold_pairs.iter().map(Vec::len).sum();
        if fold_pairs.len() < 2 || fold_pairs.iter().any(Vec::is_empty) {
            return Err(SelectionError::TooFewPoints(format!(
                "cross-validation needs points in at least two folds ({total} points in {} non-empty)",
                fold_pairs.iter().filter(|f| !f.is_empty()).count()
            )));
        }
        Ok(Self {
            scheme,
            points: fold_pairs
                .iter()
                .map(|f| f.iter().map(measured_position).collect())
                .collect(),
            targets: fold_pairs
                .iter()
                .map(|f| f.iter().map(pair_targets).collect())
                .collect(),
        })
    }

    fn len(&self) -> usize {
        self.points.len()
    }

    fn total(&self) -> usize {
        self.points.iter().map(Vec::len).sum()
    }

    fn all_points(&self) -> Vec<[f64; 3]> {
        self.points.iter().flatten().copied().collect()
    }

    /// Points of every fold but `f`.
    fn training_points(&self, f: usize) -> Vec<[f64; 3]> {
        (0..self.len())
            .filter(|&g| g != f)
            .flat_map(|g| self.points[g].iter().copied())
            .collect()
    }
}

/// Which held-out points are scored, per fold: those inside the region of
/// their training folds (the guard's own test), or all of a fold when too
/// few are. Returns the masks and how many folds fell back.
fn scored_masks(folds: &Folds, region: &Option<(TargetVolume, RegionOptions)>) -> (Vec<Vec<bool>>, usize) {
    let mut fallback = 0;
    let masks = (0..folds.len())
        .map(|f| {
            let Some((volume, options)) = region else {
                return vec![true; folds.points[f].len()];
            };
            let region = SampledRegion::occupancy_of(&folds.training_points(f), *volume, options);
            let inside: Vec<bool> = folds.points[f].iter().map(|p| region.inside(*p)).collect();
            let n_in = inside.iter().filter(|v| **v).count();
            if n_in < MIN_INSIDE_POINTS || (n_in as f64) < MIN_INSIDE_FRACTION * inside.len() as f64 {
                fallback += 1;
                vec![true; inside.len()]
            } else {
                inside
            }
        })
        .collect();
    (masks, fallback)
}

/// Held-out errors of one candidate: per fold, per point `(mm, deg)`.
struct CandidateErrors {
    candidate: FieldFamily,
    per_fold: Vec<Vec<(f64, f64)>>,
    rank_deficient: bool,
}

fn held_out_error(target: &[f64; 6], pred: &[f64; 6]) -> (f64, f64) {
    let de: f64 = (0..3).map(|a| (target[a] - pred[a]).powi(2)).sum::<f64>().sqrt();
    let dq = vector_rotation_angle_deg([target[3], target[4], target[5]], [pred[3], pred[4], pred[5]]);
    (de, dq)
}

/// Polynomial candidates: one QR per fold at the highest degree, every
/// lower degree from its leading block (nested basis).
fn polynomial_errors(
    folds: &Folds,
    normalisation: &Normalisation,
    degrees: &[u32],
    cap: PowerCap,
) -> (Vec<CandidateErrors>, Vec<u32>) {
    let Some(&max_degree) = degrees.iter().max() else {
        return (vec![], vec![]);
    };
    let systems: Vec<LeastSquares> = (0..folds.len())
        .map(|f| {
            LeastSquares::new_capped(
                max_degree,
                cap,
                normalisation,
                &folds.points[f],
                &folds.targets[f],
            )
        })
        .collect();
    let mut out: Vec<CandidateErrors> = degrees
        .iter()
        .map(|&d| CandidateErrors {
            candidate: FieldFamily::Polynomial { degree: d },
            per_fold: vec![vec![]; folds.len()],
            rank_deficient: false,
        })
        .collect();
    let mut failed = vec![];
    let mut row = vec![0.0; n_terms(max_degree)];
    for f in 0..folds.len() {
        let others: Vec<&LeastSquares> = (0..systems.len())
            .filter(|&g| g != f)
            .map(|g| &systems[g])
            .collect();
        let Some(train) = LeastSquares::combine(&others) else {
            continue;
        };
        let sols: Vec<Option<Solution>> = degrees.iter().map(|&d| train.solve(d)).collect();
        for (i, sol) in sols.iter().enumerate() {
            match sol {
                None => failed.push(degrees[i]),
                Some(s) => out[i].rank_deficient |= s.rank_deficient,
            }
        }
        for (p, target) in folds.points[f].iter().zip(&folds.targets[f]) {
            basis::eval_into(normalisation.apply(*p), max_degree, &mut row);
            for (i, sol) in sols.iter().enumerate() {
                let Some(sol) = sol else { continue };
                let c = &sol.coefficients;
                let mut pred = [0.0; 6];
                for (t, m) in row.iter().take(c.nrows()).enumerate() {
                    for (j, v) in pred.iter_mut().enumerate() {
                        *v += m * c[(t, j)];
                    }
                }
                out[i].per_fold[f].push(held_out_error(target, &pred));
            }
        }
    }
    failed.sort_unstable();
    failed.dedup();
    out.retain(|c| c.candidate.degree().is_some_and(|d| !failed.contains(&d)));
    (out, failed)
}

/// Spline candidates of one centre spacing: one set of normal equations
/// per fold, every smoothing from the same sums.
fn spline_errors(
    folds: &Folds,
    spacing_mm: f64,
    smoothings: &[f64],
    tail_degree: u32,
    normalisation: &Normalisation,
    cap: PowerCap,
) -> Vec<CandidateErrors> {
    let all = folds.all_points();
    let Some(scale) = SplineScale::from_points(&all) else {
        return vec![];
    };
    let Some(basis) = SplineBasis::new(&all, scale, spacing_mm, tail_degree, *normalisation) else {
        return vec![];
    };
    let basis = basis.with_tail_cap(cap);
    let systems: Vec<SplineSystem> = (0..folds.len())
        .map(|f| basis.system(&folds.points[f], &folds.targets[f]))
        .collect();
    let mut out: Vec<CandidateErrors> = smoothings
        .iter()
        .map(|&s| CandidateErrors {
            candidate: FieldFamily::Spline {
                centre_spacing_mm: spacing_mm,
                smoothing: s,
                tail_degree: basis.tail_degree,
            },
            per_fold: vec![vec![]; folds.len()],
            rank_deficient: false,
        })
        .collect();
    let mut failed = vec![false; smoothings.len()];
    let mut row = vec![];
    for f in 0..folds.len() {
        let others: Vec<&SplineSystem> = (0..systems.len())
            .filter(|&g| g != f)
            .map(|g| &systems[g])
            .collect();
        let Some(train) = SplineBasis::combine(&others) else {
            return vec![];
        };
        let coefs: Vec<Option<nalgebra::DMatrix<f64>>> =
            smoothings.iter().map(|&s| basis.solve(&train, s)).collect();
        for (i, c) in coefs.iter().enumerate() {
            failed[i] |= c.is_none();
        }
        for (p, target) in folds.points[f].iter().zip(&folds.targets[f]) {
            for (i, coef) in coefs.iter().enumerate() {
                let Some(coef) = coef else { continue };
                let mut pred = [0.0; 6];
                basis.predict_into(coef, *p, &mut row, &mut pred);
                out[i].per_fold[f].push(held_out_error(target, &pred));
            }
        }
    }
    out.into_iter()
        .zip(failed)
        .filter(|(_, bad)| !bad)
        .map(|(c, _)| c)
        .collect()
}

/// Mean held-out position error of a candidate over all its points.
fn mean_position_error(c: &CandidateErrors) -> f64 {
    let (sum, n) = c
        .per_fold
        .iter()
        .flatten()
        .fold((0.0, 0usize), |(s, n), (de, _)| (s + de, n + 1));
    if n == 0 { f64::INFINITY } else { sum / n as f64 }
}

/// Fit one candidate on a point set: the three columns `first_col..+3` of
/// `values` (`[e_p; q_e]` rows). Polynomials use `normalisation` (and leave
/// out the terms `cap` excludes); splines their own isotropic scale and
/// centres from the points.
pub fn fit_candidate(
    candidate: &FieldFamily,
    points_mm: &[[f64; 3]],
    values: &[[f64; 6]],
    first_col: usize,
    normalisation: &Normalisation,
    cap: PowerCap,
) -> Option<VectorField> {
    match *candidate {
        FieldFamily::Polynomial { degree } => {
            let sys = LeastSquares::new_capped(degree, cap, normalisation, points_mm, values);
            let sol = sys.solve(degree)?;
            Some(VectorField::from_solution(&sol, first_col, *normalisation))
        }
        FieldFamily::Spline {
            centre_spacing_mm,
            smoothing,
            tail_degree,
        } => {
            let scale = SplineScale::from_points(points_mm)?;
            let basis = SplineBasis::new(points_mm, scale, centre_spacing_mm, tail_degree, *normalisation)?
                .with_tail_cap(cap);
            let sys = basis.system(points_mm, values);
            let coef = basis.solve(&sys, smoothing)?;
            basis
                .field(&coef, first_col, smoothing, points_mm)
                .map(VectorField::Spline)
        }
    }
}

/// Cross-validated selection of the position and orientation candidates
/// (polynomials of every degree the folds support, then the splines),
/// chosen independently. `sweeps` holds one or two sets of pairs
/// (non-finite pairs removed by the caller); `normalisation` is shared by
/// all polynomial fits. Phases: folds and their scored masks, every
/// candidate's held-out errors, the CV table, the pick, the held-out points.
pub fn select(
    sweeps: &[&[Pair]],
    normalisation: &Normalisation,
    options: &SelectionOptions,
) -> Result<Selection, SelectionError> {
    let folds = Folds::of(sweeps, options.k_folds)?;
    let total = folds.total();
    let (scored, fallback_folds) = scored_masks(&folds, &options.held_out_region);
    let tried = candidate_errors(&folds, normalisation, options);
    let notes = selection_notes(&tried, fallback_folds, options.min_points_per_term);
    let sums: Vec<FoldSums> = tried.errors.iter().map(|c| fold_sums(c, &scored)).collect();
    let scheme = folds.scheme;
    let rows: Vec<CvRow> = tried
        .errors
        .iter()
        .zip(&sums)
        .map(|(c, s)| CvRow {
            candidate: c.candidate,
            position_mm: s.average_scored(scheme, |h| h.position_mm),
            orientation_deg: s.average_scored(scheme, |h| h.orientation_deg),
            all_position_mm: s.average_all(scheme, |h| h.position_mm),
            all_orientation_deg: s.average_all(scheme, |h| h.orientation_deg),
        })
        .collect();
    if rows.is_empty() {
        return Err(SelectionError::TooFewPoints(format!(
            "{total} points are not enough for any model"
        )));
    }
    let (pos, pos_why) = pick(&rows, options.tie_tolerance, "position", "mm", |r| r.position_mm);
    let (ori, ori_why) = pick(&rows, options.tie_tolerance, "orientation", "deg", |r| {
        r.orientation_deg
    });
    let (noise_mm, noise_deg) = pair_noise_rms(sweeps).unwrap_or((0.0, 0.0));
    let held_out = held_out_points(
        &folds,
        &tried.errors[pos],
        &scored,
        normalisation,
        options.power_cap,
    );
    let scored_points: usize = sums[pos].scored.iter().map(|h| h.points).sum();
    Ok(Selection {
        report: CvReport {
            scheme,
            chosen_position: rows[pos].candidate,
            chosen_orientation: rows[ori].candidate,
            reason: format!("{pos_why} {ori_why}"),
            estimated_accuracy_mm: noise_corrected(
                rows[pos].position_mm,
                sums[pos].average_scored(scheme, |h| h.position_sq),
                noise_mm,
            ),
            estimated_accuracy_deg: noise_corrected(
                rows[ori].orientation_deg,
                sums[ori].average_scored(scheme, |h| h.orientation_sq),
                noise_deg,
            ),
            eq18_position_mm: rows[pos].all_position_mm,
            eq18_orientation_deg: rows[ori].all_orientation_deg,
            noise_position_rms_mm: noise_mm,
            noise_orientation_rms_deg: noise_deg,
            held_out_inside_fraction: scored_points as f64 / total.max(1) as f64,
            rows,
        },
        held_out,
        skipped: tried.skipped,
        notes,
    })
}

/// Every candidate the folds support, with its held-out errors, and the
/// ones not tried.
struct TriedCandidates {
    errors: Vec<CandidateErrors>,
    skipped: Vec<FieldFamily>,
    /// Points in the smallest training fold.
    min_train: usize,
}

/// Held-out errors of the polynomials of every degree the smallest
/// training fold supports, then of the splines on the tail of the best
/// polynomial (by position CV), so heavy smoothing tends to it and light
/// smoothing adds what it misses.
fn candidate_errors(
    folds: &Folds,
    normalisation: &Normalisation,
    options: &SelectionOptions,
) -> TriedCandidates {
    let total = folds.total();
    let min_train = (0..folds.len())
        .map(|f| total - folds.points[f].len())
        .min()
        .unwrap_or(0);
    let enough = |terms: usize| min_train as f64 >= options.min_points_per_term * terms as f64;
    let max_degree = options.max_degree.min(MAX_DEGREE);
    let degrees: Vec<u32> = (0..=max_degree).filter(|&d| enough(n_terms(d))).collect();
    let mut skipped: Vec<FieldFamily> = (0..=max_degree)
        .filter(|d| !degrees.contains(d))
        .map(|degree| FieldFamily::Polynomial { degree })
        .collect();
    let (mut errors, failed) = polynomial_errors(folds, normalisation, &degrees, options.power_cap);
    skipped.extend(
        failed
            .into_iter()
            .map(|degree| FieldFamily::Polynomial { degree }),
    );
    let tail_degree = errors
        .iter()
        .map(|c| (c.candidate.degree().unwrap_or(0), mean_position_error(c)))
        .min_by(|a, b| a.1.total_cmp(&b.1))
        .map_or(1, |(d, _)| d.clamp(1, crate::core::spline::MAX_TAIL_DEGREE));
    let mut spacings = options.spline_spacings_mm.clone();
    spacings.sort_by(|a, b| b.total_cmp(a));
    let mut smoothings = options.spline_smoothings.clone();
    smoothings.sort_by(|a, b| b.total_cmp(a));
    for spacing in spacings {
        let centres = crate::core::spline::centres_of(&folds.all_points(), spacing).map_or(0, |c| c.len());
        if centres == 0 || !enough(centres + n_terms(tail_degree)) {
            continue;
        }
        errors.extend(spline_errors(
            folds,
            spacing,
            &smoothings,
            tail_degree,
            normalisation,
            options.power_cap,
        ));
    }
    TriedCandidates {
        errors,
        skipped,
        min_train,
    }
}

/// What the operator should know about the selection, in words.
fn selection_notes(tried: &TriedCandidates, fallback_folds: usize, min_points_per_term: f64) -> Vec<String> {
    let mut notes = vec![];
    if !tried.skipped.is_empty() {
        let names: Vec<String> = tried.skipped.iter().map(FieldFamily::label).collect();
        notes.push(format!(
            "not tried: {} (a training fold has fewer than {} points per term; {} points)",
            names.join(", "),
            min_points_per_term,
            tried.min_train
        ));
    }
    if fallback_folds > 0 {
        notes.push(format!(
            "{fallback_folds} cross-validation fold(s) had too few held-out points inside the region of \
             their training points and were scored on all of them (extrapolation included)"
        ));
    }
    for c in tried.errors.iter().filter(|c| c.rank_deficient) {
        notes.push(format!(
            "{}: the training points do not determine every term (too flat or too thin a sweep)",
            c.candidate.label()
        ));
    }
    notes
}

/// One candidate's held-out errors summed per fold: over every held-out
/// point, and over the scored (inside) ones.
struct FoldSums {
    all: Vec<HeldOut>,
    scored: Vec<HeldOut>,
}

fn fold_sums(c: &CandidateErrors, scored: &[Vec<bool>]) -> FoldSums {
    let mut all = vec![HeldOut::default(); c.per_fold.len()];
    let mut sc = vec![HeldOut::default(); c.per_fold.len()];
    for (f, errs) in c.per_fold.iter().enumerate() {
        for (i, (de, dq)) in errs.iter().enumerate() {
            all[f].add(*de, *dq);
            if scored.get(f).and_then(|m| m.get(i)).copied().unwrap_or(true) {
                sc[f].add(*de, *dq);
            }
        }
    }
    FoldSums { all, scored: sc }
}

impl FoldSums {
    fn average_scored(&self, scheme: CvScheme, value: impl Fn(&HeldOut) -> f64) -> f64 {
        cv_average(scheme, &self.scored, value)
    }

    fn average_all(&self, scheme: CvScheme, value: impl Fn(&HeldOut) -> f64) -> f64 {
        cv_average(scheme, &self.all, value)
    }
}

/// The CV error of per-fold sums: the mean of the folds' means for 2-fold
/// (the paper's (eps + eps') / 2), the pooled mean over every held-out
/// point for K-fold.
fn cv_average(scheme: CvScheme, folds: &[HeldOut], value: impl Fn(&HeldOut) -> f64) -> f64 {
    match scheme {
        CvScheme::TwoFold => {
            folds
                .iter()
                .map(|h| value(h) / h.points.max(1) as f64)
                .sum::<f64>()
                / folds.len() as f64
        }
        CvScheme::KFold { .. } => {
            folds.iter().map(value).sum::<f64>() / folds.iter().map(|h| h.points).sum::<usize>().max(1) as f64
        }
    }
}

/// The chosen position candidate's held-out points, each with its error,
/// whether CV scored it, and its distance to the nearest training point.
fn held_out_points(
    folds: &Folds,
    chosen: &CandidateErrors,
    scored: &[Vec<bool>],
    normalisation: &Normalisation,
    cap: PowerCap,
) -> Vec<HeldOutPoint> {
    let leverage = fold_leverages(folds, &chosen.candidate, normalisation, cap);
    (0..folds.len())
        .flat_map(|f| {
            let errs = &chosen.per_fold[f];
            let leverage = &leverage[f];
            let scored = &scored[f];
            let distances = crate::core::coverage::nearest_distances_mm(
                &folds.training_points(f),
                &folds.points[f],
                200.0,
            );
            folds.points[f]
                .iter()
                .zip(errs)
                .zip(distances)
                .enumerate()
                .map(move |(i, ((p, (de, _)), d))| HeldOutPoint {
                    measured_mm: *p,
                    error_mm: *de,
                    scored: scored.get(i).copied().unwrap_or(true),
                    distance_mm: d,
                    leverage: leverage.get(i).copied().filter(|v| v.is_finite()).unwrap_or(0.0),
                })
                .collect::<Vec<_>>()
        })
        .collect()
}

/// Per fold, the leverage of each held-out point under the fit of
/// `candidate` on the other folds ([`crate::core::variance`]); zeros where
/// the design or a fold's system fails.
fn fold_leverages(
    folds: &Folds,
    candidate: &FieldFamily,
    normalisation: &Normalisation,
    cap: PowerCap,
) -> Vec<Vec<f64>> {
    let zeros = || {
        (0..folds.len())
            .map(|f| vec![0.0; folds.points[f].len()])
            .collect()
    };
    let Some(design) = Design::new(candidate, &folds.all_points(), normalisation, cap) else {
        return zeros();
    };
    let rows: Vec<nalgebra::DMatrix<f64>> = folds.points.iter().map(|p| design.rows(p)).collect();
    let grams: Vec<nalgebra::DMatrix<f64>> = rows.iter().map(|r| r.tr_mul(r)).collect();
    let Some(all) = grams.iter().cloned().reduce(|a, b| a + b) else {
        return zeros();
    };
    rows.iter()
        .zip(&grams)
        .map(|(r, g)| match design.covariance(&(&all - g)) {
            Some(m) => leverages(r, &m),
            None => vec![0.0; r.nrows()],
        })
        .collect()
}

/// Held-out points of one candidate under spatial K-fold over every sweep
/// pooled: what the error map of a model fitted on all the sweeps is built
/// from. The 2-fold scheme judges a model fitted on one sweep only, which
/// between that sweep's parallel passes can be far worse than the final
/// model fitted on both crossed sweeps; it still picks the candidate.
pub fn pooled_held_out(
    sweeps: &[&[Pair]],
    candidate: &FieldFamily,
    normalisation: &Normalisation,
    options: &SelectionOptions,
) -> Result<Vec<HeldOutPoint>, SelectionError> {
    let pooled: Vec<Pair> = sweeps.iter().flat_map(|s| s.iter().copied()).collect();
    let folds = Folds::of(&[&pooled[..]], options.k_folds)?;
    let (scored, _) = scored_masks(&folds, &options.held_out_region);
    let errors = match *candidate {
        FieldFamily::Polynomial { degree } => {
            polynomial_errors(&folds, normalisation, &[degree], options.power_cap).0
        }
        FieldFamily::Spline {
            centre_spacing_mm,
            smoothing,
            tail_degree,
        } => spline_errors(
            &folds,
            centre_spacing_mm,
            &[smoothing],
            tail_degree,
            normalisation,
            options.power_cap,
        ),
    };
    let chosen = errors.first().ok_or_else(|| {
        SelectionError::TooFewPoints(format!(
            "{} cannot be fitted on every pooled fold",
            candidate.label()
        ))
    })?;
    Ok(held_out_points(
        &folds,
        chosen,
        &scored,
        normalisation,
        options.power_cap,
    ))
}

/// The simplest row within `tolerance` of the best score (rows are in
/// order of simplicity), and why, in words.
fn pick(
    rows: &[CvRow],
    tolerance: f64,
    what: &str,
    unit: &str,
    score: impl Fn(&CvRow) -> f64,
) -> (usize, String) {
    let (best_i, best) =
        rows.iter()
            .enumerate()
            .map(|(i, r)| (i, score(r)))
            .fold(
                (0, f64::INFINITY),
                |acc, (i, s)| if s < acc.1 { (i, s) } else { acc },
            );
    let limit = best * (1.0 + tolerance) + 1e-12;
    let chosen = rows.iter().position(|r| score(r) <= limit).unwrap_or(best_i);
    let why = if chosen == best_i {
        format!(
            "{what}: {} has the least cross-validated error ({:.3} {unit}).",
            rows[chosen].candidate.label(),
            best
        )
    } else {
        format!(
            "{what}: {} ({:.3} {unit}) is within {:.0}% of the least error ({}, {:.3} {unit}); the simpler \
             candidate wins such ties, as it is the safer one between and beyond the data.",
            rows[chosen].candidate.label(),
            score(&rows[chosen]),
            100.0 * tolerance,
            rows[best_i].candidate.label(),
            best
        )
    };
    (chosen, why)
}
