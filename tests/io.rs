//! File formats: round trips (property tests for the CSVs), and every
//! malformed case rejected with a FormatError naming the file and line.

use emcal::core::hybrid::Setup;
use emcal::core::pose::{Pose, pose_from_parts, pose_to_parts};
use emcal::core::sample::{Device, Recording, Sample, Tool};
use emcal::io::FormatError;
use emcal::io::pose_csv::{self, PoseCsvReader, PoseCsvWriter, PoseRow};
use emcal::io::recording::{self, RecordingWriter, read_recording, write_recording};
use emcal::io::setup::{read_setup, write_setup};
use proptest::prelude::*;
use std::path::{Path, PathBuf};

fn write_tmp(dir: &Path, name: &str, text: &str) -> PathBuf {
    let p = dir.join(name);
    std::fs::write(&p, text).unwrap();
    p
}

/// Read `body` (after a valid header on line 1) and return the error.
fn recording_error(body: &str) -> FormatError {
    let dir = tempfile::tempdir().unwrap();
    let text = format!("{}\n{body}", recording::HEADER);
    let p = write_tmp(dir.path(), "bad.csv", &text);
    let e = read_recording(&p).expect_err("malformed file was accepted");
    assert_eq!(e.path, p, "error names the file");
    assert!(e.to_string().starts_with(&p.display().to_string()));
    e
}

const GOOD: &str = "magnetic,receiver,0.0,1,1,2,3,1,0,0,0\n";

#[test]
fn every_malformed_recording_row_is_rejected_at_its_line() {
    let cases: &[(&str, usize, &str)] = &[
        // body, expected line (header is line 1), a word the message must hold
        ("magnetic,receiver,0.0,1,1,2,3,1,0,0\n", 2, "fields"),
        ("magnetic,receiver,0.0,1,1,2,3,1,0,0,0,5,6\n", 2, "fields"),
        (
            &format!("{GOOD}electric,receiver,0.1,1,1,2,3,1,0,0,0\n"),
            3,
            "device",
        ),
        (&format!("{GOOD}magnetic,wand,0.1,1,1,2,3,1,0,0,0\n"), 3, "tool"),
        (
            &format!("{GOOD}optical,receiver,0.1,1,1,2,3,1,0,0,0\n"),
            3,
            "belongs",
        ),
        (
            &format!("{GOOD}magnetic,stylus,0.1,1,1,2,3,1,0,0,0\n"),
            3,
            "belongs",
        ),
        (
            &format!("{GOOD}# c\n\nmagnetic,receiver,0.1,1,1,abc,3,1,0,0,0\n"),
            5,
            "not a number",
        ),
        (
            &format!("{GOOD}magnetic,receiver,0.1,1,1,NaN,3,1,0,0,0\n"),
            3,
            "not finite",
        ),
        (
            &format!("{GOOD}magnetic,receiver,0.1,1,1,2,inf,1,0,0,0\n"),
            3,
            "not finite",
        ),
        (
            &format!("{GOOD}magnetic,receiver,0.1,1,1,2,3,1.5,0,0,0\n"),
            3,
            "norm",
        ),
        (
            &format!("{GOOD}magnetic,receiver,0.1,2,1,2,3,1,0,0,0\n"),
            3,
            "valid",
        ),
        (
            &format!("{GOOD}magnetic,receiver,x,1,1,2,3,1,0,0,0\n"),
            3,
            "column t",
        ),
        (
            &format!("{GOOD}magnetic,receiver,nan,0,1,2,3,1,0,0,0\n"),
            3,
            "not finite",
        ),
        // backwards within the receiver stream, after an optical row with an earlier stamp
        (
            "magnetic,receiver,1.0,1,1,2,3,1,0,0,0\noptical,stylus,0.5,1,0,0,0,1,0,0,0\n\
             magnetic,receiver,0.9,1,1,2,3,1,0,0,0\n",
            4,
            "backwards",
        ),
    ];
    for (body, line, word) in cases {
        let e = recording_error(body);
        assert_eq!(e.line, Some(*line), "case {body:?}: {e}");
        assert!(
            e.message.contains(word),
            "case {body:?}: message `{}` lacks `{word}`",
            e.message
        );
    }
}

