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

use exogate::eval::default_bundles;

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

/// Raw in-process throughput of each default model.
pub fn ceilings(cfg: &BenchConfig) -> anyhow::Result<Vec<Ceiling>> {
    let mut out = Vec::new();
    let budget = Duration::from_secs_f64(if cfg.quick { 0.3 } else { 1.0 });
    for dir in default_bundles(&cfg.repository, &[])? {
        let model = Arc::new(GateModel::load(&dir)?);
        let name = model.manifest.name.clone();
        let mut backend = exogate_ort::open_bundle(
            &model,
            SessionConfig {
                intra_threads: cfg.intra_threads,
            },
        )
        .map_err(anyhow::Error::msg)?;
        for batch in [1usize, 8, 32, 64] {
            let input = vec![0.1f32; batch * model.window_len()];
            backend.run(&input, batch)?; // warm
            let cpu0 = cpu_seconds(SELF_STAT);
            let started = Instant::now();
            let mut windows = 0usize;
            while started.elapsed() < budget || windows < 3 * batch {
                let o = backend.run(&input, batch)?;
                model.scorer.scores(&o, batch)?;
                windows += batch;
            }
            out.push(Ceiling {
                model: name.clone(),
                mode: "full-window".into(),
                batch,
                threads: cfg.intra_threads,
                per_second: windows as f64 / started.elapsed().as_secs_f64(),
                cpu_us_per_item: (cpu_seconds(SELF_STAT) - cpu0) * 1e6 / windows as f64,
            });
        }
        out.push(paced_ceiling(&model, &mut backend, cfg.quick)?);
        if let Some(tcn) = model.incremental.model() {
            // The kernel the server runs (detected) first, then the slower ones side by side.
            let detected = tcn.kernel();
            let mut kernels = vec![detected];
            kernels.extend(
                [Kernel::Avx512, Kernel::Avx2, Kernel::Scalar]
                    .into_iter()
                    .filter(|k| *k != detected && k.available()),
            );
            let c = model.channels();
            for kernel in kernels {
                let mut tcn = (**tcn).clone();
                tcn.set_kernel(kernel)?;
                let mode = if kernel == detected {
                    "incremental".to_string()
                } else {
                    format!("incremental, {} kernel", kernel.name())
                };
                for batch in [1usize, 16, 64, 256] {
                    let mut states: Vec<_> = (0..batch).map(|_| tcn.new_state()).collect();
                    let mut scratch = TcnScratch::default();
                    let mut outv = Vec::new();
                    let input = vec![0.1f32; batch * c];
                    let cpu0 = cpu_seconds(SELF_STAT);
                    let started = Instant::now();
                    let mut samples = 0usize;
                    while started.elapsed() < budget || samples < 3 * batch {
                        let mut refs: Vec<_> = states.iter_mut().collect();
                        tcn.step(&mut refs, &input, &mut outv, &mut scratch);
                        samples += batch;
                    }
                    out.push(Ceiling {
                        model: name.clone(),
                        mode: mode.clone(),
                        batch,
                        threads: 1,
                        per_second: samples as f64 / started.elapsed().as_secs_f64(),
                        cpu_us_per_item: (cpu_seconds(SELF_STAT) - cpu0) * 1e6 / samples as f64,
                    });
                }
            }
        }
    }
    Ok(out)
}

/// Mode of the ceiling run one window at a time, a device's control period apart.
const PACED: &str = "full-window, paced at 175 Hz";

/// One window at a time with a device's control period (1/175 s) of sleep before each: a light
/// fleet's load, where every run starts with the model's weights gone from the caches (this
/// shared machine's other tenants evict them within the period). The median run's time on the
/// CPU (the run never blocks, so its wall time); the fair denominator of the server's CPU per
/// decision at light load, where back-to-back runs of the hot ceiling are not what happens.
fn paced_ceiling(
    model: &GateModel,
    backend: &mut dyn exogate_gate::infer::Backend,
    quick: bool,
) -> anyhow::Result<Ceiling> {
    let input = vec![0.1f32; model.window_len()];
    let runs = if quick { 40 } else { 200 };
    let mut took = Vec::with_capacity(runs);
    for _ in 0..runs {
        std::thread::sleep(Duration::from_secs_f64(1.0 / SAMPLE_RATE));
        let t = Instant::now();
        let o = backend.run(&input, 1)?;
        model.scorer.scores(&o, 1)?;
        took.push(t.elapsed().as_secs_f64() * 1e6);
    }
    took.sort_by(f64::total_cmp);
    let median = percentile(&took, 0.5);
    Ok(Ceiling {
        model: model.manifest.name.clone(),
        mode: PACED.into(),
        batch: 1,
        threads: 1,
        per_second: 1e6 / median,
        cpu_us_per_item: median,
    })
}

/// The routing of the shadowed sweep: the gait ensemble gates (incremental), the other three
/// architectures shadow it full-window at coarser hops.
const BENCH_ROUTING: &str = r#"
[groups.bench-shadows]
primaries = [{ model = "ensemble-gait-phase" }]
shadows = [
    { model = "ensemble-synthetic", hop = 175 },
    { model = "ae-lof", hop = 25 },
    { model = "gan", hop = 25 },
]
"#;

/// A server under test: a child process that printed `grpc listening on ADDR`.
struct ServerProc {
    child: Child,
    addr: String,
    /// The HTTP address, for servers that print one (exogate; not the peer).
    http: Option<String>,
}

impl Drop for ServerProc {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

impl ServerProc {
    /// Starts `cmd` and waits for its `grpc listening on ADDR` line (and, with `http`, the
    /// `http listening on ADDR` line exogate prints next; the peer prints none).
    fn spawn(cmd: Command) -> anyhow::Result<Self> {
        Self::spawn_with(cmd, false)
    }

    fn spawn_exogate(cmd: Command) -> anyhow::Result<Self> {
        Self::spawn_with(cmd, true)
    }

    fn spawn_with(mut cmd: Command, http: bool) -> anyhow::Result<Self> {
        let mut child = cmd
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .context("cannot start the server under test")?;
        let stdout = child.stdout.take().context("no stdout")?;
        // The child's stderr is drained (a full pipe would stall it); its last lines explain a
        // failed start.
        let stderr = child.stderr.take().context("no stderr")?;
        let drain = std::thread::spawn(move || {
            let mut tail = std::collections::VecDeque::new();
            for line in BufReader::new(stderr).lines().map_while(Result::ok) {
                if tail.len() == 20 {
                    tail.pop_front();
                }
                tail.push_back(line);
            }
            Vec::from(tail).join("\n")
        });
        let mut lines = BufReader::new(stdout).lines();
        let deadline = Instant::now() + Duration::from_secs(120);
        let addr = loop {
            let Some(line) = lines.next() else {
                // Exited: its stderr is at end of file, so the drain returns what it said.
                let _ = child.wait();
                let said = drain.join().unwrap_or_default();
                bail!("the server under test exited before listening: {cmd:?}\n{said}");
            };
            let line = line?;
            if let Some(a) = line.strip_prefix("grpc listening on ") {
                break a.trim().to_string();
            }
            if Instant::now() > deadline {
                bail!("the server under test did not start within 120 s");
            }
        };
        let http = if http {
            match lines.next() {
                Some(Ok(line)) => line
                    .strip_prefix("http listening on ")
                    .map(|a| a.trim().to_string()),
                _ => None,
            }
        } else {
            None
        };
        std::thread::spawn(move || for _ in lines {});
        Ok(Self { child, addr, http })
    }

