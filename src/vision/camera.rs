//! The pinhole camera with OpenCV's lens distortion (4, 5, 8, 12 or 14 coefficients:
//! k1 k2 p1 p2 [k3 [k4 k5 k6 [s1 s2 s3 s4 [tau_x tau_y]]]]), its forward projection, the
//! iterative inverse used by the renderer, and the OpenCV FileStorage YAML files
//! (`camera.yaml`) that OpenCV's calibration tools write. Pure; reading and writing a file
//! are the only IO.
#![allow(clippy::neg_cmp_op_on_partial_ord)] // `!(x > 0.0)` is meant: it also rejects NaN.

use std::path::Path;

use nalgebra::{Matrix3, Point2, Vector3};

use super::VisionError;

/// Lens distortion in OpenCV's order. Unused trailing coefficients are zero; `count` is how
/// many the file gave (kept so a written file has the same shape as the one read).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Distortion {
    coefficients: [f64; 14],
    count: usize,
}

impl Distortion {
    /// No distortion (written as five zeros).
    pub fn none() -> Self {
        Distortion {
            coefficients: [0.0; 14],
            count: 5,
        }
    }

    /// From OpenCV's list: 0, 4, 5, 8, 12 or 14 numbers.
    pub fn from_slice(c: &[f64]) -> Result<Self, VisionError> {
        if ![0, 4, 5, 8, 12, 14].contains(&c.len()) {
            return Err(VisionError::Camera(format!(
                "{} distortion coefficients; OpenCV's model has 4, 5, 8, 12 or 14",
                c.len()
            )));
        }
        if let Some(i) = c.iter().position(|v| !v.is_finite()) {
            return Err(VisionError::Camera(format!(
                "distortion coefficient {i} is not a finite number"
            )));
        }
        let mut coefficients = [0.0; 14];
        coefficients[..c.len()].copy_from_slice(c);
        Ok(Distortion {
            coefficients,
            count: if c.is_empty() { 5 } else { c.len() },
        })
    }

    /// The coefficients as OpenCV expects them (length 4, 5, 8, 12 or 14).
    pub fn coefficients(&self) -> &[f64] {
        &self.coefficients[..self.count]
    }

    /// Whether every coefficient is zero.
    pub fn is_zero(&self) -> bool {
        self.coefficients.iter().all(|&c| c == 0.0)
    }

    /// OpenCV's tilted-sensor matrix for tau_x, tau_y (identity when both are zero).
    fn tilt_matrix(&self) -> Matrix3<f64> {
        let (tx, ty) = (self.coefficients[12], self.coefficients[13]);
        if tx == 0.0 && ty == 0.0 {
            return Matrix3::identity();
        }
        let (ctx, stx, cty, sty) = (tx.cos(), tx.sin(), ty.cos(), ty.sin());
        let rot_x = Matrix3::new(1.0, 0.0, 0.0, 0.0, ctx, stx, 0.0, -stx, ctx);
        let rot_y = Matrix3::new(cty, 0.0, -sty, 0.0, 1.0, 0.0, sty, 0.0, cty);
        let rot_xy = rot_y * rot_x;
        let proj_z = Matrix3::new(
            rot_xy[(2, 2)],
            0.0,
            -rot_xy[(0, 2)],
            0.0,
            rot_xy[(2, 2)],
            -rot_xy[(1, 2)],
            0.0,
            0.0,
            1.0,
        );
        proj_z * rot_xy
    }

    /// Radial, tangential and thin-prism part (no tilt) on normalised coordinates.
    fn distort_no_tilt(&self, x: f64, y: f64) -> (f64, f64) {
        let k = &self.coefficients;
        let r2 = x * x + y * y;
        let r4 = r2 * r2;
        let r6 = r4 * r2;
        let radial =
            (1.0 + k[0] * r2 + k[1] * r4 + k[4] * r6) / (1.0 + k[5] * r2 + k[6] * r4 + k[7] * r6);
        let xd =
            x * radial + 2.0 * k[2] * x * y + k[3] * (r2 + 2.0 * x * x) + k[8] * r2 + k[9] * r4;
        let yd =
            y * radial + k[2] * (r2 + 2.0 * y * y) + 2.0 * k[3] * x * y + k[10] * r2 + k[11] * r4;
        (xd, yd)
    }

