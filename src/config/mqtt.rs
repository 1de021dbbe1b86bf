//! `[mqtt]` of the run config: the broker, the topic prefix, credentials, TLS, commands and
//! Home Assistant discovery, validated into [`MqttConfig`].

use std::path::PathBuf;

use serde::Deserialize;
use toml::Spanned;

use super::{ConfigError, ConfigFile};
use crate::mqtt::link::BrokerUrl;

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub(super) struct RawMqtt {
    pub(super) url: Option<Spanned<String>>,
    pub(super) prefix: Option<Spanned<String>>,
    pub(super) commands: Option<bool>,
    pub(super) command_key_file: Option<Spanned<String>>,
    pub(super) username: Option<String>,
    pub(super) password: Option<String>,
    pub(super) password_file: Option<Spanned<String>>,
    pub(super) ca_file: Option<Spanned<String>>,
    pub(super) client_cert_file: Option<Spanned<String>>,
    pub(super) client_key_file: Option<Spanned<String>>,
    pub(super) client_id: Option<String>,
    pub(super) discovery: Option<bool>,
    pub(super) discovery_prefix: Option<String>,
}

/// Longest `[mqtt] prefix`, bytes: far below MQTT's 65535-byte topics, so every topic of the
/// box (prefix, device id of at most 64 bytes, the longest suffix) fits.
pub const MAX_PREFIX_BYTES: usize = 1024;

/// A validated `[mqtt]`.
#[derive(Debug, Clone, PartialEq)]
pub struct MqttConfig {
    pub url: BrokerUrl,
    pub prefix: String,
    pub commands: bool,
    pub command_key_file: Option<PathBuf>,
    pub credentials: Option<(String, String)>,
    pub ca_file: Option<PathBuf>,
    pub client_cert: Option<(PathBuf, PathBuf)>,
    pub client_id: String,
    pub discovery_prefix: Option<String>,
}

pub(super) fn mqtt(
    cfg: &ConfigFile,
    m: &RawMqtt,
    device_id: &str,
) -> Result<MqttConfig, ConfigError> {
    let url_raw = m.url.as_ref().ok_or_else(|| {
        cfg.key_error(
            "[mqtt] url",
            "missing key: e.g. url = \"mqtt://127.0.0.1:1883\"",
        )
    })?;
    let url = BrokerUrl::parse(url_raw.get_ref())
        .map_err(|e| cfg.key_error_at("[mqtt] url", url_raw.span().start, e))?;
    let prefix = match &m.prefix {
        None => "cellwatch".to_string(),
        Some(p) => {
            let v = p.get_ref();
            let problem = if v.is_empty()
                || v.contains(['+', '#'])
                || v.starts_with('/')
                || v.ends_with('/')
            {
                Some("a topic prefix without wildcards (+ #) or leading/trailing '/'".to_string())
            } else if v.chars().any(char::is_control) {
                // A NUL is malformed UTF-8 to MQTT: the broker would drop every connection.
                Some("holds a control character (NUL, a line break...): MQTT topics cannot".into())
            } else if v.len() > MAX_PREFIX_BYTES {
                Some(format!(
                    "is {} bytes: give at most {MAX_PREFIX_BYTES} (a topic is at most 65535 \
                     bytes, prefix, device id and the rest)",
                    v.len()
                ))
            } else {
                None
            };
            if let Some(problem) = problem {
                let shown: String = v
                    .chars()
                    .take(40)
                    .collect::<String>()
                    .escape_debug()
                    .to_string();
                let more = if v.chars().count() > 40 { "..." } else { "" };
                return Err(cfg.key_error_at(
                    "[mqtt] prefix",
                    p.span().start,
                    format!("\"{shown}{more}\": {problem}"),
                ));
            }
            v.clone()
        }
    };
    let existing = |key: &str, v: &Spanned<String>| {
        let p = cfg.resolve(v.get_ref());
        let problem = match std::fs::metadata(&p) {
            Ok(meta) if meta.is_file() => return Ok(p),
            Ok(meta) => format!(
                "is {}, not a file",
                crate::store::atomic_file::describe_file_type(meta.file_type())
            ),
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => "no such file".into(),
            Err(e) => e.to_string(),
        };
        Err(cfg.key_error_at(key, v.span().start, format!("{}: {problem}", p.display())))
    };
    let command_key_file = m
        .command_key_file
        .as_ref()
        .map(|k| existing("[mqtt] command_key_file", k))
        .transpose()?;
    let password = match (&m.password, &m.password_file) {
        (Some(_), Some(f)) => {
            return Err(cfg.key_error_at(
                "[mqtt] password_file",
                f.span().start,
                "give password or password_file, not both",
            ))
        }
        (Some(p), None) => Some(p.clone()),
        (None, Some(f)) => {
            let path = existing("[mqtt] password_file", f)?;
            let text = crate::store::read_file::read_text(&path).map_err(|e| {
                cfg.key_error_at(
                    "[mqtt] password_file",
                    f.span().start,
                    format!("{}: {e}", path.display()),
                )
            })?;
            Some(text.trim_end_matches(['\n', '\r']).to_string())
        }
        (None, None) => None,
    };
    let credentials = match (&m.username, password) {
        (Some(u), Some(p)) => Some((u.clone(), p)),
        (Some(u), None) => Some((u.clone(), String::new())),
        (None, Some(_)) => {
            return Err(cfg.key_error("[mqtt] username", "a password needs a username"))
        }
        (None, None) => None,
    };
    let ca_file = m
        .ca_file
        .as_ref()
        .map(|f| existing("[mqtt] ca_file", f))
        .transpose()?;
    if url.tls && ca_file.is_none() {
        return Err(cfg.key_error(
            "[mqtt] ca_file",
            "mqtts:// needs the CA that signed the broker's certificate",
        ));
    }
    if !url.tls && ca_file.is_some() {
        return Err(cfg.key_error("[mqtt] url", "a ca_file is given: use mqtts:// for TLS"));
    }
    let client_cert = match (&m.client_cert_file, &m.client_key_file) {
        (Some(c), Some(k)) => Some((
            existing("[mqtt] client_cert_file", c)?,
            existing("[mqtt] client_key_file", k)?,
        )),
        (None, None) => None,
        _ => {
            return Err(cfg.key_error(
                "[mqtt] client_cert_file",
                "give client_cert_file and client_key_file together",
            ))
        }
    };
    Ok(MqttConfig {
        url,
        prefix,
        commands: m.commands.unwrap_or(false),
        command_key_file,
        credentials,
        ca_file,
        client_cert,
        client_id: m
            .client_id
            .clone()
            .unwrap_or_else(|| format!("cellwatch-{device_id}")),
        discovery_prefix: m.discovery.unwrap_or(false).then(|| {
            m.discovery_prefix
                .clone()
                .unwrap_or_else(|| crate::publish::discovery::DEFAULT_DISCOVERY_PREFIX.to_string())
        }),
    })
}