    /// (user+system CPU seconds, RSS MB) from /proc.
    fn usage(&self) -> (f64, f64) {
        let pid = self.child.id();
        let cpu = cpu_seconds(&format!("/proc/{pid}/stat"));
        let rss = std::fs::read_to_string(format!("/proc/{pid}/status"))
            .ok()
            .and_then(|s| {
                let line = s.lines().find(|l| l.starts_with("VmRSS:"))?.to_string();
                let kb: f64 = line.split_whitespace().nth(1)?.parse().ok()?;
                Some(kb / 1024.0)
            })
            .unwrap_or(f64::NAN);
        (cpu, rss)
    }
}

/// This process's `stat`: the load generator's (and the in-process ceiling's) CPU.
const SELF_STAT: &str = "/proc/self/stat";

/// User + system CPU seconds of a process, from its `/proc/<pid>/stat` (NaN if unreadable).
fn cpu_seconds(stat: &str) -> f64 {
    let ticks = 100.0; // USER_HZ on Linux
    std::fs::read_to_string(stat)
        .ok()
        .and_then(|s| {
            let rest = s.rsplit_once(')')?.1.to_string();
            let f: Vec<&str> = rest.split_whitespace().collect();
            let u: f64 = f.get(11)?.parse().ok()?;
            let k: f64 = f.get(12)?.parse().ok()?;
            Some((u + k) / ticks)
        })
        .unwrap_or(f64::NAN)
}

/// The boots' sample rate (the default models are trained at it); the load's `rate` is the
/// device's control loop rate, i.e. how often it sends a frame and needs a decision.
const SAMPLE_RATE: f64 = 175.0;

fn channel_names() -> Vec<String> {
    exo_data::exoboot_channels()
        .into_iter()
        .map(|c| c.name)
        .collect()
}

/// 20 s of generated level walking per subject, one per device (cycled), row-major 16 channels.
fn walking_data(subjects: usize) -> Vec<Arc<Vec<f32>>> {
    use exo_sim::{Activity, Condition, Setting, Subject, synthesize_trial};
    (0..subjects)
        .map(|i| {
            let s = Subject::from_seed(&format!("bench{i:02}"), 1000 + i as u64);
            let t = synthesize_trial(
                &s,
                Activity::Walk,
                Condition::new(Setting::Treadmill, true, 1.2, 0.0),
                20.0,
                77 + i as u64,
            );
            Arc::new(t.data)
        })
        .collect()
}

/// Mode name of the incremental sweep whose devices share one connection.
const SHARED_CONNECTION: &str = "incremental, one shared connection";
const PHASE_LOCKED: &str = "incremental, phase-locked";

/// How the simulated devices reach the server.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Connections {
    /// One TCP connection (HTTP/2) per device, as a fleet of exoskeletons connects.
    PerDevice,
    /// Every device's stream multiplexed on one HTTP/2 connection (a gateway): HTTP/2 coalesces
    /// their frames into fewer writes, which is cheaper than a fleet.
    Shared,
}

/// When the simulated devices send within a control period.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Pacing {
    /// Device d's control loop runs d/N of a period after device 0's (in up to 32 phase slots),
    /// as independently booted exoskeletons do: their loops are not synchronised.
    Staggered,
    /// Every device sends on the same tick: the worst case for tail latency (the last device of
    /// the burst waits for the whole burst).
    Locked,
}

/// The shape of a load: how devices connect and when they send.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
struct Load {
    connections: Connections,
    pacing: Pacing,
}

/// A fleet: a connection per device, control loops out of phase.
const FLEET: Load = Load {
    connections: Connections::PerDevice,
    pacing: Pacing::Staggered,
};

/// Phase slots of a staggered load.
const PHASE_SLOTS: usize = 32;

/// Longest wait for one stream of a load level to open.
const OPEN_TIMEOUT: Duration = Duration::from_secs(10);

/// N devices streaming one sample per frame at `rate` to `addr` for `seconds`; latency from the
/// send of each window's last sample to its decision.
#[allow(clippy::too_many_arguments)]
async fn run_level(
    addr: &str,
    model: &str,
    devices: usize,
    rate: f64,
    hop: usize,
    seconds: f64,
    data: &[Arc<Vec<f32>>],
    load: Load,
) -> anyhow::Result<LevelSamples> {
    let period = Duration::from_secs_f64(1.0 / rate);
    let warmup = Duration::from_secs_f64(1.5);
    let total = Duration::from_secs_f64(seconds) + warmup;
    let endpoint = tonic::transport::Channel::from_shared(format!("http://{addr}"))?
        .tcp_nodelay(true)
        .connect_timeout(Duration::from_secs(5));
    let shared = match load.connections {
        Connections::Shared => Some(endpoint.connect().await?),
        Connections::PerDevice => None,
    };
    let mut senders = Vec::with_capacity(devices);
    let mut receivers = Vec::with_capacity(devices);
    let start = Instant::now();
    // send_times[d][seq] for the latency of the decision at seq.
    let steps = (total.as_secs_f64() * SAMPLE_RATE).ceil() as usize + 2 + hop;
    let times: Arc<Vec<std::sync::Mutex<Vec<Option<Instant>>>>> = Arc::new(
        (0..devices)
            .map(|_| std::sync::Mutex::new(vec![None; steps]))
            .collect(),
    );
    for d in 0..devices {
        let (tx, rx) = mpsc::channel::<pb::StreamRequest>(1024);
        tx.send(pb::StreamRequest {
            msg: Some(pb::stream_request::Msg::Open(pb::Open {
                device_id: format!("bench-{d}"),
                model: model.into(),
                version: 0,
                channels: channel_names(),
                sample_rate_hz: SAMPLE_RATE,
                hop: hop as u32,
            })),
        })
        .await?;
        let channel = match &shared {
            Some(c) => c.clone(),
            None => endpoint
                .connect()
                .await
                .with_context(|| format!("connecting device {d}"))?,
        };
        let mut client = pb::gate_client::GateClient::new(channel);
        // Bounded: a stream past the server's per-connection limit would wait for a slot forever.
        let resp = tokio::time::timeout(OPEN_TIMEOUT, client.stream(ReceiverStream::new(rx)))
            .await
            .map_err(|_| anyhow::anyhow!("stream {d} did not open within {OPEN_TIMEOUT:?}"))?
            .with_context(|| format!("opening stream {d}"))?;
        senders.push(tx);
        receivers.push(resp.into_inner());
    }
    let mut handles = Vec::new();
    for (d, mut rx) in receivers.into_iter().enumerate() {
        let times = times.clone();
        handles.push(tokio::spawn(async move {
            let mut lat = Vec::new();
            let mut server = Vec::new();
            let mut missed = 0usize;
            let mut got = 0usize;
            while let Ok(Ok(Some(dec))) =
                tokio::time::timeout(Duration::from_secs(5), rx.message()).await
            {
                let now = Instant::now();
                let sent = times[d]
                    .lock()
                    .ok()
                    .and_then(|t| t.get(dec.seq as usize).copied().flatten());
                if let Some(sent) = sent
                    && sent.duration_since(start) >= warmup
                {
                    got += 1;
                    let l = now.duration_since(sent);
                    if dec.reason == pb::Reason::Deadline as i32 || l > period {
                        missed += 1;
                    }
                    lat.push(l.as_secs_f64() * 1000.0);
                    server.push(dec.server_latency_us as f64 / 1000.0);
                }
            }
            (lat, server, missed, got)
        }));
    }
    // One pacing thread for all devices (a thread, not a tokio timer: tokio's timer wheel has 1 ms
    // granularity, and the phase slots are 0.18 ms apart at 175 Hz). Each tick (the device's
    // control period) sends, per device, the sensor samples that arrived since the previous tick:
    // one at a 175 Hz loop, one or two at 105 Hz (5 samples per 3 frames), like a controller
    // reading a 175 Hz boot. Staggered devices send in their phase slot of the period.
    let slots = match load.pacing {
        Pacing::Staggered => devices.clamp(1, PHASE_SLOTS),
        Pacing::Locked => 1,
    };
    let data: Vec<Arc<Vec<f32>>> = data.to_vec();
    let expected = tokio::task::spawn_blocking(move || {
        let mut expected = 0usize;
        let mut sent = 0usize;
        'ticks: for tick in 0u32.. {
            let due = (((tick + 1) as f64) * SAMPLE_RATE / rate).floor() as usize;
            let due = due.min(steps - 2 - hop);
            if due <= sent {
                continue;
            }
            for slot in 0..slots {
                let at = start + period * tick + period * slot as u32 / slots as u32;
                let now = Instant::now();
                if at > now {
                    std::thread::sleep(at - now);
                }
                let now = Instant::now();
                if now.duration_since(start) > total {
                    break 'ticks;
                }
                for (d, tx) in senders.iter().enumerate().skip(slot).step_by(slots) {
                    // Devices are not phase-locked: device d's sample counter runs `d % hop`
                    // samples ahead, so with hop > 1 their decisions fall on different ticks.
                    let lead = d % hop;
                    let (from, to) = (if sent == 0 { 0 } else { sent + lead }, due + lead);
                    let src = &data[d % data.len()];
                    let rows = src.len() / 16;
                    let mut samples = Vec::with_capacity((to - from) * 16);
                    for seq in from..to {
                        let row = (seq + d * 37) % rows;
                        samples.extend_from_slice(&src[row * 16..(row + 1) * 16]);
                    }
                    if let Ok(mut t) = times[d].lock() {
                        for sent_at in &mut t[from..to] {
                            *sent_at = Some(now);
                        }
                    }
                    let _ = tx.try_send(pb::StreamRequest {
                        msg: Some(pb::stream_request::Msg::Frames(pb::Frames {
                            seq: from as u64,
                            samples,
                        })),
                    });
                    if now.duration_since(start) >= warmup {
                        expected += (from..to)
                            .filter(|&q| q >= 174 && (q - 174).is_multiple_of(hop))
                            .count();
                    }
                }
            }
            sent = due;
            if sent >= steps - 2 - hop {
                break;
            }
        }
        // Dropping the senders ends the streams.
        drop(senders);
        expected
    })
    .await?;
    let mut out = LevelSamples::default();
    for h in handles {
        let (l, sv, m, g) = h.await?;
        out.latency_ms.extend(l);
        out.server_ms.extend(sv);
        out.missed += m;
        out.got += g;
    }
    out.lost = expected.saturating_sub(out.got);
    Ok(out)
}

