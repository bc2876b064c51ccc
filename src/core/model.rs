//! Distortion models: a vector field from measured receiver position to the
//! position displacement `e_p = p_true - p_meas` (mm, transmitter frame) and
//! another to the orientation error vector `q_e` (vector part of the unit
//! quaternion of `R_true * R_meas^T`, scalar part >= 0). Fitting (stable
//! least squares on a normalised basis), prediction and correction
//! (`docs/METHOD.md` sections 3 and 6, paper eqs. 12-17). The family enum leaves room for RBFs.
//!
//! Fitting goes through [`LeastSquares`]: a Householder QR of the normalised
//! design matrix at the highest candidate degree, reduced to its triangular
//! factor `R` and `Q^T b`. Because the basis order is nested (see
//! [`crate::core::basis`]), the leading `k x k` block of `R` solves every
//! lower degree too, for all right-hand sides at once (the three position
//! and three orientation components). Reduced systems of disjoint point sets
//! (cross-validation folds) combine by stacking their factors and one small
//! QR, which is as stable as factorising all the rows again, so
//! cross-validation and the final fit touch each data row once.

use crate::core::basis::{self, MAX_DEGREE, Normalisation, n_terms};
use crate::core::coverage::SampledRegion;
use crate::core::hybrid::Pair;
use crate::core::pose::Pose;
use crate::core::spline::{SplineData, SplineField};
use nalgebra::{DMatrix, Quaternion, Translation3, UnitQuaternion};
use serde::{Deserialize, Serialize};

/// A model family and its hyper-parameters: one candidate of the
/// cross-validation ([`crate::core::selection`]) and the kind of a fitted
/// [`VectorField`].
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
pub enum FieldFamily {
    /// Trivariate polynomial of total degree `degree`.
    Polynomial { degree: u32 },
    /// Smoothing cubic polyharmonic spline with centres about
    /// `centre_spacing_mm` apart, relative smoothing `smoothing` and a
    /// polynomial tail of degree `tail_degree` ([`crate::core::spline`]).
    Spline {
        centre_spacing_mm: f64,
        smoothing: f64,
        tail_degree: u32,
    },
}

impl FieldFamily {
    /// Short label for tables and plots: "poly 3", "spline 25 mm / 1e-4".
    pub fn label(&self) -> String {
        match self {
            FieldFamily::Polynomial { degree } => format!("poly {degree}"),
            FieldFamily::Spline {
                centre_spacing_mm,
                smoothing,
                tail_degree,
            } => format!("spline {centre_spacing_mm:.0} mm / {smoothing:.0e} + poly {tail_degree}"),
        }
    }

    /// The polynomial degree, for polynomial candidates.
    pub fn degree(&self) -> Option<u32> {
        match self {
            FieldFamily::Polynomial { degree } => Some(*degree),
            FieldFamily::Spline { .. } => None,
        }
    }

    /// Degree of the polynomial part: the degree of a polynomial, the tail
    /// degree of a spline (which adds local detail on top of it).
    pub fn polynomial_degree(&self) -> u32 {
        match self {
            FieldFamily::Polynomial { degree } => *degree,
            FieldFamily::Spline { tail_degree, .. } => *tail_degree,
        }
    }

    /// The family's name alone ("polynomial", "spline").
    pub fn family_name(&self) -> &'static str {
        match self {
            FieldFamily::Polynomial { .. } => "polynomial",
            FieldFamily::Spline { .. } => "spline",
        }
    }
}

/// Largest magnitude a fitted coefficient may have: a normalised basis
/// keeps real ones within a few hundred; anything near this is nonsense
/// that would overflow when evaluated.
pub const MAX_COEFFICIENT: f64 = 1e9;

/// A polynomial field: coefficients of the normalised monomial basis.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PolynomialField {
    pub degree: u32,
    pub normalisation: Normalisation,
    /// One row (x, y, z component) per basis term, in the basis' order.
    pub coefficients: Vec<[f64; 3]>,
}

/// A fitted R^3 -> R^3 field of one family.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(try_from = "FieldData", into = "FieldData")]
pub enum VectorField {
    Polynomial(PolynomialField),
    Spline(SplineField),
}

/// The serialised form of a [`VectorField`]: `family`, then the
/// polynomial's `normalisation` and `coefficients`, or the spline's `spline`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FieldData {
    pub family: FieldFamily,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub normalisation: Option<Normalisation>,
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub coefficients: Vec<[f64; 3]>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub spline: Option<SplineData>,
}

impl From<VectorField> for FieldData {
    fn from(f: VectorField) -> Self {
        let family = f.family();
        match f {
            VectorField::Polynomial(p) => Self {
                family,
                normalisation: Some(p.normalisation),
                coefficients: p.coefficients,
                spline: None,
            },
            VectorField::Spline(s) => Self {
                family,
                normalisation: None,
                coefficients: vec![],
                spline: Some(s.data),
            },
        }
    }
}

