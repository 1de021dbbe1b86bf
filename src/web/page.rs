//! `/`: the live view's one HTML page, rendered from the `/api/state` object (`state`), so
//! the page and the API say the same. Self-contained (inline CSS and a few lines of script,
//! no external files): the script reloads the snapshot as soon as the last one arrived (at
//! most twice a second) and swaps in a fresh copy of the page's tables every second.
//!
//! Must not touch: sockets, the slot.

use serde_json::Value;

/// `&`, `<`, `>`, `"` and `'` escaped for HTML text and attribute values.
pub fn escape(s: &str) -> String {
    let mut out = String::with_capacity(s.len());
    for c in s.chars() {
        match c {
            '&' => out.push_str("&amp;"),
            '<' => out.push_str("&lt;"),
            '>' => out.push_str("&gt;"),
            '"' => out.push_str("&quot;"),
            '\'' => out.push_str("&#39;"),
            c => out.push(c),
        }
    }
    out
}

fn text(v: &Value) -> String {
    match v {
        Value::Null => "–".into(),
        Value::String(s) => escape(s),
        Value::Number(n) => match n.as_f64() {
            Some(f) if n.is_f64() => format!("{f:.3}"),
            _ => n.to_string(),
        },
        other => escape(&other.to_string()),
    }
}

fn fixed(v: &Value, digits: usize) -> String {
    match v.as_f64() {
        Some(f) => format!("{f:.digits$}"),
        None => "–".into(),
    }
}

/// The CSS class of a component's status.
fn status_class(c: &Value) -> &'static str {
    match (c["status"].as_str(), c["has_reference"].as_bool()) {
        (None, _) => "none",
        (Some("missing"), _) => "missing",
        (Some(_), Some(false)) => "establishing",
        (Some("ok"), _) => "ok",
        (Some("moved"), _) => "moved",
        _ => "none",
    }
}

