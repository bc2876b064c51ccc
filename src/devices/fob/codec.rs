//! Flock of Birds codec: commands and phasing-bit framed data records
//! (POSITION/QUATERNION), 14-bit unpacking and scaling. Bytes in, records out; no I/O.
//!
//! Byte-level facts are from `docs/protocols/ascension-fob.md`:
//! - every command is one byte, optionally followed by data bytes; parameter
//!   words are plain 16-bit little-endian;
//! - a data record is a sequence of 16-bit words, each sent as two bytes
//!   (LS first). Only the very first byte of a record has bit 7 set (the
//!   phasing bit); the word is `(((MS & 0x7F) << 7) | (LS & 0x7F)) << 2`
//!   read as a signed 16-bit value (14 significant bits);
//! - POSITION/QUATERNION (`]`) is 7 words: X, Y, Z, q0 (scalar), q1, q2, q3,
//!   plus one button byte in button mode and one FBB address byte in group mode;
//! - position = word x full scale / 32768 (36 in = 914.4 mm standard range,
//!   72 in with POSITION SCALING = 1, 144 in with an extended range transmitter);
//!   quaternion components = word / 32768.
//!
//! Frame conventions (to be verified on hardware, protocol notes "Conventions"): the
//! position is that of the receiver in the transmitter frame. The Bird's
//! rotation outputs appear to describe the transmitter -> sensor
//! direction-cosine rotation, i.e. the *inverse* of receiver-in-transmitter;
//! [`RotationConvention`] makes this a setting, defaulting to that reading.
//! Handedness of the transmitter frame (Vrui negates X) is not corrected
//! here: check it with a hardware test.

use crate::core::pose::{Pose, PoseError, pose_from_parts, pose_to_parts};

/// Full scale of a 14-bit word: `w / 32768` spans [-1, 1).
pub const WORD_SCALE: f64 = 32768.0;

/// Command bytes (protocol notes, "Commands").
pub mod cmd {
    pub const POINT: u8 = b'B';
    pub const STREAM: u8 = b'@';
    pub const RUN: u8 = b'F';
    pub const SLEEP: u8 = b'G';
    pub const HEMISPHERE: u8 = b'L';
    pub const EXAMINE: u8 = b'O';
    pub const CHANGE: u8 = b'P';
    pub const FBB_RESET: u8 = b'/';
    /// `0xF0 + a`: the next command goes to bird `a` (1..=15).
    pub const TO_FBB_BASE: u8 = 0xF0;
}

/// EXAMINE / CHANGE VALUE parameter numbers used by emcal (protocol notes, "Commands").
pub mod param {
    pub const BIRD_STATUS: u8 = 0;
    pub const SOFTWARE_REVISION: u8 = 1;
    pub const CRYSTAL_SPEED: u8 = 2;
    pub const POSITION_SCALING: u8 = 3;
    pub const MEASUREMENT_RATE_COUNT: u8 = 6;
    pub const ERROR_CODE: u8 = 10;
    pub const SYSTEM_MODEL: u8 = 15;
    pub const EXPANDED_ERROR_CODE: u8 = 16;
    pub const HEMISPHERE: u8 = 22;
    pub const GROUP_MODE: u8 = 35;
    pub const FLOCK_SYSTEM_STATUS: u8 = 36;
    pub const FBB_AUTO_CONFIG: u8 = 50;
}

/// Length in bytes of the reply to EXAMINE VALUE of `parameter`, which is also
/// the length of the data CHANGE VALUE takes, except for FBB AUTO-CONFIG
/// (50: change 1 byte, examine 5). `None` for parameters emcal does not know.
pub fn parameter_len(parameter: u8) -> Option<(usize, usize)> {
    let n = match parameter {
        0..=4 | 6 | 7 | 16 | 22 | 25..=27 | 32 => 2,
        8..=11 | 14 | 17..=21 | 35 => 1,
        5 | 12 | 13 | 36 => 14,
        15 => 10,
        23 | 24 => 6,
        50 => return Some((5, 1)),
        _ => return None,
    };
    Some((n, n))
}

