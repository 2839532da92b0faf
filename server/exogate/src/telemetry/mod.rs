//! Telemetry: every decision the gate sends, per-model statistics once a second and server
//! events, published on Zenoh and fed to the built-in dashboard (`crate::dashboard`) and to
//! `exogate_ood_ratio`, without ever slowing the gate down.
//!
//! The gate path only calls [`Telemetry::decision`], a `try_send` of a copy of the decision into a
//! bounded queue; when the queue is full the decision is dropped from telemetry (never from the
//! stream) and `exogate_telemetry_dropped_total` counts it. A worker task drains the queue every
//! 5 ms (so a decision's `try_send` wakes no thread: one wake-up per tick, not per decision),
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
//!
//! With the dashboard's fleet view ([`TelemetryConfig::fleet`], `--dashboard-fleet`) the session
//! also subscribes to `exogate/*/decision/**` and `exogate/*/stats` of the other sessions: the
//! other boxes' devices and stats go on the board, within caps, and the dashboard shows every box.
//!
//! The module's map, leaves first (each uses only those above it):
//!
//! | module | what it holds | uses |
//! |---|---|---|
//! | `config` | [`TelemetryConfig`], [`DecisionEncoding`], [`zenoh_config`], [`ServerFacts`] | — |
//! | `keys` | the wire names: [`Keys`], [`key_chunk`], [`reason_name`], [`decision_json`] | — |
//! | `board` | the dashboard's state (the other boxes' too, in the fleet view): [`Board`], [`TracePoint`]; its read side [`Feed`], [`Push`] | `keys` |
//! | `bus` | the Zenoh session, the status queryable, the fleet view's subscriptions, the publishing task | `config`, `keys` |
//! | `worker` | the worker loop and its handlers; `Event`, what the handles queue for it | `config`, `keys`, `board`, `bus` |
//! | this file | the handles ([`Telemetry`], [`WeakTelemetry`]) and [`spawn`] | all of the above |
//!
//! `Event` is the worker's inbox, so it sits with the loop that takes it apart: the handles here
//! build it, and no module below needs anything from this file.

use std::collections::BTreeMap;
use std::sync::atomic::AtomicU64;
use std::sync::{Arc, Mutex};
use std::time::Instant;

use exogate_gate::sync::lock;
use exogate_proto::v1 as pb;
use serde_json::Value;
use tokio::sync::{broadcast, mpsc};
use tokio_util::sync::CancellationToken;

use exogate_core::events::{EventSink, LifecycleEvent};
use exogate_core::metrics::Metrics;

mod board;
mod bus;
mod config;
mod keys;
mod worker;

pub use board::{Board, FLEET_BOXES, FLEET_DEVICES, Feed, Push, TRACE_POINTS, TracePoint};
pub use config::{
    DEFAULT_ZENOH_CONFIG, DecisionEncoding, ServerFacts, TelemetryConfig, zenoh_config,
};
pub use keys::{
    FLEET_DECISIONS, FLEET_STATS, Keys, decision_from_json, decision_json, key_chunk, key_server,
    reason_from_name, reason_name,
};

use bus::Bus;
use keys::unix_ms;
use worker::{Event, Worker};

/// The gate side of telemetry: cheap to clone, never blocks.
#[derive(Debug, Clone)]
pub struct Telemetry {
    tx: mpsc::Sender<Event>,
    dropped: prometheus::IntCounter,
    streams: Arc<Mutex<BTreeMap<(String, u32), i64>>>,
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
    if cfg.fleet && cfg.zenoh.is_none() {
        anyhow::bail!("the dashboard's fleet view needs a Zenoh session (no --no-zenoh)");
    }
    let keys = Keys::new(&cfg.server_id);
    let published = Arc::new(AtomicU64::new(0));
    let bus = Bus::open(cfg, &keys, published.clone()).await?;
    let (tx, rx) = mpsc::channel(cfg.queue.max(1));
    let streams = Arc::new(Mutex::new(BTreeMap::new()));
    let models = facts
        .registry
        .snapshot()
        .infos()
        .into_iter()
        .map(|m| ((m.name, m.version), m.architecture));
    let board = Arc::new(Mutex::new(Board::new(&cfg.server_id, models, cfg.fleet)));
    let (updates, _) = broadcast::channel(64);
    let feed = Feed::new(
        cfg.server_id.clone(),
        board.clone(),
        updates.clone(),
        shutdown,
    );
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
        bus,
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
