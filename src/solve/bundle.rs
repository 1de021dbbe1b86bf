//! The joint adjustment of a whole session: one camera_from_world (c_from_b) per camera, one
//! world_from_base (b_from_0) and one flange_from_tool (6_from_e), minimising the reprojection
//! error of every detected corner of both rigs in every image, with a robust loss on each
//! corner's residual: a model on the one Levenberg-Marquardt loop ([`super::lm`]).
//!
//! The camera and the world rig are static, so camera_from_world is one unknown for the session
//! rather than a noisy estimate per image; tying every tool-rig corner to the robot's kinematics
//! makes each image constrain the base and the tool directly, in pixels, where the noise lives.
//!
//! Model of a tool-rig corner y (frame e) in an image with joints q seen by camera k:
//! `uv = project_k(camera_from_world_k * world_from_base * base_from_flange(q) * flange_from_tool * y)`;
//! of a world-rig corner x (frame b): `uv = project_k(camera_from_world_k * x)`. Steps perturb
//! rotations on the right (R <- R exp(d)) and add to translations. Pure: the camera projection
//! is passed in.

use nalgebra::{DMatrix, DVector, Matrix2x3, Point3, Vector2, Vector3};

use super::lm::{self, LmOptions};
use super::stats::{self, Covariance, Redundancy};
use super::{
    distinct_stops, measurement_spread_mm, residual_scale_finding, ModelKind, Observation,
    Parameter, RobustLoss, Solution, Termination,
};
use crate::geometry::{
    exp_so3, log_so3, rotation_angle_deg, rotation_matrix, skew, Pose, SplitPose,
};

/// A camera projection: camera-frame point (mm) to pixel, `None` behind the camera.
pub trait Projection {
    fn project(&self, p_camera_mm: &Vector3<f64>) -> Option<Vector2<f64>>;

    /// d(pixel)/d(point), by central differences of `project` (exact enough for any
    /// distortion model: a 1e-4 mm step on points a metre away).
    fn project_jacobian(&self, p: &Vector3<f64>) -> Option<Matrix2x3<f64>> {
        let h = 1e-4_f64.max(p.norm() * 1e-7);
        let mut jac = Matrix2x3::zeros();
        for k in 0..3 {
            let mut d = Vector3::zeros();
            d[k] = h;
            let (a, b) = (self.project(&(p + d))?, self.project(&(p - d))?);
            jac.set_column(k, &((a - b) / (2.0 * h)));
        }
        Some(jac)
    }

    /// The intrinsics an adjustment may refine ([`BundleOptions::intrinsics`]), in the order
    /// [`Projection::with_intrinsics`] takes them. Empty, the default: the projection is fixed.
    fn intrinsics(&self) -> Vec<f64> {
        Vec::new()
    }

    /// This projection with its intrinsics set to `values`; `None` where they make no camera
    /// (a focal length not positive), or for a fixed projection.
    fn with_intrinsics(&self, _values: &[f64]) -> Option<Self>
    where
        Self: Sized,
    {
        None
    }
}

/// The cameras' intrinsics refined in the adjustment, each held near its start value (the
/// camera file) by a prior: one residual row per intrinsic, `corner_std_px * (value - start) /
/// std`, so that a prior standard deviation weighs against the corners as a measurement of that
/// accuracy would.
#[derive(Debug, Clone, PartialEq)]
pub struct IntrinsicsPrior {
    /// Per camera, the prior standard deviation of each of its intrinsics (the projection's
    /// order and units), each positive.
    pub std: Vec<Vec<f64>>,
    /// The standard deviation of one corner's detection, px (one axis).
    pub corner_std_px: f64,
}

/// Why the adjustment cannot run.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum BundleError {
    #[error("{corners} corners give {rows} equations, fewer than the {unknowns} unknowns (base, tool and {cameras} camera(s))")]
    TooFewRows {
        corners: usize,
        rows: usize,
        unknowns: usize,
        cameras: usize,
    },
    #[error("image {image} names camera {camera}, but {cameras} camera model(s) and start pose(s) were given")]
    UnknownCamera {
        image: usize,
        camera: usize,
        cameras: usize,
    },
    #[error("camera {camera}: {message}")]
    Intrinsics { camera: usize, message: String },
    #[error("corner {corner} of marker {marker_id} of the {rig} rig in image {image} (pose {stop}) falls behind camera {camera} at the start: the initial base, tool or camera is too far off")]
    BehindCamera {
        image: usize,
        stop: i64,
        camera: usize,
        rig: &'static str,
        marker_id: u32,
        corner: u8,
    },
}

/// Which rig a corner belongs to.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum CornerRig {
    World,
    Tool,
}

impl CornerRig {
    pub fn name(self) -> &'static str {
        match self {
            CornerRig::World => "world",
            CornerRig::Tool => "tool",
        }
    }
}

