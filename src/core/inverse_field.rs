//! The inverse of the position correction on a regular grid, for ITK
//! transform files (`emcal export-field --out F.h5`). ITK's transforms
//! map the points of the output space back into the input space (the
//! resampling direction), and 3D Slicer reads every `.h5` transform that
//! way, as the transform *from* parent: so the file must hold, at the
//! node whose LPS position is a *corrected* position `t`, the vector
//! `m - t` to the EM reading `m` that `emcal correct` moves to `t`.
//! Conventions (LPS, layout) are those of [`crate::core::displacement`].
//!
//! Inverting is not always possible, and this module says where it is
//! not ([`InverseCheck`], measured where it matters: readings inside the
//! fitted region are corrected and moved back by the interpolated grid):
//!
//! - where the correction compresses space strongly (near metal, at the
//!   region's edges) the inverse bends sharply between nodes and a finer
//!   grid is needed ([`auto_inverse_grid`] refines until the check holds
//!   or stops gaining);
//! - where it folds space (two readings corrected to one place) the
//!   inverse is not unique and no grid can hold it.
//!
//! Pre-images are found by Newton's method on the model's own correction
//! (plain fixed-point steps `m = t - c(m)` diverge where the correction
//! stretches space by more than a factor of two), as in [`crate::core::displacement::sample`]
//! the model's own (unlimited) value is used at nodes next to the fitted
//! region and the limiter's from there on. Nodes are computed on scoped
//! threads, joined before each call returns.

use crate::core::coverage::SampledRegion;
use crate::core::displacement::{
    AUTO_SPACINGS_MM, AUTO_TOLERANCE_MM, DisplacementGrid, GridError, GridGeometry, MAX_NODES, export_box,
    grid_over, interpolate_lps, lps_to_transmitter, near_inside, nodes, padded_export_box,
    transmitter_to_lps,
};
use crate::core::model::DistortionModel;

/// A miss (mm) of the inverse field beyond which a checked reading counts
/// as [`InverseCheck::missed`]: ten times what interpolation leaves on a
/// well-behaved field, the mark of a fold or of a grid too coarse for the
/// compression there.
pub const INVERSE_MISS_MM: f64 = 0.5;

/// Spacing (mm) of the readings [`check_inverse`] tries: cell centres of a
/// grid this fine over the model's box, inside the fitted region.
pub const CHECK_SPACING_MM: f64 = 1.0;

/// The position correction alone, as `emcal correct` applies it (limiter
/// included) or the model's own: no orientation, no expected error.
struct Correction<'a> {
    model: &'a DistortionModel,
}

