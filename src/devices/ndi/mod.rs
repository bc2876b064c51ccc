//! NDI Combined API trackers (Polaris, Aurora, Vega) over a serial port:
//! transport, initialisation and tracking on top of the I/O-free [`codec`].
//!
//! [`NdiTracker::open`] opens the port at 9600 8N1, INITs (falling back to a
//! serial break and the `RESET` reply when the device does not answer),
//! raises the baud rate with `COMM`, frees stale handles, requests a handle
//! and uploads the `.rom` of every passive tool (`PHRQ`, `PVWR`), initialises
//! and enables every handle (`PHSR`, `PINIT`, `PENA`) and starts tracking.
//! [`Tracker::read`] then polls `BX` (or `TX`) and turns each handle record
//! into a [`Sample`]: missing, disabled or out-of-volume tools become invalid
//! samples, the device frame number is kept, repeated frames are dropped and
//! gaps are reported. The host timestamp of a reply is taken when its first
//! byte is read.
//!
//! Faults: a binary reply whose header CRC fails is lost at once and the
//! poll is sent again (no wait for the reply timeout); bytes that start no
//! reply are skipped and reported once per burst; every fault is counted by
//! kind in [`DeviceStatus::faults`] and logged at most a few lines per
//! second per kind ([`FaultLog`]). [`NdiConfig::max_consecutive_faults`]
//! corrupted replies in a row re-initialise the device.
//!
//! When the device goes silent or the port disappears (unplugged) the
//! tracker reconnects with a growing pause (up to
//! [`NdiConfig::reconnect_delay_max`]), each attempt in its own `read` so
//! the status ("reconnecting (3)") reaches the user and a stop request is
//! honoured; by default it keeps trying until stopped
//! ([`NdiConfig::reconnect_attempts`] bounds it). Samples already returned
//! are never touched again, and frame bookkeeping survives the reconnect.

pub mod codec;
pub mod emulator;

use crate::core::pose::{Pose, pose_from_parts};
use crate::devices::{Device, DeviceError, DeviceStatus, FaultLog, Sample, Tool, Tracker};
use codec::{
    Baud, Command, DecodeError, EnableMode, Frame, HandleRecord, HandleState, OPTION_OUT_OF_VOLUME,
    OPTION_TRANSFORMS, ReplyDecoder, TextStatus, TrackingReply,
};
use serialport::{ClearBuffer, SerialPort};
use std::collections::{BTreeMap, VecDeque};
use std::io::{ErrorKind, Read, Write};
use std::time::{Duration, Instant};

/// Which tracking reply to poll.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ReplyMode {
    /// `BX` binary replies (default).
    Binary,
    /// `TX` text replies.
    Text,
}

/// How to talk to one NDI device.
#[derive(Debug, Clone)]
pub struct NdiConfig {
    /// Serial port path, e.g. `/dev/ttyUSB1`.
    pub path: String,
    /// `Optical` for Polaris/Vega, `Magnetic` for Aurora.
    pub device: Device,
    /// Baud rate to switch to with `COMM` (falls back to slower ones on ERROR06).
    pub baud: Baud,
    /// Passive tools in `.rom` order: the tool each one is, and the file's bytes.
    pub passive_tools: Vec<(Tool, Vec<u8>)>,
    /// Tools assigned to wired handles (Aurora sensors, active Polaris tools)
    /// in ascending handle order.
    pub wired_tools: Vec<Tool>,
    /// Tools of `wired_tools` that may be absent (a witness receiver that
    /// not every rig has): no warning when no handle is left for them.
    pub optional_tools: Vec<Tool>,
    pub mode: ReplyMode,
    /// Longest wait for a reply to one command.
    pub reply_timeout: Duration,
    /// Longest wait for the first `INIT` before trying a serial break.
    pub probe_timeout: Duration,
    /// Longest wait for `RESET` after a break.
    pub reset_timeout: Duration,
    /// No tracking reply for this long: the device is silent; reconnect.
    pub silence_timeout: Duration,
    /// Reconnect attempts before giving up (`u32::MAX`, the default: until
    /// the stream is stopped).
    pub reconnect_attempts: u32,
    /// Pause before the first reconnect attempt; it doubles after each
    /// failed one up to `reconnect_delay_max`.
    pub reconnect_delay: Duration,
    pub reconnect_delay_max: Duration,
    /// This many corrupted replies in a row (bad CRCs, garbage instead of a
    /// reply) re-initialise the device.
    pub max_consecutive_faults: u32,
    /// Report a drop when a handle's frame number jumps by more than this.
    pub max_frame_step: u32,
    /// Send a serial break when the device does not answer `INIT`.
    pub use_break: bool,
}

