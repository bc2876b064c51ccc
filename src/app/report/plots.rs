//! The report's plots as inline SVG, drawn with `plotters` (SVG backend
//! only): cross-validation curves, the residual histogram, x-y heat maps
//! (coverage and the distortion picture, with arrows and the region
//! outline) and colour bars. Each returns the SVG text or, should drawing
//! fail, a message for the page. No text from outside is drawn into a plot.

use crate::core::distortion::{Arrow, ramp_colour};
use plotters::prelude::*;

/// Fonts of every plot (the page's own sans-serif).
const FONT: &str = "sans-serif";
const MARGIN: u32 = 8;
const X_LABEL_AREA: u32 = 38;
const Y_LABEL_AREA: u32 = 52;

pub const POSITION_RGB: [u8; 3] = [60, 140, 230];
pub const ORIENTATION_RGB: [u8; 3] = [200, 110, 220];
const GREEN_RGB: [u8; 3] = [40, 150, 70];

fn rgb(c: [u8; 3]) -> RGBColor {
    RGBColor(c[0], c[1], c[2])
}

fn err(e: impl std::fmt::Display) -> String {
    format!("plot not drawn: {e}")
}

/// A line plot of one error per cross-validation candidate (x: the
/// candidate's row number, as in the table), the chosen row marked.
pub fn cv_plot(
    values: &[f64],
    chosen: Option<usize>,
    y_desc: &str,
    colour: [u8; 3],
    size: (u32, u32),
) -> Result<String, String> {
    let pts: Vec<(f64, f64)> = values
        .iter()
        .enumerate()
        .filter(|(_, v)| v.is_finite())
        .map(|(i, v)| (i as f64 + 1.0, *v))
        .collect();
    let y_max = pts.iter().map(|p| p.1).fold(0.0, f64::max).max(1e-3) * 1.1;
    let x_max = values.len().max(1) as f64 + 0.5;
    let mut svg = String::new();
    {
        let root = SVGBackend::with_string(&mut svg, size).into_drawing_area();
        root.fill(&WHITE).map_err(err)?;
        let mut chart = ChartBuilder::on(&root)
            .margin(MARGIN)
            .x_label_area_size(X_LABEL_AREA)
            .y_label_area_size(Y_LABEL_AREA)
            .build_cartesian_2d(0.5..x_max, 0.0..y_max)
            .map_err(err)?;
        chart
            .configure_mesh()
            .x_desc("candidate (row of the table)")
            .y_desc(y_desc)
            .x_labels(values.len().clamp(2, 20))
            .x_label_formatter(&|x| format!("{x:.0}"))
            .label_style((FONT, 12))
            .bold_line_style(RGBColor(225, 225, 225))
            .light_line_style(TRANSPARENT)
            .draw()
            .map_err(err)?;
        if let Some(c) = chosen {
            let x = c as f64 + 1.0;
            chart
                .draw_series(std::iter::once(PathElement::new(
                    vec![(x, 0.0), (x, y_max)],
                    rgb(GREEN_RGB).stroke_width(2),
                )))
                .map_err(err)?
                .label("chosen")
                .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 16, y)], rgb(GREEN_RGB).stroke_width(2)));
        }
        chart
            .draw_series(LineSeries::new(pts.iter().copied(), rgb(colour).stroke_width(2)))
            .map_err(err)?
            .label(y_desc)
            .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 16, y)], rgb(colour).stroke_width(2)));
        chart
            .draw_series(pts.iter().map(|p| Circle::new(*p, 3, rgb(colour).filled())))
            .map_err(err)?;
        chart
            .configure_series_labels()
            .position(SeriesLabelPosition::UpperRight)
            .label_font((FONT, 12))
            .background_style(WHITE.mix(0.85))
            .border_style(RGBColor(180, 180, 180))
            .draw()
            .map_err(err)?;
        root.present().map_err(err)?;
    }
    Ok(svg)
}

