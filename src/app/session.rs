//! Wires a wizard to live device streams: device threads, bounded channels,
//! a waker, the recording files appended as samples arrive, and the worker
//! threads of the latency, running-estimate and compute steps, and saving
//! (which never replaces a file without the operator's yes). The GUI and the
//! headless run both drive a [`Session`]; it never blocks on a device.
//! Sessions record into a dated folder under the user's data directory by
//! default ([`new_session_dir`]).

use crate::app::wizard::{Action, Capture, Cue, Effect, Event, SaveJob, SavedFiles, Step, Wizard};
use crate::core::sample::Recording;
use crate::devices::replay::{Pacing, Replay, SampleSource, ScriptHandle};
use crate::devices::sim::{LatencyKind, Pattern, Rig, RigTurns};
use crate::devices::{DeviceEvent, StreamHandle, Tracker, Waker, spawn_stream};
use crate::io::recording::RecordingWriter;
use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::mpsc::{Receiver, Sender, channel};

/// Messages a device thread may queue before it waits for the session.
pub const CHANNEL_CAPACITY: usize = 256;

struct DeviceSlot {
    name: String,
    handle: Option<StreamHandle>,
}

/// A simulated operator on a simulated rig: acts out the wizard's cues
/// (strokes, sweeps V and V', holding still) through a scripted replay.
pub struct SimOperator {
    pub rig: Arc<Rig>,
    pub pattern: Pattern,
    pub speed_mm_s: f64,
    pub seed: u64,
    pub pacing: Pacing,
    pub script: ScriptHandle,
    /// The turns the operator makes when the rig step asks for them.
    pub rig_turns: RigTurns,
}

impl SimOperator {
    /// Seed of the recording the simulated operator makes for a cue; tests
    /// use the same to compute what the wizard should have received.
    pub fn seed_for(seed: u64, cue: Cue) -> u64 {
        let k = match cue {
            Cue::Idle => 0,
            Cue::LatencyStrokes => 3,
            Cue::RigTurns => 4,
            Cue::Sweep(Capture::V) => 1,
            Cue::Sweep(Capture::W) => 2,
            Cue::Sweep(Capture::Latency) => 3,
            Cue::Sweep(Capture::Rig) => 4,
        };
        seed.wrapping_mul(10).wrapping_add(k)
    }

    /// The finite recording the operator makes for a cue starting at `t0_s`
    /// (None for holding still).
    pub fn recording_for(&self, cue: Cue, t0_s: f64) -> Option<Recording> {
        let seed = Self::seed_for(self.seed, cue);
        match cue {
            Cue::Idle => None,
            Cue::LatencyStrokes | Cue::Sweep(Capture::Latency) => {
                Some(self.rig.latency_recording(LatencyKind::InPlace, seed, t0_s))
            }
            Cue::RigTurns | Cue::Sweep(Capture::Rig) => {
                Some(self.rig.rig_recording(self.rig_turns, seed, t0_s))
            }
            Cue::Sweep(_) => Some(self.rig.sweep(self.pattern, self.speed_mm_s, seed, t0_s)),
        }
    }

    fn act(&self, cue: Cue) {
        let t0 = self.script.progress.last_t_s() + 0.1;
        let rec = self.recording_for(cue, t0);
        let realtime = self.pacing == Pacing::RealTime;
        let source: SampleSource = match (rec, realtime) {
            // In real time the rod keeps moving after the recording ends.
            (Some(r), true) => {
                let t_end = r.samples.last().map_or(t0, |s| s.t_host_s) + 0.05;
                let live = self.rig.live(self.pattern, self.speed_mm_s, self.seed, t_end);
                Box::new(r.samples.into_iter().chain(live))
            }
            (Some(r), false) => Box::new(r.samples.into_iter()),
            (None, true) => self.rig.live(self.pattern, self.speed_mm_s, self.seed, t0),
            // As fast as possible, holding still is silence: no source at all.
            (None, false) => return,
        };
        self.script.play(source);
    }
}

/// Where raw recordings go and how they are written.
struct Recorder {
    dir: PathBuf,
    writers: HashMap<Capture, RecordingWriter>,
}