impl NdiConfig {
    /// Defaults for a device on `path` (115200 baud, BX, ndicapi-like timeouts).
    pub fn new(path: impl Into<String>, device: Device) -> Self {
        Self {
            path: path.into(),
            device,
            baud: Baud::B115200,
            passive_tools: Vec::new(),
            wired_tools: Vec::new(),
            optional_tools: Vec::new(),
            mode: ReplyMode::Binary,
            reply_timeout: Duration::from_secs(2),
            probe_timeout: Duration::from_millis(500),
            reset_timeout: Duration::from_secs(7),
            silence_timeout: Duration::from_secs(3),
            reconnect_attempts: u32::MAX,
            reconnect_delay: Duration::from_millis(250),
            reconnect_delay_max: Duration::from_secs(2),
            max_consecutive_faults: 10,
            max_frame_step: 4,
            use_break: true,
        }
    }
}

pub use crate::devices::host_time_s;

/// Port read timeout: short, so `read` stays well under 100 ms.
const READ_SLICE: Duration = Duration::from_millis(20);
/// How long one `Tracker::read` call waits for data.
const READ_BUDGET: Duration = Duration::from_millis(80);

struct Link {
    port: Box<dyn SerialPort>,
    decoder: ReplyDecoder,
    /// Host time at which the first byte of the reply now in the decoder arrived.
    reply_start_s: Option<f64>,
}

/// Outcome of waiting for bytes.
enum Got {
    Frame(Frame, f64),
    Dropped(DecodeError),
    Nothing,
}

impl Link {
    fn open(path: &str) -> Result<Link, DeviceError> {
        let port = serialport::new(path, 9600)
            .data_bits(serialport::DataBits::Eight)
            .parity(serialport::Parity::None)
            .stop_bits(serialport::StopBits::One)
            .flow_control(serialport::FlowControl::None)
            .timeout(READ_SLICE)
            .open()
            .map_err(|e| DeviceError::Closed(format!("cannot open serial port {path}: {e}")))?;
        Ok(Link {
            port,
            decoder: ReplyDecoder::new(),
            reply_start_s: None,
        })
    }

    fn send(&mut self, bytes: &[u8]) -> Result<(), DeviceError> {
        self.port.write_all(bytes).map_err(port_error)?;
        self.port.flush().map_err(port_error)
    }

    /// Drop stale input (leftovers of a timed-out command).
    fn flush_input(&mut self) {
        let _ = self.port.clear(ClearBuffer::Input);
        self.decoder.clear();
        self.reply_start_s = None;
    }

    /// Wait at most `budget` for the next frame or decode problem.
    fn next(&mut self, budget: Duration) -> Result<Got, DeviceError> {
        let deadline = Instant::now() + budget;
        let mut buf = [0u8; 1024];
        loop {
            if let Some(item) = self.decoder.next_frame() {
                let t = self.reply_start_s.unwrap_or_else(host_time_s);
                self.reply_start_s = if self.decoder.buffered() > 0 {
                    Some(t)
                } else {
                    None
                };
                return Ok(match item {
                    Ok(f) => Got::Frame(f, t),
                    Err(e) => Got::Dropped(e),
                });
            }
            if Instant::now() >= deadline {
                return Ok(Got::Nothing);
            }
            match self.port.read(&mut buf) {
                Ok(0) => return Err(DeviceError::Closed("serial port closed (end of file)".into())),
                Ok(n) => {
                    let t = host_time_s();
                    if self.decoder.buffered() == 0 {
                        self.reply_start_s = Some(t);
                    }
                    self.decoder.feed(&buf[..n]);
                }
                Err(e) if e.kind() == ErrorKind::TimedOut || e.kind() == ErrorKind::Interrupted => {}
                Err(e) => return Err(port_error(e)),
            }
        }
    }
}

