//! The paper's whole pipeline, from the observations of a session's images to the robot's
//! base and tool: take every image's rig poses and corners, reject what should not count (with
//! the reason), solve an initial base and tool with the rigid model from per-image rig poses,
//! reject images whose joints disagree with what the image shows, then one joint adjustment of
//! every camera's c_from_b, b_from_0 and 6_from_e over every detected corner
//! ([`crate::solve::bundle`]).
//!
//! Owns the orchestration only, and is pure: the images are read and processed by the caller
//! (`crate::app::calibrate` reads a session's files through `crate::vision::FramePipeline`;
//! a live source can feed a [`Calibrator`] the same way), the mathematics is `solve`'s.
//!
//! [`intrinsics`] is the other calibration: a camera's own intrinsics from views of a planar
//! board (`cellwatch camera calibrate`).

pub mod advice;
pub mod gate;
pub mod intrinsics;
pub mod mistakes;
pub mod record;

use std::collections::HashMap;

use nalgebra::{Matrix3, Vector2, Vector3};

use crate::geometry::{mean_rotation, pose_from_parts, rotation_angle_deg, rotation_matrix, Pose};
use crate::robot::RobotModel;
use crate::solve::bundle::{
    self, BundleOptions, BundleResult, BundleState, CornerObservation, CornerRig, ImageObservation,
    IntrinsicsPrior, Projection,
};
use crate::solve::holdout::{self, HeldOut, HoldOutError, HoldOutOptions};
use crate::solve::rigid::{self, RigidOptions};
use crate::solve::{Observation, RobustLoss, Solution, SolveError};
use crate::vision::{CameraModel, FrameObservation, Rig, RigPose};

#[derive(Debug, thiserror::Error)]
pub enum CalibrateError {
    #[error("initial solution: {0}")]
    Solve(#[from] SolveError),
    #[error("{0}")]
    NotEnough(String),
    #[error("the joint adjustment failed: {0}")]
    Adjustment(String),
}

/// What counts as a usable image, with documented defaults.
#[derive(Debug, Clone)]
pub struct CalibrateOptions {
    /// Markers each rig needs in an image (default 2: one marker alone gives a weak pose).
    pub min_markers_per_rig: usize,
    /// Largest reprojection rms of a rig's pose in one image, px (default 1.0): beyond it the
    /// corners are blurred or wrong.
    pub max_rig_rms_px: f64,
    /// Frames of one pose whose tool rig lies further than this from the pose's median are
    /// rejected (default 2.0 mm, 0.5 deg): something moved, or the detection is off.
    pub max_frame_disagreement_mm: f64,
    pub max_frame_disagreement_deg: f64,
    /// After the initial fit, an image whose tool rig lies further from where its joints put
    /// it (with the fitted base and tool) than this, or than `joint_disagreement_factor` times
    /// the median over all images if that is larger, is rejected: its joints were recorded
    /// for another image (default 5.0 mm, 2.0 deg, factor 4). The worst is rejected first and
    /// the fit repeated without it, until every image agrees.
    pub max_joint_disagreement_mm: f64,
    pub max_joint_disagreement_deg: f64,
    pub joint_disagreement_factor: f64,
    pub bundle: BundleOptions,
    /// Refine each camera's intrinsics in the adjustment (default off), its camera file as
    /// the prior with [`intrinsics_prior_std`]: a second adjustment from the first one's
    /// result, whose reprojection rms gives the corners' weight against the priors.
    pub refine_intrinsics: bool,
    /// The held-out check after the adjustment (default 5 folds over the poses; 0 folds turns
    /// it off): each fold's poses are left out, the adjustment is repeated on the others (same
    /// options, started from the full adjustment's estimate), and the tool position it predicts
    /// from their joints is compared with the one their images measure.
    pub held_out: HoldOutOptions,
}

impl Default for CalibrateOptions {
    fn default() -> Self {
        CalibrateOptions {
            min_markers_per_rig: 2,
            max_rig_rms_px: 1.0,
            max_frame_disagreement_mm: 2.0,
            max_frame_disagreement_deg: 0.5,
            max_joint_disagreement_mm: 5.0,
            max_joint_disagreement_deg: 2.0,
            joint_disagreement_factor: 4.0,
            bundle: BundleOptions::default(),
            refine_intrinsics: false,
            held_out: HoldOutOptions::default(),
        }
    }
}

/// One camera of the cell.
#[derive(Debug, Clone)]
pub struct SetupCamera {
    pub name: String,
    pub model: CameraModel,
    /// The std of fx and fy its camera file gives (px): the prior of `refine_intrinsics`.
    pub focal_std_px: Option<[f64; 2]>,
}

/// What calibrate needs to know of the cell: the robot model, the cameras, the rigs (in the
/// order the frame pipelines were built with: the observations' rig indices point into it),
/// and which rig is the world's (frame b) and which the tool's (frame e).
#[derive(Debug, Clone)]
pub struct CalibrationSetup {
    pub robot: RobotModel,
    pub cameras: Vec<SetupCamera>,
    pub rigs: Vec<Rig>,
    pub world_rig: usize,
    pub tool_rig: usize,
}

impl CalibrationSetup {
    pub fn world(&self) -> &Rig {
        &self.rigs[self.world_rig]
    }

