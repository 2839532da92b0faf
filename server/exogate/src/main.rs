//! `exogate`: serve the gate, or evaluate models offline. (The benchmark and the demo, which drive
//! a server as its users do, are `exogate-lab`, in `clients/lab`.)

use std::net::SocketAddr;
use std::path::PathBuf;
use std::sync::Arc;
use std::time::Duration;

use anyhow::Context;
use clap::{Args, Parser, Subcommand};
use exogate::grpc::StreamConfig;
use exogate::server::{RunningServer, ServerConfig, shutdown_signal};
use exogate_core::batcher::BatchConfig;
use exogate_core::registry::{LoadOptions, default_repository};
use exogate_eval::{EvalConfig, evaluate, markdown};
use exogate_gate::gate::GateOverrides;
use exogate_ort::{OrtBackends, SessionConfig};
use tracing_subscriber::EnvFilter;

/// exogate: the uncertainty gate for exoskeleton fleets.
#[derive(Debug, Parser)]
#[command(version, about)]
struct Cli {
    /// Path to libonnxruntime.so.1.31.1 (default: discovered in the project's .venv).
    #[arg(long, env = "ORT_DYLIB_PATH", global = true)]
    ort_dylib: Option<PathBuf>,
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Serve the gate over gRPC, with health, metrics and the model list over HTTP.
    Serve(Box<ServeArgs>),
    /// Evaluate models offline on a labelled dataset (the paper's Table I).
    Eval(Box<EvalArgs>),
}

