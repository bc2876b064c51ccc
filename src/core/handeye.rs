//! The rig step: the two fixed transforms of the set-up estimated from a
//! short recording in which the operator turns the rod about several axes
//! near the transmitter (`docs/METHOD.md` section 8, "The rig step").
//!
//! For each EM sample `i` the receiver's pose in the generator marker's
//! frame is reached two ways: through the EM tracker,
//! `transmitter_in_generator_marker * receiver_in_transmitter_i`, and
//! through the camera, `stylus_in_generator_marker_i * receiver_in_stylus_marker`
//! (`stylus_in_generator_marker = generator_marker_in_camera^-1 * stylus_marker_in_camera`).
//! So `X B_i = A_i Y` with `A_i` the stylus marker in the generator marker
//! (optical), `B_i` the receiver in the transmitter (EM), `X =`
//! [`Setup::transmitter_in_generator_marker`] and `Y =`
//! [`Setup::receiver_in_stylus_marker`]: the robot-world / hand-eye problem.
//!
//! Steps:
//! 1. **Pairs**: the optical `A` at the EM sample's instant, interpolated
//!    cubically (translation by Lagrange through four frames, rotation by
//!    Lagrange on the rotation vectors relative to the bracket's first
//!    frame), never across a gap ([`MarkerTrack`]).
//! 2. **Latency** (unless given): the lag that minimises the closed-form
//!    rotation residual, on a 5 ms grid and then by golden section.
//! 3. **Closed form** (after Shah 2013, the Kronecker form): `R_X R_B = R_A R_Y`
//!    is `vec(R_X) = (R_B (x) R_A) vec(R_Y)`; with `S = sum_i R_Bi (x) R_Ai`
//!    the least-squares rotations are the top singular pair of `S`
//!    (`vec(R_X)` the left, `vec(R_Y)` the right singular vector), each
//!    projected onto a rotation; then `R_A t_Y - t_X = R_X t_B - t_A` is
//!    linear least squares in the two translations.
//! 4. **Refinement**: Gauss-Newton on both poses (and the lag, when it was
//!    estimated) minimising the rotation (rad) and translation (mm)
//!    residuals, each scaled by its own robust sigma, with Huber weights
//!    (iteratively reweighted).
//! 5. **Report**: residuals, the spread of the rod's rotations about each
//!    transmitter axis ([`RotationSpread`], also the live guidance), the
//!    rotation design's conditioning, the standard errors of both
//!    transforms, and a warning when the rotations are too poor to pin them.

use crate::core::clock::ClockCorrection;
use crate::core::hybrid::Setup;
use crate::core::pose::{Pose, interpolate};
use crate::core::robust::median;
use crate::core::sample::{Recording, Stream, Tool};
use nalgebra::{Matrix3, Rotation3, SMatrix, SVector, Translation3, UnitQuaternion, Vector3};
use serde::{Deserialize, Serialize};

/// The transmitter axes, as named in reports and on screen.
pub const AXES: [&str; 3] = ["x", "y", "z"];
/// Spread of the rod's rotations about an axis (RMS, deg, with the other
/// two axes accounted for) that counts as enough: the live gauge is full.
pub const GOOD_SPREAD_DEG: f64 = 12.0;
/// Below this spread about any direction (deg) the rotations do not pin
/// the transforms: the estimate is flagged poor.
pub const MIN_SPREAD_DEG: f64 = 5.0;
/// Standard errors beyond which the estimate is flagged poor, whatever
/// the spread: translation (mm) and rotation (deg) of either transform.
pub const MAX_SIGMA_MM: f64 = 0.3;
pub const MAX_SIGMA_DEG: f64 = 0.1;
/// Fewest pairs the estimate is attempted with.
pub const MIN_PAIRS: usize = 50;
/// Recommended length of the rig recording (s).
pub const RIG_TARGET_S: f64 = 20.0;
/// Residuals above these (RMS) suggest distortion or a wrong tool (mm, deg).
const LARGE_RESIDUAL_MM: f64 = 4.0;
const LARGE_RESIDUAL_DEG: f64 = 1.0;
/// Huber threshold on a residual's norm, in units of its robust sigma.
const HUBER_K: f64 = 3.0;
/// Median of the norm of a 3-D standard normal vector (sqrt of chi2_3's median).
const CHI3_MEDIAN_NORM: f64 = 1.5382;
/// Clusters of the robust covariance (s).
const CLUSTER_S: f64 = 1.0;
/// Grid step of the latency search (s).
const LAG_GRID_STEP_S: f64 = 0.005;

/// Options of [`estimate_rig`].
#[derive(Debug, Clone, PartialEq)]
pub struct RigOptions {
    /// The clock mapping between the trackers; `None` estimates the
    /// latency from the turns themselves.
    pub clock: Option<ClockCorrection>,
    /// Search range of the latency, both signs (ms).
    pub max_abs_latency_ms: f64,
    /// Widest bracket of optical frames interpolated across (s).
    pub max_bracket_s: f64,
}

impl Default for RigOptions {
    fn default() -> Self {
        Self {
            clock: None,
            max_abs_latency_ms: 200.0,
            max_bracket_s: crate::core::hybrid::HybridOptions::default().max_bracket_s,
        }
    }
}

/// Why no estimate could be made.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum HandEyeError {
    #[error("the recording has no {0} samples")]
    MissingTool(&'static str),
    #[error("only {0} EM samples have optical data around them (at least {MIN_PAIRS} needed)")]
    TooFewPairs(usize),
    #[error("the rotations give no solution (the rod was not turned)")]
    Degenerate,
}

/// One datum of the rig step: both poses at one EM sample's instant.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RigPair {
    /// Magnetic host timestamp (s).
    pub t_s: f64,
    /// `A_i`: the stylus marker in the generator marker (optical, interpolated).
    pub stylus_in_generator_marker: Pose,
    /// `B_i`: the receiver in the transmitter (EM, as measured).
    pub receiver_in_transmitter: Pose,
}

