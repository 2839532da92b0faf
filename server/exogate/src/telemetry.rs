//! Telemetry: every decision the gate sends, per-model statistics once a second and server
//! events, published on Zenoh and fed to the built-in dashboard (`crate::dashboard`) and to
//! `exogate_ood_ratio`, without ever slowing the gate down.
//!
//! The gate path only calls [`Telemetry::decision`], a `try_send` of a copy of the decision into a
//! bounded queue; when the queue is full the decision is dropped from telemetry (never from the
//! stream) and `exogate_telemetry_dropped_total` counts it. A worker task drains the queue,
//! keeps the statistics and the dashboard's board, answers the status queryable, and hands what
//! goes on Zenoh to a publishing task through a second bounded queue (drops counted the same
//! way). The publishing task puts with `CongestionControl::Block`, so Zenoh never drops silently:
//! every decision is either published or counted in `exogate_telemetry_dropped_total`.
//!
//! Zenoh key expressions (`<server_id>` and `<device_id>` with `/ * $ ? #` and whitespace
//! replaced by `_`):
//! - `exogate/<server_id>/decision/<device_id>`: one sample per decision (JSON by default, or the
//!   `exogate.v1.Decision` protobuf);
//! - `exogate/<server_id>/stats`: once a second, one JSON sample per loaded model;
//! - `exogate/<server_id>/event`: stream open/close, model load/unload/refusal, server start/stop;
//! - `exogate/<server_id>/status` (queryable): the server's state as JSON.

use std::collections::{BTreeMap, HashMap, VecDeque};
use std::net::SocketAddr;
use std::str::FromStr;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use exogate_gate::Reason;
use exogate_gate::stats::quantile;
use exogate_gate::sync::lock;
use exogate_proto::v1 as pb;
use serde::Serialize;
use serde_json::{Value, json};
use tokio::sync::{broadcast, mpsc};
use tokio_util::sync::CancellationToken;
use zenoh::bytes::Encoding;

use exogate_core::events::{EventSink, LifecycleEvent};
use exogate_core::metrics::{Metrics, OOD_WINDOW};
use exogate_core::registry::Registry;

/// The default Zenoh configuration (peer mode, scouting off, listening on 127.0.0.1:7447), used
/// when no `--zenoh-config` is given. The same text as `deploy/zenoh/exogate.json5`.
pub const DEFAULT_ZENOH_CONFIG: &str = include_str!("../../../deploy/zenoh/exogate.json5");

/// Points of score trace kept per device for the dashboard.
pub const TRACE_POINTS: usize = 400;
/// Most trace points of one device in one dashboard push.
const PUSH_POINTS: usize = 200;
/// Window of the latency quantiles and the decision rate in the stats.
const RATE_WINDOW_S: usize = 10;
/// Latency samples kept per model per second (for the quantiles).
const LATENCY_SAMPLES_PER_S: usize = 4096;
/// Events kept for the dashboard's snapshot.
const RECENT_EVENTS: usize = 50;
/// How long a device whose streams all closed stays on the dashboard.
const CLOSED_LINGER: Duration = Duration::from_secs(30);

/// How decisions are encoded on `exogate/<server_id>/decision/<device_id>`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum DecisionEncoding {
    #[default]
    Json,
    /// The `exogate.v1.Decision` message, as on the gRPC stream.
    Protobuf,
}

impl FromStr for DecisionEncoding {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "json" => Ok(Self::Json),
            "protobuf" | "proto" => Ok(Self::Protobuf),
            other => Err(format!(
                "unknown decision encoding {other:?} (json or protobuf)"
            )),
        }
    }
}

#[derive(Debug, Clone)]
pub struct TelemetryConfig {
    /// The Zenoh session's configuration; `None` publishes nothing on Zenoh (the dashboard and
    /// `exogate_ood_ratio` still work).
    pub zenoh: Option<zenoh::Config>,
    /// Whether the server must not start when the session cannot open (an explicit
    /// `--zenoh-config`); otherwise it serves without Zenoh and logs an error.
    pub zenoh_required: bool,
    /// This server's name in the key expressions.
    pub server_id: String,
    /// Capacity of the telemetry queue (events).
    pub queue: usize,
    pub encoding: DecisionEncoding,
    /// Period of the stats samples and of `exogate_ood_ratio` updates.
    pub stats_period: Duration,
    /// Period of the dashboard pushes.
    pub push_period: Duration,
}

impl Default for TelemetryConfig {
    fn default() -> Self {
        Self {
            zenoh: None,
            zenoh_required: true,
            server_id: "exogate".into(),
            queue: 8192,
            encoding: DecisionEncoding::Json,
            stats_period: Duration::from_secs(1),
            push_period: Duration::from_millis(250),
        }
    }
}

/// Parses a Zenoh JSON5 configuration and turns multicast scouting off unless `allow_multicast`:
/// exogate never sends multicast unless told to.
pub fn zenoh_config(json5: &str, allow_multicast: bool) -> anyhow::Result<zenoh::Config> {
    let mut cfg = zenoh::Config::from_json5(json5)
        .map_err(|e| anyhow::anyhow!("invalid Zenoh configuration: {e}"))?;
    if !allow_multicast {
        cfg.insert_json5("scouting/multicast/enabled", "false")
            .map_err(|e| anyhow::anyhow!("{e}"))?;
    }
    Ok(cfg)
}

