//! The rigid model: world_from_base (b_from_0) in SE(3) and the full flange_from_tool (6_from_e),
//! a model on the one Levenberg-Marquardt loop ([`super::lm`]).
//!
//! Parameters (the step's layout): base translation (3, mm), a small base rotation about the
//! base frame's own axes (3, rad), tool translation (3, mm), then, when the measurements have
//! orientations, a small tool rotation about the tool frame's axes (3, rad), then, when asked
//! for, a scale error k of the measurements (1): measured = (1 + k) * model.
//!
//! The model of a measurement is the chain
//! `world_from_tool = world_from_base * base_from_flange(q) * flange_from_tool`. Residuals per
//! measurement: position `(1 + k) * world_from_tool.translation - p_measured` (mm) and, with
//! orientations, `w * log(R_measured^T * world_from_tool.rotation)` (rad times w mm/rad, so both
//! blocks are in millimetres). The default w is 100 mm/rad (1 mm of position residual counts as
//! much as 0.57 deg of orientation residual, about the ratio of a 1.2 m camera view's noise);
//! with `OrientationWeight::Auto` it is estimated from the data instead (position residual rms
//! over orientation residual rms, re-solved until stable). Pure.

use nalgebra::{DMatrix, DVector, Matrix3, Vector3};

use super::initial::{initial_guess, InitialGuess};
use super::lm::{self, LmOptions};
use super::stats::{self, Covariance, Redundancy};
use super::{
    check_determined, distinct_stops, measurement_spread_mm, residual_scale_finding, ModelKind,
    Observation, Parameter, RobustLoss, Solution, SolveError, Termination,
};
use crate::geometry::{
    exp_so3, left_jacobian_inverse_so3, log_so3, nearest_rotation, pose_from_parts, skew, SplitPose,
};

#[derive(Debug, Clone)]
pub struct RigidOptions {
    /// Use the orientations of b_from_e when the log has them (default true).
    pub use_orientations: bool,
    /// Weight of the orientation residual (default 100 mm per rad).
    pub orientation_weight: OrientationWeight,
    /// Robust loss on each residual block (default none).
    pub loss: RobustLoss,
    /// Also fit a scale error of the measurements, reported in percent (default false).
    pub fit_scale: bool,
    /// Start here instead of the closed-form guess from the data.
    pub initial: Option<InitialGuess>,
    /// Iteration limits, convergence thresholds and damping (defaults: [`LmOptions`]'s; the
    /// limit counts per solve, and `OrientationWeight::Auto` solves up to 6 times).
    pub lm: LmOptions,
}

impl Default for RigidOptions {
    fn default() -> Self {
        RigidOptions {
            use_orientations: true,
            orientation_weight: OrientationWeight::Fixed(DEFAULT_ORIENTATION_WEIGHT_MM_PER_RAD),
            loss: RobustLoss::None,
            fit_scale: false,
            initial: None,
            lm: LmOptions::default(),
        }
    }
}

/// How orientation residuals are weighted against position residuals.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum OrientationWeight {
    /// mm of position residual per rad of orientation residual.
    Fixed(f64),
    /// Estimated from the residuals (variance components), starting from the default.
    Auto,
}

/// Default orientation weight: 1 mm of position residual counts as much as 0.57 deg of
/// orientation residual, about the noise ratio of a rig seen from 1.2 m. On the published
/// simulation B, any weight from 10 to 150 mm/rad gives the same base within 0.06 mm.
pub const DEFAULT_ORIENTATION_WEIGHT_MM_PER_RAD: f64 = 100.0;
/// The largest orientation weight, mm per rad (0.00057 deg of orientation residual then count
/// as much as 1 mm): beyond it the position residuals no longer count.
pub const MAX_ORIENTATION_WEIGHT_MM_PER_RAD: f64 = 1e5;
/// The automatic weight stays within these bounds (mm per rad).
const ORIENTATION_WEIGHT_BOUNDS: (f64, f64) = (1.0, MAX_ORIENTATION_WEIGHT_MM_PER_RAD);
/// Fewest distinct stops the rigid model can be solved from: two stops leave the rotation about
/// their relative motion's axis free, and the closed-form start needs three points in a plane.
const MIN_STOPS: usize = 3;

