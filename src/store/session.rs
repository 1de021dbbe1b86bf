//! Session directories: what `cellwatch simulate` and a live measurement write and what
//! `cellwatch calibrate` reads (interfaces.md):
//!
//! ```text
//! session.toml   camera.yaml   poses.csv   images/...
//! ```
//!
//! Reading validates everything a later step would trip over, and every error names the file
//! and, where there is one, the line: a missing image, a rig name that no `[[board]]` defines,
//! a joint count that does not match the robot, a joint beyond two turns (`crate::limits`), a
//! (pose, frame[, camera]) row given twice, frames of one pose whose joints differ by more than
//! [`POSE_JOINT_TOLERANCE_RAD`] (one pose is one robot stop), a rig with no markers, an
//! unreadable camera.yaml, a bad `[robot]` value (at its line).
//!
//! Writing is atomic per file (`store::atomic_file`), and poses are appended whole in one
//! synced write, so a crash loses at most the pose being written; [`repair_tail`] makes such a
//! session continuable again (a torn last line, a last pose missing some of its rows).

use std::collections::{HashMap, HashSet};
use std::path::{Path, PathBuf};

use serde::Deserialize;

use super::toml_text::{line_of, toml_error_parts};
use crate::limits;
use crate::robot::{RobotError, RobotModel, RobotTable};
use crate::vision::rig::{rigs_from_toml_str, rigs_to_toml};
use crate::vision::{CameraModel, Rig, VisionError};

