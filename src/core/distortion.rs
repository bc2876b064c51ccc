//! The distortion picture of a fitted model: per z layer of the target
//! volume, on a regular x-y grid of places in it, the position correction
//! the model applies to the EM reading taken there (vector and magnitude,
//! mm), the orientation correction (deg), the error expected of the
//! corrected pose (mm) and whether the region guard counts the reading as
//! inside. Computed once per result (the results step and the HTML report
//! draw the same grids), plus what both draw on top: arrows, the
//! inside/outside outline, a colour ramp.
//!
//! The grid is laid over the true positions of the target volume (the
//! volume is where the operator swept; transmitter frame, mm), as the
//! coverage maps are. The EM reading at a place is the one the model
//! corrects to it: the fixed point of `m = t - c(m)`, with `c` exactly
//! what [`DistortionModel::correct`] does to a reading `m` (limiter
//! included), so each value is what `correct` does there. Near the
//! simulator's plate the readings sit ~20 mm off their places, which is
//! why the picture is not laid over the readings themselves.

use crate::core::calibration::Calibration;
use crate::core::coverage::TargetVolume;
use crate::core::model::DistortionModel;
use crate::core::pose::Pose;
use nalgebra::{Translation3, UnitQuaternion};

/// How fine the picture is.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DistortionGridOptions {
    /// Cell edge along x and y (mm).
    pub step_mm: f64,
    /// Thickness of one z layer (mm); a volume gets at least one layer.
    pub layer_mm: f64,
}

impl Default for DistortionGridOptions {
    fn default() -> Self {
        Self {
            step_mm: 5.0,
            layer_mm: 10.0,
        }
    }
}

/// Most cells along x or y, and most layers.
pub const MAX_CELLS_PER_AXIS: usize = 200;
pub const MAX_LAYERS: usize = 16;

/// Most fixed-point steps from a place to its reading.
pub const MAX_INVERSION_STEPS: usize = 60;
/// The fixed point counts as found when a step moves less than this (mm).
pub const INVERSION_TOLERANCE_MM: f64 = 1e-4;

/// What the model does to a reading at one place.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PointCorrection {
    /// The place (mm, transmitter frame): where the corrected reading lies.
    pub true_mm: [f64; 3],
    /// The EM reading the model corrects to that place (mm).
    pub reading_mm: [f64; 3],
    /// Corrected minus measured position (mm).
    pub correction_mm: [f64; 3],
    /// Angle of the correcting rotation (deg).
    pub orientation_deg: f64,
    /// Expected error of the corrected pose (mm; NaN without an error map).
    pub expected_error_mm: f64,
    /// The guard counts the reading as interpolated.
    pub inside: bool,
}

impl PointCorrection {
    /// What [`DistortionModel::correct`] does to a reading at `reading_mm`
    /// (any orientation: the correcting rotation depends on the position
    /// only); `true_mm` is where it puts it.
    pub fn of_reading(model: &DistortionModel, reading_mm: [f64; 3]) -> Self {
        let pose = Pose::from_parts(
            Translation3::new(reading_mm[0], reading_mm[1], reading_mm[2]),
            UnitQuaternion::identity(),
        );
        let c = model.correct(&pose);
        let t = c.receiver_in_transmitter.translation.vector;
        Self {
            true_mm: [t.x, t.y, t.z],
            reading_mm,
            correction_mm: [t.x - reading_mm[0], t.y - reading_mm[1], t.z - reading_mm[2]],
            orientation_deg: c.receiver_in_transmitter.rotation.angle().to_degrees(),
            expected_error_mm: c.expected_error_mm,
            inside: c.inside,
        }
    }

