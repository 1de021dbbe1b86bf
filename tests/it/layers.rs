//! The layers of the crate, held by reading its sources:
//! - the pure core does no IO, reads no clock and prints nothing, and depends on no room of
//!   the shell;
//! - the rooms (the top-level modules of `src/`) form no cycle, computed from the `crate::`
//!   paths the code uses; nor do the files inside a room;
//! - each foreign library that talks to the outside world (opencv, rumqttc, gpiocdev, v4l,
//!   libcamera) is imported in its one room, and each room listed for it does import it;
//! - only `main.rs` prints.
//!
//! A violation fails with the file and line and the rule it breaks. `time.rs` is where the
//! clocks come from (the shell reads them and hands `now` to the core), so it is shell.
//!
//! The check is textual, on purpose: it needs no compiler plugin. Comments, string literals
//! and `#[cfg(test)]` modules are skipped (tests may read files and print).

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

/// The pure core: no files, sockets, clocks or printing. A folder or a single file.
const PURE_CORE: &[&str] = &[
    "src/geometry.rs",
    "src/robot.rs",
    "src/limits.rs",
    "src/solve",
    "src/calibrate",
    "src/protocol",
    "src/monitor",
    "src/publish",
    "src/appliance",
    // vision's pure half: the camera model, rigs, corners, the renderer, images, SVG rigs.
    "src/vision/camera.rs",
    "src/vision/rig.rs",
    "src/vision/corners.rs",
    "src/vision/render.rs",
    "src/vision/image.rs",
    "src/vision/svg.rs",
    "src/vision/tracking.rs",
    "src/vision/uncertainty.rs",
];

/// The rooms of the IO shell: the core may not depend on them.
const SHELL_ROOMS: &[&str] = &[
    "store", "capture", "joints", "mqtt", "app", "cli", "report", "hw", "sim", "config", "time",
    "web",
];

/// What the pure core must not use, with the reason shown on failure.
const FORBIDDEN_IN_CORE: &[(&str, &str)] = &[
    ("std::fs", "file IO belongs in store/ (or app/)"),
    ("std::net", "sockets belong in joints/, mqtt/, web/ or app/"),
    ("std::io::stdin", "input belongs in cli/"),
    (
        "Instant",
        "the clock is injected (`now` comes in as a value), never read in the core",
    ),
    (
        "SystemTime",
        "the clock is injected (`now` comes in as a value), never read in the core",
    ),
    ("println!", "only main prints"),
    ("eprintln!", "only main prints"),
    ("print!", "only main prints"),
    ("eprint!", "only main prints"),
    (
        "std::thread::sleep",
        "the core does not wait; time comes in as a value",
    ),
    (
        "tracing::",
        "the core returns log lines as effects; the shell logs",
    ),
];

/// A foreign library and the only files or folders that import it. Every one listed must
/// import it (the list is the one place that names them).
pub const ONE_ROOM: &[(&str, &[&str])] = &[
    (
        "opencv",
        &[
            "src/vision/calibrate_camera.rs",
            "src/vision/detect.rs",
            "src/vision/dictionary.rs",
            "src/vision/pose.rs",
            "src/vision/mod.rs",
        ],
    ),
    ("rumqttc", &["src/mqtt/link.rs", "src/mqtt/mod.rs"]),
    ("gpiocdev", &["src/hw/gpiocdev.rs"]),
    ("v4l", &["src/capture/v4l2.rs"]),
    ("libcamera", &["src/capture/libcamera.rs"]),
];

/// Printing outside main: only main.rs prints (cli::progress draws the progress bar on stderr
/// through indicatif, which is not a print macro).
const PRINT_ALLOWED: &[&str] = &["src/main.rs"];

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

fn rust_files(dir: &Path, out: &mut Vec<PathBuf>) {
    if dir.is_file() {
        out.push(dir.to_path_buf());
        return;
    }
    let Ok(entries) = std::fs::read_dir(dir) else {
        return;
    };
    let mut entries: Vec<_> = entries.map(|e| e.unwrap().path()).collect();
    entries.sort();
    for p in entries {
        if p.is_dir() {
            rust_files(&p, out);
        } else if p.extension().is_some_and(|e| e == "rs") {
            out.push(p);
        }
    }
}

