//! `exogate.v1.Gate` over tonic: one task per stream owns that stream's gate; windows from all
//! streams meet in the model's batcher.
//!
//! A stream opens a model, or a routing group: then its device is given one primary arm (a sticky,
//! weighted split) and the group's shadows run beside it on the same frames, each with its own
//! gate. Shadow results ride along on the primary's decisions and never hold them up: a shadow
//! window runs under a budget (past it the batcher skips it, counted) and its result is attached
//! to the first primary decision sent after it is ready.
//!
//! A stream that did not pin a version follows its model's default: when the registry changes,
//! it moves to the new default at its next window boundary (no window in flight), with a fresh
//! gate (filter empty: warm-up, disengaged). Windows in flight finish on the version they began on.

use std::collections::VecDeque;
use std::pin::Pin;
use std::sync::Arc;
use std::time::{Duration, Instant};

use exogate_gate::gate::{GateConfig, GateDecision, Reason};
use exogate_gate::pipeline::{ScoreFailure, Step, StreamGate};
use exogate_proto::v1 as pb;
use futures::stream::FuturesOrdered;
use futures::{FutureExt, StreamExt};
use tokio::sync::mpsc;
use tokio_stream::wrappers::ReceiverStream;
use tokio_util::sync::CancellationToken;
use tonic::{Request, Response, Status, Streaming};

use crate::metrics::Metrics;
use crate::registry::{LoadedModel, Registry, ResolveError};
use crate::telemetry::Telemetry;
use crate::tls::PeerIdentity;

/// Limits and timing of the gate streams.
#[derive(Debug, Clone, Copy)]
pub struct StreamConfig {
    pub gate: GateConfig,
    /// Deadline from window complete to decision; `None` = one control period of the stream
    /// (`hop / sample_rate`).
    pub deadline: Option<Duration>,
    /// Windows of one stream in flight at once; past this the stream stops reading (backpressure).
    pub max_in_flight: usize,
    /// Most samples in one `Frames` message.
    pub max_frame_samples: usize,
    /// Score frames incrementally (sample by sample) for models with verified incremental
    /// weights; otherwise, and for whole-window messages, every window runs through ONNX Runtime.
    pub incremental: bool,
    /// Time a shadow window may take before it is skipped; `None` = the shadow's own period
    /// (its hop / sample rate).
    pub shadow_budget: Option<Duration>,
}

impl Default for StreamConfig {
    fn default() -> Self {
        Self {
            gate: GateConfig::default(),
            deadline: None,
            max_in_flight: 256,
            max_frame_samples: 4096,
            incremental: true,
            shadow_budget: None,
        }
    }
}

#[derive(Debug, Clone)]
pub struct GateService {
    pub registry: Arc<Registry>,
    pub metrics: Metrics,
    pub config: StreamConfig,
    pub shutdown: CancellationToken,
    pub telemetry: Telemetry,
    /// With mTLS: a stream's `Open.device_id` must match its client certificate.
    pub require_device_identity: bool,
}

/// The wire form of a gate reason.
pub fn reason_to_pb(r: Reason) -> pb::Reason {
    match r {
        Reason::InDistribution => pb::Reason::InDistribution,
        Reason::OutOfDistribution => pb::Reason::OutOfDistribution,
        Reason::WarmUp => pb::Reason::WarmUp,
        Reason::SensorFault => pb::Reason::SensorFault,
        Reason::InvalidInput => pb::Reason::InvalidInput,
        Reason::Deadline => pb::Reason::Deadline,
        Reason::ModelError => pb::Reason::ModelError,
        Reason::Draining => pb::Reason::Draining,
        Reason::Hold => pb::Reason::Hold,
    }
}

fn resolve_status(e: ResolveError) -> Status {
    Status::not_found(e.to_string())
}

/// What a stream is bound to, echoed in its decisions.
#[derive(Debug, Clone)]
struct StreamCtx {
    device_id: String,
    group: String,
    model: String,
    version: u32,
}

