//! The core's side of field recalibration: each input (the button's long press,
//! `request/recalibrate`, a cancel, time passing, what the robot room saw) goes to the
//! recalibration machine (`protocol::recalibration`), and its actions are carried out: answers,
//! the state, the rebaseline, the robot actions (for the robot room, as effects), the install of
//! a calibration that passed the gate, and the report (`recalibrated` or
//! `recalibration_failed`). An install is stored by the shell first; the report waits for the
//! outcome, so a calibration that could not be stored is never reported as in force.
//!
//! Must not touch: the robot, the session files, the solve.

use serde_json::{Map, Value};

use super::{ApplianceCore, CalibrationSummary, CoreError, Effect, LogLevel, Now, StoreKind};
use crate::calibrate::record::CalibrationRecord;
use crate::geometry::Pose;
use crate::protocol::recalibration::{
    Action as RecalibrationAction, Input as RecalibrationInput, Outcome, Phase, SolveOutcome,
};
use crate::publish::{CalibrationChange, EventPayload, ResponsePayload};

/// A calibration handed to the shell to store, and what waits for the outcome.
#[derive(Debug)]
pub(super) struct Storing {
    record: CalibrationRecord,
    previous: Option<CalibrationRecord>,
    /// The recalibration's report, when the install was one's (a file's import has none).
    report: Option<Outcome>,
    from_recalibration: bool,
}

impl ApplianceCore {
    /// One input to field recalibration, and its actions carried out. A response goes to the
    /// request topic of the input (`cancel` or `recalibrate`).
    pub fn recalibration_input(
        &mut self,
        now: Now,
        input: RecalibrationInput,
    ) -> Result<(), CoreError> {
        self.now = now;
        let command = match input {
            RecalibrationInput::Cancel(_) => "cancel",
            _ => "recalibrate",
        };
        let actions = self.recalibration.on(now.monitor_s, input);
        self.carry_out(actions, command)
    }

    /// The solve and gate of the recorded session: a calibration that passed (put in force
    /// when the machine says so), or why it failed.
    pub fn recalibration_solved(
        &mut self,
        now: Now,
        result: Result<CalibrationRecord, String>,
    ) -> Result<(), CoreError> {
        let outcome = match result {
            // A result that comes after a cancel is not put in force by a later install.
            Ok(record) => {
                if matches!(self.recalibration.phase(), Phase::Solving { .. }) {
                    self.pending_install = Some(record);
                }
                SolveOutcome::Passed
            }
            Err(reason) => SolveOutcome::Failed(reason),
        };
        self.recalibration_input(now, RecalibrationInput::Solved(outcome))
    }

    /// Puts `record` in force (a commissioning calibration from the config's file): the shell
    /// stores it, then `…/calibration` and `…/info` are published again.
    pub fn install_calibration(&mut self, now: Now, record: CalibrationRecord) {
        self.now = now;
        self.begin_storing(record, false);
    }

    /// Where the recalibration stands.
    pub fn recalibration_phase(&self) -> &Phase {
        self.recalibration.phase()
    }

    pub fn is_recalibrating(&self) -> bool {
        self.recalibration.is_busy()
    }

    fn begin_storing(&mut self, record: CalibrationRecord, from_recalibration: bool) {
        self.effects.push(Effect::StoreCalibration(record.clone()));
        self.storing = Some(Storing {
            record,
            previous: self.calibration.clone(),
            report: None,
            from_recalibration,
        });
    }

    /// The shell stored the calibration of [`Effect::StoreCalibration`] as `version`, or could
    /// not (`Err` with why).
    pub fn calibration_stored(&mut self, result: Result<u64, String>) -> Result<(), CoreError> {
        let Some(storing) = self.storing.take() else {
            return Ok(());
        };
        let installed = match result {
            Ok(version) => {
                self.store_ok(StoreKind::Calibration);
                let record = storing.record;
                self.log(
                    LogLevel::Info,
                    format!(
                        "calibration {} ({}) in force, version {version}",
                        record.id, record.source
                    ),
                );
                self.calibration_history
                    .push(CalibrationSummary::of(version, &record));
                self.put_calibration_in_force(record)?;
                self.publish_calibration();
                self.publish_info();
                Ok(self.change_against(storing.previous.as_ref()))
            }
            Err(e) => {
                let message = if storing.from_recalibration {
                    format!(
                        "the new calibration could not be stored ({e}); the old one stays in force"
                    )
                } else {
                    format!(
                        "calibration {} could not be stored ({e})",
                        storing.record.id
                    )
                };
                self.store_failed(StoreKind::Calibration, e);
                Err(message)
            }
        };
        if let Some(outcome) = storing.report {
            self.report(outcome, Some(installed));
        }
        Ok(())
    }

