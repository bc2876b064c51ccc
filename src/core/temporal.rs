//! Temporal calibration: the latency (and clock drift) between the magnetic
//! and optical streams, METHOD.md eqs. 6-11, plus emcal's in-place and
//! from-sweep estimators. One report out, whichever way in.

use crate::core::hybrid::{
    HybridError, HybridOptions, OpticalStreams, Setup, TimedStream, receiver_in_transmitter_from_optical,
};
use crate::core::sample::{Recording, Tool};
use serde::{Deserialize, Serialize};

/// Maps magnetic host timestamps onto the optical time base.
///
/// Convention: a magnetic sample stamped `t_m` shows the physical state that
/// the optical tracker stamped `t_o = t_m - latency_s - drift_ppm * 1e-6 * (t_m - t_ref_s)`.
/// A positive latency means the EM data arrive later than the optical data
/// of the same instant (28 ms in the paper).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ClockCorrection {
    pub latency_s: f64,
    pub drift_ppm: f64,
    /// Reference time at which the drift term is zero (s, magnetic clock).
    pub t_ref_s: f64,
}

impl ClockCorrection {
    pub const ZERO: ClockCorrection = ClockCorrection {
        latency_s: 0.0,
        drift_ppm: 0.0,
        t_ref_s: 0.0,
    };

    pub fn from_latency_s(latency_s: f64) -> Self {
        Self {
            latency_s,
            ..Self::ZERO
        }
    }

    /// The optical timestamp of the instant a magnetic sample stamped `t_magnetic_s` shows.
    pub fn magnetic_to_optical_s(&self, t_magnetic_s: f64) -> f64 {
        t_magnetic_s - self.latency_s - self.drift_ppm * 1e-6 * (t_magnetic_s - self.t_ref_s)
    }
}

/// How the latency was obtained.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum LatencyMethod {
    /// Dedicated recording in a metal-free place, eqs. 7-11.
    MetalFree,
    /// Dedicated recording of quick strokes inside the distorted volume.
    InPlace,
    /// Jointly with the distortion from the calibration sweep(s).
    FromSweep,
    /// Given by the user (`--latency-ms`).
    Fixed,
}

/// Outcome of temporal calibration, as written into the fit report.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LatencyReport {
    pub method: LatencyMethod,
    pub latency_ms: f64,
    /// One-sigma uncertainty of `latency_ms`.
    pub sigma_ms: f64,
    pub drift_ppm: f64,
    pub drift_sigma_ppm: f64,
    /// Reference time of the drift term (s, magnetic clock).
    pub t_ref_s: f64,
    /// False when the data do not pin the lag down (slow sweeps); then the
    /// latency is set to the best guess and `sigma_ms` says how loose it is.
    pub identifiable: bool,
    /// Median tool speed during the recording (mm/s).
    pub speed_mm_s: f64,
    /// Position error that `sigma_ms` implies at that speed (mm).
    pub implied_position_error_mm: f64,
    /// Magnetic samples used.
    pub points: usize,
    /// Plain-language remarks (e.g. "lag not identifiable at 12 mm/s").
    pub notes: Vec<String>,
}

impl LatencyReport {
    /// A latency given by the user: exact, no drift, nothing measured yet.
    pub fn fixed(latency_ms: f64) -> Self {
        Self {
            method: LatencyMethod::Fixed,
            latency_ms,
            sigma_ms: 0.0,
            drift_ppm: 0.0,
            drift_sigma_ppm: 0.0,
            t_ref_s: 0.0,
            identifiable: true,
            speed_mm_s: 0.0,
            implied_position_error_mm: 0.0,
            points: 0,
            notes: vec!["latency given by the user".into()],
        }
    }

    pub fn clock(&self) -> ClockCorrection {
        ClockCorrection {
            latency_s: self.latency_ms * 1e-3,
            drift_ppm: self.drift_ppm,
            t_ref_s: self.t_ref_s,
        }
    }
}

#[derive(Debug, Clone, PartialEq)]
pub struct LatencyOptions {
    /// Search range of the lag (ms), both signs.
    pub max_abs_latency_ms: f64,
    /// Estimate the clock drift too (needs >= ~20 s of data).
    pub estimate_drift: bool,
}

impl Default for LatencyOptions {
    fn default() -> Self {
        Self {
            max_abs_latency_ms: 200.0,
            estimate_drift: true,
        }
    }
}

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum TemporalError {
    #[error(transparent)]
    Hybrid(#[from] crate::core::hybrid::HybridError),
    #[error("too little motion to estimate the latency: {0}")]
    TooLittleMotion(String),
}

/// Lag uncertainty (ms) above which the data are said not to pin the lag down.
pub const IDENTIFIABLE_SIGMA_MS: f64 = 10.0;
/// Median tool speed (mm/s, from a noise-robust optical velocity) below
/// which a recording has too little motion for any lag estimate.
pub const MIN_SPEED_MM_S: f64 = 5.0;
/// Fewest usable magnetic samples.
pub const MIN_POINTS: usize = 30;
/// Shortest recording (s) on which the clock drift is estimated.
pub const MIN_DRIFT_DURATION_S: f64 = 15.0;
/// Drift estimates looser than this (ppm, one sigma) are dropped (drift fixed at 0).
const DRIFT_MAX_SIGMA_PPM: f64 = 100.0;
/// 90th percentile of the fitted distortion offsets (mm) above which a
/// dedicated recording is taken to be in-place (inside the distortion).
const IN_PLACE_OFFSET_MM: f64 = 5.0;
/// Length of the windows of the local (offset + linear) distortion model (s).
const WINDOW_S: f64 = 1.0;
/// Length scale of the local linear term (mm); only conditions the ridge.
const LOCAL_SCALE_MM: f64 = 50.0;
/// Ridge on the local linear coefficients (in units of LOCAL_SCALE_MM): a
/// weak prior that only steadies directions the strokes do not span.
const LOCAL_RIDGE: f64 = 1e-3;
/// Degree of the whole-sweep distortion polynomial of the from-sweep estimator.
const SWEEP_DEGREE: u32 = 4;
/// From a sweep the lag's error is dominated by the polynomial's model
/// error, which no residual-based variance captures fully (it is
/// systematic and spatially correlated). The statistical sigma is therefore
/// expanded by this factor, so that the reported sigma covers the true lag
/// in at least 9 of 10 runs (checked on seeded synthetic sweeps).
const SWEEP_COVERAGE_FACTOR: f64 = 2.0;
/// Degree of the whole-recording polynomial tried on dedicated recordings.
const DEDICATED_DEGREE: u32 = 3;
/// The polynomial is adequate when its residual variance is within this
/// factor of the local windows'.
const ADEQUATE_VARIANCE_RATIO: f64 = 1.15;
/// Length of the time blocks of the cluster-robust variance (s), when the
/// nuisance model does not define blocks itself.
const CLUSTER_S: f64 = 2.0;
/// Cell size of the spatial clusters of the cluster-robust variance (mm).
const CLUSTER_MM: f64 = 50.0;
/// Coarse grid step of the lag search (s).
const GRID_STEP_S: f64 = 0.005;
/// Newton steps at most (each is one pass over the data).
const MAX_NEWTON_STEPS: usize = 12;
/// A candidate lag whose distortion model moves the measured points by more
/// than this fraction of the motion itself is implausible (a fitted
/// Jacobian near -2 is how a half-period alias of periodic strokes looks).
const MAX_GAIN: f64 = 1.0;
/// Two minima of the lag cost closer than this in chi-square are ambiguous.
const AMBIGUITY_CHI2: f64 = 9.0;

type V3 = [f64; 3];
/// Mean squared residual, points used and distortion gain of one grid lag.
type GridEval = Option<(f64, usize, f64)>;

fn sub(a: V3, b: V3) -> V3 {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}
fn dot(a: V3, b: V3) -> f64 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}
fn scale(a: V3, s: f64) -> V3 {
    [a[0] * s, a[1] * s, a[2] * s]
}
fn finite3(a: V3) -> bool {
    a.iter().all(|v| v.is_finite())
}

