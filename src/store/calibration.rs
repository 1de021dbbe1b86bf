//! The calibration in force and its history, in the state directory
//! (`STATE_DIR/calibration/calibration-NNNNNN.json`, the versioned store: a kill at any instant
//! leaves the old or the new version in force, a corrupt newest version is named and skipped).
//!
//! A calibration is the JSON object `cellwatch identify` and `cellwatch calibrate` print (the
//! world_from_base `base`, the flange_from_tool `tool`, the residuals, ...), kept as it came, with
//! an id (the first 12 hex digits of the SHA-256 of that object's text, so the same result is
//! always the same id), the time it came into force and where it came from. A commissioning
//! calibration comes from the file the run config names (`[robot] calibration`): it is taken
//! into the store once per file content (the SHA-256 of the file is kept), so a field
//! recalibration stays in force across restarts until the file itself changes.
//!
//! Must not touch: how calibrations are computed, MQTT.

use std::path::Path;

use serde_json::Value;
use sha2::{Digest, Sha256};

use super::versioned::{Loaded, VersionedError, VersionedStore};
use crate::calibrate::record::transforms_of;
pub use crate::calibrate::record::{calibration_id, CalibrationRecord};

/// Versions kept: a field recalibration a week for half a year.
pub const KEEP_VERSIONS: usize = 30;

#[derive(Debug, thiserror::Error)]
pub enum CalibrationFileError {
    #[error("{path}: cannot read the calibration: {source}")]
    Read {
        path: String,
        source: std::io::Error,
    },
    #[error("{path}: not a calibration (the JSON of `cellwatch calibrate --json` or `cellwatch identify --json`): {message}")]
    Format { path: String, message: String },
    #[error("{path}: {field}: {message}")]
    Field {
        path: String,
        field: String,
        message: String,
    },
}

fn sha256_hex(bytes: &[u8]) -> String {
    Sha256::digest(bytes)
        .iter()
        .map(|b| format!("{b:02x}"))
        .collect()
}

/// Reads a calibration file (the JSON of `cellwatch calibrate --json` or `identify --json`):
/// its object, checked, and the SHA-256 of its bytes.
pub fn read_calibration_file(path: &Path) -> Result<(Value, String), CalibrationFileError> {
    let p = path.display().to_string();
    let bytes = std::fs::read(path).map_err(|source| CalibrationFileError::Read {
        path: p.clone(),
        source,
    })?;
    let result: Value =
        serde_json::from_slice(&bytes).map_err(|e| CalibrationFileError::Format {
            path: p.clone(),
            message: e.to_string(),
        })?;
    transforms_of(&result).map_err(|(field, message)| CalibrationFileError::Field {
        path: p.clone(),
        field,
        message,
    })?;
    Ok((result, sha256_hex(&bytes)))
}

/// The calibrations of one state directory.
#[derive(Debug, Clone)]
pub struct CalibrationStore {
    versions: VersionedStore,
}

impl CalibrationStore {
    pub fn open(state_dir: &Path) -> CalibrationStore {
        CalibrationStore {
            versions: VersionedStore::new(
                &state_dir.join("calibration"),
                "calibration",
                KEEP_VERSIONS,
            ),
        }
    }

    /// The calibration in force (the newest good version) and what was skipped.
    pub fn load(&self) -> Result<Loaded<CalibrationRecord>, VersionedError> {
        self.versions.load()
    }

    /// Every stored calibration, oldest first.
    pub fn history(&self) -> Result<Vec<(u64, CalibrationRecord)>, VersionedError> {
        self.versions.history()
    }

    /// Puts `record` in force. Returns its version.
    pub fn install(&self, record: &CalibrationRecord) -> Result<u64, VersionedError> {
        self.versions.store(record)
    }

    /// Whether a calibration taken from a file with this SHA-256 is in the history.
    pub fn has_file(&self, file_sha256: &str) -> Result<bool, VersionedError> {
        Ok(self
            .history()?
            .iter()
            .any(|(_, r)| r.file_sha256.as_deref() == Some(file_sha256)))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn result(x: f64) -> Value {
        crate::calibrate::record::sample_result(x)
    }

    #[test]
    fn the_store_keeps_the_history_and_knows_the_files_it_took() {
        let dir = std::env::temp_dir().join(format!("cw-calibration-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let store = CalibrationStore::open(&dir);
        assert!(store.load().unwrap().current.is_none());
        let a =
            CalibrationRecord::new(result(1.0), "t1".into(), "file:a".into(), Some("aa".into()))
                .unwrap();
        let b =
            CalibrationRecord::new(result(2.0), "t2".into(), "field recalibration".into(), None)
                .unwrap();
        store.install(&a).unwrap();
        store.install(&b).unwrap();
        assert_eq!(store.load().unwrap().current.unwrap().1, b);
        let history: Vec<CalibrationRecord> =
            store.history().unwrap().into_iter().map(|v| v.1).collect();
        assert_eq!(history, vec![a, b]);
        assert!(store.has_file("aa").unwrap());
        assert!(!store.has_file("bb").unwrap());
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn a_calibration_file_is_read_with_its_hash_and_errors_name_the_file() {
        let dir = std::env::temp_dir().join(format!("cw-calibration-file-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let good = dir.join("cal.json");
        std::fs::write(&good, result(1.0).to_string()).unwrap();
        let (value, sha) = read_calibration_file(&good).unwrap();
        assert_eq!(value, result(1.0));
        assert_eq!(sha.len(), 64);
        let bad = dir.join("bad.json");
        std::fs::write(&bad, "{ not json").unwrap();
        let e = read_calibration_file(&bad).unwrap_err().to_string();
        assert!(
            e.contains("bad.json") && e.contains("not a calibration"),
            "{e}"
        );
        let e = read_calibration_file(&dir.join("none.json"))
            .unwrap_err()
            .to_string();
        assert!(e.contains("none.json") && e.contains("cannot read"), "{e}");
        let _ = std::fs::remove_dir_all(&dir);
    }
}
