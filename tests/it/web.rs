//! The live view (`[web]`) of `cellwatch run` and `cellwatch aim`, as processes, through real
//! sockets with hand-written HTTP/1.1 requests: the routes and their status codes (404, 405,
//! 400), the token refused (401) and accepted, a listen address beyond loopback refused
//! without `token_file`, `/metrics` parsed as Prometheus text, `/api/state` holding the
//! components, the snapshots decoded, a slow client that does not block the others, 100
//! concurrent clients each answered (200 or 503), and the frame loop's rate with ten clients
//! polling the page against none.

use std::collections::BTreeMap;
use std::io::{Read, Write};
use std::net::TcpStream;
use std::path::Path;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use crate::broker::{free_port, Broker};
use crate::support::{scratch_dir, Process};

/// A small cell (960x540, two components), rendered until stopped; `extra` is appended to the
/// run config (its `[web]`, `[mqtt]`).
fn write_cell(dir: &Path, extra: &str) {
    let demo = Path::new(env!("CARGO_MANIFEST_DIR")).join("demo");
    std::fs::copy(demo.join("rigs.toml"), dir.join("rigs.toml")).unwrap();
    std::fs::write(
        dir.join("scenario.toml"),
        "fps = 10.0\nsupersampling = 2\ncamera_position_mm = [350.0, -450.0, 800.0]\ncamera_target_mm = [20.0, 60.0, 0.0]\n\
         [[component]]\nrig = \"fixture-a\"\ntranslation_mm = [230.0, 60.0, 0.0]\nrotation_deg = [0.0, 0.0, 10.0]\n\
         [[component]]\nrig = \"pallet\"\ntranslation_mm = [-170.0, 150.0, 0.0]\n",
    )
    .unwrap();
    std::fs::write(
        dir.join("run.toml"),
        format!(
            "device_id = \"t-cell\"\nstate_dir = \"state\"\nrigs = \"rigs.toml\"\n\
             [camera]\nsource = \"sim:scenario.toml\"\nfps = 10.0\nwidth_px = 960\nheight_px = 540\n\
             [world]\nboard = \"world\"\n\
             [[component]]\nname = \"fixture-a\"\nboard = \"fixture-a\"\n\
             [[component]]\nname = \"pallet\"\nboard = \"pallet\"\n{extra}"
        ),
    )
    .unwrap();
}

fn start(dir: &Path, command: &str, args: &[&str]) -> Process {
    Command::new(env!("CARGO_BIN_EXE_cellwatch"))
        .arg(command)
        .arg("--config")
        .arg(dir.join("run.toml"))
        .args(args)
        .stdout(Stdio::piped())
        .stderr(Stdio::from(
            std::fs::File::create(dir.join(format!("{command}.log"))).unwrap(),
        ))
        .spawn()
        .map(Process::new)
        .expect("start cellwatch")
}

/// One answer: status, headers (names lower-cased), body.
#[derive(Debug)]
struct Answer {
    status: u16,
    headers: BTreeMap<String, String>,
    body: Vec<u8>,
}

impl Answer {
    fn text(&self) -> String {
        String::from_utf8_lossy(&self.body).into_owned()
    }
}

/// Sends `raw` as it is and reads the answer to the end (the server closes).
fn exchange(port: u16, raw: &[u8]) -> std::io::Result<Answer> {
    let mut s = TcpStream::connect(("127.0.0.1", port))?;
    s.set_read_timeout(Some(Duration::from_secs(20)))?;
    s.write_all(raw)?;
    let mut bytes = Vec::new();
    s.read_to_end(&mut bytes)?;
    parse_answer(&bytes)
}

fn parse_answer(bytes: &[u8]) -> std::io::Result<Answer> {
    let bad = |m: &str| std::io::Error::new(std::io::ErrorKind::InvalidData, m.to_string());
    let end = bytes
        .windows(4)
        .position(|w| w == b"\r\n\r\n")
        .ok_or_else(|| bad("no end of head"))?;
    let head = String::from_utf8_lossy(&bytes[..end]);
    let mut lines = head.split("\r\n");
    let status_line = lines.next().unwrap_or("");
    let status = status_line
        .strip_prefix("HTTP/1.1 ")
        .and_then(|r| r.get(..3))
        .and_then(|c| c.parse().ok())
        .ok_or_else(|| bad(status_line))?;
    let headers: BTreeMap<String, String> = lines
        .filter_map(|l| l.split_once(':'))
        .map(|(k, v)| (k.trim().to_ascii_lowercase(), v.trim().to_string()))
        .collect();
    let body = bytes[end + 4..].to_vec();
    // A HEAD answer's length is the GET's, without the body.
    if let (Some(len), false) = (headers.get("content-length"), body.is_empty()) {
        assert_eq!(len.parse::<usize>().unwrap(), body.len(), "{head}");
    }
    Ok(Answer {
        status,
        headers,
        body,
    })
}

