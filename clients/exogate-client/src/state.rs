//! The state the control loop reads every tick, shared lock-free between the worker task (which
//! publishes decisions) and the control loop (which pushes samples and reads the state).
//!
//! The last published decision sits in a seqlock made of atomics: one writer (the worker), readers
//! that never wait for it. The watchdog is evaluated by the reader itself from the push times of
//! the samples, so it holds even when the worker task is late or starved: a decision for the window
//! after the last answered one is due `deadline` after that window's last sample was pushed.

use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering, fence};
use std::time::{Duration, Instant};

use exogate_proto::v1 as pb;

use crate::error::ClientError;

/// Where the connection stands.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Connection {
    /// Connecting or backing off; `failures` consecutive attempts have failed so far.
    Connecting { failures: u32 },
    /// Stream number `stream` is open (1 = the first).
    Open { stream: u64 },
    /// The client stopped for good.
    Failed(ClientError),
}

/// Why the gate is (dis)engaged: the server's reasons, and the client's own.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
#[non_exhaustive]
pub enum Reason {
    /// Server: the filtered score is in distribution (assist).
    InDistribution,
    /// Server: out of distribution.
    OutOfDistribution,
    /// Server: the median filter is not full yet.
    WarmUp,
    /// Server: frozen channel, saturation or a gap in the sequence numbers.
    SensorFault,
    /// Server: a malformed frame.
    InvalidInput,
    /// Server: the decision missed the server's deadline.
    Deadline,
    /// Server: inference failed.
    ModelError,
    /// Server: shutting down; the stream ends.
    Draining,
    /// Server: in distribution again, not yet for the hold time.
    Hold,
    /// Server: samples refused (sent faster than real time, or the server shed load).
    Overload,
    /// Server: a reason this client does not know.
    Unspecified,
    /// Local: no stream yet, or the stream has not answered its first window yet.
    Connecting,
    /// Local: the stream was lost; reconnecting.
    Disconnected,
    /// Local: the decision for the latest window is overdue (or the last one is stale).
    Watchdog,
    /// Local: samples were dropped because the push queue was full.
    QueueFull,
    /// Local: the server refused the stream permanently (see [`crate::ClientError::Refused`]).
    Refused,
    /// Local: the client is closed or gave up.
    Closed,
}

const ALL_REASONS: [Reason; 17] = [
    Reason::InDistribution,
    Reason::OutOfDistribution,
    Reason::WarmUp,
    Reason::SensorFault,
    Reason::InvalidInput,
    Reason::Deadline,
    Reason::ModelError,
    Reason::Draining,
    Reason::Hold,
    Reason::Overload,
    Reason::Unspecified,
    Reason::Connecting,
    Reason::Disconnected,
    Reason::Watchdog,
    Reason::QueueFull,
    Reason::Refused,
    Reason::Closed,
];

impl Reason {
    /// The server's reason of a wire decision.
    pub fn from_pb(r: i32) -> Self {
        match pb::Reason::try_from(r) {
            Ok(pb::Reason::InDistribution) => Self::InDistribution,
            Ok(pb::Reason::OutOfDistribution) => Self::OutOfDistribution,
            Ok(pb::Reason::WarmUp) => Self::WarmUp,
            Ok(pb::Reason::SensorFault) => Self::SensorFault,
            Ok(pb::Reason::InvalidInput) => Self::InvalidInput,
            Ok(pb::Reason::Deadline) => Self::Deadline,
            Ok(pb::Reason::ModelError) => Self::ModelError,
            Ok(pb::Reason::Draining) => Self::Draining,
            Ok(pb::Reason::Hold) => Self::Hold,
            Ok(pb::Reason::Overload) => Self::Overload,
            Ok(pb::Reason::Unspecified) | Err(_) => Self::Unspecified,
        }
    }

    /// Whether the client made this decision itself (no server decision behind it).
    pub fn is_local(self) -> bool {
        matches!(
            self,
            Self::Connecting
                | Self::Disconnected
                | Self::Watchdog
                | Self::QueueFull
                | Self::Refused
                | Self::Closed
        )
    }

