//! One stream's session, transport-free: decoded messages and the stream's clock in; decisions,
//! shadow results and lifecycle events out. The gRPC stream, `Gate/Score`, `exogate eval` and the
//! fuzz targets all run this one type; they differ only in where the steps are scored (a
//! [`Version`]) and in what they do with the [`Output`].
//!
//! A session owns everything between a message and its decision: the intake (real-time budget,
//! sizes, message kinds), the primary's gate and its shadows' gates, the steps in flight (answered
//! in stream order, [`crate::replies`]), the deadline check of every result, following the
//! registry's default version at window boundaries, and the metrics of the stream. It reads no
//! clock of its own: every call that needs time takes it, so given its clock and its backend a
//! session is deterministic and runs single-threaded (the fuzzers drive it synchronously, polling
//! it with a no-op waker).
//!
//! # Life of a frame
//! | # | where | what happens |
//! |---|---|---|
//! | 1 | the transport (`exogate::grpc`: hyper / tonic) | the HTTP/2 DATA frame is decoded into a `StreamRequest`; the stream's loop takes it and stamps it with the wake that brought it in (`exogate::drive`) |
//! | 2 | the transport | the request becomes an [`Message`] borrowed from its buffer, given to [`Session::on_message`] with that instant |
//! | 3 | `gate/src/intake.rs` `Intake::admit` | sequence, size and real-time budget checked; a refusal is a disengaging step, never queued |
//! | 4 | `gate/src/pipeline.rs` `StreamGate::push_frames` | samples into the window buffer, input checks, standardisation; out come steps: an incremental advance, a whole window, or a problem; the shadows' gates take the same samples |
//! | 5 | [`Version::submit`] (`core/src/batcher.rs`) | each step goes to the model with its deadline (a full queue answers `overload` at once); its [`Reply`] joins the stream's [`InOrder`] queue (`replies`); a window still coming in is fed to the incremental state as it arrives (the warm-up feed, `take_feed`) |
//! | 6 | the batcher's inference thread | the step runs batched with other streams' (native incremental TCN or ONNX Runtime, then the score head); the score comes back on the reply |
//! | 7 | [`Session::poll_result`] → `StreamGate::resolve` | the oldest reply, once answered: a result past its deadline becomes a `deadline` decision; otherwise filter, threshold, calibration, hold and ramp decide |
//! | 8 | [`Output::Decision`] → the transport | the decision, with the shadow results ready by then riding along, goes out (wire form, telemetry, the stream's outbox) |
//!
//! # Model changes
//! A session that did not pin a version follows its model's default ([`Session::follow`]): it
//! moves to a new default at its next window boundary (nothing in flight), **only if** the new
//! version takes the same input (channels with their ranges, rate, window); otherwise it stays and
//! says why once ([`EventKind::Stays`]). A move keeps the buffered samples and empties the filter.
//! A session whose version is unloaded moves the same way if it may; otherwise it ends
//! ([`End`], [`EndKind::Unloaded`]). Windows in flight finish on the version they began on.

mod control;
mod liveness;
mod open;
mod output;
mod shadow;
mod version;

use std::sync::Arc;
use std::task::{Context, Poll};
use std::time::{Duration, Instant};

use exogate_gate::gate::{GateDecision, GateOverrides, Reason};
use exogate_gate::intake::{Admitted, Intake, IntakeLimits, Message};
use exogate_gate::pipeline::{InputMismatch, Outcome, ScoreFailure, Step, StreamGate};

pub use open::{
    MAX_DEVICE_ID_BYTES, OpenError, OpenErrorKind, OpenPlan, OpenRequest, ShadowPlan,
    check_device_id, check_input, check_open, check_open_fields, plan_open,
};
pub use output::{Decision, End, EndKind, Event, EventKind, Output, ShadowResult};
pub use version::{ScoreCall, Version, problem_reply};

use crate::controllers::{ControlPlan, Controllers};
use crate::metrics::Metrics;
use crate::registry::{LoadedModel, Registry};
use crate::replies::InOrder;
use control::ControlStage;
use shadow::{ShadowLane, Verdicts};

