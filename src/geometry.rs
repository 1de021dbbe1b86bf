//! Rigid-body geometry on nalgebra: the `Pose` type (an SE(3) transform in millimetres), its
//! matrix form `SplitPose` for solver loops, the SO(3) exponential and logarithm with their
//! Jacobians, Euler and quaternion conversions, and rotation averaging. Pure; no IO. Owns no
//! frame of the cell: which transform is which (world_from_base, base_from_flange, ...) is for
//! the callers to name.
//!
//! Naming: a transform `a_from_b` maps coordinates expressed in frame `b` into frame `a`, so
//! `a_from_c = a_from_b * b_from_c`.

use std::ops::Mul;

use nalgebra::{Isometry3, Matrix3, Quaternion, Rotation3, Translation3, UnitQuaternion, Vector3};

/// A rigid transform `a_from_b`; translation in millimetres.
pub type Pose = Isometry3<f64>;

/// A rigid transform `a_from_b` split into its rotation matrix and translation (mm): what solver
/// loops apply to many points, without quaternion arithmetic. Composes like `Pose`:
/// `a_from_b * b_from_c` is `a_from_c`, and `a_from_b.apply(&p_b)` is the point in frame a.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SplitPose {
    pub rotation: Matrix3<f64>,
    pub translation_mm: Vector3<f64>,
}

impl SplitPose {
    pub fn identity() -> Self {
        SplitPose {
            rotation: Matrix3::identity(),
            translation_mm: Vector3::zeros(),
        }
    }

    pub fn from_pose(pose: &Pose) -> Self {
        SplitPose {
            rotation: rotation_matrix(pose),
            translation_mm: pose.translation.vector,
        }
    }

    /// Back to a `Pose` (the rotation must be a proper rotation).
    pub fn to_pose(&self) -> Pose {
        pose_from_parts(&self.rotation, &self.translation_mm)
    }

    /// The point `p` given in frame b, in frame a (mm).
    pub fn apply(&self, p: &Vector3<f64>) -> Vector3<f64> {
        self.rotation * p + self.translation_mm
    }
}

impl Mul for SplitPose {
    type Output = SplitPose;
    fn mul(self, b_from_c: SplitPose) -> SplitPose {
        SplitPose {
            rotation: self.rotation * b_from_c.rotation,
            translation_mm: self.rotation * b_from_c.translation_mm + self.translation_mm,
        }
    }
}

/// Builds a pose from a rotation matrix (must be a proper rotation) and a translation in mm.
pub fn pose_from_parts(rotation: &Matrix3<f64>, translation_mm: &Vector3<f64>) -> Pose {
    let rot = Rotation3::from_matrix_unchecked(*rotation);
    Isometry3::from_parts(
        Translation3::from(*translation_mm),
        UnitQuaternion::from_rotation_matrix(&rot),
    )
}

/// The rotation matrix of a pose.
pub fn rotation_matrix(pose: &Pose) -> Matrix3<f64> {
    *pose.rotation.to_rotation_matrix().matrix()
}

/// The skew-symmetric cross-product matrix: `skew(a) * b == a.cross(b)`.
pub fn skew(v: &Vector3<f64>) -> Matrix3<f64> {
    Matrix3::new(0.0, -v.z, v.y, v.z, 0.0, -v.x, -v.y, v.x, 0.0)
}

/// SO(3) exponential of a rotation vector (axis times angle, rad).
pub fn exp_so3(rotation_vector_rad: &Vector3<f64>) -> Matrix3<f64> {
    *Rotation3::from_scaled_axis(*rotation_vector_rad).matrix()
}

/// SO(3) logarithm: the rotation vector (rad) of a rotation matrix, angle in [0, pi].
pub fn log_so3(rotation: &Matrix3<f64>) -> Vector3<f64> {
    let rot = Rotation3::from_matrix_unchecked(*rotation);
    // Through the quaternion: numerically robust near 0 and near pi.
    UnitQuaternion::from_rotation_matrix(&rot).scaled_axis()
}

/// Inverse of the left Jacobian of SO(3) at rotation vector `phi`:
/// `log(exp(d) * exp(phi)) ~= phi + jl_inv(phi) * d` for small `d`.
pub fn left_jacobian_inverse_so3(phi: &Vector3<f64>) -> Matrix3<f64> {
    let theta = phi.norm();
    let k = skew(phi);
    if theta < 0.05 {
        // Series of the coefficient below, 1/12 + theta^2/720 + theta^4/30240 + theta^6/1209600
        // ...: the closed form loses precision near 0, and this needs no trigonometry (the
        // rigid model calls it for every measurement's residual rotation, a few mrad). The
        // first term left out is below 2e-13 of the coefficient here.
        let t2 = theta * theta;
        let coeff = 1.0 / 12.0 + t2 * (1.0 / 720.0 + t2 / 30240.0);
        return Matrix3::identity() - 0.5 * k + coeff * k * k;
    }
    let coeff = 1.0 / (theta * theta) - (1.0 + theta.cos()) / (2.0 * theta * theta.sin());
    Matrix3::identity() - 0.5 * k + coeff * k * k
}

