//! The second model family: smoothing polyharmonic (cubic, `phi(r) = r^3`)
//! splines on a reduced set of centres with a polynomial tail of degree
//! `t` (the best polynomial's, so heavy smoothing tends to that polynomial),
//!
//! `f(p) = sum_j w_j phi(|u - c_j|) + sum_k a_k m_k(v)`,  `u = (p - centre) / scale`,
//!
//! with `m_k` the monomials of degree <= t on the polynomials' per-axis
//! normalised coordinates `v` ([`crate::core::basis`]),
//!
//! fitted by penalised least squares: minimise
//! `|y - A w - P a|^2 + lambda' |w|^2`, where `A` holds the kernel between
//! data and centres and `P` the tail at the data. The ridge acts on the
//! kernel weights only, so heavy smoothing leaves the tail polynomial and
//! light smoothing adds the local detail it misses. (A bending-energy
//! penalty with the weights constrained orthogonal to the tail is the
//! textbook form; with the centres of a thin slab nearly coplanar, its
//! constraints become dependent and the system singular, which the ridge
//! never is.) `lambda'` is the relative smoothing times `trace(A^T A) / M`,
//! so one smoothing grid fits any data scale. Kernel coordinates are
//! scaled isotropically (the kernel is radial), the tail's per axis.
//!
//! Where polynomials of degree <= 4 cannot follow a field (metal close to
//! the volume), the spline's flexibility is local; cross-validation decides
//! between the families ([`crate::core::selection`]).
//!
//! Evaluation cost grows with the number of centres, so a fitted field is
//! also *baked*: sampled on a regular grid over its domain and evaluated by
//! trilinear interpolation (the bake is derived, never serialised, and
//! rebuilt on load). Outside the baked domain the exact sum is used.

use crate::core::basis::{self, Normalisation, n_terms};
use crate::core::coverage::bounding_box;
use nalgebra::DMatrix;
use serde::{Deserialize, Serialize};
use std::sync::Arc;

/// Most centres a spline may have (bounds fitting cost and file size).
pub const MAX_CENTRES: usize = 400;
/// Fewest centres worth a spline (below, the tail alone is a linear fit).
pub const MIN_CENTRES: usize = 8;
/// Grid step of the baked field (mm).
pub const BAKE_STEP_MM: f64 = 4.0;
/// How far the baked domain reaches beyond the fitted points (mm).
pub const DOMAIN_PAD_MM: f64 = 20.0;
/// Highest degree of the polynomial tail.
pub const MAX_TAIL_DEGREE: u32 = 4;
/// Most nodes of a baked grid; a larger domain gets a coarser step.
pub const MAX_BAKE_NODES: usize = 1 << 20;

/// Isotropic map to spline coordinates: `u = (p - centre_mm) / scale_mm`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SplineScale {
    pub centre_mm: [f64; 3],
    pub scale_mm: f64,
}

impl SplineScale {
    /// Centre of the points' bounding box, half its largest side (at least 1 mm).
    pub fn from_points(points_mm: &[[f64; 3]]) -> Option<Self> {
        let (lo, hi) = bounding_box(points_mm)?;
        let half = (0..3).map(|a| 0.5 * (hi[a] - lo[a])).fold(1.0, f64::max);
        Some(Self {
            centre_mm: std::array::from_fn(|a| 0.5 * (lo[a] + hi[a])),
            scale_mm: half,
        })
    }

    #[inline]
    pub fn apply(&self, p: [f64; 3]) -> [f64; 3] {
        std::array::from_fn(|a| (p[a] - self.centre_mm[a]) / self.scale_mm)
    }

    fn is_valid(&self) -> bool {
        self.centre_mm.iter().all(|v| v.is_finite()) && self.scale_mm.is_finite() && self.scale_mm >= 1e-3
    }
}

#[inline]
fn kernel(u: [f64; 3], c: [f64; 3]) -> f64 {
    let d = [u[0] - c[0], u[1] - c[1], u[2] - c[2]];
    let r2 = d[0] * d[0] + d[1] * d[1] + d[2] * d[2];
    r2 * r2.sqrt()
}