/// Median of a slice (reorders it); NaN-free input expected.
fn median(v: &mut [f64]) -> f64 {
    quantile(v, 0.5)
}

fn quantile(v: &mut [f64], q: f64) -> f64 {
    if v.is_empty() {
        return f64::NAN;
    }
    v.sort_by(|a, b| a.total_cmp(b));
    let i = ((v.len() - 1) as f64 * q).round() as usize;
    v[i.min(v.len() - 1)]
}

/// The optical truth of the receiver position (transmitter frame) at the
/// stylus timestamps of one recording, for repeated linear interpolation.
#[derive(Clone)]
struct Track {
    t: Vec<f64>,
    p: Vec<V3>,
    ok: Vec<bool>,
    /// Widest bracket interpolated across (s): 1.6 optical periods, so a
    /// single missing sample is already a gap.
    max_gap_s: f64,
}

impl Track {
    fn new(recording: &Recording, setup: &Setup) -> Result<Self, TemporalError> {
        let optical = OpticalStreams::from_recording(recording)?;
        let st = &optical.stylus;
        let mut steps: Vec<f64> = st
            .t_s
            .windows(2)
            .map(|w| w[1] - w[0])
            .filter(|d| *d > 0.0 && d.is_finite())
            .collect();
        if steps.is_empty() {
            return Err(TemporalError::TooLittleMotion(
                "fewer than two optical stylus samples".into(),
            ));
        }
        let bracket_s = HybridOptions::default().max_bracket_s;
        let max_gap_s = (1.6 * median(&mut steps)).min(bracket_s);
        let n = st.t_s.len();
        let mut track = Track {
            t: Vec::with_capacity(n),
            p: Vec::with_capacity(n),
            ok: Vec::with_capacity(n),
            max_gap_s,
        };
        for k in 0..n {
            let tk = st.t_s[k];
            let truth = if st.valid[k] && tk.is_finite() {
                optical
                    .generator
                    .at(tk, bracket_s)
                    .map(|g| receiver_in_transmitter_from_optical(setup, &g, &st.poses[k]))
            } else {
                None
            };
            let p = truth.map(|x| {
                let v = x.translation.vector;
                [v.x, v.y, v.z]
            });
            let good = p.is_some_and(finite3) && tk.is_finite();
            track.t.push(if tk.is_finite() { tk } else { f64::NEG_INFINITY });
            track.p.push(if good { p.unwrap_or([0.0; 3]) } else { [0.0; 3] });
            track.ok.push(good);
        }
        Ok(track)
    }

    fn gap_ok(&self, a: usize) -> bool {
        let h = self.t[a + 1] - self.t[a];
        self.ok[a] && self.ok[a + 1] && h > 0.0 && h <= self.max_gap_s
    }

    /// Interpolated position, its time derivative (mm/s) and the index of
    /// the bracketing segment's first sample; None in gaps and outside the
    /// track. Cubic (Lagrange through the samples `a-1..=a+2`) where those
    /// four are usable, which keeps the interpolation error of fast, curved
    /// motion (and the phase-dependent lag bias it causes) far below the
    /// noise; linear otherwise (`cubic` = false).
    fn at(&self, tau: f64, want_velocity: bool) -> Option<(V3, V3, usize, bool)> {
        let j = self.t.partition_point(|&t| t <= tau);
        if j == 0 || j >= self.t.len() {
            return None;
        }
        let a = j - 1;
        if !self.gap_ok(a) {
            return None;
        }
        if a >= 1 && a + 2 < self.t.len() && self.gap_ok(a - 1) && self.gap_ok(a + 1) {
            let ts = [self.t[a - 1], self.t[a], self.t[a + 1], self.t[a + 2]];
            let mut w = [0.0; 4];
            let mut dw = [0.0; 4];
            for (i, ti) in ts.iter().enumerate() {
                let mut prod = 1.0;
                let mut denom = 1.0;
                for (m, tm) in ts.iter().enumerate() {
                    if m != i {
                        prod *= tau - tm;
                        denom *= ti - tm;
                    }
                }
                w[i] = prod / denom;
                if !want_velocity {
                    continue;
                }
                // derivative: sum over l != i of prod_{m != i, l} (tau - t_m) / denom
                let mut d = 0.0;
                for l in 0..4 {
                    if l == i {
                        continue;
                    }
                    let mut q = 1.0;
                    for (m, tm) in ts.iter().enumerate() {
                        if m != i && m != l {
                            q *= tau - tm;
                        }
                    }
                    d += q;
                }
                dw[i] = d / denom;
            }
            let mut pos = [0.0; 3];
            let mut vel = [0.0; 3];
            for i in 0..4 {
                let pi = self.p[a - 1 + i];
                for ax in 0..3 {
                    pos[ax] += w[i] * pi[ax];
                    vel[ax] += dw[i] * pi[ax];
                }
            }
            return Some((pos, vel, a, true));
        }
        let h = self.t[j] - self.t[a];
        let alpha = (tau - self.t[a]) / h;
        let (pa, pb) = (self.p[a], self.p[j]);
        let d = sub(pb, pa);
        Some((
            [pa[0] + alpha * d[0], pa[1] + alpha * d[1], pa[2] + alpha * d[2]],
            scale(d, 1.0 / h),
            a,
            false,
        ))
    }

    /// Velocity over the segment `a..a+1` from the samples either side of
    /// it (`a-1` and `a+2`): its noise is independent of the noise of the
    /// interpolated position, which keeps the lag estimate unbiased when the
    /// sampling phases are locked (e.g. 40 Hz EM against 20 Hz optical).
    fn wide_velocity(&self, a: usize) -> Option<V3> {
        if a == 0 || a + 2 >= self.t.len() {
            return None;
        }
        if !(self.gap_ok(a - 1) && self.gap_ok(a) && self.gap_ok(a + 1)) {
            return None;
        }
        let h = self.t[a + 2] - self.t[a - 1];
        Some(scale(sub(self.p[a + 2], self.p[a - 1]), 1.0 / h))
    }