/// One detected corner: which corner of which marker of which rig it is, its known rig
/// coordinates, and where it was seen.
#[derive(Debug, Clone, Copy)]
pub struct CornerObservation {
    pub rig: CornerRig,
    /// The marker's id in its rig's dictionary.
    pub marker_id: u32,
    /// Which of the marker's four corners (0..=3, in the detector's order).
    pub corner: u8,
    /// Corner in its rig's frame (b or e), mm.
    pub rig_point_mm: Vector3<f64>,
    /// Detected position, px.
    pub pixel: Vector2<f64>,
}

/// All corners of one image.
#[derive(Debug, Clone)]
pub struct ImageObservation {
    pub camera: usize,
    /// The robot stop the image was taken at (images of one stop share its joint readings).
    pub stop: i64,
    /// base_from_flange (0_from_6) at the image's joint readings.
    pub base_from_flange: Pose,
    pub corners: Vec<CornerObservation>,
}

/// Start values and the result.
#[derive(Debug, Clone)]
pub struct BundleState {
    /// camera_from_world (c_from_b) per camera.
    pub camera_from_world: Vec<Pose>,
    /// world_from_base (b_from_0).
    pub world_from_base: Pose,
    /// flange_from_tool (6_from_e).
    pub flange_from_tool: Pose,
}

#[derive(Debug, Clone)]
pub struct BundleOptions {
    /// Robust loss on each corner's residual norm (default Huber at 1 px; `scale_mm` holds px here).
    pub loss: RobustLoss,
    /// Iteration limit, convergence thresholds and damping (defaults: [`LmOptions`]'s).
    pub lm: LmOptions,
    /// Refine the cameras' intrinsics too, with these priors (default `None`: the projections
    /// are fixed).
    pub intrinsics: Option<IntrinsicsPrior>,
}

impl Default for BundleOptions {
    fn default() -> Self {
        BundleOptions {
            loss: RobustLoss::Huber { scale_mm: 1.0 },
            lm: LmOptions::default(),
            intrinsics: None,
        }
    }
}

/// The adjusted state with its statistics.
#[derive(Debug, Clone)]
pub struct BundleResult {
    pub state: BundleState,
    pub termination: Termination,
    pub iterations: usize,
    /// Reprojection rms over all corners, px; and per rig.
    pub rms_px: f64,
    pub world_rms_px: f64,
    pub tool_rms_px: f64,
    pub corners: usize,
    /// Reprojection rms of each image's tool-rig and world-rig corners, px (same order as the input).
    pub image_rms_px: Vec<(f64, f64)>,
    /// Mean residual (model - detected, px) of each image's tool-rig corners.
    pub image_tool_mean_residual_px: Vec<Vector2<f64>>,
    /// Covariance of (x0 y0 z0 rx0 ry0 rz0 xe ye ze rxe rye rze), the cameras marginalised out.
    pub base_tool_covariance: Covariance,
    /// Standard deviations of each camera's camera_from_world: translation mm, rotation deg.
    pub camera_std: Vec<([f64; 3], [f64; 3])>,
    /// Each camera's refined intrinsics and their standard deviations (the projection's order
    /// and units); empty without [`BundleOptions::intrinsics`].
    pub intrinsics: Vec<Vec<f64>>,
    pub intrinsics_std: Vec<Vec<f64>>,
}

pub const BASE_TOOL_NAMES: [&str; 12] = [
    "x0", "y0", "z0", "rx0", "ry0", "rz0", "xe", "ye", "ze", "rxe", "rye", "rze",
];

/// Tool-rig poses in the world per stop, and the base and tool they determine: what the
/// degrees of freedom of the adjustment are counted in ([`Redundancy`]).
const EQUATIONS_PER_STOP: usize = 6;

/// The state in matrix form, for cheap evaluation.
#[derive(Clone)]
struct Estimate {
    camera_from_world: Vec<SplitPose>,
    world_from_base: SplitPose,
    flange_from_tool: SplitPose,
    /// Each camera's intrinsics when they are refined (else empty).
    intrinsics: Vec<Vec<f64>>,
}

impl Estimate {
    fn from_state(s: &BundleState) -> Self {
        Estimate {
            camera_from_world: s
                .camera_from_world
                .iter()
                .map(SplitPose::from_pose)
                .collect(),
            world_from_base: SplitPose::from_pose(&s.world_from_base),
            flange_from_tool: SplitPose::from_pose(&s.flange_from_tool),
            intrinsics: Vec::new(),
        }
    }

    fn to_state(&self) -> BundleState {
        BundleState {
            camera_from_world: self
                .camera_from_world
                .iter()
                .map(SplitPose::to_pose)
                .collect(),
            world_from_base: self.world_from_base.to_pose(),
            flange_from_tool: self.flange_from_tool.to_pose(),
        }
    }