impl Correction<'_> {
    fn region(&self) -> &SampledRegion {
        &self.model.region
    }

    /// `m + c(m)` with the model's own correction.
    fn unlimited(&self, m: [f64; 3]) -> [f64; 3] {
        let c = self.model.position.eval(m);
        std::array::from_fn(|a| m[a] + c[a])
    }

    /// `m + c(m)` with the limiter (`emcal correct`'s position).
    fn limited(&self, m: [f64; 3]) -> [f64; 3] {
        let (_, at) = self.region().limit(m);
        let c = self.model.position.eval(at);
        std::array::from_fn(|a| m[a] + c[a])
    }

    /// The Jacobian `J[row][col] = d f_row / d m_col` of
    /// [`Self::unlimited`] at `m`, by central differences `h` mm wide.
    fn jacobian(&self, m: [f64; 3], h: f64) -> [[f64; 3]; 3] {
        let mut j = [[0.0; 3]; 3];
        for col in 0..3 {
            let at = |s: f64| {
                let mut p = m;
                p[col] += s;
                self.unlimited(p)
            };
            let (hi, lo) = (at(h), at(-h));
            for (row, r) in j.iter_mut().enumerate() {
                r[col] = (hi[row] - lo[row]) / (2.0 * h);
            }
        }
        j
    }

    /// The reading `m` with `limited(m) = t`, by fixed-point steps from
    /// `t` (at most 16: outside the region the limited correction is
    /// nearly constant, so they settle in a few, or swing between two of
    /// its sampled voxels; where a reading of the region is corrected to,
    /// Newton's method on the model's own correction takes over).
    fn limited_reading(&self, t: [f64; 3]) -> [f64; 3] {
        let mut m = t;
        for _ in 0..16 {
            let f = self.limited(m);
            let next: [f64; 3] = std::array::from_fn(|a| m[a] - (f[a] - t[a]));
            if !next.iter().all(|v| v.is_finite()) {
                return m;
            }
            let step = norm(std::array::from_fn(|a| next[a] - m[a]));
            m = next;
            if step < 1e-7 {
                return m;
            }
        }
        m
    }

    /// The reading `m` with `unlimited(m) = t`: Newton's method from each
    /// start in turn; `None` when none settles.
    fn unlimited_reading(&self, t: [f64; 3], starts: &[[f64; 3]]) -> Option<[f64; 3]> {
        starts.iter().find_map(|&s| self.newton(t, s))
    }

    /// Newton steps on `unlimited(m) = t` from `start`, halved while they
    /// do not reduce the residual; `None` when it does not reach 1e-6 mm
    /// within 40 steps or meets a singular Jacobian.
    fn newton(&self, t: [f64; 3], start: [f64; 3]) -> Option<[f64; 3]> {
        let residual = |m: [f64; 3]| {
            let f = self.unlimited(m);
            std::array::from_fn::<f64, 3, _>(|a| f[a] - t[a])
        };
        let mut m = start;
        let mut r = residual(m);
        for _ in 0..40 {
            let size = norm(r);
            if !size.is_finite() {
                return None;
            }
            if size < 1e-6 {
                return Some(m);
            }
            let d = solve3(self.jacobian(m, 0.05), r)?;
            let mut lambda = 1.0;
            loop {
                let next: [f64; 3] = std::array::from_fn(|a| m[a] - lambda * d[a]);
                let r_next = residual(next);
                if norm(r_next) < size {
                    m = next;
                    r = r_next;
                    break;
                }
                lambda *= 0.5;
                if lambda < 1.0 / 64.0 {
                    return None;
                }
            }
        }
        None
    }
}

/// The EM reading that [`DistortionModel::correct`] (the limiter
/// included) moves to the position `t` (mm, transmitter frame): fixed-point
/// steps `m = t - c(limit(m))` from `t`, which settle where the limited
/// correction changes slowly (outside the region it holds or follows
/// the edge); a step that would leave the finite numbers is not taken,
/// so the reading is finite whenever `t` is. What the fit's estimate
/// averages its error map at.
pub fn limited_reading_of(model: &DistortionModel, t: [f64; 3]) -> [f64; 3] {
    Correction { model }.limited_reading(t)
}

/// `v` above `limit`, or not a number.
fn beyond(v: f64, limit: f64) -> bool {
    v.is_nan() || v > limit
}

