//! Assembling and running the server: load the repository, bind gRPC and HTTP, serve until the
//! shutdown token fires, then drain with a bounded grace period.

use std::net::SocketAddr;
use std::path::PathBuf;
use std::sync::Arc;
use std::time::Duration;

use anyhow::Context;
use exogate_proto::v1 as pb;
use tokio::net::TcpListener;
use tokio::task::JoinHandle;
use tokio_util::sync::CancellationToken;

use crate::admin::ModelsService;
use crate::auth::AdminAuth;
use crate::device_tokens::DeviceTokens;
use crate::grpc::{GateService, StreamConfig};
use crate::http::router;
use crate::http_state::{HttpState, ServingState};
use crate::incoming::{AcceptLimits, PeerCounts, incoming};
use crate::telemetry::{ServerFacts, TelemetryConfig};
use crate::tls::TlsFiles;
use exogate_core::controllers::Controllers;
use exogate_core::metrics::Metrics;
use exogate_core::registry::{LoadOptions, Registry};
use exogate_core::routing::RoutingConfig;

#[derive(Debug, Clone)]
pub struct ServerConfig {
    pub repository: PathBuf,
    pub grpc_addr: SocketAddr,
    pub http_addr: SocketAddr,
    pub load: LoadOptions,
    pub stream: StreamConfig,
    /// Largest gRPC message accepted (bytes).
    pub max_message_bytes: usize,
    /// How long open streams get to finish after shutdown begins.
    pub drain: Duration,
    /// Zenoh telemetry and the dashboard feed.
    pub telemetry: TelemetryConfig,
    /// Routing groups, version policies and default pins (from `--routing`, or empty).
    pub routing: RoutingConfig,
    /// The routing file, for `POST /v1/routing/reload` and SIGHUP.
    pub routing_file: Option<PathBuf>,
    /// Who may use the admin surface.
    pub admin: AdminAuth,
    /// TLS for both ports (and mTLS for gRPC with a client CA).
    pub tls: Option<TlsFiles>,
    /// Period of the repository watch (`None`: no watch).
    pub watch_interval: Option<Duration>,
    /// Per-device tokens (`--device-tokens`): `<device_id> <sha256 hex>` lines.
    pub device_tokens: Option<PathBuf>,
    /// Connection limits and keepalives.
    pub limits: ConnectionLimits,
    /// The base controller beside the gate (none by default).
    pub controller: ControllerSetup,
}

/// Where the base controller's parts are, and the server's own limit over every profile.
#[derive(Debug, Clone, Default)]
pub struct ControllerSetup {
    /// The phase model's bundle (`models/controller/phase/<version>`); `None`: no controller,
    /// and streams that name a profile are refused.
    pub phase_model: Option<PathBuf>,
    /// The torque profiles' directory (`<dir>/<name>/<version>.json`).
    pub profiles: Option<PathBuf>,
    pub config: exogate_control::ControllerConfig,
}

impl ControllerSetup {
    /// What lies beside `repository`: the newest `../controller/phase/<version>` and
    /// `../profiles` (either `None` when absent; profiles only with a phase model).
    pub fn beside(repository: &std::path::Path) -> Self {
        let Some(parent) = repository.parent() else {
            return Self::default();
        };
        let phase_model = newest_version_dir(&parent.join("controller/phase"));
        let profiles = parent.join("profiles");
        Self {
            profiles: (phase_model.is_some() && profiles.is_dir()).then_some(profiles),
            phase_model,
            config: Default::default(),
        }
    }

    /// Loads the phase model (a model that fails its checks stops the start, with why) and the
    /// profiles (a file that fails is refused and logged; the others serve).
    pub fn load(&self) -> anyhow::Result<Controllers> {
        let phase = match &self.phase_model {
            Some(dir) => {
                let m = exogate_control::PhaseModel::load(dir)
                    .with_context(|| format!("the phase model {}", dir.display()))?;
                tracing::info!(model = %m.key(), dir = %dir.display(), golden_deviation = m.golden_deviation, "phase model loaded");
                Some(Arc::new(m))
            }
            None => None,
        };
        if phase.is_none() && self.profiles.is_some() {
            anyhow::bail!("--profiles needs --phase-model: the profiles' torque follows its phase");
        }
        let c = Controllers::new(phase, self.profiles.as_deref(), self.config)
            .context("the torque profiles")?;
        let set = c.profiles();
        for e in &set.refused {
            tracing::warn!(error = %e, "torque profile refused");
        }
        if let Some(dir) = &self.profiles {
            tracing::info!(dir = %dir.display(), profiles = set.iter().count(), refused = set.refused.len(), max_torque_nm = self.config.max_torque_nm, "torque profiles loaded");
        }
        Ok(c)
    }
}

