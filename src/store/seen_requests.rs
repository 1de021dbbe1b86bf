//! `STATE_DIR/requests-seen.json`: the signed requests the box admitted lately (their MACs
//! and when they came), so a replay is refused across a restart, a power cut or a watchdog
//! kill. Replaced whole (the one atomic write) each time a signed request is admitted; the
//! appliance core decides what it holds (`publish::requests`).
//!
//! ```json
//! {"version": 1, "seen": [{"received_unix_s": 1765630000.5, "hmac": "<64 hex digits>"}]}
//! ```
//!
//! Must not touch: what a request means, the key.

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use super::atomic_file::write_atomically;
use crate::publish::requests::SeenRequest;

/// The file's name in the state directory.
pub const FILE_NAME: &str = "requests-seen.json";
/// Largest file read, bytes (a few thousand entries; the list holds 2 minutes of requests).
const MAX_FILE_BYTES: u64 = 4 * 1024 * 1024;

#[derive(Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct File {
    version: u32,
    seen: Vec<SeenRequest>,
}

/// The seen list in a file's bytes, or what is wrong with them.
pub fn parse(bytes: &[u8]) -> Result<Vec<SeenRequest>, String> {
    let file: File = serde_json::from_slice(bytes).map_err(|e| e.to_string())?;
    if file.version != 1 {
        return Err(format!(
            "version {} (this cellwatch reads version 1)",
            file.version
        ));
    }
    Ok(file.seen)
}

/// The list's file in `state_dir`.
#[derive(Debug, Clone)]
pub struct SeenRequestsFile {
    path: PathBuf,
}

impl SeenRequestsFile {
    pub fn in_state_dir(state_dir: &Path) -> SeenRequestsFile {
        SeenRequestsFile {
            path: state_dir.join(FILE_NAME),
        }
    }

    /// The kept list (empty when there is no file yet), or why it cannot be read.
    pub fn load(&self) -> Result<Vec<SeenRequest>, String> {
        let bytes = match super::read_file::read_regular(&self.path, MAX_FILE_BYTES) {
            Ok(b) => b,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(Vec::new()),
            Err(e) => return Err(format!("{}: {e}", self.path.display())),
        };
        parse(&bytes).map_err(|e| format!("{}: {e}", self.path.display()))
    }

    /// Replaces the list; durable when this returns.
    pub fn store(&self, seen: &[SeenRequest]) -> Result<(), String> {
        let file = File {
            version: 1,
            seen: seen.to_vec(),
        };
        let bytes = serde_json::to_vec(&file).expect("the list serialises");
        write_atomically(&self.path, &bytes).map_err(|e| format!("{}: {e}", self.path.display()))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_list_reads_back_and_a_damaged_file_says_where() {
        let dir = std::env::temp_dir().join(format!("cw-seen-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        let file = SeenRequestsFile::in_state_dir(&dir);
        assert_eq!(file.load().unwrap(), []);
        let seen = vec![SeenRequest {
            received_unix_s: 1_765_630_000.5,
            hmac: "ab".repeat(32),
        }];
        file.store(&seen).unwrap();
        assert_eq!(file.load().unwrap(), seen);
        std::fs::write(dir.join(FILE_NAME), b"{\"version\": 1, \"seen\": [tor").unwrap();
        let e = file.load().unwrap_err();
        assert!(e.contains(FILE_NAME) && e.contains("line 1"), "{e}");
        std::fs::write(dir.join(FILE_NAME), b"{\"version\": 2, \"seen\": []}").unwrap();
        assert!(file.load().unwrap_err().contains("version 2"));
        let _ = std::fs::remove_dir_all(&dir);
    }
}
