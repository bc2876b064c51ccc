//! Compute and results steps: a spinner while the engine runs off the UI
//! thread; then the engine's warnings (prominent), estimated accuracy,
//! before/after error, latency used, the per-degree cross-validation table
//! and plots with the chosen degree marked, the residual histogram and the
//! residual map over the volume.

use super::{EmcalApp, widgets};
use crate::app::wizard::{Action, Step};
use crate::core::calibration::Calibration;
use crate::core::temporal::LatencyMethod;
use egui::{Align2, FontId, RichText, Sense, Stroke, StrokeKind, pos2, vec2};
use egui_plot::{Bar, BarChart, Legend, Line, Plot, PlotPoints, Points, VLine};

pub(super) fn show(app: &mut EmcalApp, ui: &mut egui::Ui) {
    let Some(w) = app.wizard() else { return };
    let mut actions = Vec::new();
    if w.step() == Step::Compute || w.calibration.is_none() {
        ui.heading("Compute");
        if w.computing {
            ui.horizontal(|ui| {
                ui.spinner();
                ui.label(RichText::new("Fitting the distortion model…").size(22.0));
            });
        } else if let Some(e) = &w.compute_error {
            widgets::alert_frame(ui, true, |ui| {
                ui.label(
                    RichText::new(format!("The fit failed: {e}"))
                        .size(22.0)
                        .color(widgets::RED),
                );
            });
        }
        ui.horizontal(|ui| {
            if !w.computing && ui.button("Compute again").clicked() {
                actions.push(Action::Compute);
            }
            if !w.computing && ui.button("Redo sweeps").clicked() {
                actions.push(Action::RedoSweeps);
            }
        });
    } else if let Some(cal) = &w.calibration {
        ui.horizontal(|ui| {
            ui.heading("Results");
            ui.add_space(20.0);
            if ui.button(RichText::new("Continue").size(24.0)).clicked() {
                actions.push(Action::Continue);
            }
            if ui.button("Verify").clicked() {
                actions.push(Action::Verify);
            }
            if ui.button("Redo sweeps").clicked() {
                actions.push(Action::RedoSweeps);
            }
            ui.label(RichText::new("Enter: continue to save").weak());
        });
        show_calibration(ui, cal);
    }
    for a in actions {
        app.act(a);
    }
}

/// The whole results view of one calibration.
pub fn show_calibration(ui: &mut egui::Ui, cal: &Calibration) {
    let r = &cal.report;
    if !r.warnings.is_empty() {
        widgets::alert_frame(ui, false, |ui| {
            for w in &r.warnings {
                ui.label(
                    RichText::new(format!("Warning: {w}"))
                        .size(20.0)
                        .strong()
                        .color(widgets::AMBER),
                );
            }
        });
    }
    ui.horizontal_wrapped(|ui| {
        widgets::big_number(
            ui,
            "Estimated accuracy",
            &format!(
                "{:.2} mm · {:.2}°",
                r.cv.estimated_accuracy_mm, r.cv.estimated_accuracy_deg
            ),
            Some(widgets::GREEN),
        );
        ui.add_space(30.0);
        widgets::big_number(
            ui,
            "Sweep points: mean error before » after",
            &format!(
                "{:.1} » {:.2} mm",
                r.uncorrected_mean_mm, r.corrected_residual_mean_mm
            ),
            None,
        )
        .on_hover_text(format!(
            "Measured on the calibration points themselves, so 'after' includes their own \
             tracker noise ({:.2} mm RMS per point); the estimated accuracy is for a steady \
             reading, with that noise taken out.",
            r.cv.noise_position_rms_mm
        ));
        ui.add_space(30.0);
        let method = match r.latency.method {
            LatencyMethod::MetalFree => "metal-free recording",
            LatencyMethod::InPlace => "in-place strokes",
            LatencyMethod::FromSweep => "from the sweeps",
            LatencyMethod::Fixed => "given",
        };
        widgets::big_number(
            ui,
            &format!("Latency used ({method})"),
            &format!("{:.1} ± {:.1} ms", r.latency.latency_ms, r.latency.sigma_ms),
            None,
        );
    });
    ui.label(format!(
        "Chosen: position {}, orientation {} · {} pairs ({} per sweep) · coverage {:.0}% · \
         latency implies {:.2} mm",
        r.cv.chosen_position.label(),
        r.cv.chosen_orientation.label(),
        r.points.total,
        r.points
            .per_sweep
            .iter()
            .map(|n| n.to_string())
            .collect::<Vec<_>>()
            .join(" + "),
        100.0 * r.coverage_fraction,
        r.latency.implied_position_error_mm,
    ));
    ui.add_space(8.0);
    ui.columns(2, |cols| {
        let ui = &mut cols[0];
        ui.label(
            RichText::new("Cross-validation per candidate")
                .strong()
                .size(20.0),
        );
        egui::Grid::new("cv-table")
            .striped(true)
            .min_col_width(90.0)
            .show(ui, |ui| {
                ui.label(RichText::new("Candidate").strong());
                ui.label(RichText::new("Position (mm)").strong());
                ui.label(RichText::new("Orientation (°)").strong());
                ui.label("");
                ui.end_row();
                for row in &r.cv.rows {
                    let pos = row.candidate == r.cv.chosen_position;
                    let ori = row.candidate == r.cv.chosen_orientation;
                    let cell = |v: f64, chosen: bool| {
                        let t = RichText::new(format!("{v:.3}"));
                        if chosen {
                            t.strong().color(widgets::GREEN)
                        } else {
                            t
                        }
                    };
                    ui.label(row.candidate.label());
                    ui.label(cell(row.position_mm, pos));
                    ui.label(cell(row.orientation_deg, ori));
                    let mark = match (pos, ori) {
                        (true, true) => "« chosen",
                        (true, false) => "« chosen (position)",
                        (false, true) => "« chosen (orientation)",
                        _ => "",
                    };
                    ui.label(RichText::new(mark).strong().color(widgets::GREEN));
                    ui.end_row();
                }
            });
        let pos: Vec<[f64; 2]> =
            r.cv.rows
                .iter()
                .enumerate()
                .map(|(i, row)| [i as f64, row.position_mm])
                .collect();
        let ori: Vec<[f64; 2]> =
            r.cv.rows
                .iter()
                .enumerate()
                .map(|(i, row)| [i as f64, row.orientation_deg])
                .collect();
        let chosen =
            r.cv.rows
                .iter()
                .position(|row| row.candidate == r.cv.chosen_position)
                .unwrap_or(0) as f64;
        Plot::new("cv-plot")
            .height(200.0)
            .legend(Legend::default())
            .x_axis_label("candidate (table order)")
            .y_axis_label("CV error")
            .allow_drag(false)
            .allow_zoom(false)
            .allow_scroll(false)
            .include_y(0.0)
            .show(ui, |p| {
                p.line(Line::new("position (mm)", PlotPoints::new(pos.clone())));
                p.points(Points::new("", PlotPoints::new(pos)).radius(4.0));
                p.line(Line::new("orientation (°)", PlotPoints::new(ori)));
                p.vline(
                    VLine::new("chosen degree", chosen)
                        .color(widgets::GREEN)
                        .width(2.0),
                );
            });

        let ui = &mut cols[1];
        ui.label(RichText::new("Residuals after correction").strong().size(20.0));
        histogram(ui, cal);
        residual_map(ui, cal);
    });
}

