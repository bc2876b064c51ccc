//! Trivariate monomial bases of total degree r (METHOD.md eq. 12-14) on
//! centred and scaled coordinates, so the least-squares problems stay well
//! conditioned whatever the volume's size and position.

use serde::{Deserialize, Serialize};

/// Affine map from millimetres to the unit-ish coordinates the polynomials
/// are evaluated on: `u = (p - centre_mm) / half_extent_mm`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Normalisation {
    pub centre_mm: [f64; 3],
    pub half_extent_mm: [f64; 3],
}

/// Number of monomials of total degree <= r in three variables:
/// (r+1)(r+2)(r+3)/6 = 1, 4, 10, 20, 35 for r = 0..4.
pub fn n_terms(degree: u32) -> usize {
    let r = degree as usize;
    (r + 1) * (r + 2) * (r + 3) / 6
}
