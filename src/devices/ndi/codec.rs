//! NDI Combined API codec: command framing and reply parsing (CRC-16,
//! ERROR replies, TX and BX tracking replies). Bytes in, messages out; no I/O.
//!
//! Everything here follows `docs/protocols/ndi-combined-api.md`: commands are
//! `NAME:params` + CRC-16/ARC as four upper-case hex digits + CR; ASCII
//! replies are `payload` + CRC + CR; binary replies (BX) start with the bytes
//! `C4 A5`, carry a little-endian body length, a header CRC and a body CRC.
//! [`ReplyDecoder`] turns an arbitrary byte stream into checked frames and
//! resynchronises after garbage. The encoders exist for the device emulator
//! and for round-trip tests.

use std::fmt;

/// Carriage return, the terminator of every command and ASCII reply.
pub const CR: u8 = b'\r';
/// First two bytes of a binary reply (0xA5C4 little-endian).
pub const BINARY_START: [u8; 2] = [0xC4, 0xA5];
/// Longest ASCII reply the decoder buffers before declaring it garbage.
pub const MAX_TEXT_REPLY: usize = 16 * 1024;
/// Size of the SROM image PVWR uploads (16 chunks of 64 bytes).
pub const ROM_IMAGE_BYTES: usize = 1024;
/// Bytes per PVWR chunk.
pub const PVWR_CHUNK_BYTES: usize = 64;

/// Port status bits (TX 8 hex digits, BX uint32).
pub mod port_status {
    pub const TOOL_IN_PORT: u32 = 0x01;
    pub const INITIALIZED: u32 = 0x10;
    pub const ENABLED: u32 = 0x20;
    pub const OUT_OF_VOLUME: u32 = 0x40;
    pub const PARTIALLY_IN_VOLUME: u32 = 0x80;
}

/// Reply option: transformations, port status and frame numbers.
pub const OPTION_TRANSFORMS: u16 = 0x0001;
/// Reply option: also report tools outside the characterised volume.
pub const OPTION_OUT_OF_VOLUME: u16 = 0x0800;

/// CRC-16/ARC (poly 0x8005 reflected = 0xA001, init 0, no final XOR).
pub fn crc16(data: &[u8]) -> u16 {
    data.iter().fold(0u16, |crc, &b| crc16_update(crc, b))
}

/// Feed one byte into a running CRC-16/ARC.
pub fn crc16_update(mut crc: u16, byte: u8) -> u16 {
    crc ^= u16::from(byte);
    for _ in 0..8 {
        crc = if crc & 1 != 0 {
            (crc >> 1) ^ 0xA001
        } else {
            crc >> 1
        };
    }
    crc
}

/// `NAME:params` + CRC hex + CR.
pub fn frame_command(name: &str, params: &str) -> Vec<u8> {
    let mut out = format!("{name}:{params}").into_bytes();
    let crc = crc16(&out);
    out.extend_from_slice(format!("{crc:04X}").as_bytes());
    out.push(CR);
    out
}

/// An ASCII reply on the wire: payload + CRC hex + CR.
pub fn encode_text_reply(payload: &str) -> Vec<u8> {
    let mut out = payload.as_bytes().to_vec();
    let crc = crc16(&out);
    out.extend_from_slice(format!("{crc:04X}").as_bytes());
    out.push(CR);
    out
}

/// A binary reply on the wire: start, length, header CRC, body, body CRC.
/// Bodies longer than 65535 bytes cannot be framed and are truncated.
pub fn encode_binary_reply(body: &[u8]) -> Vec<u8> {
    let body = &body[..body.len().min(usize::from(u16::MAX))];
    let n = body.len() as u16;
    let mut out = Vec::with_capacity(body.len() + 8);
    out.extend_from_slice(&BINARY_START);
    out.extend_from_slice(&n.to_le_bytes());
    let hcrc = crc16(&out);
    out.extend_from_slice(&hcrc.to_le_bytes());
    out.extend_from_slice(body);
    out.extend_from_slice(&crc16(body).to_le_bytes());
    out
}

/// Serial speeds `COMM` can select.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Baud {
    B9600,
    B14400,
    B19200,
    B38400,
    B57600,
    B115200,
    B921600,
    B1228739,
    B230400,
}

