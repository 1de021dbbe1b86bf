//! Identification of the robot base (world_from_base = b_from_0) and the tool offset
//! (flange_from_tool = 6_from_e) from measurements of world_from_tool (b_from_e) and joint
//! readings. Pure: no IO, no clock, no printing; it does not know where its input came from
//! (files and their lines are the store's and the CLI's business).
//!
//! Models, each a problem on the one Levenberg-Marquardt loop ([`lm`]) where it iterates:
//! - [`paper`]: the published 15-parameter position-only Gauss-Newton (affine base "rotation"),
//!   kept so the published numbers can be reproduced (its own loop: it is the published one);
//! - [`rigid`] (the default): world_from_base in SE(3) and the full flange_from_tool,
//!   orientation residuals when the measurements have them, optional robust loss and scale;
//! - [`bundle`]: the joint adjustment of a session's corners (`cellwatch calibrate`).
//!
//! Each returns a [`Solution`]: the estimate, how the iteration ended (with the measured value and
//! its threshold), residual statistics, standard deviations (or "not determined" when the data
//! has too few degrees of freedom), correlations, the conditioning of J^T J, and observability
//! findings in words ([`stats`]). [`Solution::is_usable`] says whether to trust it.

pub mod bundle;
pub mod holdout;
pub mod initial;
pub mod lm;
pub mod paper;
pub mod rigid;
pub mod stats;

use nalgebra::{Matrix3, Vector3};

use crate::geometry::Pose;
use crate::robot::RobotModel;

/// Why the data cannot be solved. No message names a command-line flag or a file: the caller
/// knows where the data came from and adds that.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum SolveError {
    #[error("{given} measurements give {equations} equations, fewer than the {unknowns} unknowns of the {model} model")]
    TooFewMeasurements {
        model: &'static str,
        given: usize,
        equations: usize,
        unknowns: usize,
    },
    #[error("{measurements} measurements from {stops} pose(s): the {model} model needs at least {needed} poses with different joint angles")]
    TooFewStops {
        model: &'static str,
        measurements: usize,
        stops: usize,
        needed: usize,
    },
    #[error("an initial guess for the {model} model needs {expected} numbers, got {got}")]
    InitialLength {
        model: &'static str,
        /// The accepted counts in words ("15", "9, 12 or 15").
        expected: &'static str,
        got: usize,
    },
    #[error("no initial guess: {0}")]
    NoInitialGuess(String),
}

/// One measurement of world_from_tool (b_from_e) with the joint readings that go with it: what
/// a measurement log holds, whatever its file layout.
#[derive(Debug, Clone, PartialEq)]
pub struct Measurement {
    /// The robot stop this measurement belongs to (several measurements may share one; they
    /// share its joint readings). The `pose` column of a log.
    pub stop: i64,
    /// Position of the tool rig origin in the world frame b, mm.
    pub position_mm: Vector3<f64>,
    /// Rotation of world_from_tool (b_from_e), when the log carries orientations.
    pub rotation: Option<Matrix3<f64>>,
    /// Joint readings, rad.
    pub q_rad: Vec<f64>,
}

/// One measurement, ready for the solver: forward kinematics already applied.
#[derive(Debug, Clone)]
pub struct Observation {
    /// Robot stop this measurement belongs to; measurements of one stop share its joint errors.
    pub stop: i64,
    /// 0_from_6 at the measured joint readings.
    pub base_from_flange: Pose,
    /// Measured position of the tool rig in the world frame b, mm.
    pub position_mm: Vector3<f64>,
    /// Measured rotation of world_from_tool (b_from_e), when available.
    pub rotation: Option<Matrix3<f64>>,
}

/// Applies the robot's forward kinematics to every measurement. Their joint count must
/// already have been checked against the robot (`MeasurementLog::check_joint_count`).
/// The measurements of a stop usually follow each other with the same joint reading: the
/// chain is computed once for them (a tenth of the work on the published logs).
pub fn observations(robot: &RobotModel, measurements: &[Measurement]) -> Vec<Observation> {
    let mut out: Vec<Observation> = Vec::with_capacity(measurements.len());
    for (i, m) in measurements.iter().enumerate() {
        let base_from_flange = match out.last() {
            Some(previous) if measurements[i - 1].q_rad == m.q_rad => previous.base_from_flange,
            _ => robot.base_from_flange(&m.q_rad),
        };
        out.push(Observation {
            stop: m.stop,
            base_from_flange,
            position_mm: m.position_mm,
            rotation: m.rotation,
        });
    }
    out
}

