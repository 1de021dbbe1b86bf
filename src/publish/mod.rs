//! What the appliance says on MQTT and what it accepts, as data: the topic names, the payload
//! types (serde), Home Assistant discovery, and the parsing and authentication of command
//! requests. No rumqttc type and no IO here (the `mqtt` room sends the bytes); times come in as
//! Unix seconds.
//!
//! The contract is interfaces.md's MQTT table (prefix `cellwatch/<device_id>`): `available`,
//! `info`, `state`, `component/<name>/state`, `robot/state`, `calibration`, `events`, `stats`,
//! and `request/<cmd>` answered on `response/<cmd>`. Extensions over that table: component
//! states also carry `noise_mm` and `noise_deg` (the measured noise of one view, so a user can
//! see the margin to the thresholds) and `has_reference`; events carry `offset_mm`.

pub mod discovery;
pub mod requests;

use serde::{Deserialize, Serialize};

use crate::monitor::robot_watch::RobotState;
use crate::monitor::{ComponentState, MonitorEvent};

/// The topics of one device: `<prefix>/<device_id>/...`.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Topics {
    base: String,
}

impl Topics {
    pub fn new(prefix: &str, device_id: &str) -> Topics {
        Topics {
            base: format!("{}/{device_id}", prefix.trim_end_matches('/')),
        }
    }

    pub fn base(&self) -> &str {
        &self.base
    }
    pub fn available(&self) -> String {
        format!("{}/available", self.base)
    }
    pub fn info(&self) -> String {
        format!("{}/info", self.base)
    }
    pub fn state(&self) -> String {
        format!("{}/state", self.base)
    }
    pub fn component_state(&self, name: &str) -> String {
        format!("{}/component/{name}/state", self.base)
    }
    pub fn robot_state(&self) -> String {
        format!("{}/robot/state", self.base)
    }
    pub fn calibration(&self) -> String {
        format!("{}/calibration", self.base)
    }
    pub fn events(&self) -> String {
        format!("{}/events", self.base)
    }
    pub fn stats(&self) -> String {
        format!("{}/stats", self.base)
    }
    /// The subscription for every command.
    pub fn requests(&self) -> String {
        format!("{}/request/+", self.base)
    }
    pub fn response(&self, command: &str) -> String {
        format!("{}/response/{command}", self.base)
    }
    /// The command of a request topic, if it is one of this device's.
    pub fn command_of<'a>(&self, topic: &'a str) -> Option<&'a str> {
        let rest = topic.strip_prefix(&self.base)?.strip_prefix("/request/")?;
        (!rest.is_empty() && !rest.contains('/')).then_some(rest)
    }
}

/// A time as RFC 3339 UTC with milliseconds, from Unix seconds (clamped to the epoch).
pub fn rfc3339(unix_s: f64) -> String {
    let d = std::time::Duration::from_secs_f64(if unix_s.is_finite() {
        unix_s.max(0.0)
    } else {
        0.0
    });
    humantime::format_rfc3339_millis(std::time::UNIX_EPOCH + d).to_string()
}

/// `…/state`: the appliance as a whole.
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct StatePayload {
    /// `starting | running | calibrating | fault`.
    pub state: &'static str,
    /// What is wrong, in words, in the `fault` state.
    pub fault: Option<String>,
    pub ts: String,
}

/// A component's figures as `…/component/<name>/state` says them (rounded to 0.1 µm and
/// 0.0001°), without the note and the time. `Copy`: the Sparkplug devices take them every
/// frame without allocating.
#[derive(Debug, Clone, Copy, Serialize, PartialEq)]
pub struct ComponentFigures {
    pub status: &'static str,
    pub offset_mm: [f64; 3],
    pub distance_mm: f64,
    pub angle_deg: f64,
    pub noise_mm: f64,
    pub noise_deg: f64,
    /// The smallest move its views can tell (`crate::monitor::min_detectable`); null until its
    /// noise is measured and while it is not seen.
    pub min_detectable_mm: Option<f64>,
    pub min_detectable_deg: Option<f64>,
    pub threshold_mm: f64,
    pub threshold_deg: f64,
    pub has_reference: bool,
}

