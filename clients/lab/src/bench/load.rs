//! The load: devices streaming recorded walking to a server at one level, sweeps of levels until a target fails, the memory check, the batches formed, the overhead at a level, and the client's own cost.

use super::*;

/// The boots' sample rate (the default models are trained at it); the load's `rate` is the
/// device's control loop rate, i.e. how often it sends a frame and needs a decision.
pub(super) const SAMPLE_RATE: f64 = 175.0;

pub(super) fn channel_names() -> Vec<String> {
    exo_data::exoboot_channels()
        .into_iter()
        .map(|c| c.name)
        .collect()
}

/// 20 s of generated level walking per subject, one per device (cycled), row-major 16 channels.
pub(super) fn walking_data(subjects: usize) -> Vec<Arc<Vec<f32>>> {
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
pub(super) const SHARED_CONNECTION: &str = "incremental, one shared connection";

pub(super) const PHASE_LOCKED: &str = "incremental, phase-locked";

/// How the simulated devices reach the server.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(super) enum Connections {
    /// One TCP connection (HTTP/2) per device, as a fleet of exoskeletons connects.
    PerDevice,
    /// Every device's stream multiplexed on one HTTP/2 connection (a gateway): HTTP/2 coalesces
    /// their frames into fewer writes, which is cheaper than a fleet.
    Shared,
}

/// When the simulated devices send within a control period.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(super) enum Pacing {
    /// Device d's control loop runs d/N of a period after device 0's (in up to 32 phase slots),
    /// as independently booted exoskeletons do: their loops are not synchronised.
    Staggered,
    /// Every device sends on the same tick: the worst case for tail latency (the last device of
    /// the burst waits for the whole burst).
    Locked,
}

/// The shape of a load: how devices connect and when they send.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(super) struct Load {
    pub(super) connections: Connections,
    pub(super) pacing: Pacing,
}

/// A fleet: a connection per device, control loops out of phase.
pub(super) const FLEET: Load = Load {
    connections: Connections::PerDevice,
    pacing: Pacing::Staggered,
};

/// The torque profile the load's streams open (`exogate-lab bench --profile`; "": none), set
/// once at the start of a run: the controller's cost is measured by running the same bench with
/// and without it.
pub(super) static PROFILE: std::sync::OnceLock<String> = std::sync::OnceLock::new();

fn profile() -> String {
    PROFILE.get().cloned().unwrap_or_default()
}

/// Phase slots of a staggered load.
pub(super) const PHASE_SLOTS: usize = 32;

/// Longest wait for one stream of a load level to open.
pub(super) const OPEN_TIMEOUT: Duration = Duration::from_secs(10);

/// N devices streaming one sample per frame at `rate` to `addr` for `seconds`; latency from the
/// send of each window's last sample to its decision.
#[allow(clippy::too_many_arguments)]
pub(super) async fn run_level(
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
                device_id: format!("exo-bench-{d}"),
                model: model.into(),
                version: 0,
                channels: channel_names(),
                sample_rate_hz: SAMPLE_RATE,
                hop: hop as u32,
                profile: profile(),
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
pub(super) struct LevelSamples {
    /// Client send of the window's last sample to decision received.
    pub(super) latency_ms: Vec<f64>,
    /// The server's own `server_latency_us` (window complete to decision sent).
    pub(super) server_ms: Vec<f64>,
    pub(super) missed: usize,
    pub(super) got: usize,
    pub(super) lost: usize,
}

#[allow(clippy::too_many_arguments)]
/// One sweep: which server, in which mode, at which rate and hop, over which device counts.
#[derive(Debug, Clone, Copy)]
pub(super) struct SweepSpec<'a> {
    pub(super) server: &'a str,
    pub(super) mode: &'a str,
    pub(super) model: &'a str,
    pub(super) rate: f64,
    pub(super) hop: usize,
    pub(super) counts: &'a [usize],
    pub(super) load: Load,
}

/// What every sweep of a run shares: how to start servers, the load data, the level length.
pub(super) struct Bench<'a> {
    pub(super) exe: &'a Path,
    pub(super) cfg: &'a BenchConfig,
    pub(super) data: Vec<Arc<Vec<f32>>>,
}

impl Bench<'_> {
    pub(super) async fn sweep(
        &self,
        spec: SweepSpec<'_>,
        start_server: &dyn Fn() -> anyhow::Result<ServerProc>,
    ) -> anyhow::Result<Sweep> {
        sweep(spec, start_server, self.cfg.seconds, &self.data).await
    }
}

pub(super) async fn sweep(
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
pub(super) async fn memory_check(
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
                profile: String::new(),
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
pub(super) async fn level_batches(proc: &ServerProc) -> Option<(f64, f64)> {
    batch_histogram(proc.http.as_deref()?).await.ok()
}

/// `(sum, count)` of the gait ensemble's `exogate_batch_size` histogram, scraped over HTTP.
pub(super) async fn batch_histogram(http: &str) -> anyhow::Result<(f64, f64)> {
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
pub(super) async fn overhead_at(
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
                profile: String::new(),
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

/// [`ClientCost`]: one device streams for `--seconds` (after 1.5 s of warm-up) through the Rust
/// client; the samples are pushed from a plain thread at the device rate, as a control loop would.
pub(super) async fn client_cost(exe: &Path, cfg: &BenchConfig) -> anyhow::Result<ClientCost> {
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

impl Bench<'_> {
    /// The server alone at 175 and 105 Hz: incremental hop 1 (at 175 Hz also over one shared
    /// connection and phase-locked), full-window hop 1 and 5.
    pub(super) async fn server_sweeps(&self, counts: &Counts) -> anyhow::Result<Vec<Sweep>> {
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
    pub(super) async fn floor_sweeps(&self, counts: &Counts) -> anyhow::Result<Vec<Sweep>> {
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
    pub(super) async fn shadow_sweep(&self, counts: &Counts) -> anyhow::Result<Sweep> {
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
    pub(super) async fn overhead(&self, ceiling: &[Ceiling]) -> Vec<Overhead> {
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
    pub(super) async fn peer_sweeps(&self, counts: &Counts) -> Vec<Sweep> {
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
