//! The core's side of the MQTT link: what the link reported ([`LinkEvent`], the `mqtt` room
//! produces them), the bookkeeping that ties a broker's acknowledgement to its outbox event
//! (publishes are reported sent in submission order, with their packet id; an acknowledgement
//! names the packet id), and everything retained, published again after each (re)connect.
//!
//! A broker that closes the connection right after accepting it, again and again, is most
//! often telling that another client connected with the same client id (two boxes with one
//! `device_id`: each connect throws the other out). [`LinkWatch`] counts such short
//! connections and says so in the log and in `…/state` until a connection holds.
//!
//! Must not touch: rumqttc, sockets.

use super::{ApplianceCore, CoreError, Effect, LogLevel, Now, Publish, Qos};
use crate::calibrate::record::CalibrationRecord;
use crate::publish::discovery::{discovery_messages, Watched};
use crate::publish::{
    rfc3339, ComponentFigures, ComponentStatePayload, RobotFigures, RobotStatePayload, StatsPayload,
};

/// What the MQTT link reports.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum LinkEvent {
    /// Connected (again): subscriptions and retained states must be renewed.
    Connected,
    /// A connection attempt failed or the connection was lost; the link retries by itself.
    Disconnected { reason: String },
    /// A publish left, in submission order, with its packet id (0 for QoS 0).
    Sent { packet_id: u16 },
    /// The broker acknowledged the QoS 1 publish with this packet id.
    Acked { packet_id: u16 },
    /// A message arrived on a subscription.
    Message {
        topic: String,
        payload: Vec<u8>,
        retained: bool,
    },
}

/// A connection closed within this long after CONNACK is a short one, s.
const SHORT_CONNECTION_S: f64 = 3.0;
/// Short connections in a row before the box says the client id clashes.
const SHORT_CONNECTIONS_FOR_CLASH: u32 = 3;

/// Short connections in a row, and the fault they amount to (see the module docs).
#[derive(Debug, Clone, Default)]
pub(super) struct LinkWatch {
    connected_unix_s: Option<f64>,
    short_in_a_row: u32,
    fault: Option<String>,
}

impl LinkWatch {
    pub(super) fn fault(&self) -> Option<&str> {
        self.fault.as_deref()
    }
}

impl ApplianceCore {
    /// A connection that has held [`SHORT_CONNECTION_S`] ends a client-id fault.
    pub(super) fn check_connection_held(&mut self, unix_s: f64) {
        let held = self
            .link_watch
            .connected_unix_s
            .is_some_and(|t| unix_s - t >= SHORT_CONNECTION_S);
        if held {
            self.link_watch.short_in_a_row = 0;
            if self.link_watch.fault.take().is_some() {
                self.log(LogLevel::Info, "MQTT: the connection holds again".into());
                self.state_changed();
            }
        }
    }

    /// What the link reported.
    pub fn on_link_event(&mut self, now: Now, event: LinkEvent) -> Result<(), CoreError> {
        self.now = now;
        if !matches!(event, LinkEvent::Disconnected { .. }) {
            self.check_connection_held(now.unix_s);
        }
        match event {
            LinkEvent::Connected => {
                if self.connected {
                    return Ok(());
                }
                self.connected = true;
                self.link_watch.connected_unix_s = Some(now.unix_s);
                self.submitted.clear();
                self.in_flight.clear();
                if self.options.commands {
                    let filter = self.topics.requests();
                    self.effects.push(Effect::Subscribe { filter });
                }
                self.republish_all();
            }
            LinkEvent::Disconnected { reason } => {
                let lasted = self
                    .link_watch
                    .connected_unix_s
                    .take()
                    .map(|t| now.unix_s - t);
                if self.connected && lasted.is_some_and(|s| s < SHORT_CONNECTION_S) {
                    self.link_watch.short_in_a_row += 1;
                    if self.link_watch.short_in_a_row >= SHORT_CONNECTIONS_FOR_CLASH
                        && self.link_watch.fault.is_none()
                    {
                        let line = format!(
                            "MQTT: the broker closed the connection right after accepting it {} times in a row: \
                             another client is probably connected with this box's client id '{}' \
                             (two boxes with one device_id, or [mqtt] client_id set alike)",
                            self.link_watch.short_in_a_row, self.options.client_id
                        );
                        self.log(LogLevel::Error, line);
                        self.link_watch.fault = Some(format!(
                            "client id '{}' clashes: the broker keeps closing the connection",
                            self.options.client_id
                        ));
                        self.state_changed();
                    }
                } else if lasted.is_some() {
                    self.link_watch.short_in_a_row = 0;
                }
                if self.connected {
                    self.reconnects += 1;
                    self.log(
                        LogLevel::Warn,
                        format!("MQTT connection lost: {reason}; reconnecting"),
                    );
                } else {
                    self.log(LogLevel::Warn, format!("MQTT: {reason}; retrying"));
                }
                self.connected = false;
                self.submitted.clear();
                self.in_flight.clear();
            }
            LinkEvent::Sent { packet_id } => {
                if let Some(Some(seq)) = self.submitted.pop_front() {
                    self.in_flight.push((packet_id, seq));
                }
            }
            LinkEvent::Acked { packet_id } => {
                if let Some(at) = self.in_flight.iter().position(|(p, _)| *p == packet_id) {
                    let (_, seq) = self.in_flight.swap_remove(at);
                    self.acknowledged_by_broker(seq);
                }
            }
            LinkEvent::Message {
                topic,
                payload,
                retained,
            } => self.on_request(&topic, &payload, retained)?,
        }
        Ok(())
    }