/// Refuses a solve of `unknowns` from `rows` equations a measurement that has fewer
/// equations than unknowns, or fewer than `min_stops` distinct robot stops (a stop seen twice
/// adds equations but no information about the joints).
pub(crate) fn check_determined(
    model: &'static str,
    observations: &[Observation],
    rows: usize,
    unknowns: usize,
    min_stops: usize,
) -> Result<(), SolveError> {
    let equations = rows * observations.len();
    if equations < unknowns {
        return Err(SolveError::TooFewMeasurements {
            model,
            given: observations.len(),
            equations,
            unknowns,
        });
    }
    let stops = distinct_stops(observations);
    if stops < min_stops {
        return Err(SolveError::TooFewStops {
            model,
            measurements: observations.len(),
            stops,
            needed: min_stops,
        });
    }
    Ok(())
}

/// Number of distinct robot stops among the observations.
pub fn distinct_stops(observations: &[Observation]) -> usize {
    let mut stops: Vec<i64> = observations.iter().map(|o| o.stop).collect();
    stops.sort_unstable();
    stops.dedup();
    stops.len()
}

/// The size of what was measured: the rms distance of the measured tool positions from their
/// centroid, mm. A residual comparable to it means the model explains nothing.
pub fn measurement_spread_mm(observations: &[Observation]) -> f64 {
    if observations.is_empty() {
        return 0.0;
    }
    let n = observations.len() as f64;
    let centroid = observations
        .iter()
        .map(|o| o.position_mm)
        .sum::<Vector3<f64>>()
        / n;
    (observations
        .iter()
        .map(|o| (o.position_mm - centroid).norm_squared())
        .sum::<f64>()
        / n)
        .sqrt()
}

/// A solution whose position residual rms exceeds this fraction of the measurement spread is
/// never usable: the model does not explain the measurements (a unit mistake, a wrong robot
/// model, joints in another order). Good data stays far below it: the published logs give 0.2 %
/// to 1.9 % (rms 0.6 to 5.3 mm, paper and rigid, over a spread of about 280 mm).
pub const MAX_RESIDUAL_FRACTION_OF_SPREAD: f64 = 0.1;

/// The paper model's affine base matrix is never usable when one of its singular values is
/// further than this from 1: it is then no frame at all but a scale (the published logs: 4.5 %).
pub const MAX_AFFINE_SCALE_ERROR: f64 = 0.1;

/// The finding that goes with a residual far above the measurement spread, if it is.
pub fn residual_scale_finding(rms_mm: f64, spread_mm: f64) -> Option<String> {
    residual_too_large(rms_mm, spread_mm).then(|| {
        format!(
            "the residual rms ({} mm) is {:.0} % of the spread of the measured positions ({} mm): the model does not explain the measurements; check the units of the log (metres in `x, y, z`, millimetres in `x_mm, y_mm, z_mm`, radians for angles), the robot model and the order of the joint columns",
            short_mm(rms_mm),
            100.0 * rms_mm / spread_mm.max(f64::MIN_POSITIVE),
            short_mm(spread_mm)
        )
    })
}

/// A length for a message: three decimals, or an exponent when it is huge.
fn short_mm(v: f64) -> String {
    if v.abs() < 1e7 {
        format!("{v:.3}")
    } else {
        crate::limits::compact(v)
    }
}

fn residual_too_large(rms_mm: f64, spread_mm: f64) -> bool {
    !(rms_mm.is_finite() && rms_mm <= MAX_RESIDUAL_FRACTION_OF_SPREAD * spread_mm)
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ModelKind {
    Paper,
    Rigid,
    /// The joint adjustment of a whole session (`cellwatch calibrate`).
    Bundle,
}

impl ModelKind {
    pub fn name(self) -> &'static str {
        match self {
            ModelKind::Paper => "paper",
            ModelKind::Rigid => "rigid",
            ModelKind::Bundle => "bundle",
        }
    }
}

