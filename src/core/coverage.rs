//! Coverage of the target volume (voxel occupancy, for the live map and the
//! report) and the extrapolation guard of a fitted model: which measured
//! positions lie in the region the model was fitted on, and how corrections
//! outside it are limited so they cannot explode (pattern A of the paper).

use serde::{Deserialize, Serialize};

/// The box the operator means to calibrate (mm, transmitter frame).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TargetVolume {
    pub centre_mm: [f64; 3],
    pub size_mm: [f64; 3],
}

impl TargetVolume {
    /// The paper's volume: 200 x 200 x 20 mm.
    pub const DEFAULT_SIZE_MM: [f64; 3] = [200.0, 200.0, 20.0];
    /// Where the volume sits before any data say better: 200 mm in front of
    /// the transmitter, along its z axis (mm).
    pub const NOMINAL_CENTRE_MM: [f64; 3] = [0.0, 0.0, 200.0];

    /// The paper's volume centred at `centre_mm`.
    pub fn paper_size_at(centre_mm: [f64; 3]) -> Self {
        Self {
            centre_mm,
            size_mm: Self::DEFAULT_SIZE_MM,
        }
    }

    /// The paper's volume centred on the centroid of the finite points, or
    /// at [`Self::NOMINAL_CENTRE_MM`] with none.
    pub fn paper_size_around(points_mm: &[[f64; 3]]) -> Self {
        let (sum, n) = points_mm
            .iter()
            .filter(|p| p.iter().all(|v| v.is_finite()))
            .fold(([0.0; 3], 0usize), |(s, n), p| {
                ([s[0] + p[0], s[1] + p[1], s[2] + p[2]], n + 1)
            });
        if n == 0 {
            Self::paper_size_at(Self::NOMINAL_CENTRE_MM)
        } else {
            Self::paper_size_at(sum.map(|v| v / n as f64))
        }
    }

    /// The axes whose size is at most `fraction` of the largest side (the
    /// 20 mm of the paper's 200 x 200 x 20 mm slab for 0.25); none for a
    /// fraction of 0. See [`RegionOptions::thin_axis_fraction`].
    pub fn thin_axes(&self, fraction: f64) -> [bool; 3] {
        let largest = self.size_mm.iter().cloned().fold(0.0, f64::max);
        std::array::from_fn(|a| fraction > 0.0 && self.size_mm[a] <= fraction * largest)
    }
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
    /// Points a voxel needs to count as sampled (1 keeps stray samples);
    /// only points in such voxels span the hull.
    pub min_count: u32,
    /// Also count the 26 neighbours of every sampled voxel as sampled.
    pub dilate: bool,
    /// Interpolation test: a voxel also counts as inside when its centre lies
    /// within the convex hull of the sampled points grown by
    /// [`Self::margin_mm`] (the model interpolates there, however far apart
    /// the passes of a sweep are); beyond the outermost data by more than the
    /// margin it is outside. False = sampled voxels only.
    pub hull: bool,
    /// How far beyond the outermost data still counts as inside (mm).
    pub margin_mm: f64,
    /// A thin axis of the target volume (its size at most this fraction of
    /// the volume's largest side, e.g. the 20 mm of the paper's
    /// 200 x 200 x 20 mm slab) counts as covered through the volume's whole
    /// thickness wherever the hull is: an operator cannot hold the rod at
    /// every height of a thin slab, and a smooth field barely changes
    /// across it. 0 = no axis is thin.
    pub thin_axis_fraction: f64,
}

impl Default for RegionOptions {
    fn default() -> Self {
        Self {
            voxel_mm: 10.0,
            min_count: 2,
            dilate: false,
            hull: true,
            margin_mm: 5.0,
            thin_axis_fraction: 0.25,
        }
    }
}

/// Directions on a half sphere (Fibonacci lattice) whose support values,
/// taken both ways, bound the convex hull: 1000 directions leave at most
/// ~4 mm of slack around a 200 mm line.
const HULL_DIRECTIONS: usize = 1000;

fn hull_directions() -> &'static [[f64; 3]] {
    static DIRS: std::sync::OnceLock<Vec<[f64; 3]>> = std::sync::OnceLock::new();
    DIRS.get_or_init(|| {
        let golden = std::f64::consts::PI * (3.0 - 5.0f64.sqrt());
        let mut v: Vec<[f64; 3]> = (0..HULL_DIRECTIONS)
            .map(|i| {
                // z in (0, 1]: the upper half sphere; -d is covered by the minimum
                let z = 1.0 - (i as f64 + 0.5) / HULL_DIRECTIONS as f64;
                let r = (1.0 - z * z).max(0.0).sqrt();
                let t = golden * i as f64;
                [r * t.cos(), r * t.sin(), z]
            })
            .collect();
        // the axes themselves, so a box-shaped data set is bounded exactly
        v.extend([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]);
        v
    })
}

/// The convex hull of a point set grown by a margin (and stretched along
/// thin axes), as the intersection of its support half-spaces
/// `min_d <= d . x <= max_d` over [`hull_directions`]: an outer
/// approximation within a few mm of the true hull.
struct GrownHull {
    /// Per direction: (lowest, highest) allowed `d . x`.
    bounds: Vec<(f64, f64)>,
}

