//! Command requests (`…/request/<cmd>`): parsing, validation and authentication. A request
//! that is malformed, unknown, unauthenticated, stale or replayed is an error the shell answers
//! on `…/response/<cmd>`; it never changes anything and never panics.
//!
//! Payload (UTF-8 JSON object, at most [`MAX_REQUEST_BYTES`]; an empty payload is `{}`):
//! `{"request_id": "any string echoed in the response", ...command fields}`. Commands:
//! `rebaseline` (`{"component": name}` for one component, all without), `recalibrate`,
//! `cancel`, `resync`, `status`, `calibration`.
//!
//! With `[mqtt] command_key_file` set, every request is signed: the payload is
//! `{"request": "<the request JSON as a string>", "hmac": "<hex HMAC-SHA256 of that string>"}`
//! and the inner request must carry `"cmd": "<cmd>"` (the command of the topic, so a signed
//! request cannot be replayed on another command's topic), `"device": "<device_id>"` and
//! `"prefix": "<prefix>"` (the box it was signed for, so it cannot be replayed on another box
//! sharing the key) and `"ts": <Unix seconds>` no further than 60 s from the box's clock. A
//! request seen once (same MAC) within twice that window is refused as a replay; the list of
//! seen MACs is the core's to keep across restarts ([`CommandAuth::seen`],
//! [`CommandAuth::restore_seen`]). The key is the bytes of the key file, whitespace trimmed,
//! at least 16 bytes.

use std::collections::VecDeque;

use hmac::{Hmac, Mac};
use serde_json::{Map, Value};
use sha2::Sha256;

/// Largest request payload accepted, bytes.
pub const MAX_REQUEST_BYTES: usize = 16 * 1024;
/// How far a signed request's `ts` may be from the box's clock, s.
pub const MAX_REQUEST_AGE_S: f64 = 60.0;
/// Shortest command key, bytes.
pub const MIN_KEY_BYTES: usize = 16;

/// A command the appliance knows.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Request {
    /// Accept the current layout as the reference: every component, or the one named.
    Rebaseline {
        component: Option<String>,
    },
    Recalibrate,
    Cancel,
    /// Republish every retained state.
    Resync,
    Status,
    /// The calibration history.
    Calibration,
}

/// A valid request and its id.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ParsedRequest {
    pub request_id: Option<String>,
    pub request: Request,
}

/// Why a request was refused (the response's `error`).
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum RequestError {
    #[error("unknown command '{0}' (known: rebaseline, recalibrate, cancel, resync, status, calibration)")]
    UnknownCommand(String),
    #[error("the payload is {0} bytes, more than the {MAX_REQUEST_BYTES} accepted")]
    TooLarge(usize),
    #[error("the payload is not UTF-8 JSON: {0}")]
    NotJson(String),
    #[error("the payload must be a JSON object (for no arguments: {{}})")]
    NotAnObject,
    #[error("field '{field}': {message}")]
    BadField { field: String, message: String },
    #[error("not authenticated: {0}")]
    Unauthenticated(String),
}

/// How long a seen MAC is remembered, s: a request is fresh for `MAX_REQUEST_AGE_S` either
/// side of the box's clock.
pub const SEEN_REQUEST_MEMORY_S: f64 = 2.0 * MAX_REQUEST_AGE_S;

/// A signed request admitted once: its MAC and when it came (the box's clock, Unix s).
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct SeenRequest {
    pub received_unix_s: f64,
    /// 64 hex digits.
    pub hmac: String,
}

/// The command key, the box requests must be signed for, and the recently seen signed
/// requests.
#[derive(Debug, Clone)]
pub struct CommandAuth {
    key: Vec<u8>,
    /// (prefix, device_id) every signed request must name.
    bound_to: (String, String),
    recent: VecDeque<(f64, Vec<u8>)>,
    /// The seen list of before a restart was lost at this time (Unix s): a request signed
    /// before it may have been acted on, so it is refused.
    not_signed_before_unix_s: Option<f64>,
}

impl CommandAuth {
    /// A key from the bytes of a key file (whitespace trimmed).
    pub fn from_key_file_bytes(bytes: &[u8]) -> Result<CommandAuth, String> {
        let text = bytes.trim_ascii();
        if text.len() < MIN_KEY_BYTES {
            return Err(format!(
                "the key is {} bytes; at least {MIN_KEY_BYTES} are needed (e.g. `openssl rand -hex 32 > command.key`)",
                text.len()
            ));
        }
        Ok(CommandAuth {
            key: text.to_vec(),
            bound_to: (String::new(), String::new()),
            recent: VecDeque::new(),
            not_signed_before_unix_s: None,
        })
    }