/// Replaces the characters a key-expression chunk cannot hold.
pub fn key_chunk(s: &str) -> String {
    let out: String = s
        .chars()
        .map(|c| match c {
            '/' | '*' | '$' | '?' | '#' => '_',
            c if c.is_whitespace() => '_',
            c => c,
        })
        .collect();
    if out.is_empty() { "_".into() } else { out }
}

/// The key expressions of one server.
#[derive(Debug, Clone)]
pub struct Keys {
    pub prefix: String,
}

impl Keys {
    pub fn new(server_id: &str) -> Self {
        Self {
            prefix: format!("exogate/{}", key_chunk(server_id)),
        }
    }
    pub fn decision(&self, device: &str) -> String {
        format!("{}/decision/{}", self.prefix, key_chunk(device))
    }
    pub fn stats(&self) -> String {
        format!("{}/stats", self.prefix)
    }
    pub fn event(&self) -> String {
        format!("{}/event", self.prefix)
    }
    pub fn status(&self) -> String {
        format!("{}/status", self.prefix)
    }
}

/// The snake-case name of a wire reason (the `reason` label of `exogate_decisions_total`): the
/// gate's [`Reason::as_str`] of the reason it is the wire form of, `unspecified` for none.
pub fn reason_name(r: i32) -> &'static str {
    Reason::ALL
        .into_iter()
        .find(|&g| crate::wire::reason_to_pb(g) as i32 == r)
        .map_or("unspecified", Reason::as_str)
}

/// A decision as JSON (the Zenoh payload and the dashboard's `last`).
pub fn decision_json(d: &pb::Decision) -> Value {
    json!({
        "device": d.device_id,
        "model": d.model,
        "version": d.version,
        "seq": d.seq,
        "score": d.score.filter(|x| x.is_finite()),
        "filtered_score": d.filtered_score.filter(|x| x.is_finite()),
        "threshold": d.threshold,
        "p_ood": d.p_ood.filter(|x| x.is_finite()),
        "assist": d.assist,
        "torque_scale": d.torque_scale,
        "reason": reason_name(d.reason),
        "latency_us": d.server_latency_us,
        "detail": d.detail,
        "group": d.group,
        "shadows": d.shadows.iter().map(|s| json!({
            "model": s.model,
            "version": s.version,
            "seq": s.seq,
            "score": s.score.filter(|x| x.is_finite()),
            "filtered_score": s.filtered_score.filter(|x| x.is_finite()),
            "threshold": s.threshold,
            "p_ood": s.p_ood.filter(|x| x.is_finite()),
            "would_assist": s.would_assist,
            "reason": reason_name(s.reason),
            "latency_us": s.latency_us,
            "agrees_with_primary": s.agrees_with_primary,
        })).collect::<Vec<_>>(),
    })
}

fn unix_ms() -> u64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map(|d| d.as_millis() as u64)
        .unwrap_or(0)
}

enum Event {
    Decision(pb::Decision),
    StreamOpened {
        device: String,
        model: String,
        version: u32,
    },
    StreamClosed {
        device: String,
        model: String,
        version: u32,
    },
    /// A model lifecycle event (load, unload, refusal, default, routing) as JSON.
    Lifecycle(Value),
}

/// The gate side of telemetry: cheap to clone, never blocks.
#[derive(Debug, Clone)]
pub struct Telemetry {
    tx: mpsc::Sender<Event>,
    dropped: prometheus::IntCounter,
    streams: Arc<Mutex<BTreeMap<(String, u32), i64>>>,
}

impl std::fmt::Debug for Event {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Event::Decision(d) => write!(f, "Decision({}, {})", d.device_id, d.seq),
            Event::StreamOpened { device, .. } => write!(f, "StreamOpened({device})"),
            Event::StreamClosed { device, .. } => write!(f, "StreamClosed({device})"),
            Event::Lifecycle(v) => write!(f, "Lifecycle({})", v["kind"]),
        }
    }
}

/// A handle that does not keep the telemetry worker alive (the registry holds one: the worker
/// ends once the gRPC server and its streams are done, whatever outlives them).
#[derive(Debug, Clone)]
pub struct WeakTelemetry {
    tx: mpsc::WeakSender<Event>,
    dropped: prometheus::IntCounter,
}

impl WeakTelemetry {
    /// A model lifecycle event, if the worker still runs.
    pub fn event(&self, v: Value) {
        if let Some(tx) = self.tx.upgrade()
            && tx.try_send(Event::Lifecycle(v)).is_err()
        {
            self.dropped.inc();
        }
    }
}

/// The registry's lifecycle events go to the bus and the dashboard as their JSON.
impl EventSink for WeakTelemetry {
    fn lifecycle(&self, event: LifecycleEvent) {
        match serde_json::to_value(&event) {
            Ok(v) => self.event(v),
            Err(e) => tracing::error!(?event, error = %e, "lifecycle event not serialisable"),
        }
    }
}

impl Telemetry {
    pub fn downgrade(&self) -> WeakTelemetry {
        WeakTelemetry {
            tx: self.tx.downgrade(),
            dropped: self.dropped.clone(),
        }
    }

