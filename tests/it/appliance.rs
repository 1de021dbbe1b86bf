//! The appliance core against a real mosquitto, with mosquitto_sub as the independent client:
//! a moved component is one event and a retained `moved` state; the events of a broker outage
//! arrive afterwards, none lost, also across a restart of the appliance; retained states come
//! back after a reconnect; commands are answered, and refused when malformed, retained,
//! disabled, or not signed with the right key.

use std::path::Path;
use std::time::{Duration, Instant};

use cellwatch::app::appliance::{Appliance, ApplianceOptions};
use cellwatch::geometry::Pose;
use cellwatch::monitor::{ComponentSpec, MonitorOptions, View};
use cellwatch::mqtt::link::{BrokerUrl, LinkOptions, MqttLink};
use cellwatch::publish::requests::CommandAuth;
use cellwatch::store::calibration::CalibrationRecord;
use nalgebra::{Translation3, UnitQuaternion, Vector3};

use crate::broker::{Broker, Received, Subscriber};
use crate::support::scratch_dir;

const FPS: f64 = 10.0;

fn pose(x: f64, y: f64, z: f64) -> Pose {
    Pose::from_parts(Translation3::new(x, y, z), UnitQuaternion::identity())
}

struct Cell {
    camera_from_world: Pose,
    world_from_component: Vec<Pose>,
    k: u64,
}

impl Cell {
    fn new() -> Cell {
        Cell {
            camera_from_world: Pose::from_parts(
                Translation3::new(20.0, -10.0, 1200.0),
                UnitQuaternion::from_euler_angles(3.0, 0.1, 0.2),
            ),
            world_from_component: vec![pose(300.0, 0.0, 0.0), pose(-250.0, 200.0, 20.0)],
            k: 0,
        }
    }

    /// A view with a little deterministic jitter (+-0.05 mm).
    fn view(&mut self) -> (Option<Pose>, Vec<Option<Pose>>) {
        self.k += 1;
        let j = 0.05 * (((self.k * 7919) % 21) as f64 / 10.0 - 1.0);
        let jitter = Pose::from_parts(
            Translation3::new(j, -j, 0.5 * j),
            UnitQuaternion::from_scaled_axis(Vector3::new(0.0, 0.0, j * 1e-4)),
        );
        let world = Some(jitter * self.camera_from_world);
        let comps = self
            .world_from_component
            .iter()
            .map(|w| Some(self.camera_from_world * w * jitter))
            .collect();
        (world, comps)
    }
}

fn options(state_dir: &Path, commands: bool) -> ApplianceOptions {
    ApplianceOptions {
        device_id: "cell-a".into(),
        prefix: "cellwatch".into(),
        components: ["fixture-a", "pallet"]
            .iter()
            .map(|n| ComponentSpec {
                name: n.to_string(),
                threshold_mm: 1.5,
                threshold_deg: 0.5,
            })
            .collect(),
        monitor: MonitorOptions::default(),
        commands,
        discovery_prefix: Some("homeassistant".into()),
        config_hash: "0".repeat(64),
        state_interval_s: 10.0,
        state_dir: state_dir.to_path_buf(),
        robot_watch: None,
        recalibration: Default::default(),
    }
}

fn link(url: &str, id: &str) -> MqttLink {
    MqttLink::start(LinkOptions {
        url: BrokerUrl::parse(url).unwrap(),
        client_id: id.into(),
        credentials: None,
        tls: None,
        keep_alive: Duration::from_secs(5),
        last_will: Some(("cellwatch/cell-a/available".into(), "offline".into())),
        queue: 256,
    })
    .unwrap()
}

/// Runs `frames` frames from frame number `start`, servicing the link between frames.
fn run(
    app: &mut Appliance,
    cell: &mut Cell,
    start: u64,
    frames: u64,
    mut change: impl FnMut(f64, &mut Cell),
) {
    for n in start..start + frames {
        let t = n as f64 / FPS;
        change(t, cell);
        let (world, comps) = cell.view();
        app.on_frame(
            t,
            1_765_630_000.0 + t,
            &View {
                camera_from_world: world,
                camera_from_component: &comps,
            },
        )
        .unwrap();
        app.service_link(Duration::from_millis(2), t, 1_765_630_000.0 + t)
            .unwrap();
    }
}

