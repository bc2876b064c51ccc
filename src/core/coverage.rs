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
    /// Counts, x fastest: `index = ix + cells[0] * (iy + cells[1] * iz)`.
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

impl CoverageGrid {
    /// The grid of a finished set of points (e.g. for the fit report).
    pub fn from_points(volume: TargetVolume, cell_mm: f64, points_mm: &[[f64; 3]]) -> Self {
        let mut g = Self::new(volume, cell_mm);
        for p in points_mm {
            g.add(*p);
        }
        g
    }
}

/// How a [`SampledRegion`] is built from the fitted points.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct RegionOptions {
    /// Edge of the cubic voxels (mm).
    pub voxel_mm: f64,
    /// Points a voxel needs to count as sampled (1 keeps stray samples).
    pub min_count: u32,
    /// Also count the 26 neighbours of every sampled voxel as sampled.
    pub dilate: bool,
    /// Gap filling (voxels): an unsampled voxel also counts as inside when,
    /// within a cube of this radius around it, there are sampled voxels on
    /// both sides of it along every axis (it is *bracketed* by data, so the
    /// model interpolates there). This fills the gaps between neighbouring
    /// passes of a sweep (up to about `2 r * voxel_mm`) and the wander of a
    /// thin sweep in depth, without growing the region outward or widening
    /// a single line. 0 = none.
    pub fill_radius: usize,
}

impl Default for RegionOptions {
    fn default() -> Self {
        Self {
            voxel_mm: 10.0,
            min_count: 2,
            dilate: false,
            fill_radius: 3,
        }
    }
}

/// Largest number of voxels of a region grid; coarser voxels are used when
/// the points spread further (keeps model files and memory bounded).
pub const MAX_REGION_VOXELS: usize = 1 << 20;

/// The region a model was fitted on (its extrapolation guard), serialised in
/// the model file: a voxel occupancy of the fitted (measured) positions on a
/// grid around their bounding box. A measured position is *inside* when its
/// voxel is sampled. Outside, [`SampledRegion::limit`] moves the point where
/// the fields are evaluated to the nearest sampled voxel, so a correction
/// there is one the model makes at the edge of its data, never a polynomial
/// extrapolated into the void.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(try_from = "RegionData", into = "RegionData")]
pub struct SampledRegion {
    /// The target volume the operator meant to calibrate.
    pub volume: TargetVolume,
    voxel_mm: f64,
    origin_mm: [f64; 3],
    dims: [usize; 3],
    occupancy: Vec<u8>,
    bounds_min_mm: [f64; 3],
    bounds_max_mm: [f64; 3],
    /// Derived, not serialised: for every voxel, the index of the nearest
    /// sampled voxel (empty when none is sampled).
    nearest: Vec<u32>,
}

/// The serialised form of a [`SampledRegion`] (plain numbers and arrays).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RegionData {
    pub volume: TargetVolume,
    /// Voxel edge (mm).
    pub voxel_mm: f64,
    /// Lower corner of voxel (0, 0, 0) (mm, transmitter frame).
    pub origin_mm: [f64; 3],
    /// Voxels along x, y, z.
    pub dims: [usize; 3],
    /// 1 = sampled, 0 = not; x fastest: `index = ix + dims[0] * (iy + dims[1] * iz)`.
    pub occupancy: Vec<u8>,
    /// Bounding box of the fitted positions (mm).
    pub bounds_min_mm: [f64; 3],
    pub bounds_max_mm: [f64; 3],
}

impl TryFrom<RegionData> for SampledRegion {
    type Error = String;
    fn try_from(d: RegionData) -> Result<Self, String> {
        if !(d.voxel_mm.is_finite() && d.voxel_mm > 0.0) {
            return Err(format!("voxel_mm must be positive, got {}", d.voxel_mm));
        }
        let finite = |a: &[f64; 3]| a.iter().all(|v| v.is_finite());
        if !(finite(&d.origin_mm) && finite(&d.bounds_min_mm) && finite(&d.bounds_max_mm)) {
            return Err("non-finite region origin or bounds".into());
        }
        let total = d.dims.iter().try_fold(1usize, |acc, &n| acc.checked_mul(n));
        match total {
            Some(t) if t <= MAX_REGION_VOXELS && d.dims.iter().all(|&n| n > 0) => {
                if d.occupancy.len() != t {
                    return Err(format!(
                        "occupancy has {} entries, dims {:?} need {t}",
                        d.occupancy.len(),
                        d.dims
                    ));
                }
            }
            _ => return Err(format!("region dims {:?} out of range", d.dims)),
        }
        if d.occupancy.iter().any(|&v| v > 1) {
            return Err("occupancy entries must be 0 or 1".into());
        }
        let mut r = SampledRegion {
            volume: d.volume,
            voxel_mm: d.voxel_mm,
            origin_mm: d.origin_mm,
            dims: d.dims,
            occupancy: d.occupancy,
            bounds_min_mm: d.bounds_min_mm,
            bounds_max_mm: d.bounds_max_mm,
            nearest: vec![],
        };
        r.nearest = r.nearest_table();
        Ok(r)
    }
}

