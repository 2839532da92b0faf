//! The worker task: connect, open, stream samples out and decisions in; on any loss publish a
//! local disengage, back off and reconnect; stop for good on a permanent refusal.

use std::sync::atomic::Ordering;
use std::sync::{Arc, Mutex, MutexGuard};
use std::time::{Duration, Instant};

use exogate_proto::v1 as pb;
use exogate_proto::v1::gate_client::GateClient as PbClient;
use tokio::sync::{broadcast, mpsc, watch};
use tokio_stream::wrappers::ReceiverStream;
use tokio_util::sync::CancellationToken;
use tonic::transport::{Channel, Endpoint};

use crate::config::ClientConfig;
use crate::error::{ClientError, is_permanent};
use crate::fleet;
use crate::state::{Connection, Counters, Decision, Published, Reason, Shared};

/// Samples queued by `push_samples`.
#[derive(Debug)]
pub(crate) struct Batch {
    pub seq: u64,
    pub samples: Vec<f32>,
}

/// How an open stream ended.
enum End {
    /// Close requested or every handle dropped.
    Closed,
    /// The stream or the connection was lost; reconnect.
    Lost(String),
}

/// Why opening failed.
enum OpenError {
    Permanent(tonic::Status),
    Transient(String),
}

/// Outbound messages buffered towards the transport.
const OUTBOUND: usize = 64;

/// Which server the handle is on and which it used: written by the worker, read by
/// [`crate::GateClient::route`].
#[derive(Debug, Default)]
pub(crate) struct RouteState {
    /// The server of the open stream; `None` while connecting or stopped.
    pub current: Option<Arc<str>>,
    /// The servers streams opened on, in order, a server repeated only when the device came back
    /// to it from another.
    pub used: Vec<Arc<str>>,
    /// Streams opened on another server than the stream before.
    pub failovers: u64,
}

#[derive(Debug)]
pub(crate) struct Worker {
    cfg: ClientConfig,
    shared: Arc<Shared>,
    queue: mpsc::Receiver<Batch>,
    events: broadcast::Sender<Decision>,
    conn: watch::Sender<Connection>,
    route: Arc<Mutex<RouteState>>,
    close: CancellationToken,
    /// The endpoints, shared with the decisions that name them.
    servers: Vec<Arc<str>>,
    /// The device's order over them (indices): its home box first.
    order: Vec<usize>,
    /// The server this worker is on, or trying, or last lost (index into `servers`).
    at: usize,
    /// Streams opened so far.
    streams: u64,
    /// Seq of the last decision (server or local).
    last_seq: u64,
    rng: u64,
}

impl Worker {
    #[allow(clippy::too_many_arguments)]
    pub fn new(
        cfg: ClientConfig,
        shared: Arc<Shared>,
        queue: mpsc::Receiver<Batch>,
        events: broadcast::Sender<Decision>,
        conn: watch::Sender<Connection>,
        route: Arc<Mutex<RouteState>>,
        close: CancellationToken,
    ) -> Self {
        // Jitter seed: distinct per device and start time (only used when jitter is on).
        let mut rng = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map_or(0, |d| d.as_nanos() as u64);
        for b in cfg.device_id.bytes() {
            rng = rng.rotate_left(5) ^ u64::from(b);
        }
        let servers: Vec<Arc<str>> = cfg
            .endpoints
            .iter()
            .map(|e| Arc::from(e.as_str()))
            .collect();
        let order = fleet::rendezvous_order(&cfg.device_id, &cfg.endpoints);
        let at = order.first().copied().unwrap_or(0);
        Self {
            cfg,
            shared,
            queue,
            events,
            conn,
            route,
            close,
            servers,
            order,
            at,
            streams: 0,
            last_seq: 0,
            rng,
        }
    }

