//! The report page: well-formed (XHTML-style) HTML with inline CSS and the
//! plots' inline SVG, laid out for the screen and for print (A4, page
//! breaks before the big sections, no section split across pages where it
//! fits on one). Every string that is not the report's own fixed text goes
//! through [`escape`]. Table rows of the cross-validation carry their exact
//! numbers as `data-` attributes, so a program can read them back.

use super::plots::{self, HeatMap, MapCell, ORIENTATION_RGB, POSITION_RGB};
use super::{ReportInput, ReportSection, level_text};
use crate::app::wizard::coverage::Coverage;
use crate::app::wizard::{latency_method_text, no_better_than_uncorrected};
use crate::core::calibration::Calibration;
use crate::core::coverage::CoverageGrid;
use crate::core::distortion::{DistortionMaps, Quantity, ramp_colour};
use crate::core::pose::Pose;
use crate::core::selection::CvScheme;
use std::fmt::Write;

/// `s` with `& < > " '` replaced by entities: safe as text and in quoted attributes.
pub fn escape(s: &str) -> String {
    let mut out = String::with_capacity(s.len());
    for ch in s.chars() {
        match ch {
            '&' => out.push_str("&amp;"),
            '<' => out.push_str("&lt;"),
            '>' => out.push_str("&gt;"),
            '"' => out.push_str("&quot;"),
            '\'' => out.push_str("&#39;"),
            c => out.push(c),
        }
    }
    out
}

/// A number with `d` decimals, "n/a" when not finite.
fn num(v: f64, d: usize) -> String {
    if v.is_finite() {
        format!("{v:.d$}")
    } else {
        "n/a".into()
    }
}

/// A plot's SVG for inlining (any XML declaration dropped), or its error
/// as a paragraph.
fn svg_or_note(r: Result<String, String>) -> String {
    match r {
        Ok(svg) => {
            let s = svg.trim_start();
            match (s.starts_with("<?xml"), s.find("?>")) {
                (true, Some(k)) => s[k + 2..].trim_start().to_string(),
                _ => s.to_string(),
            }
        }
        Err(e) => format!("<p class=\"note\">{}</p>", escape(&e)),
    }
}

const CSS: &str = "
body { font-family: system-ui, 'DejaVu Sans', Arial, sans-serif; color: #1a1a1a; margin: 24px auto;
  max-width: 1100px; line-height: 1.4; font-size: 14px; }
