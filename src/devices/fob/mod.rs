//! Ascension Flock of Birds family trackers (miniBIRD, Flock of Birds) over a
//! serial port: transport on top of the I/O-free [`codec`].
//!
//! One standalone bird (GROUP MODE off) in POSITION/QUATERNION format. The
//! bring-up follows `docs/protocols/ascension-fob.md`: RTS reset, `B` to leave
//! stream mode, `O 1` to confirm the link, format `]`, hemisphere `L`,
//! POSITION SCALING for the range, GROUP MODE 0, `F` (run), a check of the
//! ERROR CODE, then `@` (stream) or one `B` per read (point mode).
//!
//! Timestamps: each record is stamped with the host time of its first byte,
//! estimated as the time the read that returned it completed minus the
//! transmission time of the bytes after it in that chunk (10 bits per byte at
//! the configured baud). USB-serial adapters batch bytes, so this is as close
//! to the wire as the host can get, not better. [`Sample::frame`] is a local
//! counter of records received (the bird has no frame counter); it keeps
//! counting across re-initialisations.
//!
//! Point mode: the bird measures at its MEASUREMENT RATE (read at start-up
//! from CRYSTAL SPEED and MEASUREMENT RATE COUNT, 100 Hz if it cannot be
//! read), whatever the host polls. Polls are paced to at most twice that
//! rate, and a record repeating the previous one exactly within three
//! measurement periods (the same measurement polled again) is dropped and
//! counted, so no measurement is recorded twice under two time stamps.
//!
//! A witness receiver (a second bird on the Flock of Birds Bus,
//! [`FobOptions::witness_address`], spec `fob:PORT?witness=2`): the flock
//! runs in GROUP MODE as the protocol notes' multi-bird bring-up has it:
//! FBB AUTO-CONFIG with the number of units (a pause of
//! [`FobOptions::fbb_settle`] before and after), GROUP MODE 1, format and
//! hemisphere sent to each bird (RS232 TO FBB), FLOCK SYSTEM STATUS checked
//! (each bird accessible, running, with a receiver; otherwise opening fails
//! naming the address), then the stream. Every record ends with its bird's
//! address: the receiver's records are [`Tool::Receiver`], the witness's
//! [`Tool::Witness`] (each with its own frame counter); a record from any
//! other address is dropped and counted. Stream mode only (in point mode a
//! flock answers one record per bird per `B`, which the duplicate check
//! cannot pair).
//!
//! Recovery: garbage is skipped by the codec (resync on the phasing bit) and
//! reported once per burst. Every fault is counted by kind in
//! [`DeviceStatus::faults`] and logged at most a few lines per second per
//! kind ([`crate::devices::FaultLog`]). When no record arrives for
//! [`FobOptions::silence_timeout`], the driver stops the stream, reads the
//! ERROR CODE (reporting it in words), and reconfigures; if the bird does
//! not answer, or the port fails (unplugged), it closes the port and
//! reopens it (with an RTS reset) with a pause growing from
//! [`FobOptions::reconnect_backoff`] to 2 s, one attempt per `read` (the
//! status says "reconnecting (3)"), by default until the stream is stopped
//! ([`FobOptions::max_reconnects`] bounds it). Records decoded before any
//! failure are always returned first.

pub mod codec;
pub mod emulator;

use crate::core::sample::{Device, Sample, Tool};
use crate::devices::{DeviceError, DeviceStatus, FaultLog, Tracker};
use codec::{
    Command, Decoded, Hemisphere, PositionRange, Reading, RecordDecoder, RecordFormat, RecordLayout,
    RotationConvention, error_is_fatal, error_message, param,
};
use serialport::SerialPort;
use std::collections::VecDeque;
use std::io::{Read, Write};
use std::time::{Duration, Instant};

/// How records are requested.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum FobMode {
    /// `@`: the bird sends records continuously (recommended).
    #[default]
    Stream,
    /// `B` per record: one poll per [`Tracker::read`].
    Point,
}

