//! Pose CSV (`t,valid,x,y,z,qw,qx,qy,qz`, receiver in transmitter frame)
//! read and written as a stream, for `emcal correct` (constant memory on
//! huge files). Output files add the columns `inside` (1 if the model
//! interpolates at the pose) and `expected_error_mm` (the model's expected
//! error there as an RMS, NaN if unknown). The reader accepts all three forms.
//! Comment (`#`) and blank lines are skipped; a valid row must be finite
//! with a near-unit quaternion, an invalid row may carry NaN/zeros.

use crate::core::pose::{Pose, pose_to_parts};
use crate::io::numtext::{
    FieldCursor, is_display_form, plain_line, push_f64, push_thousandths, split_fields,
};
use crate::io::recording::{parse_f64, parse_pose, parse_valid, pose_from_values};
use crate::io::{BlockReader, FormatError, LineReader};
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
            let compact = crate::io::numtext::compact_header(l);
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

    /// The rest of the file as blocks of whole lines, to be parsed with
    /// [`parse_block`] (on any thread); with the columns and the number of
    /// lines already read (the first block's first line is the next one).
    pub fn into_blocks(self) -> (BlockReader<R>, Columns, usize) {
        let columns = Columns {
            inside: self.with_inside,
            expected: self.with_expected,
        };
        let (input, pending) = self.lines.into_parts();
        (BlockReader::new(input, pending), columns, self.line_no)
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

/// The optional columns a pose CSV has (from its header).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Columns {
    pub inside: bool,
    pub expected: bool,
}

/// Parse a block of whole lines of a pose CSV (after its header, e.g. from
/// [`PoseCsvReader::into_blocks`]), handing each row to `each` in order;
/// comment and blank lines are skipped as by the reader. Returns the number
/// of lines in the block, or the first bad line's index in the block
/// (0-based) with the reader's message for it.
///
/// With `t_as_text`, a `t` written as `{}` writes it ([`is_display_form`],
/// the usual case) is handed over as its text and not parsed: the row's
/// `t_s` is then NaN, and the text (else empty) is what
/// [`push_row_with_t`] writes back. Without it, the text is always empty.
pub fn parse_block(
    block: &[u8],
    columns: Columns,
    t_as_text: bool,
    mut each: impl FnMut(PoseRow, &[u8]),
) -> Result<usize, (usize, String)> {
    let mut lines = 0;
    let mut start = 0;
    while start < block.len() {
        let end = memchr::memchr(b'\n', &block[start..]).map_or(block.len(), |k| start + k);
        let raw = &block[start..end];
        start = end + 1;
        lines += 1;
        // the common line, a row of plain ASCII numbers, straight from bytes
        if let Some(l) = plain_line(raw)
            && let Some((row, t_len)) = parse_row_fast(l, columns, t_as_text)
        {
            each(row, &l[..t_len]);
            continue;
        }
        match classify(raw) {
            Ok(Line::Skip) => {}
            Ok(Line::Text(l)) => each(
                parse_row(l, columns.inside, columns.expected).map_err(|m| (lines - 1, m))?,
                b"",
            ),
            Err(m) => return Err((lines - 1, m)),
        }
    }
    Ok(lines)
}

/// Parse one data line (trimmed, not a comment).
fn parse_row(l: &str, with_inside: bool, with_expected: bool) -> Result<PoseRow, String> {
    let columns = Columns {
        inside: with_inside,
        expected: with_expected,
    };
    match parse_row_fast(l.as_bytes(), columns, false) {
        Some((row, _)) => Ok(row),
        None => parse_row_checked(l, with_inside, with_expected),
    }
}

/// The fast path of [`parse_row`]: a well-formed row read field by field
/// without splitting the line first, or None for anything unusual (then
/// [`parse_row_checked`] decides, with its message). Where it gives a row,
/// it is the row `parse_row_checked` gives (tested); with the length of
/// the `t` field's text if that text stands for `t` (`t_as_text`, see
/// [`parse_block`]), else 0.
#[inline]
fn parse_row_fast(l: &[u8], columns: Columns, t_as_text: bool) -> Option<(PoseRow, usize)> {
    let mut f = FieldCursor::new(l);
    let (t_s, t_len) = match t_as_text.then(|| f.display_form()).flatten() {
        Some(len) => (f64::NAN, len),
        None => (f.number()?, 0),
    };
    let valid = f.flag()?;
    let mut v = [0.0; 7];
    for x in &mut v {
        *x = f.number()?;
    }
    // (invalid rows, non-finite values, quaternions far from unit: the
    // careful path)
    let receiver_in_transmitter = pose_from_values(&v).ok()?;
    let inside = if columns.inside { Some(f.flag()?) } else { None };
    let expected_error_mm = if columns.expected {
        let e = f.number()?;
        if !(e.is_finite() && e >= 0.0) {
            return None;
        }
        Some(e)
    } else {
        None
    };
    f.finished().then_some((
        PoseRow {
            t_s,
            valid,
            receiver_in_transmitter,
            inside,
            expected_error_mm,
        },
        t_len,
    ))
}