impl StreamCtx {
    fn decision(&self, d: GateDecision, latency: Duration) -> pb::Decision {
        pb::Decision {
            seq: d.seq,
            device_id: self.device_id.clone(),
            model: self.model.clone(),
            version: self.version,
            score: d.score,
            filtered_score: d.filtered_score,
            threshold: d.threshold,
            p_ood: d.p_ood,
            assist: d.assist,
            torque_scale: d.torque_scale,
            reason: reason_to_pb(d.reason) as i32,
            server_latency_us: latency.as_micros() as u64,
            detail: d.detail,
            group: self.group.clone(),
            shadows: Vec::new(),
        }
    }
}

/// Checks an `Open` against the model it names.
fn check_open(open: &pb::Open, loaded: &LoadedModel, max_hop: usize) -> Result<usize, Status> {
    let m = &loaded.model.manifest;
    if open.device_id.trim().is_empty() {
        return Err(Status::invalid_argument("open.device_id is empty"));
    }
    let want = m.channel_names();
    if open.channels.len() != want.len() {
        return Err(Status::failed_precondition(format!(
            "model {} v{} takes {} channels {:?}, the stream declares {}",
            m.name,
            m.version,
            want.len(),
            want,
            open.channels.len()
        )));
    }
    if let Some((i, (got, w))) = open
        .channels
        .iter()
        .zip(&want)
        .enumerate()
        .find(|(_, (g, w))| g != w)
    {
        return Err(Status::failed_precondition(format!(
            "channel {i} is {got:?}, model {} v{} expects {w:?} (order: {want:?})",
            m.name, m.version
        )));
    }
    if (open.sample_rate_hz - m.sample_rate_hz).abs() > 1e-6 * m.sample_rate_hz {
        return Err(Status::failed_precondition(format!(
            "stream sample rate {} Hz, model {} v{} was trained at {} Hz",
            open.sample_rate_hz, m.name, m.version, m.sample_rate_hz
        )));
    }
    let hop = open.hop.max(1) as usize;
    if hop > max_hop {
        return Err(Status::invalid_argument(format!(
            "hop {hop} is larger than the window ({max_hop} samples)"
        )));
    }
    Ok(hop)
}

/// A shadow of the stream, as planned at open.
struct ShadowPlan {
    loaded: Arc<LoadedModel>,
    hop: usize,
}

/// What an `Open` resolved to.
struct OpenPlan {
    ctx: StreamCtx,
    primary: Arc<LoadedModel>,
    /// The model whose default the stream follows (`None`: pinned to a version).
    follow: Option<String>,
    hop: usize,
    shadows: Vec<ShadowPlan>,
}

type DecisionStream = Pin<Box<dyn futures::Stream<Item = Result<pb::Decision, Status>> + Send>>;

#[tonic::async_trait]
impl pb::gate_server::Gate for GateService {
    type StreamStream = DecisionStream;

    async fn stream(
        &self,
        request: Request<Streaming<pb::StreamRequest>>,
    ) -> Result<Response<Self::StreamStream>, Status> {
        let identity = PeerIdentity::of(&request);
        let mut inbound = request.into_inner();
        let result = self.open_stream(&mut inbound, identity.as_ref()).await;
        let plan = match result {
            Ok(x) => x,
            Err(status) => {
                self.metrics
                    .stream_errors
                    .with_label_values(&[&format!("{:?}", status.code())])
                    .inc();
                return Err(status);
            }
        };
        let (tx, rx) = mpsc::channel(64);
        let svc = self.clone();
        tokio::spawn(async move {
            let device = plan.ctx.device_id.clone();
            svc.metrics.active_streams.inc();
            tracing::info!(
                device = %device, group = %plan.ctx.group, model = %plan.ctx.model,
                version = plan.ctx.version, hop = plan.hop, shadows = plan.shadows.len(),
                "stream opened"
            );
            svc.run_stream(plan, inbound, tx).await;
            svc.metrics.active_streams.dec();
            tracing::info!(device = %device, "stream closed");
        });
        Ok(Response::new(Box::pin(ReceiverStream::new(rx))))
    }

