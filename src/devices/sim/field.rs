//! The simulated DC tracker's physics: three orthogonal transmitter dipoles,
//! a metal plate modelled by image dipoles and an induced dipole, the 3x3
//! coupling matrix seen by three orthogonal receiver coils, and the
//! tracker's pose solver (closed-form start + Levenberg-Marquardt on 6 DoF)
//! that fits the *free-space* dipole model to the measured coupling. With
//! metal present the fit is wrong in a smooth, non-polynomial way: that is
//! the distortion emcal calibrates.
//!
//! Internally lengths are in units of [`UNIT_MM`] so the numbers stay near 1;
//! the field's overall constant is irrelevant (the tracker is calibrated in
//! free space, so model and measurement share it).

use crate::core::pose::Pose;
use nalgebra::{Matrix3, Rotation3, SMatrix, SVector, Translation3, UnitQuaternion, Vector3};

/// Length unit of the field computations (mm).
pub(crate) const UNIT_MM: f64 = 100.0;

/// Field-per-moment matrix of a point dipole at offset `r` (scaled units):
/// the field at `r` of a dipole `m` at the origin is `dipole_matrix(r) * m`.
/// It is also the free-space coupling of the three transmitter dipoles: its
/// column j is the field of the unit dipole along axis j.
pub(crate) fn dipole_matrix(r: &Vector3<f64>) -> Matrix3<f64> {
    let rho2 = r.norm_squared();
    let rho = rho2.sqrt();
    (r * r.transpose() * (3.0 / rho2) - Matrix3::identity()) / (rho2 * rho)
}

/// Partial derivatives of [`dipole_matrix`] with respect to r_x, r_y, r_z.
fn dipole_matrix_derivatives(r: &Vector3<f64>) -> [Matrix3<f64>; 3] {
    let rho2 = r.norm_squared();
    let rho = rho2.sqrt();
    let inv5 = 1.0 / (rho2 * rho2 * rho);
    let inv7 = inv5 / rho2;
    let rrt = r * r.transpose();
    let mut out = [Matrix3::zeros(); 3];
    for (k, d) in out.iter_mut().enumerate() {
        let mut e = Vector3::zeros();
        e[k] = 1.0;
        *d = (e * r.transpose() + r * e.transpose()) * (3.0 * inv5) - rrt * (15.0 * r[k] * inv7)
            + Matrix3::identity() * (3.0 * r[k] * inv5);
    }
    out
}

fn skew(v: &Vector3<f64>) -> Matrix3<f64> {
    Matrix3::new(0.0, -v.z, v.y, v.z, 0.0, -v.x, -v.y, v.x, 0.0)
}

/// One secondary source of the metal: a point at `position` (scaled units)
/// carrying, for each transmitter dipole j, the moment `moments.column(j)`.
#[derive(Debug, Clone, PartialEq)]
struct Source {
    position: Vector3<f64>,
    moments: Matrix3<f64>,
}

/// Geometry and strength of the simulated metal (mm, transmitter frame).
#[derive(Debug, Clone, PartialEq)]
pub struct MetalGeometry {
    /// A point on the plate's plane (mm).
    pub plate_point_mm: [f64; 3],
    /// Normal of the plate's plane (any length).
    pub plate_normal: [f64; 3],
    /// Strength of the image (1 = perfect mirror of a high-permeability
    /// half-space; smaller for a thin or poorly permeable plate).
    pub image_scale: f64,
    /// Where the induced dipole sits (mm), in or near the metal.
    pub induced_point_mm: [f64; 3],
    /// Polarisability of the induced dipole along x, y, z (in units of
    /// (100 mm)^3): its moment is `diag(p) * B_transmitter(point)`.
    pub induced_polarisability: [f64; 3],
}

impl Default for MetalGeometry {
    /// A plate to the side of the paper's volume (about 200 mm from its
    /// centre, slightly tilted) and a ferromagnetic lump at its edge.
    fn default() -> Self {
        Self {
            plate_point_mm: [230.0, 0.0, 200.0],
            plate_normal: [1.0, 0.15, -0.3],
            image_scale: 0.57,
            induced_point_mm: [200.0, -100.0, 280.0],
            induced_polarisability: [0.38, 0.19, 0.285],
        }
    }
}

impl MetalGeometry {
    /// [`FieldKind::Harder`]: the plate nearer to the volume (its plane
    /// through x = 190 mm instead of 230, a weaker image) and a ferromagnetic object
    /// just outside one corner of the paper's volume (centred at (0, 0,
    /// 200) mm, 200 x 200 x 20 mm), whose local distortion polynomials of
    /// degree <= 4 cannot follow.
    pub fn harder() -> Self {
        Self {
            plate_point_mm: HARDER_PLATE_POINT_MM,
            plate_normal: [1.0, 0.15, -0.3],
            image_scale: HARDER_IMAGE_SCALE,
            induced_point_mm: HARDER_OBJECT_MM,
            induced_polarisability: HARDER_POLARISABILITY,
        }
    }
}

