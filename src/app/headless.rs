//! Drives the same wizard from the CLI (`emcal run --headless`) with
//! simulated devices: set-up -> (rig turns, with `--rig`) -> in-place latency strokes -> sweep V -> sweep
//! V' -> compute -> save, through a [`Session`] exactly as the GUI does, but
//! with the simulated trackers replayed as fast as possible. It never
//! replaces existing files and never saves a model that is no better than
//! no correction: both stop the run with an error saying so.

use crate::app::session::Session;
use crate::app::wizard::{Action, Capture, Confirm, Step, Wizard, latency_method_text};
use crate::devices::replay::{Pacing, ScriptHandle};
use crate::devices::sim::{FieldKind, Pattern, Rig, SimOptions, SweepStyle};
use anyhow::{Context, bail};
use std::path::{Path, PathBuf};
use std::sync::mpsc::{Receiver, sync_channel};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

/// Options of a headless simulated run.
#[derive(Debug, Clone)]
pub struct HeadlessOptions {
    pub pattern: Pattern,
    pub seed: u64,
    pub speed_mm_s: f64,
    /// How the simulated operator sweeps.
    pub sweep_style: SweepStyle,
    /// The simulated metal.
    pub field: FieldKind,
    pub out_dir: PathBuf,
    pub skip_latency: bool,
    /// Measure the fixed transforms in the rig step (else keep the nominal ones).
    pub rig: bool,
    pub max_degree: u32,
    /// Upper bound on any single wait (a safety net, not a timing).
    pub timeout: Duration,
}

impl HeadlessOptions {
    pub fn new(out_dir: &Path) -> Self {
        Self {
            pattern: Pattern::C,
            seed: 1,
            speed_mm_s: 40.0,
            sweep_style: SweepStyle::Swaying,
            field: FieldKind::Default,
            out_dir: out_dir.to_path_buf(),
            skip_latency: false,
            rig: false,
            max_degree: 4,
            timeout: Duration::from_secs(120),
        }
    }
}

/// What a headless run produced.
#[derive(Debug, Clone)]
pub struct HeadlessOutcome {
    pub model: PathBuf,
    pub report: PathBuf,
    /// The HTML report (`report.html`).
    pub html_report: PathBuf,
    pub recordings: Vec<PathBuf>,
    pub latency_ms: f64,
    pub latency_sigma_ms: f64,
    pub chosen_position: crate::core::model::FieldFamily,
    pub estimated_accuracy_mm: f64,
    pub points: usize,
    pub warnings: Vec<String>,
}

/// A session plus a way to wait for its threads without spinning.
pub struct Driver {
    pub session: Session,
    wake_rx: Receiver<()>,
    timeout: Duration,
}

impl Driver {
    /// A session whose waker wakes this driver.
    pub fn new(wizard: Wizard, recordings_dir: &Path, timeout: Duration) -> Self {
        let (tx, rx) = sync_channel::<()>(1);
        let tx = Mutex::new(tx);
        let waker: crate::devices::Waker = Arc::new(move || {
            if let Ok(tx) = tx.lock() {
                let _ = tx.try_send(());
            }
        });
        Self {
            session: Session::new(wizard, recordings_dir, waker),
            wake_rx: rx,
            timeout,
        }
    }

    /// Pump until `done` holds; fails after the timeout (an upper bound only).
    pub fn until(&mut self, what: &str, mut done: impl FnMut(&Session) -> bool) -> anyhow::Result<()> {
        let start = Instant::now();
        loop {
            self.session.drain();
            if done(&self.session) {
                return Ok(());
            }
            if start.elapsed() > self.timeout {
                bail!("timed out waiting for {what} (step {:?})", self.session.step());
            }
            let _ = self.wake_rx.recv_timeout(Duration::from_millis(100));
        }
    }

    /// Record one capture from the simulated operator: start, wait until the
    /// operator's recording has been played out and received, stop.
    pub fn capture(&mut self, script: &ScriptHandle) -> anyhow::Result<()> {
        let before = script.progress.finished_segments();
        self.session.act(Action::Start);
        self.until("the simulated operator to finish", |_| {
            script.progress.finished_segments() > before
        })?;
        // Everything the replay produced is in the channel by now.
        self.session.drain();
        self.session.act(Action::Stop);
        Ok(())
    }
}

