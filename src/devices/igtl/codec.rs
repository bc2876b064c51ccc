//! OpenIGTLink codec: 58-byte header (v1/v2/v3), CRC-64, TRANSFORM, STATUS,
//! TDATA bodies and v3 metadata. Bytes in, messages out; no I/O.
//!
//! Layout facts are from `docs/protocols/openigtlink.md`: all numbers are
//! big-endian; the header is `V (u16) | TYPE (12) | DEVICE_NAME (20) |
//! TIME_STAMP (u64, 32.32 fixed point) | BODY_SIZE (u64) | CRC (u64)`; the CRC
//! is CRC-64/ECMA-182 (poly 0x42F0E1EBA9EA3693, init 0, no reflection, no
//! final xor) over the whole body; header version 2 (protocol v3) bodies are
//! `EXT_HEADER (12) | CONTENT | META_HEADER (2 + 8n) | META_DATA`.
//!
//! [`Decoder`] is a streaming decoder: feed it arbitrary chunks with
//! [`Decoder::push`] and pull messages with [`Decoder::next_message`]. It
//! never allocates what a peer merely declares: a body larger than its cap
//! is skipped byte by byte as it arrives, and reported as an error.

use crate::core::pose::Pose;
use nalgebra::{Matrix3, Rotation3, Translation3, UnitQuaternion, Vector3};

/// Size of the fixed header.
pub const HEADER_SIZE: usize = 58;
/// Size of the v3 extended header.
pub const EXT_HEADER_SIZE: usize = 12;
/// Size of a TRANSFORM body.
pub const TRANSFORM_SIZE: usize = 48;
/// Size of one TDATA element.
pub const TDATA_ELEMENT_SIZE: usize = 70;
/// Size of an STT_TDATA body.
pub const STT_TDATA_SIZE: usize = 36;
/// Default cap on a message body the decoder will buffer (1 MiB).
pub const DEFAULT_MAX_BODY: usize = 1 << 20;
/// Largest body a [`Decoder`] skips (of a type it does not buffer, e.g. an
/// IMAGE over the cap): a header declaring more cannot be a real message
/// (a 512^3 16-bit volume is 256 MiB), so the stream is out of step.
pub const MAX_SKIP: u64 = 256 << 20;
/// STATUS code "OK".
pub const STATUS_OK: u16 = 1;
/// IANA MIBenum of US-ASCII and UTF-8, the metadata value encodings.
pub const ENCODING_ASCII: u16 = 3;
pub const ENCODING_UTF8: u16 = 106;

const CRC64_POLY: u64 = 0x42F0_E1EB_A9EA_3693;

const fn crc64_table() -> [u64; 256] {
    let mut table = [0u64; 256];
    let mut i = 0;
    while i < 256 {
        let mut crc = (i as u64) << 56;
        let mut bit = 0;
        while bit < 8 {
            crc = if crc & (1 << 63) != 0 {
                (crc << 1) ^ CRC64_POLY
            } else {
                crc << 1
            };
            bit += 1;
        }
        table[i] = crc;
        i += 1;
    }
    table
}

static CRC64_TABLE: [u64; 256] = crc64_table();

/// CRC-64/ECMA-182 as OpenIGTLink uses it (init 0, MSB first, no final xor).
pub fn crc64(data: &[u8]) -> u64 {
    crc64_update(0, data)
}

/// Continue a CRC-64 over more bytes.
pub fn crc64_update(mut crc: u64, data: &[u8]) -> u64 {
    for &b in data {
        crc = CRC64_TABLE[((crc >> 56) as u8 ^ b) as usize] ^ (crc << 8);
    }
    crc
}

/// An OpenIGTLink time stamp: upper 32 bits whole seconds since the Unix
/// epoch (UTC), lower 32 bits the fraction in units of 2^-32 s. 0 = unused.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, Default)]
pub struct Timestamp(pub u64);

impl Timestamp {
    /// From seconds since the epoch; negative or non-finite gives 0 (unused),
    /// values past 2^32 s saturate.
    pub fn from_secs_f64(t_s: f64) -> Self {
        if !t_s.is_finite() || t_s <= 0.0 {
            return Timestamp(0);
        }
        if t_s >= 4_294_967_296.0 {
            return Timestamp(u64::MAX);
        }
        let secs = t_s.floor();
        let frac = ((t_s - secs) * 4_294_967_296.0).round();
        // rounding can carry into the next second
        let (secs, frac) = if frac >= 4_294_967_296.0 {
            (secs + 1.0, 0.0)
        } else {
            (secs, frac)
        };
        if secs >= 4_294_967_296.0 {
            return Timestamp(u64::MAX);
        }
        Timestamp(((secs as u64) << 32) | frac as u64)
    }
    pub fn seconds(self) -> u32 {
        (self.0 >> 32) as u32
    }
    pub fn fraction(self) -> u32 {
        self.0 as u32
    }
    /// Seconds since the epoch.
    pub fn to_secs_f64(self) -> f64 {
        f64::from(self.seconds()) + f64::from(self.fraction()) / 4_294_967_296.0
    }
    pub fn is_unused(self) -> bool {
        self.0 == 0
    }
}