impl TryFrom<FieldData> for VectorField {
    type Error = String;
    fn try_from(d: FieldData) -> Result<Self, String> {
        let field = match (d.family, d.normalisation, d.spline) {
            (FieldFamily::Polynomial { degree }, Some(normalisation), None) => {
                VectorField::Polynomial(PolynomialField {
                    degree,
                    normalisation,
                    coefficients: d.coefficients,
                })
            }
            (FieldFamily::Polynomial { .. }, _, _) => {
                return Err(
                    "a polynomial field needs `normalisation` and `coefficients` (and no `spline`)".into(),
                );
            }
            (family @ FieldFamily::Spline { .. }, None, Some(data)) if d.coefficients.is_empty() => {
                let field = SplineField::new(data)?;
                if field.family() != family {
                    return Err("the spline's family does not match its data's hyper-parameters".into());
                }
                VectorField::Spline(field)
            }
            (FieldFamily::Spline { .. }, _, _) => {
                return Err(
                    "a spline field needs `spline` (and no `normalisation` or `coefficients`)".into(),
                );
            }
        };
        // the polynomial's own checks run on the loaded file, where they
        // can name the line (`io::model`); the spline's ran when it was baked
        Ok(field)
    }
}

trait SplineFamily {
    fn family(&self) -> FieldFamily;
}

impl SplineFamily for SplineField {
    fn family(&self) -> FieldFamily {
        FieldFamily::Spline {
            centre_spacing_mm: self.data.centre_spacing_mm,
            smoothing: self.data.smoothing,
            tail_degree: self.data.tail_degree,
        }
    }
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

/// A corrected pose, whether it lies where the model interpolates, and
/// the error expected of it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Correction {
    pub receiver_in_transmitter: Pose,
    pub inside: bool,
    /// Expected position error of the corrected pose (mm, RMS), from the
    /// model's error map ([`SampledRegion::expected_error_mm`]); NaN when
    /// the model has none or the input was not finite.
    pub expected_error_mm: f64,
}

/// Why a field could not be fitted.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum FitError {
    #[error("{points} points but {values} values")]
    LengthMismatch { points: usize, values: usize },
    #[error("degree {degree} needs at least {terms} points, got {points}")]
    TooFewPoints {
        degree: u32,
        terms: usize,
        points: usize,
    },
    #[error("degree {0} is above the supported maximum {MAX_DEGREE}")]
    DegreeTooHigh(u32),
    #[error("non-finite value in the fit data")]
    NonFinite,
    #[error("invalid coordinate normalisation")]
    BadNormalisation,
}

/// Position error of a pair: `p_true - p_meas` (mm, transmitter frame).
pub fn position_error(pair: &Pair) -> [f64; 3] {
    let d = pair.truth.translation.vector - pair.measured.translation.vector;
    [d.x, d.y, d.z]
}

/// Orientation error of a pair: the vector part of the unit quaternion of
/// `R_true * R_meas^T`, with its scalar part made >= 0.
pub fn orientation_error(pair: &Pair) -> [f64; 3] {
    let q = (pair.truth.rotation * pair.measured.rotation.inverse()).into_inner();
    let s = if q.w < 0.0 { -1.0 } else { 1.0 };
    [s * q.i, s * q.j, s * q.k]
}

/// Both errors of a pair as one row: `[e_p (mm); q_e]`.
pub fn pair_targets(pair: &Pair) -> [f64; 6] {
    let e = position_error(pair);
    let q = orientation_error(pair);
    [e[0], e[1], e[2], q[0], q[1], q[2]]
}

/// Measured receiver position of a pair (mm).
pub fn measured_position(pair: &Pair) -> [f64; 3] {
    let t = pair.measured.translation.vector;
    [t.x, t.y, t.z]
}

/// The unit quaternion whose vector part is `v`, scalar part
/// `w = sqrt(1 - |v|^2) >= 0` (eq. 16); `|v|` is clamped to 1 first.
#[inline]
pub fn rotation_from_vector(v: [f64; 3]) -> UnitQuaternion<f64> {
    let n2 = v[0] * v[0] + v[1] * v[1] + v[2] * v[2];
    if !n2.is_finite() {
        return UnitQuaternion::identity();
    }
    if n2 > 1.0 {
        let s = 1.0 / n2.sqrt();
        return UnitQuaternion::new_unchecked(Quaternion::new(0.0, v[0] * s, v[1] * s, v[2] * s));
    }
    UnitQuaternion::new_unchecked(Quaternion::new((1.0 - n2).sqrt(), v[0], v[1], v[2]))
}

/// Angle between the rotations whose quaternion vector parts are `a` and
/// `b` (both rebuilt with [`rotation_from_vector`]), in degrees.
pub fn vector_rotation_angle_deg(a: [f64; 3], b: [f64; 3]) -> f64 {
    let qa = rotation_from_vector(a);
    let qb = rotation_from_vector(b);
    qa.angle_to(&qb).to_degrees()
}

/// Relative size below which a diagonal entry of `R` marks a design column
/// as (numerically) dependent on the previous ones.
const RANK_TOLERANCE: f64 = 1e-9;

/// A least-squares problem `A c ~ B` reduced by Householder QR to
/// `R c ~ Q^T B`, where `A` is the normalised monomial design matrix at
/// `max_degree` and `B` has one column per fitted component. Solves every
/// degree <= `max_degree` (nested basis), and combines with the systems of
/// other point sets (see the module docs).
#[derive(Debug, Clone, PartialEq)]
pub struct LeastSquares {
    max_degree: u32,
    /// Upper-trapezoidal factor, `min(points, terms)` x `terms`.
    r: DMatrix<f64>,
    /// `Q^T B`, `min(points, terms)` x columns.
    qtb: DMatrix<f64>,
    /// Euclidean norm of each column of `A`.
    col_norms: Vec<f64>,
    points: usize,
    /// Terms of the full basis at `max_degree` that are columns of `A`, in
    /// order (all of them unless a power cap drops some); solutions carry
    /// zeros for the others.
    kept: Vec<usize>,
}

