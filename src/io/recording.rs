//! Recording CSV (`device,tool,t,valid,x,y,z,qw,qx,qy,qz`, optional 12th
//! column `frame`): read with file/line errors, write atomically, and append
//! sample by sample (the crash-safe raw log of a live session).
//!
//! Rules of the format (see `docs/FORMATS.md`):
//! - lines starting with `#` and blank lines are skipped anywhere;
//! - the first other line is the header, exactly [`HEADER`] or
//!   [`HEADER_WITH_FRAME`];
//! - `device` is `magnetic` or `optical`, `tool` is `receiver` (magnetic) or
//!   `generator` / `stylus` (optical); `t` is the host time in seconds,
//!   `valid` is `1` or `0`, position in mm, unit quaternion scalar-first;
//! - a valid row must hold finite numbers and a quaternion within 0.1 of unit
//!   norm (it is renormalised); an invalid row may hold NaN or zeros, its
//!   pose is then ignored and stored as the identity;
//! - timestamps never go backwards within one tool's stream;
//! - `frame` (device frame counter) may be empty on rows that have none.
//!
//! Numbers are written with Rust's shortest round-trip formatting, so a
//! written file reads back to the very same `f64`s.

use crate::core::pose::{Pose, PoseError};
use crate::core::sample::{Device, Recording, Sample, Tool};
use crate::io::FormatError;
use crate::io::numtext::{FieldCursor, plain_line, push_f64, push_u64, split_fields};
use crate::io::pose_csv::push_pose;
use nalgebra::{Isometry3, Quaternion, Translation3, UnitQuaternion};
use std::io::Write;
use std::path::{Path, PathBuf};

/// The header line of a recording CSV.
pub const HEADER: &str = "device,tool,t,valid,x,y,z,qw,qx,qy,qz";
/// The header line of a recording CSV that carries device frame counters.
pub const HEADER_WITH_FRAME: &str = "device,tool,t,valid,x,y,z,qw,qx,qy,qz,frame";

/// Read a whole recording CSV (comments `#`, blank lines allowed). A large
/// file is read in parts on one thread per core (`read_in_parts`); any
/// fault sends it through the careful whole-file parse, which names the
/// first bad line.
pub fn read_recording(path: &Path) -> Result<Recording, FormatError> {
    if let Some(r) = read_in_parts(path) {
        return Ok(r);
    }
    let bytes =
        crate::io::read_whole(path).map_err(|e| FormatError::new(path, None, format!("cannot read: {e}")))?;
    let text = std::str::from_utf8(&bytes).map_err(|e| {
        let line = bytes[..e.valid_up_to()].iter().filter(|&&b| b == b'\n').count() + 1;
        FormatError::new(path, Some(line), "not valid UTF-8 text")
    })?;
    parse_recording(text, path)
}

/// Parse recording CSV text; `path` is only used in error messages.
///
/// Large texts are parsed on one thread per core (each a part of the rows,
/// split at line breaks), then the timestamps are checked in file order; if anything
/// is wrong, the text is parsed again in order, so the error reported is
/// always the first one in the file, with its line.
pub fn parse_recording(text: &str, path: &Path) -> Result<Recording, FormatError> {
    // a byte-order mark (spreadsheet exports) is not part of the header
    let text = text.strip_prefix('\u{feff}').unwrap_or(text);
    let (with_frame, body) = match split_header(text) {
        Some(Ok(h)) => h,
        // header errors: the sequential parser words them
        _ => return parse_sequential(text, path),
    };
    let threads = std::thread::available_parallelism().map_or(2, |n| n.get().clamp(1, 8));
    if body.len() < PARALLEL_MIN_BYTES || threads < 2 {
        return parse_sequential(text, path);
    }
    // one part per core, each cut after a line break
    let mut parts = Vec::with_capacity(threads);
    let mut rest = body;
    for k in (1..=threads).rev() {
        let want = rest.len() / k;
        let cut = memchr::memchr(b'\n', &rest.as_bytes()[want..]).map_or(rest.len(), |i| want + i + 1);
        let (part, after) = rest.split_at(cut);
        parts.push(part);
        rest = after;
    }
    let results: Vec<Option<Vec<Sample>>> = std::thread::scope(|s| {
        let handles: Vec<_> = parts[1..]
            .iter()
            .map(|part| s.spawn(move || parse_rows_unchecked(part, with_frame)))
            .collect();
        let first = parse_rows_unchecked(parts[0], with_frame);
        std::iter::once(first)
            .chain(handles.into_iter().map(|h| h.join().unwrap_or(None)))
            .collect()
    });
    let Some(mut parsed) = results.into_iter().collect::<Option<Vec<_>>>() else {
        return parse_sequential(text, path);
    };
    // the first part grows in place (a large block is remapped, not copied)
    let mut all = std::mem::take(&mut parsed[0]);
    all.reserve_exact(parsed[1..].iter().map(Vec::len).sum());
    for p in &parsed[1..] {
        all.extend_from_slice(p);
    }
    drop(parsed);
    if timestamps_monotonic(&all) {
        return Ok(Recording { samples: all });
    }
    parse_sequential(text, path)
}

