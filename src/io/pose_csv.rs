//! Pose CSV (`t,valid,x,y,z,qw,qx,qy,qz`, receiver in transmitter frame)
//! read and written as a stream, for `emcal correct` (constant memory on
//! huge files). Output files add a column `inside` (1 if the pose lies in
//! the region the model was fitted on). The reader accepts both forms.
//! Comment (`#`) and blank lines are skipped; a valid row must be finite
//! with a near-unit quaternion, an invalid row may carry NaN/zeros.

use crate::core::pose::Pose;
use crate::io::FormatError;
use crate::io::recording::{parse_f64, parse_pose, parse_valid, push_pose};
use std::fmt::Write as _;
use std::io::{BufRead, Write};
use std::path::{Path, PathBuf};

/// Header of an input pose CSV.
pub const HEADER: &str = "t,valid,x,y,z,qw,qx,qy,qz";
/// Header of a corrected pose CSV.
pub const HEADER_WITH_INSIDE: &str = "t,valid,x,y,z,qw,qx,qy,qz,inside";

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
}

/// Streaming reader: an iterator of rows. The header is checked by
/// [`PoseCsvReader::new`]; after the first error the iterator ends.
pub struct PoseCsvReader<R: BufRead> {
    input: R,
    path: PathBuf,
    line_no: usize,
    with_inside: bool,
    buf: String,
    done: bool,
}

impl PoseCsvReader<std::io::BufReader<std::fs::File>> {
    /// Open a file and read its header.
    pub fn open(path: &Path) -> Result<Self, FormatError> {
        let f = std::fs::File::open(path)
            .map_err(|e| FormatError::new(path, None, format!("cannot open: {e}")))?;
        Self::new(std::io::BufReader::with_capacity(256 * 1024, f), path)
    }
}

impl<R: BufRead> PoseCsvReader<R> {
    /// Read the header from `input`; `path` is used in error messages.
    pub fn new(input: R, path: &Path) -> Result<Self, FormatError> {
        let mut r = Self {
            input,
            path: path.to_path_buf(),
            line_no: 0,
            with_inside: false,
            buf: String::new(),
            done: false,
        };
        loop {
            if !r.next_line()? {
                return Err(FormatError::new(
                    path,
                    None,
                    format!("empty file: no header `{HEADER}`"),
                ));
            }
            let l = r.buf.trim().trim_start_matches('\u{feff}');
            if l.is_empty() || l.starts_with('#') {
                continue;
            }
            let compact: String = l.split(',').map(str::trim).collect::<Vec<_>>().join(",");
            r.with_inside = match compact.as_str() {
                HEADER => false,
                HEADER_WITH_INSIDE => true,
                _ => {
                    return Err(FormatError::new(
                        path,
                        Some(r.line_no),
                        format!("expected the header `{HEADER}` (optionally `,inside`), found `{l}`"),
                    ));
                }
            };
            return Ok(r);
        }
    }

    /// Whether the file has the `inside` column.
    pub fn has_inside(&self) -> bool {
        self.with_inside
    }

    fn next_line(&mut self) -> Result<bool, FormatError> {
        self.buf.clear();
        let n = self
            .input
            .read_line(&mut self.buf)
            .map_err(|e| FormatError::new(&self.path, Some(self.line_no + 1), format!("cannot read: {e}")))?;
        if n == 0 {
            return Ok(false);
        }
        self.line_no += 1;
        Ok(true)
    }

    fn parse_row(&self) -> Result<PoseRow, String> {
        let l = self.buf.trim();
        let n_fields = if self.with_inside { 10 } else { 9 };
        let mut f = [""; 10];
        let mut count = 0;
        for field in l.split(',') {
            if count < 10 {
                f[count] = field.trim();
            }
            count += 1;
        }
        if count != n_fields {
            return Err(format!("expected {n_fields} fields, found {count}"));
        }
        let t_s = parse_f64(f[0]).map_err(|m| format!("column t: {m}"))?;
        let valid = parse_valid(f[1])?;
        let receiver_in_transmitter = parse_pose(&f[2..9], valid)?;
        let inside = if self.with_inside {
            Some(match f[9] {
                "1" => true,
                "0" => false,
                other => return Err(format!("column inside: `{other}` is not 1 or 0")),
            })
        } else {
            None
        };
        Ok(PoseRow {
            t_s,
            valid,
            receiver_in_transmitter,
            inside,
        })
    }
}

impl<R: BufRead> Iterator for PoseCsvReader<R> {
    type Item = Result<PoseRow, FormatError>;

    fn next(&mut self) -> Option<Self::Item> {
        if self.done {
            return None;
        }
        loop {
            match self.next_line() {
                Ok(true) => {}
                Ok(false) => {
                    self.done = true;
                    return None;
                }
                Err(e) => {
                    self.done = true;
                    return Some(Err(e));
                }
            }
            let l = self.buf.trim();
            if l.is_empty() || l.starts_with('#') {
                continue;
            }
            let r = self
                .parse_row()
                .map_err(|m| FormatError::new(&self.path, Some(self.line_no), m));
            self.done = r.is_err();
            return Some(r);
        }
    }
}

/// Read a whole pose CSV into memory (small files: truth grids, tests).
pub fn read_poses(path: &Path) -> Result<Vec<PoseRow>, FormatError> {
    PoseCsvReader::open(path)?.collect()
}

/// Streaming writer of a pose CSV; writes the header on creation.
pub struct PoseCsvWriter<W: Write> {
    out: W,
    with_inside: bool,
    buf: String,
}

impl<W: Write> PoseCsvWriter<W> {
    /// Start a file; `with_inside` adds the `inside` column (corrected output).
    pub fn new(mut out: W, with_inside: bool) -> std::io::Result<Self> {
        let header = if with_inside { HEADER_WITH_INSIDE } else { HEADER };
        out.write_all(header.as_bytes())?;
        out.write_all(b"\n")?;
        Ok(Self {
            out,
            with_inside,
            buf: String::with_capacity(128),
        })
    }

    /// Write one row; `inside` is used only when the file has that column
    /// (a missing value is written as 0).
    pub fn write(&mut self, row: &PoseRow) -> std::io::Result<()> {
        self.buf.clear();
        let _ = write!(self.buf, "{},{}", row.t_s, u8::from(row.valid));
        push_pose(&mut self.buf, &row.receiver_in_transmitter);
        if self.with_inside {
            let _ = write!(self.buf, ",{}", u8::from(row.inside.unwrap_or(false)));
        }
        self.buf.push('\n');
        self.out.write_all(self.buf.as_bytes())
    }

    /// Flush and give the writer back.
    pub fn finish(mut self) -> std::io::Result<W> {
        self.out.flush()?;
        Ok(self.out)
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