/// The whole guided calibration on simulated devices, headless.
pub fn run_simulated(opts: &HeadlessOptions) -> anyhow::Result<HeadlessOutcome> {
    std::fs::create_dir_all(&opts.out_dir).with_context(|| format!("{}", opts.out_dir.display()))?;
    let sim = SimOptions {
        sweep_style: opts.sweep_style,
        metal: opts.field.metal(),
        ..sim_options(opts.seed)
    };
    let rig = Arc::new(Rig::new(&sim));
    let mut wizard = Wizard::new(sim.volume);
    wizard.max_degree = opts.max_degree;
    let mut d = Driver::new(wizard, &opts.out_dir, opts.timeout);
    let script = d.session.add_simulated_rig(
        rig.clone(),
        opts.pattern,
        opts.speed_mm_s,
        opts.seed,
        Pacing::AsFastAsPossible,
    );
    d.session.act(Action::SetSetup(rig.nominal_setup()));
    d.session.act(Action::SetVolume(sim.volume));
    d.session.act(Action::Continue);
    if d.session.step() != Step::Rig {
        bail!("the wizard did not leave set-up");
    }
    if opts.rig {
        d.capture(&script)?;
        d.until("the rig estimate", |s| s.wizard.rig_result.is_some())?;
        match &d.session.wizard.rig_result {
            Some(Ok(e)) => eprint!("{}", crate::core::handeye::summary(&e.report, &e.setup)),
            Some(Err(e)) => bail!("rig step failed: {e}"),
            None => {}
        }
        d.session.act(Action::UseRigSetup);
        if d.session.step() != Step::Latency {
            bail!("the rig step's transforms are too poor to use (see the warning above)");
        }
    } else {
        d.session.act(Action::SkipRig);
    }
    if opts.skip_latency {
        d.session.act(Action::SkipLatency);
    } else {
        d.capture(&script)?;
        d.until("the latency estimate", |s| s.wizard.latency_report.is_some())?;
        if let Some(Ok(r)) = &d.session.wizard.latency_report {
            eprintln!(
                "latency: {:.1} ms +- {:.1} ms ({})",
                r.latency_ms,
                r.sigma_ms,
                latency_method_text(r.method)
            );
        }
        d.session.act(Action::Continue);
    }
    for (capture, step) in [(Capture::V, Step::SweepV), (Capture::W, Step::SweepW)] {
        if d.session.step() != step {
            bail!("expected step {step:?}, the wizard is at {:?}", d.session.step());
        }
        d.capture(&script)?;
        if let Some(c) = d.session.wizard.capture(capture) {
            eprintln!(
                "{}: {:.1} s, {} EM samples, coverage {:.0}%",
                capture.title(),
                c.elapsed_s,
                c.magnetic_valid,
                100.0 * c.coverage_fraction()
            );
        }
    }
    d.until("the compute step", |s| !s.wizard.computing())?;
    if let Some(e) = d.session.wizard.compute_error() {
        bail!("compute failed: {e}");
    }
    d.session.act(Action::Continue);
    let model_path = opts.out_dir.join("model.json");
    d.session.act(Action::Save {
        model_path: model_path.clone(),
    });
    d.until("saving", |s| {
        s.wizard.saved.is_some() || s.wizard.save_error().is_some() || s.wizard.pending.is_some()
    })?;
    match &d.session.wizard.pending {
        Some(Confirm::SaveNoBetter {
            cv_mm,
            uncorrected_mm,
            ..
        }) => bail!(
            "not saved: the model is no better than no correction (cross-validated error {cv_mm:.2} mm \
             against {uncorrected_mm:.2} mm uncorrected); check the recordings in {}",
            opts.out_dir.display()
        ),
        Some(Confirm::Overwrite { existing, .. }) => bail!(
            "not saved: these files exist and are not replaced: {}",
            existing
                .iter()
                .map(|p| p.display().to_string())
                .collect::<Vec<_>>()
                .join(", ")
        ),
        _ => {}
    }
    if let Some(e) = d.session.wizard.save_error() {
        bail!("saving failed: {e}");
    }
    let saved = d.session.wizard.saved.clone().context("saving did not finish")?;
    let cal = d.session.wizard.calibration.as_ref().context("no calibration")?;
    let r = &cal.report;
    Ok(HeadlessOutcome {
        model: saved.model,
        report: saved.report,
        html_report: saved.html_report,
        recordings: saved.recordings,
        latency_ms: r.latency.latency_ms,
        latency_sigma_ms: r.latency.sigma_ms,
        chosen_position: r.cv.chosen_position,
        estimated_accuracy_mm: r.cv.estimated_accuracy_mm,
        points: r.points.total,
        warnings: r.warnings.clone(),
    })
}

/// The paper's simulated set-up with a given seed, and a witness receiver
/// on the table beside the volume (`SimOptions::witness_beside_volume`)
/// for the verify step's stale-calibration alarm.
pub fn sim_options(seed: u64) -> SimOptions {
    let d = SimOptions {
        seed,
        ..SimOptions::default()
    };
    SimOptions {
        witness_mm: Some(d.witness_beside_volume()),
        ..d
    }
}
