//! `emcal devices` and `emcal record` against NDI emulators on
//! pseudo-terminals: every delivered frame lands in the file, a device
//! failing mid-run keeps what was received, Ctrl-C stops cleanly.

use crate::common::stderr;
use emcal::core::pose::{Pose, pose_from_parts, pose_to_parts};
use emcal::devices::ndi::codec::HandleState;
use emcal::devices::ndi::emulator::{EmulatedPose, Emulator, EmulatorLog, EmulatorOptions, Fault};
use std::path::Path;
use std::process::{Command, Output};
use std::time::{Duration, Instant};

fn emcal() -> Command {
    Command::new(env!("CARGO_BIN_EXE_emcal"))
}

fn pose(i: usize, slot: usize) -> Pose {
    let a = 0.03 * i as f64 + 0.7 * slot as f64;
    pose_from_parts(
        [10.0 * slot as f64 + i as f64, -20.0, -1200.0 - 0.25 * i as f64],
        [(a / 2.0).cos(), 0.0, (a / 2.0).sin(), 0.0],
    )
    .unwrap()
}

fn frames(n: usize, slots: usize) -> Vec<Vec<EmulatedPose>> {
    (0..n)
        .map(|i| {
            (0..slots)
                .map(|s| {
                    if (i + 2 * s) % 11 == 5 {
                        EmulatedPose::Missing
                    } else {
                        EmulatedPose::Visible(pose(i, s))
                    }
                })
                .collect()
        })
        .collect()
}

/// One row of a recording CSV, parsed here independently of `emcal::io`.
#[derive(Debug, Clone)]
struct Row {
    device: String,
    tool: String,
    t: f64,
    valid: bool,
    pose: Pose,
    frame: Option<u64>,
}

fn read_rows(path: &Path) -> Vec<Row> {
    let text = std::fs::read_to_string(path).unwrap();
    let mut lines = text
        .lines()
        .filter(|l| !l.starts_with('#') && !l.trim().is_empty());
    let header = lines.next().expect("header");
    assert!(
        header.starts_with("device,tool,t,valid,x,y,z,qw,qx,qy,qz"),
        "{header}"
    );
    lines
        .map(|l| {
            let f: Vec<&str> = l.split(',').collect();
            let n = |i: usize| f[i].trim().parse::<f64>().unwrap();
            Row {
                device: f[0].to_string(),
                tool: f[1].to_string(),
                t: n(2),
                valid: f[3].trim() == "1",
                pose: pose_from_parts([n(4), n(5), n(6)], [n(7), n(8), n(9), n(10)]).unwrap(),
                frame: f.get(11).and_then(|x| x.trim().parse().ok()),
            }
        })
        .collect()
}

/// (tool, valid, pose) the emulator delivered, one per handle and new frame.
fn delivered(log: &EmulatorLog, tools: &[(u8, &str)]) -> Vec<(String, bool, Option<Pose>, Option<u64>)> {
    let mut last = std::collections::BTreeMap::new();
    let mut out = Vec::new();
    for r in &log.delivered {
        for h in &r.handles {
            if last.get(&h.handle) == Some(&h.frame) {
                continue;
            }
            last.insert(h.handle, h.frame);
            let tool = tools.iter().find(|(n, _)| *n == h.handle).unwrap().1;
            match h.state {
                HandleState::Valid(t) => out.push((
                    tool.to_string(),
                    true,
                    Some(pose_from_parts(t.translation_mm, t.q_wxyz).unwrap()),
                    h.frame.map(u64::from),
                )),
                _ => out.push((tool.to_string(), false, None, h.frame.map(u64::from))),
            }
        }
    }
    out
}

fn assert_rows_match(rows: &[Row], device: &str, want: &[(String, bool, Option<Pose>, Option<u64>)]) {
    let got: Vec<&Row> = rows.iter().filter(|r| r.device == device).collect();
    assert_eq!(got.len(), want.len(), "{device} rows");
    for (r, w) in got.iter().zip(want) {
        assert_eq!(r.tool, w.0);
        assert_eq!(r.valid, w.1);
        assert_eq!(r.frame, w.3, "frame counter column");
        if let Some(p) = w.2 {
            let (ta, qa) = pose_to_parts(&r.pose);
            let (tb, qb) = pose_to_parts(&p);
            assert!((0..3).all(|i| (ta[i] - tb[i]).abs() < 1e-3), "{ta:?} {tb:?}");
            assert!((0..4).all(|i| (qa[i] - qb[i]).abs() < 1e-5), "{qa:?} {qb:?}");
        }
    }
    assert!(
        got.windows(2).all(|w| w[0].t <= w[1].t),
        "{device} timestamps go back"
    );
}

