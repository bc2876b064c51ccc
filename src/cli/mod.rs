//! The command-line face: argument parsing (clap) and one module per
//! subcommand. `main` calls [`main_with_args`]; no subcommand opens the GUI.

use clap::{Parser, Subcommand};
use std::process::ExitCode;

pub mod correct;
pub mod devices;
pub mod evaluate;
pub mod export_field;
pub mod fit;
pub mod latency;
pub mod plus;
pub mod progress;
pub mod record;
pub mod rig;
pub mod run;
pub mod serve;
pub mod simulate;

#[derive(Debug, Parser)]
#[command(
    name = "emcal",
    version,
    about = "Electromagnetic tracker distortion calibration (magneto-optic hybrid)"
)]
pub struct Cli {
    #[command(subcommand)]
    pub command: Option<Command>,
}

#[derive(Debug, Subcommand)]
pub enum Command {
    /// Simulate a hybrid rig and write recordings, setup and a truth grid.
    Simulate(simulate::SimulateArgs),
    /// Estimate the two fixed transforms from a recording of the rod turned near the transmitter.
    Rig(rig::RigArgs),
    /// Estimate the latency between the trackers from a recording (JSON to stdout).
    Latency(latency::LatencyArgs),
    /// Fit a distortion model to one or two calibration sweeps.
    Fit(fit::FitArgs),
    /// Correct EM poses with a model (streams, constant memory).
    Correct(correct::CorrectArgs),
    /// Error of a model on the simulator's truth grid.
    Evaluate(evaluate::EvaluateArgs),
    /// Write a model's position correction as a displacement field for 3D Slicer.
    ExportField(export_field::ExportFieldArgs),
    /// Run the whole guided calibration (headless or GUI).
    Run(run::RunArgs),
    /// List serial ports.
    Devices(devices::DevicesArgs),
    /// Record a session from real trackers into a recording CSV.
    Record(record::RecordArgs),
    /// Stream corrected receiver poses over OpenIGTLink.
    Serve(serve::ServeArgs),
    /// Import or export PLUS sequence files.
    #[command(subcommand)]
    Plus(plus::PlusCommand),
}

/// Exit codes: 0 ok, 1 failed, 2 usage (clap's own).
pub fn main_with_args() -> ExitCode {
    let cli = match Cli::try_parse() {
        Ok(c) => c,
        Err(e) => {
            let _ = e.print();
            return if e.use_stderr() {
                ExitCode::from(2)
            } else {
                ExitCode::SUCCESS
            };
        }
    };
    match run(cli) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("emcal: error: {e:#}");
            ExitCode::from(1)
        }
    }
}

fn run(cli: Cli) -> anyhow::Result<()> {
    match cli.command {
        None => run::open_gui(),
        Some(Command::Simulate(a)) => simulate::run(a),
        Some(Command::Rig(a)) => rig::run(a),
        Some(Command::Latency(a)) => latency::run(a),
        Some(Command::Fit(a)) => fit::run(a),
        Some(Command::Correct(a)) => correct::run(a),
        Some(Command::Evaluate(a)) => evaluate::run(a),
        Some(Command::ExportField(a)) => export_field::run(a),
        Some(Command::Run(a)) => run::run(a),
        Some(Command::Devices(a)) => devices::run(a),
        Some(Command::Record(a)) => record::run(a),
        Some(Command::Serve(a)) => serve::run(a),
        Some(Command::Plus(c)) => plus::run(c),
    }
}
