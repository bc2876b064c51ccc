//! What one candidate lag costs: the profile cost of the coarse grid, and
//! one pass of the instrumented estimating equations (the Newton step and
//! the lag's variance). Both project the residuals off the per-block
//! distortion model through block sums, so a pass is one sweep over the
//! samples plus one small solve per block.

use super::problem::Problem;
use super::{MIN_POINTS, median, quantile};
use crate::core::clock::ClockCorrection;
use nalgebra::{Cholesky, DMatrix, DMatrixViewMut, Dyn, Matrix2, Vector2, Vector3};

/// Most 3-vector columns of a pass's block sums (displacement, two
/// instruments, two slopes).
const MAX_COLUMNS: usize = 5;
/// Most solved 3-vector columns (displacement, two instruments).
const MAX_SOLVED: usize = 3;

/// Reusable buffers (no allocation in the search loops but the small
/// per-block factorisations).
pub(super) struct Scratch {
    /// The problem's Gram matrices, downdated by the samples without optical data.
    gram: Vec<f64>,
    /// Per block, `X^T q` for every 3-vector column `q` (row-major, terms x numbers).
    block_sums: Vec<f64>,
    /// Per block, `G^-1 X^T q` for the solved columns.
    block_coefficients: Vec<f64>,
    /// Grid only: per block, the sum of squared displacements.
    displacement_ss: Vec<f64>,
    /// Per block, the samples with optical data.
    points: Vec<usize>,
    /// Grid only: per block, the sum and the sum of squares of the measured positions.
    measured_sum_mm: Vec<Vector3<f64>>,
    measured_ss_mm2: Vec<f64>,
    /// Per block, whether its model could be fitted in this pass.
    block_used: Vec<bool>,
    /// Per sample: optical data found, displacement `m - o(tau)`, optical
    /// slope `o'(tau)` and instrument (wide velocity).
    has_optical: Vec<bool>,
    displacement_mm: Vec<Vector3<f64>>,
    slope_mm_s: Vec<Vector3<f64>>,
    instrument_mm_s: Vec<Vector3<f64>>,
    /// Per cluster, the sum of `z~_u . r` (the score of each unknown).
    cluster_scores: Vec<[f64; 2]>,
    speed_mm_s: Vec<f64>,
    offset_mm: Vec<f64>,
}

impl Scratch {
    pub(super) fn new(problem: &Problem) -> Self {
        let n = problem.t_s.len();
        let (blocks, k) = (problem.blocks, problem.terms);
        Scratch {
            gram: vec![0.0; blocks * k * k],
            block_sums: vec![0.0; blocks * k * 3 * MAX_COLUMNS],
            block_coefficients: vec![0.0; blocks * k * 3 * MAX_SOLVED],
            displacement_ss: vec![0.0; blocks],
            points: vec![0; blocks],
            measured_sum_mm: vec![Vector3::zeros(); blocks],
            measured_ss_mm2: vec![0.0; blocks],
            block_used: vec![false; blocks],
            has_optical: vec![false; n],
            displacement_mm: vec![Vector3::zeros(); n],
            slope_mm_s: vec![Vector3::zeros(); n],
            instrument_mm_s: vec![Vector3::zeros(); n],
            cluster_scores: vec![[0.0; 2]; problem.clusters],
            speed_mm_s: Vec::with_capacity(n),
            offset_mm: Vec::with_capacity(n),
        }
    }
}

/// The profile cost of one lag (see [`Problem::grid_cost`]).
#[derive(Debug, Clone, Copy)]
pub(super) struct GridCost {
    /// Mean squared residual per coordinate after the distortion model (mm²).
    pub(super) mean_square_mm2: f64,
    /// Samples with optical data.
    pub(super) points: usize,
    /// Fitted position-dependent motion over measured motion.
    pub(super) gain: f64,
}

