//! The model's position correction sampled on a regular grid, as an ITK /
//! 3D Slicer displacement field needs it (`emcal export-field`). Pure
//! numerics: the file writers are in `io::displacement_field`.
//!
//! Conventions of the grid (docs/FORMATS.md, "Displacement field"):
//!
//! - **Space**: LPS (left-posterior-superior), ITK's physical space. The EM
//!   transmitter frame is taken as Slicer's RAS (as Slicer does with tool
//!   poses streamed over OpenIGTLink), so a transmitter-frame point
//!   `(x, y, z)` is the LPS point `(-x, -y, z)`, and so is a displacement.
//! - **Meaning**: at the node whose LPS position is that of a *measured* EM
//!   position `p`, the vector is `correct(p) - p`, the displacement
//!   `emcal correct` applies there. The field maps measured positions to
//!   corrected ones: what ITK's `DisplacementFieldTransform::TransformPoint`
//!   computes, and what 3D Slicer calls a "modeling" transform (its
//!   transform *to* parent).
//! - **The guard's limiter** holds the correction outside the fitted region
//!   to what the model does at the region's edge, a kink (and, where the
//!   nearest sampled voxel changes, a step) that a grid interpolated
//!   linearly cannot follow. So that every point inside the region is
//!   interpolated from the model itself, nodes next to an inside node (in
//!   the 3 x 3 x 3 block around it) carry the model's own, unlimited value;
//!   the limiter applies from there on. Every cell that meets an inside
//!   voxel then has only such corners (a 10 mm voxel is larger than a
//!   cell, so a cell meeting it has a corner in it).
//! - **Layout**: identity direction, isotropic spacing, origin at the LPS
//!   lower corner, x (L) fastest, then y (P), then z (S).
//!
//! The orientation correction is not in the field: a displacement field
//! moves points, it cannot turn a tool.

use crate::core::coverage::TargetVolume;
use crate::core::model::DistortionModel;
use crate::core::pose::Pose;

/// Default margin around the model's volume (mm).
pub const DEFAULT_PADDING_MM: f64 = 20.0;
/// Node spacings tried, coarsest first, when none is given ([`auto_grid`]).
pub const AUTO_SPACINGS_MM: [f64; 3] = [2.0, 1.0, 0.5];
/// The largest interpolation error inside the fitted region (mm) at which
/// [`auto_grid`] stops refining.
pub const AUTO_TOLERANCE_MM: f64 = 0.03;
/// Most grid nodes an export may have (600 MB of 32-bit floats, 1.2 GB
/// of doubles in memory at 50 M).
pub const MAX_NODES: usize = 50_000_000;

/// A transmitter-frame point or vector in LPS (x and y flipped).
#[inline]
pub fn transmitter_to_lps(v: [f64; 3]) -> [f64; 3] {
    [-v[0], -v[1], v[2]]
}

/// An LPS point or vector in the transmitter frame (the flip is its own inverse).
#[inline]
pub fn lps_to_transmitter(v: [f64; 3]) -> [f64; 3] {
    transmitter_to_lps(v)
}

/// Where the nodes of a grid lie (LPS, mm).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GridGeometry {
    /// LPS position of node (0, 0, 0), the lower corner.
    pub origin_lps_mm: [f64; 3],
    /// Node spacing, the same along every axis.
    pub spacing_mm: f64,
    /// Nodes along L, P, S.
    pub dims: [usize; 3],
}

impl GridGeometry {
    /// Number of nodes.
    pub fn nodes(&self) -> usize {
        self.dims.iter().product()
    }

    /// LPS position of node `(i, j, k)`.
    pub fn node_lps_mm(&self, idx: [usize; 3]) -> [f64; 3] {
        std::array::from_fn(|a| self.origin_lps_mm[a] + idx[a] as f64 * self.spacing_mm)
    }
}

/// A sampled displacement field: one LPS vector per node, x fastest.
#[derive(Debug, Clone, PartialEq)]
pub struct DisplacementGrid {
    pub geometry: GridGeometry,
    /// `values_lps_mm[i + dims[0] * (j + dims[1] * k)]`.
    pub values_lps_mm: Vec<[f64; 3]>,
}

