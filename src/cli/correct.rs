//! `emcal correct`: apply a model to a pose CSV, streaming (constant memory
//! on files of any size), written atomically. Valid rows are corrected and
//! flagged `inside`; invalid rows pass through with `valid=0`, `inside=0`.

use crate::cli::progress;
use crate::io::FormatError;
use crate::io::model::load_model;
use crate::io::pose_csv::{PoseCsvReader, PoseCsvWriter, PoseRow};
use anyhow::Context;
use std::path::PathBuf;

#[derive(Debug, clap::Args)]
pub struct CorrectArgs {
    /// Model JSON written by `emcal fit`.
    #[arg(long)]
    pub model: PathBuf,
    /// Pose CSV of measured receiver poses (`t,valid,x,y,z,qw,qx,qy,qz`).
    #[arg(long = "in", value_name = "POSES_CSV")]
    pub input: PathBuf,
    /// Corrected pose CSV (adds the column `inside`).
    #[arg(long)]
    pub out: PathBuf,
}

/// Counts of one `correct` run.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct CorrectStats {
    pub rows: u64,
    pub invalid: u64,
    pub outside: u64,
}

pub fn run(args: CorrectArgs) -> anyhow::Result<()> {
    let model = load_model(&args.model)?.model;
    let file = std::fs::File::open(&args.input)
        .map_err(|e| FormatError::new(&args.input, None, format!("cannot open: {e}")))?;
    let len = file.metadata().map(|m| m.len()).unwrap_or(0);
    let pb = progress::bytes(len, "correcting");
    let reader = std::io::BufReader::with_capacity(256 * 1024, pb.wrap_read(file));
    // the header is checked before the output is touched
    let rows = PoseCsvReader::new(reader, &args.input)?;
    let mut format_error: Option<FormatError> = None;
    let mut stats = CorrectStats::default();
    let written = crate::io::write_atomic(&args.out, |w| {
        let mut out = PoseCsvWriter::new(w, true)?;
        for row in rows {
            let row = match row {
                Ok(r) => r,
                Err(e) => {
                    let msg = e.to_string();
                    format_error = Some(e);
                    return Err(std::io::Error::other(msg));
                }
            };
            stats.rows += 1;
            let corrected = if row.valid {
                let c = model.correct(&row.receiver_in_transmitter);
                stats.outside += u64::from(!c.inside);
                PoseRow {
                    t_s: row.t_s,
                    valid: true,
                    receiver_in_transmitter: c.receiver_in_transmitter,
                    inside: Some(c.inside),
                }
            } else {
                stats.invalid += 1;
                PoseRow {
                    inside: Some(false),
                    ..row
                }
            };
            out.write(&corrected)?;
        }
        out.finish().map(|_| ())
    });
    pb.finish_and_clear();
    if let Some(e) = format_error {
        return Err(e.into());
    }
    written.with_context(|| format!("cannot write {}", args.out.display()))?;
    eprintln!(
        "emcal correct: {} rows ({} invalid passed through, {} outside the fitted region) -> {}",
        stats.rows,
        stats.invalid,
        stats.outside,
        args.out.display()
    );
    Ok(())
}
