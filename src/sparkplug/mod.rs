//! The Sparkplug B room: cellwatch as a Sparkplug B edge node (Eclipse Sparkplug 3.0) beside
//! the plain topics, for a plant's SCADA (Ignition's MQTT Engine, HiveMQ, ThingsBoard, ...).
//! As data and decisions only: the payload messages (`payload`, prost), the topic namespace
//! (`spBv1.0/<group>/<type>/<edge node>[/<device>]`), the metrics of the node and of each
//! device ([`CellSnapshot`] in, metrics out) and the session rules (`node`: births, bdSeq,
//! seq, aliases, report by exception, rebirth, the primary host, history after an outage).
//! The shell (`app::appliance`) owns the second MQTT connection whose will is the NDEATH.
//!
//! Must not touch: rumqttc, sockets, files, the monitor's internals (it is handed a
//! [`CellSnapshot`] built from what the plain topics say).

pub mod node;
pub mod payload;

use crate::publish::{ComponentStatePayload, RobotStatePayload};

/// Sparkplug B's topic namespace.
pub const NAMESPACE: &str = "spBv1.0";

/// The edge node's name in the namespace: `[sparkplug] group_id`, `edge_node_id`, and the
/// primary host it follows (`primary_host_id`), if any.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct NodeIdentity {
    pub group_id: String,
    pub edge_node_id: String,
    pub primary_host_id: Option<String>,
}

/// Why a group, edge node, device or host id cannot be used: Sparkplug ids are UTF-8 without
/// `/`, `+` or `#` (topic levels and wildcards), and not empty.
pub fn check_id(what: &str, id: &str) -> Result<(), String> {
    if id.is_empty() {
        return Err(format!("{what} is empty"));
    }
    if let Some(c) = id
        .chars()
        .find(|c| matches!(c, '/' | '+' | '#') || c.is_control())
    {
        return Err(format!(
            "{what} '{id}' contains {c:?}: Sparkplug ids may not hold '/', '+', '#' or control characters"
        ));
    }
    Ok(())
}

/// A component's Sparkplug device id: its name with `/`, `+`, `#` and control characters
/// replaced by `_`.
pub fn device_id_of(component: &str) -> String {
    component
        .chars()
        .map(|c| {
            if matches!(c, '/' | '+' | '#') || c.is_control() {
                '_'
            } else {
                c
            }
        })
        .collect()
}

/// The topics of one edge node.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct SparkplugTopics {
    group: String,
    edge: String,
}

impl SparkplugTopics {
    pub fn new(id: &NodeIdentity) -> Self {
        SparkplugTopics {
            group: format!("{NAMESPACE}/{}", id.group_id),
            edge: id.edge_node_id.clone(),
        }
    }
    pub fn node(&self, kind: &str) -> String {
        format!("{}/{kind}/{}", self.group, self.edge)
    }
    pub fn device(&self, kind: &str, device: &str) -> String {
        format!("{}/{kind}/{}/{device}", self.group, self.edge)
    }
    /// The primary host's state topic (3.0: `spBv1.0/STATE/<host_id>`).
    pub fn host_state(host_id: &str) -> String {
        format!("{NAMESPACE}/STATE/{host_id}")
    }
}

/// A metric's value as cellwatch sends it; `Null` is a metric without a value now.
#[derive(Debug, Clone, PartialEq)]
pub enum Value {
    Double(f64),
    Boolean(bool),
    Text(String),
    UInt32(u32),
    UInt64(u64),
    /// No value now, sent with `is_null` and the datatype it has when it has one.
    Null(payload::DataType),
}

impl Value {
    pub fn data_type(&self) -> payload::DataType {
        use payload::DataType;
        match self {
            Value::Double(_) => DataType::Double,
            Value::Boolean(_) => DataType::Boolean,
            Value::Text(_) => DataType::String,
            Value::UInt32(_) => DataType::UInt32,
            Value::UInt64(_) => DataType::UInt64,
            Value::Null(t) => *t,
        }
    }
}

/// What the node's metrics say, taken from the same payloads as the plain topics (so a host
/// and a plain subscriber read the same numbers).
#[derive(Debug, Clone, PartialEq)]
pub struct CellSnapshot {
    /// `…/state`'s `state` and `fault`.
    pub state: &'static str,
    pub fault: Option<String>,
    /// The calibration in force (`…/info`'s `calibration_id`).
    pub calibration_id: Option<String>,
    /// Each component by name, as `…/component/<name>/state` says it; None while the
    /// monitor has no state for it.
    pub components: Vec<(String, Option<ComponentStatePayload>)>,
    /// With the robot watched: `…/robot/state`, None until its first still stop.
    pub robot: Option<Option<RobotStatePayload>>,
}

/// The node-level metrics besides `bdSeq` and `Node Control/Rebirth` (interfaces 7.9).
pub fn node_metrics(
    s: &CellSnapshot,
    last_event: Option<&str>,
    camera_move_mm: f64,
) -> Vec<(&'static str, Value)> {
    use payload::DataType;
    let text_or_null = |v: &Option<String>| match v {
        Some(t) => Value::Text(t.clone()),
        None => Value::Null(DataType::String),
    };
    vec![
        ("state", Value::Text(s.state.to_string())),
        ("fault", text_or_null(&s.fault)),
        ("calibration_id", text_or_null(&s.calibration_id)),
        ("camera/last_move_mm", Value::Double(camera_move_mm)),
        (
            "event",
            last_event.map_or(Value::Null(DataType::String), |e| {
                Value::Text(e.to_string())
            }),
        ),
    ]
}

