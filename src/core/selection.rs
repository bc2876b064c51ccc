//! Model selection by cross-validation (METHOD.md section 2.5): the paper's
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
    LeastSquares, Solution, measured_position, pair_targets, vector_rotation_angle_deg,
};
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

/// Cross-validated error of one candidate degree.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct CvRow {
    pub degree: u32,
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
pub struct CvReport {
    pub scheme: CvScheme,
    pub rows: Vec<CvRow>,
    pub chosen_position_degree: u32,
    pub chosen_orientation_degree: u32,
    /// Estimated accuracy of the chosen position degree (mm): eq. 18 with
    /// the held-out points' own measurement noise taken out, i.e. the error
    /// of the corrected position of a static (noise-averaged) reading,
    /// which is what the paper's "true error" measures. See
    /// [`noise_corrected`].
    pub estimated_accuracy_mm: f64,
    /// Same for orientation (deg).
    pub estimated_accuracy_deg: f64,
    /// Eq. 18 as the paper defines it, `(eps + eps')/2` over every
    /// held-out point, of the chosen position degree, noise included (mm).
    #[serde(default)]
    pub eq18_position_mm: f64,
    /// Same for orientation (deg).
    #[serde(default)]
    pub eq18_orientation_deg: f64,
    /// RMS white measurement noise of one hybrid pair's position error
    /// (3-D, mm), from second differences along each sweep.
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

/// Serde default of a fraction that is 1 unless stated (older files).
pub fn one() -> f64 {
    1.0
}

/// White measurement noise of the pairs' errors, from second differences
/// `e[i-1] - 2 e[i] + e[i+1]` along each sweep in time (their variance is
/// 6 sigma^2 per component for white noise, while the smooth distortion and
/// linear trends cancel). Returns (position mm, orientation deg) RMS over
/// the three components, or None with too few consecutive triplets.
pub fn pair_noise_rms(sweeps: &[&[Pair]]) -> Option<(f64, f64)> {
    const MAX_SPAN_S: f64 = 0.2;
    let (mut sp, mut sq, mut n) = (0.0, 0.0, 0usize);
    for sweep in sweeps {
        for w in sweep.windows(3) {
            if !(w[2].t_s - w[0].t_s <= MAX_SPAN_S && w[2].t_s > w[0].t_s) {
                continue;
            }
            let [a, b, c] = [pair_targets(&w[0]), pair_targets(&w[1]), pair_targets(&w[2])];
            let d2: [f64; 6] = std::array::from_fn(|k| a[k] - 2.0 * b[k] + c[k]);
            if d2.iter().any(|v| !v.is_finite()) {
                continue;
            }
            sp += d2[..3].iter().map(|v| v * v).sum::<f64>();
            sq += d2[3..].iter().map(|v| v * v).sum::<f64>();
            n += 1;
        }
    }
    if n < 10 {
        return None;
    }
    // quaternion vector part -> angle: theta ~ 2 |v| (rad)
    let rad_to_deg = 2.0 * 180.0 / std::f64::consts::PI;
    Some((
        (sp / (6.0 * n as f64)).sqrt(),
        (sq / (6.0 * n as f64)).sqrt() * rad_to_deg,
    ))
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
}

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
            tie_tolerance: 0.02,
            held_out_region: None,
        }
    }
}

/// The outcome of [`select`]: the CV table and the reduced least-squares
/// systems of the folds, whose combination gives the final fit on all the
/// data without touching the rows again.
#[derive(Debug, Clone)]
pub struct Selection {
    pub report: CvReport,
    pub folds: Vec<LeastSquares>,
    /// Candidate degrees not tried because a training fold had fewer than
    /// `min_points_per_term` points per basis term (or could not be solved).
    pub skipped_degrees: Vec<u32>,
    /// Plain-language remarks (skipped degrees, under-determined fits).
    pub notes: Vec<String>,
}