h1 { font-size: 24px; margin-bottom: 4px; }
h2 { font-size: 19px; border-bottom: 2px solid #3c8ce6; padding-bottom: 2px; margin-top: 28px; }
h3 { font-size: 15px; margin: 14px 0 6px; }
table { border-collapse: collapse; margin: 6px 0 10px; }
th, td { border: 1px solid #c8c8c8; padding: 3px 8px; text-align: left; vertical-align: top; }
th { background: #eef3fa; }
td.n { text-align: right; font-variant-numeric: tabular-nums; }
tr.chosen td { background: #e3f4e6; font-weight: 600; }
.banner { padding: 8px 12px; border-radius: 4px; margin: 8px 0; }
.bad { background: #fbe3e3; border: 1px solid #dc3232; color: #8c1010; font-weight: 600; }
.warn { background: #fdf1dc; border: 1px solid #e69614; }
.ok { background: #e3f4e6; border: 1px solid #28a050; }
.figs { display: flex; flex-wrap: wrap; gap: 10px; align-items: flex-start; }
figure { margin: 0; display: table; }
figcaption { display: table-caption; caption-side: bottom; font-size: 12px; color: #444; }
svg { max-width: 100%; height: auto; }
.note { color: #555; font-size: 12px; }
.muted { color: #666; }
@page { size: A4; margin: 14mm; }
@media print {
  body { margin: 0; max-width: none; font-size: 11px; }
  h2 { break-after: avoid; page-break-after: avoid; }
  section { break-inside: avoid; page-break-inside: avoid; }
  section.page { break-before: page; page-break-before: always; }
  section.long { break-inside: auto; page-break-inside: auto; }
  figure, tr, .keep { break-inside: avoid; page-break-inside: avoid; }
}
";

/// Key-value rows (both escaped).
fn kv(out: &mut String, rows: &[(&str, String)]) {
    out.push_str("<table>");
    for (k, v) in rows {
        let _ = write!(out, "<tr><th>{}</th><td>{}</td></tr>", escape(k), escape(v));
    }
    out.push_str("</table>\n");
}

/// A table of escaped cells.
fn table(out: &mut String, header: &[String], rows: &[Vec<String>]) {
    out.push_str("<table><tr>");
    for h in header {
        let _ = write!(out, "<th>{}</th>", escape(h));
    }
    out.push_str("</tr>");
    for r in rows {
        out.push_str("<tr>");
        for c in r {
            let _ = write!(out, "<td>{}</td>", escape(c));
        }
        out.push_str("</tr>");
    }
    out.push_str("</table>\n");
}

fn section_start(out: &mut String, id: &str, title: &str, class: &str) {
    let _ = writeln!(
        out,
        "<section id=\"{id}\" class=\"{class}\"><h2>{}</h2>",
        escape(title)
    );
}

fn pose_rows(name: &str, p: &Pose) -> Vec<String> {
    let t = p.translation.vector;
    let q = p.rotation.quaternion();
    let (w, x, y, z) = if q.w < 0.0 {
        (-q.w, -q.i, -q.j, -q.k)
    } else {
        (q.w, q.i, q.j, q.k)
    };
    let axis = p.rotation.axis().map_or("none".to_string(), |a| {
        format!("({:.4}, {:.4}, {:.4})", a.x, a.y, a.z)
    });
    vec![
        name.to_string(),
        format!("({:.3}, {:.3}, {:.3})", t.x, t.y, t.z),
        format!("({w:.6}, {x:.6}, {y:.6}, {z:.6})"),
        format!("{:.3}° about {axis}", p.rotation.angle().to_degrees()),
    ]
}

/// The whole page.
pub fn render(input: &ReportInput<'_>, now: chrono::DateTime<chrono::Local>) -> String {
    let cal = input.calibration;
    let r = &cal.report;
    let mut out = String::with_capacity(1 << 20);
    out.push_str("<!DOCTYPE html>\n<html lang=\"en\"><head><meta charset=\"utf-8\"/>");
    out.push_str("<meta name=\"viewport\" content=\"width=device-width, initial-scale=1\"/>");
    out.push_str("<title>emcal calibration report</title><style>");
    out.push_str(CSS);
    out.push_str("</style></head><body>\n");

    // header and summary
    out.push_str("<header><h1>EM tracker calibration report</h1>");
    let _ = writeln!(
        out,
        "<p class=\"muted\">Written {} by emcal {}{}</p></header>",
        escape(&now.format("%Y-%m-%d %H:%M:%S %:z").to_string()),
        escape(env!("CARGO_PKG_VERSION")),
        input
            .model_path
            .and_then(|p| p.file_name())
            .map(|n| format!(" · model file {}", escape(&n.to_string_lossy())))
            .unwrap_or_default()
    );
    section_start(&mut out, "summary", "Summary", "");
    if let Some((cv_mm, uncorrected_mm)) = no_better_than_uncorrected(r) {
        let _ = write!(
            out,
            "<p class=\"banner bad\">This model is no better than no correction: cross-validated \
             error {} mm against {} mm uncorrected.</p>",
            num(cv_mm, 2),
            num(uncorrected_mm, 2)
        );
    }
    kv(
        &mut out,
        &[
            (
                "Estimated accuracy",
                format!(
                    "{} mm · {}° (mean of the expected-error map over the target volume)",
                    num(r.cv.estimated_accuracy_mm, 2),
                    num(r.cv.estimated_accuracy_deg, 2)
                ),
            ),
            (
                "Chosen model",
                format!(
                    "position {}, orientation {}",
                    r.cv.chosen_position.label(),
                    r.cv.chosen_orientation.label()
                ),
            ),
            (
                "Sweep points: mean error before → after",
                format!(
                    "{} → {} mm (after includes the trackers' own noise, {} mm RMS per point)",
                    num(r.uncorrected_mean_mm, 2),
                    num(r.corrected_residual_mean_mm, 2),
                    num(r.cv.noise_position_rms_mm, 2)
                ),
            ),
            (
                "Latency",
                format!(
                    "{} ± {} ms ({})",
                    num(r.latency.latency_ms, 1),
                    num(r.latency.sigma_ms, 1),
                    latency_method_text(r.latency.method)
                ),
            ),
            (
                "Coverage / inside",
                format!(
                    "{:.0}% of the target volume swept · {:.0}% interpolated by the model",
                    100.0 * r.coverage_fraction,
                    100.0 * r.inside_fraction
                ),
            ),
        ],
    );
    out.push_str("</section>\n");

    warnings(&mut out, input);
    devices(&mut out, input);
    setup_and_latency(&mut out, cal, input);
    data(&mut out, cal);
    coverage_maps(&mut out, cal);
    cross_validation(&mut out, cal);
    residuals(&mut out, cal);
    distortion(&mut out, cal);
    verify(&mut out, input);
    if let Some(alarm) = &input.context.alarm {
        free_section(&mut out, "alarm", alarm);
    }
    for (i, s) in input.context.extra.iter().enumerate() {
        free_section(&mut out, &format!("extra-{i}"), s);
    }
    out.push_str(
        "<footer><p class=\"note\">Positions are in the EM transmitter's frame (mm); maps look down \
         the z axis, x to the right, y up. Cross-validated errors are held-out errors of models fitted \
         without the scored points.</p></footer>\n",
    );
    out.push_str("</body></html>\n");
    out
}

fn warnings(out: &mut String, input: &ReportInput<'_>) {
    let r = &input.calibration.report;
    section_start(out, "warnings", "Warnings and notices", "");
    if r.warnings.is_empty() && input.context.notices.is_empty() {
        out.push_str("<p class=\"banner ok\">No warnings.</p>");
    }
    if !r.warnings.is_empty() {
        out.push_str("<ul class=\"banner warn\">");
        for w in &r.warnings {
            let _ = write!(out, "<li>{}</li>", escape(w));
        }
        out.push_str("</ul>");
    }
    if !input.context.notices.is_empty() {
        out.push_str("<h3>Notices of the session</h3><ul>");
        for n in &input.context.notices {
            let _ = write!(out, "<li>{}: {}</li>", level_text(n.level), escape(&n.text));
        }
        out.push_str("</ul>");
    }
    out.push_str("</section>\n");
}

fn devices(out: &mut String, input: &ReportInput<'_>) {
    section_start(out, "devices", "Devices", "");
    let d = &input.context.devices;
    if d.is_empty() {
        out.push_str("<p class=\"muted\">No live device was connected when this report was written.</p>");
    } else {
        let rows: Vec<Vec<String>> = d
            .iter()
            .map(|d| {
                let s = &d.status;
                vec![
                    d.name.clone(),
                    if s.connected { "yes" } else { "no" }.into(),
                    num(s.rate_hz, 1),
                    s.tools_visible
                        .iter()
                        .map(|(t, seen)| {
                            format!("{} ({})", t.as_str(), if *seen { "seen" } else { "not seen" })
                        })
                        .collect::<Vec<_>>()
                        .join(", "),
                    match &d.closed {
                        Some(why) => format!("stopped: {why}"),
                        None => s.message.clone(),
                    },
                    s.faults
                        .iter()
                        .map(|(k, n)| format!("{k} ×{n}"))
                        .collect::<Vec<_>>()
                        .join(", "),
                ]
            })
            .collect();
        let header = ["Device", "Connected", "Rate (Hz)", "Tools", "State", "Faults"].map(String::from);
        table(out, &header, &rows);
    }
    out.push_str("</section>\n");
}

fn setup_and_latency(out: &mut String, cal: &Calibration, input: &ReportInput<'_>) {
    section_start(out, "setup", "Set-up and latency", "");
    out.push_str("<h3>Fixed transforms</h3>");
    match &input.context.setup {
        Some(s) => {
            let header = [
                "Transform",
                "Translation (mm)",
                "Rotation (w, x, y, z)",
                "Angle about axis",
            ]
            .map(String::from);
            table(
                out,
                &header,
                &[
                    pose_rows(
                        "EM transmitter in the generator's optical marker",
                        &s.transmitter_in_generator_marker,
                    ),
                    pose_rows(
                        "EM receiver in the rod's optical marker",
                        &s.receiver_in_stylus_marker,
                    ),
                ],
            );
        }
        None => out.push_str("<p class=\"muted\">Not recorded with this report.</p>"),
    }
    let l = &cal.report.latency;
    out.push_str("<h3>Latency and clock drift</h3>");
    kv(
        out,
        &[
            ("Method", latency_method_text(l.method).to_string()),
            (
                "Latency (EM behind optical)",
                format!("{} ± {} ms", num(l.latency_ms, 2), num(l.sigma_ms, 2)),
            ),
            (
                "Clock drift",
                format!("{} ± {} ppm", num(l.drift_ppm, 1), num(l.drift_sigma_ppm, 1)),
            ),
            (
                "Identifiable",
                if l.identifiable { "yes" } else { "no" }.to_string(),
            ),
            ("Median speed", format!("{} mm/s", num(l.speed_mm_s, 0))),
            (
                "Position error the uncertainty implies",
                format!("{} mm", num(l.implied_position_error_mm, 2)),
            ),
            ("EM samples used", l.points.to_string()),
            ("Notes", l.notes.join("; ")),
        ],
    );
    out.push_str("</section>\n");
}

fn data(out: &mut String, cal: &Calibration) {
    let r = &cal.report;
    section_start(out, "data", "Data and rejections", "");
    let v = &r.volume;
    kv(
        out,
        &[
            (
                "Pairs per sweep",
                r.points
                    .per_sweep
                    .iter()
                    .map(|n| n.to_string())
                    .collect::<Vec<_>>()
                    .join(" + "),
            ),
            ("Pairs in the final model", r.points.total.to_string()),
            (
                "EM samples without an optical bracket / flagged invalid",
                format!("{} / {}", r.points.dropped, r.points.invalid),
            ),
            (
                "Rejected by the robust gates",
                format!(
                    "{} in all: {} non-physical, {} spikes against their neighbours in time, {} far outside \
                     the model's residuals ({} of those in runs along a sweep: where the model cannot follow \
                     the field)",
                    r.rejected.total(),
                    r.rejected.non_physical,
                    r.rejected.spikes,
                    r.rejected.residual_outliers,
                    r.rejected.misfit
                ),
            ),
            (
                "Target volume",
                format!(
                    "centre ({:.1}, {:.1}, {:.1}) mm, size {:.0} × {:.0} × {:.0} mm",
                    v.centre_mm[0], v.centre_mm[1], v.centre_mm[2], v.size_mm[0], v.size_mm[1], v.size_mm[2]
                ),
            ),
            (
                "Coverage (both sweeps)",
                format!("{:.1}% of the volume", 100.0 * r.coverage_fraction),
            ),
            (
                "Inside the region guard",
                format!("{:.1}% of the volume", 100.0 * r.inside_fraction),
            ),
        ],
    );
    out.push_str("</section>\n");
}

/// The true positions of each sweep's pairs (the residuals list the pairs
/// sweep by sweep).
fn sweep_points(cal: &Calibration) -> Vec<Vec<[f64; 3]>> {
    let mut at = 0;
    cal.report
        .points
        .per_sweep
        .iter()
        .map(|&n| {
            let end = (at + n).min(cal.residuals.len());
            let pts = cal.residuals[at.min(end)..end]
                .iter()
                .map(|r| r.true_mm)
                .collect();
            at = end;
            pts
        })
        .collect()
}

fn coverage_colour(f: f32) -> [u8; 3] {
    let (red, amber, green) = ([220.0, 70.0, 70.0], [235.0, 170.0, 40.0], [50.0, 165.0, 85.0]);
    let f = f64::from(f).clamp(0.0, 1.0);
    let (a, b, t) = if f < 0.5 {
        (red, amber, f * 2.0)
    } else {
        (amber, green, f * 2.0 - 1.0)
    };
    std::array::from_fn(|c| (a[c] + t * (b[c] - a[c])).round() as u8)
}

fn coverage_maps(out: &mut String, cal: &Calibration) {
    let r = &cal.report;
    let v = r.volume;
    section_start(out, "coverage", "Coverage of the target volume", "page");
    out.push_str(
        "<p>Share of each 20 mm cell inside the region of the rod's true (optical) positions: voxels \
         holding data or bracketed by data on every side (green all, red none).</p>",
    );
    let grid = CoverageGrid::new(v, CoverageGrid::DEFAULT_CELL_MM);
    let per_sweep = sweep_points(cal);
    let mut sets: Vec<(String, Vec<[f64; 3]>)> = per_sweep
        .iter()
        .enumerate()
        .map(|(i, p)| {
            (
                ["sweep V", "sweep V'"]
                    .get(i)
                    .copied()
                    .unwrap_or("sweep")
                    .to_string(),
                p.clone(),
            )
        })
        .collect();
    if per_sweep.len() > 1 {
        sets.push(("both sweeps".into(), per_sweep.concat()));
    }
    let [nx, ny, nz] = grid.cells;
    let cell = [v.size_mm[0] / nx as f64, v.size_mm[1] / ny as f64];
    let lo = [
        v.centre_mm[0] - 0.5 * v.size_mm[0],
        v.centre_mm[1] - 0.5 * v.size_mm[1],
    ];
    let hi = [lo[0] + v.size_mm[0], lo[1] + v.size_mm[1]];
    let coverages: Vec<(String, Coverage)> = sets
        .into_iter()
        .map(|(name, pts)| {
            let c = Coverage::of(&pts, &grid);
            (name, c)
        })
        .collect();
    for iz in 0..nz {
        let z = v.centre_mm[2] - 0.5 * v.size_mm[2] + (iz as f64 + 0.5) * v.size_mm[2] / nz as f64;
        let _ = write!(
            out,
            "<div class=\"keep\"><h3>Layer z = {z:.1} mm</h3><div class=\"figs\">"
        );
        for (name, c) in &coverages {
            let cells: Vec<MapCell> = (0..ny)
                .flat_map(|iy| (0..nx).map(move |ix| (ix, iy)))
                .map(|(ix, iy)| MapCell {
                    corner_mm: [lo[0] + ix as f64 * cell[0], lo[1] + iy as f64 * cell[1]],
                    size_mm: cell,
                    rgb: coverage_colour(
                        c.cells_inside
                            .get(ix + nx * (iy + ny * iz))
                            .copied()
                            .unwrap_or(0.0),
                    ),
                })
                .collect();
            let svg = plots::heat_map(&HeatMap {
                lo_mm: lo,
                hi_mm: hi,
                cells: &cells,
                arrows: &[],
                outline: &[],
                plot_width: 150,
            });
            let _ = write!(
                out,
                "<figure>{}<figcaption>{} ({:.0}% of the volume)</figcaption></figure>",
                svg_or_note(svg),
                escape(name),
                100.0 * c.fraction
            );
        }
        out.push_str("</div></div>\n");
    }
    out.push_str("</section>\n");
}

fn scheme_text(s: &CvScheme) -> String {
    match s {
        CvScheme::TwoFold => "two-fold: each sweep predicts the other (the paper's scheme)".into(),
        CvScheme::KFold { k } => format!("{k}-fold on spatially contiguous blocks"),
    }
}

fn cross_validation(out: &mut String, cal: &Calibration) {
    let cv = &cal.report.cv;
    section_start(out, "cv", "Cross-validation and the chosen model", "page");
    let _ = write!(
        out,
        "<p>Scheme: {}. Every candidate (model family and hyper-parameters) fitted and scored on \
         held-out points; errors over the points inside their training region ({:.0}% of them), \
         and the paper's eq. 18 over all.</p>",
        escape(&scheme_text(&cv.scheme)),
        100.0 * cv.held_out_inside_fraction
    );
    out.push_str(
        "<table id=\"cv-table\"><tr><th>#</th><th>Family</th><th>Hyper-parameters</th>\
         <th>Position CV (mm)</th><th>Orientation CV (°)</th><th>Position, eq. 18 (mm)</th>\
         <th>Orientation, eq. 18 (°)</th><th>Chosen</th></tr>",
    );
    for (i, row) in cv.rows.iter().enumerate() {
        let pos = row.candidate == cv.chosen_position;
        let ori = row.candidate == cv.chosen_orientation;
        let params = match row.candidate {
            crate::core::model::FieldFamily::Polynomial { degree } => format!("degree {degree}"),
            crate::core::model::FieldFamily::Spline {
                centre_spacing_mm,
                smoothing,
                tail_degree,
            } => format!(
                "centres {centre_spacing_mm} mm apart · smoothing {smoothing:e} · tail degree {tail_degree}"
            ),
        };
        let chosen = match (pos, ori) {
            (true, true) => "position and orientation",
            (true, false) => "position",
            (false, true) => "orientation",
            _ => "",
        };
        let _ = write!(
            out,
            "<tr class=\"{}\" data-candidate=\"{}\" data-position-mm=\"{}\" data-orientation-deg=\"{}\">\
             <td class=\"n\">{}</td><td>{}</td><td>{}</td><td class=\"n\">{}</td><td class=\"n\">{}</td>\
             <td class=\"n\">{}</td><td class=\"n\">{}</td><td>{}</td></tr>",
            if pos || ori { "chosen" } else { "" },
            escape(&row.candidate.label()),
            row.position_mm,
            row.orientation_deg,
            i + 1,
            row.candidate.family_name(),
            escape(&params),
            num(row.position_mm, 3),
            num(row.orientation_deg, 3),
            num(row.all_position_mm, 3),
            num(row.all_orientation_deg, 3),
            chosen
        );
    }
    out.push_str("</table>\n<div class=\"figs\">");
    let index = |c: &crate::core::model::FieldFamily| cv.rows.iter().position(|r| r.candidate == *c);
    for (values, chosen, desc, colour) in [
        (
            cv.rows.iter().map(|r| r.position_mm).collect::<Vec<_>>(),
            index(&cv.chosen_position),
            "CV position error (mm)",
            POSITION_RGB,
        ),
        (
            cv.rows.iter().map(|r| r.orientation_deg).collect(),
            index(&cv.chosen_orientation),
            "CV orientation error (deg)",
            ORIENTATION_RGB,
        ),
    ] {
        let svg = plots::cv_plot(&values, chosen, desc, colour, (330, 220));
        let _ = write!(out, "<figure>{}</figure>", svg_or_note(svg));
    }
    out.push_str("</div>");
    let _ = write!(
        out,
        "<h3>Chosen: position {}, orientation {}</h3><p id=\"reason\">{}</p>",
        escape(&cv.chosen_position.label()),
        escape(&cv.chosen_orientation.label()),
        escape(&cv.reason)
    );
    kv(
        out,
        &[
            (
                "Estimated accuracy",
                format!(
                    "{} mm, {}° (noise of a steady reading taken out)",
                    num(cv.estimated_accuracy_mm, 3),
                    num(cv.estimated_accuracy_deg, 3)
                ),
            ),
            (
                "Eq. 18 of the chosen candidates (noise included)",
                format!(
                    "{} mm, {}°",
                    num(cv.eq18_position_mm, 3),
                    num(cv.eq18_orientation_deg, 3)
                ),
            ),
            (
                "Noise of one pair",
                format!(
                    "{} mm, {}° RMS",
                    num(cv.noise_position_rms_mm, 3),
                    num(cv.noise_orientation_rms_deg, 3)
                ),
            ),
        ],
    );
    out.push_str("</section>\n");
}

/// The value below which `q` of the finite values lie.
fn quantile(values: &[f64], q: f64) -> Option<f64> {
    let mut v: Vec<f64> = values.iter().copied().filter(|x| x.is_finite()).collect();
    if v.is_empty() {
        return None;
    }
    v.sort_by(f64::total_cmp);
    v.get(((v.len() - 1) as f64 * q.clamp(0.0, 1.0)).round() as usize)
        .copied()
}

fn residuals(out: &mut String, cal: &Calibration) {
    section_start(out, "residuals", "Residuals after correction", "");
    let after: Vec<f64> = cal.residuals.iter().map(|r| r.after_mm).collect();
    let top = quantile(&after, 0.99).unwrap_or(1.0).max(1e-3);
    let beyond = after.iter().filter(|v| v.is_finite() && **v > top).count();
    let svg = plots::histogram(&after, top, 24, (640, 280));
    let _ = write!(
        out,
        "<figure>{}<figcaption>{} pairs; mean {} mm before and {} mm after correction (the pairs' own \
         noise included); {} pair(s) beyond {} mm not drawn.</figcaption></figure>",
        svg_or_note(svg),
        cal.residuals.len(),
        num(cal.report.uncorrected_mean_mm, 2),
        num(cal.report.corrected_residual_mean_mm, 2),
        beyond,
        num(top, 2)
    );
    out.push_str("</section>\n");
}

/// Width of the plot area of a distortion map (px): two layers and the
/// colour bar fit across an A4 page.
const MAP_WIDTH: u32 = 190;

/// Cell colours of one layer of a distortion map, outside cells faded.
fn distortion_cells(maps: &DistortionMaps, layer: usize, q: Quantity, scale: f64) -> Vec<MapCell> {
    let [nx, _] = maps.cells;
    let Some(l) = maps.layers.get(layer) else {
        return vec![];
    };
    l.cells
        .iter()
        .enumerate()
        .map(|(i, c)| {
            let mut rgb = ramp_colour(c.value(q) / scale);
            if !c.inside {
                rgb = rgb.map(|v| ((u16::from(v) + 2 * 200) / 3) as u8);
            }
            MapCell {
                corner_mm: maps.cell_corner_mm(i % nx, i / nx),
                size_mm: maps.cell_mm,
                rgb,
            }
        })
        .collect()
}

fn distortion(out: &mut String, cal: &Calibration) {
    let maps = DistortionMaps::of(cal);
    section_start(out, "distortion", "Distortion picture", "page long");
    let _ = write!(
        out,
        "<p>What the model does to the EM reading taken at each place of the target volume, per z \
         layer ({} × {} mm cells; x and y are places in the volume, the reading is the one the model \
         corrects to that place): the size of the position correction with arrows of its x-y part \
         (the longest arrow {} mm), the angle of the orientation correction, and the error expected \
         of the corrected pose. The white outline separates where the model interpolates (inside, \
         {:.0}% of these cells) from where it would extrapolate (outside, faded: corrections there \
         are held at the region's edge).</p>",
        num(maps.cell_mm[0], 1),
        num(maps.cell_mm[1], 1),
        num(
            maps.layers
                .iter()
                .flat_map(|l| l.cells.iter())
                .map(|c| c.correction_mm[0].hypot(c.correction_mm[1]))
                .fold(0.0, f64::max),
            1
        ),
        100.0 * maps.inside_fraction()
    );
    let lo = maps.origin_mm();
    let hi = [lo[0] + maps.volume.size_mm[0], lo[1] + maps.volume.size_mm[1]];
    for q in Quantity::ALL {
        let scale = maps.scale_max(q);
        let _ = write!(
            out,
            "<div class=\"keep\"><h3>{}</h3><div class=\"figs\">",
            escape(&capitalised(q.title()))
        );
        for (i, layer) in maps.layers.iter().enumerate() {
            let cells = distortion_cells(&maps, i, q, scale);
            let arrows = if q == Quantity::Position {
                maps.arrows(i, 4)
            } else {
                vec![]
            };
            let outline = maps.outline(i);
            let svg = plots::heat_map(&HeatMap {
                lo_mm: lo,
                hi_mm: hi,
                cells: &cells,
                arrows: &arrows,
                outline: &outline,
                plot_width: MAP_WIDTH,
            });
            let (mean, max) = layer_stats(layer.cells.iter().map(|c| c.value(q)));
            let _ = write!(
                out,
                "<figure>{}<figcaption>z = {:.1} mm: mean {} {unit}, max {} {unit}</figcaption></figure>",
                svg_or_note(svg),
                layer.z_mm,
                num(mean, 2),
                num(max, 2),
                unit = q.unit()
            );
        }
        let bar = plots::colour_bar(
            scale,
            q.title(),
            plots::heat_map_height(MAP_WIDTH, maps.volume.size_mm),
        );
        let _ = write!(
            out,
            "<figure>{}<figcaption>colour scale; values above {} {} in the top colour</figcaption></figure>",
            svg_or_note(bar),
            num(scale, 2),
            q.unit()
        );
        out.push_str("</div></div>\n");
    }
    out.push_str("</section>\n");
}

fn capitalised(s: &str) -> String {
    let mut c = s.chars();
    c.next()
        .map(|f| f.to_uppercase().collect::<String>() + c.as_str())
        .unwrap_or_default()
}

fn layer_stats(values: impl Iterator<Item = f64>) -> (f64, f64) {
    let (mut n, mut sum, mut max) = (0usize, 0.0, f64::NAN);
    for v in values.filter(|v| v.is_finite()) {
        n += 1;
        sum += v;
        max = max.max(v);
    }
    (if n > 0 { sum / n as f64 } else { f64::NAN }, max)
}

fn verify(out: &mut String, input: &ReportInput<'_>) {
    section_start(out, "verify", "Verification", "");
    let pts = input.verify_points;
    if pts.is_empty() {
        out.push_str("<p class=\"muted\">No point was verified when this report was written.</p>");
    } else {
        let n = pts.len() as f64;
        let mean = pts.iter().map(|p| p.error_mm).sum::<f64>() / n;
        let max = pts.iter().map(|p| p.error_mm).fold(0.0, f64::max);
        let before = pts.iter().map(|p| p.uncorrected_error_mm).sum::<f64>() / n;
        let _ = write!(
            out,
            "<p>{} point(s), the rod held still for a second each: corrected error mean {} mm, max {} mm \
             (uncorrected mean {} mm).</p>",
            pts.len(),
            num(mean, 2),
            num(max, 2),
            num(before, 2)
        );
        let p3 = |p: [f64; 3]| format!("({:.1}, {:.1}, {:.1})", p[0], p[1], p[2]);
        let rows: Vec<Vec<String>> = pts
            .iter()
            .enumerate()
            .map(|(i, p)| {
                vec![
                    (i + 1).to_string(),
                    p3(p.optical_mm),
                    p3(p.corrected_mm),
                    num(p.error_mm, 2),
                    num(p.uncorrected_error_mm, 2),
                    if p.inside { "yes" } else { "no" }.into(),
                    p.samples.to_string(),
                ]
            })
            .collect();
        let header = [
            "#",
            "Optical (mm)",
            "Corrected EM (mm)",
            "Error (mm)",
            "Uncorrected (mm)",
            "Inside",
            "EM samples",
        ]
        .map(String::from);
        table(out, &header, &rows);
    }
    out.push_str("</section>\n");
}

fn free_section(out: &mut String, id: &str, s: &ReportSection) {
    section_start(out, id, &s.title, "");
    for p in &s.paragraphs {
        let _ = write!(out, "<p>{}</p>", escape(p));
    }
    if !s.header.is_empty() {
        table(out, &s.header, &s.rows);
    }
    out.push_str("</section>\n");
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn escaping_leaves_no_markup() {
        assert_eq!(
            escape("<script>alert('x') & \"y\"</script>"),
            "&lt;script&gt;alert(&#39;x&#39;) &amp; &quot;y&quot;&lt;/script&gt;"
        );
        assert_eq!(escape("plain 1.5 mm ±"), "plain 1.5 mm ±");
    }

    #[test]
    fn coverage_colours_run_from_red_to_green() {
        assert_eq!(coverage_colour(0.0), [220, 70, 70]);
        assert_eq!(coverage_colour(1.0), [50, 165, 85]);
        assert_eq!(coverage_colour(0.5), [235, 170, 40]);
    }
}
