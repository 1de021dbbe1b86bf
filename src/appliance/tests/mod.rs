//! The appliance core's unit tests: every decision without a broker or a file. The harness
//! plays the shell: it records the effects, hands publishes to a pretend link (which numbers
//! and acknowledges them only when a test says so), keeps what the core asked to store, and
//! answers what the core must know. A small virtual cell gives the monitor its views.

mod events;
mod recalibration;
mod requests;

use std::collections::BTreeMap;

use nalgebra::{Translation3, UnitQuaternion, Vector3};
use serde_json::Value;

use super::*;
use crate::geometry::Pose;
use crate::monitor::View;
use crate::protocol::recalibration::Action as RecalibrationAction;

pub(super) const FPS: f64 = 10.0;
pub(super) const T0_UNIX_S: f64 = 1_765_630_000.0;
/// The outbox epoch of every harness that is not given one: ids are `cell-a-0000beef-<n>`.
pub(super) const EPOCH: &str = "0000beef";

pub(super) fn pose(x: f64, y: f64, z: f64) -> Pose {
    Pose::from_parts(Translation3::new(x, y, z), UnitQuaternion::identity())
}

/// A camera, a world rig and two components (fixture-a, pallet), seen with a little
/// deterministic jitter (±0.05 mm).
pub(super) struct Cell {
    pub camera_from_world: Pose,
    pub world_from_component: Vec<Pose>,
    /// Components hidden from the camera (an arm in front).
    pub hidden: Vec<bool>,
    pub world_hidden: bool,
    /// A slow wander of every view along x, mm amplitude (a 3 s period: the 1 s filter does
    /// not average it out, as it does the jitter's 21-frame cycle).
    pub wander_mm: f64,
    k: u64,
    views: Vec<Option<Pose>>,
}

impl Cell {
    pub fn new() -> Cell {
        Cell {
            camera_from_world: Pose::from_parts(
                Translation3::new(20.0, -10.0, 1200.0),
                UnitQuaternion::from_euler_angles(3.0, 0.1, 0.2),
            ),
            world_from_component: vec![pose(300.0, 0.0, 0.0), pose(-250.0, 200.0, 20.0)],
            hidden: vec![false, false],
            world_hidden: false,
            wander_mm: 0.0,
            k: 0,
            views: Vec::new(),
        }
    }

    fn view(&mut self) -> View<'_> {
        self.k += 1;
        let j = 0.05 * (((self.k * 7919) % 21) as f64 / 10.0 - 1.0);
        let wander = pose(
            self.wander_mm * (self.k as f64 * std::f64::consts::TAU / 30.0).sin(),
            0.0,
            0.0,
        );
        let jitter = Pose::from_parts(
            Translation3::new(j, -j, 0.5 * j),
            UnitQuaternion::from_scaled_axis(Vector3::new(0.0, 0.0, j * 1e-4)),
        );
        self.views = self
            .world_from_component
            .iter()
            .zip(&self.hidden)
            .map(|(w, hidden)| (!hidden).then(|| self.camera_from_world * wander * w * jitter))
            .collect();
        View {
            camera_from_world: (!self.world_hidden).then(|| jitter * self.camera_from_world),
            camera_from_component: &self.views,
        }
    }
}

pub(super) fn options(commands: bool) -> ApplianceOptions {
    let components = ["fixture-a", "pallet"]
        .iter()
        .map(|n| ComponentSpec {
            name: n.to_string(),
            threshold_mm: 1.5,
            threshold_deg: 0.5,
        })
        .collect();
    ApplianceOptions {
        commands,
        discovery_prefix: Some("homeassistant".into()),
        state_interval_s: 10.0,
        ..ApplianceOptions::new("cell-a", "cellwatch", components)
    }
}

/// What the tests read of a message the pretend link took.
impl Publish {
    pub fn json(&self) -> Value {
        serde_json::from_slice(&self.payload).unwrap_or(Value::Null)
    }
}

