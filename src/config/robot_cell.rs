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

use std::path::PathBuf;

use serde::Deserialize;
use toml::Spanned;

use super::measure::{protocol, RawProtocol};
use super::sections::{
    self, JointSourceSpec, JointsConfig, RawBoardRef, RawJoints, RawValue, RigSet,
};
use super::{ConfigError, ConfigFile};
use crate::calibrate::gate::Gate;
use crate::joints::dashboard::DASHBOARD_PORT;
use crate::monitor::robot_watch::RobotWatchOptions;
use crate::protocol::stillness::StillnessOptions;
use crate::robot::RobotModel;
use crate::store::calibration::read_calibration_file;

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
    let raw_robot = crate::robot::RobotTable {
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

/// `[robot]` of the run config: what cellwatch needs to start the robot's calibration path.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub(super) struct RawRunRobot {
    pub(super) program: Option<RawValue>,
    pub(super) dashboard_port: Option<RawValue>,
    pub(super) calibration: Option<RawValue>,
    // The robot half (`config::robot_cell`).
    pub(super) name: Option<String>,
    pub(super) model: Option<Spanned<String>>,
    pub(super) mdh: Option<Spanned<Vec<Vec<f64>>>>,
    pub(super) threshold_mm: Option<Spanned<f64>>,
    pub(super) threshold_deg: Option<Spanned<f64>>,
    pub(super) motion_timeout_s: Option<Spanned<f64>>,
    pub(super) recording_timeout_s: Option<Spanned<f64>>,
    pub(super) path_end_s: Option<Spanned<f64>>,
}

/// The UR program a field recalibration starts through the Dashboard Server
/// (`crate::joints::dashboard`), on the robot's host (the one of `[joints] source =
/// "rtde:HOST"`).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct UrProgram {
    /// The program file as the controller's `load` takes it (relative to its programs
    /// directory, or absolute): one line, ends in `.urp`.
    pub program: String,
    /// The Dashboard Server's TCP port; default [`DASHBOARD_PORT`].
    pub dashboard_port: u16,
}

impl UrProgram {
    /// The Dashboard Server's address on the robot whose RTDE address (`host:port`, as
    /// `[joints] source = "rtde:HOST"` resolves to) is `rtde_addr`: the same host, the
    /// dashboard port.
    pub fn dashboard_addr(&self, rtde_addr: &str) -> String {
        let host = match rtde_addr.rsplit_once(':') {
            Some((h, p))
                if p.bytes().all(|b| b.is_ascii_digit())
                    && (!h.contains(':') || h.starts_with('[')) =>
            {
                h
            }
            _ => rtde_addr,
        };
        format!("{host}:{}", self.dashboard_port)
    }
}

/// Longest `[robot] program`, bytes.
pub const MAX_PROGRAM_BYTES: usize = 255;

/// A calibration file the config names, read and checked.
#[derive(Debug, Clone, PartialEq)]
pub struct CalibrationFile {
    pub path: PathBuf,
    /// The identify / calibrate JSON object.
    pub result: serde_json::Value,
    /// SHA-256 of the file's bytes, hex.
    pub sha256: String,
}

pub(super) fn calibration_file(
    cfg: &ConfigFile,
    raw: Option<&RawRunRobot>,
) -> Result<Option<CalibrationFile>, ConfigError> {
    let Some(v) = raw.and_then(|r| r.calibration.as_ref()) else {
        return Ok(None);
    };
    let key = "[robot] calibration";
    let rel = sections::typed_str(cfg, key, v, "calibration = \"calibration.json\"")?;
    let path = cfg.resolve(rel);
    let (result, sha256) = read_calibration_file(&path).map_err(|e| {
        cfg.key_error_at(
            key,
            v.span().start,
            format!("{e} (write it with `cellwatch calibrate SESSION --json > calibration.json`)"),
        )
    })?;
    Ok(Some(CalibrationFile {
        path,
        result,
        sha256,
    }))
}

