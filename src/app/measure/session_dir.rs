//! The measurement's session directory: refusing a DIR that holds something else, locking it,
//! creating a session or checking that an existing one was measured with the same setup and
//! preparing it for continuing (the torn tail and an incomplete last pose dropped). See the
//! parent module's docs, "One run per session, and resuming".

use std::path::Path;

use super::{MeasureConfig, MeasureError};
use crate::protocol::measurement::StoredPose;
use crate::robot::RobotModel;
use crate::store::lock::{DirLock, LOCK_FILE};
use crate::store::session::{self, Session, SessionError, SessionHeader};
use crate::vision::rig::{rigs_from_toml_str, rigs_to_toml};
use crate::vision::CameraModel;

/// Locks `out` for this process and creates or continues its session (see the module docs).
pub(super) fn lock_and_prepare(
    config: &MeasureConfig,
    out: &Path,
    log: &mut dyn FnMut(&str),
) -> Result<(DirLock, Existing), MeasureError> {
    if let Err(e) = check_out_dir(out) {
        // Another run may be creating its session there right now: say so rather than that the
        // directory is not a session (the lock file is already there, so this writes nothing).
        if out.join(LOCK_FILE).is_file() {
            drop(DirLock::acquire(out, "measure")?);
        }
        return Err(e);
    }
    std::fs::create_dir_all(out).map_err(|e| MeasureError::OutDir {
        dir: out.display().to_string(),
        message: format!("cannot create the session directory: {e}"),
    })?;
    let lock = DirLock::acquire(out, "measure")?;
    // Looked at again under the lock: another run may have changed it meanwhile.
    check_out_dir(out)?;
    let existing = prepare_session(config, out, log)?;
    Ok((lock, existing))
}

/// What is in DIR when the measurement starts.
pub(super) struct Existing {
    pub(super) next_pose: i64,
    pub(super) poses: Vec<StoredPose>,
    pub(super) repaired_tail: bool,
    pub(super) dropped_incomplete_pose: Option<(i64, usize)>,
}

/// Refuses a DIR that is not a directory, or is non-empty and holds no session, before
/// anything is written there (the lock file included).
fn check_out_dir(out: &Path) -> Result<(), MeasureError> {
    let out_err = |message: String| MeasureError::OutDir {
        dir: out.display().to_string(),
        message,
    };
    if out.join(session::SESSION_FILE).is_file() || !out.exists() {
        return Ok(());
    }
    if !out.is_dir() {
        return Err(out_err("exists and is not a directory".into()));
    }
    let entries = std::fs::read_dir(out).map_err(|e| out_err(format!("cannot list: {e}")))?;
    for entry in entries {
        let entry = entry.map_err(|e| out_err(format!("cannot list: {e}")))?;
        let name = entry.file_name();
        // What an interrupted start leaves: an empty images/ and the lock file.
        let is_empty_images = name == "images"
            && std::fs::read_dir(entry.path()).is_ok_and(|mut d| d.next().is_none());
        if !is_empty_images && name != LOCK_FILE {
            return Err(out_err(format!(
                "the directory is not empty and holds no session ({} is missing); choose a new \
                 or empty directory",
                session::SESSION_FILE
            )));
        }
    }
    Ok(())
}

