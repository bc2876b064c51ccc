//! The HTML calibration report: written by `run --headless --sim` next to
//! the model, well-formed (every tag balanced, SVGs included), self-contained
//! (no script, no external reference), its CV table equal to the JSON
//! report's numbers; strings from outside escaped; rewritten with the
//! verified points when they are saved after the model.

use crate::common::{emcal, p, stderr};
use emcal::app::headless::{Driver, sim_options};
use emcal::app::report::{ReportContext, ReportInput, ReportSection, html, html_path_for};
use emcal::app::wizard::{Action, DeviceInfo, Level, Notice, Step, Wizard};
use emcal::devices::DeviceStatus;
use emcal::devices::replay::{Pacing, Replay};
use emcal::devices::sim::{Pattern, Rig};
use quick_xml::events::Event;
use std::sync::Arc;
use std::time::Duration;

/// Parse `text` as XML: every start tag closed by an end tag of the same
/// name, attributes well-formed, nothing left open at the end. Returns the
/// number of elements per name of interest (`svg`, `table`, `section`).
fn well_formed(text: &str) -> std::collections::HashMap<String, usize> {
    let mut r = quick_xml::Reader::from_str(text);
    r.config_mut().check_end_names = true;
    let mut open: Vec<String> = vec![];
    let mut counts = std::collections::HashMap::new();
    loop {
        let at = r.buffer_position();
        match r.read_event() {
            Ok(Event::Start(e)) => {
                for a in e.attributes() {
                    a.unwrap_or_else(|err| panic!("bad attribute at byte {at}: {err}"));
                }
                let name = String::from_utf8(e.name().as_ref().to_vec()).unwrap();
                *counts.entry(name.clone()).or_insert(0) += 1;
                open.push(name);
            }
            Ok(Event::Empty(e)) => {
                for a in e.attributes() {
                    a.unwrap_or_else(|err| panic!("bad attribute at byte {at}: {err}"));
                }
                let name = String::from_utf8(e.name().as_ref().to_vec()).unwrap();
                *counts.entry(name).or_insert(0) += 1;
            }
            Ok(Event::End(e)) => {
                let name = String::from_utf8(e.name().as_ref().to_vec()).unwrap();
                assert_eq!(open.pop().as_deref(), Some(name.as_str()), "at byte {at}");
            }
            Ok(Event::Eof) => break,
            Ok(_) => {}
            Err(e) => panic!("not well-formed at byte {at}: {e}"),
        }
    }
    assert!(open.is_empty(), "left open: {open:?}");
    counts
}

/// The value of attribute `name` in each tag that has it, in order.
fn attribute_values<'a>(text: &'a str, name: &str) -> Vec<&'a str> {
    let key = format!(" {name}=\"");
    text.match_indices(&key)
        .map(|(i, _)| {
            let rest = &text[i + key.len()..];
            &rest[..rest.find('"').unwrap()]
        })
        .collect()
}

/// No script, no stylesheet or image from elsewhere, no link out.
fn assert_self_contained(page: &str) {
    let lower = page.to_lowercase();
    for bad in [
        "<script", "<link", "<img", "<iframe", " src=", " href=", "@import", "url(",
    ] {
        assert!(!lower.contains(bad), "the report holds {bad}");
    }
    // the only URLs are the SVG namespace names
    for (i, _) in lower.match_indices("http") {
        let tail = &lower[i..(i + 40).min(lower.len())];
        assert!(
            tail.starts_with("http://www.w3.org/"),
            "a URL in the report: {tail}"
        );
    }
}