// Tuned so that, on the 10 mm truth grid of the paper's volume, the mean
// uncorrected error is ~26 mm (up to ~80 mm at the corner by the object)
// and the best free polynomial of degree <= 4 on two pattern E sweeps
// leaves ~3.5-4 mm (swaying) / ~5 mm (straight); the default field leaves
// under 1 mm there.
const HARDER_PLATE_POINT_MM: [f64; 3] = [190.0, 0.0, 200.0];
const HARDER_IMAGE_SCALE: f64 = 0.4;
/// ~33 mm beyond the volume's corner at (-100, 100, 210) mm.
const HARDER_OBJECT_MM: [f64; 3] = [-122.0, 122.0, 222.0];
const HARDER_POLARISABILITY: [f64; 3] = [0.07, 0.07, 0.08];

/// Named metal set-ups of the simulated rig (for the CLI and the wizard).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default, clap::ValueEnum)]
pub enum FieldKind {
    /// [`MetalGeometry::default`]: the paper-like plate to the side.
    #[default]
    Default,
    /// [`MetalGeometry::harder`]: a nearer plate and an object by a corner.
    Harder,
}

impl FieldKind {
    /// The metal of this set-up.
    pub fn metal(self) -> MetalGeometry {
        match self {
            FieldKind::Default => MetalGeometry::default(),
            FieldKind::Harder => MetalGeometry::harder(),
        }
    }

    /// Which named set-up `metal` is, if any.
    pub fn of(metal: &MetalGeometry) -> Option<Self> {
        [FieldKind::Default, FieldKind::Harder]
            .into_iter()
            .find(|k| k.metal() == *metal)
    }
}

/// The field of the rig: transmitter dipoles plus (scaled) metal sources.
#[derive(Debug, Clone, PartialEq)]
pub struct Field {
    sources: Vec<Source>,
}

impl Field {
    /// Free space: the transmitter alone.
    pub fn free_space() -> Self {
        Self { sources: vec![] }
    }

    /// The transmitter near the metal, its secondary sources multiplied by `scale`.
    pub fn with_metal(metal: &MetalGeometry, scale: f64) -> Self {
        if scale == 0.0 {
            return Self::free_space();
        }
        let mut sources = Vec::new();
        let n = Vector3::from(metal.plate_normal).normalize();
        let c = Vector3::from(metal.plate_point_mm) / UNIT_MM;
        // Image of the transmitter (at the origin) in the plate's plane; the
        // moments are pseudo-vectors, so the mirror flips their tangential part.
        let reflection = Matrix3::identity() - n * n.transpose() * 2.0;
        let image_at = -n * (2.0 * (-c).dot(&n));
        sources.push(Source {
            position: image_at,
            moments: -reflection * (metal.image_scale * scale),
        });
        let q = Vector3::from(metal.induced_point_mm) / UNIT_MM;
        let alpha = Matrix3::from_diagonal(&Vector3::from(metal.induced_polarisability));
        sources.push(Source {
            position: q,
            moments: alpha * dipole_matrix(&q) * scale,
        });
        Self { sources }
    }

    /// This field plus a ferromagnetic object at `point_mm`: an induced
    /// dipole of polarisability `polarisability` (along x, y, z, units of
    /// (100 mm)^3) in the transmitter's own field, as the lump of
    /// [`MetalGeometry`].
    pub fn with_object(mut self, point_mm: [f64; 3], polarisability: [f64; 3]) -> Self {
        let q = Vector3::from(point_mm) / UNIT_MM;
        let alpha = Matrix3::from_diagonal(&Vector3::from(polarisability));
        self.sources.push(Source {
            position: q,
            moments: alpha * dipole_matrix(&q),
        });
        self
    }

    /// Coupling of the three transmitter dipoles at `u` (scaled units) before
    /// projection on the receiver axes: column j is the total field of dipole j.
    fn field_matrix(&self, u: &Vector3<f64>) -> Matrix3<f64> {
        let mut f = dipole_matrix(u);
        for s in &self.sources {
            f += dipole_matrix(&(u - s.position)) * s.moments;
        }
        f
    }

    /// The 3x3 coupling matrix the receiver measures at `receiver_in_transmitter`:
    /// entry (i, j) is the field of transmitter dipole j along receiver axis i.
    pub fn coupling(&self, receiver_in_transmitter: &Pose) -> Matrix3<f64> {
        let u = receiver_in_transmitter.translation.vector / UNIT_MM;
        let r = receiver_in_transmitter.rotation.to_rotation_matrix();
        r.matrix().transpose() * self.field_matrix(&u)
    }
}