    /// Ideal normalised coordinates (x/z, y/z) -> distorted normalised coordinates, exactly as
    /// `cv::projectPoints` computes them.
    pub fn distort(&self, x: f64, y: f64) -> (f64, f64) {
        let (xd, yd) = self.distort_no_tilt(x, y);
        if self.coefficients[12] == 0.0 && self.coefficients[13] == 0.0 {
            return (xd, yd);
        }
        let v = self.tilt_matrix() * Vector3::new(xd, yd, 1.0);
        let inv = if v.z != 0.0 { 1.0 / v.z } else { 1.0 };
        (v.x * inv, v.y * inv)
    }

    /// Whether the tilted-sensor coefficients (tau_x, tau_y) are in use.
    pub fn has_tilt(&self) -> bool {
        self.coefficients[12] != 0.0 || self.coefficients[13] != 0.0
    }

    /// The distortion (without tilt) at the normalised point (x, y) and the inverse of its
    /// numerical 2x2 Jacobian, row-major; `None` where the Jacobian is singular.
    fn distorted_and_inverse_jacobian(&self, x: f64, y: f64) -> Option<((f64, f64), [f64; 4])> {
        const H: f64 = 1e-7;
        let (fx, fy) = self.distort_no_tilt(x, y);
        let (ax, ay) = self.distort_no_tilt(x + H, y);
        let (bx, by) = self.distort_no_tilt(x, y + H);
        let (j11, j21, j12, j22) = ((ax - fx) / H, (ay - fy) / H, (bx - fx) / H, (by - fy) / H);
        let det = j11 * j22 - j12 * j21;
        if !det.is_finite() || det.abs() < 1e-12 {
            return None;
        }
        Some(((fx, fy), [j22 / det, -j12 / det, -j21 / det, j11 / det]))
    }

    /// Newton inverse of the non-tilt part started from `guess`, also returning the inverse
    /// Jacobian d(ideal)/d(distorted) (row-major 2x2) at the solution. For the renderer, whose
    /// neighbouring samples give a guess within 1e-3, so one or two steps suffice.
    pub(crate) fn undistort_no_tilt_from(
        &self,
        xd: f64,
        yd: f64,
        guess: (f64, f64),
    ) -> Option<((f64, f64), [f64; 4])> {
        let (mut x, mut y) = guess;
        for _ in 0..30 {
            let ((fx, fy), inv) = self.distorted_and_inverse_jacobian(x, y)?;
            let (ex, ey) = (fx - xd, fy - yd);
            if ex.abs() < 1e-13 && ey.abs() < 1e-13 {
                return Some(((x, y), inv));
            }
            x -= inv[0] * ex + inv[1] * ey;
            y -= inv[2] * ex + inv[3] * ey;
            if !x.is_finite() || !y.is_finite() {
                return None;
            }
        }
        None
    }

    /// Inverse of [`Distortion::distort`] by Newton's method (numerical 2x2 Jacobian), to
    /// 1e-13 in normalised units (far below a thousandth of a pixel). `None` where the model
    /// is not invertible (far outside the calibrated field).
    pub fn undistort(&self, xd: f64, yd: f64) -> Option<(f64, f64)> {
        let (mut tx, mut ty) = (xd, yd);
        if self.coefficients[12] != 0.0 || self.coefficients[13] != 0.0 {
            // The tilt is a homography: invert it exactly first.
            let inv = self.tilt_matrix().try_inverse()?;
            let v = inv * Vector3::new(xd, yd, 1.0);
            if v.z == 0.0 {
                return None;
            }
            tx = v.x / v.z;
            ty = v.y / v.z;
        }
        if self.is_zero() {
            return Some((tx, ty));
        }
        let (mut x, mut y) = (tx, ty);
        for _ in 0..30 {
            let ((fx, fy), inv) = self.distorted_and_inverse_jacobian(x, y)?;
            let (ex, ey) = (fx - tx, fy - ty);
            if ex.abs() < 1e-13 && ey.abs() < 1e-13 {
                return Some((x, y));
            }
            x -= inv[0] * ex + inv[1] * ey;
            y -= inv[2] * ex + inv[3] * ey;
            if !x.is_finite() || !y.is_finite() {
                return None;
            }
        }
        let (fx, fy) = self.distort_no_tilt(x, y);
        ((fx - tx).abs() < 1e-10 && (fy - ty).abs() < 1e-10).then_some((x, y))
    }
}