/// The code of each line, without comments, string literals and `#[cfg(test)]` items.
/// Returns (line number, code).
fn code_lines(text: &str) -> Vec<(usize, String)> {
    let mut out = Vec::new();
    let mut in_block_comment = false;
    let mut test_depth: Option<i64> = None;
    let mut depth: i64 = 0;
    let mut pending_cfg_test = false;
    for (i, raw) in text.lines().enumerate() {
        let mut code = String::new();
        let mut chars = raw.chars().peekable();
        let mut in_str = false;
        while let Some(c) = chars.next() {
            if in_block_comment {
                if c == '*' && chars.peek() == Some(&'/') {
                    chars.next();
                    in_block_comment = false;
                }
                continue;
            }
            if in_str {
                if c == '\\' {
                    chars.next();
                } else if c == '"' {
                    in_str = false;
                    code.push('"');
                }
                continue;
            }
            match c {
                '/' if chars.peek() == Some(&'/') => break,
                '/' if chars.peek() == Some(&'*') => {
                    chars.next();
                    in_block_comment = true;
                }
                '"' => {
                    in_str = true;
                    code.push('"');
                }
                _ => code.push(c),
            }
        }
        let trimmed = code.trim();
        if trimmed.starts_with("#[cfg(test)]") {
            pending_cfg_test = true;
        }
        let opens = code.matches('{').count() as i64;
        let closes = code.matches('}').count() as i64;
        // `#[cfg(test)] mod tests;` (a module in its own file) ends at its semicolon.
        if pending_cfg_test && test_depth.is_none() && opens == 0 && trimmed.ends_with(';') {
            pending_cfg_test = false;
            continue;
        }
        if pending_cfg_test && test_depth.is_none() && opens > 0 {
            test_depth = Some(depth);
            pending_cfg_test = false;
        }
        let inside_test = test_depth.is_some();
        depth += opens - closes;
        if let Some(d) = test_depth {
            if depth <= d {
                test_depth = None;
            }
        }
        if !inside_test && !pending_cfg_test {
            out.push((i + 1, code));
        }
    }
    out
}

fn under(path: &str, rooms: &[&str]) -> bool {
    rooms
        .iter()
        .any(|r| path == *r || path.starts_with(&format!("{r}/")))
}

/// Whether `code` uses the identifier-like `needle` (not as part of a longer name).
fn mentions(code: &str, needle: &str) -> bool {
    let bytes = code.as_bytes();
    let mut start = 0;
    while let Some(pos) = code[start..].find(needle) {
        let at = start + pos;
        let before_ok =
            at == 0 || !(bytes[at - 1].is_ascii_alphanumeric() || bytes[at - 1] == b'_');
        let end = at + needle.len();
        let last = needle.as_bytes()[needle.len() - 1];
        let after_ok = !last.is_ascii_alphanumeric()
            || end >= bytes.len()
            || !(bytes[end].is_ascii_alphanumeric() || bytes[end] == b'_');
        if before_ok && after_ok {
            return true;
        }
        start = at + needle.len();
    }
    false
}

/// Whether `code` uses `needle` at the start of a path (not after `::`).
fn mentions_as_root(code: &str, needle: &str) -> bool {
    let mut start = 0;
    while let Some(pos) = code[start..].find(needle) {
        let at = start + pos;
        let before = &code[..at];
        if mentions(&code[at..at + needle.len()], needle) && !before.ends_with("::") {
            let b = before.as_bytes();
            if b.is_empty() || !(b[b.len() - 1].is_ascii_alphanumeric() || b[b.len() - 1] == b'_') {
                return true;
            }
        }
        start = at + needle.len();
    }
    false
}