fn wait_connected(app: &mut Appliance) {
    let deadline = Instant::now() + Duration::from_secs(20);
    while !app.is_connected() {
        assert!(Instant::now() < deadline, "the appliance did not connect");
        app.service_link(Duration::from_millis(50), 0.0, 1_765_630_000.0)
            .unwrap();
    }
}

fn events(sub: &Subscriber) -> Vec<serde_json::Value> {
    sub.messages()
        .iter()
        .filter(|r| r.topic == "cellwatch/cell-a/events")
        .map(|r| serde_json::from_str(&r.payload).unwrap())
        .collect()
}

#[test]
fn a_moved_component_is_one_event_and_a_retained_moved_state() {
    let broker = Broker::start("appliance_moved");
    let state = scratch_dir("appliance_moved_state");
    let sub = Subscriber::start(broker.port, "cellwatch/cell-a/#");
    let mut app = Appliance::open(
        options(&state, false),
        Some(link(&broker.url(), "cw-app-moved")),
        None,
    )
    .unwrap();
    wait_connected(&mut app);
    let mut cell = Cell::new();
    // First start: the references are established from the first steady views.
    run(&mut app, &mut cell, 0, 50, |_, _| {});
    // fixture-a pushed 3 mm at t = 5 s.
    run(&mut app, &mut cell, 50, 50, |t, c| {
        if (t - 5.0).abs() < 1e-9 {
            c.world_from_component[0] = pose(3.0, 0.0, 0.0) * c.world_from_component[0];
        }
    });
    assert!(app
        .flush(Duration::from_secs(10), 10.0, 1_765_630_010.0)
        .unwrap());
    let moved = sub
        .wait_for(
            |r| r.topic == "cellwatch/cell-a/events" && r.payload.contains("\"moved\""),
            Duration::from_secs(5),
        )
        .expect("a moved event");
    let e: serde_json::Value = serde_json::from_str(&moved.payload).unwrap();
    assert_eq!(e["component"], "fixture-a");
    assert!(
        (e["distance_mm"].as_f64().unwrap() - 3.0).abs() < 0.2,
        "{e}"
    );
    let kinds: Vec<String> = events(&sub)
        .iter()
        .map(|e| format!("{}:{}", e["type"], e["component"]))
        .collect();
    assert_eq!(
        kinds,
        vec![
            "\"reference_established\":\"fixture-a\"",
            "\"reference_established\":\"pallet\"",
            "\"moved\":\"fixture-a\""
        ]
    );
    // The retained state: a new subscriber gets it from the broker.
    let late = Subscriber::start(broker.port, "cellwatch/cell-a/component/+/state");
    let r = late
        .wait_for(
            |r| r.topic.ends_with("fixture-a/state") && r.retained,
            Duration::from_secs(5),
        )
        .expect("a retained state");
    let s: serde_json::Value = serde_json::from_str(&r.payload).unwrap();
    assert_eq!(s["status"], "moved");
    assert!(s["noise_mm"].as_f64().unwrap() < 0.5);
    let r = late
        .wait_for(
            |r| r.topic.ends_with("pallet/state") && r.retained,
            Duration::from_secs(5),
        )
        .unwrap();
    assert!(r.payload.contains("\"status\":\"ok\""));
    // Home Assistant discovery is retained too.
    let ha = Subscriber::start(broker.port, "homeassistant/#");
    assert!(ha
        .wait_for(
            |r| r.topic == "homeassistant/binary_sensor/cell-a/fixture-a_problem/config"
                && r.retained,
            Duration::from_secs(5)
        )
        .is_some());
    app.shutdown();
    assert!(sub
        .wait_for(
            |r: &Received| r.topic == "cellwatch/cell-a/available" && r.payload == "offline",
            Duration::from_secs(5)
        )
        .is_some());
}

