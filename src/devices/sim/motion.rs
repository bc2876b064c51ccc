//! The free-hand operator: sweep paths of the paper's patterns A-E (Fig. 8)
//! over the target volume, a hand that follows them with a varying speed,
//! slow wander, physiological tremor and slow tilts of the rod, and the
//! motions of the dedicated latency recordings (fast varied motion; quick
//! in-place strokes). Everything is a deterministic function of time once
//! drawn from a seeded generator.

use crate::core::coverage::TargetVolume;
use crate::core::pose::Pose;
use nalgebra::{Translation3, UnitQuaternion, Vector3};
use rand::Rng;
use std::f64::consts::TAU;

/// `amp * sin(omega * t + phase)`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct Harmonic {
    pub amp: f64,
    pub omega: f64,
    pub phase: f64,
}

impl Harmonic {
    fn random<R: Rng>(rng: &mut R, amp: (f64, f64), freq_hz: (f64, f64)) -> Self {
        Self {
            amp: rng.random_range(amp.0..=amp.1),
            omega: TAU * rng.random_range(freq_hz.0..=freq_hz.1),
            phase: rng.random_range(0.0..TAU),
        }
    }
    fn at(&self, t: f64) -> f64 {
        self.amp * (self.omega * t + self.phase).sin()
    }
}

fn sum(hs: &[Harmonic], t: f64) -> f64 {
    hs.iter().map(|h| h.at(t)).sum()
}

/// The operator's hand: everything but the path itself, as functions of
/// absolute time (s), so consecutive motions join without jumps.
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct Hand {
    /// Relative speed modulation `1 + sum a cos(omega t + phase)`, |sum a| <= 0.3.
    speed: Vec<Harmonic>,
    wander_mm: [Vec<Harmonic>; 3],
    tremor_mm: [Vec<Harmonic>; 3],
    /// Rotation vector of the rod's tilt (rad, transmitter frame).
    tilt_rad: [Vec<Harmonic>; 3],
    base: UnitQuaternion<f64>,
}

impl Hand {
    /// A hand drawn at random; `tilt_deg` and `roll_deg` bound the rod's tilts,
    /// `tilt_hz` their frequency band.
    pub fn random<R: Rng>(
        rng: &mut R,
        base: UnitQuaternion<f64>,
        tilt_deg: f64,
        roll_deg: f64,
        tilt_hz: (f64, f64),
    ) -> Self {
        let split = rng.random_range(0.35..0.65);
        let speed = vec![
            Harmonic::random(rng, (0.3 * split, 0.3 * split), (0.08, 0.25)),
            Harmonic::random(rng, (0.3 * (1.0 - split), 0.3 * (1.0 - split)), (0.3, 0.7)),
        ];
        let wander = |rng: &mut R, a: f64| {
            vec![
                Harmonic::random(rng, (0.6 * a, a), (0.04, 0.12)),
                Harmonic::random(rng, (0.3 * a, 0.5 * a), (0.15, 0.35)),
            ]
        };
        let wander_mm = [wander(rng, 3.0), wander(rng, 3.0), wander(rng, 1.2)];
        let tremor = |rng: &mut R| {
            vec![
                Harmonic::random(rng, (0.08, 0.2), (8.0, 12.0)),
                Harmonic::random(rng, (0.03, 0.08), (8.0, 12.0)),
            ]
        };
        let tremor_mm = [tremor(rng), tremor(rng), tremor(rng)];
        let tilt = |rng: &mut R, deg: f64| {
            let a = deg.to_radians();
            vec![
                Harmonic::random(rng, (0.45 * a, 0.65 * a), tilt_hz),
                Harmonic::random(rng, (0.2 * a, 0.35 * a), (tilt_hz.0 * 2.0, tilt_hz.1 * 2.0)),
            ]
        };
        let tilt_rad = [tilt(rng, tilt_deg), tilt(rng, tilt_deg), tilt(rng, roll_deg)];
        Self {
            speed,
            wander_mm,
            tremor_mm,
            tilt_rad,
            base,
        }
    }

    /// Path length covered between `t_start` and `t` at nominal speed `v0`.
    fn distance(&self, v0: f64, t_start: f64, t: f64) -> f64 {
        let extra: f64 = self
            .speed
            .iter()
            .map(|h| h.amp / h.omega * ((h.omega * t + h.phase).sin() - (h.omega * t_start + h.phase).sin()))
            .sum();
        v0 * (t - t_start + extra)
    }

