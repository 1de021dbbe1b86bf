//! Measurement logs (`cellwatch identify`'s input): parse; for a log that parses, the joint
//! count check and the observations for a UR3; and the native writer's output must parse again.
#![no_main]

use cellwatch::robot::RobotModel;
use cellwatch::store::measurement_log::{write_native, MeasurementLog};
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let Ok(log) = MeasurementLog::parse(data, "fuzz.csv") else {
        return;
    };
    let robot = RobotModel::preset("ur3").expect("ur3 preset");
    let _ = (log.stop_count(), log.has_orientations());
    if log.check_joint_count(robot.dof(), "ur3").is_ok() {
        let _ = cellwatch::solve::observations(&robot, &log.measurements);
    }
    let written = write_native(&log.measurements);
    if let Err(e) = MeasurementLog::parse(written.as_bytes(), "rewritten.csv") {
        panic!("a parsed log, written back by write_native, does not parse: {e}\n{written}");
    }
});
