//! The one coverage definition of the wizard, the same the fit report uses
//! (`FitReport::coverage_fraction`): the fraction of the target volume that
//! lies inside the region of the rod's true positions, i.e. voxels holding
//! data or bracketed by data on every side ([`SampledRegion::occupancy_of`]
//! with the default [`RegionOptions`]). Live (per sweep and both sweeps
//! together), results and report all show this number.

use crate::core::coverage::{CoverageGrid, RegionOptions, SampledRegion, TargetVolume};

/// Coverage at which a single sweep counts as done (each sweep is fitted on
/// its own by the two-fold cross-validation, so each must span the volume).
pub const SWEEP_DONE_COVERAGE: f64 = 0.6;
/// Coverage of both sweeps together at which sweep V' counts as done.
pub const COMBINED_DONE_COVERAGE: f64 = 0.75;

/// Coverage of the target volume by a set of true positions (mm,
/// transmitter frame), with the per-cell detail for the live map.
#[derive(Debug, Clone, PartialEq)]
pub struct Coverage {
    /// Fraction of the volume inside the sampled region (as in the report).
    pub fraction: f64,
    /// Per cell of the map's grid (same indexing as [`CoverageGrid`]), the
    /// fraction of that cell inside the sampled region.
    pub cells_inside: Vec<f32>,
}

impl Coverage {
    /// Nothing covered yet.
    pub fn empty(grid: &CoverageGrid) -> Self {
        Self {
            fraction: 0.0,
            cells_inside: vec![0.0; grid.counts.len()],
        }
    }

    /// Coverage of `points_mm`, the cells laid out as `grid`'s.
    pub fn of(points_mm: &[[f64; 3]], grid: &CoverageGrid) -> Self {
        let volume = grid.volume;
        let region = SampledRegion::occupancy_of(points_mm, volume, &RegionOptions::default());
        let fraction = if points_mm.is_empty() {
            0.0
        } else {
            region.fraction_inside(&volume)
        };
        Self {
            fraction,
            cells_inside: cells_inside(&region, grid),
        }
    }
}

/// The report's coverage fraction of a set of true positions.
pub fn coverage_fraction(points_mm: &[[f64; 3]], volume: &TargetVolume) -> f64 {
    if points_mm.is_empty() {
        return 0.0;
    }
    SampledRegion::occupancy_of(points_mm, *volume, &RegionOptions::default()).fraction_inside(volume)
}

/// For each map cell, the fraction of a lattice of region-voxel-sized steps
/// within it that lies inside the region.
fn cells_inside(region: &SampledRegion, grid: &CoverageGrid) -> Vec<f32> {
    let [nx, ny, nz] = grid.cells;
    let v = grid.volume;
    let step = region.voxel_mm().max(1e-6);
    let cell: [f64; 3] = std::array::from_fn(|a| v.size_mm[a] / grid.cells[a].max(1) as f64);
    let sub: [usize; 3] = std::array::from_fn(|a| ((cell[a] / step).round() as usize).clamp(1, 8));
    let mut out = vec![0.0f32; nx * ny * nz];
    for iz in 0..nz {
        for iy in 0..ny {
            for ix in 0..nx {
                let idx = [ix, iy, iz];
                let lo: [f64; 3] =
                    std::array::from_fn(|a| v.centre_mm[a] - 0.5 * v.size_mm[a] + idx[a] as f64 * cell[a]);
                let (mut n, mut n_in) = (0usize, 0usize);
                for kz in 0..sub[2] {
                    for ky in 0..sub[1] {
                        for kx in 0..sub[0] {
                            let k = [kx, ky, kz];
                            let p = std::array::from_fn(|a| {
                                lo[a] + (k[a] as f64 + 0.5) * cell[a] / sub[a] as f64
                            });
                            n += 1;
                            n_in += usize::from(region.inside(p));
                        }
                    }
                }
                out[ix + nx * (iy + ny * iz)] = n_in as f32 / n.max(1) as f32;
            }
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_filled_half_of_the_volume_covers_half_of_it() {
        let volume = TargetVolume {
            centre_mm: [0.0, 0.0, 0.0],
            size_mm: [200.0, 200.0, 20.0],
        };
        let grid = CoverageGrid::new(volume, CoverageGrid::DEFAULT_CELL_MM);
        // a dense raster over x < 0 (2 mm steps, both z layers)
        let mut pts = vec![];
        for ix in 0..50 {
            for iy in 0..100 {
                for z in [-5.0, 5.0] {
                    pts.push([-100.0 + 2.0 * ix as f64 + 1.0, -100.0 + 2.0 * iy as f64 + 1.0, z]);
                }
            }
        }
        let c = Coverage::of(&pts, &grid);
        // half, plus the guard's margin of 5 mm beyond the data (a 10 mm voxel
        // whose centre lies within it counts)
        assert!((0.5..=0.56).contains(&c.fraction), "{}", c.fraction);
        assert!((coverage_fraction(&pts, &volume) - c.fraction).abs() < 1e-12);
        // left cells inside, right cells outside
        let [nx, _, _] = grid.cells;
        assert_eq!(c.cells_inside[0], 1.0);
        assert_eq!(c.cells_inside[nx - 1], 0.0);
        assert_eq!(Coverage::of(&[], &grid).fraction, 0.0);
    }
}
