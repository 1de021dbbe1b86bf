//! A camera's intrinsics from views of a planar board (`cellwatch camera calibrate`): from a
//! start (OpenCV's `calibrateCamera` on the same corners, made by the caller), one adjustment
//! of fx, fy, cx, cy, OpenCV's 5 (or, rational, 8) distortion coefficients and every view's
//! `camera_from_board` over every corner ([`adjust`], on the shared LM loop), then what a
//! user needs to trust it: per-parameter standard deviations (J^T W J and the residual
//! variance; "not determined" without the degrees of freedom), the reprojection rms overall and
//! per view, a k-fold held-out reprojection over views ([`held_out`]), and findings in words
//! (the image's coverage by corners, the board's tilt and the focal length's correlation with
//! distance, too few views).
//!
//! Pure: the images are read and detected by the caller (`crate::app::camera_calibration`),
//! which also gives the board's corners in its own plane (z = 0).

pub mod adjust;
pub mod held_out;
pub mod model;
pub mod view_picker;

use nalgebra::{DMatrix, Vector3};

use crate::geometry::{rotation_matrix, Pose};
use crate::solve::lm::LmOptions;
use crate::solve::stats::{Covariance, Redundancy};
use crate::solve::{RobustLoss, Termination};
use crate::vision::CameraModel;
pub use model::DistortionModel;

/// One corner of the board: where it is on the board (mm, z = 0 on a planar board) and where
/// it was detected (px).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BoardCorner {
    pub board_mm: Vector3<f64>,
    pub pixel: [f64; 2],
}

/// The corners of the board found in one image.
#[derive(Debug, Clone, PartialEq)]
pub struct View {
    /// The image, as the user named it.
    pub name: String,
    pub corners: Vec<BoardCorner>,
}

/// Options of the calibration, with their defaults.
#[derive(Debug, Clone)]
pub struct IntrinsicsOptions {
    /// Distortion coefficients estimated (default 5: k1 k2 p1 p2 k3).
    pub model: DistortionModel,
    /// Robust loss on each corner's residual norm (default Huber at 1 px; `scale_mm` holds px).
    pub loss: RobustLoss,
    pub lm: LmOptions,
    /// Folds of the held-out check over views (default 5; 0 skips it).
    pub folds: usize,
}

impl Default for IntrinsicsOptions {
    fn default() -> Self {
        IntrinsicsOptions {
            model: DistortionModel::Standard,
            loss: RobustLoss::Huber { scale_mm: 1.0 },
            lm: LmOptions {
                max_iterations: 200,
                ..LmOptions::default()
            },
            folds: 5,
        }
    }
}

/// Fewest views a calibration is attempted from: with fewer, the intrinsics and the poses are
/// not separable (OpenCV needs 3 views of a planar board for its closed-form start).
pub const MIN_VIEWS: usize = 4;
/// Views below which a finding says to take more (OpenCV's tutorials ask for 10 to 20).
pub const FEW_VIEWS: usize = 10;
/// The image is cut into this many cells (columns, rows) to measure the corners' coverage.
pub const COVERAGE_GRID: (usize, usize) = (8, 6);
/// Below this share of the grid's cells holding a corner, a finding: the distortion is
/// extrapolated where no corner was.
pub const MIN_COVERAGE_PCT: f64 = 60.0;
/// Below this share of the way from the image centre to its corners reached by a corner, the
/// same finding: the radial terms are fitted on the centre only.
pub const MIN_RADIUS_PCT: f64 = 85.0;
/// Views whose board tilts less than this from square on give the focal length no lever.
pub const MIN_TILT_DEG: f64 = 20.0;
/// A correlation of fx with a view's distance beyond this gets a finding.
pub const MAX_FOCAL_DISTANCE_CORRELATION: f64 = 0.95;

/// Why no calibration could be made.
#[derive(Debug, thiserror::Error)]
pub enum IntrinsicsError {
    #[error("{usable} usable views; a calibration needs at least {needed} (better {FEW_VIEWS} or more, tilted and spread over the image)")]
    TooFewViews { usable: usize, needed: usize },
    #[error("the start has {poses} poses for {views} views")]
    BadStart { poses: usize, views: usize },
    #[error("the adjustment put the board behind the camera in view {view}")]
    BehindCamera { view: String },
    #[error("the adjustment left the camera model's valid range: {0}")]
    BadEstimate(String),
}

/// Where the views' corners fell in the image.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Coverage {
    /// Share of the [`COVERAGE_GRID`] cells holding at least one corner, %.
    pub cells_pct: f64,
    /// The farthest corner from the image centre, as a share of the half diagonal, %.
    pub radius_pct: f64,
}