    /// The snake-case name. The server's reasons are named as the gate names them
    /// (`exogate_gate::Reason::as_str`; this crate does not depend on the gate library, a test
    /// holds the two equal), the local ones are the client's own.
    pub fn as_str(self) -> &'static str {
        match self {
            Self::InDistribution => "in_distribution",
            Self::OutOfDistribution => "out_of_distribution",
            Self::WarmUp => "warm_up",
            Self::SensorFault => "sensor_fault",
            Self::InvalidInput => "invalid_input",
            Self::Deadline => "deadline",
            Self::ModelError => "model_error",
            Self::Draining => "draining",
            Self::Hold => "hold",
            Self::Overload => "overload",
            Self::Unspecified => "unspecified",
            Self::Connecting => "connecting",
            Self::Disconnected => "disconnected",
            Self::Watchdog => "watchdog",
            Self::QueueFull => "queue_full",
            Self::Refused => "refused",
            Self::Closed => "closed",
        }
    }

    /// Server decisions after which the next window is expected `hop` samples later (the window
    /// buffer kept its samples). After a fault the server refills a whole window first.
    fn expects_next_window(self) -> bool {
        matches!(
            self,
            Self::InDistribution
                | Self::OutOfDistribution
                | Self::WarmUp
                | Self::Deadline
                | Self::ModelError
                | Self::Hold
                | Self::Unspecified
        )
    }

    fn index(self) -> u64 {
        ALL_REASONS.iter().position(|r| *r == self).unwrap_or(0) as u64
    }

    fn from_index(i: u64) -> Self {
        ALL_REASONS
            .get(i as usize)
            .copied()
            .unwrap_or(Self::Watchdog)
    }
}

impl std::fmt::Display for Reason {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

/// What the control loop should do now. Safe means disengaged: `assist` is true only while the
/// latest server decision said so and it is neither overdue nor stale.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GateState {
    pub assist: bool,
    /// Torque scale in `[0, 1]`; 0 whenever `assist` is false.
    pub torque_scale: f64,
    pub reason: Reason,
    /// The sample this state refers to: the last sample of the decided window, of the overdue
    /// window (watchdog) or of the dropped samples (queue full); for connection states the last
    /// decided sample.
    pub seq: u64,
    /// Time since this state began (the decision arrived, the watchdog tripped, ...).
    pub age: Duration,
    /// The ankle torque to apply now, left and right (N·m): the last decision's command while
    /// the state assists and the device has pushed no sample past the command's
    /// `valid_until_seq`; exactly 0 otherwise (disengaged, no command, expired, any local state).
    pub torque_nm: [f64; 2],
}

/// One decision, as handed to [`crate::Decisions`] subscribers: the server's, or a local one
/// (watchdog, disconnection, refusal) with `reason.is_local()`.
#[derive(Debug, Clone, PartialEq)]
pub struct Decision {
    pub seq: u64,
    pub assist: bool,
    pub torque_scale: f64,
    pub reason: Reason,
    /// The server's detail, or the client's explanation for a local decision.
    pub detail: String,
    pub score: Option<f64>,
    pub filtered_score: Option<f64>,
    pub p_ood: Option<f64>,
    pub threshold: f64,
    /// The model and version that decided (empty / 0 for local decisions).
    pub model: String,
    pub version: u32,
    /// The server's window-complete-to-decision-sent latency (zero for local decisions).
    pub server_latency: Duration,
    /// When the client received (or made) the decision.
    pub received_at: Instant,
    /// Number of the stream it came on (1 = the first stream opened, +1 per reconnection).
    pub stream: u64,
    /// The server (one of [`crate::ClientConfig::endpoints`]) the decision came from; for a
    /// local decision the server it concerns (the one connecting, lost or refusing).
    pub server: Arc<str>,
    /// The routing group the stream opened (empty when it named a model).
    pub group: String,
    /// Shadow models' verdicts on windows up to this one (they never gate).
    pub shadows: Vec<ShadowResult>,
    /// The server's torque command (streams that opened a profile; never on a local decision).
    pub command: Option<TorqueCommand>,
}

/// The ankle torque the server commands (see `exogate.v1.TorqueCommand`). The control loop
/// should apply [`GateState::torque_nm`], which drops it to 0 past its validity.
#[derive(Debug, Clone, PartialEq)]
pub struct TorqueCommand {
    /// The last sample the command holds for.
    pub valid_until_seq: u64,
    pub left: LegTorque,
    pub right: LegTorque,
    pub profile: String,
    pub profile_version: u32,
    /// During a fade: the version it fades from.
    pub fading_from_version: Option<u32>,
    /// Weight of `profile_version` in the curve (1 outside a fade).
    pub blend: f64,
}