/// Settings of a Flock of Birds connection.
#[derive(Debug, Clone, PartialEq)]
pub struct FobOptions {
    /// Baud rate set on the unit's DIP switches (not negotiated).
    pub baud_rate: u32,
    pub range: PositionRange,
    pub hemisphere: Hemisphere,
    pub mode: FobMode,
    pub rotation: RotationConvention,
    /// Pulse RTS to reset the bird on open and reconnect.
    pub rts_reset: bool,
    /// RTS high time (spec: 1 s).
    pub reset_hold: Duration,
    /// Wait after RTS goes low again (spec: 2 s).
    pub reset_settle: Duration,
    /// Longest wait for a reply to a command.
    pub reply_timeout: Duration,
    /// A gap this long in the input ends a drain (reading until the line is quiet).
    pub quiet: Duration,
    /// No record for this long (stream mode) triggers recovery.
    pub silence_timeout: Duration,
    /// Consecutive failed reconnects before giving up (`u32::MAX`, the
    /// default: until the stream is stopped).
    pub max_reconnects: u32,
    /// Pause before the second reconnect attempt; it doubles after each
    /// failed one, up to 2 s.
    pub reconnect_backoff: Duration,
    /// FBB address of the bird carrying the rod's receiver (1, the master,
    /// unless the flock is cabled otherwise). Used with a witness only.
    pub receiver_address: u8,
    /// FBB address of a second bird whose receiver is the witness, fixed
    /// to the table (`None`: one standalone bird).
    pub witness_address: Option<u8>,
    /// Pause before and after FBB AUTO-CONFIG (spec: >= 300 ms; IGSTK and
    /// Vrui wait 600 ms after).
    pub fbb_settle: Duration,
}

impl Default for FobOptions {
    fn default() -> Self {
        Self {
            baud_rate: 115_200,
            range: PositionRange::Inches36,
            hemisphere: Hemisphere::Forward,
            mode: FobMode::Stream,
            rotation: RotationConvention::default(),
            rts_reset: true,
            reset_hold: Duration::from_secs(1),
            reset_settle: Duration::from_secs(2),
            reply_timeout: Duration::from_millis(500),
            quiet: Duration::from_millis(50),
            silence_timeout: Duration::from_secs(1),
            max_reconnects: u32::MAX,
            reconnect_backoff: Duration::from_millis(250),
            receiver_address: 1,
            witness_address: None,
            fbb_settle: Duration::from_millis(600),
        }
    }
}

impl FobOptions {
    /// Apply one `key=value` option of a device spec such as
    /// `fob:/dev/ttyUSB0?baud=38400&range=72&hemisphere=lower&mode=point`.
    /// Keys: `baud`, `range` (36, 72 or 144 inches), `hemisphere` (forward,
    /// aft, upper, lower, left, right), `mode` (stream, point), `rotation`
    /// (`inverse`: the bird reports transmitter->sensor, the default;
    /// `direct`), `reset` (rts, none), `witness` (FBB address 1-14 of a
    /// second bird carrying the witness receiver), `receiver` (FBB address
    /// of the rod's bird with a witness, default 1). [`Self::validate`]
    /// checks the whole set.
    pub fn set(&mut self, key: &str, value: &str) -> Result<(), String> {
        let v = value.trim().to_ascii_lowercase();
        match key.trim().to_ascii_lowercase().as_str() {
            "baud" => {
                self.baud_rate = match v.parse::<u32>() {
                    Ok(b @ (2400 | 4800 | 9600 | 19200 | 38400 | 57600 | 115200)) => b,
                    _ => return Err(format!("baud {value:?}: the bird supports 2400 .. 115200")),
                }
            }
            "range" => {
                self.range = match v.as_str() {
                    "36" => PositionRange::Inches36,
                    "72" => PositionRange::Inches72,
                    "144" => PositionRange::Inches144,
                    _ => return Err(format!("range {value:?} must be 36, 72 or 144 (inches)")),
                }
            }
            "hemisphere" => {
                self.hemisphere =
                    Hemisphere::parse(&v).ok_or_else(|| format!("unknown hemisphere {value:?}"))?
            }
            "mode" => {
                self.mode = match v.as_str() {
                    "stream" => FobMode::Stream,
                    "point" => FobMode::Point,
                    _ => return Err(format!("mode {value:?} must be stream or point")),
                }
            }
            "rotation" => {
                self.rotation = match v.as_str() {
                    "inverse" => RotationConvention::TransmitterToSensor,
                    "direct" => RotationConvention::SensorToTransmitter,
                    _ => return Err(format!("rotation {value:?} must be inverse or direct")),
                }
            }
            "reset" => {
                self.rts_reset = match v.as_str() {
                    "rts" => true,
                    "none" => false,
                    _ => return Err(format!("reset {value:?} must be rts or none")),
                }
            }
            "witness" | "receiver" => {
                let a = match v.parse::<u8>() {
                    Ok(a @ 1..=14) => a,
                    _ => return Err(format!("{key} {value:?} must be an FBB address, 1 .. 14")),
                };
                if key.trim().eq_ignore_ascii_case("witness") {
                    self.witness_address = Some(a);
                } else {
                    self.receiver_address = a;
                }
            }
            _ => return Err(format!("unknown Flock of Birds option {key:?}")),
        }
        Ok(())
    }