/// Bodies smaller than this are parsed on one thread.
const PARALLEL_MIN_BYTES: usize = 4 << 20;

/// Bytes read to find the header before a large file is read in parts.
const HEAD_BYTES: usize = 64 * 1024;

/// A large file read and parsed in parts, one thread per core, each part
/// read by its own thread (the copy from the page cache and the page
/// faults, 60% of the time of reading a recording on one thread, run in
/// parallel too; measured). `None` whenever anything is unusual (a small
/// file, a read error, a bad header or row, a line longer than a part,
/// timestamps going backwards): the caller then reads the whole file the
/// careful way, which words the error.
fn read_in_parts(path: &Path) -> Option<Recording> {
    let threads = std::thread::available_parallelism().map_or(2, |n| n.get().clamp(1, 8));
    read_in_parts_with(path, threads, 2 * PARALLEL_MIN_BYTES)
}

/// [`read_in_parts`] with `threads` parts, for files of at least `min_len`
/// bytes (and [`HEAD_BYTES`]).
#[cfg(unix)]
fn read_in_parts_with(path: &Path, threads: usize, min_len: usize) -> Option<Recording> {
    use std::os::unix::fs::FileExt;
    let file = std::fs::File::open(path).ok()?;
    let len = usize::try_from(file.metadata().ok()?.len()).ok()?;
    if threads < 2 || len < min_len.max(HEAD_BYTES) {
        return None;
    }
    // the header, from the first bytes
    let mut head = vec![0u8; HEAD_BYTES];
    file.read_exact_at(&mut head, 0).ok()?;
    let lines_end = memchr::memrchr(b'\n', &head)? + 1;
    let head = std::str::from_utf8(&head[..lines_end]).ok()?;
    let text = head.strip_prefix('\u{feff}').unwrap_or(head);
    let (with_frame, rest) = split_header(text).and_then(Result::ok)?;
    let body_start = lines_end - rest.len();
    // parts of the body, each cut anywhere; a part's lines are those that
    // start in it, so the line across each cut is put together afterwards
    let cuts: Vec<usize> = (0..=threads)
        .map(|k| body_start + (len - body_start) * k / threads)
        .collect();
    let parts: Vec<Option<Part>> = std::thread::scope(|s| {
        let handles: Vec<_> = (0..threads)
            .map(|k| {
                let (file, from, to) = (&file, cuts[k], cuts[k + 1]);
                s.spawn(move || read_part(file, from, to, k == 0, with_frame))
            })
            .collect();
        handles.into_iter().map(|h| h.join().ok().flatten()).collect()
    });
    let mut parts: Vec<Part> = parts.into_iter().collect::<Option<_>>()?;
    // the first part's rows grow in place (a large block is remapped, not copied)
    let mut all = std::mem::take(&mut parts[0].samples);
    all.reserve_exact(parts[1..].iter().map(|p| p.samples.len() + 1).sum());
    for k in 0..parts.len() {
        if k > 0 {
            all.extend_from_slice(&parts[k].samples);
        }
        // the line across the next cut: this part's tail and the next one's head
        let mut across = parts[k].bytes[parts[k].tail..].to_vec();
        if let Some(next) = parts.get(k + 1) {
            across.extend_from_slice(&next.bytes[..next.head]);
        }
        let across = std::str::from_utf8(&across).ok()?;
        all.extend(parse_rows_unchecked(across, with_frame)?);
    }
    drop(parts);
    timestamps_monotonic(&all).then_some(Recording { samples: all })
}

