//! Displacement-field files that ITK reads as a displacement field and 3D
//! Slicer loads as a transform (`emcal export-field`): NRRD (`.nrrd`) and
//! MetaImage (`.mha`), one file each, little-endian raw 32-bit floats
//! (1e-5 mm steps at 100 mm, half the size of doubles), written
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
}

/// The formats, as named in messages.
pub const SUPPORTED: &str = ".nrrd (NRRD) and .mha (MetaImage)";

impl FieldFormat {
    /// The format a file name asks for, by its extension; anything else
    /// (ITK's HDF5 transform files `.h5` among them) is refused in words.
    pub fn of_path(path: &Path) -> Result<Self, String> {
        let ext = path
            .extension()
            .map(|e| e.to_string_lossy().to_ascii_lowercase())
            .unwrap_or_default();
        match ext.as_str() {
            "nrrd" => Ok(Self::Nrrd),
            "mha" => Ok(Self::MetaImage),
            "h5" | "hdf5" | "hdf" => Err(format!(
                "{}: ITK HDF5 transform files are not written (Slicer reads every .h5 transform in the \
                 resampling direction, so the file would have to hold the inverse of this field, which \
                 is not unique where the correction folds space near metal); write {SUPPORTED} \
                 instead, which Slicer loads as the same transform",
                path.display()
            )),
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
/// stays whole until the new one is complete).
pub fn write_displacement_field(
    path: &Path,
    grid: &DisplacementGrid,
    format: FieldFormat,
    notes: &[String],
) -> std::io::Result<()> {
    let header = match format {
        FieldFormat::Nrrd => nrrd_header(grid, notes),
        FieldFormat::MetaImage => mha_header(grid),
    };
    crate::io::write_atomic(path, |w| {
        w.write_all(header.as_bytes())?;
        write_values(w, grid)
    })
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
    fn formats_follow_the_extension_and_h5_is_refused_naming_the_supported_ones() {
        assert_eq!(FieldFormat::of_path(Path::new("a/F.NRRD")), Ok(FieldFormat::Nrrd));
        assert_eq!(
            FieldFormat::of_path(Path::new("F.mha")),
            Ok(FieldFormat::MetaImage)
        );
        let e = FieldFormat::of_path(Path::new("F.h5")).unwrap_err();
        assert!(
            e.contains(".nrrd") && e.contains(".mha") && e.contains("HDF5"),
            "{e}"
        );
        let e = FieldFormat::of_path(Path::new("F.nii")).unwrap_err();
        assert!(e.contains("unknown") && e.contains(".nrrd"), "{e}");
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
