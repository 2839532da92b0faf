//! `exogate-lab demo`: the server in-process on the bundled models (loopback), and a small simulated
//! fleet running the outdoor course against it in real time (`exo_sim::fleet`, through the real
//! client library). The terminal shows, per device, the current activity, score, decision and
//! torque scale, with the dashboard's URL; at the end (Ctrl-C or `--duration`) the fleet report
//! (the paper's Tables II and III for this run, latency, deadline misses) is printed.

use std::net::SocketAddr;
use std::path::PathBuf;
use std::time::Duration;

use anyhow::{Context, bail};
use clap::Args;
use exo_sim::fleet::{self, FleetConfig, FleetReport, Pacing, View};
use exogate_ort::{OrtBackends, SessionConfig};
use tokio_util::sync::CancellationToken;

use exogate::grpc::StreamConfig;
use exogate::server::{RunningServer, ServerConfig, shutdown_signal};
use exogate::telemetry::TelemetryConfig;
use exogate_core::registry::{LoadOptions, default_repository};

/// `exogate-lab demo` options.
#[derive(Debug, Clone, Args)]
pub struct DemoArgs {
    /// Model repository (default: the bundled models/repository of the current directory or its nearest parent that has one).
    #[arg(long, env = "EXOGATE_REPOSITORY", default_value_os_t = default_repository())]
    pub repository: PathBuf,
    /// gRPC listen address, loopback only (port 0 picks a free port).
    #[arg(long, default_value = "127.0.0.1:50051")]
    pub grpc_addr: SocketAddr,
    /// HTTP listen address (dashboard at /, metrics, health), loopback only (port 0: any free).
    #[arg(long, default_value = "127.0.0.1:8080")]
    pub http_addr: SocketAddr,
    /// Simulated exoskeletons.
    #[arg(long, default_value_t = 4)]
    pub devices: usize,
    /// Seconds to run (default: until Ctrl-C).
    #[arg(long)]
    pub duration: Option<f64>,
    /// The model the devices stream to (default: ensemble-gait-phase, or the first loaded model
    /// when that one is not loaded).
    #[arg(long)]
    pub model: Option<String>,
    /// Samples between evaluated windows.
    #[arg(long, default_value_t = 10)]
    pub hop: u32,
    /// Seed of the simulated subjects.
    #[arg(long, default_value_t = 42)]
    pub seed: u64,
    /// Inject sensor faults into every other device.
    #[arg(long)]
    pub faults: bool,
    /// No live view (also off when stdout is not a terminal).
    #[arg(long)]
    pub quiet: bool,
    /// Write the fleet report's figures as JSON here.
    #[arg(long)]
    pub json: Option<PathBuf>,
    /// ONNX Runtime intra-op threads per model.
    #[arg(long, default_value_t = 1)]
    pub intra_threads: usize,
    /// The torque profile the devices open (the controller beside the repository: its phase
    /// model and profiles); "" for the gate alone.
    #[arg(long, default_value = "reference")]
    pub profile: String,
}

/// What a demo run produced.
#[derive(Debug)]
pub struct DemoOutcome {
    pub report: FleetReport,
    pub grpc_addr: SocketAddr,
    pub http_addr: SocketAddr,
}