/// Data record formats (format command byte, number of words).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum RecordFormat {
    Position,
    Angles,
    Matrix,
    PositionAngles,
    PositionMatrix,
    Quaternion,
    PositionQuaternion,
}

impl RecordFormat {
    pub const ALL: [RecordFormat; 7] = [
        RecordFormat::Position,
        RecordFormat::Angles,
        RecordFormat::Matrix,
        RecordFormat::PositionAngles,
        RecordFormat::PositionMatrix,
        RecordFormat::Quaternion,
        RecordFormat::PositionQuaternion,
    ];
    /// The command byte that selects this format.
    pub fn command(self) -> u8 {
        match self {
            RecordFormat::Position => b'V',
            RecordFormat::Angles => b'W',
            RecordFormat::Matrix => b'X',
            RecordFormat::PositionAngles => b'Y',
            RecordFormat::PositionMatrix => b'Z',
            RecordFormat::Quaternion => b'\\',
            RecordFormat::PositionQuaternion => b']',
        }
    }
    pub fn from_command(byte: u8) -> Option<Self> {
        Self::ALL.into_iter().find(|f| f.command() == byte)
    }
    /// Number of 16-bit words in a record.
    pub fn words(self) -> usize {
        match self {
            RecordFormat::Position | RecordFormat::Angles => 3,
            RecordFormat::Matrix => 9,
            RecordFormat::PositionAngles => 6,
            RecordFormat::PositionMatrix => 12,
            RecordFormat::Quaternion => 4,
            RecordFormat::PositionQuaternion => 7,
        }
    }
}

/// Shape of a POSITION/QUATERNION record on the wire.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct RecordLayout {
    /// BUTTON MODE = 1: one button byte after the words.
    pub button: bool,
    /// GROUP MODE = 1: one FBB address byte at the end.
    pub group: bool,
}

impl RecordLayout {
    /// Bytes per POSITION/QUATERNION record: 14, +1 button, +1 group address.
    pub fn record_len(self) -> usize {
        2 * RecordFormat::PositionQuaternion.words() + usize::from(self.button) + usize::from(self.group)
    }
}

/// Position full scale (protocol notes, "Data records").
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum PositionRange {
    /// Standard range, POSITION SCALING = 0: +-36 in.
    #[default]
    Inches36,
    /// POSITION SCALING = 1: +-72 in.
    Inches72,
    /// Extended Range Transmitter: +-144 in.
    Inches144,
}

impl PositionRange {
    /// Millimetres represented by a word of 32768.
    pub fn full_scale_mm(self) -> f64 {
        match self {
            PositionRange::Inches36 => 914.4,
            PositionRange::Inches72 => 1828.8,
            PositionRange::Inches144 => 3657.6,
        }
    }
    /// The POSITION SCALING parameter value, where the range is set that way.
    pub fn scaling_parameter(self) -> Option<u16> {
        match self {
            PositionRange::Inches36 => Some(0),
            PositionRange::Inches72 => Some(1),
            PositionRange::Inches144 => None,
        }
    }
    /// Millimetres per least significant (14-bit) step.
    pub fn resolution_mm(self) -> f64 {
        4.0 * self.full_scale_mm() / WORD_SCALE
    }
}

/// Hemisphere of operation (`L` command, protocol notes, "Commands").
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Hemisphere {
    /// +X
    #[default]
    Forward,
    /// -X
    Aft,
    /// -Z
    Upper,
    /// +Z
    Lower,
    /// -Y
    Left,
    /// +Y
    Right,
}