    /// Options that cannot work together, in words: a witness on the
    /// receiver's own address, or a flock in point mode.
    pub fn validate(&self) -> Result<(), String> {
        let Some(w) = self.witness_address else {
            return Ok(());
        };
        if w == self.receiver_address {
            return Err(format!(
                "witness and receiver are both FBB address {w}; the witness is a second bird"
            ));
        }
        if !(1..=14).contains(&w) || !(1..=14).contains(&self.receiver_address) {
            return Err("FBB addresses are 1 .. 14".into());
        }
        if self.mode == FobMode::Point {
            return Err(
                "a witness bird needs mode=stream (a flock answers a poll with one record per bird)".into(),
            );
        }
        Ok(())
    }

    /// The FBB addresses of the birds in use: the receiver's, then the
    /// witness's (empty for a standalone bird).
    fn flock(&self) -> Vec<(u8, Tool)> {
        match self.witness_address {
            Some(w) => vec![(self.receiver_address, Tool::Receiver), (w, Tool::Witness)],
            None => vec![],
        }
    }
}

pub use crate::devices::host_time_s;

type Port = serialport::TTYPort;

/// A Flock of Birds / miniBIRD receiver as a [`Tracker`] (tool `Receiver`,
/// device `Magnetic`).
pub struct FobTracker {
    path: String,
    options: FobOptions,
    port: Option<Port>,
    decoder: RecordDecoder<f64>,
    /// Records received, per tool (receiver, witness).
    frames: [u64; 2],
    warnings: Vec<String>,
    last_record: Instant,
    failed_reconnects: u32,
    recent: VecDeque<f64>,
    /// Last valid record, per tool (receiver, witness).
    last_valid: [Option<Instant>; 2],
    message: String,
    revision: Option<(u8, u8)>,
    buf: Vec<u8>,
    /// Samples received while opening, handed out by the first `read`.
    pending: Vec<Sample>,
    /// An error to report on the next `read`, after the samples that came
    /// before it were handed out.
    deferred: Option<DeviceError>,
    /// Host time of the previous read that returned bytes, and of the
    /// previous sample (timestamps never go back).
    prev_chunk_t: f64,
    prev_sample_t: f64,
    faults: FaultLog,
    /// Point mode: the bird's measurement period, the earliest next poll
    /// and the last record kept (raw words, host time).
    measure_period: Duration,
    next_poll: Instant,
    last_point: Option<(codec::PqRecord, f64)>,
    /// Records decoded (kept or not), to tell a reply came.
    records_seen: u64,
    /// Reconnecting: earliest next attempt and the pause after it.
    next_attempt: Option<Instant>,
    backoff: Duration,
}

/// Longest pause between reconnect attempts.
const MAX_BACKOFF: Duration = Duration::from_secs(2);

impl FobTracker {
    /// Open the port, reset the bird and start tracking. Fails with a clear
    /// message when the port cannot be opened or the bird does not answer.
    pub fn open(port_path: &str, options: &FobOptions) -> Result<Self, DeviceError> {
        options
            .validate()
            .map_err(|m| DeviceError::Device(format!("Flock of Birds on {port_path}: {m}")))?;
        let layout = RecordLayout {
            button: false,
            group: options.witness_address.is_some(),
        };
        let mut t = FobTracker {
            path: port_path.to_string(),
            options: options.clone(),
            port: None,
            decoder: RecordDecoder::new(layout),
            frames: [0; 2],
            warnings: Vec::new(),
            last_record: Instant::now(),
            failed_reconnects: 0,
            recent: VecDeque::new(),
            last_valid: [None; 2],
            message: "connecting".into(),
            revision: None,
            buf: vec![0; 4096],
            pending: Vec::new(),
            deferred: None,
            prev_chunk_t: f64::NEG_INFINITY,
            prev_sample_t: f64::NEG_INFINITY,
            faults: FaultLog::new(),
            measure_period: Duration::from_millis(10),
            next_poll: Instant::now(),
            last_point: None,
            records_seen: 0,
            next_attempt: None,
            backoff: options.reconnect_backoff,
        };
        let mut out = Vec::new();
        t.connect(&mut out)?;
        t.pending = out;
        Ok(t)
    }

    /// Software revision reported by the bird (integer, fraction).
    pub fn revision(&self) -> Option<(u8, u8)> {
        self.revision
    }

    fn open_port(&self) -> Result<Port, DeviceError> {
        let port = serialport::new(&self.path, self.options.baud_rate)
            .data_bits(serialport::DataBits::Eight)
            .parity(serialport::Parity::None)
            .stop_bits(serialport::StopBits::One)
            .flow_control(serialport::FlowControl::None)
            .timeout(Duration::from_millis(20))
            .open_native()
            .map_err(|e| DeviceError::Closed(format!("cannot open serial port {}: {e}", self.path)))?;
        Ok(port)
    }