#[test]
fn recording_header_errors_and_frame_column() {
    let dir = tempfile::tempdir().unwrap();
    let p = write_tmp(
        dir.path(),
        "h.csv",
        "# comment\ndevice,tool,t,valid,x,y,z,qw,qx,qy\n",
    );
    let e = read_recording(&p).unwrap_err();
    assert_eq!(e.line, Some(2));
    assert!(e.message.contains("header"));
    let p = write_tmp(dir.path(), "e.csv", "# only a comment\n\n");
    assert!(read_recording(&p).unwrap_err().message.contains("header"));
    // frame column: values, empty allowed, garbage rejected
    let p = write_tmp(
        dir.path(),
        "f.csv",
        &format!(
            "{}\nmagnetic,receiver,0.0,1,1,2,3,1,0,0,0,17\noptical,stylus,0.0,1,1,2,3,1,0,0,0,\n",
            recording::HEADER_WITH_FRAME
        ),
    );
    let r = read_recording(&p).unwrap();
    assert_eq!(r.samples[0].frame, Some(17));
    assert_eq!(r.samples[1].frame, None);
    let p = write_tmp(
        dir.path(),
        "g.csv",
        &format!(
            "{}\nmagnetic,receiver,0.0,1,1,2,3,1,0,0,0,-3\n",
            recording::HEADER_WITH_FRAME
        ),
    );
    let e = read_recording(&p).unwrap_err();
    assert_eq!(e.line, Some(2));
    assert!(e.message.contains("frame"));
    // a missing file names its path
    let missing = dir.path().join("nope.csv");
    assert!(
        read_recording(&missing)
            .unwrap_err()
            .to_string()
            .contains("nope.csv")
    );
}

#[test]
fn invalid_rows_may_carry_nan_and_a_file_without_a_tool_is_not_an_error_here() {
    let dir = tempfile::tempdir().unwrap();
    let p = write_tmp(
        dir.path(),
        "i.csv",
        &format!(
            "{}\r\noptical,stylus,0.0,0,NaN,NaN,NaN,NaN,NaN,NaN,NaN\r\noptical,stylus,0.1,0,0,0,0,0,0,0,0\r\n\
             optical,generator,0.1,0,,,,,,,\r\n",
            recording::HEADER
        ),
    );
    let r = read_recording(&p).unwrap();
    assert_eq!(r.samples.len(), 3);
    // a spreadsheet's byte-order mark before the header is accepted
    let with_bom = format!("\u{feff}{}", std::fs::read_to_string(&p).unwrap());
    let q = write_tmp(dir.path(), "bom.csv", &with_bom);
    assert_eq!(read_recording(&q).unwrap(), r);
    let q = write_tmp(
        dir.path(),
        "bom_poses.csv",
        "\u{feff}t,valid,x,y,z,qw,qx,qy,qz\n0,1,0,0,0,1,0,0,0\n",
    );
    assert_eq!(pose_csv::read_poses(&q).unwrap().len(), 1);
    assert!(
        r.samples
            .iter()
            .all(|s| !s.valid && s.tool_in_device == Pose::identity())
    );
    assert_eq!(r.count(Tool::Receiver), (0, 0));
}

#[test]
fn identical_timestamps_in_one_stream_and_backwards_across_streams_are_fine() {
    let dir = tempfile::tempdir().unwrap();
    let p = write_tmp(
        dir.path(),
        "ok.csv",
        &format!(
            "{}\nmagnetic,receiver,1.0,1,0,0,0,1,0,0,0\nmagnetic,receiver,1.0,1,0,0,0,1,0,0,0\n\
             optical,stylus,0.5,1,0,0,0,1,0,0,0\noptical,generator,0.4,1,0,0,0,1,0,0,0\n",
            recording::HEADER
        ),
    );
    assert_eq!(read_recording(&p).unwrap().samples.len(), 4);
}

fn arb_pose() -> impl Strategy<Value = Pose> {
    (
        prop::array::uniform3(-1.0e3..1.0e3f64),
        prop::array::uniform4(-1.0..1.0f64),
    )
        .prop_filter_map("degenerate quaternion", |(t, q)| {
            let n = q.iter().map(|v| v * v).sum::<f64>().sqrt();
            (n > 1e-3).then(|| {
                let s = if q[0] < 0.0 { -1.0 } else { 1.0 } / n;
                pose_from_parts(t, [q[0] * s, q[1] * s, q[2] * s, q[3] * s]).unwrap()
            })
        })
}

