//! `[joints]`: the joint feed's source and its silence timeout.

use std::time::Duration;

use serde::Deserialize;
use toml::Spanned;

use crate::config::{ConfigError, ConfigFile};
use crate::joints::spec::JointSourceSpec;
use crate::limits::compact;

/// `[joints] timeout_s` when not given.
pub const DEFAULT_JOINT_TIMEOUT_S: f64 = 5.0;
/// Largest `[joints] timeout_s`.
pub const MAX_JOINT_TIMEOUT_S: f64 = 3600.0;

/// `[joints]`.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RawJoints {
    pub source: Option<Spanned<String>>,
    pub timeout_s: Option<Spanned<f64>>,
}

/// A validated `[joints]`.
#[derive(Debug, Clone, PartialEq)]
pub struct JointsConfig {
    source: JointSourceSpec,
    timeout: Duration,
}

impl JointsConfig {
    pub fn source(&self) -> &JointSourceSpec {
        &self.source
    }

    /// How long the feed may stay silent; more than 0 and at most an hour.
    pub fn timeout(&self) -> Duration {
        self.timeout
    }
}

/// `[joints]` of a config file for a robot with `dof` joints: required.
pub fn joints(
    cfg: &ConfigFile,
    raw: Option<&RawJoints>,
    dof: usize,
) -> Result<JointsConfig, ConfigError> {
    let raw = raw.ok_or_else(|| {
        cfg.key_error(
            "[joints]",
            "missing table: add [joints] with source = \"rtde:HOST\", \"mqtt://HOST:PORT/TOPIC\" \
             or \"replay:FILE\"",
        )
    })?;
    let timeout_s = match &raw.timeout_s {
        None => DEFAULT_JOINT_TIMEOUT_S,
        Some(v)
            if v.get_ref().is_finite()
                && *v.get_ref() > 0.0
                && *v.get_ref() <= MAX_JOINT_TIMEOUT_S =>
        {
            *v.get_ref()
        }
        Some(v) => {
            return Err(cfg.key_error_at(
                "[joints] timeout_s",
                v.span().start,
                format!(
                    "{} is not a timeout: give more than 0 and at most {} s",
                    compact(*v.get_ref()),
                    compact(MAX_JOINT_TIMEOUT_S)
                ),
            ))
        }
    };
    let source = raw.source.as_ref().ok_or_else(|| {
        cfg.key_error(
            "[joints] source",
            "missing key (rtde:HOST[:PORT], mqtt://HOST[:PORT]/TOPIC or replay:FILE)",
        )
    })?;
    let spec = JointSourceSpec::parse(source.get_ref(), &cfg.resolve(""), dof, timeout_s)
        .map_err(|m| cfg.key_error_at("[joints] source", source.span().start, m))?;
    Ok(JointsConfig {
        source: spec,
        timeout: Duration::from_secs_f64(timeout_s),
    })
}
