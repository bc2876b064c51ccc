//! The egui face of the wizard (eframe/egui/egui_plot/rfd): one file per
//! step plus widgets; it turns clicks and keys into wizard actions and shows
//! the wizard's state. The only module that imports GUI crates. It never
//! blocks: devices, latency, compute and saving run on other threads and the
//! window repaints when their data arrive (the session's waker), at most at
//! the display rate while something moves on screen (a capture running,
//! verify) and once a second otherwise (device status), never continuously.

mod background;
mod distortion;
mod results;
mod rig;
mod save;
mod setup;
mod sweep;
mod verify;
pub mod widgets;

use crate::app::session::Session;
use crate::app::wizard::{Action, Level, RunState, Step, Wizard};
use crate::devices::replay::Pacing;
use crate::devices::sim::{Pattern, Rig};
use egui::{Color32, Key, RichText};
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::Duration;

/// Repaint interval while data move on screen (capture running, verify)
/// (ms): 10 frames a second. A frame costs ~40 ms of CPU under software
/// rendering (llvmpipe, 1280 x 800), so this is what fits the budget of 40%
/// of one core; the gauge and the map need no more.
pub const LIVE_REPAINT_MS: u64 = 100;
/// Repaint interval for device data on static screens (status rates) (ms);
/// input, spinners and questions repaint at once regardless.
pub const IDLE_REPAINT_MS: u64 = 3000;

/// A save dialog. Implementations block, so the app calls them on a worker
/// thread; `None` means cancelled or no dialog available (then the app
/// offers its path field).
pub trait SaveDialog: Send + Sync {
    fn pick(&self, suggested: &Path) -> Option<PathBuf>;

    /// An existing file to open (`what` names it, `extensions` filter it;
    /// empty = any); `None` when cancelled or there is no dialog (then the
    /// path fields are the way).
    fn pick_open(&self, _what: &str, _extensions: &[&str], _start_dir: Option<&Path>) -> Option<PathBuf> {
        None
    }
}

/// The native dialog (rfd over the xdg desktop portal on Linux).
pub struct NativeDialog;

impl SaveDialog for NativeDialog {
    fn pick(&self, suggested: &Path) -> Option<PathBuf> {
        let mut d = rfd::FileDialog::new().add_filter("emcal model (JSON)", &["json"]);
        if let Some(name) = suggested.file_name() {
            d = d.set_file_name(name.to_string_lossy());
        }
        if let Some(dir) = suggested.parent().filter(|p| p.is_dir()) {
            d = d.set_directory(dir);
        }
        d.save_file()
    }

    fn pick_open(&self, what: &str, extensions: &[&str], start_dir: Option<&Path>) -> Option<PathBuf> {
        let mut d = rfd::FileDialog::new().set_title(format!("Open {what}"));
        if !extensions.is_empty() {
            d = d.add_filter(what, extensions);
        }
        if let Some(dir) = start_dir.filter(|p| p.is_dir()) {
            d = d.set_directory(dir);
        }
        d.pick_file()
    }
}

/// No dialog at all (as on a machine without a portal): always `None`.
pub struct NoDialog;

impl SaveDialog for NoDialog {
    fn pick(&self, _suggested: &Path) -> Option<PathBuf> {
        None
    }
}

/// Which screen a demo run opens on (`EMCAL_DEMO=sweep|rig|results|distortion`), for screenshots.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Demo {
    /// Sweep V running on the simulated rig in real time.
    Sweep,
    /// The whole calibration run through quickly, showing the results.
    Results,
    /// The rig step's turns running on the simulated rig in real time.
    Rig,
    /// As `Results`, scrolled to the distortion picture.
    Distortion,
}

/// How the app is started.
#[derive(Clone)]
pub struct AppConfig {
    /// Pacing of simulated and replayed devices.
    pub pacing: Pacing,
    /// Where the raw recordings of the session are written.
    pub session_dir: PathBuf,
    pub dialog: Arc<dyn SaveDialog>,
    pub demo: Option<Demo>,
    pub seed: u64,
    pub pattern: Pattern,
    pub speed_mm_s: f64,
    pub dark: bool,
}

