//! Replays a recorded joint feed from a CSV file, so the measurement protocol can be run and
//! tested without a robot.
//!
//! Format: a header is required, `ts,q1,...,qN` or `ts,q1,...,qN,qd1,...,qdN` (seconds, rad,
//! rad/s; the same N for both), then one sample per line with strictly increasing `ts`.
//! Spaces around fields are allowed. The whole file is read and checked up front: every bad
//! input is a [`JointError`] naming the file, the line and the column. Every number goes through
//! `crate::limits` (`ts` in 0..=1e10 s, joints within two turns, speeds within 100 rad/s), and
//! [`ReplaySource::open_with_max_gap`] also refuses a gap between two lines longer than the
//! joint timeout: a recording is played on its own clock, so a gap of an hour would otherwise
//! mean an hour of frames (and `ts = 1e300` forever).
//!
//! Owns: reading and validating the file. The source is finite (`Ended` after the last line)
//! and never waits: the samples carry their own time, so a replay runs as fast as its
//! consumer.

use std::collections::VecDeque;
use std::path::Path;
use std::time::Duration;

use super::{JointError, JointSample, JointSource, NextSample};
use crate::limits::{self, compact};
use crate::store::measurement_log::CsvFieldError;

/// A recording being replayed.
#[derive(Debug, Clone)]
pub struct ReplaySource {
    path: String,
    joints: usize,
    samples: VecDeque<JointSample>,
}

impl ReplaySource {
    /// Reads and checks the whole file.
    pub fn open(path: &Path) -> Result<Self, JointError> {
        Self::open_checked(path, None)
    }

    /// Reads and checks the whole file, refusing a gap between two consecutive samples longer
    /// than `max_gap_s` (the joint timeout), naming the line after the gap.
    pub fn open_with_max_gap(path: &Path, max_gap_s: f64) -> Result<Self, JointError> {
        Self::open_checked(path, Some(max_gap_s))
    }

    fn open_checked(path: &Path, max_gap_s: Option<f64>) -> Result<Self, JointError> {
        let label = path.display().to_string();
        let bytes =
            crate::store::read_file::read_bytes(path).map_err(|source| JointError::ReplayRead {
                path: label.clone(),
                source,
            })?;
        Self::parse_checked(&bytes, &label, max_gap_s)
    }

    /// Parses CSV text; `path` is only used in error messages.
    pub fn parse(bytes: &[u8], path: &str) -> Result<Self, JointError> {
        Self::parse_checked(bytes, path, None)
    }