/// What the rig step found and how far to trust it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RigReport {
    /// Pairs used (EM samples with optical data around them).
    pub pairs: usize,
    /// Pairs the robust weights turned down (weight below 1/2).
    pub downweighted: usize,
    /// Time the pairs span (s).
    pub duration_s: f64,
    /// Latency used to pair the samples (ms).
    pub latency_ms: f64,
    /// Its standard error (0 when given).
    pub latency_sigma_ms: f64,
    /// True when the latency was estimated from this recording.
    pub latency_estimated: bool,
    /// RMS of the translation residual `|X B_i - A_i Y|` (mm).
    pub residual_rms_mm: f64,
    /// RMS of the rotation residual (deg).
    pub residual_rms_deg: f64,
    /// Spread (RMS, deg) of the rod's rotations about the transmitter's
    /// x, y and z axes, each with the other two accounted for.
    pub axis_spread_deg: [f64; 3],
    /// Spread along the principal directions of the rotations, largest first (deg).
    pub principal_spread_deg: [f64; 3],
    /// The direction turned about least (transmitter frame, unit vector).
    pub weakest_axis: [f64; 3],
    /// Transmitter axes whose spread is below [`GOOD_SPREAD_DEG`].
    pub missing_axes: Vec<String>,
    /// Second-smallest singular value of the closed-form rotation design
    /// per unit weight (0: a second rotation solution exists, as with
    /// turns about one axis only; up to 1).
    pub rotation_design_sv: f64,
    /// Standard errors of the transmitter in the generator marker.
    pub transmitter_sigma_mm: f64,
    pub transmitter_sigma_deg: f64,
    /// Standard errors of the receiver in the stylus marker.
    pub receiver_sigma_mm: f64,
    pub receiver_sigma_deg: f64,
    /// The rotations are too poor to pin the transforms: do not use them.
    pub poor: bool,
    /// Plain-language warnings (poor rotations, large residuals, ...).
    pub warnings: Vec<String>,
}

/// The transforms and their report.
#[derive(Debug, Clone, PartialEq)]
pub struct RigEstimate {
    pub setup: Setup,
    pub report: RigReport,
}

/// The spread of a set of rod rotations about the transmitter axes: the
/// covariance of their rotation vectors relative to the first one
/// (`log(R_i R_0^T)`, transmitter frame). Accumulates one rotation at a
/// time, so the wizard can show it live.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct RotationSpread {
    reference: Option<UnitQuaternion<f64>>,
    n: usize,
    sum: Vector3<f64>,
    sum_outer: Matrix3<f64>,
}

impl RotationSpread {
    /// Add one rotation of the receiver in the transmitter.
    pub fn push(&mut self, receiver_in_transmitter: &UnitQuaternion<f64>) {
        let q = *receiver_in_transmitter;
        if !q.coords.iter().all(|v| v.is_finite()) {
            return;
        }
        let r0 = *self.reference.get_or_insert(q);
        let w = (q * r0.inverse()).scaled_axis();
        self.n += 1;
        self.sum += w;
        self.sum_outer += w * w.transpose();
    }

    /// Rotations added so far.
    pub fn len(&self) -> usize {
        self.n
    }

    pub fn is_empty(&self) -> bool {
        self.n == 0
    }

    /// Covariance of the rotation vectors (rad^2).
    pub fn covariance(&self) -> Matrix3<f64> {
        if self.n < 2 {
            return Matrix3::zeros();
        }
        let n = self.n as f64;
        let mean = self.sum / n;
        let c = self.sum_outer / n - mean * mean.transpose();
        (c + c.transpose()) * 0.5
    }

    /// Spread about each transmitter axis with the other two accounted
    /// for (RMS, deg): `1 / sqrt((C^-1)_kk)`. Turns about a diagonal only
    /// leave every axis short, as they leave the transforms unpinned.
    pub fn axis_spread_deg(&self) -> [f64; 3] {
        // a floor of (0.05 deg)^2 keeps the inverse finite for a still rod
        let floor = 0.05f64.to_radians().powi(2);
        let c = self.covariance() + Matrix3::identity() * floor;
        match c.try_inverse() {
            Some(inv) => [0, 1, 2].map(|k| (1.0 / inv[(k, k)].max(1e-30)).sqrt().to_degrees()),
            None => [0.0; 3],
        }
    }

    /// Spreads along the principal directions, largest first (deg), with
    /// those directions (unit vectors, transmitter frame).
    pub fn principal(&self) -> ([f64; 3], [Vector3<f64>; 3]) {
        let eig = self.covariance().symmetric_eigen();
        let mut idx = [0usize, 1, 2];
        idx.sort_by(|&a, &b| eig.eigenvalues[b].total_cmp(&eig.eigenvalues[a]));
        (
            idx.map(|k| eig.eigenvalues[k].max(0.0).sqrt().to_degrees()),
            idx.map(|k| eig.eigenvectors.column(k).into_owned()),
        )
    }

    /// Fraction of [`GOOD_SPREAD_DEG`] reached about each axis (0..1), for gauges.
    pub fn gauges(&self) -> [f64; 3] {
        self.axis_spread_deg()
            .map(|s| (s / GOOD_SPREAD_DEG).clamp(0.0, 1.0))
    }

    /// Names of the axes still short of [`GOOD_SPREAD_DEG`].
    pub fn missing_axes(&self) -> Vec<String> {
        self.axis_spread_deg()
            .iter()
            .zip(AXES)
            .filter(|(s, _)| **s < GOOD_SPREAD_DEG)
            .map(|(_, a)| a.to_string())
            .collect()
    }

    /// Plain words for the operator: which axes to turn about next.
    pub fn guidance(&self) -> String {
        let missing = self.missing_axes();
        if self.n < 2 {
            "Turn the rod about the transmitter's x, y and z axes in turn".into()
        } else if missing.is_empty() {
            "All three axes turned".into()
        } else {
            format!("Turn more about the transmitter's {}", axes_words(missing))
        }
    }
}

/// The optical pose of the stylus marker in the generator marker along a
/// recording, for interpolation at EM instants.
#[derive(Debug, Clone)]
pub struct MarkerTrack {
    t_s: Vec<f64>,
    poses: Vec<Pose>,
    usable: Vec<bool>,
    /// Widest frame gap interpolated across (s): 1.6 optical periods.
    max_gap_s: f64,
}

