//! No clobbered or half-written user files (issue 10, items 9, 10, 13):
//! `record --out` and `run --headless` never replace earlier recordings
//! unless `--force`; `fit` writes model and report both or neither and
//! never over an input; Ctrl-C during `correct` leaves no temporary file;
//! a write error (full disk) keeps the old output; `--latency-ms -28`.

use crate::common::{emcal, p, stderr};
use crate::common::{emcal_bin, fit_sweeps, write_constant_model};
use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::{Duration, Instant};

/// Hidden temporary files emcal left in `dir` (`.NAME.tmp-PID`, `.NAME.old-PID`, `.emcal-run-PID`).
fn leftovers(dir: &Path) -> Vec<String> {
    std::fs::read_dir(dir)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .filter(|n| n.contains(".tmp-") || n.contains(".old-") || n.starts_with(".emcal-run-"))
        .collect()
}

/// Wait (bounded) until `cond` holds; polling, not a timing assumption.
fn wait_for(what: &str, timeout: Duration, mut cond: impl FnMut() -> bool) -> bool {
    let deadline = Instant::now() + timeout;
    while !cond() {
        if Instant::now() > deadline {
            eprintln!("gave up waiting for {what}");
            return false;
        }
        std::thread::sleep(Duration::from_millis(2));
    }
    true
}

#[test]
fn record_refuses_an_existing_out_unless_forced() {
    use emcal::devices::ndi::emulator::{EmulatedPose, Emulator, EmulatorOptions};
    let _serial = crate::common::serial_devices();
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("rec.csv");
    let old = "device,tool,t,valid,x,y,z,qw,qx,qy,qz\nmagnetic,receiver,1,1,1,2,3,1,0,0,0\n";
    std::fs::write(&out, old).unwrap();
    let frames: Vec<Vec<EmulatedPose>> = (0..20)
        .map(|i| {
            vec![EmulatedPose::Visible(
                emcal::core::pose::pose_from_parts([i as f64, 0.0, -1200.0], [1.0, 0.0, 0.0, 0.0]).unwrap(),
            )]
        })
        .collect();
    let start = || {
        Emulator::start(EmulatorOptions {
            wired_handles: 1,
            frames: frames.clone(),
            ..EmulatorOptions::default()
        })
        .unwrap()
    };
    let emu = start();
    let record = |force: bool, port: &str| {
        let mut c = Command::new(emcal_bin());
        c.args([
            "record",
            "--magnetic",
            &format!("ndi:{port}"),
            "--duration",
            "2.5",
            "--out",
        ])
        .arg(&out);
        if force {
            c.arg("--force");
        }
        c.output().unwrap()
    };
    let o = record(false, emu.path());
    assert_eq!(o.status.code(), Some(1), "{}", stderr(&o));
    assert!(
        stderr(&o).contains("already exists") && stderr(&o).contains("--force"),
        "{}",
        stderr(&o)
    );
    assert_eq!(
        std::fs::read_to_string(&out).unwrap(),
        old,
        "the old recording was touched"
    );
    drop(emu.stop());
    // with --force it is replaced by the new recording
    let emu = start();
    let o = record(true, emu.path());
    assert!(o.status.success(), "{}", stderr(&o));
    drop(emu.stop());
    let rec = emcal::io::recording::read_recording(&out).unwrap();
    assert_eq!(rec.samples.len(), 20, "every frame served is recorded");
}

/// A simulated session (shared by the fit tests of this module).
fn simulated_session(dir: &Path) -> PathBuf {
    let s = dir.join("session");
    let o = emcal(&["simulate", "--pattern", "C", "--seed", "3", "--out", p(&s)]);
    assert!(o.status.success(), "{}", stderr(&o));
    s
}

