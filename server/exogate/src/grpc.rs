//! `exogate.v1.Gate` over tonic: one loop per stream owns that stream's gate, run in hyper's task
//! for the stream through its response body ([`crate::drive`]); windows from all streams meet in
//! the model's batcher.
//!
//! A stream opens a model, or a routing group: then its device is given one primary arm (a sticky,
//! weighted split) and the group's shadows run beside it on the same frames, each with its own
//! gate. Shadow results ride along on the primary's decisions and never hold them up: a shadow
//! window runs under a budget (past it the batcher skips it, counted) and its result is attached
//! to the first primary decision sent after it is ready.
//!
//! # Life of a frame
//! 1. hyper's connection task puts the frame's bytes in the stream's HTTP/2 buffer and wakes the
//!    stream; tonic decodes a `StreamRequest` when the stream's loop takes it
//!    (`StreamTask::on_message`). **The decision's deadline counts from that wake** (the first
//!    since the loop last found its input empty, [`crate::drive`]): time the loop waited to
//!    run, on a busy worker or held by a client that stopped reading, counts; bytes that waited
//!    in the socket before hyper read them are not seen.
//! 2. The [`Intake`] admits it or refuses it (second `Open`, oversized, faster than real time:
//!    a disengaging decision, never queued).
//! 3. The primary's [`StreamGate`] turns it into steps (window checks, standardisation); each
//!    step goes to the model's batcher (`submit_step`) with its deadline, and the shadows'
//!    gates take the same samples.
//! 4. The batcher's thread runs the step with other streams' (ONNX Runtime, or the native
//!    incremental TCN) and answers on the step's oneshot.
//! 5. `StreamTask::on_result`: a result past its deadline becomes a `deadline` decision (the
//!    filter empties); otherwise the gate filters, thresholds and decides; shadow results ride
//!    along; the decision goes to the stream's outbound queue and to telemetry.
//!
//! # Model changes
//! A stream that did not pin a version follows its model's default. When the registry changes it
//! moves to the new default at its next window boundary (nothing in flight), **only if** the new
//! version takes the same input (channels with their ranges, rate, window); otherwise it stays on
//! its version and a `stream_stays` event says why. A move keeps the buffered samples, so windows
//! keep coming at every hop, each a disengaging decision (warm-up, then hold) until the new
//! version's filter is full. A stream whose version is unloaded moves the same way if it may;
//! otherwise (pinned, or no compatible default) it gets a final disengaging decision and
//! `FAILED_PRECONDITION`. Windows in flight finish on the version they began on.
//!
//! # Faults
//! A panic in a stream task is caught: the device gets a final disengaging decision and
//! `INTERNAL`, and the server goes on.
//!
//! # One stream per device
//! A stream opened under a device id that already streams supersedes the older stream: that one
//! gets a final disengaging decision (reason `draining`) and `ABORTED`. A device that reconnects
//! before its old connection was reaped gets through at once, and two streams never mix under
//! one id.

use std::collections::VecDeque;
use std::pin::Pin;
use std::sync::Arc;
use std::sync::atomic::{AtomicU32, AtomicU64, Ordering};
use std::time::{Duration, Instant};

use exogate_core::replies::{InOrder, Reply};
use exogate_gate::gate::{GateDecision, GateOverrides, Reason};
use exogate_gate::intake::{Admitted, Intake, IntakeLimits, Message};
use exogate_gate::pipeline::{Outcome, ScoreFailure, Step, StreamGate};
use exogate_gate::sync::lock;
use exogate_proto::v1 as pb;
use futures::StreamExt;
use serde_json::json;
use tokio::sync::{OwnedSemaphorePermit, Semaphore};
use tokio_util::sync::CancellationToken;
use tonic::{Request, Response, Status, Streaming};

use crate::auth::AdminAuth;
use crate::device_tokens::{self, DeviceTokens, TokenDenied};
use crate::drive::{Driven, Outbox};
use crate::telemetry::Telemetry;
use crate::tls::PeerIdentity;
use crate::wire::reason_to_pb;
use exogate_core::metrics::Metrics;
use exogate_core::registry::{LoadedModel, Registry, ResolveError};

/// Longest `Open.device_id`, in bytes.
pub const MAX_DEVICE_ID_BYTES: usize = 128;

/// Limits of `Gate/Score`, the unary batch-scoring call. It runs below streaming priority: on
/// each model's own background inference thread and bounded queue.
#[derive(Debug, Clone, Copy)]
pub struct ScoreLimits {
    /// Calls served at once; past it a call is refused with RESOURCE_EXHAUSTED.
    pub concurrency: usize,
    /// Most windows in one call (RESOURCE_EXHAUSTED past it: split the call).
    pub max_windows: usize,
    /// Windows of one call in the inference queue at once.
    pub in_flight: usize,
    /// Time one window may take, queue included, before it is answered `deadline`.
    pub window_deadline: Duration,
}

impl Default for ScoreLimits {
    fn default() -> Self {
        Self {
            concurrency: 2,
            max_windows: 4096,
            in_flight: 32,
            window_deadline: Duration::from_secs(10),
        }
    }
}

/// Limits and timing of the gate streams.
#[derive(Debug, Clone, Copy)]
pub struct StreamConfig {
    /// Hold and ramp given by the server (flags); what they leave open comes from each bundle.
    pub gate: GateOverrides,
    /// Deadline from message received to decision; `None` = one control period of the stream
    /// (`hop / sample_rate`). A result later than this is sent as a `deadline` decision.
    pub deadline: Option<Duration>,
    /// Windows of one stream in flight at once (its share of the inference queue); past this
    /// the stream stops reading (backpressure).
    pub max_in_flight: usize,
    /// Frame size and real-time budget of each stream.
    pub intake: IntakeLimits,
    /// Score frames incrementally (sample by sample) for models with verified incremental
    /// weights; otherwise, and for whole-window messages, every window runs through ONNX Runtime.
    pub incremental: bool,
    /// Time a shadow window may take before it is skipped; `None` = the shadow's own period
    /// (its hop / sample rate).
    pub shadow_budget: Option<Duration>,
    /// Time from the stream's start to its `Open` message; past it the stream is refused with
    /// DEADLINE_EXCEEDED.
    pub open_timeout: Duration,
    /// Open gate streams at once, over all connections; past it a new stream is refused with
    /// RESOURCE_EXHAUSTED.
    pub max_streams: usize,
    pub score: ScoreLimits,
    /// Test seam: the stream task panics on a frame starting at this sequence number.
    #[cfg(test)]
    pub panic_at_seq: Option<u64>,
}