/// Why a grid cannot be made.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum GridError {
    #[error("--spacing-mm must be a positive finite number of mm, got {0}")]
    Spacing(f64),
    #[error("--padding-mm must be a finite number of mm >= 0, got {0}")]
    Padding(f64),
    #[error(
        "the grid would have {nodes} nodes (more than {MAX_NODES}); choose a larger --spacing-mm or a smaller --padding-mm"
    )]
    TooLarge { nodes: usize },
    #[error("the model's volume is not finite")]
    NonFinite,
}

/// The box (transmitter frame, mm) an export covers: the model's target
/// volume and the bounding box of the measured positions it was fitted
/// on, together, grown by `padding_mm` on every side. Measured positions
/// sit off the true ones by the distortion, so both are needed.
pub fn export_box(model: &DistortionModel, padding_mm: f64) -> ([f64; 3], [f64; 3]) {
    let TargetVolume { centre_mm, size_mm } = model.region.volume;
    let (blo, bhi) = model.region.bounds_mm();
    let lo = std::array::from_fn(|a| {
        let v = centre_mm[a] - 0.5 * size_mm[a];
        (if blo[a].is_finite() { v.min(blo[a]) } else { v }) - padding_mm
    });
    let hi = std::array::from_fn(|a| {
        let v = centre_mm[a] + 0.5 * size_mm[a];
        (if bhi[a].is_finite() { v.max(bhi[a]) } else { v }) + padding_mm
    });
    (lo, hi)
}

/// Nodes every `spacing_mm` covering the transmitter-frame box `lo..hi`,
/// in LPS.
pub fn grid_over(lo: [f64; 3], hi: [f64; 3], spacing_mm: f64) -> Result<GridGeometry, GridError> {
    if !(spacing_mm.is_finite() && spacing_mm > 0.0) {
        return Err(GridError::Spacing(spacing_mm));
    }
    if !lo.iter().chain(&hi).all(|v| v.is_finite()) {
        return Err(GridError::NonFinite);
    }
    let (a, b) = (transmitter_to_lps(lo), transmitter_to_lps(hi));
    let lps_lo: [f64; 3] = std::array::from_fn(|i| a[i].min(b[i]));
    let lps_hi: [f64; 3] = std::array::from_fn(|i| a[i].max(b[i]));
    let mut dims = [0usize; 3];
    let mut nodes: f64 = 1.0;
    for i in 0..3 {
        let n = ((lps_hi[i] - lps_lo[i]) / spacing_mm - 1e-9).ceil().max(0.0) + 1.0;
        nodes *= n;
        if nodes > MAX_NODES as f64 {
            return Err(GridError::TooLarge {
                nodes: nodes.min(usize::MAX as f64) as usize,
            });
        }
        dims[i] = n as usize;
    }
    Ok(GridGeometry {
        origin_lps_mm: lps_lo,
        spacing_mm,
        dims,
    })
}

/// The displacement `emcal correct` applies at the measured position `p`
/// (transmitter frame, mm): `correct(p) - p`, limiter included.
pub fn correction_at(model: &DistortionModel, p_mm: [f64; 3]) -> [f64; 3] {
    let pose = Pose::translation(p_mm[0], p_mm[1], p_mm[2]);
    let c = model.correct(&pose).receiver_in_transmitter.translation.vector;
    [c.x - p_mm[0], c.y - p_mm[1], c.z - p_mm[2]]
}

/// The model's own displacement at `p`, without the limiter.
fn unlimited_at(model: &DistortionModel, p_mm: [f64; 3]) -> [f64; 3] {
    let pose = Pose::translation(p_mm[0], p_mm[1], p_mm[2]);
    let c = model
        .correct_unlimited(&pose)
        .receiver_in_transmitter
        .translation
        .vector;
    [c.x - p_mm[0], c.y - p_mm[1], c.z - p_mm[2]]
}

