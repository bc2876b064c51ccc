//! PLUS / IGSIO sequence files (`.igs.mha`, `.seq.mha`, `.igs.nrrd`): import tracking data as a recording, export recordings and corrected streams.
//!
//! Format notes: `docs/protocols/plus-sequence-file.md`. Tracking only: the
//! header's per-frame fields `Seq_Frame<i>_<Name>Transform` (16 numbers, a
//! 4x4 row-major matrix, translation in mm), `<Name>TransformStatus`
//! (anything but `OK` means "do not use the matrix") and `Timestamp`
//! (seconds) are read; image data after the header is ignored. A transform
//! `AToB` maps A coordinates to B coordinates, i.e. it is emcal's `a_in_b`.
//!
//! Frames may carry different sets of transforms (a frame without a given
//! transform yields no sample for that tool), which is what makes export ->
//! import of an interleaved recording lossless.

use crate::core::pose::Pose;
use crate::core::sample::{Recording, Sample, Tool};
use crate::io::{FormatError, LineReader};
use nalgebra::{Matrix3, Rotation3, Translation3, UnitQuaternion};
use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::io::Read;
use std::path::{Path, PathBuf};

/// Largest deviation of a rotation's singular values from 1 accepted before
/// orthonormalising (PLUS prints 6-16 significant digits).
pub const RIGID_TOLERANCE: f64 = 1e-2;

/// One transform of one frame.
#[derive(Debug, Clone, PartialEq)]
pub struct SequenceTransform {
    /// Transform name without the `Transform` suffix, e.g. `StylusToTracker`.
    pub name: String,
    /// Row-major 4x4.
    pub matrix: [f64; 16],
    /// `OK`, `MISSING`, `INVALID`, ... (trimmed, as written).
    pub status: String,
    /// 1-based line of the matrix in the file (0 for frames built in memory).
    pub line: usize,
}

impl SequenceTransform {
    pub fn is_ok(&self) -> bool {
        self.status.eq_ignore_ascii_case("OK")
    }
}

/// One frame: a timestamp and the transforms valid at that instant.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct SequenceFrame {
    pub timestamp_s: f64,
    /// `FrameNumber` field (the tracker's frame counter), if present.
    pub frame_number: Option<u64>,
    pub transforms: Vec<SequenceTransform>,
    /// Other per-frame fields written back on export (name, value).
    pub extra: Vec<(String, String)>,
    /// 1-based line of the frame's first field.
    pub line: usize,
}

/// A tracking-only sequence.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Sequence {
    pub frames: Vec<SequenceFrame>,
}

impl Sequence {
    /// Names of all transforms, in order of first appearance.
    pub fn transform_names(&self) -> Vec<String> {
        let mut names: Vec<String> = Vec::new();
        for f in &self.frames {
            for t in &f.transforms {
                if !names.iter().any(|n| n.eq_ignore_ascii_case(&t.name)) {
                    names.push(t.name.clone());
                }
            }
        }
        names
    }
}

/// Default PLUS names of emcal's tools, used by export and by import
/// when no mapping is given.
pub fn default_transform_name(tool: Tool) -> &'static str {
    match tool {
        Tool::Stylus => "StylusToTracker",
        Tool::Generator => "GeneratorToTracker",
        Tool::Receiver => "ReceiverToTransmitter",
        Tool::Witness => "WitnessToTransmitter",
    }
}

#[derive(Default)]
struct RawFrame {
    index: usize,
    line: usize,
    timestamp: Option<(String, usize)>,
    frame_number: Option<(String, usize)>,
    transforms: BTreeMap<String, (String, String, usize)>,
    statuses: BTreeMap<String, (String, usize)>,
    extra: Vec<(String, String)>,
}

/// Read a `.mha` / `.mhd` (header only) or `.nrrd` sequence file.
pub fn read_sequence(path: &Path) -> Result<Sequence, FormatError> {
    let frames = SequenceReader::open(path)?.collect::<Result<Vec<_>, _>>()?;
    Ok(Sequence { frames })
}

/// Parse the bytes of a sequence file (`path` is for messages).
pub fn parse_sequence(bytes: &[u8], path: &Path) -> Result<Sequence, FormatError> {
    let frames = SequenceReader::new(bytes, path).collect::<Result<Vec<_>, _>>()?;
    Ok(Sequence { frames })
}

