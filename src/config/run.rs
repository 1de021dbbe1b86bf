//! The appliance's config (`cellwatch run --config FILE`): the shared `rigs`/`[[board]]`,
//! `[camera]` and `[world]` sections, plus what interfaces.md fixes for `run` and its
//! extensions. Validated into [`RunConfig`], which cannot hold a bad value.
//!
//! ```toml
//! device_id = "cell-a"                 # letters, digits, '-' and '_' (an MQTT topic level)
//! state_dir = "/var/lib/cellwatch"     # default shown; relative paths are relative to this file
//! rigs = "rigs.toml"                   # [[board]] tables; or inline [[board]] tables here
//!
//! [camera]
//! source = "sim:scenario.toml"         # v4l2:/dev/videoN | libcamera:<index> | images:<dir> | sim:<scenario.toml>
//! intrinsics = "camera.yaml"           # required for images:; sim: may give width_px/height_px
//! fps = 10.0                           # the frame clock of images: and sim: (default 10)
//!
//! [world]
//! board = "world"
//!
//! [[component]]
//! name = "fixture-a"                   # as on MQTT: …/component/<name>/state
//! board = "fixture-a"
//! threshold_mm = 1.5                   # default 1.5
//! threshold_deg = 0.5                  # default 0.5
//!
//! [mqtt]                               # optional: without it events are only logged
//! url = "mqtt://127.0.0.1:1883"        # mqtts:// for TLS (then ca_file)
//! prefix = "cellwatch"                 # topics: <prefix>/<device_id>/...
//! commands = false                     # accept …/request/<cmd>
//! # command_key_file = "command.key"   # requests signed with HMAC-SHA256 (see the README)
//! # username = "cellwatch"             # with password or password_file
//! # ca_file = "ca.pem"                 # client_cert_file and client_key_file optional
//! discovery = false                    # Home Assistant MQTT discovery
//! discovery_prefix = "homeassistant"
//!
//! [monitor]                            # defaults shown (crate::monitor::MonitorOptions)
//! window_s = 1.0
//! min_views = 8
//! persist_s = 0.4
//! missing_after_s = 30.0
//! hysteresis = 0.6
//! establish_s = 1.0
//! camera_threshold_mm = 10.0
//! camera_threshold_deg = 0.5
//! max_rig_rms_px = 1.0                 # a rig pose with a worse reprojection is not a usable view
//! max_view_sigma_mm = 5.0              # ... nor one that fixes the rig's position worse (one marker)
//! min_marker_contrast = 40.0           # ... nor one whose markers stand out less (grey levels; near dark)
//! state_interval_s = 10.0              # retained states renewed at least this often
//! stats_interval_s = 10.0              # …/stats this often
//!
//! [robot]                              # optional: the UR program of a field recalibration
//! program = "cellwatch_path.urp"       # started through the UR Dashboard Server
//! dashboard_port = 29999               # default shown
//! calibration = "calibration.json"     # the commissioning calibration (`calibrate --json`)
//!
//! [button]                             # optional: without it there is no button
//! line = "CW_BUTTON"                   # the GPIO line's name (`gpioinfo`)
//! # chip = "gpiochip0"                 # default: every chip is searched
//! active_low = false                   # default false: pressed reads high
//! debounce_ms = 30                     # default 30, at most 500
//!
//! [led]                                # optional: without it there is no LED
//! line = "CW_LED"
//! # chip = "gpiochip0"
//! active_low = false                   # default false: on drives high
//!
//! [web]                                # optional: the live view (crate::web); off without it
//! listen = "127.0.0.1:8080"            # default; another address needs token_file
//! # token_file = "web.token"           # Authorization: Bearer <token> or ?token=<token>
//! ```

use std::path::{Path, PathBuf};

use serde::Deserialize;
use toml::Spanned;

use super::measure::RawProtocol;
use super::monitor::{monitor, MonitorSection, RawMonitor};
use super::mqtt::{mqtt, RawMqtt};
use super::robot_cell::{
    calibration_file, robot_setup, ur_program, RawGate, RawRobotHalf, RawRunRobot, RobotSetup,
};
use super::sections::{
    self, ButtonConfig, CameraConfig, LedConfig, RawBoardRef, RawButton, RawCamera, RawJoints,
    RawLed, RigSet,
};
use super::sparkplug::{sparkplug, RawSparkplug, SparkplugConfig};
use super::web::{web, RawWeb, WebConfig};
use super::{ConfigError, ConfigFile, MeasureConfig};
use crate::monitor::{ComponentSpec, MonitorOptions};
use crate::vision::Rig;