/// How a session gates and times its stream.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SessionConfig {
    /// Hold and ramp given by the server; what they leave open comes from each bundle.
    pub gate: GateOverrides,
    /// From message received to decision; `None` = one control period (`hop / sample_rate`).
    pub deadline: Option<Duration>,
    /// Frame size and real-time budget.
    pub intake: IntakeLimits,
    /// Score frames incrementally where the model has verified incremental weights.
    pub incremental: bool,
    /// Time a shadow window may take before it is skipped; `None` = the shadow's own period.
    pub shadow_budget: Option<Duration>,
    /// The most sample periods the default deadline (no `deadline`) may be, whatever the
    /// stream's hop: a client's hop of a whole window must not let a result a window old assist.
    pub deadline_ceiling_samples: usize,
    /// A stream that sends less than a tenth of its sample rate's worth for longer than this
    /// is ended ([`Session::check_idle`]); `None`: never.
    pub idle_timeout: Option<Duration>,
}

/// Default of [`SessionConfig::deadline_ceiling_samples`]: 8 periods, 46 ms at 175 Hz.
pub const DEADLINE_CEILING_SAMPLES: usize = 8;

/// Default of [`SessionConfig::idle_timeout`].
pub const IDLE_TIMEOUT: Duration = Duration::from_secs(10);

impl Default for SessionConfig {
    fn default() -> Self {
        Self {
            gate: GateOverrides::NONE,
            deadline: None,
            intake: IntakeLimits::default(),
            incremental: true,
            shadow_budget: None,
            deadline_ceiling_samples: DEADLINE_CEILING_SAMPLES,
            idle_timeout: Some(IDLE_TIMEOUT),
        }
    }
}

impl SessionConfig {
    /// An offline run's: every message taken in whatever its size or pace, whole windows, a
    /// deadline of `deadline` (`exogate eval`, `Gate/Score`).
    pub fn offline(gate: GateOverrides, deadline: Duration) -> Self {
        Self {
            gate,
            deadline: Some(deadline),
            intake: IntakeLimits {
                max_frame_samples: usize::MAX,
                burst_s: None,
            },
            incremental: false,
            shadow_budget: None,
            deadline_ceiling_samples: DEADLINE_CEILING_SAMPLES,
            idle_timeout: None,
        }
    }

    /// The deadline of a stream at `hop` of a model at `sample_rate_hz`: the operator's, or
    /// one control period capped at [`SessionConfig::deadline_ceiling_samples`] periods.
    pub fn deadline_for(&self, hop: usize, sample_rate_hz: f64) -> Duration {
        self.deadline.unwrap_or_else(|| {
            let samples = hop.clamp(1, self.deadline_ceiling_samples.max(1));
            Duration::from_secs_f64(samples as f64 / sample_rate_hz)
        })
    }
}

/// What a stream is bound to, echoed in its decisions.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct StreamCtx {
    pub device_id: String,
    /// The routing group opened ("" for a model).
    pub group: String,
    pub model: String,
    /// The version that gates now (it changes when the session follows a new default).
    pub version: u32,
}

/// The primary: the version that gates, with its gate and its counters.
#[derive(Debug)]
struct Primary<V: Version> {
    version: V,
    gate: StreamGate,
    state: Option<V::State>,
    deadline: Duration,
    counters: Option<Counters>,
}

/// A primary's Prometheus children, looked up once each: a label lookup per decision is
/// measurable at tens of thousands of decisions per second.
#[derive(Debug)]
struct Counters {
    metrics: Metrics,
    name: String,
    version: String,
    latency: prometheus::Histogram,
    /// `exogate_decisions_total` by (disengage?, reason).
    decisions: [[Option<prometheus::IntCounter>; Reason::ALL.len()]; 2],
}