/// One view's part of the result.
#[derive(Debug, Clone, PartialEq)]
pub struct ViewFit {
    pub name: String,
    pub corners: usize,
    pub rms_px: f64,
    /// Angle between the board's normal and the optical axis, deg.
    pub tilt_deg: f64,
    /// Distance of the board's origin from the camera, mm.
    pub distance_mm: f64,
    pub camera_from_board: Pose,
}

/// The calibration with its statistics and findings.
#[derive(Debug, Clone)]
pub struct IntrinsicsCalibration {
    pub camera: CameraModel,
    pub model: DistortionModel,
    /// The estimated parameters in [`DistortionModel::names`] order, with their 1-sigma
    /// standard deviations (`None`: not determined).
    pub parameters: Vec<f64>,
    pub std: Vec<Option<f64>>,
    /// Correlations of the intrinsic parameters (marginal over the poses).
    pub correlation: DMatrix<f64>,
    pub condition_number: f64,
    pub rms_px: f64,
    pub corners: usize,
    pub views: Vec<ViewFit>,
    pub termination: Termination,
    pub iterations: usize,
    pub coverage: Coverage,
    /// The largest |correlation| of fx with a view's distance (the z of its translation).
    pub focal_distance_correlation: Option<f64>,
    pub held_out: Option<held_out::HeldOutViews>,
    pub findings: Vec<String>,
}

impl IntrinsicsCalibration {
    pub fn converged(&self) -> bool {
        self.termination.converged()
    }
}

/// An image that gave no view, with the reason.
#[derive(Debug, Clone, PartialEq)]
pub struct Rejected {
    pub image: String,
    pub reason: String,
}

/// The result of a calibration from images (`crate::app::camera_calibration`).
#[derive(Debug, Clone)]
pub struct CameraCalibration {
    pub calibration: IntrinsicsCalibration,
    /// OpenCV's `calibrateCamera` on the first round's corners: the start.
    pub opencv_start: CameraModel,
    pub opencv_rms_px: f64,
    pub images: usize,
    pub rejected: Vec<Rejected>,
    /// The views (their corners) of the final adjustment.
    pub views: Vec<View>,
}

/// Coverage of a `width_px` x `height_px` image by the views' corners.
pub fn coverage(views: &[View], width_px: u32, height_px: u32) -> Coverage {
    let (cols, rows) = COVERAGE_GRID;
    let mut hit = vec![false; cols * rows];
    let (w, h) = (width_px as f64, height_px as f64);
    let (cx, cy) = ((w - 1.0) / 2.0, (h - 1.0) / 2.0);
    let half_diagonal = (cx * cx + cy * cy).sqrt().max(1.0);
    let mut radius: f64 = 0.0;
    for c in views.iter().flat_map(|v| &v.corners) {
        let [u, v] = c.pixel;
        let i = ((u + 0.5) / w * cols as f64)
            .floor()
            .clamp(0.0, cols as f64 - 1.0) as usize;
        let j = ((v + 0.5) / h * rows as f64)
            .floor()
            .clamp(0.0, rows as f64 - 1.0) as usize;
        hit[j * cols + i] = true;
        radius = radius.max(((u - cx).powi(2) + (v - cy).powi(2)).sqrt());
    }
    Coverage {
        cells_pct: 100.0 * hit.iter().filter(|&&b| b).count() as f64 / hit.len() as f64,
        radius_pct: 100.0 * radius / half_diagonal,
    }
}