/// Centres of a point set at a spacing: the mean of the points in every
/// cubic cell of `spacing_mm` holding at least two of them. None when there
/// would be fewer than [`MIN_CENTRES`] or more than [`MAX_CENTRES`].
pub fn centres_of(points_mm: &[[f64; 3]], spacing_mm: f64) -> Option<Vec<[f64; 3]>> {
    if !(spacing_mm.is_finite() && spacing_mm > 0.0) {
        return None;
    }
    let (lo, _) = bounding_box(points_mm)?;
    let mut cells: std::collections::HashMap<[i64; 3], ([f64; 3], usize)> = Default::default();
    for p in points_mm.iter().filter(|p| p.iter().all(|v| v.is_finite())) {
        let key: [i64; 3] = std::array::from_fn(|a| ((p[a] - lo[a]) / spacing_mm).floor() as i64);
        let e = cells.entry(key).or_insert(([0.0; 3], 0));
        for (sum, v) in e.0.iter_mut().zip(p) {
            *sum += v;
        }
        e.1 += 1;
    }
    let mut keys: Vec<_> = cells.into_iter().filter(|(_, (_, n))| *n >= 2).collect();
    keys.sort_by_key(|(k, _)| *k);
    let centres: Vec<[f64; 3]> = keys
        .into_iter()
        .map(|(_, (s, n))| s.map(|v| v / n as f64))
        .collect();
    (MIN_CENTRES..=MAX_CENTRES)
        .contains(&centres.len())
        .then_some(centres)
}

/// The normal equations of one point set for a fixed set of centres:
/// `G = D^T D` and `H = D^T Y` with `D = [A P]` (kernel columns, then the
/// tail `1, u_x, u_y, u_z`) and `Y` the targets (one column each). Systems
/// of disjoint point sets add up, so cross-validation folds combine cheaply.
#[derive(Debug, Clone, PartialEq)]
pub struct SplineSystem {
    pub g: DMatrix<f64>,
    pub h: DMatrix<f64>,
    pub points: usize,
}

/// Everything a spline fit shares across folds: scale, centres (in spline
/// coordinates) and the tail.
#[derive(Debug, Clone, PartialEq)]
pub struct SplineBasis {
    pub scale: SplineScale,
    pub spacing_mm: f64,
    pub tail_degree: u32,
    pub tail_normalisation: Normalisation,
    /// Centres in spline coordinates.
    centres: Vec<[f64; 3]>,
    /// Tail terms left out (a power cap on a thin axis, as for the
    /// polynomials: [`crate::core::model::PowerCap`]); their coefficients are 0.
    tail_dropped: Vec<bool>,
}

impl SplineBasis {
    /// Centres at `spacing_mm` from `points_mm` (positions only, no
    /// targets), a tail of degree `tail_degree` (at most [`MAX_TAIL_DEGREE`]).
    pub fn new(
        points_mm: &[[f64; 3]],
        scale: SplineScale,
        spacing_mm: f64,
        tail_degree: u32,
        tail_normalisation: Normalisation,
    ) -> Option<Self> {
        let tail_degree = tail_degree.min(MAX_TAIL_DEGREE);
        let centres: Vec<[f64; 3]> = centres_of(points_mm, spacing_mm)?
            .into_iter()
            .map(|c| scale.apply(c))
            .collect();
        let m = centres.len();
        if m <= n_terms(tail_degree) {
            return None;
        }
        Some(Self {
            scale,
            spacing_mm,
            tail_degree,
            tail_normalisation,
            centres,
            tail_dropped: vec![false; n_terms(tail_degree)],
        })
    }

    /// The same basis with the tail's terms above `cap`'s power of its
    /// axis left out (coefficients 0), as [`crate::core::model::LeastSquares::new_capped`]
    /// does for the polynomials.
    pub fn with_tail_cap(mut self, cap: crate::core::model::PowerCap) -> Self {
        self.tail_dropped = match cap {
            Some((axis, power)) if axis < 3 => basis::exponents(self.tail_degree)
                .iter()
                .map(|e| e[axis] > power)
                .collect(),
            _ => vec![false; self.tail_terms()],
        };
        self
    }

    pub fn centres(&self) -> usize {
        self.centres.len()
    }

    fn tail_terms(&self) -> usize {
        n_terms(self.tail_degree)
    }

    /// Columns of a design row: kernel weights, then the tail.
    pub fn columns(&self) -> usize {
        self.centres.len() + self.tail_terms()
    }

    /// One design row `[phi(|u - c_j|)..., m_k(v)...]` into `row` (at
    /// least [`Self::columns`] long).
    pub fn row_into(&self, p_mm: [f64; 3], row: &mut [f64]) {
        let u = self.scale.apply(p_mm);
        let m = self.centres.len();
        for (r, c) in row.iter_mut().zip(&self.centres) {
            *r = kernel(u, *c);
        }
        let v = self.tail_normalisation.apply(p_mm);
        let dropped = &self.tail_dropped;
        basis::for_each_monomial(v, self.tail_degree, |t, x| {
            row[m + t] = if dropped.get(t).copied().unwrap_or(false) {
                0.0
            } else {
                x
            }
        });
    }