/// A cap on the power of one coordinate in a polynomial fit: `(axis,
/// highest power)`. Terms with a higher power of that coordinate are left
/// out of the fit (their coefficients are 0), e.g. for data that span too
/// little of an axis to say how the field changes along it.
pub type PowerCap = Option<(usize, u32)>;

/// The terms of the full basis of `degree` a power cap leaves in a fit, in
/// order (all of them without a cap).
pub fn kept_terms(degree: u32, cap: PowerCap) -> Vec<usize> {
    match cap {
        Some((axis, power)) if axis < 3 => basis::exponents(degree)
            .iter()
            .enumerate()
            .filter(|(_, e)| e[axis] <= power)
            .map(|(t, _)| t)
            .collect(),
        _ => (0..n_terms(degree)).collect(),
    }
}

/// Coefficients solved for one degree.
#[derive(Debug, Clone, PartialEq)]
pub struct Solution {
    pub degree: u32,
    /// `n_terms(degree)` x columns.
    pub coefficients: DMatrix<f64>,
    /// True when the points did not determine every term (e.g. all on a
    /// line or a plane); the minimum-norm solution was taken.
    pub rank_deficient: bool,
}

impl LeastSquares {
    /// Factorise the design matrix of `points_mm` (normalised by
    /// `normalisation`) at `max_degree` against `values`. The caller makes
    /// sure the inputs are finite and of equal length.
    pub fn new<const C: usize>(
        max_degree: u32,
        normalisation: &Normalisation,
        points_mm: &[[f64; 3]],
        values: &[[f64; C]],
    ) -> Self {
        Self::new_capped(max_degree, None, normalisation, points_mm, values)
    }

    /// [`Self::new`] without the terms `cap` excludes.
    pub fn new_capped<const C: usize>(
        max_degree: u32,
        cap: PowerCap,
        normalisation: &Normalisation,
        points_mm: &[[f64; 3]],
        values: &[[f64; C]],
    ) -> Self {
        let max_degree = max_degree.min(MAX_DEGREE);
        let n = n_terms(max_degree);
        let kept = kept_terms(max_degree, cap);
        // full basis index -> column of A
        let mut column = vec![usize::MAX; n];
        for (j, &t) in kept.iter().enumerate() {
            column[t] = j;
        }
        let m = points_mm.len().min(values.len());
        let mut a = DMatrix::<f64>::zeros(m, kept.len());
        let mut b = DMatrix::<f64>::zeros(m, C);
        for (i, (p, v)) in points_mm.iter().zip(values).enumerate() {
            let u = normalisation.apply(*p);
            basis::for_each_monomial(u, max_degree, |t, x| {
                if let Some(&j) = column.get(t)
                    && j != usize::MAX
                {
                    a[(i, j)] = x;
                }
            });
            for (c, x) in v.iter().enumerate() {
                b[(i, c)] = *x;
            }
        }
        Self::factorise(max_degree, a, b, m, kept)
    }

    fn factorise(
        max_degree: u32,
        a: DMatrix<f64>,
        mut b: DMatrix<f64>,
        points: usize,
        kept: Vec<usize>,
    ) -> Self {
        let n = a.ncols();
        let col_norms = (0..n).map(|j| a.column(j).norm()).collect();
        let p = a.nrows().min(n);
        if a.nrows() == 0 {
            return Self {
                max_degree,
                r: DMatrix::zeros(0, n),
                qtb: DMatrix::zeros(0, b.ncols()),
                col_norms,
                points,
                kept,
            };
        }
        let qr = a.qr();
        qr.q_tr_mul(&mut b);
        let r = qr.unpack_r();
        let qtb = b.rows(0, p).into_owned();
        Self {
            max_degree,
            r,
            qtb,
            col_norms,
            points,
            kept,
        }
    }

    /// The system of the union of the point sets of `parts` (all built with
    /// the same degree, normalisation and number of columns).
    pub fn combine(parts: &[&LeastSquares]) -> Option<Self> {
        let first = parts.first()?;
        let n = first.r.ncols();
        let c = first.qtb.ncols();
        if parts
            .iter()
            .any(|s| s.r.ncols() != n || s.qtb.ncols() != c || s.kept != first.kept)
        {
            return None;
        }
        let rows: usize = parts.iter().map(|s| s.r.nrows()).sum();
        let mut a = DMatrix::zeros(rows, n);
        let mut b = DMatrix::zeros(rows, c);
        let mut at = 0;
        for s in parts {
            let k = s.r.nrows();
            a.view_mut((at, 0), (k, n)).copy_from(&s.r);
            b.view_mut((at, 0), (k, c)).copy_from(&s.qtb);
            at += k;
        }
        let points = parts.iter().map(|s| s.points).sum();
        let mut out = Self::factorise(first.max_degree, a, b, points, first.kept.clone());
        // column norms of the stacked R's equal those of the original rows
        out.col_norms = (0..n)
            .map(|j| parts.iter().map(|s| s.col_norms[j].powi(2)).sum::<f64>().sqrt())
            .collect();
        Some(out)
    }