    /// The box whose requests this key checks: each must name this prefix and device id.
    pub fn bind(&mut self, prefix: &str, device_id: &str) {
        self.bound_to = (prefix.to_string(), device_id.to_string());
    }

    /// The signed requests admitted within [`SEEN_REQUEST_MEMORY_S`] of the last one, oldest
    /// first: what must survive a restart.
    pub fn seen(&self) -> Vec<SeenRequest> {
        self.recent
            .iter()
            .map(|(t, mac)| SeenRequest {
                received_unix_s: *t,
                hmac: hex(mac),
            })
            .collect()
    }

    /// Puts back the seen list kept from before a restart (entries that are not 64 hex digits
    /// are dropped: their requests were not authentic anyway).
    pub fn restore_seen(&mut self, seen: &[SeenRequest]) {
        self.recent = seen
            .iter()
            .filter(|s| s.received_unix_s.is_finite())
            .filter_map(|s| Some((s.received_unix_s, unhex(&s.hmac)?)))
            .collect();
    }

    /// The kept seen list could not be read at `at_unix_s`: until the window has passed, a
    /// request signed before then is refused.
    pub fn seen_list_lost(&mut self, at_unix_s: f64) {
        self.not_signed_before_unix_s = Some(at_unix_s);
    }

    /// The hex HMAC-SHA256 of `text` under this key (what a sender computes).
    pub fn sign(&self, text: &str) -> String {
        let mut mac = Hmac::<Sha256>::new_from_slice(&self.key).expect("HMAC takes any key length");
        mac.update(text.as_bytes());
        hex(&mac.finalize().into_bytes())
    }

    /// Checks the envelope and returns the inner request; past the MAC check an error carries
    /// the inner request's id (it is authentic, so it may be echoed).
    fn open(
        &mut self,
        command: &str,
        envelope: &Map<String, Value>,
        now_unix_s: f64,
    ) -> Result<Map<String, Value>, (Option<String>, RequestError)> {
        let outer_id = envelope
            .get("request_id")
            .and_then(Value::as_str)
            .map(str::to_string);
        let (inner, mac) = self.verify(envelope).map_err(|e| (outer_id, e))?;
        let inner_id = inner
            .get("request_id")
            .and_then(Value::as_str)
            .map(str::to_string);
        self.admit(command, inner, mac, now_unix_s)
            .map_err(|e| (inner_id, e))
    }

    /// The inner request of an envelope whose MAC verifies, and the MAC.
    fn verify(
        &self,
        envelope: &Map<String, Value>,
    ) -> Result<(Map<String, Value>, Vec<u8>), RequestError> {
        let unauth = |m: &str| RequestError::Unauthenticated(m.to_string());
        let text = envelope
            .get("request")
            .and_then(Value::as_str)
            .ok_or_else(|| unauth("a signed request is {\"request\": \"<request JSON>\", \"hmac\": \"<hex>\"}; 'request' is missing or not a string"))?;
        let mac_hex = envelope
            .get("hmac")
            .and_then(Value::as_str)
            .ok_or_else(|| unauth("'hmac' is missing or not a string"))?;
        let given = unhex(mac_hex).ok_or_else(|| unauth("'hmac' is not 64 hex digits"))?;
        let mut mac = Hmac::<Sha256>::new_from_slice(&self.key).expect("HMAC takes any key length");
        mac.update(text.as_bytes());
        mac.verify_slice(&given).map_err(|_| {
            unauth("the HMAC does not match (wrong key, or the request text was changed)")
        })?;
        let inner: Value = serde_json::from_str(text)
            .map_err(|e| RequestError::NotJson(format!("the signed request: {e}")))?;
        match inner {
            Value::Object(inner) => Ok((inner, given)),
            _ => Err(RequestError::NotAnObject),
        }
    }