    /// The normal equations of a point set.
    pub fn system<const C: usize>(&self, points_mm: &[[f64; 3]], values: &[[f64; C]]) -> SplineSystem {
        let n = self.columns();
        let rows = points_mm.len().min(values.len());
        let mut d = DMatrix::<f64>::zeros(rows, n);
        let mut y = DMatrix::<f64>::zeros(rows, C);
        let mut row = vec![0.0; n];
        for (i, (p, v)) in points_mm.iter().zip(values).enumerate() {
            self.row_into(*p, &mut row);
            for (j, x) in row.iter().enumerate() {
                d[(i, j)] = *x;
            }
            for (c, x) in v.iter().enumerate() {
                y[(i, c)] = *x;
            }
        }
        SplineSystem {
            g: d.tr_mul(&d),
            h: d.tr_mul(&y),
            points: rows,
        }
    }

    /// Sum of systems (the union of their point sets).
    pub fn combine(parts: &[&SplineSystem]) -> Option<SplineSystem> {
        let first = parts.first()?;
        let mut out = (*first).clone();
        for s in &parts[1..] {
            if s.g.shape() != out.g.shape() || s.h.shape() != out.h.shape() {
                return None;
            }
            out.g += &s.g;
            out.h += &s.h;
            out.points += s.points;
        }
        Some(out)
    }

    /// Weights and tail for relative smoothing `smoothing`: the penalised
    /// normal equations `(D^T D + lambda' diag(1..1, 0..0)) theta = D^T Y`
    /// (a ridge on the kernel weights only, so heavy smoothing leaves the
    /// tail polynomial), solved by Cholesky. Returns the `(M + T) x C`
    /// coefficients (kernel weights, then the tail), or None when the
    /// system is singular or the data too few.
    pub fn solve(&self, system: &SplineSystem, smoothing: f64) -> Option<DMatrix<f64>> {
        let m = self.centres.len();
        let n = m + self.tail_terms();
        if system.points < n || !(smoothing.is_finite() && smoothing >= 0.0) {
            return None;
        }
        let a = self.penalised(&system.g, smoothing);
        let coef = match a.clone().cholesky() {
            Some(ch) => ch.solve(&system.h),
            None => a.lu().solve(&system.h)?,
        };
        coef.iter().all(|v| v.is_finite()).then_some(coef)
    }

    /// The penalised normal matrix `D^T D + lambda' diag(1..1, 0..0)` of
    /// [`Self::solve`] for normal matrix `g` (`D^T D`), with its whisper of
    /// ridge and a unit diagonal for dropped tail terms: what
    /// [`Self::solve`] inverts, and what a prediction's variance is made
    /// of ([`crate::core::variance`]).
    pub fn penalised(&self, g: &DMatrix<f64>, smoothing: f64) -> DMatrix<f64> {
        let m = self.centres.len();
        let n = m + self.tail_terms();
        let tr_a: f64 = (0..m).map(|i| g[(i, i)]).sum();
        let lambda = smoothing * tr_a / m as f64;
        let mut a = g.clone();
        for i in 0..m {
            a[(i, i)] += lambda;
        }
        // a whisper of ridge everywhere keeps thin data sets solvable
        let ridge = 1e-12 * (0..n).map(|i| a[(i, i)]).sum::<f64>() / n as f64;
        for i in 0..n {
            a[(i, i)] += ridge;
        }
        // a dropped tail term's row and column are 0: a unit diagonal
        // makes its coefficient exactly 0
        for (t, _) in self.tail_dropped.iter().enumerate().filter(|(_, d)| **d) {
            a[(m + t, m + t)] = 1.0;
        }
        a
    }

    /// Predictions of coefficients `coef` (from [`Self::solve`]) at a point,
    /// one value per column, using a scratch `row` of `M + 4`.
    pub fn predict_into(&self, coef: &DMatrix<f64>, p_mm: [f64; 3], row: &mut Vec<f64>, out: &mut [f64]) {
        row.resize(self.columns(), 0.0);
        self.row_into(p_mm, row);
        for (c, o) in out.iter_mut().enumerate().take(coef.ncols()) {
            *o = row.iter().enumerate().map(|(t, x)| x * coef[(t, c)]).sum();
        }
    }

    /// The field made of columns `first_col..first_col + 3` of `coef`,
    /// baked over the bounding box of `domain_points_mm` padded by
    /// [`DOMAIN_PAD_MM`].
    pub fn field(
        &self,
        coef: &DMatrix<f64>,
        first_col: usize,
        smoothing: f64,
        domain_points_mm: &[[f64; 3]],
    ) -> Option<SplineField> {
        let (lo, hi) = bounding_box(domain_points_mm)?;
        let m = self.centres.len();
        let get = |t: usize| -> [f64; 3] { std::array::from_fn(|a| coef[(t, first_col + a)]) };
        let centres_mm = self
            .centres
            .iter()
            .map(|c| std::array::from_fn(|a| self.scale.centre_mm[a] + c[a] * self.scale.scale_mm))
            .collect();
        SplineField::new(SplineData {
            centre_spacing_mm: self.spacing_mm,
            smoothing,
            tail_degree: self.tail_degree,
            scale: self.scale,
            tail_normalisation: self.tail_normalisation,
            centres_mm,
            weights: (0..m).map(get).collect(),
            tail: (m..m + self.tail_terms()).map(get).collect(),
            domain_min_mm: lo.map(|v| v - DOMAIN_PAD_MM),
            domain_max_mm: hi.map(|v| v + DOMAIN_PAD_MM),
        })
        .ok()
    }
}