impl InitialGuess {
    /// From `--initial`: 9 numbers (x0 y0 z0 [mm], rx0 ry0 rz0 [rotation vector, rad],
    /// xe ye ze [mm]), 12 (plus rxe rye rze [rad]), or the paper's 15 (its affine matrix is
    /// projected to the nearest rotation).
    pub fn from_numbers(v: &[f64]) -> Result<Self, SolveError> {
        let t = |i: usize| Vector3::new(v[i], v[i + 1], v[i + 2]);
        match v.len() {
            9 | 12 => Ok(InitialGuess {
                world_from_base: pose_from_parts(&exp_so3(&t(3)), &t(0)),
                tool_rotation: if v.len() == 12 {
                    exp_so3(&t(9))
                } else {
                    Matrix3::identity()
                },
                tool_translation_mm: t(6),
            }),
            15 => Ok(InitialGuess {
                world_from_base: pose_from_parts(
                    &nearest_rotation(&Matrix3::from_column_slice(&v[3..12])),
                    &t(0),
                ),
                tool_rotation: Matrix3::identity(),
                tool_translation_mm: t(12),
            }),
            got => Err(SolveError::InitialLength {
                model: "rigid",
                expected: "9, 12 or 15",
                got,
            }),
        }
    }
}

/// The estimate being refined.
#[derive(Debug, Clone)]
struct State {
    world_from_base: SplitPose,
    flange_from_tool: SplitPose,
    /// k: measured = (1 + k) * model
    scale_error: f64,
}

/// Which parameters are free and where they sit in the step vector.
#[derive(Debug, Clone, Copy)]
struct Layout {
    tool_rotation: bool,
    scale: bool,
}

impl Layout {
    fn len(self) -> usize {
        9 + if self.tool_rotation { 3 } else { 0 } + usize::from(self.scale)
    }
    fn scale_index(self) -> usize {
        if self.tool_rotation {
            12
        } else {
            9
        }
    }
    fn rows_per_measurement(self) -> usize {
        if self.tool_rotation {
            6
        } else {
            3
        }
    }
    fn names(self) -> Vec<&'static str> {
        let mut n = vec!["x0", "y0", "z0", "rx0", "ry0", "rz0", "xe", "ye", "ze"];
        if self.tool_rotation {
            n.extend(["rxe", "rye", "rze"]);
        }
        if self.scale {
            n.push("scale_pct");
        }
        n
    }
}

impl State {
    fn from_guess(guess: &InitialGuess, scale_error: f64) -> Self {
        State {
            world_from_base: SplitPose::from_pose(&guess.world_from_base),
            flange_from_tool: SplitPose {
                rotation: guess.tool_rotation,
                translation_mm: guess.tool_translation_mm,
            },
            scale_error,
        }
    }

    fn plus(&self, step: &DVector<f64>, layout: Layout) -> State {
        let v = |i: usize| Vector3::new(step[i], step[i + 1], step[i + 2]);
        let (base, tool) = (&self.world_from_base, &self.flange_from_tool);
        State {
            world_from_base: SplitPose {
                rotation: base.rotation * exp_so3(&v(3)),
                translation_mm: base.translation_mm + v(0),
            },
            flange_from_tool: SplitPose {
                rotation: if layout.tool_rotation {
                    tool.rotation * exp_so3(&v(9))
                } else {
                    tool.rotation
                },
                translation_mm: tool.translation_mm + v(6),
            },
            scale_error: if layout.scale {
                self.scale_error + step[layout.scale_index()]
            } else {
                self.scale_error
            },
        }
    }
}

struct Problem<'a> {
    observations: &'a [Observation],
    /// Each measurement's base_from_flange, split once.
    base_from_flange: Vec<SplitPose>,
    layout: Layout,
    weight_mm_per_rad: f64,
    loss: RobustLoss,
}

impl<'a> Problem<'a> {
    fn new(
        observations: &'a [Observation],
        layout: Layout,
        weight_mm_per_rad: f64,
        loss: RobustLoss,
    ) -> Self {
        Problem {
            observations,
            base_from_flange: observations
                .iter()
                .map(|o| SplitPose::from_pose(&o.base_from_flange))
                .collect(),
            layout,
            weight_mm_per_rad,
            loss,
        }
    }

