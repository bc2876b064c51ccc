//! The fast CSV paths (issue 13) and streamed PLUS import (issue 10, items
//! 12 and 14): `correct` writes exactly the bytes Rust's `{}` formatting
//! gives, in the same memory for 1 M rows as for 10 k; the recording reader
//! (two threads on large files) reads what was written and reports the
//! first error at its line; `plus import` refuses timestamps that go
//! backwards, reads a transform without status as invalid, and imports in
//! memory that does not grow with the file.

use crate::common::p;
use crate::common::{emcal_bin, write_constant_model};
use emcal::core::pose::pose_to_parts;
use emcal::core::sample::{Recording, Sample, Tool};
use rand::{Rng, SeedableRng};
use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::process::Command;

/// Run `cmd` to its end; its exit success, stderr and peak resident memory
/// (KiB): the largest `VmHWM` of the child's own address space, read from
/// `/proc` while it runs. (`wait4`'s `ru_maxrss` would not do: Linux carries
/// the spawning process's high-water mark across `exec`, so it reports this
/// test process's memory, not the child's.)
#[cfg(target_os = "linux")]
pub fn peak_rss_kib(cmd: &mut Command) -> (bool, String, i64) {
    let mut child = cmd
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    let status_path = format!("/proc/{}/status", child.id());
    let mut stderr_pipe = child.stderr.take();
    let reader = std::thread::spawn(move || {
        let mut s = String::new();
        if let Some(e) = stderr_pipe.as_mut() {
            let _ = std::io::Read::read_to_string(e, &mut s);
        }
        s
    });
    let mut peak = 0i64;
    let status = loop {
        if let Ok(text) = std::fs::read_to_string(&status_path)
            && let Some(l) = text.lines().find(|l| l.starts_with("VmHWM:"))
            && let Some(kib) = l.split_whitespace().nth(1).and_then(|v| v.parse::<i64>().ok())
        {
            peak = peak.max(kib);
        }
        if let Some(st) = child.try_wait().unwrap() {
            break st;
        }
        std::thread::sleep(std::time::Duration::from_micros(500)); // sampling interval
    };
    let err = reader.join().unwrap();
    assert!(peak > 0, "no memory reading of the child");
    (status.success(), err, peak)
}

/// The bytes `correct` must write, made here with `format!("{}")` (what the
/// implementation before the fast path wrote) from rows read by the library.
fn reference_output(input: &Path, model: &emcal::core::model::DistortionModel) -> String {
    let mut s = String::from("t,valid,x,y,z,qw,qx,qy,qz,inside,expected_error_mm\n");
    for row in emcal::io::pose_csv::read_poses(input).unwrap() {
        let (pose, inside, expected) = if row.valid {
            let c = model.correct(&row.receiver_in_transmitter);
            (c.receiver_in_transmitter, c.inside, c.expected_error_mm)
        } else {
            (row.receiver_in_transmitter, false, f64::NAN)
        };
        let (t, q) = pose_to_parts(&pose);
        let _ = write!(s, "{},{}", row.t_s, u8::from(row.valid));
        for v in t.iter().chain(q.iter()) {
            let _ = write!(s, ",{v}");
        }
        let expected = (expected * 1000.0).round() / 1000.0;
        let _ = writeln!(s, ",{},{expected}", u8::from(inside));
    }
    s
}

#[test]
fn correct_writes_the_bytes_of_display_formatting() {
    let dir = tempfile::tempdir().unwrap();
    let model_path = dir.path().join("m.json");
    let model = write_constant_model(
        &model_path,
        [0.0, 0.0, 0.0],
        [0.25, -1.5, 3.0],
        [0.001, -0.002, 0.0005],
    );
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(10);
    let mut text = String::from("# awkward numbers\nt,valid,x,y,z,qw,qx,qy,qz\n");
    let awkward = [
        0.0,
        -0.0,
        1e-7,
        -3.25e-10,
        1e16,
        1e21,
        123456.789,
        5e-324,
        0.1 + 0.2,
    ];
    for i in 0..20_000 {
        let t: f64 = match i % 7 {
            0 => awkward[i % awkward.len()],
            1 => f64::from_bits(rng.random::<u64>() >> 2),
            _ => i as f64 * 0.025 + rng.random_range(0.0..1e-3),
        };
        let xyz: [f64; 3] = std::array::from_fn(|k| match (i + k) % 5 {
            0 => awkward[(i + k) % awkward.len()],
            _ => rng.random_range(-150.0..150.0),
        });
        let axis = [
            rng.random_range(-1.0..1.0),
            rng.random_range(-1.0..1.0),
            rng.random_range(-1.0..1.0f64),
        ];
        let half = rng.random_range(0.0..1.5f64);
        let n = (axis[0] * axis[0] + axis[1] * axis[1] + axis[2] * axis[2])
            .sqrt()
            .max(1e-9);
        let q = [
            half.cos(),
            half.sin() * axis[0] / n,
            half.sin() * axis[1] / n,
            half.sin() * axis[2] / n,
        ];
        if i % 13 == 0 {
            let _ = writeln!(text, "{t},0,NaN,NaN,NaN,NaN,NaN,NaN,NaN");
        } else {
            let _ = writeln!(
                text,
                "{t},1,{},{},{},{},{},{},{}",
                xyz[0], xyz[1], xyz[2], q[0], q[1], q[2], q[3]
            );
        }
    }
    let input = dir.path().join("in.csv");
    std::fs::write(&input, &text).unwrap();
    let out = dir.path().join("out.csv");
    let o = Command::new(emcal_bin())
        .args([
            "correct",
            "--model",
            p(&model_path),
            "--in",
            p(&input),
            "--out",
            p(&out),
        ])
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let got = std::fs::read_to_string(&out).unwrap();
    let want = reference_output(&input, &model);
    assert_eq!(got.lines().count(), want.lines().count());
    for (k, (g, w)) in got.lines().zip(want.lines()).enumerate() {
        assert_eq!(g, w, "line {}", k + 1);
    }
    assert_eq!(got, want);
}

