//! The core's events: a processed frame stepped through the monitor, a still stop of the robot
//! through its watch, the button's acknowledgement; each event given its id, queued (the shell
//! stores it in the outbox first, then it is published) and kept until the broker has it. Also
//! the reference layout written when it changes, and what the LED shows.
//!
//! Event ids are `<device_id>-<epoch>-<seq>`: `seq` only grows (the outbox keeps the last one
//! issued), and the epoch is new whenever the counter could have started again (a new state
//! directory, a lost counter), so no id is issued twice over the box's life.
//!
//! Must not touch: pixels, files.

use super::{
    ApplianceCore, CoreError, Effect, LogLevel, Now, PendingEvent, StoredLayout, StoredPose,
    NOT_ESTABLISHED_AFTER_S,
};
use crate::geometry::Pose;
use crate::monitor::robot_watch::{RobotEvent, RobotState, RobotWatch};
use crate::monitor::{EventKind, MonitorEvent, Status, View};
use crate::publish::EventPayload;

/// What the frame loop should know after a step.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct StepReport {
    pub events: usize,
}

/// What the LED tells a person standing at the cell; its blink patterns are `hw::led`'s.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Indication {
    Running,
    Alarm,
    Recalibrating,
    Fault,
    RecalibrationSucceeded,
    RecalibrationFailed,
}

/// How long the LED shows how the last recalibration ended, s.
const RECALIBRATION_RESULT_SHOWN_S: f64 = 30.0;