    pub fn tool(&self) -> &Rig {
        &self.rigs[self.tool_rig]
    }
}

/// One image: its name (for reports), the robot stop it was taken at, its camera (index into
/// the setup's cameras) and the joint readings of the stop (rad).
#[derive(Debug, Clone)]
pub struct ImageInfo {
    pub image: String,
    pub pose: i64,
    pub camera: usize,
    pub q_rad: Vec<f64>,
}

#[derive(Debug, Clone, PartialEq)]
pub struct Rejected {
    pub image: String,
    pub reason: String,
}

/// One camera's part of the result.
#[derive(Debug, Clone)]
pub struct CameraResult {
    pub name: String,
    /// c_from_b after the adjustment.
    pub camera_from_world: Pose,
    pub std_translation_mm: [f64; 3],
    pub std_rotation_deg: [f64; 3],
    pub images: usize,
    /// b_from_0 from this camera's images alone (rigid model on its per-image poses).
    pub base_alone: Option<Pose>,
    /// With `refine_intrinsics`: the camera as refined, and each intrinsic's std
    /// ([`INTRINSIC_NAMES`] order).
    pub refined: Option<(CameraModel, Vec<f64>)>,
    /// With `refine_intrinsics`: the prior std of each intrinsic (px) and whether it is the
    /// camera file's (else [`DEFAULT_FOCAL_PRIOR`]).
    pub refined_prior: Option<(Vec<f64>, bool)>,
}

/// The intrinsics `--refine-intrinsics` refines: the focal lengths (px). A refocus, a
/// zoom ring touched or the lens warming moves them, and a session determines them well (about
/// 0.03 % on the rendered cell). The principal point and the distortion stay as the camera
/// file has them: one rig seen at one distance tells them poorly, and freeing them too moved
/// the base 0.16 mm on a rendered session whose file was right (against 0.07 mm with the focal
/// lengths alone, 0.06 mm fixed).
pub const INTRINSIC_NAMES: [&str; 2] = ["fx", "fy"];

/// The priors' standard deviations of a camera file's focal lengths ([`INTRINSIC_NAMES`]
/// order): 2 % each, loose against what a calibration from images gives (about 0.1 %), so the
/// session's own corners decide.
pub fn intrinsics_prior_std(camera: &CameraModel, file_std_px: Option<[f64; 2]>) -> Vec<f64> {
    match file_std_px {
        Some([fx, fy]) => vec![fx, fy],
        None => vec![
            DEFAULT_FOCAL_PRIOR * camera.fx_px,
            DEFAULT_FOCAL_PRIOR * camera.fy_px,
        ],
    }
}

/// The prior std of fx and fy, as a fraction of each, when the camera file gives none.
pub const DEFAULT_FOCAL_PRIOR: f64 = 0.02;

/// One accepted image: its b_from_e measured from per-image rig poses, for reports.
#[derive(Debug, Clone)]
pub struct ImageMeasurement {
    pub image: String,
    pub pose: i64,
    pub camera: usize,
    pub q_rad: Vec<f64>,
    /// b_from_e = (c_from_b)^-1 * c_from_e of this image.
    pub world_from_tool: Pose,
}

#[derive(Debug, Clone)]
pub struct Calibration {
    pub solution: Solution,
    pub initial: Solution,
    pub bundle: BundleResult,
    pub cameras: Vec<CameraResult>,
    pub used: Vec<ImageMeasurement>,
    pub rejected: Vec<Rejected>,
    /// The held-out error of the adjustment (k-fold over the poses; the measured tool position
    /// of a held-out image is its per-image b_from_e), or why there is none.
    pub held_out: Result<HeldOut, HoldOutError>,
}

struct CameraProjection(CameraModel);

/// A camera model as the adjustment's projection (its intrinsics in [`INTRINSIC_NAMES`] order).
pub fn camera_projection(camera: CameraModel) -> impl Projection {
    CameraProjection(camera)
}

impl Projection for CameraProjection {
    fn project(&self, p: &Vector3<f64>) -> Option<Vector2<f64>> {
        self.0.project(p).map(|q| Vector2::new(q.x, q.y))
    }