    /// Median speed of the track from the noise-robust velocity (mm/s).
    fn speeds(&self, out: &mut Vec<f64>) {
        for a in 1..self.t.len().saturating_sub(2) {
            if let Some(v) = self.wide_velocity(a) {
                out.push(dot(v, v).sqrt());
            }
        }
    }
}

/// How the distortion is modelled while the lag is searched.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Design {
    /// Offset plus linear term in position per short time window.
    Windowed,
    /// One polynomial in position of this total degree over everything.
    Polynomial(u32),
}

/// Exponents of the trivariate monomials of total degree <= r, constant first.
fn exponents(r: u32) -> Vec<[u32; 3]> {
    let mut out = vec![];
    for d in 0..=r {
        for a in (0..=d).rev() {
            for b in (0..=d - a).rev() {
                out.push([a, b, d - a - b]);
            }
        }
    }
    out
}

/// In-place Cholesky of the lower triangle of a k x k row-major matrix.
fn cholesky(a: &mut [f64], k: usize) -> bool {
    for j in 0..k {
        let mut d = a[j * k + j];
        for l in 0..j {
            d -= a[j * k + l] * a[j * k + l];
        }
        if !(d > 0.0 && d.is_finite()) {
            return false;
        }
        let d = d.sqrt();
        a[j * k + j] = d;
        for i in j + 1..k {
            let mut s = a[i * k + j];
            for l in 0..j {
                s -= a[i * k + l] * a[j * k + l];
            }
            a[i * k + j] = s / d;
        }
    }
    true
}

/// Solve `L L^T X = B` for a k x nrhs row-major `B`, in place.
fn chol_solve(l: &[f64], k: usize, rhs: &mut [f64], nrhs: usize) {
    for c in 0..nrhs {
        for i in 0..k {
            let mut s = rhs[i * nrhs + c];
            for j in 0..i {
                s -= l[i * k + j] * rhs[j * nrhs + c];
            }
            rhs[i * nrhs + c] = s / l[i * k + i];
        }
        for i in (0..k).rev() {
            let mut s = rhs[i * nrhs + c];
            for j in i + 1..k {
                s -= l[j * k + i] * rhs[j * nrhs + c];
            }
            rhs[i * nrhs + c] = s / l[i * k + i];
        }
    }
}

/// Magnetic samples with their nuisance (distortion) design, and the
/// optical tracks they are compared against.
struct Problem {
    tracks: Vec<Track>,
    t: Vec<f64>,
    m: Vec<V3>,
    rec: Vec<usize>,
    block: Vec<usize>,
    cluster: Vec<usize>,
    /// Basis rows, `k` per point.
    x: Vec<f64>,
    k: usize,
    nblocks: usize,
    nclusters: usize,
    /// Gram matrix per block over all points (lower triangle used).
    g_full: Vec<f64>,
    ridge: Vec<f64>,
    t_ref: f64,
    duration_s: f64,
}

/// Reusable buffers (no allocation in the search loops).
struct Scratch {
    g: Vec<f64>,
    fac: Vec<f64>,
    b: Vec<f64>,
    s: Vec<f64>,
    n: Vec<usize>,
    sm: Vec<f64>,
    smm: Vec<f64>,
    used: Vec<bool>,
    inset: Vec<bool>,
    a: Vec<V3>,
    jl: Vec<V3>,
    zl: Vec<V3>,
    gc: Vec<[f64; 2]>,
    speed: Vec<f64>,
    beta: Vec<f64>,
    beta_all: Vec<f64>,
    offset: Vec<f64>,
}

/// The lag (and drift) and their statistics at a fitted point.
#[derive(Debug, Clone, Copy)]
struct Fit {
    latency_s: f64,
    drift_ppm: f64,
    var_naive: [f64; 2],
    var_sandwich: [f64; 2],
    sigma2_mm2: f64,
    points: usize,
    speed_mm_s: f64,
    offset_p90_mm: f64,
}

impl Fit {
    fn sigma_s(&self) -> f64 {
        self.var_naive[0].max(self.var_sandwich[0]).max(0.0).sqrt()
    }
    fn drift_sigma_ppm(&self) -> f64 {
        self.var_naive[1].max(self.var_sandwich[1]).max(0.0).sqrt()
    }
}

