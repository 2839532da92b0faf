//! `exogate-lab bench`: what one edge box serves, measured on this machine in one run.
//!
//! 1. The ceiling: raw in-process ONNX Runtime throughput of every default model at batch 1, 8, 32
//!    and 64, and of the incremental TCN step at several stream counts.
//! 2. The server under fleet load: N devices streaming one sample per frame at 105 and 175 Hz to an
//!    `exogate serve` child process, in incremental mode (hop 1) and full-window mode (hop 1 and
//!    5): decision latency p50 / p99 / max (client send of the window's last sample to decision
//!    received), decisions per second, missed deadlines, server CPU and memory.
//! 3. The largest N whose p99 stays within the control period (1 / rate).
//! 4. The same load against the Python peer (`server/peer/gate_peer.py`: grpcio + onnxruntime, one
//!    process, no batching, the way a lab would write it) over the same bundles; the report gives
//!    exogate / peer ratios.
//!
//! Load loops are bounded in time (each level runs `--seconds`) and talk to 127.0.0.1 only.

use std::collections::BTreeMap;
use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::{Context, bail};
use exogate_gate::bundle::GateModel;
use exogate_gate::infer::Backend;
use exogate_gate::tcn::{Kernel, TcnScratch};
use exogate_ort::SessionConfig;
use exogate_proto::v1 as pb;
use serde::Serialize;
use tokio::sync::mpsc;
use tokio_stream::wrappers::ReceiverStream;

use exogate_eval::default_bundles;

mod ceiling;
mod load;
mod render;
mod server;
pub use ceiling::*;
use load::*;
pub use render::*;
pub use server::*;

#[derive(Debug, Clone)]
pub struct BenchConfig {
    pub repository: PathBuf,
    pub out: PathBuf,
    pub seconds: f64,
    pub python: PathBuf,
    pub peer_script: PathBuf,
    pub skip_peer: bool,
    pub quick: bool,
    /// Threads for the ceiling runs and the server's ONNX Runtime sessions.
    pub intra_threads: usize,
    /// Parts to run (empty: all): incremental, floor, full-window, shadows, overhead, peer, memory,
    /// client.
    pub only: Vec<String>,
    /// Extra arguments for every `exogate serve` under test.
    pub server_args: Vec<String>,
    /// The `exogate` binary whose `serve` is under test (default: the `exogate` of this build,
    /// beside this binary), e.g. an earlier build, to compare servers under the same load side by
    /// side.
    pub server_exe: Option<PathBuf>,
    /// The torque profile the incremental load's streams open ("": the gate alone).
    pub profile: String,
}

impl BenchConfig {
    fn runs(&self, part: &str) -> bool {
        self.only.is_empty() || self.only.iter().any(|p| p == part)
    }
}

#[derive(Debug, Clone, Serialize)]
pub struct Ceiling {
    pub model: String,
    pub mode: String,
    pub batch: usize,
    pub threads: usize,
    /// Windows (full-window) or samples (incremental) per second.
    pub per_second: f64,
    /// This process's CPU per window or sample over the same loop (us): the figure the server's
    /// CPU per decision is held against.
    pub cpu_us_per_item: f64,
}

#[derive(Debug, Clone, Serialize)]
pub struct Level {
    pub server: String,
    pub mode: String,
    pub rate_hz: f64,
    pub hop: usize,
    pub devices: usize,
    pub decisions: usize,
    pub decisions_per_s: f64,
    pub p50_ms: f64,
    pub p90_ms: f64,
    pub p99_ms: f64,
    pub max_ms: f64,
    pub server_p50_ms: f64,
    pub server_p99_ms: f64,
    /// Decisions whose reason was deadline, or that arrived later than one control period.
    pub missed: usize,
    /// Decisions expected but never received within the run.
    pub lost: usize,
    /// The server's CPU (100 = one core).
    pub cpu_percent: f64,
    /// The load generator's CPU (this bench process, sharing the machine's cores).
    pub load_cpu_percent: f64,
    /// The server's CPU per decision received (us).
    pub server_cpu_us_per_decision: f64,
    /// Mean items (windows, or streams stepped) per inference call of the gait ensemble over
    /// the level, from the server's `exogate_batch_size` (NaN where the server has none).
    pub mean_batch: f64,
    pub rss_mb: f64,
    pub within_period: bool,
    /// Runs of this level (a failed level is run once more; the second run is kept).
    pub attempts: usize,
}

