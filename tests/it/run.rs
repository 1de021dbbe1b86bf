//! `cellwatch run` as a process, against a real mosquitto with mosquitto_sub as the
//! independent client: a component pushed 3 mm in the virtual cell is one `moved` event and a
//! retained `moved` state, a component hidden for 3 s is no event; SIGKILL makes the broker
//! publish `offline` (the last will); restarted, the box restores its reference from the store
//! (no second establishment), publishes `online` and its retained states; SIGTERM stops it
//! cleanly with `offline`.

use std::path::Path;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use crate::broker::{Broker, Subscriber};
use crate::support::{scratch_dir, Process};

/// A small, fast cell: 960x540, the camera 1 m away, two components.
fn write_cell(dir: &Path, port: u16, duration_s: Option<f64>) {
    let demo = Path::new(env!("CARGO_MANIFEST_DIR")).join("demo");
    std::fs::copy(demo.join("rigs.toml"), dir.join("rigs.toml")).unwrap();
    let duration = duration_s.map_or(String::new(), |d| format!("duration_s = {d}\n"));
    std::fs::write(
        dir.join("scenario.toml"),
        format!(
            "fps = 10.0\n{duration}supersampling = 2\ncamera_position_mm = [350.0, -450.0, 800.0]\ncamera_target_mm = [20.0, 60.0, 0.0]\n\
             [[component]]\nrig = \"fixture-a\"\ntranslation_mm = [230.0, 60.0, 0.0]\nrotation_deg = [0.0, 0.0, 10.0]\n\
             [[component]]\nrig = \"pallet\"\ntranslation_mm = [-170.0, 150.0, 0.0]\n\
             [[move]]\nat_s = 4.0\nrig = \"fixture-a\"\ntranslation_mm = [3.0, 0.0, 0.0]\n\
             [[hide]]\nrig = \"pallet\"\nfrom_s = 5.0\nto_s = 8.0\n"
        ),
    )
    .unwrap();
    std::fs::write(
        dir.join("run.toml"),
        format!(
            "device_id = \"t-cell\"\nstate_dir = \"state\"\nrigs = \"rigs.toml\"\n\
             [camera]\nsource = \"sim:scenario.toml\"\nfps = 10.0\nwidth_px = 960\nheight_px = 540\n\
             [world]\nboard = \"world\"\n\
             [[component]]\nname = \"fixture-a\"\nboard = \"fixture-a\"\n\
             [[component]]\nname = \"pallet\"\nboard = \"pallet\"\n\
             [mqtt]\nurl = \"mqtt://127.0.0.1:{port}\"\ncommands = true\n"
        ),
    )
    .unwrap();
}

fn start(dir: &Path, exit_at_end: bool) -> Process {
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_cellwatch"));
    cmd.args(["run", "--config"]).arg(dir.join("run.toml"));
    if exit_at_end {
        cmd.arg("--exit-at-end");
    }
    cmd.stdout(Stdio::piped())
        .stderr(Stdio::from(
            std::fs::File::create(dir.join(format!("run-{}.log", std::process::id()))).unwrap(),
        ))
        .spawn()
        .map(Process::new)
        .expect("start cellwatch run")
}

fn events(sub: &Subscriber) -> Vec<serde_json::Value> {
    sub.messages()
        .iter()
        .filter(|r| r.topic == "cellwatch/t-cell/events")
        .map(|r| serde_json::from_str(&r.payload).unwrap())
        .collect()
}

#[test]
fn run_reports_a_moved_component_once_and_a_hidden_one_not_at_all() {
    let broker = Broker::start("run_moved");
    let dir = scratch_dir("run_moved_cell");
    write_cell(&dir, broker.port, Some(11.0));
    let sub = Subscriber::start(broker.port, "cellwatch/t-cell/#");
    let out = start(&dir, true).wait_with_output().unwrap();
    assert!(
        out.status.success(),
        "{}",
        std::fs::read_to_string(dir.join(format!("run-{}.log", std::process::id())))
            .unwrap_or_default()
    );
    assert!(String::from_utf8_lossy(&out.stdout).contains("processed 110 frames"));
    assert!(sub
        .wait_for(
            |r| r.topic.ends_with("/available") && r.payload == "offline",
            Duration::from_secs(5)
        )
        .is_some());
    let got: Vec<String> = events(&sub)
        .iter()
        .map(|e| {
            format!(
                "{}:{}",
                e["type"].as_str().unwrap(),
                e["component"].as_str().unwrap_or("-")
            )
        })
        .collect();
    // Each component's reference once, in whichever order their filters settle (which comes
    // first depends on how quiet each one's views are), then the one move.
    let mut established = got.get(..2).unwrap_or_default().to_vec();
    established.sort();
    assert_eq!(
        established,
        vec![
            "reference_established:fixture-a",
            "reference_established:pallet"
        ],
        "{got:?}"
    );
    assert_eq!(
        got.get(2..),
        Some(&["moved:fixture-a".to_string()][..]),
        "{got:?}"
    );
    let moved = &events(&sub)[2];
    assert!(
        (moved["distance_mm"].as_f64().unwrap() - 3.0).abs() < 0.3,
        "{moved}"
    );
    let late = Subscriber::start(broker.port, "cellwatch/t-cell/component/+/state");
    let r = late
        .wait_for(
            |r| r.topic.ends_with("fixture-a/state") && r.retained,
            Duration::from_secs(5),
        )
        .unwrap();
    assert!(r.payload.contains("\"status\":\"moved\""), "{}", r.payload);
    let r = late
        .wait_for(
            |r| r.topic.ends_with("pallet/state") && r.retained,
            Duration::from_secs(5),
        )
        .unwrap();
    assert!(r.payload.contains("\"status\":\"ok\""), "{}", r.payload);
}

