//! PLUS sequence files: the real PlusLibData files import with the right
//! frame counts, timestamps and matrices (checked against the raw text with
//! an independent line grep), export -> import round trips, malformed files
//! give errors with line numbers.

use emcal::core::pose::{Pose, pose_from_parts};
use emcal::core::sample::{Device, Recording, Sample, Tool};
use emcal::io::plus::{
    import, matrix_to_pose, parse_sequence, pose_csv_to_sequence, read_sequence, recording_to_sequence,
    sequence_to_recording, write_sequence,
};
use std::path::{Path, PathBuf};

fn data(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/data/plus")
        .join(name)
}

const SLIDING: &str = "SlidingProbeTrackingData.igs.mha";
const WATER: &str = "WaterTankBottomTranslationTrackerBuffer-trimmed.igs.mha";

/// Independent of the reader: the values of `Seq_FrameNNNN_<field>` found by
/// a plain text search.
fn grep_field(path: &Path, frame: usize, field: &str) -> Vec<f64> {
    let text = String::from_utf8_lossy(&std::fs::read(path).unwrap()).into_owned();
    let prefix = format!("Seq_Frame{frame:04}_{field} =");
    let line = text
        .lines()
        .find(|l| l.starts_with(&prefix))
        .unwrap_or_else(|| panic!("{prefix} not found"));
    line[prefix.len()..]
        .split_whitespace()
        .map(|v| v.parse::<f64>().unwrap())
        .collect()
}

fn samples_of(rec: &Recording, tool: Tool) -> Vec<&Sample> {
    rec.samples.iter().filter(|s| s.tool == tool).collect()
}

fn check_against_text(path: &Path, rec: &Recording, tool: Tool, name: &str, frames: &[usize]) {
    let s = samples_of(rec, tool);
    for &i in frames {
        let m = grep_field(path, i, &format!("{name}Transform"));
        assert_eq!(m.len(), 16);
        let ts = grep_field(path, i, "Timestamp")[0];
        assert_eq!(s[i].t_host_s, ts, "frame {i} timestamp");
        assert!(s[i].valid);
        assert_eq!(s[i].device, tool.device());
        let p = &s[i].tool_in_device;
        // translation at positions 3, 7, 11 (row-major), mm
        assert!((p.translation.vector.x - m[3]).abs() < 1e-9, "frame {i} x");
        assert!((p.translation.vector.y - m[7]).abs() < 1e-9, "frame {i} y");
        assert!((p.translation.vector.z - m[11]).abs() < 1e-9, "frame {i} z");
        // rotation: maps unit axes like the matrix's columns (within the
        // printed precision, after orthonormalisation)
        let r = p.rotation.to_rotation_matrix();
        for row in 0..3 {
            for col in 0..3 {
                let d = (r[(row, col)] - m[4 * row + col]).abs();
                assert!(d < 2e-4, "frame {i} R[{row}][{col}] off by {d}");
            }
        }
    }
}

#[test]
fn sliding_probe_file_imports_85_frames_with_text_values() {
    let path = data(SLIDING);
    let seq = read_sequence(&path).unwrap();
    assert_eq!(seq.frames.len(), 85);
    assert_eq!(
        seq.transform_names(),
        vec!["NeedleToTracker", "ProbeToTracker", "ReferenceToTracker"]
    );
    let map = vec![
        ("ProbeToTracker".to_string(), Tool::Stylus),
        ("ReferenceToTracker".to_string(), Tool::Generator),
        ("NeedleToTracker".to_string(), Tool::Receiver),
    ];
    let rec = import(&path, &map).unwrap();
    assert_eq!(rec.count(Tool::Stylus), (85, 85));
    assert_eq!(rec.count(Tool::Generator), (85, 85));
    assert_eq!(rec.count(Tool::Receiver), (85, 85));
    for (tool, name) in [
        (Tool::Stylus, "ProbeToTracker"),
        (Tool::Generator, "ReferenceToTracker"),
        (Tool::Receiver, "NeedleToTracker"),
    ] {
        check_against_text(&path, &rec, tool, name, &[0, 1, 17, 42, 84]);
    }
    let st = samples_of(&rec, Tool::Stylus);
    assert!(st.windows(2).all(|w| w[0].t_host_s < w[1].t_host_s));
    // no FrameNumber field in this file
    assert!(st.iter().all(|s| s.frame.is_none()));
}