#[derive(Debug, Args)]
struct ServeArgs {
    /// Model repository: <repository>/<model-name>/<version>/ (default: models/repository of the current directory or its nearest parent that has one).
    #[arg(long, env = "EXOGATE_REPOSITORY", default_value_os_t = default_repository())]
    repository: PathBuf,
    /// gRPC listen address (port 0 picks a free port).
    #[arg(long, env = "EXOGATE_GRPC_ADDR", default_value = "127.0.0.1:50051")]
    grpc_addr: SocketAddr,
    /// HTTP listen address for /live, /ready, /metrics, /v1/models and the dashboard (/,
    /// /v1/events) (port 0 picks a free port).
    #[arg(long, env = "EXOGATE_HTTP_ADDR", default_value = "127.0.0.1:8080")]
    http_addr: SocketAddr,
    /// Most windows in one inference call.
    #[arg(long, env = "EXOGATE_MAX_BATCH", default_value_t = 64)]
    max_batch: usize,
    /// Longest wait for more incremental advances before a batched step, in microseconds, taken
    /// only when the recent arrival rate brings at least two more within it (at light load a step
    /// runs at once; 0: never wait, run with what is queued).
    #[arg(long, env = "EXOGATE_MAX_WAIT_US", default_value_t = 500)]
    max_wait_us: u64,
    /// Longest wait for more whole windows before a full-window inference call, in microseconds
    /// (0: run at once with what is queued; windows that queue during a call form the next batch).
    #[arg(long, env = "EXOGATE_WINDOW_MAX_WAIT_US", default_value_t = 0)]
    window_max_wait_us: u64,
    /// Threads of the async runtime (gRPC, HTTP, stream gates); inference runs on threads of its
    /// own, one per model version. Default: one per core.
    #[arg(long, env = "EXOGATE_WORKER_THREADS")]
    worker_threads: Option<usize>,
    /// ONNX Runtime intra-op threads per model.
    #[arg(long, env = "EXOGATE_INTRA_THREADS", default_value_t = 1)]
    intra_threads: usize,
    /// Decision deadline in milliseconds (default: one control period, hop / sample rate, at
    /// most --deadline-ceiling-samples sample periods).
    #[arg(long, env = "EXOGATE_DEADLINE_MS")]
    deadline_ms: Option<f64>,
    /// Without --deadline-ms, the most sample periods a stream's deadline may be, whatever its
    /// hop: a stream at a hop of a whole window still gets results no older than this.
    #[arg(long, env = "EXOGATE_DEADLINE_CEILING_SAMPLES", default_value_t = exogate_core::session::DEADLINE_CEILING_SAMPLES)]
    deadline_ceiling_samples: usize,
    /// Seconds a stream may send less than a tenth of its sample rate's worth before it is
    /// ended (a disengaging last word, then DEADLINE_EXCEEDED), freeing its slot and its device
    /// id (0: never).
    #[arg(long, env = "EXOGATE_IDLE_TIMEOUT_S", default_value_t = exogate_core::session::IDLE_TIMEOUT.as_secs_f64())]
    idle_timeout_s: f64,
    /// Without device tokens or mTLS, milliseconds a device id's stream must have sent no
    /// sample before a newer stream under the same id may take it over (until then the newer
    /// one is refused ALREADY_EXISTS). With tokens or mTLS the device's own newer stream takes
    /// over at once.
    #[arg(long, env = "EXOGATE_SUPERSEDE_GRACE_MS", default_value_t = exogate::grpc::SUPERSEDE_GRACE.as_millis() as u64)]
    supersede_grace_ms: u64,
    /// Seconds the score must stay in distribution before the gate re-engages, for every model
    /// (default: each bundle's `decision.hold_s`, else 0.5).
    #[arg(long, env = "EXOGATE_HOLD_S", value_parser = parse_seconds)]
    hold_s: Option<f64>,
    /// Seconds over which the torque scale ramps from 0 to 1 after re-engagement, for every
    /// model (default: each bundle's `decision.ramp_s`, else 0.5).
    #[arg(long, env = "EXOGATE_RAMP_S", value_parser = parse_seconds)]
    ramp_s: Option<f64>,
    /// Score every window through ONNX Runtime, even for models that can run incrementally.
    #[arg(long, env = "EXOGATE_FULL_WINDOW")]
    full_window: bool,
    /// Largest gRPC message in bytes.
    #[arg(long, env = "EXOGATE_MAX_MESSAGE_BYTES", default_value_t = 4 << 20)]
    max_message_bytes: usize,
    /// Most samples in one Frames message.
    #[arg(long, env = "EXOGATE_MAX_FRAME_SAMPLES", default_value_t = 4096)]
    max_frame_samples: usize,
    /// Samples a stream may send ahead of real time, in seconds of its sample rate, on top of one
    /// window: past it frames are refused (reason overload), not queued. `inf` turns the check
    /// off (replaying recordings faster than real time).
    #[arg(long, env = "EXOGATE_BURST_S", default_value_t = 0.5)]
    burst_s: f64,
    /// Windows of one stream in flight at once (its share of the inference queue).
    #[arg(long, env = "EXOGATE_MAX_IN_FLIGHT", default_value_t = 16)]
    max_in_flight: usize,
    /// Seconds a new stream has to send its Open message.
    #[arg(long, env = "EXOGATE_OPEN_TIMEOUT_S", default_value_t = 5.0)]
    open_timeout_s: f64,
    /// Open gate streams at once, over all connections (RESOURCE_EXHAUSTED past it).
    #[arg(long, env = "EXOGATE_MAX_STREAMS", default_value_t = 2048)]
    max_streams: usize,
    /// HTTP/2 streams one gRPC connection may have open at once.
    #[arg(long, env = "EXOGATE_MAX_STREAMS_PER_CONNECTION", default_value_t = 64)]
    max_streams_per_connection: u32,
    /// Seconds between HTTP/2 keepalive PINGs on gRPC connections; a PING unanswered for
    /// --http2-keepalive-timeout-s closes the connection and its streams.
    #[arg(long, env = "EXOGATE_HTTP2_KEEPALIVE_S", default_value_t = 10.0)]
    http2_keepalive_s: f64,
    #[arg(
        long,
        env = "EXOGATE_HTTP2_KEEPALIVE_TIMEOUT_S",
        default_value_t = 10.0
    )]
    http2_keepalive_timeout_s: f64,
    /// TCP keepalive idle time on gRPC connections, in seconds.
    #[arg(long, env = "EXOGATE_TCP_KEEPALIVE_S", default_value_t = 30.0)]
    tcp_keepalive_s: f64,
    /// Dashboard event streams (/v1/events) open at once.
    #[arg(long, env = "EXOGATE_MAX_SSE_CLIENTS", default_value_t = 32)]
    max_sse_clients: usize,
    /// Connections open at once on each port, over all peers (past it a connection is closed at
    /// once).
    #[arg(long, env = "EXOGATE_MAX_CONNECTIONS", default_value_t = 4096)]
    max_connections: usize,
    /// Connections open at once on each port from one peer address (a fleet behind one gateway
    /// shares its address: size this to the fleet).
    #[arg(long, env = "EXOGATE_MAX_CONNECTIONS_PER_PEER", default_value_t = 512)]
    max_connections_per_peer: usize,
    /// Gate streams open at once from one peer address (RESOURCE_EXHAUSTED past it).
    #[arg(long, env = "EXOGATE_MAX_STREAMS_PER_PEER", default_value_t = 1024)]
    max_streams_per_peer: usize,
    /// Largest Gate/Stream message in bytes (OUT_OF_RANGE past it, after a disengaging last
    /// word). 0: the most samples the intake takes at once (a window and the burst, at most
    /// --max-frame-samples) of the largest loaded model. --max-message-bytes stays the limit
    /// of every other call (Gate/Score's windows).
    #[arg(long, env = "EXOGATE_MAX_STREAM_MESSAGE_BYTES", default_value_t = 0)]
    max_stream_message_bytes: usize,
    /// HTTP/2 flow-control window of one stream, in bytes: what a client may send that the
    /// server has not read yet.
    #[arg(long, env = "EXOGATE_HTTP2_STREAM_WINDOW", default_value_t = 256 << 10)]
    http2_stream_window: u32,
    /// HTTP/2 flow-control window of one connection, in bytes (a peer's unread bytes are at
    /// most its connections times this).
    #[arg(long, env = "EXOGATE_HTTP2_CONNECTION_WINDOW", default_value_t = 1 << 20)]
    http2_connection_window: u32,
    /// HTTP/2 streams a client may reset before the server accepts them, pending at once,
    /// before its connection is closed (the rapid-reset attack).
    #[arg(long, env = "EXOGATE_HTTP2_MAX_PENDING_RESETS", default_value_t = 20)]
    http2_max_pending_resets: usize,
    /// HTTP/2 streams the server may reset for a client's protocol errors before it closes the
    /// connection.
    #[arg(long, env = "EXOGATE_HTTP2_MAX_LOCAL_RESETS", default_value_t = 1024)]
    http2_max_local_resets: usize,
    /// Seconds a TLS handshake may take, on both ports (and, in plaintext, the time from a
    /// connection's accept to its first byte).
    #[arg(long, env = "EXOGATE_TLS_HANDSHAKE_TIMEOUT_S", default_value_t = 5.0)]
    tls_handshake_timeout_s: f64,
    /// Seconds an HTTP/1 request's headers may take on the HTTP port.
    #[arg(long, env = "EXOGATE_HTTP_HEADER_TIMEOUT_S", default_value_t = 10.0)]
    http_header_timeout_s: f64,
    /// Gate/Score calls served at once (RESOURCE_EXHAUSTED past it).
    #[arg(long, env = "EXOGATE_SCORE_CONCURRENCY", default_value_t = 2)]
    score_concurrency: usize,
    /// Most windows in one Gate/Score call.
    #[arg(long, env = "EXOGATE_SCORE_MAX_WINDOWS", default_value_t = 4096)]
    score_max_windows: usize,
    /// Per-device tokens: lines `<device_id> <sha256 hex of the token>`; every stream must then
    /// send its device's token as metadata x-exogate-device-token.
    #[arg(long, env = "EXOGATE_DEVICE_TOKENS")]
    device_tokens: Option<PathBuf>,
    /// The base controller's gait-phase model (a bundle written by `exogate-train fit-phase`).
    /// Default: <repository>/../controller/phase/<newest version>, when there is one.
    #[arg(long, env = "EXOGATE_PHASE_MODEL")]
    phase_model: Option<PathBuf>,
    /// Torque profiles, one user's assistance each: <profiles>/<name>/<version>.json (body mass,
    /// peak N·m/kg, the Zhang et al. 2017 curve's peak, rise and fall times, leg scales, rise
    /// rate, device cap, largest phase spread, stride period range, the device ids that may
    /// open it). A stream names one in `Open.profile`. Default: <repository>/../profiles, when
    /// it exists.
    #[arg(long, env = "EXOGATE_PROFILES")]
    profiles: Option<PathBuf>,
    /// No command ever exceeds this torque (N·m), whatever a profile says.
    #[arg(long, env = "EXOGATE_MAX_TORQUE_NM", default_value_t = 30.0)]
    max_torque_nm: f64,
    /// Serve the gate alone: no phase model, no profiles (streams that name a profile are refused).
    #[arg(long, env = "EXOGATE_NO_CONTROLLER")]
    no_controller: bool,
    /// Seconds open streams get to drain on shutdown.
    #[arg(long, env = "EXOGATE_DRAIN_S", default_value_t = 5.0)]
    drain_s: f64,
    /// Zenoh configuration file (JSON5). Default: the built-in deploy/zenoh/exogate.json5 (peer,
    /// no scouting, listening on tcp/127.0.0.1:7447).
    #[arg(long, env = "EXOGATE_ZENOH_CONFIG")]
    zenoh_config: Option<PathBuf>,
    /// Do not open a Zenoh session (the dashboard and metrics still work).
    #[arg(long, env = "EXOGATE_NO_ZENOH")]
    no_zenoh: bool,
    /// Let the Zenoh configuration enable multicast scouting (otherwise always turned off).
    #[arg(long, env = "EXOGATE_ZENOH_MULTICAST")]
    zenoh_multicast: bool,
    /// This server's name in the Zenoh key expressions (exogate/<server-id>/...).
    #[arg(long, env = "EXOGATE_SERVER_ID", default_value = "exogate")]
    server_id: String,
    /// Encoding of the decisions on Zenoh: json or protobuf (exogate.v1.Decision).
    #[arg(long, env = "EXOGATE_DECISION_ENCODING", default_value = "json")]
    decision_encoding: exogate::telemetry::DecisionEncoding,
    /// Fleet view on the dashboard: also subscribe to the other servers' decisions and stats on
    /// the Zenoh bus (exogate/*/decision/**, exogate/*/stats) and show every box's devices.
    #[arg(long, env = "EXOGATE_DASHBOARD_FLEET", conflicts_with = "no_zenoh")]
    dashboard_fleet: bool,
    /// Capacity of the telemetry queue; past it, telemetry drops (the gate never waits).
    #[arg(long, env = "EXOGATE_TELEMETRY_QUEUE", default_value_t = 8192)]
    telemetry_queue: usize,
    /// Routing config (TOML: groups with primaries and shadows, version policies); reloaded on
    /// SIGHUP and by `POST /v1/routing/reload`. See deploy/routing/default.toml.
    #[arg(long, env = "EXOGATE_ROUTING")]
    routing: Option<PathBuf>,
    /// File holding the admin bearer token (Models service, /v1/ writes). Without a token the
    /// admin writes are refused.
    #[arg(long, env = "EXOGATE_ADMIN_TOKEN_FILE")]
    admin_token_file: Option<PathBuf>,
    /// Require the admin token for the read endpoints too (/metrics, /v1/ reads, dashboard,
    /// Models.List/Get); /live and /ready stay open.
    #[arg(long, env = "EXOGATE_PROTECT_READ")]
    protect_read: bool,
    /// TLS certificate chain (PEM) for the gRPC and HTTP ports.
    #[arg(long, env = "EXOGATE_TLS_CERT", requires = "tls_key")]
    tls_cert: Option<PathBuf>,
    /// TLS private key (PEM).
    #[arg(long, env = "EXOGATE_TLS_KEY", requires = "tls_cert")]
    tls_key: Option<PathBuf>,
    /// CA bundle (PEM) for client certificates: turns on mTLS for gRPC; a stream's device id must
    /// match its certificate's common name or a subject alternative name.
    #[arg(long, env = "EXOGATE_TLS_CLIENT_CA", requires = "tls_cert")]
    tls_client_ca: Option<PathBuf>,
    /// Seconds between scans of the repository for new or removed versions (0: no watch).
    #[arg(long, env = "EXOGATE_WATCH_INTERVAL_S", default_value_t = 5.0)]
    watch_interval_s: f64,
    /// Budget of a shadow window in milliseconds, past which it is skipped (default: the
    /// shadow's own period).
    #[arg(long, env = "EXOGATE_SHADOW_BUDGET_MS")]
    shadow_budget_ms: Option<f64>,
}

