//! Field recalibration and the robot watch end to end, with real parts: a scripted UR
//! controller on loopback TCP ports speaking RTDE and the Dashboard Server (`ur_cell`), the
//! `sim:` camera rendering the virtual cell with the robot's tool rig at the joints the
//! controller streams, and a real mosquitto with mosquitto_sub as the independent client.
//! The run loop is the library's (`run_with_controls`, with a fake button) or the binary's
//! (the power cuts).
//!
//! Every wait has a deadline, every thread and child is stopped at the end: nothing here can
//! hang CI.

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::sync::{Arc, Mutex};
use std::thread::{self, JoinHandle};
use std::time::{Duration, Instant};

use cellwatch::app::controls::Controls;
use cellwatch::app::controls_thread::ControlsThread;
use cellwatch::app::run::{run_with_controls, RunSummary};
use cellwatch::app::service::StopSignal;
use cellwatch::config::run::RunConfig;
use cellwatch::geometry::Pose;
use cellwatch::hw::fake::{FakeButton, FakeButtonHandle};
use cellwatch::store::calibration::CalibrationStore;

use crate::broker::{Broker, Subscriber};
use crate::support::{scratch_dir, Process};
use crate::ur_cell::{self, IdleScript, UrCell, UrCellConfig, PROGRAM};

const DEVICE: &str = "cell-r";

/// The cell: its directory (rigs, scenario, run config, state), the broker, the controller.
struct Bench {
    dir: PathBuf,
    broker: Broker,
    ur: UrCell,
    sub: Subscriber,
}

impl Bench {
    /// `scenario_extra`: tables after the scenario's (`[[move]]`); `config_extra`: keys of
    /// `[robot]` (after `model`), then whole tables.
    fn new(
        name: &str,
        ur: UrCellConfig,
        scenario_extra: &str,
        robot_keys: &str,
        tables: &str,
    ) -> Bench {
        let broker = Broker::start(&format!("{name}_broker"));
        let dir = scratch_dir(name);
        let ur = UrCell::start(ur);
        std::fs::write(dir.join("rigs.toml"), ur_cell::rigs_toml()).unwrap();
        std::fs::write(
            dir.join("scenario.toml"),
            format!(
                "{}{scenario_extra}",
                ur_cell::scenario_toml("fps = 10.0\nsupersampling = 1\nnoise_sigma = 2.0\n")
            ),
        )
        .unwrap();
        let dashboard_port = match robot_keys.contains("program") {
            true => format!(
                "dashboard_port = {}",
                ur.dashboard_addr.rsplit(':').next().unwrap()
            ),
            false => String::new(),
        };
        std::fs::write(
            dir.join("run.toml"),
            format!(
                "device_id = \"{DEVICE}\"\nstate_dir = \"state\"\nrigs = \"rigs.toml\"\n\
                 [camera]\nsource = \"sim:scenario.toml\"\nfps = 10.0\nwidth_px = {}\nheight_px = {}\n\
                 [world]\nboard = \"world\"\n\
                 [[component]]\nname = \"{}\"\nboard = \"{}\"\n\
                 [mqtt]\nurl = \"{}\"\ncommands = true\n\
                 [robot]\nmodel = \"ur3\"\n{dashboard_port}\n{robot_keys}\n\
                 [tool]\nboard = \"tool\"\n\
                 [joints]\nsource = \"rtde:{}\"\ntimeout_s = 5\n\
                 [protocol]\nsettle_s = 0.3\nframes_per_pose = 3\n\
                 {tables}",
                ur_cell::WIDTH_PX,
                ur_cell::HEIGHT_PX,
                ur_cell::COMPONENT,
                ur_cell::COMPONENT,
                broker.url(),
                ur.rtde_addr,
            ),
        )
        .unwrap();
        let sub = Subscriber::start(broker.port, &format!("cellwatch/{DEVICE}/#"));
        Bench {
            dir,
            broker,
            ur,
            sub,
        }
    }

    fn config(&self) -> RunConfig {
        RunConfig::from_file(&self.dir.join("run.toml")).unwrap_or_else(|e| panic!("{e}"))
    }