impl Recorder {
    fn path(&self, c: Capture) -> PathBuf {
        self.dir.join(c.file_name())
    }
    fn append(&mut self, c: Capture, samples: &[crate::core::sample::Sample]) -> std::io::Result<()> {
        if !self.writers.contains_key(&c) {
            std::fs::create_dir_all(&self.dir)?;
            let w = RecordingWriter::create(&self.path(c))?;
            self.writers.insert(c, w);
        }
        match self.writers.get_mut(&c) {
            Some(w) => w.append(samples),
            None => Ok(()),
        }
    }
    fn discard(&mut self, c: Capture) -> std::io::Result<()> {
        self.writers.remove(&c);
        let p = self.path(c);
        if p.exists() {
            // Start the file again (empty but for the header), so it never mixes two attempts.
            let w = RecordingWriter::create(&p)?;
            self.writers.insert(c, w);
        }
        Ok(())
    }
}

/// A wizard with its devices, recordings and workers.
pub struct Session {
    pub wizard: Wizard,
    devices: Vec<DeviceSlot>,
    recorder: Recorder,
    results_tx: Sender<Event>,
    results_rx: Receiver<Event>,
    busy: usize,
    waker: Waker,
    sim: Option<SimOperator>,
    recording_error: bool,
}

impl Session {
    /// A session writing raw recordings into `recordings_dir`; `waker` is
    /// called from other threads whenever something arrives.
    pub fn new(wizard: Wizard, recordings_dir: &Path, waker: Waker) -> Self {
        let (results_tx, results_rx) = channel();
        Self {
            wizard,
            devices: Vec::new(),
            recorder: Recorder {
                dir: recordings_dir.to_path_buf(),
                writers: HashMap::new(),
            },
            results_tx,
            results_rx,
            busy: 0,
            waker,
            sim: None,
            recording_error: false,
        }
    }

    /// Where the raw recordings of this session are written.
    pub fn recordings_dir(&self) -> &Path {
        &self.recorder.dir
    }

    /// Path of a capture's raw recording file.
    pub fn recording_path(&self, c: Capture) -> PathBuf {
        self.recorder.path(c)
    }

    /// Start streaming from a tracker on its own thread.
    pub fn add_device(&mut self, tracker: Box<dyn Tracker>) {
        let name = tracker.describe();
        let handle = spawn_stream(tracker, CHANNEL_CAPACITY, self.waker.clone());
        self.devices.push(DeviceSlot {
            name,
            handle: Some(handle),
        });
    }

    /// Stop and forget all devices.
    pub fn clear_devices(&mut self) {
        for d in self.devices.drain(..) {
            if let Some(h) = d.handle {
                h.stop();
            }
        }
        self.sim = None;
        self.wizard.devices.clear();
    }

    /// Simulated trackers: the rig streamed by a scripted replay that acts
    /// out the wizard's cues. Returns the script handle (progress, tests).
    pub fn add_simulated_rig(
        &mut self,
        rig: Arc<Rig>,
        pattern: Pattern,
        speed_mm_s: f64,
        seed: u64,
        pacing: Pacing,
    ) -> ScriptHandle {
        let (replay, script) = Replay::scripted("Simulated hybrid rig", pacing);
        let replay = replay.with_batch(128);
        self.add_device(Box::new(replay));
        let op = SimOperator {
            rig,
            pattern,
            speed_mm_s,
            seed,
            pacing,
            script: script.clone(),
            rig_turns: RigTurns::All,
        };
        op.act(Cue::Idle);
        self.sim = Some(op);
        script
    }

    pub fn sim(&self) -> Option<&SimOperator> {
        self.sim.as_ref()
    }

    /// The simulated operator, to change how it acts (tests, demos).
    pub fn sim_mut(&mut self) -> Option<&mut SimOperator> {
        self.sim.as_mut()
    }

    /// Jobs (latency, compute, save) still running.
    pub fn busy(&self) -> bool {
        self.busy > 0
    }

    /// Whether any device stream is still open.
    pub fn any_device_open(&self) -> bool {
        self.devices.iter().any(|d| d.handle.is_some())
    }

    /// An operator action.
    pub fn act(&mut self, action: Action) {
        self.handle(Event::User(action));
    }

    /// Feed one event to the wizard and carry out what it asks.
    pub fn handle(&mut self, event: Event) {
        let fx = self.wizard.handle(event);
        self.apply(fx);
    }

