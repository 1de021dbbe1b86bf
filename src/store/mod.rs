//! Store: everything cellwatch keeps in files. Whole-or-nothing writes (`atomic_file`), the
//! session directories (`session`), measurement logs (`measurement_log`), robot model files
//! (`robot_file`), camera and rig files (`camera_file`, `rig_file`) and image files (`image_file`). Every read validates and names the file, line and column of what is wrong.
//!
//! Must not touch: the solver, detection, the network.

/// Whether an IO error is the machine's state rather than the user's setup: a read-only or
/// full file system, a quota, a failing disk. Such a fault may pass (space freed, the file
/// system remounted), so it is retried rather than reported as bad input.
pub fn is_environment_fault(e: &std::io::Error) -> bool {
    use std::io::ErrorKind;
    const EIO: i32 = 5;
    matches!(
        e.kind(),
        ErrorKind::ReadOnlyFilesystem | ErrorKind::StorageFull | ErrorKind::QuotaExceeded
    ) || e.raw_os_error() == Some(EIO)
}

pub mod atomic_file;
pub mod calibration;
pub mod camera_file;
pub mod image_file;
pub mod lock;
pub mod measurement_log;
pub mod outbox;
pub mod read_file;
pub mod recording;
pub mod rig_file;
pub mod robot_file;
pub mod seen_requests;
pub mod session;
pub mod toml_text;
pub mod versioned;