#[test]
fn a_killed_box_is_offline_and_restarts_from_its_stored_reference() {
    let broker = Broker::start("run_kill");
    let dir = scratch_dir("run_kill_cell");
    write_cell(&dir, broker.port, None);
    let sub = Subscriber::start(broker.port, "cellwatch/t-cell/#");
    let mut child = start(&dir, false);
    // Wait for the references, then kill it the hard way.
    let deadline = Instant::now() + Duration::from_secs(60);
    while events(&sub).len() < 2 {
        assert!(Instant::now() < deadline, "no references established");
        std::thread::sleep(Duration::from_millis(100));
    }
    child.kill().unwrap();
    child.wait().unwrap();
    assert!(
        sub.wait_for(
            |r| r.topic.ends_with("/available") && r.payload == "offline",
            Duration::from_secs(30)
        )
        .is_some(),
        "the broker did not publish the last will"
    );
    // Restarted: online again, the stored reference (no second establishment).
    let sub2 = Subscriber::start(broker.port, "cellwatch/t-cell/#");
    let mut child = start(&dir, false);
    assert!(sub2
        .wait_for(
            |r| r.topic.ends_with("/available") && r.payload == "online",
            Duration::from_secs(30)
        )
        .is_some());
    assert!(sub2
        .wait_for(
            |r| r.topic.ends_with("fixture-a/state"),
            Duration::from_secs(30)
        )
        .is_some());
    std::thread::sleep(Duration::from_secs(2));
    // An event the broker had but whose acknowledgement the killed box never got is sent
    // again from the outbox with its id: a duplicate a consumer drops, not a new event.
    let before: Vec<String> = events(&sub).iter().map(|e| e["id"].to_string()).collect();
    for r in sub2
        .messages()
        .iter()
        .filter(|r| r.topic == "cellwatch/t-cell/events")
    {
        let e: serde_json::Value = serde_json::from_str(&r.payload).unwrap();
        assert!(
            e["type"] != "reference_established" || before.contains(&e["id"].to_string()),
            "the reference was established again instead of restored: {e}"
        );
    }
    // SIGTERM: a clean stop, offline, exit 0.
    let pid = child.id().to_string();
    Command::new("kill").args(["-TERM", &pid]).status().unwrap();
    let status = child.wait().unwrap();
    assert!(status.success(), "{status}");
    assert!(sub2
        .wait_for(
            |r| r.topic.ends_with("/available") && r.payload == "offline",
            Duration::from_secs(5)
        )
        .is_some());
}

