//! Distortion models: a vector field from measured receiver position to the
//! position displacement `e_p = p_true - p_meas` (mm, transmitter frame) and
//! another to the orientation error vector `q_e` (vector part of the unit
//! quaternion of `R_true * R_meas^T`, scalar part >= 0). Fitting (stable
//! least squares on a normalised basis), prediction and correction
//! (METHOD.md eqs. 12-17). The family enum leaves room for RBFs.

use crate::core::basis::Normalisation;
use crate::core::coverage::SampledRegion;
use crate::core::pose::Pose;
use serde::{Deserialize, Serialize};

/// The function family of a field. Only polynomials so far; RBFs would be
/// another variant competing under the same cross-validation.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum FieldFamily {
    /// Trivariate polynomial of total degree `degree`.
    Polynomial { degree: u32 },
}

/// A fitted R^3 -> R^3 field on normalised coordinates.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct VectorField {
    pub family: FieldFamily,
    pub normalisation: Normalisation,
    /// One row (x, y, z component) per basis term, in the basis' order.
    pub coefficients: Vec<[f64; 3]>,
}

/// Position and orientation fields plus the region they are valid on.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DistortionModel {
    /// `e_p(p_meas)`: displacement to add to the measured position (mm).
    pub position: VectorField,
    /// `q_e(p_meas)`: vector part of the correcting rotation's quaternion.
    pub orientation: VectorField,
    /// Where the model was fitted; outside it corrections are flagged and limited.
    pub region: SampledRegion,
}

/// A corrected pose and whether it lies where the model was fitted.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Correction {
    pub receiver_in_transmitter: Pose,
    pub inside: bool,
}

impl DistortionModel {
    /// Correct one measured receiver pose (eqs. 15-17).
    pub fn correct(&self, _receiver_in_transmitter: &Pose) -> Correction {
        todo!("core::model::DistortionModel::correct")
    }
}