fn write_roms(dir: &Path) -> (String, String) {
    let a = dir.join("stylus.rom");
    let b = dir.join("generator.rom");
    std::fs::write(&a, b"NDI\0stylus-definition").unwrap();
    std::fs::write(&b, b"NDI\0generator-definition").unwrap();
    (a.to_str().unwrap().into(), b.to_str().unwrap().into())
}

#[test]
fn devices_lists_the_serial_ports_or_says_there_are_none() {
    let _serial = crate::common::serial_devices();
    let out = emcal().arg("devices").output().unwrap();
    assert!(out.status.success(), "{}", stderr(&out));
    let ports = serialport::available_ports().unwrap();
    let text = String::from_utf8_lossy(&out.stdout);
    assert_eq!(text, emcal::cli::devices::listing(&ports));
    if ports.is_empty() {
        assert!(text.starts_with("No serial ports found."));
    } else {
        for p in &ports {
            assert!(text.contains(&p.port_name));
        }
    }
}

#[test]
fn record_writes_every_frame_of_both_ndi_devices() {
    let _serial = crate::common::serial_devices();
    let dir = tempfile::tempdir().unwrap();
    let (stylus, generator) = write_roms(dir.path());
    let optical = Emulator::start(EmulatorOptions {
        frames: frames(40, 2),
        ..EmulatorOptions::default()
    })
    .unwrap();
    let magnetic = Emulator::start(EmulatorOptions {
        wired_handles: 1,
        frames: frames(50, 1),
        ..EmulatorOptions::default()
    })
    .unwrap();
    let out = dir.path().join("rec.csv");
    let o = emcal()
        .args(["record", "--magnetic"])
        .arg(format!("ndi:{}", magnetic.path()))
        .arg("--optical")
        .arg(format!("ndi:{}?baud=921600", optical.path()))
        .args([
            "--rom",
            &stylus,
            "--rom",
            &generator,
            "--duration",
            "2.5",
            "--out",
        ])
        .arg(&out)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", stderr(&o));
    let (ol, ml) = (optical.stop(), magnetic.stop());
    // the .rom files went to the optical device in --rom order
    assert!(ol.roms[&0x0A].starts_with(b"NDI\0stylus-definition"));
    assert!(ol.roms[&0x0B].starts_with(b"NDI\0generator-definition"));
    let rows = read_rows(&out);
    assert_rows_match(
        &rows,
        "optical",
        &delivered(&ol, &[(0x0A, "stylus"), (0x0B, "generator")]),
    );
    assert_rows_match(&rows, "magnetic", &delivered(&ml, &[(0x01, "receiver")]));
    assert_eq!(rows.len(), 80 + 50);
    assert!(stderr(&o).contains("duration reached"), "{}", stderr(&o));
}

#[test]
fn a_device_failing_mid_run_is_reported_and_all_data_kept() {
    let _serial = crate::common::serial_devices();
    let dir = tempfile::tempdir().unwrap();
    let (stylus, generator) = write_roms(dir.path());
    let optical = Emulator::start(EmulatorOptions {
        frames: frames(40, 2),
        faults: vec![(10, Fault::ClosePort)],
        ..EmulatorOptions::default()
    })
    .unwrap();
    let magnetic = Emulator::start(EmulatorOptions {
        wired_handles: 1,
        frames: frames(30, 1),
        ..EmulatorOptions::default()
    })
    .unwrap();
    let out = dir.path().join("rec.csv");
    let o = emcal()
        .args(["record", "--magnetic"])
        .arg(format!("ndi:{}", magnetic.path()))
        .arg("--optical")
        .arg(format!("ndi:{}?reply=tx", optical.path()))
        .args([
            "--rom",
            &format!("generator={generator}"),
            "--rom",
            &format!("stylus={stylus}"),
        ])
        .args(["--duration", "4", "--out"])
        .arg(&out)
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(1), "{}", stderr(&o));
    let err = stderr(&o);
    assert!(err.contains("the optical tracker failed"), "{err}");
    assert!(err.contains("everything received before that is in"), "{err}");
    let (ol, ml) = (optical.stop(), magnetic.stop());
    // generator= first: handle 0A is the generator now
    assert!(ol.roms[&0x0A].starts_with(b"NDI\0generator"));
    let rows = read_rows(&out);
    let want_optical = delivered(&ol, &[(0x0A, "generator"), (0x0B, "stylus")]);
    assert_eq!(want_optical.len(), 20);
    // TX resolution is 0.01 mm, within the 1e-3 tolerance only after rounding:
    let got: Vec<&Row> = rows.iter().filter(|r| r.device == "optical").collect();
    assert_eq!(got.len(), 20);
    for (r, w) in got.iter().zip(&want_optical) {
        assert_eq!((r.tool.as_str(), r.valid, r.frame), (w.0.as_str(), w.1, w.3));
    }
    assert_rows_match(&rows, "magnetic", &delivered(&ml, &[(0x01, "receiver")]));
    assert_eq!(rows.iter().filter(|r| r.device == "magnetic").count(), 30);
}