    fn offset_mm(&self, t: f64) -> Vector3<f64> {
        Vector3::from_fn(|a, _| sum(&self.wander_mm[a], t) + sum(&self.tremor_mm[a], t))
    }

    fn rotation(&self, t: f64) -> UnitQuaternion<f64> {
        let v = Vector3::from_fn(|a, _| sum(&self.tilt_rad[a], t));
        UnitQuaternion::from_scaled_axis(v) * self.base
    }
}

/// A polyline with rounded corners, parameterised by arc length.
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct Path {
    points: Vec<Vector3<f64>>,
    cumulative_mm: Vec<f64>,
    /// Up-and-down motion through the slab (mm, as a function of arc
    /// length in mm), tapered to zero at both ends of the path.
    bob_mm: Option<Harmonic>,
    /// Sideways sway of the hand off the ideal line (mm, in the horizontal
    /// plane, perpendicular to the path), tapered like the bob.
    sway_mm: Option<Harmonic>,
}

impl Path {
    /// Through `corners`, each interior corner replaced by a quadratic Bezier
    /// blend of up to `radius_mm` on either side (a hand turns smoothly).
    pub fn rounded(corners: &[Vector3<f64>], radius_mm: f64) -> Self {
        // repeated corners would have no direction
        let mut distinct: Vec<Vector3<f64>> = Vec::with_capacity(corners.len());
        for c in corners {
            if distinct.last().is_none_or(|l| (c - l).norm() > 1e-6) {
                distinct.push(*c);
            }
        }
        let corners = &distinct[..];
        let mut points = Vec::new();
        if let Some(first) = corners.first() {
            points.push(*first);
        }
        for i in 1..corners.len() {
            let b = corners[i];
            if i + 1 < corners.len() {
                let (a, c) = (corners[i - 1], corners[i + 1]);
                let ra = radius_mm.min(0.5 * (b - a).norm());
                let rc = radius_mm.min(0.5 * (c - b).norm());
                let p0 = b + (a - b).normalize() * ra;
                let p2 = b + (c - b).normalize() * rc;
                for k in 0..=12 {
                    let s = k as f64 / 12.0;
                    points.push(p0 * (1.0 - s) * (1.0 - s) + b * (2.0 * s * (1.0 - s)) + p2 * (s * s));
                }
            } else {
                points.push(b);
            }
        }
        let mut cumulative_mm = Vec::with_capacity(points.len());
        let mut acc = 0.0;
        for (i, p) in points.iter().enumerate() {
            if i > 0 {
                acc += (p - points[i - 1]).norm();
            }
            cumulative_mm.push(acc);
        }
        Self {
            points,
            cumulative_mm,
            bob_mm: None,
            sway_mm: None,
        }
    }

    /// Add a sideways sway of `amp_mm` with the given wavelength.
    pub fn with_sway(mut self, amp_mm: f64, wavelength_mm: f64, phase: f64) -> Self {
        self.sway_mm = Some(Harmonic {
            amp: amp_mm,
            omega: TAU / wavelength_mm.max(1.0),
            phase,
        });
        self
    }

    /// Add an up-and-down (z) motion of `amp_mm` with the given wavelength.
    pub fn with_bob(mut self, amp_mm: f64, wavelength_mm: f64, phase: f64) -> Self {
        self.bob_mm = Some(Harmonic {
            amp: amp_mm,
            omega: TAU / wavelength_mm.max(1.0),
            phase,
        });
        self
    }

    pub fn length_mm(&self) -> f64 {
        self.cumulative_mm.last().copied().unwrap_or(0.0)
    }

