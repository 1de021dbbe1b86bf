//! The command line as a hostile user meets it, through the built binary: output written only
//! where it may be (never over a FIFO, a link or a device), no temporary file left behind, a
//! stdout that cannot be written (exit 3) or was closed (quiet, exit 0), no user file
//! overwritten by `simulate`, a calibration result that survives a failed `--report`, reports
//! written whole by concurrent runs, flags that must be sensible numbers, nothing on stderr but
//! cellwatch's own messages, and the JSON objects' key order.

use std::os::unix::fs::FileTypeExt;
use std::path::{Path, PathBuf};
use std::process::{Command, Output, Stdio};

use cellwatch::vision::dictionary::DictionaryKind;
use cellwatch::vision::rig::rigs_to_toml;
use cellwatch::vision::Rig;

use crate::support::{cellwatch, scratch_dir};

fn bin() -> Command {
    Command::new(env!("CARGO_BIN_EXE_cellwatch"))
}

fn stderr(out: &Output) -> String {
    String::from_utf8_lossy(&out.stderr).into_owned()
}

fn stdout(out: &Output) -> String {
    String::from_utf8_lossy(&out.stdout).into_owned()
}

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

/// Names of the temporary files and directories left in `dir`.
fn leftovers(dir: &Path) -> Vec<String> {
    std::fs::read_dir(dir)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .filter(|n| n.ends_with(".tmp"))
        .collect()
}

/// A rigs file with one planar 2x2 rig, `world`.
fn rigs_file(dir: &Path) -> PathBuf {
    let dict = DictionaryKind::from_name("DICT_6X6_250").unwrap();
    let world = Rig::planar_grid("world", dict, 2, 2, 70.0, 20.0, 0).unwrap();
    let path = dir.join("rigs.toml");
    std::fs::write(&path, rigs_to_toml(&[world])).unwrap();
    path
}

fn rig_print(rigs: &Path, out: &Path) -> Output {
    cellwatch(&["rig", "print", "--rigs", s(rigs), "--out", s(out)])
}

/// A measurement log of a synthetic cell (40 poses, orientations included).
fn measurement_log(dir: &Path) -> PathBuf {
    let log = dir.join("log.csv");
    let out = cellwatch(&[
        "simulate-log",
        "--out",
        s(&log),
        "--poses",
        "40",
        "--seed",
        "3",
    ]);
    assert!(out.status.success(), "{}", stderr(&out));
    log
}

/// A small simulated session (8 poses, 640x360).
fn session(name: &str) -> PathBuf {
    let dir = scratch_dir(name).join("session");
    let out = cellwatch(&[
        "simulate",
        "--out",
        s(&dir),
        "--poses",
        "8",
        "--frames",
        "1",
        "--width",
        "640",
        "--height",
        "360",
        "--seed",
        "2",
    ]);
    assert!(out.status.success(), "{}", stderr(&out));
    dir
}

#[test]
fn rig_print_out_refuses_a_fifo_a_symlink_and_a_device_node() {
    let dir = scratch_dir("cli_rig_print_targets");
    let rigs = rigs_file(&dir);

    let fifo = dir.join("fifo.svg");
    assert!(Command::new("mkfifo")
        .arg(&fifo)
        .status()
        .unwrap()
        .success());
    let out = rig_print(&rigs, &fifo);
    assert_eq!(out.status.code(), Some(3), "{}", stderr(&out));
    assert!(
        stderr(&out).contains("FIFO") && stderr(&out).contains("fifo.svg"),
        "{}",
        stderr(&out)
    );
    assert!(std::fs::symlink_metadata(&fifo)
        .unwrap()
        .file_type()
        .is_fifo());

    let real = dir.join("real.svg");
    std::fs::write(&real, "the user's file").unwrap();
    let link = dir.join("link.svg");
    std::os::unix::fs::symlink(&real, &link).unwrap();
    let out = rig_print(&rigs, &link);
    assert_eq!(out.status.code(), Some(3), "{}", stderr(&out));
    assert!(stderr(&out).contains("symbolic link"), "{}", stderr(&out));
    assert!(std::fs::symlink_metadata(&link)
        .unwrap()
        .file_type()
        .is_symlink());
    assert_eq!(std::fs::read_to_string(&real).unwrap(), "the user's file");

    // As root a rename over /dev/null would turn the device into a regular file.
    let out = rig_print(&rigs, Path::new("/dev/null"));
    assert_eq!(out.status.code(), Some(3), "{}", stderr(&out));
    assert!(stderr(&out).contains("device node"), "{}", stderr(&out));
    assert!(std::fs::symlink_metadata("/dev/null")
        .unwrap()
        .file_type()
        .is_char_device());

    assert!(leftovers(&dir).is_empty(), "{:?}", leftovers(&dir));
    // A regular file (or none) is written.
    let ok = dir.join("ok.svg");
    let out = rig_print(&rigs, &ok);
    assert!(out.status.success(), "{}", stderr(&out));
    assert!(std::fs::read_to_string(&ok).unwrap().contains("<svg"));
}