impl GrownHull {
    fn new(points: &[[f64; 3]], margin_mm: f64, stretch_mm: [f64; 3]) -> Option<Self> {
        if points.is_empty() {
            return None;
        }
        let bounds = hull_directions()
            .iter()
            .map(|d| {
                let (lo, hi) = points
                    .iter()
                    .fold((f64::INFINITY, f64::NEG_INFINITY), |(l, h), p| {
                        let s = d[0] * p[0] + d[1] * p[1] + d[2] * p[2];
                        (l.min(s), h.max(s))
                    });
                // Minkowski sum with a ball (margin) and a box (stretch)
                let grow = margin_mm + (0..3).map(|a| d[a].abs() * stretch_mm[a]).sum::<f64>();
                (lo - grow, hi + grow)
            })
            .collect();
        Some(Self { bounds })
    }

    fn contains(&self, x: [f64; 3]) -> bool {
        hull_directions().iter().zip(&self.bounds).all(|(d, (lo, hi))| {
            let s = d[0] * x[0] + d[1] * x[1] + d[2] * x[2];
            s >= *lo && s <= *hi
        })
    }
}

/// Largest number of voxels of a region grid; coarser voxels are used when
/// the points spread further (keeps model files and memory bounded).
pub const MAX_REGION_VOXELS: usize = 1 << 20;

/// Largest follow distance of the data's rule (mm; [`follow_distance_mm`]).
pub const MAX_FOLLOW_MM: f64 = 10.0;
/// Largest follow distance a region may carry (mm; the sweeps may choose
/// one beyond the data's rule by cross-validation,
/// `calibration::cross_validated_follow`).
pub const LARGEST_FOLLOW_MM: f64 = 80.0;
/// The follow distance's share of the data's narrowest span.
pub const FOLLOW_SHARE_OF_SPAN: f64 = 0.1;

/// How far beyond its sampled region a model fitted on `points_mm` is
/// followed before the limiter holds it ([`SampledRegion::limit`]):
/// [`FOLLOW_SHARE_OF_SPAN`] of the data's narrowest span across the
/// volume's non-thin axes (the uniform spread `2 sqrt(3) sigma` along the
/// least principal axis of their positions), at most [`MAX_FOLLOW_MM`].
/// Data that span the volume's plane pin the model's slope at their edge,
/// and a smooth field goes on much as it did for a few mm: on the
/// simulator's swaying pattern B, a loop round the edge that leaves 26-40%
/// of the volume outside, the default field's error over the volume falls
/// from 1.97 to 1.76 mm (six seeds, median; the best free polynomial 1.74),
/// and no C-E median moves by more than 0.02 mm. A single line pins nothing
/// across itself, and a model followed across it goes wherever its
/// unconstrained terms point: on pattern A (six seeds) a fixed 10 mm would
/// take the error from 8.7 to 11.0 mm (harder field 12.9 to 23.2); with
/// this share 9.0 (13.2).
pub fn follow_distance_mm(points_mm: &[[f64; 3]], thin: &[bool; 3]) -> f64 {
    (FOLLOW_SHARE_OF_SPAN * narrowest_span_mm(points_mm, thin)).clamp(0.0, MAX_FOLLOW_MM)
}

/// The data's narrowest span across the volume's non-thin axes (mm): the
/// uniform spread `2 sqrt(3) sigma` along the least principal axis of
/// their positions; 0 with fewer than 10 finite points or no such axis.
pub fn narrowest_span_mm(points_mm: &[[f64; 3]], thin: &[bool; 3]) -> f64 {
    let axes: Vec<usize> = (0..3).filter(|&a| !thin[a]).collect();
    let finite: Vec<&[f64; 3]> = points_mm
        .iter()
        .filter(|p| p.iter().all(|v| v.is_finite()))
        .collect();
    if axes.is_empty() || finite.len() < 10 {
        return 0.0;
    }
    let n = finite.len() as f64;
    let k = axes.len();
    let mean: Vec<f64> = axes
        .iter()
        .map(|&a| finite.iter().map(|p| p[a]).sum::<f64>() / n)
        .collect();
    let mut cov = nalgebra::DMatrix::<f64>::zeros(k, k);
    for p in &finite {
        for i in 0..k {
            for j in 0..k {
                cov[(i, j)] += (p[axes[i]] - mean[i]) * (p[axes[j]] - mean[j]) / n;
            }
        }
    }
    let least = cov
        .symmetric_eigenvalues()
        .iter()
        .copied()
        .fold(f64::INFINITY, f64::min);
    if !least.is_finite() {
        return 0.0;
    }
    2.0 * 3f64.sqrt() * least.max(0.0).sqrt()
}

/// Mean over RMS of the length of a 3-D isotropic Gaussian error,
/// `sqrt(8 / (3 pi))`.
pub const MEAN_OVER_RMS_3D: f64 = 0.921_317_731_923_561;
/// Its inverse, `sqrt(3 pi / 8)`: the RMS over the mean.
pub const RMS_OVER_MEAN_3D: f64 = 1.085_401_881_837_401;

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
    /// Expected position error of a corrected pose per voxel (mm), empty
    /// when unknown (see [`SampledRegion::error_map_base`]).
    expected_error_mm: Vec<f32>,
    /// Growth of the expected error per mm beyond the grid.
    error_slope: f64,
    /// Mean position error the set-up's own uncertainty leaves everywhere
    /// (mm, 0 when unknown): added in quadrature to the map.
    setup_error_mm: f64,
    /// How much more of the map's model error a pose is told (>= 1;
    /// [`Self::set_pose_factor`]).
    pose_factor: f64,
    /// How far beyond the sampled region the limiter still follows the
    /// model (mm; [`Self::limit`]: [`follow_distance_mm`], or what the
    /// fit's cross-validation between two sweeps chose, at most
    /// [`LARGEST_FOLLOW_MM`]); 0 holds the value of the nearest sampled
    /// voxel.
    follow_mm: f64,
    /// Derived, not serialised: for every voxel, the index of the nearest
    /// sampled voxel (empty when none is sampled).
    nearest: Vec<u32>,
}

