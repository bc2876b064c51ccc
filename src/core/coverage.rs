//! Coverage of the target volume (voxel occupancy, for the live map and the
//! report) and the extrapolation guard of a fitted model: which measured
//! positions lie in the region the model was fitted on, and how corrections
//! outside it are limited so they cannot explode (pattern A of the paper).

use serde::{Deserialize, Serialize};

/// The box the operator means to calibrate (mm, transmitter frame).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct TargetVolume {
    pub centre_mm: [f64; 3],
    pub size_mm: [f64; 3],
}

impl TargetVolume {
    /// The paper's volume: 200 x 200 x 20 mm.
    pub const DEFAULT_SIZE_MM: [f64; 3] = [200.0, 200.0, 20.0];
}

/// Voxel occupancy counts of a target volume, updated sample by sample
/// (the live coverage map) or built from a set of points (the report).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CoverageGrid {
    pub volume: TargetVolume,
    /// Cells along x, y, z.
    pub cells: [usize; 3],
    /// Counts, x fastest: index = ix + cells[0] * (iy + cells[1] * iz).
    pub counts: Vec<u32>,
}

impl CoverageGrid {
    /// Default cell size of the coverage map (mm); the z extent of a thin
    /// volume is split into at least 2 layers.
    pub const DEFAULT_CELL_MM: f64 = 20.0;

    pub fn new(volume: TargetVolume, cell_mm: f64) -> Self {
        let cells = volume.size_mm.map(|s| ((s / cell_mm).round() as usize).max(2));
        Self {
            volume,
            cells,
            counts: vec![0; cells[0] * cells[1] * cells[2]],
        }
    }

    /// Cell index of a position, or None if outside the volume.
    pub fn cell_of(&self, p_mm: [f64; 3]) -> Option<usize> {
        let mut idx = [0usize; 3];
        for a in 0..3 {
            let lo = self.volume.centre_mm[a] - 0.5 * self.volume.size_mm[a];
            let f = (p_mm[a] - lo) / self.volume.size_mm[a];
            if !(0.0..1.0).contains(&f) {
                return None;
            }
            idx[a] = ((f * self.cells[a] as f64) as usize).min(self.cells[a] - 1);
        }
        Some(idx[0] + self.cells[0] * (idx[1] + self.cells[1] * idx[2]))
    }

    /// Count one sample; returns false if it lies outside the volume.
    pub fn add(&mut self, p_mm: [f64; 3]) -> bool {
        match self.cell_of(p_mm) {
            Some(i) => {
                self.counts[i] = self.counts[i].saturating_add(1);
                true
            }
            None => false,
        }
    }

    /// Fraction of cells holding at least `min_count` samples.
    pub fn fraction_covered(&self, min_count: u32) -> f64 {
        let n = self.counts.iter().filter(|&&c| c >= min_count).count();
        n as f64 / self.counts.len().max(1) as f64
    }
}

/// The region a model was fitted on (its extrapolation guard), serialised in
/// the model file.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SampledRegion {
    pub volume: TargetVolume,
}