/// Limits on connections and the HTTP side, so that vanished devices are reaped and no client
/// can hold unbounded server resources.
#[derive(Debug, Clone, Copy)]
pub struct ConnectionLimits {
    /// HTTP/2 streams one gRPC connection may open at once (SETTINGS_MAX_CONCURRENT_STREAMS).
    pub max_streams_per_connection: u32,
    /// HTTP/2 PING interval on idle gRPC connections, and how long a PING may go unanswered
    /// before the connection (and its streams) are closed.
    pub http2_keepalive_interval: Duration,
    pub http2_keepalive_timeout: Duration,
    /// TCP keepalive on accepted gRPC connections (the kernel reaps a peer that vanished).
    pub tcp_keepalive: Duration,
    /// Dashboard event streams (`/v1/events`) at once.
    pub max_sse_clients: usize,
    /// Connections open at once on each port, over all peers.
    pub max_connections: usize,
    /// Connections open at once on each port from one peer address (a fleet behind one
    /// gateway address shares it).
    pub max_connections_per_peer: usize,
    /// Gate streams open at once from one peer address.
    pub max_streams_per_peer: usize,
    /// HTTP/2 flow-control windows: what one stream, and one connection, may have sent that the
    /// server has not read (so a peer's unread bytes are at most its connections times the
    /// connection window).
    pub http2_stream_window: u32,
    pub http2_connection_window: u32,
    /// HTTP/2 streams a client may reset before the server accepts them, pending at once
    /// (the rapid-reset attack, CVE-2023-44487), and streams the server may reset for a
    /// client's errors, before the connection is closed with GOAWAY.
    pub http2_max_pending_reset_streams: usize,
    pub http2_max_local_reset_streams: usize,
    /// Time a TLS handshake may take, on both ports; also the time from accept to a plaintext
    /// connection's first byte.
    pub tls_handshake_timeout: Duration,
    /// Time an HTTP/1 request's headers may take on the HTTP port (slow-header clients).
    pub http_header_timeout: Duration,
    /// Largest `Gate/Stream` message in bytes; `None`: a burst of samples of the largest loaded
    /// model (see [`stream_message_limit`]).
    pub max_stream_message_bytes: Option<usize>,
}

impl Default for ConnectionLimits {
    fn default() -> Self {
        Self {
            max_streams_per_connection: 64,
            http2_keepalive_interval: Duration::from_secs(10),
            http2_keepalive_timeout: Duration::from_secs(10),
            tcp_keepalive: Duration::from_secs(30),
            max_sse_clients: 32,
            max_connections: 4096,
            max_connections_per_peer: 512,
            max_streams_per_peer: 1024,
            http2_stream_window: 256 << 10,
            http2_connection_window: 1 << 20,
            http2_max_pending_reset_streams: 20,
            http2_max_local_reset_streams: 1024,
            tls_handshake_timeout: Duration::from_secs(5),
            http_header_timeout: Duration::from_secs(10),
            max_stream_message_bytes: None,
        }
    }
}

impl ConnectionLimits {
    /// The gRPC server with these limits: HTTP/2 streams per connection, flow-control windows,
    /// the reset-stream caps (tonic passes `None` for them unless set, which turns hyper's
    /// off) and keepalives.
    pub fn grpc_server(&self) -> tonic::transport::Server {
        tonic::transport::Server::builder()
            .max_concurrent_streams(Some(self.max_streams_per_connection))
            .initial_stream_window_size(Some(self.http2_stream_window))
            .initial_connection_window_size(Some(self.http2_connection_window))
            .http2_max_pending_accept_reset_streams(Some(self.http2_max_pending_reset_streams))
            .http2_max_local_error_reset_streams(Some(self.http2_max_local_reset_streams))
            .http2_keepalive_interval(Some(self.http2_keepalive_interval))
            .http2_keepalive_timeout(Some(self.http2_keepalive_timeout))
    }