/// What one load level recorded.
#[derive(Debug, Default)]
struct LevelSamples {
    /// Client send of the window's last sample to decision received.
    latency_ms: Vec<f64>,
    /// The server's own `server_latency_us` (window complete to decision sent).
    server_ms: Vec<f64>,
    missed: usize,
    got: usize,
    lost: usize,
}

#[allow(clippy::too_many_arguments)]
/// One sweep: which server, in which mode, at which rate and hop, over which device counts.
#[derive(Debug, Clone, Copy)]
struct SweepSpec<'a> {
    server: &'a str,
    mode: &'a str,
    model: &'a str,
    rate: f64,
    hop: usize,
    counts: &'a [usize],
    load: Load,
}

/// What every sweep of a run shares: how to start servers, the load data, the level length.
struct Bench<'a> {
    exe: &'a Path,
    cfg: &'a BenchConfig,
    data: Vec<Arc<Vec<f32>>>,
}

impl Bench<'_> {
    async fn sweep(
        &self,
        spec: SweepSpec<'_>,
        start_server: &dyn Fn() -> anyhow::Result<ServerProc>,
    ) -> anyhow::Result<Sweep> {
        sweep(spec, start_server, self.cfg.seconds, &self.data).await
    }
}

async fn sweep(
    spec: SweepSpec<'_>,
    start_server: &dyn Fn() -> anyhow::Result<ServerProc>,
    seconds: f64,
    data: &[Arc<Vec<f32>>],
) -> anyhow::Result<Sweep> {
    let SweepSpec {
        server,
        mode,
        model,
        rate,
        hop,
        counts,
        load,
    } = spec;
    let period_ms = 1000.0 / rate;
    let mut levels = Vec::new();
    let (mut best, mut best_server) = (0, 0);
    for &n in counts {
        // A level that fails is run once more on a fresh server: one stall of this shared machine
        // (tens of ms, seen at light load) must not end a sweep. The second run is kept.
        let mut attempt = 0;
        let (level, within, server_within) = loop {
            attempt += 1;
            let proc = start_server()?;
            let batches0 = level_batches(&proc).await;
            let (cpu0, _) = proc.usage();
            let gen0 = cpu_seconds(SELF_STAT);
            let t0 = Instant::now();
            let mut rec = run_level(&proc.addr, model, n, rate, hop, seconds, data, load).await?;
            let wall = t0.elapsed().as_secs_f64();
            let (cpu1, rss) = proc.usage();
            let gen1 = cpu_seconds(SELF_STAT);
            let batches1 = level_batches(&proc).await;
            drop(proc);
            let mean_batch = match (batches0, batches1) {
                (Some((s0, n0)), Some((s1, n1))) if n1 > n0 => (s1 - s0) / (n1 - n0),
                _ => f64::NAN,
            };
            let cpu_percent = 100.0 * (cpu1 - cpu0) / wall;
            let decisions_per_s = rec.got as f64 / seconds;
            rec.latency_ms.sort_by(f64::total_cmp);
            rec.server_ms.sort_by(f64::total_cmp);
            let lat = &rec.latency_ms;
            let p99 = percentile(lat, 0.99);
            let server_p99 = percentile(&rec.server_ms, 0.99);
            let complete = !lat.is_empty() && rec.lost * 100 <= rec.got.max(1);
            let within = complete && p99 <= period_ms;
            // The transport floor does no work of its own to hold a level to: its sweep ends
            // where the end-to-end latency fails.
            let server_within = complete && server_p99 <= period_ms && !is_floor(server);
            let level = Level {
                server: server.into(),
                mode: mode.into(),
                rate_hz: rate,
                hop,
                devices: n,
                decisions: rec.got,
                decisions_per_s,
                p50_ms: percentile(lat, 0.5),
                p90_ms: percentile(lat, 0.9),
                p99_ms: p99,
                max_ms: lat.last().copied().unwrap_or(f64::NAN),
                server_p50_ms: percentile(&rec.server_ms, 0.5),
                server_p99_ms: server_p99,
                missed: rec.missed,
                lost: rec.lost,
                cpu_percent,
                load_cpu_percent: 100.0 * (gen1 - gen0) / wall,
                server_cpu_us_per_decision: cpu_percent * 1e4 / decisions_per_s,
                mean_batch,
                rss_mb: rss,
                within_period: within,
                attempts: attempt,
            };
            eprintln!(
                "{server:8} {mode:12} {rate:>5} Hz hop {hop}: {n:>4} devices  p50 {:.2} ms  p99 {:.2} ms  max {:.1} ms  server p99 {:.2} ms  {:.0} decisions/s  missed {}  lost {}  cpu {:.0}% ({:.0} us a decision, mean batch {:.1}; load generator {:.0}%)  rss {:.0} MB",
                level.p50_ms,
                level.p99_ms,
                level.max_ms,
                level.server_p99_ms,
                level.decisions_per_s,
                level.missed,
                level.lost,
                level.cpu_percent,
                level.server_cpu_us_per_decision,
                level.mean_batch,
                level.load_cpu_percent,
                level.rss_mb
            );
            if within || attempt == 2 {
                break (level, within, server_within);
            }
            eprintln!("  (level failed; running it once more)");
        };
        levels.push(level);
        if within {
            best = n;
        }
        if server_within {
            best_server = n;
        }
        if !within && !server_within {
            break;
        }
    }
    Ok(Sweep {
        server: server.into(),
        mode: mode.into(),
        rate_hz: rate,
        hop,
        period_ms,
        max_devices_within_period: best,
        max_devices_server_within_period: best_server,
        levels,
    })
}