/// Streaming reader of a sequence file's header: the frames one by one, in
/// constant memory (one frame's fields at a time; the image data after the
/// header is never read). Frames must come in index order with each
/// frame's fields together, as PLUS writes them. After the first error the
/// iterator ends; checks that need the whole header (the declared frame
/// count, its end) come as the last item.
pub struct SequenceReader<R: Read> {
    lines: LineReader<R>,
    path: PathBuf,
    nrrd: Option<bool>,
    line_no: usize,
    first_field: bool,
    current: Option<RawFrame>,
    /// Index the next new frame must have.
    next_index: usize,
    dim_frames: Option<(usize, usize)>,
    header_ended: bool,
    done: bool,
}

impl SequenceReader<std::fs::File> {
    /// Open a sequence file.
    pub fn open(path: &Path) -> Result<Self, FormatError> {
        let f = std::fs::File::open(path)
            .map_err(|e| FormatError::new(path, None, format!("cannot read: {e}")))?;
        Ok(Self::new(f, path))
    }
}

impl<R: Read> SequenceReader<R> {
    /// Read from `input`; `path` is for messages.
    pub fn new(input: R, path: &Path) -> Self {
        Self {
            lines: LineReader::new(input, 256 * 1024),
            path: path.to_path_buf(),
            nrrd: None,
            line_no: 0,
            first_field: true,
            current: None,
            next_index: 0,
            dim_frames: None,
            header_ended: false,
            done: false,
        }
    }

    fn err(&self, line: Option<usize>, m: String) -> FormatError {
        FormatError::new(&self.path, line, m)
    }

    /// Read header lines until a frame is complete (`Some`), or the header
    /// ends (`None`).
    fn next_frame(&mut self) -> Result<Option<SequenceFrame>, FormatError> {
        loop {
            let line_no = self.line_no + 1;
            let raw = match self.lines.next_line() {
                Ok(Some(raw)) => raw,
                Ok(None) => {
                    let nrrd = self.nrrd == Some(true);
                    return Err(FormatError::new(
                        &self.path,
                        Some(self.line_no),
                        if nrrd {
                            "NRRD header does not end with an empty line (file truncated?)"
                        } else {
                            "no ElementDataFile line at the end of the header (file truncated?)"
                        },
                    ));
                }
                Err(e) => {
                    return Err(FormatError::new(
                        &self.path,
                        Some(line_no),
                        format!("cannot read: {e}"),
                    ));
                }
            };
            self.line_no = line_no;
            let nrrd = *self.nrrd.get_or_insert_with(|| raw.starts_with(b"NRRD"));
            let text = String::from_utf8_lossy(raw);
            let text = text.trim_end_matches('\r');
            let (key, value) = if nrrd {
                if line_no == 1 {
                    continue; // NRRD000x magic
                }
                if text.trim().is_empty() {
                    return Ok(None);
                }
                if text.starts_with('#') {
                    continue;
                }
                if let Some(k) = text.find(":=") {
                    (text[..k].trim(), text[k + 2..].trim())
                } else if let Some(k) = text.find(':') {
                    (text[..k].trim(), text[k + 1..].trim())
                } else {
                    return Err(FormatError::new(
                        &self.path,
                        Some(line_no),
                        format!("NRRD header line without ':' ({text:?})"),
                    ));
                }
            } else {
                let Some(k) = text.find('=') else {
                    if text.trim().is_empty() {
                        continue;
                    }
                    return Err(FormatError::new(
                        &self.path,
                        Some(line_no),
                        format!("header line without '=' ({text:?})"),
                    ));
                };
                (text[..k].trim(), text[k + 1..].trim())
            };
            if !nrrd && self.first_field {
                self.first_field = false;
                if !key.eq_ignore_ascii_case("ObjectType") {
                    return Err(FormatError::new(
                        &self.path,
                        Some(line_no),
                        "not a MetaImage sequence file: the first field must be ObjectType",
                    ));
                }
            }
            let lower = key.to_ascii_lowercase();
            if !nrrd && lower == "elementdatafile" {
                return Ok(None);
            }
            if lower == "dimsize" || lower == "sizes" {
                let last = value.split_whitespace().last().unwrap_or("");
                let n = last.parse::<usize>().map_err(|_| {
                    FormatError::new(
                        &self.path,
                        Some(line_no),
                        format!("{key}: frame count {last:?} is not a number"),
                    )
                })?;
                self.dim_frames = Some((n, line_no));
                continue;
            }
            let Some(rest) = lower.strip_prefix("seq_frame").map(|_| &key[9..]) else {
                continue;
            };
            let Some(us) = rest.find('_') else {
                return Err(FormatError::new(
                    &self.path,
                    Some(line_no),
                    format!("frame field {key:?} has no '_' after the index"),
                ));
            };
            let index: usize = rest[..us].parse().map_err(|_| {
                FormatError::new(
                    &self.path,
                    Some(line_no),
                    format!("frame index {:?} is not a number", &rest[..us]),
                )
            })?;
            let field = &rest[us + 1..];
            let (field, value) = (field.to_string(), value.to_string());
            let mut finished = None;
            let same = self.current.as_ref().is_some_and(|f| f.index == index);
            if !same {
                if index != self.next_index {
                    return Err(if index < self.next_index {
                        FormatError::new(
                            &self.path,
                            Some(line_no),
                            format!(
                                "a field of frame {index} after frame {} began; frames must be written \
                                 in order, each frame's fields together",
                                self.next_index - 1
                            ),
                        )
                    } else {
                        FormatError::new(
                            &self.path,
                            Some(line_no),
                            format!("frame {} is missing (next is {index})", self.next_index),
                        )
                    });
                }
                self.next_index = index + 1;
                finished = self.current.replace(RawFrame {
                    index,
                    line: line_no,
                    ..Default::default()
                });
            }
            if let Some(f) = self.current.as_mut() {
                add_field(f, &field, value, line_no);
            }
            if let Some(f) = finished {
                return self.finish_frame(f).map(Some);
            }
        }
    }