fn port_error(e: std::io::Error) -> DeviceError {
    DeviceError::Closed(format!("serial port failed: {e}"))
}

/// Per-handle bookkeeping.
#[derive(Debug, Clone)]
struct HandleInfo {
    tool: Tool,
    last_frame: Option<u32>,
    last_valid: bool,
}

/// An NDI tracker implementing [`Tracker`].
pub struct NdiTracker {
    config: NdiConfig,
    link: Option<Link>,
    handles: BTreeMap<u8, HandleInfo>,
    warnings: Vec<String>,
    poll_sent: Option<Instant>,
    last_reply: Instant,
    reply_times: VecDeque<Instant>,
    message: String,
    unknown_handles_reported: bool,
    faults: FaultLog,
    /// Garbage bytes of the burst being skipped (reported when it ends).
    garbage_burst: usize,
    /// A header CRC failed: what follows, up to the next good reply, is the
    /// rest of that reply.
    resyncing: bool,
    /// Corrupted replies since the last good one.
    consecutive_faults: u32,
    /// Set while the link is down: why, attempts so far, next attempt, pause.
    lost: Option<Lost>,
}

#[derive(Debug, Clone)]
struct Lost {
    why: String,
    attempts: u32,
    next_attempt: Instant,
    delay: Duration,
    since: Instant,
    /// Last frame per tool before the loss (repeats stay dropped after it).
    frames: BTreeMap<Tool, Option<u32>>,
}

impl NdiTracker {
    /// Open the port, initialise the device and start tracking.
    pub fn open(config: NdiConfig) -> Result<NdiTracker, DeviceError> {
        let mut t = NdiTracker {
            config,
            link: None,
            handles: BTreeMap::new(),
            warnings: Vec::new(),
            poll_sent: None,
            last_reply: Instant::now(),
            reply_times: VecDeque::new(),
            message: "connecting".into(),
            unknown_handles_reported: false,
            faults: FaultLog::new(),
            garbage_burst: 0,
            resyncing: false,
            consecutive_faults: 0,
            lost: None,
        };
        t.connect()?;
        Ok(t)
    }

    /// Port handle -> tool map found during initialisation.
    pub fn handle_tools(&self) -> Vec<(u8, Tool)> {
        self.handles.iter().map(|(h, i)| (*h, i.tool)).collect()
    }

    fn link(&mut self) -> Result<&mut Link, DeviceError> {
        self.link
            .as_mut()
            .ok_or_else(|| DeviceError::Closed("serial port is not open".into()))
    }

    /// Send one command and wait for its ASCII reply; ERROR replies become
    /// `DeviceError::Device` with the code's meaning (`codec::error_message`).
    fn command(&mut self, cmd: &Command, timeout: Duration) -> Result<String, DeviceError> {
        let name = cmd.name();
        let link = self.link()?;
        link.flush_input();
        link.send(&cmd.encode())?;
        let deadline = Instant::now() + timeout;
        loop {
            let left = deadline.saturating_duration_since(Instant::now());
            if left.is_zero() {
                return Err(DeviceError::Protocol(format!(
                    "no reply to {name} within {:.1} s",
                    timeout.as_secs_f64()
                )));
            }
            match self.link()?.next(left)? {
                Got::Frame(Frame::Text(payload), _) => {
                    return match codec::text_status(&payload) {
                        TextStatus::Error(code) => Err(DeviceError::Device(format!(
                            "{name}: {}",
                            codec::describe_error(code)
                        ))),
                        _ => Ok(payload),
                    };
                }
                Got::Frame(Frame::Binary(_), _) => {
                    self.fault(
                        "stale reply",
                        format!("ignored a stale binary reply while waiting for {name}"),
                    );
                }
                Got::Dropped(e) => {
                    let kind = match e {
                        DecodeError::BinaryHeaderCrc => "bad header CRC",
                        DecodeError::BinaryCrc { .. } => "bad body CRC",
                        DecodeError::TextCrc { .. } => "bad text CRC",
                        DecodeError::Garbage { .. } => "garbage",
                    };
                    self.fault(kind, format!("while waiting for {name}: {e}"));
                }
                Got::Nothing => {}
            }
        }
    }