#[test]
fn water_tank_file_imports_801_frames_with_text_values() {
    let path = data(WATER);
    let map = vec![
        ("StylusToTracker".to_string(), Tool::Stylus),
        ("ReferenceToTracker".to_string(), Tool::Generator),
        ("ProbeToTracker".to_string(), Tool::Receiver),
    ];
    let rec = import(&path, &map).unwrap();
    assert_eq!(rec.samples.len(), 3 * 801);
    for (tool, name) in [
        (Tool::Stylus, "StylusToTracker"),
        (Tool::Generator, "ReferenceToTracker"),
        (Tool::Receiver, "ProbeToTracker"),
    ] {
        assert_eq!(rec.count(tool), (801, 801));
        check_against_text(&path, &rec, tool, name, &[0, 10, 333, 512, 800]);
    }
    let pr = samples_of(&rec, Tool::Receiver);
    for i in [0, 10, 800] {
        let k = grep_field(&path, i, "FrameNumber")[0] as u64;
        assert_eq!(pr[i].frame, Some(k));
    }
    assert!(pr.windows(2).all(|w| w[0].t_host_s < w[1].t_host_s));
}

fn demo_recording() -> Recording {
    let mut rec = Recording::default();
    for i in 0..50 {
        let t = 100.0 + i as f64 * 0.0123456789;
        let a = i as f64 * 0.07;
        let q = nalgebra::UnitQuaternion::from_euler_angles(a, -0.5 * a, 0.3 + a);
        let p = pose_from_parts([10.0 + a, -3.5 * a, 1e-3 * i as f64], [q.w, q.i, q.j, q.k]).unwrap();
        // EM at every step, optical on alternate steps and sharing the instant
        rec.samples.push(Sample {
            device: Device::Magnetic,
            tool: Tool::Receiver,
            t_host_s: t,
            valid: i % 7 != 3,
            tool_in_device: p,
            frame: Some(1000 + i),
        });
        if i % 2 == 0 {
            for tool in [Tool::Stylus, Tool::Generator] {
                rec.samples.push(Sample {
                    device: Device::Optical,
                    tool,
                    t_host_s: t + 0.004,
                    valid: i % 10 != 4,
                    tool_in_device: p.inverse(),
                    frame: None,
                });
            }
        }
    }
    rec
}

fn assert_recordings_equal(a: &Recording, b: &Recording) {
    assert_eq!(a.samples.len(), b.samples.len());
    for (x, y) in a.samples.iter().zip(&b.samples) {
        assert_eq!(
            (x.device, x.tool, x.valid, x.frame),
            (y.device, y.tool, y.valid, y.frame)
        );
        assert_eq!(
            x.t_host_s.to_bits(),
            y.t_host_s.to_bits(),
            "timestamps must be exact"
        );
        if x.valid {
            let d = (x.tool_in_device.translation.vector - y.tool_in_device.translation.vector).amax();
            assert!(d < 1e-12, "translation off by {d}");
            assert!(x.tool_in_device.rotation.angle_to(&y.tool_in_device.rotation) < 1e-12);
        }
    }
}

