//! Events, the outbox, retained states, the state and the broker's acknowledgements.

use super::*;

#[test]
fn a_moved_component_is_one_event_stored_before_it_is_sent_after_its_layout() {
    let mut h = Harness::new(options(false));
    h.connect();
    h.establish();
    let before = h.effects.len();
    h.frames(20, |f, c| {
        if f == 30 {
            c.world_from_component[0] = pose(3.0, 0.0, 0.0) * c.world_from_component[0];
        }
    });
    assert_eq!(
        h.event_types()[2..],
        ["moved:fixture-a"],
        "{:?}",
        h.event_types()
    );
    let moved = h.events().pop().unwrap();
    assert!(
        (moved["distance_mm"].as_f64().unwrap() - 3.0).abs() < 0.2,
        "{moved}"
    );
    assert_eq!(moved["id"], format!("cell-a-{EPOCH}-3"));
    // The layout first, then the outbox, then the publish of the event.
    let after = |pick: &dyn Fn(&Effect) -> bool| {
        h.effects[before..]
            .iter()
            .position(pick)
            .map(|i| i + before)
    };
    let layout = after(&|e| matches!(e, Effect::StoreLayout(l) if l.reason == "moved")).unwrap();
    let stored = after(&|e| matches!(e, Effect::StoreEvent { seq: 3, .. })).unwrap();
    let sent = after(&|e| {
        matches!(
            e,
            Effect::Publish(Publish {
                outbox_seq: Some(3),
                ..
            })
        )
    })
    .unwrap();
    assert!(layout < stored && stored < sent, "{layout} {stored} {sent}");
    assert_eq!(h.layouts.last().unwrap().moved, ["fixture-a"]);
    // The retained state says moved, QoS 1.
    let state = h
        .last_on("cellwatch/cell-a/component/fixture-a/state")
        .unwrap();
    assert!(state.retain && state.qos == Qos::AtLeastOnce);
    assert_eq!(state.json()["status"], "moved");
    assert_eq!(h.core.alarms().collect::<Vec<_>>(), ["fixture-a"]);
}

#[test]
fn every_monitor_event_kind_becomes_its_mqtt_event() {
    type Change = fn(u64, &mut Cell);
    // (what happens from frame 30 on, frames to run, the events expected after the two
    // references)
    let cases: [(&str, Change, u64, &[&str]); 5] = [
        (
            "moved then returned",
            |f, c| {
                if f == 30 {
                    c.world_from_component[0] = pose(3.0, 0.0, 0.0) * c.world_from_component[0];
                }
                if f == 60 {
                    c.world_from_component[0] = pose(-3.0, 0.0, 0.0) * c.world_from_component[0];
                }
            },
            60,
            &["moved:fixture-a", "returned:fixture-a"],
        ),
        (
            "missing then found",
            |f, c| c.hidden[1] = (30..360).contains(&f),
            360,
            &["missing:pallet", "found:pallet"],
        ),
        (
            "the camera moved",
            |f, c| {
                if f == 30 {
                    c.camera_from_world = pose(0.0, 25.0, 0.0) * c.camera_from_world;
                }
            },
            30,
            &["camera_moved"],
        ),
        (
            "every component moved together: the world rig moved",
            |f, c| {
                if f == 30 {
                    for w in &mut c.world_from_component {
                        *w = pose(0.0, 0.0, 4.0) * *w;
                    }
                }
            },
            30,
            &["reference_moved"],
        ),
        ("a still cell", |_, _| {}, 100, &[]),
    ];
    for (name, change, frames, expected) in cases {
        let mut h = Harness::new(options(false));
        h.connect();
        h.establish();
        h.frames(frames, change);
        assert_eq!(&h.event_types()[2..], expected, "{name}");
        // Each event's id is the next number, and each went to the outbox.
        for (k, e) in h.events().iter().enumerate() {
            assert_eq!(e["id"], format!("cell-a-{EPOCH}-{}", k + 1), "{name}");
            assert!(
                e["ts"].as_str().unwrap().starts_with("2025-12-13T"),
                "{name}: {e}"
            );
        }
        assert_eq!(h.outbox.len(), h.events().len(), "{name}");
    }
}