/// One leg of a [`TorqueCommand`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LegTorque {
    pub phase: Option<f64>,
    pub phase_spread: Option<f64>,
    pub stride_hz: Option<f64>,
    pub profile_torque_nm: f64,
    pub torque_nm: f64,
    /// What bound it, as the server names it (`none`, `disengaged`, `rise_rate`, ...).
    pub limit: &'static str,
}

impl TorqueCommand {
    fn from_pb(c: pb::TorqueCommand) -> Self {
        let leg = |l: Option<pb::LegCommand>| {
            let l = l.unwrap_or_default();
            LegTorque {
                phase: l.phase,
                phase_spread: l.phase_spread,
                stride_hz: l.stride_hz,
                profile_torque_nm: l.profile_torque_nm,
                torque_nm: if l.torque_nm.is_finite() {
                    l.torque_nm.max(0.0)
                } else {
                    0.0
                },
                limit: limit_name(l.limit),
            }
        };
        Self {
            valid_until_seq: c.valid_until_seq,
            left: leg(c.left),
            right: leg(c.right),
            profile: c.profile,
            profile_version: c.profile_version,
            fading_from_version: c.fading_from_version,
            blend: c.blend,
        }
    }

    pub(crate) fn torque(&self, assist: bool) -> Torque {
        Torque {
            valid_until_seq: self.valid_until_seq,
            // A disengaging decision is 0 N·m on the device whatever the wire said.
            nm: if assist {
                [self.left.torque_nm, self.right.torque_nm]
            } else {
                [0.0; 2]
            },
        }
    }
}

fn limit_name(l: i32) -> &'static str {
    match pb::TorqueLimit::try_from(l) {
        Ok(pb::TorqueLimit::None) => "none",
        Ok(pb::TorqueLimit::Disengaged) => "disengaged",
        Ok(pb::TorqueLimit::NoPhase) => "no_phase",
        Ok(pb::TorqueLimit::PhaseSpread) => "phase_spread",
        Ok(pb::TorqueLimit::StridePeriod) => "stride_period",
        Ok(pb::TorqueLimit::Backwards) => "backwards",
        Ok(pb::TorqueLimit::ProfilePeak) => "profile_peak",
        Ok(pb::TorqueLimit::DeviceCap) => "device_cap",
        Ok(pb::TorqueLimit::ServerCap) => "server_cap",
        Ok(pb::TorqueLimit::RiseRate) => "rise_rate",
        Ok(pb::TorqueLimit::Unspecified) | Err(_) => "unspecified",
    }
}

/// A shadow model's verdict on a window the primary also scored (see `exogate.v1.ShadowResult`).
#[derive(Debug, Clone, PartialEq)]
pub struct ShadowResult {
    pub model: String,
    pub version: u32,
    /// Last sample of the window the shadow scored.
    pub seq: u64,
    pub score: Option<f64>,
    pub filtered_score: Option<f64>,
    pub p_ood: Option<f64>,
    pub threshold: f64,
    pub would_assist: bool,
    pub reason: Reason,
    pub latency: Duration,
    pub agrees_with_primary: bool,
}

impl Decision {
    pub(crate) fn from_pb(
        d: pb::Decision,
        received_at: Instant,
        stream: u64,
        server: Arc<str>,
    ) -> Self {
        Self {
            seq: d.seq,
            assist: d.assist,
            torque_scale: if d.assist { d.torque_scale } else { 0.0 },
            reason: Reason::from_pb(d.reason),
            detail: d.detail,
            score: d.score,
            filtered_score: d.filtered_score,
            p_ood: d.p_ood,
            threshold: d.threshold,
            model: d.model,
            version: d.version,
            server_latency: Duration::from_micros(d.server_latency_us),
            received_at,
            stream,
            server,
            group: d.group,
            command: d.command.map(TorqueCommand::from_pb),
            shadows: d
                .shadows
                .into_iter()
                .map(|s| ShadowResult {
                    model: s.model,
                    version: s.version,
                    seq: s.seq,
                    score: s.score,
                    filtered_score: s.filtered_score,
                    p_ood: s.p_ood,
                    threshold: s.threshold,
                    would_assist: s.would_assist,
                    reason: Reason::from_pb(s.reason),
                    latency: Duration::from_micros(s.latency_us),
                    agrees_with_primary: s.agrees_with_primary,
                })
                .collect(),
        }
    }

