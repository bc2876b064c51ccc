//! Stale-calibration alarm on the simulator's scenarios
//! (`devices::sim::WorldChange`): per sweep style x field, one calibration
//! (two sweeps of `--pattern`, latency from the sweeps), then sessions of
//! the operator sweeping on (pattern E paths, 40 mm/s) watched by
//! `core::alarm::CalibrationWatch`:
//!
//! - unchanged: `--unchanged-s` (60) s each; a false alarm is any STALE;
//! - each change, made at a time between 5 and 15 s: flagged when STALE
//!   comes within 3 s of it (an alarm before it is a false alarm).
//!
//! Prints per configuration and scenario the rate (and its binomial
//! standard error), the delays (median, 95th percentile), the share of
//! sessions whose combined state said LOCAL (the rod's excess while the
//! witness held), and the rates pooled over the rig seeds. One JSON line per session to `--json PATH`.
//!
//! `cargo run --profile test --example alarm_scenarios -- --sessions 50`.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use clap::Parser;
use emcal::core::alarm::{AlarmOptions, AlarmState, CalibrationWatch};
use emcal::core::calibration::{Calibration, CalibrationOptions, LatencySource, calibrate};
use emcal::core::sample::Sample;
use emcal::devices::sim::{FieldKind, Pattern, Rig, SimOptions, SweepStyle, WorldChange};
use std::io::Write;

#[derive(Debug, Parser)]
struct Args {
    /// Sessions per configuration and scenario.
    #[arg(long, default_value_t = 50)]
    sessions: u64,
    /// Rig seeds 1..=N (one calibration each per configuration).
    #[arg(long, default_value_t = 1)]
    rigs: u64,
    /// Calibration pattern.
    #[arg(long, value_enum, ignore_case = true, default_value = "d")]
    pattern: Pattern,
    /// Length of an unchanged session (s).
    #[arg(long, default_value_t = 60.0)]
    unchanged_s: f64,
    #[arg(long)]
    tolerance: Option<f64>,
    #[arg(long)]
    raise_s: Option<f64>,
    #[arg(long)]
    window_s: Option<f64>,
    /// One JSON line per session.
    #[arg(long)]
    json: Option<std::path::PathBuf>,
    /// Sweep styles to run.
    #[arg(long, value_enum, value_delimiter = ',', default_value = "swaying,straight")]
    styles: Vec<SweepStyle>,
    /// Fields to run.
    #[arg(long, value_enum, value_delimiter = ',', default_value = "default,harder")]
    fields: Vec<FieldKind>,
    /// Put a witness receiver on the table
    /// (`SimOptions::witness_beside_volume`) and watch it too.
    #[arg(long)]
    witness: bool,
    /// Only print how much each change moves the error over the volume.
    #[arg(long)]
    changes: bool,
    /// Dump calibration residuals and every watched pair as CSV into DIR.
    #[arg(long)]
    dump: Option<std::path::PathBuf>,
}

/// Per scenario: the change, sessions, hits, delays (s), sessions saying LOCAL.
type Row = (Option<WorldChange>, usize, usize, Vec<f64>, usize);

struct Outcome {
    false_alarm: bool,
    /// The combined state said LOCAL (the rod's excess, the witness holding).
    local: bool,
    delay_s: Option<f64>,
    max_ratio_before: f64,
}

