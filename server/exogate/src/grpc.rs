//! `exogate.v1.Gate` over tonic: the transport around a stream's [`Session`]. This module maps
//! the wire onto the session and back (proto types, statuses), checks who may open what (device
//! tokens, mTLS identities), holds the limits of the transport (open streams, the open timeout,
//! `Score` calls) and drives each stream's loop in hyper's task for the stream, through its
//! response body ([`crate::drive`]). Everything between a message and its decision (intake,
//! gates, steps in flight, deadlines, following the registry, shadows) is the session's: see
//! [`exogate_core::session`] for its life of a frame and its rules on model changes.
//!
//! A stream opens a model, or a routing group: then its device is given one primary arm (a sticky,
//! weighted split) and the group's shadows run beside it on the same frames, each with its own
//! gate. Shadow results ride along on the primary's decisions and never hold them up.
//!
//! # Faults
//! A panic in a stream's loop is caught: the device gets a final disengaging decision and
//! `INTERNAL`, and the server goes on.
//!
//! # One stream per device
//! Two streams never mix under one device id (its arm, telemetry key and dashboard line). A
//! newer stream under an id that already streams supersedes the older one (a final disengaging
//! decision, reason `draining`, then `ABORTED`) only when it may: with device tokens or mTLS
//! the id is the stream's proven identity, so the newer stream (the device itself, reconnecting)
//! takes over at once; without them ids are public (the dashboard feed, the bus), so the newer
//! stream takes over only once the older one has sent no sample for the supersede grace (a
//! device whose old connection died gets through within it); before that the newer one is
//! refused `ALREADY_EXISTS`, counted as `exogate_limit_refusals_total{limit="device_in_use"}`.

use std::pin::Pin;
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::Duration;

use exogate_core::controllers::Controllers;
use exogate_core::metrics::Metrics;
use exogate_core::registry::Registry;
use exogate_core::session::{self, OpenPlan, SessionConfig};
use exogate_gate::gate::GateOverrides;
use exogate_gate::intake::IntakeLimits;
use exogate_gate::sync::lock;
use exogate_proto::v1 as pb;
use tokio::sync::Semaphore;
use tokio_util::sync::CancellationToken;
use tonic::{Request, Response, Status, Streaming};

use crate::auth::AdminAuth;
use crate::device_tokens::{self, DeviceTokens, TokenDenied};
use crate::incoming::PeerCounts;
use crate::telemetry::Telemetry;
use crate::tls::PeerIdentity;
use crate::wire::{open_error_status, open_from_pb};

pub use exogate_core::session::MAX_DEVICE_ID_BYTES;

pub mod lenient;
pub mod limit;
mod score;
mod stream;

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
    /// Without device tokens or mTLS, how long a device id's stream must have sent no sample
    /// before a newer stream under the id may supersede it.
    pub supersede_grace: Duration,
    /// A stream that sends less than a tenth of its sample rate's worth for this long is ended
    /// (a disengaging last word, then DEADLINE_EXCEEDED), freeing its slot; `None`: never.
    pub idle_timeout: Option<Duration>,
    /// The most sample periods a default deadline (no `deadline`) may be, whatever the hop.
    pub deadline_ceiling_samples: usize,
    pub score: ScoreLimits,
    /// Test seam: the stream task panics on a frame starting at this sequence number.
    #[cfg(test)]
    pub panic_at_seq: Option<u64>,
}

impl StreamConfig {
    /// What each stream's session is given.
    pub fn session(&self) -> SessionConfig {
        SessionConfig {
            gate: self.gate,
            deadline: self.deadline,
            intake: self.intake,
            incremental: self.incremental,
            shadow_budget: self.shadow_budget,
            deadline_ceiling_samples: self.deadline_ceiling_samples,
            idle_timeout: self.idle_timeout,
        }
    }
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
            supersede_grace: SUPERSEDE_GRACE,
            idle_timeout: Some(session::IDLE_TIMEOUT),
            deadline_ceiling_samples: session::DEADLINE_CEILING_SAMPLES,
            score: ScoreLimits::default(),
            #[cfg(test)]
            panic_at_seq: None,
        }
    }
}

/// Default of [`StreamConfig::supersede_grace`]: shorter than a client's first retry after its
/// connection died, longer than any gap of a device that streams.
pub const SUPERSEDE_GRACE: Duration = Duration::from_secs(1);