    fn push(&self, ev: Event) {
        if self.tx.try_send(ev).is_err() {
            self.dropped.inc();
        }
    }

    /// A stream or lifecycle event (JSON on `exogate/<server-id>/event`).
    pub fn event(&self, v: Value) {
        self.push(Event::Lifecycle(v));
    }

    /// A decision was sent (or is about to be) on a gate stream.
    pub fn decision(&self, d: &pb::Decision) {
        self.push(Event::Decision(d.clone()));
    }

    pub fn stream_opened(&self, device: &str, model: &str, version: u32) {
        *lock(&self.streams)
            .entry((model.to_string(), version))
            .or_default() += 1;
        self.push(Event::StreamOpened {
            device: device.into(),
            model: model.into(),
            version,
        });
    }

    pub fn stream_closed(&self, device: &str, model: &str, version: u32) {
        if let Some(n) = lock(&self.streams).get_mut(&(model.to_string(), version)) {
            *n -= 1;
        }
        self.push(Event::StreamClosed {
            device: device.into(),
            model: model.into(),
            version,
        });
    }
}

/// One point of a device's score trace.
#[derive(Debug, Clone, Copy, Serialize)]
pub struct TracePoint {
    pub seq: u64,
    pub score: Option<f64>,
    pub filtered: Option<f64>,
    pub threshold: f64,
    pub assist: bool,
    pub torque: f64,
}

#[derive(Debug)]
struct DeviceState {
    model: String,
    version: u32,
    open: i64,
    closed_at: Option<Instant>,
    decisions: u64,
    /// The latest decision (JSON is made only when the dashboard is sent it).
    last: Option<pb::Decision>,
    trace: VecDeque<TracePoint>,
    fresh: Vec<TracePoint>,
    dirty: bool,
}

impl DeviceState {
    fn new(model: &str, version: u32) -> Self {
        Self {
            model: model.into(),
            version,
            open: 0,
            closed_at: None,
            decisions: 0,
            last: None,
            trace: VecDeque::with_capacity(TRACE_POINTS),
            fresh: Vec::new(),
            dirty: true,
        }
    }

    fn json(&self, device: &str, points: &[TracePoint], full: bool) -> Value {
        json!({
            "device": device,
            "model": self.model,
            "version": self.version,
            "streaming": self.open > 0,
            "decisions": self.decisions,
            "last": self.last.as_ref().map(decision_json),
            "trace": points,
            "full": full,
        })
    }
}

#[derive(Debug, Default, Clone)]
struct Bucket {
    decisions: u64,
    judged: u64,
    ood: u64,
    latencies_us: Vec<u64>,
}

#[derive(Debug)]
struct ModelState {
    architecture: String,
    /// Completed one-second buckets, newest last (at most `OOD_WINDOW` of them).
    buckets: VecDeque<Bucket>,
    current: Bucket,
    by_reason: BTreeMap<&'static str, u64>,
    assist: u64,
    disengage: u64,
    last_stats: Value,
}

impl ModelState {
    fn new(architecture: String) -> Self {
        Self {
            architecture,
            buckets: VecDeque::new(),
            current: Bucket::default(),
            by_reason: BTreeMap::new(),
            assist: 0,
            disengage: 0,
            last_stats: Value::Null,
        }
    }
}

/// Sorted latencies in milliseconds from microsecond samples, for [`quantile`] (the gate
/// library's: numpy's default, linear interpolation).
fn sorted_ms(us: impl Iterator<Item = u64>) -> Vec<f64> {
    let mut ms: Vec<f64> = us.map(|us| us as f64 / 1000.0).collect();
    ms.sort_by(f64::total_cmp);
    ms
}

/// One second of a primary/shadow pair.
#[derive(Debug, Default, Clone)]
struct PairBucket {
    /// Shadow results compared with the primary.
    results: u64,
    agree: u64,
    /// Shadow results judged against the threshold, and of those out of distribution.
    judged: u64,
    ood: u64,
    latencies_us: Vec<u64>,
}

/// The live comparison of one shadow with one primary, over a sliding minute.
#[derive(Debug, Default)]
struct PairState {
    buckets: VecDeque<PairBucket>,
    current: PairBucket,
    total: u64,
}

/// What the dashboard and the status queryable read; the worker writes it.
#[derive(Debug)]
pub struct Board {
    devices: BTreeMap<String, DeviceState>,
    models: BTreeMap<(String, u32), ModelState>,
    /// Live comparisons, by (primary, shadow) as `model@version`.
    pairs: BTreeMap<(String, String), PairState>,
    /// The latest events, oldest first (for the dashboard's snapshot).
    events: VecDeque<Value>,
}

/// The read side for the dashboard: the current board and the stream of pushes.
#[derive(Debug, Clone)]
pub struct Feed {
    pub server_id: String,
    board: Arc<Mutex<Board>>,
    updates: broadcast::Sender<Arc<Push>>,
    pub shutdown: CancellationToken,
}

/// One dashboard push: an SSE event name and its JSON data.
#[derive(Debug)]
pub struct Push {
    pub event: &'static str,
    pub data: String,
}

