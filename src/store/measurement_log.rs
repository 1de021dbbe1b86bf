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
            .from_reader(bytes);
        let header: Vec<String> = reader
            .byte_headers()
            .map_err(|e| LogError::Header {
                path: path.into(),
                message: csv_error_message(&e),
            })?
            .iter()
            .map(|name| {
                std::str::from_utf8(name.trim_ascii())
                    .map(str::to_string)
                    .map_err(|_| LogError::Header {
                        path: path.into(),
                        message: "not valid UTF-8 text".into(),
                    })
            })
            .collect::<Result<_, _>>()?;
        let columns = Columns::from_header(&header, path)?;
        let body_start = reader.position().byte() as usize;
        let first_line = reader.position().line();
        let rows = Rows {
            columns: &columns,
            header: &header,
            path,
        };
        let (measurements, lines) =
            rows.parse_body(&bytes[body_start.min(bytes.len())..], first_line)?;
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

/// Logs of more bytes than this are parsed on several threads (a 7500-row published log is
/// 3.5 MB; below about 1000 rows a thread costs more than it saves).
const PARALLEL_PARSE_MIN_BYTES: usize = 256 * 1024;
/// At most this many parse threads.
const MAX_PARSE_THREADS: usize = 4;

/// The rows after the header, read against its columns.
struct Rows<'a> {
    columns: &'a Columns,
    header: &'a [String],
    path: &'a str,
}

type ParsedRows = (Vec<Measurement>, Vec<u64>);

impl Rows<'_> {
    /// The measurements of `body` (the file after its header line; its first line is line
    /// `first_line` of the file) and their lines. A log without quotes is read line by line,
    /// split at commas (a row is then one line, and nothing a CSV reader does is left out:
    /// the csv crate's reader took two thirds of a 7500-row parse), and a large one is cut at
    /// line ends into a part per thread; the first error in file order is the one reported,
    /// as a single pass would. Anything else goes through the csv crate's reader.
    fn parse_body(&self, body: &[u8], first_line: u64) -> Result<ParsedRows, LogError> {
        // No quotes, and line ends of \n or \r\n only (a lone \r ends a line too, for a CSV
        // reader).
        let plain = memchr::memchr(b'"', body).is_none()
            && memchr::memchr_iter(b'\r', body).all(|i| body.get(i + 1) == Some(&b'\n'));
        if !plain {
            return self.parse_with_reader(body, first_line);
        }
        let threads = std::thread::available_parallelism()
            .map_or(1, |n| n.get())
            .min(MAX_PARSE_THREADS)
            .min(body.len() / PARALLEL_PARSE_MIN_BYTES)
            .max(1);
        let mut parts: Vec<(&[u8], u64)> = Vec::with_capacity(threads);
        let (mut start, mut line) = (0, first_line);
        for k in 1..=threads {
            let target = (body.len() * k / threads).max(start);
            let end = match memchr::memchr(b'\n', &body[target..]) {
                Some(i) if k < threads => target + i + 1,
                _ => body.len(),
            };
            if end > start {
                parts.push((&body[start..end], line));
                line += memchr::memchr_iter(b'\n', &body[start..end]).count() as u64;
            }
            start = end;
        }
        if parts.len() < 2 {
            return self.parse_lines(body, first_line);
        }
        let results: Vec<Result<ParsedRows, LogError>> = std::thread::scope(|scope| {
            let handles: Vec<_> = parts
                .iter()
                .map(|&(part, line)| scope.spawn(move || self.parse_lines(part, line)))
                .collect();
            handles
                .into_iter()
                .map(|h| {
                    h.join()
                        .unwrap_or_else(|panic| std::panic::resume_unwind(panic))
                })
                .collect()
        });
        let mut results = results.into_iter();
        let (mut measurements, mut lines) = results.next().expect("two parts or more")?;
        let rest: Vec<ParsedRows> = results.collect::<Result<_, _>>()?;
        let total: usize = rest.iter().map(|(m, _)| m.len()).sum();
        measurements.reserve_exact(total);
        lines.reserve_exact(total);
        for (m, l) in rest {
            measurements.extend(m);
            lines.extend(l);
        }
        Ok((measurements, lines))
    }

    /// Rows without quotes, one per line (`\n` or `\r\n`), fields split at commas.
    fn parse_lines(&self, part: &[u8], first_line: u64) -> Result<ParsedRows, LogError> {
        let mut rows = self.collector();
        let line_count = memchr::memchr_iter(b'\n', part).count() + 1;
        rows.measurements.reserve_exact(line_count);
        rows.lines.reserve_exact(line_count);
        let mut fields: Vec<&str> = Vec::with_capacity(self.header.len());
        let (mut start, mut line) = (0, first_line);
        while start < part.len() {
            let end = memchr::memchr(b'\n', &part[start..]).map_or(part.len(), |i| start + i);
            let bytes = &part[start..end];
            let bytes = bytes.strip_suffix(b"\r").unwrap_or(bytes);
            // An empty line is no record, for a CSV reader too.
            if !bytes.is_empty() {
                // Text once per line, as the csv crate's `StringRecord` checks a record.
                let text = std::str::from_utf8(bytes).map_err(|_| LogError::Row {
                    path: self.path.into(),
                    line,
                    message: "not valid UTF-8 text".into(),
                })?;
                fields.clear();
                let mut field_start = 0;
                for comma in memchr::memchr_iter(b',', bytes) {
                    fields.push(&text[field_start..comma]);
                    field_start = comma + 1;
                }
                fields.push(&text[field_start..]);
                rows.row(&fields, line)?;
            }
            (start, line) = (end + 1, line + 1);
        }
        Ok(rows.done())
    }

    /// Any rows, through the csv crate's reader (quoted fields, lone \r line ends).
    fn parse_with_reader(&self, part: &[u8], first_line: u64) -> Result<ParsedRows, LogError> {
        let path = self.path;
        let mut reader = csv::ReaderBuilder::new()
            .has_headers(false)
            .flexible(true)
            .from_reader(part);
        let mut rows = self.collector();
        let mut record = csv::StringRecord::new();
        loop {
            let more = reader.read_record(&mut record).map_err(|e| {
                let line = e.position().map_or(0, |p| p.line() + first_line - 1);
                LogError::Row {
                    path: path.into(),
                    line,
                    message: csv_error_message(&e),
                }
            })?;
            if !more {
                break;
            }
            let line = record.position().map_or(0, |p| p.line() + first_line - 1);
            let fields: Vec<&str> = record.iter().collect();
            rows.row(&fields, line)?;
        }
        Ok(rows.done())
    }

    fn collector(&self) -> RowCollector<'_> {
        RowCollector {
            rows: self,
            measurements: Vec::new(),
            lines: Vec::new(),
        }
    }
}

