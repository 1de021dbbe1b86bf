//! The one integration-test binary: each module tests one area through the public API or the
//! built `cellwatch` binary.

mod appliance;
mod broker;
mod calibrate;
mod camera_calibration;
mod camera_calibration_live;
mod cameras;
mod cli;
mod corner_bound;
mod dashboard;
mod fleet;
mod fuzz_regressions;
mod holdout;
mod hostile;
mod hw;
mod identify;
mod layers;
mod logs;
mod measure;
mod mqtt_link;
mod protocol;
mod recalibrate;
mod report;
mod run;
mod run_moves;
mod service_unit;
mod sparkplug;
mod steady_state;
mod store_kill;
mod support;
mod ur_cell;
mod vision;
mod vision_io;
mod web;
