//! Displacement-field files that ITK reads as a displacement field and 3D
//! Slicer loads as a transform (`emcal export-field`): NRRD (`.nrrd`) and
//! MetaImage (`.mha`), one file each, little-endian raw 32-bit floats
//! (1e-5 mm steps at 100 mm, half the size of doubles), and ITK's HDF5
//! transform file (`.h5`: a `DisplacementFieldTransform_double_3_3`, in
//! doubles, holding the inverse field: see
//! [`crate::core::inverse_field::sample_inverse`]), all written
//! atomically. The grid and what its vectors mean are in
//! [`crate::core::displacement`]; the keys below are those ITK's NRRD and
//! MetaImage readers pass to Slicer (docs/FORMATS.md, "Displacement field").

use crate::core::displacement::DisplacementGrid;
use std::io::Write;
use std::path::Path;

/// The file formats `export-field` writes.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FieldFormat {
    /// NRRD, header and data in one `.nrrd` file.
    Nrrd,
    /// MetaImage, header and data in one `.mha` file.
    MetaImage,
    /// ITK's HDF5 transform file (`.h5`, `.hdf5`): the inverse field as a
    /// `DisplacementFieldTransform`.
    ItkTransform,
}

/// The formats, as named in messages.
pub const SUPPORTED: &str = ".nrrd (NRRD), .mha (MetaImage) and .h5 (ITK transform)";

impl FieldFormat {
    /// The format a file name asks for, by its extension; anything else is
    /// refused in words.
    pub fn of_path(path: &Path) -> Result<Self, String> {
        let ext = path
            .extension()
            .map(|e| e.to_string_lossy().to_ascii_lowercase())
            .unwrap_or_default();
        match ext.as_str() {
            "nrrd" => Ok(Self::Nrrd),
            "mha" => Ok(Self::MetaImage),
            "h5" | "hdf5" => Ok(Self::ItkTransform),
            _ => Err(format!(
                "{}: unknown displacement-field format `.{ext}`; emcal writes {SUPPORTED}",
                path.display()
            )),
        }
    }
}

/// Key/value lines both formats carry: the NIfTI displacement-vector
/// intent code (1006) and Slicer's direction key (Slicer 5.10 and later
/// read "modeling" as the transform to parent, so the field corrects a
/// child node; older versions read every field as "resampling").
const INTENT_CODE: &str = "1006";
const FIELD_TYPE_KEY: &str = "displacement field type";
const FIELD_TYPE: &str = "modeling";

fn triple(v: [f64; 3], sep: &str) -> String {
    format!("{}{sep}{}{sep}{}", v[0], v[1], v[2])
}

/// The NRRD header (through the blank line that ends it). `notes` become
/// `#` comment lines.
pub fn nrrd_header(grid: &DisplacementGrid, notes: &[String]) -> String {
    let g = &grid.geometry;
    let s = g.spacing_mm;
    let mut h = String::from("NRRD0004\n");
    for n in notes {
        for line in n.lines() {
            h.push_str(&format!("# {line}\n"));
        }
    }
    h.push_str("type: float\ndimension: 4\nspace: left-posterior-superior\n");
    h.push_str(&format!("sizes: 3 {} {} {}\n", g.dims[0], g.dims[1], g.dims[2]));
    h.push_str(&format!("space directions: none ({s},0,0) (0,{s},0) (0,0,{s})\n"));
    h.push_str("kinds: vector domain domain domain\nendian: little\nencoding: raw\n");
    h.push_str(&format!("space origin: ({})\n", triple(g.origin_lps_mm, ",")));
    h.push_str("measurement frame: (1,0,0) (0,1,0) (0,0,1)\n");
    h.push_str(&format!(
        "intent_code:={INTENT_CODE}\n{FIELD_TYPE_KEY}:={FIELD_TYPE}\n\n"
    ));
    h
}