impl AppConfig {
    /// The defaults of `cargo run --release`: simulated trackers in real time.
    pub fn interactive() -> Self {
        Self {
            pacing: Pacing::RealTime,
            session_dir: crate::app::session::new_session_dir(),
            dialog: Arc::new(NativeDialog),
            demo: None,
            seed: 1,
            pattern: Pattern::C,
            speed_mm_s: 40.0,
            dark: true,
        }
    }

    /// Simulated devices as fast as possible, no native dialog (tests).
    pub fn fast(session_dir: &Path) -> Self {
        Self {
            pacing: Pacing::AsFastAsPossible,
            session_dir: session_dir.to_path_buf(),
            dialog: Arc::new(NoDialog),
            ..Self::interactive()
        }
    }
}

/// The device source chosen in set-up.
#[derive(Debug, Clone, PartialEq)]
pub enum Source {
    Simulated,
    Replay(PathBuf),
    /// Real trackers by device spec (`ndi:PORT`, `fob:PORT`, `igtl:HOST:PORT`;
    /// empty = none) and optical tool definitions (`[stylus=|generator=]FILE`).
    Devices {
        magnetic: String,
        optical: String,
        roms: Vec<String>,
    },
}

/// The wizard window.
pub struct EmcalApp {
    config: AppConfig,
    session: Option<Session>,
    pub(crate) setup: setup::SetupForm,
    pub(crate) save: save::SaveForm,
    dark: bool,
    rig: Option<Arc<Rig>>,
    demo_mark: Option<usize>,
    /// Set when a device source could not be opened.
    pub source_error: Option<String>,
    /// The source the session streams from now (None before the first connect).
    pub connected: Option<Source>,
    /// The simulation the session runs, when it is the simulated rig.
    pub connected_sim: Option<setup::SimChoice>,
    /// How long device data may wait for a repaint (ms); set every frame.
    repaint_ms: Arc<AtomicU64>,
    /// A source being prepared off the UI thread (its files read); the
    /// session keeps its devices until it is ready.
    loading: Option<(Source, background::Background<Result<Prepared, String>>)>,
}

/// What a source needs read from files before its devices can start.
enum Prepared {
    Replay(Box<crate::core::sample::Recording>),
    Devices(Vec<(crate::core::sample::Tool, Vec<u8>)>),
}

impl EmcalApp {
    pub fn new(config: AppConfig) -> Self {
        let dark = config.dark;
        let save = save::SaveForm::new(&config.session_dir, config.dialog.clone());
        Self {
            setup: setup::SetupForm::new(&config),
            save,
            config,
            session: None,
            dark,
            rig: None,
            demo_mark: None,
            source_error: None,
            connected: None,
            connected_sim: None,
            repaint_ms: Arc::new(AtomicU64::new(IDLE_REPAINT_MS)),
            loading: None,
        }
    }

    /// The session, once the first frame has created it.
    pub fn session(&self) -> Option<&Session> {
        self.session.as_ref()
    }

    pub fn session_mut(&mut self) -> Option<&mut Session> {
        self.session.as_mut()
    }

    /// The wizard (once the first frame ran).
    pub fn wizard(&self) -> Option<&Wizard> {
        self.session.as_ref().map(|s| &s.wizard)
    }

    pub fn config(&self) -> &AppConfig {
        &self.config
    }

    /// Whether the save dialog is open (waiting for the operator).
    pub fn save_dialog_open(&self) -> bool {
        self.save.dialog_open()
    }

    /// How well the set-up form's transforms are known (a set-up file's
    /// uncertainty while they are unedited).
    pub fn setup_form_uncertainty(&self) -> Option<crate::core::hybrid::SetupUncertainty> {
        self.setup.uncertainty()
    }

    /// The recording path currently in set-up's replay field.
    pub fn replay_path_field(&self) -> &str {
        &self.setup.replay_path
    }

    /// The model path currently in the save step's field.
    pub fn save_path(&self) -> &str {
        &self.save.path
    }

