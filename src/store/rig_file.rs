//! Rig files: the `[[board]]` tables of a TOML file (a rigs file, a config or session.toml)
//! read from disk. The tables' format and validation are the pure `vision::rig` module's
//! ([`crate::vision::rig::rigs_from_toml_str`]); this room owns the file access only.
//!
//! Must not touch: detection, the rigs' geometry.

use std::path::Path;

use crate::vision::rig::rigs_from_toml_str;
use crate::vision::{Rig, VisionError};

/// Reads and validates the `[[board]]` tables of a TOML file (other tables are ignored);
/// errors name the file.
pub fn read(path: &Path) -> Result<Vec<Rig>, VisionError> {
    let text = super::read_file::read_text(path).map_err(|source| VisionError::Io {
        path: path.to_path_buf(),
        source,
    })?;
    rigs_from_toml_str(&text, path)
}
