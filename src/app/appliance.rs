//! The appliance's shell: it owns what the core may not touch (the MQTT link, the outbox, the
//! layout and calibration stores in the state directory) and carries out the core's effects
//! in order, answering what the core must know (a publish handed to the link or refused, a
//! calibration stored or not, a store that failed). Every decision is the core's
//! (`crate::appliance`); this room does IO and logs.
//!
//! Use: [`Appliance::step`] runs one input on the core and carries out what it decided, e.g.
//! `app.step(|core| core.on_frame(now, &view))`; [`Appliance::service_link`] hands the link's
//! events to the core; [`Appliance::take_robot_actions`] gives the robot room its actions.
//!
//! Must not touch: decisions (what to publish, when a layout is stored, what a request
//! answers), rumqttc types (the `mqtt` room), pixels.

use std::collections::VecDeque;
use std::path::Path;
use std::time::{Duration, Instant};

use crate::app::sparkplug_edge::SparkplugEdge;
use crate::appliance::{
    ApplianceCore, ApplianceOptions, CalibrationSummary, CoreError, Effect, LogLevel, Now,
    PendingEvent, Qos, Restored, StoreKind,
};
use crate::mqtt::link::MqttLink;
use crate::protocol::recalibration::Action as RecalibrationAction;
use crate::publish::requests::CommandAuth;
use crate::publish::Topics;
use crate::store::calibration::CalibrationStore;
use crate::store::outbox::{EpochNote, Outbox, OutboxError};
use crate::store::seen_requests::SeenRequestsFile;
use crate::store::versioned::{VersionedError, VersionedStore};

/// Layout versions kept.
const KEEP_LAYOUT_VERSIONS: usize = 50;
/// Events kept for [`Appliance::recent_events`].
pub const RECENT_EVENTS: usize = 20;
/// Link events handed to the core per [`Appliance::service_link`].
pub const LINK_EVENTS_PER_SERVICE: usize = 256;

