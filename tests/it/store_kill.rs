//! The versioned store under SIGKILL: a child process (this test binary, re-run with the
//! ignored writer test below) stores versions of a document in a tight loop and is killed at
//! a random instant, 200 times (`CELLWATCH_STORE_KILLS=1000` for more). After every kill the store, read back through its own API,
//! holds the last version the child reported as stored (the old one) or the one after it
//! (the new one, in flight at the kill), whole; never a torn, empty or missing version, and the
//! history stays readable.

use std::io::{BufRead, BufReader, Read};
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use cellwatch::store::versioned::VersionedStore;
use rand::{Rng, SeedableRng};
use serde::{Deserialize, Serialize};

use crate::support::scratch_dir;

/// Names the store directory for the writer child; without it the writer test does nothing.
const DIR_VAR: &str = "CELLWATCH_TEST_STORE_KILL_DIR";
/// The writer's full test name (for `--exact`).
const WRITER: &str = "store_kill::writer_stores_versions_until_killed";
const NAME: &str = "layout";
const KEEP: usize = 6;

/// A document that tells its version and checks itself: its payload's length and pattern
/// are derived from the number, so a torn or mixed-up file does not pass.
#[derive(Debug, Serialize, Deserialize)]
struct Doc {
    version: u64,
    payload: String,
}

fn payload_len(version: u64) -> usize {
    // 2 KB to ~130 KB: several pages, so a write is not one atomic page.
    2048 + (version.wrapping_mul(7919) % 128_000) as usize
}

fn doc(version: u64) -> Doc {
    let payload = (0..payload_len(version))
        .map(|i| (b'a' + ((version as usize + i) % 26) as u8) as char)
        .collect();
    Doc { version, payload }
}

/// Why `d`, read as version `version`, is not what was written as that version.
fn check(version: u64, d: &Doc) -> Result<(), String> {
    if d.version != version {
        return Err(format!(
            "file of version {version} holds version {}",
            d.version
        ));
    }
    if d.payload != doc(version).payload {
        return Err(format!(
            "version {version}: payload of {} bytes is not the one written ({} bytes)",
            d.payload.len(),
            payload_len(version)
        ));
    }
    Ok(())
}

/// The child: stores the next version, again and again, printing each stored number.
/// Returns at once when run without the directory variable (as in a normal test run).
#[test]
#[ignore = "the writer child of store_kill; run by the kill test"]
fn writer_stores_versions_until_killed() {
    let Some(dir) = std::env::var_os(DIR_VAR) else {
        return;
    };
    let store = VersionedStore::new(Path::new(&dir), NAME, KEEP);
    let deadline = Instant::now() + Duration::from_secs(20);
    println!("writing");
    // Bounded, in case the parent is gone: a killed parent leaves no writer behind for long.
    while Instant::now() < deadline {
        let next = store.versions().unwrap().last().map_or(1, |v| v + 1);
        let stored = store.store(&doc(next)).unwrap();
        assert_eq!(stored, next);
        println!("stored {stored}");
    }
}

/// The temporary files in `dir` (those of process `pid` only, when given): a kill inside a
/// write leaves its temporary file behind.
fn temp_files(dir: &Path, pid: Option<u32>) -> usize {
    let mark = pid.map(|p| format!(".{p}."));
    std::fs::read_dir(dir)
        .map(|rd| {
            rd.filter_map(|e| e.ok())
                .map(|e| e.file_name().to_string_lossy().into_owned())
                .filter(|n| n.ends_with(".tmp") && mark.as_ref().is_none_or(|m| n.contains(m)))
                .count()
        })
        .unwrap_or(0)
}

/// One child run killed after `delay`; returns the last version it reported stored (0: none)
/// and the child's process id.
fn write_and_kill(exe: &Path, dir: &PathBuf, delay: Duration) -> (u64, u32) {
    write_and_kill_with(WRITER, exe, dir, delay)
}