/// The header version field: 1 for protocol v1/v2, 2 for protocol v3
/// (extended header and metadata in the body).
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub enum HeaderVersion {
    V1,
    V2,
}

impl HeaderVersion {
    pub fn number(self) -> u16 {
        match self {
            HeaderVersion::V1 => 1,
            HeaderVersion::V2 => 2,
        }
    }
}

/// Why bytes could not be decoded or a message encoded. `is_fatal` tells
/// whether the byte stream can still be trusted afterwards.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum CodecError {
    #[error("unsupported OpenIGTLink header version {0} (expected 1 or 2)")]
    BadVersion(u16),
    #[error("{field} field is not NUL-padded ASCII")]
    BadText { field: &'static str },
    #[error(
        "{type_name} message from '{device}' declares a {declared}-byte body, over the {cap}-byte cap; skipped"
    )]
    BodyTooLarge {
        type_name: String,
        device: String,
        declared: u64,
        cap: usize,
    },
    #[error(
        "{type_name} message from '{device}': CRC-64 mismatch (header 0x{expected:016X}, body 0x{actual:016X}); dropped"
    )]
    BadCrc {
        type_name: String,
        device: String,
        expected: u64,
        actual: u64,
    },
    #[error("{type_name} message from '{device}': {reason}; dropped")]
    BadBody {
        type_name: String,
        device: String,
        reason: String,
    },
    #[error("unknown message type '{type_name}' from '{device}' ({size} bytes); skipped")]
    UnknownType {
        type_name: String,
        device: String,
        size: u64,
    },
    /// A header declaring a body no sender would send (a TRANSFORM of 4 GiB):
    /// the bytes are not where a message starts; fatal to the stream.
    #[error(
        "{type_name} message from '{device}' declares an absurd {declared}-byte body (limit {limit} for this type): the stream is out of step"
    )]
    AbsurdBody {
        type_name: String,
        device: String,
        declared: u64,
        limit: u64,
    },
    #[error("cannot encode: {0}")]
    Encode(String),
}

impl CodecError {
    /// True when the stream is desynchronised (a header that cannot be a
    /// header): the connection should be dropped. Other errors concern one
    /// message whose bytes were consumed; decoding can go on.
    pub fn is_fatal(&self) -> bool {
        matches!(
            self,
            CodecError::BadVersion(_) | CodecError::BadText { .. } | CodecError::AbsurdBody { .. }
        )
    }
}

/// The fixed 58-byte header.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Header {
    pub version: HeaderVersion,
    pub type_name: String,
    pub device_name: String,
    pub timestamp: Timestamp,
    pub body_size: u64,
    pub crc: u64,
}

fn be_u16(b: &[u8], at: usize) -> u16 {
    u16::from_be_bytes([b[at], b[at + 1]])
}
fn be_u32(b: &[u8], at: usize) -> u32 {
    u32::from_be_bytes([b[at], b[at + 1], b[at + 2], b[at + 3]])
}
fn be_u64(b: &[u8], at: usize) -> u64 {
    let mut a = [0u8; 8];
    a.copy_from_slice(&b[at..at + 8]);
    u64::from_be_bytes(a)
}
fn be_f32(b: &[u8], at: usize) -> f32 {
    f32::from_bits(be_u32(b, at))
}

/// A NUL-padded ASCII field (no terminator when full). Bytes after the
/// first NUL are ignored.
fn text_field(b: &[u8], field: &'static str) -> Result<String, CodecError> {
    let end = b.iter().position(|&c| c == 0).unwrap_or(b.len());
    let s = &b[..end];
    if !s.iter().all(|c| c.is_ascii() && !c.is_ascii_control()) {
        return Err(CodecError::BadText { field });
    }
    Ok(s.iter().map(|&c| c as char).collect())
}

/// A NUL-terminated or NUL-padded free-text field, decoded leniently.
fn free_text(b: &[u8]) -> String {
    let end = b.iter().position(|&c| c == 0).unwrap_or(b.len());
    String::from_utf8_lossy(&b[..end]).into_owned()
}