impl Feed {
    /// Subscribes to the pushes; call before [`Feed::snapshot`] so nothing falls in between.
    pub fn subscribe(&self) -> broadcast::Receiver<Arc<Push>> {
        self.updates.subscribe()
    }

    /// Everything the page needs to draw itself: devices with their full traces, model stats.
    pub fn snapshot(&self) -> Push {
        let b = lock(&self.board);
        let devices: Vec<Value> = b
            .devices
            .iter()
            .map(|(id, d)| {
                let pts: Vec<TracePoint> = d.trace.iter().copied().collect();
                d.json(id, &pts, true)
            })
            .collect();
        let models: Vec<Value> = b.models.values().map(|m| m.last_stats.clone()).collect();
        Push {
            event: "snapshot",
            data: json!({
                "server": self.server_id,
                "time_ms": unix_ms(),
                "devices": devices,
                "models": models,
                "events": b.events,
            })
            .to_string(),
        }
    }
}

/// The facts for `status` and the events.
#[derive(Debug, Clone)]
pub struct ServerFacts {
    pub grpc_addr: SocketAddr,
    pub http_addr: SocketAddr,
    /// The live registry: `status` reports its current models.
    pub registry: Arc<Registry>,
}

/// Everything [`spawn`] returns.
#[derive(Debug)]
pub struct Started {
    pub telemetry: Telemetry,
    pub feed: Feed,
    pub task: tokio::task::JoinHandle<anyhow::Result<()>>,
}

/// Opens the Zenoh session (if configured) and spawns the worker. The worker stops once every
/// [`Telemetry`] handle is dropped (the gRPC server and its streams are done), after draining the
/// queue, publishing the unload and stop events and closing the session.
pub async fn spawn(
    cfg: &TelemetryConfig,
    metrics: &Metrics,
    facts: ServerFacts,
    shutdown: CancellationToken,
) -> anyhow::Result<Started> {
    let keys = Keys::new(&cfg.server_id);
    let published = Arc::new(AtomicU64::new(0));
    let opened = match &cfg.zenoh {
        Some(zc) => match zenoh::open(zc.clone()).await {
            Ok(s) => Some(s),
            Err(e) if cfg.zenoh_required => {
                anyhow::bail!("cannot open the Zenoh session: {e} (see --zenoh-config, --no-zenoh)")
            }
            Err(e) => {
                tracing::error!(%e, "cannot open the Zenoh session with the default configuration (is another exogate on 127.0.0.1:7447?): serving without Zenoh telemetry");
                None
            }
        },
        None => None,
    };
    let zenoh = match opened {
        Some(session) => {
            let queryable = session
                .declare_queryable(keys.status())
                .await
                .map_err(|e| anyhow::anyhow!("cannot declare {}: {e}", keys.status()))?;
            tracing::info!(zid = %session.zid(), prefix = %keys.prefix, "Zenoh session open");
            let (tx, rx) = mpsc::channel(cfg.queue.max(1));
            let task = tokio::spawn(zenoh_out(
                session,
                rx,
                keys.clone(),
                cfg.encoding,
                published.clone(),
            ));
            Some(Zenoh {
                queryable,
                tx,
                task,
            })
        }
        None => None,
    };
    let (tx, rx) = mpsc::channel(cfg.queue.max(1));
    let streams = Arc::new(Mutex::new(BTreeMap::new()));
    let mut models = BTreeMap::new();
    for m in &facts.registry.snapshot().infos() {
        models.insert(
            (m.name.clone(), m.version),
            ModelState::new(m.architecture.clone()),
        );
    }
    let board = Arc::new(Mutex::new(Board {
        devices: BTreeMap::new(),
        models,
        pairs: BTreeMap::new(),
        events: VecDeque::new(),
    }));
    let (updates, _) = broadcast::channel(64);
    let feed = Feed {
        server_id: cfg.server_id.clone(),
        board: board.clone(),
        updates: updates.clone(),
        shutdown,
    };
    let telemetry = Telemetry {
        tx,
        dropped: metrics.telemetry_dropped.clone(),
        streams: streams.clone(),
    };
    let worker = Worker {
        keys,
        encoding: cfg.encoding,
        server_id: cfg.server_id.clone(),
        metrics: metrics.clone(),
        facts,
        started: Instant::now(),
        started_ms: unix_ms(),
        board,
        streams,
        updates,
        zenoh,
        published,
        queue: cfg.queue,
    };
    let task = tokio::spawn(worker.run(rx, cfg.stats_period, cfg.push_period));
    Ok(Started {
        telemetry,
        feed,
        task,
    })
}

/// The worker's side of Zenoh: the status queryable, and the queue to the publishing task.
struct Zenoh {
    queryable: zenoh::query::Queryable<zenoh::handlers::FifoChannelHandler<zenoh::query::Query>>,
    tx: mpsc::Sender<Out>,
    task: tokio::task::JoinHandle<()>,
}

/// What the publishing task puts on Zenoh.
enum Out {
    Decision {
        device: String,
        payload: Vec<u8>,
    },
    Json {
        key: String,
        body: String,
    },
    /// The device's streams are all closed: undeclare its publisher.
    Forget(String),
}

