//! Rig poses: camera_from_rig by PnP over every visible corner of a rig. Initialisation by
//! IPPE (one marker: SOLVEPNP_IPPE_SQUARE; several markers of a planar rig: SOLVEPNP_IPPE),
//! both giving the two solutions of the planar ambiguity, or by SQPNP (non-planar rigs), then
//! Levenberg-Marquardt (`solvePnPRefineLM`) on every corner with the full distortion model.
//!
//! The planar ambiguity is never resolved silently: both refined solutions are kept, the
//! result carries the ratio of their reprojection rms, and `ambiguous` is set when the other
//! solution explains the corners nearly as well ([`PoseOptions`]). A marker whose corners
//! disagree with the rest of its rig (reprojection rms far above the others') is rejected and
//! the pose solved again without it.
//!
//! Per frame nothing is allocated on the Rust heap: the correspondences and candidates live in
//! fixed-capacity lists on the stack (OpenCV's own buffers are OpenCV's business).

use nalgebra::Vector3;
use opencv::core::{Mat, MatTraitConst, Point2d, Point3d, TermCriteria, Vector};

use super::camera::CameraModel;
use super::detect::{Detections, MAX_MARKERS};
use super::rig::Rig;
use super::VisionError;
use crate::geometry::{exp_so3, log_so3, pose_from_parts, rotation_matrix, Pose};

/// Capacity of the per-frame rig pose list.
pub const MAX_RIGS: usize = 16;

/// Corners of one rig in one frame at most (every marker of a frame in one rig).
const MAX_CORNERS: usize = 4 * MAX_MARKERS;
/// Refined solutions of one PnP problem at most (IPPE gives two, SQPNP one).
const MAX_CANDIDATES: usize = 4;

type ObjectPoints = heapless::Vec<Vector3<f64>, MAX_CORNERS>;
type ImagePoints = heapless::Vec<[f64; 2], MAX_CORNERS>;
type MarkerIds = heapless::Vec<u32, MAX_MARKERS>;

/// The thresholds of the pose estimation, with their defaults.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PoseOptions {
    /// The pose is ambiguous when the other planar solution's rms is below this multiple of
    /// the best one's (default 3.0)...
    pub ambiguity_ratio: f64,
    /// ...or within this many px of it (default 0.15 px: noise-free corners give a tiny best
    /// rms, and a large ratio alone would then not mean a clear decision).
    pub ambiguity_margin_px: f64,
    /// A marker is an outlier when, with the pose solved without it, its reprojection rms
    /// exceeds this (default 1.0 px)...
    pub outlier_px: f64,
    /// ...and this multiple of the other markers' rms (default 5.0). Tested for the worst
    /// marker, repeatedly; needs at least 3 markers: with two, neither can be blamed.
    pub outlier_factor: f64,
    /// Levenberg-Marquardt iterations at most (default 20; it stops earlier when a step
    /// changes the pose by less than 1e-10).
    pub lm_iterations: i32,
}

impl Default for PoseOptions {
    fn default() -> Self {
        PoseOptions {
            ambiguity_ratio: 3.0,
            ambiguity_margin_px: 0.15,
            outlier_px: 1.0,
            outlier_factor: 5.0,
            lm_iterations: 20,
        }
    }
}

/// The pose of one rig in one frame.
#[derive(Debug, Clone, PartialEq)]
pub struct RigPose {
    /// Index of the rig in the list given to [`PoseEstimator::estimate`].
    pub rig_index: usize,
    pub camera_from_rig: Pose,
    /// Reprojection rms over the used corners (px).
    pub rms_px: f64,
    /// Ids of the markers used.
    pub markers_used: heapless::Vec<u32, MAX_MARKERS>,
    /// Ids of visible markers rejected as outliers.
    pub markers_rejected: heapless::Vec<u32, MAX_MARKERS>,
    /// The other planar solution's rms divided by the best's (infinite for non-planar rigs or
    /// when both solutions refine to the same pose).
    pub ambiguity_ratio: f64,
    /// True when the other solution is nearly as good: the pose may be the mirrored one.
    pub ambiguous: bool,
    /// The other planar solution, when there is a distinct one.
    pub alternative: Option<Pose>,
    /// Reprojection rms of the alternative (px).
    pub alternative_rms_px: f64,
}

/// The rig poses of one frame.
pub type RigPoses = heapless::Vec<RigPose, MAX_RIGS>;

/// Pose estimation for one camera.
pub struct PoseEstimator {
    camera: CameraModel,
    options: PoseOptions,
    k: Mat,
    dist: Mat,
}

struct Candidate {
    camera_from_rig: Pose,
    rms_px: f64,
}