#[test]
fn a_failed_output_write_leaves_no_temporary_file_and_exits_3() {
    let dir = scratch_dir("cli_failed_write");
    let rigs = rigs_file(&dir);

    // The parent of the target is a file: nothing can be created there.
    let file = dir.join("file");
    std::fs::write(&file, "x").unwrap();
    let out = rig_print(&rigs, &file.join("world.svg"));
    assert_eq!(out.status.code(), Some(3), "{}", stderr(&out));
    assert!(stderr(&out).contains("file/world.svg"), "{}", stderr(&out));

    // A full disk, as far as this process can tell: no file may grow beyond 0 bytes, so the
    // temporary file is created and its write fails (EFBIG; SIGXFSZ ignored).
    let target = dir.join("world.svg");
    let out = Command::new("sh")
        .arg("-c")
        .arg("trap '' XFSZ; ulimit -f 0; exec \"$0\" \"$@\"")
        .arg(env!("CARGO_BIN_EXE_cellwatch"))
        .args(["rig", "print", "--rigs", s(&rigs), "--out", s(&target)])
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(3), "{}", stderr(&out));
    assert!(stderr(&out).contains("world.svg"), "{}", stderr(&out));
    assert!(!target.exists());
    assert!(leftovers(&dir).is_empty(), "{:?}", leftovers(&dir));
}

#[test]
fn a_stdout_that_cannot_be_written_is_exit_3_naming_stdout() {
    let dir = scratch_dir("cli_stdout_full");
    let log = measurement_log(&dir);
    let full = std::fs::OpenOptions::new()
        .write(true)
        .open("/dev/full")
        .unwrap();
    let out = bin()
        .args(["identify", "--robot", "ur3", "--log", s(&log)])
        .stdout(Stdio::from(full))
        .stderr(Stdio::piped())
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(3), "{}", stderr(&out));
    assert!(stderr(&out).contains("stdout"), "{}", stderr(&out));
    assert!(!stderr(&out).contains("panicked"), "{}", stderr(&out));
    // --version and --help are output too.
    for flag in ["--version", "--help"] {
        let full = std::fs::OpenOptions::new()
            .write(true)
            .open("/dev/full")
            .unwrap();
        let out = bin().arg(flag).stdout(Stdio::from(full)).output().unwrap();
        assert_eq!(out.status.code(), Some(3), "{flag}: {}", stderr(&out));
        assert!(stderr(&out).contains("stdout"), "{}", stderr(&out));
    }
}

#[test]
fn a_closed_stdout_pipe_ends_quietly_with_exit_0() {
    let dir = scratch_dir("cli_stdout_closed");
    let log = measurement_log(&dir);
    // The reader is gone before the first byte is written (`cellwatch ... | true`).
    let (reader, writer) = std::io::pipe().unwrap();
    drop(reader);
    let out = bin()
        .args(["identify", "--robot", "ur3", "--log", s(&log), "--json"])
        .stdout(Stdio::from(writer))
        .stderr(Stdio::piped())
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(0), "{}", stderr(&out));
    assert_eq!(stderr(&out), "");
}

#[test]
fn identify_prints_a_result_that_did_not_converge_then_exits_1() {
    let dir = scratch_dir("cli_not_converged");
    let log = measurement_log(&dir);
    // All-zero start values leave the paper model's normal equations singular.
    let out = cellwatch(&[
        "identify",
        "--robot",
        "ur3",
        "--log",
        s(&log),
        "--model",
        "paper",
        "--json",
        "--initial",
        "0,0,0,0,0,0,0,0,0,0,0,0,0,0,0",
    ]);
    assert_eq!(out.status.code(), Some(1), "{}", stderr(&out));
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).expect("the result on stdout");
    assert_eq!(v["converged"], false);
    assert!(
        stderr(&out).contains("did not converge"),
        "{}",
        stderr(&out)
    );
}

