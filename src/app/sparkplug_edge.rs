//! The Sparkplug B edge node's shell: its own MQTT connection (a connection has one will, and
//! this one's is the NDEATH), the `bdSeq` kept in the state directory, and the node's effects
//! carried out. Every rule is `crate::sparkplug::node`'s; this room does IO and logs.
//!
//! `bdSeq` is kept (`STATE_DIR/sparkplug-bdseq`, the last one a birth used) so a restarted box
//! starts with the next number: the broker may publish the old process's will after the new
//! births, and a host must be able to tell that NDEATH is stale by its `bdSeq`.
//!
//! Must not touch: the rules (births, seq, history), rumqttc types.

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Duration;

use crate::appliance::{ApplianceCore, LinkEvent};
use crate::config::run::RunConfig;
use crate::config::sparkplug::SparkplugConfig;
use crate::mqtt::link::{LinkOptions, MqttLink, Will};
use crate::sparkplug::node::{ndeath_payload, LogLevel, NodeEffect, NodeOptions, SparkplugNode};
use crate::sparkplug::{CellSnapshot, NodeIdentity, SparkplugTopics};

/// The file of the last `bdSeq` used, in the state directory.
pub const BDSEQ_FILE: &str = "sparkplug-bdseq";

/// The node and its connection.
pub struct SparkplugEdge {
    node: SparkplugNode,
    link: MqttLink,
    /// `bdSeq` of the link's CONNECT number 0.
    first_bd_seq: u64,
    bd_seq_file: PathBuf,
    /// Refused publishes since the last line said so (a full queue is said once, not per message).
    refused: u64,
    /// The cell as last handed to the node, refilled in place by [`SparkplugEdge::update`].
    snapshot: CellSnapshot,
}

impl std::fmt::Debug for SparkplugEdge {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("SparkplugEdge")
            .field("url", &self.link.url())
            .finish()
    }
}

fn ms(unix_s: f64) -> u64 {
    if unix_s.is_finite() && unix_s > 0.0 {
        (unix_s * 1000.0).round() as u64
    } else {
        0
    }
}

/// The `bdSeq` the next start uses: one more than the stored one (0 without a readable file;
/// an unreadable one is said).
fn next_bd_seq(path: &Path) -> u64 {
    match std::fs::read_to_string(path) {
        Ok(text) => match text.trim().parse::<u64>() {
            Ok(n) if n <= 255 => (n + 1) % 256,
            _ => {
                tracing::warn!(
                    "{}: '{}' is not a bdSeq (0..=255); starting from 0",
                    path.display(),
                    text.trim().escape_debug()
                );
                0
            }
        },
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => 0,
        Err(e) => {
            tracing::warn!("{}: {e}; bdSeq starts from 0", path.display());
            0
        }
    }
}

impl SparkplugEdge {
    /// Starts the node's connection: the `[mqtt]` link's options (`base`: broker, credentials,
    /// TLS) with the `[sparkplug]` broker if one is named, the client id `<id>-sparkplug` and
    /// the NDEATH as will.
    pub fn start(
        config: &RunConfig,
        sp: &SparkplugConfig,
        base: &LinkOptions,
    ) -> Result<SparkplugEdge, String> {
        let identity = NodeIdentity {
            group_id: sp.group_id.clone(),
            edge_node_id: sp.edge_node_id.clone(),
            primary_host_id: sp.primary_host_id.clone(),
        };
        let node = SparkplugNode::new(NodeOptions {
            identity: identity.clone(),
            components: config
                .components
                .iter()
                .map(|c| c.spec.name.clone())
                .collect(),
            robot: config.robot.is_some(),
            data_interval_ms: (sp.data_interval_s * 1000.0).round() as u64,
            history_capacity: sp.history,
        })?;
        let bd_seq_file = config.state_dir.join(BDSEQ_FILE);
        let first_bd_seq = next_bd_seq(&bd_seq_file);
        let topic = SparkplugTopics::new(&identity).node("NDEATH");
        let mut opts = base.clone();
        if let Some(url) = &sp.url {
            opts.url = url.clone();
        }
        opts.client_id = format!("{}-sparkplug", base.client_id);
        opts.last_will = Some(Will {
            topic,
            payload: Arc::new(move |n| ndeath_payload((first_bd_seq + n) % 256, None)),
            retain: false,
        });
        opts.drop_unsent_on_disconnect = true;
        // After an outage the births and everything kept go out at once: the queue holds them.
        opts.queue = base.queue.max(1024) + sp.history;
        let link = MqttLink::start(opts).map_err(|e| format!("[sparkplug]: {e}"))?;
        Ok(SparkplugEdge {
            node,
            link,
            first_bd_seq,
            bd_seq_file,
            refused: 0,
            snapshot: CellSnapshot::default(),
        })
    }

