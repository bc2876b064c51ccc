//! The rig step (optional, before latency): the rod turned about several
//! axes near the transmitter; one gauge per transmitter axis shows how much
//! it has been turned about (green when enough), the guidance names the
//! axes still missing, and the result shows both transforms with their
//! residuals, conditioning and standard errors, with "Use these transforms"
//! (which also fills the set-up form) or a red warning when the rotations
//! are too poor to pin them.

use super::{EmcalApp, widgets};
use crate::app::wizard::{Action, CaptureState, RunState, Wizard};
use crate::core::handeye::{AXES, GOOD_SPREAD_DEG, RigEstimate, RotationSpread};
use crate::core::pose::{Pose, pose_to_parts};
use egui::RichText;

pub(super) fn show(app: &mut EmcalApp, ui: &mut egui::Ui) {
    let Some(session) = app.session() else { return };
    let w = &session.wizard;
    ui.heading("Rig: measure the two fixed transforms (optional)");
    ui.label(
        RichText::new(
            "Hold the rod close to the transmitter (within a few cm: the metal distorts least there), \
             in view of the camera, and turn it back and forth by 30-50° each way about the transmitter's x, y and z \
             axes in turn, for about 20 s. Skip to keep the transforms of the set-up.",
        )
        .size(18.0),
    );
    let mut actions = Vec::new();
    let state = w.current_capture();
    let run = state.map_or(RunState::Ready, |s| s.run);
    widgets::device_trouble(ui, &w.device_trouble());
    let usable = w.usable_rig_estimate().is_some();
    ui.horizontal(|ui| {
        let big = |t: &str| RichText::new(t).size(24.0);
        match run {
            RunState::Ready if ui.button(big("Start")).clicked() => actions.push(Action::Start),
            RunState::Running if ui.button(big("Pause")).clicked() => actions.push(Action::Pause),
            RunState::Paused if ui.button(big("Resume")).clicked() => actions.push(Action::Resume),
            _ => {}
        }
        if matches!(run, RunState::Running | RunState::Paused) && ui.button(big("Stop")).clicked() {
            actions.push(Action::Stop);
        }
        if run != RunState::Ready && ui.button(big("Discard")).clicked() {
            actions.push(Action::Discard);
        }
        if ui.button(big("Skip rig")).clicked() {
            actions.push(Action::SkipRig);
        }
        if usable && ui.button(big("Use these transforms")).clicked() {
            actions.push(Action::UseRigSetup);
        }
        ui.label(RichText::new("Space: start/pause · Enter: stop, then use · Del: discard · K: skip").weak());
    });
    ui.add_space(6.0);
    if let Some(s) = state {
        ui.columns(2, |cols| {
            gauges(&mut cols[0], s);
            match (&w.rig_result, s.run) {
                (Some(Ok(e)), RunState::Finished) => result(&mut cols[1], e),
                (Some(Err(e)), RunState::Finished) => {
                    cols[1].label(
                        RichText::new(format!("No estimate: {e}"))
                            .size(22.0)
                            .color(widgets::RED),
                    );
                }
                (None, RunState::Finished) => {
                    cols[1].horizontal(|ui| {
                        ui.spinner();
                        ui.label(RichText::new("Estimating the transforms…").size(24.0));
                    });
                }
                _ => numbers(&mut cols[1], w, s),
            }
        });
    }
    for a in actions {
        match a {
            Action::UseRigSetup => {
                if let Some(a) = app.rig_use() {
                    app.act(a);
                }
            }
            a => app.act(a),
        }
    }
}

/// One gauge per transmitter axis: the spread turned about it so far.
fn gauges(ui: &mut egui::Ui, s: &CaptureState) {
    let spread = &s.rotations;
    ui.label(
        RichText::new("Turned about each transmitter axis")
            .size(22.0)
            .strong(),
    );
    let degrees = spread.axis_spread_deg();
    let width = ui.available_width().min(520.0);
    for (k, g) in spread.gauges().iter().enumerate() {
        ui.horizontal(|ui| {
            ui.label(RichText::new(AXES[k]).size(28.0).strong().monospace());
            let colour = if *g >= 1.0 { widgets::GREEN } else { widgets::AMBER };
            ui.add(
                egui::ProgressBar::new(*g as f32)
                    .desired_width(width - 60.0)
                    .fill(colour)
                    .text(
                        RichText::new(format!("{:.0}° of {GOOD_SPREAD_DEG:.0}° RMS", degrees[k])).size(18.0),
                    ),
            );
        });
    }
    ui.add_space(6.0);
    ui.label(RichText::new(guidance(spread, s.run)).size(24.0).color(
        if spread.missing_axes().is_empty() && !spread.is_empty() {
            widgets::GREEN
        } else {
            widgets::AMBER
        },
    ));
}

