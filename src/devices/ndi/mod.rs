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
//! byte is read. When the device goes silent or the port disappears the
//! tracker reconnects a few times before it gives up with a clear error;
//! samples already returned are never touched again.

pub mod codec;
pub mod emulator;

use crate::core::pose::{Pose, pose_from_parts};
use crate::devices::{Device, DeviceError, DeviceStatus, Sample, Tool, Tracker};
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
    pub mode: ReplyMode,
    /// Longest wait for a reply to one command.
    pub reply_timeout: Duration,
    /// Longest wait for the first `INIT` before trying a serial break.
    pub probe_timeout: Duration,
    /// Longest wait for `RESET` after a break.
    pub reset_timeout: Duration,
    /// No tracking reply for this long: the device is silent; reconnect.
    pub silence_timeout: Duration,
    /// Reconnect attempts before giving up.
    pub reconnect_attempts: u32,
    /// Pause between reconnect attempts.
    pub reconnect_delay: Duration,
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
            mode: ReplyMode::Binary,
            reply_timeout: Duration::from_secs(2),
            probe_timeout: Duration::from_millis(500),
            reset_timeout: Duration::from_secs(7),
            silence_timeout: Duration::from_secs(3),
            reconnect_attempts: 3,
            reconnect_delay: Duration::from_millis(500),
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
                    self.warnings
                        .push(format!("ignored a stale binary reply while waiting for {name}"));
                }
                Got::Dropped(e) => self.warnings.push(format!("while waiting for {name}: {e}")),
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
        let unassigned: Vec<&str> = wired.map(|t| t.as_str()).collect();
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

    /// Reconnect after silence or a lost port; Err when every attempt failed.
    fn reconnect(&mut self, why: &str) -> Result<(), DeviceError> {
        self.link = None;
        let n = self.config.reconnect_attempts;
        let mut last = String::new();
        let keep: BTreeMap<Tool, Option<u32>> =
            self.handles.values().map(|i| (i.tool, i.last_frame)).collect();
        for attempt in 1..=n {
            self.message = format!("reconnecting ({attempt}/{n})");
            self.warnings.push(format!("{why}; reconnecting ({attempt}/{n})"));
            std::thread::sleep(self.config.reconnect_delay);
            match self.connect() {
                Ok(()) => {
                    // Keep frame bookkeeping per tool so repeats stay dropped.
                    for info in self.handles.values_mut() {
                        info.last_frame = keep.get(&info.tool).copied().flatten();
                    }
                    self.warnings.push(format!("reconnected after attempt {attempt}"));
                    return Ok(());
                }
                Err(e) => {
                    last = e.to_string();
                    self.link = None;
                }
            }
        }
        self.message = "stopped".into();
        Err(DeviceError::Closed(format!(
            "NDI device on {}: {why}; {n} reconnect attempt(s) failed (last: {last})",
            self.config.path
        )))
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
                if f < last {
                    self.warnings.push(format!(
                        "{}: frame counter went back from {last} to {f} (device restarted?)",
                        info.tool.as_str()
                    ));
                } else if f - last > self.config.max_frame_step {
                    self.warnings.push(format!(
                        "{}: {} frame(s) dropped between frames {last} and {f}",
                        info.tool.as_str(),
                        f - last - 1
                    ));
                }
            }
            if rec.frame.is_some() {
                info.last_frame = rec.frame;
            }
            let (valid, pose) = record_pose(rec);
            if let HandleState::Valid(_) = rec.state
                && pose.is_none()
            {
                self.warnings.push(format!(
                    "{}: the device sent an unusable transform (marked invalid)",
                    info.tool.as_str()
                ));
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
        if self.link.is_none() {
            self.reconnect("serial port lost")?;
        }
        if self.poll_sent.is_none() {
            let cmd = self.poll_command().encode();
            let sent = match self.link() {
                Ok(link) => link.send(&cmd),
                Err(e) => Err(e),
            };
            if let Err(e) = sent {
                self.reconnect(&format!("cannot write to the port ({e})"))?;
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
                    self.link = None;
                    self.poll_sent = None;
                    if samples.is_empty() {
                        self.reconnect(&e.to_string())?;
                        return Ok(samples);
                    }
                    self.warnings.push(e.to_string());
                    return Ok(samples);
                }
            };
            match got {
                Got::Frame(frame, t) => {
                    let parsed = match (&frame, self.config.mode) {
                        (Frame::Binary(body), ReplyMode::Binary) => Some(codec::parse_bx(body)),
                        (Frame::Text(p), _) if codec::parse_error(p).is_some() => {
                            let code = codec::parse_error(p).unwrap_or(0);
                            self.warnings.push(format!(
                                "the device answered {} to {}",
                                codec::describe_error(code),
                                self.poll_command().name()
                            ));
                            self.poll_sent = None;
                            if code == 0x0C || code == 0x10 {
                                // Not tracking / not initialised: the device restarted.
                                self.link = None;
                                self.reconnect("the device is no longer tracking")?;
                            }
                            return Ok(samples);
                        }
                        (Frame::Text(p), ReplyMode::Text) => Some(codec::parse_tx(p)),
                        _ => None,
                    };
                    match parsed {
                        Some(Ok(reply)) => {
                            self.poll_sent = None;
                            self.note_reply();
                            samples.extend(self.samples_from(&reply, t));
                            return Ok(samples);
                        }
                        Some(Err(e)) => {
                            self.warnings
                                .push(format!("malformed tracking reply dropped: {e}"));
                            self.poll_sent = None;
                            return Ok(samples);
                        }
                        None => self.warnings.push("ignored a reply of the wrong kind".into()),
                    }
                }
                Got::Dropped(e) => {
                    self.warnings.push(e.to_string());
                    if !matches!(e, DecodeError::Garbage { .. }) {
                        // Our reply was corrupted: ask again.
                        self.poll_sent = None;
                        return Ok(samples);
                    }
                }
                Got::Nothing => {}
            }
        }
        if let Some(sent) = self.poll_sent
            && sent.elapsed() > self.config.reply_timeout
        {
            self.warnings.push(format!(
                "no reply to {} within {:.1} s",
                self.poll_command().name(),
                self.config.reply_timeout.as_secs_f64()
            ));
            self.poll_sent = None;
        }
        if self.last_reply.elapsed() > self.config.silence_timeout {
            let why = format!(
                "device silent for {:.1} s",
                self.last_reply.elapsed().as_secs_f64()
            );
            self.reconnect(&why)?;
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
        std::mem::take(&mut self.warnings)
    }

    fn status(&self) -> DeviceStatus {
        DeviceStatus {
            connected: self.link.is_some(),
            rate_hz: self.reply_times.len() as f64,
            tools_visible: self.handles.values().map(|i| (i.tool, i.last_valid)).collect(),
            message: self.message.clone(),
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