    /// Number of data rows behind this system.
    pub fn points(&self) -> usize {
        self.points
    }

    pub fn max_degree(&self) -> u32 {
        self.max_degree
    }

    /// Least-squares coefficients of degree `degree`; None when the degree
    /// is above `max_degree` or there are fewer points than terms.
    pub fn solve(&self, degree: u32) -> Option<Solution> {
        if degree > self.max_degree {
            return None;
        }
        let terms = n_terms(degree);
        // the kept columns of this degree (a prefix: the basis is nested)
        let k = self.kept.iter().take_while(|&&t| t < terms).count();
        if self.points < k || self.r.nrows() < k {
            return None;
        }
        let rk = self.r.view((0, 0), (k, k));
        let bk = self.qtb.rows(0, k);
        let well_posed = (0..k).all(|j| rk[(j, j)].abs() > RANK_TOLERANCE * self.col_norms[j]);
        let (c, rank_deficient) = if well_posed
            && let Some(c) = rk.solve_upper_triangular(&bk)
            && c.iter().all(|v| v.is_finite())
        {
            (c, false)
        } else {
            // minimum-norm solution of the (numerically) rank-deficient system
            let svd = nalgebra::SVD::try_new(rk.clone_owned(), true, true, 1e-15, 0)?;
            let smax = svd.singular_values.iter().cloned().fold(0.0, f64::max);
            let c = svd.solve(&bk, smax * 1e-10).ok()?;
            if !c.iter().all(|v| v.is_finite()) {
                return None;
            }
            (c, true)
        };
        // back to the full basis of the degree, 0 for the terms left out
        let coefficients = if k == terms {
            c
        } else {
            let mut full = DMatrix::zeros(terms, c.ncols());
            for (j, &t) in self.kept[..k].iter().enumerate() {
                full.row_mut(t).copy_from(&c.row(j));
            }
            full
        };
        Some(Solution {
            degree,
            coefficients,
            rank_deficient,
        })
    }
}

impl VectorField {
    /// The zero field (degree 0, no correction).
    pub fn zero(normalisation: Normalisation) -> Self {
        VectorField::Polynomial(PolynomialField {
            degree: 0,
            normalisation,
            coefficients: vec![[0.0; 3]],
        })
    }

    /// The family and hyper-parameters of this field.
    pub fn family(&self) -> FieldFamily {
        match self {
            VectorField::Polynomial(p) => FieldFamily::Polynomial { degree: p.degree },
            VectorField::Spline(s) => s.family(),
        }
    }

    /// The polynomial degree, for polynomial fields.
    pub fn degree(&self) -> Option<u32> {
        self.family().degree()
    }

    /// The polynomial, for polynomial fields.
    pub fn as_polynomial(&self) -> Option<&PolynomialField> {
        match self {
            VectorField::Polynomial(p) => Some(p),
            VectorField::Spline(_) => None,
        }
    }

    /// The polynomial, for polynomial fields (e.g. to set a constant by hand).
    pub fn as_polynomial_mut(&mut self) -> Option<&mut PolynomialField> {
        match self {
            VectorField::Polynomial(p) => Some(p),
            VectorField::Spline(_) => None,
        }
    }

    /// Least-squares fit of a polynomial field of total degree `degree` to
    /// `values` at `points_mm` (QR on the normalised design matrix). Point
    /// sets that do not determine every term (all on a line, say) get the
    /// minimum-norm solution.
    pub fn fit(
        points_mm: &[[f64; 3]],
        values: &[[f64; 3]],
        degree: u32,
        normalisation: Normalisation,
    ) -> Result<Self, FitError> {
        if points_mm.len() != values.len() {
            return Err(FitError::LengthMismatch {
                points: points_mm.len(),
                values: values.len(),
            });
        }
        if degree > MAX_DEGREE {
            return Err(FitError::DegreeTooHigh(degree));
        }
        if !normalisation.is_valid() {
            return Err(FitError::BadNormalisation);
        }
        let finite = |v: &[f64; 3]| v.iter().all(|x| x.is_finite());
        if !points_mm.iter().all(finite) || !values.iter().all(finite) {
            return Err(FitError::NonFinite);
        }
        let too_few = FitError::TooFewPoints {
            degree,
            terms: n_terms(degree),
            points: points_mm.len(),
        };
        let sol = LeastSquares::new(degree, &normalisation, points_mm, values)
            .solve(degree)
            .ok_or(too_few)?;
        Ok(Self::from_solution(&sol, 0, normalisation))
    }

    /// The polynomial field made of columns `first_col..first_col + 3` of a solution.
    pub fn from_solution(solution: &Solution, first_col: usize, normalisation: Normalisation) -> Self {
        let c = &solution.coefficients;
        VectorField::Polynomial(PolynomialField {
            degree: solution.degree,
            normalisation,
            coefficients: (0..c.nrows())
                .map(|t| std::array::from_fn(|a| c[(t, first_col + a)]))
                .collect(),
        })
    }