/// `[robot] program` and `dashboard_port`.
pub(super) fn ur_program(
    cfg: &ConfigFile,
    raw: Option<&RawRunRobot>,
) -> Result<Option<UrProgram>, ConfigError> {
    let Some(r) = raw else {
        return Ok(None);
    };
    let port_key = "[robot] dashboard_port";
    let dashboard_port = match &r.dashboard_port {
        None => DASHBOARD_PORT,
        Some(p) => {
            let v = sections::typed_int(cfg, port_key, p, "dashboard_port = 29999")?;
            match u16::try_from(v) {
                Ok(v) if v > 0 => v,
                _ => {
                    return Err(cfg.key_error_at(
                        port_key,
                        p.span().start,
                        format!(
                            "{v} is not a TCP port: give 1 to 65535 (the Dashboard Server \
                             listens on {DASHBOARD_PORT})"
                        ),
                    ))
                }
            }
        }
    };
    let key = "[robot] program";
    let Some(program) = &r.program else {
        if let Some(p) = &r.dashboard_port {
            return Err(cfg.key_error_at(
                key,
                p.span().start,
                "dashboard_port is given but no program: add program = \"cellwatch_path.urp\" \
                 (the Dashboard Server is only used to start it), or remove dashboard_port",
            ));
        }
        return Ok(None);
    };
    let v = sections::typed_str(cfg, key, program, "program = \"cellwatch_path.urp\"")?;
    let fix = "give the program file as the pendant saves it, e.g. program = \
               \"cellwatch_path.urp\"";
    let problem = if v.trim().is_empty() {
        Some("is empty".to_string())
    } else if v.chars().any(char::is_control) {
        Some("holds a line break or control character (the Dashboard Server reads one line)".into())
    } else if v.len() > MAX_PROGRAM_BYTES {
        Some(format!("is longer than {MAX_PROGRAM_BYTES} bytes"))
    } else if v.trim() != v {
        Some("starts or ends with spaces".into())
    } else if !v.ends_with(".urp") {
        Some("does not end in .urp (a UR program file)".into())
    } else {
        None
    };
    if let Some(p) = problem {
        return Err(cfg.key_error_at(
            key,
            program.span().start,
            format!("\"{}\" {p}: {fix}", v.escape_debug()),
        ));
    }
    Ok(Some(UrProgram {
        program: v.to_string(),
        dashboard_port,
    }))
}

#[cfg(test)]
mod hw_robot_tests {
    //! The `[robot]`, `[button]` and `[led]` keys: defaults, and an error test for each key.
    use super::*;
    use crate::config::run::RunConfig;

    fn good() -> String {
        crate::config::run::tests::GOOD_FOR_OTHERS.to_string()
    }

    /// Each test's own directory: `dir_for_others` writes its rigs file, and two tests
    /// writing one file at once would read it half written.
    fn parse_in(test: &str, extra: &str) -> Result<RunConfig, ConfigError> {
        RunConfig::from_toml_str(
            &format!("{}{extra}", good()),
            &crate::config::run::tests::dir_for_others(test).join("run.toml"),
        )
    }

    #[test]
    fn without_the_tables_there_is_no_button_led_or_program() {
        let parse = |x: &str| parse_in("without_the_tables_there_is_no_button_led_or_program", x);
        let c = parse("").unwrap();
        assert!(c.button.is_none() && c.led.is_none() && c.ur_program.is_none());
        assert!(!c.describe().contains("\nbutton:"));
    }

    #[test]
    fn the_tables_resolve_with_their_documented_defaults() {
        let parse = |x: &str| parse_in("the_tables_resolve_with_their_documented_defaults", x);
        let c = parse(
            "[robot]\nmodel = \"ur3\"\nprogram = \"cellwatch_path.urp\"\n[button]\nline = \"CW_BUTTON\"\n\
             [led]\nline = \"CW_LED\"\nchip = \"gpiochip0\"\nactive_low = true\n\
             [tool]\nboard = \"tool\"\n[joints]\nsource = \"rtde:127.0.0.1\"\n",
        )
        .unwrap();
        assert_eq!(
            c.ur_program,
            Some(UrProgram {
                program: "cellwatch_path.urp".into(),
                dashboard_port: 29999
            })
        );
        let b = c.button.as_ref().unwrap();
        assert_eq!(b.debounce_ms, 30);
        assert_eq!(
            b.line,
            crate::hw::LineSpec {
                line: "CW_BUTTON".into(),
                chip: None,
                active_low: false
            }
        );
        let l = c.led.as_ref().unwrap();
        assert_eq!(l.line.chip.as_deref(), Some("gpiochip0"));
        assert!(l.line.active_low);
        let d = c.describe();
        assert!(
            d.contains(
                "robot program: cellwatch_path.urp through the Dashboard Server on port 29999"
            ),
            "{d}"
        );
        assert!(
            d.contains("button: GPIO line \"CW_BUTTON\" on any chip, debounce 30 ms"),
            "{d}"
        );
        assert!(
            d.contains("led: GPIO line \"CW_LED\" on gpiochip0, active low"),
            "{d}"
        );
        let c = parse(
            "[robot]\nmodel = \"ur3\"\nprogram = \"cal/path.urp\"\ndashboard_port = 30999\n[button]\nline = \"B\"\n\
             chip = \"/dev/gpiochip4\"\nactive_low = true\ndebounce_ms = 0\n\
             [tool]\nboard = \"tool\"\n[joints]\nsource = \"rtde:127.0.0.1\"\n",
        )
        .unwrap();
        let p = c.ur_program.unwrap();
        assert_eq!(p.dashboard_port, 30999);
        assert_eq!(p.dashboard_addr("10.0.0.2:30004"), "10.0.0.2:30999");
        assert_eq!(p.dashboard_addr("[::1]:30004"), "[::1]:30999");
        assert_eq!(p.dashboard_addr("ur.local"), "ur.local:30999");
        assert_eq!(c.button.unwrap().debounce_ms, 0);
    }