    /// A command whose only good answer is OKAY; retried on a lost or bad reply.
    fn command_okay(&mut self, cmd: &Command) -> Result<(), DeviceError> {
        let mut last = None;
        for _ in 0..3 {
            match self.command(cmd, self.config.reply_timeout) {
                Ok(p) if p == "OKAY" => return Ok(()),
                Ok(p) => {
                    return Err(DeviceError::Protocol(format!(
                        "{} answered {p:?} instead of OKAY",
                        cmd.name()
                    )));
                }
                Err(DeviceError::Protocol(m)) => last = Some(m),
                Err(e) => return Err(e),
            }
        }
        Err(DeviceError::Protocol(last.unwrap_or_default()))
    }

    fn command_data(&mut self, cmd: &Command) -> Result<String, DeviceError> {
        let mut last = None;
        for _ in 0..3 {
            match self.command(cmd, self.config.reply_timeout) {
                Ok(p) => return Ok(p),
                Err(DeviceError::Protocol(m)) => last = Some(m),
                Err(e) => return Err(e),
            }
        }
        Err(DeviceError::Protocol(last.unwrap_or_default()))
    }

    /// INIT at 9600 baud; if that fails, break, wait for RESET and INIT again.
    fn init(&mut self) -> Result<(), DeviceError> {
        let probe = self.command(&Command::Init, self.config.probe_timeout);
        if let Ok(p) = &probe
            && p == "OKAY"
        {
            return Ok(());
        }
        if !self.config.use_break {
            return match probe {
                Ok(p) => Err(DeviceError::Protocol(format!(
                    "INIT answered {p:?} instead of OKAY"
                ))),
                Err(e) => Err(e),
            };
        }
        let reset_timeout = self.config.reset_timeout;
        let link = self.link()?;
        link.flush_input();
        link.port
            .set_break()
            .map_err(|e| DeviceError::Closed(format!("cannot send a serial break: {e}")))?;
        std::thread::sleep(Duration::from_millis(250));
        let _ = link.port.clear_break();
        let deadline = Instant::now() + reset_timeout;
        let mut reset_seen = false;
        while !reset_seen {
            let left = deadline.saturating_duration_since(Instant::now());
            if left.is_zero() {
                break;
            }
            if let Got::Frame(Frame::Text(p), _) = self.link()?.next(left)? {
                reset_seen = p == "RESET";
            }
        }
        if !reset_seen {
            self.warnings
                .push("no RESET reply after a serial break; trying INIT anyway".into());
        }
        self.command_okay(&Command::Init)
    }

    /// Switch to the configured baud rate, trying slower ones on ERROR06.
    fn raise_baud(&mut self) -> Result<(), DeviceError> {
        let target = self.config.baud.rate();
        let mut candidates: Vec<Baud> = Baud::ALL
            .into_iter()
            .filter(|b| b.rate() <= target && b.rate() > 9600)
            .collect();
        candidates.sort_by_key(|b| std::cmp::Reverse(b.rate()));
        for baud in candidates {
            let cmd = Command::Comm {
                baud,
                handshake: false,
            };
            match self.command(&cmd, self.config.reply_timeout) {
                Ok(p) if p == "OKAY" => {
                    // The device switches after its OKAY; give it a moment.
                    std::thread::sleep(Duration::from_millis(100));
                    let link = self.link()?;
                    link.port.set_baud_rate(baud.rate()).map_err(|e| {
                        DeviceError::Closed(format!("cannot set the host port to {} baud: {e}", baud.rate()))
                    })?;
                    link.flush_input();
                    return Ok(());
                }
                Err(DeviceError::Device(m)) if m.contains("ERROR06") => continue,
                Ok(p) => return Err(DeviceError::Protocol(format!("COMM answered {p:?}"))),
                Err(e) => return Err(e),
            }
        }
        self.warnings
            .push("the device refused every faster baud rate; staying at 9600".into());
        Ok(())
    }

    fn phsr(&mut self, filter: u8) -> Result<Vec<(u8, u16)>, DeviceError> {
        let p = self.command_data(&Command::Phsr(filter))?;
        codec::parse_phsr(&p).map_err(|e| DeviceError::Protocol(format!("PHSR: {e}")))
    }

