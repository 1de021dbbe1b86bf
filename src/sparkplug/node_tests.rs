//! The session rules, message by message, decoded with the crate's own payload types (the
//! integration test `sparkplug` checks the same against an independent host, pysparkplug).

use super::*;
use crate::publish::ComponentFigures;

fn options(primary_host: Option<&str>) -> NodeOptions {
    NodeOptions {
        identity: NodeIdentity {
            group_id: "plant".into(),
            edge_node_id: "cell-a".into(),
            primary_host_id: primary_host.map(str::to_string),
        },
        components: vec!["fixture-a".into(), "pallet".into()],
        robot: false,
        data_interval_ms: 10_000,
        history_capacity: 100,
    }
}

fn component(status: &'static str, distance_mm: f64) -> ComponentFigures {
    ComponentFigures {
        status,
        offset_mm: [distance_mm, 0.0, 0.0],
        distance_mm,
        angle_deg: 0.0,
        noise_mm: 0.05,
        noise_deg: 0.01,
        min_detectable_mm: None,
        min_detectable_deg: None,
        threshold_mm: 1.0,
        threshold_deg: 0.5,
        has_reference: true,
    }
}

fn cell(a: (&'static str, f64)) -> CellSnapshot {
    CellSnapshot {
        state: "running",
        fault: None,
        calibration_id: Some("cal-1".into()),
        components: vec![Some(component(a.0, a.1)), Some(component("ok", 0.1))],
        robot: None,
    }
}

/// An NCMD asking for a rebirth, by name or by `alias`.
fn rebirth_command(alias: Option<u64>) -> Vec<u8> {
    payload::encode(&Payload {
        timestamp: Some(1),
        metrics: vec![Metric {
            name: alias.is_none().then(|| REBIRTH_METRIC.to_string()),
            alias,
            timestamp: None,
            datatype: Some(DataType::Boolean as u32),
            is_historical: None,
            is_transient: None,
            is_null: None,
            value: Some(MetricValue::Boolean(true)),
        }],
        seq: None,
        uuid: None,
        body: None,
    })
}

/// The publishes among the effects: (topic, decoded payload).
fn published(node: &mut SparkplugNode) -> Vec<(String, Payload)> {
    node.take_effects()
        .into_iter()
        .filter_map(|e| match e {
            NodeEffect::Publish { topic, payload, .. } => {
                Some((topic, payload::decode(&payload).unwrap()))
            }
            _ => None,
        })
        .collect()
}

fn value_of<'a>(p: &'a Payload, name: &str) -> Option<&'a Metric> {
    p.metrics.iter().find(|m| m.name.as_deref() == Some(name))
}

fn born(bd_seq: u64) -> SparkplugNode {
    let mut node = SparkplugNode::new(options(None)).unwrap();
    node.update(&cell(("ok", 0.2)), 1_000);
    node.on_connected(bd_seq, 1_000);
    node
}

#[test]
fn a_connect_births_the_node_then_each_device_with_seq_from_zero() {
    let mut node = born(7);
    let effects = node.take_effects();
    assert!(effects.contains(&NodeEffect::Subscribe {
        filter: "spBv1.0/plant/NCMD/cell-a".into()
    }));
    assert!(effects.contains(&NodeEffect::RememberBdSeq(7)));
    let msgs: Vec<(String, Payload)> = effects
        .into_iter()
        .filter_map(|e| match e {
            NodeEffect::Publish {
                topic,
                payload,
                at_least_once,
            } => {
                assert!(!at_least_once, "births and data are QoS 0");
                Some((topic, payload::decode(&payload).unwrap()))
            }
            _ => None,
        })
        .collect();
    let topics: Vec<&str> = msgs.iter().map(|(t, _)| t.as_str()).collect();
    assert_eq!(
        topics,
        [
            "spBv1.0/plant/NBIRTH/cell-a",
            "spBv1.0/plant/DBIRTH/cell-a/fixture-a",
            "spBv1.0/plant/DBIRTH/cell-a/pallet"
        ]
    );
    let seqs: Vec<u64> = msgs.iter().map(|(_, p)| p.seq.unwrap()).collect();
    assert_eq!(seqs, [0, 1, 2]);
    let nbirth = &msgs[0].1;
    let bd = value_of(nbirth, BDSEQ_METRIC).unwrap();
    assert_eq!(bd.value, Some(MetricValue::Long(7)));
    assert_eq!(bd.datatype, Some(DataType::UInt64 as u32));
    let rebirth = value_of(nbirth, REBIRTH_METRIC).unwrap();
    assert_eq!(rebirth.value, Some(MetricValue::Boolean(false)));
    assert_eq!(
        value_of(nbirth, "calibration_id").unwrap().value,
        Some(MetricValue::String("cal-1".into()))
    );
    let fault = value_of(nbirth, "fault").unwrap();
    assert_eq!((fault.is_null, &fault.value), (Some(true), &None));
    // Aliases unique across the node and its devices.
    let mut aliases: Vec<u64> = msgs
        .iter()
        .flat_map(|(_, p)| p.metrics.iter().map(|m| m.alias.unwrap()))
        .collect();
    let n = aliases.len();
    aliases.sort_unstable();
    aliases.dedup();
    assert_eq!(aliases.len(), n);
    let dbirth = &msgs[1].1;
    assert_eq!(
        value_of(dbirth, "distance_mm").unwrap().value,
        Some(MetricValue::Double(0.2))
    );
    assert!(msgs.iter().all(|(_, p)| p.timestamp == Some(1_000)));
}