/// The lag (and drift) and their statistics at a fitted point.
#[derive(Debug, Clone, Copy)]
pub(super) struct Fit {
    pub(super) latency_s: f64,
    pub(super) drift_ppm: f64,
    /// Variances of (lag s², drift ppm²) from the curvature and from the clusters.
    pub(super) var_naive: [f64; 2],
    pub(super) var_sandwich: [f64; 2],
    /// Residual variance per coordinate (mm²).
    pub(super) sigma2_mm2: f64,
    pub(super) points: usize,
    pub(super) speed_mm_s: f64,
    /// 90th percentile of the fitted distortion offsets (mm).
    pub(super) offset_p90_mm: f64,
}

impl Fit {
    pub(super) fn sigma_s(&self) -> f64 {
        self.var_naive[0].max(self.var_sandwich[0]).max(0.0).sqrt()
    }
    pub(super) fn drift_sigma_ppm(&self) -> f64 {
        self.var_naive[1].max(self.var_sandwich[1]).max(0.0).sqrt()
    }
}

/// Column layout of the block sums of one pass: the displacement, then
/// one instrument and one slope per unknown (lag; lag and drift), each a
/// 3-vector. The displacement and the instruments are solved for.
#[derive(Debug, Clone, Copy)]
struct Columns {
    unknowns: usize,
}

impl Columns {
    const DISPLACEMENT: usize = 0;
    fn instrument(self, u: usize) -> usize {
        1 + u
    }
    fn slope(self, u: usize) -> usize {
        1 + self.unknowns + u
    }
    fn count(self) -> usize {
        1 + 2 * self.unknowns
    }
    /// Numbers per basis term in the block sums.
    fn numbers(self) -> usize {
        3 * self.count()
    }
    /// Numbers per basis term of the solved columns.
    fn solved(self) -> usize {
        3 * (1 + self.unknowns)
    }
}

/// The estimating equations of one pass before the distortion model is
/// projected out, then after.
#[derive(Debug, Clone, Copy)]
struct Equations {
    /// `sum z~_u . r`: the estimating equations' values.
    value: Vector2<f64>,
    /// `sum z~_u . j~_v`: their derivative in the unknowns.
    jacobian: Matrix2<f64>,
    /// `sum z~_u . z~_v`: the instruments' Gram matrix.
    instrument_gram: Matrix2<f64>,
    /// `sum r . r`: the residual sum of squares.
    residual_ss: f64,
}

/// The projected equations, and how many blocks and samples they use.
struct Projected {
    equations: Equations,
    blocks_used: usize,
    points: usize,
}

impl Problem {
    pub(super) fn scratch(&self) -> Scratch {
        Scratch::new(self)
    }

    fn clock(&self, latency_s: f64, drift_ppm: f64) -> ClockCorrection {
        ClockCorrection {
            latency_s,
            drift_ppm,
            t_ref_s: self.t_ref_s,
        }
    }

    /// Take sample `i` out of its block's Gram matrix in `gram`.
    fn downdate(&self, gram: &mut [f64], i: usize) {
        let k = self.terms;
        let row = self.row(i);
        let g = &mut gram[self.block[i] * k * k..(self.block[i] + 1) * k * k];
        for j in 0..k {
            for l in 0..=j {
                g[j * k + l] -= row[j] * row[l];
            }
        }
    }

    /// Cholesky factor of block `b`'s Gram matrix in `gram` plus the ridge.
    fn factor(&self, gram: &[f64], b: usize) -> Option<Cholesky<f64, Dyn>> {
        let k = self.terms;
        let g = &gram[b * k * k..(b + 1) * k * k];
        let lower = DMatrix::from_fn(k, k, |i, j| match i.cmp(&j) {
            std::cmp::Ordering::Less => 0.0,
            std::cmp::Ordering::Equal => g[i * k + j] + self.ridge[i],
            std::cmp::Ordering::Greater => g[i * k + j],
        });
        Cholesky::new(lower).filter(|c| c.l_dirty().diagonal().iter().all(|d| d.is_finite()))
    }