/// Intrinsics and distortion of one camera at one resolution.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CameraModel {
    pub width_px: u32,
    pub height_px: u32,
    pub fx_px: f64,
    pub fy_px: f64,
    pub cx_px: f64,
    pub cy_px: f64,
    pub distortion: Distortion,
}

impl CameraModel {
    /// A validated camera model.
    pub fn new(
        width_px: u32,
        height_px: u32,
        fx_px: f64,
        fy_px: f64,
        cx_px: f64,
        cy_px: f64,
        distortion: Distortion,
    ) -> Result<Self, VisionError> {
        let cam = CameraModel {
            width_px,
            height_px,
            fx_px,
            fy_px,
            cx_px,
            cy_px,
            distortion,
        };
        cam.validate()?;
        Ok(cam)
    }

    /// Positive finite focal lengths, finite principal point, non-zero image size.
    pub fn validate(&self) -> Result<(), VisionError> {
        if self.width_px == 0 || self.height_px == 0 {
            return Err(VisionError::Camera(format!(
                "image size {}x{} px; both must be positive",
                self.width_px, self.height_px
            )));
        }
        for (name, v) in [("fx", self.fx_px), ("fy", self.fy_px)] {
            if !(v.is_finite() && v > 0.0) {
                return Err(VisionError::Camera(format!(
                    "focal length {name} = {v} px; it must be positive"
                )));
            }
        }
        for (name, v) in [("cx", self.cx_px), ("cy", self.cy_px)] {
            if !v.is_finite() {
                return Err(VisionError::Camera(format!(
                    "principal point {name} = {v} is not a finite number"
                )));
            }
        }
        Ok(())
    }

    /// The 3x3 camera matrix K (px).
    pub fn camera_matrix(&self) -> Matrix3<f64> {
        Matrix3::new(
            self.fx_px, 0.0, self.cx_px, 0.0, self.fy_px, self.cy_px, 0.0, 0.0, 1.0,
        )
    }

    /// Projects a point in the camera frame (mm) to pixels, distortion included, as
    /// `cv::projectPoints` does. `None` for points at or behind the camera plane.
    pub fn project(&self, p_camera_mm: &Vector3<f64>) -> Option<Point2<f64>> {
        if !(p_camera_mm.z > 1e-9) {
            return None;
        }
        let (xd, yd) = self
            .distortion
            .distort(p_camera_mm.x / p_camera_mm.z, p_camera_mm.y / p_camera_mm.z);
        Some(Point2::new(
            self.fx_px * xd + self.cx_px,
            self.fy_px * yd + self.cy_px,
        ))
    }

    /// The viewing ray (camera frame, z = 1) of a pixel position; `None` where the distortion
    /// model cannot be inverted.
    pub fn pixel_to_ray(&self, u_px: f64, v_px: f64) -> Option<Vector3<f64>> {
        let xd = (u_px - self.cx_px) / self.fx_px;
        let yd = (v_px - self.cy_px) / self.fy_px;
        let (x, y) = self.distortion.undistort(xd, yd)?;
        Some(Vector3::new(x, y, 1.0))
    }