    pub(crate) fn local(
        seq: u64,
        reason: Reason,
        detail: String,
        received_at: Instant,
        stream: u64,
        server: Arc<str>,
    ) -> Self {
        Self {
            seq,
            assist: false,
            torque_scale: 0.0,
            reason,
            detail,
            score: None,
            filtered_score: None,
            p_ood: None,
            threshold: f64::NAN,
            model: String::new(),
            version: 0,
            server_latency: Duration::ZERO,
            received_at,
            stream,
            server,
            group: String::new(),
            shadows: Vec::new(),
            command: None,
        }
    }
}

/// Counters of one client, cumulative since it started.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Stats {
    /// Samples accepted by `push_samples`.
    pub pushed_samples: u64,
    /// Samples refused by `push_samples` because the queue was full.
    pub dropped_samples: u64,
    /// Samples discarded because no stream was open (connecting or backing off).
    pub discarded_samples: u64,
    /// Samples dropped because the outbound stream was full (the network is behind).
    pub dropped_outbound_samples: u64,
    /// Samples handed to the stream.
    pub sent_samples: u64,
    /// Decisions received from the server.
    pub decisions: u64,
    /// Connection attempts (connect + open), successful or not.
    pub connect_attempts: u64,
    /// Streams opened.
    pub streams_opened: u64,
    /// Streams opened on another server than the stream before (failing over, or back).
    pub failovers: u64,
    /// Times the watchdog tripped (counted by the worker, one per overdue window).
    pub watchdog_trips: u64,
}

#[derive(Debug, Default)]
pub(crate) struct Counters {
    pub pushed_samples: AtomicU64,
    pub dropped_samples: AtomicU64,
    pub discarded_samples: AtomicU64,
    pub dropped_outbound_samples: AtomicU64,
    pub sent_samples: AtomicU64,
    pub decisions: AtomicU64,
    pub connect_attempts: AtomicU64,
    pub streams_opened: AtomicU64,
    pub failovers: AtomicU64,
    pub watchdog_trips: AtomicU64,
}

impl Counters {
    pub fn add(c: &AtomicU64, n: u64) {
        c.fetch_add(n, Ordering::Relaxed);
    }

    pub fn snapshot(&self) -> Stats {
        let g = |c: &AtomicU64| c.load(Ordering::Relaxed);
        Stats {
            pushed_samples: g(&self.pushed_samples),
            dropped_samples: g(&self.dropped_samples),
            discarded_samples: g(&self.discarded_samples),
            dropped_outbound_samples: g(&self.dropped_outbound_samples),
            sent_samples: g(&self.sent_samples),
            decisions: g(&self.decisions),
            connect_attempts: g(&self.connect_attempts),
            streams_opened: g(&self.streams_opened),
            failovers: g(&self.failovers),
            watchdog_trips: g(&self.watchdog_trips),
        }
    }
}

/// The decision the worker last published.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct Published {
    pub assist: bool,
    pub torque_scale: f64,
    pub reason: Reason,
    pub seq: u64,
    /// Nanoseconds since the client's epoch at which it was published.
    pub at_ns: u64,
    /// The decision's torque command, if it carried one.
    pub torque: Option<Torque>,
}

/// What the control loop needs of a torque command: the torques and the last sample they hold
/// for.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct Torque {
    pub valid_until_seq: u64,
    pub nm: [f64; 2],
}

/// The watchdog's instants for a decision ([`Shared::watch`]), ns since the client's epoch.
struct Watch {
    next: u64,
    due: Option<u64>,
    stale: u64,
}

/// Push times of recent samples: enough for 23 s at 175 Hz.
const RING: usize = 4096;

#[derive(Debug)]
pub(crate) struct Shared {
    epoch: Instant,
    hop: u64,
    deadline_ns: u64,
    /// A decision older than this (one period + the deadline) is stale.
    stale_ns: u64,
    // Seqlock over the published decision (single writer: the worker).
    version: AtomicU64,
    word: AtomicU64,
    torque: AtomicU64,
    seq: AtomicU64,
    at: AtomicU64,
    /// `u64::MAX` when the decision had no command.
    valid_until: AtomicU64,
    torque_l: AtomicU64,
    torque_r: AtomicU64,
    // Push side (written by the control loop).
    /// One past the highest sample pushed; 0 = none yet.
    pushed_end: AtomicU64,
    /// One past the highest sample dropped; 0 = none.
    dropped_end: AtomicU64,
    dropped_at: AtomicU64,
    ring_seq: Box<[AtomicU64]>,
    ring_at: Box<[AtomicU64]>,
    pub counters: Counters,
}

