//! OpenIGTLink client as a [`Tracker`]: connects to a PLUS server (or any
//! OpenIGTLink server), receives TRANSFORM and TDATA messages, maps named
//! transforms (`StylusToTracker`, ...) to emcal tools and reconnects with
//! backoff when the connection drops.
//!
//! Timestamps: each sample's `t_host_s` is the host clock (seconds since the
//! Unix epoch) when its bytes arrived, unless [`IgtlClock::Device`] is chosen,
//! then it is the message's own OpenIGTLink time stamp (PLUS stamps in UTC).
//! Either way the raw 32.32 device time stamp is kept in `Sample::frame`
//! (`frame / 2^32` = device seconds), so both clocks reach the recording.
//!
//! Validity: a sample is valid unless the sender says otherwise: v3 metadata
//! `TransformStatus` other than `OK` (or `<Name>Status` in TDATA, or
//! `TransformValid` = `0`/`false`), a STATUS message with a code other than
//! OK naming the transform, a tool missing from a TDATA frame it was in
//! before, or a matrix that is not a rigid transform.

use super::codec::{Body, CodecError, Decoder, HeaderVersion, Message, STATUS_OK, Status, Timestamp};
use crate::core::pose::Pose;
use crate::core::sample::{Sample, Tool};
use crate::devices::host_time_s;
use crate::devices::{DeviceError, DeviceStatus, FaultLog, Tracker};
use std::collections::{BTreeMap, BTreeSet};
use std::io::{Read, Write};
use std::net::{SocketAddr, TcpStream, ToSocketAddrs};
use std::time::{Duration, Instant};

/// PLUS / Slicer default port.
pub const DEFAULT_PORT: u16 = 18944;

/// Which clock stamps the samples (see the module docs).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum IgtlClock {
    /// Host time on arrival (default; comparable with other local devices).
    #[default]
    Host,
    /// The sender's OpenIGTLink time stamp (host time if it is 0).
    Device,
}

/// How the client connects and what it maps.
#[derive(Debug, Clone, PartialEq)]
pub struct IgtlOptions {
    /// Transform (or TDATA element) name -> emcal tool.
    pub tools: Vec<(String, Tool)>,
    pub clock: IgtlClock,
    /// Largest message body buffered; bigger ones (e.g. images) are skipped.
    pub max_body: usize,
    /// Send a header-version-2 STATUS after connecting, as 3D Slicer does,
    /// so PLUS answers with v3 messages carrying `TransformStatus`.
    pub announce_v3: bool,
    /// Send STT_TDATA after connecting (for servers that stream TDATA on request).
    pub request_tdata: bool,
    pub connect_timeout: Duration,
    /// First and largest delay between reconnection attempts.
    pub reconnect_initial: Duration,
    pub reconnect_max: Duration,
}

impl Default for IgtlOptions {
    fn default() -> Self {
        IgtlOptions {
            tools: vec![
                ("StylusToTracker".into(), Tool::Stylus),
                ("GeneratorToTracker".into(), Tool::Generator),
                ("ReceiverToTransmitter".into(), Tool::Receiver),
            ],
            clock: IgtlClock::Host,
            max_body: super::codec::DEFAULT_MAX_BODY,
            announce_v3: true,
            request_tdata: false,
            connect_timeout: Duration::from_secs(2),
            reconnect_initial: Duration::from_millis(100),
            reconnect_max: Duration::from_secs(5),
        }
    }
}

impl IgtlOptions {
    /// Replace the mapping from a list like
    /// `StylusToTracker=stylus,GeneratorToTracker=generator`.
    pub fn with_map(mut self, spec: &str) -> Result<Self, String> {
        self.tools = parse_tool_map(spec)?;
        Ok(self)
    }
}

/// Parse `Name=tool[,Name=tool...]` (tools: receiver, generator, stylus, witness).
pub fn parse_tool_map(spec: &str) -> Result<Vec<(String, Tool)>, String> {
    let mut out = Vec::new();
    for item in spec.split(',').map(str::trim).filter(|s| !s.is_empty()) {
        let (name, tool) = item
            .split_once('=')
            .ok_or_else(|| format!("'{item}' is not Name=tool"))?;
        let tool =
            Tool::parse(tool).ok_or_else(|| format!("unknown tool '{}' ({})", tool.trim(), Tool::NAMES))?;
        out.push((name.trim().to_string(), tool));
    }
    if out.is_empty() {
        return Err("empty transform map".into());
    }
    Ok(out)
}

