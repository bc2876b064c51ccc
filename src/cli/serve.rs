//! `emcal serve`: read EM receiver poses from a tracker, correct them with a
//! distortion model and stream them over OpenIGTLink (TRANSFORM messages
//! that 3D Slicer accepts, with the `inside` flag as v3 metadata and STATUS
//! messages). See `devices::igtl::server` for the wire behaviour.
//!
//! Magnetic sources: `replay:FILE.csv` (the receiver rows of a recording CSV,
//! paced by their time stamps, `--replay-speed 0` = as fast as possible),
//! `sim` (the simulated rig, live) and `igtl:HOST[:PORT]` (the receiver of
//! an OpenIGTLink server such as PLUS, mapped with `--igtl-map`).
//!
//! Misbehaving peers cannot stall the stream: a client that closes at once
//! frees its slot at once, one that leaves a message unfinished for 5 s or
//! whose socket accepts nothing for 5 s is dropped, and when all
//! `--max-clients` slots are taken a newcomer evicts a stalled client (see
//! `devices::igtl::server` for the limits). An `igtl:` upstream that sends
//! an absurd header (a 4 GiB TRANSFORM) or bytes that are not OpenIGTLink is
//! named, reconnected with backoff, and serving goes on; transforms under
//! names nobody mapped are counted and logged a few lines per second.
//!
//! Stale-calibration alarm (`core::alarm`): with `--optical` (a device spec
//! as for `emcal record`, or `replay:FILE.csv`) and `--setup`, the EM
//! samples are paired with the optical ones (the model's latency), and
//! every change of the alarm's state goes to all clients as a STATUS under
//! `--alarm-name`: code 1 `HOLDS` when the calibration holds, code 10
//! (configuration error) `STALE` when it does not, code 1 `LOCAL` when a
//! witness holds but the rod's correction is poor where it is
//! (`core::alarm::AlarmState::Local`), the subcode the windowed
//! residual in micrometres, the message "STALE calibration: residual X mm
//! vs expected Y mm", and v3 metadata `CalibrationStatus`, `residual_mm`,
//! `expected_mm`, `CalibrationSource` (`rod` or `witness`). Every v3
//! TRANSFORM carries `expected_error_mm`. When the model's calibration
//! recorded a witness receiver (a second EM tool fixed to the table:
//! `witness` rows of the replay, or `WitnessToTransmitter` from an `igtl:`
//! source), its readings are watched against that reference too, with or
//! without `--optical` ("STALE calibration: the witness moved X mm vs Y mm
//! expected").

use crate::core::alarm::{AlarmState, AlarmStatus, CalibrationWatch, WitnessReference};
use crate::core::hybrid::Setup;
use crate::core::pose::Pose;
use crate::core::sample::{Device, Sample, Tool};
use crate::devices::igtl::client::{IgtlOptions, IgtlTracker, parse_tool_map};
use crate::devices::igtl::codec::{STATUS_OK, Status};
use crate::devices::igtl::server::{CorrectedPose, IgtlServer, NamedStatus, ServerOptions, VersionPolicy};
use crate::devices::open::{load_roms, open_tracker, parse_spec};
use crate::devices::{DeviceError, DeviceEvent, DeviceStatus, Tracker, spawn_stream};
use crate::io::model::load_model;
use crate::io::recording::read_recording;
use crate::io::setup::read_setup;
use anyhow::{Context, bail};
use std::net::{IpAddr, SocketAddr};
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::{Duration, Instant};