/// Open `streams` idle incremental streams on a fresh server and read its memory.
async fn memory_check(
    exe: &Path,
    cfg: &BenchConfig,
    streams: usize,
) -> anyhow::Result<MemoryCheck> {
    let proc = exogate_proc(exe, cfg, true)?;
    tokio::time::sleep(Duration::from_millis(500)).await;
    let (_, idle) = proc.usage();
    // A connection per stream, as a fleet connects (HTTP/2 buffers per connection included).
    let endpoint = tonic::transport::Channel::from_shared(format!("http://{}", proc.addr))?;
    let mut keep = Vec::new();
    for d in 0..streams {
        let (tx, rx) = mpsc::channel::<pb::StreamRequest>(4);
        tx.send(pb::StreamRequest {
            msg: Some(pb::stream_request::Msg::Open(pb::Open {
                device_id: format!("mem-{d}"),
                model: "ensemble-gait-phase".into(),
                version: 0,
                channels: channel_names(),
                sample_rate_hz: 175.0,
                hop: 1,
            })),
        })
        .await?;
        // One sample makes the stream allocate its ring and incremental state.
        tx.send(pb::StreamRequest {
            msg: Some(pb::stream_request::Msg::Frames(pb::Frames {
                seq: 0,
                samples: vec![0.05; 16],
            })),
        })
        .await?;
        let channel = endpoint.connect().await?;
        let resp = pb::gate_client::GateClient::new(channel.clone())
            .stream(ReceiverStream::new(rx))
            .await?;
        keep.push((tx, resp.into_inner(), channel));
    }
    tokio::time::sleep(Duration::from_millis(500)).await;
    let (_, open) = proc.usage();
    let model = GateModel::load(cfg.repository.join("ensemble-gait-phase").join("1"))?;
    let state = model.incremental.model().map_or(0, |t| t.state_bytes());
    drop(keep);
    Ok(MemoryCheck {
        streams,
        rss_idle_mb: idle,
        rss_open_mb: open,
        state_bytes_per_stream: state,
    })
}

/// [`batch_histogram`] of a server that has an HTTP address and answers (the peer has none).
async fn level_batches(proc: &ServerProc) -> Option<(f64, f64)> {
    batch_histogram(proc.http.as_deref()?).await.ok()
}

/// `(sum, count)` of the gait ensemble's `exogate_batch_size` histogram, scraped over HTTP.
async fn batch_histogram(http: &str) -> anyhow::Result<(f64, f64)> {
    use tokio::io::{AsyncReadExt, AsyncWriteExt};
    let mut s = tokio::net::TcpStream::connect(http).await?;
    s.write_all(
        format!("GET /metrics HTTP/1.1\r\nHost: {http}\r\nConnection: close\r\n\r\n").as_bytes(),
    )
    .await?;
    let mut buf = String::new();
    s.read_to_string(&mut buf).await?;
    let value = |name: &str| -> f64 {
        buf.lines()
            .find(|l| l.starts_with(name) && l.contains("model=\"ensemble-gait-phase\""))
            .and_then(|l| l.rsplit(' ').next()?.parse().ok())
            .unwrap_or(0.0)
    };
    Ok((
        value("exogate_batch_size_sum"),
        value("exogate_batch_size_count"),
    ))
}

/// Throughput of the full-window server at `--max-batch batch`: `batch` streams, each keeping
/// two whole windows in flight, for `seconds` after a second of warm-up.
async fn overhead_at(
    exe: &Path,
    cfg: &BenchConfig,
    batch: usize,
    ceiling: &Ceiling,
    data: &[Arc<Vec<f32>>],
) -> anyhow::Result<Overhead> {
    let mut cmd = Command::new(exe);
    cmd.args([
        "serve",
        "--grpc-addr",
        "127.0.0.1:0",
        "--http-addr",
        "127.0.0.1:0",
    ])
    .args(["--full-window", "--no-zenoh", "--deadline-ms", "2000"])
    // Throughput, not real time: the streams keep whole windows in flight as fast as they are
    // answered, which the real-time budget would refuse (an older build has no budget).
    .args(if cfg.server_exe.is_none() {
        &["--burst-s", "inf"][..]
    } else {
        &[][..]
    })
    .args([
        "--max-batch",
        &batch.to_string(),
        "--window-max-wait-us",
        "5000",
    ])
    .arg("--repository")
    .arg(&cfg.repository)
    .arg("--intra-threads")
    .arg(cfg.intra_threads.to_string())
    .env("RUST_LOG", "warn");
    let proc = ServerProc::spawn_exogate(cmd)?;
    let http = proc
        .http
        .clone()
        .context("the server printed no HTTP address")?;
    let channel = tonic::transport::Channel::from_shared(format!("http://{}", proc.addr))?
        .connect()
        .await?;
    let counted = Arc::new(std::sync::atomic::AtomicU64::new(0));
    let stop = tokio_util::sync::CancellationToken::new();
    let window = 175usize;
    let mut tasks = Vec::new();
    for d in 0..batch {
        let (tx, rx) = mpsc::channel::<pb::StreamRequest>(8);
        tx.send(pb::StreamRequest {
            msg: Some(pb::stream_request::Msg::Open(pb::Open {
                device_id: format!("tput-{d}"),
                model: "ensemble-gait-phase".into(),
                version: 0,
                channels: channel_names(),
                sample_rate_hz: SAMPLE_RATE,
                hop: 1,
            })),
        })
        .await?;
        let mut inbound = pb::gate_client::GateClient::new(channel.clone())
            .stream(ReceiverStream::new(rx))
            .await?
            .into_inner();
        let src = data[d % data.len()].clone();
        let (counted, stop) = (counted.clone(), stop.clone());
        tasks.push(tokio::spawn(async move {
            let rows = src.len() / 16 - window;
            let mut seq = window as u64 - 1;
            let msg = |seq: u64| {
                let from = (seq as usize + 1 - window) % rows;
                pb::StreamRequest {
                    msg: Some(pb::stream_request::Msg::Window(pb::Window {
                        seq,
                        data: src[from * 16..(from + window) * 16].to_vec(),
                    })),
                }
            };
            for _ in 0..2 {
                if tx.send(msg(seq)).await.is_err() {
                    return;
                }
                seq += 1;
            }
            while !stop.is_cancelled() {
                match inbound.message().await {
                    Ok(Some(_)) => {
                        counted.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
                        if tx.send(msg(seq)).await.is_err() {
                            return;
                        }
                        seq += 1;
                    }
                    _ => return,
                }
            }
        }));
    }
    tokio::time::sleep(Duration::from_secs(1)).await;
    let (sum0, n0) = batch_histogram(&http).await?;
    let (cpu0, _) = proc.usage();
    let c0 = counted.load(std::sync::atomic::Ordering::Relaxed);
    let t0 = Instant::now();
    tokio::time::sleep(Duration::from_secs_f64(cfg.seconds.min(5.0))).await;
    let c1 = counted.load(std::sync::atomic::Ordering::Relaxed);
    let wall = t0.elapsed().as_secs_f64();
    let (cpu1, _) = proc.usage();
    let (sum1, n1) = batch_histogram(&http).await?;
    stop.cancel();
    drop(proc);
    for t in tasks {
        t.abort();
    }
    let windows_per_s = (c1 - c0) as f64 / wall;
    let cpu_percent = 100.0 * (cpu1 - cpu0) / wall;
    Ok(Overhead {
        max_batch: batch,
        streams: batch,
        windows_per_s,
        mean_batch: if n1 > n0 {
            (sum1 - sum0) / (n1 - n0)
        } else {
            f64::NAN
        },
        ceiling_per_s: ceiling.per_second,
        ratio: windows_per_s / ceiling.per_second,
        cpu_percent,
        cpu_us_per_window: cpu_percent * 1e4 / windows_per_s,
        ceiling_cpu_us_per_window: ceiling.cpu_us_per_item,
    })
}