/// The careful parser of a data line: every field split out and checked,
/// the first fault named.
fn parse_row_checked(l: &str, with_inside: bool, with_expected: bool) -> Result<PoseRow, String> {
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
pub fn push_row(out: &mut Vec<u8>, row: &PoseRow, with_inside: bool) {
    push_row_with_t(out, row, with_inside, b"");
}

/// [`push_row`], with the `t` column as it was read: `t_text`, if not
/// empty, is what `{}` writes for `t` (from [`parse_block`]) and is copied
/// instead of `row.t_s`.
pub fn push_row_with_t(out: &mut Vec<u8>, row: &PoseRow, with_inside: bool, t_text: &[u8]) {
    if !t_text.is_empty() {
        debug_assert!(is_display_form(t_text));
        out.extend_from_slice(t_text);
    } else {
        push_f64(out, row.t_s);
    }
    out.push(b',');
    out.push(if row.valid { b'1' } else { b'0' });
    push_pose(out, &row.receiver_in_transmitter);
    if with_inside {
        out.extend_from_slice(if row.inside.unwrap_or(false) { b",1" } else { b",0" });
        out.push(b',');
        push_expected_error(out, row.expected_error_mm.unwrap_or(f64::NAN));
    }
    out.push(b'\n');
}

/// Append an expected error as written: [`rounded_expected_error`] with the
/// bytes of `{}` (thousandths straight to digits where they can be).
#[inline]
fn push_expected_error(out: &mut Vec<u8>, v: f64) {
    let milli = (v * 1000.0).round();
    // (finite, positive or +0, below 10^12: the shortcut's range)
    if (0.0..1e12).contains(&milli) && milli.is_sign_positive() {
        push_thousandths(out, milli as u64);
    } else {
        push_f64(out, rounded_expected_error(v));
    }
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

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    /// A number as a file might hold it: shortest digits, exponents,
    /// padding, signs, long or short decimals, the odd word.
    pub(crate) fn number_text(rng: &mut impl Rng, v: f64) -> String {
        match rng.random_range(0..12) {
            0 => format!("{v:e}"),
            1 => format!(" {v} "),
            2 => format!("{v:.3}"),
            3 => format!("{v:.19}"),
            4 => format!("+{}", v.abs()),
            5 => ["NaN", "inf", "-inf", "", "x", "1.", ".5", "1e400"][rng.random_range(0..8)].to_string(),
            _ => format!("{v}"),
        }
    }

    /// The line with one random edit (a character dropped, doubled or
    /// replaced by one of the characters that matter).
    pub(crate) fn mutate(rng: &mut impl Rng, line: &str) -> String {
        let mut b: Vec<char> = line.chars().collect();
        if b.is_empty() {
            return line.to_string();
        }
        let i = rng.random_range(0..b.len());
        match rng.random_range(0..3) {
            0 => {
                b.remove(i);
            }
            1 => b.insert(i, b[i]),
            _ => b[i] = [',', '.', '-', 'e', ' ', '1', '0', '#', '\u{a0}'][rng.random_range(0..9)],
        }
        b.into_iter().collect()
    }

    fn unit_quaternion(rng: &mut impl Rng) -> [f64; 4] {
        let q: [f64; 4] = std::array::from_fn(|_| rng.random_range(-1.0..1.0));
        let n = q.iter().map(|x| x * x).sum::<f64>().sqrt().max(1e-9);
        q.map(|x| x / n)
    }

    #[test]
    fn the_fast_row_parser_gives_the_careful_parsers_row_or_leaves_the_line_to_it() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(77);
        let mut fast_rows = 0;
        let total = 60_000;
        for i in 0..total {
            let columns = Columns {
                inside: i % 3 != 0,
                expected: i % 3 == 2,
            };
            let q = unit_quaternion(&mut rng);
            // `plain`: every field as `{}` writes it, nothing out of place
            let valid = ["1", "0", "1", "1", " 1", "2"][rng.random_range(0..6)];
            let mut plain = valid == "1" || valid == "0";
            // `t` as `{}` writes it (17 digits, or a short decimal) or not (a trailing zero)
            let whole = 1_700_000_000 + rng.random_range(0..10_000u64);
            let t = match rng.random_range(0..4) {
                0 => format!("{}", 1.7e9 + rng.random_range(0.0..1e4)),
                1 => format!("{whole}.{:03}", rng.random_range(0..1000) * 10 + 1),
                2 => format!("{whole}.{}0", rng.random_range(1..100)),
                _ => format!("-{}.{}", rng.random_range(0..100), rng.random_range(1..10)),
            };
            let mut fields = vec![t, valid.to_string()];
            for k in 0..7 {
                let v = if k < 3 {
                    rng.random_range(-300.0..300.0)
                } else {
                    q[k - 3]
                };
                let clean = rng.random_bool(0.9);
                plain &= clean;
                fields.push(if clean {
                    format!("{v}")
                } else {
                    number_text(&mut rng, v)
                });
            }
            if columns.inside {
                let flag = ["1", "0", "1", "0", "2"][rng.random_range(0..5)];
                plain &= flag != "2";
                fields.push(flag.to_string());
            }
            if columns.expected {
                let e = rng.random_range(0.0..3.0);
                let clean = rng.random_bool(0.9);
                plain &= clean;
                fields.push(if clean {
                    format!("{e}")
                } else {
                    number_text(&mut rng, e)
                });
            }
            let mut line = fields.join(",");
            if rng.random_bool(0.3) {
                line = mutate(&mut rng, &line);
                plain = false;
            }
            let careful = parse_row_checked(&line, columns.inside, columns.expected);
            let t_as_text = i % 2 == 0;
            match parse_row_fast(line.as_bytes(), columns, t_as_text) {
                Some((mut row, t_len)) => {
                    let t_text = line.split(',').next().unwrap_or_default();
                    // the text stands for `t` exactly when asked for and in `{}`'s form
                    let display = is_display_form(t_text.as_bytes());
                    assert_eq!(
                        t_len,
                        if t_as_text && display { t_text.len() } else { 0 },
                        "`{line}`"
                    );
                    if t_len > 0 {
                        assert!(row.t_s.is_nan(), "`{line}`");
                        row.t_s = t_text.parse().unwrap();
                    }
                    fast_rows += 1;
                    let careful = careful.unwrap_or_else(|e| panic!("`{line}`: fast {row:?}, careful {e}"));
                    assert_eq!(format!("{row:?}"), format!("{careful:?}"), "`{line}`");
                }
                // only unusual lines are left to the careful parser
                None => assert!(!plain, "`{line}` left to the careful parser"),
            }
        }
        assert!(fast_rows > total / 10, "{fast_rows} of {total} on the fast path");
    }

    #[test]
    fn blocks_parse_as_the_line_reader_reads_with_the_same_first_error() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(78);
        for case in 0..200 {
            let mut text = String::from("# head\nt,valid,x,y,z,qw,qx,qy,qz,inside\n");
            for i in 0..rng.random_range(0..60) {
                let q = unit_quaternion(&mut rng);
                let line = match rng.random_range(0..20) {
                    0 => "# a comment".to_string(),
                    1 => String::new(),
                    2 => "  ".to_string(),
                    3 => format!("{i},0,NaN,NaN,NaN,NaN,NaN,NaN,NaN,0"),
                    _ => format!(
                        "{},1,{},{},{},{},{},{},{},{}",
                        i as f64 * 0.025,
                        rng.random_range(-100.0..100.0),
                        rng.random_range(-100.0..100.0),
                        rng.random_range(150.0..250.0),
                        q[0],
                        q[1],
                        q[2],
                        q[3],
                        rng.random_range(0..2)
                    ),
                };
                let line = if case % 4 == 0 && rng.random_bool(0.05) {
                    mutate(&mut rng, &line)
                } else {
                    line
                };
                text.push_str(&line);
                text.push_str(if rng.random_bool(0.2) { "\r\n" } else { "\n" });
            }
            if case % 7 == 0 {
                text.push_str("1,1,1,2,3,1,0,0,0,1"); // no final line break
            }
            let path = Path::new("b.csv");
            let want: Result<Vec<PoseRow>, FormatError> =
                PoseCsvReader::new(text.as_bytes(), path).unwrap().collect();
            let (mut blocks, columns, header_lines) =
                PoseCsvReader::new(text.as_bytes(), path).unwrap().into_blocks();
            let mut got = Vec::new();
            let mut line = header_lines;
            let mut block = Vec::new();
            let mut failed = None;
            // tiny blocks: many block boundaries
            loop {
                let n = blocks.next_block(&mut block, rng.random_range(1..200)).unwrap();
                if n == 0 {
                    break;
                }
                // (with `t` as text on odd cases: the value it stands for)
                let t_as_text = case % 2 == 1;
                match parse_block(&block[..n], columns, t_as_text, |mut r, t_text| {
                    if !t_text.is_empty() {
                        r.t_s = std::str::from_utf8(t_text).unwrap().parse().unwrap();
                    }
                    got.push(r)
                }) {
                    Ok(n) => line += n,
                    Err((k, m)) => {
                        failed = Some((line + k + 1, m));
                        break;
                    }
                }
            }
            match (want, failed) {
                (Ok(rows), None) => assert_eq!(format!("{rows:?}"), format!("{got:?}")),
                (Err(e), Some((l, m))) => assert_eq!((e.line, e.message), (Some(l), m)),
                (w, g) => panic!("line reader {w:?}, blocks {g:?}\n{text}"),
            }
        }
    }
}