#[test]
fn run_headless_writes_a_self_contained_report_with_the_json_reports_numbers() {
    for seed in ["1", "4"] {
        let dir = tempfile::tempdir().unwrap();
        let out = dir.path().join("run");
        let o = emcal(&[
            "run",
            "--headless",
            "--sim",
            "--skip-latency",
            "--seed",
            seed,
            "--out",
            p(&out),
        ]);
        assert!(o.status.success(), "{}", stderr(&o));
        let page_path = out.join("report.html");
        assert!(stderr(&o).contains(p(&page_path)), "{}", stderr(&o));
        let page = std::fs::read_to_string(&page_path).unwrap();
        let counts = well_formed(&page);
        // coverage maps (2 layers x 3), CV plots (2), histogram, distortion
        // (3 quantities x 2 layers + 3 colour bars)
        assert!(counts["svg"] >= 6 + 2 + 1 + 9, "{counts:?}");
        assert_self_contained(&page);
        for id in [
            "summary",
            "warnings",
            "devices",
            "setup",
            "data",
            "coverage",
            "cv",
            "residuals",
            "distortion",
            "verify",
        ] {
            assert!(page.contains(&format!("<section id=\"{id}\"")), "no section {id}");
        }
        assert!(page.contains("Simulated hybrid rig"), "the device is named");
        // the CV table is the JSON report's, row for row, number for number
        let json = emcal::io::model::read_report(&out.join("report.json")).unwrap();
        let labels = attribute_values(&page, "data-candidate");
        let pos = attribute_values(&page, "data-position-mm");
        let ori = attribute_values(&page, "data-orientation-deg");
        assert_eq!(labels.len(), json.cv.len());
        assert!(
            json.cv.len() > 5,
            "every candidate, splines too: {}",
            json.cv.len()
        );
        for (i, row) in json.cv.iter().enumerate() {
            assert_eq!(labels[i], html::escape(&row.candidate.label()));
            assert_eq!(pos[i].parse::<f64>().unwrap(), row.position_mm, "row {i}");
            assert_eq!(ori[i].parse::<f64>().unwrap(), row.orientation_deg, "row {i}");
            // and the number shown is that value
            assert!(page.contains(&format!("<td class=\"n\">{:.3}</td>", row.position_mm)));
        }
        let chosen = json.chosen_position.label();
        assert!(
            page.contains(&format!("<h3>Chosen: position {}", html::escape(&chosen))),
            "{chosen}"
        );
        assert!(page.contains(&html::escape(&json.selection_reason)));
        assert!(page.contains(&format!(
            "{:.2} ± {:.2} ms",
            json.latency_ms, json.latency_sigma_ms
        )));
        for w in &json.warnings {
            assert!(page.contains(&html::escape(w)), "warning {w} missing");
        }
        // printable: A4 pages, page breaks before the big sections
        assert!(page.contains("@media print") && page.contains("@page"));
        assert!(page.contains("class=\"page\""));
    }
}

fn calibration() -> emcal::core::calibration::Calibration {
    let rig = Rig::new(&sim_options(21));
    let v = rig.sweep(Pattern::C, 40.0, 211, 0.0);
    let w = rig.sweep(Pattern::C, 40.0, 212, 100.0);
    emcal::core::calibration::calibrate(
        &[&v, &w],
        &rig.nominal_setup(),
        emcal::core::calibration::LatencySource::FixedMs(28.0),
        &Default::default(),
    )
    .unwrap()
}

#[test]
fn strings_from_outside_are_escaped_everywhere() {
    let cal = calibration();
    let evil = "<script>alert(\"x\")</script> & <b onload='y'>";
    let context = ReportContext {
        devices: vec![DeviceInfo {
            name: evil.into(),
            status: DeviceStatus {
                connected: true,
                rate_hz: 40.0,
                message: evil.into(),
                faults: vec![(evil.into(), 3)],
                ..Default::default()
            },
            closed: None,
        }],
        setup: Some(Rig::new(&sim_options(21)).nominal_setup()),
        notices: vec![Notice {
            level: Level::Warning,
            text: evil.into(),
        }],
        alarm: Some(ReportSection {
            title: evil.into(),
            paragraphs: vec![evil.into()],
            header: vec![evil.into()],
            rows: vec![vec![evil.into()]],
        }),
        extra: vec![],
    };
    let dir = tempfile::tempdir().unwrap();
    let model = dir.path().join("my <model>.json");
    let input = ReportInput {
        calibration: &cal,
        context: &context,
        verify_points: &[],
        model_path: Some(&model),
    };
    let path = html_path_for(&model);
    assert_eq!(path.file_name().unwrap(), "my <model>.report.html");
    emcal::app::report::write_html(&path, &input).unwrap();
    let page = std::fs::read_to_string(&path).unwrap();
    well_formed(&page);
    assert_self_contained(&page);
    assert!(!page.contains(evil) && !page.contains("<b onload"));
    let escaped = html::escape(evil);
    // name, state, fault, notice, alarm title, paragraph, header, cell
    assert!(
        page.matches(escaped.as_str()).count() >= 8,
        "{}",
        page.matches(escaped.as_str()).count()
    );
    assert!(page.contains("my &lt;model&gt;.json"));
    // nothing but the report was left in the folder (atomic write)
    assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 1);
    assert_eq!(
        html_path_for(std::path::Path::new("a/model.json")),
        std::path::Path::new("a/report.html")
    );
}

