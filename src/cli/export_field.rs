//! `emcal export-field`: a model's position correction as a displacement
//! field 3D Slicer loads as a transform (NRRD `.nrrd` or MetaImage `.mha`),
//! over the model's volume plus a margin. The orientation correction
//! cannot be carried by such a field; a note says so.

use crate::core::displacement::{
    AUTO_SPACINGS_MM, AUTO_TOLERANCE_MM, DEFAULT_PADDING_MM, auto_grid, displacement_grid,
    interpolation_error_mm,
};
use crate::io::displacement_field::{FieldFormat, write_displacement_field};
use crate::io::model::load_model;
use anyhow::Context;
use std::path::PathBuf;

#[derive(Debug, clap::Args)]
pub struct ExportFieldArgs {
    /// Model JSON written by `emcal fit`.
    #[arg(long)]
    pub model: PathBuf,
    /// Displacement field to write: `.nrrd` or `.mha` (by the extension).
    #[arg(long)]
    pub out: PathBuf,
    /// Margin around the model's volume and fitted positions (mm).
    #[arg(long, default_value_t = DEFAULT_PADDING_MM, value_name = "MM", allow_negative_numbers = true)]
    pub padding_mm: f64,
    /// Node spacing (mm); default: the coarsest of 2, 1 and 0.5 mm at which
    /// linear interpolation follows the model to 0.02 mm inside its region.
    #[arg(long, value_name = "MM")]
    pub spacing_mm: Option<f64>,
    /// Replace an existing output file.
    #[arg(long)]
    pub force: bool,
}

/// What cannot travel in the file, printed on every export.
pub const ORIENTATION_NOTE: &str = "note: a displacement field moves points only; the model's orientation \
correction is not in the file (use `emcal correct` or `emcal serve` for corrected orientations)";

pub fn run(args: ExportFieldArgs) -> anyhow::Result<()> {
    let format = FieldFormat::of_path(&args.out).map_err(anyhow::Error::msg)?;
    if crate::io::same_file(&args.out, &args.model) {
        anyhow::bail!(
            "--out {} is the model; choose another output file",
            args.out.display()
        );
    }
    crate::io::refuse_existing(&args.out, args.force, "displacement fields")?;
    let model = load_model(&args.model)?.model;
    let (grid, error_mm) = match args.spacing_mm {
        Some(s) => {
            let grid = displacement_grid(&model, args.padding_mm, s)?;
            let e = interpolation_error_mm(&model, &grid);
            (grid, e)
        }
        None => auto_grid(&model, args.padding_mm)?,
    };
    let g = grid.geometry;
    let notes = [
        format!(
            "emcal {} displacement field of {}",
            env!("CARGO_PKG_VERSION"),
            args.model.display()
        ),
        "vectors: correct(p) - p at measured EM positions p, mm, LPS (transmitter x and y negated)".into(),
        "Slicer: a modeling transform (to parent); apply it to the EM tool's transform node".into(),
        "orientation correction not included".into(),
    ];
    write_displacement_field(&args.out, &grid, format, &notes)
        .with_context(|| format!("cannot write {}", args.out.display()))?;
    let max_mm = grid
        .values_lps_mm
        .iter()
        .map(|v| (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt())
        .fold(0.0, f64::max);
    eprintln!(
        "emcal export-field: {} x {} x {} nodes every {} mm (largest displacement {max_mm:.2} mm; linear \
         interpolation within {error_mm:.3} mm of the model inside its region) -> {}",
        g.dims[0],
        g.dims[1],
        g.dims[2],
        g.spacing_mm,
        args.out.display()
    );
    if error_mm > AUTO_TOLERANCE_MM {
        let finest = AUTO_SPACINGS_MM[AUTO_SPACINGS_MM.len() - 1];
        eprintln!(
            "warning: between the nodes the field strays up to {error_mm:.3} mm from the model; a smaller \
             --spacing-mm (down to {finest} mm) follows it more closely (a smaller --padding-mm leaves \
             room for more nodes)"
        );
    }
    eprintln!("{ORIENTATION_NOTE}");
    Ok(())
}
