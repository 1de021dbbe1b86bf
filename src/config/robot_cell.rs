//! The run config's robot half: what `cellwatch run` needs to watch the robot's base and to
//! record, solve and gate a field recalibration. It is on when `[joints]` is given; then the
//! robot's model (`[robot] model` or `mdh`), the tool rig (`[tool] board`) are required, and
//! `[protocol]` (the measurement's stillness options, `config::measure`) and `[gate]` (the
//! quality gate's limits, `calibrate::gate::Gate`) are optional with their defaults.
//!
//! ```toml
//! [robot]
//! model = "ur3"                        # or mdh = [[...], ...], as in the measure config
//! threshold_mm = 1.5                   # a base shift that is `robot_moved` (default 1.5)
//! threshold_deg = 0.5                  # ... or turn (default 0.5)
//! motion_timeout_s = 300               # without a program: wait this long for the path to start
//! recording_timeout_s = 1800           # the whole recording must be over within this
//! path_end_s = 30                      # without a program: the path is over once the robot
//!                                      # stood still this long after a stored pose
//! program = "cellwatch_path.urp"       # optional: started through the Dashboard Server
//!
//! [tool]
//! board = "tool"                       # the rig on the flange (frame e)
//!
//! [joints]
//! source = "rtde:192.168.0.10"         # rtde:HOST[:PORT] | mqtt://HOST[:PORT]/TOPIC
//! timeout_s = 5.0
//!
//! [protocol]                           # as in the measure config; defaults shown there
//! settle_s = 0.5
//! frames_per_pose = 5
//!
//! [gate]                               # defaults shown (crate::calibrate::gate::Gate)
//! max_reprojection_rms_px = 1.0
//! max_base_std_mm = 0.5
//! max_base_std_deg = 0.1
//! max_tool_std_mm = 0.5
//! max_tool_std_deg = 0.5
//! max_rejected_fraction = 0.25
//! max_correlation = 0.999
//! max_held_out_rms_mm = 2.0
//! ```
//!
//! A table of the robot half without `[joints]` is refused naming the key: it would do nothing.
//! A replay joint source is refused: the box watches a live robot.
//!
//! Owns: validating these tables. Must not touch: the joint feed, the solve.

use serde::Deserialize;
use toml::Spanned;

use super::measure::{protocol, RawProtocol};
use super::sections::{
    self, JointSourceSpec, JointsConfig, RawBoardRef, RawJoints, RawRobot, RigSet,
};
use super::{ConfigError, ConfigFile};
use crate::calibrate::gate::Gate;
use crate::monitor::robot_watch::RobotWatchOptions;
use crate::protocol::stillness::StillnessOptions;
use crate::robot::RobotModel;

/// `[gate]`.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RawGate {
    max_reprojection_rms_px: Option<Spanned<f64>>,
    max_base_std_mm: Option<Spanned<f64>>,
    max_base_std_deg: Option<Spanned<f64>>,
    max_tool_std_mm: Option<Spanned<f64>>,
    max_tool_std_deg: Option<Spanned<f64>>,
    max_rejected_fraction: Option<Spanned<f64>>,
    max_correlation: Option<Spanned<f64>>,
    max_held_out_rms_mm: Option<Spanned<f64>>,
}

/// The keys of `[robot]` the robot half reads (the rest of `[robot]` is `config::run`'s).
pub struct RawRobotHalf<'a> {
    pub name: Option<&'a String>,
    pub model: Option<&'a Spanned<String>>,
    pub mdh: Option<&'a Spanned<Vec<Vec<f64>>>>,
    pub threshold_mm: Option<&'a Spanned<f64>>,
    pub threshold_deg: Option<&'a Spanned<f64>>,
    pub motion_timeout_s: Option<&'a Spanned<f64>>,
    pub recording_timeout_s: Option<&'a Spanned<f64>>,
    pub path_end_s: Option<&'a Spanned<f64>>,
}

/// The robot half, validated.
#[derive(Debug, Clone)]
pub struct RobotSetup {
    pub model: RobotModel,
    /// The tool rig's index in the config's rigs.
    pub tool_rig: usize,
    pub joints: JointsConfig,
    pub stillness: StillnessOptions,
    pub watch: RobotWatchOptions,
    pub gate: Gate,
    pub motion_timeout_s: f64,
    pub recording_timeout_s: f64,
    pub path_end_s: f64,
}

