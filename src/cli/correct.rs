//! `emcal correct`: apply a model to a pose CSV, streaming (constant memory
//! on files of any size), written atomically. Valid rows are corrected and
//! flagged `inside`; invalid rows pass through with `valid=0`, `inside=0`.
//!
//! Blocks in parallel, order kept: one thread reads the input in blocks of
//! whole lines, one worker per core parses, corrects and formats a block
//! at a time into its own output buffer, and this thread writes the
//! outputs in file order. Blocks and their buffers come from a fixed pool
//! and go back to it once written, so memory does not grow with the file
//! and nothing is allocated per row or per block once running. Ctrl-C (or
//! SIGTERM) while correcting leaves no temporary file, and an existing
//! output file keeps its old content.

use crate::cli::progress;
use crate::core::model::DistortionModel;
use crate::io::model::load_model;
use crate::io::pose_csv::{Columns, HEADER_CORRECTED, PoseCsvReader, PoseRow, parse_block, push_row_with_t};
use crate::io::{BlockReader, FormatError};
use anyhow::Context;
use std::path::PathBuf;
use std::sync::Mutex;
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

impl CorrectStats {
    fn add(&mut self, other: &Self) {
        self.rows += other.rows;
        self.invalid += other.invalid;
        self.outside += other.outside;
    }
}

/// Input bytes per block (about 1,500 rows): large enough that handing a
/// block between threads costs nothing per row, small enough that the pool
/// stays a few MB.
const BLOCK_BYTES: usize = 128 * 1024;

/// One block on its way through the threads; the buffers are reused.
struct Job {
    /// Position in the file (blocks are written in this order).
    seq: usize,
    /// The block's lines are `input[..input_len]` (the rest is scratch).
    input: Vec<u8>,
    input_len: usize,
    /// The input failed after the block's lines (read error, overlong line).
    read_error: Option<std::io::Error>,
    /// No block follows.
    last: bool,
    output: Vec<u8>,
    stats: CorrectStats,
    /// Lines in the block, or the bad line's index in it and the message.
    parsed: Result<usize, (usize, String)>,
}