impl Selection {
    /// The system of all points (union of the folds).
    pub fn all(&self) -> Option<LeastSquares> {
        let parts: Vec<&LeastSquares> = self.folds.iter().collect();
        LeastSquares::combine(&parts)
    }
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
    let (lo, hi) = bbox(points_mm);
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

fn bbox(points: &[[f64; 3]]) -> ([f64; 3], [f64; 3]) {
    let mut lo = [f64::INFINITY; 3];
    let mut hi = [f64::NEG_INFINITY; 3];
    for p in points.iter().filter(|p| p.iter().all(|v| v.is_finite())) {
        for a in 0..3 {
            lo[a] = lo[a].min(p[a]);
            hi[a] = hi[a].max(p[a]);
        }
    }
    if lo[0] > hi[0] {
        return ([0.0; 3], [0.0; 3]);
    }
    (lo, hi)
}

/// Held-out errors of one fold for one degree: sums over its points.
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

/// Cross-validated selection of the position and orientation degrees.
/// `sweeps` holds one or two sets of pairs (non-finite pairs must have been
/// removed by the caller); `normalisation` is shared by all fits.
pub fn select(
    sweeps: &[&[Pair]],
    normalisation: &Normalisation,
    options: &SelectionOptions,
) -> Result<Selection, SelectionError> {
    let max_degree = options.max_degree.min(MAX_DEGREE);
    // fold membership: per sweep for two sweeps, spatial blocks for one
    let (fold_pairs, scheme): (Vec<Vec<Pair>>, CvScheme) = match sweeps {
        [one] => {
            let pts: Vec<[f64; 3]> = one.iter().map(measured_position).collect();
            let (folds, k) = spatial_folds(&pts, options.k_folds);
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
    let systems: Vec<LeastSquares> = fold_pairs
        .iter()
        .map(|f| {
            let pts: Vec<[f64; 3]> = f.iter().map(measured_position).collect();
            let vals: Vec<[f64; 6]> = f.iter().map(pair_targets).collect();
            LeastSquares::new(max_degree, normalisation, &pts, &vals)
        })
        .collect();
    let min_train = (0..fold_pairs.len())
        .map(|f| total - fold_pairs[f].len())
        .min()
        .unwrap_or(0);
    let candidates: Vec<u32> = (0..=max_degree)
        .filter(|&d| min_train as f64 >= options.min_points_per_term * n_terms(d) as f64)
        .collect();
    let mut skipped: Vec<u32> = (0..=max_degree).filter(|d| !candidates.contains(d)).collect();
    let mut notes = vec![];
    // held[f][d]: held-out error sums of fold f with the model of degree d
    // (every held-out point, the scored ones)
    let mut held =
        vec![vec![(HeldOut::default(), HeldOut::default()); max_degree as usize + 1]; fold_pairs.len()];
    let mut fallback_folds = 0;
    let mut failed = vec![false; max_degree as usize + 1];
    let mut rank_deficient = vec![false; max_degree as usize + 1];
    let mut row = vec![0.0; n_terms(max_degree)];
    for f in 0..fold_pairs.len() {
        let others: Vec<&LeastSquares> = (0..systems.len())
            .filter(|&g| g != f)
            .map(|g| &systems[g])
            .collect();
        let Some(train) = LeastSquares::combine(&others) else {
            continue;
        };
        let sols: Vec<Option<Solution>> = (0..=max_degree)
            .map(|d| {
                if candidates.contains(&d) {
                    train.solve(d)
                } else {
                    None
                }
            })
            .collect();
        for &d in &candidates {
            match &sols[d as usize] {
                None => failed[d as usize] = true,
                Some(s) => rank_deficient[d as usize] |= s.rank_deficient,
            }
        }
        let scored: Vec<bool> = match &options.held_out_region {
            None => vec![true; fold_pairs[f].len()],
            Some((volume, region_options)) => {
                let train_pts: Vec<[f64; 3]> = (0..fold_pairs.len())
                    .filter(|&g| g != f)
                    .flat_map(|g| fold_pairs[g].iter().map(measured_position))
                    .collect();
                let region = SampledRegion::occupancy_of(&train_pts, *volume, region_options);
                let inside: Vec<bool> = fold_pairs[f]
                    .iter()
                    .map(|p| region.inside(measured_position(p)))
                    .collect();
                let n_in = inside.iter().filter(|v| **v).count();
                if n_in < MIN_INSIDE_POINTS || (n_in as f64) < MIN_INSIDE_FRACTION * inside.len() as f64 {
                    fallback_folds += 1;
                    vec![true; inside.len()]
                } else {
                    inside
                }
            }
        };
        for (pair, &is_scored) in fold_pairs[f].iter().zip(&scored) {
            let u = normalisation.apply(measured_position(pair));
            basis::eval_into(u, max_degree, &mut row);
            let target = pair_targets(pair);
            for (d, sol) in sols.iter().enumerate() {
                let Some(sol) = sol else { continue };
                let c = &sol.coefficients;
                let mut pred = [0.0; 6];
                for (t, m) in row.iter().take(c.nrows()).enumerate() {
                    for (j, p) in pred.iter_mut().enumerate() {
                        *p += m * c[(t, j)];
                    }
                }
                let de: f64 = (0..3).map(|a| (target[a] - pred[a]).powi(2)).sum::<f64>().sqrt();
                let dq =
                    vector_rotation_angle_deg([target[3], target[4], target[5]], [pred[3], pred[4], pred[5]]);
                let (all, sc) = &mut held[f][d];
                all.add(de, dq);
                if is_scored {
                    sc.add(de, dq);
                }
            }
        }
    }
    let mut rows = vec![];
    let mut mean_squares = vec![];
    for &d in &candidates {
        if failed[d as usize] {
            skipped.push(d);
            continue;
        }
        let average = |scored: bool, value: &dyn Fn(&HeldOut) -> f64| -> f64 {
            let hs: Vec<HeldOut> = held
                .iter()
                .map(|h| if scored { h[d as usize].1 } else { h[d as usize].0 })
                .collect();
            match scheme {
                // (eps + eps') / 2
                CvScheme::TwoFold => {
                    hs.iter().map(|h| value(h) / h.points.max(1) as f64).sum::<f64>() / hs.len() as f64
                }
                // pooled mean over every held-out point
                CvScheme::KFold { .. } => {
                    hs.iter().map(value).sum::<f64>()
                        / hs.iter().map(|h| h.points).sum::<usize>().max(1) as f64
                }
            }
        };
        let position_mm = average(true, &|h| h.position_mm);
        let orientation_deg = average(true, &|h| h.orientation_deg);
        mean_squares.push((
            average(true, &|h| h.position_sq),
            average(true, &|h| h.orientation_sq),
        ));
        if rank_deficient[d as usize] {
            notes.push(format!(
                "degree {d}: the training points do not determine every term (too flat or too thin a sweep)"
            ));
        }
        rows.push(CvRow {
            degree: d,
            position_mm,
            orientation_deg,
            all_position_mm: average(false, &|h| h.position_mm),
            all_orientation_deg: average(false, &|h| h.orientation_deg),
        });
    }
    skipped.sort_unstable();
    skipped.dedup();
    if !skipped.is_empty() {
        notes.push(format!(
            "degrees {skipped:?} not tried: a training fold has fewer than {} points per term ({min_train} points)",
            options.min_points_per_term
        ));
    }
    if fallback_folds > 0 {
        notes.push(format!(
            "{fallback_folds} cross-validation fold(s) had too few held-out points inside the region of \
             their training points and were scored on all of them (extrapolation included)"
        ));
    }
    if rows.is_empty() {
        return Err(SelectionError::TooFewPoints(format!(
            "{total} points are not enough for any model degree"
        )));
    }
    let pick = |score: &dyn Fn(&CvRow) -> f64| -> CvRow {
        let best = rows.iter().map(score).fold(f64::INFINITY, f64::min);
        let limit = best * (1.0 + options.tie_tolerance) + 1e-12;
        *rows.iter().find(|r| score(r) <= limit).unwrap_or(&rows[0])
    };
    let pos = pick(&|r: &CvRow| r.position_mm);
    let ori = pick(&|r: &CvRow| r.orientation_deg);
    let ms_of = |degree: u32| -> (f64, f64) {
        rows.iter()
            .position(|r| r.degree == degree)
            .and_then(|i| mean_squares.get(i).copied())
            .unwrap_or((f64::NAN, f64::NAN))
    };
    let (noise_mm, noise_deg) = pair_noise_rms(sweeps).unwrap_or((0.0, 0.0));
    let scored_points: usize = held.iter().map(|h| h[pos.degree as usize].1.points).sum();
    let held_out_inside_fraction = scored_points as f64 / total.max(1) as f64;
    Ok(Selection {
        report: CvReport {
            scheme,
            chosen_position_degree: pos.degree,
            chosen_orientation_degree: ori.degree,
            estimated_accuracy_mm: noise_corrected(pos.position_mm, ms_of(pos.degree).0, noise_mm),
            estimated_accuracy_deg: noise_corrected(ori.orientation_deg, ms_of(ori.degree).1, noise_deg),
            eq18_position_mm: pos.all_position_mm,
            eq18_orientation_deg: ori.all_orientation_deg,
            noise_position_rms_mm: noise_mm,
            noise_orientation_rms_deg: noise_deg,
            held_out_inside_fraction,
            rows,
        },
        folds: systems,
        skipped_degrees: skipped,
        notes,
    })
}