    /// Check and convert one frame's fields.
    fn finish_frame(&self, f: RawFrame) -> Result<SequenceFrame, FormatError> {
        let err = |line: usize, m: String| self.err(Some(line), m);
        let index = f.index;
        let (ts, ts_line) = f
            .timestamp
            .ok_or_else(|| err(f.line, format!("frame {index} has no Timestamp")))?;
        let timestamp_s =
            parse_f64(&ts).ok_or_else(|| err(ts_line, format!("timestamp {ts:?} is not a number")))?;
        let frame_number = match f.frame_number {
            None => None,
            Some((v, l)) => Some(
                v.parse::<u64>()
                    .map_err(|_| err(l, format!("FrameNumber {v:?} is not a whole number")))?,
            ),
        };
        let mut transforms = Vec::new();
        for (key, (name, value, line)) in f.transforms {
            let mut matrix = [0.0; 16];
            let mut k = 0;
            for tok in value.split_whitespace() {
                let v = parse_f64(tok)
                    .ok_or_else(|| err(line, format!("{name}Transform: {tok:?} is not a number")))?;
                if k < 16 {
                    matrix[k] = v;
                }
                k += 1;
            }
            if k != 16 {
                return Err(err(line, format!("{name}Transform has {k} numbers, expected 16")));
            }
            // No status field: invalid, as PLUS reads it (the matrix is not to be used).
            let status = f
                .statuses
                .get(&key)
                .map_or_else(|| MISSING_STATUS.to_string(), |(s, _)| s.clone());
            transforms.push(SequenceTransform {
                name,
                matrix,
                status,
                line,
            });
        }
        if let Some((name, (_, line))) = f
            .statuses
            .iter()
            .find(|(k, _)| !transforms.iter().any(|t| &t.name.to_ascii_lowercase() == *k))
        {
            return Err(err(
                *line,
                format!("frame {index}: status for {name} but no matrix"),
            ));
        }
        Ok(SequenceFrame {
            timestamp_s,
            frame_number,
            transforms,
            extra: f.extra,
            line: f.line,
        })
    }