/// The calibration of `views` from `start` (a camera and one `camera_from_board` per view).
pub fn calibrate(
    views: &[View],
    start_camera: &CameraModel,
    start_camera_from_board: &[Pose],
    options: &IntrinsicsOptions,
) -> Result<IntrinsicsCalibration, IntrinsicsError> {
    if views.len() < MIN_VIEWS {
        return Err(IntrinsicsError::TooFewViews {
            usable: views.len(),
            needed: MIN_VIEWS,
        });
    }
    if start_camera_from_board.len() != views.len() {
        return Err(IntrinsicsError::BadStart {
            poses: start_camera_from_board.len(),
            views: views.len(),
        });
    }
    let behind = |e: adjust::BehindCamera| IntrinsicsError::BehindCamera {
        view: views[e.view].name.clone(),
    };
    let model = options.model;
    let problem = adjust::Adjustment::new(views, model, false, options.loss);
    let start = adjust::State {
        parameters: model::parameters_of(start_camera, model),
        camera_from_board: start_camera_from_board.to_vec(),
    };
    let fit = adjust::adjust(&problem, start, &options.lm).map_err(behind)?;
    let ni = model.parameter_count();
    let n = fit.information.nrows();
    let camera = model::camera_of(
        &fit.state.parameters,
        start_camera.width_px,
        start_camera.height_px,
    )
    .map_err(|e| IntrinsicsError::BadEstimate(e.to_string()))?;

    // Statistics: the intrinsics' information with the poses marginalised out (the Schur
    // complement), the residual variance over m - n degrees of freedom.
    let info = &fit.information;
    let a = info.view((0, 0), (ni, ni)).into_owned();
    let b = info.view((0, ni), (ni, n - ni)).into_owned();
    let c = info.view((ni, ni), (n - ni, n - ni)).into_owned();
    let schur = match c.clone().cholesky() {
        Some(chol) => &a - &b * chol.solve(&b.transpose()),
        None => a.clone(),
    };
    let mut covariance = Covariance::from_normal_matrix(
        model.names().to_vec(),
        &schur,
        fit.weighted_ss_px2,
        fit.residual_count.saturating_sub(n - ni),
    );
    let enough = covariance.require_redundancy(Redundancy {
        stops: fit.residual_count / 2,
        equations_per_stop: 2,
        unknowns: n,
    });
    let std: Vec<Option<f64>> = (0..ni).map(|i| covariance.std(i)).collect();
    let focal_distance_correlation = info.clone().try_inverse().map(|inv| {
        (0..views.len())
            .map(|v| {
                let z = ni + 6 * v + 2;
                let d = (inv[(0, 0)] * inv[(z, z)]).sqrt();
                if d > 0.0 {
                    (inv[(0, z)] / d).abs()
                } else {
                    0.0
                }
            })
            .fold(0.0, f64::max)
    });

    let residuals = problem.residuals_px(&fit.state).map_err(behind)?;
    let mut total = (0.0, 0usize);
    let view_fits: Vec<ViewFit> = views
        .iter()
        .zip(&residuals)
        .zip(&fit.state.camera_from_board)
        .map(|((view, r), pose)| {
            let ss: f64 = r.iter().map(|e| e[0] * e[0] + e[1] * e[1]).sum();
            total = (total.0 + ss, total.1 + r.len());
            let normal = rotation_matrix(pose) * Vector3::z();
            ViewFit {
                name: view.name.clone(),
                corners: r.len(),
                rms_px: (ss / r.len().max(1) as f64).sqrt(),
                tilt_deg: normal.z.abs().clamp(0.0, 1.0).acos().to_degrees(),
                distance_mm: pose.translation.vector.norm(),
                camera_from_board: *pose,
            }
        })
        .collect();
    let rms_px = (total.0 / total.1.max(1) as f64).sqrt();
    let coverage = coverage(views, camera.width_px, camera.height_px);
    let held_out = held_out::held_out(views, &fit.state, options);

    let mut result = IntrinsicsCalibration {
        camera,
        model,
        parameters: fit.state.parameters.clone(),
        std,
        correlation: covariance.correlation.clone(),
        condition_number: covariance.condition_number,
        rms_px,
        corners: total.1,
        views: view_fits,
        termination: fit.termination,
        iterations: fit.iterations,
        coverage,
        focal_distance_correlation,
        held_out,
        findings: Vec::new(),
    };
    result.findings = findings(&result, enough, covariance.redundancy, options);
    Ok(result)
}