impl MarkerTrack {
    /// From a recording's optical streams; the generator marker is
    /// interpolated at the stylus frames (usually the same frames).
    pub fn new(recording: &Recording, max_bracket_s: f64) -> Result<Self, HandEyeError> {
        let generator = recording.stream(Tool::Generator);
        let stylus = recording.stream(Tool::Stylus);
        if generator.is_empty() {
            return Err(HandEyeError::MissingTool("optical generator"));
        }
        if stylus.is_empty() {
            return Err(HandEyeError::MissingTool("optical stylus"));
        }
        let mut steps: Vec<f64> = stylus
            .t_s
            .windows(2)
            .map(|w| w[1] - w[0])
            .filter(|d| *d > 0.0 && d.is_finite())
            .collect();
        let max_gap_s = if steps.is_empty() {
            max_bracket_s
        } else {
            (1.6 * median(&mut steps)).min(max_bracket_s)
        };
        let n = stylus.len();
        let mut track = Self {
            t_s: Vec::with_capacity(n),
            poses: Vec::with_capacity(n),
            usable: Vec::with_capacity(n),
            max_gap_s,
        };
        for k in 0..n {
            let t = stylus.t_s[k];
            let a = (stylus.valid[k] && t.is_finite())
                .then(|| generator.at(t, max_bracket_s))
                .flatten()
                .map(|g| g.inverse() * stylus.poses[k])
                .filter(finite_pose);
            track.t_s.push(if t.is_finite() { t } else { f64::NEG_INFINITY });
            track.usable.push(a.is_some());
            track.poses.push(a.unwrap_or_else(Pose::identity));
        }
        Ok(track)
    }

    fn segment_usable(&self, a: usize) -> bool {
        let h = self.t_s[a + 1] - self.t_s[a];
        self.usable[a] && self.usable[a + 1] && h > 0.0 && h <= self.max_gap_s
    }

    /// The pose at optical time `tau_s`: cubic where the four frames
    /// around are usable, linear (slerp) where only the bracket is, None
    /// in gaps and outside the track.
    pub fn at(&self, tau_s: f64) -> Option<Pose> {
        let j = self.t_s.partition_point(|&t| t <= tau_s);
        if j == 0 || j >= self.t_s.len() {
            return None;
        }
        let a = j - 1;
        if !self.segment_usable(a) {
            return None;
        }
        if a >= 1 && a + 2 < self.t_s.len() && self.segment_usable(a - 1) && self.segment_usable(a + 1) {
            return Some(self.cubic(a, tau_s));
        }
        let alpha = (tau_s - self.t_s[a]) / (self.t_s[j] - self.t_s[a]);
        Some(interpolate(&self.poses[a], &self.poses[j], alpha))
    }

    fn cubic(&self, a: usize, tau_s: f64) -> Pose {
        let ts = [self.t_s[a - 1], self.t_s[a], self.t_s[a + 1], self.t_s[a + 2]];
        let ra = self.poses[a].rotation;
        let ra_inv = ra.inverse();
        let mut t = Vector3::zeros();
        let mut r = Vector3::zeros();
        for (i, ti) in ts.iter().enumerate() {
            let w: f64 = ts
                .iter()
                .enumerate()
                .filter(|(m, _)| *m != i)
                .map(|(_, tm)| (tau_s - tm) / (ti - tm))
                .product();
            let p = &self.poses[a - 1 + i];
            t += p.translation.vector * w;
            r += (ra_inv * p.rotation).scaled_axis() * w;
        }
        Pose::from_parts(Translation3::from(t), ra * UnitQuaternion::from_scaled_axis(r))
    }
}

fn finite_pose(p: &Pose) -> bool {
    p.translation.vector.iter().all(|v| v.is_finite()) && p.rotation.coords.iter().all(|v| v.is_finite())
}

/// The valid EM samples of a recording, sorted.
fn magnetic_stream(recording: &Recording) -> Result<Stream, HandEyeError> {
    let m = recording.stream(Tool::Receiver);
    if !m.valid.iter().any(|v| *v) {
        return Err(HandEyeError::MissingTool("valid magnetic receiver"));
    }
    Ok(m)
}

/// Pairs at a given clock mapping: each valid EM sample with the optical
/// pose at its instant.
pub fn rig_pairs(track: &MarkerTrack, magnetic: &Stream, clock: &ClockCorrection) -> Vec<RigPair> {
    (0..magnetic.len())
        .filter(|&i| magnetic.valid[i] && finite_pose(&magnetic.poses[i]))
        .filter_map(|i| {
            let t = magnetic.t_s[i];
            track.at(clock.magnetic_to_optical_s(t)).map(|a| RigPair {
                t_s: t,
                stylus_in_generator_marker: a,
                receiver_in_transmitter: magnetic.poses[i],
            })
        })
        .collect()
}

/// The rotation nearest to `m` (polar decomposition).
fn nearest_rotation(m: &Matrix3<f64>) -> Option<Rotation3<f64>> {
    let svd = m.svd(true, true);
    let (u, v_t) = (svd.u?, svd.v_t?);
    let mut d = Matrix3::identity();
    if (u * v_t).determinant() < 0.0 {
        d[(2, 2)] = -1.0;
    }
    Some(Rotation3::from_matrix_unchecked(u * d * v_t))
}

/// Closed-form rotations from the Kronecker form: `(R_X, R_Y, cost, sv2)`
/// with `cost = 1 - sigma_1 / W` (0 for exact data) and `sv2` the
/// second-smallest singular value of the design per unit weight.
fn closed_form_rotations(
    pairs: &[RigPair],
    weights: Option<&[f64]>,
) -> Option<(Rotation3<f64>, Rotation3<f64>, f64, f64)> {
    let mut s = SMatrix::<f64, 9, 9>::zeros();
    let mut total = 0.0;
    for (i, p) in pairs.iter().enumerate() {
        let w = weights.map_or(1.0, |w| w[i]);
        if w <= 0.0 {
            continue;
        }
        let ra = p
            .stylus_in_generator_marker
            .rotation
            .to_rotation_matrix()
            .into_inner();
        let rb = p
            .receiver_in_transmitter
            .rotation
            .to_rotation_matrix()
            .into_inner();
        s += rb.kronecker(&ra) * w;
        total += w;
    }
    if total <= 0.0 {
        return None;
    }
    let svd = s.svd(true, true);
    let (u, v_t) = (svd.u?, svd.v_t?);
    let mut order: Vec<usize> = (0..9).collect();
    order.sort_by(|&a, &b| svd.singular_values[b].total_cmp(&svd.singular_values[a]));
    let (k1, k2) = (order[0], order[1]);
    // vec is column-major: vec(M)[3 j + i] = M[(i, j)]
    let unvec = |v: &[f64]| Matrix3::from_fn(|i, j| v[3 * j + i]);
    let ux: Vec<f64> = u.column(k1).iter().copied().collect();
    let vy: Vec<f64> = v_t.row(k1).iter().copied().collect();
    let (mut mx, mut my) = (unvec(&ux), unvec(&vy));
    if mx.determinant() < 0.0 {
        mx = -mx;
        my = -my;
    }
    let rx = nearest_rotation(&mx)?;
    let ry = nearest_rotation(&my)?;
    // the design's eigenvalues per unit weight are 1 -+ sigma_k / W
    let scale = total;
    let cost = 1.0 - svd.singular_values[k1] / scale;
    let sv2 = (1.0 - svd.singular_values[k2] / scale).max(0.0).sqrt();
    Some((rx, ry, cost, sv2))
}

