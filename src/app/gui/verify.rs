//! Verify step (optional): the corrected EM position of the rod against its
//! optical position, live, with the current error, so the operator can check
//! independent points.

use super::{EmcalApp, widgets};
use crate::app::wizard::Action;
use egui::RichText;

pub(super) fn show(app: &mut EmcalApp, ui: &mut egui::Ui) {
    let Some(w) = app.wizard() else { return };
    let v = &w.verify;
    let mut actions = Vec::new();
    ui.horizontal(|ui| {
        ui.heading("Verify: hold the rod at independent points");
        if ui.button("Finish verify").clicked() {
            actions.push(Action::FinishVerify);
        }
    });
    let mm = |x: Option<f64>| x.map_or("—".to_string(), |x| format!("{x:.2} mm"));
    ui.horizontal_wrapped(|ui| {
        let colour = v.error_mm.map(|e| widgets::error_colour(e, 3.0));
        widgets::big_number(ui, "Error now (corrected)", &mm(v.error_mm), colour);
        ui.add_space(30.0);
        widgets::big_number(ui, "Without correction", &mm(v.uncorrected_error_mm), None);
        ui.add_space(30.0);
        widgets::big_number(ui, "Mean of the last 40", &mm(v.mean_recent_error_mm()), None);
    });
    let p = |x: Option<[f64; 3]>| {
        x.map_or("—".to_string(), |p| {
            format!("{:.1}, {:.1}, {:.1} mm", p[0], p[1], p[2])
        })
    };
    ui.label(RichText::new(format!("corrected EM: {}", p(v.corrected_mm))).size(20.0));
    ui.label(RichText::new(format!("optical:      {}", p(v.optical_mm))).size(20.0));
    match v.inside {
        Some(false) => {
            ui.label(
                RichText::new("outside the calibrated region: the correction is limited")
                    .color(widgets::AMBER),
            );
        }
        Some(true) => {
            ui.label("inside the calibrated region");
        }
        None => {
            ui.label("waiting for samples…");
        }
    }
    for a in actions {
        app.act(a);
    }
}