#[derive(Debug, thiserror::Error)]
pub enum SessionError {
    #[error("{path}: cannot read: {source}")]
    Read {
        path: String,
        source: std::io::Error,
    },
    #[error("{path}: cannot write: {source}")]
    Write {
        path: String,
        source: std::io::Error,
    },
    #[error("{path}: {message}")]
    Invalid { path: String, message: String },
    #[error("{path}:{line}: {message}")]
    Line {
        path: String,
        line: u64,
        message: String,
    },
    #[error("{path}: robot: {source}")]
    Robot { path: String, source: RobotError },
    #[error(transparent)]
    Vision(#[from] VisionError),
}

/// One camera of a session.
#[derive(Debug, Clone)]
pub struct SessionCamera {
    pub name: String,
    /// The intrinsics file, relative to the session directory.
    pub intrinsics_file: PathBuf,
    pub model: CameraModel,
    /// The std of fx and fy the file gives (px), if it gives them.
    pub focal_std_px: Option<[f64; 2]>,
}

/// One image of the session with the joint readings of its pose.
#[derive(Debug, Clone, PartialEq)]
pub struct SessionFrame {
    pub pose: i64,
    pub frame: u32,
    /// Relative to the session directory.
    pub image: PathBuf,
    /// Index into `Session::cameras`.
    pub camera: usize,
    pub q_rad: Vec<f64>,
    /// Line of poses.csv, for messages.
    pub line: u64,
}

#[derive(Debug, Clone)]
pub struct Session {
    pub dir: PathBuf,
    pub robot: RobotModel,
    pub cameras: Vec<SessionCamera>,
    pub rigs: Vec<Rig>,
    /// Index into `rigs` of the world rig (frame b) and of the tool rig (frame e).
    pub world_rig: usize,
    pub tool_rig: usize,
    pub frames: Vec<SessionFrame>,
}

#[derive(Deserialize)]
struct RawSession {
    robot: Option<RobotTable>,
    camera: Option<toml::Value>,
    world: Option<RawRigRef>,
    tool: Option<RawRigRef>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RawRigRef {
    board: String,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RawCamera {
    #[serde(default)]
    name: Option<String>,
    intrinsics: String,
}

pub const SESSION_FILE: &str = "session.toml";
pub const POSES_FILE: &str = "poses.csv";
/// Largest difference between the joints of two frames of one pose, rad: far above encoder
/// noise at a stop (about 1e-5 rad), far below the motion between two stops.
pub const POSE_JOINT_TOLERANCE_RAD: f64 = 1e-3;
/// Largest pose or frame number.
const MAX_INDEX: f64 = 1e9;

impl Session {
    /// Reads and validates a session directory.
    pub fn read(dir: &Path) -> Result<Session, SessionError> {
        let mut session = Self::read_setup(dir)?;
        session.frames = read_poses(dir, &session.cameras, session.robot.dof())?;
        Ok(session)
    }

    /// Reads and validates session.toml and the camera files only (`frames` left empty): what
    /// detecting images of the session needs.
    pub fn read_setup(dir: &Path) -> Result<Session, SessionError> {
        let toml_path = dir.join(SESSION_FILE);
        let shown = toml_path.display().to_string();
        let text = crate::store::read_file::read_text(&toml_path).map_err(|source| {
            SessionError::Read {
                path: shown.clone(),
                source,
            }
        })?;
        let invalid = |message: String| SessionError::Invalid {
            path: shown.clone(),
            message,
        };
        let raw: RawSession = toml::from_str(&text).map_err(|e| {
            let (line, message) = toml_error_parts(&text, &e);
            match line {
                Some(line) => SessionError::Line {
                    path: shown.clone(),
                    line: line as u64,
                    message,
                },
                None => invalid(message),
            }
        })?;

        let robot_table = raw.robot.ok_or_else(|| {
            invalid("missing [robot] table (model = \"ur3\" or mdh = [...])".into())
        })?;
        let robot = RobotModel::from_table(&robot_table).map_err(|p| {
            let message = format!("{}: {}", p.key, p.message);
            match p.at {
                Some(at) => SessionError::Line {
                    path: shown.clone(),
                    line: line_of(&text, at) as u64,
                    message,
                },
                None => invalid(message),
            }
        })?;

        let raw_cameras: Vec<RawCamera> = match raw.camera {
            None => return Err(invalid("missing [camera] table (intrinsics = \"camera.yaml\"), or [[camera]] tables with name and intrinsics".into())),
            Some(toml::Value::Array(items)) => items
                .into_iter()
                .enumerate()
                .map(|(i, v)| v.try_into().map_err(|e: toml::de::Error| invalid(format!("[[camera]] {}: {}", i + 1, e.to_string().trim_end()))))
                .collect::<Result<_, _>>()?,
            Some(v) => vec![v.try_into().map_err(|e: toml::de::Error| invalid(format!("[camera]: {}", e.to_string().trim_end())))?],
        };
        if raw_cameras.is_empty() {
            return Err(invalid(
                "no camera: add [camera] intrinsics = \"camera.yaml\"".into(),
            ));
        }
        let several = raw_cameras.len() > 1;
        let mut cameras = Vec::new();
        let mut names = HashSet::new();
        for (i, c) in raw_cameras.into_iter().enumerate() {
            let name = match (c.name, several) {
                (Some(n), _) => n,
                (None, false) => "camera".to_string(),
                (None, true) => {
                    return Err(invalid(format!(
                        "[[camera]] {} has no name; with several cameras each needs one",
                        i + 1
                    )))
                }
            };
            if !names.insert(name.clone()) {
                return Err(invalid(format!("two cameras are named '{name}'")));
            }
            let intrinsics_file = PathBuf::from(&c.intrinsics);
            let (model, focal_std_px) =
                super::camera_file::read_with_focal_std(&dir.join(&intrinsics_file))?;
            cameras.push(SessionCamera {
                name,
                intrinsics_file,
                model,
                focal_std_px,
            });
        }

        let rigs = rigs_from_toml_str(&text, &toml_path)?;
        let find_rig = |r: Option<RawRigRef>, table: &str| -> Result<usize, SessionError> {
            let r = r.ok_or_else(|| {
                invalid(format!(
                    "missing [{table}] table (board = \"<name of a [[board]]>\")"
                ))
            })?;
            rigs.iter()
                .position(|rig| rig.name == r.board)
                .ok_or_else(|| {
                    let known: Vec<&str> = rigs.iter().map(|r| r.name.as_str()).collect();
                    invalid(format!(
                        "[{table}] board = \"{}\" names no [[board]] (defined: {})",
                        r.board,
                        if known.is_empty() {
                            "none".into()
                        } else {
                            known.join(", ")
                        }
                    ))
                })
        };
        let world_rig = find_rig(raw.world, "world")?;
        let tool_rig = find_rig(raw.tool, "tool")?;
        if world_rig == tool_rig {
            return Err(invalid(
                "[world] and [tool] name the same board; they must be two rigs".into(),
            ));
        }

        Ok(Session {
            dir: dir.to_path_buf(),
            robot,
            cameras,
            rigs,
            world_rig,
            tool_rig,
            frames: Vec::new(),
        })
    }

    pub fn world(&self) -> &Rig {
        &self.rigs[self.world_rig]
    }

    pub fn tool(&self) -> &Rig {
        &self.rigs[self.tool_rig]
    }
}

fn read_poses(
    dir: &Path,
    cameras: &[SessionCamera],
    dof: usize,
) -> Result<Vec<SessionFrame>, SessionError> {
    let (_, shown, bytes) = read_poses_file(dir)?;
    let line_err = |line: u64, message: String| SessionError::Line {
        path: shown.clone(),
        line,
        message,
    };
    let mut reader = csv::ReaderBuilder::new()
        .trim(csv::Trim::All)
        .from_reader(bytes.as_slice());
    let header: Vec<String> = reader
        .headers()
        .map_err(|e| line_err(1, e.to_string()))?
        .iter()
        .map(str::to_string)
        .collect();
    let col = |name: &str| header.iter().position(|h| h == name);
    let require = |name: &str| {
        col(name).ok_or_else(|| {
            line_err(
                1,
                format!("missing column '{name}' (header: pose,frame,image,[camera,]q1,...,qN)"),
            )
        })
    };
    let (pose_col, frame_col, image_col) = (require("pose")?, require("frame")?, require("image")?);
    let camera_col = col("camera");
    if cameras.len() > 1 && camera_col.is_none() {
        return Err(line_err(
            1,
            "the session has several cameras but poses.csv has no 'camera' column".into(),
        ));
    }
    let mut joint_cols = Vec::new();
    while let Some(i) = col(&format!("q{}", joint_cols.len() + 1)) {
        joint_cols.push(i);
    }
    if joint_cols.len() != dof {
        return Err(line_err(
            1,
            format!(
                "{} joint columns (q1..q{}) but the robot has {dof} joints",
                joint_cols.len(),
                joint_cols.len()
            ),
        ));
    }
    let mut frames = Vec::new();
    // (pose, frame, camera) -> line; pose -> (line, joints) of its first frame.
    let mut rows_seen: HashMap<(i64, u32, usize), u64> = HashMap::new();
    let mut pose_joints: HashMap<i64, (u64, Vec<f64>)> = HashMap::new();
    for record in reader.records() {
        let record =
            record.map_err(|e| line_err(e.position().map_or(0, |p| p.line()), e.to_string()))?;
        let line = record.position().map_or(0, |p| p.line());
        if record.iter().all(str::is_empty) {
            continue;
        }
        let field = |i: usize| record.get(i).unwrap_or("");
        let number = |i: usize| -> Result<f64, SessionError> {
            let text = field(i);
            match text.parse::<f64>() {
                Ok(v) if v.is_finite() => Ok(v),
                _ => Err(line_err(
                    line,
                    format!("column '{}': '{text}' is not a finite number", header[i]),
                )),
            }
        };
        let pose = number(pose_col)?;
        let frame = number(frame_col)?;
        if pose.fract() != 0.0
            || frame.fract() != 0.0
            || frame < 0.0
            || pose.abs() > MAX_INDEX
            || frame > MAX_INDEX
        {
            return Err(line_err(
                line,
                format!(
                    "pose and frame must be whole numbers (frame >= 0, both at most {})",
                    limits::compact(MAX_INDEX)
                ),
            ));
        }
        let image = PathBuf::from(field(image_col));
        if image.as_os_str().is_empty() {
            return Err(line_err(line, "column 'image' is empty".into()));
        }
        if image.is_absolute()
            || image
                .components()
                .any(|c| matches!(c, std::path::Component::ParentDir))
        {
            return Err(line_err(
                line,
                format!(
                    "image '{}' must be a path inside the session directory",
                    image.display()
                ),
            ));
        }
        if dir.join(&image).is_dir() {
            return Err(line_err(
                line,
                format!(
                    "image '{}' in {} is a directory, not an image file",
                    image.display(),
                    dir.display()
                ),
            ));
        }
        if !dir.join(&image).is_file() {
            return Err(line_err(
                line,
                format!(
                    "image '{}' does not exist in {}",
                    image.display(),
                    dir.display()
                ),
            ));
        }
        let camera = match camera_col {
            None => 0,
            Some(c) => {
                let name = field(c);
                cameras
                    .iter()
                    .position(|cam| cam.name == name)
                    .ok_or_else(|| {
                        let known: Vec<&str> = cameras.iter().map(|c| c.name.as_str()).collect();
                        line_err(
                            line,
                            format!(
                                "camera '{name}' is not one of the session's cameras ({})",
                                known.join(", ")
                            ),
                        )
                    })?
            }
        };
        let mut q_rad = Vec::with_capacity(joint_cols.len());
        for &i in &joint_cols {
            let v = number(i)?;
            limits::joint_rad(v)
                .map_err(|e| line_err(line, format!("column '{}' (rad): {e}", header[i])))?;
            q_rad.push(v);
        }
        let key = (pose as i64, frame as u32, camera);
        if let Some(first) = rows_seen.insert(key, line) {
            return Err(line_err(
                line,
                format!(
                    "pose {} frame {}{} is already on line {first}: each (pose, frame{}) is one \
                     image, given once (two measurements into one session?)",
                    key.0,
                    key.1,
                    if camera_col.is_some() {
                        format!(" camera '{}'", cameras[camera].name)
                    } else {
                        String::new()
                    },
                    if camera_col.is_some() { ", camera" } else { "" },
                ),
            ));
        }
        match pose_joints.get(&key.0) {
            None => {
                pose_joints.insert(key.0, (line, q_rad.clone()));
            }
            Some((first, q0)) => {
                let (j, diff) = q_rad
                    .iter()
                    .zip(q0)
                    .map(|(a, b)| (a - b).abs())
                    .enumerate()
                    .fold((0, 0.0), |m, (j, d)| if d > m.1 { (j, d) } else { m });
                if diff > POSE_JOINT_TOLERANCE_RAD {
                    return Err(line_err(
                        line,
                        format!(
                            "pose {}: q{} differs by {} rad from the pose's frame on line \
                             {first}; the frames of one pose are one robot stop (more than \
                             {} rad apart: give each stop its own pose number)",
                            key.0,
                            j + 1,
                            limits::compact(diff),
                            POSE_JOINT_TOLERANCE_RAD
                        ),
                    ));
                }
            }
        }
        frames.push(SessionFrame {
            pose: pose as i64,
            frame: frame as u32,
            image,
            camera,
            q_rad,
            line,
        });
    }
    if frames.is_empty() {
        return Err(SessionError::Invalid {
            path: shown,
            message: "no frames: the header is there but no rows follow".into(),
        });
    }
    Ok(frames)
}

/// What a new session directory starts with.
pub struct SessionHeader<'a> {
    /// `model = "ur3"` or an explicit table, as the `[robot]` table's body.
    pub robot_toml: String,
    /// (name, intrinsics) per camera; one camera is written as `[camera]`.
    pub cameras: &'a [(String, CameraModel)],
    pub rigs: &'a [Rig],
    pub world_rig: &'a str,
    pub tool_rig: &'a str,
    pub dof: usize,
}

/// The `[robot]` body for a model: a preset by name, anything else as an explicit table.
pub fn robot_toml(robot: &RobotModel) -> String {
    if let Ok(preset) = RobotModel::preset(&robot.name) {
        if preset == *robot {
            return format!("model = \"{}\"\n", robot.name);
        }
    }
    let rows: Vec<String> = robot
        .joints
        .iter()
        .map(|j| {
            format!(
                "[{:?}, {:?}, {:?}, {:?}]",
                j.alpha_prev_rad, j.a_prev_mm, j.d_mm, j.theta_offset_rad
            )
        })
        .collect();
    format!(
        "name = {}\nmdh = [{}]\n",
        toml_str(&robot.name),
        rows.join(", ")
    )
}

/// `s` as a TOML string, a quote or a backslash in it escaped.
fn toml_str(s: &str) -> String {
    toml::Value::String(s.to_string()).to_string()
}

/// Creates a session directory: session.toml, the camera files, an empty poses.csv, images/.
pub fn create(dir: &Path, header: &SessionHeader) -> Result<(), SessionError> {
    let write_err = |p: &Path| {
        let path = p.display().to_string();
        move |source| SessionError::Write { path, source }
    };
    std::fs::create_dir_all(dir.join("images")).map_err(write_err(dir))?;
    let mut toml = String::from("# cellwatch session\n[robot]\n");
    toml.push_str(&header.robot_toml);
    let several = header.cameras.len() > 1;
    for (name, camera) in header.cameras {
        let file = if several {
            format!("camera-{name}.yaml")
        } else {
            "camera.yaml".to_string()
        };
        super::camera_file::write(&dir.join(&file), camera)?;
        if several {
            toml.push_str(&format!(
                "\n[[camera]]\nname = {}\nintrinsics = {}\n",
                toml_str(name),
                toml_str(&file)
            ));
        } else {
            toml.push_str(&format!("\n[camera]\nintrinsics = \"{file}\"\n"));
        }
    }
    toml.push_str(&format!(
        "\n[world]\nboard = {}\n\n[tool]\nboard = {}\n\n",
        toml_str(header.world_rig),
        toml_str(header.tool_rig)
    ));
    toml.push_str(&rigs_to_toml(header.rigs));
    write_atomically(&dir.join(SESSION_FILE), toml.as_bytes())?;
    let mut columns = String::from("pose,frame,image");
    if several {
        columns.push_str(",camera");
    }
    for j in 1..=header.dof {
        columns.push_str(&format!(",q{j}"));
    }
    columns.push('\n');
    write_atomically(&dir.join(POSES_FILE), columns.as_bytes())
}

/// One poses.csv row to append.
pub struct NewFrame<'a> {
    pub pose: i64,
    pub frame: u32,
    pub image: &'a str,
    pub camera: Option<&'a str>,
    pub q_rad: &'a [f64],
}

/// Appends the rows of one pose to poses.csv in one write followed by fsync, after the
/// images they name are on disk: a crash leaves either the whole pose or at most a torn last
/// line, which `repair_torn_tail` drops on restart.
pub fn append_pose(dir: &Path, rows: &[NewFrame]) -> Result<(), SessionError> {
    let path = dir.join(POSES_FILE);
    let shown = path.display().to_string();
    let mut text = String::new();
    for r in rows {
        text.push_str(&format!("{},{},{}", r.pose, r.frame, r.image));
        if let Some(c) = r.camera {
            text.push_str(&format!(",{c}"));
        }
        for q in r.q_rad {
            text.push_str(&format!(",{q:.12}"));
        }
        text.push('\n');
    }
    crate::store::atomic_file::append_synced(&path, text.as_bytes()).map_err(|source| {
        SessionError::Write {
            path: shown,
            source,
        }
    })
}

/// Writes a session file atomically.
pub fn write_atomically(path: &Path, contents: &[u8]) -> Result<(), SessionError> {
    crate::store::atomic_file::write_atomically(path, contents).map_err(|source| {
        SessionError::Write {
            path: path.display().to_string(),
            source,
        }
    })
}

/// poses.csv of the session in `dir`: its path, the path as shown, and its bytes.
fn read_poses_file(dir: &Path) -> Result<(std::path::PathBuf, String, Vec<u8>), SessionError> {
    let path = dir.join(POSES_FILE);
    let shown = path.display().to_string();
    let bytes =
        crate::store::read_file::read_bytes(&path).map_err(|source| SessionError::Read {
            path: shown.clone(),
            source,
        })?;
    Ok((path, shown, bytes))
}

/// Drops a torn last line of poses.csv (one without its newline, from a crash in mid-write),
/// so an interrupted measurement can continue the session. Returns whether it changed the file.
pub fn repair_torn_tail(dir: &Path) -> Result<bool, SessionError> {
    let (path, _, bytes) = read_poses_file(dir)?;
    if bytes.is_empty() || bytes.ends_with(b"\n") {
        return Ok(false);
    }
    let keep = bytes.iter().rposition(|&b| b == b'\n').map_or(0, |i| i + 1);
    write_atomically(&path, &bytes[..keep])?;
    Ok(true)
}

/// When the rows of the last pose in poses.csv are fewer than `frames_per_pose` (a crash
/// between two of its lines), drops them in one atomic rewrite so the pose is measured again
/// instead of counting as stored: a pose is complete only with all its frames. Returns the
/// pose and how many rows it had, or `None` when the last pose is complete (nothing changes).
/// Call [`repair_torn_tail`] first.
pub fn drop_incomplete_last_pose(
    dir: &Path,
    frames_per_pose: usize,
) -> Result<Option<(i64, usize)>, SessionError> {
    let path = dir.join(POSES_FILE);
    let bytes =
        crate::store::read_file::read_bytes(&path).map_err(|source| SessionError::Read {
            path: path.display().to_string(),
            source,
        })?;
    let pose_of = |l: &[u8]| -> Option<i64> {
        let first = l.split(|&b| b == b',').next()?;
        std::str::from_utf8(first).ok()?.trim().parse().ok()
    };
    // (start, line) of every non-blank line after the header.
    let mut lines: Vec<(usize, &[u8])> = Vec::new();
    let mut at = 0;
    for l in bytes.split_inclusive(|&b| b == b'\n') {
        if at > 0 && !l.iter().all(u8::is_ascii_whitespace) {
            lines.push((at, l));
        }
        at += l.len();
    }
    let Some(pose) = lines.last().and_then(|(_, l)| pose_of(l)) else {
        return Ok(None);
    };
    let tail = lines
        .iter()
        .rev()
        .take_while(|(_, l)| pose_of(l) == Some(pose))
        .count();
    if tail >= frames_per_pose {
        return Ok(None);
    }
    let keep = lines[lines.len() - tail].0;
    write_atomically(&path, &bytes[..keep])?;
    Ok(Some((pose, tail)))
}

/// Whether poses.csv has any row after its header.
pub fn has_pose_rows(dir: &Path) -> Result<bool, SessionError> {
    let path = dir.join(POSES_FILE);
    let text = crate::store::read_file::read_text(&path).map_err(|source| SessionError::Read {
        path: path.display().to_string(),
        source,
    })?;
    Ok(text.lines().skip(1).any(|l| !l.trim().is_empty()))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::robot::RobotModel;
    use crate::sim::virtual_cell::{default_camera_model, VirtualCell};

    /// A session with a one-camera header and `rows` of poses.csv (images created empty).
    fn session_with_rows(name: &str, rows: &[&str]) -> PathBuf {
        let dir = std::env::temp_dir().join(format!("cw-session-{name}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let cell = VirtualCell::new(RobotModel::preset("ur3").unwrap(), 1, 320, 240);
        let robot = RobotModel::preset("ur3").unwrap();
        create(
            &dir,
            &SessionHeader {
                robot_toml: robot_toml(&robot),
                cameras: &[("camera".into(), default_camera_model(320, 240))],
                rigs: &[cell.world_rig.clone(), cell.tool_rig.clone()],
                world_rig: &cell.world_rig.name,
                tool_rig: &cell.tool_rig.name,
                dof: 6,
            },
        )
        .unwrap();
        let mut text = std::fs::read_to_string(dir.join(POSES_FILE)).unwrap();
        for r in rows {
            let image = r.split(',').nth(2).unwrap();
            std::fs::write(dir.join(image), b"").unwrap();
            text.push_str(r);
            text.push('\n');
        }
        std::fs::write(dir.join(POSES_FILE), text).unwrap();
        dir
    }

    const Q: &str = "0.1,-1.2,1.3,-1.6,-1.5,0.2";

    /// Issue 8 defects 2 and 9: two runs into one session wrote every (pose, frame) twice,
    /// and calibrate counted each twice.
    #[test]
    fn a_duplicated_pose_frame_row_is_rejected_naming_both_lines() {
        let dir = session_with_rows(
            "dup",
            &[
                &format!("0,0,images/a.png,{Q}"),
                &format!("0,1,images/b.png,{Q}"),
                &format!("0,0,images/c.png,{Q}"),
            ],
        );
        let e = Session::read(&dir).unwrap_err().to_string();
        assert!(
            e.contains("poses.csv:4:") && e.contains("pose 0 frame 0 is already on line 2"),
            "{e}"
        );
    }

    /// Issue 8 defect 9: q6 = 1e300 was used.
    #[test]
    fn a_joint_of_1e300_in_poses_csv_is_rejected() {
        let dir = session_with_rows("huge", &["0,0,images/a.png,0.1,-1.2,1.3,-1.6,-1.5,1e300"]);
        let e = Session::read(&dir).unwrap_err().to_string();
        assert!(
            e.contains("poses.csv:2:") && e.contains("column 'q6'") && e.contains("1.000e300"),
            "{e}"
        );
        assert!(e.len() < 300, "short: {e}");
    }

    /// Issue 8 defect 9: 20 different stops labelled pose 0 were grouped as one.
    #[test]
    fn frames_of_one_pose_with_different_joints_are_rejected_naming_the_lines() {
        let rows: Vec<String> = (0..20)
            .map(|i| {
                format!(
                    "0,{i},images/f{i}.png,{},-1.2,1.3,-1.6,-1.5,0.2",
                    0.1 * i as f64
                )
            })
            .collect();
        let refs: Vec<&str> = rows.iter().map(String::as_str).collect();
        let dir = session_with_rows("stops", &refs);
        let e = Session::read(&dir).unwrap_err().to_string();
        assert!(
            e.contains("poses.csv:3:")
                && e.contains("pose 0: q1 differs by 0.1 rad from the pose's frame on line 2"),
            "{e}"
        );
        // Encoder noise within one stop is fine.
        let dir = session_with_rows(
            "noise",
            &[
                &format!("0,0,images/a.png,{Q}"),
                "0,1,images/b.png,0.10002,-1.2,1.3,-1.6,-1.5,0.2",
            ],
        );
        assert_eq!(Session::read(&dir).unwrap().frames.len(), 2);
    }

    /// Issue 8 defect 13: `model = 3` was reported at line 1 (the table re-serialised).
    #[test]
    fn a_bad_robot_model_in_session_toml_names_its_line() {
        let dir = session_with_rows("model", &[&format!("0,0,images/a.png,{Q}")]);
        let path = dir.join(SESSION_FILE);
        let text = std::fs::read_to_string(&path).unwrap();
        assert!(text.starts_with("# cellwatch session\n[robot]\nmodel = \"ur3\"\n"));
        std::fs::write(&path, text.replace("model = \"ur3\"", "model = 3")).unwrap();
        let e = Session::read(&dir).unwrap_err().to_string();
        assert!(
            e.starts_with(&format!("{}:3: ", path.display())) && e.contains("expected a string"),
            "{e}"
        );
        let text = std::fs::read_to_string(&path).unwrap();
        std::fs::write(&path, text.replace("model = 3", "model = \"ur99\"")).unwrap();
        let e = Session::read(&dir).unwrap_err().to_string();
        assert!(
            e.contains(":3: [robot] model: unknown robot model 'ur99'"),
            "{e}"
        );
    }

    #[test]
    fn an_incomplete_last_pose_is_dropped_whole_and_a_complete_one_kept() {
        let rows: Vec<String> = (0..3)
            .map(|k| format!("0,{k},images/p0_{k}.png,{Q}"))
            .chain((0..2).map(|k| format!("1,{k},images/p1_{k}.png,{Q}")))
            .collect();
        let refs: Vec<&str> = rows.iter().map(String::as_str).collect();
        let dir = session_with_rows("tail", &refs);
        assert_eq!(drop_incomplete_last_pose(&dir, 2).unwrap(), None);
        assert_eq!(drop_incomplete_last_pose(&dir, 3).unwrap(), Some((1, 2)));
        let s = Session::read(&dir).unwrap();
        assert_eq!(s.frames.len(), 3);
        assert!(s.frames.iter().all(|f| f.pose == 0));
        assert_eq!(drop_incomplete_last_pose(&dir, 3).unwrap(), None);
    }
}
