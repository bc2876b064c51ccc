//! Trivariate monomial bases of total degree r (`docs/METHOD.md` section 3, paper eqs. 12-14) on
//! centred and scaled coordinates, so the least-squares problems stay well
//! conditioned whatever the volume's size and position.
//!
//! # Term order
//! Terms are graded by total degree, then by descending power of x, then by
//! descending power of y (graded lexicographic order):
//!
//! `1, x, y, z, x², xy, xz, y², yz, z², x³, x²y, x²z, xy², xyz, xz², y³, ...`
//!
//! The order is nested: the first `n_terms(r')` terms of degree `r` are
//! exactly the basis of degree `r' <= r`. The fitting code relies on this to
//! share one QR factorisation between all candidate degrees, and the model
//! file stores coefficients in this order.

use crate::core::coverage::{TargetVolume, bounding_box};
use serde::{Deserialize, Serialize};

/// Highest total degree supported (286 terms). Evaluation uses fixed-size
/// stack buffers of this size, so it never allocates.
pub const MAX_DEGREE: u32 = 10;

/// Smallest half extent a normalisation may have (mm), so a flat or
/// degenerate point set never divides by zero.
pub const MIN_HALF_EXTENT_MM: f64 = 1.0;

/// Affine map from millimetres to the unit-ish coordinates the polynomials
/// are evaluated on: `u = (p - centre_mm) / half_extent_mm`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Normalisation {
    pub centre_mm: [f64; 3],
    pub half_extent_mm: [f64; 3],
}

impl Normalisation {
    /// The identity map (centre 0, half extents 1 mm); for tests and
    /// hand-written polynomials in millimetres.
    pub const IDENTITY: Normalisation = Normalisation {
        centre_mm: [0.0; 3],
        half_extent_mm: [1.0; 3],
    };

    /// Centre and half extents of the bounding box of `points_mm` (non-finite
    /// points ignored). Half extents are at least [`MIN_HALF_EXTENT_MM`].
    /// Returns `None` if no point is finite.
    pub fn from_points(points_mm: &[[f64; 3]]) -> Option<Self> {
        let (lo, hi) = bounding_box(points_mm)?;
        Some(Self {
            centre_mm: std::array::from_fn(|a| 0.5 * (lo[a] + hi[a])),
            half_extent_mm: std::array::from_fn(|a| (0.5 * (hi[a] - lo[a])).max(MIN_HALF_EXTENT_MM)),
        })
    }

    /// The target volume's centre and half its size.
    pub fn from_volume(volume: &TargetVolume) -> Self {
        Self {
            centre_mm: volume.centre_mm,
            half_extent_mm: volume.size_mm.map(|s| (0.5 * s).max(MIN_HALF_EXTENT_MM)),
        }
    }

    /// Normalised coordinates of a point in millimetres.
    #[inline]
    pub fn apply(&self, p_mm: [f64; 3]) -> [f64; 3] {
        [
            (p_mm[0] - self.centre_mm[0]) / self.half_extent_mm[0],
            (p_mm[1] - self.centre_mm[1]) / self.half_extent_mm[1],
            (p_mm[2] - self.centre_mm[2]) / self.half_extent_mm[2],
        ]
    }

    /// True when every number is finite and every half extent positive.
    pub fn is_valid(&self) -> bool {
        // a half extent below the minimum (1e-300, say) would turn every
        // coordinate into an overflow
        self.centre_mm.iter().all(|v| v.is_finite() && v.abs() < 1e9)
            && self
                .half_extent_mm
                .iter()
                .all(|v| v.is_finite() && *v >= MIN_HALF_EXTENT_MM && *v < 1e9)
    }
}

/// Number of monomials of total degree <= r in three variables:
/// (r+1)(r+2)(r+3)/6 = 1, 4, 10, 20, 35 for r = 0..4.
pub const fn n_terms(degree: u32) -> usize {
    let r = degree as usize;
    (r + 1) * (r + 2) * (r + 3) / 6
}

/// The degree whose basis has exactly `terms` terms, if any.
pub fn degree_of_terms(terms: usize) -> Option<u32> {
    (0..=MAX_DEGREE).find(|&d| n_terms(d) == terms)
}

/// Exponents `[s, t, u]` (of x, y, z) of every term of degree <= `degree`,
/// in the documented order.
pub fn exponents(degree: u32) -> Vec<[u32; 3]> {
    let mut out = Vec::with_capacity(n_terms(degree));
    for d in 0..=degree {
        for i in (0..=d).rev() {
            for j in (0..=d - i).rev() {
                out.push([i, j, d - i - j]);
            }
        }
    }
    out
}

/// Powers `u^0 ..= u^degree` of each coordinate, on the stack (entries
/// above `degree` stay 1). Inlined: it sits on `correct`'s hot path.
#[inline(always)]
fn powers(u: [f64; 3], degree: usize) -> [[f64; MAX_DEGREE as usize + 1]; 3] {
    let mut p = [[1.0; MAX_DEGREE as usize + 1]; 3];
    for (a, pa) in p.iter_mut().enumerate() {
        for k in 1..=degree {
            pa[k] = pa[k - 1] * u[a];
        }
    }
    p
}

/// Exponents of every term up to [`MAX_DEGREE`] in the documented order,
/// built at compile time (the same loops as [`exponents`]).
const EXPONENTS: [[u8; 3]; n_terms(MAX_DEGREE)] = {
    let mut out = [[0u8; 3]; n_terms(MAX_DEGREE)];
    let mut t = 0;
    let mut d = 0;
    while d <= MAX_DEGREE as u8 {
        let mut i = d as i32;
        while i >= 0 {
            let mut j = (d as i32) - i;
            while j >= 0 {
                out[t] = [i as u8, j as u8, d - i as u8 - j as u8];
                t += 1;
                j -= 1;
            }
            i -= 1;
        }
        d += 1;
    }
    out
};