/// The measurements of one part of the rows, as they are read.
struct RowCollector<'a> {
    rows: &'a Rows<'a>,
    measurements: Vec<Measurement>,
    lines: Vec<u64>,
}

impl RowCollector<'_> {
    /// One record's fields, at `line` of the file: as many as the header's, and a record of
    /// empty fields is a blank line.
    fn row(&mut self, fields: &[&str], line: u64) -> Result<(), LogError> {
        let Rows {
            columns,
            header,
            path,
        } = *self.rows;
        if fields.len() != header.len() {
            return Err(LogError::Row {
                path: path.into(),
                line,
                message: format!(
                    "{} fields where the header has {}",
                    fields.len(),
                    header.len()
                ),
            });
        }
        if fields.iter().all(|field| field.trim_ascii().is_empty()) {
            return Ok(()); // a blank line, e.g. at the end of a hand-edited file
        }
        self.measurements
            .push(columns.measurement(fields, header, line, path)?);
        self.lines.push(line);
        Ok(())
    }

    fn done(self) -> ParsedRows {
        (self.measurements, self.lines)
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
    // Rows sorted by a hash of those values without the orientation (no allocation per row,
    // and a quaternion from a matrix is the costly part); rows alike in it compared in full.
    let mut keyed: Vec<(u64, usize)> = measurements
        .iter()
        .enumerate()
        .map(|(i, m)| (native_hash_without_rotation(m), i))
        .collect();
    keyed.sort_unstable();
    // The first row (in file order) that repeats an earlier one, and the earliest it repeats.
    let mut first_repeat: Option<(usize, usize)> = None;
    for alike in keyed.chunk_by(|a, b| a.0 == b.0).filter(|g| g.len() > 1) {
        for (k, &(_, row)) in alike.iter().enumerate().skip(1) {
            if first_repeat.is_some_and(|(r, _)| r < row) {
                break;
            }
            let values = native_values(&measurements[row], with_rotation);
            let earlier = alike[..k]
                .iter()
                .map(|&(_, e)| e)
                .find(|&e| native_values(&measurements[e], with_rotation) == values);
            if let Some(earlier) = earlier {
                first_repeat = Some((row, earlier));
                break;
            }
        }
    }
    if let Some((row, earlier)) = first_repeat {
        return Err(LogError::Row {
            path: path.into(),
            line: lines[row],
            message: format!(
                "repeats line {} (the same to 1e-6 mm and 1e-12, as a native log keeps it): one measurement written twice would count twice; remove the copy",
                lines[earlier]
            ),
        });
    }
    Ok(())
}

