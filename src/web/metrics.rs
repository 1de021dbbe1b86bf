//! `/metrics`: the Prometheus text exposition format (version 0.0.4), every name prefixed
//! `cellwatch_` and carrying its unit (docs/interfaces.md, 3.13). Figures come from the slot's
//! atomics and the status the shell refreshes; nothing here touches the frame loop.
//!
//! Must not touch: sockets, the slot's pixels.

use std::fmt::Write;
use std::sync::atomic::Ordering;

use super::live::LiveView;
use crate::monitor::Status;

/// A label value escaped as the format asks (backslash, quote, newline).
fn label(v: &str) -> String {
    v.replace('\\', "\\\\")
        .replace('"', "\\\"")
        .replace('\n', "\\n")
}

fn value(v: f64) -> String {
    if v.is_nan() {
        "NaN".into()
    } else if v == f64::INFINITY {
        "+Inf".into()
    } else if v == f64::NEG_INFINITY {
        "-Inf".into()
    } else {
        format!("{v}")
    }
}

struct Out(String);

impl Out {
    fn family(&mut self, name: &str, kind: &str, help: &str) {
        let _ = writeln!(self.0, "# HELP {name} {help}");
        let _ = writeln!(self.0, "# TYPE {name} {kind}");
    }

    fn sample(&mut self, name: &str, labels: &[(&str, &str)], v: f64) {
        self.0.push_str(name);
        if !labels.is_empty() {
            self.0.push('{');
            for (i, (k, l)) in labels.iter().enumerate() {
                if i > 0 {
                    self.0.push(',');
                }
                let _ = write!(self.0, "{k}=\"{}\"", label(l));
            }
            self.0.push('}');
        }
        let _ = writeln!(self.0, " {}", value(v));
    }

    fn one(&mut self, name: &str, kind: &str, help: &str, v: f64) {
        self.family(name, kind, help);
        self.sample(name, &[], v);
    }
}

/// The metrics text.
pub fn render(view: &LiveView) -> String {
    let setup = view.setup();
    let status = view.status();
    let mut o = Out(String::with_capacity(4096));
    o.one(
        "cellwatch_up",
        "gauge",
        "1 while the process serves the live view.",
        1.0,
    );
    o.one(
        "cellwatch_uptime_s",
        "gauge",
        "Seconds since the live view started.",
        view.uptime_s(),
    );
    o.one(
        "cellwatch_frames_total",
        "counter",
        "Frames processed since start.",
        view.frames() as f64,
    );
    o.one(
        "cellwatch_dropped_frames_total",
        "counter",
        "Frames lost (unreadable, wrong size, a failing camera) since start.",
        status.dropped_frames as f64,
    );
    o.one(
        "cellwatch_fps",
        "gauge",
        "Frames processed per second (exponential average).",
        view.fps(),
    );
    let stage = view.stage_ms();
    o.family(
        "cellwatch_stage_ms",
        "gauge",
        "Time per frame in each stage, ms (exponential average): capture (waiting for and reading the frame), vision (detection and poses), decide (monitor and appliance), frame (vision + decide).",
    );
    for (name, v) in [
        ("capture", stage.capture),
        ("vision", stage.vision),
        ("decide", stage.decide),
        ("frame", stage.frame),
    ] {
        o.sample("cellwatch_stage_ms", &[("stage", name)], v);
    }
    o.one(
        "cellwatch_events_total",
        "counter",
        "Events raised since start.",
        status.events_total as f64,
    );
    o.one(
        "cellwatch_outbox_depth",
        "gauge",
        "Events waiting for the broker's acknowledgement.",
        status.outbox as f64,
    );
    o.one(
        "cellwatch_mqtt_connected",
        "gauge",
        "1 while connected to the MQTT broker (0 without [mqtt]).",
        if status.mqtt_connected { 1.0 } else { 0.0 },
    );
    o.one(
        "cellwatch_mqtt_reconnects_total",
        "counter",
        "Reconnections to the broker since start.",
        status.reconnects as f64,
    );
    o.family(
        "cellwatch_state",
        "gauge",
        "1 for the box's state (starting, running, calibrating, fault, aiming).",
    );
    o.sample("cellwatch_state", &[("state", &status.state)], 1.0);
    let (distances, angles, statuses) = view.with_frame(|f| {
        let mut d = Vec::new();
        let mut a = Vec::new();
        let mut s = Vec::new();
        for (i, c) in setup.components.iter().enumerate() {
            let state = f.states.get(i).and_then(|s| s.as_ref());
            d.push((c.name.clone(), state.map_or(f64::NAN, |s| s.distance_mm)));
            a.push((c.name.clone(), state.map_or(f64::NAN, |s| s.angle_deg)));
            s.push((c.name.clone(), state.map(|s| s.status)));
        }
        (d, a, s)
    });
    o.family(
        "cellwatch_component_distance_mm",
        "gauge",
        "Each component's distance from its reference, mm (NaN without a state).",
    );
    for (name, v) in &distances {
        o.sample(
            "cellwatch_component_distance_mm",
            &[("component", name)],
            *v,
        );
    }
    o.family(
        "cellwatch_component_angle_deg",
        "gauge",
        "Each component's rotation from its reference, deg (NaN without a state).",
    );
    for (name, v) in &angles {
        o.sample("cellwatch_component_angle_deg", &[("component", name)], *v);
    }
    o.family(
        "cellwatch_component_threshold_mm",
        "gauge",
        "Each component's threshold_mm.",
    );
    for c in &setup.components {
        o.sample(
            "cellwatch_component_threshold_mm",
            &[("component", &c.name)],
            c.threshold_mm,
        );
    }
    o.family(
        "cellwatch_component_status",
        "gauge",
        "1 for each component's status (ok, moved, missing), 0 for the others.",
    );
    for (name, s) in &statuses {
        for st in [Status::Ok, Status::Moved, Status::Missing] {
            o.sample(
                "cellwatch_component_status",
                &[("component", name), ("status", st.as_str())],
                if *s == Some(st) { 1.0 } else { 0.0 },
            );
        }
    }
    let r = &view.requests;
    o.one(
        "cellwatch_web_requests_total",
        "counter",
        "HTTP requests answered by the live view.",
        r.answered.load(Ordering::Relaxed) as f64,
    );
    o.one(
        "cellwatch_web_busy_total",
        "counter",
        "HTTP connections refused with 503 because every worker and queue place was taken.",
        r.busy.load(Ordering::Relaxed) as f64,
    );
    o.one(
        "cellwatch_web_snapshots_encoded_total",
        "counter",
        "Snapshots encoded (the others came from the cache).",
        r.snapshots_encoded.load(Ordering::Relaxed) as f64,
    );
    o.0
}
