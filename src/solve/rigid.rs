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

use nalgebra::{DMatrix, DVector, Matrix3, SMatrix, SVector, Vector3};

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
    /// Consecutive measurements of one stop at one joint reading: the model's prediction and
    /// its Jacobian are the same for all of them (see [`Problem::sums`]).
    runs: Vec<Run>,
    layout: Layout,
    weight_mm_per_rad: f64,
    loss: RobustLoss,
}

/// Measurements `start..end`, of one stop, with one base_from_flange (split once).
#[derive(Debug, Clone, Copy)]
struct Run {
    start: usize,
    end: usize,
    stop: i64,
    base_from_flange: SplitPose,
}

/// The most parameters of the rigid model (9, 3 of tool rotation, 1 of scale).
const MAX_PARAMETERS: usize = 13;
type Wide = SMatrix<f64, MAX_PARAMETERS, MAX_PARAMETERS>;

/// With this many measurements or more, a pass is summed on threads (below, a thread costs
/// about what it saves).
const PARALLEL_SUMS_MIN_MEASUREMENTS: usize = 2000;
/// The fixed parts of a pass summed on threads.
const SUM_PARTS: usize = 4;

/// A part of a pass's sums (see [`Problem::sums`]).
struct PartSums {
    jtj: Wide,
    gradient: SVector<f64, MAX_PARAMETERS>,
    cost: f64,
    weighted_ss: f64,
    position_ss_mm2: f64,
    orientation_ss_rad2: f64,
    run_scores: Vec<(i64, DVector<f64>)>,
}

impl PartSums {
    fn zero() -> Self {
        PartSums {
            jtj: Wide::zeros(),
            gradient: SVector::zeros(),
            cost: 0.0,
            weighted_ss: 0.0,
            position_ss_mm2: 0.0,
            orientation_ss_rad2: 0.0,
            run_scores: Vec::new(),
        }
    }

    fn add(&mut self, other: PartSums) {
        self.jtj += other.jtj;
        self.gradient += other.gradient;
        self.cost += other.cost;
        self.weighted_ss += other.weighted_ss;
        self.position_ss_mm2 += other.position_ss_mm2;
        self.orientation_ss_rad2 += other.orientation_ss_rad2;
        self.run_scores.extend(other.run_scores);
    }
}

/// What one pass over the measurements sums at a state.
struct Sums {
    normal: lm::NormalEquations,
    /// The squared norm of the loss-weighted residual (sum of w |r|^2 over the blocks).
    weighted_ss: f64,
    /// Sums of the raw position residuals' squares (mm^2) and of the orientation residuals'
    /// (rad^2, before the weight).
    position_ss_mm2: f64,
    orientation_ss_rad2: f64,
    /// Each run's part of the gradient (J^T W r of its rows), when asked for: the scores the
    /// clustered covariance sums by stop.
    run_scores: Vec<(i64, DVector<f64>)>,
}

impl<'a> Problem<'a> {
    fn new(
        observations: &'a [Observation],
        layout: Layout,
        weight_mm_per_rad: f64,
        loss: RobustLoss,
    ) -> Self {
        let mut runs: Vec<Run> = Vec::new();
        for (i, o) in observations.iter().enumerate() {
            match runs.last_mut() {
                Some(run)
                    if run.stop == o.stop
                        && observations[i - 1].base_from_flange == o.base_from_flange =>
                {
                    run.end = i + 1
                }
                _ => runs.push(Run {
                    start: i,
                    end: i + 1,
                    stop: o.stop,
                    base_from_flange: SplitPose::from_pose(&o.base_from_flange),
                }),
            }
        }
        Problem {
            observations,
            runs,
            layout,
            weight_mm_per_rad,
            loss,
        }
    }

    /// Per-component rms of the raw position (mm) and orientation (rad) residuals.
    fn residual_rms(&self, s: &State) -> (f64, Option<f64>) {
        self.rms_of(&self.sums(s, false))
    }

    fn rms_of(&self, sums: &Sums) -> (f64, Option<f64>) {
        let n = self.observations.len() as f64;
        (
            (sums.position_ss_mm2 / n).sqrt(),
            self.layout
                .tool_rotation
                .then(|| (sums.orientation_ss_rad2 / n).sqrt()),
        )
    }