    /// Step layout: base (t, r), tool (t, r), per camera (t, r), then each refined camera's
    /// intrinsics.
    fn plus(&self, step: &DVector<f64>) -> Estimate {
        let mut at = 12 + 6 * self.camera_from_world.len();
        let intrinsics = self
            .intrinsics
            .iter()
            .map(|values| {
                let moved = values.iter().enumerate().map(|(i, v)| v + step[at + i]);
                let moved = moved.collect();
                at += values.len();
                moved
            })
            .collect();
        let v = |i: usize| Vector3::new(step[i], step[i + 1], step[i + 2]);
        let moved = |p: &SplitPose, at: usize| SplitPose {
            rotation: p.rotation * exp_so3(&v(at + 3)),
            translation_mm: p.translation_mm + v(at),
        };
        Estimate {
            world_from_base: moved(&self.world_from_base, 0),
            flange_from_tool: moved(&self.flange_from_tool, 6),
            camera_from_world: self
                .camera_from_world
                .iter()
                .enumerate()
                .map(|(k, p)| moved(p, 12 + 6 * k))
                .collect(),
            intrinsics,
        }
    }
}

/// The chain of one image, from the tool rig to its camera.
struct ImageChain {
    camera_from_world: SplitPose,
    /// camera_from_world * world_from_base
    camera_from_base: SplitPose,
    /// camera_from_world * world_from_base * base_from_flange
    camera_from_flange: SplitPose,
    /// camera_from_world * world_from_base * base_from_flange * flange_from_tool
    camera_from_tool: SplitPose,
    /// base_from_flange * flange_from_tool
    base_from_tool: SplitPose,
    /// world_from_base * base_from_flange * flange_from_tool
    world_from_tool: SplitPose,
}

struct Problem<'a, P: Projection> {
    images: &'a [ImageObservation],
    projections: &'a [P],
    base_from_flange: Vec<SplitPose>,
    loss: RobustLoss,
    /// With refined intrinsics: their priors and each camera's start values.
    prior: Option<Prior<'a>>,
}

struct Prior<'a> {
    options: &'a IntrinsicsPrior,
    /// Each camera's intrinsics as given (the priors' means).
    start: Vec<Vec<f64>>,
}

/// Rows of the residual a camera's prior takes: one per intrinsic, made even, since the loss
/// weighs residuals in pairs (a corner's u and v).
fn prior_rows(intrinsics: usize) -> usize {
    intrinsics.div_ceil(2) * 2
}

impl<'a, P: Projection> Problem<'a, P> {
    /// The problem over these images, with every image's forward kinematics split once into
    /// rotation and translation.
    fn new(images: &'a [ImageObservation], projections: &'a [P], loss: RobustLoss) -> Self {
        Problem {
            images,
            projections,
            base_from_flange: images
                .iter()
                .map(|i| SplitPose::from_pose(&i.base_from_flange))
                .collect(),
            loss,
            prior: None,
        }
    }

    /// The problem with each camera's intrinsics refined under `prior` (`None`: fixed).
    fn with_prior(mut self, prior: Option<&'a IntrinsicsPrior>) -> Result<Self, BundleError> {
        let Some(options) = prior else {
            return Ok(self);
        };
        let bad = |camera: usize, message: String| BundleError::Intrinsics { camera, message };
        if options.std.len() != self.projections.len() {
            return Err(bad(
                self.projections.len().saturating_sub(1),
                format!(
                    "{} camera(s) but priors for {}",
                    self.projections.len(),
                    options.std.len()
                ),
            ));
        }
        if !(options.corner_std_px.is_finite() && options.corner_std_px > 0.0) {
            return Err(bad(
                0,
                format!(
                    "corner std {} px: it must be positive",
                    options.corner_std_px
                ),
            ));
        }
        let mut start = Vec::with_capacity(self.projections.len());
        for (k, (projection, std)) in self.projections.iter().zip(&options.std).enumerate() {
            let values = projection.intrinsics();
            if values.is_empty() {
                return Err(bad(k, "its projection has no intrinsics to refine".into()));
            }
            if std.len() != values.len() || std.iter().any(|s| !(s.is_finite() && *s > 0.0)) {
                return Err(bad(
                    k,
                    format!(
                        "{} intrinsics need as many positive prior std, got {:?}",
                        values.len(),
                        std
                    ),
                ));
            }
            start.push(values);
        }
        self.prior = Some(Prior { options, start });
        Ok(self)
    }

    /// The first step index of camera k's intrinsics.
    fn intrinsics_offset(&self, camera: usize) -> usize {
        let before: usize = self
            .prior
            .as_ref()
            .map_or(0, |p| p.start[..camera].iter().map(Vec::len).sum());
        12 + 6 * self.projections.len() + before
    }