fn get_with(port: u16, path: &str, headers: &str) -> Answer {
    exchange(
        port,
        format!("GET {path} HTTP/1.1\r\nHost: 127.0.0.1\r\n{headers}\r\n").as_bytes(),
    )
    .unwrap_or_else(|e| panic!("GET {path}: {e}"))
}

fn get(port: u16, path: &str) -> Answer {
    get_with(port, path, "")
}

/// Waits until the view shows a frame and both components have a reference.
fn wait_ready(port: u16, query: &str, log: &Path) -> serde_json::Value {
    let until = Instant::now() + Duration::from_secs(90);
    loop {
        if let Ok(a) = exchange(
            port,
            format!("GET /api/state{query} HTTP/1.1\r\nHost: x\r\n\r\n").as_bytes(),
        ) {
            if a.status == 200 {
                let v: serde_json::Value = serde_json::from_slice(&a.body).unwrap();
                let established = v["components"]
                    .as_array()
                    .is_some_and(|c| c.iter().all(|c| c["has_reference"] == true));
                if !v["frame"].is_null() && established {
                    return v;
                }
            }
        }
        assert!(
            Instant::now() < until,
            "the live view never showed the cell: {}",
            std::fs::read_to_string(log).unwrap_or_default()
        );
        std::thread::sleep(Duration::from_millis(200));
    }
}

/// Prometheus text: `# HELP`/`# TYPE` lines, then `name{labels} value` samples. Returns the
/// samples (name with labels -> value); panics naming the line that is not the format.
fn parse_prometheus(text: &str) -> BTreeMap<String, f64> {
    let mut typed = std::collections::BTreeSet::new();
    let mut samples = BTreeMap::new();
    for line in text.lines() {
        if line.is_empty() {
            continue;
        }
        if let Some(rest) = line.strip_prefix("# ") {
            let mut parts = rest.splitn(3, ' ');
            let (kind, name) = (parts.next().unwrap(), parts.next().unwrap());
            assert!(matches!(kind, "HELP" | "TYPE"), "{line}");
            if kind == "TYPE" {
                let t = parts.next().unwrap();
                assert!(
                    matches!(t, "counter" | "gauge" | "histogram" | "summary" | "untyped"),
                    "{line}"
                );
                typed.insert(name.to_string());
            }
            continue;
        }
        let (series, value) = line.rsplit_once(' ').unwrap_or_else(|| panic!("{line}"));
        let name = series.split('{').next().unwrap();
        assert!(
            name.chars()
                .all(|c| c.is_ascii_alphanumeric() || c == '_' || c == ':')
                && name.starts_with("cellwatch_"),
            "metric name {name:?}: {line}"
        );
        assert!(typed.contains(name), "{name} sampled before its TYPE line");
        if let Some(labels) = series.strip_prefix(name) {
            if !labels.is_empty() {
                assert!(labels.starts_with('{') && labels.ends_with('}'), "{line}");
                for pair in labels[1..labels.len() - 1].split(',') {
                    let (k, v) = pair.split_once('=').unwrap_or_else(|| panic!("{line}"));
                    assert!(k.chars().all(|c| c.is_ascii_alphanumeric() || c == '_'));
                    assert!(v.starts_with('"') && v.ends_with('"'), "{line}");
                }
            }
        }
        let v = match value {
            "NaN" => f64::NAN,
            "+Inf" => f64::INFINITY,
            "-Inf" => f64::NEG_INFINITY,
            v => v.parse().unwrap_or_else(|_| panic!("value of {line}")),
        };
        samples.insert(series.to_string(), v);
    }
    samples
}

fn frames_total(port: u16, query: &str) -> f64 {
    let m = parse_prometheus(&get(port, &format!("/metrics{query}")).text());
    m["cellwatch_frames_total"]
}

