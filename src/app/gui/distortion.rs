//! The distortion picture of the results step: one z layer of the target
//! volume at a time, coloured by the size of the position correction (with
//! arrows of its x-y part), the orientation correction or the expected
//! error, the region guard's inside/outside outline on top, a colour legend
//! with units, and the exact values under the pointer (the model evaluated
//! for the reading taken there). The grids come ready from the wizard
//! ([`crate::core::distortion::DistortionMaps`], computed once per result);
//! a frame only paints them.

use crate::core::distortion::{DistortionMaps, PointCorrection, Quantity, ramp_colour};
use crate::core::model::DistortionModel;
use egui::{Align2, Color32, FontId, Pos2, Rect, RichText, Sense, Stroke, StrokeKind, pos2, vec2};

/// The accessible name of the map (tests hover it by this name).
pub const MAP_LABEL: &str = "Distortion map";

/// Which layer and quantity are shown (kept in egui's memory).
#[derive(Debug, Clone, Copy, PartialEq)]
struct ViewState {
    layer: usize,
    quantity: Quantity,
}

impl Default for ViewState {
    fn default() -> Self {
        Self {
            layer: 0,
            quantity: Quantity::Position,
        }
    }
}

fn colour(rgb: [u8; 3]) -> Color32 {
    Color32::from_rgb(rgb[0], rgb[1], rgb[2])
}

/// The text of the readout for one point (also what tests read back).
pub fn readout(p: &PointCorrection) -> String {
    let c = p.correction_mm;
    let m = p.reading_mm;
    format!(
        "At x {:.1}, y {:.1}, z {:.1} mm (EM reads {:.1}, {:.1}, {:.1}) · {}\nposition correction \
         {:.2} mm (dx {:.2}, dy {:.2}, dz {:.2}) · orientation correction {:.2}° · expected error {}",
        p.true_mm[0],
        p.true_mm[1],
        p.true_mm[2],
        m[0],
        m[1],
        m[2],
        if p.inside {
            "inside (interpolated)"
        } else {
            "outside (held at the region's edge)"
        },
        p.magnitude_mm(),
        c[0],
        c[1],
        c[2],
        p.orientation_deg,
        if p.expected_error_mm.is_finite() {
            format!("{:.2} mm", p.expected_error_mm)
        } else {
            "n/a".into()
        }
    )
}