fn guidance(spread: &RotationSpread, run: RunState) -> String {
    match run {
        RunState::Ready => "Press Start, then turn the rod".into(),
        RunState::Paused => "Paused (samples are not recorded)".into(),
        RunState::Running if spread.missing_axes().is_empty() && !spread.is_empty() => format!(
            "{}: it stops by itself at {:.0} s, or stop now (Enter)",
            spread.guidance(),
            crate::core::handeye::RIG_TARGET_S
        ),
        _ => spread.guidance(),
    }
}

fn numbers(ui: &mut egui::Ui, w: &Wizard, s: &CaptureState) {
    widgets::big_number(
        ui,
        "Elapsed",
        &format!("{:.1} s (about {:.0} s)", s.elapsed_s, s.capture.target_s()),
        None,
    );
    widgets::big_number(ui, "EM samples", &format!("{}", s.magnetic_valid), None);
    ui.label(format!(
        "EM invalid: {} · optical invalid: {}",
        s.magnetic_invalid, s.optical_invalid
    ));
    if s.discarded > 0 {
        ui.label(RichText::new(format!("discarded {} time(s)", s.discarded)).weak());
    }
    let _ = w;
}

fn pose_row(ui: &mut egui::Ui, name: &str, p: &Pose, sigma_mm: f64, sigma_deg: f64) {
    let (t, q) = pose_to_parts(p);
    ui.label(RichText::new(name).size(18.0).weak());
    ui.label(
        RichText::new(format!(
            "[{:.2}, {:.2}, {:.2}] mm · q [{:.4}, {:.4}, {:.4}, {:.4}]",
            t[0], t[1], t[2], q[0], q[1], q[2], q[3]
        ))
        .size(18.0)
        .monospace(),
    );
    ui.label(format!("± {sigma_mm:.2} mm, {sigma_deg:.3}° (standard error)"));
}

fn result(ui: &mut egui::Ui, e: &RigEstimate) {
    let r = &e.report;
    if r.poor {
        widgets::alert_frame(ui, true, |ui| {
            ui.label(
                RichText::new("Rotations too poor to pin the transforms")
                    .size(26.0)
                    .strong()
                    .color(widgets::RED),
            );
            ui.label(RichText::new("Discard and record again, turning about every axis").size(20.0));
        });
    }
    widgets::big_number(
        ui,
        "Residuals (RMS)",
        &format!("{:.2} mm · {:.2}°", r.residual_rms_mm, r.residual_rms_deg),
        Some(if r.poor { widgets::RED } else { widgets::GREEN }),
    );
    pose_row(
        ui,
        "transmitter in generator marker",
        &e.setup.transmitter_in_generator_marker,
        r.transmitter_sigma_mm,
        r.transmitter_sigma_deg,
    );
    pose_row(
        ui,
        "receiver in stylus marker",
        &e.setup.receiver_in_stylus_marker,
        r.receiver_sigma_mm,
        r.receiver_sigma_deg,
    );
    ui.label(format!(
        "{} pairs over {:.1} s · latency {:.1} ms{} · least rotation spread {:.1}° · design sv {:.2}",
        r.pairs,
        r.duration_s,
        r.latency_ms,
        if r.latency_estimated {
            format!(" ± {:.2}", r.latency_sigma_ms)
        } else {
            String::new()
        },
        r.principal_spread_deg[2],
        r.rotation_design_sv
    ));
    for (i, warning) in r.warnings.iter().enumerate() {
        let colour = if r.poor && i == 0 {
            widgets::RED
        } else {
            widgets::AMBER
        };
        ui.label(RichText::new(format!("Warning: {warning}")).color(colour));
    }
    if !r.poor {
        ui.add_space(8.0);
        ui.label(
            RichText::new("Use these transforms (Enter) and go on to the latency step")
                .size(22.0)
                .strong(),
        );
    }
}

impl EmcalApp {
    /// Enter on a finished rig capture: use a good estimate (filling the
    /// set-up form with it too), else let the wizard say what is missing.
    pub(super) fn rig_use(&mut self) -> Option<Action> {
        let est = self.wizard().and_then(|w| w.usable_rig_estimate().cloned());
        match est {
            Some(e) => {
                self.setup.fill_transforms(&e.setup);
                self.setup.transforms_untouched = false;
                Some(Action::UseRigSetup)
            }
            None => Some(Action::Continue),
        }
    }
}