    pub fn at(&self, s_mm: f64) -> Vector3<f64> {
        let n = self.points.len();
        if n == 0 {
            return Vector3::zeros();
        }
        let s = s_mm.clamp(0.0, self.length_mm());
        let j = self
            .cumulative_mm
            .partition_point(|&c| c < s)
            .clamp(1, n.max(2) - 1);
        if n == 1 {
            return self.points[0];
        }
        let (c0, c1) = (self.cumulative_mm[j - 1], self.cumulative_mm[j]);
        let f = if c1 > c0 { (s - c0) / (c1 - c0) } else { 0.0 };
        let mut p = self.points[j - 1] * (1.0 - f) + self.points[j] * f;
        let taper = (s.min(self.length_mm() - s) / 30.0).clamp(0.0, 1.0);
        if let Some(b) = &self.bob_mm {
            p.z += taper * b.at(s);
        }
        if let Some(w) = &self.sway_mm {
            // the direction blends from one vertex's tangent to the next, so
            // that the sway turns with the path instead of jumping at each
            // of a rounded corner's segments (until 2026-12-25 it took each
            // segment's own direction: jumps of up to 1.6 mm, 7.5 deg apart)
            let t = self.tangent_at(j - 1) * (1.0 - f) + self.tangent_at(j) * f;
            let across = Vector3::new(-t.y, t.x, 0.0);
            if across.norm() > 1e-9 {
                p += across.normalize() * (taper * w.at(s));
            }
        }
        p
    }

    /// Horizontal unit direction of the segment from point `k` to `k + 1`
    /// (None when it has no horizontal extent or does not exist).
    fn segment_direction(&self, k: usize) -> Option<Vector3<f64>> {
        let d = self.points.get(k + 1)? - self.points.get(k)?;
        let h = Vector3::new(d.x, d.y, 0.0);
        (h.norm() > 1e-9).then(|| h.normalize())
    }

    /// Horizontal tangent at point `i`: the mean of its two segments'
    /// directions (one at the ends).
    fn tangent_at(&self, i: usize) -> Vector3<f64> {
        let before = i.checked_sub(1).and_then(|k| self.segment_direction(k));
        let after = self.segment_direction(i);
        match (before, after) {
            (Some(a), Some(b)) if (a + b).norm() > 1e-9 => (a + b).normalize(),
            (_, Some(b)) => b,
            (Some(a), None) => a,
            (None, None) => Vector3::zeros(),
        }
    }

    pub fn end(&self) -> Vector3<f64> {
        self.points.last().copied().unwrap_or_else(Vector3::zeros)
    }
}

/// Which of the two sweeps of a pattern.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum SweepPath {
    /// The first sweep (rows along x for the rasters).
    V,
    /// The second sweep: the same volume along another path (rows along y).
    VPrime,
}

/// Corner points of a pattern's path over `volume` (mm, transmitter frame),
/// in the [`SweepStyle::Swaying`](super::SweepStyle::Swaying) layout: B a
/// coarse zig-zag, C/D/E rasters of 3/5/9 rows at alternating heights of
/// +-40% of the half thickness. `flip` mirrors the start corner, `shift_mm`
/// offsets the rows slightly, so repeated sweeps of one variant are not
/// identical.
pub(crate) fn pattern_corners(
    pattern: super::Pattern,
    path: SweepPath,
    volume: &TargetVolume,
    flip: [bool; 2],
    shift_mm: f64,
) -> Vec<Vector3<f64>> {
    use super::Pattern;
    let local: Vec<[f64; 3]> = match pattern {
        Pattern::A => line_a(),
        Pattern::B => vec![[-0.9, -0.9, -0.35], [0.9, 0.0, 0.0], [-0.9, 0.9, 0.35]],
        Pattern::C => rows(3, 0.4),
        Pattern::D => rows(5, 0.4),
        Pattern::E => rows(9, 0.4),
    };
    place(&local, pattern, path, volume, flip, shift_mm)
}

/// Corner points of a pattern's path in the
/// [`SweepStyle::Straight`](super::SweepStyle::Straight) layout: straight
/// passes spanning the volume edge to edge, evenly spaced from one edge to
/// the other (B 2, C 3, D 5, E 9 passes; A the same single line as
/// swaying), at alternating heights of `+-pass_z_mm` about the mid-plane.
/// V runs its passes along x, V' along y (so pattern B's two sweeps go
/// around the edge of the volume).
pub(crate) fn straight_corners(
    pattern: super::Pattern,
    path: SweepPath,
    volume: &TargetVolume,
    flip: [bool; 2],
    shift_mm: f64,
    pass_z_mm: f64,
) -> Vec<Vector3<f64>> {
    use super::Pattern;
    let half_z = 0.5 * volume.size_mm[2];
    let z = if half_z > 0.0 { pass_z_mm / half_z } else { 0.0 };
    let local = match pattern {
        Pattern::A => line_a(),
        Pattern::B => rows(2, z),
        Pattern::C => rows(3, z),
        Pattern::D => rows(5, z),
        Pattern::E => rows(9, z),
    };
    place(&local, pattern, path, volume, flip, shift_mm)
}