impl Shared {
    pub fn new(hop: u32, period: Duration, deadline: Duration) -> Self {
        let atomics = || (0..RING).map(|_| AtomicU64::new(0)).collect::<Box<[_]>>();
        let s = Self {
            epoch: Instant::now(),
            hop: u64::from(hop.max(1)),
            deadline_ns: deadline.as_nanos() as u64,
            stale_ns: (period + deadline).as_nanos() as u64,
            version: AtomicU64::new(0),
            word: AtomicU64::new(0),
            torque: AtomicU64::new(0),
            seq: AtomicU64::new(0),
            at: AtomicU64::new(0),
            valid_until: AtomicU64::new(u64::MAX),
            torque_l: AtomicU64::new(0),
            torque_r: AtomicU64::new(0),
            pushed_end: AtomicU64::new(0),
            dropped_end: AtomicU64::new(0),
            dropped_at: AtomicU64::new(0),
            ring_seq: atomics(),
            ring_at: atomics(),
            counters: Counters::default(),
        };
        s.publish(Published {
            assist: false,
            torque_scale: 0.0,
            reason: Reason::Connecting,
            seq: 0,
            at_ns: 0,
            torque: None,
        });
        s
    }

    pub fn now_ns(&self) -> u64 {
        self.epoch.elapsed().as_nanos() as u64
    }

    pub fn instant(&self, ns: u64) -> Instant {
        self.epoch + Duration::from_nanos(ns)
    }

    /// Publishes a new decision. Only the worker calls this.
    pub fn publish(&self, p: Published) {
        let v = self.version.load(Ordering::Relaxed);
        self.version.store(v.wrapping_add(1), Ordering::Relaxed);
        fence(Ordering::Release);
        let word = u64::from(p.assist) | (p.reason.index() << 1);
        self.word.store(word, Ordering::Relaxed);
        self.torque
            .store(p.torque_scale.to_bits(), Ordering::Relaxed);
        self.seq.store(p.seq, Ordering::Relaxed);
        self.at.store(p.at_ns, Ordering::Relaxed);
        let (valid, [l, r]) = p
            .torque
            .map_or((u64::MAX, [0.0; 2]), |t| (t.valid_until_seq, t.nm));
        self.valid_until.store(valid, Ordering::Relaxed);
        self.torque_l.store(l.to_bits(), Ordering::Relaxed);
        self.torque_r.store(r.to_bits(), Ordering::Relaxed);
        self.version.store(v.wrapping_add(2), Ordering::Release);
    }

    /// The last published decision; `None` only if the writer was preempted mid-write for the
    /// whole retry budget.
    pub fn published(&self) -> Option<Published> {
        for _ in 0..1000 {
            let v1 = self.version.load(Ordering::Acquire);
            if v1 & 1 == 1 {
                std::hint::spin_loop();
                continue;
            }
            let word = self.word.load(Ordering::Relaxed);
            let torque = self.torque.load(Ordering::Relaxed);
            let seq = self.seq.load(Ordering::Relaxed);
            let at_ns = self.at.load(Ordering::Relaxed);
            let valid = self.valid_until.load(Ordering::Relaxed);
            let l = f64::from_bits(self.torque_l.load(Ordering::Relaxed));
            let r = f64::from_bits(self.torque_r.load(Ordering::Relaxed));
            fence(Ordering::Acquire);
            if self.version.load(Ordering::Relaxed) == v1 {
                return Some(Published {
                    assist: word & 1 == 1,
                    torque_scale: f64::from_bits(torque),
                    reason: Reason::from_index(word >> 1),
                    seq,
                    at_ns,
                    torque: (valid != u64::MAX).then_some(Torque {
                        valid_until_seq: valid,
                        nm: [l, r],
                    }),
                });
            }
        }
        None
    }

    /// Records that samples `seq..seq + n` were pushed at `now_ns`.
    pub fn record_push(&self, seq: u64, n: u64, now_ns: u64) {
        for s in seq..seq.saturating_add(n) {
            let i = (s % RING as u64) as usize;
            self.ring_at[i].store(now_ns, Ordering::Relaxed);
            self.ring_seq[i].store(s.wrapping_add(1), Ordering::Release);
        }
        self.pushed_end
            .fetch_max(seq.saturating_add(n), Ordering::AcqRel);
    }

