//! Scenarios of the virtual cell for the appliance (`[camera] source = "sim:FILE"`; the camera
//! model is the config's `[camera]`, intrinsics or width_px/height_px): a camera,
//! the world rig and the component rigs in a room, and a timeline of what happens to them —
//! a component pushed by a few mm, the world rig moved, the camera bumped, a rig hidden by a
//! passing arm, the light changing. [`ScenarioRenderer`] renders the frame at any time with
//! the pure-Rust renderer, so `cellwatch run` and its tests watch a cell whose truth is known.
//!
//! ```toml
//! fps = 10.0                 # frame clock (default 10)
//! duration_s = 20.0          # a finite scenario; without it frames never end
//! seed = 1                   # sensor noise seed (default 1)
//! noise_sigma = 2.0          # sensor noise, grey levels (default 2)
//! supersampling = 2          # rays per pixel side (default 2: fast enough for 10 fps)
//! real_time = false          # true: scene time is wall time since the first frame (as with a
//!                            # [robot]), e.g. to watch a move happen during a broker outage
//! camera_position_mm = [600.0, -500.0, 1000.0]   # in the world frame (default shown)
//! camera_target_mm = [0.0, 0.0, 0.0]
//!
//! [[component]]              # rigs by name (the config's rigs); the world rig is the config's
//! rig = "fixture-a"
//! translation_mm = [300.0, 0.0, 0.0]    # world_from_component at the start
//! rotation_deg = [0.0, 0.0, 10.0]       # rotation vector, deg
//!
//! [robot]                    # optional: a robot whose tool rig is rendered at its joints
//! model = "ur3"              # a preset of crate::robot::RobotModel (ur3, ur3e, ur5, ...)
//! tool_rig = "tool"          # the rig on the flange (one of the config's rigs)
//! base_translation_mm = [0.0, 400.0, 0.0]   # world_from_base at the start; each part
//! base_rotation_deg = [0.0, 0.0, 0.0]       #   defaults to the virtual cell's (sim::virtual_cell)
//! tool_translation_mm = [0.0, 0.0, 60.0]    # flange_from_tool; defaults as the base's
//! tool_rotation_deg = [0.0, 0.0, 0.0]
//! home_q_rad = [0.0, -1.6, 1.6, -1.6, -1.6, 0.0]  # shown before any joint reading
//!                            # (default: the virtual cell's nominal joints; one per joint)
//!
//! [[move]]                   # at at_s, `rig` (a component, "world", "camera" or, with a
//!                            # [robot], "robot": its base) moves:
//! at_s = 5.0                 # translated in the room's axes, turned about its own origin
//! rig = "fixture-a"
//! translation_mm = [3.0, 0.0, 0.0]
//! rotation_deg = [0.0, 0.0, 0.0]
//!
//! [[hide]]                   # `rig` is not seen from from_s to to_s (an arm passing by);
//!                            # "robot" or the tool rig's name hides the tool rig
//! rig = "fixture-a"
//! from_s = 8.0
//! to_s = 12.0
//!
//! [[light]]                  # from at_s on, exposure gain and offset (grey levels)
//! at_s = 10.0
//! gain = 0.8
//! offset = 10.0
//! ```
//!
//! With a `[robot]`, [`ScenarioRenderer::render_at`] draws the tool rig at the joints given
//! (the appliance's latest joint reading) and [`Scenario::camera_from_tool`] is its truth:
//! camera_from_room * room_from_base * base_from_flange(q) * flange_from_tool.
//!
//! Must not touch: detection, the monitor, files other than the scenario it is given.

use nalgebra::{UnitQuaternion, Vector3};
use serde::Deserialize;

use crate::geometry::Pose;
use crate::robot::RobotModel;
use crate::sim::virtual_cell::{camera_looking_at, VirtualCell};
use crate::vision::{
    render, CameraModel, GreyImage, MarkerPatterns, RenderOptions, Rig, RigInScene, VisionError,
};