fn exogate_proc(exe: &Path, cfg: &BenchConfig, incremental: bool) -> anyhow::Result<ServerProc> {
    exogate_proc_with(exe, cfg, incremental, None)
}

fn exogate_proc_with(
    exe: &Path,
    cfg: &BenchConfig,
    incremental: bool,
    routing: Option<&Path>,
) -> anyhow::Result<ServerProc> {
    let mut cmd = Command::new(exe);
    cmd.arg("serve");
    if let Some(r) = routing {
        cmd.arg("--routing").arg(r);
    }
    cmd.args([
        "--grpc-addr",
        "127.0.0.1:0",
        "--http-addr",
        "127.0.0.1:0",
        "--deadline-ms",
        "50",
    ])
    .arg("--repository")
    .arg(&cfg.repository)
    .arg("--intra-threads")
    .arg(cfg.intra_threads.to_string())
    .env("RUST_LOG", "warn");
    if !incremental {
        cmd.arg("--full-window");
    }
    cmd.args(&cfg.server_args);
    // No Zenoh session: the bench measures the gate path (telemetry publishing is measured by the
    // observability tests).
    cmd.arg("--no-zenoh");
    ServerProc::spawn_exogate(cmd)
}

/// The peer needs the venv's grpcio and the Python client's generated stubs: checked before
/// the run, not found after the exogate sweeps.
fn check_peer(cfg: &BenchConfig) -> anyhow::Result<()> {
    let out = Command::new(&cfg.python)
        .args([
            "-c",
            "import grpc, onnxruntime, numpy; from exogate_client._pb.exogate.v1 import gate_pb2",
        ])
        .output()
        .with_context(|| format!("cannot run {}", cfg.python.display()))?;
    if !out.status.success() {
        bail!(
            "the Python peer cannot start with {}: {}\ninstall the Python client (its stubs) into \
             the venv: {} -m pip install --no-build-isolation -e clients/python, or pass --skip-peer",
            cfg.python.display(),
            String::from_utf8_lossy(&out.stderr).trim(),
            cfg.python.display()
        );
    }
    Ok(())
}

/// The `exogate` binary of this build: cargo puts every binary of the workspace in one directory.
pub fn server_beside_this_binary() -> anyhow::Result<PathBuf> {
    let me = std::env::current_exe().context("cannot locate this binary")?;
    let exe = me.with_file_name("exogate");
    anyhow::ensure!(
        exe.is_file(),
        "no exogate server beside {} (build it: cargo build --release -p exogate), or pass --server-exe",
        me.display()
    );
    Ok(exe)
}

/// The gait ensemble: every sweep's primary.
const BENCH_MODEL: &str = "ensemble-gait-phase";
/// The transport floor's sweeps ([`crate::floor`], its two shapes).
const FLOOR_DIRECT: &str = "floor-direct";
const FLOOR_TASK: &str = "floor-task";

