//! `[web]`: the optional live view (`crate::web`) of `run` and `aim`. Off without the table.
//!
//! ```toml
//! [web]
//! listen = "127.0.0.1:8080"     # default; another address than loopback needs token_file
//! # token_file = "web.token"    # every request then carries the token (Bearer or ?token=)
//! ```
//!
//! Why loopback unless a token is given: the page shows the cell's camera; on a shop-floor
//! network it must not be open to anyone who finds the port.

use std::net::SocketAddr;
use std::path::PathBuf;

use serde::Deserialize;

use super::sections::{typed_str, RawValue};
use super::{ConfigError, ConfigFile};

/// The default address: loopback only.
pub const DEFAULT_LISTEN: &str = "127.0.0.1:8080";
/// The shortest token accepted, characters.
pub const MIN_TOKEN_CHARS: usize = 16;
/// The longest, characters.
pub const MAX_TOKEN_CHARS: usize = 256;

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RawWeb {
    pub listen: Option<RawValue>,
    pub token_file: Option<RawValue>,
}

/// A validated `[web]`.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct WebConfig {
    pub listen: SocketAddr,
    /// The token and the file it came from.
    pub token: Option<(String, PathBuf)>,
}

/// Whether a token may travel in a URL as it is: letters, digits and `-._~`.
fn url_safe(c: char) -> bool {
    c.is_ascii_alphanumeric() || matches!(c, '-' | '.' | '_' | '~')
}

/// `[web]` of a config: optional.
pub fn web(cfg: &ConfigFile, raw: Option<&RawWeb>) -> Result<Option<WebConfig>, ConfigError> {
    let Some(raw) = raw else {
        return Ok(None);
    };
    let listen = match &raw.listen {
        None => DEFAULT_LISTEN.parse().expect("a valid default"),
        Some(v) => {
            let text = typed_str(cfg, "[web] listen", v, "listen = \"127.0.0.1:8080\"")?;
            text.trim().parse::<SocketAddr>().map_err(|_| {
                cfg.key_error_at(
                    "[web] listen",
                    v.span().start,
                    format!(
                        "\"{}\" is not an address and port: give IP:PORT, e.g. \
                         \"127.0.0.1:8080\" (loopback), \"0.0.0.0:8080\" (every interface, \
                         needs token_file) or \"[::1]:8080\"",
                        text.escape_debug()
                    ),
                )
            })?
        }
    };
    let token = match &raw.token_file {
        None => None,
        Some(v) => {
            let rel = typed_str(cfg, "[web] token_file", v, "token_file = \"web.token\"")?;
            let path = cfg.resolve(rel);
            let at =
                |message: String| cfg.key_error_at("[web] token_file", v.span().start, message);
            let bytes = crate::store::read_file::read_bytes(&path)
                .map_err(|e| at(format!("{}: {e}", path.display())))?;
            let text = String::from_utf8(bytes)
                .map_err(|_| at(format!("{}: not UTF-8 text", path.display())))?;
            let token = text.trim();
            let n = token.chars().count();
            if !(MIN_TOKEN_CHARS..=MAX_TOKEN_CHARS).contains(&n) || !token.chars().all(url_safe) {
                return Err(at(format!(
                    "{}: the token must be {MIN_TOKEN_CHARS} to {MAX_TOKEN_CHARS} letters, \
                     digits, '-', '.', '_' or '~' (it travels in a header and a URL), e.g. \
                     `openssl rand -hex 16 > {}`; it has {n} characters{}",
                    path.display(),
                    path.display(),
                    if token.chars().all(url_safe) {
                        ""
                    } else {
                        " and others"
                    }
                )));
            }
            Some((token.to_string(), path))
        }
    };
    if token.is_none() && !listen.ip().is_loopback() {
        let at = raw.listen.as_ref().map_or(0, |v| v.span().start);
        return Err(cfg.key_error_at(
            "[web] listen",
            at,
            format!(
                "{listen} is reachable from other machines: give token_file (a file holding \
                 the token every request must carry), or listen on loopback (\"127.0.0.1:{}\")",
                listen.port()
            ),
        ));
    }
    Ok(Some(WebConfig { listen, token }))
}