const STYLE: &str = "
body{font-family:system-ui,sans-serif;margin:0;background:#15181c;color:#e8e8e8}
header{padding:8px 16px;background:#23272e;display:flex;gap:24px;align-items:baseline;flex-wrap:wrap}
header h1{font-size:18px;margin:0}
.state-running,.state-aiming{color:#5fd35f}.state-fault{color:#ff5a5a}.state-starting,.state-calibrating{color:#ffd24a}
main{display:flex;gap:16px;padding:12px 16px;align-items:flex-start;flex-wrap:wrap}
#frame{flex:3 1 640px;min-width:320px}
#frame img{width:100%;height:auto;background:#000;display:block;border:1px solid #333}
#live{flex:2 1 440px;min-width:300px;overflow-x:auto}
h2{font-size:15px;margin:14px 0 6px 0;color:#9fb3c8}
table{border-collapse:collapse;width:100%;font-size:13px}
th,td{border-bottom:1px solid #333;padding:3px 6px;text-align:left;white-space:nowrap}
th{white-space:normal;font-weight:600;color:#bcc}
td.n{text-align:right;font-variant-numeric:tabular-nums}
.ok{color:#5fd35f}.moved{color:#ff5a5a;font-weight:bold}.missing,.none{color:#aaa}.establishing{color:#ffd24a}
.dot{display:inline-block;width:10px;height:10px;border-radius:5px;margin-right:6px;background:currentColor}
.over{color:#ff5a5a;font-weight:bold}
code{font-size:12px;color:#c9d1d9}
.small{font-size:12px;color:#9aa}
";

/// The page's script: `q` keeps the page's own query (a `?token=`) on every request it makes.
const SCRIPT: &str = "
const q=location.search?location.search+'&':'?';
const img=document.getElementById('snap');
function next(){setTimeout(()=>{img.src='snapshot.jpg'+q+'t='+Date.now();},500);}
img.onload=next;img.onerror=()=>setTimeout(next,1500);
setInterval(()=>{fetch(location.pathname+location.search,{cache:'no-store'}).then(r=>r.ok?r.text():Promise.reject(r.status)).then(t=>{
const d=new DOMParser().parseFromString(t,'text/html');
for(const id of ['live','head']){const n=d.getElementById(id);if(n)document.getElementById(id).replaceWith(n);}
}).catch(()=>{});},1000);
";

/// The page for `state` (an `/api/state` object); `query` is the request's own query string
/// (kept on the snapshot's address so a `?token=` reaches it).
pub fn render(state: &Value, query: Option<&str>) -> String {
    let q = query.map_or(String::new(), |q| format!("?{}", escape(q)));
    let device = text(&state["device_id"]);
    let mut h = String::with_capacity(16 * 1024);
    h.push_str("<!DOCTYPE html>\n<html lang=\"en\"><head><meta charset=\"utf-8\">");
    h.push_str("<meta name=\"viewport\" content=\"width=device-width,initial-scale=1\">");
    h.push_str(&format!(
        "<title>cellwatch {device}</title><style>{STYLE}</style></head><body>"
    ));
    h.push_str(&header(state));
    h.push_str("<main><div id=\"frame\">");
    if state["frame"].is_null() {
        h.push_str("<p>No frame yet.</p>");
    }
    h.push_str(&format!(
        "<img id=\"snap\" src=\"snapshot.jpg{q}\" alt=\"the latest frame with its overlays\">"
    ));
    h.push_str(
        "<p class=\"small\">Markers: green used by a pose, orange not used; the cyan dot is a \
         marker's first corner. Axes: x red, y green, z blue. A component's frame shows its \
         status: green ok, red moved, grey missing, yellow no reference yet.</p></div>",
    );
    h.push_str(&live(state));
    h.push_str("</main>");
    h.push_str(&format!("<script>{SCRIPT}</script></body></html>\n"));
    h
}

fn header(state: &Value) -> String {
    let st = state["state"].as_str().unwrap_or("");
    let reason = state["reason"]
        .as_str()
        .map_or(String::new(), |r| format!(": {}", escape(r)));
    let frame = &state["frame"];
    let mqtt = &state["mqtt"];
    let mqtt_text = if mqtt["configured"].as_bool() == Some(true) {
        format!(
            "MQTT {}, outbox {}",
            if mqtt["connected"].as_bool() == Some(true) {
                "connected"
            } else {
                "<span class=\"over\">not connected</span>"
            },
            text(&mqtt["outbox"])
        )
    } else {
        "no MQTT".into()
    };
    format!(
        "<header id=\"head\"><h1>cellwatch {}</h1><span class=\"state-{}\">{}{}</span>\
         <span>{} fps</span><span>frame {}</span><span>{}</span><span class=\"small\">{}</span></header>",
        text(&state["device_id"]),
        escape(st),
        escape(st),
        reason,
        fixed(&state["fps"], 1),
        text(&frame["index"]),
        mqtt_text,
        escape(state["mode"].as_str().unwrap_or("")),
    )
}

fn over(value: &Value, threshold: &Value, digits: usize) -> String {
    let v = fixed(value, digits);
    match (value.as_f64(), threshold.as_f64()) {
        (Some(a), Some(t)) if a > t => format!("<span class=\"over\">{v}</span>"),
        _ => v,
    }
}

fn live(state: &Value) -> String {
    let mut h = String::from("<div id=\"live\">");
    h.push_str("<h2>Components</h2><table><tr><th>component</th><th>status</th><th>mm / limit</th><th>deg / limit</th><th>noise mm</th><th>tells mm</th><th>views</th></tr>");
    for c in state["components"].as_array().into_iter().flatten() {
        let class = status_class(c);
        let status = match class {
            "establishing" => format!("{} (no reference yet)", text(&c["status"])),
            "none" => "no state".into(),
            _ => text(&c["status"]),
        };
        let seen = if c["in_view"].as_bool() == Some(true) {
            if c["usable"].as_bool() == Some(true) {
                ""
            } else {
                " <span class=\"small\">(seen, not usable)</span>"
            }
        } else {
            " <span class=\"small\">(not in view)</span>"
        };
        h.push_str(&format!(
            "<tr><td>{}</td><td class=\"{class}\"><span class=\"dot\"></span>{status}{seen}</td>\
             <td class=\"n\">{} / {}</td><td class=\"n\">{} / {}</td><td class=\"n\">{}</td><td class=\"n\">{}</td><td class=\"n\">{}</td></tr>",
            text(&c["name"]),
            over(&c["distance_mm"], &c["threshold_mm"], 3),
            fixed(&c["threshold_mm"], 2),
            over(&c["angle_deg"], &c["threshold_deg"], 3),
            fixed(&c["threshold_deg"], 2),
            fixed(&c["noise_mm"], 3),
            fixed(&c["min_detectable_mm"], 3),
            text(&c["views"]),
        ));
    }
    let w = &state["world"];
    h.push_str(&format!(
        "<tr><td>{}</td><td>{}</td><td colspan=\"5\"></td></tr></table>",
        if w["rig"] == "world" {
            "world".to_string()
        } else {
            format!("{} (world)", text(&w["rig"]))
        },
        match (w["in_view"].as_bool(), w["usable"].as_bool()) {
            (Some(true), Some(true)) => "<span class=\"ok\">in view</span>",
            (Some(true), _) => "<span class=\"establishing\">seen, not usable</span>",
            _ => "<span class=\"missing\">not in view</span>",
        }
    ));
    if let Some(aim) = state["aim"].as_array().filter(|a| !a.is_empty()) {
        h.push_str("<h2>Aim (last second)</h2><table><tr><th>rig</th><th>seen</th><th>markers</th><th>side px</th><th>edge px</th><th>position std mm</th></tr>");
        for a in aim {
            h.push_str(&format!(
                "<tr><td>{}</td><td class=\"n\">{}/{}</td><td class=\"n\">{}</td><td class=\"n\">{}</td><td class=\"n\">{}</td><td class=\"n\">{}</td></tr>",
                text(&a["rig"]),
                text(&a["seen_frames"]),
                text(&a["frames"]),
                fixed(&a["markers"], 1),
                fixed(&a["marker_side_px"], 1),
                fixed(&a["edge_px"], 2),
                fixed(&a["position_sigma_mm"], 3),
            ));
        }
        h.push_str("</table>");
    }
    h.push_str("<h2>Rigs in view</h2><table><tr><th>rig</th><th>markers</th><th>rms px</th><th>usable</th><th>camera_from_rig mm</th></tr>");
    for r in state["rigs"].as_array().into_iter().flatten() {
        let t = &r["camera_from_rig"]["translation_mm"];
        h.push_str(&format!(
            "<tr><td>{}</td><td class=\"n\">{}</td><td class=\"n\">{}</td><td>{}</td><td class=\"n\">{}, {}, {}</td></tr>",
            text(&r["rig"]),
            text(&r["markers"]),
            fixed(&r["rms_px"], 3),
            if r["ambiguous"].as_bool() == Some(true) {
                "ambiguous"
            } else if r["usable"].as_bool() == Some(true) {
                "yes"
            } else {
                "no"
            },
            fixed(&t[0], 1),
            fixed(&t[1], 1),
            fixed(&t[2], 1),
        ));
    }
    h.push_str("</table>");
    h.push_str(&format!(
        "<h2>Last events</h2><p class=\"small\">{} since start</p><table><tr><th>time (UTC)</th><th>type</th><th>component</th><th>mm</th></tr>",
        text(&state["events_total"])
    ));
    for e in state["events"].as_array().into_iter().flatten().rev() {
        h.push_str(&format!(
            "<tr><td>{}</td><td>{}</td><td>{}</td><td class=\"n\">{}</td></tr>",
            // The time of day is enough beside the live frame; the date is in /api/state.
            escape(
                e["ts"]
                    .as_str()
                    .map_or("", |t| t.split_once('T').map_or(t, |(_, time)| time))
            ),
            text(&e["type"]),
            text(&e["component"]),
            fixed(&e["distance_mm"], 3),
        ));
    }
    h.push_str("</table><h2>Calibration in force</h2>");
    match state["calibration"].as_object() {
        None => h.push_str("<p class=\"small\">none</p>"),
        Some(c) => {
            h.push_str(&format!(
                "<table><tr><td>id</td><td><code>{}</code></td></tr><tr><td>since</td><td>{}</td></tr><tr><td>source</td><td>{}</td></tr>",
                text(&c["id"]),
                text(&c["ts"]),
                text(&c["source"])
            ));
            for key in ["base", "tool"] {
                let t = &c[key]["translation_mm"];
                if t.is_array() {
                    h.push_str(&format!(
                        "<tr><td>{key} mm</td><td class=\"n\">{}, {}, {}</td></tr>",
                        fixed(&t[0], 2),
                        fixed(&t[1], 2),
                        fixed(&t[2], 2)
                    ));
                }
            }
            h.push_str("</table>");
        }
    }
    let s = &state["stage_ms"];
    h.push_str(&format!(
        "<h2>Frame loop</h2><table><tr><td>frames</td><td class=\"n\">{}</td><td>dropped</td><td class=\"n\">{}</td></tr>\
         <tr><td>capture ms</td><td class=\"n\">{}</td><td>vision ms</td><td class=\"n\">{}</td></tr>\
         <tr><td>decide ms</td><td class=\"n\">{}</td><td>frame ms</td><td class=\"n\">{}</td></tr></table></div>",
        text(&state["frames"]),
        text(&state["dropped_frames"]),
        fixed(&s["capture"], 2),
        fixed(&s["vision"], 2),
        fixed(&s["decide"], 2),
        fixed(&s["frame"], 2),
    ));
    h
}
