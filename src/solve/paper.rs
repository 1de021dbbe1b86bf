//! The published model, reproduced exactly: 15 parameters (x0 y0 z0, the nine entries of the
//! base "rotation" as free numbers, xe ye ze), positions only, plain Gauss-Newton
//! `dx = (J^T J)^-1 J^T dY` from the published X0, stopping when every |dx| < 1e-6 or after
//! 100 iterations. Because r11..r33 are free, the base "rotation" comes out affine; a finding
//! says how far it is from a rotation. Its own loop, not [`super::lm`]'s: the published
//! iteration is undamped, and reproducing it is the point. Pure.

use nalgebra::{DMatrix, DVector, Matrix3, SMatrix, Vector3};

use super::stats::{self, Covariance, Redundancy};
use super::{
    check_determined, distinct_stops, measurement_spread_mm, residual_scale_finding, ModelKind,
    Observation, Parameter, Solution, SolveError, Termination,
};

/// Parameter order of the published vector: column-major base matrix.
pub const PARAMETER_NAMES: [&str; 15] = [
    "x0", "y0", "z0", "r11", "r21", "r31", "r12", "r22", "r32", "r13", "r23", "r33", "xe", "ye",
    "ze",
];

/// The published start: X0 = [431 555 -460 1 0 0 0 1 0 0 0 1 0 0 66].
pub const PUBLISHED_X0: [f64; 15] = [
    431.0, 555.0, -460.0, 1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 66.0,
];

#[derive(Debug, Clone, PartialEq)]
pub struct PaperOptions {
    /// Start vector in the published parameter order. Default: the published X0.
    pub initial: [f64; 15],
    /// Stop when every |dx| is below this (published: 1e-6).
    pub step_threshold: f64,
    /// At most this many iterations (published: 100).
    pub max_iterations: usize,
}

impl Default for PaperOptions {
    fn default() -> Self {
        PaperOptions {
            initial: PUBLISHED_X0,
            step_threshold: 1e-6,
            max_iterations: 100,
        }
    }
}

impl PaperOptions {
    pub fn with_initial(initial: &[f64]) -> Result<Self, SolveError> {
        let initial: [f64; 15] = initial.try_into().map_err(|_| SolveError::InitialLength {
            model: "paper",
            expected: "15",
            got: initial.len(),
        })?;
        Ok(PaperOptions {
            initial,
            ..Default::default()
        })
    }
}

fn unpack(x: &DVector<f64>) -> (Vector3<f64>, Matrix3<f64>, Vector3<f64>) {
    let t0 = Vector3::new(x[0], x[1], x[2]);
    let m = Matrix3::from_column_slice(&x.as_slice()[3..12]);
    let te = Vector3::new(x[12], x[13], x[14]);
    (t0, m, te)
}

/// Fills the stacked Jacobian (3n x 15) and residual dY = measured - model.
fn linearise(
    x: &DVector<f64>,
    observations: &[Observation],
    jac: &mut DMatrix<f64>,
    dy: &mut DVector<f64>,
) {
    let (t0, m, te) = unpack(x);
    for (i, obs) in observations.iter().enumerate() {
        let r6 = obs.base_from_flange.rotation.to_rotation_matrix();
        // Tool origin in the robot base frame: 0_from_6 * te.
        let v = r6 * te + obs.base_from_flange.translation.vector;
        let model = t0 + m * v;
        let mut block = SMatrix::<f64, 3, 15>::zeros();
        block
            .fixed_view_mut::<3, 3>(0, 0)
            .copy_from(&Matrix3::identity());
        for col in 0..3 {
            for row in 0..3 {
                block[(row, 3 + 3 * col + row)] = v[col];
            }
        }
        block
            .fixed_view_mut::<3, 3>(0, 12)
            .copy_from(&(m * r6.matrix()));
        jac.view_mut((3 * i, 0), (3, 15)).copy_from(&block);
        dy.rows_mut(3 * i, 3).copy_from(&(obs.position_mm - model));
    }
}