#[derive(Debug, Args)]
struct EvalArgs {
    /// Model repository (default: models/repository of the current directory or its nearest parent that has one).
    #[arg(long, default_value_os_t = default_repository())]
    repository: PathBuf,
    /// Labelled dataset directory (index.json + trials).
    #[arg(long)]
    data: PathBuf,
    /// Only these models (repeatable; default: every model, its default version).
    #[arg(long = "model")]
    models: Vec<String>,
    /// Samples between evaluated windows (default: the convention's 10 samples at 175 Hz, in
    /// seconds at the dataset's rate: 10 / 175 s, at least 1 sample).
    #[arg(long)]
    hop: Option<usize>,
    /// Windows per inference call.
    #[arg(long, default_value_t = 64)]
    batch: usize,
    /// ONNX Runtime intra-op threads.
    #[arg(long, default_value_t = 2)]
    intra_threads: usize,
    /// Write the full report as JSON here.
    #[arg(long)]
    json: Option<PathBuf>,
    /// Write the report as a markdown document (the tables, the dataset, the command) here.
    #[arg(long)]
    markdown: Option<PathBuf>,
    /// The base controller's phase model, run beside every model (default:
    /// <repository>/../controller/phase/<newest version>, when there is one).
    #[arg(long)]
    phase_model: Option<PathBuf>,
    /// The torque profile the controller evaluates with (default:
    /// <repository>/../profiles/reference/1.json).
    #[arg(long)]
    profile: Option<PathBuf>,
    /// The server's torque ceiling the commands are held to (N·m).
    #[arg(long, default_value_t = 30.0)]
    max_torque_nm: f64,
    /// Evaluate the gate alone (no phase, no torque figures).
    #[arg(long)]
    no_controller: bool,
}

