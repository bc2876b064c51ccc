//! The stale-calibration alarm: while the optical tracker still sees the
//! rod, is the corrected EM position still as close to the optical truth as
//! the model promised there?
//!
//! Input: one hybrid pair at a time (latency-corrected, as the fit pairs
//! them: [`crate::core::live_pairs`]), reduced to the residual
//! `r = corrected EM - optical truth` (mm, transmitter frame) and the
//! model's expected error at that place `e`
//! ([`crate::core::model::Correction::expected_error_mm`], from the error
//! map of `core::coverage`).
//!
//! Statistic: over the pairs of the last [`AlarmOptions::window_s`], the
//! mean residual `X = |mean r|` against what a holding calibration leaves
//! in such a mean, `Y = sqrt(mean e^2 + sigma^2 / n)` (`sigma` the pairs'
//! noise, 3-D RMS, from the fit report; `n` pairs). A still-valid
//! model leaves its local bias (about `e`) and averaged-down noise; a world
//! that changed adds a smooth offset that does not average away. The ratio
//! `rho = X / (tolerance * Y)` feeds a one-sided CUSUM in time,
//! `S <- max(0, S + dt * (rho - 1))`: the alarm is raised when `S` reaches
//! [`AlarmOptions::raise_s`] (so a ratio of 2 raises it in `raise_s`
//! seconds, a brief excursion over a badly fitted spot does not), and
//! cleared (hysteresis) once `rho` has stayed below
//! [`AlarmOptions::clear_ratio`] for [`AlarmOptions::clear_s`]. Nothing is
//! decided on fewer than [`AlarmOptions::min_pairs`] pairs in the window;
//! a gap in the pairs longer than [`AlarmOptions::max_gap_s`] (the rod
//! occluded) empties the window and holds the state.
//!
//! A pair whose residual is gross (over [`AlarmOptions::gross_mm`] and
//! [`AlarmOptions::gross_factor`] times its expected error: the EM
//! tracker's solve jumping near metal, seen on the simulator's harder
//! field) is counted and kept out of the window; gross pairs without a
//! normal one in between for [`AlarmOptions::gross_persist_s`] make the
//! calibration stale.
//!
//! With a witness receiver ([`CalibrationWatch::with_witness`]) the witness
//! decides whether the world changed, and the rod's excess alone is
//! [`AlarmState::Local`]: a place the model corrects poorly.
//!
//! The tolerance, 1.8, is the error map's own accuracy (its true /
//! expected ratio at the 90th percentile: 1.3-2.2 on the simulator's
//! pattern D calibrations; about 1.5 before the map was built from the
//! less pessimistic of two held-out schemes, when the tolerance was 1.5).
//! Lower ones flag the 2 mm transmitter shift more often on the rigs they
//! were tried on (1.4: 95% against 74-76% on rig seeds 1-2) but not on
//! others (rig 4: 21 of 50 unchanged sessions alarmed at 1.4, 2 at 1.8);
//! the shift is what a witness receiver ([`WitnessReference`]) sees at
//! once. Window, CUSUM level and gross gate were chosen on the simulator's
//! scenarios (`devices::sim::WorldChange`, both sweep styles and both
//! fields; example `alarm_scenarios`), and the rates are in README
//! ("Stale-calibration alarm").

use crate::core::calibration::FitReport;
use crate::core::clock::ClockCorrection;
use crate::core::hybrid::{HybridOptions, Pair, Setup};
use crate::core::live_pairs::LivePairing;
use crate::core::model::{Correction, DistortionModel};
use crate::core::sample::Sample;
use serde::{Deserialize, Serialize};
use std::collections::VecDeque;

/// Settings of the detector; `Default` is what emcal uses.
#[derive(Debug, Clone, PartialEq)]
pub struct AlarmOptions {
    /// Length of the window the mean residual is taken over (s).
    pub window_s: f64,
    /// Fewest pairs in the window before anything is decided.
    pub min_pairs: usize,
    /// Noise of one pair's position error, 3-D RMS (mm): the fit
    /// report's `noise_position_rms_mm`.
    pub noise_rms_mm: f64,
    /// How far past the expected error the mean residual may go before it
    /// counts as evidence (the error map's accuracy: its true / expected
    /// ratio reaches 1.3-2.2 at its 90th percentile on the simulator's
    /// pattern D calibrations).
    pub tolerance: f64,
    /// Smallest expected error used (mm), for a map that promises ~0.
    pub floor_mm: f64,
    /// Expected error where the model gives none (NaN) (mm): the model's
    /// estimated accuracy.
    pub fallback_expected_mm: f64,
    /// CUSUM level that raises the alarm (seconds of ratio 2).
    pub raise_s: f64,
    /// Ratio below which the alarm may clear.
    pub clear_ratio: f64,
    /// Time the ratio must stay below `clear_ratio` to clear the alarm (s).
    pub clear_s: f64,
    /// A longer gap between pairs empties the window (s).
    pub max_gap_s: f64,
    /// A pair whose residual exceeds both `gross_mm` and `gross_factor`
    /// times its expected error is a gross failure of the EM reading (the
    /// tracker's solve jumping near metal), not evidence of a slow change:
    /// it is counted and kept out of the window ...
    pub gross_mm: f64,
    pub gross_factor: f64,
    /// ... unless gross pairs go on for this long without a normal one in
    /// between: then the calibration is stale (s).
    pub gross_persist_s: f64,
}

