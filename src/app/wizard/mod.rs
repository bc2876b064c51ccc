//! UI-agnostic calibration wizard: set-up -> (rig) -> (latency) -> sweep V -> sweep V'
//! -> compute -> review -> save (-> verify). Events in ([`Wizard::handle`]),
//! effects out ([`Effect`]); no egui, no threads, no files. The session turns
//! effects into work (recording files, the compute thread, saving) and feeds
//! the results back as events. Everything a face shows is plain data on the
//! wizard: live coverage (one definition, [`coverage`]), hand speed, elapsed
//! time, point counts, drop-out warnings, the running accuracy estimate (the
//! final scoring on the data so far), the "done" cue and the compute results.
//!
//! Each step has its own state ([`StepState`]); every change of step goes
//! through one transition function, so going back, starting a new
//! calibration and adding steps stay simple. Destructive actions (discarding
//! a capture, overwriting files, saving a model no better than none) wait
//! for a confirmation ([`Confirm`]).

pub mod coverage;
pub mod live;
pub mod rig;
pub mod verify;

use crate::core::calibration::{Calibration, CalibrationOptions, FitReport, LatencySource, calibrate};
use crate::core::coverage::{CoverageGrid, TargetVolume};
use crate::core::hybrid::{Setup, receiver_in_transmitter_from_optical};
use crate::core::model::DistortionModel;
use crate::core::sample::{Device, Recording, Sample, Tool};
use crate::core::temporal::{LatencyMethod, LatencyOptions, LatencyReport, estimate_dedicated};
use crate::devices::DeviceStatus;
use coverage::{COMBINED_DONE_COVERAGE, Coverage, SWEEP_DONE_COVERAGE};
use live::{Liveness, SpeedMeter};
pub use rig::RigJob;
use std::path::PathBuf;
pub use verify::{VerifyPoint, VerifyState};
/// The wizard's steps, in order.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum Step {
    SetUp,
    Rig,
    Latency,
    SweepV,
    SweepW,
    Compute,
    Review,
    Save,
    Verify,
}

impl Step {
    pub const ALL: [Step; 9] = [
        Step::SetUp,
        Step::Rig,
        Step::Latency,
        Step::SweepV,
        Step::SweepW,
        Step::Compute,
        Step::Review,
        Step::Save,
        Step::Verify,
    ];
    pub fn title(self) -> &'static str {
        match self {
            Step::SetUp => "Set up",
            Step::Rig => "Rig",
            Step::Latency => "Latency",
            Step::SweepV => "Sweep V",
            Step::SweepW => "Sweep V'",
            Step::Compute => "Compute",
            Step::Review => "Results",
            Step::Save => "Save",
            Step::Verify => "Verify",
        }
    }
}

/// What is being recorded.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Capture {
    /// The rig step's turns near the transmitter.
    Rig,
    /// The in-place latency strokes.
    Latency,
    /// First calibration sweep.
    V,
    /// Second calibration sweep (V').
    W,
}

impl Capture {
    /// File name of the raw recording of this capture.
    pub fn file_name(self) -> &'static str {
        match self {
            Capture::Rig => "rig.csv",
            Capture::Latency => "latency.csv",
            Capture::V => "V.csv",
            Capture::W => "W.csv",
        }
    }
    pub fn title(self) -> &'static str {
        match self {
            Capture::Rig => "rig turns",
            Capture::Latency => "latency strokes",
            Capture::V => "sweep V",
            Capture::W => "sweep V'",
        }
    }
    /// Recommended duration (s): ~35 s in all for the two sweeps; 15 s of
    /// quick strokes pin the lag to ~0.2 ms under the paper's EM noise.
    pub fn target_s(self) -> f64 {
        match self {
            Capture::Rig => crate::core::handeye::RIG_TARGET_S,
            Capture::Latency => 15.0,
            Capture::V | Capture::W => 17.5,
        }
    }
}

/// Recommended hand speed during the sweeps (mm/s).
pub const SWEEP_SPEED_BAND_MM_S: (f64, f64) = (20.0, 250.0);
/// Speed the latency strokes should reach ("faster" below it) (mm/s).
pub const LATENCY_GOOD_SPEED_MM_S: f64 = 200.0;
/// The running estimate is refreshed at most this often (s of sample time);
/// it is a whole fit (off the UI thread), so not more often.
pub const ESTIMATE_PERIOD_S: f64 = 1.0;
/// Live coverage is recomputed at most this often (s of sample time).
pub const COVERAGE_PERIOD_S: f64 = 0.5;
/// The latency capture stops by itself this long after its target, so the
/// recording is surely long enough for the estimator (s).
pub const LATENCY_STOP_MARGIN_S: f64 = 0.5;
/// Running estimates count as stable when the last [`STABLE_COUNT`] agree
/// within this fraction (or 0.1 mm, whichever is larger).
pub const STABLE_FRACTION: f64 = 0.1;
pub const STABLE_COUNT: usize = 3;

/// Whether the operator is recording.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum RunState {
    Ready,
    Running,
    Paused,
    Finished,
}

/// The running estimate of the achievable accuracy during sweep V': the
/// compute step's own fit and cross-validation on the data so far (sweep V
/// and V' as recorded up to now), so the number shown is scored exactly as
/// the final one.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RunningAccuracy {
    /// The final fit's estimated accuracy on the data so far (mm).
    pub accuracy_mm: f64,
    pub degree: u32,
    /// Hybrid pairs the fit used.
    pub points: usize,
    /// The fit report's coverage (both sweeps).
    pub coverage_fraction: f64,
    /// The model would be no better than no correction.
    pub no_better: bool,
    /// Sample time of sweep V' the estimate is based on (s since its start).
    pub at_elapsed_s: f64,
}

impl RunningAccuracy {
    fn of(cal: &Calibration, at_elapsed_s: f64) -> Self {
        let r = &cal.report;
        Self {
            accuracy_mm: r.cv.estimated_accuracy_mm,
            degree: r.cv.chosen_position.polynomial_degree(),
            points: r.points.total,
            coverage_fraction: r.coverage_fraction,
            no_better: no_better_than_uncorrected(r).is_some(),
            at_elapsed_s,
        }
    }
}

/// A model must cut the error by at least this fraction to count as better
/// than no correction (a smaller gain is within what the trackers' noise
/// and the choice of held-out points move the estimate by).
pub const MIN_IMPROVEMENT: f64 = 0.1;

/// `Some((cv_mm, uncorrected_mm))` when the model's cross-validated error is
/// not at least [`MIN_IMPROVEMENT`] below the error without correction on
/// the same sweeps. Both include the trackers' noise (eq. 18 of the chosen
/// candidate against the mean uncorrected error of the pairs); the core's
/// own flag (`FitReport::better_than_uncorrected`, held-out error not
/// below the uncorrected one) counts too.
pub fn no_better_than_uncorrected(r: &FitReport) -> Option<(f64, f64)> {
    let cv = if r.cv.eq18_position_mm.is_finite() && r.cv.eq18_position_mm > 0.0 {
        r.cv.eq18_position_mm
    } else {
        r.cv.estimated_accuracy_mm
    };
    let uncorrected = r.uncorrected_mean_mm;
    let better = r.better_than_uncorrected
        && cv.is_finite()
        && uncorrected.is_finite()
        && cv < (1.0 - MIN_IMPROVEMENT) * uncorrected;
    (!better).then_some((cv, uncorrected))
}