fn main() -> anyhow::Result<()> {
    let cli = Cli::parse();
    let filter = "info,ort=warn";
    tracing_subscriber::fmt()
        .with_env_filter(
            EnvFilter::try_from_default_env().unwrap_or_else(|_| EnvFilter::new(filter)),
        )
        .with_writer(std::io::stderr)
        // Colours only on a terminal: a log file or the journal gets plain text.
        .with_ansi(std::io::IsTerminal::is_terminal(&std::io::stderr()))
        .init();
    let lib = exogate_ort::init_default(cli.ort_dylib.as_deref())?;
    tracing::info!(path = %lib.display(), "ONNX Runtime loaded");
    match cli.command {
        Command::Serve(a) => serve(*a),
        Command::Eval(a) => eval(*a),
    }
}

/// A positive, finite number of seconds from a flag.
fn seconds(flag: &str, v: f64) -> anyhow::Result<Duration> {
    anyhow::ensure!(
        v.is_finite() && v > 0.0 && v < 1e9,
        "{flag} must be a positive number of seconds, not {v}"
    );
    Ok(Duration::from_secs_f64(v))
}

/// A positive, finite number of milliseconds from a flag.
fn millis(flag: &str, v: f64) -> anyhow::Result<Duration> {
    anyhow::ensure!(
        v.is_finite() && v > 0.0 && v < 1e12,
        "{flag} must be a positive number of milliseconds, not {v}"
    );
    Ok(Duration::from_secs_f64(v / 1000.0))
}