/// The identifiers that follow `prefix` in `code` (`crate::store::x` gives `store`).
fn segments_after<'a>(code: &'a str, prefix: &str) -> Vec<&'a str> {
    let mut out = Vec::new();
    let mut start = 0;
    while let Some(pos) = code[start..].find(prefix) {
        let at = start + pos;
        let b = code.as_bytes();
        let boundary = at == 0 || !(b[at - 1].is_ascii_alphanumeric() || b[at - 1] == b'_');
        let rest = &code[at + prefix.len()..];
        let len = rest
            .find(|c: char| !(c.is_ascii_alphanumeric() || c == '_'))
            .unwrap_or(rest.len());
        if boundary && len > 0 {
            out.push(&rest[..len]);
        }
        start = at + prefix.len();
    }
    out
}

/// One source file: its path under the crate (`src/...`), its room, and its code lines.
struct Source {
    rel: String,
    /// The top-level module (`store` for `src/store/...`, `robot` for `src/robot.rs`).
    room: String,
    /// The file's module inside its room (`session` for `src/store/session.rs`; `mod` for a
    /// room's `mod.rs` or a single-file room).
    file: String,
    lines: Vec<(usize, String)>,
}

fn sources(crate_root: &Path) -> Vec<Source> {
    let mut files = Vec::new();
    rust_files(&crate_root.join("src"), &mut files);
    files
        .iter()
        // Test modules in their own files (`tests.rs`, `tests/`) are tests, like `#[cfg(test)]`.
        .filter(|path| {
            let rel = path.strip_prefix(crate_root).unwrap_or(path);
            !rel.components()
                .skip(1)
                .any(|c| c.as_os_str() == "tests" || c.as_os_str() == "tests.rs")
        })
        .map(|path| {
            let rel = path
                .strip_prefix(crate_root)
                .unwrap_or(path)
                .display()
                .to_string();
            let inside = rel.trim_start_matches("src/").trim_end_matches(".rs");
            let mut parts = inside.split('/');
            let room = parts.next().unwrap_or("").to_string();
            let file = parts.next().unwrap_or("mod").to_string();
            let text = std::fs::read_to_string(path).unwrap();
            Source {
                rel,
                room,
                file,
                lines: code_lines(&text),
            }
        })
        .collect()
}

/// A directed graph of names, with where each edge was seen (file:line).
type Graph = BTreeMap<String, BTreeMap<String, String>>;

/// The cycles of `graph` (its strongly connected components of more than one node), each with
/// the edges that close it.
fn cycles(graph: &Graph) -> Vec<String> {
    // Tarjan's algorithm, iterative over a small graph.
    fn visit(
        v: &str,
        graph: &Graph,
        index: &mut BTreeMap<String, usize>,
        low: &mut BTreeMap<String, usize>,
        stack: &mut Vec<String>,
        next: &mut usize,
        out: &mut Vec<Vec<String>>,
    ) {
        index.insert(v.to_string(), *next);
        low.insert(v.to_string(), *next);
        *next += 1;
        stack.push(v.to_string());
        for w in graph
            .get(v)
            .map(|e| e.keys().cloned().collect::<Vec<_>>())
            .unwrap_or_default()
        {
            if !index.contains_key(&w) {
                visit(&w, graph, index, low, stack, next, out);
                let lw = low[&w];
                let lv = low.get_mut(v).unwrap();
                *lv = (*lv).min(lw);
            } else if stack.contains(&w) {
                let iw = index[&w];
                let lv = low.get_mut(v).unwrap();
                *lv = (*lv).min(iw);
            }
        }
        if low[v] == index[v] {
            let mut component = Vec::new();
            loop {
                let w = stack.pop().unwrap();
                let done = w == v;
                component.push(w);
                if done {
                    break;
                }
            }
            if component.len() > 1 {
                component.sort();
                out.push(component);
            }
        }
    }
    let (mut index, mut low, mut stack, mut next, mut found) =
        (BTreeMap::new(), BTreeMap::new(), Vec::new(), 0, Vec::new());
    for v in graph.keys() {
        if !index.contains_key(v) {
            visit(
                v, graph, &mut index, &mut low, &mut stack, &mut next, &mut found,
            );
        }
    }
    found
        .iter()
        .map(|component| {
            let members: BTreeSet<&String> = component.iter().collect();
            let edges: Vec<String> = component
                .iter()
                .flat_map(|a| {
                    graph[a]
                        .iter()
                        .filter(|(b, _)| members.contains(b))
                        .map(move |(b, at)| format!("{a} -> {b} ({at})"))
                })
                .collect();
            format!("{}: {}", component.join(", "), edges.join("; "))
        })
        .collect()
}