    /// The shell handed the publish of `outbox_seq` (`None`: untracked) to the link.
    pub fn on_submitted(&mut self, outbox_seq: Option<u64>) {
        self.submitted.push_back(outbox_seq);
    }

    /// The link refused a publish (its queue is full, it stopped); an event stays pending and
    /// goes out again after the next connect.
    pub fn on_submit_refused(&mut self, topic: &str, reason: String) {
        self.log(
            LogLevel::Warn,
            format!("{reason}; {topic} is sent again after the next connect"),
        );
    }

    /// The broker has an event: it leaves memory and the outbox.
    fn acknowledged_by_broker(&mut self, seq: u64) {
        if let Some(at) = self.pending.iter().position(|e| e.seq == seq) {
            self.pending.remove(at);
        }
        self.effects.push(Effect::RemoveEvent { seq });
    }

    /// Publishes `…/stats` (QoS 0, not retained).
    pub fn publish_stats(&mut self, payload: &StatsPayload) {
        if !self.connected {
            return;
        }
        let bytes = serde_json::to_vec(payload).expect("payload types serialise");
        self.effects.push(Effect::Publish(Publish {
            topic: self.topics.stats(),
            payload: bytes,
            qos: Qos::AtMostOnce,
            retain: false,
            outbox_seq: None,
        }));
    }

    /// A clean stop: `offline` (retained) while connected.
    pub fn stop(&mut self, now: Now) {
        self.now = now;
        let topic = self.topics.available();
        self.publish(topic, b"offline".to_vec(), true, None);
    }

    /// Everything retained, again (after a connect and on `resync`), then every pending event.
    pub(super) fn republish_all(&mut self) {
        let available = self.topics.available();
        self.publish(available, b"online".to_vec(), true, None);
        let info = self.info();
        let topic = self.topics.info();
        self.publish_json(topic, &info, true);
        self.publish_state();
        self.publish_calibration();
        self.publish_robot_state();
        for i in 0..self.monitor.component_count() {
            self.publish_component_state(i);
        }
        if let Some(prefix) = self.options.discovery_prefix.clone() {
            let names: Vec<String> = self
                .options
                .components
                .iter()
                .map(|c| c.name.clone())
                .collect();
            let watched = Watched {
                components: &names,
                robot: self.options.robot_watch.is_some(),
            };
            for m in discovery_messages(&prefix, &self.topics, &self.options.device_id, watched) {
                self.publish(m.topic, m.payload.into_bytes(), true, None);
            }
        }
        let pending: Vec<(u64, String, Vec<u8>)> = self
            .pending
            .iter()
            .map(|e| (e.seq, e.topic.clone(), e.payload.clone()))
            .collect();
        for (seq, topic, payload) in pending {
            self.publish(topic, payload, false, Some(seq));
        }
    }

    /// `…/calibration` (retained): the calibration in force, or nothing without one.
    pub(super) fn publish_calibration(&mut self) {
        if let Some(payload) = self.calibration.as_ref().map(CalibrationRecord::payload) {
            let topic = self.topics.calibration();
            self.publish_json(topic, &payload, true);
        }
    }

    pub(super) fn publish_info(&mut self) {
        let info = self.info();
        let topic = self.topics.info();
        self.publish_json(topic, &info, true);
    }

    pub(super) fn publish_robot_state(&mut self) {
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
            self.now.unix_s,
        );
        let topic = self.topics.robot_state();
        self.publish_json(topic, &payload, true);
    }

    pub(super) fn publish_component_state(&mut self, index: usize) {
        let (Some(state), Some(spec)) = (self.monitor.state(index), self.monitor.spec(index))
        else {
            return;
        };
        self.last_status[index] = Some(state.status.as_str());
        self.last_state_publish_s[index] = self.now.monitor_s;
        if !self.connected {
            return;
        }
        let mut payload = ComponentStatePayload::new(
            &state,
            spec.threshold_mm,
            spec.threshold_deg,
            self.now.unix_s,
        );
        payload.note = self.component_note(index);
        let topic = self.topics.component_state(&spec.name);
        self.publish_json(topic, &payload, true);
    }

    /// Each component's figures as `…/component/<name>/state` says them now (None while the
    /// monitor has no state for it), in config order: what a second view of the cell
    /// (Sparkplug) shows. Allocates nothing.
    pub fn component_figures(&self) -> impl Iterator<Item = Option<ComponentFigures>> + '_ {
        (0..self.monitor.component_count()).map(|i| {
            let spec = self.monitor.spec(i)?;
            let state = self.monitor.state(i)?;
            Some(ComponentFigures::new(
                &state,
                spec.threshold_mm,
                spec.threshold_deg,
            ))
        })
    }

    /// With the robot watched: `…/robot/state`'s figures now, None before the first still
    /// stop; None without a robot watch.
    pub fn robot_figures(&self) -> Option<Option<RobotFigures>> {
        let options = self.options.robot_watch.as_ref()?;
        Some(self.robot.as_ref().and_then(|watch| {
            (watch.state().stops > 0).then(|| {
                RobotFigures::new(watch.state(), options.threshold_mm, options.threshold_deg)
            })
        }))
    }

    /// The `ts` of now, RFC 3339.
    pub(super) fn ts(&self) -> String {
        rfc3339(self.now.unix_s)
    }
}
