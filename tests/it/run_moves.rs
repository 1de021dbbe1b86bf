//! `cellwatch run` as a process on rendered scenarios, against a real mosquitto with
//! mosquitto_sub as the independent client: the camera bumped by 20 mm is one `camera_moved`
//! (its distance the bump's) and no component alarm; the world rig moved by 5 mm is one
//! `reference_moved` and no component alarm; 1000 static frames with sensor noise and light
//! changes are no event beyond the first start's reference establishments.

use std::path::Path;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use crate::broker::{Broker, Subscriber};
use crate::support::scratch_dir;

/// The two components of the cell, placed as the demo places them.
const COMPONENTS: &str = "[[component]]\nrig = \"fixture-a\"\ntranslation_mm = [230.0, 60.0, 0.0]\nrotation_deg = [0.0, 0.0, 10.0]\n\
     [[component]]\nrig = \"pallet\"\ntranslation_mm = [-170.0, 150.0, 0.0]\n";

/// A cell watched through a `width_px` x `height_px` camera: the scenario is fps 10, the
/// camera 1 m away, `COMPONENTS`, with `head` keys and `extra` tables; `config_extra` ends the
/// run config (a `[monitor]` table).
struct Cell<'a> {
    width_px: u32,
    height_px: u32,
    head: &'a str,
    extra: &'a str,
    config_extra: &'a str,
}

fn write_cell(dir: &Path, port: u16, cell: &Cell) {
    let Cell {
        width_px,
        height_px,
        head,
        extra,
        config_extra,
    } = cell;
    let demo = Path::new(env!("CARGO_MANIFEST_DIR")).join("demo");
    std::fs::copy(demo.join("rigs.toml"), dir.join("rigs.toml")).unwrap();
    std::fs::write(
        dir.join("scenario.toml"),
        format!(
            "fps = 10.0\nsupersampling = 2\n{head}camera_position_mm = [350.0, -450.0, 800.0]\ncamera_target_mm = [20.0, 60.0, 0.0]\n\
             {COMPONENTS}{extra}"
        ),
    )
    .unwrap();
    std::fs::write(
        dir.join("run.toml"),
        format!(
            "device_id = \"t-moves\"\nstate_dir = \"state\"\nrigs = \"rigs.toml\"\n\
             [camera]\nsource = \"sim:scenario.toml\"\nfps = 10.0\nwidth_px = {width_px}\nheight_px = {height_px}\n\
             [world]\nboard = \"world\"\n\
             [[component]]\nname = \"fixture-a\"\nboard = \"fixture-a\"\n\
             [[component]]\nname = \"pallet\"\nboard = \"pallet\"\n\
             [mqtt]\nurl = \"mqtt://127.0.0.1:{port}\"\n{config_extra}"
        ),
    )
    .unwrap();
}

/// What one `cellwatch run --exit-at-end` told: the events mosquitto_sub received (type,
/// component or "-", the whole payload), the frames processed and the wall time.
struct Outcome {
    events: Vec<(String, String, serde_json::Value)>,
    frames: u64,
    wall_s: f64,
    log: String,
    /// The last state payload of each component (topic, payload).
    states: Vec<(String, String)>,
}

impl Outcome {
    fn kinds(&self) -> Vec<String> {
        self.events
            .iter()
            .map(|(t, c, _)| format!("{t}:{c}"))
            .collect()
    }

    fn of_type(&self, kind: &str) -> Vec<&serde_json::Value> {
        self.events
            .iter()
            .filter(|(t, _, _)| t == kind)
            .map(|(_, _, e)| e)
            .collect()
    }
}

fn run_cell(name: &str, cell: &Cell) -> Outcome {
    run_cell_in(name, &scratch_dir(name), cell, &|config| config)
}