    fn intrinsics(&self) -> Vec<f64> {
        vec![self.0.fx_px, self.0.fy_px]
    }

    fn with_intrinsics(&self, values: &[f64]) -> Option<Self> {
        let [fx, fy] = *values else {
            return None;
        };
        let c = &self.0;
        CameraModel::new(
            c.width_px,
            c.height_px,
            fx,
            fy,
            c.cx_px,
            c.cy_px,
            c.distortion,
        )
        .ok()
        .map(CameraProjection)
    }
}

/// Detections of one accepted image.
struct Accepted {
    measurement: ImageMeasurement,
    camera_from_world: Pose,
    corners: Vec<CornerObservation>,
}

fn rig_problem(name: &str, pose: Option<&RigPose>, options: &CalibrateOptions) -> Option<String> {
    let Some(p) = pose else {
        return Some(format!("{name} rig not detected"));
    };
    if p.markers_used.len() < options.min_markers_per_rig {
        return Some(format!(
            "{name} rig: {} marker(s) usable, {} needed",
            p.markers_used.len(),
            options.min_markers_per_rig
        ));
    }
    if p.ambiguous {
        return Some(format!(
            "{name} rig pose is ambiguous: the mirrored solution fits nearly as well (ratio {:.2})",
            p.ambiguity_ratio
        ));
    }
    if p.rms_px > options.max_rig_rms_px {
        return Some(format!(
            "{name} rig: reprojection rms {:.2} px > {:.2} px (blurred or damaged markers)",
            p.rms_px, options.max_rig_rms_px
        ));
    }
    None
}

/// The calibration of one session, fed image by image: [`Calibrator::add`] an image's
/// observation (from the frame pipeline of its camera, built with the setup's rigs), or
/// [`Calibrator::reject`] an image that gave none (unreadable, another size), then
/// [`Calibrator::finish`].
pub struct Calibrator<'a> {
    setup: &'a CalibrationSetup,
    options: &'a CalibrateOptions,
    accepted: Vec<Accepted>,
    rejected: Vec<Rejected>,
}

impl<'a> Calibrator<'a> {
    pub fn new(setup: &'a CalibrationSetup, options: &'a CalibrateOptions) -> Self {
        Calibrator {
            setup,
            options,
            accepted: Vec::new(),
            rejected: Vec::new(),
        }
    }

    /// An image without an observation, with the reason.
    pub fn reject(&mut self, image: String, reason: String) {
        self.rejected.push(Rejected { image, reason });
    }

    /// One image's observation: accepted, or rejected with the reason.
    pub fn add(&mut self, info: ImageInfo, observation: &FrameObservation) {
        let setup = self.setup;
        if info.camera >= setup.cameras.len() {
            let reason = format!(
                "camera index {} but the setup has {} camera(s)",
                info.camera,
                setup.cameras.len()
            );
            return self.reject(info.image, reason);
        }
        let (world, tool) = (
            observation.pose_of(setup.world_rig),
            observation.pose_of(setup.tool_rig),
        );
        if let Some(reason) = rig_problem("world", world, self.options)
            .or_else(|| rig_problem("tool", tool, self.options))
        {
            return self.reject(info.image, reason);
        }
        let (world, tool) = (world.expect("checked"), tool.expect("checked"));
        let mut corners = Vec::new();
        for (rig, kind) in [
            (setup.world_rig, CornerRig::World),
            (setup.tool_rig, CornerRig::Tool),
        ] {
            for c in observation.correspondences_of(rig) {
                corners.push(CornerObservation {
                    rig: kind,
                    marker_id: c.marker_id,
                    corner: c.corner,
                    rig_point_mm: c.rig_point_mm,
                    pixel: Vector2::new(c.pixel[0], c.pixel[1]),
                });
            }
        }
        let world_from_tool = world.camera_from_rig.inverse() * tool.camera_from_rig;
        self.accepted.push(Accepted {
            measurement: ImageMeasurement {
                image: info.image,
                pose: info.pose,
                camera: info.camera,
                q_rad: info.q_rad,
                world_from_tool,
            },
            camera_from_world: world.camera_from_rig,
            corners,
        });
    }

