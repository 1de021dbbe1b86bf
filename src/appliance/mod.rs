//! The appliance core: every decision of `cellwatch run` between the frame loop, the broker
//! and the box's state directory, as a pure machine. It takes values (a frame's view, what the
//! MQTT link reported, a request, the button, a solve's result, what the shell could or could
//! not store, and `now`) and returns [`Effect`]s (publish, subscribe, store an event, a layout
//! or a calibration, remove an acknowledged event, a robot action, a log line) that the shell,
//! `app::appliance`, carries out in order. No clock is read, no file and no socket touched
//! here (`tests/it/layers.rs` holds the line), so every decision has a unit test without a
//! broker (`tests.rs`).
//!
//! What it decides (the contracts are in docs/interfaces.md):
//! - the monitor's events become MQTT events with ids unique across the box's life, queued
//!   durably (the shell's outbox) before they are sent, and kept in memory until the broker
//!   acknowledges them, so a broker outage, a restart or a full disk loses none;
//! - the retained topics (`available`, `info`, `state`, `calibration`, each component's and the
//!   robot's state, Home Assistant discovery) after each (re)connect, on change, and renewed at
//!   least every `state_interval_s`;
//! - the answers to `…/request/<cmd>` (`requests.rs`);
//! - field recalibration: the recalibration machine's actions carried out, the install of a
//!   calibration that passed, the report (`recalibration.rs`);
//! - the robot base's watch and the button's acknowledgement (`events.rs`), the link's
//!   bookkeeping (`link.rs`).
//!
//! Times: `Now::monitor_s` is the monitor's clock (a recording's frame time, or the monotonic
//! clock of a live camera); `Now::unix_s` is the wall clock for the `ts` fields.
//!
//! Must not touch: pixels and detection (the loop hands in a [`View`]), files, sockets, rumqttc
//! types, the clocks.

mod effects;
mod events;
mod layout;
mod link;
mod recalibration;
mod requests;
#[cfg(test)]
mod tests;

use std::collections::VecDeque;

pub use effects::{Effect, LogLevel, Publish, Qos, StoreKind};
pub use events::{Indication, StepReport};
pub use layout::{StoredLayout, StoredPose};
pub use link::LinkEvent;

use serde::Serialize;

use crate::calibrate::record::CalibrationRecord;
use crate::monitor::robot_watch::{RobotWatch, RobotWatchError, RobotWatchOptions};
use crate::monitor::{ComponentSpec, Monitor, MonitorOptions};
use crate::protocol::recalibration::{OptionsError, RecalibrationMachine, RecalibrationOptions};
use crate::publish::requests::{CommandAuth, SeenRequest};
use crate::publish::{rfc3339, InfoPayload, StatePayload, Topics};

/// Default bound on the events kept until the broker acknowledges them (an event is a few
/// hundred bytes: a few MB at most). Beyond it the oldest are dropped, and that is logged.
pub const DEFAULT_OUTBOX_CAPACITY: usize = 10_000;

/// A component in view this long without a reference is said to be not steady enough for
/// its thresholds (WARN, its state's `note`), s on the monitor's clock.
pub const NOT_ESTABLISHED_AFTER_S: f64 = 30.0;

/// A write of the state directory that failed is tried again this often, s (on the
/// monitor's clock): a full disk that gets space again ends the fault by itself.
pub const STORE_RETRY_S: f64 = 10.0;

/// What a failed write left only in memory.
#[derive(Debug, Clone, Default)]
struct Unstored {
    /// The reason of the layout version that could not be written.
    layout: Option<String>,
    /// Events not in the outbox (they are still sent from memory).
    events: Vec<u64>,
    seen_requests: bool,
    tried_s: f64,
}

impl Unstored {
    fn is_empty(&self) -> bool {
        self.layout.is_none() && self.events.is_empty() && !self.seen_requests
    }
}