/// A capture (latency strokes or one sweep) and everything shown live about it.
#[derive(Debug, Clone)]
pub struct CaptureState {
    pub capture: Capture,
    pub run: RunState,
    /// Raw samples received while running (also appended to the file).
    pub recording: Recording,
    /// Samples per cell of the live map, by the rod's true positions: the
    /// receiver from the optical markers and the set-up's fixed transforms
    /// (the EM readings are displaced by the very distortion being
    /// calibrated, ~20 mm on the simulator's plate). By the EM readings
    /// only when no set-up is known.
    pub coverage: CoverageGrid,
    /// The true positions so far (same source as `coverage`).
    pub true_points: Vec<[f64; 3]>,
    /// Coverage of this capture alone, as the report defines it.
    pub live: Coverage,
    last_coverage_t_s: Option<f64>,
    /// Time spent running (s of sample time; pauses excluded).
    pub elapsed_s: f64,
    last_t_s: Option<f64>,
    pub speed: SpeedMeter,
    /// Latest true receiver position (transmitter frame, mm; same source
    /// as `coverage`).
    pub tool_position_mm: Option<[f64; 3]>,
    pub magnetic_valid: usize,
    pub magnetic_invalid: usize,
    pub optical_valid: usize,
    pub optical_invalid: usize,
    /// Receiver positions (same source as `coverage`) outside the target volume.
    pub outside_volume: usize,
    /// Latest running estimate (sweep V' only).
    pub estimate: Option<RunningAccuracy>,
    /// All running estimates of this capture, oldest first.
    pub estimates: Vec<RunningAccuracy>,
    last_estimate_t_s: Option<f64>,
    /// How often this capture was discarded and restarted.
    pub discarded: usize,
    setup: Option<Setup>,
    /// Latest valid pose of the generator's optical marker (camera frame).
    generator_in_camera: Option<crate::core::pose::Pose>,
    /// Spread of the EM receiver's rotations (the rig step's live guidance).
    pub rotations: crate::core::handeye::RotationSpread,
}

impl CaptureState {
    fn new(capture: Capture, volume: TargetVolume, setup: Option<Setup>) -> Self {
        let coverage = CoverageGrid::new(volume, CoverageGrid::DEFAULT_CELL_MM);
        Self {
            capture,
            run: RunState::Ready,
            recording: Recording::default(),
            live: Coverage::empty(&coverage),
            coverage,
            true_points: Vec::new(),
            last_coverage_t_s: None,
            elapsed_s: 0.0,
            last_t_s: None,
            speed: SpeedMeter::default(),
            tool_position_mm: None,
            magnetic_valid: 0,
            magnetic_invalid: 0,
            optical_valid: 0,
            optical_invalid: 0,
            outside_volume: 0,
            estimate: None,
            estimates: Vec::new(),
            last_estimate_t_s: None,
            discarded: 0,
            setup,
            generator_in_camera: None,
            rotations: Default::default(),
        }
    }

    /// Fraction of the target volume this capture covers (the report's definition).
    pub fn coverage_fraction(&self) -> f64 {
        self.live.fraction
    }

    /// Whether the running estimates have settled (the last few agree).
    pub fn estimate_stable(&self) -> bool {
        let n = self.estimates.len();
        if n < STABLE_COUNT {
            return false;
        }
        let last = &self.estimates[n - STABLE_COUNT..];
        let (lo, hi) = last
            .iter()
            .fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), e| {
                (lo.min(e.accuracy_mm), hi.max(e.accuracy_mm))
            });
        hi - lo <= (STABLE_FRACTION * hi).max(0.1)
    }

    fn refresh_coverage(&mut self) {
        self.live = Coverage::of(&self.true_points, &self.coverage);
    }

    /// One receiver position for the live measures (coverage, rod, speed).
    fn track(&mut self, t_s: f64, p: [f64; 3]) {
        if !p.iter().all(|x| x.is_finite()) {
            return;
        }
        if !self.coverage.add(p) {
            self.outside_volume += 1;
        }
        self.true_points.push(p);
        self.tool_position_mm = Some(p);
        self.speed.push(t_s, p);
    }

    fn push(&mut self, s: &Sample) {
        if let Some(last) = self.last_t_s {
            // Gaps longer than a second (e.g. a stalled device) do not count as sweep time.
            let dt = s.t_host_s - last;
            if dt > 0.0 && dt < 1.0 {
                self.elapsed_s += dt;
            }
        }
        if self.last_t_s.is_none_or(|l| s.t_host_s > l) {
            self.last_t_s = Some(s.t_host_s);
        }
        if s.tool == Tool::Witness {
            // the table's witness receiver: kept for the calibration's
            // reference reading, not part of the sweep
            self.recording.samples.push(s.clone());
            return;
        }
        match (s.device, s.valid) {
            (Device::Magnetic, true) => {
                self.magnetic_valid += 1;
                self.rotations.push(&s.tool_in_device.rotation);
                if self.setup.is_none() {
                    let v = s.tool_in_device.translation.vector;
                    self.track(s.t_host_s, [v.x, v.y, v.z]);
                }
            }
            (Device::Magnetic, false) => self.magnetic_invalid += 1,
            (Device::Optical, true) => {
                self.optical_valid += 1;
                match s.tool {
                    Tool::Generator => self.generator_in_camera = Some(s.tool_in_device),
                    Tool::Stylus => {
                        if let (Some(setup), Some(g)) = (&self.setup, &self.generator_in_camera) {
                            let v = receiver_in_transmitter_from_optical(setup, g, &s.tool_in_device)
                                .translation
                                .vector;
                            self.track(s.t_host_s, [v.x, v.y, v.z]);
                        }
                    }
                    Tool::Receiver | Tool::Witness => {}
                }
            }
            (Device::Optical, false) => self.optical_invalid += 1,
        }
        self.recording.samples.push(s.clone());
    }
}

/// How serious a notice is.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Level {
    Info,
    Warning,
    Error,
}

/// A message for the operator that stays until dismissed.
#[derive(Debug, Clone, PartialEq)]
pub struct Notice {
    pub level: Level,
    pub text: String,
}

/// A device as the wizard sees it.
#[derive(Debug, Clone, PartialEq)]
pub struct DeviceInfo {
    pub name: String,
    pub status: DeviceStatus,
    pub closed: Option<String>,
}

impl DeviceInfo {
    /// A state the operator must see while recording (stopped, not
    /// connected, or reconnecting), in plain words; None when tracking.
    pub fn trouble(&self) -> Option<String> {
        if let Some(why) = &self.closed {
            return Some(format!("{}: stopped ({why})", self.name));
        }
        let m = self.status.message.to_lowercase();
        if !self.status.connected || m.contains("reconnect") || m.contains("lost") {
            let msg = if self.status.message.is_empty() {
                "not connected".to_string()
            } else {
                self.status.message.clone()
            };
            return Some(format!("{}: {msg}", self.name));
        }
        None
    }
}

/// A destructive or doubtful action waiting for the operator's yes or no.
#[derive(Debug, Clone, PartialEq)]
pub enum Confirm {
    /// Throw the capture's samples (and its file's content) away.
    Discard(Capture),
    /// Throw both sweeps away and record them again.
    RedoSweeps,
    /// Start over (a new session folder); the unsaved results are dropped.
    NewCalibration,
    /// The model is no better than no correction; save it anyway?
    SaveNoBetter {
        model_path: PathBuf,
        cv_mm: f64,
        uncorrected_mm: f64,
    },
    /// These files exist and would be replaced (or removed, if this save
    /// does not write them).
    Overwrite {
        model_path: PathBuf,
        existing: Vec<PathBuf>,
    },
}

