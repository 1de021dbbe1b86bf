//! Joint source specifications: the `[joints] source` forms (`rtde:HOST[:PORT]`,
//! `mqtt://HOST[:PORT]/TOPIC`, `replay:FILE`), parsed and checked as far as can be done
//! without connecting, and [`open`], the one place a joint source is made from one (`measure`,
//! `run` and field recalibration all go through it). Configs only validate.
//!
//! Must not touch: what the readings mean (the protocol's machines).

use std::path::{Path, PathBuf};
use std::time::Duration;

use super::mqtt::{MqttJointOptions, MqttJointSource};
use super::replay::ReplaySource;
use super::rtde::{RtdeClient, RtdeOptions, RTDE_PORT};
use super::{JointError, JointSource};
use crate::limits::compact;
use crate::time::SharedClock;

/// Joints a UR controller reports over RTDE.
pub const RTDE_JOINTS: usize = 6;
/// The MQTT port used when a joint source names none.
pub const MQTT_PORT: u16 = 1883;

/// Where the joint readings come from, validated.
#[derive(Debug, Clone, PartialEq)]
pub enum JointSourceSpec {
    /// `host:port` of a UR controller.
    Rtde { addr: String },
    Mqtt {
        host: String,
        port: u16,
        topic: String,
    },
    /// A replay file that parsed, has the robot's joint count and no gap beyond the timeout.
    Replay(PathBuf),
}

impl JointSourceSpec {
    /// As the config writes it, for messages.
    pub fn describe(&self) -> String {
        match self {
            JointSourceSpec::Rtde { addr } => format!("rtde:{addr}"),
            JointSourceSpec::Mqtt { host, port, topic } => format!("mqtt://{host}:{port}/{topic}"),
            JointSourceSpec::Replay(p) => format!("replay:{}", p.display()),
        }
    }

    /// Whether the source is a recording with its own clock (a replay).
    pub fn is_recorded(&self) -> bool {
        matches!(self, JointSourceSpec::Replay(_))
    }
}

impl JointSourceSpec {
    /// Parses `[joints] source` for a robot of `dof` joints; a replay file's path is relative to
    /// `base_dir`. Checks what can be checked before connecting (the joint count, a replay file
    /// whole, its gaps against `timeout_s`). The message names the spec.
    pub fn parse(
        spec: &str,
        base_dir: &Path,
        dof: usize,
        timeout_s: f64,
    ) -> Result<JointSourceSpec, String> {
        if let Some(rest) = spec.strip_prefix("rtde:") {
            let (host, port) =
                split_host_port(rest, RTDE_PORT).map_err(|m| format!("'{spec}': {m}"))?;
            if dof != RTDE_JOINTS {
                return Err(format!(
                    "'{spec}': RTDE reports {RTDE_JOINTS} joints but [robot] has {dof}"
                ));
            }
            return Ok(JointSourceSpec::Rtde {
                addr: format!("{host}:{port}"),
            });
        }
        if spec.starts_with("mqtts://") {
            return Err(format!(
                "'{spec}': MQTT over TLS is not supported for joint feeds yet; use mqtt://"
            ));
        }
        if let Some(rest) = spec.strip_prefix("mqtt://") {
            let (hostport, topic) = rest
                .split_once('/')
                .ok_or_else(|| format!("'{spec}': expected mqtt://HOST[:PORT]/TOPIC"))?;
            if topic.is_empty() {
                return Err(format!("'{spec}': the topic after the host is empty"));
            }
            let (host, port) =
                split_host_port(hostport, MQTT_PORT).map_err(|m| format!("'{spec}': {m}"))?;
            return Ok(JointSourceSpec::Mqtt {
                host,
                port,
                topic: topic.to_string(),
            });
        }
        if let Some(rest) = spec.strip_prefix("replay:") {
            if rest.trim().is_empty() {
                return Err(format!(
                    "'{spec}': replay: needs a file, e.g. replay:joints.csv"
                ));
            }
            let path = base_dir.join(rest);
            let replay = ReplaySource::open_with_max_gap(&path, timeout_s)
                .map_err(|e| format!("{e} ([joints] timeout_s = {} s)", compact(timeout_s)))?;
            if replay.joints() != dof {
                return Err(format!(
                    "{}: the recording has {} joints per sample but [robot] has {dof}",
                    path.display(),
                    replay.joints()
                ));
            }
            return Ok(JointSourceSpec::Replay(path));
        }
        let scheme = spec.split(':').next().unwrap_or(spec);
        Err(format!(
            "'{spec}': unknown scheme '{scheme}' (expected rtde:HOST[:PORT], \
         mqtt://HOST[:PORT]/TOPIC or replay:FILE)"
        ))
    }
}