impl Job {
    fn new() -> Self {
        Self {
            seq: 0,
            input: Vec::new(),
            input_len: 0,
            read_error: None,
            last: false,
            output: Vec::with_capacity(2 * BLOCK_BYTES),
            stats: CorrectStats::default(),
            parsed: Ok(0),
        }
    }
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

/// What a worker does with one block of input lines (whole lines, after
/// the header): parse, correct and append the output rows to `out`,
/// counting into `stats`. Returns the number of lines, or the bad line's
/// index in the block and its message.
pub fn correct_block(
    block: &[u8],
    columns: Columns,
    model: &DistortionModel,
    out: &mut Vec<u8>,
    stats: &mut CorrectStats,
) -> Result<usize, (usize, String)> {
    // (`t` passes through unchanged: its text is copied where it can be)
    parse_block(block, columns, true, |row, t_text| {
        push_row_with_t(out, &correct_row(model, row, stats), true, t_text);
    })
}

/// The reading thread: fill free blocks from the input, in order.
fn read_blocks<R: std::io::Read>(mut blocks: BlockReader<R>, free: &Receiver<Job>, work: &SyncSender<Job>) {
    let mut seq = 0;
    while let Ok(mut job) = free.recv() {
        job.seq = seq;
        seq += 1;
        (job.input_len, job.read_error) = match blocks.next_block(&mut job.input, BLOCK_BYTES) {
            Ok(n) => (n, None),
            Err((n, e)) => (n, Some(e)),
        };
        job.last = job.input_len == 0 || job.read_error.is_some();
        let last = job.last;
        if work.send(job).is_err() || last {
            return;
        }
    }
}

/// A worker: parse, correct and format whole blocks until the input ends.
fn work_blocks(
    queue: &Mutex<Receiver<Job>>,
    done: &SyncSender<Job>,
    model: &DistortionModel,
    columns: Columns,
) {
    loop {
        let job = match queue.lock() {
            Ok(rx) => rx.recv(),
            Err(_) => return,
        };
        let Ok(mut job) = job else { return };
        job.output.clear();
        job.stats = CorrectStats::default();
        let (out, stats) = (&mut job.output, &mut job.stats);
        // (a bug must not leave the writer waiting for this block forever)
        let parsed = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
            correct_block(&job.input[..job.input_len], columns, model, out, stats)
        }));
        job.parsed = parsed.unwrap_or_else(|_| Err((0, "internal error while correcting".to_string())));
        if done.send(job).is_err() {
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
    let (blocks, columns, header_lines) = PoseCsvReader::new(pb.wrap_read(file), &args.input)?.into_blocks();
    let workers = std::thread::available_parallelism().map_or(2, |n| n.get().clamp(1, 16));
    // Blocks in flight. The writer takes them in file order, so one worker
    // descheduled for a time slice (the reader and the writer share the
    // cores with the workers) holds up every block after its own; the pool
    // must outlast that (a block takes ~0.7 ms, a slice a few ms): with
    // 2 * workers + 2 blocks, 2 workers idled 30% of the time (measured).
    let pool = 4 * workers + 8;
    let mut format_error: Option<FormatError> = None;
    let mut stats = CorrectStats::default();
    let (free_tx, free_rx) = sync_channel::<Job>(pool);
    let (work_tx, work_rx) = sync_channel::<Job>(pool);
    // (room for the whole pool: a worker never waits to hand a block on)
    let (done_tx, done_rx) = sync_channel::<Job>(pool);
    for _ in 0..pool {
        let _ = free_tx.send(Job::new());
    }
    let work_rx = Mutex::new(work_rx);
    let input_path = &args.input;
    let written = std::thread::scope(|s| {
        let model = &model;
        s.spawn(move || read_blocks(blocks, &free_rx, &work_tx));
        for _ in 0..workers {
            let (queue, done) = (&work_rx, done_tx.clone());
            s.spawn(move || work_blocks(queue, &done, model, columns));
        }
        drop(done_tx);
        // The blocks in file order; the output is renamed into place only
        // after the last. Returning drops `free_tx` and `done_rx`, which
        // ends the other threads.
        crate::io::write_atomic(&args.out, |w| {
            let (free_tx, done_rx) = (free_tx, done_rx);
            w.write_all(HEADER_CORRECTED.as_bytes())?;
            w.write_all(b"\n")?;
            let mut early: Vec<Option<Job>> = (0..pool).map(|_| None).collect();
            let mut line = header_lines;
            for next in 0.. {
                // blocks in flight have `seq` in next..next + pool: one slot each
                let job = loop {
                    if let Some(j) = early[next % pool].take() {
                        break j;
                    }
                    let j = done_rx
                        .recv()
                        .map_err(|_| std::io::Error::other("a correcting thread stopped"))?;
                    if j.seq == next {
                        break j;
                    }
                    let slot = j.seq % pool;
                    early[slot] = Some(j);
                };
                let lines = match &job.parsed {
                    Ok(n) => *n,
                    Err((k, m)) => {
                        let e = FormatError::new(input_path, Some(line + k + 1), m.clone());
                        let msg = e.to_string();
                        format_error = Some(e);
                        return Err(std::io::Error::other(msg));
                    }
                };
                w.write_all(&job.output)?;
                stats.add(&job.stats);
                line += lines;
                if let Some(e) = &job.read_error {
                    let e = FormatError::new(input_path, Some(line + 1), format!("cannot read: {e}"));
                    let msg = e.to_string();
                    format_error = Some(e);
                    return Err(std::io::Error::other(msg));
                }
                if job.last {
                    break;
                }
                let _ = free_tx.send(job);
            }
            Ok(())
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