    /// The events of `kind`, one per id (QoS 1 may deliver one twice after a reconnect).
    fn events(&self, kind: &str) -> Vec<serde_json::Value> {
        let mut out: Vec<serde_json::Value> = Vec::new();
        for e in self
            .sub
            .messages()
            .iter()
            .filter(|r| r.topic == format!("cellwatch/{DEVICE}/events"))
            .filter_map(|r| serde_json::from_str::<serde_json::Value>(&r.payload).ok())
            .filter(|e| e["type"] == kind)
        {
            if !out.iter().any(|o| o["id"] == e["id"]) {
                out.push(e);
            }
        }
        out
    }

    /// Waits for the first event of `kind`; the log so far in the message when it does not come.
    fn wait_event(
        &self,
        kind: &str,
        timeout: Duration,
        log: &dyn Fn() -> String,
    ) -> serde_json::Value {
        let deadline = Instant::now() + timeout;
        loop {
            if let Some(e) = self.events(kind).into_iter().next() {
                return e;
            }
            assert!(
                Instant::now() < deadline,
                "no {kind} event within {timeout:?}; events: {:?}\nlog:\n{}",
                self.sub
                    .messages()
                    .iter()
                    .filter(|r| r.topic.ends_with("/events"))
                    .map(|r| r.payload.clone())
                    .collect::<Vec<_>>(),
                log()
            );
            thread::sleep(Duration::from_millis(100));
        }
    }

    fn retained(&self, topic: &str) -> Option<serde_json::Value> {
        self.sub
            .messages()
            .iter()
            .rev()
            .find(|r| r.topic == format!("cellwatch/{DEVICE}/{topic}"))
            .and_then(|r| serde_json::from_str(&r.payload).ok())
    }

    /// A calibration file holding `world_from_base` and `flange_from_tool`.
    fn write_calibration(
        &self,
        name: &str,
        world_from_base: &Pose,
        flange_from_tool: &Pose,
    ) -> PathBuf {
        let json = |p: &Pose| {
            let r = p.rotation.to_rotation_matrix();
            let m = r.matrix();
            serde_json::json!({
                "translation_mm": [p.translation.x, p.translation.y, p.translation.z],
                "rotation": [[m[(0, 0)], m[(0, 1)], m[(0, 2)]], [m[(1, 0)], m[(1, 1)], m[(1, 2)]], [m[(2, 0)], m[(2, 1)], m[(2, 2)]]],
            })
        };
        let v = serde_json::json!({
            "model": "rigid",
            "usable": true,
            "base": json(world_from_base),
            "tool": json(flange_from_tool),
        });
        let path = self.dir.join(name);
        std::fs::write(&path, v.to_string()).unwrap();
        path
    }
}

/// `run` in a thread of this process, with a fake button; its log lines collected.
struct InProcess {
    stop: StopSignal,
    handle: Option<JoinHandle<Result<RunSummary, String>>>,
    log: Arc<Mutex<Vec<u8>>>,
}

#[derive(Clone)]
struct LogWriter(Arc<Mutex<Vec<u8>>>);

impl std::io::Write for LogWriter {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        self.0.lock().unwrap().extend_from_slice(buf);
        Ok(buf.len())
    }
    fn flush(&mut self) -> std::io::Result<()> {
        Ok(())
    }
}

impl InProcess {
    fn start(config: RunConfig) -> (InProcess, FakeButtonHandle) {
        let button = FakeButton::new();
        let handle = button.handle();
        let stop = StopSignal::never();
        let log = Arc::new(Mutex::new(Vec::new()));
        let (stop2, writer) = (stop.clone(), LogWriter(log.clone()));
        let thread = thread::spawn(move || {
            let subscriber = tracing_subscriber::fmt()
                .with_writer(move || writer.clone())
                .with_ansi(false)
                .finish();
            tracing::subscriber::with_default(subscriber, || {
                // As the box reads it: on its own thread, timed however slow the frames.
                let thread = ControlsThread::spawn(Some((Box::new(button), 10)), None)
                    .expect("controls thread");
                let controls = Controls::threaded(thread, false);
                run_with_controls(&config, false, &stop2, Some(controls)).map_err(|e| e.to_string())
            })
        });
        (
            InProcess {
                stop,
                handle: Some(thread),
                log,
            },
            handle,
        )
    }

    fn log(&self) -> String {
        String::from_utf8_lossy(&self.log.lock().unwrap()).into_owned()
    }