/// `host`, `host:port`, `[v6]:port`; the default port when none is given.
pub fn split_host_port(text: &str, default_port: u16) -> Result<(String, u16), String> {
    let (host, port) = match text.rsplit_once(':') {
        Some((h, p)) if !h.contains(':') || (h.starts_with('[') && h.ends_with(']')) => {
            let port: u16 = p
                .parse()
                .map_err(|_| format!("port '{p}' is not a number in 1..=65535"))?;
            (h.to_string(), port)
        }
        _ => (text.to_string(), default_port),
    };
    if host.is_empty() || host == "[]" {
        return Err("the host is empty".into());
    }
    if port == 0 {
        return Err("port 0 is not a port to connect to".into());
    }
    // A bare IPv6 address needs brackets once a port is appended.
    let host = if host.contains(':') && !host.starts_with('[') {
        format!("[{host}]")
    } else {
        host
    };
    Ok((host, port))
}

/// Opens the joint source `spec` names, on `clock`; `tag` goes into an MQTT client id
/// (`cellwatch-TAG-PID`). A replay's gaps may be at most `timeout` long.
pub fn open(
    spec: &JointSourceSpec,
    timeout: Duration,
    clock: SharedClock,
    tag: &str,
) -> Result<Box<dyn JointSource + Send>, JointError> {
    Ok(match spec {
        JointSourceSpec::Rtde { addr } => Box::new(RtdeClient::connect_with_clock(
            addr,
            RtdeOptions::default(),
            clock,
        )?),
        JointSourceSpec::Mqtt { host, port, topic } => {
            let mut opts = MqttJointOptions::new(host.clone(), *port, topic.clone());
            opts.client_id = format!("cellwatch-{tag}-{}", std::process::id());
            Box::new(MqttJointSource::connect_with_clock(opts, clock)?)
        }
        // Read again (it was checked when the config was read): the file may be large and is
        // cheap to parse, and the config stays a plain value.
        JointSourceSpec::Replay(path) => Box::new(ReplaySource::open_with_max_gap(
            path,
            timeout.as_secs_f64(),
        )?),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn host_and_port_split() {
        assert_eq!(
            split_host_port("10.0.0.2", 30004).unwrap(),
            ("10.0.0.2".into(), 30004)
        );
        assert_eq!(
            split_host_port("ur.local:30005", 30004).unwrap(),
            ("ur.local".into(), 30005)
        );
        assert_eq!(
            split_host_port("[::1]:1883", 1).unwrap(),
            ("[::1]".into(), 1883)
        );
        assert_eq!(
            split_host_port("::1", 30004).unwrap(),
            ("[::1]".into(), 30004)
        );
        assert!(split_host_port("host:port", 1)
            .unwrap_err()
            .contains("port 'port'"));
        assert!(split_host_port(":30004", 1)
            .unwrap_err()
            .contains("host is empty"));
        assert!(split_host_port("h:0", 1).unwrap_err().contains("port 0"));
    }

    #[test]
    fn joint_sources_parse_and_bad_ones_say_why() {
        let c = Path::new("/nonexistent");
        assert_eq!(
            JointSourceSpec::parse("rtde:10.0.0.2", c, 6, 5.0).unwrap(),
            JointSourceSpec::Rtde {
                addr: "10.0.0.2:30004".into()
            }
        );
        assert_eq!(
            JointSourceSpec::parse("mqtt://broker:1884/cell/joints", c, 6, 5.0).unwrap(),
            JointSourceSpec::Mqtt {
                host: "broker".into(),
                port: 1884,
                topic: "cell/joints".into()
            }
        );
        assert_eq!(
            JointSourceSpec::parse("mqtt://broker/j", c, 6, 5.0).unwrap(),
            JointSourceSpec::Mqtt {
                host: "broker".into(),
                port: 1883,
                topic: "j".into()
            }
        );
        for (spec, dof, needle) in [
            (
                "rtde:10.0.0.2",
                5,
                "RTDE reports 6 joints but [robot] has 5",
            ),
            ("mqtt://broker", 6, "expected mqtt://HOST[:PORT]/TOPIC"),
            ("mqtt://broker/", 6, "topic after the host is empty"),
            ("mqtts://broker/j", 6, "TLS"),
            ("serial:/dev/ttyUSB0", 6, "unknown scheme 'serial'"),
            ("replay:missing.csv", 6, "missing.csv"),
        ] {
            let e = JointSourceSpec::parse(spec, c, dof, 5.0).unwrap_err();
            assert!(e.contains(needle), "{spec}: {e}");
        }
    }
}
