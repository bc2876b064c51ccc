//! Verify step (optional): the corrected EM position of the rod against its
//! optical position, live, with the current error; points are captured by
//! themselves when the rod is held still (one per place), listed in a
//! table, and saved with the model. The stale-calibration alarm's status
//! is shown under the numbers.

use super::{EmcalApp, widgets};
use crate::app::wizard::Action;
use crate::app::wizard::verify::{MOVE_AWAY_MM, STILL_S};
use crate::core::alarm::{AlarmState, AlarmStatus};
use egui::RichText;

pub(super) fn show(app: &mut EmcalApp, ui: &mut egui::Ui) {
    let Some(w) = app.wizard() else { return };
    let v = &w.verify;
    let mut actions = Vec::new();
    ui.horizontal(|ui| {
        ui.heading("Verify: hold the rod still at independent points");
        if ui.button(RichText::new("Finish verify").size(22.0)).clicked() {
            actions.push(Action::FinishVerify);
        }
    });
    ui.label(
        RichText::new(format!(
            "Hold the rod still for {STILL_S:.0} s: a point is captured by itself. Then move at least \
             {MOVE_AWAY_MM:.0} mm to the next place. The points are saved with the model."
        ))
        .size(18.0),
    );
    let mm = |x: Option<f64>| x.map_or("—".to_string(), |x| format!("{x:.2} mm"));
    ui.horizontal_wrapped(|ui| {
        let colour = v.error_mm.map(|e| widgets::error_colour(e, 3.0));
        widgets::big_number(ui, "Error now (corrected)", &mm(v.error_mm), colour);
        ui.add_space(30.0);
        widgets::big_number(ui, "Without correction", &mm(v.uncorrected_error_mm), None);
        ui.add_space(30.0);
        widgets::big_number(ui, "Points captured", &v.points.len().to_string(), None);
    });
    match (v.inside, v.still) {
        (None, _) => {
            ui.label("waiting for samples…");
        }
        (Some(false), _) => {
            ui.label(
                RichText::new("outside the calibrated region: the correction is limited")
                    .color(widgets::AMBER),
            );
        }
        (Some(true), true) => {
            ui.label(RichText::new("still: captured here").color(widgets::GREEN));
        }
        (Some(true), false) => {
            ui.label("inside the calibrated region");
        }
    }
    if let Some(a) = v.alarm {
        alarm_line(ui, &a);
    }
    if !v.points.is_empty() {
        ui.add_space(8.0);
        egui::Grid::new("verify-points")
            .striped(true)
            .min_col_width(80.0)
            .show(ui, |ui| {
                for h in [
                    "Point",
                    "Optical x, y, z (mm)",
                    "Error corrected (mm)",
                    "Uncorrected (mm)",
                    "Inside",
                ] {
                    ui.label(RichText::new(h).strong());
                }
                ui.end_row();
                for (i, p) in v.points.iter().enumerate() {
                    ui.label((i + 1).to_string());
                    ui.label(format!(
                        "{:.1}, {:.1}, {:.1}",
                        p.optical_mm[0], p.optical_mm[1], p.optical_mm[2]
                    ));
                    ui.label(RichText::new(format!("{:.2}", p.error_mm)).strong());
                    ui.label(format!("{:.2}", p.uncorrected_error_mm));
                    ui.label(if p.inside { "yes" } else { "no" });
                    ui.end_row();
                }
            });
        let n = v.points.len() as f64;
        ui.label(format!(
            "mean over {} point(s): {:.2} mm corrected, {:.2} mm uncorrected",
            v.points.len(),
            v.points.iter().map(|p| p.error_mm).sum::<f64>() / n,
            v.points.iter().map(|p| p.uncorrected_error_mm).sum::<f64>() / n
        ));
    }
    for a in actions {
        app.act(a);
    }
}

/// The stale-calibration alarm: "calibration holds: residual X mm vs
/// expected Y mm" in green, a red banner when it is stale, an amber one
/// when the correction is poor where the rod is while the witness holds.
fn alarm_line(ui: &mut egui::Ui, a: &AlarmStatus) {
    let text = RichText::new(a.describe()).size(20.0);
    match a.state {
        AlarmState::Waiting => {
            ui.label(text);
        }
        AlarmState::Holds => {
            ui.label(text.color(widgets::GREEN));
        }
        AlarmState::Stale => widgets::alert_frame(ui, true, |ui| {
            ui.label(text.strong().color(widgets::RED));
            ui.label(
                "The corrected EM positions no longer agree with the optical ones as the model \
                 promised: something changed (bed, metal, transmitter). Recalibrate.",
            );
        }),
        AlarmState::Local => widgets::alert_frame(ui, false, |ui| {
            ui.label(text.strong().color(widgets::AMBER));
            ui.label(
                "The witness receiver has not moved, so the field is most likely as it was at \
                 calibration and the model corrects worse here than it promised (a sharp spot of \
                 the field, or a rod orientation the sweeps did not show): trust positions here \
                 less. If this shows wherever the rod goes, something changed near the volume but \
                 away from the witness: recalibrate.",
            );
        }),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use egui_kittest::Harness;
    use egui_kittest::kittest::Queryable;

    /// Which of `texts` the alarm line shows for `status`.
    fn shows(status: AlarmStatus, texts: &[&str]) -> Vec<bool> {
        let mut h = Harness::new_ui(move |ui| alarm_line(ui, &status));
        h.run();
        texts
            .iter()
            .map(|t| h.query_by_label_contains(t).is_some())
            .collect()
    }

    #[test]
    fn a_local_excess_is_an_amber_warning_not_a_call_to_recalibrate() {
        let status = |state| AlarmStatus {
            state,
            residual_mm: 36.0,
            expected_mm: 9.5,
            ratio: 2.1,
            ..AlarmStatus::default()
        };
        let texts = [
            "correction poor here: residual 36.0 mm vs expected 9.5 mm",
            "witness receiver has not moved",
            "STALE calibration: residual 36.0 mm",
            "Recalibrate.",
            "wherever the rod goes",
        ];
        assert_eq!(
            shows(status(AlarmState::Local), &texts),
            [true, true, false, false, true]
        );
        assert_eq!(
            shows(status(AlarmState::Stale), &texts),
            [false, false, true, true, false]
        );
    }
}