    fn stop(&mut self) -> String {
        self.stop.request();
        if let Some(h) = self.handle.take() {
            let r = h.join().expect("the run thread panicked");
            if let Err(e) = r {
                panic!("run failed: {e}\n{}", self.log());
            }
        }
        self.log()
    }
}

impl Drop for InProcess {
    fn drop(&mut self) {
        self.stop.request();
        if let Some(h) = self.handle.take() {
            let _ = h.join();
        }
    }
}

/// Holds the button for `hold` (a long press is 3 s).
fn press(button: &FakeButtonHandle, hold: Duration) {
    button.press();
    thread::sleep(hold);
    button.release();
}

fn translation_mm(v: &serde_json::Value) -> [f64; 3] {
    let a = v["translation_mm"].as_array().unwrap();
    [
        a[0].as_f64().unwrap(),
        a[1].as_f64().unwrap(),
        a[2].as_f64().unwrap(),
    ]
}

fn rotation(v: &serde_json::Value) -> nalgebra::Rotation3<f64> {
    let r = v["rotation"].as_array().unwrap();
    let m = nalgebra::Matrix3::from_fn(|i, j| r[i][j].as_f64().unwrap());
    nalgebra::Rotation3::from_matrix_unchecked(m)
}

fn distance(a: [f64; 3], p: &Pose) -> f64 {
    let t = p.translation.vector;
    ((a[0] - t.x).powi(2) + (a[1] - t.y).powi(2) + (a[2] - t.z).powi(2)).sqrt()
}

/// The calibration path: `n` stops where the camera sees both rigs.
fn calibration_controller(path: Vec<Vec<f64>>) -> UrCellConfig {
    let home = path[0].clone();
    UrCellConfig {
        move_s: 0.4,
        // Real time: the frame loop renders and detects a 1280 x 720 frame in tens of ms on a
        // quiet machine, several times that on a loaded one. A stop needs settle_s, then
        // frames_per_pose frames whose tool rig poses agree within the limits their own
        // uncertainty sets (the defaults otherwise: no hand-set rig_spread_mm): 3 s leaves
        // room for several tries at a few frames a second.
        hold_s: 3.0,
        sample_pause: Duration::from_millis(8),
        idle: IdleScript::Still {
            q_rad: home,
            move_s: 0.4,
        },
        ..UrCellConfig::new(path)
    }
}

/// A cell whose robot runs `path` when the calibration program plays, commissioned with
/// `world_from_base` (and the true tool) in `[robot] calibration`: the bench, its config and
/// its calibration store.
fn commissioned(
    name: &str,
    path: Vec<Vec<f64>>,
    world_from_base: &Pose,
) -> (Bench, RunConfig, CalibrationStore) {
    let bench = Bench::new(
        name,
        calibration_controller(path),
        "",
        &format!("program = \"{PROGRAM}\"\ncalibration = \"commissioning.json\""),
        "",
    );
    bench.write_calibration(
        "commissioning.json",
        world_from_base,
        &ur_cell::truth_cell().flange_from_tool,
    );
    let config = bench.config();
    let store = CalibrationStore::open(&config.state_dir);
    (bench, config, store)
}