    /// The cameras at `e`'s intrinsics when they are refined; `None`: the given projections.
    fn projections_at(&self, e: &Estimate) -> Result<Option<Vec<P>>, BundleError> {
        if self.prior.is_none() {
            return Ok(None);
        }
        self.projections
            .iter()
            .zip(&e.intrinsics)
            .enumerate()
            .map(|(k, (p, values))| {
                p.with_intrinsics(values)
                    .ok_or_else(|| BundleError::Intrinsics {
                        camera: k,
                        message: format!("the intrinsics {values:?} make no camera"),
                    })
            })
            .collect::<Result<Vec<P>, _>>()
            .map(Some)
    }

    /// Per camera and intrinsic, the cameras with that intrinsic moved by +h and -h, and h:
    /// the pixels' derivatives by central differences.
    fn stepped_projections(&self, e: &Estimate) -> Result<Vec<Vec<(P, P, f64)>>, BundleError> {
        let bad = |camera: usize| BundleError::Intrinsics {
            camera,
            message: "a step of its intrinsics makes no camera".into(),
        };
        let mut out = Vec::with_capacity(self.projections.len());
        for (k, (p, values)) in self.projections.iter().zip(&e.intrinsics).enumerate() {
            let mut steps = Vec::with_capacity(values.len());
            for i in 0..values.len() {
                let h = 1e-6 * (1.0 + values[i].abs());
                let mut moved = values.clone();
                moved[i] = values[i] + h;
                let plus = p.with_intrinsics(&moved).ok_or_else(|| bad(k))?;
                moved[i] = values[i] - h;
                let minus = p.with_intrinsics(&moved).ok_or_else(|| bad(k))?;
                steps.push((plus, minus, h));
            }
            out.push(steps);
        }
        Ok(out)
    }

    fn corner_count(&self) -> usize {
        self.images.iter().map(|i| i.corners.len()).sum()
    }

    fn chain(&self, e: &Estimate, image: usize) -> ImageChain {
        let camera_from_world = e.camera_from_world[self.images[image].camera];
        let base_from_flange = self.base_from_flange[image];
        let camera_from_base = camera_from_world * e.world_from_base;
        let camera_from_flange = camera_from_base * base_from_flange;
        let base_from_tool = base_from_flange * e.flange_from_tool;
        ImageChain {
            camera_from_world,
            camera_from_base,
            camera_from_flange,
            camera_from_tool: camera_from_flange * e.flange_from_tool,
            base_from_tool,
            world_from_tool: e.world_from_base * base_from_tool,
        }
    }

    fn behind(&self, image: usize, c: &CornerObservation) -> BundleError {
        let i = &self.images[image];
        BundleError::BehindCamera {
            image,
            stop: i.stop,
            camera: i.camera,
            rig: c.rig.name(),
            marker_id: c.marker_id,
            corner: c.corner,
        }
    }

    /// Model pixel of every corner, image by image (for the statistics).
    fn model_pixels(&self, e: &Estimate) -> Result<Vec<Vec<Vector2<f64>>>, BundleError> {
        let owned = self.projections_at(e)?;
        let projections: &[P] = owned.as_deref().unwrap_or(self.projections);
        (0..self.images.len())
            .map(|i| {
                let chain = self.chain(e, i);
                let projection = &projections[self.images[i].camera];
                self.images[i]
                    .corners
                    .iter()
                    .map(|c| {
                        let camera_from_rig = match c.rig {
                            CornerRig::World => &chain.camera_from_world,
                            CornerRig::Tool => &chain.camera_from_tool,
                        };
                        projection
                            .project(&camera_from_rig.apply(&c.rig_point_mm))
                            .ok_or_else(|| self.behind(i, c))
                    })
                    .collect()
            })
            .collect()
    }
}