    /// The correction of the reading that the model corrects to the place
    /// `true_mm`: fixed-point steps `m = t - c(m)` from `m = t` (the
    /// correction changes by well under 1 mm per mm, so each step shrinks
    /// the gap). `true_mm` is the place asked for, `reading_mm` the
    /// reading found; where no step converges (a model folding space), the
    /// last step's reading is kept and `true_mm` is where `correct` puts it.
    pub fn at_place(model: &DistortionModel, true_mm: [f64; 3]) -> Self {
        let mut p = Self::of_reading(model, true_mm);
        for _ in 0..MAX_INVERSION_STEPS {
            let next: [f64; 3] = std::array::from_fn(|a| true_mm[a] - p.correction_mm[a]);
            if !next.iter().all(|v| v.is_finite()) {
                break;
            }
            let step = norm(std::array::from_fn(|a| next[a] - p.reading_mm[a]));
            p = Self::of_reading(model, next);
            if step < INVERSION_TOLERANCE_MM {
                break;
            }
        }
        if norm(std::array::from_fn(|a| p.true_mm[a] - true_mm[a])) < 1e-3 {
            p.true_mm = true_mm;
        }
        p
    }

    /// Equal bit for bit (NaN equal to NaN).
    fn same_bits(&self, other: &Self) -> bool {
        let bits = |p: &Self| {
            let mut v: Vec<u64> = [p.true_mm, p.reading_mm, p.correction_mm]
                .iter()
                .flatten()
                .map(|x| x.to_bits())
                .collect();
            v.extend([
                p.orientation_deg.to_bits(),
                p.expected_error_mm.to_bits(),
                u64::from(p.inside),
            ]);
            v
        };
        bits(self) == bits(other)
    }

    /// |correction| (mm).
    pub fn magnitude_mm(&self) -> f64 {
        norm(self.correction_mm)
    }

    /// The value of one quantity here.
    pub fn value(&self, q: Quantity) -> f64 {
        match q {
            Quantity::Position => self.magnitude_mm(),
            Quantity::Orientation => self.orientation_deg,
            Quantity::ExpectedError => self.expected_error_mm,
        }
    }
}

fn norm(v: [f64; 3]) -> f64 {
    (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt()
}

/// Which map is drawn.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Quantity {
    /// |position correction| (mm), with arrows of its x-y part.
    Position,
    /// Angle of the orientation correction (deg).
    Orientation,
    /// Expected error of the corrected pose (mm).
    ExpectedError,
}

impl Quantity {
    pub const ALL: [Quantity; 3] = [Quantity::Position, Quantity::Orientation, Quantity::ExpectedError];

    /// Caption with unit, for legends.
    pub fn title(self) -> &'static str {
        match self {
            Quantity::Position => "position correction (mm)",
            Quantity::Orientation => "orientation correction (deg)",
            Quantity::ExpectedError => "expected error (mm)",
        }
    }

    /// Short name, for toggles.
    pub fn short(self) -> &'static str {
        match self {
            Quantity::Position => "Position correction",
            Quantity::Orientation => "Orientation correction",
            Quantity::ExpectedError => "Expected error",
        }
    }

    pub fn unit(self) -> &'static str {
        match self {
            Quantity::Position | Quantity::ExpectedError => "mm",
            Quantity::Orientation => "deg",
        }
    }
}

/// One z layer: cells x fastest (`ix + nx * iy`).
#[derive(Debug, Clone, PartialEq)]
pub struct Layer {
    /// Height of the layer's centre (mm).
    pub z_mm: f64,
    pub cells: Vec<PointCorrection>,
}

/// An arrow of the x-y correction, for drawing (mm in the map's plane).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Arrow {
    pub from_mm: [f64; 2],
    pub to_mm: [f64; 2],
}

impl Arrow {
    /// The strokes that draw it: the shaft and, when longer than 1 mm, a
    /// head of two wings (each stroke a polyline, mm).
    pub fn strokes(&self) -> Vec<Vec<[f64; 2]>> {
        let (dx, dy) = (self.to_mm[0] - self.from_mm[0], self.to_mm[1] - self.from_mm[1]);
        let len = dx.hypot(dy);
        let mut out = vec![vec![self.from_mm, self.to_mm]];
        if len > 1.0 {
            let head = 0.35 * len;
            let back = dy.atan2(dx) + std::f64::consts::PI;
            let wing = |turn: f64| {
                [
                    self.to_mm[0] + head * (back + turn).cos(),
                    self.to_mm[1] + head * (back + turn).sin(),
                ]
            };
            out.push(vec![wing(0.45), self.to_mm, wing(-0.45)]);
        }
        out
    }
}

