//! Criterion benches of the CSV paths (issue 13): formatting and parsing a
//! pose CSV, the whole per-row work of `emcal correct` on one core (parse,
//! correct, format: what each of its workers does with a block), and
//! reading a recording CSV (what `fit`, `latency` and replay do), from
//! memory and from a file. The whole-process numbers of `emcal correct` are
//! measured with `scripts/measure_csv.sh`.
#![allow(clippy::unwrap_used, clippy::expect_used)]
use criterion::{Criterion, Throughput, criterion_group, criterion_main};
use emcal::core::calibration::{CalibrationOptions, LatencySource, calibrate};
use emcal::core::model::DistortionModel;
use emcal::core::pose::pose_from_parts;
use emcal::core::sample::{Recording, Sample, Tool};
use emcal::devices::sim::{FieldKind, Pattern, Rig, SimOptions, SweepStyle};
use emcal::io::pose_csv::{PoseCsvReader, PoseCsvWriter, PoseRow};
use std::hint::black_box;
use std::path::Path;

const ROWS: usize = 100_000;

fn row(i: usize) -> PoseRow {
    let a = i as f64 * 1e-3;
    PoseRow {
        t_s: 1_700_000_000.0 + 0.025 * i as f64,
        valid: i % 50 != 7,
        receiver_in_transmitter: pose_from_parts(
            [a.sin() * 93.7, a.cos() * 81.3, 12.0 + a.sin()],
            [(a / 2.0).cos(), 0.0, (a / 2.0).sin() * 0.6, (a / 2.0).sin() * 0.8],
        )
        .unwrap(),
        inside: Some(!i.is_multiple_of(3)),
        expected_error_mm: Some(0.5 + (a * 7.0).sin().abs()),
    }
}

fn pose_csv(c: &mut Criterion) {
    let rows: Vec<PoseRow> = (0..ROWS).map(row).collect();
    let mut bytes = Vec::with_capacity(ROWS * 200);
    let mut g = c.benchmark_group("pose_csv");
    g.throughput(Throughput::Elements(ROWS as u64));
    g.bench_function("write 100k rows (with inside)", |b| {
        b.iter(|| {
            bytes.clear();
            let mut w = PoseCsvWriter::new(&mut bytes, true).unwrap();
            for r in &rows {
                w.write(r).unwrap();
            }
            w.finish().unwrap();
            black_box(bytes.len())
        })
    });
    bytes.clear();
    let mut w = PoseCsvWriter::new(&mut bytes, false).unwrap();
    for r in &rows {
        w.write(&PoseRow { inside: None, ..*r }).unwrap();
    }
    w.finish().unwrap();
    g.bench_function("read 100k rows", |b| {
        b.iter(|| {
            let r = PoseCsvReader::new(&bytes[..], Path::new("mem.csv")).unwrap();
            black_box(r.map(|r| r.unwrap().t_s).sum::<f64>())
        })
    });
    g.finish();
}

fn recording_csv(c: &mut Criterion) {
    let tools = [Tool::Receiver, Tool::Generator, Tool::Stylus];
    let n = 300_000;
    let rec = Recording {
        samples: (0..n)
            .map(|i| {
                let r = row(i / 3);
                Sample {
                    device: tools[i % 3].device(),
                    tool: tools[i % 3],
                    t_host_s: r.t_s,
                    valid: r.valid,
                    tool_in_device: r.receiver_in_transmitter,
                    frame: Some(i as u64 / 3),
                }
            })
            .collect(),
    };
    let mut bytes = Vec::new();
    emcal::io::recording::write_recording_to(&mut bytes, &rec).unwrap();
    let text = String::from_utf8(bytes).unwrap();
    let mut g = c.benchmark_group("recording_csv");
    g.throughput(Throughput::Elements(n as u64));
    g.sample_size(20);
    g.bench_function("parse 300k rows (one thread per core)", |b| {
        b.iter(|| {
            black_box(
                emcal::io::recording::parse_recording(&text, Path::new("r.csv"))
                    .unwrap()
                    .samples
                    .len(),
            )
        })
    });
    let dir = tempfile::tempdir().unwrap();
    let file = dir.path().join("r.csv");
    std::fs::write(&file, &text).unwrap();
    g.bench_function(
        "read_recording 300k rows from a file (one thread per core)",
        |b| b.iter(|| black_box(emcal::io::recording::read_recording(&file).unwrap().samples.len())),
    );
    g.bench_function("write 300k rows", |b| {
        let mut out = Vec::with_capacity(text.len());
        b.iter(|| {
            out.clear();
            emcal::io::recording::write_recording_to(&mut out, &rec).unwrap();
            black_box(out.len())
        })
    });
    g.finish();
}