/// The room graph (top-level modules, from `crate::<room>` paths) and, per room, the graph of
/// its files (from `super::<file>` and `crate::<room>::<file>` paths; a room's `mod.rs` is
/// left out: its children use what it declares, as they must).
fn graphs(sources: &[Source]) -> (Graph, BTreeMap<String, Graph>) {
    let rooms: BTreeSet<&str> = sources.iter().map(|s| s.room.as_str()).collect();
    let files_of: BTreeMap<&str, BTreeSet<&str>> =
        sources.iter().fold(BTreeMap::new(), |mut m, s| {
            m.entry(s.room.as_str())
                .or_insert_with(BTreeSet::new)
                .insert(s.file.as_str());
            m
        });
    let mut room_graph = Graph::new();
    let mut file_graphs: BTreeMap<String, Graph> = BTreeMap::new();
    for s in sources {
        room_graph.entry(s.room.clone()).or_default();
        let nested = s.rel.matches('/').count() > 2;
        for (n, code) in &s.lines {
            let at = format!("{}:{n}", s.rel);
            for target in segments_after(code, "crate::") {
                if target != s.room && rooms.contains(target) {
                    room_graph
                        .entry(s.room.clone())
                        .or_default()
                        .entry(target.to_string())
                        .or_insert_with(|| at.clone());
                }
            }
            if s.file == "mod" || nested {
                continue;
            }
            let siblings = &files_of[s.room.as_str()];
            let mut targets = segments_after(code, "super::");
            targets.extend(segments_after(code, &format!("crate::{}::", s.room)));
            for target in targets {
                if target != s.file && target != "mod" && siblings.contains(target) {
                    file_graphs
                        .entry(s.room.clone())
                        .or_default()
                        .entry(s.file.clone())
                        .or_default()
                        .entry(target.to_string())
                        .or_insert_with(|| at.clone());
                }
            }
        }
    }
    (room_graph, file_graphs)
}

/// Every violation of the layer rules in the sources under `crate_root/src`.
pub fn violations(crate_root: &Path) -> Vec<String> {
    let sources = sources(crate_root);
    let mut found = Vec::new();
    for s in &sources {
        let rel = &s.rel;
        let pure = under(rel, PURE_CORE);
        for (n, code) in &s.lines {
            if pure {
                for (needle, why) in FORBIDDEN_IN_CORE {
                    if mentions(code, needle) {
                        found.push(format!("{rel}:{n}: `{needle}` in the pure core: {why}"));
                    }
                }
                for room in segments_after(code, "crate::") {
                    if SHELL_ROOMS.contains(&room) {
                        found.push(format!(
                            "{rel}:{n}: the pure core depends on the shell (`crate::{room}`): \
                             dependencies point from the shell into the core"
                        ));
                    }
                }
            } else if !under(rel, PRINT_ALLOWED) {
                for needle in ["println!", "eprintln!", "print!", "eprint!"] {
                    if mentions(code, needle) {
                        found.push(format!(
                            "{rel}:{n}: `{needle}` outside main: a job returns its output, only main prints"
                        ));
                    }
                }
            }
            for (library, rooms) in ONE_ROOM {
                if imports(code, library) && !under(rel, rooms) {
                    found.push(format!(
                        "{rel}:{n}: `{library}` imported outside its room ({})",
                        rooms.join(", ")
                    ));
                }
            }
        }
    }
    for (library, rooms) in ONE_ROOM {
        for room in *rooms {
            let importing = sources
                .iter()
                .filter(|s| under(&s.rel, &[room]))
                .any(|s| s.lines.iter().any(|(_, code)| imports(code, library)));
            if !importing {
                found.push(format!(
                    "{room}: listed as a room of `{library}` but does not import it (a stale entry)"
                ));
            }
        }
    }
    let (room_graph, file_graphs) = graphs(&sources);
    for cycle in cycles(&room_graph) {
        found.push(format!("a cycle between rooms: {cycle}"));
    }
    for (room, graph) in &file_graphs {
        for cycle in cycles(graph) {
            found.push(format!("a cycle between the files of {room}: {cycle}"));
        }
    }
    found
}

