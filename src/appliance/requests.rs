//! The core's answers to `…/request/<cmd>`: each request is checked (commands on, not
//! retained, within the rate, well formed, signed when a key is set) and answered on
//! `…/response/<cmd>`: `rebaseline`, `resync`, `status`, `calibration`, `recalibrate`,
//! `cancel` (docs/interfaces.md, "Requests").
//!
//! What keeps requests from hurting the box:
//! - a rate: a burst of [`REQUEST_BURST`], then [`REQUESTS_PER_S`] a second; beyond it a
//!   request is not looked at (one error response a second says so, one WARN line every 10 s
//!   counts them), so a flood costs the frame loop almost nothing;
//! - a rebaseline with no frame since the last one of the same selection changes nothing: it
//!   is answered with the last answer (`"coalesced": true`), no event and no layout write;
//! - a request is never left retained: after it is answered its topic is cleared (an empty
//!   retained message, where the broker's ACL allows), and a retained one (at a connect) is
//!   ignored and cleared. The clear's own echo is not taken for a request.
//!
//! Must not touch: the link, files.

use std::collections::VecDeque;

use serde_json::{Map, Value};

use super::{ApplianceCore, CoreError, Effect, LogLevel, Publish, Qos};
use crate::protocol::recalibration::{Input as RecalibrationInput, Trigger};
use crate::publish::requests::{parse_request, Request};
use crate::publish::{ComponentStatePayload, ResponsePayload};

/// Requests taken at once before the rate applies.
pub const REQUEST_BURST: f64 = 20.0;
/// Requests taken a second, sustained.
pub const REQUESTS_PER_S: f64 = 5.0;
/// How long the box takes a zero-byte message on a topic it cleared for the clear's echo, s.
const CLEAR_ECHO_S: f64 = 10.0;
/// The WARN line about requests over the rate comes at most this often, s.
const OVER_RATE_LOG_S: f64 = 10.0;

/// The request side's memory (see the module docs). Times are the wall clock's, Unix s: a
/// flood is a matter of real time, whatever the monitor's clock does.
#[derive(Debug, Clone)]
pub(super) struct RequestGuard {
    tokens: f64,
    refilled_unix_s: f64,
    over_rate: u64,
    over_rate_logged_unix_s: f64,
    over_rate_answered_unix_s: f64,
    /// Request topics cleared, and when.
    cleared: VecDeque<(String, f64)>,
    /// The last rebaseline's selection and answer, until the next frame.
    last_rebaseline: Option<(Option<String>, Map<String, Value>)>,
}

impl Default for RequestGuard {
    fn default() -> Self {
        RequestGuard {
            tokens: REQUEST_BURST,
            refilled_unix_s: f64::NEG_INFINITY,
            over_rate: 0,
            over_rate_logged_unix_s: f64::NEG_INFINITY,
            over_rate_answered_unix_s: f64::NEG_INFINITY,
            cleared: VecDeque::new(),
            last_rebaseline: None,
        }
    }
}

impl RequestGuard {
    /// Whether one more request may be taken at `unix_s`.
    fn take(&mut self, unix_s: f64) -> bool {
        let elapsed = (unix_s - self.refilled_unix_s).max(0.0);
        // The first request, and a clock that jumped: a full bucket.
        let refill = if elapsed.is_finite() {
            elapsed * REQUESTS_PER_S
        } else {
            REQUEST_BURST
        };
        self.tokens = (self.tokens + refill).min(REQUEST_BURST);
        self.refilled_unix_s = unix_s;
        if self.tokens >= 1.0 {
            self.tokens -= 1.0;
            true
        } else {
            false
        }
    }

    /// Whether a zero-byte message on `topic` is the echo of a clear.
    fn is_clear_echo(&mut self, topic: &str, unix_s: f64) -> bool {
        self.cleared.retain(|(_, at)| unix_s - at <= CLEAR_ECHO_S);
        match self.cleared.iter().position(|(t, _)| t == topic) {
            Some(at) => {
                self.cleared.remove(at);
                true
            }
            None => false,
        }
    }