    /// Solves: the initial fit, the rejection of images whose joints disagree, the joint
    /// adjustment.
    pub fn finish(self) -> Result<Calibration, CalibrateError> {
        let Calibrator {
            setup,
            options,
            mut accepted,
            mut rejected,
        } = self;
        reject_disagreeing_frames(&mut accepted, &mut rejected, options);
        enough_poses(&accepted, &rejected)?;

        // Initial solution: the rigid model on the per-image b_from_e, as the paper measures them.
        let mut observations: Vec<Observation> = accepted
            .iter()
            .map(|a| Observation {
                stop: a.measurement.pose,
                base_from_flange: setup.robot.base_from_flange(&a.measurement.q_rad),
                position_mm: a.measurement.world_from_tool.translation.vector,
                rotation: Some(rotation_matrix(&a.measurement.world_from_tool)),
            })
            .collect();
        let robust = RigidOptions {
            loss: RobustLoss::Huber { scale_mm: 3.0 },
            ..RigidOptions::default()
        };
        let mut initial = rigid::solve(&observations, &robust)?;
        while let Some((worst, reason)) = joint_disagreement(&observations, &initial, options) {
            let gone = accepted.remove(worst);
            observations.remove(worst);
            rejected.push(Rejected {
                image: gone.measurement.image,
                reason,
            });
            enough_poses(&accepted, &rejected)?;
            initial = rigid::solve(&observations, &robust)?;
        }
        solve_jointly(
            setup,
            options,
            accepted,
            rejected,
            observations,
            initial,
            &robust,
        )
    }
}