/// The publishing task: owns the session and one publisher per streaming device. Puts use
/// `CongestionControl::Block`, so Zenoh itself never drops silently: when the network is slow
/// this task slows, its queue fills and the worker counts the drops. Ends (closing the session)
/// when the worker drops its sender.
async fn zenoh_out(
    session: zenoh::Session,
    mut rx: mpsc::Receiver<Out>,
    keys: Keys,
    encoding: DecisionEncoding,
    published: Arc<AtomicU64>,
) {
    let block = zenoh::qos::CongestionControl::Block;
    let mut publishers: HashMap<String, zenoh::pubsub::Publisher<'static>> = HashMap::new();
    while let Some(out) = rx.recv().await {
        match out {
            Out::Decision { device, payload } => {
                if !publishers.contains_key(&device) {
                    let enc = match encoding {
                        DecisionEncoding::Json => Encoding::APPLICATION_JSON,
                        DecisionEncoding::Protobuf => {
                            Encoding::APPLICATION_PROTOBUF.with_schema("exogate.v1.Decision")
                        }
                    };
                    match session
                        .declare_publisher(keys.decision(&device))
                        .encoding(enc)
                        .congestion_control(block)
                        .await
                    {
                        Ok(p) => {
                            publishers.insert(device.clone(), p);
                        }
                        Err(e) => {
                            tracing::warn!(%e, %device, "cannot declare the decision publisher");
                            continue;
                        }
                    }
                }
                if let Some(p) = publishers.get(&device) {
                    match p.put(payload).await {
                        Ok(()) => {
                            published.fetch_add(1, Ordering::Relaxed);
                        }
                        Err(e) => tracing::warn!(%e, "publishing a decision on Zenoh"),
                    }
                }
            }
            Out::Json { key, body } => {
                if let Err(e) = session
                    .put(&key, body)
                    .encoding(Encoding::APPLICATION_JSON)
                    .congestion_control(block)
                    .await
                {
                    tracing::warn!(%e, %key, "publishing on Zenoh");
                }
            }
            Out::Forget(device) => {
                publishers.remove(&device);
            }
        }
    }
    drop(publishers);
    if let Err(e) = session.close().await {
        tracing::warn!(%e, "closing the Zenoh session");
    }
}

struct Worker {
    keys: Keys,
    encoding: DecisionEncoding,
    server_id: String,
    metrics: Metrics,
    facts: ServerFacts,
    started: Instant,
    started_ms: u64,
    board: Arc<Mutex<Board>>,
    streams: Arc<Mutex<BTreeMap<(String, u32), i64>>>,
    updates: broadcast::Sender<Arc<Push>>,
    zenoh: Option<Zenoh>,
    published: Arc<AtomicU64>,
    queue: usize,
}

async fn next_query(z: &Option<Zenoh>) -> Option<zenoh::query::Query> {
    match z {
        Some(z) => z.queryable.recv_async().await.ok(),
        None => std::future::pending().await,
    }
}

impl Worker {
    async fn run(
        mut self,
        mut rx: mpsc::Receiver<Event>,
        stats_period: Duration,
        push_period: Duration,
    ) -> anyhow::Result<()> {
        self.event(json!({"kind": "server_start", "grpc_addr": self.facts.grpc_addr.to_string(), "http_addr": self.facts.http_addr.to_string()}))
            .await;
        let snapshot = self.facts.registry.snapshot();
        for m in snapshot.infos() {
            self.event(json!({"kind": "model_load", "model": m.name, "version": m.version, "architecture": m.architecture, "default": m.default}))
                .await;
        }
        for r in snapshot.refused.clone() {
            self.event(
                json!({"kind": "model_refused", "path": r.path, "reason": r.reason.to_string()}),
            )
            .await;
        }
        let mut stats_tick = tokio::time::interval(stats_period);
        stats_tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
        stats_tick.tick().await;
        let mut push_tick = tokio::time::interval(push_period);
        push_tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
        loop {
            tokio::select! {
                ev = rx.recv() => match ev {
                    Some(ev) => self.handle(ev).await,
                    None => break,
                },
                _ = stats_tick.tick() => self.stats().await,
                _ = push_tick.tick() => self.push(),
                Some(q) = next_query(&self.zenoh) => self.status(q).await,
            }
        }
        self.push();
        for m in self.facts.registry.snapshot().infos() {
            self.event(json!({"kind": "model_unload", "model": m.name, "version": m.version}))
                .await;
        }
        self.event(json!({"kind": "server_stop"})).await;
        if let Some(z) = self.zenoh.take() {
            drop(z.queryable);
            drop(z.tx);
            z.task.await?;
        }
        Ok(())
    }

    /// Hands `out` to the publishing task, or counts it dropped when its queue is full.
    fn send_out(&self, out: Out) {
        let full = self
            .zenoh
            .as_ref()
            .is_some_and(|z| z.tx.try_send(out).is_err());
        if full {
            self.metrics.telemetry_dropped.inc();
        }
    }

    async fn event(&mut self, mut ev: Value) {
        ev["server"] = self.server_id.clone().into();
        ev["time_ms"] = unix_ms().into();
        self.send_out(Out::Json {
            key: self.keys.event(),
            body: ev.to_string(),
        });
        {
            let mut b = lock(&self.board);
            if b.events.len() == RECENT_EVENTS {
                b.events.pop_front();
            }
            b.events.push_back(ev.clone());
        }
        let _ = self.updates.send(Arc::new(Push {
            event: "event",
            data: ev.to_string(),
        }));
    }