fn arb_recording() -> impl Strategy<Value = Recording> {
    let row = (
        0usize..3,
        0.0..0.5f64,
        any::<bool>(),
        arb_pose(),
        prop::option::of(any::<u64>()),
    );
    (prop::collection::vec(row, 0..40), any::<bool>()).prop_map(|(rows, frames)| {
        let mut t = [0.0f64; 3];
        let samples = rows
            .into_iter()
            .map(|(k, dt, valid, pose, frame)| {
                let tool = [Tool::Receiver, Tool::Generator, Tool::Stylus][k];
                t[k] += dt; // never backwards within a tool's stream
                Sample {
                    device: tool.device(),
                    tool,
                    t_host_s: t[k],
                    valid,
                    tool_in_device: pose,
                    frame: if frames { frame } else { None },
                }
            })
            .collect();
        Recording { samples }
    })
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(64))]

    #[test]
    fn recording_round_trips_exactly(rec in arb_recording()) {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("r.csv");
        write_recording(&p, &rec).unwrap();
        let back = read_recording(&p).unwrap();
        prop_assert_eq!(&back, &rec);
        // the frame column is written only when a sample has a frame counter
        let first = std::fs::read_to_string(&p).unwrap().lines().next().unwrap().to_string();
        let has_frames = rec.samples.iter().any(|s| s.frame.is_some());
        prop_assert_eq!(first.ends_with(",frame"), has_frames);
        // the appending writer produces a file that reads back the same
        let q = dir.path().join("live.csv");
        let mut w = RecordingWriter::create(&q).unwrap();
        for chunk in rec.samples.chunks(7) {
            w.append(chunk).unwrap();
        }
        prop_assert_eq!(read_recording(&q).unwrap(), rec);
    }

    #[test]
    fn pose_csv_round_trips_exactly(
        rows in prop::collection::vec((-1.0e6..1.0e6f64, any::<bool>(), arb_pose(), any::<bool>()), 0..40),
        with_inside in any::<bool>(),
    ) {
        let rows: Vec<PoseRow> = rows
            .into_iter()
            .map(|(t_s, valid, pose, inside)| PoseRow {
                t_s,
                valid,
                receiver_in_transmitter: pose,
                inside: with_inside.then_some(inside),
                expected_error_mm: with_inside.then_some(if valid { 0.125 } else { 2.5 }),
            })
            .collect();
        let mut bytes = Vec::new();
        let mut w = PoseCsvWriter::new(&mut bytes, with_inside).unwrap();
        for r in &rows {
            w.write(r).unwrap();
        }
        w.finish().unwrap();
        let reader = PoseCsvReader::new(&bytes[..], Path::new("mem.csv")).unwrap();
        prop_assert_eq!(reader.has_inside(), with_inside);
        let back: Vec<PoseRow> = reader.collect::<Result<_, _>>().unwrap();
        prop_assert_eq!(back, rows);
    }
}

#[test]
fn recording_values_survive_with_the_digits_written() {
    // an awkward value: 0.1 + 0.2 is not 0.3 in binary; the file must keep it
    let t = 0.1 + 0.2;
    let rec = Recording {
        samples: vec![Sample {
            device: Device::Magnetic,
            tool: Tool::Receiver,
            t_host_s: t,
            valid: true,
            tool_in_device: pose_from_parts([1.0 / 3.0, -2e-300, 1e300], [1.0, 0.0, 0.0, 0.0]).unwrap(),
            frame: None,
        }],
    };
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("r.csv");
    write_recording(&p, &rec).unwrap();
    let text = std::fs::read_to_string(&p).unwrap();
    assert!(text.contains("0.30000000000000004"), "{text}");
    assert_eq!(read_recording(&p).unwrap(), rec);
}

#[test]
fn malformed_pose_csv_rows_are_rejected_at_their_line() {
    let cases: &[(&str, usize, &str)] = &[
        ("t,valid,x,y,z,qw,qx,qy\n", 1, "header"),
        ("t,valid,x,y,z,qw,qx,qy,qz\n0,1,0,0,0,1,0,0\n", 2, "fields"),
        (
            "t,valid,x,y,z,qw,qx,qy,qz\n0,1,0,0,0,1,0,0,0\n#c\n1,1,0,0,q,1,0,0,0\n",
            4,
            "not a number",
        ),
        (
            "t,valid,x,y,z,qw,qx,qy,qz\n0,1,0,0,0,NaN,0,0,0\n",
            2,
            "not finite",
        ),
        ("t,valid,x,y,z,qw,qx,qy,qz\n0,1,0,0,0,0.5,0,0,0\n", 2, "norm"),
        (
            "t,valid,x,y,z,qw,qx,qy,qz,inside\n0,1,0,0,0,1,0,0,0,yes\n",
            2,
            "inside",
        ),
    ];
    let dir = tempfile::tempdir().unwrap();
    for (text, line, word) in cases {
        let p = write_tmp(dir.path(), "p.csv", text);
        let e = match PoseCsvReader::open(&p) {
            Err(e) => e,
            Ok(r) => r
                .collect::<Result<Vec<_>, _>>()
                .expect_err("malformed file was accepted"),
        };
        assert_eq!(e.path, p);
        assert_eq!(e.line, Some(*line), "case {text:?}: {e}");
        assert!(
            e.message.contains(word),
            "case {text:?}: `{}` lacks `{word}`",
            e.message
        );
    }
    // invalid rows may carry NaN and stay invalid
    let p = write_tmp(
        dir.path(),
        "ok.csv",
        "t,valid,x,y,z,qw,qx,qy,qz\n0,0,NaN,NaN,NaN,NaN,NaN,NaN,NaN\n",
    );
    let rows = pose_csv::read_poses(&p).unwrap();
    assert!(!rows[0].valid && rows[0].receiver_in_transmitter == Pose::identity());
}

fn setup_a() -> Setup {
    let h = 0.3f64;
    Setup {
        transmitter_in_generator_marker: pose_from_parts([10.0, -20.5, 300.25], [h.cos(), 0.0, h.sin(), 0.0])
            .unwrap(),
        receiver_in_stylus_marker: pose_from_parts([0.0, 0.0, -123.4], [0.5, 0.5, 0.5, 0.5]).unwrap(),
    }
}