#[test]
fn the_live_view_serves_the_page_the_state_the_metrics_and_snapshots() {
    let broker = Broker::start("web_routes");
    let dir = scratch_dir("web_routes");
    let port = free_port();
    write_cell(
        &dir,
        &format!(
            "[mqtt]\nurl = \"mqtt://127.0.0.1:{}\"\n[web]\nlisten = \"127.0.0.1:{port}\"\n",
            broker.port
        ),
    );
    let _run = start(&dir, "run", &[]);
    let mut state = wait_ready(port, "", &dir.join("run.log"));
    // The events come with the status part, refreshed every 0.5 s after the frame part that
    // shows the references: wait for that refresh.
    let until = Instant::now() + Duration::from_secs(10);
    while state["events"].as_array().is_none_or(|e| e.len() < 2) && Instant::now() < until {
        std::thread::sleep(Duration::from_millis(200));
        state = wait_ready(port, "", &dir.join("run.log"));
    }
    // /api/state holds the components, their thresholds and the world rig.
    let names: Vec<&str> = state["components"]
        .as_array()
        .unwrap()
        .iter()
        .map(|c| c["name"].as_str().unwrap())
        .collect();
    assert_eq!(names, ["fixture-a", "pallet"], "{state}");
    for c in state["components"].as_array().unwrap() {
        assert_eq!(c["status"], "ok", "{c}");
        assert_eq!(c["threshold_mm"], 1.5, "{c}");
        assert!(c["distance_mm"].as_f64().unwrap() < 1.5, "{c}");
    }
    assert_eq!(state["world"]["rig"], "world");
    assert_eq!(state["mode"], "run");
    assert_eq!(state["frame"]["width_px"], 960);
    assert!(
        state["events"].as_array().unwrap().len() >= 2,
        "the references' events: {state}"
    );

    // The page: HTML naming the device and its components.
    let page = get(port, "/");
    assert_eq!(page.status, 200);
    assert!(page.headers["content-type"].starts_with("text/html"));
    let html = page.text();
    for needle in [
        "cellwatch t-cell",
        "fixture-a",
        "pallet",
        "snapshot.jpg",
        "Calibration in force",
    ] {
        assert!(html.contains(needle), "{needle} not in the page:\n{html}");
    }

    // /metrics: Prometheus text, the cellwatch_ names; connected to the broker.
    let until = Instant::now() + Duration::from_secs(20);
    let metrics = loop {
        let a = get(port, "/metrics");
        assert_eq!(a.status, 200);
        assert!(a.headers["content-type"].starts_with("text/plain; version=0.0.4"));
        let m = parse_prometheus(&a.text());
        if m["cellwatch_mqtt_connected"] == 1.0 || Instant::now() > until {
            break m;
        }
        std::thread::sleep(Duration::from_millis(300));
    };
    for name in [
        "cellwatch_frames_total",
        "cellwatch_fps",
        "cellwatch_stage_ms{stage=\"capture\"}",
        "cellwatch_stage_ms{stage=\"vision\"}",
        "cellwatch_stage_ms{stage=\"decide\"}",
        "cellwatch_events_total",
        "cellwatch_outbox_depth",
        "cellwatch_mqtt_connected",
        "cellwatch_component_distance_mm{component=\"pallet\"}",
        "cellwatch_component_status{component=\"fixture-a\",status=\"ok\"}",
    ] {
        assert!(metrics.contains_key(name), "{name} missing: {metrics:?}");
    }
    assert_eq!(metrics["cellwatch_mqtt_connected"], 1.0);
    assert!(metrics["cellwatch_frames_total"] > 0.0);
    assert!(metrics["cellwatch_events_total"] >= 2.0);
    assert!(metrics["cellwatch_fps"] > 0.0);
    assert_eq!(
        metrics["cellwatch_component_status{component=\"fixture-a\",status=\"ok\"}"],
        1.0
    );

    // Snapshots: a PNG and a JPEG of the frame's size.
    for (path, kind, format) in [
        ("/snapshot.png", "image/png", image::ImageFormat::Png),
        ("/snapshot.jpg", "image/jpeg", image::ImageFormat::Jpeg),
    ] {
        let a = get(port, path);
        assert_eq!(a.status, 200, "{path}: {}", a.text());
        assert_eq!(a.headers["content-type"], kind);
        let img = image::load_from_memory_with_format(&a.body, format).unwrap();
        assert_eq!((img.width(), img.height()), (960, 540), "{path}");
    }

    // Status codes: unknown path, a write, not HTTP, HEAD.
    let a = get(port, "/nope");
    assert_eq!(a.status, 404);
    assert!(a.text().contains("/api/state"));
    let a = exchange(
        port,
        b"POST /api/state HTTP/1.1\r\nHost: x\r\nContent-Length: 0\r\n\r\n",
    )
    .unwrap();
    assert_eq!(a.status, 405);
    assert_eq!(a.headers["allow"], "GET, HEAD");
    for junk in [
        &b"HELLO\r\n\r\n"[..],
        b"GET / HTTP/9.9\r\n\r\n",
        b"GET /\x01 HTTP/1.1\r\n\r\n",
        b"GET / HTTP/1.1\r\nNo colon here\r\n\r\n",
    ] {
        let a = exchange(port, junk).unwrap();
        assert_eq!(
            a.status,
            400,
            "{:?}: {}",
            String::from_utf8_lossy(junk),
            a.text()
        );
    }
    let big = format!("GET / HTTP/1.1\r\nX-Big: {}\r\n\r\n", "a".repeat(10_000));
    assert_eq!(exchange(port, big.as_bytes()).unwrap().status, 431);
    let a = exchange(port, b"HEAD / HTTP/1.1\r\nHost: x\r\n\r\n").unwrap();
    assert_eq!(a.status, 200);
    assert!(a.body.is_empty());
    assert!(a.headers["content-length"].parse::<usize>().unwrap() > 1000);
    // Still serving after all of that.
    assert_eq!(get(port, "/api/state").status, 200);
}