    /// Each bad value: the error names the key (and its line) and says what to give.
    #[test]
    fn every_new_key_has_its_error() {
        let parse = |x: &str| parse_in("every_new_key_has_its_error", x);
        let err = |x: &str| parse(x).unwrap_err().to_string();
        let robot = |body: &str| err(&format!("[robot]\n{body}\n"));
        let button = |body: &str| err(&format!("[button]\n{body}\n"));
        let led = |body: &str| err(&format!("[led]\n{body}\n"));
        let cases: Vec<(String, &str, &str)> = vec![
            (robot("program = \"\""), "[robot] program", "is empty"),
            (
                robot("program = \"path.txt\""),
                "[robot] program",
                "does not end in .urp",
            ),
            (
                robot("program = \"a.urp\\nplay\""),
                "[robot] program",
                "line break",
            ),
            (robot("program = \" a.urp\""), "[robot] program", "spaces"),
            (
                robot(&format!("program = \"{}.urp\"", "a".repeat(300))),
                "[robot] program",
                "longer than 255",
            ),
            (
                robot("program = 7"),
                "[robot] program",
                "7 (integer) is not a string",
            ),
            (
                robot("program = \"a.urp\"\ndashboard_port = 0"),
                "[robot] dashboard_port",
                "1 to 65535",
            ),
            (
                robot("program = \"a.urp\"\ndashboard_port = 70000"),
                "[robot] dashboard_port",
                "1 to 65535",
            ),
            (
                robot("program = \"a.urp\"\ndashboard_port = -1"),
                "[robot] dashboard_port",
                "1 to 65535",
            ),
            (
                robot("program = \"a.urp\"\ndashboard_port = \"29999\""),
                "[robot] dashboard_port",
                "is not an integer",
            ),
            (
                robot("dashboard_port = 29999"),
                "[robot] program",
                "no program",
            ),
            (
                robot("programme = \"a.urp\""),
                "unknown field `programme`",
                "program",
            ),
            (
                button("chip = \"gpiochip0\""),
                "[button] line",
                "missing key",
            ),
            (button("line = \"\""), "[button] line", "1 to 31 bytes"),
            (
                button(&format!("line = \"{}\"", "L".repeat(32))),
                "[button] line",
                "1 to 31 bytes",
            ),
            (
                button("line = \"B\"\nchip = \"\""),
                "[button] chip",
                "names no chip",
            ),
            (
                button("line = \"B\"\nchip = \" gpiochip0\""),
                "[button] chip",
                "names no chip",
            ),
            (
                button("line = \"B\"\nactive_low = \"yes\""),
                "[button] active_low",
                "true or false",
            ),
            (
                button("line = \"B\"\ndebounce_ms = -1"),
                "[button] debounce_ms",
                "0 to 500 ms",
            ),
            (
                button("line = \"B\"\ndebounce_ms = 501"),
                "[button] debounce_ms",
                "0 to 500 ms",
            ),
            (
                button("line = \"B\"\ndebounce_ms = 2.5"),
                "[button] debounce_ms",
                "is not an integer",
            ),
            (
                button("line = \"B\"\nbias = \"pull-up\""),
                "unknown field `bias`",
                "line",
            ),
            (led("chip = \"0\""), "[led] line", "CW_LED"),
            (led("line = \"\""), "[led] line", "1 to 31 bytes"),
            (
                led("line = \"L\"\nchip = \"\""),
                "[led] chip",
                "names no chip",
            ),
            (
                led("line = \"L\"\nactive_low = 1"),
                "[led] active_low",
                "true or false",
            ),
            (button("line = 5"), "[button] line", "is not a string"),
            (
                led("line = \"L\"\nchip = 0"),
                "[led] chip",
                "is not a string",
            ),
            (
                led("line = \"L\"\ndebounce_ms = 30"),
                "unknown field `debounce_ms`",
                "line",
            ),
            (
                err("[button]\nline = \"CW_IO\"\n[led]\nline = \"CW_IO\"\n"),
                "[led] line",
                "the button's line",
            ),
        ];
        for (e, key, fix) in cases {
            assert!(
                e.contains(key) && e.contains(fix),
                "expected {key} / {fix} in: {e}"
            );
            assert!(e.contains("run.toml"), "{e}");
        }
        // A button and a LED with the same name on different chips are two lines.
        assert!(parse(
            "[button]\nline = \"IO\"\nchip = \"gpiochip0\"\n[led]\nline = \"IO\"\nchip = \"gpiochip1\"\n"
        )
        .is_ok());
    }