#[test]
fn a_recording_replays_with_its_own_timing_and_no_broker_logs_the_events() {
    let dir = scratch_dir("run_record");
    write_cell(&dir, 1, Some(8.0));
    let rec = dir.join("rec");
    let out = Command::new(env!("CARGO_BIN_EXE_cellwatch"))
        .args(["record", "--config"])
        .arg(dir.join("run.toml"))
        .arg("--out")
        .arg(&rec)
        .args(["--frames", "1000"])
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(String::from_utf8_lossy(&out.stdout).contains("recorded 80 frames"));
    let times = std::fs::read_to_string(rec.join("timestamps.csv")).unwrap();
    assert!(
        times.lines().nth(80).unwrap().starts_with("79,7.9"),
        "{times}"
    );
    // Replay it from images: (the recording's intrinsics are the sim camera's), no [mqtt].
    cellwatch::store::camera_file::write(
        &dir.join("camera.yaml"),
        &cellwatch::sim::virtual_cell::default_camera_model(960, 540),
    )
    .unwrap();
    let config = std::fs::read_to_string(dir.join("run.toml")).unwrap();
    let config = config
        .replace(
            "source = \"sim:scenario.toml\"",
            "source = \"images:rec\"\nintrinsics = \"camera.yaml\"",
        )
        .replace("width_px = 960\nheight_px = 540\n", "")
        .replace("state_dir = \"state\"", "state_dir = \"state-replay\"");
    let config = config.split("[mqtt]").next().unwrap().to_string();
    std::fs::write(dir.join("replay.toml"), config).unwrap();
    let out = Command::new(env!("CARGO_BIN_EXE_cellwatch"))
        .args(["run", "--exit-at-end", "--config"])
        .arg(dir.join("replay.toml"))
        .output()
        .unwrap();
    let log = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{log}");
    assert!(
        String::from_utf8_lossy(&out.stdout).contains("processed 80 frames, 3 events"),
        "{log}"
    );
    assert!(
        log.contains("moved fixture-a: 2.") || log.contains("moved fixture-a: 3."),
        "{log}"
    );

    // A file of the recording that does not decode is one bad frame: the replay goes on with
    // the next one (it used to reopen the recording from its first frame, at once, forever).
    std::fs::write(
        rec.join("frame000040.png"),
        b"\x89PNG\r\n\x1a\n not an image",
    )
    .unwrap();
    let config = std::fs::read_to_string(dir.join("replay.toml"))
        .unwrap()
        .replace(
            "state_dir = \"state-replay\"",
            "state_dir = \"state-bad-frame\"",
        );
    std::fs::write(dir.join("replay-bad.toml"), config).unwrap();
    let out = Command::new("timeout")
        .arg("120")
        .arg(env!("CARGO_BIN_EXE_cellwatch"))
        .args(["run", "--exit-at-end", "--config"])
        .arg(dir.join("replay-bad.toml"))
        .output()
        .unwrap();
    let log = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{log}");
    assert!(
        String::from_utf8_lossy(&out.stdout).contains("processed 79 frames"),
        "{}\n{log}",
        String::from_utf8_lossy(&out.stdout)
    );
    let bad: Vec<&str> = log.lines().filter(|l| l.contains("bad frame")).collect();
    assert_eq!(bad.len(), 1, "{log}");
    assert!(bad[0].contains("frame000040.png"), "{}", bad[0]);
}

#[test]
fn the_configured_calibration_goes_into_force_once_per_file_content() {
    let dir = scratch_dir("run_calibration_file");
    write_cell(&dir, 1, Some(0.5));
    let config = std::fs::read_to_string(dir.join("run.toml")).unwrap();
    let config = config.split("[mqtt]").next().unwrap().to_string()
        + "[robot]\ncalibration = \"calibration.json\"\n";
    std::fs::write(dir.join("run.toml"), config).unwrap();
    let calibration = |x: f64| {
        serde_json::json!({
            "model": "rigid", "usable": true, "rms_mm": 0.04,
            "base": {"translation_mm": [x, 554.9, -461.2],
                     "rotation": [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]},
            "tool": {"translation_mm": [-0.9, 0.3, 67.2]}
        })
        .to_string()
    };
    let versions = || {
        let mut v: Vec<String> = std::fs::read_dir(dir.join("state/calibration"))
            .map(|d| {
                d.filter_map(|e| e.ok())
                    .map(|e| e.file_name().to_string_lossy().into_owned())
                    .collect()
            })
            .unwrap_or_default();
        v.retain(|n| n.starts_with("calibration-"));
        v.sort();
        v
    };
    let run = || {
        let out = Command::new(env!("CARGO_BIN_EXE_cellwatch"))
            .args(["run", "--exit-at-end", "--config"])
            .arg(dir.join("run.toml"))
            .output()
            .unwrap();
        let log = String::from_utf8_lossy(&out.stderr).into_owned();
        assert!(out.status.success(), "{log}");
        log
    };
    std::fs::write(dir.join("calibration.json"), calibration(431.3)).unwrap();
    let log = run();
    assert!(
        log.contains("calibration.json) in force, version 1"),
        "{log}"
    );
    assert_eq!(versions(), ["calibration-000001.json"]);
    let stored: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(dir.join("state/calibration/calibration-000001.json")).unwrap(),
    )
    .unwrap();
    assert_eq!(stored["result"]["base"]["translation_mm"][0], 431.3);
    assert!(stored["source"]
        .as_str()
        .unwrap()
        .ends_with("calibration.json"));
    // The same file again: taken before, nothing new (a field recalibration would stay in force).
    let log = run();
    assert!(log.contains("calibration in force:"), "{log}");
    assert_eq!(versions().len(), 1);
    // A new file: the new calibration goes into force.
    std::fs::write(dir.join("calibration.json"), calibration(432.0)).unwrap();
    run();
    assert_eq!(versions().len(), 2);
    // A file that is no calibration is the config's error, naming the key and the field.
    std::fs::write(
        dir.join("calibration.json"),
        r#"{"base": {"translation_mm": [1, 2]}}"#,
    )
    .unwrap();
    let out = Command::new(env!("CARGO_BIN_EXE_cellwatch"))
        .args(["check-config"])
        .arg(dir.join("run.toml"))
        .output()
        .unwrap();
    let e = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(2), "{e}");
    assert!(
        e.contains("[robot] calibration") && e.contains("base.translation_mm"),
        "{e}"
    );
}