    /// Open (if needed), reset and configure; start streaming. Records that
    /// arrive while configuring (e.g. the reply to `B`) go to `out`.
    fn connect(&mut self, out: &mut Vec<Sample>) -> Result<(), DeviceError> {
        self.close_port();
        let mut port = self.open_port()?;
        let _ = port.write_request_to_send(false);
        if self.options.rts_reset {
            let ok = port.write_request_to_send(true).is_ok();
            std::thread::sleep(self.options.reset_hold);
            let ok = ok && port.write_request_to_send(false).is_ok();
            if !ok {
                self.warnings.push(format!(
                    "{}: cannot drive RTS (3-wire cable or pseudo-terminal?); hardware reset skipped",
                    self.path
                ));
            }
            std::thread::sleep(self.options.reset_settle);
        }
        let _ = port.clear(serialport::ClearBuffer::Input);
        self.port = Some(port);
        self.decoder.reset();
        let _ = self.decoder.take_skipped();
        // Leave stream mode. The reply to `B` is kept if it decodes as a
        // POSITION/QUATERNION record (a bird still configured from before,
        // e.g. on a reconnect); records of other formats cannot complete
        // (their next phasing byte comes too early) and are skipped.
        // A flock's decoder expects group-mode records (one byte longer):
        // the reply of a bird not yet in group mode is dropped unread.
        self.send(&Command::Point)?;
        let standalone = self.options.witness_address.is_none();
        out.extend(self.drain(standalone)?);
        let rev = self.examine(param::SOFTWARE_REVISION, out)?;
        self.revision = Some((rev[0], rev.get(1).copied().unwrap_or(0)));
        self.configure(out)
    }

    /// Format, hemisphere, scaling, group mode, run; then check the error
    /// code and start the stream.
    fn configure(&mut self, out: &mut Vec<Sample>) -> Result<(), DeviceError> {
        let flock = self.options.flock();
        if flock.is_empty() {
            self.configure_bird(None)?;
            self.send(&Command::Change {
                parameter: param::GROUP_MODE,
                data: vec![0],
            })?;
        } else {
            self.configure_flock(&flock, out)?;
        }
        self.send(&Command::Run)?;
        self.check_error_code(out)?;
        if self.options.mode == FobMode::Stream {
            self.send(&Command::Stream)?;
        } else {
            self.measure_period = self.measurement_period(out);
        }
        self.last_record = Instant::now();
        self.failed_reconnects = 0;
        self.message = format!(
            "tracking ({} mode, {:?} hemisphere)",
            match self.options.mode {
                FobMode::Stream => "stream",
                FobMode::Point => "point",
            },
            self.options.hemisphere
        )
        .to_lowercase();
        Ok(())
    }

    /// Format, hemisphere and scaling of one bird: the standalone one
    /// (`None`) or the bird at an FBB address (each command prefixed with
    /// RS232 TO FBB).
    fn configure_bird(&mut self, address: Option<u8>) -> Result<(), DeviceError> {
        let mut commands = vec![
            Command::Format(RecordFormat::PositionQuaternion),
            Command::Hemisphere(self.options.hemisphere),
        ];
        if let Some(s) = self.options.range.scaling_parameter() {
            commands.push(Command::change_word(param::POSITION_SCALING, s));
        }
        for c in commands {
            if let Some(a) = address {
                self.send(&Command::ToFbb(a))?;
            }
            self.send(&c)?;
        }
        Ok(())
    }

    /// The multi-bird bring-up (module doc): auto-configure the flock,
    /// GROUP MODE on, every bird configured, and each one checked in FLOCK
    /// SYSTEM STATUS.
    fn configure_flock(&mut self, flock: &[(u8, Tool)], out: &mut Vec<Sample>) -> Result<(), DeviceError> {
        let units = flock.iter().map(|(a, _)| *a).max().unwrap_or(1);
        std::thread::sleep(self.options.fbb_settle);
        self.send(&Command::Change {
            parameter: param::FBB_AUTO_CONFIG,
            data: vec![units],
        })?;
        std::thread::sleep(self.options.fbb_settle);
        self.send(&Command::Change {
            parameter: param::GROUP_MODE,
            data: vec![1],
        })?;
        for &(a, _) in flock {
            self.configure_bird(Some(a))?;
        }
        out.extend(self.drain(true)?);
        // a record begun before GROUP MODE (shorter by the address byte)
        // cannot complete: dropped, not reported as garbage
        self.decoder.reset();
        let _ = self.decoder.take_skipped();
        let status = self.examine_with(param::FLOCK_SYSTEM_STATUS, out, false)?;
        let mut missing = Vec::new();
        for &(a, tool) in flock {
            let bits = status.get(usize::from(a) - 1).copied().unwrap_or(0);
            let what = if bits & 0x80 == 0 {
                "is not accessible on the FBB"
            } else if bits & 0x40 == 0 {
                "is not running"
            } else if bits & 0x20 == 0 {
                "has no receiver"
            } else {
                continue;
            };
            missing.push(format!("the {} bird at FBB address {a} {what}", tool.as_str()));
        }
        if !missing.is_empty() {
            return Err(DeviceError::Device(format!(
                "Flock of Birds on {}: {} (FLOCK SYSTEM STATUS); check the addresses set on the \
                 birds' DIP switches and the FBB cabling, or the witness=/receiver= options",
                self.path,
                missing.join("; ")
            )));
        }
        Ok(())
    }