impl Baud {
    pub const ALL: [Baud; 9] = [
        Baud::B9600,
        Baud::B14400,
        Baud::B19200,
        Baud::B38400,
        Baud::B57600,
        Baud::B115200,
        Baud::B921600,
        Baud::B1228739,
        Baud::B230400,
    ];
    /// The one-character code of the `COMM` command.
    pub fn code(self) -> char {
        match self {
            Baud::B9600 => '0',
            Baud::B14400 => '1',
            Baud::B19200 => '2',
            Baud::B38400 => '3',
            Baud::B57600 => '4',
            Baud::B115200 => '5',
            Baud::B921600 => '6',
            Baud::B1228739 => '7',
            Baud::B230400 => 'A',
        }
    }
    pub fn from_code(c: char) -> Option<Baud> {
        Baud::ALL.into_iter().find(|b| b.code() == c.to_ascii_uppercase())
    }
    /// Bits per second.
    pub fn rate(self) -> u32 {
        match self {
            Baud::B9600 => 9600,
            Baud::B14400 => 14400,
            Baud::B19200 => 19200,
            Baud::B38400 => 38400,
            Baud::B57600 => 57600,
            Baud::B115200 => 115_200,
            Baud::B921600 => 921_600,
            Baud::B1228739 => 1_228_739,
            Baud::B230400 => 230_400,
        }
    }
    pub fn from_rate(rate: u32) -> Option<Baud> {
        Baud::ALL.into_iter().find(|b| b.rate() == rate)
    }
}

/// How `PENA` enables a port handle.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum EnableMode {
    Dynamic,
    Static,
    ButtonBox,
}

impl EnableMode {
    fn code(self) -> char {
        match self {
            EnableMode::Dynamic => 'D',
            EnableMode::Static => 'S',
            EnableMode::ButtonBox => 'B',
        }
    }
}

/// `PHSR` reply filters.
pub mod phsr {
    /// All allocated handles.
    pub const ALL: u8 = 0x00;
    /// Handles that need to be freed.
    pub const TO_FREE: u8 = 0x01;
    /// Occupied handles not yet initialised.
    pub const TO_INIT: u8 = 0x02;
    /// Initialised handles not yet enabled.
    pub const TO_ENABLE: u8 = 0x03;
    /// Enabled handles.
    pub const ENABLED: u8 = 0x04;
}

/// The commands emcal sends.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Command {
    Init,
    /// Change serial parameters (always 8N1 here).
    Comm {
        baud: Baud,
        handshake: bool,
    },
    /// Port handle search with a [`phsr`] filter.
    Phsr(u8),
    /// Request a handle for a passive (wireless) tool.
    Phrq,
    /// Free a handle.
    Phf(u8),
    Pinit(u8),
    Pena(u8, EnableMode),
    /// Write 64 bytes of a tool definition at an SROM address.
    Pvwr {
        handle: u8,
        address: u16,
        data: [u8; PVWR_CHUNK_BYTES],
    },
    Tstart,
    Tstop,
    /// Text tracking reply with the given option bits.
    Tx(u16),
    /// Binary tracking reply with the given option bits.
    Bx(u16),
}

const PHRQ_WILDCARD_PASSIVE: &str = "*********1****";