impl Confirm {
    /// The question, in plain words.
    pub fn question(&self) -> String {
        match self {
            Confirm::Discard(c) => format!(
                "Discard the {} recorded so far? Its samples and its file's content are deleted.",
                c.title()
            ),
            Confirm::RedoSweeps => {
                "Record both sweeps again? The current sweeps and results are deleted.".into()
            }
            Confirm::NewCalibration => {
                "Start a new calibration? The results of this one are not saved yet.".into()
            }
            Confirm::SaveNoBetter {
                cv_mm,
                uncorrected_mm,
                ..
            } => format!(
                "This model is no better than no correction: cross-validated error {cv_mm:.2} mm \
                 against {uncorrected_mm:.2} mm uncorrected. Save it anyway?"
            ),
            Confirm::Overwrite { existing, .. } => format!(
                "These files exist and will be replaced or removed: {}. Overwrite?",
                existing
                    .iter()
                    .map(|p| p.display().to_string())
                    .collect::<Vec<_>>()
                    .join(", ")
            ),
        }
    }

    /// Label of the button that says yes.
    pub fn yes_label(&self) -> &'static str {
        match self {
            Confirm::Discard(_) => "Yes, discard",
            Confirm::RedoSweeps => "Yes, redo the sweeps",
            Confirm::NewCalibration => "Yes, start again",
            Confirm::SaveNoBetter { .. } => "Save anyway",
            Confirm::Overwrite { .. } => "Overwrite",
        }
    }
}

/// What the operator does.
#[derive(Debug, Clone, PartialEq)]
pub enum Action {
    SetSetup(Setup),
    /// How well the set-up (typed in or from a file) is known: the standard
    /// errors a set-up file from the rig step carries, None when unknown.
    /// The rig step's own apply when its transforms are in use.
    SetSetupUncertainty(Option<crate::core::hybrid::SetupUncertainty>),
    SetVolume(TargetVolume),
    SetMaxDegree(u32),
    /// Next step (set-up -> latency; latency done -> sweep V; results -> save).
    Continue,
    /// Skip the latency step: the sweeps will estimate it.
    SkipLatency,
    /// Skip the rig step: keep the transforms of the set-up.
    SkipRig,
    /// Take the rig step's transforms as the set-up and go on.
    UseRigSetup,
    Start,
    Pause,
    Resume,
    /// Finish the current capture (sweep V -> V' -> compute).
    Stop,
    /// Throw the current capture away and start it again (asks first).
    Discard,
    /// Run (or re-run) the compute step.
    Compute,
    /// Back to sweep V with both sweeps cleared (asks first).
    RedoSweeps,
    Save {
        model_path: PathBuf,
    },
    Verify,
    FinishVerify,
    DismissNotices,
    /// One step back (to a step that has what it needs).
    Back,
    /// Jump to a step that has what it needs (e.g. a done step in the top bar).
    GoTo(Step),
    /// Start over with the same set-up (asks first when results are unsaved).
    NewCalibration,
    /// Yes to the pending [`Confirm`].
    Confirm,
    /// No to the pending [`Confirm`].
    Cancel,
}

/// Everything the wizard reacts to.
#[derive(Debug, Clone)]
pub enum Event {
    Samples(Vec<Sample>),
    DeviceStatus {
        name: String,
        status: DeviceStatus,
    },
    DeviceWarning {
        name: String,
        message: String,
    },
    DeviceClosed {
        name: String,
        reason: Option<String>,
    },
    User(Action),
    LatencyEstimated(Result<LatencyReport, String>),
    RigEstimated(Result<Box<crate::core::handeye::RigEstimate>, String>),
    ComputeFinished(Result<Box<Calibration>, String>),
    /// A running estimate of sweep V' came back (`generation` as asked).
    RunningEstimated {
        generation: u64,
        result: Option<RunningAccuracy>,
    },
    Saved(Result<SavedFiles, String>),
    /// The save found files it would replace; nothing was written.
    SaveNeedsConfirmation {
        model_path: PathBuf,
        existing: Vec<PathBuf>,
    },
    /// The verified points were written (after the model had been saved).
    VerificationSaved(Result<PathBuf, String>),
    /// The distortion picture of a result came back.
    DistortionComputed(Result<std::sync::Arc<crate::core::distortion::DistortionMaps>, String>),
}

/// What the operator is asked to do, for simulated devices to act out.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Cue {
    /// Not recording: rod held or moved at will.
    Idle,
    /// Quick in-place back-and-forth strokes.
    LatencyStrokes,
    /// The rod turned about several axes near the transmitter.
    RigTurns,
    /// A calibration sweep.
    Sweep(Capture),
}

/// The inputs of the compute step, ready to run off the UI thread.
#[derive(Debug, Clone)]
pub struct ComputeJob {
    pub sweeps: Vec<Recording>,
    pub latency_recording: Option<Recording>,
    /// The latency step's finished estimate of `latency_recording`, used
    /// as is (not estimated again).
    pub latency_report: Option<LatencyReport>,
    pub setup: Setup,
    pub options: CalibrationOptions,
}

impl ComputeJob {
    /// Run the engine (blocking: call it on a worker thread).
    pub fn run(&self) -> Result<Calibration, String> {
        let sweeps: Vec<&Recording> = self.sweeps.iter().collect();
        let latency = match (&self.latency_report, &self.latency_recording) {
            (Some(report), _) => LatencySource::Report(report),
            (None, Some(r)) => LatencySource::Dedicated(r),
            (None, None) => LatencySource::FromSweeps,
        };
        calibrate(&sweeps, &self.setup, latency, &self.options).map_err(|e| e.to_string())
    }
}

/// A running estimate: the compute job on the data so far.
#[derive(Debug, Clone)]
pub struct EstimateJob {
    pub generation: u64,
    pub job: ComputeJob,
    /// Sweep V' time the data reach (s).
    pub at_elapsed_s: f64,
}

impl EstimateJob {
    /// Blocking; None while the data cannot support a fit yet.
    pub fn run(&self) -> Option<RunningAccuracy> {
        self.job
            .run()
            .ok()
            .map(|c| RunningAccuracy::of(&c, self.at_elapsed_s))
    }
}

/// The latency estimate of the in-place strokes, to run off the UI thread.
#[derive(Debug, Clone)]
pub struct LatencyJob {
    pub recording: Recording,
    pub setup: Setup,
    pub options: LatencyOptions,
}

impl LatencyJob {
    pub fn run(&self) -> Result<LatencyReport, String> {
        estimate_dedicated(&self.recording, &self.setup, &self.options).map_err(|e| e.to_string())
    }
}

/// What to save.
#[derive(Debug, Clone)]
pub struct SaveJob {
    pub model_path: PathBuf,
    pub calibration: Box<Calibration>,
    /// Captures whose raw recordings go alongside the model.
    pub captures: Vec<Capture>,
    /// Verified points (written as `<stem>.verify.csv` when any).
    pub verify_points: Vec<VerifyPoint>,
    /// The set-up, written as `<stem>.setup.json` when it came from the rig step,
    pub rig_setup: Option<Setup>,
    /// with the rig step's standard errors.
    pub rig_setup_uncertainty: Option<crate::core::hybrid::SetupUncertainty>,
    /// Replace existing files (the operator said yes); otherwise the save
    /// writes nothing and reports what exists.
    pub overwrite: bool,
    /// What the HTML report says beyond the calibration (devices, set-up,
    /// notices, the alarm's section).
    pub report: crate::app::report::ReportContext,
}

