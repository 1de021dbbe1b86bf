//! Store: everything cellwatch keeps in files. Whole-or-nothing writes (`atomic_file`), the
//! session directories (`session`), measurement logs (`measurement_log`), robot model files
//! (`robot_file`), camera and rig files (`camera_file`, `rig_file`) and image files (`image_file`). Every read validates and names the file, line and column of what is wrong.
//!
//! Must not touch: the solver, detection, the network.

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
pub mod session;
pub mod toml_text;
pub mod versioned;