#[test]
fn a_long_press_records_solves_and_installs_a_calibration_within_the_bounds() {
    let truth = ur_cell::truth_cell();
    // The commissioning calibration is 3 mm off in x: the field recalibration must find the
    // truth again.
    let off = Pose::translation(3.0, 0.0, 0.0) * truth.world_from_base;
    let (bench, config, store) =
        commissioned("recalibrate_e2e", ur_cell::calibration_path(16, 3), &off);
    let (mut run, button) = InProcess::start(config.clone());
    // The layout is established before the press.
    bench.wait_event("reference_established", Duration::from_secs(60), &|| {
        run.log()
    });
    let old = store.load().unwrap().current.unwrap().1;
    press(&button, Duration::from_millis(3300));
    let done = bench.wait_event("recalibrated", Duration::from_secs(240), &|| run.log());
    let log = run.stop();
    assert!(!log.contains("connection lost"), "{log}");
    assert!(bench.events("recalibration_failed").is_empty(), "{log}");
    assert_eq!(
        done["components"],
        serde_json::json!([ur_cell::COMPONENT]),
        "{done}"
    );
    assert_eq!(bench.events("recalibrated").len(), 1, "{log}");
    let status = bench.ur.status();
    assert_eq!(status.plays, 1, "{status:?}");
    assert_eq!(status.paths_finished, 1, "{status:?}");

    // The new calibration: in the store, on …/calibration, named by the event.
    let new = store.load().unwrap().current.unwrap().1;
    assert_ne!(new.id, old.id);
    assert_eq!(new.source, "field recalibration");
    let c = &done["calibration"];
    assert_eq!(c["id"], new.id.as_str(), "{done}");
    assert_eq!(c["previous_id"], old.id.as_str(), "{done}");
    let retained = bench.retained("calibration").expect("…/calibration");
    assert_eq!(retained["id"], new.id.as_str());
    let base_mm = distance(translation_mm(&retained["base"]), &truth.world_from_base);
    let base_deg = (rotation(&retained["base"]).transpose()
        * truth.world_from_base.rotation.to_rotation_matrix())
    .angle()
    .to_degrees();
    let tool_mm = distance(translation_mm(&retained["tool"]), &truth.flange_from_tool);
    println!(
        "field recalibration against the truth: base {base_mm:.3} mm, {base_deg:.4} deg; tool \
         {tool_mm:.3} mm; change against the commissioning calibration {:.3} mm; held-out \
         {} mm",
        c["base_change_mm"], c["held_out_rms_mm"]
    );
    // Within three times the calibration's own uncertainty (the norm of its 1-sigma std over
    // the three axes): 16 poses of a camera 1.26 m away leave the base about 0.3 mm uncertain
    // (residual rms about 0.7 mm), and how far off one run comes depends on which frames the
    // stops caught. And never beyond 1 mm, 0.1 deg, 0.3 mm, whatever the std says.
    let sigma = |key: &str| {
        new.result["std"][key]
            .as_array()
            .unwrap_or_else(|| panic!("std.{key} in {}", new.result))
            .iter()
            .map(|v| v.as_f64().unwrap().powi(2))
            .sum::<f64>()
            .sqrt()
    };
    let (base_sigma_mm, base_sigma_deg, tool_sigma_mm) = (
        sigma("base_translation_mm"),
        sigma("base_rotation_deg"),
        sigma("tool_translation_mm"),
    );
    println!(
        "its 1-sigma: base {base_sigma_mm:.3} mm, {base_sigma_deg:.4} deg; tool {tool_sigma_mm:.3} mm"
    );
    assert!(
        base_mm <= (3.0 * base_sigma_mm).min(1.0),
        "base {base_mm:.3} mm from the truth, 1-sigma {base_sigma_mm:.3} mm\n{log}"
    );
    assert!(
        base_deg <= (3.0 * base_sigma_deg).min(0.1),
        "base {base_deg:.4} deg from the truth, 1-sigma {base_sigma_deg:.4} deg\n{log}"
    );
    assert!(
        tool_mm <= (3.0 * tool_sigma_mm).min(0.3),
        "tool {tool_mm:.3} mm from the truth, 1-sigma {tool_sigma_mm:.3} mm\n{log}"
    );
    // The commissioning calibration was 3 mm off: that is the change.
    assert!(
        (c["base_change_mm"].as_f64().unwrap() - 3.0).abs() < 0.3,
        "{done}"
    );
    // The session is kept for the user, and the next recalibration starts afresh.
    let last = config.state_dir.join("recalibration/last-session");
    assert!(last.join("session.toml").is_file(), "{log}");
    assert!(!config.state_dir.join("recalibration/session").exists());
}