/// `host`, `host:port` or `:port` -> address string with the default port
/// filled in.
pub fn normalise_address(addr: &str) -> String {
    let addr = addr.trim();
    if addr.starts_with('[') {
        // [v6]:port or [v6]
        if addr.contains("]:") {
            addr.to_string()
        } else {
            format!("{addr}:{DEFAULT_PORT}")
        }
    } else if let Some(port) = addr.strip_prefix(':') {
        format!("127.0.0.1:{port}")
    } else if addr.contains(':') {
        addr.to_string()
    } else {
        format!("{addr}:{DEFAULT_PORT}")
    }
}

/// An OpenIGTLink server read as a tracker.
pub struct IgtlTracker {
    addr: String,
    resolved: Vec<SocketAddr>,
    options: IgtlOptions,
    map: BTreeMap<String, Tool>,
    stream: Option<TcpStream>,
    decoder: Decoder,
    warnings: Vec<String>,
    // reconnection
    next_attempt: Instant,
    delay: Duration,
    attempts: u32,
    // status
    message: String,
    last_seen: BTreeMap<Tool, (Instant, bool)>,
    rate_window: (Instant, u32),
    rate_hz: f64,
    // tools expected in TDATA frames (seen in one since connecting); PLUS
    // names frames TDATA_<n>Elem, so this is not keyed by device name
    tdata_tools: BTreeSet<Tool>,
    /// Unmapped names already reported (at most [`MAX_NAMES_KEPT`]).
    unmapped: BTreeSet<String>,
    /// Unknown message types already reported (at most [`MAX_NAMES_KEPT`]).
    unknown_types: BTreeSet<String>,
    faults: FaultLog,
    buf: Vec<u8>,
}

/// Names remembered so that each is reported once; a sender inventing new
/// names forever gets counted and rate-limited lines instead, so memory
/// and the log stay bounded.
const MAX_NAMES_KEPT: usize = 64;

impl IgtlTracker {
    /// Connect to `addr` (`host`, `host:port`; default port 18944). Fails if
    /// the first connection cannot be made; later drops are reconnected.
    pub fn connect(addr: &str, options: &IgtlOptions) -> Result<Self, DeviceError> {
        let addr = normalise_address(addr);
        let resolved: Vec<SocketAddr> = addr
            .to_socket_addrs()
            .map_err(|e| DeviceError::Protocol(format!("cannot resolve OpenIGTLink address '{addr}': {e}")))?
            .collect();
        if resolved.is_empty() {
            return Err(DeviceError::Protocol(format!("'{addr}' resolves to no address")));
        }
        let now = Instant::now();
        let mut t = IgtlTracker {
            addr,
            resolved,
            map: options.tools.iter().cloned().collect(),
            options: options.clone(),
            stream: None,
            decoder: Decoder::new(options.max_body),
            warnings: Vec::new(),
            next_attempt: now,
            delay: options.reconnect_initial,
            attempts: 0,
            message: "connecting".into(),
            last_seen: BTreeMap::new(),
            rate_window: (now, 0),
            rate_hz: 0.0,
            tdata_tools: BTreeSet::new(),
            unmapped: BTreeSet::new(),
            unknown_types: BTreeSet::new(),
            faults: FaultLog::new(),
            buf: vec![0u8; 64 * 1024],
        };
        t.try_connect().map_err(|e| {
            DeviceError::Io(std::io::Error::new(
                e.kind(),
                format!("cannot connect to OpenIGTLink server {}: {e}", t.addr),
            ))
        })?;
        Ok(t)
    }

