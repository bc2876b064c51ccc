//! Verification after a calibration: the corrected EM position of the rod
//! against its optical truth, live, and points captured automatically when
//! the rod is held still (static detection on the optical positions), each
//! the mean over its still window. The points are kept, shown as a table and
//! saved with the model (`<stem>.verify.csv`). Meanwhile the
//! stale-calibration alarm (`core::alarm`) watches the same pairs.

use crate::core::alarm::{AlarmStatus, AlarmSummary, CalibrationWatch};
use crate::core::calibration::Calibration;
use crate::core::hybrid::Setup;
use crate::core::sample::Sample;
use std::collections::VecDeque;
use std::path::Path;

/// The rod counts as still when its optical positions over this long stay
/// within [`STILL_RADIUS_MM`] of their mean (s of sample time).
pub const STILL_S: f64 = 1.0;
/// See [`STILL_S`] (mm). Optical noise is ~0.35 mm; a hand holding still ~1 mm.
pub const STILL_RADIUS_MM: f64 = 2.0;
/// After a capture, the rod must move this far before the next one (mm).
pub const MOVE_AWAY_MM: f64 = 10.0;

/// One verified point: means over a still window.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct VerifyPoint {
    /// Optical truth of the receiver (mm, transmitter frame).
    pub optical_mm: [f64; 3],
    /// Mean corrected EM position (mm, transmitter frame).
    pub corrected_mm: [f64; 3],
    /// |mean corrected - mean optical| (mm): the error of a steady reading.
    pub error_mm: f64,
    /// |mean measured - mean optical| (mm).
    pub uncorrected_error_mm: f64,
    /// Whether the readings were inside the fitted region (at least half of them).
    pub inside: bool,
    /// EM samples averaged.
    pub samples: usize,
}

#[derive(Debug, Clone, Copy)]
struct Reading {
    t_s: f64,
    optical: [f64; 3],
    corrected: [f64; 3],
    measured: [f64; 3],
    inside: bool,
}

/// Live verification state.
#[derive(Debug, Clone, Default)]
pub struct VerifyState {
    watch: Option<CalibrationWatch>,
    recent: VecDeque<Reading>,
    /// The stale-calibration alarm's latest status (None before any sample).
    pub alarm: Option<AlarmStatus>,
    /// Latest corrected receiver position (mm, transmitter frame).
    pub corrected_mm: Option<[f64; 3]>,
    /// Latest optical truth of the receiver (mm, transmitter frame).
    pub optical_mm: Option<[f64; 3]>,
    /// |corrected - optical| of the latest sample (mm).
    pub error_mm: Option<f64>,
    /// |measured - optical| of the latest sample (mm).
    pub uncorrected_error_mm: Option<f64>,
    /// Whether the latest pose was inside the fitted region.
    pub inside: Option<bool>,
    /// Recent corrected errors (mm).
    pub recent_errors_mm: VecDeque<f64>,
    /// Points captured so far.
    pub points: Vec<VerifyPoint>,
    /// Whether the rod is still right now (a capture is made or was made here).
    pub still: bool,
}

fn sub(a: [f64; 3], b: [f64; 3]) -> f64 {
    ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) + (a[2] - b[2]).powi(2)).sqrt()
}

fn mean(it: impl Iterator<Item = [f64; 3]>) -> [f64; 3] {
    let (mut s, mut n) = ([0.0; 3], 0usize);
    for p in it {
        s = [s[0] + p[0], s[1] + p[1], s[2] + p[2]];
        n += 1;
    }
    s.map(|x| x / n.max(1) as f64)
}

impl VerifyState {
    /// A fresh live state that keeps the points captured so far.
    pub fn restarted(&mut self) {
        let points = std::mem::take(&mut self.points);
        *self = Self {
            points,
            ..Self::default()
        };
    }

    pub fn mean_recent_error_mm(&self) -> Option<f64> {
        (!self.recent_errors_mm.is_empty())
            .then(|| self.recent_errors_mm.iter().sum::<f64>() / self.recent_errors_mm.len() as f64)
    }

