//! The pinhole camera with OpenCV's 5 or 8 distortion coefficients as the adjustment sees it: a
//! parameter vector `[fx, fy, cx, cy, k1, k2, p1, p2, k3 (, k4, k5, k6)]` (px, then unitless),
//! the projection of a point in the camera frame, and its analytic Jacobian with respect to
//! the parameters and the point (checked against finite differences in the tests). The same
//! equations as `cv::projectPoints` and [`crate::vision::CameraModel::project`]. Pure.
#![allow(clippy::neg_cmp_op_on_partial_ord)] // `!(z > 1e-9)` is meant: it also rejects NaN.

use nalgebra::{Matrix2x3, Vector3};

use crate::vision::{CameraModel, Distortion};

/// Which distortion coefficients are estimated.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum DistortionModel {
    /// k1 k2 p1 p2 k3: OpenCV's default.
    Standard,
    /// k1 k2 p1 p2 k3 k4 k5 k6: OpenCV's CALIB_RATIONAL_MODEL (wide-angle lenses).
    Rational,
}

impl DistortionModel {
    /// Distortion coefficients estimated.
    pub fn coefficient_count(self) -> usize {
        match self {
            DistortionModel::Standard => 5,
            DistortionModel::Rational => 8,
        }
    }

    /// Intrinsic parameters estimated (4 of the camera matrix plus the coefficients).
    pub fn parameter_count(self) -> usize {
        4 + self.coefficient_count()
    }

    /// The parameters' names, in the order of the vector (units: `_px` or unitless).
    pub fn names(self) -> &'static [&'static str] {
        &PARAMETER_NAMES[..self.parameter_count()]
    }
}

/// Every intrinsic parameter's name, in the vector's order.
pub const PARAMETER_NAMES: [&str; 12] = [
    "fx_px", "fy_px", "cx_px", "cy_px", "k1", "k2", "p1", "p2", "k3", "k4", "k5", "k6",
];

/// The intrinsic parameters of `camera` for `model` (coefficients beyond the model's dropped,
/// missing ones zero).
pub fn parameters_of(camera: &CameraModel, model: DistortionModel) -> Vec<f64> {
    let mut p = vec![camera.fx_px, camera.fy_px, camera.cx_px, camera.cy_px];
    let d = camera.distortion.coefficients();
    p.extend((0..model.coefficient_count()).map(|i| d.get(i).copied().unwrap_or(0.0)));
    p
}

/// The camera of a parameter vector (length 9 or 12) at this image size.
pub fn camera_of(
    parameters: &[f64],
    width_px: u32,
    height_px: u32,
) -> Result<CameraModel, crate::vision::VisionError> {
    CameraModel::new(
        width_px,
        height_px,
        parameters[0],
        parameters[1],
        parameters[2],
        parameters[3],
        Distortion::from_slice(&parameters[4..])?,
    )
}