    /// The simulated rig in use, if any.
    pub fn rig(&self) -> Option<&Arc<Rig>> {
        self.rig.as_ref()
    }

    /// The source whose files are being read, and what is being done.
    pub fn loading(&self) -> Option<(&Source, &str)> {
        self.loading.as_ref().map(|(s, job)| (s, job.what()))
    }

    /// (Re)connect the devices chosen in set-up. A source with files to
    /// read (a recording, tool definitions) is prepared on a worker thread
    /// first; until it is ready, or if it fails, the session keeps
    /// streaming from what it had.
    pub(crate) fn connect(&mut self, ctx: &egui::Context, source: Source) {
        self.source_error = None;
        let job = match &source {
            Source::Simulated => {
                self.loading = None;
                self.attach(ctx, source, None);
                return;
            }
            Source::Replay(path) => {
                let path = path.clone();
                background::Background::spawn(ctx, format!("reading {}", path.display()), move || {
                    crate::io::recording::read_recording(&path)
                        .map(|r| Prepared::Replay(Box::new(r)))
                        .map_err(|e| e.to_string())
                })
            }
            Source::Devices {
                magnetic,
                optical,
                roms,
            } => {
                // a typo in a spec is caught at once, before any file or device
                if let Err(e) = real_trackers(magnetic, optical, vec![]) {
                    self.source_error = Some(e);
                    return;
                }
                let roms = roms.clone();
                background::Background::spawn(ctx, "reading the tool definitions", move || {
                    crate::devices::open::load_roms(&roms).map(Prepared::Devices)
                })
            }
        };
        match job {
            Ok(job) => self.loading = Some((source, job)),
            Err(e) => self.source_error = Some(e),
        }
    }

    /// Attach the prepared source once its files are read.
    fn poll_loading(&mut self, ctx: &egui::Context) {
        let Some(result) = self.loading.as_ref().and_then(|(_, job)| job.poll()) else {
            return;
        };
        let Some((source, _)) = self.loading.take() else {
            return;
        };
        match result.and_then(|r| r) {
            Ok(prepared) => self.attach(ctx, source, Some(prepared)),
            Err(e) => self.source_error = Some(e),
        }
    }

    /// Replace the session's devices by those of `source`; a source that
    /// cannot be opened leaves the session as it was.
    fn attach(&mut self, ctx: &egui::Context, source: Source, prepared: Option<Prepared>) {
        let devices: Vec<Box<dyn crate::devices::Tracker>> = match (&source, prepared) {
            (Source::Replay(path), Some(Prepared::Replay(rec))) => {
                if let Some(c) = crate::core::sample::receiver_centroid_mm([rec.as_ref()]) {
                    self.setup.volume_centre_mm = c;
                }
                let name = format!(
                    "Replay of {}",
                    path.file_name().map(|n| n.to_string_lossy()).unwrap_or_default()
                );
                vec![Box::new(crate::devices::replay::Replay::recording(
                    name,
                    *rec,
                    self.config.pacing,
                ))]
            }
            (
                Source::Devices {
                    magnetic, optical, ..
                },
                Some(Prepared::Devices(roms)),
            ) => match real_trackers(magnetic, optical, roms) {
                Ok(t) => t,
                Err(e) => {
                    self.source_error = Some(e);
                    return;
                }
            },
            _ => vec![],
        };
        self.connected = Some(source);
        let waker_ctx = ctx.clone();
        let repaint_ms = self.repaint_ms.clone();
        // Device data and finished jobs repaint no sooner than the policy of
        // the screen allows (many batches per frame coalesce into one).
        let waker: crate::devices::Waker = Arc::new(move || {
            waker_ctx.request_repaint_after(Duration::from_millis(repaint_ms.load(Ordering::Relaxed)))
        });
        // Keep the session (its wizard, what the operator entered, and the
        // open recording files) across reconnects; only the devices change.
        let mut session = match self.session.take() {
            Some(mut s) => {
                s.clear_devices();
                s
            }
            None => Session::new(
                Wizard::new(crate::app::headless::sim_options(self.config.seed).volume),
                &self.config.session_dir,
                waker,
            ),
        };
        if devices.is_empty() {
            let sim = self.setup.sim_choice();
            let mut opts = crate::app::headless::sim_options(self.config.seed);
            opts.sweep_style = sim.style;
            opts.metal = sim.field.metal();
            self.connected_sim = Some(sim);
            let rig = Arc::new(Rig::new(&opts));
            session.add_simulated_rig(
                rig.clone(),
                sim.pattern,
                sim.speed_mm_s,
                self.config.seed,
                self.config.pacing,
            );
            if self.setup.transforms_untouched {
                self.setup.fill_transforms(&rig.nominal_setup());
            }
            self.setup.fill_volume(&opts.volume);
            self.rig = Some(rig);
        } else {
            self.rig = None;
            self.connected_sim = None;
            for d in devices {
                session.add_device(d);
            }
        }
        self.session = Some(session);
    }