fn put_text(out: &mut Vec<u8>, text: &str, width: usize, field: &str) -> Result<(), CodecError> {
    let bytes = text.as_bytes();
    if bytes.len() > width {
        return Err(CodecError::Encode(format!(
            "{field} '{text}' is longer than {width} bytes"
        )));
    }
    if !bytes.iter().all(|c| c.is_ascii() && !c.is_ascii_control()) {
        return Err(CodecError::Encode(format!(
            "{field} '{text}' is not printable ASCII"
        )));
    }
    out.extend_from_slice(bytes);
    out.resize(out.len() + width - bytes.len(), 0);
    Ok(())
}

impl Header {
    /// Parse the fixed header. Errors here are fatal to the stream.
    pub fn parse(b: &[u8; HEADER_SIZE]) -> Result<Header, CodecError> {
        let version = match be_u16(b, 0) {
            1 => HeaderVersion::V1,
            2 => HeaderVersion::V2,
            v => return Err(CodecError::BadVersion(v)),
        };
        let type_name = text_field(&b[2..14], "TYPE")?;
        if type_name.is_empty() {
            return Err(CodecError::BadText { field: "TYPE" });
        }
        let device_name = text_field(&b[14..34], "DEVICE_NAME")?;
        Ok(Header {
            version,
            type_name,
            device_name,
            timestamp: Timestamp(be_u64(b, 34)),
            body_size: be_u64(b, 42),
            crc: be_u64(b, 50),
        })
    }

    fn encode_into(&self, out: &mut Vec<u8>) -> Result<(), CodecError> {
        out.extend_from_slice(&self.version.number().to_be_bytes());
        put_text(out, &self.type_name, 12, "message type")?;
        put_text(out, &self.device_name, 20, "device name")?;
        out.extend_from_slice(&self.timestamp.0.to_be_bytes());
        out.extend_from_slice(&self.body_size.to_be_bytes());
        out.extend_from_slice(&self.crc.to_be_bytes());
        Ok(())
    }
}

/// The upper 3x4 of a homogeneous transform, in wire order (column by
/// column: R11 R21 R31 R12 R22 R32 R13 R23 R33 TX TY TZ), translation in mm.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Transform {
    pub elements: [f32; 12],
}

impl Transform {
    pub const IDENTITY: Transform = Transform {
        elements: [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0],
    };

    /// Matrix element (row r, column c) of the 3x4, r < 3, c < 4.
    pub fn at(&self, r: usize, c: usize) -> f32 {
        self.elements[c * 3 + r]
    }

    pub fn from_pose(pose: &Pose) -> Transform {
        let r = pose.rotation.to_rotation_matrix();
        let m = r.matrix();
        let t = pose.translation.vector;
        let mut e = [0f32; 12];
        for c in 0..3 {
            for row in 0..3 {
                e[c * 3 + row] = m[(row, c)] as f32;
            }
        }
        e[9] = t.x as f32;
        e[10] = t.y as f32;
        e[11] = t.z as f32;
        Transform { elements: e }
    }

    /// The rigid pose, if the 3x3 part is a rotation (orthonormal to
    /// float32 precision with determinant +1) and every number is finite.
    pub fn to_pose(&self) -> Result<Pose, String> {
        if self.elements.iter().any(|v| !v.is_finite()) {
            return Err("matrix has a non-finite element".into());
        }
        let m = Matrix3::from_fn(|r, c| f64::from(self.at(r, c)));
        let err = (m.transpose() * m - Matrix3::identity()).abs().max();
        let det = m.determinant();
        if err > 1e-3 || (det - 1.0).abs() > 1e-3 {
            return Err(format!(
                "rotation part is not a rotation (|R^T R - I| = {err:.2e}, det = {det:.4})"
            ));
        }
        let rot = Rotation3::from_matrix_eps(&m, 1e-12, 100, Rotation3::identity());
        let t = Vector3::new(self.at(0, 3), self.at(1, 3), self.at(2, 3)).map(f64::from);
        Ok(Pose::from_parts(
            Translation3::from(t),
            UnitQuaternion::from_rotation_matrix(&rot),
        ))
    }

    fn parse(b: &[u8]) -> Transform {
        let mut e = [0f32; 12];
        for (i, v) in e.iter_mut().enumerate() {
            *v = be_f32(b, 4 * i);
        }
        Transform { elements: e }
    }

    fn encode_into(&self, out: &mut Vec<u8>) {
        for v in self.elements {
            out.extend_from_slice(&v.to_be_bytes());
        }
    }
}

/// A STATUS body.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Status {
    /// 1 = OK; the others are listed in `docs/protocols/openigtlink.md`.
    pub code: u16,
    pub subcode: i64,
    /// Free text, at most 20 bytes.
    pub error_name: String,
    pub message: String,
}