#[test]
fn a_token_is_refused_when_missing_or_wrong_and_accepted_as_bearer_or_query() {
    let dir = scratch_dir("web_token");
    let port = free_port();
    let token = "0123456789abcdef-token";
    std::fs::write(dir.join("web.token"), format!("{token}\n")).unwrap();
    write_cell(
        &dir,
        &format!("[web]\nlisten = \"127.0.0.1:{port}\"\ntoken_file = \"web.token\"\n"),
    );
    let _run = start(&dir, "run", &[]);
    wait_ready(port, &format!("?token={token}"), &dir.join("run.log"));
    for path in ["/", "/api/state", "/metrics", "/snapshot.png", "/nope"] {
        let a = get(port, path);
        assert_eq!(a.status, 401, "{path} without a token");
        assert!(a.headers["www-authenticate"].starts_with("Bearer"));
        let a = get_with(
            port,
            path,
            "Authorization: Bearer wrong-token-0123456789\r\n",
        );
        assert_eq!(a.status, 401, "{path} with a wrong token");
        assert_eq!(get(port, &format!("{path}?token=x{token}")).status, 401);
    }
    let bearer = format!("Authorization: Bearer {token}\r\n");
    assert_eq!(get_with(port, "/api/state", &bearer).status, 200);
    assert_eq!(get_with(port, "/metrics", &bearer).status, 200);
    assert_eq!(get_with(port, "/nope", &bearer).status, 404);
    let page = get(port, &format!("/?token={token}"));
    assert_eq!(page.status, 200);
    // The page's snapshot carries the token on.
    assert!(page.text().contains(&format!("snapshot.jpg?token={token}")));
    assert_eq!(
        get(port, &format!("/snapshot.jpg?token={token}")).status,
        200
    );
}

#[test]
fn web_config_errors_name_the_file_the_key_and_the_fix() {
    let dir = scratch_dir("web_config");
    let check = |extra: &str| {
        write_cell(&dir, extra);
        let out =
            crate::support::cellwatch(&["check-config", dir.join("run.toml").to_str().unwrap()]);
        (
            out.status.code(),
            String::from_utf8_lossy(&out.stderr).into_owned(),
        )
    };
    let (code, err) = check("[web]\nlisten = \"0.0.0.0:8080\"\n");
    assert_eq!(code, Some(2), "{err}");
    assert!(
        err.contains("run.toml") && err.contains("[web] listen") && err.contains("token_file"),
        "{err}"
    );
    let (code, err) = check("[web]\nlisten = \"localhost\"\n");
    assert_eq!(code, Some(2), "{err}");
    assert!(
        err.contains("[web] listen") && err.contains("IP:PORT"),
        "{err}"
    );
    let (code, err) = check("[web]\nlisten = 8080\n");
    assert_eq!(code, Some(2), "{err}");
    assert!(err.contains("[web] listen"), "{err}");
    std::fs::write(dir.join("short.token"), "abc\n").unwrap();
    let (code, err) = check("[web]\nlisten = \"0.0.0.0:8080\"\ntoken_file = \"short.token\"\n");
    assert_eq!(code, Some(2), "{err}");
    assert!(
        err.contains("[web] token_file") && err.contains("short.token"),
        "{err}"
    );
    let (code, err) = check("[web]\nlisten = \"0.0.0.0:8080\"\ntoken_file = \"missing.token\"\n");
    assert_eq!(code, Some(2), "{err}");
    assert!(
        err.contains("[web] token_file") && err.contains("missing.token"),
        "{err}"
    );
    let (code, err) = check("[web]\nport = 8080\n");
    assert_eq!(code, Some(2), "{err}");
    assert!(err.contains("port"), "{err}");
    // Accepted: the default (loopback), and any address with a good token file.
    let (code, err) = check("[web]\n");
    assert_eq!(code, Some(0), "{err}");
    std::fs::write(dir.join("good.token"), "0123456789abcdef0123\n").unwrap();
    let (code, err) = check("[web]\nlisten = \"0.0.0.0:8080\"\ntoken_file = \"good.token\"\n");
    assert_eq!(code, Some(0), "{err}");
}

