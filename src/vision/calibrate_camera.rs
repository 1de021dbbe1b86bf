//! OpenCV's `cv::calibrateCamera` on corners of a planar board: the start of cellwatch's own
//! intrinsics adjustment (`crate::calibrate::intrinsics`), and the reference it is compared
//! with in the tests. Zhang's closed form from the views' homographies, then OpenCV's own
//! Levenberg-Marquardt; 5 distortion coefficients, or 8 with the rational model.

use opencv::core::{Mat, MatTraitConst, Point2f, Point3f, Size, TermCriteria, Vector};

use super::camera::{CameraModel, Distortion};
use super::pose::pose_from_mats;
use super::VisionError;
use crate::geometry::Pose;

/// OpenCV's calibration: the camera, one `camera_from_board` per view and its rms (px).
#[derive(Debug, Clone)]
pub struct OpenCvCalibration {
    pub camera: CameraModel,
    pub camera_from_board: Vec<Pose>,
    pub rms_px: f64,
}

/// `cv::calibrateCamera` of views of a planar board: per view, (board point in its plane with
/// z = 0 (mm), pixel) pairs. `rational` adds k4 k5 k6 (CALIB_RATIONAL_MODEL).
pub fn opencv_calibrate_camera(
    views: &[Vec<([f64; 3], [f64; 2])>],
    width_px: u32,
    height_px: u32,
    rational: bool,
) -> Result<OpenCvCalibration, VisionError> {
    let cv = |context: &'static str| move |e: opencv::Error| VisionError::opencv(context, e);
    let mut object: Vector<Vector<Point3f>> = Vector::new();
    let mut image: Vector<Vector<Point2f>> = Vector::new();
    for view in views {
        object.push(
            view.iter()
                .map(|(p, _)| Point3f::new(p[0] as f32, p[1] as f32, p[2] as f32))
                .collect(),
        );
        image.push(
            view.iter()
                .map(|(_, q)| Point2f::new(q[0] as f32, q[1] as f32))
                .collect(),
        );
    }
    let mut k = Mat::default();
    let mut dist = Mat::default();
    let mut rvecs: Vector<Mat> = Vector::new();
    let mut tvecs: Vector<Mat> = Vector::new();
    let flags = if rational {
        opencv::calib3d::CALIB_RATIONAL_MODEL
    } else {
        0
    };
    let criteria = TermCriteria::new(
        opencv::core::TermCriteria_COUNT + opencv::core::TermCriteria_EPS,
        100,
        f64::EPSILON,
    )
    .map_err(cv("TermCriteria"))?;
    let rms_px = opencv::calib3d::calibrate_camera(
        &object,
        &image,
        Size::new(width_px as i32, height_px as i32),
        &mut k,
        &mut dist,
        &mut rvecs,
        &mut tvecs,
        flags,
        criteria,
    )
    .map_err(cv("calibrateCamera"))?;
    let at = |m: &Mat, r: i32, c: i32| -> Result<f64, VisionError> {
        Ok(*m.at_2d::<f64>(r, c).map_err(cv("calibrateCamera"))?)
    };
    let count = if rational { 8 } else { 5 };
    let mut d = Vec::with_capacity(count);
    for i in 0..count {
        d.push(*dist.at::<f64>(i as i32).map_err(cv("calibrateCamera"))?);
    }
    let camera = CameraModel::new(
        width_px,
        height_px,
        at(&k, 0, 0)?,
        at(&k, 1, 1)?,
        at(&k, 0, 2)?,
        at(&k, 1, 2)?,
        Distortion::from_slice(&d)?,
    )?;
    let mut camera_from_board = Vec::with_capacity(views.len());
    for (r, t) in rvecs.iter().zip(tvecs.iter()) {
        camera_from_board.push(pose_from_mats(&r, &t)?);
    }
    Ok(OpenCvCalibration {
        camera,
        camera_from_board,
        rms_px,
    })
}
