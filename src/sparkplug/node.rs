//! The edge node's session rules (Sparkplug 3.0), with no IO: the shell hands in what its
//! connection reported and what the cell looks like, and carries out the [`NodeEffect`]s.
//!
//! - **Births.** On each connect (and, with a primary host, once that host says it is
//!   online) the node publishes NBIRTH (seq 0, the connection's `bdSeq`, every node metric
//!   with its name, alias and datatype, `Node Control/Rebirth` false), then a DBIRTH per
//!   device. Every later message carries `seq` one more, modulo 256. Aliases are fixed for the
//!   node's life and unique across the node and its devices.
//! - **Death.** The connection's will is the NDEATH with the same `bdSeq`
//!   ([`ndeath_payload`]); a clean stop publishes it before disconnecting.
//! - **Report by exception.** A device's changed metrics go out in one NDATA/DDATA (aliases
//!   only): at once when a status, a reference, a state, a fault or a calibration changes or a
//!   value appears or goes null; other numbers at most every `data_interval_ms`. Each event is
//!   its own NDATA (metric `event`), so none is folded into another.
//! - **History.** While the node cannot publish (no connection, or the primary host offline)
//!   what it would have sent is kept, in order, up to `history_capacity` messages (the oldest
//!   dropped, counted, and said). After the next births the kept messages follow, each metric
//!   flagged `is_historical` with the time it was taken: a host files them as history and
//!   keeps the births' values as the live ones.
//! - **Commands.** NCMD `Node Control/Rebirth` true (by name or alias) publishes the births
//!   again (same `bdSeq`, seq from 0); one asked for within [`REBIRTH_MIN_INTERVAL_MS`] of
//!   the last births is answered once that interval is over, however many came (a flood of
//!   commands costs one birth a second, and no command goes unanswered).
//!   Other commands are refused in the log.

use std::collections::VecDeque;

use super::payload::{self, DataType, Metric, MetricValue, Payload};
use super::{
    all_null, component_metrics, robot_metrics, CellSnapshot, NodeIdentity, SparkplugTopics, Value,
    COMPONENT_METRICS, NODE_METRICS, ROBOT_METRICS,
};

/// How much a log line of the node matters (the shell maps it to its log).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum LogLevel {
    Info,
    Warn,
}

/// The metric a host sends (NCMD) to ask for the births again.
pub const REBIRTH_METRIC: &str = "Node Control/Rebirth";
/// Births again at most this often on command, ms.
pub const REBIRTH_MIN_INTERVAL_MS: u64 = 1000;
/// The log says coalesced rebirth commands at most this often, ms.
const COALESCED_LOG_INTERVAL_MS: u64 = 60_000;

/// The metric that ties an NBIRTH to its NDEATH.
pub const BDSEQ_METRIC: &str = "bdSeq";

/// How the node runs.
#[derive(Debug, Clone, PartialEq)]
pub struct NodeOptions {
    pub identity: NodeIdentity,
    /// The component names (config order) and whether the robot is watched: the devices.
    pub components: Vec<String>,
    pub robot: bool,
    /// Changed numbers of one device go out at most this often, ms.
    pub data_interval_ms: u64,
    /// Messages kept while the node cannot publish, at most.
    pub history_capacity: usize,
}

/// What the shell does for the node.
#[derive(Debug, Clone, PartialEq)]
pub enum NodeEffect {
    /// Publish on the Sparkplug connection (never retained). `at_least_once`: QoS 1 (NDEATH),
    /// else QoS 0 (births and data, as the specification asks).
    Publish {
        topic: String,
        payload: Vec<u8>,
        at_least_once: bool,
    },
    Subscribe {
        filter: String,
    },
    /// The connection's bdSeq was used by a birth: keep it, so the next start uses another.
    RememberBdSeq(u64),
    Log(LogLevel, String),
}

/// One metric slot of a device: its alias, its name, and what the host has been told.
#[derive(Debug, Clone)]
struct Slot {
    name: &'static str,
    alias: u64,
    /// The last value sent or kept for history.
    recorded: Option<Value>,
    /// The newest value (what a birth sends).
    current: Value,
}

