//! Field recalibration through the core: the robot actions, the install of a result that
//! passed (stored first), the refusal of one that failed or could not be stored.

use super::*;
use crate::protocol::recalibration::{Input, RecalibrationOptions, Trigger};

fn robot_cell() -> Harness {
    let mut o = options(false);
    o.recalibration = RecalibrationOptions {
        robot: true,
        program: Some("cellwatch_path.urp".into()),
        ..RecalibrationOptions::default()
    };
    let mut h = Harness::new(o);
    h.connect();
    h.establish();
    let now = h.now();
    h.core.install_calibration(
        now,
        calibration(431.3, "file:/etc/cellwatch/c.json", Some("ab")),
    );
    h.apply();
    h
}

/// A recalibration from the button up to its solve, the robot actions checked on the way.
fn record_a_session(h: &mut Harness) {
    let input = |h: &mut Harness, input: Input| {
        let now = h.now();
        h.core.recalibration_input(now, input).unwrap();
        h.apply();
        std::mem::take(&mut h.robot_actions)
    };
    assert_eq!(
        input(h, Input::Start(Trigger::Button)),
        [RecalibrationAction::StartProgram(
            "cellwatch_path.urp".into()
        )]
    );
    assert_eq!(h.core.state().0, "calibrating");
    assert_eq!(
        h.core.indication(h.now().monitor_s),
        Indication::Recalibrating
    );
    assert_eq!(
        input(h, Input::ProgramStarted),
        [RecalibrationAction::BeginRecording]
    );
    assert!(input(h, Input::PoseStored { poses: 12 }).is_empty());
    assert_eq!(
        input(h, Input::ProgramStopped),
        [
            RecalibrationAction::EndRecording,
            RecalibrationAction::Solve
        ]
    );
}

fn solved(h: &mut Harness, result: Result<CalibrationRecord, String>) {
    let now = h.now();
    h.core.recalibration_solved(now, result).unwrap();
    h.apply();
}

#[test]
fn a_passed_result_is_stored_then_in_force_and_its_event_says_what_changed() {
    let mut h = robot_cell();
    let old = h.core.calibration().unwrap().clone();
    record_a_session(&mut h);
    let new = calibration(433.3, "field recalibration", None);
    solved(&mut h, Ok(new.clone()));
    assert_eq!(h.calibrations.last().unwrap().id, new.id);
    assert_eq!(h.core.calibration().unwrap().id, new.id);
    assert_eq!(h.core.state().0, "running");
    assert_eq!(
        h.core.indication(h.now().monitor_s),
        Indication::RecalibrationSucceeded
    );
    let e = h.events().pop().unwrap();
    assert_eq!(e["type"], "recalibrated");
    let c = &e["calibration"];
    assert_eq!(
        (c["id"].as_str(), c["previous_id"].as_str()),
        (Some(new.id.as_str()), Some(old.id.as_str()))
    );
    assert!(
        (c["base_change_mm"].as_f64().unwrap() - 2.0).abs() < 1e-9,
        "{c}"
    );
    assert_eq!(c["tool_change_mm"].as_f64(), Some(0.0));
    // The stored one, then `…/calibration` and `…/info` name it.
    let stored = h
        .effect_index(|e| matches!(e, Effect::StoreCalibration(r) if r.id == new.id))
        .unwrap();
    let published = h.effect_index(|e| matches!(e, Effect::Publish(p)
        if p.topic == "cellwatch/cell-a/calibration" && String::from_utf8_lossy(&p.payload).contains(&new.id))).unwrap();
    assert!(stored < published);
    assert_eq!(
        h.last_on("cellwatch/cell-a/info").unwrap().json()["calibration_id"],
        new.id.as_str()
    );
}

#[test]
fn a_failed_gate_or_a_failed_store_leaves_the_old_calibration_in_force() {
    // (what the solve or the store gives, the reason the event must give)
    let cases: [(bool, &str); 2] = [
        (false, "base parameter z0 is not determined by the data"),
        (
            true,
            "could not be stored (No space left on device); the old one stays in force",
        ),
    ];
    for (store_fails, reason) in cases {
        let mut h = robot_cell();
        let old = h.core.calibration().unwrap().id.clone();
        record_a_session(&mut h);
        h.calibration_fails = store_fails;
        if store_fails {
            solved(&mut h, Ok(calibration(433.3, "field recalibration", None)));
        } else {
            solved(
                &mut h,
                Err("base parameter z0 is not determined by the data".into()),
            );
        }
        assert_eq!(h.core.calibration().unwrap().id, old, "{reason}");
        let e = h.events().pop().unwrap();
        assert_eq!(e["type"], "recalibration_failed", "{reason}");
        assert!(e["reason"].as_str().unwrap().contains(reason), "{e}");
        assert_eq!(
            h.core.indication(h.now().monitor_s),
            Indication::RecalibrationFailed
        );
        assert!(!h.core.is_recalibrating());
    }
}

#[test]
fn a_result_after_a_cancel_is_never_put_in_force() {
    let mut h = robot_cell();
    let old = h.core.calibration().unwrap().id.clone();
    record_a_session(&mut h);
    let now = h.now();
    h.core
        .recalibration_input(now, Input::Cancel(Trigger::Button))
        .unwrap();
    h.apply();
    solved(&mut h, Ok(calibration(433.3, "field recalibration", None)));
    assert_eq!(h.core.calibration().unwrap().id, old);
    assert!(h.events().iter().all(|e| e["type"] != "recalibrated"));
}

#[test]
fn without_a_robot_a_recalibration_is_a_rebaseline_reported_at_once() {
    let mut h = Harness::new(options(true));
    h.connect();
    h.establish();
    h.frames(20, |f, c| {
        if f == 30 {
            c.world_from_component[0] = pose(6.0, 0.0, 0.0) * c.world_from_component[0];
        }
    });
    h.request("recalibrate", r#"{"request_id":"rc"}"#, false);
    assert_eq!(h.response("recalibrate")["status"], "ok");
    let e = h.events().pop().unwrap();
    assert_eq!(e["type"], "recalibrated");
    assert_eq!(e["components"], serde_json::json!(["fixture-a", "pallet"]));
    assert_eq!(h.layouts.last().unwrap().reason, "recalibration");
    assert_eq!(h.core.monitor().state(0).unwrap().status.as_str(), "ok");
    assert!(h.robot_actions.is_empty());
}

#[test]
fn a_commissioning_calibration_that_cannot_be_stored_is_not_in_force() {
    let mut h = Harness::new(options(false));
    h.calibration_fails = true;
    let now = h.now();
    h.core.install_calibration(
        now,
        calibration(431.3, "file:/etc/cellwatch/c.json", Some("ab")),
    );
    h.apply();
    assert!(h.core.calibration().is_none());
    assert_eq!(h.core.state().0, "fault");
    assert!(h.core.state().1.unwrap().contains("calibration store"));
}