    /// One frame of the whole window.
    pub fn show(&mut self, ui: &mut egui::Ui) {
        let ctx = ui.ctx().clone();
        if self.session.is_none() {
            style(&ctx, self.dark);
            self.connect(&ctx, Source::Simulated);
        }
        self.poll_loading(&ctx);
        // Live screens take a bounded share per frame (frames stay short and
        // come often); static screens repaint rarely, so they take all that
        // queued meanwhile (else the device channels fill up and their
        // threads wait busily).
        let live = self.repaint_interval_ms() == LIVE_REPAINT_MS;
        if let Some(s) = self.session.as_mut() {
            s.pump(if live { 16 } else { usize::MAX });
        }
        self.run_demo(&ctx);
        self.keyboard(&ctx);
        self.save.poll();
        if let Some(s) = self.session.as_ref() {
            self.save.follow_session(s.recordings_dir());
        }

        egui::Panel::top("steps").show(ui, |ui| self.top_bar(ui));
        egui::Panel::bottom("status").show(ui, |ui| self.status_bar(ui));
        egui::CentralPanel::default().show(ui, |ui| {
            egui::ScrollArea::vertical()
                .auto_shrink([false, false])
                .show(ui, |ui| {
                    self.notices(ui);
                    self.confirm(ui);
                    let step = self.session.as_ref().map_or(Step::SetUp, |s| s.step());
                    match step {
                        Step::SetUp => setup::show(self, ui),
                        Step::Rig => rig::show(self, ui),
                        Step::Latency | Step::SweepV | Step::SweepW => sweep::show(self, ui),
                        Step::Compute | Step::Review => results::show(self, ui),
                        Step::Save => save::show(self, ui),
                        Step::Verify => verify::show(self, ui),
                    }
                });
        });
        let busy = self
            .session
            .as_ref()
            .is_some_and(|s| s.busy() || s.wizard.computing());
        if busy || self.save.dialog_open() {
            ctx.request_repaint_after(Duration::from_millis(100));
        }
        self.repaint_ms
            .store(self.repaint_interval_ms(), Ordering::Relaxed);
    }

    /// How soon device data need a repaint on the current screen (ms).
    pub fn repaint_interval_ms(&self) -> u64 {
        let Some(w) = self.wizard() else {
            return IDLE_REPAINT_MS;
        };
        let live =
            w.step() == Step::Verify || w.current_capture().is_some_and(|c| c.run == RunState::Running);
        if live { LIVE_REPAINT_MS } else { IDLE_REPAINT_MS }
    }

    /// The pending question of the wizard (discard, overwrite, ...), with its two answers.
    fn confirm(&mut self, ui: &mut egui::Ui) {
        let Some(q) = self.wizard().and_then(|w| w.pending.clone()) else {
            return;
        };
        let mut answer = None;
        widgets::alert_frame(ui, true, |ui| {
            ui.label(RichText::new(q.question()).size(22.0).strong());
            ui.horizontal(|ui| {
                if ui.button(RichText::new(q.yes_label()).size(22.0)).clicked() {
                    answer = Some(Action::Confirm);
                }
                if ui.button(RichText::new("Cancel").size(22.0)).clicked() {
                    answer = Some(Action::Cancel);
                }
                ui.label(RichText::new("Esc: cancel").weak());
            });
        });
        if let Some(a) = answer {
            self.act(a);
        }
    }

