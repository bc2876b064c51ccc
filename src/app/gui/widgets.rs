//! Widgets of the wizard window: the coverage map (x-y map per z layer), the
//! speed gauge with its recommended band and trace, big readable numbers,
//! and alert frames. They only draw plain data handed to them.

use crate::core::coverage::CoverageGrid;
use egui::{Align2, Color32, FontId, Pos2, Rect, RichText, Sense, Stroke, StrokeKind, Vec2, pos2, vec2};
use std::collections::VecDeque;

pub const GREEN: Color32 = Color32::from_rgb(40, 170, 80);
pub const AMBER: Color32 = Color32::from_rgb(230, 150, 20);
pub const RED: Color32 = Color32::from_rgb(220, 50, 50);

/// Samples per cell that count as "well sampled" on the map.
pub const WELL_SAMPLED: u32 = 6;

/// A prominent frame for warnings (red for errors, amber otherwise).
pub fn alert_frame(ui: &mut egui::Ui, error: bool, add: impl FnOnce(&mut egui::Ui)) {
    tinted_frame(ui, if error { RED } else { AMBER }, add);
}

/// Devices in trouble (stopped, reconnecting), first and large: nothing is
/// recorded meanwhile, and a capture resumes when the device is back.
pub fn device_trouble(ui: &mut egui::Ui, trouble: &[String]) {
    if trouble.is_empty() {
        return;
    }
    alert_frame(ui, true, |ui| {
        for t in trouble {
            ui.label(RichText::new(t).size(26.0).strong().color(RED));
        }
    });
}

/// A frame for good news (saved, done).
pub fn alert_frame_ok(ui: &mut egui::Ui, add: impl FnOnce(&mut egui::Ui)) {
    tinted_frame(ui, GREEN, add);
}

/// A full-width frame tinted and outlined in `c`.
fn tinted_frame(ui: &mut egui::Ui, c: egui::Color32, add: impl FnOnce(&mut egui::Ui)) {
    egui::Frame::new()
        .fill(c.gamma_multiply(0.15))
        .stroke(Stroke::new(2.0, c))
        .corner_radius(6.0)
        .inner_margin(10.0)
        .show(ui, |ui| {
            ui.set_width(ui.available_width());
            add(ui);
        });
    ui.add_space(6.0);
}

/// A big number with a caption above it, readable from a few metres.
/// Returns the response of the whole block (for a hover text).
pub fn big_number(ui: &mut egui::Ui, caption: &str, value: &str, colour: Option<Color32>) -> egui::Response {
    ui.vertical(|ui| {
        ui.label(RichText::new(caption).size(18.0).weak());
        let mut t = RichText::new(value).size(44.0).strong();
        if let Some(c) = colour {
            t = t.color(c);
        }
        ui.label(t);
    })
    .response
}

/// Colour of a cell with `count` samples.
pub fn cell_colour(count: u32, dark: bool) -> Color32 {
    if count == 0 {
        return if dark {
            Color32::from_rgb(60, 30, 30)
        } else {
            Color32::from_rgb(245, 215, 215)
        };
    }
    let f = (count.min(WELL_SAMPLED) as f32) / WELL_SAMPLED as f32;
    let lo = Color32::from_rgb(200, 200, 90);
    lerp_colour(lo, GREEN, f)
}

fn lerp_colour(a: Color32, b: Color32, f: f32) -> Color32 {
    let l = |x: u8, y: u8| (x as f32 + (y as f32 - x as f32) * f).round() as u8;
    Color32::from_rgb(l(a.r(), b.r()), l(a.g(), b.g()), l(a.b(), b.b()))
}