#[test]
fn a_path_that_cannot_determine_the_base_fails_the_gate_and_keeps_the_old_calibration() {
    let truth = ur_cell::truth_cell();
    // Only the last wrist joint turns: the base is not determined.
    let start = ur_cell::calibration_path(1, 5).remove(0);
    let path: Vec<Vec<f64>> = (0..6)
        .map(|k| {
            let mut q = start.clone();
            q[5] += 0.25 * k as f64 - 0.6;
            q
        })
        .collect();
    let (bench, config, store) = commissioned("recalibrate_gate", path, &truth.world_from_base);
    let (mut run, button) = InProcess::start(config.clone());
    bench.wait_event("reference_established", Duration::from_secs(60), &|| {
        run.log()
    });
    let old = store.load().unwrap().current.unwrap().1;
    press(&button, Duration::from_millis(3300));
    let failed = bench.wait_event("recalibration_failed", Duration::from_secs(180), &|| {
        run.log()
    });
    let log = run.stop();
    let reason = failed["reason"].as_str().unwrap();
    println!("recalibration_failed: {reason}");
    assert!(reason.contains("not determined"), "{reason}\n{log}");
    assert!(
        ["x0", "y0", "z0"]
            .iter()
            .any(|p| reason.contains(&format!("parameter {p} "))),
        "{reason}"
    );
    assert!(bench.events("recalibrated").is_empty());
    assert_eq!(store.load().unwrap().current.unwrap().1.id, old.id);
    assert_eq!(
        bench.retained("calibration").unwrap()["id"],
        old.id.as_str()
    );
}

#[test]
fn a_second_long_press_cancels_stops_the_program_and_keeps_the_old_calibration() {
    let truth = ur_cell::truth_cell();
    let (bench, config, store) = commissioned(
        "recalibrate_cancel",
        ur_cell::calibration_path(12, 9),
        &truth.world_from_base,
    );
    let session = config.state_dir.join("recalibration/session");
    let (mut run, button) = InProcess::start(config.clone());
    bench.wait_event("reference_established", Duration::from_secs(60), &|| {
        run.log()
    });
    let old = store.load().unwrap().current.unwrap().1;
    press(&button, Duration::from_millis(3300));
    let deadline = Instant::now() + Duration::from_secs(60);
    while pose_rows(&session) < 6 {
        assert!(
            Instant::now() < deadline,
            "no 2 poses recorded\n{}",
            run.log()
        );
        thread::sleep(Duration::from_millis(50));
    }
    press(&button, Duration::from_millis(3300));
    let failed = bench.wait_event("recalibration_failed", Duration::from_secs(30), &|| {
        run.log()
    });
    // The program is stopped through the Dashboard Server.
    let stopped = bench
        .ur
        .wait_until(Duration::from_secs(10), |s| s.stopped_by_client >= 1);
    let log = run.stop();
    assert!(
        stopped.is_some(),
        "the program was not stopped: {:?}\n{log}",
        bench.ur.status()
    );
    let reason = failed["reason"].as_str().unwrap();
    assert!(
        reason.contains("cancelled by the button while recording"),
        "{reason}"
    );
    assert_eq!(store.load().unwrap().current.unwrap().1.id, old.id);
    // The partial session stays for the next recalibration to continue.
    assert!(pose_rows(&session) >= 6);
    assert!(bench.events("recalibrated").is_empty());
}