    /// Take what has arrived, without blocking: at most `max_batches`
    /// sample batches per device (so a frame stays short), all statuses,
    /// and finished jobs. Returns how many events were handled.
    pub fn pump(&mut self, max_batches: usize) -> usize {
        let mut n = 0;
        while let Ok(ev) = self.results_rx.try_recv() {
            self.busy = self.busy.saturating_sub(1);
            self.handle(ev);
            n += 1;
        }
        for i in 0..self.devices.len() {
            let mut batches = 0;
            while let Some(h) = self.devices.get(i).and_then(|d| d.handle.as_ref()) {
                let Ok(ev) = h.events.try_recv() else { break };
                let name = self.devices[i].name.clone();
                n += 1;
                let ev = match ev {
                    DeviceEvent::Samples(s) => {
                        batches += 1;
                        Event::Samples(s)
                    }
                    DeviceEvent::Status(status) => Event::DeviceStatus { name, status },
                    DeviceEvent::Warning(message) => Event::DeviceWarning { name, message },
                    DeviceEvent::Closed(reason) => {
                        if let Some(h) = self.devices[i].handle.take() {
                            h.stop();
                        }
                        Event::DeviceClosed { name, reason }
                    }
                };
                self.handle(ev);
                if batches >= max_batches {
                    break;
                }
            }
        }
        n
    }

    /// Pump everything queued right now (no budget).
    pub fn drain(&mut self) -> usize {
        let mut total = 0;
        loop {
            let n = self.pump(usize::MAX);
            total += n;
            if n == 0 {
                return total;
            }
        }
    }

    /// Run `job` on a worker thread; its event comes back through `pump`.
    /// A panicking job reports `on_failure` instead of leaving the wizard waiting.
    fn spawn_job(&mut self, job: impl FnOnce() -> Event + Send + 'static, on_failure: fn(String) -> Event) {
        let tx = self.results_tx.clone();
        let waker = self.waker.clone();
        self.busy += 1;
        let spawned = std::thread::Builder::new()
            .name("emcal worker".into())
            .spawn(move || {
                let ev = std::panic::catch_unwind(std::panic::AssertUnwindSafe(job))
                    .unwrap_or_else(|_| on_failure("internal error in the worker (see the log)".into()));
                let _ = tx.send(ev);
                waker();
            });
        if let Err(e) = spawned {
            let _ = self
                .results_tx
                .send(on_failure(format!("could not start a worker: {e}")));
        }
    }

    fn apply(&mut self, effects: Vec<Effect>) {
        for e in effects {
            match e {
                Effect::Record { capture, samples } => {
                    if let Err(err) = self.recorder.append(capture, &samples)
                        && !self.recording_error
                    {
                        self.recording_error = true;
                        let path = self.recorder.path(capture);
                        self.handle(Event::DeviceWarning {
                            name: "Recorder".into(),
                            message: format!("cannot write {}: {err}", path.display()),
                        });
                    }
                }
                Effect::DiscardRecording { capture } => {
                    let _ = self.recorder.discard(capture);
                }
                Effect::Cue(cue) => {
                    if let Some(op) = &self.sim {
                        op.act(cue);
                    }
                }
                Effect::EstimateLatency(job) => {
                    self.spawn_job(
                        move || Event::LatencyEstimated(job.run()),
                        |e| Event::LatencyEstimated(Err(e)),
                    );
                }
                Effect::EstimateRig(job) => {
                    self.spawn_job(
                        move || Event::RigEstimated(job.run()),
                        |e| Event::RigEstimated(Err(e)),
                    );
                }
                Effect::StartCompute(job) => {
                    self.spawn_job(
                        move || Event::ComputeFinished(job.run().map(Box::new)),
                        |e| Event::ComputeFinished(Err(e)),
                    );
                }
                Effect::ComputeDistortion(cal) => {
                    self.spawn_job(
                        move || {
                            let maps = crate::core::distortion::DistortionMaps::of(&cal);
                            Event::DistortionComputed(Ok(Arc::new(maps)))
                        },
                        |e| Event::DistortionComputed(Err(e)),
                    );
                }
                Effect::EstimateRunning(job) => {
                    self.spawn_job(
                        move || Event::RunningEstimated {
                            generation: job.generation,
                            result: job.run(),
                        },
                        // A failed estimate is no estimate; the generation
                        // is lost here, so the wizard just asks again.
                        |_| Event::RunningEstimated {
                            generation: u64::MAX,
                            result: None,
                        },
                    );
                }
                Effect::Save(job) => {
                    let dir = self.recorder.dir.clone();
                    self.spawn_job(
                        move || match save_outputs(&job, &dir) {
                            Ok(SaveOutcome::Saved(files)) => Event::Saved(Ok(files)),
                            Ok(SaveOutcome::WouldReplace(existing)) => Event::SaveNeedsConfirmation {
                                model_path: job.model_path.clone(),
                                existing,
                            },
                            Err(e) => Event::Saved(Err(e)),
                        },
                        |e| Event::Saved(Err(e)),
                    );
                }
                Effect::SaveVerification {
                    model_path,
                    points,
                    report,
                } => {
                    let path = verify_path_for(&model_path);
                    let r = crate::app::wizard::verify::write_points(&path, &points)
                        .map(|_| path.clone())
                        .map_err(|e| format!("{}: {e}", path.display()))
                        .and_then(|p| {
                            rewrite_html_report(&model_path, report.as_deref().map(|(c, x)| (c, x)), &points)
                                .map(|_| p)
                        });
                    self.handle(Event::VerificationSaved(r));
                }
                Effect::NewSession => {
                    let next = next_session_dir(&self.recorder.dir);
                    self.recorder = Recorder {
                        dir: next,
                        writers: HashMap::new(),
                    };
                    self.recording_error = false;
                }
                Effect::StepChanged(_step) => {}
            }
        }
    }

