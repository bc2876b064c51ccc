//! Model JSON (versioned; schema in `assets/model.schema.json`) and report
//! JSON (schema in `assets/report.schema.json`).
//!
//! A model file holds everything needed to correct poses (the position and
//! orientation fields with their coordinate normalisation and the sampled
//! region that guards extrapolation) and everything needed to judge it (the
//! fit report: CV table, latency, point counts, coverage, warnings), plus
//! the frame convention in words, units, creation time and emcal version.
//! Loading rejects other formats and versions, unknown fields, coefficient
//! counts that do not match the degree and non-finite numbers, naming the
//! file and, where it can, the line.

use crate::core::alarm::WitnessReference;
use crate::core::calibration::{FitReport, PointCounts};
use crate::core::coverage::TargetVolume;
use crate::core::model::{DistortionModel, FieldFamily, VectorField};
use crate::core::robust::Rejections;
use crate::core::selection::{CvReport, CvRow, CvScheme};
use crate::core::temporal::LatencyReport;
use crate::io::FormatError;
use crate::io::setup::{json_error, line_of_key};
use chrono::{DateTime, SecondsFormat, Utc};
use serde::{Deserialize, Serialize};
use std::path::Path;

/// `format` field of a model file.
pub const MODEL_FORMAT: &str = "emcal-model";
/// `format` field of a report file.
pub const REPORT_FORMAT: &str = "emcal-report";
/// The version this emcal writes and reads.
pub const VERSION: u32 = 1;

/// The frame convention, in words, stored in every model file.
pub const FRAME_CONVENTION: &str = "Poses are the receiver frame expressed in the EM transmitter frame \
(receiver_in_transmitter, mapping receiver coordinates to transmitter coordinates), translation in mm, \
rotation as a scalar-first unit quaternion. Both fields are evaluated at the MEASURED position p_meas, \
normalised as u = (p_meas - centre_mm) / half_extent_mm. position: e_p(p_meas) = p_true - p_meas (mm), \
corrected position p = p_meas + e_p. orientation: q_e(p_meas) = vector part of the unit quaternion of \
R_true * R_meas^T (scalar part >= 0, recovered as sqrt(1 - |q_e|^2)); corrected rotation R = R(q_e) * R_meas. \
Coefficients: one [x, y, z] row per monomial u_x^i u_y^j u_z^k of total degree <= degree, in the order of \
emcal::core::basis.";

/// Units of the quantities in the file.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Units {
    pub position: String,
    pub orientation: String,
    pub time: String,
}

impl Default for Units {
    fn default() -> Self {
        Self {
            position: "mm".into(),
            orientation: "quaternion vector part (dimensionless); errors in deg".into(),
            time: "s (latency in ms)".into(),
        }
    }
}

/// Serde default of a flag that is true unless stated (older files).
pub fn yes() -> bool {
    true
}

/// The whole model file.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ModelFile {
    pub format: String,
    pub version: u32,
    pub emcal_version: String,
    /// Creation time, RFC 3339.
    pub created: DateTime<Utc>,
    pub frame_convention: String,
    pub units: Units,
    /// The volume the operator meant to calibrate (mm, transmitter frame).
    pub target_volume: TargetVolume,
    /// Fields, normalisation, chosen degrees (in `family`) and the region.
    pub model: DistortionModel,
    /// The fit report: CV table, latency, point counts, coverage, warnings.
    pub report: FitReport,
}

impl ModelFile {
    /// A new file for a model and its report, stamped now.
    pub fn new(model: &DistortionModel, report: &FitReport) -> Self {
        Self {
            format: MODEL_FORMAT.into(),
            version: VERSION,
            emcal_version: env!("CARGO_PKG_VERSION").into(),
            created: now_seconds(),
            frame_convention: FRAME_CONVENTION.into(),
            units: Units::default(),
            target_volume: report.volume,
            model: model.clone(),
            report: report.clone(),
        }
    }
}

fn now_seconds() -> DateTime<Utc> {
    // whole seconds keep the RFC 3339 text short and exactly round-trippable
    let now = Utc::now();
    DateTime::from_timestamp(now.timestamp(), 0).unwrap_or(now)
}

#[derive(Deserialize)]
struct Header {
    format: Option<serde_json::Value>,
    version: Option<serde_json::Value>,
}

/// Check `format` and `version` before anything else, so a newer file gets
/// "unsupported version" rather than a confusing field error.
fn check_header(text: &str, path: &Path, format: &str) -> Result<(), FormatError> {
    let h: Header = serde_json::from_str(text).map_err(|e| json_error(path, &e))?;
    let line = |k| line_of_key(text, k);
    match h.format {
        Some(serde_json::Value::String(f)) if f == format => {}
        Some(other) => {
            return Err(FormatError::new(
                path,
                line("format"),
                format!("not an {format} file (format is {other})"),
            ));
        }
        None => {
            return Err(FormatError::new(
                path,
                None,
                format!("not an {format} file (no `format` field)"),
            ));
        }
    }
    match h.version {
        Some(serde_json::Value::Number(n)) if n.as_u64() == Some(u64::from(VERSION)) => Ok(()),
        Some(v) => Err(FormatError::new(
            path,
            line("version"),
            format!(
                "unsupported {format} version {v}; this emcal ({}) reads version {VERSION}",
                env!("CARGO_PKG_VERSION")
            ),
        )),
        None => Err(FormatError::new(
            path,
            None,
            format!("{format} file has no `version` field"),
        )),
    }
}