    /// After the header's end: the last frame, then the frame-count check.
    fn finish(&mut self) -> Result<Option<SequenceFrame>, FormatError> {
        if let Some(f) = self.current.take() {
            return self.finish_frame(f).map(Some);
        }
        let n = self.next_index;
        if let Some((declared, line)) = self.dim_frames
            && declared != n
        {
            return Err(self.err(
                Some(line),
                format!("the header declares {declared} frames but {n} have fields"),
            ));
        }
        Ok(None)
    }
}

/// Status given to a transform whose file has no `...TransformStatus`.
pub const MISSING_STATUS: &str = "INVALID";

fn add_field(f: &mut RawFrame, field: &str, value: String, line_no: usize) {
    let fl = field.to_ascii_lowercase();
    if fl == "timestamp" {
        f.timestamp = Some((value, line_no));
    } else if fl == "framenumber" {
        f.frame_number = Some((value, line_no));
    } else if let Some(name) = fl
        .strip_suffix("transformstatus")
        .map(|_| &field[..field.len() - 15])
    {
        f.statuses.insert(name.to_ascii_lowercase(), (value, line_no));
    } else if let Some(name) = fl.strip_suffix("transform").map(|_| &field[..field.len() - 9]) {
        f.transforms
            .insert(name.to_ascii_lowercase(), (name.to_string(), value, line_no));
    } else if fl != "imagestatus" && fl != "status" {
        // Kept for export (e.g. UnfilteredTimestamp); image status is rewritten.
        f.extra.push((field.to_string(), value));
    }
}

impl<R: Read> Iterator for SequenceReader<R> {
    type Item = Result<SequenceFrame, FormatError>;

    fn next(&mut self) -> Option<Self::Item> {
        if self.done {
            return None;
        }
        let r = if self.header_ended {
            self.finish()
        } else {
            match self.next_frame() {
                Ok(Some(f)) => Ok(Some(f)),
                Ok(None) => {
                    self.header_ended = true;
                    self.finish()
                }
                Err(e) => Err(e),
            }
        };
        match r {
            Ok(Some(f)) => Some(Ok(f)),
            Ok(None) => {
                self.done = true;
                None
            }
            Err(e) => {
                self.done = true;
                Some(Err(e))
            }
        }
    }
}

fn parse_f64(s: &str) -> Option<f64> {
    s.trim().parse::<f64>().ok().filter(|v| v.is_finite())
}

/// The rigid pose of a row-major 4x4 matrix: the rotation is orthonormalised
/// (nearest rotation by SVD); matrices that are clearly not rigid (singular
/// values off by more than [`RIGID_TOLERANCE`], a reflection, a bad last row)
/// are rejected.
pub fn matrix_to_pose(m: &[f64; 16]) -> Result<Pose, String> {
    let last = [m[12], m[13], m[14], m[15]];
    if last
        .iter()
        .zip([0.0, 0.0, 0.0, 1.0])
        .any(|(a, b)| (a - b).abs() > 1e-6)
    {
        return Err(format!("last row is {last:?}, not [0 0 0 1]"));
    }
    let r = Matrix3::new(m[0], m[1], m[2], m[4], m[5], m[6], m[8], m[9], m[10]);
    let svd = r.svd(true, true);
    let (Some(u), Some(vt)) = (svd.u, svd.v_t) else {
        return Err("rotation could not be decomposed".into());
    };
    if let Some(s) = svd
        .singular_values
        .iter()
        .find(|s| (*s - 1.0).abs() > RIGID_TOLERANCE)
    {
        return Err(format!(
            "not a rotation (singular value {s:.4}; scaled or sheared)"
        ));
    }
    if r.determinant() < 0.0 {
        return Err("not a rotation (it is a reflection)".into());
    }
    let rot = Rotation3::from_matrix_unchecked(u * vt);
    Ok(Pose::from_parts(
        Translation3::new(m[3], m[7], m[11]),
        UnitQuaternion::from_rotation_matrix(&rot),
    ))
}

/// Row-major 4x4 of a pose.
pub fn pose_to_matrix(p: &Pose) -> [f64; 16] {
    let r = p.rotation.to_rotation_matrix();
    let r = r.matrix();
    let t = p.translation.vector;
    [
        r[(0, 0)],
        r[(0, 1)],
        r[(0, 2)],
        t.x,
        r[(1, 0)],
        r[(1, 1)],
        r[(1, 2)],
        t.y,
        r[(2, 0)],
        r[(2, 1)],
        r[(2, 2)],
        t.z,
        0.0,
        0.0,
        0.0,
        1.0,
    ]
}

