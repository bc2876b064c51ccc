//! Model selection by cross-validation (METHOD.md section 2.5): the paper's
//! 2-fold scheme for two sweeps, K-fold on spatially contiguous blocks for
//! one, and the estimated accuracy of eq. 18.

use serde::{Deserialize, Serialize};

/// Cross-validation scheme used.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum CvScheme {
    /// Two sweeps V and V' (paper, steps 1-6).
    TwoFold,
    /// One sweep, K folds on spatially contiguous blocks.
    KFold { k: usize },
}

/// Cross-validated error of one candidate degree.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct CvRow {
    pub degree: u32,
    /// Mean held-out position error (mm), `(eps + eps')/2` for two sweeps.
    pub position_mm: f64,
    /// Mean held-out orientation error (deg).
    pub orientation_deg: f64,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CvReport {
    pub scheme: CvScheme,
    pub rows: Vec<CvRow>,
    pub chosen_position_degree: u32,
    pub chosen_orientation_degree: u32,
    /// Eq. 18 for the chosen position degree (mm).
    pub estimated_accuracy_mm: f64,
    /// Same for orientation (deg).
    pub estimated_accuracy_deg: f64,
}