/// The findings in words, most important first.
fn findings(
    c: &IntrinsicsCalibration,
    enough: bool,
    redundancy: Option<Redundancy>,
    options: &IntrinsicsOptions,
) -> Vec<String> {
    let mut out = Vec::new();
    if !c.converged() {
        out.push(format!(
            "the adjustment did not converge ({}): do not use this camera file",
            c.termination.describe()
        ));
    }
    if c.views.len() < FEW_VIEWS {
        out.push(format!(
            "only {} views: take at least {FEW_VIEWS} (15 to 25 for the distortion), the board \
             tilted differently in each and spread over the whole image",
            c.views.len()
        ));
    }
    let cov = c.coverage;
    if cov.cells_pct < MIN_COVERAGE_PCT || cov.radius_pct < MIN_RADIUS_PCT {
        out.push(format!(
            "the corners covered {:.0} % of the image ({} x {} cells holding a corner) and \
             reached {:.0} % of the way from its centre to its corners: the distortion is \
             extrapolated at the edges; add views with the board near the image's edges and \
             corners",
            cov.cells_pct, COVERAGE_GRID.0, COVERAGE_GRID.1, cov.radius_pct
        ));
    }
    let max_tilt = c.views.iter().map(|v| v.tilt_deg).fold(0.0, f64::max);
    let corr = c.focal_distance_correlation.unwrap_or(1.0);
    if max_tilt < MIN_TILT_DEG || corr > MAX_FOCAL_DISTANCE_CORRELATION {
        out.push(format!(
            "too little tilt: the board is at most {max_tilt:.0} deg from square on, so the \
             focal length and the distance trade (correlation of fx with a view's distance up \
             to {corr:.3}); add views with the board tilted 30 to 50 deg about different axes"
        ));
    }
    if !enough {
        if let Some(r) = redundancy {
            out.push(format!(
                "too few corners to tell how well the data fits: {} equations for {} unknowns; \
                 every standard deviation is not determined",
                r.stops * r.equations_per_stop,
                r.unknowns
            ));
        }
    }
    if c.rms_px > 1.0 {
        out.push(format!(
            "the reprojection rms is {:.2} px, more than 1 px: a board that is not flat, the \
             wrong board (marker sizes) or blurred images",
            c.rms_px
        ));
    }
    let mut rms: Vec<f64> = c.views.iter().map(|v| v.rms_px).collect();
    rms.sort_by(f64::total_cmp);
    let median = rms[rms.len() / 2];
    for v in &c.views {
        if v.rms_px > 3.0 * median && v.rms_px > 0.2 {
            out.push(format!(
                "view {} fits {:.1} times worse than the median view ({:.3} px against {:.3} px): \
                 motion blur, a bent board or a wrong detection; consider leaving it out",
                v.name,
                v.rms_px / median,
                v.rms_px,
                median
            ));
        }
    }
    match &c.held_out {
        Some(h) if h.rms_px > 2.0 * c.rms_px && h.rms_px > 0.1 => out.push(format!(
            "views left out of the fit reproject with {:.3} px rms, {:.1} times the fit's own: \
             the intrinsics depend on which views are used; add views",
            h.rms_px,
            h.rms_px / c.rms_px.max(1e-12)
        )),
        None if options.folds > 0 => out.push(format!(
            "no held-out check: it needs at least {} views",
            MIN_VIEWS + 1
        )),
        _ => {}
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::{exp_so3, pose_from_parts};
    use crate::vision::Distortion;
    use rand::{Rng, SeedableRng};

    fn truth() -> CameraModel {
        CameraModel::new(
            1280,
            720,
            900.0,
            905.0,
            642.0,
            358.0,
            Distortion::from_slice(&[-0.2, 0.07, 0.0007, -0.0004, -0.01]).unwrap(),
        )
        .unwrap()
    }

    /// Views of a 9 x 6 grid of points 40 mm apart at 300 to 450 mm, tilted up to `tilt_deg`,
    /// with corner noise.
    fn views(tilt_deg: f64, count: usize, noise_px: f64) -> (Vec<View>, Vec<Pose>) {
        let camera = truth();
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        let noise = rand_distr::Normal::new(0.0, noise_px).unwrap();
        let (mut out, mut poses) = (Vec::new(), Vec::new());
        while out.len() < count {
            let t = tilt_deg.to_radians();
            let w = nalgebra::Vector3::new(
                std::f64::consts::PI + rng.gen_range(-t..=t),
                rng.gen_range(-t..=t),
                rng.gen_range(-0.3..0.3),
            );
            let pose = pose_from_parts(
                &exp_so3(&w),
                &nalgebra::Vector3::new(
                    rng.gen_range(-100.0..100.0),
                    rng.gen_range(-50.0..50.0),
                    rng.gen_range(300.0..450.0),
                ),
            );
            let mut corners = Vec::new();
            for i in 0..9 {
                for j in 0..6 {
                    let board_mm = nalgebra::Vector3::new(
                        i as f64 * 40.0 - 160.0,
                        j as f64 * 40.0 - 100.0,
                        0.0,
                    );
                    let p = (pose * nalgebra::Point3::from(board_mm)).coords;
                    let Some(q) = camera.project(&p) else {
                        continue;
                    };
                    if q.x < 0.0 || q.y < 0.0 || q.x > 1279.0 || q.y > 719.0 {
                        continue;
                    }
                    corners.push(BoardCorner {
                        board_mm,
                        pixel: [q.x + rng.sample(noise), q.y + rng.sample(noise)],
                    });
                }
            }
            if corners.len() == 54 {
                out.push(View {
                    name: format!("v{}", out.len()),
                    corners,
                });
                poses.push(pose);
            }
        }
        (out, poses)
    }

    /// A start away from the truth: 3 % on the focal lengths, 15 px on the principal point, no
    /// distortion, the poses moved by 10 mm.
    fn start(poses: &[Pose]) -> (CameraModel, Vec<Pose>) {
        let t = truth();
        let camera = CameraModel::new(
            1280,
            720,
            t.fx_px * 1.03,
            t.fy_px * 0.97,
            t.cx_px + 15.0,
            t.cy_px - 10.0,
            Distortion::none(),
        )
        .unwrap();
        let moved = poses
            .iter()
            .map(|p| {
                let mut q = *p;
                q.translation.vector += nalgebra::Vector3::new(10.0, -5.0, 10.0);
                q
            })
            .collect();
        (camera, moved)
    }

    #[test]
    fn recovers_the_truth_from_a_distant_start_with_honest_std() {
        let (views, poses) = views(50.0, 15, 0.05);
        let (camera, moved) = start(&poses);
        let c = calibrate(&views, &camera, &moved, &IntrinsicsOptions::default()).unwrap();
        assert!(c.converged(), "{:?}", c.termination);
        let t = model::parameters_of(&truth(), DistortionModel::Standard);
        for (i, name) in DistortionModel::Standard.names().iter().enumerate() {
            let std = c.std[i].expect("determined");
            let error = (c.parameters[i] - t[i]).abs();
            assert!(error < 5.0 * std, "{name}: error {error:e}, std {std:e}");
        }
        assert!(
            (c.rms_px - 0.05 * 2f64.sqrt()).abs() < 0.01,
            "rms {}",
            c.rms_px
        );
        let held = c.held_out.as_ref().unwrap();
        assert_eq!(held.folds.len(), 5);
        assert!(
            held.rms_px > c.rms_px && held.rms_px < 1.5 * c.rms_px,
            "{held:?}"
        );
        assert!(
            c.findings.iter().all(|f| !f.contains("tilt")),
            "{:?}",
            c.findings
        );
    }

    #[test]
    fn square_on_views_are_reported_as_focal_length_trading_with_distance() {
        let (views, poses) = views(1.0, 12, 0.05);
        let (camera, moved) = start(&poses);
        let c = calibrate(&views, &camera, &moved, &IntrinsicsOptions::default()).unwrap();
        let corr = c.focal_distance_correlation.unwrap();
        assert!(corr > MAX_FOCAL_DISTANCE_CORRELATION, "{corr}");
        assert!(
            c.findings.iter().any(|f| f.contains("too little tilt")
                && f.contains("focal length and the distance trade")),
            "{:?}",
            c.findings
        );
    }

    #[test]
    fn centre_only_corners_and_few_views_are_findings() {
        let (mut views, poses) = views(35.0, 6, 0.05);
        // Keep only corners near the centre of the image.
        for v in &mut views {
            v.corners.retain(|c| {
                (c.pixel[0] - 640.0).abs() < 250.0 && (c.pixel[1] - 360.0).abs() < 150.0
            });
        }
        let (camera, moved) = start(&poses);
        let c = calibrate(&views, &camera, &moved, &IntrinsicsOptions::default()).unwrap();
        assert!(c.coverage.cells_pct < MIN_COVERAGE_PCT, "{:?}", c.coverage);
        assert!(
            c.findings
                .iter()
                .any(|f| f.contains("distortion is extrapolated") && f.contains("% of the image")),
            "{:?}",
            c.findings
        );
        assert!(c.findings.iter().any(|f| f.starts_with("only 6 views")));
    }

    #[test]
    fn too_few_views_are_refused() {
        let (views, poses) = views(35.0, 3, 0.05);
        let e = calibrate(&views, &truth(), &poses, &IntrinsicsOptions::default()).unwrap_err();
        assert!(
            matches!(
                e,
                IntrinsicsError::TooFewViews {
                    usable: 3,
                    needed: 4
                }
            ),
            "{e}"
        );
    }

    #[test]
    fn coverage_counts_cells_and_the_farthest_corner() {
        let corner = |u, v| BoardCorner {
            board_mm: nalgebra::Vector3::zeros(),
            pixel: [u, v],
        };
        let views = [View {
            name: "a".into(),
            corners: vec![
                corner(0.0, 0.0),
                corner(639.5, 359.5),
                corner(1279.0, 719.0),
            ],
        }];
        let c = coverage(&views, 1280, 720);
        assert!((c.cells_pct - 300.0 / 48.0).abs() < 1e-9, "{c:?}");
        assert!((c.radius_pct - 100.0).abs() < 1e-9, "{c:?}");
    }
}