/// Build a recording from a sequence: one sample per frame and mapped
/// transform present in it, stamped with the frame's timestamp; status other
/// than `OK` (or none) gives an invalid sample; `frame` is the frame's
/// `FrameNumber`. Every mapped name must occur in the file, and a mapped
/// transform's timestamps must not go backwards (a recording is in time
/// order; the error names the frame).
pub fn sequence_to_recording(
    seq: &Sequence,
    map: &[(String, Tool)],
    path: &Path,
) -> Result<Recording, FormatError> {
    let mut conv = FrameConverter::new(map, true, path);
    let mut rec = Recording::default();
    for (i, f) in seq.frames.iter().enumerate() {
        conv.convert(i, f, |s| {
            rec.samples.push(s);
            Ok(())
        })?;
    }
    conv.finish()?;
    Ok(rec)
}

/// Turns frames into samples one frame at a time (the import's streaming
/// core): `map` says which transform is which tool; with `all_required`
/// every mapped name must occur in the file, otherwise at least one.
pub struct FrameConverter<'a> {
    map: &'a [(String, Tool)],
    all_required: bool,
    path: &'a Path,
    found: Vec<bool>,
    /// Last timestamp and frame index per tool.
    last: [Option<(f64, usize)>; Tool::ALL.len()],
    /// Transform names seen (for messages; at most a few hundred kept).
    names: Vec<String>,
    /// Samples produced.
    pub samples: usize,
}

impl<'a> FrameConverter<'a> {
    pub fn new(map: &'a [(String, Tool)], all_required: bool, path: &'a Path) -> Self {
        Self {
            map,
            all_required,
            path,
            found: vec![false; map.len()],
            last: [None; Tool::ALL.len()],
            names: Vec::new(),
            samples: 0,
        }
    }

    /// The samples of frame `index`, handed to `emit` in map order.
    pub fn convert<E>(
        &mut self,
        index: usize,
        f: &SequenceFrame,
        mut emit: impl FnMut(Sample) -> Result<(), E>,
    ) -> Result<(), E>
    where
        E: From<FormatError>,
    {
        for t in &f.transforms {
            if self.names.len() < 256 && !self.names.iter().any(|n| n.eq_ignore_ascii_case(&t.name)) {
                self.names.push(t.name.clone());
            }
        }
        for (k, (name, tool)) in self.map.iter().enumerate() {
            let Some(t) = f.transforms.iter().find(|t| t.name.eq_ignore_ascii_case(name)) else {
                continue;
            };
            self.found[k] = true;
            let slot = &mut self.last[*tool as usize];
            if let Some((prev_t, prev_i)) = *slot
                && f.timestamp_s < prev_t
            {
                return Err(FormatError::new(
                    self.path,
                    Some(f.line),
                    format!(
                        "frame {index}: timestamp {} s goes backwards ({}Transform was at {prev_t} s in frame {prev_i}); \
                         emcal recordings are in time order: sort the file's frames by timestamp or split it",
                        f.timestamp_s, t.name
                    ),
                )
                .into());
            }
            *slot = Some((f.timestamp_s, index));
            let (valid, pose) = if t.is_ok() {
                let p = matrix_to_pose(&t.matrix).map_err(|m| {
                    FormatError::new(self.path, Some(t.line), format!("{}Transform: {m}", t.name))
                })?;
                (true, p)
            } else {
                (
                    false,
                    matrix_to_pose(&t.matrix).unwrap_or_else(|_| Pose::identity()),
                )
            };
            self.samples += 1;
            emit(Sample {
                device: tool.device(),
                tool: *tool,
                t_host_s: f.timestamp_s,
                valid,
                tool_in_device: pose,
                frame: f.frame_number,
            })?;
        }
        Ok(())
    }