/// [`run_cell`] in `dir`, keeping what its state directory holds from an earlier run, with
/// the run config passed through `edit` first.
fn run_cell_in(name: &str, dir: &Path, cell: &Cell, edit: &dyn Fn(String) -> String) -> Outcome {
    let broker = Broker::start(&format!("{name}_broker"));
    let dir = dir.to_path_buf();
    write_cell(&dir, broker.port, cell);
    let config = std::fs::read_to_string(dir.join("run.toml")).unwrap();
    std::fs::write(dir.join("run.toml"), edit(config)).unwrap();
    let sub = Subscriber::start(broker.port, "cellwatch/t-moves/#");
    let log_path = dir.join("run.log");
    let started = Instant::now();
    let out = Command::new(env!("CARGO_BIN_EXE_cellwatch"))
        .args(["run", "--exit-at-end", "--config"])
        .arg(dir.join("run.toml"))
        .stdout(Stdio::piped())
        .stderr(Stdio::from(std::fs::File::create(&log_path).unwrap()))
        .output()
        .expect("run cellwatch run");
    let wall_s = started.elapsed().as_secs_f64();
    let log = std::fs::read_to_string(&log_path).unwrap_or_default();
    assert!(out.status.success(), "{}\n{log}", out.status);
    let stdout = String::from_utf8_lossy(&out.stdout).into_owned();
    // "processed N frames, M events"
    let frames = stdout
        .split("processed ")
        .nth(1)
        .and_then(|s| s.split_whitespace().next())
        .and_then(|n| n.parse::<u64>().ok())
        .unwrap_or_else(|| panic!("no frame count in {stdout:?}\n{log}"));
    // Everything is published before the exit, then the last will; wait for `offline`.
    assert!(
        sub.wait_for(
            |r| r.topic.ends_with("/available") && r.payload == "offline",
            Duration::from_secs(10)
        )
        .is_some(),
        "no offline after the run\n{log}"
    );
    let events = sub
        .messages()
        .iter()
        .filter(|r| r.topic == "cellwatch/t-moves/events")
        .map(|r| {
            let e: serde_json::Value = serde_json::from_str(&r.payload).unwrap();
            (
                e["type"].as_str().unwrap_or("?").to_string(),
                e["component"].as_str().unwrap_or("-").to_string(),
                e,
            )
        })
        .collect();
    let mut states: Vec<(String, String)> = Vec::new();
    for r in sub.messages() {
        if r.topic.contains("/component/") && r.topic.ends_with("/state") {
            states.retain(|(t, _)| *t != r.topic);
            states.push((r.topic.clone(), r.payload.clone()));
        }
    }
    Outcome {
        events,
        frames,
        wall_s,
        log,
        states,
    }
}

/// Event types that are alarms or layout changes (everything but the first start's
/// `reference_established`).
const ALARMS: [&str; 6] = [
    "moved",
    "missing",
    "returned",
    "found",
    "reference_moved",
    "camera_moved",
];

#[test]
fn a_camera_bumped_by_20_mm_is_one_camera_moved_and_no_component_alarm() {
    let o = run_cell(
        "run_moves_camera",
        &Cell {
            width_px: 960,
            height_px: 540,
            head: "duration_s = 9.0\n",
            extra: "[[move]]\nat_s = 4.0\nrig = \"camera\"\ntranslation_mm = [20.0, 0.0, 0.0]\n",
            config_extra: "",
        },
    );
    println!(
        "camera bump: {} frames in {:.1} s, events {:?}",
        o.frames,
        o.wall_s,
        o.kinds()
    );
    assert_eq!(o.frames, 90);
    let camera = o.of_type("camera_moved");
    assert_eq!(camera.len(), 1, "{:?}\n{}", o.kinds(), o.log);
    let d = camera[0]["distance_mm"].as_f64().unwrap();
    println!("camera_moved: {}", camera[0]);
    assert!(
        (d - 20.0).abs() < 2.0,
        "camera_moved by {d} mm: {}",
        camera[0]
    );
    for kind in ["moved", "missing", "reference_moved", "returned", "found"] {
        assert!(
            o.of_type(kind).is_empty(),
            "{kind} after a camera bump: {:?}\n{}",
            o.kinds(),
            o.log
        );
    }
}