    /// Carries out the recalibration machine's actions; `command` is the request topic a
    /// response goes to.
    fn carry_out(
        &mut self,
        actions: Vec<RecalibrationAction>,
        command: &str,
    ) -> Result<(), CoreError> {
        // An install that failed before it reached the store (nothing to install).
        let mut not_installed: Option<String> = None;
        for action in actions {
            match action {
                RecalibrationAction::Respond {
                    request_id,
                    accepted,
                    message,
                } => {
                    let response = if accepted {
                        let mut result = Map::new();
                        result.insert("message".into(), Value::from(message));
                        ResponsePayload::ok(request_id, result)
                    } else {
                        ResponsePayload::error(request_id, message)
                    };
                    self.respond(command, &response);
                }
                RecalibrationAction::SetState(state) => {
                    self.calibrating = state == "calibrating";
                    self.state_changed();
                }
                RecalibrationAction::Rebaseline => {
                    self.rebaselined.clear();
                    let outcome = self.monitor.rebaseline(None)?;
                    if !outcome.events.is_empty() {
                        self.store_layout("recalibration");
                    }
                    for e in outcome.events.iter() {
                        self.monitor_event(e);
                        if let Some(spec) = e.component.and_then(|i| self.monitor.spec(i)) {
                            self.rebaselined.push(spec.name.clone());
                        }
                    }
                    for i in 0..self.monitor.component_count() {
                        self.publish_component_state(i);
                    }
                }
                RecalibrationAction::Install => match self.pending_install.take() {
                    None => not_installed = Some("no solved calibration to install".into()),
                    Some(record) => self.begin_storing(record, true),
                },
                RecalibrationAction::Report(outcome) => {
                    match self.storing.as_mut() {
                        // The report waits for the store's answer.
                        Some(storing) if storing.from_recalibration && storing.report.is_none() => {
                            storing.report = Some(outcome)
                        }
                        _ => {
                            let installed = not_installed.take().map(Err);
                            self.report(outcome, installed);
                        }
                    }
                }
                // The program, the recording and the solve are the robot room's.
                robot @ (RecalibrationAction::StartProgram(_)
                | RecalibrationAction::StopProgram
                | RecalibrationAction::BeginRecording
                | RecalibrationAction::EndRecording
                | RecalibrationAction::Solve) => self.effects.push(Effect::Robot(robot)),
            }
        }
        Ok(())
    }

    /// How the recalibration ended: the event, the log line, the LED's result.
    fn report(&mut self, outcome: Outcome, installed: Option<Result<CalibrationChange, String>>) {
        let (succeeded, kind, reason, change) = match (outcome, installed) {
            (Outcome::Recalibrated { .. }, Some(Err(reason))) => {
                (false, "recalibration_failed", Some(reason), None)
            }
            (Outcome::Recalibrated { .. }, Some(Ok(change))) => {
                (true, "recalibrated", None, Some(change))
            }
            (Outcome::Recalibrated { .. }, None) => (true, "recalibrated", None, None),
            (Outcome::Failed(reason), _) => (false, "recalibration_failed", Some(reason), None),
        };
        self.last_recalibration = Some((succeeded, self.now.monitor_s));
        self.acknowledged.clear();
        let line = match (&reason, &change) {
            (Some(r), _) => format!("{kind}: {r}"),
            (None, Some(c)) => format!(
                "{kind}: calibration {} in force (base moved {:.3} mm, {:.4} deg; tool {:.3} mm \
                 against {}); rebaselined {}",
                c.id,
                c.base_change_mm.unwrap_or(0.0),
                c.base_change_deg.unwrap_or(0.0),
                c.tool_change_mm.unwrap_or(0.0),
                c.previous_id.as_deref().unwrap_or("no calibration before"),
                self.rebaselined.join(", ")
            ),
            (None, None) => format!("{kind}: rebaselined {}", self.rebaselined.join(", ")),
        };
        self.log(
            if succeeded {
                LogLevel::Info
            } else {
                LogLevel::Warn
            },
            line,
        );
        let components = std::mem::take(&mut self.rebaselined);
        let unix_s = self.now.unix_s;
        self.emit(|id| {
            let mut e = EventPayload::other(id, kind, None, unix_s);
            e.reason = reason;
            e.components = Some(components);
            e.calibration = change;
            e
        });
    }

    /// The calibration in force against `previous`: how far base and tool moved.
    fn change_against(&self, previous: Option<&CalibrationRecord>) -> CalibrationChange {
        let now = self.calibration.as_ref();
        let transforms = |c: Option<&CalibrationRecord>| c.and_then(|c| c.transforms().ok());
        let (new, old) = (transforms(now), transforms(previous));
        let delta = |pick: fn(&(Pose, Pose)) -> &Pose| match (&new, &old) {
            (Some(n), Some(o)) => {
                let (n, o) = (pick(n), pick(o));
                let r = (n.translation.vector - o.translation.vector).norm();
                let a = o.rotation.angle_to(&n.rotation).to_degrees();
                (Some(r), Some(a))
            }
            _ => (None, None),
        };
        let (base_change_mm, base_change_deg) = delta(|p| &p.0);
        let (tool_change_mm, tool_change_deg) = delta(|p| &p.1);
        CalibrationChange {
            id: now.map_or(String::new(), |c| c.id.clone()),
            previous_id: previous.map(|c| c.id.clone()),
            base_change_mm,
            base_change_deg,
            tool_change_mm,
            tool_change_deg,
            held_out_rms_mm: now
                .and_then(|c| c.result.get("held_out"))
                .and_then(|h| h.get("rms_mm"))
                .and_then(Value::as_f64),
        }
    }
}
