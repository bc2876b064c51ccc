//! The optical truth of the receiver position along one recording, for
//! interpolation at many shifted magnetic timestamps (the latency search
//! evaluates it once per sample per candidate lag).

use super::{TemporalError, median};
use crate::core::hybrid::{HybridOptions, OpticalStreams, Setup, receiver_in_transmitter_from_optical};
use crate::core::sample::Recording;
use nalgebra::Vector3;

/// The optical truth of the receiver position (transmitter frame, mm) at
/// the stylus timestamps of one recording.
#[derive(Clone)]
pub(super) struct Track {
    pub(super) t_s: Vec<f64>,
    pub(super) receiver_in_transmitter_mm: Vec<Vector3<f64>>,
    /// False where the optical data give no usable position.
    pub(super) usable: Vec<bool>,
    /// Widest bracket interpolated across (s): 1.6 optical periods, so a
    /// single missing sample is already a gap.
    max_gap_s: f64,
}

/// An interpolated point of a [`Track`].
pub(super) struct TrackPoint {
    pub(super) position_mm: Vector3<f64>,
    /// Time derivative of the interpolant (mm/s); zero unless asked for.
    pub(super) velocity_mm_s: Vector3<f64>,
    /// Index of the first sample of the bracketing segment.
    pub(super) segment: usize,
    /// True when the cubic interpolant was used (false: linear).
    pub(super) cubic: bool,
}

impl Track {
    pub(super) fn new(recording: &Recording, setup: &Setup) -> Result<Self, TemporalError> {
        let optical = OpticalStreams::from_recording(recording)?;
        let stylus = &optical.stylus;
        let mut steps_s: Vec<f64> = stylus
            .t_s
            .windows(2)
            .map(|w| w[1] - w[0])
            .filter(|d| *d > 0.0 && d.is_finite())
            .collect();
        if steps_s.is_empty() {
            return Err(TemporalError::TooLittleMotion(
                "fewer than two optical stylus samples".into(),
            ));
        }
        let bracket_s = HybridOptions::default().max_bracket_s;
        let max_gap_s = (1.6 * median(&mut steps_s)).min(bracket_s);
        let n = stylus.t_s.len();
        let mut track = Track {
            t_s: Vec::with_capacity(n),
            receiver_in_transmitter_mm: Vec::with_capacity(n),
            usable: Vec::with_capacity(n),
            max_gap_s,
        };
        for k in 0..n {
            let t_s = stylus.t_s[k];
            let truth = if stylus.valid[k] && t_s.is_finite() {
                optical
                    .generator
                    .at(t_s, bracket_s)
                    .map(|g| receiver_in_transmitter_from_optical(setup, &g, &stylus.poses[k]))
            } else {
                None
            };
            let p = truth.map(|x| x.translation.vector);
            let good = p.is_some_and(|p| p.iter().all(|v| v.is_finite())) && t_s.is_finite();
            track
                .t_s
                .push(if t_s.is_finite() { t_s } else { f64::NEG_INFINITY });
            track
                .receiver_in_transmitter_mm
                .push(p.filter(|_| good).unwrap_or_else(Vector3::zeros));
            track.usable.push(good);
        }
        Ok(track)
    }

    /// True when the segment `a..a+1` may be interpolated across.
    fn segment_usable(&self, a: usize) -> bool {
        let h = self.t_s[a + 1] - self.t_s[a];
        self.usable[a] && self.usable[a + 1] && h > 0.0 && h <= self.max_gap_s
    }