/// [`write_and_kill`] with the writer test `writer`.
fn write_and_kill_with(writer: &str, exe: &Path, dir: &PathBuf, delay: Duration) -> (u64, u32) {
    let mut child = Command::new(exe)
        .args([
            "--exact",
            writer,
            "--ignored",
            "--nocapture",
            "--test-threads=1",
        ])
        .env(DIR_VAR, dir)
        .stdout(Stdio::piped())
        .stderr(Stdio::null())
        .spawn()
        .expect("start the writer child");
    let pid = child.id();
    let mut out = BufReader::new(child.stdout.take().unwrap());
    let mut seen = String::new();
    // Wait for the child to say it is writing, then kill it 0-30 ms later.
    loop {
        let mut line = String::new();
        if out.read_line(&mut line).unwrap() == 0 {
            panic!("the writer ended before writing: {seen}");
        }
        seen.push_str(&line);
        // The harness prints "test NAME ... " on the same line first.
        if line.trim_end().ends_with(" writing") {
            break;
        }
    }
    std::thread::sleep(delay);
    child.kill().unwrap();
    child.wait().unwrap();
    out.read_to_string(&mut seen).unwrap();
    // Only whole lines count (a line cut by the kill is no report).
    let last = seen
        .split_inclusive('\n')
        .filter(|l| l.ends_with('\n'))
        .filter_map(|l| l.strip_prefix("stored "))
        .filter_map(|n| n.trim().parse::<u64>().ok())
        .next_back()
        .unwrap_or(0);
    (last, pid)
}

/// Kills per run: 200 in the suite; `CELLWATCH_STORE_KILLS` for a longer run.
fn kills() -> u64 {
    std::env::var("CELLWATCH_STORE_KILLS")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(200)
}

#[test]
fn sigkills_during_store_writes_leave_the_old_or_the_new_version() {
    let kills = kills();
    let exe = std::env::current_exe().unwrap();
    let dir = scratch_dir("store_kill");
    let store = VersionedStore::new(&dir, NAME, KEEP);
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(9);
    let started = Instant::now();
    let mut in_force = 0u64;
    let (mut kills_old, mut kills_new, mut kills_in_write) = (0, 0, 0);
    for kill in 0..kills {
        let delay = Duration::from_micros(rng.gen_range(0..=30_000));
        let (reported, pid) = write_and_kill(&exe, &dir, delay);
        let reported = reported.max(in_force);
        if temp_files(&dir, Some(pid)) > 0 {
            kills_in_write += 1;
        }
        let loaded = store.load::<Doc>().unwrap();
        assert!(
            loaded.skipped.is_empty(),
            "kill {kill} after {delay:?}: versions that do not read back: {:?}",
            loaded.skipped
        );
        let Some((version, d)) = loaded.current else {
            // Only before the first version is stored is an empty store the old state.
            assert_eq!(
                reported, 0,
                "kill {kill} after {delay:?}: no version in the store (last stored {reported})"
            );
            assert!(store.versions().unwrap().is_empty(), "kill {kill}");
            kills_old += 1;
            continue;
        };
        check(version, &d).unwrap_or_else(|e| panic!("kill {kill} after {delay:?}: {e}"));
        assert!(
            version == reported || version == reported + 1,
            "kill {kill} after {delay:?}: version {version} in force, the child had stored \
             {reported}: neither the old nor the new one"
        );
        if version == reported {
            kills_old += 1;
        } else {
            kills_new += 1;
        }
        // The history: every version present reads back whole, consecutive up to the one in
        // force.
        let versions = store.versions().unwrap();
        let history = store.history::<Doc>().unwrap();
        assert_eq!(
            history.iter().map(|(v, _)| *v).collect::<Vec<_>>(),
            versions,
            "kill {kill}: a version in the directory does not read back"
        );
        assert_eq!(versions.last(), Some(&version), "kill {kill}");
        // Pruning never goes below `keep` (a kill between the write and the pruning may leave
        // more; the next store prunes them).
        assert!(
            versions.len() >= KEEP.min(version as usize),
            "kill {kill}: history pruned below {KEEP}: {versions:?}"
        );
        for w in versions.windows(2) {
            assert_eq!(
                w[1],
                w[0] + 1,
                "kill {kill}: a gap in the history {versions:?}"
            );
        }
        for (v, d) in &history {
            check(*v, d).unwrap_or_else(|e| panic!("kill {kill}: history: {e}"));
        }
        in_force = version;
    }
    println!(
        "{kills} kills in {:.1} s: {kills_old} left the old version, {kills_new} the new one; \
         {kills_in_write} landed inside a write (before its rename); {in_force} versions \
         written; {} temporary files left by the kills",
        started.elapsed().as_secs_f64(),
        temp_files(&dir, None)
    );
    // A store that completes prunes what the kills left back to `keep`.
    let next = store.store(&doc(in_force + 1)).unwrap();
    assert_eq!(next, in_force + 1);
    assert_eq!(store.versions().unwrap().len(), KEEP);
    // ... and removes the temporary files the killed writers left.
    assert_eq!(
        temp_files(&dir, None),
        0,
        "temporary files of killed writers left"
    );
    // The kills hit the writes: many inside one (a temporary file of the killed child left),
    // many between a rename and its report (the new version in force).
    assert!(
        in_force > kills / 2,
        "only {in_force} versions in {kills} runs"
    );
    assert!(
        kills_in_write >= kills / 10 && kills_new >= kills / 10,
        "{kills_in_write} kills inside a write, {kills_new} after a rename: the kills miss the writes"
    );
}