/// The whole picture: every layer on the same x-y grid.
#[derive(Debug, Clone, PartialEq)]
pub struct DistortionMaps {
    pub volume: TargetVolume,
    /// Cells along x and y.
    pub cells: [usize; 2],
    /// Cell edges along x and y (mm).
    pub cell_mm: [f64; 2],
    pub layers: Vec<Layer>,
}

impl DistortionMaps {
    /// The picture of a calibration's model over its target volume, at
    /// the default resolution (the results step's and the report's).
    pub fn of(cal: &Calibration) -> Self {
        Self::compute(&cal.model, &cal.report.volume, &DistortionGridOptions::default())
    }

    /// Evaluate `model` at every cell centre (a place) of every layer of `volume`.
    /// A volume that is not finite and positive gives no layer.
    pub fn compute(model: &DistortionModel, volume: &TargetVolume, options: &DistortionGridOptions) -> Self {
        let ok = volume.size_mm.iter().all(|s| s.is_finite() && *s > 0.0)
            && volume.centre_mm.iter().all(|c| c.is_finite());
        let count = |size: f64, step: f64, max: usize| -> usize {
            if !(step.is_finite() && step > 0.0) {
                return 1;
            }
            ((size / step).round() as usize).clamp(1, max)
        };
        let nx = count(volume.size_mm[0], options.step_mm, MAX_CELLS_PER_AXIS).max(2);
        let ny = count(volume.size_mm[1], options.step_mm, MAX_CELLS_PER_AXIS).max(2);
        let nz = count(volume.size_mm[2], options.layer_mm, MAX_LAYERS);
        let cell_mm = [volume.size_mm[0] / nx as f64, volume.size_mm[1] / ny as f64];
        let lo = |a: usize| volume.centre_mm[a] - 0.5 * volume.size_mm[a];
        let layers = if ok {
            (0..nz)
                .map(|iz| {
                    let z_mm = lo(2) + (iz as f64 + 0.5) * volume.size_mm[2] / nz as f64;
                    let mut cells = Vec::with_capacity(nx * ny);
                    for iy in 0..ny {
                        for ix in 0..nx {
                            let x = lo(0) + (ix as f64 + 0.5) * cell_mm[0];
                            let y = lo(1) + (iy as f64 + 0.5) * cell_mm[1];
                            cells.push(PointCorrection::at_place(model, [x, y, z_mm]));
                        }
                    }
                    Layer { z_mm, cells }
                })
                .collect()
        } else {
            vec![]
        };
        Self {
            volume: *volume,
            cells: [nx, ny],
            cell_mm,
            layers,
        }
    }

    /// Whether these grids were computed from `model` (two cells
    /// evaluated again must come out the same, bit for bit).
    pub fn is_of(&self, model: &DistortionModel) -> bool {
        let Some(l) = self.layers.first() else {
            return false;
        };
        [0, l.cells.len() / 2].iter().all(|&i| {
            l.cells
                .get(i)
                .is_some_and(|c| PointCorrection::at_place(model, c.true_mm).same_bits(c))
        })
    }

    /// Lower x-y corner of the picture (mm).
    pub fn origin_mm(&self) -> [f64; 2] {
        [
            self.volume.centre_mm[0] - 0.5 * self.volume.size_mm[0],
            self.volume.centre_mm[1] - 0.5 * self.volume.size_mm[1],
        ]
    }

    /// Lower x-y corner of cell `(ix, iy)` (mm).
    pub fn cell_corner_mm(&self, ix: usize, iy: usize) -> [f64; 2] {
        let o = self.origin_mm();
        [
            o[0] + ix as f64 * self.cell_mm[0],
            o[1] + iy as f64 * self.cell_mm[1],
        ]
    }