    /// A gRPC listener's connections under these limits ([`crate::incoming`]), for a server
    /// that keeps no metrics of its own (the bench's transport floor): its refusals are
    /// counted in a counter nobody scrapes.
    pub fn grpc_incoming(
        &self,
        listener: TcpListener,
    ) -> impl futures::Stream<Item = std::io::Result<crate::incoming::Counted>> + Send + 'static
    {
        let refusals = prometheus::IntCounterVec::new(
            prometheus::Opts::new("exogate_limit_refusals_total", "Refusals by limit."),
            &["limit"],
        )
        .expect("valid metric");
        incoming(listener, self.accept(), PeerCounts::default(), refusals)
    }

    /// What the accept loops let in ([`crate::incoming`]).
    pub fn accept(&self) -> AcceptLimits {
        AcceptLimits {
            max_connections: self.max_connections,
            max_per_peer: self.max_connections_per_peer,
            tcp_keepalive: Some(self.tcp_keepalive),
            first_byte_timeout: Some(self.tls_handshake_timeout),
        }
    }
}

/// Slack over a stream message's samples: its tags, sequence number and length varints.
const STREAM_MESSAGE_SLACK: usize = 1024;

/// The largest `Gate/Stream` message the loaded models need: the most samples the intake could
/// take at once (a window and the burst budget, at most `--max-frame-samples`; with no budget,
/// `--max-frame-samples`) of the model with the most channels, as f32, plus framing slack.
pub fn stream_message_limit(
    registry: &Registry,
    intake: exogate_gate::intake::IntakeLimits,
) -> usize {
    let most = registry
        .snapshot()
        .loaded()
        .map(|l| {
            let m = &l.model.manifest;
            let samples = match intake.burst_s {
                Some(b) => {
                    let burst = (b.max(0.0) * m.sample_rate_hz).ceil();
                    let burst = if burst.is_finite() {
                        burst as usize
                    } else {
                        usize::MAX
                    };
                    m.window.saturating_add(burst).min(intake.max_frame_samples)
                }
                None => intake.max_frame_samples,
            };
            samples
                .max(m.window)
                .saturating_mul(m.channels.len())
                .saturating_mul(4)
        })
        .max()
        .unwrap_or(0);
    most.saturating_add(STREAM_MESSAGE_SLACK)
}

impl ServerConfig {
    /// A configuration with the defaults for everything but the repository and addresses.
    pub fn new(repository: PathBuf, grpc_addr: SocketAddr, http_addr: SocketAddr) -> Self {
        Self {
            repository,
            grpc_addr,
            http_addr,
            load: LoadOptions::new(exogate_ort::OrtBackends::default()),
            stream: StreamConfig::default(),
            max_message_bytes: 4 << 20,
            drain: Duration::from_secs(5),
            telemetry: TelemetryConfig::default(),
            routing: RoutingConfig::default(),
            routing_file: None,
            admin: AdminAuth::default(),
            tls: None,
            watch_interval: None,
            device_tokens: None,
            limits: ConnectionLimits::default(),
            controller: ControllerSetup::default(),
        }
    }
}

/// `<dir>/<n>` holding a `manifest.json`, with the largest number `n`.
pub fn newest_version_dir(dir: &std::path::Path) -> Option<PathBuf> {
    std::fs::read_dir(dir)
        .ok()?
        .filter_map(Result::ok)
        .filter_map(|e| {
            let v: u32 = e.file_name().to_str()?.parse().ok()?;
            e.path()
                .join("manifest.json")
                .is_file()
                .then_some((v, e.path()))
        })
        .max_by_key(|(v, _)| *v)
        .map(|(_, p)| p)
}

/// A started server: its bound addresses and the handle to stop it.
#[derive(Debug)]
pub struct RunningServer {
    pub grpc_addr: SocketAddr,
    pub http_addr: SocketAddr,
    pub registry: Arc<Registry>,
    pub metrics: Metrics,
    shutdown: CancellationToken,
    tasks: Vec<JoinHandle<anyhow::Result<()>>>,
    drain: Duration,
}