impl<P: Projection> lm::Problem for Problem<'_, P> {
    type State = Estimate;
    type Error = BundleError;

    fn parameter_count(&self) -> usize {
        let intrinsics: usize = self
            .prior
            .as_ref()
            .map_or(0, |p| p.start.iter().map(Vec::len).sum());
        12 + 6 * self.projections.len() + intrinsics
    }

    fn residual_count(&self) -> usize {
        let priors: usize = self
            .prior
            .as_ref()
            .map_or(0, |p| p.start.iter().map(|v| prior_rows(v.len())).sum());
        2 * self.corner_count() + priors
    }

    fn block_rows(&self) -> usize {
        2
    }

    fn loss(&self) -> RobustLoss {
        self.loss
    }

    fn evaluate(
        &self,
        e: &Estimate,
        res: &mut DVector<f64>,
        mut jac: Option<&mut DMatrix<f64>>,
    ) -> Result<(), BundleError> {
        if let Some(j) = jac.as_deref_mut() {
            j.fill(0.0);
        }
        let owned = self.projections_at(e)?;
        let projections: &[P] = owned.as_deref().unwrap_or(self.projections);
        let stepped = match (&jac, &self.prior) {
            (Some(_), Some(_)) => Some(self.stepped_projections(e)?),
            _ => None,
        };
        let mut row = 0;
        for (i, image) in self.images.iter().enumerate() {
            let chain = self.chain(e, i);
            let projection = &projections[image.camera];
            let cam = 12 + 6 * image.camera;
            for c in &image.corners {
                let p = c.rig_point_mm;
                let (in_camera, in_world) = match c.rig {
                    CornerRig::World => (chain.camera_from_world.apply(&p), p),
                    CornerRig::Tool => (
                        chain.camera_from_tool.apply(&p),
                        chain.world_from_tool.apply(&p),
                    ),
                };
                let uv = projection
                    .project(&in_camera)
                    .ok_or_else(|| self.behind(i, c))?;
                res.rows_mut(row, 2).copy_from(&(uv - c.pixel));
                if let Some(j) = jac.as_deref_mut() {
                    let jp = projection
                        .project_jacobian(&in_camera)
                        .ok_or_else(|| self.behind(i, c))?;
                    if c.rig == CornerRig::Tool {
                        let in_base = chain.base_from_tool.apply(&p);
                        let base = jp * chain.camera_from_base.rotation;
                        j.view_mut((row, 0), (2, 3))
                            .copy_from(&(jp * chain.camera_from_world.rotation));
                        j.view_mut((row, 3), (2, 3))
                            .copy_from(&(-base * skew(&in_base)));
                        j.view_mut((row, 6), (2, 3))
                            .copy_from(&(jp * chain.camera_from_flange.rotation));
                        j.view_mut((row, 9), (2, 3))
                            .copy_from(&(-jp * chain.camera_from_tool.rotation * skew(&p)));
                    }
                    j.view_mut((row, cam), (2, 3)).copy_from(&jp);
                    j.view_mut((row, cam + 3), (2, 3))
                        .copy_from(&(-jp * chain.camera_from_world.rotation * skew(&in_world)));
                    if let Some(stepped) = &stepped {
                        let at = self.intrinsics_offset(image.camera);
                        for (k, (plus, minus, h)) in stepped[image.camera].iter().enumerate() {
                            let a = plus.project(&in_camera).ok_or_else(|| self.behind(i, c))?;
                            let b = minus.project(&in_camera).ok_or_else(|| self.behind(i, c))?;
                            j.view_mut((row, at + k), (2, 1))
                                .copy_from(&((a - b) / (2.0 * h)));
                        }
                    }
                }
                row += 2;
            }
        }
        if let Some(prior) = &self.prior {
            for (k, start) in prior.start.iter().enumerate() {
                let at = self.intrinsics_offset(k);
                let rows = prior_rows(start.len());
                for r in 0..rows {
                    res[row + r] = 0.0;
                }
                for (i, (value, mean)) in e.intrinsics[k].iter().zip(start).enumerate() {
                    let weight = prior.options.corner_std_px / prior.options.std[k][i];
                    res[row + i] = weight * (value - mean);
                    if let Some(j) = jac.as_deref_mut() {
                        j[(row + i, at + i)] = weight;
                    }
                }
                row += rows;
            }
        }
        Ok(())
    }

    fn retract(&self, e: &Estimate, step: &DVector<f64>) -> Estimate {
        e.plus(step)
    }
}

fn check_input<P: Projection>(
    images: &[ImageObservation],
    projections: &[P],
    start: &BundleState,
) -> Result<(), BundleError> {
    let cameras = projections.len().min(start.camera_from_world.len());
    if let Some((image, i)) = images.iter().enumerate().find(|(_, i)| i.camera >= cameras) {
        return Err(BundleError::UnknownCamera {
            image,
            camera: i.camera,
            cameras,
        });
    }
    if projections.len() != start.camera_from_world.len() {
        return Err(BundleError::UnknownCamera {
            image: 0,
            camera: projections.len().max(start.camera_from_world.len()) - 1,
            cameras,
        });
    }
    let corners: usize = images.iter().map(|i| i.corners.len()).sum();
    let unknowns = 12 + 6 * projections.len();
    if 2 * corners < unknowns {
        return Err(BundleError::TooFewRows {
            corners,
            rows: 2 * corners,
            unknowns,
            cameras: projections.len(),
        });
    }
    Ok(())
}