    /// Feed samples; corrects each EM sample once the optical data around it
    /// have arrived (`core::live_pairs`) and watches the calibration
    /// (`core::alarm`). Returns true when a point was captured.
    pub fn push(&mut self, samples: &[Sample], cal: &Calibration, setup: &Setup) -> bool {
        let watch = self
            .watch
            .get_or_insert_with(|| CalibrationWatch::new(*setup, &cal.report));
        let watched = watch.push(samples, &cal.model);
        self.alarm = Some(watch.status());
        let mut captured = false;
        for w in watched {
            let c = w.correction.receiver_in_transmitter.translation.vector;
            let o = w.pair.truth.translation.vector;
            let meas = w.pair.measured.translation.vector;
            let r = Reading {
                t_s: w.pair.t_s,
                optical: [o.x, o.y, o.z],
                corrected: [c.x, c.y, c.z],
                measured: [meas.x, meas.y, meas.z],
                inside: w.correction.inside,
            };
            if !(r.optical.iter().chain(&r.corrected).all(|v| v.is_finite())) {
                continue;
            }
            let err = sub(r.corrected, r.optical);
            self.corrected_mm = Some(r.corrected);
            self.optical_mm = Some(r.optical);
            self.error_mm = Some(err);
            self.uncorrected_error_mm = Some(sub(r.measured, r.optical));
            self.inside = Some(r.inside);
            self.recent_errors_mm.push_back(err);
            if self.recent_errors_mm.len() > 40 {
                self.recent_errors_mm.pop_front();
            }
            self.recent.push_back(r);
            while self.recent.front().is_some_and(|f| r.t_s - f.t_s > STILL_S) {
                self.recent.pop_front();
            }
            captured |= self.detect_still();
        }
        captured
    }

    /// What the stale-calibration alarm saw since verification (re)started.
    pub fn alarm_summary(&self) -> Option<AlarmSummary> {
        self.watch.as_ref().map(|w| w.alarm().summary().clone())
    }

    /// What the witness receiver's alarm saw, when the calibration has one.
    pub fn witness_summary(&self) -> Option<AlarmSummary> {
        self.watch
            .as_ref()
            .and_then(|w| w.witness())
            .map(|(_, a)| a.summary().clone())
    }

    /// Static detection over the recent readings; captures a point when the
    /// rod has been still for [`STILL_S`] away from the last point.
    fn detect_still(&mut self) -> bool {
        let (Some(first), Some(last)) = (self.recent.front(), self.recent.back()) else {
            return false;
        };
        if last.t_s - first.t_s < 0.9 * STILL_S || self.recent.len() < 5 {
            self.still = false;
            return false;
        }
        let centre = mean(self.recent.iter().map(|r| r.optical));
        let still = self
            .recent
            .iter()
            .all(|r| sub(r.optical, centre) <= STILL_RADIUS_MM);
        let far_from_last = self
            .points
            .last()
            .is_none_or(|p| sub(p.optical_mm, centre) > MOVE_AWAY_MM);
        self.still = still;
        if !still || !far_from_last {
            return false;
        }
        let corrected = mean(self.recent.iter().map(|r| r.corrected));
        let measured = mean(self.recent.iter().map(|r| r.measured));
        self.points.push(VerifyPoint {
            optical_mm: centre,
            corrected_mm: corrected,
            error_mm: sub(corrected, centre),
            uncorrected_error_mm: sub(measured, centre),
            inside: 2 * self.recent.iter().filter(|r| r.inside).count() >= self.recent.len(),
            samples: self.recent.len(),
        });
        true
    }
}

/// Write verified points as CSV (atomically).
pub fn write_points(path: &Path, points: &[VerifyPoint]) -> std::io::Result<()> {
    crate::io::write_atomic(path, |w| {
        writeln!(
            w,
            "point,optical_x_mm,optical_y_mm,optical_z_mm,corrected_x_mm,corrected_y_mm,corrected_z_mm,\
             error_mm,uncorrected_error_mm,inside,samples"
        )?;
        for (i, p) in points.iter().enumerate() {
            writeln!(
                w,
                "{},{:.3},{:.3},{:.3},{:.3},{:.3},{:.3},{:.3},{:.3},{},{}",
                i + 1,
                p.optical_mm[0],
                p.optical_mm[1],
                p.optical_mm[2],
                p.corrected_mm[0],
                p.corrected_mm[1],
                p.corrected_mm[2],
                p.error_mm,
                p.uncorrected_error_mm,
                u8::from(p.inside),
                p.samples
            )?;
        }
        Ok(())
    })
}
