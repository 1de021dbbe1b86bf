//! The one Levenberg-Marquardt loop of the solver, behind a small problem trait: a model says
//! how many parameters and residuals it has, fills its residuals (model - measured) and their
//! Jacobian, and moves its state by a step (the retraction: rotations on the manifold). The loop
//! owns everything else: the robust loss (iteratively reweighted least squares on blocks of
//! residual rows), the damping schedule, and the convergence tests with the values that ended
//! the iteration. Pure; knows no model ([`super::rigid`] and [`super::bundle`] are models on it).

use nalgebra::{DMatrix, DVector};

use super::{RobustLoss, Termination};

/// A nonlinear least-squares problem.
pub trait Problem {
    /// The estimate being refined.
    type State: Clone;
    /// Why the residuals cannot be evaluated at a state (e.g. a point behind its camera).
    type Error;

    /// Length of a step.
    fn parameter_count(&self) -> usize;
    /// Number of scalar residuals.
    fn residual_count(&self) -> usize;
    /// The robust loss applies to the norm of each block of this many consecutive residual
    /// rows (a measurement's position, a corner's pixel); `residual_count` is a multiple of it.
    fn block_rows(&self) -> usize;
    /// The robust loss on each block (default none: plain least squares).
    fn loss(&self) -> RobustLoss {
        RobustLoss::None
    }
    /// Fills the residuals at `state` and, when asked for, their Jacobian with respect to a step
    /// (every entry: the model writes zeros where a residual does not depend on a parameter).
    /// Unweighted: the loop applies the loss.
    fn evaluate(
        &self,
        state: &Self::State,
        residual: &mut DVector<f64>,
        jacobian: Option<&mut DMatrix<f64>>,
    ) -> Result<(), Self::Error>;
    /// `state` moved by `step`.
    fn retract(&self, state: &Self::State, step: &DVector<f64>) -> Self::State;

    /// The loss-weighted normal equations at `state` summed by the model itself, for a model
    /// that can do so without the stacked Jacobian (on the rigid model's 7500 measurements
    /// writing and reading that 45000 x 12 matrix was most of an iteration). They must equal
    /// what the loop forms from `evaluate` and the loss. `None`, the default: it forms them.
    fn normal_equations(
        &self,
        _state: &Self::State,
    ) -> Option<Result<NormalEquations, Self::Error>> {
        None
    }
}

/// J^T W J and J^T W r of a problem's residuals at a state, W the loss's IRLS weights, with
/// the robust cost there.
#[derive(Debug, Clone, PartialEq)]
pub struct NormalEquations {
    pub jtj: DMatrix<f64>,
    pub gradient: DVector<f64>,
    pub cost: f64,
}

/// The iteration's limits and its damping schedule, with their defaults.
#[derive(Debug, Clone, PartialEq)]
pub struct LmOptions {
    /// Iteration limit (default 100).
    pub max_iterations: usize,
    /// Converged when the largest step component (mm or rad) is below this (default 1e-9).
    pub step_threshold: f64,
    /// Converged when the cost decreases, or the linearised model promises to decrease it, by
    /// less than this fraction (default 1e-12).
    pub cost_threshold: f64,
    /// Damping of the first step, relative to the diagonal of J^T J (default 1e-4).
    pub initial_damping: f64,
    /// After an accepted step the damping is divided by this (default 3)...
    pub damping_decrease: f64,
    /// ...but not below this (default 1e-15).
    pub min_damping: f64,
    /// After a rejected step the damping is multiplied by this (default 4)...
    pub damping_increase: f64,
    /// ...and beyond this the iteration gives up: no step decreases the cost (default 1e12).
    pub max_damping: f64,
    /// Diagonal entries of J^T J below this are damped as if they were this large, so a
    /// parameter the residuals do not touch still gets a finite step (default 1e-12).
    pub diagonal_floor: f64,
}

impl Default for LmOptions {
    fn default() -> Self {
        LmOptions {
            max_iterations: 100,
            step_threshold: 1e-9,
            cost_threshold: 1e-12,
            initial_damping: 1e-4,
            damping_decrease: 3.0,
            min_damping: 1e-15,
            damping_increase: 4.0,
            max_damping: 1e12,
            diagonal_floor: 1e-12,
        }
    }
}