/// The MetaImage header (through `ElementDataFile = LOCAL`). MetaImage has
/// no comments; `notes` are not written.
pub fn mha_header(grid: &DisplacementGrid) -> String {
    let g = &grid.geometry;
    let s = g.spacing_mm;
    let mut h = String::from("ObjectType = Image\nNDims = 3\nBinaryData = True\n");
    h.push_str("BinaryDataByteOrderMSB = False\nCompressedData = False\n");
    h.push_str("TransformMatrix = 1 0 0 0 1 0 0 0 1\n");
    h.push_str(&format!("Offset = {}\n", triple(g.origin_lps_mm, " ")));
    h.push_str("CenterOfRotation = 0 0 0\nAnatomicalOrientation = RAI\n");
    h.push_str(&format!("ElementSpacing = {s} {s} {s}\n"));
    h.push_str(&format!("DimSize = {} {} {}\n", g.dims[0], g.dims[1], g.dims[2]));
    h.push_str("ElementNumberOfChannels = 3\nElementType = MET_FLOAT\n");
    h.push_str(&format!(
        "intent_code = {INTENT_CODE}\n{FIELD_TYPE_KEY} = {FIELD_TYPE}\n"
    ));
    h.push_str("ElementDataFile = LOCAL\n");
    h
}

/// Append the vectors, little-endian 32-bit floats, component fastest.
fn write_values(out: &mut dyn Write, grid: &DisplacementGrid) -> std::io::Result<()> {
    let mut buf = Vec::with_capacity(1 << 16);
    for v in &grid.values_lps_mm {
        for c in v {
            buf.extend_from_slice(&(*c as f32).to_le_bytes());
        }
        if buf.len() >= (1 << 16) - 12 {
            out.write_all(&buf)?;
            buf.clear();
        }
    }
    out.write_all(&buf)
}

/// Write `grid` to `path` in `format`, atomically (the old file, if any,
/// stays whole until the new one is complete). For
/// [`FieldFormat::ItkTransform`] `grid` is the inverse field
/// ([`crate::core::inverse_field::sample_inverse`]); `notes` go to NRRD only.
pub fn write_displacement_field(
    path: &Path,
    grid: &DisplacementGrid,
    format: FieldFormat,
    notes: &[String],
) -> std::io::Result<()> {
    let header = match format {
        FieldFormat::Nrrd => nrrd_header(grid, notes),
        FieldFormat::MetaImage => mha_header(grid),
        FieldFormat::ItkTransform => {
            return crate::io::write_atomic_by_path(path, |tmp| write_itk_transform(tmp, grid));
        }
    };
    crate::io::write_atomic(path, |w| {
        w.write_all(header.as_bytes())?;
        write_values(w, grid)
    })
}

/// ITK's name of the transform an `.h5` file holds.
pub const ITK_TRANSFORM_TYPE: &str = "DisplacementFieldTransform_double_3_3";