#[derive(Debug, clap::Args)]
pub struct ServeArgs {
    /// Distortion model JSON (from `emcal fit`).
    #[arg(long)]
    pub model: PathBuf,
    /// EM source: `replay:FILE.csv`, `sim` or `igtl:HOST[:PORT]`.
    #[arg(long)]
    pub magnetic: String,
    /// TCP port to serve on (0 = any free port; the chosen one is logged).
    #[arg(long, default_value_t = crate::devices::igtl::server::DEFAULT_SERVE_PORT)]
    pub port: u16,
    /// Address to bind; loopback unless told otherwise.
    #[arg(long, default_value = "127.0.0.1")]
    pub bind: IpAddr,
    /// Name of the streamed transform (DEVICE_NAME keeps the first 20
    /// characters; v3 clients also get the whole name as IGTL_DEVICE_NAME).
    #[arg(long, default_value = "CorrectedReceiver")]
    pub device_name: String,
    /// Header version sent: auto (v1 until the client speaks v3, like PLUS), 1 or 2.
    #[arg(long, default_value = "auto", value_parser = ["auto", "1", "2"])]
    pub header_version: String,
    /// Messages queued per client before its oldest are dropped.
    #[arg(long, default_value_t = 256)]
    pub queue: usize,
    /// Clients served at once; when all slots are taken a newcomer evicts a
    /// stalled client (not reading, or a message left unfinished), else it
    /// is refused.
    #[arg(long, default_value_t = 16)]
    pub max_clients: usize,
    /// Wait for this many clients before starting the EM source.
    #[arg(long, default_value_t = 0)]
    pub wait_clients: usize,
    /// Upper bound on the wait for `--wait-clients` (seconds).
    #[arg(long, default_value_t = 60.0)]
    pub wait_timeout_s: f64,
    /// Replay pacing: 1 = real time, 2 = twice as fast, 0 = as fast as possible.
    #[arg(long, default_value_t = 1.0)]
    pub replay_speed: f64,
    /// For `igtl:` sources: `Name=tool,...` (default ReceiverToTransmitter=receiver).
    #[arg(long)]
    pub igtl_map: Option<String>,
    /// Optical tracker for the stale-calibration alarm: ndi:PORT or
    /// `igtl:HOST[:PORT]` (as for `emcal record`), or replay:FILE.csv (its
    /// stylus and generator rows; the same file as `--magnetic` replays both
    /// in one stream, in step). Needs --setup.
    #[arg(long)]
    pub optical: Option<String>,
    /// Passive tool definition for an NDI optical tracker, `[stylus=|generator=]FILE`.
    #[arg(long = "rom", value_name = "FILE")]
    pub roms: Vec<String>,
    /// Set-up JSON the model was calibrated with (the two fixed transforms), for --optical.
    #[arg(long)]
    pub setup: Option<PathBuf>,
    /// DEVICE_NAME of the alarm's STATUS messages (ASCII, at most 20 characters).
    #[arg(long, default_value = "CalibrationAlarm")]
    pub alarm_name: String,
}

/// STATUS code of a stale calibration ("configuration error" in OpenIGTLink).
pub const STATUS_STALE: u16 = 10;

/// The alarm's state as the STATUS message `serve` sends.
pub fn alarm_message(device_name: &str, a: &AlarmStatus) -> NamedStatus {
    let code = if a.state == AlarmState::Stale {
        STATUS_STALE
    } else {
        STATUS_OK
    };
    let um = a.residual_mm * 1000.0;
    NamedStatus {
        device_name: device_name.to_string(),
        t_s: a.t_s,
        status: Status {
            code,
            subcode: if um.is_finite() { um.round() as i64 } else { 0 },
            error_name: a.state.as_str().into(),
            message: a.describe(),
        },
        metadata: vec![
            ("CalibrationStatus".into(), a.state.as_str().into()),
            ("residual_mm".into(), format!("{:.3}", a.residual_mm)),
            ("expected_mm".into(), format!("{:.3}", a.expected_mm)),
            ("CalibrationSource".into(), a.source.as_str().into()),
        ],
    }
}