impl Command {
    pub fn name(&self) -> &'static str {
        match self {
            Command::Init => "INIT",
            Command::Comm { .. } => "COMM",
            Command::Phsr(_) => "PHSR",
            Command::Phrq => "PHRQ",
            Command::Phf(_) => "PHF",
            Command::Pinit(_) => "PINIT",
            Command::Pena(..) => "PENA",
            Command::Pvwr { .. } => "PVWR",
            Command::Tstart => "TSTART",
            Command::Tstop => "TSTOP",
            Command::Tx(_) => "TX",
            Command::Bx(_) => "BX",
        }
    }

    /// The parameter characters after the `:`.
    pub fn params(&self) -> String {
        match self {
            Command::Init | Command::Tstart | Command::Tstop => String::new(),
            Command::Comm { baud, handshake } => format!("{}000{}", baud.code(), u8::from(*handshake)),
            Command::Phsr(f) => format!("{f:02X}"),
            Command::Phrq => PHRQ_WILDCARD_PASSIVE.to_string(),
            Command::Phf(h) | Command::Pinit(h) => format!("{h:02X}"),
            Command::Pena(h, m) => format!("{h:02X}{}", m.code()),
            Command::Pvwr {
                handle,
                address,
                data,
            } => {
                let mut s = format!("{handle:02X}{address:04X}");
                for b in data {
                    s.push_str(&format!("{b:02X}"));
                }
                s
            }
            Command::Tx(o) | Command::Bx(o) => format!("{o:04X}"),
        }
    }

    /// The bytes on the wire.
    pub fn encode(&self) -> Vec<u8> {
        frame_command(self.name(), &self.params())
    }

    /// Parse one command line (without its CR) as a device would: the CRC is
    /// checked when the `NAME:` form is used; the `NAME ` form has none.
    pub fn decode(line: &[u8]) -> Result<Command, CommandError> {
        let text = std::str::from_utf8(line).map_err(|_| CommandError::Invalid)?;
        if !text.is_ascii() {
            return Err(CommandError::Invalid);
        }
        let (name, params) = if let Some(colon) = text.find(':') {
            let (name, rest) = text.split_at(colon);
            let framed = &text[..text.len().saturating_sub(4)];
            if rest.len() < 5 || framed.len() <= colon {
                return Err(CommandError::BadCrc);
            }
            let crc_text = &text[text.len() - 4..];
            let crc = u16::from_str_radix(crc_text, 16).map_err(|_| CommandError::BadCrc)?;
            if crc != crc16(framed.as_bytes()) {
                return Err(CommandError::BadCrc);
            }
            (name, &framed[colon + 1..])
        } else if let Some(space) = text.find(' ') {
            (&text[..space], &text[space + 1..])
        } else {
            (text, "")
        };
        let hex2 = |s: &str| -> Result<u8, CommandError> {
            if s.len() != 2 {
                return Err(CommandError::BadParameters);
            }
            u8::from_str_radix(s, 16).map_err(|_| CommandError::BadParameters)
        };
        let option = |s: &str| -> Result<u16, CommandError> {
            if s.is_empty() {
                return Ok(OPTION_TRANSFORMS);
            }
            if s.len() != 4 {
                return Err(CommandError::BadParameters);
            }
            u16::from_str_radix(s, 16).map_err(|_| CommandError::BadParameters)
        };
        match name {
            "INIT" => Ok(Command::Init),
            "TSTART" => Ok(Command::Tstart),
            "TSTOP" => Ok(Command::Tstop),
            "COMM" => {
                let c: Vec<char> = params.chars().collect();
                if c.len() != 5 || c[1..4].iter().any(|&x| x != '0') {
                    return Err(CommandError::BadParameters);
                }
                let baud = Baud::from_code(c[0]).ok_or(CommandError::BadParameters)?;
                let handshake = match c[4] {
                    '0' => false,
                    '1' => true,
                    _ => return Err(CommandError::BadParameters),
                };
                Ok(Command::Comm { baud, handshake })
            }
            "PHSR" => Ok(Command::Phsr(if params.is_empty() { 0 } else { hex2(params)? })),
            "PHRQ" => {
                if params.len() == PHRQ_WILDCARD_PASSIVE.len() {
                    Ok(Command::Phrq)
                } else {
                    Err(CommandError::BadParameters)
                }
            }
            "PHF" => Ok(Command::Phf(hex2(params)?)),
            "PINIT" => Ok(Command::Pinit(hex2(params)?)),
            "PENA" => {
                if params.len() != 3 || !params.is_char_boundary(2) {
                    return Err(CommandError::BadParameters);
                }
                let h = hex2(&params[..2])?;
                let m = match &params[2..] {
                    "D" => EnableMode::Dynamic,
                    "S" => EnableMode::Static,
                    "B" => EnableMode::ButtonBox,
                    _ => return Err(CommandError::BadMode),
                };
                Ok(Command::Pena(h, m))
            }
            "PVWR" => {
                if params.len() != 6 + 2 * PVWR_CHUNK_BYTES || !params.is_ascii() {
                    return Err(CommandError::BadParameters);
                }
                let handle = hex2(&params[..2])?;
                let address =
                    u16::from_str_radix(&params[2..6], 16).map_err(|_| CommandError::BadParameters)?;
                let mut data = [0u8; PVWR_CHUNK_BYTES];
                for (i, d) in data.iter_mut().enumerate() {
                    *d = hex2(&params[6 + 2 * i..8 + 2 * i])?;
                }
                Ok(Command::Pvwr {
                    handle,
                    address,
                    data,
                })
            }
            "TX" => Ok(Command::Tx(option(params)?)),
            "BX" => Ok(Command::Bx(option(params)?)),
            _ => Err(CommandError::Invalid),
        }
    }
}

/// Why a device rejects a command line; maps onto its ERROR code.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum CommandError {
    Invalid,
    BadCrc,
    BadParameters,
    BadMode,
}

impl CommandError {
    /// The `ERRORxx` code a device answers with.
    pub fn error_code(self) -> u8 {
        match self {
            CommandError::Invalid => 0x01,
            CommandError::BadCrc => 0x04,
            CommandError::BadParameters => 0x07,
            CommandError::BadMode => 0x09,
        }
    }
}