/// Pattern A: one straight line through the middle of the volume.
fn line_a() -> Vec<[f64; 3]> {
    vec![[-0.7, 0.0, 0.0], [0.7, 0.0, 0.0]]
}

/// `n` raster rows `(a, b, z)`, `a` along the row direction (overshooting
/// both edges by 3%), `b` across from edge to edge, both in -1..1, the
/// rows alternately at heights `-z` and `z` (fractions of the half
/// thickness).
fn rows(n: usize, z: f64) -> Vec<[f64; 3]> {
    let mut v = Vec::new();
    for i in 0..n {
        let b = -1.0 + 2.0 * i as f64 / (n.max(2) - 1) as f64;
        let zi = if i % 2 == 0 { -z } else { z };
        let (a0, a1) = if i % 2 == 0 { (-1.03, 1.03) } else { (1.03, -1.03) };
        v.push([a0, b, zi]);
        v.push([a1, b, zi]);
    }
    v
}

/// Map a local layout (`a`, `b`, `z` in -1..1) onto the volume for one of
/// the two paths, mirrored by `flip` and shifted by `shift_mm`.
fn place(
    local: &[[f64; 3]],
    pattern: super::Pattern,
    path: SweepPath,
    volume: &TargetVolume,
    flip: [bool; 2],
    shift_mm: f64,
) -> Vec<Vector3<f64>> {
    use super::Pattern;
    let h = [
        0.5 * volume.size_mm[0],
        0.5 * volume.size_mm[1],
        0.5 * volume.size_mm[2],
    ];
    let reversed = path == SweepPath::VPrime && pattern == Pattern::A;
    let mut out: Vec<Vector3<f64>> = local
        .iter()
        .map(|&[a, b, z]| {
            let (mut x, mut y) = match (path, pattern) {
                (SweepPath::V, _) | (SweepPath::VPrime, Pattern::A) => (a, b),
                (SweepPath::VPrime, _) => (b, a),
            };
            let z = if path == SweepPath::VPrime { -z } else { z };
            if flip[0] {
                x = -x;
            }
            if flip[1] {
                y = -y;
            }
            let shift = if pattern == Pattern::A { 0.0 } else { shift_mm };
            Vector3::new(
                volume.centre_mm[0] + x * h[0] + shift,
                volume.centre_mm[1] + y * h[1] + shift,
                volume.centre_mm[2] + z * h[2],
            )
        })
        .collect();
    if reversed {
        out.reverse();
    }
    out
}

/// Where the receiver is, as a function of physical time (s).
#[derive(Debug, Clone, PartialEq)]
pub(crate) enum Motion {
    /// Following `path` at nominal speed `speed_mm_s` from `t_start_s`.
    Sweep {
        path: Path,
        speed_mm_s: f64,
        t_start_s: f64,
        hand: Hand,
    },
    /// Fast varied motion: sums of sinusoids on a warped time axis, so the
    /// speed ranges from a near stop to several hundred mm/s.
    Varied {
        centre_mm: Vector3<f64>,
        axes: [Vec<Harmonic>; 3],
        /// Warp `tau(t) = w0 t + sum a/omega (1 - cos(omega t + phase))`.
        warp: (f64, Harmonic),
        hand: Hand,
    },
    /// Back-and-forth strokes of `amp` mm at `freq` Hz along a slowly
    /// turning direction, about a slowly moving centre.
    Strokes {
        centre_mm: Vector3<f64>,
        stroke: Harmonic,
        heading: Harmonic,
        heading0: f64,
        drift_mm: [Harmonic; 2],
        hand: Hand,
    },
    /// Held still (clamped rod): no wander, no tremor.
    Still { receiver_in_transmitter: Pose },
    /// The rig step: the rod turned back and forth about the transmitter
    /// axes in turn, held by a hand `lever_mm` above the receiver.
    Turns {
        centre_mm: Vector3<f64>,
        /// Per transmitter axis: the turn's harmonic (rad) and the time
        /// window (start, end in s) it is done in.
        turns: Vec<(usize, Harmonic, (f64, f64))>,
        /// From the hand to the receiver, rod upright (mm, transmitter frame).
        lever_mm: Vector3<f64>,
        hand: Hand,
    },
}