impl Counters {
    fn new(metrics: &Metrics, m: &exogate_gate::manifest::Manifest) -> Self {
        let version = m.version.to_string();
        Self {
            latency: metrics
                .decision_latency
                .with_label_values(&[m.name.as_str(), &version]),
            metrics: metrics.clone(),
            name: m.name.clone(),
            version,
            decisions: Default::default(),
        }
    }

    fn count(&mut self, d: &GateDecision, latency: Duration, was_assisting: bool) {
        if d.assist != was_assisting {
            let dir = if d.assist { "engage" } else { "disengage" };
            self.metrics
                .gate_transitions
                .with_label_values(&[self.name.as_str(), &self.version, dir])
                .inc();
        }
        let slot = &mut self.decisions[usize::from(!d.assist)][d.reason.index()];
        let c = slot.get_or_insert_with(|| {
            let outcome = if d.assist { "assist" } else { "disengage" };
            self.metrics.decisions.with_label_values(&[
                self.name.as_str(),
                &self.version,
                "primary",
                outcome,
                d.reason.as_str(),
            ])
        });
        c.inc();
        self.latency.observe(latency.as_secs_f64());
    }
}

impl<V: Version> Primary<V> {
    fn new(version: V, hop: usize, cfg: &SessionConfig, metrics: Option<&Metrics>) -> Self {
        let model = version.model().clone();
        let gate_cfg = cfg.gate.resolve(&model.manifest);
        let gate = if cfg.incremental {
            StreamGate::with_incremental(model, hop, gate_cfg)
        } else {
            StreamGate::new(model, hop, gate_cfg)
        };
        let mut p = Self {
            state: None,
            deadline: Duration::ZERO,
            counters: None,
            gate,
            version,
        };
        p.bind(hop, cfg, metrics);
        p
    }

    /// Moves the gate over to `next` ([`StreamGate::rebind`]): the buffered samples stay, the
    /// verdict starts over.
    fn rebind(
        &mut self,
        next: V,
        hop: usize,
        cfg: &SessionConfig,
        metrics: Option<&Metrics>,
    ) -> Result<(), InputMismatch> {
        self.gate.rebind(next.model().clone(), cfg.incremental)?;
        self.version = next;
        self.bind(hop, cfg, metrics);
        Ok(())
    }

    /// What follows from the version: deadline, incremental state, counters.
    fn bind(&mut self, hop: usize, cfg: &SessionConfig, metrics: Option<&Metrics>) {
        let m = &self.version.model().manifest;
        self.deadline = cfg.deadline_for(hop, m.sample_rate_hz);
        self.state = if self.gate.is_incremental() {
            self.version.new_state()
        } else {
            None
        };
        self.counters = metrics.map(|metrics| Counters::new(metrics, m));
    }
}

/// A stream's Prometheus counters that do not depend on its version.
#[derive(Debug)]
struct StreamCounters {
    rate_refusals: prometheus::IntCounter,
    late: prometheus::IntCounter,
}

/// One stream's session (see the module docs).
#[derive(Debug)]
pub struct Session<V: Version> {
    ctx: StreamCtx,
    cfg: SessionConfig,
    metrics: Option<Metrics>,
    counters: Option<StreamCounters>,
    p: Primary<V>,
    /// The controller, when the stream opened a torque profile.
    control: Option<ControlStage>,
    follow: Option<String>,
    hop: usize,
    lanes: Vec<ShadowLane<V>>,
    intake: Intake,
    opened: Instant,
    /// The primary's steps in flight, with when their message came.
    pending: InOrder<Instant>,
    /// The shadows' steps in flight, with their lane and when their message came.
    shadow_pending: InOrder<(usize, Instant)>,
    ready_shadows: Vec<ShadowResult>,
    verdicts: Verdicts,
    steps: Vec<Step>,
    shadow_steps: Vec<Step>,
    was_assisting: bool,
    seen_generation: u64,
    swap_to: Option<V>,
    /// The last version the session refused to move to (so it says so once per version).
    stayed_for: Option<(String, u32)>,
    out: Vec<Output>,
    /// For log lines: who is at the other end.
    peer: String,
    overload_logged: Option<Instant>,
    /// Samples recently received, for the idle timeout.
    liveness: Option<liveness::Liveness>,
    /// The stream's lane among the model's batches of whole windows.
    lane: crate::batcher::Lane,
}