#[test]
fn the_robot_base_moved_by_2_mm_in_the_rendered_cell_is_one_robot_moved() {
    let truth = ur_cell::truth_cell();
    let stops = ur_cell::calibration_path(6, 11);
    // Holds long enough for settle_s 0.3 and 3 frames at 2 frames a second (a loaded machine).
    let controller = UrCellConfig {
        move_s: 0.4,
        hold_s: 2.0,
        sample_pause: Duration::from_millis(8),
        idle: IdleScript::Cycle {
            stops: stops.clone(),
            move_s: 0.4,
            hold_s: 2.0,
        },
        ..UrCellConfig::new(stops)
    };
    // The base moves 2 mm in y at 45 s of the scene's clock: the seconds since the first
    // frame, as the cell follows the live robot (real time, however slow the frames).
    const MOVE_AT_S: f64 = 45.0;
    let bench = Bench::new(
        "recalibrate_robot_moved",
        controller,
        &format!(
            "[[move]]\nat_s = {MOVE_AT_S:?}\nrig = \"robot\"\ntranslation_mm = [0.0, 2.0, 0.0]\n"
        ),
        "calibration = \"commissioning.json\"\nthreshold_mm = 1.0",
        "",
    );
    bench.write_calibration(
        "commissioning.json",
        &truth.world_from_base,
        &truth.flange_from_tool,
    );
    let robot_states = || -> Vec<serde_json::Value> {
        bench
            .sub
            .messages()
            .iter()
            .filter(|r| r.topic.ends_with("/robot/state"))
            .filter_map(|r| serde_json::from_str(&r.payload).ok())
            .collect()
    };
    let started = Instant::now();
    let (mut run, _button) = InProcess::start(bench.config());
    // Every state received before MOVE_AT_S after the start was published before the move
    // (the scene's clock starts later, at the first frame).
    thread::sleep(Duration::from_secs_f64(MOVE_AT_S).saturating_sub(started.elapsed()));
    let before = robot_states();
    let moved = bench.wait_event("robot_moved", Duration::from_secs(400), &|| run.log());
    let log = run.stop();
    let states = robot_states()
        .iter()
        .map(|s| s.to_string())
        .collect::<Vec<_>>()
        .join("\n");
    let shift = |s: &serde_json::Value| s["distance_mm"].as_f64().unwrap();
    let largest_before = before.iter().map(shift).fold(0.0, f64::max);
    println!(
        "robot/state before the move: {} still stops, largest shift {largest_before:.3} mm, \
         the last {:.3} mm",
        before.len(),
        before.last().map_or(f64::NAN, shift)
    );
    assert!(
        before.len() >= 2,
        "the still robot was not watched before the move\nrobot/state:\n{states}\n{log}"
    );
    // One stop's estimate carries the view's noise (about 0.5 mm); never an alarm (1 mm), and
    // the estimate over the recent stops is within 0.5 mm.
    assert!(
        largest_before < 1.0 && before.iter().all(|s| s["status"] == "ok"),
        "{largest_before} mm\nrobot/state:\n{states}\n{log}"
    );
    let last_before = shift(before.last().unwrap());
    assert!(
        last_before < 0.5,
        "{last_before} mm\nrobot/state:\n{states}\n{log}"
    );
    assert_eq!(bench.events("robot_moved").len(), 1, "{log}");
    let d = moved["distance_mm"].as_f64().unwrap();
    let offset = moved["offset_mm"].as_array().unwrap();
    let (ox, oy, oz) = (
        offset[0].as_f64().unwrap(),
        offset[1].as_f64().unwrap(),
        offset[2].as_f64().unwrap(),
    );
    let error_mm = (ox.powi(2) + (oy - 2.0).powi(2) + oz.powi(2)).sqrt();
    println!("robot_moved: {d:.3} mm, offset ({ox:.3}, {oy:.3}, {oz:.3}) mm: {error_mm:.3} mm from the 2 mm truth");
    assert!(error_mm <= 0.5, "{moved}\n{log}");
    assert!(bench.events("returned").is_empty(), "{log}");
    assert!(log.contains("robot_moved robot"), "{log}");
}

#[test]
fn a_joint_feed_that_falls_silent_is_opened_again() {
    let truth = ur_cell::truth_cell();
    let (bench, config, _) = commissioned(
        "recalibrate_silent_feed",
        ur_cell::calibration_path(2, 3),
        &truth.world_from_base,
    );
    let (mut run, _button) = InProcess::start(config);
    let feed = format!("joint feed rtde:{}: connected", bench.ur.rtde_addr);
    let connected = |log: &str| log.matches(feed.as_str()).count();
    let deadline = Instant::now() + Duration::from_secs(30);
    while connected(&run.log()) < 1 {
        assert!(Instant::now() < deadline, "{}", run.log());
        thread::sleep(Duration::from_millis(100));
    }
    // Silent for longer than [joints] timeout_s = 5, the connection open.
    bench.ur.set_muted(true);
    thread::sleep(Duration::from_secs(7));
    bench.ur.set_muted(false);
    let deadline = Instant::now() + Duration::from_secs(30);
    while connected(&run.log()) < 2 {
        assert!(
            Instant::now() < deadline,
            "not opened again: {:?}\n{}",
            bench.ur.status(),
            run.log()
        );
        thread::sleep(Duration::from_millis(100));
    }
    let log = run.stop();
    assert!(
        log.contains("no reading for 5 s ([joints] timeout_s)"),
        "{log}"
    );
    assert!(
        bench.ur.status().rtde_connections >= 2,
        "{:?}",
        bench.ur.status()
    );
}

// ---------------------------------------------------------------------------------------------
// Power cuts: the binary, killed