    /// Parses the text of an OpenCV FileStorage YAML camera file; `path` only names the file
    /// in error messages.
    pub fn from_yaml_str(text: &str, path: &Path) -> Result<Self, VisionError> {
        let err = |message: String| VisionError::CameraFile {
            path: path.to_path_buf(),
            message,
        };
        let doc = parse_file_storage(text).map_err(err)?;
        let scalar = |key: &str| -> Result<f64, VisionError> {
            match doc.iter().find(|e| e.key == key) {
                Some(Entry {
                    value: Value::Scalar(s),
                    line,
                    ..
                }) => s
                    .trim_matches('"')
                    .parse::<f64>()
                    .map_err(|_| err(format!("line {line}: {key}: '{s}' is not a number"))),
                Some(Entry { line, .. }) => Err(err(format!(
                    "line {line}: {key} must be a number, not a matrix"
                ))),
                None => Err(err(format!("missing '{key}'"))),
            }
        };
        let matrix = |key: &str| -> Result<(usize, usize, Vec<f64>, usize), VisionError> {
            match doc.iter().find(|e| e.key == key) {
                Some(Entry {
                    value: Value::Matrix { rows, cols, data },
                    line,
                    ..
                }) => Ok((*rows, *cols, data.clone(), *line)),
                Some(Entry { line, .. }) => {
                    Err(err(format!("line {line}: {key} is not an !!opencv-matrix")))
                }
                None => Err(err(format!("missing '{key}' (an !!opencv-matrix)"))),
            }
        };
        let size = |key: &str| -> Result<u32, VisionError> {
            let v = scalar(key)?;
            if v.fract() != 0.0 || !(1.0..=1.0e6).contains(&v) {
                return Err(err(format!(
                    "{key} = {v}; it must be a positive whole number of pixels"
                )));
            }
            Ok(v as u32)
        };
        let width_px = size("image_width")?;
        let height_px = size("image_height")?;
        let (rows, cols, k, line) = matrix("camera_matrix")?;
        if rows != 3 || cols != 3 {
            return Err(err(format!(
                "line {line}: camera_matrix is {rows}x{cols}; it must be 3x3"
            )));
        }
        let (fx, fy, cx, cy) = (k[0], k[4], k[2], k[5]);
        if k[1] != 0.0 || k[3] != 0.0 || k[6] != 0.0 || k[7] != 0.0 || k[8] != 1.0 {
            return Err(err(format!(
                "line {line}: camera_matrix must be [fx 0 cx; 0 fy cy; 0 0 1] (no skew); got {k:?}"
            )));
        }
        for (name, v) in [("fx", fx), ("fy", fy)] {
            if !(v > 0.0) {
                return Err(err(format!(
                    "line {line}: camera_matrix focal length {name} = {v}; it must be positive"
                )));
            }
        }
        let distortion = match doc.iter().find(|e| e.key == "distortion_coefficients") {
            None => Distortion::none(),
            Some(_) => {
                let (rows, cols, d, line) = matrix("distortion_coefficients")?;
                if rows != 1 && cols != 1 {
                    return Err(err(format!("line {line}: distortion_coefficients is {rows}x{cols}; it must be one row or one column")));
                }
                Distortion::from_slice(&d).map_err(|e| {
                    err(format!(
                        "line {line}: distortion_coefficients: {}",
                        strip(&e)
                    ))
                })?
            }
        };
        CameraModel::new(width_px, height_px, fx, fy, cx, cy, distortion)
            .map_err(|e| err(strip(&e)))
    }

    /// The std of fx and fy (px) a calibration wrote into the file
    /// (`std_deviations_intrinsics`, OpenCV's order fx, fy, cx, cy, ...), if it has them;
    /// `path` only names the file in error messages.
    pub fn focal_std_from_yaml_str(
        text: &str,
        path: &Path,
    ) -> Result<Option<[f64; 2]>, VisionError> {
        let err = |message: String| VisionError::CameraFile {
            path: path.to_path_buf(),
            message,
        };
        let doc = parse_file_storage(text).map_err(err)?;
        match doc.iter().find(|e| e.key == "std_deviations_intrinsics") {
            None => Ok(None),
            Some(Entry {
                value: Value::Matrix { data, .. },
                line,
                ..
            }) => match data.as_slice() {
                [fx, fy, ..] if fx.is_finite() && fy.is_finite() && *fx > 0.0 && *fy > 0.0 => {
                    Ok(Some([*fx, *fy]))
                }
                _ => Err(err(format!(
                    "line {line}: std_deviations_intrinsics must start with the positive std of fx and fy (px), got {data:?}"
                ))),
            },
            Some(Entry { line, .. }) => Err(err(format!(
                "line {line}: std_deviations_intrinsics is not an !!opencv-matrix"
            ))),
        }
    }

    /// The camera as OpenCV FileStorage YAML, the way `cv::FileStorage` writes it.
    pub fn to_yaml_string(&self) -> String {
        let fmt = |v: f64| format!("{v:e}");
        let k = [
            self.fx_px, 0.0, self.cx_px, 0.0, self.fy_px, self.cy_px, 0.0, 0.0, 1.0,
        ];
        let d = self.distortion.coefficients();
        let join = |v: &[f64]| v.iter().map(|&x| fmt(x)).collect::<Vec<_>>().join(", ");
        format!(
            "%YAML:1.0\n---\nimage_width: {}\nimage_height: {}\ncamera_matrix: !!opencv-matrix\n   rows: 3\n   cols: 3\n   dt: d\n   data: [ {} ]\ndistortion_coefficients: !!opencv-matrix\n   rows: 1\n   cols: {}\n   dt: d\n   data: [ {} ]\n",
            self.width_px,
            self.height_px,
            join(&k),
            d.len(),
            join(d)
        )
    }

