//! The config layer: TOML files that set up a job (`cellwatch measure --config`,
//! `cellwatch run --config`), read in two steps. First raw serde sections ([`sections`]'s
//! `Raw*` types: everything optional, unknown keys refused with their line), then validation
//! into types that cannot hold a bad value (ripgrep's LowArgs -> HiArgs): a [`MeasureConfig`]
//! exists only when every key passed. Relative paths are relative to the config file.
//!
//! The sections `rigs` / `[[board]]`, `[robot]`, `[camera]`, `[world]`, `[tool]` and `[joints]`
//! are shared ([`sections`]): each config kind lists the ones it uses in its raw file struct
//! and validates them with the same functions, so `run` adds `device_id`, `state_dir`,
//! `[[component]]` and `[mqtt]` without copying any of them. The `[robot]` section is also what
//! a session's session.toml holds (`crate::store::session` and the configs share `crate::robot::RobotTable`).
//!
//! Every error names the file, and the line where there is one, the key, and the fix
//! ([`ConfigError`]).
//!
//! Owns: parsing and validating config files, and describing what a valid one resolved to
//! (`cellwatch check-config`). Reads the files a config names (intrinsics, rigs, a replay) to
//! check them. Must not touch: sockets, cameras, sessions, the measurement itself.

pub mod measure;
pub mod monitor;
pub mod mqtt;
pub mod robot_cell;
pub mod run;
pub mod sections;
pub mod sparkplug;
pub mod web;

use std::path::{Path, PathBuf};

pub use measure::MeasureConfig;

/// A config that is not valid. `path` is the config file, with `:LINE` where the line is known.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ConfigError {
    /// A file-level problem: unreadable, TOML syntax, unknown key (the path carries the line).
    #[error("{path}: {message}")]
    File { path: String, message: String },
    /// A key whose value is wrong or missing.
    #[error("{path}: {key}: {message}")]
    Key {
        path: String,
        key: String,
        message: String,
    },
}

pub use crate::store::toml_text::{line_of, toml_error_parts};

/// One config file being validated: its path (as shown and as a base for relative paths) and
/// its text. Builds the errors, so every one names the file.
#[derive(Debug, Clone)]
pub struct ConfigFile {
    path: PathBuf,
    shown: String,
    dir: PathBuf,
    text: String,
}

impl ConfigFile {
    /// Reads a config file.
    pub fn read(path: &Path) -> Result<Self, ConfigError> {
        let text = crate::store::read_file::read_text(path).map_err(|e| ConfigError::File {
            path: path.display().to_string(),
            message: format!("cannot read the config: {e}"),
        })?;
        Ok(Self::from_text(text, path))
    }

    /// Config text; `path` names it in messages and is what relative paths are relative to.
    pub fn from_text(text: impl Into<String>, path: &Path) -> Self {
        ConfigFile {
            path: path.to_path_buf(),
            shown: path.display().to_string(),
            dir: path.parent().map(Path::to_path_buf).unwrap_or_default(),
            text: text.into(),
        }
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    pub fn text(&self) -> &str {
        &self.text
    }

    /// A path from the config, resolved against the config file's directory.
    pub fn resolve(&self, relative: &str) -> PathBuf {
        self.dir.join(relative)
    }

    /// The raw sections: TOML syntax errors and unknown keys name their line.
    pub fn parse<T: serde::de::DeserializeOwned>(&self) -> Result<T, ConfigError> {
        toml::from_str(&self.text).map_err(|e| {
            let (line, message) = toml_error_parts(&self.text, &e);
            ConfigError::File {
                path: self.with_line(line),
                message,
            }
        })
    }

    fn with_line(&self, line: Option<usize>) -> String {
        match line {
            Some(l) => format!("{}:{l}", self.shown),
            None => self.shown.clone(),
        }
    }

    /// An error about `key` (no line: a missing key or table).
    pub fn key_error(&self, key: &str, message: impl Into<String>) -> ConfigError {
        ConfigError::Key {
            path: self.shown.clone(),
            key: key.to_string(),
            message: message.into(),
        }
    }

    /// An error about `key`, whose value starts at byte `span_start` of the text.
    pub fn key_error_at(
        &self,
        key: &str,
        span_start: usize,
        message: impl Into<String>,
    ) -> ConfigError {
        ConfigError::Key {
            path: self.with_line(Some(line_of(&self.text, span_start))),
            key: key.to_string(),
            message: message.into(),
        }
    }

    /// A file-level error that is not about one key.
    pub fn file_error(&self, message: impl Into<String>) -> ConfigError {
        ConfigError::File {
            path: self.shown.clone(),
            message: message.into(),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn syntax_errors_name_the_line() {
        #[derive(serde::Deserialize, Debug)]
        #[serde(deny_unknown_fields)]
        #[allow(dead_code)]
        struct T {
            a: Option<i64>,
        }
        let f = ConfigFile::from_text("# x\n\nb = 1\n", Path::new("/c/x.toml"));
        let e = f.parse::<T>().unwrap_err().to_string();
        assert!(e.starts_with("/c/x.toml:3: unknown field `b`"), "{e}");
        assert_eq!(f.resolve("y.yaml"), PathBuf::from("/c/y.yaml"));
    }
}