/// What a new session is given.
#[derive(Debug)]
pub struct SessionSpec<V> {
    pub device_id: String,
    pub group: String,
    /// The version that gates.
    pub primary: V,
    /// The model whose default the session follows (`None`: pinned).
    pub follow: Option<String>,
    pub hop: usize,
    /// Shadows with their hops.
    pub shadows: Vec<(V, usize)>,
    /// Who is at the other end, for log lines.
    pub peer: String,
    /// The stream's controller, when it opened a torque profile.
    pub control: Option<ControlPlan>,
}

impl<V: Version> Session<V> {
    /// A session opened at `opened`; with `metrics`, it counts its decisions there (the server's
    /// streams), without, it counts nothing (offline runs).
    pub fn new(
        spec: SessionSpec<V>,
        cfg: SessionConfig,
        metrics: Option<&Metrics>,
        opened: Instant,
    ) -> Self {
        let SessionSpec {
            device_id,
            group,
            primary,
            follow,
            hop,
            shadows,
            peer,
            control,
        } = spec;
        let m = &primary.model().manifest;
        let mut intake = Intake::new(
            m.channels.len(),
            m.sample_rate_hz,
            m.window,
            hop,
            cfg.intake,
            0.0,
        );
        let ctx = StreamCtx {
            device_id,
            group,
            model: m.name.clone(),
            version: m.version,
        };
        let liveness = cfg
            .idle_timeout
            .map(|t| liveness::Liveness::new(t, m.sample_rate_hz, opened));
        let primary_key = format!("{}@{}", ctx.model, ctx.version);
        let lanes = shadows
            .into_iter()
            .map(|(v, hop)| ShadowLane::new(v, hop, &cfg, metrics, &primary_key))
            .collect();
        let p = Primary::new(primary, hop, &cfg, metrics);
        if p.gate.is_incremental() {
            intake.charge_windows_whole(p.gate.model().manifest.window);
        }
        let counters = metrics.map(|m| StreamCounters {
            rate_refusals: m.overload.with_label_values(&["rate"]),
            late: m.overload.with_label_values(&["late"]),
        });
        let mut s = Self {
            ctx,
            cfg,
            metrics: metrics.cloned(),
            counters,
            p,
            control: control.map(|plan| ControlStage::new(plan, metrics)),
            follow,
            hop,
            lanes,
            intake,
            opened,
            pending: InOrder::default(),
            shadow_pending: InOrder::default(),
            ready_shadows: Vec::new(),
            verdicts: Verdicts::default(),
            steps: Vec::new(),
            shadow_steps: Vec::new(),
            was_assisting: false,
            seen_generation: 0,
            swap_to: None,
            stayed_for: None,
            out: Vec::new(),
            peer,
            overload_logged: None,
            liveness,
            lane: crate::batcher::new_lane(),
        };
        s.emit_event(EventKind::Opened);
        s
    }

    pub fn ctx(&self) -> &StreamCtx {
        &self.ctx
    }

    /// The primary's gate (its model, hop and filter).
    pub fn gate(&self) -> &StreamGate {
        &self.p.gate
    }

    /// The highest sequence number the stream has sent.
    pub fn last_seq(&self) -> u64 {
        self.intake.last_seq()
    }

    /// The primary's steps in flight.
    pub fn in_flight(&self) -> usize {
        self.pending.len()
    }

    /// Whether the session takes a message now: not while a move waits for its window boundary,
    /// nor with `max_in_flight` of its steps in flight (backpressure).
    pub fn reading(&self, max_in_flight: usize) -> bool {
        self.swap_to.is_none() && self.pending.len() < max_in_flight
    }