/// One element of a TDATA message.
#[derive(Debug, Clone, PartialEq)]
pub struct TrackingElement {
    /// Instrument name, at most 20 bytes.
    pub name: String,
    /// 1 tracker, 2 6D instrument, 3 3D, 4 5D.
    pub kind: u8,
    pub transform: Transform,
}

/// Message bodies emcal understands.
#[derive(Debug, Clone, PartialEq)]
pub enum Body {
    Transform(Transform),
    Status(Status),
    TrackingData(Vec<TrackingElement>),
    /// STT_TDATA: start streaming tracking data.
    StartTrackingData {
        resolution_ms: i32,
        coordinate_name: String,
    },
    /// STP_TDATA: stop streaming.
    StopTrackingData,
    /// RTS_TDATA: reply to STT_/STP_TDATA; 0 = success.
    RtsTrackingData {
        status: u8,
    },
    /// `GET_<suffix>`, e.g. `GET_TRANS`, `GET_STATUS` (body ignored).
    Get {
        suffix: String,
    },
}

impl Body {
    /// The TYPE field for this body.
    pub fn type_name(&self) -> String {
        match self {
            Body::Transform(_) => "TRANSFORM".into(),
            Body::Status(_) => "STATUS".into(),
            Body::TrackingData(_) => "TDATA".into(),
            Body::StartTrackingData { .. } => "STT_TDATA".into(),
            Body::StopTrackingData => "STP_TDATA".into(),
            Body::RtsTrackingData { .. } => "RTS_TDATA".into(),
            Body::Get { suffix } => format!("GET_{suffix}"),
        }
    }
}

/// A whole message.
#[derive(Debug, Clone, PartialEq)]
pub struct Message {
    pub version: HeaderVersion,
    pub device_name: String,
    pub timestamp: Timestamp,
    /// v3 MSG_ID (0 for v1).
    pub message_id: u32,
    /// v3 metadata, in wire order (empty for v1).
    pub metadata: Vec<(String, String)>,
    pub body: Body,
}

impl Message {
    /// A header-version-1 message without metadata.
    pub fn v1(device_name: &str, timestamp: Timestamp, body: Body) -> Message {
        Message {
            version: HeaderVersion::V1,
            device_name: device_name.to_string(),
            timestamp,
            message_id: 0,
            metadata: Vec::new(),
            body,
        }
    }

    /// The value of a metadata key, if present.
    pub fn meta(&self, key: &str) -> Option<&str> {
        self.metadata
            .iter()
            .find(|(k, _)| k == key)
            .map(|(_, v)| v.as_str())
    }

    /// Encode header and body (CRC computed).
    pub fn encode(&self) -> Result<Vec<u8>, CodecError> {
        let mut out = Vec::with_capacity(HEADER_SIZE + 128);
        self.encode_into(&mut out)?;
        Ok(out)
    }

    /// Append the encoded message to `out` (left unchanged on error).
    pub fn encode_into(&self, out: &mut Vec<u8>) -> Result<(), CodecError> {
        let start = out.len();
        let r = self.encode_inner(out, start);
        if r.is_err() {
            out.truncate(start);
        }
        r
    }

    fn encode_inner(&self, out: &mut Vec<u8>, start: usize) -> Result<(), CodecError> {
        if self.version == HeaderVersion::V1 && !self.metadata.is_empty() {
            return Err(CodecError::Encode(
                "metadata needs header version 2 (protocol v3)".into(),
            ));
        }
        out.resize(start + HEADER_SIZE, 0);
        let body_start = out.len();
        let (meta_header, meta_data) = match self.version {
            HeaderVersion::V1 => (Vec::new(), Vec::new()),
            HeaderVersion::V2 => encode_metadata(&self.metadata)?,
        };
        if self.version == HeaderVersion::V2 {
            let mh = u16::try_from(meta_header.len())
                .map_err(|_| CodecError::Encode("too many metadata entries".into()))?;
            let md = u32::try_from(meta_data.len())
                .map_err(|_| CodecError::Encode("metadata too large".into()))?;
            out.extend_from_slice(&(EXT_HEADER_SIZE as u16).to_be_bytes());
            out.extend_from_slice(&mh.to_be_bytes());
            out.extend_from_slice(&md.to_be_bytes());
            out.extend_from_slice(&self.message_id.to_be_bytes());
        }
        encode_content(&self.body, out)?;
        out.extend_from_slice(&meta_header);
        out.extend_from_slice(&meta_data);
        let body = &out[body_start..];
        let header = Header {
            version: self.version,
            type_name: self.body.type_name(),
            device_name: self.device_name.clone(),
            timestamp: self.timestamp,
            body_size: body.len() as u64,
            crc: crc64(body),
        };
        let mut h = Vec::with_capacity(HEADER_SIZE);
        header.encode_into(&mut h)?;
        out[start..body_start].copy_from_slice(&h);
        Ok(())
    }
}