/// Where the iteration ended.
#[derive(Debug, Clone)]
pub struct Outcome<S> {
    pub state: S,
    pub termination: Termination,
    pub iterations: usize,
    /// The robust cost at `state`: the sum of the loss over the blocks (half the sum of squares
    /// without a loss).
    pub cost: f64,
}

/// Applies the loss to the residual (and Jacobian) blocks in place: each block is scaled by the
/// square root of its IRLS weight. Returns the robust cost.
fn apply_loss(
    loss: RobustLoss,
    block_rows: usize,
    residual: &mut DVector<f64>,
    mut jacobian: Option<&mut DMatrix<f64>>,
) -> f64 {
    if loss == RobustLoss::None {
        return 0.5 * residual.norm_squared();
    }
    let mut cost = 0.0;
    for start in (0..residual.len()).step_by(block_rows) {
        let r = residual.rows(start, block_rows).norm();
        cost += loss.cost(r);
        let w = loss.weight(r);
        if w != 1.0 {
            let s = w.sqrt();
            residual.rows_mut(start, block_rows).scale_mut(s);
            if let Some(j) = jacobian.as_deref_mut() {
                j.rows_mut(start, block_rows).scale_mut(s);
            }
        }
    }
    cost
}

/// J^T J and J^T r of a tall Jacobian, each symmetric entry computed once as a dot product of
/// two contiguous columns (CPU time on the rigid model's 45000 x 12 Jacobian: 0.55 to 0.63 ms,
/// against 0.93 ms for `tr_mul` twice; blocking the rows or tiling the columns did not help).
pub fn normal_equations(jac: &DMatrix<f64>, res: &DVector<f64>) -> (DMatrix<f64>, DVector<f64>) {
    let (m, n) = jac.shape();
    let data = jac.as_slice(); // column-major: column j is data[j * m..(j + 1) * m]
    let column = |j: usize| &data[j * m..(j + 1) * m];
    let mut jtj = DMatrix::zeros(n, n);
    for i in 0..n {
        for j in i..n {
            let v = dot(column(i), column(j));
            jtj[(i, j)] = v;
            jtj[(j, i)] = v;
        }
    }
    let jtr = DVector::from_fn(n, |i, _| dot(column(i), res.as_slice()));
    (jtj, jtr)
}

/// A dot product with four running sums (so it vectorises).
fn dot(a: &[f64], b: &[f64]) -> f64 {
    let mut sums = [0.0; 4];
    let (ca, cb) = (a.chunks_exact(4), b.chunks_exact(4));
    let tail: f64 = ca
        .remainder()
        .iter()
        .zip(cb.remainder())
        .map(|(x, y)| x * y)
        .sum();
    for (x, y) in ca.zip(cb) {
        for k in 0..4 {
            sums[k] += x[k] * y[k];
        }
    }
    (sums[0] + sums[1]) + (sums[2] + sums[3]) + tail
}

/// The IRLS-weighted residual and Jacobian at `state`; returns the robust cost. What the
/// statistics of a solution are computed from, too.
pub fn linearise<P: Problem>(
    problem: &P,
    state: &P::State,
    jacobian: &mut DMatrix<f64>,
    residual: &mut DVector<f64>,
) -> Result<f64, P::Error> {
    problem.evaluate(state, residual, Some(jacobian))?;
    Ok(apply_loss(
        problem.loss(),
        problem.block_rows(),
        residual,
        Some(jacobian),
    ))
}

/// The stacked residual and Jacobian, for a problem that does not sum its own normal
/// equations; allocated on first use only.
struct Dense {
    jacobian: DMatrix<f64>,
    residual: DVector<f64>,
    scratch: DVector<f64>,
}

impl Dense {
    fn of<P: Problem>(problem: &P) -> Self {
        let (n, m) = (problem.parameter_count(), problem.residual_count());
        Dense {
            jacobian: DMatrix::zeros(m, n),
            residual: DVector::zeros(m),
            scratch: DVector::zeros(m),
        }
    }
}