impl Hemisphere {
    pub const ALL: [Hemisphere; 6] = [
        Hemisphere::Forward,
        Hemisphere::Aft,
        Hemisphere::Upper,
        Hemisphere::Lower,
        Hemisphere::Left,
        Hemisphere::Right,
    ];
    /// The two data bytes (axis, sign).
    pub fn bytes(self) -> [u8; 2] {
        match self {
            Hemisphere::Forward => [0x00, 0x00],
            Hemisphere::Aft => [0x00, 0x01],
            Hemisphere::Upper => [0x0C, 0x01],
            Hemisphere::Lower => [0x0C, 0x00],
            Hemisphere::Left => [0x06, 0x01],
            Hemisphere::Right => [0x06, 0x00],
        }
    }
    pub fn from_bytes(b: [u8; 2]) -> Option<Self> {
        Self::ALL.into_iter().find(|h| h.bytes() == b)
    }
    /// Parse a user-facing name (`forward`, `aft`, `upper`, `lower`, `left`, `right`).
    pub fn parse(s: &str) -> Option<Self> {
        match s.trim().to_ascii_lowercase().as_str() {
            "forward" | "front" | "+x" => Some(Hemisphere::Forward),
            "aft" | "back" | "-x" => Some(Hemisphere::Aft),
            "upper" | "top" | "-z" => Some(Hemisphere::Upper),
            "lower" | "bottom" | "+z" => Some(Hemisphere::Lower),
            "left" | "-y" => Some(Hemisphere::Left),
            "right" | "+y" => Some(Hemisphere::Right),
            _ => None,
        }
    }
}

/// How the Bird's quaternion relates to emcal's receiver-in-transmitter pose.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum RotationConvention {
    /// The quaternion is the transmitter -> sensor rotation (the inverse of
    /// receiver-in-transmitter), as PLUS and IGSTK treat the Bird's rotation
    /// outputs. Default; verify on hardware (protocol notes, "Conventions").
    #[default]
    TransmitterToSensor,
    /// The quaternion already is receiver-in-transmitter.
    SensorToTransmitter,
}

/// A host -> bird command.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Command {
    /// `B`: request one record; also ends stream mode.
    Point,
    /// `@`: start streaming records.
    Stream,
    /// Select the record format (`V` .. `]`).
    Format(RecordFormat),
    /// `O n`: examine parameter `n`.
    Examine(u8),
    /// `P n data..`: change parameter `n`.
    Change { parameter: u8, data: Vec<u8> },
    /// `F`: run (wake up, start the transmitter).
    Run,
    /// `G`: sleep (stop the transmitter).
    Sleep,
    /// `L axis sign`.
    Hemisphere(Hemisphere),
    /// `/`: reset the other birds on the FBB.
    FbbReset,
    /// `0xF0 + a`: next command goes to FBB address `a` (1..=15).
    ToFbb(u8),
}

/// Why command bytes could not be encoded or decoded.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum CommandError {
    #[error("unknown command byte 0x{0:02X}")]
    UnknownCommand(u8),
    #[error("unknown parameter number {0}")]
    UnknownParameter(u8),
    #[error("CHANGE VALUE of parameter {parameter} needs {expected} data bytes, got {got}")]
    WrongDataLength {
        parameter: u8,
        expected: usize,
        got: usize,
    },
    #[error("unknown hemisphere bytes {0:02X} {1:02X}")]
    UnknownHemisphere(u8, u8),
    #[error("FBB address {0} is outside 1..=15")]
    BadAddress(u8),
}

impl Command {
    /// The bytes to send.
    pub fn encode(&self) -> Result<Vec<u8>, CommandError> {
        Ok(match self {
            Command::Point => vec![cmd::POINT],
            Command::Stream => vec![cmd::STREAM],
            Command::Format(f) => vec![f.command()],
            Command::Examine(p) => {
                parameter_len(*p).ok_or(CommandError::UnknownParameter(*p))?;
                vec![cmd::EXAMINE, *p]
            }
            Command::Change { parameter, data } => {
                let (_, n) = parameter_len(*parameter).ok_or(CommandError::UnknownParameter(*parameter))?;
                if data.len() != n {
                    return Err(CommandError::WrongDataLength {
                        parameter: *parameter,
                        expected: n,
                        got: data.len(),
                    });
                }
                let mut v = vec![cmd::CHANGE, *parameter];
                v.extend_from_slice(data);
                v
            }
            Command::Run => vec![cmd::RUN],
            Command::Sleep => vec![cmd::SLEEP],
            Command::Hemisphere(h) => {
                let [a, s] = h.bytes();
                vec![cmd::HEMISPHERE, a, s]
            }
            Command::FbbReset => vec![cmd::FBB_RESET],
            Command::ToFbb(a) => {
                if !(1..=15).contains(a) {
                    return Err(CommandError::BadAddress(*a));
                }
                vec![cmd::TO_FBB_BASE + a]
            }
        })
    }