impl Default for AlarmOptions {
    fn default() -> Self {
        Self {
            window_s: 1.5,
            min_pairs: 12,
            noise_rms_mm: 1.8,
            tolerance: 1.8,
            floor_mm: 0.3,
            fallback_expected_mm: 1.0,
            raise_s: 0.25,
            clear_ratio: 0.7,
            clear_s: 3.0,
            max_gap_s: 0.5,
            gross_mm: 25.0,
            gross_factor: 4.0,
            gross_persist_s: 2.0,
        }
    }
}

impl AlarmOptions {
    /// The defaults with the noise and the fallback of a fit report:
    /// `noise_rms_mm` its pairs' noise, `estimated_mm` its estimated
    /// accuracy (either ignored when not a positive finite number).
    pub fn for_model(noise_rms_mm: f64, estimated_mm: f64) -> Self {
        let d = Self::default();
        let ok = |v: f64| v.is_finite() && v > 0.0;
        Self {
            noise_rms_mm: if ok(noise_rms_mm) {
                noise_rms_mm
            } else {
                d.noise_rms_mm
            },
            fallback_expected_mm: if ok(estimated_mm) {
                estimated_mm
            } else {
                d.fallback_expected_mm
            },
            ..d
        }
    }
}

/// What the alarm says.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum AlarmState {
    /// Too few pairs yet (the rod not seen, or just started).
    #[default]
    Waiting,
    /// The calibration holds.
    Holds,
    /// The calibration is stale.
    Stale,
    /// The rod's residual is past what the model promised here while the
    /// witness receiver holds: most likely the field is as calibrated and
    /// the correction is poor at this place (a sharp feature of the field the model
    /// smooths over, a rod orientation the sweeps did not show), or a
    /// change too local for the witness to feel. Only the combined state
    /// of a [`CalibrationWatch`] with a witness says this; without one,
    /// the rod's excess is [`AlarmState::Stale`].
    Local,
}

impl AlarmState {
    pub fn as_str(self) -> &'static str {
        match self {
            AlarmState::Waiting => "WAITING",
            AlarmState::Holds => "HOLDS",
            AlarmState::Stale => "STALE",
            AlarmState::Local => "LOCAL",
        }
    }
}

/// What an alarm watches.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum AlarmSource {
    /// The rod's corrected EM position against the optical truth.
    #[default]
    Rod,
    /// The witness receiver fixed to the table against its reading at
    /// calibration ([`WitnessReference`]).
    Witness,
}

impl AlarmSource {
    pub fn as_str(self) -> &'static str {
        match self {
            AlarmSource::Rod => "rod",
            AlarmSource::Witness => "witness",
        }
    }
}

/// The live reading of the alarm.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct AlarmStatus {
    pub state: AlarmState,
    /// What this alarm watches (the rod, or the witness receiver).
    pub source: AlarmSource,
    /// |mean residual| over the window (mm); NaN before the first window.
    pub residual_mm: f64,
    /// What a holding calibration leaves in that mean (mm).
    pub expected_mm: f64,
    /// `residual / (tolerance * expected)`.
    pub ratio: f64,
    /// Pairs in the window.
    pub pairs: usize,
    /// Time of the latest pair (s, magnetic host clock).
    pub t_s: f64,
}

impl AlarmStatus {
    /// One line for people: "calibration holds: residual 1.2 mm vs
    /// expected 1.0 mm", "STALE: residual 4.1 mm vs expected 1.0 mm".
    pub fn describe(&self) -> String {
        if self.source == AlarmSource::Witness {
            let nums = format!(
                "the witness moved {:.1} mm vs {:.1} mm expected",
                self.residual_mm, self.expected_mm
            );
            return match self.state {
                AlarmState::Waiting => "calibration check: waiting for the witness receiver".into(),
                AlarmState::Holds => format!("calibration holds: {nums}"),
                AlarmState::Stale => format!("STALE calibration: {nums}"),
                AlarmState::Local => format!("calibration holds: {nums}"),
            };
        }
        let nums = format!(
            "residual {:.1} mm vs expected {:.1} mm",
            self.residual_mm, self.expected_mm
        );
        match self.state {
            AlarmState::Waiting => "calibration check: waiting for the optical tracker to see the rod".into(),
            AlarmState::Holds => format!("calibration holds: {nums}"),
            AlarmState::Stale => format!("STALE calibration: {nums}"),
            AlarmState::Local => format!("correction poor here: {nums} (the witness has not moved)"),
        }
    }
}

