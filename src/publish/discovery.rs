//! Home Assistant MQTT discovery (with `[mqtt] discovery = true`), in the form current Home
//! Assistant releases take (`default_entity_id`, `origin`; `object_id` went in 2026.4): one
//! device per box, with
//! - per component a `problem` binary sensor (on when moved or missing) and a distance sensor
//!   (mm from its reference), both reading the component's retained state topic;
//! - the box's `state` (an enum sensor: starting, running, calibrating, fault) and a `fault`
//!   problem sensor, from `…/state`;
//! - with the robot watched, the robot base's `problem` and distance sensors, from
//!   `…/robot/state`;
//! - event entities (Home Assistant's `event` platform, from `…/events`) for the camera
//!   (`camera_moved`), the world reference (`reference_moved`), the field recalibration
//!   (`recalibrated`, `recalibration_failed`) and, with the robot watched, the robot base
//!   (`robot_moved`, `returned`): each shows its last event with its distance and id;
//! - a device trigger per event type and subject (`moved`/`returned`/`missing`/`found` per
//!   component, `camera_moved`, `reference_moved`, `recalibrated`, `recalibration_failed` for
//!   the cell, `robot_moved`/`returned` for the robot), matched on `…/events` by
//!   `<type>:<component>`.
//!
//! Every entity is available while `…/available` says `online`. Config messages are retained
//! on `<discovery_prefix>/<platform>/<node_id>/<object_id>/config` as Home Assistant expects.

use serde::Serialize;

use super::Topics;

/// Home Assistant's default discovery prefix.
pub const DEFAULT_DISCOVERY_PREFIX: &str = "homeassistant";

/// What the box's `…/state` can say (the enum sensor's options).
const STATES: [&str; 4] = ["starting", "running", "calibrating", "fault"];

/// The events of a component, of the cell (camera, world rig, recalibration) and of the robot,
/// each a device trigger.
const COMPONENT_EVENTS: [&str; 4] = ["moved", "returned", "missing", "found"];
const CELL_EVENTS: [&str; 4] = [
    "camera_moved",
    "reference_moved",
    "recalibrated",
    "recalibration_failed",
];
const ROBOT_EVENTS: [&str; 2] = ["robot_moved", "returned"];

/// The subject of a cell event's trigger (its events name no component).
const CELL_SUBJECT: &str = "cell";

#[derive(Debug, Clone, Serialize, PartialEq)]
struct Device {
    identifiers: Vec<String>,
    name: String,
    manufacturer: &'static str,
    model: &'static str,
    sw_version: &'static str,
}

/// Who published the config (Home Assistant asks publishers for it).
#[derive(Debug, Clone, Serialize, PartialEq)]
struct Origin {
    name: &'static str,
    sw_version: &'static str,
}

const ORIGIN: Origin = Origin {
    name: "cellwatch",
    sw_version: env!("CARGO_PKG_VERSION"),
};

#[derive(Debug, Clone, Serialize, PartialEq)]
struct EntityConfig {
    name: String,
    unique_id: String,
    /// `<platform>.<unique_id>`: the entity id Home Assistant gives it first.
    default_entity_id: String,
    state_topic: String,
    value_template: String,
    #[serde(skip_serializing_if = "Option::is_none")]
    device_class: Option<&'static str>,
    #[serde(skip_serializing_if = "Option::is_none")]
    unit_of_measurement: Option<&'static str>,
    #[serde(skip_serializing_if = "Option::is_none")]
    state_class: Option<&'static str>,
    #[serde(skip_serializing_if = "Option::is_none")]
    options: Option<Vec<&'static str>>,
    #[serde(skip_serializing_if = "Option::is_none")]
    payload_on: Option<&'static str>,
    #[serde(skip_serializing_if = "Option::is_none")]
    payload_off: Option<&'static str>,
    /// The `event` platform's event types.
    #[serde(skip_serializing_if = "Option::is_none")]
    event_types: Option<Vec<&'static str>>,
    /// None for event entities: their attributes come with each event.
    #[serde(skip_serializing_if = "Option::is_none")]
    json_attributes_topic: Option<String>,
    availability_topic: String,
    payload_available: &'static str,
    payload_not_available: &'static str,
    device: Device,
    origin: Origin,
}

/// A device trigger: fires when an event of `type` about `subtype` arrives.
#[derive(Debug, Clone, Serialize, PartialEq)]
struct TriggerConfig {
    automation_type: &'static str,
    topic: String,
    #[serde(rename = "type")]
    kind: String,
    subtype: String,
    payload: String,
    value_template: &'static str,
    qos: u8,
    device: Device,
    origin: Origin,
}