/// The serialised form of a [`SplineField`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SplineData {
    /// Hyper-parameters it was fitted with (for reports).
    pub centre_spacing_mm: f64,
    pub smoothing: f64,
    /// Degree of the polynomial tail.
    pub tail_degree: u32,
    /// Kernel coordinates.
    pub scale: SplineScale,
    /// Tail coordinates (per axis, as the polynomials').
    pub tail_normalisation: Normalisation,
    /// Centres (mm, transmitter frame, measured coordinates).
    pub centres_mm: Vec<[f64; 3]>,
    /// One `[x, y, z]` weight per centre.
    pub weights: Vec<[f64; 3]>,
    /// Tail coefficients, one `[x, y, z]` row per monomial of degree <=
    /// `tail_degree` in the order of [`crate::core::basis`].
    pub tail: Vec<[f64; 3]>,
    /// The box the field is baked over (mm).
    pub domain_min_mm: [f64; 3],
    pub domain_max_mm: [f64; 3],
}

/// A fitted spline field with its bake.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(try_from = "SplineData", into = "SplineData")]
pub struct SplineField {
    pub data: SplineData,
    /// Centres in kernel coordinates (derived).
    centres_u: Arc<Vec<[f64; 3]>>,
    bake: Arc<Bake>,
}

impl PartialEq for SplineField {
    fn eq(&self, other: &Self) -> bool {
        self.data == other.data
    }
}

impl From<SplineField> for SplineData {
    fn from(f: SplineField) -> Self {
        f.data
    }
}

impl TryFrom<SplineData> for SplineField {
    type Error = String;
    fn try_from(d: SplineData) -> Result<Self, String> {
        Self::new(d)
    }
}

/// A field sampled on a regular grid (x fastest, `[x, y, z]` interleaved
/// per node, so a cell's corners are four runs of two adjacent nodes).
#[derive(Debug, Clone, PartialEq, Default)]
struct Bake {
    origin_mm: [f64; 3],
    step_mm: f64,
    /// `1 / step_mm`: exact, the step being a power of two (see
    /// [`BAKE_STEP_MM`]), so multiplying is dividing, bit for bit.
    inv_step: f64,
    dims: [usize; 3],
    /// `dims - 1` as floats (the last node's coordinate per axis).
    last: [f64; 3],
    /// Offsets from a cell's first node of its four runs of two corners
    /// (x, x + 1), in the order of the weights' bits (x = 1, y = 2, z = 4).
    runs: [usize; 4],
    values: Vec<[f64; 3]>,
}

/// Where a point falls in a bake: its cell's first node and the weights of
/// the cell's eight corners.
struct Cell {
    base: usize,
    weights: [f64; 8],
}

impl Bake {
    fn new(origin_mm: [f64; 3], step_mm: f64, dims: [usize; 3], values: Vec<[f64; 3]>) -> Self {
        let (nx, nxy) = (dims[0], dims[0] * dims[1]);
        Self {
            origin_mm,
            step_mm,
            inv_step: 1.0 / step_mm,
            dims,
            last: dims.map(|n| n.saturating_sub(1) as f64),
            runs: [0, nx, nxy, nxy + nx],
            values,
        }
    }

    /// Same origin, step and size (then cells and weights are shared).
    #[inline]
    fn same_grid(&self, other: &Self) -> bool {
        self.origin_mm == other.origin_mm
            && self.step_mm == other.step_mm
            && self.dims == other.dims
            && self.values.len() == other.values.len()
    }

    /// The cell holding `p_mm` (upper faces belong to the last cell); None
    /// outside the grid, for non-finite input or an empty bake.
    #[inline]
    fn cell(&self, p_mm: [f64; 3]) -> Option<Cell> {
        if self.values.is_empty() {
            return None;
        }
        let mut k = [0usize; 3];
        let mut f = [0.0; 3];
        for a in 0..3 {
            let x = (p_mm[a] - self.origin_mm[a]) * self.inv_step;
            // NaN fails too; a valid bake has at least two nodes per axis
            if !(x >= 0.0 && x <= self.last[a]) {
                return None;
            }
            k[a] = (x as usize).min(self.dims[a] - 2);
            f[a] = x - k[a] as f64;
        }
        let wx = [1.0 - f[0], f[0]];
        let wy = [1.0 - f[1], f[1]];
        let wz = [1.0 - f[2], f[2]];
        let weights = std::array::from_fn(|c| wx[c & 1] * wy[(c >> 1) & 1] * wz[c >> 2]);
        Some(Cell {
            base: k[0] + self.dims[0] * k[1] + self.dims[0] * self.dims[1] * k[2],
            weights,
        })
    }

