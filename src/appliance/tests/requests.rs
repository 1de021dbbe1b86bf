//! Every request: answered, or refused with why, changing nothing.

use super::*;

/// A cell with fixture-a pushed 6 mm (moved), connected, commands on.
fn moved_cell(auth: Option<CommandAuth>) -> Harness {
    let mut h = Harness::restored(options(true), Restored::default(), auth);
    h.connect();
    h.establish();
    h.frames(20, |f, c| {
        if f == 30 {
            c.world_from_component[0] = pose(6.0, 0.0, 0.0) * c.world_from_component[0];
        }
    });
    assert_eq!(h.core.monitor().state(0).unwrap().status.as_str(), "moved");
    h
}

#[test]
fn each_request_is_answered_or_refused_with_why() {
    // (command, payload, expected status, what the answer must hold)
    let cases: &[(&str, &str, &str, &str)] = &[
        (
            "status",
            r#"{"request_id":"s"}"#,
            "ok",
            r#""state":"running""#,
        ),
        ("status", "", "ok", r#""outbox":"#),
        (
            "rebaseline",
            r#"{"request_id":"all"}"#,
            "ok",
            r#""rebaselined":["fixture-a","pallet"]"#,
        ),
        (
            "rebaseline",
            r#"{"request_id":"one","component":"fixture-a"}"#,
            "ok",
            r#""rebaselined":["fixture-a"]"#,
        ),
        (
            "rebaseline",
            r#"{"request_id":"x","component":"lathe"}"#,
            "error",
            "no component 'lathe' (known: fixture-a, pallet)",
        ),
        (
            "resync",
            r#"{"request_id":"r"}"#,
            "ok",
            r#""request_id":"r""#,
        ),
        (
            "calibration",
            r#"{"request_id":"c"}"#,
            "ok",
            r#""history":[]"#,
        ),
        (
            "recalibrate",
            r#"{"request_id":"rc"}"#,
            "ok",
            r#""message":"#,
        ),
        (
            "cancel",
            r#"{"request_id":"cc"}"#,
            "error",
            "no recalibration is running",
        ),
        ("status", "this is not json", "error", "not UTF-8 JSON"),
        ("status", "[1, 2]", "error", "JSON object"),
        (
            "reboot",
            r#"{"request_id":"u"}"#,
            "error",
            "unknown command",
        ),
        (
            "status",
            r#"{"request_id":"b","verbose":true}"#,
            "error",
            "verbose",
        ),
    ];
    for (command, payload, status, holds) in cases {
        let mut h = moved_cell(None);
        h.request(command, payload, false);
        let r = h.response(command);
        assert_eq!(r["status"], *status, "{command} {payload}: {r}");
        assert!(r.to_string().contains(holds), "{command} {payload}: {r}");
        if *status == "error" {
            assert_eq!(
                h.core.monitor().state(0).unwrap().status.as_str(),
                "moved",
                "{command} {payload} changed something"
            );
        }
    }
}

#[test]
fn a_rebaseline_stores_the_layout_and_tells_the_new_references() {
    let mut h = moved_cell(None);
    let layouts = h.layouts.len();
    h.request(
        "rebaseline",
        r#"{"request_id":"one","component":"fixture-a"}"#,
        false,
    );
    assert_eq!(h.layouts.len(), layouts + 1);
    assert_eq!(h.layouts.last().unwrap().reason, "rebaseline");
    assert_eq!(
        h.event_types().last().unwrap(),
        "reference_established:fixture-a"
    );
    assert_eq!(h.core.monitor().state(0).unwrap().status.as_str(), "ok");
    let state = h
        .last_on("cellwatch/cell-a/component/fixture-a/state")
        .unwrap();
    assert_eq!(state.json()["status"], "ok");
    // Nothing in view: nothing rebaselined, said so.
    h.frames(1, |_, c| c.hidden = vec![true, true]);
    let now = h.now();
    h.frames(400, |_, c| c.hidden = vec![true, true]);
    assert!(h.now().monitor_s > now.monitor_s + 30.0);
    h.request("rebaseline", r#"{"request_id":"none"}"#, false);
    assert!(h.response("rebaseline")["error"]
        .as_str()
        .unwrap()
        .contains("no component is in view"));
}

#[test]
fn refused_requests_change_nothing_retained_ones_get_no_answer() {
    // Commands off: refused.
    let mut h = Harness::new(options(false));
    h.connect();
    h.establish();
    h.request("rebaseline", "{}", false);
    assert!(h.response("rebaseline")["error"]
        .as_str()
        .unwrap()
        .contains("commands are disabled"));
    // A retained request is never acted on and gets no answer.
    let mut h = moved_cell(None);
    h.request("rebaseline", r#"{"request_id":"kept"}"#, true);
    assert!(h.responses("rebaseline").is_empty());
    assert_eq!(h.core.monitor().state(0).unwrap().status.as_str(), "moved");
    assert!(h.logs_contain("ignored a retained request"));
}

#[test]
fn with_a_key_only_signed_fresh_unseen_requests_act() {
    let key = b"a test key of thirty-two bytes!!";
    let auth = CommandAuth::from_key_file_bytes(key).unwrap();
    let mut h = moved_cell(Some(CommandAuth::from_key_file_bytes(key).unwrap()));
    let now = h.now().unix_s;
    let signed = |auth: &CommandAuth, inner: &str| {
        serde_json::json!({"request": inner, "hmac": auth.sign(inner)}).to_string()
    };
    h.request("rebaseline", r#"{"request_id":"plain"}"#, false);
    assert!(h.response("rebaseline")["error"]
        .as_str()
        .unwrap()
        .contains("not authenticated"));
    let inner = format!(
        r#"{{"cmd":"rebaseline","device":"cell-a","prefix":"cellwatch","ts":{now},"request_id":"forged"}}"#
    );
    let forged = CommandAuth::from_key_file_bytes(b"the wrong key, also long enough").unwrap();
    h.request("rebaseline", &signed(&forged, &inner), false);
    assert!(h.response("rebaseline")["error"]
        .as_str()
        .unwrap()
        .contains("does not match"));
    let stale = format!(
        r#"{{"cmd":"rebaseline","device":"cell-a","prefix":"cellwatch","ts":{},"request_id":"old"}}"#,
        now - 120.0
    );
    h.request("rebaseline", &signed(&auth, &stale), false);
    assert!(h.response("rebaseline")["error"]
        .as_str()
        .unwrap()
        .contains("60 s"));
    // Signed for another command's topic: refused.
    let other = format!(
        r#"{{"cmd":"status","device":"cell-a","prefix":"cellwatch","ts":{now},"request_id":"moved-topic"}}"#
    );
    h.request("rebaseline", &signed(&auth, &other), false);
    assert_eq!(h.response("rebaseline")["status"], "error");
    assert_eq!(h.core.monitor().state(0).unwrap().status.as_str(), "moved");
    // The right one acts, once.
    let good = format!(
        r#"{{"cmd":"rebaseline","device":"cell-a","prefix":"cellwatch","ts":{now},"request_id":"good","component":"fixture-a"}}"#
    );
    let effects_before = h.effects.len();
    h.request("rebaseline", &signed(&auth, &good), false);
    // Its MAC is kept before it acts (the layout write of the rebaseline comes after).
    let kept_at = h.effects[effects_before..]
        .iter()
        .position(|e| matches!(e, Effect::StoreSeenRequests(_)))
        .expect("the seen list is stored");
    let layout_at = h.effects[effects_before..]
        .iter()
        .position(|e| matches!(e, Effect::StoreLayout(_)))
        .unwrap();
    assert!(kept_at < layout_at);
    assert_eq!(h.seen_requests.len(), 1);
    let r = h.response("rebaseline");
    assert_eq!(
        (r["status"].as_str(), r["request_id"].as_str()),
        (Some("ok"), Some("good")),
        "{r}"
    );
    assert_eq!(h.core.monitor().state(0).unwrap().status.as_str(), "ok");
    h.request("rebaseline", &signed(&auth, &good), false);
    assert!(h.response("rebaseline")["error"]
        .as_str()
        .unwrap()
        .contains("replay"));
    // Restarted with the kept list (issue 17, defect 4): still a replay, 8 s later.
    let restored = Restored {
        seen_requests: h.seen_requests.clone(),
        ..Restored::default()
    };
    let mut again = Harness::restored(
        options(true),
        restored,
        Some(CommandAuth::from_key_file_bytes(key).unwrap()),
    );
    again.connect();
    again.establish();
    again.frames(80, |_, _| {});
    again.request("rebaseline", &signed(&auth, &good), false);
    assert!(again.response("rebaseline")["error"]
        .as_str()
        .unwrap()
        .contains("replay"));
    // Signed for another box that shares the key (defect 5): refused.
    let elsewhere = good
        .replace("cell-a", "other-cell")
        .replace("good", "elsewhere");
    again.request("rebaseline", &signed(&auth, &elsewhere), false);
    assert!(again.response("rebaseline")["error"]
        .as_str()
        .unwrap()
        .contains("signed for device 'other-cell'"));
}

#[test]
fn a_lost_seen_list_refuses_what_was_signed_before_the_start() {
    let key = b"a test key of thirty-two bytes!!";
    let auth = CommandAuth::from_key_file_bytes(key).unwrap();
    let restored = Restored {
        seen_requests_lost: Some(("requests-seen.json: expected value".into(), T0_UNIX_S)),
        ..Restored::default()
    };
    let mut h = Harness::restored(
        options(true),
        restored,
        Some(CommandAuth::from_key_file_bytes(key).unwrap()),
    );
    h.connect();
    h.establish();
    let inner = format!(
        r#"{{"cmd":"status","device":"cell-a","prefix":"cellwatch","ts":{}}}"#,
        T0_UNIX_S - 5.0
    );
    let signed = serde_json::json!({"request": inner, "hmac": auth.sign(&inner)}).to_string();
    h.request("status", &signed, false);
    assert!(h.response("status")["error"]
        .as_str()
        .unwrap()
        .contains("list of seen requests was lost"));
}

/// Issue 17, defect 2: a flood of 1000 rebaselines between two frames takes the burst, then
/// nothing; every one taken after the first is coalesced (no frame between): one layout
/// write, one set of `reference_established` events; a few error responses say why.
#[test]
fn a_request_flood_is_held_to_the_rate_and_rebaselines_coalesce() {
    let mut h = moved_cell(None);
    let layouts = h.layouts.len();
    let events = h.events().len();
    for k in 0..1000 {
        h.request("rebaseline", &format!(r#"{{"request_id":"f{k}"}}"#), false);
    }
    let answers = h.responses("rebaseline");
    let ok: Vec<&Value> = answers.iter().filter(|r| r["status"] == "ok").collect();
    assert_eq!(ok.len(), 20, "the burst");
    assert!(
        ok[1..].iter().all(|r| r["coalesced"] == true),
        "{:?}",
        ok[1]
    );
    assert_eq!(ok[0]["coalesced"], Value::Null);
    let refused: Vec<&Value> = answers.iter().filter(|r| r["status"] == "error").collect();
    assert_eq!(refused.len(), 1, "one error answer a second");
    assert!(refused[0]["error"]
        .as_str()
        .unwrap()
        .contains("too many requests"));
    assert_eq!(h.layouts.len(), layouts + 1);
    assert_eq!(h.events().len(), events + 2, "{:?}", h.event_types());
    // A second later, five more are taken; after a frame a rebaseline acts again.
    h.frames(10, |_, _| {});
    for k in 0..10 {
        h.request("status", &format!(r#"{{"request_id":"s{k}"}}"#), false);
    }
    let taken = h
        .responses("status")
        .iter()
        .filter(|r| r["status"] == "ok")
        .count();
    assert_eq!(taken, 5);
    h.frames(10, |_, _| {});
    h.request("rebaseline", r#"{"request_id":"after"}"#, false);
    let r = h.response("rebaseline");
    assert_eq!(
        (r["status"].as_str(), &r["coalesced"]),
        (Some("ok"), &Value::Null),
        "{r}"
    );
    assert_eq!(h.layouts.len(), layouts + 2);
}

/// Issue 17, defect 6: a request is cleared from the broker once answered (an empty retained
/// message, QoS 0), a retained one is ignored and cleared, and the clear's echo is no request.
#[test]
fn requests_are_cleared_and_a_retained_one_never_acts() {
    let mut h = moved_cell(None);
    let clears = |h: &Harness| {
        h.published
            .iter()
            .filter(|p| {
                p.topic == "cellwatch/cell-a/request/rebaseline" && p.retain && p.payload.is_empty()
            })
            .count()
    };
    h.request(
        "rebaseline",
        r#"{"request_id":"kept","component":"pallet"}"#,
        true,
    );
    assert!(h.responses("rebaseline").is_empty());
    assert_eq!(h.core.monitor().state(0).unwrap().status.as_str(), "moved");
    assert_eq!(clears(&h), 1);
    // The echo of the clear (zero bytes, not retained for a connected subscriber): nothing.
    h.request("rebaseline", "", false);
    assert!(h.responses("rebaseline").is_empty());
    assert_eq!(h.core.monitor().state(0).unwrap().status.as_str(), "moved");
    // An ordinary request acts and is cleared (it may have been published retained).
    h.request(
        "rebaseline",
        r#"{"request_id":"live","component":"pallet"}"#,
        false,
    );
    assert_eq!(h.response("rebaseline")["status"], "ok");
    assert_eq!(clears(&h), 2);
    // A zero-byte request that is no echo is a request (`{}`).
    h.frames(1, |_, _| {});
    h.request("status", "", false);
    assert_eq!(h.response("status")["status"], "ok");
}

#[test]
fn status_and_calibration_answer_what_the_box_knows() {
    let restored = Restored {
        calibration: Some(calibration(432.1, "field recalibration", None)),
        calibration_history: vec![
            CalibrationSummary::of(
                1,
                &calibration(431.3, "file:/etc/cellwatch/c.json", Some("ab")),
            ),
            CalibrationSummary::of(2, &calibration(432.1, "field recalibration", None)),
        ],
        ..Restored::default()
    };
    let mut h = Harness::restored(options(true), restored, None);
    h.connect();
    h.establish();
    h.request("status", r#"{"request_id":"s"}"#, false);
    let r = h.response("status");
    assert_eq!(r["components"]["pallet"]["status"], "ok");
    assert_eq!(
        r["outbox"], 2,
        "the two events are not acknowledged yet: {r}"
    );
    assert_eq!(r["reconnects"], 0);
    h.request("calibration", r#"{"request_id":"c"}"#, false);
    let r = h.response("calibration");
    let in_force = calibration(432.1, "field recalibration", None).id;
    assert_eq!(r["in_force"], in_force.as_str());
    let history = r["history"].as_array().unwrap();
    assert_eq!(history.len(), 2);
    assert_eq!(history[0]["source"], "file:/etc/cellwatch/c.json");
    assert_eq!(
        (
            history[0]["in_force"].as_bool(),
            history[1]["in_force"].as_bool()
        ),
        (Some(false), Some(true))
    );
    assert!(h.core.has_calibration_file("ab"));
    assert!(!h.core.has_calibration_file("cd"));
    // resync: every retained topic again.
    let before = h.published.len();
    h.request("resync", "{}", false);
    let again: Vec<&str> = h.published[before..]
        .iter()
        .filter(|p| p.retain)
        .map(|p| p.topic.as_str())
        .collect();
    assert!(
        again.contains(&"cellwatch/cell-a/calibration") && again.contains(&"cellwatch/cell-a/info"),
        "{again:?}"
    );
}
