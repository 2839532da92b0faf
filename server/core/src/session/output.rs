//! What a session puts out: decisions (with the shadow results riding on them), lifecycle
//! events, and how it ends. Transport-free; the server maps them onto `exogate.v1` and its
//! telemetry.

use std::time::Duration;

use exogate_gate::gate::{GateDecision, Reason};

/// One thing a session put out, in stream order.
// Decisions are nearly every output and move through a buffer kept across calls: boxing them
// would add an allocation per decision to save a few hundred bytes of buffer.
#[allow(clippy::large_enum_variant)]
#[derive(Debug, Clone, PartialEq)]
pub enum Output {
    Decision(Decision),
    Event(Event),
}

/// A primary decision.
#[derive(Debug, Clone, PartialEq)]
pub struct Decision {
    pub gate: GateDecision,
    /// The version that decided.
    pub version: u32,
    /// From the message's arrival to the decision.
    pub latency: Duration,
    /// Shadow results for windows up to this one that were ready by then.
    pub shadows: Vec<ShadowResult>,
    /// The controller's torque command, when the stream opened a profile.
    pub command: Option<exogate_control::Command>,
}

impl Decision {
    /// A disengaging decision with no score (a stream's last word).
    pub fn last_word(seq: u64, version: u32, reason: Reason, detail: &str) -> Self {
        Self {
            gate: GateDecision {
                seq,
                score: None,
                filtered_score: None,
                threshold: 0.0,
                p_ood: None,
                ood: None,
                assist: false,
                torque_scale: 0.0,
                reason,
                detail: detail.to_string(),
            },
            version,
            latency: Duration::ZERO,
            shadows: Vec::new(),
            command: None,
        }
    }
}

/// What a shadow would have decided on one window.
#[derive(Debug, Clone, PartialEq)]
pub struct ShadowResult {
    pub model: String,
    pub version: u32,
    pub seq: u64,
    pub score: Option<f64>,
    pub filtered_score: Option<f64>,
    pub p_ood: Option<f64>,
    pub threshold: f64,
    pub would_assist: bool,
    pub reason: Reason,
    pub latency: Duration,
    /// The primary's verdict in force at `seq` was the same.
    pub agrees_with_primary: bool,
}

/// A change in the session's life, at its version then.
#[derive(Debug, Clone, PartialEq)]
pub struct Event {
    pub kind: EventKind,
    pub version: u32,
}

#[derive(Debug, Clone, PartialEq)]
pub enum EventKind {
    /// The session serves on this version (at its start, and after a move).
    Opened,
    /// It no longer serves on this version (before a move).
    Closed,
    /// It moved from version `from` to this one.
    Moved { from: u32 },
    /// It stays on this version instead of moving to `to`, which takes other input.
    Stays { to: u32, reason: String },
    /// Its version was unloaded and it may not move: it ends.
    Ended { reason: String },
}

impl EventKind {
    /// The event's name on the bus and the dashboard.
    pub fn name(&self) -> &'static str {
        match self {
            Self::Opened => "stream_opened",
            Self::Closed => "stream_closed",
            Self::Moved { .. } => "stream_moved",
            Self::Stays { .. } => "stream_stays",
            Self::Ended { .. } => "stream_ended",
        }
    }
}

/// Why a session ended on its own (the transport ends the stream with the matching status).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum EndKind {
    /// Its version was unloaded and it may not move.
    Unloaded,
    /// A planned move failed.
    MoveFailed,
    /// A newer stream opened under its device id.
    Superseded,
    /// It sent too little for too long ([`super::Session::check_idle`]).
    Idle,
}

/// A session's end: its last decision (always disengaging), and why.
#[derive(Debug, Clone, PartialEq)]
pub struct End {
    pub last: Decision,
    pub kind: EndKind,
    pub detail: String,
}
