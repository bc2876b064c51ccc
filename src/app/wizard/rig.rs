//! The wizard's rig step (between set-up and latency, optional): the rod
//! turned about several axes near the transmitter, live guidance of which
//! axes are still missing (the spread of the EM rotations about each
//! transmitter axis, [`crate::core::handeye::RotationSpread`] on the
//! capture), the hand-eye estimate of both fixed transforms off the UI
//! thread ([`RigJob`]), and "use these transforms", which makes them the
//! wizard's set-up. Skipping keeps the set-up's transforms.

use super::{Capture, Cue, Effect, Level, RunState, Step, Wizard};
use crate::core::handeye::{RigEstimate, RigOptions, estimate_rig, pose_difference};
use crate::core::hybrid::Setup;
use crate::core::sample::Recording;

/// The capture stops by itself this long before its target once every
/// axis has been turned about enough (s): a little early, so a simulated
/// operator's 20 s of turns end it rather than what the rod does next.
pub const RIG_STOP_EARLY_S: f64 = 0.25;

/// The rig estimate of one recording, to run off the UI thread.
#[derive(Debug, Clone)]
pub struct RigJob {
    pub recording: Recording,
    pub options: RigOptions,
}

impl RigJob {
    pub fn new(recording: Recording) -> Self {
        Self {
            recording,
            options: RigOptions::default(),
        }
    }

    /// Blocking: call it on a worker thread.
    pub fn run(&self) -> Result<Box<RigEstimate>, String> {
        estimate_rig(&self.recording, &self.options)
            .map(Box::new)
            .map_err(|e| e.to_string())
    }
}

impl Wizard {
    /// The rig capture is finished and its estimate not back yet.
    pub fn rig_estimating(&self) -> bool {
        self.finished(Capture::Rig) && self.rig_result.is_none()
    }

    /// The rig step's estimate, when it is good enough to use.
    pub fn usable_rig_estimate(&self) -> Option<&RigEstimate> {
        match &self.rig_result {
            Some(Ok(e)) if !e.report.poor && self.finished(Capture::Rig) => Some(e),
            _ => None,
        }
    }

    /// Whether `setup` is the rig step's estimate (to within what a form
    /// keeps of it: 0.01 mm, 1e-4 deg).
    pub(super) fn is_rig_setup(&self, setup: &Setup) -> bool {
        let Some(Ok(e)) = &self.rig_result else {
            return false;
        };
        let close = |a, b| {
            let (mm, deg) = pose_difference(a, b);
            mm < 0.01 && deg < 1e-4
        };
        close(
            &e.setup.transmitter_in_generator_marker,
            &setup.transmitter_in_generator_marker,
        ) && close(
            &e.setup.receiver_in_stylus_marker,
            &setup.receiver_in_stylus_marker,
        )
    }

    pub(super) fn on_rig_estimated(&mut self, r: Result<Box<RigEstimate>, String>) {
        if !self.finished(Capture::Rig) {
            return; // discarded meanwhile
        }
        match &r {
            Err(e) => self.notice(
                Level::Warning,
                format!("The transforms could not be estimated: {e}"),
            ),
            Ok(e) if e.report.poor => self.notice(
                Level::Warning,
                format!(
                    "Rig: {}",
                    e.report
                        .warnings
                        .first()
                        .map_or("rotations too poor", String::as_str)
                ),
            ),
            Ok(_) => {}
        }
        self.rig_result = Some(r);
    }

    /// Stop the turns by themselves once long enough and every axis turned.
    pub(super) fn rig_maybe_stop(&mut self, fx: &mut Vec<Effect>) {
        let Some(s) = self.rig.as_ref() else { return };
        if s.run == RunState::Running
            && s.elapsed_s >= Capture::Rig.target_s() - RIG_STOP_EARLY_S
            && s.rotations.missing_axes().is_empty()
        {
            self.on_stop(fx);
        }
    }

    pub(super) fn skip_rig(&mut self, fx: &mut Vec<Effect>) {
        if self.step() != Step::Rig {
            return;
        }
        if self.setup.is_none() {
            self.notice(
                Level::Error,
                "No transforms yet: record the turns, or enter the transforms in the set-up",
            );
            return;
        }
        if self.rig.as_ref().is_some_and(|r| r.run == RunState::Running) {
            fx.push(Effect::Cue(Cue::Idle));
            if let Some(r) = self.rig.as_mut() {
                r.run = RunState::Paused;
            }
        }
        self.transition(Step::Latency, fx);
    }

    pub(super) fn use_rig_setup(&mut self, fx: &mut Vec<Effect>) {
        if self.step() != Step::Rig {
            return;
        }
        let Some(e) = self.usable_rig_estimate() else {
            let why = match &self.rig_result {
                Some(Ok(_)) => "the rotations are too poor to pin the transforms: discard and record again",
                _ => "record the turns first (or skip the step)",
            };
            self.notice(Level::Warning, format!("No transforms to use: {why}"));
            return;
        };
        self.setup = Some(e.setup);
        self.setup_from_rig = true;
        self.notice(Level::Info, "Using the transforms measured in the rig step");
        self.transition(Step::Latency, fx);
    }

    /// Continue in the rig step: use a good estimate, else say what is missing.
    pub(super) fn rig_continue(&mut self, fx: &mut Vec<Effect>) {
        if self.usable_rig_estimate().is_some() {
            self.use_rig_setup(fx);
        } else if self.rig_estimating() {
            self.notice(Level::Info, "The transforms are still being estimated");
        } else if self.rig_result.is_some() {
            self.use_rig_setup(fx); // says why not
        } else {
            self.notice(
                Level::Warning,
                "Record the turns first, or skip the step to keep the set-up's transforms",
            );
        }
    }
}