/// Starts the server, runs the fleet until `--duration` or `stop`, stops the server.
/// `live` turns the terminal view on.
pub async fn run(
    args: &DemoArgs,
    stop: CancellationToken,
    live: bool,
) -> anyhow::Result<DemoOutcome> {
    for (what, a) in [
        ("--grpc-addr", args.grpc_addr),
        ("--http-addr", args.http_addr),
    ] {
        if !a.ip().is_loopback() {
            bail!("{what} {a}: the demo binds loopback only (use `exogate serve` for a network)");
        }
    }
    if args.devices == 0 {
        bail!("--devices must be at least 1");
    }
    let duration = match args.duration {
        Some(d) if d.is_finite() && d > 0.0 => Duration::from_secs_f64(d),
        Some(_) => bail!("--duration must be a positive number of seconds"),
        // Until Ctrl-C (bounded all the same: a day).
        None => Duration::from_secs(24 * 3600),
    };
    // The controller beside the repository; without one the devices open no profile.
    let controller = if args.profile.is_empty() {
        exogate::server::ControllerSetup::default()
    } else {
        exogate::server::ControllerSetup::beside(&args.repository)
    };
    let profile = if controller.phase_model.is_some() {
        args.profile.clone()
    } else {
        if !args.profile.is_empty() {
            tracing::warn!(repository = %args.repository.display(), "no controller beside the repository (../controller/phase): the devices open no torque profile");
        }
        String::new()
    };
    let cfg = ServerConfig {
        repository: args.repository.clone(),
        grpc_addr: args.grpc_addr,
        http_addr: args.http_addr,
        load: LoadOptions::new(OrtBackends {
            session: SessionConfig {
                intra_threads: args.intra_threads,
            },
        }),
        stream: StreamConfig::default(),
        max_message_bytes: 4 << 20,
        drain: Duration::from_secs(2),
        telemetry: TelemetryConfig {
            zenoh: None,
            zenoh_required: false,
            ..TelemetryConfig::default()
        },
        routing: demo_routing(),
        routing_file: None,
        admin: exogate::auth::AdminAuth::default(),
        tls: None,
        watch_interval: None,
        device_tokens: None,
        limits: Default::default(),
        controller: controller.clone(),
    };
    let server = RunningServer::start(cfg).await?;
    let infos = server.registry.snapshot().infos();
    let loaded = |m: &str| infos.iter().any(|i| i.name == m);
    let model = match &args.model {
        Some(m) => m.clone(),
        None if loaded(fleet::DEFAULT_MODEL) => fleet::DEFAULT_MODEL.to_string(),
        None => match infos.iter().find(|i| i.default).or(infos.first()) {
            Some(i) => {
                tracing::warn!(
                    model = fleet::DEFAULT_MODEL,
                    instead = %i.name,
                    "the default model is not loaded; the demo streams to another one"
                );
                i.name.clone()
            }
            None => fleet::DEFAULT_MODEL.to_string(),
        },
    };
    if !loaded(&model) {
        let loaded: Vec<String> = infos
            .iter()
            .map(|i| format!("{} v{}", i.name, i.version))
            .collect();
        let refused: Vec<String> = server
            .registry
            .snapshot()
            .refused
            .iter()
            .map(|r| format!("{}: {}", r.path.display(), r.reason))
            .collect();
        let _ = server.stop().await;
        bail!(
            "model {} is not loaded from {} (loaded: {}{}); pick one with --model",
            model,
            args.repository.display(),
            if loaded.is_empty() {
                "none".to_string()
            } else {
                loaded.join(", ")
            },
            if refused.is_empty() {
                String::new()
            } else {
                format!("; refused: {}", refused.join("; "))
            }
        );
    }
    let (grpc_addr, http_addr) = (server.grpc_addr, server.http_addr);
    let header = vec![
        format!(
            "exogate-lab demo: {} devices on the outdoor course -> model {} (gRPC {grpc_addr})",
            args.devices, model
        ),
        format!("dashboard: http://{http_addr}/    Ctrl-C stops and prints the fleet report"),
    ];
    if !live {
        for h in &header {
            println!("{h}");
        }
    }
    let mut fc = FleetConfig::new(format!("http://{grpc_addr}"), args.devices, duration);
    fc.models = vec![model.clone()];
    fc.hop = args.hop;
    fc.course = true;
    fc.pacing = Pacing::Realtime;
    fc.faults = args.faults;
    fc.seed = args.seed;
    if !profile.is_empty() {
        if let Some(dir) = &controller.profiles {
            fc.profile_curve = fleet::profile_curve(&profile, Some(dir))?;
        }
        fc.profile = profile;
    }
    fc.view = if live {
        View::Live { header }
    } else {
        View::Off
    };
    let report = fleet::run(&fc, stop).await;
    let stopped = server.stop().await;
    let report = report?;
    stopped?;
    Ok(DemoOutcome {
        report,
        grpc_addr,
        http_addr,
    })
}

/// The `exogate-lab demo` command.
pub fn main(args: DemoArgs) -> anyhow::Result<()> {
    use std::io::IsTerminal;
    let live = !args.quiet && std::io::stdout().is_terminal();
    let rt = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()
        .context("cannot start the async runtime")?;
    let out = rt.block_on(async {
        let stop = CancellationToken::new();
        let s = stop.clone();
        tokio::spawn(async move {
            shutdown_signal().await;
            s.cancel();
        });
        run(&args, stop, live).await
    })?;
    print!("{}", fleet::render(&out.report));
    if let Some(path) = &args.json {
        fleet::write_json(&out.report, path)?;
        println!("report written to {}", path.display());
    }
    Ok(())
}

/// The demo's routing (`deploy/routing/default.toml`): the gait-phase ensemble gates, the other
/// three architectures shadow it, so the dashboard shows the live comparison.
pub fn demo_routing() -> exogate_core::routing::RoutingConfig {
    const TEXT: &str = include_str!("../../../deploy/routing/default.toml");
    match toml::from_str::<exogate_core::routing::RoutingConfig>(TEXT) {
        Ok(r) => r,
        Err(e) => {
            tracing::error!(%e, "the built-in demo routing does not parse; serving without groups");
            exogate_core::routing::RoutingConfig::default()
        }
    }
}