/// The serialised form of a [`SampledRegion`] (plain numbers and arrays).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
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
    /// Expected position error of a corrected pose per voxel (mm, same
    /// order as `occupancy`); empty when the model has no error map.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub expected_error_mm: Vec<f32>,
    /// Growth of the expected error per mm beyond the grid (mm/mm).
    #[serde(default)]
    pub error_slope: f64,
    /// Mean position error the set-up's uncertainty leaves everywhere (mm),
    /// added in quadrature to the map; absent (0) when the set-up came
    /// without one.
    #[serde(default, skip_serializing_if = "is_zero")]
    pub setup_error_mm: f64,
    /// A pose is told this many times the map's model error (>= 1; the
    /// map's own level stays the estimate's); absent (1) in files written
    /// before 2026-12-24.
    #[serde(default = "one", skip_serializing_if = "is_one")]
    pub pose_factor: f64,
    /// How far beyond the sampled voxels the limiter follows the model
    /// before it holds its value (mm); absent (0) in files written before
    /// 2026-12-24: held at the nearest sampled voxel.
    #[serde(default, skip_serializing_if = "is_zero")]
    pub follow_mm: f64,
}

fn is_zero(v: &f64) -> bool {
    *v == 0.0
}

fn one() -> f64 {
    1.0
}

fn is_one(v: &f64) -> bool {
    *v == 1.0
}

/// Largest [`SampledRegion::pose_factor`] a model may carry.
pub const LARGEST_POSE_FACTOR: f64 = 16.0;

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
        if !d.expected_error_mm.is_empty() && d.expected_error_mm.len() != d.occupancy.len() {
            return Err(format!(
                "expected_error_mm has {} entries, occupancy {}",
                d.expected_error_mm.len(),
                d.occupancy.len()
            ));
        }
        if d.expected_error_mm
            .iter()
            .any(|v| !(v.is_finite() && *v >= 0.0 && *v < 1e6))
        {
            return Err("expected_error_mm entries must be finite, >= 0 and < 1e6".into());
        }
        if !(d.error_slope.is_finite() && d.error_slope >= 0.0 && d.error_slope < 1e3) {
            return Err(format!(
                "error_slope must be finite and >= 0, got {}",
                d.error_slope
            ));
        }
        if !(d.follow_mm.is_finite() && (0.0..=LARGEST_FOLLOW_MM).contains(&d.follow_mm)) {
            return Err(format!(
                "follow_mm must be finite, between 0 and {LARGEST_FOLLOW_MM}, got {}",
                d.follow_mm
            ));
        }
        if !(d.setup_error_mm.is_finite() && (0.0..1e3).contains(&d.setup_error_mm)) {
            return Err(format!(
                "setup_error_mm must be finite, >= 0 and < 1000, got {}",
                d.setup_error_mm
            ));
        }
        if !(d.pose_factor.is_finite() && (1.0..=LARGEST_POSE_FACTOR).contains(&d.pose_factor)) {
            return Err(format!(
                "pose_factor must be finite, between 1 and {LARGEST_POSE_FACTOR}, got {}",
                d.pose_factor
            ));
        }
        let mut r = SampledRegion {
            volume: d.volume,
            voxel_mm: d.voxel_mm,
            origin_mm: d.origin_mm,
            dims: d.dims,
            occupancy: d.occupancy,
            bounds_min_mm: d.bounds_min_mm,
            bounds_max_mm: d.bounds_max_mm,
            expected_error_mm: d.expected_error_mm,
            error_slope: d.error_slope,
            setup_error_mm: d.setup_error_mm,
            pose_factor: d.pose_factor,
            follow_mm: d.follow_mm,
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
            expected_error_mm: r.expected_error_mm,
            error_slope: r.error_slope,
            setup_error_mm: r.setup_error_mm,
            pose_factor: r.pose_factor,
            follow_mm: r.follow_mm,
        }
    }
}

/// Bounding box of finite points, or None when there is none.
pub fn bounding_box(points_mm: &[[f64; 3]]) -> Option<([f64; 3], [f64; 3])> {
    let mut lo = [f64::INFINITY; 3];
    let mut hi = [f64::NEG_INFINITY; 3];
    let mut any = false;
    for p in points_mm.iter().filter(|p| p.iter().all(|v| v.is_finite())) {
        any = true;
        for a in 0..3 {
            lo[a] = lo[a].min(p[a]);
            hi[a] = hi[a].max(p[a]);
        }
    }
    any.then_some((lo, hi))
}