    async fn handle(&mut self, ev: Event) {
        match ev {
            Event::Decision(d) => {
                self.publish_decision(&d);
                self.record(d);
            }
            Event::StreamOpened {
                device,
                model,
                version,
            } => {
                {
                    let mut b = lock(&self.board);
                    let dev = b
                        .devices
                        .entry(device.clone())
                        .or_insert_with(|| DeviceState::new(&model, version));
                    dev.model = model.clone();
                    dev.version = version;
                    dev.open += 1;
                    dev.closed_at = None;
                    dev.dirty = true;
                }
                self.event(json!({"kind": "stream_open", "device": device, "model": model, "version": version}))
                    .await;
            }
            Event::StreamClosed {
                device,
                model,
                version,
            } => {
                let last = {
                    let mut b = lock(&self.board);
                    match b.devices.get_mut(&device) {
                        Some(dev) => {
                            dev.open -= 1;
                            dev.dirty = true;
                            if dev.open <= 0 {
                                dev.closed_at = Some(Instant::now());
                                true
                            } else {
                                false
                            }
                        }
                        None => true,
                    }
                };
                if last {
                    self.send_out(Out::Forget(device.clone()));
                }
                self.event(json!({"kind": "stream_close", "device": device, "model": model, "version": version}))
                    .await;
            }
            Event::Lifecycle(v) => {
                let key = (v["model"].as_str(), v["version"].as_u64());
                if let (Some(model), Some(version)) = key {
                    let key = (model.to_string(), version as u32);
                    if v["kind"] == "model_load" {
                        let arch = v["architecture"].as_str().unwrap_or_default().to_string();
                        lock(&self.board)
                            .models
                            .entry(key)
                            .or_insert_with(|| ModelState::new(arch));
                    } else if v["kind"] == "model_unload" {
                        lock(&self.board).models.remove(&key);
                        let _ = self
                            .metrics
                            .ood_ratio
                            .remove_label_values(&[model, &version.to_string()]);
                    }
                }
                self.event(v).await;
            }
        }
    }

    /// Folds one decision into the board.
    fn record(&mut self, d: pb::Decision) {
        let reason = reason_name(d.reason);
        let mut b = lock(&self.board);
        if !d.shadows.is_empty() {
            let primary = format!("{}@{}", d.model, d.version);
            for sh in &d.shadows {
                let pair = b
                    .pairs
                    .entry((primary.clone(), format!("{}@{}", sh.model, sh.version)))
                    .or_default();
                let c = &mut pair.current;
                c.results += 1;
                pair.total += 1;
                if sh.agrees_with_primary {
                    c.agree += 1;
                }
                let r = reason_name(sh.reason);
                if matches!(r, "in_distribution" | "out_of_distribution" | "hold") {
                    c.judged += 1;
                    if r == "out_of_distribution" {
                        c.ood += 1;
                    }
                }
                if c.latencies_us.len() < LATENCY_SAMPLES_PER_S {
                    c.latencies_us.push(sh.latency_us);
                }
            }
        }
        // Per decision: look up without allocating keys (a handful of models, many devices).
        if !b
            .models
            .keys()
            .any(|(n, v)| *n == d.model && *v == d.version)
        {
            b.models
                .insert((d.model.clone(), d.version), ModelState::new(String::new()));
        }
        let Some(m) = b
            .models
            .iter_mut()
            .find(|((n, v), _)| *n == d.model && *v == d.version)
            .map(|(_, m)| m)
        else {
            return;
        };
        m.current.decisions += 1;
        if matches!(reason, "in_distribution" | "out_of_distribution" | "hold") {
            m.current.judged += 1;
            if reason == "out_of_distribution" {
                m.current.ood += 1;
            }
        }
        if m.current.latencies_us.len() < LATENCY_SAMPLES_PER_S {
            m.current.latencies_us.push(d.server_latency_us);
        }
        *m.by_reason.entry(reason).or_default() += 1;
        if d.assist {
            m.assist += 1;
        } else {
            m.disengage += 1;
        }
        if !b.devices.contains_key(d.device_id.as_str()) {
            b.devices
                .insert(d.device_id.clone(), DeviceState::new(&d.model, d.version));
        }
        let Some(dev) = b.devices.get_mut(d.device_id.as_str()) else {
            return;
        };
        dev.decisions += 1;
        dev.dirty = true;
        let p = TracePoint {
            seq: d.seq,
            score: d.score.filter(|x| x.is_finite()),
            filtered: d.filtered_score.filter(|x| x.is_finite()),
            threshold: d.threshold,
            assist: d.assist,
            torque: d.torque_scale,
        };
        if dev.trace.len() == TRACE_POINTS {
            dev.trace.pop_front();
        }
        dev.trace.push_back(p);
        if dev.fresh.len() == PUSH_POINTS {
            dev.fresh.remove(0);
        }
        dev.fresh.push(p);
        dev.last = Some(d);
    }