    #[test]
    fn a_bad_value_names_its_line() {
        let parse = |x: &str| parse_in("a_bad_value_names_its_line", x);
        let err = |x: &str| parse(x).unwrap_err().to_string();
        let lines_before = good().lines().count();
        let e = err("[button]\nline = \"B\"\ndebounce_ms = 9999\n");
        assert!(
            e.contains(&format!("run.toml:{}:", lines_before + 3)),
            "{e}"
        );
    }
}

#[cfg(test)]
mod robot_half_tests {
    //! The robot half: defaults, and an error test for each key.
    use super::*;
    use crate::config::run::RunConfig;

    const HALF: &str = "[robot]\nmodel = \"ur3\"\n[tool]\nboard = \"tool\"\n[joints]\nsource = \"rtde:127.0.0.1\"\n";

    fn parse(test: &str, extra: &str) -> Result<RunConfig, ConfigError> {
        RunConfig::from_toml_str(
            &format!("{}{extra}", crate::config::run::tests::GOOD_FOR_OTHERS),
            &crate::config::run::tests::dir_for_others(test).join("run.toml"),
        )
    }

    #[test]
    fn the_robot_half_resolves_with_its_documented_defaults() {
        let c = parse("robot_half_defaults", HALF).unwrap();
        let r = c.robot.as_ref().unwrap();
        assert_eq!(r.model.name, "ur3");
        assert_eq!(c.rig_list()[r.tool_rig].name, "tool");
        assert_eq!(r.joints.source().describe(), "rtde:127.0.0.1:30004");
        assert_eq!(
            r.watch,
            crate::monitor::robot_watch::RobotWatchOptions::default()
        );
        assert_eq!(r.gate, crate::calibrate::gate::Gate::default());
        assert_eq!(
            r.stillness,
            crate::protocol::stillness::StillnessOptions::default()
        );
        assert_eq!(
            (r.motion_timeout_s, r.recording_timeout_s, r.path_end_s),
            (300.0, 1800.0, 30.0)
        );
        let m = c.recording_config().unwrap();
        assert_eq!(m.tool().name, "tool");
        assert_eq!(m.max_poses(), None);
        assert!(
            c.describe()
                .contains("robot: ur3 (6 joints), tool rig tool, joints rtde:127.0.0.1:30004"),
            "{}",
            c.describe()
        );
        let c = parse(
            "robot_half_set",
            &format!(
                "{HALF}[protocol]\nsettle_s = 0.2\nframes_per_pose = 3\n[gate]\nmax_base_std_mm = 0.2\n\
                 max_held_out_rms_mm = 1.0\n"
            ),
        )
        .unwrap();
        let r = c.robot.unwrap();
        assert_eq!(
            (r.stillness.settle_s, r.stillness.frames_per_pose),
            (0.2, 3)
        );
        assert_eq!(
            (r.gate.max_base_std_mm, r.gate.max_held_out_rms_mm),
            (0.2, 1.0)
        );
        assert!(parse("robot_half_none", "").unwrap().robot.is_none());
    }