    /// [`ReplaySource::parse`], refusing gaps longer than `max_gap_s` when given.
    pub fn parse_checked(
        bytes: &[u8],
        path: &str,
        max_gap_s: Option<f64>,
    ) -> Result<Self, JointError> {
        let header_err = |message: String| JointError::ReplayHeader {
            path: path.to_string(),
            message,
        };
        if bytes.iter().all(u8::is_ascii_whitespace) {
            return Err(header_err(
                "the file is empty; a joint recording starts with a header line `ts,q1,...,qN` \
                 (optionally followed by `qd1,...,qdN`)"
                    .into(),
            ));
        }
        let mut reader = csv::ReaderBuilder::new()
            .has_headers(false)
            .flexible(true)
            .trim(csv::Trim::All)
            .from_reader(bytes);
        let mut records = reader.records();

        let header = match records.next() {
            Some(Ok(h)) => h,
            Some(Err(e)) => return Err(header_err(csv_message(&e))),
            None => return Err(header_err("the file has no header line".into())),
        };
        let names: Vec<String> = header.iter().map(str::to_string).collect();
        let (joints, with_qd) = check_header(&names).map_err(header_err)?;

        let mut samples = VecDeque::new();
        let mut prev_ts: Option<f64> = None;
        for rec in records {
            let rec = rec.map_err(|e| JointError::ReplayRow {
                path: path.to_string(),
                line: e.position().map(|p| p.line()).unwrap_or(0),
                message: csv_message(&e),
            })?;
            let line = rec.position().map(|p| p.line()).unwrap_or(0);
            // A blank line is nothing; the csv reader yields it as one empty field.
            if rec.len() == 1 && rec[0].is_empty() {
                continue;
            }
            if rec.len() != names.len() {
                return Err(JointError::ReplayRow {
                    path: path.to_string(),
                    line,
                    message: format!(
                        "the line has {} fields; the header has {} ({})",
                        rec.len(),
                        names.len(),
                        names.join(",")
                    ),
                });
            }
            let field_err = |index: usize, message: String| {
                JointError::ReplayField(CsvFieldError::new(path, line, &names, index, message))
            };
            let mut values = Vec::with_capacity(rec.len());
            for (i, field) in rec.iter().enumerate() {
                let v: f64 = field
                    .parse()
                    .map_err(|_| field_err(i, format!("'{field}' is not a number")))?;
                if !v.is_finite() {
                    return Err(field_err(i, format!("'{field}' is not a finite number")));
                }
                let checked = if i == 0 {
                    limits::time_s(v)
                } else if i <= joints {
                    limits::joint_rad(v)
                } else {
                    limits::joint_speed_rad_s(v)
                };
                checked.map_err(|e| field_err(i, e.to_string()))?;
                values.push(v);
            }
            let ts_s = values[0];
            if let Some(p) = prev_ts {
                if ts_s <= p {
                    return Err(field_err(
                        0,
                        format!(
                            "ts {} is not after the previous line's {}; time must increase",
                            compact(ts_s),
                            compact(p)
                        ),
                    ));
                }
                if let Some(max) = max_gap_s {
                    if ts_s - p > max {
                        return Err(field_err(
                            0,
                            format!(
                                "ts {} is {} s after the previous line's {}, more than the \
                                 joint timeout of {} s: the recording has a gap (split the file \
                                 there, or raise the timeout)",
                                compact(ts_s),
                                compact(ts_s - p),
                                compact(p),
                                compact(max)
                            ),
                        ));
                    }
                }
            }
            prev_ts = Some(ts_s);
            samples.push_back(JointSample {
                ts_s,
                q_rad: values[1..=joints].to_vec(),
                qd_rad_s: with_qd.then(|| values[joints + 1..].to_vec()),
            });
        }
        if samples.is_empty() {
            return Err(JointError::ReplayRow {
                path: path.to_string(),
                line: 2,
                message: "no samples after the header".into(),
            });
        }
        Ok(ReplaySource {
            path: path.to_string(),
            joints,
            samples,
        })
    }

    /// The file the samples came from.
    pub fn path(&self) -> &str {
        &self.path
    }

    /// Joints per sample.
    pub fn joints(&self) -> usize {
        self.joints
    }

    /// Samples not yet replayed.
    pub fn remaining(&self) -> usize {
        self.samples.len()
    }
}

impl JointSource for ReplaySource {
    /// Never waits and never times out: the next line, or `Ended`.
    fn next_sample(&mut self, _timeout: Duration) -> Result<NextSample, JointError> {
        Ok(match self.samples.pop_front() {
            Some(s) => NextSample::Sample(s),
            None => NextSample::Ended,
        })
    }
}

/// Joint count and whether velocities are present, or what is wrong with the header.
fn check_header(names: &[String]) -> Result<(usize, bool), String> {
    let expected_hint = "expected `ts,q1,...,qN` or `ts,q1,...,qN,qd1,...,qdN`";
    if names.first().map(String::as_str) != Some("ts") {
        return Err(format!(
            "column 1 is '{}', it must be 'ts' (seconds); {expected_hint}",
            names.first().map(String::as_str).unwrap_or("")
        ));
    }
    let joints = names[1..]
        .iter()
        .take_while(|n| n.starts_with("q") && !n.starts_with("qd"))
        .count();
    if joints == 0 {
        return Err(format!("no joint columns after 'ts'; {expected_hint}"));
    }
    let rest = names.len() - 1 - joints;
    let with_qd = match rest {
        0 => false,
        r if r == joints => true,
        r => {
            return Err(format!(
                "{joints} joint position columns but {r} further columns; velocities need \
                 exactly one qdI column per joint; {expected_hint}"
            ))
        }
    };
    for (i, name) in names.iter().enumerate().skip(1) {
        let want = if i <= joints {
            format!("q{i}")
        } else {
            format!("qd{}", i - joints)
        };
        if *name != want {
            return Err(format!(
                "column {} is '{name}', expected '{want}'; {expected_hint}",
                i + 1
            ));
        }
    }
    Ok((joints, with_qd))
}