#[test]
fn a_status_change_goes_out_at_once_with_aliases_only_and_the_next_seq() {
    let mut node = born(0);
    let births = published(&mut node);
    let alias_of_status = value_of(&births[1].1, "status").unwrap().alias;
    node.update(&cell(("ok", 0.2)), 2_000);
    assert!(published(&mut node).is_empty(), "nothing changed");
    node.update(&cell(("ok", 0.25)), 3_000);
    assert!(
        published(&mut node).is_empty(),
        "a number within the data interval waits"
    );
    node.update(&cell(("moved", 2.5)), 4_000);
    let msgs = published(&mut node);
    assert_eq!(msgs.len(), 1);
    let (topic, p) = &msgs[0];
    assert_eq!(topic, "spBv1.0/plant/DDATA/cell-a/fixture-a");
    assert_eq!(p.seq, Some(3));
    assert!(p
        .metrics
        .iter()
        .all(|m| m.name.is_none() && m.alias.is_some()));
    let status = p
        .metrics
        .iter()
        .find(|m| m.alias == alias_of_status)
        .unwrap();
    assert_eq!(status.value, Some(MetricValue::String("moved".into())));
    assert_eq!(status.is_historical, None);
    // The numbers changed too and went with it; pallet did not change.
    assert!(p.metrics.len() >= 3);
    node.update(&cell(("moved", 2.6)), 15_000);
    let msgs = published(&mut node);
    assert_eq!(msgs.len(), 1, "the number, once the data interval is over");
    assert_eq!(msgs[0].1.seq, Some(4));
}