    #[test]
    fn every_robot_half_key_has_its_error() {
        let err = |x: &str| parse("robot_half_errors", x).unwrap_err().to_string();
        let with = |robot: &str, rest: &str| {
            err(&format!(
                "[robot]\nmodel = \"ur3\"\n{robot}\n[tool]\nboard = \"tool\"\n[joints]\nsource = \"rtde:127.0.0.1\"\n{rest}"
            ))
        };
        let cases: Vec<(String, &str, &str)> = vec![
            (err("[robot]\nmodel = \"ur3\"\n"), "[robot] model", "needs the robot's joint feed"),
            (err("[robot]\nthreshold_mm = 2.0\n"), "[robot] threshold_mm", "add [joints]"),
            (err("[tool]\nboard = \"tool\"\n"), "[tool]", "add [joints]"),
            (err("[protocol]\nsettle_s = 1.0\n"), "[protocol]", "add [joints]"),
            (err("[gate]\nmax_base_std_mm = 1.0\n"), "[gate]", "add [joints]"),
            (
                err("[robot]\nprogram = \"a.urp\"\n"),
                "[robot] program",
                "needs the robot's joint feed",
            ),
            (
                err("[joints]\nsource = \"rtde:127.0.0.1\"\n"),
                "[robot] model",
                "missing",
            ),
            (
                err("[robot]\nmodel = \"ur3\"\n[joints]\nsource = \"rtde:127.0.0.1\"\n"),
                "[tool] board",
                "missing",
            ),
            (
                err("[robot]\nmodel = \"ur99\"\n[tool]\nboard = \"tool\"\n[joints]\nsource = \"rtde:127.0.0.1\"\n"),
                "[robot] model",
                "ur99",
            ),
            (
                err("[robot]\nmodel = \"ur3\"\n[tool]\nboard = \"world\"\n[joints]\nsource = \"rtde:127.0.0.1\"\n"),
                "[tool] board",
                "two different rigs",
            ),
            (
                err("[robot]\nmodel = \"ur3\"\n[tool]\nboard = \"fixture-a\"\n[joints]\nsource = \"rtde:127.0.0.1\"\n"),
                "[tool] board",
                "cannot be a [[component]]",
            ),
            (
                err("[robot]\nmodel = \"ur3\"\n[tool]\nboard = \"nope\"\n[joints]\nsource = \"rtde:127.0.0.1\"\n"),
                "[tool] board",
                "names no rig",
            ),
            (
                err("[robot]\nmodel = \"ur3\"\n[tool]\nboard = \"tool\"\n[joints]\nsource = \"serial:x\"\n"),
                "[joints] source",
                "serial",
            ),
            (
                err("[robot]\nmodel = \"ur3\"\n[tool]\nboard = \"tool\"\n[joints]\nsource = \"rtde:127.0.0.1\"\ntimeout_s = 0\n"),
                "[joints] timeout_s",
                "not a timeout",
            ),
            (with("threshold_mm = 0.0", ""), "[robot] threshold_mm", "0.001"),
            (with("threshold_deg = 100.0", ""), "[robot] threshold_deg", "90"),
            (with("motion_timeout_s = 0.5", ""), "[robot] motion_timeout_s", "86400"),
            (with("recording_timeout_s = -1.0", ""), "[robot] recording_timeout_s", "86400"),
            (with("path_end_s = 0.1", ""), "[robot] path_end_s", "3600"),
            (with("", "[protocol]\nsettle_s = -1.0\n"), "[protocol] settle_s", "seconds"),
            (with("", "[protocol]\nframes_per_pose = 0\n"), "[protocol] frames_per_pose", "1..="),
            (with("", "[protocol]\nsettle = 1.0\n"), "unknown field `settle`", "settle_s"),
            (with("", "[gate]\nmax_reprojection_rms_px = 0.0\n"), "[gate] max_reprojection_rms_px", "0.001"),
            (with("", "[gate]\nmax_base_std_mm = 1e9\n"), "[gate] max_base_std_mm", "1000"),
            (with("", "[gate]\nmax_base_std_deg = 0.0\n"), "[gate] max_base_std_deg", "1.000e-5"),
            (with("", "[gate]\nmax_tool_std_mm = -1.0\n"), "[gate] max_tool_std_mm", "1000"),
            (with("", "[gate]\nmax_tool_std_deg = 91.0\n"), "[gate] max_tool_std_deg", "90"),
            (with("", "[gate]\nmax_rejected_fraction = 1.5\n"), "[gate] max_rejected_fraction", "1"),
            (with("", "[gate]\nmax_correlation = 0.1\n"), "[gate] max_correlation", "0.5"),
            (with("", "[gate]\nmax_held_out_rms_mm = 0.0\n"), "[gate] max_held_out_rms_mm", "0.001"),
            (with("", "[gate]\nmax_rms = 1.0\n"), "unknown field `max_rms`", "max_reprojection_rms_px"),
        ];
        for (e, key, fix) in cases {
            assert!(
                e.contains(key) && e.contains(fix),
                "expected {key} / {fix} in: {e}"
            );
            assert!(e.contains("run.toml"), "{e}");
        }
    }
}