#[test]
fn export_import_round_trip_is_lossless_in_both_forms() {
    let rec = demo_recording();
    let dir = tempfile::tempdir().unwrap();
    let map = vec![
        ("StylusToTracker".to_string(), Tool::Stylus),
        ("GeneratorToTracker".to_string(), Tool::Generator),
        ("ReceiverToTransmitter".to_string(), Tool::Receiver),
    ];
    for name in ["rt.igs.mha", "rt.igs.nrrd"] {
        let path = dir.path().join(name);
        write_sequence(&path, &recording_to_sequence(&rec, &[])).unwrap();
        let back = import(&path, &map).unwrap();
        assert_recordings_equal(&rec, &back);
    }
    // the written MHA has the layout PLUS expects: first/second/last fields
    let text = std::fs::read_to_string(dir.path().join("rt.igs.mha")).unwrap();
    let lines: Vec<&str> = text.lines().collect();
    assert_eq!(lines[0], "ObjectType = Image");
    assert_eq!(lines[1], "NDims = 3");
    assert_eq!(*lines.last().unwrap(), "ElementDataFile = LOCAL");
    // 50 EM instants + 25 optical instants
    assert!(lines.contains(&"DimSize = 0 0 75"));
    // EM step 3 (invalid) is frame 5: steps 0 and 2 add an optical frame each
    assert!(text.contains("Seq_Frame0005_ReceiverToTransmitterTransformStatus = INVALID\n"));
    assert!(text.contains("Seq_Frame0005_FrameNumber = 1003\n"));
}

#[test]
fn real_file_survives_export_and_reimport() {
    let path = data(WATER);
    let map = vec![
        ("StylusToTracker".to_string(), Tool::Stylus),
        ("ReferenceToTracker".to_string(), Tool::Generator),
        ("ProbeToTracker".to_string(), Tool::Receiver),
    ];
    let rec = import(&path, &map).unwrap();
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("w.igs.mha");
    let names: Vec<(Tool, String)> = map.iter().map(|(n, t)| (*t, n.clone())).collect();
    write_sequence(&out, &recording_to_sequence(&rec, &names)).unwrap();
    assert_eq!(read_sequence(&out).unwrap().frames.len(), 801);
    assert_recordings_equal(&rec, &import(&out, &map).unwrap());
}

#[test]
fn corrected_pose_csv_exports_as_one_transform() {
    let dir = tempfile::tempdir().unwrap();
    let csv = dir.path().join("c.csv");
    std::fs::write(
        &csv,
        "# corrected\nt,valid,x,y,z,qw,qx,qy,qz,inside\n1.5,1,10,20,30,1,0,0,0,1\n1.6,0,0,0,0,1,0,0,0,0\n",
    )
    .unwrap();
    let seq = pose_csv_to_sequence(&csv, "ReceiverToTransmitter").unwrap();
    let out = dir.path().join("c.igs.mha");
    write_sequence(&out, &seq).unwrap();
    let text = std::fs::read_to_string(&out).unwrap();
    assert!(
        text.contains("Seq_Frame0000_ReceiverToTransmitterTransform = 1 0 0 10 0 1 0 20 0 0 1 30 0 0 0 1\n")
    );
    assert!(text.contains("Seq_Frame0001_ReceiverToTransmitterTransformStatus = INVALID\n"));
    assert!(text.contains("Seq_Frame0001_ReceiverToTransmitterInside = 0\n"));
    let rec = import(&out, &[("ReceiverToTransmitter".into(), Tool::Receiver)]).unwrap();
    assert_eq!(rec.count(Tool::Receiver), (2, 1));
    assert_eq!(rec.samples[0].t_host_s, 1.5);
    // bad pose CSV row
    std::fs::write(&csv, "t,valid,x,y,z,qw,qx,qy,qz\n1,1,a,0,0,1,0,0,0\n").unwrap();
    let e = pose_csv_to_sequence(&csv, "R").unwrap_err();
    assert_eq!(e.line, Some(2), "{e}");
}

const GOOD: &str = "ObjectType = Image
NDims = 3
DimSize = 0 0 2
Seq_Frame0000_StylusToTrackerTransform = 1 0 0 10 0 1 0 20 0 0 1 30 0 0 0 1
Seq_Frame0000_StylusToTrackerTransformStatus = OK
Seq_Frame0000_Timestamp = 12.345
Seq_Frame0001_StylusToTrackerTransform = 1 0 0 0 0 1 0 0 0 0 1 0 0 0 0 1
Seq_Frame0001_StylusToTrackerTransformStatus = MISSING
Seq_Frame0001_Timestamp = 12.395
ElementDataFile = LOCAL
";

