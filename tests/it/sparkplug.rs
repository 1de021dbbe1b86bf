//! cellwatch's Sparkplug B edge node against an independent host application: Eclipse
//! Sparkplug's rules checked by `tests/sparkplug/host.py`, which decodes every message with
//! pysparkplug (PyPI, installed into `target/sparkplug-venv` by `tests/sparkplug/setup-venv.sh`)
//! and is primary host `scada`. A real mosquitto, a rendered cell on the wall clock
//! (`real_time = true`), `cellwatch run` as a process:
//!
//! 1. births once the host is online; fixture-a moved by 3 mm shows as DDATA `status moved`;
//! 2. the broker goes down; the pallet moves by 4 mm during the outage; the broker comes back:
//!    new births (the live values: pallet moved) and the outage's changes as history
//!    (`is_historical`, their own timestamps), never as live values;
//! 3. NCMD rebirth: births again with the same bdSeq, seq from 0;
//! 4. the host goes offline and online again: the node holds its data, then births again;
//! 5. a clean stop: NDEATH with the births' bdSeq;
//!
//! and the host found no rule broken; the values match the plain topics'.

use std::io::{BufRead, BufReader, Write};
use std::path::{Path, PathBuf};
use std::process::{Child, ChildStdin, Command, Stdio};
use std::time::{Duration, Instant};

use serde_json::Value;

use crate::broker::{Broker, Subscriber};
use crate::support::scratch_dir;

fn repo() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

/// The host's Python, with pysparkplug installed (once; later calls find it).
fn host_python() -> PathBuf {
    let venv = repo().join("target/sparkplug-venv");
    let out = Command::new("bash")
        .arg(repo().join("tests/sparkplug/setup-venv.sh"))
        .arg(&venv)
        .output()
        .expect("run tests/sparkplug/setup-venv.sh");
    assert!(
        out.status.success(),
        "the Sparkplug host needs pysparkplug from PyPI in {}: {}{}",
        venv.display(),
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    venv.join("bin/python")
}

/// The host process and its transcript.
struct Host {
    child: Child,
    stdin: ChildStdin,
    transcript: PathBuf,
}

impl Host {
    fn start(dir: &Path, port: u16) -> Host {
        let transcript = dir.join("sparkplug-transcript.jsonl");
        let mut child = Command::new(host_python())
            .arg(repo().join("tests/sparkplug/host.py"))
            .args(["--host", "127.0.0.1", "--port", &port.to_string()])
            .args([
                "--group",
                "plant",
                "--edge",
                "t-sp",
                "--primary-host-id",
                "scada",
            ])
            .arg("--out")
            .arg(&transcript)
            .stdin(Stdio::piped())
            .stdout(Stdio::piped())
            .stderr(Stdio::from(
                std::fs::File::create(dir.join("host.log")).unwrap(),
            ))
            .spawn()
            .expect("start the Sparkplug host");
        let stdin = child.stdin.take().unwrap();
        let mut line = String::new();
        BufReader::new(child.stdout.take().unwrap())
            .read_line(&mut line)
            .unwrap();
        assert_eq!(
            line.trim(),
            "ready",
            "the host did not get ready: {}",
            std::fs::read_to_string(dir.join("host.log")).unwrap_or_default()
        );
        Host {
            child,
            stdin,
            transcript,
        }
    }

    fn say(&mut self, command: &str) {
        writeln!(self.stdin, "{command}").unwrap();
        self.stdin.flush().unwrap();
    }

    /// The transcript's lines so far.
    fn lines(&self) -> Vec<Value> {
        std::fs::read_to_string(&self.transcript)
            .unwrap_or_default()
            .lines()
            .filter_map(|l| serde_json::from_str(l).ok())
            .collect()
    }

    /// Waits for a received message of `kind` (NBIRTH, DDATA, ...) after the first `skip`
    /// lines that `pred` accepts; returns its line number.
    fn wait_for(
        &self,
        skip: usize,
        kind: &str,
        pred: &dyn Fn(&Value) -> bool,
        timeout: Duration,
        what: &str,
        log: &Path,
    ) -> usize {
        let deadline = Instant::now() + timeout;
        loop {
            let lines = self.lines();
            if let Some(i) = lines
                .iter()
                .enumerate()
                .skip(skip)
                .position(|(_, l)| l["dir"] == "in" && l["type"] == kind && pred(l))
            {
                return skip + i;
            }
            assert!(
                Instant::now() < deadline,
                "no {what} within {timeout:?}\nlast lines: {:#?}\ncellwatch log:\n{}",
                &lines[lines.len().saturating_sub(6)..],
                std::fs::read_to_string(log).unwrap_or_default()
            );
            std::thread::sleep(Duration::from_millis(100));
        }
    }
}

fn metric<'a>(line: &'a Value, name: &str) -> Option<&'a Value> {
    line["metrics"]
        .as_array()?
        .iter()
        .find(|m| m["name"] == name)
}