    /// CHANGE VALUE with a 16-bit parameter word (LSB first).
    pub fn change_word(parameter: u8, value: u16) -> Command {
        Command::Change {
            parameter,
            data: value.to_le_bytes().to_vec(),
        }
    }
}

/// Incremental command parser, for the emulator (bird side). Feed it bytes
/// in arbitrary chunks; it yields whole commands or errors for bad bytes.
#[derive(Debug, Default)]
pub struct CommandDecoder {
    pending: Vec<u8>,
}

impl CommandDecoder {
    pub fn new() -> Self {
        Self::default()
    }

    /// Feed bytes; complete commands (or errors, one per bad byte) come out.
    pub fn push(&mut self, bytes: &[u8]) -> Vec<Result<Command, CommandError>> {
        self.pending.extend_from_slice(bytes);
        let mut out = Vec::new();
        loop {
            match parse_command(&self.pending) {
                Parsed::NeedMore => break,
                Parsed::Done(c, used) => {
                    out.push(c);
                    self.pending.drain(..used.min(self.pending.len()));
                }
            }
        }
        out
    }
}

enum Parsed {
    NeedMore,
    Done(Result<Command, CommandError>, usize),
}

fn parse_command(b: &[u8]) -> Parsed {
    let Some(&first) = b.first() else {
        return Parsed::NeedMore;
    };
    let simple = |c| Parsed::Done(Ok(c), 1);
    match first {
        cmd::POINT => simple(Command::Point),
        cmd::STREAM => simple(Command::Stream),
        cmd::RUN => simple(Command::Run),
        cmd::SLEEP => simple(Command::Sleep),
        cmd::FBB_RESET => simple(Command::FbbReset),
        0xF1..=0xFF => simple(Command::ToFbb(first - cmd::TO_FBB_BASE)),
        cmd::HEMISPHERE => match b.get(1..3) {
            None => Parsed::NeedMore,
            Some(&[a, s]) => match Hemisphere::from_bytes([a, s]) {
                Some(h) => Parsed::Done(Ok(Command::Hemisphere(h)), 3),
                None => Parsed::Done(Err(CommandError::UnknownHemisphere(a, s)), 3),
            },
            Some(_) => Parsed::NeedMore,
        },
        cmd::EXAMINE => match b.get(1) {
            None => Parsed::NeedMore,
            Some(&p) => match parameter_len(p) {
                Some(_) => Parsed::Done(Ok(Command::Examine(p)), 2),
                None => Parsed::Done(Err(CommandError::UnknownParameter(p)), 2),
            },
        },
        cmd::CHANGE => match b.get(1) {
            None => Parsed::NeedMore,
            Some(&p) => match parameter_len(p) {
                // Unknown length: we cannot know where the data ends; drop
                // just the two bytes and let the rest be parsed as commands.
                None => Parsed::Done(Err(CommandError::UnknownParameter(p)), 2),
                Some((_, n)) => match b.get(2..2 + n) {
                    None => Parsed::NeedMore,
                    Some(data) => Parsed::Done(
                        Ok(Command::Change {
                            parameter: p,
                            data: data.to_vec(),
                        }),
                        2 + n,
                    ),
                },
            },
        },
        other => match RecordFormat::from_command(other) {
            Some(f) => simple(Command::Format(f)),
            None => Parsed::Done(Err(CommandError::UnknownCommand(other)), 1),
        },
    }
}