fn encode_metadata(meta: &[(String, String)]) -> Result<(Vec<u8>, Vec<u8>), CodecError> {
    let count = u16::try_from(meta.len())
        .ok()
        .filter(|&n| usize::from(n) * 8 + 2 <= usize::from(u16::MAX))
        .ok_or_else(|| CodecError::Encode("too many metadata entries".into()))?;
    let mut header = Vec::with_capacity(2 + 8 * meta.len());
    let mut data = Vec::new();
    header.extend_from_slice(&count.to_be_bytes());
    for (k, v) in meta {
        let key_size =
            u16::try_from(k.len()).map_err(|_| CodecError::Encode(format!("metadata key '{k}' too long")))?;
        let value_size = u32::try_from(v.len())
            .map_err(|_| CodecError::Encode(format!("metadata value of '{k}' too long")))?;
        let encoding = if v.is_ascii() {
            ENCODING_ASCII
        } else {
            ENCODING_UTF8
        };
        header.extend_from_slice(&key_size.to_be_bytes());
        header.extend_from_slice(&encoding.to_be_bytes());
        header.extend_from_slice(&value_size.to_be_bytes());
        data.extend_from_slice(k.as_bytes());
        data.extend_from_slice(v.as_bytes());
    }
    Ok((header, data))
}

fn encode_content(body: &Body, out: &mut Vec<u8>) -> Result<(), CodecError> {
    match body {
        Body::Transform(t) => t.encode_into(out),
        Body::Status(s) => {
            out.extend_from_slice(&s.code.to_be_bytes());
            out.extend_from_slice(&s.subcode.to_be_bytes());
            put_text(out, &s.error_name, 20, "status error name")?;
            if s.message.as_bytes().contains(&0) {
                return Err(CodecError::Encode("status message contains NUL".into()));
            }
            out.extend_from_slice(s.message.as_bytes());
            out.push(0);
        }
        Body::TrackingData(elements) => {
            for e in elements {
                put_text(out, &e.name, 20, "tracking element name")?;
                out.push(e.kind);
                out.push(0);
                e.transform.encode_into(out);
            }
        }
        Body::StartTrackingData {
            resolution_ms,
            coordinate_name,
        } => {
            out.extend_from_slice(&resolution_ms.to_be_bytes());
            put_text(out, coordinate_name, 32, "coordinate system name")?;
        }
        Body::StopTrackingData | Body::Get { .. } => {}
        Body::RtsTrackingData { status } => out.push(*status),
    }
    Ok(())
}

/// Decode one complete message (header + exactly `BODY_SIZE` body bytes),
/// checking the CRC. `bytes` must hold the whole message.
pub fn decode_message(bytes: &[u8]) -> Result<Message, CodecError> {
    let head: &[u8; HEADER_SIZE] = bytes
        .get(..HEADER_SIZE)
        .and_then(|h| h.try_into().ok())
        .ok_or_else(|| CodecError::BadBody {
            type_name: "?".into(),
            device: "?".into(),
            reason: format!("message shorter than the {HEADER_SIZE}-byte header"),
        })?;
    let header = Header::parse(head)?;
    let body = &bytes[HEADER_SIZE..];
    if body.len() as u64 != header.body_size {
        return Err(bad(
            &header,
            format!(
                "BODY_SIZE says {} bytes but {} follow",
                header.body_size,
                body.len()
            ),
        ));
    }
    decode_body(&header, body)
}

fn bad(h: &Header, reason: String) -> CodecError {
    CodecError::BadBody {
        type_name: h.type_name.clone(),
        device: h.device_name.clone(),
        reason,
    }
}

/// Decode a body whose header has been parsed (CRC checked here).
pub fn decode_body(header: &Header, body: &[u8]) -> Result<Message, CodecError> {
    let actual = crc64(body);
    if actual != header.crc {
        return Err(CodecError::BadCrc {
            type_name: header.type_name.clone(),
            device: header.device_name.clone(),
            expected: header.crc,
            actual,
        });
    }
    let (content, message_id, metadata) = match header.version {
        HeaderVersion::V1 => (body, 0, Vec::new()),
        HeaderVersion::V2 => split_v3(header, body)?,
    };
    let body = decode_content(header, content)?;
    Ok(Message {
        version: header.version,
        device_name: header.device_name.clone(),
        timestamp: header.timestamp,
        message_id,
        metadata,
        body,
    })
}

type V3Parts<'a> = (&'a [u8], u32, Vec<(String, String)>);