pub use super::monitor::{DEFAULT_MAX_VIEW_SIGMA_MM, DEFAULT_MIN_MARKER_CONTRAST};
pub use super::mqtt::MqttConfig;
pub use super::robot_cell::{CalibrationFile, UrProgram, MAX_PROGRAM_BYTES};

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawRunFile {
    device_id: Option<Spanned<String>>,
    state_dir: Option<Spanned<String>>,
    rigs: Option<Spanned<String>>,
    board: Option<toml::Value>,
    camera: Option<RawCamera>,
    world: Option<RawBoardRef>,
    #[serde(default)]
    component: Vec<RawComponent>,
    mqtt: Option<RawMqtt>,
    monitor: Option<RawMonitor>,
    robot: Option<RawRunRobot>,
    tool: Option<RawBoardRef>,
    joints: Option<RawJoints>,
    protocol: Option<RawProtocol>,
    gate: Option<RawGate>,
    button: Option<RawButton>,
    led: Option<RawLed>,
    web: Option<RawWeb>,
    sparkplug: Option<RawSparkplug>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawComponent {
    name: Option<Spanned<String>>,
    board: Option<Spanned<String>>,
    threshold_mm: Option<Spanned<f64>>,
    threshold_deg: Option<Spanned<f64>>,
}

/// One watched component and its rig.
#[derive(Debug, Clone, PartialEq)]
pub struct Component {
    pub spec: ComponentSpec,
    pub rig_index: usize,
}

/// A run config that passed every check.
#[derive(Debug, Clone)]
pub struct RunConfig {
    file: ConfigFile,
    pub device_id: String,
    pub state_dir: PathBuf,
    pub camera: CameraConfig,
    pub rigs: RigSet,
    pub world_rig: usize,
    pub components: Vec<Component>,
    pub mqtt: Option<MqttConfig>,
    pub monitor: MonitorOptions,
    pub max_rig_rms_px: f64,
    /// A rig pose whose position it fixes less well than this (mm, `vision::uncertainty`) is
    /// not a usable view.
    pub max_view_sigma_mm: f64,
    /// A rig pose is a usable view only when every marker it used stands out of its quiet
    /// zone by this many grey levels (`vision::tracking::marker_contrast`).
    pub min_marker_contrast: f64,
    pub state_interval_s: f64,
    pub stats_interval_s: f64,
    /// `[robot] program`: started for a field recalibration; `None`: cellwatch waits for the
    /// robot to move.
    pub ur_program: Option<UrProgram>,
    /// `[robot] calibration`: the commissioning calibration (the JSON of `cellwatch calibrate
    /// --json` or `identify --json`), read and checked; taken into the store once per content.
    pub calibration_file: Option<CalibrationFile>,
    /// `[button]`; `None`: no button.
    pub button: Option<ButtonConfig>,
    /// `[led]`; `None`: no LED.
    pub led: Option<LedConfig>,
    /// The robot half (`[joints]`, the robot's model, `[tool]`, `[protocol]`, `[gate]`):
    /// the robot watched and recalibrated; `None` without `[joints]`.
    pub robot: Option<RobotSetup>,
    /// `[web]`: the live view; `None`: off.
    pub web: Option<WebConfig>,
    /// `[sparkplug]`: the Sparkplug B edge node; `None`: off.
    pub sparkplug: Option<SparkplugConfig>,
}

fn valid_topic_level(s: &str) -> bool {
    !s.is_empty()
        && s.len() <= 64
        && s.chars()
            .all(|c| c.is_ascii_alphanumeric() || c == '-' || c == '_')
}

impl RunConfig {
    pub fn from_file(path: &Path) -> Result<Self, ConfigError> {
        Self::validate(ConfigFile::read(path)?)
    }

    pub fn from_toml_str(text: &str, path: &Path) -> Result<Self, ConfigError> {
        Self::validate(ConfigFile::from_text(text, path))
    }

    pub fn path(&self) -> &Path {
        self.file.path()
    }

    /// The config's text (hashed for `…/info`).
    pub fn text(&self) -> &str {
        self.file.text()
    }

    pub fn rig_list(&self) -> &[Rig] {
        self.rigs.rigs()
    }

    fn validate(cfg: ConfigFile) -> Result<Self, ConfigError> {
        let raw: RawRunFile = cfg.parse()?;
        let device_id = match &raw.device_id {
            Some(d) if valid_topic_level(d.get_ref()) => d.get_ref().clone(),
            Some(d) => {
                return Err(cfg.key_error_at(
                    "device_id",
                    d.span().start,
                    format!(
                        "\"{}\" must be 1 to 64 letters, digits, '-' or '_' (it is an MQTT topic level)",
                        d.get_ref()
                    ),
                ))
            }
            None => return Err(cfg.key_error("device_id", "missing key: name this box, e.g. device_id = \"cell-a\"")),
        };
        let state_dir = raw
            .state_dir
            .as_ref()
            .map_or(PathBuf::from("/var/lib/cellwatch"), |d| {
                cfg.resolve(d.get_ref())
            });
        let camera = sections::camera(&cfg, raw.camera.as_ref())?;
        // `run` always names its rigs (the sim default rigs are the measurement cell's).
        let rigs = sections::rigs(&cfg, raw.rigs.as_ref(), raw.board.is_some(), None)?;
        let world_rig = rigs.board(&cfg, raw.world.as_ref(), "world", "world")?;
        check_scenario(&cfg, &camera, &rigs)?;
        if raw.component.is_empty() {
            return Err(cfg.key_error(
                "[[component]]",
                "missing: add one [[component]] table per watched rig (name, board, threshold_mm, threshold_deg)",
            ));
        }
        let mut components: Vec<Component> = Vec::new();
        for (i, c) in raw.component.iter().enumerate() {
            let key = |k: &str| format!("[[component]] {} {k}", i + 1);
            let name = match &c.name {
                Some(n) if valid_topic_level(n.get_ref()) => n.get_ref().clone(),
                Some(n) => {
                    return Err(cfg.key_error_at(
                        &key("name"),
                        n.span().start,
                        format!(
                        "\"{}\" must be 1 to 64 letters, digits, '-' or '_' (an MQTT topic level)",
                        n.get_ref()
                    ),
                    ))
                }
                None => return Err(cfg.key_error(&key("name"), "missing key")),
            };
            if components.iter().any(|o| o.spec.name == name) {
                return Err(cfg.key_error(&key("name"), format!("\"{name}\" is used twice")));
            }
            let board = RawBoardRef {
                board: c.board.clone(),
            };
            let rig_index = rigs.board(&cfg, Some(&board), &format!("[component] {name}"), "")?;
            if rig_index == world_rig {
                return Err(cfg.key_error(
                    &key("board"),
                    "the world rig defines the frame b: it cannot be a component",
                ));
            }
            if let Some(o) = components.iter().find(|o| o.rig_index == rig_index) {
                return Err(cfg.key_error(
                    &key("board"),
                    format!("component \"{}\" already watches this rig", o.spec.name),
                ));
            }
            let threshold = |v: &Option<Spanned<f64>>, k: &str, default: f64, max: f64| match v {
                None => Ok(default),
                Some(s) => crate::limits::finite_in(*s.get_ref(), 1e-3, max)
                    .map_err(|e| cfg.key_error_at(&key(k), s.span().start, e.to_string())),
            };
            components.push(Component {
                spec: ComponentSpec {
                    name,
                    threshold_mm: threshold(&c.threshold_mm, "threshold_mm", 1.5, 1000.0)?,
                    threshold_deg: threshold(&c.threshold_deg, "threshold_deg", 0.5, 90.0)?,
                },
                rig_index,
            });
        }
        let mqtt = match &raw.mqtt {
            None => None,
            Some(m) => Some(mqtt(&cfg, m, &device_id)?),
        };
        let MonitorSection {
            options: monitor,
            max_rig_rms_px,
            max_view_sigma_mm,
            min_marker_contrast,
            state_interval_s,
            stats_interval_s,
        } = monitor(&cfg, raw.monitor.as_ref())?;
        let ur_program = ur_program(&cfg, raw.robot.as_ref())?;
        let half = RawRobotHalf {
            name: raw.robot.as_ref().and_then(|r| r.name.as_ref()),
            model: raw.robot.as_ref().and_then(|r| r.model.as_ref()),
            mdh: raw.robot.as_ref().and_then(|r| r.mdh.as_ref()),
            threshold_mm: raw.robot.as_ref().and_then(|r| r.threshold_mm.as_ref()),
            threshold_deg: raw.robot.as_ref().and_then(|r| r.threshold_deg.as_ref()),
            motion_timeout_s: raw.robot.as_ref().and_then(|r| r.motion_timeout_s.as_ref()),
            recording_timeout_s: raw
                .robot
                .as_ref()
                .and_then(|r| r.recording_timeout_s.as_ref()),
            path_end_s: raw.robot.as_ref().and_then(|r| r.path_end_s.as_ref()),
        };
        let robot = robot_setup(
            &cfg,
            &half,
            raw.tool.as_ref(),
            raw.joints.as_ref(),
            raw.protocol.as_ref(),
            raw.gate.as_ref(),
            &rigs,
            world_rig,
        )?;
        if let (Some(p), None) = (&ur_program, &robot) {
            return Err(cfg.key_error(
                "[robot] program",
                format!(
                    "\"{}\" needs the robot's joint feed to record the path: add [joints] with \
                     source = \"rtde:HOST\", [robot] model and [tool] board",
                    p.program
                ),
            ));
        }
        if let Some(r) = &robot {
            if components.iter().any(|c| c.rig_index == r.tool_rig) {
                return Err(cfg.key_error(
                    "[tool] board",
                    "the tool rig moves with the robot: it cannot be a [[component]]",
                ));
            }
        }
        let calibration_file = calibration_file(&cfg, raw.robot.as_ref())?;
        let button = sections::button(&cfg, raw.button.as_ref())?;
        let led = sections::led(&cfg, raw.led.as_ref(), button.as_ref())?;
        let web = web(&cfg, raw.web.as_ref())?;
        let sparkplug = sparkplug(&cfg, raw.sparkplug.as_ref(), &device_id, mqtt.is_some())?;
        Ok(RunConfig {
            file: cfg,
            device_id,
            state_dir,
            camera,
            rigs,
            world_rig,
            components,
            mqtt,
            monitor,
            max_rig_rms_px,
            max_view_sigma_mm,
            min_marker_contrast,
            state_interval_s,
            stats_interval_s,
            ur_program,
            calibration_file,
            button,
            led,
            robot,
            web,
            sparkplug,
        })
    }

    /// The measurement a field recalibration records, when the robot half is configured: this
    /// file (for its errors), the robot, camera, rigs, joint feed and stillness options; no
    /// `max_poses` (the path ends the recording).
    pub fn recording_config(&self) -> Option<MeasureConfig> {
        let r = self.robot.as_ref()?;
        Some(MeasureConfig {
            file: self.file.clone(),
            robot: r.model.clone(),
            camera: self.camera.clone(),
            rigs: self.rigs.clone(),
            world_rig: self.world_rig,
            tool_rig: r.tool_rig,
            joints: r.joints.clone(),
            stillness: r.stillness.clone(),
            max_poses: None,
        })
    }

    /// What the config resolved to, for `check-config`.
    pub fn describe(&self) -> String {
        let mut s = format!(
            "{}: a run config\ndevice_id: {}\nstate_dir: {}\ncamera: {} at {} fps, {}x{} px\nworld rig: {}\n",
            self.path().display(),
            self.device_id,
            self.state_dir.display(),
            self.camera.source(),
            self.camera.fps(),
            self.camera.model().width_px,
            self.camera.model().height_px,
            self.rigs.rigs()[self.world_rig].name
        );
        // What the thresholds ask of a view before a reference is established: the run says
        // it when a component stays short of it, check-config says it up front.
        let views = crate::monitor::views_in_window(&self.monitor, self.camera.fps());
        let limit = |t| crate::monitor::establishing_scatter_limit(t, views);
        for c in &self.components {
            s.push_str(&format!(
                "component {}: rig {}, thresholds {} mm, {} deg (a reference needs one view to \
                 scatter under {:.3} mm, {:.3} deg at {} fps)\n",
                c.spec.name,
                self.rigs.rigs()[c.rig_index].name,
                c.spec.threshold_mm,
                c.spec.threshold_deg,
                limit(c.spec.threshold_mm),
                limit(c.spec.threshold_deg),
                self.camera.fps()
            ));
        }
        match &self.mqtt {
            Some(m) => s.push_str(&format!(
                "mqtt: {} prefix {}/{}, commands {}{}{}\n",
                m.url,
                m.prefix,
                self.device_id,
                if m.commands { "on" } else { "off" },
                if m.command_key_file.is_some() {
                    " (signed)"
                } else {
                    ""
                },
                if m.discovery_prefix.is_some() {
                    ", Home Assistant discovery"
                } else {
                    ""
                }
            )),
            None => s.push_str("mqtt: none (events are logged only)\n"),
        }
        if let Some(sp) = &self.sparkplug {
            s.push_str(&format!(
                "sparkplug: edge node {}/{} on {}{}, numbers at most every {} s, {} messages kept in an outage\n",
                sp.group_id,
                sp.edge_node_id,
                sp.url
                    .as_ref()
                    .or(self.mqtt.as_ref().map(|m| &m.url))
                    .map_or_else(String::new, ToString::to_string),
                sp.primary_host_id
                    .as_ref()
                    .map_or_else(String::new, |h| format!(", primary host {h}")),
                sp.data_interval_s,
                sp.history
            ));
        }
        if let Some(r) = &self.robot {
            s.push_str(&format!(
                "robot: {} ({} joints), tool rig {}, joints {} (timeout {} s); watched at {} mm, \
                 {} deg; recalibration gate: reprojection {} px, base std {} mm / {} deg, tool \
                 std {} mm, held-out {} mm\n",
                r.model.name,
                r.model.dof(),
                self.rigs.rigs()[r.tool_rig].name,
                r.joints.source().describe(),
                r.joints.timeout().as_secs_f64(),
                r.watch.threshold_mm,
                r.watch.threshold_deg,
                r.gate.max_reprojection_rms_px,
                r.gate.max_base_std_mm,
                r.gate.max_base_std_deg,
                r.gate.max_tool_std_mm,
                r.gate.max_held_out_rms_mm
            ));
        }
        if let Some(p) = &self.ur_program {
            s.push_str(&format!(
                "robot program: {} through the Dashboard Server on port {}\n",
                p.program, p.dashboard_port
            ));
        }
        let gpio = |l: &crate::hw::LineSpec| {
            format!(
                "GPIO line \"{}\" on {}{}",
                l.line,
                l.chip.as_deref().unwrap_or("any chip"),
                if l.active_low { ", active low" } else { "" }
            )
        };
        if let Some(b) = &self.button {
            s.push_str(&format!(
                "button: {}, debounce {} ms\n",
                gpio(&b.line),
                b.debounce_ms
            ));
        }
        if let Some(l) = &self.led {
            s.push_str(&format!("led: {}\n", gpio(&l.line)));
        }
        if let Some(w) = &self.web {
            s.push_str(&format!(
                "web: live view on http://{}/{}\n",
                w.listen,
                match &w.token {
                    Some((_, path)) => format!(" (token from {})", path.display()),
                    None => String::new(),
                }
            ));
        }
        s
    }
}

/// A `sim:` scenario file is read and checked with the config (its rigs included), so a
/// scenario that cannot work is a config error at `check-config` and at the start of `run`,
/// not a camera fault retried for ever.
fn check_scenario(
    cfg: &ConfigFile,
    camera: &CameraConfig,
    rigs: &RigSet,
) -> Result<(), ConfigError> {
    use crate::capture::{CameraSourceSpec, SimScenario};
    let CameraSourceSpec::Sim(SimScenario::File(path)) = camera.source() else {
        return Ok(());
    };
    let bad = |message: String| {
        cfg.key_error(
            "[camera] source",
            format!("sim:{}: {message}", path.display()),
        )
    };
    let text = crate::store::read_file::read_text(path)
        .map_err(|e| bad(format!("cannot read the scenario: {e}")))?;
    let names: Vec<&str> = rigs.rigs().iter().map(|r| r.name.as_str()).collect();
    crate::sim::scenario::Scenario::from_toml_str(&text, &path.display().to_string(), &names)
        .map_err(|e| bad(e.to_string()))?;
    Ok(())
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;

    /// For the tests of the newer tables (`hw_robot_tests`).
    pub(crate) const GOOD_FOR_OTHERS: &str = GOOD;

    /// A directory of its own for each test of `hw_robot_tests` (tests run in parallel).
    pub(crate) fn dir_for_others(name: &str) -> PathBuf {
        dir_named(&format!("-{name}"))
    }

    fn dir() -> PathBuf {
        dir_named("")
    }

    fn dir_named(name: &str) -> PathBuf {
        let d = std::env::temp_dir().join(format!("cw-runcfg-{}{name}", std::process::id()));
        std::fs::create_dir_all(&d).unwrap();
        let dict = crate::vision::DictionaryKind::from_name("DICT_6X6_250").unwrap();
        let rigs = [
            Rig::planar_grid("world", dict, 2, 2, 50.0, 10.0, 0).unwrap(),
            Rig::planar_grid("fixture-a", dict, 2, 2, 40.0, 10.0, 10).unwrap(),
            Rig::planar_grid("tool", dict, 2, 2, 30.0, 8.0, 20).unwrap(),
        ];
        // Tests sharing a directory run in parallel and each writes these files again: written
        // beside and renamed, so a test reading them never sees one half written.
        let write_whole = |name: &str, text: &str| {
            let partial = d.join(format!("{name}.{:?}.partial", std::thread::current().id()));
            std::fs::write(&partial, text).unwrap();
            std::fs::rename(&partial, d.join(name)).unwrap();
        };
        write_whole("rigs.toml", &crate::vision::rig::rigs_to_toml(&rigs));
        write_whole("scenario.toml", SCENARIO);
        d
    }

    const SCENARIO: &str = "camera_position_mm = [350.0, -450.0, 800.0]\ncamera_target_mm = [20.0, 60.0, 0.0]\n[[component]]\nrig = \"fixture-a\"\ntranslation_mm = [230.0, 60.0, 0.0]\n";

    /// Issue 17, defect 10: a scenario that cannot be rendered is the config's error (exit 2 at
    /// check-config and run), not a camera fault retried for ever.
    #[test]
    fn a_sim_scenario_is_checked_with_the_config() {
        let d = dir_named("-scenario");
        let err = |source: &str| {
            RunConfig::from_toml_str(
                &GOOD.replace("sim:scenario.toml", source),
                &d.join("run.toml"),
            )
            .unwrap_err()
            .to_string()
        };
        let e = err("sim:nope.toml");
        assert!(
            e.contains("[camera] source") && e.contains("nope.toml") && e.contains("cannot read"),
            "{e}"
        );
        assert!(err("sim:/dev/zero").contains("not a file cellwatch can read"));
        let fifo = d.join("fifo");
        let _ = std::fs::remove_file(&fifo);
        assert!(std::process::Command::new("mkfifo")
            .arg(&fifo)
            .status()
            .unwrap()
            .success());
        assert!(err("sim:fifo").contains("not a file cellwatch can read"));
        std::fs::write(d.join("bad.toml"), SCENARIO.replace("fixture-a", "lathe")).unwrap();
        assert!(err("sim:bad.toml").contains("lathe"));
        assert!(RunConfig::from_toml_str(GOOD, &d.join("run.toml")).is_ok());
    }

    /// `[camera] pixel_format`: a V4L2 camera's one format, in the user's spelling; refused
    /// for other sources and for a code cellwatch does not read, naming the ones it does.
    #[test]
    fn a_v4l2_camera_may_be_held_to_one_pixel_format() {
        let d = dir_named("-pixel-format");
        crate::store::camera_file::write(
            &d.join("camera.yaml"),
            &crate::sim::virtual_cell::default_camera_model(640, 480),
        )
        .unwrap();
        let with = |camera: &str| {
            RunConfig::from_toml_str(
                &GOOD.replace("source = \"sim:scenario.toml\"\n", camera),
                &d.join("run.toml"),
            )
        };
        let v4l2 = "source = \"v4l2:/dev/video0\"\nintrinsics = \"camera.yaml\"\n";
        let format = |f: &str| {
            with(&format!("{v4l2}pixel_format = \"{f}\"\n")).map(|c| c.camera.pixel_format())
        };
        assert_eq!(with(v4l2).unwrap().camera.pixel_format(), None);
        assert_eq!(
            format("YUYV").unwrap(),
            Some(crate::capture::convert::PixelFormat::Yuyv)
        );
        assert_eq!(
            format("mjpeg").unwrap(),
            Some(crate::capture::convert::PixelFormat::Mjpeg)
        );
        let e = format("RGB3").unwrap_err().to_string();
        assert!(
            e.contains("[camera] pixel_format") && e.contains("RGB3") && e.contains("GREY, YUYV"),
            "{e}"
        );
        let e = with("source = \"sim:scenario.toml\"\npixel_format = \"GREY\"\n")
            .unwrap_err()
            .to_string();
        assert!(e.contains("v4l2: cameras only"), "{e}");
    }

    const GOOD: &str = "device_id = \"cell-a\"\nstate_dir = \"state\"\nrigs = \"rigs.toml\"\n[camera]\nsource = \"sim:scenario.toml\"\n[world]\nboard = \"world\"\n[[component]]\nname = \"fixture-a\"\nboard = \"fixture-a\"\n[mqtt]\nurl = \"mqtt://127.0.0.1:1883\"\n";

    fn err(text: &str) -> String {
        RunConfig::from_toml_str(text, &dir().join("run.toml"))
            .unwrap_err()
            .to_string()
    }

    /// [`err`] in a directory of its own (tests run in parallel, each writes its rigs file).
    fn err_in(text: &str) -> String {
        RunConfig::from_toml_str(text, &dir_named("-prefix").join("run.toml"))
            .unwrap_err()
            .to_string()
    }

    #[test]
    fn a_good_config_resolves_and_every_bad_key_is_named() {
        let c = RunConfig::from_toml_str(GOOD, &dir().join("run.toml")).unwrap();
        assert_eq!(c.device_id, "cell-a");
        assert!(c.state_dir.ends_with("state"));
        assert_eq!(c.components[0].spec.threshold_mm, 1.5);
        assert!(c.describe().contains("component fixture-a: rig fixture-a"));
        // What the thresholds ask of a view (10 fps default, window 1 s): 0.25 x 1.5 x sqrt(10).
        assert!(
            c.describe()
                .contains("a reference needs one view to scatter under 1.186 mm"),
            "{}",
            c.describe()
        );
        assert!(err(&GOOD.replace("cell-a", "cell/a")).contains("device_id"));
        assert!(
            err(&GOOD.replace("device_id = \"cell-a\"\n", "")).contains("device_id: missing key")
        );
        assert!(err(&GOOD.replace(
            "name = \"fixture-a\"\nboard = \"fixture-a\"",
            "name = \"f\"\nboard = \"nope\""
        ))
        .contains("names no rig"));
        assert!(
            err(&GOOD.replace("board = \"fixture-a\"", "board = \"world\""))
                .contains("cannot be a component")
        );
        assert!(err(&GOOD.replace(
            "board = \"fixture-a\"\n",
            "board = \"fixture-a\"\nthreshold_mm = -1.0\n"
        ))
        .contains("threshold_mm"));
        assert!(err(&GOOD.replace("mqtt://127.0.0.1:1883", "tcp://x")).contains("[mqtt] url"));
        assert!(err(&GOOD.replace("mqtt://127.0.0.1:1883", "mqtts://x")).contains("ca_file"));
        assert!(
            err(&format!("{GOOD}command_key_file = \"missing.key\"\n")).contains("no such file")
        );
        assert!(err(&format!("{GOOD}[monitor]\npersist_s = 1e9\n")).contains("[monitor] persist_s"));
        for bad in ["0", "65", "-3"] {
            let e = err(&format!("{GOOD}[monitor]\nmin_views = {bad}\n"));
            assert!(
                e.contains("[monitor] min_views") && e.contains("1..=64"),
                "{e}"
            );
        }
        let e = err(&format!("{GOOD}[monitor]\nmin_views = 2.5\n"));
        assert!(e.contains("min_views"), "{e}");
        let e = err(&format!("{GOOD}[monitor]\nmax_view_sigma_mm = 0.0\n"));
        assert!(
            e.contains("[monitor] max_view_sigma_mm") && e.contains("0.01"),
            "{e}"
        );
        assert!(err(&format!("{GOOD}colour = 1\n")).contains("unknown field"));
        let no_mqtt = GOOD.split("[mqtt]").next().unwrap();
        assert!(RunConfig::from_toml_str(no_mqtt, &dir().join("run.toml"))
            .unwrap()
            .mqtt
            .is_none());
    }

    /// What `check-config` passed and the run then failed on (issue 17, defect 10): a NUL or
    /// a line break in the prefix (the broker drops malformed UTF-8 topics), a prefix longer
    /// than a topic can be, and a password file that is a device.
    #[test]
    fn the_prefix_and_the_password_file_are_checked_before_the_run() {
        for (prefix, says) in [
            ("plant\\u0000a", "control character"),
            ("plant\\na", "control character"),
        ] {
            let e = err_in(&format!("{GOOD}prefix = \"{prefix}\"\n"));
            assert!(
                e.contains("[mqtt] prefix") && e.contains(says),
                "{prefix}: {e}"
            );
        }
        let long = "p".repeat(70_000);
        let e = err_in(&format!("{GOOD}prefix = \"{long}\"\n"));
        assert!(
            e.contains("70000 bytes") && e.contains("at most 1024"),
            "{}",
            &e[..200.min(e.len())]
        );
        assert!(
            e.len() < 400,
            "the error does not repeat the whole prefix: {} bytes",
            e.len()
        );
        let ok = RunConfig::from_toml_str(
            &format!("{GOOD}prefix = \"plant/line-3\"\n"),
            &dir_named("-prefix").join("run.toml"),
        )
        .unwrap();
        assert_eq!(ok.mqtt.unwrap().prefix, "plant/line-3");
        let e = err_in(&format!(
            "{GOOD}username = \"u\"\npassword_file = \"/dev/zero\"\n"
        ));
        assert!(
            e.contains("[mqtt] password_file")
                && e.contains("a device node")
                && !e.contains("no such file"),
            "{e}"
        );
        let e = err_in(&format!(
            "{GOOD}username = \"u\"\npassword_file = \"missing.pw\"\n"
        ));
        assert!(e.contains("no such file"), "{e}");
    }

    #[test]
    fn sparkplug_is_checked_key_by_key() {
        let with = |table: &str| format!("{GOOD}[sparkplug]\n{table}");
        let sp =
            RunConfig::from_toml_str(&with("group_id = \"plant-1\"\n"), &dir().join("run.toml"))
                .unwrap()
                .sparkplug
                .unwrap();
        assert_eq!(
            (
                sp.edge_node_id.as_str(),
                sp.data_interval_s,
                sp.history,
                sp.url.is_none()
            ),
            ("cell-a", 10.0, 10_000, true),
            "defaults: the device id, 10 s, 10000 messages, the [mqtt] broker"
        );
        assert!(err(&with("")).contains("[sparkplug] group_id"));
        let e = err(&with("group_id = \"plant/1\"\n"));
        assert!(
            e.contains("[sparkplug] group_id") && e.contains("'/'"),
            "{e}"
        );
        assert!(err(&with("group_id = 3\n")).contains("a string"));
        assert!(err(&with("group_id = \"p\"\nhistory = 0\n")).contains("[sparkplug] history"));
        assert!(err(&with("group_id = \"p\"\nurl = \"tcp://x\"\n")).contains("[sparkplug] url"));
        assert!(
            err(&with("group_id = \"p\"\ndata_interval_s = -1.0\n")).contains("data_interval_s")
        );
        assert!(err(&with("group_id = \"p\"\nhost = \"x\"\n")).contains("host"));
        let no_mqtt = GOOD.split("[mqtt]").next().unwrap();
        let e = err(&format!("{no_mqtt}[sparkplug]\ngroup_id = \"p\"\n"));
        assert!(e.contains("needs [mqtt]"), "{e}");
    }
}