    fn try_connect(&mut self) -> std::io::Result<()> {
        let mut last = None;
        for a in &self.resolved {
            match TcpStream::connect_timeout(a, self.options.connect_timeout) {
                Ok(s) => {
                    s.set_read_timeout(Some(Duration::from_millis(100)))?;
                    s.set_write_timeout(Some(Duration::from_secs(1)))?;
                    let _ = s.set_nodelay(true);
                    self.stream = Some(s);
                    self.decoder = Decoder::new(self.options.max_body);
                    self.tdata_tools.clear();
                    self.attempts = 0;
                    self.message = format!("connected to {}", self.addr);
                    self.send_hello()?;
                    return Ok(());
                }
                Err(e) => last = Some(e),
            }
        }
        Err(last.unwrap_or_else(|| std::io::Error::other("no address")))
    }

    fn send_hello(&mut self) -> std::io::Result<()> {
        let mut out = Vec::new();
        if self.options.announce_v3 {
            let hello = Message {
                version: HeaderVersion::V2,
                device_name: "emcal".into(),
                timestamp: Timestamp::from_secs_f64(host_time_s()),
                message_id: 0,
                metadata: vec![("emcal".into(), "client".into())],
                body: Body::Status(Status {
                    code: STATUS_OK,
                    subcode: 0,
                    error_name: String::new(),
                    message: String::new(),
                }),
            };
            hello.encode_into(&mut out).map_err(std::io::Error::other)?;
        }
        if self.options.request_tdata {
            let stt = Message::v1(
                "",
                Timestamp::from_secs_f64(host_time_s()),
                Body::StartTrackingData {
                    resolution_ms: 0,
                    coordinate_name: String::new(),
                },
            );
            stt.encode_into(&mut out).map_err(std::io::Error::other)?;
        }
        if let (Some(s), false) = (self.stream.as_mut(), out.is_empty()) {
            s.write_all(&out)?;
        }
        Ok(())
    }

    fn disconnect(&mut self, why: String) {
        self.stream = None;
        let addr = &self.addr;
        self.faults.note(
            "connection lost",
            || format!("OpenIGTLink {addr}: {why}; reconnecting"),
            &mut self.warnings,
        );
        self.message = format!("disconnected: {why}");
        self.next_attempt = Instant::now() + self.delay;
        // reset by the next message that decodes, so an upstream that keeps
        // breaking the stream is retried ever more slowly
        self.delay = (self.delay * 2).min(self.options.reconnect_max);
    }

    fn reconnect_step(&mut self) {
        let now = Instant::now();
        if now < self.next_attempt {
            let wait = (self.next_attempt - now).min(Duration::from_millis(100));
            std::thread::sleep(wait);
            return;
        }
        self.attempts += 1;
        match self.try_connect() {
            Ok(()) => {
                self.warnings
                    .push(format!("OpenIGTLink {}: reconnected", self.addr));
            }
            Err(e) => {
                self.stream = None;
                self.message = format!("reconnecting (attempt {}): {e}", self.attempts);
                self.delay = (self.delay * 2).min(self.options.reconnect_max);
                self.next_attempt = Instant::now() + self.delay;
            }
        }
    }

    fn sample(&mut self, tool: Tool, valid: bool, pose: Pose, msg: &Message, arrival_s: f64) -> Sample {
        let t_host_s = match self.options.clock {
            IgtlClock::Device if !msg.timestamp.is_unused() => msg.timestamp.to_secs_f64(),
            _ => arrival_s,
        };
        self.last_seen.insert(tool, (Instant::now(), valid));
        Sample {
            device: tool.device(),
            tool,
            t_host_s,
            valid,
            tool_in_device: pose,
            frame: (!msg.timestamp.is_unused()).then_some(msg.timestamp.0),
        }
    }

    fn tool_of(&mut self, name: &str) -> Option<Tool> {
        // DEVICE_NAME holds 20 bytes: senders (PLUS) truncate longer names,
        // e.g. "ReceiverToTransmitter" arrives as "ReceiverToTransmitte".
        let t = self.map.get(name).copied().or_else(|| {
            (name.len() == 20)
                .then(|| {
                    self.map
                        .iter()
                        .find(|(k, _)| k.len() > 20 && k.as_bytes().starts_with(name.as_bytes()))
                })
                .flatten()
                .map(|(_, &t)| t)
        });
        if t.is_none() && !self.unmapped.contains(name) {
            let kept = self.unmapped.len() < MAX_NAMES_KEPT;
            if kept {
                self.unmapped.insert(name.to_string());
            }
            let addr = &self.addr;
            self.faults.note(
                "unmapped transform name",
                || {
                    format!(
                        "OpenIGTLink {addr}: ignoring transform '{name}' (not mapped to a tool){}",
                        if kept {
                            ""
                        } else {
                            "; too many names to remember, counting only"
                        }
                    )
                },
                &mut self.warnings,
            );
        }
        t
    }