/// Runs the adjustment from `start`. `projections[k]` is camera k's model.
pub fn adjust<P: Projection>(
    images: &[ImageObservation],
    projections: &[P],
    start: &BundleState,
    options: &BundleOptions,
) -> Result<BundleResult, BundleError> {
    use lm::Problem as _;
    check_input(images, projections, start)?;
    let problem =
        Problem::new(images, projections, options.loss).with_prior(options.intrinsics.as_ref())?;
    let (n, m) = (problem.parameter_count(), problem.residual_count());
    let mut first = Estimate::from_state(start);
    if let Some(prior) = &problem.prior {
        first.intrinsics = prior.start.clone();
    }
    let outcome = lm::minimise(&problem, first, &options.lm)?;
    let estimate = outcome.state;

    // Statistics at the solution.
    let mut jac = DMatrix::zeros(m, n);
    let mut res = DVector::zeros(m);
    lm::linearise(&problem, &estimate, &mut jac, &mut res)?;
    let (info, _) = lm::normal_equations(&jac, &res);
    let residual_ss = res.norm_squared();
    // Marginalise the cameras: the Schur complement is the information on base and tool alone.
    let a = info.view((0, 0), (12, 12)).into_owned();
    let b = info.view((0, 12), (12, n - 12)).into_owned();
    let c = info.view((12, 12), (n - 12, n - 12)).into_owned();
    let schur = match c.clone().cholesky() {
        Some(chol) => &a - &b * chol.solve(&b.transpose()),
        None => a.clone(),
    };
    let mut covariance = Covariance::from_normal_matrix(
        BASE_TOOL_NAMES.to_vec(),
        &schur,
        residual_ss,
        m.saturating_sub(n - 12),
    );
    covariance.condition_number = {
        let e = info.clone().symmetric_eigen().eigenvalues;
        if e.min() > 0.0 {
            e.max() / e.min()
        } else {
            f64::INFINITY
        }
    };
    let full_inverse = info
        .clone()
        .try_inverse()
        .unwrap_or_else(|| DMatrix::from_element(n, n, f64::NAN));
    // Honest uncertainty: a static camera sees the same world-rig corner with the same error in
    // every image (print and detection bias do not average out), and the images of one stop
    // share that stop's errors. So the scores are summed per world corner and per stop before
    // the sandwich estimate (cluster-robust covariance), instead of trusting each corner of
    // each image as independent.
    let full_covariance = cluster_robust_covariance(images, &jac, &res, &full_inverse)
        .unwrap_or_else(|| &full_inverse * covariance.residual_variance);
    covariance.replace_matrix(full_covariance.view((0, 0), (12, 12)).into_owned());
    let stops = {
        let mut s: Vec<i64> = images.iter().map(|i| i.stop).collect();
        s.sort_unstable();
        s.dedup();
        s.len()
    };
    // The cameras are determined by the world rig's corners in every image; the base and the
    // tool by the stops.
    covariance.require_redundancy(Redundancy {
        stops,
        equations_per_stop: EQUATIONS_PER_STOP,
        unknowns: 12,
    });
    let camera_std = (0..projections.len())
        .map(|k| {
            let s = |i: usize| {
                full_covariance[(12 + 6 * k + i, 12 + 6 * k + i)]
                    .max(0.0)
                    .sqrt()
            };
            (
                [s(0), s(1), s(2)],
                [s(3).to_degrees(), s(4).to_degrees(), s(5).to_degrees()],
            )
        })
        .collect();
    let intrinsics_std = estimate
        .intrinsics
        .iter()
        .enumerate()
        .map(|(k, values)| {
            let at = problem.intrinsics_offset(k);
            (0..values.len())
                .map(|i| full_covariance[(at + i, at + i)].max(0.0).sqrt())
                .collect()
        })
        .collect();

    let rms = |(s, n): (f64, usize)| if n > 0 { (s / n as f64).sqrt() } else { 0.0 };
    let (mut all, mut world, mut tool) = ((0.0, 0usize), (0.0, 0usize), (0.0, 0usize));
    let mut image_rms_px = Vec::with_capacity(images.len());
    let mut image_tool_mean_residual_px = Vec::with_capacity(images.len());
    for (image, pixels) in images.iter().zip(problem.model_pixels(&estimate)?) {
        let (mut w, mut t, mut mean) = ((0.0, 0usize), (0.0, 0usize), Vector2::zeros());
        for (c, uv) in image.corners.iter().zip(pixels) {
            let e2 = (uv - c.pixel).norm_squared();
            all = (all.0 + e2, all.1 + 1);
            let (slot, own) = if c.rig == CornerRig::World {
                (&mut world, &mut w)
            } else {
                (&mut tool, &mut t)
            };
            *slot = (slot.0 + e2, slot.1 + 1);
            *own = (own.0 + e2, own.1 + 1);
            if c.rig == CornerRig::Tool {
                mean += uv - c.pixel;
            }
        }
        image_rms_px.push((rms(t), rms(w)));
        image_tool_mean_residual_px.push(if t.1 > 0 { mean / t.1 as f64 } else { mean });
    }
    Ok(BundleResult {
        state: estimate.to_state(),
        termination: outcome.termination,
        iterations: outcome.iterations,
        rms_px: rms(all),
        world_rms_px: rms(world),
        tool_rms_px: rms(tool),
        corners: all.1,
        image_rms_px,
        image_tool_mean_residual_px,
        base_tool_covariance: covariance,
        camera_std,
        intrinsics: estimate.intrinsics.clone(),
        intrinsics_std,
    })
}

