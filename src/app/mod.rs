//! Jobs: the wiring between the pure core and the IO shell, one file per job. A job reads its
//! inputs through `store`, `capture` and `joints`, runs the core, and returns its result; it
//! prints nothing (only `main` does).

pub mod aim;
pub mod appliance;
pub mod calibrate;
pub mod camera_calibration;
pub mod camera_views;
pub mod controls;
pub mod controls_thread;
pub mod live_view;
pub mod measure;
pub mod record;
pub mod robot_cell;
pub mod run;
pub mod service;
pub mod sparkplug_edge;
pub mod watch_check;