fn split_v3<'a>(h: &Header, body: &'a [u8]) -> Result<V3Parts<'a>, CodecError> {
    if body.len() < EXT_HEADER_SIZE {
        return Err(bad(
            h,
            format!(
                "{}-byte body is shorter than the 12-byte extended header",
                body.len()
            ),
        ));
    }
    let ext_size = usize::from(be_u16(body, 0));
    let meta_header_size = usize::from(be_u16(body, 2));
    let meta_size = be_u32(body, 4) as usize;
    let message_id = be_u32(body, 8);
    if ext_size < EXT_HEADER_SIZE {
        return Err(bad(h, format!("extended header size {ext_size} < 12")));
    }
    let content_end = body
        .len()
        .checked_sub(meta_header_size)
        .and_then(|x| x.checked_sub(meta_size))
        .filter(|&end| end >= ext_size)
        .ok_or_else(|| {
            bad(
                h,
                format!(
                    "extended header ({ext_size}) + metadata header ({meta_header_size}) + metadata \
                     ({meta_size}) exceed the {}-byte body",
                    body.len()
                ),
            )
        })?;
    let content = &body[ext_size..content_end];
    let meta_header = &body[content_end..content_end + meta_header_size];
    let meta_data = &body[content_end + meta_header_size..];
    let metadata = decode_metadata(h, meta_header, meta_data)?;
    Ok((content, message_id, metadata))
}

fn decode_metadata(h: &Header, mh: &[u8], md: &[u8]) -> Result<Vec<(String, String)>, CodecError> {
    if mh.is_empty() {
        if md.is_empty() {
            return Ok(Vec::new());
        }
        return Err(bad(h, "metadata without a metadata header".into()));
    }
    if mh.len() < 2 {
        return Err(bad(h, "metadata header shorter than its count".into()));
    }
    let count = usize::from(be_u16(mh, 0));
    if mh.len() != 2 + 8 * count {
        return Err(bad(
            h,
            format!(
                "metadata header is {} bytes but {count} entries need {}",
                mh.len(),
                2 + 8 * count
            ),
        ));
    }
    let mut out = Vec::with_capacity(count);
    let mut at = 0usize;
    for i in 0..count {
        let e = 2 + 8 * i;
        let key_size = usize::from(be_u16(mh, e));
        let encoding = be_u16(mh, e + 2);
        let value_size = be_u32(mh, e + 4) as usize;
        let key_end = at.checked_add(key_size).filter(|&x| x <= md.len());
        let value_end = key_end
            .and_then(|k| k.checked_add(value_size))
            .filter(|&x| x <= md.len());
        let (Some(key_end), Some(value_end)) = (key_end, value_end) else {
            return Err(bad(
                h,
                format!("metadata entry {i} runs past the end of the body"),
            ));
        };
        let key = String::from_utf8_lossy(&md[at..key_end]).into_owned();
        let raw = &md[key_end..value_end];
        let value = match encoding {
            ENCODING_ASCII if !raw.is_ascii() => {
                return Err(bad(h, format!("metadata '{key}' is declared ASCII but is not")));
            }
            _ => String::from_utf8_lossy(raw).into_owned(),
        };
        out.push((key, value));
        at = value_end;
    }
    if at != md.len() {
        return Err(bad(
            h,
            format!("{} metadata bytes left over after {count} entries", md.len() - at),
        ));
    }
    Ok(out)
}

fn decode_content(h: &Header, c: &[u8]) -> Result<Body, CodecError> {
    let t = h.type_name.as_str();
    let need = |n: usize| -> Result<(), CodecError> {
        if c.len() != n {
            Err(bad(h, format!("content is {} bytes, expected {n}", c.len())))
        } else {
            Ok(())
        }
    };
    match t {
        "TRANSFORM" => {
            need(TRANSFORM_SIZE)?;
            Ok(Body::Transform(Transform::parse(c)))
        }
        "STATUS" => {
            if c.len() < 30 {
                return Err(bad(
                    h,
                    format!("content is {} bytes, at least 30 expected", c.len()),
                ));
            }
            Ok(Body::Status(Status {
                code: be_u16(c, 0),
                subcode: be_u64(c, 2) as i64,
                error_name: free_text(&c[10..30]),
                message: free_text(&c[30..]),
            }))
        }
        "TDATA" => {
            if !c.len().is_multiple_of(TDATA_ELEMENT_SIZE) {
                return Err(bad(
                    h,
                    format!("content is {} bytes, not a multiple of 70", c.len()),
                ));
            }
            let mut elements = Vec::with_capacity(c.len() / TDATA_ELEMENT_SIZE);
            for e in c.chunks_exact(TDATA_ELEMENT_SIZE) {
                let name = text_field(&e[..20], "TDATA element name")
                    .map_err(|_| bad(h, "TDATA element name is not ASCII".into()))?;
                elements.push(TrackingElement {
                    name,
                    kind: e[20],
                    transform: Transform::parse(&e[22..]),
                });
            }
            Ok(Body::TrackingData(elements))
        }
        "STT_TDATA" => {
            need(STT_TDATA_SIZE)?;
            Ok(Body::StartTrackingData {
                resolution_ms: be_u32(c, 0) as i32,
                coordinate_name: free_text(&c[4..36]),
            })
        }
        "STP_TDATA" => {
            need(0)?;
            Ok(Body::StopTrackingData)
        }
        "RTS_TDATA" => {
            need(1)?;
            Ok(Body::RtsTrackingData { status: c[0] })
        }
        _ if t.starts_with("GET_") && t.len() > 4 => Ok(Body::Get {
            suffix: t[4..].to_string(),
        }),
        _ => Err(CodecError::UnknownType {
            type_name: h.type_name.clone(),
            device: h.device_name.clone(),
            size: h.body_size,
        }),
    }
}