fn cv(context: &'static str) -> impl Fn(opencv::Error) -> VisionError {
    move |e| VisionError::opencv(context, e)
}

fn rvec_tvec(pose: &Pose) -> Result<(Mat, Mat), VisionError> {
    let r = log_so3(&rotation_matrix(pose));
    let t = pose.translation.vector;
    let rv = Mat::from_slice(&[r.x, r.y, r.z])
        .map_err(cv("Mat"))?
        .reshape(1, 3)
        .map_err(cv("Mat"))?
        .try_clone()
        .map_err(cv("Mat"))?;
    let tv = Mat::from_slice(&[t.x, t.y, t.z])
        .map_err(cv("Mat"))?
        .reshape(1, 3)
        .map_err(cv("Mat"))?
        .try_clone()
        .map_err(cv("Mat"))?;
    Ok((rv, tv))
}

pub(crate) fn pose_from_mats(rvec: &Mat, tvec: &Mat) -> Result<Pose, VisionError> {
    let get = |m: &Mat, i: i32| -> Result<f64, VisionError> {
        if m.depth() == opencv::core::CV_32F {
            Ok(*m.at::<f32>(i).map_err(cv("pose"))? as f64)
        } else {
            Ok(*m.at::<f64>(i).map_err(cv("pose"))?)
        }
    };
    let r = Vector3::new(get(rvec, 0)?, get(rvec, 1)?, get(rvec, 2)?);
    let t = Vector3::new(get(tvec, 0)?, get(tvec, 1)?, get(tvec, 2)?);
    if !(r.iter().all(|v| v.is_finite()) && t.iter().all(|v| v.is_finite())) {
        return Err(VisionError::OpenCv {
            context: "solvePnP",
            message: "non-finite pose".into(),
        });
    }
    Ok(pose_from_parts(&exp_so3(&r), &t))
}

/// OpenCV's `cv::projectPoints` of points given in the camera frame (mm) with this camera's
/// matrix and distortion: the reference `CameraModel::project` is checked against (it must give
/// the same pixels for every distortion model). Allocates; not for the per-frame path.
pub fn opencv_project_points(
    camera: &CameraModel,
    points_camera_mm: &[Vector3<f64>],
) -> Result<Vec<[f64; 2]>, VisionError> {
    let estimator = PoseEstimator::new(camera, PoseOptions::default())?;
    let obj: Vector<Point3d> = points_camera_mm
        .iter()
        .map(|p| Point3d::new(p.x, p.y, p.z))
        .collect();
    let (rvec, tvec) = rvec_tvec(&Pose::identity())?;
    let mut projected: Vector<Point2d> = Vector::new();
    opencv::calib3d::project_points(
        &obj,
        &rvec,
        &tvec,
        &estimator.k,
        &estimator.dist,
        &mut projected,
        &mut opencv::core::no_array(),
        0.0,
    )
    .map_err(cv("projectPoints"))?;
    Ok(projected.iter().map(|q| [q.x, q.y]).collect())
}

/// Whether points lie on one plane (within 1e-3 of their spread, at least 0.01 mm).
fn coplanar(pts: &[Vector3<f64>]) -> bool {
    let n = pts.len() as f64;
    let mean = pts.iter().sum::<Vector3<f64>>() / n;
    let mut cov = nalgebra::Matrix3::zeros();
    for p in pts {
        cov += (p - mean) * (p - mean).transpose();
    }
    let sv = cov.symmetric_eigenvalues();
    let (min, max) = (sv.min().max(0.0), sv.max());
    (min / n).sqrt() <= (1e-3 * (max / n).sqrt()).max(0.01)
}

impl PoseEstimator {
    pub fn new(camera: &CameraModel, options: PoseOptions) -> Result<Self, VisionError> {
        camera.validate()?;
        let k = camera.camera_matrix();
        let kdata: Vec<f64> = (0..3)
            .flat_map(|r| (0..3).map(move |c| k[(r, c)]))
            .collect();
        let k = Mat::from_slice(&kdata)
            .map_err(cv("Mat"))?
            .reshape(1, 3)
            .map_err(cv("Mat"))?
            .try_clone()
            .map_err(cv("Mat"))?;
        let dist = Mat::from_slice(camera.distortion.coefficients())
            .map_err(cv("Mat"))?
            .try_clone()
            .map_err(cv("Mat"))?;
        Ok(PoseEstimator {
            camera: *camera,
            options,
            k,
            dist,
        })
    }

    pub fn camera(&self) -> &CameraModel {
        &self.camera
    }

