//! The appliance's state between the frame loop and the broker: it steps the monitor with each
//! frame's view, turns monitor events into MQTT events with stable ids through the outbox,
//! keeps the retained states, answers command requests, stores the reference layout when it
//! changes, and renews everything retained after each (re)connect.
//!
//! Retained topics: `…/available` (`online`; the broker's last will and a clean stop say
//! `offline`), `…/info`, `…/state`, `…/calibration` (the calibration in force, from
//! `store::calibration`; `request/calibration` answers its history), one `…/component/<name>/state` per component (published
//! when its status changes and at least every `state_interval_s` with its latest numbers), and
//! Home Assistant discovery when enabled. Events go out at QoS 1 from the outbox: durable
//! before they are sent, removed when the broker acknowledges them, sent again after a
//! reconnect or a restart until then.
//!
//! Times: `monitor_s` is the monitor's clock (a recording's frame time, or the monotonic clock
//! of a live camera); `unix_s` is the wall clock for the `ts` fields. Both come in as values.
//!
//! Must not touch: pixels and detection (the loop hands in a [`View`]), the camera, rumqttc
//! types (the `mqtt` room).

use std::collections::{HashMap, VecDeque};
use std::path::PathBuf;

use serde::{Deserialize, Serialize};
use serde_json::{Map, Value};

use crate::geometry::Pose;
use crate::hw::led::Indication;
use crate::monitor::robot_watch::{
    RobotEvent, RobotState, RobotWatch, RobotWatchError, RobotWatchOptions,
};
use crate::monitor::{
    ComponentSpec, EventKind, Layout, Monitor, MonitorEvent, MonitorOptions, View,
};
use crate::mqtt::link::{LinkEvent, MqttLink};
use crate::protocol::recalibration::{
    Action as RecalibrationAction, Input as RecalibrationInput, OptionsError,
    Outcome as RecalibrationOutcome, RecalibrationMachine, RecalibrationOptions, SolveOutcome,
    Trigger,
};
use crate::publish::discovery::discovery_messages;
use crate::publish::requests::{parse_request, CommandAuth, Request};
use crate::publish::{
    rfc3339, CalibrationChange, ComponentStatePayload, EventPayload, InfoPayload, ResponsePayload,
    RobotStatePayload, StatePayload, Topics,
};
use crate::store::calibration::{CalibrationRecord, CalibrationStore};
use crate::store::outbox::{Outbox, OutboxError, DEFAULT_CAPACITY};
use crate::store::versioned::{VersionedError, VersionedStore};

/// How the appliance publishes; resolved from the config.
#[derive(Debug, Clone)]
pub struct ApplianceOptions {
    pub device_id: String,
    pub prefix: String,
    pub components: Vec<ComponentSpec>,
    pub monitor: MonitorOptions,
    /// Accept `…/request/<cmd>` at all.
    pub commands: bool,
    /// Home Assistant discovery prefix, when discovery is on.
    pub discovery_prefix: Option<String>,
    /// SHA-256 of the config file, hex.
    pub config_hash: String,
    /// Retained component states are renewed at least this often, s.
    pub state_interval_s: f64,
    pub state_dir: PathBuf,
    /// Watch the robot base (a joint feed is configured); it is watched while a calibration is
    /// in force.
    pub robot_watch: Option<RobotWatchOptions>,
    /// What a field recalibration does (with a robot: record, solve, gate, install).
    pub recalibration: RecalibrationOptions,
}