#[cfg(not(unix))]
fn read_in_parts_with(_path: &Path, _threads: usize, _min_len: usize) -> Option<Recording> {
    None
}

/// One part of a file read by [`read_in_parts`]: its bytes, where its first
/// whole line starts (`head`, 0 at the start of the body) and its last one
/// ends (`tail`), and the rows in between.
struct Part {
    bytes: Vec<u8>,
    head: usize,
    tail: usize,
    samples: Vec<Sample>,
}

#[cfg(unix)]
fn read_part(file: &std::fs::File, from: usize, to: usize, first: bool, with_frame: bool) -> Option<Part> {
    use std::os::unix::fs::FileExt;
    let mut bytes = Vec::new();
    bytes.try_reserve_exact(to - from).ok()?;
    crate::io::advise_huge_pages(&mut bytes);
    bytes.resize(to - from, 0);
    file.read_exact_at(&mut bytes, from as u64).ok()?;
    let head = if first {
        0
    } else {
        memchr::memchr(b'\n', &bytes)? + 1
    };
    let tail = memchr::memrchr(b'\n', &bytes).map_or(0, |k| k + 1).max(head);
    // (whole lines: the cuts between them are character boundaries)
    let text = std::str::from_utf8(&bytes[head..tail]).ok()?;
    let samples = parse_rows_unchecked(text, with_frame)?;
    Some(Part {
        bytes,
        head,
        tail,
        samples,
    })
}

/// The header (`with_frame`) and the text after its line; `None` for an
/// empty file, `Some(Err)` for a bad header.
fn split_header(text: &str) -> Option<Result<(bool, &str), ()>> {
    let mut rest = text;
    while !rest.is_empty() {
        let (line, after) = match rest.find('\n') {
            Some(k) => (&rest[..k], &rest[k + 1..]),
            None => (rest, ""),
        };
        rest = after;
        let l = line.trim();
        if l.is_empty() || l.starts_with('#') {
            continue;
        }
        let compact = crate::io::numtext::compact_header(l);
        return Some(match compact.as_str() {
            HEADER => Ok((false, rest)),
            HEADER_WITH_FRAME => Ok((true, rest)),
            _ => Err(()),
        });
    }
    None
}

/// Parse data rows without line numbers (the fast path); `None` on any
/// error (the caller then finds it with [`parse_sequential`]).
fn parse_rows_unchecked(body: &str, with_frame: bool) -> Option<Vec<Sample>> {
    let mut samples = Vec::with_capacity(body.len() / 70);
    let bytes = body.as_bytes();
    let mut start = 0;
    while start < bytes.len() {
        let end = memchr::memchr(b'\n', &bytes[start..]).map_or(bytes.len(), |k| start + k);
        let raw = &bytes[start..end];
        // (`\n` is a char boundary: these slices are text)
        let line = &body[start..end];
        start = end + 1;
        if let Some(s) = plain_line(raw).and_then(|l| parse_row_fast(l, with_frame)) {
            samples.push(s);
            continue;
        }
        let l = line.trim();
        if l.is_empty() || l.starts_with('#') {
            continue;
        }
        samples.push(parse_row(l, with_frame).ok()?);
    }
    Some(samples)
}

/// Timestamps never go backwards within one tool's stream.
fn timestamps_monotonic(samples: &[Sample]) -> bool {
    let mut last_t = [f64::NEG_INFINITY; Tool::ALL.len()];
    samples.iter().all(|s| {
        let slot = &mut last_t[s.tool as usize];
        let ok = s.t_host_s >= *slot;
        *slot = s.t_host_s;
        ok
    })
}