/// The pixel of `p_camera_mm`, and when asked the Jacobians d(u, v)/d(parameters) (2 x n, written
/// into the first `parameters.len()` columns of `d_parameters`) and d(u, v)/d(point). `None`
/// for a point at or behind the camera plane.
pub fn project(
    parameters: &[f64],
    p_camera_mm: &Vector3<f64>,
    jacobians: Option<(&mut [[f64; 12]; 2], &mut Matrix2x3<f64>)>,
) -> Option<[f64; 2]> {
    let z = p_camera_mm.z;
    if !(z > 1e-9) {
        return None;
    }
    let (fx, fy) = (parameters[0], parameters[1]);
    let k = |i: usize| parameters.get(4 + i).copied().unwrap_or(0.0);
    let (k1, k2, p1, p2, k3, k4, k5, k6) = (k(0), k(1), k(2), k(3), k(4), k(5), k(6), k(7));
    let (x, y) = (p_camera_mm.x / z, p_camera_mm.y / z);
    let r2 = x * x + y * y;
    let (r4, r6) = (r2 * r2, r2 * r2 * r2);
    let num = 1.0 + k1 * r2 + k2 * r4 + k3 * r6;
    let den = 1.0 + k4 * r2 + k5 * r4 + k6 * r6;
    let radial = num / den;
    let xd = x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x);
    let yd = y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y;
    let uv = [fx * xd + parameters[2], fy * yd + parameters[3]];
    if let Some((d_par, d_point)) = jacobians {
        let n = parameters.len();
        *d_par = [[0.0; 12]; 2];
        d_par[0][0] = xd;
        d_par[0][2] = 1.0;
        d_par[1][1] = yd;
        d_par[1][3] = 1.0;
        // d(xd, yd)/d(coefficient), then scaled by the focal lengths.
        let radial_terms = [r2 / den, r4 / den, r6 / den];
        let rational_terms = [-radial * r2 / den, -radial * r4 / den, -radial * r6 / den];
        let mut dc = [[0.0; 8]; 2];
        for (slot, i) in [(0, 0), (1, 1), (4, 2)] {
            dc[0][slot] = x * radial_terms[i];
            dc[1][slot] = y * radial_terms[i];
        }
        dc[0][2] = 2.0 * x * y;
        dc[1][2] = r2 + 2.0 * y * y;
        dc[0][3] = r2 + 2.0 * x * x;
        dc[1][3] = 2.0 * x * y;
        for i in 0..3 {
            dc[0][5 + i] = x * rational_terms[i];
            dc[1][5 + i] = y * rational_terms[i];
        }
        for j in 0..n - 4 {
            d_par[0][4 + j] = fx * dc[0][j];
            d_par[1][4 + j] = fy * dc[1][j];
        }
        // d(xd, yd)/d(x, y).
        let d_num = k1 + 2.0 * k2 * r2 + 3.0 * k3 * r4;
        let d_den = k4 + 2.0 * k5 * r2 + 3.0 * k6 * r4;
        let d_radial = (d_num * den - num * d_den) / (den * den); // d radial / d r2
        let a11 = radial + 2.0 * x * x * d_radial + 2.0 * p1 * y + 6.0 * p2 * x;
        let a12 = 2.0 * x * y * d_radial + 2.0 * p1 * x + 2.0 * p2 * y;
        let a21 = 2.0 * x * y * d_radial + 2.0 * p1 * x + 2.0 * p2 * y;
        let a22 = radial + 2.0 * y * y * d_radial + 6.0 * p1 * y + 2.0 * p2 * x;
        // d(x, y)/d(point).
        let iz = 1.0 / z;
        let b = Matrix2x3::new(iz, 0.0, -x * iz, 0.0, iz, -y * iz);
        let a = nalgebra::Matrix2::new(fx * a11, fx * a12, fy * a21, fy * a22);
        *d_point = a * b;
    }
    Some(uv)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn matches_the_camera_model_and_finite_differences() {
        let parameters = [
            905.0, 898.0, 641.0, 362.0, -0.21, 0.09, 0.0012, -0.0007, -0.02, 0.03, -0.01, 0.005,
        ];
        for n in [9, 12] {
            let par = &parameters[..n];
            let cam = camera_of(par, 1280, 720).unwrap();
            for p in [
                Vector3::new(120.0, -80.0, 500.0),
                Vector3::new(-300.0, 160.0, 420.0),
                Vector3::new(5.0, 2.0, 900.0),
            ] {
                let mut d_par = [[0.0; 12]; 2];
                let mut d_point = Matrix2x3::zeros();
                let uv = project(par, &p, Some((&mut d_par, &mut d_point))).unwrap();
                let reference = cam.project(&p).unwrap();
                assert!((uv[0] - reference.x).abs() < 1e-9 && (uv[1] - reference.y).abs() < 1e-9);
                for j in 0..n {
                    let h = if j < 4 { 1e-4 } else { 1e-7 };
                    let (mut a, mut b) = (par.to_vec(), par.to_vec());
                    a[j] += h;
                    b[j] -= h;
                    let (ua, ub) = (
                        project(&a, &p, None).unwrap(),
                        project(&b, &p, None).unwrap(),
                    );
                    for r in 0..2 {
                        let numeric = (ua[r] - ub[r]) / (2.0 * h);
                        assert!(
                            (numeric - d_par[r][j]).abs() < 1e-5 * (1.0 + numeric.abs()),
                            "n {n}, parameter {j}, row {r}: {numeric} vs {}",
                            d_par[r][j]
                        );
                    }
                }
                for j in 0..3 {
                    let h = 1e-4;
                    let (mut a, mut b) = (p, p);
                    a[j] += h;
                    b[j] -= h;
                    let (ua, ub) = (
                        project(par, &a, None).unwrap(),
                        project(par, &b, None).unwrap(),
                    );
                    for r in 0..2 {
                        let numeric = (ua[r] - ub[r]) / (2.0 * h);
                        assert!(
                            (numeric - d_point[(r, j)]).abs() < 1e-6 * (1.0 + numeric.abs()),
                            "point {j}, row {r}: {numeric} vs {}",
                            d_point[(r, j)]
                        );
                    }
                }
            }
        }
    }
}