#[test]
fn an_absurd_setup_translation_is_refused_with_its_line() {
    let dir = tempfile::tempdir().unwrap();
    let text = "{\"transmitter_in_generator_marker\": {\"translation_mm\": [1, 2, 3], \"rotation_wxyz\": [1, 0, 0, 0]},\n\
                \"receiver_in_stylus_marker\": {\"translation_mm\": [0, 1e19, -100], \"rotation_wxyz\": [1, 0, 0, 0]}}\n";
    let p = write_tmp(dir.path(), "setup.json", text);
    let e = read_setup(&p).unwrap_err();
    assert_eq!(e.line, Some(2), "{e}");
    assert!(e.message.contains("not physical"), "{e}");
}

#[test]
fn unknown_nested_model_keys_are_refused() {
    let (model, report) = sample_model();
    let good = model_io::model_to_json(&model_io::ModelFile::new(&model, &report)).unwrap();
    let dir = tempfile::tempdir().unwrap();
    for (path, what) in [
        (&["model", "region"][..], "region"),
        (&["model", "position", "normalisation"][..], "normalisation"),
        (&["report", "latency"][..], "latency"),
        (&["report", "points"][..], "points"),
    ] {
        let mut v: serde_json::Value = serde_json::from_str(&good).unwrap();
        let mut at = &mut v;
        for k in path {
            at = &mut at[*k];
        }
        at.as_object_mut().unwrap().insert("surprise".into(), 1.into());
        let p = write_tmp(dir.path(), "m.json", &v.to_string());
        let e = load_model(&p).expect_err(what);
        assert!(e.message.contains("surprise"), "{what}: {e}");
    }
}

#[test]
fn setup_round_trips_and_reads_the_documented_shape() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("setup.json");
    let s = setup_a();
    write_setup(&p, &s).unwrap();
    let back = read_setup(&p).unwrap();
    assert_eq!(
        pose_to_parts(&back.transmitter_in_generator_marker),
        pose_to_parts(&s.transmitter_in_generator_marker)
    );
    assert_eq!(
        pose_to_parts(&back.receiver_in_stylus_marker),
        pose_to_parts(&s.receiver_in_stylus_marker)
    );
    // hand-written file in the documented shape
    let p = write_tmp(
        dir.path(),
        "hand.json",
        r#"{"transmitter_in_generator_marker": {"translation_mm": [1, 2, 3], "rotation_wxyz": [1, 0, 0, 0]},
            "receiver_in_stylus_marker": {"translation_mm": [0, 0, -100], "rotation_wxyz": [0, 0, 0, 1]}}"#,
    );
    let s = read_setup(&p).unwrap();
    assert_eq!(
        s.transmitter_in_generator_marker.translation.vector.as_slice(),
        &[1.0, 2.0, 3.0]
    );
    let p_stylus = s.receiver_in_stylus_marker * nalgebra::Point3::new(1.0, 0.0, 0.0);
    assert!((p_stylus - nalgebra::Point3::new(-1.0, 0.0, -100.0)).norm() < 1e-12);
}

#[test]
fn malformed_setup_files_name_file_and_line() {
    let good_pose = r#"{"translation_mm": [0, 0, 0], "rotation_wxyz": [1, 0, 0, 0]}"#;
    let cases: Vec<(String, usize, &str)> = vec![
        (
            format!(
                "{{\n\"transmitter_in_generator_marker\": {good_pose},\n\"receiver_in_stylus_marker\": {good_pose},\n\"colour\": 1\n}}"
            ),
            4,
            "unknown field",
        ),
        (
            format!("{{\n\"transmitter_in_generator_marker\": {good_pose}\n}}"),
            3,
            "missing field",
        ),
        (
            format!(
                "{{\n\"transmitter_in_generator_marker\": {good_pose},\n\"receiver_in_stylus_marker\": {{\"translation_mm\": [0, 0], \"rotation_wxyz\": [1, 0, 0, 0]}}\n}}"
            ),
            3,
            "",
        ),
        (
            format!(
                "{{\n\"transmitter_in_generator_marker\": {good_pose},\n\n\"receiver_in_stylus_marker\": {{\"translation_mm\": [0, 0, 0], \"rotation_wxyz\": [2, 0, 0, 0]}}\n}}"
            ),
            4,
            "receiver_in_stylus_marker",
        ),
        ("{\n\"transmitter_in_generator_marker\": \n".to_string(), 3, "EOF"),
    ];
    let dir = tempfile::tempdir().unwrap();
    for (text, line, word) in cases {
        let p = write_tmp(dir.path(), "s.json", &text);
        let e = read_setup(&p).unwrap_err();
        assert_eq!(e.path, p);
        assert_eq!(e.line, Some(line), "case {text}: {e}");
        assert!(
            e.message.contains(word),
            "case {text}: `{}` lacks `{word}`",
            e.message
        );
    }
}