#[derive(Debug, Clone)]
struct Device {
    /// None: the node itself.
    id: Option<String>,
    slots: Vec<Slot>,
    last_data_ms: Option<u64>,
}

/// A message the node could not send when it happened.
#[derive(Debug, Clone)]
struct Kept {
    device: usize,
    metrics: Vec<(usize, Value)>,
    ts_ms: u64,
}

/// The edge node (see the module docs).
#[derive(Debug)]
pub struct SparkplugNode {
    options: NodeOptions,
    topics: SparkplugTopics,
    /// Index 0: the node; then the components in order; then the robot.
    devices: Vec<Device>,
    connected: bool,
    /// Always true without a primary host.
    host_online: bool,
    born: bool,
    bd_seq: u64,
    /// The seq of the next message.
    next_seq: u8,
    kept: VecDeque<Kept>,
    kept_dropped: u64,
    /// When the last births went out, ms; rebirth commands coalesced since the last line.
    last_birth_ms: Option<u64>,
    /// A rebirth asked for too soon after the last births: done once the interval is over.
    rebirth_due: bool,
    coalesced: u64,
    coalesced_logged_ms: Option<u64>,
    effects: Vec<NodeEffect>,
}

/// The node's slots: bdSeq and the rebirth flag, then [`NODE_METRICS`] in order.
const BDSEQ_SLOT: usize = 0;
const REBIRTH_SLOT: usize = 1;
const STATE_SLOT: usize = 2;
const FAULT_SLOT: usize = 3;
const CALIBRATION_SLOT: usize = 4;
const CAMERA_MOVE_SLOT: usize = 5;
const EVENT_SLOT: usize = 6;
/// Node metrics whose change is news at once (the rest wait for the data interval).
const URGENT_NODE_METRICS: [&str; 4] = ["state", "fault", "calibration_id", "event"];
const URGENT_DEVICE_METRICS: [&str; 2] = ["status", "has_reference"];