/// The PVWR chunks of a `.rom` tool definition: zero-padded to 1 KiB and
/// cut into 16 chunks at addresses 0x0000, 0x0040, ... 0x03C0.
pub fn pvwr_chunks(rom: &[u8]) -> Result<Vec<(u16, [u8; PVWR_CHUNK_BYTES])>, ReplyError> {
    if rom.len() > ROM_IMAGE_BYTES {
        return Err(ReplyError(format!(
            "tool definition is {} bytes; at most {ROM_IMAGE_BYTES} fit in the SROM",
            rom.len()
        )));
    }
    let mut image = rom.to_vec();
    image.resize(ROM_IMAGE_BYTES, 0);
    Ok(image
        .chunks(PVWR_CHUNK_BYTES)
        .enumerate()
        .map(|(i, c)| {
            let mut chunk = [0u8; PVWR_CHUNK_BYTES];
            chunk.copy_from_slice(c);
            ((i * PVWR_CHUNK_BYTES) as u16, chunk)
        })
        .collect())
}

/// The meaning of a device `ERRORxx` code (protocol notes, "Error codes").
pub fn error_message(code: u8) -> &'static str {
    match code {
        0x01 => "invalid command",
        0x02 => "command too long",
        0x03 => "command too short",
        0x04 => "invalid CRC calculated for command",
        0x05 => "time-out on command execution",
        0x06 => "unable to set up new communication parameters",
        0x07 => "incorrect number of parameters",
        0x08 => "invalid port handle",
        0x09 => "invalid tracking priority / mode",
        0x0A => "invalid LED",
        0x0B => "invalid LED state",
        0x0C => "command invalid in the current mode",
        0x0D => "no tool assigned to the port handle",
        0x0E => "port handle not initialized",
        0x0F => "port handle not enabled",
        0x10 => "system not initialized",
        0x11 => "unable to stop tracking",
        0x12 => "unable to start tracking",
        0x13 => "unable to initialize tool-in-port",
        0x14 => "invalid position sensor / field generator characterization parameters",
        0x15 => "unable to initialize the measurement system",
        0x16 => "unable to start diagnostic mode",
        0x17 => "unable to stop diagnostic mode",
        0x19 => "unable to read firmware version",
        0x1A => "internal system error",
        0x1C => "unable to set marker firing signature",
        0x1E => "unable to read SROM",
        0x1F => "unable to write SROM",
        0x21 => "unable to perform tool current test",
        0x22 => "enabled tools not supported by selected volume",
        0x23 => "command parameter out of range",
        0x24 => "unable to select volume",
        0x25 => "unable to determine supported features",
        0x28 => "too many tools enabled / tool type not supported",
        0x2A => "heap full",
        0x2B => "port handle not allocated",
        0x2C => "port handle has become unoccupied",
        0x2D => "all port handles allocated",
        0x2E => "incompatible firmware versions",
        0x2F => "invalid port description",
        0x30 => "requested port already assigned a handle",
        0x32 => "invalid operation for this device",
        0x33 => "feature not available",
        0x34 => "user parameter does not exist",
        0x35 => "invalid value type for user parameter",
        0x36 => "user parameter value out of range",
        0x37 => "user parameter index out of range",
        0x38 => "invalid user parameter size",
        0x39 => "permission denied",
        0x3B => "file not found",
        0x3C => "error writing file",
        0x3D => "error reading file",
        0x40 => "tool definition file error (CRC failed or bad format)",
        0x41 => "tool characteristics not supported",
        0x42 => "device not present",
        0xF1 => "too much environmental infrared",
        0xF4 => "unable to erase flash EEPROM",
        0xF5 => "unable to write flash EEPROM",
        0xF6 => "unable to read flash EEPROM",
        _ => "unknown error code",
    }
}

/// A malformed reply (its CRC was fine but the content is not what the
/// command returns).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ReplyError(pub String);

impl fmt::Display for ReplyError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(&self.0)
    }
}

impl std::error::Error for ReplyError {}

/// What an ASCII action reply says.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum TextStatus {
    Okay,
    Reset,
    /// `ERRORxx`.
    Error(u8),
    /// Anything else (data replies, PENA warnings).
    Other(String),
}

/// Classify an ASCII reply payload.
pub fn text_status(payload: &str) -> TextStatus {
    if payload == "OKAY" {
        TextStatus::Okay
    } else if payload == "RESET" {
        TextStatus::Reset
    } else if let Some(code) = parse_error(payload) {
        TextStatus::Error(code)
    } else {
        TextStatus::Other(payload.to_string())
    }
}

/// The code of an `ERRORxx` payload.
pub fn parse_error(payload: &str) -> Option<u8> {
    let rest = payload.strip_prefix("ERROR")?;
    if rest.len() != 2 {
        return None;
    }
    u8::from_str_radix(rest, 16).ok()
}

