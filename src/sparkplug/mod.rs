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

use std::borrow::Cow;

use crate::publish::{ComponentFigures, RobotFigures};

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

/// A metric's value as cellwatch sends it; `Null` is a metric without a value now. Text is a
/// `Cow`: the statuses are static words, so the frame loop sets them without allocating.
#[derive(Debug, Clone, PartialEq)]
pub enum Value {
    Double(f64),
    Boolean(bool),
    Text(Cow<'static, str>),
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

    /// Sets `self` to `text` (null for None), allocating only when the text changes.
    pub fn set_text(&mut self, text: Option<&str>) {
        match (&*self, text) {
            (Value::Text(old), Some(new)) if old == new => {}
            (_, Some(new)) => *self = Value::Text(Cow::Owned(new.to_string())),
            (Value::Null(_), None) => {}
            (_, None) => *self = Value::Null(payload::DataType::String),
        }
    }
}

/// What the node's metrics say, taken from the same figures as the plain topics (so a host
/// and a plain subscriber read the same numbers). The shell refills one in place.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct CellSnapshot {
    /// `…/state`'s `state` and `fault`.
    pub state: &'static str,
    pub fault: Option<String>,
    /// The calibration in force (`…/info`'s `calibration_id`).
    pub calibration_id: Option<String>,
    /// Each component in config order, as `…/component/<name>/state` says it; None while the
    /// monitor has no state for it.
    pub components: Vec<Option<ComponentFigures>>,
    /// With the robot watched: `…/robot/state`, None until its first still stop.
    pub robot: Option<Option<RobotFigures>>,
}

/// The node-level metrics besides `bdSeq` and `Node Control/Rebirth` (interfaces 7.9), with
/// their datatypes; the node sets them one by one.
pub const NODE_METRICS: [(&str, payload::DataType); 5] = [
    ("state", payload::DataType::String),
    ("fault", payload::DataType::String),
    ("calibration_id", payload::DataType::String),
    ("camera/last_move_mm", payload::DataType::Double),
    ("event", payload::DataType::String),
];

/// The metrics of a component device, with their datatypes, in the order
/// [`component_metrics`] gives them.
pub const COMPONENT_METRICS: [(&str, payload::DataType); 13] = {
    use payload::DataType::{Boolean, Double, String};
    [
        ("status", String),
        ("distance_mm", Double),
        ("angle_deg", Double),
        ("offset_mm/x", Double),
        ("offset_mm/y", Double),
        ("offset_mm/z", Double),
        ("noise_mm", Double),
        ("noise_deg", Double),
        ("min_detectable_mm", Double),
        ("min_detectable_deg", Double),
        ("threshold_mm", Double),
        ("threshold_deg", Double),
        ("has_reference", Boolean),
    ]
};

/// The metrics of the robot device, with their datatypes, in the order [`robot_metrics`]
/// gives them.
pub const ROBOT_METRICS: [(&str, payload::DataType); 10] = {
    use payload::DataType::{Double, String, UInt32};
    [
        ("status", String),
        ("distance_mm", Double),
        ("angle_deg", Double),
        ("offset_mm/x", Double),
        ("offset_mm/y", Double),
        ("offset_mm/z", Double),
        ("noise_mm", Double),
        ("threshold_mm", Double),
        ("threshold_deg", Double),
        ("stops", UInt32),
    ]
};

/// Every metric of a list null, each with its datatype.
pub fn all_null<const N: usize>(metrics: &[(&str, payload::DataType); N]) -> [Value; N] {
    metrics.map(|(_, t)| Value::Null(t))
}

/// The first seven metrics of both devices, in [`COMPONENT_METRICS`]' and [`ROBOT_METRICS`]'
/// order: a component and the robot base are watched alike (status, displacement, noise).
fn displacement_metrics(
    status: &'static str,
    distance_mm: f64,
    angle_deg: f64,
    offset_mm: [f64; 3],
    noise_mm: f64,
) -> [Value; 7] {
    [
        Value::Text(Cow::Borrowed(status)),
        Value::Double(distance_mm),
        Value::Double(angle_deg),
        Value::Double(offset_mm[0]),
        Value::Double(offset_mm[1]),
        Value::Double(offset_mm[2]),
        Value::Double(noise_mm),
    ]
}

/// `head` then `tail`, as the `N` metrics of a device (no heap: the frame loop calls it).
fn joined<const H: usize, const N: usize>(
    head: [Value; H],
    tail: impl IntoIterator<Item = Value>,
) -> [Value; N] {
    let mut all = head.into_iter().chain(tail);
    let metrics = std::array::from_fn(|_| all.next().expect("as many values as metrics"));
    debug_assert!(all.next().is_none(), "more values than metrics");
    metrics
}

/// A component device's metrics (the component state's numbers; all null before it has one).
pub fn component_metrics(state: Option<&ComponentFigures>) -> [Value; 13] {
    let Some(s) = state else {
        return all_null(&COMPONENT_METRICS);
    };
    let opt = |v: Option<f64>| v.map_or(Value::Null(payload::DataType::Double), Value::Double);
    joined(
        displacement_metrics(
            s.status,
            s.distance_mm,
            s.angle_deg,
            s.offset_mm,
            s.noise_mm,
        ),
        [
            Value::Double(s.noise_deg),
            opt(s.min_detectable_mm),
            opt(s.min_detectable_deg),
            Value::Double(s.threshold_mm),
            Value::Double(s.threshold_deg),
            Value::Boolean(s.has_reference),
        ],
    )
}

/// The robot device's metrics (all null before its first still stop).
pub fn robot_metrics(state: Option<&RobotFigures>) -> [Value; 10] {
    let Some(s) = state else {
        return all_null(&ROBOT_METRICS);
    };
    joined(
        displacement_metrics(
            s.status,
            s.distance_mm,
            s.angle_deg,
            s.offset_mm,
            s.noise_mm,
        ),
        [
            Value::Double(s.threshold_mm),
            Value::Double(s.threshold_deg),
            Value::UInt32(u32::try_from(s.stops).unwrap_or(u32::MAX)),
        ],
    )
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
    fn a_component_without_a_state_has_every_metric_null_with_its_datatype() {
        let m = component_metrics(None);
        assert!(m.iter().all(|v| matches!(v, Value::Null(_))));
        let types: Vec<_> = m.iter().map(Value::data_type).collect();
        let listed: Vec<_> = COMPONENT_METRICS.iter().map(|(_, t)| *t).collect();
        assert_eq!(types, listed);
        let types: Vec<_> = robot_metrics(None).iter().map(Value::data_type).collect();
        let listed: Vec<_> = ROBOT_METRICS.iter().map(|(_, t)| *t).collect();
        assert_eq!(types, listed);
    }

    #[test]
    fn a_text_is_replaced_only_when_it_changes() {
        let mut v = Value::Null(payload::DataType::String);
        v.set_text(Some("a fault"));
        assert_eq!(v, Value::Text("a fault".into()));
        let before = match &v {
            Value::Text(t) => t.as_ptr(),
            _ => unreachable!(),
        };
        v.set_text(Some("a fault"));
        let after = match &v {
            Value::Text(t) => t.as_ptr(),
            _ => unreachable!(),
        };
        assert_eq!(before, after, "the same text is kept, not made again");
        v.set_text(None);
        assert_eq!(v, Value::Null(payload::DataType::String));
    }
}