#[test]
fn slow_and_many_clients_are_bounded_and_do_not_block_the_others() {
    let dir = scratch_dir("web_load");
    let port = free_port();
    write_cell(&dir, &format!("[web]\nlisten = \"127.0.0.1:{port}\"\n"));
    let _run = start(&dir, "run", &[]);
    wait_ready(port, "", &dir.join("run.log"));

    // Slow clients, one fewer than the workers: they connect and send nothing.
    let slow: Vec<TcpStream> = (0..3)
        .map(|_| TcpStream::connect(("127.0.0.1", port)).unwrap())
        .collect();
    std::thread::sleep(Duration::from_millis(200));
    let t = Instant::now();
    assert_eq!(get(port, "/api/state").status, 200);
    assert_eq!(get(port, "/metrics").status, 200);
    let took = t.elapsed();
    assert!(
        took < Duration::from_millis(1500),
        "two requests beside 3 silent clients took {took:?}"
    );
    // The silent ones are answered 408 once their 2 s are up.
    for mut s in slow {
        s.set_read_timeout(Some(Duration::from_secs(10))).unwrap();
        let mut bytes = Vec::new();
        s.read_to_end(&mut bytes).unwrap();
        assert_eq!(parse_answer(&bytes).unwrap().status, 408);
    }

    // 100 clients at once: each is answered, 200 or 503, none hangs.
    let clients: Vec<_> = (0..100)
        .map(|i| {
            std::thread::spawn(move || {
                let path = ["/api/state", "/snapshot.jpg", "/", "/metrics"][i % 4];
                exchange(
                    port,
                    format!("GET {path} HTTP/1.1\r\nHost: x\r\n\r\n").as_bytes(),
                )
                .map(|a| a.status)
                .map_err(|e| e.to_string())
            })
        })
        .collect();
    let t = Instant::now();
    let results: Vec<Result<u16, String>> =
        clients.into_iter().map(|c| c.join().unwrap()).collect();
    let (ok, busy) = (
        results.iter().filter(|r| **r == Ok(200)).count(),
        results.iter().filter(|r| **r == Ok(503)).count(),
    );
    eprintln!(
        "100 concurrent clients: {ok} answered 200, {busy} answered 503, in {:?}",
        t.elapsed()
    );
    assert_eq!(ok + busy, 100, "{results:?}");
    assert!(ok >= 4, "{results:?}");
    // The server survives and says what it refused.
    let m = parse_prometheus(&get(port, "/metrics").text());
    assert_eq!(m["cellwatch_web_busy_total"], busy as f64);
    assert_eq!(get(port, "/api/state").status, 200);
}