    /// Per-component rms of the raw position (mm) and orientation (rad) residuals.
    fn residual_rms(&self, s: &State) -> (f64, Option<f64>) {
        use lm::Problem as _;
        let mut res = DVector::zeros(self.residual_count());
        let Ok(()) = self.evaluate(s, &mut res, None);
        let rows = self.layout.rows_per_measurement();
        let n = self.observations.len() as f64;
        let (mut pos, mut rot) = (0.0, 0.0);
        for i in 0..self.observations.len() {
            pos += res.rows(rows * i, 3).norm_squared();
            if self.layout.tool_rotation {
                rot += res.rows(rows * i + 3, 3).norm_squared();
            }
        }
        let w = self.weight_mm_per_rad;
        (
            (pos / n).sqrt(),
            self.layout.tool_rotation.then(|| (rot / n).sqrt() / w),
        )
    }
}

impl lm::Problem for Problem<'_> {
    type State = State;
    type Error = std::convert::Infallible;

    fn parameter_count(&self) -> usize {
        self.layout.len()
    }

    fn residual_count(&self) -> usize {
        self.layout.rows_per_measurement() * self.observations.len()
    }

    /// The position block and the orientation block of a measurement each go through the loss.
    fn block_rows(&self) -> usize {
        3
    }

    fn loss(&self) -> RobustLoss {
        self.loss
    }

    fn evaluate(
        &self,
        s: &State,
        res: &mut DVector<f64>,
        mut jac: Option<&mut DMatrix<f64>>,
    ) -> Result<(), Self::Error> {
        let layout = self.layout;
        let rows = layout.rows_per_measurement();
        let w = self.weight_mm_per_rad;
        let scale = 1.0 + s.scale_error;
        let (world_from_base, flange_from_tool) = (&s.world_from_base, &s.flange_from_tool);
        let n = layout.len();
        // Every entry is written, the zeros of each block too: no pass over the whole matrix.
        for (i, (obs, base_from_flange)) in self
            .observations
            .iter()
            .zip(&self.base_from_flange)
            .enumerate()
        {
            let row = rows * i;
            // The tool rig's origin, right to left along
            // world_from_base * base_from_flange * flange_from_tool.
            let in_base = base_from_flange.apply(&flange_from_tool.translation_mm);
            let in_world = world_from_base.apply(&in_base);
            res.rows_mut(row, 3)
                .copy_from(&(scale * in_world - obs.position_mm));
            let world_from_flange_rotation = world_from_base.rotation * base_from_flange.rotation;
            if let Some(j) = jac.as_deref_mut() {
                j.view_mut((row, 0), (3, 3))
                    .copy_from(&(scale * Matrix3::identity()));
                j.view_mut((row, 3), (3, 3))
                    .copy_from(&(-scale * world_from_base.rotation * skew(&in_base)));
                j.view_mut((row, 6), (3, 3))
                    .copy_from(&(scale * world_from_flange_rotation));
                j.view_mut((row, 9), (3, n - 9)).fill(0.0);
                if layout.scale {
                    j.view_mut((row, layout.scale_index()), (3, 1))
                        .copy_from(&in_world);
                }
            }
            if layout.tool_rotation {
                let measured = obs.rotation.expect(
                    "layout has tool rotation only when every measurement has an orientation",
                );
                let world_from_tool_rotation =
                    world_from_flange_rotation * flange_from_tool.rotation;
                let phi = log_so3(&(measured.transpose() * world_from_tool_rotation));
                res.rows_mut(row + 3, 3).copy_from(&(w * phi));
                if let Some(j) = jac.as_deref_mut() {
                    let jr_inv = w * left_jacobian_inverse_so3(&phi).transpose();
                    let base_from_tool_rotation =
                        base_from_flange.rotation * flange_from_tool.rotation;
                    j.view_mut((row + 3, 0), (3, 3)).fill(0.0);
                    j.view_mut((row + 3, 3), (3, 3))
                        .copy_from(&(jr_inv * base_from_tool_rotation.transpose()));
                    j.view_mut((row + 3, 6), (3, 3)).fill(0.0);
                    j.view_mut((row + 3, 9), (3, 3)).copy_from(&jr_inv);
                    j.view_mut((row + 3, 12), (3, n - 12)).fill(0.0);
                }
            }
        }
        Ok(())
    }

    fn retract(&self, s: &State, step: &DVector<f64>) -> State {
        s.plus(step, self.layout)
    }
}