/// A change of the alarm's state.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AlarmEvent {
    /// Time of the pair that decided (s, magnetic host clock).
    pub t_s: f64,
    pub from: AlarmState,
    pub status: AlarmStatus,
}

/// What an alarm saw over a session, for reports.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct AlarmSummary {
    /// State at the end.
    pub state: AlarmState,
    /// Pairs watched.
    pub pairs: usize,
    /// Time from the first to the latest pair (s).
    pub watched_s: f64,
    /// Times the alarm was raised.
    pub raised: usize,
    /// Time spent stale (s).
    pub stale_s: f64,
    /// Largest window ratio seen (see [`AlarmStatus::ratio`]).
    pub max_ratio: f64,
    /// Pairs held out as gross failures ([`AlarmOptions::gross_mm`]).
    pub gross_pairs: usize,
    /// Every state change, in order.
    pub events: Vec<AlarmEvent>,
    /// The latest status.
    pub last: AlarmStatus,
}

#[derive(Debug, Clone, Copy)]
struct Entry {
    t_s: f64,
    r: [f64; 3],
    e2: f64,
}

/// The sequential detector; feed it with [`StaleAlarm::push`].
#[derive(Debug, Clone)]
pub struct StaleAlarm {
    options: AlarmOptions,
    window: VecDeque<Entry>,
    sum_r: [f64; 3],
    sum_e2: f64,
    cusum_s: f64,
    below_s: f64,
    /// Time of the first gross pair of the current run of them.
    gross_since_s: Option<f64>,
    last_t_s: Option<f64>,
    status: AlarmStatus,
    summary: AlarmSummary,
    first_t_s: Option<f64>,
}

impl StaleAlarm {
    pub fn new(options: AlarmOptions) -> Self {
        Self {
            options,
            window: VecDeque::new(),
            sum_r: [0.0; 3],
            sum_e2: 0.0,
            cusum_s: 0.0,
            below_s: 0.0,
            gross_since_s: None,
            last_t_s: None,
            status: AlarmStatus {
                residual_mm: f64::NAN,
                expected_mm: f64::NAN,
                ratio: f64::NAN,
                ..AlarmStatus::default()
            },
            summary: AlarmSummary::default(),
            first_t_s: None,
        }
    }

    /// The detector on a witness receiver's reading against its reference
    /// ([`WitnessReference::alarm_options`]): the same statistic, with the
    /// reading's offset from the reference as the residual.
    pub fn witness(options: AlarmOptions) -> Self {
        let mut a = Self::new(options);
        a.status.source = AlarmSource::Witness;
        a.summary.last.source = AlarmSource::Witness;
        a
    }

    pub fn options(&self) -> &AlarmOptions {
        &self.options
    }

    pub fn status(&self) -> AlarmStatus {
        self.status
    }

    pub fn summary(&self) -> &AlarmSummary {
        &self.summary
    }

    /// One pair: `t_s` its time (s, increasing), `residual_mm` corrected
    /// EM minus optical truth (mm), `expected_mm` the model's expected
    /// error there (NaN: the fallback). Non-finite residuals and times
    /// going backwards are ignored. Returns the state change it caused.
    pub fn push(&mut self, t_s: f64, residual_mm: [f64; 3], expected_mm: f64) -> Option<AlarmEvent> {
        if !(t_s.is_finite() && residual_mm.iter().all(|v| v.is_finite())) {
            return None;
        }
        let dt = match self.last_t_s {
            Some(last) if t_s < last => return None,
            Some(last) if t_s - last > self.options.max_gap_s => {
                self.clear_window();
                0.0
            }
            Some(last) => t_s - last,
            None => 0.0,
        };
        self.last_t_s = Some(t_s);
        let first = *self.first_t_s.get_or_insert(t_s);
        self.summary.pairs += 1;
        self.summary.watched_s = t_s - first;
        if self.status.state == AlarmState::Stale {
            self.summary.stale_s += dt;
        }
        self.status.t_s = t_s;
        let o = &self.options;
        let e = if expected_mm.is_finite() && expected_mm >= 0.0 {
            expected_mm
        } else {
            o.fallback_expected_mm
        }
        .max(o.floor_mm);
        let norm = (residual_mm[0].powi(2) + residual_mm[1].powi(2) + residual_mm[2].powi(2)).sqrt();
        if norm > o.gross_mm.max(o.gross_factor * e) {
            self.summary.gross_pairs += 1;
            let since = *self.gross_since_s.get_or_insert(t_s);
            let persisted = t_s - since >= o.gross_persist_s;
            return self.decide(t_s, persisted);
        }
        self.gross_since_s = None;
        self.add(Entry {
            t_s,
            r: residual_mm,
            e2: e * e,
        });
        let o = &self.options;
        let n = self.window.len();
        self.status.pairs = n;
        if n < o.min_pairs.max(1) {
            self.summary.last = self.status;
            return None;
        }
        let nf = n as f64;
        let m = self.sum_r.map(|s| s / nf);
        let x = (m[0] * m[0] + m[1] * m[1] + m[2] * m[2]).sqrt();
        let y = (self.sum_e2.max(0.0) / nf + o.noise_rms_mm.powi(2) / nf).sqrt();
        let ratio = x / (o.tolerance * y).max(1e-9);
        self.status.residual_mm = x;
        self.status.expected_mm = y;
        self.status.ratio = ratio;
        self.summary.max_ratio = self.summary.max_ratio.max(ratio);
        // at most one window's worth of time per step (a gap was handled above)
        let dt = dt.min(o.window_s);
        self.cusum_s = (self.cusum_s + dt * (ratio - 1.0)).clamp(0.0, 4.0 * o.raise_s);
        self.below_s = if ratio < o.clear_ratio {
            self.below_s + dt
        } else {
            0.0
        };
        self.decide(t_s, false)
    }

