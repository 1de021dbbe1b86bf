//! `/api/state`: what the live view knows, as one JSON object (docs/interfaces.md, 4.8). The
//! page (`page`) is rendered from the same object, so the two never disagree.
//!
//! Must not touch: the slot's buffers beyond a short read (`live`), sockets.

use serde_json::{json, Value};

use super::live::{LiveView, Status};
use crate::geometry::Pose;
use crate::monitor::ComponentState;

/// A number, or `null` when it is not finite (interfaces.md's convention).
fn num(v: f64) -> Value {
    if v.is_finite() {
        json!(v)
    } else {
        Value::Null
    }
}

fn round(v: f64, digits: i32) -> Value {
    let k = 10f64.powi(digits);
    num((v * k).round() / k)
}

/// A pose as interfaces.md 4.1 writes it.
pub fn pose_json(p: &Pose) -> Value {
    let t = p.translation.vector;
    let r = p.rotation.to_rotation_matrix();
    let m = r.matrix();
    json!({
        "translation_mm": [num(t.x), num(t.y), num(t.z)],
        "rotation": (0..3).map(|i| (0..3).map(|j| num(m[(i, j)])).collect::<Vec<_>>()).collect::<Vec<_>>(),
    })
}

/// What the rigs, components and status say now.
pub fn state_json(view: &LiveView) -> Value {
    let setup = view.setup();
    let status: Status = view.status();
    // Read the slot briefly: copy out only the small parts.
    let (frame, rigs, components, world) = view.with_frame(|f| {
        let age_ms = f.at.map(|t| t.elapsed().as_secs_f64() * 1e3);
        let frame = (f.seq > 0).then(|| {
            json!({
                "index": f.index,
                "monitor_s": round(f.monitor_s, 3),
                "width_px": f.image.width(),
                "height_px": f.image.height(),
                "age_ms": age_ms.map_or(Value::Null, |a| round(a, 1)),
            })
        });
        let rigs: Vec<Value> = f
            .observation
            .poses
            .iter()
            .filter_map(|p| {
                let rig = setup.rigs.get(p.rig_index)?;
                let markers = f
                    .observation
                    .markers
                    .iter()
                    .filter(|m| m.rig == Some(p.rig_index))
                    .count();
                Some(json!({
                    "rig": rig.name,
                    "markers": markers,
                    "rms_px": round(p.rms_px, 3),
                    "ambiguous": p.ambiguous,
                    "usable": f.usable.get(p.rig_index).copied().unwrap_or(false),
                    "camera_from_rig": pose_json(&p.camera_from_rig),
                }))
            })
            .collect();
        let components: Vec<Value> = setup
            .components
            .iter()
            .enumerate()
            .map(|(i, c)| {
                let state: Option<&ComponentState> = f.states.get(i).and_then(|s| s.as_ref());
                let in_view = f.observation.pose_of(c.rig_index).is_some();
                json!({
                    "name": c.name,
                    "rig": setup.rigs[c.rig_index].name,
                    "status": state.map(|s| s.status.as_str()),
                    "has_reference": state.is_some_and(|s| s.has_reference),
                    "distance_mm": state.map_or(Value::Null, |s| round(s.distance_mm, 3)),
                    "threshold_mm": num(c.threshold_mm),
                    "angle_deg": state.map_or(Value::Null, |s| round(s.angle_deg, 3)),
                    "threshold_deg": num(c.threshold_deg),
                    "noise_mm": state.map_or(Value::Null, |s| round(s.noise_mm, 4)),
                    "min_detectable_mm": state
                        .and_then(|s| s.min_detectable_mm)
                        .map_or(Value::Null, |v| round(v, 3)),
                    "min_detectable_deg": state
                        .and_then(|s| s.min_detectable_deg)
                        .map_or(Value::Null, |v| round(v, 3)),
                    "views": state.map_or(0, |s| s.views),
                    "in_view": in_view,
                    "usable": f.usable.get(c.rig_index).copied().unwrap_or(false),
                })
            })
            .collect();
        let world = json!({
            "rig": setup.rigs[setup.world_rig].name,
            "in_view": f.observation.pose_of(setup.world_rig).is_some(),
            "usable": f.usable.get(setup.world_rig).copied().unwrap_or(false),
        });
        (frame, rigs, components, world)
    });
    let stage = view.stage_ms();
    let events: Vec<Value> = status
        .events
        .iter()
        .map(|e| serde_json::from_str(e).unwrap_or_else(|_| Value::String(e.clone())))
        .collect();
    let calibration = status.calibration.as_ref().map(|c| {
        json!({
            "id": c.id,
            "ts": c.ts,
            "source": c.source,
            "base": c.base.clone().unwrap_or(Value::Null),
            "tool": c.tool.clone().unwrap_or(Value::Null),
        })
    });
    let aim: Vec<Value> = status
        .aim
        .iter()
        .map(|a| {
            json!({
                "rig": a.rig,
                "seen_frames": a.seen_frames,
                "frames": a.frames,
                "markers": round(a.markers, 2),
                "marker_side_px": a.marker_side_px.map_or(Value::Null, |v| round(v, 1)),
                "edge_px": a.edge_px.map_or(Value::Null, |v| round(v, 2)),
                "position_sigma_mm": a.position_sigma_mm.map_or(Value::Null, |v| round(v, 4)),
            })
        })
        .collect();
    json!({
        "device_id": setup.device_id,
        "mode": setup.mode,
        "state": status.state,
        "reason": status.reason,
        "frame": frame,
        "frames": view.frames(),
        "dropped_frames": status.dropped_frames,
        "fps": round(view.fps(), 2),
        "stage_ms": {
            "capture": round(stage.capture, 2),
            "vision": round(stage.vision, 2),
            "decide": round(stage.decide, 2),
            "frame": round(stage.frame, 2),
        },
        "mqtt": {
            "configured": setup.mqtt,
            "connected": status.mqtt_connected,
            "reconnects": status.reconnects,
            "outbox": status.outbox,
        },
        "world": world,
        "components": components,
        "rigs": rigs,
        "events_total": status.events_total,
        "events": events,
        "calibration": calibration,
        "aim": aim,
    })
}