/// The metric names of a component device, in the order [`component_metrics`] gives them.
pub const COMPONENT_METRICS: [&str; 13] = [
    "status",
    "distance_mm",
    "angle_deg",
    "offset_mm/x",
    "offset_mm/y",
    "offset_mm/z",
    "noise_mm",
    "noise_deg",
    "min_detectable_mm",
    "min_detectable_deg",
    "threshold_mm",
    "threshold_deg",
    "has_reference",
];

/// A component device's metrics (the component state's numbers; all null before it has one).
pub fn component_metrics(state: Option<&ComponentStatePayload>) -> Vec<(&'static str, Value)> {
    use payload::DataType;
    let Some(s) = state else {
        return COMPONENT_METRICS
            .iter()
            .map(|&n| {
                let t = match n {
                    "status" => DataType::String,
                    "has_reference" => DataType::Boolean,
                    _ => DataType::Double,
                };
                (n, Value::Null(t))
            })
            .collect();
    };
    let opt = |v: Option<f64>| v.map_or(Value::Null(DataType::Double), Value::Double);
    vec![
        ("status", Value::Text(s.status.to_string())),
        ("distance_mm", Value::Double(s.distance_mm)),
        ("angle_deg", Value::Double(s.angle_deg)),
        ("offset_mm/x", Value::Double(s.offset_mm[0])),
        ("offset_mm/y", Value::Double(s.offset_mm[1])),
        ("offset_mm/z", Value::Double(s.offset_mm[2])),
        ("noise_mm", Value::Double(s.noise_mm)),
        ("noise_deg", Value::Double(s.noise_deg)),
        ("min_detectable_mm", opt(s.min_detectable_mm)),
        ("min_detectable_deg", opt(s.min_detectable_deg)),
        ("threshold_mm", Value::Double(s.threshold_mm)),
        ("threshold_deg", Value::Double(s.threshold_deg)),
        ("has_reference", Value::Boolean(s.has_reference)),
    ]
}

/// The metric names of the robot device, in the order [`robot_metrics`] gives them.
pub const ROBOT_METRICS: [&str; 10] = [
    "status",
    "distance_mm",
    "angle_deg",
    "offset_mm/x",
    "offset_mm/y",
    "offset_mm/z",
    "noise_mm",
    "threshold_mm",
    "threshold_deg",
    "stops",
];

/// The robot device's metrics (all null before its first still stop).
pub fn robot_metrics(state: Option<&RobotStatePayload>) -> Vec<(&'static str, Value)> {
    use payload::DataType;
    let Some(s) = state else {
        return ROBOT_METRICS
            .iter()
            .map(|&n| {
                let t = match n {
                    "status" => DataType::String,
                    "stops" => DataType::UInt32,
                    _ => DataType::Double,
                };
                (n, Value::Null(t))
            })
            .collect();
    };
    vec![
        ("status", Value::Text(s.status.to_string())),
        ("distance_mm", Value::Double(s.distance_mm)),
        ("angle_deg", Value::Double(s.angle_deg)),
        ("offset_mm/x", Value::Double(s.offset_mm[0])),
        ("offset_mm/y", Value::Double(s.offset_mm[1])),
        ("offset_mm/z", Value::Double(s.offset_mm[2])),
        ("noise_mm", Value::Double(s.noise_mm)),
        ("threshold_mm", Value::Double(s.threshold_mm)),
        ("threshold_deg", Value::Double(s.threshold_deg)),
        (
            "stops",
            Value::UInt32(u32::try_from(s.stops).unwrap_or(u32::MAX)),
        ),
    ]
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn topics_follow_the_namespace() {
        let id = NodeIdentity {
            group_id: "plant-1".into(),
            edge_node_id: "cell-a".into(),
            primary_host_id: None,
        };
        let t = SparkplugTopics::new(&id);
        assert_eq!(t.node("NBIRTH"), "spBv1.0/plant-1/NBIRTH/cell-a");
        assert_eq!(
            t.device("DDATA", "pallet"),
            "spBv1.0/plant-1/DDATA/cell-a/pallet"
        );
        assert_eq!(SparkplugTopics::host_state("scada"), "spBv1.0/STATE/scada");
    }

    #[test]
    fn ids_with_topic_characters_are_refused_or_replaced() {
        assert!(check_id("[sparkplug] group_id", "a/b")
            .unwrap_err()
            .contains("'/'"));
        assert!(check_id("[sparkplug] edge_node_id", "")
            .unwrap_err()
            .contains("empty"));
        assert!(check_id("x", "cell-a.1").is_ok());
        assert_eq!(device_id_of("fixture/a+#"), "fixture_a__");
    }

    #[test]
    fn a_component_without_a_state_has_every_metric_null() {
        let m = component_metrics(None);
        assert_eq!(m.len(), COMPONENT_METRICS.len());
        assert!(m.iter().all(|(_, v)| matches!(v, Value::Null(_))));
        let names: Vec<&str> = m.iter().map(|(n, _)| *n).collect();
        assert_eq!(names, COMPONENT_METRICS);
        let names: Vec<&str> = robot_metrics(None).iter().map(|(n, _)| *n).collect();
        assert_eq!(names, ROBOT_METRICS);
    }
}