    /// Add a pair to the window and drop those older than the window.
    fn add(&mut self, entry: Entry) {
        for (s, r) in self.sum_r.iter_mut().zip(entry.r) {
            *s += r;
        }
        self.sum_e2 += entry.e2;
        self.window.push_back(entry);
        while let Some(f) = self
            .window
            .front()
            .filter(|f| entry.t_s - f.t_s > self.options.window_s)
            .copied()
        {
            self.window.pop_front();
            for (s, r) in self.sum_r.iter_mut().zip(f.r) {
                *s -= r;
            }
            self.sum_e2 -= f.e2;
        }
    }

    /// The state after a pair; `gross` (a long run of gross pairs) forces stale.
    fn decide(&mut self, t_s: f64, gross: bool) -> Option<AlarmEvent> {
        let o = &self.options;
        let from = self.status.state;
        let to = match from {
            _ if gross => AlarmState::Stale,
            AlarmState::Waiting | AlarmState::Holds if self.cusum_s >= o.raise_s => AlarmState::Stale,
            AlarmState::Waiting if self.window.len() >= o.min_pairs.max(1) => AlarmState::Holds,
            AlarmState::Stale if self.below_s >= o.clear_s => {
                self.cusum_s = 0.0;
                AlarmState::Holds
            }
            s => s,
        };
        self.status.state = to;
        self.summary.state = to;
        self.summary.last = self.status;
        if to == from {
            return None;
        }
        if to == AlarmState::Stale {
            self.summary.raised += 1;
        }
        let event = AlarmEvent {
            t_s,
            from,
            status: self.status,
        };
        self.summary.events.push(event);
        Some(event)
    }

    /// Forget the window (e.g. the rod was out of sight); the state stays.
    pub fn clear_window(&mut self) {
        self.window.clear();
        self.sum_r = [0.0; 3];
        self.sum_e2 = 0.0;
        self.below_s = 0.0;
    }
}

/// A pair of the live stream with its correction and what the alarm made of it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct WatchedPair {
    pub pair: Pair,
    /// The model's correction of the pair's measured pose.
    pub correction: Correction,
    /// The state change this pair caused.
    pub event: Option<AlarmEvent>,
}

/// A witness receiver's reading at calibration: a second EM receiver fixed
/// to the table beside the volume, recorded with the sweeps
/// ([`crate::core::sample::Tool::Witness`] samples). A world that changes
/// after the calibration (the transmitter slipping in its mount, the bed or
/// the plate moved, metal brought near) moves its reading, whether or not
/// the optical tracker sees the rod.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct WitnessReference {
    /// Median of its valid readings (mm, transmitter frame, as measured).
    pub position_mm: [f64; 3],
    /// RMS 3-D distance of those readings from the median (mm): its noise
    /// (readings over [`WitnessReference::GROSS_MM`] away left out).
    pub noise_rms_mm: f64,
    /// Valid readings behind it.
    pub readings: usize,
}

impl WitnessReference {
    /// Fewest valid readings for a reference (1 s at 40 Hz).
    pub const MIN_READINGS: usize = 40;
    /// Readings farther than this from the median are gross (the solve
    /// jumping) and left out of the noise (mm).
    pub const GROSS_MM: f64 = 10.0;
    /// Largest noise of a usable reference (mm RMS, 3-D).
    pub const MAX_NOISE_MM: f64 = 5.0;
    /// How far a steady witness's windowed mean may stray from its
    /// reference (mm): slow drift of a real tracker's reading (tenths of a
    /// millimetre over minutes) and the reference's own scatter; the alarm
    /// allows [`AlarmOptions::tolerance`] times this, in quadrature with the
    /// window's noise.
    pub const STEADY_MM: f64 = 0.5;