fn spawn_run(bench: &Bench, tag: &str) -> (Process, PathBuf) {
    let log = bench.dir.join(format!("{tag}.log"));
    let child = Command::new(env!("CARGO_BIN_EXE_cellwatch"))
        .args(["run", "--config"])
        .arg(bench.dir.join("run.toml"))
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(Stdio::from(std::fs::File::create(&log).unwrap()))
        .spawn()
        .map(Process::new)
        .expect("cellwatch run");
    (child, log)
}

fn read(path: &Path) -> String {
    std::fs::read_to_string(path).unwrap_or_default()
}

/// Complete pose rows in a session's poses.csv.
fn pose_rows(session: &Path) -> usize {
    read(&session.join("poses.csv"))
        .lines()
        .skip(1)
        .filter(|l| !l.is_empty())
        .count()
}

fn request_recalibrate(bench: &Bench, id: &str) {
    let status = Command::new("mosquitto_pub")
        .args([
            "-h",
            "127.0.0.1",
            "-p",
            &bench.broker.port.to_string(),
            "-q",
            "1",
            "-t",
        ])
        .arg(format!("cellwatch/{DEVICE}/request/recalibrate"))
        .arg("-m")
        .arg(format!("{{\"request_id\":\"{id}\"}}"))
        .status()
        .expect("mosquitto_pub");
    assert!(status.success());
}

#[test]
fn a_power_cut_while_recording_keeps_the_old_calibration_and_the_session_resumes() {
    let truth = ur_cell::truth_cell();
    let off = Pose::translation(0.0, 2.0, 0.0) * truth.world_from_base;
    let (bench, config, store) = commissioned(
        "recalibrate_power_cut",
        ur_cell::calibration_path(12, 7),
        &off,
    );
    let session = config.state_dir.join("recalibration/session");

    let (mut child, log) = spawn_run(&bench, "first");
    bench.wait_event("reference_established", Duration::from_secs(60), &|| {
        read(&log)
    });
    let old = store.load().unwrap().current.unwrap().1;
    request_recalibrate(&bench, "r1");
    // Killed once the session holds 4 poses (12 rows), mid-path.
    let deadline = Instant::now() + Duration::from_secs(120);
    while pose_rows(&session) < 12 {
        assert!(
            Instant::now() < deadline,
            "no 4 poses recorded\n{}",
            read(&log)
        );
        thread::sleep(Duration::from_millis(50));
    }
    child.kill().unwrap();
    let _ = child.wait();
    let rows_at_kill = pose_rows(&session);
    assert_eq!(
        store.load().unwrap().current.unwrap().1.id,
        old.id,
        "{}",
        read(&log)
    );
    assert!(bench.events("recalibrated").is_empty());

    // Restarted: the old calibration is in force; a new recalibration continues the session.
    // The request goes out once the second process is online: it subscribes to its requests
    // before it announces itself, and a request sent earlier would reach no one.
    let online = || {
        bench
            .sub
            .messages()
            .iter()
            .filter(|m| m.topic.ends_with("/available") && m.payload == "online")
            .count()
    };
    let online_before = online();
    let (mut child, log2) = spawn_run(&bench, "second");
    let deadline = Instant::now() + Duration::from_secs(60);
    while !read(&log2).contains("calibration in force") || online() == online_before {
        assert!(Instant::now() < deadline, "{}", read(&log2));
        thread::sleep(Duration::from_millis(100));
    }
    assert_eq!(store.load().unwrap().current.unwrap().1.id, old.id);
    request_recalibrate(&bench, "r2");
    let done = bench.wait_event("recalibrated", Duration::from_secs(240), &|| read(&log2));
    let _ = child.kill();
    let _ = child.wait();
    let text = read(&log2);
    let resumed = format!("continuing the session: {} poses stored", rows_at_kill / 3);
    assert!(text.contains(&resumed), "expected '{resumed}' in:\n{text}");
    let new = store.load().unwrap().current.unwrap().1;
    assert_eq!(done["calibration"]["id"], new.id.as_str());
    assert_ne!(new.id, old.id);
    // Every stop of the path once: the resumed poses were not recorded twice.
    let last = config.state_dir.join("recalibration/last-session");
    assert_eq!(pose_rows(&last), 12 * 3, "{text}");
}

// ---------------------------------------------------------------------------------------------
// The stillness rule on the rendered cell's tool rig