/// At least 6 poses must be left, or the error says what was rejected.
fn enough_poses(accepted: &[Accepted], rejected: &[Rejected]) -> Result<(), CalibrateError> {
    let poses: std::collections::HashSet<i64> =
        accepted.iter().map(|a| a.measurement.pose).collect();
    if poses.len() >= 6 {
        return Ok(());
    }
    let first = rejected
        .first()
        .map(|r| format!("; the first rejected, {}: {}", r.image, r.reason))
        .unwrap_or_default();
    Err(CalibrateError::NotEnough(format!(
        "only {} usable poses ({} images accepted, {} rejected); at least 6 are needed{first}",
        poses.len(),
        accepted.len(),
        rejected.len()
    )))
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

/// The image whose tool rig is furthest (relative to the limits) from where its joints put it
/// with the fitted base and tool, if that is beyond the limits, and the reason to reject it.
fn joint_disagreement(
    observations: &[Observation],
    fit: &Solution,
    options: &CalibrateOptions,
) -> Option<(usize, String)> {
    if observations.is_empty() {
        return None;
    }
    let (base, tool) = (fit.world_from_base(), fit.flange_from_tool());
    let off: Vec<(f64, f64)> = observations
        .iter()
        .map(|o| {
            let predicted = base * o.base_from_flange * tool;
            let mm = (predicted.translation.vector - o.position_mm).norm();
            let deg = o.rotation.map_or(0.0, |r| {
                rotation_angle_deg(&(r.transpose() * rotation_matrix(&predicted)))
            });
            (mm, deg)
        })
        .collect();
    let limit_mm = options
        .max_joint_disagreement_mm
        .max(options.joint_disagreement_factor * median(off.iter().map(|o| o.0).collect()));
    let limit_deg = options
        .max_joint_disagreement_deg
        .max(options.joint_disagreement_factor * median(off.iter().map(|o| o.1).collect()));
    let (worst, excess) = off
        .iter()
        .map(|(mm, deg)| (mm / limit_mm).max(deg / limit_deg))
        .enumerate()
        .max_by(|a, b| a.1.total_cmp(&b.1))?;
    // NaN (a broken fit) rejects nothing here; the adjustment then says what is wrong.
    (excess > 1.0).then(|| {
        let (mm, deg) = off[worst];
        (
            worst,
            format!(
                "its joints disagree with the image: the tool rig is {mm:.1} mm and {deg:.2} deg from where the joints put it with the initial fit (limits {limit_mm:.1} mm, {limit_deg:.2} deg); were the joints recorded for another image?"
            ),
        )
    })
}

/// The joint adjustment of the accepted images from the initial fit.
fn solve_jointly(
    setup: &CalibrationSetup,
    options: &CalibrateOptions,
    accepted: Vec<Accepted>,
    rejected: Vec<Rejected>,
    observations: Vec<Observation>,
    initial: Solution,
    robust: &RigidOptions,
) -> Result<Calibration, CalibrateError> {
    let mut cameras_start = Vec::new();
    let mut camera_results = Vec::new();
    for (k, cam) in setup.cameras.iter().enumerate() {
        let mine: Vec<&Accepted> = accepted
            .iter()
            .filter(|a| a.measurement.camera == k)
            .collect();
        if mine.is_empty() {
            return Err(CalibrateError::NotEnough(format!(
                "camera '{}' has no usable image",
                cam.name
            )));
        }
        let rotations: Vec<Matrix3<f64>> = mine
            .iter()
            .map(|a| rotation_matrix(&a.camera_from_world))
            .collect();
        let translation = mine
            .iter()
            .map(|a| a.camera_from_world.translation.vector)
            .sum::<Vector3<f64>>()
            / mine.len() as f64;
        cameras_start.push(pose_from_parts(
            &mean_rotation(&rotations).expect("non-empty"),
            &translation,
        ));
        let own: Vec<Observation> = observations
            .iter()
            .zip(&accepted)
            .filter(|(_, a)| a.measurement.camera == k)
            .map(|(o, _)| o.clone())
            .collect();
        let base_alone = if setup.cameras.len() > 1 {
            rigid::solve(&own, robust).ok().map(|s| s.world_from_base())
        } else {
            None
        };
        camera_results.push(CameraResult {
            name: cam.name.clone(),
            camera_from_world: Pose::identity(),
            std_translation_mm: [0.0; 3],
            std_rotation_deg: [0.0; 3],
            images: mine.len(),
            base_alone,
            refined: None,
            refined_prior: None,
        });
    }

    let images: Vec<ImageObservation> = accepted
        .iter()
        .zip(&observations)
        .map(|(a, o)| ImageObservation {
            camera: a.measurement.camera,
            stop: a.measurement.pose,
            base_from_flange: o.base_from_flange,
            corners: a.corners.clone(),
        })
        .collect();
    let projections: Vec<CameraProjection> = setup
        .cameras
        .iter()
        .map(|c| CameraProjection(c.model))
        .collect();
    let start = BundleState {
        camera_from_world: cameras_start,
        world_from_base: initial.world_from_base(),
        flange_from_tool: initial.flange_from_tool(),
    };
    let adjustment_error = |e: bundle::BundleError| CalibrateError::Adjustment(e.to_string());
    let mut result =
        bundle::adjust(&images, &projections, &start, &options.bundle).map_err(adjustment_error)?;
    let mut bundle_options = options.bundle.clone();
    if options.refine_intrinsics {
        // rms_px is of each corner's 2-D residual: one axis has 1/sqrt(2) of it.
        bundle_options.intrinsics = Some(IntrinsicsPrior {
            std: setup
                .cameras
                .iter()
                .map(|c| intrinsics_prior_std(&c.model, c.focal_std_px))
                .collect(),
            corner_std_px: (result.rms_px / std::f64::consts::SQRT_2).max(1e-3),
        });
        result = bundle::adjust(&images, &projections, &result.state, &bundle_options)
            .map_err(adjustment_error)?;
    }
    for (k, c) in camera_results.iter_mut().enumerate() {
        c.camera_from_world = result.state.camera_from_world[k];
        c.std_translation_mm = result.camera_std[k].0;
        c.std_rotation_deg = result.camera_std[k].1;
        if let (Some(values), Some(std)) = (result.intrinsics.get(k), result.intrinsics_std.get(k))
        {
            let refined = projections[k]
                .with_intrinsics(values)
                .ok_or_else(|| {
                    CalibrateError::Adjustment(format!(
                        "camera {}: the refined intrinsics {values:?} make no camera",
                        c.name
                    ))
                })?
                .0;
            c.refined = Some((refined, std.clone()));
            let camera = &setup.cameras[k];
            c.refined_prior = Some((
                intrinsics_prior_std(&camera.model, camera.focal_std_px),
                camera.focal_std_px.is_some(),
            ));
        }
    }
    let mut solution = bundle::solution(&result, &observations, setup.cameras.len());
    let held_out = holdout::k_fold(&observations, &options.held_out, |train| {
        let fold_images: Vec<ImageObservation> = train.iter().map(|&i| images[i].clone()).collect();
        bundle::adjust(&fold_images, &projections, &result.state, &bundle_options).map(|r| {
            bundle::solution(
                &r,
                &holdout::subset(&observations, train),
                setup.cameras.len(),
            )
        })
    });
    if let Err(e @ (HoldOutError::TooFewPoses { .. } | HoldOutError::Fold { .. })) = &held_out {
        solution.findings.push(format!("no held-out error: {e}"));
    }
    if let Some(spread) = camera_agreement_mm(&camera_results, &solution) {
        solution.findings.push(format!(
            "the cameras agree on the base within {spread:.2} mm: each camera's images alone (rigid model on its per-image poses) put it at most that far from the joint estimate"
        ));
    }
    Ok(Calibration {
        solution,
        initial,
        bundle: result,
        cameras: camera_results,
        used: accepted.into_iter().map(|a| a.measurement).collect(),
        rejected,
        held_out,
    })
}

/// With several cameras: the largest distance (mm) between the base from one camera's images
/// alone and the joint estimate.
pub fn camera_agreement_mm(cameras: &[CameraResult], solution: &Solution) -> Option<f64> {
    let alone: Vec<f64> = cameras
        .iter()
        .filter_map(|c| c.base_alone.as_ref())
        .map(|b| (b.translation.vector - solution.base_translation_mm).norm())
        .collect();
    (alone.len() > 1).then(|| alone.into_iter().fold(0.0, f64::max))
}

/// Rejects frames whose tool rig lies far from the median of its pose's frames (per camera).
fn reject_disagreeing_frames(
    accepted: &mut Vec<Accepted>,
    rejected: &mut Vec<Rejected>,
    options: &CalibrateOptions,
) {
    let mut groups: HashMap<(i64, usize), Vec<usize>> = HashMap::new();
    for (i, a) in accepted.iter().enumerate() {
        groups
            .entry((a.measurement.pose, a.measurement.camera))
            .or_default()
            .push(i);
    }
    let mut drop = vec![false; accepted.len()];
    for ((pose, _), members) in groups {
        if members.len() < 3 {
            // With two frames neither can be blamed; with one there is nothing to compare.
            if members.len() == 2 {
                let (a, b) = (
                    &accepted[members[0]].measurement.world_from_tool,
                    &accepted[members[1]].measurement.world_from_tool,
                );
                let d = (a.translation.vector - b.translation.vector).norm();
                if d > 2.0 * options.max_frame_disagreement_mm {
                    for &m in &members {
                        drop[m] = true;
                        rejected.push(Rejected {
                            image: accepted[m].measurement.image.clone(),
                            reason: format!("the two frames of pose {pose} disagree by {d:.2} mm"),
                        });
                    }
                }
            }
            continue;
        }
        let median = |axis: usize| {
            let mut v: Vec<f64> = members
                .iter()
                .map(|&m| accepted[m].measurement.world_from_tool.translation.vector[axis])
                .collect();
            v.sort_by(f64::total_cmp);
            v[v.len() / 2]
        };
        let centre = Vector3::new(median(0), median(1), median(2));
        let rotations: Vec<Matrix3<f64>> = members
            .iter()
            .map(|&m| rotation_matrix(&accepted[m].measurement.world_from_tool))
            .collect();
        let mean = mean_rotation(&rotations).expect("non-empty");
        for (&m, r) in members.iter().zip(&rotations) {
            let d = (accepted[m].measurement.world_from_tool.translation.vector - centre).norm();
            let angle = rotation_angle_deg(&(mean.transpose() * r));
            if d > options.max_frame_disagreement_mm || angle > options.max_frame_disagreement_deg {
                drop[m] = true;
                rejected.push(Rejected {
                    image: accepted[m].measurement.image.clone(),
                    reason: format!("disagrees with the other frames of pose {pose}: {d:.2} mm, {angle:.2} deg from their median"),
                });
            }
        }
    }
    let mut i = 0;
    accepted.retain(|_| {
        i += 1;
        !drop[i - 1]
    });
}