impl Default for StreamConfig {
    fn default() -> Self {
        Self {
            gate: GateOverrides::NONE,
            deadline: None,
            max_in_flight: 16,
            intake: IntakeLimits::default(),
            incremental: true,
            shadow_budget: None,
            open_timeout: Duration::from_secs(5),
            max_streams: 2048,
            score: ScoreLimits::default(),
            #[cfg(test)]
            panic_at_seq: None,
        }
    }
}

#[derive(Debug, Clone)]
pub struct GateService {
    pub registry: Arc<Registry>,
    pub metrics: Metrics,
    pub config: StreamConfig,
    /// The streams' drain: cancelled when the server drains, once health says NOT_SERVING;
    /// every stream then gets a `draining` decision and ends.
    pub shutdown: CancellationToken,
    pub telemetry: Telemetry,
    /// With mTLS: a stream's `Open.device_id` must match its client certificate.
    pub require_device_identity: bool,
    /// With `--device-tokens`: a stream must carry its device's token.
    pub device_tokens: Option<Arc<DeviceTokens>>,
    /// `Gate/Score` needs the admin token when reads are protected.
    pub admin: AdminAuth,
    streams: Arc<Semaphore>,
    score_calls: Arc<Semaphore>,
    /// The live stream of each device id: a newer stream under the same id supersedes it.
    live: Arc<std::sync::Mutex<std::collections::HashMap<String, (u64, CancellationToken)>>>,
    next_stream: Arc<AtomicU64>,
}

impl GateService {
    #[allow(clippy::too_many_arguments)]
    pub fn new(
        registry: Arc<Registry>,
        metrics: Metrics,
        config: StreamConfig,
        shutdown: CancellationToken,
        telemetry: Telemetry,
        require_device_identity: bool,
        device_tokens: Option<Arc<DeviceTokens>>,
        admin: AdminAuth,
    ) -> Self {
        Self {
            streams: Arc::new(Semaphore::new(config.max_streams)),
            score_calls: Arc::new(Semaphore::new(config.score.concurrency)),
            live: Arc::default(),
            next_stream: Arc::default(),
            registry,
            metrics,
            config,
            shutdown,
            telemetry,
            require_device_identity,
            device_tokens,
            admin,
        }
    }