    /// The whole initialisation sequence up to TSTART.
    fn connect(&mut self) -> Result<(), DeviceError> {
        self.link = None;
        self.link = Some(Link::open(&self.config.path)?);
        self.handles.clear();
        self.init()?;
        if self.config.baud != Baud::B9600 {
            self.raise_baud()?;
        }
        for (h, _) in self.phsr(codec::phsr::TO_FREE)? {
            self.command_okay(&Command::Phf(h))?;
        }
        let passive = self.config.passive_tools.clone();
        for (i, (tool, rom)) in passive.iter().enumerate() {
            let p = self.command_data(&Command::Phrq)?;
            let handle = codec::parse_phrq(&p).map_err(|e| DeviceError::Protocol(format!("PHRQ: {e}")))?;
            let chunks = codec::pvwr_chunks(rom).map_err(|e| {
                DeviceError::Protocol(format!("tool definition {} ({}): {e}", i + 1, tool.as_str()))
            })?;
            for (address, data) in chunks {
                self.command_okay(&Command::Pvwr {
                    handle,
                    address,
                    data,
                })
                .map_err(|e| {
                    DeviceError::Device(format!("loading the .rom of the {}: {e}", tool.as_str()))
                })?;
            }
            self.handles.insert(
                handle,
                HandleInfo {
                    tool: *tool,
                    last_frame: None,
                    last_valid: false,
                },
            );
        }
        for _ in 0..8 {
            let to_init = self.phsr(codec::phsr::TO_INIT)?;
            if to_init.is_empty() {
                break;
            }
            for (h, _) in to_init {
                self.command_okay(&Command::Pinit(h))?;
            }
        }
        for (h, _) in self.phsr(codec::phsr::TO_ENABLE)? {
            // Any non-ERROR answer is success for PENA (it may carry warnings).
            self.command_data(&Command::Pena(h, EnableMode::Dynamic))?;
        }
        let enabled = self.phsr(codec::phsr::ENABLED)?;
        let mut wired = self.config.wired_tools.iter();
        for (h, _) in &enabled {
            if self.handles.contains_key(h) {
                continue;
            }
            match wired.next() {
                Some(tool) => {
                    self.handles.insert(
                        *h,
                        HandleInfo {
                            tool: *tool,
                            last_frame: None,
                            last_valid: false,
                        },
                    );
                }
                None => self.warnings.push(format!(
                    "port handle {h:02X} is enabled but no tool is assigned to it; ignored"
                )),
            }
        }
        let unassigned: Vec<&str> = wired
            .filter(|t| !self.config.optional_tools.contains(t))
            .map(|t| t.as_str())
            .collect();
        if !unassigned.is_empty() {
            self.warnings.push(format!(
                "no port handle found for: {} (is the sensor plugged in?)",
                unassigned.join(", ")
            ));
        }
        if self.handles.is_empty() {
            return Err(DeviceError::Device(
                "no tool to track: give .rom files for passive tools or plug in a wired tool".into(),
            ));
        }
        self.command_okay(&Command::Tstart)?;
        self.poll_sent = None;
        self.last_reply = Instant::now();
        self.message = "tracking".into();
        Ok(())
    }

    fn poll_command(&self) -> Command {
        let option = OPTION_TRANSFORMS | OPTION_OUT_OF_VOLUME;
        match self.config.mode {
            ReplyMode::Binary => Command::Bx(option),
            ReplyMode::Text => Command::Tx(option),
        }
    }

    /// The link is lost (silence, unplugged, repeated faults): close it and
    /// start reconnecting; the attempts happen in the next `read`s.
    fn lose_link(&mut self, why: &str) {
        self.link = None;
        self.poll_sent = None;
        self.resyncing = false;
        self.consecutive_faults = 0;
        self.end_garbage_burst();
        if self.lost.is_none() {
            let path = self.config.path.clone();
            self.faults.note(
                "link lost",
                || format!("NDI device on {path}: {why}; reconnecting"),
                &mut self.warnings,
            );
            self.lost = Some(Lost {
                why: why.to_string(),
                attempts: 0,
                next_attempt: Instant::now() + self.config.reconnect_delay,
                delay: self.config.reconnect_delay,
                since: Instant::now(),
                frames: self.handles.values().map(|i| (i.tool, i.last_frame)).collect(),
            });
        }
        self.message = self.reconnect_message(0);
    }

