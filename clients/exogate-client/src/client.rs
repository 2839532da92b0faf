//! The handle the device code holds.

use std::sync::{Arc, Mutex};

use tokio::sync::{broadcast, mpsc, watch};
use tokio_util::sync::CancellationToken;

use crate::config::ClientConfig;
use crate::error::{ClientError, PushError};
use crate::state::{Connection, Counters, Decision, GateState, Shared, Stats};
use crate::worker::{Batch, RouteState, Worker, lock};

/// Which server a client is on and which it used (see [`GateClient::route`]).
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct Route {
    /// The server of the open stream; `None` while connecting, failing over or stopped.
    pub current: Option<String>,
    /// The servers streams opened on, in order; a server appears again only when the device came
    /// back to it from another (reconnecting to the same server adds nothing).
    pub servers: Vec<String>,
    /// Streams opened on another server than the stream before (fail-overs, and returns home).
    pub failovers: u64,
}

/// One device's connection to the gate server. Cheap to clone; every clone drives the same
/// stream. The worker stops when [`GateClient::close`] is called or the last clone is dropped.
///
/// - [`push_samples`](Self::push_samples) never waits: it copies the samples into a bounded
///   queue (full: dropped, counted, disengaged).
/// - [`current`](Self::current) is lock-free: a few atomic loads, no allocation; call it every
///   control tick.
/// - [`decisions`](Self::decisions) subscribes to every decision, server and local.
#[derive(Debug, Clone)]
pub struct GateClient {
    inner: Arc<Inner>,
}

#[derive(Debug)]
struct Inner {
    shared: Arc<Shared>,
    queue: mpsc::Sender<Batch>,
    /// Kept only to subscribe from (`resubscribe`); the worker owns the sender, so
    /// subscriptions end when it stops.
    events: broadcast::Receiver<Decision>,
    conn: watch::Receiver<Connection>,
    route: Arc<Mutex<RouteState>>,
    close: CancellationToken,
    channels: usize,
}

impl Drop for Inner {
    fn drop(&mut self) {
        self.close.cancel();
    }
}

impl GateClient {
    /// Starts the client on the current tokio runtime (panics outside one, like `tokio::spawn`).
    /// Connecting happens in the background; see [`ready`](Self::ready).
    pub fn spawn(config: ClientConfig) -> Result<Self, ClientError> {
        Self::spawn_on(&tokio::runtime::Handle::current(), config)
    }

    /// Starts the client's worker on `runtime`: for a control loop on a plain thread, keep a
    /// multi-thread runtime for the client and call this from anywhere.
    pub fn spawn_on(
        runtime: &tokio::runtime::Handle,
        config: ClientConfig,
    ) -> Result<Self, ClientError> {
        config.validate()?;
        let shared = Arc::new(Shared::new(
            config.hop(),
            config.period(),
            config.deadline(),
        ));
        let (queue_tx, queue_rx) = mpsc::channel(config.queue_capacity);
        let (events, events_rx) = broadcast::channel(config.decision_buffer);
        let (conn_tx, conn_rx) = watch::channel(Connection::Connecting { failures: 0 });
        let close = CancellationToken::new();
        let channels = config.channels.len();
        let route = Arc::new(Mutex::new(RouteState::default()));
        let worker = Worker::new(
            config,
            shared.clone(),
            queue_rx,
            events,
            conn_tx,
            route.clone(),
            close.clone(),
        );
        runtime.spawn(worker.run());
        Ok(Self {
            inner: Arc::new(Inner {
                shared,
                queue: queue_tx,
                events: events_rx,
                conn: conn_rx,
                route,
                close,
                channels,
            }),
        })
    }

    /// Queues consecutive samples (row-major `n x channels`) whose first sample is `seq`, the
    /// device's sample counter. Never waits. On a full queue the samples are dropped, counted in
    /// [`Stats::dropped_samples`], and [`current`](Self::current) disengages with
    /// `Reason::QueueFull` until the server has decided a window past them.
    pub fn push_samples(&self, seq: u64, samples: &[f32]) -> Result<(), PushError> {
        let c = self.inner.channels;
        if samples.is_empty() || !samples.len().is_multiple_of(c) {
            return Err(PushError::BadLength {
                values: samples.len(),
                channels: c,
            });
        }
        let n = (samples.len() / c) as u64;
        let shared = &self.inner.shared;
        let now = shared.now_ns();
        shared.record_push(seq, n, now);
        match self.inner.queue.try_send(Batch {
            seq,
            samples: samples.to_vec(),
        }) {
            Ok(()) => {
                Counters::add(&shared.counters.pushed_samples, n);
                Ok(())
            }
            Err(mpsc::error::TrySendError::Full(_)) => {
                shared.record_drop(seq, n, now);
                Counters::add(&shared.counters.dropped_samples, n);
                Err(PushError::QueueFull)
            }
            Err(mpsc::error::TrySendError::Closed(_)) => Err(PushError::Closed),
        }
    }

