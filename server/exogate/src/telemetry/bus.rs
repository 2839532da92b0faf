//! The Zenoh side of telemetry: opening the session ([`Bus::open`]), the status queryable, and
//! the publishing task ([`publish`]) that owns the session and one publisher per streaming
//! device, fed by the worker through a bounded queue of [`Out`]. Uses `config` and `keys`.

use std::collections::HashMap;
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};

use tokio::sync::mpsc;
use zenoh::bytes::Encoding;

use super::config::{DecisionEncoding, TelemetryConfig};
use super::keys::Keys;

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

/// The worker's side of Zenoh: the status queryable, and the queue to the publishing task.
pub(super) struct Bus {
    queryable: zenoh::query::Queryable<zenoh::handlers::FifoChannelHandler<zenoh::query::Query>>,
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
        tracing::info!(zid = %session.zid(), prefix = %keys.prefix, "Zenoh session open");
        let (tx, rx) = mpsc::channel(cfg.queue.max(1));
        let task = tokio::spawn(publish(session, rx, keys.clone(), cfg.encoding, published));
        Ok(Some(Self {
            queryable,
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
        drop(self.queryable);
        drop(self.tx);
        self.task.await
    }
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