    /// Profile cost of one lag on the coarse grid: mean squared residual
    /// per coordinate after the distortion model, the number of points
    /// with optical data, and the distortion model's gain (fitted
    /// position-dependent motion over measured motion).
    pub(super) fn grid_cost(&self, latency_s: f64, drift_ppm: f64, sc: &mut Scratch) -> Option<GridCost> {
        self.accumulate_displacements(&self.clock(latency_s, drift_ppm), sc);
        let k = self.terms;
        let (mut residual_ss, mut points, mut fitted_motion, mut measured_motion) = (0.0, 0usize, 0.0, 0.0);
        let mut coefficients = vec![0.0; k * 3];
        for b in 0..self.blocks {
            let n = sc.points[b];
            let Some(chol) = (n >= 2 * k).then(|| self.factor(&sc.gram, b)).flatten() else {
                continue;
            };
            let sums = &sc.block_sums[b * k * 3..(b + 1) * k * 3];
            coefficients.copy_from_slice(sums);
            solve_in_place(&chol, &mut coefficients, 3);
            let fitted_ss: f64 = (0..k * 3).map(|j| sums[j] * coefficients[j]).sum();
            residual_ss += (sc.displacement_ss[b] - fitted_ss).max(0.0);
            points += n;
            fitted_motion += self.fitted_motion(&sc.gram[b * k * k..(b + 1) * k * k], &coefficients, n);
            let sum = sc.measured_sum_mm[b];
            measured_motion += sc.measured_ss_mm2[b] - sum.dot(&sum) / n as f64;
        }
        (points > 0).then(|| GridCost {
            mean_square_mm2: residual_ss / (3 * points) as f64,
            points,
            gain: if measured_motion > 0.0 {
                fitted_motion / measured_motion
            } else {
                f64::INFINITY
            },
        })
    }

    /// The block sums of the grid cost: `X^T a` with the displacements
    /// `a = m - o(tau)`, their squares and the measured positions' moments;
    /// samples without optical data are downdated out of the Gram matrices.
    fn accumulate_displacements(&self, clock: &ClockCorrection, sc: &mut Scratch) {
        let k = self.terms;
        sc.gram.copy_from_slice(&self.gram);
        sc.block_sums[..self.blocks * k * 3].fill(0.0);
        sc.displacement_ss.fill(0.0);
        sc.points.fill(0);
        sc.measured_sum_mm.fill(Vector3::zeros());
        sc.measured_ss_mm2.fill(0.0);
        for i in 0..self.t_s.len() {
            let tau_s = clock.magnetic_to_optical_s(self.t_s[i]);
            let Some(optical) = self.tracks[self.recording[i]].at(tau_s, false) else {
                self.downdate(&mut sc.gram, i);
                continue;
            };
            let b = self.block[i];
            let m = self.measured_mm[i];
            let a = m - optical.position_mm;
            let sums = &mut sc.block_sums[b * k * 3..(b + 1) * k * 3];
            for (j, xj) in self.row(i).iter().enumerate() {
                for ax in 0..3 {
                    sums[j * 3 + ax] += xj * a[ax];
                }
            }
            sc.displacement_ss[b] += a.dot(&a);
            sc.points[b] += 1;
            sc.measured_sum_mm[b] += m;
            sc.measured_ss_mm2[b] += m.dot(&m);
        }
    }

    /// Variance (times n) of the non-constant part of a block's fitted
    /// distortion, summed over the coordinates, from its Gram matrix.
    fn fitted_motion(&self, gram: &[f64], coefficients: &[f64], n: usize) -> f64 {
        let k = self.terms;
        let g = |j: usize, l: usize| if j >= l { gram[j * k + l] } else { gram[l * k + j] };
        let mut total = 0.0;
        for ax in 0..3 {
            let mut quadratic = 0.0;
            let mut linear = 0.0;
            for j in 1..k {
                let cj = coefficients[j * 3 + ax];
                linear += g(j, 0) * cj;
                for l in 1..k {
                    quadratic += cj * g(j, l) * coefficients[l * 3 + ax];
                }
            }
            total += quadratic - linear * linear / n as f64;
        }
        total
    }

