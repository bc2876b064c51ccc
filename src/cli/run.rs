//! `emcal run`: the whole guided calibration through the wizard, headless
//! (`--headless`) or in the GUI.

#[derive(Debug, clap::Args)]
pub struct RunArgs {}

pub fn run(_args: RunArgs) -> anyhow::Result<()> {
    anyhow::bail!("emcal run is not implemented yet")
}

/// No subcommand: the GUI on simulated trackers, or a clear error when the
/// binary was built without the `gui` feature.
pub fn open_gui() -> anyhow::Result<()> {
    #[cfg(feature = "gui")]
    {
        crate::app::gui::run_gui()
    }
    #[cfg(not(feature = "gui"))]
    {
        anyhow::bail!("this emcal was built without the `gui` feature; see `emcal --help` for the CLI")
    }
}
