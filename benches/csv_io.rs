//! Criterion benches of the CSV paths (issue 13): formatting and parsing a
//! pose CSV (what `emcal correct` does per row, without the correction),
//! and reading a recording CSV (what `fit`, `latency` and replay do). The
//! whole-process numbers of `emcal correct` are measured with
//! `scripts/measure_csv.sh`.
#![allow(clippy::unwrap_used, clippy::expect_used)]
use criterion::{Criterion, Throughput, criterion_group, criterion_main};
use emcal::core::pose::pose_from_parts;
use emcal::core::sample::{Recording, Sample, Tool};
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
    g.bench_function("parse 300k rows (two threads)", |b| {
        b.iter(|| {
            black_box(
                emcal::io::recording::parse_recording(&text, Path::new("r.csv"))
                    .unwrap()
                    .samples
                    .len(),
            )
        })
    });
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

criterion_group!(benches, pose_csv, recording_csv);
criterion_main!(benches);