impl ApplianceCore {
    /// One processed frame: its view (each component's and the world rig's usable pose).
    pub fn on_frame(&mut self, now: Now, view: &View) -> Result<StepReport, CoreError> {
        self.now = now;
        self.request_guard.frame_seen();
        self.check_connection_held(now.unix_s);
        self.retry_stores();
        let camera_ref_before = self.monitor.has_camera_reference();
        let events = self.monitor.step(now.monitor_s, view);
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
            self.store_layout(reason);
        }
        let report = StepReport {
            events: events.len(),
        };
        for e in events.iter() {
            self.monitor_event(e);
        }
        for i in 0..self.monitor.component_count() {
            self.watch_establishment(i);
            self.watch_detectability(i);
            let status = self.monitor.state(i).map(|s| s.status.as_str());
            if status != self.last_status[i]
                || now.monitor_s - self.last_state_publish_s[i] >= self.options.state_interval_s
            {
                self.publish_component_state(i);
            }
        }
        self.source_ok(now);
        Ok(report)
    }

    /// One still stop of the robot: base_from_flange from its joints and the tool rig's pose in
    /// the world frame as the camera saw it. Publishes `…/robot/state` and, when the base has
    /// moved (or is back), the `robot_moved` (`returned`) event. Nothing without a watch.
    pub fn on_robot_stop(
        &mut self,
        now: Now,
        base_from_flange: &Pose,
        world_from_tool: &Pose,
    ) -> Option<RobotEvent> {
        self.now = now;
        // While the robot runs its calibration path the calibration in force may be the one
        // being replaced (the base was moved on purpose): not watched.
        if self.recalibration.is_busy() {
            return None;
        }
        let watch = self.robot.as_mut()?;
        let event = watch.on_stop(base_from_flange, world_from_tool);
        let state = *watch.state();
        if let Some(e) = event {
            let moved = matches!(e, RobotEvent::Moved(_));
            self.log(
                LogLevel::Info,
                format!(
                    "{} robot: base {:.3} mm, {:.3} deg from its calibration",
                    if moved { "robot_moved" } else { "returned" },
                    state.distance_mm,
                    state.angle_deg
                ),
            );
            if moved {
                self.acknowledged.retain(|a| a != "robot");
            }
            let unix_s = now.unix_s;
            self.emit(|id| EventPayload::from_robot(id, moved, &state, unix_s));
        }
        self.publish_robot_state();
        event
    }

    /// A component in view without a reference for [`NOT_ESTABLISHED_AFTER_S`]: a WARN naming
    /// its noise beside its thresholds, and its state's `note`, until it is established.
    fn watch_establishment(&mut self, i: usize) {
        let (Some(state), Some(spec)) = (self.monitor.state(i), self.monitor.spec(i)) else {
            return;
        };
        let now = self.now.monitor_s;
        let in_view = state.last_seen_s.is_some_and(|t| now - t < 1.0);
        if state.has_reference || !in_view {
            if state.has_reference && self.not_established[i].take().is_some() {
                self.publish_component_state(i);
            }
            self.unestablished_since_s[i] = None;
            return;
        }
        let since = *self.unestablished_since_s[i].get_or_insert(now);
        if now - since < NOT_ESTABLISHED_AFTER_S || self.not_established[i].is_some() {
            return;
        }
        let note = format!(
            "in view for {NOT_ESTABLISHED_AFTER_S} s without a reference: its views are not steady enough \
             for threshold_mm = {} and threshold_deg = {} (one view scatters {:.3} mm, {:.3} deg; a \
             reference needs its estimate within a quarter of the thresholds): raise the thresholds \
             or steady the view",
            spec.threshold_mm, spec.threshold_deg, state.noise_mm, state.noise_deg
        );
        self.log(LogLevel::Warn, format!("{}: {note}", spec.name));
        self.not_established[i] = Some(note);
        self.publish_component_state(i);
    }

    /// A component whose thresholds have been below the smallest move its views can tell
    /// (`ComponentState::min_detectable_mm`) for [`NOT_ESTABLISHED_AFTER_S`]: its noise will raise false
    /// alarms. Its state's `note` says so while it lasts, a WARN once per start.
    fn watch_detectability(&mut self, i: usize) {
        let (Some(state), Some(spec)) = (self.monitor.state(i), self.monitor.spec(i)) else {
            return;
        };
        let now = self.now.monitor_s;
        let short_mm = state.min_detectable_mm.filter(|m| *m > spec.threshold_mm);
        let short_deg = state.min_detectable_deg.filter(|m| *m > spec.threshold_deg);
        if !state.has_reference || (short_mm.is_none() && short_deg.is_none()) {
            self.undetectable_since_s[i] = None;
            if state.min_detectable_mm.is_some() && self.undetectable[i].take().is_some() {
                self.publish_component_state(i);
            }
            return;
        }
        let since = *self.undetectable_since_s[i].get_or_insert(now);
        if now - since < NOT_ESTABLISHED_AFTER_S || self.undetectable[i].is_some() {
            return;
        }
        let mut short = Vec::new();
        if let Some(m) = short_mm {
            short.push(format!(
                "threshold_mm = {} is below the smallest move its views can tell, {m:.3} mm \
                 (one view scatters {:.3} mm)",
                spec.threshold_mm, state.noise_mm
            ));
        }
        if let Some(m) = short_deg {
            short.push(format!(
                "threshold_deg = {} is below the smallest turn its views can tell, {m:.3} deg \
                 (one view scatters {:.3} deg)",
                spec.threshold_deg, state.noise_deg
            ));
        }
        let note = format!(
            "{}: noise will raise false alarms; raise the threshold to at least that, or steady \
             its views (a bigger rig, a closer camera, steadier light, a longer [monitor] \
             window_s or min_views)",
            short.join("; ")
        );
        if !self.undetectable_warned[i] {
            self.log(LogLevel::Warn, format!("{}: {note}", spec.name));
            self.undetectable_warned[i] = true;
        }
        self.undetectable[i] = Some(note);
        self.publish_component_state(i);
    }

    /// What a component's state says beside its numbers: why it has no reference yet, or else
    /// why its thresholds give false alarms.
    pub(super) fn component_note(&self, i: usize) -> Option<String> {
        self.not_established[i]
            .clone()
            .or_else(|| self.undetectable[i].clone())
    }

    /// The robot watch's state, when the robot is watched.
    pub fn robot_state(&self) -> Option<&RobotState> {
        self.robot.as_ref().map(RobotWatch::state)
    }

    /// The alarms standing now: moved or missing components by name, and `robot` when the
    /// robot base has moved.
    pub fn alarms(&self) -> impl Iterator<Item = &str> + '_ {
        let components = (0..self.monitor.component_count())
            .filter(|i| {
                self.monitor
                    .state(*i)
                    .is_some_and(|s| s.status != Status::Ok)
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
    pub fn acknowledge(&mut self, now: Now) {
        self.now = now;
        let alarms: Vec<String> = self.alarms().map(str::to_string).collect();
        self.log(
            LogLevel::Info,
            format!(
                "acknowledged by the button: {}",
                if alarms.is_empty() {
                    "no alarm standing".to_string()
                } else {
                    alarms.join(", ")
                }
            ),
        );
        self.acknowledged = alarms.clone();
        let unix_s = now.unix_s;
        self.emit(|id| {
            let mut e = EventPayload::other(id, "acknowledged", None, unix_s);
            e.components = Some(alarms);
            e
        });
    }

    /// What the LED shows at `monitor_s`. Called with every tick: it allocates nothing.
    pub fn indication(&self, monitor_s: f64) -> Indication {
        if self.recalibration.is_busy() {
            return Indication::Recalibrating;
        }
        if let Some((succeeded, at_s)) = self.last_recalibration {
            if monitor_s - at_s < RECALIBRATION_RESULT_SHOWN_S {
                return if succeeded {
                    Indication::RecalibrationSucceeded
                } else {
                    Indication::RecalibrationFailed
                };
            }
        }
        if self.source_fault.is_some() || self.store_fault.is_some() {
            return Indication::Fault;
        }
        if self
            .alarms()
            .any(|a| !self.acknowledged.iter().any(|k| k == a))
        {
            Indication::Alarm
        } else {
            Indication::Running
        }
    }

    /// Queues an event: it gets the next id, the shell stores it in the outbox, then it is sent
    /// (or, offline, sent after the next connect). It stays in memory until the broker has it,
    /// so an outbox that cannot be written does not lose it.
    pub(super) fn emit(&mut self, payload_for: impl FnOnce(String) -> EventPayload) {
        self.last_seq += 1;
        let seq = self.last_seq;
        let payload = payload_for(format!(
            "{}-{}-{seq}",
            self.options.device_id, self.event_epoch
        ));
        let bytes = serde_json::to_vec(&payload).expect("payload types serialise");
        let topic = self.topics.events();
        if self.pending.len() >= self.options.outbox_capacity.max(1) {
            let dropped = self.pending.pop_front().map(|e| e.seq);
            if let Some(old) = dropped {
                self.effects.push(Effect::RemoveEvent { seq: old });
                self.log(
                    LogLevel::Error,
                    format!(
                        "the outbox is full ({} events unacknowledged): the oldest, number {old}, was dropped",
                        self.options.outbox_capacity
                    ),
                );
            }
        }
        self.effects.push(Effect::StoreEvent {
            seq,
            topic: topic.clone(),
            payload: bytes.clone(),
        });
        self.pending.push_back(PendingEvent {
            seq,
            topic: topic.clone(),
            payload: bytes.clone(),
        });
        self.publish(topic, bytes, false, Some(seq));
    }

    /// A monitor event: logged, and queued as an MQTT event.
    pub(super) fn monitor_event(&mut self, e: &MonitorEvent) {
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
        self.log(LogLevel::Info, line);
        // A new alarm shows on the LED again, acknowledged before or not.
        if matches!(e.kind, EventKind::Moved | EventKind::Missing) {
            if let Some(n) = &name {
                self.acknowledged.retain(|a| a != n);
            }
        }
        let event = *e;
        let unix_s = self.now.unix_s;
        self.emit(|id| EventPayload::from_monitor(id, &event, name.as_deref(), unix_s));
    }

    /// The monitor's layout as a new stored version, with `reason`.
    pub(super) fn store_layout(&mut self, reason: &str) {
        self.last_layout_reason = reason.to_string();
        let layout = self.monitor.layout();
        let stored = StoredLayout {
            reason: reason.to_string(),
            ts: self.ts(),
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
        self.effects.push(Effect::StoreLayout(stored));
    }
}
