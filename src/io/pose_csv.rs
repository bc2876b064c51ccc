//! Pose CSV (`t,valid,x,y,z,qw,qx,qy,qz`, receiver in transmitter frame)
//! read and written as a stream, for `emcal correct` (constant memory on
//! huge files). Output files add the columns `inside` (1 if the model
//! interpolates at the pose) and `expected_error_mm` (the model's expected
//! error there, NaN if unknown). The reader accepts all three forms.
//! Comment (`#`) and blank lines are skipped; a valid row must be finite
//! with a near-unit quaternion, an invalid row may carry NaN/zeros.

use crate::core::pose::{Pose, pose_to_parts};
use crate::io::numtext::{push_f64, split_fields};
use crate::io::recording::{parse_f64, parse_pose, parse_valid};
use crate::io::{FormatError, LineReader};
use std::io::{Read, Write};
use std::path::{Path, PathBuf};

/// Header of an input pose CSV.
pub const HEADER: &str = "t,valid,x,y,z,qw,qx,qy,qz";
/// Header of a pose CSV with the guard's flag alone (older corrected files).
pub const HEADER_WITH_INSIDE: &str = "t,valid,x,y,z,qw,qx,qy,qz,inside";
/// Header of a corrected pose CSV: the flag and the expected error (mm).
pub const HEADER_CORRECTED: &str = "t,valid,x,y,z,qw,qx,qy,qz,inside,expected_error_mm";

/// An expected error as written: rounded to a micrometre, which says all
/// there is to say about an estimate (NaN, "unknown", stays NaN).
pub fn rounded_expected_error(v: f64) -> f64 {
    (v * 1000.0).round() / 1000.0
}

/// One row of a pose CSV.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PoseRow {
    pub t_s: f64,
    pub valid: bool,
    /// Receiver in transmitter frame (mm); identity in an invalid row whose
    /// numbers are not a pose.
    pub receiver_in_transmitter: Pose,
    /// The `inside` column, when the file has one.
    pub inside: Option<bool>,
    /// The `expected_error_mm` column (NaN = unknown), when the file has one.
    pub expected_error_mm: Option<f64>,
}

/// Read-buffer size of the streaming reader (large reads, few system calls).
const READ_BUFFER_BYTES: usize = 1 << 20;

/// Streaming reader: an iterator of rows. The header is checked by
/// [`PoseCsvReader::new`]; after the first error the iterator ends. Lines
/// are parsed in place in one reused buffer (no allocation per row).
pub struct PoseCsvReader<R: Read> {
    lines: LineReader<R>,
    path: PathBuf,
    line_no: usize,
    with_inside: bool,
    with_expected: bool,
    done: bool,
}

impl PoseCsvReader<std::fs::File> {
    /// Open a file and read its header.
    pub fn open(path: &Path) -> Result<Self, FormatError> {
        let f = std::fs::File::open(path)
            .map_err(|e| FormatError::new(path, None, format!("cannot open: {e}")))?;
        Self::new(f, path)
    }
}

/// What a line of a pose CSV is.
enum Line<'a> {
    Skip,
    Text(&'a str),
}

fn classify<'a>(raw: &'a [u8]) -> Result<Line<'a>, String> {
    let l = std::str::from_utf8(raw).map_err(|_| "not valid UTF-8 text".to_string())?;
    let l = l.trim();
    Ok(if l.is_empty() || l.starts_with('#') {
        Line::Skip
    } else {
        Line::Text(l)
    })
}

impl<R: Read> PoseCsvReader<R> {
    /// Read the header from `input` (any reader: it is read in large
    /// chunks); `path` is used in error messages.
    pub fn new(input: R, path: &Path) -> Result<Self, FormatError> {
        let mut r = Self {
            lines: LineReader::new(input, READ_BUFFER_BYTES),
            path: path.to_path_buf(),
            line_no: 0,
            with_inside: false,
            with_expected: false,
            done: false,
        };
        loop {
            let line_no = r.line_no + 1;
            let raw = match r.lines.next_line() {
                Ok(Some(raw)) => raw,
                Ok(None) => {
                    return Err(FormatError::new(
                        path,
                        None,
                        format!("empty file: no header `{HEADER}`"),
                    ));
                }
                Err(e) => return Err(FormatError::new(path, Some(line_no), format!("cannot read: {e}"))),
            };
            r.line_no = line_no;
            let raw = raw.strip_prefix("\u{feff}".as_bytes()).unwrap_or(raw);
            let l = match classify(raw).map_err(|m| FormatError::new(path, Some(line_no), m))? {
                Line::Skip => continue,
                Line::Text(l) => l,
            };
            let compact: String = l.split(',').map(str::trim).collect::<Vec<_>>().join(",");
            let (with_inside, with_expected) = match compact.as_str() {
                HEADER => (false, false),
                HEADER_WITH_INSIDE => (true, false),
                HEADER_CORRECTED => (true, true),
                _ => {
                    return Err(FormatError::new(
                        path,
                        Some(line_no),
                        format!(
                            "expected the header `{HEADER}` (optionally `,inside` or \
                             `,inside,expected_error_mm`), found `{l}`"
                        ),
                    ));
                }
            };
            r.with_inside = with_inside;
            r.with_expected = with_expected;
            return Ok(r);
        }
    }

    /// Whether the file has the `inside` column.
    pub fn has_inside(&self) -> bool {
        self.with_inside
    }