/// "ERROR0D: no tool assigned to the port handle".
pub fn describe_error(code: u8) -> String {
    format!("ERROR{code:02X}: {}", error_message(code))
}

fn hex_field(s: &str, at: usize, width: usize, what: &str) -> Result<u32, ReplyError> {
    let field = s
        .get(at..at + width)
        .ok_or_else(|| ReplyError(format!("{what}: reply too short")))?;
    if !field.bytes().all(|b| b.is_ascii_hexdigit()) {
        return Err(ReplyError(format!("{what}: {field:?} is not hex")));
    }
    u32::from_str_radix(field, 16).map_err(|_| ReplyError(format!("{what}: {field:?} is not hex")))
}

/// `PHSR` reply: (handle, status bits) pairs.
pub fn parse_phsr(payload: &str) -> Result<Vec<(u8, u16)>, ReplyError> {
    let n = hex_field(payload, 0, 2, "PHSR handle count")? as usize;
    let mut out = Vec::with_capacity(n);
    for i in 0..n {
        let h = hex_field(payload, 2 + 5 * i, 2, "PHSR handle")? as u8;
        let s = hex_field(payload, 4 + 5 * i, 3, "PHSR status")? as u16;
        out.push((h, s));
    }
    Ok(out)
}

/// Build a `PHSR` reply payload.
pub fn encode_phsr(handles: &[(u8, u16)]) -> String {
    let mut s = format!("{:02X}", handles.len().min(255));
    for (h, st) in handles.iter().take(255) {
        s.push_str(&format!("{h:02X}{:03X}", st & 0xFFF));
    }
    s
}

/// `PHRQ` reply: the new handle.
pub fn parse_phrq(payload: &str) -> Result<u8, ReplyError> {
    if payload.len() != 2 {
        return Err(ReplyError(format!(
            "PHRQ reply {payload:?} is not a 2-digit handle"
        )));
    }
    Ok(hex_field(payload, 0, 2, "PHRQ handle")? as u8)
}

/// One tool transform as the device reports it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Transform {
    /// Scalar-first quaternion (not necessarily exactly unit length).
    pub q_wxyz: [f64; 4],
    pub translation_mm: [f64; 3],
    /// The device's RMS fit error estimate.
    pub error: f64,
}

/// What a handle record says about its tool.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum HandleState {
    Valid(Transform),
    Missing,
    Disabled,
}

/// One handle of a tracking reply.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct HandleRecord {
    pub handle: u8,
    pub state: HandleState,
    /// Port status bits ([`port_status`]); 0 for disabled handles.
    pub port_status: u32,
    /// Frame number; `None` for disabled handles.
    pub frame: Option<u32>,
}

impl HandleRecord {
    /// The transform if the tool is visible and inside the volume.
    pub fn usable_transform(&self) -> Option<&Transform> {
        match &self.state {
            HandleState::Valid(t) if self.port_status & port_status::OUT_OF_VOLUME == 0 => Some(t),
            _ => None,
        }
    }
}

/// A whole TX or BX reply (option 0x0001, optionally with 0x0800).
#[derive(Debug, Clone, PartialEq)]
pub struct TrackingReply {
    pub handles: Vec<HandleRecord>,
    pub system_status: u16,
}

/// Parse an option-0x0001 TX payload (the CRC has already been checked).
/// Unknown trailing characters of a handle record are skipped up to its LF.
pub fn parse_tx(payload: &str) -> Result<TrackingReply, ReplyError> {
    if !payload.is_ascii() {
        return Err(ReplyError("TX reply is not ASCII".into()));
    }
    let n = hex_field(payload, 0, 2, "TX handle count")? as usize;
    let mut rest = &payload[2..];
    let mut handles = Vec::with_capacity(n.min(64));
    for _ in 0..n {
        let (record, tail) = match rest.find('\n') {
            Some(lf) => (&rest[..lf], &rest[lf + 1..]),
            None => return Err(ReplyError("TX reply: handle record without LF".into())),
        };
        rest = tail;
        let handle = hex_field(record, 0, 2, "TX handle")? as u8;
        let body = &record[2..];
        if body.starts_with("UNOCCUPIED") {
            continue;
        }
        let rec = if body.starts_with("DISABLED") {
            HandleRecord {
                handle,
                state: HandleState::Disabled,
                port_status: 0,
                frame: None,
            }
        } else if let Some(tail) = body.strip_prefix("MISSING") {
            HandleRecord {
                handle,
                state: HandleState::Missing,
                port_status: hex_field(tail, 0, 8, "TX port status")?,
                frame: Some(hex_field(tail, 8, 8, "TX frame number")?),
            }
        } else {
            let t = parse_tx_transform(body)?;
            HandleRecord {
                handle,
                state: HandleState::Valid(t),
                port_status: hex_field(body, 51, 8, "TX port status")?,
                frame: Some(hex_field(body, 59, 8, "TX frame number")?),
            }
        };
        handles.push(rec);
    }
    let status = rest.trim_end_matches('\n');
    if status.len() < 4 {
        return Err(ReplyError("TX reply: system status missing".into()));
    }
    let system_status = hex_field(status, 0, 4, "TX system status")? as u16;
    Ok(TrackingReply {
        handles,
        system_status,
    })
}

