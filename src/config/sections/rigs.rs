//! `rigs` / `[[board]]` (the rigs of the cell), and `[world]` / `[tool]` (which rig is which).

use std::path::PathBuf;

use serde::Deserialize;
use toml::Spanned;

use crate::config::{ConfigError, ConfigFile};
use crate::robot::RobotModel;
use crate::sim::virtual_cell::VirtualCell;
use crate::vision::rig::rigs_from_toml_str;
use crate::vision::{CameraModel, Rig};

/// `[world]` / `[tool]`: the name of a `[[board]]` rig.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RawBoardRef {
    pub board: Option<Spanned<String>>,
}

/// Where a rig set came from.
#[derive(Debug, Clone, PartialEq)]
pub enum RigsFrom {
    /// `rigs = "file"`.
    File(PathBuf),
    /// Inline `[[board]]` tables of the config.
    Inline,
    /// The virtual cell's rigs (`sim:` cameras without rigs).
    SimDefault,
}

/// The validated rigs of a config: at least one, names unique (`vision::rig` checks each).
#[derive(Debug, Clone, PartialEq)]
pub struct RigSet {
    rigs: Vec<Rig>,
    from: RigsFrom,
}

impl RigSet {
    pub fn rigs(&self) -> &[Rig] {
        &self.rigs
    }

    pub fn from(&self) -> &RigsFrom {
        &self.from
    }

    /// The rig `[table] board` names, as an index into [`RigSet::rigs`]. Without the key, the
    /// virtual cell's default rigs answer to `default` (its `world` and `tool`); any other
    /// rig set needs the key.
    pub fn board(
        &self,
        cfg: &ConfigFile,
        raw: Option<&RawBoardRef>,
        table: &str,
        default: &str,
    ) -> Result<usize, ConfigError> {
        let key = format!("[{table}] board");
        let (name, at) = match raw.and_then(|r| r.board.as_ref()) {
            Some(n) => (n.get_ref().clone(), Some(n.span().start)),
            None if self.from == RigsFrom::SimDefault => (default.to_string(), None),
            None => {
                return Err(cfg.key_error(&key, "missing key: the name of a [[board]] rig"));
            }
        };
        self.rigs
            .iter()
            .position(|rig| rig.name == name)
            .ok_or_else(|| {
                let known: Vec<&str> = self.rigs.iter().map(|r| r.name.as_str()).collect();
                let message = format!("\"{name}\" names no rig (defined: {})", known.join(", "));
                match at {
                    Some(at) => cfg.key_error_at(&key, at, message),
                    None => cfg.key_error(&key, message),
                }
            })
    }
}

/// `rigs = "file"` or inline `[[board]]` tables (`inline`: the config has `board` tables); a
/// `sim:` camera without either gets the virtual cell's rigs for `robot` and `camera`.
pub fn rigs(
    cfg: &ConfigFile,
    file: Option<&Spanned<String>>,
    inline: bool,
    sim_default: Option<(&RobotModel, &CameraModel)>,
) -> Result<RigSet, ConfigError> {
    let (rigs, from) = match (file, inline) {
        (Some(f), true) => {
            return Err(cfg.key_error_at(
                "rigs",
                f.span().start,
                "give either rigs = \"file\" or inline [[board]] tables, not both",
            ))
        }
        (Some(f), false) => {
            let path = cfg.resolve(f.get_ref());
            let rigs = crate::store::rig_file::read(&path)
                .map_err(|e| cfg.key_error_at("rigs", f.span().start, e.to_string()))?;
            (rigs, RigsFrom::File(path))
        }
        (None, true) => {
            let rigs = rigs_from_toml_str(cfg.text(), cfg.path())
                .map_err(|e| cfg.key_error("[[board]]", e.to_string()))?;
            (rigs, RigsFrom::Inline)
        }
        (None, false) => match sim_default {
            Some((robot, camera)) => {
                let cell = VirtualCell::new(robot.clone(), 1, camera.width_px, camera.height_px);
                (vec![cell.world_rig, cell.tool_rig], RigsFrom::SimDefault)
            }
            None => {
                return Err(cfg.key_error(
                    "rigs",
                    "missing key: rigs = \"rigs.toml\" or inline [[board]] tables (only sim: \
                     has default rigs)",
                ))
            }
        },
    };
    if rigs.is_empty() {
        return Err(cfg.key_error("rigs", "no [[board]] rigs defined"));
    }
    Ok(RigSet { rigs, from })
}
