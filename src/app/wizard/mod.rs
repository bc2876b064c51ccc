//! UI-agnostic calibration wizard: set-up -> (latency) -> sweep V -> sweep V'
//! -> compute -> review -> save (-> verify). Events in ([`Wizard::handle`]),
//! effects out ([`Effect`]); no egui, no threads, no files. The session turns
//! effects into work (recording files, the compute thread, saving) and feeds
//! the results back as events. Everything a face shows is plain data on the
//! wizard: live coverage, hand speed, elapsed time, point counts, drop-out
//! warnings, the running accuracy estimate and the compute results.

pub mod live;

use crate::core::calibration::{Calibration, CalibrationOptions, LatencySource, calibrate};
use crate::core::coverage::{CoverageGrid, TargetVolume};
use crate::core::hybrid::{
    HybridOptions, OpticalStreams, Pair, Setup, build_pairs, receiver_in_transmitter_from_optical,
};
use crate::core::model::DistortionModel;
use crate::core::sample::{Device, Recording, Sample, Tool};
use crate::core::temporal::{ClockCorrection, LatencyOptions, LatencyReport, estimate_dedicated};
use crate::devices::DeviceStatus;
use live::{Liveness, SpeedMeter};
use std::collections::VecDeque;
use std::path::PathBuf;

/// The wizard's steps, in order.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum Step {
    SetUp,
    Latency,
    SweepV,
    SweepW,
    Compute,
    Review,
    Save,
    Verify,
}

impl Step {
    pub const ALL: [Step; 8] = [
        Step::SetUp,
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
            Capture::Latency => "latency.csv",
            Capture::V => "V.csv",
            Capture::W => "W.csv",
        }
    }
    pub fn title(self) -> &'static str {
        match self {
            Capture::Latency => "latency strokes",
            Capture::V => "sweep V",
            Capture::W => "sweep V'",
        }
    }
    /// Recommended duration (s): ~35 s in all for the two sweeps; 15 s of
    /// quick strokes pin the lag to ~0.2 ms under the paper's EM noise.
    pub fn target_s(self) -> f64 {
        match self {
            Capture::Latency => 15.0,
            Capture::V | Capture::W => 17.5,
        }
    }
}

/// Recommended hand speed during the sweeps (mm/s).
pub const SWEEP_SPEED_BAND_MM_S: (f64, f64) = (20.0, 250.0);
/// Speed the latency strokes should reach ("faster" below it) (mm/s).
pub const LATENCY_GOOD_SPEED_MM_S: f64 = 200.0;
/// The running estimate is refreshed at most this often (s of sample time).
pub const ESTIMATE_PERIOD_S: f64 = 0.5;

/// Whether the operator is recording.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum RunState {
    Ready,
    Running,
    Paused,
    Finished,
}

/// The running estimate of the achievable accuracy during a sweep.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RunningAccuracy {
    pub accuracy_mm: f64,
    pub degree: u32,
    pub points: usize,
}

/// The cheap accuracy estimator called about twice a second during a sweep.
pub type Estimator = fn(&[Pair], &TargetVolume) -> Option<RunningAccuracy>;

/// The default estimator: core's K-fold running estimate.
pub fn default_estimator() -> Option<Estimator> {
    Some(core_estimate)
}

fn core_estimate(pairs: &[Pair], volume: &TargetVolume) -> Option<RunningAccuracy> {
    crate::core::calibration::running_estimate(pairs, volume).map(|e| RunningAccuracy {
        accuracy_mm: e.accuracy_mm,
        degree: e.degree,
        points: e.points,
    })
}