    /// The bird's measurement period from CRYSTAL SPEED and MEASUREMENT
    /// RATE COUNT (spec section 4); 10 ms (100 Hz) when they cannot be read
    /// or give a rate outside 20 .. 200 Hz.
    fn measurement_period(&mut self, out: &mut Vec<Sample>) -> Duration {
        let fallback = Duration::from_millis(10);
        let Ok(crystal) = self.examine_with(param::CRYSTAL_SPEED, out, false) else {
            return fallback;
        };
        let Ok(count) = self.examine_with(param::MEASUREMENT_RATE_COUNT, out, false) else {
            return fallback;
        };
        let c_mhz = f64::from(crystal[0]);
        let n = f64::from(u16::from_le_bytes([count[0], count.get(1).copied().unwrap_or(0)]));
        let rate_hz = 1000.0 / (4.0 * (n * 8.0 / c_mhz.max(1.0)) / 1000.0 + 0.3);
        if (20.0..=200.0).contains(&rate_hz) {
            Duration::from_secs_f64(1.0 / rate_hz)
        } else {
            let path = self.path.clone();
            self.faults.note(
                "measurement rate unknown",
                || format!("{path}: the bird reports a measurement rate of {rate_hz:.0} Hz; pacing polls for 100 Hz"),
                &mut self.warnings,
            );
            fallback
        }
    }

    /// Read the ERROR CODE; warn about recoverable codes, fail on fatal ones.
    fn check_error_code(&mut self, out: &mut Vec<Sample>) -> Result<(), DeviceError> {
        // Any record still in flight goes to `out`, so the examine reply is clean.
        out.extend(self.drain(true)?);
        let code = self.examine(param::ERROR_CODE, out)?[0];
        if code == 0 {
            return Ok(());
        }
        let msg = format!(
            "Flock of Birds on {} reports error {code}: {}",
            self.path,
            error_message(code)
        );
        if error_is_fatal(code) {
            Err(DeviceError::Device(msg))
        } else {
            self.warnings.push(msg);
            Ok(())
        }
    }

    fn send(&mut self, c: &Command) -> Result<(), DeviceError> {
        let bytes = c.encode().map_err(|e| DeviceError::Protocol(e.to_string()))?;
        let port = self
            .port
            .as_mut()
            .ok_or_else(|| DeviceError::Closed("port not open".into()))?;
        port.write_all(&bytes)
            .and_then(|_| port.flush())
            .map_err(|e| DeviceError::Closed(format!("write to {} failed: {e}", self.path)))
    }

    /// EXAMINE VALUE: send `O n` and read the fixed-length raw reply.
    /// The parameters emcal examines reply with 7-bit bytes, so a byte with
    /// the phasing bit starts a data record still in flight (e.g. the reply
    /// to a `B`): those bytes are decoded as a record into `out`, not taken
    /// as the reply.
    fn examine(&mut self, parameter: u8, out: &mut Vec<Sample>) -> Result<Vec<u8>, DeviceError> {
        self.examine_with(parameter, out, true)
    }

    /// EXAMINE VALUE; with `records_in_flight` false (point mode, line
    /// drained) every byte is the reply, so 8-bit replies come through.
    fn examine_with(
        &mut self,
        parameter: u8,
        out: &mut Vec<Sample>,
        records_in_flight: bool,
    ) -> Result<Vec<u8>, DeviceError> {
        let (n, _) = codec::parameter_len(parameter)
            .ok_or_else(|| DeviceError::Protocol(format!("unknown parameter {parameter}")))?;
        self.send(&Command::Examine(parameter))?;
        let deadline = Instant::now() + self.options.reply_timeout;
        let mut reply = Vec::with_capacity(n);
        let record_len = self.decoder.layout().record_len();
        let mut in_record = 0usize;
        while reply.len() < n {
            if Instant::now() >= deadline {
                return Err(DeviceError::Protocol(format!(
                    "no reply from the bird on {} to EXAMINE VALUE {parameter} within {} ms \
                     (check power, cable and the baud rate {})",
                    self.path,
                    self.options.reply_timeout.as_millis(),
                    self.options.baud_rate
                )));
            }
            // One byte at a time: the reply must not be over-read.
            let mut b = [0u8; 1];
            let port = self
                .port
                .as_mut()
                .ok_or_else(|| DeviceError::Closed("port not open".into()))?;
            match port.read(&mut b) {
                Ok(0) => return Err(DeviceError::Closed(format!("{}: port closed", self.path))),
                Ok(_) => {
                    if records_in_flight && b[0] & 0x80 != 0 {
                        in_record = record_len;
                    }
                    if in_record > 0 {
                        in_record -= 1;
                        self.decode_bytes(&b, out);
                    } else {
                        reply.push(b[0]);
                    }
                }
                Err(e) if e.kind() == std::io::ErrorKind::TimedOut => {}
                Err(e) => {
                    return Err(DeviceError::Closed(format!(
                        "read from {} failed: {e}",
                        self.path
                    )));
                }
            }
        }
        Ok(reply)
    }