#[derive(Debug, Clone, Serialize)]
pub struct Sweep {
    pub server: String,
    pub mode: String,
    pub rate_hz: f64,
    pub hop: usize,
    pub period_ms: f64,
    pub max_devices_within_period: usize,
    /// The same by the server's own latency (window complete to decision sent): the load
    /// generator shares the machine's two cores, so end-to-end figures include its scheduling.
    pub max_devices_server_within_period: usize,
    pub levels: Vec<Level>,
}

#[derive(Debug, Clone, Serialize)]
pub struct Report {
    pub date: String,
    pub machine: String,
    pub seconds_per_level: f64,
    /// The binary whose `serve` was under test.
    pub server_exe: String,
    pub ceiling: Vec<Ceiling>,
    pub sweeps: Vec<Sweep>,
    pub ratios: BTreeMap<String, f64>,
    pub memory: Option<MemoryCheck>,
    /// Server windows/s against the raw ceiling at the same batch size.
    pub overhead: Vec<Overhead>,
    /// The Rust client's own cost per message, one device against the server.
    pub client: Option<ClientCost>,
}

/// One device through the Rust client (`exogate-client`, as on the exoskeleton's computer) at
/// 175 Hz, hop 1, against an `exogate serve` child: this process's CPU (the client's runtime and
/// the device loop pushing samples) per message sent, beside the server's CPU per decision.
#[derive(Debug, Clone, Serialize)]
pub struct ClientCost {
    pub seconds: f64,
    pub messages: u64,
    pub decisions: u64,
    pub client_cpu_us_per_message: f64,
    pub server_cpu_us_per_decision: f64,
}

/// The server's throughput at a fixed batch size (full-window, `streams` streams each keeping
/// whole windows in flight) against the in-process ceiling at that batch.
#[derive(Debug, Clone, Serialize)]
pub struct Overhead {
    pub max_batch: usize,
    pub streams: usize,
    pub windows_per_s: f64,
    /// Mean windows per inference call the server formed (from `exogate_batch_size`).
    pub mean_batch: f64,
    pub ceiling_per_s: f64,
    pub ratio: f64,
    pub cpu_percent: f64,
    /// Server CPU per window answered (us).
    pub cpu_us_per_window: f64,
    /// The raw ceiling's CPU per window at the same batch (us).
    pub ceiling_cpu_us_per_window: f64,
}

#[derive(Debug, Clone, Serialize)]
pub struct MemoryCheck {
    pub streams: usize,
    pub rss_idle_mb: f64,
    pub rss_open_mb: f64,
    pub state_bytes_per_stream: usize,
}

/// The gate library's quantile ([`exogate_gate::stats::quantile`]: numpy's default, linear
/// interpolation) of sorted values, NaN (null in the JSON) when there are none.
fn percentile(sorted: &[f64], q: f64) -> f64 {
    exogate_gate::stats::quantile(sorted, q).unwrap_or(f64::NAN)
}

/// Device counts per sweep, ascending (a sweep stops at the first level past the period): the
/// full run's, or `--quick`'s two.
struct Counts {
    incremental: &'static [usize],
    full_hop1: &'static [usize],
    full_hop5: &'static [usize],
    peer_hop1: &'static [usize],
    peer_hop5: &'static [usize],
}