#[test]
fn reading_a_recording_is_fast() {
    // ~200k rows; the target is ~1 M rows/s in release. This is an upper
    // bound loose enough for the test profile on a busy 2-core machine.
    let n = 200_000;
    let mut text = String::from(recording::HEADER);
    text.push('\n');
    for i in 0..n {
        let t = i as f64 * 0.01;
        text.push_str(&format!(
            "magnetic,receiver,{t},1,{},{},{},0.9238795325112867,0,0.3826834323650898,0\n",
            t * 1.5,
            -t,
            0.25 * t
        ));
    }
    let dir = tempfile::tempdir().unwrap();
    let p = write_tmp(dir.path(), "big.csv", &text);
    let start = std::time::Instant::now();
    let rec = read_recording(&p).unwrap();
    let secs = start.elapsed().as_secs_f64();
    assert_eq!(rec.samples.len(), n);
    eprintln!(
        "read {n} rows in {secs:.3} s ({:.2} M rows/s)",
        n as f64 / secs / 1e6
    );
    assert!(secs < 5.0, "reading {n} rows took {secs} s");
}

// ---------------------------------------------------------------- model JSON

use emcal::core::basis::{Normalisation, n_terms};
use emcal::core::calibration::{FitReport, PointCounts};
use emcal::core::coverage::{SampledRegion, TargetVolume};
use emcal::core::model::{DistortionModel, FieldFamily, PolynomialField, VectorField};
use emcal::core::selection::{CvReport, CvRow, CvScheme};
use emcal::core::temporal::{LatencyMethod, LatencyReport};
use emcal::io::model::{self as model_io, load_model, read_report, save_model, write_report};

fn field(degree: u32, scale: f64) -> VectorField {
    VectorField::Polynomial(PolynomialField {
        degree,
        normalisation: Normalisation {
            centre_mm: [10.0, -5.0, 150.0],
            half_extent_mm: [100.0, 100.0, 10.0],
        },
        coefficients: (0..n_terms(degree))
            .map(|i| [scale * i as f64 + 0.1, -0.2 * scale, 1.0 / (i as f64 + 3.0)])
            .collect(),
    })
}

fn volume() -> TargetVolume {
    TargetVolume {
        centre_mm: [10.0, -5.0, 150.0],
        size_mm: [200.0, 200.0, 20.0],
    }
}

fn sample_model() -> (DistortionModel, FitReport) {
    let model = DistortionModel {
        position: field(3, 1.5),
        orientation: field(1, 0.01),
        region: SampledRegion::whole(volume()),
    };
    let report = FitReport {
        latency: LatencyReport {
            method: LatencyMethod::InPlace,
            latency_ms: 28.3,
            sigma_ms: 0.21,
            drift_ppm: -3.5,
            drift_sigma_ppm: 2.0,
            t_ref_s: 12.5,
            identifiable: true,
            speed_mm_s: 180.0,
            implied_position_error_mm: 0.0378,
            points: 812,
            notes: vec!["in-place strokes".into()],
        },
        cv: CvReport {
            scheme: CvScheme::TwoFold,
            rows: (0..=4)
                .map(|d| CvRow {
                    candidate: FieldFamily::Polynomial { degree: d },
                    position_mm: 20.0 / (d as f64 + 1.0),
                    orientation_deg: 2.0 / (d as f64 + 1.0),
                    all_position_mm: 25.0 / (d as f64 + 1.0),
                    all_orientation_deg: 2.5 / (d as f64 + 1.0),
                })
                .chain(std::iter::once(CvRow {
                    candidate: FieldFamily::Spline {
                        centre_spacing_mm: 25.0,
                        smoothing: 1e-4,
                        tail_degree: 3,
                    },
                    position_mm: 3.5,
                    orientation_deg: 0.3,
                    all_position_mm: 4.0,
                    all_orientation_deg: 0.35,
                }))
                .collect(),
            chosen_position: FieldFamily::Polynomial { degree: 3 },
            chosen_orientation: FieldFamily::Polynomial { degree: 1 },
            reason: "position: poly 3 has the least cross-validated error".into(),
            estimated_accuracy_mm: 0.93,
            estimated_accuracy_deg: 0.4,
            eq18_position_mm: 0.0,
            eq18_orientation_deg: 0.0,
            noise_position_rms_mm: 0.0,
            noise_orientation_rms_deg: 0.0,
            held_out_inside_fraction: 0.8,
        },
        points: PointCounts {
            per_sweep: vec![1600, 1580],
            total: 3180,
            dropped: 12,
            invalid: 3,
        },
        rejected: emcal::core::robust::Rejections {
            non_physical: 1,
            spikes: 4,
            residual_outliers: 2,
            misfit: 1,
        },
        volume: volume(),
        coverage_fraction: 0.85,
        inside_fraction: 0.9,
        uncorrected_mean_mm: 21.7,
        corrected_residual_mean_mm: 0.61,
        better_than_uncorrected: true,
        warnings: vec!["a warning, with \"quotes\"".into()],
        witness: Some(emcal::core::alarm::WitnessReference {
            position_mm: [-130.0, -130.0, 150.0],
            noise_rms_mm: 1.8,
            readings: 2800,
        }),
    };
    (model, report)
}