#[test]
fn fit_writes_model_and_report_both_or_neither_and_never_over_an_input() {
    let dir = tempfile::tempdir().unwrap();
    let s = simulated_session(dir.path());
    let model = dir.path().join("model.json");
    let old_model = "{\"an\": \"older model\"}\n";
    std::fs::write(&model, old_model).unwrap();
    let fit = |out: &Path, report: &Path, latency: &str| {
        fit_sweeps(
            &s.join("setup.json"),
            &s,
            &["--latency-ms", latency, "--out", p(out), "--report", p(report)],
        )
    };
    // the report cannot be created: the model is not replaced either
    let o = fit(&model, &dir.path().join("no-such-dir/report.json"), "28");
    assert_eq!(o.status.code(), Some(1), "{}", stderr(&o));
    assert!(stderr(&o).contains("no file was changed"), "{}", stderr(&o));
    assert_eq!(std::fs::read_to_string(&model).unwrap(), old_model);
    // the report's rename fails (a directory is in the way) after the model's: undone
    let blocked = dir.path().join("blocked.json");
    std::fs::create_dir(&blocked).unwrap();
    std::fs::write(blocked.join("x"), "x").unwrap();
    let o = fit(&model, &blocked, "28");
    assert_eq!(o.status.code(), Some(1), "{}", stderr(&o));
    assert_eq!(std::fs::read_to_string(&model).unwrap(), old_model);
    assert!(leftovers(dir.path()).is_empty(), "{:?}", leftovers(dir.path()));
    // --out naming an input (by another spelling of its path) is refused
    let v_before = std::fs::read(s.join("V.csv")).unwrap();
    let v_other = s.join(".").join("V.csv");
    let o = fit(&v_other, &dir.path().join("r.json"), "28");
    assert_eq!(o.status.code(), Some(1), "{}", stderr(&o));
    assert!(stderr(&o).contains("is the input"), "{}", stderr(&o));
    assert_eq!(std::fs::read(s.join("V.csv")).unwrap(), v_before);
    assert!(!dir.path().join("r.json").exists());
    let o = fit(&model, &s.join("setup.json"), "28");
    assert_eq!(o.status.code(), Some(1), "{}", stderr(&o));
    // a negative latency is a number, not an option (issue 10, item 13)
    let report = dir.path().join("report.json");
    let o = fit(&model, &report, "-2");
    assert!(o.status.success(), "{}", stderr(&o));
    let m = emcal::io::model::load_model(&model).unwrap();
    assert_eq!(m.report.latency.latency_ms, -2.0);
    let r = emcal::io::model::read_report(&report).unwrap();
    assert_eq!(r.latency_ms, -2.0);
    assert!(leftovers(dir.path()).is_empty(), "{:?}", leftovers(dir.path()));
}

/// Write a pose CSV of `n` valid rows with `emcal`'s writer.
pub fn write_pose_csv(path: &Path, n: usize) {
    use emcal::io::pose_csv::{PoseCsvWriter, PoseRow};
    let f = std::io::BufWriter::new(std::fs::File::create(path).unwrap());
    let mut w = PoseCsvWriter::new(f, false).unwrap();
    for i in 0..n {
        let a = i as f64 * 1e-3;
        let pose = emcal::core::pose::pose_from_parts(
            [a.sin() * 90.0, a.cos() * 80.0, 5.0 + a.sin()],
            [(a / 2.0).cos(), 0.0, 0.0, (a / 2.0).sin()],
        )
        .unwrap();
        w.write(&PoseRow {
            t_s: i as f64 * 0.025,
            valid: true,
            receiver_in_transmitter: pose,
            inside: None,
            expected_error_mm: None,
        })
        .unwrap();
    }
    w.finish().unwrap();
}

#[cfg(unix)]
#[test]
fn ctrl_c_during_correct_leaves_no_temporary_file_and_the_old_output() {
    use std::io::Write;
    use std::os::unix::process::ExitStatusExt;
    let dir = tempfile::tempdir().unwrap();
    let model = dir.path().join("m.json");
    write_constant_model(&model, [0.0, 0.0, 0.0], [1.0, 2.0, 3.0], [0.0, 0.0, 0.0]);
    let out = dir.path().join("out.csv");
    std::fs::write(&out, "old output\n").unwrap();
    // a pipe as input: `correct` is mid-run for as long as the test wants
    let fifo = dir.path().join("in.fifo");
    let c = std::ffi::CString::new(fifo.to_str().unwrap()).unwrap();
    assert_eq!(unsafe { libc::mkfifo(c.as_ptr(), 0o600) }, 0);
    let mut child = Command::new(emcal_bin())
        .args([
            "correct",
            "--model",
            p(&model),
            "--in",
            p(&fifo),
            "--out",
            p(&out),
        ])
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    let mut input = std::fs::OpenOptions::new().write(true).open(&fifo).unwrap();
    input.write_all(b"t,valid,x,y,z,qw,qx,qy,qz\n").unwrap();
    for i in 0..200 {
        writeln!(input, "{i},1,1,2,3,1,0,0,0").unwrap();
    }
    input.flush().unwrap();
    let temp_appeared = wait_for("the temporary output", Duration::from_secs(30), || {
        std::fs::read_dir(dir.path())
            .unwrap()
            .any(|e| e.unwrap().file_name().to_string_lossy().contains(".out.csv.tmp-"))
    });
    assert!(temp_appeared, "correct never started writing");
    unsafe { libc::kill(child.id() as libc::pid_t, libc::SIGINT) };
    let status = child.wait().unwrap();
    drop(input);
    assert_eq!(
        status.signal(),
        Some(libc::SIGINT),
        "ended by the signal: {status:?}"
    );
    assert!(leftovers(dir.path()).is_empty(), "{:?}", leftovers(dir.path()));
    assert_eq!(std::fs::read_to_string(&out).unwrap(), "old output\n");
}