    /// Read until the line is quiet (or the reply timeout passes). With
    /// `decode` the bytes are decoded as records into the returned samples,
    /// otherwise they are dropped.
    fn drain(&mut self, decode: bool) -> Result<Vec<Sample>, DeviceError> {
        let mut samples = Vec::new();
        let deadline = Instant::now() + self.options.reply_timeout.max(self.options.quiet);
        let mut last = Instant::now();
        loop {
            let now = Instant::now();
            if now >= deadline || now.duration_since(last) >= self.options.quiet {
                break;
            }
            let n = self.read_chunk()?;
            if n > 0 {
                last = Instant::now();
                if decode {
                    self.decode_chunk(n, &mut samples);
                }
            }
        }
        if decode {
            self.decoder.reset();
            let skipped = self.decoder.take_skipped();
            if skipped > 0 {
                let path = &self.path;
                self.faults.note(
                    "garbage",
                    || format!("{path}: a burst of {skipped} stray bytes skipped"),
                    &mut self.warnings,
                );
            }
        }
        Ok(samples)
    }

    /// One read into `self.buf`; 0 on a quiet timeout.
    fn read_chunk(&mut self) -> Result<usize, DeviceError> {
        let path = &self.path;
        let port = self
            .port
            .as_mut()
            .ok_or_else(|| DeviceError::Closed("port not open".into()))?;
        match port.read(&mut self.buf) {
            Ok(0) => Err(DeviceError::Closed(format!("{path}: port closed (end of file)"))),
            Ok(n) => Ok(n),
            Err(e) if e.kind() == std::io::ErrorKind::TimedOut => Ok(0),
            Err(e) if e.kind() == std::io::ErrorKind::Interrupted => Ok(0),
            Err(e) => Err(DeviceError::Closed(format!("read from {path} failed: {e}"))),
        }
    }

    /// Decode `self.buf[..n]`, stamping records with their first byte's time.
    fn decode_chunk(&mut self, n: usize, out: &mut Vec<Sample>) {
        let chunk = std::mem::take(&mut self.buf);
        self.decode_bytes(chunk.get(..n).unwrap_or_default(), out);
        self.buf = chunk;
    }

    /// Decode a chunk just read, stamping records with their first byte's time.
    fn decode_bytes(&mut self, chunk: &[u8], out: &mut Vec<Sample>) {
        let n = chunk.len();
        let t_read = host_time_s();
        let byte_s = 10.0 / f64::from(self.options.baud_rate.max(1));
        let mut decoded = Vec::new();
        self.decoder.feed(chunk, t_read, &mut decoded);
        let prev_chunk = self.prev_chunk_t;
        for d in decoded {
            match d {
                Decoded::Skipped(k) => {
                    let path = &self.path;
                    self.faults.note(
                        "garbage",
                        || format!("{path}: a burst of {k} bytes of garbage skipped (resynchronised on the phasing bit)"),
                        &mut self.warnings,
                    );
                }
                Decoded::Record { record, tag, offset } => {
                    self.records_seen += 1;
                    // Back off by the bytes that followed the first one in
                    // this chunk, but not before the previous chunk was read
                    // (the byte was not there yet) nor before the last sample.
                    let t = (tag - (n.saturating_sub(offset)) as f64 * byte_s)
                        .max(if tag == t_read {
                            prev_chunk
                        } else {
                            f64::NEG_INFINITY
                        })
                        .max(self.prev_sample_t);
                    if self.options.mode == FobMode::Point {
                        let period_s = self.measure_period.as_secs_f64();
                        if let Some((prev, prev_t)) = self.last_point
                            && prev == record
                            && t - prev_t <= 3.0 * period_s
                        {
                            // the same measurement polled again
                            let path = &self.path;
                            self.faults.note(
                                "repeated measurement",
                                || format!("{path}: a poll returned the previous measurement again; dropped"),
                                &mut self.warnings,
                            );
                            continue;
                        }
                        self.last_point = Some((record, t));
                    }
                    let Some(tool) = self.tool_of(record.address) else {
                        let path = &self.path;
                        let a = record.address.unwrap_or(0);
                        self.faults.note(
                            "unknown bird",
                            || format!("{path}: a record from FBB address {a}, which carries no configured receiver; dropped"),
                            &mut self.warnings,
                        );
                        continue;
                    };
                    self.prev_sample_t = t;
                    let reading = Reading::from_record(&record, self.options.range);
                    match reading.to_pose(self.options.rotation) {
                        Ok(pose) => {
                            let k = usize::from(tool == Tool::Witness);
                            self.frames[k] += 1;
                            self.last_record = Instant::now();
                            self.last_valid[k] = Some(self.last_record);
                            if tool == Tool::Receiver {
                                self.recent.push_back(t);
                            }
                            out.push(Sample {
                                device: Device::Magnetic,
                                tool,
                                t_host_s: t,
                                valid: true,
                                tool_in_device: pose,
                                frame: Some(self.frames[k]),
                            });
                        }
                        Err(e) => {
                            let path = &self.path;
                            self.faults.note(
                                "corrupt record",
                                || format!("{path}: corrupt record dropped ({e})"),
                                &mut self.warnings,
                            );
                        }
                    }
                }
            }
        }
        self.prev_chunk_t = t_read;
    }

