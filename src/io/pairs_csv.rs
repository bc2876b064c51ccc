//! Pairs CSV (`emcal fit --pairs`): measured EM poses already paired with
//! reference poses of the same receiver at the same instant (a robot, a
//! phantom grid, a measuring arm), both in the EM transmitter frame. No
//! time, no set-up: each row is one calibration pair. Read with the fast
//! line reader; every malformed, non-finite or absurd value is an error
//! naming the file and line (docs/FORMATS.md, "Pairs CSV").

use crate::core::hybrid::Pair;
use crate::core::robust::{MAX_COORDINATE_MM, MAX_ERROR_MM};
use crate::io::numtext::split_fields;
use crate::io::recording::parse_pose;
use crate::io::{FormatError, LineReader};
use std::path::Path;

/// The header (exactly, spaces around names ignored).
pub const HEADER: &str = "measured_x,measured_y,measured_z,measured_qw,measured_qx,measured_qy,measured_qz,\
reference_x,reference_y,reference_z,reference_qw,reference_qx,reference_qy,reference_qz";

const FIELDS: usize = 14;

/// Parse one data row (trimmed, not a comment) into a pair; `index` is
/// its row number among the data rows, used as the pair's `t_s` (row
/// order; the pairs have no time).
fn parse_row(l: &str, index: usize) -> Result<Pair, String> {
    let mut f = [""; FIELDS];
    let count = split_fields(l, &mut f);
    if count != FIELDS {
        return Err(format!("expected {FIELDS} fields, found {count}"));
    }
    let measured = parse_pose(&f[..7], true).map_err(|m| format!("measured pose: {m}"))?;
    let truth = parse_pose(&f[7..], true).map_err(|m| format!("reference pose: {m}"))?;
    for (what, p) in [("measured", &measured), ("reference", &truth)] {
        if let Some(v) = p.translation.vector.iter().find(|v| v.abs() > MAX_COORDINATE_MM) {
            return Err(format!(
                "{what} position coordinate {v} mm is beyond {MAX_COORDINATE_MM} mm of the transmitter"
            ));
        }
    }
    let gap = (truth.translation.vector - measured.translation.vector).norm();
    if gap > MAX_ERROR_MM {
        return Err(format!(
            "measured and reference positions are {gap:.1} mm apart (more than {MAX_ERROR_MM} mm): \
             not the same point in the same frame?"
        ));
    }
    Ok(Pair {
        t_s: index as f64,
        measured,
        truth,
        optical_frame: f64::NAN,
    })
}

/// Read a whole pairs CSV (pairs files are small: a grid, a robot run).
pub fn read_pairs(path: &Path) -> Result<Vec<Pair>, FormatError> {
    let file =
        std::fs::File::open(path).map_err(|e| FormatError::new(path, None, format!("cannot open: {e}")))?;
    let mut lines = LineReader::new(file, 1 << 16);
    let mut line_no = 0;
    let mut header_seen = false;
    let mut pairs = Vec::new();
    loop {
        line_no += 1;
        let raw = match lines.next_line() {
            Ok(Some(raw)) => raw,
            Ok(None) => break,
            Err(e) => return Err(FormatError::new(path, Some(line_no), format!("cannot read: {e}"))),
        };
        let raw = if line_no == 1 {
            raw.strip_prefix("\u{feff}".as_bytes()).unwrap_or(raw)
        } else {
            raw
        };
        let l = std::str::from_utf8(raw)
            .map_err(|_| FormatError::new(path, Some(line_no), "not valid UTF-8 text"))?
            .trim();
        if l.is_empty() || l.starts_with('#') {
            continue;
        }
        if !header_seen {
            let compact = crate::io::numtext::compact_header(l);
            if compact != HEADER {
                return Err(FormatError::new(
                    path,
                    Some(line_no),
                    format!("expected the header `{HEADER}`, found `{l}`"),
                ));
            }
            header_seen = true;
            continue;
        }
        pairs.push(parse_row(l, pairs.len()).map_err(|m| FormatError::new(path, Some(line_no), m))?);
    }
    if !header_seen {
        return Err(FormatError::new(
            path,
            None,
            format!("empty file: no header `{HEADER}`"),
        ));
    }
    Ok(pairs)
}

/// Write pairs as a pairs CSV (tests, tools), atomically.
pub fn write_pairs(path: &Path, pairs: &[Pair]) -> std::io::Result<()> {
    crate::io::write_atomic(path, |w| {
        let mut buf = Vec::with_capacity(pairs.len() * 200 + HEADER.len() + 1);
        buf.extend_from_slice(HEADER.as_bytes());
        buf.push(b'\n');
        let mut row = Vec::with_capacity(256);
        for p in pairs {
            row.clear();
            crate::io::pose_csv::push_pose(&mut row, &p.measured);
            crate::io::pose_csv::push_pose(&mut row, &p.truth);
            // `push_pose` starts each pose with a comma: not the row
            buf.extend_from_slice(row.get(1..).unwrap_or_default());
            buf.push(b'\n');
        }
        w.write_all(&buf)
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_row_reads_into_a_pair_in_row_order() {
        let p = parse_row("1,2,3,1,0,0,0, 4,5,6,0,1,0,0", 7).unwrap();
        assert_eq!(p.t_s, 7.0);
        assert_eq!(p.measured.translation.vector.as_slice(), &[1.0, 2.0, 3.0]);
        assert_eq!(p.truth.translation.vector.as_slice(), &[4.0, 5.0, 6.0]);
        assert_eq!(
            p.truth.rotation.quaternion().coords.as_slice(),
            &[1.0, 0.0, 0.0, 0.0]
        );
    }

    #[test]
    fn bad_rows_say_what_is_wrong() {
        let e = |l: &str| parse_row(l, 0).unwrap_err();
        assert!(e("1,2,3,1,0,0,0,4,5,6,1,0,0").contains("expected 14 fields, found 13"));
        assert!(e("1,NaN,3,1,0,0,0,4,5,6,1,0,0,0").contains("measured pose: column y"));
        assert!(e("1,2,3,1,0,0,0,4,5,6,2,0,0,0").contains("reference pose: quaternion norm"));
        assert!(e("1,2,3e5,1,0,0,0,4,5,6,1,0,0,0").contains("beyond"));
        assert!(e("1,2,3,1,0,0,0,4,5,2006,1,0,0,0").contains("apart"));
    }
}