/// Rotation from intrinsic X-Y-Z Euler angles (rad): `R = Rx(a) * Ry(b) * Rz(c)`.
/// This is the convention of the published measurement logs (`alfa, beta, gama`).
pub fn rotation_from_euler_xyz_intrinsic(a_rad: f64, b_rad: f64, c_rad: f64) -> Matrix3<f64> {
    let rx = Rotation3::from_axis_angle(&Vector3::x_axis(), a_rad);
    let ry = Rotation3::from_axis_angle(&Vector3::y_axis(), b_rad);
    let rz = Rotation3::from_axis_angle(&Vector3::z_axis(), c_rad);
    *(rx * ry * rz).matrix()
}

/// Rotation from a quaternion given as (w, x, y, z); normalised here. `None` when its norm is
/// not close to 1 (the caller names the offending line).
pub fn rotation_from_quaternion_wxyz(w: f64, x: f64, y: f64, z: f64) -> Option<Matrix3<f64>> {
    let q = Quaternion::new(w, x, y, z);
    let n = q.norm();
    if !(0.99..=1.01).contains(&n) {
        return None;
    }
    Some(
        *UnitQuaternion::from_quaternion(q)
            .to_rotation_matrix()
            .matrix(),
    )
}

/// The nearest rotation (Frobenius norm) to an arbitrary 3x3 matrix, by SVD; det forced to +1.
pub fn nearest_rotation(m: &Matrix3<f64>) -> Matrix3<f64> {
    let svd = m.svd(true, true);
    let (u, v_t) = (svd.u.unwrap(), svd.v_t.unwrap());
    let mut d = Matrix3::identity();
    if (u * v_t).determinant() < 0.0 {
        d[(2, 2)] = -1.0;
    }
    u * d * v_t
}

/// Chordal L2 mean of rotations: the nearest rotation to their arithmetic mean.
pub fn mean_rotation(rotations: &[Matrix3<f64>]) -> Option<Matrix3<f64>> {
    if rotations.is_empty() {
        return None;
    }
    let sum: Matrix3<f64> = rotations.iter().sum();
    Some(nearest_rotation(&(sum / rotations.len() as f64)))
}

/// Angle of a rotation, in degrees.
pub fn rotation_angle_deg(rotation: &Matrix3<f64>) -> f64 {
    log_so3(rotation).norm().to_degrees()
}

/// Least-squares rigid alignment (Kabsch/Umeyama without scale): the `a_from_b` that best maps
/// points `in_b[i]` onto `in_a[i]`. `None` for fewer than 3 points or collinear points.
pub fn align_points(in_a: &[Vector3<f64>], in_b: &[Vector3<f64>]) -> Option<Pose> {
    let n = in_a.len();
    if n < 3 || n != in_b.len() {
        return None;
    }
    let mean_a = in_a.iter().sum::<Vector3<f64>>() / n as f64;
    let mean_b = in_b.iter().sum::<Vector3<f64>>() / n as f64;
    let mut cov = Matrix3::zeros();
    for (a, b) in in_a.iter().zip(in_b) {
        cov += (a - mean_a) * (b - mean_b).transpose();
    }
    let rotation = rigid_rotation_of(&cov)?;
    let translation = mean_a - rotation * mean_b;
    Some(pose_from_parts(&rotation, &translation))
}

