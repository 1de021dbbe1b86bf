//! Joint sources: where the robot's joint readings come from. The IO side of the measurement
//! protocol (the pure side, the machines that decide when a stop counts, is `crate::protocol`).
//!
//! Owns:
//! - [`JointSource`], the small fallible blocking trait every joint feed implements;
//! - the sources: [`rtde::RtdeClient`] (a UR controller's RTDE interface over TCP; its wire
//!   codec without IO is [`rtde::wire`]), [`mqtt::MqttJointSource`] (JSON samples on an MQTT
//!   topic, over the connection of `crate::mqtt`) and [`replay::ReplaySource`] (a CSV
//!   recording, finite);
//! - [`JointError`], every way a feed can fail;
//! - [`dashboard`]: the UR Dashboard Server client (port 29999) that loads, plays and watches
//!   the robot's calibration program (`[robot] program`), with its own error enum.
//!
//! Every number a source hands out has passed `crate::limits` (time, joint angle, joint speed).
//! Deadlines inside the live sources are measured on an injected `crate::time::Clock`.
//!
//! Must not touch: cameras, images and OpenCV, session files, the solver. No rumqttc type
//! appears here (`crate::mqtt` is its only importer).

pub mod dashboard;
pub mod mqtt;
pub mod replay;
pub mod rtde;
pub mod spec;
pub mod tcp;

pub use spec::{open, JointSourceSpec};

pub use crate::protocol::JointSample;

use std::time::Duration;

/// What one [`JointSource::next_sample`] call produced.
#[derive(Debug, Clone, PartialEq)]
pub enum NextSample {
    /// A new reading.
    Sample(JointSample),
    /// Nothing arrived within the timeout; a live source may still deliver later.
    Timeout,
    /// The source is finished (end of a recording, or a live source that was stopped) and
    /// will deliver nothing more.
    Ended,
}

/// Readings a source received and rejected since its last accepted one.
#[derive(Debug, Clone, Copy)]
pub struct Rejections<'a> {
    /// How many, since the last accepted reading (or the start).
    pub count: u64,
    /// Why the most recent one was rejected.
    pub last: &'a JointError,
}

/// A feed of joint readings. Blocking with a timeout, so a caller can interleave it with
/// camera frames without threads; fallible, because every real feed is a peer that can fail.
pub trait JointSource {
    /// Waits at most `timeout` for the next reading.
    fn next_sample(&mut self, timeout: Duration) -> Result<NextSample, JointError>;

    /// Readings rejected since the last accepted one, for sources that skip bad readings
    /// instead of failing (MQTT payloads). `None` when there are none (the default).
    fn rejections(&self) -> Option<Rejections<'_>> {
        None
    }
}

/// Every way the joint side of the measurement protocol can fail. Each message names where
/// (peer address, broker and topic, file and line) and what was wrong.
#[derive(Debug, thiserror::Error)]
pub enum JointError {
    #[error("RTDE {peer}: cannot connect: {source}")]
    Connect {
        peer: String,
        source: std::io::Error,
    },
    #[error("RTDE {peer}: {during}: {source}")]
    Io {
        peer: String,
        during: String,
        source: std::io::Error,
    },
    #[error("RTDE {peer}: no reply within {timeout_s} s while waiting for {waiting_for}")]
    Timeout {
        peer: String,
        waiting_for: String,
        timeout_s: f64,
    },
    #[error("RTDE {peer}: the peer closed the connection {during}")]
    Closed {
        peer: String,
        during: String,
        /// Whether part of a package had arrived: a broken peer, not the end of a stream.
        mid_package: bool,
    },
    #[error("RTDE {peer}: malformed package: {what}")]
    Malformed { peer: String, what: String },
    #[error("RTDE {peer}: the controller refused {request}")]
    Rejected { peer: String, request: String },
    #[error(
        "RTDE {peer}: the controller does not know output variable '{variable}' \
         (its reply was NOT_FOUND; check the controller software version)"
    )]
    VariableNotFound { peer: String, variable: String },
    #[error("MQTT {broker}: {message}")]
    Mqtt { broker: String, message: String },
    #[error("MQTT topic '{topic}': rejected payload: {message}")]
    BadPayload { topic: String, message: String },
    #[error("{path}: cannot read joint recording: {source}")]
    ReplayRead {
        path: String,
        source: std::io::Error,
    },
    #[error("{path}:1: header: {message}")]
    ReplayHeader { path: String, message: String },
    #[error(transparent)]
    ReplayField(crate::store::measurement_log::CsvFieldError),
    #[error("{path}:{line}: {message}")]
    ReplayRow {
        path: String,
        line: u64,
        message: String,
    },
    #[error("invalid option {field}: {message}")]
    Options { field: String, message: String },
    #[error(transparent)]
    Protocol(#[from] crate::protocol::ProtocolError),
}