#[test]
fn events_of_a_broker_outage_arrive_afterwards_also_across_a_restart() {
    let mut broker = Broker::start("appliance_outage");
    let state = scratch_dir("appliance_outage_state");
    let sub = Subscriber::start(broker.port, "cellwatch/cell-a/events");
    let mut app = Appliance::open(
        options(&state, false),
        Some(link(&broker.url(), "cw-app-outage")),
        None,
    )
    .unwrap();
    wait_connected(&mut app);
    let mut cell = Cell::new();
    run(&mut app, &mut cell, 0, 30, |_, _| {});
    assert!(app
        .flush(Duration::from_secs(10), 3.0, 1_765_630_003.0)
        .unwrap());
    assert_eq!(events(&sub).len(), 2, "the references were established");

    // The broker goes away; fixture-a moves, then pallet; the appliance is restarted in the
    // middle of the outage (its outbox is all that survives).
    broker.stop();
    run(&mut app, &mut cell, 30, 30, |t, c| {
        if (t - 3.5).abs() < 1e-9 {
            c.world_from_component[0] = pose(4.0, 0.0, 0.0) * c.world_from_component[0];
        }
    });
    drop(app);
    let mut app = Appliance::open(
        options(&state, false),
        Some(link(&broker.url(), "cw-app-outage-2")),
        None,
    )
    .unwrap();
    run(&mut app, &mut cell, 60, 30, |t, c| {
        if (t - 6.5).abs() < 1e-9 {
            c.world_from_component[1] = pose(0.0, -5.0, 0.0) * c.world_from_component[1];
        }
    });
    assert!(app.outbox_len() >= 2, "both events wait in the outbox");
    broker.restart();
    // The first subscriber lost its subscription with the broker; a fresh one subscribes
    // before the appliance handles its reconnect (the link reports it; the appliance acts on
    // it in wait_connected), so it sees everything the appliance sends afterwards.
    drop(sub);
    let sub = Subscriber::start(broker.port, "cellwatch/cell-a/events");
    wait_connected(&mut app);
    assert!(
        app.flush(Duration::from_secs(20), 9.0, 1_765_630_009.0)
            .unwrap(),
        "the outbox drained"
    );
    let deadline = Instant::now() + Duration::from_secs(5);
    while events(&sub).len() < 4 && Instant::now() < deadline {
        std::thread::sleep(Duration::from_millis(50));
    }
    let got = events(&sub);
    let moved: Vec<&serde_json::Value> = got.iter().filter(|e| e["type"] == "moved").collect();
    // Only the two moves: what was acknowledged before the outage is not sent again.
    assert_eq!(moved.len(), 2, "{got:?}");
    assert_eq!(moved[0]["component"], "fixture-a");
    assert_eq!(moved[1]["component"], "pallet");
    assert_ne!(moved[0]["id"], moved[1]["id"]);
    // The restarted appliance kept the stored reference (no second establishment) and knew
    // fixture-a was already moved (no second alarm).
    assert_eq!(got.len(), 2, "{got:?}");
}

/// Publishes `payload` on a request topic with mosquitto_pub (retained with `retain`).
fn request(port: u16, command: &str, payload: &str, retain: bool) {
    let mut cmd = std::process::Command::new("/usr/bin/mosquitto_pub");
    cmd.args([
        "-h",
        "127.0.0.1",
        "-p",
        &port.to_string(),
        "-q",
        "1",
        "-t",
        &format!("cellwatch/cell-a/request/{command}"),
        "-m",
        payload,
    ]);
    if retain {
        cmd.arg("-r");
    }
    assert!(cmd.status().unwrap().success());
}

fn response(
    app: &mut Appliance,
    cell: &mut Cell,
    sub: &Subscriber,
    start: u64,
    id: &str,
) -> serde_json::Value {
    let deadline = Instant::now() + Duration::from_secs(10);
    let mut n = start;
    loop {
        run(app, cell, n, 1, |_, _| {});
        n += 1;
        if let Some(r) = sub
            .messages()
            .iter()
            .find(|r| r.topic.contains("/response/") && r.payload.contains(&format!("\"{id}\"")))
        {
            return serde_json::from_str(&r.payload).unwrap();
        }
        assert!(Instant::now() < deadline, "no response to {id}");
    }
}

