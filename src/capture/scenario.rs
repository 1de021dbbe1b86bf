//! `sim:<scenario.toml>` for the appliance: renders a scenario of the virtual cell
//! (`crate::sim::scenario`) frame by frame, the world rig and the components with their moves,
//! hidden rigs and light changes. Finite when the scenario has a duration. Frame n shows the
//! scenario at n / fps, so the monitor's clock is the frame time. With a `[robot]` in the
//! scenario, each frame draws the tool rig at the joints currently in [`ScenarioSource::joints`]
//! (the run loop sets them to its latest joint reading); before any, at the home joints.
//! Such a cell follows a live robot ([`ScenarioSource::follow_real_time`]): its clock is then
//! the seconds since its first frame, the robot's clock, not the frame count, so a move at
//! `at_s` comes at that time however fast the frames are rendered and processed. A scenario
//! with `real_time = true` keeps that clock without a robot, and its frames come at its fps
//! on the wall clock, as a camera's do (the source waits for each frame's time), so a fleet of
//! rendered boxes costs what its frame rate asks.
//!
//! Must not touch: detection, the monitor.

use std::time::Instant;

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
    clock: SceneClock,
}

/// What time a frame shows.
enum SceneClock {
    /// Frame n at n / fps.
    FrameCount,
    /// The seconds since the first frame (its instant, once it is rendered).
    RealTime(Option<Instant>),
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
            clock: SceneClock::FrameCount,
        }
    }

    /// Keeps the scenario on real time (see the module docs) when it has a `[robot]`: for a
    /// caller that drives that robot from a live joint feed. Without a robot, frames stay at
    /// n / fps.
    pub fn follow_real_time(mut self) -> ScenarioSource {
        let scenario = self.renderer.scenario();
        if scenario.robot.is_some() || scenario.real_time {
            self.clock = SceneClock::RealTime(None);
        }
        self
    }

    /// The scene time of the next frame, s.
    fn next_time_s(&mut self) -> f64 {
        match &mut self.clock {
            SceneClock::FrameCount => self.renderer.time_of(self.next),
            SceneClock::RealTime(started) => started
                .get_or_insert_with(Instant::now)
                .elapsed()
                .as_secs_f64(),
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
    fn on_wall_clock(&self) -> bool {
        matches!(self.clock, SceneClock::RealTime(_))
    }

    fn next_frame(&mut self) -> Result<Option<&Frame>, CaptureError> {
        let time_s = self.next_time_s();
        let ended = match self.clock {
            SceneClock::FrameCount => self
                .renderer
                .scenario()
                .frame_count()
                .is_some_and(|n| self.next >= n),
            SceneClock::RealTime(_) => self
                .renderer
                .scenario()
                .duration_s
                .is_some_and(|d| time_s >= d),
        };
        if ended {
            return Ok(None);
        }
        let scenario = self.renderer.scenario();
        let time_s = match (&self.clock, scenario.real_time) {
            // As a camera: frame n no earlier than n / fps after the first one.
            (SceneClock::RealTime(Some(started)), true) => {
                let due_s = self.next as f64 / scenario.fps;
                let now_s = started.elapsed().as_secs_f64();
                if due_s > now_s {
                    std::thread::sleep(std::time::Duration::from_secs_f64(due_s - now_s));
                }
                started.elapsed().as_secs_f64()
            }
            _ => time_s,
        };
        let rendered = if self.renderer.scenario().robot.is_some() {
            self.joints.read_into(&mut self.q_rad);
            self.renderer
                .render_at_time(self.next, time_s, Some(&self.q_rad))
        } else if matches!(self.clock, SceneClock::RealTime(_)) {
            self.renderer.render_at_time(self.next, time_s, None)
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
        source_with(robot, "duration_s = 0.3\n")
    }

    /// `head`: top-level keys, each with its newline.
    fn source_with(robot: bool, head: &str) -> (ScenarioSource, VirtualCell) {
        let cell = VirtualCell::new(RobotModel::preset("ur3").unwrap(), 1, 320, 180);
        let text = format!(
            "{head}supersampling = 1\ncamera_target_mm = [145.0, 75.0, 30.0]\n{}",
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
    fn following_a_live_robot_the_scene_keeps_real_time_not_the_frame_count() {
        // 1 s at 1 fps is one frame by the count; on real time, every frame within 1 s of
        // the first (a few ms each here).
        let head = "fps = 1.0\nduration_s = 1.0\n";
        let (src, _) = source_with(true, head);
        assert!(!src.on_wall_clock(), "not before it is asked to follow");
        let mut src = src.follow_real_time();
        assert!(
            src.on_wall_clock(),
            "the run loop then times it by the monotonic clock"
        );
        for _ in 0..3 {
            assert!(src.next_frame().unwrap().is_some());
        }
        std::thread::sleep(std::time::Duration::from_millis(1100));
        assert!(src.next_frame().unwrap().is_none());
        // Without a robot there is no live clock to follow: the count.
        let (src, _) = source_with(false, head);
        let mut src = src.follow_real_time();
        assert!(!src.on_wall_clock());
        assert!(src.next_frame().unwrap().is_some());
        assert!(src.next_frame().unwrap().is_none());
    }

    #[test]
    fn a_real_time_scenario_comes_at_its_fps_and_shows_the_scene_at_wall_time() {
        // 10 fps: frames 0..4 take at least 0.3 s, as a camera's would.
        let (src, _) = source_with(false, "fps = 10.0\nreal_time = true\n");
        let mut src = src.follow_real_time();
        assert!(src.on_wall_clock());
        let started = Instant::now();
        for _ in 0..4 {
            assert!(src.next_frame().unwrap().is_some());
        }
        let took_s = started.elapsed().as_secs_f64();
        assert!(took_s >= 0.29, "4 frames at 10 fps in {took_s} s");
    }

    #[test]
    fn without_a_robot_the_joints_change_nothing() {
        let (mut src, cell) = source(false);
        src.joints().set(&cell.nominal_q_rad);
        let plain = src.renderer().render(0).unwrap();
        assert_eq!(src.next_frame().unwrap().unwrap().image, plain);
    }
}