    fn handle(&mut self, msg: Message, arrival_s: f64, out: &mut Vec<Sample>) {
        match &msg.body {
            Body::Transform(tr) => {
                let name = msg
                    .meta("IGTL_DEVICE_NAME")
                    .unwrap_or(&msg.device_name)
                    .to_string();
                let Some(tool) = self.tool_of(&name) else { return };
                let mut valid =
                    status_ok(msg.meta("TransformStatus")) && valid_flag(msg.meta("TransformValid"));
                let pose = match tr.to_pose() {
                    Ok(p) => p,
                    Err(e) => {
                        if valid {
                            self.faults.note(
                                "unusable matrix",
                                || format!("TRANSFORM '{name}': {e}; sample marked invalid"),
                                &mut self.warnings,
                            );
                        }
                        valid = false;
                        Pose::identity()
                    }
                };
                let s = self.sample(tool, valid, pose, &msg, arrival_s);
                out.push(s);
            }
            Body::TrackingData(elements) => {
                let mut seen = BTreeSet::new();
                for e in elements {
                    let Some(tool) = self.tool_of(&e.name) else {
                        continue;
                    };
                    if !seen.insert(tool) {
                        continue; // first occurrence wins, as in Slicer
                    }
                    let mut valid = status_ok(msg.meta(&format!("{}Status", e.name)));
                    let pose = match e.transform.to_pose() {
                        Ok(p) => p,
                        Err(err) => {
                            if valid {
                                self.faults.note(
                                    "unusable matrix",
                                    || format!("TDATA '{}': {err}; sample marked invalid", e.name),
                                    &mut self.warnings,
                                );
                            }
                            valid = false;
                            Pose::identity()
                        }
                    };
                    let s = self.sample(tool, valid, pose, &msg, arrival_s);
                    out.push(s);
                }
                let missing: Vec<Tool> = self.tdata_tools.difference(&seen).copied().collect();
                for tool in missing {
                    // seen in an earlier frame, omitted now: not visible
                    let s = self.sample(tool, false, Pose::identity(), &msg, arrival_s);
                    out.push(s);
                }
                self.tdata_tools.extend(seen);
            }
            Body::Status(st) if st.code != STATUS_OK => {
                if let Some(&tool) = self.map.get(&msg.device_name) {
                    let s = self.sample(tool, false, Pose::identity(), &msg, arrival_s);
                    out.push(s);
                } else {
                    let addr = &self.addr;
                    self.faults.note(
                        "error status",
                        || {
                            format!(
                                "OpenIGTLink {addr}: status {} from '{}': {} {}",
                                st.code, msg.device_name, st.error_name, st.message
                            )
                        },
                        &mut self.warnings,
                    );
                }
            }
            Body::RtsTrackingData { status } if *status != 0 => {
                self.warnings.push(format!(
                    "OpenIGTLink {}: server refused to stream TDATA (RTS_TDATA status {status})",
                    self.addr
                ));
            }
            _ => {}
        }
    }

    fn update_rate(&mut self, n: usize) {
        let (start, count) = &mut self.rate_window;
        *count += n as u32;
        let el = start.elapsed();
        if el >= Duration::from_secs(1) {
            self.rate_hz = f64::from(*count) / el.as_secs_f64();
            *start = Instant::now();
            *count = 0;
        }
    }
}

fn status_ok(status: Option<&str>) -> bool {
    status.is_none_or(|s| s.eq_ignore_ascii_case("OK"))
}

fn valid_flag(v: Option<&str>) -> bool {
    !matches!(
        v.map(str::trim),
        Some("0") | Some("false") | Some("FALSE") | Some("False")
    )
}

impl Tracker for IgtlTracker {
    fn describe(&self) -> String {
        format!("OpenIGTLink server {}", self.addr)
    }