pub fn run(args: ServeArgs) -> anyhow::Result<()> {
    let file = load_model(&args.model)?;
    let model = file.model;
    if !(args.replay_speed.is_finite() && args.replay_speed >= 0.0) {
        bail!("--replay-speed must be >= 0");
    }
    if args.alarm_name.is_empty() || args.alarm_name.len() > 20 || !args.alarm_name.is_ascii() {
        bail!("--alarm-name must be 1 to 20 ASCII characters");
    }
    let witness = file.report.witness.filter(WitnessReference::is_valid);
    let mut watch = match (&args.optical, &args.setup) {
        (Some(_), Some(path)) => Some(CalibrationWatch::new(read_setup(path)?, &file.report)),
        (Some(_), None) => {
            bail!("--optical needs --setup (the fixed transforms the model was calibrated with)")
        }
        (None, Some(_)) => bail!("--setup is for the alarm's --optical tracker, but no --optical was given"),
        // the witness alone: no optical samples, so no pairs; the set-up is unused
        (None, None) if witness.is_some() => Some(CalibrationWatch::new(
            Setup {
                transmitter_in_generator_marker: Pose::identity(),
                receiver_in_stylus_marker: Pose::identity(),
            },
            &file.report,
        )),
        (None, None) => None,
    };
    if let Some(w) = witness {
        eprintln!(
            "emcal serve: watching the witness receiver against its reading at calibration \
             ({:.1}, {:.1}, {:.1}) mm",
            w.position_mm[0], w.position_mm[1], w.position_mm[2]
        );
    }
    let roms = load_roms(&args.roms).map_err(|e| anyhow::anyhow!("--rom {e}"))?;
    if !roms.is_empty() && args.optical.is_none() {
        bail!("--rom is for the optical tracker, but no --optical device was given");
    }
    let (tracker, optical) = open_sources(&args, &roms)?;
    let options = ServerOptions {
        bind: SocketAddr::new(args.bind, args.port),
        device_name: args.device_name.clone(),
        version: match args.header_version.as_str() {
            "1" => VersionPolicy::V1,
            "2" => VersionPolicy::V2,
            _ => VersionPolicy::Auto,
        },
        queue_capacity: args.queue.max(1),
        max_clients: args.max_clients.max(1),
        log: Arc::new(|line: &str| eprintln!("emcal serve: {line}")),
        ..ServerOptions::default()
    };
    let server =
        IgtlServer::bind(options).with_context(|| format!("cannot listen on {}:{}", args.bind, args.port))?;
    eprintln!(
        "emcal serve: listening on {} (device '{}', source {})",
        server.local_addr(),
        args.device_name,
        tracker.describe()
    );
    if args.wait_clients > 0 {
        let timeout = Duration::from_secs_f64(args.wait_timeout_s.clamp(0.0, 1e6));
        if !server.wait_for_clients(args.wait_clients, timeout) {
            bail!(
                "no {} client(s) connected within {:.0} s",
                args.wait_clients,
                args.wait_timeout_s
            );
        }
        eprintln!(
            "emcal serve: {} client(s) connected, streaming",
            args.wait_clients
        );
    }
    // both trackers' events in one channel, tagged by role
    let (tx, events) = std::sync::mpsc::channel::<(Device, DeviceEvent)>();
    for (device, t) in
        std::iter::once((Device::Magnetic, tracker)).chain(optical.map(|t| (Device::Optical, t)))
    {
        let handle = spawn_stream(t, 64, Arc::new(|| {}));
        let tx = tx.clone();
        std::thread::spawn(move || {
            while let Ok(ev) = handle.events.recv() {
                if tx.send((device, ev)).is_err() {
                    break;
                }
            }
        });
    }
    drop(tx);
    let mut served = 0u64;
    let mut outside = 0u64;
    while let Ok((device, ev)) = events.recv() {
        match ev {
            DeviceEvent::Samples(samples) => {
                if device == Device::Magnetic {
                    for s in samples.iter().filter(|s| s.tool == Tool::Receiver) {
                        let pose = if s.valid {
                            let c = model.correct(&s.tool_in_device);
                            outside += u64::from(!c.inside);
                            CorrectedPose {
                                t_s: s.t_host_s,
                                valid: true,
                                receiver_in_transmitter: c.receiver_in_transmitter,
                                inside: c.inside,
                                expected_error_mm: c.expected_error_mm,
                            }
                        } else {
                            CorrectedPose {
                                t_s: s.t_host_s,
                                valid: false,
                                receiver_in_transmitter: s.tool_in_device,
                                inside: false,
                                expected_error_mm: f64::NAN,
                            }
                        };
                        server.publish(&pose);
                        served += 1;
                    }
                }
                if let Some(w) = watch.as_mut() {
                    w.push(&samples, &model);
                    for event in w.take_changes() {
                        eprintln!("emcal serve: {}", event.status.describe());
                        server.publish_status(&alarm_message(&args.alarm_name, &event.status));
                    }
                }
            }
            DeviceEvent::Warning(w) => eprintln!("emcal serve: {w}"),
            DeviceEvent::Status(_) => {}
            DeviceEvent::Closed(why) => {
                let why = why.unwrap_or_else(|| "closed".into());
                if device == Device::Optical {
                    eprintln!("emcal serve: optical tracker stopped ({why}); the calibration alarm is off");
                    continue;
                }
                eprintln!("emcal serve: source stopped: {why}");
                break;
            }
        }
    }
    if let Some(w) = &watch {
        let s = w.alarm().summary();
        eprintln!(
            "emcal serve: calibration alarm: {} at the end, raised {} time(s), stale {:.1} s of {:.1} s watched \
             ({} pairs, {} held out as gross EM failures)",
            s.state.as_str(),
            s.raised,
            s.stale_s,
            s.watched_s,
            s.pairs,
            s.gross_pairs
        );
        if let Some((_, a)) = w.witness() {
            let s = a.summary();
            eprintln!(
                "emcal serve: witness: {} at the end, raised {} time(s), stale {:.1} s of {:.1} s watched \
                 ({} readings, largest offset {:.2}x the allowance)",
                s.state.as_str(),
                s.raised,
                s.stale_s,
                s.watched_s,
                s.pairs,
                s.max_ratio
            );
        }
    }
    let flushed = server.flush(Duration::from_secs(5));
    eprintln!(
        "emcal serve: served {served} pose(s) ({outside} outside the fitted region){}",
        if flushed {
            ""
        } else {
            "; some clients were not flushed"
        }
    );
    Ok(())
}

