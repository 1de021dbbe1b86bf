//! Keys whose type is checked by hand, so a value of the wrong type names its key.

use toml::Spanned;

use crate::config::{ConfigError, ConfigFile};

/// A raw value whose type is checked by [`typed_str`], [`typed_bool`] or [`typed_int`]
/// instead of by serde, so that a value of the wrong type names its key (serde's message
/// names only the line).
pub type RawValue = Spanned<toml::Value>;

fn wrong_type(
    cfg: &ConfigFile,
    key: &str,
    v: &RawValue,
    wanted: &str,
    example: &str,
) -> ConfigError {
    cfg.key_error_at(
        key,
        v.span().start,
        format!(
            "{} ({}) is not {wanted}: e.g. {example}",
            v.get_ref(),
            v.get_ref().type_str()
        ),
    )
}

/// The string `v` holds; `example` shows a good value in the error.
pub fn typed_str<'a>(
    cfg: &ConfigFile,
    key: &str,
    v: &'a RawValue,
    example: &str,
) -> Result<&'a str, ConfigError> {
    v.get_ref()
        .as_str()
        .ok_or_else(|| wrong_type(cfg, key, v, "a string (in quotes)", example))
}

/// The boolean `v` holds.
pub fn typed_bool(cfg: &ConfigFile, key: &str, v: &RawValue) -> Result<bool, ConfigError> {
    v.get_ref()
        .as_bool()
        .ok_or_else(|| wrong_type(cfg, key, v, "true or false", "true"))
}

/// The integer `v` holds.
pub fn typed_int(
    cfg: &ConfigFile,
    key: &str,
    v: &RawValue,
    example: &str,
) -> Result<i64, ConfigError> {
    v.get_ref()
        .as_integer()
        .ok_or_else(|| wrong_type(cfg, key, v, "an integer", example))
}