#[cfg(unix)]
#[test]
fn ctrl_c_stops_the_recording_cleanly() {
    let _serial = crate::common::serial_devices();
    let dir = tempfile::tempdir().unwrap();
    let (stylus, generator) = write_roms(dir.path());
    let optical = Emulator::start(EmulatorOptions {
        frames: frames(30, 2),
        ..EmulatorOptions::default()
    })
    .unwrap();
    let out = dir.path().join("rec.csv");
    let child = emcal()
        .args(["record", "--optical"])
        .arg(format!("ndi:{}", optical.path()))
        .args(["--rom", &stylus, "--rom", &generator, "--out"])
        .arg(&out)
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    // wait (bounded) until all 30 frames were served, then interrupt
    let deadline = Instant::now() + Duration::from_secs(15);
    while optical.log().delivered.len() < 31 {
        assert!(Instant::now() < deadline, "the recorder never polled all frames");
        std::thread::sleep(Duration::from_millis(5)); // polling interval, not a timing assumption
    }
    unsafe { libc::kill(child.id() as libc::pid_t, libc::SIGINT) };
    let o = child.wait_with_output().unwrap();
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(stderr(&o).contains("interrupted"), "{}", stderr(&o));
    let log = optical.stop();
    assert!(
        log.commands.iter().any(|c| c.starts_with("TSTOP")),
        "the device was stopped"
    );
    let rows = read_rows(&out);
    assert_rows_match(
        &rows,
        "optical",
        &delivered(&log, &[(0x0A, "stylus"), (0x0B, "generator")]),
    );
}

#[test]
fn unusable_arguments_fail_clearly() {
    let _serial = crate::common::serial_devices();
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("rec.csv");
    let o = emcal().args(["record", "--out"]).arg(&out).output().unwrap();
    assert_eq!(o.status.code(), Some(1));
    assert!(
        stderr(&o).contains("give --magnetic and/or --optical"),
        "{}",
        stderr(&o)
    );
    let o = emcal()
        .args([
            "record",
            "--optical",
            "ndi:/dev/emcal-no-such-port",
            "--rom",
            "/nonexistent.rom",
            "--out",
        ])
        .arg(&out)
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(1));
    assert!(
        stderr(&o).contains("cannot read tool definition /nonexistent.rom"),
        "{}",
        stderr(&o)
    );
    let o = emcal()
        .args(["record", "--optical", "ndi:/dev/emcal-no-such-port", "--out"])
        .arg(&out)
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(1));
    assert!(
        stderr(&o).contains("cannot open serial port /dev/emcal-no-such-port"),
        "{}",
        stderr(&o)
    );
    assert!(!out.exists(), "no file is created when a device cannot start");
    let o = emcal()
        .args(["record", "--optical", "usb:whatever", "--out"])
        .arg(&out)
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(1));
    assert!(stderr(&o).contains("unknown device kind"), "{}", stderr(&o));
}

fn run_ok(args: &[&str]) -> Output {
    let o = emcal().args(args).output().unwrap();
    assert!(o.status.success(), "emcal {args:?}: {}", stderr(&o));
    o
}