    /// One pass of the estimating equations at `(latency_s, drift_ppm)`:
    /// the Newton step, and with `stats` the statistics. `unknowns` = 1
    /// (lag) or 2 (lag, drift).
    ///
    /// The residuals are `r = P (m - o(tau))` with `P` the projection off
    /// the distortion model; the equations are `sum z~ . r = 0` with the
    /// instrument `z` the optical velocity from the samples outside the
    /// interpolation bracket (and `z w` for the drift). Sums of projected
    /// products come from block sums: `z~ . y = z . y - (X^T z)^T G^-1 (X^T y)`.
    pub(super) fn iv_pass(
        &self,
        latency_s: f64,
        drift_ppm: f64,
        unknowns: usize,
        stats: bool,
        sc: &mut Scratch,
    ) -> Option<([f64; 2], Option<Fit>)> {
        let columns = Columns { unknowns };
        let clock = self.clock(latency_s, drift_ppm);
        let raw = self.accumulate_equations(&clock, columns, sc);
        let projected = self.project_out_distortion(raw, columns, sc);
        // k basis functions per block for each of the three coordinates
        let dof = (3 * projected.points) as f64 - (3 * self.terms * projected.blocks_used + unknowns) as f64;
        if projected.points < MIN_POINTS || dof < 1.0 {
            return None;
        }
        let e = projected.equations;
        let inverse = leading_inverse(&e.jacobian, unknowns)?;
        let step = -(inverse * e.value);
        if !stats {
            return Some((step.into(), None));
        }
        let fit = self.statistics(&clock, columns, &e, &inverse, dof, sc);
        Some((step.into(), Some(fit)))
    }

    /// Instrumented optical data at sample `i`: position, slope and the
    /// wide velocity, where the cubic interpolant and the instrument exist.
    fn instrumented(
        &self,
        i: usize,
        clock: &ClockCorrection,
    ) -> Option<(Vector3<f64>, Vector3<f64>, Vector3<f64>)> {
        let track = &self.tracks[self.recording[i]];
        let point = track
            .at(clock.magnetic_to_optical_s(self.t_s[i]), true)
            .filter(|p| p.cubic)?;
        let instrument = track.wide_velocity(point.segment)?;
        Some((point.position_mm, point.velocity_mm_s, instrument))
    }

    /// Drift weight of sample `i`: the derivative of its optical time in
    /// the drift (per ppm, negated).
    fn drift_weight(&self, i: usize) -> f64 {
        1e-6 * (self.t_s[i] - self.t_ref_s)
    }

    /// The raw (unprojected) equations and the block sums `X^T q` of every
    /// column; samples without instrumented optical data are downdated out
    /// of the Gram matrices.
    fn accumulate_equations(&self, clock: &ClockCorrection, columns: Columns, sc: &mut Scratch) -> Equations {
        let k = self.terms;
        let (count, numbers, p) = (columns.count(), columns.numbers(), columns.unknowns);
        sc.gram.copy_from_slice(&self.gram);
        sc.block_sums[..self.blocks * k * numbers].fill(0.0);
        sc.points.fill(0);
        // z_u . q for q in (a, z_0, z_1, j_0, j_1)
        let mut instrument_dot = [[0.0; MAX_COLUMNS]; 2];
        let mut displacement_ss = 0.0;
        for i in 0..self.t_s.len() {
            let hit = self.instrumented(i, clock);
            sc.has_optical[i] = hit.is_some();
            let Some((position, slope, instrument)) = hit else {
                self.downdate(&mut sc.gram, i);
                continue;
            };
            let a = self.measured_mm[i] - position;
            sc.displacement_mm[i] = a;
            sc.slope_mm_s[i] = slope;
            sc.instrument_mm_s[i] = instrument;
            let w = self.drift_weight(i);
            let mut q = [Vector3::zeros(); MAX_COLUMNS];
            q[Columns::DISPLACEMENT] = a;
            q[columns.instrument(0)] = instrument;
            q[columns.slope(0)] = slope;
            if p == 2 {
                q[columns.instrument(1)] = instrument * w;
                q[columns.slope(1)] = slope * w;
            }
            for u in 0..p {
                let zu = q[columns.instrument(u)];
                for (c, qc) in q[..count].iter().enumerate() {
                    instrument_dot[u][c] += zu.dot(qc);
                }
            }
            displacement_ss += a.dot(&a);
            let b = self.block[i];
            sc.points[b] += 1;
            let sums = &mut sc.block_sums[b * k * numbers..(b + 1) * k * numbers];
            for (j, xj) in self.row(i).iter().enumerate() {
                let row = &mut sums[j * numbers..(j + 1) * numbers];
                for (c, qc) in q[..count].iter().enumerate() {
                    row[c * 3] += xj * qc[0];
                    row[c * 3 + 1] += xj * qc[1];
                    row[c * 3 + 2] += xj * qc[2];
                }
            }
        }
        let mut e = Equations {
            value: Vector2::zeros(),
            jacobian: Matrix2::zeros(),
            instrument_gram: Matrix2::zeros(),
            residual_ss: displacement_ss,
        };
        for (u, dots) in instrument_dot.iter().enumerate().take(p) {
            e.value[u] = dots[Columns::DISPLACEMENT];
            for v in 0..p {
                e.instrument_gram[(u, v)] = dots[columns.instrument(v)];
                e.jacobian[(u, v)] = dots[columns.slope(v)];
            }
        }
        e
    }