#[cfg(target_os = "linux")]
#[test]
fn correct_takes_the_same_memory_for_1m_rows_as_for_10k() {
    let dir = tempfile::tempdir().unwrap();
    let model = dir.path().join("m.json");
    write_constant_model(&model, [0.0, 0.0, 0.0], [1.0, 2.0, 3.0], [0.0, 0.0, 0.0]);
    let mut rss = Vec::new();
    for n in [10_000, 1_000_000] {
        let input = dir.path().join(format!("in{n}.csv"));
        crate::file_safety::write_pose_csv(&input, n);
        let out = dir.path().join(format!("out{n}.csv"));
        let (ok, err, kib) = peak_rss_kib(Command::new(emcal_bin()).args([
            "correct",
            "--model",
            p(&model),
            "--in",
            p(&input),
            "--out",
            p(&out),
        ]));
        assert!(ok, "{err}");
        assert_eq!(std::fs::read_to_string(&out).unwrap().lines().count(), n + 1);
        let size_mib = std::fs::metadata(&input).unwrap().len() >> 20;
        eprintln!("correct {n} rows ({size_mib} MiB): peak RSS {kib} KiB");
        rss.push(kib);
        std::fs::remove_file(&input).unwrap();
        std::fs::remove_file(&out).unwrap();
    }
    // the 1 M-row input is ~90 MiB: holding even a tenth of it would show
    assert!(
        rss[1] < rss[0] + 8 * 1024,
        "peak RSS {} KiB vs {} KiB",
        rss[1],
        rss[0]
    );
}

fn sample(i: usize, tool: Tool) -> Sample {
    let a = i as f64 * 0.01;
    Sample {
        device: tool.device(),
        tool,
        t_host_s: 100.0 + i as f64 * 0.025,
        valid: i % 17 != 3,
        tool_in_device: emcal::core::pose::pose_from_parts(
            [a.sin() * 100.0, -a.cos() * 50.0, 1.0 / (1.0 + a)],
            [(a / 2.0).cos(), (a / 2.0).sin(), 0.0, 0.0],
        )
        .unwrap(),
        frame: (!i.is_multiple_of(5)).then_some(i as u64),
    }
}

#[test]
fn the_two_thread_recording_reader_reads_back_exactly_and_reports_the_first_error() {
    let tools = [Tool::Receiver, Tool::Generator, Tool::Stylus];
    let rec = Recording {
        samples: (0..120_000).map(|i| sample(i / 3, tools[i % 3])).collect(),
    };
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("big.csv");
    emcal::io::recording::write_recording(&path, &rec).unwrap();
    assert!(
        std::fs::metadata(&path).unwrap().len() > 8 << 20,
        "large enough for two threads"
    );
    assert_eq!(emcal::io::recording::read_recording(&path).unwrap(), rec);
    let text = std::fs::read_to_string(&path).unwrap();
    let lines: Vec<&str> = text.lines().collect();
    // an error in the second half, and a later one: the first is named
    let mut bad = lines.clone();
    let k1 = lines.len() * 3 / 4;
    let k2 = lines.len() - 10;
    let broken1 = lines[k1].replacen(",1,", ",7,", 1).replacen(",0,", ",7,", 1);
    bad[k1] = &broken1;
    bad[k2] = "optical,stylus,oops";
    let bad_path = dir.path().join("bad.csv");
    std::fs::write(&bad_path, bad.join("\n")).unwrap();
    let e = emcal::io::recording::read_recording(&bad_path).unwrap_err();
    assert_eq!(e.line, Some(k1 + 1), "{e}");
    assert!(e.message.contains("valid"), "{e}");
    // a timestamp going backwards in the middle of the file (seen by the
    // check in file order after the two halves): named at its line
    let mut back = lines.clone();
    let k = lines.len() / 2 + 3;
    let fields: Vec<&str> = lines[k].split(',').collect();
    let earlier = format!("{},{},0.5,{}", fields[0], fields[1], fields[3..].join(","));
    back[k] = &earlier;
    let back_path = dir.path().join("back.csv");
    std::fs::write(&back_path, back.join("\n")).unwrap();
    let e = emcal::io::recording::read_recording(&back_path).unwrap_err();
    assert_eq!(e.line, Some(k + 1), "{e}");
    assert!(e.message.contains("goes backwards"), "{e}");
}