/// An optional flag of milliseconds ([`millis`] when given).
fn optional_millis(flag: &str, v: Option<f64>) -> anyhow::Result<Option<Duration>> {
    v.map(|ms| millis(flag, ms)).transpose()
}

/// A count from a flag that must be at least 1.
fn at_least_one(flag: &str, n: usize) -> anyhow::Result<usize> {
    anyhow::ensure!(n >= 1, "{flag} must be at least 1");
    Ok(n)
}

/// Seconds from a flag where 0 turns the feature off.
fn seconds_or_off(flag: &str, v: f64) -> anyhow::Result<Option<Duration>> {
    if v == 0.0 {
        return Ok(None);
    }
    seconds(flag, v).map(Some)
}

fn serve(a: ServeArgs) -> anyhow::Result<()> {
    anyhow::ensure!(
        a.burst_s >= 0.0,
        "--burst-s must be >= 0 (inf: no real-time check)"
    );
    anyhow::ensure!(
        a.deadline_ceiling_samples >= 1,
        "--deadline-ceiling-samples must be at least 1"
    );
    at_least_one("--max-streams", a.max_streams)?;
    let telemetry = telemetry_config(&a)?;
    let routing = match &a.routing {
        Some(p) => exogate_core::routing::RoutingConfig::from_file(p)?,
        None => exogate_core::routing::RoutingConfig::default(),
    };
    let token = match (
        &a.admin_token_file,
        std::env::var("EXOGATE_ADMIN_TOKEN").ok(),
    ) {
        (Some(p), _) => Some(
            std::fs::read_to_string(p)
                .with_context(|| format!("cannot read the admin token file {}", p.display()))?,
        ),
        (None, Some(t)) => Some(t),
        (None, None) => None,
    };
    let admin = exogate::auth::AdminAuth::new(token, a.protect_read)?;
    let tls = match (&a.tls_cert, &a.tls_key) {
        (Some(cert), Some(key)) => Some(exogate::tls::TlsFiles {
            cert: cert.clone(),
            key: key.clone(),
            client_ca: a.tls_client_ca.clone(),
        }),
        _ => None,
    };
    let watch_interval = seconds_or_off("--watch-interval-s", a.watch_interval_s)?;
    let controller = controller_setup(&a)?;
    let cfg = ServerConfig {
        repository: a.repository,
        grpc_addr: a.grpc_addr,
        http_addr: a.http_addr,
        load: LoadOptions {
            backends: Arc::new(OrtBackends {
                session: SessionConfig {
                    intra_threads: a.intra_threads,
                },
            }),
            batch: BatchConfig {
                max_batch: a.max_batch,
                max_wait: Duration::from_micros(a.max_wait_us),
                window_max_wait: Duration::from_micros(a.window_max_wait_us),
                ..BatchConfig::default()
            },
        },
        stream: StreamConfig {
            gate: GateOverrides {
                hold_s: a.hold_s,
                ramp_s: a.ramp_s,
            },
            deadline: optional_millis("--deadline-ms", a.deadline_ms)?,
            deadline_ceiling_samples: a.deadline_ceiling_samples,
            idle_timeout: seconds_or_off("--idle-timeout-s", a.idle_timeout_s)?,
            supersede_grace: Duration::from_millis(a.supersede_grace_ms),
            intake: exogate_gate::intake::IntakeLimits {
                max_frame_samples: a.max_frame_samples,
                burst_s: a.burst_s.is_finite().then_some(a.burst_s),
            },
            max_in_flight: a.max_in_flight.max(1),
            open_timeout: seconds("--open-timeout-s", a.open_timeout_s)?,
            max_streams: a.max_streams,
            score: exogate::grpc::ScoreLimits {
                concurrency: a.score_concurrency,
                max_windows: a.score_max_windows,
                ..Default::default()
            },
            incremental: !a.full_window,
            shadow_budget: optional_millis("--shadow-budget-ms", a.shadow_budget_ms)?,
        },
        max_message_bytes: a.max_message_bytes,
        drain: seconds("--drain-s", a.drain_s)?,
        telemetry,
        routing,
        routing_file: a.routing.clone(),
        admin,
        tls,
        watch_interval,
        device_tokens: a.device_tokens.clone(),
        limits: exogate::server::ConnectionLimits {
            max_streams_per_connection: a.max_streams_per_connection.max(1),
            http2_keepalive_interval: seconds("--http2-keepalive-s", a.http2_keepalive_s)?,
            http2_keepalive_timeout: seconds(
                "--http2-keepalive-timeout-s",
                a.http2_keepalive_timeout_s,
            )?,
            tcp_keepalive: seconds("--tcp-keepalive-s", a.tcp_keepalive_s)?,
            max_sse_clients: a.max_sse_clients,
            max_connections: at_least_one("--max-connections", a.max_connections)?,
            max_connections_per_peer: at_least_one(
                "--max-connections-per-peer",
                a.max_connections_per_peer,
            )?,
            max_streams_per_peer: at_least_one("--max-streams-per-peer", a.max_streams_per_peer)?,
            http2_stream_window: a.http2_stream_window.max(65_535),
            http2_connection_window: a.http2_connection_window.max(65_535),
            http2_max_pending_reset_streams: a.http2_max_pending_resets,
            http2_max_local_reset_streams: a.http2_max_local_resets,
            tls_handshake_timeout: seconds("--tls-handshake-timeout-s", a.tls_handshake_timeout_s)?,
            http_header_timeout: seconds("--http-header-timeout-s", a.http_header_timeout_s)?,
            max_stream_message_bytes: (a.max_stream_message_bytes > 0)
                .then_some(a.max_stream_message_bytes),
        },
        controller,
    };
    let mut rt = tokio::runtime::Builder::new_multi_thread();
    if let Some(n) = a.worker_threads {
        anyhow::ensure!(n >= 1, "--worker-threads must be at least 1");
        rt.worker_threads(n);
    }
    let rt = rt
        .enable_all()
        .build()
        .context("cannot start the async runtime")?;
    rt.block_on(async move {
        let server = RunningServer::start(cfg).await?;
        println!("grpc listening on {}", server.grpc_addr);
        println!("http listening on {}", server.http_addr);
        let snapshot = server.registry.snapshot();
        for info in snapshot.infos() {
            println!(
                "model {} v{}{} ({}, {}) ready",
                info.name,
                info.version,
                if info.default { " (default)" } else { "" },
                info.architecture,
                info.mode
            );
        }
        for r in &snapshot.refused {
            println!("refused {}: {}", r.path.display(), r.reason);
        }
        for name in snapshot.groups.keys() {
            println!("routing group {name}");
        }
        #[cfg(unix)]
        {
            let registry = server.registry.clone();
            let mut hup = tokio::signal::unix::signal(tokio::signal::unix::SignalKind::hangup())
                .context("cannot listen for SIGHUP")?;
            tokio::spawn(async move {
                while hup.recv().await.is_some() {
                    let reg = registry.clone();
                    match tokio::task::spawn_blocking(move || reg.reload_routing()).await {
                        Ok(Ok(_)) => tracing::info!("SIGHUP: routing reloaded"),
                        Ok(Err(e)) => tracing::error!(%e, "SIGHUP: routing not reloaded"),
                        Err(e) => tracing::error!(%e, "SIGHUP: reload task failed"),
                    }
                }
            });
        }
        let token = server.shutdown_token();
        tokio::spawn(async move {
            shutdown_signal().await;
            tracing::info!("shutdown signal: draining streams");
            token.cancel();
        });
        server.wait().await
    })
}