    /// The field's value at `p_mm`. Does not allocate.
    #[inline]
    pub fn eval(&self, p_mm: [f64; 3]) -> [f64; 3] {
        match self {
            VectorField::Polynomial(f) => f.eval(p_mm),
            VectorField::Spline(f) => f.eval(p_mm),
        }
    }

    /// Check a field (e.g. read from a file): coefficient count matches the
    /// degree (at most [`MAX_DEGREE`], the one limit of fitting, files and
    /// evaluation), every number finite and of a sane size, the
    /// normalisation usable.
    pub fn validate(&self) -> Result<(), String> {
        match self {
            VectorField::Polynomial(p) => p.validate(),
            VectorField::Spline(s) => {
                let d = &s.data;
                let big = |v: &[f64; 3]| v.iter().any(|x| x.abs() > MAX_COEFFICIENT);
                if d.weights.iter().any(big) || d.tail.iter().any(big) {
                    return Err(format!("spline coefficient beyond +-{MAX_COEFFICIENT:e}"));
                }
                Ok(())
            }
        }
    }
}

impl PolynomialField {
    /// The field's value at `p_mm`. Does not allocate.
    #[inline]
    pub fn eval(&self, p_mm: [f64; 3]) -> [f64; 3] {
        let u = self.normalisation.apply(p_mm);
        let mut acc = [0.0; 3];
        let coef = &self.coefficients;
        basis::for_each_monomial(u, self.degree, |t, m| {
            if let Some(c) = coef.get(t) {
                acc[0] += m * c[0];
                acc[1] += m * c[1];
                acc[2] += m * c[2];
            }
        });
        acc
    }

    fn validate(&self) -> Result<(), String> {
        let d = self.degree;
        if d > MAX_DEGREE {
            return Err(format!("degree {d} is above the supported maximum {MAX_DEGREE}"));
        }
        if self.coefficients.len() != n_terms(d) {
            return Err(format!(
                "degree {d} needs {} coefficient rows, found {}",
                n_terms(d),
                self.coefficients.len()
            ));
        }
        if let Some(i) = self
            .coefficients
            .iter()
            .position(|c| !c.iter().all(|v| v.is_finite()))
        {
            return Err(format!("coefficient row {i} is not finite"));
        }
        if let Some(i) = self
            .coefficients
            .iter()
            .position(|c| c.iter().any(|v| v.abs() > MAX_COEFFICIENT))
        {
            return Err(format!("coefficient row {i} is beyond +-{MAX_COEFFICIENT:e}"));
        }
        if !self.normalisation.is_valid() {
            return Err(format!(
                "normalisation must be finite with half extents of at least {} mm",
                basis::MIN_HALF_EXTENT_MM
            ));
        }
        Ok(())
    }
}

impl DistortionModel {
    /// Correct one measured receiver pose (eqs. 15-17): `p = p_meas +
    /// e_p(p_meas)`, `R = R_err * R_meas` with `R_err` rebuilt from
    /// `q_e(p_meas)`. Outside the sampled region the fields are evaluated
    /// at the nearest sampled point moved back towards the pose by at most
    /// the region's follow distance (the limiter, [`SampledRegion::limit`])
    /// and `inside` is false. Non-finite input comes back unchanged with
    /// `inside = false`. Does not allocate.
    #[inline]
    pub fn correct(&self, receiver_in_transmitter: &Pose) -> Correction {
        self.correct_with(receiver_in_transmitter, true)
    }

    /// Like [`Self::correct`] but evaluating the fields at the measured
    /// position even outside the sampled region (raw polynomial
    /// extrapolation; `inside` still tells where the pose lies).
    pub fn correct_unlimited(&self, receiver_in_transmitter: &Pose) -> Correction {
        self.correct_with(receiver_in_transmitter, false)
    }

    #[inline]
    fn correct_with(&self, pose: &Pose, limit: bool) -> Correction {
        let t = pose.translation.vector;
        let p = [t.x, t.y, t.z];
        let q = pose.rotation.quaternion();
        let unchanged = Correction {
            receiver_in_transmitter: *pose,
            inside: false,
            expected_error_mm: f64::NAN,
        };
        if !(p.iter().all(|v| v.is_finite()) && q.coords.iter().all(|v| v.is_finite())) {
            return unchanged;
        }
        let (inside, at) = if limit {
            self.region.limit(p)
        } else {
            (self.region.inside(p), p)
        };
        let (e, v) = self.predict(at);
        let corrected = [p[0] + e[0], p[1] + e[1], p[2] + e[2]];
        // a correction is never non-finite and valid
        if !(corrected.iter().all(|x| x.is_finite()) && v.iter().all(|x| x.is_finite())) {
            return unchanged;
        }
        Correction {
            receiver_in_transmitter: Pose::from_parts(
                Translation3::new(corrected[0], corrected[1], corrected[2]),
                rotation_from_vector(v) * pose.rotation,
            ),
            inside,
            expected_error_mm: self.region.expected_error_mm(p),
        }
    }