/// Parse one data row (trimmed, not a comment).
fn parse_row(l: &str, with_frame: bool) -> Result<Sample, String> {
    match parse_row_fast(l.as_bytes(), with_frame) {
        Some(s) => Ok(s),
        None => parse_row_checked(l, with_frame),
    }
}

/// The fast path of [`parse_row`]: a well-formed row read field by field
/// without splitting the line first, or None for anything unusual (then
/// [`parse_row_checked`] decides, with its message). Where it gives a
/// sample, it is the one `parse_row_checked` gives (tested).
#[inline]
fn parse_row_fast(l: &[u8], with_frame: bool) -> Option<Sample> {
    let (device, tool, rest) = if let Some(r) = l.strip_prefix(b"magnetic,receiver,") {
        (Device::Magnetic, Tool::Receiver, r)
    } else if let Some(r) = l.strip_prefix(b"optical,stylus,") {
        (Device::Optical, Tool::Stylus, r)
    } else if let Some(r) = l.strip_prefix(b"optical,generator,") {
        (Device::Optical, Tool::Generator, r)
    } else {
        return None;
    };
    let mut f = FieldCursor::new(rest);
    let t_host_s = f.number()?;
    if !t_host_s.is_finite() {
        return None;
    }
    let valid = f.flag()?;
    let mut v = [0.0; 7];
    for x in &mut v {
        *x = f.number()?;
    }
    // (invalid rows, non-finite values, quaternions far from unit: the
    // careful path)
    let tool_in_device = pose_from_values(&v).ok()?;
    let frame = if with_frame {
        match f.text()? {
            "" => None,
            s => Some(s.parse::<u64>().ok()?),
        }
    } else {
        None
    };
    f.finished().then_some(Sample {
        device,
        tool,
        t_host_s,
        valid,
        tool_in_device,
        frame,
    })
}

/// The careful parser of a data row: every field split out and checked,
/// the first fault named.
fn parse_row_checked(l: &str, with_frame: bool) -> Result<Sample, String> {
    let n_fields = if with_frame { 12 } else { 11 };
    let mut f = [""; 12];
    let count = split_fields(l, &mut f);
    if count != n_fields {
        return Err(format!("expected {n_fields} fields, found {count}"));
    }
    let device = match f[0] {
        "magnetic" => Device::Magnetic,
        "optical" => Device::Optical,
        other => return Err(format!("unknown device `{other}` (magnetic or optical)")),
    };
    let tool = match f[1] {
        "receiver" => Tool::Receiver,
        "generator" => Tool::Generator,
        "stylus" => Tool::Stylus,
        "witness" => Tool::Witness,
        other => return Err(format!("unknown tool `{other}` ({})", Tool::NAMES)),
    };
    if tool.device() != device {
        return Err(format!(
            "tool `{}` belongs to device `{}`, not `{}`",
            tool.as_str(),
            tool.device().as_str(),
            device.as_str()
        ));
    }
    let t = parse_f64(f[2]).map_err(|m| format!("column t: {m}"))?;
    if !t.is_finite() {
        return Err(format!("column t: timestamp `{}` is not finite", f[2]));
    }
    let valid = parse_valid(f[3])?;
    let tool_in_device = parse_pose(&f[4..11], valid)?;
    let frame = if with_frame && !f[11].is_empty() {
        Some(
            f[11]
                .parse::<u64>()
                .map_err(|_| format!("column frame: `{}` is not a frame counter", f[11]))?,
        )
    } else {
        None
    };
    Ok(Sample {
        device,
        tool,
        t_host_s: t,
        valid,
        tool_in_device,
        frame,
    })
}

