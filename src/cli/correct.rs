//! `emcal correct`: apply a model to a pose CSV, streaming (constant memory
//! on files of any size), written atomically. Valid rows are corrected and
//! flagged `inside`; invalid rows pass through with `valid=0`, `inside=0`.
//!
//! Two threads: one reads, parses and corrects batches of rows, the other
//! formats and writes them. Ctrl-C (or SIGTERM) while correcting leaves no
//! temporary file, and an existing output file keeps its old content.

use crate::cli::progress;
use crate::core::model::DistortionModel;
use crate::io::FormatError;
use crate::io::model::load_model;
use crate::io::pose_csv::{PoseCsvReader, PoseCsvWriter, PoseRow};
use anyhow::Context;
use std::path::PathBuf;
use std::sync::mpsc::{Receiver, SyncSender, sync_channel};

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

/// Rows per batch handed from the parsing thread to the writing thread.
const BATCH_ROWS: usize = 4096;

/// What the parsing thread sends the writing thread.
enum Batch {
    Rows(Vec<PoseRow>),
    /// The input ended well: the output may be renamed into place.
    Done(CorrectStats),
    Failed(FormatError),
}

/// Correct one row (valid rows only; invalid ones pass through).
fn correct_row(model: &DistortionModel, row: PoseRow, stats: &mut CorrectStats) -> PoseRow {
    stats.rows += 1;
    if row.valid {
        let c = model.correct(&row.receiver_in_transmitter);
        stats.outside += u64::from(!c.inside);
        PoseRow {
            t_s: row.t_s,
            valid: true,
            receiver_in_transmitter: c.receiver_in_transmitter,
            inside: Some(c.inside),
            expected_error_mm: Some(c.expected_error_mm),
        }
    } else {
        stats.invalid += 1;
        PoseRow {
            inside: Some(false),
            expected_error_mm: Some(f64::NAN),
            ..row
        }
    }
}

/// Parse and correct on this thread, sending batches (recycled through
/// `empty`, so no allocation per batch once running).
fn produce<R: std::io::Read>(
    rows: PoseCsvReader<R>,
    model: &DistortionModel,
    full: &SyncSender<Batch>,
    empty: &Receiver<Vec<PoseRow>>,
) {
    let mut stats = CorrectStats::default();
    let mut rows = rows;
    loop {
        let mut batch = empty
            .try_recv()
            .unwrap_or_else(|_| Vec::with_capacity(BATCH_ROWS));
        batch.clear();
        let mut failed = None;
        for row in rows.by_ref() {
            match row {
                Ok(r) => batch.push(correct_row(model, r, &mut stats)),
                Err(e) => {
                    failed = Some(e);
                    break;
                }
            }
            if batch.len() == BATCH_ROWS {
                break;
            }
        }
        let last = batch.len() < BATCH_ROWS || failed.is_some();
        if !batch.is_empty() && full.send(Batch::Rows(batch)).is_err() {
            return; // the writer gave up
        }
        if let Some(e) = failed {
            let _ = full.send(Batch::Failed(e));
            return;
        }
        if last {
            let _ = full.send(Batch::Done(stats));
            return;
        }
    }
}

pub fn run(args: CorrectArgs) -> anyhow::Result<()> {
    let model = load_model(&args.model)?.model;
    if crate::io::same_file(&args.out, &args.input) || crate::io::same_file(&args.out, &args.model) {
        anyhow::bail!(
            "--out {} is one of the inputs; choose another output file",
            args.out.display()
        );
    }
    let file = std::fs::File::open(&args.input)
        .map_err(|e| FormatError::new(&args.input, None, format!("cannot open: {e}")))?;
    let len = file.metadata().map(|m| m.len()).unwrap_or(0);
    let pb = progress::bytes(len, "correcting");
    // the header is checked before the output is touched
    let rows = PoseCsvReader::new(pb.wrap_read(file), &args.input)?;
    let mut format_error: Option<FormatError> = None;
    let mut stats = CorrectStats::default();
    let (full_tx, full_rx) = sync_channel::<Batch>(4);
    let (empty_tx, empty_rx) = sync_channel::<Vec<PoseRow>>(8);
    let written = std::thread::scope(|s| {
        let model = &model;
        s.spawn(move || produce(rows, model, &full_tx, &empty_rx));
        // Parsing and correcting on one thread, formatting and writing on
        // this one; the output is renamed into place only after `Done`.
        crate::io::write_atomic(&args.out, |w| {
            let full_rx = full_rx;
            let mut out = PoseCsvWriter::new(w, true)?;
            loop {
                match full_rx.recv() {
                    Ok(Batch::Rows(batch)) => {
                        for row in &batch {
                            out.write(row)?;
                        }
                        let _ = empty_tx.try_send(batch);
                    }
                    Ok(Batch::Done(s)) => {
                        stats = s;
                        break;
                    }
                    Ok(Batch::Failed(e)) => {
                        let msg = e.to_string();
                        format_error = Some(e);
                        return Err(std::io::Error::other(msg));
                    }
                    Err(_) => return Err(std::io::Error::other("the parsing thread stopped")),
                }
            }
            out.finish().map(|_| ())
        })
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