    /// Connects to the device's home box; on a lost stream or a transient failure tries the next
    /// box of its attempt order at once, and backs off (exponentially, per round) only once every
    /// box has failed in a row. After losing a stream on box X the attempt order is the device's
    /// order with X last: its home box first when that is up again. A working stream is never
    /// closed to move back home (no fail-back: that would cost the wearer a second gap and
    /// warm-up); the device returns home at its next reconnection.
    pub async fn run(mut self) {
        // Consecutive failed attempts (any box), and consecutive failed rounds (every box).
        let mut failures = 0u32;
        let mut rounds = 0u32;
        // The attempt order, the next position in it, and the failures of this round (a lost
        // stream counts as its box's failure).
        let mut plan = self.order.clone();
        let mut pos = 0usize;
        let mut failed = 0usize;
        let n = plan.len().max(1);
        let error = loop {
            if self.close.is_cancelled() {
                break ClientError::Closed;
            }
            self.at = plan[pos % n];
            let server = self.servers[self.at].clone();
            self.conn.send_replace(Connection::Connecting { failures });
            Counters::add(&self.shared.counters.connect_attempts, 1);
            let open = open(self.cfg.clone(), server.clone());
            let opened = match self.discard_until(open).await {
                None => break ClientError::Closed,
                Some(r) => r,
            };
            let why = match opened {
                Ok((tx, inbound)) => {
                    let decided = self.shared.counters.decisions.load(Ordering::Relaxed);
                    self.streams += 1;
                    Counters::add(&self.shared.counters.streams_opened, 1);
                    self.opened_on(&server);
                    self.conn.send_replace(Connection::Open {
                        stream: self.streams,
                    });
                    tracing::info!(device = %self.cfg.device_id, stream = self.streams, %server, "gate stream open");
                    self.local(
                        Reason::Connecting,
                        format!(
                            "stream {} open on {server}; waiting for its first decision",
                            self.streams
                        ),
                    );
                    let end = self.stream(tx, inbound).await;
                    lock(&self.route).current = None;
                    match end {
                        End::Closed => break ClientError::Closed,
                        // A stream that decided something resets the backoff; one lost before
                        // its first decision counts as a failed attempt (no tight reconnect loop
                        // against a server that accepts and drops).
                        End::Lost(why) => {
                            if self.shared.counters.decisions.load(Ordering::Relaxed) > decided {
                                failures = 0;
                                rounds = 0;
                            } else {
                                failures += 1;
                            }
                            // Next: the first other box of the order; the lost one last.
                            plan = fleet::after_loss(&self.order, self.at);
                            pos = 0;
                            failed = 1;
                            why
                        }
                    }
                }
                Err(OpenError::Permanent(status)) => {
                    let e = ClientError::Refused {
                        code: status.code(),
                        message: status.message().to_string(),
                        model: self.cfg.model.clone(),
                        version: self.cfg.version,
                    };
                    tracing::error!(device = %self.cfg.device_id, error = %e, %server, "gate stream refused; not retrying");
                    self.local(Reason::Refused, e.to_string());
                    self.conn.send_replace(Connection::Failed(e.clone()));
                    return;
                }
                Err(OpenError::Transient(why)) => {
                    failures += 1;
                    failed += 1;
                    pos += 1;
                    why
                }
            };
            if let Some(max) = self.cfg.backoff.max_retries
                && failures > max
            {
                break ClientError::GaveUp {
                    attempts: failures,
                    last: why,
                };
            }
            // Every box of the round failed (one box: every failure): back off, start over.
            let delay = if failed >= n {
                failed = 0;
                rounds += 1;
                self.cfg
                    .backoff
                    .delay(rounds.saturating_sub(1), &mut self.rng)
            } else {
                Duration::ZERO
            };
            let next = &self.servers[plan[pos % n]];
            tracing::warn!(device = %self.cfg.device_id, %why, %server, %next, ?delay, failures, "gate stream down; reconnecting");
            let detail = if *next == server {
                format!("{server}: {why}; reconnecting in {delay:?}")
            } else {
                format!("{server}: {why}; failing over to {next} in {delay:?}")
            };
            self.local(Reason::Disconnected, detail);
            if !delay.is_zero()
                && self
                    .discard_until(tokio::time::sleep(delay))
                    .await
                    .is_none()
            {
                break ClientError::Closed;
            }
        };
        self.local(Reason::Closed, error.to_string());
        self.conn.send_replace(Connection::Failed(error));
    }

    /// Records that a stream opened on `server`.
    fn opened_on(&mut self, server: &Arc<str>) {
        let mut r = lock(&self.route);
        if r.used.last().is_some_and(|s| s != server) {
            r.failovers += 1;
            Counters::add(&self.shared.counters.failovers, 1);
        }
        if r.used.last() != Some(server) {
            r.used.push(server.clone());
        }
        r.current = Some(server.clone());
    }

    /// Publishes and broadcasts a local (disengaging) decision.
    fn local(&mut self, reason: Reason, detail: String) {
        let now = self.shared.now_ns();
        self.shared.publish(Published {
            assist: false,
            torque_scale: 0.0,
            reason,
            seq: self.last_seq,
            at_ns: now,
            torque: None,
        });
        let _ = self.events.send(Decision::local(
            self.last_seq,
            reason,
            detail,
            self.shared.instant(now),
            self.streams,
            self.servers[self.at].clone(),
        ));
    }

    /// Runs `fut` while discarding pushed samples (no stream to send them on). `None`: the
    /// client was closed meanwhile.
    async fn discard_until<F: Future>(&mut self, fut: F) -> Option<F::Output> {
        let closed = self.close.clone().cancelled_owned();
        tokio::pin!(fut, closed);
        loop {
            tokio::select! {
                biased;
                () = &mut closed => return None,
                out = &mut fut => return Some(out),
                b = self.queue.recv() => match b {
                    Some(b) => Counters::add(
                        &self.shared.counters.discarded_samples,
                        (b.samples.len() / self.cfg.channels.len()) as u64,
                    ),
                    None => return None,
                },
            }
        }
    }