#[test]
fn simulate_refuses_a_non_empty_directory_unless_forced() {
    let dir = scratch_dir("cli_simulate_force");
    std::fs::write(dir.join("poses.csv"), "the user's poses").unwrap();
    let args = |force: bool| {
        let mut a = vec![
            "simulate",
            "--out",
            s(&dir),
            "--poses",
            "2",
            "--frames",
            "1",
            "--width",
            "640",
            "--height",
            "360",
        ];
        if force {
            a.push("--force");
        }
        a.iter().map(|x| x.to_string()).collect::<Vec<_>>()
    };
    let run = |force| {
        let a = args(force);
        cellwatch(&a.iter().map(String::as_str).collect::<Vec<_>>())
    };
    let out = run(false);
    assert_eq!(out.status.code(), Some(2), "{}", stderr(&out));
    assert!(
        stderr(&out).contains("--force") && stderr(&out).contains("not empty"),
        "{}",
        stderr(&out)
    );
    assert_eq!(
        std::fs::read_to_string(dir.join("poses.csv")).unwrap(),
        "the user's poses"
    );
    assert!(!dir.join("session.toml").exists() && !dir.join("images").exists());

    let out = run(true);
    assert!(out.status.success(), "{}", stderr(&out));
    assert!(dir.join("session.toml").exists());
    // A simulated session may be simulated over with --force, a recorded one never.
    let out = run(true);
    assert!(out.status.success(), "{}", stderr(&out));
    std::fs::remove_file(dir.join("truth.json")).unwrap();
    let out = run(true);
    assert_eq!(out.status.code(), Some(2), "{}", stderr(&out));
    assert!(
        stderr(&out).contains("recorded session"),
        "{}",
        stderr(&out)
    );
    // An empty or absent directory needs no --force.
    let fresh = dir.join("fresh");
    let out = cellwatch(&[
        "simulate",
        "--out",
        s(&fresh),
        "--poses",
        "2",
        "--frames",
        "1",
        "--width",
        "640",
        "--height",
        "360",
    ]);
    assert!(out.status.success(), "{}", stderr(&out));
}

#[test]
fn a_report_that_cannot_be_written_keeps_the_result_on_stdout_and_exits_3() {
    let sess = session("cli_report_fails");
    let blocker = sess.parent().unwrap().join("file");
    std::fs::write(&blocker, "x").unwrap();
    let out = cellwatch(&[
        "calibrate",
        s(&sess),
        "--json",
        "--report",
        s(&blocker.join("report")),
    ]);
    assert_eq!(out.status.code(), Some(3), "{}", stderr(&out));
    assert!(stderr(&out).contains("file/report"), "{}", stderr(&out));
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).expect("the result on stdout");
    assert_eq!(v["model"], "bundle");

    // A directory that holds the user's own files is never replaced by a report.
    let mine = sess.parent().unwrap().join("mine");
    std::fs::create_dir(&mine).unwrap();
    std::fs::write(mine.join("notes.txt"), "keep me").unwrap();
    let out = cellwatch(&["calibrate", s(&sess), "--report", s(&mine)]);
    assert_eq!(out.status.code(), Some(3), "{}", stderr(&out));
    assert!(
        stdout(&out).contains("reprojection rms"),
        "{}",
        stdout(&out)
    );
    assert!(!stdout(&out).contains("report:"), "{}", stdout(&out));
    assert_eq!(
        std::fs::read_to_string(mine.join("notes.txt")).unwrap(),
        "keep me"
    );
    assert!(!mine.join("index.html").exists());
    assert!(leftovers(sess.parent().unwrap()).is_empty());
}