fn session(
    rig: &Rig,
    cal: &Calibration,
    options: &AlarmOptions,
    change: Option<WorldChange>,
    seed: u64,
    duration_s: f64,
    dump: Option<&mut std::fs::File>,
) -> (Outcome, f64) {
    let mut dump = dump;
    let t_change = match change {
        Some(_) => 5.0 + (seed % 11) as f64,
        None => f64::INFINITY,
    };
    let after = change.map_or_else(|| rig.clone(), |c| rig.changed(c, seed));
    let end = if change.is_some() {
        t_change + 3.0
    } else {
        duration_s
    };
    let samples: Vec<Sample> = rig
        .live_changing(&after, t_change, Pattern::E, 40.0, 1000 + seed, 0.0)
        .take_while(|s| s.t_host_s < end)
        .collect();
    let report = &cal.report;
    let mut watch =
        CalibrationWatch::with_options(rig.nominal_setup(), report.latency.clock(), options.clone());
    if let Some(w) = report.witness {
        watch = watch.with_witness(w);
    }
    let mut out = Outcome {
        false_alarm: false,
        local: false,
        delay_s: None,
        max_ratio_before: 0.0,
    };
    for batch in samples.chunks(8) {
        for w in watch.push(batch, &cal.model) {
            let st = watch.alarm().status();
            if let Some(f) = dump.as_mut() {
                let c = w.correction.receiver_in_transmitter.translation.vector;
                let o = w.pair.truth.translation.vector;
                let m = w.pair.measured.translation.vector;
                let q = w.pair.measured.rotation;
                writeln!(
                    f,
                    "{seed},{},{:.4},{:.3},{:.3},{:.3},{:.3},{:.3},{:.3},{:.3},{:.3},{},{:.3},{},{:.5},{:.5},{:.5},{:.5}",
                    change.map_or("none", |c| c.label()),
                    w.pair.t_s,
                    if t_change.is_finite() { t_change } else { -1.0 },
                    m.x,
                    m.y,
                    m.z,
                    c.x - o.x,
                    c.y - o.y,
                    c.z - o.z,
                    w.correction.expected_error_mm,
                    u8::from(w.correction.inside),
                    st.ratio,
                    st.state.as_str(),
                    q.w,
                    q.i,
                    q.j,
                    q.k
                )
                .unwrap();
            }
            if w.pair.t_s < t_change && st.ratio.is_finite() {
                out.max_ratio_before = out.max_ratio_before.max(st.ratio);
            }
        }
        for e in watch.take_changes() {
            out.local |= e.status.state == AlarmState::Local;
            if e.status.state == AlarmState::Stale {
                if e.t_s < t_change {
                    out.false_alarm = true;
                } else if out.delay_s.is_none() {
                    out.delay_s = Some(e.t_s - t_change);
                }
            }
        }
    }
    (out, t_change)
}

