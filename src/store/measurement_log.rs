//! Measurement logs: the input of `cellwatch identify`. Each row is one camera measurement of
//! b_from_e (the tool rig in the world frame) with the robot's joint readings at that moment.
//!
//! Two CSV layouts are recognised by their header:
//! - published: `nextPos, x, y, z` (metres), `alfa, beta, gama` (intrinsic X-Y-Z Euler, rad),
//!   `j1..jN` (rad), other columns ignored;
//! - native: `pose, x_mm, y_mm, z_mm, [qw, qx, qy, qz,] q1..qN` (mm, unit quaternion, rad).
//!
//! The rows become the solver's [`Measurement`]s. Every bad input is a `LogError` that names the
//! file, the line and the column: a value that is not a finite number, or is far outside any
//! robot cell (`crate::limits`: positions beyond 100 m, angles beyond two turns, with the likely
//! unit mistake), a pose index that is not a whole number, two measurements of one pose whose
//! joints differ (two stops under one index), a row repeated exactly (it would count twice).
//! Must not touch: the solver's mathematics.

use std::collections::HashMap;
use std::path::Path;

use nalgebra::Vector3;

use crate::geometry::{rotation_from_euler_xyz_intrinsic, rotation_from_quaternion_wxyz};
use crate::limits::{self, OutOfRange};
pub use crate::solve::Measurement;

/// Largest pose index (a whole number from 0 to this).
pub const MAX_POSE_INDEX: f64 = 1e9;
/// Measurements of one pose are one robot stop: their joint readings may differ by encoder
/// jitter (about 1e-5 rad at standstill), not by more than this (0.057 deg).
pub const STOP_JOINT_TOLERANCE_RAD: f64 = 1e-3;

#[derive(Debug, thiserror::Error)]
pub enum LogError {
    #[error("{path}: cannot read measurement log: {source}")]
    Read {
        path: String,
        source: std::io::Error,
    },
    #[error("{path}: the file is empty; a measurement log starts with a header line")]
    Empty { path: String },
    #[error("{path}:1: unrecognised header: {message}")]
    Header { path: String, message: String },
    #[error(transparent)]
    Field(CsvFieldError),
    #[error("{path}:{line}: {message}")]
    Row {
        path: String,
        line: u64,
        message: String,
    },
    #[error("{path}: {message}")]
    Content { path: String, message: String },
}

/// A bad value in one field of a CSV file with a header (a measurement log, a joint replay):
/// the file, its line, the column by name and by number (from 1), and what is wrong.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("{path}:{line}: column '{column}' (column {index}): {message}")]
pub struct CsvFieldError {
    pub path: String,
    pub line: u64,
    pub column: String,
    pub index: usize,
    pub message: String,
}

impl CsvFieldError {
    /// The error of field `index` (from 0) of `line`, under the header's names.
    pub fn new(path: &str, line: u64, header: &[String], index: usize, message: String) -> Self {
        CsvFieldError {
            path: path.to_string(),
            line,
            column: header[index].clone(),
            index: index + 1,
            message,
        }
    }
}

/// Which of the two layouts a log was written in.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum LogLayout {
    Published,
    Native,
}

#[derive(Debug, Clone)]
pub struct MeasurementLog {
    pub path: String,
    pub layout: LogLayout,
    pub measurements: Vec<Measurement>,
    /// The line of each measurement in the file (1-based, the header is line 1).
    pub lines: Vec<u64>,
}

impl MeasurementLog {
    /// Reads and validates a log file. Joint counts are checked against the robot later, by
    /// `check_joint_count`, so a log can be read before the robot is known.
    pub fn read(path: &Path) -> Result<Self, LogError> {
        let shown = path.display().to_string();
        let bytes = crate::store::read_file::read_bytes(path).map_err(|source| LogError::Read {
            path: shown.clone(),
            source,
        })?;
        Self::parse(&bytes, &shown)
    }