/// `--exit-at-end` against a broker that never answers (a listener that accepts and sends no
/// CONNACK): the events stay in the outbox and the exit says so (status 1), instead of exit 0
/// as if they had been delivered (issue 17, defect 9).
#[test]
fn exit_at_end_with_events_unsent_is_a_failure_that_says_how_many() {
    let silent = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
    let port = silent.local_addr().unwrap().port();
    // Accept and hold every connection, never answering.
    std::thread::spawn(move || {
        let mut held = Vec::new();
        for stream in silent.incoming().flatten() {
            held.push(stream);
        }
    });
    let dir = scratch_dir("run_unsent");
    write_cell(&dir, port, Some(3.0));
    let out = Command::new(env!("CARGO_BIN_EXE_cellwatch"))
        .args(["run", "--exit-at-end", "--config"])
        .arg(dir.join("run.toml"))
        .output()
        .unwrap();
    let log = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(1), "{log}");
    assert!(log.contains("not acknowledged by the broker"), "{log}");
    let outbox = std::fs::read_dir(dir.join("state/outbox"))
        .unwrap()
        .filter(|e| {
            e.as_ref()
                .is_ok_and(|e| e.path().extension().is_some_and(|x| x == "msg"))
        })
        .count();
    assert!(
        outbox >= 2,
        "the events are kept: {outbox} in the outbox\n{log}"
    );
    assert!(
        log.contains(&format!("{outbox} event(s) not acknowledged")),
        "{log}"
    );
}

/// An oversized request (1 MiB on `request/status`, retained) is refused with an error
/// response and the link stays up; it used to exceed the client's packet limit and drop the
/// connection every 0.6 s while the message stayed retained (issue 17, defect 3).
#[test]
fn an_oversized_request_is_refused_and_the_link_stays_up() {
    let broker = Broker::start("run_oversized");
    let dir = scratch_dir("run_oversized");
    write_cell(&dir, broker.port, None);
    let sub = Subscriber::start(broker.port, "cellwatch/t-cell/#");
    let _child = start(&dir, false);
    assert!(sub
        .wait_for(
            |r| r.topic.ends_with("/available") && r.payload == "online",
            Duration::from_secs(30)
        )
        .is_some());
    let big = dir.join("big.json");
    std::fs::write(
        &big,
        format!(
            "{{\"request_id\":\"big\",\"pad\":\"{}\"}}",
            "x".repeat(1 << 20)
        ),
    )
    .unwrap();
    let status = Command::new("mosquitto_pub")
        .args(["-p", &broker.port.to_string(), "-q", "1", "-r"])
        .args(["-t", "cellwatch/t-cell/request/status", "-f"])
        .arg(&big)
        .status()
        .unwrap();
    assert!(status.success());
    let response = sub
        .wait_for(
            |r| r.topic == "cellwatch/t-cell/response/status",
            Duration::from_secs(20),
        )
        .expect("an error response to the oversized request");
    assert!(response.payload.contains("bytes"), "{}", response.payload);
    // Still connected: a normal request is answered, and the box came online only once.
    Command::new("mosquitto_pub")
        .args(["-p", &broker.port.to_string(), "-q", "1"])
        .args(["-t", "cellwatch/t-cell/request/status"])
        .args(["-m", "{\"request_id\":\"small\"}"])
        .status()
        .unwrap();
    assert!(sub
        .wait_for(
            |r| r.topic == "cellwatch/t-cell/response/status" && r.payload.contains("small"),
            Duration::from_secs(20)
        )
        .is_some());
    let online = sub
        .messages()
        .iter()
        .filter(|r| r.topic.ends_with("/available") && r.payload == "online")
        .count();
    assert_eq!(online, 1, "the link dropped and came back");
    let log = std::fs::read_to_string(dir.join(format!("run-{}.log", std::process::id())))
        .unwrap_or_default();
    assert!(!log.contains("reconnecting"), "{log}");
}