/// Pack a word into its two wire bytes (LS first), phasing bit clear.
/// The two lowest bits of `w` are dropped (14 significant bits).
pub fn pack_word(w: i16) -> [u8; 2] {
    let u = w as u16;
    [((u >> 2) & 0x7F) as u8, ((u >> 9) & 0x7F) as u8]
}

/// Unpack two wire bytes (LS first) into a signed word; bit 7 of each byte
/// (the phasing bit) is ignored.
pub fn unpack_word(ls: u8, ms: u8) -> i16 {
    let u = ((((ms & 0x7F) as u16) << 7) | ((ls & 0x7F) as u16)) << 2;
    u as i16
}

/// One POSITION/QUATERNION record as raw words.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct PqRecord {
    /// X, Y, Z words.
    pub position: [i16; 3],
    /// q0 (scalar), q1, q2, q3 words.
    pub quaternion: [i16; 4],
    /// Button byte, when BUTTON MODE is on.
    pub button: Option<u8>,
    /// FBB address byte, when GROUP MODE is on.
    pub address: Option<u8>,
}

/// Why a record could not be decoded.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum RecordError {
    #[error("record is {got} bytes, expected {expected}")]
    Length { expected: usize, got: usize },
    #[error("first byte of a record lacks the phasing bit")]
    NoPhasingBit,
    #[error("byte {0} of a record has the phasing bit set")]
    StrayPhasingBit(usize),
}

impl PqRecord {
    /// Wire bytes: phasing bit on the first byte, button and address appended
    /// per `layout` (a missing value is sent as 0). The words' two lowest
    /// bits are not transmitted.
    pub fn encode(&self, layout: RecordLayout) -> Vec<u8> {
        let mut v = Vec::with_capacity(layout.record_len());
        for w in self.position.iter().chain(self.quaternion.iter()) {
            v.extend_from_slice(&pack_word(*w));
        }
        if let Some(b) = v.first_mut() {
            *b |= 0x80;
        }
        if layout.button {
            v.push(self.button.unwrap_or(0) & 0x7F);
        }
        if layout.group {
            v.push(self.address.unwrap_or(0) & 0x7F);
        }
        v
    }

    /// Decode exactly one record.
    pub fn decode(bytes: &[u8], layout: RecordLayout) -> Result<Self, RecordError> {
        let expected = layout.record_len();
        if bytes.len() != expected {
            return Err(RecordError::Length {
                expected,
                got: bytes.len(),
            });
        }
        if bytes.first().is_none_or(|b| b & 0x80 == 0) {
            return Err(RecordError::NoPhasingBit);
        }
        if let Some(i) = bytes.iter().skip(1).position(|b| b & 0x80 != 0) {
            return Err(RecordError::StrayPhasingBit(i + 1));
        }
        let word = |i: usize| unpack_word(bytes[2 * i], bytes[2 * i + 1]);
        let mut r = PqRecord {
            position: [word(0), word(1), word(2)],
            quaternion: [word(3), word(4), word(5), word(6)],
            button: None,
            address: None,
        };
        let mut k = 14;
        if layout.button {
            r.button = bytes.get(k).copied();
            k += 1;
        }
        if layout.group {
            r.address = bytes.get(k).copied();
        }
        Ok(r)
    }
}

/// A decoded reading in physical units.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Reading {
    /// Receiver position in the transmitter frame (mm).
    pub position_mm: [f64; 3],
    /// q0 (scalar), q1, q2, q3 as the bird reports them.
    pub quaternion: [f64; 4],
}

impl Reading {
    /// Scale the raw words for `range`.
    pub fn from_record(r: &PqRecord, range: PositionRange) -> Self {
        let s = range.full_scale_mm() / WORD_SCALE;
        Reading {
            position_mm: r.position.map(|w| f64::from(w) * s),
            quaternion: r.quaternion.map(|w| f64::from(w) / WORD_SCALE),
        }
    }