/// A capture (latency strokes or one sweep) and everything shown live about it.
#[derive(Debug, Clone)]
pub struct CaptureState {
    pub capture: Capture,
    pub run: RunState,
    /// Raw samples received while running (also appended to the file).
    pub recording: Recording,
    /// Coverage of the target volume by the rod's true positions: the
    /// receiver from the optical markers and the set-up's fixed transforms
    /// (the EM readings are displaced by the very distortion being
    /// calibrated, ~20 mm on the simulator's plate). By the EM readings
    /// only when no set-up is known.
    pub coverage: CoverageGrid,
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
    pub estimate: Option<RunningAccuracy>,
    /// Hybrid pairs at the last estimate.
    pub pairs: usize,
    last_estimate_t_s: Option<f64>,
    /// How often this capture was discarded and restarted.
    pub discarded: usize,
    setup: Option<Setup>,
    /// Latest valid pose of the generator's optical marker (camera frame).
    generator_in_camera: Option<crate::core::pose::Pose>,
}

impl CaptureState {
    fn new(capture: Capture, volume: TargetVolume, setup: Option<Setup>) -> Self {
        Self {
            capture,
            run: RunState::Ready,
            recording: Recording::default(),
            coverage: CoverageGrid::new(volume, CoverageGrid::DEFAULT_CELL_MM),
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
            pairs: 0,
            last_estimate_t_s: None,
            discarded: 0,
            setup,
            generator_in_camera: None,
        }
    }

    /// Fraction of the volume's cells holding at least one sample.
    pub fn coverage_fraction(&self) -> f64 {
        self.coverage.fraction_covered(1)
    }

