//! The Zenoh side of telemetry: opening the session ([`Bus::open`]), the status queryable, the
//! fleet view's subscriptions to the other boxes ([`Remote`]), and the publishing task
//! ([`publish`]) that owns the session and one publisher per streaming device, fed by the worker
//! through a bounded queue of [`Out`]. Uses `config` and `keys`.

use std::collections::HashMap;
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};

use exogate_proto::v1 as pb;
use serde_json::Value;
use tokio::sync::mpsc;
use zenoh::bytes::Encoding;
use zenoh::handlers::{RingChannel, RingChannelHandler};
use zenoh::sample::{Locality, Sample};

use super::config::{DecisionEncoding, TelemetryConfig};
use super::keys::{FLEET_DECISIONS, FLEET_STATS, Keys, decision_from_json, key_chunk, key_server};

/// Samples of other boxes' decisions held for the worker; past it the oldest are dropped (the
/// fleet view is a live picture: it never slows the bus or the other boxes down).
const FLEET_DECISION_RING: usize = 4096;
/// Samples of other boxes' stats held for the worker.
const FLEET_STATS_RING: usize = 256;

/// What the publishing task puts on Zenoh.
pub(super) enum Out {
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

/// What another box put on the bus, for the fleet view.
// Decisions are nearly all of it (see `worker::Event`).
#[allow(clippy::large_enum_variant)]
#[derive(Debug)]
pub(super) enum Remote {
    Decision {
        /// The box: the `<server_id>` chunk of the key.
        server: String,
        decision: pb::Decision,
    },
    Stats {
        server: String,
        stats: Value,
    },
}

type Ring = zenoh::pubsub::Subscriber<RingChannelHandler<Sample>>;

/// The fleet view's subscriptions.
struct Fleet {
    decisions: Ring,
    stats: Ring,
    /// This box's chunk: its own samples are not remote.
    own: String,
}

/// The worker's side of Zenoh: the status queryable, the fleet view's subscriptions, and the
/// queue to the publishing task.
pub(super) struct Bus {
    queryable: zenoh::query::Queryable<zenoh::handlers::FifoChannelHandler<zenoh::query::Query>>,
    fleet: Option<Fleet>,
    tx: mpsc::Sender<Out>,
    task: tokio::task::JoinHandle<()>,
}

impl Bus {
    /// Opens the session of `cfg` (none when `cfg.zenoh` is `None`, or when it cannot open and
    /// is not required), declares the status queryable and spawns the publishing task, which
    /// counts what it put in `published`.
    pub(super) async fn open(
        cfg: &TelemetryConfig,
        keys: &Keys,
        published: Arc<AtomicU64>,
    ) -> anyhow::Result<Option<Self>> {
        let Some(session) = open_session(cfg).await? else {
            return Ok(None);
        };
        let queryable = session
            .declare_queryable(keys.status())
            .await
            .map_err(|e| anyhow::anyhow!("cannot declare {}: {e}", keys.status()))?;
        let fleet = if cfg.fleet {
            Some(Fleet {
                decisions: subscribe(&session, FLEET_DECISIONS, FLEET_DECISION_RING).await?,
                stats: subscribe(&session, FLEET_STATS, FLEET_STATS_RING).await?,
                own: key_chunk(&cfg.server_id),
            })
        } else {
            None
        };
        tracing::info!(zid = %session.zid(), prefix = %keys.prefix, fleet = cfg.fleet, "Zenoh session open");
        let (tx, rx) = mpsc::channel(cfg.queue.max(1));
        let task = tokio::spawn(publish(session, rx, keys.clone(), cfg.encoding, published));
        Ok(Some(Self {
            queryable,
            fleet,
            tx,
            task,
        }))
    }

    /// Hands `out` to the publishing task; false when its queue is full (`out` is dropped).
    pub(super) fn send(&self, out: Out) -> bool {
        self.tx.try_send(out).is_ok()
    }

    /// Undeclares the queryable, lets the publishing task put what is queued and waits for it to
    /// close the session.
    pub(super) async fn close(self) -> Result<(), tokio::task::JoinError> {
        drop(self.fleet);
        drop(self.queryable);
        drop(self.tx);
        self.task.await
    }
}

/// A subscription to `key` from other sessions only, holding at most `ring` samples.
async fn subscribe(session: &zenoh::Session, key: &str, ring: usize) -> anyhow::Result<Ring> {
    session
        .declare_subscriber(key)
        .allowed_origin(Locality::Remote)
        .with(RingChannel::new(ring))
        .await
        .map_err(|e| anyhow::anyhow!("cannot subscribe to {key}: {e}"))
}

async fn open_session(cfg: &TelemetryConfig) -> anyhow::Result<Option<zenoh::Session>> {
    let Some(zc) = &cfg.zenoh else {
        return Ok(None);
    };
    match zenoh::open(zc.clone()).await {
        Ok(s) => Ok(Some(s)),
        Err(e) if cfg.zenoh_required => {
            anyhow::bail!("cannot open the Zenoh session: {e} (see --zenoh-config, --no-zenoh)")
        }
        Err(e) => {
            tracing::error!(%e, "cannot open the Zenoh session with the default configuration (is another exogate on 127.0.0.1:7447?): serving without Zenoh telemetry");
            Ok(None)
        }
    }
}

/// The next status query, or never when there is no bus.
pub(super) async fn next_query(bus: &Option<Bus>) -> Option<zenoh::query::Query> {
    match bus {
        Some(b) => b.queryable.recv_async().await.ok(),
        None => std::future::pending().await,
    }
}

/// The next sample of another box (fleet view), or never without one. Samples of this box, and
/// those that are not what their key says, are skipped (the latter logged).
pub(super) async fn next_remote(bus: &Option<Bus>) -> Option<Remote> {
    let Some(fleet) = bus.as_ref().and_then(|b| b.fleet.as_ref()) else {
        return std::future::pending().await;
    };
    loop {
        let sample = tokio::select! {
            s = fleet.decisions.recv_async() => s.ok()?,
            s = fleet.stats.recv_async() => s.ok()?,
        };
        let key = sample.key_expr().as_str();
        let Some(server) = key_server(key).filter(|s| *s != fleet.own) else {
            continue;
        };
        match remote(server, key, &sample) {
            Some(r) => return Some(r),
            None => tracing::debug!(%key, "fleet view: not a decision or stats sample"),
        }
    }
}

/// Reads a decision (JSON or protobuf, by its encoding) or a stats sample of `server`.
fn remote(server: &str, key: &str, sample: &Sample) -> Option<Remote> {
    let bytes = sample.payload().to_bytes();
    let server = server.to_string();
    if key.ends_with("/stats") {
        let stats: Value = serde_json::from_slice(&bytes).ok()?;
        return stats.is_object().then_some(Remote::Stats { server, stats });
    }
    let protobuf = Encoding::APPLICATION_PROTOBUF.to_string();
    let decision = if sample.encoding().to_string().starts_with(&protobuf) {
        prost::Message::decode(bytes.as_ref()).ok()?
    } else {
        decision_from_json(&serde_json::from_slice(&bytes).ok()?)?
    };
    Some(Remote::Decision { server, decision })
}

/// The publishing task: owns the session and one publisher per streaming device. Puts use
/// `CongestionControl::Block`, so Zenoh itself never drops silently: when the network is slow
/// this task slows, its queue fills and the worker counts the drops. Ends (closing the session)
/// when the worker drops its sender.
async fn publish(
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