    /// Quantise to raw words (nearest 14-bit step). Errors when a value is
    /// outside what the words can carry for `range`.
    pub fn to_record(&self, range: PositionRange) -> Result<PqRecord, QuantiseError> {
        let s = WORD_SCALE / range.full_scale_mm();
        let mut position = [0i16; 3];
        for (w, v) in position.iter_mut().zip(self.position_mm) {
            *w = quantise(v * s).ok_or(QuantiseError::Position(v))?;
        }
        let mut quaternion = [0i16; 4];
        for (w, v) in quaternion.iter_mut().zip(self.quaternion) {
            // +1.0 is not representable; the largest word is 32764/32768.
            *w = quantise((v * WORD_SCALE).min(32764.0)).ok_or(QuantiseError::Quaternion(v))?;
        }
        Ok(PqRecord {
            position,
            quaternion,
            button: None,
            address: None,
        })
    }

    /// The receiver-in-transmitter pose under `convention`; rejects readings
    /// whose quaternion is not close to unit length (corrupt records).
    pub fn to_pose(&self, convention: RotationConvention) -> Result<Pose, PoseError> {
        let [w, x, y, z] = self.quaternion;
        let q = match convention {
            RotationConvention::SensorToTransmitter => [w, x, y, z],
            RotationConvention::TransmitterToSensor => [w, -x, -y, -z],
        };
        pose_from_parts(self.position_mm, q)
    }

    /// The reading a bird would send for `receiver_in_transmitter`.
    pub fn from_pose(receiver_in_transmitter: &Pose, convention: RotationConvention) -> Self {
        let (t, [w, x, y, z]) = pose_to_parts(receiver_in_transmitter);
        let quaternion = match convention {
            RotationConvention::SensorToTransmitter => [w, x, y, z],
            RotationConvention::TransmitterToSensor => [w, -x, -y, -z],
        };
        Reading {
            position_mm: t,
            quaternion,
        }
    }
}

/// A value outside the range a record can carry.
#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
pub enum QuantiseError {
    #[error("position {0} mm is outside the configured range")]
    Position(f64),
    #[error("quaternion component {0} is outside [-1, 1)")]
    Quaternion(f64),
}

fn quantise(v: f64) -> Option<i16> {
    if !v.is_finite() {
        return None;
    }
    let steps = (v / 4.0).round();
    if !(-8192.0..=8191.0).contains(&steps) {
        return None;
    }
    Some((steps as i16) << 2)
}

/// What the streaming decoder produces.
#[derive(Debug, Clone, PartialEq)]
pub enum Decoded<T> {
    /// A complete record; `tag` and `offset` locate its first byte (the tag
    /// of the chunk it arrived in and its index within that chunk).
    Record { record: PqRecord, tag: T, offset: usize },
    /// Bytes thrown away while resynchronising on the phasing bit.
    Skipped(usize),
}

/// Streaming record decoder: feed chunks of any size; records come out with
/// the tag of the chunk their first byte was in. Resynchronises on the
/// phasing bit after garbage: bytes before a phasing byte are skipped, and a
/// partial record interrupted by a phasing byte is discarded.
#[derive(Debug)]
pub struct RecordDecoder<T> {
    layout: RecordLayout,
    partial: Vec<u8>,
    start: Option<(T, usize)>,
    skipped: usize,
}

impl<T: Copy> RecordDecoder<T> {
    pub fn new(layout: RecordLayout) -> Self {
        Self {
            layout,
            partial: Vec::with_capacity(layout.record_len()),
            start: None,
            skipped: 0,
        }
    }

    pub fn layout(&self) -> RecordLayout {
        self.layout
    }

    /// Bytes of an unfinished record held back.
    pub fn pending(&self) -> usize {
        self.partial.len()
    }

    /// Forget any partial record (e.g. after a reconnect).
    pub fn reset(&mut self) {
        self.skipped += self.partial.len();
        self.partial.clear();
        self.start = None;
    }