    /// Parses log text; `path` is only used in messages.
    pub fn parse(bytes: &[u8], path: &str) -> Result<Self, LogError> {
        if bytes.iter().all(|b| b.is_ascii_whitespace()) {
            return Err(LogError::Empty { path: path.into() });
        }
        let mut reader = csv::ReaderBuilder::new()
            .has_headers(true)
            .trim(csv::Trim::All)
            .from_reader(bytes);
        let header: Vec<String> = reader
            .headers()
            .map_err(|e| LogError::Header {
                path: path.into(),
                message: e.to_string(),
            })?
            .iter()
            .map(str::to_string)
            .collect();
        let columns = Columns::from_header(&header, path)?;
        let mut measurements = Vec::new();
        let mut lines = Vec::new();
        for record in reader.records() {
            let record = record.map_err(|e| {
                let line = e.position().map_or(0, |p| p.line());
                LogError::Row {
                    path: path.into(),
                    line,
                    message: csv_error_message(&e),
                }
            })?;
            let line = record.position().map_or(0, |p| p.line());
            if record.iter().all(str::is_empty) {
                continue; // a blank line, e.g. at the end of a hand-edited file
            }
            measurements.push(columns.measurement(&record, &header, line, path)?);
            lines.push(line);
        }
        if measurements.is_empty() {
            return Err(LogError::Content {
                path: path.into(),
                message: "the header is there but no measurement rows follow".into(),
            });
        }
        check_stops(&measurements, &lines, path)?;
        Ok(MeasurementLog {
            path: path.into(),
            layout: columns.layout,
            measurements,
            lines,
        })
    }

    /// Number of joints per row (every row has the same, by construction).
    pub fn joint_count(&self) -> usize {
        self.measurements[0].q_rad.len()
    }

    /// Whether every row carries an orientation.
    pub fn has_orientations(&self) -> bool {
        self.measurements.iter().all(|m| m.rotation.is_some())
    }

    /// Number of distinct robot stops (pose indices).
    pub fn stop_count(&self) -> usize {
        let mut stops: Vec<i64> = self.measurements.iter().map(|m| m.stop).collect();
        stops.sort_unstable();
        stops.dedup();
        stops.len()
    }

    /// The joint columns must match the robot model's joint count.
    pub fn check_joint_count(&self, robot_dof: usize, robot_name: &str) -> Result<(), LogError> {
        let n = self.joint_count();
        if n != robot_dof {
            let names = match self.layout {
                LogLayout::Published => format!("j1..j{n}"),
                LogLayout::Native => format!("q1..q{n}"),
            };
            return Err(LogError::Header {
                path: self.path.clone(),
                message: format!("the log has {n} joint columns ({names}) but robot '{robot_name}' has {robot_dof} joints"),
            });
        }
        Ok(())
    }

    /// A model with `unknowns` parameters needs at least that many scalar equations.
    pub fn check_enough_for(
        &self,
        unknowns: usize,
        equations_per_measurement: usize,
        model: &str,
    ) -> Result<(), LogError> {
        let equations = self.measurements.len() * equations_per_measurement;
        if equations < unknowns {
            return Err(LogError::Content {
                path: self.path.clone(),
                message: format!(
                    "{} measurements give {equations} equations, fewer than the {unknowns} unknowns of the {model} model; record more poses",
                    self.measurements.len()
                ),
            });
        }
        Ok(())
    }
}

/// The measurements of one pose index must be one robot stop (the same joints), and no row may
/// repeat another exactly.
fn check_stops(measurements: &[Measurement], lines: &[u64], path: &str) -> Result<(), LogError> {
    let mut first_of_stop: HashMap<i64, usize> = HashMap::new();
    for (i, m) in measurements.iter().enumerate() {
        let first = *first_of_stop.entry(m.stop).or_insert(i);
        let differ = m
            .q_rad
            .iter()
            .zip(&measurements[first].q_rad)
            .map(|(a, b)| (a - b).abs())
            .fold(0.0, f64::max);
        if differ > STOP_JOINT_TOLERANCE_RAD {
            return Err(LogError::Row {
                path: path.into(),
                line: lines[i],
                message: format!(
                    "pose {}: the joints differ from those of line {} (same pose) by up to {} rad: the measurements of one pose are one robot stop with one joint reading (at most {} rad apart); give each stop its own pose index",
                    m.stop,
                    lines[first],
                    limits::compact(differ),
                    limits::compact(STOP_JOINT_TOLERANCE_RAD)
                ),
            });
        }
    }
    // Repeats: two rows the native log would write alike are one measurement written twice
    // (rows that differ only beyond its precision, or in columns it does not keep, included),
    // so a log reads back as itself once written (`write_native`).
    let with_rotation = native_with_rotation(measurements);
    // Keyed without the orientation (a quaternion from a matrix is the costly part); rows
    // alike in everything else are compared with it.
    let mut alike: std::collections::HashMap<Vec<i64>, Vec<usize>> =
        std::collections::HashMap::with_capacity(measurements.len());
    for (i, m) in measurements.iter().enumerate() {
        let rows = alike.entry(native_values(m, false)).or_default();
        let earlier = match (with_rotation, rows.first()) {
            (_, None) => None,
            (false, Some(&e)) => Some(e),
            (true, Some(_)) => {
                let full = native_values(m, true);
                rows.iter()
                    .copied()
                    .find(|&e| native_values(&measurements[e], true) == full)
            }
        };
        if let Some(earlier) = earlier {
            return Err(LogError::Row {
                path: path.into(),
                line: lines[i],
                message: format!(
                    "repeats line {} (the same to 1e-6 mm and 1e-12, as a native log keeps it): one measurement written twice would count twice; remove the copy",
                    lines[earlier]
                ),
            });
        }
        rows.push(i);
    }
    Ok(())
}