/// Creates the session, or checks and prepares an existing one for continuing (under the
/// lock). Nothing in an existing session is changed before its setup is known to match.
fn prepare_session(
    config: &MeasureConfig,
    out: &Path,
    log: &mut dyn FnMut(&str),
) -> Result<Existing, MeasureError> {
    let dir = out.display().to_string();
    let mut existing = Existing {
        next_pose: 0,
        poses: Vec::new(),
        repaired_tail: false,
        dropped_incomplete_pose: None,
    };
    if !out.join(session::SESSION_FILE).is_file() {
        create_session(config, out)?;
        return Ok(existing);
    }
    let cannot = |error: SessionError| MeasureError::ExistingSession {
        dir: dir.clone(),
        error,
    };
    let setup = Session::read_setup(out).map_err(cannot)?;
    check_same_setup(config, &setup).map_err(|m| MeasureError::OutDir {
        dir: dir.clone(),
        message: format!(
            "holds a session measured with a different {m}; use a new --out directory, or the \
             config the session was started with"
        ),
    })?;
    let poses_path = out.join(session::POSES_FILE);
    if !poses_path.is_file() || !session::has_pose_rows(out)? {
        log(&format!(
            "{dir}: the session holds no poses yet; starting it afresh"
        ));
        create_session(config, out)?;
        return Ok(existing);
    }
    existing.repaired_tail = session::repair_torn_tail(out)?;
    if existing.repaired_tail {
        log(&format!(
            "{}: dropped a torn last line (an interrupted write)",
            poses_path.display()
        ));
    }
    if !session::has_pose_rows(out)? {
        log(&format!(
            "{dir}: the session holds no poses yet; starting it afresh"
        ));
        create_session(config, out)?;
        return Ok(existing);
    }
    let stored = Session::read(out).map_err(cannot)?;
    // Poses in file order with their frame count and joints.
    let mut poses: Vec<(i64, usize, Vec<f64>)> = Vec::new();
    for f in &stored.frames {
        match poses.iter_mut().find(|(p, _, _)| *p == f.pose) {
            Some((_, n, _)) => *n += 1,
            None => poses.push((f.pose, 1, f.q_rad.clone())),
        }
    }
    let k = config.stillness().frames_per_pose;
    let complete = &poses[..poses.len() - 1];
    if let Some((p, n, _)) = complete.iter().find(|(_, n, _)| *n != k) {
        return Err(MeasureError::OutDir {
            dir,
            message: format!(
                "holds a session whose pose {p} has {n} frames, but [protocol] frames_per_pose = \
                 {k}; continue it with the frames_per_pose it was measured with, or use a new \
                 --out directory"
            ),
        });
    }
    if let Some((pose, rows)) = session::drop_incomplete_last_pose(out, k)? {
        log(&format!(
            "{}: the last pose, {pose}, has only {rows} of {k} rows (an interrupted write); \
             dropped it to measure it again",
            poses_path.display()
        ));
        existing.dropped_incomplete_pose = Some((pose, rows));
        poses.pop();
    }
    if poses.is_empty() {
        log(&format!(
            "{dir}: the session holds no poses yet; starting it afresh"
        ));
        create_session(config, out)?;
        return Ok(existing);
    }
    existing.next_pose = poses.iter().map(|(p, _, _)| p + 1).max().unwrap_or(0);
    existing.poses = poses
        .into_iter()
        .map(|(pose, _, q_rad)| StoredPose { pose, q_rad })
        .collect();
    log(&format!(
        "{dir}: continuing the session: {} poses stored, next is pose {}",
        existing.poses.len(),
        existing.next_pose
    ));
    Ok(existing)
}

fn create_session(config: &MeasureConfig, out: &Path) -> Result<(), MeasureError> {
    let cameras = [("camera".to_string(), *config.camera_model())];
    let header = SessionHeader {
        robot_toml: session::robot_toml(config.robot()),
        cameras: &cameras,
        rigs: config.rigs(),
        world_rig: &config.world().name,
        tool_rig: &config.tool().name,
        dof: config.robot().dof(),
    };
    Ok(session::create(out, &header)?)
}

/// `Err(what differs)` unless the stored session was set up as this config would set it up.
/// The config's side goes through the session file format, so values compare as stored.
fn check_same_setup(config: &MeasureConfig, s: &Session) -> Result<(), String> {
    let here = Path::new(session::SESSION_FILE);
    let robot = RobotModel::from_toml_str(&session::robot_toml(config.robot()), "[robot]")
        .map_err(|e| format!("robot ({e})"))?;
    if robot != s.robot {
        return Err(format!(
            "robot (session: '{}' with {} joints; config: '{}' with {} joints, or other DH values)",
            s.robot.name,
            s.robot.dof(),
            robot.name,
            robot.dof()
        ));
    }
    let camera = CameraModel::from_yaml_str(&config.camera_model().to_yaml_string(), here)
        .map_err(|e| format!("camera ({e})"))?;
    if s.cameras.len() != 1 || s.cameras[0].model != camera {
        return Err("camera (the intrinsics differ from the session's camera.yaml, or it has several cameras)".into());
    }
    let rigs = rigs_from_toml_str(
        &rigs_to_toml(&[config.world().clone(), config.tool().clone()]),
        here,
    )
    .map_err(|e| format!("rig set ({e})"))?;
    if *s.world() != rigs[0] {
        return Err(format!(
            "world rig (session: '{}'; config: '{}', or other markers)",
            s.world().name,
            rigs[0].name
        ));
    }
    if *s.tool() != rigs[1] {
        return Err(format!(
            "tool rig (session: '{}'; config: '{}', or other markers)",
            s.tool().name,
            rigs[1].name
        ));
    }
    Ok(())
}
