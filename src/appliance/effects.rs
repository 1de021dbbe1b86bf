//! What the appliance core asks its shell to do. The core decides and returns these; the shell
//! (`app::appliance`) carries them out in order and answers what it must (a publish handed to
//! the link or refused, a calibration stored or not, a store that failed).
//!
//! Must not touch: doing any of it.

use super::layout::StoredLayout;
use crate::calibrate::record::CalibrationRecord;
use crate::protocol::recalibration::Action as RecalibrationAction;
use crate::publish::requests::SeenRequest;

/// MQTT quality of service of a publish.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Qos {
    /// QoS 0: `…/stats`; a full queue drops it, which is what QoS 0 means.
    AtMostOnce,
    /// QoS 1: everything else.
    AtLeastOnce,
}

/// How much a log line matters: `Info` is a normal line, `Warn` a fault (a lost connection, a
/// refused request), `Error` lost or unreadable data.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum LogLevel {
    Info,
    Warn,
    Error,
}

/// Where a write of the state directory went wrong, for [`super::ApplianceCore::store_failed`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum StoreKind {
    /// The outbox of events (`STATE_DIR/outbox`).
    Outbox,
    /// The reference layout (`STATE_DIR/layout`).
    Layout,
    /// The calibrations (`STATE_DIR/calibration`).
    Calibration,
    /// The signed requests seen lately (`STATE_DIR/requests-seen.json`).
    SeenRequests,
}

impl StoreKind {
    pub fn as_str(self) -> &'static str {
        match self {
            StoreKind::Outbox => "the outbox",
            StoreKind::Layout => "the reference layout",
            StoreKind::Calibration => "the calibration store",
            StoreKind::SeenRequests => "the list of seen requests",
        }
    }
}

/// A message for the MQTT link.
#[derive(Debug, Clone, PartialEq)]
pub struct Publish {
    pub topic: String,
    pub payload: Vec<u8>,
    pub qos: Qos,
    pub retain: bool,
    /// The event's number in the outbox; `None` for states and responses.
    pub outbox_seq: Option<u64>,
}

/// One thing for the shell to do.
#[derive(Debug, Clone, PartialEq)]
pub enum Effect {
    /// Hand a message to the MQTT link. `outbox_seq` is the event's number in the outbox (the
    /// broker's acknowledgement removes it there); `None` for states and responses. The shell
    /// answers with [`super::ApplianceCore::on_submitted`] or
    /// [`super::ApplianceCore::on_submit_refused`].
    Publish(Publish),
    /// Subscribe to a topic filter.
    Subscribe { filter: String },
    /// Write an event to the outbox (durable before it is sent).
    StoreEvent {
        seq: u64,
        topic: String,
        payload: Vec<u8>,
    },
    /// Remove an event from the outbox (acknowledged by the broker, or dropped from a full one).
    RemoveEvent { seq: u64 },
    /// Store a new version of the reference layout.
    StoreLayout(StoredLayout),
    /// Store a calibration as the one in force; the shell answers with
    /// [`super::ApplianceCore::calibration_stored`].
    StoreCalibration(CalibrationRecord),
    /// Replace the list of signed requests seen lately (durable before the request acts, so
    /// a restart does not reopen the replay window).
    StoreSeenRequests(Vec<SeenRequest>),
    /// A robot action of a field recalibration (program, recording, solve), for the robot room.
    Robot(RecalibrationAction),
    /// A line for the log.
    Log(LogLevel, String),
}