impl From<SampledRegion> for RegionData {
    fn from(r: SampledRegion) -> Self {
        Self {
            volume: r.volume,
            voxel_mm: r.voxel_mm,
            origin_mm: r.origin_mm,
            dims: r.dims,
            occupancy: r.occupancy,
            bounds_min_mm: r.bounds_min_mm,
            bounds_max_mm: r.bounds_max_mm,
        }
    }
}

impl SampledRegion {
    /// The region of a set of fitted (measured) positions; non-finite
    /// points are ignored. With no finite point, nothing is inside.
    pub fn from_points(points_mm: &[[f64; 3]], volume: TargetVolume, options: &RegionOptions) -> Self {
        let mut r = Self::occupancy_of(points_mm, volume, options);
        r.nearest = r.nearest_table();
        r
    }

    /// The occupancy of [`Self::from_points`] without the limiter's
    /// nearest-voxel table (the costly part): `inside` is exact, while
    /// `limit` leaves every outside point where it is. For membership
    /// tests such as cross-validation's; never for a model.
    pub fn occupancy_of(points_mm: &[[f64; 3]], volume: TargetVolume, options: &RegionOptions) -> Self {
        let finite: Vec<[f64; 3]> = points_mm
            .iter()
            .copied()
            .filter(|p| p.iter().all(|v| v.is_finite()))
            .collect();
        let mut lo = [f64::INFINITY; 3];
        let mut hi = [f64::NEG_INFINITY; 3];
        for p in &finite {
            for a in 0..3 {
                lo[a] = lo[a].min(p[a]);
                hi[a] = hi[a].max(p[a]);
            }
        }
        if finite.is_empty() {
            lo = volume.centre_mm;
            hi = volume.centre_mm;
        }
        let fill = options.fill_radius.min(16);
        let margin = (1 + usize::from(options.dilate)) as f64;
        let mut voxel = if options.voxel_mm.is_finite() && options.voxel_mm > 0.0 {
            options.voxel_mm
        } else {
            RegionOptions::default().voxel_mm
        };
        let (origin, dims) = loop {
            let origin: [f64; 3] = std::array::from_fn(|a| lo[a] - margin * voxel);
            let dims: [usize; 3] =
                std::array::from_fn(|a| ((hi[a] - lo[a]) / voxel).floor() as usize + 1 + 2 * margin as usize);
            let total = dims.iter().try_fold(1usize, |acc, &n| acc.checked_mul(n));
            match total {
                Some(t) if t <= MAX_REGION_VOXELS => break (origin, dims),
                _ => voxel *= 2.0,
            }
        };
        let mut counts = vec![0u32; dims[0] * dims[1] * dims[2]];
        let mut r = SampledRegion {
            volume,
            voxel_mm: voxel,
            origin_mm: origin,
            dims,
            occupancy: vec![],
            bounds_min_mm: lo,
            bounds_max_mm: hi,
            nearest: vec![],
        };
        for p in &finite {
            if let Some(i) = r.voxel_of(*p) {
                counts[i] = counts[i].saturating_add(1);
            }
        }
        let min_count = options.min_count.max(1);
        let mut occ: Vec<u8> = counts.iter().map(|&c| u8::from(c >= min_count)).collect();
        if fill > 0 {
            occ = r.bracketed(&occ, fill);
        }
        if options.dilate {
            let base = occ.clone();
            for (i, _) in base.iter().enumerate().filter(|(_, v)| **v == 1) {
                let c = r.coords(i);
                r.for_each_neighbour(c, |j| occ[j] = 1);
            }
        }
        r.occupancy = occ;
        r
    }