fn signed_field(s: &str, at: usize, width: usize, scale: f64, what: &str) -> Result<f64, ReplyError> {
    let field = s
        .get(at..at + width)
        .ok_or_else(|| ReplyError(format!("{what}: reply too short")))?;
    let (sign, digits) = field.split_at(1);
    let sign = match sign {
        "+" => 1.0,
        "-" => -1.0,
        _ => return Err(ReplyError(format!("{what}: {field:?} has no sign"))),
    };
    if !digits.bytes().all(|b| b.is_ascii_digit()) {
        return Err(ReplyError(format!("{what}: {field:?} is not a number")));
    }
    let v: u64 = digits
        .parse()
        .map_err(|_| ReplyError(format!("{what}: {field:?} is not a number")))?;
    Ok(sign * v as f64 * scale)
}

fn parse_tx_transform(s: &str) -> Result<Transform, ReplyError> {
    let q = |i: usize| signed_field(s, 6 * i, 6, 1e-4, "TX quaternion");
    let t = |i: usize| signed_field(s, 24 + 7 * i, 7, 1e-2, "TX translation");
    Ok(Transform {
        q_wxyz: [q(0)?, q(1)?, q(2)?, q(3)?],
        translation_mm: [t(0)?, t(1)?, t(2)?],
        error: signed_field(s, 45, 6, 1e-4, "TX error")?,
    })
}

fn signed_text(v: f64, scale: f64, digits: usize) -> String {
    let max = 10f64.powi(digits as i32) - 1.0;
    let n = (v / scale).round().clamp(-max, max);
    let n = if n.is_finite() { n as i64 } else { 0 };
    let sign = if n < 0 { '-' } else { '+' };
    format!("{sign}{:0width$}", n.unsigned_abs(), width = digits)
}

/// The option-0x0001 TX payload for `reply` (values rounded to the TX
/// resolution: 1e-4 for quaternions and error, 0.01 mm for translation).
pub fn encode_tx_payload(reply: &TrackingReply) -> String {
    let mut s = format!("{:02X}", reply.handles.len().min(255));
    for r in reply.handles.iter().take(255) {
        s.push_str(&format!("{:02X}", r.handle));
        match &r.state {
            HandleState::Disabled => s.push_str("DISABLED"),
            HandleState::Missing => {
                s.push_str("MISSING");
                s.push_str(&format!("{:08X}{:08X}", r.port_status, r.frame.unwrap_or(0)));
            }
            HandleState::Valid(t) => {
                for q in t.q_wxyz {
                    s.push_str(&signed_text(q, 1e-4, 5));
                }
                for x in t.translation_mm {
                    s.push_str(&signed_text(x, 1e-2, 6));
                }
                s.push_str(&signed_text(t.error, 1e-4, 5));
                s.push_str(&format!("{:08X}{:08X}", r.port_status, r.frame.unwrap_or(0)));
            }
        }
        s.push('\n');
    }
    s.push_str(&format!("{:04X}", reply.system_status));
    s
}

/// Parse an option-0x0001 BX body (both CRCs already checked).
pub fn parse_bx(body: &[u8]) -> Result<TrackingReply, ReplyError> {
    let mut c = Cursor { data: body, at: 0 };
    let n = c.u8("BX handle count")?;
    let mut handles = Vec::with_capacity(usize::from(n));
    for _ in 0..n {
        let handle = c.u8("BX handle")?;
        let status = c.u8("BX handle status")?;
        let rec = match status {
            0x01 => {
                let mut f = [0f64; 8];
                for v in f.iter_mut() {
                    *v = f64::from(c.f32("BX transform")?);
                }
                let t = Transform {
                    q_wxyz: [f[0], f[1], f[2], f[3]],
                    translation_mm: [f[4], f[5], f[6]],
                    error: f[7],
                };
                HandleRecord {
                    handle,
                    state: HandleState::Valid(t),
                    port_status: c.u32("BX port status")?,
                    frame: Some(c.u32("BX frame number")?),
                }
            }
            0x02 => HandleRecord {
                handle,
                state: HandleState::Missing,
                port_status: c.u32("BX port status")?,
                frame: Some(c.u32("BX frame number")?),
            },
            0x04 => HandleRecord {
                handle,
                state: HandleState::Disabled,
                port_status: 0,
                frame: None,
            },
            other => {
                return Err(ReplyError(format!(
                    "BX handle {handle:02X}: unknown handle status 0x{other:02X}"
                )));
            }
        };
        handles.push(rec);
    }
    let system_status = c.u16("BX system status")?;
    Ok(TrackingReply {
        handles,
        system_status,
    })
}