    /// The reference from the witness samples among `samples` (any order);
    /// None with fewer than [`Self::MIN_READINGS`] valid, finite ones.
    pub fn from_samples<'a>(samples: impl IntoIterator<Item = &'a Sample>) -> Option<Self> {
        let p: Vec<[f64; 3]> = samples
            .into_iter()
            .filter(|s| s.tool == crate::core::sample::Tool::Witness && s.valid)
            .map(|s| {
                let v = s.tool_in_device.translation.vector;
                [v.x, v.y, v.z]
            })
            .filter(|p| p.iter().all(|v| v.is_finite()))
            .collect();
        if p.len() < Self::MIN_READINGS {
            return None;
        }
        let median: [f64; 3] = std::array::from_fn(|a| {
            let mut v: Vec<f64> = p.iter().map(|q| q[a]).collect();
            v.sort_by(f64::total_cmp);
            v[v.len() / 2]
        });
        let d2: Vec<f64> = p
            .iter()
            .map(|q| (0..3).map(|a| (q[a] - median[a]).powi(2)).sum::<f64>())
            .filter(|d2| *d2 <= Self::GROSS_MM * Self::GROSS_MM)
            .collect();
        let noise_rms_mm = (d2.iter().sum::<f64>() / d2.len().max(1) as f64).sqrt();
        Some(Self {
            position_mm: median,
            noise_rms_mm,
            readings: p.len(),
        })
    }

    /// The detector's settings for this witness: its own noise, the rod
    /// alarm's tolerance, window and CUSUM, and a gross gate at
    /// [`Self::GROSS_MM`] (a witness reading that far off for
    /// [`AlarmOptions::gross_persist_s`] makes the calibration stale).
    pub fn alarm_options(&self) -> AlarmOptions {
        AlarmOptions {
            noise_rms_mm: self.noise_rms_mm.max(0.01),
            floor_mm: Self::STEADY_MM,
            fallback_expected_mm: Self::STEADY_MM,
            gross_mm: Self::GROSS_MM,
            gross_factor: 0.0,
            ..AlarmOptions::default()
        }
    }

    /// Whether it is usable: finite, from enough readings, and steady
    /// (noise at most [`Self::MAX_NOISE_MM`]; more, and the witness moved
    /// during the sweeps or its place is too distorted to read).
    pub fn is_valid(&self) -> bool {
        self.position_mm.iter().all(|v| v.is_finite())
            && self.noise_rms_mm.is_finite()
            && (0.0..=Self::MAX_NOISE_MM).contains(&self.noise_rms_mm)
            && self.readings >= Self::MIN_READINGS
    }
}

/// Live pairing, correction and the alarm together: what the verify step
/// and `serve` run on the samples of both trackers. With a witness
/// reference in the fit report, the witness receiver's samples are watched
/// too, and the witness decides whether the field changed: the
/// calibration is stale when the witness says so, and the rod's excess
/// while the witness holds is [`AlarmState::Local`], a correction poor at
/// that place rather than a changed world ([`Self::status`],
/// [`Self::take_changes`]). Without a witness (or before it is seen) the
/// rod's alarm alone says stale.
///
/// Why: on the simulator's harder field (a metal object by a corner) the
/// model's error near the object is 30-60 mm where the calibration's
/// held-out errors, a few mm from the live path, showed 5-15 mm; 11-14%
/// of unchanged 60 s sessions passed such a spot and the rod's alarm
/// fired, while the witness alone flagged 98.5-100% of the changes with
/// no false alarm on both fields (4 rigs; README, "Stale-calibration
/// alarm").
#[derive(Debug, Clone)]
pub struct CalibrationWatch {
    pairing: LivePairing,
    alarm: StaleAlarm,
    setup: Setup,
    clock: ClockCorrection,
    witness: Option<(WitnessReference, StaleAlarm)>,
    /// The combined state and its changes not yet taken.
    state: AlarmState,
    changes: Vec<AlarmEvent>,
}

impl CalibrationWatch {
    /// Watch with the set-up the model was fitted with and its fit report
    /// (latency, pairs' noise and estimated accuracy). The report's clock
    /// drift is not used: estimated on a minute of sweeps (+-10-16 ppm
    /// when there is none, README), extrapolated to hours after the
    /// calibration it would shift the pairing by tenths of a second (a few
    /// mm of residual at hand speed); the devices stamp samples with the
    /// one host clock.
    pub fn new(setup: Setup, report: &FitReport) -> Self {
        let options =
            AlarmOptions::for_model(report.cv.noise_position_rms_mm, report.cv.estimated_accuracy_mm);
        let clock = ClockCorrection {
            drift_ppm: 0.0,
            ..report.latency.clock()
        };
        let watch = Self::with_options(setup, clock, options);
        match report.witness {
            Some(w) => watch.with_witness(w),
            None => watch,
        }
    }