/// Files written by a save.
#[derive(Debug, Clone, PartialEq)]
pub struct SavedFiles {
    pub model: PathBuf,
    pub report: PathBuf,
    pub recordings: Vec<PathBuf>,
    pub verification: Option<PathBuf>,
    /// The HTML report ([`crate::app::report`]).
    pub html_report: PathBuf,
}

/// Work the wizard asks its session to do.
#[derive(Debug, Clone)]
pub enum Effect {
    /// Append raw samples to the capture's recording file.
    Record {
        capture: Capture,
        samples: Vec<Sample>,
    },
    /// Truncate the capture's recording file (it is being redone; the
    /// operator confirmed).
    DiscardRecording {
        capture: Capture,
    },
    /// Tell (simulated) operators what to do.
    Cue(Cue),
    EstimateLatency(Box<LatencyJob>),
    EstimateRig(Box<RigJob>),
    StartCompute(Box<ComputeJob>),
    /// The distortion picture of a new result, off the UI thread.
    ComputeDistortion(Box<Calibration>),
    /// A running estimate (a whole fit) off the UI thread.
    EstimateRunning(Box<EstimateJob>),
    Save(Box<SaveJob>),
    /// Write the verified points next to a model saved earlier.
    SaveVerification {
        model_path: PathBuf,
        points: Vec<VerifyPoint>,
        /// The saved calibration and its report context: the HTML report
        /// is written again with the points.
        report: Option<Box<(Calibration, crate::app::report::ReportContext)>>,
    },
    /// A new calibration: record into a new session folder.
    NewSession,
    StepChanged(Step),
}

/// State of the compute step.
#[derive(Debug, Clone, PartialEq)]
pub enum ComputeState {
    Running,
    Failed(String),
}

/// State of the save step.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct SaveState {
    pub saving: bool,
    pub error: Option<String>,
    /// The operator accepted a model no better than no correction.
    pub no_better_accepted: bool,
}

/// The current step and what only that step needs.
#[derive(Debug, Clone, PartialEq)]
pub enum StepState {
    SetUp,
    Rig,
    Latency,
    Sweep(Capture),
    Compute(ComputeState),
    Review,
    Save(SaveState),
    Verify,
}

impl StepState {
    pub fn step(&self) -> Step {
        match self {
            StepState::SetUp => Step::SetUp,
            StepState::Rig => Step::Rig,
            StepState::Latency => Step::Latency,
            StepState::Sweep(Capture::W) => Step::SweepW,
            StepState::Sweep(_) => Step::SweepV,
            StepState::Compute(_) => Step::Compute,
            StepState::Review => Step::Review,
            StepState::Save(_) => Step::Save,
            StepState::Verify => Step::Verify,
        }
    }
}

/// Whether the current sweep has done its job, and what is still missing.
#[derive(Debug, Clone, PartialEq)]
pub struct DoneCue {
    pub done: bool,
    pub coverage_ok: bool,
    /// Sweep V': the running estimate has settled (always true for sweep V,
    /// which has no estimate of its own).
    pub estimate_ok: bool,
    /// What to do now, in plain words.
    pub text: String,
}

/// The calibration wizard.
pub struct Wizard {
    state: StepState,
    pub setup: Option<Setup>,
    pub volume: TargetVolume,
    pub max_degree: u32,
    pub rig: Option<CaptureState>,
    /// The rig step's estimate of the last finished rig capture.
    pub rig_result: Option<Result<Box<crate::core::handeye::RigEstimate>, String>>,
    /// The set-up in use came from the rig step (saved next to the model).
    pub setup_from_rig: bool,
    /// How well a set-up not from the rig step is known ([`Action::SetSetupUncertainty`]).
    pub setup_uncertainty: Option<crate::core::hybrid::SetupUncertainty>,
    pub latency: Option<CaptureState>,
    pub latency_report: Option<Result<LatencyReport, String>>,
    pub sweep_v: Option<CaptureState>,
    pub sweep_w: Option<CaptureState>,
    /// Coverage of both sweeps together (the report's definition).
    pub both: Coverage,
    pub calibration: Option<Box<Calibration>>,
    /// The distortion picture of `calibration`, computed once (off the UI
    /// thread) when it arrives; None until then.
    pub distortion: Option<std::sync::Arc<crate::core::distortion::DistortionMaps>>,
    /// The last successful save of the current calibration.
    pub saved: Option<SavedFiles>,
    pub verify: VerifyState,
    pub devices: Vec<DeviceInfo>,
    pub liveness: Liveness,
    pub notices: Vec<Notice>,
    /// A question waiting for the operator; other actions wait meanwhile.
    pub pending: Option<Confirm>,
    running_estimates: bool,
    estimate_in_flight: bool,
    generation: u64,
}

impl Default for Wizard {
    fn default() -> Self {
        Self::new(TargetVolume::paper_size_at(TargetVolume::NOMINAL_CENTRE_MM))
    }
}

/// Plain words for how the latency was found.
pub fn latency_method_text(m: LatencyMethod) -> &'static str {
    match m {
        LatencyMethod::MetalFree => "metal-free recording",
        LatencyMethod::InPlace => "in-place strokes",
        LatencyMethod::FromSweep => "from the sweeps",
        LatencyMethod::Fixed => "given",
        LatencyMethod::Paired => "none (poses given paired)",
    }
}

impl Wizard {
    pub fn new(volume: TargetVolume) -> Self {
        let grid = CoverageGrid::new(volume, CoverageGrid::DEFAULT_CELL_MM);
        Self {
            state: StepState::SetUp,
            setup: None,
            volume,
            max_degree: CalibrationOptions::default().max_degree,
            rig: None,
            rig_result: None,
            setup_from_rig: false,
            setup_uncertainty: None,
            latency: None,
            latency_report: None,
            sweep_v: None,
            sweep_w: None,
            both: Coverage::empty(&grid),
            calibration: None,
            distortion: None,
            saved: None,
            verify: VerifyState::default(),
            devices: Vec::new(),
            liveness: Liveness::default(),
            notices: Vec::new(),
            pending: None,
            running_estimates: true,
            estimate_in_flight: false,
            generation: 0,
        }
    }

    /// Turn the running estimate of sweep V' on or off (on by default).
    pub fn with_running_estimate(mut self, on: bool) -> Self {
        self.running_estimates = on;
        self
    }

    pub fn step(&self) -> Step {
        self.state.step()
    }

    pub fn state(&self) -> &StepState {
        &self.state
    }

    /// The compute job is running.
    pub fn computing(&self) -> bool {
        matches!(self.state, StepState::Compute(ComputeState::Running))
    }

    /// Why the last compute failed (compute step only).
    pub fn compute_error(&self) -> Option<&str> {
        match &self.state {
            StepState::Compute(ComputeState::Failed(e)) => Some(e),
            _ => None,
        }
    }

    /// A save is being written.
    pub fn saving(&self) -> bool {
        matches!(&self.state, StepState::Save(s) if s.saving)
    }

    /// Why the last save failed (save step only).
    pub fn save_error(&self) -> Option<&str> {
        match &self.state {
            StepState::Save(s) => s.error.as_deref(),
            _ => None,
        }
    }

    /// The compute step will estimate the latency from the sweeps (no
    /// usable in-place strokes).
    pub fn latency_skipped(&self) -> bool {
        !self.latency_from_strokes()
    }

    fn latency_from_strokes(&self) -> bool {
        matches!(self.latency_report, Some(Ok(_)))
            && self.latency.as_ref().is_some_and(|l| l.run == RunState::Finished)
    }