fn csv_message(e: &csv::Error) -> String {
    match e.kind() {
        csv::ErrorKind::Utf8 { .. } => "not valid UTF-8 text".into(),
        csv::ErrorKind::Io(io) => format!("cannot read: {io}"),
        _ => e.to_string(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn reads_positions_and_optional_velocities() {
        let mut r =
            ReplaySource::parse(b"ts,q1,q2\n0.0,0.1,0.2\n0.1, 0.1 ,0.3\n", "a.csv").unwrap();
        assert_eq!(r.joints(), 2);
        assert_eq!(r.remaining(), 2);
        let NextSample::Sample(s) = r.next_sample(Duration::ZERO).unwrap() else {
            panic!("expected a sample")
        };
        assert_eq!(s.q_rad, vec![0.1, 0.2]);
        assert!(s.qd_rad_s.is_none());
        assert!(matches!(
            r.next_sample(Duration::ZERO).unwrap(),
            NextSample::Sample(_)
        ));
        assert_eq!(r.next_sample(Duration::ZERO).unwrap(), NextSample::Ended);
        assert_eq!(r.next_sample(Duration::ZERO).unwrap(), NextSample::Ended);

        let r = ReplaySource::parse(b"ts,q1,q2,qd1,qd2\n1,0,0,0.5,-0.5\n", "b.csv").unwrap();
        assert_eq!(r.samples[0].qd_rad_s, Some(vec![0.5, -0.5]));
    }

    /// Issue 8 defect 10: a replay with an hour's gap played an hour of frames; ts = 1e300
    /// played forever.
    #[test]
    fn a_replay_with_an_hour_gap_or_an_absurd_time_is_an_error_naming_the_line() {
        let gap = b"ts,q1\n0,0\n0.1,0\n3600.1,0\n3600.2,0\n";
        assert!(ReplaySource::parse(gap, "g.csv").is_ok(), "no limit asked");
        let e = ReplaySource::parse_checked(gap, "g.csv", Some(5.0))
            .unwrap_err()
            .to_string();
        assert!(
            e.starts_with("g.csv:4: column 'ts'")
                && e.contains("3600 s after")
                && e.contains("5 s"),
            "{e}"
        );
        let e = ReplaySource::parse(b"ts,q1\n0,0\n1e300,0\n", "h.csv")
            .unwrap_err()
            .to_string();
        assert!(
            e.starts_with("h.csv:3: column 'ts'") && e.contains("1.000e300") && e.len() < 150,
            "{e}"
        );
        let e = ReplaySource::parse(b"ts,q1\n-5,0\n", "n.csv")
            .unwrap_err()
            .to_string();
        assert!(e.starts_with("n.csv:2: column 'ts'"), "{e}");
        let e = ReplaySource::parse(b"ts,q1,qd1\n0,90,0\n", "d.csv")
            .unwrap_err()
            .to_string();
        assert!(e.contains("column 'q1'") && e.contains("degrees"), "{e}");
    }

    #[test]
    fn header_errors_name_the_column() {
        for (text, needle) in [
            ("time,q1\n0,0\n", "column 1 is 'time'"),
            ("ts\n0\n", "no joint columns"),
            ("ts,q1,q3\n0,0,0\n", "column 3 is 'q3', expected 'q2'"),
            (
                "ts,q1,q2,qd1\n0,0,0,0\n",
                "2 joint position columns but 1 further",
            ),
            ("ts,q1,qd2\n0,0,0\n", "column 3 is 'qd2', expected 'qd1'"),
            ("   \n", "the file is empty"),
        ] {
            let e = ReplaySource::parse(text.as_bytes(), "h.csv")
                .unwrap_err()
                .to_string();
            assert!(
                e.starts_with("h.csv:1: header:") && e.contains(needle),
                "{text:?}: {e}"
            );
        }
    }
}