    /// The current step (shorthand).
    pub fn step(&self) -> Step {
        self.wizard.step()
    }
}

impl Drop for Session {
    fn drop(&mut self) {
        for d in self.devices.drain(..) {
            if let Some(h) = d.handle {
                h.stop();
            }
        }
    }
}

/// The report file written next to a model: `model.json` -> `report.json`,
/// `foo.json` -> `foo.report.json`.
pub fn report_path_for(model_path: &Path) -> PathBuf {
    let stem = model_path
        .file_stem()
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_default();
    let name = if stem == "model" || stem.is_empty() {
        "report.json".to_string()
    } else {
        format!("{stem}.report.json")
    };
    model_path.with_file_name(name)
}

/// The verified points written next to a model: `<stem>.verify.csv`.
pub fn verify_path_for(model_path: &Path) -> PathBuf {
    let stem = model_path
        .file_stem()
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_default();
    model_path.with_file_name(format!("{stem}.verify.csv"))
}

/// What a save did.
#[derive(Debug, Clone, PartialEq)]
pub enum SaveOutcome {
    Saved(SavedFiles),
    /// Nothing was written: these files exist and the job did not say
    /// `overwrite` (they would be replaced, or removed as stale companions
    /// of an earlier save under the same name).
    WouldReplace(Vec<PathBuf>),
}

/// Where the data of this user live: `$XDG_DATA_HOME`, else
/// `~/.local/share` (Linux), `~/Library/Application Support` (macOS),
/// `%APPDATA%` (Windows); the temp directory as a last resort.
pub fn user_data_dir() -> PathBuf {
    let env = |k: &str| std::env::var_os(k).filter(|v| !v.is_empty()).map(PathBuf::from);
    if let Some(d) = env("XDG_DATA_HOME") {
        return d;
    }
    if cfg!(windows)
        && let Some(d) = env("APPDATA")
    {
        return d;
    }
    match env("HOME") {
        Some(h) if cfg!(target_os = "macos") => h.join("Library").join("Application Support"),
        Some(h) => h.join(".local").join("share"),
        None => std::env::temp_dir(),
    }
}

/// Where sessions are recorded by default: `<data dir>/emcal/sessions`.
pub fn sessions_root() -> PathBuf {
    user_data_dir().join("emcal").join("sessions")
}

/// A fresh dated folder `YYYY-MM-DD_HHMMSS` (with `-2`, `-3`, ... when
/// taken) under `root`; not created yet.
pub fn dated_dir_in(root: &Path) -> PathBuf {
    let stamp = chrono::Local::now().format("%Y-%m-%d_%H%M%S").to_string();
    let mut dir = root.join(&stamp);
    let mut k = 2;
    while dir.exists() {
        dir = root.join(format!("{stamp}-{k}"));
        k += 1;
    }
    dir
}

/// The default folder of a new session.
pub fn new_session_dir() -> PathBuf {
    dated_dir_in(&sessions_root())
}

/// The folder of the next session after `current` (a new dated folder
/// beside it), so a new calibration never writes over the last one's files.
pub fn next_session_dir(current: &Path) -> PathBuf {
    match current.parent() {
        Some(p) if !p.as_os_str().is_empty() => dated_dir_in(p),
        _ => dated_dir_in(Path::new(".")),
    }
}

