//! Judging a calibration against the simulator's ground truth: the mean
//! position error over a [`TruthGrid`], the paper's two sweeps V and V' of
//! a pattern, their hybrid pairs with the rig's true clock, and a plain,
//! independent re-implementation of the paper's polynomial fit (free least
//! squares on all pairs by SVD, no region guard) with its 2-fold
//! cross-validation, so the engine in `core` can be compared with what the
//! method itself reaches. Pure numerics, no I/O; nothing here is used by
//! the engine.

use super::{Pattern, Rig, SimulatedRecording, SweepPath, TruthGrid};
use crate::core::hybrid::{HybridOptions, Pair, Setup, build_pairs};
use crate::core::pose::Pose;
use crate::core::temporal::ClockCorrection;
use nalgebra::{DMatrix, DVector, Translation3, Vector3};

/// One calibration datum for the reference fit: the EM tracker's measured
/// position and the optical (true) position, both in the transmitter frame (mm).
pub type PositionPair = (Vector3<f64>, Vector3<f64>);

impl TruthGrid {
    /// Mean position error (mm) over the grid of `correct(measured)`
    /// against the true poses (`|p| *p` for uncorrected).
    pub fn mean_error_mm(&self, correct: impl Fn(&Pose) -> Pose) -> f64 {
        let sum: f64 = self
            .measured
            .iter()
            .zip(&self.truth)
            .map(|(m, t)| (correct(m).translation.vector - t.translation.vector).norm())
            .sum();
        sum / self.truth.len().max(1) as f64
    }
}

impl Rig {
    /// The paper's two sweeps of `pattern` at `speed_mm_s`: V (sweep seed
    /// `2 * seed`, from t = 0) and V' (`2 * seed + 1`, starting 5 s after
    /// V's last sample), as the accuracy tests use them.
    pub fn sweep_pair(&self, pattern: Pattern, speed_mm_s: f64, seed: u64) -> [SimulatedRecording; 2] {
        let v = self.sweep_path(pattern, SweepPath::V, speed_mm_s, 2 * seed, 0.0);
        let t1 = v.recording.samples.iter().map(|s| s.t_host_s).fold(0.0, f64::max) + 5.0;
        let w = self.sweep_path(pattern, SweepPath::VPrime, speed_mm_s, 2 * seed + 1, t1);
        [v, w]
    }

    /// Mean position error (mm) over the 10 mm truth grid of emcal's
    /// default calibration (latency from the sweeps) of the two sweeps of
    /// `pattern` ([`Rig::sweep_pair`] at 40 mm/s) made with `setup`: how
    /// much a set-up's errors cost the whole calibration.
    pub fn calibrated_grid_error_mm(
        &self,
        setup: &crate::core::hybrid::Setup,
        pattern: Pattern,
        seed: u64,
    ) -> Result<f64, crate::core::calibration::CalibrationError> {
        use crate::core::calibration::{CalibrationOptions, LatencySource, calibrate};
        let [v, w] = self.sweep_pair(pattern, 40.0, seed);
        let options = CalibrationOptions {
            volume: Some(self.options().volume),
            ..CalibrationOptions::default()
        };
        let cal = calibrate(
            &[&v.recording, &w.recording],
            setup,
            LatencySource::FromSweeps,
            &options,
        )?;
        Ok(self
            .truth_grid(10.0)
            .mean_error_mm(|m| cal.model.correct(m).receiver_in_transmitter))
    }

    /// Hybrid pairs of a simulated recording built with the rig's true
    /// clock (latency and drift) and the user's nominal set-up, as
    /// measured and optical positions. Empty when no pair can be built.
    pub fn true_clock_pairs(&self, recording: &SimulatedRecording) -> Vec<PositionPair> {
        self.true_clock_hybrid_pairs(recording, &self.nominal_setup())
            .iter()
            .map(|p| (p.measured.translation.vector, p.truth.translation.vector))
            .filter(|(m, t)| m.iter().chain(t.iter()).all(|v| v.is_finite()))
            .collect()
    }

    /// The whole hybrid pairs of a simulated recording built with the
    /// rig's true clock and `setup` (the nominal one, or
    /// [`Rig::true_setup`] for pairs free of the set-up's error). Empty
    /// when no pair can be built.
    pub fn true_clock_hybrid_pairs(&self, recording: &SimulatedRecording, setup: &Setup) -> Vec<Pair> {
        let o = self.options();
        let clock = ClockCorrection {
            latency_s: o.latency_s,
            drift_ppm: o.drift_ppm,
            t_ref_s: 0.0,
        };
        build_pairs(&recording.recording, setup, &clock, &HybridOptions::default())
            .map(|hp| hp.pairs)
            .unwrap_or_default()
    }
}

/// Monomials of total degree <= `degree` of the normalised coordinate `u`.
fn monomials(u: &Vector3<f64>, degree: u32) -> Vec<f64> {
    let mut out = Vec::new();
    for total in 0..=degree {
        for i in (0..=total).rev() {
            for j in (0..=total - i).rev() {
                let k = total - i - j;
                out.push(u.x.powi(i as i32) * u.y.powi(j as i32) * u.z.powi(k as i32));
            }
        }
    }
    out
}