/// Validate a JSON file against a schema in assets/ with the third-party
/// `jsonschema` Python package. Returns None when the peer is missing and
/// not required (the caller skips), Some(Ok) if valid, Some(Err(msg)) if not.
pub(crate) fn validate_with_jsonschema(schema: &str, doc: &Path) -> Option<Result<(), String>> {
    const SCRIPT: &str = r#"
import json, sys, pathlib
try:
    import jsonschema
    from referencing import Registry, Resource
except ImportError as e:
    print("MISSING", e); sys.exit(3)
assets, schema_name, doc = pathlib.Path(sys.argv[1]), sys.argv[2], sys.argv[3]
resources = []
for p in assets.glob("*.schema.json"):
    s = json.loads(p.read_text())
    resources.append((s["$id"], Resource.from_contents(s)))
registry = Registry().with_resources(resources)
schema = json.loads((assets / schema_name).read_text())
jsonschema.Draft202012Validator.check_schema(schema)
v = jsonschema.Draft202012Validator(schema, registry=registry,
    format_checker=jsonschema.Draft202012Validator.FORMAT_CHECKER)
errors = sorted(v.iter_errors(json.loads(pathlib.Path(doc).read_text())), key=str)
for e in errors:
    print("INVALID", list(e.absolute_path), e.message)
sys.exit(1 if errors else 0)
"#;
    let required = std::env::var("EMCAL_REQUIRE_PEERS").is_ok_and(|v| v == "1");
    let assets = Path::new(env!("CARGO_MANIFEST_DIR")).join("assets");
    let out = std::process::Command::new("python3")
        .arg("-c")
        .arg(SCRIPT)
        .arg(&assets)
        .arg(schema)
        .arg(doc)
        .output();
    let out = match out {
        Ok(o) => o,
        Err(e) => {
            assert!(!required, "EMCAL_REQUIRE_PEERS=1 but python3 cannot run: {e}");
            eprintln!("note: python3 not available ({e}); schema check skipped");
            return None;
        }
    };
    let text = format!(
        "{}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    match out.status.code() {
        Some(0) => Some(Ok(())),
        Some(3) => {
            assert!(
                !required,
                "EMCAL_REQUIRE_PEERS=1 but the jsonschema package is missing: {text}"
            );
            eprintln!("note: python jsonschema not installed; schema check skipped");
            None
        }
        Some(1) if text.contains("INVALID") => Some(Err(text)),
        _ => panic!("schema validator failed to run: {text}"),
    }
}

#[test]
fn model_round_trips_with_all_its_parts() {
    let (model, report) = sample_model();
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("model.json");
    let before = chrono::Utc::now();
    save_model(&p, &model, &report).unwrap();
    let f = load_model(&p).unwrap();
    assert_eq!(f.model, model);
    assert_eq!(f.report, report);
    assert_eq!(f.target_volume, report.volume);
    assert_eq!((f.format.as_str(), f.version), ("emcal-model", 1));
    assert_eq!(f.emcal_version, env!("CARGO_PKG_VERSION"));
    let age = (chrono::Utc::now() - f.created).num_seconds();
    assert!(f.created <= chrono::Utc::now() && (f.created - before).num_seconds() >= -1 && age < 60);
    // the documented top-level keys are there, the creation time as RFC 3339
    let v: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&p).unwrap()).unwrap();
    for key in [
        "format",
        "version",
        "emcal_version",
        "created",
        "frame_convention",
        "units",
        "target_volume",
    ] {
        assert!(v.get(key).is_some(), "missing {key}");
    }
    assert!(chrono::DateTime::parse_from_rfc3339(v["created"].as_str().unwrap()).is_ok());
    assert_eq!(v["model"]["position"]["family"]["degree"], 3);
    assert_eq!(
        v["model"]["position"]["coefficients"].as_array().unwrap().len(),
        20
    );
}

#[test]
fn saved_model_and_report_validate_against_their_json_schemas() {
    let (model, report) = sample_model();
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("model.json");
    save_model(&p, &model, &report).unwrap();
    let Some(result) = validate_with_jsonschema("model.schema.json", &p) else {
        return;
    };
    result.unwrap();
    let r = dir.path().join("report.json");
    write_report(&r, &report).unwrap();
    validate_with_jsonschema("report.schema.json", &r)
        .unwrap()
        .unwrap();
    // the schema is not vacuous: a wrong version and a missing field fail it
    let mut v: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&p).unwrap()).unwrap();
    v["version"] = 2.into();
    v["model"]["position"]
        .as_object_mut()
        .unwrap()
        .remove("coefficients");
    let bad = dir.path().join("bad.json");
    std::fs::write(&bad, v.to_string()).unwrap();
    let err = validate_with_jsonschema("model.schema.json", &bad)
        .unwrap()
        .unwrap_err();
    assert!(err.contains("version") && err.contains("'position'"), "{err}");
}