#[derive(Debug, thiserror::Error)]
pub enum ApplianceError {
    #[error(transparent)]
    Core(#[from] CoreError),
    #[error(transparent)]
    Outbox(#[from] OutboxError),
    #[error(transparent)]
    Store(#[from] VersionedError),
}

/// The appliance: the core and its shell (see the module docs).
pub struct Appliance {
    core: ApplianceCore,
    /// None: no broker configured; events are only logged (and kept in the outbox).
    link: Option<MqttLink>,
    outbox: Outbox,
    layouts: VersionedStore,
    calibrations: CalibrationStore,
    seen_requests: SeenRequestsFile,
    /// The recalibration's robot actions, until the robot room takes them.
    robot_actions: Vec<RecalibrationAction>,
    /// The effects being carried out (its buffer is reused).
    batch: Vec<Effect>,
    /// The events topic, and the last events raised (payloads, oldest first) with their
    /// count since start: what the live view shows (`crate::web`).
    events_topic: String,
    recent_events: VecDeque<String>,
    events_raised: u64,
    /// The Sparkplug B edge node (`[sparkplug]`): a second view of the same cell.
    sparkplug: Option<SparkplugEdge>,
}

impl std::fmt::Debug for Appliance {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Appliance")
            .field("device_id", &self.core.options().device_id)
            .finish()
    }
}

impl Appliance {
    /// Reads the state in `state_dir` (reference layout, calibrations, outbox) and starts the
    /// core on it; takes the link.
    pub fn open(
        state_dir: &Path,
        options: ApplianceOptions,
        link: Option<MqttLink>,
        auth: Option<CommandAuth>,
    ) -> Result<Appliance, ApplianceError> {
        let layouts =
            VersionedStore::new(&state_dir.join("layout"), "layout", KEEP_LAYOUT_VERSIONS);
        let loaded_layout = layouts.load()?;
        let calibrations = CalibrationStore::open(state_dir);
        let loaded_calibration = calibrations.load()?;
        let history = calibrations.history()?;
        let outbox = Outbox::open(&state_dir.join("outbox"))?;
        let events_topic = Topics::new(&options.prefix, &options.device_id).events();
        let (queued, quarantined) = outbox.pending(|topic| topic == events_topic)?;
        let pending_events = queued
            .into_iter()
            .map(|q| PendingEvent {
                seq: q.seq,
                topic: q.topic,
                payload: q.payload,
            })
            .collect();
        let seen_requests = SeenRequestsFile::in_state_dir(state_dir);
        // Only a box that checks signatures needs the list.
        let (seen, seen_lost) = match auth.as_ref().map(|_| seen_requests.load()) {
            None => (Vec::new(), None),
            Some(Ok(seen)) => (seen, None),
            Some(Err(why)) => (Vec::new(), Some((why, unix_now_s()))),
        };
        let skipped =
            |s: &crate::store::versioned::Skipped| format!("{}: {}", s.path.display(), s.reason);
        let restored = Restored {
            skipped_layouts: loaded_layout.skipped.iter().map(skipped).collect(),
            layout: loaded_layout.current,
            skipped_calibrations: loaded_calibration.skipped.iter().map(skipped).collect(),
            calibration: loaded_calibration.current.map(|(_, c)| c),
            calibration_history: history
                .iter()
                .map(|(version, c)| CalibrationSummary::of(*version, c))
                .collect(),
            pending_events,
            quarantined_events: quarantined,
            last_event_seq: outbox.last_seq(),
            event_epoch: outbox.epoch().to_string(),
            // A new outbox's epoch is nothing to report; a lost counter is.
            epoch_note: outbox.epoch_note().and_then(|(kind, note)| {
                (*kind == EpochNote::CounterLost).then(|| (LogLevel::Warn, note.clone()))
            }),
            seen_requests: seen,
            seen_requests_lost: seen_lost,
        };
        let core = ApplianceCore::new(options, auth, restored)?;
        let mut app = Appliance {
            core,
            link,
            outbox,
            layouts,
            calibrations,
            seen_requests,
            robot_actions: Vec::new(),
            batch: Vec::new(),
            events_topic,
            recent_events: VecDeque::new(),
            events_raised: 0,
            sparkplug: None,
        };
        app.carry_out();
        Ok(app)
    }

    /// The core, to read what it knows.
    pub fn core(&self) -> &ApplianceCore {
        &self.core
    }

    /// Adds the Sparkplug B edge node: from now on it sees every step and event.
    pub fn attach_sparkplug(&mut self, edge: SparkplugEdge) {
        self.sparkplug = Some(edge);
        self.update_sparkplug();
    }

    /// Runs one input on the core and carries out what it decided.
    pub fn step<R>(&mut self, input: impl FnOnce(&mut ApplianceCore) -> R) -> R {
        let result = input(&mut self.core);
        self.carry_out();
        self.update_sparkplug();
        result
    }

    /// The edge node's metrics follow the core (it reports what changed).
    fn update_sparkplug(&mut self) {
        if let Some(sp) = &mut self.sparkplug {
            sp.update(&self.core, unix_now_s());
        }
    }

    /// The last events raised since start (their JSON payloads, oldest first; at most
    /// [`RECENT_EVENTS`]).
    pub fn recent_events(&self) -> impl Iterator<Item = &str> + '_ {
        self.recent_events.iter().map(String::as_str)
    }

    /// Events raised since start.
    pub fn events_raised(&self) -> u64 {
        self.events_raised
    }

    /// The recalibration's robot actions since the last call, for the robot room.
    pub fn take_robot_actions(&mut self) -> Vec<RecalibrationAction> {
        std::mem::take(&mut self.robot_actions)
    }

    /// A line for the log from a room of the shell (the robot room, the controls).
    pub fn note(&self, level: LogLevel, line: &str) {
        log(level, line);
    }

    /// Carries out the core's effects until it has decided nothing more (an answer to an
    /// effect may lead to more).
    fn carry_out(&mut self) {
        loop {
            self.core.take_effects(&mut self.batch);
            if self.batch.is_empty() {
                return;
            }
            let mut batch = std::mem::take(&mut self.batch);
            for effect in batch.drain(..) {
                self.apply(effect);
            }
            self.batch = batch;
        }
    }

    fn apply(&mut self, effect: Effect) {
        match effect {
            Effect::Publish(p) => {
                let Some(link) = &self.link else { return };
                match link.publish(&p.topic, &p.payload, p.qos == Qos::AtLeastOnce, p.retain) {
                    Ok(()) => self.core.on_submitted(p.outbox_seq),
                    Err(e) => self.core.on_submit_refused(&p.topic, e.to_string()),
                }
            }
            Effect::Subscribe { filter } => {
                if let Some(Err(e)) = self.link.as_ref().map(|l| l.subscribe(&filter)) {
                    log(LogLevel::Warn, &e.to_string());
                }
            }
            Effect::StoreEvent {
                seq,
                topic,
                payload,
            } => {
                if topic == self.events_topic {
                    if let Some(sp) = &mut self.sparkplug {
                        sp.on_event(&payload, unix_now_s());
                    }
                    self.events_raised += 1;
                    if self.recent_events.len() == RECENT_EVENTS {
                        self.recent_events.pop_front();
                    }
                    self.recent_events
                        .push_back(String::from_utf8_lossy(&payload).into_owned());
                }
                match self.outbox.push(seq, &topic, &payload) {
                    Ok(()) => self.core.store_ok(StoreKind::Outbox),
                    Err(e) => self.core.event_not_stored(seq, e.to_string()),
                }
            }
            Effect::RemoveEvent { seq } => {
                if let Err(e) = self.outbox.ack(seq) {
                    log(LogLevel::Warn, &e.to_string());
                }
            }
            Effect::StoreLayout(layout) => match self.layouts.store(&layout) {
                Ok(version) => {
                    log(
                        LogLevel::Info,
                        &format!(
                            "reference layout version {version} stored ({})",
                            layout.reason
                        ),
                    );
                    self.core.store_ok(StoreKind::Layout);
                }
                Err(e) => self.core.store_failed(StoreKind::Layout, e.to_string()),
            },
            Effect::StoreCalibration(record) => {
                let stored = self
                    .calibrations
                    .install(&record)
                    .map_err(|e| e.to_string());
                if let Err(e) = self.core.calibration_stored(stored) {
                    log(LogLevel::Error, &e.to_string());
                }
            }
            Effect::StoreSeenRequests(seen) => match self.seen_requests.store(&seen) {
                Ok(()) => self.core.store_ok(StoreKind::SeenRequests),
                Err(e) => self.core.store_failed(StoreKind::SeenRequests, e),
            },
            Effect::Robot(action) => self.robot_actions.push(action),
            Effect::Log(level, line) => log(level, &line),
        }
    }

    /// Polls the link for up to `timeout` and hands what arrived to the core, at most
    /// [`LINK_EVENTS_PER_SERVICE`] events: the rest wait for the next call, so a flood of
    /// messages never holds up the frame loop (nor its watchdog).
    pub fn service_link(&mut self, timeout: Duration, now: Now) -> Result<(), ApplianceError> {
        let mut wait = timeout;
        for _ in 0..LINK_EVENTS_PER_SERVICE {
            let Some(event) = self.link.as_ref().and_then(|l| l.poll(wait)) else {
                break;
            };
            if event == crate::appliance::LinkEvent::Connected {
                if let Some(link) = &self.link {
                    log(LogLevel::Info, &format!("connected to {}", link.url()));
                }
            }
            // Not `step`: the edge node is updated once after the batch, not per message.
            let handled = self.core.on_link_event(now, event);
            self.carry_out();
            handled?;
            wait = Duration::ZERO;
        }
        if let Some(sp) = &mut self.sparkplug {
            sp.service(unix_now_s(), LINK_EVENTS_PER_SERVICE);
        }
        self.update_sparkplug();
        Ok(())
    }

    /// Waits (at most `timeout`) until every event has been acknowledged by the broker and
    /// everything submitted has left, serving the link meanwhile (for `--exit-at-end`).
    /// Returns whether it got there; without a link there is nothing to wait for.
    pub fn flush(&mut self, timeout: Duration, now: Now) -> Result<bool, ApplianceError> {
        if self.link.is_none() {
            return Ok(true);
        }
        let deadline = Instant::now() + timeout;
        while Instant::now() < deadline {
            if self.core.is_flushed() {
                return Ok(true);
            }
            self.service_link(Duration::from_millis(50), now)?;
        }
        Ok(self.core.is_flushed())
    }

    /// A clean stop: `offline` (retained), then the link is closed.
    pub fn shutdown(mut self, now: Now) {
        self.step(|core| core.stop(now));
        if let Some(sp) = self.sparkplug.take() {
            sp.stop(unix_now_s());
        }
        if let Some(link) = self.link.take() {
            link.stop(Duration::from_secs(2));
        }
    }
}

/// The wall clock, Unix s (the shell's; the core is handed it in `Now`).
pub(crate) fn unix_now_s() -> f64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0.0, |d| d.as_secs_f64())
}

fn log(level: LogLevel, line: &str) {
    match level {
        LogLevel::Info => tracing::info!("{line}"),
        LogLevel::Warn => tracing::warn!("{line}"),
        LogLevel::Error => tracing::error!("{line}"),
    }
}