#[test]
fn the_frame_rate_with_ten_clients_polling_the_page_against_none() {
    let dir = scratch_dir("web_rate");
    let port = free_port();
    write_cell(&dir, &format!("[web]\nlisten = \"127.0.0.1:{port}\"\n"));
    let _run = start(&dir, "run", &[]);
    wait_ready(port, "", &dir.join("run.log"));
    let span = Duration::from_secs(8);
    let rate = || {
        let (f0, t0) = (frames_total(port, ""), Instant::now());
        std::thread::sleep(span);
        (frames_total(port, "") - f0) / t0.elapsed().as_secs_f64()
    };
    let idle = rate();
    // Ten clients, each as the page does: the page every second, the snapshot after the last.
    let stop = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
    let pollers: Vec<_> = (0..10)
        .map(|_| {
            let stop = stop.clone();
            std::thread::spawn(move || {
                let mut answered = 0u32;
                let mut last_page = Instant::now() - Duration::from_secs(2);
                while !stop.load(std::sync::atomic::Ordering::Relaxed) {
                    if last_page.elapsed() >= Duration::from_secs(1) {
                        last_page = Instant::now();
                        answered += u32::from(get(port, "/").status == 200);
                    }
                    answered += u32::from(get(port, "/snapshot.jpg").status == 200);
                    std::thread::sleep(Duration::from_millis(500));
                }
                answered
            })
        })
        .collect();
    std::thread::sleep(Duration::from_secs(1));
    let polled = rate();
    stop.store(true, std::sync::atomic::Ordering::Relaxed);
    let answered: u32 = pollers.into_iter().map(|p| p.join().unwrap()).sum();
    eprintln!(
        "frame loop: {idle:.2} frames/s with no client, {polled:.2} frames/s with 10 clients \
         polling the page ({answered} answers)"
    );
    assert!(answered > 50, "{answered}");
    assert!(idle > 0.0);
    assert!(
        polled > 0.5 * idle,
        "{polled:.2} frames/s with 10 clients against {idle:.2} with none"
    );
}

#[test]
fn aim_prints_per_rig_figures_serves_the_view_and_stops_on_sigterm_or_after_n_frames() {
    let dir = scratch_dir("web_aim");
    let port = free_port();
    write_cell(&dir, &format!("[web]\nlisten = \"127.0.0.1:{port}\"\n"));
    // --frames N: N frames, exit 0, the per-rig lines on stderr.
    let out = start(&dir, "aim", &["--frames", "6"])
        .wait_with_output()
        .unwrap();
    let log = std::fs::read_to_string(dir.join("aim.log")).unwrap();
    assert!(out.status.success(), "{log}");
    assert_eq!(
        String::from_utf8_lossy(&out.stdout),
        "aimed 6 frames; 6 frames (--frames)\n"
    );
    // Blocks every second (how many depends on the machine's speed); every rig in each.
    for needle in [
        "live view on http://127.0.0.1:",
        "aim t ",
        "  world: seen ",
        "  fixture-a: seen ",
        "  pallet: seen ",
        " markers, side ",
        " px, edge ",
        " px, position std ",
        "  fixture-b: not seen",
        "  component fixture-a: ",
    ] {
        assert!(log.contains(needle), "{needle:?} not in:\n{log}");
    }
    let framed: u64 = log
        .lines()
        .filter_map(|l| l.strip_prefix("aim t "))
        .filter_map(|l| l.split(": ").nth(1)?.split(' ').next()?.parse::<u64>().ok())
        .sum();
    assert_eq!(framed, 6, "the blocks count the 6 frames:\n{log}");
    let edge: f64 = log
        .lines()
        .find(|l| l.starts_with("  world:"))
        .and_then(|l| l.split("edge ").nth(1))
        .and_then(|r| r.split(' ').next())
        .and_then(|v| v.parse().ok())
        .unwrap_or_else(|| panic!("{log}"));
    assert!(edge > 0.3 && edge < 5.0, "edge rise {edge} px:\n{log}");
    assert!(!dir.join("state").exists(), "aim wrote a state directory");

    // Until SIGTERM: the view answers in the meantime, in mode aim.
    let mut child = start(&dir, "aim", &[]);
    let until = Instant::now() + Duration::from_secs(60);
    let state = loop {
        if let Ok(a) = exchange(port, b"GET /api/state HTTP/1.1\r\nHost: x\r\n\r\n") {
            let v: serde_json::Value = serde_json::from_slice(&a.body).unwrap();
            if !v["frame"].is_null() && !v["aim"].as_array().unwrap().is_empty() {
                break v;
            }
        }
        assert!(Instant::now() < until, "aim's view never showed a frame");
        std::thread::sleep(Duration::from_millis(200));
    };
    assert_eq!(state["mode"], "aim");
    assert_eq!(state["state"], "aiming");
    assert_eq!(get(port, "/snapshot.png").status, 200);
    Command::new("kill")
        .args(["-TERM", &child.id().to_string()])
        .status()
        .unwrap();
    let status = child.wait().unwrap();
    assert!(status.success(), "{status}");
    assert!(!dir.join("state").exists(), "aim wrote a state directory");
}