/// Counts of `values` in `bins` equal bins from 0 to `top`; values above
/// `top` are not counted (the caller says how many).
pub fn bin_counts(values: &[f64], top: f64, bins: usize) -> Vec<u32> {
    let bins = bins.max(1);
    let width = top / bins as f64;
    let mut counts = vec![0u32; bins];
    for v in values
        .iter()
        .filter(|v| v.is_finite() && **v >= 0.0 && **v <= top)
    {
        let i = ((v / width) as usize).min(bins - 1);
        counts[i] += 1;
    }
    counts
}

/// A histogram of |residual| (mm) with `bins` bins up to `top`.
pub fn histogram(values: &[f64], top: f64, bins: usize, size: (u32, u32)) -> Result<String, String> {
    let top = if top.is_finite() && top > 0.0 { top } else { 1.0 };
    let counts = bin_counts(values, top, bins);
    let width = top / counts.len() as f64;
    let y_max = f64::from(counts.iter().copied().max().unwrap_or(1).max(1)) * 1.1;
    let mut svg = String::new();
    {
        let root = SVGBackend::with_string(&mut svg, size).into_drawing_area();
        root.fill(&WHITE).map_err(err)?;
        let mut chart = ChartBuilder::on(&root)
            .margin(MARGIN)
            .x_label_area_size(X_LABEL_AREA)
            .y_label_area_size(Y_LABEL_AREA)
            .build_cartesian_2d(0.0..top, 0.0..y_max)
            .map_err(err)?;
        chart
            .configure_mesh()
            .x_desc("|residual| after correction (mm)")
            .y_desc("pairs")
            .y_label_formatter(&|y| format!("{y:.0}"))
            .label_style((FONT, 12))
            .bold_line_style(RGBColor(225, 225, 225))
            .light_line_style(TRANSPARENT)
            .draw()
            .map_err(err)?;
        chart
            .draw_series(counts.iter().enumerate().map(|(i, &c)| {
                let x0 = i as f64 * width;
                Rectangle::new(
                    [(x0 + 0.05 * width, 0.0), (x0 + 0.95 * width, f64::from(c))],
                    rgb(GREEN_RGB).filled(),
                )
            }))
            .map_err(err)?;
        root.present().map_err(err)?;
    }
    Ok(svg)
}

/// One cell of a heat map (mm in the map's plane).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MapCell {
    pub corner_mm: [f64; 2],
    pub size_mm: [f64; 2],
    pub rgb: [u8; 3],
}

/// An x-y heat map over `lo..hi` (mm), equal axes, `plot_width` pixels
/// wide: coloured cells, then arrows and outline segments on top.
pub struct HeatMap<'a> {
    pub lo_mm: [f64; 2],
    pub hi_mm: [f64; 2],
    pub cells: &'a [MapCell],
    pub arrows: &'a [Arrow],
    pub outline: &'a [[[f64; 2]; 2]],
    pub plot_width: u32,
}

/// Height (px) of a heat map `plot_width` wide over an x-y extent of
/// `size_mm` (equal axes).
pub fn heat_map_height(plot_width: u32, size_mm: [f64; 3]) -> u32 {
    let plot_h = (f64::from(plot_width) * size_mm[1] / size_mm[0]).round();
    let plot_h = if plot_h.is_finite() {
        plot_h.clamp(40.0, 2000.0) as u32
    } else {
        plot_width
    };
    plot_h + 2 * MARGIN + X_LABEL_AREA
}