#[derive(Debug)]
enum State {
    Header,
    Body(Header),
    /// Discarding an oversized body.
    Skip(u64),
    /// A fatal error happened; everything is discarded.
    Broken,
}

/// Streaming decoder: arbitrary chunks in, messages (or per-message errors)
/// out. Memory is bounded by the cap plus what one `push` hands in.
#[derive(Debug)]
pub struct Decoder {
    buf: Vec<u8>,
    /// Start of unread bytes in `buf`.
    pos: usize,
    state: State,
    max_body: usize,
    /// Header version of the last header parsed (any type, even one whose
    /// body is skipped or fails its CRC).
    last_version: Option<HeaderVersion>,
}

/// Types whose bodies are never big (emcal decodes them): one declaring
/// more than the buffering cap is a corrupt header, not a message to skip.
fn is_small_type(type_name: &str) -> bool {
    matches!(type_name, "TRANSFORM" | "STATUS" | "TDATA" | "STP_TDATA")
        || ["GET_", "STT_", "STP_", "RTS_"]
            .iter()
            .any(|p| type_name.starts_with(p))
}

impl Default for Decoder {
    fn default() -> Self {
        Decoder::new(DEFAULT_MAX_BODY)
    }
}

impl Decoder {
    /// A decoder that buffers bodies of at most `max_body` bytes.
    pub fn new(max_body: usize) -> Decoder {
        Decoder {
            buf: Vec::new(),
            pos: 0,
            state: State::Header,
            max_body,
            last_version: None,
        }
    }

    /// Header version of the last header seen, whatever its type or fate
    /// (PLUS raises a client's version from any message's header).
    pub fn last_header_version(&self) -> Option<HeaderVersion> {
        self.last_version
    }

    /// True while part of a message has arrived and the rest has not.
    pub fn mid_message(&self) -> bool {
        match self.state {
            State::Header => self.buffered() > 0,
            State::Body(_) | State::Skip(_) => true,
            State::Broken => false,
        }
    }

    /// Feed bytes. Bytes of a body being skipped are dropped right away.
    pub fn push(&mut self, mut data: &[u8]) {
        match &mut self.state {
            State::Broken => return,
            State::Skip(remaining) if self.pos == self.buf.len() => {
                let n = (*remaining).min(data.len() as u64) as usize;
                *remaining -= n as u64;
                data = &data[n..];
                if *remaining == 0 {
                    self.state = State::Header;
                }
            }
            _ => {}
        }
        if self.pos > 0 && self.pos == self.buf.len() {
            self.buf.clear();
            self.pos = 0;
        }
        self.buf.extend_from_slice(data);
    }

    /// Bytes buffered and not yet decoded.
    pub fn buffered(&self) -> usize {
        self.buf.len() - self.pos
    }

    /// True after a fatal error: the stream is not OpenIGTLink (anymore).
    pub fn is_broken(&self) -> bool {
        matches!(self.state, State::Broken)
    }