// ---------------------------------------------------------------------------------------------
// The calibration in force under SIGKILL: a field recalibration's install cut by a power cut

const CALIBRATION_WRITER: &str = "store_kill::calibration_writer_installs_until_killed";

/// Calibration number `n`: its base x is `n` mm, so a record tells which one it is.
fn calibration_record(n: u64) -> cellwatch::store::calibration::CalibrationRecord {
    let result = serde_json::json!({
        "model": "rigid",
        "usable": true,
        "base": {"translation_mm": [n as f64, 554.9, -461.2],
                 "rotation": [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]},
        "tool": {"translation_mm": [-0.9, 0.3, 67.2]},
        "pad": "x".repeat(payload_len(n)),
    });
    cellwatch::store::calibration::CalibrationRecord::new(
        result,
        "2026-12-13T12:00:00Z".into(),
        "field recalibration".into(),
        None,
    )
    .unwrap()
}

fn calibration_number(r: &cellwatch::store::calibration::CalibrationRecord) -> u64 {
    let (world_from_base, _) = r.transforms().unwrap();
    world_from_base.translation.x.round() as u64
}

#[test]
#[ignore = "the writer child of store_kill; run by the calibration kill test"]
fn calibration_writer_installs_until_killed() {
    let Some(dir) = std::env::var_os(DIR_VAR) else {
        return;
    };
    let store = cellwatch::store::calibration::CalibrationStore::open(Path::new(&dir));
    let deadline = Instant::now() + Duration::from_secs(20);
    println!("writing");
    while Instant::now() < deadline {
        let next = store
            .load()
            .unwrap()
            .current
            .map_or(1, |(_, r)| calibration_number(&r) + 1);
        store.install(&calibration_record(next)).unwrap();
        println!("stored {next}");
    }
}

#[test]
fn sigkills_during_calibration_installs_leave_the_old_or_the_new_calibration_in_force() {
    let exe = std::env::current_exe().unwrap();
    let dir = scratch_dir("store_kill_calibration");
    let store = cellwatch::store::calibration::CalibrationStore::open(&dir);
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(10);
    let mut in_force = 0u64;
    let (mut old, mut new) = (0, 0);
    for kill in 0..40 {
        let delay = Duration::from_micros(rng.gen_range(0..=30_000));
        let (reported, _) = write_and_kill_with(CALIBRATION_WRITER, &exe, &dir, delay);
        let reported = reported.max(in_force);
        let loaded = store.load().unwrap();
        assert!(
            loaded.skipped.is_empty(),
            "kill {kill}: {:?}",
            loaded.skipped
        );
        let Some((_, record)) = loaded.current else {
            assert_eq!(
                reported, 0,
                "kill {kill}: no calibration in force after {reported}"
            );
            old += 1;
            continue;
        };
        let n = calibration_number(&record);
        assert_eq!(
            record,
            calibration_record(n),
            "kill {kill}: calibration {n} is not whole"
        );
        assert!(
            n == reported || n == reported + 1,
            "kill {kill}: calibration {n} in force, the writer had installed {reported}"
        );
        if n == reported {
            old += 1;
        } else {
            new += 1;
        }
        in_force = n;
    }
    println!("40 kills during calibration installs: {old} left the old calibration in force, {new} the new one");
    assert!(in_force > 0, "the writer never installed a calibration");
}
