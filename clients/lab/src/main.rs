//! `exogate-lab`: the tools that drive an exogate server as its users do: `demo` (the server on
//! the bundled models and a simulated fleet, live in the terminal) and `bench` (what one box
//! serves, measured). Neither is part of the serving binary, `exogate`.

use std::path::{Path, PathBuf};

use anyhow::Context;
use clap::{Args, Parser, Subcommand};
use exogate_core::registry::default_repository;
use exogate_lab::bench::{BenchConfig, markdown, run, svg};
use tracing_subscriber::EnvFilter;

/// exogate-lab: the exogate demo and benchmark.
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
    /// Measure throughput and fleet capacity on this machine (writes JSON, markdown and SVG).
    Bench(BenchArgs),
    /// The main job: the server on the bundled models and a small simulated fleet running the
    /// outdoor course against it, live in the terminal; prints the fleet report at the end.
    Demo(exogate_lab::demo::DemoArgs),
    /// The transport floor: a Gate server that answers every sample with a decision and runs no
    /// model (what HTTP/2, tonic, tokio and loopback TCP cost per decision; the bench's `floor`
    /// part puts it under the incremental load).
    Floor(FloorArgs),
}

#[derive(Debug, Args)]
struct FloorArgs {
    /// Address to serve on (loopback; port 0 picks one and prints it).
    #[arg(long, default_value = "127.0.0.1:0")]
    grpc_addr: std::net::SocketAddr,
    /// direct: the response stream polls the inbound one; task: a spawned task and a channel
    /// between them, as exogate's stream path.
    #[arg(long, value_enum, default_value = "direct")]
    shape: exogate_lab::floor::Shape,
}

#[derive(Debug, Args)]
struct BenchArgs {
    /// Model repository (the default bundles; default: models/repository of the current directory or its nearest parent that has one).
    #[arg(long, default_value_os_t = default_repository())]
    repository: PathBuf,
    /// Output directory for bench.json, bench.md and latency.svg.
    #[arg(long, default_value = "target/bench")]
    out: PathBuf,
    /// Seconds per load level (after 1.5 s of warm-up).
    #[arg(long, default_value_t = 5.0)]
    seconds: f64,
    /// Python with grpcio and onnxruntime for the peer server (default: .venv/bin/python of the
    /// current directory or its nearest parent that has one).
    #[arg(long, default_value_os_t = find_up(".venv/bin/python"))]
    python: PathBuf,
    /// The peer server script (default: server/peer/gate_peer.py found the same way).
    #[arg(long, default_value_os_t = find_up("server/peer/gate_peer.py"))]
    peer_script: PathBuf,
    /// Skip the Python peer.
    #[arg(long)]
    skip_peer: bool,
    /// A short run (two levels per sweep, 100 streams for memory) to check the bench itself.
    #[arg(long)]
    quick: bool,
    /// ONNX Runtime intra-op threads (ceiling and server).
    #[arg(long, default_value_t = 1)]
    intra_threads: usize,
    /// Run only these parts (comma-separated): ceiling is always measured; then incremental,
    /// floor (the transport floor), full-window, shadows, overhead, peer, memory, client. Default: all.
    #[arg(long, value_delimiter = ',')]
    only: Vec<String>,
    /// Extra arguments for every `exogate serve` under test (e.g. `--server-arg=--max-wait-us=1500`).
    #[arg(long = "server-arg", allow_hyphen_values = true)]
    server_args: Vec<String>,
    /// The `exogate` binary whose `serve` is under test (default: the one beside this binary): an
    /// earlier build, to compare two servers under the same load side by side.
    #[arg(long)]
    server_exe: Option<PathBuf>,
    /// The torque profile the streams open (the server's controller beside the repository then
    /// commands torque in every decision); "" for the gate alone. Run the bench with and without
    /// it, interleaved, to measure the controller's cost.
    #[arg(long, default_value = "")]
    profile: String,
}

/// `rel` under the current directory or its nearest parent that has it, else `rel` itself.
fn find_up(rel: &str) -> PathBuf {
    let rel = Path::new(rel);
    std::env::current_dir()
        .ok()
        .and_then(|cwd| cwd.ancestors().map(|d| d.join(rel)).find(|p| p.exists()))
        .unwrap_or_else(|| rel.to_path_buf())
}

fn main() -> anyhow::Result<()> {
    let cli = Cli::parse();
    // The demo draws a live view on the terminal: only warnings and errors go to stderr.
    let filter = match cli.command {
        Command::Demo(_) => "warn,ort=warn",
        Command::Bench(_) | Command::Floor(_) => "info,ort=warn",
    };
    tracing_subscriber::fmt()
        .with_env_filter(
            EnvFilter::try_from_default_env().unwrap_or_else(|_| EnvFilter::new(filter)),
        )
        .with_writer(std::io::stderr)
        .init();
    // The floor runs no model: ONNX Runtime is not loaded for it.
    if !matches!(cli.command, Command::Floor(_)) {
        let lib = exogate_ort::init_default(cli.ort_dylib.as_deref())?;
        tracing::info!(path = %lib.display(), "ONNX Runtime loaded");
    }
    match cli.command {
        Command::Bench(a) => bench(a),
        Command::Demo(a) => exogate_lab::demo::main(a),
        Command::Floor(a) => runtime()?.block_on(exogate_lab::floor::serve(a.grpc_addr, a.shape)),
    }
}

fn runtime() -> anyhow::Result<tokio::runtime::Runtime> {
    tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()
        .context("cannot start the async runtime")
}

fn bench(a: BenchArgs) -> anyhow::Result<()> {
    let cfg = BenchConfig {
        repository: a.repository,
        out: a.out.clone(),
        seconds: a.seconds,
        python: a.python,
        peer_script: a.peer_script,
        skip_peer: a.skip_peer,
        quick: a.quick,
        intra_threads: a.intra_threads,
        only: a.only,
        server_args: a.server_args,
        profile: a.profile,
        server_exe: a.server_exe,
    };
    let report = runtime()?.block_on(run(cfg))?;
    std::fs::create_dir_all(&a.out)
        .with_context(|| format!("cannot create {}", a.out.display()))?;
    std::fs::write(
        a.out.join("bench.json"),
        serde_json::to_string_pretty(&report)?,
    )?;
    let md = markdown(&report);
    std::fs::write(a.out.join("bench.md"), &md)?;
    std::fs::write(a.out.join("latency.svg"), svg(&report))?;
    print!("{md}");
    eprintln!(
        "wrote {}/bench.json, bench.md, latency.svg",
        a.out.display()
    );
    Ok(())
}