    pub(crate) fn act(&mut self, a: Action) {
        if let Some(s) = self.session.as_mut() {
            s.act(a);
        }
    }

    fn top_bar(&mut self, ui: &mut egui::Ui) {
        ui.horizontal(|ui| {
            ui.label(RichText::new("emcal").strong().size(26.0));
            ui.separator();
            let current = self.session.as_ref().map_or(Step::SetUp, |s| s.step());
            let mut go = None;
            for step in Step::ALL {
                let text = RichText::new(step.title()).size(18.0);
                let reachable = self.wizard().is_some_and(|w| w.reachable(step));
                if step == current {
                    ui.label(text.strong().color(ui.visuals().selection.stroke.color));
                } else if reachable && step != Step::Compute {
                    // a step that has what it needs: a link there
                    if ui
                        .add(egui::Button::new(text).frame(false))
                        .on_hover_text(format!("Go to {}", step.title()))
                        .clicked()
                    {
                        go = Some(Action::GoTo(step));
                    }
                } else {
                    ui.label(text.weak());
                }
                if step != Step::Verify {
                    ui.label(RichText::new("›").weak());
                }
            }
            ui.with_layout(egui::Layout::right_to_left(egui::Align::Center), |ui| {
                let label = if self.dark { "Light theme" } else { "Dark theme" };
                if ui.button(label).clicked() {
                    self.dark = !self.dark;
                    style(ui.ctx(), self.dark);
                }
                if current != Step::SetUp && ui.button("New calibration").clicked() {
                    go = Some(Action::NewCalibration);
                }
                if current != Step::SetUp && ui.button("‹ Back").clicked() {
                    go = Some(Action::Back);
                }
            });
            if let Some(a) = go {
                self.act(a);
            }
        });
    }

    fn status_bar(&mut self, ui: &mut egui::Ui) {
        let Some(s) = self.session.as_ref() else { return };
        let w = &s.wizard;
        ui.horizontal_wrapped(|ui| {
            for d in &w.devices {
                let (dot, text) = match &d.closed {
                    Some(why) => (Color32::RED, format!("{}: stopped ({why})", d.name)),
                    None if d.status.connected => (
                        Color32::from_rgb(40, 180, 90),
                        format!("{}: {}", d.name, d.status.message),
                    ),
                    None => (Color32::GRAY, format!("{}: connecting", d.name)),
                };
                ui.label(RichText::new("•").color(dot));
                ui.label(text);
                ui.separator();
            }
            use crate::core::sample::Device;
            ui.label(format!(
                "EM {:.0} Hz · optical {:.0} Hz",
                w.liveness.rate_hz(Device::Magnetic),
                w.liveness.rate_hz(Device::Optical)
            ));
            ui.separator();
            ui.label(RichText::new(format!("recordings: {}", s.recordings_dir().display())).weak());
        });
    }

    fn notices(&mut self, ui: &mut egui::Ui) {
        let Some(s) = self.session.as_ref() else { return };
        if s.wizard.notices.is_empty() {
            return;
        }
        let notices = s.wizard.notices.clone();
        let mut dismiss = false;
        widgets::alert_frame(ui, notices.iter().any(|n| n.level == Level::Error), |ui| {
            for n in notices.iter().rev().take(4) {
                let (tag, colour) = match n.level {
                    Level::Info => ("Note", ui.visuals().text_color()),
                    Level::Warning => ("Warning", widgets::AMBER),
                    Level::Error => ("Error", widgets::RED),
                };
                ui.label(
                    RichText::new(format!("{tag}: {}", n.text))
                        .size(18.0)
                        .color(colour),
                );
            }
            if ui.button("Dismiss messages").clicked() {
                dismiss = true;
            }
        });
        if dismiss {
            self.act(Action::DismissNotices);
        }
    }