/// A hash of [`native_values`] without the orientation.
/// A multiply-rotate mix, not a keyed hash: rows equal in it are compared in full, so its only
/// job is to keep different rows apart, fast.
fn native_hash_without_rotation(m: &Measurement) -> u64 {
    let mut hash = 0u64;
    for_each_native_value(m, false, |v| {
        hash = (hash.rotate_left(5) ^ v as u64).wrapping_mul(0x517c_c1b7_2722_0a95);
    });
    hash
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
        record: &[&str],
        header: &[String],
        line: u64,
        path: &str,
    ) -> Result<Measurement, LogError> {
        let field_error = |index: usize, message: String| {
            LogError::Field(CsvFieldError::new(path, line, header, index, message))
        };
        let number = |index: usize| -> Result<f64, LogError> {
            let field_error = |message: String| field_error(index, message);
            let field = *record
                .get(index)
                .ok_or_else(|| field_error("missing value".into()))?;
            let text = field.trim_ascii();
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
    let mut values = Vec::with_capacity(8 + m.q_rad.len());
    for_each_native_value(m, with_rotation, |v| values.push(v));
    values
}

/// [`native_values`] one by one, in their order.
fn for_each_native_value(m: &Measurement, with_rotation: bool, mut value: impl FnMut(i64)) {
    let fixed = |v: f64, decimals: u32| (v * 10f64.powi(decimals as i32)).round() as i64;
    value(m.stop);
    for v in m.position_mm.iter() {
        value(fixed(*v, POSITION_DECIMALS));
    }
    if let (true, Some(r)) = (with_rotation, m.rotation) {
        let q = nalgebra::UnitQuaternion::from_matrix(&r);
        for v in [q.w, q.i, q.j, q.k] {
            value(fixed(v, ANGLE_DECIMALS));
        }
    }
    for v in &m.q_rad {
        value(fixed(*v, ANGLE_DECIMALS));
    }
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

    /// A native log of `rows` rows (4 measurements per stop), `\r\n` line ends when asked.
    fn native_log(rows: usize, crlf: bool) -> String {
        let end = if crlf { "\r\n" } else { "\n" };
        let mut text = format!("\u{feff}pose,x_mm,y_mm,z_mm,q1,q2{end}");
        for i in 0..rows {
            let stop = i / 4;
            text.push_str(&format!(
                "{stop}, {}.25 ,{}.5,-{}.125,{},0.{}{end}",
                100 + i,
                i % 97,
                i % 13,
                (stop % 50) as f64 * 0.01,
                stop % 10
            ));
            if i % 1000 == 999 {
                text.push_str(end); // a blank line now and then
            }
        }
        text
    }

    #[test]
    fn a_large_log_reads_the_same_split_at_lines_on_threads_and_through_the_csv_reader() {
        // 20000 rows (about 700 KB): parsed in parts on threads where there are cores.
        for crlf in [false, true] {
            let text = native_log(20_000, crlf);
            assert!(text.len() > 2 * PARALLEL_PARSE_MIN_BYTES);
            let plain = MeasurementLog::parse(text.as_bytes(), "t.csv").unwrap();
            // A quoted header name sends the whole file through the csv crate's reader.
            let quoted = text.replacen("q2", "\"q2\"", 1);
            let read = MeasurementLog::parse(quoted.as_bytes(), "t.csv").unwrap();
            assert_eq!(plain.measurements.len(), 20_000);
            assert_eq!(plain.lines, read.lines);
            assert_eq!(plain.lines[1000], 1003, "the blank line counts as a line");
            for (a, b) in plain.measurements.iter().zip(&read.measurements) {
                assert_eq!(
                    (a.stop, a.position_mm, &a.q_rad),
                    (b.stop, b.position_mm, &b.q_rad)
                );
            }
            // The first error in file order, from whichever part holds it, with its line.
            let mut lines: Vec<&str> = text.split_inclusive('\n').collect();
            let bad_late = lines[15_000].replacen(",0.", ",x0.", 1);
            let short_early = "7,1,2\n".to_string();
            lines[15_000] = &bad_late;
            let broken: String = lines.concat();
            let e = MeasurementLog::parse(broken.as_bytes(), "t.csv")
                .unwrap_err()
                .to_string();
            assert!(
                e.starts_with("t.csv:15001: column 'q1' (column 5): 'x0."),
                "{e}"
            );
            lines[5_000] = &short_early;
            let broken: String = lines.concat();
            for t in [broken.clone(), broken.replacen("q2", "\"q2\"", 1)] {
                let e = MeasurementLog::parse(t.as_bytes(), "t.csv")
                    .unwrap_err()
                    .to_string();
                assert_eq!(e, "t.csv:5001: 3 fields where the header has 6", "{e}");
            }
        }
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