/// Sample the model's position correction on `geometry` (LPS vectors):
/// the limited correction of `emcal correct`, but the model's own value
/// at nodes next to the fitted region (module doc).
pub fn sample(model: &DistortionModel, geometry: GridGeometry) -> DisplacementGrid {
    let position = |n: [usize; 3]| lps_to_transmitter(geometry.node_lps_mm(n));
    let inside: Vec<bool> = nodes(geometry)
        .map(|n| model.region.inside(position(n)))
        .collect();
    let near = near_inside(geometry, &inside);
    let values_lps_mm = nodes(geometry)
        .zip(near)
        .map(|(n, near)| {
            let p = position(n);
            transmitter_to_lps(if near {
                unlimited_at(model, p)
            } else {
                correction_at(model, p)
            })
        })
        .collect();
    DisplacementGrid {
        geometry,
        values_lps_mm,
    }
}

/// The node indices of `geometry`, x fastest, then y, then z.
pub(crate) fn nodes(geometry: GridGeometry) -> impl Iterator<Item = [usize; 3]> {
    let [nx, ny, nz] = geometry.dims;
    (0..nz).flat_map(move |k| (0..ny).flat_map(move |j| (0..nx).map(move |i| [i, j, k])))
}

/// For every node, whether it or a node of the 3 x 3 x 3 block around it
/// is `inside` (module doc, "The guard's limiter").
pub(crate) fn near_inside(geometry: GridGeometry, inside: &[bool]) -> Vec<bool> {
    let [nx, ny, nz] = geometry.dims;
    let index = |i: usize, j: usize, k: usize| i + nx * (j + ny * k);
    nodes(geometry)
        .map(|[i, j, k]| {
            (k.saturating_sub(1)..(k + 2).min(nz)).any(|c| {
                (j.saturating_sub(1)..(j + 2).min(ny))
                    .any(|b| (i.saturating_sub(1)..(i + 2).min(nx)).any(|a| inside[index(a, b, c)]))
            })
        })
        .collect()
}

/// [`export_box`] with `padding_mm` checked (finite, >= 0).
pub(crate) fn padded_export_box(
    model: &DistortionModel,
    padding_mm: f64,
) -> Result<([f64; 3], [f64; 3]), GridError> {
    if !(padding_mm.is_finite() && padding_mm >= 0.0) {
        return Err(GridError::Padding(padding_mm));
    }
    Ok(export_box(model, padding_mm))
}

/// The whole export grid of a model: [`export_box`] + [`grid_over`] + [`sample`].
pub fn displacement_grid(
    model: &DistortionModel,
    padding_mm: f64,
    spacing_mm: f64,
) -> Result<DisplacementGrid, GridError> {
    let (lo, hi) = padded_export_box(model, padding_mm)?;
    Ok(sample(model, grid_over(lo, hi, spacing_mm)?))
}

/// How far linear interpolation of the grid strays from the model inside
/// the fitted region (mm): the largest difference, over the cells whose
/// centre lies inside, between `emcal correct`'s displacement at the
/// centre and the mean of the cell's eight corners (what a trilinear
/// interpolator gives there, where its error is largest). 0 without
/// such cells.
pub fn interpolation_error_mm(model: &DistortionModel, grid: &DisplacementGrid) -> f64 {
    let g = &grid.geometry;
    let [nx, ny, nz] = g.dims;
    let mut worst: f64 = 0.0;
    for k in 0..nz.saturating_sub(1) {
        for j in 0..ny.saturating_sub(1) {
            for i in 0..nx.saturating_sub(1) {
                let lps: [f64; 3] =
                    std::array::from_fn(|a| g.origin_lps_mm[a] + ([i, j, k][a] as f64 + 0.5) * g.spacing_mm);
                let p = lps_to_transmitter(lps);
                if !model.region.inside(p) {
                    continue;
                }
                let mut mean = [0.0; 3];
                for c in 0..8 {
                    let (a, b, d) = (i + (c & 1), j + ((c >> 1) & 1), k + ((c >> 2) & 1));
                    let v = grid.values_lps_mm[a + nx * (b + ny * d)];
                    (0..3).for_each(|x| mean[x] += v[x] / 8.0);
                }
                let want = transmitter_to_lps(correction_at(model, p));
                let e = (0..3).map(|x| (mean[x] - want[x]).powi(2)).sum::<f64>().sqrt();
                worst = worst.max(e);
            }
        }
    }
    worst
}