#[test]
fn report_json_has_the_headline_numbers_and_round_trips() {
    let (_, report) = sample_model();
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("report.json");
    write_report(&p, &report).unwrap();
    let v: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&p).unwrap()).unwrap();
    assert_eq!(v["latency_ms"], 28.3);
    assert_eq!(v["latency_sigma_ms"], 0.21);
    assert_eq!(v["drift_ppm"], -3.5);
    assert_eq!(v["cv"][2]["position_mm"], 20.0 / 3.0);
    assert_eq!(v["chosen_position"]["kind"], "polynomial");
    assert_eq!(v["chosen_position"]["degree"], 3);
    assert_eq!(v["cv"][5]["candidate"]["kind"], "spline");
    assert_eq!(v["estimated_accuracy_mm"], 0.93);
    assert_eq!(v["points"]["total"], 3180);
    assert_eq!(v["coverage_fraction"], 0.85);
    assert_eq!(v["warnings"][0], "a warning, with \"quotes\"");
    assert_eq!(read_report(&p).unwrap().to_fit_report(), report);
}

#[test]
fn model_loading_rejects_other_formats_versions_and_malformed_content() {
    let (model, report) = sample_model();
    let good = model_io::model_to_json(&model_io::ModelFile::new(&model, &report)).unwrap();
    let line_of = |text: &str, needle: &str| text[..text.find(needle).unwrap()].matches('\n').count() + 1;
    let dir = tempfile::tempdir().unwrap();
    let check = |text: &str, line: Option<usize>, word: &str| {
        let p = write_tmp(dir.path(), "m.json", text);
        let e = load_model(&p).expect_err("malformed model accepted");
        assert_eq!(e.path, p);
        assert_eq!(e.line, line, "`{}`", e.message);
        assert!(e.message.contains(word), "`{}` lacks `{word}`", e.message);
    };
    // another format; a newer version; no version
    let t = good.replacen("\"emcal-model\"", "\"emcal-report\"", 1);
    check(&t, Some(line_of(&t, "\"format\"")), "not an emcal-model");
    let t = good.replacen("\"version\": 1", "\"version\": 2", 1);
    check(
        &t,
        Some(line_of(&t, "\"version\"")),
        "unsupported emcal-model version 2",
    );
    check(&good.replacen("\"version\": 1,", "", 1), None, "no `version`");
    // an unknown top-level field
    let t = good.replacen("{", "{\n  \"extra\": true,", 1);
    check(&t, Some(2), "unknown field `extra`");
    // coefficient count not matching the degree (position: degree 3 needs 20)
    let mut v: serde_json::Value = serde_json::from_str(&good).unwrap();
    v["model"]["position"]["coefficients"]
        .as_array_mut()
        .unwrap()
        .pop();
    let t = serde_json::to_string_pretty(&v).unwrap();
    check(
        &t,
        Some(line_of(&t, "\"position\"")),
        "needs 20 coefficient rows, found 19",
    );
    // a number JSON cannot hold as f64
    let t = good.replacen("\"coverage_fraction\": 0.85", "\"coverage_fraction\": 1e999", 1);
    check(&t, Some(line_of(&t, "1e999")), "out of range");
    // a non-positive normalisation
    let mut v: serde_json::Value = serde_json::from_str(&good).unwrap();
    v["model"]["orientation"]["normalisation"]["half_extent_mm"][1] = 0.0.into();
    let t = serde_json::to_string_pretty(&v).unwrap();
    check(
        &t,
        Some(line_of(&t, "\"orientation\"")),
        "half extents of at least 1 mm",
    );
    // truncated file
    // truncated file: the error is at its end
    let t = &good[..good.len() / 2];
    check(t, Some(t.matches('\n').count() + 1), "EOF");
}

#[test]
fn a_model_that_could_not_be_loaded_back_is_never_written() {
    let (mut model, report) = sample_model();
    model.position.as_polynomial_mut().unwrap().coefficients[4][1] = f64::NAN;
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("model.json");
    let e = save_model(&p, &model, &report).unwrap_err();
    assert_eq!(e.kind(), std::io::ErrorKind::InvalidData);
    assert!(!p.exists());
    assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 0);
}

/// The fenced code blocks of docs/FORMATS.md, in order.
pub(crate) fn doc_blocks() -> Vec<String> {
    let doc = std::fs::read_to_string(Path::new(env!("CARGO_MANIFEST_DIR")).join("docs/FORMATS.md")).unwrap();
    let mut blocks = vec![];
    let mut cur: Option<String> = None;
    for line in doc.lines() {
        if line.starts_with("```") {
            match cur.take() {
                Some(b) => blocks.push(b),
                None => cur = Some(String::new()),
            }
        } else if let Some(b) = cur.as_mut() {
            b.push_str(line);
            b.push('\n');
        }
    }
    blocks
}

