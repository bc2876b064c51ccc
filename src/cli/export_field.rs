//! `emcal export-field`: a model's position correction as a displacement
//! field 3D Slicer loads as a transform (NRRD `.nrrd`, MetaImage `.mha`, or
//! an ITK transform file `.h5`, which holds the inverse field, the
//! direction ITK transforms and Slicer's reading of them take), over the
//! model's volume plus a margin. The orientation correction cannot be
//! carried by such a field; a note says so.

use crate::core::displacement::{
    AUTO_SPACINGS_MM, AUTO_TOLERANCE_MM, DEFAULT_PADDING_MM, auto_grid, displacement_grid,
    interpolation_error_mm,
};
use crate::core::inverse_field::{
    CHECK_SPACING_MM, INVERSE_MISS_MM, InverseCheck, MAX_MISSED_SHARE, auto_inverse_grid, check_inverse,
    inverse_geometry, sample_inverse,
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
    /// Displacement field to write: `.nrrd`, `.mha` or `.h5` (by the extension).
    #[arg(long)]
    pub out: PathBuf,
    /// Margin around the model's volume and fitted positions (mm).
    #[arg(long, default_value_t = DEFAULT_PADDING_MM, value_name = "MM", allow_negative_numbers = true)]
    pub padding_mm: f64,
    /// Node spacing (mm); default: the coarsest of 2, 1 and 0.5 mm at which
    /// linear interpolation follows the model to 0.03 mm inside its region
    /// (for `.h5`: at which the inverse gives the readings back to 0.03 mm).
    #[arg(long, value_name = "MM")]
    pub spacing_mm: Option<f64>,
    /// Replace an existing output file.
    #[arg(long)]
    pub force: bool,
    /// `.h5` only: write the inverse field even where it misses the
    /// correction by more than 0.5 mm at more than 0.1% of the model's
    /// region (where the correction folds space).
    #[arg(long)]
    pub allow_misses: bool,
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
    let (grid, error_mm, inverse_check) = match format {
        FieldFormat::ItkTransform => {
            let (grid, check) = match args.spacing_mm {
                Some(s) => {
                    let grid = sample_inverse(&model, inverse_geometry(&model, args.padding_mm, s)?);
                    let check = check_inverse(&model, &grid)?;
                    (grid, check)
                }
                None => auto_inverse_grid(&model, args.padding_mm)?,
            };
            refuse_missing_inverse(&check, grid.geometry.spacing_mm, args.allow_misses)?;
            (grid, check.held_mm, Some(check))
        }
        FieldFormat::Nrrd | FieldFormat::MetaImage => {
            let (grid, error_mm) = match args.spacing_mm {
                Some(s) => {
                    let grid = displacement_grid(&model, args.padding_mm, s)?;
                    let e = interpolation_error_mm(&model, &grid);
                    (grid, e)
                }
                None => auto_grid(&model, args.padding_mm)?,
            };
            (grid, error_mm, None)
        }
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
    let (nx, ny, nz) = (g.dims[0], g.dims[1], g.dims[2]);
    let out = args.out.display();
    match inverse_check {
        None => eprintln!(
            "emcal export-field: {nx} x {ny} x {nz} nodes every {} mm (largest displacement {max_mm:.2} mm; \
             linear interpolation within {error_mm:.3} mm of the model inside its region) -> {out}",
            g.spacing_mm
        ),
        Some(check) => eprintln!(
            "emcal export-field: {nx} x {ny} x {nz} nodes every {} mm (largest displacement {max_mm:.2} mm; \
             the inverse moves corrected positions back to the measured ones within {error_mm:.3} mm at {} \
             of {} readings inside the model's region, {CHECK_SPACING_MM} mm apart, within {:.3} mm at 99%, \
             mean {:.4} mm) -> {out}",
            g.spacing_mm,
            check.points - check.missed,
            check.points,
            check.p99_mm,
            check.mean_mm,
        ),
    }
    if error_mm > AUTO_TOLERANCE_MM {
        let finest = AUTO_SPACINGS_MM[AUTO_SPACINGS_MM.len() - 1];
        let share = inverse_check.map_or(String::new(), |c| {
            format!(
                " ({:.2}% of the checked readings beyond {AUTO_TOLERANCE_MM} mm)",
                100.0 * c.beyond_tolerance as f64 / c.points.max(1) as f64
            )
        });
        eprintln!(
            "warning: between the nodes the field strays up to {error_mm:.3} mm from the model{share}; a \
             smaller --spacing-mm (down to {finest} mm) follows it more closely (a smaller --padding-mm \
             leaves room for more nodes)"
        );
    }
    if inverse_check.is_some() {
        eprintln!(
            "note: the .h5 transform maps corrected positions to measured ones (ITK's resampling \
             direction; 3D Slicer reads it as the transform from parent, so the node it is applied to \
             gets the correction)"
        );
    }
    eprintln!("{ORIENTATION_NOTE}");
    Ok(())
}

/// Refuse an inverse field that misses the correction by more than
/// [`INVERSE_MISS_MM`] at more than [`MAX_MISSED_SHARE`] of the fitted
/// region, saying where, how much and why (a warning instead when fewer
/// miss, or with `allow`).
fn refuse_missing_inverse(check: &InverseCheck, spacing_mm: f64, allow: bool) -> anyhow::Result<()> {
    if check.missed == 0 {
        return Ok(());
    }
    let allow = allow || check.acceptable();
    let at = |v: [f64; 3]| format!("({:.1}, {:.1}, {:.1})", v[0], v[1], v[2]);
    let why = if let Some((a, b)) = check.ambiguous_example {
        format!(
            "at {} of them the field's reading is another one that the correction moves to the same \
             place (e.g. {} and {} mm), so the correction folds space and the inverse an .h5 file must \
             hold is not unique there",
            check.ambiguous,
            at(a),
            at(b)
        )
    } else if check.folded > 0 {
        format!(
            "the correction folds space at {} of them ({:.2}%: readings there and nearby are corrected to \
             the same places), so the inverse an .h5 file must hold is not unique",
            check.folded,
            100.0 * check.folded as f64 / check.points.max(1) as f64
        )
    } else {
        format!(
            "the correction compresses space there more than a grid of {spacing_mm} mm follows (or the \
             inverse lies beyond the grid)"
        )
    };
    let what = format!(
        "the .h5 transform misses the correction by more than {INVERSE_MISS_MM} mm at {} of {} readings \
         inside the model's region ({:.2}%; worst {:.1} mm, at reading {} mm): {why}",
        check.missed,
        check.points,
        100.0 * check.missed_share(),
        check.worst_mm,
        at(check.worst_at_mm)
    );
    if allow {
        let because = if check.acceptable() {
            format!("at most {}% of the readings", 100.0 * MAX_MISSED_SHARE)
        } else {
            "--allow-misses".to_string()
        };
        eprintln!(
            "warning: {what}; written anyway ({because}): where those readings correct to, the .h5 \
             file does not give them back"
        );
        return Ok(());
    }
    anyhow::bail!(
        "{what}. Write .nrrd or .mha instead (3D Slicer loads them as the correction itself, which needs \
         no inverse), try a smaller --spacing-mm, or pass --allow-misses to write the .h5 anyway"
    )
}