    /// One pass over the measurements: the normal equations, the cost and the residuals' sums,
    /// without the stacked Jacobian. Within a run the position rows' Jacobian is one 3 x n
    /// block J_p, so its rows add (sum of w) J_p^T J_p and J_p^T (sum of w r); an orientation
    /// row block is [Jr A, Jr] in the base and tool rotation columns, Jr = w Jl^-1(phi)^T of its
    /// own residual and A the run's tool_from_base rotation, so it adds A^T M A, A^T M, M A and M
    /// with M the sum of weight Jr^T Jr. Equal to the loop's dense path up to rounding
    /// (`own_normal_equations_equal_the_dense_ones`).
    /// The runs are summed in [`SUM_PARTS`] fixed parts, on threads where there are cores, and
    /// the parts added in order: the result does not depend on the machine's core count.
    fn sums(&self, s: &State, with_scores: bool) -> Sums {
        let n = self.layout.len();
        let parts = if self.observations.len() >= PARALLEL_SUMS_MIN_MEASUREMENTS {
            SUM_PARTS
        } else {
            1
        };
        let bounds: Vec<&[Run]> = (0..parts)
            .map(|k| &self.runs[self.runs.len() * k / parts..self.runs.len() * (k + 1) / parts])
            .collect();
        let threads = std::thread::available_parallelism()
            .map_or(1, |t| t.get())
            .min(parts);
        let mut partial: Vec<Option<PartSums>> = (0..parts).map(|_| None).collect();
        if threads < 2 {
            for (k, runs) in bounds.iter().enumerate() {
                partial[k] = Some(self.part_sums(s, runs, with_scores));
            }
        } else {
            // Thread t sums parts t, t + threads, ...
            let by_thread: Vec<Vec<(usize, PartSums)>> = std::thread::scope(|scope| {
                let handles: Vec<_> = (1..threads)
                    .map(|t| {
                        let bounds = &bounds;
                        scope.spawn(move || {
                            (t..parts)
                                .step_by(threads)
                                .map(|k| (k, self.part_sums(s, bounds[k], with_scores)))
                                .collect::<Vec<_>>()
                        })
                    })
                    .collect();
                let mut all = vec![(0..parts)
                    .step_by(threads)
                    .map(|k| (k, self.part_sums(s, bounds[k], with_scores)))
                    .collect::<Vec<_>>()];
                all.extend(handles.into_iter().map(|h| {
                    h.join()
                        .unwrap_or_else(|panic| std::panic::resume_unwind(panic))
                }));
                all
            });
            for (k, part) in by_thread.into_iter().flatten() {
                partial[k] = Some(part);
            }
        }
        let mut total = PartSums::zero();
        for part in partial.into_iter().flatten() {
            total.add(part);
        }
        if self.loss == RobustLoss::None {
            total.cost = 0.5 * total.weighted_ss; // as the loop sums it without a loss
        }
        Sums {
            normal: lm::NormalEquations {
                jtj: DMatrix::from_fn(n, n, |i, j| total.jtj[(i, j)]),
                gradient: DVector::from_fn(n, |i, _| total.gradient[i]),
                cost: total.cost,
            },
            weighted_ss: total.weighted_ss,
            position_ss_mm2: total.position_ss_mm2,
            orientation_ss_rad2: total.orientation_ss_rad2,
            run_scores: total.run_scores,
        }
    }