impl RunningServer {
    /// Loads the models and binds both ports; serving runs on spawned tasks.
    pub async fn start(cfg: ServerConfig) -> anyhow::Result<Self> {
        let metrics = Metrics::new();
        let repo = cfg.repository.clone();
        let load = cfg.load;
        let m2 = metrics.clone();
        let routing = cfg.routing.clone();
        let routing_file = cfg.routing_file.clone();
        let registry = tokio::task::spawn_blocking(move || {
            Registry::open(&repo, &load, &m2, routing, routing_file)
        })
        .await?
        .with_context(|| {
            format!(
                "cannot read the model repository {}",
                cfg.repository.display()
            )
        })?;
        if registry.snapshot().is_empty() {
            tracing::warn!(repository = %cfg.repository.display(), "no model loaded: not ready");
        }
        let shutdown = CancellationToken::new();

        let grpc_listener = TcpListener::bind(cfg.grpc_addr)
            .await
            .with_context(|| format!("cannot bind gRPC on {}", cfg.grpc_addr))?;
        let http_listener = TcpListener::bind(cfg.http_addr)
            .await
            .with_context(|| format!("cannot bind HTTP on {}", cfg.http_addr))?;
        let grpc_addr = grpc_listener.local_addr()?;
        let http_addr = http_listener.local_addr()?;

        let (health_reporter, health_service) = tonic_health::server::health_reporter();
        if registry.snapshot().is_empty() {
            health_reporter
                .set_not_serving::<pb::gate_server::GateServer<GateService>>()
                .await;
        } else {
            health_reporter
                .set_serving::<pb::gate_server::GateServer<GateService>>()
                .await;
        }
        let reflection = tonic_reflection::server::Builder::configure()
            .register_encoded_file_descriptor_set(pb::FILE_DESCRIPTOR_SET)
            .register_encoded_file_descriptor_set(tonic_health::pb::FILE_DESCRIPTOR_SET)
            .build_v1()
            .context("cannot build the reflection service")?;
        let facts = ServerFacts {
            grpc_addr,
            http_addr,
            registry: registry.clone(),
        };
        let telemetry =
            crate::telemetry::spawn(&cfg.telemetry, &metrics, facts, shutdown.clone()).await?;
        registry.set_events(std::sync::Arc::new(telemetry.telemetry.downgrade()));
        let mtls = cfg.tls.as_ref().is_some_and(|t| t.client_ca.is_some());
        let device_tokens = match &cfg.device_tokens {
            Some(p) => {
                let t = DeviceTokens::from_file(p)?;
                tracing::info!(devices = t.len(), "device tokens loaded");
                Some(Arc::new(t))
            }
            None => None,
        };
        // The streams hear the drain once health says NOT_SERVING (below): a device that gets its
        // `draining` decision and looks for another box finds this one already out of rotation.
        let streams_drain = CancellationToken::new();
        let controllers = Arc::new(cfg.controller.load()?);
        let gate = GateService::new(
            registry.clone(),
            metrics.clone(),
            cfg.stream,
            streams_drain.clone(),
            telemetry.telemetry,
            mtls,
            device_tokens,
            cfg.admin.clone(),
        )
        .with_controllers(controllers.clone())
        .with_peer_limit(cfg.limits.max_streams_per_peer);
        let serving = Arc::new(ServingState::default());
        // `Gate/Stream` alone gets the limit of a stream's message and a codec that answers an
        // undecodable message instead of failing the stream; `Score` keeps --max-message-bytes.
        let stream_limit: crate::grpc::limit::LimitFn = match cfg.limits.max_stream_message_bytes {
            Some(n) => Arc::new(move || n),
            None => {
                let registry = registry.clone();
                let intake = cfg.stream.intake;
                Arc::new(move || stream_message_limit(&registry, intake))
            }
        };
        tracing::info!(bytes = stream_limit(), "Gate/Stream message limit");
        let gate = crate::grpc::limit::GateRoutes::new(gate, cfg.max_message_bytes, stream_limit);
        let models = pb::models_server::ModelsServer::new(ModelsService {
            registry: registry.clone(),
            auth: cfg.admin.clone(),
            metrics: metrics.clone(),
            controllers: controllers.clone(),
        });
        let limits = cfg.limits;
        let mut builder = limits.grpc_server();
        if let Some(tls) = &cfg.tls {
            builder = builder
                .tls_config(tls.grpc()?.timeout(limits.tls_handshake_timeout))
                .context("the gRPC TLS configuration")?;
        }
        let refusals = metrics.limit_refusals.clone();
        let http_tls = cfg.tls.as_ref().map(TlsFiles::http).transpose()?;
        tracing::info!(
            tls = cfg.tls.is_some(),
            mtls,
            admin_token = cfg.admin.has_token(),
            protect_read = cfg.admin.protect_read,
            "access control"
        );

        // Health follows the serving state: NOT_SERVING while draining, with no model, or while
        // a model's inference keeps panicking; SERVING again once it recovers.
        let health_task = tokio::spawn(health_monitor(
            registry.clone(),
            serving.clone(),
            health_reporter.clone(),
            metrics.clone(),
            shutdown.clone(),
        ));
        let token = shutdown.clone();
        let drain_serving = serving.clone();
        let drain_health = health_reporter.clone();
        // The drain turns health NOT_SERVING (and /ready 503) before the streams get their
        // `draining` decisions and before the listeners stop.
        let stopped = async move {
            token.cancelled().await;
            drain_serving.start_draining();
            drain_health
                .set_not_serving::<pb::gate_server::GateServer<GateService>>()
                .await;
            streams_drain.cancel();
        };
        let grpc_refusals = refusals.clone();
        let grpc = tokio::spawn(async move {
            builder
                .add_service(health_service)
                .add_service(reflection)
                .add_service(gate)
                .add_service(models)
                .serve_with_incoming_shutdown(
                    incoming(
                        grpc_listener,
                        limits.accept(),
                        PeerCounts::default(),
                        grpc_refusals,
                    ),
                    stopped,
                )
                .await
                .context("gRPC server failed")
        });
        let token = shutdown.clone();
        let app = router(HttpState {
            registry: registry.clone(),
            metrics: metrics.clone(),
            feed: telemetry.feed,
            admin: cfg.admin.clone(),
            sse_slots: Arc::new(tokio::sync::Semaphore::new(limits.max_sse_clients)),
            serving: serving.clone(),
            controllers: controllers.clone(),
        });
        let drain = cfg.drain;
        let http = match http_tls {
            None => tokio::spawn(serve_http(
                incoming(
                    http_listener,
                    limits.accept(),
                    PeerCounts::default(),
                    refusals,
                ),
                app,
                limits.http_header_timeout,
                token,
            )),
            Some(tls) => {
                let handle = axum_server::Handle::new();
                let h2 = handle.clone();
                tokio::spawn(async move {
                    token.cancelled().await;
                    h2.graceful_shutdown(Some(drain));
                });
                let std_listener = http_listener.into_std()?;
                let acceptor = axum_server::tls_rustls::RustlsAcceptor::new(
                    axum_server::tls_rustls::RustlsConfig::from_config(tls),
                )
                .handshake_timeout(limits.tls_handshake_timeout);
                let mut server = axum_server::from_tcp(std_listener).acceptor(acceptor);
                server
                    .http_builder()
                    .http1()
                    .timer(hyper_util::rt::TokioTimer::new())
                    .header_read_timeout(limits.http_header_timeout);
                tokio::spawn(async move {
                    server
                        .handle(handle)
                        .serve(app.into_make_service())
                        .await
                        .context("HTTPS server failed")
                })
            }
        };
        let mut tasks = vec![grpc, http, telemetry.task, health_task];
        if let Some(period) = cfg.watch_interval {
            tasks.push(tokio::spawn(watch(
                registry.clone(),
                period,
                shutdown.clone(),
            )));
        }
        Ok(Self {
            grpc_addr,
            http_addr,
            registry,
            metrics,
            shutdown,
            tasks,
            drain,
        })
    }