/// Translations by linear least squares given the rotations:
/// `R_A t_Y - t_X = R_X t_B - t_A`.
fn closed_form_translations(pairs: &[RigPair], rx: &Rotation3<f64>) -> Option<(Vector3<f64>, Vector3<f64>)> {
    let mut h = SMatrix::<f64, 6, 6>::zeros();
    let mut g = SVector::<f64, 6>::zeros();
    for p in pairs {
        let ra = p
            .stylus_in_generator_marker
            .rotation
            .to_rotation_matrix()
            .into_inner();
        let mut j = SMatrix::<f64, 3, 6>::zeros();
        j.fixed_view_mut::<3, 3>(0, 0).copy_from(&ra);
        j.fixed_view_mut::<3, 3>(0, 3).copy_from(&(-Matrix3::identity()));
        let rhs = rx * p.receiver_in_transmitter.translation.vector
            - p.stylus_in_generator_marker.translation.vector;
        h += j.transpose() * j;
        g += j.transpose() * rhs;
    }
    let sol = h.cholesky()?.solve(&g);
    Some((
        sol.fixed_rows::<3>(3).into_owned(),
        sol.fixed_rows::<3>(0).into_owned(),
    ))
}

fn skew(v: &Vector3<f64>) -> Matrix3<f64> {
    Matrix3::new(0.0, -v.z, v.y, v.z, 0.0, -v.x, -v.y, v.x, 0.0)
}

/// Residuals of one pair: translation (mm) and rotation vector (rad), both
/// in the generator marker's frame: `X B - A Y`.
fn residual(x: &Pose, y: &Pose, p: &RigPair) -> (Vector3<f64>, Vector3<f64>) {
    let via_em = x * p.receiver_in_transmitter;
    let via_optical = p.stylus_in_generator_marker * y;
    (
        via_em.translation.vector - via_optical.translation.vector,
        (via_em.rotation * via_optical.rotation.inverse()).scaled_axis(),
    )
}

/// Robust sigma of a set of 3-vector norms (per component).
fn robust_sigma(norms: &[f64]) -> f64 {
    let mut v = norms.to_vec();
    (median(&mut v) / CHI3_MEDIAN_NORM).max(1e-12)
}

fn huber(u: f64) -> f64 {
    if u <= HUBER_K { 1.0 } else { HUBER_K / u }
}

/// The optical pose's time derivative at `tau_s` (rotation: spatial
/// angular velocity, rad/s; translation: mm/s), by central differences of
/// the interpolant.
fn marker_velocity(track: &MarkerTrack, tau_s: f64) -> Option<(Vector3<f64>, Vector3<f64>)> {
    let h = 0.004;
    let (a, b) = (track.at(tau_s - h)?, track.at(tau_s + h)?);
    Some((
        (b.rotation * a.rotation.inverse()).scaled_axis() / (2.0 * h),
        (b.translation.vector - a.translation.vector) / (2.0 * h),
    ))
}

/// The state of the refinement.
struct Fit {
    x: Pose,
    y: Pose,
    latency_s: f64,
    pairs: Vec<RigPair>,
    sigma_t_mm: f64,
    sigma_r_rad: f64,
    weights_t: Vec<f64>,
    weights_r: Vec<f64>,
    /// Parameter covariance (13 x 13; the lag's row/column unused when fixed).
    covariance: Option<SMatrix<f64, 13, 13>>,
}

/// One Jacobian row block (6 x 13) of a pair: d(residual)/d(phi_x, dt_x,
/// phi_y, dt_y, lag), left perturbations `R <- exp(phi) R`, `t <- t + dt`.
fn jacobian(
    x: &Pose,
    y: &Pose,
    p: &RigPair,
    velocity: Option<(Vector3<f64>, Vector3<f64>)>,
) -> SMatrix<f64, 6, 13> {
    let mut j = SMatrix::<f64, 6, 13>::zeros();
    let ra = p
        .stylus_in_generator_marker
        .rotation
        .to_rotation_matrix()
        .into_inner();
    let xb_t = x.rotation * p.receiver_in_transmitter.translation.vector;
    // translation rows
    j.fixed_view_mut::<3, 3>(0, 0).copy_from(&(-skew(&xb_t)));
    j.fixed_view_mut::<3, 3>(0, 3).copy_from(&Matrix3::identity());
    j.fixed_view_mut::<3, 3>(0, 9).copy_from(&(-ra));
    // rotation rows
    j.fixed_view_mut::<3, 3>(3, 0).copy_from(&Matrix3::identity());
    j.fixed_view_mut::<3, 3>(3, 6).copy_from(&(-ra));
    if let Some((omega, v)) = velocity {
        // a larger lag reads the optical pose earlier: A(t - lag)
        let a_ty = ra * y.translation.vector;
        let dt = omega.cross(&a_ty) + v;
        j.fixed_view_mut::<3, 1>(0, 12).copy_from(&dt);
        j.fixed_view_mut::<3, 1>(3, 12).copy_from(&omega);
    }
    j
}

fn apply_step(fit: &mut Fit, d: &SVector<f64, 13>, with_lag: bool) {
    let rot = |v: Vector3<f64>| UnitQuaternion::from_scaled_axis(v);
    fit.x = Pose::from_parts(
        Translation3::from(fit.x.translation.vector + d.fixed_rows::<3>(3)),
        rot(d.fixed_rows::<3>(0).into_owned()) * fit.x.rotation,
    );
    fit.y = Pose::from_parts(
        Translation3::from(fit.y.translation.vector + d.fixed_rows::<3>(9)),
        rot(d.fixed_rows::<3>(6).into_owned()) * fit.y.rotation,
    );
    if with_lag {
        fit.latency_s += d[12];
    }
}