    /// Feed one chunk; results are appended to `out`.
    pub fn feed(&mut self, chunk: &[u8], tag: T, out: &mut Vec<Decoded<T>>) {
        let len = self.layout.record_len();
        for (i, &b) in chunk.iter().enumerate() {
            if b & 0x80 != 0 {
                // A phasing byte always starts a record.
                if !self.partial.is_empty() {
                    self.skipped += self.partial.len();
                    self.partial.clear();
                }
                self.start = Some((tag, i));
                self.partial.push(b);
            } else if self.partial.is_empty() {
                self.skipped += 1;
            } else {
                self.partial.push(b);
            }
            if self.partial.len() == len {
                if self.skipped > 0 {
                    out.push(Decoded::Skipped(self.skipped));
                    self.skipped = 0;
                }
                let decoded = PqRecord::decode(&self.partial, self.layout);
                self.partial.clear();
                if let (Ok(record), Some((tag, offset))) = (decoded, self.start.take()) {
                    out.push(Decoded::Record { record, tag, offset });
                }
            }
        }
        if self.skipped > 0 && !self.partial.is_empty() {
            out.push(Decoded::Skipped(self.skipped));
            self.skipped = 0;
        }
    }

    /// Report skipped bytes not yet reported (e.g. at the end of input).
    pub fn take_skipped(&mut self) -> usize {
        std::mem::take(&mut self.skipped)
    }
}

/// Text of an ERROR CODE value (protocol notes, "Commands"; after VRPN's transcription
/// of the manual's table).
pub fn error_message(code: u8) -> &'static str {
    match code {
        0 => "no error",
        1 => "system RAM test error",
        2 => "non-volatile storage write failure",
        3 => "system EEPROM configuration corrupt",
        4 => "transmitter EEPROM configuration corrupt",
        5 => "receiver EEPROM configuration corrupt",
        6 => "invalid RS-232 command",
        7 => "not an FBB master",
        8 => "no birds active",
        9 => "bird not initialized",
        10 => "FBB receive error (intra-bird bus)",
        11 => "RS-232 receive overrun or framing error",
        12 => "FBB receive error (host bus)",
        13 => "no FBB command response",
        14 => "invalid FBB host command",
        15 => "FBB run time error",
        16 => "invalid CPU speed",
        17 => "slave no data",
        18 => "illegal baud rate",
        19 => "slave acknowledge error",
        20..=27 => "internal CPU error (call the factory)",
        28 => "CRT sync error",
        29 => "transmitter not active",
        30 => "extended range transmitter not attached",
        31 => "CPU time overflow",
        32 => "receiver saturated",
        33 => "slave configuration error",
        34 => "ERC watchdog error",
        35 => "ERC over-temperature",
        _ => "unknown error code",
    }
}

/// Errors after which tracking cannot go on without the operator (hardware,
/// configuration, bus set-up); the others are worth a re-initialisation.
pub fn error_is_fatal(code: u8) -> bool {
    matches!(code, 1..=5 | 7 | 8 | 16 | 18 | 20..=27 | 30 | 33 | 35)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn word_packing_matches_the_bit_layout() {
        // 0x2000: bits 8..2 = 0, bits 15..9 = 0x10
        assert_eq!(pack_word(0x2000), [0x00, 0x10]);
        assert_eq!(unpack_word(0x80, 0x10), 0x2000);
        assert_eq!(unpack_word(0x7F, 0x7F), -4);
        assert_eq!(unpack_word(0x00, 0x40), i16::MIN);
    }

    #[test]
    fn command_encoding_and_decoding_agree() {
        let cmds = [
            Command::Point,
            Command::Stream,
            Command::Format(RecordFormat::PositionQuaternion),
            Command::Examine(param::ERROR_CODE),
            Command::change_word(param::POSITION_SCALING, 1),
            Command::Hemisphere(Hemisphere::Lower),
            Command::Run,
            Command::ToFbb(3),
        ];
        let mut bytes = Vec::new();
        for c in &cmds {
            bytes.extend(c.encode().unwrap());
        }
        assert_eq!(&bytes[..4], b"B@]O");
        let mut d = CommandDecoder::new();
        let mut got = Vec::new();
        for b in bytes {
            got.extend(d.push(&[b]).into_iter().map(Result::unwrap));
        }
        assert_eq!(got, cmds);
    }
}