fn telemetry_config(a: &ServeArgs) -> anyhow::Result<exogate::telemetry::TelemetryConfig> {
    use exogate::telemetry::{DEFAULT_ZENOH_CONFIG, TelemetryConfig, zenoh_config};
    let zenoh = if a.no_zenoh {
        None
    } else {
        let text = match &a.zenoh_config {
            Some(p) => std::fs::read_to_string(p)
                .with_context(|| format!("cannot read the Zenoh configuration {}", p.display()))?,
            None => DEFAULT_ZENOH_CONFIG.to_string(),
        };
        Some(zenoh_config(&text, a.zenoh_multicast)?)
    };
    Ok(TelemetryConfig {
        zenoh,
        zenoh_required: a.zenoh_config.is_some(),
        server_id: a.server_id.clone(),
        queue: a.telemetry_queue,
        encoding: a.decision_encoding,
        fleet: a.dashboard_fleet,
        ..TelemetryConfig::default()
    })
}

fn eval(a: EvalArgs) -> anyhow::Result<()> {
    let hop = match a.hop {
        Some(h) => h.max(1),
        None => exogate_eval::default_hop(exo_data::Dataset::open(&a.data)?.index.sample_rate_hz),
    };
    let controller = eval_controller(&a)?;
    let cfg = EvalConfig {
        repository: a.repository,
        data: a.data,
        models: a.models,
        hop,
        batch: a.batch,
        session: SessionConfig {
            intra_threads: a.intra_threads,
        },
        controller,
    };
    let report = evaluate(&cfg)?;
    let tables = markdown(&report);
    print!("{tables}");
    if let Some(path) = a.markdown {
        let command: Vec<String> = std::env::args().collect();
        let doc = exogate_eval::document(&report, &tables, &command.join(" "));
        std::fs::write(&path, doc).with_context(|| format!("cannot write {}", path.display()))?;
    }
    if let Some(path) = a.json {
        std::fs::write(&path, serde_json::to_string_pretty(&report)?)
            .with_context(|| format!("cannot write {}", path.display()))?;
    }
    Ok(())
}