    /// An authentic request for `command`, fresh and not seen before.
    fn admit(
        &mut self,
        command: &str,
        inner: Map<String, Value>,
        given: Vec<u8>,
        now_unix_s: f64,
    ) -> Result<Map<String, Value>, RequestError> {
        let unauth = |m: &str| RequestError::Unauthenticated(m.to_string());
        match inner.get("cmd").and_then(Value::as_str) {
            Some(c) if c == command => {}
            Some(c) => {
                return Err(unauth(&format!(
                    "signed for command '{c}', sent to '{command}'"
                )))
            }
            None => return Err(unauth("the signed request has no \"cmd\"")),
        }
        let (prefix, device_id) = &self.bound_to;
        for (field, expected) in [("device", device_id), ("prefix", prefix)] {
            match inner.get(field).and_then(Value::as_str) {
                Some(v) if v == expected.as_str() => {}
                Some(v) => {
                    return Err(unauth(&format!(
                        "signed for {field} '{}', this box's is '{expected}' (keys are per box)",
                        v.escape_debug()
                    )))
                }
                None => {
                    return Err(unauth(&format!(
                        "the signed request has no \"{field}\" (this box's is '{expected}')"
                    )))
                }
            }
        }
        let ts = inner
            .get("ts")
            .and_then(Value::as_f64)
            .ok_or_else(|| unauth("the signed request has no numeric \"ts\" (Unix seconds)"))?;
        let age = now_unix_s - ts;
        if !age.is_finite() || age.abs() > MAX_REQUEST_AGE_S {
            return Err(unauth(&format!(
                "its ts is {} s from this box's clock; at most {MAX_REQUEST_AGE_S} s are accepted (check the clocks)",
                crate::limits::compact(age)
            )));
        }
        if let Some(lost) = self.not_signed_before_unix_s {
            if now_unix_s - lost > SEEN_REQUEST_MEMORY_S {
                self.not_signed_before_unix_s = None;
            } else if ts < lost {
                return Err(unauth(
                    "signed before this box's start, whose list of seen requests was lost: it may have been acted on; sign it again",
                ));
            }
        }
        while self
            .recent
            .front()
            .is_some_and(|(t, _)| *t < now_unix_s - SEEN_REQUEST_MEMORY_S)
        {
            self.recent.pop_front();
        }
        if self.recent.iter().any(|(_, m)| *m == given) {
            return Err(unauth("this request was already received (a replay)"));
        }
        self.recent.push_back((now_unix_s, given));
        Ok(inner)
    }
}

fn hex(bytes: &[u8]) -> String {
    bytes.iter().map(|b| format!("{b:02x}")).collect()
}

fn unhex(text: &str) -> Option<Vec<u8>> {
    if text.len() != 64 || !text.is_ascii() {
        return None;
    }
    (0..32)
        .map(|i| u8::from_str_radix(&text[2 * i..2 * i + 2], 16).ok())
        .collect()
}

