//! Setup JSON: the two fixed transforms of the rig,
//! `{"transmitter_in_generator_marker": {"translation_mm": [x, y, z],
//! "rotation_wxyz": [w, x, y, z]}, "receiver_in_stylus_marker": {...}}`,
//! and optionally how well they are known (`"uncertainty"`: the rig step's
//! standard errors, [`SetupUncertainty`]). Unknown fields are rejected;
//! errors name the file and line.

use crate::core::hybrid::{Setup, SetupUncertainty};
use crate::core::pose::{Pose, pose_to_parts};
use crate::io::FormatError;
use serde::{Deserialize, Serialize};
use std::path::Path;

/// A pose as written in JSON files: translation (mm) and a scalar-first
/// unit quaternion.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PoseJson {
    pub translation_mm: [f64; 3],
    pub rotation_wxyz: [f64; 4],
}

impl PoseJson {
    pub fn from_pose(pose: &Pose) -> Self {
        let (translation_mm, rotation_wxyz) = pose_to_parts(pose);
        Self {
            translation_mm,
            rotation_wxyz,
        }
    }
    /// The pose (quaternion renormalised within 0.1 of unit norm, like
    /// `pose_from_parts`; one already unit to rounding is kept exactly).
    pub fn to_pose(&self) -> Result<Pose, crate::core::pose::PoseError> {
        let [x, y, z] = self.translation_mm;
        let [w, i, j, k] = self.rotation_wxyz;
        crate::io::recording::pose_from_values(&[x, y, z, w, i, j, k])
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct SetupJson {
    transmitter_in_generator_marker: PoseJson,
    receiver_in_stylus_marker: PoseJson,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    uncertainty: Option<SetupUncertainty>,
}

/// 1-based line of the first occurrence of `"key"` in `text`, if any.
pub(crate) fn line_of_key(text: &str, key: &str) -> Option<usize> {
    let quoted = format!("\"{key}\"");
    text.find(&quoted).map(|at| text[..at].matches('\n').count() + 1)
}

/// Map a serde_json error to a FormatError at its line.
pub(crate) fn json_error(path: &Path, e: &serde_json::Error) -> FormatError {
    let line = (e.line() > 0).then_some(e.line());
    // serde's message ends with " at line L column C"; the line is in the prefix already
    let msg = e.to_string();
    let msg = msg.split(" at line ").next().unwrap_or(&msg).to_string();
    FormatError::new(path, line, msg)
}

/// Largest translation a fixed transform of the set-up may have (mm, 10 m).
pub const MAX_SETUP_TRANSLATION_MM: f64 = 1.0e4;

/// Parse setup JSON text; `path` is only used in error messages.
pub fn parse_setup(text: &str, path: &Path) -> Result<Setup, FormatError> {
    parse_setup_with_uncertainty(text, path).map(|(s, _)| s)
}

/// [`parse_setup`] with the set-up's uncertainty, when the file has one.
pub fn parse_setup_with_uncertainty(
    text: &str,
    path: &Path,
) -> Result<(Setup, Option<SetupUncertainty>), FormatError> {
    let raw: SetupJson = serde_json::from_str(text).map_err(|e| json_error(path, &e))?;
    if let Some(u) = &raw.uncertainty
        && !u.is_valid()
    {
        return Err(FormatError::new(
            path,
            line_of_key(text, "uncertainty"),
            format!(
                "uncertainty: every sigma must be finite, >= 0 and at most {}",
                SetupUncertainty::MAX_SIGMA
            ),
        ));
    }
    let pose = |key: &str, p: &PoseJson| {
        // a fixed transform is a few hundred mm at most; 1e19 is a typo or
        // corruption, refused here rather than found as "poor coverage" later
        if let Some(v) = p
            .translation_mm
            .iter()
            .find(|v| v.abs() > MAX_SETUP_TRANSLATION_MM)
        {
            return Err(FormatError::new(
                path,
                line_of_key(text, key),
                format!("{key}: translation {v} mm is not physical (at most {MAX_SETUP_TRANSLATION_MM} mm)"),
            ));
        }
        p.to_pose()
            .map_err(|e| FormatError::new(path, line_of_key(text, key), format!("{key}: {e}")))
    };
    let setup = Setup {
        transmitter_in_generator_marker: pose(
            "transmitter_in_generator_marker",
            &raw.transmitter_in_generator_marker,
        )?,
        receiver_in_stylus_marker: pose("receiver_in_stylus_marker", &raw.receiver_in_stylus_marker)?,
    };
    Ok((setup, raw.uncertainty))
}

pub fn read_setup(path: &Path) -> Result<Setup, FormatError> {
    read_setup_with_uncertainty(path).map(|(s, _)| s)
}

/// [`read_setup`] with the set-up's uncertainty, when the file has one.
pub fn read_setup_with_uncertainty(path: &Path) -> Result<(Setup, Option<SetupUncertainty>), FormatError> {
    let text = std::fs::read_to_string(path)
        .map_err(|e| FormatError::new(path, None, format!("cannot read: {e}")))?;
    parse_setup_with_uncertainty(&text, path)
}

/// The setup as pretty JSON text (ends with a newline).
pub fn setup_to_json(setup: &Setup) -> String {
    setup_to_json_with(setup, None)
}

/// [`setup_to_json`] with the set-up's uncertainty (the rig step's).
pub fn setup_to_json_with(setup: &Setup, uncertainty: Option<&SetupUncertainty>) -> String {
    let raw = SetupJson {
        transmitter_in_generator_marker: PoseJson::from_pose(&setup.transmitter_in_generator_marker),
        receiver_in_stylus_marker: PoseJson::from_pose(&setup.receiver_in_stylus_marker),
        uncertainty: uncertainty.copied(),
    };
    // serialising plain arrays of finite floats cannot fail
    let mut s = serde_json::to_string_pretty(&raw).unwrap_or_default();
    s.push('\n');
    s
}

/// Write atomically.
pub fn write_setup(path: &Path, setup: &Setup) -> std::io::Result<()> {
    write_setup_with(path, setup, None)
}

/// [`write_setup`] with the set-up's uncertainty (the rig step's).
pub fn write_setup_with(
    path: &Path,
    setup: &Setup,
    uncertainty: Option<&SetupUncertainty>,
) -> std::io::Result<()> {
    let text = setup_to_json_with(setup, uncertainty);
    crate::io::write_atomic(path, |w| w.write_all(text.as_bytes()))
}
