//! The config sections shared by every config kind (and, for `[robot]`, by session.toml): the
//! raw serde form of each (`Raw*`, every field optional and spanned, so a bad value names its
//! line) and the validation into a type that cannot hold a bad value.
//!
//! | section | raw | validated |
//! |---|---|---|
//! | `[robot]` | `RobotTable` (`crate::robot`) | `RobotModel` ([`robot`], `RobotModel::from_table`) |
//! | `[camera]` | [`RawCamera`] | [`CameraConfig`] ([`camera`]) |
//! | `rigs` / `[[board]]` | a path, or inline tables | [`RigSet`] ([`rigs`]) |
//! | `[world]`, `[tool]` | [`RawBoardRef`] | an index into the [`RigSet`] ([`RigSet::board`]) |
//! | `[joints]` | [`RawJoints`] | [`JointsConfig`] ([`joints`]) |
//! | `[button]`, `[led]` | [`RawButton`], [`RawLed`] | [`ButtonConfig`], [`LedConfig`] ([`button`], [`led`]); optional |
//!
//! Must not touch: opening sources (the job does that with the validated specs), sessions.

mod camera;
mod gpio;
mod joints;
mod rigs;
mod typed;

pub use camera::*;
pub use gpio::*;
pub use joints::*;
pub use rigs::*;
pub use typed::*;

pub use crate::joints::spec::JointSourceSpec;
use crate::robot::{RobotModel, RobotTable};

use super::{ConfigError, ConfigFile};

/// `[robot]` of a config file: required.
pub fn robot(cfg: &ConfigFile, raw: Option<&RobotTable>) -> Result<RobotModel, ConfigError> {
    let raw = raw.ok_or_else(|| {
        cfg.key_error(
            "[robot]",
            "missing table: add [robot] with model = \"ur3\" or mdh = [...]",
        )
    })?;
    RobotModel::from_table(raw).map_err(|p| match p.at {
        Some(at) => cfg.key_error_at(p.key, at, p.message),
        None => cfg.key_error(p.key, p.message),
    })
}