    /// The capture of the current step, if it has one.
    pub fn current_capture(&self) -> Option<&CaptureState> {
        self.capture_of_step().and_then(|c| self.capture(c))
    }

    /// Which capture the current step records.
    pub fn capture_of_step(&self) -> Option<Capture> {
        match self.state {
            StepState::Rig => Some(Capture::Rig),
            StepState::Latency => Some(Capture::Latency),
            StepState::Sweep(c) => Some(c),
            _ => None,
        }
    }

    pub fn capture(&self, c: Capture) -> Option<&CaptureState> {
        match c {
            Capture::Rig => self.rig.as_ref(),
            Capture::Latency => self.latency.as_ref(),
            Capture::V => self.sweep_v.as_ref(),
            Capture::W => self.sweep_w.as_ref(),
        }
    }

    fn capture_mut(&mut self, c: Capture) -> &mut Option<CaptureState> {
        match c {
            Capture::Rig => &mut self.rig,
            Capture::Latency => &mut self.latency,
            Capture::V => &mut self.sweep_v,
            Capture::W => &mut self.sweep_w,
        }
    }

    fn finished(&self, c: Capture) -> bool {
        self.capture(c).is_some_and(|s| s.run == RunState::Finished)
    }

    /// Drop-out warnings for the current moment.
    pub fn dropouts(&self) -> Vec<String> {
        self.liveness.dropouts()
    }

    /// Devices in trouble (stopped, not connected, reconnecting), for a banner.
    pub fn device_trouble(&self) -> Vec<String> {
        self.devices.iter().filter_map(DeviceInfo::trouble).collect()
    }

    /// The clock correction known so far (the latency step's estimate, or zero).
    pub fn clock_so_far(&self) -> crate::core::temporal::ClockCorrection {
        match &self.latency_report {
            Some(Ok(r)) => r.clock(),
            _ => crate::core::temporal::ClockCorrection::ZERO,
        }
    }

    /// The model of the last successful compute.
    pub fn model(&self) -> Option<&DistortionModel> {
        self.calibration.as_ref().map(|c| &c.model)
    }

    /// `Some((cv_mm, uncorrected_mm))` when the current calibration is no
    /// better than no correction.
    pub fn no_better(&self) -> Option<(f64, f64)> {
        self.calibration
            .as_ref()
            .and_then(|c| no_better_than_uncorrected(&c.report))
    }

    /// Whether the results would be lost by starting again.
    fn unsaved_work(&self) -> bool {
        (self.calibration.is_some() && self.saved.is_none())
            || (self.calibration.is_none()
                && [Capture::V, Capture::W]
                    .iter()
                    .any(|&c| self.capture(c).is_some_and(|s| !s.recording.samples.is_empty())))
    }

    /// The "done" cue of the current sweep: from coverage (and, in sweep
    /// V', the running estimate having settled), never from time alone.
    pub fn done_cue(&self) -> Option<DoneCue> {
        let c = self.capture_of_step()?;
        let s = self.capture(c)?;
        let pct = |f: f64| format!("{:.0}%", 100.0 * f);
        match c {
            Capture::Rig | Capture::Latency => None,
            Capture::V => {
                let ok = s.coverage_fraction() >= SWEEP_DONE_COVERAGE;
                Some(DoneCue {
                    done: ok,
                    coverage_ok: ok,
                    estimate_ok: true,
                    text: if ok {
                        "Sweep V covers the volume: stop (Enter) and go on to sweep V'".into()
                    } else {
                        format!(
                            "Keep sweeping: {} of the volume covered, aim for {} (fill the red cells)",
                            pct(s.coverage_fraction()),
                            pct(SWEEP_DONE_COVERAGE)
                        )
                    },
                })
            }
            Capture::W => {
                let own = s.coverage_fraction() >= SWEEP_DONE_COVERAGE;
                let both = self.both.fraction >= COMBINED_DONE_COVERAGE;
                let coverage_ok = own && both;
                let estimate_ok = !self.running_estimates || s.estimate_stable();
                let done = coverage_ok && estimate_ok;
                let text = if done {
                    "Both sweeps cover the volume and the estimate has settled: stop (Enter)".to_string()
                } else if !own {
                    format!(
                        "Keep sweeping: sweep V' alone covers {}, aim for {}",
                        pct(s.coverage_fraction()),
                        pct(SWEEP_DONE_COVERAGE)
                    )
                } else if !both {
                    format!(
                        "Keep sweeping: both sweeps cover {}, aim for {} (the red cells are missing from both)",
                        pct(self.both.fraction),
                        pct(COMBINED_DONE_COVERAGE)
                    )
                } else {
                    "Keep sweeping until the estimated accuracy settles".to_string()
                };
                Some(DoneCue {
                    done,
                    coverage_ok,
                    estimate_ok,
                    text,
                })
            }
        }
    }

    /// The map to show in a sweep step: counts of both sweeps together in
    /// sweep V' (so the operator sees what both still miss), of V alone in V.
    pub fn combined_grid(&self) -> Option<CoverageGrid> {
        let c = self.capture_of_step()?;
        let s = self.capture(c)?;
        let mut g = s.coverage.clone();
        if c == Capture::W
            && let Some(v) = &self.sweep_v
            && v.coverage.counts.len() == g.counts.len()
        {
            for (a, b) in g.counts.iter_mut().zip(&v.coverage.counts) {
                *a = a.saturating_add(*b);
            }
        }
        Some(g)
    }

    fn notice(&mut self, level: Level, text: impl Into<String>) {
        let text = text.into();
        if self.notices.last().is_none_or(|n| n.text != text) {
            self.notices.push(Notice { level, text });
        }
    }

    /// Whether a step has what it needs to be shown.
    pub fn reachable(&self, step: Step) -> bool {
        match step {
            Step::SetUp | Step::Rig => true,
            Step::Latency | Step::SweepV => self.setup.is_some(),
            Step::SweepW => self.setup.is_some() && self.finished(Capture::V),
            Step::Compute => self.setup.is_some() && self.finished(Capture::V) && self.finished(Capture::W),
            Step::Review | Step::Save | Step::Verify => self.calibration.is_some(),
        }
    }

    /// Navigation is blocked while a job that belongs to the step runs.
    fn busy(&self) -> bool {
        self.computing() || self.saving()
    }

    /// The one transition function: leave the current step (pausing a
    /// running capture), enter `to` with its fresh state.
    fn transition(&mut self, to: Step, fx: &mut Vec<Effect>) {
        if to == self.step() {
            return;
        }
        if let Some(c) = self.capture_of_step()
            && let Some(s) = self.capture_mut(c)
            && s.run == RunState::Running
        {
            s.run = RunState::Paused;
            fx.push(Effect::Cue(Cue::Idle));
        }
        let (volume, setup) = (self.volume, self.setup);
        let ensure = |slot: &mut Option<CaptureState>, c: Capture| {
            if slot.as_ref().is_none_or(|s| s.run == RunState::Ready) {
                let discarded = slot.as_ref().map_or(0, |s| s.discarded);
                let mut fresh = CaptureState::new(c, volume, setup);
                fresh.discarded = discarded;
                *slot = Some(fresh);
            }
        };
        self.state = match to {
            Step::SetUp => StepState::SetUp,
            Step::Rig => {
                ensure(&mut self.rig, Capture::Rig);
                StepState::Rig
            }
            Step::Latency => {
                ensure(&mut self.latency, Capture::Latency);
                StepState::Latency
            }
            Step::SweepV => {
                ensure(&mut self.sweep_v, Capture::V);
                StepState::Sweep(Capture::V)
            }
            Step::SweepW => {
                ensure(&mut self.sweep_w, Capture::W);
                StepState::Sweep(Capture::W)
            }
            Step::Compute => StepState::Compute(ComputeState::Running),
            Step::Review => StepState::Review,
            Step::Save => StepState::Save(SaveState::default()),
            Step::Verify => {
                self.verify.restarted();
                StepState::Verify
            }
        };
        self.refresh_both();
        fx.push(Effect::StepChanged(to));
    }

