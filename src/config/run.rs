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
//! source = "sim:scenario.toml"         # images:<dir> | sim:<scenario.toml> (v4l2:, libcamera: planned)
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
//! ```

use std::path::{Path, PathBuf};

use serde::Deserialize;
use toml::Spanned;

use super::measure::RawProtocol;
use super::robot_cell::{robot_setup, RawGate, RawRobotHalf, RobotSetup};
use super::sections::{
    self, ButtonConfig, CameraConfig, LedConfig, RawBoardRef, RawButton, RawCamera, RawJoints,
    RawLed, RawValue, RigSet,
};
use super::{ConfigError, ConfigFile};
use crate::joints::dashboard::DASHBOARD_PORT;
use crate::monitor::{ComponentSpec, MonitorOptions};
use crate::mqtt::link::BrokerUrl;
use crate::store::calibration::read_calibration_file;
use crate::vision::Rig;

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
}

/// `[robot]` of the run config: what cellwatch needs to start the robot's calibration path.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawRunRobot {
    program: Option<RawValue>,
    dashboard_port: Option<RawValue>,
    calibration: Option<RawValue>,
    // The robot half (`config::robot_cell`).
    name: Option<String>,
    model: Option<Spanned<String>>,
    mdh: Option<Spanned<Vec<Vec<f64>>>>,
    threshold_mm: Option<Spanned<f64>>,
    threshold_deg: Option<Spanned<f64>>,
    motion_timeout_s: Option<Spanned<f64>>,
    recording_timeout_s: Option<Spanned<f64>>,
    path_end_s: Option<Spanned<f64>>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawComponent {
    name: Option<Spanned<String>>,
    board: Option<Spanned<String>>,
    threshold_mm: Option<Spanned<f64>>,
    threshold_deg: Option<Spanned<f64>>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawMqtt {
    url: Option<Spanned<String>>,
    prefix: Option<Spanned<String>>,
    commands: Option<bool>,
    command_key_file: Option<Spanned<String>>,
    username: Option<String>,
    password: Option<String>,
    password_file: Option<Spanned<String>>,
    ca_file: Option<Spanned<String>>,
    client_cert_file: Option<Spanned<String>>,
    client_key_file: Option<Spanned<String>>,
    client_id: Option<String>,
    discovery: Option<bool>,
    discovery_prefix: Option<String>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawMonitor {
    window_s: Option<Spanned<f64>>,
    persist_s: Option<Spanned<f64>>,
    missing_after_s: Option<Spanned<f64>>,
    hysteresis: Option<Spanned<f64>>,
    establish_s: Option<Spanned<f64>>,
    camera_threshold_mm: Option<Spanned<f64>>,
    camera_threshold_deg: Option<Spanned<f64>>,
    max_rig_rms_px: Option<Spanned<f64>>,
    max_view_sigma_mm: Option<Spanned<f64>>,
    min_marker_contrast: Option<Spanned<f64>>,
    state_interval_s: Option<Spanned<f64>>,
    stats_interval_s: Option<Spanned<f64>>,
}

/// A validated `[mqtt]`.
#[derive(Debug, Clone, PartialEq)]
pub struct MqttConfig {
    pub url: BrokerUrl,
    pub prefix: String,
    pub commands: bool,
    pub command_key_file: Option<PathBuf>,
    pub credentials: Option<(String, String)>,
    pub ca_file: Option<PathBuf>,
    pub client_cert: Option<(PathBuf, PathBuf)>,
    pub client_id: String,
    pub discovery_prefix: Option<String>,
}

/// One watched component and its rig.
#[derive(Debug, Clone, PartialEq)]
pub struct Component {
    pub spec: ComponentSpec,
    pub rig_index: usize,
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
        })
    }

    /// The measurement a field recalibration records, when the robot half is configured.
    pub fn recording_config(&self) -> Option<crate::config::MeasureConfig> {
        let r = self.robot.as_ref()?;
        Some(crate::config::MeasureConfig::for_recalibration(
            self.file.clone(),
            r.model.clone(),
            self.camera.clone(),
            self.rigs.clone(),
            self.world_rig,
            r.tool_rig,
            r.joints.clone(),
            r.stillness.clone(),
        ))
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
        for c in &self.components {
            s.push_str(&format!(
                "component {}: rig {}, thresholds {} mm, {} deg\n",
                c.spec.name,
                self.rigs.rigs()[c.rig_index].name,
                c.spec.threshold_mm,
                c.spec.threshold_deg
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
        s
    }
}

fn mqtt(cfg: &ConfigFile, m: &RawMqtt, device_id: &str) -> Result<MqttConfig, ConfigError> {
    let url_raw = m.url.as_ref().ok_or_else(|| {
        cfg.key_error(
            "[mqtt] url",
            "missing key: e.g. url = \"mqtt://127.0.0.1:1883\"",
        )
    })?;
    let url = BrokerUrl::parse(url_raw.get_ref())
        .map_err(|e| cfg.key_error_at("[mqtt] url", url_raw.span().start, e))?;
    let prefix = match &m.prefix {
        None => "cellwatch".to_string(),
        Some(p) => {
            let v = p.get_ref();
            if v.is_empty() || v.contains(['+', '#']) || v.starts_with('/') || v.ends_with('/') {
                return Err(cfg.key_error_at(
                    "[mqtt] prefix",
                    p.span().start,
                    format!(
                        "\"{v}\": a topic prefix without wildcards (+ #) or leading/trailing '/'"
                    ),
                ));
            }
            v.clone()
        }
    };
    let existing = |key: &str, v: &Spanned<String>| {
        let p = cfg.resolve(v.get_ref());
        if p.is_file() {
            Ok(p)
        } else {
            Err(cfg.key_error_at(
                key,
                v.span().start,
                format!("{}: no such file", p.display()),
            ))
        }
    };
    let command_key_file = m
        .command_key_file
        .as_ref()
        .map(|k| existing("[mqtt] command_key_file", k))
        .transpose()?;
    let password = match (&m.password, &m.password_file) {
        (Some(_), Some(f)) => {
            return Err(cfg.key_error_at(
                "[mqtt] password_file",
                f.span().start,
                "give password or password_file, not both",
            ))
        }
        (Some(p), None) => Some(p.clone()),
        (None, Some(f)) => {
            let path = existing("[mqtt] password_file", f)?;
            let text = crate::store::read_file::read_text(&path).map_err(|e| {
                cfg.key_error_at(
                    "[mqtt] password_file",
                    f.span().start,
                    format!("{}: {e}", path.display()),
                )
            })?;
            Some(text.trim_end_matches(['\n', '\r']).to_string())
        }
        (None, None) => None,
    };
    let credentials = match (&m.username, password) {
        (Some(u), Some(p)) => Some((u.clone(), p)),
        (Some(u), None) => Some((u.clone(), String::new())),
        (None, Some(_)) => {
            return Err(cfg.key_error("[mqtt] username", "a password needs a username"))
        }
        (None, None) => None,
    };
    let ca_file = m
        .ca_file
        .as_ref()
        .map(|f| existing("[mqtt] ca_file", f))
        .transpose()?;
    if url.tls && ca_file.is_none() {
        return Err(cfg.key_error(
            "[mqtt] ca_file",
            "mqtts:// needs the CA that signed the broker's certificate",
        ));
    }
    if !url.tls && ca_file.is_some() {
        return Err(cfg.key_error("[mqtt] url", "a ca_file is given: use mqtts:// for TLS"));
    }
    let client_cert = match (&m.client_cert_file, &m.client_key_file) {
        (Some(c), Some(k)) => Some((
            existing("[mqtt] client_cert_file", c)?,
            existing("[mqtt] client_key_file", k)?,
        )),
        (None, None) => None,
        _ => {
            return Err(cfg.key_error(
                "[mqtt] client_cert_file",
                "give client_cert_file and client_key_file together",
            ))
        }
    };
    Ok(MqttConfig {
        url,
        prefix,
        commands: m.commands.unwrap_or(false),
        command_key_file,
        credentials,
        ca_file,
        client_cert,
        client_id: m
            .client_id
            .clone()
            .unwrap_or_else(|| format!("cellwatch-{device_id}")),
        discovery_prefix: m.discovery.unwrap_or(false).then(|| {
            m.discovery_prefix
                .clone()
                .unwrap_or_else(|| crate::publish::discovery::DEFAULT_DISCOVERY_PREFIX.to_string())
        }),
    })
}

/// `[robot] program` and `dashboard_port`.
/// A calibration file the config names, read and checked.
#[derive(Debug, Clone, PartialEq)]
pub struct CalibrationFile {
    pub path: PathBuf,
    /// The identify / calibrate JSON object.
    pub result: serde_json::Value,
    /// SHA-256 of the file's bytes, hex.
    pub sha256: String,
}

fn calibration_file(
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

fn ur_program(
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

/// `[monitor]`: the monitor's options and the loop's view checks and intervals.
struct MonitorSection {
    options: MonitorOptions,
    max_rig_rms_px: f64,
    max_view_sigma_mm: f64,
    min_marker_contrast: f64,
    state_interval_s: f64,
    stats_interval_s: f64,
}

/// Default of `[monitor] max_view_sigma_mm`.
pub const DEFAULT_MAX_VIEW_SIGMA_MM: f64 = 5.0;

/// Default of `[monitor] min_marker_contrast`, grey levels: a printed marker in a lit cell
/// shows 150-200; at 20 (a light dimmed to a tenth) the demo's pallet read 2.6 mm moved.
pub const DEFAULT_MIN_MARKER_CONTRAST: f64 = 40.0;

fn monitor(cfg: &ConfigFile, raw: Option<&RawMonitor>) -> Result<MonitorSection, ConfigError> {
    let d = MonitorOptions::default();
    let Some(r) = raw else {
        return Ok(MonitorSection {
            options: d,
            max_rig_rms_px: 1.0,
            max_view_sigma_mm: DEFAULT_MAX_VIEW_SIGMA_MM,
            min_marker_contrast: DEFAULT_MIN_MARKER_CONTRAST,
            state_interval_s: 10.0,
            stats_interval_s: 10.0,
        });
    };
    let get = |v: &Option<Spanned<f64>>, key: &str, default: f64, min: f64, max: f64| match v {
        None => Ok(default),
        Some(s) => crate::limits::finite_in(*s.get_ref(), min, max).map_err(|e| {
            cfg.key_error_at(&format!("[monitor] {key}"), s.span().start, e.to_string())
        }),
    };
    let o = MonitorOptions {
        window_s: get(&r.window_s, "window_s", d.window_s, 0.05, 60.0)?,
        persist_s: get(&r.persist_s, "persist_s", d.persist_s, 0.0, 3600.0)?.max(1e-6),
        missing_after_s: get(
            &r.missing_after_s,
            "missing_after_s",
            d.missing_after_s,
            0.1,
            86_400.0,
        )?,
        hysteresis: get(&r.hysteresis, "hysteresis", d.hysteresis, 0.05, 1.0)?,
        establish_s: get(&r.establish_s, "establish_s", d.establish_s, 0.05, 3600.0)?,
        camera_threshold_mm: get(
            &r.camera_threshold_mm,
            "camera_threshold_mm",
            d.camera_threshold_mm,
            1e-3,
            1000.0,
        )?,
        camera_threshold_deg: get(
            &r.camera_threshold_deg,
            "camera_threshold_deg",
            d.camera_threshold_deg,
            1e-3,
            90.0,
        )?,
    };
    Ok(MonitorSection {
        options: o,
        max_rig_rms_px: get(&r.max_rig_rms_px, "max_rig_rms_px", 1.0, 0.01, 100.0)?,
        max_view_sigma_mm: get(
            &r.max_view_sigma_mm,
            "max_view_sigma_mm",
            DEFAULT_MAX_VIEW_SIGMA_MM,
            0.01,
            1000.0,
        )?,
        min_marker_contrast: get(
            &r.min_marker_contrast,
            "min_marker_contrast",
            DEFAULT_MIN_MARKER_CONTRAST,
            0.0,
            255.0,
        )?,
        state_interval_s: get(&r.state_interval_s, "state_interval_s", 10.0, 0.1, 86_400.0)?,
        stats_interval_s: get(&r.stats_interval_s, "stats_interval_s", 10.0, 0.1, 86_400.0)?,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// For the tests of the newer tables (`hw_robot_tests`).
    pub(super) const GOOD_FOR_OTHERS: &str = GOOD;

    /// A directory of its own for each test of `hw_robot_tests` (tests run in parallel).
    pub(super) fn dir_for_others(name: &str) -> PathBuf {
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
        std::fs::write(d.join("rigs.toml"), crate::vision::rig::rigs_to_toml(&rigs)).unwrap();
        d
    }

    const GOOD: &str = "device_id = \"cell-a\"\nstate_dir = \"state\"\nrigs = \"rigs.toml\"\n[camera]\nsource = \"sim:scenario.toml\"\n[world]\nboard = \"world\"\n[[component]]\nname = \"fixture-a\"\nboard = \"fixture-a\"\n[mqtt]\nurl = \"mqtt://127.0.0.1:1883\"\n";

    fn err(text: &str) -> String {
        RunConfig::from_toml_str(text, &dir().join("run.toml"))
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
}

#[cfg(test)]
mod hw_robot_tests {
    //! The `[robot]`, `[button]` and `[led]` keys: defaults, and an error test for each key.
    use super::*;

    fn good() -> String {
        super::tests::GOOD_FOR_OTHERS.to_string()
    }

    /// Each test's own directory: `dir_for_others` writes its rigs file, and two tests
    /// writing one file at once would read it half written.
    fn parse_in(test: &str, extra: &str) -> Result<RunConfig, ConfigError> {
        RunConfig::from_toml_str(
            &format!("{}{extra}", good()),
            &super::tests::dir_for_others(test).join("run.toml"),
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
    //! The robot half (`config::robot_cell`): defaults, and an error test for each key.
    use super::*;

    const HALF: &str = "[robot]\nmodel = \"ur3\"\n[tool]\nboard = \"tool\"\n[joints]\nsource = \"rtde:127.0.0.1\"\n";

    fn parse(test: &str, extra: &str) -> Result<RunConfig, ConfigError> {
        RunConfig::from_toml_str(
            &format!("{}{extra}", super::tests::GOOD_FOR_OTHERS),
            &super::tests::dir_for_others(test).join("run.toml"),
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
