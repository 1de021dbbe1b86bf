//! The one adjustment of a camera's intrinsics on the shared Levenberg-Marquardt loop
//! ([`crate::solve::lm`]): fx, fy, cx, cy and the distortion coefficients with every view's
//! `camera_from_board` pose, over every corner, a robust loss on each corner's pixel residual.
//! With the intrinsics fixed, the same problem fits the views' poses alone (the held-out
//! check). Pure.

use nalgebra::{DMatrix, DVector, Matrix2x3, Vector3};

use super::model::{self, DistortionModel};
use super::View;
use crate::geometry::{exp_so3, skew, Pose};
use crate::solve::lm::{self, LmOptions, Problem};
use crate::solve::{RobustLoss, Termination};

/// The estimate being refined: the intrinsic parameters (see [`model`]) and one
/// `camera_from_board` per view.
#[derive(Debug, Clone)]
pub struct State {
    pub parameters: Vec<f64>,
    pub camera_from_board: Vec<Pose>,
}

/// A point behind the camera at a state: the residuals cannot be evaluated there.
#[derive(Debug, Clone, Copy)]
pub struct BehindCamera {
    pub view: usize,
}

/// The problem over `views`; `fixed` holds the intrinsics still (only the poses move).
pub struct Adjustment<'a> {
    pub views: &'a [View],
    pub model: DistortionModel,
    pub fixed: bool,
    pub loss: RobustLoss,
    corners: usize,
}

impl<'a> Adjustment<'a> {
    pub fn new(views: &'a [View], model: DistortionModel, fixed: bool, loss: RobustLoss) -> Self {
        let corners = views.iter().map(|v| v.corners.len()).sum();
        Adjustment {
            views,
            model,
            fixed,
            loss,
            corners,
        }
    }

    /// Intrinsic parameters that move (0 when fixed).
    pub fn intrinsic_count(&self) -> usize {
        if self.fixed {
            0
        } else {
            self.model.parameter_count()
        }
    }

    /// The residuals (model - measured, px) at `state`, by corner.
    pub fn residuals_px(&self, state: &State) -> Result<Vec<Vec<[f64; 2]>>, BehindCamera> {
        let mut out = Vec::with_capacity(self.views.len());
        for (v, view) in self.views.iter().enumerate() {
            let pose = &state.camera_from_board[v];
            let mut r = Vec::with_capacity(view.corners.len());
            for c in &view.corners {
                let p = pose * nalgebra::Point3::from(c.board_mm);
                let uv = model::project(&state.parameters, &p.coords, None)
                    .ok_or(BehindCamera { view: v })?;
                r.push([uv[0] - c.pixel[0], uv[1] - c.pixel[1]]);
            }
            out.push(r);
        }
        Ok(out)
    }
}

impl Problem for Adjustment<'_> {
    type State = State;
    type Error = BehindCamera;

    fn parameter_count(&self) -> usize {
        self.intrinsic_count() + 6 * self.views.len()
    }
    fn residual_count(&self) -> usize {
        2 * self.corners
    }
    fn block_rows(&self) -> usize {
        2
    }
    fn loss(&self) -> RobustLoss {
        self.loss
    }

    fn evaluate(
        &self,
        state: &State,
        residual: &mut DVector<f64>,
        mut jacobian: Option<&mut DMatrix<f64>>,
    ) -> Result<(), BehindCamera> {
        let ni = self.intrinsic_count();
        if let Some(j) = jacobian.as_deref_mut() {
            j.fill(0.0);
        }
        let mut row = 0;
        let mut d_par = [[0.0; 12]; 2];
        let mut d_point = Matrix2x3::zeros();
        for (v, view) in self.views.iter().enumerate() {
            let pose = &state.camera_from_board[v];
            let col = ni + 6 * v;
            for c in &view.corners {
                let p = (pose * nalgebra::Point3::from(c.board_mm)).coords;
                let wanted = jacobian.is_some().then_some((&mut d_par, &mut d_point));
                let uv = model::project(&state.parameters, &p, wanted)
                    .ok_or(BehindCamera { view: v })?;
                residual[row] = uv[0] - c.pixel[0];
                residual[row + 1] = uv[1] - c.pixel[1];
                if let Some(j) = jacobian.as_deref_mut() {
                    for r in 0..2 {
                        for k in 0..ni {
                            j[(row + r, k)] = d_par[r][k];
                        }
                    }
                    // The pose moves on the left: p' = exp(w) (p - t) + t + dt, so
                    // dp/dt = I and dp/dw = -[p - t]x.
                    let d_rot = d_point * -skew(&(p - pose.translation.vector));
                    for r in 0..2 {
                        for k in 0..3 {
                            j[(row + r, col + k)] = d_point[(r, k)];
                            j[(row + r, col + 3 + k)] = d_rot[(r, k)];
                        }
                    }
                }
                row += 2;
            }
        }
        Ok(())
    }

    fn retract(&self, state: &State, step: &DVector<f64>) -> State {
        let ni = self.intrinsic_count();
        let mut next = state.clone();
        for k in 0..ni {
            next.parameters[k] += step[k];
        }
        for (v, pose) in next.camera_from_board.iter_mut().enumerate() {
            let s = step.rows(ni + 6 * v, 6);
            let dt = Vector3::new(s[0], s[1], s[2]);
            let dw = Vector3::new(s[3], s[4], s[5]);
            let rotation = exp_so3(&dw) * pose.rotation.to_rotation_matrix().matrix();
            *pose = crate::geometry::pose_from_parts(&rotation, &(pose.translation.vector + dt));
        }
        next
    }
}