    /// Reprojection rms (px) of corresponding points under a pose; infinite when a point is
    /// behind the camera.
    fn rms(&self, camera_from_rig: &Pose, obj: &[Vector3<f64>], img: &[[f64; 2]]) -> f64 {
        let mut s = 0.0;
        for (p, q) in obj.iter().zip(img) {
            match self
                .camera
                .project(&(camera_from_rig * nalgebra::Point3::from(*p)).coords)
            {
                Some(u) => s += (u.x - q[0]).powi(2) + (u.y - q[1]).powi(2),
                None => return f64::INFINITY,
            }
        }
        (s / obj.len() as f64).sqrt()
    }

    fn refine(
        &self,
        obj: &Vector<Point3d>,
        img: &Vector<Point2d>,
        init: &Pose,
    ) -> Result<Pose, VisionError> {
        let (mut rv, mut tv) = rvec_tvec(init)?;
        let crit = TermCriteria::new(
            opencv::core::TermCriteria_COUNT + opencv::core::TermCriteria_EPS,
            self.options.lm_iterations,
            1e-10,
        )
        .map_err(cv("TermCriteria"))?;
        opencv::calib3d::solve_pnp_refine_lm(obj, img, &self.k, &self.dist, &mut rv, &mut tv, crit)
            .map_err(cv("solvePnPRefineLM"))?;
        pose_from_mats(&rv, &tv)
    }

    fn generic(
        &self,
        obj: &Vector<Point3d>,
        img: &Vector<Point2d>,
        method: opencv::calib3d::SolvePnPMethod,
    ) -> Result<heapless::Vec<Pose, MAX_CANDIDATES>, VisionError> {
        let mut rvecs: Vector<Mat> = Vector::new();
        let mut tvecs: Vector<Mat> = Vector::new();
        let mut err = Mat::default();
        let n = opencv::calib3d::solve_pnp_generic(
            obj,
            img,
            &self.k,
            &self.dist,
            &mut rvecs,
            &mut tvecs,
            false,
            method,
            &opencv::core::no_array(),
            &opencv::core::no_array(),
            &mut err,
        )
        .map_err(cv("solvePnPGeneric"))?;
        let mut out = heapless::Vec::new();
        for i in 0..(n.max(0) as usize).min(rvecs.len()).min(MAX_CANDIDATES) {
            let _ = out.push(pose_from_mats(
                &rvecs.get(i).map_err(cv("pose"))?,
                &tvecs.get(i).map_err(cv("pose"))?,
            )?);
        }
        Ok(out)
    }

    /// All refined candidate poses (best first) for one set of correspondences.
    fn solve(
        &self,
        rig: &Rig,
        ids: &[u32],
        obj: &[Vector3<f64>],
        img: &[[f64; 2]],
    ) -> Result<heapless::Vec<Candidate, MAX_CANDIDATES>, VisionError> {
        let ov: Vector<Point3d> = obj.iter().map(|p| Point3d::new(p.x, p.y, p.z)).collect();
        let iv: Vector<Point2d> = img.iter().map(|q| Point2d::new(q[0], q[1])).collect();
        let inits: heapless::Vec<Pose, MAX_CANDIDATES> = if ids.len() == 1 {
            // IPPE_SQUARE wants the canonical square in the marker's own frame (x right, y up,
            // z out of the front, origin at the centre); its poses are then moved to the rig.
            let m = rig.marker(ids[0]).expect("id taken from the rig");
            let h = m.side_mm() / 2.0;
            let local: Vector<Point3d> = [(-h, h), (h, h), (h, -h), (-h, -h)]
                .iter()
                .map(|&(x, y)| Point3d::new(x, y, 0.0))
                .collect();
            let rot = nalgebra::Matrix3::from_columns(&[m.right(), m.up(), m.front_normal()]);
            let rig_from_marker =
                pose_from_parts(&crate::geometry::nearest_rotation(&rot), &m.centre_mm());
            let mut poses = self.generic(
                &local,
                &iv,
                opencv::calib3d::SolvePnPMethod::SOLVEPNP_IPPE_SQUARE,
            )?;
            for camera_from_marker in poses.iter_mut() {
                *camera_from_marker *= rig_from_marker.inverse();
            }
            poses
        } else if coplanar(obj) {
            self.generic(&ov, &iv, opencv::calib3d::SolvePnPMethod::SOLVEPNP_IPPE)?
        } else {
            self.generic(&ov, &iv, opencv::calib3d::SolvePnPMethod::SOLVEPNP_SQPNP)?
        };
        let mut out: heapless::Vec<Candidate, MAX_CANDIDATES> = heapless::Vec::new();
        for init in inits {
            let refined = self.refine(&ov, &iv, &init).unwrap_or(init);
            let rms_px = self.rms(&refined, obj, img);
            if !rms_px.is_finite() {
                continue;
            }
            // Two initialisations that refine to the same minimum are one solution.
            let same = out.iter().any(|c| {
                let d = c.camera_from_rig.inverse() * refined;
                d.translation.vector.norm() < 0.01 && d.rotation.angle() < 1e-4
            });
            if !same {
                let _ = out.push(Candidate {
                    camera_from_rig: refined,
                    rms_px,
                });
            }
        }
        // At most a handful: an unstable sort needs no buffer.
        out.sort_unstable_by(|a, b| a.rms_px.total_cmp(&b.rms_px));
        Ok(out)
    }