impl Counts {
    fn of(quick: bool) -> Self {
        if quick {
            Self {
                incremental: &[8, 32],
                full_hop1: &[2, 4],
                full_hop5: &[4, 16],
                peer_hop1: &[1, 2],
                peer_hop5: &[2, 4],
            }
        } else {
            Self {
                incremental: &[16, 32, 64, 128, 192, 256, 320, 384, 512],
                full_hop1: &[1, 2, 4, 6, 8, 10, 11, 12, 14],
                full_hop5: &[4, 8, 16, 24, 32, 40, 48, 54, 60, 64],
                peer_hop1: &[1, 2, 3, 4, 6],
                peer_hop5: &[2, 4, 6, 8, 12, 16],
            }
        }
    }
}

pub async fn run(cfg: BenchConfig) -> anyhow::Result<Report> {
    if load::PROFILE.set(cfg.profile.clone()).is_err() && load::PROFILE.get() != Some(&cfg.profile)
    {
        anyhow::bail!("a bench already ran in this process with another --profile");
    }
    let exe = match &cfg.server_exe {
        Some(p) => p.clone(),
        None => server_beside_this_binary()?,
    };
    if !cfg.skip_peer && cfg.runs("peer") {
        check_peer(&cfg)?;
    }
    let ceiling = measure_ceiling(&cfg)?;
    let bench = Bench {
        exe: &exe,
        cfg: &cfg,
        data: tokio::task::block_in_place(|| walking_data(8)),
    };
    let counts = Counts::of(cfg.quick);
    let mut sweeps = bench.server_sweeps(&counts).await?;
    if cfg.runs("floor") {
        sweeps.extend(bench.floor_sweeps(&counts).await?);
    }
    if cfg.runs("shadows") {
        sweeps.push(bench.shadow_sweep(&counts).await?);
    }
    let overhead = if cfg.runs("overhead") {
        bench.overhead(&ceiling).await
    } else {
        Vec::new()
    };
    if !cfg.skip_peer && cfg.runs("peer") {
        sweeps.extend(bench.peer_sweeps(&counts).await);
    }
    let memory = if cfg.runs("memory") {
        match memory_check(&exe, &cfg, if cfg.quick { 100 } else { 1000 }).await {
            Ok(m) => Some(m),
            Err(e) => {
                eprintln!("memory check failed: {e:#}");
                None
            }
        }
    } else {
        None
    };
    let client = if cfg.runs("client") {
        match client_cost(&exe, &cfg).await {
            Ok(c) => Some(c),
            Err(e) => {
                eprintln!("client cost failed: {e:#}");
                None
            }
        }
    } else {
        None
    };
    let mut ratios = ratios(&sweeps, &ceiling, &overhead);
    if let Some(c) = &client {
        ratios.insert(
            "client CPU per message / server CPU per decision (one device, 175 Hz hop 1)".into(),
            c.client_cpu_us_per_message / c.server_cpu_us_per_decision,
        );
    }
    Ok(Report {
        client,
        date: chrono_now(),
        machine: machine(),
        seconds_per_level: cfg.seconds,
        server_exe: exe.display().to_string(),
        ceiling,
        sweeps,
        ratios,
        memory,
        overhead,
    })
}

#[cfg(test)]
mod tests {
    use super::at_batch;

    #[test]
    fn a_curve_is_read_between_and_beyond_its_measured_batches() {
        let curve = [(1.0, 1000.0), (8.0, 600.0), (32.0, 520.0), (64.0, 540.0)];
        assert_eq!(at_batch(&curve, 1.0), Some(1000.0));
        assert_eq!(at_batch(&curve, 0.5), Some(1000.0));
        assert_eq!(at_batch(&curve, 8.0), Some(600.0));
        assert_eq!(at_batch(&curve, 20.0), Some(560.0));
        assert_eq!(at_batch(&curve, 48.0), Some(530.0));
        assert_eq!(at_batch(&curve, 100.0), Some(540.0));
        let mid = at_batch(&curve, 4.5).expect("inside the curve");
        assert!((mid - 800.0).abs() < 1e-9, "{mid}");
        assert_eq!(at_batch(&curve, f64::NAN), None);
        assert_eq!(at_batch(&[], 3.0), None);
    }
}