/// A model fitted on two simulated sweeps, as `emcal fit` makes it.
fn simulated_model(pattern: Pattern, field: FieldKind, style: SweepStyle, splines: bool) -> DistortionModel {
    let rig = Rig::new(&SimOptions {
        metal: field.metal(),
        sweep_style: style,
        ..SimOptions::default()
    });
    let v = rig.sweep(pattern, 40.0, 2, 0.0);
    let w = rig.sweep(pattern, 40.0, 3, 120.0);
    let options = CalibrationOptions {
        splines,
        ..CalibrationOptions::default()
    };
    calibrate(
        &[&v, &w],
        &rig.nominal_setup(),
        LatencySource::FixedMs(28.0),
        &options,
    )
    .unwrap()
    .model
}

/// Pose CSV text like a tracker's session in the volume (shortest digits).
fn session_text(rows: usize) -> Vec<u8> {
    let mut bytes = Vec::new();
    let mut w = PoseCsvWriter::new(&mut bytes, false).unwrap();
    for i in 0..rows {
        let a = i as f64 * 7.3e-3;
        let pose = pose_from_parts(
            [
                95.0 * a.sin(),
                95.0 * (1.3 * a).cos(),
                200.0 + 9.0 * (0.7 * a).sin(),
            ],
            [(a / 3.0).cos(), (a / 3.0).sin() * 0.6, 0.0, (a / 3.0).sin() * 0.8],
        )
        .unwrap();
        let row = PoseRow {
            t_s: 1.7e9 + 0.025 * i as f64,
            valid: true,
            receiver_in_transmitter: pose,
            inside: None,
            expected_error_mm: None,
        };
        w.write(&row).unwrap();
    }
    w.finish().unwrap();
    bytes
}

/// `correct`'s whole per-row work on one core: one worker's blocks.
fn correct_rows(c: &mut Criterion) {
    use emcal::cli::correct::{CorrectStats, correct_block};
    let text = session_text(ROWS);
    let path = Path::new("in.csv");
    let models = [
        (
            "degree <= 4 polynomials",
            simulated_model(Pattern::C, FieldKind::Default, SweepStyle::Swaying, false),
        ),
        (
            "splines",
            simulated_model(Pattern::E, FieldKind::Harder, SweepStyle::Straight, true),
        ),
    ];
    for (name, m) in &models {
        eprintln!(
            "correct_rows, {name}: position {}, orientation {}",
            m.position.family().label(),
            m.orientation.family().label()
        );
    }
    let mut g = c.benchmark_group("correct_rows");
    g.throughput(Throughput::Elements(ROWS as u64));
    g.sample_size(20);
    for (name, model) in &models {
        let mut out = Vec::with_capacity(text.len() * 2);
        g.bench_function(format!("parse+correct+format 100k rows, one core, {name}"), |b| {
            b.iter(|| {
                let (mut blocks, columns, _) = PoseCsvReader::new(&text[..], path).unwrap().into_blocks();
                let mut block = Vec::new();
                let mut stats = CorrectStats::default();
                out.clear();
                loop {
                    let n = blocks.next_block(&mut block, 128 * 1024).unwrap();
                    if n == 0 {
                        break;
                    }
                    correct_block(&block[..n], columns, model, &mut out, &mut stats).unwrap();
                }
                black_box((stats.rows, out.len()))
            })
        });
    }
    g.finish();
}

criterion_group!(benches, pose_csv, recording_csv, correct_rows);
criterion_main!(benches);