    fn reconnect_message(&self, attempt: u32) -> String {
        if self.config.reconnect_attempts == u32::MAX {
            format!("reconnecting ({})", attempt.max(1))
        } else {
            format!(
                "reconnecting ({}/{})",
                attempt.max(1),
                self.config.reconnect_attempts
            )
        }
    }

    /// One step of reconnecting: wait (at most ~100 ms) for the next
    /// attempt or make it. Err when the attempts are used up.
    fn reconnect_step(&mut self) -> Result<(), DeviceError> {
        let Some(mut lost) = self.lost.take() else {
            return Ok(());
        };
        let now = Instant::now();
        if now < lost.next_attempt {
            std::thread::sleep((lost.next_attempt - now).min(Duration::from_millis(100)));
            self.lost = Some(lost);
            return Ok(());
        }
        lost.attempts += 1;
        let n = lost.attempts;
        self.message = self.reconnect_message(n);
        let keep = lost.frames.clone();
        match self.connect() {
            Ok(()) => {
                // Keep frame bookkeeping per tool so repeats stay dropped.
                for info in self.handles.values_mut() {
                    info.last_frame = keep.get(&info.tool).copied().flatten();
                }
                self.warnings.push(format!(
                    "reconnected after attempt {n} ({:.1} s after: {})",
                    lost.since.elapsed().as_secs_f64(),
                    lost.why
                ));
                Ok(())
            }
            Err(e) => {
                self.link = None;
                if n >= self.config.reconnect_attempts {
                    self.message = "stopped".into();
                    return Err(DeviceError::Closed(format!(
                        "NDI device on {}: {}; {n} reconnect attempt(s) failed (last: {e})",
                        self.config.path, lost.why
                    )));
                }
                let path = self.config.path.clone();
                self.faults.note(
                    "reconnect attempt failed",
                    || format!("{path}: attempt {n}: {e}"),
                    &mut self.warnings,
                );
                lost.next_attempt = Instant::now() + lost.delay;
                lost.delay = (lost.delay * 2).min(self.config.reconnect_delay_max);
                self.lost = Some(lost);
                Ok(())
            }
        }
    }

    /// Count one fault of `kind`; rate-limited line.
    fn fault(&mut self, kind: &'static str, detail: String) {
        self.faults.note(kind, || detail, &mut self.warnings);
    }

    /// The garbage burst being skipped is over: report it (once).
    fn end_garbage_burst(&mut self) {
        let n = std::mem::take(&mut self.garbage_burst);
        if n > 0 {
            self.fault(
                "garbage",
                format!("skipped a burst of {n} byte(s) that start no reply"),
            );
        }
    }

    /// A reply was lost to corruption: ask again, and re-initialise after
    /// too many in a row.
    fn corrupted_reply(&mut self) -> Result<(), DeviceError> {
        self.poll_sent = None;
        self.consecutive_faults += 1;
        if self.consecutive_faults >= self.config.max_consecutive_faults {
            let why = format!("{} corrupted replies in a row", self.consecutive_faults);
            self.fault("repeated faults", format!("{why}; re-initialising the device"));
            self.lose_link(&why);
            // the first attempt at once: the port is there
            if let Some(l) = self.lost.as_mut() {
                l.next_attempt = Instant::now();
            }
        }
        Ok(())
    }

