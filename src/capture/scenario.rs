//! `sim:<scenario.toml>` for the appliance: renders a scenario of the virtual cell
//! (`crate::sim::scenario`) frame by frame, the world rig and the components with their moves,
//! hidden rigs and light changes. Finite when the scenario has a duration. Frame n shows the
//! scenario at n / fps, so the monitor's clock is the frame time. With a `[robot]` in the
//! scenario, each frame draws the tool rig at the joints currently in [`ScenarioSource::joints`]
//! (the run loop sets them to its latest joint reading); before any, at the home joints.
//!
//! Must not touch: detection, the monitor.

use super::sim::SharedJoints;
use super::{CaptureError, Frame, FrameSource};
use crate::sim::scenario::ScenarioRenderer;

pub struct ScenarioSource {
    renderer: ScenarioRenderer,
    joints: SharedJoints,
    /// The joints of the next frame (read from `joints`; used only with a robot).
    q_rad: Vec<f64>,
    next: u64,
    frame: Frame,
    name: String,
}

impl ScenarioSource {
    pub fn new(renderer: ScenarioRenderer, name: &str) -> ScenarioSource {
        Self::with_joints(renderer, name, SharedJoints::new())
    }

    /// A source whose robot stands at the joints of `joints` (a handle the caller keeps, e.g.
    /// when the source is opened behind a `Box<dyn FrameSource>`).
    pub fn with_joints(
        renderer: ScenarioRenderer,
        name: &str,
        joints: SharedJoints,
    ) -> ScenarioSource {
        ScenarioSource {
            renderer,
            joints,
            q_rad: Vec::new(),
            next: 0,
            frame: Frame::empty(),
            name: name.to_string(),
        }
    }

    pub fn renderer(&self) -> &ScenarioRenderer {
        &self.renderer
    }

    /// The handle the source reads the robot's joints from (rad); set it to move the rendered
    /// robot. Without a `[robot]` in the scenario it is never read.
    pub fn joints(&self) -> SharedJoints {
        self.joints.clone()
    }
}

impl FrameSource for ScenarioSource {
    fn next_frame(&mut self) -> Result<Option<&Frame>, CaptureError> {
        if let Some(n) = self.renderer.scenario().frame_count() {
            if self.next >= n {
                return Ok(None);
            }
        }
        let rendered = if self.renderer.scenario().robot.is_some() {
            self.joints.read_into(&mut self.q_rad);
            self.renderer.render_at(self.next, Some(&self.q_rad))
        } else {
            self.renderer.render(self.next)
        };
        let image = rendered.map_err(|e| CaptureError::Spec {
            spec: self.describe(),
            message: e.to_string(),
        })?;
        self.frame.index = self.next;
        self.frame.image = image;
        let (name, index) = (self.name.clone(), self.next);
        self.frame
            .set_origin(format_args!("sim:{name} frame {index}"));
        self.next += 1;
        Ok(Some(&self.frame))
    }

    fn describe(&self) -> String {
        format!("sim:{}", self.name)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::robot::RobotModel;
    use crate::sim::scenario::Scenario;
    use crate::sim::virtual_cell::VirtualCell;

    fn source(robot: bool) -> (ScenarioSource, VirtualCell) {
        let cell = VirtualCell::new(RobotModel::preset("ur3").unwrap(), 1, 320, 180);
        let text = format!(
            "duration_s = 0.3\nsupersampling = 1\ncamera_target_mm = [145.0, 75.0, 30.0]\n{}",
            if robot {
                "[robot]\nmodel = \"ur3\"\ntool_rig = \"tool\"\n"
            } else {
                ""
            }
        );
        let scenario = Scenario::from_toml_str(&text, "s.toml", &["world", "tool"]).unwrap();
        let rigs = [cell.world_rig.clone(), cell.tool_rig.clone()];
        let renderer =
            ScenarioRenderer::new(scenario, cell.cameras[0].model, &rigs[0], &rigs).unwrap();
        (ScenarioSource::new(renderer, "s.toml"), cell)
    }

    #[test]
    fn frames_show_the_robot_at_the_shared_joints() {
        let (src, cell) = source(true);
        // The caller's handle is the source's.
        let joints = SharedJoints::new();
        let mut src = ScenarioSource::with_joints(src.renderer, "s.toml", joints.clone());
        let mut got = Vec::new();
        src.joints().read_into(&mut got);
        assert!(got.is_empty());
        // Before any reading: the home joints.
        let home = src.renderer().render_at(0, None).unwrap();
        assert_eq!(src.next_frame().unwrap().unwrap().image, home);
        let mut q = cell.nominal_q_rad.clone();
        q[0] += 0.05;
        joints.set(&q);
        let bent = src.renderer().render_at(1, Some(&q)).unwrap();
        assert_ne!(bent, src.renderer().render_at(1, None).unwrap());
        assert_eq!(src.next_frame().unwrap().unwrap().image, bent);
        // A reading of the wrong length: the home joints again.
        joints.set(&q[..2]);
        let home2 = src.renderer().render_at(2, None).unwrap();
        assert_eq!(src.next_frame().unwrap().unwrap().image, home2);
        assert!(src.next_frame().unwrap().is_none());
    }

    #[test]
    fn without_a_robot_the_joints_change_nothing() {
        let (mut src, cell) = source(false);
        src.joints().set(&cell.nominal_q_rad);
        let plain = src.renderer().render(0).unwrap();
        assert_eq!(src.next_frame().unwrap().unwrap().image, plain);
    }
}