    /// Go to `step` if it has what it needs (the compute step re-runs the fit).
    fn go_to(&mut self, step: Step, fx: &mut Vec<Effect>) {
        if self.busy() || !self.reachable(step) || step == self.step() {
            return;
        }
        if step == Step::Compute {
            self.start_compute(fx);
        } else {
            self.transition(step, fx);
        }
    }

    /// React to one event; returns the work for the session.
    pub fn handle(&mut self, event: Event) -> Vec<Effect> {
        let mut fx = Vec::new();
        match event {
            Event::Samples(samples) => self.on_samples(samples, &mut fx),
            Event::DeviceStatus { name, status } => match self.devices.iter_mut().find(|d| d.name == name) {
                Some(d) => {
                    d.status = status;
                    if d.status.connected {
                        d.closed = None;
                    }
                }
                None => self.devices.push(DeviceInfo {
                    name,
                    status,
                    closed: None,
                }),
            },
            Event::DeviceWarning { name, message } => {
                self.notice(Level::Warning, format!("{name}: {message}"))
            }
            Event::DeviceClosed { name, reason } => self.on_closed(name, reason),
            Event::User(a) => self.on_action(a, &mut fx),
            Event::LatencyEstimated(r) => {
                if let Err(e) = &r {
                    self.notice(Level::Warning, format!("Latency could not be estimated: {e}"));
                }
                self.latency_report = Some(r);
            }
            Event::RigEstimated(r) => self.on_rig_estimated(r),
            Event::ComputeFinished(r) => {
                if !self.computing() {
                    return fx; // a result nobody waits for any more
                }
                match r {
                    Ok(c) => {
                        self.distortion = None;
                        fx.push(Effect::ComputeDistortion(c.clone()));
                        self.calibration = Some(c);
                        self.saved = None;
                        self.verify = VerifyState::default();
                        self.transition(Step::Review, &mut fx);
                    }
                    Err(e) => self.state = StepState::Compute(ComputeState::Failed(e)),
                }
            }
            Event::DistortionComputed(r) => match r {
                Ok(maps) if self.model().is_some_and(|m| maps.is_of(m)) => self.distortion = Some(maps),
                Ok(_) => {} // of an earlier result
                Err(e) => self.notice(Level::Warning, format!("No distortion picture: {e}")),
            },
            Event::RunningEstimated { generation, result } => {
                self.estimate_in_flight = false;
                if generation == self.generation
                    && let Some(w) = self.sweep_w.as_mut()
                    && let Some(e) = result
                {
                    w.estimate = Some(e);
                    w.estimates.push(e);
                }
            }
            Event::Saved(r) => {
                if let StepState::Save(s) = &mut self.state {
                    s.saving = false;
                    s.error = r.as_ref().err().cloned();
                }
                match r {
                    Ok(files) => self.saved = Some(files),
                    Err(e) => self.notice(Level::Error, format!("Saving failed: {e}")),
                }
            }
            Event::SaveNeedsConfirmation { model_path, existing } => {
                if let StepState::Save(s) = &mut self.state {
                    s.saving = false;
                }
                self.pending = Some(Confirm::Overwrite { model_path, existing });
            }
            Event::VerificationSaved(r) => match r {
                Ok(p) => {
                    if let Some(s) = self.saved.as_mut() {
                        s.verification = Some(p.clone());
                    }
                    self.notice(Level::Info, format!("Verified points saved to {}", p.display()));
                }
                Err(e) => self.notice(Level::Error, format!("Verified points not saved: {e}")),
            },
        }
        fx
    }

    fn on_closed(&mut self, name: String, reason: Option<String>) {
        let why = reason.clone().unwrap_or_else(|| "stream ended".into());
        let running = self
            .capture_of_step()
            .and_then(|c| self.capture(c).map(|s| (c, s.run, s.recording.samples.len())));
        match running {
            Some((c, RunState::Running, n)) => {
                if let Some(s) = self.capture_mut(c) {
                    s.run = RunState::Paused;
                }
                self.notice(
                    Level::Error,
                    format!(
                        "{name} stopped during {}: {why}. The {n} samples recorded so far are kept \
                         (in {}); the capture is paused.",
                        c.title(),
                        c.file_name()
                    ),
                );
            }
            _ => self.notice(Level::Warning, format!("{name} stopped: {why}")),
        }
        match self.devices.iter_mut().find(|d| d.name == name) {
            Some(d) => {
                d.closed = Some(why);
                d.status.connected = false;
            }
            None => self.devices.push(DeviceInfo {
                name,
                status: DeviceStatus::default(),
                closed: Some(why),
            }),
        }
    }

    fn refresh_both(&mut self) {
        let mut pts: Vec<[f64; 3]> = Vec::new();
        for s in [&self.sweep_v, &self.sweep_w].into_iter().flatten() {
            pts.extend_from_slice(&s.true_points);
        }
        let grid = CoverageGrid::new(self.volume, CoverageGrid::DEFAULT_CELL_MM);
        self.both = Coverage::of(&pts, &grid);
    }

    fn on_samples(&mut self, samples: Vec<Sample>, fx: &mut Vec<Effect>) {
        for s in &samples {
            self.liveness.push(s);
        }
        if self.state == StepState::Verify {
            if let (Some(cal), Some(setup)) = (&self.calibration, &self.setup) {
                self.verify.push(&samples, cal, setup);
            }
            return;
        }
        let Some(c) = self.capture_of_step() else {
            return;
        };
        let Some(state) = self.capture_mut(c).as_mut() else {
            return;
        };
        if state.run != RunState::Running {
            return;
        }
        for s in &samples {
            state.push(s);
        }
        fx.push(Effect::Record { capture: c, samples });
        if c == Capture::Rig {
            self.rig_maybe_stop(fx);
            return;
        }
        let Some(t) = state.last_t_s else { return };
        if c == Capture::Latency {
            // The strokes stop by themselves once long enough.
            if state.elapsed_s >= c.target_s() + LATENCY_STOP_MARGIN_S {
                self.on_stop(fx);
            }
            return;
        }
        if state
            .last_coverage_t_s
            .is_none_or(|t0| t - t0 >= COVERAGE_PERIOD_S)
        {
            state.last_coverage_t_s = Some(t);
            state.refresh_coverage();
            self.refresh_both();
        }
        self.maybe_estimate(fx);
    }

    /// Ask for a running estimate of sweep V' when one is due.
    fn maybe_estimate(&mut self, fx: &mut Vec<Effect>) {
        if !self.running_estimates || self.estimate_in_flight || self.capture_of_step() != Some(Capture::W) {
            return;
        }
        let Some(w) = self.sweep_w.as_ref() else { return };
        let Some(t) = w.last_t_s else { return };
        if w.last_estimate_t_s.is_some_and(|t0| t - t0 < ESTIMATE_PERIOD_S) || w.elapsed_s < ESTIMATE_PERIOD_S
        {
            return;
        }
        let at = w.elapsed_s;
        let Some(job) = self.compute_job() else { return };
        if let Some(w) = self.sweep_w.as_mut() {
            w.last_estimate_t_s = Some(t);
        }
        self.estimate_in_flight = true;
        fx.push(Effect::EstimateRunning(Box::new(EstimateJob {
            generation: self.generation,
            job,
            at_elapsed_s: at,
        })));
    }