/// A smooth window: 0 outside `(a, b)`, 1 inside but for raised-cosine
/// ramps of `ramp` s at either end.
fn window(t: f64, (a, b): (f64, f64), ramp: f64) -> f64 {
    if t <= a || t >= b {
        return 0.0;
    }
    let edge = ((t - a).min(b - t) / ramp).min(1.0);
    0.5 - 0.5 * (std::f64::consts::PI * edge).cos()
}

impl Motion {
    pub fn receiver_in_transmitter(&self, t: f64) -> Pose {
        let (p, q) = match self {
            Motion::Sweep {
                path,
                speed_mm_s,
                t_start_s,
                hand,
            } => {
                let s = if t <= *t_start_s {
                    0.0
                } else {
                    hand.distance(*speed_mm_s, *t_start_s, t)
                };
                (path.at(s) + hand.offset_mm(t), hand.rotation(t))
            }
            Motion::Varied {
                centre_mm,
                axes,
                warp,
                hand,
            } => {
                let (w0, h) = warp;
                let tau = w0 * t + h.amp / h.omega * (h.phase.cos() - (h.omega * t + h.phase).cos());
                let p = centre_mm + Vector3::from_fn(|a, _| sum(&axes[a], tau));
                (p + hand.offset_mm(t), hand.rotation(t))
            }
            Motion::Strokes {
                centre_mm,
                stroke,
                heading,
                heading0,
                drift_mm,
                hand,
            } => {
                let th = heading0 + heading.at(t);
                let d = Vector3::new(th.cos(), th.sin(), 0.0);
                let c = centre_mm + Vector3::new(drift_mm[0].at(t), drift_mm[1].at(t), 0.0);
                (c + d * stroke.at(t) + hand.offset_mm(t), hand.rotation(t))
            }
            Motion::Still {
                receiver_in_transmitter,
            } => return *receiver_in_transmitter,
            Motion::Turns {
                centre_mm,
                turns,
                lever_mm,
                hand,
            } => {
                let mut theta = Vector3::zeros();
                for (axis, h, span) in turns {
                    theta[*axis] += window(t, *span, 1.5) * h.at(t);
                }
                let turn = UnitQuaternion::from_scaled_axis(theta);
                let grip = centre_mm - lever_mm + hand.offset_mm(t);
                (grip + turn * lever_mm, turn * hand.rotation(t))
            }
        };
        Pose::from_parts(Translation3::from(p), q)
    }

    /// Time (s) at which a sweep reaches the end of its path.
    pub fn sweep_end_s(&self) -> Option<f64> {
        let Motion::Sweep {
            path,
            speed_mm_s,
            t_start_s,
            hand,
        } = self
        else {
            return None;
        };
        let length = path.length_mm();
        let (mut lo, mut hi) = (
            *t_start_s + length / (1.4 * speed_mm_s),
            *t_start_s + length / (0.6 * speed_mm_s),
        );
        for _ in 0..60 {
            let mid = 0.5 * (lo + hi);
            if hand.distance(*speed_mm_s, *t_start_s, mid) < length {
                lo = mid;
            } else {
                hi = mid;
            }
        }
        Some(hi)
    }
}

/// Fast varied motion about `centre_mm` for a metal-free latency recording.
pub(crate) fn varied<R: Rng>(rng: &mut R, centre_mm: Vector3<f64>, size_mm: [f64; 3], hand: Hand) -> Motion {
    let axis = |rng: &mut R, half: f64| {
        vec![
            Harmonic::random(rng, (0.3 * half, 0.4 * half), (0.5, 0.85)),
            Harmonic::random(rng, (0.15 * half, 0.22 * half), (1.2, 1.7)),
            Harmonic::random(rng, (0.05 * half, 0.08 * half), (2.1, 3.0)),
        ]
    };
    let axes = [
        axis(rng, 0.5 * size_mm[0]),
        axis(rng, 0.5 * size_mm[1]),
        axis(rng, 0.5 * size_mm[2].max(20.0)),
    ];
    let warp = (1.0, Harmonic::random(rng, (0.92, 0.92), (0.06, 0.09)));
    Motion::Varied {
        centre_mm,
        axes,
        warp,
        hand,
    }
}