    /// [`Self::to_yaml_string`] with what a calibration adds, under the keys OpenCV's own
    /// calibration sample and `calibrateCameraExtended` use: `avg_reprojection_error` (rms, px),
    /// `nr_of_frames` (views) and, when given, `std_deviations_intrinsics` (one column: fx fy
    /// cx cy k1 k2 p1 p2 k3 [k4 k5 k6], the order of OpenCV's output of that name). Readers of
    /// camera files (OpenCV's and cellwatch's) skip keys they do not use.
    pub fn to_yaml_string_with_fit(
        &self,
        rms_px: f64,
        views: usize,
        std: Option<&[f64]>,
    ) -> String {
        let mut text = self.to_yaml_string();
        text.push_str(&format!(
            "avg_reprojection_error: {rms_px:e}\nnr_of_frames: {views}\n"
        ));
        if let Some(std) = std.filter(|s| s.iter().all(|v| v.is_finite())) {
            let data: Vec<String> = std.iter().map(|v| format!("{v:e}")).collect();
            text.push_str(&format!(
                "std_deviations_intrinsics: !!opencv-matrix\n   rows: {}\n   cols: 1\n   dt: d\n   data: [ {} ]\n",
                std.len(),
                data.join(", ")
            ));
        }
        text
    }
}

fn strip(e: &VisionError) -> String {
    match e {
        VisionError::Camera(m) => m.clone(),
        other => other.to_string(),
    }
}

enum Value {
    Scalar(String),
    Matrix {
        rows: usize,
        cols: usize,
        data: Vec<f64>,
    },
}

struct Entry {
    key: String,
    value: Value,
    line: usize,
}