/// The option-0x0001 BX body for `reply` (values as f32).
pub fn encode_bx_body(reply: &TrackingReply) -> Vec<u8> {
    let mut b = vec![reply.handles.len().min(255) as u8];
    for r in reply.handles.iter().take(255) {
        b.push(r.handle);
        match &r.state {
            HandleState::Valid(t) => {
                b.push(0x01);
                for v in t
                    .q_wxyz
                    .iter()
                    .chain(t.translation_mm.iter())
                    .chain([t.error].iter())
                {
                    b.extend_from_slice(&(*v as f32).to_le_bytes());
                }
                b.extend_from_slice(&r.port_status.to_le_bytes());
                b.extend_from_slice(&r.frame.unwrap_or(0).to_le_bytes());
            }
            HandleState::Missing => {
                b.push(0x02);
                b.extend_from_slice(&r.port_status.to_le_bytes());
                b.extend_from_slice(&r.frame.unwrap_or(0).to_le_bytes());
            }
            HandleState::Disabled => b.push(0x04),
        }
    }
    b.extend_from_slice(&reply.system_status.to_le_bytes());
    b
}

struct Cursor<'a> {
    data: &'a [u8],
    at: usize,
}

impl Cursor<'_> {
    fn take<const N: usize>(&mut self, what: &str) -> Result<[u8; N], ReplyError> {
        let s = self
            .data
            .get(self.at..self.at + N)
            .ok_or_else(|| ReplyError(format!("{what}: reply too short")))?;
        self.at += N;
        let mut out = [0u8; N];
        out.copy_from_slice(s);
        Ok(out)
    }
    fn u8(&mut self, what: &str) -> Result<u8, ReplyError> {
        Ok(self.take::<1>(what)?[0])
    }
    fn u16(&mut self, what: &str) -> Result<u16, ReplyError> {
        Ok(u16::from_le_bytes(self.take(what)?))
    }
    fn u32(&mut self, what: &str) -> Result<u32, ReplyError> {
        Ok(u32::from_le_bytes(self.take(what)?))
    }
    fn f32(&mut self, what: &str) -> Result<f32, ReplyError> {
        Ok(f32::from_le_bytes(self.take(what)?))
    }
}

/// A complete, CRC-checked reply.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Frame {
    /// ASCII payload without CRC and CR.
    Text(String),
    /// Binary body without header and CRCs.
    Binary(Vec<u8>),
}

/// Something the decoder had to throw away.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum DecodeError {
    /// An ASCII line whose CRC did not match (or had no CRC).
    TextCrc { line_len: usize },
    /// A binary reply whose body CRC did not match.
    BinaryCrc { body_len: usize },
    /// A binary reply start (`A5 C4`) whose header CRC did not match: the
    /// length cannot be trusted, so the reply is lost; its start is skipped
    /// and the rest comes out as garbage.
    BinaryHeaderCrc,
    /// Bytes that start no reply (skipped to resynchronise).
    Garbage { skipped: usize },
}

impl fmt::Display for DecodeError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            DecodeError::TextCrc { line_len } => {
                write!(f, "bad CRC on a {line_len}-byte text reply (dropped)")
            }
            DecodeError::BinaryCrc { body_len } => {
                write!(f, "bad body CRC on a {body_len}-byte binary reply (dropped)")
            }
            DecodeError::BinaryHeaderCrc => {
                write!(
                    f,
                    "bad header CRC on a binary reply (reply lost, resynchronising)"
                )
            }
            DecodeError::Garbage { skipped } => write!(f, "skipped {skipped} byte(s) of garbage"),
        }
    }
}

impl std::error::Error for DecodeError {}

/// Streaming reply decoder: feed byte chunks of any size, take complete
/// replies out. Never panics and never buffers more than one reply plus
/// [`MAX_TEXT_REPLY`].
#[derive(Debug, Default, Clone)]
pub struct ReplyDecoder {
    buf: Vec<u8>,
}

fn is_text_byte(b: u8) -> bool {
    (0x20..=0x7E).contains(&b) || b == b'\n'
}