/// The reference parser: in file order, the first error with its line.
fn parse_sequential(text: &str, path: &Path) -> Result<Recording, FormatError> {
    let err = |line: usize, msg: String| FormatError::new(path, Some(line), msg);
    let mut lines = text.lines().enumerate().map(|(i, l)| (i + 1, l));
    let mut with_frame = None;
    for (n, line) in lines.by_ref() {
        let l = line.trim();
        if l.is_empty() || l.starts_with('#') {
            continue;
        }
        let compact = crate::io::numtext::compact_header(l);
        with_frame = match compact.as_str() {
            HEADER => Some(false),
            HEADER_WITH_FRAME => Some(true),
            _ => {
                return Err(err(
                    n,
                    format!("expected the header `{HEADER}` (optionally `,frame`), found `{l}`"),
                ));
            }
        };
        break;
    }
    let Some(with_frame) = with_frame else {
        return Err(FormatError::new(
            path,
            None,
            format!("empty file: no header `{HEADER}`"),
        ));
    };
    // (upper bound on rows: one per line)
    let mut samples = Vec::with_capacity(text.len() / 80);
    let mut last_t = [f64::NEG_INFINITY; Tool::ALL.len()];
    for (n, line) in lines {
        let l = line.trim();
        if l.is_empty() || l.starts_with('#') {
            continue;
        }
        let s = parse_row(l, with_frame).map_err(|m| err(n, m))?;
        let slot = s.tool as usize;
        if s.t_host_s < last_t[slot] {
            return Err(err(
                n,
                format!(
                    "timestamp {} s goes backwards in the {} stream (previous {} s)",
                    s.t_host_s,
                    s.tool.as_str(),
                    last_t[slot]
                ),
            ));
        }
        last_t[slot] = s.t_host_s;
        samples.push(s);
    }
    Ok(Recording { samples })
}

/// Parse a number; the message names the offending text.
pub(crate) fn parse_f64(s: &str) -> Result<f64, String> {
    crate::io::numtext::parse_f64(s).map_err(|_| format!("`{s}` is not a number"))
}

/// Parse the `valid` column (`1` / `0`).
pub(crate) fn parse_valid(s: &str) -> Result<bool, String> {
    match s {
        "1" => Ok(true),
        "0" => Ok(false),
        other => Err(format!("column valid: `{other}` is not 1 or 0")),
    }
}

const POSE_COLUMNS: [&str; 7] = ["x", "y", "z", "qw", "qx", "qy", "qz"];

/// Parse the seven pose columns `x,y,z,qw,qx,qy,qz`. A valid row must be
/// finite with a near-unit quaternion; an invalid row may carry NaN, zeros
/// or empty fields, and then gets the identity (or its pose, if well formed).
pub(crate) fn parse_pose(f: &[&str], valid: bool) -> Result<Pose, String> {
    let mut v = [0.0f64; 7];
    for (i, s) in f.iter().enumerate().take(7) {
        if !valid && s.is_empty() {
            v[i] = f64::NAN;
            continue;
        }
        v[i] = parse_f64(s).map_err(|m| format!("column {}: {m}", POSE_COLUMNS[i]))?;
        if valid && !v[i].is_finite() {
            return Err(format!(
                "column {}: `{s}` is not finite in a valid row",
                POSE_COLUMNS[i]
            ));
        }
    }
    match pose_from_values(&v) {
        Ok(p) => Ok(p),
        Err(_) if !valid => Ok(Pose::identity()),
        Err(PoseError::NotUnit(n)) => Err(format!("quaternion norm {n:.4} is too far from 1 in a valid row")),
        Err(PoseError::NonFinite) => Err("pose has a non-finite value".into()),
    }
}

/// Like `pose_from_parts`, but a quaternion already unit to within rounding
/// is kept bit for bit (so written files read back exactly).
pub(crate) fn pose_from_values(v: &[f64; 7]) -> Result<Pose, PoseError> {
    if v.iter().any(|x| !x.is_finite()) {
        return Err(PoseError::NonFinite);
    }
    let q = Quaternion::new(v[3], v[4], v[5], v[6]);
    let n = q.norm();
    if (n - 1.0).abs() > 0.1 {
        return Err(PoseError::NotUnit(n));
    }
    let rotation = if (n - 1.0).abs() <= 8.0 * f64::EPSILON {
        UnitQuaternion::new_unchecked(q)
    } else {
        UnitQuaternion::from_quaternion(q)
    };
    Ok(Isometry3::from_parts(
        Translation3::new(v[0], v[1], v[2]),
        rotation,
    ))
}