    /// The cell of layer `layer` holding the x-y place, if any.
    pub fn cell_at(&self, layer: usize, x_mm: f64, y_mm: f64) -> Option<&PointCorrection> {
        let l = self.layers.get(layer)?;
        let o = self.origin_mm();
        let fx = (x_mm - o[0]) / self.cell_mm[0];
        let fy = (y_mm - o[1]) / self.cell_mm[1];
        if !(fx >= 0.0 && fy >= 0.0 && fx < self.cells[0] as f64 && fy < self.cells[1] as f64) {
            return None;
        }
        l.cells.get(fx as usize + self.cells[0] * fy as usize)
    }

    /// The top of the colour scale of a quantity, the same for all layers:
    /// the 99th percentile of its finite values (so one extreme cell
    /// outside the region does not wash out the rest), at least a small
    /// positive number.
    pub fn scale_max(&self, q: Quantity) -> f64 {
        let mut v: Vec<f64> = self
            .layers
            .iter()
            .flat_map(|l| l.cells.iter().map(move |c| c.value(q)))
            .filter(|v| v.is_finite())
            .collect();
        if v.is_empty() {
            return 1.0;
        }
        v.sort_by(f64::total_cmp);
        let i = ((v.len() - 1) as f64 * 0.99).round() as usize;
        v[i.min(v.len() - 1)].max(1e-3)
    }

    /// Largest value of a quantity over every layer (NaN when none is finite).
    pub fn max(&self, q: Quantity) -> f64 {
        self.layers
            .iter()
            .flat_map(|l| l.cells.iter().map(move |c| c.value(q)))
            .filter(|v| v.is_finite())
            .fold(f64::NAN, f64::max)
    }

    /// Arrows of the x-y correction of a layer, one per `stride` x `stride`
    /// cells (at the block's centre cell), all scaled alike so the longest
    /// over every layer spans 0.9 of the arrow spacing.
    pub fn arrows(&self, layer: usize, stride: usize) -> Vec<Arrow> {
        let stride = stride.max(1);
        let Some(l) = self.layers.get(layer) else {
            return vec![];
        };
        let longest = self
            .layers
            .iter()
            .flat_map(|l| l.cells.iter())
            .map(|c| c.correction_mm[0].hypot(c.correction_mm[1]))
            .filter(|v| v.is_finite())
            .fold(0.0, f64::max);
        if longest <= 0.0 {
            return vec![];
        }
        let spacing = stride as f64 * self.cell_mm[0].min(self.cell_mm[1]);
        let k = 0.9 * spacing / longest;
        let [nx, ny] = self.cells;
        let mut out = vec![];
        let mut iy = stride / 2;
        while iy < ny {
            let mut ix = stride / 2;
            while ix < nx {
                if let Some(c) = l.cells.get(ix + nx * iy)
                    && c.correction_mm.iter().all(|v| v.is_finite())
                {
                    let from = [c.true_mm[0], c.true_mm[1]];
                    out.push(Arrow {
                        from_mm: from,
                        to_mm: [from[0] + k * c.correction_mm[0], from[1] + k * c.correction_mm[1]],
                    });
                }
                ix += stride;
            }
            iy += stride;
        }
        out
    }

    /// The outline between inside and outside cells of a layer: the cell
    /// edges (mm, x-y) with an inside cell on one side and an outside one
    /// on the other.
    pub fn outline(&self, layer: usize) -> Vec<[[f64; 2]; 2]> {
        let Some(l) = self.layers.get(layer) else {
            return vec![];
        };
        let [nx, ny] = self.cells;
        let inside = |ix: usize, iy: usize| l.cells.get(ix + nx * iy).is_some_and(|c| c.inside);
        let mut out = vec![];
        for iy in 0..ny {
            for ix in 0..nx {
                let here = inside(ix, iy);
                let c = self.cell_corner_mm(ix, iy);
                let (w, h) = (self.cell_mm[0], self.cell_mm[1]);
                if ix + 1 < nx && here != inside(ix + 1, iy) {
                    out.push([[c[0] + w, c[1]], [c[0] + w, c[1] + h]]);
                }
                if iy + 1 < ny && here != inside(ix, iy + 1) {
                    out.push([[c[0], c[1] + h], [c[0] + w, c[1] + h]]);
                }
            }
        }
        out
    }