    /// Records that samples `seq..seq + n` were dropped at `now_ns`.
    pub fn record_drop(&self, seq: u64, n: u64, now_ns: u64) {
        self.dropped_at.store(now_ns, Ordering::Relaxed);
        self.dropped_end
            .fetch_max(seq.saturating_add(n), Ordering::AcqRel);
    }

    /// When sample `seq` was pushed, if it is still in the ring.
    fn pushed_at(&self, seq: u64) -> Option<u64> {
        let i = (seq % RING as u64) as usize;
        (self.ring_seq[i].load(Ordering::Acquire) == seq.wrapping_add(1))
            .then(|| self.ring_at[i].load(Ordering::Relaxed))
    }

    /// The watchdog's instants for the published decision `p`, when it expects a next window:
    /// that window, when its decision falls due (`deadline` after its last sample was pushed;
    /// `None` while it is not complete) and when `p` goes stale (a period and a deadline after
    /// it came).
    fn watch(&self, p: &Published) -> Option<Watch> {
        if !p.reason.expects_next_window() {
            return None;
        }
        let next = p.seq.saturating_add(self.hop);
        let due = (self.pushed_end.load(Ordering::Acquire) > next).then(|| {
            self.pushed_at(next)
                .map_or(0, |t| t.saturating_add(self.deadline_ns))
        });
        Some(Watch {
            next,
            due,
            stale: p.at_ns.saturating_add(self.stale_ns),
        })
    }

    /// Samples dropped after the decided window `p` (the server will see a gap): one past the
    /// last of them.
    fn dropped_after(&self, p: &Published) -> Option<u64> {
        let end = self.dropped_end.load(Ordering::Acquire);
        (end > p.seq.saturating_add(1)).then_some(end)
    }

    /// When [`Shared::state_at`] turns to `watchdog` if nothing new comes (no decision, no
    /// push): the window whose decision would be overdue and the first nanosecond of it. `None`
    /// while the state is local, disengaged for dropped samples, or expects no next window.
    pub fn next_watchdog(&self) -> Option<(u64, u64)> {
        let p = self.published()?;
        if p.reason.is_local() || self.dropped_after(&p).is_some() {
            return None;
        }
        let w = self.watch(&p)?;
        let at = w.due.map_or(w.stale, |due| due.min(w.stale));
        // `state_at` compares strictly (`now > due`).
        Some((w.next, at.saturating_add(1)))
    }