fn finite(v: f64) -> bool {
    v.is_finite()
}

fn check_volume(v: &TargetVolume, what: &str) -> Result<(), String> {
    if !v.centre_mm.iter().all(|&x| finite(x)) || !v.size_mm.iter().all(|&x| finite(x) && x > 0.0) {
        return Err(format!("{what}: centre must be finite and sizes positive"));
    }
    Ok(())
}

fn check_field(f: &VectorField, what: &str) -> Result<(), String> {
    // one validation for the engine and files (degree limit, coefficient
    // counts and sizes, normalisation, spline data)
    f.validate().map_err(|e| format!("{what}: {e}"))
}

/// Semantic checks of a parsed model file: (message, key to locate the line).
fn check_model_file(m: &ModelFile) -> Result<(), (String, &'static str)> {
    check_field(&m.model.position, "model.position").map_err(|e| (e, "position"))?;
    check_field(&m.model.orientation, "model.orientation").map_err(|e| (e, "orientation"))?;
    check_volume(&m.model.region.volume, "model.region.volume").map_err(|e| (e, "region"))?;
    check_volume(&m.target_volume, "target_volume").map_err(|e| (e, "target_volume"))?;
    if !(0.0..=1.0).contains(&m.report.coverage_fraction) {
        return Err((
            "report.coverage_fraction must lie in [0, 1]".into(),
            "coverage_fraction",
        ));
    }
    Ok(())
}

/// Parse model JSON text; `path` is only used in error messages.
pub fn parse_model(text: &str, path: &Path) -> Result<ModelFile, FormatError> {
    check_header(text, path, MODEL_FORMAT)?;
    let m: ModelFile = serde_json::from_str(text).map_err(|e| json_error(path, &e))?;
    check_model_file(&m).map_err(|(msg, key)| FormatError::new(path, line_of_key(text, key), msg))?;
    Ok(m)
}

/// Load a model file.
pub fn load_model(path: &Path) -> Result<ModelFile, FormatError> {
    let text = std::fs::read_to_string(path)
        .map_err(|e| FormatError::new(path, None, format!("cannot read: {e}")))?;
    parse_model(&text, path)
}

/// The model file as pretty JSON text; fails (InvalidData) if the result
/// would not load back (e.g. a non-finite number, which JSON cannot hold).
pub fn model_to_json(file: &ModelFile) -> std::io::Result<String> {
    let mut text = serde_json::to_string_pretty(file).map_err(std::io::Error::other)?;
    text.push('\n');
    parse_model(&text, Path::new("<model being saved>"))
        .map_err(|e| std::io::Error::new(std::io::ErrorKind::InvalidData, e.to_string()))?;
    Ok(text)
}

/// Save a model and its report atomically.
pub fn save_model(path: &Path, model: &DistortionModel, report: &FitReport) -> std::io::Result<()> {
    save_model_file(path, &ModelFile::new(model, report))
}

/// Save a prepared model file atomically.
pub fn save_model_file(path: &Path, file: &ModelFile) -> std::io::Result<()> {
    let text = model_to_json(file)?;
    crate::io::write_atomic(path, |w| w.write_all(text.as_bytes()))
}

/// The report JSON of a fit: the headline numbers at top level, the full
/// latency report alongside.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ReportFile {
    pub format: String,
    pub version: u32,
    pub emcal_version: String,
    pub created: DateTime<Utc>,
    pub latency_ms: f64,
    pub latency_sigma_ms: f64,
    pub drift_ppm: f64,
    /// Cross-validated error of every candidate: position (mm), orientation (deg).
    pub cv: Vec<CvRow>,
    pub cv_scheme: CvScheme,
    pub chosen_position: FieldFamily,
    pub chosen_orientation: FieldFamily,
    /// Why those candidates won.
    #[serde(default)]
    pub selection_reason: String,
    /// Eq. 18 (mm and deg).
    pub estimated_accuracy_mm: f64,
    pub estimated_accuracy_deg: f64,
    /// Eq. 18 as the paper defines it (noise included), mm and deg.
    #[serde(default)]
    pub eq18_accuracy_mm: f64,
    #[serde(default)]
    pub eq18_accuracy_deg: f64,
    /// RMS noise of one hybrid pair (mm, deg; `selection::pair_noise_rms`).
    #[serde(default)]
    pub noise_position_rms_mm: f64,
    #[serde(default)]
    pub noise_orientation_rms_deg: f64,
    /// Fraction of held-out points scored by the CV (inside their training region).
    #[serde(default = "crate::core::selection::one")]
    pub held_out_inside_fraction: f64,
    pub points: PointCounts,
    /// Pairs the robust gates removed, by reason.
    #[serde(default)]
    pub rejected: Rejections,
    pub coverage_fraction: f64,
    /// Share of the target volume the model's guard counts as inside.
    #[serde(default = "crate::core::selection::one")]
    pub inside_fraction: f64,
    pub volume: TargetVolume,
    pub uncorrected_mean_mm: f64,
    pub corrected_residual_mean_mm: f64,
    /// The held-out error beats no correction.
    #[serde(default = "crate::io::model::yes")]
    pub better_than_uncorrected: bool,
    pub warnings: Vec<String>,
    /// The whole temporal calibration (method, drift sigma, speed, notes).
    pub latency: LatencyReport,
    /// The witness receiver's reference reading, when the sweeps had one.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub witness: Option<WitnessReference>,
}