fn data(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/data/plus")
        .join(name)
}

const WATER: &str = "WaterTankBottomTranslationTrackerBuffer-trimmed.igs.mha";
const SLIDING: &str = "SlidingProbeTrackingData.igs.mha";

fn import(input: &Path, out: &Path, maps: &[&str]) -> std::process::Output {
    let mut c = Command::new(emcal_bin());
    c.args(["plus", "import", "--in", p(input), "--out", p(out)]);
    for m in maps {
        c.args(["--map", m]);
    }
    c.output().unwrap()
}

/// The text of the field `Seq_Frame<i>_<name>` in a PLUS file.
fn field(text: &str, frame: usize, name: &str) -> String {
    let key = format!("Seq_Frame{frame:04}_{name} =");
    let l = text.lines().find(|l| l.starts_with(&key)).unwrap();
    l[key.len()..].trim().to_string()
}

#[test]
fn plus_import_refuses_timestamps_that_go_backwards_naming_the_frame() {
    let dir = tempfile::tempdir().unwrap();
    // the real recording with frames 10 and 11's timestamps swapped
    let text = std::fs::read_to_string(data(WATER)).unwrap();
    let (t10, t11) = (field(&text, 10, "Timestamp"), field(&text, 11, "Timestamp"));
    assert!(t10.parse::<f64>().unwrap() < t11.parse::<f64>().unwrap());
    let swapped = text
        .replace(
            &format!("Seq_Frame0010_Timestamp = {t10}"),
            &format!("Seq_Frame0010_Timestamp = {t11}"),
        )
        .replace(
            &format!("Seq_Frame0011_Timestamp = {t11}"),
            &format!("Seq_Frame0011_Timestamp = {t10}"),
        );
    let input = dir.path().join("swapped.igs.mha");
    std::fs::write(&input, swapped).unwrap();
    let out = dir.path().join("rec.csv");
    let o = import(
        &input,
        &out,
        &["StylusToTracker=stylus", "ProbeToTracker=receiver"],
    );
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(1), "{err}");
    assert!(
        err.contains("frame 11") && err.contains("goes backwards"),
        "{err}"
    );
    assert!(!out.exists(), "no output from a refused import");
    // the untouched file imports, and emcal reads its own output
    let o = import(
        &data(WATER),
        &out,
        &["StylusToTracker=stylus", "ProbeToTracker=receiver"],
    );
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert_eq!(
        emcal::io::recording::read_recording(&out).unwrap().samples.len(),
        2 * 801
    );
    // hand-made minimal file: the second frame is earlier
    let minimal = "ObjectType = Image\nDimSize = 0 0 2\n\
        Seq_Frame0000_ProbeToTrackerTransform = 1 0 0 1 0 1 0 2 0 0 1 3 0 0 0 1\n\
        Seq_Frame0000_ProbeToTrackerTransformStatus = OK\nSeq_Frame0000_Timestamp = 5.5\n\
        Seq_Frame0001_ProbeToTrackerTransform = 1 0 0 1 0 1 0 2 0 0 1 3 0 0 0 1\n\
        Seq_Frame0001_ProbeToTrackerTransformStatus = OK\nSeq_Frame0001_Timestamp = 5.25\n\
        ElementDataFile = LOCAL\n";
    let p2 = Path::new("min.igs.mha");
    let seq = emcal::io::plus::parse_sequence(minimal.as_bytes(), p2).unwrap();
    let e = emcal::io::plus::sequence_to_recording(&seq, &[("ProbeToTracker".into(), Tool::Receiver)], p2)
        .unwrap_err();
    assert_eq!(e.line, Some(6), "{e}");
    assert!(
        e.message.contains("frame 1:") && e.message.contains("5.25"),
        "{e}"
    );
}