    fn samples_from(&mut self, reply: &TrackingReply, t_host_s: f64) -> Vec<Sample> {
        let mut out = Vec::with_capacity(reply.handles.len());
        for rec in &reply.handles {
            let Some(info) = self.handles.get_mut(&rec.handle) else {
                if !self.unknown_handles_reported {
                    self.unknown_handles_reported = true;
                    self.warnings.push(format!(
                        "reply contains port handle {:02X}, which no tool uses",
                        rec.handle
                    ));
                }
                continue;
            };
            if let (Some(f), Some(last)) = (rec.frame, info.last_frame) {
                if f == last {
                    continue; // the same measurement again
                }
                let tool = info.tool.as_str();
                if f < last {
                    self.faults.note(
                        "frame counter went back",
                        || format!("{tool}: frame counter went back from {last} to {f} (device restarted?)"),
                        &mut self.warnings,
                    );
                } else if f - last > self.config.max_frame_step {
                    self.faults.note(
                        "frames dropped",
                        || {
                            format!(
                                "{tool}: {} frame(s) dropped between frames {last} and {f}",
                                f - last - 1
                            )
                        },
                        &mut self.warnings,
                    );
                }
            }
            if rec.frame.is_some() {
                info.last_frame = rec.frame;
            }
            let (valid, pose) = record_pose(rec);
            if let HandleState::Valid(_) = rec.state
                && pose.is_none()
            {
                let tool = info.tool.as_str();
                self.faults.note(
                    "unusable transform",
                    || format!("{tool}: the device sent an unusable transform (marked invalid)"),
                    &mut self.warnings,
                );
            }
            info.last_valid = valid;
            out.push(Sample {
                device: self.config.device,
                tool: info.tool,
                t_host_s,
                valid,
                tool_in_device: pose.unwrap_or_else(Pose::identity),
                frame: rec.frame.map(u64::from),
            });
        }
        out
    }

    fn note_reply(&mut self) {
        let now = Instant::now();
        self.last_reply = now;
        self.reply_times.push_back(now);
        while self
            .reply_times
            .front()
            .is_some_and(|t| now.duration_since(*t) > Duration::from_secs(1))
        {
            self.reply_times.pop_front();
        }
    }

    fn read_inner(&mut self) -> Result<Vec<Sample>, DeviceError> {
        if self.lost.is_some() {
            self.reconnect_step()?;
            return Ok(Vec::new());
        }
        if self.link.is_none() {
            self.lose_link("serial port lost");
            return Ok(Vec::new());
        }
        if self.poll_sent.is_none() {
            let cmd = self.poll_command().encode();
            let sent = match self.link() {
                Ok(link) => link.send(&cmd),
                Err(e) => Err(e),
            };
            if let Err(e) = sent {
                self.lose_link(&format!("cannot write to the port ({e})"));
                return Ok(Vec::new());
            }
            self.poll_sent = Some(Instant::now());
        }
        let deadline = Instant::now() + READ_BUDGET;
        let mut samples = Vec::new();
        loop {
            let left = deadline.saturating_duration_since(Instant::now());
            if left.is_zero() {
                break;
            }
            let got = match self.link()?.next(left) {
                Ok(g) => g,
                Err(e) => {
                    // The port is gone: hand out what we have, reconnect next time.
                    self.lose_link(&e.to_string());
                    return Ok(samples);
                }
            };
            match got {
                Got::Frame(frame, t) => {
                    self.end_garbage_burst();
                    let parsed = match (&frame, self.config.mode) {
                        (Frame::Binary(body), ReplyMode::Binary) => Some(codec::parse_bx(body)),
                        (Frame::Text(p), _) if codec::parse_error(p).is_some() => {
                            let code = codec::parse_error(p).unwrap_or(0);
                            let name = self.poll_command().name();
                            self.fault(
                                "error reply",
                                format!("the device answered {} to {name}", codec::describe_error(code)),
                            );
                            self.poll_sent = None;
                            self.resyncing = false;
                            if code == 0x0C || code == 0x10 {
                                // Not tracking / not initialised: the device restarted.
                                self.lose_link("the device is no longer tracking");
                                if let Some(l) = self.lost.as_mut() {
                                    l.next_attempt = Instant::now();
                                }
                            }
                            return Ok(samples);
                        }
                        (Frame::Text(p), ReplyMode::Text) => Some(codec::parse_tx(p)),
                        _ => None,
                    };
                    match parsed {
                        Some(Ok(reply)) => {
                            self.poll_sent = None;
                            self.resyncing = false;
                            self.consecutive_faults = 0;
                            self.note_reply();
                            samples.extend(self.samples_from(&reply, t));
                            return Ok(samples);
                        }
                        Some(Err(e)) => {
                            self.fault(
                                "malformed reply",
                                format!("malformed tracking reply dropped: {e}"),
                            );
                            self.resyncing = false;
                            self.corrupted_reply()?;
                            return Ok(samples);
                        }
                        None => self.fault(
                            "reply of the wrong kind",
                            "ignored a reply of the wrong kind".into(),
                        ),
                    }
                }
                Got::Dropped(DecodeError::Garbage { skipped }) => {
                    self.garbage_burst += skipped;
                }
                Got::Dropped(DecodeError::TextCrc { .. }) if self.resyncing => {
                    // a CR inside the rest of the reply whose header was bad
                    self.garbage_burst += 1;
                }
                Got::Dropped(e) => {
                    self.end_garbage_burst();
                    let kind = match e {
                        DecodeError::BinaryHeaderCrc => "bad header CRC",
                        DecodeError::BinaryCrc { .. } => "bad body CRC",
                        DecodeError::TextCrc { .. } => "bad text CRC",
                        DecodeError::Garbage { .. } => "garbage",
                    };
                    self.resyncing = matches!(e, DecodeError::BinaryHeaderCrc);
                    self.fault(kind, format!("{e}; polling again"));
                    // Our reply was corrupted: ask again at once.
                    self.corrupted_reply()?;
                    return Ok(samples);
                }
                Got::Nothing => {}
            }
        }
        if self.link.as_ref().is_some_and(|l| l.decoder.buffered() == 0) {
            self.end_garbage_burst();
        }
        if let Some(sent) = self.poll_sent
            && sent.elapsed() > self.config.reply_timeout
        {
            let detail = format!(
                "no reply to {} within {:.1} s",
                self.poll_command().name(),
                self.config.reply_timeout.as_secs_f64()
            );
            self.fault("reply timeout", detail);
            self.poll_sent = None;
            self.resyncing = false;
        }
        if self.last_reply.elapsed() > self.config.silence_timeout {
            let why = format!(
                "device silent for {:.1} s",
                self.last_reply.elapsed().as_secs_f64()
            );
            self.lose_link(&why);
            if let Some(l) = self.lost.as_mut() {
                l.next_attempt = Instant::now();
            }
        }
        Ok(samples)
    }
}