/// How long a new stream waits for the stream that holds its device id to end, before it is
/// refused: a device that closes its stream and opens the next at once is not refused while the
/// old one's end is on its way.
pub const RELEASE_WAIT: Duration = Duration::from_millis(250);

/// A stream's `last_input_ms` once its device closed its side: silent for good.
pub(crate) const INPUT_CLOSED: u64 = u64::MAX;

/// A device id's live stream.
#[derive(Debug)]
struct LiveStream {
    id: u64,
    /// Cancelled when a newer stream supersedes it.
    superseded: CancellationToken,
    /// When it last sent samples (or opened), in milliseconds since the service's epoch;
    /// [`INPUT_CLOSED`] once its device closed its side.
    last_input_ms: Arc<AtomicU64>,
}

/// What an open stream holds until it ends: its place among all streams and its peer's.
#[derive(Debug)]
pub(crate) struct StreamSlot {
    _all: tokio::sync::OwnedSemaphorePermit,
    _peer: Option<crate::incoming::PeerSlot>,
}

/// A stream's hold on its device id ([`GateService::claim_device`]).
#[derive(Debug)]
pub(crate) struct DeviceClaim {
    pub id: u64,
    pub superseded: CancellationToken,
    pub last_input_ms: Arc<AtomicU64>,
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
    /// The live stream of each device id (see the module docs: one stream per device).
    live: Arc<std::sync::Mutex<std::collections::HashMap<String, LiveStream>>>,
    next_stream: Arc<AtomicU64>,
    /// The origin of the streams' `last_input_ms`.
    epoch: std::time::Instant,
    /// Open streams by peer address (their total is `streams`), and how many one address may
    /// have.
    peer_streams: PeerCounts,
    max_streams_per_peer: usize,
    /// The base controller: the phase model and the torque profiles.
    pub controllers: Arc<Controllers>,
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
            epoch: std::time::Instant::now(),
            peer_streams: PeerCounts::default(),
            max_streams_per_peer: usize::MAX,
            registry,
            metrics,
            config,
            shutdown,
            telemetry,
            require_device_identity,
            device_tokens,
            admin,
            controllers: Arc::new(Controllers::disabled()),
        }
    }

    /// Serves the base controller beside the gate.
    pub fn with_controllers(mut self, controllers: Arc<Controllers>) -> Self {
        self.controllers = controllers;
        self
    }

    /// At most `n` open streams from one peer address.
    pub fn with_peer_limit(mut self, n: usize) -> Self {
        self.max_streams_per_peer = n.max(1);
        self
    }

    /// A place among the streams of `peer` (none to hold when its address is unknown), or the
    /// refusal.
    fn peer_slot(
        &self,
        peer: Option<std::net::SocketAddr>,
    ) -> Result<Option<crate::incoming::PeerSlot>, Status> {
        let Some(ip) = peer.map(|a| a.ip()) else {
            return Ok(None);
        };
        let max = self.max_streams_per_peer;
        // The total is the `streams` semaphore's.
        if let Ok(slot) = self.peer_streams.admit(ip, usize::MAX, max) {
            return Ok(Some(slot));
        }
        crate::logs::refusal(
            "peer_streams",
            format_args!("stream refused: {ip} holds its maximum of {max} open streams"),
        );
        Err(self.refuse(
            "peer_streams",
            Status::resource_exhausted(format!(
                "this address holds its maximum of {max} open streams; close one or retry later"
            )),
        ))
    }

    /// Milliseconds since the service's epoch.
    pub(crate) fn now_ms(&self) -> u64 {
        u64::try_from(self.epoch.elapsed().as_millis()).unwrap_or(u64::MAX)
    }

    /// Takes `device_id` for a new stream (see the module docs: one stream per device): at once
    /// when no stream holds it, when the id is proven (device tokens, mTLS), or when its stream
    /// has been silent for the supersede grace (that stream is then superseded); otherwise the
    /// new stream is refused `ALREADY_EXISTS`. A device that closed its stream and opened the
    /// next one at once is not refused: the old stream's end is on its way, and the claim waits
    /// up to [`RELEASE_WAIT`] for it.
    pub(crate) async fn claim_device(
        &self,
        device_id: &str,
        peer: &str,
    ) -> Result<DeviceClaim, Status> {
        let waited = std::time::Instant::now();
        loop {
            let silent_ms = match self.try_claim(device_id) {
                Ok(claim) => return Ok(claim),
                Err(silent_ms) => silent_ms,
            };
            if waited.elapsed() < RELEASE_WAIT {
                tokio::time::sleep(Duration::from_millis(5)).await;
                continue;
            }
            let grace_ms = self.grace_ms();
            crate::logs::refusal(
                "device_in_use",
                format_args!(
                    "stream refused: device id {device_id:?} streams on another stream (peer {peer})"
                ),
            );
            return Err(self.refuse(
                "device_in_use",
                Status::already_exists(format!(
                    "device id {device_id:?} is streaming (its last sample {silent_ms} ms \
                     ago): a newer stream takes it over only once it has been silent for \
                     {grace_ms} ms (retry then), or at once with the device's token or \
                     client certificate"
                )),
            ));
        }
    }

    /// The supersede grace in milliseconds.
    fn grace_ms(&self) -> u64 {
        u64::try_from(self.config.supersede_grace.as_millis()).unwrap_or(u64::MAX)
    }

    /// The claim of [`GateService::claim_device`] as things stand, or how long the stream that
    /// holds the id has been silent (ms).
    fn try_claim(&self, device_id: &str) -> Result<DeviceClaim, u64> {
        let proven = self.require_device_identity || self.device_tokens.is_some();
        let now = self.now_ms();
        let mut live = lock(&self.live);
        if let Some(older) = live.get(device_id) {
            let silent_ms = match older.last_input_ms.load(Ordering::Relaxed) {
                INPUT_CLOSED => u64::MAX,
                last => now.saturating_sub(last),
            };
            if !proven && silent_ms < self.grace_ms() {
                return Err(silent_ms);
            }
            older.superseded.cancel();
        }
        let claim = DeviceClaim {
            id: self.next_stream.fetch_add(1, Ordering::Relaxed),
            superseded: CancellationToken::new(),
            last_input_ms: Arc::new(AtomicU64::new(now)),
        };
        live.insert(
            device_id.to_owned(),
            LiveStream {
                id: claim.id,
                superseded: claim.superseded.clone(),
                last_input_ms: claim.last_input_ms.clone(),
            },
        );
        Ok(claim)
    }

    /// A stream's end lets go of its device id, unless a newer stream holds it now.
    pub(crate) fn release_device(&self, device_id: &str, id: u64) {
        let mut live = lock(&self.live);
        if live.get(device_id).is_some_and(|l| l.id == id) {
            live.remove(device_id);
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

pub(crate) type DecisionStream =
    Pin<Box<dyn futures::Stream<Item = Result<pb::Decision, Status>> + Send>>;

/// A stream's requests as they come in: decoded, or framed bytes that are not a request
/// ([`lenient`]).
pub(crate) type Inbound =
    Pin<Box<dyn futures::Stream<Item = Result<lenient::Incoming, Status>> + Send>>;

#[tonic::async_trait]
impl pb::gate_server::Gate for GateService {
    type StreamStream = DecisionStream;

    /// The generated route (the server serves `Stream` through [`limit::GateRoutes`], whose
    /// codec also hands over undecodable messages; this one fails the stream on them).
    async fn stream(
        &self,
        request: Request<Streaming<pb::StreamRequest>>,
    ) -> Result<Response<Self::StreamStream>, Status> {
        use futures::StreamExt;
        let request =
            request.map(|s| Box::pin(s.map(|r| r.map(lenient::Incoming::Message))) as Inbound);
        self.open_and_drive(request).await
    }

    async fn score(
        &self,
        request: Request<pb::ScoreRequest>,
    ) -> Result<Response<pb::ScoreResponse>, Status> {
        self.score_call(request).await
    }
}

impl GateService {
    /// A new stream: its limits, its `Open`, its device id; then its loop.
    pub(crate) async fn open_and_drive(
        &self,
        request: Request<Inbound>,
    ) -> Result<Response<DecisionStream>, Status> {
        let peer = request
            .remote_addr()
            .map_or_else(|| "unknown".to_string(), |a| a.to_string());
        let Ok(permit) = self.streams.clone().try_acquire_owned() else {
            crate::logs::refusal(
                "streams",
                format_args!(
                    "stream refused: the server holds its maximum of {} open streams (peer {peer})",
                    self.config.max_streams
                ),
            );
            return Err(self.refuse(
                "streams",
                Status::resource_exhausted(format!(
                    "the server holds its maximum of {} open streams; retry later or another server",
                    self.config.max_streams
                )),
            ));
        };
        let slot = StreamSlot {
            _peer: self.peer_slot(request.remote_addr())?,
            _all: permit,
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
            crate::logs::refusal(
                "open_timeout",
                format_args!(
                    "stream refused: no open message within {:?} (peer {peer})",
                    self.config.open_timeout
                ),
            );
            Err(self.refuse(
                "open_timeout",
                Status::deadline_exceeded(format!(
                    "no open message within {:?} of the stream's start",
                    self.config.open_timeout
                )),
            ))
        });
        let claimed = match opened {
            Ok(plan) => self
                .claim_device(&plan.device_id, &peer)
                .await
                .map(|claim| (plan, claim)),
            Err(status) => Err(status),
        };
        let (plan, claim) = match claimed {
            Ok(x) => x,
            Err(status) => {
                self.metrics
                    .stream_errors
                    .with_label_values(&[&format!("{:?}", status.code())])
                    .inc();
                return Err(status);
            }
        };
        Ok(Response::new(self.drive(plan, claim, inbound, peer, slot)))
    }

    /// Reads the stream's `Open`, checks who may open it, and resolves it.
    async fn open_stream(
        &self,
        inbound: &mut Inbound,
        identity: Option<&PeerIdentity>,
        token: Option<&[u8]>,
    ) -> Result<OpenPlan, Status> {
        use futures::StreamExt;
        let first = match inbound.next().await.transpose()? {
            Some(lenient::Incoming::Message(m)) => m,
            Some(lenient::Incoming::Undecodable(why)) => {
                return Err(self.refuse(
                    "open",
                    Status::invalid_argument(format!(
                        "the first message of a stream must be open: {why}"
                    )),
                ));
            }
            None => {
                return Err(Status::invalid_argument(
                    "the stream ended before its open message",
                ));
            }
        };
        let Some(pb::stream_request::Msg::Open(open)) = first.msg else {
            return Err(self.refuse(
                "open",
                Status::invalid_argument("the first message of a stream must be open"),
            ));
        };
        let request = open_from_pb(&open);
        if let Err(e) = session::check_device_id(request.device_id) {
            return Err(self.refuse("device_id", open_error_status(&e)));
        }
        if let Err(e) = session::check_open_fields(&request) {
            return Err(self.refuse("open", open_error_status(&e)));
        }
        self.check_identity(&open.device_id, identity, token)?;
        let mut plan = session::plan_open(&self.registry.snapshot(), &request)
            .map_err(|e| open_error_status(&e))?;
        plan.control = self
            .controllers
            .plan(&request, plan.hop)
            .map_err(|e| self.refuse("profile", open_error_status(&e)))?;
        // Each shadow's thread starts on first use (an ONNX Runtime session): blocking work,
        // done here off the async workers and before the stream's first frame.
        for s in &plan.shadows {
            let l = s.loaded.clone();
            let _ = tokio::task::spawn_blocking(move || {
                l.shadow_batcher();
            })
            .await;
        }
        Ok(plan)
    }

    /// With mTLS identities or device tokens: the stream may open only its own device.
    fn check_identity(
        &self,
        device_id: &str,
        identity: Option<&PeerIdentity>,
        token: Option<&[u8]>,
    ) -> Result<(), Status> {
        if self.require_device_identity {
            match identity {
                Some(id) if id.matches(device_id) => {}
                Some(id) => {
                    return Err(Status::permission_denied(format!(
                        "device id {device_id:?} does not match the client certificate ({})",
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
        let Some(tokens) = &self.device_tokens else {
            return Ok(());
        };
        match tokens.check(device_id, token) {
            Ok(()) => Ok(()),
            Err(TokenDenied::Missing) => Err(self.refuse(
                "device_token",
                Status::unauthenticated(format!(
                    "this server needs a device token: send metadata {}",
                    device_tokens::METADATA_KEY
                )),
            )),
            Err(TokenDenied::Wrong) => {
                crate::logs::refusal(
                    "device_token",
                    format_args!("stream refused: wrong device token for device {device_id:?}"),
                );
                Err(self.refuse(
                    "device_token",
                    Status::permission_denied(format!(
                        "the device token is not the one of device {device_id:?}"
                    )),
                ))
            }
        }
    }
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]

    use super::*;
    use crate::server::{RunningServer, ServerConfig};
    use std::time::Instant;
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
                profile: String::new(),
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
}