    /// Shortcuts (ignored while a text field has the keyboard). A button
    /// that was clicked keeps no keyboard focus here: Enter and Space are
    /// the wizard's shortcuts, not "press the focused button again".
    fn keyboard(&mut self, ctx: &egui::Context) {
        if ctx.text_edit_focused() {
            return;
        }
        if let Some(id) = ctx.memory(|m| m.focused()) {
            ctx.memory_mut(|m| m.surrender_focus(id));
        }
        let Some(s) = self.session.as_ref() else { return };
        if s.wizard.pending.is_some() {
            // Only an explicit click answers a question; Esc says no.
            let esc = ctx.input_mut(|i| i.consume_key(egui::Modifiers::NONE, Key::Escape));
            for k in [Key::Enter, Key::Space, Key::K, Key::Delete, Key::Backspace] {
                ctx.input_mut(|i| i.consume_key(egui::Modifiers::NONE, k));
            }
            if esc {
                self.act(Action::Cancel);
            }
            return;
        }
        let step = s.step();
        let run = s.wizard.current_capture().map(|c| c.run);
        let pressed = |k: Key| ctx.input_mut(|i| i.consume_key(egui::Modifiers::NONE, k));
        let mut action = None;
        if matches!(step, Step::Rig | Step::Latency | Step::SweepV | Step::SweepW) {
            if pressed(Key::Space) {
                action = match run {
                    Some(RunState::Running) => Some(Action::Pause),
                    Some(RunState::Paused) => Some(Action::Resume),
                    Some(RunState::Ready) | None => Some(Action::Start),
                    Some(RunState::Finished) => None,
                };
            } else if pressed(Key::Enter) {
                action = match run {
                    Some(RunState::Running | RunState::Paused) => Some(Action::Stop),
                    Some(RunState::Finished) if step == Step::Rig => self.rig_use(),
                    Some(RunState::Finished) => Some(Action::Continue),
                    _ => None,
                };
            } else if pressed(Key::Delete) || pressed(Key::Backspace) {
                action = Some(Action::Discard);
            } else if step == Step::Latency && pressed(Key::K) {
                action = Some(Action::SkipLatency);
            } else if step == Step::Rig && pressed(Key::K) {
                action = Some(Action::SkipRig);
            }
        } else if pressed(Key::Enter) {
            action = match step {
                Step::SetUp => self.setup_continue(ctx).then_some(Action::Continue),
                Step::Review => Some(Action::Continue),
                _ => None,
            };
        }
        // Keys nobody uses here must not reach a widget either.
        for k in [Key::Enter, Key::Space, Key::K] {
            ctx.input_mut(|i| i.consume_key(egui::Modifiers::NONE, k));
        }
        if let Some(a) = action {
            self.act(a);
        }
    }

    /// The device source the set-up form states now.
    pub(crate) fn form_source(&self) -> Source {
        setup::form_source(&self.setup)
    }

    /// Check the set-up before leaving it: the chosen trackers must be the
    /// connected ones (never calibrate on the simulator by mistake), and the
    /// form valid. False (with the reason shown) otherwise.
    pub(crate) fn setup_continue(&mut self, ctx: &egui::Context) -> bool {
        let chosen = self.form_source();
        // a changed simulation (pattern, speed, style, metal) is simply
        // started afresh: set-up holds no data yet
        if chosen == Source::Simulated
            && self.connected == Some(Source::Simulated)
            && self.connected_sim != Some(self.setup.sim_choice())
        {
            self.connect(ctx, Source::Simulated);
        }
        if self.connected.as_ref() != Some(&chosen) {
            let what = match &chosen {
                Source::Simulated => "the simulated rig".to_string(),
                Source::Replay(p) => format!("the replay of {}", p.display()),
                Source::Devices { .. } => "the real trackers".to_string(),
            };
            let now = match &self.connected {
                Some(Source::Simulated) => "the simulated rig",
                Some(Source::Replay(_)) => "a replay",
                Some(Source::Devices { .. }) => "other tracker settings",
                None => "nothing",
            };
            self.setup.error = Some(format!(
                "You chose {what}, but the session still streams from {now}: press Connect first."
            ));
            return false;
        }
        self.apply_setup_form()
    }