impl Problem {
    fn new(
        recordings: &[&Recording],
        setup: &Setup,
        design: Design,
        max_lag_s: f64,
    ) -> Result<Self, TemporalError> {
        let mut tracks = Vec::with_capacity(recordings.len());
        let (mut t, mut m, mut rec) = (vec![], vec![], vec![]);
        for (r, recording) in recordings.iter().enumerate() {
            let track = Track::new(recording, setup)?;
            let mag = TimedStream::from_stream(&recording.stream(Tool::Receiver));
            if mag.t_s.is_empty() {
                return Err(HybridError::MissingTool("magnetic receiver").into());
            }
            let good_t = || {
                track
                    .t
                    .iter()
                    .zip(&track.ok)
                    .filter(|(_, ok)| **ok)
                    .map(|(t, _)| *t)
            };
            let t0 = good_t().fold(f64::INFINITY, f64::min);
            let t1 = good_t().fold(f64::NEG_INFINITY, f64::max);
            for i in 0..mag.t_s.len() {
                let ti = mag.t_s[i];
                let v = mag.poses[i].translation.vector;
                let p = [v.x, v.y, v.z];
                if !mag.valid[i] || !ti.is_finite() || !finite3(p) {
                    continue;
                }
                if ti + max_lag_s < t0 || ti - max_lag_s > t1 {
                    continue;
                }
                t.push(ti);
                m.push(p);
                rec.push(r);
            }
            tracks.push(track);
        }
        if t.len() < MIN_POINTS {
            return Err(TemporalError::TooLittleMotion(format!(
                "only {} valid magnetic samples overlap the optical data (need {MIN_POINTS})",
                t.len()
            )));
        }
        let k = match design {
            Design::Windowed => 4,
            Design::Polynomial(r) => exponents(r).len(),
        };
        // Window/cluster keys; points are sorted within a recording.
        let first_t: Vec<f64> = (0..recordings.len())
            .map(|r| {
                t.iter()
                    .zip(&rec)
                    .filter(|(_, rr)| **rr == r)
                    .map(|(t, _)| *t)
                    .fold(f64::INFINITY, f64::min)
            })
            .collect();
        let key = |i: usize, len_s: f64| (rec[i], ((t[i] - first_t[rec[i]]) / len_s).floor() as i64);
        let runs = |len_s: f64| -> Vec<usize> {
            let mut ids = Vec::with_capacity(t.len());
            let mut id = 0usize;
            for i in 0..t.len() {
                if i > 0 && key(i, len_s) != key(i - 1, len_s) {
                    id += 1;
                }
                ids.push(id);
            }
            ids
        };
        let (block_raw, cluster_raw) = match design {
            Design::Windowed => {
                let b = runs(WINDOW_S);
                (b.clone(), b)
            }
            Design::Polynomial(_) => {
                // Spatial cells: the model error of a polynomial fit is
                // smooth in space, so residuals that share a cell are
                // correlated whenever the sweep passes it, whatever the time.
                let mut ids = std::collections::HashMap::new();
                let cells: Vec<usize> = m
                    .iter()
                    .map(|p| {
                        let key: [i64; 3] = std::array::from_fn(|ax| (p[ax] / CLUSTER_MM).floor() as i64);
                        let next = ids.len();
                        *ids.entry(key).or_insert(next)
                    })
                    .collect();
                let _ = runs(CLUSTER_S);
                (vec![0; t.len()], cells)
            }
        };
        // Drop windows too short for their local model.
        let nraw = block_raw.last().map_or(0, |b| b + 1);
        let mut count = vec![0usize; nraw];
        for &b in &block_raw {
            count[b] += 1;
        }
        let keep: Vec<bool> = block_raw.iter().map(|&b| count[b] >= 3 * k).collect();
        let compact = |ids: &[usize]| -> (Vec<usize>, usize) {
            let mut dense = std::collections::HashMap::new();
            let mut out = Vec::with_capacity(ids.len());
            for (i, &raw) in ids.iter().enumerate() {
                if keep[i] {
                    let next = dense.len();
                    out.push(*dense.entry(raw).or_insert(next));
                }
            }
            (out, dense.len())
        };
        let (block, nblocks) = compact(&block_raw);
        let (cluster, nclusters) = compact(&cluster_raw);
        let filter = |v: &[f64]| -> Vec<f64> {
            v.iter()
                .zip(&keep)
                .filter(|(_, k)| **k)
                .map(|(x, _)| *x)
                .collect()
        };
        let t = filter(&t);
        let m: Vec<V3> = m
            .iter()
            .zip(&keep)
            .filter(|(_, k)| **k)
            .map(|(x, _)| *x)
            .collect();
        let rec: Vec<usize> = rec
            .iter()
            .zip(&keep)
            .filter(|(_, k)| **k)
            .map(|(x, _)| *x)
            .collect();
        if t.len() < MIN_POINTS || nblocks == 0 {
            return Err(TemporalError::TooLittleMotion(format!(
                "only {} magnetic samples in windows long enough for a local model",
                t.len()
            )));
        }
        let n = t.len();
        let mut x = vec![0.0; n * k];
        let mut ridge = vec![0.0; k];
        match design {
            Design::Windowed => {
                let mut c = vec![[0.0; 3]; nblocks];
                let mut cnt = vec![0.0; nblocks];
                for i in 0..n {
                    for ax in 0..3 {
                        c[block[i]][ax] += m[i][ax];
                    }
                    cnt[block[i]] += 1.0;
                }
                for i in 0..n {
                    let b = block[i];
                    x[i * k] = 1.0;
                    for ax in 0..3 {
                        x[i * k + 1 + ax] = (m[i][ax] - c[b][ax] / cnt[b]) / LOCAL_SCALE_MM;
                    }
                }
                ridge[1..].fill(LOCAL_RIDGE);
            }
            Design::Polynomial(r) => {
                let ex = exponents(r);
                let mut lo = [f64::INFINITY; 3];
                let mut hi = [f64::NEG_INFINITY; 3];
                for p in &m {
                    for ax in 0..3 {
                        lo[ax] = lo[ax].min(p[ax]);
                        hi[ax] = hi[ax].max(p[ax]);
                    }
                }
                let c: V3 = std::array::from_fn(|ax| 0.5 * (lo[ax] + hi[ax]));
                let h: V3 = std::array::from_fn(|ax| (0.5 * (hi[ax] - lo[ax])).max(1.0));
                let rr = r as usize;
                let mut pw = vec![[1.0; 3]; rr + 1];
                for i in 0..n {
                    let u: V3 = std::array::from_fn(|ax| (m[i][ax] - c[ax]) / h[ax]);
                    for d in 1..=rr {
                        for ax in 0..3 {
                            pw[d][ax] = pw[d - 1][ax] * u[ax];
                        }
                    }
                    for (j, e) in ex.iter().enumerate() {
                        x[i * k + j] = pw[e[0] as usize][0] * pw[e[1] as usize][1] * pw[e[2] as usize][2];
                    }
                }
                ridge[1..].fill(1e-7 * n as f64);
            }
        }
        let mut g_full = vec![0.0; nblocks * k * k];
        for i in 0..n {
            let g = &mut g_full[block[i] * k * k..(block[i] + 1) * k * k];
            let xi = &x[i * k..(i + 1) * k];
            for j in 0..k {
                for l in 0..=j {
                    g[j * k + l] += xi[j] * xi[l];
                }
            }
        }
        let t_ref = t.iter().sum::<f64>() / n as f64;
        let duration_s = t.iter().fold(f64::NEG_INFINITY, |a, &b| a.max(b))
            - t.iter().fold(f64::INFINITY, |a, &b| a.min(b));
        Ok(Self {
            tracks,
            t,
            m,
            rec,
            block,
            cluster,
            x,
            k,
            nblocks,
            nclusters,
            g_full,
            ridge,
            t_ref,
            duration_s,
        })
    }

    /// The same points under the polynomial design of a lower degree `r`:
    /// the basis is graded, so its columns and Gram matrix are the leading
    /// ones of this problem's (same normalisation, same points). None
    /// unless this is a one-block polynomial problem of degree >= `r`.
    fn reduced(&self, r: u32) -> Option<Problem> {
        let kr = exponents(r).len();
        if self.nblocks != 1 || kr > self.k {
            return None;
        }
        let k = self.k;
        let n = self.t.len();
        let mut x = Vec::with_capacity(n * kr);
        for i in 0..n {
            x.extend_from_slice(&self.x[i * k..i * k + kr]);
        }
        let mut g_full = vec![0.0; kr * kr];
        for j in 0..kr {
            for l in 0..kr {
                g_full[j * kr + l] = self.g_full[j * k + l];
            }
        }
        Some(Problem {
            tracks: self.tracks.clone(),
            t: self.t.clone(),
            m: self.m.clone(),
            rec: self.rec.clone(),
            block: self.block.clone(),
            cluster: self.cluster.clone(),
            x,
            k: kr,
            nblocks: 1,
            nclusters: self.nclusters,
            g_full,
            ridge: self.ridge[..kr].to_vec(),
            t_ref: self.t_ref,
            duration_s: self.duration_s,
        })
    }