    fn on_action(&mut self, a: Action, fx: &mut Vec<Effect>) {
        if self.pending.is_some() {
            match a {
                Action::Confirm => {
                    if let Some(p) = self.pending.take() {
                        self.on_confirmed(p, fx);
                    }
                }
                Action::Cancel => self.pending = None,
                Action::DismissNotices => self.notices.clear(),
                _ => {} // the question comes first
            }
            return;
        }
        match a {
            Action::SetSetup(s) => {
                self.setup_from_rig = self.is_rig_setup(&s);
                self.setup = Some(s);
            }
            Action::SetSetupUncertainty(u) => self.setup_uncertainty = u,
            Action::SetVolume(v) => {
                self.volume = v;
                // A capture not yet started picks the new volume up.
                for c in [Capture::Latency, Capture::V, Capture::W] {
                    let setup = self.setup;
                    if let Some(st) = self.capture_mut(c)
                        && st.run == RunState::Ready
                    {
                        let discarded = st.discarded;
                        *st = CaptureState::new(c, v, setup);
                        st.discarded = discarded;
                    }
                }
                self.refresh_both();
            }
            Action::SetMaxDegree(d) => self.max_degree = d.min(crate::core::basis::MAX_DEGREE),
            Action::DismissNotices => self.notices.clear(),
            Action::Continue => self.on_continue(fx),
            Action::SkipLatency => {
                if self.step() == Step::Latency {
                    if self.latency.as_ref().is_some_and(|l| l.run == RunState::Running) {
                        fx.push(Effect::Cue(Cue::Idle));
                    }
                    if self.latency.take().is_some() {
                        fx.push(Effect::DiscardRecording {
                            capture: Capture::Latency,
                        });
                    }
                    self.latency_report = None;
                    self.transition(Step::SweepV, fx);
                }
            }
            Action::SkipRig => self.skip_rig(fx),
            Action::UseRigSetup => self.use_rig_setup(fx),
            Action::Start => self.on_start(fx),
            Action::Pause => {
                if let Some(c) = self.capture_of_step()
                    && let Some(s) = self.capture_mut(c)
                    && s.run == RunState::Running
                {
                    s.run = RunState::Paused;
                    fx.push(Effect::Cue(Cue::Idle));
                }
            }
            Action::Resume => self.on_start(fx),
            Action::Stop => self.on_stop(fx),
            Action::Discard => {
                if let Some(c) = self.capture_of_step()
                    && self.capture(c).is_some_and(|s| s.run != RunState::Ready)
                {
                    self.pending = Some(Confirm::Discard(c));
                }
            }
            Action::Compute => {
                if matches!(self.step(), Step::Compute | Step::Review) && !self.computing() {
                    self.start_compute(fx);
                }
            }
            Action::RedoSweeps => {
                if matches!(self.step(), Step::Compute | Step::Review | Step::Save) && !self.busy() {
                    self.pending = Some(Confirm::RedoSweeps);
                }
            }
            Action::Save { model_path } => self.on_save(model_path, false, fx),
            Action::Verify => self.go_to(Step::Verify, fx),
            Action::FinishVerify => {
                if self.step() == Step::Verify {
                    if let Some(saved) = &self.saved
                        && !self.verify.points.is_empty()
                    {
                        fx.push(Effect::SaveVerification {
                            model_path: saved.model.clone(),
                            points: self.verify.points.clone(),
                            report: self
                                .calibration
                                .as_ref()
                                .map(|c| Box::new(((**c).clone(), self.report_context()))),
                        });
                    }
                    self.transition(Step::Save, fx);
                }
            }
            Action::Back => {
                if self.busy() {
                    return;
                }
                let order = [
                    Step::SetUp,
                    Step::Rig,
                    Step::Latency,
                    Step::SweepV,
                    Step::SweepW,
                    Step::Review,
                    Step::Save,
                    Step::Verify,
                ];
                let here = self.step();
                let prev = order
                    .iter()
                    .rev()
                    .filter(|&&s| s < here && s != Step::Compute)
                    .find(|&&s| self.reachable(s));
                if let Some(&p) = prev {
                    self.transition(p, fx);
                }
            }
            Action::GoTo(step) => self.go_to(step, fx),
            Action::NewCalibration => {
                if self.busy() {
                    return;
                }
                if self.unsaved_work() {
                    self.pending = Some(Confirm::NewCalibration);
                } else {
                    self.new_calibration(fx);
                }
            }
            Action::Confirm | Action::Cancel => {}
        }
    }

    fn on_confirmed(&mut self, c: Confirm, fx: &mut Vec<Effect>) {
        match c {
            Confirm::Discard(c) => {
                if self.capture_of_step() != Some(c) {
                    return;
                }
                let Some(s) = self.capture(c) else { return };
                let discarded = s.discarded + 1;
                let running = s.run == RunState::Running;
                *self.capture_mut(c) = Some(CaptureState {
                    discarded,
                    ..CaptureState::new(c, self.volume, self.setup)
                });
                if c == Capture::Latency {
                    self.latency_report = None;
                }
                if c == Capture::Rig {
                    self.rig_result = None;
                }
                if c == Capture::W {
                    self.generation += 1;
                }
                // Results built on the old capture are gone with it.
                self.calibration = None;
                self.saved = None;
                self.refresh_both();
                if running {
                    fx.push(Effect::Cue(Cue::Idle));
                }
                fx.push(Effect::DiscardRecording { capture: c });
            }
            Confirm::RedoSweeps => {
                for c in [Capture::V, Capture::W] {
                    if self.capture_mut(c).take().is_some() {
                        fx.push(Effect::DiscardRecording { capture: c });
                    }
                }
                self.generation += 1;
                self.calibration = None;
                self.saved = None;
                self.transition(Step::SweepV, fx);
            }
            Confirm::NewCalibration => self.new_calibration(fx),
            Confirm::SaveNoBetter { model_path, .. } => {
                if let StepState::Save(s) = &mut self.state {
                    s.no_better_accepted = true;
                }
                self.on_save(model_path, false, fx);
            }
            Confirm::Overwrite { model_path, .. } => self.on_save(model_path, true, fx),
        }
    }

    fn new_calibration(&mut self, fx: &mut Vec<Effect>) {
        if let Some(c) = self.capture_of_step()
            && self.capture(c).is_some_and(|s| s.run == RunState::Running)
        {
            fx.push(Effect::Cue(Cue::Idle));
        }
        self.rig = None;
        self.rig_result = None;
        self.latency = None;
        self.latency_report = None;
        self.sweep_v = None;
        self.sweep_w = None;
        self.calibration = None;
        self.saved = None;
        self.verify = VerifyState::default();
        self.generation += 1;
        self.estimate_in_flight = false;
        fx.push(Effect::NewSession);
        // Leave whatever step we are at for a clean state.
        self.state = StepState::SetUp;
        let to = if self.setup.is_some() {
            Step::Latency
        } else {
            Step::SetUp
        };
        if to == Step::SetUp {
            fx.push(Effect::StepChanged(Step::SetUp));
        } else {
            self.transition(to, fx);
        }
    }

