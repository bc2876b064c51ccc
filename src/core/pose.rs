//! Rigid poses (`Pose` = `Isometry3<f64>`, translation in millimetres) and
//! their interpolation (linear for translation, slerp for rotation).
//!
//! Naming convention: `a_in_b` is the pose of frame `a` expressed in frame
//! `b`, i.e. it maps `a` coordinates to `b` coordinates (`T_b_a` in
//! `docs/METHOD.md`).

use nalgebra::{Isometry3, Quaternion, Translation3, UnitQuaternion, Vector3};

/// A rigid transform; translation in millimetres.
pub type Pose = Isometry3<f64>;

/// Why a pose could not be built from raw numbers.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum PoseError {
    #[error("pose has a non-finite value")]
    NonFinite,
    #[error("quaternion norm {0:.4} is too far from 1")]
    NotUnit(f64),
}

/// Build a pose from a translation (mm) and a scalar-first quaternion.
/// The quaternion is renormalised if its norm is within 0.1 of one;
/// anything further away is rejected as corrupt.
pub fn pose_from_parts(translation_mm: [f64; 3], q_wxyz: [f64; 4]) -> Result<Pose, PoseError> {
    if translation_mm.iter().chain(q_wxyz.iter()).any(|v| !v.is_finite()) {
        return Err(PoseError::NonFinite);
    }
    let q = Quaternion::new(q_wxyz[0], q_wxyz[1], q_wxyz[2], q_wxyz[3]);
    let n = q.norm();
    if (n - 1.0).abs() > 0.1 {
        return Err(PoseError::NotUnit(n));
    }
    Ok(Isometry3::from_parts(
        Translation3::new(translation_mm[0], translation_mm[1], translation_mm[2]),
        UnitQuaternion::from_quaternion(q),
    ))
}

/// Translation (mm) and scalar-first unit quaternion with `w >= 0`.
pub fn pose_to_parts(pose: &Pose) -> ([f64; 3], [f64; 4]) {
    let t = pose.translation.vector;
    let mut q = *pose.rotation.quaternion();
    if q.w < 0.0 {
        q = -q;
    }
    ([t.x, t.y, t.z], [q.w, q.i, q.j, q.k])
}

/// Interpolate between `a` (alpha = 0) and `b` (alpha = 1): lerp of the
/// translation, slerp of the rotation (shortest arc).
pub fn interpolate(a: &Pose, b: &Pose, alpha: f64) -> Pose {
    let t: Vector3<f64> = a.translation.vector.lerp(&b.translation.vector, alpha);
    let r = a
        .rotation
        .try_slerp(&b.rotation, alpha, 1e-12)
        .unwrap_or(a.rotation);
    Isometry3::from_parts(Translation3::from(t), r)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parts_round_trip_and_reject_bad_quaternions() {
        let p = pose_from_parts([1.0, -2.0, 3.5], [0.5, 0.5, -0.5, 0.5]).unwrap();
        let (t, q) = pose_to_parts(&p);
        assert_eq!(t, [1.0, -2.0, 3.5]);
        for (a, b) in q.iter().zip([0.5, 0.5, -0.5, 0.5]) {
            assert!((a - b).abs() < 1e-12);
        }
        assert_eq!(
            pose_from_parts([0.0; 3], [f64::NAN, 0.0, 0.0, 0.0]),
            Err(PoseError::NonFinite)
        );
        assert!(matches!(
            pose_from_parts([0.0; 3], [2.0, 0.0, 0.0, 0.0]),
            Err(PoseError::NotUnit(_))
        ));
    }

    #[test]
    fn interpolation_halfway_is_half_the_angle_and_the_midpoint() {
        let a = pose_from_parts([0.0; 3], [1.0, 0.0, 0.0, 0.0]).unwrap();
        let h = std::f64::consts::FRAC_PI_4; // 90 deg about z: half angle 45 deg
        let b = pose_from_parts([10.0, 0.0, -4.0], [h.cos(), 0.0, 0.0, h.sin()]).unwrap();
        let m = interpolate(&a, &b, 0.5);
        assert!((m.translation.vector - Vector3::new(5.0, 0.0, -2.0)).norm() < 1e-12);
        assert!((m.rotation.angle() - std::f64::consts::FRAC_PI_4).abs() < 1e-12);
    }
}
