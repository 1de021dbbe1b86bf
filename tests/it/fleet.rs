//! A fleet on bridged brokers, as a plant runs it: eight `cellwatch run` boxes on rendered
//! cells (1 fps, on the wall clock) connected to an edge broker, which bridges `cellwatch/#` out
//! (and the requests in) to a central broker, both real mosquittos configured as README's
//! "A fleet on bridged brokers" says. A consumer at the central broker (persistent session)
//! records everything. While the central broker is down (a clean restart: the bridge link is
//! gone for the moves) every box's fixture-a moves; the edge broker queues for the bridge.
//!
//! Checked: unique client ids (the edge broker saw eight, none thrown out), no cross-talk
//! (each box's topics, event ids and component names are its own; a request to one box is
//! answered by that box only), every box's events at the central broker by id with none lost
//! across the restart (duplicates counted), the retained states right at the central broker,
//! and one will per box (a killed box's `offline` is the only one).

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use serde_json::Value;

use crate::broker::{Broker, Received, Subscriber};
use crate::support::{scratch_dir, Process};

const BOXES: usize = 8;

fn write_box(dir: &Path, device: &str, edge_port: u16) {
    let demo = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("demo");
    std::fs::copy(demo.join("rigs.toml"), dir.join("rigs.toml")).unwrap();
    // fixture-a moves by 3 mm at 30 s of the box's wall clock: after its references are set
    // even on a loaded machine, and while the central broker is down.
    std::fs::write(
        dir.join("scenario.toml"),
        "fps = 1.0\nreal_time = true\nsupersampling = 2\ncamera_position_mm = [350.0, -450.0, 800.0]\n\
         camera_target_mm = [20.0, 60.0, 0.0]\n\
         [[component]]\nrig = \"fixture-a\"\ntranslation_mm = [230.0, 60.0, 0.0]\nrotation_deg = [0.0, 0.0, 10.0]\n\
         [[component]]\nrig = \"pallet\"\ntranslation_mm = [-170.0, 150.0, 0.0]\n\
         [[move]]\nat_s = 30.0\nrig = \"fixture-a\"\ntranslation_mm = [3.0, 0.0, 0.0]\n",
    )
    .unwrap();
    std::fs::write(
        dir.join("run.toml"),
        format!(
            "device_id = \"{device}\"\nstate_dir = \"state\"\nrigs = \"rigs.toml\"\n\
             [camera]\nsource = \"sim:scenario.toml\"\nfps = 1.0\nwidth_px = 960\nheight_px = 540\n\
             [world]\nboard = \"world\"\n\
             [[component]]\nname = \"fixture-a\"\nboard = \"fixture-a\"\n\
             [[component]]\nname = \"pallet\"\nboard = \"pallet\"\n\
             [mqtt]\nurl = \"mqtt://127.0.0.1:{edge_port}\"\ncommands = true\n"
        ),
    )
    .unwrap();
}

fn events_of(messages: &[Received]) -> Vec<(String, Value)> {
    messages
        .iter()
        .filter(|r| r.topic.ends_with("/events"))
        .filter_map(|r| Some((r.topic.clone(), serde_json::from_str(&r.payload).ok()?)))
        .collect()
}

fn wait_until(
    what: &str,
    timeout: Duration,
    mut done: impl FnMut() -> bool,
    context: &dyn Fn() -> String,
) {
    let deadline = Instant::now() + timeout;
    while !done() {
        assert!(
            Instant::now() < deadline,
            "{what} not within {timeout:?}\n{}",
            context()
        );
        std::thread::sleep(Duration::from_millis(200));
    }
}