/// Refresh the robust scales and Huber weights at the current estimate.
fn reweight(fit: &mut Fit) {
    let (nt, nr): (Vec<f64>, Vec<f64>) = fit
        .pairs
        .iter()
        .map(|p| {
            let (rt, rr) = residual(&fit.x, &fit.y, p);
            (rt.norm(), rr.norm())
        })
        .unzip();
    fit.sigma_t_mm = robust_sigma(&nt);
    fit.sigma_r_rad = robust_sigma(&nr);
    fit.weights_t = nt.iter().map(|n| huber(n / fit.sigma_t_mm)).collect();
    fit.weights_r = nr.iter().map(|n| huber(n / fit.sigma_r_rad)).collect();
}

/// Normal equations at the current estimate: (H, g, per-cluster gradients).
fn normal_equations(
    fit: &Fit,
    track: &MarkerTrack,
    with_lag: bool,
) -> (SMatrix<f64, 13, 13>, SVector<f64, 13>, Vec<SVector<f64, 13>>) {
    let mut h = SMatrix::<f64, 13, 13>::zeros();
    let mut g = SVector::<f64, 13>::zeros();
    let mut clusters: Vec<SVector<f64, 13>> = Vec::new();
    let t0 = fit.pairs.first().map_or(0.0, |p| p.t_s);
    let clock = ClockCorrection::from_latency_s(fit.latency_s);
    for (i, p) in fit.pairs.iter().enumerate() {
        let velocity = if with_lag {
            marker_velocity(track, clock.magnetic_to_optical_s(p.t_s))
        } else {
            None
        };
        let j = jacobian(&fit.x, &fit.y, p, velocity);
        let (rt, rr) = residual(&fit.x, &fit.y, p);
        let wt = fit.weights_t[i] / (fit.sigma_t_mm * fit.sigma_t_mm);
        let wr = fit.weights_r[i] / (fit.sigma_r_rad * fit.sigma_r_rad);
        let mut r = SVector::<f64, 6>::zeros();
        r.fixed_rows_mut::<3>(0).copy_from(&(rt * wt));
        r.fixed_rows_mut::<3>(3).copy_from(&(rr * wr));
        let mut wj = j;
        for c in 0..13 {
            for k in 0..3 {
                wj[(k, c)] *= wt;
                wj[(k + 3, c)] *= wr;
            }
        }
        h += j.transpose() * wj;
        let gi = j.transpose() * r;
        g += gi;
        let c = (((p.t_s - t0) / CLUSTER_S).floor().max(0.0)) as usize;
        if clusters.len() <= c {
            clusters.resize(c + 1, SVector::zeros());
        }
        clusters[c] += gi;
    }
    (h, g, clusters)
}

/// Gauss-Newton with iteratively reweighted Huber weights.
fn refine(fit: &mut Fit, track: &MarkerTrack, magnetic: &Stream, with_lag: bool) {
    reweight(fit);
    for _ in 0..40 {
        if with_lag {
            fit.pairs = rig_pairs(track, magnetic, &ClockCorrection::from_latency_s(fit.latency_s));
            if fit.pairs.len() < MIN_PAIRS {
                return;
            }
            reweight(fit);
        }
        let (mut h, g, _) = normal_equations(fit, track, with_lag);
        if !with_lag {
            h[(12, 12)] = 1.0;
        }
        // a little damping keeps an unpinned direction where the closed form put it
        let damping = 1e-9 * h.trace() / 13.0;
        for k in 0..13 {
            h[(k, k)] += damping;
        }
        let Some(chol) = h.cholesky() else { return };
        let mut d = -chol.solve(&g);
        if !with_lag {
            d[12] = 0.0;
        }
        // keep a single step sane (no more than 10 deg, 50 mm, 20 ms)
        let limit = d
            .iter()
            .enumerate()
            .map(|(k, v)| {
                let cap = match k {
                    0..=2 | 6..=8 => 0.17,
                    12 => 0.02,
                    _ => 50.0,
                };
                v.abs() / cap
            })
            .fold(0.0, f64::max);
        if limit > 1.0 {
            d /= limit;
        }
        apply_step(fit, &d, with_lag);
        if !with_lag {
            reweight(fit);
        }
        let small = d.fixed_rows::<3>(0).norm() < 1e-9
            && d.fixed_rows::<3>(6).norm() < 1e-9
            && d.fixed_rows::<3>(3).norm() < 1e-6
            && d.fixed_rows::<3>(9).norm() < 1e-6
            && d[12].abs() < 1e-8;
        if small {
            break;
        }
    }
    reweight(fit);
    let (mut h, _, clusters) = normal_equations(fit, track, with_lag);
    if !with_lag {
        h[(12, 12)] = 1.0;
    }
    fit.covariance = h.try_inverse().map(|hi| {
        // the larger of the model-based and the cluster-robust covariance
        let mut meat = SMatrix::<f64, 13, 13>::zeros();
        for c in &clusters {
            meat += c * c.transpose();
        }
        let sandwich = hi * meat * hi;
        let mut cov = hi;
        for k in 0..13 {
            cov[(k, k)] = hi[(k, k)].max(sandwich[(k, k)]);
        }
        cov
    });
}

/// Mean of a closed-form rotation cost at a lag (None with too few pairs).
fn lag_cost(track: &MarkerTrack, magnetic: &Stream, latency_s: f64) -> Option<f64> {
    let pairs = rig_pairs(track, magnetic, &ClockCorrection::from_latency_s(latency_s));
    if pairs.len() < MIN_PAIRS {
        return None;
    }
    closed_form_rotations(&pairs, None).map(|(_, _, cost, _)| cost)
}