/// The controller `exogate eval` runs: the flags, or what lies beside the repository.
fn eval_controller(a: &EvalArgs) -> anyhow::Result<Option<exogate_eval::EvalController>> {
    if a.no_controller {
        return Ok(None);
    }
    let config = controller_config(a.max_torque_nm)?;
    let phase = a
        .phase_model
        .clone()
        .or(exogate::server::ControllerSetup::beside(&a.repository).phase_model);
    let profile = a.profile.clone().or_else(|| {
        let p = a.repository.parent()?.join("profiles/reference/1.json");
        p.is_file().then_some(p)
    });
    match (phase, profile) {
        (Some(phase), Some(profile)) => Ok(Some(exogate_eval::EvalController::load(
            &phase, &profile, config,
        )?)),
        (None, _) if a.phase_model.is_none() && a.profile.is_none() => Ok(None),
        (None, _) => anyhow::bail!("--profile needs a phase model (--phase-model)"),
        (Some(_), None) => anyhow::bail!("no profile: name one with --profile"),
    }
}

/// A duration in seconds: finite and not negative.
fn parse_seconds(s: &str) -> Result<f64, String> {
    let v: f64 = s
        .parse()
        .map_err(|e| format!("{s:?} is not a number: {e}"))?;
    if v.is_finite() && v >= 0.0 {
        Ok(v)
    } else {
        Err(format!("{v} s is not a duration (finite, >= 0)"))
    }
}