/// Identifies world_from_base (b_from_0) and flange_from_tool (6_from_e) with the rigid model.
pub fn solve(observations: &[Observation], options: &RigidOptions) -> Result<Solution, SolveError> {
    let with_orientation = options.use_orientations
        && !observations.is_empty()
        && observations.iter().all(|o| o.rotation.is_some());
    let layout = Layout {
        tool_rotation: with_orientation,
        scale: options.fit_scale,
    };
    let (unknowns, rows) = (layout.len(), layout.rows_per_measurement());
    check_determined(
        "rigid",
        observations,
        rows,
        unknowns,
        MIN_STOPS.max(unknowns.div_ceil(rows)),
    )?;
    let guess = match &options.initial {
        Some(g) => g.clone(),
        None => initial_guess(observations)?,
    };
    let mut start = State::from_guess(&guess, 0.0);
    if !with_orientation {
        start.flange_from_tool.rotation = Matrix3::identity();
    }
    let mut problem = Problem::new(
        observations,
        layout,
        match options.orientation_weight {
            OrientationWeight::Fixed(w) => w,
            OrientationWeight::Auto => DEFAULT_ORIENTATION_WEIGHT_MM_PER_RAD,
        },
        options.loss,
    );

    let minimise = |problem: &Problem, start| {
        let Ok(outcome) = lm::minimise(problem, start, &options.lm);
        outcome
    };
    let outcome = minimise(&problem, start);
    let (mut state, mut termination, mut iterations) =
        (outcome.state, outcome.termination, outcome.iterations);
    if with_orientation && options.orientation_weight == OrientationWeight::Auto {
        // Variance-component estimation: weight each block by its own noise level.
        for _ in 0..5 {
            let (pos_rms, rot_rms) = problem.residual_rms(&state);
            let rot_rms = rot_rms.expect("orientation layout");
            let (lo, hi) = ORIENTATION_WEIGHT_BOUNDS;
            let estimated = if rot_rms > 0.0 {
                (pos_rms / rot_rms).clamp(lo, hi)
            } else {
                hi
            };
            if (estimated / problem.weight_mm_per_rad - 1.0).abs() < 0.01 {
                break;
            }
            problem.weight_mm_per_rad = estimated;
            let outcome = minimise(&problem, state);
            state = outcome.state;
            termination = outcome.termination;
            iterations += outcome.iterations;
        }
    }
    Ok(report(&problem, &state, termination, iterations))
}