/// Result of the tracker's pose solve.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Solution {
    pub receiver_in_transmitter: Pose,
    /// Residual of the fit relative to the measured coupling (Frobenius).
    pub relative_residual: f64,
    pub iterations: usize,
}

/// Closed-form pose of a free-space coupling `s = R^T F(u)`: `s^T s = F^2`
/// has eigenvalues 4/rho^6 (along u) and 1/rho^6 (twice), the sign of u is
/// the hemisphere's, and `R = (s F^-1)^T`, projected on the rotations.
pub fn closed_form(s: &Matrix3<f64>, hemisphere: &Vector3<f64>) -> Option<(Vector3<f64>, Rotation3<f64>)> {
    let sts = s.transpose() * s;
    let trace = sts.trace();
    if !(trace.is_finite() && trace > 0.0) {
        return None;
    }
    let rho = (6.0 / trace).powf(1.0 / 6.0);
    let eig = sts.symmetric_eigen();
    let imax = eig.eigenvalues.imax();
    let mut dir: Vector3<f64> = eig.eigenvectors.column(imax).into_owned();
    if dir.dot(hemisphere) < 0.0 {
        dir = -dir;
    }
    let u = dir * rho;
    let rt = s * dipole_matrix(&u).try_inverse()?;
    Some((u, nearest_rotation(&rt.transpose())?))
}

/// The rotation nearest to `m` (polar decomposition by SVD).
fn nearest_rotation(m: &Matrix3<f64>) -> Option<Rotation3<f64>> {
    let svd = m.svd(true, true);
    let (u, v_t) = (svd.u?, svd.v_t?);
    let mut r = u * v_t;
    if r.determinant() < 0.0 {
        let mut d = Matrix3::identity();
        d[(2, 2)] = -1.0;
        r = u * d * v_t;
    }
    Some(Rotation3::from_matrix_unchecked(r))
}

fn cost_of(s: &Matrix3<f64>, u: &Vector3<f64>, r: &Rotation3<f64>) -> f64 {
    (s - r.matrix().transpose() * dipole_matrix(u)).norm_squared()
}

/// Fit the free-space dipole model to the measured coupling `s`, starting
/// from `start` (the previous solution) or, without one or if that fails,
/// from the closed form. Levenberg-Marquardt on position and a rotation
/// increment `R = R0 exp([delta]x)`.
pub fn solve(s: &Matrix3<f64>, start: Option<&Pose>, hemisphere: &Vector3<f64>) -> Option<Solution> {
    let norm2 = s.norm_squared();
    if !(norm2.is_finite() && norm2 > 0.0) {
        return None;
    }
    let warm = start.and_then(|p| {
        let u = p.translation.vector / UNIT_MM;
        refine(s, u, p.rotation.to_rotation_matrix())
    });
    let sol = match warm {
        Some(w) if w.relative_residual < 0.3 => Some(w),
        other => {
            let (u, r) = closed_form(s, hemisphere)?;
            let cold = refine(s, u, r);
            match (other, cold) {
                (Some(w), Some(c)) => Some(if w.relative_residual <= c.relative_residual {
                    w
                } else {
                    c
                }),
                (w, c) => c.or(w),
            }
        }
    }?;
    Some(sol)
}

