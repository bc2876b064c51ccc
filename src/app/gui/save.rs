//! Save step: a native save dialog (rfd, run on its own thread so the window
//! never blocks) for the model JSON; the report, the raw recordings and the
//! verified points are written alongside, each atomically. The default is
//! `model.json` in the session's dated folder; existing files are replaced
//! only after a yes, and a model no better than no correction is saved only
//! after a yes. Where no dialog is available the path field is the way,
//! never a crash.

use super::{EmcalApp, SaveDialog, widgets};
use crate::app::wizard::Action;
use egui::RichText;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::mpsc::{Receiver, channel};

pub struct SaveForm {
    /// The model file path (editable; filled by the dialog when there is one).
    pub path: String,
    dialog: Arc<dyn SaveDialog>,
    pending: Option<Receiver<Option<PathBuf>>>,
    /// Shown when the dialog gave nothing (no portal, or cancelled).
    pub fallback_note: Option<String>,
    /// The session folder the default path was made for (None once the
    /// operator chose a path).
    follows: Option<PathBuf>,
}

impl SaveForm {
    pub fn new(session_dir: &Path, dialog: Arc<dyn SaveDialog>) -> Self {
        Self {
            path: session_dir.join("model.json").display().to_string(),
            dialog,
            pending: None,
            fallback_note: None,
            follows: Some(session_dir.to_path_buf()),
        }
    }

    /// Keep the default path in the session's folder (a new calibration
    /// records into a new one) until the operator picks a path.
    pub fn follow_session(&mut self, dir: &Path) {
        if let Some(f) = &self.follows
            && f != dir
        {
            if self.path == f.join("model.json").display().to_string() {
                self.path = dir.join("model.json").display().to_string();
                self.follows = Some(dir.to_path_buf());
            } else {
                self.follows = None;
            }
        }
    }

    pub fn dialog_open(&self) -> bool {
        self.pending.is_some()
    }

    fn open_dialog(&mut self, ctx: &egui::Context) {
        if self.pending.is_some() {
            return;
        }
        let (tx, rx) = channel();
        let dialog = self.dialog.clone();
        let suggested = PathBuf::from(self.path.trim());
        let ctx = ctx.clone();
        let spawned = std::thread::Builder::new()
            .name("save dialog".into())
            .spawn(move || {
                // A panicking dialog backend must not take the app down: treat it as "no dialog".
                let picked =
                    std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| dialog.pick(&suggested)))
                        .ok()
                        .flatten();
                let _ = tx.send(picked);
                ctx.request_repaint();
            });
        match spawned {
            Ok(_) => self.pending = Some(rx),
            Err(_) => self.fallback_note = Some("No file dialog available: type the path below.".into()),
        }
    }

    /// Take the dialog's answer if it has come.
    pub fn poll(&mut self) {
        let Some(rx) = &self.pending else { return };
        match rx.try_recv() {
            Ok(Some(p)) => {
                self.path = p.display().to_string();
                self.follows = None;
                self.fallback_note = None;
                self.pending = None;
            }
            Ok(None) | Err(std::sync::mpsc::TryRecvError::Disconnected) => {
                self.fallback_note =
                    Some("No file was chosen (or no file dialog is available): type the path below.".into());
                self.pending = None;
            }
            Err(std::sync::mpsc::TryRecvError::Empty) => {}
        }
    }
}

pub(super) fn show(app: &mut EmcalApp, ui: &mut egui::Ui) {
    let ctx = ui.ctx().clone();
    ui.heading("Save the model");
    let mut actions = Vec::new();
    let (saving, saved, error, points, no_better) = match app.wizard() {
        Some(w) => (
            w.saving(),
            w.saved.clone(),
            w.save_error().map(str::to_string),
            w.verify.points.len(),
            w.no_better(),
        ),
        None => return,
    };
    if let Some((cv, unc)) = no_better {
        widgets::alert_frame(ui, true, |ui| {
            ui.label(
                RichText::new(format!(
                    "This model is no better than no correction ({cv:.2} mm against {unc:.2} mm \
                     uncorrected): saving it asks for a yes."
                ))
                .size(20.0)
                .color(widgets::RED),
            );
        });
    }
    let f = &mut app.save;
    ui.horizontal(|ui| {
        if ui
            .add_enabled(!f.dialog_open(), egui::Button::new("Choose file…"))
            .clicked()
        {
            f.open_dialog(&ctx);
        }
        if f.dialog_open() {
            ui.spinner();
            ui.label("waiting for the file dialog…");
        }
    });
    if let Some(n) = &f.fallback_note {
        ui.label(RichText::new(n).color(widgets::AMBER));
    }
    ui.horizontal(|ui| {
        let l = ui.label("Model file");
        ui.add(egui::TextEdit::singleline(&mut f.path).desired_width(640.0))
            .labelled_by(l.id);
    });
    ui.label(
        RichText::new(
            "The report (report.json or <name>.report.json), the raw recordings and the verified points \
             are saved next to it. Existing files are only replaced after you confirm.",
        )
        .weak(),
    );
    let ctrl_s = ctx.input_mut(|i| i.consume_key(egui::Modifiers::COMMAND, egui::Key::S));
    ui.horizontal(|ui| {
        let clicked = ui
            .add_enabled(!saving, egui::Button::new(RichText::new("Save").size(24.0)))
            .clicked();
        if (clicked || ctrl_s) && !saving {
            let p = f.path.trim();
            if p.is_empty() {
                f.fallback_note = Some("Type a file name first.".into());
            } else {
                actions.push(Action::Save {
                    model_path: PathBuf::from(p),
                });
            }
        }
        if saving {
            ui.spinner();
        }
        ui.label(RichText::new("Ctrl+S: save").weak());
    });
    if points > 0 && saved.is_none() {
        ui.label(format!(
            "{points} verified point(s) will be saved with the model."
        ));
    }
    if let Some(files) = &saved {
        widgets::alert_frame_ok(ui, |ui| {
            ui.label(RichText::new(format!("Saved model to {}", files.model.display())).size(20.0));
            ui.label(format!("report: {}", files.report.display()));
            for r in &files.recordings {
                ui.label(format!("recording: {}", r.display()));
            }
            if let Some(v) = &files.verification {
                ui.label(format!("verified points: {}", v.display()));
            }
        });
    }
    if let Some(e) = &error {
        ui.label(
            RichText::new(format!("Not saved: {e}"))
                .color(widgets::RED)
                .size(20.0),
        );
    }
    ui.add_space(10.0);
    ui.horizontal(|ui| {
        if ui.button("Verify").clicked() {
            actions.push(Action::Verify);
        }
        ui.label("Optional: check the correction live on independent points (saved with the model).");
    });
    if saved.is_some() {
        ui.horizontal(|ui| {
            if ui.button("New calibration").clicked() {
                actions.push(Action::NewCalibration);
            }
            ui.label("Start again with the same set-up, in a new session folder.");
        });
    }
    if let Some(cal) = app.wizard().and_then(|w| w.calibration.as_ref()) {
        ui.add_space(10.0);
        ui.collapsing("Results of this calibration", |ui| {
            super::results::show_calibration(ui, cal)
        });
    }
    for a in actions {
        app.act(a);
    }
}