/// The normal equations at `state`: the model's own, or formed from its Jacobian.
fn linearised<P: Problem>(
    problem: &P,
    state: &P::State,
    dense: &mut Option<Dense>,
) -> Result<NormalEquations, P::Error> {
    if let Some(own) = problem.normal_equations(state) {
        return own;
    }
    let d = dense.get_or_insert_with(|| Dense::of(problem));
    let cost = linearise(problem, state, &mut d.jacobian, &mut d.residual)?;
    let (jtj, gradient) = normal_equations(&d.jacobian, &d.residual);
    Ok(NormalEquations {
        jtj,
        gradient,
        cost,
    })
}

/// A candidate's robust cost, infinite where the residuals cannot be evaluated; with its
/// normal equations when the model sums them (they cost it little more than the cost, and an
/// accepted candidate needs them next).
fn candidate_cost<P: Problem>(
    problem: &P,
    state: &P::State,
    dense: &mut Option<Dense>,
) -> (f64, Option<NormalEquations>) {
    if let Some(own) = problem.normal_equations(state) {
        return match own {
            Ok(eq) => (eq.cost, Some(eq)),
            Err(_) => (f64::INFINITY, None),
        };
    }
    let d = dense.get_or_insert_with(|| Dense::of(problem));
    let cost = match problem.evaluate(state, &mut d.scratch, None) {
        Ok(()) => apply_loss(problem.loss(), problem.block_rows(), &mut d.scratch, None),
        Err(_) => f64::INFINITY,
    };
    (cost, None)
}