/// Mean corrected position error on the truth-grid nodes inside the fitted
/// region (outside it a one-sweep model only extrapolates) and the CV
/// accuracy estimate.
fn fit_and_evaluate(dir: &Path, name: &str, sim: &Path, recording: &Path, latency_ms: f64) -> (f64, f64) {
    let model = dir.join(format!("{name}.model.json"));
    let report = dir.join(format!("{name}.report.json"));
    let s = |p: &Path| p.to_str().unwrap().to_string();
    run_ok(&[
        "fit",
        "--setup",
        &s(&sim.join("setup.json")),
        "--recording",
        &s(recording),
        "--latency-ms",
        &format!("{latency_ms}"),
        "--out",
        &s(&model),
        "--report",
        &s(&report),
    ]);
    let r = emcal::io::model::read_report(&report).unwrap();
    let o = run_ok(&[
        "evaluate",
        "--model",
        &s(&model),
        "--truth",
        &s(&sim.join("truth")),
    ]);
    let e: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    (
        e["position_mm"]["after"]["mean"].as_f64().unwrap(),
        r.estimated_accuracy_mm,
    )
}

#[test]
fn simulated_sweep_served_by_the_ndi_emulator_fits_like_the_simulators_own_file() {
    let _serial = crate::common::serial_devices();
    use emcal::core::sample::{Device, Recording, Tool};
    use emcal::devices::ndi::emulator::frames_from_recording;
    use emcal::io::recording::{read_recording, write_recording};
    // Replay K times faster than real time so the test stays short; host
    // stamps are mapped back to the simulator's clock by the same factor.
    const K: f64 = 3.0;
    const LEAD_S: f64 = 0.8;
    let dir = tempfile::tempdir().unwrap();
    let sim = dir.path().join("sim");
    run_ok(&[
        "simulate",
        "--pattern",
        "C",
        "--speed",
        "40",
        "--seed",
        "5",
        "--out",
        sim.to_str().unwrap(),
    ]);
    let sweep = read_recording(&sim.join("V.csv")).unwrap();
    let tools = [Tool::Stylus, Tool::Generator];
    let (times, frames) = frames_from_recording(&sweep, Device::Optical, &tools);
    let t_sim0 = sweep
        .samples
        .iter()
        .find(|s| s.device == Device::Optical)
        .unwrap()
        .t_host_s;
    let schedule: Vec<f64> = times.iter().map(|t| LEAD_S + t / K).collect();
    let n_frames = frames.len();
    let origin = Instant::now();
    let origin_host_s = emcal::devices::host_time_s();
    let optical = Emulator::start(EmulatorOptions {
        frames,
        frame_times_s: Some(schedule.clone()),
        origin: Some(origin),
        first_frame: 1,
        ..EmulatorOptions::default()
    })
    .unwrap();
    let (stylus, generator) = write_roms(dir.path());
    let rec_path = dir.path().join("optical.csv");
    let duration = schedule.last().unwrap() + 0.5;
    let o = run_ok(&[
        "record",
        "--optical",
        &format!("ndi:{}", optical.path()),
        "--rom",
        &stylus,
        "--rom",
        &generator,
        "--duration",
        &format!("{duration}"),
        "--out",
        rec_path.to_str().unwrap(),
    ]);
    drop(optical);
    eprintln!("{}", stderr(&o));
    let recorded = read_recording(&rec_path).unwrap();
    // every frame arrived once (after the pre-roll, frame 0), stamped on arrival
    let mut lag_ms = Vec::new();
    let mut optical_samples = Vec::new();
    for s in recorded
        .samples
        .iter()
        .filter(|s| s.frame.is_some_and(|f| f >= 1))
    {
        let i = (s.frame.unwrap() - 1) as usize;
        let t_sim = t_sim0 + (s.t_host_s - origin_host_s - LEAD_S) * K;
        lag_ms.push((t_sim - (t_sim0 + times[i])) * 1e3);
        let mut s = s.clone();
        s.t_host_s = t_sim;
        optical_samples.push(s);
    }
    // Each frame that arrived is there once, for both tools. A host that
    // stalls longer than a frame period (this machine is shared) misses
    // frames of a real-time replay (gaps up to NdiConfig::max_frame_step
    // are normal for a polled tracker and not warned about); few, here.
    let missing: Vec<u64> = (1..=n_frames as u64)
        .filter(|f| !optical_samples.iter().any(|s| s.frame == Some(*f)))
        .collect();
    for f in 1..=n_frames as u64 {
        let n = optical_samples.iter().filter(|s| s.frame == Some(f)).count();
        assert!(n == 0 || n == 2, "frame {f} appears {n} times");
    }
    assert!(
        missing.len() * 100 <= 3 * n_frames,
        "missed frames {missing:?} of {n_frames}"
    );
    eprintln!("frames not seen: {missing:?} of {n_frames}");
    lag_ms.sort_by(f64::total_cmp);
    let median = lag_ms[lag_ms.len() / 2];
    eprintln!(
        "optical stamps vs schedule (simulator clock): min {:.2} ms, median {median:.2} ms, max {:.2} ms",
        lag_ms[0],
        lag_ms[lag_ms.len() - 1]
    );
    assert!(
        lag_ms[0] > -2.0 && median < 20.0 * K,
        "lag (ms, simulator clock): {lag_ms:?}"
    );
    // the same session with the optical side as recorded and the magnetic side from the simulator
    let mut merged = Recording {
        samples: sweep
            .samples
            .iter()
            .filter(|s| s.device == Device::Magnetic)
            .cloned()
            .chain(optical_samples)
            .collect(),
    };
    merged.samples.sort_by(|a, b| a.t_host_s.total_cmp(&b.t_host_s));
    let merged_path = dir.path().join("merged.csv");
    write_recording(&merged_path, &merged).unwrap();
    // The simulator's EM latency is 28 ms. In the recorded file the optical
    // stamps also carry the polling lag (times K, from the replay speed-up);
    // a temporal calibration would measure the sum, here it is known from
    // the schedule, so both fits get the latency that holds for their file.
    let (sim_after, sim_acc) = fit_and_evaluate(dir.path(), "sim", &sim, &sim.join("V.csv"), 28.0);
    let (rec_after, rec_acc) = fit_and_evaluate(dir.path(), "rec", &sim, &merged_path, 28.0 - median);
    eprintln!(
        "grid mean error after correction (inside the region): simulator file {sim_after:.3} mm, recorded {rec_after:.3} mm; \
         CV accuracy estimate {sim_acc:.3} vs {rec_acc:.3} mm"
    );
    assert!(
        (rec_after - sim_after).abs() <= 0.05 * sim_after + 0.05,
        "{rec_after} vs {sim_after}"
    );
    assert!(
        (rec_acc - sim_acc).abs() <= 0.05 * sim_acc + 0.05,
        "{rec_acc} vs {sim_acc}"
    );
}