impl ReportFile {
    pub fn from_fit(r: &FitReport) -> Self {
        Self {
            format: REPORT_FORMAT.into(),
            version: VERSION,
            emcal_version: env!("CARGO_PKG_VERSION").into(),
            created: now_seconds(),
            latency_ms: r.latency.latency_ms,
            latency_sigma_ms: r.latency.sigma_ms,
            drift_ppm: r.latency.drift_ppm,
            cv: r.cv.rows.clone(),
            cv_scheme: r.cv.scheme,
            chosen_position: r.cv.chosen_position,
            chosen_orientation: r.cv.chosen_orientation,
            selection_reason: r.cv.reason.clone(),
            estimated_accuracy_mm: r.cv.estimated_accuracy_mm,
            estimated_accuracy_deg: r.cv.estimated_accuracy_deg,
            eq18_accuracy_mm: r.cv.eq18_position_mm,
            eq18_accuracy_deg: r.cv.eq18_orientation_deg,
            noise_position_rms_mm: r.cv.noise_position_rms_mm,
            noise_orientation_rms_deg: r.cv.noise_orientation_rms_deg,
            held_out_inside_fraction: r.cv.held_out_inside_fraction,
            points: r.points.clone(),
            rejected: r.rejected,
            coverage_fraction: r.coverage_fraction,
            inside_fraction: r.inside_fraction,
            volume: r.volume,
            uncorrected_mean_mm: r.uncorrected_mean_mm,
            corrected_residual_mean_mm: r.corrected_residual_mean_mm,
            better_than_uncorrected: r.better_than_uncorrected,
            warnings: r.warnings.clone(),
            latency: r.latency.clone(),
            witness: r.witness,
        }
    }

    /// Back to the engine's type (the full latency report wins over the
    /// top-level copies, which are for readers).
    pub fn to_fit_report(&self) -> FitReport {
        FitReport {
            latency: self.latency.clone(),
            cv: CvReport {
                scheme: self.cv_scheme,
                rows: self.cv.clone(),
                chosen_position: self.chosen_position,
                chosen_orientation: self.chosen_orientation,
                reason: self.selection_reason.clone(),
                estimated_accuracy_mm: self.estimated_accuracy_mm,
                estimated_accuracy_deg: self.estimated_accuracy_deg,
                eq18_position_mm: self.eq18_accuracy_mm,
                eq18_orientation_deg: self.eq18_accuracy_deg,
                noise_position_rms_mm: self.noise_position_rms_mm,
                noise_orientation_rms_deg: self.noise_orientation_rms_deg,
                held_out_inside_fraction: self.held_out_inside_fraction,
            },
            points: self.points.clone(),
            rejected: self.rejected,
            volume: self.volume,
            coverage_fraction: self.coverage_fraction,
            inside_fraction: self.inside_fraction,
            uncorrected_mean_mm: self.uncorrected_mean_mm,
            corrected_residual_mean_mm: self.corrected_residual_mean_mm,
            better_than_uncorrected: self.better_than_uncorrected,
            warnings: self.warnings.clone(),
            witness: self.witness,
        }
    }
}

/// Report JSON text (pretty, newline-terminated).
pub fn report_to_json(report: &FitReport) -> std::io::Result<String> {
    let mut text =
        serde_json::to_string_pretty(&ReportFile::from_fit(report)).map_err(std::io::Error::other)?;
    text.push('\n');
    Ok(text)
}

/// Write a fit report atomically.
pub fn write_report(path: &Path, report: &FitReport) -> std::io::Result<()> {
    let text = report_to_json(report)?;
    crate::io::write_atomic(path, |w| w.write_all(text.as_bytes()))
}

/// Parse report JSON text.
pub fn parse_report(text: &str, path: &Path) -> Result<ReportFile, FormatError> {
    check_header(text, path, REPORT_FORMAT)?;
    serde_json::from_str(text).map_err(|e| json_error(path, &e))
}

/// Read a report file.
pub fn read_report(path: &Path) -> Result<ReportFile, FormatError> {
    let text = std::fs::read_to_string(path)
        .map_err(|e| FormatError::new(path, None, format!("cannot read: {e}")))?;
    parse_report(&text, path)
}

/// RFC 3339 text of a creation time (as written in the files).
pub fn rfc3339(t: &DateTime<Utc>) -> String {
    t.to_rfc3339_opts(SecondsFormat::Secs, true)
}