#[test]
fn commands_are_answered_and_bad_ones_change_nothing() {
    let broker = Broker::start("appliance_commands");
    let state = scratch_dir("appliance_commands_state");
    let key_text = "a test key of thirty-two bytes!!";
    let auth = CommandAuth::from_key_file_bytes(key_text.as_bytes()).unwrap();
    let sub = Subscriber::start(broker.port, "cellwatch/cell-a/#");
    // A retained request, there before the appliance subscribes, arrives flagged retained at
    // its subscription and is ignored (no response, no change): it would act again at every
    // connect otherwise.
    let inner_r = format!(r#"{{"cmd":"rebaseline","ts":1765630000,"request_id":"kept"}}"#);
    request(
        broker.port,
        "rebaseline",
        &serde_json::json!({"request": inner_r, "hmac": auth.sign(&inner_r)}).to_string(),
        true,
    );
    let mut app = Appliance::open(
        options(&state, true),
        Some(link(&broker.url(), "cw-app-commands")),
        Some(CommandAuth::from_key_file_bytes(key_text.as_bytes()).unwrap()),
    )
    .unwrap();
    wait_connected(&mut app);
    let mut cell = Cell::new();
    run(&mut app, &mut cell, 0, 30, |_, _| {});
    // Move fixture-a so a rebaseline has something to change.
    run(&mut app, &mut cell, 30, 20, |t, c| {
        if (t - 3.0).abs() < 1e-9 {
            c.world_from_component[0] = pose(6.0, 0.0, 0.0) * c.world_from_component[0];
        }
    });
    assert_eq!(app.monitor().state(0).unwrap().status.as_str(), "moved");

    // Unsigned, wrongly signed and replayed requests are refused and change nothing.
    request(
        broker.port,
        "rebaseline",
        r#"{"request_id":"plain"}"#,
        false,
    );
    let r = response(&mut app, &mut cell, &sub, 50, "plain");
    assert_eq!(r["status"], "error");
    assert!(
        r["error"].as_str().unwrap().contains("not authenticated"),
        "{r}"
    );
    let now = 1_765_630_005.0;
    let inner = format!(
        r#"{{"cmd":"rebaseline","ts":{now},"request_id":"forged","component":"fixture-a"}}"#
    );
    let forged = CommandAuth::from_key_file_bytes(b"the wrong key, also long enough").unwrap();
    request(
        broker.port,
        "rebaseline",
        &serde_json::json!({"request": inner, "hmac": forged.sign(&inner), "request_id": "forged"})
            .to_string(),
        false,
    );
    let r = response(&mut app, &mut cell, &sub, 60, "forged");
    assert!(
        r["error"].as_str().unwrap().contains("does not match"),
        "{r}"
    );
    assert_eq!(app.monitor().state(0).unwrap().status.as_str(), "moved");

    // A signed one works, once.
    let inner =
        format!(r#"{{"cmd":"rebaseline","ts":{now},"request_id":"good","component":"fixture-a"}}"#);
    let signed = serde_json::json!({"request": inner, "hmac": auth.sign(&inner)}).to_string();
    request(broker.port, "rebaseline", &signed, false);
    let r = response(&mut app, &mut cell, &sub, 70, "good");
    assert_eq!(r["status"], "ok", "{r}");
    assert_eq!(r["rebaselined"], serde_json::json!(["fixture-a"]));
    assert_eq!(app.monitor().state(0).unwrap().status.as_str(), "ok");
    request(broker.port, "rebaseline", &signed, false);
    let deadline = Instant::now() + Duration::from_secs(5);
    let mut n = 80;
    let replay = loop {
        run(&mut app, &mut cell, n, 1, |_, _| {});
        n += 1;
        let errors: Vec<Received> = sub
            .messages()
            .into_iter()
            .filter(|r| r.topic.ends_with("/response/rebaseline") && r.payload.contains("replay"))
            .collect();
        if let Some(r) = errors.first() {
            break r.clone();
        }
        assert!(Instant::now() < deadline, "no replay refusal");
    };
    assert!(replay.payload.contains("\"good\""));
    assert!(
        !sub.messages()
            .iter()
            .any(|r| r.topic.contains("/response/") && r.payload.contains("\"kept\"")),
        "a retained request was acted on"
    );

    // Malformed and unknown commands get an error response.
    let status_inner = format!(r#"{{"cmd":"reboot","ts":{now},"request_id":"unknown"}}"#);
    request(
        broker.port,
        "reboot",
        &serde_json::json!({"request": status_inner, "hmac": auth.sign(&status_inner)}).to_string(),
        false,
    );
    let r = response(&mut app, &mut cell, &sub, 100, "unknown");
    assert!(
        r["error"].as_str().unwrap().contains("unknown command"),
        "{r}"
    );
    request(broker.port, "status", "this is not json", false);
    let deadline = Instant::now() + Duration::from_secs(5);
    let mut n = 110;
    loop {
        run(&mut app, &mut cell, n, 1, |_, _| {});
        n += 1;
        if sub
            .messages()
            .iter()
            .any(|r| r.topic.ends_with("/response/status") && r.payload.contains("not UTF-8 JSON"))
        {
            break;
        }
        assert!(
            Instant::now() < deadline,
            "no error response for a non-JSON request"
        );
    }
    app.shutdown();
}

fn calibration(x_mm: f64, source: &str, sha: Option<&str>) -> CalibrationRecord {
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

#[test]
fn the_calibration_in_force_is_retained_named_by_info_and_its_history_answered() {
    let broker = Broker::start("appliance_calibration");
    let state = scratch_dir("appliance_calibration_state");
    let mut app = Appliance::open(
        options(&state, true),
        Some(link(&broker.url(), "cw-app-calibration")),
        None,
    )
    .unwrap();
    wait_connected(&mut app);
    let first = calibration(431.3, "file:/etc/cellwatch/calibration.json", Some("ab"));
    let second = calibration(432.1, "field recalibration", None);
    assert_ne!(first.id, second.id);
    assert_eq!(app.install_calibration(first.clone()).unwrap(), 1);
    assert_eq!(app.install_calibration(second.clone()).unwrap(), 2);
    let mut cell = Cell::new();
    run(&mut app, &mut cell, 0, 5, |_, _| {});
    app.shutdown();

    // A restart (a new process would do the same): the newest stays in force, and a new
    // subscriber finds it retained, with the id that `…/info` names.
    let mut app = Appliance::open(
        options(&state, true),
        Some(link(&broker.url(), "cw-app-calibration-2")),
        None,
    )
    .unwrap();
    assert_eq!(app.calibration().unwrap().id, second.id);
    wait_connected(&mut app);
    run(&mut app, &mut cell, 5, 5, |_, _| {});
    let sub = Subscriber::start(broker.port, "cellwatch/cell-a/#");
    let retained = |topic: &str| -> serde_json::Value {
        let deadline = Instant::now() + Duration::from_secs(10);
        loop {
            if let Some(r) = sub.messages().iter().rev().find(|r| r.topic == topic) {
                return serde_json::from_str(&r.payload).unwrap();
            }
            assert!(Instant::now() < deadline, "nothing retained on {topic}");
            std::thread::sleep(Duration::from_millis(50));
        }
    };
    let c = retained("cellwatch/cell-a/calibration");
    assert_eq!(c["id"], second.id.as_str());
    assert_eq!(c["ts"], "2026-12-13T12:00:00Z");
    assert_eq!(c["base"]["translation_mm"][0], 432.1);
    assert_eq!(c["model"], "rigid");
    let info = retained("cellwatch/cell-a/info");
    assert_eq!(info["calibration_id"], second.id.as_str());
    assert_eq!(info["calibration_ts"], "2026-12-13T12:00:00Z");

    request(
        broker.port,
        "calibration",
        r#"{"request_id":"hist"}"#,
        false,
    );
    let r = response(&mut app, &mut cell, &sub, 10, "hist");
    assert_eq!(r["status"], "ok", "{r}");
    assert_eq!(r["in_force"], second.id.as_str());
    let history = r["history"].as_array().unwrap();
    assert_eq!(history.len(), 2, "{r}");
    assert_eq!(history[0]["id"], first.id.as_str());
    assert_eq!(history[0]["source"], "file:/etc/cellwatch/calibration.json");
    assert_eq!(history[0]["in_force"], false);
    assert_eq!(history[1]["id"], second.id.as_str());
    assert_eq!(history[1]["in_force"], true);
    app.shutdown();

    // The newest version torn by hand: named, and the previous one is in force.
    std::fs::write(state.join("calibration/calibration-000002.json"), "{").unwrap();
    let mut app = Appliance::open(options(&state, true), None, None).unwrap();
    assert_eq!(app.calibration().unwrap().id, first.id);
    let notes: Vec<String> = app.take_notes().into_iter().map(|n| n.1).collect();
    let notes = notes.join("\n");
    assert!(notes.contains("calibration-000002.json"), "{notes}");
}

#[test]
fn the_robot_base_is_watched_while_a_calibration_is_in_force() {
    use cellwatch::monitor::robot_watch::RobotWatchOptions;
    use cellwatch::robot::RobotModel;
    let broker = Broker::start("appliance_robot");
    let state = scratch_dir("appliance_robot_state");
    let mut opts = options(&state, false);
    opts.robot_watch = Some(RobotWatchOptions::default());
    let mut app = Appliance::open(opts, Some(link(&broker.url(), "cw-app-robot")), None).unwrap();
    wait_connected(&mut app);
    let sub = Subscriber::start(broker.port, "cellwatch/cell-a/#");
    let robot = RobotModel::preset("ur3").unwrap();
    let record = calibration(431.3, "field recalibration", None);
    let (world_from_base, flange_from_tool) = record.transforms().unwrap();
    let stop = |app: &mut Appliance, k: usize, world_from_base: &Pose| {
        let q: Vec<f64> = (0..6)
            .map(|j| ((k * 7 + j * 3) % 11) as f64 * 0.25 - 1.2)
            .collect();
        let base_from_flange = robot.base_from_flange(&q);
        let world_from_tool = world_from_base * base_from_flange * flange_from_tool;
        app.on_robot_stop(
            &base_from_flange,
            &world_from_tool,
            1_765_630_000.0 + k as f64,
        )
        .unwrap()
    };
    // No calibration yet: nothing is watched.
    assert_eq!(stop(&mut app, 0, &world_from_base), None);
    assert!(app.robot_state().is_none());
    app.install_calibration(record).unwrap();
    for k in 0..10 {
        assert_eq!(stop(&mut app, k, &world_from_base), None);
    }
    let moved = pose(2.0, 0.0, 0.0) * world_from_base;
    let events: Vec<_> = (10..30).filter_map(|k| stop(&mut app, k, &moved)).collect();
    assert_eq!(events.len(), 1, "{events:?}");
    app.service_link(Duration::from_millis(200), 3.0, 1_765_630_030.0)
        .unwrap();
    let deadline = Instant::now() + Duration::from_secs(10);
    loop {
        let ev = events_of(&sub, "robot_moved");
        if let Some(e) = ev.first() {
            assert_eq!(e["component"], "robot");
            assert!(
                (e["distance_mm"].as_f64().unwrap() - 2.0).abs() < 0.01,
                "{e}"
            );
            break;
        }
        assert!(Instant::now() < deadline, "no robot_moved event");
        app.service_link(Duration::from_millis(50), 3.0, 1_765_630_030.0)
            .unwrap();
    }
    // Retained: a subscriber that comes later finds the robot's state.
    let later = Subscriber::start(broker.port, "cellwatch/cell-a/robot/state");
    let deadline = Instant::now() + Duration::from_secs(10);
    let state = loop {
        if let Some(r) = later.messages().into_iter().find(|r| r.retained) {
            break serde_json::from_str::<serde_json::Value>(&r.payload).unwrap();
        }
        assert!(Instant::now() < deadline, "no retained robot state");
        std::thread::sleep(Duration::from_millis(50));
    };
    assert_eq!(state["status"], "moved");
    assert_eq!(state["threshold_mm"], 1.5);
    assert!(
        (state["distance_mm"].as_f64().unwrap() - 2.0).abs() < 0.01,
        "{state}"
    );
}

fn events_of(sub: &Subscriber, kind: &str) -> Vec<serde_json::Value> {
    events(sub)
        .into_iter()
        .filter(|e| e["type"] == kind)
        .collect()
}

#[test]
fn the_button_acknowledges_and_recalibrates_and_the_led_says_so() {
    use cellwatch::app::controls::Controls;
    use cellwatch::hw::fake::{FakeButton, FakeLed};
    use cellwatch::hw::Indication;
    let broker = Broker::start("appliance_button");
    let state = scratch_dir("appliance_button_state");
    let sub = Subscriber::start(broker.port, "cellwatch/cell-a/#");
    let mut app = Appliance::open(
        options(&state, true),
        Some(link(&broker.url(), "cw-app-button")),
        None,
    )
    .unwrap();
    wait_connected(&mut app);
    let (button, led) = (FakeButton::new(), FakeLed::new());
    let (press, lamp) = (button.handle(), led.handle());
    let mut controls = Controls::new(Some((Box::new(button), 30)), Some(Box::new(led)), 0);
    let mut cell = Cell::new();
    // Frames at 10 fps; the controls tick with every frame, as in `run`.
    let frames = |app: &mut Appliance,
                  cell: &mut Cell,
                  controls: &mut Controls,
                  from: u64,
                  n: u64,
                  before: &mut dyn FnMut(u64, &mut Cell)| {
        for k in from..from + n {
            before(k, cell);
            run(app, cell, k, 1, |_, _| {});
            let t = k as f64 / FPS;
            controls
                .tick(app, (t * 1000.0) as u64, t, 1_765_630_000.0 + t)
                .unwrap();
        }
    };
    frames(&mut app, &mut cell, &mut controls, 0, 30, &mut |_, _| {});
    assert_eq!(controls.indication(), Some(Indication::Running));
    // fixture-a pushed by 6 mm: an alarm, and the LED blinks it.
    frames(&mut app, &mut cell, &mut controls, 30, 20, &mut |k, c| {
        if k == 30 {
            c.world_from_component[0] = pose(6.0, 0.0, 0.0) * c.world_from_component[0];
        }
    });
    assert_eq!(controls.indication(), Some(Indication::Alarm));
    let blinks = lamp.writes().len();
    // A short press (0.3 s): acknowledged, the LED back to running.
    press.press();
    frames(&mut app, &mut cell, &mut controls, 50, 3, &mut |_, _| {});
    press.release();
    frames(&mut app, &mut cell, &mut controls, 53, 3, &mut |_, _| {});
    assert_eq!(controls.indication(), Some(Indication::Running));
    // A long press (3.5 s): the recalibration rebaselines (this build has no robot wiring).
    press.press();
    frames(&mut app, &mut cell, &mut controls, 56, 35, &mut |_, _| {});
    press.release();
    frames(&mut app, &mut cell, &mut controls, 91, 5, &mut |_, _| {});
    assert_eq!(
        controls.indication(),
        Some(Indication::RecalibrationSucceeded)
    );
    assert_eq!(app.monitor().state(0).unwrap().status.as_str(), "ok");
    assert!(lamp.writes().len() > blinks, "the LED was not written");
    // The same over MQTT; a cancel with nothing running is refused.
    request(broker.port, "recalibrate", r#"{"request_id":"rc1"}"#, false);
    let r = response(&mut app, &mut cell, &sub, 96, "rc1");
    assert_eq!(r["status"], "ok", "{r}");
    request(broker.port, "cancel", r#"{"request_id":"cc1"}"#, false);
    let r = response(&mut app, &mut cell, &sub, 120, "cc1");
    assert_eq!(r["status"], "error", "{r}");
    assert!(
        r["error"]
            .as_str()
            .unwrap()
            .contains("no recalibration is running"),
        "{r}"
    );
    run(&mut app, &mut cell, 150, 5, |_, _| {});

    let seen = events(&sub);
    let of = |kind: &str| {
        seen.iter()
            .filter(|e| e["type"] == kind)
            .cloned()
            .collect::<Vec<_>>()
    };
    let ack = of("acknowledged");
    assert_eq!(ack.len(), 1, "{seen:?}");
    assert_eq!(ack[0]["components"], serde_json::json!(["fixture-a"]));
    let recal = of("recalibrated");
    assert_eq!(recal.len(), 2, "{seen:?}");
    assert_eq!(
        recal[0]["components"],
        serde_json::json!(["fixture-a", "pallet"])
    );
    assert!(of("recalibration_failed").is_empty(), "{seen:?}");
}

#[test]
fn a_robot_recalibration_installs_only_a_passed_result_and_says_what_changed() {
    use cellwatch::protocol::recalibration::{Action, Input, RecalibrationOptions, Trigger};
    let broker = Broker::start("appliance_robot_recalibration");
    let state = scratch_dir("appliance_robot_recalibration_state");
    let mut opts = options(&state, false);
    opts.recalibration = RecalibrationOptions {
        robot: true,
        program: Some("cellwatch_path.urp".into()),
        ..RecalibrationOptions::default()
    };
    let mut app = Appliance::open(opts, Some(link(&broker.url(), "cw-app-recal")), None).unwrap();
    wait_connected(&mut app);
    let sub = Subscriber::start(broker.port, "cellwatch/cell-a/#");
    let mut cell = Cell::new();
    run(&mut app, &mut cell, 0, 30, |_, _| {});
    let old = calibration(431.3, "file:/etc/cellwatch/calibration.json", Some("ab"));
    app.install_calibration(old.clone()).unwrap();

    // A failing gate: the old calibration stays in force and the reason is the event's.
    app.recalibration_input(Input::Start(Trigger::Button), 3.0, 1_765_630_003.0)
        .unwrap();
    assert_eq!(app.state().0, "calibrating");
    assert_eq!(
        app.take_robot_actions(),
        [Action::StartProgram("cellwatch_path.urp".into())]
    );
    let t = 1_765_630_004.0;
    app.recalibration_input(Input::ProgramStarted, 4.0, t)
        .unwrap();
    assert_eq!(app.take_robot_actions(), [Action::BeginRecording]);
    app.recalibration_input(Input::PoseStored { poses: 3 }, 5.0, t)
        .unwrap();
    app.recalibration_input(Input::ProgramStopped, 6.0, t)
        .unwrap();
    assert_eq!(
        app.take_robot_actions(),
        [Action::EndRecording, Action::Solve]
    );
    app.recalibration_solved(
        Err("base parameter z0 is not determined by the data".into()),
        7.0,
        t,
    )
    .unwrap();
    assert_eq!(app.calibration().unwrap().id, old.id);
    assert_eq!(app.state().0, "running");

    // A passing one: installed, and the event says how far base and tool moved.
    app.recalibration_input(Input::Start(Trigger::Button), 8.0, t)
        .unwrap();
    app.take_robot_actions();
    app.recalibration_input(Input::ProgramStarted, 9.0, t)
        .unwrap();
    app.recalibration_input(Input::PoseStored { poses: 12 }, 10.0, t)
        .unwrap();
    app.recalibration_input(Input::ProgramStopped, 11.0, t)
        .unwrap();
    app.take_robot_actions();
    let new = calibration(433.3, "field recalibration", None);
    app.recalibration_solved(Ok(new.clone()), 12.0, t).unwrap();
    assert_eq!(app.calibration().unwrap().id, new.id);
    assert_eq!(
        app.calibrations().load().unwrap().current.unwrap().1.id,
        new.id
    );

    let deadline = Instant::now() + Duration::from_secs(10);
    let (failed, done) = loop {
        app.service_link(Duration::from_millis(50), 12.0, t)
            .unwrap();
        let (f, d) = (
            events_of(&sub, "recalibration_failed"),
            events_of(&sub, "recalibrated"),
        );
        if !f.is_empty() && !d.is_empty() {
            break (f, d);
        }
        assert!(Instant::now() < deadline, "no recalibration events");
    };
    assert_eq!(failed.len(), 1);
    assert!(
        failed[0]["reason"]
            .as_str()
            .unwrap()
            .contains("z0 is not determined"),
        "{}",
        failed[0]
    );
    assert_eq!(done.len(), 1);
    let c = &done[0]["calibration"];
    assert_eq!(c["id"], new.id.as_str());
    assert_eq!(c["previous_id"], old.id.as_str());
    assert!(
        (c["base_change_mm"].as_f64().unwrap() - 2.0).abs() < 1e-9,
        "{c}"
    );
    assert_eq!(c["tool_change_mm"].as_f64().unwrap(), 0.0);
}