    fn scratch(&self) -> Scratch {
        let n = self.t.len();
        let nb = self.nblocks;
        let k = self.k;
        Scratch {
            g: vec![0.0; nb * k * k],
            fac: vec![0.0; k * k],
            b: vec![0.0; nb * k * 15],
            beta_all: vec![0.0; nb * k * 9],
            s: vec![0.0; nb],
            n: vec![0; nb],
            sm: vec![0.0; nb * 3],
            smm: vec![0.0; nb],
            used: vec![false; nb],
            inset: vec![false; n],
            a: vec![[0.0; 3]; n],
            jl: vec![[0.0; 3]; n],
            zl: vec![[0.0; 3]; n],
            gc: vec![[0.0; 2]; self.nclusters],
            speed: Vec::with_capacity(n),
            beta: vec![0.0; k * 3],
            offset: Vec::with_capacity(n),
        }
    }

    fn tau(&self, i: usize, latency_s: f64, drift_ppm: f64) -> f64 {
        let t = self.t[i];
        t - latency_s - drift_ppm * 1e-6 * (t - self.t_ref)
    }

    fn downdate(&self, g: &mut [f64], i: usize) {
        let k = self.k;
        let xi = &self.x[i * k..(i + 1) * k];
        let gb = &mut g[self.block[i] * k * k..(self.block[i] + 1) * k * k];
        for j in 0..k {
            for l in 0..=j {
                gb[j * k + l] -= xi[j] * xi[l];
            }
        }
    }

    /// Factor block `b`'s Gram (plus ridge) into `sc.fac`.
    fn factor(&self, sc: &mut Scratch, b: usize) -> bool {
        let k = self.k;
        sc.fac.copy_from_slice(&sc.g[b * k * k..(b + 1) * k * k]);
        for j in 0..k {
            sc.fac[j * k + j] += self.ridge[j];
        }
        cholesky(&mut sc.fac, k)
    }

    /// Profile cost of one lag on the coarse grid: mean squared residual
    /// per coordinate after the distortion model, the number of points
    /// with optical data, and the distortion model's gain (fitted
    /// position-dependent motion over measured motion).
    fn grid_eval(&self, latency_s: f64, drift_ppm: f64, sc: &mut Scratch) -> Option<(f64, usize, f64)> {
        let k = self.k;
        let nrhs = 3;
        sc.g.copy_from_slice(&self.g_full);
        sc.b[..self.nblocks * k * nrhs].fill(0.0);
        sc.s.fill(0.0);
        sc.n.fill(0);
        sc.sm.fill(0.0);
        sc.smm.fill(0.0);
        for i in 0..self.t.len() {
            let tau = self.tau(i, latency_s, drift_ppm);
            match self.tracks[self.rec[i]].at(tau, false) {
                Some((p, _, _, _)) => {
                    let bl = self.block[i];
                    let a = sub(self.m[i], p);
                    let xi = &self.x[i * k..(i + 1) * k];
                    let bb = &mut sc.b[bl * k * nrhs..(bl + 1) * k * nrhs];
                    for j in 0..k {
                        for ax in 0..3 {
                            bb[j * nrhs + ax] += xi[j] * a[ax];
                        }
                    }
                    sc.s[bl] += dot(a, a);
                    sc.n[bl] += 1;
                    for ax in 0..3 {
                        sc.sm[bl * 3 + ax] += self.m[i][ax];
                    }
                    sc.smm[bl] += dot(self.m[i], self.m[i]);
                }
                None => self.downdate(&mut sc.g, i),
            }
        }
        let (mut cost, mut n, mut num, mut den) = (0.0, 0usize, 0.0, 0.0);
        for bl in 0..self.nblocks {
            let nb = sc.n[bl];
            if nb < 2 * k || !self.factor(sc, bl) {
                continue;
            }
            let off = bl * k * nrhs;
            sc.beta.copy_from_slice(&sc.b[off..off + k * nrhs]);
            chol_solve(&sc.fac, k, &mut sc.beta, nrhs);
            let beta = &sc.beta;
            let fit: f64 = (0..k * nrhs).map(|j| sc.b[off + j] * beta[j]).sum();
            cost += (sc.s[bl] - fit).max(0.0);
            n += nb;
            // gain: variance of the non-constant part of the fit over the
            // variance of the measured positions in the block
            let g = &sc.g[bl * k * k..(bl + 1) * k * k];
            let gs = |j: usize, l: usize| if j >= l { g[j * k + l] } else { g[l * k + j] };
            for ax in 0..3 {
                let mut quad = 0.0;
                let mut lin = 0.0;
                for j in 1..k {
                    let bj = beta[j * nrhs + ax];
                    lin += gs(j, 0) * bj;
                    for l in 1..k {
                        quad += bj * gs(j, l) * beta[l * nrhs + ax];
                    }
                }
                num += quad - lin * lin / nb as f64;
            }
            let sm = [sc.sm[bl * 3], sc.sm[bl * 3 + 1], sc.sm[bl * 3 + 2]];
            den += sc.smm[bl] - dot(sm, sm) / nb as f64;
        }
        (n > 0).then(|| {
            (
                cost / (3 * n) as f64,
                n,
                if den > 0.0 { num / den } else { f64::INFINITY },
            )
        })
    }