/// The two clocks of one input, s.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Now {
    /// The monitor's clock: a recording's frame time, or the monotonic clock of a camera.
    pub monitor_s: f64,
    /// The wall clock (Unix time) for the `ts` fields.
    pub unix_s: f64,
}

/// How the appliance publishes; resolved from the run config.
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
    /// Watch the robot base (a joint feed is configured); it is watched while a calibration is
    /// in force.
    pub robot_watch: Option<RobotWatchOptions>,
    /// What a field recalibration does (with a robot: record, solve, gate, install).
    pub recalibration: RecalibrationOptions,
    /// Events kept until acknowledged, at most.
    pub outbox_capacity: usize,
    /// The MQTT client id, named when the broker keeps closing the connection (another
    /// client with the same id).
    pub client_id: String,
}

impl ApplianceOptions {
    /// The options of a box with these components and every default: commands off, no
    /// discovery, no robot, state renewed every 60 s, client id `cellwatch-<device_id>`.
    pub fn new(device_id: &str, prefix: &str, components: Vec<ComponentSpec>) -> Self {
        ApplianceOptions {
            device_id: device_id.to_string(),
            prefix: prefix.to_string(),
            components,
            monitor: MonitorOptions::default(),
            commands: false,
            discovery_prefix: None,
            config_hash: "0".repeat(64),
            state_interval_s: 60.0,
            robot_watch: None,
            recalibration: RecalibrationOptions::default(),
            outbox_capacity: DEFAULT_OUTBOX_CAPACITY,
            client_id: format!("cellwatch-{device_id}"),
        }
    }
}

/// One event kept until the broker acknowledges it.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct PendingEvent {
    pub seq: u64,
    pub topic: String,
    pub payload: Vec<u8>,
}

/// One stored calibration, as `request/calibration` lists it.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct CalibrationSummary {
    pub version: u64,
    pub id: String,
    pub ts: String,
    pub source: String,
    /// SHA-256 of the file it was taken from, for a calibration from a file.
    pub file_sha256: Option<String>,
}

impl CalibrationSummary {
    pub fn of(version: u64, record: &CalibrationRecord) -> Self {
        CalibrationSummary {
            version,
            id: record.id.clone(),
            ts: record.ts.clone(),
            source: record.source.clone(),
            file_sha256: record.file_sha256.clone(),
        }
    }
}

/// What the shell read from the state directory at start.
#[derive(Debug, Clone, Default)]
pub struct Restored {
    /// The newest good reference layout and its version.
    pub layout: Option<(u64, StoredLayout)>,
    /// Versions of the layout that did not read, and why (skipped for the one before).
    pub skipped_layouts: Vec<String>,
    /// The calibration in force (the newest good version).
    pub calibration: Option<CalibrationRecord>,
    /// Every stored calibration, oldest first.
    pub calibration_history: Vec<CalibrationSummary>,
    pub skipped_calibrations: Vec<String>,
    /// Events of an earlier run not yet acknowledged, oldest first.
    pub pending_events: Vec<PendingEvent>,
    /// Files of the outbox that were not queued events, moved aside, and why.
    pub quarantined_events: Vec<String>,
    /// The last event number ever issued (the outbox keeps it), so ids keep growing.
    pub last_event_seq: u64,
    /// The outbox's epoch (8 hex digits), in every event id, and a line for the log when it is
    /// new (a lost counter is a WARN).
    pub event_epoch: String,
    pub epoch_note: Option<(LogLevel, String)>,
    /// The signed requests seen before the restart (`state_dir/requests-seen.json`), so a
    /// replay is refused across it.
    pub seen_requests: Vec<SeenRequest>,
    /// The kept list could not be read: why, and when (Unix s).
    pub seen_requests_lost: Option<(String, f64)>,
}