    async fn score(
        &self,
        request: Request<pb::ScoreRequest>,
    ) -> Result<Response<pb::ScoreResponse>, Status> {
        let req = request.into_inner();
        let loaded = self
            .registry
            .snapshot()
            .resolve(&req.model, req.version)
            .map_err(resolve_status)?;
        let m = &loaded.model.manifest;
        let open = pb::Open {
            device_id: "score".into(),
            model: req.model.clone(),
            version: m.version,
            channels: req.channels.clone(),
            sample_rate_hz: m.sample_rate_hz,
            hop: req.hop,
        };
        let hop = check_open(&open, &loaded, m.window)?;
        let ctx = StreamCtx {
            device_id: String::new(),
            group: String::new(),
            model: m.name.clone(),
            version: m.version,
        };
        let mut gate = StreamGate::new(loaded.model.clone(), hop, self.config.gate);
        let mut steps = Vec::with_capacity(req.windows.len());
        for (i, w) in req.windows.iter().enumerate() {
            // Window i ends at sample (window - 1) + i * hop.
            let seq = (m.window - 1 + i * hop) as u64;
            gate.push_window(seq, &w.data, &mut steps);
        }
        let deadline = Instant::now() + Duration::from_secs(60);
        let started = Instant::now();
        let replies: Vec<_> = steps
            .iter_mut()
            .map(|s| match s {
                Step::Score { input, .. } => {
                    Some(loaded.batcher.submit(std::mem::take(input), deadline))
                }
                Step::Advance { .. } | Step::Problem { .. } => None,
            })
            .collect();
        let mut resp = pb::ScoreResponse {
            model: m.name.clone(),
            version: m.version,
            scores: Vec::with_capacity(steps.len()),
            decisions: Vec::with_capacity(steps.len()),
        };
        for (step, reply) in steps.into_iter().zip(replies) {
            let score = match reply {
                Some(rx) => Some(rx.await.unwrap_or_else(|_| {
                    Err(ScoreFailure::Model("inference thread stopped".into()))
                })),
                None => None,
            };
            let d = gate.resolve(step, score);
            resp.scores.push(d.score.unwrap_or(f64::NAN));
            resp.decisions.push(ctx.decision(d, started.elapsed()));
        }
        Ok(Response::new(resp))
    }
}

type Pending = Pin<
    Box<
        dyn std::future::Future<Output = (Step, Option<Result<f64, ScoreFailure>>, Instant)> + Send,
    >,
>;

type ShadowPending = Pin<
    Box<
        dyn std::future::Future<Output = (usize, Step, Option<Result<f64, ScoreFailure>>, Instant)>
            + Send,
    >,
>;

type StepFuture =
    Pin<Box<dyn std::future::Future<Output = (Step, Option<Result<f64, ScoreFailure>>)> + Send>>;

/// Submits one step of a gate to its model: a scoring job, an incremental advance, or (for a
/// problem) nothing.
fn submit_step(
    batcher: &crate::batcher::Batcher,
    tcn_state: Option<&crate::batcher::SharedState>,
    step: Step,
    deadline: Instant,
) -> StepFuture {
    let stopped = || Err(ScoreFailure::Model("inference thread stopped".into()));
    match step {
        Step::Score { seq, input } => {
            let rx = batcher.submit(input, deadline);
            Box::pin(rx.map(move |r| {
                (
                    Step::Score {
                        seq,
                        input: Vec::new(),
                    },
                    Some(r.unwrap_or_else(|_| stopped())),
                )
            }))
        }
        Step::Advance {
            seq,
            reset,
            samples,
        } => {
            let done = Step::Advance {
                seq,
                reset,
                samples: Vec::new(),
            };
            match tcn_state {
                Some(state) => {
                    let rx = batcher.submit_advance(state.clone(), reset, samples, deadline);
                    Box::pin(rx.map(move |r| (done, Some(r.unwrap_or_else(|_| stopped())))))
                }
                None => Box::pin(futures::future::ready((
                    done,
                    Some(Err(ScoreFailure::Model(
                        "no incremental state for this stream".into(),
                    ))),
                ))),
            }
        }
        problem => Box::pin(futures::future::ready((problem, None))),
    }
}