    /// The cell as the core sees it now. Called after every step of the frame loop: the
    /// snapshot is refilled in place and the node compares before it copies, so a steady
    /// frame allocates nothing (tests/it/steady_state.rs counts it).
    pub fn update(&mut self, core: &ApplianceCore, unix_s: f64) {
        let (state, fault) = core.state();
        let cell = &mut self.snapshot;
        cell.state = state;
        cell.fault = fault;
        let calibration_id = core.calibration().map(|c| c.id.as_str());
        if cell.calibration_id.as_deref() != calibration_id {
            cell.calibration_id = calibration_id.map(str::to_string);
        }
        cell.components.clear();
        cell.components.extend(core.component_figures());
        cell.robot = core.robot_figures();
        self.node.update(&self.snapshot, ms(unix_s));
        self.carry_out();
    }

    /// An event as `…/events` carries it.
    pub fn on_event(&mut self, payload: &[u8], unix_s: f64) {
        let json = String::from_utf8_lossy(payload);
        let value: serde_json::Value = serde_json::from_str(&json).unwrap_or_default();
        let kind = value.get("type").and_then(|v| v.as_str()).unwrap_or("");
        let distance_mm = value
            .get("distance_mm")
            .and_then(|v| v.as_f64())
            .unwrap_or(0.0);
        let ts_ms = value
            .get("ts")
            .and_then(|v| v.as_str())
            .and_then(|t| humantime::parse_rfc3339(t).ok())
            .and_then(|t| t.duration_since(std::time::UNIX_EPOCH).ok())
            .map_or(ms(unix_s), |d| d.as_millis() as u64);
        self.node
            .on_event(&json, kind, distance_mm, ts_ms, ms(unix_s));
        self.carry_out();
    }

    /// What the connection reported, at most `max` events.
    pub fn service(&mut self, unix_s: f64, max: usize) {
        for _ in 0..max {
            let Some(event) = self.link.poll(Duration::ZERO) else {
                break;
            };
            match event {
                LinkEvent::Connected => {
                    let bd_seq = (self.first_bd_seq + self.link.connection_number()) % 256;
                    tracing::info!(
                        "Sparkplug: connected to {} (bdSeq {bd_seq})",
                        self.link.url()
                    );
                    self.node.on_connected(bd_seq, ms(unix_s));
                }
                LinkEvent::Disconnected { reason } => {
                    if self.node.is_born() {
                        tracing::warn!("Sparkplug connection lost: {reason}; reconnecting");
                    }
                    self.node.on_disconnected();
                }
                LinkEvent::Message { topic, payload, .. } => {
                    self.node.on_message(&topic, &payload, ms(unix_s))
                }
                LinkEvent::Sent { .. } | LinkEvent::Acked { .. } => {}
            }
            self.carry_out();
        }
    }

    /// The NDEATH, then the connection closes.
    pub fn stop(mut self, unix_s: f64) {
        self.node.stop(ms(unix_s));
        self.carry_out();
        self.link.stop(Duration::from_secs(2));
    }

    fn carry_out(&mut self) {
        for effect in self.node.take_effects() {
            match effect {
                NodeEffect::Publish {
                    topic,
                    payload,
                    at_least_once,
                } => {
                    if let Err(e) = self.link.publish(&topic, &payload, at_least_once, false) {
                        self.refused += 1;
                        if self.refused == 1 || self.refused.is_multiple_of(1000) {
                            tracing::warn!("Sparkplug: {e} ({} message(s) refused)", self.refused);
                        }
                    } else {
                        self.refused = 0;
                    }
                }
                NodeEffect::Subscribe { filter } => {
                    if let Err(e) = self.link.subscribe(&filter) {
                        tracing::warn!("Sparkplug: cannot subscribe to {filter}: {e}");
                    }
                }
                NodeEffect::RememberBdSeq(n) => {
                    let text = format!("{n}\n");
                    if let Err(e) = crate::store::atomic_file::write_atomically(
                        &self.bd_seq_file,
                        text.as_bytes(),
                    ) {
                        tracing::warn!(
                            "{}: {e}; after a restart bdSeq may repeat",
                            self.bd_seq_file.display()
                        );
                    }
                }
                NodeEffect::Log(LogLevel::Info, line) => tracing::info!("{line}"),
                NodeEffect::Log(LogLevel::Warn, line) => tracing::warn!("{line}"),
            }
        }
    }
}