fn norm(v: [f64; 3]) -> f64 {
    (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt()
}

fn determinant(j: [[f64; 3]; 3]) -> f64 {
    j[0][0] * (j[1][1] * j[2][2] - j[1][2] * j[2][1]) - j[0][1] * (j[1][0] * j[2][2] - j[1][2] * j[2][0])
        + j[0][2] * (j[1][0] * j[2][1] - j[1][1] * j[2][0])
}

/// `x` with `j x = r` (Cramer's rule); `None` when `j` is (nearly) singular.
fn solve3(j: [[f64; 3]; 3], r: [f64; 3]) -> Option<[f64; 3]> {
    let det = determinant(j);
    if det.is_nan() || det.abs() <= 1e-12 {
        return None;
    }
    Some(std::array::from_fn(|col| {
        let mut k = j;
        for (row, kr) in k.iter_mut().enumerate() {
            kr[col] = r[row];
        }
        determinant(k) / det
    }))
}

/// `f` over `0..n` on the machine's cores (scoped threads, each filling
/// its own stretch of the result, in order).
fn parallel_map<T: Send + Default + Clone>(n: usize, f: impl Fn(usize) -> T + Sync) -> Vec<T> {
    let threads = std::thread::available_parallelism()
        .map_or(1, |t| t.get())
        .clamp(1, 16);
    let chunk = n.div_ceil(threads).max(1);
    let mut out = vec![T::default(); n];
    std::thread::scope(|scope| {
        for (c, part) in out.chunks_mut(chunk).enumerate() {
            let f = &f;
            scope.spawn(move || {
                for (k, slot) in part.iter_mut().enumerate() {
                    *slot = f(c * chunk + k);
                }
            });
        }
    });
    out
}

/// The inverse field of `model` on `geometry` (module doc): at each node
/// `t`, `m - t` for the reading `m` the correction moves to `t`.
pub fn sample_inverse(model: &DistortionModel, geometry: GridGeometry) -> DisplacementGrid {
    let c = Correction { model };
    let [nx, ny, _] = geometry.dims;
    let count = geometry.nodes();
    // node i's corrected position (x fastest, then y, then z)
    let place = |i: usize| lps_to_transmitter(geometry.node_lps_mm([i % nx, (i / nx) % ny, i / (nx * ny)]));
    // each node's limited reading (cheap: outside the region the limited
    // correction is nearly constant) ...
    let limited: Vec<[f64; 3]> = parallel_map(count, |i| c.limited_reading(place(i)));
    let inside_limited: Vec<bool> = limited.iter().map(|&m| c.region().inside(m)).collect();
    // ... and, where a reading of the fitted region is corrected to (and
    // within two nodes of one whose limited reading is inside, where the
    // limiter's and the model's readings part), the model's own: Newton
    // from that reading first, which finds the pre-image in the region
    // where the limited map has others beyond it
    let (region, starts) = region_starts(model, geometry);
    let candidates = near_inside(geometry, &near_inside(geometry, &inside_limited));
    let unlimited: Vec<Option<[f64; 3]>> = parallel_map(count, |i| {
        let start = region.get(starts[i] as usize).copied();
        if !candidates[i] && start.is_none() {
            return None;
        }
        let t = place(i);
        let f = c.unlimited(t);
        let first: [f64; 3] = std::array::from_fn(|a| 2.0 * t[a] - f[a]);
        let mut tries = Vec::with_capacity(4);
        tries.extend(start);
        tries.extend([limited[i], first, t]);
        c.unlimited_reading(t, &tries)
    });
    // a node counts as inside when either reading is
    let inside: Vec<bool> = inside_limited
        .iter()
        .zip(&unlimited)
        .map(|(&l, u)| l || u.is_some_and(|u| c.region().inside(u)))
        .collect();
    let near = near_inside(geometry, &inside);
    drop(inside);
    // the readings become the vectors in place (no second node-sized buffer)
    let mut values_lps_mm = limited;
    for (i, v) in values_lps_mm.iter_mut().enumerate() {
        let m = match unlimited[i] {
            Some(u) if near[i] => u,
            _ => *v,
        };
        let t = place(i);
        *v = transmitter_to_lps(std::array::from_fn(|a| m[a] - t[a]));
    }
    DisplacementGrid {
        geometry,
        values_lps_mm,
    }
}

/// For every node of `geometry`, a reading of the fitted region that the
/// correction moves close to it (the corners of the cell each checked
/// reading is corrected into, then three passes to face neighbours
/// without one): where Newton's method starts. The readings, and per
/// node an index into them (`u32::MAX`: none).
fn region_starts(model: &DistortionModel, geometry: GridGeometry) -> (Vec<[f64; 3]>, Vec<u32>) {
    let c = Correction { model };
    let [nx, ny, nz] = geometry.dims;
    let index = |i: usize, j: usize, k: usize| i + nx * (j + ny * k);
    // indices into the readings (u32::MAX: none), 4 bytes a node
    let mut starts: Vec<u32> = vec![u32::MAX; geometry.nodes()];
    let readings = region_readings(model).unwrap_or_default();
    for (r, &m) in readings.iter().enumerate().take(u32::MAX as usize - 1) {
        let t = transmitter_to_lps(c.limited(m));
        let mut base = [0usize; 3];
        let mut on_grid = true;
        for a in 0..3 {
            let u = (t[a] - geometry.origin_lps_mm[a]) / geometry.spacing_mm;
            if !(u >= 0.0 && u <= (geometry.dims[a] - 1) as f64) {
                on_grid = false;
                break;
            }
            base[a] = u.floor() as usize;
        }
        if !on_grid {
            continue;
        }
        for corner in 0..8usize {
            let (i, j, k) = (
                (base[0] + (corner & 1)).min(nx - 1),
                (base[1] + ((corner >> 1) & 1)).min(ny - 1),
                (base[2] + ((corner >> 2) & 1)).min(nz - 1),
            );
            starts[index(i, j, k)] = r as u32;
        }
    }
    for _ in 0..3 {
        let before = starts.clone();
        for [i, j, k] in nodes(geometry) {
            if before[index(i, j, k)] != u32::MAX {
                continue;
            }
            let neighbours = [
                (i > 0).then(|| index(i - 1, j, k)),
                (i + 1 < nx).then(|| index(i + 1, j, k)),
                (j > 0).then(|| index(i, j - 1, k)),
                (j + 1 < ny).then(|| index(i, j + 1, k)),
                (k > 0).then(|| index(i, j, k - 1)),
                (k + 1 < nz).then(|| index(i, j, k + 1)),
            ];
            if let Some(n) = neighbours.into_iter().flatten().find(|&n| before[n] != u32::MAX) {
                starts[index(i, j, k)] = before[n];
            }
        }
    }
    (readings, starts)
}

/// The grid an inverse field needs: [`export_box`] grown to hold the
/// corrected positions of the fitted region too (its nodes are corrected
/// positions, off the measured ones by the correction), plus
/// `padding_mm`, at `spacing_mm`.
pub fn inverse_geometry(
    model: &DistortionModel,
    padding_mm: f64,
    spacing_mm: f64,
) -> Result<GridGeometry, GridError> {
    let c = Correction { model };
    let (mut lo, mut hi) = padded_export_box(model, padding_mm)?;
    for m in region_readings(model)? {
        let t = c.limited(m);
        for a in 0..3 {
            if t[a].is_finite() {
                lo[a] = lo[a].min(t[a] - padding_mm);
                hi[a] = hi[a].max(t[a] + padding_mm);
            }
        }
    }
    grid_over(lo, hi, spacing_mm)
}

/// The readings [`check_inverse`] tries: the centres of the cells of a
/// [`CHECK_SPACING_MM`] grid over the model's box that lie inside the
/// fitted region (transmitter frame).
fn region_readings(model: &DistortionModel) -> Result<Vec<[f64; 3]>, GridError> {
    let (lo, hi) = export_box(model, 0.0);
    let g = grid_over(lo, hi, CHECK_SPACING_MM)?;
    let cells = GridGeometry {
        origin_lps_mm: std::array::from_fn(|a| g.origin_lps_mm[a] + 0.5 * g.spacing_mm),
        dims: g.dims.map(|n| n.saturating_sub(1)),
        ..g
    };
    Ok(nodes(cells)
        .map(|n| lps_to_transmitter(cells.node_lps_mm(n)))
        .filter(|&m| model.region.inside(m))
        .collect())
}

/// How well an inverse field undoes the correction over the fitted
/// region: readings `m` inside it ([`CHECK_SPACING_MM`] apart) are
/// corrected (`t = correct(m)`), moved back by the interpolated field and
/// compared with `m`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct InverseCheck {
    /// Readings checked.
    pub points: usize,
    /// Of them, where the correction folds space: the Jacobian of the
    /// model's correction `m -> m + c(m)` has a determinant <= 0, so
    /// nearby readings correct to the same places and the inverse is not
    /// unique.
    pub folded: usize,
    /// Of them, where the field misses `m` by more than [`INVERSE_MISS_MM`]
    /// (or `t` lies outside the grid).
    pub missed: usize,
    /// Of them, where it misses by more than [`AUTO_TOLERANCE_MM`].
    pub beyond_tolerance: usize,
    /// Of the missed, those where the field gives another reading that
    /// the correction moves to the same place: the correction folds space
    /// (here or between the two), so no field can undo it there.
    pub ambiguous: usize,
    /// Two such readings, the farthest apart (transmitter frame, mm).
    pub ambiguous_example: Option<([f64; 3], [f64; 3])>,
    /// The largest miss (mm), and the reading where it is (transmitter
    /// frame; NaN without points).
    pub worst_mm: f64,
    pub worst_at_mm: [f64; 3],
    /// The largest miss (mm) over the readings not [`Self::missed`]: how
    /// closely the field undoes the correction where it can.
    pub held_mm: f64,
    /// The mean miss (mm) over the readings not missed.
    pub mean_mm: f64,
    /// The 99th percentile of the miss over all readings (mm).
    pub p99_mm: f64,
}