fn csv_error_message(e: &csv::Error) -> String {
    match e.kind() {
        csv::ErrorKind::UnequalLengths {
            expected_len, len, ..
        } => {
            format!("{len} fields where the header has {expected_len}")
        }
        csv::ErrorKind::Utf8 { .. } => "not valid UTF-8 text".into(),
        _ => e.to_string(),
    }
}

/// Column indices of one layout, found from the header.
struct Columns {
    layout: LogLayout,
    pose: usize,
    position: [usize; 3],
    /// metres (published) or millimetres (native) to mm
    position_scale: f64,
    orientation: Orientation,
    joints: Vec<usize>,
}

enum Orientation {
    None,
    EulerXyz([usize; 3]),
    Quaternion([usize; 4]),
}

impl Columns {
    fn from_header(header: &[String], path: &str) -> Result<Self, LogError> {
        let find = |name: &str| header.iter().position(|h| h == name);
        let require = |name: &str, layout: &str| {
            find(name).ok_or_else(|| LogError::Header {
                path: path.into(),
                message: format!("missing column '{name}' of the {layout} layout"),
            })
        };
        let joint_columns = |prefix: &str| -> Vec<usize> {
            let mut cols = Vec::new();
            while let Some(i) = find(&format!("{prefix}{}", cols.len() + 1)) {
                cols.push(i);
            }
            cols
        };
        if find("nextPos").is_some() || find("x").is_some() {
            let layout = "published (nextPos,x,y,z,alfa,beta,gama,...,j1..jN)";
            let joints = joint_columns("j");
            if joints.is_empty() {
                return Err(LogError::Header {
                    path: path.into(),
                    message: format!("missing column 'j1' of the {layout} layout"),
                });
            }
            return Ok(Columns {
                layout: LogLayout::Published,
                pose: require("nextPos", layout)?,
                position: [
                    require("x", layout)?,
                    require("y", layout)?,
                    require("z", layout)?,
                ],
                position_scale: 1000.0,
                orientation: Orientation::EulerXyz([
                    require("alfa", layout)?,
                    require("beta", layout)?,
                    require("gama", layout)?,
                ]),
                joints,
            });
        }
        if find("pose").is_some() || find("x_mm").is_some() {
            let layout = "native (pose,x_mm,y_mm,z_mm,[qw,qx,qy,qz,]q1..qN)";
            let joints = joint_columns("q");
            if joints.is_empty() {
                return Err(LogError::Header {
                    path: path.into(),
                    message: format!("missing column 'q1' of the {layout} layout"),
                });
            }
            let quaternion_names = ["qw", "qx", "qy", "qz"];
            let present: Vec<_> = quaternion_names.iter().map(|n| find(n)).collect();
            let orientation = match present.iter().filter(|p| p.is_some()).count() {
                0 => Orientation::None,
                4 => Orientation::Quaternion([
                    present[0].unwrap(),
                    present[1].unwrap(),
                    present[2].unwrap(),
                    present[3].unwrap(),
                ]),
                _ => {
                    let missing: Vec<_> = quaternion_names
                        .iter()
                        .zip(&present)
                        .filter(|(_, p)| p.is_none())
                        .map(|(n, _)| *n)
                        .collect();
                    return Err(LogError::Header {
                        path: path.into(),
                        message: format!(
                            "orientation columns are incomplete: missing {}",
                            missing.join(", ")
                        ),
                    });
                }
            };
            return Ok(Columns {
                layout: LogLayout::Native,
                pose: require("pose", layout)?,
                position: [
                    require("x_mm", layout)?,
                    require("y_mm", layout)?,
                    require("z_mm", layout)?,
                ],
                position_scale: 1.0,
                orientation,
                joints,
            });
        }
        Err(LogError::Header {
            path: path.into(),
            message: format!(
                "found columns [{}]; expected the native layout (pose,x_mm,y_mm,z_mm,[qw,qx,qy,qz,]q1..qN) or the published one (nextPos,x,y,z,alfa,beta,gama,...,j1..jN)",
                header.join(",")
            ),
        })
    }