    /// Watch a witness receiver against `reference` too (ignored when the
    /// reference is not [`WitnessReference::is_valid`]).
    pub fn with_witness(mut self, reference: WitnessReference) -> Self {
        if reference.is_valid() {
            self.witness = Some((reference, StaleAlarm::witness(reference.alarm_options())));
        }
        self
    }

    pub fn with_options(setup: Setup, clock: ClockCorrection, options: AlarmOptions) -> Self {
        Self {
            pairing: LivePairing::default(),
            alarm: StaleAlarm::new(options),
            setup,
            clock,
            witness: None,
            state: AlarmState::Waiting,
            changes: Vec::new(),
        }
    }

    /// The rod's alarm (corrected EM against optical).
    pub fn alarm(&self) -> &StaleAlarm {
        &self.alarm
    }

    /// The witness's alarm and reference, when the calibration has one.
    pub fn witness(&self) -> Option<(&WitnessReference, &StaleAlarm)> {
        self.witness.as_ref().map(|(r, a)| (r, a))
    }

    /// Both alarms in one: the witness's when it is stale; the rod's
    /// excess as [`AlarmState::Local`] while the witness holds; else the
    /// rod's, unless it is still waiting and the witness is not.
    pub fn status(&self) -> AlarmStatus {
        let rod = self.alarm.status();
        match &self.witness {
            Some((_, w)) => {
                let w = w.status();
                match (rod.state, w.state) {
                    (_, AlarmState::Stale) => w,
                    (AlarmState::Stale, AlarmState::Holds) => AlarmStatus {
                        state: AlarmState::Local,
                        ..rod
                    },
                    (AlarmState::Waiting, AlarmState::Holds) => w,
                    _ => rod,
                }
            }
            None => rod,
        }
    }

    /// Changes of the combined state ([`Self::status`]) since the last call.
    pub fn take_changes(&mut self) -> Vec<AlarmEvent> {
        std::mem::take(&mut self.changes)
    }

    fn note_combined(&mut self, t_s: f64) {
        let status = self.status();
        if status.state != self.state {
            self.changes.push(AlarmEvent {
                t_s,
                from: self.state,
                status,
            });
            self.state = status.state;
        }
    }

