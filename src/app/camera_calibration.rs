//! `cellwatch camera calibrate`'s job: a directory of images of one planar board -> the
//! camera's intrinsics. Each image is read and its board's markers detected with the frame
//! pipeline's detector and edge-fit corners (no camera model yet: the lines are fitted on the
//! distorted image); OpenCV's `calibrateCamera` on those corners gives the start, and
//! cellwatch's adjustment (`crate::calibrate::intrinsics`) the result. Then the corners are
//! refined once more with that camera model (the edge fit then follows each side's lens
//! curvature, see `vision::corners`) and the adjustment repeated from its own result.

use std::path::{Path, PathBuf};

use nalgebra::Matrix3;

use crate::calibrate::intrinsics::{
    self, BoardCorner, CameraCalibration, IntrinsicsError, IntrinsicsOptions, Rejected, View,
};
use crate::geometry::{pose_from_parts, Pose};
use crate::vision::calibrate_camera::opencv_calibrate_camera;
use crate::vision::{CameraModel, CornerRefinement, Detector, GreyImage, Rig, VisionError};

/// Markers of the board an image needs to count as a view (one marker alone gives four
/// corners of one small square: a weak pose, no lever on the distortion).
pub const MIN_MARKERS_PER_VIEW: usize = 2;

/// Why the job could not be done; each is bad input (the message names the file).
#[derive(Debug, thiserror::Error)]
pub enum CameraCalibrationError {
    #[error(transparent)]
    Images(#[from] crate::capture::CaptureError),
    #[error(transparent)]
    Vision(#[from] VisionError),
    #[error("{}: the image is {width}x{height} px but {} is {first_width}x{first_height} px: every image must come from the same camera at the same resolution", path.display(), first.display())]
    ImageSize {
        path: PathBuf,
        width: u32,
        height: u32,
        first: PathBuf,
        first_width: u32,
        first_height: u32,
    },
    #[error("board '{board}' is not planar (its markers are not on one plane facing one way): a camera calibration needs a flat board (a grid of `cellwatch rig new ... grid`, the world rig, a ChArUco-style layout)")]
    NotPlanar { board: String },
    #[error("{dir}: {message}")]
    TooFewViews { dir: String, message: String },
    #[error("{0}")]
    Intrinsics(IntrinsicsError),
}

/// The transform that puts a planar board's corners into its own plane (z = 0): origin the
/// first marker's first corner, x along that marker's top edge, z its front normal.
pub fn plane_from_rig(rig: &Rig) -> Pose {
    let m = &rig.markers[0];
    let (x, z) = (m.right(), m.front_normal());
    let y = z.cross(&x);
    let rig_from_plane = Matrix3::from_columns(&[x, y, z]);
    let rotation = rig_from_plane.transpose();
    pose_from_parts(&rotation, &(-(rotation * m.corners_mm[0])))
}

/// Appends one marker's corners (`corners_mm` in the rig, `pixels` where they were seen) as
/// board corners in the board's plane (z = 0), as every view of the board is formed.
pub fn push_board_corners(
    corners: &mut Vec<BoardCorner>,
    corners_mm: &[nalgebra::Vector3<f64>; 4],
    pixels: &[[f64; 2]; 4],
    plane_from_rig: &Pose,
) {
    for (p, q) in corners_mm.iter().zip(pixels) {
        let mut board_mm = (plane_from_rig * nalgebra::Point3::from(*p)).coords;
        board_mm.z = 0.0;
        corners.push(BoardCorner {
            board_mm,
            pixel: *q,
        });
    }
}

/// The board's corners found in `image` by `detector`, in the board's plane (with
/// `require_refined`, only markers whose edge fit succeeded); `Err(reason)` when fewer than
/// [`MIN_MARKERS_PER_VIEW`] such markers were found.
fn view_of(
    detector: &mut Detector,
    image: &GreyImage,
    rig: &Rig,
    plane_from_rig: &Pose,
    name: &str,
    require_refined: bool,
) -> Result<Result<View, String>, VisionError> {
    let detections = detector.detect(image)?;
    let mut corners = Vec::new();
    let (mut markers, mut unrefined) = (0, 0);
    for d in &detections.markers {
        if d.dictionary.opencv_id != rig.dictionary.opencv_id {
            continue;
        }
        let Some(m) = rig.marker(d.id) else { continue };
        // A marker whose edge fit failed (seen nearly edge on, a few px across) keeps
        // OpenCV's whole-pixel corners: 0.4 px rms where the fitted ones give 0.02, so one such
        // marker would weigh more than a view of good ones. It is left out.
        if require_refined && !d.refined {
            unrefined += 1;
            continue;
        }
        markers += 1;
        push_board_corners(&mut corners, &m.corners_mm, &d.corners_px, plane_from_rig);
    }
    if markers < MIN_MARKERS_PER_VIEW {
        let skipped = if unrefined > 0 {
            format!(" ({unrefined} more found whose corners could not be fitted)")
        } else {
            String::new()
        };
        return Ok(Err(format!(
            "{markers} of the board's {} markers found{skipped}; a view needs at least {MIN_MARKERS_PER_VIEW}",
            rig.markers.len()
        )));
    }
    Ok(Ok(View {
        name: name.to_string(),
        corners,
    }))
}

/// The views of a list of images: (path, name) pairs, the rejected images and the image size.
pub type DetectedViews = (Vec<View>, Vec<Rejected>, (u32, u32));

/// Reads and detects every image of `files` ((path, name) pairs, at least one) with the corner
/// refinement given (the edge fit, with `camera` when known; OpenCV's SUBPIX for comparison).
pub fn detect_all(
    files: &[(PathBuf, String)],
    rig: &Rig,
    camera: Option<CameraModel>,
    refinement: CornerRefinement,
    progress: &mut dyn FnMut(usize, usize),
) -> Result<DetectedViews, CameraCalibrationError> {
    let mut detector = Detector::for_rigs(std::slice::from_ref(rig))?;
    detector.set_camera(camera);
    detector.set_refinement(refinement);
    let plane = plane_from_rig(rig);
    let (mut views, mut rejected) = (Vec::new(), Vec::new());
    let mut size: Option<(u32, u32, &Path)> = None;
    let mut image = GreyImage::filled(1, 1, 0);
    progress(0, files.len());
    for (k, (path, name)) in files.iter().enumerate() {
        crate::store::image_file::load_grey_into(path, &mut image)?;
        match size {
            None => size = Some((image.width(), image.height(), path)),
            Some((w, h, first)) if (w, h) != (image.width(), image.height()) => {
                return Err(CameraCalibrationError::ImageSize {
                    path: path.clone(),
                    width: image.width(),
                    height: image.height(),
                    first: first.to_path_buf(),
                    first_width: w,
                    first_height: h,
                })
            }
            Some(_) => {}
        }
        let require_refined = refinement == CornerRefinement::EdgeLines;
        match view_of(&mut detector, &image, rig, &plane, name, require_refined)? {
            Ok(view) => views.push(view),
            Err(reason) => rejected.push(Rejected {
                image: name.clone(),
                reason,
            }),
        }
        progress(k + 1, files.len());
    }
    let (w, h, _) = size.expect("list_images gives at least one file");
    Ok((views, rejected, (w, h)))
}

/// The image files of `dir`, sorted, each with the name it is reported by (its path).
pub fn image_files(dir: &Path) -> Result<Vec<(PathBuf, String)>, CameraCalibrationError> {
    Ok(crate::capture::images::list_images(dir)?
        .into_iter()
        .map(|p| {
            let name = p.display().to_string();
            (p, name)
        })
        .collect())
}

/// The (board point, pixel) pairs OpenCV's calibration takes.
pub fn opencv_points(views: &[View]) -> Vec<Vec<([f64; 3], [f64; 2])>> {
    views
        .iter()
        .map(|v| {
            v.corners
                .iter()
                .map(|c| ([c.board_mm.x, c.board_mm.y, 0.0], c.pixel))
                .collect()
        })
        .collect()
}

/// Calibrates the camera from the images of `dir` showing `rig`. `progress(done, total)` is
/// called per image of each of the two detection rounds.
pub fn calibrate_camera_from_images(
    dir: &Path,
    rig: &Rig,
    options: &IntrinsicsOptions,
    progress: &mut dyn FnMut(usize, usize),
) -> Result<CameraCalibration, CameraCalibrationError> {
    if !rig.is_planar() {
        return Err(CameraCalibrationError::NotPlanar {
            board: rig.name.clone(),
        });
    }
    let files = image_files(dir)?;
    let (views, rejected, (w, h)) =
        detect_all(&files, rig, None, CornerRefinement::EdgeLines, progress)?;
    let too_few = |usable: usize, rejected: &[Rejected]| {
        let mut message = format!(
            "{usable} of {} images show at least {MIN_MARKERS_PER_VIEW} markers of board '{}'; a calibration needs at least {} such views (better {} or more, tilted and spread over the image)",
            files.len(),
            rig.name,
            intrinsics::MIN_VIEWS,
            intrinsics::FEW_VIEWS
        );
        if let Some(r) = rejected.first() {
            message.push_str(&format!(" ({}: {})", r.image, r.reason));
        }
        CameraCalibrationError::TooFewViews {
            dir: dir.display().to_string(),
            message,
        }
    };
    if views.len() < intrinsics::MIN_VIEWS {
        return Err(too_few(views.len(), &rejected));
    }
    let rational = options.model == intrinsics::DistortionModel::Rational;
    let start = opencv_calibrate_camera(&opencv_points(&views), w, h, rational)?;
    // The first round only gives the second its camera model: no held-out check.
    let first_options = IntrinsicsOptions {
        folds: 0,
        ..options.clone()
    };
    let first = intrinsics::calibrate(
        &views,
        &start.camera,
        &start.camera_from_board,
        &first_options,
    )
    .map_err(CameraCalibrationError::Intrinsics)?;

    // Second round: the corners refined with the first round's camera model.
    let (mut views2, rejected2, _) = detect_all(
        &files,
        rig,
        Some(first.camera),
        CornerRefinement::EdgeLines,
        progress,
    )?;
    // A view only the model-aware pass found has no pose to start from: it is left out.
    views2.retain(|v| first.views.iter().any(|f| f.name == v.name));
    if views2.len() < intrinsics::MIN_VIEWS {
        return Err(too_few(views2.len(), &rejected2));
    }
    let poses: Vec<Pose> = views2
        .iter()
        .filter_map(|v| {
            first
                .views
                .iter()
                .find(|f| f.name == v.name)
                .map(|f| f.camera_from_board)
        })
        .collect();
    let calibration = intrinsics::calibrate(&views2, &first.camera, &poses, options)
        .map_err(CameraCalibrationError::Intrinsics)?;
    Ok(CameraCalibration {
        calibration,
        opencv_start: start.camera,
        opencv_rms_px: start.rms_px,
        images: files.len(),
        rejected: rejected2,
        views: views2,
    })
}