fn report(
    problem: &Problem,
    state: &State,
    termination: Termination,
    iterations: usize,
) -> Solution {
    use lm::Problem as _;
    let layout = problem.layout;
    let (n, m) = (problem.parameter_count(), problem.residual_count());
    let mut jac = DMatrix::zeros(m, n);
    let mut res = DVector::zeros(m);
    let Ok(_) = lm::linearise(problem, state, &mut jac, &mut res);
    let (jtj, _) = lm::normal_equations(&jac, &res);
    let names = layout.names();
    let mut covariance = Covariance::from_normal_matrix(names.clone(), &jtj, res.norm_squared(), m);
    let stops: Vec<i64> = problem.observations.iter().map(|o| o.stop).collect();
    covariance.cluster_by_stop(&jac, &res, layout.rows_per_measurement(), &stops);
    let stop_count = distinct_stops(problem.observations);
    covariance.require_redundancy(Redundancy {
        stops: stop_count,
        equations_per_stop: layout.rows_per_measurement(),
        unknowns: n,
    });

    let (base, tool) = (&state.world_from_base, &state.flange_from_tool);
    let base_rotvec_deg = log_so3(&base.rotation).map(f64::to_degrees);
    let tool_rotvec_deg = log_so3(&tool.rotation).map(f64::to_degrees);
    let mut parameters = Vec::with_capacity(n);
    for (i, &name) in names.iter().enumerate() {
        let (value, unit, to_unit) = match i {
            0..=2 => (base.translation_mm[i], "mm", 1.0),
            3..=5 => (base_rotvec_deg[i - 3], "deg", 1f64.to_degrees()),
            6..=8 => (tool.translation_mm[i - 6], "mm", 1.0),
            9..=11 if layout.tool_rotation => (tool_rotvec_deg[i - 9], "deg", 1f64.to_degrees()),
            _ => (state.scale_error * 100.0, "%", 100.0),
        };
        parameters.push(Parameter {
            name,
            value,
            std: covariance.std(i).map(|s| s * to_unit),
            unit,
        });
    }

    let (pos_rms_component, rot_rms) = problem.residual_rms(state);
    let spread_mm = measurement_spread_mm(problem.observations);
    // A residual that says the model explains nothing comes first: it is not the path's fault.
    let mut findings: Vec<String> = residual_scale_finding(pos_rms_component, spread_mm)
        .into_iter()
        .collect();
    findings.extend(stats::findings(&covariance, &parameters));
    if !layout.tool_rotation {
        findings.push(
            "the log has no orientations: the tool rotation is not identified and is reported as identity; only the tool offset (xe, ye, ze) is".into(),
        );
    }
    if layout.scale {
        let p = parameters.last().expect("scale parameter");
        if let Some(std) = p.std {
            if p.value.abs() > 3.0 * std && p.value.abs() > 0.1 {
                let direction = if p.value > 0.0 { "long" } else { "short" };
                findings.push(format!(
                    "the measurements are {:.2} % too {direction} (std {std:.2} %): check the marker sizes in the rig file and the camera's focal length",
                    p.value.abs()
                ));
            }
        }
    }
    Solution {
        model: ModelKind::Rigid,
        termination,
        iterations,
        measurements: problem.observations.len(),
        stops: stop_count,
        base_rotation: base.rotation,
        base_translation_mm: base.translation_mm,
        tool_rotation: tool.rotation,
        tool_translation_mm: tool.translation_mm,
        tool_rotation_estimated: layout.tool_rotation,
        scale_error_pct: layout.scale.then_some(state.scale_error * 100.0),
        rms_mm: pos_rms_component,
        measurement_spread_mm: spread_mm,
        rms_deg: rot_rms.map(f64::to_degrees),
        orientation_weight_mm_per_rad: layout.tool_rotation.then_some(problem.weight_mm_per_rad),
        parameters,
        covariance,
        findings,
    }
}

/// Exposes the residual and Jacobian of the rigid model for derivative checks.
#[doc(hidden)]
pub mod check {
    use super::*;

    /// (residual, Jacobian) at `guess` (+ scale error k) for the given options.
    pub fn residual_and_jacobian(
        observations: &[Observation],
        guess: &InitialGuess,
        scale_error: f64,
        with_orientation: bool,
        fit_scale: bool,
        weight_mm_per_rad: f64,
    ) -> (DVector<f64>, DMatrix<f64>) {
        use lm::Problem as _;
        let layout = Layout {
            tool_rotation: with_orientation,
            scale: fit_scale,
        };
        let problem = Problem::new(observations, layout, weight_mm_per_rad, RobustLoss::None);
        let state = State::from_guess(guess, scale_error);
        let mut jac = DMatrix::zeros(problem.residual_count(), problem.parameter_count());
        let mut res = DVector::zeros(problem.residual_count());
        let Ok(()) = problem.evaluate(&state, &mut res, Some(&mut jac));
        (res, jac)
    }

    /// The residual after applying a step in the solver's parameterisation.
    pub fn residual_after_step(
        observations: &[Observation],
        guess: &InitialGuess,
        scale_error: f64,
        with_orientation: bool,
        fit_scale: bool,
        weight_mm_per_rad: f64,
        step: &DVector<f64>,
    ) -> DVector<f64> {
        let layout = Layout {
            tool_rotation: with_orientation,
            scale: fit_scale,
        };
        let state = State::from_guess(guess, scale_error).plus(step, layout);
        let moved = InitialGuess {
            world_from_base: state.world_from_base.to_pose(),
            tool_rotation: state.flange_from_tool.rotation,
            tool_translation_mm: state.flange_from_tool.translation_mm,
        };
        residual_and_jacobian(
            observations,
            &moved,
            state.scale_error,
            with_orientation,
            fit_scale,
            weight_mm_per_rad,
        )
        .0
    }
}