    /// After the last frame: were the mapped names there?
    pub fn finish(&self) -> Result<(), FormatError> {
        let missing: Vec<&str> = self
            .map
            .iter()
            .zip(&self.found)
            .filter(|(_, f)| !**f)
            .map(|((n, _), _)| n.as_str())
            .collect();
        let none_found = !self.map.is_empty() && !self.found.iter().any(|f| *f);
        if (self.all_required && !missing.is_empty()) || none_found {
            let what = if self.all_required {
                format!(
                    "no transform {:?} in the file",
                    missing.first().copied().unwrap_or("")
                )
            } else {
                format!(
                    "none of the transforms {} in the file",
                    missing
                        .iter()
                        .map(|n| format!("{n:?}"))
                        .collect::<Vec<_>>()
                        .join(", ")
                )
            };
            return Err(FormatError::new(
                self.path,
                None,
                format!("{what} (it has: {})", self.names.join(", ")),
            ));
        }
        Ok(())
    }
}

/// Build a sequence from a recording: consecutive samples with the same
/// timestamp and frame counter (and distinct tools) share a frame. Invalid
/// samples get status `INVALID`. `names` gives each tool's transform name
/// ([`default_transform_name`] for tools not listed).
pub fn recording_to_sequence(rec: &Recording, names: &[(Tool, String)]) -> Sequence {
    let name_of = |tool: Tool| {
        names
            .iter()
            .find(|(t, _)| *t == tool)
            .map(|(_, n)| n.clone())
            .unwrap_or_else(|| default_transform_name(tool).to_string())
    };
    let mut seq = Sequence::default();
    let mut tools_in_frame: Vec<Tool> = Vec::new();
    for s in &rec.samples {
        let same = seq.frames.last().is_some_and(|f| {
            f.timestamp_s.to_bits() == s.t_host_s.to_bits()
                && f.frame_number == s.frame
                && !tools_in_frame.contains(&s.tool)
        });
        if !same {
            seq.frames.push(SequenceFrame {
                timestamp_s: s.t_host_s,
                frame_number: s.frame,
                ..Default::default()
            });
            tools_in_frame.clear();
        }
        tools_in_frame.push(s.tool);
        if let Some(f) = seq.frames.last_mut() {
            f.transforms.push(SequenceTransform {
                name: name_of(s.tool),
                matrix: pose_to_matrix(&s.tool_in_device),
                status: if s.valid { "OK".into() } else { "INVALID".into() },
                line: 0,
            });
        }
    }
    seq
}

fn fmt_num(v: f64) -> String {
    // Shortest representation that parses back to the same f64; -0 as 0.
    if v == 0.0 { "0".into() } else { format!("{v}") }
}

/// Text of a tracking-only `.igs.mha` (`nrrd = false`) or `.igs.nrrd`.
pub fn sequence_to_text(seq: &Sequence, nrrd: bool) -> String {
    let n = seq.frames.len();
    let mut s = String::new();
    let sep = if nrrd { ":=" } else { " = " };
    if nrrd {
        s.push_str("NRRD0004\n# Written by emcal: tracking-only PLUS sequence\n");
        let _ = write!(
            s,
            "type: unsigned char\ndimension: 3\nspace dimension: 2\nsizes: 0 0 {n}\nkinds: domain domain list\nencoding: raw\nendian: little\n"
        );
    } else {
        let _ = write!(
            s,
            "ObjectType = Image\nNDims = 3\nAnatomicalOrientation = RAI\nBinaryData = True\n\
             BinaryDataByteOrderMSB = False\nCenterOfRotation = 0 0 0\nCompressedData = False\n\
             DimSize = 0 0 {n}\nElementNumberOfChannels = 1\nElementSpacing = 1 1 1\n\
             ElementType = MET_OTHER\nKinds = domain domain list\nOffset = 0 0 0\n\
             TransformMatrix = 1 0 0 0 1 0 0 0 1\nUltrasoundImageOrientation = XX\nUltrasoundImageType = XX\n"
        );
    }
    for (i, f) in seq.frames.iter().enumerate() {
        let p = format!("Seq_Frame{i:04}_");
        if let Some(k) = f.frame_number {
            let _ = writeln!(s, "{p}FrameNumber{sep}{k}");
        }
        for (k, v) in &f.extra {
            let _ = writeln!(s, "{p}{k}{sep}{v}");
        }
        for t in &f.transforms {
            let m: Vec<String> = t.matrix.iter().map(|v| fmt_num(*v)).collect();
            let _ = writeln!(s, "{p}{}Transform{sep}{}", t.name, m.join(" "));
            let _ = writeln!(s, "{p}{}TransformStatus{sep}{}", t.name, t.status);
        }
        let _ = writeln!(s, "{p}Timestamp{sep}{}", fmt_num(f.timestamp_s));
        let _ = writeln!(s, "{p}ImageStatus{sep}INVALID");
    }
    if nrrd {
        s.push('\n');
    } else {
        s.push_str("ElementDataFile = LOCAL\n");
    }
    s
}