/// The adjustment as a `Solution`, so it prints and serialises like `identify`'s.
/// `observations` are the per-image measurements of world_from_tool (from per-image rig poses)
/// the adjustment started from: the 3-D residual against them is reported for comparison with
/// `identify`. `cameras` is how many cameras were adjusted.
pub fn solution(result: &BundleResult, observations: &[Observation], cameras: usize) -> Solution {
    let state = &result.state;
    let cov = result.base_tool_covariance.clone();
    let base_rotvec = log_so3(&rotation_matrix(&state.world_from_base)).map(f64::to_degrees);
    let tool_rotvec = log_so3(&rotation_matrix(&state.flange_from_tool)).map(f64::to_degrees);
    let (bt, tt) = (
        state.world_from_base.translation.vector,
        state.flange_from_tool.translation.vector,
    );
    let values = [
        bt.x,
        bt.y,
        bt.z,
        base_rotvec.x,
        base_rotvec.y,
        base_rotvec.z,
        tt.x,
        tt.y,
        tt.z,
        tool_rotvec.x,
        tool_rotvec.y,
        tool_rotvec.z,
    ];
    let parameters: Vec<Parameter> = BASE_TOOL_NAMES
        .iter()
        .enumerate()
        .map(|(i, &name)| {
            let rotation = matches!(i, 3..=5 | 9..=11);
            let to_unit = if rotation { 1f64.to_degrees() } else { 1.0 };
            Parameter {
                name,
                value: values[i],
                std: cov.std(i).map(|s| s * to_unit),
                unit: if rotation { "deg" } else { "mm" },
            }
        })
        .collect();
    // The 3-D residual of the per-image measurements against the adjusted model.
    let model =
        |o: &Observation| state.world_from_base * o.base_from_flange * state.flange_from_tool;
    let (mut pos, mut rot) = (0.0, 0.0);
    for o in observations {
        let m = model(o);
        pos += (m.translation.vector - o.position_mm).norm_squared();
        if let Some(r) = o.rotation {
            rot += rotation_angle_deg(&(r.transpose() * rotation_matrix(&m))).powi(2);
        }
    }
    let n = observations.len().max(1) as f64;
    let rms_mm = (pos / n).sqrt();
    let spread_mm = measurement_spread_mm(observations);
    let mut findings: Vec<String> = residual_scale_finding(rms_mm, spread_mm)
        .into_iter()
        .collect();
    findings.extend(stats::findings(&cov, &parameters));
    if cameras > 1 {
        findings.push(format!(
            "{cameras} cameras adjusted together: one c_from_b each, one base and tool for all"
        ));
    }
    Solution {
        model: ModelKind::Bundle,
        termination: result.termination.clone(),
        iterations: result.iterations,
        measurements: observations.len(),
        stops: distinct_stops(observations),
        base_rotation: rotation_matrix(&state.world_from_base),
        base_translation_mm: bt,
        tool_rotation: rotation_matrix(&state.flange_from_tool),
        tool_translation_mm: tt,
        tool_rotation_estimated: true,
        scale_error_pct: None,
        rms_mm,
        measurement_spread_mm: spread_mm,
        rms_deg: Some((rot / n).sqrt()),
        orientation_weight_mm_per_rad: None,
        parameters,
        covariance: cov,
        findings,
    }
}

/// Which cluster a corner's rows belong to, along one dimension of the two-way clustering. A
/// corner is named by its identity (marker id and corner index within its rig).
#[derive(Clone, Copy, PartialEq, Eq, Hash)]
enum Cluster {
    /// A world-rig corner of one camera: the same error in every image.
    WorldCorner {
        camera: usize,
        marker_id: u32,
        corner: u8,
    },
    /// The tool-rig corners of one stop (all its images): errors shared by that stop.
    ToolStop(i64),
    /// One tool-rig corner over all stops: errors fixed in the rig (print, detection bias).
    ToolCorner { marker_id: u32, corner: u8 },
    /// One tool-rig corner at one stop: the intersection of the two above.
    ToolCornerAtStop {
        stop: i64,
        marker_id: u32,
        corner: u8,
    },
}

/// The meat `sum_g s_g s_g^T * G/(G-1)` of a sandwich with the scores summed per cluster.
fn meat(scores: &[(Cluster, DVector<f64>)], n: usize) -> (DMatrix<f64>, usize) {
    use std::collections::HashMap;
    let mut sums: HashMap<Cluster, DVector<f64>> = HashMap::new();
    for (key, s) in scores {
        *sums.entry(*key).or_insert_with(|| DVector::zeros(n)) += s;
    }
    let g = sums.len();
    let mut m = DMatrix::zeros(n, n);
    for s in sums.values() {
        m += s * s.transpose();
    }
    (m * (g as f64 / (g.max(2) - 1) as f64), g)
}