    fn measurement(
        &self,
        record: &csv::StringRecord,
        header: &[String],
        line: u64,
        path: &str,
    ) -> Result<Measurement, LogError> {
        let field_error = |index: usize, message: String| {
            LogError::Field(CsvFieldError::new(path, line, header, index, message))
        };
        let number = |index: usize| -> Result<f64, LogError> {
            let field_error = |message: String| field_error(index, message);
            let text = record
                .get(index)
                .ok_or_else(|| field_error("missing value".into()))?;
            if text.is_empty() {
                return Err(field_error("empty value".into()));
            }
            let value: f64 = text
                .parse()
                .map_err(|_| field_error(format!("'{text}' is not a number")))?;
            if !value.is_finite() {
                return Err(field_error(format!("'{text}' is not a finite number")));
            }
            Ok(value)
        };
        // A number within the limits of a cell (`check` says which, with the likely mistake).
        let checked = |index: usize, check: fn(f64) -> Result<f64, OutOfRange>| {
            let value = number(index)?;
            check(value).map_err(|e| field_error(index, e.to_string()))
        };
        let pose_value = number(self.pose)?;
        if pose_value.fract() != 0.0 || !(0.0..=MAX_POSE_INDEX).contains(&pose_value) {
            return Err(field_error(
                self.pose,
                format!(
                    "pose index {} is not a whole number from 0 to {}",
                    limits::compact(pose_value),
                    MAX_POSE_INDEX as u64
                ),
            ));
        }
        let position_check = match self.layout {
            LogLayout::Published => limits::position_m,
            LogLayout::Native => limits::position_mm,
        };
        let position_mm = Vector3::new(
            checked(self.position[0], position_check)?,
            checked(self.position[1], position_check)?,
            checked(self.position[2], position_check)?,
        ) * self.position_scale;
        let rotation = match &self.orientation {
            Orientation::None => None,
            Orientation::EulerXyz(c) => Some(rotation_from_euler_xyz_intrinsic(
                checked(c[0], angle_rad)?,
                checked(c[1], angle_rad)?,
                checked(c[2], angle_rad)?,
            )),
            Orientation::Quaternion(c) => {
                let (w, x, y, z) = (number(c[0])?, number(c[1])?, number(c[2])?, number(c[3])?);
                Some(
                    rotation_from_quaternion_wxyz(w, x, y, z).ok_or_else(|| LogError::Row {
                        path: path.into(),
                        line,
                        message: format!(
                            "quaternion (qw, qx, qy, qz) = ({}, {}, {}, {}) has norm {}; a unit quaternion's is 1 (0.99 to 1.01 is accepted and normalised)",
                            limits::compact(w),
                            limits::compact(x),
                            limits::compact(y),
                            limits::compact(z),
                            limits::compact((w * w + x * x + y * y + z * z).sqrt())
                        ),
                    })?,
                )
            }
        };
        let q_rad = self
            .joints
            .iter()
            .map(|&i| checked(i, limits::joint_rad))
            .collect::<Result<Vec<_>, _>>()?;
        Ok(Measurement {
            stop: pose_value as i64,
            position_mm,
            rotation,
            q_rad,
        })
    }
}

/// An orientation angle in rad, within two turns either way.
fn angle_rad(value: f64) -> Result<f64, OutOfRange> {
    limits::finite_in(value, -limits::JOINT_LIMIT_RAD, limits::JOINT_LIMIT_RAD).map_err(|e| {
        OutOfRange {
            hint: Some("beyond two turns: an angle in degrees where radians are expected?"),
            ..e
        }
    })
}

