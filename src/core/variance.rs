//! How much of a fitted candidate's error is the pairs' noise passed on:
//! the variance of its prediction at a place, per unit of the pairs' noise
//! variance (the place's *leverage* under that fit). A least-squares fit
//! `theta = A^-1 D^T y` (design rows `D`, normal matrix `G = D^T D`,
//! `A = G` for a polynomial, `G` plus the smoothing's ridge for a spline)
//! predicts at `x` with variance `s^2 r(x)^T A^-1 G A^-1 r(x)`, `r(x)` the
//! design row there and `s^2` each target's noise variance: the same
//! design serves the three axes, so with the 3-D noise variance the
//! leverage gives the 3-D variance.
//!
//! A held-out error carries the variance of a fit on fewer pairs (one
//! sweep of two, or K-1 of K blocks, far from the held-out block), the final
//! model's error the variance of the fit on all of them, at the place
//! where it is used: between and beyond the data it can be far larger.
//! [`crate::core::calibration`] takes the first out of the held-out errors
//! and puts the second into the expected-error map. Pure numerics.

use crate::core::basis::{self, Normalisation, n_terms};
use crate::core::model::{FieldFamily, PowerCap, kept_terms};
use crate::core::spline::{SplineBasis, SplineScale};
use nalgebra::DMatrix;

/// The design of one candidate's fit: its rows and its penalty.
pub struct Design {
    kind: Kind,
    columns: usize,
}

enum Kind {
    /// Monomials of the normalised position, those a power cap leaves
    /// (indices into the full basis of `degree`).
    Polynomial {
        degree: u32,
        normalisation: Normalisation,
        kept: Vec<usize>,
    },
    Spline {
        basis: Box<SplineBasis>,
        smoothing: f64,
    },
}

impl Design {
    /// The design `candidate` is fitted with on `all_points_mm` (a
    /// spline's centres and scale come from them, as in
    /// [`crate::core::selection::fit_candidate`]). None for a spline with
    /// too few centres.
    pub fn new(
        candidate: &FieldFamily,
        all_points_mm: &[[f64; 3]],
        normalisation: &Normalisation,
        cap: PowerCap,
    ) -> Option<Self> {
        match *candidate {
            FieldFamily::Polynomial { degree } => {
                let degree = degree.min(basis::MAX_DEGREE);
                let kept = kept_terms(degree, cap);
                Some(Self {
                    columns: kept.len(),
                    kind: Kind::Polynomial {
                        degree,
                        normalisation: *normalisation,
                        kept,
                    },
                })
            }
            FieldFamily::Spline {
                centre_spacing_mm,
                smoothing,
                tail_degree,
            } => {
                let scale = SplineScale::from_points(all_points_mm)?;
                let basis = SplineBasis::new(
                    all_points_mm,
                    scale,
                    centre_spacing_mm,
                    tail_degree,
                    *normalisation,
                )?
                .with_tail_cap(cap);
                Some(Self {
                    columns: basis.columns(),
                    kind: Kind::Spline {
                        basis: Box::new(basis),
                        smoothing,
                    },
                })
            }
        }
    }

    /// Design rows of `points_mm`, one per point.
    pub fn rows(&self, points_mm: &[[f64; 3]]) -> DMatrix<f64> {
        let mut d = DMatrix::<f64>::zeros(points_mm.len(), self.columns);
        let mut row = vec![0.0; self.columns];
        let mut full = vec![];
        for (i, p) in points_mm.iter().enumerate() {
            match &self.kind {
                Kind::Polynomial {
                    degree,
                    normalisation,
                    kept,
                } => {
                    full.resize(n_terms(*degree), 0.0);
                    basis::eval_into(normalisation.apply(*p), *degree, &mut full);
                    for (r, &t) in row.iter_mut().zip(kept) {
                        *r = full[t];
                    }
                }
                Kind::Spline { basis, .. } => basis.row_into(*p, &mut row),
            }
            for (j, x) in row.iter().enumerate() {
                d[(i, j)] = *x;
            }
        }
        d
    }

    /// `A^-1 G A^-1` for a fit whose normal matrix is `g` (`D^T D` of its
    /// rows): the prediction's covariance per unit noise variance, as a
    /// quadratic form in the design row. Columns are scaled to a unit
    /// diagonal first, so polynomial terms of any size invert alike. None
    /// when the system is singular or not finite.
    pub fn covariance(&self, g: &DMatrix<f64>) -> Option<DMatrix<f64>> {
        let n = self.columns;
        if g.shape() != (n, n) || n == 0 {
            return None;
        }
        let a = match &self.kind {
            Kind::Polynomial { .. } => {
                let mut a = g.clone();
                let ridge = 1e-12 * (0..n).map(|i| a[(i, i)]).sum::<f64>() / n as f64;
                for i in 0..n {
                    a[(i, i)] += ridge;
                }
                a
            }
            Kind::Spline { basis, smoothing } => basis.penalised(g, *smoothing),
        };
        let scale: Vec<f64> = (0..n)
            .map(|i| {
                let d = a[(i, i)];
                if d.is_finite() && d > 0.0 {
                    1.0 / d.sqrt()
                } else {
                    1.0
                }
            })
            .collect();
        let scaled = |m: &DMatrix<f64>| DMatrix::from_fn(n, n, |i, j| m[(i, j)] * scale[i] * scale[j]);
        let chol = scaled(&a).cholesky()?;
        let y = chol.solve(&scaled(g));
        let ms = chol.solve(&y.transpose());
        let m = DMatrix::from_fn(n, n, |i, j| ms[(i, j)] * scale[i] * scale[j]);
        m.iter().all(|v| v.is_finite()).then_some(m)
    }
}