/// The coverage map: one x-y map per z layer, cells coloured by sample
/// count, cells outside the covered region (`cells_inside` < 1/2, the
/// report's definition) outlined red, and the tool's current position.
pub fn coverage_map(
    ui: &mut egui::Ui,
    grid: &CoverageGrid,
    cells_inside: &[f32],
    tool_mm: Option<[f64; 3]>,
    height: f32,
) {
    let [nx, ny, nz] = grid.cells;
    if nx == 0 || ny == 0 || nz == 0 {
        return;
    }
    let dark = ui.visuals().dark_mode;
    let gap = 16.0;
    let label_h = 26.0;
    // room around each layer so the rod's dot never covers a label
    let pad = 8.0;
    let avail = ui.available_width();
    let side = ((avail - gap * (nz as f32 - 1.0)) / nz as f32 - 2.0 * pad)
        .min(height - label_h - 2.0 * pad)
        .max(60.0);
    let (resp, painter) = ui.allocate_painter(vec2(avail, side + label_h + 2.0 * pad), Sense::hover());
    let v = grid.volume;
    let tool_cell = tool_mm.and_then(|p| grid.cell_of(p));
    for iz in 0..nz {
        let x0 = resp.rect.left() + pad + iz as f32 * (side + 2.0 * pad + gap);
        let rect = Rect::from_min_size(pos2(x0, resp.rect.top() + label_h + pad), vec2(side, side));
        let z_lo = v.centre_mm[2] - 0.5 * v.size_mm[2] + v.size_mm[2] * iz as f64 / nz as f64;
        let z_hi = z_lo + v.size_mm[2] / nz as f64;
        let missing = (0..nx * ny)
            .filter(|&k| cells_inside.get(k + nx * ny * iz).is_none_or(|&f| f < 0.5))
            .count();
        painter.text(
            pos2(x0, resp.rect.top() + 2.0),
            Align2::LEFT_TOP,
            format!("z {z_lo:.0}..{z_hi:.0} mm · {missing} cells missing"),
            FontId::proportional(15.0),
            ui.visuals().text_color(),
        );
        let cw = side / nx as f32;
        let ch = side / ny as f32;
        for iy in 0..ny {
            for ix in 0..nx {
                let idx = ix + nx * (iy + ny * iz);
                let count = grid.counts.get(idx).copied().unwrap_or(0);
                let inside = cells_inside.get(idx).copied().unwrap_or(0.0) >= 0.5;
                // y up on screen
                let r = Rect::from_min_size(
                    pos2(rect.left() + ix as f32 * cw, rect.bottom() - (iy + 1) as f32 * ch),
                    vec2(cw, ch),
                )
                .shrink(1.0);
                painter.rect_filled(r, 2.0, cell_colour(count, dark));
                if !inside {
                    painter.rect_stroke(
                        r,
                        2.0,
                        Stroke::new(1.5, RED.gamma_multiply(0.8)),
                        StrokeKind::Inside,
                    );
                }
                if Some(idx) == tool_cell {
                    painter.rect_stroke(r, 2.0, Stroke::new(2.0, Color32::WHITE), StrokeKind::Inside);
                }
            }
        }
        painter.rect_stroke(
            rect,
            2.0,
            ui.visuals().widgets.noninteractive.bg_stroke,
            StrokeKind::Outside,
        );
        if let Some(p) = tool_mm {
            let fx = (p[0] - (v.centre_mm[0] - 0.5 * v.size_mm[0])) / v.size_mm[0];
            let fy = (p[1] - (v.centre_mm[1] - 0.5 * v.size_mm[1])) / v.size_mm[1];
            let in_layer = p[2] >= z_lo && p[2] < z_hi;
            let pos = pos2(
                rect.left() + (fx.clamp(0.0, 1.0) as f32) * side,
                rect.bottom() - (fy.clamp(0.0, 1.0) as f32) * side,
            );
            let colour = if in_layer {
                Color32::from_rgb(30, 140, 255)
            } else {
                Color32::GRAY
            };
            let radius = if in_layer { 7.0 } else { 4.0 };
            painter.circle_filled(pos, radius, colour);
            painter.circle_stroke(pos, radius, Stroke::new(1.5, Color32::WHITE));
        }
    }
}

/// The key to the coverage map's colours.
pub fn coverage_legend(ui: &mut egui::Ui) {
    let dark = ui.visuals().dark_mode;
    ui.horizontal_wrapped(|ui| {
        let swatch = |ui: &mut egui::Ui, fill: Color32, red_edge: bool, text: &str| {
            let (r, p) = ui.allocate_painter(vec2(18.0, 18.0), Sense::hover());
            p.rect_filled(r.rect.shrink(1.0), 2.0, fill);
            if red_edge {
                p.rect_stroke(r.rect.shrink(1.0), 2.0, Stroke::new(1.5, RED), StrokeKind::Inside);
            }
            ui.label(RichText::new(text).size(15.0));
        };
        swatch(ui, cell_colour(0, dark), true, "no data");
        swatch(ui, cell_colour(1, dark), false, "a few samples");
        swatch(
            ui,
            cell_colour(WELL_SAMPLED, dark),
            false,
            &format!("{WELL_SAMPLED}+ samples"),
        );
        swatch(ui, cell_colour(3, dark), true, "red edge: not yet covered");
        let (r, p) = ui.allocate_painter(vec2(18.0, 18.0), Sense::hover());
        p.circle_filled(r.rect.center(), 6.0, Color32::from_rgb(30, 140, 255));
        ui.label(RichText::new("the rod (grey: in the other layer) · x right, y up").size(15.0));
    });
}

