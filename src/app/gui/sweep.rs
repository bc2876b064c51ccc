//! The capture steps: the optional latency strokes (guided "faster" /
//! "good", estimate with its uncertainty and implied error) and the sweeps V
//! and V' (coverage map, speed gauge and trace, elapsed time against the
//! target, point count, drop-out warnings, running accuracy estimate, and
//! start / pause / stop / discard with keyboard shortcuts).

use super::{EmcalApp, widgets};
use crate::app::wizard::{
    Action, Capture, CaptureState, LATENCY_GOOD_SPEED_MM_S, RunState, SWEEP_SPEED_BAND_MM_S, SpeedHint, Step,
    speed_hint,
};
use egui::RichText;

pub(super) fn show(app: &mut EmcalApp, ui: &mut egui::Ui) {
    let Some(session) = app.session() else { return };
    let w = &session.wizard;
    let step = w.step();
    let Some(c) = w.capture_of_step() else { return };
    let title = match c {
        Capture::Latency => "Latency: quick back-and-forth strokes in place",
        Capture::V => "Sweep V: sweep the rod through the whole volume",
        Capture::W => "Sweep V': sweep again, along a different path",
    };
    ui.heading(title);
    let mut actions = Vec::new();
    let dropouts = w.dropouts();
    let state = w.current_capture();
    let run = state.map_or(RunState::Ready, |s| s.run);
    if run == RunState::Running && !dropouts.is_empty() {
        widgets::alert_frame(ui, false, |ui| {
            for d in &dropouts {
                ui.label(RichText::new(d).size(22.0).strong().color(widgets::AMBER));
            }
        });
    }

    // Controls.
    ui.horizontal(|ui| {
        let big = |t: &str| RichText::new(t).size(24.0);
        match run {
            RunState::Ready => {
                if ui.button(big("Start")).clicked() {
                    actions.push(Action::Start);
                }
            }
            RunState::Running => {
                if ui.button(big("Pause")).clicked() {
                    actions.push(Action::Pause);
                }
            }
            RunState::Paused => {
                if ui.button(big("Resume")).clicked() {
                    actions.push(Action::Resume);
                }
            }
            RunState::Finished => {}
        }
        if matches!(run, RunState::Running | RunState::Paused) && ui.button(big("Stop")).clicked() {
            actions.push(Action::Stop);
        }
        if run != RunState::Ready && ui.button(big("Discard")).clicked() {
            actions.push(Action::Discard);
        }
        if step == Step::Latency {
            if ui.button(big("Skip latency")).clicked() {
                actions.push(Action::SkipLatency);
            }
            if run == RunState::Finished && ui.button(big("Continue")).clicked() {
                actions.push(Action::Continue);
            }
        }
        ui.label(
            RichText::new(match step {
                Step::Latency => "Space: start/pause · Enter: stop, then continue · Del: discard · K: skip",
                _ => "Space: start/pause · Enter: stop · Del: discard",
            })
            .weak(),
        );
    });
    ui.label(
        RichText::new(match run {
            RunState::Ready => "Ready: press Start, then move the rod",
            RunState::Running => "Recording",
            RunState::Paused => "Paused (samples are not recorded)",
            RunState::Finished => "Finished",
        })
        .size(20.0),
    );
    ui.add_space(6.0);

    if let Some(s) = state {
        ui.columns(2, |cols| {
            let left = &mut cols[0];
            if c == Capture::Latency {
                latency_panel(left, app_latency_text(app), s);
            } else {
                left.label(
                    RichText::new(format!("Coverage {:.0}%", 100.0 * s.coverage_fraction()))
                        .size(24.0)
                        .strong(),
                );
                let h = left.available_height().clamp(220.0, 480.0);
                widgets::coverage_map(left, &s.coverage, s.tool_position_mm, h);
                left.label(
                    RichText::new(
                        "x to the right, y up; red-edged cells are still missing; the dot is the rod",
                    )
                    .weak(),
                );
            }
            let right = &mut cols[1];
            numbers(right, s);
        });
    }
    for a in actions {
        app.act(a);
    }
}