fn refine(s: &Matrix3<f64>, mut u: Vector3<f64>, mut r: Rotation3<f64>) -> Option<Solution> {
    let norm2 = s.norm_squared();
    let mut cost = cost_of(s, &u, &r);
    let mut lambda = 1e-6;
    let mut iterations = 0;
    for _ in 0..100 {
        iterations += 1;
        if !cost.is_finite() || u.norm() < 1e-6 {
            return None;
        }
        let f = dipole_matrix(&u);
        let d = dipole_matrix_derivatives(&u);
        let rt = r.matrix().transpose();
        let residual = s - rt * f;
        let rtf = rt * f;
        let mut jac = SMatrix::<f64, 9, 6>::zeros();
        for k in 0..3 {
            let dp = -(rt * d[k]);
            let mut e = Vector3::zeros();
            e[k] = 1.0;
            let dr = skew(&e) * rtf;
            jac.column_mut(k).copy_from_slice(dp.as_slice());
            jac.column_mut(k + 3).copy_from_slice(dr.as_slice());
        }
        let res = SVector::<f64, 9>::from_column_slice(residual.as_slice());
        let jtj = jac.transpose() * jac;
        let g = jac.transpose() * res;
        let mut accepted = false;
        let mut step_norm = 0.0;
        for _ in 0..30 {
            let mut a = jtj;
            for i in 0..6 {
                a[(i, i)] += lambda * (jtj[(i, i)] + 1e-12);
            }
            let Some(chol) = a.cholesky() else {
                lambda *= 10.0;
                continue;
            };
            let delta = -chol.solve(&g);
            let u_new = u + delta.fixed_rows::<3>(0);
            let r_new = r * Rotation3::from_scaled_axis(delta.fixed_rows::<3>(3).into_owned());
            let c_new = cost_of(s, &u_new, &r_new);
            if c_new.is_finite() && c_new <= cost {
                u = u_new;
                r = r_new;
                cost = c_new;
                lambda = (lambda * 0.1).max(1e-12);
                step_norm = delta.norm();
                accepted = true;
                break;
            }
            lambda *= 10.0;
        }
        if !accepted || step_norm < 1e-10 || cost < 1e-28 * norm2 {
            break;
        }
    }
    let r = nearest_rotation(r.matrix())?;
    Some(Solution {
        receiver_in_transmitter: Pose::from_parts(
            Translation3::from(u * UNIT_MM),
            UnitQuaternion::from_rotation_matrix(&r),
        ),
        relative_residual: (cost / norm2).sqrt(),
        iterations,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn pose(t: [f64; 3], axis_angle: [f64; 3]) -> Pose {
        Pose::from_parts(
            Translation3::new(t[0], t[1], t[2]),
            UnitQuaternion::from_scaled_axis(Vector3::from(axis_angle)),
        )
    }

    #[test]
    fn derivatives_match_finite_differences() {
        let r = Vector3::new(0.7, -0.4, 1.9);
        let d = dipole_matrix_derivatives(&r);
        for k in 0..3 {
            let mut h = Vector3::zeros();
            h[k] = 1e-6;
            let fd = (dipole_matrix(&(r + h)) - dipole_matrix(&(r - h))) / 2e-6;
            assert!((fd - d[k]).norm() < 1e-7, "axis {k}");
        }
    }

    #[test]
    fn free_space_solve_recovers_the_pose_from_cold_and_warm_starts() {
        let field = Field::free_space();
        let hemisphere = Vector3::z();
        for (t, a) in [
            ([10.0, -30.0, 200.0], [0.3, -2.0, 0.5]),
            ([-95.0, 90.0, 190.0], [3.0, 0.1, 0.0]),
            ([100.0, 100.0, 210.0], [0.0, 0.0, 0.0]),
        ] {
            let truth = pose(t, a);
            let s = field.coupling(&truth);
            let cold = solve(&s, None, &hemisphere).unwrap();
            let near = pose(
                [t[0] + 5.0, t[1] - 4.0, t[2] + 3.0],
                [a[0] + 0.05, a[1], a[2] - 0.05],
            );
            let warm = solve(&s, Some(&near), &hemisphere).unwrap();
            for sol in [cold, warm] {
                let p = sol.receiver_in_transmitter;
                assert!((p.translation.vector - truth.translation.vector).norm() < 1e-9);
                assert!(p.rotation.angle_to(&truth.rotation) < 1e-11);
            }
        }
    }

    #[test]
    fn metal_distorts_the_solution_smoothly() {
        let field = Field::with_metal(&MetalGeometry::default(), 1.0);
        let hemisphere = Vector3::z();
        let a = pose([0.0, 0.0, 200.0], [0.2, 0.1, 0.0]);
        let b = pose([0.5, 0.0, 200.0], [0.2, 0.1, 0.0]);
        let sa = solve(&field.coupling(&a), None, &hemisphere).unwrap();
        let sb = solve(&field.coupling(&b), None, &hemisphere).unwrap();
        let ea = sa.receiver_in_transmitter.translation.vector - a.translation.vector;
        let eb = sb.receiver_in_transmitter.translation.vector - b.translation.vector;
        assert!(ea.norm() > 1.0, "metal must distort: {ea:?}");
        assert!((ea - eb).norm() < 0.5, "distortion must be smooth");
        assert!(
            sa.relative_residual > 1e-6,
            "metal field is not a free-space dipole field"
        );
    }

    #[test]
    fn warm_and_cold_starts_agree_with_metal() {
        let field = Field::with_metal(&MetalGeometry::default(), 1.0);
        let hemisphere = Vector3::z();
        let mut previous: Option<Pose> = None;
        for k in 0..60 {
            let truth = pose([-100.0 + 3.5 * k as f64, 30.0, 195.0], [3.0, 0.1, 0.2]);
            let s = field.coupling(&truth);
            let warm = solve(&s, previous.as_ref(), &hemisphere).unwrap();
            let cold = solve(&s, None, &hemisphere).unwrap();
            let (a, b) = (warm.receiver_in_transmitter, cold.receiver_in_transmitter);
            assert!((a.translation.vector - b.translation.vector).norm() < 1e-6);
            assert!(a.rotation.angle_to(&b.rotation) < 1e-8);
            assert!(warm.iterations <= 30, "{}", warm.iterations);
            previous = Some(a);
        }
    }
}