    /// [`Self::sums`] of some of the runs, in the 13-parameter layout (zero beyond n).
    fn part_sums(&self, s: &State, runs: &[Run], with_scores: bool) -> PartSums {
        let layout = self.layout;
        let n = layout.len();
        let w = self.weight_mm_per_rad;
        let scale = 1.0 + s.scale_error;
        let (world_from_base, flange_from_tool) = (&s.world_from_base, &s.flange_from_tool);
        let mut jtj = Wide::zeros();
        let mut gradient = SVector::<f64, MAX_PARAMETERS>::zeros();
        let (mut cost, mut weighted_ss, mut position_ss_mm2, mut orientation_ss_rad2) =
            (0.0, 0.0, 0.0, 0.0);
        let mut run_scores = Vec::with_capacity(if with_scores { runs.len() } else { 0 });
        for run in runs {
            let base_from_flange = &run.base_from_flange;
            let in_base = base_from_flange.apply(&flange_from_tool.translation_mm);
            let in_world = world_from_base.apply(&in_base);
            let predicted = scale * in_world;
            let world_from_flange_rotation = world_from_base.rotation * base_from_flange.rotation;
            let mut jp = SMatrix::<f64, 3, MAX_PARAMETERS>::zeros();
            jp.fixed_view_mut::<3, 3>(0, 0)
                .copy_from(&(scale * Matrix3::identity()));
            jp.fixed_view_mut::<3, 3>(0, 3)
                .copy_from(&(-scale * world_from_base.rotation * skew(&in_base)));
            jp.fixed_view_mut::<3, 3>(0, 6)
                .copy_from(&(scale * world_from_flange_rotation));
            if layout.scale {
                jp.fixed_view_mut::<3, 1>(0, layout.scale_index())
                    .copy_from(&in_world);
            }
            let (mut sum_w, mut sum_wr) = (0.0, Vector3::zeros());
            let (mut m, mut g) = (Matrix3::zeros(), Vector3::zeros());
            let world_from_tool_rotation = world_from_flange_rotation * flange_from_tool.rotation;
            let tool_from_base_rotation =
                (base_from_flange.rotation * flange_from_tool.rotation).transpose();
            for obs in &self.observations[run.start..run.end] {
                let r = predicted - obs.position_mm;
                let norm = r.norm();
                let weight = self.loss.weight(norm);
                cost += self.loss.cost(norm);
                sum_w += weight;
                sum_wr += weight * r;
                weighted_ss += weight * norm * norm;
                position_ss_mm2 += norm * norm;
                if layout.tool_rotation {
                    let measured = obs.rotation.expect(
                        "layout has tool rotation only when every measurement has an orientation",
                    );
                    let phi = log_so3(&(measured.transpose() * world_from_tool_rotation));
                    let r = w * phi;
                    let norm = r.norm();
                    let weight = self.loss.weight(norm);
                    cost += self.loss.cost(norm);
                    weighted_ss += weight * norm * norm;
                    orientation_ss_rad2 += phi.norm_squared();
                    let jr = w * left_jacobian_inverse_so3(&phi).transpose();
                    let jr_t = jr.transpose();
                    m += weight * (jr_t * jr);
                    g += weight * (jr_t * r);
                }
            }
            let mut run_jtj = sum_w * (jp.transpose() * jp);
            let mut run_gradient = jp.transpose() * sum_wr;
            if layout.tool_rotation {
                let a = tool_from_base_rotation;
                let (at_m, m_a) = (a.transpose() * m, m * a);
                let mut block = run_jtj.fixed_view_mut::<3, 3>(3, 3);
                block += at_m * a;
                let mut block = run_jtj.fixed_view_mut::<3, 3>(3, 9);
                block += at_m;
                let mut block = run_jtj.fixed_view_mut::<3, 3>(9, 3);
                block += m_a;
                let mut block = run_jtj.fixed_view_mut::<3, 3>(9, 9);
                block += m;
                let mut part = run_gradient.fixed_rows_mut::<3>(3);
                part += a.transpose() * g;
                let mut part = run_gradient.fixed_rows_mut::<3>(9);
                part += g;
            }
            jtj += run_jtj;
            gradient += run_gradient;
            if with_scores {
                run_scores.push((
                    run.stop,
                    DVector::from_column_slice(&run_gradient.as_slice()[..n]),
                ));
            }
        }
        PartSums {
            jtj,
            gradient,
            cost,
            weighted_ss,
            position_ss_mm2,
            orientation_ss_rad2,
            run_scores,
        }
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
        let measurements = self
            .runs
            .iter()
            .flat_map(|run| (run.start..run.end).map(move |i| (i, &run.base_from_flange)));
        for (i, base_from_flange) in measurements {
            let obs = &self.observations[i];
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

    fn normal_equations(&self, s: &State) -> Option<Result<lm::NormalEquations, Self::Error>> {
        Some(Ok(self.sums(s, false).normal))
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
    let sums = problem.sums(state, true);
    let names = layout.names();
    let mut covariance =
        Covariance::from_normal_matrix(names.clone(), &sums.normal.jtj, sums.weighted_ss, m);
    covariance.cluster_scores_by_stop(&sums.run_scores, problem.observations.len());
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

    let (pos_rms_component, rot_rms) = problem.rms_of(&sums);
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::robot::RobotModel;
    use crate::sim::synthetic::{self, Recording};
    use lm::Problem as _;

    /// A UR3 log with 3 measurements per stop, some stops split in two runs (order shuffled
    /// by pairs), and a few outliers for the losses to act on.
    fn observations(stops: usize, with_orientations: bool) -> Vec<Observation> {
        let robot = RobotModel::preset("ur3").unwrap();
        let recording = Recording {
            stops,
            measurements_per_stop: 3,
            with_orientations,
            ..Recording::default()
        };
        let cell = synthetic::published_like_ur3_cell();
        let mut log = cell.record(&recording, &mut synthetic::rng_from_seed(3));
        for (i, m) in log.iter_mut().enumerate() {
            if i % 17 == 0 {
                m.position_mm.x += 25.0;
            }
        }
        for pair in (0..log.len() - 4).step_by(9) {
            log.swap(pair + 1, pair + 4);
        }
        solve::observations(&robot, &log)
    }

    use super::super as solve;

    #[test]
    fn own_normal_equations_equal_the_dense_ones() {
        let losses = [
            RobustLoss::None,
            RobustLoss::Huber { scale_mm: 1.0 },
            RobustLoss::Cauchy { scale_mm: 2.0 },
        ];
        // 120 measurements summed in one part; 2100 in parts, on threads where there are cores.
        for (stops, with_orientation) in [(40, true), (40, false), (700, true)] {
            let observations = observations(stops, with_orientation);
            for fit_scale in [false, true] {
                for loss in losses {
                    let layout = Layout {
                        tool_rotation: with_orientation,
                        scale: fit_scale,
                    };
                    let problem = Problem::new(&observations, layout, 80.0, loss);
                    assert!(problem.runs.len() > stops, "some stops are split in runs");
                    // Away from the solution, so every block's weight and phi differ.
                    let guess = initial_guess(&observations).unwrap();
                    let mut state = State::from_guess(&guess, 0.002);
                    state.world_from_base.translation_mm.x += 3.0;
                    state.flange_from_tool.rotation *= exp_so3(&Vector3::new(0.01, -0.02, 0.0));
                    let (n, m) = (problem.parameter_count(), problem.residual_count());
                    let mut jac = DMatrix::zeros(m, n);
                    let mut res = DVector::zeros(m);
                    let Ok(cost) = lm::linearise(&problem, &state, &mut jac, &mut res);
                    let (jtj, gradient) = lm::normal_equations(&jac, &res);
                    let sums = problem.sums(&state, true);
                    let case =
                        format!("orientation {with_orientation}, scale {fit_scale}, {loss:?}");
                    let relative = |a: f64, b: f64| (a - b).abs() / b.abs().max(1.0);
                    assert!(relative(sums.normal.cost, cost) < 1e-10, "{case}");
                    assert!(
                        relative(sums.weighted_ss, res.norm_squared()) < 1e-10,
                        "{case}"
                    );
                    let scale = jtj.amax();
                    assert!((&sums.normal.jtj - &jtj).amax() < 1e-10 * scale, "{case}");
                    assert!(
                        (&sums.normal.gradient - &gradient).amax() < 1e-10 * gradient.amax(),
                        "{case}"
                    );
                    // The clustered covariance from run scores, against the dense one.
                    let names = layout.names();
                    let mut dense =
                        Covariance::from_normal_matrix(names.clone(), &jtj, res.norm_squared(), m);
                    let stops: Vec<i64> = observations.iter().map(|o| o.stop).collect();
                    assert!(dense.cluster_by_stop(
                        &jac,
                        &res,
                        layout.rows_per_measurement(),
                        &stops
                    ));
                    let mut own = Covariance::from_normal_matrix(
                        names,
                        &sums.normal.jtj,
                        sums.weighted_ss,
                        m,
                    );
                    assert!(own.cluster_scores_by_stop(&sums.run_scores, observations.len()));
                    for i in 0..n {
                        let (a, b) = (own.std(i).unwrap(), dense.std(i).unwrap());
                        assert!((a - b).abs() < 1e-8 * b, "{case}: std {i}: {a} vs {b}");
                    }
                }
            }
        }
    }
}