/// The rotation of a point alignment from its cross-covariance sum (a - mean a)(b - mean b)^T:
/// `None` when its rank is below 2 (all points on one line, or one point), where the rotation
/// about that line is free.
pub fn rigid_rotation_of(cross_covariance: &Matrix3<f64>) -> Option<Matrix3<f64>> {
    let sv = cross_covariance.singular_values();
    if sv[1] <= 1e-9 * sv[0].max(1e-300) {
        return None;
    }
    Some(nearest_rotation(cross_covariance))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn exp_log_roundtrip_including_near_pi() {
        for v in [
            Vector3::new(0.1, -0.2, 0.3),
            Vector3::new(1e-9, 0.0, 0.0),
            Vector3::new(0.0, 3.1, 0.0),
            Vector3::new(2.0, 1.0, -1.5).normalize() * (std::f64::consts::PI - 1e-3),
        ] {
            let back = log_so3(&exp_so3(&v));
            assert!((back - v).norm() < 1e-9, "{v} -> {back}");
        }
    }

    #[test]
    fn left_jacobian_inverse_series_meets_the_closed_form() {
        for theta in [0.0499999, 0.05, 0.0500001] {
            let phi = Vector3::new(2.0, -1.0, 0.5).normalize() * theta;
            let k = skew(&phi);
            let closed = 1.0 / (theta * theta) - (1.0 + theta.cos()) / (2.0 * theta * theta.sin());
            let closed = Matrix3::identity() - 0.5 * k + closed * k * k;
            let d = (left_jacobian_inverse_so3(&phi) - closed).amax();
            assert!(d < 1e-13, "theta {theta}: {d}");
        }
    }

    #[test]
    fn left_jacobian_inverse_matches_finite_difference() {
        let phi = Vector3::new(0.4, -0.7, 1.1);
        let jl_inv = left_jacobian_inverse_so3(&phi);
        let h = 1e-6;
        for k in 0..3 {
            let mut d = Vector3::zeros();
            d[k] = h;
            let plus = log_so3(&(exp_so3(&d) * exp_so3(&phi)));
            let minus = log_so3(&(exp_so3(&-d) * exp_so3(&phi)));
            let numeric = (plus - minus) / (2.0 * h);
            assert!((numeric - jl_inv.column(k)).norm() < 1e-7);
        }
    }

    #[test]
    fn align_points_recovers_a_transform() {
        let truth = pose_from_parts(
            &exp_so3(&Vector3::new(0.3, 0.2, -0.5)),
            &Vector3::new(10.0, -20.0, 5.0),
        );
        let in_b: Vec<_> = [
            [0.0, 0.0, 0.0],
            [100.0, 0.0, 0.0],
            [0.0, 50.0, 0.0],
            [3.0, 4.0, 70.0],
        ]
        .iter()
        .map(|p| Vector3::new(p[0], p[1], p[2]))
        .collect();
        let in_a: Vec<_> = in_b
            .iter()
            .map(|p| truth * nalgebra::Point3::from(*p))
            .map(|p| p.coords)
            .collect();
        let est = align_points(&in_a, &in_b).unwrap();
        assert!((est.to_homogeneous() - truth.to_homogeneous()).norm() < 1e-9);
        let collinear: Vec<_> = (0..5).map(|i| Vector3::new(i as f64, 0.0, 0.0)).collect();
        assert!(align_points(&collinear, &collinear).is_none());
    }

    #[test]
    fn euler_xyz_is_rx_ry_rz() {
        use std::f64::consts::FRAC_PI_2;
        // Quarter turns do not commute: Rx Ry Rz maps x -> Rx(Ry(y)) = Rx(y) = z and
        // y -> Rx(Ry(-x)) = Rx(z) = -y, where the reverse order Rz Ry Rx maps x to -z.
        let r = rotation_from_euler_xyz_intrinsic(FRAC_PI_2, FRAC_PI_2, FRAC_PI_2);
        assert!((r * Vector3::x() - Vector3::z()).norm() < 1e-12, "{r}");
        assert!((r * Vector3::y() + Vector3::y()).norm() < 1e-12, "{r}");
        // General angles: the product of the three elementary rotations in this order, and not
        // the reverse one.
        let (a, b, c) = (0.3, -0.7, 1.1);
        let elementary = |axis: Vector3<f64>, angle: f64| exp_so3(&(axis * angle));
        let rx_ry_rz =
            elementary(Vector3::x(), a) * elementary(Vector3::y(), b) * elementary(Vector3::z(), c);
        let rz_ry_rx =
            elementary(Vector3::z(), c) * elementary(Vector3::y(), b) * elementary(Vector3::x(), a);
        let r = rotation_from_euler_xyz_intrinsic(a, b, c);
        assert!((r - rx_ry_rz).norm() < 1e-12);
        assert!((r - rz_ry_rx).norm() > 0.1);
    }

    #[test]
    fn split_pose_composes_and_applies_like_pose() {
        let a_from_b = pose_from_parts(
            &exp_so3(&Vector3::new(0.3, -0.2, 0.9)),
            &Vector3::new(10.0, 20.0, -5.0),
        );
        let b_from_c = pose_from_parts(
            &exp_so3(&Vector3::new(-1.0, 0.4, 0.1)),
            &Vector3::new(-3.0, 7.0, 11.0),
        );
        let p = Vector3::new(1.0, -2.0, 3.0);
        let split = SplitPose::from_pose(&a_from_b) * SplitPose::from_pose(&b_from_c);
        let expected = a_from_b * b_from_c;
        assert!((split.apply(&p) - (expected * nalgebra::Point3::from(p)).coords).norm() < 1e-12);
        assert!((split.to_pose().to_homogeneous() - expected.to_homogeneous()).norm() < 1e-12);
    }
}