    /// The tool a record's FBB address belongs to: every record is the
    /// receiver's for a standalone bird; in a flock the receiver's or the
    /// witness's address (a master may send 0 for itself), else `None`.
    fn tool_of(&self, address: Option<u8>) -> Option<Tool> {
        let Some(witness) = self.options.witness_address else {
            return Some(Tool::Receiver);
        };
        match address {
            Some(0) | None => Some(1),
            a => a,
        }
        .and_then(|a| {
            if a == self.options.receiver_address {
                Some(Tool::Receiver)
            } else if a == witness {
                Some(Tool::Witness)
            } else {
                None
            }
        })
    }

    fn close_port(&mut self) {
        if let Some(mut p) = self.port.take() {
            let _ = p.set_exclusive(false);
        }
    }

    /// The bird went quiet: stop the stream, read the error code, reconfigure.
    fn recover_soft(&mut self, out: &mut Vec<Sample>) -> Result<(), DeviceError> {
        self.send(&Command::Point)?;
        out.extend(self.drain(true)?);
        self.configure(out)
    }

    /// Everything failed: reopen the port and start again, one attempt per
    /// call (waiting at most ~100 ms for the next one).
    fn reconnect(&mut self, out: &mut Vec<Sample>) -> Result<(), DeviceError> {
        let now = Instant::now();
        if let Some(at) = self.next_attempt
            && now < at
        {
            std::thread::sleep((at - now).min(Duration::from_millis(100)));
            return Ok(());
        }
        self.failed_reconnects += 1;
        let attempt = self.failed_reconnects;
        let max = self.options.max_reconnects;
        if attempt > max {
            return Err(DeviceError::Closed(format!(
                "Flock of Birds on {} lost: gave up after {max} reconnect attempts ({})",
                self.path, self.message
            )));
        }
        self.message = if max == u32::MAX {
            format!("reconnecting ({attempt})")
        } else {
            format!("reconnecting ({attempt}/{max})")
        };
        match self.connect(out) {
            Ok(()) => {
                self.next_attempt = None;
                self.backoff = self.options.reconnect_backoff;
                self.warnings.push(format!("{}: reconnected", self.path));
                Ok(())
            }
            Err(e @ DeviceError::Device(_)) => Err(e),
            Err(e) => {
                self.close_port();
                let path = &self.path;
                self.faults.note(
                    "reconnect failed",
                    || format!("{path}: reconnect {attempt} failed: {e}"),
                    &mut self.warnings,
                );
                self.message = format!("{}: {e}", self.message);
                self.next_attempt = Some(Instant::now() + self.backoff);
                self.backoff = (self.backoff * 2).min(MAX_BACKOFF.max(self.options.reconnect_backoff));
                Ok(())
            }
        }
    }

    /// Handle a failure of the link after `out` has been filled: an error the
    /// bird reported as fatal ends the stream; anything else (timeouts, I/O
    /// errors, a closed port) leads to a reconnect.
    fn handle_failure(&mut self, e: DeviceError, out: &mut Vec<Sample>) -> Result<(), DeviceError> {
        if let DeviceError::Device(_) = e {
            return Err(e);
        }
        let path = &self.path;
        self.faults.note(
            "link lost",
            || format!("{path}: {e}; reconnecting"),
            &mut self.warnings,
        );
        self.close_port();
        self.message = "disconnected".into();
        self.next_attempt = None;
        self.backoff = self.options.reconnect_backoff;
        self.reconnect(out)
    }

