//! Save step: a native save dialog (rfd, run on its own thread so the window
//! never blocks) for the model JSON; the report and the raw recordings are
//! written alongside, each atomically. Where no dialog is available the path
//! field is the way, never a crash.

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
}

impl SaveForm {
    pub fn new(session_dir: &Path, dialog: Arc<dyn SaveDialog>) -> Self {
        let default_dir = std::env::current_dir().unwrap_or_else(|_| session_dir.to_path_buf());
        Self {
            path: default_dir.join("model.json").display().to_string(),
            dialog,
            pending: None,
            fallback_note: None,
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
    let (saving, saved) = match app.wizard() {
        Some(w) => (w.saving, w.saved.clone()),
        None => return,
    };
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
            "The report (report.json or <name>.report.json) and the raw recordings are saved next to it.",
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
    match &saved {
        Some(Ok(files)) => {
            widgets::alert_frame_ok(ui, |ui| {
                ui.label(RichText::new(format!("Saved model to {}", files.model.display())).size(20.0));
                ui.label(format!("report: {}", files.report.display()));
                for r in &files.recordings {
                    ui.label(format!("recording: {}", r.display()));
                }
            });
        }
        Some(Err(e)) => {
            ui.label(
                RichText::new(format!("Not saved: {e}"))
                    .color(widgets::RED)
                    .size(20.0),
            );
        }
        None => {}
    }
    ui.add_space(10.0);
    ui.horizontal(|ui| {
        if ui.button("Verify").clicked() {
            actions.push(Action::Verify);
        }
        ui.label("Optional: check the correction live on independent points.");
    });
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