/// Writes a log in the native layout (with orientations when every measurement has one).
pub fn write_native(measurements: &[Measurement]) -> String {
    use std::fmt::Write;
    let joints = measurements.first().map_or(0, |m| m.q_rad.len());
    let with_rotation = native_with_rotation(measurements);
    let mut out = String::from("pose,x_mm,y_mm,z_mm");
    if with_rotation {
        out.push_str(",qw,qx,qy,qz");
    }
    for j in 1..=joints {
        let _ = write!(out, ",q{j}");
    }
    out.push('\n');
    for m in measurements {
        native_row(m, with_rotation, &mut out);
        out.push('\n');
    }
    out
}

/// Whether a native log of these measurements has the orientation columns: when every row has
/// an orientation.
fn native_with_rotation(measurements: &[Measurement]) -> bool {
    measurements.iter().all(|m| m.rotation.is_some())
}

/// Decimal places of a native log: positions (mm), then quaternions and joints.
const POSITION_DECIMALS: u32 = 6;
const ANGLE_DECIMALS: u32 = 12;

/// A row of a native log as the integers it writes: the stop, the position in 1e-6 mm, the
/// quaternion (w, x, y, z) and the joints in 1e-12. Two rows are written alike exactly when
/// these are equal (the text is made from them), which is what a repeat is.
fn native_values(m: &Measurement, with_rotation: bool) -> Vec<i64> {
    let fixed = |v: f64, decimals: u32| (v * 10f64.powi(decimals as i32)).round() as i64;
    let mut values = Vec::with_capacity(8 + m.q_rad.len());
    values.push(m.stop as i64);
    values.extend(m.position_mm.iter().map(|v| fixed(*v, POSITION_DECIMALS)));
    if let (true, Some(r)) = (with_rotation, m.rotation) {
        let q = nalgebra::UnitQuaternion::from_matrix(&r);
        values.extend([q.w, q.i, q.j, q.k].map(|v| fixed(v, ANGLE_DECIMALS)));
    }
    values.extend(m.q_rad.iter().map(|v| fixed(*v, ANGLE_DECIMALS)));
    values
}