fn app_latency_text(app: &EmcalApp) -> Option<Result<String, String>> {
    let w = app.wizard()?;
    match w.latency_report.as_ref()? {
        Ok(r) => Some(Ok(format!(
            "{:.1} ms ± {:.1} ms, implies {:.2} mm at {:.0} mm/s{}",
            r.latency_ms,
            r.sigma_ms,
            r.implied_position_error_mm,
            r.speed_mm_s,
            if r.identifiable { "" } else { " (not identifiable)" }
        ))),
        Err(e) => Some(Err(e.clone())),
    }
}

fn latency_panel(ui: &mut egui::Ui, report: Option<Result<String, String>>, s: &CaptureState) {
    let hint = speed_hint(Capture::Latency, s.speed.speed_mm_s);
    let colour = match hint {
        SpeedHint::Good => widgets::GREEN,
        SpeedHint::Unknown => ui.visuals().weak_text_color(),
        _ => widgets::AMBER,
    };
    if s.run == RunState::Running {
        ui.label(RichText::new(hint.text()).size(64.0).strong().color(colour));
        ui.label(format!(
            "aim above {LATENCY_GOOD_SPEED_MM_S:.0} mm/s, short strokes in all directions"
        ));
    }
    match report {
        Some(Ok(text)) => {
            ui.label(RichText::new("Latency estimate").size(20.0).weak());
            ui.label(RichText::new(text).size(26.0).strong());
        }
        Some(Err(e)) => {
            ui.label(RichText::new(format!("No estimate: {e}")).color(widgets::RED));
            ui.label("Continue to let the sweeps estimate it, or discard and try again.");
        }
        None if s.run == RunState::Finished => {
            ui.horizontal(|ui| {
                ui.spinner();
                ui.label("Estimating the latency…");
            });
        }
        None => {}
    }
}

fn numbers(ui: &mut egui::Ui, s: &CaptureState) {
    let speed = s.speed.speed_mm_s;
    let hint = speed_hint(s.capture, speed);
    let colour = match hint {
        SpeedHint::Good => Some(widgets::GREEN),
        SpeedHint::Unknown => None,
        _ => Some(widgets::AMBER),
    };
    let band = if s.capture == Capture::Latency {
        (LATENCY_GOOD_SPEED_MM_S, 600.0)
    } else {
        SWEEP_SPEED_BAND_MM_S
    };
    widgets::big_number(
        ui,
        "Hand speed",
        &speed.map_or("—".into(), |v| format!("{v:.0} mm/s  {}", hint.text())),
        colour,
    );
    let width = ui.available_width();
    widgets::speed_gauge(ui, speed, band, width);
    widgets::speed_trace(ui, &s.speed.trace, band, egui::vec2(width, 90.0));
    ui.add_space(8.0);
    ui.horizontal(|ui| {
        let target = s.capture.target_s();
        let t_colour = (s.elapsed_s >= target).then_some(widgets::GREEN);
        widgets::big_number(
            ui,
            "Elapsed",
            &format!("{:.1} / {target:.1} s", s.elapsed_s),
            t_colour,
        );
        ui.add_space(24.0);
        widgets::big_number(ui, "Points", &format!("{}", s.magnetic_valid), None);
    });
    let target = s.capture.target_s();
    ui.add(egui::ProgressBar::new((s.elapsed_s / target).min(1.0) as f32).desired_width(width));
    if s.capture != Capture::Latency {
        let est = s.estimate.map_or("—".into(), |e| {
            format!("{:.2} mm (degree {})", e.accuracy_mm, e.degree)
        });
        widgets::big_number(ui, "Estimated accuracy", &est, None);
        ui.label(RichText::new(format!("{} calibration pairs so far", s.pairs)).weak());
    }
    ui.label(format!(
        "EM invalid: {} · optical invalid: {} · outside the volume: {}",
        s.magnetic_invalid, s.optical_invalid, s.outside_volume
    ));
    if s.discarded > 0 {
        ui.label(RichText::new(format!("discarded {} time(s)", s.discarded)).weak());
    }
}