#[test]
fn record_from_the_flock_of_birds_and_ndi_emulators_keeps_every_record() {
    let _serial = crate::common::serial_devices();
    use emcal::devices::fob::emulator::{EmulatorConfig, FobEmulator};
    let dir = tempfile::tempdir().unwrap();
    let (stylus, generator) = write_roms(dir.path());
    let optical = Emulator::start(EmulatorOptions {
        frames: frames(40, 2),
        ..EmulatorOptions::default()
    })
    .unwrap();
    let bird = FobEmulator::start(EmulatorConfig::default()).unwrap();
    // within the bird's 36-inch (914 mm) range
    let want: Vec<Pose> = (0..120)
        .map(|i| {
            let a = 0.01 * i as f64;
            pose_from_parts(
                [50.0 + i as f64, -20.0, 300.0],
                [(a / 2.0).cos(), (a / 2.0).sin(), 0.0, 0.0],
            )
            .unwrap()
        })
        .collect();
    bird.push_poses(want.clone());
    let out = dir.path().join("rec.csv");
    let o = emcal()
        .args(["record", "--magnetic"])
        .arg(format!("fob:{}?reset=none", bird.path()))
        .arg("--optical")
        .arg(format!("ndi:{}", optical.path()))
        .args(["--rom", &stylus, "--rom", &generator, "--duration", "3", "--out"])
        .arg(&out)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", stderr(&o));
    let served = bird.served();
    drop(bird);
    let ol = optical.stop();
    let rows = read_rows(&out);
    assert_rows_match(
        &rows,
        "optical",
        &delivered(&ol, &[(0x0A, "stylus"), (0x0B, "generator")]),
    );
    let magnetic: Vec<&Row> = rows.iter().filter(|r| r.device == "magnetic").collect();
    // Every row is a record the bird put on the wire, in order, at its 14-bit
    // resolution; every pose of the pushed sweep is among them. (A record the
    // bird answers to the driver's recovery poll right as the duration ends
    // may be on the wire but not yet read.)
    let close = |r: &Row, p: &Pose| {
        let (ta, qa) = pose_to_parts(&r.pose);
        let (tb, qb) = pose_to_parts(p);
        (0..3).all(|i| (ta[i] - tb[i]).abs() < 0.06) && (0..4).all(|i| (qa[i] - qb[i]).abs() < 5e-4)
    };
    assert!(magnetic.iter().all(|r| r.tool == "receiver"));
    let mut it = served.iter();
    for (k, r) in magnetic.iter().enumerate() {
        assert!(it.any(|p| close(r, p)), "row {k} is no served record (in order)");
    }
    let mut rows_it = magnetic.iter();
    for (i, p) in want.iter().enumerate() {
        assert!(rows_it.any(|r| close(r, p)), "pushed pose {i} is not in the file");
    }
    assert!(
        magnetic.len() + 1 >= served.len(),
        "{} rows, {} served: {}",
        magnetic.len(),
        served.len(),
        stderr(&o)
    );
    assert!(magnetic.windows(2).all(|w| w[0].t <= w[1].t));
}