    /// What to do now. Lock-free and allocation-free. Disengaged (with the reason) unless the
    /// latest server decision assists, the decision for the next window is not overdue (due
    /// `deadline` after its last sample was pushed), the decision is not older than one period
    /// plus the deadline, no samples were dropped since, and the stream is up.
    pub fn current(&self) -> GateState {
        let s = &self.inner.shared;
        s.state_at(s.now_ns())
    }

    /// Every decision from now on: the server's and the client's own (watchdog, disconnection,
    /// refusal). A subscriber that falls `decision_buffer` behind loses the oldest ones.
    pub fn decisions(&self) -> Decisions {
        Decisions {
            rx: self.inner.events.resubscribe(),
            lagged: 0,
        }
    }

    /// The connection's state.
    pub fn connection(&self) -> Connection {
        self.inner.conn.borrow().clone()
    }

    /// The server of the open stream (one of [`ClientConfig::endpoints`]); `None` while
    /// connecting, failing over or stopped. Takes a short lock: not for the control loop's tick.
    pub fn server(&self) -> Option<String> {
        lock(&self.inner.route)
            .current
            .as_deref()
            .map(str::to_owned)
    }

    /// The server of the open stream, the servers used in order, and the fail-over count.
    /// Takes a short lock: not for the control loop's tick.
    pub fn route(&self) -> Route {
        let r = lock(&self.inner.route);
        Route {
            current: r.current.as_deref().map(str::to_owned),
            servers: r.used.iter().map(|s| s.to_string()).collect(),
            failovers: r.failovers,
        }
    }

    /// Waits until a stream is open (`Ok`) or the client has stopped for good (`Err`: refused,
    /// gave up, closed). Transient failures are retried in the background meanwhile; bound the
    /// wait with `tokio::time::timeout`.
    pub async fn ready(&self) -> Result<(), ClientError> {
        let mut rx = self.inner.conn.clone();
        let c = rx
            .wait_for(|c| !matches!(c, Connection::Connecting { .. }))
            .await
            .map_err(|_| ClientError::Closed)?
            .clone();
        match c {
            Connection::Failed(e) => Err(e),
            _ => Ok(()),
        }
    }

    /// Waits until the client has stopped for good and returns why.
    pub async fn stopped(&self) -> ClientError {
        let mut rx = self.inner.conn.clone();
        match rx
            .wait_for(|c| matches!(c, Connection::Failed(_)))
            .await
            .map(|c| c.clone())
        {
            Ok(Connection::Failed(e)) => e,
            _ => ClientError::Closed,
        }
    }

    /// The client's counters.
    pub fn stats(&self) -> Stats {
        self.inner.shared.counters.snapshot()
    }

    /// Stops the worker: the stream is closed and `current()` reports `Reason::Closed`.
    pub fn close(&self) {
        self.inner.close.cancel();
    }
}

/// A subscription to the client's decisions.
#[derive(Debug)]
pub struct Decisions {
    rx: broadcast::Receiver<Decision>,
    lagged: u64,
}

impl Decisions {
    /// The next decision; `None` once the client has stopped and every decision was read.
    pub async fn recv(&mut self) -> Option<Decision> {
        loop {
            match self.rx.recv().await {
                Ok(d) => return Some(d),
                Err(broadcast::error::RecvError::Lagged(n)) => self.lagged += n,
                Err(broadcast::error::RecvError::Closed) => return None,
            }
        }
    }

    /// Decisions this subscriber lost by falling behind.
    pub fn lagged(&self) -> u64 {
        self.lagged
    }

    /// As a `Stream`.
    pub fn into_stream(self) -> impl futures::Stream<Item = Decision> + Send + Unpin {
        Box::pin(futures::stream::unfold(self, |mut d| async move {
            d.recv().await.map(|x| (x, d))
        }))
    }
}