/// The controller's parts: the flags, or what lies beside the repository.
fn controller_setup(a: &ServeArgs) -> anyhow::Result<exogate::server::ControllerSetup> {
    let config = controller_config(a.max_torque_nm)?;
    if a.no_controller {
        return Ok(exogate::server::ControllerSetup::default());
    }
    let found = exogate::server::ControllerSetup::beside(&a.repository);
    let phase_model = a.phase_model.clone().or(found.phase_model);
    let profiles = a.profiles.clone().or_else(|| {
        let dir = a.repository.parent()?.join("profiles");
        dir.is_dir().then_some(dir)
    });
    Ok(exogate::server::ControllerSetup {
        // Profiles without a phase model beside them (a repository with no controller) are
        // not an error when found by default; named on the command line they are.
        profiles: if phase_model.is_some() || a.profiles.is_some() {
            profiles
        } else {
            None
        },
        phase_model,
        config,
    })
}

/// The controller's limits from `--max-torque-nm` (serve and eval).
fn controller_config(max_torque_nm: f64) -> anyhow::Result<exogate_control::ControllerConfig> {
    anyhow::ensure!(
        max_torque_nm.is_finite() && max_torque_nm >= 0.0,
        "--max-torque-nm must be a finite number >= 0, not {max_torque_nm}"
    );
    Ok(exogate_control::ControllerConfig {
        max_torque_nm,
        ..Default::default()
    })
}