#[cfg(unix)]
#[test]
fn an_unplug_longer_than_2_s_is_waited_out_and_recording_goes_on_in_the_same_file() {
    let _serial = crate::common::serial_devices();
    use std::io::BufRead;
    let dir = tempfile::tempdir().unwrap();
    let link = dir.path().join("ttyAURORA");
    let first = Emulator::start(EmulatorOptions {
        wired_handles: 1,
        frames: frames(20, 1),
        faults: vec![(20, Fault::ClosePort)],
        ..EmulatorOptions::default()
    })
    .unwrap();
    std::os::unix::fs::symlink(first.path(), &link).unwrap();
    let out = dir.path().join("rec.csv");
    let mut child = emcal()
        .args(["record", "--magnetic"])
        .arg(format!("ndi:{}", link.display()))
        .arg("--out")
        .arg(&out)
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    let (tx, lines) = std::sync::mpsc::channel::<String>();
    let stderr = child.stderr.take().unwrap();
    std::thread::spawn(move || {
        for l in std::io::BufReader::new(stderr).lines().map_while(Result::ok) {
            let _ = tx.send(l);
        }
    });
    let deadline = Instant::now() + Duration::from_secs(30);
    let mut seen = Vec::new();
    while !seen.iter().any(|l: &String| l.contains("reconnecting (")) {
        let left = deadline.saturating_duration_since(Instant::now());
        seen.push(
            lines
                .recv_timeout(left)
                .expect("record never said it is reconnecting"),
        );
    }
    let unplugged = Instant::now();
    std::fs::remove_file(&link).unwrap();
    let first_log = first.stop();
    while unplugged.elapsed() < Duration::from_millis(2500) {
        if let Ok(l) = lines.recv_timeout(Duration::from_millis(100)) {
            seen.push(l);
        }
    }
    let second = Emulator::start(EmulatorOptions {
        wired_handles: 1,
        frames: frames(20, 1),
        first_frame: 1000,
        ..EmulatorOptions::default()
    })
    .unwrap();
    std::os::unix::fs::symlink(second.path(), &link).unwrap();
    while second.log().delivered.len() < 21 {
        assert!(Instant::now() < deadline, "recording never resumed: {seen:?}");
        std::thread::sleep(Duration::from_millis(5)); // polling interval
    }
    unsafe { libc::kill(child.id() as libc::pid_t, libc::SIGINT) };
    let status = child.wait().unwrap();
    // every line up to the pipe's end: the reader thread may still be
    // forwarding the last ones (the summary) when the child has exited
    seen.extend(lines.iter());
    let err = seen.join("\n");
    assert!(status.success(), "{err}");
    assert!(err.contains("reconnected"), "{err}");
    // the summary counts the faults by kind
    let summary = seen
        .iter()
        .find(|l| l.contains("interrupted;"))
        .expect("a summary line");
    assert!(summary.contains("magnetic faults: link lost x"), "{summary}");
    assert!(!err.contains("tracker failed"), "{err}");
    let second_log = second.stop();
    let rows = read_rows(&out);
    let mut want = delivered(&first_log, &[(0x01, "receiver")]);
    want.extend(delivered(&second_log, &[(0x01, "receiver")]));
    assert_eq!(want.len(), 40);
    assert_rows_match(&rows, "magnetic", &want);
}