#[test]
fn the_world_rig_moved_by_5_mm_is_one_reference_moved_and_no_component_alarm() {
    let o = run_cell(
        "run_moves_world",
        &Cell {
            width_px: 960,
            height_px: 540,
            head: "duration_s = 9.0\n",
            extra: "[[move]]\nat_s = 4.0\nrig = \"world\"\ntranslation_mm = [5.0, 0.0, 0.0]\n",
            config_extra: "",
        },
    );
    println!(
        "world move: {} frames in {:.1} s, events {:?}",
        o.frames,
        o.wall_s,
        o.kinds()
    );
    assert_eq!(o.frames, 90);
    let moved = o.of_type("reference_moved");
    assert_eq!(moved.len(), 1, "{:?}\n{}", o.kinds(), o.log);
    let d = moved[0]["distance_mm"].as_f64().unwrap();
    println!("reference_moved: {}", moved[0]);
    assert!(
        (d - 5.0).abs() < 1.0,
        "reference_moved by {d} mm: {}",
        moved[0]
    );
    for kind in ["moved", "missing", "camera_moved", "returned", "found"] {
        assert!(
            o.of_type(kind).is_empty(),
            "{kind} after a world rig move: {:?}\n{}",
            o.kinds(),
            o.log
        );
    }
}

#[test]
fn a_thousand_static_frames_with_noise_and_light_changes_are_no_event() {
    let lights = [
        (10.0, 0.7, 10.0),
        (22.0, 1.3, -20.0),
        (35.0, 0.85, 25.0),
        (48.0, 1.2, 0.0),
        (61.0, 0.75, -10.0),
        (74.0, 1.1, 15.0),
        (87.0, 1.0, 0.0),
    ];
    let extra: String = lights
        .iter()
        .map(|(at, gain, offset)| {
            format!("[[light]]\nat_s = {at:.1}\ngain = {gain}\noffset = {offset:.1}\n")
        })
        .collect();
    // A light change that blinded detection for more than 2 s would be a `missing` (the
    // default 30 s would hide it: the light holds 13 s at a time).
    let o = run_cell(
        "run_moves_static",
        &Cell {
            width_px: 960,
            height_px: 540,
            head: "duration_s = 100.0\nnoise_sigma = 3.0\nseed = 7\n",
            extra: &extra,
            config_extra: "[monitor]\nmissing_after_s = 2.0\n",
        },
    );
    println!(
        "static cell: {} frames processed in {:.1} s wall ({:.1} ms per frame), events {:?}",
        o.frames,
        o.wall_s,
        o.wall_s * 1000.0 / o.frames as f64,
        o.kinds()
    );
    for (topic, payload) in &o.states {
        println!("last {topic}: {payload}");
    }
    assert_eq!(o.frames, 1000);
    // Each state gives the smallest move its views can tell (with these light changes, which
    // shift the poses by tenths of a mm, it comes near the 1.5 mm threshold).
    assert_eq!(o.states.len(), 2, "{:?}", o.states);
    for (topic, payload) in &o.states {
        let state: serde_json::Value = serde_json::from_str(payload).unwrap();
        let mm = state["min_detectable_mm"].as_f64().unwrap_or(f64::NAN);
        let deg = state["min_detectable_deg"].as_f64().unwrap_or(f64::NAN);
        assert!(mm > 0.0 && deg > 0.0, "{topic}: {state}");
    }
    // The store starts empty: the first steady frames establish each reference, once.
    let mut established = o.kinds();
    established.sort();
    assert_eq!(
        established,
        vec![
            "reference_established:fixture-a",
            "reference_established:pallet"
        ],
        "{}",
        o.log
    );
}

#[test]
fn a_light_dimmed_to_near_dark_is_no_move_only_missing_and_found() {
    // At a tenth of the light (about 20 grey levels of marker contrast) the edge fit is
    // biased: the pallet's views were 2-5 mm off in depth and it read `moved` 2.6 mm, then
    // `returned`. Such views are not used (`[monitor] min_marker_contrast`): the rigs are
    // unseen, `missing` after 2 s here, and `found` when the light is back.
    let o = run_cell(
        "run_moves_dark",
        &Cell {
            width_px: 960,
            height_px: 540,
            head: "duration_s = 15.0\nnoise_sigma = 3.0\nseed = 7\n",
            extra: "[[light]]\nat_s = 5.0\ngain = 0.1\noffset = 0.0\n\
                    [[light]]\nat_s = 10.0\ngain = 1.0\noffset = 0.0\n",
            config_extra: "[monitor]\nmissing_after_s = 2.0\n",
        },
    );
    println!("dimmed light: events {:?}", o.kinds());
    for kind in ["moved", "returned", "reference_moved", "camera_moved"] {
        assert!(
            o.of_type(kind).is_empty(),
            "{kind}: {:?}\n{}",
            o.kinds(),
            o.log
        );
    }
    for kind in ["missing", "found"] {
        assert_eq!(
            o.of_type(kind).len(),
            2,
            "{kind}: {:?}\n{}",
            o.kinds(),
            o.log
        );
    }
}