/// The subset of FileStorage YAML that camera files use: top-level `key: scalar` entries and
/// `key: !!opencv-matrix` mappings with rows, cols, dt and a (possibly multi-line) flow list.
fn parse_file_storage(text: &str) -> Result<Vec<Entry>, String> {
    let lines: Vec<&str> = text.lines().collect();
    let first = lines
        .iter()
        .find(|l| !l.trim().is_empty())
        .map(|l| l.trim())
        .unwrap_or("");
    if !first.starts_with("%YAML") {
        return Err(
            "line 1: not an OpenCV FileStorage YAML file (it must start with %YAML:1.0)".into(),
        );
    }
    let mut entries = Vec::new();
    let mut i = 0;
    while i < lines.len() {
        let raw = lines[i];
        let line_no = i + 1;
        i += 1;
        let l = raw.split('#').next().unwrap_or("");
        if l.trim().is_empty() || l.starts_with('%') || l.trim() == "---" || l.trim() == "..." {
            continue;
        }
        if l.starts_with(' ') || l.starts_with('\t') {
            return Err(format!(
                "line {line_no}: unexpected indented line '{}'",
                raw.trim()
            ));
        }
        let (key, rest) = l.split_once(':').ok_or_else(|| {
            format!(
                "line {line_no}: expected 'key: value', got '{}'",
                raw.trim()
            )
        })?;
        let key = key.trim().to_string();
        let rest = rest.trim();
        if rest.starts_with("!!opencv-matrix") {
            let (mut rows, mut cols, mut dt, mut data): (
                Option<usize>,
                Option<usize>,
                Option<String>,
                Option<Vec<f64>>,
            ) = (None, None, None, None);
            while i < lines.len()
                && (lines[i].starts_with(' ')
                    || lines[i].starts_with('\t')
                    || lines[i].trim().is_empty())
            {
                let sub_no = i + 1;
                let s = lines[i].trim();
                i += 1;
                if s.is_empty() {
                    continue;
                }
                let (k, v) = s.split_once(':').ok_or_else(|| {
                    format!("line {sub_no}: {key}: expected 'field: value', got '{s}'")
                })?;
                let v = v.trim();
                match k.trim() {
                    "rows" => {
                        rows = Some(v.parse().map_err(|_| {
                            format!("line {sub_no}: {key}.rows: '{v}' is not a whole number")
                        })?)
                    }
                    "cols" => {
                        cols = Some(v.parse().map_err(|_| {
                            format!("line {sub_no}: {key}.cols: '{v}' is not a whole number")
                        })?)
                    }
                    "dt" => dt = Some(v.to_string()),
                    "data" => {
                        // The flow list may continue over several lines until ']'.
                        let mut buf = v.to_string();
                        while !buf.contains(']') && i < lines.len() {
                            buf.push(' ');
                            buf.push_str(lines[i].trim());
                            i += 1;
                        }
                        let inner = buf
                            .trim()
                            .strip_prefix('[')
                            .and_then(|b| b.split(']').next())
                            .ok_or_else(|| {
                                format!("line {sub_no}: {key}.data must be a list '[ a, b, ... ]'")
                            })?;
                        let mut vals = Vec::new();
                        for tok in inner.split(',').map(str::trim).filter(|t| !t.is_empty()) {
                            let v: f64 = tok.parse().map_err(|_| {
                                format!("line {sub_no}: {key}.data: '{tok}' is not a number")
                            })?;
                            if !v.is_finite() {
                                return Err(format!(
                                    "line {sub_no}: {key}.data: '{tok}' is not a finite number"
                                ));
                            }
                            vals.push(v);
                        }
                        data = Some(vals);
                    }
                    other => {
                        return Err(format!(
                            "line {sub_no}: {key}: unknown matrix field '{other}'"
                        ))
                    }
                }
            }
            let rows = rows.ok_or_else(|| format!("line {line_no}: {key}: missing 'rows'"))?;
            let cols = cols.ok_or_else(|| format!("line {line_no}: {key}: missing 'cols'"))?;
            let data = data.ok_or_else(|| format!("line {line_no}: {key}: missing 'data'"))?;
            match dt.as_deref() {
                Some("d") | Some("f") => {}
                Some(other) => {
                    return Err(format!(
                        "line {line_no}: {key}: dt '{other}' is not a floating-point type (d or f)"
                    ))
                }
                None => return Err(format!("line {line_no}: {key}: missing 'dt'")),
            }
            if rows.checked_mul(cols) != Some(data.len()) {
                return Err(format!(
                    "line {line_no}: {key}: {rows}x{cols} matrix but {} data values",
                    data.len()
                ));
            }
            entries.push(Entry {
                key,
                value: Value::Matrix { rows, cols, data },
                line: line_no,
            });
        } else {
            // Skip nested mappings or sequences of keys cellwatch does not use.
            while i < lines.len() && (lines[i].starts_with(' ') || lines[i].starts_with('\t')) {
                i += 1;
            }
            entries.push(Entry {
                key,
                value: Value::Scalar(rest.to_string()),
                line: line_no,
            });
        }
    }
    Ok(entries)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_focal_std_of_a_camera_file_is_read_when_it_gives_one() {
        let cam =
            CameraModel::new(1280, 720, 900.0, 901.0, 640.0, 360.0, Distortion::none()).unwrap();
        let path = Path::new("camera.yaml");
        let plain = cam.to_yaml_string();
        assert_eq!(
            CameraModel::focal_std_from_yaml_str(&plain, path).unwrap(),
            None
        );
        let with = format!(
            "{plain}std_deviations_intrinsics: !!opencv-matrix\n   rows: 4\n   cols: 1\n   dt: d\n   data: [ 0.25, 0.3, 0.1, 0.1 ]\n"
        );
        assert_eq!(
            CameraModel::focal_std_from_yaml_str(&with, path).unwrap(),
            Some([0.25, 0.3])
        );
        let bad = with.replace("0.25, 0.3", "-1.0, 0.3");
        let e = CameraModel::focal_std_from_yaml_str(&bad, path)
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("std_deviations_intrinsics") && e.contains("camera.yaml"),
            "{e}"
        );
    }

    #[test]
    fn undistort_inverts_distort() {
        let d = Distortion::from_slice(&[
            -0.3, 0.12, 0.001, -0.0005, -0.02, 0.01, 0.002, 0.001, 0.001, -0.0005, 0.0007, 0.0002,
            0.01, -0.02,
        ])
        .unwrap();
        for &(x, y) in &[(0.0, 0.0), (0.3, -0.2), (-0.5, 0.4), (0.6, 0.35)] {
            let (xd, yd) = d.distort(x, y);
            let (bx, by) = d.undistort(xd, yd).unwrap();
            assert!(
                (bx - x).abs() < 1e-10 && (by - y).abs() < 1e-10,
                "{x},{y} -> {bx},{by}"
            );
        }
    }
}