/// Write a sequence atomically; `.nrrd` paths get the NRRD form, anything
/// else MetaImage.
pub fn write_sequence(path: &Path, seq: &Sequence) -> std::io::Result<()> {
    let nrrd = path
        .file_name()
        .map(|n| n.to_string_lossy().to_ascii_lowercase().ends_with(".nrrd"))
        .unwrap_or(false);
    let text = sequence_to_text(seq, nrrd);
    crate::io::write_atomic(path, |w| w.write_all(text.as_bytes()))
}

/// Read a sequence file and import it with `map` (transform name -> tool).
pub fn import(path: &Path, map: &[(String, Tool)]) -> Result<Recording, FormatError> {
    let seq = read_sequence(path)?;
    sequence_to_recording(&seq, map, path)
}

/// Read a pose CSV (`t,valid,x,y,z,qw,qx,qy,qz`, optional `inside`, `#`
/// comments) as a one-transform sequence named `name`; `inside` is kept as
/// the per-frame field `<name>Inside`.
pub fn pose_csv_to_sequence(path: &Path, name: &str) -> Result<Sequence, FormatError> {
    let text = std::fs::read_to_string(path)
        .map_err(|e| FormatError::new(path, None, format!("cannot read: {e}")))?;
    let mut seq = Sequence::default();
    let mut header: Option<Vec<String>> = None;
    for (i, line) in text.lines().enumerate() {
        let ln = i + 1;
        let line = line.trim();
        if line.is_empty() || line.starts_with('#') {
            continue;
        }
        let cols: Vec<&str> = line.split(',').map(str::trim).collect();
        let Some(h) = &header else {
            let h: Vec<String> = cols.iter().map(|c| c.to_ascii_lowercase()).collect();
            let want = ["t", "valid", "x", "y", "z", "qw", "qx", "qy", "qz"];
            if h.len() < 9 || h[..9] != want {
                return Err(FormatError::new(
                    path,
                    Some(ln),
                    format!("expected header {}", want.join(",")),
                ));
            }
            header = Some(h);
            continue;
        };
        if cols.len() != h.len() {
            return Err(FormatError::new(
                path,
                Some(ln),
                format!("{} columns, expected {}", cols.len(), h.len()),
            ));
        }
        let mut v = [0.0; 9];
        for (k, c) in cols.iter().take(9).enumerate() {
            v[k] = parse_f64(c).ok_or_else(|| {
                FormatError::new(path, Some(ln), format!("column {}: {c:?} is not a number", h[k]))
            })?;
        }
        let valid = match cols[1] {
            "1" => true,
            "0" => false,
            other => {
                return Err(FormatError::new(
                    path,
                    Some(ln),
                    format!("valid must be 0 or 1, not {other:?}"),
                ));
            }
        };
        let pose = crate::core::pose::pose_from_parts([v[2], v[3], v[4]], [v[5], v[6], v[7], v[8]])
            .map_err(|e| FormatError::new(path, Some(ln), e.to_string()))?;
        let mut frame = SequenceFrame {
            timestamp_s: v[0],
            line: ln,
            ..Default::default()
        };
        if let Some(k) = h.iter().position(|c| c == "inside") {
            frame.extra.push((format!("{name}Inside"), cols[k].to_string()));
        }
        frame.transforms.push(SequenceTransform {
            name: name.to_string(),
            matrix: pose_to_matrix(&pose),
            status: if valid { "OK".into() } else { "INVALID".into() },
            line: ln,
        });
        seq.frames.push(frame);
    }
    if header.is_none() {
        return Err(FormatError::new(path, None, "empty file (no header)"));
    }
    Ok(seq)
}
