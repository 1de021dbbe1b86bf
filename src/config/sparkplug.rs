//! `[sparkplug]` of the run config: the optional Sparkplug B edge node (`crate::sparkplug`)
//! beside the plain topics. Off without the table; needs `[mqtt]` (its broker, credentials and
//! TLS files, unless `url` names another broker, which is then reached with the same
//! credentials and TLS files).
//!
//! ```toml
//! [sparkplug]
//! group_id = "plant-1"          # required: the Sparkplug group
//! # edge_node_id = "cell-a"     # default: device_id
//! # primary_host_id = "scada"   # publish only while this host's STATE says online
//! # url = "mqtt://scada:1883"   # default: [mqtt] url
//! # data_interval_s = 10.0      # a device's changed numbers at most this often (statuses at once)
//! # history = 10000             # messages kept while the host cannot be reached
//! ```

use serde::Deserialize;

use super::sections::{typed_int, typed_str, RawValue};
use super::{ConfigError, ConfigFile};
use crate::mqtt::link::BrokerUrl;

/// The most messages kept for after an outage.
pub const MAX_HISTORY: i64 = 1_000_000;

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RawSparkplug {
    pub group_id: Option<RawValue>,
    pub edge_node_id: Option<RawValue>,
    pub primary_host_id: Option<RawValue>,
    pub url: Option<RawValue>,
    pub data_interval_s: Option<RawValue>,
    pub history: Option<RawValue>,
}

/// A validated `[sparkplug]`.
#[derive(Debug, Clone, PartialEq)]
pub struct SparkplugConfig {
    pub group_id: String,
    pub edge_node_id: String,
    pub primary_host_id: Option<String>,
    /// None: the `[mqtt]` broker.
    pub url: Option<BrokerUrl>,
    pub data_interval_s: f64,
    pub history: usize,
}

fn id(cfg: &ConfigFile, key: &str, v: &RawValue, example: &str) -> Result<String, ConfigError> {
    let text = typed_str(cfg, key, v, example)?;
    crate::sparkplug::check_id(key, text).map_err(|e| cfg.key_error_at(key, v.span().start, e))?;
    Ok(text.to_string())
}

pub(super) fn sparkplug(
    cfg: &ConfigFile,
    raw: Option<&RawSparkplug>,
    device_id: &str,
    has_mqtt: bool,
) -> Result<Option<SparkplugConfig>, ConfigError> {
    let Some(raw) = raw else {
        return Ok(None);
    };
    if !has_mqtt {
        return Err(cfg.key_error(
            "[sparkplug]",
            "needs [mqtt] (its broker, credentials and TLS files): add [mqtt] url = \"mqtt://HOST:1883\"",
        ));
    }
    let group_id = match &raw.group_id {
        None => {
            return Err(cfg.key_error(
                "[sparkplug] group_id",
                "missing key: the Sparkplug group, e.g. group_id = \"plant-1\"",
            ))
        }
        Some(v) => id(cfg, "[sparkplug] group_id", v, "group_id = \"plant-1\"")?,
    };
    let edge_node_id = match &raw.edge_node_id {
        None => {
            crate::sparkplug::check_id("[sparkplug] edge_node_id (default: device_id)", device_id)
                .map_err(|e| cfg.key_error("[sparkplug] edge_node_id", e))?;
            device_id.to_string()
        }
        Some(v) => id(
            cfg,
            "[sparkplug] edge_node_id",
            v,
            "edge_node_id = \"cell-a\"",
        )?,
    };
    let primary_host_id = match &raw.primary_host_id {
        None => None,
        Some(v) => Some(id(
            cfg,
            "[sparkplug] primary_host_id",
            v,
            "primary_host_id = \"scada\"",
        )?),
    };
    let url = match &raw.url {
        None => None,
        Some(v) => {
            let text = typed_str(cfg, "[sparkplug] url", v, "url = \"mqtt://scada:1883\"")?;
            Some(
                BrokerUrl::parse(text)
                    .map_err(|e| cfg.key_error_at("[sparkplug] url", v.span().start, e))?,
            )
        }
    };
    let data_interval_s = match &raw.data_interval_s {
        None => 10.0,
        Some(v) => {
            let x = v
                .get_ref()
                .as_float()
                .or_else(|| v.get_ref().as_integer().map(|i| i as f64));
            match x.map(|x| crate::limits::finite_in(x, 0.0, 3600.0)) {
                Some(Ok(x)) => x,
                Some(Err(e)) => {
                    return Err(cfg.key_error_at(
                        "[sparkplug] data_interval_s",
                        v.span().start,
                        e.to_string(),
                    ))
                }
                None => {
                    return Err(cfg.key_error_at(
                        "[sparkplug] data_interval_s",
                        v.span().start,
                        format!(
                            "{} is not a number of seconds: e.g. data_interval_s = 10.0",
                            v.get_ref()
                        ),
                    ))
                }
            }
        }
    };
    let history = match &raw.history {
        None => 10_000,
        Some(v) => {
            let n = typed_int(cfg, "[sparkplug] history", v, "history = 10000")?;
            if !(1..=MAX_HISTORY).contains(&n) {
                return Err(cfg.key_error_at(
                    "[sparkplug] history",
                    v.span().start,
                    format!("{n}: give 1..={MAX_HISTORY} messages"),
                ));
            }
            n as usize
        }
    };
    Ok(Some(SparkplugConfig {
        group_id,
        edge_node_id,
        primary_host_id,
        url,
        data_interval_s,
        history,
    }))
}