    /// One pass of the estimating equations at `(latency_s, drift_ppm)`:
    /// the Newton step, and with `stats` the statistics. `p` = 1 (lag) or
    /// 2 (lag, drift).
    ///
    /// The residuals are `r = P (m - o(tau))` with `P` the projection off
    /// the distortion model; the equations are `sum z~ . r = 0` with the
    /// instrument `z` the optical velocity from the samples outside the
    /// interpolation bracket (and `z w` for the drift). Sums of projected
    /// products come from block sums: `z~ . y = z . y - (X^T z)^T G^-1 (X^T y)`.
    fn iv_pass(
        &self,
        latency_s: f64,
        drift_ppm: f64,
        p: usize,
        stats: bool,
        sc: &mut Scratch,
    ) -> Option<([f64; 2], Option<Fit>)> {
        let k = self.k;
        let nq = 1 + 2 * p; // a, z_0..z_p, j_0..j_p
        let nrhs = 3 * nq;
        let nsol = 3 * (1 + p); // a and z columns are solved
        sc.g.copy_from_slice(&self.g_full);
        sc.b[..self.nblocks * k * nrhs].fill(0.0);
        sc.n.fill(0);
        let mut zy = [[0.0; 5]; 2]; // z_u . q for q in (a, z_0, z_1, j_0, j_1)
        let mut aa = 0.0;
        for i in 0..self.t.len() {
            let tau = self.tau(i, latency_s, drift_ppm);
            let track = &self.tracks[self.rec[i]];
            let hit = track
                .at(tau, true)
                .filter(|x| x.3)
                .and_then(|(pos, slope, a, _)| track.wide_velocity(a).map(|z| (pos, slope, z)));
            sc.inset[i] = hit.is_some();
            let Some((pos, slope, z)) = hit else {
                self.downdate(&mut sc.g, i);
                continue;
            };
            let a = sub(self.m[i], pos);
            sc.a[i] = a;
            sc.jl[i] = slope;
            sc.zl[i] = z;
            let w = 1e-6 * (self.t[i] - self.t_ref);
            let mut q = [[0.0; 3]; 5];
            q[0] = a;
            q[1] = z;
            if p == 2 {
                q[2] = scale(z, w);
                q[3] = slope;
                q[4] = scale(slope, w);
            } else {
                q[2] = slope;
            }
            for (u, zu) in q[1..=p].iter().enumerate() {
                for (c, qc) in q[..nq].iter().enumerate() {
                    zy[u][c] += dot(*zu, *qc);
                }
            }
            aa += dot(a, a);
            let bl = self.block[i];
            sc.n[bl] += 1;
            let xi = &self.x[i * k..(i + 1) * k];
            let bb = &mut sc.b[bl * k * nrhs..(bl + 1) * k * nrhs];
            for (j, xj) in xi.iter().enumerate() {
                let row = &mut bb[j * nrhs..(j + 1) * nrhs];
                for (c, qc) in q[..nq].iter().enumerate() {
                    row[c * 3] += xj * qc[0];
                    row[c * 3 + 1] += xj * qc[1];
                    row[c * 3 + 2] += xj * qc[2];
                }
            }
        }
        let mut blocks_used = 0usize;
        let mut g = [0.0; 2];
        let mut mm = [[0.0; 2]; 2];
        let mut qq = [[0.0; 2]; 2];
        for u in 0..p {
            g[u] = zy[u][0];
            for v in 0..p {
                qq[u][v] = zy[u][1 + v];
                mm[u][v] = zy[u][1 + p + v];
            }
        }
        let mut rr = aa;
        for bl in 0..self.nblocks {
            sc.used[bl] = sc.n[bl] >= 2 * k && self.factor(sc, bl);
            if !sc.used[bl] {
                continue;
            }
            blocks_used += 1;
            let off = bl * k * nrhs;
            let boff = bl * k * 9;
            for j in 0..k {
                sc.beta_all[boff + j * nsol..boff + (j + 1) * nsol]
                    .copy_from_slice(&sc.b[off + j * nrhs..off + j * nrhs + nsol]);
            }
            chol_solve(&sc.fac, k, &mut sc.beta_all[boff..boff + k * nsol], nsol);
            let bz = &sc.beta_all[boff..boff + k * nsol];
            let bb = &sc.b[off..off + k * nrhs];
            // contract G^-1 X^T y with X^T y'
            let contract = |sol: usize, col: usize| -> f64 {
                (0..k)
                    .map(|j| {
                        (0..3)
                            .map(|ax| bz[j * nsol + sol * 3 + ax] * bb[j * nrhs + col * 3 + ax])
                            .sum::<f64>()
                    })
                    .sum()
            };
            rr -= contract(0, 0);
            for u in 0..p {
                g[u] -= contract(1 + u, 0);
                for v in 0..p {
                    qq[u][v] -= contract(1 + u, 1 + v);
                    mm[u][v] -= contract(1 + u, 1 + p + v);
                }
            }
        }
        let n: usize = (0..self.nblocks).filter(|&b| sc.used[b]).map(|b| sc.n[b]).sum();
        // k basis functions per block for each of the three coordinates
        let dof = (3 * n) as f64 - (3 * k * blocks_used + p) as f64;
        if n < MIN_POINTS || dof < 1.0 {
            return None;
        }
        let inv = inverse(&mm, p)?;
        let mut step = [0.0; 2];
        for u in 0..p {
            for v in 0..p {
                step[u] -= inv[u][v] * g[v];
            }
        }
        if !stats {
            return Some((step, None));
        }
        // Per-point projected residuals and instruments for the
        // cluster-robust variance and the summaries.
        sc.gc.fill([0.0; 2]);
        sc.speed.clear();
        sc.offset.clear();
        for i in 0..self.t.len() {
            let bl = self.block[i];
            if !sc.inset[i] || !sc.used[bl] {
                continue;
            }
            let xi = &self.x[i * k..(i + 1) * k];
            let beta = &sc.beta_all[bl * k * 9..bl * k * 9 + k * nsol];
            let mut fit = [0.0; 9];
            for (j, xj) in xi.iter().enumerate() {
                for c in 0..nsol {
                    fit[c] += xj * beta[j * nsol + c];
                }
            }
            let w = 1e-6 * (self.t[i] - self.t_ref);
            let r = sub(sc.a[i], [fit[0], fit[1], fit[2]]);
            let z0 = sub(sc.zl[i], [fit[3], fit[4], fit[5]]);
            let z1 = if p == 2 {
                sub(scale(sc.zl[i], w), [fit[6], fit[7], fit[8]])
            } else {
                [0.0; 3]
            };
            let c = &mut sc.gc[self.cluster[i]];
            c[0] += dot(z0, r);
            c[1] += dot(z1, r);
            sc.speed.push(dot(sc.jl[i], sc.jl[i]).sqrt());
            sc.offset
                .push((fit[0] * fit[0] + fit[1] * fit[1] + fit[2] * fit[2]).sqrt());
        }
        let sigma2 = rr.max(0.0) / dof;
        let mut meat = [[0.0; 2]; 2];
        let used_clusters = sc.gc.iter().filter(|c| c[0] != 0.0).count();
        for c in &sc.gc {
            for u in 0..p {
                for v in 0..p {
                    meat[u][v] += c[u] * c[v];
                }
            }
        }
        let corr = if used_clusters > 1 {
            used_clusters as f64 / (used_clusters - 1) as f64
        } else {
            f64::INFINITY
        };
        let sand = |q: &[[f64; 2]; 2], f: f64| -> [f64; 2] {
            // diagonal of inv * q * inv^T
            std::array::from_fn(|u| {
                if u >= p {
                    return 0.0;
                }
                let mut s = 0.0;
                for a in 0..p {
                    for b in 0..p {
                        s += inv[u][a] * q[a][b] * inv[u][b];
                    }
                }
                s * f
            })
        };
        let fit = Fit {
            latency_s,
            drift_ppm,
            var_naive: sand(&qq, sigma2),
            var_sandwich: sand(&meat, corr),
            sigma2_mm2: sigma2,
            points: n,
            speed_mm_s: median(&mut sc.speed),
            offset_p90_mm: quantile(&mut sc.offset, 0.9),
        };
        Some((step, Some(fit)))
    }