/// The latency that best aligns the optical and EM rotations: a grid,
/// then golden section around its best node (s).
fn search_latency(track: &MarkerTrack, magnetic: &Stream, max_abs_s: f64) -> Option<f64> {
    let steps = (max_abs_s / LAG_GRID_STEP_S).round() as i64;
    let mut best: Option<(f64, f64)> = None;
    for k in -steps..=steps {
        let lag = k as f64 * LAG_GRID_STEP_S;
        if let Some(c) = lag_cost(track, magnetic, lag)
            && best.is_none_or(|(_, b)| c < b)
        {
            best = Some((lag, c));
        }
    }
    let (centre, _) = best?;
    let (mut a, mut b) = (centre - LAG_GRID_STEP_S, centre + LAG_GRID_STEP_S);
    let phi = 0.5 * (5f64.sqrt() - 1.0);
    let cost = |l: f64| lag_cost(track, magnetic, l).unwrap_or(f64::INFINITY);
    let (mut c, mut d) = (b - phi * (b - a), a + phi * (b - a));
    let (mut fc, mut fd) = (cost(c), cost(d));
    while b - a > 2e-5 {
        if fc < fd {
            b = d;
            d = c;
            fd = fc;
            c = b - phi * (b - a);
            fc = cost(c);
        } else {
            a = c;
            c = d;
            fc = fd;
            d = a + phi * (b - a);
            fd = cost(d);
        }
    }
    Some(0.5 * (a + b))
}

/// Standard errors (translation mm, rotation deg) of the 3-blocks at
/// `rot` and `trans` of a covariance.
fn block_sigmas(cov: &Option<SMatrix<f64, 13, 13>>, rot: usize, trans: usize) -> (f64, f64) {
    let Some(c) = cov else {
        return (f64::INFINITY, f64::INFINITY);
    };
    let sum = |s: usize| (s..s + 3).map(|k| c[(k, k)].max(0.0)).sum::<f64>().sqrt();
    (sum(trans), sum(rot).to_degrees())
}

impl RigReport {
    /// The standard errors of both transforms, for the fit's estimate.
    pub fn uncertainty(&self) -> crate::core::hybrid::SetupUncertainty {
        crate::core::hybrid::SetupUncertainty {
            transmitter_sigma_mm: self.transmitter_sigma_mm,
            transmitter_sigma_deg: self.transmitter_sigma_deg,
            receiver_sigma_mm: self.receiver_sigma_mm,
            receiver_sigma_deg: self.receiver_sigma_deg,
        }
    }
}

/// Estimate both fixed transforms from a rig recording (turns of the rod
/// near the transmitter).
pub fn estimate_rig(recording: &Recording, options: &RigOptions) -> Result<RigEstimate, HandEyeError> {
    let track = MarkerTrack::new(recording, options.max_bracket_s)?;
    let magnetic = magnetic_stream(recording)?;
    let (latency_s, estimated) = match &options.clock {
        Some(c) => (c.latency_s, false),
        None => match search_latency(&track, &magnetic, options.max_abs_latency_ms * 1e-3) {
            Some(l) => (l, true),
            None => {
                let n = rig_pairs(&track, &magnetic, &ClockCorrection::ZERO).len();
                return Err(HandEyeError::TooFewPairs(n));
            }
        },
    };
    let clock = match &options.clock {
        Some(c) => *c,
        None => ClockCorrection::from_latency_s(latency_s),
    };
    let pairs = rig_pairs(&track, &magnetic, &clock);
    if pairs.len() < MIN_PAIRS {
        return Err(HandEyeError::TooFewPairs(pairs.len()));
    }
    let (rx, ry, _, sv2) = closed_form_rotations(&pairs, None).ok_or(HandEyeError::Degenerate)?;
    let (tx, ty) = closed_form_translations(&pairs, &rx).ok_or(HandEyeError::Degenerate)?;
    let mut fit = Fit {
        x: Pose::from_parts(Translation3::from(tx), UnitQuaternion::from_rotation_matrix(&rx)),
        y: Pose::from_parts(Translation3::from(ty), UnitQuaternion::from_rotation_matrix(&ry)),
        latency_s,
        pairs,
        sigma_t_mm: 1.0,
        sigma_r_rad: 1.0,
        weights_t: vec![],
        weights_r: vec![],
        covariance: None,
    };
    if options.clock.is_some() {
        // a given clock may carry a drift: pair with it, refine without the lag
        refine(&mut fit, &track, &magnetic, false);
    } else {
        refine(&mut fit, &track, &magnetic, true);
    }
    if fit.pairs.len() < MIN_PAIRS {
        return Err(HandEyeError::TooFewPairs(fit.pairs.len()));
    }
    Ok(RigEstimate {
        setup: Setup {
            transmitter_in_generator_marker: fit.x,
            receiver_in_stylus_marker: fit.y,
        },
        report: report(&fit, estimated, sv2),
    })
}

