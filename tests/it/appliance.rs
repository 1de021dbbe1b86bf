//! The appliance (its core and shell) against a real mosquitto, with mosquitto_sub as the
//! independent client, and against its real state directory: a moved component is one event
//! and a retained `moved` state; the events of a broker outage arrive afterwards, none lost,
//! also across a restart of the appliance; signed commands over the broker; the calibration in
//! force survives a restart and a torn version; the button and LED. Every decision is also
//! unit-tested without a broker (`src/appliance/tests/`); these hold the shell's IO.

use std::time::{Duration, Instant};

use cellwatch::app::appliance::Appliance;
use cellwatch::appliance::{ApplianceOptions, Now};
use cellwatch::calibrate::record::CalibrationRecord;
use cellwatch::geometry::Pose;
use cellwatch::monitor::{ComponentSpec, View};
use cellwatch::mqtt::link::{BrokerUrl, LinkOptions, MqttLink};
use cellwatch::publish::requests::CommandAuth;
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

fn options(commands: bool) -> ApplianceOptions {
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

fn link(url: &str, id: &str) -> MqttLink {
    MqttLink::start(LinkOptions {
        url: BrokerUrl::parse(url).unwrap(),
        client_id: id.into(),
        credentials: None,
        tls: None,
        keep_alive: Duration::from_secs(5),
        last_will: Some(cellwatch::mqtt::link::Will::fixed(
            "cellwatch/cell-a/available".into(),
            b"offline",
            true,
        )),
        drop_unsent_on_disconnect: false,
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
        let view = View {
            camera_from_world: world,
            camera_from_component: &comps,
        };
        app.step(|core| core.on_frame(at(t), &view)).unwrap();
        app.service_link(Duration::from_millis(2), at(t)).unwrap();
    }
}

/// The clocks at `t` s into a test.
fn at(t: f64) -> Now {
    Now {
        monitor_s: t,
        unix_s: 1_765_630_000.0 + t,
    }
}

fn wait_connected(app: &mut Appliance) {
    let deadline = Instant::now() + Duration::from_secs(20);
    while !app.core().is_connected() {
        assert!(Instant::now() < deadline, "the appliance did not connect");
        app.service_link(Duration::from_millis(50), at(0.0))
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
        &state,
        options(false),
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
    assert!(app.flush(Duration::from_secs(10), at(10.0)).unwrap());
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
    app.shutdown(at(20.0));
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
        &state,
        options(false),
        Some(link(&broker.url(), "cw-app-outage")),
        None,
    )
    .unwrap();
    wait_connected(&mut app);
    let mut cell = Cell::new();
    run(&mut app, &mut cell, 0, 30, |_, _| {});
    assert!(app.flush(Duration::from_secs(10), at(3.0)).unwrap());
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
        &state,
        options(false),
        Some(link(&broker.url(), "cw-app-outage-2")),
        None,
    )
    .unwrap();
    run(&mut app, &mut cell, 60, 30, |t, c| {
        if (t - 6.5).abs() < 1e-9 {
            c.world_from_component[1] = pose(0.0, -5.0, 0.0) * c.world_from_component[1];
        }
    });
    assert!(
        app.core().outbox_len() >= 2,
        "both events wait in the outbox"
    );
    broker.restart();
    // The first subscriber lost its subscription with the broker; a fresh one subscribes
    // before the appliance handles its reconnect (the link reports it; the appliance acts on
    // it in wait_connected), so it sees everything the appliance sends afterwards.
    drop(sub);
    let sub = Subscriber::start(broker.port, "cellwatch/cell-a/events");
    wait_connected(&mut app);
    assert!(
        app.flush(Duration::from_secs(20), at(9.0)).unwrap(),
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
fn signed_commands_act_over_the_broker_and_a_retained_one_does_not() {
    let broker = Broker::start("appliance_commands");
    let state = scratch_dir("appliance_commands_state");
    let key_text = "a test key of thirty-two bytes!!";
    let auth = CommandAuth::from_key_file_bytes(key_text.as_bytes()).unwrap();
    let sub = Subscriber::start(broker.port, "cellwatch/cell-a/#");
    // A retained request, there before the appliance subscribes, arrives flagged retained at
    // its subscription and is ignored (no response, no change).
    let inner_r = r#"{"cmd":"rebaseline","device":"cell-a","prefix":"cellwatch","ts":1765630000,"request_id":"kept"}"#;
    request(
        broker.port,
        "rebaseline",
        &serde_json::json!({"request": inner_r, "hmac": auth.sign(inner_r)}).to_string(),
        true,
    );
    let mut app = Appliance::open(
        &state,
        options(true),
        Some(link(&broker.url(), "cw-app-commands")),
        Some(CommandAuth::from_key_file_bytes(key_text.as_bytes()).unwrap()),
    )
    .unwrap();
    wait_connected(&mut app);
    let mut cell = Cell::new();
    run(&mut app, &mut cell, 0, 30, |_, _| {});
    run(&mut app, &mut cell, 30, 20, |t, c| {
        if (t - 3.0).abs() < 1e-9 {
            c.world_from_component[0] = pose(6.0, 0.0, 0.0) * c.world_from_component[0];
        }
    });
    assert_eq!(
        app.core().monitor().state(0).unwrap().status.as_str(),
        "moved"
    );
    // Unsigned: refused.
    request(
        broker.port,
        "rebaseline",
        r#"{"request_id":"plain"}"#,
        false,
    );
    let r = response(&mut app, &mut cell, &sub, 50, "plain");
    assert!(
        r["error"].as_str().unwrap().contains("not authenticated"),
        "{r}"
    );
    // Signed: it acts.
    let now = 1_765_630_005.0;
    let inner = format!(
        r#"{{"cmd":"rebaseline","device":"cell-a","prefix":"cellwatch","ts":{now},"request_id":"good","component":"fixture-a"}}"#
    );
    let signed = serde_json::json!({"request": inner, "hmac": auth.sign(&inner)}).to_string();
    // Published retained while the box is connected: the broker hands it on unflagged, so it
    // acts (once), and the box clears it from the broker (issue 17, defect 6).
    request(broker.port, "rebaseline", &signed, true);
    let r = response(&mut app, &mut cell, &sub, 60, "good");
    assert_eq!(r["status"], "ok", "{r}");
    assert_eq!(r["rebaselined"], serde_json::json!(["fixture-a"]));
    assert_eq!(app.core().monitor().state(0).unwrap().status.as_str(), "ok");
    assert!(
        !sub.messages()
            .iter()
            .any(|r| r.topic.contains("/response/") && r.payload.contains("\"kept\"")),
        "a retained request was acted on"
    );
    run(&mut app, &mut cell, 70, 5, |_, _| {});
    assert_eq!(
        retained_on(broker.port, "cellwatch/cell-a/request/rebaseline"),
        "",
        "a request stayed retained on the broker"
    );
    app.shutdown(at(7.5));
    // Restarted (issue 17, defect 4): the same signed request 3 s later is a replay still.
    let mut app = Appliance::open(
        &state,
        options(true),
        Some(link(&broker.url(), "cw-app-commands")),
        Some(CommandAuth::from_key_file_bytes(key_text.as_bytes()).unwrap()),
    )
    .unwrap();
    wait_connected(&mut app);
    request(broker.port, "rebaseline", &signed, false);
    let deadline = Instant::now() + Duration::from_secs(10);
    let mut n = 80;
    let refused = loop {
        run(&mut app, &mut cell, n, 1, |_, _| {});
        n += 1;
        let answers: Vec<String> = sub
            .messages()
            .iter()
            .filter(|r| r.topic == "cellwatch/cell-a/response/rebaseline")
            .map(|r| r.payload.clone())
            .filter(|p| p.contains("\"good\""))
            .collect();
        if answers.len() >= 2 {
            break answers[1].clone();
        }
        assert!(
            Instant::now() < deadline,
            "no answer to the replay: {answers:?}"
        );
    };
    assert!(refused.contains("a replay"), "{refused}");
    app.shutdown(at(10.0));
}

/// What `topic` holds retained on the broker now ("" for nothing), as a new client sees it.
fn retained_on(port: u16, topic: &str) -> String {
    let out = std::process::Command::new("/usr/bin/mosquitto_sub")
        .args(["-h", "127.0.0.1", "-p", &port.to_string(), "-t", topic])
        .args(["--retained-only", "-C", "1", "-W", "2"])
        .output()
        .expect("mosquitto_sub");
    String::from_utf8_lossy(&out.stdout).trim().to_string()
}

#[test]
fn the_calibration_in_force_survives_a_restart_and_a_torn_newest_version_falls_back() {
    let state = scratch_dir("appliance_calibration_state");
    let first = calibration(431.3, "file:/etc/cellwatch/calibration.json", Some("ab"));
    let second = calibration(432.1, "field recalibration", None);
    let mut app = Appliance::open(&state, options(true), None, None).unwrap();
    app.step(|core| core.install_calibration(at(0.0), first.clone()));
    app.step(|core| core.install_calibration(at(1.0), second.clone()));
    assert_eq!(app.core().calibration().unwrap().id, second.id);
    drop(app);
    let app = Appliance::open(&state, options(true), None, None).unwrap();
    assert_eq!(app.core().calibration().unwrap().id, second.id);
    assert!(app.core().has_calibration_file("ab"));
    drop(app);
    // The newest version torn by hand: the previous one is in force.
    std::fs::write(state.join("calibration/calibration-000002.json"), "{").unwrap();
    let app = Appliance::open(&state, options(true), None, None).unwrap();
    assert_eq!(app.core().calibration().unwrap().id, first.id);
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
fn the_button_acknowledges_and_recalibrates_and_the_led_says_so() {
    use cellwatch::app::controls::Controls;
    use cellwatch::hw::fake::{FakeButton, FakeLed};
    use cellwatch::hw::Indication;
    let state = scratch_dir("appliance_button_state");
    let mut app = Appliance::open(&state, options(true), None, None).unwrap();
    let (button, led) = (FakeButton::new(), FakeLed::new());
    let (press, lamp) = (button.handle(), led.handle());
    let mut controls = Controls::new(Some((Box::new(button), 30)), Some(Box::new(led)), 0);
    let mut cell = Cell::new();
    // Frames at 10 fps; the controls tick with every frame, as in `run`.
    let mut frames = |app: &mut Appliance, controls: &mut Controls, from: u64, n: u64| {
        for k in from..from + n {
            run(app, &mut cell, k, 1, |t, c| {
                if (t - 3.0).abs() < 1e-9 {
                    c.world_from_component[0] = pose(6.0, 0.0, 0.0) * c.world_from_component[0];
                }
            });
            let t = k as f64 / FPS;
            controls.tick(app, (t * 1000.0) as u64, at(t)).unwrap();
        }
    };
    frames(&mut app, &mut controls, 0, 30);
    assert_eq!(controls.indication(), Some(Indication::Running));
    // fixture-a pushed by 6 mm at 3 s: an alarm, and the LED blinks it.
    frames(&mut app, &mut controls, 30, 20);
    assert_eq!(controls.indication(), Some(Indication::Alarm));
    let blinks = lamp.writes().len();
    // A short press (0.3 s): acknowledged, the LED back to running.
    press.press();
    frames(&mut app, &mut controls, 50, 3);
    press.release();
    frames(&mut app, &mut controls, 53, 3);
    assert_eq!(controls.indication(), Some(Indication::Running));
    // A long press (3.5 s): the recalibration rebaselines (no robot configured).
    press.press();
    frames(&mut app, &mut controls, 56, 35);
    press.release();
    frames(&mut app, &mut controls, 91, 5);
    assert_eq!(
        controls.indication(),
        Some(Indication::RecalibrationSucceeded)
    );
    assert_eq!(app.core().monitor().state(0).unwrap().status.as_str(), "ok");
    assert!(lamp.writes().len() > blinks, "the LED was not written");
    // The events went to the outbox on disk: acknowledged, then recalibrated.
    let outbox = cellwatch::store::outbox::Outbox::open(&state.join("outbox")).unwrap();
    let types: Vec<String> = outbox
        .pending(|_| true)
        .unwrap()
        .0
        .iter()
        .map(|q| {
            let e: serde_json::Value = serde_json::from_slice(&q.payload).unwrap();
            e["type"].as_str().unwrap().to_string()
        })
        .collect();
    assert_eq!(
        types,
        [
            "reference_established",
            "reference_established",
            "moved",
            "acknowledged",
            "reference_established",
            "reference_established",
            "recalibrated"
        ]
    );
}