#[test]
fn the_examples_in_formats_md_read_as_documented() {
    let blocks = doc_blocks();
    let dir = tempfile::tempdir().unwrap();
    let rec_text = blocks
        .iter()
        .find(|b| b.starts_with("# emcal recording"))
        .unwrap();
    let rec = read_recording(&write_tmp(dir.path(), "r.csv", rec_text)).unwrap();
    assert_eq!(rec.samples.len(), 4);
    assert_eq!(rec.count(Tool::Stylus), (2, 1));
    assert_eq!(rec.samples[2].frame, Some(88));
    let setup_text = blocks
        .iter()
        .find(|b| b.contains("\"receiver_in_stylus_marker\""))
        .unwrap();
    let s = read_setup(&write_tmp(dir.path(), "s.json", setup_text)).unwrap();
    assert_eq!(s.receiver_in_stylus_marker.translation.vector.z, -150.0);
    for b in blocks.iter().filter(|b| b.starts_with("t,valid")) {
        let rows = pose_csv::read_poses(&write_tmp(dir.path(), "p.csv", b)).unwrap();
        assert_eq!(rows.len(), 2);
        assert!(rows[0].valid && !rows[1].valid);
    }
}

/// A reader that fails once its data is used up, like a device or pipe
/// that breaks: a streaming reader must hand out the rows before that.
struct BreaksAfter(std::io::Cursor<Vec<u8>>);

impl std::io::Read for BreaksAfter {
    fn read(&mut self, buf: &mut [u8]) -> std::io::Result<usize> {
        match self.0.read(buf)? {
            0 => Err(std::io::Error::other("link lost")),
            n => Ok(n),
        }
    }
}

#[test]
fn the_pose_reader_streams_rows_before_the_input_ends() {
    let data = b"t,valid,x,y,z,qw,qx,qy,qz\n0.5,1,1,2,3,1,0,0,0\n".to_vec();
    let input = std::io::BufReader::with_capacity(16, BreaksAfter(std::io::Cursor::new(data)));
    let mut rows = PoseCsvReader::new(input, Path::new("pipe")).unwrap();
    let first = rows.next().unwrap().unwrap();
    assert_eq!(first.t_s, 0.5);
    assert_eq!(
        first.receiver_in_transmitter.translation.vector.as_slice(),
        &[1.0, 2.0, 3.0]
    );
    let e = rows.next().unwrap().unwrap_err();
    assert_eq!(e.line, Some(3));
    assert!(e.message.contains("link lost"), "{e}");
    assert!(rows.next().is_none());
}

#[test]
fn a_setups_uncertainty_round_trips_is_optional_and_bad_sigmas_are_refused_at_their_line() {
    use emcal::core::hybrid::SetupUncertainty;
    use emcal::io::setup::{read_setup_with_uncertainty, write_setup_with};
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("setup.json");
    let u = SetupUncertainty {
        transmitter_sigma_mm: 0.12,
        transmitter_sigma_deg: 0.04,
        receiver_sigma_mm: 0.08,
        receiver_sigma_deg: 0.03,
    };
    write_setup_with(&p, &setup_a(), Some(&u)).unwrap();
    let (back, back_u) = read_setup_with_uncertainty(&p).unwrap();
    assert_eq!(back_u, Some(u));
    assert_eq!(
        pose_to_parts(&back.receiver_in_stylus_marker),
        pose_to_parts(&setup_a().receiver_in_stylus_marker)
    );
    // the plain reader takes the same file; a file without it has none
    assert!(read_setup(&p).is_ok());
    write_setup(&p, &setup_a()).unwrap();
    assert!(!std::fs::read_to_string(&p).unwrap().contains("uncertainty"));
    assert_eq!(read_setup_with_uncertainty(&p).unwrap().1, None);
    // a negative or non-physical sigma, or an unknown key in it, is refused with its line
    let good_pose = r#"{"translation_mm": [0, 0, 0], "rotation_wxyz": [1, 0, 0, 0]}"#;
    for (bad, what) in [
        (
            r#"{"transmitter_sigma_mm": -0.1, "transmitter_sigma_deg": 0.1, "receiver_sigma_mm": 0.1, "receiver_sigma_deg": 0.1}"#,
            "sigma",
        ),
        (
            r#"{"transmitter_sigma_mm": 1e9, "transmitter_sigma_deg": 0.1, "receiver_sigma_mm": 0.1, "receiver_sigma_deg": 0.1}"#,
            "sigma",
        ),
        (
            r#"{"transmitter_sigma_mm": 0.1, "transmitter_sigma_deg": 0.1, "receiver_sigma_mm": 0.1, "receiver_sigma_deg": 0.1, "x": 1}"#,
            "unknown field",
        ),
    ] {
        let text = format!(
            "{{\n\"transmitter_in_generator_marker\": {good_pose},\n\"receiver_in_stylus_marker\": {good_pose},\n\"uncertainty\": {bad}\n}}"
        );
        let f = write_tmp(dir.path(), "bad.json", &text);
        let e = read_setup_with_uncertainty(&f).unwrap_err();
        assert_eq!(e.line, Some(4), "{e}");
        assert!(e.message.contains(what), "{e}");
    }
}