fn report(fit: &Fit, latency_estimated: bool, rotation_design_sv: f64) -> RigReport {
    let n = fit.pairs.len();
    let mut spread = RotationSpread::default();
    let (mut sum_t, mut sum_r) = (0.0, 0.0);
    for p in &fit.pairs {
        spread.push(&p.receiver_in_transmitter.rotation);
        let (rt, rr) = residual(&fit.x, &fit.y, p);
        sum_t += rt.norm_squared();
        sum_r += rr.norm_squared();
    }
    let downweighted = fit
        .weights_t
        .iter()
        .zip(&fit.weights_r)
        .filter(|(a, b)| a.min(**b) < 0.5)
        .count();
    let (principal, directions) = spread.principal();
    let weakest = directions[2];
    let (tx_mm, tx_deg) = block_sigmas(&fit.covariance, 0, 3);
    let (rx_mm, rx_deg) = block_sigmas(&fit.covariance, 6, 9);
    let latency_sigma_ms = match (&fit.covariance, latency_estimated) {
        (Some(c), true) => c[(12, 12)].max(0.0).sqrt() * 1e3,
        _ => 0.0,
    };
    let missing = spread.missing_axes();
    let axis_spread_deg = spread.axis_spread_deg();
    let residual_rms_mm = (sum_t / n as f64).sqrt();
    let residual_rms_deg = (sum_r / n as f64).sqrt().to_degrees();
    let spread_poor = principal[2] < MIN_SPREAD_DEG;
    // a NaN standard error is as poor as a large one
    let within = |s: f64, limit: f64| s.is_finite() && s <= limit;
    let sigma_poor = !(within(tx_mm, MAX_SIGMA_MM)
        && within(rx_mm, MAX_SIGMA_MM)
        && within(tx_deg, MAX_SIGMA_DEG)
        && within(rx_deg, MAX_SIGMA_DEG));
    let poor = spread_poor || sigma_poor;
    let mut warnings = Vec::new();
    if poor {
        let axis = nearest_axis(&weakest);
        warnings.push(format!(
            "the rotations are too poor to pin the transforms (least spread {:.1} deg about ~{}, \
             standard errors {:.2} / {:.2} mm, {:.3} / {:.3} deg): record again turning the rod \
             about the transmitter's {} too",
            principal[2],
            axis,
            tx_mm,
            rx_mm,
            tx_deg,
            rx_deg,
            axes_words(if missing.is_empty() {
                vec![axis.to_string()]
            } else {
                missing.clone()
            })
        ));
    } else if !missing.is_empty() {
        warnings.push(format!(
            "little turning about the transmitter's {} ({}); more would tighten the estimate",
            axes_words(missing.clone()),
            axis_spread_deg
                .iter()
                .zip(AXES)
                .map(|(s, a)| format!("{a} {s:.0} deg"))
                .collect::<Vec<_>>()
                .join(", ")
        ));
    }
    if residual_rms_mm > LARGE_RESIDUAL_MM || residual_rms_deg > LARGE_RESIDUAL_DEG {
        warnings.push(format!(
            "large residuals ({residual_rms_mm:.2} mm, {residual_rms_deg:.2} deg RMS): metal near \
             the rod, a marker that moved, or the wrong tools"
        ));
    }
    if latency_estimated && latency_sigma_ms > 2.0 {
        warnings.push(format!(
            "the latency is poorly determined ({:.1} +- {latency_sigma_ms:.1} ms): turn the rod faster",
            fit.latency_s * 1e3
        ));
    }
    if n < 4 * MIN_PAIRS {
        warnings.push(format!(
            "only {n} pairs: record about {RIG_TARGET_S:.0} s of turns"
        ));
    }
    RigReport {
        pairs: n,
        downweighted,
        duration_s: fit.pairs.last().map_or(0.0, |l| l.t_s) - fit.pairs.first().map_or(0.0, |f| f.t_s),
        latency_ms: fit.latency_s * 1e3,
        latency_sigma_ms,
        latency_estimated,
        residual_rms_mm,
        residual_rms_deg,
        axis_spread_deg,
        principal_spread_deg: principal,
        weakest_axis: [weakest.x, weakest.y, weakest.z],
        missing_axes: missing,
        rotation_design_sv,
        transmitter_sigma_mm: tx_mm,
        transmitter_sigma_deg: tx_deg,
        receiver_sigma_mm: rx_mm,
        receiver_sigma_deg: rx_deg,
        poor,
        warnings,
    }
}

/// "x axis", "x and y axes".
fn axes_words(axes: Vec<String>) -> String {
    match axes.len() {
        1 => format!("{} axis", axes[0]),
        _ => format!("{} axes", axes.join(" and ")),
    }
}

/// The transmitter axis closest to a direction.
fn nearest_axis(v: &Vector3<f64>) -> &'static str {
    let k = (0..3)
        .max_by(|&a, &b| v[a].abs().total_cmp(&v[b].abs()))
        .unwrap_or(2);
    AXES[k]
}

/// The report in plain lines (what `emcal rig` prints).
pub fn summary(r: &RigReport, setup: &Setup) -> String {
    let mut s = String::new();
    let pose = |p: &Pose| {
        let (t, q) = crate::core::pose::pose_to_parts(p);
        format!(
            "[{:.2}, {:.2}, {:.2}] mm, q [{:.5}, {:.5}, {:.5}, {:.5}]",
            t[0], t[1], t[2], q[0], q[1], q[2], q[3]
        )
    };
    s.push_str(&format!(
        "transmitter in generator marker: {} (+- {:.2} mm, {:.3} deg)\n",
        pose(&setup.transmitter_in_generator_marker),
        r.transmitter_sigma_mm,
        r.transmitter_sigma_deg
    ));
    s.push_str(&format!(
        "receiver in stylus marker:       {} (+- {:.2} mm, {:.3} deg)\n",
        pose(&setup.receiver_in_stylus_marker),
        r.receiver_sigma_mm,
        r.receiver_sigma_deg
    ));
    s.push_str(&format!(
        "pairs: {} over {:.1} s ({} down-weighted); latency {:.1} ms{}\n",
        r.pairs,
        r.duration_s,
        r.downweighted,
        r.latency_ms,
        if r.latency_estimated {
            format!(" +- {:.2} ms (from the turns)", r.latency_sigma_ms)
        } else {
            " (given)".to_string()
        }
    ));
    s.push_str(&format!(
        "residuals: {:.2} mm, {:.3} deg RMS\n",
        r.residual_rms_mm, r.residual_rms_deg
    ));
    s.push_str(&format!(
        "rotation spread about the transmitter axes: {}; least {:.1} deg; design sv {:.3}\n",
        r.axis_spread_deg
            .iter()
            .zip(AXES)
            .map(|(v, a)| format!("{a} {v:.1} deg"))
            .collect::<Vec<_>>()
            .join(", "),
        r.principal_spread_deg[2],
        r.rotation_design_sv
    ));
    for w in &r.warnings {
        s.push_str(&format!("warning: {w}\n"));
    }
    s
}