fn is_floor(server: &str) -> bool {
    server == FLOOR_DIRECT || server == FLOOR_TASK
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

/// [`ClientCost`]: one device streams for `--seconds` (after 1.5 s of warm-up) through the Rust
/// client; the samples are pushed from a plain thread at the device rate, as a control loop would.
async fn client_cost(exe: &Path, cfg: &BenchConfig) -> anyhow::Result<ClientCost> {
    use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
    let proc = exogate_proc(exe, cfg, true)?;
    let channels = exo_data::exoboot_channels()
        .into_iter()
        .map(|c| c.name)
        .collect();
    let mut config = exogate_client::ClientConfig::new(
        format!("http://{}", proc.addr),
        "bench-client",
        BENCH_MODEL,
        channels,
        SAMPLE_RATE,
    );
    config.hop = 1;
    let client = exogate_client::GateClient::spawn(config)?;
    client.ready().await?;
    let data = walking_data(1).remove(0);
    let stop = Arc::new(AtomicBool::new(false));
    let sent = Arc::new(AtomicU64::new(0));
    let pusher = {
        let (client, stop, sent) = (client.clone(), stop.clone(), sent.clone());
        std::thread::spawn(move || {
            let width = exo_data::exoboot_channels().len();
            let rows = data.len() / width;
            let start = Instant::now();
            let mut seq = 0u64;
            while !stop.load(Ordering::Relaxed) {
                let due = start + Duration::from_secs_f64(seq as f64 / SAMPLE_RATE);
                if let Some(wait) = due.checked_duration_since(Instant::now()) {
                    std::thread::sleep(wait);
                }
                let row = (seq as usize) % rows;
                if client
                    .push_samples(seq, &data[row * width..(row + 1) * width])
                    .is_ok()
                {
                    sent.fetch_add(1, Ordering::Relaxed);
                }
                seq += 1;
            }
        })
    };
    tokio::time::sleep(Duration::from_millis(1500)).await;
    let (server0, _) = proc.usage();
    let (me0, sent0, got0) = (
        cpu_seconds(SELF_STAT),
        sent.load(Ordering::Relaxed),
        client.stats().decisions,
    );
    let t0 = Instant::now();
    tokio::time::sleep(Duration::from_secs_f64(cfg.seconds)).await;
    let (server1, _) = proc.usage();
    let (me1, sent1, got1) = (
        cpu_seconds(SELF_STAT),
        sent.load(Ordering::Relaxed),
        client.stats().decisions,
    );
    let seconds = t0.elapsed().as_secs_f64();
    stop.store(true, Ordering::Relaxed);
    let _ = pusher.join();
    client.close();
    let (messages, decisions) = (sent1 - sent0, got1 - got0);
    anyhow::ensure!(
        messages > 0 && decisions > 0,
        "the client sent {messages} messages and got {decisions} decisions"
    );
    let c = ClientCost {
        seconds,
        messages,
        decisions,
        client_cpu_us_per_message: (me1 - me0) * 1e6 / messages as f64,
        server_cpu_us_per_decision: (server1 - server0) * 1e6 / decisions as f64,
    };
    eprintln!(
        "client: {} messages, {} decisions in {:.1} s: client {:.1} us CPU per message, server {:.1} us per decision",
        c.messages,
        c.decisions,
        c.seconds,
        c.client_cpu_us_per_message,
        c.server_cpu_us_per_decision
    );
    Ok(c)
}

/// The in-process ceiling (raw ONNX Runtime and the incremental step), printed as it goes.
fn measure_ceiling(cfg: &BenchConfig) -> anyhow::Result<Vec<Ceiling>> {
    eprintln!("ceiling: raw ONNX Runtime and incremental step throughput");
    let ceiling = tokio::task::block_in_place(|| ceilings(cfg))?;
    for c in &ceiling {
        eprintln!(
            "  {:22} {:12} batch {:>3}: {:>10.0}/s",
            c.model, c.mode, c.batch, c.per_second
        );
    }
    Ok(ceiling)
}

impl Bench<'_> {
    /// The server alone at 175 and 105 Hz: incremental hop 1 (at 175 Hz also over one shared
    /// connection and phase-locked), full-window hop 1 and 5.
    async fn server_sweeps(&self, counts: &Counts) -> anyhow::Result<Vec<Sweep>> {
        let inc = || exogate_proc(self.exe, self.cfg, true);
        let full = || exogate_proc(self.exe, self.cfg, false);
        let spec = |mode, rate, hop, counts, load| SweepSpec {
            server: "exogate",
            mode,
            model: BENCH_MODEL,
            rate,
            hop,
            counts,
            load,
        };
        let mut sweeps = Vec::new();
        for rate in [175.0, 105.0] {
            if self.cfg.runs("incremental") {
                let s = spec("incremental", rate, 1, counts.incremental, FLEET);
                sweeps.push(self.sweep(s, &inc).await?);
            }
            if self.cfg.runs("incremental") && rate == 175.0 {
                // The same load over one shared HTTP/2 connection (what per-connection costs),
                // and with every device sending on the same tick (the worst case of tail latency).
                let shared = Load {
                    connections: Connections::Shared,
                    pacing: Pacing::Staggered,
                };
                let locked = Load {
                    connections: Connections::PerDevice,
                    pacing: Pacing::Locked,
                };
                // One connection carries at most the server's per-connection stream limit (its
                // default: the servers under test run with it).
                let per_connection = exogate::server::ConnectionLimits::default()
                    .max_streams_per_connection as usize;
                let shared_counts = counts
                    .incremental
                    .iter()
                    .position(|&n| n > per_connection)
                    .map_or(counts.incremental, |i| &counts.incremental[..i]);
                for (mode, load, c) in [
                    (SHARED_CONNECTION, shared, shared_counts),
                    (PHASE_LOCKED, locked, counts.incremental),
                ] {
                    let s = spec(mode, rate, 1, c, load);
                    sweeps.push(self.sweep(s, &inc).await?);
                }
            }
            if self.cfg.runs("full-window") {
                for (hop, c) in [(1, counts.full_hop1), (5, counts.full_hop5)] {
                    let s = spec("full-window", rate, hop, c, FLEET);
                    sweeps.push(self.sweep(s, &full).await?);
                }
            }
        }
        Ok(sweeps)
    }

    /// The incremental load (175 Hz, hop 1, a connection per device) against the transport floor
    /// ([`crate::floor`]) in both its shapes: what the server's transport costs per decision.
    async fn floor_sweeps(&self, counts: &Counts) -> anyhow::Result<Vec<Sweep>> {
        let lab = std::env::current_exe().context("cannot find this binary (the floor server)")?;
        let mut sweeps = Vec::new();
        for (server, shape) in [(FLOOR_DIRECT, "direct"), (FLOOR_TASK, "task")] {
            let start = || {
                let mut cmd = Command::new(&lab);
                cmd.args(["floor", "--grpc-addr", "127.0.0.1:0", "--shape", shape])
                    .env("RUST_LOG", "warn");
                ServerProc::spawn(cmd)
            };
            let spec = SweepSpec {
                server,
                mode: "incremental",
                model: BENCH_MODEL,
                rate: 175.0,
                hop: 1,
                counts: counts.incremental,
                load: FLEET,
            };
            sweeps.push(self.sweep(spec, &start).await?);
        }
        Ok(sweeps)
    }

    /// The same incremental load with the other three architectures as shadows (the live A/B),
    /// at coarser hops: full-window shadows score one window per `hop` samples.
    async fn shadow_sweep(&self, counts: &Counts) -> anyhow::Result<Sweep> {
        std::fs::create_dir_all(&self.cfg.out)?;
        let routing = self.cfg.out.join("bench-routing.toml");
        std::fs::write(&routing, BENCH_ROUTING)?;
        let shadowed = || exogate_proc_with(self.exe, self.cfg, true, Some(&routing));
        let spec = SweepSpec {
            server: "exogate",
            mode: "incremental+shadows",
            model: "bench-shadows",
            rate: 175.0,
            hop: 1,
            counts: counts.incremental,
            load: FLEET,
        };
        self.sweep(spec, &shadowed).await
    }

    /// Server windows/s against the raw ONNX Runtime ceiling at batch 8, 32 and 64.
    async fn overhead(&self, ceiling: &[Ceiling]) -> Vec<Overhead> {
        let mut overhead = Vec::new();
        for batch in [8, 32, 64] {
            let Some(c) = ceiling
                .iter()
                .find(|c| c.model == BENCH_MODEL && c.mode == "full-window" && c.batch == batch)
            else {
                continue;
            };
            match overhead_at(self.exe, self.cfg, batch, c, &self.data).await {
                Ok(o) => {
                    eprintln!(
                        "overhead batch {batch}: {:.0} windows/s (mean batch {:.1}) vs ceiling {:.0}: {:.2}; CPU per window {:.0} us vs {:.0} us",
                        o.windows_per_s,
                        o.mean_batch,
                        o.ceiling_per_s,
                        o.ratio,
                        o.cpu_us_per_window,
                        o.ceiling_cpu_us_per_window
                    );
                    overhead.push(o);
                }
                Err(e) => eprintln!("overhead at batch {batch} failed: {e:#}"),
            }
        }
        overhead
    }

    /// The Python peer under the full-window loads. A failing peer loses its own figures, not
    /// the run's.
    async fn peer_sweeps(&self, counts: &Counts) -> Vec<Sweep> {
        let cfg = self.cfg;
        let peer = || {
            let mut cmd = Command::new(&cfg.python);
            cmd.arg(&cfg.peer_script)
                .arg("--repository")
                .arg(&cfg.repository)
                .args(["--port", "0"]);
            ServerProc::spawn(cmd)
        };
        let mut sweeps = Vec::new();
        for rate in [175.0, 105.0] {
            for (hop, c) in [(1, counts.peer_hop1), (5, counts.peer_hop5)] {
                let spec = SweepSpec {
                    server: "peer",
                    mode: "full-window",
                    model: BENCH_MODEL,
                    rate,
                    hop,
                    counts: c,
                    load: FLEET,
                };
                match self.sweep(spec, &peer).await {
                    Ok(w) => sweeps.push(w),
                    Err(e) => {
                        eprintln!("the peer failed: {e:#}");
                        return sweeps;
                    }
                }
            }
        }
        sweeps
    }
}