/// The end of one adjustment, with the weighted normal matrix at the solution for the
/// statistics.
pub struct Adjusted {
    pub state: State,
    pub termination: Termination,
    pub iterations: usize,
    /// J^T W J at the solution (W the loss's weights), intrinsics first, then 6 per view.
    pub information: DMatrix<f64>,
    /// Sum of the weighted squared residuals (px²) and the number of scalar residuals.
    pub weighted_ss_px2: f64,
    pub residual_count: usize,
}

/// Runs the adjustment from `start`.
pub fn adjust(
    problem: &Adjustment,
    start: State,
    options: &LmOptions,
) -> Result<Adjusted, BehindCamera> {
    let outcome = lm::minimise(problem, start, options)?;
    let (n, m) = (problem.parameter_count(), problem.residual_count());
    let mut jac = DMatrix::zeros(m, n);
    let mut res = DVector::zeros(m);
    lm::linearise(problem, &outcome.state, &mut jac, &mut res)?;
    let (information, _) = lm::normal_equations(&jac, &res);
    Ok(Adjusted {
        state: outcome.state,
        termination: outcome.termination,
        iterations: outcome.iterations,
        information,
        weighted_ss_px2: res.norm_squared(),
        residual_count: m,
    })
}

#[cfg(test)]
mod tests {
    use super::super::{BoardCorner, View};
    use super::*;

    #[test]
    fn the_jacobian_matches_finite_differences() {
        let views = vec![View {
            name: "a".into(),
            corners: (0..6)
                .map(|i| BoardCorner {
                    board_mm: Vector3::new(i as f64 * 30.0 - 75.0, (i % 3) as f64 * 40.0, 0.0),
                    pixel: [600.0, 300.0],
                })
                .collect(),
        }];
        let state = State {
            parameters: vec![900.0, 910.0, 640.0, 360.0, -0.2, 0.05, 0.001, -0.002, 0.01],
            camera_from_board: vec![crate::geometry::pose_from_parts(
                &exp_so3(&Vector3::new(0.3, -0.2, 0.1)),
                &Vector3::new(20.0, -10.0, 500.0),
            )],
        };
        let problem = Adjustment::new(&views, DistortionModel::Standard, false, RobustLoss::None);
        let (n, m) = (problem.parameter_count(), problem.residual_count());
        let mut jac = DMatrix::zeros(m, n);
        let mut res = DVector::zeros(m);
        problem.evaluate(&state, &mut res, Some(&mut jac)).unwrap();
        for k in 0..n {
            let h = if k < 4 || (9..12).contains(&k) {
                1e-4
            } else {
                1e-7
            };
            let mut step = DVector::zeros(n);
            step[k] = h;
            let (mut a, mut b) = (DVector::zeros(m), DVector::zeros(m));
            problem
                .evaluate(&problem.retract(&state, &step), &mut a, None)
                .unwrap();
            problem
                .evaluate(&problem.retract(&state, &(-&step)), &mut b, None)
                .unwrap();
            for r in 0..m {
                let numeric = (a[r] - b[r]) / (2.0 * h);
                assert!(
                    (numeric - jac[(r, k)]).abs() < 1e-4 * (1.0 + numeric.abs()),
                    "column {k}, row {r}: {numeric} vs {}",
                    jac[(r, k)]
                );
            }
        }
    }
}