    fn refuse(&self, limit: &str, status: Status) -> Status {
        self.metrics
            .limit_refusals
            .with_label_values(&[limit])
            .inc();
        status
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

    /// A disengaging decision that ends the stream.
    fn last_word(&self, seq: u64, reason: Reason, detail: String) -> pb::Decision {
        pb::Decision {
            seq,
            device_id: self.device_id.clone(),
            model: self.model.clone(),
            version: self.version,
            assist: false,
            torque_scale: 0.0,
            reason: reason_to_pb(reason) as i32,
            detail,
            group: self.group.clone(),
            ..Default::default()
        }
    }
}

/// Checks an `Open.device_id`: at most [`MAX_DEVICE_ID_BYTES`] printable bytes, no leading or
/// trailing space (it names the device in logs, Zenoh keys and the dashboard).
fn check_device_id(id: &str) -> Result<(), Status> {
    if id.trim().is_empty() {
        return Err(Status::invalid_argument("open.device_id is empty"));
    }
    if id.len() > MAX_DEVICE_ID_BYTES {
        return Err(Status::invalid_argument(format!(
            "open.device_id is {} bytes, at most {MAX_DEVICE_ID_BYTES} are allowed",
            id.len()
        )));
    }
    if let Some(c) = id
        .chars()
        .find(|c| c.is_control() || c.is_whitespace() && *c != ' ')
    {
        return Err(Status::invalid_argument(format!(
            "open.device_id holds the non-printable character {:?}; use printable characters",
            c
        )));
    }
    if id.trim() != id {
        return Err(Status::invalid_argument(
            "open.device_id has leading or trailing spaces",
        ));
    }
    Ok(())
}

/// Checks the parts of an `Open` that need no model: the device id and every float.
fn check_open_fields(open: &pb::Open) -> Result<(), Status> {
    check_device_id(&open.device_id)?;
    if !open.sample_rate_hz.is_finite() || open.sample_rate_hz <= 0.0 {
        return Err(Status::invalid_argument(format!(
            "open.sample_rate_hz must be a finite positive number, not {}",
            open.sample_rate_hz
        )));
    }
    Ok(())
}

/// Checks an `Open` against the model it names.
fn check_open(open: &pb::Open, loaded: &LoadedModel, max_hop: usize) -> Result<usize, Status> {
    let m = &loaded.model.manifest;
    check_open_fields(open)?;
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
        let got: String = got.chars().take(64).collect();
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

/// What a stream task has done so far, readable from outside it (for its last word after a
/// panic).
#[derive(Debug, Default)]
struct Progress {
    last_seq: AtomicU64,
    version: AtomicU32,
}

type DecisionStream = Pin<Box<dyn futures::Stream<Item = Result<pb::Decision, Status>> + Send>>;

#[tonic::async_trait]
impl pb::gate_server::Gate for GateService {
    type StreamStream = DecisionStream;

    async fn stream(
        &self,
        request: Request<Streaming<pb::StreamRequest>>,
    ) -> Result<Response<Self::StreamStream>, Status> {
        let peer = request
            .remote_addr()
            .map_or_else(|| "unknown".to_string(), |a| a.to_string());
        let Ok(permit) = self.streams.clone().try_acquire_owned() else {
            tracing::warn!(%peer, limit = self.config.max_streams, "stream refused: the server holds its maximum of open streams");
            return Err(self.refuse(
                "streams",
                Status::resource_exhausted(format!(
                    "the server holds its maximum of {} open streams; retry later or another server",
                    self.config.max_streams
                )),
            ));
        };
        let identity = PeerIdentity::of(&request);
        let token = request
            .metadata()
            .get(device_tokens::METADATA_KEY)
            .map(|v| v.as_bytes().to_vec());
        let mut inbound = request.into_inner();
        let opened = tokio::time::timeout(
            self.config.open_timeout,
            self.open_stream(&mut inbound, identity.as_ref(), token.as_deref()),
        )
        .await
        .unwrap_or_else(|_| {
            tracing::warn!(%peer, timeout = ?self.config.open_timeout, "stream refused: no open message in time");
            Err(self.refuse(
                "open_timeout",
                Status::deadline_exceeded(format!(
                    "no open message within {:?} of the stream's start",
                    self.config.open_timeout
                )),
            ))
        });
        let plan = match opened {
            Ok(x) => x,
            Err(status) => {
                self.metrics
                    .stream_errors
                    .with_label_values(&[&format!("{:?}", status.code())])
                    .inc();
                return Err(status);
            }
        };
        Ok(Response::new(self.drive(plan, inbound, peer, permit)))
    }

    async fn score(
        &self,
        request: Request<pb::ScoreRequest>,
    ) -> Result<Response<pb::ScoreResponse>, Status> {
        let peer = request
            .remote_addr()
            .map_or_else(|| "unknown".to_string(), |a| a.to_string());
        if self.admin.protect_read {
            let header = request
                .metadata()
                .get("authorization")
                .and_then(|v| v.to_str().ok());
            if self.admin.check(header, false).is_err() {
                tracing::warn!(%peer, "score refused: reads are protected and the call has no valid admin token");
                return Err(self.refuse(
                    "score_auth",
                    Status::unauthenticated(
                        "reads are protected (--protect-read): Gate/Score needs authorization: Bearer <admin token>",
                    ),
                ));
            }
        }
        let req = request.into_inner();
        let limits = self.config.score;
        if req.windows.len() > limits.max_windows {
            tracing::warn!(%peer, windows = req.windows.len(), limit = limits.max_windows, "score refused: too many windows in one call");
            return Err(self.refuse(
                "score_windows",
                Status::resource_exhausted(format!(
                    "{} windows in one call; at most {} are allowed: split the call",
                    req.windows.len(),
                    limits.max_windows
                )),
            ));
        }
        let Ok(_slot) = self.score_calls.clone().try_acquire_owned() else {
            tracing::warn!(%peer, concurrency = limits.concurrency, "score refused: too many calls at once");
            return Err(self.refuse(
                "score_concurrency",
                Status::resource_exhausted(format!(
                    "{} score calls are running (the limit); retry later",
                    limits.concurrency
                )),
            ));
        };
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
        let mut gate = StreamGate::new(loaded.model.clone(), hop, self.config.gate.resolve(m));
        let mut steps = Vec::with_capacity(req.windows.len());
        for (i, w) in req.windows.iter().enumerate() {
            // Window i ends at sample (window - 1) + i * hop.
            let seq = (m.window - 1 + i * hop) as u64;
            gate.push_window(seq, &w.data, &mut steps);
        }
        drop(req);
        let started = Instant::now();
        // The first call starts the model's score thread (an ONNX Runtime session: blocking
        // work, kept off the async workers that serve the streams).
        let l = loaded.clone();
        let batcher = tokio::task::spawn_blocking(move || l.score_batcher().clone())
            .await
            .map_err(|e| Status::internal(format!("cannot start the score thread: {e}")))?;
        let batcher = &batcher;
        let mut resp = pb::ScoreResponse {
            model: m.name.clone(),
            version: m.version,
            scores: Vec::with_capacity(steps.len()),
            decisions: Vec::with_capacity(steps.len()),
        };
        // At most `in_flight` windows of this call queued at once, resolved in order.
        let mut queued = InOrder::default();
        let mut steps = steps.into_iter();
        loop {
            while queued.len() < limits.in_flight.max(1) {
                let Some(step) = steps.next() else { break };
                queued.push(
                    submit_step(batcher, None, step, Instant::now() + limits.window_deadline),
                    (),
                );
            }
            let Some((outcome, ())) = queued.next_outcome().await else {
                break;
            };
            let d = gate.resolve(outcome);
            resp.scores.push(d.score.unwrap_or(f64::NAN));
            resp.decisions.push(ctx.decision(d, started.elapsed()));
        }
        Ok(Response::new(resp))
    }
}

/// Submits one step of a gate to its model (a scoring job or an incremental advance, its input
/// moved into the job): what will come of it; a problem step is its own outcome.
fn submit_step(
    batcher: &exogate_core::batcher::Batcher,
    tcn_state: Option<&exogate_core::batcher::SharedState>,
    step: Step,
    deadline: Instant,
) -> Reply {
    match step {
        Step::Score { seq, input } => Reply::Waiting {
            seq,
            rx: batcher.submit(input, deadline),
        },
        Step::Advance {
            seq,
            reset,
            samples,
        } => match tcn_state {
            Some(state) => Reply::Waiting {
                seq,
                rx: batcher.submit_advance(state.clone(), reset, samples, deadline),
            },
            None => Reply::Ready(Outcome::Scored {
                seq,
                score: Err(ScoreFailure::Model(
                    "no incremental state for this stream".into(),
                )),
            }),
        },
        problem @ Step::Problem { .. } => Reply::Ready(problem.outcome(None)),
    }
}

/// The stream's primary: the model version that gates, with its gate and labels.
struct Primary {
    loaded: Arc<LoadedModel>,
    gate: StreamGate,
    tcn_state: Option<exogate_core::batcher::SharedState>,
    name: String,
    version: String,
    latency: prometheus::Histogram,
    deadline: Duration,
    /// `exogate_decisions_total` children by (disengage?, reason), looked up once each: a label
    /// lookup per decision is measurable at tens of thousands of decisions per second.
    counters: [[Option<prometheus::IntCounter>; 11]; 2],
}

impl Primary {
    fn count(&mut self, metrics: &Metrics, assist: bool, reason: Reason) {
        let slot = &mut self.counters[usize::from(!assist)][reason_to_pb(reason) as usize % 11];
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

    /// Binds a new stream to `loaded` with a fresh gate.
    fn new(svc: &GateService, loaded: Arc<LoadedModel>, hop: usize) -> Self {
        let cfg = svc.config.gate.resolve(&loaded.model.manifest);
        let gate = if svc.config.incremental {
            StreamGate::with_incremental(loaded.model.clone(), hop, cfg)
        } else {
            StreamGate::new(loaded.model.clone(), hop, cfg)
        };
        Self::with_gate(svc, loaded, hop, gate)
    }

    /// Moves a stream's gate over to `loaded` (see [`StreamGate::rebind`]): the buffered
    /// samples stay, the verdict starts over. Fails when `loaded` takes other input.
    fn moved(
        svc: &GateService,
        loaded: Arc<LoadedModel>,
        hop: usize,
        mut gate: StreamGate,
    ) -> Result<Self, String> {
        gate.rebind(loaded.model.clone(), svc.config.incremental)
            .map_err(|e| e.to_string())?;
        Ok(Self::with_gate(svc, loaded, hop, gate))
    }

    fn with_gate(
        svc: &GateService,
        loaded: Arc<LoadedModel>,
        hop: usize,
        gate: StreamGate,
    ) -> Self {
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
        token: Option<&[u8]>,
    ) -> Result<OpenPlan, Status> {
        let first = inbound
            .message()
            .await?
            .ok_or_else(|| Status::invalid_argument("the stream ended before its open message"))?;
        let Some(pb::stream_request::Msg::Open(open)) = first.msg else {
            return Err(self.refuse(
                "open",
                Status::invalid_argument("the first message of a stream must be open"),
            ));
        };
        if let Err(status) = check_device_id(&open.device_id) {
            return Err(self.refuse("device_id", status));
        }
        if let Err(status) = check_open_fields(&open) {
            return Err(self.refuse("open", status));
        }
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
        if let Some(tokens) = &self.device_tokens {
            match tokens.check(&open.device_id, token) {
                Ok(()) => {}
                Err(TokenDenied::Missing) => {
                    return Err(self.refuse(
                        "device_token",
                        Status::unauthenticated(format!(
                            "this server needs a device token: send metadata {}",
                            device_tokens::METADATA_KEY
                        )),
                    ));
                }
                Err(TokenDenied::Wrong) => {
                    tracing::warn!(device = %open.device_id, "stream refused: wrong device token");
                    return Err(self.refuse(
                        "device_token",
                        Status::permission_denied(format!(
                            "the device token is not the one of device {:?}",
                            open.device_id
                        )),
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
            // The shadow's thread starts on first use (an ONNX Runtime session): blocking
            // work, done here off the async workers and before the stream's first frame.
            let l = loaded.clone();
            let _ = tokio::task::spawn_blocking(move || {
                l.shadow_batcher();
            })
            .await;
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
            gate: StreamGate::new(
                plan.loaded.model.clone(),
                plan.hop,
                self.config.gate.resolve(m),
            ),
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

    /// The stream's response: its task's loop, driven by the response body ([`crate::drive`]),
    /// holding its slot among the open streams until it ends. A panic inside is caught there:
    /// the device gets a final disengaging decision and INTERNAL.
    fn drive(
        &self,
        plan: OpenPlan,
        inbound: Streaming<pb::StreamRequest>,
        peer: String,
        permit: OwnedSemaphorePermit,
    ) -> DecisionStream {
        let ctx = plan.ctx.clone();
        let progress = Arc::new(Progress::default());
        progress.version.store(ctx.version, Ordering::Relaxed);
        self.metrics.active_streams.inc();
        tracing::info!(
            device = %ctx.device_id, %peer, group = %ctx.group, model = %ctx.model,
            version = ctx.version, hop = plan.hop, shadows = plan.shadows.len(),
            "stream opened"
        );
        // One live stream per device id: a newer one (a device that reconnects before its old
        // connection was reaped, or another client under its id) ends the older one, so that
        // two streams never mix under one id (its arm, telemetry key and dashboard line).
        let id = self.next_stream.fetch_add(1, Ordering::Relaxed);
        let superseded = CancellationToken::new();
        if let Some((_, older)) =
            lock(&self.live).insert(ctx.device_id.clone(), (id, superseded.clone()))
        {
            older.cancel();
        }
        let end = StreamEnd {
            svc: self.clone(),
            ctx: ctx.clone(),
            id,
            progress: progress.clone(),
            _permit: permit,
        };
        let outbox = Outbox::new(OUTBOX);
        let svc = self.clone();
        let (out, run_progress, run_peer) = (outbox.clone(), progress.clone(), peer.clone());
        let run = async move {
            let mut task = StreamTask::new(&svc, plan, out, run_progress, run_peer);
            task.superseded = superseded;
            task.run(inbound).await;
        };
        let svc = self.clone();
        let on_panic = move |what: &str| {
            let version = progress.version.load(Ordering::Relaxed);
            tracing::error!(device = %ctx.device_id, %peer, panic = %what, "stream task panicked; stream ended with INTERNAL");
            svc.metrics
                .stream_errors
                .with_label_values(&["Internal"])
                .inc();
            let ctx = StreamCtx { version, ..ctx };
            let last = ctx.last_word(
                progress.last_seq.load(Ordering::Relaxed),
                Reason::ModelError,
                "internal server error: the stream ends".into(),
            );
            svc.telemetry.decision(&last);
            vec![
                Ok(last),
                Err(Status::internal(
                    "internal server error in this stream (logged); the gate disengaged",
                )),
            ]
        };
        Box::pin(Driven::new(outbox, run, on_panic, end))
    }
}

/// Decisions a stream's run may put out before the response body takes them (one poll's worth:
/// the body takes them all before the run goes on).
const OUTBOX: usize = 64;

/// A stream's end, whichever way it ends (done, panicked, or dropped with its response when the
/// client goes): its live entry, telemetry, gauge and slot among the open streams.
struct StreamEnd {
    svc: GateService,
    ctx: StreamCtx,
    id: u64,
    progress: Arc<Progress>,
    _permit: OwnedSemaphorePermit,
}

impl Drop for StreamEnd {
    fn drop(&mut self) {
        let device = &self.ctx.device_id;
        {
            let mut live = lock(&self.svc.live);
            if live.get(device).is_some_and(|(i, _)| *i == self.id) {
                live.remove(device);
            }
        }
        let version = self.progress.version.load(Ordering::Relaxed);
        self.svc
            .telemetry
            .stream_closed(device, &self.ctx.model, version);
        self.svc.metrics.active_streams.dec();
        tracing::info!(device = %device, "stream closed");
    }
}

/// Why a stream task stopped.
enum Ended {
    /// The client half-closed and every decision went out, or the client is gone.
    Done,
    /// The stream ends with this status after a final decision.
    Status(Box<pb::Decision>, Status),
}

/// One open stream: its gates, what is in flight, and the handlers of everything that can
/// happen to it. `run` is the only loop; each event has one handler.
struct StreamTask<'s> {
    svc: &'s GateService,
    ctx: StreamCtx,
    p: Primary,
    follow: Option<String>,
    hop: usize,
    lanes: Vec<ShadowLane>,
    intake: Intake,
    opened: Instant,
    /// The primary's steps in flight, with when their message came.
    pending: InOrder<Instant>,
    /// The shadows' steps in flight, with their lane and when their message came.
    shadow_pending: InOrder<(usize, Instant)>,
    ready_shadows: Vec<pb::ShadowResult>,
    verdicts: Verdicts,
    steps: Vec<Step>,
    shadow_steps: Vec<Step>,
    was_assisting: bool,
    seen_generation: u64,
    swap_to: Option<Arc<LoadedModel>>,
    /// The last version the stream refused to move to (so the event is sent once per version).
    stayed_for: Option<(String, u32)>,
    out: Outbox<Result<pb::Decision, Status>>,
    progress: Arc<Progress>,
    peer: String,
    overload_logged: Option<Instant>,
    /// Cancelled when a newer stream opens under the same device id.
    superseded: CancellationToken,
    rate_refusals: prometheus::IntCounter,
    late: prometheus::IntCounter,
}

impl<'s> StreamTask<'s> {
    fn new(
        svc: &'s GateService,
        plan: OpenPlan,
        out: Outbox<Result<pb::Decision, Status>>,
        progress: Arc<Progress>,
        peer: String,
    ) -> Self {
        let OpenPlan {
            ctx,
            primary,
            follow,
            hop,
            shadows,
        } = plan;
        let m = &primary.model.manifest;
        let intake = Intake::new(
            m.channels.len(),
            m.sample_rate_hz,
            m.window,
            hop,
            svc.config.intake,
            0.0,
        );
        let primary_key = format!("{}@{}", ctx.model, ctx.version);
        let lanes = shadows
            .into_iter()
            .map(|s| svc.shadow_lane(&primary_key, s))
            .collect();
        let p = Primary::new(svc, primary, hop);
        Self {
            svc,
            ctx,
            p,
            follow,
            hop,
            lanes,
            intake,
            opened: Instant::now(),
            pending: InOrder::default(),
            shadow_pending: InOrder::default(),
            ready_shadows: Vec::new(),
            verdicts: Verdicts::default(),
            steps: Vec::new(),
            shadow_steps: Vec::new(),
            was_assisting: false,
            seen_generation: svc.registry.generation(),
            swap_to: None,
            stayed_for: None,
            out,
            progress,
            peer,
            overload_logged: None,
            superseded: CancellationToken::new(),
            rate_refusals: svc.metrics.overload.with_label_values(&["rate"]),
            late: svc.metrics.overload.with_label_values(&["late"]),
        }
    }

    async fn run(mut self, mut inbound: Streaming<pb::StreamRequest>) {
        self.svc
            .telemetry
            .stream_opened(&self.ctx.device_id, &self.ctx.model, self.ctx.version);
        let ended = self.serve(&mut inbound).await;
        if let Ended::Status(last, status) = ended {
            self.svc.telemetry.decision(&last);
            self.out.send(Ok(*last)).await;
            self.out.send(Err(status)).await;
        }
    }

    async fn serve(&mut self, inbound: &mut Streaming<pb::StreamRequest>) -> Ended {
        let mut inbound_open = true;
        // Every wait lives across the loop: one made per message registers with, and leaves, a
        // waiter list that every stream shares (the registry's watch channel), and a poll of the
        // server's shutdown token locks its mutex, one for every stream: each stream waits on a
        // child token of its own.
        let changes = futures::stream::unfold(self.svc.registry.changes(), |mut rx| async move {
            rx.changed().await.ok()?;
            Some(((), rx))
        });
        let shutdown = self.svc.shutdown.child_token().cancelled_owned();
        let superseded = self.superseded.clone().cancelled_owned();
        tokio::pin!(changes, shutdown, superseded);
        loop {
            if let Some(end) = self.on_registry_change() {
                return end;
            }
            let reading = inbound_open
                && self.swap_to.is_none()
                && self.pending.len() < self.svc.config.max_in_flight;
            tokio::select! {
                biased;
                () = &mut shutdown => {
                    let mut d = self.ctx.decision(self.p.gate.draining(self.intake.last_seq()), Duration::ZERO);
                    d.shadows = std::mem::take(&mut self.ready_shadows);
                    self.svc.telemetry.decision(&d);
                    self.out.send(Ok(d)).await;
                    return Ended::Done;
                }
                () = &mut superseded => {
                    let detail = format!(
                        "superseded: a newer stream opened under device id {:?}; this one ends",
                        self.ctx.device_id
                    );
                    tracing::warn!(device = %self.ctx.device_id, peer = %self.peer, "stream superseded by a newer one under the same device id");
                    let last = self.ctx.last_word(self.intake.last_seq(), Reason::Draining, detail.clone());
                    return Ended::Status(Box::new(last), Status::aborted(detail));
                }
                Some((outcome, received)) = self.pending.next_outcome(), if !self.pending.is_empty() => {
                    self.on_result(outcome, received).await;
                }
                Some((outcome, (lane, received))) = self.shadow_pending.next_outcome(), if !self.shadow_pending.is_empty() => {
                    self.on_shadow(lane, outcome, received);
                }
                // The registry changed: handled at the top of the loop.
                Some(()) = changes.next() => {}
                msg = futures::future::poll_fn(|cx| {
                    self.out.poll_input(|| futures::Stream::poll_next(Pin::new(&mut *inbound), cx))
                }), if reading => {
                    // From the wake that brought the message in, not from when this loop got to
                    // it: time it waited, held by a client that stopped reading or by a busy
                    // worker, counts against its deadline (`drive`: the first wake since the
                    // input last ran empty).
                    let received = self.out.arrival();
                    let msg = msg.transpose();
                    match msg {
                        Ok(Some(req)) => self.on_message(req, received),
                        Ok(None) => inbound_open = false,
                        Err(status) => {
                            // A transport or decoding failure (e.g. a message over the size
                            // limit): the stream cannot continue; tell the client why.
                            tracing::warn!(device = %self.ctx.device_id, peer = %self.peer, %status, "inbound stream failed");
                            self.svc.metrics.stream_errors.with_label_values(&[&format!("{:?}", status.code())]).inc();
                            self.out.send(Err(status)).await;
                            return Ended::Done;
                        }
                    }
                }
                else => return Ended::Done,
            }
            if !inbound_open && self.pending.is_empty() {
                return Ended::Done;
            }
        }
    }

    /// One message from the device: admitted by the intake, then pushed through the gates.
    fn on_message(&mut self, req: pb::StreamRequest, received: Instant) {
        self.steps.clear();
        let now_s = received.duration_since(self.opened).as_secs_f64();
        let msg = match &req.msg {
            Some(pb::stream_request::Msg::Frames(f)) => Message::Frames {
                seq: f.seq,
                samples: &f.samples,
            },
            Some(pb::stream_request::Msg::Window(w)) => Message::Window {
                seq: w.seq,
                data: &w.data,
            },
            Some(pb::stream_request::Msg::Open(_)) => Message::Open,
            None => Message::Empty,
        };
        #[cfg(test)]
        if let Message::Frames { seq, .. } = msg
            && self.svc.config.panic_at_seq == Some(seq)
        {
            panic!("injected panic in the stream task at seq {seq}");
        }
        match self.intake.admit(msg, now_s) {
            Admitted::Frames { seq, samples } => {
                self.p.gate.push_frames(seq, samples, &mut self.steps);
                for (i, l) in self.lanes.iter_mut().enumerate() {
                    self.shadow_steps.clear();
                    l.gate.push_frames(seq, samples, &mut self.shadow_steps);
                    for step in self.shadow_steps.drain(..) {
                        let reply =
                            submit_step(l.loaded.shadow_batcher(), None, step, received + l.budget);
                        self.shadow_pending.push(reply, (i, received));
                    }
                }
            }
            Admitted::Window { seq, data } => self.p.gate.push_window(seq, data, &mut self.steps),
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
                    self.note_overload(detail);
                }
                self.steps.push(problem);
            }
        }
        self.progress
            .last_seq
            .store(self.intake.last_seq(), Ordering::Relaxed);
        for step in self.steps.drain(..) {
            let reply = submit_step(
                &self.p.loaded.batcher,
                self.p.tcn_state.as_ref(),
                step,
                received + self.p.deadline,
            );
            self.pending.push(reply, received);
        }
        // A window still coming in reaches the model state as it arrives, after this frame's
        // steps: no advance of a whole window at its end (the batcher spreads such advances
        // too, but they cost the stream that carries them its deadline).
        if let Some(state) = &self.p.tcn_state
            && let Some((reset, samples)) = self.p.gate.take_feed()
            && let Err((reset, samples)) =
                self.p
                    .loaded
                    .batcher
                    .submit_feed(state.clone(), reset, samples)
        {
            self.p.gate.feed_refused(reset, samples);
        }
    }

    /// Counts a refusal for running ahead of real time, with a log line naming the client at
    /// most once a second per stream.
    fn note_overload(&mut self, detail: &str) {
        self.rate_refusals.inc();
        self.log_overload(detail);
    }

    /// A log line naming the client, at most once a second per stream.
    fn log_overload(&mut self, detail: &str) {
        let now = Instant::now();
        if self
            .overload_logged
            .is_none_or(|t| now.duration_since(t) >= Duration::from_secs(1))
        {
            self.overload_logged = Some(now);
            tracing::warn!(device = %self.ctx.device_id, peer = %self.peer, %detail, "stream refused samples");
        }
    }

    /// One primary result (in stream order): the decision goes out.
    async fn on_result(&mut self, mut outcome: Outcome, received: Instant) {
        if let Outcome::Scored {
            score: Err(ScoreFailure::Overload(detail)),
            ..
        } = &outcome
        {
            // The inference queue was full: counted by the batcher; logged here with the client.
            self.log_overload(detail);
        }
        let elapsed = received.elapsed();
        // Every decision is fresh or disengaging: a result past its deadline is not used.
        if let Outcome::Scored { score, .. } = &mut outcome
            && score.is_ok()
            && elapsed > self.p.deadline
        {
            self.late.inc();
            *score = Err(ScoreFailure::Late(format!(
                "result after {} us, past the {} us deadline",
                elapsed.as_micros(),
                self.p.deadline.as_micros()
            )));
        }
        let d = self.p.gate.resolve(outcome);
        if d.assist != self.was_assisting {
            let dir = if d.assist { "engage" } else { "disengage" };
            self.svc
                .metrics
                .gate_transitions
                .with_label_values(&[self.p.name.as_str(), &self.p.version, dir])
                .inc();
            self.was_assisting = d.assist;
        }
        self.p.count(&self.svc.metrics, d.assist, d.reason);
        let elapsed = received.elapsed();
        self.p.latency.observe(elapsed.as_secs_f64());
        self.verdicts.push(d.seq, d.assist);
        let mut d = self.ctx.decision(d, elapsed);
        // Shadow results for windows up to this one ride along.
        let (ride, wait): (Vec<_>, Vec<_>) =
            self.ready_shadows.drain(..).partition(|s| s.seq <= d.seq);
        self.ready_shadows = wait;
        d.shadows = ride
            .into_iter()
            .map(|mut s| {
                s.agrees_with_primary = self.verdicts.at(s.seq) == Some(s.would_assist);
                s
            })
            .collect();
        self.svc.telemetry.decision(&d);
        self.out.send(Ok(d)).await;
    }

    /// One shadow result: kept to ride on the next primary decision.
    fn on_shadow(&mut self, lane: usize, outcome: Outcome, received: Instant) {
        let l = &mut self.lanes[lane];
        let skipped = matches!(
            outcome,
            Outcome::Scored {
                score: Err(ScoreFailure::Deadline(_)),
                ..
            }
        );
        let d = l.gate.resolve(outcome);
        if skipped {
            l.skipped.inc();
            return;
        }
        let outcome = if d.assist { "assist" } else { "disengage" };
        self.svc
            .metrics
            .decisions
            .with_label_values(&[
                l.name.as_str(),
                &l.label_version,
                "shadow",
                outcome,
                d.reason.as_str(),
            ])
            .inc();
        self.ready_shadows.push(pb::ShadowResult {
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
        if self.ready_shadows.len() > 4 * Verdicts::KEEP {
            self.ready_shadows.remove(0);
        }
    }

    /// Follows the registry: moves to a new compatible default at a window boundary, stays
    /// (and says why) on an incompatible one, and ends the stream when its version is gone and
    /// it may not move.
    fn on_registry_change(&mut self) -> Option<Ended> {
        if let Some(end) = self.check_registry() {
            return Some(end);
        }
        // A window boundary with nothing in flight: move.
        if self.pending.is_empty()
            && let Some(next) = self.swap_to.take()
        {
            return self.move_to(next);
        }
        None
    }

    /// Reads a registry change, if there was one: what to move to, or the stream's end.
    fn check_registry(&mut self) -> Option<Ended> {
        let g = self.svc.registry.generation();
        if g == self.seen_generation {
            return None;
        }
        self.seen_generation = g;
        let snapshot = self.svc.registry.snapshot();
        let ours = snapshot
            .resolve(&self.ctx.model, self.ctx.version)
            .is_ok_and(|l| Arc::ptr_eq(&l, &self.p.loaded));
        let candidate = self
            .follow
            .as_ref()
            .and_then(|name| snapshot.resolve(name, 0).ok())
            .filter(|l| !Arc::ptr_eq(l, &self.p.loaded));
        let compatible = candidate.and_then(|l| match self.p.gate.same_input(&l.model) {
            Ok(()) => Some(l),
            Err(why) => {
                self.stay(&l, &why.to_string());
                None
            }
        });
        match compatible {
            Some(l) => self.swap_to = Some(l),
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
                self.event("stream_ended", json!({"reason": detail}));
                let last =
                    self.ctx
                        .last_word(self.intake.last_seq(), Reason::ModelError, detail.clone());
                return Some(Ended::Status(
                    Box::new(last),
                    Status::failed_precondition(detail),
                ));
            }
        }
        None
    }

    /// The stream stays on its version instead of moving to `l` (once per version).
    fn stay(&mut self, l: &LoadedModel, why: &str) {
        let key = (l.model.manifest.name.clone(), l.model.manifest.version);
        if self.stayed_for.as_ref() == Some(&key) {
            return;
        }
        tracing::warn!(device = %self.ctx.device_id, model = %self.ctx.model, version = self.ctx.version, to = key.1, %why, "stream stays on its version: the new default takes other input");
        self.event("stream_stays", json!({"to": key.1, "reason": why}));
        self.stayed_for = Some(key);
    }

    fn event(&self, kind: &str, extra: serde_json::Value) {
        let mut v = json!({
            "kind": kind,
            "device": self.ctx.device_id,
            "model": self.ctx.model,
            "version": self.ctx.version,
        });
        if let (Some(o), serde_json::Value::Object(e)) = (v.as_object_mut(), extra) {
            o.extend(e);
        }
        self.svc.telemetry.event(v);
    }

    /// Moves the primary to `next` (same input: checked), keeping the buffered samples.
    fn move_to(&mut self, next: Arc<LoadedModel>) -> Option<Ended> {
        let from = self.ctx.version;
        let placeholder = StreamGate::new(
            self.p.loaded.model.clone(),
            self.hop,
            self.svc.config.gate.resolve(&self.p.loaded.model.manifest),
        );
        let gate = std::mem::replace(&mut self.p.gate, placeholder);
        match Primary::moved(self.svc, next, self.hop, gate) {
            Ok(p) => {
                self.svc.telemetry.stream_closed(
                    &self.ctx.device_id,
                    &self.ctx.model,
                    self.ctx.version,
                );
                self.p = p;
                self.ctx.version = self.p.loaded.model.manifest.version;
                self.progress
                    .version
                    .store(self.ctx.version, Ordering::Relaxed);
                self.svc.telemetry.stream_opened(
                    &self.ctx.device_id,
                    &self.ctx.model,
                    self.ctx.version,
                );
                self.was_assisting = false;
                tracing::info!(device = %self.ctx.device_id, model = %self.ctx.model, from, to = self.ctx.version, "stream moved to the new default version (filter reset, samples kept)");
                self.event("stream_moved", json!({"from": from}));
                None
            }
            Err(why) => {
                let detail = format!("cannot move to the new default: {why}");
                let last =
                    self.ctx
                        .last_word(self.intake.last_seq(), Reason::ModelError, detail.clone());
                Some(Ended::Status(Box::new(last), Status::internal(detail)))
            }
        }
    }
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]

    use super::*;
    use crate::server::{RunningServer, ServerConfig};
    use tokio::sync::mpsc;
    use tokio_stream::wrappers::ReceiverStream;

    fn sample(t: u64) -> Vec<f32> {
        (0..16)
            .map(|ch| {
                let amp = if ch % 8 < 3 { 0.8 } else { 40.0 };
                amp * ((t as f32 / 175.0) * 11.0 + ch as f32).sin()
            })
            .collect()
    }

    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn a_panic_in_a_stream_task_sends_a_last_decision_and_internal() {
        exogate_ort::init_default(None).expect("ONNX Runtime (run models/setup-venv.sh)");
        let repo = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../models/repository");
        let mut cfg = ServerConfig::new(
            repo,
            "127.0.0.1:0".parse().unwrap(),
            "127.0.0.1:0".parse().unwrap(),
        );
        cfg.telemetry.zenoh = None;
        cfg.telemetry.zenoh_required = false;
        cfg.stream.panic_at_seq = Some(175);
        cfg.stream.deadline = Some(Duration::from_secs(30));
        let server = RunningServer::start(cfg).await.unwrap();
        let mut c = pb::gate_client::GateClient::connect(format!("http://{}", server.grpc_addr))
            .await
            .unwrap();
        let channels: Vec<String> = server
            .registry
            .snapshot()
            .resolve("ensemble-gait-phase", 0)
            .unwrap()
            .model
            .manifest
            .channel_names()
            .into_iter()
            .map(String::from)
            .collect();
        let open_req = |device: &str| pb::StreamRequest {
            msg: Some(pb::stream_request::Msg::Open(pb::Open {
                device_id: device.into(),
                model: "ensemble-gait-phase".into(),
                version: 0,
                channels: channels.clone(),
                sample_rate_hz: 175.0,
                hop: 25,
            })),
        };
        let frames = |seq: u64, n: u64| pb::StreamRequest {
            msg: Some(pb::stream_request::Msg::Frames(pb::Frames {
                seq,
                samples: (seq..seq + n).flat_map(sample).collect(),
            })),
        };
        let (tx, rx) = mpsc::channel(16);
        tx.send(open_req("p")).await.unwrap();
        let mut decisions = c
            .stream(ReceiverStream::new(rx))
            .await
            .unwrap()
            .into_inner();
        tx.send(frames(0, 175)).await.unwrap();
        let first = decisions.message().await.unwrap().unwrap();
        assert_eq!(first.seq, 174);
        tx.send(frames(175, 25)).await.unwrap();
        let last = decisions.message().await.unwrap().unwrap();
        assert!(!last.assist && last.torque_scale == 0.0, "{last:?}");
        assert_eq!(last.reason, pb::Reason::ModelError as i32);
        assert_eq!(last.seq, 174, "the last sample the stream took in");
        let end = decisions.message().await.unwrap_err();
        assert_eq!(end.code(), tonic::Code::Internal, "{end:?}");
        // The server serves on, and the stream's slot is free.
        let (tx2, rx2) = mpsc::channel(16);
        tx2.send(open_req("q")).await.unwrap();
        let mut d2 = c
            .stream(ReceiverStream::new(rx2))
            .await
            .unwrap()
            .into_inner();
        tx2.send(frames(0, 175)).await.unwrap();
        assert_eq!(d2.message().await.unwrap().unwrap().seq, 174);
        drop(tx2);
        while let Ok(Some(_)) = d2.message().await {}
        let t0 = Instant::now();
        while server.metrics.active_streams.get() != 0 && t0.elapsed() < Duration::from_secs(5) {
            tokio::time::sleep(Duration::from_millis(20)).await;
        }
        assert_eq!(server.metrics.active_streams.get(), 0);
        server.stop().await.unwrap();
    }

    #[test]
    fn device_ids_are_printable_bounded_and_trimmed() {
        assert!(check_device_id("exo-7 left").is_ok());
        assert!(check_device_id(&"x".repeat(MAX_DEVICE_ID_BYTES)).is_ok());
        for (bad, why) in [
            ("", "empty"),
            ("   ", "empty"),
            (
                &"x".repeat(MAX_DEVICE_ID_BYTES + 1) as &str,
                "bytes, at most",
            ),
            ("exo\n7", "non-printable"),
            ("exo\t7", "non-printable"),
            ("exo\u{7}", "non-printable"),
            (" exo", "leading or trailing"),
            ("exo ", "leading or trailing"),
        ] {
            let e = check_device_id(bad).expect_err(bad);
            assert_eq!(e.code(), tonic::Code::InvalidArgument, "{bad:?}");
            assert!(e.message().contains(why), "{bad:?}: {}", e.message());
        }
    }

    #[test]
    fn open_fields_need_a_finite_positive_rate() {
        let open = |rate: f64| pb::Open {
            device_id: "exo-1".into(),
            sample_rate_hz: rate,
            ..Default::default()
        };
        assert!(check_open_fields(&open(175.0)).is_ok());
        for rate in [0.0, -175.0, f64::NAN, f64::INFINITY] {
            let e = check_open_fields(&open(rate)).expect_err("refused");
            assert_eq!(e.code(), tonic::Code::InvalidArgument);
            assert!(e.message().contains("sample_rate_hz"), "{}", e.message());
        }
    }

    #[test]
    fn a_shadow_is_compared_with_the_primary_verdict_in_force_at_its_window() {
        let mut v = Verdicts::default();
        assert_eq!(v.at(5), None, "no primary decision yet");
        v.push(10, false);
        v.push(20, true);
        v.push(30, false);
        assert_eq!(v.at(9), None);
        assert_eq!(v.at(10), Some(false));
        assert_eq!(v.at(19), Some(false));
        assert_eq!(v.at(20), Some(true));
        assert_eq!(v.at(29), Some(true));
        assert_eq!(v.at(1_000), Some(false));
        // Bounded: the oldest verdicts go first.
        for s in 0..(Verdicts::KEEP as u64 + 10) {
            v.push(100 + s, s % 2 == 0);
        }
        assert_eq!(v.0.len(), Verdicts::KEEP);
        assert_eq!(v.at(50), None, "older than what is kept");
    }
}