    /// Feed samples of both trackers; returns the pairs completed by them
    /// (their events are the rod alarm's; the combined state's changes,
    /// the witness's included, come from [`Self::take_changes`]).
    pub fn push(&mut self, samples: &[Sample], model: &DistortionModel) -> Vec<WatchedPair> {
        if let Some((reference, alarm)) = self.witness.as_mut() {
            let mut changed_at = None;
            for s in samples
                .iter()
                .filter(|s| s.tool == crate::core::sample::Tool::Witness && s.valid)
            {
                let v = s.tool_in_device.translation.vector;
                let r = [
                    v.x - reference.position_mm[0],
                    v.y - reference.position_mm[1],
                    v.z - reference.position_mm[2],
                ];
                if alarm.push(s.t_host_s, r, WitnessReference::STEADY_MM).is_some() {
                    changed_at = Some(s.t_host_s);
                }
            }
            if let Some(t) = changed_at {
                self.note_combined(t);
            }
        }
        let pairs = self.pairing.push(
            samples,
            &self.setup,
            &self.clock,
            HybridOptions::default().max_bracket_s,
        );
        let watched: Vec<WatchedPair> = pairs
            .into_iter()
            .map(|pair| {
                let correction = model.correct(&pair.measured);
                let d = correction.receiver_in_transmitter.translation.vector - pair.truth.translation.vector;
                // against the optical truth as the set-up gives it: the
                // set-up's own error is in both sides of the residual
                let m = pair.measured.translation.vector;
                let expected = if correction.expected_error_mm.is_finite() {
                    model.region.model_error_mm([m.x, m.y, m.z])
                } else {
                    f64::NAN
                };
                let event = self.alarm.push(pair.t_s, [d.x, d.y, d.z], expected);
                WatchedPair {
                    pair,
                    correction,
                    event,
                }
            })
            .collect();
        if let Some(t) = watched
            .iter()
            .rev()
            .find(|p| p.event.is_some())
            .map(|p| p.pair.t_s)
        {
            self.note_combined(t);
        }
        watched
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;
    use rand_distr::{Distribution, Normal};

    /// Pairs at 40 Hz: a bias `bias(t)` plus white noise of 3-D RMS `sigma`.
    fn run(
        alarm: &mut StaleAlarm,
        seconds: f64,
        sigma: f64,
        e: f64,
        bias: impl Fn(f64) -> [f64; 3],
    ) -> Vec<AlarmEvent> {
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        let n = Normal::new(0.0, sigma / 3f64.sqrt()).unwrap();
        let mut events = vec![];
        for k in 0..(seconds * 40.0) as usize {
            let t = k as f64 / 40.0;
            let b = bias(t);
            let r = std::array::from_fn(|a| b[a] + n.sample(&mut rng));
            events.extend(alarm.push(t, r, e));
        }
        events
    }

    #[test]
    fn a_bias_within_the_expected_error_holds_and_one_past_it_raises_within_the_cusum_time() {
        let options = AlarmOptions {
            noise_rms_mm: 1.8,
            ..AlarmOptions::default()
        };
        // bias as large as the expected error: holds for a minute
        let mut a = StaleAlarm::new(options.clone());
        let ev = run(&mut a, 60.0, 1.8, 1.0, |_| [1.0, 0.0, 0.0]);
        assert_eq!(ev.len(), 1, "{ev:?}");
        assert_eq!(ev[0].status.state, AlarmState::Holds);
        assert!((a.status().residual_mm - 1.0).abs() < 0.5);
        // from t = 10 s a bias of 5 mm: the window mean grows to 5 mm over
        // 1.5 s, the ratio (5 tau / 1.5) / (1.5 * 1.03) passes 1 at tau ~
        // 0.46 s and the CUSUM reaches 0.25 s at tau ~ 0.95 s
        let mut a = StaleAlarm::new(options);
        let ev = run(&mut a, 20.0, 1.8, 1.0, |t| {
            if t < 10.0 { [0.0; 3] } else { [0.0, 5.0, 0.0] }
        });
        let raised = ev.iter().find(|e| e.status.state == AlarmState::Stale).unwrap();
        assert!(raised.t_s > 10.7 && raised.t_s < 11.2, "{raised:?}");
        assert_eq!(a.summary().raised, 1);
        let text = a.status().describe();
        let x: f64 = text
            .strip_prefix("STALE calibration: residual ")
            .and_then(|r| r.split(' ').next())
            .unwrap()
            .parse()
            .unwrap();
        assert!((x - 5.0).abs() < 0.5, "{text}");
    }

    #[test]
    fn gross_failures_are_held_out_unless_they_last() {
        // a second of 60 mm readings (the tracker's solve jumping near metal)
        let mut a = StaleAlarm::new(AlarmOptions::default());
        let ev = run(&mut a, 30.0, 1.8, 1.0, |t| {
            if (10.0..11.0).contains(&t) {
                [60.0, 0.0, 0.0]
            } else {
                [0.0; 3]
            }
        });
        assert!(ev.iter().all(|e| e.status.state != AlarmState::Stale), "{ev:?}");
        assert_eq!(a.summary().gross_pairs, 40);
        // the same from 10 s on: stale once it lasted gross_persist_s
        let mut a = StaleAlarm::new(AlarmOptions::default());
        let ev = run(&mut a, 30.0, 1.8, 1.0, |t| {
            if t >= 10.0 { [60.0, 0.0, 0.0] } else { [0.0; 3] }
        });
        let raised = ev.iter().find(|e| e.status.state == AlarmState::Stale).unwrap();
        assert!((raised.t_s - 12.0).abs() < 0.03, "{raised:?}");
    }

    #[test]
    fn the_alarm_clears_only_after_the_residual_stayed_low_for_clear_s() {
        let mut a = StaleAlarm::new(AlarmOptions::default());
        let ev = run(&mut a, 30.0, 1.8, 1.0, |t| {
            if (5.0..10.0).contains(&t) {
                [4.0, 4.0, 0.0]
            } else {
                [0.0; 3]
            }
        });
        let states: Vec<AlarmState> = ev.iter().map(|e| e.status.state).collect();
        assert_eq!(states, [AlarmState::Holds, AlarmState::Stale, AlarmState::Holds]);
        // the window mean falls below the clear ratio ~1.2 s after 10 s, then 3 s
        assert!(ev[2].t_s > 13.8 && ev[2].t_s < 14.7, "{:?}", ev[2]);
        let s = a.summary();
        assert!((s.stale_s - (ev[2].t_s - ev[1].t_s)).abs() < 0.05, "{s:?}");
    }

    fn witness_sample(t: f64, p: [f64; 3]) -> Sample {
        use crate::core::pose::Pose;
        use crate::core::sample::{Device, Tool};
        Sample {
            device: Device::Magnetic,
            tool: Tool::Witness,
            t_host_s: t,
            valid: true,
            tool_in_device: Pose::from_parts(
                nalgebra::Translation3::new(p[0], p[1], p[2]),
                nalgebra::UnitQuaternion::identity(),
            ),
            frame: None,
        }
    }

    #[test]
    fn the_witness_reference_is_the_median_reading_and_its_spread() {
        // 100 readings at x = 10 +- 1 (alternating), one gross 50 mm jump
        let mut samples: Vec<Sample> = (0..100)
            .map(|k| {
                witness_sample(
                    k as f64 * 0.025,
                    [10.0 + if k % 2 == 0 { 1.0 } else { -1.0 }, 2.0, 3.0],
                )
            })
            .collect();
        samples.push(witness_sample(2.5, [60.0, 2.0, 3.0]));
        let mut invalid = witness_sample(2.6, [0.0; 3]);
        invalid.valid = false;
        samples.push(invalid);
        let r = WitnessReference::from_samples(&samples).unwrap();
        // upper median of 50 x 9, 50 x 11 and one 60
        assert_eq!(r.position_mm, [11.0, 2.0, 3.0]);
        assert_eq!(r.readings, 101);
        // distances 0 (the 50 at 11) and 2 (the 50 at 9); the jump left out
        assert!(
            (r.noise_rms_mm - (50.0 * 4.0 / 100.0f64).sqrt()).abs() < 1e-12,
            "{r:?}"
        );
        assert!(r.is_valid());
        // too few readings: none
        assert_eq!(WitnessReference::from_samples(&samples[..39]), None);
    }

    #[test]
    fn a_witness_that_moves_2_mm_makes_the_calibration_stale_without_the_rod() {
        use crate::core::basis::Normalisation;
        use crate::core::coverage::{SampledRegion, TargetVolume};
        use crate::core::model::VectorField;
        let vol = TargetVolume {
            centre_mm: [0.0, 0.0, 200.0],
            size_mm: [200.0, 200.0, 20.0],
        };
        let model = DistortionModel {
            position: VectorField::zero(Normalisation::from_volume(&vol)),
            orientation: VectorField::zero(Normalisation::from_volume(&vol)),
            region: SampledRegion::whole(vol),
        };
        let setup = Setup {
            transmitter_in_generator_marker: crate::core::pose::Pose::identity(),
            receiver_in_stylus_marker: crate::core::pose::Pose::identity(),
        };
        let reference = WitnessReference {
            position_mm: [-130.0, -130.0, 200.0],
            noise_rms_mm: 1.8,
            readings: 2800,
        };
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let n = Normal::new(0.0, 1.8 / 3f64.sqrt()).unwrap();
        let mut watch = CalibrationWatch::with_options(setup, ClockCorrection::ZERO, AlarmOptions::default())
            .with_witness(reference);
        let mut changes = vec![];
        for k in 0..(60.0 * 40.0) as usize {
            let t = k as f64 / 40.0;
            // the transmitter slips 2 mm at 30 s: the table's witness reads 2 mm off
            let shift = if t >= 30.0 { 2.0 } else { 0.0 };
            let p = std::array::from_fn(|a| {
                reference.position_mm[a] + if a == 1 { shift } else { 0.0 } + n.sample(&mut rng)
            });
            assert!(watch.push(&[witness_sample(t, p)], &model).is_empty());
            changes.extend(watch.take_changes());
        }
        let states: Vec<AlarmState> = changes.iter().map(|e| e.status.state).collect();
        assert_eq!(states, [AlarmState::Holds, AlarmState::Stale], "{changes:?}");
        // the window mean passes 1.8 x sqrt(0.5^2 + 1.8^2 / 60) = 0.99 mm
        // about 0.75 s after the change; the CUSUM adds ~0.4 s
        let raised = changes[1].t_s;
        assert!(raised > 30.5 && raised < 31.8, "{raised}");
        let status = watch.status();
        assert_eq!(status.source, AlarmSource::Witness);
        assert!(
            status
                .describe()
                .starts_with("STALE calibration: the witness moved 2."),
            "{}",
            status.describe()
        );
        // the rod was never seen: its alarm still waits
        assert_eq!(watch.alarm().status().state, AlarmState::Waiting);
        // a reference that is not steady is not watched
        let shaky = WitnessReference {
            noise_rms_mm: 7.0,
            ..reference
        };
        let w = CalibrationWatch::with_options(setup, ClockCorrection::ZERO, AlarmOptions::default())
            .with_witness(shaky);
        assert!(w.witness().is_none());
    }

    #[test]
    fn nothing_is_decided_on_too_few_pairs_and_a_gap_empties_the_window() {
        let mut a = StaleAlarm::new(AlarmOptions::default());
        for k in 0..11 {
            assert_eq!(a.push(k as f64 * 0.025, [9.0, 0.0, 0.0], 1.0), None);
        }
        assert_eq!(a.status().state, AlarmState::Waiting);
        // after a 2 s gap the old pairs no longer count
        for k in 0..11 {
            assert_eq!(a.push(3.0 + k as f64 * 0.025, [9.0, 0.0, 0.0], 1.0), None);
        }
        assert_eq!(a.status().pairs, 11);
        // non-finite residuals and backward times are ignored
        assert_eq!(a.push(f64::NAN, [0.0; 3], 1.0), None);
        assert_eq!(a.push(1.0, [0.0; 3], 1.0), None);
        assert_eq!(a.status().pairs, 11);
    }
}