/// Write the model, the report, copies of the raw recordings (when they
/// are not already in the model's directory) and the verified points, each
/// atomically. Unless `job.overwrite`, nothing is written when any of these
/// files exists, nor when a companion of an earlier save under the same
/// name exists that this save would leave stale (e.g. `model.latency.csv`
/// when this calibration skipped the latency step); with it, those stale
/// companions are removed.
pub fn save_outputs(job: &SaveJob, recordings_dir: &Path) -> Result<SaveOutcome, String> {
    let model_path = &job.model_path;
    if model_path.as_os_str().is_empty() || model_path.file_name().is_none() {
        return Err("no file name given".into());
    }
    let dir = match model_path.parent() {
        Some(d) if !d.as_os_str().is_empty() => d.to_path_buf(),
        _ => PathBuf::from("."),
    };
    let same_dir = std::fs::canonicalize(&dir).ok().is_some()
        && std::fs::canonicalize(&dir).ok() == std::fs::canonicalize(recordings_dir).ok();
    let stem = model_path
        .file_stem()
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_default();
    let report = report_path_for(model_path);
    let html = crate::app::report::html_path_for(model_path);
    let verify = verify_path_for(model_path);
    // (source, destination) of each recording copy
    let mut copies = Vec::new();
    let mut stale = Vec::new();
    for c in [Capture::Rig, Capture::Latency, Capture::V, Capture::W] {
        let src = recordings_dir.join(c.file_name());
        let dst = if same_dir {
            src.clone()
        } else {
            dir.join(format!("{stem}.{}", c.file_name()))
        };
        if job.captures.contains(&c) && src.exists() {
            copies.push((src, dst));
        } else if !same_dir && dst.exists() {
            stale.push(dst);
        }
    }
    let writes_verify = !job.verify_points.is_empty();
    if !writes_verify && verify.exists() {
        stale.push(verify.clone());
    }
    let setup_path = model_path.with_file_name(format!("{stem}.setup.json"));
    if job.rig_setup.is_none() && setup_path.exists() {
        stale.push(setup_path.clone());
    }
    if !job.overwrite {
        let mut existing: Vec<PathBuf> = [model_path.clone(), report.clone(), html.clone()]
            .into_iter()
            .chain(copies.iter().filter(|(s, d)| s != d).map(|(_, d)| d.clone()))
            .chain(writes_verify.then(|| verify.clone()))
            .chain(job.rig_setup.map(|_| setup_path.clone()))
            .filter(|p| p.exists())
            .collect();
        existing.extend(stale.iter().cloned());
        if !existing.is_empty() {
            return Ok(SaveOutcome::WouldReplace(existing));
        }
    }
    std::fs::create_dir_all(&dir).map_err(|e| format!("{}: {e}", dir.display()))?;
    let cal = &job.calibration;
    crate::io::model::save_model(model_path, &cal.model, &cal.report)
        .map_err(|e| format!("{}: {e}", model_path.display()))?;
    crate::io::model::write_report(&report, &cal.report).map_err(|e| format!("{}: {e}", report.display()))?;
    let input = crate::app::report::ReportInput {
        calibration: cal,
        context: &job.report,
        verify_points: &job.verify_points,
        model_path: Some(model_path),
    };
    crate::app::report::write_html(&html, &input).map_err(|e| format!("{}: {e}", html.display()))?;
    let mut recordings = Vec::new();
    for (src, dst) in copies {
        if src != dst {
            let bytes = std::fs::read(&src).map_err(|e| format!("{}: {e}", src.display()))?;
            crate::io::write_atomic(&dst, |w| w.write_all(&bytes))
                .map_err(|e| format!("{}: {e}", dst.display()))?;
        }
        recordings.push(dst);
    }
    if let Some(setup) = &job.rig_setup {
        crate::io::setup::write_setup_with(&setup_path, setup, job.rig_setup_uncertainty.as_ref())
            .map_err(|e| format!("{}: {e}", setup_path.display()))?;
    }
    let verification = if writes_verify {
        crate::app::wizard::verify::write_points(&verify, &job.verify_points)
            .map_err(|e| format!("{}: {e}", verify.display()))?;
        Some(verify)
    } else {
        None
    };
    for p in stale {
        std::fs::remove_file(&p).map_err(|e| format!("cannot remove the stale {}: {e}", p.display()))?;
    }
    Ok(SaveOutcome::Saved(SavedFiles {
        model: model_path.clone(),
        report,
        recordings,
        verification,
        html_report: html,
    }))
}

/// Write the HTML report of a saved model again, now with verified points
/// (nothing to do without the calibration).
fn rewrite_html_report(
    model_path: &Path,
    report: Option<(
        &crate::core::calibration::Calibration,
        &crate::app::report::ReportContext,
    )>,
    points: &[crate::app::wizard::VerifyPoint],
) -> Result<(), String> {
    let Some((calibration, context)) = report else {
        return Ok(());
    };
    let html = crate::app::report::html_path_for(model_path);
    let input = crate::app::report::ReportInput {
        calibration,
        context,
        verify_points: points,
        model_path: Some(model_path),
    };
    crate::app::report::write_html(&html, &input).map_err(|e| format!("{}: {e}", html.display()))
}