fn device_says(line: &Value, device: &str, name: &str, value: &str) -> bool {
    line["device"] == device && metric(line, name).is_some_and(|m| m["value"] == value)
}

const COMPONENTS: &str = "[[component]]\nrig = \"fixture-a\"\ntranslation_mm = [230.0, 60.0, 0.0]\nrotation_deg = [0.0, 0.0, 10.0]\n\
     [[component]]\nrig = \"pallet\"\ntranslation_mm = [-170.0, 150.0, 0.0]\n";

#[test]
fn the_edge_node_keeps_the_sparkplug_rules_through_a_move_an_outage_and_rebirths() {
    let dir = scratch_dir("sparkplug_edge");
    let mut broker = Broker::start("sparkplug_edge_broker");
    let mut host = Host::start(&dir, broker.port);
    let plain = Subscriber::start(broker.port, "cellwatch/t-sp/#");
    let demo = repo().join("demo");
    std::fs::copy(demo.join("rigs.toml"), dir.join("rigs.toml")).unwrap();
    // Scene time is wall time since the first frame: fixture-a moves at 14 s (its reference is
    // set by then even on a loaded machine), the pallet at 30 s, when the broker is down.
    std::fs::write(
        dir.join("scenario.toml"),
        format!(
            "fps = 5.0\nreal_time = true\nsupersampling = 2\ncamera_position_mm = [350.0, -450.0, 800.0]\n\
             camera_target_mm = [20.0, 60.0, 0.0]\n{COMPONENTS}\
             [[move]]\nat_s = 14.0\nrig = \"fixture-a\"\ntranslation_mm = [3.0, 0.0, 0.0]\n\
             [[move]]\nat_s = 30.0\nrig = \"pallet\"\ntranslation_mm = [4.0, 0.0, 0.0]\n"
        ),
    )
    .unwrap();
    std::fs::write(
        dir.join("run.toml"),
        format!(
            "device_id = \"t-sp\"\nstate_dir = \"state\"\nrigs = \"rigs.toml\"\n\
             [camera]\nsource = \"sim:scenario.toml\"\nfps = 5.0\nwidth_px = 960\nheight_px = 540\n\
             [world]\nboard = \"world\"\n\
             [[component]]\nname = \"fixture-a\"\nboard = \"fixture-a\"\n\
             [[component]]\nname = \"pallet\"\nboard = \"pallet\"\n\
             [mqtt]\nurl = \"mqtt://127.0.0.1:{}\"\n\
             [sparkplug]\ngroup_id = \"plant\"\nprimary_host_id = \"scada\"\ndata_interval_s = 2.0\n",
            broker.port
        ),
    )
    .unwrap();
    let log = dir.join("run.log");
    let mut run = crate::support::Process::new(
        Command::new(env!("CARGO_BIN_EXE_cellwatch"))
            .args(["run", "--config"])
            .arg(dir.join("run.toml"))
            .stdout(Stdio::null())
            .stderr(Stdio::from(std::fs::File::create(&log).unwrap()))
            .spawn()
            .expect("start cellwatch run"),
    );
    let minute = Duration::from_secs(60);

    // 1. Births, then fixture-a's move.
    let birth1 = host.wait_for(0, "NBIRTH", &|_| true, minute, "first NBIRTH", &log);
    let moved_a = host.wait_for(
        birth1,
        "DDATA",
        &|l| device_says(l, "fixture-a", "status", "moved"),
        Duration::from_secs(90),
        "DDATA fixture-a moved",
        &log,
    );
    let bd1 = host.lines()[birth1]["bdseq"].as_u64().unwrap();

    // 2. The outage, with the pallet's move inside it.
    broker.stop();
    let outage_started = Instant::now();
    let deadline = Instant::now() + Duration::from_secs(90);
    while !std::fs::read_to_string(&log)
        .unwrap_or_default()
        .contains("moved pallet:")
    {
        assert!(
            Instant::now() < deadline,
            "the pallet did not move during the outage:\n{}",
            std::fs::read_to_string(&log).unwrap_or_default()
        );
        std::thread::sleep(Duration::from_millis(200));
    }
    std::thread::sleep(Duration::from_secs(2));
    let outage_s = outage_started.elapsed().as_secs_f64();
    broker.restart();
    let back = Instant::now();
    let birth2 = host.wait_for(
        moved_a,
        "NBIRTH",
        &|_| true,
        minute,
        "NBIRTH after the outage",
        &log,
    );
    let history = host.wait_for(
        birth2,
        "DDATA",
        &|l| {
            device_says(l, "pallet", "status", "moved")
                && metric(l, "status").is_some_and(|m| m["is_historical"] == true)
        },
        Duration::from_secs(30),
        "the pallet's move as history",
        &log,
    );
    let delivered_s = back.elapsed().as_secs_f64();
    let lines = host.lines();
    let bd2 = lines[birth2]["bdseq"].as_u64().unwrap();
    // Every CONNECT counts, the failed attempts during the outage too (3.0).
    assert_ne!(bd2, bd1, "a new connection, a new bdSeq");
    let pallet_birth = lines[birth2..history]
        .iter()
        .find(|l| l["type"] == "DBIRTH" && l["device"] == "pallet")
        .expect("a DBIRTH of the pallet between the NBIRTH and the history");
    assert_eq!(
        metric(pallet_birth, "status").unwrap()["value"],
        "moved",
        "the birth holds the live value"
    );
    let hist_ts = metric(&lines[history], "status").unwrap()["timestamp"]
        .as_u64()
        .unwrap();
    let birth_ts = lines[birth2]["timestamp"].as_u64().unwrap();
    assert!(
        hist_ts + 1000 < birth_ts,
        "the history keeps the time of the move ({hist_ts} ms), before the births ({birth_ts} ms)"
    );
    // The outage's event (moved pallet) reached the host as a historical `event` metric.
    let event_history: Vec<&Value> = lines[birth2..]
        .iter()
        .filter(|l| l["type"] == "NDATA")
        .filter_map(|l| metric(l, "event"))
        .filter(|m| m["is_historical"] == true)
        .collect();
    assert!(
        event_history
            .iter()
            .any(|m| m["value"].as_str().is_some_and(
                |v| v.contains("\"component\":\"pallet\"") && v.contains("\"type\":\"moved\"")
            )),
        "no historical moved event of the pallet: {event_history:?}"
    );

    // 3. Rebirth on command.
    let before = host.lines().len();
    host.say("rebirth");
    let birth3 = host.wait_for(
        before,
        "NBIRTH",
        &|_| true,
        Duration::from_secs(20),
        "NBIRTH on rebirth",
        &log,
    );
    assert_eq!(
        host.lines()[birth3]["bdseq"].as_u64(),
        Some(bd2),
        "a rebirth keeps the bdSeq"
    );

    // 4. The primary host offline, then online again.
    host.say("offline");
    std::thread::sleep(Duration::from_secs(3));
    let offline_at = host.lines().len();
    std::thread::sleep(Duration::from_secs(3));
    let while_offline: Vec<Value> = host.lines()[offline_at..]
        .iter()
        .filter(|l| {
            l["dir"] == "in"
                && matches!(
                    l["type"].as_str(),
                    Some("NDATA" | "DDATA" | "NBIRTH" | "DBIRTH")
                )
        })
        .cloned()
        .collect();
    assert!(
        while_offline.is_empty(),
        "data while the primary host is offline: {while_offline:#?}"
    );
    host.say("online");
    let birth4 = host.wait_for(
        offline_at,
        "NBIRTH",
        &|_| true,
        Duration::from_secs(20),
        "NBIRTH once the host is back",
        &log,
    );

    // 5. A clean stop.
    Command::new("kill")
        .args(["-TERM", &run.id().to_string()])
        .status()
        .unwrap();
    let status = run.wait().unwrap();
    assert!(status.success(), "cellwatch run ended {status}");
    let death = host.wait_for(
        birth4,
        "NDEATH",
        &|_| true,
        Duration::from_secs(20),
        "NDEATH",
        &log,
    );
    let lines = host.lines();
    assert_eq!(
        lines[death]["bdseq"].as_u64(),
        Some(bd2),
        "the NDEATH's bdSeq is the births'"
    );
    assert_eq!(lines[death]["stale"], false);
    host.say("quit");
    let _ = host.child.wait();
    let lines = host.lines();
    let summary = &lines.last().unwrap()["summary"];
    println!(
        "sparkplug transcript {}: {} lines, {summary}",
        host.transcript.display(),
        lines.len()
    );
    println!(
        "outage {outage_s:.1} s; births and history {delivered_s:.1} s after the broker came back"
    );
    let errors: Vec<&Value> = lines
        .iter()
        .filter(|l| l["errors"].as_array().is_some_and(|e| !e.is_empty()))
        .collect();
    assert!(
        errors.is_empty(),
        "the host found rules broken: {errors:#?}"
    );
    assert_eq!(summary["errors"], 0);

    // The values are the plain topics': the last retained state of each component.
    for name in ["fixture-a", "pallet"] {
        let topic = format!("cellwatch/t-sp/component/{name}/state");
        let plain_state: Value = plain
            .messages()
            .iter()
            .rev()
            .find(|r| r.topic == topic)
            .map(|r| serde_json::from_str(&r.payload).unwrap())
            .unwrap_or_else(|| panic!("no {topic}"));
        let last = |metric_name: &str| {
            lines
                .iter()
                .rev()
                .filter(|l| l["device"] == name && l["dir"] == "in")
                .find_map(|l| metric(l, metric_name).filter(|m| m["is_historical"] != true))
                .map(|m| m["value"].clone())
                .unwrap_or_else(|| panic!("no {metric_name} of {name}"))
        };
        assert_eq!(last("status"), plain_state["status"], "{name}");
        assert_eq!(last("threshold_mm"), plain_state["threshold_mm"], "{name}");
        assert_eq!(
            last("has_reference"),
            plain_state["has_reference"],
            "{name}"
        );
        let d_sp = last("distance_mm").as_f64().unwrap();
        let d_plain = plain_state["distance_mm"].as_f64().unwrap();
        assert!(
            (d_sp - d_plain).abs() < 0.3,
            "{name}: {d_sp} mm against {d_plain} mm"
        );
    }
    // Every plain event reached the host (as a live or a historical `event`), by id.
    let sp_event_ids: Vec<String> = lines
        .iter()
        .filter_map(|l| metric(l, "event"))
        .filter_map(|m| m["value"].as_str())
        .filter_map(|v| serde_json::from_str::<Value>(v).ok())
        .filter_map(|e| e["id"].as_str().map(str::to_string))
        .collect();
    for r in plain
        .messages()
        .iter()
        .filter(|r| r.topic == "cellwatch/t-sp/events")
    {
        let e: Value = serde_json::from_str(&r.payload).unwrap();
        let id = e["id"].as_str().unwrap();
        assert!(
            sp_event_ids.iter().any(|i| i == id),
            "event {id} ({}) not in the Sparkplug transcript",
            e["type"]
        );
    }
}