/// The magnetic source and the optical one, if any.
type Sources = (Box<dyn Tracker>, Option<Box<dyn Tracker>>);

/// The magnetic source and the optical one (if any); a replay of the same
/// file for both is one source carrying both.
fn open_sources(args: &ServeArgs, roms: &[(Tool, Vec<u8>)]) -> anyhow::Result<Sources> {
    let magnetic = args.magnetic.trim();
    let Some(optical) = args.optical.as_deref().map(str::trim) else {
        return Ok((open_source(args)?, None));
    };
    if let Some(path) = optical.strip_prefix("replay:") {
        if magnetic == optical {
            let both = ReplayReceiver::open(
                Path::new(path),
                args.replay_speed,
                &[Tool::Receiver, Tool::Witness, Tool::Stylus, Tool::Generator],
            )?;
            return Ok((Box::new(both), None));
        }
        let o = ReplayReceiver::open(
            Path::new(path),
            args.replay_speed,
            &[Tool::Stylus, Tool::Generator],
        )?;
        return Ok((open_source(args)?, Some(Box::new(o))));
    }
    let spec = parse_spec(optical)?;
    let o = open_tracker(&spec, Device::Optical, roms)
        .with_context(|| format!("cannot start the optical tracker {optical}"))?;
    Ok((open_source(args)?, Some(o)))
}

fn open_source(args: &ServeArgs) -> anyhow::Result<Box<dyn Tracker>> {
    let spec = args.magnetic.trim();
    if let Some(path) = spec.strip_prefix("replay:") {
        return Ok(Box::new(ReplayReceiver::open(
            Path::new(path),
            args.replay_speed,
            &[Tool::Receiver, Tool::Witness],
        )?));
    }
    if let Some(addr) = spec.strip_prefix("igtl:") {
        let options = IgtlOptions {
            tools: match &args.igtl_map {
                Some(m) => parse_tool_map(m).map_err(anyhow::Error::msg)?,
                None => vec![
                    ("ReceiverToTransmitter".into(), Tool::Receiver),
                    ("WitnessToTransmitter".into(), Tool::Witness),
                ],
            },
            ..IgtlOptions::default()
        };
        return Ok(Box::new(IgtlTracker::connect(addr, &options)?));
    }
    if spec == "sim" {
        return Ok(Box::new(SimReceiver::new()));
    }
    bail!("unknown --magnetic source '{spec}' (replay:FILE.csv, sim or igtl:HOST[:PORT])")
}

/// The rows of some tools of a recording CSV, paced by their time stamps.
struct ReplayReceiver {
    path: PathBuf,
    samples: std::collections::VecDeque<Sample>,
    speed: f64,
    start: Option<(Instant, f64)>,
    pending: Option<Sample>,
    done: bool,
}

