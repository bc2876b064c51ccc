//! The capture steps: the optional latency strokes (guided "faster" /
//! "good", stopping by themselves at their target, then the estimate with
//! its uncertainty and implied error, large) and the sweeps V and V'
//! (coverage map of both sweeps together, the "done" cue from coverage and
//! the running estimate, speed gauge and trace, elapsed time, point count,
//! drop-out and device warnings, and start / pause / stop / discard with
//! keyboard shortcuts).

use super::{EmcalApp, widgets};
use crate::app::wizard::coverage::{COMBINED_DONE_COVERAGE, SWEEP_DONE_COVERAGE};
use crate::app::wizard::{
    Action, Capture, CaptureState, LATENCY_GOOD_SPEED_MM_S, RunState, SWEEP_SPEED_BAND_MM_S, SpeedHint, Step,
    Wizard, latency_method_text, speed_hint,
};
use egui::RichText;

pub(super) fn show(app: &mut EmcalApp, ui: &mut egui::Ui) {
    let Some(session) = app.session() else { return };
    let w = &session.wizard;
    let step = w.step();
    let Some(c) = w.capture_of_step() else { return };
    let title = match c {
        Capture::Latency | Capture::Rig => "Latency: quick back-and-forth strokes in place",
        Capture::V => "Sweep V: sweep the rod through the whole volume",
        Capture::W => "Sweep V': sweep again, along a different path",
    };
    ui.heading(title);
    let mut actions = Vec::new();
    let state = w.current_capture();
    let run = state.map_or(RunState::Ready, |s| s.run);
    widgets::device_trouble(ui, &w.device_trouble());
    let dropouts = w.dropouts();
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
        if step == Step::Latency && ui.button(big("Skip latency")).clicked() {
            actions.push(Action::SkipLatency);
        }
        if run == RunState::Finished && ui.button(big("Continue")).clicked() {
            actions.push(Action::Continue);
        }
        ui.label(
            RichText::new(match step {
                Step::Latency => "Space: start/pause · Enter: stop, then continue · Del: discard · K: skip",
                _ => "Space: start/pause · Enter: stop, then continue · Del: discard",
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
    if let Some(cue) = w.done_cue()
        && run != RunState::Ready
    {
        if cue.done {
            widgets::alert_frame_ok(ui, |ui| {
                ui.label(
                    RichText::new(format!("Done: {}", cue.text))
                        .size(26.0)
                        .strong()
                        .color(widgets::GREEN),
                );
            });
        } else if run != RunState::Finished {
            ui.label(RichText::new(&cue.text).size(22.0).color(widgets::AMBER));
        }
    }
    ui.add_space(6.0);

    if let Some(s) = state {
        ui.columns(2, |cols| {
            let left = &mut cols[0];
            if c == Capture::Latency {
                latency_panel(left, w, s);
            } else {
                coverage_panel(left, w, s);
            }
            let right = &mut cols[1];
            if c == Capture::Latency && s.run == RunState::Finished {
                latency_result(right, w);
            } else {
                numbers(right, w, s);
            }
        });
    }
    for a in actions {
        app.act(a);
    }
}

fn coverage_panel(ui: &mut egui::Ui, w: &Wizard, s: &CaptureState) {
    let pct = |f: f64| format!("{:.0}%", 100.0 * f);
    match s.capture {
        Capture::W => {
            ui.label(
                RichText::new(format!(
                    "Coverage: both sweeps {} · sweep V' alone {}",
                    pct(w.both.fraction),
                    pct(s.coverage_fraction())
                ))
                .size(24.0)
                .strong(),
            );
            ui.label(
                RichText::new(format!(
                    "done at {} together and {} per sweep; the map shows both sweeps",
                    pct(COMBINED_DONE_COVERAGE),
                    pct(SWEEP_DONE_COVERAGE)
                ))
                .weak(),
            );
        }
        _ => {
            ui.label(
                RichText::new(format!("Coverage {}", pct(s.coverage_fraction())))
                    .size(24.0)
                    .strong(),
            );
            ui.label(RichText::new(format!("done at {}", pct(SWEEP_DONE_COVERAGE))).weak());
        }
    }
    ui.label(
        RichText::new("coverage = share of the volume surrounded by data, counted as in the report").weak(),
    );
    let cells = if s.capture == Capture::W {
        &w.both.cells_inside
    } else {
        &s.live.cells_inside
    };
    let Some(grid) = w.combined_grid() else { return };
    let h = ui.available_height().clamp(220.0, 480.0);
    widgets::coverage_map(ui, &grid, cells, s.tool_position_mm, h);
    widgets::coverage_legend(ui);
}

fn latency_panel(ui: &mut egui::Ui, w: &Wizard, s: &CaptureState) {
    let hint = speed_hint(Capture::Latency, s.speed.speed_mm_s);
    let colour = match hint {
        SpeedHint::Good => widgets::GREEN,
        SpeedHint::Unknown => ui.visuals().weak_text_color(),
        _ => widgets::AMBER,
    };
    match s.run {
        RunState::Running => {
            ui.label(RichText::new(hint.text()).size(64.0).strong().color(colour));
            ui.label(format!(
                "aim above {LATENCY_GOOD_SPEED_MM_S:.0} mm/s, short strokes in all directions; \
                 the recording stops by itself after {:.0} s",
                Capture::Latency.target_s()
            ));
        }
        RunState::Finished => {
            ui.label(RichText::new("Strokes recorded").size(40.0).strong());
            ui.label(format!(
                "{:.1} s, {} EM samples; hold the rod still again",
                s.elapsed_s, s.magnetic_valid
            ));
        }
        _ => {
            ui.label(
                RichText::new("Press Start, then make quick short strokes in place")
                    .size(26.0)
                    .strong(),
            );
        }
    }
    let _ = w;
}

/// The latency result, large: it replaces the live numbers once recorded.
fn latency_result(ui: &mut egui::Ui, w: &Wizard) {
    match &w.latency_report {
        Some(Ok(r)) => {
            ui.label(
                RichText::new(format!("Latency estimate ({})", latency_method_text(r.method)))
                    .size(22.0)
                    .weak(),
            );
            ui.label(
                RichText::new(format!("{:.1} ms ± {:.1} ms", r.latency_ms, r.sigma_ms))
                    .size(56.0)
                    .strong()
                    .color(if r.identifiable {
                        widgets::GREEN
                    } else {
                        widgets::AMBER
                    }),
            );
            ui.label(
                RichText::new(format!(
                    "the uncertainty means up to {:.2} mm at {:.0} mm/s{}",
                    r.implied_position_error_mm,
                    r.speed_mm_s,
                    if r.identifiable {
                        ""
                    } else {
                        " (the lag is not pinned down: faster strokes help)"
                    }
                ))
                .size(20.0),
            );
            ui.add_space(10.0);
            ui.label(RichText::new("Continue (Enter) to sweep V").size(24.0).strong());
        }
        Some(Err(e)) => {
            ui.label(
                RichText::new(format!("No estimate: {e}"))
                    .size(22.0)
                    .color(widgets::RED),
            );
            ui.label(
                RichText::new("Continue to let the sweeps estimate it, or discard and try again.").size(20.0),
            );
        }
        None => {
            ui.horizontal(|ui| {
                ui.spinner();
                ui.label(RichText::new("Estimating the latency…").size(24.0));
            });
        }
    }
}

fn numbers(ui: &mut egui::Ui, w: &Wizard, s: &CaptureState) {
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
        widgets::big_number(
            ui,
            "Elapsed",
            &format!("{:.1} s (about {target:.0} s)", s.elapsed_s),
            None,
        );
        ui.add_space(24.0);
        widgets::big_number(ui, "Points", &format!("{}", s.magnetic_valid), None);
    });
    match s.capture {
        Capture::Latency | Capture::Rig => {}
        Capture::V => {
            widgets::big_number(ui, "Estimated accuracy", "after sweep V'", None);
            ui.label(
                RichText::new(
                    "Scored as the final result is (each sweep predicts the other), so it needs both sweeps.",
                )
                .weak(),
            );
        }
        Capture::W => {
            let stable = s.estimate_stable();
            let text = match s.estimate {
                Some(e) if e.no_better => format!("{:.2} mm: no better than uncorrected", e.accuracy_mm),
                Some(e) => format!(
                    "{:.2} mm (degree {}){}",
                    e.accuracy_mm,
                    e.degree,
                    if stable { "" } else { " settling…" }
                ),
                None => "— (needs more of sweep V')".into(),
            };
            let colour = s.estimate.map(|e| {
                if e.no_better {
                    widgets::RED
                } else if stable {
                    widgets::GREEN
                } else {
                    widgets::AMBER
                }
            });
            widgets::big_number(
                ui,
                "Estimated accuracy (final scoring, data so far)",
                &text,
                colour,
            );
            if let Some(e) = s.estimate {
                ui.label(
                    RichText::new(format!(
                        "{} calibration pairs; as at {:.1} s of sweep V'",
                        e.points, e.at_elapsed_s
                    ))
                    .weak(),
                );
            }
        }
    }
    ui.label(format!(
        "EM invalid: {} · optical invalid: {} · outside the volume: {}",
        s.magnetic_invalid, s.optical_invalid, s.outside_volume
    ));
    if s.discarded > 0 {
        ui.label(RichText::new(format!("discarded {} time(s)", s.discarded)).weak());
    }
    let _ = w;
}