/// `<type>:<component>` of an event (`<type>:` for the cell's events, which name none).
const EVENT_KEY_TEMPLATE: &str = "{{ value_json.type ~ ':' ~ (value_json.component or '') }}";

/// An event entity's template: an event of one of `types` about `component` (`""`: the
/// cell's, which name none) becomes `{"event_type", "id", "distance_mm", "angle_deg"}`; any
/// other renders empty, which Home Assistant's MQTT event platform ignores.
fn event_template(types: &[&str], component: &str) -> String {
    let list = types
        .iter()
        .map(|t| format!("'{t}'"))
        .collect::<Vec<_>>()
        .join(", ");
    format!(
        "{{% if value_json.type in [{list}] and (value_json.component or '') == '{component}' %}}\
         {{\"event_type\": {{{{ value_json.type | tojson }}}}, \"id\": {{{{ value_json.id | tojson }}}}, \
         \"distance_mm\": {{{{ value_json.distance_mm }}}}, \"angle_deg\": {{{{ value_json.angle_deg }}}}}}\
         {{% endif %}}"
    )
}

/// One retained discovery message.
#[derive(Debug, Clone, PartialEq)]
pub struct DiscoveryMessage {
    pub topic: String,
    pub payload: String,
}

/// A name safe for a discovery topic level and an id (letters, digits, `_` and `-`).
fn node_safe(name: &str) -> String {
    name.chars()
        .map(|c| {
            if c.is_ascii_alphanumeric() || c == '_' || c == '-' {
                c
            } else {
                '_'
            }
        })
        .collect()
}

/// What the box is watching, for its discovery messages.
#[derive(Debug, Clone, Copy)]
pub struct Watched<'a> {
    pub components: &'a [String],
    /// The robot base is watched (a joint feed and a calibration).
    pub robot: bool,
}