    /// Share of the cells of every layer the guard counts as inside.
    pub fn inside_fraction(&self) -> f64 {
        let (n, k) = self
            .layers
            .iter()
            .flat_map(|l| l.cells.iter())
            .fold((0usize, 0usize), |(n, k), c| (n + 1, k + usize::from(c.inside)));
        k as f64 / n.max(1) as f64
    }
}

/// A perceptual colour ramp (viridis: dark violet -> blue -> green ->
/// yellow) at `t` in 0..=1 (clamped; NaN gives grey), as RGB bytes.
pub fn ramp_colour(t: f64) -> [u8; 3] {
    const STOPS: [[u8; 3]; 9] = [
        [0x44, 0x01, 0x54],
        [0x47, 0x2d, 0x7b],
        [0x3b, 0x52, 0x8b],
        [0x2c, 0x72, 0x8e],
        [0x21, 0x91, 0x8c],
        [0x28, 0xae, 0x80],
        [0x5e, 0xc9, 0x62],
        [0xad, 0xdc, 0x30],
        [0xfd, 0xe7, 0x25],
    ];
    if !t.is_finite() {
        return [128, 128, 128];
    }
    let x = t.clamp(0.0, 1.0) * (STOPS.len() - 1) as f64;
    let i = (x as usize).min(STOPS.len() - 2);
    let f = x - i as f64;
    std::array::from_fn(|c| {
        let (a, b) = (f64::from(STOPS[i][c]), f64::from(STOPS[i + 1][c]));
        (a + f * (b - a)).round() as u8
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::core::basis::Normalisation;
    use crate::core::coverage::{RegionOptions, SampledRegion};
    use crate::core::model::{PolynomialField, VectorField};

    /// A model whose correction is a known linear field: e_p = (0.1 x, -0.05 y, 2),
    /// orientation a constant small rotation; region from a half of the volume.
    fn linear_model(volume: TargetVolume) -> DistortionModel {
        let points: Vec<[f64; 3]> = (0..21)
            .flat_map(|i| (0..21).map(move |j| (i, j)))
            .flat_map(|(i, j)| {
                [-5.0, 5.0].map(|dz| [-100.0 + 5.0 * i as f64, -100.0 + 10.0 * j as f64, 200.0 + dz])
            })
            .collect();
        let n = Normalisation::from_points(&points).unwrap();
        let targets: Vec<[f64; 3]> = points.iter().map(|p| [0.1 * p[0], -0.05 * p[1], 2.0]).collect();
        let position = VectorField::fit(&points, &targets, 1, n).unwrap();
        let q = (0.5f64.to_radians() / 2.0).sin();
        let orientation = VectorField::Polynomial(PolynomialField {
            degree: 0,
            normalisation: n,
            coefficients: vec![[0.0, 0.0, q]],
        });
        DistortionModel {
            position,
            orientation,
            region: SampledRegion::from_points(&points, volume, &RegionOptions::default()),
        }
    }

    fn volume() -> TargetVolume {
        TargetVolume {
            centre_mm: [0.0, 0.0, 200.0],
            size_mm: [200.0, 200.0, 20.0],
        }
    }

    #[test]
    fn cells_hold_the_known_field_inside_and_the_limited_one_outside() {
        let v = volume();
        let m = linear_model(v);
        let maps = DistortionMaps::compute(&m, &v, &DistortionGridOptions::default());
        assert!(maps.is_of(&m));
        let mut other = m.clone();
        if let Some(p) = other.orientation.as_polynomial_mut() {
            p.coefficients[0][0] += 1e-6;
        }
        assert!(!maps.is_of(&other));
        assert_eq!(maps.cells, [40, 40]);
        assert_eq!(maps.layers.len(), 2);
        assert!((maps.layers[0].z_mm - 195.0).abs() < 1e-9);
        // x < 0 was sampled: there the correction is the field at the
        // reading m with m + e(m) = t, by hand: m_x = t_x / 1.1, m_y = t_y / 0.95
        let c = maps.cell_at(0, -52.0, 31.0).unwrap();
        assert!(c.inside);
        assert_eq!(c.true_mm, [-52.5, 32.5, 195.0]);
        let m = [-52.5 / 1.1, 32.5 / 0.95, 193.0];
        let want = [0.1 * m[0], -0.05 * m[1], 2.0];
        for a in 0..3 {
            assert!((c.reading_mm[a] - m[a]).abs() < 1e-3, "{c:?}");
            assert!((c.correction_mm[a] - want[a]).abs() < 1e-3, "{c:?}");
        }
        assert!((c.orientation_deg - 0.5).abs() < 1e-6);
        // far in x > 0, outside: the limiter holds the correction near x = 0
        let far = maps.cell_at(1, 90.0, 0.0).unwrap();
        assert!(!far.inside);
        assert!(far.correction_mm[0] < 0.1 * 20.0, "{far:?}");
        assert!(
            (far.true_mm[0] - 92.5).abs() < 1e-9
                && (far.reading_mm[0] + far.correction_mm[0] - 92.5).abs() < 1e-3
        );
        // the outline runs between x = 0 and the guard's margin, as a vertical line
        let outline = maps.outline(0);
        assert!(!outline.is_empty());
        assert!(
            outline
                .iter()
                .all(|s| s[0][0] == s[1][0] && (0.0..=15.0).contains(&s[0][0])),
            "{outline:?}"
        );
        assert!((0.45..0.6).contains(&maps.inside_fraction()));
    }

    #[test]
    fn arrows_point_along_the_correction_and_fit_their_spacing() {
        let v = volume();
        let m = linear_model(v);
        let maps = DistortionMaps::compute(&m, &v, &DistortionGridOptions::default());
        let arrows = maps.arrows(0, 4);
        assert_eq!(arrows.len(), 100);
        let longest = arrows
            .iter()
            .map(|a| (a.to_mm[0] - a.from_mm[0]).hypot(a.to_mm[1] - a.from_mm[1]))
            .fold(0.0, f64::max);
        assert!(longest <= 0.9 * 20.0 + 1e-9 && longest > 5.0, "{longest}");
        for a in &arrows {
            let c = maps.cell_at(0, a.from_mm[0], a.from_mm[1]).unwrap();
            let (dx, dy) = (a.to_mm[0] - a.from_mm[0], a.to_mm[1] - a.from_mm[1]);
            let cross = dx * c.correction_mm[1] - dy * c.correction_mm[0];
            assert!(cross.abs() < 1e-9 && dx * c.correction_mm[0] >= 0.0);
        }
    }

    #[test]
    fn an_arrow_has_a_head_only_when_long_enough() {
        let short = Arrow {
            from_mm: [0.0, 0.0],
            to_mm: [0.5, 0.0],
        };
        assert_eq!(short.strokes().len(), 1);
        let long = Arrow {
            from_mm: [0.0, 0.0],
            to_mm: [10.0, 0.0],
        };
        let s = long.strokes();
        assert_eq!(s.len(), 2);
        // the head's wings lie behind the tip, one on each side
        let (l, r) = (s[1][0], s[1][2]);
        assert!(l[0] < 10.0 && r[0] < 10.0 && l[1] * r[1] < 0.0);
    }

    #[test]
    fn a_degenerate_volume_gives_no_layer_and_the_ramp_ends_right() {
        let v = TargetVolume {
            centre_mm: [0.0; 3],
            size_mm: [f64::NAN, 1.0, 1.0],
        };
        let m = linear_model(volume());
        assert!(
            DistortionMaps::compute(&m, &v, &DistortionGridOptions::default())
                .layers
                .is_empty()
        );
        assert_eq!(ramp_colour(0.0), [0x44, 0x01, 0x54]);
        assert_eq!(ramp_colour(1.0), [0xfd, 0xe7, 0x25]);
        assert_eq!(ramp_colour(7.0), [0xfd, 0xe7, 0x25]);
        assert_eq!(ramp_colour(f64::NAN), [128, 128, 128]);
        assert_eq!(ramp_colour(0.5), [0x21, 0x91, 0x8c]);
    }
}