    /// The next complete message, an error about one message (its bytes
    /// consumed; see [`CodecError::is_fatal`]), or None when more bytes are
    /// needed.
    pub fn next_message(&mut self) -> Option<Result<Message, CodecError>> {
        loop {
            let avail = self.buf.len() - self.pos;
            match std::mem::replace(&mut self.state, State::Header) {
                State::Broken => {
                    self.state = State::Broken;
                    self.buf.clear();
                    self.pos = 0;
                    return None;
                }
                State::Skip(remaining) => {
                    let n = remaining.min(avail as u64) as usize;
                    self.pos += n;
                    if remaining > n as u64 {
                        self.state = State::Skip(remaining - n as u64);
                        self.compact();
                        return None;
                    }
                }
                State::Header => {
                    if avail < HEADER_SIZE {
                        self.compact();
                        return None;
                    }
                    let mut h = [0u8; HEADER_SIZE];
                    h.copy_from_slice(&self.buf[self.pos..self.pos + HEADER_SIZE]);
                    self.pos += HEADER_SIZE;
                    match Header::parse(&h) {
                        Err(e) => {
                            self.state = State::Broken;
                            self.buf.clear();
                            self.pos = 0;
                            return Some(Err(e));
                        }
                        Ok(header)
                            if header.body_size > self.max_body as u64
                                && (is_small_type(&header.type_name) || header.body_size > MAX_SKIP) =>
                        {
                            self.last_version = Some(header.version);
                            self.state = State::Broken;
                            self.buf.clear();
                            self.pos = 0;
                            let limit = if is_small_type(&header.type_name) {
                                self.max_body as u64
                            } else {
                                MAX_SKIP
                            };
                            return Some(Err(CodecError::AbsurdBody {
                                type_name: header.type_name,
                                device: header.device_name,
                                declared: header.body_size,
                                limit,
                            }));
                        }
                        Ok(header) if header.body_size > self.max_body as u64 => {
                            self.last_version = Some(header.version);
                            self.state = State::Skip(header.body_size);
                            return Some(Err(CodecError::BodyTooLarge {
                                type_name: header.type_name,
                                device: header.device_name,
                                declared: header.body_size,
                                cap: self.max_body,
                            }));
                        }
                        Ok(header) => {
                            self.last_version = Some(header.version);
                            self.state = State::Body(header);
                        }
                    }
                }
                State::Body(header) => {
                    // body_size <= max_body (a usize) was checked above
                    let size = header.body_size as usize;
                    if avail < size {
                        self.state = State::Body(header);
                        self.compact();
                        return None;
                    }
                    let body = &self.buf[self.pos..self.pos + size];
                    let r = decode_body(&header, body);
                    self.pos += size;
                    self.compact();
                    return Some(r);
                }
            }
        }
    }

    /// Drop consumed bytes once they dominate the buffer.
    fn compact(&mut self) {
        if self.pos == self.buf.len() {
            self.buf.clear();
            self.pos = 0;
        } else if self.pos > 4096 && self.pos * 2 > self.buf.len() {
            self.buf.drain(..self.pos);
            self.pos = 0;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::core::pose::pose_from_parts;

    #[test]
    fn crc_check_values() {
        assert_eq!(crc64(b"123456789"), 0x6C40_DF5F_0B49_7347);
        assert_eq!(crc64(b""), 0);
        let (a, b) = b"123456789".split_at(4);
        assert_eq!(crc64_update(crc64(a), b), crc64(b"123456789"));
    }

    #[test]
    fn timestamp_fixed_point() {
        assert_eq!(Timestamp::from_secs_f64(0.5).0, 0x8000_0000);
        assert_eq!(Timestamp::from_secs_f64(0.25).0, 0x4000_0000);
        let t = Timestamp::from_secs_f64(1_700_000_000.5);
        assert_eq!(t.seconds(), 0x6553_F100);
        assert_eq!(t.fraction(), 0x8000_0000);
        assert_eq!(t.to_secs_f64(), 1_700_000_000.5);
        assert_eq!(Timestamp::from_secs_f64(-1.0).0, 0);
        assert_eq!(Timestamp::from_secs_f64(f64::NAN).0, 0);
        // 1 - 2^-40 rounds up into the next second
        let t = Timestamp::from_secs_f64(3.0 - 1e-12);
        assert_eq!((t.seconds(), t.fraction()), (3, 0));
    }

    #[test]
    fn pose_matrix_layout_is_column_major() {
        // 90 deg about z: x axis -> y axis, so R21 = 1 and R12 = -1.
        let h = std::f64::consts::FRAC_PI_4;
        let p = pose_from_parts([1.0, 2.0, 3.0], [h.cos(), 0.0, 0.0, h.sin()]).unwrap();
        let t = Transform::from_pose(&p);
        assert!((t.elements[1] - 1.0).abs() < 1e-7); // R21
        assert!((t.elements[3] + 1.0).abs() < 1e-7); // R12
        assert_eq!(&t.elements[9..], &[1.0, 2.0, 3.0]);
        let back = t.to_pose().unwrap();
        assert!((back.rotation.angle_to(&p.rotation)) < 1e-6);
        let mut skew = t;
        skew.elements[0] = 2.0;
        assert!(skew.to_pose().is_err());
    }
}
