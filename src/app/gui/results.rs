//! Compute and results steps: a spinner while the engine runs off the UI
//! thread; then a red banner when the model is no better than no
//! correction, the engine's warnings, estimated accuracy, before/after
//! error, latency used, the cross-validation table and plots (position in
//! mm and orientation in degrees on their own axes) with the chosen model
//! marked and why, the residual histogram (outliers counted, not scaling
//! the bars), the residual map over the volume and the distortion picture
//! ([`super::distortion`]).

use super::{EmcalApp, widgets};
use crate::app::wizard::{Action, Step, latency_method_text, no_better_than_uncorrected};
use crate::core::calibration::Calibration;
use crate::core::selection::{CvReport, SelectionOptions};
use egui::{Color32, RichText, Sense, StrokeKind, pos2, vec2};
use egui_plot::{Bar, BarChart, Corner, Legend, Line, Plot, PlotPoints, Points, VLine};

pub(super) fn show(app: &mut EmcalApp, ui: &mut egui::Ui) {
    let Some(w) = app.wizard() else { return };
    let mut actions = Vec::new();
    if w.step() == Step::Compute || w.calibration.is_none() {
        ui.heading("Compute");
        if w.computing() {
            ui.horizontal(|ui| {
                ui.spinner();
                ui.label(RichText::new("Fitting the distortion model…").size(22.0));
            });
        } else if let Some(e) = w.compute_error() {
            widgets::alert_frame(ui, true, |ui| {
                ui.label(
                    RichText::new(format!("The fit failed: {e}"))
                        .size(22.0)
                        .color(widgets::RED),
                );
            });
        }
        ui.horizontal(|ui| {
            if !w.computing() && ui.button("Compute again").clicked() {
                actions.push(Action::Compute);
            }
            if !w.computing() && ui.button("Redo sweeps").clicked() {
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
        ui.add_space(12.0);
        match &w.distortion {
            Some(maps) => {
                let scroll = app.config().demo == Some(super::Demo::Distortion);
                super::distortion::show(ui, &cal.model, maps, scroll);
            }
            None => {
                ui.horizontal(|ui| {
                    ui.spinner();
                    ui.label("Drawing the distortion picture…");
                });
            }
        }
    }
    for a in actions {
        app.act(a);
    }
}

/// One row of the cross-validation table, whatever the report keys its
/// rows by (a polynomial degree today; a model family with its
/// hyper-parameters later): a label and the held-out errors.
#[derive(Debug, Clone, PartialEq)]
pub struct CvRowView {
    pub label: String,
    /// Position on the plots' x axis (the row's index, or the degree).
    pub x: f64,
    pub position_mm: f64,
    pub orientation_deg: f64,
    pub chosen_position: bool,
    pub chosen_orientation: bool,
}

/// The adapter from the core's CV report to the rows shown.
pub fn cv_rows(cv: &CvReport) -> Vec<CvRowView> {
    cv.rows
        .iter()
        .enumerate()
        .map(|(i, r)| CvRowView {
            label: r.candidate.label(),
            x: i as f64,
            position_mm: r.position_mm,
            orientation_deg: r.orientation_deg,
            chosen_position: r.candidate == cv.chosen_position,
            chosen_orientation: r.candidate == cv.chosen_orientation,
        })
        .collect()
}

/// What the estimate says of the set-up's own error (`share_mm` of it
/// over the volume; 0 when its standard errors are unknown), which no
/// held-out point can show.
pub fn setup_share_text(share_mm: f64) -> String {
    if share_mm > 0.0 {
        format!(
            "The estimate includes the set-up's own error: {share_mm:.2} mm over the volume, from its standard errors."
        )
    } else {
        "The estimate leaves out the set-up's own error, which no held-out point shows: the rig step \
         (or a set-up file with its uncertainty) adds it."
            .to_string()
    }
}

/// Why the chosen position model won, in plain words.
pub fn choice_reason(rows: &[CvRowView]) -> Option<String> {
    let chosen = rows.iter().find(|r| r.chosen_position)?;
    let best = rows
        .iter()
        .filter(|r| r.position_mm.is_finite())
        .min_by(|a, b| a.position_mm.total_cmp(&b.position_mm))?;
    let tol = SelectionOptions::default().tie_tolerance;
    Some(if best.label == chosen.label {
        format!(
            "{} chosen for position: the smallest cross-validated error ({:.3} mm).",
            chosen.label, chosen.position_mm
        )
    } else {
        format!(
            "{} chosen for position ({:.3} mm) over {} ({:.3} mm): within {:.0}% of the best, \
             the simpler model wins (it extrapolates more gently and needs fewer points).",
            chosen.label,
            chosen.position_mm,
            best.label,
            best.position_mm,
            100.0 * tol
        )
    })
}

/// The whole results view of one calibration.
pub fn show_calibration(ui: &mut egui::Ui, cal: &Calibration) {
    let r = &cal.report;
    if let Some((cv_mm, uncorrected_mm)) = no_better_than_uncorrected(r) {
        widgets::alert_frame(ui, true, |ui| {
            ui.label(
                RichText::new(format!(
                    "This model is no better than no correction: cross-validated error {cv_mm:.2} mm \
                     against {uncorrected_mm:.2} mm uncorrected."
                ))
                .size(24.0)
                .strong()
                .color(widgets::RED),
            );
            ui.label(
                RichText::new(
                    "Check the recordings (a latency or metal-free file given as a sweep? the rod \
                     held still?) and redo the sweeps. Saving it needs an explicit yes.",
                )
                .size(18.0),
            );
        });
    }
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
    let bad = no_better_than_uncorrected(r).is_some();
    ui.horizontal_wrapped(|ui| {
        widgets::big_number(
            ui,
            "Estimated accuracy",
            &format!(
                "{:.2} mm · {:.2}°",
                r.cv.estimated_accuracy_mm, r.cv.estimated_accuracy_deg
            ),
            Some(if bad { widgets::RED } else { widgets::GREEN }),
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
        widgets::big_number(
            ui,
            &format!("Latency used ({})", latency_method_text(r.latency.method)),
            &format!("{:.1} ± {:.1} ms", r.latency.latency_ms, r.latency.sigma_ms),
            None,
        );
    });
    if cal.model.region.has_error_map() {
        ui.label(RichText::new(setup_share_text(cal.model.region.setup_error_mm())).size(16.0));
    }
    let rows = cv_rows(&r.cv);
    ui.label(format!(
        "Chosen: position {}, orientation {} · {} pairs ({} per sweep) · coverage {:.0}% (both \
         sweeps; share of the volume surrounded by data, as shown live) · latency implies {:.2} mm",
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
    if let Some(why) = choice_reason(&rows) {
        ui.label(RichText::new(why).size(18.0));
    }
    ui.add_space(8.0);
    ui.columns(2, |cols| {
        let ui = &mut cols[0];
        ui.label(RichText::new("Cross-validation").strong().size(20.0));
        cv_table(ui, &rows);
        cv_plots(ui, &rows);

        let ui = &mut cols[1];
        ui.label(RichText::new("Residuals after correction").strong().size(20.0));
        histogram(ui, cal);
        residual_map(ui, cal);
    });
}

fn cv_table(ui: &mut egui::Ui, rows: &[CvRowView]) {
    egui::Grid::new("cv-table")
        .striped(true)
        .min_col_width(90.0)
        .show(ui, |ui| {
            ui.label(RichText::new("Model").strong());
            ui.label(RichText::new("Position (mm)").strong());
            ui.label(RichText::new("Orientation (°)").strong());
            ui.label("");
            ui.end_row();
            for row in rows {
                let cell = |v: f64, chosen: bool| {
                    let t = RichText::new(format!("{v:.3}"));
                    if chosen {
                        t.strong().color(widgets::GREEN)
                    } else {
                        t
                    }
                };
                ui.label(&row.label);
                ui.label(cell(row.position_mm, row.chosen_position));
                ui.label(cell(row.orientation_deg, row.chosen_orientation));
                let mark = match (row.chosen_position, row.chosen_orientation) {
                    (true, true) => "« chosen",
                    (true, false) => "« chosen (position)",
                    (false, true) => "« chosen (orientation)",
                    _ => "",
                };
                ui.label(RichText::new(mark).strong().color(widgets::GREEN));
                ui.end_row();
            }
        });
}

const POSITION_COLOUR: Color32 = Color32::from_rgb(60, 140, 230);
const ORIENTATION_COLOUR: Color32 = Color32::from_rgb(200, 110, 220);

/// Position and orientation CV errors, each on its own plot and unit, the
/// markers in the lines' colours, the legend in a corner away from the data.
fn cv_plots(ui: &mut egui::Ui, rows: &[CvRowView]) {
    let w = (ui.available_width() - 10.0) / 2.0;
    let chosen_x = |f: fn(&CvRowView) -> bool| rows.iter().find(|r| f(r)).map(|r| r.x);
    ui.horizontal(|ui| {
        for (id, name, unit, colour, value, chosen) in [
            (
                "cv-position",
                "position",
                "mm",
                POSITION_COLOUR,
                (|r: &CvRowView| r.position_mm) as fn(&CvRowView) -> f64,
                chosen_x(|r| r.chosen_position),
            ),
            (
                "cv-orientation",
                "orientation",
                "°",
                ORIENTATION_COLOUR,
                |r: &CvRowView| r.orientation_deg,
                chosen_x(|r| r.chosen_orientation),
            ),
        ] {
            let pts: Vec<[f64; 2]> = rows
                .iter()
                .map(|r| [r.x, value(r)])
                .filter(|p| p[1].is_finite())
                .collect();
            ui.vertical(|ui| {
                ui.set_width(w);
                Plot::new(id)
                    .height(190.0)
                    .width(w)
                    .legend(Legend::default().position(Corner::RightTop))
                    .x_axis_label("candidate (table order)")
                    .y_axis_label(format!("CV {name} error ({unit})"))
                    .y_axis_min_width(36.0)
                    .allow_drag(false)
                    .allow_zoom(false)
                    .allow_scroll(false)
                    .include_y(0.0)
                    .show(ui, |p| {
                        p.line(
                            Line::new(format!("{name} ({unit})"), PlotPoints::new(pts.clone())).color(colour),
                        );
                        p.points(
                            Points::new(format!("{name} ({unit})"), PlotPoints::new(pts))
                                .radius(4.0)
                                .color(colour),
                        );
                        if let Some(x) = chosen {
                            p.vline(VLine::new("chosen", x).color(widgets::GREEN).width(2.0));
                        }
                    });
            });
        }
    });
}

/// The value below which `q` of the finite values lie.
fn quantile(values: &[f64], q: f64) -> Option<f64> {
    let mut v: Vec<f64> = values.iter().copied().filter(|x| x.is_finite()).collect();
    if v.is_empty() {
        return None;
    }
    v.sort_by(f64::total_cmp);
    let i = ((v.len() - 1) as f64 * q.clamp(0.0, 1.0)).round() as usize;
    v.get(i).copied()
}

fn histogram(ui: &mut egui::Ui, cal: &Calibration) {
    let after: Vec<f64> = cal
        .residuals
        .iter()
        .map(|r| r.after_mm)
        .filter(|v| v.is_finite())
        .collect();
    // the bars span 99% of the pairs: one far outlier does not squash them
    let top = quantile(&after, 0.99).unwrap_or(1.0).max(1e-3);
    let bins = 20usize;
    let width = top / bins as f64;
    let mut counts = vec![0u32; bins];
    let mut beyond = 0usize;
    let mut max_beyond = 0.0f64;
    for v in &after {
        if *v > top {
            beyond += 1;
            max_beyond = max_beyond.max(*v);
            continue;
        }
        let i = ((v / width) as usize).min(bins - 1);
        counts[i] += 1;
    }
    let bars: Vec<Bar> = counts
        .iter()
        .enumerate()
        .map(|(i, &c)| Bar::new((i as f64 + 0.5) * width, c as f64).width(width * 0.9))
        .collect();
    Plot::new("residual-histogram")
        .height(170.0)
        .x_axis_label("|residual| (mm)")
        .y_axis_label("pairs")
        .y_axis_min_width(44.0)
        .allow_drag(false)
        .allow_zoom(false)
        .allow_scroll(false)
        .include_y(0.0)
        .include_y(counts.iter().copied().max().unwrap_or(1) as f64 * 1.1)
        .show(ui, |p| {
            p.bar_chart(BarChart::new("residuals", bars).color(widgets::GREEN));
        });
    if beyond > 0 {
        ui.label(
            RichText::new(format!(
                "{beyond} pair(s) beyond {top:.1} mm, not drawn (largest {max_beyond:.1} mm)"
            ))
            .color(widgets::AMBER),
        );
    }
}

/// Where in the volume the residuals are large: x-y scatter coloured by
/// |residual|, the colour scale up to the 95th percentile (outliers red).
fn residual_map(ui: &mut egui::Ui, cal: &Calibration) {
    let v = cal.report.volume;
    let after: Vec<f64> = cal.residuals.iter().map(|r| r.after_mm).collect();
    let scale = quantile(&after, 0.95).unwrap_or(0.5).max(0.5);
    // equal axes: one mm is the same length along x and y
    let (sx, sy) = (v.size_mm[0].max(1e-6), v.size_mm[1].max(1e-6));
    ui.label(format!(
        "Residual map (x-y, all z, {sx:.0} x {sy:.0} mm, {} pairs): green 0 mm to red {scale:.1} mm and above",
        cal.residuals.len()
    ));
    let fit_w = ui.available_width() as f64;
    // at least 300 px (the panel scrolls): on a full screen the space left
    // under the histogram gave the map a third of the panel's width
    let fit_h = (ui.available_height() - 28.0).clamp(300.0, 420.0) as f64;
    let px_per_mm = (fit_w / sx).min(fit_h / sy);
    let (w_px, h_px) = ((sx * px_per_mm) as f32, (sy * px_per_mm) as f32);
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
    // (under the map, not over its points)
    ui.label(RichText::new("x to the right, y up").weak());
}

#[cfg(test)]
mod tests {
    use super::*;

    fn row(label: &str, x: f64, p: f64, chosen: bool) -> CvRowView {
        CvRowView {
            label: label.into(),
            x,
            position_mm: p,
            orientation_deg: 0.0,
            chosen_position: chosen,
            chosen_orientation: false,
        }
    }

    #[test]
    fn the_reason_names_the_best_when_a_simpler_model_wins() {
        let rows = [
            row("degree 2", 2.0, 2.567, true),
            row("degree 3", 3.0, 2.530, false),
        ];
        let why = choice_reason(&rows).unwrap();
        assert!(
            why.contains("degree 2") && why.contains("degree 3") && why.contains("2.530"),
            "{why}"
        );
        let rows = [
            row("degree 3", 3.0, 2.530, true),
            row("degree 2", 2.0, 2.6, false),
        ];
        assert!(choice_reason(&rows).unwrap().contains("smallest"));
    }

    #[test]
    fn quantiles_of_a_ramp() {
        let v: Vec<f64> = (0..=100).map(f64::from).collect();
        assert_eq!(quantile(&v, 0.99), Some(99.0));
        assert_eq!(quantile(&v, 0.0), Some(0.0));
        assert_eq!(quantile(&[], 0.5), None);
    }
}