fn parse_err(text: &str) -> (Option<usize>, String) {
    let p = Path::new("bad.igs.mha");
    let map = [("StylusToTracker".to_string(), Tool::Stylus)];
    let e = match parse_sequence(text.as_bytes(), p) {
        Err(e) => e,
        Ok(seq) => sequence_to_recording(&seq, &map, p).unwrap_err(),
    };
    assert!(e.to_string().starts_with("bad.igs.mha"), "{e}");
    (e.line, e.message)
}

#[test]
fn spec_minimal_file_statuses_and_trailing_bytes() {
    // the minimal file of the spec, with binary junk after the header
    let mut bytes = GOOD.as_bytes().to_vec();
    bytes.extend_from_slice(&[0, 159, 255, b'\n', b'x']);
    let seq = parse_sequence(&bytes, Path::new("m.mha")).unwrap();
    let rec = sequence_to_recording(
        &seq,
        &[("stylustotracker".into(), Tool::Stylus)],
        Path::new("m.mha"),
    )
    .unwrap();
    assert_eq!(rec.samples.len(), 2);
    assert!(
        rec.samples[0].valid && !rec.samples[1].valid,
        "MISSING -> invalid"
    );
    assert_eq!(
        rec.samples[0].tool_in_device.translation.vector,
        nalgebra::Vector3::new(10.0, 20.0, 30.0)
    );
    assert_eq!(rec.samples[1].t_host_s, 12.395);
}

#[test]
fn malformed_files_give_errors_with_lines() {
    let (l, m) = parse_err(&GOOD.replace(
        "0 0 0 1\nSeq_Frame0000_StylusToTrackerTransformStatus",
        "0 0 0 x1\nSeq_Frame0000_StylusToTrackerTransformStatus",
    ));
    assert_eq!(l, Some(4), "{m}");
    assert!(m.contains("not a number"), "{m}");
    let (l, m) = parse_err(&GOOD.replace(
        "1 0 0 10 0 1 0 20 0 0 1 30 0 0 0 1",
        "1 0 0 10 0 1 0 20 0 0 1 30 0 0 1",
    ));
    assert_eq!(l, Some(4), "{m}");
    assert!(m.contains("15 numbers"), "{m}");
    // scaled (non-rigid) matrix with status OK
    let (l, m) = parse_err(&GOOD.replace("1 0 0 10 0 1 0 20 0 0 1 30", "2 0 0 10 0 1 0 20 0 0 1 30"));
    assert_eq!(l, Some(4), "{m}");
    assert!(m.contains("not a rotation"), "{m}");
    // reflection
    let (l, m) = parse_err(&GOOD.replace("1 0 0 10 0 1 0 20 0 0 1 30", "-1 0 0 10 0 1 0 20 0 0 1 30"));
    assert_eq!(l, Some(4), "{m}");
    assert!(m.contains("reflection"), "{m}");
    let (l, m) = parse_err(&GOOD.replace("Seq_Frame0001_Timestamp = 12.395\n", ""));
    assert_eq!(l, Some(7), "{m}");
    assert!(m.contains("no Timestamp"), "{m}");
    let (l, m) = parse_err(&GOOD.replace("12.395", "soon"));
    assert_eq!(l, Some(9), "{m}");
    // no status: the transform is invalid (as PLUS reads it), not an error
    let seq = parse_sequence(
        GOOD.replace("Seq_Frame0000_StylusToTrackerTransformStatus = OK\n", "")
            .as_bytes(),
        Path::new("x"),
    )
    .unwrap();
    assert!(!seq.frames[0].transforms[0].is_ok());
    let (l, m) = parse_err(&GOOD.replace("ElementDataFile = LOCAL\n", ""));
    assert!(m.contains("ElementDataFile"), "{m}");
    assert!(l.is_some());
    let (l, m) = parse_err(&GOOD.replace("DimSize = 0 0 2", "DimSize = 0 0 3"));
    assert_eq!(l, Some(3), "{m}");
    let (_, m) = parse_err(&GOOD.replace("ObjectType = Image\n", ""));
    assert!(m.contains("ObjectType"), "{m}");
    let (_, m) = parse_err(&GOOD.replace("StylusToTracker", "ProbeToTracker"));
    assert!(
        m.contains("no transform \"StylusToTracker\"") && m.contains("ProbeToTracker"),
        "{m}"
    );
    let (l, m) = parse_err(
        &GOOD
            .replace("Seq_Frame0001", "Seq_Frame0002")
            .replace("DimSize = 0 0 2\n", ""),
    );
    assert_eq!(l, Some(6), "{m}");
    assert!(m.contains("frame 1 is missing"), "{m}");
    // a garbage matrix under a non-OK status is not an error
    let seq = parse_sequence(
        GOOD.replace(
            "1 0 0 0 0 1 0 0 0 0 1 0 0 0 0 1",
            "5 0 0 0 0 1 0 0 0 0 1 0 0 0 0 1",
        )
        .as_bytes(),
        Path::new("x"),
    )
    .unwrap();
    assert!(sequence_to_recording(&seq, &[("StylusToTracker".into(), Tool::Stylus)], Path::new("x")).is_ok());
}

