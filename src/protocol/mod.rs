//! The live measurement protocol, pure side: when a robot stop is still enough to photograph,
//! which frames to keep, and when the measurement is over. No clock and no IO: time comes in as
//! `now` values and with the samples. The joint feeds themselves (RTDE, MQTT, replay) are
//! `crate::joints`; the loop that does the IO is `crate::app::measure`.
//!
//! Owns [`JointSample`] (the one reading every feed produces),
//! [`stillness::StillnessMachine`] (joint samples and tool-rig observations -> "capture K frames
//! of pose n at q") and [`measurement::MeasurementMachine`] (the whole run: which frames to store,
//! which poses to append, stops already stored, silence and the end of the path, as actions)
//! and [`recalibration::RecalibrationMachine`] (a field recalibration: rebaseline, the robot's
//! program, recording, solve and gate, install or keep the old calibration, as actions).
//!
//! Must not touch: cameras, images, OpenCV, sockets, files, clocks, printing, the solver.

pub mod measurement;
pub mod recalibration;
pub mod robot_stops;
pub mod stillness;

use crate::limits::compact;

/// One joint reading. `ts_s` is on the source's clock (the robot controller's, the
/// publisher's, the recording's), not this machine's: it is only compared with other samples
/// of the same source.
#[derive(Debug, Clone, PartialEq)]
pub struct JointSample {
    /// Seconds on the source's clock.
    pub ts_s: f64,
    /// Joint positions, rad, one per joint.
    pub q_rad: Vec<f64>,
    /// Joint velocities, rad/s, when the source has them (same length as `q_rad`).
    pub qd_rad_s: Option<Vec<f64>>,
}

/// A bad option or a sample the machines cannot use; names the field or the sample's time.
#[derive(Debug, thiserror::Error)]
pub enum ProtocolError {
    #[error("invalid option {field}: {message}")]
    Options { field: String, message: String },
    #[error("joint sample at ts {} s: {message}", compact(*ts_s))]
    Sample { ts_s: f64, message: String },
}