#[test]
fn ids_go_on_from_the_restored_outbox_and_pending_events_are_sent_after_the_connect() {
    let restored = Restored {
        pending_events: vec![PendingEvent {
            seq: 41,
            topic: "cellwatch/cell-a/events".into(),
            payload: br#"{"id":"cell-a-41","type":"moved"}"#.to_vec(),
        }],
        last_event_seq: 40,
        ..Restored::default()
    };
    let mut h = Harness::restored(options(false), restored, None);
    assert_eq!(h.core.outbox_len(), 1);
    // Offline: events are queued, not published.
    h.establish_offline();
    assert!(h.published.is_empty());
    assert_eq!(h.outbox.keys().copied().collect::<Vec<_>>(), [42, 43]);
    h.connect();
    let resent: Vec<Option<u64>> = h
        .published
        .iter()
        .filter(|p| p.topic == "cellwatch/cell-a/events")
        .map(|p| p.outbox_seq)
        .collect();
    assert_eq!(resent, [Some(41), Some(42), Some(43)]);
    // Acknowledged: gone from memory and the outbox, and not sent again at the next connect.
    h.broker_acks();
    assert_eq!(h.core.outbox_len(), 0);
    assert!(h.outbox.is_empty());
    assert!(h.core.is_flushed());
    h.disconnect();
    let events_before = h.events().len();
    h.connect();
    assert_eq!(h.events().len(), events_before);
}

impl Harness {
    /// [`Harness::establish`] without a connection.
    fn establish_offline(&mut self) {
        self.frames(30, |_, _| {});
    }
}

#[test]
fn an_acknowledgement_removes_its_own_event_only() {
    let mut h = Harness::new(options(false));
    h.connect();
    h.establish();
    h.link_sends();
    let first = h.unacked[0];
    // Packet ids of the retained states come first; find the events' ids by their order.
    let sent_events: Vec<u16> = h
        .published
        .iter()
        .filter(|p| p.qos == Qos::AtLeastOnce)
        .zip(h.unacked.clone())
        .filter(|(p, _)| p.outbox_seq.is_some())
        .map(|(_, id)| id)
        .collect();
    assert_eq!(sent_events.len(), 2);
    let now = h.now();
    h.core
        .on_link_event(
            now,
            LinkEvent::Acked {
                packet_id: sent_events[1],
            },
        )
        .unwrap();
    h.apply();
    assert_eq!(h.outbox.keys().copied().collect::<Vec<_>>(), [1]);
    // An acknowledgement of a state (untracked) or of an unknown packet changes nothing.
    h.core
        .on_link_event(now, LinkEvent::Acked { packet_id: first })
        .unwrap();
    h.core
        .on_link_event(now, LinkEvent::Acked { packet_id: 999 })
        .unwrap();
    h.apply();
    assert_eq!(h.outbox.keys().copied().collect::<Vec<_>>(), [1]);
    assert!(!h.core.is_flushed());
}

#[test]
fn a_refused_publish_keeps_its_event_for_the_next_connect() {
    let mut h = Harness::new(options(false));
    h.connect();
    h.link_refuses = true;
    h.establish_offline();
    assert!(h.events().is_empty());
    assert_eq!(h.core.outbox_len(), 2);
    h.link_refuses = false;
    h.disconnect();
    h.connect();
    assert_eq!(
        h.event_types(),
        [
            "reference_established:fixture-a",
            "reference_established:pallet"
        ]
    );
}

#[test]
fn a_connect_publishes_everything_retained_and_states_are_renewed() {
    let mut h = Harness::restored(
        options(true),
        Restored {
            calibration: Some(calibration(431.0, "file:c.json", Some("ab"))),
            ..Restored::default()
        },
        None,
    );
    h.connect();
    assert_eq!(h.subscriptions, ["cellwatch/cell-a/request/+"]);
    let retained: Vec<&str> = h
        .published
        .iter()
        .filter(|p| p.retain)
        .map(|p| p.topic.as_str())
        .collect();
    for topic in [
        "cellwatch/cell-a/available",
        "cellwatch/cell-a/info",
        "cellwatch/cell-a/state",
        "cellwatch/cell-a/calibration",
        "homeassistant/binary_sensor/cell-a/fixture-a_problem/config",
    ] {
        assert!(retained.contains(&topic), "{topic} not in {retained:?}");
    }
    assert_eq!(
        h.last_on("cellwatch/cell-a/available").unwrap().payload,
        b"online"
    );
    assert_eq!(
        h.last_on("cellwatch/cell-a/state").unwrap().json()["state"],
        "starting"
    );
    h.establish();
    assert_eq!(
        h.last_on("cellwatch/cell-a/state").unwrap().json()["state"],
        "running"
    );
    // A still cell: each component's state again once state_interval_s (10 s) has passed.
    let count = |h: &Harness| {
        h.published
            .iter()
            .filter(|p| p.topic == "cellwatch/cell-a/component/pallet/state")
            .count()
    };
    // The frames at which the pallet's state went out: every 100 frames (10 s at 10 fps).
    let mut at = Vec::new();
    for _ in 0..250 {
        let before = count(&h);
        h.frames(1, |_, _| {});
        if count(&h) > before {
            at.push(h.frame);
        }
    }
    assert_eq!(at.len(), 2, "{at:?}");
    assert_eq!(at[1] - at[0], 100, "{at:?}");
    // A clean stop says offline, retained.
    let now = h.now();
    h.core.stop(now);
    h.apply();
    let last = h.published.last().unwrap();
    assert_eq!(
        (last.topic.as_str(), last.payload.as_slice(), last.retain),
        ("cellwatch/cell-a/available", &b"offline"[..], true)
    );
}

