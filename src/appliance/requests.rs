//! The core's answers to `…/request/<cmd>`: each request is checked (commands on, not
//! retained, well formed, signed when a key is set) and answered on `…/response/<cmd>`:
//! `rebaseline`, `resync`, `status`, `calibration`, `recalibrate`, `cancel`
//! (docs/interfaces.md, "Requests").
//!
//! Must not touch: the link, files.

use serde_json::{Map, Value};

use super::{ApplianceCore, CoreError, LogLevel};
use crate::protocol::recalibration::{Input as RecalibrationInput, Trigger};
use crate::publish::requests::{parse_request, Request};
use crate::publish::{ComponentStatePayload, ResponsePayload};

impl ApplianceCore {
    pub(super) fn respond(&mut self, command: &str, response: &ResponsePayload) {
        let topic = self.topics.response(command);
        self.publish_json(topic, response, false);
    }

    /// A message on the request topics.
    pub(super) fn on_request(
        &mut self,
        topic: &str,
        payload: &[u8],
        retained: bool,
    ) -> Result<(), CoreError> {
        let Some(command) = self.topics.command_of(topic).map(str::to_string) else {
            return Ok(());
        };
        // A retained request would act again at every connect: never act on one.
        if retained {
            self.log(
                LogLevel::Warn,
                format!("ignored a retained request on {topic}"),
            );
            return Ok(());
        }
        if !self.options.commands {
            self.respond(
                &command,
                &ResponsePayload::error(
                    None,
                    "commands are disabled on this box ([mqtt] commands = false)",
                ),
            );
            return Ok(());
        }
        let parsed = match parse_request(&command, payload, self.auth.as_mut(), self.now.unix_s) {
            Ok(p) => p,
            Err((id, e)) => {
                self.log(LogLevel::Warn, format!("refused request on {topic}: {e}"));
                self.respond(&command, &ResponsePayload::error(id, e.to_string()));
                return Ok(());
            }
        };
        let id = parsed.request_id.clone();
        let result = match parsed.request {
            Request::Rebaseline { component } => match self.rebaseline_request(component)? {
                Ok(result) => result,
                Err(message) => {
                    self.respond(&command, &ResponsePayload::error(id, message));
                    return Ok(());
                }
            },
            Request::Resync => {
                self.republish_all();
                Map::new()
            }
            Request::Status => self.status(),
            Request::Calibration => self.calibration_history_answer(),
            Request::Recalibrate => {
                let trigger = Trigger::Request { request_id: id };
                return self.recalibration_input(self.now, RecalibrationInput::Start(trigger));
            }
            Request::Cancel => {
                let trigger = Trigger::Request { request_id: id };
                return self.recalibration_input(self.now, RecalibrationInput::Cancel(trigger));
            }
        };
        self.respond(&command, &ResponsePayload::ok(id, result));
        Ok(())
    }

    /// `rebaseline` (every component in view, or the one named): the answer's fields, or why
    /// nothing was rebaselined.
    fn rebaseline_request(
        &mut self,
        component: Option<String>,
    ) -> Result<Result<Map<String, Value>, String>, CoreError> {
        let which = match &component {
            None => None,
            Some(name) => match self.options.components.iter().position(|c| c.name == *name) {
                Some(i) => Some(i),
                None => {
                    let known: Vec<&str> = self
                        .options
                        .components
                        .iter()
                        .map(|c| c.name.as_str())
                        .collect();
                    return Ok(Err(format!(
                        "no component '{name}' (known: {})",
                        known.join(", ")
                    )));
                }
            },
        };
        let outcome = self.monitor.rebaseline(which)?;
        if outcome.events.is_empty() {
            return Ok(Err(
                "no component is in view now: nothing was rebaselined".into()
            ));
        }
        self.store_layout("rebaseline");
        let mut done = Vec::new();
        for e in outcome.events.iter() {
            self.monitor_event(e);
            if let Some(spec) = e.component.and_then(|i| self.monitor.spec(i)) {
                done.push(Value::from(spec.name.clone()));
            }
        }
        let skipped: Vec<Value> = outcome
            .not_visible
            .iter()
            .filter_map(|i| self.monitor.spec(*i).map(|s| Value::from(s.name.clone())))
            .collect();
        for i in 0..self.monitor.component_count() {
            self.publish_component_state(i);
        }
        let mut result = Map::new();
        result.insert("rebaselined".into(), Value::Array(done));
        result.insert("not_visible".into(), Value::Array(skipped));
        Ok(Ok(result))
    }

    /// `status`: the state, each component's state, the outbox and the reconnects.
    fn status(&self) -> Map<String, Value> {
        let mut result = Map::new();
        let (state, fault) = self.state();
        result.insert("state".into(), Value::from(state));
        result.insert("fault".into(), fault.map_or(Value::Null, Value::from));
        let mut components = Map::new();
        for i in 0..self.monitor.component_count() {
            if let (Some(s), Some(spec)) = (self.monitor.state(i), self.monitor.spec(i)) {
                let p = ComponentStatePayload::new(
                    &s,
                    spec.threshold_mm,
                    spec.threshold_deg,
                    self.now.unix_s,
                );
                components.insert(
                    spec.name.clone(),
                    serde_json::to_value(p).expect("serialises"),
                );
            }
        }
        result.insert("components".into(), Value::Object(components));
        result.insert("outbox".into(), Value::from(self.outbox_len()));
        result.insert("reconnects".into(), Value::from(self.reconnects));
        result
    }

    /// `calibration`: the calibration in force and every stored one, oldest first.
    fn calibration_history_answer(&self) -> Map<String, Value> {
        // The newest stored version is the one in force (`store::calibration`).
        let newest = self.calibration_history.last().map(|h| h.version);
        let list: Vec<Value> = self
            .calibration_history
            .iter()
            .map(|c| {
                serde_json::json!({
                    "version": c.version,
                    "id": c.id,
                    "ts": c.ts,
                    "source": c.source,
                    "in_force": Some(c.version) == newest,
                })
            })
            .collect();
        let mut result = Map::new();
        result.insert(
            "in_force".into(),
            self.calibration
                .as_ref()
                .map_or(Value::Null, |c| Value::from(c.id.clone())),
        );
        result.insert("history".into(), Value::from(list));
        result
    }
}