impl ReplayReceiver {
    fn open(path: &Path, speed: f64, tools: &[Tool]) -> anyhow::Result<Self> {
        let recording = read_recording(path)?;
        let samples: std::collections::VecDeque<Sample> = recording
            .samples
            .into_iter()
            .filter(|s| tools.contains(&s.tool))
            .collect();
        if samples.is_empty() {
            let what: Vec<&str> = tools.iter().map(|t| t.as_str()).collect();
            bail!("{}: no {} rows to replay", path.display(), what.join("/"));
        }
        Ok(ReplayReceiver {
            path: path.to_path_buf(),
            samples,
            speed,
            start: None,
            pending: None,
            done: false,
        })
    }

    fn next_receiver(&mut self) -> Result<Option<Sample>, DeviceError> {
        Ok(self.samples.pop_front())
    }
}

impl Tracker for ReplayReceiver {
    fn describe(&self) -> String {
        format!("replay of {}", self.path.display())
    }

    fn read(&mut self) -> Result<Vec<Sample>, DeviceError> {
        if self.done {
            return Err(DeviceError::Closed("end of replay".into()));
        }
        let mut out = Vec::new();
        let batch_until = Instant::now() + Duration::from_millis(100);
        loop {
            let s = match self.pending.take() {
                Some(s) => s,
                None => match self.next_receiver()? {
                    Some(s) => s,
                    None => {
                        self.done = true;
                        return Ok(out);
                    }
                },
            };
            if self.speed > 0.0 {
                let (t0_wall, t0_s) = *self.start.get_or_insert((Instant::now(), s.t_host_s));
                let due = t0_wall + Duration::from_secs_f64(((s.t_host_s - t0_s) / self.speed).max(0.0));
                let now = Instant::now();
                if due > now {
                    if !out.is_empty() || due > batch_until {
                        // deliver what is due, come back for this one
                        self.pending = Some(s);
                        if out.is_empty() {
                            std::thread::sleep((batch_until - now).min(due - now));
                        }
                        return Ok(out);
                    }
                    // pacing a live replay, not timing a test
                    std::thread::sleep(due - now);
                }
                out.push(s);
                return Ok(out);
            }
            out.push(s);
            if out.len() >= 256 {
                return Ok(out);
            }
        }
    }

    fn status(&self) -> DeviceStatus {
        DeviceStatus {
            connected: !self.done,
            rate_hz: 0.0,
            tools_visible: vec![(Tool::Receiver, true)],
            message: if self.done {
                "end of replay".into()
            } else {
                "replaying".into()
            },
            faults: Vec::new(),
        }
    }
}

/// The simulated rig's receiver, live.
struct SimReceiver {
    samples: Box<dyn Iterator<Item = Sample> + Send>,
    start: Instant,
    t0_s: f64,
}

impl SimReceiver {
    fn new() -> Self {
        use crate::devices::sim::{Pattern, Rig, SimOptions};
        let options = SimOptions {
            seed: 1,
            latency_s: 0.028,
            drift_ppm: 0.0,
            ..SimOptions::default()
        };
        let rig = Rig::new(&options);
        let t0_s = crate::devices::host_time_s();
        SimReceiver {
            samples: Box::new(
                rig.live(Pattern::C, 40.0, 1, t0_s)
                    .filter(|s| s.tool == Tool::Receiver),
            ),
            start: Instant::now(),
            t0_s,
        }
    }
}

impl Tracker for SimReceiver {
    fn describe(&self) -> String {
        "simulated EM tracker".into()
    }
    fn read(&mut self) -> Result<Vec<Sample>, DeviceError> {
        let Some(s) = self.samples.next() else {
            return Err(DeviceError::Closed("simulation ended".into()));
        };
        let due = self.start + Duration::from_secs_f64((s.t_host_s - self.t0_s).max(0.0));
        let now = Instant::now();
        if due > now {
            std::thread::sleep(due - now);
        }
        Ok(vec![s])
    }
    fn status(&self) -> DeviceStatus {
        DeviceStatus {
            connected: true,
            rate_hz: 40.0,
            tools_visible: vec![(Tool::Receiver, true)],
            message: "simulating".into(),
            faults: Vec::new(),
        }
    }
}