/// Issue 20, 5: each component's smallest detectable move, as its state gives it on a rendered
/// cell, holds: with each threshold at its component's figure, the static frames give no alarm,
/// fixture-a pushed by 1.5 times its figure is told, the pallet pushed by 0.4 times its figure
/// is not. CELLWATCH_FIGURE_FRAMES makes the static part longer (default 300, e.g. 3000 by hand).
#[test]
fn a_threshold_at_the_smallest_detectable_move_holds_on_a_rendered_cell() {
    let measured = run_cell(
        "run_moves_static_figures",
        &Cell {
            width_px: 960,
            height_px: 540,
            head: "duration_s = 40.0\nnoise_sigma = 3.0\nseed = 7\n",
            extra: "",
            config_extra: "",
        },
    );
    let o = &measured;
    // The same cell again, from the reference just stored, each threshold at its figure.
    let figure = |name: &str| {
        let (_, payload) = o
            .states
            .iter()
            .find(|(t, _)| t.contains(&format!("/component/{name}/")))
            .unwrap();
        let state: serde_json::Value = serde_json::from_str(payload).unwrap();
        // Rounded up to the 0.001 mm a user would write.
        (state["min_detectable_mm"].as_f64().unwrap() * 1000.0).ceil() / 1000.0
    };
    let (fixture_mm, pallet_mm) = (figure("fixture-a"), figure("pallet"));
    let static_frames: u64 = std::env::var("CELLWATCH_FIGURE_FRAMES")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(300);
    let push_at_s = static_frames as f64 / 10.0;
    let pushes = format!(
        "[[move]]\nat_s = {push_at_s:.1}\nrig = \"fixture-a\"\ntranslation_mm = [{:.4}, 0.0, 0.0]\n\
         [[move]]\nat_s = {push_at_s:.1}\nrig = \"pallet\"\ntranslation_mm = [0.0, {:.4}, 0.0]\n",
        1.5 * fixture_mm,
        0.4 * pallet_mm
    );
    let dir = Path::new(env!("CARGO_TARGET_TMPDIR")).join("run_moves_static_figures");
    let at_the_figures = run_cell_in(
        "run_moves_figures",
        &dir,
        &Cell {
            width_px: 960,
            height_px: 540,
            head: &format!(
                "duration_s = {:.1}\nnoise_sigma = 3.0\nseed = 8\n",
                push_at_s + 10.0
            ),
            extra: &pushes,
            config_extra: "",
        },
        &|config| {
            config
                .replace(
                    "board = \"fixture-a\"\n",
                    &format!("board = \"fixture-a\"\nthreshold_mm = {fixture_mm}\n"),
                )
                .replace(
                    "board = \"pallet\"\n",
                    &format!("board = \"pallet\"\nthreshold_mm = {pallet_mm}\n"),
                )
        },
    );
    println!(
        "thresholds at the figures (fixture-a {fixture_mm} mm, pallet {pallet_mm} mm), {static_frames} static \
         frames, then fixture-a pushed {:.4} mm and the pallet {:.4} mm: {:?}",
        1.5 * fixture_mm,
        0.4 * pallet_mm,
        at_the_figures.kinds()
    );
    assert_eq!(
        at_the_figures.kinds(),
        vec!["moved:fixture-a"],
        "{}",
        at_the_figures.log
    );
    let moved = at_the_figures.of_type("moved")[0];
    let told_mm = moved["distance_mm"].as_f64().unwrap();
    assert!(told_mm > fixture_mm, "{moved}");
    for kind in ALARMS {
        assert!(
            o.of_type(kind).is_empty(),
            "{kind} in a static cell: {:?}\n{}",
            o.kinds(),
            o.log
        );
    }
}