    /// The next row, or `None` at the end of the file.
    fn next_row(&mut self) -> Result<Option<PoseRow>, FormatError> {
        loop {
            let line_no = self.line_no + 1;
            let raw = match self.lines.next_line() {
                Ok(Some(raw)) => raw,
                Ok(None) => return Ok(None),
                Err(e) => {
                    return Err(FormatError::new(
                        &self.path,
                        Some(line_no),
                        format!("cannot read: {e}"),
                    ));
                }
            };
            self.line_no = line_no;
            let parsed = match classify(raw) {
                Ok(Line::Skip) => continue,
                Ok(Line::Text(l)) => parse_row(l, self.with_inside, self.with_expected),
                Err(m) => Err(m),
            };
            return parsed
                .map(Some)
                .map_err(|m| FormatError::new(&self.path, Some(line_no), m));
        }
    }
}

/// Parse one data line (trimmed, not a comment).
fn parse_row(l: &str, with_inside: bool, with_expected: bool) -> Result<PoseRow, String> {
    let n_fields = 9 + usize::from(with_inside) + usize::from(with_expected);
    let mut f = [""; 11];
    let count = split_fields(l, &mut f);
    if count != n_fields {
        return Err(format!("expected {n_fields} fields, found {count}"));
    }
    let t_s = parse_f64(f[0]).map_err(|m| format!("column t: {m}"))?;
    let valid = parse_valid(f[1])?;
    let receiver_in_transmitter = parse_pose(&f[2..9], valid)?;
    let inside = if with_inside {
        Some(match f[9] {
            "1" => true,
            "0" => false,
            other => return Err(format!("column inside: `{other}` is not 1 or 0")),
        })
    } else {
        None
    };
    let expected_error_mm = if with_expected {
        let v = parse_f64(f[10]).map_err(|m| format!("column expected_error_mm: {m}"))?;
        if !(v.is_nan() || (v.is_finite() && v >= 0.0)) {
            return Err(format!("column expected_error_mm: {v} is not a distance"));
        }
        Some(v)
    } else {
        None
    };
    Ok(PoseRow {
        t_s,
        valid,
        receiver_in_transmitter,
        inside,
        expected_error_mm,
    })
}

impl<R: Read> Iterator for PoseCsvReader<R> {
    type Item = Result<PoseRow, FormatError>;

    fn next(&mut self) -> Option<Self::Item> {
        if self.done {
            return None;
        }
        let r = self.next_row().transpose();
        self.done = !matches!(r, Some(Ok(_)));
        r
    }
}

/// Read a whole pose CSV into memory (small files: truth grids, tests).
pub fn read_poses(path: &Path) -> Result<Vec<PoseRow>, FormatError> {
    PoseCsvReader::open(path)?.collect()
}

/// Bytes gathered before they are handed to the underlying writer.
const WRITE_BUFFER_BYTES: usize = 256 * 1024;

/// Streaming writer of a pose CSV; writes the header on creation. Rows are
/// formatted into one reused buffer (shortest round-trip digits, the bytes
/// of Rust's `{}`), handed on in large blocks; call [`PoseCsvWriter::finish`].
pub struct PoseCsvWriter<W: Write> {
    out: W,
    with_inside: bool,
    buf: Vec<u8>,
}

impl<W: Write> PoseCsvWriter<W> {
    /// Start a file; `with_inside` adds the columns of corrected output,
    /// `inside` and `expected_error_mm`.
    pub fn new(out: W, with_inside: bool) -> std::io::Result<Self> {
        let header = if with_inside { HEADER_CORRECTED } else { HEADER };
        let mut buf = Vec::with_capacity(WRITE_BUFFER_BYTES + 1024);
        buf.extend_from_slice(header.as_bytes());
        buf.push(b'\n');
        Ok(Self {
            out,
            with_inside,
            buf,
        })
    }

    /// Write one row; `inside` is used only when the file has that column
    /// (a missing value is written as 0).
    pub fn write(&mut self, row: &PoseRow) -> std::io::Result<()> {
        push_row(&mut self.buf, row, self.with_inside);
        if self.buf.len() >= WRITE_BUFFER_BYTES {
            self.out.write_all(&self.buf)?;
            self.buf.clear();
        }
        Ok(())
    }

    /// Write what is buffered, flush and give the writer back.
    pub fn finish(mut self) -> std::io::Result<W> {
        self.out.write_all(&self.buf)?;
        self.buf.clear();
        self.out.flush()?;
        Ok(self.out)
    }
}

/// Append one row and its line break. The columns, in header order; a new
/// output column is one more `if` block here (and its name in the header).
fn push_row(out: &mut Vec<u8>, row: &PoseRow, with_inside: bool) {
    push_f64(out, row.t_s);
    out.push(b',');
    out.push(if row.valid { b'1' } else { b'0' });
    push_pose(out, &row.receiver_in_transmitter);
    if with_inside {
        out.extend_from_slice(if row.inside.unwrap_or(false) { b",1" } else { b",0" });
        out.push(b',');
        push_f64(
            out,
            rounded_expected_error(row.expected_error_mm.unwrap_or(f64::NAN)),
        );
    }
    out.push(b'\n');
}

/// Append `,x,y,z,qw,qx,qy,qz` of a pose (shortest round-trip digits).
pub(crate) fn push_pose(out: &mut Vec<u8>, pose: &Pose) {
    let (t, q) = pose_to_parts(pose);
    for v in t.iter().chain(q.iter()) {
        out.push(b',');
        push_f64(out, *v);
    }
}

/// Write a whole pose CSV atomically.
pub fn write_poses(path: &Path, rows: &[PoseRow], with_inside: bool) -> std::io::Result<()> {
    crate::io::write_atomic(path, |w| {
        let mut pw = PoseCsvWriter::new(w, with_inside)?;
        for r in rows {
            pw.write(r)?;
        }
        pw.finish().map(|_| ())
    })
}