/// Distance (mm) from each query to the nearest of `points_mm`, capped at
/// `max_mm` (and `max_mm` when there is no point), by a grid hash of
/// `max_mm / 8` cells searched shell by shell.
pub fn nearest_distances_mm(points_mm: &[[f64; 3]], queries_mm: &[[f64; 3]], max_mm: f64) -> Vec<f64> {
    let cell = (max_mm / 8.0).max(1.0);
    let mut grid: std::collections::HashMap<[i64; 3], Vec<[f64; 3]>> = Default::default();
    let key = |p: &[f64; 3]| -> [i64; 3] { std::array::from_fn(|a| (p[a] / cell).floor() as i64) };
    for p in points_mm.iter().filter(|p| p.iter().all(|v| v.is_finite())) {
        grid.entry(key(p)).or_default().push(*p);
    }
    let shells = (max_mm / cell).ceil() as i64 + 1;
    queries_mm
        .iter()
        .map(|q| {
            if grid.is_empty() || !q.iter().all(|v| v.is_finite()) {
                return max_mm;
            }
            let k = key(q);
            let mut best2 = f64::INFINITY;
            for r in 0..=shells {
                // every point in shell r is at least (r - 1) cells away
                if r >= 1 && ((r - 1) as f64 * cell).powi(2) > best2 {
                    break;
                }
                for dx in -r..=r {
                    for dy in -r..=r {
                        for dz in -r..=r {
                            if dx.abs().max(dy.abs()).max(dz.abs()) != r {
                                continue;
                            }
                            if let Some(pts) = grid.get(&[k[0] + dx, k[1] + dy, k[2] + dz]) {
                                for p in pts {
                                    let d2 = (0..3).map(|a| (p[a] - q[a]).powi(2)).sum::<f64>();
                                    best2 = best2.min(d2);
                                }
                            }
                        }
                    }
                }
            }
            best2.sqrt().min(max_mm)
        })
        .collect()
}

fn volume_range(volume: &TargetVolume, axis: usize) -> (f64, f64) {
    let h = 0.5 * volume.size_mm[axis];
    (volume.centre_mm[axis] - h, volume.centre_mm[axis] + h)
}

impl SampledRegion {
    /// The region of a set of fitted (measured) positions; non-finite
    /// points are ignored. With no finite point, nothing is inside.
    pub fn from_points(points_mm: &[[f64; 3]], volume: TargetVolume, options: &RegionOptions) -> Self {
        let mut r = Self::occupancy_of(points_mm, volume, options);
        r.nearest = r.nearest_table();
        r.follow_mm = follow_distance_mm(points_mm, &volume.thin_axes(options.thin_axis_fraction));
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
        let (mut lo, mut hi) = bounding_box(&finite).unwrap_or((volume.centre_mm, volume.centre_mm));
        let (data_lo, data_hi) = (lo, hi);
        let margin_mm = if options.margin_mm.is_finite() {
            options.margin_mm.max(0.0)
        } else {
            RegionOptions::default().margin_mm
        };
        // thin axes of the target volume: covered through its whole thickness
        let thin_axes = volume.thin_axes(options.thin_axis_fraction);
        let thin: [bool; 3] = std::array::from_fn(|a| options.hull && !finite.is_empty() && thin_axes[a]);
        // every sampled point stands for the column through the slab's whole
        // thickness: the data's own height range says nothing of how thick
        // the sheet of sweeps is at one place (passes at alternating heights
        // and a warped field spread it without filling it)
        let stretch_mm: [f64; 3] =
            std::array::from_fn(|a| if thin[a] { 0.5 * volume.size_mm[a] } else { 0.0 });
        if options.hull {
            for a in 0..3 {
                let (vlo, vhi) = volume_range(&volume, a);
                let grow = margin_mm + stretch_mm[a];
                lo[a] = (lo[a] - grow).min(if thin[a] { vlo } else { lo[a] });
                hi[a] = (hi[a] + grow).max(if thin[a] { vhi } else { hi[a] });
            }
        }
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
            bounds_min_mm: data_lo,
            bounds_max_mm: data_hi,
            expected_error_mm: vec![],
            error_slope: 0.0,
            setup_error_mm: 0.0,
            pose_factor: 1.0,
            follow_mm: 0.0,
            nearest: vec![],
        };
        let voxel_of_point: Vec<Option<usize>> = finite.iter().map(|p| r.voxel_of(*p)).collect();
        for i in voxel_of_point.iter().flatten() {
            counts[*i] = counts[*i].saturating_add(1);
        }
        let min_count = options.min_count.max(1);
        let mut occ: Vec<u8> = counts.iter().map(|&c| u8::from(c >= min_count)).collect();
        if options.hull {
            // the hull of the points in sampled voxels (stray samples do not
            // stretch it), grown by the margin and along thin axes
            let solid: Vec<[f64; 3]> = finite
                .iter()
                .zip(&voxel_of_point)
                .filter(|(_, v)| v.is_some_and(|i| occ[i] == 1))
                .map(|(p, _)| *p)
                .collect();
            if let Some(hull) = GrownHull::new(&solid, margin_mm, stretch_mm) {
                let half = 0.5 * voxel;
                for (i, o) in occ.iter_mut().enumerate() {
                    if *o == 1 {
                        continue;
                    }
                    let c = r.corner(r.coords(i)).map(|v| v + half);
                    // a thin axis is covered within the volume's thickness only
                    let in_thickness = (0..3).all(|a| {
                        !thin[a] || {
                            let (vlo, vhi) = volume_range(&volume, a);
                            (c[a] >= vlo - half && c[a] <= vhi + half)
                                || (c[a] >= data_lo[a] - margin_mm && c[a] <= data_hi[a] + margin_mm)
                        }
                    });
                    if in_thickness && hull.contains(c) {
                        *o = 1;
                    }
                }
            }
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
            expected_error_mm: vec![],
            error_slope: 0.0,
            setup_error_mm: 0.0,
            pose_factor: 1.0,
            follow_mm: 0.0,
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
        self.nearest_of(&self.occupancy)
    }