    /// The interpolated value in a cell of this grid.
    #[inline]
    fn at(&self, cell: &Cell) -> [f64; 3] {
        let mut out = [0.0; 3];
        // corners in weight order, summed from zero (as a plain loop over
        // the eight would: the same bits)
        for (w, off) in cell.weights.chunks_exact(2).zip(self.runs) {
            let run = &self.values[cell.base + off..][..2];
            for (w, v) in w.iter().zip(run) {
                out[0] += w * v[0];
                out[1] += w * v[1];
                out[2] += w * v[2];
            }
        }
        out
    }
}

impl SplineField {
    /// Validate and bake.
    pub fn new(data: SplineData) -> Result<Self, String> {
        validate(&data)?;
        let centres_u = Arc::new(data.centres_mm.iter().map(|c| data.scale.apply(*c)).collect());
        let mut f = Self {
            data,
            centres_u,
            bake: Arc::new(Bake::default()),
        };
        f.bake = Arc::new(f.make_bake());
        Ok(f)
    }

    /// The exact sum (no bake).
    #[inline]
    pub fn eval_exact(&self, p_mm: [f64; 3]) -> [f64; 3] {
        let d = &self.data;
        let u = d.scale.apply(p_mm);
        let mut acc = [0.0; 3];
        for (c, w) in self.centres_u.iter().zip(&d.weights) {
            let phi = kernel(u, *c);
            for a in 0..3 {
                acc[a] += phi * w[a];
            }
        }
        let v = d.tail_normalisation.apply(p_mm);
        let tail = &d.tail;
        basis::for_each_monomial(v, d.tail_degree, |t, x| {
            if let Some(c) = tail.get(t) {
                for a in 0..3 {
                    acc[a] += x * c[a];
                }
            }
        });
        acc
    }

    /// [`Self::eval_exact`] at `LANES` points at once, each value bit for
    /// bit the same (each point keeps its own sums, in the same order):
    /// the loop over the centres runs once for all of them, with the
    /// points' arithmetic side by side where the compiler can pair it
    /// (`sqrtpd`). For the bake, whose ~10^5 exact sums are most of the
    /// time to load a spline model.
    fn eval_exact_lanes<const LANES: usize>(&self, p_mm: [[f64; 3]; LANES]) -> [[f64; 3]; LANES] {
        let d = &self.data;
        let u: [[f64; LANES]; 3] =
            std::array::from_fn(|a| std::array::from_fn(|k| d.scale.apply(p_mm[k])[a]));
        let mut acc = [[0.0; LANES]; 3];
        for (c, w) in self.centres_u.iter().zip(&d.weights) {
            let mut phi = [0.0; LANES];
            for k in 0..LANES {
                let e = [u[0][k] - c[0], u[1][k] - c[1], u[2][k] - c[2]];
                let r2 = e[0] * e[0] + e[1] * e[1] + e[2] * e[2];
                phi[k] = r2 * r2.sqrt();
            }
            for a in 0..3 {
                for k in 0..LANES {
                    acc[a][k] += phi[k] * w[a];
                }
            }
        }
        std::array::from_fn(|k| {
            let mut out = [acc[0][k], acc[1][k], acc[2][k]];
            let v = d.tail_normalisation.apply(p_mm[k]);
            basis::for_each_monomial(v, d.tail_degree, |t, x| {
                if let Some(c) = d.tail.get(t) {
                    for a in 0..3 {
                        out[a] += x * c[a];
                    }
                }
            });
            out
        })
    }

    /// The field at `p_mm`: trilinear interpolation of the bake inside its
    /// domain, the exact sum outside. Does not allocate.
    #[inline]
    pub fn eval(&self, p_mm: [f64; 3]) -> [f64; 3] {
        match self.bake.cell(p_mm) {
            Some(cell) => self.bake.at(&cell),
            None => self.eval_exact(p_mm),
        }
    }

    /// Two fields at one point (e.g. a model's position and orientation
    /// fields): when both are baked on the same grid, the cell and its
    /// weights are found once. Each value is bit for bit what
    /// [`Self::eval`] gives.
    #[inline]
    pub fn eval_pair(a: &Self, b: &Self, p_mm: [f64; 3]) -> ([f64; 3], [f64; 3]) {
        if a.bake.same_grid(&b.bake)
            && let Some(cell) = a.bake.cell(p_mm)
        {
            return (a.bake.at(&cell), b.bake.at(&cell));
        }
        (a.eval(p_mm), b.eval(p_mm))
    }