/// Translation (mm) and rotation (deg) between two poses.
pub fn pose_difference(a: &Pose, b: &Pose) -> (f64, f64) {
    let d = a.inverse() * b;
    (
        (a.translation.vector - b.translation.vector).norm(),
        d.rotation.angle().to_degrees(),
    )
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::core::sample::{Device, Sample};
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    fn pose(t: [f64; 3], r: [f64; 3]) -> Pose {
        Pose::from_parts(
            Translation3::new(t[0], t[1], t[2]),
            UnitQuaternion::from_scaled_axis(Vector3::from(r)),
        )
    }

    /// Exact pairs from random rotations about all axes.
    fn exact_pairs(x: &Pose, y: &Pose, n: usize, axes: [f64; 3]) -> Vec<RigPair> {
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        (0..n)
            .map(|i| {
                let r = Vector3::from_fn(|k, _| axes[k] * rng.random_range(-0.6..0.6));
                let b = pose(
                    [
                        rng.random_range(-20.0..20.0),
                        rng.random_range(-20.0..20.0),
                        100.0,
                    ],
                    [r.x, r.y, r.z + 3.0],
                );
                // X B = A Y  ->  A = X B Y^-1
                let a = x * b * y.inverse();
                RigPair {
                    t_s: i as f64 * 0.025,
                    stylus_in_generator_marker: a,
                    receiver_in_transmitter: b,
                }
            })
            .collect()
    }

    #[test]
    fn the_closed_form_recovers_exact_transforms() {
        let x = pose([12.0, 45.0, 65.0], [1.5, 0.1, -0.3]);
        let y = pose([2.0, -5.0, -185.0], [0.2, -0.1, 0.8]);
        let pairs = exact_pairs(&x, &y, 60, [1.0, 1.0, 1.0]);
        let (rx, ry, cost, sv2) = closed_form_rotations(&pairs, None).unwrap();
        assert!(cost.abs() < 1e-12, "cost {cost}");
        assert!(sv2 > 0.05, "design sv {sv2}");
        let off = |r: &Rotation3<f64>, q: &UnitQuaternion<f64>| {
            (UnitQuaternion::from_rotation_matrix(r).inverse() * q)
                .scaled_axis()
                .norm()
        };
        assert!(
            off(&rx, &x.rotation) < 1e-9,
            "R_X off by {}",
            off(&rx, &x.rotation)
        );
        assert!(
            off(&ry, &y.rotation) < 1e-9,
            "R_Y off by {}",
            off(&ry, &y.rotation)
        );
        let (tx, ty) = closed_form_translations(&pairs, &rx).unwrap();
        assert!((tx - x.translation.vector).norm() < 1e-6);
        assert!((ty - y.translation.vector).norm() < 1e-6);
    }

    #[test]
    fn turns_about_one_axis_leave_a_second_rotation_solution() {
        let x = pose([12.0, 45.0, 65.0], [1.5, 0.1, -0.3]);
        let y = pose([2.0, -5.0, -185.0], [0.2, -0.1, 0.8]);
        let pairs = exact_pairs(&x, &y, 60, [0.0, 0.0, 1.0]);
        let (_, _, _, sv2) = closed_form_rotations(&pairs, None).unwrap();
        assert!(sv2 < 1e-6, "design sv {sv2}");
    }

    #[test]
    fn the_spread_names_the_axes_not_turned_about() {
        let mut s = RotationSpread::default();
        for i in 0..200 {
            let a = 0.5 * (i as f64 * 0.1).sin();
            s.push(&UnitQuaternion::from_scaled_axis(Vector3::new(a, 0.0, 0.0)));
        }
        let spread = s.axis_spread_deg();
        // RMS of 0.5 rad * sin: 0.354 rad = 20.3 deg about x, nothing else
        assert!((spread[0] - 20.3).abs() < 0.6, "{spread:?}");
        assert!(spread[1] < 0.1 && spread[2] < 0.1, "{spread:?}");
        assert_eq!(s.missing_axes(), vec!["y".to_string(), "z".to_string()]);
        let (p, d) = s.principal();
        assert!(p[2] < 0.1 && d[0].x.abs() > 0.999);
        // a diagonal axis only: no single transmitter axis is pinned
        let mut diag = RotationSpread::default();
        for i in 0..200 {
            let a = 0.5 * (i as f64 * 0.1).sin();
            diag.push(&UnitQuaternion::from_scaled_axis(Vector3::new(a, a, 0.0)));
        }
        assert_eq!(diag.missing_axes().len(), 3, "{:?}", diag.axis_spread_deg());
    }

    /// A recording of exact poses at 40 Hz EM / 20 Hz optical with a lag.
    fn recording(x: &Pose, y: &Pose, latency_s: f64) -> Recording {
        let generator_in_camera = pose([100.0, -50.0, -1400.0], [0.3, -0.4, 2.0]);
        let b_at = |t: f64| {
            pose(
                [10.0 * (0.7 * t).sin(), 8.0 * (0.5 * t).cos(), 100.0],
                [
                    0.5 * (1.1 * t).sin(),
                    0.4 * (0.9 * t + 1.0).sin(),
                    3.0 + 0.5 * (0.6 * t).sin(),
                ],
            )
        };
        let mut samples = vec![];
        for k in 0..400 {
            let t = k as f64 * 0.05;
            let stylus = generator_in_camera * x * b_at(t) * y.inverse();
            for (tool, p) in [(Tool::Generator, generator_in_camera), (Tool::Stylus, stylus)] {
                samples.push(Sample {
                    device: Device::Optical,
                    tool,
                    t_host_s: t,
                    valid: true,
                    tool_in_device: p,
                    frame: None,
                });
            }
        }
        for k in 0..800 {
            let t = k as f64 * 0.025 + 0.0071;
            samples.push(Sample {
                device: Device::Magnetic,
                tool: Tool::Receiver,
                t_host_s: t,
                valid: true,
                tool_in_device: b_at(t - latency_s),
                frame: None,
            });
        }
        Recording { samples }
    }

    #[test]
    fn the_estimate_finds_lag_and_transforms_on_exact_data() {
        let x = pose([12.0, 45.0, 65.0], [1.5, 0.1, -0.3]);
        let y = pose([2.0, -5.0, -185.0], [0.2, -0.1, 0.8]);
        let est = estimate_rig(&recording(&x, &y, 0.028), &RigOptions::default()).unwrap();
        let r = &est.report;
        assert!((r.latency_ms - 28.0).abs() < 0.05, "latency {}", r.latency_ms);
        let (dt, dr) = pose_difference(&est.setup.transmitter_in_generator_marker, &x);
        assert!(dt < 0.01 && dr < 0.001, "{dt} mm {dr} deg");
        let (dt, dr) = pose_difference(&est.setup.receiver_in_stylus_marker, &y);
        assert!(dt < 0.01 && dr < 0.001, "{dt} mm {dr} deg");
        assert!(r.residual_rms_mm < 0.01 && r.residual_rms_deg < 0.001, "{r:?}");
        assert!(!r.poor, "{r:?}");
    }

    #[test]
    fn a_recording_without_optical_data_is_named() {
        let rec = Recording {
            samples: vec![Sample {
                device: Device::Magnetic,
                tool: Tool::Receiver,
                t_host_s: 0.0,
                valid: true,
                tool_in_device: Pose::identity(),
                frame: None,
            }],
        };
        assert_eq!(
            estimate_rig(&rec, &RigOptions::default()).unwrap_err(),
            HandEyeError::MissingTool("optical generator")
        );
    }
}
