//! `exogate.v1.Gate` over tonic: one task per stream owns that stream's gate; windows from all
//! streams meet in the model's batcher.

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
}

impl Default for StreamConfig {
    fn default() -> Self {
        Self {
            gate: GateConfig::default(),
            deadline: None,
            max_in_flight: 256,
            max_frame_samples: 4096,
            incremental: true,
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

type DecisionStream = Pin<Box<dyn futures::Stream<Item = Result<pb::Decision, Status>> + Send>>;

#[tonic::async_trait]
impl pb::gate_server::Gate for GateService {
    type StreamStream = DecisionStream;

    async fn stream(
        &self,
        request: Request<Streaming<pb::StreamRequest>>,
    ) -> Result<Response<Self::StreamStream>, Status> {
        let mut inbound = request.into_inner();
        let result = self.open_stream(&mut inbound).await;
        let (ctx, loaded, hop) = match result {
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
            svc.metrics.active_streams.inc();
            svc.telemetry
                .stream_opened(&ctx.device_id, &ctx.model, ctx.version);
            tracing::info!(device = %ctx.device_id, model = %ctx.model, version = ctx.version, hop, "stream opened");
            svc.run_stream(ctx.clone(), loaded, hop, inbound, tx).await;
            svc.metrics.active_streams.dec();
            svc.telemetry
                .stream_closed(&ctx.device_id, &ctx.model, ctx.version);
            tracing::info!(device = %ctx.device_id, "stream closed");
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

impl GateService {
    async fn open_stream(
        &self,
        inbound: &mut Streaming<pb::StreamRequest>,
    ) -> Result<(StreamCtx, Arc<LoadedModel>, usize), Status> {
        let first = inbound
            .message()
            .await?
            .ok_or_else(|| Status::invalid_argument("the stream ended before its open message"))?;
        let Some(pb::stream_request::Msg::Open(open)) = first.msg else {
            return Err(Status::invalid_argument(
                "the first message of a stream must be open",
            ));
        };
        let loaded = self
            .registry
            .resolve(&open.model, open.version)
            .map_err(resolve_status)?;
        let hop = check_open(&open, &loaded, loaded.model.window())?;
        let ctx = StreamCtx {
            device_id: open.device_id.clone(),
            model: loaded.model.manifest.name.clone(),
            version: loaded.model.manifest.version,
        };
        Ok((ctx, loaded, hop))
    }

    async fn run_stream(
        &self,
        ctx: StreamCtx,
        loaded: Arc<LoadedModel>,
        hop: usize,
        mut inbound: Streaming<pb::StreamRequest>,
        tx: mpsc::Sender<Result<pb::Decision, Status>>,
    ) {
        let m = loaded.model.manifest.clone();
        let version = m.version.to_string();
        let latency = self
            .metrics
            .decision_latency
            .with_label_values(&[m.name.as_str(), &version]);
        let deadline = self
            .config
            .deadline
            .unwrap_or_else(|| Duration::from_secs_f64(hop as f64 / m.sample_rate_hz));
        let mut gate = if self.config.incremental {
            StreamGate::with_incremental(loaded.model.clone(), hop, self.config.gate)
        } else {
            StreamGate::new(loaded.model.clone(), hop, self.config.gate)
        };
        let tcn_state = if gate.is_incremental() {
            loaded.batcher.new_state()
        } else {
            None
        };
        let mut pending: FuturesOrdered<Pending> = FuturesOrdered::new();
        let mut steps = Vec::new();
        let mut last_seq = 0u64;
        let mut was_assisting = false;
        let mut inbound_open = true;
        let channels = m.channels.len();
        let max_values = self.config.max_frame_samples * channels;
        loop {
            tokio::select! {
                biased;
                () = self.shutdown.cancelled() => {
                    let d = ctx.decision(gate.draining(last_seq), Duration::ZERO);
                    self.telemetry.decision(&d);
                    let _ = tx.send(Ok(d)).await;
                    break;
                }
                Some((step, score, received)) = pending.next(), if !pending.is_empty() => {
                    let d = gate.resolve(step, score);
                    if d.assist != was_assisting {
                        let dir = if d.assist { "engage" } else { "disengage" };
                        self.metrics.gate_transitions.with_label_values(&[m.name.as_str(), &version, dir]).inc();
                        was_assisting = d.assist;
                    }
                    let outcome = if d.assist { "assist" } else { "disengage" };
                    self.metrics
                        .decisions
                        .with_label_values(&[m.name.as_str(), &version, "primary", outcome, d.reason.as_str()])
                        .inc();
                    let elapsed = received.elapsed();
                    latency.observe(elapsed.as_secs_f64());
                    let d = ctx.decision(d, elapsed);
                    self.telemetry.decision(&d);
                    if tx.send(Ok(d)).await.is_err() {
                        break; // the client is gone
                    }
                }
                msg = inbound.message(), if inbound_open && pending.len() < self.config.max_in_flight => {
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
                                        gate.push_frames(f.seq, &f.samples, &mut steps);
                                    }
                                }
                                Some(pb::stream_request::Msg::Window(w)) => gate.push_window(w.seq, &w.data, &mut steps),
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
                                let fut: Pending = match step {
                                    Step::Score { seq, input } => {
                                        let rx = loaded.batcher.submit(input, received + deadline);
                                        Box::pin(rx.map(move |r| {
                                            let r = r.unwrap_or_else(|_| Err(ScoreFailure::Model("inference thread stopped".into())));
                                            (Step::Score { seq, input: Vec::new() }, Some(r), received)
                                        }))
                                    }
                                    Step::Advance { seq, reset, samples } => match &tcn_state {
                                        Some(state) => {
                                            let rx = loaded.batcher.submit_advance(state.clone(), reset, samples, received + deadline);
                                            Box::pin(rx.map(move |r| {
                                                let r = r.unwrap_or_else(|_| Err(ScoreFailure::Model("inference thread stopped".into())));
                                                (Step::Advance { seq, reset, samples: Vec::new() }, Some(r), received)
                                            }))
                                        }
                                        None => Box::pin(futures::future::ready((
                                            Step::Advance { seq, reset, samples: Vec::new() },
                                            Some(Err(ScoreFailure::Model("no incremental state for this stream".into()))),
                                            received,
                                        ))),
                                    },
                                    problem => Box::pin(futures::future::ready((problem, None, received))),
                                };
                                pending.push_back(fut);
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
    }
}