    /// The whole target volume counted as sampled (every voxel inside):
    /// for models built by hand or from other tools, where no point set is
    /// known. `inside` is then "within the volume's box".
    pub fn whole(volume: TargetVolume) -> Self {
        let voxel = RegionOptions::default().voxel_mm;
        let dims = volume
            .size_mm
            .map(|s| ((s / voxel).ceil().max(1.0) as usize).min(100));
        let voxel_mm: [f64; 3] = std::array::from_fn(|a| volume.size_mm[a].max(1e-9) / dims[a] as f64);
        // cubic voxels: the largest per-axis size covers every axis
        let edge = voxel_mm.iter().cloned().fold(0.0, f64::max);
        let dims = volume.size_mm.map(|s| ((s / edge).ceil().max(1.0)) as usize);
        let lo: [f64; 3] = std::array::from_fn(|a| volume.centre_mm[a] - 0.5 * volume.size_mm[a]);
        let hi: [f64; 3] = std::array::from_fn(|a| volume.centre_mm[a] + 0.5 * volume.size_mm[a]);
        let mut r = SampledRegion {
            volume,
            voxel_mm: edge,
            origin_mm: lo,
            dims,
            occupancy: vec![1; dims[0] * dims[1] * dims[2]],
            bounds_min_mm: lo,
            bounds_max_mm: hi,
            nearest: vec![],
        };
        r.nearest = r.nearest_table();
        r
    }

    /// Voxel edge (mm).
    pub fn voxel_mm(&self) -> f64 {
        self.voxel_mm
    }

    /// Bounding box of the fitted positions (mm).
    pub fn bounds_mm(&self) -> ([f64; 3], [f64; 3]) {
        (self.bounds_min_mm, self.bounds_max_mm)
    }

    /// Number of sampled voxels.
    pub fn sampled_voxels(&self) -> usize {
        self.occupancy.iter().filter(|&&v| v == 1).count()
    }