#[test]
fn nrrd_form_is_read() {
    let text = "NRRD0004\n# tracking only\ndimension: 3\nkinds: domain domain list\nsizes: 0 0 2\nspace dimension: 2\n\
Seq_Frame0000_Timestamp:=1.25\nSeq_Frame0000_StylusToReferenceTransform:=0 -1 0 5 1 0 0 6 0 0 1 7 0 0 0 1\n\
Seq_Frame0000_StylusToReferenceTransformStatus:=OK\nSeq_Frame0001_Timestamp:=1.5\n\
Seq_Frame0001_StylusToReferenceTransform:=1 0 0 0 0 1 0 0 0 0 1 0 0 0 0 1\nSeq_Frame0001_StylusToReferenceTransformStatus:=INVALID\n\n\x1f\x7f binary";
    let p = Path::new("s.igs.nrrd");
    let seq = parse_sequence(text.as_bytes(), p).unwrap();
    let rec = sequence_to_recording(&seq, &[("StylusToReference".into(), Tool::Stylus)], p).unwrap();
    assert_eq!(rec.count(Tool::Stylus), (2, 1));
    let pose: &Pose = &rec.samples[0].tool_in_device;
    // 90 deg about z: x axis goes to +y
    let x = pose.rotation * nalgebra::Vector3::x();
    assert!((x - nalgebra::Vector3::y()).norm() < 1e-12);
    assert_eq!(pose.translation.vector, nalgebra::Vector3::new(5.0, 6.0, 7.0));
}

#[test]
fn slightly_non_orthonormal_rotations_are_orthonormalised() {
    // 6-digit rotation from the water-tank file
    let m = [
        0.0087153, -0.161504, 0.986973, 194.556, 0.127109, 0.979214, 0.159142, -32.4817, -0.991883, 0.124029,
        0.0291359, 5.69268, -0.0, 0.0, -0.0, 1.0,
    ];
    let p = matrix_to_pose(&m).unwrap();
    let r = p.rotation.to_rotation_matrix();
    let rtr = r.matrix().transpose() * r.matrix();
    assert!((rtr - nalgebra::Matrix3::identity()).amax() < 1e-12);
    assert!((r[(0, 2)] - 0.986973).abs() < 5e-4);
}