    /// One receiver position for the live measures (coverage, rod, speed).
    fn track(&mut self, t_s: f64, p: [f64; 3]) {
        if !p.iter().all(|x| x.is_finite()) {
            return;
        }
        if !self.coverage.add(p) {
            self.outside_volume += 1;
        }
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
        match (s.device, s.valid) {
            (Device::Magnetic, true) => {
                self.magnetic_valid += 1;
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
                    Tool::Receiver => {}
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

/// What the operator does.
#[derive(Debug, Clone, PartialEq)]
pub enum Action {
    SetSetup(Setup),
    SetVolume(TargetVolume),
    SetMaxDegree(u32),
    /// Next step (set-up -> latency; latency done -> sweep V; results -> save).
    Continue,
    /// Skip the latency step: the sweeps will estimate it.
    SkipLatency,
    Start,
    Pause,
    Resume,
    /// Finish the current capture (sweep V -> V' -> compute).
    Stop,
    /// Throw the current capture away and start it again.
    Discard,
    /// Run (or re-run) the compute step.
    Compute,
    /// Back to sweep V with both sweeps cleared.
    RedoSweeps,
    Save {
        model_path: PathBuf,
    },
    Verify,
    FinishVerify,
    DismissNotices,
}

/// Everything the wizard reacts to.
#[derive(Debug, Clone)]
pub enum Event {
    Samples(Vec<Sample>),
    DeviceStatus { name: String, status: DeviceStatus },
    DeviceWarning { name: String, message: String },
    DeviceClosed { name: String, reason: Option<String> },
    User(Action),
    LatencyEstimated(Result<LatencyReport, String>),
    ComputeFinished(Result<Box<Calibration>, String>),
    Saved(Result<SavedFiles, String>),
}

/// What the operator is asked to do, for simulated devices to act out.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Cue {
    /// Not recording: rod held or moved at will.
    Idle,
    /// Quick in-place back-and-forth strokes.
    LatencyStrokes,
    /// A calibration sweep.
    Sweep(Capture),
}

/// The inputs of the compute step, ready to run off the UI thread.
#[derive(Debug, Clone)]
pub struct ComputeJob {
    pub sweeps: Vec<Recording>,
    pub latency_recording: Option<Recording>,
    pub setup: Setup,
    pub options: CalibrationOptions,
}

impl ComputeJob {
    /// Run the engine (blocking: call it on a worker thread).
    pub fn run(&self) -> Result<Calibration, String> {
        let sweeps: Vec<&Recording> = self.sweeps.iter().collect();
        let latency = match &self.latency_recording {
            Some(r) => LatencySource::Dedicated(r),
            None => LatencySource::FromSweeps,
        };
        calibrate(&sweeps, &self.setup, latency, &self.options).map_err(|e| e.to_string())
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
}

/// Files written by a save.
#[derive(Debug, Clone, PartialEq)]
pub struct SavedFiles {
    pub model: PathBuf,
    pub report: PathBuf,
    pub recordings: Vec<PathBuf>,
}

/// Work the wizard asks its session to do.
#[derive(Debug, Clone)]
pub enum Effect {
    /// Append raw samples to the capture's recording file.
    Record {
        capture: Capture,
        samples: Vec<Sample>,
    },
    /// Truncate the capture's recording file (it is being redone).
    DiscardRecording {
        capture: Capture,
    },
    /// Tell (simulated) operators what to do.
    Cue(Cue),
    EstimateLatency(Box<LatencyJob>),
    StartCompute(Box<ComputeJob>),
    Save(Box<SaveJob>),
    StepChanged(Step),
}

/// Live verification: corrected EM position against the optical truth.
#[derive(Debug, Clone, Default)]
pub struct VerifyState {
    window: Recording,
    pending: VecDeque<Sample>,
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
}

impl VerifyState {
    pub fn mean_recent_error_mm(&self) -> Option<f64> {
        (!self.recent_errors_mm.is_empty())
            .then(|| self.recent_errors_mm.iter().sum::<f64>() / self.recent_errors_mm.len() as f64)
    }
}

/// The calibration wizard.
pub struct Wizard {
    step: Step,
    pub setup: Option<Setup>,
    pub volume: TargetVolume,
    pub max_degree: u32,
    pub latency: Option<CaptureState>,
    pub latency_report: Option<Result<LatencyReport, String>>,
    pub latency_skipped: bool,
    pub sweep_v: Option<CaptureState>,
    pub sweep_w: Option<CaptureState>,
    pub computing: bool,
    pub compute_error: Option<String>,
    pub calibration: Option<Box<Calibration>>,
    pub saving: bool,
    pub saved: Option<Result<SavedFiles, String>>,
    pub verify: VerifyState,
    pub devices: Vec<DeviceInfo>,
    pub liveness: Liveness,
    pub notices: Vec<Notice>,
    estimator: Option<Estimator>,
}

/// The default target volume when nothing better is known (mm).
pub fn default_volume() -> TargetVolume {
    TargetVolume {
        centre_mm: [0.0, 0.0, 200.0],
        size_mm: TargetVolume::DEFAULT_SIZE_MM,
    }
}

impl Default for Wizard {
    fn default() -> Self {
        Self::new(default_volume())
    }
}

impl Wizard {
    pub fn new(volume: TargetVolume) -> Self {
        Self {
            step: Step::SetUp,
            setup: None,
            volume,
            max_degree: CalibrationOptions::default().max_degree,
            latency: None,
            latency_report: None,
            latency_skipped: false,
            sweep_v: None,
            sweep_w: None,
            computing: false,
            compute_error: None,
            calibration: None,
            saving: false,
            saved: None,
            verify: VerifyState::default(),
            devices: Vec::new(),
            liveness: Liveness::default(),
            notices: Vec::new(),
            estimator: default_estimator(),
        }
    }

    /// Replace the running-accuracy estimator (None: no running estimate).
    pub fn with_estimator(mut self, estimator: Option<Estimator>) -> Self {
        self.estimator = estimator;
        self
    }

    pub fn step(&self) -> Step {
        self.step
    }

    /// The capture of the current step, if it has one.
    pub fn current_capture(&self) -> Option<&CaptureState> {
        match self.step {
            Step::Latency => self.latency.as_ref(),
            Step::SweepV => self.sweep_v.as_ref(),
            Step::SweepW => self.sweep_w.as_ref(),
            _ => None,
        }
    }

    /// Which capture the current step records.
    pub fn capture_of_step(&self) -> Option<Capture> {
        match self.step {
            Step::Latency => Some(Capture::Latency),
            Step::SweepV => Some(Capture::V),
            Step::SweepW => Some(Capture::W),
            _ => None,
        }
    }

    pub fn capture(&self, c: Capture) -> Option<&CaptureState> {
        match c {
            Capture::Latency => self.latency.as_ref(),
            Capture::V => self.sweep_v.as_ref(),
            Capture::W => self.sweep_w.as_ref(),
        }
    }

    fn capture_mut(&mut self, c: Capture) -> &mut Option<CaptureState> {
        match c {
            Capture::Latency => &mut self.latency,
            Capture::V => &mut self.sweep_v,
            Capture::W => &mut self.sweep_w,
        }
    }

    /// Drop-out warnings for the current moment.
    pub fn dropouts(&self) -> Vec<String> {
        self.liveness.dropouts()
    }

    /// The clock correction known so far (the latency step's estimate, or zero).
    pub fn clock_so_far(&self) -> ClockCorrection {
        match &self.latency_report {
            Some(Ok(r)) => r.clock(),
            _ => ClockCorrection::ZERO,
        }
    }

    fn notice(&mut self, level: Level, text: impl Into<String>) {
        let text = text.into();
        if self.notices.last().is_none_or(|n| n.text != text) {
            self.notices.push(Notice { level, text });
        }
    }

    fn go(&mut self, step: Step, fx: &mut Vec<Effect>) {
        if self.step != step {
            self.step = step;
            fx.push(Effect::StepChanged(step));
        }
    }

    /// React to one event; returns the work for the session.
    pub fn handle(&mut self, event: Event) -> Vec<Effect> {
        let mut fx = Vec::new();
        match event {
            Event::Samples(samples) => self.on_samples(samples, &mut fx),
            Event::DeviceStatus { name, status } => match self.devices.iter_mut().find(|d| d.name == name) {
                Some(d) => d.status = status,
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
            Event::ComputeFinished(r) => {
                self.computing = false;
                match r {
                    Ok(c) => {
                        self.compute_error = None;
                        self.calibration = Some(c);
                        self.saved = None;
                        if self.step == Step::Compute {
                            self.go(Step::Review, &mut fx);
                        }
                    }
                    Err(e) => self.compute_error = Some(e),
                }
            }
            Event::Saved(r) => {
                self.saving = false;
                if let Err(e) = &r {
                    self.notice(Level::Error, format!("Saving failed: {e}"));
                }
                self.saved = Some(r);
            }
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

    fn on_samples(&mut self, samples: Vec<Sample>, fx: &mut Vec<Effect>) {
        for s in &samples {
            self.liveness.push(s);
        }
        if self.step == Step::Verify {
            self.on_verify_samples(&samples);
            return;
        }
        let Some(c) = self.capture_of_step() else {
            return;
        };
        let clock = self.clock_so_far();
        let setup = self.setup;
        let volume = self.volume;
        let estimator = self.estimator;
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
        // Running estimate, at most every ESTIMATE_PERIOD_S of sample time.
        let Some(t) = state.last_t_s else { return };
        if c == Capture::Latency
            || state
                .last_estimate_t_s
                .is_some_and(|t0| t - t0 < ESTIMATE_PERIOD_S)
        {
            return;
        }
        state.last_estimate_t_s = Some(t);
        let Some(setup) = setup else { return };
        if let Ok(p) = build_pairs(&state.recording, &setup, &clock, &HybridOptions::default()) {
            state.pairs = p.pairs.len();
            if let Some(est) = estimator {
                state.estimate = est(&p.pairs, &volume);
            }
        }
    }

    fn on_verify_samples(&mut self, samples: &[Sample]) {
        let (Some(cal), Some(setup)) = (&self.calibration, self.setup) else {
            return;
        };
        let clock = cal.report.latency.clock();
        let v = &mut self.verify;
        for s in samples {
            match s.device {
                Device::Optical => v.window.samples.push(s.clone()),
                Device::Magnetic if s.valid => v.pending.push_back(s.clone()),
                Device::Magnetic => {}
            }
        }
        let latest_optical = v
            .window
            .samples
            .iter()
            .filter(|s| s.tool == Tool::Stylus)
            .map(|s| s.t_host_s)
            .fold(f64::NEG_INFINITY, f64::max);
        // Keep the last 2 s of optical data.
        v.window.samples.retain(|s| latest_optical - s.t_host_s <= 2.0);
        let Ok(optical) = OpticalStreams::from_recording(&v.window) else {
            return;
        };
        while let Some(m) = v.pending.front() {
            let t_o = clock.magnetic_to_optical_s(m.t_host_s);
            if t_o > latest_optical {
                break; // wait for the optical data that brackets it
            }
            let Some(m) = v.pending.pop_front() else { break };
            let Some(truth) = optical.receiver_in_transmitter_at(&setup, t_o, 0.1) else {
                continue;
            };
            let corr = cal.model.correct(&m.tool_in_device);
            let c = corr.receiver_in_transmitter.translation.vector;
            let o = truth.translation.vector;
            let meas = m.tool_in_device.translation.vector;
            let err = (c - o).norm();
            v.corrected_mm = Some([c.x, c.y, c.z]);
            v.optical_mm = Some([o.x, o.y, o.z]);
            v.error_mm = Some(err);
            v.uncorrected_error_mm = Some((meas - o).norm());
            v.inside = Some(corr.inside);
            v.recent_errors_mm.push_back(err);
            if v.recent_errors_mm.len() > 40 {
                v.recent_errors_mm.pop_front();
            }
        }
        if v.pending.len() > 1000 {
            v.pending.clear();
        }
    }

    fn on_action(&mut self, a: Action, fx: &mut Vec<Effect>) {
        match a {
            Action::SetSetup(s) => self.setup = Some(s),
            Action::SetVolume(v) => {
                self.volume = v;
                // A capture not yet started picks the new volume up.
                for c in [Capture::Latency, Capture::V, Capture::W] {
                    if let Some(st) = self.capture_mut(c)
                        && st.run == RunState::Ready
                    {
                        st.coverage = CoverageGrid::new(v, CoverageGrid::DEFAULT_CELL_MM);
                    }
                }
            }
            Action::SetMaxDegree(d) => self.max_degree = d.min(crate::core::basis::MAX_DEGREE),
            Action::DismissNotices => self.notices.clear(),
            Action::Continue => self.on_continue(fx),
            Action::SkipLatency => {
                if self.step == Step::Latency {
                    if self.latency.as_ref().is_some_and(|l| l.run == RunState::Running) {
                        fx.push(Effect::Cue(Cue::Idle));
                    }
                    if self.latency.take().is_some() {
                        fx.push(Effect::DiscardRecording {
                            capture: Capture::Latency,
                        });
                    }
                    self.latency_report = None;
                    self.latency_skipped = true;
                    self.enter_capture(Step::SweepV, fx);
                }
            }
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
            Action::Resume => {
                if let Some(c) = self.capture_of_step()
                    && let Some(s) = self.capture_mut(c)
                    && s.run == RunState::Paused
                {
                    s.run = RunState::Running;
                    // The hand moved while paused: that is not sweep speed, nor sweep time.
                    s.speed.reset();
                    s.last_t_s = None;
                    fx.push(Effect::Cue(cue_for(c)));
                }
            }
            Action::Stop => self.on_stop(fx),
            Action::Discard => {
                if let Some(c) = self.capture_of_step()
                    && let Some(s) = self.capture(c)
                    && s.run != RunState::Ready
                {
                    let discarded = s.discarded + 1;
                    let running = s.run == RunState::Running;
                    let mut fresh = CaptureState::new(c, self.volume, self.setup);
                    fresh.discarded = discarded;
                    *self.capture_mut(c) = Some(fresh);
                    if c == Capture::Latency {
                        self.latency_report = None;
                    }
                    if running {
                        fx.push(Effect::Cue(Cue::Idle));
                    }
                    fx.push(Effect::DiscardRecording { capture: c });
                }
            }
            Action::Compute => {
                if matches!(self.step, Step::Compute | Step::Review) && !self.computing {
                    self.start_compute(fx);
                }
            }
            Action::RedoSweeps => {
                if matches!(self.step, Step::Compute | Step::Review | Step::Save) && !self.computing {
                    for c in [Capture::V, Capture::W] {
                        if self.capture_mut(c).take().is_some() {
                            fx.push(Effect::DiscardRecording { capture: c });
                        }
                    }
                    self.calibration = None;
                    self.compute_error = None;
                    self.saved = None;
                    self.enter_capture(Step::SweepV, fx);
                }
            }
            Action::Save { model_path } => {
                if self.step == Step::Save
                    && !self.saving
                    && let Some(cal) = &self.calibration
                {
                    let mut captures = vec![Capture::V, Capture::W];
                    if self.latency.as_ref().is_some_and(|l| l.run == RunState::Finished) {
                        captures.insert(0, Capture::Latency);
                    }
                    self.saving = true;
                    fx.push(Effect::Save(Box::new(SaveJob {
                        model_path,
                        calibration: cal.clone(),
                        captures,
                    })));
                }
            }
            Action::Verify => {
                if matches!(self.step, Step::Save | Step::Review) && self.calibration.is_some() {
                    self.verify = VerifyState::default();
                    self.go(Step::Verify, fx);
                }
            }
            Action::FinishVerify => {
                if self.step == Step::Verify {
                    self.go(Step::Save, fx);
                }
            }
        }
    }

    fn on_continue(&mut self, fx: &mut Vec<Effect>) {
        match self.step {
            Step::SetUp => {
                if self.setup.is_none() {
                    self.notice(Level::Error, "Enter or load the two fixed transforms first");
                    return;
                }
                self.enter_capture(Step::Latency, fx);
            }
            Step::Latency => {
                let done = self.latency.as_ref().is_some_and(|l| l.run == RunState::Finished);
                if !done {
                    self.notice(
                        Level::Warning,
                        "Record the latency strokes first, or skip the step",
                    );
                    return;
                }
                if !matches!(self.latency_report, Some(Ok(_))) {
                    // Estimation failed or is still running: let the sweeps estimate it.
                    self.latency_skipped = true;
                }
                self.enter_capture(Step::SweepV, fx);
            }
            Step::Review => self.go(Step::Save, fx),
            _ => {}
        }
    }

    fn enter_capture(&mut self, step: Step, fx: &mut Vec<Effect>) {
        let c = match step {
            Step::Latency => Capture::Latency,
            Step::SweepV => Capture::V,
            Step::SweepW => Capture::W,
            _ => return,
        };
        let (volume, setup) = (self.volume, self.setup);
        let slot = self.capture_mut(c);
        if slot.as_ref().is_none_or(|s| s.run == RunState::Ready) {
            *slot = Some(CaptureState::new(c, volume, setup));
        }
        self.go(step, fx);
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
        let recording = state.recording.clone();
        if was_running {
            fx.push(Effect::Cue(Cue::Idle));
        }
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
            Capture::V => self.enter_capture(Step::SweepW, fx),
            Capture::W => {
                self.go(Step::Compute, fx);
                self.start_compute(fx);
            }
        }
    }

    fn start_compute(&mut self, fx: &mut Vec<Effect>) {
        let (Some(setup), Some(v), Some(w)) = (self.setup, &self.sweep_v, &self.sweep_w) else {
            self.compute_error = Some("both sweeps are needed".into());
            return;
        };
        let sweeps = vec![v.recording.clone(), w.recording.clone()];
        let latency_recording = match (&self.latency, &self.latency_report) {
            (Some(l), Some(Ok(_))) if l.run == RunState::Finished && !self.latency_skipped => {
                Some(l.recording.clone())
            }
            _ => None,
        };
        let options = CalibrationOptions {
            max_degree: self.max_degree,
            volume: Some(self.volume),
            ..CalibrationOptions::default()
        };
        self.computing = true;
        self.compute_error = None;
        if self.step != Step::Compute {
            self.go(Step::Compute, fx);
        }
        fx.push(Effect::StartCompute(Box::new(ComputeJob {
            sweeps,
            latency_recording,
            setup,
            options,
        })));
    }

    /// The model of the last successful compute.
    pub fn model(&self) -> Option<&DistortionModel> {
        self.calibration.as_ref().map(|c| &c.model)
    }
}

fn cue_for(c: Capture) -> Cue {
    match c {
        Capture::Latency => Cue::LatencyStrokes,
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