/// The stream's primary: the model version that gates, with its gate and labels.
struct Primary {
    loaded: Arc<LoadedModel>,
    gate: StreamGate,
    tcn_state: Option<crate::batcher::SharedState>,
    name: String,
    version: String,
    latency: prometheus::Histogram,
    deadline: Duration,
    /// `exogate_decisions_total` children by (disengage?, reason), looked up once each: a label
    /// lookup per decision is measurable at tens of thousands of decisions per second.
    counters: [[Option<prometheus::IntCounter>; 10]; 2],
}

impl Primary {
    fn count(&mut self, metrics: &Metrics, assist: bool, reason: Reason) {
        let slot = &mut self.counters[usize::from(!assist)][reason_to_pb(reason) as usize % 10];
        let c = slot.get_or_insert_with(|| {
            let outcome = if assist { "assist" } else { "disengage" };
            metrics.decisions.with_label_values(&[
                self.name.as_str(),
                &self.version,
                "primary",
                outcome,
                reason.as_str(),
            ])
        });
        c.inc();
    }
}

impl Primary {
    fn bind(svc: &GateService, loaded: Arc<LoadedModel>, hop: usize) -> Self {
        let m = &loaded.model.manifest;
        let version = m.version.to_string();
        let latency = svc
            .metrics
            .decision_latency
            .with_label_values(&[m.name.as_str(), &version]);
        let deadline = svc
            .config
            .deadline
            .unwrap_or_else(|| Duration::from_secs_f64(hop as f64 / m.sample_rate_hz));
        let gate = if svc.config.incremental {
            StreamGate::with_incremental(loaded.model.clone(), hop, svc.config.gate)
        } else {
            StreamGate::new(loaded.model.clone(), hop, svc.config.gate)
        };
        let tcn_state = if gate.is_incremental() {
            loaded.batcher.new_state()
        } else {
            None
        };
        Self {
            name: m.name.clone(),
            version,
            latency,
            deadline,
            gate,
            tcn_state,
            loaded,
            counters: Default::default(),
        }
    }
}

/// One shadow of a stream: its own gate on the same frames, full-window, at its own hop.
struct ShadowLane {
    loaded: Arc<LoadedModel>,
    gate: StreamGate,
    name: String,
    version: u32,
    budget: Duration,
    label_version: String,
    skipped: prometheus::IntCounter,
}

/// Recent primary verdicts, to compare shadow results with the primary's verdict at their seq.
#[derive(Default)]
struct Verdicts(VecDeque<(u64, bool)>);

impl Verdicts {
    const KEEP: usize = 2048;

    fn push(&mut self, seq: u64, assist: bool) {
        if self.0.len() == Self::KEEP {
            self.0.pop_front();
        }
        self.0.push_back((seq, assist));
    }

    /// The primary's verdict in force at `seq` (its latest decision at or before it).
    fn at(&self, seq: u64) -> Option<bool> {
        let i = self.0.partition_point(|&(s, _)| s <= seq);
        (i > 0).then(|| self.0[i - 1].1)
    }
}