    /// The token that stops the server; cancel it to begin the drain.
    pub fn shutdown_token(&self) -> CancellationToken {
        self.shutdown.clone()
    }

    /// Waits until the shutdown token fires and both servers have stopped, at most the drain
    /// period after the token fired.
    pub async fn wait(self) -> anyhow::Result<()> {
        self.shutdown.cancelled().await;
        let drain = self.drain;
        let all = futures::future::join_all(self.tasks);
        match tokio::time::timeout(drain, all).await {
            Ok(results) => {
                for r in results {
                    r??;
                }
                Ok(())
            }
            Err(_) => {
                tracing::warn!(?drain, "drain period over; closing remaining connections");
                Ok(())
            }
        }
    }

    /// Begins shutdown and waits for the drain.
    pub async fn stop(self) -> anyhow::Result<()> {
        self.shutdown.cancel();
        self.wait().await
    }
}

/// The plain HTTP port: each connection served by hyper with an HTTP/1 header timeout (a client
/// that sends its headers a byte at a time is closed after `header_timeout`; `axum::serve` sets
/// no timer, so it had none), until `shutdown`, when every connection is asked to close.
async fn serve_http(
    connections: impl futures::Stream<Item = std::io::Result<crate::incoming::Counted>> + Send,
    app: axum::Router,
    header_timeout: Duration,
    shutdown: CancellationToken,
) -> anyhow::Result<()> {
    use futures::StreamExt;
    let connections = connections.take_until(shutdown.clone().cancelled_owned());
    tokio::pin!(connections);
    while let Some(io) = connections.next().await {
        let Ok(io) = io else { continue };
        let service = hyper_util::service::TowerToHyperService::new(app.clone());
        let shutdown = shutdown.clone();
        tokio::spawn(async move {
            let mut builder =
                hyper_util::server::conn::auto::Builder::new(hyper_util::rt::TokioExecutor::new());
            builder
                .http1()
                .timer(hyper_util::rt::TokioTimer::new())
                .header_read_timeout(header_timeout);
            builder.http2().timer(hyper_util::rt::TokioTimer::new());
            let conn =
                builder.serve_connection_with_upgrades(hyper_util::rt::TokioIo::new(io), service);
            tokio::pin!(conn);
            tokio::select! {
                r = conn.as_mut() => {
                    if let Err(e) = r {
                        tracing::debug!(%e, "HTTP connection ended");
                    }
                }
                () = shutdown.cancelled() => {
                    conn.as_mut().graceful_shutdown();
                    let _ = conn.await;
                }
            }
        });
    }
    Ok(())
}