    /// Takes what the session has put out since the last call, in order.
    pub fn take_output(&mut self) -> std::vec::Drain<'_, Output> {
        self.out.drain(..)
    }

    /// One message from the device, which arrived at `received`: admitted by the intake, then
    /// pushed through the gates; its steps go to their models.
    pub fn on_message(&mut self, msg: Message<'_>, received: Instant) {
        self.steps.clear();
        // What the message brings, admitted or not: a refused frame came too fast, not too
        // slowly.
        let brought = self.samples_in(msg);
        if let Some(l) = &mut self.liveness {
            l.saw(brought, received);
        }
        let now_s = received
            .saturating_duration_since(self.opened)
            .as_secs_f64();
        match self.intake.admit(msg, now_s) {
            Admitted::Frames { seq, samples } => {
                self.p.gate.push_frames(seq, samples, &mut self.steps);
                if let Some(c) = &mut self.control {
                    c.push_frames(seq, samples);
                }
                for (i, l) in self.lanes.iter_mut().enumerate() {
                    self.shadow_steps.clear();
                    l.gate.push_frames(seq, samples, &mut self.shadow_steps);
                    for step in self.shadow_steps.drain(..) {
                        let reply = l.version.submit_shadow(step, received + l.budget);
                        self.shadow_pending.push(reply, (i, received));
                    }
                }
            }
            Admitted::Window { seq, data } => {
                self.p.gate.push_window(seq, data, &mut self.steps);
                if let Some(c) = &mut self.control {
                    c.push_window(seq, data);
                }
            }
            Admitted::Refused { problem, lost } => {
                if let Some((seq, n)) = lost {
                    self.p.gate.skip_frame(seq, n);
                    for l in &mut self.lanes {
                        l.gate.skip_frame(seq, n);
                    }
                }
                if let Step::Problem {
                    reason: Reason::Overload,
                    detail,
                    ..
                } = &problem
                {
                    if let Some(c) = &self.counters {
                        c.rate_refusals.inc();
                    }
                    self.log_overload(detail, received);
                }
                self.steps.push(problem);
            }
        }
        let mut steps = std::mem::take(&mut self.steps);
        for step in steps.drain(..) {
            self.submit(step, received);
        }
        self.steps = steps;
        // A window still coming in reaches the model state as it arrives, after this frame's
        // steps: no advance of a whole window at its end (the batcher spreads such advances
        // too, but they cost the stream that carries them its deadline).
        if let Some(state) = &self.p.state
            && let Some((reset, samples)) = self.p.gate.take_feed()
            && let Err((reset, samples)) = self.p.version.feed(state, reset, samples)
        {
            self.p.gate.feed_refused(reset, samples);
        }
    }

    /// A message whose bytes arrived whole but are not a message (`why`, at `received`):
    /// answered in stream order with a disengaging decision that says why; the stream goes on.
    pub fn on_undecodable(&mut self, why: &str, received: Instant) {
        let step = Step::Problem {
            seq: self.intake.last_seq(),
            reason: Reason::InvalidInput,
            detail: format!("undecodable message: {why}"),
        };
        self.submit(step, received);
    }

    /// One primary step of a message that came at `received`, to its model in the stream's
    /// lane, due a deadline later; its reply joins the steps in flight.
    fn submit(&mut self, step: Step, received: Instant) {
        let deadline = received + self.p.deadline;
        let reply = self
            .p
            .version
            .submit_in_lane(self.lane, self.p.state.as_ref(), step, deadline);
        self.pending.push(reply, received);
    }

    /// The new samples `msg` brings: a frame's, a window's hop (0 for anything else, a ragged
    /// frame's incomplete sample included).
    pub fn samples_in(&self, msg: Message<'_>) -> u64 {
        let channels = self.p.gate.model().manifest.channels.len().max(1);
        match msg {
            Message::Frames { samples, .. } => (samples.len() / channels) as u64,
            Message::Window { .. } => self.hop as u64,
            Message::Open | Message::Empty => 0,
        }
    }

    /// A log line naming the client, at most once a second per stream.
    fn log_overload(&mut self, detail: &str, now: Instant) {
        if self
            .overload_logged
            .is_none_or(|t| now.saturating_duration_since(t) >= Duration::from_secs(1))
        {
            self.overload_logged = Some(now);
            tracing::warn!(device = %self.ctx.device_id, peer = %self.peer, %detail, "stream refused samples");
        }
    }

    /// Resolves the oldest primary step if its answer is in, or else a shadow's, at `now`: at
    /// most one result per call. `Ready(true)`: one was resolved (its output is waiting);
    /// `Ready(false)`: nothing is in flight; `Pending`: the oldest are still being scored (the
    /// waker is woken when one is answered).
    pub fn poll_result(&mut self, cx: &mut Context<'_>, now: Instant) -> Poll<bool> {
        let primary = self.pending.poll_next(cx);
        self.resolve_one(primary, |q| q.poll_next(cx), now)
    }

    /// [`Session::poll_result`] without a task, for callers that drive the session
    /// synchronously (offline evaluation, the fuzzers, tests): whether a result is in now.
    pub fn try_result(&mut self, now: Instant) -> Poll<bool> {
        let primary = self.pending.try_next();
        self.resolve_one(primary, InOrder::try_next, now)
    }

    fn resolve_one(
        &mut self,
        primary: Poll<Option<(Outcome, Instant)>>,
        shadow: impl FnOnce(&mut InOrder<(usize, Instant)>) -> Poll<Option<(Outcome, (usize, Instant))>>,
        now: Instant,
    ) -> Poll<bool> {
        let waiting = match primary {
            Poll::Ready(Some((outcome, received))) => {
                self.on_result(outcome, received, now);
                return Poll::Ready(true);
            }
            Poll::Ready(None) => false,
            Poll::Pending => true,
        };
        match shadow(&mut self.shadow_pending) {
            Poll::Ready(Some((outcome, (lane, received)))) => {
                self.on_shadow(lane, outcome, received, now);
                Poll::Ready(true)
            }
            Poll::Ready(None) if !waiting => Poll::Ready(false),
            Poll::Ready(None) | Poll::Pending => Poll::Pending,
        }
    }

    /// One primary result (in stream order): the decision goes out.
    fn on_result(&mut self, mut outcome: Outcome, received: Instant, now: Instant) {
        if let Outcome::Scored {
            score: Err(ScoreFailure::Overload(detail)),
            ..
        } = &outcome
        {
            // The inference queue was full: counted by the batcher; logged here with the client.
            self.log_overload(detail, now);
        }
        let elapsed = now.saturating_duration_since(received);
        // Every decision is fresh or disengaging: a result past its deadline is not used.
        if let Outcome::Scored { score, .. } = &mut outcome
            && score.is_ok()
            && elapsed > self.p.deadline
        {
            if let Some(c) = &self.counters {
                c.late.inc();
            }
            *score = Err(ScoreFailure::Late(format!(
                "result after {} us, past the {} us deadline",
                elapsed.as_micros(),
                self.p.deadline.as_micros()
            )));
        }
        let d = self.p.gate.resolve(outcome);
        if let Some(c) = &mut self.p.counters {
            c.count(&d, elapsed, self.was_assisting);
        }
        self.was_assisting = d.assist;
        self.verdicts.push(d.seq, d.assist);
        // Shadow results for windows up to this one ride along.
        let (ride, wait): (Vec<_>, Vec<_>) =
            self.ready_shadows.drain(..).partition(|s| s.seq <= d.seq);
        self.ready_shadows = wait;
        let shadows = ride
            .into_iter()
            .map(|mut s| {
                s.agrees_with_primary = self.verdicts.at(s.seq) == Some(s.would_assist);
                s
            })
            .collect();
        let command = self.control.as_mut().map(|c| c.command(&d));
        self.out.push(Output::Decision(Decision {
            gate: d,
            version: self.ctx.version,
            latency: elapsed,
            shadows,
            command,
        }));
    }

    /// One shadow result: kept to ride on the next primary decision.
    fn on_shadow(&mut self, lane: usize, outcome: Outcome, received: Instant, now: Instant) {
        if let Some(r) = self.lanes[lane].resolve(outcome, received, now) {
            self.ready_shadows.push(r);
        }
        // Without primary decisions to ride on (the stream ended), keep a bound.
        if self.ready_shadows.len() > 4 * Verdicts::KEEP {
            self.ready_shadows.remove(0);
        }
    }

    /// The session ends with the server's drain: the disengaging decision that says so, with
    /// every shadow result still waiting.
    pub fn draining(&mut self) -> Decision {
        let seq = self.intake.last_seq();
        Decision {
            gate: self.p.gate.draining(seq),
            version: self.ctx.version,
            latency: Duration::ZERO,
            shadows: std::mem::take(&mut self.ready_shadows),
            command: self.control.as_ref().map(|c| c.last_word(seq)),
        }
    }

    /// How often the transport should call [`Session::check_idle`] (`None`: no idle timeout).
    pub fn idle_check_every(&self) -> Option<Duration> {
        self.liveness.as_ref().map(|l| l.check_every())
    }

    /// Ends the session if, at `now`, it has sent less than a tenth of its sample rate's worth
    /// for longer than the idle timeout: its last word disengages and its slot is freed.
    pub fn check_idle(&mut self, now: Instant) -> Option<End> {
        let l = self.liveness.as_mut()?;
        let seen = l.idle(now)?;
        let detail = format!(
            "idle: {seen} samples in the last {:.1} s, under the {} (a tenth of the sample \
             rate) that keep a stream open; the stream ends and frees its slot",
            l.timeout().as_secs_f64(),
            l.floor()
        );
        tracing::warn!(device = %self.ctx.device_id, peer = %self.peer, samples = seen, "stream ended: idle");
        self.emit_event(EventKind::Ended {
            reason: detail.clone(),
        });
        Some(self.end(EndKind::Idle, Reason::SensorFault, detail))
    }

    /// The session ends because a newer one opened under its device id.
    pub fn superseded(&mut self) -> End {
        let detail = format!(
            "superseded: a newer stream opened under device id {:?}; this one ends",
            self.ctx.device_id
        );
        tracing::warn!(device = %self.ctx.device_id, peer = %self.peer, "stream superseded by a newer one under the same device id");
        self.end(EndKind::Superseded, Reason::Draining, detail)
    }

    /// A final disengaging decision at the last sample taken in.
    fn end(&self, kind: EndKind, reason: Reason, detail: String) -> End {
        End {
            last: self.last_word(reason, &detail),
            kind,
            detail,
        }
    }

    /// The stream's last word at the last sample taken in: disengaging, and 0 N·m on both legs
    /// where the stream has a controller (every end, and an end its transport causes).
    pub fn last_word(&self, reason: Reason, detail: &str) -> Decision {
        let seq = self.intake.last_seq();
        let mut last = Decision::last_word(seq, self.ctx.version, reason, detail);
        last.command = self.control.as_ref().map(|c| c.last_word(seq));
        last
    }

    /// Follows the stream's torque profile: a newer published version fades in.
    pub fn follow_profiles(&mut self, controllers: &Controllers) {
        if let Some(c) = &mut self.control {
            c.follow(controllers);
        }
    }

    /// Whether the stream runs the controller.
    pub fn controlled(&self) -> bool {
        self.control.is_some()
    }

    /// The versions in the model's registry changed: `ours` says whether the session's version
    /// is still loaded, `candidate` is the default it follows now (if it follows one). Plans a
    /// move (at the next window boundary, [`Session::at_boundary`]), says why it stays, or ends
    /// the session when its version is gone and it may not move.
    pub fn versions_changed(&mut self, ours: bool, candidate: Option<V>) -> Option<End> {
        let candidate = candidate.filter(|v| !v.is(&self.p.version));
        let compatible = candidate.and_then(|v| match self.p.gate.same_input(v.model()) {
            Ok(()) => Some(v),
            Err(why) => {
                self.stay(&v, &why);
                None
            }
        });
        match compatible {
            Some(v) => self.swap_to = Some(v),
            None if ours => self.swap_to = None,
            None => {
                // Our version was unloaded and there is nothing we may move to.
                self.swap_to = None;
                let why = if self.follow.is_some() {
                    "no compatible default version to move to"
                } else {
                    "the stream pinned this version"
                };
                let detail = format!(
                    "model {} v{} was unloaded ({why}); reopen the stream",
                    self.ctx.model, self.ctx.version
                );
                tracing::warn!(device = %self.ctx.device_id, model = %self.ctx.model, version = self.ctx.version, "stream ended: its version was unloaded ({why})");
                self.emit_event(EventKind::Ended {
                    reason: detail.clone(),
                });
                return Some(self.end(EndKind::Unloaded, Reason::ModelError, detail));
            }
        }
        None
    }

    /// At a window boundary (nothing in flight), a planned move happens.
    pub fn at_boundary(&mut self) -> Option<End> {
        if !self.pending.is_empty() {
            return None;
        }
        let next = self.swap_to.take()?;
        self.move_to(next)
    }

    /// The model this session follows, if it follows one.
    pub fn follows(&self) -> Option<&str> {
        self.follow.as_deref()
    }

    /// The session stays on its version instead of moving to `v` (said once per version).
    fn stay(&mut self, v: &V, why: &InputMismatch) {
        let m = &v.model().manifest;
        let key = (m.name.clone(), m.version);
        if self.stayed_for.as_ref() == Some(&key) {
            return;
        }
        tracing::warn!(device = %self.ctx.device_id, model = %self.ctx.model, version = self.ctx.version, to = key.1, %why, "stream stays on its version: the new default takes other input");
        self.emit_event(EventKind::Stays {
            to: key.1,
            reason: why.to_string(),
        });
        self.stayed_for = Some(key);
    }

    fn emit_event(&mut self, kind: EventKind) {
        self.out.push(Output::Event(Event {
            kind,
            version: self.ctx.version,
        }));
    }

    /// Moves the primary to `next` (same input: checked), keeping the buffered samples.
    fn move_to(&mut self, next: V) -> Option<End> {
        let from = self.ctx.version;
        match self
            .p
            .rebind(next, self.hop, &self.cfg, self.metrics.as_ref())
        {
            Ok(()) => {
                self.emit_event(EventKind::Closed);
                self.ctx.version = self.p.version.model().manifest.version;
                self.emit_event(EventKind::Opened);
                self.was_assisting = false;
                tracing::info!(device = %self.ctx.device_id, model = %self.ctx.model, from, to = self.ctx.version, "stream moved to the new default version (filter reset, samples kept)");
                self.emit_event(EventKind::Moved { from });
                None
            }
            Err(why) => {
                let detail = format!("cannot move to the new default: {why}");
                Some(self.end(EndKind::MoveFailed, Reason::ModelError, detail))
            }
        }
    }
}

impl Session<Arc<LoadedModel>> {
    /// Follows `registry`: when it changed since the last call, reads what the session's version
    /// and followed default are now ([`Session::versions_changed`]); then moves at a window
    /// boundary if a move is planned.
    pub fn follow(&mut self, registry: &Registry) -> Option<End> {
        let g = registry.generation();
        if g != self.seen_generation {
            self.seen_generation = g;
            let snapshot = registry.snapshot();
            let ours = snapshot
                .resolve(&self.ctx.model, self.ctx.version)
                .is_ok_and(|l| Arc::ptr_eq(&l, &self.p.version));
            let candidate = self
                .follow
                .as_ref()
                .and_then(|name| snapshot.resolve(name, 0).ok());
            if let Some(end) = self.versions_changed(ours, candidate) {
                return Some(end);
            }
        }
        self.at_boundary()
    }

    /// The registry generation the session was opened at (no change to follow before it).
    pub fn seen(mut self, generation: u64) -> Self {
        self.seen_generation = generation;
        self
    }
}

#[cfg(test)]
mod tests;