impl ComponentFigures {
    pub fn new(state: &ComponentState, threshold_mm: f64, threshold_deg: f64) -> Self {
        let r = |v: f64| (v * 1e4).round() / 1e4;
        ComponentFigures {
            status: state.status.as_str(),
            offset_mm: state.offset_mm.map(r),
            distance_mm: r(state.distance_mm),
            angle_deg: r(state.angle_deg),
            noise_mm: r(state.noise_mm),
            noise_deg: r(state.noise_deg),
            min_detectable_mm: state.min_detectable_mm.map(r),
            min_detectable_deg: state.min_detectable_deg.map(r),
            threshold_mm,
            threshold_deg,
            has_reference: state.has_reference,
        }
    }
}

/// `…/component/<name>/state`: the figures, then the note and the time.
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct ComponentStatePayload {
    #[serde(flatten)]
    pub figures: ComponentFigures,
    /// Why the component has no reference yet once it has been in view long enough to have
    /// one, or why its threshold gives false alarms (absent otherwise).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub note: Option<String>,
    pub ts: String,
}

impl ComponentStatePayload {
    pub fn new(state: &ComponentState, threshold_mm: f64, threshold_deg: f64, unix_s: f64) -> Self {
        ComponentStatePayload {
            figures: ComponentFigures::new(state, threshold_mm, threshold_deg),
            note: None,
            ts: rfc3339(unix_s),
        }
    }
}

/// `…/robot/state`'s figures: the robot base watched like a component
/// (`crate::monitor::robot_watch`): `ok | moved`, the base shift solved from the recent still
/// stops, the noise of one stop's tool position beside the thresholds. `Copy`, like
/// [`ComponentFigures`].
#[derive(Debug, Clone, Copy, Serialize, PartialEq)]
pub struct RobotFigures {
    pub status: &'static str,
    pub offset_mm: [f64; 3],
    pub distance_mm: f64,
    pub angle_deg: f64,
    pub noise_mm: f64,
    pub threshold_mm: f64,
    pub threshold_deg: f64,
    /// Still stops the shift is solved from.
    pub stops: usize,
}

impl RobotFigures {
    pub fn new(state: &RobotState, threshold_mm: f64, threshold_deg: f64) -> Self {
        let r = |v: f64| (v * 1e4).round() / 1e4;
        RobotFigures {
            status: if state.moved { "moved" } else { "ok" },
            offset_mm: state.offset_mm.map(r),
            distance_mm: r(state.distance_mm),
            angle_deg: r(state.angle_deg),
            noise_mm: r(state.noise_mm),
            threshold_mm,
            threshold_deg,
            stops: state.stops,
        }
    }
}

/// `…/robot/state` (retained): the figures and the time.
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct RobotStatePayload {
    #[serde(flatten)]
    pub figures: RobotFigures,
    pub ts: String,
}

impl RobotStatePayload {
    pub fn new(state: &RobotState, threshold_mm: f64, threshold_deg: f64, unix_s: f64) -> Self {
        RobotStatePayload {
            figures: RobotFigures::new(state, threshold_mm, threshold_deg),
            ts: rfc3339(unix_s),
        }
    }
}

/// `…/events`: one event, with an id that is unique and stable across resends.
#[derive(Debug, Clone, Serialize, serde::Deserialize, PartialEq)]
pub struct EventPayload {
    pub id: String,
    #[serde(rename = "type")]
    pub kind: String,
    pub component: Option<String>,
    pub distance_mm: f64,
    pub angle_deg: f64,
    pub offset_mm: [f64; 3],
    pub ts: String,
    /// Why, for `recalibration_failed` (extension).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub reason: Option<String>,
    /// The components an event concerns beyond `component` (extension): those a
    /// recalibration rebaselined, the alarms an `acknowledged` acknowledged.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub components: Option<Vec<String>>,
    /// For `recalibrated` with a robot (extension): the calibration now in force against the
    /// one before it ([`CalibrationChange`]).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub calibration: Option<CalibrationChange>,
}