/// The whole picture; `scroll_into_view` brings it on screen (demo mode).
pub(super) fn show(
    ui: &mut egui::Ui,
    model: &DistortionModel,
    maps: &DistortionMaps,
    scroll_into_view: bool,
) {
    let id = egui::Id::unique("emcal-distortion-view");
    let mut view: ViewState = ui.data(|d| d.get_temp(id)).unwrap_or_default();
    view.layer = view.layer.min(maps.layers.len().saturating_sub(1));
    let heading = ui.label(
        RichText::new("Distortion over the target volume")
            .strong()
            .size(20.0),
    );
    if scroll_into_view {
        heading.scroll_to_me(Some(egui::Align::TOP));
    }
    let Some(layer) = maps.layers.get(view.layer) else {
        ui.label("No target volume to draw.");
        return;
    };
    ui.horizontal_wrapped(|ui| {
        ui.label("Layer:");
        for (i, l) in maps.layers.iter().enumerate() {
            if ui
                .selectable_label(view.layer == i, format!("z = {:.0} mm", l.z_mm))
                .clicked()
            {
                view.layer = i;
            }
        }
        ui.add_space(16.0);
        ui.label("Show:");
        for q in Quantity::ALL {
            if ui.selectable_label(view.quantity == q, q.short()).clicked() {
                view.quantity = q;
            }
        }
    });
    let q = view.quantity;
    let scale = maps.scale_max(q);
    let v = maps.volume;
    let (sx, sy) = (v.size_mm[0].max(1e-6), v.size_mm[1].max(1e-6));
    let legend_w = 150.0;
    let fit_w = (ui.available_width() - legend_w - 20.0).clamp(200.0, 620.0) as f64;
    let px_per_mm = (fit_w / sx).min(410.0 / sy);
    let size = vec2((sx * px_per_mm) as f32, (sy * px_per_mm) as f32);
    let mut hovered = None;
    ui.horizontal(|ui| {
        let (resp, painter) = ui.allocate_painter(size, Sense::hover());
        resp.widget_info(|| egui::WidgetInfo::labeled(egui::Role::Image, true, MAP_LABEL));
        let rect = resp.rect;
        // arrows by the edge stay on the map
        let painter = painter.with_clip_rect(rect.intersect(painter.clip_rect()));
        let lo = maps.origin_mm();
        let to_px = |p: [f64; 2]| {
            pos2(
                rect.left() + ((p[0] - lo[0]) * px_per_mm) as f32,
                rect.bottom() - ((p[1] - lo[1]) * px_per_mm) as f32,
            )
        };
        let bg = ui.visuals().extreme_bg_color;
        let [nx, _] = maps.cells;
        for (i, c) in layer.cells.iter().enumerate() {
            let corner = maps.cell_corner_mm(i % nx, i / nx);
            let a = to_px(corner);
            let b = to_px([corner[0] + maps.cell_mm[0], corner[1] + maps.cell_mm[1]]);
            let mut fill = colour(ramp_colour(c.value(q) / scale));
            if !c.inside {
                fill = fill.lerp_to_gamma(bg, 0.55);
            }
            painter.rect_filled(Rect::from_two_pos(a, b), 0.0, fill);
        }
        for (stroke_colour, width) in [(Color32::BLACK, 3.5), (Color32::WHITE, 1.8)] {
            for s in maps.outline(view.layer) {
                painter.line_segment([to_px(s[0]), to_px(s[1])], Stroke::new(width, stroke_colour));
            }
        }
        if q == Quantity::Position {
            let arrows = maps.arrows(view.layer, 4);
            for (stroke_colour, width) in [(Color32::BLACK, 3.0), (Color32::WHITE, 1.3)] {
                for a in &arrows {
                    for s in a.strokes() {
                        let pts: Vec<Pos2> = s.into_iter().map(to_px).collect();
                        painter.line(pts, Stroke::new(width, stroke_colour));
                    }
                }
            }
        }
        painter.rect_stroke(
            rect,
            0.0,
            ui.visuals().widgets.noninteractive.bg_stroke,
            StrokeKind::Outside,
        );
        painter.text(
            rect.left_bottom() + vec2(4.0, -2.0),
            Align2::LEFT_BOTTOM,
            format!("x to the right, y up · {sx:.0} x {sy:.0} mm"),
            FontId::proportional(13.0),
            Color32::WHITE,
        );
        if let Some(p) = resp.hover_pos() {
            let x = lo[0] + f64::from(p.x - rect.left()) / px_per_mm;
            let y = lo[1] + f64::from(rect.bottom() - p.y) / px_per_mm;
            let value = PointCorrection::at_place(model, [x, y, layer.z_mm]);
            painter.circle_stroke(p, 5.0, Stroke::new(2.0, Color32::WHITE));
            hovered = Some(value);
        }
        legend(ui, q, scale, size.y);
    });
    let text = match &hovered {
        Some(p) => readout(p),
        None => format!(
            "Point at the map to read the values there · layer z = {:.1} mm\n{:.0}% of the layer inside \
             the outline (where the model interpolates); faded cells are outside",
            layer.z_mm,
            100.0 * layer.cells.iter().filter(|c| c.inside).count() as f64 / layer.cells.len().max(1) as f64
        ),
    };
    ui.add(egui::Label::new(text).wrap());
    ui.data_mut(|d| d.insert_temp(id, view));
}

/// A vertical colour bar from 0 to `scale` with ticks and the unit.
fn legend(ui: &mut egui::Ui, q: Quantity, scale: f64, height: f32) {
    ui.vertical(|ui| {
        ui.label(RichText::new(q.title()).strong());
        let bar_h = (height - 90.0).max(80.0);
        let (resp, painter) = ui.allocate_painter(vec2(120.0, bar_h + 16.0), Sense::hover());
        let top = resp.rect.top() + 8.0;
        let bar = Rect::from_min_size(pos2(resp.rect.left(), top), vec2(22.0, bar_h));
        let steps = 48;
        for i in 0..steps {
            let f0 = i as f32 / steps as f32;
            let f1 = (i + 1) as f32 / steps as f32;
            let r = Rect::from_min_max(
                pos2(bar.left(), bar.bottom() - f1 * bar_h),
                pos2(bar.right(), bar.bottom() - f0 * bar_h),
            );
            painter.rect_filled(r, 0.0, colour(ramp_colour(f64::from((f0 + f1) / 2.0))));
        }
        let text = ui.visuals().text_color();
        for k in 0..=4 {
            let f = k as f32 / 4.0;
            let y = bar.bottom() - f * bar_h;
            let v = scale * f64::from(f);
            let label = if k == 4 {
                format!("≥ {v:.2} {}", q.unit())
            } else {
                format!("{v:.2}")
            };
            painter.line_segment(
                [pos2(bar.right(), y), pos2(bar.right() + 5.0, y)],
                Stroke::new(1.0, text),
            );
            painter.text(
                pos2(bar.right() + 8.0, y),
                Align2::LEFT_CENTER,
                label,
                FontId::proportional(13.0),
                text,
            );
        }
        ui.label(RichText::new("white line: edge of the region the model interpolates").small());
        if q == Quantity::Position {
            ui.label(RichText::new("arrows: x-y correction").small());
        }
        ui.label(RichText::new("x, y: places in the volume").small().weak());
    });
}