/// Whether `code` imports `library` (`crate::capture::libcamera::X`, the crate's own module of
/// that name, is not the library: a path segment after `::` does not count).
fn imports(code: &str, library: &str) -> bool {
    let absolute = format!("::{library}::");
    // `::library::x`, an absolute path (not `crate::room::library::x`).
    let as_absolute = code.match_indices(&absolute).any(|(at, _)| {
        let b = code.as_bytes();
        at == 0 || !(b[at - 1].is_ascii_alphanumeric() || b[at - 1] == b'_')
    });
    as_absolute
        || mentions_as_root(code, &format!("{library}::"))
        || mentions(code, &format!("use {library}"))
        || mentions(code, &format!("extern crate {library}"))
}

#[test]
fn the_pure_core_does_no_io_the_rooms_form_no_cycle_and_each_library_stays_in_its_room() {
    let found = violations(&root());
    assert!(
        found.is_empty(),
        "{} layer violation(s):\n{}",
        found.len(),
        found.join("\n")
    );
}

#[test]
fn the_layers_check_catches_what_it_is_for() {
    // A scratch copy of a tiny crate with one violation of each kind.
    let dir = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join("layers_self_test");
    let _ = std::fs::remove_dir_all(&dir);
    for sub in [
        "src/solve",
        "src/report",
        "src/protocol",
        "src/store",
        "src/vision",
    ] {
        std::fs::create_dir_all(dir.join(sub)).unwrap();
    }
    let write = |path: &str, text: &str| std::fs::write(dir.join(path), text).unwrap();
    write(
        "src/solve/lm.rs",
        "//! mentions std::fs in a doc: fine\nuse std::fs;\nfn f() { let s = \"std::net in a string: fine\"; }\n\
         #[cfg(test)]\nmod tests {\n    fn t() { std::fs::read(\"x\"); println!(\"ok in tests\"); }\n}\n\
         fn g() { let t = std::time::Instant::now(); }\n",
    );
    write(
        "src/protocol/machine.rs",
        "use crate::store::session::Session;\n",
    );
    write(
        "src/report/mod.rs",
        "use opencv::core::Mat;\nfn p() { println!(\"x\"); }\n",
    );
    // store -> report -> store: a cycle between rooms.
    write("src/store/mod.rs", "use crate::report::Table;\n");
    write("src/report/table.rs", "use crate::store::Row;\n");
    // vision/a.rs <-> vision/b.rs: a cycle between the files of a room.
    write("src/vision/a.rs", "use super::b::B;\n");
    write("src/vision/b.rs", "use super::a::A;\n");
    let found = violations(&dir);
    let expect = [
        "src/solve/lm.rs:2: `std::fs` in the pure core",
        "src/solve/lm.rs:8: `Instant` in the pure core",
        "src/protocol/machine.rs:1: the pure core depends on the shell (`crate::store`)",
        "src/report/mod.rs:1: `opencv` imported outside its room",
        "src/report/mod.rs:2: `println!` outside main",
        "a cycle between rooms: report, store: report -> store (src/report/table.rs:1); store -> report (src/store/mod.rs:1)",
        "a cycle between the files of vision: a, b: a -> b (src/vision/a.rs:1); b -> a (src/vision/b.rs:1)",
    ];
    for e in expect {
        assert!(
            found.iter().any(|f| f.starts_with(e)),
            "expected a violation starting with {e:?}, found:\n{}",
            found.join("\n")
        );
    }
    // The scratch crate has none of the listed library rooms: each is a stale entry there.
    let stale = found.iter().filter(|f| f.contains("a stale entry")).count();
    assert_eq!(stale, ONE_ROOM.iter().map(|(_, r)| r.len()).sum::<usize>());
    assert_eq!(found.len(), expect.len() + stale, "{}", found.join("\n"));
}