/// Levenberg-Marquardt from `start`. Fails only when the residuals cannot be evaluated at the
/// start (or, by rounding, at an accepted step): a rejected candidate just counts as uphill.
pub fn minimise<P: Problem>(
    problem: &P,
    start: P::State,
    options: &LmOptions,
) -> Result<Outcome<P::State>, P::Error> {
    let n = problem.parameter_count();
    let mut dense = None;
    let mut state = start;
    let mut current = linearised(problem, &state, &mut dense)?;
    let mut damping = options.initial_damping;
    let mut iterations = 0;
    let end = |state, termination, iterations, cost| {
        Ok(Outcome {
            state,
            termination,
            iterations,
            cost,
        })
    };
    loop {
        let cost = current.cost;
        if iterations >= options.max_iterations {
            let limit = options.max_iterations;
            return end(
                state,
                Termination::IterationLimit { iterations, limit },
                iterations,
                cost,
            );
        }
        let (jtj, gradient) = (&current.jtj, &current.gradient);
        let (step, candidate, candidate_cost, candidate_equations) = loop {
            let mut a = jtj.clone();
            for k in 0..n {
                a[(k, k)] += damping * jtj[(k, k)].max(options.diagonal_floor);
            }
            if let Some(chol) = a.cholesky() {
                let step = -chol.solve(gradient);
                let candidate = problem.retract(&state, &step);
                let (candidate_cost, equations) = candidate_cost(problem, &candidate, &mut dense);
                if candidate_cost.is_finite() && candidate_cost <= cost {
                    damping = (damping / options.damping_decrease).max(options.min_damping);
                    break (step, candidate, candidate_cost, equations);
                }
                // At the minimum, rounding can make every step look uphill. When even the
                // linear model promises no meaningful decrease, that is convergence.
                let predicted = -(gradient.dot(&step) + 0.5 * step.dot(&(jtj * &step)));
                let relative_predicted = predicted / cost.max(f64::MIN_POSITIVE);
                if relative_predicted < options.cost_threshold {
                    let termination = Termination::CostConverged {
                        relative_decrease: relative_predicted.max(0.0),
                        threshold: options.cost_threshold,
                    };
                    return end(state, termination, iterations, cost);
                }
            }
            damping *= options.damping_increase;
            if damping > options.max_damping {
                let termination = Termination::NoDecrease {
                    damping,
                    threshold: options.max_damping,
                };
                return end(state, termination, iterations, cost);
            }
        };
        iterations += 1;
        let relative_decrease = (cost - candidate_cost) / cost.max(f64::MIN_POSITIVE);
        state = candidate;
        current = match candidate_equations {
            Some(eq) => eq,
            None => linearised(problem, &state, &mut dense)?,
        };
        let largest = step.amax();
        if largest < options.step_threshold {
            let termination = Termination::StepConverged {
                step: largest,
                threshold: options.step_threshold,
            };
            return end(state, termination, iterations, current.cost);
        }
        if relative_decrease < options.cost_threshold {
            let termination = Termination::CostConverged {
                relative_decrease,
                threshold: options.cost_threshold,
            };
            return end(state, termination, iterations, current.cost);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Fits y = a * exp(b * x) to points, one residual per point.
    struct Exponential {
        points: Vec<(f64, f64)>,
        loss: RobustLoss,
    }

    impl Problem for Exponential {
        type State = [f64; 2];
        type Error = ();
        fn parameter_count(&self) -> usize {
            2
        }
        fn residual_count(&self) -> usize {
            self.points.len()
        }
        fn block_rows(&self) -> usize {
            1
        }
        fn loss(&self) -> RobustLoss {
            self.loss
        }
        fn evaluate(
            &self,
            s: &[f64; 2],
            residual: &mut DVector<f64>,
            mut jacobian: Option<&mut DMatrix<f64>>,
        ) -> Result<(), ()> {
            for (i, &(x, y)) in self.points.iter().enumerate() {
                let e = (s[1] * x).exp();
                residual[i] = s[0] * e - y;
                if let Some(j) = jacobian.as_deref_mut() {
                    j[(i, 0)] = e;
                    j[(i, 1)] = s[0] * x * e;
                }
            }
            Ok(())
        }
        fn retract(&self, s: &[f64; 2], step: &DVector<f64>) -> [f64; 2] {
            [s[0] + step[0], s[1] + step[1]]
        }
    }

    fn points(outlier: bool) -> Vec<(f64, f64)> {
        (0..20)
            .map(|i| {
                let x = i as f64 * 0.1;
                let y = 2.0 * (0.7 * x).exp() + if outlier && i == 7 { 30.0 } else { 0.0 };
                (x, y)
            })
            .collect()
    }

    #[test]
    fn normal_equations_match_the_plain_products() {
        // Column counts around the tile size, row counts around the block size.
        for (m, n) in [(1000, 7), (513, 12), (9, 3), (256, 8), (300, 15), (5, 1)] {
            let jac = DMatrix::from_fn(m, n, |i, j| ((i * 7 + j * 13) as f64 * 0.37).sin());
            let res = DVector::from_fn(m, |i, _| (i as f64 * 0.11).cos());
            let (jtj, jtr) = normal_equations(&jac, &res);
            assert!((jtj - jac.tr_mul(&jac)).amax() < 1e-10, "{m} x {n}");
            assert!((jtr - jac.tr_mul(&res)).amax() < 1e-10, "{m} x {n}");
        }
    }

    #[test]
    fn converges_from_far_and_says_why_it_stopped() {
        let problem = Exponential {
            points: points(false),
            loss: RobustLoss::None,
        };
        let out = minimise(&problem, [0.1, -1.0], &LmOptions::default()).unwrap();
        assert!(out.termination.converged(), "{:?}", out.termination);
        assert!((out.state[0] - 2.0).abs() < 1e-9 && (out.state[1] - 0.7).abs() < 1e-9);
        let (value, threshold) = out.termination.value_and_threshold();
        assert!(value < threshold, "{:?}", out.termination);

        let limited = LmOptions {
            max_iterations: 2,
            ..LmOptions::default()
        };
        let out = minimise(&problem, [0.1, -1.0], &limited).unwrap();
        assert_eq!(
            out.termination,
            Termination::IterationLimit {
                iterations: 2,
                limit: 2
            }
        );
    }

    #[test]
    fn a_robust_loss_discounts_an_outlier() {
        let plain = Exponential {
            points: points(true),
            loss: RobustLoss::None,
        };
        let robust = Exponential {
            points: points(true),
            loss: RobustLoss::Cauchy { scale_mm: 0.1 },
        };
        let a = minimise(&plain, [1.0, 0.5], &LmOptions::default()).unwrap();
        let b = minimise(&robust, [1.0, 0.5], &LmOptions::default()).unwrap();
        assert!((a.state[0] - 2.0).abs() > 0.05, "{:?}", a.state);
        assert!((b.state[0] - 2.0).abs() < 1e-3, "{:?}", b.state);
    }
}