    /// For every voxel, the nearest voxel with `mask == 1` (empty when none).
    fn nearest_of(&self, mask: &[u8]) -> Vec<u32> {
        let total = mask.len();
        let mut nearest = vec![u32::MAX; total];
        let mut dist2 = vec![u64::MAX; total];
        let mut queue = std::collections::VecDeque::new();
        for (i, _) in mask.iter().enumerate().filter(|(_, v)| **v == 1) {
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
    /// nearest sampled voxel (found from the grid voxel nearest to `p_mm`),
    /// then moved back towards `p_mm` by up to the region's follow distance
    /// ([`Self::follow_mm`]): the model is followed a short way beyond
    /// its data and held there. Non-finite input and a region without
    /// sampled voxels give `(false, p_mm)`. Does not allocate.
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
        // stay strictly inside the voxel so `inside(at)` holds
        let eps = 1e-6 * self.voxel_mm;
        let at: [f64; 3] = std::array::from_fn(|a| p_mm[a].clamp(lo[a] + eps, lo[a] + self.voxel_mm - eps));
        if self.follow_mm > 0.0 {
            let d =
                ((p_mm[0] - at[0]).powi(2) + (p_mm[1] - at[1]).powi(2) + (p_mm[2] - at[2]).powi(2)).sqrt();
            let k = if d > self.follow_mm {
                self.follow_mm / d
            } else {
                1.0
            };
            return (false, std::array::from_fn(|a| at[a] + k * (p_mm[a] - at[a])));
        }
        (false, at)
    }

    /// The inside values of the expected-error map at every voxel centre
    /// `c`: `E(c) = factor * sqrt(max(b2(c), floor^2) + g2 * d(c)^2)`, where
    /// `b2` is a Gaussian-weighted (`sigma_mm`) local mean of `samples`
    /// (measured position, model-error squared at the data, mm^2), `d(c)`
    /// the distance from `c` to the nearest of `data_mm` and `g2` how fast
    /// the squared error grows with that distance; where the weights are
    /// too thin, `b2` is the nearest such value. `local` samples (pairs the
    /// model cannot follow, left out of the fit) join that mean with
    /// narrower weights (`local_sigma_mm`), as what they show does not
    /// reach far. This is the expensive part (blur, nearest data);
    /// [`Self::apply_error_map`] makes the map from it, and can reshape it
    /// cheaply. None with no samples or voxels.
    #[allow(clippy::too_many_arguments)]
    pub fn error_map_base(
        &self,
        samples: &[([f64; 3], f64)],
        local: &[([f64; 3], f64)],
        data_mm: &[[f64; 3]],
        sigma_mm: f64,
        local_sigma_mm: f64,
        g2: f64,
        floor_mm: f64,
        factor: f64,
    ) -> Option<Vec<f64>> {
        let total = self.occupancy.len();
        if total == 0 || samples.is_empty() {
            return None;
        }
        // per voxel, the Gaussian-weighted sums of the samples' values and
        // of their weights
        let weighted = |set: &[([f64; 3], f64)], sigma_vox: f64| {
            let mut sum = vec![0.0f64; total];
            let mut count = vec![0.0f64; total];
            for (p, e2) in set {
                if let Some(i) = self.voxel_of(*p)
                    && e2.is_finite()
                {
                    sum[i] += e2;
                    count[i] += 1.0;
                }
            }
            self.blur(&mut sum, sigma_vox);
            self.blur(&mut count, sigma_vox);
            (sum, count)
        };
        let sigma_vox = (sigma_mm / self.voxel_mm).max(0.3);
        let (mut sum, mut count) = weighted(samples, sigma_vox);
        if !local.is_empty() {
            let (lsum, lcount) = weighted(local, (local_sigma_mm / self.voxel_mm).max(0.3));
            for i in 0..total {
                sum[i] += lsum[i];
                count[i] += lcount[i];
            }
        }
        // weight of about one point at the kernel's peak
        let peak = 1.0 / ((2.0 * std::f64::consts::PI).sqrt() * sigma_vox).powi(3).max(1.0);
        let known: Vec<u8> = (0..total)
            .map(|i| u8::from(self.occupancy[i] == 1 && count[i] >= 3.0 * peak))
            .collect();
        let nearest_known = self.nearest_of(&known);
        if nearest_known.is_empty() {
            return None;
        }
        let centres = self.voxel_centres();
        let d = nearest_distances_mm(data_mm, &centres, 200.0);
        let g2 = if g2.is_finite() { g2.max(0.0) } else { 0.0 };
        Some(
            (0..total)
                .map(|i| {
                    let k = nearest_known[i] as usize;
                    let b2 = (sum[k] / count[k]).max(floor_mm * floor_mm);
                    factor * (b2 + g2 * d[i] * d[i]).sqrt()
                })
                .collect(),
        )
    }

    /// Centres of all voxels of the grid, in index order (mm).
    pub fn voxel_centres(&self) -> Vec<[f64; 3]> {
        let half = 0.5 * self.voxel_mm;
        (0..self.occupancy.len())
            .map(|i| self.corner(self.coords(i)).map(|v| v + half))
            .collect()
    }

    /// Make the map from per-voxel inside values `base` (from
    /// [`Self::error_map_base`]; ignored unless one per voxel), each
    /// multiplied by `shape[i]` when given (non-finite or negative counts as
    /// 1): where the data constrain the model less than where its held-out
    /// errors were measured. Inside the region the map is those values;
    /// outside, the nearest inside value plus `slope` (mm per mm) times the
    /// distance to it: the limiter holds the correction there, so the
    /// error grows as the distortion changes.
    pub fn apply_error_map(&mut self, base: &[f64], slope: f64, shape: Option<&[f64]>) {
        let total = self.occupancy.len();
        if base.len() != total || shape.is_some_and(|s| s.len() != total) {
            return;
        }
        let inside_value: Vec<f64> = (0..total)
            .map(|i| {
                let s = shape
                    .map(|s| s[i])
                    .filter(|v| v.is_finite() && *v >= 0.0)
                    .unwrap_or(1.0);
                s * base[i]
            })
            .collect();
        let dist_mm = |a: usize, b: usize| -> f64 {
            let (ca, cb) = (self.coords(a), self.coords(b));
            (0..3)
                .map(|k| ((ca[k] as f64 - cb[k] as f64) * self.voxel_mm).powi(2))
                .sum::<f64>()
                .sqrt()
        };
        let map: Vec<f32> = (0..total)
            .map(|i| {
                let v = if self.occupancy[i] == 1 {
                    inside_value[i]
                } else if let Some(&n) = self.nearest.get(i) {
                    inside_value[n as usize] + slope * dist_mm(i, n as usize)
                } else {
                    inside_value[i]
                };
                v.clamp(0.0, 1e5) as f32
            })
            .collect();
        self.expected_error_mm = map;
        self.error_slope = if slope.is_finite() {
            slope.clamp(0.0, 100.0)
        } else {
            0.0
        };
    }

    /// Separable Gaussian blur of a voxel field (sigma in voxels).
    fn blur(&self, field: &mut [f64], sigma_vox: f64) {
        let radius = (3.0 * sigma_vox).ceil() as i64;
        let weights: Vec<f64> = (-radius..=radius)
            .map(|k| (-(k as f64).powi(2) / (2.0 * sigma_vox * sigma_vox)).exp())
            .collect();
        let mut tmp = vec![0.0; field.len()];
        for axis in 0..3 {
            for (i, t) in tmp.iter_mut().enumerate() {
                let c = self.coords(i);
                let mut acc = 0.0;
                for (w, k) in weights.iter().zip(-radius..=radius) {
                    let j = c[axis] as i64 + k;
                    if j >= 0 && j < self.dims[axis] as i64 {
                        let mut cj = c;
                        cj[axis] = j as usize;
                        acc += w * field[self.index(cj)];
                    }
                }
                *t = acc;
            }
            field.copy_from_slice(&tmp);
        }
    }

    /// Whether the region carries an expected-error map.
    pub fn has_error_map(&self) -> bool {
        !self.expected_error_mm.is_empty()
    }

    /// Mean position error of a corrected pose measured at `p_mm` (mm),
    /// against the true pose: [`Self::model_error_mm`] and the set-up's
    /// own error ([`Self::set_setup_error`]) in quadrature. What the map
    /// stores; its mean over the target volume is the fit's estimate. NaN
    /// without a map or for non-finite input. Does not allocate.
    #[inline]
    pub fn mean_error_mm(&self, p_mm: [f64; 3]) -> f64 {
        self.with_setup_error(self.model_error_mm(p_mm))
    }

    /// A model error and the set-up's own error in quadrature (mm).
    #[inline]
    fn with_setup_error(&self, model_mm: f64) -> f64 {
        if self.setup_error_mm > 0.0 {
            model_mm.hypot(self.setup_error_mm)
        } else {
            model_mm
        }
    }

    /// Expected position error of a corrected pose measured at `p_mm`
    /// (mm), as an RMS: the map's model error times
    /// [`Self::pose_factor`] and the set-up's error in quadrature, times
    /// [`RMS_OVER_MEAN_3D`], the RMS of a 3-D Gaussian error over its
    /// mean. What a pose is told (`correct`'s `expected_error_mm`,
    /// `serve`'s metadata, the results step's map): 90% of such errors lie
    /// within 1.44x their RMS, against 1.57x their mean, and trackers quote
    /// RMS accuracy. NaN without a map or for non-finite input. Does not
    /// allocate.
    #[inline]
    pub fn expected_error_mm(&self, p_mm: [f64; 3]) -> f64 {
        RMS_OVER_MEAN_3D * self.with_setup_error(self.pose_factor * self.model_error_mm(p_mm))
    }

    /// How many times the map's model error a pose is told (>= 1): the
    /// map's level is that of the held-out errors over the volume (its
    /// mean is the estimate), while a pose is told the held-out error
    /// where the pairs lie, grown by the leverage away from them.
    pub fn pose_factor(&self) -> f64 {
        self.pose_factor
    }

    /// Set [`Self::pose_factor`] (non-finite or below 1 counts as 1; at
    /// most [`LARGEST_POSE_FACTOR`]).
    pub fn set_pose_factor(&mut self, factor: f64) {
        self.pose_factor = if factor.is_finite() {
            factor.clamp(1.0, LARGEST_POSE_FACTOR)
        } else {
            1.0
        };
    }

    /// The mean position error the set-up's uncertainty leaves everywhere
    /// (mm; 0 = unknown), which held-out points cannot show, since every
    /// pair carries it alike. Ignored unless finite and positive.
    pub fn set_setup_error(&mut self, mm: f64) {
        self.setup_error_mm = if mm.is_finite() { mm.clamp(0.0, 999.0) } else { 0.0 };
    }

    /// How far beyond the sampled region [`Self::limit`] follows the model
    /// (mm; 0 = it holds the nearest sampled voxel's value).
    pub fn follow_mm(&self) -> f64 {
        self.follow_mm
    }

    /// Set how far beyond the sampled region [`Self::limit`] follows the
    /// model (mm; non-finite or negative counts as 0, the hold; at most
    /// [`LARGEST_FOLLOW_MM`]).
    pub fn set_follow_mm(&mut self, mm: f64) {
        self.follow_mm = if mm.is_finite() {
            mm.clamp(0.0, LARGEST_FOLLOW_MM)
        } else {
            0.0
        };
    }

    /// The set-up's share of [`Self::mean_error_mm`] (mm, 0 = none).
    pub fn setup_error_mm(&self) -> f64 {
        self.setup_error_mm
    }

    /// Expected position error of a corrected pose measured at `p_mm`
    /// against the optical truth as the set-up gives it (mm): the map's
    /// voxel value; beyond the grid, the nearest grid voxel's plus the
    /// slope times the distance. What the stale-calibration alarm compares
    /// live residuals with (they carry the set-up's error too). NaN without
    /// a map or for non-finite input. Does not allocate.
    #[inline]
    pub fn model_error_mm(&self, p_mm: [f64; 3]) -> f64 {
        if self.expected_error_mm.is_empty() || !p_mm.iter().all(|v| v.is_finite()) {
            return f64::NAN;
        }
        // trilinear between voxel centres, clamped to the grid; beyond it,
        // plus the slope times the distance
        let mut i = [0usize; 3];
        let mut f = [0.0; 3];
        let mut beyond2 = 0.0;
        for a in 0..3 {
            let lo = self.origin_mm[a];
            let hi = lo + self.dims[a] as f64 * self.voxel_mm;
            let q = p_mm[a].clamp(lo, hi);
            beyond2 += (p_mm[a] - q).powi(2);
            let x = ((q - lo) / self.voxel_mm - 0.5).clamp(0.0, (self.dims[a] - 1) as f64);
            let k = (x as usize).min(self.dims[a].saturating_sub(2));
            i[a] = k;
            f[a] = if self.dims[a] > 1 { x - k as f64 } else { 0.0 };
        }
        let mut v = 0.0;
        for corner in 0..8usize {
            let c: [usize; 3] =
                std::array::from_fn(|a| (i[a] + usize::from(corner >> a & 1 == 1)).min(self.dims[a] - 1));
            let w: f64 = (0..3)
                .map(|a| if corner >> a & 1 == 1 { f[a] } else { 1.0 - f[a] })
                .product();
            v += w * f64::from(self.expected_error_mm[self.index(c)]);
        }
        v + self.error_slope * beyond2.sqrt()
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

    #[test]
    fn the_rms_a_pose_is_told_is_that_of_a_3d_gaussian_error_of_the_maps_mean() {
        use rand::SeedableRng;
        use rand_distr::{Distribution, StandardNormal};
        // the lengths of 3-D standard Gaussian vectors: mean 2 sqrt(2 / pi),
        // RMS sqrt(3), 90th percentile 2.500 (Maxwell)
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
        let mut len: Vec<f64> = (0..200_000)
            .map(|_| {
                let v: [f64; 3] = std::array::from_fn(|_| StandardNormal.sample(&mut rng));
                (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt()
            })
            .collect();
        let mean = len.iter().sum::<f64>() / len.len() as f64;
        let rms = (len.iter().map(|l| l * l).sum::<f64>() / len.len() as f64).sqrt();
        assert!((rms / mean - RMS_OVER_MEAN_3D).abs() < 0.003, "{}", rms / mean);
        assert!((RMS_OVER_MEAN_3D * MEAN_OVER_RMS_3D - 1.0).abs() < 1e-12);
        len.sort_by(f64::total_cmp);
        let p90 = len[len.len() * 9 / 10];
        assert!((p90 / rms - 1.443).abs() < 0.01 && (p90 / mean - 1.567).abs() < 0.01);
        // and the region tells a pose the mean times that ratio
        let pts: Vec<[f64; 3]> = (0..50).map(|i| [i as f64 * 2.0 - 50.0, 0.0, 0.0]).collect();
        let mut r = SampledRegion::occupancy_of(&pts, VOL, &RegionOptions::default());
        let samples: Vec<([f64; 3], f64)> = pts.iter().map(|p| (*p, 4.0)).collect();
        let base = r
            .error_map_base(&samples, &[], &pts, 25.0, 10.0, 0.0, 0.05, 1.0)
            .unwrap();
        r.apply_error_map(&base, 0.0, None);
        r.set_setup_error(1.5);
        let p = [0.0, 0.0, 0.0];
        let mean_here = r.mean_error_mm(p);
        assert!((mean_here - 2.0f64.hypot(1.5)).abs() < 1e-3, "{mean_here}");
        assert!((r.expected_error_mm(p) - RMS_OVER_MEAN_3D * mean_here).abs() < 1e-12);
        // a pose factor scales the model's share of what a pose is told,
        // not the set-up's, nor the map's mean (the estimate's)
        r.set_pose_factor(1.5);
        assert!((r.mean_error_mm(p) - mean_here).abs() < 1e-12);
        let told = RMS_OVER_MEAN_3D * (1.5 * 2.0f64).hypot(1.5);
        assert!(
            (r.expected_error_mm(p) - told).abs() < 1e-3,
            "{}",
            r.expected_error_mm(p)
        );
        // it round-trips; a file without it holds 1; out of range is refused
        let json = serde_json::to_string(&r).unwrap();
        assert!(json.contains("\"pose_factor\":1.5"), "{json}");
        let back: SampledRegion = serde_json::from_str(&json).unwrap();
        assert_eq!(back.pose_factor(), 1.5);
        let old = json.replace(",\"pose_factor\":1.5", "");
        let back: SampledRegion = serde_json::from_str(&old).unwrap();
        assert_eq!(back.pose_factor(), 1.0);
        for bad in [0.5, f64::NAN, 17.0] {
            let mut data = RegionData::from(r.clone());
            data.pose_factor = bad;
            let err = SampledRegion::try_from(data).unwrap_err();
            assert!(err.contains("pose_factor"), "{err}");
        }
        r.set_pose_factor(f64::NAN);
        assert_eq!(r.pose_factor(), 1.0);
        r.set_pose_factor(0.2);
        assert_eq!(r.pose_factor(), 1.0);
    }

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
        assert!(!r.inside([0.0, 15.0, 1.0]) && !r.inside([0.0, -12.0, 1.0]));
        // through the thin slab's thickness (z within the volume), not beyond it
        assert!(r.inside([0.0, 3.0, 9.0]) && r.inside([0.0, 3.0, -9.0]));
        assert!(!r.inside([0.0, 3.0, 25.0]));
        assert!(!r.inside([f64::NAN, 3.0, 1.0]));
        let f = r.fraction_inside(&VOL);
        assert!(f > 0.0 && f < 0.1, "{f}");
        // without the hull: 20 voxels of 10 mm; the last point (x = 100) is alone in the 21st
        let plain = RegionOptions {
            hull: false,
            ..Default::default()
        };
        let r = SampledRegion::from_points(&line(201), VOL, &plain);
        assert_eq!(r.sampled_voxels(), 20);
        assert!(!r.inside([0.0, 3.0, 15.0]));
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

    /// Straight passes along x at the given y values (mm), z = 0.5.
    fn passes_along_x(ys: &[f64]) -> Vec<[f64; 3]> {
        ys.iter()
            .flat_map(|&y| (0..=200).map(move |i| [-100.0 + i as f64, y, 0.5]))
            .collect()
    }

    #[test]
    fn the_hull_counts_the_space_between_passes_at_any_spacing_but_not_beyond() {
        // three passes ~95 mm apart (pattern C of a careful operator)
        let pts = passes_along_x(&[-95.0, 0.0, 95.0]);
        let r = SampledRegion::from_points(&pts, VOL, &RegionOptions::default());
        for p in [[0.0, -45.0, 0.5], [60.0, 47.0, 8.0], [-90.0, 90.0, -9.0]] {
            assert!(r.inside(p), "{p:?}");
        }
        // beyond the outermost data by more than the margin: outside
        assert!(!r.inside([0.0, 112.0, 0.5]) && !r.inside([0.0, -112.0, 0.5]));
        assert!(!r.inside([118.0, 0.0, 0.5]));
        assert!(r.fraction_inside(&VOL) > 0.85, "{}", r.fraction_inside(&VOL));
        // two passes along the volume's edges: all between them is inside
        let edge = passes_along_x(&[-100.0, 100.0]);
        let r = SampledRegion::from_points(&edge, VOL, &RegionOptions::default());
        assert!(r.inside([0.0, 0.0, 0.5]) && r.inside([50.0, -60.0, -8.0]));
        // a single line stays a line
        let r = SampledRegion::from_points(&line(201), VOL, &RegionOptions::default());
        assert!(!r.inside([0.0, 15.0, 1.0]));
        // stray points do not stretch the hull
        let mut stray = pts.clone();
        stray.push([0.0, 300.0, 0.5]);
        let r = SampledRegion::from_points(&stray, VOL, &RegionOptions::default());
        assert!(!r.inside([0.0, 150.0, 0.5]));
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
    fn the_limiter_follows_the_model_a_tenth_of_the_datas_narrowest_span() {
        // a line: nothing pinned across it, the value held at the line
        let r = SampledRegion::from_points(&line(201), VOL, &RegionOptions::default());
        assert_eq!(r.follow_mm(), 0.0);
        // passes every 50 mm over the plane: y spans -100..100 (uniform
        // spread 2 sqrt(3) sigma ~ 200 mm), x 200: 10% of it, capped at 10
        let plane = passes_along_x(&[-100.0, -50.0, 0.0, 50.0, 100.0]);
        let r = SampledRegion::from_points(&plane, VOL, &RegionOptions::default());
        assert_eq!(r.follow_mm(), MAX_FOLLOW_MM);
        // 40 mm beyond the plane's edge in x: 10 mm past the nearest
        // sampled voxel, on the way to the point
        let (inside, at) = r.limit([150.0, 0.0, 0.0]);
        let held = [at[0] - MAX_FOLLOW_MM, at[1], at[2]];
        assert!(!inside && !r.inside(at) && r.inside(held), "{at:?}");
        assert!(at[1] == 0.0 && at[2] == 0.0 && at[0] < 150.0, "{at:?}");
        // a strip 20 mm wide: 10% of its ~20 mm uniform spread
        let strip: Vec<[f64; 3]> = (0..400)
            .map(|i| [i as f64 * 0.5 - 100.0, (i % 21) as f64 - 10.0, 0.0])
            .collect();
        let f = follow_distance_mm(&strip, &VOL.thin_axes(0.25));
        assert!(
            (f - 0.1 * 2.0 * 3f64.sqrt() * (110.0f64 / 3.0).sqrt()).abs() < 0.05,
            "{f}"
        );
        // and it round-trips; a file without it holds (0)
        let json = serde_json::to_string(&r).unwrap();
        let back: SampledRegion = serde_json::from_str(&json).unwrap();
        assert_eq!(back.follow_mm(), MAX_FOLLOW_MM);
        let mut data = RegionData::from(r);
        data.follow_mm = -1.0;
        assert!(SampledRegion::try_from(data).is_err());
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