#[test]
fn what_happens_in_an_outage_follows_the_next_births_as_history() {
    let mut node = born(3);
    let _ = published(&mut node);
    node.on_disconnected();
    node.update(&cell(("moved", 2.5)), 5_000);
    node.on_event(r#"{"id":"e1","type":"moved"}"#, "moved", 2.5, 5_000, 5_000);
    assert!(
        published(&mut node).is_empty(),
        "nothing is sent without a connection"
    );
    assert_eq!(node.kept(), 2);
    node.on_connected(4, 9_000);
    let msgs = published(&mut node);
    let topics: Vec<&str> = msgs.iter().map(|(t, _)| t.as_str()).collect();
    assert_eq!(
        topics,
        [
            "spBv1.0/plant/NBIRTH/cell-a",
            "spBv1.0/plant/DBIRTH/cell-a/fixture-a",
            "spBv1.0/plant/DBIRTH/cell-a/pallet",
            "spBv1.0/plant/DDATA/cell-a/fixture-a",
            "spBv1.0/plant/NDATA/cell-a",
        ]
    );
    assert_eq!(
        value_of(&msgs[0].1, BDSEQ_METRIC).unwrap().value,
        Some(MetricValue::Long(4))
    );
    // The births hold the live value; the kept messages are history with their own time.
    assert_eq!(
        value_of(&msgs[1].1, "status").unwrap().value,
        Some(MetricValue::String("moved".into()))
    );
    for (_, p) in &msgs[3..] {
        assert!(p.metrics.iter().all(|m| m.is_historical == Some(true)));
        assert!(p.metrics.iter().all(|m| m.timestamp == Some(5_000)));
    }
    let seqs: Vec<u64> = msgs.iter().map(|(_, p)| p.seq.unwrap()).collect();
    assert_eq!(seqs, [0, 1, 2, 3, 4]);
    assert_eq!(node.kept(), 0);
}

#[test]
fn a_rebirth_command_by_name_or_by_alias_births_again_with_the_same_bd_seq() {
    let mut node = born(9);
    let births = published(&mut node);
    let rebirth_alias = value_of(&births[0].1, REBIRTH_METRIC).unwrap().alias;
    node.update(&cell(("moved", 2.0)), 2_000);
    let _ = published(&mut node);
    for by_name in [true, false] {
        let cmd = rebirth_command(if by_name { None } else { rebirth_alias });
        let at = if by_name { 3_000 } else { 4_500 };
        node.on_message("spBv1.0/plant/NCMD/cell-a", &cmd, at);
        let msgs = published(&mut node);
        assert_eq!(msgs.len(), 3, "NBIRTH and two DBIRTHs");
        assert_eq!(msgs[0].1.seq, Some(0));
        assert_eq!(
            value_of(&msgs[0].1, BDSEQ_METRIC).unwrap().value,
            Some(MetricValue::Long(9))
        );
    }
}

#[test]
fn a_bad_command_or_host_state_is_said_and_changes_nothing() {
    let mut node = SparkplugNode::new(options(Some("scada"))).unwrap();
    node.on_connected(0, 1_000);
    let _ = node.take_effects();
    node.on_message("spBv1.0/plant/NCMD/cell-a", &[0x12, 0xff, 0x01], 1_000);
    node.on_message("spBv1.0/STATE/scada", b"online", 1_000);
    let effects = node.take_effects();
    assert_eq!(effects.len(), 2);
    assert!(effects
        .iter()
        .all(|e| matches!(e, NodeEffect::Log(LogLevel::Warn, _))));
    assert!(format!("{effects:?}").contains("not a Sparkplug B payload"));
    assert!(format!("{effects:?}").contains("is not {\\\"online\\\""));
    assert!(!node.is_born());
}

#[test]
fn with_a_primary_host_the_node_publishes_only_while_it_is_online() {
    let mut node = SparkplugNode::new(options(Some("scada"))).unwrap();
    node.update(&cell(("ok", 0.2)), 1_000);
    node.on_connected(1, 1_000);
    let effects = node.take_effects();
    assert!(effects.contains(&NodeEffect::Subscribe {
        filter: "spBv1.0/STATE/scada".into()
    }));
    assert!(!effects
        .iter()
        .any(|e| matches!(e, NodeEffect::Publish { .. })));
    node.on_message(
        "spBv1.0/STATE/scada",
        br#"{"online":true,"timestamp":1000}"#,
        1_100,
    );
    assert_eq!(
        published(&mut node).len(),
        3,
        "births once the host is online"
    );
    node.on_message(
        "spBv1.0/STATE/scada",
        br#"{"online":false,"timestamp":2000}"#,
        2_000,
    );
    node.update(&cell(("moved", 3.0)), 2_500);
    assert!(published(&mut node).is_empty());
    node.on_message(
        "spBv1.0/STATE/scada",
        br#"{"online":true,"timestamp":3000}"#,
        3_000,
    );
    let msgs = published(&mut node);
    assert_eq!(msgs.len(), 4, "births, then the move as history");
    assert_eq!(msgs[0].1.seq, Some(0));
    assert!(msgs[3]
        .1
        .metrics
        .iter()
        .all(|m| m.is_historical == Some(true)));
}

#[test]
fn each_event_is_its_own_message_and_a_camera_move_sets_its_metric() {
    let mut node = born(0);
    let births = published(&mut node);
    let camera_alias = value_of(&births[0].1, "camera/last_move_mm").unwrap().alias;
    node.on_event(
        r#"{"id":"e1","type":"camera_moved"}"#,
        "camera_moved",
        1.5,
        2_000,
        2_000,
    );
    node.on_event(
        r#"{"id":"e2","type":"reference_moved"}"#,
        "reference_moved",
        3.0,
        2_000,
        2_000,
    );
    let msgs = published(&mut node);
    assert_eq!(msgs.len(), 2);
    assert!(msgs.iter().all(|(t, _)| t == "spBv1.0/plant/NDATA/cell-a"));
    let cam = msgs[0]
        .1
        .metrics
        .iter()
        .find(|m| m.alias == camera_alias)
        .unwrap();
    assert_eq!(cam.value, Some(MetricValue::Double(1.5)));
    assert_eq!(msgs[1].1.metrics.len(), 1, "only the event changed");
}

#[test]
fn a_full_history_drops_the_oldest_and_says_so() {
    let mut opts = options(None);
    opts.history_capacity = 3;
    let mut node = SparkplugNode::new(opts).unwrap();
    node.update(&cell(("ok", 0.2)), 1_000);
    node.on_connected(0, 1_000);
    let _ = node.take_effects();
    node.on_disconnected();
    for i in 0..5u64 {
        node.on_event(
            &format!("{{\"id\":\"e{i}\"}}"),
            "moved",
            1.0,
            2_000 + i,
            2_000 + i,
        );
    }
    assert_eq!(node.kept(), 3);
    let effects = node.take_effects();
    assert!(format!("{effects:?}").contains("dropped"));
}

#[test]
fn the_will_carries_the_bd_seq_and_a_clean_stop_sends_it() {
    let p = payload::decode(&ndeath_payload(258, None)).unwrap();
    assert_eq!(p.seq, None);
    assert_eq!(p.timestamp, None);
    assert_eq!(
        value_of(&p, BDSEQ_METRIC).unwrap().value,
        Some(MetricValue::Long(2))
    );
    let mut node = born(5);
    let _ = node.take_effects();
    node.stop(9_000);
    match node.take_effects().as_slice() {
        [NodeEffect::Publish {
            topic,
            payload,
            at_least_once: true,
        }] => {
            assert_eq!(topic, "spBv1.0/plant/NDEATH/cell-a");
            let p = payload::decode(payload).unwrap();
            assert_eq!(
                value_of(&p, BDSEQ_METRIC).unwrap().value,
                Some(MetricValue::Long(5))
            );
        }
        other => panic!("{other:?}"),
    }
}

#[test]
fn two_components_with_one_device_id_are_refused() {
    let mut opts = options(None);
    opts.components = vec!["a/b".into(), "a+b".into()];
    let e = SparkplugNode::new(opts).unwrap_err();
    assert!(e.contains("'a_b'"), "{e}");
    let mut opts = options(None);
    opts.identity.group_id = "plant/1".into();
    assert!(SparkplugNode::new(opts).unwrap_err().contains("group_id"));
}

#[test]
fn a_flood_of_rebirth_commands_is_answered_by_one_birth_once_a_second_is_over() {
    let mut node = born(1);
    let _ = node.take_effects();
    let cmd = rebirth_command(None);
    // 100 commands in 0.99 s after the births at 1 s: none births again.
    for i in 0..100u64 {
        node.on_message("spBv1.0/plant/NCMD/cell-a", &cmd, 1_000 + i * 10);
    }
    let effects = node.take_effects();
    assert!(!effects
        .iter()
        .any(|e| matches!(e, NodeEffect::Publish { .. })));
    let warns = effects
        .iter()
        .filter(|e| matches!(e, NodeEffect::Log(LogLevel::Warn, _)))
        .count();
    assert_eq!(warns, 1, "said once: {effects:?}");
    node.update(&cell(("ok", 0.2)), 1_995);
    assert!(
        published(&mut node).is_empty(),
        "not before the second is over"
    );
    node.update(&cell(("ok", 0.2)), 2_000);
    assert_eq!(
        published(&mut node).len(),
        3,
        "then one birth answers them all"
    );
    node.update(&cell(("ok", 0.2)), 3_500);
    assert!(published(&mut node).is_empty(), "and only one");
}

#[test]
fn the_node_slots_hold_the_metrics_their_constants_name() {
    let node = SparkplugNode::new(options(None)).unwrap();
    let name = |slot: usize| node.devices[0].slots[slot].name;
    assert_eq!(name(BDSEQ_SLOT), BDSEQ_METRIC);
    assert_eq!(name(REBIRTH_SLOT), REBIRTH_METRIC);
    assert_eq!(name(STATE_SLOT), "state");
    assert_eq!(name(FAULT_SLOT), "fault");
    assert_eq!(name(CALIBRATION_SLOT), "calibration_id");
    assert_eq!(name(CAMERA_MOVE_SLOT), "camera/last_move_mm");
    assert_eq!(name(EVENT_SLOT), "event");
    assert_eq!(node.devices[0].slots.len(), EVENT_SLOT + 1);
}