/// Which turns the simulated operator makes in the rig step.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default, clap::ValueEnum)]
pub enum RigTurns {
    /// Back and forth about the transmitter's x, then y, then z axis
    /// (+-30-40 deg at 0.3-0.5 Hz, overlapping a little), then all three.
    #[default]
    All,
    /// About the z axis only (rolling the rod): too poor to pin the transforms.
    One,
}

/// The rig step's turns about `centre_mm` for `duration_s` from `t0_s`.
pub(crate) fn turns<R: Rng>(
    rng: &mut R,
    centre_mm: Vector3<f64>,
    kind: RigTurns,
    t0_s: f64,
    duration_s: f64,
    hand: Hand,
) -> Motion {
    let mut list = Vec::new();
    let mut turn = |rng: &mut R, axis: usize, span: (f64, f64)| {
        let h = Harmonic::random(rng, (40f64.to_radians(), 55f64.to_radians()), (0.3, 0.5));
        list.push((axis, h, span));
    };
    match kind {
        RigTurns::All => {
            // each axis alone for a quarter of the time, then all together
            let q = 0.25 * duration_s;
            let order = match rng.random_range(0..3) {
                0 => [0, 1, 2],
                1 => [1, 2, 0],
                _ => [2, 0, 1],
            };
            for (k, &axis) in order.iter().enumerate() {
                let a = t0_s + k as f64 * q;
                turn(rng, axis, (a - 0.5, a + q + 0.5));
                turn(rng, axis, (t0_s + 3.0 * q, t0_s + duration_s + 1.0));
            }
        }
        RigTurns::One => turn(rng, 2, (t0_s - 1.0, t0_s + duration_s + 1.0)),
    }
    Motion::Turns {
        centre_mm,
        turns: list,
        lever_mm: Vector3::new(0.0, 0.0, -10.0),
        hand,
    }
}

/// Quick back-and-forth strokes about `centre_mm` for an in-place latency recording.
pub(crate) fn strokes<R: Rng>(rng: &mut R, centre_mm: Vector3<f64>, size_mm: [f64; 3], hand: Hand) -> Motion {
    let amp = rng.random_range(40.0..50.0);
    let stroke = Harmonic::random(rng, (amp, amp), (1.6, 2.0));
    let heading = Harmonic::random(rng, (0.6, 0.9), (0.05, 0.09));
    let drift = |rng: &mut R, half: f64| Harmonic::random(rng, (0.25 * half, 0.35 * half), (0.04, 0.08));
    Motion::Strokes {
        centre_mm,
        stroke,
        heading,
        heading0: rng.random_range(0.0..TAU),
        drift_mm: [drift(rng, 0.5 * size_mm[0]), drift(rng, 0.5 * size_mm[1])],
        hand,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_swaying_path_turns_its_corners_without_jumping() {
        // a raster's two rows and the turn between them, rounded as the
        // simulator rounds them, with the free hand's 12 mm sway
        let corners = [
            Vector3::new(-100.0, -50.0, 4.0),
            Vector3::new(100.0, -50.0, 4.0),
            Vector3::new(100.0, 0.0, -4.0),
            Vector3::new(-100.0, 0.0, -4.0),
        ];
        let path = Path::rounded(&corners, 12.0).with_sway(12.0, 180.0, 1.3);
        let ds = 0.01;
        let steps = (path.length_mm() / ds) as usize;
        let largest = (1..steps)
            .map(|k| (path.at(k as f64 * ds) - path.at((k - 1) as f64 * ds)).norm())
            .fold(0.0, f64::max);
        // the sway's own rate (12 mm over a 180 mm wavelength) and the turn
        // move the hand at most a few times ds per ds; a jump of a rounded
        // corner's segment (7.5 deg of a 12 mm sway) would be 1.6 mm
        assert!(
            largest < 5.0 * ds,
            "largest step {largest:.4} mm over {ds} mm of path"
        );
        // and the sway is there: the hand leaves the ideal line by up to 12 mm
        let off = (0..steps)
            .map(|k| {
                let p = path.at(k as f64 * ds);
                (p.y + 50.0).abs().min(p.y.abs())
            })
            .fold(0.0, f64::max);
        assert!(off > 8.0, "largest sway {off:.2} mm");
    }
}