    /// `(e_p, q_e)` at a measured position, without the limiter. Shares one
    /// pass over the monomials when both fields are polynomials with the
    /// same normalisation, one cell lookup when both are splines baked on
    /// the same grid.
    #[inline]
    pub fn predict(&self, p_mm: [f64; 3]) -> ([f64; 3], [f64; 3]) {
        let (pf, of) = match (&self.position, &self.orientation) {
            (VectorField::Polynomial(pf), VectorField::Polynomial(of)) => (pf, of),
            (VectorField::Spline(ps), VectorField::Spline(os)) => {
                return SplineField::eval_pair(ps, os, p_mm);
            }
            _ => return (self.position.eval(p_mm), self.orientation.eval(p_mm)),
        };
        if pf.normalisation != of.normalisation {
            return (pf.eval(p_mm), of.eval(p_mm));
        }
        let u = pf.normalisation.apply(p_mm);
        let (cp, co) = (&pf.coefficients, &of.coefficients);
        let degree = pf.degree.max(of.degree);
        let mut e = [0.0; 3];
        let mut q = [0.0; 3];
        basis::for_each_monomial(u, degree, |t, m| {
            if let Some(c) = cp.get(t) {
                e[0] += m * c[0];
                e[1] += m * c[1];
                e[2] += m * c[2];
            }
            if let Some(c) = co.get(t) {
                q[0] += m * c[0];
                q[1] += m * c[1];
                q[2] += m * c[2];
            }
        });
        (e, q)
    }