    /// Subtract each block's distortion fit from the raw sums:
    /// `z~ . y = z . y - (X^T z)^T G^-1 (X^T y)`. Blocks with too few
    /// samples (or a singular Gram matrix) are left out, and their
    /// coefficients kept in the scratch for [`Problem::statistics`].
    fn project_out_distortion(&self, raw: Equations, columns: Columns, sc: &mut Scratch) -> Projected {
        let k = self.terms;
        let (numbers, solved, p) = (columns.numbers(), columns.solved(), columns.unknowns);
        let mut e = raw;
        let mut blocks_used = 0;
        let mut points = 0;
        for b in 0..self.blocks {
            let chol = (sc.points[b] >= 2 * k)
                .then(|| self.factor(&sc.gram, b))
                .flatten();
            sc.block_used[b] = chol.is_some();
            let Some(chol) = chol else { continue };
            blocks_used += 1;
            points += sc.points[b];
            let sums = &sc.block_sums[b * k * numbers..(b + 1) * k * numbers];
            let coefficients = &mut sc.block_coefficients[b * k * 3 * MAX_SOLVED..][..k * solved];
            for j in 0..k {
                coefficients[j * solved..(j + 1) * solved]
                    .copy_from_slice(&sums[j * numbers..j * numbers + solved]);
            }
            solve_in_place(&chol, coefficients, solved);
            let coefficients = &*coefficients;
            // contract G^-1 X^T y (solved column `sol`) with X^T y' (column `col`)
            let contract = |sol: usize, col: usize| -> f64 {
                (0..k)
                    .map(|j| {
                        (0..3)
                            .map(|ax| {
                                coefficients[j * solved + sol * 3 + ax] * sums[j * numbers + col * 3 + ax]
                            })
                            .sum::<f64>()
                    })
                    .sum()
            };
            e.residual_ss -= contract(Columns::DISPLACEMENT, Columns::DISPLACEMENT);
            for u in 0..p {
                let zu = columns.instrument(u);
                e.value[u] -= contract(zu, Columns::DISPLACEMENT);
                for v in 0..p {
                    e.instrument_gram[(u, v)] -= contract(zu, columns.instrument(v));
                    e.jacobian[(u, v)] -= contract(zu, columns.slope(v));
                }
            }
        }
        Projected {
            equations: e,
            blocks_used,
            points,
        }
    }