fn main() {
    let args = Args::parse();
    if args.changes {
        for field in [FieldKind::Default, FieldKind::Harder] {
            let rig = Rig::new(&SimOptions {
                metal: field.metal(),
                ..SimOptions::default()
            });
            for c in WorldChange::ALL {
                let mut means = vec![];
                let mut p90 = vec![];
                for seed in 0..40 {
                    let mut d = rig.change_on_grid(&rig.changed(c, seed), 10.0);
                    d.sort_by(f64::total_cmp);
                    means.push(d.iter().sum::<f64>() / d.len() as f64);
                    p90.push(d[d.len() * 9 / 10]);
                }
                means.sort_by(f64::total_cmp);
                p90.sort_by(f64::total_cmp);
                println!(
                    "{field:?} {}: mean change over the volume {:.2} (min {:.2}, max {:.2}) mm, 90th pct {:.2} (min {:.2}) mm",
                    c.label(),
                    means[20],
                    means[0],
                    means[39],
                    p90[20],
                    p90[0]
                );
            }
        }
        return;
    }
    let mut json = args.json.as_ref().map(|p| std::fs::File::create(p).unwrap());
    println!(
        "| style | field | scenario | sessions | flagged / false alarms | delay median / p95 (s) | LOCAL said |"
    );
    println!("|---|---|---|---|---|---|---|");
    for &style in &args.styles {
        for &field in &args.fields {
            let mut per: Vec<Row> = Vec::new();
            for rig_seed in 1..=args.rigs {
                let mut options = SimOptions {
                    seed: rig_seed,
                    sweep_style: style,
                    metal: field.metal(),
                    ..SimOptions::default()
                };
                if args.witness {
                    options.witness_mm = Some(options.witness_beside_volume());
                }
                let rig = Rig::new(&options);
                let [v, w] = rig.sweep_pair(args.pattern, 40.0, rig_seed);
                let cal = calibrate(
                    &[&v.recording, &w.recording],
                    &rig.nominal_setup(),
                    LatencySource::FromSweeps,
                    &CalibrationOptions::default(),
                )
                .unwrap();
                let mut alarm = AlarmOptions::for_model(
                    cal.report.cv.noise_position_rms_mm,
                    cal.report.cv.estimated_accuracy_mm,
                );
                if let Some(t) = args.tolerance {
                    alarm.tolerance = t;
                }
                if let Some(t) = args.raise_s {
                    alarm.raise_s = t;
                }
                if let Some(t) = args.window_s {
                    alarm.window_s = t;
                }
                let mut dump_file = args.dump.as_ref().map(|d| {
                    std::fs::create_dir_all(d).unwrap();
                    let tag = format!("{style:?}_{field:?}_{rig_seed}");
                    let mut c = std::fs::File::create(d.join(format!("cal_{tag}.csv"))).unwrap();
                    for r in &cal.residuals {
                        let e = cal.model.correct(&emcal::core::pose::Pose::from_parts(
                            nalgebra::Translation3::from(nalgebra::Vector3::from(r.measured_mm)),
                            nalgebra::UnitQuaternion::identity(),
                        ));
                        let p = e.receiver_in_transmitter.translation.vector;
                        writeln!(
                            c,
                            "{:.3},{:.3},{:.3},{:.3},{:.3},{:.3},{:.3}",
                            r.measured_mm[0],
                            r.measured_mm[1],
                            r.measured_mm[2],
                            p.x - r.true_mm[0],
                            p.y - r.true_mm[1],
                            p.z - r.true_mm[2],
                            e.expected_error_mm
                        )
                        .unwrap();
                    }
                    let mut m = std::fs::File::create(d.join(format!("em_{tag}.csv"))).unwrap();
                    for s in v.recording.samples.iter().chain(&w.recording.samples) {
                        if s.tool == emcal::core::sample::Tool::Receiver && s.valid {
                            let p = s.tool_in_device.translation.vector;
                            let q = s.tool_in_device.rotation;
                            writeln!(
                                m,
                                "{:.3},{:.3},{:.3},{:.5},{:.5},{:.5},{:.5}",
                                p.x, p.y, p.z, q.w, q.i, q.j, q.k
                            )
                            .unwrap();
                        }
                    }
                    std::fs::File::create(d.join(format!("watch_{tag}.csv"))).unwrap()
                });
                eprintln!(
                    "{style:?} {field:?} rig {rig_seed}: estimate {:.2} mm, noise {:.2} mm",
                    cal.report.cv.estimated_accuracy_mm, cal.report.cv.noise_position_rms_mm
                );
                let scenarios: Vec<Option<WorldChange>> =
                    std::iter::once(None).chain(WorldChange::ALL.map(Some)).collect();
                for (i, change) in scenarios.into_iter().enumerate() {
                    if per.len() <= i {
                        per.push((change, 0, 0, vec![], 0));
                    }
                    for k in 0..args.sessions {
                        let seed = rig_seed * 100_000 + k;
                        let (o, t_change) = session(
                            &rig,
                            &cal,
                            &alarm,
                            change,
                            seed,
                            args.unchanged_s,
                            dump_file.as_mut(),
                        );
                        let row = &mut per[i];
                        row.1 += 1;
                        let hit = match change {
                            None => o.false_alarm,
                            Some(_) => !o.false_alarm && o.delay_s.is_some_and(|d| d <= 3.0),
                        };
                        row.2 += usize::from(hit);
                        row.4 += usize::from(o.local);
                        if let Some(d) = o.delay_s {
                            row.3.push(d);
                        }
                        if let Some(f) = json.as_mut() {
                            writeln!(
                                f,
                                "{{\"style\":\"{style:?}\",\"field\":\"{field:?}\",\"rig\":{rig_seed},\"scenario\":\"{}\",\
                                 \"seed\":{seed},\"t_change\":{},\"false_alarm\":{},\"delay_s\":{},\"max_ratio_before\":{:.3},\"local\":{}}}",
                                change.map_or("none", |c| c.label()),
                                if t_change.is_finite() { t_change } else { -1.0 },
                                o.false_alarm,
                                o.delay_s.map_or("null".into(), |d| format!("{d:.3}")),
                                o.max_ratio_before,
                                o.local
                            )
                            .unwrap();
                        }
                    }
                }
            }
            for (change, n, hits, mut delays, local) in per {
                delays.sort_by(f64::total_cmp);
                let q = |p: f64| {
                    delays
                        .get(((delays.len() as f64 - 1.0) * p).round() as usize)
                        .copied()
                };
                let rate = hits as f64 / n.max(1) as f64;
                let se = (rate * (1.0 - rate) / n.max(1) as f64).sqrt();
                println!(
                    "| {style:?} | {field:?} | {} | {n} | {:.1}% +- {:.1}% | {} / {} | {:.1}% |",
                    change.map_or("unchanged (false alarms)", |c| c.label()),
                    100.0 * rate,
                    100.0 * se,
                    q(0.5).map_or("-".into(), |d| format!("{d:.2}")),
                    q(0.95).map_or("-".into(), |d| format!("{d:.2}")),
                    100.0 * local as f64 / n.max(1) as f64,
                );
            }
        }
    }
}