/// What a field recalibration changed: the new calibration's id, the one it replaced, and how
/// far the base (world_from_base) and the tool (flange_from_tool) moved between the two.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct CalibrationChange {
    pub id: String,
    pub previous_id: Option<String>,
    pub base_change_mm: Option<f64>,
    pub base_change_deg: Option<f64>,
    pub tool_change_mm: Option<f64>,
    pub tool_change_deg: Option<f64>,
    /// The new calibration's held-out rms, mm, when it has one.
    pub held_out_rms_mm: Option<f64>,
}

impl EventPayload {
    /// The payload of a monitor event; `component` is its name (None for layout events).
    pub fn from_monitor(
        id: String,
        event: &MonitorEvent,
        component: Option<&str>,
        unix_s: f64,
    ) -> Self {
        let r = |v: f64| (v * 1e4).round() / 1e4;
        EventPayload {
            id,
            kind: event.kind.as_str().to_string(),
            component: component.map(str::to_string),
            distance_mm: r(event.distance_mm),
            angle_deg: r(event.angle_deg),
            offset_mm: event.offset_mm.map(r),
            ts: rfc3339(unix_s),
            reason: None,
            components: None,
            calibration: None,
        }
    }

    /// `robot_moved` or `returned` (component `robot`) with the base shift.
    pub fn from_robot(id: String, moved: bool, state: &RobotState, unix_s: f64) -> Self {
        let r = |v: f64| (v * 1e4).round() / 1e4;
        EventPayload {
            id,
            kind: if moved { "robot_moved" } else { "returned" }.to_string(),
            component: Some("robot".into()),
            distance_mm: r(state.distance_mm),
            angle_deg: r(state.angle_deg),
            offset_mm: state.offset_mm.map(r),
            ts: rfc3339(unix_s),
            reason: None,
            components: None,
            calibration: None,
        }
    }

    /// An event that is not the monitor's (acknowledged, recalibrated, ...).
    pub fn other(id: String, kind: &str, component: Option<&str>, unix_s: f64) -> Self {
        EventPayload {
            id,
            kind: kind.to_string(),
            component: component.map(str::to_string),
            distance_mm: 0.0,
            angle_deg: 0.0,
            offset_mm: [0.0; 3],
            ts: rfc3339(unix_s),
            reason: None,
            components: None,
            calibration: None,
        }
    }
}

/// `…/info` (retained).
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct InfoPayload {
    pub version: &'static str,
    pub device_id: String,
    /// SHA-256 of the config file's bytes (hex), so a fleet can tell configs apart.
    pub config_hash: String,
    pub calibration_id: Option<String>,
    pub calibration_ts: Option<String>,
    pub components: Vec<String>,
}

/// Frame latency figures, ms.
#[derive(Debug, Clone, Copy, Serialize, PartialEq)]
pub struct LatencyMs {
    pub min: f64,
    pub avg: f64,
    pub max: f64,
}

/// `…/stats` (not retained, QoS 0).
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct StatsPayload {
    pub fps: f64,
    pub latency_ms: LatencyMs,
    pub frames: u64,
    pub dropped_frames: u64,
    pub reconnects: u64,
    pub outbox: usize,
    pub uptime_s: f64,
    pub ts: String,
}

/// `…/response/<cmd>`.
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct ResponsePayload {
    /// `ok | error`.
    pub status: &'static str,
    pub request_id: Option<String>,
    /// What was wrong (status `error`).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub error: Option<String>,
    /// What the command returned (status `ok`), merged into the response object.
    #[serde(flatten)]
    pub result: serde_json::Map<String, serde_json::Value>,
}

impl ResponsePayload {
    pub fn ok(
        request_id: Option<String>,
        result: serde_json::Map<String, serde_json::Value>,
    ) -> Self {
        ResponsePayload {
            status: "ok",
            request_id,
            error: None,
            result,
        }
    }