/// Append one recording row (and its line break).
fn push_row(out: &mut Vec<u8>, s: &Sample, with_frame: bool) {
    out.extend_from_slice(s.device.as_str().as_bytes());
    out.push(b',');
    out.extend_from_slice(s.tool.as_str().as_bytes());
    out.push(b',');
    push_f64(out, s.t_host_s);
    out.extend_from_slice(if s.valid { b",1" } else { b",0" });
    push_pose(out, &s.tool_in_device);
    if with_frame {
        out.push(b',');
        if let Some(f) = s.frame {
            push_u64(out, f);
        }
    }
    out.push(b'\n');
}

/// Write a recording to any writer; the `frame` column is written when any
/// sample has a frame counter.
pub fn write_recording_to(w: &mut dyn Write, recording: &Recording) -> std::io::Result<()> {
    let with_frame = recording.samples.iter().any(|s| s.frame.is_some());
    let mut buf = Vec::with_capacity(256 * 1024 + 1024);
    buf.extend_from_slice(if with_frame { HEADER_WITH_FRAME } else { HEADER }.as_bytes());
    buf.push(b'\n');
    for s in &recording.samples {
        push_row(&mut buf, s, with_frame);
        if buf.len() >= 256 * 1024 {
            w.write_all(&buf)?;
            buf.clear();
        }
    }
    w.write_all(&buf)
}

/// Streaming writer of a recording CSV to any writer (e.g. inside
/// [`crate::io::write_atomic`]): rows are formatted into one reused buffer
/// and handed on in large blocks. The `frame` column is always present
/// (empty where a sample has none), since the rows are not known ahead.
pub struct RecordingCsvWriter<W: Write> {
    out: W,
    buf: Vec<u8>,
}

impl<W: Write> RecordingCsvWriter<W> {
    /// Start the file (writes the header).
    pub fn new(out: W) -> std::io::Result<Self> {
        let mut buf = Vec::with_capacity(256 * 1024 + 1024);
        buf.extend_from_slice(HEADER_WITH_FRAME.as_bytes());
        buf.push(b'\n');
        Ok(Self { out, buf })
    }

    pub fn write(&mut self, s: &Sample) -> std::io::Result<()> {
        push_row(&mut self.buf, s, true);
        if self.buf.len() >= 256 * 1024 {
            self.out.write_all(&self.buf)?;
            self.buf.clear();
        }
        Ok(())
    }

    /// Write what is buffered and flush.
    pub fn finish(mut self) -> std::io::Result<()> {
        self.out.write_all(&self.buf)?;
        self.out.flush()
    }
}

/// Write a whole recording atomically.
pub fn write_recording(path: &Path, recording: &Recording) -> std::io::Result<()> {
    crate::io::write_atomic(path, |w| write_recording_to(w, recording))
}

/// Appends samples to a recording file as they arrive (flushed on every
/// `append`), so a crash or an unplugged device loses nothing received.
///
/// The file always carries the `frame` column (empty where a sample has no
/// frame counter), since later samples may have one.
pub struct RecordingWriter {
    file: std::fs::File,
    path: PathBuf,
    buf: Vec<u8>,
    rows: usize,
}

impl RecordingWriter {
    /// Create (truncate) `path` and write the header.
    pub fn create(path: &Path) -> std::io::Result<Self> {
        Self::with_file(path, std::fs::File::create(path)?)
    }

    /// Create `path`, which must not exist yet (an existing recording is
    /// never replaced by accident: `AlreadyExists`).
    pub fn create_new(path: &Path) -> std::io::Result<Self> {
        let file = std::fs::OpenOptions::new()
            .write(true)
            .create_new(true)
            .open(path)?;
        Self::with_file(path, file)
    }