/// A least-squares polynomial model of the displacement `truth - measured`
/// as a function of the measured position, coordinates normalised by a box
/// (`(p - centre) / half`), solved by SVD. Applied everywhere (no guard).
#[derive(Debug, Clone, PartialEq)]
pub struct ReferencePolynomial {
    pub degree: u32,
    centre: Vector3<f64>,
    half: Vector3<f64>,
    /// One row per monomial, one column per axis.
    coefficients: DMatrix<f64>,
}

impl ReferencePolynomial {
    /// Fit on `pairs` with coordinates normalised by the box of centre
    /// `centre_mm` and half sizes `half_mm`. None without enough pairs for
    /// the degree or with a degenerate box.
    pub fn fit(pairs: &[PositionPair], degree: u32, centre_mm: [f64; 3], half_mm: [f64; 3]) -> Option<Self> {
        let centre = Vector3::from(centre_mm);
        let half = Vector3::from(half_mm);
        if !half.iter().all(|h| h.is_finite() && *h > 0.0) {
            return None;
        }
        let n_terms = monomials(&Vector3::zeros(), degree).len();
        if pairs.len() < n_terms {
            return None;
        }
        let mut a = DMatrix::zeros(pairs.len(), n_terms);
        let mut b = DMatrix::zeros(pairs.len(), 3);
        for (r, (meas, truth)) in pairs.iter().enumerate() {
            let u = (meas - centre).component_div(&half);
            for (c, m) in monomials(&u, degree).into_iter().enumerate() {
                a[(r, c)] = m;
            }
            let e = truth - meas;
            for k in 0..3 {
                b[(r, k)] = e[k];
            }
        }
        let coefficients = a.svd(true, true).solve(&b, 1e-12).ok()?;
        Some(Self {
            degree,
            centre,
            half,
            coefficients,
        })
    }

    /// The corrected position of a measured one (mm).
    pub fn correct_position(&self, measured_mm: &Vector3<f64>) -> Vector3<f64> {
        let u = (measured_mm - self.centre).component_div(&self.half);
        let e = self.coefficients.transpose() * DVector::from_vec(monomials(&u, self.degree));
        measured_mm + Vector3::new(e[0], e[1], e[2])
    }

    /// A measured pose with its position corrected (orientation unchanged).
    pub fn correct(&self, measured: &Pose) -> Pose {
        Pose::from_parts(
            Translation3::from(self.correct_position(&measured.translation.vector)),
            measured.rotation,
        )
    }

    /// Mean distance (mm) between corrected measured and true positions.
    pub fn mean_error_mm(&self, pairs: &[PositionPair]) -> f64 {
        let sum: f64 = pairs
            .iter()
            .map(|(m, t)| (self.correct_position(m) - t).norm())
            .sum();
        sum / pairs.len().max(1) as f64
    }
}

/// The paper's method on two sweeps, plainly: for each degree
/// `0..=max_degree` fit on V and score on V', fit on V' and score on V
/// (mean position error over every held-out pair), pick the degree with
/// the lowest mean of the two, and fit that degree on all pairs. Returns
/// the final model and the cross-validated error per degree (mm; infinite
/// where a sweep had too few pairs).
pub fn paper_method(
    v: &[PositionPair],
    w: &[PositionPair],
    max_degree: u32,
    centre_mm: [f64; 3],
    half_mm: [f64; 3],
) -> Option<(ReferencePolynomial, Vec<f64>)> {
    let cv: Vec<f64> = (0..=max_degree)
        .map(|d| {
            let fold = |train: &[PositionPair], test: &[PositionPair]| {
                ReferencePolynomial::fit(train, d, centre_mm, half_mm).map(|m| m.mean_error_mm(test))
            };
            match (fold(v, w), fold(w, v)) {
                (Some(a), Some(b)) if a.is_finite() && b.is_finite() => 0.5 * (a + b),
                _ => f64::INFINITY,
            }
        })
        .collect();
    let best = (0..cv.len()).min_by(|&a, &b| cv[a].total_cmp(&cv[b]))?;
    let all: Vec<PositionPair> = v.iter().chain(w).copied().collect();
    let model = ReferencePolynomial::fit(&all, best as u32, centre_mm, half_mm)?;
    Some((model, cv))
}

/// Spearman rank correlation of two equally long samples (ties broken by
/// order): how well an expected error per grid node ranks the true one.
pub fn spearman(a: &[f64], b: &[f64]) -> f64 {
    let rank = |v: &[f64]| {
        let mut idx: Vec<usize> = (0..v.len()).collect();
        idx.sort_by(|&i, &j| v[i].total_cmp(&v[j]));
        let mut r = vec![0.0; v.len()];
        for (k, &i) in idx.iter().enumerate() {
            r[i] = k as f64;
        }
        r
    };
    let (ra, rb) = (rank(a), rank(b));
    let m = (ra.len() as f64 - 1.0) / 2.0;
    let cov: f64 = ra.iter().zip(&rb).map(|(x, y)| (x - m) * (y - m)).sum();
    let var: f64 = ra.iter().map(|x| (x - m).powi(2)).sum();
    if var > 0.0 { cov / var } else { f64::NAN }
}