impl InverseCheck {
    /// Share of the checked readings that [`Self::missed`].
    pub fn missed_share(&self) -> f64 {
        self.missed as f64 / self.points.max(1) as f64
    }

    /// Whether the misses are few enough for the field to be written
    /// with a warning ([`MAX_MISSED_SHARE`]).
    pub fn acceptable(&self) -> bool {
        self.missed_share() <= MAX_MISSED_SHARE
    }
}

/// The largest share of the fitted region's readings an inverse field
/// may miss and still be written without `--allow-misses` (with a
/// warning naming them): near metal a model typically folds space in a
/// few spots at the region's edge (0.004-0.01% of the readings on the
/// simulator's harder field), which should not cost the whole export.
pub const MAX_MISSED_SHARE: f64 = 0.001;

/// [`InverseCheck`] of the inverse field `inverse` of `model`.
pub fn check_inverse(model: &DistortionModel, inverse: &DisplacementGrid) -> Result<InverseCheck, GridError> {
    let c = Correction { model };
    let readings = region_readings(model)?;
    // per reading: the miss, whether the map folds there, and the other
    // reading the field gives where that one corrects to the same place
    let per_point: Vec<(f64, bool, Option<[f64; 3]>)> = parallel_map(readings.len(), |i| {
        let m = readings[i];
        let t = c.limited(m);
        let back = interpolate_lps(inverse, transmitter_to_lps(t))
            .map(|d| std::array::from_fn::<f64, 3, _>(|a| t[a] + lps_to_transmitter(d)[a]));
        let miss = back.map_or(f64::INFINITY, |b| norm(std::array::from_fn(|a| b[a] - m[a])));
        let other = back.filter(|&b| {
            let tb = c.limited(b);
            miss > INVERSE_MISS_MM && norm(std::array::from_fn(|a| tb[a] - t[a])) <= 0.1 * INVERSE_MISS_MM
        });
        let folded = determinant(c.jacobian(m, 0.25 * CHECK_SPACING_MM)) <= 0.0;
        (miss, folded, other)
    });
    let mut check = InverseCheck {
        points: readings.len(),
        folded: 0,
        missed: 0,
        beyond_tolerance: 0,
        ambiguous: 0,
        ambiguous_example: None,
        worst_mm: 0.0,
        worst_at_mm: [f64::NAN; 3],
        held_mm: 0.0,
        mean_mm: 0.0,
        p99_mm: f64::NAN,
    };
    let mut sum = 0.0;
    for (&m, &(miss, folded, other)) in readings.iter().zip(&per_point) {
        check.folded += usize::from(folded);
        if let Some(b) = other {
            check.ambiguous += 1;
            let apart = |(a, b): ([f64; 3], [f64; 3])| norm(std::array::from_fn(|x| a[x] - b[x]));
            if check.ambiguous_example.is_none_or(|e| apart(e) < apart((m, b))) {
                check.ambiguous_example = Some((m, b));
            }
        }
        check.missed += usize::from(beyond(miss, INVERSE_MISS_MM));
        check.beyond_tolerance += usize::from(beyond(miss, AUTO_TOLERANCE_MM));
        if miss <= INVERSE_MISS_MM {
            sum += miss;
            check.held_mm = check.held_mm.max(miss);
        }
        if beyond(miss, check.worst_mm) {
            check.worst_mm = miss;
            check.worst_at_mm = m;
        }
    }
    check.mean_mm = sum / (readings.len() - check.missed).max(1) as f64;
    let mut misses: Vec<f64> = per_point.iter().map(|p| p.0).collect();
    if !misses.is_empty() {
        let k = ((0.99 * misses.len() as f64).ceil() as usize).clamp(1, misses.len()) - 1;
        let (_, p99, _) = misses.select_nth_unstable_by(k, f64::total_cmp);
        check.p99_mm = *p99;
    }
    if readings.is_empty() {
        check.worst_mm = f64::NAN;
    }
    Ok(check)
}