impl ReplyDecoder {
    pub fn new() -> Self {
        Self::default()
    }
    pub fn feed(&mut self, bytes: &[u8]) {
        self.buf.extend_from_slice(bytes);
    }
    /// Bytes waiting for the rest of their reply.
    pub fn buffered(&self) -> usize {
        self.buf.len()
    }
    /// Forget everything buffered.
    pub fn clear(&mut self) {
        self.buf.clear();
    }

    fn consume(&mut self, n: usize) {
        self.buf.drain(..n.min(self.buf.len()));
    }

    /// Skip `n` bytes of garbage and every following byte that cannot start
    /// a reply (neither text nor the binary start byte), as one burst.
    fn skip_garbage(&mut self, n: usize) -> Option<Result<Frame, DecodeError>> {
        let n = n.min(self.buf.len());
        let more = self.buf[n..]
            .iter()
            .take_while(|&&b| !is_text_byte(b) && b != BINARY_START[0] && b != CR)
            .count();
        self.consume(n + more);
        Some(Err(DecodeError::Garbage { skipped: n + more }))
    }

    /// The next complete reply or the next thing that was dropped;
    /// `None` when more bytes are needed.
    pub fn next_frame(&mut self) -> Option<Result<Frame, DecodeError>> {
        let first = *self.buf.first()?;
        if first == BINARY_START[0] {
            let second = *self.buf.get(1)?;
            if second == BINARY_START[1] {
                return self.next_binary();
            }
            return self.skip_garbage(1);
        }
        // ASCII: up to CR, stopping early at a byte no text reply contains.
        let stop = self.buf.iter().position(|&b| b == CR || !is_text_byte(b));
        match stop {
            None => {
                if self.buf.len() > MAX_TEXT_REPLY {
                    let n = self.buf.len();
                    self.clear();
                    return Some(Err(DecodeError::Garbage { skipped: n }));
                }
                None
            }
            // a lone CR starts no reply
            Some(0) if self.buf.first() == Some(&CR) => self.skip_garbage(1),
            Some(pos) if self.buf.get(pos) == Some(&CR) => {
                let line: Vec<u8> = self.buf[..pos].to_vec();
                self.consume(pos + 1);
                Some(check_text_line(&line))
            }
            Some(pos) => self.skip_garbage(pos.max(1)),
        }
    }

    fn next_binary(&mut self) -> Option<Result<Frame, DecodeError>> {
        if self.buf.len() < 6 {
            return None;
        }
        let n = usize::from(u16::from_le_bytes([self.buf[2], self.buf[3]]));
        let hcrc = u16::from_le_bytes([self.buf[4], self.buf[5]]);
        if hcrc != crc16(&self.buf[..4]) {
            // The length cannot be trusted: skip the start and resynchronise
            // on whatever follows (the rest of this reply is garbage).
            self.consume(2);
            return Some(Err(DecodeError::BinaryHeaderCrc));
        }
        if self.buf.len() < n + 8 {
            return None;
        }
        let body = self.buf[6..6 + n].to_vec();
        let bcrc = u16::from_le_bytes([self.buf[6 + n], self.buf[7 + n]]);
        self.consume(n + 8);
        if bcrc != crc16(&body) {
            return Some(Err(DecodeError::BinaryCrc { body_len: n }));
        }
        Some(Ok(Frame::Binary(body)))
    }
}

fn check_text_line(line: &[u8]) -> Result<Frame, DecodeError> {
    let bad = DecodeError::TextCrc { line_len: line.len() };
    if line.len() < 4 {
        return Err(bad);
    }
    let (payload, crc_hex) = line.split_at(line.len() - 4);
    let crc_text = std::str::from_utf8(crc_hex).map_err(|_| bad.clone())?;
    if !crc_text.bytes().all(|b| b.is_ascii_hexdigit()) {
        return Err(bad);
    }
    let crc = u16::from_str_radix(crc_text, 16).map_err(|_| bad.clone())?;
    if crc != crc16(payload) {
        return Err(bad);
    }
    // All bytes are printable ASCII or LF, so this is valid UTF-8.
    let text = String::from_utf8(payload.to_vec()).map_err(|_| bad)?;
    Ok(Frame::Text(text))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn crc_check_value_and_literal_commands() {
        assert_eq!(crc16(b"123456789"), 0xBB3D);
        assert_eq!(Command::Init.encode(), b"INIT:E3A5\r");
        assert_eq!(encode_text_reply("OKAY"), b"OKAYA896\r");
        assert_eq!(encode_text_reply("RESET"), b"RESETBE6F\r");
    }
}