/// The SVG of a heat map.
pub fn heat_map(m: &HeatMap<'_>) -> Result<String, String> {
    let (sx, sy) = (m.hi_mm[0] - m.lo_mm[0], m.hi_mm[1] - m.lo_mm[1]);
    if !(sx.is_finite() && sy.is_finite() && sx > 0.0 && sy > 0.0) {
        return Err("plot not drawn: empty extent".into());
    }
    let size = (
        m.plot_width + 2 * MARGIN + Y_LABEL_AREA,
        heat_map_height(m.plot_width, [sx, sy, 0.0]),
    );
    let mut svg = String::new();
    {
        let root = SVGBackend::with_string(&mut svg, size).into_drawing_area();
        root.fill(&WHITE).map_err(err)?;
        let mut chart = ChartBuilder::on(&root)
            .margin(MARGIN)
            .x_label_area_size(X_LABEL_AREA)
            .y_label_area_size(Y_LABEL_AREA)
            .build_cartesian_2d(m.lo_mm[0]..m.hi_mm[0], m.lo_mm[1]..m.hi_mm[1])
            .map_err(err)?;
        chart
            .configure_mesh()
            .disable_mesh()
            .x_desc("x (mm)")
            .y_desc("y (mm)")
            .x_labels(5)
            .y_labels(5)
            .x_label_formatter(&|x| format!("{x:.0}"))
            .y_label_formatter(&|y| format!("{y:.0}"))
            .label_style((FONT, 12))
            .draw()
            .map_err(err)?;
        chart
            .draw_series(m.cells.iter().map(|c| {
                Rectangle::new(
                    [
                        (c.corner_mm[0], c.corner_mm[1]),
                        (c.corner_mm[0] + c.size_mm[0], c.corner_mm[1] + c.size_mm[1]),
                    ],
                    rgb(c.rgb).filled(),
                )
            }))
            .map_err(err)?;
        // the outline: black under white, visible on dark and light cells
        for (colour, width) in [(BLACK, 4), (WHITE, 2)] {
            chart
                .draw_series(m.outline.iter().map(|s| {
                    PathElement::new(
                        vec![(s[0][0], s[0][1]), (s[1][0], s[1][1])],
                        colour.stroke_width(width),
                    )
                }))
                .map_err(err)?;
        }
        for (colour, width) in [(BLACK, 2), (WHITE, 1)] {
            chart
                .draw_series(m.arrows.iter().flat_map(Arrow::strokes).map(|s| {
                    PathElement::new(
                        s.into_iter().map(|p| (p[0], p[1])).collect::<Vec<_>>(),
                        colour.stroke_width(width),
                    )
                }))
                .map_err(err)?;
        }
        root.present().map_err(err)?;
    }
    Ok(svg)
}

/// A vertical colour bar from 0 to `max` (the viridis ramp), labelled
/// with `desc` (quantity and unit).
pub fn colour_bar(max: f64, desc: &str, height: u32) -> Result<String, String> {
    let max = if max.is_finite() && max > 0.0 { max } else { 1.0 };
    let steps = 64;
    let mut svg = String::new();
    {
        let root = SVGBackend::with_string(&mut svg, (130, height)).into_drawing_area();
        root.fill(&WHITE).map_err(err)?;
        let mut chart = ChartBuilder::on(&root)
            .margin(MARGIN)
            .x_label_area_size(8)
            .y_label_area_size(Y_LABEL_AREA)
            .build_cartesian_2d(0.0..1.0, 0.0..max)
            .map_err(err)?;
        chart
            .configure_mesh()
            .disable_mesh()
            .disable_x_axis()
            .y_desc(desc)
            .y_label_formatter(&|y| format!("{y:.2}"))
            .label_style((FONT, 12))
            .draw()
            .map_err(err)?;
        chart
            .draw_series((0..steps).map(|i| {
                let (a, b) = (i as f64 / steps as f64, (i + 1) as f64 / steps as f64);
                Rectangle::new(
                    [(0.0, a * max), (1.0, b * max)],
                    rgb(ramp_colour((a + b) / 2.0)).filled(),
                )
            }))
            .map_err(err)?;
        root.present().map_err(err)?;
    }
    Ok(svg)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bins_count_each_value_once_and_leave_out_those_beyond_the_top() {
        let v = [0.0, 0.09, 0.1, 0.55, 0.99, 1.0, 1.01, f64::NAN, -0.2];
        let c = bin_counts(&v, 1.0, 10);
        assert_eq!(c.iter().sum::<u32>(), 6);
        assert_eq!((c[0], c[1], c[5], c[9]), (2, 1, 1, 2));
    }
}