/// Runs the published identification.
pub fn solve(observations: &[Observation], options: &PaperOptions) -> Result<Solution, SolveError> {
    let n = observations.len();
    // 15 unknowns, 3 equations a measurement: at least 5 distinct stops.
    check_determined("paper", observations, 3, 15, 5)?;
    let stops = distinct_stops(observations);
    let mut x = DVector::from_column_slice(&options.initial);
    let mut jac = DMatrix::zeros(3 * n, 15);
    let mut dy = DVector::zeros(3 * n);
    let mut iterations = 0;
    let termination = loop {
        if iterations >= options.max_iterations {
            break Termination::IterationLimit {
                iterations,
                limit: options.max_iterations,
            };
        }
        linearise(&x, observations, &mut jac, &mut dy);
        let (jtj, jtdy) = super::lm::normal_equations(&jac, &dy);
        let Some(chol) = jtj.clone().cholesky() else {
            let e = jtj.symmetric_eigen().eigenvalues;
            break Termination::Singular {
                condition_number: e.max() / e.min().max(f64::MIN_POSITIVE),
            };
        };
        let dx = chol.solve(&jtdy);
        x += &dx;
        iterations += 1;
        let largest = dx.amax();
        if largest < options.step_threshold {
            break Termination::StepConverged {
                step: largest,
                threshold: options.step_threshold,
            };
        }
    };

    linearise(&x, observations, &mut jac, &mut dy);
    let (jtj, _) = super::lm::normal_equations(&jac, &dy);
    let residual_ss = dy.norm_squared();
    let mut covariance =
        Covariance::from_normal_matrix(PARAMETER_NAMES.to_vec(), &jtj, residual_ss, 3 * n);
    let stop_of: Vec<i64> = observations.iter().map(|o| o.stop).collect();
    covariance.cluster_by_stop(&jac, &dy, 3, &stop_of);
    covariance.require_redundancy(Redundancy {
        stops,
        equations_per_stop: 3,
        unknowns: 15,
    });
    let parameters: Vec<Parameter> = PARAMETER_NAMES
        .iter()
        .enumerate()
        .map(|(i, &name)| Parameter {
            name,
            value: x[i],
            std: covariance.std(i),
            unit: if (3..12).contains(&i) { "" } else { "mm" },
        })
        .collect();
    let (t0, m, te) = unpack(&x);
    let rms_mm = (residual_ss / n as f64).sqrt();
    let spread_mm = measurement_spread_mm(observations);
    // What says the model explains nothing (or is no frame) comes first: not the path's fault.
    let mut findings: Vec<String> = residual_scale_finding(rms_mm, spread_mm)
        .into_iter()
        .collect();
    let affine = affine_finding(&m);
    let absurd = affine_scale_error(&m) > super::MAX_AFFINE_SCALE_ERROR;
    if absurd {
        findings.extend(affine.clone());
    }
    findings.extend(stats::findings(&covariance, &parameters));
    if !absurd {
        findings.extend(affine);
    }
    Ok(Solution {
        model: ModelKind::Paper,
        termination,
        iterations,
        measurements: n,
        stops,
        base_rotation: m,
        base_translation_mm: t0,
        tool_rotation: Matrix3::identity(),
        tool_translation_mm: te,
        tool_rotation_estimated: false,
        scale_error_pct: None,
        rms_mm,
        measurement_spread_mm: spread_mm,
        rms_deg: None,
        orientation_weight_mm_per_rad: None,
        parameters,
        covariance,
        findings,
    })
}

/// How far an affine base matrix is from a rotation: the largest distance of one of its
/// singular values from 1 (0.045 for a matrix that stretches by 4.5 %).
pub fn affine_scale_error(m: &Matrix3<f64>) -> f64 {
    let sv = m.singular_values();
    (sv.max() - 1.0).abs().max((1.0 - sv.min()).abs())
}

/// How far the identified base matrix is from a rotation, when it matters.
fn affine_finding(m: &Matrix3<f64>) -> Option<String> {
    let sv = m.singular_values();
    let (max, min) = (sv.max(), sv.min());
    let worst = affine_scale_error(m);
    let units = if worst > super::MAX_AFFINE_SCALE_ERROR {
        "; a scale this far from 1 is no frame at all: check the units of the log (metres in `x, y, z`, millimetres in `x_mm, y_mm, z_mm`)"
    } else {
        ""
    };
    (worst > 0.002).then(|| {
        format!(
            "the identified base matrix is not a rotation: its singular values span {min:.4} to {max:.4}, so it absorbs a {:.1} % scale error of the measurements; use the rigid model for a frame a robot program can use{units}",
            worst * 100.0
        )
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::robot::RobotModel;

    #[test]
    fn jacobian_matches_central_differences() {
        let robot = RobotModel::preset("ur3").unwrap();
        let observations: Vec<Observation> = (0..6)
            .map(|k| {
                let q: Vec<f64> = (0..6)
                    .map(|j| ((k * 5 + j) as f64 * 0.9).sin() * 2.0)
                    .collect();
                Observation {
                    stop: k,
                    base_from_flange: robot.base_from_flange(&q),
                    position_mm: Vector3::new(1.0, 2.0, 3.0),
                    rotation: None,
                }
            })
            .collect();
        let x = DVector::from_column_slice(&[
            431.0, 555.0, -460.0, 1.01, 0.02, -0.03, 0.01, 0.99, 0.02, 0.03, -0.01, 1.02, 1.0,
            -2.0, 66.0,
        ]);
        let (mut jac, mut dy) = (DMatrix::zeros(18, 15), DVector::zeros(18));
        linearise(&x, &observations, &mut jac, &mut dy);
        let h = 1e-5;
        for k in 0..15 {
            let (mut xp, mut xm) = (x.clone(), x.clone());
            xp[k] += h;
            xm[k] -= h;
            let (mut jp, mut dp, mut dm) = (
                DMatrix::zeros(18, 15),
                DVector::zeros(18),
                DVector::zeros(18),
            );
            linearise(&xp, &observations, &mut jp, &mut dp);
            linearise(&xm, &observations, &mut jp, &mut dm);
            // dY = measured - model, so the model's derivative is -(dY+ - dY-) / 2h.
            let numeric = -(dp - dm) / (2.0 * h);
            let rel = (&numeric - jac.column(k)).norm() / jac.column(k).norm();
            assert!(rel < 1e-6, "column {k}: relative difference {rel:e}");
        }
    }
}