/// Why the iteration stopped, with the measured value and the threshold it was compared to.
#[derive(Debug, Clone, PartialEq)]
pub enum Termination {
    /// Every step component fell below the threshold (the paper's rule), or the step norm did.
    StepConverged { step: f64, threshold: f64 },
    /// The relative decrease of the cost fell below the threshold.
    CostConverged {
        relative_decrease: f64,
        threshold: f64,
    },
    /// The iteration limit was reached before any convergence test passed.
    IterationLimit { iterations: usize, limit: usize },
    /// The normal equations could not be solved: the data cannot determine the parameters.
    Singular { condition_number: f64 },
    /// Levenberg-Marquardt could not decrease the cost even with a very large damping.
    NoDecrease { damping: f64, threshold: f64 },
}

impl Termination {
    pub fn converged(&self) -> bool {
        matches!(
            self,
            Termination::StepConverged { .. } | Termination::CostConverged { .. }
        )
    }

    /// Short machine-readable reason.
    pub fn reason(&self) -> &'static str {
        match self {
            Termination::StepConverged { .. } => "step_below_threshold",
            Termination::CostConverged { .. } => "cost_decrease_below_threshold",
            Termination::IterationLimit { .. } => "iteration_limit",
            Termination::Singular { .. } => "singular_normal_equations",
            Termination::NoDecrease { .. } => "no_cost_decrease",
        }
    }

    /// (measured value, threshold) of the test that ended the iteration.
    pub fn value_and_threshold(&self) -> (f64, f64) {
        match *self {
            Termination::StepConverged { step, threshold } => (step, threshold),
            Termination::CostConverged {
                relative_decrease,
                threshold,
            } => (relative_decrease, threshold),
            Termination::IterationLimit { iterations, limit } => (iterations as f64, limit as f64),
            Termination::Singular { condition_number } => {
                (condition_number, stats::SINGULAR_CONDITION)
            }
            Termination::NoDecrease { damping, threshold } => (damping, threshold),
        }
    }

    pub fn describe(&self) -> String {
        match *self {
            Termination::StepConverged { step, threshold } => {
                format!("converged: largest step {step:.3e} < {threshold:.0e}")
            }
            Termination::CostConverged {
                relative_decrease,
                threshold,
            } => {
                format!(
                    "converged: relative cost decrease {relative_decrease:.3e} < {threshold:.0e}"
                )
            }
            Termination::IterationLimit { iterations, limit } => {
                format!("not converged: {iterations} iterations reached the limit of {limit}")
            }
            Termination::Singular { condition_number } => {
                format!("failed: J^T J is singular (condition number {condition_number:.3e}); the data cannot determine the parameters")
            }
            Termination::NoDecrease { damping, threshold } => {
                format!(
                    "stopped: no step decreases the cost (damping {damping:.1e} > {threshold:.0e})"
                )
            }
        }
    }
}

/// A robust loss on the norm of each residual block (a measurement's position, or its
/// orientation in mm-equivalent), applied by iteratively reweighted least squares.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum RobustLoss {
    None,
    /// Quadratic up to `scale_mm`, linear beyond.
    Huber {
        scale_mm: f64,
    },
    /// `log(1 + (r/c)^2)`: outliers far beyond `scale_mm` count almost nothing.
    Cauchy {
        scale_mm: f64,
    },
}

impl RobustLoss {
    /// IRLS weight for a residual block of norm `r`.
    pub fn weight(&self, r: f64) -> f64 {
        match *self {
            RobustLoss::None => 1.0,
            RobustLoss::Huber { scale_mm } => {
                if r <= scale_mm {
                    1.0
                } else {
                    scale_mm / r
                }
            }
            RobustLoss::Cauchy { scale_mm } => 1.0 / (1.0 + (r / scale_mm).powi(2)),
        }
    }