impl SparkplugNode {
    pub fn new(options: NodeOptions) -> Result<SparkplugNode, String> {
        super::check_id("[sparkplug] group_id", &options.identity.group_id)?;
        super::check_id("[sparkplug] edge_node_id", &options.identity.edge_node_id)?;
        if let Some(h) = &options.identity.primary_host_id {
            super::check_id("[sparkplug] primary_host_id", h)?;
        }
        let mut next_alias = 1u64;
        let mut slots_of = |names: &[&'static str], values: &[Value]| -> Vec<Slot> {
            names
                .iter()
                .zip(values)
                .map(|(&name, current)| {
                    let alias = next_alias;
                    next_alias += 1;
                    Slot {
                        name,
                        alias,
                        recorded: None,
                        current: current.clone(),
                    }
                })
                .collect()
        };
        let names_of = |list: &[(&'static str, DataType)]| -> Vec<&'static str> {
            list.iter().map(|(n, _)| *n).collect()
        };
        let mut node_names = vec![BDSEQ_METRIC, REBIRTH_METRIC];
        node_names.extend(names_of(&NODE_METRICS));
        let mut node_values = vec![Value::UInt64(0), Value::Boolean(false)];
        node_values.extend(all_null(&NODE_METRICS));
        node_values[STATE_SLOT] = Value::Text("starting".into());
        node_values[CAMERA_MOVE_SLOT] = Value::Double(0.0);
        let mut devices = vec![Device {
            id: None,
            slots: slots_of(&node_names, &node_values),
            last_data_ms: None,
        }];
        let component_names = names_of(&COMPONENT_METRICS);
        let robot_names = names_of(&ROBOT_METRICS);
        let mut ids: Vec<String> = Vec::new();
        for name in &options.components {
            let id = super::device_id_of(name);
            ids.push(id.clone());
            devices.push(Device {
                id: Some(id),
                slots: slots_of(&component_names, &component_metrics(None)),
                last_data_ms: None,
            });
        }
        if options.robot {
            ids.push("robot".into());
            devices.push(Device {
                id: Some("robot".into()),
                slots: slots_of(&robot_names, &robot_metrics(None)),
                last_data_ms: None,
            });
        }
        for (i, id) in ids.iter().enumerate() {
            if ids[..i].contains(id) {
                return Err(format!(
                    "two Sparkplug devices would be named '{id}' (component names map to device ids \
                     with '/', '+', '#' replaced by '_'; 'robot' is the watched robot's): rename a component"
                ));
            }
        }
        let topics = SparkplugTopics::new(&options.identity);
        let host_online = options.identity.primary_host_id.is_none();
        Ok(SparkplugNode {
            options,
            topics,
            devices,
            connected: false,
            host_online,
            born: false,
            bd_seq: 0,
            next_seq: 0,
            kept: VecDeque::new(),
            kept_dropped: 0,
            last_birth_ms: None,
            rebirth_due: false,
            coalesced: 0,
            coalesced_logged_ms: None,
            effects: Vec::new(),
        })
    }

    /// The effects decided since the last call, in order.
    pub fn take_effects(&mut self) -> Vec<NodeEffect> {
        std::mem::take(&mut self.effects)
    }

    pub fn topics(&self) -> &SparkplugTopics {
        &self.topics
    }

    /// Whether births went out on this connection and data flows.
    pub fn is_born(&self) -> bool {
        self.born
    }

    /// Messages kept for after the outage.
    pub fn kept(&self) -> usize {
        self.kept.len()
    }

    /// The connection carrying `bd_seq` in its will was accepted.
    pub fn on_connected(&mut self, bd_seq: u64, now_ms: u64) {
        self.connected = true;
        self.born = false;
        self.bd_seq = bd_seq % 256;
        self.effects.push(NodeEffect::Subscribe {
            filter: self.topics.node("NCMD"),
        });
        match self.options.identity.primary_host_id.clone() {
            Some(host) => {
                // The host's retained STATE message answers the subscription; births wait for it.
                self.host_online = false;
                self.effects.push(NodeEffect::Subscribe {
                    filter: SparkplugTopics::host_state(&host),
                });
            }
            None => self.birth(now_ms),
        }
    }

    /// The connection is gone; the link reconnects by itself.
    pub fn on_disconnected(&mut self) {
        self.connected = false;
        self.born = false;
    }

    /// A message on one of the node's subscriptions (NCMD, the primary host's STATE).
    pub fn on_message(&mut self, topic: &str, bytes: &[u8], now_ms: u64) {
        if let Some(host) = &self.options.identity.primary_host_id {
            if topic == SparkplugTopics::host_state(host) {
                let host = host.clone();
                return self.on_host_state(&host, bytes, now_ms);
            }
        }
        if topic == self.topics.node("NCMD") {
            return self.on_command(bytes, now_ms);
        }
        self.log(
            LogLevel::Warn,
            format!("Sparkplug: a message on {topic} was not asked for; ignored"),
        );
    }

    fn on_host_state(&mut self, host: &str, bytes: &[u8], now_ms: u64) {
        // 3.0: {"online": bool, "timestamp": ms}, UTF-8 JSON.
        let online = serde_json::from_slice::<serde_json::Value>(bytes)
            .ok()
            .and_then(|v| v.get("online").and_then(serde_json::Value::as_bool));
        match online {
            None => self.log(
                LogLevel::Warn,
                format!(
                    "Sparkplug: the primary host's STATE on {} is not {{\"online\": true|false, \"timestamp\": ms}}: '{}'; ignored",
                    SparkplugTopics::host_state(host),
                    String::from_utf8_lossy(&bytes[..bytes.len().min(200)])
                ),
            ),
            Some(true) if !self.host_online => {
                self.host_online = true;
                self.log(LogLevel::Info, format!("Sparkplug: primary host '{host}' is online"));
                if self.connected {
                    self.birth(now_ms);
                }
            }
            Some(false) if self.host_online || self.born => {
                self.host_online = false;
                self.born = false;
                self.log(
                    LogLevel::Warn,
                    format!(
                        "Sparkplug: primary host '{host}' is offline: data is kept (at most {} messages) until it is back",
                        self.options.history_capacity
                    ),
                );
            }
            Some(_) => {}
        }
    }

    fn on_command(&mut self, bytes: &[u8], now_ms: u64) {
        let p = match payload::decode(bytes) {
            Ok(p) => p,
            Err(e) => return self.log(LogLevel::Warn, format!("Sparkplug NCMD refused: {e}")),
        };
        let rebirth_alias = self.devices[0].slots[REBIRTH_SLOT].alias;
        for m in &p.metrics {
            let is_rebirth = m.name.as_deref() == Some(REBIRTH_METRIC)
                || (m.name.is_none() && m.alias == Some(rebirth_alias));
            match (is_rebirth, &m.value) {
                (true, Some(MetricValue::Boolean(true))) => {
                    if !(self.connected && self.host_online) {
                        continue;
                    }
                    let recent = self
                        .last_birth_ms
                        .is_some_and(|t| now_ms.saturating_sub(t) < REBIRTH_MIN_INTERVAL_MS);
                    if recent {
                        self.rebirth_due = true;
                        self.coalesced += 1;
                        let due = self
                            .coalesced_logged_ms
                            .is_none_or(|t| now_ms.saturating_sub(t) >= COALESCED_LOG_INTERVAL_MS);
                        if due {
                            let line = format!(
"Sparkplug: {} rebirth command(s) within {REBIRTH_MIN_INTERVAL_MS} ms of the last births: one birth follows once that interval is over",
                                self.coalesced
                            );
                            self.log(LogLevel::Warn, line);
                            self.coalesced = 0;
                            self.coalesced_logged_ms = Some(now_ms);
                        }
                        continue;
                    }
                    self.log(LogLevel::Info, "Sparkplug: rebirth asked for (NCMD)".into());
                    self.birth(now_ms);
                }
                (true, _) => {}
                (false, _) => {
                    let name = m
                        .name
                        .clone()
                        .unwrap_or_else(|| format!("alias {}", m.alias.unwrap_or(0)));
                    self.log(
                        LogLevel::Warn,
                        format!("Sparkplug NCMD: '{name}' is not a command cellwatch takes (only '{REBIRTH_METRIC}'); ignored"),
                    );
                }
            }
        }
    }

    /// The cell now; what changed goes out (or is kept) by the rules in the module docs.
    pub fn update(&mut self, snapshot: &CellSnapshot, now_ms: u64) {
        // bdSeq, the rebirth flag, the camera's last move and the last event are the
        // session's and the events', not the snapshot's. Nothing here allocates unless a text
        // changed: the shell calls this after every step of the frame loop.
        let node = &mut self.devices[0].slots;
        node[STATE_SLOT].current.set_text(Some(snapshot.state));
        node[FAULT_SLOT].current.set_text(snapshot.fault.as_deref());
        node[CALIBRATION_SLOT]
            .current
            .set_text(snapshot.calibration_id.as_deref());
        for (i, state) in snapshot.components.iter().enumerate() {
            if i + 1 < self.devices.len() {
                self.set_current(i + 1, component_metrics(state.as_ref()));
            }
        }
        if let (true, Some(robot)) = (self.options.robot, &snapshot.robot) {
            let at = self.devices.len() - 1;
            self.set_current(at, robot_metrics(robot.as_ref()));
        }
        // A rebirth asked for too soon: now, with the newest values.
        let interval_over = self
            .last_birth_ms
            .is_none_or(|t| now_ms.saturating_sub(t) >= REBIRTH_MIN_INTERVAL_MS);
        if self.rebirth_due && interval_over && self.connected && self.host_online {
            self.log(LogLevel::Info, "Sparkplug: rebirth asked for (NCMD)".into());
            self.birth(now_ms);
        }
        for d in 0..self.devices.len() {
            self.report_changes(d, now_ms, now_ms);
        }
    }

    /// An event as `…/events` says it (its JSON), `kind` its type, `distance_mm` its
    /// displacement; each goes out as its own NDATA.
    pub fn on_event(&mut self, json: &str, kind: &str, distance_mm: f64, ts_ms: u64, now_ms: u64) {
        let node = &mut self.devices[0].slots;
        node[EVENT_SLOT].current = Value::Text(json.to_string().into());
        if kind == "camera_moved" {
            node[CAMERA_MOVE_SLOT].current = Value::Double(distance_mm);
        }
        self.report_changes(0, ts_ms.min(now_ms), now_ms);
    }

    /// A clean stop: the NDEATH (the will is not sent on a clean disconnect).
    pub fn stop(&mut self, now_ms: u64) {
        if self.connected {
            let payload = ndeath_payload(self.bd_seq, Some(now_ms));
            self.effects.push(NodeEffect::Publish {
                topic: self.topics.node("NDEATH"),
                payload,
                at_least_once: true,
            });
        }
        self.born = false;
    }

    /// A device's newest values; a value equal to the one held is left as it is.
    fn set_current<const N: usize>(&mut self, device: usize, values: [Value; N]) {
        for (slot, v) in self.devices[device].slots.iter_mut().zip(values) {
            if slot.current != v {
                slot.current = v;
            }
        }
    }

    fn can_publish(&self) -> bool {
        self.connected && self.host_online && self.born
    }

    /// Sends (or keeps) a device's changed metrics, when the rules say they are due.
    fn report_changes(&mut self, device: usize, ts_ms: u64, now_ms: u64) {
        let dev = &self.devices[device];
        let urgent_names: &[&str] = if device == 0 {
            &URGENT_NODE_METRICS
        } else {
            &URGENT_DEVICE_METRICS
        };
        // Counted in place: a frame whose numbers changed but are not due allocates nothing.
        let changed = |s: &&Slot| s.recorded.as_ref() != Some(&s.current);
        let mut changed_slots = dev.slots.iter().filter(changed).peekable();
        if changed_slots.peek().is_none() {
            return;
        }
        let urgent = changed_slots.any(|s| {
            urgent_names.contains(&s.name)
                || matches!(
                    (&s.recorded, &s.current),
                    (Some(Value::Null(_)), v) | (Some(v), Value::Null(_)) if !matches!(v, Value::Null(_))
                )
        });
        let due = dev
            .last_data_ms
            .is_none_or(|t| now_ms.saturating_sub(t) >= self.options.data_interval_ms);
        if !urgent && !due {
            return;
        }
        // Before the first births nothing was recorded: the births send it all.
        if dev.slots.iter().all(|s| s.recorded.is_none()) && !self.born {
            return;
        }
        let metrics: Vec<(usize, Value)> = dev
            .slots
            .iter()
            .enumerate()
            .filter(|(_, s)| changed(s))
            .map(|(i, s)| (i, s.current.clone()))
            .collect();
        let dev = &mut self.devices[device];
        for (i, v) in &metrics {
            dev.slots[*i].recorded = Some(v.clone());
        }
        dev.last_data_ms = Some(now_ms);
        if self.can_publish() {
            self.publish_data(device, &metrics, ts_ms, false);
        } else {
            self.keep(Kept {
                device,
                metrics,
                ts_ms,
            });
        }
    }

    fn keep(&mut self, kept: Kept) {
        if self.kept.len() >= self.options.history_capacity.max(1) {
            self.kept.pop_front();
            self.kept_dropped += 1;
            if self.kept_dropped == 1 || self.kept_dropped.is_multiple_of(1000) {
                self.log(
                    LogLevel::Warn,
                    format!(
                        "Sparkplug: {} message(s) kept for after the outage were dropped (the oldest; at most {} are kept)",
                        self.kept_dropped, self.options.history_capacity
                    ),
                );
            }
        }
        self.kept.push_back(kept);
    }

    /// NBIRTH, each DBIRTH, then what was kept, flagged historical.
    fn birth(&mut self, now_ms: u64) {
        self.born = true;
        self.last_birth_ms = Some(now_ms);
        self.rebirth_due = false;
        self.next_seq = 0;
        let bd = self.bd_seq;
        // bdSeq is a UInt64 metric (3.0), the same number as the connection's will.
        self.devices[0].slots[BDSEQ_SLOT].current = Value::UInt64(bd);
        for d in 0..self.devices.len() {
            let metrics: Vec<Metric> = self.devices[d]
                .slots
                .iter()
                .map(|s| {
                    let mut m = metric(s.alias, &s.current, now_ms, false);
                    m.name = Some(s.name.to_string());
                    m
                })
                .collect();
            let topic = match &self.devices[d].id {
                None => self.topics.node("NBIRTH"),
                Some(id) => self.topics.device("DBIRTH", id),
            };
            self.send(topic, now_ms, metrics);
            let dev = &mut self.devices[d];
            for s in &mut dev.slots {
                s.recorded = Some(s.current.clone());
            }
            dev.last_data_ms = Some(now_ms);
        }
        self.effects.push(NodeEffect::RememberBdSeq(bd));
        let kept: Vec<Kept> = self.kept.drain(..).collect();
        if !kept.is_empty() {
            self.log(
                LogLevel::Info,
                format!(
                    "Sparkplug: {} message(s) from the outage sent as history",
                    kept.len()
                ),
            );
        }
        for k in kept {
            self.publish_data(k.device, &k.metrics, k.ts_ms, true);
        }
    }

    fn publish_data(
        &mut self,
        device: usize,
        metrics: &[(usize, Value)],
        ts_ms: u64,
        historical: bool,
    ) {
        let dev = &self.devices[device];
        let list: Vec<Metric> = metrics
            .iter()
            .map(|(i, v)| metric(dev.slots[*i].alias, v, ts_ms, historical))
            .collect();
        let topic = match &dev.id {
            None => self.topics.node("NDATA"),
            Some(id) => self.topics.device("DDATA", id),
        };
        self.send(topic, ts_ms, list);
    }

    fn send(&mut self, topic: String, ts_ms: u64, metrics: Vec<Metric>) {
        let p = Payload {
            timestamp: Some(ts_ms),
            metrics,
            seq: Some(u64::from(self.next_seq)),
            uuid: None,
            body: None,
        };
        self.next_seq = self.next_seq.wrapping_add(1);
        self.effects.push(NodeEffect::Publish {
            topic,
            payload: payload::encode(&p),
            at_least_once: false,
        });
    }

    fn log(&mut self, level: LogLevel, line: String) {
        self.effects.push(NodeEffect::Log(level, line));
    }
}

/// A metric with its alias (the caller adds the name in births).
fn metric(alias: u64, value: &Value, ts_ms: u64, historical: bool) -> Metric {
    let (datatype, value, is_null) = match value {
        Value::Double(v) => (DataType::Double, Some(MetricValue::Double(*v)), None),
        Value::Boolean(v) => (DataType::Boolean, Some(MetricValue::Boolean(*v)), None),
        Value::Text(t) => (
            DataType::String,
            Some(MetricValue::String(t.to_string())),
            None,
        ),
        Value::UInt32(v) => (DataType::UInt32, Some(MetricValue::Int(*v)), None),
        Value::UInt64(v) => (DataType::UInt64, Some(MetricValue::Long(*v)), None),
        Value::Null(t) => (*t, None, Some(true)),
    };
    Metric {
        name: None,
        alias: Some(alias),
        timestamp: Some(ts_ms),
        datatype: Some(datatype as u32),
        is_historical: historical.then_some(true),
        is_transient: None,
        is_null,
        value,
    }
}

/// The NDEATH payload of a connection: its `bdSeq` (UInt64), by name. The will is fixed when
/// the connection is made, so it carries no timestamp unless `now_ms` is given (a clean stop).
pub fn ndeath_payload(bd_seq: u64, now_ms: Option<u64>) -> Vec<u8> {
    payload::encode(&Payload {
        timestamp: now_ms,
        metrics: vec![Metric {
            name: Some(BDSEQ_METRIC.into()),
            alias: None,
            timestamp: now_ms,
            datatype: Some(DataType::UInt64 as u32),
            is_historical: None,
            is_transient: None,
            is_null: None,
            value: Some(MetricValue::Long(bd_seq % 256)),
        }],
        seq: None,
        uuid: None,
        body: None,
    })
}

#[cfg(test)]
#[path = "node_tests.rs"]
mod tests;