    /// The fit's statistics at the converged point: residual variance,
    /// the lag's (and drift's) variance from the curvature and from the
    /// cluster sums of the projected scores (sandwich), the median speed
    /// and the fitted distortion offsets, at the lag and drift of `clock`.
    fn statistics(
        &self,
        clock: &ClockCorrection,
        columns: Columns,
        e: &Equations,
        inverse: &Matrix2<f64>,
        dof: f64,
        sc: &mut Scratch,
    ) -> Fit {
        let k = self.terms;
        let (solved, p) = (columns.solved(), columns.unknowns);
        sc.cluster_scores.fill([0.0; 2]);
        sc.speed_mm_s.clear();
        sc.offset_mm.clear();
        let mut points = 0;
        for i in 0..self.t_s.len() {
            let b = self.block[i];
            if !sc.has_optical[i] || !sc.block_used[b] {
                continue;
            }
            points += 1;
            let coefficients = &sc.block_coefficients[b * k * 3 * MAX_SOLVED..][..k * solved];
            // the fitted distortion and instruments at this sample
            let mut fitted = [0.0; 3 * MAX_SOLVED];
            for (j, xj) in self.row(i).iter().enumerate() {
                for c in 0..solved {
                    fitted[c] += xj * coefficients[j * solved + c];
                }
            }
            let column = |c: usize| Vector3::new(fitted[3 * c], fitted[3 * c + 1], fitted[3 * c + 2]);
            let offset = column(Columns::DISPLACEMENT);
            let r = sc.displacement_mm[i] - offset;
            let z0 = sc.instrument_mm_s[i] - column(columns.instrument(0));
            let z1 = if p == 2 {
                sc.instrument_mm_s[i] * self.drift_weight(i) - column(columns.instrument(1))
            } else {
                Vector3::zeros()
            };
            let score = &mut sc.cluster_scores[self.cluster[i]];
            score[0] += z0.dot(&r);
            score[1] += z1.dot(&r);
            sc.speed_mm_s.push(sc.slope_mm_s[i].norm());
            sc.offset_mm.push(offset.norm());
        }
        let sigma2_mm2 = e.residual_ss.max(0.0) / dof;
        let mut meat = Matrix2::zeros();
        for s in &sc.cluster_scores {
            for u in 0..p {
                for v in 0..p {
                    meat[(u, v)] += s[u] * s[v];
                }
            }
        }
        let used_clusters = sc.cluster_scores.iter().filter(|s| s[0] != 0.0).count();
        let small_sample = if used_clusters > 1 {
            used_clusters as f64 / (used_clusters - 1) as f64
        } else {
            f64::INFINITY
        };
        // diagonal of inverse * middle * inverse^T, times `factor`
        let sandwich = |middle: &Matrix2<f64>, factor: f64| -> [f64; 2] {
            let v = inverse * middle * inverse.transpose();
            std::array::from_fn(|u| if u < p { v[(u, u)] * factor } else { 0.0 })
        };
        Fit {
            latency_s: clock.latency_s,
            drift_ppm: clock.drift_ppm,
            var_naive: sandwich(&e.instrument_gram, sigma2_mm2),
            var_sandwich: sandwich(&meat, small_sample),
            sigma2_mm2,
            points,
            speed_mm_s: median(&mut sc.speed_mm_s),
            offset_p90_mm: quantile(&mut sc.offset_mm, 0.9),
        }
    }
}

/// Solve `L L^T X = B` in place for the row-major `terms x columns` block `rhs`.
fn solve_in_place(chol: &Cholesky<f64, Dyn>, rhs: &mut [f64], columns: usize) {
    let terms = chol.l_dirty().nrows();
    let mut view = DMatrixViewMut::from_slice_with_strides_mut(rhs, terms, columns, columns, 1);
    chol.solve_mut(&mut view);
}

/// Inverse of the leading `unknowns x unknowns` block of `m` (zero elsewhere).
fn leading_inverse(m: &Matrix2<f64>, unknowns: usize) -> Option<Matrix2<f64>> {
    if unknowns == 1 {
        let a = m[(0, 0)];
        return (a.abs() > 0.0 && a.is_finite()).then(|| Matrix2::new(1.0 / a, 0.0, 0.0, 0.0));
    }
    let det = m.determinant();
    if det.abs() <= 0.0 || !det.is_finite() {
        return None;
    }
    m.try_inverse()
}
