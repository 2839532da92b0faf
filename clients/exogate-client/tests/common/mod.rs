//! Scaffolding: the real server in-process on 127.0.0.1 with the bundled models and ONNX
//! Runtime, synthetic samples, and a thread that pushes them at the device rate like a control
//! loop would.

#![allow(dead_code, clippy::unwrap_used)]

use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use exogate::grpc::StreamConfig;
use exogate::server::{RunningServer, ServerConfig};
use exogate_client::{Backoff, ClientConfig, Decision, Decisions, GateClient};
use exogate_core::registry::LoadOptions;

/// The bundled default repository (`EXOGATE_TEST_REPOSITORY` points the tests at another one).
pub fn repository() -> PathBuf {
    std::env::var_os("EXOGATE_TEST_REPOSITORY")
        .map(PathBuf::from)
        .unwrap_or_else(|| Path::new(env!("CARGO_MANIFEST_DIR")).join("../../models/repository"))
}

pub const MODEL: &str = "ensemble-gait-phase";
pub const RATE: f64 = 175.0;

/// Bound for anything a test waits on.
pub const LONG: Duration = Duration::from_secs(60);

/// The 16 standard channels.
pub fn channels() -> Vec<String> {
    let mut v = Vec::new();
    for side in ["l", "r"] {
        for k in [
            "accel_x",
            "accel_y",
            "accel_z",
            "gyro_x",
            "gyro_y",
            "gyro_z",
            "ankle_angle",
            "ankle_velocity",
        ] {
            v.push(format!("{side}_{k}"));
        }
    }
    v
}

/// A smooth, valid, never-constant 16-channel sample at step `t` (175 Hz).
pub fn synthetic_sample(t: u64) -> Vec<f32> {
    let x = t as f32 / 175.0;
    (0..16)
        .map(|ch| {
            let amp = match ch % 8 {
                0..=2 => 0.8,
                3..=5 => 120.0,
                6 => 15.0,
                _ => 90.0,
            };
            amp * (std::f32::consts::TAU * 1.8 * x + ch as f32).sin()
                + if ch % 8 == 1 { 1.0 } else { 0.0 }
        })
        .collect()
}

/// The real server on `addr` (port 0 = any free port).
pub async fn start_server(addr: SocketAddr) -> RunningServer {
    start_server_with(addr, None).await
}

/// The real server on `addr`, with TLS when given.
pub async fn start_server_with(
    addr: SocketAddr,
    tls: Option<exogate::tls::TlsFiles>,
) -> RunningServer {
    start_server_full(addr, tls, None).await
}

/// The real server on `addr`, with TLS and a device token file (`--device-tokens`) when given.
pub async fn start_server_full(
    addr: SocketAddr,
    tls: Option<exogate::tls::TlsFiles>,
    device_tokens: Option<PathBuf>,
) -> RunningServer {
    exogate_ort::init_default(None).expect("ONNX Runtime (run models/setup-venv.sh)");
    let cfg = ServerConfig {
        repository: repository(),
        grpc_addr: addr,
        http_addr: "127.0.0.1:0".parse().unwrap(),
        load: LoadOptions::default(),
        stream: StreamConfig {
            // Generous: a loaded 2-core machine; the client's own deadline is what is tested.
            deadline: Some(Duration::from_secs(30)),
            // Streams here replay recordings faster than real time: no real-time budget.
            intake: exogate_gate::intake::IntakeLimits {
                burst_s: None,
                ..Default::default()
            },
            ..StreamConfig::default()
        },
        max_message_bytes: 1 << 20,
        drain: Duration::from_secs(5),
        telemetry: Default::default(),
        routing: Default::default(),
        routing_file: None,
        admin: Default::default(),
        tls,
        watch_interval: None,
        device_tokens,
        limits: Default::default(),
    };
    RunningServer::start(cfg).await.expect("server starts")
}

pub fn any_port() -> SocketAddr {
    "127.0.0.1:0".parse().unwrap()
}

/// A client configuration for `addr` with timings that suit a loaded test machine.
pub fn client_config(addr: SocketAddr, hop: u32) -> ClientConfig {
    let mut cfg = ClientConfig::new(
        format!("http://{addr}"),
        "exo-test",
        MODEL,
        channels(),
        RATE,
    );
    cfg.hop = hop;
    cfg.deadline = Some(Duration::from_secs(2));
    cfg.silence_timeout = Duration::from_secs(20);
    cfg.connect_timeout = Duration::from_secs(5);
    cfg.backoff = Backoff::deterministic(Duration::from_millis(50), Duration::from_millis(400));
    cfg
}

/// Pushes synthetic samples at `rate` from a plain thread until stopped (at most `max`).
pub struct Pusher {
    stop: Arc<AtomicBool>,
    handle: Option<std::thread::JoinHandle<u64>>,
}