#[test]
fn verified_points_saved_after_the_model_are_added_to_the_report() {
    let dir = tempfile::tempdir().unwrap();
    let opts = sim_options(8);
    let rig = Arc::new(Rig::new(&opts));
    let mut d = Driver::new(
        Wizard::new(opts.volume),
        &dir.path().join("session"),
        Duration::from_secs(120),
    );
    let script = d
        .session
        .add_simulated_rig(rig.clone(), Pattern::C, 40.0, 8, Pacing::AsFastAsPossible);
    d.session.act(Action::SetSetup(rig.nominal_setup()));
    d.session.act(Action::SetVolume(opts.volume));
    d.session.act(Action::Continue);
    d.session.act(Action::SkipRig);
    d.session.act(Action::SkipLatency);
    d.capture(&script).unwrap();
    d.capture(&script).unwrap();
    d.until("the compute step", |s| !s.wizard.computing()).unwrap();
    assert_eq!(d.session.step(), Step::Review);
    d.session.act(Action::Continue);
    let model_path = dir.path().join("saved").join("model.json");
    d.session.act(Action::Save {
        model_path: model_path.clone(),
    });
    d.until("saving", |s| s.wizard.saved.is_some()).unwrap();
    let html_path = dir.path().join("saved").join("report.html");
    let before = std::fs::read_to_string(&html_path).unwrap();
    assert!(before.contains("No point was verified"));
    // then verify: the rod held still at an inside grid node
    d.session.act(Action::Verify);
    assert_eq!(d.session.step(), Step::Verify);
    let cal = d.session.wizard.calibration.clone().unwrap();
    let grid = rig.truth_grid(20.0);
    let node = grid
        .measured
        .iter()
        .zip(&grid.truth)
        .filter(|(m, _)| cal.model.correct(m).inside)
        .map(|(_, t)| *t)
        .nth(10)
        .unwrap();
    let t0 = script.progress.last_t_s() + 1.0;
    d.session.add_device(Box::new(Replay::recording(
        "rod held still",
        rig.static_recording(&node, 2.0, 83, t0).recording,
        Pacing::AsFastAsPossible,
    )));
    d.until("a verified point", |s| !s.wizard.verify.points.is_empty())
        .unwrap();
    let points = d.session.wizard.verify.points.clone();
    d.session.act(Action::FinishVerify);
    let after = std::fs::read_to_string(&html_path).unwrap();
    well_formed(&after);
    assert!(!after.contains("No point was verified"));
    let p = points[0];
    let row = format!(
        "<td>1</td><td>({:.1}, {:.1}, {:.1})</td><td>({:.1}, {:.1}, {:.1})</td><td>{:.2}</td><td>{:.2}</td>",
        p.optical_mm[0],
        p.optical_mm[1],
        p.optical_mm[2],
        p.corrected_mm[0],
        p.corrected_mm[1],
        p.corrected_mm[2],
        p.error_mm,
        p.uncorrected_error_mm
    );
    assert!(after.contains(&row), "{row} not in the verify table");
    // the rest of the report is the saved calibration's
    let json = emcal::io::model::read_report(&dir.path().join("saved").join("report.json")).unwrap();
    assert!(after.contains(&format!("data-position-mm=\"{}\"", json.cv[0].position_mm)));
}