    fn read_stream(&mut self, out: &mut Vec<Sample>) -> Result<(), DeviceError> {
        let deadline = Instant::now() + Duration::from_millis(60);
        while Instant::now() < deadline {
            let n = self.read_chunk()?;
            if n == 0 {
                break;
            }
            self.decode_chunk(n, out);
            if n < self.buf.len() {
                break;
            }
        }
        Ok(())
    }

    fn read_point(&mut self, out: &mut Vec<Sample>) -> Result<(), DeviceError> {
        // the bird has nothing new before its next measurement: poll at
        // most twice per measurement period
        let now = Instant::now();
        if now < self.next_poll {
            std::thread::sleep(self.next_poll - now);
        }
        self.next_poll = Instant::now() + self.measure_period / 2;
        self.send(&Command::Point)?;
        let deadline = Instant::now() + self.options.reply_timeout;
        let before = self.records_seen;
        while self.records_seen == before && Instant::now() < deadline {
            let n = self.read_chunk()?;
            if n > 0 {
                self.decode_chunk(n, out);
            }
        }
        if self.records_seen == before {
            return Err(DeviceError::Protocol(format!(
                "no record from the bird on {} within {} ms of a POINT request",
                self.path,
                self.options.reply_timeout.as_millis()
            )));
        }
        Ok(())
    }
}

impl Tracker for FobTracker {
    fn describe(&self) -> String {
        format!("Ascension Flock of Birds on {}", self.path)
    }

    fn read(&mut self) -> Result<Vec<Sample>, DeviceError> {
        if let Some(e) = self.deferred.take() {
            return Err(e);
        }
        let mut out = std::mem::take(&mut self.pending);
        match self.read_inner(&mut out) {
            Ok(()) => Ok(out),
            Err(e) if out.is_empty() => Err(e),
            Err(e) => {
                // Hand out what was received first; fail on the next call.
                self.deferred = Some(e);
                Ok(out)
            }
        }
    }

    fn take_warnings(&mut self) -> Vec<String> {
        self.faults.flush(&mut self.warnings);
        std::mem::take(&mut self.warnings)
    }

    fn status(&self) -> DeviceStatus {
        let visible = |k: usize| self.last_valid[k].is_some_and(|t| t.elapsed() < Duration::from_secs(1));
        let mut tools_visible = vec![(Tool::Receiver, visible(0))];
        if self.options.witness_address.is_some() {
            tools_visible.push((Tool::Witness, visible(1)));
        }
        DeviceStatus {
            connected: self.port.is_some(),
            rate_hz: self.recent.len() as f64,
            tools_visible,
            message: self.message.clone(),
            faults: self.faults.counts(),
        }
    }

    fn shutdown(&mut self) {
        if self.port.is_some() {
            let _ = self.send(&Command::Point);
            let _ = self.send(&Command::Sleep);
        }
        self.close_port();
    }
}

impl FobTracker {
    fn read_inner(&mut self, out: &mut Vec<Sample>) -> Result<(), DeviceError> {
        if self.port.is_none() {
            return self.reconnect(out);
        }
        let r = match self.options.mode {
            FobMode::Stream => self.read_stream(out),
            FobMode::Point => self.read_point(out),
        };
        match r {
            Ok(()) => {
                if self.options.mode == FobMode::Stream
                    && self.last_record.elapsed() >= self.options.silence_timeout
                {
                    self.warnings.push(format!(
                        "{}: no data for {} ms; stopping the stream and re-initialising",
                        self.path,
                        self.options.silence_timeout.as_millis()
                    ));
                    if let Err(e) = self.recover_soft(out) {
                        self.handle_failure(e, out)?;
                    }
                }
            }
            Err(e) => self.handle_failure(e, out)?,
        }
        let now = host_time_s();
        while self.recent.front().is_some_and(|t| now - t > 1.0) {
            self.recent.pop_front();
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn spec_options_are_applied_and_bad_ones_say_why() {
        let mut o = FobOptions::default();
        for (k, v) in [
            ("baud", "38400"),
            ("range", "72"),
            ("hemisphere", "Lower"),
            ("mode", "point"),
            ("reset", "none"),
        ] {
            o.set(k, v).unwrap();
        }
        assert_eq!(o.baud_rate, 38400);
        assert_eq!(o.range, PositionRange::Inches72);
        assert_eq!(o.hemisphere, Hemisphere::Lower);
        assert_eq!(o.mode, FobMode::Point);
        assert!(!o.rts_reset);
        assert!(o.set("baud", "12345").unwrap_err().contains("115200"));
        assert!(o.set("range", "48").is_err());
        assert!(o.set("colour", "red").unwrap_err().contains("unknown"));
    }
}