impl GateService {
    async fn open_stream(
        &self,
        inbound: &mut Streaming<pb::StreamRequest>,
        identity: Option<&PeerIdentity>,
    ) -> Result<OpenPlan, Status> {
        let first = inbound
            .message()
            .await?
            .ok_or_else(|| Status::invalid_argument("the stream ended before its open message"))?;
        let Some(pb::stream_request::Msg::Open(open)) = first.msg else {
            return Err(Status::invalid_argument(
                "the first message of a stream must be open",
            ));
        };
        if self.require_device_identity {
            match identity {
                Some(id) if id.matches(&open.device_id) => {}
                Some(id) => {
                    return Err(Status::permission_denied(format!(
                        "device id {:?} does not match the client certificate ({})",
                        open.device_id,
                        id.describe()
                    )));
                }
                None => {
                    return Err(Status::unauthenticated(
                        "this server identifies devices by client certificate; none was presented",
                    ));
                }
            }
        }
        let snapshot = self.registry.snapshot();
        let (group, model, version, shadows) = match snapshot.groups.get(&open.model) {
            Some(g) => {
                if open.version != 0 {
                    return Err(Status::invalid_argument(format!(
                        "{:?} is a routing group: its versions come from the routing, open.version must be 0",
                        open.model
                    )));
                }
                let arm = g.arm_for(&open.model, &open.device_id);
                (
                    open.model.clone(),
                    arm.model.clone(),
                    arm.version,
                    g.shadows.clone(),
                )
            }
            None => (String::new(), open.model.clone(), open.version, Vec::new()),
        };
        let primary = snapshot.resolve(&model, version).map_err(|e| {
            if group.is_empty() {
                resolve_status(e)
            } else {
                Status::unavailable(format!("group {group:?}: primary {e}"))
            }
        })?;
        let hop = check_open(&open, &primary, primary.model.window())?;
        let mut planned = Vec::new();
        for s in &shadows {
            let loaded = match snapshot.resolve(&s.model, s.version) {
                Ok(l) => l,
                Err(e) => {
                    tracing::warn!(group = %group, %e, "shadow not loaded: skipped for this stream");
                    continue;
                }
            };
            if let Err(e) = check_open(&open, &loaded, loaded.model.window()) {
                tracing::warn!(group = %group, shadow = %s.model, e = %e.message(), "shadow does not fit the stream: skipped");
                continue;
            }
            let want = (s.hop as usize).max(hop);
            let shadow_hop = (want.div_ceil(hop) * hop).min(loaded.model.window());
            planned.push(ShadowPlan {
                loaded,
                hop: shadow_hop,
            });
        }
        let ctx = StreamCtx {
            device_id: open.device_id.clone(),
            group,
            model: primary.model.manifest.name.clone(),
            version: primary.model.manifest.version,
        };
        Ok(OpenPlan {
            ctx,
            follow: (version == 0).then_some(model),
            primary,
            hop,
            shadows: planned,
        })
    }

    fn shadow_lane(&self, primary: &str, plan: ShadowPlan) -> ShadowLane {
        let m = &plan.loaded.model.manifest;
        let version = m.version.to_string();
        let budget = self
            .config
            .shadow_budget
            .unwrap_or_else(|| Duration::from_secs_f64(plan.hop as f64 / m.sample_rate_hz));
        let shadow = format!("{}@{}", m.name, m.version);
        ShadowLane {
            gate: StreamGate::new(plan.loaded.model.clone(), plan.hop, self.config.gate),
            name: m.name.clone(),
            version: m.version,
            budget,
            label_version: version,
            skipped: self
                .metrics
                .shadow_skipped
                .with_label_values(&[primary, &shadow]),
            loaded: plan.loaded,
        }
    }