/// One row of a native log, without its newline (see [`native_values`]).
fn native_row(m: &Measurement, with_rotation: bool, out: &mut String) {
    use std::fmt::Write;
    let values = native_values(m, with_rotation);
    let decimal = |out: &mut String, n: i64, decimals: u32| {
        let unit = 10u64.pow(decimals);
        let sign = if n < 0 { "-" } else { "" };
        let a = n.unsigned_abs();
        let _ = write!(
            out,
            ",{sign}{}.{:0width$}",
            a / unit,
            a % unit,
            width = decimals as usize
        );
    };
    let _ = write!(out, "{}", values[0]);
    for (k, v) in values[1..].iter().enumerate() {
        decimal(
            out,
            *v,
            if k < 3 {
                POSITION_DECIMALS
            } else {
                ANGLE_DECIMALS
            },
        );
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn native_roundtrip_keeps_values() {
        let text = "pose,x_mm,y_mm,z_mm,qw,qx,qy,qz,q1,q2\n0,1.5,2,3,1,0,0,0,0.1,0.2\n1,4,5,6,0,1,0,0,0.3,0.4\n";
        let log = MeasurementLog::parse(text.as_bytes(), "t.csv").unwrap();
        assert_eq!(log.layout, LogLayout::Native);
        assert_eq!(log.measurements.len(), 2);
        assert_eq!(log.lines, [2, 3]);
        let again =
            MeasurementLog::parse(write_native(&log.measurements).as_bytes(), "u.csv").unwrap();
        for (a, b) in log.measurements.iter().zip(&again.measurements) {
            assert!((a.position_mm - b.position_mm).norm() < 1e-6);
            assert!((a.rotation.unwrap() - b.rotation.unwrap()).norm() < 1e-9);
        }
    }

    #[test]
    fn values_outside_a_cell_name_the_likely_unit_mistake() {
        let err = |text: &str| {
            MeasurementLog::parse(text.as_bytes(), "t.csv")
                .unwrap_err()
                .to_string()
        };
        let e = err("nextPos,x,y,z,alfa,beta,gama,j1\n0,431.2,0.1,0.1,0,0,0,0.5\n");
        assert!(
            e.starts_with("t.csv:2: column 'x' (column 2): 431.2 is outside -100..=100")
                && e.contains("millimetres in a column that expects metres"),
            "{e}"
        );
        let e = err("pose,x_mm,y_mm,z_mm,q1\n0,1,2,1e308,0.5\n");
        assert!(
            e.contains("column 'z_mm'") && e.contains("1.000e308 is outside"),
            "{e}"
        );
        let e = err("pose,x_mm,y_mm,z_mm,q1\n0,1,2,3,90\n");
        assert!(e.contains("column 'q1'") && e.contains("degrees"), "{e}");
        let e = err("nextPos,x,y,z,alfa,beta,gama,j1\n0,0.4,0.1,0.1,0,180,0,0.5\n");
        assert!(e.contains("column 'beta'") && e.contains("degrees"), "{e}");
        for pose in ["-1", "1.5", "1e300"] {
            let e = err(&format!("pose,x_mm,y_mm,z_mm,q1\n{pose},1,2,3,0.5\n"));
            assert!(
                e.contains("column 'pose'")
                    && e.contains("not a whole number from 0 to 1000000000"),
                "{e}"
            );
        }
        // The limits themselves are accepted: 0, 100 m, two turns.
        MeasurementLog::parse(
            b"pose,x_mm,y_mm,z_mm,q1\n0,100000,-100000,0,12.566\n",
            "t.csv",
        )
        .unwrap();
    }

    /// Spreadsheet programs start UTF-8 files with a byte-order mark (the csv reader drops it).
    #[test]
    fn a_byte_order_mark_is_not_part_of_the_header() {
        let log = MeasurementLog::parse(
            "\u{feff}pose,x_mm,y_mm,z_mm,q1\n0,1,2,3,0.5\n".as_bytes(),
            "t.csv",
        )
        .unwrap();
        assert_eq!(log.layout, LogLayout::Native);
    }

    #[test]
    fn one_pose_is_one_stop_and_no_row_counts_twice() {
        let e = MeasurementLog::parse(
            b"pose,x_mm,y_mm,z_mm,q1\n0,1,2,3,0.5\n0,1,2,4,0.5000001\n0,1,2,5,0.7\n",
            "t.csv",
        )
        .unwrap_err()
        .to_string();
        assert!(
            e.starts_with("t.csv:4: pose 0: the joints differ from those of line 2")
                && e.contains("0.2 rad"),
            "{e}"
        );
        let e = MeasurementLog::parse(
            b"pose,x_mm,y_mm,z_mm,q1\n0,1,2,3,0.5\n1,1,2,3,0.6\n0,1,2,3,0.5\n",
            "t.csv",
        )
        .unwrap_err()
        .to_string();
        assert!(
            e.starts_with("t.csv:4: repeats line 2 (the same to 1e-6 mm"),
            "{e}"
        );
        let log = MeasurementLog::parse(
            b"pose,x_mm,y_mm,z_mm,q1\n0,1,2,3,0.5\n0,1,2,3.1,0.5\n1,1,2,3,0.6\n",
            "t.csv",
        )
        .unwrap();
        assert_eq!(log.stop_count(), 2);
    }

    #[test]
    fn errors_name_line_and_column() {
        let err = MeasurementLog::parse(
            b"pose,x_mm,y_mm,z_mm,q1\n0,1,2,3,0.5\n1,1,abc,3,0.5\n",
            "t.csv",
        )
        .unwrap_err()
        .to_string();
        assert_eq!(
            err,
            "t.csv:3: column 'y_mm' (column 3): 'abc' is not a number"
        );
        let err = MeasurementLog::parse(b"pose,x_mm,y_mm,z_mm,q1\n0,1,NaN,3,0.5\n", "t.csv")
            .unwrap_err()
            .to_string();
        assert!(
            err.contains("t.csv:2: column 'y_mm'") && err.contains("not a finite number"),
            "{err}"
        );
        let err = MeasurementLog::parse(b"pose,x_mm,z_mm,q1\n", "t.csv")
            .unwrap_err()
            .to_string();
        assert!(err.contains("missing column 'y_mm'"), "{err}");
        let err = MeasurementLog::parse(b"", "t.csv").unwrap_err().to_string();
        assert!(err.contains("empty"), "{err}");
        let err = MeasurementLog::parse(b"pose,x_mm,y_mm,z_mm,q1\n0,1,2\n", "t.csv")
            .unwrap_err()
            .to_string();
        assert!(
            err.starts_with("t.csv:2:") && err.contains("3 fields where the header has 5"),
            "{err}"
        );
    }
}