/// The core with a pretend shell around it.
pub(super) struct Harness {
    pub core: ApplianceCore,
    pub cell: Cell,
    /// Frames stepped so far (the clocks follow them at [`FPS`]).
    pub frame: u64,
    /// Every effect, in order.
    pub effects: Vec<Effect>,
    pub published: Vec<Publish>,
    /// The pretend outbox and stores.
    pub outbox: BTreeMap<u64, Vec<u8>>,
    pub layouts: Vec<StoredLayout>,
    pub calibrations: Vec<CalibrationRecord>,
    pub robot_actions: Vec<RecalibrationAction>,
    pub subscriptions: Vec<String>,
    /// The list of seen signed requests the core last asked to keep.
    pub seen_requests: Vec<crate::publish::requests::SeenRequest>,
    /// Make the next stores fail (a full disk).
    pub outbox_fails: bool,
    pub layout_fails: bool,
    pub calibration_fails: bool,
    /// The link refuses publishes (its queue is full).
    pub link_refuses: bool,
    /// Publishes handed to the link, not yet reported sent.
    unsent: usize,
    next_packet_id: u16,
    /// Sent QoS 1 publishes by packet id, not yet acknowledged.
    pub unacked: Vec<u16>,
}

impl Harness {
    pub fn new(options: ApplianceOptions) -> Harness {
        Harness::restored(options, Restored::default(), None)
    }

    pub fn restored(
        options: ApplianceOptions,
        mut restored: Restored,
        auth: Option<CommandAuth>,
    ) -> Harness {
        if restored.event_epoch.is_empty() {
            restored.event_epoch = EPOCH.into();
        }
        let core = ApplianceCore::new(options, auth, restored).unwrap();
        let mut h = Harness {
            core,
            cell: Cell::new(),
            frame: 0,
            effects: Vec::new(),
            published: Vec::new(),
            outbox: BTreeMap::new(),
            layouts: Vec::new(),
            calibrations: Vec::new(),
            robot_actions: Vec::new(),
            subscriptions: Vec::new(),
            seen_requests: Vec::new(),
            outbox_fails: false,
            layout_fails: false,
            calibration_fails: false,
            link_refuses: false,
            unsent: 0,
            next_packet_id: 1,
            unacked: Vec::new(),
        };
        h.apply();
        h
    }

    pub fn now(&self) -> Now {
        let t = self.frame as f64 / FPS;
        Now {
            monitor_s: t,
            unix_s: T0_UNIX_S + t,
        }
    }

    /// Carries out the core's effects as a shell would.
    pub fn apply(&mut self) {
        loop {
            let mut batch = Vec::new();
            self.core.take_effects(&mut batch);
            if batch.is_empty() {
                return;
            }
            for effect in batch {
                self.effects.push(effect.clone());
                match effect {
                    Effect::Publish(p) => {
                        if self.link_refuses {
                            self.core
                                .on_submit_refused(&p.topic, "the queue is full".into());
                            continue;
                        }
                        self.unsent += 1;
                        self.core.on_submitted(p.outbox_seq);
                        self.published.push(p);
                    }
                    Effect::Subscribe { filter } => self.subscriptions.push(filter),
                    Effect::StoreEvent { seq, payload, .. } => {
                        if self.outbox_fails {
                            self.core
                                .event_not_stored(seq, "No space left on device".into());
                        } else {
                            self.outbox.insert(seq, payload);
                            self.core.store_ok(StoreKind::Outbox);
                        }
                    }
                    Effect::RemoveEvent { seq } => {
                        self.outbox.remove(&seq);
                    }
                    Effect::StoreLayout(layout) => {
                        if self.layout_fails {
                            self.core
                                .store_failed(StoreKind::Layout, "No space left on device".into());
                        } else {
                            self.layouts.push(layout);
                            self.core.store_ok(StoreKind::Layout);
                        }
                    }
                    Effect::StoreCalibration(record) => {
                        let result = if self.calibration_fails {
                            Err("No space left on device".to_string())
                        } else {
                            self.calibrations.push(record);
                            Ok(self.calibrations.len() as u64)
                        };
                        self.core.calibration_stored(result).unwrap();
                    }
                    Effect::StoreSeenRequests(seen) => self.seen_requests = seen,
                    Effect::Robot(action) => self.robot_actions.push(action),
                    Effect::Log(..) => {}
                }
            }
        }
    }

    /// Whether a log line holding `text` was asked for.
    pub fn logs_contain(&self, text: &str) -> bool {
        self.effects
            .iter()
            .any(|e| matches!(e, Effect::Log(_, line) if line.contains(text)))
    }

    pub fn connect(&mut self) {
        let now = self.now();
        self.core.on_link_event(now, LinkEvent::Connected).unwrap();
        self.apply();
    }

    pub fn disconnect(&mut self) {
        let now = self.now();
        self.core
            .on_link_event(
                now,
                LinkEvent::Disconnected {
                    reason: "connection refused".into(),
                },
            )
            .unwrap();
        self.unsent = 0;
        self.unacked.clear();
        self.apply();
    }