    /// Push the set-up form (transforms, volume) into the wizard; false if invalid.
    pub(crate) fn apply_setup_form(&mut self) -> bool {
        match self.setup.parse() {
            Ok((setup, volume)) => {
                self.act(Action::SetSetup(setup));
                self.act(Action::SetSetupUncertainty(self.setup.uncertainty()));
                self.act(Action::SetVolume(volume));
                self.setup.error = None;
                true
            }
            Err(e) => {
                self.setup.error = Some(e);
                false
            }
        }
    }

    /// Demo mode: walk the wizard to the screen to show.
    // The nested `if`s stay: as match guards they would let a step fall
    // through to the general arm below.
    #[allow(clippy::collapsible_match)]
    fn run_demo(&mut self, ctx: &egui::Context) {
        let Some(demo) = self.config.demo else { return };
        let Some(s) = self.session.as_mut() else { return };
        let finished = s.sim().map_or(0, |o| o.script.progress.finished_segments());
        let step = s.step();
        let run = s.wizard.current_capture().map(|c| c.run);
        let has_latency = s.wizard.latency_report.is_some();
        match step {
            Step::SetUp if self.setup_continue(ctx) => self.act(Action::Continue),
            Step::Rig if demo != Demo::Rig => self.act(Action::SkipRig),
            Step::Latency if demo == Demo::Sweep => self.act(Action::SkipLatency),
            Step::SweepV if demo == Demo::Sweep => {
                let start = run == Some(RunState::Ready);
                if start {
                    self.act(Action::Start);
                }
            }
            Step::Rig if run == Some(RunState::Ready) => self.act(Action::Start),
            Step::Latency | Step::SweepV | Step::SweepW => match run {
                Some(RunState::Ready) | None => {
                    self.demo_mark = Some(finished);
                    self.act(Action::Start);
                }
                Some(RunState::Running) if self.demo_mark.is_some_and(|m| finished > m) => {
                    if let Some(s) = self.session.as_mut() {
                        s.drain();
                    }
                    self.demo_mark = None;
                    self.act(Action::Stop);
                }
                Some(RunState::Finished) if step == Step::Latency && has_latency => {
                    self.act(Action::Continue);
                }
                _ => {}
            },
            _ => {}
        }
    }
}

impl eframe::App for EmcalApp {
    fn ui(&mut self, ui: &mut egui::Ui, _frame: &mut eframe::Frame) {
        self.show(ui);
    }
}

/// Large, readable-at-arm's-length text and the chosen theme.
pub fn style(ctx: &egui::Context, dark: bool) {
    use egui::{FontFamily, FontId, TextStyle};
    ctx.set_theme(if dark {
        egui::Theme::Dark
    } else {
        egui::Theme::Light
    });
    ctx.all_styles_mut(|s| {
        s.text_styles = [
            (TextStyle::Small, FontId::new(14.0, FontFamily::Proportional)),
            (TextStyle::Body, FontId::new(17.0, FontFamily::Proportional)),
            (TextStyle::Monospace, FontId::new(16.0, FontFamily::Monospace)),
            (TextStyle::Button, FontId::new(19.0, FontFamily::Proportional)),
            (TextStyle::Heading, FontId::new(28.0, FontFamily::Proportional)),
        ]
        .into();
        s.spacing.button_padding = egui::vec2(12.0, 6.0);
        s.spacing.item_spacing = egui::vec2(10.0, 8.0);
    });
}