    /// A frame was processed: a rebaseline would now take the new poses.
    pub(super) fn frame_seen(&mut self) {
        self.last_rebaseline = None;
    }
}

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
        let unix_s = self.now.unix_s;
        // A retained request would act again at every connect: never act on one, and clear it.
        if retained {
            if !payload.is_empty() {
                self.log(
                    LogLevel::Warn,
                    format!("ignored a retained request on {topic}; clearing it"),
                );
                self.clear_request_topic(topic);
            }
            return Ok(());
        }
        if payload.is_empty() && self.request_guard.is_clear_echo(topic, unix_s) {
            return Ok(());
        }
        if !self.request_guard.take(unix_s) {
            self.over_rate(&command, unix_s);
            return Ok(());
        }
        // Answered, so cleared: a request published retained while the box was connected
        // (the broker clears the flag for connected subscribers) does not come back.
        self.clear_request_topic(topic);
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
        let parsed = match parse_request(&command, payload, self.auth.as_mut(), unix_s) {
            Ok(p) => p,
            Err((id, e)) => {
                self.log(LogLevel::Warn, format!("refused request on {topic}: {e}"));
                self.respond(&command, &ResponsePayload::error(id, e.to_string()));
                return Ok(());
            }
        };
        // Stored before the request acts: a restart right after must still know it was seen.
        if let Some(auth) = &self.auth {
            self.effects.push(Effect::StoreSeenRequests(auth.seen()));
        }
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

    /// A request over the rate: counted, not looked at.
    fn over_rate(&mut self, command: &str, unix_s: f64) {
        let guard = &mut self.request_guard;
        guard.over_rate += 1;
        let log_now = unix_s - guard.over_rate_logged_unix_s >= OVER_RATE_LOG_S;
        let answer_now = unix_s - guard.over_rate_answered_unix_s >= 1.0;
        let count = guard.over_rate;
        if log_now {
            guard.over_rate_logged_unix_s = unix_s;
            guard.over_rate = 0;
        }
        if answer_now {
            guard.over_rate_answered_unix_s = unix_s;
        }
        if log_now {
            self.log(
                LogLevel::Warn,
                format!(
                    "{count} request(s) not taken: more than {REQUESTS_PER_S} a second (after a burst of {REQUEST_BURST})"
                ),
            );
        }
        if answer_now {
            self.respond(
                command,
                &ResponsePayload::error(
                    None,
                    format!(
                        "too many requests: at most {REQUESTS_PER_S} a second (after a burst of {REQUEST_BURST}); requests over the rate are not acted on"
                    ),
                ),
            );
        }
    }

    /// An empty retained message on a request topic, so nothing retained stays there; its
    /// echo is recognised for a while.
    fn clear_request_topic(&mut self, topic: &str) {
        if !self.connected {
            return;
        }
        self.request_guard
            .cleared
            .push_back((topic.to_string(), self.now.unix_s));
        // QoS 0: a lost clear only means the request comes back retained at the next
        // connect, where it is ignored and cleared again.
        self.effects.push(Effect::Publish(Publish {
            topic: topic.to_string(),
            payload: Vec::new(),
            qos: Qos::AtMostOnce,
            retain: true,
            outbox_seq: None,
        }));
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
        if let Some((selection, answer)) = &self.request_guard.last_rebaseline {
            if *selection == component {
                let mut answer = answer.clone();
                answer.insert("coalesced".into(), Value::Bool(true));
                return Ok(Ok(answer));
            }
        }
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
        self.request_guard.last_rebaseline = Some((component, result.clone()));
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
                let mut p = ComponentStatePayload::new(
                    &s,
                    spec.threshold_mm,
                    spec.threshold_deg,
                    self.now.unix_s,
                );
                p.note = self.component_note(i);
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