    /// The loss rho(r) whose sum the solver minimises (equals r^2 / 2 for `None`).
    pub fn cost(&self, r: f64) -> f64 {
        match *self {
            RobustLoss::None => 0.5 * r * r,
            RobustLoss::Huber { scale_mm } => {
                if r <= scale_mm {
                    0.5 * r * r
                } else {
                    scale_mm * (r - 0.5 * scale_mm)
                }
            }
            RobustLoss::Cauchy { scale_mm } => {
                0.5 * scale_mm * scale_mm * (1.0 + (r / scale_mm).powi(2)).ln()
            }
        }
    }
}

/// One identified parameter.
#[derive(Debug, Clone, PartialEq)]
pub struct Parameter {
    pub name: &'static str,
    pub value: f64,
    /// Standard deviation scaled by the residual variance; `None` where the data cannot
    /// determine the parameter (it lies in the null space of J^T J).
    pub std: Option<f64>,
    pub unit: &'static str,
}

/// The result of an identification.
#[derive(Debug, Clone)]
pub struct Solution {
    pub model: ModelKind,
    pub termination: Termination,
    pub iterations: usize,
    pub measurements: usize,
    /// Distinct robot stops among the measurements (`poses` in the JSON).
    pub stops: usize,
    /// world_from_base (b_from_0): for `paper` the identified affine matrix as is, for `rigid`
    /// and `bundle` a proper rotation.
    pub base_rotation: Matrix3<f64>,
    pub base_translation_mm: Vector3<f64>,
    /// flange_from_tool (6_from_e). Identity (and not estimated) unless the model estimates the
    /// tool's orientation.
    pub tool_rotation: Matrix3<f64>,
    pub tool_translation_mm: Vector3<f64>,
    /// Whether `tool_rotation` was estimated (needs orientations in the log).
    pub tool_rotation_estimated: bool,
    /// How much longer the measured distances are than the robot's, in percent (when fitted).
    pub scale_error_pct: Option<f64>,
    /// Root mean square of the position residual norms, mm.
    pub rms_mm: f64,
    /// The rms distance of the measured positions from their centroid, mm
    /// ([`measurement_spread_mm`]): the scale `rms_mm` is judged against.
    pub measurement_spread_mm: f64,
    /// Root mean square of the orientation residual angles, deg (when orientations were used).
    pub rms_deg: Option<f64>,
    /// Orientation residual weight used, mm per rad (when orientations were used).
    pub orientation_weight_mm_per_rad: Option<f64>,
    pub parameters: Vec<Parameter>,
    pub covariance: stats::Covariance,
    pub findings: Vec<String>,
}

impl Solution {
    pub fn converged(&self) -> bool {
        self.termination.converged()
    }

    /// Converged; every reported parameter has a standard deviation (the data determines it,
    /// and has the degrees of freedom to say how well); the residual is small against the
    /// measured path ([`MAX_RESIDUAL_FRACTION_OF_SPREAD`]); and for `paper`, the base matrix is
    /// within [`MAX_AFFINE_SCALE_ERROR`] of a rotation.
    pub fn is_usable(&self) -> bool {
        self.converged()
            && self.parameters.iter().all(|p| p.std.is_some())
            && !residual_too_large(self.rms_mm, self.measurement_spread_mm)
            && (self.model != ModelKind::Paper
                || paper::affine_scale_error(&self.base_rotation) <= MAX_AFFINE_SCALE_ERROR)
    }

    pub fn parameter(&self, name: &str) -> Option<&Parameter> {
        self.parameters.iter().find(|p| p.name == name)
    }

    /// world_from_base (b_from_0) as a rigid pose (for `paper`, the nearest rotation to the
    /// affine matrix).
    pub fn world_from_base(&self) -> Pose {
        crate::geometry::pose_from_parts(
            &crate::geometry::nearest_rotation(&self.base_rotation),
            &self.base_translation_mm,
        )
    }

    /// flange_from_tool (6_from_e) as a rigid pose.
    pub fn flange_from_tool(&self) -> Pose {
        crate::geometry::pose_from_parts(&self.tool_rotation, &self.tool_translation_mm)
    }

    /// Standard deviations of a group of three parameters, if all are determined.
    pub fn std_of(&self, names: [&str; 3]) -> Option<[f64; 3]> {
        let s = |n| self.parameter(n).and_then(|p| p.std);
        Some([s(names[0])?, s(names[1])?, s(names[2])?])
    }
}