/// Parses the request `payload` sent to `…/request/<command>`. The error comes with the
/// request id when one could be read, for the response.
pub fn parse_request(
    command: &str,
    payload: &[u8],
    auth: Option<&mut CommandAuth>,
    now_unix_s: f64,
) -> Result<ParsedRequest, (Option<String>, RequestError)> {
    let fail = |e| (None, e);
    if payload.len() > MAX_REQUEST_BYTES {
        return Err(fail(RequestError::TooLarge(payload.len())));
    }
    let text =
        std::str::from_utf8(payload).map_err(|e| fail(RequestError::NotJson(e.to_string())))?;
    let value: Value = if text.trim().is_empty() {
        Value::Object(Map::new())
    } else {
        serde_json::from_str(text).map_err(|e| fail(RequestError::NotJson(e.to_string())))?
    };
    let Value::Object(outer) = value else {
        return Err(fail(RequestError::NotAnObject));
    };
    let fields = match auth {
        Some(auth) => auth.open(command, &outer, now_unix_s)?,
        None => outer,
    };
    let request_id = match fields.get("request_id") {
        None | Some(Value::Null) => None,
        Some(Value::String(s)) if s.len() <= 128 => Some(s.clone()),
        Some(Value::String(_)) => {
            return Err(fail(RequestError::BadField {
                field: "request_id".into(),
                message: "longer than 128 characters".into(),
            }))
        }
        Some(Value::Number(n)) => Some(n.to_string()),
        Some(_) => {
            return Err(fail(RequestError::BadField {
                field: "request_id".into(),
                message: "must be a string".into(),
            }))
        }
    };
    let with_id = |e| (request_id.clone(), e);
    let allowed: &[&str] = match command {
        "rebaseline" => &["component"],
        "recalibrate" | "cancel" | "resync" | "status" | "calibration" => &[],
        other => return Err(with_id(RequestError::UnknownCommand(other.to_string()))),
    };
    for key in fields.keys() {
        if !["request_id", "cmd", "ts", "device", "prefix"].contains(&key.as_str())
            && !allowed.contains(&key.as_str())
        {
            return Err(with_id(RequestError::BadField {
                field: key.clone(),
                message: format!(
                    "'{command}' takes {}",
                    if allowed.is_empty() {
                        "no fields".to_string()
                    } else {
                        allowed.join(", ")
                    }
                ),
            }));
        }
    }
    let request = match command {
        "rebaseline" => {
            let component = match fields.get("component") {
                None | Some(Value::Null) => None,
                Some(Value::String(s)) if !s.is_empty() => Some(s.clone()),
                Some(_) => {
                    return Err(with_id(RequestError::BadField {
                        field: "component".into(),
                        message: "must be a component's name".into(),
                    }))
                }
            };
            Request::Rebaseline { component }
        }
        "recalibrate" => Request::Recalibrate,
        "cancel" => Request::Cancel,
        "resync" => Request::Resync,
        "status" => Request::Status,
        _ => Request::Calibration,
    };
    Ok(ParsedRequest {
        request_id,
        request,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    const NOW: f64 = 1_765_630_000.0;

    fn err(command: &str, payload: &str) -> String {
        parse_request(command, payload.as_bytes(), None, NOW)
            .unwrap_err()
            .1
            .to_string()
    }

    #[test]
    fn requests_parse_with_their_id_and_arguments() {
        let r = parse_request(
            "rebaseline",
            br#"{"request_id":"r7","component":"pallet"}"#,
            None,
            NOW,
        )
        .unwrap();
        assert_eq!(r.request_id.as_deref(), Some("r7"));
        assert_eq!(
            r.request,
            Request::Rebaseline {
                component: Some("pallet".into())
            }
        );
        let r = parse_request("status", b"", None, NOW).unwrap();
        assert_eq!(
            r,
            ParsedRequest {
                request_id: None,
                request: Request::Status
            }
        );
    }

    #[test]
    fn malformed_requests_say_what_is_wrong() {
        assert!(err("reboot", "{}").contains("unknown command 'reboot'"));
        assert!(err("status", "[1,2]").contains("JSON object"));
        assert!(err("status", "{nope").contains("not UTF-8 JSON"));
        assert!(parse_request("status", &[0xff, 0xfe], None, NOW)
            .unwrap_err()
            .1
            .to_string()
            .contains("UTF-8"));
        assert!(err("rebaseline", r#"{"component": 3}"#).contains("'component'"));
        assert!(err("status", r#"{"component": "a"}"#).contains("takes no fields"));
        let big = format!("{{\"request_id\": \"{}\"}}", "x".repeat(MAX_REQUEST_BYTES));
        assert!(err("status", &big).contains("bytes"));
        // The id still reaches the response of a bad request.
        let (id, _) =
            parse_request("status", br#"{"request_id":"q","x":1}"#, None, NOW).unwrap_err();
        assert_eq!(id.as_deref(), Some("q"));
    }

    fn signed(auth: &CommandAuth, inner: &str) -> String {
        serde_json::json!({"request": inner, "hmac": auth.sign(inner)}).to_string()
    }

    fn auth_for_cell_a(key: &[u8]) -> CommandAuth {
        let mut auth = CommandAuth::from_key_file_bytes(key).unwrap();
        auth.bind("cellwatch", "cell-a");
        auth
    }

    #[test]
    fn signed_requests_are_checked_for_key_command_age_and_replay() {
        let mut auth = auth_for_cell_a(b"0123456789abcdef0123\n");
        let inner = format!(
            r#"{{"cmd":"rebaseline","device":"cell-a","prefix":"cellwatch","ts":{NOW},"component":"pallet"}}"#
        );
        let payload = signed(&auth, &inner);
        let r =
            parse_request("rebaseline", payload.as_bytes(), Some(&mut auth), NOW + 1.0).unwrap();
        assert_eq!(
            r.request,
            Request::Rebaseline {
                component: Some("pallet".into())
            }
        );
        let e = |auth: &mut CommandAuth, cmd: &str, payload: &str| {
            parse_request(cmd, payload.as_bytes(), Some(auth), NOW + 2.0)
                .unwrap_err()
                .1
                .to_string()
        };
        assert!(e(&mut auth, "rebaseline", &payload).contains("replay"));
        assert!(e(&mut auth, "status", &payload).contains("signed for command 'rebaseline'"));
        let other = CommandAuth::from_key_file_bytes(b"another key of enough length").unwrap();
        assert!(e(&mut auth, "rebaseline", &signed(&other, &inner)).contains("does not match"));
        let old = format!(
            r#"{{"cmd":"status","device":"cell-a","prefix":"cellwatch","ts":{}}}"#,
            NOW - 300.0
        );
        let old = signed(&auth, &old);
        assert!(e(&mut auth, "status", &old).contains("60 s"));
        assert!(e(&mut auth, "status", r#"{"cmd":"status"}"#).contains("'request' is missing"));
        let tampered = payload.replace("pallet", "fixture");
        assert!(e(&mut auth, "rebaseline", &tampered).contains("does not match"));
        assert!(CommandAuth::from_key_file_bytes(b"short")
            .unwrap_err()
            .contains("16"));
    }

    /// Issue 17, defect 5: a request signed for another box (device id or prefix) is refused,
    /// and one that names none.
    #[test]
    fn a_signed_request_is_bound_to_its_box() {
        let mut auth = auth_for_cell_a(b"one key shared by two boxes");
        let e = |auth: &mut CommandAuth, inner: &str| {
            parse_request("status", signed(auth, inner).as_bytes(), Some(auth), NOW)
                .unwrap_err()
                .1
                .to_string()
        };
        let other =
            format!(r#"{{"cmd":"status","device":"other-cell","prefix":"cellwatch","ts":{NOW}}}"#);
        assert!(
            e(&mut auth, &other).contains("signed for device 'other-cell', this box's is 'cell-a'")
        );
        let plant =
            format!(r#"{{"cmd":"status","device":"cell-a","prefix":"plant-2","ts":{NOW}}}"#);
        assert!(e(&mut auth, &plant).contains("signed for prefix 'plant-2'"));
        let unbound = format!(r#"{{"cmd":"status","ts":{NOW}}}"#);
        assert!(e(&mut auth, &unbound).contains("no \"device\" (this box's is 'cell-a')"));
        let own =
            format!(r#"{{"cmd":"status","device":"cell-a","prefix":"cellwatch","ts":{NOW}}}"#);
        assert!(parse_request(
            "status",
            signed(&auth, &own).as_bytes(),
            Some(&mut auth),
            NOW
        )
        .is_ok());
    }

    /// Issue 17, defect 4 (the parser's half): the seen list carried over a restart refuses a
    /// replay; a lost list refuses what was signed before the start, for the window only.
    #[test]
    fn the_seen_list_survives_a_restart_and_a_lost_one_closes_the_window() {
        let key = b"0123456789abcdef0123";
        let mut auth = auth_for_cell_a(key);
        let inner =
            format!(r#"{{"cmd":"status","device":"cell-a","prefix":"cellwatch","ts":{NOW}}}"#);
        let payload = signed(&auth, &inner);
        parse_request("status", payload.as_bytes(), Some(&mut auth), NOW).unwrap();
        let kept = auth.seen();
        assert_eq!(kept.len(), 1);
        let mut restarted = auth_for_cell_a(key);
        restarted.restore_seen(&kept);
        let again = parse_request(
            "status",
            payload.as_bytes(),
            Some(&mut restarted),
            NOW + 8.0,
        );
        assert!(again.unwrap_err().1.to_string().contains("replay"));
        let mut lost = auth_for_cell_a(key);
        lost.seen_list_lost(NOW + 5.0);
        let again = parse_request("status", payload.as_bytes(), Some(&mut lost), NOW + 8.0);
        assert!(again.unwrap_err().1.to_string().contains("was lost"));
        let fresh = format!(
            r#"{{"cmd":"status","device":"cell-a","prefix":"cellwatch","ts":{}}}"#,
            NOW + 9.0
        );
        assert!(parse_request(
            "status",
            signed(&lost, &fresh).as_bytes(),
            Some(&mut lost),
            NOW + 9.0
        )
        .is_ok());
    }
}