    pub fn error(request_id: Option<String>, error: impl Into<String>) -> Self {
        ResponsePayload {
            status: "error",
            request_id,
            error: Some(error.into()),
            result: serde_json::Map::new(),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The keys of a JSON object, in order.
    fn keys_of(value: &impl Serialize) -> Vec<String> {
        match serde_json::to_value(value).unwrap() {
            serde_json::Value::Object(map) => map.keys().cloned().collect(),
            other => panic!("not an object: {other}"),
        }
    }

    #[test]
    fn the_state_payloads_keep_the_documented_key_order_around_their_figures() {
        let state = ComponentState {
            status: crate::monitor::Status::Moved,
            offset_mm: [1.0, 2.0, 2.0],
            distance_mm: 3.0,
            angle_deg: 0.1,
            noise_mm: 0.02,
            noise_deg: 0.01,
            has_reference: true,
            last_seen_s: Some(4.0),
            views: 5,
            min_detectable_mm: Some(0.1),
            min_detectable_deg: None,
        };
        let mut p = ComponentStatePayload::new(&state, 1.0, 0.5, 0.0);
        p.note = Some("a note".into());
        // docs/interfaces.md 7.3's table, in its order.
        assert_eq!(
            keys_of(&p),
            [
                "status",
                "offset_mm",
                "distance_mm",
                "angle_deg",
                "noise_mm",
                "noise_deg",
                "min_detectable_mm",
                "min_detectable_deg",
                "threshold_mm",
                "threshold_deg",
                "has_reference",
                "note",
                "ts"
            ]
        );
        p.note = None;
        assert!(!keys_of(&p).contains(&"note".to_string()));
        let robot = RobotState {
            moved: false,
            offset_mm: [0.0; 3],
            distance_mm: 0.0,
            angle_deg: 0.0,
            noise_mm: 0.1,
            stops: 3,
        };
        assert_eq!(
            keys_of(&RobotStatePayload::new(&robot, 1.0, 0.5, 0.0)),
            [
                "status",
                "offset_mm",
                "distance_mm",
                "angle_deg",
                "noise_mm",
                "threshold_mm",
                "threshold_deg",
                "stops",
                "ts"
            ]
        );
    }

    #[test]
    fn topics_follow_the_interface_table() {
        let t = Topics::new("cellwatch/", "cell-a");
        assert_eq!(t.available(), "cellwatch/cell-a/available");
        assert_eq!(
            t.component_state("fixture-a"),
            "cellwatch/cell-a/component/fixture-a/state"
        );
        assert_eq!(t.requests(), "cellwatch/cell-a/request/+");
        assert_eq!(
            t.command_of("cellwatch/cell-a/request/rebaseline"),
            Some("rebaseline")
        );
        assert_eq!(t.command_of("cellwatch/cell-a/request/a/b"), None);
        assert_eq!(t.command_of("cellwatch/cell-b/request/status"), None);
        assert_eq!(t.command_of("cellwatch/cell-a/response/status"), None);
    }

    #[test]
    fn times_are_rfc3339_utc() {
        assert_eq!(rfc3339(0.0), "1970-01-01T00:00:00.000Z");
        assert_eq!(rfc3339(1_765_630_800.25), "2025-12-13T13:00:00.250Z");
        assert_eq!(rfc3339(f64::NAN), "1970-01-01T00:00:00.000Z");
    }

    #[test]
    fn a_response_merges_its_result_and_says_what_was_wrong() {
        let mut m = serde_json::Map::new();
        m.insert("components".into(), serde_json::json!(["a"]));
        let ok = serde_json::to_string(&ResponsePayload::ok(Some("r1".into()), m)).unwrap();
        assert_eq!(
            ok,
            r#"{"status":"ok","request_id":"r1","components":["a"]}"#
        );
        let e =
            serde_json::to_string(&ResponsePayload::error(None, "unknown command 'x'")).unwrap();
        assert_eq!(
            e,
            r#"{"status":"error","request_id":null,"error":"unknown command 'x'"}"#
        );
    }
}