    /// Newton iterations of the estimating equations from `latency_s`.
    fn refine(&self, latency_s: f64, drift: bool, sc: &mut Scratch) -> Option<Fit> {
        let p = if drift { 2 } else { 1 };
        let (mut lat, mut dr) = (latency_s, 0.0);
        // The usable set changes as samples cross gap edges, which can make
        // plain Newton cycle by a few tens of microseconds: halve the step
        // whenever it reverses.
        let mut damp = 1.0;
        let mut prev = 0.0;
        for _ in 0..MAX_NEWTON_STEPS {
            let (step, _) = self.iv_pass(lat, dr, p, false, sc)?;
            if step[0] * prev < 0.0 {
                damp *= 0.5;
            }
            prev = step[0];
            let sl = (damp * step[0]).clamp(-GRID_STEP_S, GRID_STEP_S);
            let sd = (damp * step[1]).clamp(-500.0, 500.0);
            lat += sl;
            dr += sd;
            if sl.abs() < 1e-6 && sd.abs() < 0.2 {
                break;
            }
        }
        self.iv_pass(lat, dr, p, true, sc).and_then(|(_, f)| f)
    }
}

fn inverse(m: &[[f64; 2]; 2], p: usize) -> Option<[[f64; 2]; 2]> {
    if p == 1 {
        return (m[0][0].abs() > 0.0 && m[0][0].is_finite()).then(|| [[1.0 / m[0][0], 0.0], [0.0, 0.0]]);
    }
    let det = m[0][0] * m[1][1] - m[0][1] * m[1][0];
    if det.abs() <= 0.0 || !det.is_finite() {
        return None;
    }
    Some([[m[1][1] / det, -m[0][1] / det], [-m[1][0] / det, m[0][0] / det]])
}

/// What the search found, before it becomes a report.
struct Outcome {
    fit: Fit,
    drift_estimated: bool,
    ambiguous: Option<f64>,
    t_ref: f64,
    notes: Vec<String>,
}

fn median_track_speed(problem: &Problem) -> f64 {
    let mut v = vec![];
    for tr in &problem.tracks {
        tr.speeds(&mut v);
    }
    median(&mut v)
}

/// The profile cost at every lag of `lags`, in order. The evaluations are
/// independent, so they are split over up to two threads (the fit runs off
/// the UI thread; the machines here have two cores); the result does not
/// depend on the split.
fn grid_costs(problem: &Problem, lags: &[f64]) -> Vec<(f64, GridEval)> {
    let eval = |part: &[f64]| -> Vec<(f64, GridEval)> {
        let mut sc = problem.scratch();
        part.iter()
            .map(|&l| (l, problem.grid_eval(l, 0.0, &mut sc)))
            .collect()
    };
    let threads = std::thread::available_parallelism().map_or(1, |n| n.get().min(2));
    if threads < 2 || lags.len() < 8 {
        return eval(lags);
    }
    let (first, second) = lags.split_at(lags.len() / 2);
    std::thread::scope(|scope| {
        let other = scope.spawn(|| eval(second));
        let mut out = eval(first);
        // the evaluation does not panic on data; a panic there is a bug
        match other.join() {
            Ok(rest) => out.extend(rest),
            Err(panic) => std::panic::resume_unwind(panic),
        }
        out
    })
}

/// Grid search of the profile cost, then Newton refinement, drift, and the
/// ambiguity check shared by both estimators.
fn search(problem: &Problem, options: &LatencyOptions) -> Result<Outcome, TemporalError> {
    search_with(problem, problem, GRID_STEP_S, options)
}

/// As [`search`], with the coarse grid run on a cheaper `grid_problem`
/// (same points, simpler distortion model) at `grid_step_s`.
fn search_with(
    problem: &Problem,
    grid_problem: &Problem,
    grid_step_s: f64,
    options: &LatencyOptions,
) -> Result<Outcome, TemporalError> {
    let mut notes = vec![];
    let speed = median_track_speed(problem);
    if speed.is_nan() || speed < MIN_SPEED_MM_S {
        return Err(TemporalError::TooLittleMotion(format!(
            "median tool speed {speed:.1} mm/s (need >= {MIN_SPEED_MM_S} mm/s)"
        )));
    }
    let max_s = (options.max_abs_latency_ms.abs() * 1e-3).max(grid_step_s);
    let steps = (max_s / grid_step_s).ceil() as i64;
    let lags: Vec<f64> = (-steps..=steps).map(|j| j as f64 * grid_step_s).collect();
    let grid = grid_costs(grid_problem, &lags);
    let mut sc = problem.scratch();
    let plausible =
        |e: &Option<(f64, usize, f64)>| e.is_some_and(|(_, n, gain)| n >= MIN_POINTS && gain < MAX_GAIN);
    let best = grid
        .iter()
        .enumerate()
        .filter(|(_, (_, e))| plausible(e))
        .min_by(|a, b| {
            a.1.1
                .map(|e| e.0)
                .unwrap_or(f64::INFINITY)
                .total_cmp(&b.1.1.map(|e| e.0).unwrap_or(f64::INFINITY))
        })
        .map(|(i, _)| i)
        .ok_or_else(|| {
            TemporalError::TooLittleMotion("no lag in the search range gives a plausible fit".into())
        })?;
    let no_fit = || TemporalError::TooLittleMotion("the lag refinement found too few usable samples".into());
    let mut fit = problem.refine(grid[best].0, false, &mut sc).ok_or_else(no_fit)?;
    let mut drift_estimated = false;
    if options.estimate_drift {
        if problem.duration_s >= MIN_DRIFT_DURATION_S {
            match problem.refine(fit.latency_s, true, &mut sc) {
                Some(f2) if f2.drift_sigma_ppm() <= DRIFT_MAX_SIGMA_PPM => {
                    fit = f2;
                    drift_estimated = true;
                }
                Some(f2) => notes.push(format!(
                    "clock drift not identifiable (sigma {:.0} ppm): assumed 0",
                    f2.drift_sigma_ppm()
                )),
                None => notes.push("clock drift could not be fitted: assumed 0".into()),
            }
        } else {
            notes.push(format!(
                "recording of {:.1} s is too short to estimate clock drift (>= {MIN_DRIFT_DURATION_S} s): assumed 0",
                problem.duration_s
            ));
        }
    }
    // Another basin nearly as good as the best one means periodic motion
    // that does not tell the lag apart from its aliases.
    let sigma_s = fit.sigma_s();
    let kappa = (fit.var_sandwich[0] / fit.var_naive[0]).max(1.0);
    let (c_best, n_best) = grid[best].1.map(|e| (e.0, e.1)).unwrap_or((0.0, 0));
    let mut ambiguous = None;
    for i in 1..grid.len().saturating_sub(1) {
        let (l, Some((c, _, _))) = grid[i] else { continue };
        if !plausible(&grid[i].1) || (l - fit.latency_s).abs() <= (4.0 * sigma_s).max(0.02) {
            continue;
        }
        let lower = |j: usize| grid[j].1.map_or(f64::INFINITY, |e| e.0);
        if c > lower(i - 1) || c > lower(i + 1) {
            continue;
        }
        let chi2 = (c - c_best) * (3 * n_best) as f64 / (fit.sigma2_mm2 * kappa);
        if chi2 < AMBIGUITY_CHI2 {
            ambiguous = Some(l);
            notes.push(format!(
                "ambiguous: a lag of {:.0} ms fits almost as well (periodic motion?); vary the strokes",
                l * 1e3
            ));
            break;
        }
    }
    Ok(Outcome {
        fit,
        drift_estimated,
        ambiguous,
        t_ref: problem.t_ref,
        notes,
    })
}