/// Open the wizard window (the default when `emcal` runs with no subcommand).
pub fn run_gui() -> anyhow::Result<()> {
    let mut config = AppConfig::interactive();
    match std::env::var("EMCAL_DEMO").ok().as_deref() {
        Some("sweep") => config.demo = Some(Demo::Sweep),
        Some("rig") => config.demo = Some(Demo::Rig),
        Some(d @ ("results" | "distortion")) => {
            config.demo = Some(if d == "results" {
                Demo::Results
            } else {
                Demo::Distortion
            });
            config.pacing = Pacing::AsFastAsPossible;
        }
        Some(other) if !other.is_empty() => {
            anyhow::bail!("EMCAL_DEMO must be `sweep`, `rig`, `results` or `distortion`, not `{other}`")
        }
        _ => {}
    }
    if std::env::var("EMCAL_THEME").ok().as_deref() == Some("light") {
        config.dark = false;
    }
    let (w, h) = match std::env::var("EMCAL_WINDOW").ok().as_deref() {
        Some("fullhd") => (1920.0, 1080.0),
        _ => (1280.0, 800.0),
    };
    // OpenGL by default: in software rendering (no GPU, Mesa's llvmpipe)
    // a sweep screen costs 33-35% of one core through OpenGL against
    // 120-133% through wgpu on Vulkan (lavapipe), at the same ~9 frames/s
    // (measured under Xvfb, 1280 x 800); on a GPU both are cheap.
    let renderer = renderer_named(std::env::var("EMCAL_RENDERER").ok().as_deref())?;
    let options = eframe::NativeOptions {
        viewport: egui::ViewportBuilder::default()
            .with_inner_size([w, h])
            .with_min_inner_size([1024.0, 700.0])
            .with_title("emcal: EM tracker calibration"),
        renderer,
        ..Default::default()
    };
    eframe::run_native(
        "emcal",
        options,
        Box::new(move |_cc| Ok(Box::new(EmcalApp::new(config)))),
    )
    .map_err(|e| {
        let other = match renderer {
            eframe::Renderer::Glow => "EMCAL_RENDERER=wgpu (Vulkan)",
            eframe::Renderer::Wgpu => "EMCAL_RENDERER=glow (OpenGL)",
        };
        anyhow::anyhow!("could not open the window with {renderer}: {e}; try {other}")
    })
}

/// The renderer `EMCAL_RENDERER` names (unset or empty: OpenGL).
fn renderer_named(name: Option<&str>) -> anyhow::Result<eframe::Renderer> {
    match name {
        None | Some("" | "glow") => Ok(eframe::Renderer::Glow),
        Some("wgpu") => Ok(eframe::Renderer::Wgpu),
        Some(other) => anyhow::bail!("EMCAL_RENDERER must be `glow` (OpenGL) or `wgpu`, not `{other}`"),
    }
}

/// Add the real trackers of the set-up form; each opens on its own device
/// thread (`DeferredTracker`), so the window never waits for a port.
fn real_trackers(
    magnetic: &str,
    optical: &str,
    roms: Vec<(crate::core::sample::Tool, Vec<u8>)>,
) -> Result<Vec<Box<dyn crate::devices::Tracker>>, String> {
    use crate::core::sample::Device;
    use crate::devices::open::DeferredTracker;
    let (magnetic, optical) = (magnetic.trim(), optical.trim());
    if magnetic.is_empty() && optical.is_empty() {
        return Err(
            "give a magnetic and an optical tracker, e.g. fob:/dev/ttyUSB0 and ndi:/dev/ttyUSB1".into(),
        );
    }
    let mut trackers: Vec<Box<dyn crate::devices::Tracker>> = vec![];
    if !magnetic.is_empty() {
        trackers.push(Box::new(
            DeferredTracker::new(magnetic, Device::Magnetic, vec![]).map_err(|e| e.to_string())?,
        ));
    }
    if !optical.is_empty() {
        trackers.push(Box::new(
            DeferredTracker::new(optical, Device::Optical, roms).map_err(|e| e.to_string())?,
        ));
    }
    Ok(trackers)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_renderer_is_opengl_unless_wgpu_is_named_and_anything_else_is_refused() {
        assert_eq!(renderer_named(None).unwrap(), eframe::Renderer::Glow);
        assert_eq!(renderer_named(Some("")).unwrap(), eframe::Renderer::Glow);
        assert_eq!(renderer_named(Some("glow")).unwrap(), eframe::Renderer::Glow);
        assert_eq!(renderer_named(Some("wgpu")).unwrap(), eframe::Renderer::Wgpu);
        let e = renderer_named(Some("vulkan")).unwrap_err().to_string();
        assert!(e.contains("EMCAL_RENDERER") && e.contains("vulkan"), "{e}");
    }
}