    /// Lower corners of the sampled voxels (mm), e.g. to draw the region.
    pub fn sampled_voxel_corners(&self) -> impl Iterator<Item = [f64; 3]> + '_ {
        self.occupancy
            .iter()
            .enumerate()
            .filter(|(_, v)| **v == 1)
            .map(|(i, _)| self.corner(self.coords(i)))
    }

    fn coords(&self, i: usize) -> [usize; 3] {
        let [nx, ny, _] = self.dims;
        [i % nx, (i / nx) % ny, i / (nx * ny)]
    }

    fn index(&self, c: [usize; 3]) -> usize {
        c[0] + self.dims[0] * (c[1] + self.dims[1] * c[2])
    }

    fn corner(&self, c: [usize; 3]) -> [f64; 3] {
        std::array::from_fn(|a| self.origin_mm[a] + c[a] as f64 * self.voxel_mm)
    }

    /// Voxel of a point, or None outside the grid (or non-finite).
    #[inline]
    fn voxel_of(&self, p: [f64; 3]) -> Option<usize> {
        let mut c = [0usize; 3];
        for a in 0..3 {
            let f = (p[a] - self.origin_mm[a]) / self.voxel_mm;
            // NaN fails both comparisons; for f >= 0 truncation is floor
            // (and much cheaper than a libm call on baseline x86-64)
            if !(f >= 0.0 && f < self.dims[a] as f64) {
                return None;
            }
            c[a] = f as usize;
        }
        Some(self.index(c))
    }

    /// Voxels that are sampled or bracketed by sampled voxels along every
    /// axis within a cube of radius `radius` (see [`RegionOptions::fill_radius`]),
    /// using a summed-volume table for O(1) box counts.
    fn bracketed(&self, occ: &[u8], radius: usize) -> Vec<u8> {
        let [nx, ny, nz] = self.dims;
        let (sx, sy) = (nx + 1, ny + 1);
        let at = |x: usize, y: usize, z: usize| x + sx * (y + sy * z);
        let mut sum = vec![0u32; sx * sy * (nz + 1)];
        for z in 0..nz {
            for y in 0..ny {
                for x in 0..nx {
                    let v = u32::from(occ[self.index([x, y, z])]);
                    sum[at(x + 1, y + 1, z + 1)] =
                        v + sum[at(x, y + 1, z + 1)] + sum[at(x + 1, y, z + 1)] + sum[at(x + 1, y + 1, z)]
                            - sum[at(x, y, z + 1)]
                            - sum[at(x, y + 1, z)]
                            - sum[at(x + 1, y, z)]
                            + sum[at(x, y, z)];
                }
            }
        }
        // occupied voxels in the box lo..=hi (inclusive voxel coordinates)
        let count = |lo: [usize; 3], hi: [usize; 3]| -> i64 {
            let (a, b) = (lo, hi.map(|h| h + 1));
            let g = |x: usize, y: usize, z: usize| i64::from(sum[at(x, y, z)]);
            g(b[0], b[1], b[2]) - g(a[0], b[1], b[2]) - g(b[0], a[1], b[2]) - g(b[0], b[1], a[2])
                + g(a[0], a[1], b[2])
                + g(a[0], b[1], a[2])
                + g(b[0], a[1], a[2])
                - g(a[0], a[1], a[2])
        };
        (0..occ.len())
            .map(|i| {
                if occ[i] == 1 {
                    return 1;
                }
                let c = self.coords(i);
                let lo: [usize; 3] = std::array::from_fn(|a| c[a].saturating_sub(radius));
                let hi: [usize; 3] = std::array::from_fn(|a| (c[a] + radius).min(self.dims[a] - 1));
                let all_sides = (0..3).all(|a| {
                    let (mut l1, mut h1) = (lo, hi);
                    h1[a] = c[a];
                    l1[a] = lo[a];
                    let (mut l2, mut h2) = (lo, hi);
                    l2[a] = c[a];
                    h2[a] = hi[a];
                    count(l1, h1) > 0 && count(l2, h2) > 0
                });
                u8::from(all_sides)
            })
            .collect()
    }

    fn for_each_neighbour(&self, c: [usize; 3], mut f: impl FnMut(usize)) {
        for dz in -1i64..=1 {
            for dy in -1i64..=1 {
                for dx in -1i64..=1 {
                    if dx == 0 && dy == 0 && dz == 0 {
                        continue;
                    }
                    let n = [c[0] as i64 + dx, c[1] as i64 + dy, c[2] as i64 + dz];
                    if (0..3).all(|a| n[a] >= 0 && n[a] < self.dims[a] as i64) {
                        f(self.index([n[0] as usize, n[1] as usize, n[2] as usize]));
                    }
                }
            }
        }
    }

    /// For every voxel, the nearest sampled voxel (Euclidean distance
    /// between voxel centres), by wavefront propagation from the sampled
    /// voxels: each voxel keeps the closest seed offered by a neighbour.
    fn nearest_table(&self) -> Vec<u32> {
        let total = self.occupancy.len();
        let mut nearest = vec![u32::MAX; total];
        let mut dist2 = vec![u64::MAX; total];
        let mut queue = std::collections::VecDeque::new();
        for (i, _) in self.occupancy.iter().enumerate().filter(|(_, v)| **v == 1) {
            nearest[i] = i as u32;
            dist2[i] = 0;
            queue.push_back(i);
        }
        if queue.is_empty() {
            return vec![];
        }
        while let Some(v) = queue.pop_front() {
            let seed = nearest[v] as usize;
            let sc = self.coords(seed);
            let vc = self.coords(v);
            let mut updates = [0usize; 26];
            let mut k = 0;
            self.for_each_neighbour(vc, |w| {
                updates[k] = w;
                k += 1;
            });
            for &w in &updates[..k] {
                let wc = self.coords(w);
                let d: u64 = (0..3).map(|a| (wc[a] as i64 - sc[a] as i64).pow(2) as u64).sum();
                if d < dist2[w] {
                    dist2[w] = d;
                    nearest[w] = seed as u32;
                    queue.push_back(w);
                }
            }
        }
        nearest
    }

    /// True when `p_mm` (a measured position) lies in a sampled voxel.
    #[inline]
    pub fn inside(&self, p_mm: [f64; 3]) -> bool {
        self.voxel_of(p_mm).is_some_and(|i| self.occupancy[i] == 1)
    }

    /// The extrapolation limiter: `(inside, where to evaluate the fields)`.
    /// Inside, the point itself; outside, the point clamped into the
    /// nearest sampled voxel (found from the grid voxel nearest to `p_mm`).
    /// Non-finite input and a region without sampled voxels give
    /// `(false, p_mm)`. Does not allocate.
    #[inline]
    pub fn limit(&self, p_mm: [f64; 3]) -> (bool, [f64; 3]) {
        if let Some(i) = self.voxel_of(p_mm)
            && self.occupancy[i] == 1
        {
            return (true, p_mm);
        }
        if self.nearest.is_empty() || !p_mm.iter().all(|v| v.is_finite()) {
            return (false, p_mm);
        }
        let mut c = [0usize; 3];
        for a in 0..3 {
            // clamped to >= 0 first, so truncation is floor
            let f = (p_mm[a] - self.origin_mm[a]) / self.voxel_mm;
            c[a] = f.clamp(0.0, (self.dims[a] - 1) as f64) as usize;
        }
        let n = self.nearest[self.index(c)] as usize;
        let lo = self.corner(self.coords(n));
        // stay strictly inside the voxel so `inside(result)` holds
        let eps = 1e-6 * self.voxel_mm;
        let at = std::array::from_fn(|a| p_mm[a].clamp(lo[a] + eps, lo[a] + self.voxel_mm - eps));
        (false, at)
    }

    /// Fraction of the target volume `volume` (sampled on a lattice of
    /// voxel-sized steps) that lies inside the region.
    pub fn fraction_inside(&self, volume: &TargetVolume) -> f64 {
        let steps = volume
            .size_mm
            .map(|s| ((s / self.voxel_mm).round() as usize).clamp(1, 400));
        let mut n_in = 0usize;
        let mut n = 0usize;
        for iz in 0..steps[2] {
            for iy in 0..steps[1] {
                for ix in 0..steps[0] {
                    let idx = [ix, iy, iz];
                    let p = std::array::from_fn(|a| {
                        volume.centre_mm[a] - 0.5 * volume.size_mm[a]
                            + (idx[a] as f64 + 0.5) * volume.size_mm[a] / steps[a] as f64
                    });
                    n += 1;
                    n_in += usize::from(self.inside(p));
                }
            }
        }
        n_in as f64 / n.max(1) as f64
    }

    /// Check consistency (regions built here or read through serde always pass).
    pub fn validate(&self) -> Result<(), String> {
        SampledRegion::try_from(RegionData::from(self.clone())).map(|_| ())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const VOL: TargetVolume = TargetVolume {
        centre_mm: [0.0, 0.0, 0.0],
        size_mm: TargetVolume::DEFAULT_SIZE_MM,
    };

    fn line(n: usize) -> Vec<[f64; 3]> {
        (0..n)
            .map(|i| [-100.0 + 200.0 * i as f64 / (n - 1) as f64, 3.0, 1.0])
            .collect()
    }

    #[test]
    fn coverage_grid_counts_points() {
        let g = CoverageGrid::from_points(VOL, CoverageGrid::DEFAULT_CELL_MM, &line(101));
        assert_eq!(g.cells, [10, 10, 2]);
        // the line at y = 3, z = 1 crosses 10 cells of 200
        assert!((g.fraction_covered(1) - 10.0 / 200.0).abs() < 1e-12);
    }

    #[test]
    fn region_of_a_line_is_the_line() {
        let r = SampledRegion::from_points(&line(201), VOL, &RegionOptions::default());
        assert!(r.inside([0.0, 3.0, 1.0]));
        assert!(r.inside([-95.0, 5.0, 2.0]));
        assert!(!r.inside([0.0, 30.0, 1.0]));
        assert!(!r.inside([0.0, 3.0, 15.0]));
        assert!(!r.inside([f64::NAN, 3.0, 1.0]));
        // 20 voxels of 10 mm; the last point (x = 100) is alone in the 21st
        assert_eq!(r.sampled_voxels(), 20);
        let f = r.fraction_inside(&VOL);
        assert!(f > 0.0 && f < 0.1, "{f}");
    }

    #[test]
    fn stray_points_do_not_count_and_dilation_grows_the_region() {
        let mut pts = line(201);
        pts.push([0.0, 60.0, 1.0]);
        let r = SampledRegion::from_points(&pts, VOL, &RegionOptions::default());
        assert!(!r.inside([0.0, 60.0, 1.0]));
        let opts = RegionOptions {
            min_count: 1,
            dilate: true,
            ..Default::default()
        };
        let d = SampledRegion::from_points(&pts, VOL, &opts);
        assert!(d.inside([0.0, 60.0, 1.0]));
        assert!(d.inside([0.0, 20.0, 1.0]) && !r.inside([0.0, 20.0, 1.0]));
    }

    #[test]
    fn filling_closes_the_gaps_between_passes_but_not_beyond() {
        // passes along x every 30 mm in y
        let mut pts = vec![];
        for k in 0..5 {
            for i in 0..=200 {
                pts.push([-100.0 + i as f64, -60.0 + 30.0 * k as f64, 0.5]);
            }
        }
        let closed = SampledRegion::from_points(&pts, VOL, &RegionOptions::default());
        let open = SampledRegion::from_points(
            &pts,
            VOL,
            &RegionOptions {
                fill_radius: 0,
                ..Default::default()
            },
        );
        assert!(closed.inside([0.0, -45.0, 0.5]) && !open.inside([0.0, -45.0, 0.5]));
        assert!(!closed.inside([0.0, -85.0, 0.5]) && !closed.inside([0.0, 85.0, 0.5]));
        assert!(!closed.inside([0.0, 0.0, 25.0]));
        // a single line stays a line
        let r = SampledRegion::from_points(&line(201), VOL, &RegionOptions::default());
        assert!(!r.inside([0.0, 15.0, 1.0]));
    }

    #[test]
    fn limit_moves_outside_points_to_the_nearest_sampled_voxel() {
        let r = SampledRegion::from_points(&line(201), VOL, &RegionOptions::default());
        let (inside, at) = r.limit([0.5, 3.0, 1.0]);
        assert!(inside && at == [0.5, 3.0, 1.0]);
        for p in [[0.5, 80.0, 1.0], [500.0, -300.0, 40.0], [-1e6, 3.0, 1e6]] {
            let (inside, at) = r.limit(p);
            assert!(!inside);
            assert!(r.inside(at), "{p:?} -> {at:?}");
            // nearest: a point straight above the line lands at (about) its x
            if p[0].abs() < 100.0 {
                assert!((at[0] - p[0]).abs() < 10.0, "{at:?}");
            }
        }
        let (_, at) = r.limit([500.0, -300.0, 40.0]);
        assert!(at[0] > 90.0, "the far +x end: {at:?}");
        let (inside, at) = r.limit([f64::NAN, 0.0, 0.0]);
        assert!(!inside && at[0].is_nan());
    }

    #[test]
    fn serde_round_trip_rebuilds_the_table_and_rejects_bad_data() {
        let r = SampledRegion::from_points(&line(201), VOL, &RegionOptions::default());
        let json = serde_json::to_string(&r).unwrap();
        assert!(!json.contains("nearest"));
        let back: SampledRegion = serde_json::from_str(&json).unwrap();
        assert_eq!(back, r);
        let mut data = RegionData::from(r.clone());
        data.occupancy.pop();
        let err = SampledRegion::try_from(data).unwrap_err();
        assert!(err.contains("occupancy has"), "{err}");
        let mut data = RegionData::from(r);
        data.dims = [usize::MAX, 2, 2];
        assert!(SampledRegion::try_from(data).is_err());
    }

    #[test]
    fn the_whole_volume_region_is_its_box() {
        let r = SampledRegion::whole(VOL);
        assert!(r.inside([99.0, -99.0, 9.0]) && r.inside([0.0; 3]));
        assert!(!r.inside([101.0, 0.0, 0.0]) && !r.inside([0.0, 0.0, -10.5]));
        let (inside, at) = r.limit([300.0, 0.0, 0.0]);
        assert!(!inside && at[0] < 100.0 && at[0] > 99.0);
        assert!(r.validate().is_ok());
    }

    #[test]
    fn an_empty_region_has_nothing_inside_and_does_not_panic() {
        let r = SampledRegion::from_points(&[], VOL, &RegionOptions::default());
        assert!(!r.inside([0.0; 3]));
        assert_eq!(r.limit([1.0, 2.0, 3.0]), (false, [1.0, 2.0, 3.0]));
        // a huge spread gets coarser voxels instead of a huge grid
        let r = SampledRegion::from_points(&[[0.0; 3], [1e7, 1e7, 1e7]], VOL, &RegionOptions::default());
        assert!(r.voxel_mm() > 10.0);
    }
}