    /// The link reports every submitted publish sent (QoS 1 ones get packet ids).
    pub fn link_sends(&mut self) {
        let now = self.now();
        let start = self.published.len() - self.unsent;
        for k in start..self.published.len() {
            let packet_id = if self.published[k].qos == Qos::AtLeastOnce {
                let id = self.next_packet_id;
                self.next_packet_id = self.next_packet_id.wrapping_add(1).max(1);
                self.unacked.push(id);
                id
            } else {
                0
            };
            self.core
                .on_link_event(now, LinkEvent::Sent { packet_id })
                .unwrap();
        }
        self.unsent = 0;
        self.apply();
    }

    /// The broker acknowledges every sent QoS 1 publish.
    pub fn broker_acks(&mut self) {
        self.link_sends();
        let now = self.now();
        for packet_id in std::mem::take(&mut self.unacked) {
            self.core
                .on_link_event(now, LinkEvent::Acked { packet_id })
                .unwrap();
        }
        self.apply();
    }

    /// `n` frames; `change(frame, cell)` runs before each.
    pub fn frames(&mut self, n: u64, mut change: impl FnMut(u64, &mut Cell)) {
        for _ in 0..n {
            change(self.frame, &mut self.cell);
            let now = self.now();
            let view = self.cell.view();
            self.core.on_frame(now, &view).unwrap();
            self.apply();
            self.frame += 1;
        }
    }

    /// Frames until the references are established (3 s).
    pub fn establish(&mut self) {
        self.frames(30, |_, _| {});
        assert_eq!(
            self.event_types(),
            [
                "reference_established:fixture-a",
                "reference_established:pallet"
            ]
        );
    }

    /// A message on `…/request/<command>`.
    pub fn request(&mut self, command: &str, payload: &str, retained: bool) {
        let now = self.now();
        self.core
            .on_link_event(
                now,
                LinkEvent::Message {
                    topic: format!("cellwatch/cell-a/request/{command}"),
                    payload: payload.as_bytes().to_vec(),
                    retained,
                },
            )
            .unwrap();
        self.apply();
    }

    /// The responses on `…/response/<command>` so far.
    pub fn responses(&self, command: &str) -> Vec<Value> {
        let topic = format!("cellwatch/cell-a/response/{command}");
        self.published
            .iter()
            .filter(|p| p.topic == topic)
            .map(Publish::json)
            .collect()
    }

    /// The last response on `…/response/<command>`.
    pub fn response(&self, command: &str) -> Value {
        self.responses(command)
            .pop()
            .unwrap_or_else(|| panic!("no response on {command}"))
    }

    /// Every event published, in order (resends included).
    pub fn events(&self) -> Vec<Value> {
        self.published
            .iter()
            .filter(|p| p.topic == "cellwatch/cell-a/events")
            .map(Publish::json)
            .collect()
    }

    /// `type:component` of every event published.
    pub fn event_types(&self) -> Vec<String> {
        self.events()
            .iter()
            .map(|e| match e["component"].as_str() {
                Some(c) => format!("{}:{c}", e["type"].as_str().unwrap_or("?")),
                None => e["type"].as_str().unwrap_or("?").to_string(),
            })
            .collect()
    }

    /// The last payload published on `topic`.
    pub fn last_on(&self, topic: &str) -> Option<&Publish> {
        self.published.iter().rev().find(|p| p.topic == topic)
    }

    /// The last state published for component `name`.
    pub fn component_state(&self, name: &str) -> Value {
        self.last_on(&format!("cellwatch/cell-a/component/{name}/state"))
            .unwrap_or_else(|| panic!("no state of {name} published"))
            .json()
    }

    /// The index in `effects` of the first effect `pick` matches.
    pub fn effect_index(&self, pick: impl Fn(&Effect) -> bool) -> Option<usize> {
        self.effects.iter().position(pick)
    }
}

/// A calibration result as `cellwatch calibrate --json` prints it, with the base at `x_mm`.
pub(super) fn calibration(x_mm: f64, source: &str, sha: Option<&str>) -> CalibrationRecord {
    let result = serde_json::json!({
        "model": "rigid",
        "usable": true,
        "rms_mm": 0.05,
        "base": {"translation_mm": [x_mm, 554.9, -461.2],
                 "rotation": [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]},
        "tool": {"translation_mm": [-0.9, 0.3, 67.2]}
    });
    CalibrationRecord::new(
        result,
        "2026-12-13T12:00:00Z".into(),
        source.into(),
        sha.map(str::to_string),
    )
    .unwrap()
}