    fn read(&mut self) -> Result<Vec<Sample>, DeviceError> {
        let mut out = Vec::new();
        let Some(stream) = self.stream.as_mut() else {
            self.reconnect_step();
            return Ok(out);
        };
        let n = match stream.read(&mut self.buf) {
            Ok(0) => {
                self.disconnect("server closed the connection".into());
                return Ok(out);
            }
            Ok(n) => n,
            Err(e) if crate::devices::igtl::is_quiet_read_error(&e) => {
                self.update_rate(0);
                return Ok(out);
            }
            Err(e) => {
                self.disconnect(format!("read failed: {e}"));
                return Ok(out);
            }
        };
        let arrival_s = host_time_s();
        self.decoder.push(&self.buf[..n]);
        while let Some(r) = self.decoder.next_message() {
            match r {
                Ok(msg) => {
                    // a healthy stream: the next drop starts the backoff afresh
                    self.delay = self.options.reconnect_initial;
                    self.handle(msg, arrival_s, &mut out)
                }
                Err(e) => {
                    if let CodecError::UnknownType { type_name, .. } = &e {
                        // ordinary (PLUS sends IMAGE, STRING, ...): named once per type
                        if self.unknown_types.len() < MAX_NAMES_KEPT
                            && self.unknown_types.insert(type_name.clone())
                        {
                            self.warnings.push(format!("OpenIGTLink {}: {e}", self.addr));
                        }
                        continue;
                    }
                    let kind = match &e {
                        CodecError::AbsurdBody { .. } => "absurd message size",
                        CodecError::BadVersion(_) | CodecError::BadText { .. } => "not OpenIGTLink",
                        CodecError::BodyTooLarge { .. } => "message over the size cap",
                        CodecError::BadCrc { .. } => "bad CRC",
                        _ => "malformed message",
                    };
                    let addr = &self.addr;
                    self.faults
                        .note(kind, || format!("OpenIGTLink {addr}: {e}"), &mut self.warnings);
                    if e.is_fatal() {
                        // the bytes are out of step: a fresh connection resynchronises
                        self.disconnect(format!("{kind}; the stream cannot be trusted past this point"));
                        break;
                    }
                }
            }
        }
        if self.stream.is_some() && !out.is_empty() {
            self.message = format!("tracking from {}", self.addr);
        }
        self.update_rate(out.len());
        Ok(out)
    }

    fn take_warnings(&mut self) -> Vec<String> {
        self.faults.flush(&mut self.warnings);
        std::mem::take(&mut self.warnings)
    }

    fn status(&self) -> DeviceStatus {
        let mut tools: Vec<(Tool, bool)> = self
            .map
            .values()
            .copied()
            .collect::<BTreeSet<_>>()
            .into_iter()
            .map(|t| {
                let visible = self
                    .last_seen
                    .get(&t)
                    .is_some_and(|(at, valid)| *valid && at.elapsed() < Duration::from_secs(1));
                (t, visible)
            })
            .collect();
        tools.sort();
        DeviceStatus {
            connected: self.stream.is_some(),
            rate_hz: self.rate_hz,
            tools_visible: tools,
            message: self.message.clone(),
            faults: self.faults.counts(),
        }
    }

    fn shutdown(&mut self) {
        if let Some(s) = self.stream.take() {
            let _ = s.shutdown(std::net::Shutdown::Both);
        }
        self.message = "stopped".into();
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn addresses_and_maps() {
        assert_eq!(normalise_address("localhost"), "localhost:18944");
        assert_eq!(normalise_address("10.0.0.2:1234"), "10.0.0.2:1234");
        assert_eq!(normalise_address(":5000"), "127.0.0.1:5000");
        assert_eq!(normalise_address("[::1]"), "[::1]:18944");
        let m = parse_tool_map("A=stylus, B=receiver").unwrap();
        assert_eq!(
            m,
            vec![("A".to_string(), Tool::Stylus), ("B".to_string(), Tool::Receiver)]
        );
        assert!(parse_tool_map("A=foot").unwrap_err().contains("foot"));
        assert!(parse_tool_map("A").is_err());
        assert!(status_ok(None) && status_ok(Some("OK")) && !status_ok(Some("MISSING")));
        assert!(valid_flag(None) && valid_flag(Some("1")) && !valid_flag(Some("0")));
    }
}
