//! `emcal record`: record a session from real trackers into a recording CSV.
//!
//! Each device runs on its own thread ([`spawn_stream`]); samples are
//! appended to the file (and flushed) as they arrive, so Ctrl-C, the
//! `--duration` limit, a device failing or the program being killed all
//! leave everything received so far in the file. A device that is
//! unplugged is reconnected (its status lines say "reconnecting (n)") and
//! recording resumes into the same file; one that fails for good is
//! reported and the other keeps recording. The summary counts each
//! device's faults by kind (bad CRCs, garbage bursts, reconnects, ...).

use crate::core::sample::{Device, Sample, Tool};
use crate::devices::open::{load_roms, open_tracker, parse_spec};
use crate::devices::{DeviceEvent, DeviceStatus, StreamHandle, spawn_stream};
use crate::io::recording::RecordingWriter;
use anyhow::{Context, bail};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc::{RecvTimeoutError, sync_channel};
use std::time::{Duration, Instant};

#[derive(Debug, clap::Args)]
pub struct RecordArgs {
    /// Magnetic tracker: fob:PORT (Flock of Birds/miniBIRD), ndi:PORT (Aurora)
    /// or igtl:HOST:PORT.
    #[arg(long)]
    pub magnetic: Option<String>,
    /// Optical tracker: ndi:PORT (Polaris/Vega; options ?baud=N&reply=bx|tx)
    /// or igtl:HOST:PORT.
    #[arg(long)]
    pub optical: Option<String>,
    /// Passive tool definition for the optical tracker, `[stylus=|generator=]FILE`;
    /// without a tool name the first is the stylus, the second the generator.
    #[arg(long = "rom", value_name = "FILE")]
    pub roms: Vec<String>,
    /// Recording CSV to write (refused if it exists, unless --force).
    #[arg(long)]
    pub out: PathBuf,
    /// Replace an existing --out file.
    #[arg(long)]
    pub force: bool,
    /// Stop after this many seconds (default: until Ctrl-C or every device stops).
    #[arg(long, value_name = "S")]
    pub duration: Option<f64>,
}

static INTERRUPTED: AtomicBool = AtomicBool::new(false);

#[cfg(unix)]
extern "C" fn on_signal(_: libc::c_int) {
    INTERRUPTED.store(true, Ordering::SeqCst);
}

/// Ctrl-C (SIGINT) and SIGTERM stop the recording cleanly.
fn install_stop_signals() {
    #[cfg(unix)]
    {
        let handler = on_signal as extern "C" fn(libc::c_int) as libc::sighandler_t;
        // SAFETY: the handler only stores to an atomic, which is async-signal-safe.
        unsafe {
            libc::signal(libc::SIGINT, handler);
            libc::signal(libc::SIGTERM, handler);
        }
    }
}

struct Running {
    device: Device,
    stream: Option<StreamHandle>,
    failure: Option<String>,
    /// Latest status (message changes are printed; faults go in the summary).
    status: Option<DeviceStatus>,
    /// Set when the recording stopped while the device was disconnected.
    lost_at_stop: Option<String>,
}

pub fn run(args: RecordArgs) -> anyhow::Result<()> {
    if args.magnetic.is_none() && args.optical.is_none() {
        bail!("give --magnetic and/or --optical (see `emcal devices` for ports)");
    }
    if let Some(d) = args.duration
        && !(d.is_finite() && d > 0.0)
    {
        bail!("--duration must be a positive number of seconds");
    }
    // before any device is opened; `open_output` checks again, atomically
    crate::io::refuse_existing(&args.out, args.force, "a recording")?;
    let roms = load_roms(&args.roms).map_err(|e| anyhow::anyhow!("--rom {e}"))?;
    if !roms.is_empty() && args.optical.is_none() {
        bail!("--rom is for the optical tracker, but no --optical device was given");
    }
    let (tick_tx, tick_rx) = sync_channel::<()>(1);
    let waker: crate::devices::Waker = Arc::new(move || {
        let _ = tick_tx.try_send(());
    });
    let mut running = Vec::new();
    for (device, spec) in [
        (Device::Magnetic, &args.magnetic),
        (Device::Optical, &args.optical),
    ] {
        let Some(spec) = spec else { continue };
        let parsed = parse_spec(spec)?;
        let device_roms = if device == Device::Optical {
            roms.as_slice()
        } else {
            &[]
        };
        let tracker = open_tracker(&parsed, device, device_roms)
            .with_context(|| format!("cannot start the {} tracker {spec}", device.as_str()))?;
        eprintln!("emcal record: {}: {}", device.as_str(), tracker.describe());
        running.push(Running {
            device,
            stream: Some(spawn_stream(tracker, 64, waker.clone())),
            failure: None,
            status: None,
            lost_at_stop: None,
        });
    }
    let mut writer = open_output(&args.out, args.force)?;
    install_stop_signals();
    let started = Instant::now();
    let mut counts: BTreeMap<(Device, Tool), (usize, usize)> = BTreeMap::new();
    let mut stop_reason = "every device stopped";
    eprintln!(
        "emcal record: recording to {} ({})",
        args.out.display(),
        match args.duration {
            Some(d) => format!("for {d} s; Ctrl-C stops early"),
            None => "Ctrl-C stops".to_string(),
        }
    );
    while running.iter().any(|r| r.stream.is_some()) {
        if INTERRUPTED.load(Ordering::SeqCst) {
            stop_reason = "interrupted";
            break;
        }
        if args
            .duration
            .is_some_and(|d| started.elapsed().as_secs_f64() >= d)
        {
            stop_reason = "duration reached";
            break;
        }
        match tick_rx.recv_timeout(Duration::from_millis(100)) {
            Ok(()) | Err(RecvTimeoutError::Timeout) => {}
            Err(RecvTimeoutError::Disconnected) => {}
        }
        for r in running.iter_mut() {
            drain(r, &mut writer, &mut counts, &args.out)?;
        }
    }
    // Keep what is still queued, then stop the device threads.
    for r in running.iter_mut() {
        drain(r, &mut writer, &mut counts, &args.out)?;
        if r.stream.is_some() {
            r.lost_at_stop = r
                .status
                .as_ref()
                .filter(|s| !s.connected)
                .map(|s| s.message.clone());
        }
        finish(r, &mut writer, &mut counts, &args.out)?;
    }
    let total: usize = counts.values().map(|c| c.0).sum();
    let mut summary = format!(
        "emcal record: {stop_reason}; {total} samples in {}",
        args.out.display()
    );
    for ((d, t), (n, v)) in &counts {
        summary.push_str(&format!("; {} {}: {n} ({v} valid)", d.as_str(), t.as_str()));
    }
    for r in &running {
        let faults = r.status.as_ref().map(|s| s.faults.as_slice()).unwrap_or_default();
        if !faults.is_empty() {
            let list: Vec<String> = faults.iter().map(|(k, n)| format!("{k} x{n}")).collect();
            summary.push_str(&format!("; {} faults: {}", r.device.as_str(), list.join(", ")));
        }
    }
    eprintln!("{summary}");
    let failures: Vec<String> = running
        .iter()
        .filter_map(|r| match (&r.failure, &r.lost_at_stop) {
            (Some(f), _) => Some(format!("the {} tracker failed: {f}", r.device.as_str())),
            (None, Some(state)) => Some(format!(
                "the {} tracker failed: it was lost and had not come back when the recording stopped ({state})",
                r.device.as_str(),
            )),
            _ => None,
        })
        .collect();
    if !failures.is_empty() {
        bail!(
            "{}; everything received before that is in {}",
            failures.join("; "),
            args.out.display()
        );
    }
    Ok(())
}

