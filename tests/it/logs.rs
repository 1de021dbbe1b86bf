//! The log of `cellwatch run` on stderr (tracing): plain lines without colours, each with its
//! UTC time and level; faults at WARN; under journald (`JOURNAL_STREAM` naming stderr) no time
//! but the syslog priority prefix journald reads; `--log-level` filters. A box whose camera
//! cannot be opened (a V4L2 device that is not there) logs a camera fault, which is what these
//! tests watch for.

use std::path::Path;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use crate::support::scratch_dir;

/// A config whose camera is a V4L2 device that does not exist.
fn write_faulty_cell(dir: &Path) {
    let demo = Path::new(env!("CARGO_MANIFEST_DIR")).join("demo");
    std::fs::copy(demo.join("rigs.toml"), dir.join("rigs.toml")).unwrap();
    cellwatch::store::camera_file::write(
        &dir.join("camera.yaml"),
        &cellwatch::sim::virtual_cell::default_camera_model(640, 480),
    )
    .unwrap();
    std::fs::write(
        dir.join("run.toml"),
        "device_id = \"log-cell\"\nstate_dir = \"state\"\nrigs = \"rigs.toml\"\n\
         [camera]\nsource = \"v4l2:/dev/video99\"\nintrinsics = \"camera.yaml\"\nfps = 10.0\n\
         [world]\nboard = \"world\"\n\
         [[component]]\nname = \"fixture-a\"\nboard = \"fixture-a\"\n",
    )
    .unwrap();
}

/// Runs the box until its log holds a camera fault, stops it (SIGTERM), returns the log.
fn log_of_run(dir: &Path, name: &str, extra: &[&str], journal: bool) -> String {
    log_of_run_stopped_by(dir, name, extra, journal, "-TERM")
}

/// [`log_of_run`], stopped by `signal` (a `kill` option); the stop must be clean (exit 0).
fn log_of_run_stopped_by(
    dir: &Path,
    name: &str,
    extra: &[&str],
    journal: bool,
    signal: &str,
) -> String {
    let path = dir.join(name);
    let file = std::fs::File::create(&path).unwrap();
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_cellwatch"));
    cmd.args(["run", "--config"])
        .arg(dir.join("run.toml"))
        .args(extra)
        .env_remove("RUST_LOG")
        .env_remove("JOURNAL_STREAM")
        .stdout(Stdio::null());
    if journal {
        use std::os::unix::fs::MetadataExt;
        let m = file.metadata().unwrap();
        cmd.env("JOURNAL_STREAM", format!("{}:{}", m.dev(), m.ino()));
    }
    let mut child = crate::support::Process::new(cmd.stderr(file).spawn().unwrap());
    let deadline = Instant::now() + Duration::from_secs(20);
    let read = || std::fs::read_to_string(&path).unwrap_or_default();
    while !read().contains("camera fault") {
        if Instant::now() > deadline || child.try_wait().unwrap().is_some() {
            let _ = child.kill();
            panic!("no camera fault logged within 20 s:\n{}", read());
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    Command::new("kill")
        .args([signal, &child.id().to_string()])
        .status()
        .unwrap();
    let status = child.wait().unwrap();
    assert_eq!(status.code(), Some(0), "{}", read());
    read()
}

fn is_utc_time(word: &str) -> bool {
    // 2026-12-13T17:41:23.505143Z
    let b = word.as_bytes();
    word.len() >= 20
        && word.ends_with('Z')
        && b[4] == b'-'
        && b[10] == b'T'
        && b[..4].iter().all(u8::is_ascii_digit)
}

#[test]
fn run_logs_timed_plain_lines_with_faults_as_warnings() {
    let dir = scratch_dir("logs_plain");
    write_faulty_cell(&dir);
    let log = log_of_run(&dir, "plain.log", &[], false);
    assert!(!log.contains('\x1b'), "colours in the log:\n{log}");
    let first = log.lines().next().unwrap();
    let words: Vec<&str> = first.split_whitespace().collect();
    assert!(is_utc_time(words[0]), "{first}");
    assert_eq!(words[1], "INFO", "{first}");
    assert!(
        first.ends_with("INFO cellwatch 0.1.0 watching 1 component(s) as log-cell"),
        "{first}"
    );
    let fault = log.lines().find(|l| l.contains("camera fault")).unwrap();
    assert!(
        is_utc_time(fault.split_whitespace().next().unwrap()),
        "{fault}"
    );
    assert!(fault.contains(" WARN camera fault: "), "{fault}");
    assert!(log.contains("INFO stopped: stopped by a signal"), "{log}");
}

#[test]
fn under_journald_lines_carry_the_priority_and_no_time() {
    let dir = scratch_dir("logs_journal");
    write_faulty_cell(&dir);
    let log = log_of_run(&dir, "journal.log", &[], true);
    let first = log.lines().next().unwrap();
    assert_eq!(
        first,
        "<6>INFO cellwatch 0.1.0 watching 1 component(s) as log-cell"
    );
    let fault = log.lines().find(|l| l.contains("camera fault")).unwrap();
    assert!(fault.starts_with("<4>WARN camera fault: "), "{fault}");
}

#[test]
fn log_level_warn_keeps_the_faults_only() {
    let dir = scratch_dir("logs_warn");
    write_faulty_cell(&dir);
    let log = log_of_run(&dir, "warn.log", &["--log-level", "warn"], false);
    assert!(!log.contains("INFO"), "{log}");
    assert!(log.contains(" WARN camera fault: "), "{log}");
    // RUST_LOG is the fallback; an invalid one is named with the fix, and info is used.
    let out = Command::new(env!("CARGO_BIN_EXE_cellwatch"))
        .args(["run", "--config"])
        .arg(dir.join("no-such-config.toml"))
        .env("RUST_LOG", "cellwatch=loud")
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("RUST_LOG") && err.contains("--log-level"),
        "{err}"
    );
}

/// A hang-up (the terminal `cellwatch run` was started from closed, `systemctl kill -s HUP`)
/// is a clean stop like SIGTERM: offline published, exit 0, said in the log.
#[test]
fn sighup_is_a_clean_stop() {
    let dir = scratch_dir("logs_hup");
    write_faulty_cell(&dir);
    let log = log_of_run_stopped_by(&dir, "hup.log", &[], false, "-HUP");
    assert!(log.contains("stopped: stopped by a signal"), "{log}");
}