#[test]
fn eight_boxes_on_a_bridged_edge_broker_reach_the_central_one_without_cross_talk_or_loss() {
    let mut central = Broker::start_with("fleet_central", &|_, dir| {
        format!(
            "persistence true\npersistence_location {}/\n",
            dir.display()
        )
    });
    let central_port = central.port;
    let edge = Broker::start_with("fleet_edge", &|_, dir| {
        format!(
            "persistence true\npersistence_location {}/\n\
             connection central\naddress 127.0.0.1:{central_port}\nremote_clientid fleet-edge-1\n\
             cleansession false\nrestart_timeout 1 2\nkeepalive_interval 10\nnotifications false\n\
             max_queued_messages 100000\n\
             topic cellwatch/# out 1\ntopic cellwatch/+/request/+ in 1\n",
            dir.display()
        )
    });
    let consumer = Subscriber::start_as(central_port, "cellwatch/#", Some("fleet-consumer"));
    let devices: Vec<String> = (1..=BOXES).map(|i| format!("box-{i}")).collect();
    let mut runs: Vec<(String, PathBuf, Process)> = Vec::new();
    for device in &devices {
        let dir = scratch_dir(&format!("fleet_{device}"));
        write_box(&dir, device, edge.port);
        let log = dir.join("run.log");
        // Niced: eight renderers must not starve the tests running beside this one.
        let child = Command::new("nice")
            .args([
                "-n",
                "10",
                env!("CARGO_BIN_EXE_cellwatch"),
                "run",
                "--config",
            ])
            .arg(dir.join("run.toml"))
            .stdout(Stdio::null())
            .stderr(Stdio::from(std::fs::File::create(&log).unwrap()))
            .spawn()
            .expect("start cellwatch run");
        runs.push((device.clone(), log, Process::new(child)));
    }
    let logs = || {
        runs.iter()
            .map(|(d, log, _)| {
                let text = std::fs::read_to_string(log).unwrap_or_default();
                let tail: Vec<&str> = text.lines().rev().take(4).collect();
                format!("--- {d}: {}", tail.join(" | "))
            })
            .collect::<Vec<_>>()
            .join("\n")
    };
    let established = |msgs: &[Received]| {
        events_of(msgs)
            .iter()
            .filter(|(_, e)| e["type"] == "reference_established")
            .count()
    };
    wait_until(
        "every box's two references at the central broker",
        Duration::from_secs(150),
        || established(&consumer.messages()) >= 2 * BOXES,
        &logs,
    );

    // The central broker goes away (a clean restart) while every fixture-a moves.
    central.stop_gracefully();
    wait_until(
        "every box's fixture-a moved (in its log)",
        Duration::from_secs(150),
        || {
            runs.iter().all(|(_, log, _)| {
                std::fs::read_to_string(log)
                    .unwrap_or_default()
                    .contains("moved fixture-a:")
            })
        },
        &logs,
    );
    central.restart();
    let back = Instant::now();
    let moved_ids = |msgs: &[Received]| -> BTreeSet<String> {
        events_of(msgs)
            .iter()
            .filter(|(_, e)| e["type"] == "moved")
            .filter_map(|(_, e)| e["id"].as_str().map(str::to_string))
            .collect()
    };
    wait_until(
        "every box's moved event at the central broker after the restart",
        Duration::from_secs(60),
        || moved_ids(&consumer.messages()).len() >= BOXES,
        &|| format!("{}\nedge broker:\n{}", logs(), edge.log()),
    );
    let delivered_s = back.elapsed().as_secs_f64();

    // A request to box-3 at the central broker: box-3 answers, no other box does.
    let before = consumer.messages().len();
    let status = Command::new("/usr/bin/mosquitto_pub")
        .args([
            "-h",
            "127.0.0.1",
            "-p",
            &central_port.to_string(),
            "-q",
            "1",
        ])
        .args([
            "-t",
            "cellwatch/box-3/request/status",
            "-m",
            r#"{"request_id":"fleet-1"}"#,
        ])
        .status()
        .unwrap();
    assert!(status.success());
    let answer = consumer
        .wait_for(
            |r| r.topic == "cellwatch/box-3/response/status",
            Duration::from_secs(20),
        )
        .unwrap_or_else(|| panic!("box-3 did not answer at the central broker\n{}", logs()));
    assert!(
        answer.payload.contains(r#""request_id":"fleet-1""#),
        "{}",
        answer.payload
    );
    std::thread::sleep(Duration::from_secs(3));
    let responses: Vec<Received> = consumer.messages()[before..]
        .iter()
        .filter(|r| r.topic.contains("/response/"))
        .cloned()
        .collect();
    assert_eq!(
        responses.len(),
        1,
        "one answer, from box-3 only: {responses:#?}"
    );

    // Retained states at the central broker, as a newcomer reads them.
    let newcomer = Subscriber::start(central_port, "cellwatch/+/component/+/state");
    std::thread::sleep(Duration::from_secs(2));
    let retained: Vec<Received> = newcomer
        .messages()
        .into_iter()
        .filter(|r| r.retained)
        .collect();
    for device in &devices {
        for (component, status) in [("fixture-a", "moved"), ("pallet", "ok")] {
            let topic = format!("cellwatch/{device}/component/{component}/state");
            let last = retained
                .iter()
                .rev()
                .find(|r| r.topic == topic)
                .unwrap_or_else(|| panic!("no retained {topic} at the central broker"));
            let state: Value = serde_json::from_str(&last.payload).unwrap();
            assert_eq!(state["status"], status, "{topic}: {}", last.payload);
        }
    }
    drop(newcomer);

    // One will per box: box-8 killed, its offline is the only one.
    let before = consumer.messages().len();
    let (_, _, killed) = runs.last_mut().unwrap();
    killed.kill().unwrap();
    let offline = consumer
        .wait_for(
            |r| r.topic == "cellwatch/box-8/available" && r.payload == "offline",
            Duration::from_secs(30),
        )
        .is_some();
    assert!(offline, "box-8's will did not reach the central broker");
    std::thread::sleep(Duration::from_secs(2));
    let offlines: Vec<String> = consumer.messages()[before..]
        .iter()
        .filter(|r| r.topic.ends_with("/available") && r.payload == "offline")
        .map(|r| r.topic.clone())
        .collect();
    assert_eq!(offlines, ["cellwatch/box-8/available"]);
    for (_, _, run) in runs.iter_mut().take(BOXES - 1) {
        let _ = Command::new("kill")
            .args(["-TERM", &run.id().to_string()])
            .status();
    }
    for (device, log, run) in runs.iter_mut().take(BOXES - 1) {
        let status = run.wait().unwrap();
        assert!(
            status.success(),
            "{device} ended {status}: {}",
            std::fs::read_to_string(log).unwrap_or_default()
        );
    }

    // No cross-talk, events by id, and the edge broker's view of the clients.
    let all = consumer.messages();
    let mut per_id: BTreeMap<String, usize> = BTreeMap::new();
    for (topic, e) in events_of(&all) {
        let device = topic.split('/').nth(1).unwrap().to_string();
        let id = e["id"].as_str().unwrap().to_string();
        assert!(id.starts_with(&format!("{device}-")), "{id} on {topic}");
        *per_id.entry(id).or_default() += 1;
    }
    for r in &all {
        let mut parts = r.topic.split('/');
        assert_eq!(parts.next(), Some("cellwatch"), "{}", r.topic);
        let device = parts.next().unwrap();
        assert!(
            devices.iter().any(|d| d == device),
            "a topic of no box: {}",
            r.topic
        );
        if let (Some("component"), Some(name)) = (parts.next(), parts.next()) {
            assert!(["fixture-a", "pallet"].contains(&name), "{}", r.topic);
        }
    }
    for device in &devices {
        let ids: Vec<&String> = per_id
            .keys()
            .filter(|id| id.starts_with(&format!("{device}-")))
            .collect();
        assert!(
            ids.len() >= 3,
            "{device}: {ids:?} (two references and a move)"
        );
    }
    let unique = per_id.len();
    let received: usize = per_id.values().sum();
    let edge_log = edge.log();
    for device in &devices {
        assert!(
            edge_log.contains(&format!("as cellwatch-{device} ")),
            "the edge broker never saw client cellwatch-{device}:\n{edge_log}"
        );
    }
    assert!(
        !edge_log.contains("already connected"),
        "a client id was used twice:\n{edge_log}"
    );
    println!(
        "fleet: {BOXES} boxes, {unique} events by id at the central broker ({received} received, \
         {} duplicates dropped by id), the moves delivered {delivered_s:.1} s after the central \
         broker came back",
        received - unique
    );
}