/// The run's ratios: exogate against the peer and against the ceiling, per-connection against
/// shared, with shadows against without.
fn ratios(sweeps: &[Sweep], ceiling: &[Ceiling], overhead: &[Overhead]) -> BTreeMap<String, f64> {
    let mut ratios = BTreeMap::new();
    let best = |server: &str, mode: &str, rate: f64, hop: usize, by_server: bool| {
        sweeps
            .iter()
            .find(|w| w.server == server && w.mode == mode && w.rate_hz == rate && w.hop == hop)
            .map(|w| {
                if by_server {
                    w.max_devices_server_within_period
                } else {
                    w.max_devices_within_period
                }
            })
    };
    let full_ceiling = ceiling
        .iter()
        .filter(|c| c.model == BENCH_MODEL && c.mode == "full-window")
        .map(|c| c.per_second)
        .fold(0.0f64, f64::max);
    for (by_server, what) in [(false, "end to end"), (true, "server latency")] {
        for rate in [175.0, 105.0] {
            for hop in [1usize, 5] {
                let e = best("exogate", "full-window", rate, hop, by_server);
                if let (Some(e), Some(p)) = (e, best("peer", "full-window", rate, hop, by_server)) {
                    ratios.insert(
                        format!("devices exogate full-window / peer, {rate} Hz hop {hop} ({what})"),
                        e as f64 / (p.max(1) as f64),
                    );
                }
                if let Some(e) = e {
                    let allowed = full_ceiling / (SAMPLE_RATE / hop as f64);
                    ratios.insert(
                        format!("devices full-window / ceiling-allowed ({allowed:.1}), {rate} Hz hop {hop} ({what})"),
                        e as f64 / allowed,
                    );
                }
            }
            if let (Some(e), Some(p)) = (
                best("exogate", "incremental", rate, 1, by_server),
                best("peer", "full-window", rate, 1, by_server),
            ) {
                ratios.insert(
                    format!(
                        "devices exogate incremental / peer full-window, {rate} Hz hop 1 ({what})"
                    ),
                    e as f64 / (p.max(1) as f64),
                );
            }
        }
    }
    for o in overhead {
        ratios.insert(
            format!(
                "server windows/s / raw ONNX Runtime at batch {} (full-window)",
                o.max_batch
            ),
            o.ratio,
        );
        ratios.insert(
            format!(
                "server CPU per window / raw ONNX Runtime CPU per window at batch {} (full-window, windows in flight)",
                o.max_batch
            ),
            o.cpu_us_per_window / o.ceiling_cpu_us_per_window,
        );
    }
    // What the server spends per decision against what the model itself costs, at the largest
    // level each exogate sweep ran.
    let exogate_sweep = |mode: &str, rate: f64, hop: usize| {
        sweeps
            .iter()
            .find(|w| w.server == "exogate" && w.mode == mode && w.rate_hz == rate && w.hop == hop)
    };
    let kernel_64 = ceiling
        .iter()
        .find(|c| c.model == BENCH_MODEL && c.mode == "incremental" && c.batch == 64);
    if let (Some(l), Some(k)) = (
        exogate_sweep("incremental", 175.0, 1).and_then(|w| w.levels.last()),
        kernel_64,
    ) {
        ratios.insert(
            "incremental server CPU per decision / step kernel CPU per sample at batch 64, 175 Hz hop 1 (largest level run)".into(),
            l.server_cpu_us_per_decision / k.cpu_us_per_item,
        );
        // The same level against the transport floor: what a decision's transport costs without
        // a model, and what the server spends besides it, both in step kernels.
        for floor in [FLOOR_DIRECT, FLOOR_TASK] {
            let Some(f) = sweeps
                .iter()
                .filter(|w| w.server == floor)
                .flat_map(|w| &w.levels)
                .find(|f| f.devices == l.devices)
            else {
                continue;
            };
            ratios.insert(
                format!("{floor} CPU per decision / step kernel CPU per sample at batch 64, 175 Hz hop 1 ({} devices)", l.devices),
                f.server_cpu_us_per_decision / k.cpu_us_per_item,
            );
            ratios.insert(
                format!("(incremental server - {floor}) CPU per decision / step kernel CPU per sample at batch 64, 175 Hz hop 1 ({} devices)", l.devices),
                (l.server_cpu_us_per_decision - f.server_cpu_us_per_decision) / k.cpu_us_per_item,
            );
        }
    }
    let windows: Vec<(f64, f64)> = ceiling
        .iter()
        .filter(|c| c.model == BENCH_MODEL && c.mode == "full-window")
        .map(|c| (c.batch as f64, c.cpu_us_per_item))
        .collect();
    let paced = ceiling
        .iter()
        .find(|c| c.model == BENCH_MODEL && c.mode == PACED);
    for rate in [175.0, 105.0] {
        for hop in [1usize, 5] {
            let Some(sweep) = exogate_sweep("full-window", rate, hop) else {
                continue;
            };
            if let (Some(l), Some(p)) = (sweep.levels.first(), paced) {
                ratios.insert(
                    format!(
                        "full-window server CPU per decision / raw ONNX Runtime CPU per window paced at 175 Hz, {rate} Hz hop {hop} (lightest level, {} devices)",
                        l.devices
                    ),
                    l.server_cpu_us_per_decision / p.cpu_us_per_item,
                );
            }
            // The largest level whose windows nearly all ran: past it, windows that expire in
            // the queue are answered `deadline` without running, and a decision's CPU falls
            // below the model's.
            let Some(l) = sweep
                .levels
                .iter()
                .rev()
                .find(|l| l.decisions > 0 && l.missed * 100 < l.decisions)
            else {
                continue;
            };
            if let Some(raw) = at_batch(&windows, l.mean_batch) {
                ratios.insert(
                    format!(
                        "full-window server CPU per decision / raw ONNX Runtime CPU per window at the batch formed, {rate} Hz hop {hop} (largest level with < 1 % missed, {} devices)",
                        l.devices
                    ),
                    l.server_cpu_us_per_decision / raw,
                );
            }
        }
    }
    if let (Some(per_device), Some(one)) = (
        best("exogate", "incremental", 175.0, 1, false),
        best("exogate", SHARED_CONNECTION, 175.0, 1, false),
    ) {
        ratios.insert(
            "devices incremental, a connection per device / one shared connection, 175 Hz hop 1 (end to end)".into(),
            per_device as f64 / one.max(1) as f64,
        );
    }
    if let (Some(with), Some(without)) = (
        best("exogate", "incremental+shadows", 175.0, 1, false),
        best("exogate", "incremental", 175.0, 1, false),
    ) {
        ratios.insert(
            "devices incremental with 3 shadows / without, 175 Hz hop 1 (end to end)".into(),
            with as f64 / without.max(1) as f64,
        );
    }
    ratios
}

/// The value at `batch` of a curve measured at a few batch sizes (`(batch, value)`, ascending):
/// linear between the measured sizes, the nearest end outside them; `None` for a NaN batch or an
/// empty curve.
fn at_batch(curve: &[(f64, f64)], batch: f64) -> Option<f64> {
    if !batch.is_finite() {
        return None;
    }
    let (first, last) = (curve.first()?, curve.last()?);
    if batch <= first.0 {
        return Some(first.1);
    }
    curve
        .windows(2)
        .find(|w| batch <= w[1].0)
        .map(|w| w[0].1 + (w[1].1 - w[0].1) * (batch - w[0].0) / (w[1].0 - w[0].0))
        .or(Some(last.1))
}

fn chrono_now() -> String {
    Command::new("date")
        .args(["-u", "+%Y-%m-%dT%H:%M:%SZ"])
        .output()
        .ok()
        .and_then(|o| String::from_utf8(o.stdout).ok())
        .map(|s| s.trim().to_string())
        .unwrap_or_default()
}

fn machine() -> String {
    let cpu = std::fs::read_to_string("/proc/cpuinfo")
        .ok()
        .and_then(|s| {
            s.lines()
                .find(|l| l.starts_with("model name"))
                .map(|l| l.split(':').nth(1).unwrap_or("").trim().to_string())
        })
        .unwrap_or_default();
    let cores = std::thread::available_parallelism()
        .map(|n| n.get())
        .unwrap_or(0);
    format!("{cpu}, {cores} cores")
}