    fn on_save(&mut self, model_path: PathBuf, overwrite: bool, fx: &mut Vec<Effect>) {
        let StepState::Save(s) = &self.state else { return };
        if s.saving {
            return;
        }
        let accepted = s.no_better_accepted;
        let Some(cal) = &self.calibration else { return };
        if !accepted && let Some((cv_mm, uncorrected_mm)) = no_better_than_uncorrected(&cal.report) {
            self.pending = Some(Confirm::SaveNoBetter {
                model_path,
                cv_mm,
                uncorrected_mm,
            });
            return;
        }
        let mut captures = vec![Capture::V, Capture::W];
        if self.latency.as_ref().is_some_and(|l| l.run == RunState::Finished) {
            captures.insert(0, Capture::Latency);
        }
        if self.setup_from_rig && self.finished(Capture::Rig) {
            captures.insert(0, Capture::Rig);
        }
        let job = SaveJob {
            model_path,
            calibration: cal.clone(),
            captures,
            verify_points: self.verify.points.clone(),
            rig_setup: self.setup.filter(|_| self.setup_from_rig),
            rig_setup_uncertainty: self.setup_uncertainty_in_use().filter(|_| self.setup_from_rig),
            overwrite,
            report: self.report_context(),
        };
        if let StepState::Save(s) = &mut self.state {
            s.saving = true;
            s.error = None;
        }
        fx.push(Effect::Save(Box::new(job)));
    }

    fn on_continue(&mut self, fx: &mut Vec<Effect>) {
        match self.step() {
            // the rig step measures the transforms: the set-up need not have them
            Step::SetUp => self.transition(Step::Rig, fx),
            Step::Rig => self.rig_continue(fx),
            Step::Latency => {
                if !self.finished(Capture::Latency) {
                    self.notice(
                        Level::Warning,
                        "Record the latency strokes first, or skip the step",
                    );
                    return;
                }
                self.transition(Step::SweepV, fx);
            }
            Step::SweepV if self.finished(Capture::V) => self.after_sweep(Capture::V, fx),
            Step::SweepW if self.finished(Capture::W) => self.after_sweep(Capture::W, fx),
            Step::Review => self.transition(Step::Save, fx),
            _ => {}
        }
    }

    /// Where a finished sweep leads: V' if it is still to do, else the results.
    fn after_sweep(&mut self, c: Capture, fx: &mut Vec<Effect>) {
        if c == Capture::V && !self.finished(Capture::W) {
            self.transition(Step::SweepW, fx);
        } else if self.calibration.is_some() {
            self.transition(Step::Review, fx);
        } else {
            self.start_compute(fx);
        }
    }

    fn on_start(&mut self, fx: &mut Vec<Effect>) {
        let Some(c) = self.capture_of_step() else { return };
        let (volume, setup) = (self.volume, self.setup);
        let slot = self.capture_mut(c);
        let state = slot.get_or_insert_with(|| CaptureState::new(c, volume, setup));
        match state.run {
            RunState::Ready => {
                state.run = RunState::Running;
                fx.push(Effect::Cue(cue_for(c)));
            }
            RunState::Paused => {
                state.run = RunState::Running;
                // The hand moved while paused: that is not sweep speed, nor sweep time.
                state.speed.reset();
                state.last_t_s = None;
                fx.push(Effect::Cue(cue_for(c)));
            }
            RunState::Running | RunState::Finished => {}
        }
    }

    fn on_stop(&mut self, fx: &mut Vec<Effect>) {
        let Some(c) = self.capture_of_step() else { return };
        let setup = self.setup;
        let Some(state) = self.capture_mut(c).as_mut() else {
            return;
        };
        if !matches!(state.run, RunState::Running | RunState::Paused) {
            return;
        }
        if state.magnetic_valid == 0 {
            self.notice(
                Level::Warning,
                "Nothing recorded yet: no valid EM sample in this capture",
            );
            return;
        }
        let was_running = state.run == RunState::Running;
        state.run = RunState::Finished;
        state.refresh_coverage();
        let recording = state.recording.clone();
        if was_running {
            fx.push(Effect::Cue(Cue::Idle));
        }
        self.refresh_both();
        match c {
            Capture::Latency => {
                if let Some(setup) = setup {
                    self.latency_report = None;
                    fx.push(Effect::EstimateLatency(Box::new(LatencyJob {
                        recording,
                        setup,
                        options: LatencyOptions::default(),
                    })));
                }
            }
            Capture::V | Capture::W => self.after_sweep(c, fx),
            Capture::Rig => {
                self.rig_result = None;
                fx.push(Effect::EstimateRig(Box::new(RigJob::new(recording))));
            }
        }
    }

    /// The compute job on the sweeps as they are now.
    fn compute_job(&self) -> Option<ComputeJob> {
        let (setup, v, w) = (self.setup?, self.sweep_v.as_ref()?, self.sweep_w.as_ref()?);
        let latency_recording = self
            .latency_from_strokes()
            .then(|| self.latency.as_ref().map(|l| l.recording.clone()))
            .flatten();
        let latency_report = match (&latency_recording, &self.latency_report) {
            (Some(_), Some(Ok(r))) => Some(r.clone()),
            _ => None,
        };
        Some(ComputeJob {
            sweeps: vec![v.recording.clone(), w.recording.clone()],
            latency_recording,
            latency_report,
            setup,
            options: CalibrationOptions {
                max_degree: self.max_degree,
                volume: Some(self.volume),
                setup_uncertainty: self.setup_uncertainty_in_use(),
                ..CalibrationOptions::default()
            },
        })
    }

    /// How well the set-up in use is known: the rig step's standard errors
    /// when it came from there, else what the operator's set-up file said.
    fn setup_uncertainty_in_use(&self) -> Option<crate::core::hybrid::SetupUncertainty> {
        match (&self.rig_result, self.setup_from_rig) {
            (Some(Ok(est)), true) => Some(est.report.uncertainty()),
            (_, true) => None,
            (_, false) => self.setup_uncertainty,
        }
    }

    fn start_compute(&mut self, fx: &mut Vec<Effect>) {
        let Some(job) = self.compute_job() else {
            self.notice(Level::Error, "Both sweeps are needed");
            return;
        };
        if self.step() == Step::Compute {
            self.state = StepState::Compute(ComputeState::Running);
        } else {
            self.transition(Step::Compute, fx);
        }
        fx.push(Effect::StartCompute(Box::new(job)));
    }
}

fn cue_for(c: Capture) -> Cue {
    match c {
        Capture::Latency => Cue::LatencyStrokes,
        Capture::Rig => Cue::RigTurns,
        c => Cue::Sweep(c),
    }
}

/// Speed guidance for the operator.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SpeedHint {
    /// No speed yet.
    Unknown,
    Faster,
    Good,
    Slower,
}

impl SpeedHint {
    pub fn text(self) -> &'static str {
        match self {
            SpeedHint::Unknown => "move the rod",
            SpeedHint::Faster => "faster",
            SpeedHint::Good => "good",
            SpeedHint::Slower => "slower",
        }
    }
}

/// Guidance for a capture at a given speed.
pub fn speed_hint(capture: Capture, speed_mm_s: Option<f64>) -> SpeedHint {
    let Some(v) = speed_mm_s else {
        return SpeedHint::Unknown;
    };
    match capture {
        Capture::Latency if v < LATENCY_GOOD_SPEED_MM_S => SpeedHint::Faster,
        Capture::Latency if v > 600.0 => SpeedHint::Slower,
        Capture::Latency => SpeedHint::Good,
        _ if v < SWEEP_SPEED_BAND_MM_S.0 => SpeedHint::Faster,
        _ if v > SWEEP_SPEED_BAND_MM_S.1 => SpeedHint::Slower,
        _ => SpeedHint::Good,
    }
}