/// Call `f(term_index, monomial_value)` for every term of degree <= `degree`
/// at normalised coordinates `u`, in the documented order. Powers are built
/// incrementally on the stack; nothing is allocated. One flat loop over a
/// compile-time exponent table (the hot path of `correct`).
///
/// Degrees up to 4 (the paper's range, and what `fit` chooses) get a copy
/// of the loop whose length and exponents are known at compile time, so it
/// unrolls with no bounds checks; the values and their order are the same.
#[inline]
pub fn for_each_monomial(u: [f64; 3], degree: u32, f: impl FnMut(usize, f64)) {
    match degree {
        0 => monomials_of::<0>(u, f),
        1 => monomials_of::<1>(u, f),
        2 => monomials_of::<2>(u, f),
        3 => monomials_of::<3>(u, f),
        4 => monomials_of::<4>(u, f),
        _ => monomials_up_to(u, degree.min(MAX_DEGREE) as usize, f),
    }
}

/// [`for_each_monomial`] for the degree `R`, fixed at compile time.
#[inline(always)]
fn monomials_of<const R: usize>(u: [f64; 3], mut f: impl FnMut(usize, f64)) {
    let [px, py, pz] = powers(u, R);
    let mut t = 0;
    while t < n_terms(R as u32) {
        let e = EXPONENTS[t];
        f(t, px[e[0] as usize] * py[e[1] as usize] * pz[e[2] as usize]);
        t += 1;
    }
}

/// [`for_each_monomial`] for any degree up to [`MAX_DEGREE`].
#[inline(always)]
fn monomials_up_to(u: [f64; 3], r: usize, mut f: impl FnMut(usize, f64)) {
    let [px, py, pz] = powers(u, r);
    for (t, e) in EXPONENTS[..n_terms(r as u32)].iter().enumerate() {
        f(t, px[e[0] as usize] * py[e[1] as usize] * pz[e[2] as usize]);
    }
}

/// Evaluate every monomial of degree <= `degree` at normalised coordinates
/// `u` into `row` (the first `n_terms(degree)` entries; any further entries
/// are left untouched). Does not allocate.
///
/// # Panics
/// If `row` is shorter than `n_terms(degree)` or `degree > MAX_DEGREE`
/// (caller bugs, not data errors).
pub fn eval_into(u: [f64; 3], degree: u32, row: &mut [f64]) {
    assert!(degree <= MAX_DEGREE, "degree {degree} > MAX_DEGREE");
    let row = &mut row[..n_terms(degree)];
    for_each_monomial(u, degree, |t, m| row[t] = m);
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    #[test]
    fn term_counts_match_the_paper() {
        assert_eq!((0..=4).map(n_terms).collect::<Vec<_>>(), vec![1, 4, 10, 20, 35]);
        for d in 0..=MAX_DEGREE {
            assert_eq!(exponents(d).len(), n_terms(d));
            assert_eq!(degree_of_terms(n_terms(d)), Some(d));
        }
        assert_eq!(degree_of_terms(5), None);
    }

    #[test]
    fn order_is_the_documented_graded_lex_order_and_nested() {
        let e = exponents(2);
        let want = [
            [0, 0, 0],
            [1, 0, 0],
            [0, 1, 0],
            [0, 0, 1],
            [2, 0, 0],
            [1, 1, 0],
            [1, 0, 1],
            [0, 2, 0],
            [0, 1, 1],
            [0, 0, 2],
        ];
        assert_eq!(e, want);
        let e4 = exponents(4);
        for d in 0..4 {
            assert_eq!(&e4[..n_terms(d)], &exponents(d)[..]);
        }
        // every exponent triple of total degree <= 4 appears exactly once
        let mut seen = std::collections::HashSet::new();
        for x in &e4 {
            assert!(x.iter().sum::<u32>() <= 4);
            assert!(seen.insert(*x));
        }
    }

    #[test]
    fn normalisation_maps_the_box_to_the_unit_cube() {
        let n = Normalisation::from_points(&[[10.0, -20.0, 5.0], [30.0, 20.0, 5.0], [f64::NAN, 0.0, 0.0]])
            .unwrap();
        assert_eq!(n.centre_mm, [20.0, 0.0, 5.0]);
        assert_eq!(n.half_extent_mm, [10.0, 20.0, MIN_HALF_EXTENT_MM]);
        assert_eq!(n.apply([30.0, -20.0, 6.0]), [1.0, -1.0, 1.0]);
        assert!(Normalisation::from_points(&[]).is_none());
        let v = Normalisation::from_volume(&TargetVolume {
            centre_mm: [1.0, 2.0, 3.0],
            size_mm: [200.0, 200.0, 20.0],
        });
        assert_eq!(v.half_extent_mm, [100.0, 100.0, 10.0]);
        assert!(v.is_valid());
    }

    proptest! {
        #[test]
        fn monomials_equal_the_powers_of_their_exponents(
            x in -2.0..2.0f64, y in -2.0..2.0f64, z in -2.0..2.0f64, degree in 0u32..=6
        ) {
            let mut row = vec![f64::NAN; n_terms(degree) + 1];
            eval_into([x, y, z], degree, &mut row);
            for (t, e) in exponents(degree).iter().enumerate() {
                let want = x.powi(e[0] as i32) * y.powi(e[1] as i32) * z.powi(e[2] as i32);
                prop_assert!((row[t] - want).abs() <= 1e-12 * (1.0 + want.abs()));
            }
            prop_assert!(row[n_terms(degree)].is_nan(), "wrote past the basis");
        }
    }
}
