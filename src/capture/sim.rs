//! `sim:<scenario>`: a camera that renders the virtual cell (`crate::sim::virtual_cell`) at the
//! robot's current joints, so the live measurement can run end to end without a camera: the
//! source reads the joints from a [`SharedJoints`] handle ([`SimSource::joints`]) that the
//! measurement loop sets to its latest reading, and each frame shows the cell there. Before the
//! first reading (or with a joint set of the wrong length) the robot stands at the cell's
//! nominal joints. Each frame has its own noise (the render seed is mixed with the
//! frame number), as a real camera's frames do; the same seed gives the same frames.
//!
//! Must not touch: detection, the protocol, sessions. Infinite: `next_frame` never ends.

use std::sync::{Arc, Mutex};

use super::{CaptureError, Frame, FrameSource};
use crate::sim::virtual_cell::VirtualCell;
use crate::vision::{render, MarkerPatterns, RenderOptions, RigInScene};

/// The robot's current joints, rad, shared between whoever knows them (the measurement loop)
/// and a source that renders the cell. Cloning shares the same state.
#[derive(Debug, Clone, Default)]
pub struct SharedJoints(Arc<Mutex<Vec<f64>>>);

impl SharedJoints {
    pub fn new() -> Self {
        Self::default()
    }

    /// Sets the joints the next frames show.
    pub fn set(&self, q_rad: &[f64]) {
        let mut q = self.0.lock().unwrap_or_else(|p| p.into_inner());
        q.clear();
        q.extend_from_slice(q_rad);
    }

    /// Copies the joints into `out` (emptied when none were set yet).
    pub fn read_into(&self, out: &mut Vec<f64>) {
        let q = self.0.lock().unwrap_or_else(|p| p.into_inner());
        out.clear();
        out.extend_from_slice(&q);
    }
}

/// Renders camera 0 of a virtual cell.
pub struct SimSource {
    cell: VirtualCell,
    patterns: MarkerPatterns,
    options: RenderOptions,
    joints: SharedJoints,
    /// The joints of the next frame: the shared ones when they fit the robot, else nominal.
    q_rad: Vec<f64>,
    next: u64,
    frame: Frame,
    scenario: String,
}

impl SimSource {
    /// A camera watching `cell` (its first camera). `scenario` names it in messages.
    pub fn new(
        cell: VirtualCell,
        options: RenderOptions,
        scenario: &str,
    ) -> Result<Self, CaptureError> {
        let spec = format!("sim:{scenario}");
        if cell.cameras.is_empty() {
            return Err(CaptureError::Spec {
                spec,
                message: "the virtual cell has no camera".into(),
            });
        }
        let patterns = MarkerPatterns::for_markers(crate::vision::rig::marker_keys(&[
            cell.world_rig.clone(),
            cell.tool_rig.clone(),
        ]))
        .map_err(|error| CaptureError::Frame {
            source_name: spec.clone(),
            error,
        })?;
        Ok(SimSource {
            q_rad: cell.nominal_q_rad.clone(),
            cell,
            patterns,
            options,
            joints: SharedJoints::new(),
            next: 0,
            frame: Frame::empty(),
            scenario: scenario.to_string(),
        })
    }

    /// The cell being rendered.
    pub fn cell(&self) -> &VirtualCell {
        &self.cell
    }

    /// The source reading its joints from `joints` (a handle its caller keeps).
    pub fn with_joints(mut self, joints: SharedJoints) -> Self {
        self.joints = joints;
        self
    }

    /// The handle the source reads its joints from; set it to move the rendered robot.
    pub fn joints(&self) -> SharedJoints {
        self.joints.clone()
    }
}

impl FrameSource for SimSource {
    /// The robot is drawn at the joints it has now.
    fn on_wall_clock(&self) -> bool {
        true
    }

    fn next_frame(&mut self) -> Result<Option<&Frame>, CaptureError> {
        self.joints.read_into(&mut self.q_rad);
        // Only a full joint set places the tool; anything else stands at the nominal joints
        // rather than letting forward kinematics index out of range.
        if self.q_rad.len() != self.cell.robot.dof() {
            self.q_rad.clone_from(&self.cell.nominal_q_rad);
        }
        let cam = &self.cell.cameras[0];
        let world_from_tool = self.cell.world_from_tool(&self.q_rad);
        let scene = [
            RigInScene {
                rig: &self.cell.world_rig,
                camera_from_rig: cam.camera_from_world,
            },
            RigInScene {
                rig: &self.cell.tool_rig,
                camera_from_rig: cam.camera_from_world * world_from_tool,
            },
        ];
        let options = RenderOptions {
            seed: self.options.seed ^ (self.next + 1).wrapping_mul(0x9E37_79B9_7F4A_7C15),
            ..self.options
        };
        let image = render(&cam.model, &scene, &self.patterns, &options).map_err(|error| {
            CaptureError::Frame {
                source_name: self.describe(),
                error,
            }
        })?;
        // The render allocates its image (vision::render has no into-buffer form yet); the
        // frame and its origin string are reused.
        self.frame.image = image;
        self.frame.index = self.next;
        self.frame
            .set_origin(format_args!("sim:{} frame {}", self.scenario, self.next));
        self.next += 1;
        Ok(Some(&self.frame))
    }

    fn describe(&self) -> String {
        format!("sim:{}", self.scenario)
    }
}