#[test]
fn concurrent_calibrate_reports_into_one_directory_all_succeed_whole() {
    let sess = session("cli_report_concurrent");
    let parent = sess.parent().unwrap().to_path_buf();
    let report = parent.join("report");
    // One earlier report is there already.
    let out = cellwatch(&["calibrate", s(&sess), "--report", s(&report)]);
    assert!(out.status.success(), "{}", stderr(&out));
    // Twice twelve at once (the issue saw 3 of 6 fail): each replaces the report whole.
    for _ in 0..2 {
        let children: Vec<_> = (0..12)
            .map(|_| {
                bin()
                    .args(["calibrate", s(&sess), "--report", s(&report)])
                    .stdout(Stdio::piped())
                    .stderr(Stdio::piped())
                    .spawn()
                    .unwrap()
            })
            .collect();
        for child in children {
            let out = child.wait_with_output().unwrap();
            assert!(out.status.success(), "{}", stderr(&out));
            assert!(stdout(&out).contains("report:"));
        }
    }
    let html = std::fs::read_to_string(report.join("index.html")).unwrap();
    assert!(html.trim_end().ends_with("</html>"));
    let sources: Vec<&str> = html
        .split("src=\"")
        .skip(1)
        .map(|x| &x[..x.find('"').unwrap()])
        .collect();
    assert!(sources.len() >= 6, "{sources:?}");
    let mut names: Vec<String> = std::fs::read_dir(&report)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    names.sort();
    for src in &sources {
        assert!(
            std::fs::metadata(report.join(src)).unwrap().len() > 0,
            "{src}"
        );
    }
    assert_eq!(names.len(), sources.len() + 1, "{names:?}");
    assert!(leftovers(&parent).is_empty(), "{:?}", leftovers(&parent));
}