    fn make_bake(&self) -> Bake {
        let d = &self.data;
        let mut step = BAKE_STEP_MM;
        let dims = loop {
            let dims: [usize; 3] = std::array::from_fn(|a| {
                (((d.domain_max_mm[a] - d.domain_min_mm[a]) / step).ceil() as usize).max(1) + 1
            });
            match dims.iter().try_fold(1usize, |acc, &n| acc.checked_mul(n)) {
                Some(t) if t <= MAX_BAKE_NODES => break dims,
                _ => step *= 2.0,
            }
        };
        // every node on its own, so the grid's rows are shared out among
        // the cores (a bake is ~10^5 exact sums: a noticeable pause when a
        // model is loaded to correct a file)
        let mut values = vec![[0.0; 3]; dims[0] * dims[1] * dims[2]];
        let rows = dims[1] * dims[2];
        let threads = std::thread::available_parallelism()
            .map_or(1, |n| n.get())
            .clamp(1, 16);
        let rows_per_part = rows.div_ceil(threads).max(1);
        let node = |first_row: usize, k: usize| -> [f64; 3] {
            let (x, row) = (k % dims[0], first_row + k / dims[0]);
            let idx = [x, row % dims[1], row / dims[1]];
            std::array::from_fn(|a| d.domain_min_mm[a] + idx[a] as f64 * step)
        };
        let bake_rows = |first_row: usize, part: &mut [[f64; 3]]| {
            const LANES: usize = 4;
            let mut chunks = part.chunks_exact_mut(LANES);
            let mut k0 = 0;
            for chunk in &mut chunks {
                let values = self.eval_exact_lanes::<LANES>(std::array::from_fn(|j| node(first_row, k0 + j)));
                chunk.copy_from_slice(&values);
                k0 += LANES;
            }
            for (j, v) in chunks.into_remainder().iter_mut().enumerate() {
                *v = self.eval_exact(node(first_row, k0 + j));
            }
        };
        let bake_rows = &bake_rows;
        std::thread::scope(|s| {
            let mut parts = values.chunks_mut(rows_per_part * dims[0]).enumerate();
            let first = parts.next();
            for (i, part) in parts {
                s.spawn(move || bake_rows(i * rows_per_part, part));
            }
            if let Some((_, part)) = first {
                bake_rows(0, part);
            }
        });
        Bake::new(d.domain_min_mm, step, dims, values)
    }
}

fn validate(d: &SplineData) -> Result<(), String> {
    if !d.scale.is_valid() {
        return Err("spline scale must be finite with scale_mm >= 0.001".into());
    }
    if d.centres_mm.len() > MAX_CENTRES || d.centres_mm.is_empty() {
        return Err(format!(
            "a spline needs 1..={MAX_CENTRES} centres, found {}",
            d.centres_mm.len()
        ));
    }
    if d.weights.len() != d.centres_mm.len() {
        return Err(format!(
            "{} centres but {} weights",
            d.centres_mm.len(),
            d.weights.len()
        ));
    }
    if d.tail_degree > MAX_TAIL_DEGREE {
        return Err(format!(
            "spline tail degree {} is above {MAX_TAIL_DEGREE}",
            d.tail_degree
        ));
    }
    if d.tail.len() != n_terms(d.tail_degree) {
        return Err(format!(
            "a spline tail of degree {} needs {} rows, found {}",
            d.tail_degree,
            n_terms(d.tail_degree),
            d.tail.len()
        ));
    }
    if !d.tail_normalisation.is_valid() {
        return Err("spline tail normalisation must be finite with half extents >= 1 mm".into());
    }
    let finite3 = |v: &[f64; 3]| v.iter().all(|x| x.is_finite());
    if !(d.centres_mm.iter().all(finite3) && d.weights.iter().all(finite3) && d.tail.iter().all(finite3)) {
        return Err("non-finite spline centre, weight or tail coefficient".into());
    }
    if !(finite3(&d.domain_min_mm) && finite3(&d.domain_max_mm))
        || (0..3).any(|a| d.domain_max_mm[a] <= d.domain_min_mm[a])
    {
        return Err("spline domain must be a finite box".into());
    }
    if !(d.centre_spacing_mm.is_finite() && d.smoothing.is_finite()) {
        return Err("spline hyper-parameters must be finite".into());
    }
    Ok(())
}