/// Leverage `r^T M r` of each design row of `rows` under a symmetric
/// `m` ([`Design::covariance`], or an inverse normal matrix); never
/// negative, NaN for a row that is not finite.
pub fn leverages(rows: &DMatrix<f64>, m: &DMatrix<f64>) -> Vec<f64> {
    if rows.ncols() != m.nrows() || rows.nrows() == 0 {
        return vec![0.0; rows.nrows()];
    }
    let rm = rows * m;
    (0..rows.nrows())
        .map(|i| {
            let q = rm.row(i).dot(&rows.row(i));
            if q < 0.0 { 0.0 } else { q }
        })
        .collect()
}

/// Leverages of `query_mm` under the fit of `candidate` on
/// `training_mm` (design from `all_points_mm`); None where the design or
/// its system fails.
pub fn leverages_at(
    candidate: &FieldFamily,
    all_points_mm: &[[f64; 3]],
    training_mm: &[[f64; 3]],
    query_mm: &[[f64; 3]],
    normalisation: &Normalisation,
    cap: PowerCap,
) -> Option<Vec<f64>> {
    let design = Design::new(candidate, all_points_mm, normalisation, cap)?;
    let d = design.rows(training_mm);
    let m = design.covariance(&d.tr_mul(&d))?;
    Some(leverages(&design.rows(query_mm), &m))
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    fn norm() -> Normalisation {
        Normalisation {
            centre_mm: [0.0; 3],
            half_extent_mm: [100.0, 100.0, 10.0],
        }
    }

    fn cloud(n: usize, seed: u64) -> Vec<[f64; 3]> {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        (0..n)
            .map(|_| {
                [
                    rng.random_range(-100.0..100.0),
                    rng.random_range(-100.0..100.0),
                    rng.random_range(-10.0..10.0),
                ]
            })
            .collect()
    }

    /// A polynomial's leverages over its own points sum to its number of
    /// terms (the trace of the hat matrix).
    #[test]
    fn a_polynomials_leverages_at_its_points_sum_to_its_terms() {
        let pts = cloud(500, 1);
        for degree in [0, 1, 2, 3, 4] {
            let c = FieldFamily::Polynomial { degree };
            let h = leverages_at(&c, &pts, &pts, &pts, &norm(), None).expect("leverages");
            let sum: f64 = h.iter().sum();
            assert!(
                (sum - n_terms(degree) as f64).abs() < 1e-6,
                "degree {degree}: {sum}"
            );
            // capped at linear in z: fewer terms
            let capped = leverages_at(&c, &pts, &pts, &pts, &norm(), Some((2, 1))).expect("capped");
            let kept = basis::exponents(degree).iter().filter(|e| e[2] <= 1).count();
            assert!((capped.iter().sum::<f64>() - kept as f64).abs() < 1e-6);
        }
    }

    /// The leverage predicts the spread of a fit's prediction over noise
    /// draws: 400 fits of a spline to pure noise, the variance of the
    /// prediction at a point inside the data and one beyond them.
    #[test]
    fn the_leverage_is_the_variance_of_the_prediction_over_noise_draws() {
        let pts: Vec<[f64; 3]> = cloud(600, 2).into_iter().filter(|p| p[0] < 40.0).collect();
        let c = FieldFamily::Spline {
            centre_spacing_mm: 40.0,
            smoothing: 1e-3,
            tail_degree: 2,
        };
        let query = [[0.0, 0.0, 0.0], [80.0, 0.0, 0.0]];
        let h = leverages_at(&c, &pts, &pts, &query, &norm(), None).expect("leverages");
        assert!(h[1] > 3.0 * h[0], "beyond the data the variance grows: {h:?}");
        let fit = |seed: u64| {
            let mut rng = ChaCha8Rng::seed_from_u64(seed);
            // unit variance: the sum of 12 uniforms on [-0.5, 0.5)
            let values: Vec<[f64; 6]> = pts
                .iter()
                .map(|_| {
                    let x: f64 = (0..12).map(|_| rng.random_range(-0.5..0.5)).sum();
                    [x, 0.0, 0.0, 0.0, 0.0, 0.0]
                })
                .collect();
            let f = crate::core::selection::fit_candidate(&c, &pts, &values, 0, &norm(), None).expect("fit");
            query.map(|q| f.eval(q)[0])
        };
        let draws: Vec<[f64; 2]> = (0..400).map(fit).collect();
        for (k, hk) in h.iter().enumerate() {
            let mean = draws.iter().map(|d| d[k]).sum::<f64>() / draws.len() as f64;
            let var = draws.iter().map(|d| (d[k] - mean).powi(2)).sum::<f64>() / (draws.len() - 1) as f64;
            // 400 draws: the sample variance is within ~15% (2 standard errors)
            assert!(
                (var / hk - 1.0).abs() < 0.2,
                "point {k}: variance {var}, leverage {hk}"
            );
        }
    }
}