impl Pusher {
    pub fn start(client: GateClient, rate: f64, max: Duration) -> Self {
        let stop = Arc::new(AtomicBool::new(false));
        let flag = stop.clone();
        let handle = std::thread::spawn(move || {
            let start = Instant::now();
            let mut seq = 0u64;
            while !flag.load(Ordering::Relaxed) && start.elapsed() < max {
                let due = start + Duration::from_secs_f64(seq as f64 / rate);
                if let Some(wait) = due.checked_duration_since(Instant::now()) {
                    std::thread::sleep(wait);
                }
                let _ = client.push_samples(seq, &synthetic_sample(seq));
                seq += 1;
            }
            seq
        });
        Self {
            stop,
            handle: Some(handle),
        }
    }

    /// Stops pushing; returns the number of samples pushed.
    pub fn stop(mut self) -> u64 {
        self.stop.store(true, Ordering::Relaxed);
        self.handle.take().unwrap().join().unwrap()
    }
}

impl Drop for Pusher {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
    }
}

/// The next decision matching `pred`, within `limit`.
pub async fn next_matching(
    rx: &mut Decisions,
    limit: Duration,
    what: &str,
    mut pred: impl FnMut(&Decision) -> bool,
) -> Decision {
    tokio::time::timeout(limit, async {
        loop {
            let d = rx.recv().await.expect("client running");
            if pred(&d) {
                return d;
            }
        }
    })
    .await
    .unwrap_or_else(|_| panic!("no decision ({what}) within {limit:?}"))
}

/// Polls `cond` every millisecond until it holds, within `limit`.
pub async fn eventually(limit: Duration, what: &str, mut cond: impl FnMut() -> bool) {
    let start = Instant::now();
    while !cond() {
        assert!(start.elapsed() < limit, "not within {limit:?}: {what}");
        tokio::time::sleep(Duration::from_millis(1)).await;
    }
}

/// `seconds` of generated treadmill walking (16 channels, 175 Hz, row-major): in distribution
/// for the bundled gait model, so the gate assists on it once warmed up.
pub fn walking(seconds: f64) -> Vec<f32> {
    let s = exo_sim::Subject::from_seed("client-failover", 4242);
    let t = exo_sim::synthesize_trial(
        &s,
        exo_sim::Activity::Walk,
        exo_sim::Condition::new(exo_sim::Setting::Treadmill, true, 1.2, 0.0),
        seconds,
        17,
    );
    t.data
}

impl Pusher {
    /// Pushes the rows of `data` (row-major, 16 channels) at `rate` from a plain thread until
    /// stopped or the data ends.
    pub fn start_data(client: GateClient, rate: f64, data: Arc<Vec<f32>>) -> Self {
        let stop = Arc::new(AtomicBool::new(false));
        let flag = stop.clone();
        let handle = std::thread::spawn(move || {
            let start = Instant::now();
            let rows = (data.len() / 16) as u64;
            let mut seq = 0u64;
            while !flag.load(Ordering::Relaxed) && seq < rows {
                let due = start + Duration::from_secs_f64(seq as f64 / rate);
                if let Some(wait) = due.checked_duration_since(Instant::now()) {
                    std::thread::sleep(wait);
                }
                let i = (seq * 16) as usize;
                let _ = client.push_samples(seq, &data[i..i + 16]);
                seq += 1;
            }
            seq
        });
        Self {
            stop,
            handle: Some(handle),
        }
    }
}

/// A real server on its own runtime: [`GateBox::kill`] drops that runtime with every task on it,
/// so its sockets close at once without a drain, as when the process dies (SIGKILL).
pub struct GateBox {
    pub addr: SocketAddr,
    runtime: Option<tokio::runtime::Runtime>,
    server: Option<RunningServer>,
}

impl GateBox {
    /// Starts a server on `addr` (port 0: any). Call from outside any runtime.
    pub fn start(addr: SocketAddr) -> Self {
        let runtime = tokio::runtime::Builder::new_multi_thread()
            .worker_threads(2)
            .enable_all()
            .build()
            .unwrap();
        let server = runtime.block_on(start_server(addr));
        Self {
            addr: server.grpc_addr,
            runtime: Some(runtime),
            server: Some(server),
        }
    }

    pub fn endpoint(&self) -> String {
        format!("http://{}", self.addr)
    }

    /// The process dies: no drain, no last decision; connections reset.
    pub fn kill(mut self) {
        drop(self.server.take());
        if let Some(rt) = self.runtime.take() {
            rt.shutdown_background();
        }
    }

    /// A graceful shutdown (SIGTERM): draining decisions, then the streams end.
    pub fn stop(mut self) {
        if let (Some(rt), Some(s)) = (self.runtime.take(), self.server.take()) {
            rt.block_on(s.stop()).unwrap();
            rt.shutdown_background();
        }
    }
}

impl Drop for GateBox {
    fn drop(&mut self) {
        drop(self.server.take());
        if let Some(rt) = self.runtime.take() {
            rt.shutdown_background();
        }
    }
}