/// The name a move or hide uses for the world rig and for the camera.
pub const WORLD: &str = "world";
pub const CAMERA: &str = "camera";
/// The name a move or hide uses for the robot (its base; hidden: its tool rig).
pub const ROBOT: &str = "robot";

#[derive(Debug, thiserror::Error)]
pub enum ScenarioError {
    #[error("{path}: {message}")]
    Toml { path: String, message: String },
    #[error("{path}: {key}: {message}")]
    Key {
        path: String,
        key: String,
        message: String,
    },
    #[error("scenario render: {0}")]
    Render(#[from] VisionError),
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawScenario {
    fps: Option<f64>,
    duration_s: Option<f64>,
    seed: Option<u64>,
    noise_sigma: Option<f64>,
    supersampling: Option<u32>,
    camera_position_mm: Option<[f64; 3]>,
    camera_target_mm: Option<[f64; 3]>,
    #[serde(default)]
    component: Vec<RawPlaced>,
    #[serde(default, rename = "move")]
    moves: Vec<RawMove>,
    #[serde(default)]
    hide: Vec<RawHide>,
    #[serde(default)]
    light: Vec<RawLight>,
    robot: Option<RawRobot>,
    real_time: Option<bool>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawRobot {
    model: String,
    tool_rig: String,
    base_translation_mm: Option<[f64; 3]>,
    base_rotation_deg: Option<[f64; 3]>,
    tool_translation_mm: Option<[f64; 3]>,
    tool_rotation_deg: Option<[f64; 3]>,
    home_q_rad: Option<Vec<f64>>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawPlaced {
    rig: String,
    translation_mm: [f64; 3],
    #[serde(default)]
    rotation_deg: [f64; 3],
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawMove {
    at_s: f64,
    rig: String,
    #[serde(default)]
    translation_mm: [f64; 3],
    #[serde(default)]
    rotation_deg: [f64; 3],
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawHide {
    rig: String,
    from_s: f64,
    to_s: f64,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawLight {
    at_s: f64,
    gain: f64,
    #[serde(default)]
    offset: f64,
}

/// A rigid change: translation in the room's axes (mm), rotation about the object's origin.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Change {
    pub translation_mm: Vector3<f64>,
    pub rotation: UnitQuaternion<f64>,
}

impl Change {
    fn apply(&self, room_from_object: &Pose) -> Pose {
        Pose::from_parts(
            (room_from_object.translation.vector + self.translation_mm).into(),
            room_from_object.rotation * self.rotation,
        )
    }
}

#[derive(Debug, Clone, PartialEq)]
pub struct TimedChange {
    pub at_s: f64,
    /// A component's rig name, [`WORLD`], [`CAMERA`] or [`ROBOT`].
    pub target: String,
    pub change: Change,
}

#[derive(Debug, Clone, PartialEq)]
pub struct Hidden {
    pub target: String,
    pub from_s: f64,
    pub to_s: f64,
}

/// A parsed scenario (see the module docs).
#[derive(Debug, Clone)]
pub struct Scenario {
    pub fps: f64,
    pub duration_s: Option<f64>,
    pub seed: u64,
    pub noise_sigma: f64,
    pub supersampling: u32,
    /// c_from_b at the start (the room is the world frame at the start).
    pub camera_from_world: Pose,
    /// (rig name, world_from_component at the start).
    pub components: Vec<(String, Pose)>,
    pub moves: Vec<TimedChange>,
    pub hidden: Vec<Hidden>,
    /// (from s, gain, offset), in time order.
    pub light: Vec<(f64, f64, f64)>,
    /// The robot standing in the cell, if the scenario has a `[robot]`.
    pub robot: Option<ScenarioRobot>,
    /// `real_time = true`: the scene keeps the wall clock (`capture::scenario`).
    pub real_time: bool,
}

/// A scenario's robot: its tool rig is drawn where the joints put it.
#[derive(Debug, Clone)]
pub struct ScenarioRobot {
    pub model: RobotModel,
    /// The rig on the flange (a rig name of the config).
    pub tool_rig: String,
    /// b_from_0 at the start (the room is the world frame at the start).
    pub world_from_base: Pose,
    /// 6_from_e
    pub flange_from_tool: Pose,
    /// The joints shown before any reading arrives (and for a reading that does not fit), rad.
    pub home_q_rad: Vec<f64>,
}

impl ScenarioRobot {
    /// `q_rad` when it is a whole, finite joint set of this robot, else the home joints.
    pub fn joints_or_home<'a>(&'a self, q_rad: Option<&'a [f64]>) -> &'a [f64] {
        match q_rad {
            Some(q) if q.len() == self.model.dof() && q.iter().all(|x| x.is_finite()) => q,
            _ => &self.home_q_rad,
        }
    }

    /// 0_from_e at `q_rad` (see [`ScenarioRobot::joints_or_home`]).
    pub fn base_from_tool(&self, q_rad: Option<&[f64]>) -> Pose {
        self.model.base_from_flange(self.joints_or_home(q_rad)) * self.flange_from_tool
    }
}

fn rotation_from_deg(r: [f64; 3]) -> UnitQuaternion<f64> {
    UnitQuaternion::from_scaled_axis(Vector3::new(r[0], r[1], r[2]).map(f64::to_radians))
}

/// Reads `[robot]`; `key` makes an error for a key.
fn parse_robot(
    r: &RawRobot,
    rig_names: &[&str],
    key: &dyn Fn(&str, String) -> ScenarioError,
) -> Result<ScenarioRobot, ScenarioError> {
    let model = RobotModel::preset(&r.model).map_err(|_| {
        key(
            "robot.model",
            format!(
                "unknown robot model '{}' (presets: {})",
                r.model,
                crate::robot::PRESET_NAMES.join(", ")
            ),
        )
    })?;
    if !rig_names.contains(&r.tool_rig.as_str()) {
        return Err(key(
            "robot.tool_rig",
            format!(
                "unknown rig '{}' (known: {})",
                r.tool_rig,
                rig_names.join(", ")
            ),
        ));
    }
    if [WORLD, CAMERA, ROBOT].contains(&r.tool_rig.as_str()) {
        return Err(key(
            "robot.tool_rig",
            format!(
                "'{}' names the world rig, the camera or the robot, not a tool rig",
                r.tool_rig
            ),
        ));
    }
    for (name, v) in [
        ("robot.base_translation_mm", r.base_translation_mm),
        ("robot.tool_translation_mm", r.tool_translation_mm),
    ] {
        for x in v.into_iter().flatten() {
            crate::limits::position_mm(x).map_err(|e| key(name, e.to_string()))?;
        }
    }
    for (name, v) in [
        ("robot.base_rotation_deg", r.base_rotation_deg),
        ("robot.tool_rotation_deg", r.tool_rotation_deg),
    ] {
        for x in v.into_iter().flatten() {
            if !(x.is_finite() && x.abs() <= 360.0) {
                return Err(key(
                    name,
                    format!("{x} must be a finite angle within +-360 deg"),
                ));
            }
        }
    }
    let cell = VirtualCell::new(model.clone(), 1, 640, 360);
    if let Some(q) = &r.home_q_rad {
        if q.len() != model.dof() {
            return Err(key(
                "robot.home_q_rad",
                format!(
                    "{} joint values, but {} has {} joints",
                    q.len(),
                    model.name,
                    model.dof()
                ),
            ));
        }
        for &x in q {
            crate::limits::joint_rad(x).map_err(|e| key("robot.home_q_rad", e.to_string()))?;
        }
    }
    let place = |default: &Pose, t: Option<[f64; 3]>, r: Option<[f64; 3]>| {
        Pose::from_parts(
            t.map_or(default.translation, |t| Vector3::from(t).into()),
            r.map_or(default.rotation, rotation_from_deg),
        )
    };
    Ok(ScenarioRobot {
        world_from_base: place(
            &cell.world_from_base,
            r.base_translation_mm,
            r.base_rotation_deg,
        ),
        flange_from_tool: place(
            &cell.flange_from_tool,
            r.tool_translation_mm,
            r.tool_rotation_deg,
        ),
        home_q_rad: r.home_q_rad.clone().unwrap_or(cell.nominal_q_rad),
        tool_rig: r.tool_rig.clone(),
        model,
    })
}

/// Where everything is at one instant, and what is seen.
#[derive(Debug, Clone, PartialEq)]
pub struct SceneAt {
    pub camera_from_world: Pose,
    /// camera_from_component per component, in scenario order.
    pub camera_from_component: Vec<Pose>,
    /// world_from_component per component: the truth a monitor should find.
    pub world_from_component: Vec<Pose>,
    pub world_hidden: bool,
    pub component_hidden: Vec<bool>,
    /// b_from_0 (after the robot's moves), with a `[robot]`: the truth a robot watch should find.
    pub world_from_base: Option<Pose>,
    /// camera_from_base, with a `[robot]`.
    pub camera_from_base: Option<Pose>,
    /// Whether the tool rig is hidden (always true without a `[robot]`).
    pub tool_hidden: bool,
    pub gain: f64,
    pub offset: f64,
}

impl Scenario {
    /// Parses a scenario; `path` names it in errors. Every rig named must be in `rig_names`.
    pub fn from_toml_str(
        text: &str,
        path: &str,
        rig_names: &[&str],
    ) -> Result<Scenario, ScenarioError> {
        let raw: RawScenario = toml::from_str(text).map_err(|e| ScenarioError::Toml {
            path: path.to_string(),
            message: e.to_string(),
        })?;
        let key = |key: &str, message: String| ScenarioError::Key {
            path: path.to_string(),
            key: key.to_string(),
            message,
        };
        let positive = |name: &str, v: f64| {
            if v.is_finite() && v > 0.0 {
                Ok(v)
            } else {
                Err(key(name, format!("{v} must be a positive number")))
            }
        };
        let time =
            |name: &str, v: f64| crate::limits::time_s(v).map_err(|e| key(name, e.to_string()));
        let fps = positive("fps", raw.fps.unwrap_or(10.0))?;
        let duration_s = raw
            .duration_s
            .map(|d| positive("duration_s", d))
            .transpose()?;
        let noise_sigma = raw.noise_sigma.unwrap_or(2.0);
        if !(noise_sigma.is_finite() && (0.0..=50.0).contains(&noise_sigma)) {
            return Err(key(
                "noise_sigma",
                format!("{noise_sigma} must be 0..=50 grey levels"),
            ));
        }
        let supersampling = raw.supersampling.unwrap_or(2);
        if !(1..=8).contains(&supersampling) {
            return Err(key(
                "supersampling",
                format!("{supersampling} must be 1..=8"),
            ));
        }
        let position = raw.camera_position_mm.unwrap_or([600.0, -500.0, 1000.0]);
        let target = raw.camera_target_mm.unwrap_or([0.0, 0.0, 0.0]);
        for (name, v) in [
            ("camera_position_mm", position),
            ("camera_target_mm", target),
        ] {
            for x in v {
                crate::limits::position_mm(x).map_err(|e| key(name, e.to_string()))?;
            }
        }
        let (p, t) = (Vector3::from(position), Vector3::from(target));
        if (p - t).norm() < 100.0 {
            return Err(key(
                "camera_target_mm",
                "the camera must be at least 100 mm from its target".into(),
            ));
        }
        let robot = raw
            .robot
            .as_ref()
            .map(|r| parse_robot(r, rig_names, &key))
            .transpose()?;
        let known = |name: &str, what: &str, allow_special: bool| {
            if allow_special && name == ROBOT {
                return match robot {
                    Some(_) => Ok(()),
                    None => Err(key(
                        what,
                        "'robot' needs a [robot] table in the scenario (model, tool_rig)".into(),
                    )),
                };
            }
            if rig_names.contains(&name) || (allow_special && (name == WORLD || name == CAMERA)) {
                Ok(())
            } else {
                Err(key(
                    what,
                    format!(
                        "unknown rig '{name}' (known: {}{})",
                        rig_names.join(", "),
                        match (allow_special, robot.is_some()) {
                            (false, _) => "",
                            (true, false) => ", world, camera",
                            (true, true) => ", world, camera, robot",
                        }
                    ),
                ))
            }
        };
        let mut components = Vec::new();
        for (i, c) in raw.component.iter().enumerate() {
            let k = format!("component[{i}]");
            known(&c.rig, &format!("{k}.rig"), false)?;
            if robot.as_ref().is_some_and(|r| r.tool_rig == c.rig) {
                return Err(key(
                    &format!("{k}.rig"),
                    format!("'{}' is the robot's tool rig: it is not a component", c.rig),
                ));
            }
            if components.iter().any(|(n, _): &(String, Pose)| *n == c.rig) {
                return Err(key(
                    &format!("{k}.rig"),
                    format!("'{}' is placed twice", c.rig),
                ));
            }
            for x in c.translation_mm {
                crate::limits::position_mm(x)
                    .map_err(|e| key(&format!("{k}.translation_mm"), e.to_string()))?;
            }
            components.push((
                c.rig.clone(),
                Pose::from_parts(
                    Vector3::from(c.translation_mm).into(),
                    rotation_from_deg(c.rotation_deg),
                ),
            ));
        }
        let mut moves = Vec::new();
        for (i, m) in raw.moves.iter().enumerate() {
            let k = format!("move[{i}]");
            time(&format!("{k}.at_s"), m.at_s)?;
            known(&m.rig, &format!("{k}.rig"), true)?;
            if robot.as_ref().is_some_and(|r| r.tool_rig == m.rig) {
                return Err(key(
                    &format!("{k}.rig"),
                    format!(
                        "'{}' is the tool rig: it moves with the robot's joints; move \
                         \"robot\" to move the base",
                        m.rig
                    ),
                ));
            }
            for x in m.translation_mm {
                crate::limits::position_mm(x)
                    .map_err(|e| key(&format!("{k}.translation_mm"), e.to_string()))?;
            }
            moves.push(TimedChange {
                at_s: m.at_s,
                target: m.rig.clone(),
                change: Change {
                    translation_mm: Vector3::from(m.translation_mm),
                    rotation: rotation_from_deg(m.rotation_deg),
                },
            });
        }
        moves.sort_by(|a, b| a.at_s.total_cmp(&b.at_s));
        let mut hidden = Vec::new();
        for (i, h) in raw.hide.iter().enumerate() {
            let k = format!("hide[{i}]");
            known(&h.rig, &format!("{k}.rig"), true)?;
            let from = time(&format!("{k}.from_s"), h.from_s)?;
            let to = time(&format!("{k}.to_s"), h.to_s)?;
            if to <= from {
                return Err(key(
                    &format!("{k}.to_s"),
                    format!("{to} must be after from_s {from}"),
                ));
            }
            hidden.push(Hidden {
                target: h.rig.clone(),
                from_s: from,
                to_s: to,
            });
        }
        let mut light = Vec::new();
        for (i, l) in raw.light.iter().enumerate() {
            let k = format!("light[{i}]");
            time(&format!("{k}.at_s"), l.at_s)?;
            if !(l.gain.is_finite() && (0.05..=4.0).contains(&l.gain)) {
                return Err(key(
                    &format!("{k}.gain"),
                    format!("{} must be 0.05..=4", l.gain),
                ));
            }
            if !(l.offset.is_finite() && l.offset.abs() <= 128.0) {
                return Err(key(
                    &format!("{k}.offset"),
                    format!("{} must be within +-128 grey levels", l.offset),
                ));
            }
            light.push((l.at_s, l.gain, l.offset));
        }
        light.sort_by(|a, b| a.0.total_cmp(&b.0));
        Ok(Scenario {
            fps,
            duration_s,
            seed: raw.seed.unwrap_or(1),
            noise_sigma,
            supersampling,
            camera_from_world: camera_looking_at(p, t),
            components,
            moves,
            hidden,
            light,
            robot,
            real_time: raw.real_time.unwrap_or(false),
        })
    }

    /// camera_from_tool at `t_s` with the robot at `q_rad` (`None`, or not a whole finite
    /// joint set: the home joints), as [`ScenarioRenderer::render_at`] draws it; `None`
    /// without a `[robot]`.
    pub fn camera_from_tool(&self, t_s: f64, q_rad: Option<&[f64]>) -> Option<Pose> {
        let robot = self.robot.as_ref()?;
        Some(self.at(t_s).camera_from_base? * robot.base_from_tool(q_rad))
    }

    /// Frames in the scenario (`None`: endless).
    pub fn frame_count(&self) -> Option<u64> {
        self.duration_s.map(|d| (d * self.fps).round() as u64)
    }

    /// The scene at `t_s`.
    pub fn at(&self, t_s: f64) -> SceneAt {
        // The room is the world frame at t = 0.
        let mut room_from_camera = self.camera_from_world.inverse();
        let mut room_from_world = Pose::identity();
        let mut room_from_component: Vec<Pose> = self.components.iter().map(|(_, p)| *p).collect();
        let mut room_from_base = self.robot.as_ref().map(|r| r.world_from_base);
        for m in self.moves.iter().filter(|m| m.at_s <= t_s) {
            match m.target.as_str() {
                CAMERA => room_from_camera = m.change.apply(&room_from_camera),
                WORLD => room_from_world = m.change.apply(&room_from_world),
                ROBOT => {
                    if let Some(b) = room_from_base.as_mut() {
                        *b = m.change.apply(b);
                    }
                }
                name => {
                    if let Some(i) = self.components.iter().position(|(n, _)| n == name) {
                        room_from_component[i] = m.change.apply(&room_from_component[i]);
                    }
                }
            }
        }
        let hidden = |name: &str| {
            self.hidden
                .iter()
                .any(|h| h.target == name && (h.from_s..h.to_s).contains(&t_s))
        };
        let (gain, offset) = self
            .light
            .iter()
            .rev()
            .find(|l| l.0 <= t_s)
            .map_or((1.0, 0.0), |l| (l.1, l.2));
        let camera_from_room = room_from_camera.inverse();
        SceneAt {
            camera_from_world: camera_from_room * room_from_world,
            camera_from_component: room_from_component
                .iter()
                .map(|p| camera_from_room * p)
                .collect(),
            world_from_component: room_from_component
                .iter()
                .map(|p| room_from_world.inverse() * p)
                .collect(),
            world_hidden: hidden(WORLD) || hidden(CAMERA),
            component_hidden: self
                .components
                .iter()
                .map(|(n, _)| hidden(n) || hidden(CAMERA))
                .collect(),
            world_from_base: room_from_base.map(|b| room_from_world.inverse() * b),
            camera_from_base: room_from_base.map(|b| camera_from_room * b),
            tool_hidden: self
                .robot
                .as_ref()
                .is_none_or(|r| hidden(ROBOT) || hidden(&r.tool_rig) || hidden(CAMERA)),
            gain,
            offset,
        }
    }
}

/// Renders a scenario's frames.
#[derive(Debug)]
pub struct ScenarioRenderer {
    scenario: Scenario,
    camera: CameraModel,
    world_rig: Rig,
    component_rigs: Vec<Rig>,
    /// The robot's tool rig, with a `[robot]`.
    tool_rig: Option<Rig>,
    patterns: MarkerPatterns,
}

impl ScenarioRenderer {
    /// `rigs` must hold the world rig, every component's rig and the robot's tool rig.
    pub fn new(
        scenario: Scenario,
        camera: CameraModel,
        world_rig: &Rig,
        rigs: &[Rig],
    ) -> Result<ScenarioRenderer, ScenarioError> {
        let component_rigs = scenario
            .components
            .iter()
            .map(|(name, _)| {
                rigs.iter()
                    .find(|r| r.name == *name)
                    .cloned()
                    .ok_or_else(|| {
                        ScenarioError::Render(VisionError::Usage(format!(
                            "scenario: no rig named '{name}'"
                        )))
                    })
            })
            .collect::<Result<Vec<_>, _>>()?;
        let tool_rig = scenario
            .robot
            .as_ref()
            .map(|robot| {
                rigs.iter()
                    .find(|r| r.name == robot.tool_rig)
                    .cloned()
                    .ok_or_else(|| {
                        ScenarioError::Render(VisionError::Usage(format!(
                            "scenario: no rig named '{}' for [robot] tool_rig",
                            robot.tool_rig
                        )))
                    })
            })
            .transpose()?;
        let mut all = vec![world_rig.clone()];
        all.extend(component_rigs.iter().cloned());
        all.extend(tool_rig.iter().cloned());
        let patterns = MarkerPatterns::for_markers(crate::vision::rig::marker_keys(&all))?;
        Ok(ScenarioRenderer {
            scenario,
            camera,
            world_rig: world_rig.clone(),
            component_rigs,
            tool_rig,
            patterns,
        })
    }

    pub fn scenario(&self) -> &Scenario {
        &self.scenario
    }

    pub fn camera(&self) -> &CameraModel {
        &self.camera
    }

    /// The time of frame `index`, s.
    pub fn time_of(&self, index: u64) -> f64 {
        index as f64 / self.scenario.fps
    }

    /// Renders frame `index` (each frame has its own sensor noise); a robot stands at its
    /// home joints.
    pub fn render(&self, index: u64) -> Result<GreyImage, ScenarioError> {
        self.render_at(index, None)
    }

    /// Renders frame `index` with the robot at `q_rad` (`None`, or not a whole finite joint
    /// set: the home joints); [`Scenario::camera_from_tool`] is where its tool rig is drawn.
    /// A tool rig out of view or behind the camera is simply not seen.
    pub fn render_at(&self, index: u64, q_rad: Option<&[f64]>) -> Result<GreyImage, ScenarioError> {
        self.render_at_time(index, self.time_of(index), q_rad)
    }

    /// [`Self::render_at`] with the scene at `time_s` instead of `index / fps` (a cell that
    /// follows a live robot keeps the robot's clock); `index` still seeds the sensor noise.
    pub fn render_at_time(
        &self,
        index: u64,
        time_s: f64,
        q_rad: Option<&[f64]>,
    ) -> Result<GreyImage, ScenarioError> {
        let at = self.scenario.at(time_s);
        let mut scene = Vec::with_capacity(2 + self.component_rigs.len());
        if !at.world_hidden {
            scene.push(RigInScene {
                rig: &self.world_rig,
                camera_from_rig: at.camera_from_world,
            });
        }
        for (i, rig) in self.component_rigs.iter().enumerate() {
            if !at.component_hidden[i] {
                scene.push(RigInScene {
                    rig,
                    camera_from_rig: at.camera_from_component[i],
                });
            }
        }
        if let (Some(rig), Some(robot), Some(camera_from_base), false) = (
            &self.tool_rig,
            &self.scenario.robot,
            at.camera_from_base,
            at.tool_hidden,
        ) {
            scene.push(RigInScene {
                rig,
                camera_from_rig: camera_from_base * robot.base_from_tool(q_rad),
            });
        }
        let options = RenderOptions {
            supersampling: self.scenario.supersampling,
            noise_sigma: self.scenario.noise_sigma,
            seed: self.scenario.seed ^ (index + 1).wrapping_mul(0x9E37_79B9_7F4A_7C15),
            gain: at.gain,
            offset: at.offset,
            ..RenderOptions::default()
        };
        Ok(render(&self.camera, &scene, &self.patterns, &options)?)
    }
}

#[cfg(test)]
mod tests;
