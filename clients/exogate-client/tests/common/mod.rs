//! The client tests' own scaffolding on top of the test kit (`exogate_testkit`: the real server
//! in-process on 127.0.0.1 with the bundled models and ONNX Runtime, synthetic samples,
//! `eventually`): the client's configuration, a thread that pushes samples at the device rate
//! like a control loop would, waiting for a decision, and servers that can be killed (failover).

// Each test binary uses a part of this module.
#![allow(dead_code, unused_imports, clippy::unwrap_used)]

use std::net::SocketAddr;
use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use exogate::server::RunningServer;
use exogate_client::{Backoff, ClientConfig, Decision, Decisions, GateClient};
pub use exogate_testkit::{
    MODEL, RATE, any_port, channels, eventually, repository, sha256_hex, synthetic_sample,
};

/// Bound for anything a test waits on.
pub const LONG: Duration = Duration::from_secs(60);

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

/// The real server on `addr` (the kit's configuration for a loaded test machine), with TLS and a
/// device token file (`--device-tokens`) when given.
pub async fn start_server_full(
    addr: SocketAddr,
    tls: Option<exogate::tls::TlsFiles>,
    device_tokens: Option<PathBuf>,
) -> RunningServer {
    let mut cfg = exogate_testkit::config(&repository());
    cfg.grpc_addr = addr;
    cfg.tls = tls;
    cfg.device_tokens = device_tokens;
    exogate_testkit::start(cfg).await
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