/// A large horizontal speed gauge: scale 0..max, the recommended band in
/// green, a marker at the current speed.
pub fn speed_gauge(ui: &mut egui::Ui, speed_mm_s: Option<f64>, band: (f64, f64), width: f32) {
    let max = 300.0f64.max(band.1 * 1.2).max(speed_mm_s.unwrap_or(0.0) * 1.05);
    let (resp, painter) = ui.allocate_painter(vec2(width, 46.0), Sense::hover());
    let bar = Rect::from_min_size(resp.rect.left_top() + vec2(0.0, 6.0), vec2(width, 22.0));
    let x_of = |v: f64| bar.left() + (v / max).clamp(0.0, 1.0) as f32 * bar.width();
    painter.rect_filled(bar, 4.0, AMBER.gamma_multiply(0.35));
    let band_rect = Rect::from_x_y_ranges(x_of(band.0)..=x_of(band.1), bar.y_range());
    painter.rect_filled(band_rect, 0.0, GREEN.gamma_multiply(0.6));
    let hi = Rect::from_x_y_ranges(x_of(band.1)..=bar.right(), bar.y_range());
    painter.rect_filled(hi, 0.0, RED.gamma_multiply(0.45));
    let text = ui.visuals().text_color();
    let mut ticks = vec![0.0, band.0, band.1];
    for t in [100.0, 200.0, 400.0] {
        // no tick crowding a band edge (their labels would overlap)
        if t < max && ticks.iter().all(|&b: &f64| (b - t).abs() > 0.08 * max) {
            ticks.push(t);
        }
    }
    for v in ticks {
        let x = x_of(v);
        // labels at the ends stay inside the gauge
        let align = if x - bar.left() < 12.0 {
            Align2::LEFT_TOP
        } else if bar.right() - x < 16.0 {
            Align2::RIGHT_TOP
        } else {
            Align2::CENTER_TOP
        };
        painter.text(
            pos2(x, bar.bottom() + 2.0),
            align,
            format!("{v:.0}"),
            FontId::proportional(13.0),
            text,
        );
    }
    if let Some(v) = speed_mm_s {
        let x = x_of(v);
        painter.line_segment(
            [pos2(x, bar.top() - 5.0), pos2(x, bar.bottom() + 5.0)],
            Stroke::new(4.0, text),
        );
    }
}

/// A short speed trace (last seconds) with the band drawn as lines.
pub fn speed_trace(ui: &mut egui::Ui, trace: &VecDeque<(f64, f64)>, band: (f64, f64), size: Vec2) {
    let (resp, painter) = ui.allocate_painter(size, Sense::hover());
    let r = resp.rect;
    painter.rect_stroke(
        r,
        2.0,
        ui.visuals().widgets.noninteractive.bg_stroke,
        StrokeKind::Inside,
    );
    let max = trace.iter().map(|p| p.1).fold(band.1 * 1.2, f64::max);
    let y_of = |v: f64| r.bottom() - (v / max).clamp(0.0, 1.0) as f32 * r.height();
    for b in [band.0, band.1] {
        painter.line_segment(
            [pos2(r.left(), y_of(b)), pos2(r.right(), y_of(b))],
            Stroke::new(1.0, GREEN.gamma_multiply(0.8)),
        );
    }
    let (Some(first), Some(last)) = (trace.front(), trace.back()) else {
        return;
    };
    let t1 = last.0;
    let t0 = (t1 - crate::app::wizard::live::SPEED_TRACE_S).min(first.0);
    let span = (t1 - t0).max(1e-6);
    let pts: Vec<Pos2> = trace
        .iter()
        .map(|&(t, v)| pos2(r.left() + ((t - t0) / span) as f32 * r.width(), y_of(v)))
        .collect();
    painter.add(egui::Shape::line(
        pts,
        Stroke::new(2.0, ui.visuals().text_color()),
    ));
    painter.text(
        r.left_top() + vec2(4.0, 2.0),
        Align2::LEFT_TOP,
        "speed, last 10 s",
        FontId::proportional(13.0),
        ui.visuals().weak_text_color(),
    );
}

/// A colour scale from good (green) through amber to red for an error in mm.
pub fn error_colour(err_mm: f64, scale_mm: f64) -> Color32 {
    let f = (err_mm / scale_mm.max(1e-9)).clamp(0.0, 1.0) as f32;
    if f < 0.5 {
        lerp_colour(GREEN, AMBER, f * 2.0)
    } else {
        lerp_colour(AMBER, RED, (f - 0.5) * 2.0)
    }
}
