//! The `emcal` binary: no subcommand opens the wizard GUI on simulated
//! trackers; subcommands run the headless CLI (see `emcal --help`).

fn main() -> std::process::ExitCode {
    emcal::cli::main_with_args()
}