    /// Check a model read from a file.
    pub fn validate(&self) -> Result<(), String> {
        self.position
            .validate()
            .map_err(|e| format!("position field: {e}"))?;
        self.orientation
            .validate()
            .map_err(|e| format!("orientation field: {e}"))?;
        self.region.validate().map_err(|e| format!("sampled region: {e}"))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::core::basis::exponents;
    use crate::core::coverage::{RegionOptions, TargetVolume};
    use crate::core::pose::pose_from_parts;
    use nalgebra::Vector3;

    fn grid_points() -> Vec<[f64; 3]> {
        let mut v = vec![];
        for i in 0..9 {
            for j in 0..9 {
                for k in 0..4 {
                    v.push([
                        -80.0 + 20.0 * i as f64,
                        30.0 + 20.0 * j as f64,
                        -210.0 + 7.0 * k as f64,
                    ]);
                }
            }
        }
        v
    }

    #[test]
    fn pair_errors_follow_the_conventions() {
        let measured = pose_from_parts([10.0, 20.0, 30.0], [1.0, 0.0, 0.0, 0.0]).unwrap();
        let a = 0.1f64; // 0.2 rad about z
        let truth = pose_from_parts([11.0, 18.0, 30.5], [a.cos(), 0.0, 0.0, a.sin()]).unwrap();
        let pair = Pair {
            t_s: 0.0,
            measured,
            truth,
            optical_frame: f64::NAN,
        };
        assert_eq!(position_error(&pair), [1.0, -2.0, 0.5]);
        let q = orientation_error(&pair);
        assert!((q[2] - a.sin()).abs() < 1e-12 && q[0].abs() < 1e-15);
        // R_err * R_meas gives back R_true
        let r = rotation_from_vector(q) * measured.rotation;
        assert!(r.angle_to(&truth.rotation) < 1e-12);
        // the sign convention: w >= 0 even when the quaternion came negated
        let neg = Pose::from_parts(
            truth.translation,
            UnitQuaternion::new_unchecked(-truth.rotation.into_inner()),
        );
        let q2 = orientation_error(&Pair { truth: neg, ..pair });
        assert!((q2[2] - q[2]).abs() < 1e-15);
    }

    #[test]
    fn rotation_from_vector_clamps_and_is_unit() {
        let q = rotation_from_vector([3.0, 4.0, 0.0]);
        assert!((q.into_inner().norm() - 1.0).abs() < 1e-15 && q.w == 0.0);
        let q = rotation_from_vector([0.1, 0.2, -0.3]);
        assert!((q.into_inner().norm() - 1.0).abs() < 1e-15 && q.w > 0.0);
        assert_eq!(
            rotation_from_vector([f64::NAN, 0.0, 0.0]),
            UnitQuaternion::identity()
        );
    }

    #[test]
    fn fit_recovers_a_known_quadratic_in_mm() {
        let pts = grid_points();
        // e(p) = (1 + 0.01 x, -0.002 x y, 0.0003 z^2), in mm
        let f = |p: [f64; 3]| [1.0 + 0.01 * p[0], -0.002 * p[0] * p[1], 0.0003 * p[2] * p[2]];
        let vals: Vec<_> = pts.iter().map(|p| f(*p)).collect();
        let norm = Normalisation::from_points(&pts).unwrap();
        let field = VectorField::fit(&pts, &vals, 2, norm).unwrap();
        for p in [[0.0, 50.0, -200.0], [-75.0, 190.0, -189.0]] {
            let (a, b) = (field.eval(p), f(p));
            for c in 0..3 {
                assert!((a[c] - b[c]).abs() < 1e-9, "{a:?} vs {b:?}");
            }
        }
        // the identity normalisation gives the monomial coefficients directly
        let small: Vec<_> = pts
            .iter()
            .map(|p| [p[0] / 100.0, p[1] / 100.0, p[2] / 100.0])
            .collect();
        let vals: Vec<_> = small.iter().map(|p| f(*p)).collect();
        let raw = VectorField::fit(&small, &vals, 2, Normalisation::IDENTITY).unwrap();
        let e = exponents(2);
        let idx = |x: [u32; 3]| e.iter().position(|y| *y == x).unwrap();
        assert!((raw.as_polynomial().unwrap().coefficients[idx([0, 0, 0])][0] - 1.0).abs() < 1e-9);
        assert!((raw.as_polynomial().unwrap().coefficients[idx([1, 0, 0])][0] - 0.01).abs() < 1e-9);
        assert!((raw.as_polynomial().unwrap().coefficients[idx([1, 1, 0])][1] + 0.002).abs() < 1e-9);
        assert!((raw.as_polynomial().unwrap().coefficients[idx([0, 0, 2])][2] - 0.0003).abs() < 1e-9);
    }

    #[test]
    fn a_power_cap_leaves_its_terms_out_and_fits_the_rest_exactly() {
        // a field linear in z, sampled at two heights: the cap at 1 keeps
        // it exactly; the cap at 0 fits the best constant-in-z field
        let f = |p: [f64; 3]| [1.0 + 0.01 * p[0] - 0.002 * p[0] * p[1], 0.5 * p[2], 0.3];
        let pts: Vec<[f64; 3]> = (0..200)
            .map(|i| {
                let i = i as f64;
                [
                    (i * 7.3) % 200.0 - 100.0,
                    (i * 13.1) % 200.0 - 100.0,
                    if (i as usize).is_multiple_of(2) {
                        195.0
                    } else {
                        205.0
                    },
                ]
            })
            .collect();
        let vals: Vec<[f64; 3]> = pts.iter().map(|p| f(*p)).collect();
        let norm = Normalisation::from_points(&pts).unwrap();
        let e = exponents(3);
        for (cap, exact) in [(1, true), (0, false)] {
            let sol = LeastSquares::new_capped(3, Some((2, cap)), &norm, &pts, &vals)
                .solve(3)
                .unwrap();
            assert_eq!(sol.coefficients.nrows(), n_terms(3));
            assert!(!sol.rank_deficient);
            for (t, x) in e.iter().enumerate() {
                if x[2] > cap {
                    assert!(sol.coefficients.row(t).iter().all(|c| *c == 0.0), "term {x:?}");
                }
            }
            let field = VectorField::from_solution(&sol, 0, norm);
            let p = [30.0, -40.0, 198.0];
            let (a, b) = (field.eval(p), f(p));
            if exact {
                assert!((0..3).all(|c| (a[c] - b[c]).abs() < 1e-9), "{a:?} vs {b:?}");
            } else {
                // z is left out: the part linear in z comes out near its
                // mean over both heights (100), the rest exactly
                assert!((a[1] - 100.0).abs() < 0.5, "{a:?}");
                assert!(
                    (a[0] - b[0]).abs() < 1e-9 && (a[2] - b[2]).abs() < 1e-9,
                    "{a:?} vs {b:?}"
                );
            }
        }
        // no cap: the same as `new`
        assert_eq!(
            LeastSquares::new_capped(2, None, &norm, &pts, &vals).solve(2),
            LeastSquares::new(2, &norm, &pts, &vals).solve(2)
        );
    }

    #[test]
    fn fit_rejects_bad_input_and_handles_degenerate_points() {
        let norm = Normalisation::IDENTITY;
        assert!(matches!(
            VectorField::fit(&[[0.0; 3]], &[], 0, norm),
            Err(FitError::LengthMismatch { .. })
        ));
        assert!(matches!(
            VectorField::fit(&[[0.0; 3]; 3], &[[1.0; 3]; 3], 1, norm),
            Err(FitError::TooFewPoints { terms: 4, .. })
        ));
        assert_eq!(
            VectorField::fit(&[[f64::NAN, 0.0, 0.0]], &[[1.0; 3]], 0, norm),
            Err(FitError::NonFinite)
        );
        // all points on the x axis: y and z terms are undetermined, the
        // minimum-norm solution still reproduces the data on the line
        let pts: Vec<_> = (0..50).map(|i| [i as f64 - 25.0, 0.0, 0.0]).collect();
        let vals: Vec<_> = pts.iter().map(|p| [2.0 + 0.5 * p[0], 0.0, 1.0]).collect();
        let n = Normalisation::from_points(&pts).unwrap();
        let sys = LeastSquares::new(2, &n, &pts, &vals);
        let sol = sys.solve(2).unwrap();
        assert!(sol.rank_deficient);
        let f = VectorField::from_solution(&sol, 0, n);
        assert!(
            f.as_polynomial()
                .unwrap()
                .coefficients
                .iter()
                .flatten()
                .all(|v| v.is_finite())
        );
        assert!((f.eval([10.0, 0.0, 0.0])[0] - 7.0).abs() < 1e-8);
        assert!(sys.solve(1).unwrap().rank_deficient);
        assert!(!sys.solve(0).unwrap().rank_deficient);
    }

    #[test]
    fn combined_systems_equal_the_system_of_all_rows() {
        let pts = grid_points();
        let vals: Vec<[f64; 6]> = pts
            .iter()
            .map(|p| {
                let s = (p[0] * 0.02).sin() + (p[1] * 0.03).cos() * p[2] * 0.01;
                [s, -s, 0.5 * s, 0.001 * s, 0.0, 1e-4 * p[0]]
            })
            .collect();
        let n = Normalisation::from_points(&pts).unwrap();
        let all = LeastSquares::new(4, &n, &pts, &vals);
        let (a, b) = pts.split_at(100);
        let (va, vb) = vals.split_at(100);
        let sa = LeastSquares::new(4, &n, a, va);
        let sb = LeastSquares::new(4, &n, b, vb);
        let comb = LeastSquares::combine(&[&sa, &sb]).unwrap();
        assert_eq!(comb.points(), pts.len());
        for d in 0..=4 {
            let x = all.solve(d).unwrap().coefficients;
            let y = comb.solve(d).unwrap().coefficients;
            assert!((x - y).abs().max() < 1e-9, "degree {d}");
        }
        assert!(all.solve(5).is_none());
    }

    fn model_of(position: VectorField, orientation: VectorField, pts: &[[f64; 3]]) -> DistortionModel {
        let volume = TargetVolume {
            centre_mm: [0.0, 110.0, -200.0],
            size_mm: [200.0, 200.0, 20.0],
        };
        DistortionModel {
            position,
            orientation,
            region: SampledRegion::from_points(pts, volume, &RegionOptions::default()),
        }
    }

    #[test]
    fn correct_applies_eqs_15_to_17_and_flags_outside() {
        let pts = grid_points();
        let n = Normalisation::from_points(&pts).unwrap();
        let mut pos = VectorField::zero(n);
        pos.as_polynomial_mut().unwrap().coefficients[0] = [1.0, -2.0, 3.0];
        let mut ori = VectorField::zero(n);
        let h = 0.05f64;
        ori.as_polynomial_mut().unwrap().coefficients[0] = [h.sin(), 0.0, 0.0];
        let model = model_of(pos, ori, &pts);
        let meas = pose_from_parts([0.0, 50.0, -205.0], [0.0, 0.0, 1.0, 0.0]).unwrap();
        let c = model.correct(&meas);
        assert!(c.inside);
        assert!(
            (c.receiver_in_transmitter.translation.vector - Vector3::new(1.0, 48.0, -202.0)).norm() < 1e-12
        );
        let want = UnitQuaternion::from_axis_angle(&Vector3::x_axis(), 2.0 * h) * meas.rotation;
        assert!(c.receiver_in_transmitter.rotation.angle_to(&want) < 1e-12);
        let far = pose_from_parts([900.0, 50.0, -200.0], [1.0, 0.0, 0.0, 0.0]).unwrap();
        assert!(!model.correct(&far).inside);
        let bad = Pose::from_parts(Translation3::new(f64::NAN, 0.0, 0.0), UnitQuaternion::identity());
        let c = model.correct(&bad);
        assert!(!c.inside && c.receiver_in_transmitter.translation.x.is_nan());
    }

    #[test]
    fn the_limiter_evaluates_at_the_region_instead_of_extrapolating() {
        let pts = grid_points();
        let n = Normalisation::from_points(&pts).unwrap();
        let vals: Vec<_> = pts.iter().map(|p| [0.001 * p[0] * p[0], 0.0, 0.0]).collect();
        let pos = VectorField::fit(&pts, &vals, 2, n).unwrap();
        let model = model_of(pos.clone(), VectorField::zero(n), &pts);
        let far = pose_from_parts([1000.0, 100.0, -200.0], [1.0, 0.0, 0.0, 0.0]).unwrap();
        let limited = model.correct(&far);
        let raw = model.correct_unlimited(&far);
        assert!(!limited.inside && !raw.inside);
        let d_lim = limited.receiver_in_transmitter.translation.x - 1000.0;
        let d_raw = raw.receiver_in_transmitter.translation.x - 1000.0;
        assert!((d_raw - 1000.0).abs() < 1e-6, "raw extrapolation is 0.001 x^2");
        // the region ends near x = 85 mm: the limited correction is the
        // model's there, followed at most the region's follow distance on
        let follow = model.region.follow_mm();
        assert!(follow > 0.0 && follow <= crate::core::coverage::MAX_FOLLOW_MM);
        let edge_max = 0.001 * (90.0 + follow).powi(2);
        assert!(
            d_lim <= edge_max + 1e-9 && d_lim >= 0.001 * 75.0f64.powi(2),
            "{d_lim}"
        );
    }

    #[test]
    fn validate_catches_a_bad_coefficient_count() {
        let mut f = PolynomialField {
            degree: 0,
            normalisation: Normalisation::IDENTITY,
            coefficients: vec![[0.0; 3]],
        };
        f.degree = 1;
        let f = VectorField::Polynomial(f);
        assert!(f.validate().unwrap_err().contains("needs 4"));
        // and eval does not panic on it
        assert_eq!(f.eval([1.0, 2.0, 3.0]), [0.0; 3]);
        // absurd but finite numbers are refused too
        let absurd = VectorField::Polynomial(PolynomialField {
            degree: 0,
            normalisation: Normalisation::IDENTITY,
            coefficients: vec![[1e308, 0.0, 0.0]],
        });
        assert!(absurd.validate().unwrap_err().contains("beyond"));
        let tiny = VectorField::Polynomial(PolynomialField {
            degree: 0,
            normalisation: Normalisation {
                centre_mm: [0.0; 3],
                half_extent_mm: [1e-300, 1.0, 1.0],
            },
            coefficients: vec![[1.0, 0.0, 0.0]],
        });
        assert!(tiny.validate().is_err());
    }
}