/// Convenience for tests and tools: fit one 3-column spline field.
pub fn fit_field(
    points_mm: &[[f64; 3]],
    values: &[[f64; 3]],
    spacing_mm: f64,
    smoothing: f64,
    tail_degree: u32,
) -> Option<SplineField> {
    let scale = SplineScale::from_points(points_mm)?;
    let norm = Normalisation::from_points(points_mm)?;
    let basis = SplineBasis::new(points_mm, scale, spacing_mm, tail_degree, norm)?;
    let sys = basis.system(points_mm, values);
    let coef = basis.solve(&sys, smoothing)?;
    basis.field(&coef, 0, smoothing, points_mm)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn slab_points() -> Vec<[f64; 3]> {
        let mut v = vec![];
        for i in 0..41 {
            for j in 0..41 {
                for k in 0..3 {
                    v.push([
                        -100.0 + 5.0 * i as f64,
                        -100.0 + 5.0 * j as f64,
                        190.0 + 10.0 * k as f64,
                    ]);
                }
            }
        }
        v
    }

    /// A bump no low-degree polynomial follows: a Gaussian of 30 mm near a corner.
    fn bump(p: [f64; 3]) -> [f64; 3] {
        let d2 = (p[0] - 70.0).powi(2) + (p[1] - 70.0).powi(2) + (p[2] - 200.0).powi(2);
        let g = 8.0 * (-d2 / (2.0 * 30.0f64.powi(2))).exp();
        [g, -0.5 * g, 0.01 * p[0]]
    }

    #[test]
    fn a_spline_follows_a_local_bump_and_the_bake_matches_the_exact_sum() {
        let pts = slab_points();
        let vals: Vec<[f64; 3]> = pts.iter().map(|p| bump(*p)).collect();
        let f = fit_field(&pts, &vals, 20.0, 1e-6, 1).unwrap();
        let mut worst: f64 = 0.0;
        let mut worst_bake: f64 = 0.0;
        for i in 0..30 {
            let p = [
                -95.0 + 6.3 * i as f64,
                80.0 - 5.7 * i as f64,
                193.0 + 0.4 * i as f64,
            ];
            let (e, t) = (f.eval_exact(p), bump(p));
            worst = worst.max((0..3).map(|a| (e[a] - t[a]).abs()).fold(0.0, f64::max));
            let b = f.eval(p);
            worst_bake = worst_bake.max((0..3).map(|a| (e[a] - b[a]).abs()).fold(0.0, f64::max));
        }
        assert!(worst < 0.1, "spline misses the 8 mm bump by {worst} mm");
        assert!(
            worst_bake < 0.05,
            "bake differs from the exact sum by {worst_bake} mm"
        );
        // outside the baked domain: the exact sum
        let far = [400.0, 0.0, 200.0];
        assert_eq!(f.eval(far), f.eval_exact(far));
    }

    /// Trilinear interpolation written out plainly (divide by the step,
    /// weight each corner by its three factors, add in corner order): what
    /// the bake's lookup must give, bit for bit.
    fn plain_trilinear(b: &Bake, p: [f64; 3]) -> Option<[f64; 3]> {
        let mut i = [0usize; 3];
        let mut f = [0.0; 3];
        for a in 0..3 {
            let x = (p[a] - b.origin_mm[a]) / b.step_mm;
            if !(x >= 0.0 && x <= (b.dims[a] - 1) as f64) {
                return None;
            }
            i[a] = (x as usize).min(b.dims[a] - 2);
            f[a] = x - i[a] as f64;
        }
        let (nx, nxy) = (b.dims[0], b.dims[0] * b.dims[1]);
        let base = i[0] + nx * i[1] + nxy * i[2];
        let mut out = [0.0; 3];
        for (corner, off) in [0, 1, nx, nx + 1, nxy, nxy + 1, nxy + nx, nxy + nx + 1]
            .iter()
            .enumerate()
        {
            let w = (if corner & 1 == 1 { f[0] } else { 1.0 - f[0] })
                * (if corner & 2 == 2 { f[1] } else { 1.0 - f[1] })
                * (if corner & 4 == 4 { f[2] } else { 1.0 - f[2] });
            let v = b.values[base + off];
            for a in 0..3 {
                out[a] += w * v[a];
            }
        }
        Some(out)
    }

    #[test]
    fn the_bake_lookup_is_plain_trilinear_interpolation_bit_for_bit() {
        let pts = slab_points();
        let vals: Vec<[f64; 3]> = pts.iter().map(|p| bump(*p)).collect();
        let f = fit_field(&pts, &vals, 20.0, 1e-6, 1).unwrap();
        let g = fit_field(
            &pts,
            &vals.iter().map(|v| [v[2], v[0], -v[1]]).collect::<Vec<_>>(),
            20.0,
            1e-6,
            1,
        )
        .unwrap();
        // the rows were baked on several threads: each node is its exact sum
        let b = &*f.bake;
        for (k, v) in b.values.iter().enumerate().step_by(97) {
            let idx = [
                k % b.dims[0],
                (k / b.dims[0]) % b.dims[1],
                k / (b.dims[0] * b.dims[1]),
            ];
            let p = std::array::from_fn(|a| b.origin_mm[a] + idx[a] as f64 * b.step_mm);
            assert_eq!(*v, f.eval_exact(p), "node {k}");
        }
        let mut inside = 0;
        for i in 0..20_000 {
            let t = i as f64 * 0.61;
            // across the domain, its faces and edges, and beyond it
            let p = [
                -130.0 + (t * 1.7) % 260.0,
                -125.0 + (t * 2.3) % 250.0,
                165.0 + (t * 0.37) % 70.0,
            ];
            let p = if i % 50 == 0 { b.origin_mm } else { p };
            match plain_trilinear(b, p) {
                Some(want) => {
                    inside += 1;
                    assert_eq!(f.eval(p), want, "{p:?}");
                    let (a, c) = SplineField::eval_pair(&f, &g, p);
                    assert_eq!((a, c), (want, plain_trilinear(&g.bake, p).unwrap()), "{p:?}");
                }
                None => assert_eq!(f.eval(p), f.eval_exact(p), "{p:?}"),
            }
        }
        assert!(inside > 10_000, "{inside}");
    }

    #[test]
    fn heavy_smoothing_tends_to_the_tail() {
        let pts = slab_points();
        // a plane plus the bump: with huge smoothing, only the plane stays
        let vals: Vec<[f64; 3]> = pts
            .iter()
            .map(|p| [1.0 + 0.02 * p[0], -0.01 * p[1], 0.5])
            .collect();
        let f = fit_field(&pts, &vals, 25.0, 1e6, 1).unwrap();
        let p = [13.0, -41.0, 201.0];
        let e = f.eval_exact(p);
        assert!(
            (e[0] - (1.0 + 0.02 * 13.0)).abs() < 1e-3 && (e[1] - 0.41).abs() < 1e-3,
            "{e:?}"
        );
    }

    #[test]
    fn a_tail_cap_leaves_the_capped_terms_out_and_the_field_linear_along_the_axis() {
        // a field with a curvature in z (the thin axis): with heavy
        // smoothing the spline is its tail; capped at z^1, the tail's
        // terms in z^2 and z^3 are exactly 0 and the field's second
        // difference along z vanishes, while the free tail follows it
        let pts = slab_points();
        let f = |p: [f64; 3]| {
            [
                1.0 + 0.02 * p[0] + 0.01 * (p[2] - 200.0).powi(2),
                0.3 * (p[2] - 200.0),
                0.5,
            ]
        };
        let vals: Vec<[f64; 3]> = pts.iter().map(|p| f(*p)).collect();
        let scale = SplineScale::from_points(&pts).unwrap();
        let norm = Normalisation::from_points(&pts).unwrap();
        let second_difference = |cap: crate::core::model::PowerCap| {
            let basis = SplineBasis::new(&pts, scale, 25.0, 3, norm)
                .unwrap()
                .with_tail_cap(cap);
            let coef = basis.solve(&basis.system(&pts, &vals), 1e6).unwrap();
            let field = basis.field(&coef, 0, 1e6, &pts).unwrap();
            for (t, e) in basis::exponents(3).iter().enumerate() {
                if cap.is_some() && e[2] > 1 {
                    assert_eq!(field.data.tail[t], [0.0; 3], "term {e:?}");
                }
            }
            let at = |z: f64| field.eval_exact([20.0, -30.0, z]);
            let (lo, mid, hi) = (at(190.0), at(200.0), at(210.0));
            // the linear part in z is kept either way
            assert!(((hi[1] - lo[1]) - 6.0).abs() < 0.05, "{lo:?} {hi:?}");
            hi[0] - 2.0 * mid[0] + lo[0]
        };
        // f's second difference over +-10 mm: 2 * 0.01 * 100 = 2
        let free = second_difference(None);
        assert!((free - 2.0).abs() < 0.05, "{free}");
        let capped = second_difference(Some((2, 1)));
        assert!(capped.abs() < 0.05, "{capped}");
    }

    #[test]
    fn serde_round_trip_rebakes_and_rejects_bad_data() {
        let pts = slab_points();
        let vals: Vec<[f64; 3]> = pts.iter().map(|p| bump(*p)).collect();
        let f = fit_field(&pts, &vals, 30.0, 1e-4, 2).unwrap();
        let json = serde_json::to_string(&f).unwrap();
        let back: SplineField = serde_json::from_str(&json).unwrap();
        assert_eq!(back, f);
        let p = [1.0, 2.0, 200.0];
        assert_eq!(back.eval(p), f.eval(p));
        let mut d = f.data.clone();
        d.weights.pop();
        assert!(SplineField::new(d).unwrap_err().contains("weights"));
        let mut d = f.data.clone();
        d.tail[2][1] = f64::INFINITY;
        assert!(SplineField::new(d).is_err());
    }
}