#[test]
fn rig_print_rejects_a_margin_that_is_not_a_sensible_length() {
    let dir = scratch_dir("cli_rig_margin");
    let rigs = rigs_file(&dir);
    for margin in ["NaN", "-1", "1e308", "inf"] {
        let flag = format!("--margin-mm={margin}");
        let out = cellwatch(&["rig", "print", "--rigs", s(&rigs), &flag]);
        assert_eq!(out.status.code(), Some(2), "{margin}: {}", stderr(&out));
        assert!(
            stderr(&out).contains("--margin-mm"),
            "{margin}: {}",
            stderr(&out)
        );
        assert!(out.stdout.is_empty(), "{margin}");
    }
    let out = cellwatch(&["rig", "print", "--rigs", s(&rigs), "--margin-mm=0"]);
    assert!(out.status.success(), "{}", stderr(&out));
    assert!(stdout(&out).contains(r#"width="160.000mm""#));
}

#[test]
fn a_corrupt_png_leaves_only_cellwatchs_message_on_stderr() {
    let dir = scratch_dir("cli_corrupt_png");
    let rigs = rigs_file(&dir);
    let camera = cellwatch::vision::CameraModel::new(
        640,
        360,
        600.0,
        600.0,
        320.0,
        180.0,
        cellwatch::vision::Distortion::from_slice(&[0.0; 5]).unwrap(),
    )
    .unwrap();
    cellwatch::store::camera_file::write(&dir.join("camera.yaml"), &camera).unwrap();
    // A real PNG, then its compressed data scrambled (the header and chunks stay intact) and
    // another one cut short: the decoders of C libraries print their own warnings for these.
    let image = cellwatch::vision::GreyImage::new(
        640,
        360,
        (0..640 * 360).map(|i| (i * 7 % 251) as u8).collect(),
    )
    .unwrap();
    let good = dir.join("good.png");
    cellwatch::store::image_file::save_grey_png(&good, &image).unwrap();
    let bytes = std::fs::read(&good).unwrap();
    let mut scrambled = bytes.clone();
    for b in scrambled[60..bytes.len() - 20].iter_mut() {
        *b ^= 0x5A;
    }
    std::fs::write(dir.join("scrambled.png"), &scrambled).unwrap();
    std::fs::write(dir.join("cut.png"), &bytes[..bytes.len() / 2]).unwrap();
    let out = cellwatch(&[
        "detect",
        s(&dir.join("scrambled.png")),
        s(&dir.join("cut.png")),
        "--camera",
        s(&dir.join("camera.yaml")),
        "--rigs",
        s(&rigs),
    ]);
    assert_eq!(out.status.code(), Some(2), "{}", stderr(&out));
    let err = stderr(&out);
    assert!(!err.is_empty());
    for line in err.lines() {
        assert!(
            line.starts_with("cellwatch: "),
            "a message not from cellwatch: {line:?}"
        );
    }
    // Both images are reported on stdout before the failure.
    assert!(
        stdout(&out).contains("scrambled.png: error") && stdout(&out).contains("cut.png: error"),
        "{}",
        stdout(&out)
    );
}

fn keys(v: &serde_json::Value) -> Vec<&str> {
    v.as_object().unwrap().keys().map(String::as_str).collect()
}

#[test]
fn json_objects_keep_their_key_order() {
    let dir = scratch_dir("cli_json_order");
    let log = measurement_log(&dir);
    let solution = [
        "model",
        "converged",
        "usable",
        "iterations",
        "measurements",
        "poses",
        "rms_mm",
        "base",
        "tool",
        "parameters",
        "std",
        "condition_number",
        "termination",
        "correlation",
        "findings",
    ];
    let run = |extra: &[&str]| -> serde_json::Value {
        let mut a = vec!["identify", "--robot", "ur3", "--log", s(&log), "--json"];
        a.extend_from_slice(extra);
        let out = cellwatch(&a);
        assert!(out.status.success(), "{}", stderr(&out));
        serde_json::from_slice(&out.stdout).unwrap()
    };
    let v = run(&["--fit-scale"]);
    let mut want = solution.to_vec();
    want.extend([
        "rms_deg",
        "orientation_weight_mm_per_rad",
        "scale_error_pct",
        "held_out",
    ]);
    assert_eq!(keys(&v), want);
    assert_eq!(keys(&v["base"]), ["translation_mm", "rotation"]);
    assert_eq!(
        keys(&v["tool"]),
        ["translation_mm", "rotation", "rotation_estimated"]
    );
    assert_eq!(
        keys(&v["std"]),
        [
            "base_translation_mm",
            "tool_translation_mm",
            "base_rotation_deg",
            "tool_rotation_deg",
            "parameters"
        ]
    );
    assert_eq!(
        keys(&v["termination"]),
        ["reason", "value", "threshold", "description"]
    );
    assert_eq!(keys(&v["correlation"]), ["names", "matrix"]);
    let names: Vec<&str> = v["parameters"]
        .as_object()
        .unwrap()
        .keys()
        .map(String::as_str)
        .collect();
    assert_eq!(names[..3], ["x0", "y0", "z0"]);

    let v = run(&["--model", "paper"]);
    assert_eq!(keys(&v), [&solution[..], &["held_out"]].concat());
    assert_eq!(
        keys(&v["std"]),
        ["base_translation_mm", "tool_translation_mm", "parameters"]
    );
    assert_eq!(v["parameters"].as_object().unwrap().len(), 15);

    // simulate-log's truth.
    let truth = dir.join("truth.json");
    let out = cellwatch(&[
        "simulate-log",
        "--out",
        s(&dir.join("l2.csv")),
        "--truth",
        s(&truth),
        "--poses",
        "5",
    ]);
    assert!(out.status.success(), "{}", stderr(&out));
    let t: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&truth).unwrap()).unwrap();
    assert_eq!(
        keys(&t),
        ["robot", "base", "tool", "noise_mm", "noise_deg", "seed"]
    );
    assert_eq!(
        keys(&t["base"]),
        ["translation_mm", "rotation", "rotation_vector_deg"]
    );

    // calibrate: identify's object, then its own fields.
    let sess = session("cli_json_order_session");
    let out = cellwatch(&["calibrate", s(&sess), "--json"]);
    assert!(out.status.success(), "{}", stderr(&out));
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let mut want = solution.to_vec();
    want.extend([
        "rms_deg",
        "reprojection_rms_px",
        "corners",
        "images",
        "rejected",
        "cameras",
        "suggested_poses",
        "pose_advice",
        "initial",
        "held_out",
    ]);
    assert_eq!(keys(&v), want);
    assert_eq!(
        keys(&v["cameras"][0]),
        [
            "name",
            "camera_from_b",
            "std_translation_mm",
            "std_rotation_deg",
            "images"
        ]
    );
    assert_eq!(
        keys(&v["cameras"][0]["camera_from_b"]),
        ["translation_mm", "rotation"]
    );
    assert_eq!(keys(&v["initial"]), ["model", "base", "tool"]);
}