#[test]
fn cli_import_export_round_trip_and_exit_codes() {
    use std::process::Command;
    let bin = crate::common::emcal_bin();
    let dir = tempfile::tempdir().unwrap();
    let rec_csv = dir.path().join("rec.csv");
    let maps = [
        "--map",
        "StylusToTracker=stylus",
        "--map",
        "ReferenceToTracker=generator",
        "--map",
        "ProbeToTracker=receiver",
    ];
    let st = Command::new(&bin)
        .args(["plus", "import", "--in"])
        .arg(data(WATER))
        .args(maps)
        .arg("--out")
        .arg(&rec_csv)
        .status()
        .unwrap();
    assert!(st.success());
    let text = std::fs::read_to_string(&rec_csv).unwrap();
    let rows: Vec<&str> = text.lines().filter(|l| !l.starts_with('#')).collect();
    assert_eq!(rows.len(), 1 + 3 * 801);
    // first stylus row: timestamp and translation as in the file's text
    let m = grep_field(&data(WATER), 0, "StylusToTrackerTransform");
    let cols: Vec<&str> = rows[1].split(',').collect();
    assert_eq!(&cols[..2], &["optical", "stylus"]);
    assert_eq!(
        cols[2].parse::<f64>().unwrap(),
        grep_field(&data(WATER), 0, "Timestamp")[0]
    );
    for (k, idx) in [(4, 3), (5, 7), (6, 11)] {
        assert_eq!(cols[k].parse::<f64>().unwrap(), m[idx]);
    }
    // export and import again: same recording (within float round-off)
    let mha = dir.path().join("x.igs.mha");
    let st = Command::new(&bin)
        .args(["plus", "export", "--in"])
        .arg(&rec_csv)
        .arg("--out")
        .arg(&mha)
        .args(maps)
        .status()
        .unwrap();
    assert!(st.success());
    let map = vec![
        ("StylusToTracker".to_string(), Tool::Stylus),
        ("ReferenceToTracker".to_string(), Tool::Generator),
        ("ProbeToTracker".to_string(), Tool::Receiver),
    ];
    assert_recordings_equal(&import(&data(WATER), &map).unwrap(), &import(&mha, &map).unwrap());
    // usage error -> 2; bad file -> 1 naming file and line
    let out = Command::new(&bin)
        .args([
            "plus", "import", "--in", "x.mha", "--map", "A=hand", "--out", "y.csv",
        ])
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(2));
    let bad = dir.path().join("bad.igs.mha");
    std::fs::write(&bad, GOOD.replace("12.395", "later")).unwrap();
    let out = Command::new(&bin)
        .args(["plus", "import", "--in"])
        .arg(&bad)
        .args(["--map", "StylusToTracker=stylus", "--out"])
        .arg(dir.path().join("z.csv"))
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(1));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("bad.igs.mha:9"), "{err}");
    assert!(!dir.path().join("z.csv").exists());
}

proptest::proptest! {
    #![proptest_config(proptest::prelude::ProptestConfig::with_cases(300))]

    /// Arbitrary bytes, and the minimal file with bytes overwritten, never
    /// panic: they parse or fail with an error naming the file.
    #[test]
    fn random_and_mutated_files_never_panic(
        bytes in proptest::collection::vec(proptest::prelude::any::<u8>(), 0..300),
        edits in proptest::collection::vec((0usize..400, proptest::prelude::any::<u8>()), 1..6),
        nrrd in proptest::prelude::any::<bool>(),
    ) {
        let p = Path::new("r.igs.mha");
        let map = [("StylusToTracker".to_string(), Tool::Stylus)];
        let _ = parse_sequence(&bytes, p);
        let mut good = if nrrd {
            GOOD.replace("ObjectType = Image\n", "NRRD0004\n").replace(" = ", ":=").replace("ElementDataFile:=LOCAL\n", "\n")
        } else {
            GOOD.to_string()
        }
        .into_bytes();
        for (i, b) in edits {
            let n = good.len();
            good[i % n] = b;
        }
        match parse_sequence(&good, p) {
            Ok(seq) => {
                let _ = sequence_to_recording(&seq, &map, p);
            }
            Err(e) => proptest::prop_assert!(e.to_string().starts_with("r.igs.mha")),
        }
    }
}