/// The inverse grid without a given spacing: the coarsest of
/// [`AUTO_SPACINGS_MM`] whose [`check_inverse`] stays within
/// [`AUTO_TOLERANCE_MM`] everywhere; the refinement stops early when a
/// finer grid gains less than a quarter, both of the worst miss and of
/// the readings beyond the tolerance (a fold, which no grid mends), or
/// would exceed [`MAX_NODES`].
pub fn auto_inverse_grid(
    model: &DistortionModel,
    padding_mm: f64,
) -> Result<(DisplacementGrid, InverseCheck), GridError> {
    let mut best: Option<(DisplacementGrid, InverseCheck)> = None;
    for spacing in AUTO_SPACINGS_MM {
        let geometry = match inverse_geometry(model, padding_mm, spacing) {
            Ok(g) => g,
            Err(GridError::TooLarge { .. }) if best.is_some() => break,
            Err(e) => return Err(e),
        };
        debug_assert!(geometry.nodes() <= MAX_NODES);
        let grid = sample_inverse(model, geometry);
        let check = check_inverse(model, &grid)?;
        let done = check.worst_mm <= AUTO_TOLERANCE_MM || check.worst_mm.is_nan();
        let gained = best.as_ref().is_none_or(|(_, b)| {
            check.worst_mm < 0.75 * b.worst_mm
                || (check.beyond_tolerance as f64) < 0.75 * b.beyond_tolerance as f64
        });
        if !gained {
            break;
        }
        best = Some((grid, check));
        if done {
            break;
        }
    }
    best.ok_or(GridError::Spacing(f64::NAN))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::core::basis::{Normalisation, exponents};
    use crate::core::coverage::TargetVolume;
    use crate::core::model::{PolynomialField, VectorField};

    /// A model over the default 200 x 200 x 20 mm volume at (0, 0, 200)
    /// whose position correction is the polynomial `term(exponents)` in
    /// coordinates normalised by (100, 100, 10) mm; the whole volume is
    /// its region.
    fn polynomial_model(degree: u32, term: impl Fn([u32; 3]) -> [f64; 3]) -> DistortionModel {
        let normalisation = Normalisation {
            centre_mm: [0.0, 0.0, 200.0],
            half_extent_mm: [100.0, 100.0, 10.0],
        };
        let volume = TargetVolume {
            centre_mm: [0.0, 0.0, 200.0],
            size_mm: TargetVolume::DEFAULT_SIZE_MM,
        };
        DistortionModel {
            position: VectorField::Polynomial(PolynomialField {
                degree,
                normalisation,
                coefficients: exponents(degree).into_iter().map(term).collect(),
            }),
            orientation: VectorField::Polynomial(PolynomialField {
                degree: 0,
                normalisation,
                coefficients: vec![[0.0; 3]],
            }),
            region: SampledRegion::whole(volume),
        }
    }

    #[test]
    fn a_stretch_that_fixed_point_steps_cannot_invert_is_inverted_exactly() {
        // c = (1.5 x, 0, -0.6 (z - 200)): correct(m) = (2.5 x, y, 200 + 0.4 (z - 200)),
        // a stretch by 2.5 (m = t - c(m) diverges: |dc/dx| = 1.5 > 1)
        // and a compression by 0.4
        let model = polynomial_model(1, |e| match e {
            [1, 0, 0] => [150.0, 0.0, 0.0],
            [0, 0, 1] => [0.0, 0.0, -6.0],
            _ => [0.0; 3],
        });
        let geometry = inverse_geometry(&model, 5.0, 2.0).unwrap();
        let grid = sample_inverse(&model, geometry);
        // hand-computed: the reading corrected to t is (t_x / 2.5, t_y, 200 + (t_z - 200) / 0.4)
        let mut checked = 0;
        for n in nodes(geometry) {
            let t = lps_to_transmitter(geometry.node_lps_mm(n));
            let m = [t[0] / 2.5, t[1], 200.0 + (t[2] - 200.0) / 0.4];
            if !model.region.inside(m) {
                continue;
            }
            let d = lps_to_transmitter(
                grid.values_lps_mm[n[0] + geometry.dims[0] * (n[1] + geometry.dims[1] * n[2])],
            );
            for a in 0..3 {
                assert!((t[a] + d[a] - m[a]).abs() < 1e-6, "node {n:?}: {d:?} vs {m:?}");
            }
            checked += 1;
        }
        assert!(checked > 1000, "{checked}");
        // a linear map interpolates exactly: nothing missed, nothing folded
        let check = check_inverse(&model, &grid).unwrap();
        assert!(check.points > 10_000, "{check:?}");
        assert_eq!(
            (check.missed, check.folded, check.ambiguous),
            (0, 0, 0),
            "{check:?}"
        );
        assert!(check.worst_mm < 1e-6, "{check:?}");
    }

    #[test]
    fn a_fold_is_found_with_two_readings_corrected_to_one_place() {
        // c_x = -k (x / 100)^3, k = 1e6 / (3 * 80^2): correct(m)_x = x -
        // k x^3 / 1e6 turns back at |x| = 80 mm (f(80) = 53.3, f(100) =
        // 47.9): readings beyond it correct to where readings at 58-80 mm do
        let k = 1e6 / (3.0 * 6400.0);
        let model = polynomial_model(3, |e| match e {
            [3, 0, 0] => [-k, 0.0, 0.0],
            _ => [0.0; 3],
        });
        let (grid, check) = auto_inverse_grid(&model, 5.0).unwrap();
        assert!(check.missed > 0 && check.ambiguous > 0, "{check:?}");
        // det = 1 - 3 k x^2 / 1e6 <= 0 beyond 80 mm: 20% of the width
        let share = check.folded as f64 / check.points as f64;
        assert!((share - 0.2).abs() < 0.03, "{share} {check:?}");
        let (a, b) = check.ambiguous_example.unwrap();
        let f = |x: f64| x - k * x.powi(3) / 1e6;
        assert!(
            (f(a[0]) - f(b[0])).abs() < 0.05 && (a[0] - b[0]).abs() > 10.0,
            "{a:?} {b:?}"
        );
        assert!(
            (a[1] - b[1]).abs() < 1e-6 && (a[2] - b[2]).abs() < 1e-6,
            "{a:?} {b:?}"
        );
        // where no other reading shares the place, nor one a cell away
        // (|f| < 47.9 less two cells), the inverse holds: these readings
        // come back within 0.05 mm
        let c = Correction { model: &model };
        assert!(grid.geometry.spacing_mm <= 2.0);
        for x in [-50.0, -31.0, 0.5, 17.0, 49.0] {
            let m = [x, 12.0, 203.0];
            let t = c.limited(m);
            let d = lps_to_transmitter(interpolate_lps(&grid, transmitter_to_lps(t)).unwrap());
            let miss = norm(std::array::from_fn(|k| t[k] + d[k] - m[k]));
            assert!(miss < 0.05, "x {x}: {miss}");
        }
    }
}