    fn publish_decision(&mut self, d: &pb::Decision) {
        if self.zenoh.is_none() {
            return;
        }
        let payload: Vec<u8> = match self.encoding {
            DecisionEncoding::Json => decision_json(d).to_string().into_bytes(),
            DecisionEncoding::Protobuf => prost::Message::encode_to_vec(d),
        };
        self.send_out(Out::Decision {
            device: d.device_id.clone(),
            payload,
        });
    }

    /// Once a second: rotate the buckets, update `exogate_ood_ratio`, publish the stats.
    async fn stats(&mut self) {
        let now_ms = unix_ms();
        let streams = lock(&self.streams).clone();
        let mut out = Vec::new();
        {
            let mut b = lock(&self.board);
            let window = OOD_WINDOW.as_secs() as usize;
            let comparisons = self.compare(&mut b, window);
            for ((name, version), m) in b.models.iter_mut() {
                let done = std::mem::take(&mut m.current);
                m.buckets.push_back(done);
                while m.buckets.len() > window {
                    m.buckets.pop_front();
                }
                let (judged, ood) = m
                    .buckets
                    .iter()
                    .fold((0, 0), |(j, o), k| (j + k.judged, o + k.ood));
                let v = version.to_string();
                let ratio = (judged > 0).then(|| ood as f64 / judged as f64);
                match ratio {
                    Some(r) => self
                        .metrics
                        .ood_ratio
                        .with_label_values(&[name.as_str(), &v])
                        .set(r),
                    None => {
                        let _ = self
                            .metrics
                            .ood_ratio
                            .remove_label_values(&[name.as_str(), &v]);
                    }
                }
                let recent: Vec<&Bucket> = m.buckets.iter().rev().take(RATE_WINDOW_S).collect();
                let n_recent = recent.len().max(1) as f64;
                let rate = recent.iter().map(|k| k.decisions).sum::<u64>() as f64 / n_recent;
                let lat = sorted_ms(recent.iter().flat_map(|k| k.latencies_us.iter().copied()));
                let ms = |q: f64| quantile(&lat, q);
                m.last_stats = json!({
                    "server": self.server_id,
                    "time_ms": now_ms,
                    "model": name,
                    "version": version,
                    "architecture": m.architecture,
                    "windows_per_s": rate,
                    "ood_rate": ratio,
                    "ood_window_s": window,
                    "judged": judged,
                    "latency_ms": {"p50": ms(0.5), "p90": ms(0.9), "p99": ms(0.99), "max": lat.last()},
                    "active_streams": streams.get(&(name.clone(), *version)).copied().unwrap_or(0),
                    "decisions": {"assist": m.assist, "disengage": m.disengage, "by_reason": m.by_reason},
                    "shadows": comparisons.get(&format!("{name}@{version}")).cloned().unwrap_or_default(),
                });
                out.push(m.last_stats.clone());
            }
            b.devices.retain(|_, d| {
                d.open > 0 || d.closed_at.is_none_or(|t| t.elapsed() < CLOSED_LINGER)
            });
        }
        for s in &out {
            self.send_out(Out::Json {
                key: self.keys.stats(),
                body: s.to_string(),
            });
        }
        let _ = self.updates.send(Arc::new(Push {
            event: "stats",
            data: Value::Array(out).to_string(),
        }));
    }

    /// Rotates the comparison buckets and sets `exogate_shadow_agreement_ratio`; returns the
    /// comparison figures of each primary (`model@version`) for its stats.
    fn compare(&self, b: &mut Board, window: usize) -> BTreeMap<String, Vec<Value>> {
        let mut out: BTreeMap<String, Vec<Value>> = BTreeMap::new();
        for ((primary, shadow), p) in b.pairs.iter_mut() {
            let done = std::mem::take(&mut p.current);
            p.buckets.push_back(done);
            while p.buckets.len() > window {
                p.buckets.pop_front();
            }
            let sum = |f: fn(&PairBucket) -> u64| p.buckets.iter().map(f).sum::<u64>();
            let (results, agree, judged, ood) = (
                sum(|k| k.results),
                sum(|k| k.agree),
                sum(|k| k.judged),
                sum(|k| k.ood),
            );
            let agreement = (results > 0).then(|| agree as f64 / results as f64);
            let labels = [primary.as_str(), shadow.as_str()];
            match agreement {
                Some(r) => self
                    .metrics
                    .shadow_agreement
                    .with_label_values(&labels)
                    .set(r),
                None => {
                    let _ = self.metrics.shadow_agreement.remove_label_values(&labels);
                }
            }
            let lat = sorted_ms(
                p.buckets
                    .iter()
                    .rev()
                    .take(RATE_WINDOW_S)
                    .flat_map(|k| k.latencies_us.iter().copied()),
            );
            let ms = |q: f64| quantile(&lat, q);
            let skipped = self
                .metrics
                .shadow_skipped
                .get_metric_with_label_values(&labels)
                .map(|c| c.get())
                .unwrap_or(0);
            out.entry(primary.clone()).or_default().push(json!({
                "shadow": shadow,
                "agreement": agreement,
                "results": results,
                "total": p.total,
                "skipped": skipped,
                "ood_rate": (judged > 0).then(|| ood as f64 / judged as f64),
                "latency_ms": {"p50": ms(0.5), "p99": ms(0.99), "max": lat.last()},
            }));
        }
        out
    }