/// `check-config --watch S` watches the configured camera through the appliance's own frame
/// work (a scratch store, no broker) and says per component the smallest move it can tell
/// against its thresholds: the demo cell at 5 fps for 16 s, fixture-a at the demo's 1.5 mm
/// (well above its figure), fixture-b at 0.5 mm (below it). The configured state directory is
/// not touched.
#[test]
fn check_config_watch_says_which_thresholds_the_views_can_hold() {
    let dir = scratch_dir("check_config_watch");
    let demo = Path::new(env!("CARGO_MANIFEST_DIR")).join("demo");
    std::fs::copy(demo.join("rigs.toml"), dir.join("rigs.toml")).unwrap();
    let scenario = std::fs::read_to_string(demo.join("scenario.toml")).unwrap();
    // The static cell: the demo's scenario up to its push, at 5 fps.
    let scenario = scenario[..scenario.find("[[move]]").unwrap()]
        .replace("fps = 10.0", "fps = 5.0")
        .replace("duration_s = 16.0", "duration_s = 60.0");
    std::fs::write(dir.join("scenario.toml"), scenario).unwrap();
    let config = std::fs::read_to_string(demo.join("run.toml")).unwrap();
    let config = config[..config.find("\n[mqtt]\n").unwrap()]
        .replace(
            "state_dir = \"../target/demo/state\"",
            "state_dir = \"state\"",
        )
        .replace("fps = 10.0", "fps = 5.0");
    let at = config.find("name = \"fixture-b\"").unwrap();
    let config = format!(
        "{}{}\n",
        &config[..at],
        config[at..].replacen("threshold_mm = 1.5", "threshold_mm = 0.5", 1)
    );
    let path = dir.join("run.toml");
    std::fs::write(&path, config).unwrap();

    let out = crate::support::cellwatch(&["check-config", path.to_str().unwrap(), "--watch", "16"]);
    let text = String::from_utf8_lossy(&out.stdout);
    eprintln!("{text}");
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let line = |name: &str| {
        text.lines()
            .find(|l| l.contains(&format!("{name}: ")) && l.contains("tells a move"))
            .unwrap_or_else(|| panic!("no watch line for {name}:\n{text}"))
            .to_string()
    };
    let fixture_a = line("fixture-a");
    assert!(fixture_a.starts_with("  fixture-a: ok:"), "{fixture_a}");
    let fixture_b = line("fixture-b");
    assert!(
        fixture_b.starts_with("warning: fixture-b:")
            && fixture_b.contains("threshold_mm = 0.5 is below")
            && fixture_b.contains("noise will raise false alarms"),
        "{fixture_b}"
    );
    // The figure itself: between the one-view scatter's order and the thresholds.
    let told_mm: f64 = fixture_a
        .split("tells a move of ")
        .nth(1)
        .and_then(|s| s.split(' ').next())
        .and_then(|s| s.parse().ok())
        .unwrap();
    assert!((0.1..1.0).contains(&told_mm), "{fixture_a}");
    assert!(
        text.trim_end().ends_with("ok: the run config is valid"),
        "{text}"
    );
    assert!(
        !dir.join("state").exists(),
        "the configured state_dir was written"
    );

    // `aim` on the same frames says the same of each component, as it goes.
    let out =
        crate::support::cellwatch(&["aim", "--config", path.to_str().unwrap(), "--frames", "81"]);
    let log = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{log}");
    let aim_a = log
        .lines()
        .rev()
        .find(|l| l.starts_with("  component fixture-a: "))
        .unwrap_or_else(|| panic!("no component line in:\n{log}"));
    eprintln!("aim: {aim_a}");
    let aim_mm: f64 = aim_a
        .split("tells a move of ")
        .nth(1)
        .and_then(|s| s.split(' ').next())
        .and_then(|s| s.parse().ok())
        .unwrap_or_else(|| panic!("{aim_a}"));
    assert!(
        (aim_mm - told_mm).abs() <= 0.1 * told_mm,
        "aim tells {aim_mm} mm, check-config --watch {told_mm} mm"
    );
    assert!(
        !dir.join("state").exists(),
        "aim wrote the configured state_dir"
    );

    // A measure config (no device_id) has no components to watch.
    let measure = dir.join("measure.toml");
    std::fs::write(&measure, "rigs = \"rigs.toml\"\n").unwrap();
    let out =
        crate::support::cellwatch(&["check-config", measure.to_str().unwrap(), "--watch", "5"]);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(2), "{stderr}");
    assert!(stderr.contains("--watch needs a run config"), "{stderr}");
}