/// Validity and pose of one handle record.
fn record_pose(rec: &HandleRecord) -> (bool, Option<Pose>) {
    match &rec.state {
        HandleState::Valid(t) => {
            let pose = pose_from_parts(t.translation_mm, t.q_wxyz).ok();
            let in_volume = rec.port_status & codec::port_status::OUT_OF_VOLUME == 0;
            (pose.is_some() && in_volume, pose)
        }
        HandleState::Missing | HandleState::Disabled => (false, None),
    }
}

impl Tracker for NdiTracker {
    fn describe(&self) -> String {
        let kind = match self.config.device {
            Device::Optical => "optical",
            Device::Magnetic => "magnetic",
        };
        format!("NDI {kind} tracker on {}", self.config.path)
    }

    fn read(&mut self) -> Result<Vec<Sample>, DeviceError> {
        self.read_inner()
    }

    fn take_warnings(&mut self) -> Vec<String> {
        self.faults.flush(&mut self.warnings);
        std::mem::take(&mut self.warnings)
    }

    fn status(&self) -> DeviceStatus {
        DeviceStatus {
            connected: self.link.is_some(),
            rate_hz: self.reply_times.len() as f64,
            tools_visible: self.handles.values().map(|i| (i.tool, i.last_valid)).collect(),
            message: self.message.clone(),
            faults: self.faults.counts(),
        }
    }

    fn shutdown(&mut self) {
        if self.link.is_none() {
            return;
        }
        let saved = self.config.reply_timeout;
        self.config.reply_timeout = Duration::from_millis(300);
        let _ = self.command(&Command::Tstop, self.config.reply_timeout);
        let passive: Vec<u8> = self
            .handles
            .iter()
            .filter(|(_, i)| self.config.passive_tools.iter().any(|(t, _)| *t == i.tool))
            .map(|(h, _)| *h)
            .collect();
        for h in passive {
            let _ = self.command(&Command::Phf(h), self.config.reply_timeout);
        }
        let back = Command::Comm {
            baud: Baud::B9600,
            handshake: false,
        };
        let _ = self.command(&back, self.config.reply_timeout);
        self.config.reply_timeout = saved;
        self.link = None;
        self.message = "stopped".into();
    }
}