    /// A few times a second: the devices that changed, with their new trace points.
    fn push(&mut self) {
        let devices: Vec<Value> = {
            let mut b = lock(&self.board);
            b.devices
                .iter_mut()
                .filter(|(_, d)| d.dirty)
                .map(|(id, d)| {
                    d.dirty = false;
                    let pts = std::mem::take(&mut d.fresh);
                    d.json(id, &pts, false)
                })
                .collect()
        };
        if devices.is_empty() || self.updates.receiver_count() == 0 {
            return;
        }
        let _ = self.updates.send(Arc::new(Push {
            event: "devices",
            data: json!({"time_ms": unix_ms(), "devices": devices}).to_string(),
        }));
    }

    async fn status(&mut self, q: zenoh::query::Query) {
        let body = self.status_json().to_string();
        if let Err(e) = q
            .reply(q.key_expr().clone(), body)
            .encoding(Encoding::APPLICATION_JSON)
            .await
        {
            tracing::warn!(%e, "answering a status query");
        }
    }

    fn status_json(&self) -> Value {
        let snapshot = self.facts.registry.snapshot();
        let b = lock(&self.board);
        let streams = lock(&self.streams);
        let devices: Vec<Value> = b
            .devices
            .iter()
            .filter(|(_, d)| d.open > 0)
            .map(|(id, d)| json!({"device": id, "model": d.model, "version": d.version, "decisions": d.decisions}))
            .collect();
        let active: i64 = streams.values().sum();
        json!({
            "server": self.server_id,
            "version": env!("CARGO_PKG_VERSION"),
            "started_ms": self.started_ms,
            "uptime_s": self.started.elapsed().as_secs_f64(),
            "grpc_addr": self.facts.grpc_addr.to_string(),
            "http_addr": self.facts.http_addr.to_string(),
            "ready": !snapshot.is_empty(),
            "models": snapshot.infos(),
            "refused": snapshot.refused,
            "routing": snapshot.groups,
            "active_streams": active,
            "devices": devices,
            "stats": b.models.values().map(|m| m.last_stats.clone()).collect::<Vec<_>>(),
            "telemetry": {
                "queue": self.queue,
                "published_decisions": self.published.load(Ordering::Relaxed),
                "dropped": self.metrics.telemetry_dropped.get(),
                "keys": {
                    "decision": format!("{}/decision/<device_id>", self.keys.prefix),
                    "stats": self.keys.stats(),
                    "event": self.keys.event(),
                    "status": self.keys.status(),
                },
            },
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn key_chunks_are_valid() {
        assert_eq!(key_chunk("dev-1"), "dev-1");
        assert_eq!(key_chunk("a/b*c$d?e#f g"), "a_b_c_d_e_f_g");
        assert_eq!(key_chunk(""), "_");
        let k = Keys::new("lab 3");
        assert_eq!(
            k.decision("left/ankle"),
            "exogate/lab_3/decision/left_ankle"
        );
        for s in [k.decision("x"), k.stats(), k.event(), k.status()] {
            zenoh::key_expr::KeyExpr::try_from(s.clone()).expect("valid key expression");
        }
    }

    #[test]
    fn reason_names_are_the_gates_and_the_protos() {
        for g in Reason::ALL {
            assert_eq!(reason_name(crate::wire::reason_to_pb(g) as i32), g.as_str());
        }
        // Every wire reason has its proto name in snake case (REASON_WARM_UP: warm_up).
        for i in 0..64 {
            if let Ok(r) = pb::Reason::try_from(i) {
                let want = r.as_str_name().trim_start_matches("REASON_").to_lowercase();
                assert_eq!(reason_name(i), want);
            }
        }
        assert_eq!(reason_name(-1), "unspecified");
        assert_eq!(reason_name(1000), "unspecified");
    }

    #[test]
    fn latency_quantiles_are_the_gate_librarys() {
        let lat = sorted_ms((1..=100).rev().map(|ms| ms * 1000));
        assert_eq!(quantile(&lat, 0.5), Some(50.5));
        assert_eq!(quantile(&lat, 0.99), Some(99.01));
        assert_eq!(lat.last(), Some(&100.0));
        assert_eq!(quantile(&sorted_ms(std::iter::empty()), 0.5), None);
    }

    #[test]
    fn the_default_config_never_multicasts() {
        let cfg = zenoh_config(DEFAULT_ZENOH_CONFIG, false).expect("valid default");
        assert_eq!(
            cfg.get_json("scouting/multicast/enabled").expect("key"),
            "false"
        );
        assert_eq!(
            cfg.get_json("scouting/gossip/enabled").expect("key"),
            "false"
        );
        assert!(
            cfg.get_json("listen/endpoints")
                .expect("key")
                .contains("tcp/127.0.0.1:7447")
        );
        // Even a config asking for multicast gets it turned off unless allowed.
        let cfg = zenoh_config("{scouting: {multicast: {enabled: true}}}", false).expect("valid");
        assert_eq!(
            cfg.get_json("scouting/multicast/enabled").expect("key"),
            "false"
        );
    }
}