/// Validates the robot half; `None` without `[joints]` (and then none of its tables may be
/// given).
#[allow(clippy::too_many_arguments)]
pub fn robot_setup(
    cfg: &ConfigFile,
    robot: &RawRobotHalf<'_>,
    tool: Option<&RawBoardRef>,
    joints: Option<&RawJoints>,
    raw_protocol: Option<&RawProtocol>,
    gate: Option<&RawGate>,
    rigs: &RigSet,
    world_rig: usize,
) -> Result<Option<RobotSetup>, ConfigError> {
    if joints.is_none() {
        let given = [
            (robot.model.is_some(), "[robot] model"),
            (robot.mdh.is_some(), "[robot] mdh"),
            (robot.threshold_mm.is_some(), "[robot] threshold_mm"),
            (robot.threshold_deg.is_some(), "[robot] threshold_deg"),
            (robot.motion_timeout_s.is_some(), "[robot] motion_timeout_s"),
            (
                robot.recording_timeout_s.is_some(),
                "[robot] recording_timeout_s",
            ),
            (robot.path_end_s.is_some(), "[robot] path_end_s"),
            (tool.is_some(), "[tool]"),
            (raw_protocol.is_some(), "[protocol]"),
            (gate.is_some(), "[gate]"),
        ];
        if let Some((_, key)) = given.iter().find(|(g, _)| *g) {
            return Err(cfg.key_error(
                key,
                "needs the robot's joint feed: add [joints] with source = \"rtde:HOST\" (or \
                 remove it)",
            ));
        }
        return Ok(None);
    }
    if robot.model.is_none() && robot.mdh.is_none() {
        return Err(cfg.key_error(
            "[robot] model",
            "missing: [joints] needs the robot's model, e.g. model = \"ur5e\" (or mdh = [...])",
        ));
    }
    let raw_robot = RawRobot {
        name: robot.name.cloned(),
        model: robot.model.cloned(),
        mdh: robot.mdh.cloned(),
    };
    let model = sections::robot(cfg, Some(&raw_robot))?;
    if tool.is_none() {
        return Err(cfg.key_error(
            "[tool] board",
            "missing: [joints] needs the rig on the robot's flange, e.g. [tool] board = \"tool\"",
        ));
    }
    let tool_rig = rigs.board(cfg, tool, "tool", "")?;
    if tool_rig == world_rig {
        return Err(cfg.key_error(
            "[tool] board",
            "the world and the tool rig must be two different rigs",
        ));
    }
    let joints = sections::joints(cfg, joints, model.dof())?;
    if let JointSourceSpec::Replay(_) = joints.source() {
        return Err(cfg.key_error(
            "[joints] source",
            "run watches a live robot: give rtde:HOST or mqtt://HOST:PORT/TOPIC (replay: is for \
             `cellwatch measure`)",
        ));
    }
    let stillness = protocol(cfg, raw_protocol)?;
    let get = |v: Option<&Spanned<f64>>, key: &str, default: f64, min: f64, max: f64| match v {
        None => Ok(default),
        Some(s) => crate::limits::finite_in(*s.get_ref(), min, max)
            .map_err(|e| cfg.key_error_at(key, s.span().start, e.to_string())),
    };
    let d = RobotWatchOptions::default();
    let watch = RobotWatchOptions {
        threshold_mm: get(
            robot.threshold_mm,
            "[robot] threshold_mm",
            d.threshold_mm,
            1e-3,
            1000.0,
        )?,
        threshold_deg: get(
            robot.threshold_deg,
            "[robot] threshold_deg",
            d.threshold_deg,
            1e-3,
            90.0,
        )?,
        ..d
    };
    let motion_timeout_s = get(
        robot.motion_timeout_s,
        "[robot] motion_timeout_s",
        300.0,
        1.0,
        86_400.0,
    )?;
    let recording_timeout_s = get(
        robot.recording_timeout_s,
        "[robot] recording_timeout_s",
        1800.0,
        1.0,
        86_400.0,
    )?;
    let path_end_s = get(robot.path_end_s, "[robot] path_end_s", 30.0, 0.5, 3600.0)?;
    let gate = gate_limits(cfg, gate)?;
    Ok(Some(RobotSetup {
        model,
        tool_rig,
        joints,
        stillness,
        watch,
        gate,
        motion_timeout_s,
        recording_timeout_s,
        path_end_s,
    }))
}

/// `[gate]` into the gate's limits (defaults for what is not given).
fn gate_limits(cfg: &ConfigFile, raw: Option<&RawGate>) -> Result<Gate, ConfigError> {
    let d = Gate::default();
    let Some(g) = raw else {
        return Ok(d);
    };
    let get = |v: &Option<Spanned<f64>>, key: &str, default: f64, min: f64, max: f64| match v {
        None => Ok(default),
        Some(s) => crate::limits::finite_in(*s.get_ref(), min, max)
            .map_err(|e| cfg.key_error_at(&format!("[gate] {key}"), s.span().start, e.to_string())),
    };
    Ok(Gate {
        max_reprojection_rms_px: get(
            &g.max_reprojection_rms_px,
            "max_reprojection_rms_px",
            d.max_reprojection_rms_px,
            1e-3,
            100.0,
        )?,
        max_base_std_mm: get(
            &g.max_base_std_mm,
            "max_base_std_mm",
            d.max_base_std_mm,
            1e-4,
            1000.0,
        )?,
        max_base_std_deg: get(
            &g.max_base_std_deg,
            "max_base_std_deg",
            d.max_base_std_deg,
            1e-5,
            90.0,
        )?,
        max_tool_std_mm: get(
            &g.max_tool_std_mm,
            "max_tool_std_mm",
            d.max_tool_std_mm,
            1e-4,
            1000.0,
        )?,
        max_tool_std_deg: get(
            &g.max_tool_std_deg,
            "max_tool_std_deg",
            d.max_tool_std_deg,
            1e-5,
            90.0,
        )?,
        max_rejected_fraction: get(
            &g.max_rejected_fraction,
            "max_rejected_fraction",
            d.max_rejected_fraction,
            0.0,
            1.0,
        )?,
        max_correlation: get(
            &g.max_correlation,
            "max_correlation",
            d.max_correlation,
            0.5,
            1.0,
        )?,
        max_held_out_rms_mm: get(
            &g.max_held_out_rms_mm,
            "max_held_out_rms_mm",
            d.max_held_out_rms_mm,
            1e-3,
            1000.0,
        )?,
        require_held_out: d.require_held_out,
    })
}