#[test]
fn faults_are_the_state_until_they_are_over_and_a_frame_does_not_hide_a_recalibration() {
    let mut h = Harness::new(options(true));
    h.connect();
    h.establish();
    let state = |h: &Harness| h.last_on("cellwatch/cell-a/state").unwrap().json();
    let now = h.now();
    h.core.source_failed(
        now,
        "camera source 'v4l2:/dev/video0': no frame within 2 s".into(),
    );
    h.apply();
    assert_eq!(state(&h)["state"], "fault");
    assert!(state(&h)["fault"].as_str().unwrap().contains("no frame"));
    assert_eq!(h.core.indication(now.monitor_s), Indication::Fault);
    h.frames(1, |_, _| {});
    assert_eq!(state(&h)["state"], "running");
    // A store that cannot be written: fault with the reason; the event still goes out.
    h.layout_fails = true;
    h.outbox_fails = true;
    h.frames(20, |f, c| {
        if f == 31 {
            c.world_from_component[0] = pose(3.0, 0.0, 0.0) * c.world_from_component[0];
        }
    });
    assert_eq!(h.event_types().last().unwrap(), "moved:fixture-a");
    assert_eq!(state(&h)["state"], "fault");
    assert!(
        state(&h)["fault"]
            .as_str()
            .unwrap()
            .contains("No space left on device"),
        "{}",
        state(&h)
    );
    assert_eq!(h.core.outbox_len(), 3, "the event is kept in memory");
    let moved_seq = 3;
    assert!(!h.outbox.contains_key(&moved_seq));
    // Space again (issue 17, defect 1): within STORE_RETRY_S the layout and the event that
    // were not written are, and the fault is over, with nothing else happening in the cell.
    h.layout_fails = false;
    h.outbox_fails = false;
    let layouts = h.layouts.len();
    h.frames((STORE_RETRY_S * FPS) as u64 + 1, |_, _| {});
    assert_eq!(state(&h)["state"], "running", "{}", state(&h));
    assert_eq!(h.layouts.len(), layouts + 1);
    assert!(
        h.outbox.contains_key(&moved_seq),
        "the event went to the outbox"
    );
    assert!(h.logs_contain("can be written again"));
    // A recalibration (no robot: a rebaseline) says `calibrating` while it runs, and frames
    // do not overwrite it.
    let mut o = options(true);
    o.recalibration.robot = true;
    let mut h = Harness::new(o);
    h.connect();
    h.establish();
    h.request("recalibrate", r#"{"request_id":"r"}"#, false);
    h.frames(3, |_, _| {});
    assert_eq!(state(&h)["state"], "calibrating");
    assert_eq!(h.core.state().0, "calibrating");
}

#[test]
fn a_full_outbox_drops_its_oldest_event_and_says_so() {
    let mut o = options(false);
    o.outbox_capacity = 2;
    let mut h = Harness::new(o);
    h.establish_offline();
    h.frames(20, |f, c| {
        if f == 30 {
            c.world_from_component[0] = pose(3.0, 0.0, 0.0) * c.world_from_component[0];
        }
    });
    assert_eq!(h.core.outbox_len(), 2);
    assert_eq!(h.outbox.keys().copied().collect::<Vec<_>>(), [2, 3]);
    assert!(h.effects.iter().any(|e| matches!(
        e,
        Effect::Log(LogLevel::Error, line) if line.contains("the oldest, number 1, was dropped")
    )));
}

#[test]
fn the_button_acknowledges_the_standing_alarms_and_a_new_one_shows_again() {
    let mut h = Harness::new(options(false));
    h.connect();
    h.establish();
    assert_eq!(h.core.indication(3.0), Indication::Running);
    h.frames(20, |f, c| {
        if f == 30 {
            c.world_from_component[0] = pose(6.0, 0.0, 0.0) * c.world_from_component[0];
        }
    });
    assert_eq!(h.core.indication(5.0), Indication::Alarm);
    let now = h.now();
    h.core.acknowledge(now);
    h.apply();
    assert_eq!(h.core.indication(5.0), Indication::Running);
    let ack = h.events().pop().unwrap();
    assert_eq!(ack["type"], "acknowledged");
    assert_eq!(ack["components"], serde_json::json!(["fixture-a"]));
    // The pallet goes missing: a new alarm shows on the LED.
    h.frames(320, |_, c| c.hidden[1] = true);
    assert_eq!(h.core.indication(40.0), Indication::Alarm);
}

#[test]
fn the_robot_base_is_watched_while_a_calibration_is_in_force() {
    use crate::monitor::robot_watch::RobotWatchOptions;
    use crate::robot::RobotModel;
    let mut o = options(false);
    o.robot_watch = Some(RobotWatchOptions::default());
    let mut h = Harness::new(o);
    h.connect();
    let robot = RobotModel::preset("ur3").unwrap();
    let record = calibration(431.3, "field recalibration", None);
    let (world_from_base, flange_from_tool) = record.transforms().unwrap();
    let stop = |h: &mut Harness, k: usize, world_from_base: &Pose| {
        let q: Vec<f64> = (0..6)
            .map(|j| ((k * 7 + j * 3) % 11) as f64 * 0.25 - 1.2)
            .collect();
        let base_from_flange = robot.base_from_flange(&q);
        let world_from_tool = world_from_base * base_from_flange * flange_from_tool;
        let now = h.now();
        let e = h
            .core
            .on_robot_stop(now, &base_from_flange, &world_from_tool);
        h.apply();
        e
    };
    // No calibration yet: nothing is watched.
    assert_eq!(stop(&mut h, 0, &world_from_base), None);
    assert!(h.core.robot_state().is_none());
    let now = h.now();
    h.core.install_calibration(now, record);
    h.apply();
    for k in 0..10 {
        assert_eq!(stop(&mut h, k, &world_from_base), None);
    }
    let moved = pose(2.0, 0.0, 0.0) * world_from_base;
    let events: Vec<_> = (10..30).filter_map(|k| stop(&mut h, k, &moved)).collect();
    assert_eq!(events.len(), 1, "{events:?}");
    let e = h.events().pop().unwrap();
    assert_eq!(
        (e["type"].as_str(), e["component"].as_str()),
        (Some("robot_moved"), Some("robot"))
    );
    assert!(
        (e["distance_mm"].as_f64().unwrap() - 2.0).abs() < 0.01,
        "{e}"
    );
    let state = h.last_on("cellwatch/cell-a/robot/state").unwrap();
    assert!(state.retain);
    assert_eq!(state.json()["status"], "moved");
    assert_eq!(state.json()["threshold_mm"], 1.5);
    assert_eq!(h.core.alarms().collect::<Vec<_>>(), ["robot"]);
}

/// Issue 17, defect 13: a broker that closes the connection right after accepting it, three
/// times in a row, is a client id in use elsewhere: an ERROR naming it, and `fault` in
/// `…/state` until a connection holds.
#[test]
fn connections_closed_right_after_the_connect_say_the_client_id_clashes() {
    let mut h = Harness::new(options(false));
    h.connect();
    h.establish();
    h.disconnect();
    for _ in 0..2 {
        h.connect();
        h.disconnect();
    }
    assert_eq!(
        h.core.state().0,
        "running",
        "two short ones are no pattern yet"
    );
    h.connect();
    h.disconnect();
    assert!(h.logs_contain(
        "another client is probably connected with this box's client id 'cellwatch-cell-a'"
    ));
    let (state, fault) = h.core.state();
    assert_eq!(state, "fault");
    assert!(fault
        .unwrap()
        .contains("client id 'cellwatch-cell-a' clashes"));
    h.connect();
    let published = h.last_on("cellwatch/cell-a/state").unwrap().json();
    assert_eq!(published["state"], "fault", "{published}");
    h.frames(40, |_, _| {});
    assert_eq!(h.core.state().0, "running");
    assert!(h.logs_contain("the connection holds again"));
    assert_eq!(
        h.last_on("cellwatch/cell-a/state").unwrap().json()["state"],
        "running"
    );
}

/// Issue 17, "also": a component whose views never get steady enough for its thresholds is
/// said so after NOT_ESTABLISHED_AFTER_S in view: a WARN with its noise and thresholds, and a
/// `note` in its state; the other component is established as usual.
#[test]
fn a_component_never_steady_enough_for_its_thresholds_is_said_so() {
    let mut o = options(false);
    o.components[0].threshold_mm = 0.005;
    let mut h = Harness::new(o);
    h.connect();
    h.frames((NOT_ESTABLISHED_AFTER_S * FPS) as u64 - 20, |_, _| {});
    assert!(!h.logs_contain("without a reference"), "too early");
    h.frames(40, |_, _| {});
    assert_eq!(h.event_types(), ["reference_established:pallet"]);
    assert!(h.logs_contain("fixture-a: in view for 30 s without a reference"));
    assert!(h.logs_contain("threshold_mm = 0.005"));
    let state = h
        .last_on("cellwatch/cell-a/component/fixture-a/state")
        .unwrap()
        .json();
    assert_eq!(state["has_reference"], false);
    assert!(
        state["note"]
            .as_str()
            .unwrap()
            .contains("not steady enough"),
        "{state}"
    );
    let pallet = h.component_state("pallet");
    assert!(pallet.get("note").is_none(), "{pallet}");
}

/// Issue 20, 5: each component's state gives the smallest move its views can tell; a threshold
/// below it for NOT_ESTABLISHED_AFTER_S (the views got noisier after the reference was taken:
/// dimmer light, a slower box) is said so: a `note` in its state while it lasts, one WARN.
#[test]
fn a_threshold_below_the_smallest_move_the_views_can_tell_is_said_so_once() {
    let mut o = options(false);
    o.components[0].threshold_mm = 0.2;
    let mut h = Harness::new(o);
    h.connect();
    // Established, its offsets observed for 10 s, and its state published again (every 10 s).
    h.frames(250, |_, _| {});
    let topic = "cellwatch/cell-a/component/fixture-a/state";
    let state = h.last_on(topic).unwrap().json();
    assert_eq!(state["has_reference"], true, "{state}");
    let quiet = state["min_detectable_mm"].as_f64().unwrap();
    assert!(quiet > 0.0 && quiet < 0.15, "{state}");
    assert!(state["min_detectable_deg"].as_f64().is_some(), "{state}");
    assert!(state.get("note").is_none(), "{state}");

    // Its views wander by 0.3 mm (the light flickering, say): the offset's rms grows within
    // seconds; 30 s later it is said.
    h.cell.wander_mm = 0.3;
    h.frames((NOT_ESTABLISHED_AFTER_S * FPS) as u64 - 20, |_, _| {});
    let said = "fixture-a: threshold_mm = 0.2 is below the smallest move its views can tell";
    assert!(!h.logs_contain(said), "too early");
    h.frames(300, |_, _| {});
    assert!(
        h.logs_contain(said),
        "{}\n{:?}",
        h.last_on(topic).unwrap().json(),
        h.event_types()
    );
    let state = h.last_on(topic).unwrap().json();
    let noisy = state["min_detectable_mm"].as_f64().unwrap();
    assert!(noisy > 0.2, "{state}");
    assert!(
        state["note"].as_str().unwrap().contains("false alarms"),
        "{state}"
    );
    let pallet = h.component_state("pallet");
    assert!(pallet.get("note").is_none(), "{pallet}");
    // Said once per start, however long it lasts.
    h.frames(400, |_, _| {});
    let warns = h
        .effects
        .iter()
        .filter(|e| matches!(e, Effect::Log(LogLevel::Warn, l) if l.contains(said)))
        .count();
    assert_eq!(warns, 1);
    // Steady again: the note goes once the offsets' average has forgotten the noise (its
    // 30 s average decays by e every 30 s).
    h.cell.wander_mm = 0.0;
    h.frames(2000, |_, _| {});
    let state = h.last_on(topic).unwrap().json();
    assert!(state.get("note").is_none(), "{state}");
    println!("fixture-a min_detectable_mm: {quiet:.4} steady, {noisy:.4} wandering by 0.3 mm");
}