    async fn stream(
        &mut self,
        tx: mpsc::Sender<pb::StreamRequest>,
        mut inbound: tonic::Streaming<pb::Decision>,
    ) -> End {
        let c = self.cfg.channels.len();
        let max_values = self.cfg.max_frame_samples * c;
        // The watchdog's event (the state itself is computed where it is read, `state_at`) and
        // the silence check run on one timer, armed for the instant the next of them falls due
        // and re-armed on every decision and push: on a healthy stream it never fires (a periodic
        // check at a quarter of the deadline woke every device's worker 700 times a second at
        // 175 Hz, hop 1: the fleet simulator's largest cost after the transport).
        let check = tokio::time::sleep(Duration::ZERO);
        // One wait for close across the loop (a `cancelled()` per iteration locks the token's
        // mutex on every message).
        let closed = self.close.clone().cancelled_owned();
        tokio::pin!(check, closed);
        // Silence: samples sent, but no decision since `quiet_since`.
        let mut quiet_since = Instant::now();
        let mut sent_since_decision = false;
        let mut tripped_for: Option<u64> = None;
        // Zero: no silence check.
        let silence = Some(self.cfg.silence_timeout).filter(|t| !t.is_zero());
        loop {
            // The next instant something may fall due: the watchdog (for a window not reported
            // yet) or the silence timeout.
            let mut wake = silence
                .filter(|_| sent_since_decision)
                .map(|t| quiet_since + t + Duration::from_millis(1));
            if let Some((seq, at_ns)) = self.shared.next_watchdog()
                && tripped_for != Some(seq)
            {
                let at = self.shared.instant(at_ns);
                wake = Some(wake.map_or(at, |w| w.min(at)));
            }
            let armed = wake.is_some();
            if let Some(w) = wake.map(tokio::time::Instant::from_std)
                && check.deadline() != w
            {
                check.as_mut().reset(w);
            }
            tokio::select! {
                biased;
                () = &mut closed => return End::Closed,
                msg = inbound.message() => match msg {
                    Ok(Some(d)) => {
                        let now = self.shared.now_ns();
                        let d = Decision::from_pb(
                            d,
                            self.shared.instant(now),
                            self.streams,
                            self.servers[self.at].clone(),
                        );
                        self.last_seq = d.seq;
                        self.shared.publish(Published {
                            assist: d.assist,
                            torque_scale: d.torque_scale,
                            reason: d.reason,
                            seq: d.seq,
                            at_ns: now,
                            torque: d.command.as_ref().map(|c| c.torque(d.assist)),
                        });
                        Counters::add(&self.shared.counters.decisions, 1);
                        quiet_since = Instant::now();
                        sent_since_decision = false;
                        let _ = self.events.send(d);
                    }
                    Ok(None) => return End::Lost("the server ended the stream".into()),
                    Err(status) => {
                        return End::Lost(format!(
                            "stream failed ({:?}): {}",
                            status.code(),
                            status.message()
                        ));
                    }
                },
                b = self.queue.recv() => {
                    let Some(mut cur) = b else { return End::Closed };
                    // Coalesce what has queued up (consecutive samples) into few messages.
                    loop {
                        if cur.samples.len() >= max_values {
                            break;
                        }
                        match self.queue.try_recv() {
                            Ok(next) if next.seq == cur.seq + (cur.samples.len() / c) as u64 => {
                                cur.samples.extend_from_slice(&next.samples);
                            }
                            Ok(next) => {
                                if let Err(e) = self.send(&tx, std::mem::replace(&mut cur, next)) {
                                    return e;
                                }
                            }
                            Err(_) => break,
                        }
                    }
                    if let Err(e) = self.send(&tx, cur) {
                        return e;
                    }
                    if !sent_since_decision {
                        sent_since_decision = true;
                        quiet_since = quiet_since.max(Instant::now());
                    }
                }
                () = &mut check, if armed => {
                    let st = self.shared.state_at(self.shared.now_ns());
                    if st.reason == Reason::Watchdog && tripped_for != Some(st.seq) {
                        tripped_for = Some(st.seq);
                        Counters::add(&self.shared.counters.watchdog_trips, 1);
                        tracing::warn!(device = %self.cfg.device_id, seq = st.seq, "watchdog: decision overdue, disengaged");
                        let _ = self.events.send(Decision::local(
                            st.seq,
                            Reason::Watchdog,
                            format!(
                                "no decision for the window ending at sample {} within {:?}",
                                st.seq,
                                self.cfg.deadline()
                            ),
                            Instant::now(),
                            self.streams,
                            self.servers[self.at].clone(),
                        ));
                    }
                    if sent_since_decision && silence.is_some_and(|t| quiet_since.elapsed() > t) {
                        return End::Lost(format!(
                            "no decision for {:?} while sending samples",
                            self.cfg.silence_timeout
                        ));
                    }
                }
            }
        }
    }