    fn with_file(path: &Path, mut file: std::fs::File) -> std::io::Result<Self> {
        file.write_all(format!("{HEADER_WITH_FRAME}\n").as_bytes())?;
        file.flush()?;
        Ok(Self {
            file,
            path: path.to_path_buf(),
            buf: Vec::with_capacity(4096),
            rows: 0,
        })
    }

    /// Append and flush (one `write` system call per call: the rows are in
    /// the operating system's hands when this returns).
    pub fn append(&mut self, samples: &[Sample]) -> std::io::Result<()> {
        if samples.is_empty() {
            return Ok(());
        }
        self.buf.clear();
        for s in samples {
            push_row(&mut self.buf, s, true);
        }
        self.file.write_all(&self.buf)?;
        self.file.flush()?;
        self.rows += samples.len();
        Ok(())
    }

    /// Force the data onto the disk (survives a power cut, not just a crash).
    pub fn sync(&mut self) -> std::io::Result<()> {
        self.file.sync_data()
    }

    /// Rows appended so far.
    pub fn rows(&self) -> usize {
        self.rows
    }

    pub fn path(&self) -> &Path {
        &self.path
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::core::pose::pose_from_parts;

    #[test]
    fn parses_a_hand_written_file() {
        let text = "# a comment\n\ndevice,tool,t,valid,x,y,z,qw,qx,qy,qz\n\
                    magnetic,receiver,0.5,1,1,2,3,1,0,0,0\n\
                    optical,stylus,0.25,0,nan,nan,nan,nan,nan,nan,nan\n\
                    # mid comment\n\
                    optical,generator,0.3,1,-1.5,0,10,0,0,0,1.02\n";
        let rec = parse_recording(text, Path::new("x.csv")).unwrap();
        assert_eq!(rec.samples.len(), 3);
        assert_eq!(
            rec.samples[0].tool_in_device.translation.vector.as_slice(),
            &[1.0, 2.0, 3.0]
        );
        assert!(!rec.samples[1].valid);
        assert_eq!(rec.samples[1].tool_in_device, Pose::identity());
        // renormalised: 180 deg about z
        let q = rec.samples[2].tool_in_device.rotation;
        assert!((q.k - 1.0).abs() < 1e-12 && q.w.abs() < 1e-12);
        assert_eq!(rec.samples[2].frame, None);
    }

    #[cfg(unix)]
    #[test]
    fn a_file_read_in_parts_gives_the_careful_parsers_rows_wherever_the_cuts_fall() {
        use rand::{Rng, SeedableRng};
        let mut rng = rand::rngs::StdRng::seed_from_u64(5);
        // comments (some with multi-byte characters), blank lines, CRLF
        // endings, a byte-order mark, rows with and without frames
        let mut text =
            String::from("\u{feff}# r\u{e9}sum\u{e9}\ndevice,tool,t,valid,x,y,z,qw,qx,qy,qz,frame\n");
        let tools = ["magnetic,receiver", "optical,stylus", "optical,generator"];
        let mut i = 0u64;
        while text.len() < 300_000 {
            match rng.random_range(0..20) {
                0 => text.push_str("# 20 \u{b0}C, \u{3bc}m \u{2014} \u{1f600}\n"),
                1 => text.push('\n'),
                _ => {
                    let (a, end) = (i as f64 * 0.01, if rng.random_bool(0.2) { "\r\n" } else { "\n" });
                    let frame = if i.is_multiple_of(5) {
                        String::new()
                    } else {
                        i.to_string()
                    };
                    text.push_str(&format!(
                        "{},{},{},{},{},{},{},{},{},0,{frame}{end}",
                        tools[(i % 3) as usize],
                        100.0 + i as f64 * 0.025,
                        u8::from(i % 13 != 4),
                        a.sin() * 100.0,
                        -a.cos() * 50.0,
                        1.0 / (1.0 + a),
                        (a / 2.0).cos(),
                        (a / 2.0).sin(),
                        0.0,
                    ));
                    i += 1;
                }
            }
        }
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("r.csv");
        std::fs::write(&path, &text).unwrap();
        let careful = parse_recording(&text, &path).unwrap();
        assert!(careful.samples.len() > 2000);
        for threads in 2..=9 {
            assert_eq!(
                read_in_parts_with(&path, threads, 0).as_ref(),
                Some(&careful),
                "{threads} parts"
            );
        }
        // small files and anything wrong go the careful way
        assert!(read_in_parts_with(&path, 4, text.len() + 1).is_none());
        for bad in ["optical,stylus,oops\n", "optical,stylus,0.5,1,0,0,0,1,0,0,0,\n"] {
            let k = text.len() / 2;
            let k = k + text[k..].find('\n').unwrap() + 1;
            let broken = format!("{}{bad}{}", &text[..k], &text[k..]);
            std::fs::write(&path, &broken).unwrap();
            assert!(parse_recording(&broken, &path).is_err());
            for threads in 2..=5 {
                assert!(read_in_parts_with(&path, threads, 0).is_none(), "{bad} {threads}");
            }
            assert!(read_recording(&path).is_err());
        }
    }

    #[test]
    fn the_fast_row_parser_gives_the_careful_parsers_sample_or_leaves_the_line_to_it() {
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(79);
        let heads = [
            "magnetic,receiver",
            "optical,stylus",
            "optical,generator",
            "magnetic,stylus",
            "optical, stylus",
            "optical,receiver",
        ];
        let mut fast_rows = 0;
        for i in 0..60_000 {
            let with_frame = i % 2 == 0;
            // `plain`: a known device and tool, every field as `{}` writes it
            let h = rng.random_range(0..heads.len());
            let head = heads[h];
            let valid = ["1", "0", "1", "7"][rng.random_range(0..4)];
            let mut plain = h < 3 && valid != "7";
            let q: [f64; 4] = std::array::from_fn(|_| rng.random_range(-1.0..1.0));
            let n = q.iter().map(|x| x * x).sum::<f64>().sqrt().max(1e-9);
            let mut fields = vec![
                head.to_string(),
                format!("{}", rng.random_range(0.0..1e5)),
                valid.to_string(),
            ];
            for k in 0..7 {
                let v = if k < 3 {
                    rng.random_range(-300.0..300.0)
                } else {
                    q[k - 3] / n
                };
                let clean = rng.random_bool(0.9);
                plain &= clean;
                fields.push(if clean {
                    format!("{v}")
                } else {
                    crate::io::pose_csv::tests::number_text(&mut rng, v)
                });
            }
            if with_frame {
                let frame = ["", "12", "+3", "-1", "x", "18446744073709551616"][rng.random_range(0..6)];
                plain &= frame.is_empty() || frame == "12" || frame == "+3";
                fields.push(frame.to_string());
            }
            let mut line = fields.join(",");
            if rng.random_bool(0.3) {
                line = crate::io::pose_csv::tests::mutate(&mut rng, &line);
                plain = false;
            }
            let careful = parse_row_checked(&line, with_frame);
            match parse_row_fast(line.as_bytes(), with_frame) {
                Some(s) => {
                    fast_rows += 1;
                    let careful = careful.unwrap_or_else(|e| panic!("`{line}`: fast {s:?}, careful {e}"));
                    assert_eq!(format!("{s:?}"), format!("{careful:?}"), "`{line}`");
                }
                None => assert!(!plain || careful.is_err(), "`{line}` left to the careful parser"),
            }
        }
        assert!(fast_rows > 5_000, "{fast_rows} on the fast path");
    }

    #[test]
    fn append_writes_through_immediately() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("live.csv");
        let mut w = RecordingWriter::create(&p).unwrap();
        let s = Sample {
            device: Device::Magnetic,
            tool: Tool::Receiver,
            t_host_s: 1.25,
            valid: true,
            tool_in_device: pose_from_parts([0.1, 0.2, 0.3], [1.0, 0.0, 0.0, 0.0]).unwrap(),
            frame: Some(7),
        };
        w.append(std::slice::from_ref(&s)).unwrap();
        // read while the writer is still open: nothing is held back in a buffer
        let rec = read_recording(&p).unwrap();
        assert_eq!(rec.samples, vec![s]);
        assert_eq!(w.rows(), 1);
    }
}