/// Keeps the gRPC health service in step with [`ServingState::check`], and samples the runtime's
/// task count.
async fn health_monitor(
    registry: Arc<Registry>,
    serving: Arc<ServingState>,
    reporter: tonic_health::server::HealthReporter,
    metrics: Metrics,
    shutdown: CancellationToken,
) -> anyhow::Result<()> {
    let runtime = tokio::runtime::Handle::current().metrics();
    let mut tick = tokio::time::interval(Duration::from_millis(250));
    tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    let mut last: Option<bool> = None;
    loop {
        tokio::select! {
            () = shutdown.cancelled() => return Ok(()),
            _ = tick.tick() => {}
        }
        metrics
            .alive_tasks
            .set(i64::try_from(runtime.num_alive_tasks()).unwrap_or(i64::MAX));
        let verdict = serving.check(&registry);
        let up = verdict.is_ok();
        if last != Some(up) {
            if up {
                reporter
                    .set_serving::<pb::gate_server::GateServer<GateService>>()
                    .await;
            } else {
                reporter
                    .set_not_serving::<pb::gate_server::GateServer<GateService>>()
                    .await;
            }
            if last.is_some() {
                match &verdict {
                    Ok(()) => tracing::info!("health: SERVING"),
                    Err(why) => tracing::warn!(%why, "health: NOT_SERVING"),
                }
            }
            last = Some(up);
        }
    }
}

/// The repository watch: every `period`, new version directories are validated and loaded and
/// the version policies applied (see [`Registry::scan`]).
async fn watch(
    registry: Arc<Registry>,
    period: Duration,
    shutdown: CancellationToken,
) -> anyhow::Result<()> {
    let mut tick = tokio::time::interval(period);
    tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    tick.tick().await;
    loop {
        tokio::select! {
            () = shutdown.cancelled() => return Ok(()),
            _ = tick.tick() => {}
        }
        let reg = registry.clone();
        match tokio::task::spawn_blocking(move || reg.scan()).await? {
            Ok(report) if !report.is_empty() => {
                tracing::info!(loaded = ?report.loaded, unloaded = ?report.unloaded, refused = report.refused.len(), "repository watch")
            }
            Ok(_) => {}
            Err(e) => tracing::warn!(%e, "repository watch cannot read the repository"),
        }
    }
}

/// Resolves when SIGINT or SIGTERM arrives.
pub async fn shutdown_signal() {
    let ctrl_c = tokio::signal::ctrl_c();
    #[cfg(unix)]
    {
        let mut term =
            match tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()) {
                Ok(s) => s,
                Err(e) => {
                    tracing::error!(%e, "cannot listen for SIGTERM");
                    let _ = ctrl_c.await;
                    return;
                }
            };
        tokio::select! {
            _ = ctrl_c => {}
            _ = term.recv() => {}
        }
    }
    #[cfg(not(unix))]
    {
        let _ = ctrl_c.await;
    }
}