/// Captures abandoned at the calibration path's stops of the rendered cell (1280 x 720, sensor
/// noise 2 grey levels, the tool rig about 1 m away), the rig truly still: once held to the
/// fixed default spread (0.5 mm / 0.2 deg) and once to each view's own uncertainty. Prints
/// both rates (`--nocapture`); the second must capture every stop with few abandons.
#[test]
fn the_rendered_cells_still_tool_rig_is_judged_by_its_own_uncertainty() {
    use cellwatch::app::measure::tool_rig_view;
    use cellwatch::capture::sim::SimSource;
    use cellwatch::capture::FrameSource;
    use cellwatch::joints::JointSample;
    use cellwatch::protocol::stillness::{
        RigView, StillnessEvent, StillnessMachine, StillnessOptions,
    };
    use cellwatch::vision::{FramePipeline, RenderOptions};

    const FRAMES_PER_STOP: usize = 20;
    let cell = ur_cell::truth_cell();
    let rigs = [cell.world_rig.clone(), cell.tool_rig.clone()];
    let mut pipeline = FramePipeline::new(cell.cameras[0].model, &rigs).unwrap();
    let camera = *pipeline.camera();
    let options = RenderOptions {
        supersampling: 1,
        noise_sigma: 2.0,
        seed: 19,
        ..RenderOptions::default()
    };
    let mut source = SimSource::new(cell, options, "rendered cell").unwrap();
    let joints = source.joints();
    let stillness = StillnessOptions {
        settle_s: 0.0,
        ..StillnessOptions::default()
    };
    // (captured, abandoned, stops never captured) for the fixed rule and for the own one.
    let mut tally = [(0usize, 0usize, 0usize); 2];
    let mut sigmas = Vec::new();
    for (stop, q) in ur_cell::calibration_path(12, 7).iter().enumerate() {
        joints.set(q);
        let mut machines = [0, 1].map(|_| StillnessMachine::new(stillness.clone()).unwrap());
        let sample = JointSample {
            ts_s: stop as f64,
            q_rad: q.clone(),
            qd_rad_s: Some(vec![0.0; q.len()]),
        };
        for m in &mut machines {
            m.on_joints(&sample).unwrap();
        }
        for _ in 0..FRAMES_PER_STOP {
            let frame = source.next_frame().unwrap().unwrap();
            let observation = pipeline.process(&frame.image).unwrap();
            let view = observation
                .pose_of(1)
                .map(|p| tool_rig_view(&camera, observation, p));
            if let Some(v) = &view {
                sigmas.push((v.position_sigma_mm, v.rotation_sigma_deg));
            }
            let fixed = view.map(|v| RigView::without_sigma(v.pose));
            for (k, v) in [fixed, view].iter().enumerate() {
                if machines[k].poses_captured() > 0 {
                    continue;
                }
                match machines[k].on_rig_frame(v.as_ref()) {
                    Some(StillnessEvent::Captured { .. }) => tally[k].0 += 1,
                    Some(StillnessEvent::Aborted { .. }) => tally[k].1 += 1,
                    _ => {}
                }
            }
        }
        for (k, m) in machines.iter().enumerate() {
            if m.poses_captured() == 0 {
                tally[k].2 += 1;
            }
        }
    }
    let median = |mut v: Vec<f64>| {
        v.sort_by(f64::total_cmp);
        v[v.len() / 2]
    };
    let sigma_mm = median(sigmas.iter().map(|s| s.0).collect());
    let sigma_deg = median(sigmas.iter().map(|s| s.1).collect());
    let rate = |(captured, abandoned, _): (usize, usize, usize)| {
        100.0 * abandoned as f64 / (captured + abandoned).max(1) as f64
    };
    for (name, t) in [
        ("fixed 0.5 mm / 0.2 deg", tally[0]),
        ("own uncertainty", tally[1]),
    ] {
        eprintln!(
            "stillness on the rendered cell, {name}: {} stops captured, {} captures abandoned \
             ({:.0} %), {} of 12 stops never captured in {FRAMES_PER_STOP} frames \
             (view sigma median {sigma_mm:.3} mm / {sigma_deg:.3} deg)",
            t.0,
            t.1,
            rate(t),
            t.2
        );
    }
    let own = tally[1];
    assert_eq!(own.2, 0, "stops never captured: {tally:?}");
    assert!(rate(own) <= 10.0, "{tally:?}");
}