/// Markdown tables of the report.
pub fn markdown(r: &Report) -> String {
    use std::fmt::Write;
    let mut s = String::new();
    let _ = writeln!(
        s,
        "Machine: {}. Date: {}. {} s per load level. Server under test: `{}`.\n",
        r.machine, r.date, r.seconds_per_level, r.server_exe
    );
    let _ = writeln!(
        s,
        "### Ceiling (in-process, no server)\n\n| model | mode | batch | per second |\n|---|---|---|---|"
    );
    for c in &r.ceiling {
        let unit = if c.mode.starts_with("incremental") {
            "samples"
        } else {
            "windows"
        };
        let _ = writeln!(
            s,
            "| {} | {} | {} | {:.0} {unit} |",
            c.model, c.mode, c.batch, c.per_second
        );
    }
    let _ = writeln!(
        s,
        "\n### Largest fleet within the control period (p99 latency <= 1 / rate)\n\nEnd to end: client send to decision received, the load generator sharing the two cores. Server: the server's own window-complete-to-decision-sent latency.\n\n| server | mode | rate | hop | devices (end to end) | devices (server latency) |\n|---|---|---|---|---|---|"
    );
    for w in &r.sweeps {
        let _ = writeln!(
            s,
            "| {} | {} | {} Hz | {} | {} | {} |",
            w.server,
            w.mode,
            w.rate_hz,
            w.hop,
            w.max_devices_within_period,
            w.max_devices_server_within_period
        );
    }
    let _ = writeln!(s, "\n### Ratios\n\n| ratio | value |\n|---|---|");
    for (k, v) in &r.ratios {
        let _ = writeln!(s, "| {k} | {v:.2} |");
    }
    if !r.overhead.is_empty() {
        let _ = writeln!(
            s,
            "\n### Server overhead (full-window, streams keeping whole windows in flight)\n\n| max batch | streams | server windows/s | mean batch formed | ceiling windows/s | ratio | server CPU % | server CPU us per window | ceiling CPU us per window |\n|---|---|---|---|---|---|---|---|---|"
        );
        for o in &r.overhead {
            let _ = writeln!(
                s,
                "| {} | {} | {:.0} | {:.1} | {:.0} | {:.2} | {:.0} | {:.0} | {:.0} |",
                o.max_batch,
                o.streams,
                o.windows_per_s,
                o.mean_batch,
                o.ceiling_per_s,
                o.ratio,
                o.cpu_percent,
                o.cpu_us_per_window,
                o.ceiling_cpu_us_per_window
            );
        }
    }
    if let Some(m) = &r.memory {
        let _ = writeln!(
            s,
            "\n### Memory\n\n{} open incremental streams: server RSS {:.0} MB (idle {:.0} MB); incremental state {} bytes per stream.",
            m.streams, m.rss_open_mb, m.rss_idle_mb, m.state_bytes_per_stream
        );
    }
    if let Some(c) = &r.client {
        let _ = writeln!(
            s,
            "\n### The Rust client\n\nOne device, 175 Hz, hop 1, {:.1} s: {} messages, {} decisions; client CPU {:.1} us per message, server CPU {:.1} us per decision.",
            c.seconds,
            c.messages,
            c.decisions,
            c.client_cpu_us_per_message,
            c.server_cpu_us_per_decision
        );
    }
    let _ = writeln!(
        s,
        "\n### Every load level\n\n| server | mode | rate | hop | devices | decisions/s | p50 ms | p90 ms | p99 ms | max ms | server p99 ms | missed | lost | server CPU % | server CPU us per decision | mean batch | load generator CPU % | RSS MB |\n|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"
    );
    for w in &r.sweeps {
        for l in &w.levels {
            let _ = writeln!(
                s,
                "| {} | {} | {} | {} | {} | {:.0} | {:.2} | {:.2} | {:.2} | {:.1} | {:.2} | {} | {} | {:.0} | {:.0} | {:.1} | {:.0} | {:.0} |",
                l.server,
                l.mode,
                l.rate_hz,
                l.hop,
                l.devices,
                l.decisions_per_s,
                l.p50_ms,
                l.p90_ms,
                l.p99_ms,
                l.max_ms,
                l.server_p99_ms,
                l.missed,
                l.lost,
                l.cpu_percent,
                l.server_cpu_us_per_decision,
                l.mean_batch,
                l.load_cpu_percent,
                l.rss_mb
            );
        }
    }
    s
}

/// p99 latency against devices, one line per sweep, as SVG.
pub fn svg(r: &Report) -> String {
    use std::fmt::Write;
    let (w, h, pad) = (760.0, 420.0, 60.0);
    let max_n = r
        .sweeps
        .iter()
        .flat_map(|s| s.levels.iter().map(|l| l.devices))
        .max()
        .unwrap_or(1) as f64;
    let max_ms = r
        .sweeps
        .iter()
        .flat_map(|s| s.levels.iter().map(|l| l.p99_ms))
        .filter(|v| v.is_finite())
        .fold(10.0f64, f64::max)
        .min(100.0);
    let x = |n: f64| pad + (w - 2.0 * pad) * (n.max(1.0).ln() / max_n.max(2.0).ln());
    let y = |ms: f64| h - pad - (h - 2.0 * pad) * (ms.min(max_ms) / max_ms);
    let colors = [
        "#1f77b4", "#ff7f0e", "#2ca02c", "#d62728", "#9467bd", "#8c564b", "#e377c2", "#7f7f7f",
        "#bcbd22", "#17becf",
    ];
    let mut s = String::new();
    let _ = writeln!(
        s,
        r#"<svg xmlns="http://www.w3.org/2000/svg" width="{w}" height="{h}" font-family="sans-serif" font-size="11">"#
    );
    let _ = writeln!(
        s,
        r#"<rect width="100%" height="100%" fill="white"/><text x="{pad}" y="20" font-size="14">p99 decision latency vs devices (log x)</text>"#
    );
    let _ = writeln!(
        s,
        r#"<line x1="{pad}" y1="{}" x2="{}" y2="{}" stroke="black"/><line x1="{pad}" y1="{pad}" x2="{pad}" y2="{}" stroke="black"/>"#,
        h - pad,
        w - pad,
        h - pad,
        h - pad
    );
    for p in [1000.0 / 175.0, 1000.0 / 105.0] {
        let _ = writeln!(
            s,
            r##"<line x1="{pad}" y1="{0}" x2="{1}" y2="{0}" stroke="#999" stroke-dasharray="4"/><text x="{2}" y="{0}">{p:.1} ms</text>"##,
            y(p),
            w - pad,
            w - pad + 2.0
        );
    }
    for t in [1.0, 10.0, 100.0, 1000.0] {
        if t <= max_n {
            let _ = writeln!(s, r#"<text x="{}" y="{}">{t}</text>"#, x(t), h - pad + 14.0);
        }
    }
    let _ = writeln!(
        s,
        r#"<text x="{}" y="{}">devices</text><text x="8" y="{pad}">ms</text>"#,
        w / 2.0,
        h - 20.0
    );
    for (i, sw) in r.sweeps.iter().enumerate() {
        let c = colors[i % colors.len()];
        let pts: Vec<String> = sw
            .levels
            .iter()
            .filter(|l| l.p99_ms.is_finite())
            .map(|l| format!("{:.1},{:.1}", x(l.devices as f64), y(l.p99_ms)))
            .collect();
        let _ = writeln!(
            s,
            r#"<polyline fill="none" stroke="{c}" stroke-width="2" points="{}"/>"#,
            pts.join(" ")
        );
        let _ = writeln!(
            s,
            r#"<text x="{}" y="{}" fill="{c}">{} {} {} Hz hop {}</text>"#,
            w - pad - 200.0,
            pad + 14.0 * i as f64,
            sw.server,
            sw.mode,
            sw.rate_hz,
            sw.hop
        );
    }
    s.push_str("</svg>\n");
    s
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