fn histogram(ui: &mut egui::Ui, cal: &Calibration) {
    let after: Vec<f64> = cal
        .residuals
        .iter()
        .map(|r| r.after_mm)
        .filter(|v| v.is_finite())
        .collect();
    let max = after.iter().copied().fold(0.0f64, f64::max).max(1e-3);
    let bins = 20usize;
    let width = max / bins as f64;
    let mut counts = vec![0u32; bins];
    for v in &after {
        let i = ((v / width) as usize).min(bins - 1);
        counts[i] += 1;
    }
    let bars: Vec<Bar> = counts
        .iter()
        .enumerate()
        .map(|(i, &c)| Bar::new((i as f64 + 0.5) * width, c as f64).width(width * 0.9))
        .collect();
    Plot::new("residual-histogram")
        .height(160.0)
        .x_axis_label("|residual| (mm)")
        .y_axis_label("pairs")
        .allow_drag(false)
        .allow_zoom(false)
        .allow_scroll(false)
        .show(ui, |p| {
            p.bar_chart(BarChart::new("residuals", bars).color(widgets::GREEN));
        });
}

/// Where in the volume the residuals are large: x-y scatter coloured by |residual|.
fn residual_map(ui: &mut egui::Ui, cal: &Calibration) {
    let v = cal.report.volume;
    let scale = cal
        .residuals
        .iter()
        .map(|r| r.after_mm)
        .filter(|x| x.is_finite())
        .fold(0.0f64, f64::max)
        .max(0.5);
    // equal axes: one mm is the same length along x and y
    let (sx, sy) = (v.size_mm[0].max(1e-6), v.size_mm[1].max(1e-6));
    // as large as fits (at most 260 px), never below 120 px on its long side
    let fit_w = ui.available_width().min(260.0) as f64;
    let fit_h = (ui.available_height() - 24.0).clamp(120.0, 260.0) as f64;
    let px_per_mm = (fit_w / sx).min(fit_h / sy);
    let (w_px, h_px) = ((sx * px_per_mm) as f32, (sy * px_per_mm) as f32);
    ui.label(format!(
        "Residual map (x-y, all z, {sx:.0} x {sy:.0} mm): green 0 mm to red {scale:.1} mm"
    ));
    let (resp, painter) = ui.allocate_painter(vec2(w_px, h_px), Sense::hover());
    let rect = resp.rect;
    painter.rect_stroke(
        rect,
        2.0,
        ui.visuals().widgets.noninteractive.bg_stroke,
        StrokeKind::Inside,
    );
    let lo = [
        v.centre_mm[0] - 0.5 * v.size_mm[0],
        v.centre_mm[1] - 0.5 * v.size_mm[1],
    ];
    for r in &cal.residuals {
        // where the rod truly was: the volume is physical, and the EM
        // readings are displaced by the very distortion being corrected
        let fx = (r.true_mm[0] - lo[0]) / v.size_mm[0];
        let fy = (r.true_mm[1] - lo[1]) / v.size_mm[1];
        if !(fx.is_finite() && fy.is_finite()) {
            continue;
        }
        let p = pos2(
            rect.left() + fx.clamp(0.0, 1.0) as f32 * w_px,
            rect.bottom() - fy.clamp(0.0, 1.0) as f32 * h_px,
        );
        painter.circle_filled(p, 2.5, widgets::error_colour(r.after_mm, scale));
    }
    painter.text(
        rect.left_top() + vec2(4.0, 2.0),
        Align2::LEFT_TOP,
        format!("{} pairs", cal.residuals.len()),
        FontId::proportional(13.0),
        ui.visuals().weak_text_color(),
    );
    let _ = Stroke::NONE;
}
