//! The egui face of the wizard (eframe/egui/egui_plot/rfd): one file per
//! step plus widgets; it turns clicks into wizard events and shows the
//! wizard's state. The only module that imports GUI crates.

/// Open the wizard window (the default when `emcal` runs with no subcommand).
pub fn run_gui() -> anyhow::Result<()> {
    anyhow::bail!("the GUI is not built yet")
}
