//! The calibration report a person files or prints: one self-contained
//! HTML page (inline CSS and SVG, no script, no external link) written next
//! to the model by the GUI's save and `emcal run --headless`, and written
//! again when verified points are saved after the model. What it holds:
//! date, devices and their identities, the set-up's fixed transforms,
//! latency and drift, data counts and the robust gates' rejections,
//! coverage maps, every cross-validation candidate (table and plot), the
//! chosen model and why, the residual histogram, the distortion picture and
//! expected-error map per z layer ([`crate::core::distortion`]), warnings
//! and notices, verified points, and a place for the stale-calibration
//! alarm ([`ReportContext::alarm`]). Every string from outside (device
//! names, messages, file names) is HTML-escaped. Plots are drawn with
//! `plotters` (SVG backend only) in [`plots`]; the page in [`html`].

pub mod html;
pub mod plots;

use crate::app::wizard::{DeviceInfo, Level, Notice, VerifyPoint, Wizard};
use crate::core::calibration::Calibration;
use crate::core::hybrid::Setup;
use std::path::{Path, PathBuf};

/// A free-form section of the report: a title, paragraphs and an optional
/// table, every string escaped when written.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct ReportSection {
    pub title: String,
    pub paragraphs: Vec<String>,
    /// Column headers of the table (no table when empty).
    pub header: Vec<String>,
    pub rows: Vec<Vec<String>>,
}

/// What the report says beyond the calibration itself: who measured with
/// what, and what happened in the session.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct ReportContext {
    /// The devices as the wizard saw them at the time of the report.
    pub devices: Vec<DeviceInfo>,
    /// The fixed transforms the pairs were built with.
    pub setup: Option<Setup>,
    /// The operator's notices of the session (info, warnings, errors).
    pub notices: Vec<Notice>,
    /// The stale-calibration alarm's results (verify step, `serve`), when
    /// there are any: filled by the alarm, shown as its own section.
    pub alarm: Option<ReportSection>,
    /// More sections, shown after the verified points.
    pub extra: Vec<ReportSection>,
}

impl ReportContext {
    /// The context of a wizard's current session.
    pub fn of_wizard(w: &Wizard) -> Self {
        Self {
            devices: w.devices.clone(),
            setup: w.setup,
            notices: w.notices.clone(),
            alarm: {
                let rod = w.verify.alarm_summary().filter(|a| a.pairs > 0);
                let witness = w.verify.witness_summary().filter(|a| a.pairs > 0);
                match (rod, witness) {
                    (Some(r), w) => {
                        let mut section = alarm_section(&r);
                        if let Some(w) = w {
                            section.paragraphs.push(witness_paragraph(&w));
                            section.paragraphs.push(
                                "With the witness watched, it decides whether the field changed:                                  the rod's alarm raised while the witness held means the correction                                  was poor at that place (LOCAL), not a stale calibration."
                                    .into(),
                            );
                        }
                        Some(section)
                    }
                    (None, Some(w)) => Some(ReportSection {
                        title: "Stale-calibration alarm (verify step)".into(),
                        paragraphs: vec![witness_paragraph(&w)],
                        header: vec![],
                        rows: vec![],
                    }),
                    (None, None) => None,
                }
            },
            extra: vec![],
        }
    }
}

/// What the witness receiver's alarm saw, in one paragraph.
fn witness_paragraph(a: &crate::core::alarm::AlarmSummary) -> String {
    format!(
        "Witness receiver: {} readings over {:.1} s; raised {} time(s), stale for {:.1} s; largest \
         offset-to-allowance ratio {:.2}. At the end: {:?}.",
        a.pairs, a.watched_s, a.raised, a.stale_s, a.max_ratio, a.state
    )
}

/// The stale-calibration alarm's verify-step summary as a report section.
fn alarm_section(a: &crate::core::alarm::AlarmSummary) -> ReportSection {
    ReportSection {
        title: "Stale-calibration alarm (verify step)".into(),
        paragraphs: vec![format!(
            "{} pairs watched over {:.1} s; the alarm was raised {} time(s) and the calibration was stale for \
             {:.1} s; largest residual-to-expected ratio {:.2}; {} gross pair(s) held out. At the end: {:?}.",
            a.pairs, a.watched_s, a.raised, a.stale_s, a.max_ratio, a.gross_pairs, a.state
        )],
        header: vec![
            "time (s)".into(),
            "from".into(),
            "to".into(),
            "residual (mm)".into(),
            "expected (mm)".into(),
        ],
        rows: a
            .events
            .iter()
            .map(|e| {
                vec![
                    format!("{:.2}", e.t_s),
                    format!("{:?}", e.from),
                    format!("{:?}", e.status.state),
                    format!("{:.2}", e.status.residual_mm),
                    format!("{:.2}", e.status.expected_mm),
                ]
            })
            .collect(),
    }
}

impl Wizard {
    /// The report context of this session now.
    pub fn report_context(&self) -> ReportContext {
        ReportContext::of_wizard(self)
    }
}

/// Everything one report shows.
#[derive(Debug, Clone, Copy)]
pub struct ReportInput<'a> {
    pub calibration: &'a Calibration,
    pub context: &'a ReportContext,
    /// Points of the verify step (none when the report is written before it).
    pub verify_points: &'a [VerifyPoint],
    /// The model file the report belongs to.
    pub model_path: Option<&'a Path>,
}

/// The HTML report written next to a model: the JSON report's name with
/// `.html`, so `model.json` -> `report.html`, `foo.json` -> `foo.report.html`.
pub fn html_path_for(model_path: &Path) -> PathBuf {
    crate::app::session::report_path_for(model_path).with_extension("html")
}

/// Write the report atomically (temporary file + rename).
pub fn write_html(path: &Path, input: &ReportInput<'_>) -> std::io::Result<()> {
    let page = html::render(input, chrono::Local::now());
    crate::io::write_atomic(path, |w| w.write_all(page.as_bytes()))
}

fn level_text(l: Level) -> &'static str {
    match l {
        Level::Info => "info",
        Level::Warning => "warning",
        Level::Error => "error",
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::core::alarm::{AlarmEvent, AlarmState, AlarmStatus, AlarmSummary};

    #[test]
    fn the_alarm_summary_becomes_a_section_with_one_row_per_state_change() {
        let stale = AlarmStatus {
            state: AlarmState::Stale,
            residual_mm: 4.25,
            expected_mm: 1.5,
            ratio: 2.0,
            pairs: 40,
            t_s: 12.5,
            ..AlarmStatus::default()
        };
        let a = AlarmSummary {
            state: AlarmState::Stale,
            pairs: 400,
            watched_s: 20.0,
            raised: 1,
            stale_s: 7.5,
            max_ratio: 2.0,
            gross_pairs: 0,
            events: vec![AlarmEvent {
                t_s: 12.5,
                from: AlarmState::Holds,
                status: stale,
            }],
            last: stale,
        };
        let s = alarm_section(&a);
        assert!(s.paragraphs[0].contains("400 pairs watched over 20.0 s"));
        assert!(s.paragraphs[0].contains("raised 1 time(s)"));
        assert_eq!(s.rows, vec![vec!["12.50", "Holds", "Stale", "4.25", "1.50"]]);
        assert_eq!(s.rows[0].len(), s.header.len());
    }
}