#[test]
fn plus_transform_without_status_is_invalid_and_harmless_when_not_mapped() {
    let dir = tempfile::tempdir().unwrap();
    // the real file with every NeedleToTrackerTransformStatus line removed
    let text = std::fs::read_to_string(data(SLIDING)).unwrap();
    let stripped: String = text
        .lines()
        .filter(|l| !l.contains("_NeedleToTrackerTransformStatus"))
        .map(|l| format!("{l}\n"))
        .collect();
    assert!(stripped.len() < text.len());
    let input = dir.path().join("nostatus.igs.mha");
    std::fs::write(&input, &stripped).unwrap();
    let out = dir.path().join("rec.csv");
    let o = import(
        &input,
        &out,
        &["ProbeToTracker=receiver", "ReferenceToTracker=generator"],
    );
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let rec = emcal::io::recording::read_recording(&out).unwrap();
    assert_eq!(rec.samples.len(), 2 * 85);
    // mapped, it gives invalid samples (PLUS reads it as invalid, too)
    let o = import(&input, &out, &["NeedleToTracker=stylus"]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let rec = emcal::io::recording::read_recording(&out).unwrap();
    assert_eq!(rec.samples.len(), 85);
    assert!(rec.samples.iter().all(|s| !s.valid && s.tool == Tool::Stylus));
    // hand-made minimal file
    let minimal = "ObjectType = Image\n\
        Seq_Frame0000_AToBTransform = 1 0 0 1 0 1 0 2 0 0 1 3 0 0 0 1\n\
        Seq_Frame0000_CToBTransform = 1 0 0 4 0 1 0 5 0 0 1 6 0 0 0 1\n\
        Seq_Frame0000_CToBTransformStatus = OK\nSeq_Frame0000_Timestamp = 1\n\
        ElementDataFile = LOCAL\n";
    let seq = emcal::io::plus::parse_sequence(minimal.as_bytes(), Path::new("m.mha")).unwrap();
    let map = [
        ("CToB".to_string(), Tool::Receiver),
        ("AToB".to_string(), Tool::Stylus),
    ];
    let rec = emcal::io::plus::sequence_to_recording(&seq, &map, Path::new("m.mha")).unwrap();
    assert_eq!(rec.samples.len(), 2);
    assert!(rec.samples[0].valid && rec.samples[0].tool == Tool::Receiver);
    assert!(!rec.samples[1].valid && rec.samples[1].tool == Tool::Stylus);
}

/// A tracking-only sequence file of `frames` frames, three transforms each,
/// like the real PLUS recordings.
fn write_large_mha(path: &Path, frames: usize) {
    let tools = [Tool::Stylus, Tool::Generator, Tool::Receiver];
    let rec = Recording {
        samples: (0..frames * 3)
            .map(|i| Sample {
                frame: Some((i / 3) as u64),
                ..sample(i / 3, tools[i % 3])
            })
            .collect(),
    };
    let seq = emcal::io::plus::recording_to_sequence(&rec, &[]);
    emcal::io::plus::write_sequence(path, &seq).unwrap();
}

#[cfg(target_os = "linux")]
#[test]
fn plus_import_memory_does_not_grow_with_the_file() {
    let dir = tempfile::tempdir().unwrap();
    let mut rss = Vec::new();
    for frames in [5_000, 60_000] {
        let input = dir.path().join(format!("big{frames}.igs.mha"));
        write_large_mha(&input, frames);
        let size = std::fs::metadata(&input).unwrap().len();
        let out = dir.path().join("rec.csv");
        let _ = std::fs::remove_file(&out);
        let (ok, err, kib) = peak_rss_kib(Command::new(emcal_bin()).args([
            "plus",
            "import",
            "--in",
            p(&input),
            "--out",
            p(&out),
        ]));
        assert!(ok, "{err}");
        assert_eq!(
            emcal::io::recording::read_recording(&out).unwrap().samples.len(),
            3 * frames
        );
        eprintln!(
            "plus import {frames} frames ({} MB): peak RSS {kib} KiB",
            size / 1_000_000
        );
        rss.push((size, kib));
    }
    assert!(rss[1].0 > 50_000_000, "the large file is {} bytes", rss[1].0);
    // 12x more file, at most 8 MiB more memory (it was 13x the file size)
    assert!(rss[1].1 < rss[0].1 + 8 * 1024, "peak RSS {:?}", rss);
}

#[test]
fn frames_out_of_order_are_refused_with_their_line() {
    let text = "ObjectType = Image\n\
        Seq_Frame0000_Timestamp = 1\n\
        Seq_Frame0001_Timestamp = 2\n\
        Seq_Frame0000_ImageStatus = OK\n\
        ElementDataFile = LOCAL\n";
    let e = emcal::io::plus::parse_sequence(text.as_bytes(), Path::new("o.mha")).unwrap_err();
    assert_eq!(e.line, Some(4), "{e}");
    assert!(e.message.contains("in order"), "{e}");
}