    /// The pose of every rig with at least one detected marker. A rig whose solve fails
    /// (degenerate corners) is left out of the list rather than failing the frame.
    pub fn estimate(&self, rigs: &[Rig], detections: &Detections) -> RigPoses {
        let mut out = RigPoses::new();
        for (rig_index, rig) in rigs.iter().enumerate() {
            if let Some(p) = self.estimate_rig(rig_index, rig, detections) {
                if out.push(p).is_err() {
                    break;
                }
            }
        }
        out
    }

    /// The pose of one rig from the detections of a frame, `None` when none of its markers is
    /// visible or the solve fails.
    pub fn estimate_rig(
        &self,
        rig_index: usize,
        rig: &Rig,
        detections: &Detections,
    ) -> Option<RigPose> {
        let mut ids = MarkerIds::new();
        let mut rejected = MarkerIds::new();
        for d in &detections.markers {
            if d.dictionary == rig.dictionary && rig.marker(d.id).is_some() && !ids.contains(&d.id)
            {
                let _ = ids.push(d.id);
            }
        }
        if ids.is_empty() {
            return None;
        }
        let mut obj = ObjectPoints::new();
        let mut img = ImagePoints::new();
        loop {
            obj.clear();
            img.clear();
            for id in &ids {
                let m = rig.marker(*id)?;
                let d = detections
                    .markers
                    .iter()
                    .find(|d| d.dictionary == rig.dictionary && d.id == *id)?;
                obj.extend_from_slice(&m.corners_mm).ok()?;
                img.extend_from_slice(&d.corners_px).ok()?;
            }
            let cands = self.solve(rig, &ids, &obj, &img).ok()?;
            let best = cands.first()?;
            if ids.len() >= 3 {
                // Leave-one-out test of the worst marker: solved without it, does the rest fit
                // well while it is far off? A single bad marker drags a joint fit, so its own
                // residual there understates how wrong it is.
                let per = |k: usize| {
                    self.rms(
                        &best.camera_from_rig,
                        &obj[4 * k..4 * k + 4],
                        &img[4 * k..4 * k + 4],
                    )
                };
                let (worst, worst_rms) = (0..ids.len())
                    .map(|k| (k, per(k)))
                    .max_by(|a, b| a.1.total_cmp(&b.1))?;
                if worst_rms > self.options.outlier_px / self.options.outlier_factor.max(1.0) {
                    let mut rest_ids = ids.clone();
                    rest_ids.remove(worst);
                    let mut rest_obj = ObjectPoints::new();
                    let mut rest_img = ImagePoints::new();
                    for k in (0..ids.len()).filter(|&k| k != worst) {
                        rest_obj.extend_from_slice(&obj[4 * k..4 * k + 4]).ok()?;
                        rest_img.extend_from_slice(&img[4 * k..4 * k + 4]).ok()?;
                    }
                    if let Some(rest) = self
                        .solve(rig, &rest_ids, &rest_obj, &rest_img)
                        .ok()
                        .and_then(|c| c.into_iter().next())
                    {
                        let predicted = self.rms(
                            &rest.camera_from_rig,
                            &obj[4 * worst..4 * worst + 4],
                            &img[4 * worst..4 * worst + 4],
                        );
                        if predicted > self.options.outlier_px
                            && predicted > self.options.outlier_factor * rest.rms_px.max(0.02)
                        {
                            let _ = rejected.push(ids.remove(worst));
                            continue;
                        }
                    }
                }
            }
            let (alternative, alternative_rms_px) = match cands.get(1) {
                Some(c) => (Some(c.camera_from_rig), c.rms_px),
                None => (None, f64::INFINITY),
            };
            let ambiguity_ratio = alternative_rms_px / best.rms_px.max(1e-12);
            let ambiguous = alternative.is_some()
                && (ambiguity_ratio < self.options.ambiguity_ratio
                    || alternative_rms_px - best.rms_px < self.options.ambiguity_margin_px);
            return Some(RigPose {
                rig_index,
                camera_from_rig: best.camera_from_rig,
                rms_px: best.rms_px,
                markers_used: ids,
                markers_rejected: rejected,
                ambiguity_ratio,
                ambiguous,
                alternative,
                alternative_rms_px,
            });
        }
    }
}
