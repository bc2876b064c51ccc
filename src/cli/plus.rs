//! `emcal plus import|export`: PLUS sequence files <-> recordings.
//!
//! - `emcal plus import --in F.igs.mha --map StylusToTracker=stylus
//!   --map ReferenceToTracker=generator --map ReceiverToTransmitter=receiver
//!   --out rec.csv` writes a recording CSV (without `--map`, the default
//!   names `StylusToTracker`, `GeneratorToTracker`, `ReceiverToTransmitter`
//!   are used where the file has them);
//! - `emcal plus export --in rec.csv --out F.igs.mha` writes a tracking-only
//!   sequence from a recording CSV, or from a pose CSV (`t,valid,x,...`,
//!   e.g. the output of `emcal correct`) as one transform (`--name`).

use crate::core::sample::Tool;
use crate::io::plus;
use crate::io::recording::RecordingCsvWriter;
use anyhow::Context;
use std::path::PathBuf;

#[derive(Debug, clap::Subcommand)]
pub enum PlusCommand {
    /// Import tracking data from a PLUS sequence file (.igs.mha, .seq.mha, .igs.nrrd) as a recording CSV.
    Import(ImportArgs),
    /// Export a recording CSV or a (corrected) pose CSV as a tracking-only PLUS sequence file.
    Export(ExportArgs),
}

#[derive(Debug, clap::Args)]
pub struct ImportArgs {
    /// PLUS sequence file to read.
    #[arg(long = "in", value_name = "FILE")]
    pub input: PathBuf,
    /// Which transform is which tool: NAME=TOOL, TOOL one of stylus, generator, receiver (repeatable).
    #[arg(long = "map", value_name = "NAME=TOOL", value_parser = parse_map)]
    pub map: Vec<(String, Tool)>,
    /// Recording CSV to write.
    #[arg(long, value_name = "FILE")]
    pub out: PathBuf,
}

#[derive(Debug, clap::Args)]
pub struct ExportArgs {
    /// Recording CSV, or pose CSV (header `t,valid,x,y,z,qw,qx,qy,qz[,inside]`).
    #[arg(long = "in", value_name = "FILE")]
    pub input: PathBuf,
    /// Sequence file to write (.igs.mha; .igs.nrrd for the NRRD form).
    #[arg(long, value_name = "FILE")]
    pub out: PathBuf,
    /// Transform names for tools of a recording: NAME=TOOL (repeatable).
    #[arg(long = "map", value_name = "NAME=TOOL", value_parser = parse_map)]
    pub map: Vec<(String, Tool)>,
    /// Transform name for a pose CSV.
    #[arg(long, default_value = "ReceiverToTransmitter")]
    pub name: String,
}

/// Parse `NAME=TOOL`.
pub fn parse_map(s: &str) -> Result<(String, Tool), String> {
    let (name, tool) = s
        .split_once('=')
        .ok_or_else(|| format!("expected NAME=TOOL, got {s:?}"))?;
    let tool =
        Tool::parse(tool).ok_or_else(|| format!("unknown tool {:?} ({})", tool.trim(), Tool::NAMES))?;
    let name = name.trim();
    if name.is_empty() || name.contains(char::is_whitespace) {
        return Err(format!("bad transform name {name:?}"));
    }
    Ok((name.to_string(), tool))
}

pub fn run(c: PlusCommand) -> anyhow::Result<()> {
    match c {
        PlusCommand::Import(a) => import(a),
        PlusCommand::Export(a) => export(a),
    }
}

/// Stream the file's frames straight into the output CSV (constant memory,
/// whatever the file's size; the output is renamed into place only when the
/// whole file converted).
fn import(a: ImportArgs) -> anyhow::Result<()> {
    let (map, all_required) = if a.map.is_empty() {
        let m: Vec<(String, Tool)> = [Tool::Stylus, Tool::Generator, Tool::Receiver]
            .into_iter()
            .map(|t| (plus::default_transform_name(t).to_string(), t))
            .collect();
        (m, false)
    } else {
        (a.map, true)
    };
    let frames = plus::SequenceReader::open(&a.input)?;
    let mut conv = plus::FrameConverter::new(&map, all_required, &a.input);
    let mut format_error = None;
    let mut n_frames = 0usize;
    let written = crate::io::write_atomic(&a.out, |w| {
        let mut out = RecordingCsvWriter::new(w)?;
        let run = || -> Result<(), ImportError> {
            for (i, f) in frames.enumerate() {
                let f = f?;
                n_frames += 1;
                conv.convert(i, &f, |s| out.write(&s).map_err(ImportError::Io))?;
            }
            conv.finish()?;
            Ok(())
        };
        match run() {
            Ok(()) => out.finish(),
            Err(ImportError::Io(e)) => Err(e),
            Err(ImportError::Format(e)) => {
                let msg = e.to_string();
                format_error = Some(e);
                Err(std::io::Error::other(msg))
            }
        }
    });
    if let Some(e) = format_error {
        if all_required {
            return Err(e.into());
        }
        return Err(
            anyhow::Error::from(e).context("no --map given, so the default transform names were looked for")
        );
    }
    written.with_context(|| format!("writing {}", a.out.display()))?;
    eprintln!(
        "imported {n_frames} frames, {} samples into {}",
        conv.samples,
        a.out.display()
    );
    Ok(())
}

/// Why a streamed import stopped.
enum ImportError {
    Io(std::io::Error),
    Format(crate::io::FormatError),
}

impl From<crate::io::FormatError> for ImportError {
    fn from(e: crate::io::FormatError) -> Self {
        ImportError::Format(e)
    }
}

fn export(a: ExportArgs) -> anyhow::Result<()> {
    let text = std::fs::read_to_string(&a.input).with_context(|| format!("reading {}", a.input.display()))?;
    let header = text
        .lines()
        .map(str::trim)
        .find(|l| !l.is_empty() && !l.starts_with('#'))
        .unwrap_or("");
    let seq = if header.starts_with("device,") {
        let rec = crate::io::recording::read_recording(&a.input)?;
        let names: Vec<(Tool, String)> = a.map.into_iter().map(|(n, t)| (t, n)).collect();
        plus::recording_to_sequence(&rec, &names)
    } else if header.starts_with("t,") {
        plus::pose_csv_to_sequence(&a.input, &a.name)?
    } else {
        anyhow::bail!(
            "{}:1: neither a recording CSV (device,tool,...) nor a pose CSV (t,valid,...)",
            a.input.display()
        );
    };
    plus::write_sequence(&a.out, &seq).with_context(|| format!("writing {}", a.out.display()))?;
    eprintln!("exported {} frames to {}", seq.frames.len(), a.out.display());
    Ok(())
}