#[derive(Debug, thiserror::Error)]
pub enum ApplianceError {
    #[error(transparent)]
    Outbox(#[from] OutboxError),
    #[error(transparent)]
    Store(#[from] VersionedError),
    #[error(transparent)]
    Monitor(#[from] crate::monitor::MonitorError),
    #[error(transparent)]
    RobotWatch(#[from] RobotWatchError),
    #[error(transparent)]
    Recalibration(#[from] OptionsError),
}

/// A pose as stored and published: translation (mm) and unit quaternion (w, x, y, z).
#[derive(Debug, Clone, Copy, Serialize, Deserialize, PartialEq)]
pub struct StoredPose {
    pub translation_mm: [f64; 3],
    pub quaternion_wxyz: [f64; 4],
}

impl From<&Pose> for StoredPose {
    fn from(p: &Pose) -> Self {
        let q = p.rotation.quaternion();
        StoredPose {
            translation_mm: [p.translation.x, p.translation.y, p.translation.z],
            quaternion_wxyz: [q.w, q.i, q.j, q.k],
        }
    }
}

impl StoredPose {
    pub fn to_pose(self) -> Option<Pose> {
        let [w, x, y, z] = self.quaternion_wxyz;
        let t = self.translation_mm;
        let all = [w, x, y, z, t[0], t[1], t[2]];
        if all.iter().any(|v| !v.is_finite()) {
            return None;
        }
        let q = nalgebra::Quaternion::new(w, x, y, z);
        if (q.norm() - 1.0).abs() > 1e-3 {
            return None;
        }
        Some(Pose::from_parts(
            nalgebra::Vector3::from(t).into(),
            nalgebra::UnitQuaternion::from_quaternion(q),
        ))
    }
}

/// The reference layout as stored in `STATE_DIR/layout/layout-NNNNNN.json`.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct StoredLayout {
    /// Why this version was written (`established`, `rebaseline`, `reference_moved`, ...).
    pub reason: String,
    pub ts: String,
    pub camera_from_world: Option<StoredPose>,
    /// world_from_component by component name.
    pub components: std::collections::BTreeMap<String, StoredPose>,
    /// Components alarmed as moved when this version was written (restored after a restart,
    /// so a component still out of place is not alarmed twice).
    #[serde(default)]
    pub moved: Vec<String>,
}

/// What the frame loop should know after a step.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct StepReport {
    pub events: usize,
}

/// How much a log note matters: the loop logs `Info` as a normal line, `Warn` and `Error` as
/// faults (a lost connection, a refused request; lost or unreadable data).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum NoteLevel {
    Info,
    Warn,
    Error,
}

/// The appliance (see the module docs).
pub struct Appliance {
    options: ApplianceOptions,
    topics: Topics,
    monitor: Monitor,
    outbox: Outbox,
    layouts: VersionedStore,
    /// None: no broker configured; events are only logged.
    link: Option<MqttLink>,
    auth: Option<CommandAuth>,
    connected: bool,
    /// Publishes submitted but not yet reported sent: the outbox seq of each (None: untracked).
    submitted: VecDeque<Option<u64>>,
    in_flight: HashMap<u16, u64>,
    state: (&'static str, Option<String>),
    last_status: Vec<Option<&'static str>>,
    last_state_publish_s: Vec<f64>,
    reconnects: u64,
    /// The calibrations (in force, history) in `state_dir/calibration/`.
    calibrations: CalibrationStore,
    calibration: Option<CalibrationRecord>,
    /// The robot base's watch, while a calibration is in force and joints come in.
    robot: Option<RobotWatch>,
    /// Field recalibration (button, `request/recalibrate`).
    recalibration: RecalibrationMachine,
    /// How the last recalibration ended (succeeded?) and when, s on the monitor's clock.
    last_recalibration: Option<(bool, f64)>,
    /// The recalibration's actions on the robot (program, recording, solve), carried out by
    /// the loop's robot room (`app::robot_cell`), which answers with inputs.
    robot_actions: Vec<RecalibrationAction>,
    /// The solved calibration that passed the gate, until the machine says to install it.
    pending_install: Option<CalibrationRecord>,
    /// The components the running recalibration rebaselined (its report names them; with a
    /// robot the report comes minutes after the rebaseline).
    rebaselined: Vec<String>,
    /// The alarms (moved or missing components, a moved robot) the button acknowledged; a new
    /// alarm shows on the LED again.
    acknowledged: Vec<String>,
    /// Notes for the log (what was skipped on load, outbox drops...), drained by the loop.
    notes: Vec<(NoteLevel, String)>,
}

impl std::fmt::Debug for Appliance {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Appliance")
            .field("device_id", &self.options.device_id)
            .finish()
    }
}

impl Appliance {
    /// Opens the state (reference layout, outbox) in `options.state_dir` and takes the link.
    pub fn open(
        options: ApplianceOptions,
        link: Option<MqttLink>,
        auth: Option<CommandAuth>,
    ) -> Result<Appliance, ApplianceError> {
        let layouts = VersionedStore::new(&options.state_dir.join("layout"), "layout", 50);
        let loaded = layouts.load::<StoredLayout>()?;
        let mut notes: Vec<(NoteLevel, String)> = loaded
            .skipped
            .iter()
            .map(|s| {
                (
                    NoteLevel::Warn,
                    format!(
                        "reference layout {}: {}; using the previous version",
                        s.path.display(),
                        s.reason
                    ),
                )
            })
            .collect();
        let layout = loaded.current.as_ref().map(|(version, stored)| {
            notes.push((
                NoteLevel::Info,
                format!(
                    "reference layout version {version} ({}, {})",
                    stored.reason, stored.ts
                ),
            ));
            Layout {
                world_from_component: options
                    .components
                    .iter()
                    .map(|c| stored.components.get(&c.name).and_then(|p| p.to_pose()))
                    .collect(),
                camera_from_world: stored.camera_from_world.and_then(|p| p.to_pose()),
            }
        });
        let mut monitor = Monitor::new(
            options.monitor.clone(),
            options.components.clone(),
            layout.as_ref(),
        )?;
        if let Some((_, stored)) = &loaded.current {
            for (i, c) in options.components.iter().enumerate() {
                if stored.moved.contains(&c.name) {
                    monitor.restore_moved(i)?;
                }
            }
        }
        let calibrations = CalibrationStore::open(&options.state_dir);
        let loaded_calibration = calibrations.load()?;
        for s in &loaded_calibration.skipped {
            notes.push((
                NoteLevel::Warn,
                format!(
                    "calibration {}: {}; using the previous version",
                    s.path.display(),
                    s.reason
                ),
            ));
        }
        let calibration = loaded_calibration.current.map(|(_, c)| c);
        if let Some(c) = &calibration {
            notes.push((
                NoteLevel::Info,
                format!("calibration in force: {} ({}, {})", c.id, c.source, c.ts),
            ));
        }
        let robot = match (&options.robot_watch, &calibration) {
            (Some(watch), Some(c)) => match c.transforms() {
                Ok((world_from_base, flange_from_tool)) => Some(RobotWatch::new(
                    watch.clone(),
                    world_from_base,
                    flange_from_tool,
                )?),
                Err(e) => {
                    notes.push((
                        NoteLevel::Warn,
                        format!("calibration {}: {e}; the robot is not watched", c.id),
                    ));
                    None
                }
            },
            _ => None,
        };
        let outbox = Outbox::open(&options.state_dir.join("outbox"), DEFAULT_CAPACITY)?;
        let pending = outbox.len()?;
        if pending > 0 {
            notes.push((
                NoteLevel::Info,
                format!("{pending} event(s) from before are waiting in the outbox"),
            ));
        }
        let n = options.components.len();
        let recalibration = RecalibrationMachine::new(options.recalibration.clone())?;
        Ok(Appliance {
            topics: Topics::new(&options.prefix, &options.device_id),
            options,
            monitor,
            outbox,
            layouts,
            link,
            auth,
            connected: false,
            submitted: VecDeque::new(),
            in_flight: HashMap::new(),
            state: ("starting", None),
            last_status: vec![None; n],
            last_state_publish_s: vec![f64::NEG_INFINITY; n],
            reconnects: 0,
            calibrations,
            calibration,
            robot,
            recalibration,
            last_recalibration: None,
            robot_actions: Vec::new(),
            pending_install: None,
            rebaselined: Vec::new(),
            acknowledged: Vec::new(),
            notes,
        })
    }

    pub fn topics(&self) -> &Topics {
        &self.topics
    }

    pub fn monitor(&self) -> &Monitor {
        &self.monitor
    }

    pub fn is_connected(&self) -> bool {
        self.connected
    }

    pub fn reconnects(&self) -> u64 {
        self.reconnects
    }

    /// Log lines gathered since the last call.
    pub fn take_notes(&mut self) -> Vec<(NoteLevel, String)> {
        std::mem::take(&mut self.notes)
    }

    /// Events not yet acknowledged by the broker.
    pub fn outbox_len(&self) -> usize {
        self.outbox.len().unwrap_or(0)
    }

    fn publish(&mut self, topic: &str, payload: &[u8], retain: bool, seq: Option<u64>) {
        let Some(link) = self.link.as_ref().filter(|_| self.connected) else {
            return;
        };
        match link.publish(topic, payload, true, retain) {
            Ok(()) => self.submitted.push_back(seq),
            Err(e) => self
                .notes
                .push((NoteLevel::Warn, format!("{e}; {topic} is sent again later"))),
        }
    }

    fn publish_json<T: Serialize>(&mut self, topic: &str, payload: &T, retain: bool) {
        let bytes = serde_json::to_vec(payload).expect("payload types serialise");
        self.publish(topic, &bytes, retain, None);
    }

    /// The calibration in force, if any.
    pub fn calibration(&self) -> Option<&CalibrationRecord> {
        self.calibration.as_ref()
    }

    pub fn calibrations(&self) -> &CalibrationStore {
        &self.calibrations
    }

    /// Puts `record` in force: stored first (versioned), then `…/calibration` and `…/info`
    /// republished. Returns the stored version.
    pub fn install_calibration(
        &mut self,
        record: CalibrationRecord,
    ) -> Result<u64, ApplianceError> {
        let version = self.calibrations.install(&record)?;
        self.notes.push((
            NoteLevel::Info,
            format!(
                "calibration {} ({}) in force, version {version}",
                record.id, record.source
            ),
        ));
        if let Some(watch) = &self.options.robot_watch {
            match record.transforms() {
                Ok((world_from_base, flange_from_tool)) => match &mut self.robot {
                    Some(r) => r.set_calibration(world_from_base, flange_from_tool),
                    None => {
                        self.robot = Some(RobotWatch::new(
                            watch.clone(),
                            world_from_base,
                            flange_from_tool,
                        )?)
                    }
                },
                Err(e) => {
                    self.notes.push((
                        NoteLevel::Warn,
                        format!("calibration {}: {e}; the robot is not watched", record.id),
                    ));
                    self.robot = None;
                }
            }
        }
        self.calibration = Some(record);
        self.publish_calibration();
        let info = self.info();
        let topic = self.topics.info();
        self.publish_json(&topic, &info, true);
        Ok(version)
    }

    /// One still stop of the robot: base_from_flange from its joints and the tool rig's pose in
    /// the world frame as the camera saw it. Publishes `…/robot/state` and, when the base has
    /// moved (or is back), the `robot_moved` (`returned`) event. Nothing without a watch.
    pub fn on_robot_stop(
        &mut self,
        base_from_flange: &Pose,
        world_from_tool: &Pose,
        unix_s: f64,
    ) -> Result<Option<RobotEvent>, ApplianceError> {
        let Some(watch) = self.robot.as_mut() else {
            return Ok(None);
        };
        // While the robot runs its calibration path the calibration in force may be the one
        // being replaced (the base was moved on purpose): not watched.
        if self.recalibration.is_busy() {
            return Ok(None);
        }
        let event = watch.on_stop(base_from_flange, world_from_tool);
        let state = *watch.state();
        if let Some(e) = event {
            let moved = matches!(e, RobotEvent::Moved(_));
            self.notes.push((
                NoteLevel::Info,
                format!(
                    "{} robot: base {:.3} mm, {:.3} deg from its calibration",
                    if moved { "robot_moved" } else { "returned" },
                    state.distance_mm,
                    state.angle_deg
                ),
            ));
            if moved {
                self.acknowledged.retain(|a| a != "robot");
            }
            self.emit(|id| EventPayload::from_robot(id, moved, &state, unix_s))?;
        }
        self.publish_robot_state(unix_s);
        Ok(event)
    }

    /// The robot watch's state, when the robot is watched.
    pub fn robot_state(&self) -> Option<&RobotState> {
        self.robot.as_ref().map(RobotWatch::state)
    }

    fn publish_robot_state(&mut self, unix_s: f64) {
        let (Some(watch), Some(options)) = (&self.robot, &self.options.robot_watch) else {
            return;
        };
        if watch.state().stops == 0 {
            return;
        }
        let payload = RobotStatePayload::new(
            watch.state(),
            options.threshold_mm,
            options.threshold_deg,
            unix_s,
        );
        let topic = self.topics.robot_state();
        self.publish_json(&topic, &payload, true);
    }

    /// One input to field recalibration and its actions carried out: `Start` (the button's
    /// long press, `request/recalibrate`), `Cancel` (a second long press, `request/cancel`),
    /// `Tick` (time passes: its timeouts), and what the robot room saw (the program started or
    /// stopped, the robot moved, a pose was stored, the recording ended or failed). A response
    /// goes to the request topic of the input (`cancel` or `recalibrate`).
    pub fn recalibration_input(
        &mut self,
        input: RecalibrationInput,
        monitor_s: f64,
        unix_s: f64,
    ) -> Result<(), ApplianceError> {
        let command = match input {
            RecalibrationInput::Cancel(_) => "cancel",
            _ => "recalibrate",
        };
        let actions = self.recalibration.on(monitor_s, input);
        self.carry_out(actions, command, monitor_s, unix_s)
    }

    /// The solve and gate of the recorded session: a calibration that passed (put in force
    /// when the machine says so), or why it failed.
    pub fn recalibration_solved(
        &mut self,
        result: Result<CalibrationRecord, String>,
        monitor_s: f64,
        unix_s: f64,
    ) -> Result<(), ApplianceError> {
        let outcome = match result {
            // A result that comes after a cancel is not put in force by a later install.
            Ok(record) => {
                if matches!(
                    self.recalibration.phase(),
                    crate::protocol::recalibration::Phase::Solving { .. }
                ) {
                    self.pending_install = Some(record);
                }
                SolveOutcome::Passed
            }
            Err(reason) => SolveOutcome::Failed(reason),
        };
        self.recalibration_input(RecalibrationInput::Solved(outcome), monitor_s, unix_s)
    }

    /// The recalibration's robot actions since the last call, for the robot room.
    pub fn take_robot_actions(&mut self) -> Vec<RecalibrationAction> {
        std::mem::take(&mut self.robot_actions)
    }

    /// Where the recalibration stands.
    pub fn recalibration_phase(&self) -> &crate::protocol::recalibration::Phase {
        self.recalibration.phase()
    }

    /// A line for the log.
    pub fn note_info(&mut self, message: String) {
        self.notes.push((NoteLevel::Info, message));
    }

    /// A warning for the log (e.g. from the button or LED).
    pub fn note_warning(&mut self, message: String) {
        self.notes.push((NoteLevel::Warn, message));
    }

    pub fn is_recalibrating(&self) -> bool {
        self.recalibration.is_busy()
    }

    /// The alarms standing now: moved or missing components by name, and `robot` when the
    /// robot base has moved.
    pub fn alarms(&self) -> impl Iterator<Item = &str> + '_ {
        let components = (0..self.monitor.component_count())
            .filter(|i| {
                self.monitor
                    .state(*i)
                    .is_some_and(|s| s.status != crate::monitor::Status::Ok)
            })
            .filter_map(|i| self.monitor.spec(i).map(|s| s.name.as_str()));
        let robot = self
            .robot
            .as_ref()
            .filter(|r| r.state().moved)
            .map(|_| "robot");
        components.chain(robot)
    }

    /// The button's short press: the standing alarms are acknowledged (an `acknowledged`
    /// event names them); the LED shows an alarm again when a new one comes.
    pub fn acknowledge(&mut self, unix_s: f64) -> Result<(), ApplianceError> {
        let alarms: Vec<String> = self.alarms().map(str::to_string).collect();
        self.notes.push((
            NoteLevel::Info,
            format!(
                "acknowledged by the button: {}",
                if alarms.is_empty() {
                    "no alarm standing".to_string()
                } else {
                    alarms.join(", ")
                }
            ),
        ));
        self.acknowledged = alarms.clone();
        self.emit(|id| {
            let mut e = EventPayload::other(id, "acknowledged", None, unix_s);
            e.components = Some(alarms);
            e
        })
    }

    /// What the LED shows now.
    pub fn indication(&self, monitor_s: f64) -> Indication {
        /// How long the LED shows how the last recalibration ended, s.
        const RESULT_SHOWN_S: f64 = 30.0;
        if self.recalibration.is_busy() {
            return Indication::Recalibrating;
        }
        if let Some((succeeded, at_s)) = self.last_recalibration {
            if monitor_s - at_s < RESULT_SHOWN_S {
                return if succeeded {
                    Indication::RecalibrationSucceeded
                } else {
                    Indication::RecalibrationFailed
                };
            }
        }
        if self.state.0 == "fault" {
            return Indication::Fault;
        }
        // Called with every tick: no allocation.
        if self
            .alarms()
            .any(|a| !self.acknowledged.iter().any(|k| k == a))
        {
            Indication::Alarm
        } else {
            Indication::Running
        }
    }

    /// Carries out the recalibration machine's actions; `command` is the request topic a
    /// response goes to.
    fn carry_out(
        &mut self,
        actions: Vec<RecalibrationAction>,
        command: &str,
        monitor_s: f64,
        unix_s: f64,
    ) -> Result<(), ApplianceError> {
        // What the install of this batch changed (or why it failed), for the report after it.
        let mut installed: Option<Result<CalibrationChange, String>> = None;
        for action in actions {
            match action {
                RecalibrationAction::Respond {
                    request_id,
                    accepted,
                    message,
                } => {
                    let response = if accepted {
                        let mut result = Map::new();
                        result.insert("message".into(), Value::from(message));
                        ResponsePayload::ok(request_id, result)
                    } else {
                        ResponsePayload::error(request_id, message)
                    };
                    self.respond(command, &response);
                }
                RecalibrationAction::SetState(state) => self.set_state(state, None, unix_s),
                RecalibrationAction::Rebaseline => {
                    self.rebaselined.clear();
                    let outcome = self.monitor.rebaseline(None)?;
                    if !outcome.events.is_empty() {
                        self.store_layout("recalibration", unix_s)?;
                    }
                    for e in outcome.events.iter() {
                        self.monitor_event(e, unix_s)?;
                        if let Some(spec) = e.component.and_then(|i| self.monitor.spec(i)) {
                            self.rebaselined.push(spec.name.clone());
                        }
                    }
                    for i in 0..self.monitor.component_count() {
                        self.publish_component_state(i, unix_s, monitor_s);
                    }
                }
                RecalibrationAction::Install => {
                    let outcome = match self.pending_install.take() {
                        None => Err("no solved calibration to install".to_string()),
                        Some(record) => {
                            let previous = self.calibration.clone();
                            match self.install_calibration(record) {
                                Ok(_) => Ok(self.change_against(previous.as_ref())),
                                Err(e) => Err(format!(
                                    "the new calibration could not be stored ({e}); the old \
                                     one stays in force"
                                )),
                            }
                        }
                    };
                    installed = Some(outcome);
                }
                RecalibrationAction::Report(outcome) => {
                    let installed = installed.take();
                    let (succeeded, kind, reason, change) = match (outcome, installed) {
                        (RecalibrationOutcome::Recalibrated { .. }, Some(Err(reason))) => {
                            (false, "recalibration_failed", Some(reason), None)
                        }
                        (RecalibrationOutcome::Recalibrated { .. }, Some(Ok(change))) => {
                            (true, "recalibrated", None, Some(change))
                        }
                        (RecalibrationOutcome::Recalibrated { .. }, None) => {
                            (true, "recalibrated", None, None)
                        }
                        (RecalibrationOutcome::Failed(reason), _) => {
                            (false, "recalibration_failed", Some(reason), None)
                        }
                    };
                    self.last_recalibration = Some((succeeded, monitor_s));
                    self.acknowledged.clear();
                    self.notes.push((
                        if succeeded {
                            NoteLevel::Info
                        } else {
                            NoteLevel::Warn
                        },
                        match (&reason, &change) {
                            (Some(r), _) => format!("{kind}: {r}"),
                            (None, Some(c)) => format!(
                                "{kind}: calibration {} in force (base moved {:.3} mm, {:.4} deg; \
                                 tool {:.3} mm against {}); rebaselined {}",
                                c.id,
                                c.base_change_mm.unwrap_or(0.0),
                                c.base_change_deg.unwrap_or(0.0),
                                c.tool_change_mm.unwrap_or(0.0),
                                c.previous_id.as_deref().unwrap_or("no calibration before"),
                                self.rebaselined.join(", ")
                            ),
                            (None, None) => {
                                format!("{kind}: rebaselined {}", self.rebaselined.join(", "))
                            }
                        },
                    ));
                    let components = std::mem::take(&mut self.rebaselined);
                    self.emit(|id| {
                        let mut e = EventPayload::other(id, kind, None, unix_s);
                        e.reason = reason;
                        e.components = Some(components);
                        e.calibration = change;
                        e
                    })?;
                }
                // The program, the recording and the solve are the robot room's.
                robot @ (RecalibrationAction::StartProgram(_)
                | RecalibrationAction::StopProgram
                | RecalibrationAction::BeginRecording
                | RecalibrationAction::EndRecording
                | RecalibrationAction::Solve) => self.robot_actions.push(robot),
            }
        }
        Ok(())
    }

    /// The calibration in force against `previous`: how far base and tool moved.
    fn change_against(&self, previous: Option<&CalibrationRecord>) -> CalibrationChange {
        let now = self.calibration.as_ref();
        let transforms = |c: Option<&CalibrationRecord>| c.and_then(|c| c.transforms().ok());
        let (new, old) = (transforms(now), transforms(previous));
        let delta = |pick: fn(&(Pose, Pose)) -> &Pose| match (&new, &old) {
            (Some(n), Some(o)) => {
                let (n, o) = (pick(n), pick(o));
                let r = (n.translation.vector - o.translation.vector).norm();
                let a = o.rotation.angle_to(&n.rotation).to_degrees();
                (Some(r), Some(a))
            }
            _ => (None, None),
        };
        let (base_change_mm, base_change_deg) = delta(|p| &p.0);
        let (tool_change_mm, tool_change_deg) = delta(|p| &p.1);
        CalibrationChange {
            id: now.map_or(String::new(), |c| c.id.clone()),
            previous_id: previous.map(|c| c.id.clone()),
            base_change_mm,
            base_change_deg,
            tool_change_mm,
            tool_change_deg,
            held_out_rms_mm: now
                .and_then(|c| c.result.get("held_out"))
                .and_then(|h| h.get("rms_mm"))
                .and_then(Value::as_f64),
        }
    }

    /// `…/calibration` (retained): the calibration in force, or nothing without one.
    fn publish_calibration(&mut self) {
        if let Some(payload) = self.calibration.as_ref().map(CalibrationRecord::payload) {
            let topic = self.topics.calibration();
            self.publish_json(&topic, &payload, true);
        }
    }

    /// Publishes `…/stats` (QoS 0, not retained).
    pub fn publish_stats(&mut self, payload: &crate::publish::StatsPayload) {
        let Some(link) = self.link.as_ref().filter(|_| self.connected) else {
            return;
        };
        let bytes = serde_json::to_vec(payload).expect("payload types serialise");
        // QoS 0: not tracked; a full queue drops it, which is what QoS 0 means.
        if link
            .publish(&self.topics.stats(), &bytes, false, false)
            .is_ok()
        {
            self.submitted.push_back(None);
        }
    }

    /// Sets the appliance state (`running`, `fault` with a reason, ...) and publishes it.
    pub fn set_state(&mut self, state: &'static str, fault: Option<String>, unix_s: f64) {
        if self.state.0 == state && self.state.1 == fault {
            return;
        }
        self.state = (state, fault);
        self.publish_state(unix_s);
    }

    pub fn state(&self) -> (&'static str, Option<&str>) {
        (self.state.0, self.state.1.as_deref())
    }

    fn publish_state(&mut self, unix_s: f64) {
        let payload = StatePayload {
            state: self.state.0,
            fault: self.state.1.clone(),
            ts: rfc3339(unix_s),
        };
        let topic = self.topics.state();
        self.publish_json(&topic, &payload, true);
    }

    fn publish_component_state(&mut self, index: usize, unix_s: f64, monitor_s: f64) {
        let (Some(state), Some(spec)) =
            (self.monitor.state(index), self.monitor.spec(index).cloned())
        else {
            return;
        };
        let payload =
            ComponentStatePayload::new(&state, spec.threshold_mm, spec.threshold_deg, unix_s);
        let topic = self.topics.component_state(&spec.name);
        self.publish_json(&topic, &payload, true);
        self.last_status[index] = Some(state.status.as_str());
        self.last_state_publish_s[index] = monitor_s;
    }

    fn info(&self) -> InfoPayload {
        InfoPayload {
            version: env!("CARGO_PKG_VERSION"),
            device_id: self.options.device_id.clone(),
            config_hash: self.options.config_hash.clone(),
            calibration_id: self.calibration.as_ref().map(|c| c.id.clone()),
            calibration_ts: self.calibration.as_ref().map(|c| c.ts.clone()),
            components: self
                .options
                .components
                .iter()
                .map(|c| c.name.clone())
                .collect(),
        }
    }

    /// Everything retained, again (after a connect and on `resync`), then the outbox.
    fn republish_all(&mut self, unix_s: f64, monitor_s: f64) {
        let available = self.topics.available();
        self.publish(&available, b"online", true, None);
        let info = self.info();
        let topic = self.topics.info();
        self.publish_json(&topic, &info, true);
        self.publish_state(unix_s);
        self.publish_calibration();
        self.publish_robot_state(unix_s);
        for i in 0..self.monitor.component_count() {
            self.publish_component_state(i, unix_s, monitor_s);
        }
        if let Some(prefix) = self.options.discovery_prefix.clone() {
            let names: Vec<String> = self
                .options
                .components
                .iter()
                .map(|c| c.name.clone())
                .collect();
            for m in discovery_messages(&prefix, &self.topics, &self.options.device_id, &names) {
                self.publish(&m.topic, m.payload.as_bytes(), true, None);
            }
        }
        self.resend_outbox();
    }

    fn resend_outbox(&mut self) {
        match self.outbox.pending() {
            Ok(pending) => {
                for q in pending {
                    self.publish(&q.topic, &q.payload, false, Some(q.seq));
                }
            }
            Err(e) => self.notes.push((NoteLevel::Error, format!("{e}"))),
        }
    }

    /// Queues an event: durable in the outbox first, then sent.
    fn emit(
        &mut self,
        payload_for: impl FnOnce(String) -> EventPayload,
    ) -> Result<(), ApplianceError> {
        let seq = self.outbox.next_seq()?;
        let payload = payload_for(format!("{}-{seq}", self.options.device_id));
        let bytes = serde_json::to_vec(&payload).expect("payload types serialise");
        let topic = self.topics.events();
        self.outbox.push(seq, &topic, &bytes)?;
        let dropped = self.outbox.dropped();
        if dropped > 0 {
            self.notes.push((
                NoteLevel::Error,
                format!("the outbox was full: {dropped} oldest event(s) dropped"),
            ));
        }
        self.publish(&topic, &bytes, false, Some(seq));
        Ok(())
    }

    fn monitor_event(&mut self, e: &MonitorEvent, unix_s: f64) -> Result<(), ApplianceError> {
        let name = e
            .component
            .and_then(|i| self.monitor.spec(i))
            .map(|s| s.name.clone());
        let line = match &name {
            Some(n) => format!(
                "{} {n}: {:.3} mm, {:.3} deg",
                e.kind.as_str(),
                e.distance_mm,
                e.angle_deg
            ),
            None => format!(
                "{}: {:.3} mm, {:.3} deg",
                e.kind.as_str(),
                e.distance_mm,
                e.angle_deg
            ),
        };
        self.notes.push((NoteLevel::Info, line));
        // A new alarm shows on the LED again, acknowledged before or not.
        if matches!(e.kind, EventKind::Moved | EventKind::Missing) {
            if let Some(n) = &name {
                self.acknowledged.retain(|a| a != n);
            }
        }
        let event = *e;
        self.emit(|id| EventPayload::from_monitor(id, &event, name.as_deref(), unix_s))
    }

    fn store_layout(&mut self, reason: &str, unix_s: f64) -> Result<(), ApplianceError> {
        let layout = self.monitor.layout();
        let stored = StoredLayout {
            reason: reason.to_string(),
            ts: rfc3339(unix_s),
            camera_from_world: layout.camera_from_world.as_ref().map(StoredPose::from),
            components: self
                .options
                .components
                .iter()
                .zip(&layout.world_from_component)
                .filter_map(|(c, p)| p.as_ref().map(|p| (c.name.clone(), StoredPose::from(p))))
                .collect(),
            moved: (0..self.monitor.component_count())
                .filter(|i| self.monitor.is_moved(*i))
                .filter_map(|i| self.monitor.spec(i).map(|s| s.name.clone()))
                .collect(),
        };
        let version = self.layouts.store(&stored)?;
        self.notes.push((
            NoteLevel::Info,
            format!("reference layout version {version} stored ({reason})"),
        ));
        Ok(())
    }

    /// One processed frame.
    pub fn on_frame(
        &mut self,
        monitor_s: f64,
        unix_s: f64,
        view: &View,
    ) -> Result<StepReport, ApplianceError> {
        let camera_ref_before = self.monitor.has_camera_reference();
        let events = self.monitor.step(monitor_s, view);
        let mut report = StepReport::default();
        // The layout is stored before the events go out: whoever saw `reference_established`
        // or `moved` finds it in the store, also after a kill right after the event.
        let mut layout_reason: Option<&'static str> = None;
        for e in events.iter() {
            let reason = match e.kind {
                EventKind::ReferenceEstablished => Some("established"),
                EventKind::ReferenceMoved => Some("reference_moved"),
                EventKind::CameraMoved => Some("camera_moved"),
                EventKind::Moved => Some("moved"),
                EventKind::Returned => Some("returned"),
                _ => None,
            };
            layout_reason = layout_reason.or(reason);
        }
        if !camera_ref_before && self.monitor.has_camera_reference() && layout_reason.is_none() {
            layout_reason = Some("established");
        }
        if let Some(reason) = layout_reason {
            self.store_layout(reason, unix_s)?;
        }
        for e in events.iter() {
            report.events += 1;
            self.monitor_event(e, unix_s)?;
        }
        for i in 0..self.monitor.component_count() {
            let status = self.monitor.state(i).map(|s| s.status.as_str());
            if status != self.last_status[i]
                || monitor_s - self.last_state_publish_s[i] >= self.options.state_interval_s
            {
                self.publish_component_state(i, unix_s, monitor_s);
            }
        }
        Ok(report)
    }

    /// Handles what the link reported; call it with every event `poll` returns.
    pub fn on_link_event(
        &mut self,
        event: LinkEvent,
        monitor_s: f64,
        unix_s: f64,
    ) -> Result<(), ApplianceError> {
        match event {
            LinkEvent::Connected => {
                if self.connected {
                    return Ok(());
                }
                self.connected = true;
                self.submitted.clear();
                self.in_flight.clear();
                if self.options.commands {
                    if let Err(e) = self
                        .link
                        .as_ref()
                        .map_or(Ok(()), |l| l.subscribe(&self.topics.requests()))
                    {
                        self.notes.push((NoteLevel::Warn, format!("{e}")));
                    }
                }
                let url = self
                    .link
                    .as_ref()
                    .map_or(String::new(), |l| l.url().to_string());
                self.notes
                    .push((NoteLevel::Info, format!("connected to {url}")));
                self.republish_all(unix_s, monitor_s);
            }
            LinkEvent::Disconnected { reason } => {
                if self.connected {
                    self.reconnects += 1;
                    self.notes.push((
                        NoteLevel::Warn,
                        format!("MQTT connection lost: {reason}; reconnecting"),
                    ));
                } else {
                    self.notes
                        .push((NoteLevel::Warn, format!("MQTT: {reason}; retrying")));
                }
                self.connected = false;
                self.submitted.clear();
                self.in_flight.clear();
            }
            LinkEvent::Sent { packet_id } => {
                if let Some(Some(seq)) = self.submitted.pop_front() {
                    self.in_flight.insert(packet_id, seq);
                }
            }
            LinkEvent::Acked { packet_id } => {
                if let Some(seq) = self.in_flight.remove(&packet_id) {
                    self.outbox.ack(seq)?;
                }
            }
            LinkEvent::Message {
                topic,
                payload,
                retained,
            } => {
                self.on_request(&topic, &payload, retained, monitor_s, unix_s)?;
            }
        }
        Ok(())
    }

    fn respond(&mut self, command: &str, response: &ResponsePayload) {
        let topic = self.topics.response(command);
        self.publish_json(&topic, response, false);
    }

    fn on_request(
        &mut self,
        topic: &str,
        payload: &[u8],
        retained: bool,
        monitor_s: f64,
        unix_s: f64,
    ) -> Result<(), ApplianceError> {
        let Some(command) = self.topics.command_of(topic).map(str::to_string) else {
            return Ok(());
        };
        // A retained request would act again at every connect: never act on one.
        if retained {
            self.notes.push((
                NoteLevel::Warn,
                format!("ignored a retained request on {topic}"),
            ));
            return Ok(());
        }
        if !self.options.commands {
            self.respond(
                &command,
                &ResponsePayload::error(
                    None,
                    "commands are disabled on this box ([mqtt] commands = false)",
                ),
            );
            return Ok(());
        }
        let parsed = match parse_request(&command, payload, self.auth.as_mut(), unix_s) {
            Ok(p) => p,
            Err((id, e)) => {
                self.notes
                    .push((NoteLevel::Warn, format!("refused request on {topic}: {e}")));
                self.respond(&command, &ResponsePayload::error(id, e.to_string()));
                return Ok(());
            }
        };
        let id = parsed.request_id.clone();
        let mut result = Map::new();
        match parsed.request {
            Request::Rebaseline { component } => {
                let which = match &component {
                    None => None,
                    Some(name) => {
                        match self.options.components.iter().position(|c| c.name == *name) {
                            Some(i) => Some(i),
                            None => {
                                let known: Vec<&str> = self
                                    .options
                                    .components
                                    .iter()
                                    .map(|c| c.name.as_str())
                                    .collect();
                                self.respond(
                                    &command,
                                    &ResponsePayload::error(
                                        id,
                                        format!(
                                            "no component '{name}' (known: {})",
                                            known.join(", ")
                                        ),
                                    ),
                                );
                                return Ok(());
                            }
                        }
                    }
                };
                let outcome = self.monitor.rebaseline(which)?;
                if outcome.events.is_empty() {
                    self.respond(
                        &command,
                        &ResponsePayload::error(
                            id,
                            "no component is in view now: nothing was rebaselined",
                        ),
                    );
                    return Ok(());
                }
                self.store_layout("rebaseline", unix_s)?;
                let mut done = Vec::new();
                for e in outcome.events.iter() {
                    self.monitor_event(e, unix_s)?;
                    if let Some(name) = e.component.and_then(|i| self.monitor.spec(i)) {
                        done.push(Value::from(name.name.clone()));
                    }
                }
                let skipped: Vec<Value> = outcome
                    .not_visible
                    .iter()
                    .filter_map(|i| self.monitor.spec(*i).map(|s| Value::from(s.name.clone())))
                    .collect();
                for i in 0..self.monitor.component_count() {
                    self.publish_component_state(i, unix_s, monitor_s);
                }
                result.insert("rebaselined".into(), Value::Array(done));
                result.insert("not_visible".into(), Value::Array(skipped));
            }
            Request::Resync => {
                self.republish_all(unix_s, monitor_s);
            }
            Request::Status => {
                result.insert("state".into(), Value::from(self.state.0));
                result.insert(
                    "fault".into(),
                    self.state.1.clone().map_or(Value::Null, Value::from),
                );
                let mut comps = Map::new();
                for i in 0..self.monitor.component_count() {
                    if let (Some(s), Some(spec)) = (self.monitor.state(i), self.monitor.spec(i)) {
                        let p = ComponentStatePayload::new(
                            &s,
                            spec.threshold_mm,
                            spec.threshold_deg,
                            unix_s,
                        );
                        comps.insert(
                            spec.name.clone(),
                            serde_json::to_value(p).expect("serialises"),
                        );
                    }
                }
                result.insert("components".into(), Value::Object(comps));
                result.insert("outbox".into(), Value::from(self.outbox_len()));
                result.insert("reconnects".into(), Value::from(self.reconnects));
            }
            Request::Calibration => {
                let history = self.calibrations.history()?;
                // The newest version that reads is the one in force (`store::calibration`).
                let newest = history.last().map(|h| h.0);
                let list: Vec<Value> = history
                    .iter()
                    .map(|(version, c)| {
                        serde_json::json!({
                            "version": version,
                            "id": c.id,
                            "ts": c.ts,
                            "source": c.source,
                            "in_force": Some(*version) == newest,
                        })
                    })
                    .collect();
                result.insert(
                    "in_force".into(),
                    self.calibration
                        .as_ref()
                        .map_or(Value::Null, |c| Value::from(c.id.clone())),
                );
                result.insert("history".into(), Value::from(list));
            }
            Request::Recalibrate => {
                let trigger = Trigger::Request { request_id: id };
                return self.recalibration_input(
                    RecalibrationInput::Start(trigger),
                    monitor_s,
                    unix_s,
                );
            }
            Request::Cancel => {
                let trigger = Trigger::Request { request_id: id };
                return self.recalibration_input(
                    RecalibrationInput::Cancel(trigger),
                    monitor_s,
                    unix_s,
                );
            }
        }
        self.respond(&command, &ResponsePayload::ok(id, result));
        Ok(())
    }

    /// A clean stop: `offline` (retained), then the link is closed.
    pub fn shutdown(mut self) {
        let available = self.topics.available();
        if let Some(link) = self.link.take() {
            if self.connected {
                let _ = link.publish(&available, b"offline", true, true);
            }
            link.stop(std::time::Duration::from_secs(2));
        }
    }

    /// Waits (at most `timeout`) until the outbox is empty and everything submitted has been
    /// acknowledged, processing link events meanwhile (for `--exit-at-end`).
    pub fn flush(
        &mut self,
        timeout: std::time::Duration,
        monitor_s: f64,
        unix_s: f64,
    ) -> Result<bool, ApplianceError> {
        let deadline = std::time::Instant::now() + timeout;
        while std::time::Instant::now() < deadline {
            if self.connected && self.outbox.is_empty()? && self.submitted.is_empty() {
                return Ok(true);
            }
            if self.link.is_none() {
                return Ok(true);
            }
            if let Some(ev) = self
                .link
                .as_ref()
                .and_then(|l| l.poll(std::time::Duration::from_millis(50)))
            {
                self.on_link_event(ev, monitor_s, unix_s)?;
            }
        }
        Ok(false)
    }

    /// Polls the link for up to `timeout` and handles what arrived.
    pub fn service_link(
        &mut self,
        timeout: std::time::Duration,
        monitor_s: f64,
        unix_s: f64,
    ) -> Result<(), ApplianceError> {
        let mut wait = timeout;
        while let Some(ev) = self.link.as_ref().and_then(|l| l.poll(wait)) {
            self.on_link_event(ev, monitor_s, unix_s)?;
            wait = std::time::Duration::ZERO;
        }
        Ok(())
    }
}