/// Two-way cluster-robust sandwich covariance `A^-1 (M_stop + M_corner - M_both) A^-1`.
/// World-rig corners form one cluster each across all images (a static camera sees the same
/// error every time). Tool-rig corners are clustered two ways: by stop (the images of one stop
/// share its errors) and by rig corner (an error fixed in the rig recurs at every stop), with
/// the intersection subtracted once. `None` with too few clusters to estimate the meat; a
/// two-way estimate that is not positive definite falls back to the larger one-way one.
fn cluster_robust_covariance(
    images: &[ImageObservation],
    jac: &DMatrix<f64>,
    res: &DVector<f64>,
    information_inverse: &DMatrix<f64>,
) -> Option<DMatrix<f64>> {
    let n = jac.ncols();
    let (mut by_stop, mut by_corner, mut by_both) = (Vec::new(), Vec::new(), Vec::new());
    let mut row = 0;
    for image in images {
        for c in &image.corners {
            let score = jac.rows(row, 2).tr_mul(&res.rows(row, 2));
            row += 2;
            let (marker_id, corner) = (c.marker_id, c.corner);
            match c.rig {
                CornerRig::World => {
                    let key = Cluster::WorldCorner {
                        camera: image.camera,
                        marker_id,
                        corner,
                    };
                    by_stop.push((key, score.clone()));
                    by_corner.push((key, score.clone()));
                    by_both.push((key, score));
                }
                CornerRig::Tool => {
                    let stop = image.stop;
                    by_stop.push((Cluster::ToolStop(stop), score.clone()));
                    by_corner.push((Cluster::ToolCorner { marker_id, corner }, score.clone()));
                    by_both.push((
                        Cluster::ToolCornerAtStop {
                            stop,
                            marker_id,
                            corner,
                        },
                        score,
                    ));
                }
            }
        }
    }
    let (stop_meat, stop_clusters) = meat(&by_stop, n);
    if stop_clusters < 2 * n {
        return None;
    }
    let (corner_meat, _) = meat(&by_corner, n);
    let (both_meat, _) = meat(&by_both, n);
    let sandwich = |m: &DMatrix<f64>| information_inverse * m * information_inverse;
    let two_way = sandwich(&(&stop_meat + &corner_meat - &both_meat));
    if two_way.clone().cholesky().is_some() {
        return Some(two_way);
    }
    let (by_stop, by_corner) = (sandwich(&stop_meat), sandwich(&corner_meat));
    Some(if by_stop.trace() >= by_corner.trace() {
        by_stop
    } else {
        by_corner
    })
}

/// Exposes the residual and Jacobian (unweighted) for derivative checks and the pose advice.
#[doc(hidden)]
pub fn residual_and_jacobian<P: Projection>(
    images: &[ImageObservation],
    projections: &[P],
    state: &BundleState,
    step: Option<&DVector<f64>>,
) -> Result<(DVector<f64>, DMatrix<f64>), BundleError> {
    residual_and_jacobian_refining(images, projections, state, None, step)
}

/// [`residual_and_jacobian`] with the cameras' intrinsics refined under `prior` (at their
/// given values, then moved by `step`'s last entries).
#[doc(hidden)]
pub fn residual_and_jacobian_refining<P: Projection>(
    images: &[ImageObservation],
    projections: &[P],
    state: &BundleState,
    prior: Option<&IntrinsicsPrior>,
    step: Option<&DVector<f64>>,
) -> Result<(DVector<f64>, DMatrix<f64>), BundleError> {
    use lm::Problem as _;
    check_input(images, projections, state)?;
    let problem = Problem::new(images, projections, RobustLoss::None).with_prior(prior)?;
    let mut estimate = Estimate::from_state(state);
    if let Some(p) = &problem.prior {
        estimate.intrinsics = p.start.clone();
    }
    if let Some(s) = step {
        estimate = estimate.plus(s);
    }
    let (n, m) = (problem.parameter_count(), problem.residual_count());
    let mut jac = DMatrix::zeros(m, n);
    let mut res = DVector::zeros(m);
    problem.evaluate(&estimate, &mut res, Some(&mut jac))?;
    Ok((res, jac))
}

/// A world-rig or tool-rig corner's model pixel, for reports and tests.
pub fn model_pixel<P: Projection>(
    projection: &P,
    state: &BundleState,
    camera: usize,
    base_from_flange: &Pose,
    corner: &CornerObservation,
) -> Option<Vector2<f64>> {
    let camera_from_world = state.camera_from_world[camera];
    let p = Point3::from(corner.rig_point_mm);
    let in_camera = match corner.rig {
        CornerRig::World => camera_from_world * p,
        CornerRig::Tool => {
            camera_from_world
                * state.world_from_base
                * base_from_flange
                * state.flange_from_tool
                * p
        }
    };
    projection.project(&in_camera.coords)
}

#[cfg(test)]
mod tests;