/// The discovery messages of a box: its entities and device triggers.
pub fn discovery_messages(
    discovery_prefix: &str,
    topics: &Topics,
    device_id: &str,
    watched: Watched<'_>,
) -> Vec<DiscoveryMessage> {
    let node = node_safe(device_id);
    let device = Device {
        identifiers: vec![format!("cellwatch_{node}")],
        name: format!("cellwatch {device_id}"),
        manufacturer: "cellwatch",
        model: "workcell layout monitor",
        sw_version: env!("CARGO_PKG_VERSION"),
    };
    let mut out = Vec::new();
    let mut entity = |platform: &str, object: &str, config: EntityConfig| {
        out.push(DiscoveryMessage {
            topic: format!("{discovery_prefix}/{platform}/{node}/{object}/config"),
            payload: serde_json::to_string(&config).expect("plain data serialises"),
        });
    };
    let base = |platform: &str, object: &str, name: String, state_topic: String| {
        let unique_id = format!("cellwatch_{node}_{object}");
        EntityConfig {
            name,
            default_entity_id: format!("{platform}.{unique_id}"),
            unique_id,
            state_topic: state_topic.clone(),
            value_template: String::new(),
            device_class: None,
            unit_of_measurement: None,
            state_class: None,
            options: None,
            payload_on: None,
            payload_off: None,
            event_types: None,
            json_attributes_topic: Some(state_topic),
            availability_topic: topics.available(),
            payload_available: "online",
            payload_not_available: "offline",
            device: device.clone(),
            origin: ORIGIN,
        }
    };
    let problem = |config: EntityConfig| EntityConfig {
        value_template: "{{ 'ON' if value_json.status != 'ok' else 'OFF' }}".into(),
        device_class: Some("problem"),
        payload_on: Some("ON"),
        payload_off: Some("OFF"),
        ..config
    };
    let distance = |config: EntityConfig| EntityConfig {
        value_template: "{{ value_json.distance_mm }}".into(),
        device_class: Some("distance"),
        unit_of_measurement: Some("mm"),
        state_class: Some("measurement"),
        ..config
    };
    for component in watched.components {
        let o = node_safe(component);
        let state = topics.component_state(component);
        let (p, d) = (format!("{o}_problem"), format!("{o}_distance"));
        let name = format!("{component} moved or missing");
        entity(
            "binary_sensor",
            &p,
            problem(base("binary_sensor", &p, name, state.clone())),
        );
        let name = format!("{component} offset");
        entity("sensor", &d, distance(base("sensor", &d, name, state)));
    }
    let state = base("sensor", "state", "state".into(), topics.state());
    entity(
        "sensor",
        "state",
        EntityConfig {
            value_template: "{{ value_json.state }}".into(),
            device_class: Some("enum"),
            options: Some(STATES.to_vec()),
            ..state
        },
    );
    let fault = base("binary_sensor", "fault", "fault".into(), topics.state());
    entity(
        "binary_sensor",
        "fault",
        EntityConfig {
            value_template: "{{ 'ON' if value_json.state == 'fault' else 'OFF' }}".into(),
            device_class: Some("problem"),
            payload_on: Some("ON"),
            payload_off: Some("OFF"),
            ..fault
        },
    );
    if watched.robot {
        let robot = topics.robot_state();
        let name = "robot base moved".to_string();
        let p = base("binary_sensor", "robot_problem", name, robot.clone());
        entity("binary_sensor", "robot_problem", problem(p));
        let d = base(
            "sensor",
            "robot_distance",
            "robot base offset".into(),
            robot,
        );
        entity("sensor", "robot_distance", distance(d));
    }
    let mut events: Vec<(&str, &str, &[&'static str], &str)> = vec![
        ("camera", "camera", &["camera_moved"], ""),
        (
            "world_reference",
            "world reference",
            &["reference_moved"],
            "",
        ),
        (
            "recalibration",
            "field recalibration",
            &["recalibrated", "recalibration_failed"],
            "",
        ),
    ];
    if watched.robot {
        events.push((
            "robot_base",
            "robot base",
            &["robot_moved", "returned"],
            "robot",
        ));
    }
    for (object, name, types, component) in events {
        let e = base("event", object, name.to_string(), topics.events());
        entity(
            "event",
            object,
            EntityConfig {
                value_template: event_template(types, component),
                event_types: Some(types.to_vec()),
                json_attributes_topic: None,
                ..e
            },
        );
    }
    let mut triggers: Vec<(&str, String)> = Vec::new();
    for component in watched.components {
        triggers.extend(COMPONENT_EVENTS.iter().map(|e| (*e, component.clone())));
    }
    triggers.extend(CELL_EVENTS.iter().map(|e| (*e, String::new())));
    if watched.robot {
        triggers.extend(ROBOT_EVENTS.iter().map(|e| (*e, "robot".to_string())));
    }
    for (kind, subject) in triggers {
        let config = TriggerConfig {
            automation_type: "trigger",
            topic: topics.events(),
            kind: kind.to_string(),
            subtype: if subject.is_empty() {
                CELL_SUBJECT.to_string()
            } else {
                subject.clone()
            },
            payload: format!("{kind}:{subject}"),
            value_template: EVENT_KEY_TEMPLATE,
            qos: 1,
            device: device.clone(),
            origin: ORIGIN,
        };
        let object = format!(
            "{kind}_{}",
            node_safe(if subject.is_empty() {
                CELL_SUBJECT
            } else {
                &subject
            })
        );
        out.push(DiscoveryMessage {
            topic: format!("{discovery_prefix}/device_automation/{node}/{object}/config"),
            payload: serde_json::to_string(&config).expect("plain data serialises"),
        });
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use serde_json::Value;

    fn messages(robot: bool) -> Vec<(String, Value)> {
        let topics = Topics::new("cellwatch", "cell a");
        let components = ["fixture-a".to_string(), "pallet 2".to_string()];
        let watched = Watched {
            components: &components,
            robot,
        };
        discovery_messages("homeassistant", &topics, "cell a", watched)
            .into_iter()
            .map(|m| (m.topic, serde_json::from_str(&m.payload).unwrap()))
            .collect()
    }

    fn on<'a>(m: &'a [(String, Value)], topic: &str) -> &'a Value {
        &m.iter()
            .find(|(t, _)| t == topic)
            .unwrap_or_else(|| panic!("no {topic}"))
            .1
    }

    #[test]
    fn each_component_the_box_and_the_robot_have_their_entities() {
        let m = messages(false);
        let v = on(
            &m,
            "homeassistant/binary_sensor/cell_a/fixture-a_problem/config",
        );
        assert_eq!(v["device_class"], "problem");
        assert_eq!(
            v["state_topic"],
            "cellwatch/cell a/component/fixture-a/state"
        );
        assert_eq!(v["availability_topic"], "cellwatch/cell a/available");
        assert_eq!(v["device"]["identifiers"][0], "cellwatch_cell_a");
        assert_eq!(v["unique_id"], "cellwatch_cell_a_fixture-a_problem");
        assert_eq!(
            v["default_entity_id"],
            "binary_sensor.cellwatch_cell_a_fixture-a_problem"
        );
        assert!(
            v.get("object_id").is_none(),
            "object_id is gone from Home Assistant"
        );
        assert_eq!(v["origin"]["name"], "cellwatch");
        let d = on(&m, "homeassistant/sensor/cell_a/pallet_2_distance/config");
        assert_eq!(d["unit_of_measurement"], "mm");
        assert_eq!(d["value_template"], "{{ value_json.distance_mm }}");
        assert_eq!(
            d["default_entity_id"],
            "sensor.cellwatch_cell_a_pallet_2_distance"
        );
        let s = on(&m, "homeassistant/sensor/cell_a/state/config");
        assert_eq!(s["device_class"], "enum");
        assert_eq!(s["options"], serde_json::json!(STATES));
        assert_eq!(s["state_topic"], "cellwatch/cell a/state");
        let f = on(&m, "homeassistant/binary_sensor/cell_a/fault/config");
        assert_eq!(
            f["value_template"],
            "{{ 'ON' if value_json.state == 'fault' else 'OFF' }}"
        );
        assert!(!m.iter().any(|(t, _)| t.contains("robot")));
        let c = on(&m, "homeassistant/event/cell_a/camera/config");
        assert_eq!(c["event_types"], serde_json::json!(["camera_moved"]));
        assert_eq!(c["state_topic"], "cellwatch/cell a/events");
        assert!(c.get("json_attributes_topic").is_none());
        assert_eq!(c["default_entity_id"], "event.cellwatch_cell_a_camera");
        on(&m, "homeassistant/event/cell_a/world_reference/config");
        on(&m, "homeassistant/event/cell_a/recalibration/config");
        let r = messages(true);
        let rb = on(&r, "homeassistant/event/cell_a/robot_base/config");
        assert_eq!(
            rb["event_types"],
            serde_json::json!(["robot_moved", "returned"])
        );
        let p = on(
            &r,
            "homeassistant/binary_sensor/cell_a/robot_problem/config",
        );
        assert_eq!(p["state_topic"], "cellwatch/cell a/robot/state");
        on(&r, "homeassistant/sensor/cell_a/robot_distance/config");
    }

    #[test]
    fn each_event_type_and_subject_is_a_device_trigger() {
        let m = messages(true);
        let t = on(
            &m,
            "homeassistant/device_automation/cell_a/moved_pallet_2/config",
        );
        assert_eq!(t["automation_type"], "trigger");
        assert_eq!(t["topic"], "cellwatch/cell a/events");
        assert_eq!(
            (&t["type"], &t["subtype"]),
            (&Value::from("moved"), &Value::from("pallet 2"))
        );
        assert_eq!(t["payload"], "moved:pallet 2");
        let c = on(
            &m,
            "homeassistant/device_automation/cell_a/camera_moved_cell/config",
        );
        assert_eq!(c["payload"], "camera_moved:");
        assert_eq!(c["subtype"], "cell");
        let r = on(
            &m,
            "homeassistant/device_automation/cell_a/returned_robot/config",
        );
        assert_eq!(r["payload"], "returned:robot");
        let triggers = m
            .iter()
            .filter(|(t, _)| t.contains("/device_automation/"))
            .count();
        assert_eq!(triggers, 2 * 4 + 4 + 2);
    }

    /// The keys Home Assistant's MQTT documentation marks required, per platform, are in every
    /// message; ids and (type, subtype) pairs are unique, as it asks.
    #[test]
    fn every_message_has_the_documented_required_keys_and_unique_ids() {
        let m = messages(true);
        let mut ids = std::collections::HashSet::new();
        let mut pairs = std::collections::HashSet::new();
        for (topic, v) in &m {
            let platform = topic.split('/').nth(1).unwrap();
            let required: &[&str] = match platform {
                "sensor" | "binary_sensor" => &[
                    "state_topic",
                    "unique_id",
                    "default_entity_id",
                    "device",
                    "origin",
                ],
                "event" => &[
                    "state_topic",
                    "event_types",
                    "unique_id",
                    "default_entity_id",
                    "device",
                    "origin",
                ],
                "device_automation" => &[
                    "automation_type",
                    "topic",
                    "type",
                    "subtype",
                    "device",
                    "origin",
                ],
                other => panic!("unexpected platform {other}"),
            };
            for key in required {
                assert!(v.get(*key).is_some(), "{topic}: no {key}");
            }
            assert!(v["origin"]["name"].is_string() && v["device"]["identifiers"].is_array());
            if platform == "device_automation" {
                assert!(
                    pairs.insert((v["type"].to_string(), v["subtype"].to_string())),
                    "{topic}"
                );
            } else {
                assert!(ids.insert(v["unique_id"].to_string()), "{topic}");
                let id = v["default_entity_id"].as_str().unwrap();
                assert_eq!(
                    id,
                    format!("{platform}.{}", v["unique_id"].as_str().unwrap())
                );
            }
            // A discovery topic's levels are ids (no spaces).
            assert!(!topic.contains(' '), "{topic}");
        }
    }
}