/// The output file: a new file, or with `force` the existing one replaced.
fn open_output(out: &Path, force: bool) -> anyhow::Result<RecordingWriter> {
    let created = if force {
        RecordingWriter::create(out)
    } else {
        RecordingWriter::create_new(out)
    };
    created.map_err(|e| {
        if e.kind() == std::io::ErrorKind::AlreadyExists {
            anyhow::anyhow!(
                "{} already exists; emcal record never overwrites a recording (choose another --out, or pass --force to replace it)",
                out.display()
            )
        } else {
            anyhow::anyhow!("cannot create {}: {e}", out.display())
        }
    })
}

/// Write every queued sample of one device; note warnings and failure.
fn drain(
    r: &mut Running,
    writer: &mut RecordingWriter,
    counts: &mut BTreeMap<(Device, Tool), (usize, usize)>,
    out: &Path,
) -> anyhow::Result<()> {
    let Some(stream) = &r.stream else {
        return Ok(());
    };
    let events: Vec<DeviceEvent> = stream.events.try_iter().collect();
    handle_events(r, events, writer, counts, out, false)
}

/// Stop one device, keeping what it still had queued (and its final status).
fn finish(
    r: &mut Running,
    writer: &mut RecordingWriter,
    counts: &mut BTreeMap<(Device, Tool), (usize, usize)>,
    out: &Path,
) -> anyhow::Result<()> {
    if let Some(s) = r.stream.take() {
        let events = s.finish();
        handle_events(r, events, writer, counts, out, true)?;
    }
    Ok(())
}

fn handle_events(
    r: &mut Running,
    events: Vec<DeviceEvent>,
    writer: &mut RecordingWriter,
    counts: &mut BTreeMap<(Device, Tool), (usize, usize)>,
    out: &Path,
    stopping: bool,
) -> anyhow::Result<()> {
    let name = r.device.as_str();
    let mut closed = None;
    for ev in events {
        match ev {
            DeviceEvent::Samples(samples) => {
                write_samples(writer, &samples, counts)
                    .with_context(|| format!("cannot write {}", out.display()))?;
            }
            DeviceEvent::Warning(w) => eprintln!("emcal record: {name}: warning: {w}"),
            DeviceEvent::Status(s) => {
                let changed = r.status.as_ref().is_none_or(|old| old.message != s.message);
                if changed && !stopping && (!s.connected || !s.message.starts_with("tracking")) {
                    eprintln!("emcal record: {name}: {}", s.message);
                }
                r.status = Some(s);
            }
            DeviceEvent::Closed(why) => {
                closed = Some(why);
            }
        }
    }
    if let Some(why) = closed {
        match &why {
            Some(e) => eprintln!("emcal record: {name}: stopped: {e}"),
            None => eprintln!("emcal record: {name}: stopped"),
        }
        r.failure = why;
        if let Some(s) = r.stream.take() {
            // the thread has ended; keep its last status
            for ev in s.finish() {
                if let DeviceEvent::Status(st) = ev {
                    r.status = Some(st);
                }
            }
        }
    }
    Ok(())
}

fn write_samples(
    writer: &mut RecordingWriter,
    samples: &[Sample],
    counts: &mut BTreeMap<(Device, Tool), (usize, usize)>,
) -> std::io::Result<()> {
    writer.append(samples)?;
    for s in samples {
        let c = counts.entry((s.device, s.tool)).or_default();
        c.0 += 1;
        c.1 += usize::from(s.valid);
    }
    Ok(())
}