    /// The state at `now_ns`: the published decision, overridden by the local checks.
    pub fn state_at(&self, now_ns: u64) -> GateState {
        let age = |from: u64| Duration::from_nanos(now_ns.saturating_sub(from));
        let Some(p) = self.published() else {
            return GateState {
                assist: false,
                torque_scale: 0.0,
                reason: Reason::Watchdog,
                seq: 0,
                age: Duration::ZERO,
                torque_nm: [0.0; 2],
            };
        };
        let disengaged = |reason, seq, since| GateState {
            assist: false,
            torque_scale: 0.0,
            reason,
            seq,
            age: age(since),
            torque_nm: [0.0; 2],
        };
        if p.reason.is_local() {
            return disengaged(p.reason, p.seq, p.at_ns);
        }
        if let Some(end) = self.dropped_after(&p) {
            return disengaged(
                Reason::QueueFull,
                end - 1,
                self.dropped_at.load(Ordering::Relaxed),
            );
        }
        if let Some(w) = self.watch(&p) {
            // The next window is complete and its decision overdue.
            if let Some(due) = w.due
                && now_ns > due
            {
                return disengaged(Reason::Watchdog, w.next, due);
            }
            // Or the decision has outlived a period and a deadline.
            if now_ns > w.stale {
                return disengaged(Reason::Watchdog, w.next, w.stale);
            }
        }
        // The command holds up to its last valid sample: once the device has pushed a sample
        // past it with no newer decision, 0 N·m (whatever the watchdog says of the gate).
        let pushed_last = self.pushed_end.load(Ordering::Acquire).checked_sub(1);
        let torque_nm = match p.torque {
            Some(t) if p.assist && pushed_last.is_none_or(|s| s <= t.valid_until_seq) => {
                t.nm.map(|x| if x.is_finite() { x.max(0.0) } else { 0.0 })
            }
            _ => [0.0; 2],
        };
        GateState {
            assist: p.assist,
            torque_scale: if p.assist { p.torque_scale } else { 0.0 },
            reason: p.reason,
            seq: p.seq,
            age: age(p.at_ns),
            torque_nm,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const MS: u64 = 1_000_000;

    fn shared() -> Shared {
        // hop 10, period 57 ms, deadline 20 ms
        Shared::new(10, Duration::from_millis(57), Duration::from_millis(20))
    }

    fn assist(s: &Shared, seq: u64, at_ns: u64) {
        s.publish(Published {
            assist: true,
            torque_scale: 0.7,
            reason: Reason::InDistribution,
            seq,
            at_ns,
            torque: None,
        });
    }

    fn commanded(s: &Shared, seq: u64, at_ns: u64, assist: bool, nm: [f64; 2]) {
        s.publish(Published {
            assist,
            torque_scale: if assist { 1.0 } else { 0.0 },
            reason: if assist {
                Reason::InDistribution
            } else {
                Reason::OutOfDistribution
            },
            seq,
            at_ns,
            torque: Some(Torque {
                valid_until_seq: seq + 10,
                nm,
            }),
        });
    }

    #[test]
    fn the_torque_holds_until_its_last_valid_sample_then_is_zero() {
        let s = shared();
        s.record_push(0, 100, 0);
        commanded(&s, 99, MS, true, [12.5, 7.0]);
        assert_eq!(s.state_at(2 * MS).torque_nm, [12.5, 7.0]);
        // Samples up to 109 (valid_until_seq) keep it; the one after drops it.
        s.record_push(100, 10, 2 * MS);
        assert_eq!(s.state_at(3 * MS).torque_nm, [12.5, 7.0]);
        s.record_push(110, 1, 3 * MS);
        let st = s.state_at(3 * MS);
        assert_eq!(st.torque_nm, [0.0; 2], "expired");
        // A newer decision brings it back; a disengaging one is 0 whatever it carries.
        commanded(&s, 109, 4 * MS, true, [3.0, f64::NAN]);
        assert_eq!(s.state_at(4 * MS).torque_nm, [3.0, 0.0], "NaN is 0");
        commanded(&s, 109, 5 * MS, false, [3.0, 3.0]);
        assert_eq!(s.state_at(5 * MS).torque_nm, [0.0; 2]);
        // The watchdog's disengagement is 0 too.
        commanded(&s, 109, 6 * MS, true, [3.0, 3.0]);
        assert_eq!(s.state_at(10_000 * MS).reason, Reason::Watchdog);
        assert_eq!(s.state_at(10_000 * MS).torque_nm, [0.0; 2]);
        // A decision without a command is 0.
        assist(&s, 109, 7 * MS);
        assert_eq!(s.state_at(7 * MS).torque_nm, [0.0; 2]);
    }

    fn sensor_fault(s: &Shared, seq: u64) {
        s.publish(Published {
            assist: false,
            torque_scale: 0.0,
            reason: Reason::SensorFault,
            seq,
            at_ns: 0,
            torque: None,
        });
    }

    #[test]
    fn starts_disengaged_connecting() {
        let s = shared();
        let st = s.state_at(0);
        assert!(!st.assist);
        assert_eq!(st.reason, Reason::Connecting);
    }

    #[test]
    fn reasons_round_trip_through_the_seqlock_word() {
        for r in ALL_REASONS {
            assert_eq!(Reason::from_index(r.index()), r);
        }
        for r in 0..=9 {
            let reason = Reason::from_pb(r);
            assert!(!reason.is_local());
        }
    }

    /// The client does not link the gate library, so it names the server's reasons itself: they
    /// must be the gate's (`exogate_gate::Reason::as_str`, the one definition) and the proto's.
    #[test]
    fn server_reason_names_are_the_gates() {
        for g in exogate_gate::Reason::ALL {
            let r = Reason::from_pb(exogate::wire::reason_to_pb(g) as i32);
            assert!(!r.is_local());
            assert_eq!(r.as_str(), g.as_str());
        }
        for i in 0..64 {
            if let Ok(r) = pb::Reason::try_from(i) {
                let want = r.as_str_name().trim_start_matches("REASON_").to_lowercase();
                assert_eq!(Reason::from_pb(i).as_str(), want);
            }
        }
    }

    #[test]
    fn assists_until_the_next_window_is_overdue() {
        let s = shared();
        s.record_push(0, 100, 0);
        assist(&s, 99, 5 * MS);
        let st = s.state_at(6 * MS);
        assert!(st.assist);
        assert_eq!(st.torque_scale, 0.7);
        // Window 109 completes at 50 ms: due at 70 ms.
        s.record_push(100, 10, 50 * MS);
        assert!(s.state_at(69 * MS).assist);
        let st = s.state_at(71 * MS);
        assert!(!st.assist);
        assert_eq!(st.torque_scale, 0.0);
        assert_eq!(st.reason, Reason::Watchdog);
        assert_eq!(st.seq, 109);
        assert_eq!(st.age, Duration::from_millis(1));
        // Its decision arrives: assisting again.
        assist(&s, 109, 72 * MS);
        assert!(s.state_at(73 * MS).assist);
    }

    /// `next_watchdog` names the first nanosecond at which `state_at` says `watchdog`, for the
    /// window it names, in each of its cases; and nothing where the state is not the watchdog's.
    #[test]
    fn the_next_watchdog_instant_is_where_the_state_turns() {
        let turns = |s: &Shared| {
            let (seq, at) = s.next_watchdog().expect("a watchdog instant");
            assert_ne!(s.state_at(at - 1).reason, Reason::Watchdog);
            let st = s.state_at(at);
            assert_eq!((st.reason, st.seq), (Reason::Watchdog, seq));
            (seq, at)
        };
        let s = shared();
        assert_eq!(s.next_watchdog(), None, "connecting: local");
        s.record_push(0, 100, 0);
        assist(&s, 99, 5 * MS);
        // Window 109 not pushed: the decision goes stale (57 + 20 ms after it came).
        assert_eq!(turns(&s), (109, 82 * MS + 1));
        // Window 109 complete at 50 ms: its decision is due at 70 ms.
        s.record_push(100, 10, 50 * MS);
        assert_eq!(turns(&s), (109, 70 * MS + 1));
        // A window complete late: staleness comes first.
        let s = shared();
        s.record_push(0, 100, 0);
        assist(&s, 99, 0);
        s.record_push(100, 10, 70 * MS);
        assert_eq!(turns(&s), (109, 77 * MS + 1));
        // Dropped samples: disengaged for them, not the watchdog's.
        s.record_drop(110, 1, 71 * MS);
        assert_eq!(s.next_watchdog(), None);
        // A decision that expects no next window.
        let s = shared();
        sensor_fault(&s, 50);
        assert_eq!(s.next_watchdog(), None);
    }

    #[test]
    fn a_stale_decision_disengages_even_without_new_samples() {
        let s = shared();
        s.record_push(0, 100, 0);
        assist(&s, 99, 0);
        assert!(s.state_at(76 * MS).assist);
        let st = s.state_at(78 * MS);
        assert_eq!(st.reason, Reason::Watchdog);
    }

    #[test]
    fn dropped_samples_disengage_until_answered_past_them() {
        let s = shared();
        s.record_push(0, 100, 0);
        assist(&s, 99, 0);
        s.record_drop(100, 1, MS);
        let st = s.state_at(2 * MS);
        assert_eq!(
            (st.assist, st.reason, st.seq),
            (false, Reason::QueueFull, 100)
        );
        assist(&s, 120, 3 * MS);
        assert!(s.state_at(4 * MS).assist);
    }

    #[test]
    fn faults_and_local_states_are_not_second_guessed() {
        let s = shared();
        sensor_fault(&s, 50);
        s.record_push(0, 1000, 0);
        assert_eq!(s.state_at(10_000 * MS).reason, Reason::SensorFault);
        s.publish(Published {
            assist: false,
            torque_scale: 0.0,
            reason: Reason::Disconnected,
            seq: 50,
            at_ns: 0,
            torque: None,
        });
        assert_eq!(s.state_at(10_000 * MS).reason, Reason::Disconnected);
    }

    #[test]
    fn a_window_pushed_out_of_the_ring_counts_as_overdue() {
        let s = shared();
        assist(&s, 9, 0);
        s.record_push(20, RING as u64, 0);
        assert_eq!(s.state_at(MS).reason, Reason::Watchdog);
    }
}