    /// Hands samples to the transport without waiting; a full transport drops them.
    fn send(&mut self, tx: &mpsc::Sender<pb::StreamRequest>, b: Batch) -> Result<(), End> {
        let n = (b.samples.len() / self.cfg.channels.len()) as u64;
        let seq = b.seq;
        let req = pb::StreamRequest {
            msg: Some(pb::stream_request::Msg::Frames(pb::Frames {
                seq,
                samples: b.samples,
            })),
        };
        match tx.try_send(req) {
            Ok(()) => {
                Counters::add(&self.shared.counters.sent_samples, n);
                Ok(())
            }
            Err(mpsc::error::TrySendError::Full(_)) => {
                self.shared.record_drop(seq, n, self.shared.now_ns());
                Counters::add(&self.shared.counters.dropped_outbound_samples, n);
                Ok(())
            }
            Err(mpsc::error::TrySendError::Closed(_)) => {
                Err(End::Lost("the outbound stream closed".into()))
            }
        }
    }
}

/// Connects and opens the gate stream: `Ok` once the server has accepted the `Open`.
async fn open(
    cfg: ClientConfig,
    server: Arc<str>,
) -> Result<
    (
        mpsc::Sender<pb::StreamRequest>,
        tonic::Streaming<pb::Decision>,
    ),
    OpenError,
> {
    let mut endpoint = Endpoint::from_shared(server.to_string())
        .map_err(|e| OpenError::Transient(format!("endpoint {server}: {e}")))?;
    if let Some(tls) = &cfg.tls {
        endpoint = endpoint
            .tls_config(tls.tonic())
            .map_err(|e| OpenError::Transient(format!("TLS configuration: {e}")))?;
    }
    let endpoint = endpoint
        .connect_timeout(cfg.connect_timeout)
        .tcp_nodelay(true)
        .http2_keep_alive_interval(Duration::from_secs(1))
        .keep_alive_timeout(Duration::from_secs(2))
        .keep_alive_while_idle(true);
    let channel: Channel = tokio::time::timeout(cfg.connect_timeout, endpoint.connect())
        .await
        .map_err(|_| {
            OpenError::Transient(format!("connect timed out after {:?}", cfg.connect_timeout))
        })?
        .map_err(|e| {
            OpenError::Transient(format!("cannot connect to {server}: {}", error_chain(&e)))
        })?;
    let mut client = PbClient::new(channel);
    let (tx, rx) = mpsc::channel(OUTBOUND);
    let open = pb::StreamRequest {
        msg: Some(pb::stream_request::Msg::Open(pb::Open {
            device_id: cfg.device_id.clone(),
            model: cfg.model.clone(),
            version: cfg.version,
            channels: cfg.channels.clone(),
            sample_rate_hz: cfg.sample_rate_hz,
            hop: cfg.hop(),
            profile: cfg.profile.clone(),
        })),
    };
    tx.try_send(open)
        .map_err(|_| OpenError::Transient("cannot queue the open message".into()))?;
    let mut request = tonic::Request::new(ReceiverStream::new(rx));
    if let Some(token) = &cfg.device_token {
        // Checked by `validate` before the client started.
        let value = token
            .metadata()
            .map_err(|e| OpenError::Transient(e.to_string()))?;
        request
            .metadata_mut()
            .insert(crate::config::DEVICE_TOKEN_METADATA_KEY, value);
    }
    match tokio::time::timeout(cfg.connect_timeout, client.stream(request)).await {
        Err(_) => Err(OpenError::Transient(format!(
            "the server did not accept the stream within {:?}",
            cfg.connect_timeout
        ))),
        Ok(Err(status)) if is_permanent(status.code()) => Err(OpenError::Permanent(status)),
        Ok(Err(status)) => Err(OpenError::Transient(format!(
            "open failed ({:?}): {}",
            status.code(),
            status.message()
        ))),
        Ok(Ok(resp)) => Ok((tx, resp.into_inner())),
    }
}

/// An error with its sources, e.g. "transport error: connection refused".
fn error_chain(e: &dyn std::error::Error) -> String {
    let mut s = e.to_string();
    let mut cur = e.source();
    while let Some(c) = cur {
        s.push_str(": ");
        s.push_str(&c.to_string());
        cur = c.source();
    }
    s
}

/// The route state, also after a panic elsewhere (it holds plain data).
pub(crate) fn lock(m: &Mutex<RouteState>) -> MutexGuard<'_, RouteState> {
    m.lock().unwrap_or_else(std::sync::PoisonError::into_inner)
}