/// The trilinear interpolation of `grid` at the LPS point `lps` (what
/// ITK's displacement-field transform computes between nodes); `None`
/// outside the grid's nodes.
pub fn interpolate_lps(grid: &DisplacementGrid, lps: [f64; 3]) -> Option<[f64; 3]> {
    let g = &grid.geometry;
    let [nx, ny, _] = g.dims;
    let mut base = [0usize; 3];
    let mut frac = [0.0; 3];
    for a in 0..3 {
        let u = (lps[a] - g.origin_lps_mm[a]) / g.spacing_mm;
        let last = (g.dims[a] - 1) as f64;
        if !(u >= 0.0 && u <= last) {
            return None;
        }
        // the last node's cell is the one before it
        let i = (u.floor() as usize).min(g.dims[a].saturating_sub(2));
        base[a] = i;
        frac[a] = u - i as f64;
    }
    let mut v = [0.0; 3];
    for c in 0..8usize {
        let off = [c & 1, (c >> 1) & 1, (c >> 2) & 1];
        let idx: [usize; 3] = std::array::from_fn(|a| (base[a] + off[a]).min(g.dims[a] - 1));
        let w: f64 = (0..3)
            .map(|a| if off[a] == 1 { frac[a] } else { 1.0 - frac[a] })
            .product();
        if w == 0.0 {
            continue;
        }
        let node = grid.values_lps_mm[idx[0] + nx * (idx[1] + ny * idx[2])];
        (0..3).for_each(|x| v[x] += w * node[x]);
    }
    Some(v)
}

/// The export grid without a given spacing: the coarsest of
/// [`AUTO_SPACINGS_MM`] whose [`interpolation_error_mm`] is at most
/// [`AUTO_TOLERANCE_MM`] (or the finest that stays within [`MAX_NODES`]),
/// with that error.
pub fn auto_grid(model: &DistortionModel, padding_mm: f64) -> Result<(DisplacementGrid, f64), GridError> {
    let mut best: Option<(DisplacementGrid, f64)> = None;
    for spacing in AUTO_SPACINGS_MM {
        let grid = match displacement_grid(model, padding_mm, spacing) {
            Ok(g) => g,
            Err(GridError::TooLarge { .. }) if best.is_some() => break,
            Err(e) => return Err(e),
        };
        let error = interpolation_error_mm(model, &grid);
        best = Some((grid, error));
        if error <= AUTO_TOLERANCE_MM {
            break;
        }
    }
    best.ok_or(GridError::Spacing(f64::NAN))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_grid_covers_the_box_in_lps_with_hand_computed_corners() {
        // transmitter box x -10..10, y 0..5, z 100..103 at 2 mm
        let g = grid_over([-10.0, 0.0, 100.0], [10.0, 5.0, 103.0], 2.0).unwrap();
        // L = -x: -10..10; P = -y: -5..0; S = z
        assert_eq!(g.origin_lps_mm, [-10.0, -5.0, 100.0]);
        // 20/2+1 = 11; 5/2 -> 3 steps -> 4 nodes; 3/2 -> 2 steps -> 3 nodes
        assert_eq!(g.dims, [11, 4, 3]);
        assert_eq!(g.node_lps_mm([10, 3, 2]), [10.0, 1.0, 104.0]);
    }

    #[test]
    fn absurd_grids_are_refused() {
        assert_eq!(grid_over([0.0; 3], [1.0; 3], 0.0), Err(GridError::Spacing(0.0)));
        assert!(matches!(
            grid_over([0.0; 3], [1.0e4; 3], 0.5),
            Err(GridError::TooLarge { .. })
        ));
        assert_eq!(grid_over([f64::NAN; 3], [1.0; 3], 1.0), Err(GridError::NonFinite));
    }
}