#[cfg(unix)]
#[test]
fn a_write_error_in_correct_keeps_the_old_output_and_no_temporary_file() {
    use std::os::unix::process::CommandExt;
    let dir = tempfile::tempdir().unwrap();
    let model = dir.path().join("m.json");
    write_constant_model(&model, [0.0, 0.0, 0.0], [1.0, 2.0, 3.0], [0.0, 0.0, 0.0]);
    let input = dir.path().join("in.csv");
    write_pose_csv(&input, 60_000);
    let out = dir.path().join("out.csv");
    std::fs::write(&out, "old output\n").unwrap();
    let mut cmd = Command::new(emcal_bin());
    cmd.args([
        "correct",
        "--model",
        p(&model),
        "--in",
        p(&input),
        "--out",
        p(&out),
    ]);
    // a file-size limit of 1 MB stands in for a full disk: writes fail (EFBIG)
    unsafe {
        cmd.pre_exec(|| {
            libc::signal(libc::SIGXFSZ, libc::SIG_IGN);
            let lim = libc::rlimit {
                rlim_cur: 1 << 20,
                rlim_max: 1 << 20,
            };
            if libc::setrlimit(libc::RLIMIT_FSIZE, &lim) != 0 {
                return Err(std::io::Error::last_os_error());
            }
            Ok(())
        });
    }
    let o = cmd.output().unwrap();
    assert_eq!(o.status.code(), Some(1), "{}", stderr(&o));
    assert!(
        stderr(&o).contains(&format!("cannot write {}", out.display())),
        "{}",
        stderr(&o)
    );
    assert_eq!(std::fs::read_to_string(&out).unwrap(), "old output\n");
    assert!(leftovers(dir.path()).is_empty(), "{:?}", leftovers(dir.path()));
}

#[cfg(unix)]
#[test]
fn run_headless_never_replaces_an_earlier_run_and_an_interrupted_one_changes_nothing() {
    use std::os::unix::process::ExitStatusExt;
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("run");
    std::fs::create_dir(&out).unwrap();
    std::fs::write(out.join("V.csv"), "old V\n").unwrap();
    std::fs::write(out.join("model.json"), "old model\n").unwrap();
    let args = |force: bool| {
        let mut a = vec!["run", "--headless", "--sim", "--skip-latency", "--out", p(&out)];
        if force {
            a.push("--force");
        }
        a.into_iter().map(String::from).collect::<Vec<_>>()
    };
    let unchanged = || {
        std::fs::read_to_string(out.join("V.csv")).unwrap() == "old V\n"
            && std::fs::read_to_string(out.join("model.json")).unwrap() == "old model\n"
    };
    let o = Command::new(emcal_bin()).args(args(false)).output().unwrap();
    assert_eq!(o.status.code(), Some(1), "{}", stderr(&o));
    assert!(
        stderr(&o).contains("already holds") && stderr(&o).contains("V.csv"),
        "{}",
        stderr(&o)
    );
    assert!(unchanged());
    // interrupted while recording sweep V (inside its staging directory)
    let mut interrupted = 0;
    for _attempt in 0..5 {
        let mut child = Command::new(emcal_bin())
            .args(args(true))
            .stderr(std::process::Stdio::null())
            .spawn()
            .unwrap();
        let staged_v = out.join(format!(".emcal-run-{}", child.id())).join("V.csv");
        let mut exited = None;
        let seen = wait_for("the staged sweep", Duration::from_secs(60), || {
            exited = child.try_wait().unwrap();
            exited.is_some() || staged_v.exists()
        });
        assert!(seen);
        if exited.is_some() {
            // finished before the signal: a complete run replaced the files
            std::fs::write(out.join("V.csv"), "old V\n").unwrap();
            std::fs::write(out.join("model.json"), "old model\n").unwrap();
            continue;
        }
        unsafe { libc::kill(child.id() as libc::pid_t, libc::SIGINT) };
        let status = child.wait().unwrap();
        if status.signal() == Some(libc::SIGINT) {
            interrupted += 1;
            assert!(unchanged(), "an interrupted run changed the earlier run's files");
            assert!(leftovers(&out).is_empty(), "{:?}", leftovers(&out));
            break;
        }
        std::fs::write(out.join("V.csv"), "old V\n").unwrap();
        std::fs::write(out.join("model.json"), "old model\n").unwrap();
    }
    assert_eq!(interrupted, 1, "no run could be interrupted mid-way");
    // a forced run to the end replaces them with a complete set
    let o = Command::new(emcal_bin()).args(args(true)).output().unwrap();
    assert!(o.status.success(), "{}", stderr(&o));
    emcal::io::model::load_model(&out.join("model.json")).unwrap();
    assert!(
        emcal::io::recording::read_recording(&out.join("V.csv"))
            .unwrap()
            .samples
            .len()
            > 100
    );
    assert!(out.join("report.json").is_file() && out.join("W.csv").is_file());
    assert!(leftovers(&out).is_empty(), "{:?}", leftovers(&out));
}