/// `rig new` designs rigs into a rigs file, keeping what it holds: ids run on from the ones
/// used, a grid prints, a name or an id already used is refused (exit 2) and the file is left
/// as it was; the file reads back as the rigs it says.
#[test]
fn rig_new_appends_rigs_and_refuses_a_name_or_an_id_in_use() {
    let dir = scratch_dir("cli_rig_new");
    let rigs = dir.join("rigs.toml");
    std::fs::write(&rigs, "# the cell's rigs\n").unwrap();
    let new = |args: &[&str]| {
        bin()
            .args(["rig", "new", "--rigs", s(&rigs)])
            .args(args)
            .output()
            .unwrap()
    };
    let out = new(&[
        "--name",
        "world",
        "grid",
        "--cols",
        "3",
        "--rows",
        "2",
        "--marker-mm",
        "60",
        "--gap-mm",
        "15",
    ]);
    assert!(out.status.success(), "{}", stderr(&out));
    assert!(
        stdout(&out).contains("ids 0..5 of DICT_6X6_250, 210 x 135 mm"),
        "{}",
        stdout(&out)
    );
    let out = new(&[
        "--name",
        "tool",
        "three-face",
        "--edge-mm",
        "50",
        "--marker-mm",
        "40",
    ]);
    assert!(out.status.success(), "{}", stderr(&out));
    assert!(stdout(&out).contains("ids 6..8"), "{}", stdout(&out));
    let kept = std::fs::read_to_string(&rigs).unwrap();
    assert!(kept.starts_with("# the cell's rigs\n"), "{kept}");
    let read = cellwatch::store::rig_file::read(&rigs).unwrap();
    let names: Vec<&str> = read.iter().map(|r| r.name.as_str()).collect();
    assert_eq!(names, ["world", "tool"]);
    assert_eq!(read[0].markers.len(), 6);
    assert!(read[0].is_planar() && !read[1].is_planar());
    // The tool rig's three faces are the first three of the cube of the same size.
    let cube = Rig::cube(
        "c",
        DictionaryKind::from_name("DICT_6X6_250").unwrap(),
        50.0,
        40.0,
        6,
    )
    .unwrap();
    for (m, c) in read[1].markers.iter().zip(&cube.markers) {
        assert_eq!(m.id, c.id);
        for (p, q) in m.corners_mm.iter().zip(&c.corners_mm) {
            assert!((p - q).norm() < 1e-6);
        }
    }
    let svg = dir.join("world.svg");
    assert!(rig_print_board(&rigs, "world", &svg).status.success());
    for (args, says) in [
        (
            vec![
                "--name",
                "x",
                "--first-id",
                "2",
                "grid",
                "--cols",
                "1",
                "--rows",
                "1",
                "--marker-mm",
                "40",
            ],
            "marker id 2 of DICT_6X6_250 is also used by rig 'world'",
        ),
        (
            vec![
                "--name",
                "tool",
                "grid",
                "--cols",
                "1",
                "--rows",
                "1",
                "--marker-mm",
                "40",
            ],
            "two rigs have this name",
        ),
        (
            vec![
                "--name",
                "a b",
                "grid",
                "--cols",
                "1",
                "--rows",
                "1",
                "--marker-mm",
                "40",
            ],
            "--name 'a b'",
        ),
        (
            vec![
                "--name",
                "y",
                "grid",
                "--cols",
                "0",
                "--rows",
                "1",
                "--marker-mm",
                "40",
            ],
            "--cols 0",
        ),
        (
            vec![
                "--name",
                "y",
                "three-face",
                "--edge-mm",
                "30",
                "--marker-mm",
                "40",
            ],
            "--marker-mm",
        ),
        (
            vec![
                "--name",
                "y",
                "--first-id",
                "249",
                "grid",
                "--cols",
                "2",
                "--rows",
                "1",
                "--marker-mm",
                "40",
            ],
            "is not in DICT_6X6_250",
        ),
    ] {
        let out = new(&args);
        assert_eq!(out.status.code(), Some(2), "{args:?}: {}", stderr(&out));
        assert!(stderr(&out).contains(says), "{args:?}: {}", stderr(&out));
        assert_eq!(
            std::fs::read_to_string(&rigs).unwrap(),
            kept,
            "{args:?} changed the file"
        );
    }
}

fn rig_print_board(rigs: &Path, board: &str, out: &Path) -> Output {
    bin()
        .args([
            "rig",
            "print",
            "--rigs",
            s(rigs),
            "--board",
            board,
            "--out",
            s(out),
        ])
        .output()
        .unwrap()
}