/// The layout ITK's HDF5 transform reader (`itk::HDF5TransformIO`) expects:
/// `/TransformGroup/0/TransformType` (one variable-length ASCII string),
/// `TransformFixedParameters` (the grid: size, origin, spacing, direction;
/// 18 doubles) and `TransformParameters` (the vectors, component fastest,
/// then x, y, z).
fn write_itk_transform(path: &Path, grid: &DisplacementGrid) -> std::io::Result<()> {
    use rust_hdf5::H5File;
    let fail = |e: rust_hdf5::Hdf5Error| std::io::Error::other(format!("HDF5: {e}"));
    let g = &grid.geometry;
    let mut fixed: Vec<f64> = g.dims.iter().map(|&n| n as f64).collect();
    fixed.extend(g.origin_lps_mm);
    fixed.extend([g.spacing_mm; 3]);
    fixed.extend([1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]);
    let file = H5File::create(path).map_err(fail)?;
    let transform = file
        .root_group()
        .create_group("TransformGroup")
        .and_then(|g| g.create_group("0"))
        .map_err(fail)?;
    transform
        .write_vlen_strings_ascii("TransformType", &[ITK_TRANSFORM_TYPE])
        .map_err(fail)?;
    for (name, data) in [
        ("TransformFixedParameters", fixed.as_slice()),
        ("TransformParameters", grid.values_lps_mm.as_flattened()),
    ] {
        transform
            .new_dataset::<f64>()
            .shape([data.len() as u64])
            .create(name)
            .and_then(|d| d.write_raw(data))
            .map_err(fail)?;
    }
    file.close().map_err(fail)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::core::displacement::GridGeometry;

    fn tiny() -> DisplacementGrid {
        DisplacementGrid {
            geometry: GridGeometry {
                origin_lps_mm: [-1.5, 2.0, 100.0],
                spacing_mm: 0.5,
                dims: [2, 1, 1],
            },
            values_lps_mm: vec![[1.0, -2.0, 0.25], [0.0, 0.0, -1.0]],
        }
    }

    #[test]
    fn formats_follow_the_extension_and_others_are_refused_naming_the_supported_ones() {
        assert_eq!(FieldFormat::of_path(Path::new("a/F.NRRD")), Ok(FieldFormat::Nrrd));
        assert_eq!(
            FieldFormat::of_path(Path::new("F.mha")),
            Ok(FieldFormat::MetaImage)
        );
        for name in ["F.h5", "F.HDF5"] {
            assert_eq!(
                FieldFormat::of_path(Path::new(name)),
                Ok(FieldFormat::ItkTransform)
            );
        }
        for name in ["F.nii", "F.hdf"] {
            let e = FieldFormat::of_path(Path::new(name)).unwrap_err();
            assert!(
                e.contains("unknown") && e.contains(".nrrd") && e.contains(".mha") && e.contains(".h5"),
                "{e}"
            );
        }
    }

    #[test]
    fn an_h5_file_has_itks_transform_layout_with_the_grid_in_its_fixed_parameters() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("f.h5");
        write_displacement_field(&p, &tiny(), FieldFormat::ItkTransform, &[]).unwrap();
        let file = rust_hdf5::H5File::open(&p).unwrap();
        let dataset = |name: &str| file.dataset(&format!("/TransformGroup/0/{name}")).unwrap();
        let kind = dataset("TransformType").read_vlen_strings().unwrap();
        assert_eq!(kind, [ITK_TRANSFORM_TYPE]);
        let fixed: Vec<f64> = dataset("TransformFixedParameters").read_raw().unwrap();
        let g = tiny().geometry;
        let mut want = vec![2.0, 1.0, 1.0];
        want.extend(g.origin_lps_mm);
        want.extend([g.spacing_mm; 3]);
        want.extend([1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]);
        assert_eq!(fixed, want);
        let values: Vec<f64> = dataset("TransformParameters").read_raw().unwrap();
        assert_eq!(values, [1.0, -2.0, 0.25, 0.0, 0.0, -1.0]);
        // no temporary sibling is left behind
        assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 1);
    }

    #[test]
    fn a_nrrd_file_is_its_header_then_little_endian_floats() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("f.nrrd");
        write_displacement_field(&p, &tiny(), FieldFormat::Nrrd, &["note".into()]).unwrap();
        let bytes = std::fs::read(&p).unwrap();
        let text = String::from_utf8_lossy(&bytes);
        let end = text.find("\n\n").unwrap() + 2;
        let header = &text[..end];
        for line in [
            "sizes: 3 2 1 1",
            "space directions: none (0.5,0,0) (0,0.5,0) (0,0,0.5)",
            "space origin: (-1.5,2,100)",
            "kinds: vector domain domain domain",
            "intent_code:=1006",
            "displacement field type:=modeling",
            "# note",
        ] {
            assert!(header.contains(line), "{line} missing in\n{header}");
        }
        let data = &bytes[end..];
        assert_eq!(data.len(), 6 * 4);
        let v: Vec<f32> = data
            .chunks_exact(4)
            .map(|c| f32::from_le_bytes(c.try_into().unwrap()))
            .collect();
        assert_eq!(v, [1.0, -2.0, 0.25, 0.0, 0.0, -1.0]);
    }
}