    async fn run_stream(
        &self,
        plan: OpenPlan,
        mut inbound: Streaming<pb::StreamRequest>,
        tx: mpsc::Sender<Result<pb::Decision, Status>>,
    ) {
        let OpenPlan {
            mut ctx,
            primary,
            follow,
            hop,
            shadows,
        } = plan;
        let mut p = Primary::bind(self, primary, hop);
        self.telemetry
            .stream_opened(&ctx.device_id, &ctx.model, ctx.version);
        let primary_key = format!("{}@{}", ctx.model, ctx.version);
        let mut lanes: Vec<ShadowLane> = shadows
            .into_iter()
            .map(|s| self.shadow_lane(&primary_key, s))
            .collect();
        let mut pending: FuturesOrdered<Pending> = FuturesOrdered::new();
        let mut shadow_pending: FuturesOrdered<ShadowPending> = FuturesOrdered::new();
        let mut ready_shadows: Vec<pb::ShadowResult> = Vec::new();
        let mut verdicts = Verdicts::default();
        let mut steps = Vec::new();
        let mut shadow_steps = Vec::new();
        let mut last_seq = 0u64;
        let mut was_assisting = false;
        let mut inbound_open = true;
        let mut seen_generation = self.registry.generation();
        let mut swap_to: Option<Arc<LoadedModel>> = None;
        let channels = p.loaded.model.manifest.channels.len();
        let max_values = self.config.max_frame_samples * channels;
        loop {
            // A window boundary with nothing in flight: move to the model's new default.
            if let Some(next) = swap_to.take_if(|_| pending.is_empty()) {
                self.telemetry
                    .stream_closed(&ctx.device_id, &ctx.model, ctx.version);
                let from = ctx.version;
                p = Primary::bind(self, next, hop);
                ctx.version = p.loaded.model.manifest.version;
                self.telemetry
                    .stream_opened(&ctx.device_id, &ctx.model, ctx.version);
                was_assisting = false;
                tracing::info!(device = %ctx.device_id, model = %ctx.model, from, to = ctx.version, "stream moved to the new default version (filter reset)");
            }
            if let Some(name) = &follow {
                let g = self.registry.generation();
                if g != seen_generation {
                    seen_generation = g;
                    match self.registry.snapshot().resolve(name, 0) {
                        Ok(l) if !Arc::ptr_eq(&l, &p.loaded) => swap_to = Some(l),
                        Ok(_) => swap_to = None,
                        // The model is gone: finish on the version the stream holds.
                        Err(_) => {}
                    }
                }
            }
            let reading =
                inbound_open && swap_to.is_none() && pending.len() < self.config.max_in_flight;
            tokio::select! {
                biased;
                () = self.shutdown.cancelled() => {
                    let mut d = ctx.decision(p.gate.draining(last_seq), Duration::ZERO);
                    d.shadows = std::mem::take(&mut ready_shadows);
                    self.telemetry.decision(&d);
                    let _ = tx.send(Ok(d)).await;
                    break;
                }
                Some((step, score, received)) = pending.next(), if !pending.is_empty() => {
                    let d = p.gate.resolve(step, score);
                    if d.assist != was_assisting {
                        let dir = if d.assist { "engage" } else { "disengage" };
                        self.metrics.gate_transitions.with_label_values(&[p.name.as_str(), &p.version, dir]).inc();
                        was_assisting = d.assist;
                    }
                    p.count(&self.metrics, d.assist, d.reason);
                    let elapsed = received.elapsed();
                    p.latency.observe(elapsed.as_secs_f64());
                    verdicts.push(d.seq, d.assist);
                    let mut d = ctx.decision(d, elapsed);
                    // Shadow results for windows up to this one ride along.
                    let (ride, wait): (Vec<_>, Vec<_>) =
                        ready_shadows.drain(..).partition(|s| s.seq <= d.seq);
                    ready_shadows = wait;
                    d.shadows = ride
                        .into_iter()
                        .map(|mut s| {
                            s.agrees_with_primary = verdicts.at(s.seq) == Some(s.would_assist);
                            s
                        })
                        .collect();
                    self.telemetry.decision(&d);
                    if tx.send(Ok(d)).await.is_err() {
                        break; // the client is gone
                    }
                }
                Some((lane, step, score, received)) = shadow_pending.next(), if !shadow_pending.is_empty() => {
                    let l = &mut lanes[lane];
                    let skipped = matches!(score, Some(Err(ScoreFailure::Deadline(_))));
                    let d = l.gate.resolve(step, score);
                    if skipped {
                        l.skipped.inc();
                    } else {
                        let outcome = if d.assist { "assist" } else { "disengage" };
                        self.metrics
                            .decisions
                            .with_label_values(&[l.name.as_str(), &l.label_version, "shadow", outcome, d.reason.as_str()])
                            .inc();
                        ready_shadows.push(pb::ShadowResult {
                            model: l.name.clone(),
                            version: l.version,
                            seq: d.seq,
                            score: d.score,
                            filtered_score: d.filtered_score,
                            p_ood: d.p_ood,
                            threshold: d.threshold,
                            would_assist: d.assist,
                            reason: reason_to_pb(d.reason) as i32,
                            latency_us: received.elapsed().as_micros() as u64,
                            agrees_with_primary: false,
                        });
                        // Without primary decisions to ride on (the stream ended), keep a bound.
                        if ready_shadows.len() > 4 * Verdicts::KEEP {
                            ready_shadows.remove(0);
                        }
                    }
                }
                msg = inbound.message(), if reading => {
                    let received = Instant::now();
                    match msg {
                        Ok(Some(req)) => {
                            steps.clear();
                            match req.msg {
                                Some(pb::stream_request::Msg::Frames(f)) => {
                                    if f.samples.len() > max_values {
                                        steps.push(Step::Problem {
                                            seq: f.seq,
                                            reason: Reason::InvalidInput,
                                            detail: format!(
                                                "frame of {} values exceeds the limit of {} samples x {channels} channels",
                                                f.samples.len(), self.config.max_frame_samples
                                            ),
                                        });
                                    } else {
                                        p.gate.push_frames(f.seq, &f.samples, &mut steps);
                                        for (i, l) in lanes.iter_mut().enumerate() {
                                            shadow_steps.clear();
                                            l.gate.push_frames(f.seq, &f.samples, &mut shadow_steps);
                                            for step in shadow_steps.drain(..) {
                                                let fut = submit_step(l.loaded.shadow_batcher(), None, step, received + l.budget);
                                                shadow_pending.push_back(Box::pin(fut.map(move |(s, r)| (i, s, r, received))));
                                            }
                                        }
                                    }
                                }
                                Some(pb::stream_request::Msg::Window(w)) => p.gate.push_window(w.seq, &w.data, &mut steps),
                                Some(pb::stream_request::Msg::Open(_)) => steps.push(Step::Problem {
                                    seq: last_seq,
                                    reason: Reason::InvalidInput,
                                    detail: "the stream is already open (a second open message is ignored)".into(),
                                }),
                                None => steps.push(Step::Problem {
                                    seq: last_seq,
                                    reason: Reason::InvalidInput,
                                    detail: "empty stream message".into(),
                                }),
                            }
                            for step in steps.drain(..) {
                                last_seq = last_seq.max(step.seq());
                                let fut = submit_step(&p.loaded.batcher, p.tcn_state.as_ref(), step, received + p.deadline);
                                pending.push_back(Box::pin(fut.map(move |(s, r)| (s, r, received))));
                            }
                        }
                        Ok(None) => inbound_open = false,
                        Err(status) => {
                            // A transport or decoding failure (e.g. a message over the size
                            // limit): the stream cannot continue; tell the client why.
                            tracing::warn!(device = %ctx.device_id, %status, "inbound stream failed");
                            self.metrics.stream_errors.with_label_values(&[&format!("{:?}", status.code())]).inc();
                            let _ = tx.send(Err(status)).await;
                            break;
                        }
                    }
                }
                else => break,
            }
            if !inbound_open && pending.is_empty() {
                break;
            }
        }
        self.telemetry
            .stream_closed(&ctx.device_id, &ctx.model, ctx.version);
    }
}
