//! cellwatch: camera-based identification and drift monitoring of a robotic workcell's layout.
//!
//! The folders say what is pure and what does IO:
//! - pure core (no files, sockets, clocks, threads or printing; `tests/it/layers.rs` holds
//!   the line): `geometry`, `robot`, `limits`, `solve`, `calibrate`, `protocol`, `monitor`,
//!   `publish` (topics and payloads), `appliance` (the appliance's decisions: values in,
//!   effects out);
//! - vision: the camera model, rigs, corners and renderer are pure; the OpenCV importers are
//!   the ones `ONE_ROOM` in `tests/it/layers.rs` lists (that test checks the list against
//!   the tree);
//! - IO shell: `store` (files), `config` (config files, raw then validated), `capture`
//!   (frames), `joints` (robot joint feeds and the UR Dashboard Server), `hw` (the button and
//!   the LED; the only gpiocdev importer), `mqtt` (the only rumqttc importer), `time` (the
//!   injected clocks), `sim` (the virtual cell), `report` (text, JSON and HTML output), `app`
//!   (the jobs that wire the core to the shell, and the appliance's shell that carries out
//!   the core's effects), `web` (the optional read-only live view over HTTP, off the frame
//!   loop; wired by `app`), `cli` (arguments to jobs).
//!
//! Dependencies point from the shell into the core, never back, and the rooms form no import
//! cycle (`tests/it/layers.rs`). Frames are named `a_from_b` (the word-to-letter glossary
//! that maps them onto the paper's letters is section 1 of `docs/interfaces.md`); lengths are
//! millimetres and angles radians unless a name says otherwise. The contracts (commands,
//! files, config keys, topics, exit statuses) are `docs/interfaces.md`.

pub mod alloc_count;
pub mod app;
pub mod appliance;
pub mod calibrate;
pub mod capture;
pub mod cli;
pub mod config;
pub mod geometry;
pub mod hw;
pub mod joints;
pub mod limits;
pub mod monitor;
pub mod mqtt;
pub mod protocol;
pub mod publish;
pub mod report;
pub mod robot;
pub mod sim;
pub mod solve;
pub mod sparkplug;
pub mod store;
pub mod time;
pub mod vision;
pub mod web;