fn report(method: LatencyMethod, o: Outcome, extra_sigma_s: f64) -> LatencyReport {
    let f = o.fit;
    let sigma_ms = (f.sigma_s().powi(2) + extra_sigma_s.powi(2)).sqrt() * 1e3;
    let identifiable = sigma_ms <= IDENTIFIABLE_SIGMA_MS && o.ambiguous.is_none();
    let implied = f.speed_mm_s * sigma_ms * 1e-3;
    let mut notes = o.notes;
    if !identifiable {
        notes.push(format!(
            "lag not identifiable at {:.0} mm/s (sigma {:.1} ms); it matters little at this speed: \
             a lag error of sigma moves points by only {:.2} mm (error = speed x lag error)",
            f.speed_mm_s, sigma_ms, implied
        ));
    } else if implied < f.sigma2_mm2.sqrt() {
        notes.push(format!(
            "lag uncertainty of {sigma_ms:.2} ms implies {implied:.2} mm at {:.0} mm/s, below the EM noise",
            f.speed_mm_s
        ));
    }
    LatencyReport {
        method,
        latency_ms: f.latency_s * 1e3,
        sigma_ms,
        drift_ppm: if o.drift_estimated { f.drift_ppm } else { 0.0 },
        drift_sigma_ppm: if o.drift_estimated {
            f.drift_sigma_ppm()
        } else {
            0.0
        },
        t_ref_s: o.t_ref,
        identifiable,
        speed_mm_s: f.speed_mm_s,
        implied_position_error_mm: implied,
        points: f.points,
        notes,
    }
}

/// Latency from a dedicated recording: metal-free (eqs. 7-11) or in-place
/// quick strokes inside the distorted volume. Copes with distortion being
/// present (smooth distortion is modelled locally), so the caller need not
/// say which kind it is; `method` in the report says what it looked like.
///
/// The optical stream (never the noisier magnetic one) is interpolated,
/// cubically, at the magnetic timestamps shifted by the lag, never across
/// gaps. The displacement between the two (the distortion, zero in a
/// metal-free place, plus errors of the fixed transforms) is modelled
/// either per one-second window as an offset plus a linear term in the
/// measured position, or, when it fits as well, by one degree-3 polynomial
/// over the recording; the lag (and drift) are shared. The lag is found on
/// a 5 ms grid of the profile cost (rejecting lags whose distortion model
/// would have to mirror the motion, the alias of periodic strokes), then
/// refined by Newton steps on instrumented estimating equations; sigma is
/// the larger of the curvature-based and the cluster-robust estimate.
pub fn estimate_dedicated(
    recording: &Recording,
    setup: &Setup,
    options: &LatencyOptions,
) -> Result<LatencyReport, TemporalError> {
    let max_s = options.max_abs_latency_ms.abs() * 1e-3;
    // Local windows cope with anything smooth but throw away the lag signal
    // of slow components; one low-degree polynomial keeps it when it fits
    // as well (residual variance within 15% of the windows').
    let windowed = Problem::new(&[recording], setup, Design::Windowed, max_s)?;
    let ow = search(&windowed, options)?;
    let poly = Problem::new(&[recording], setup, Design::Polynomial(DEDICATED_DEGREE), max_s)
        .and_then(|p| search(&p, options));
    let mut o = match poly {
        Ok(op) if op.fit.sigma2_mm2 <= ADEQUATE_VARIANCE_RATIO * ow.fit.sigma2_mm2 => {
            let mut op = op;
            op.notes.push(format!(
                "distortion modelled by one degree-{DEDICATED_DEGREE} polynomial (fits as well as 1 s local models)"
            ));
            op
        }
        _ => {
            let mut ow = ow;
            ow.notes
                .push("distortion modelled per 1 s window (offset + linear term)".into());
            ow
        }
    };
    let off = o.fit.offset_p90_mm;
    let method = if off >= IN_PLACE_OFFSET_MM {
        o.notes.push(format!(
            "distortion present (90% of local offsets up to {off:.1} mm): in-place recording"
        ));
        LatencyMethod::InPlace
    } else {
        o.notes.push(format!(
            "no distortion to speak of (90% of local offsets below {off:.1} mm): metal-free recording"
        ));
        LatencyMethod::MetalFree
    };
    Ok(report(method, o, 0.0))
}

/// Latency from the calibration sweep(s) themselves, jointly with the
/// distortion. Reports `identifiable = false` with an honest sigma when the
/// sweep is too slow for the lag to matter or be seen.
///
/// The distortion is a polynomial of degree 4 in the measured position over
/// all sweeps (one field, one transmitter frame); the lag is shared. Sigma
/// is cluster-robust over 2 s blocks and includes how much the lag moves
/// when the distortion model changes (degree 4 against degree 3), since
/// the field is not a polynomial.
pub fn estimate_from_sweeps(
    sweeps: &[&Recording],
    setup: &Setup,
    options: &LatencyOptions,
) -> Result<LatencyReport, TemporalError> {
    if sweeps.is_empty() {
        return Err(TemporalError::TooLittleMotion("no sweep given".into()));
    }
    let max_s = options.max_abs_latency_ms.abs() * 1e-3;
    let problem = Problem::new(sweeps, setup, Design::Polynomial(SWEEP_DEGREE), max_s)?;
    // Slow sweeps make a broad cost valley: a 20 ms grid on a degree-2
    // model finds it; the Newton steps then use the full model.
    let coarse = match problem.reduced(2) {
        Some(p) => p,
        None => Problem::new(sweeps, setup, Design::Polynomial(2), max_s)?,
    };
    let mut o = search_with(&problem, &coarse, 4.0 * GRID_STEP_S, options)?;
    // Model dependence: the same refinement with one degree more.
    let mut extra = 0.0;
    o.fit.var_naive[0] *= SWEEP_COVERAGE_FACTOR.powi(2);
    o.fit.var_sandwich[0] *= SWEEP_COVERAGE_FACTOR.powi(2);
    let lower = problem
        .reduced(SWEEP_DEGREE - 1)
        .ok_or(())
        .or_else(|_| Problem::new(sweeps, setup, Design::Polynomial(SWEEP_DEGREE - 1), max_s));
    if let Ok(p4) = lower {
        let mut sc = p4.scratch();
        if let Some(f4) = p4.refine(o.fit.latency_s, o.drift_estimated, &mut sc) {
            extra = f4.latency_s - o.fit.latency_s;
        }
    }
    o.notes.push(format!(
        "lag from the sweep jointly with a degree-{SWEEP_DEGREE} distortion polynomial \
         ({:.2} ms away at degree {})",
        extra * 1e3,
        SWEEP_DEGREE - 1
    ));
    Ok(report(LatencyMethod::FromSweep, o, extra))
}
