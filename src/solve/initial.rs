//! A closed-form initial guess for the rigid model (world_from_base and flange_from_tool),
//! computed from the data alone so it works for any cell (no published start vector needed).
//! Pure.
//!
//! Alternation of two closed-form steps, starting from a zero tool offset:
//! 1. given the tool offset, the tool origins in the robot frame and their measured positions in
//!    the world frame are two point sets related by b_from_0: a rigid point alignment (Kabsch);
//! 2. given b_from_0, the tool offset enters linearly: least squares.
//!
//! With orientations, the tool rotation is the rotation mean of
//! (world_from_base * base_from_flange)^-1 * world_from_tool.
//! A few rounds land well inside the basin of the Levenberg-Marquardt refinement.

use nalgebra::{Matrix3, Vector3};

use super::{Observation, SolveError};
use crate::geometry::{
    mean_rotation, pose_from_parts, rigid_rotation_of, rotation_matrix, Pose, SplitPose,
};

/// Initial world_from_base (b_from_0) and flange_from_tool (6_from_e).
#[derive(Debug, Clone)]
pub struct InitialGuess {
    pub world_from_base: Pose,
    /// Rotation of flange_from_tool.
    pub tool_rotation: Matrix3<f64>,
    /// Translation of flange_from_tool, mm.
    pub tool_translation_mm: Vector3<f64>,
}

const ROUNDS: usize = 8;

/// Consecutive measurements at one joint reading (a robot stop's, usually): their tool origin
/// in the base frame is one point, so the alternation works on these instead of on every
/// measurement, with the same sums (a tenth of the work on the published logs).
struct Group {
    base_from_flange: SplitPose,
    /// Sum of the measured positions, mm, and their number.
    measured_sum_mm: Vector3<f64>,
    count: usize,
}

fn groups(observations: &[Observation]) -> Vec<Group> {
    let mut groups: Vec<Group> = Vec::new();
    for (i, o) in observations.iter().enumerate() {
        match groups.last_mut() {
            Some(g) if observations[i - 1].base_from_flange == o.base_from_flange => {
                g.measured_sum_mm += o.position_mm;
                g.count += 1;
            }
            _ => groups.push(Group {
                base_from_flange: SplitPose::from_pose(&o.base_from_flange),
                measured_sum_mm: o.position_mm,
                count: 1,
            }),
        }
    }
    groups
}

pub fn initial_guess(observations: &[Observation]) -> Result<InitialGuess, SolveError> {
    let groups = groups(observations);
    let n = observations.len() as f64;
    let mean_measured = groups
        .iter()
        .map(|g| g.measured_sum_mm)
        .sum::<Vector3<f64>>()
        / n;
    let mut tool_translation_mm = Vector3::zeros();
    let mut world_from_base = Pose::identity();
    for _ in 0..ROUNDS {
        // Step 1, the alignment of the tool origins in the base frame (one point per group,
        // counted as often as it was measured) to the measured positions (Kabsch): the
        // cross-covariance of a group is (sum of its measured - count * mean) (b - mean b)^T.
        let tool_in_base: Vec<Vector3<f64>> = groups
            .iter()
            .map(|g| g.base_from_flange.apply(&tool_translation_mm))
            .collect();
        let mean_tool_in_base = groups
            .iter()
            .zip(&tool_in_base)
            .map(|(g, b)| g.count as f64 * b)
            .sum::<Vector3<f64>>()
            / n;
        let mut cov = Matrix3::zeros();
        for (g, b) in groups.iter().zip(&tool_in_base) {
            cov += (g.measured_sum_mm - g.count as f64 * mean_measured)
                * (b - mean_tool_in_base).transpose();
        }
        let rotation = rigid_rotation_of(&cov).ok_or_else(|| {
            SolveError::NoInitialGuess("the tool positions lie on one line (or at one point); record poses that span a plane or a volume".into())
        })?;
        world_from_base =
            pose_from_parts(&rotation, &(mean_measured - rotation * mean_tool_in_base));
        let base = SplitPose::from_pose(&world_from_base);
        // Step 2: measured = R0 (R6 te + p6) + t0 is linear in te; with A = R0 R6 a rotation,
        // A^T A = I, so the least-squares te is the mean of A^T (measured - t0 - R0 p6).
        let sum: Vector3<f64> = groups
            .iter()
            .map(|g| {
                let world_from_flange = base * g.base_from_flange;
                world_from_flange.rotation.transpose()
                    * (g.measured_sum_mm - g.count as f64 * world_from_flange.translation_mm)
            })
            .sum();
        tool_translation_mm = sum / n;
    }
    let r0 = rotation_matrix(&world_from_base);
    let tool_rotation = if observations.iter().all(|o| o.rotation.is_some()) {
        let samples: Vec<Matrix3<f64>> = observations
            .iter()
            .map(|o| {
                (r0 * rotation_matrix(&o.base_from_flange)).transpose()
                    * o.rotation.expect("checked above")
            })
            .collect();
        mean_rotation(&samples).unwrap_or_else(Matrix3::identity)
    } else {
        Matrix3::identity()
    };
    Ok(InitialGuess {
        world_from_base,
        tool_rotation,
        tool_translation_mm,
    })
}