#[derive(Debug, thiserror::Error)]
pub enum CoreError {
    #[error(transparent)]
    Monitor(#[from] crate::monitor::MonitorError),
    #[error(transparent)]
    RobotWatch(#[from] RobotWatchError),
    #[error(transparent)]
    Recalibration(#[from] OptionsError),
}

/// The appliance core (see the module docs).
pub struct ApplianceCore {
    options: ApplianceOptions,
    topics: Topics,
    monitor: Monitor,
    auth: Option<CommandAuth>,
    /// The time of the latest input: what the shell's answers to effects are stamped with.
    now: Now,
    effects: Vec<Effect>,
    /// The link: connected, and the publishes submitted but not yet reported sent (the outbox
    /// seq of each; `None`: untracked), then those sent by packet id until acknowledged.
    connected: bool,
    submitted: VecDeque<Option<u64>>,
    in_flight: Vec<(u16, u64)>,
    reconnects: u64,
    /// Connections the broker closed right after accepting them (`link.rs`).
    link_watch: link::LinkWatch,
    /// How many requests may come, the topics just cleared, the last rebaseline's answer
    /// (`requests.rs`).
    request_guard: requests::RequestGuard,
    /// Events not yet acknowledged, oldest first, and the last number issued.
    pending: VecDeque<PendingEvent>,
    last_seq: u64,
    /// The outbox's epoch: ids are `<device_id>-<epoch>-<seq>`.
    event_epoch: String,
    /// What `…/state` says: the first frame makes it `running`; a source fault, a store fault
    /// and a recalibration change it (`state_payload`).
    running: bool,
    source_fault: Option<String>,
    store_fault: Option<(StoreKind, String)>,
    /// What could not be written, tried again every [`STORE_RETRY_S`] until it is.
    unstored: Unstored,
    /// The reason of the last layout version asked for (a retry writes it under it).
    last_layout_reason: String,
    calibrating: bool,
    /// The state last published, so it is published on change only.
    published_state: Option<(&'static str, Option<String>)>,
    last_status: Vec<Option<&'static str>>,
    last_state_publish_s: Vec<f64>,
    /// Per component: since when it has been in view without a reference (monitor s), and
    /// what its state says once that has lasted [`NOT_ESTABLISHED_AFTER_S`] (`events.rs`).
    unestablished_since_s: Vec<Option<f64>>,
    not_established: Vec<Option<String>>,
    /// Per component: since when its thresholds have been below the smallest move its views
    /// can tell, what its state says once that has lasted [`NOT_ESTABLISHED_AFTER_S`], and
    /// whether the WARN was said (once per start) (`events.rs`).
    undetectable_since_s: Vec<Option<f64>>,
    undetectable: Vec<Option<String>>,
    undetectable_warned: Vec<bool>,
    calibration: Option<CalibrationRecord>,
    calibration_history: Vec<CalibrationSummary>,
    /// The robot base's watch, while a calibration is in force and joints come in.
    robot: Option<RobotWatch>,
    recalibration: RecalibrationMachine,
    /// How the last recalibration ended (succeeded?) and when, s on the monitor's clock.
    last_recalibration: Option<(bool, f64)>,
    /// The solved calibration that passed the gate, until the machine says to install it.
    pending_install: Option<CalibrationRecord>,
    /// An install being stored, and the report that waits for its outcome.
    storing: Option<recalibration::Storing>,
    /// The components the running recalibration rebaselined (its report names them).
    rebaselined: Vec<String>,
    /// The alarms the button acknowledged; a new alarm shows on the LED again.
    acknowledged: Vec<String>,
}

impl std::fmt::Debug for ApplianceCore {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("ApplianceCore")
            .field("device_id", &self.options.device_id)
            .finish()
    }
}

impl ApplianceCore {
    /// The core of a box whose state directory held `restored`; `auth` checks signed requests.
    pub fn new(
        options: ApplianceOptions,
        auth: Option<CommandAuth>,
        restored: Restored,
    ) -> Result<ApplianceCore, CoreError> {
        let mut effects = Vec::new();
        let mut log = |level, line: String| effects.push(Effect::Log(level, line));
        if let Some((level, note)) = &restored.epoch_note {
            log(*level, format!("outbox: {note}"));
        }
        for q in &restored.quarantined_events {
            log(LogLevel::Warn, format!("outbox: {q}"));
        }
        for s in &restored.skipped_layouts {
            log(
                LogLevel::Warn,
                format!("reference layout {s}; using the previous version"),
            );
        }
        let layout = restored.layout.as_ref().map(|(version, stored)| {
            log(
                LogLevel::Info,
                format!(
                    "reference layout version {version} ({}, {})",
                    stored.reason, stored.ts
                ),
            );
            stored.to_layout(&options.components)
        });
        let mut monitor = Monitor::new(
            options.monitor.clone(),
            options.components.clone(),
            layout.as_ref(),
        )?;
        if let Some((_, stored)) = &restored.layout {
            for (i, c) in options.components.iter().enumerate() {
                if stored.moved.contains(&c.name) {
                    monitor.restore_moved(i)?;
                }
            }
        }
        for s in &restored.skipped_calibrations {
            log(
                LogLevel::Warn,
                format!("calibration {s}; using the previous version"),
            );
        }
        if let Some(c) = &restored.calibration {
            log(
                LogLevel::Info,
                format!("calibration in force: {} ({}, {})", c.id, c.source, c.ts),
            );
        }
        if !restored.pending_events.is_empty() {
            log(
                LogLevel::Info,
                format!(
                    "{} event(s) from before are waiting in the outbox",
                    restored.pending_events.len()
                ),
            );
        }
        let mut auth = auth;
        if let Some(auth) = auth.as_mut() {
            auth.bind(&options.prefix, &options.device_id);
            auth.restore_seen(&restored.seen_requests);
            if let Some((why, at_unix_s)) = &restored.seen_requests_lost {
                log(
                    LogLevel::Warn,
                    format!(
                        "{why}; signed requests from before this start are refused for {} s",
                        crate::publish::requests::SEEN_REQUEST_MEMORY_S
                    ),
                );
                auth.seen_list_lost(*at_unix_s);
            }
        }
        let n = options.components.len();
        let recalibration = RecalibrationMachine::new(options.recalibration.clone())?;
        let last_seq = restored
            .pending_events
            .iter()
            .map(|e| e.seq)
            .fold(restored.last_event_seq, u64::max);
        let mut core = ApplianceCore {
            topics: Topics::new(&options.prefix, &options.device_id),
            monitor,
            auth,
            now: Now::default(),
            effects,
            connected: false,
            submitted: VecDeque::new(),
            in_flight: Vec::new(),
            reconnects: 0,
            link_watch: link::LinkWatch::default(),
            request_guard: requests::RequestGuard::default(),
            pending: restored.pending_events.into_iter().collect(),
            last_seq,
            event_epoch: restored.event_epoch,
            running: false,
            source_fault: None,
            store_fault: None,
            unstored: Unstored::default(),
            last_layout_reason: String::new(),
            calibrating: false,
            published_state: None,
            last_status: vec![None; n],
            last_state_publish_s: vec![f64::NEG_INFINITY; n],
            unestablished_since_s: vec![None; n],
            not_established: vec![None; n],
            undetectable_since_s: vec![None; n],
            undetectable: vec![None; n],
            undetectable_warned: vec![false; n],
            calibration: None,
            calibration_history: restored.calibration_history,
            robot: None,
            recalibration,
            last_recalibration: None,
            pending_install: None,
            storing: None,
            rebaselined: Vec::new(),
            acknowledged: Vec::new(),
            options,
        };
        if let Some(c) = restored.calibration {
            core.put_calibration_in_force(c)?;
        }
        Ok(core)
    }

    /// Moves the effects decided since the last call into `out` (which must be empty; its
    /// buffer becomes the core's, so a steady loop allocates nothing).
    pub fn take_effects(&mut self, out: &mut Vec<Effect>) {
        debug_assert!(out.is_empty());
        std::mem::swap(out, &mut self.effects);
    }

    pub fn options(&self) -> &ApplianceOptions {
        &self.options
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

    /// Events not yet acknowledged by the broker.
    pub fn outbox_len(&self) -> usize {
        self.pending.len()
    }

    /// Whether everything has gone out: connected, no event waiting for its acknowledgement and
    /// nothing submitted unsent (for `--exit-at-end`).
    pub fn is_flushed(&self) -> bool {
        self.connected && self.pending.is_empty() && self.submitted.is_empty()
    }

    /// The calibration in force, if any.
    pub fn calibration(&self) -> Option<&CalibrationRecord> {
        self.calibration.as_ref()
    }

    /// Whether a calibration taken from a file with this SHA-256 is among the stored ones.
    pub fn has_calibration_file(&self, file_sha256: &str) -> bool {
        self.calibration_history
            .iter()
            .any(|c| c.file_sha256.as_deref() == Some(file_sha256))
    }

    /// What `…/state` says now: `starting`, `running`, `calibrating` or `fault`, and the fault.
    pub fn state(&self) -> (&'static str, Option<String>) {
        if let Some(reason) = &self.source_fault {
            return ("fault", Some(reason.clone()));
        }
        if let Some(reason) = self.link_watch.fault() {
            return ("fault", Some(reason.to_string()));
        }
        if let Some((kind, reason)) = &self.store_fault {
            return (
                "fault",
                Some(format!("cannot write {}: {reason}", kind.as_str())),
            );
        }
        if self.calibrating {
            return ("calibrating", None);
        }
        if self.running {
            ("running", None)
        } else {
            ("starting", None)
        }
    }

    /// The frame source works again (a frame was processed): `running`, unless another fault
    /// or a recalibration stands.
    pub fn source_ok(&mut self, now: Now) {
        self.now = now;
        self.running = true;
        self.source_fault = None;
        self.state_changed();
    }

    /// The frame source failed (`reason` in words): `fault`.
    pub fn source_failed(&mut self, now: Now, reason: String) {
        self.now = now;
        self.source_fault = Some(reason);
        self.state_changed();
    }

    /// A write of the state directory failed: `fault` with the reason, an ERROR in the log.
    /// The box goes on; what could not be stored stays in memory (events are still sent).
    pub fn store_failed(&mut self, kind: StoreKind, reason: String) {
        // Once per fault: a retry that fails alike adds no line.
        if self.store_fault.as_ref() != Some(&(kind, reason.clone())) {
            self.log(
                LogLevel::Error,
                format!(
                    "cannot write {}: {reason}; going on without it (tried again every {STORE_RETRY_S} s)",
                    kind.as_str()
                ),
            );
        }
        match kind {
            StoreKind::Layout => {
                self.unstored.layout = Some(self.last_layout_reason.clone());
            }
            StoreKind::SeenRequests => self.unstored.seen_requests = true,
            StoreKind::Outbox | StoreKind::Calibration => {}
        }
        if self.store_fault.is_none() {
            self.unstored.tried_s = self.now.monitor_s;
        }
        self.store_fault = Some((kind, reason));
        self.state_changed();
    }

    /// The outbox could not take event `seq`: it stays in memory (and is sent from there),
    /// `fault`, and it is written once the outbox can take it again.
    pub fn event_not_stored(&mut self, seq: u64, reason: String) {
        if !self.unstored.events.contains(&seq) {
            self.unstored.events.push(seq);
        }
        self.store_failed(StoreKind::Outbox, reason);
    }

    /// Writes again what could not be written, at most every [`STORE_RETRY_S`].
    fn retry_stores(&mut self) {
        if self.unstored.is_empty() || self.now.monitor_s - self.unstored.tried_s < STORE_RETRY_S {
            return;
        }
        self.unstored.tried_s = self.now.monitor_s;
        if let Some(reason) = self.unstored.layout.clone() {
            self.store_layout(&reason);
        }
        for seq in std::mem::take(&mut self.unstored.events) {
            if let Some(e) = self.pending.iter().find(|e| e.seq == seq) {
                self.effects.push(Effect::StoreEvent {
                    seq,
                    topic: e.topic.clone(),
                    payload: e.payload.clone(),
                });
            }
        }
        if self.unstored.seen_requests {
            if let Some(auth) = &self.auth {
                self.effects.push(Effect::StoreSeenRequests(auth.seen()));
            }
        }
        // Events that could not be written but reached the broker meanwhile leave nothing to
        // write: the outbox's fault is over until a write fails again.
        let retrying = self.unstored.layout.is_some()
            || self
                .effects
                .iter()
                .any(|e| matches!(e, Effect::StoreEvent { .. } | Effect::StoreSeenRequests(_)));
        if !retrying && matches!(self.store_fault, Some((StoreKind::Outbox, _))) {
            self.log(
                LogLevel::Info,
                "the events the outbox could not take have reached the broker".into(),
            );
            self.store_fault = None;
            self.state_changed();
        }
    }

    /// A write of `kind` succeeded: a store fault of that kind is over.
    pub fn store_ok(&mut self, kind: StoreKind) {
        match kind {
            StoreKind::Layout => self.unstored.layout = None,
            StoreKind::SeenRequests => self.unstored.seen_requests = false,
            StoreKind::Outbox | StoreKind::Calibration => {}
        }
        // A write that succeeds shows the state directory takes writes again: with nothing
        // left to write, a fault of any store but a calibration's install is over.
        let over = self.store_fault.as_ref().is_some_and(|(k, _)| {
            *k == kind || (*k != StoreKind::Calibration && kind != StoreKind::Calibration)
        });
        if over && self.unstored.is_empty() {
            self.log(
                LogLevel::Info,
                format!("{} can be written again", kind.as_str()),
            );
            self.store_fault = None;
            self.state_changed();
        }
    }

    /// Publishes `…/state` when what it says changed.
    fn state_changed(&mut self) {
        let state = self.state();
        if self.published_state.as_ref() != Some(&state) {
            self.publish_state();
        }
    }

    fn log(&mut self, level: LogLevel, line: String) {
        self.effects.push(Effect::Log(level, line));
    }

    /// A QoS 1 publish, when connected (else the retained renewal after the connect sends it).
    fn publish(&mut self, topic: String, payload: Vec<u8>, retain: bool, outbox_seq: Option<u64>) {
        if !self.connected {
            return;
        }
        self.effects.push(Effect::Publish(Publish {
            topic,
            payload,
            qos: Qos::AtLeastOnce,
            retain,
            outbox_seq,
        }));
    }

    fn publish_json<T: Serialize>(&mut self, topic: String, payload: &T, retain: bool) {
        if !self.connected {
            return;
        }
        let bytes = serde_json::to_vec(payload).expect("payload types serialise");
        self.publish(topic, bytes, retain, None);
    }

    fn publish_state(&mut self) {
        let (state, fault) = self.state();
        self.published_state = Some((state, fault.clone()));
        let payload = StatePayload {
            state,
            fault,
            ts: rfc3339(self.now.unix_s),
        };
        let topic = self.topics.state();
        self.publish_json(topic, &payload, true);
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

    /// Puts `record` in force in memory: the robot watch follows it.
    fn put_calibration_in_force(&mut self, record: CalibrationRecord) -> Result<(), CoreError> {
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
                    self.log(
                        LogLevel::Warn,
                        format!("calibration {}: {e}; the robot is not watched", record.id),
                    );
                    self.robot = None;
                }
            }
        }
        self.calibration = Some(record);
        Ok(())
    }
}