    /// The interpolated position (and, with `want_velocity`, its time
    /// derivative) at optical time `tau_s`; None in gaps and outside the
    /// track. Cubic (Lagrange through the samples `a-1..=a+2`) where those
    /// four are usable, which keeps the interpolation error of fast, curved
    /// motion (and the phase-dependent lag bias it causes) far below the
    /// noise; linear otherwise.
    pub(super) fn at(&self, tau_s: f64, want_velocity: bool) -> Option<TrackPoint> {
        let j = self.t_s.partition_point(|&t| t <= tau_s);
        if j == 0 || j >= self.t_s.len() {
            return None;
        }
        let a = j - 1;
        if !self.segment_usable(a) {
            return None;
        }
        if a >= 1 && a + 2 < self.t_s.len() && self.segment_usable(a - 1) && self.segment_usable(a + 1) {
            let (position_mm, velocity_mm_s) = self.cubic(a, tau_s, want_velocity);
            return Some(TrackPoint {
                position_mm,
                velocity_mm_s,
                segment: a,
                cubic: true,
            });
        }
        let h = self.t_s[j] - self.t_s[a];
        let alpha = (tau_s - self.t_s[a]) / h;
        let (pa, pb) = (
            self.receiver_in_transmitter_mm[a],
            self.receiver_in_transmitter_mm[j],
        );
        let d = pb - pa;
        Some(TrackPoint {
            position_mm: pa + d * alpha,
            velocity_mm_s: d * (1.0 / h),
            segment: a,
            cubic: false,
        })
    }

    /// Lagrange interpolation through the samples `a-1..=a+2` at `tau_s`:
    /// position and (with `want_velocity`) its derivative.
    fn cubic(&self, a: usize, tau_s: f64, want_velocity: bool) -> (Vector3<f64>, Vector3<f64>) {
        let ts = [self.t_s[a - 1], self.t_s[a], self.t_s[a + 1], self.t_s[a + 2]];
        let mut weight = [0.0; 4];
        let mut weight_slope = [0.0; 4];
        for (i, ti) in ts.iter().enumerate() {
            let mut prod = 1.0;
            let mut denom = 1.0;
            for (m, tm) in ts.iter().enumerate() {
                if m != i {
                    prod *= tau_s - tm;
                    denom *= ti - tm;
                }
            }
            weight[i] = prod / denom;
            if !want_velocity {
                continue;
            }
            // derivative: sum over l != i of prod_{m != i, l} (tau - t_m) / denom
            let mut d = 0.0;
            for l in 0..4 {
                if l == i {
                    continue;
                }
                let mut q = 1.0;
                for (m, tm) in ts.iter().enumerate() {
                    if m != i && m != l {
                        q *= tau_s - tm;
                    }
                }
                d += q;
            }
            weight_slope[i] = d / denom;
        }
        let mut position = Vector3::zeros();
        let mut velocity = Vector3::zeros();
        for i in 0..4 {
            let pi = self.receiver_in_transmitter_mm[a - 1 + i];
            position += pi * weight[i];
            velocity += pi * weight_slope[i];
        }
        (position, velocity)
    }

    /// Velocity over the segment `a..a+1` from the samples either side of
    /// it (`a-1` and `a+2`): its noise is independent of the noise of the
    /// interpolated position, which keeps the lag estimate unbiased when the
    /// sampling phases are locked (e.g. 40 Hz EM against 20 Hz optical).
    pub(super) fn wide_velocity(&self, a: usize) -> Option<Vector3<f64>> {
        if a == 0 || a + 2 >= self.t_s.len() {
            return None;
        }
        if !(self.segment_usable(a - 1) && self.segment_usable(a) && self.segment_usable(a + 1)) {
            return None;
        }
        let h = self.t_s[a + 2] - self.t_s[a - 1];
        let p = &self.receiver_in_transmitter_mm;
        Some((p[a + 2] - p[a - 1]) * (1.0 / h))
    }

    /// Append the track's noise-robust speeds (mm/s) to `out`.
    pub(super) fn speeds(&self, out: &mut Vec<f64>) {
        for a in 1..self.t_s.len().saturating_sub(2) {
            if let Some(v) = self.wide_velocity(a) {
                out.push(v.norm());
            }
        }
    }

    /// Earliest and latest usable timestamps (s).
    pub(super) fn usable_span_s(&self) -> (f64, f64) {
        let usable_t = || {
            self.t_s
                .iter()
                .zip(&self.usable)
                .filter(|(_, ok)| **ok)
                .map(|(t, _)| *t)
        };
        (
            usable_t().fold(f64::INFINITY, f64::min),
            usable_t().fold(f64::NEG_INFINITY, f64::max),
        )
    }
}
