//! Observability with real parts: the real server in-process on loopback with the real bundles,
//! a real Zenoh subscriber session (Rust, and Python's `eclipse-zenoh` from the project venv), a
//! real Prometheus server scraping `/metrics`, `promtool` on the shipped files, and the dashboard
//! in real headless Chromium (driven over the DevTools protocol on a pipe).
//!
//! Needs `prometheus`, `promtool` and `chromium` on PATH (tests/run.sh installs them) and the venv
//! of models/setup-venv.sh. Screenshots go to tests/output/ (gitignored).

#![allow(clippy::unwrap_used)]

use std::collections::BTreeMap;
use std::io::{BufRead, BufReader, Read, Write};
use std::net::SocketAddr;
use std::path::Path;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use exogate::telemetry::{DEFAULT_ZENOH_CONFIG, DecisionEncoding, TelemetryConfig, zenoh_config};
use exogate_proto::v1 as pb;
use exogate_testkit::*;
use serde_json::{Value, json};

const SERVER_ID: &str = "obs-test";

/// The shipped default Zenoh config, listening on `port` instead of 7447.
fn server_zenoh(port: u16) -> zenoh::Config {
    let text = DEFAULT_ZENOH_CONFIG.replace("tcp/127.0.0.1:7447", &format!("tcp/127.0.0.1:{port}"));
    assert_ne!(
        text, DEFAULT_ZENOH_CONFIG,
        "the default config listens on 7447"
    );
    zenoh_config(&text, false).unwrap()
}

/// A subscriber-side session: peer, no scouting, no listener, connecting to the server only.
fn client_zenoh(port: u16) -> zenoh::Config {
    let mut c = zenoh::Config::default();
    for (k, v) in [
        ("mode", "\"peer\"".to_string()),
        ("listen/endpoints", "[]".to_string()),
        ("connect/endpoints", format!("[\"tcp/127.0.0.1:{port}\"]")),
        ("scouting/multicast/enabled", "false".to_string()),
        ("scouting/gossip/enabled", "false".to_string()),
    ] {
        c.insert_json5(k, &v).unwrap();
    }
    c
}

fn obs_config(zenoh: Option<zenoh::Config>, encoding: DecisionEncoding) -> exogate::ServerConfig {
    let mut cfg = config(&repository());
    cfg.telemetry = TelemetryConfig {
        zenoh,
        server_id: SERVER_ID.into(),
        encoding,
        ..TelemetryConfig::default()
    };
    cfg
}

pub(crate) fn open_device(device: &str, hop: u32) -> pb::StreamRequest {
    let mut m = open_msg(MODEL, channels(), 175.0, hop);
    if let Some(pb::stream_request::Msg::Open(o)) = &mut m.msg {
        o.device_id = device.into();
    }
    m
}

/// `n` samples from `from`, the second half with an unusual (but in-range) pattern so that some
/// windows score out of distribution.
fn mixed(from: u64, n: u64) -> Vec<f32> {
    let mut v = synthetic(from, n);
    for (i, x) in v.iter_mut().enumerate() {
        let t = from + (i / 16) as u64;
        if t >= from + n / 2 {
            let ch = i % 16;
            let wobble = ((t as f32) * 0.9 + ch as f32 * 1.7).sin();
            *x = *x * 0.3 + wobble * if ch % 8 < 3 { 0.5 } else { 40.0 };
        }
    }
    v
}

/// The first `seconds` of a generated course session (exo-sim: walking with transitions to
/// out-of-distribution activities), row-major, the 16 standard channels.
fn course(seconds: usize) -> Vec<f32> {
    static COURSE: std::sync::OnceLock<Vec<f32>> = std::sync::OnceLock::new();
    let all = COURSE.get_or_init(|| {
        let dir = tempfile::tempdir().unwrap();
        let mut cfg = exo_sim::GenerateConfig::new(dir.path(), 7, exo_sim::Split::Course);
        cfg.subjects = Some(1);
        cfg.duration_s = Some(4.0);
        exo_sim::generate_split(&cfg).unwrap();
        let trial = exo_data::Dataset::open(dir.path())
            .unwrap()
            .load_trial(0)
            .unwrap();
        assert_eq!(trial.channels, 16);
        trial.data.clone()
    });
    all[..(seconds * 175 * 16).min(all.len())].to_vec()
}

/// Streams `data` from `device` (in frames of 25 samples, `pace` apart), then closes the stream
/// and returns every decision it got, in order.
async fn stream_paced(
    server: &exogate::RunningServer,
    device: &str,
    hop: u32,
    data: Vec<f32>,
    pace: Duration,
) -> Vec<pb::Decision> {
    let mut c = client(server).await;
    let mut s = open(&mut c, open_device(device, hop)).await.unwrap();
    let tx = s.tx.clone();
    let sender = tokio::spawn(async move {
        for (k, chunk) in data.chunks(25 * 16).enumerate() {
            tx.send(frames(k as u64 * 25, chunk.to_vec()))
                .await
                .unwrap();
            if !pace.is_zero() {
                tokio::time::sleep(pace).await;
            }
        }
    });
    sender.await.unwrap();
    drop(s.tx);
    let mut out = Vec::new();
    while let Some(d) = tokio::time::timeout(Duration::from_secs(60), s.rx.message())
        .await
        .expect("decisions keep coming")
        .unwrap()
    {
        out.push(d);
    }
    out
}

async fn stream_all(
    server: &exogate::RunningServer,
    device: &str,
    hop: u32,
    samples: u64,
) -> Vec<pb::Decision> {
    stream_paced(server, device, hop, mixed(0, samples), Duration::ZERO).await
}

/// A routing group: MODEL gates, `shadow` runs beside it at hop 25.
fn shadowed_group(shadow: &str) -> exogate_core::routing::Group {
    exogate_core::routing::Group {
        primaries: vec![exogate_core::routing::Arm {
            model: MODEL.into(),
            version: 0,
            weight: 1,
        }],
        shadows: vec![exogate_core::routing::Shadow {
            model: shadow.into(),
            version: 0,
            hop: 25,
        }],
    }
}

/// The JSON form the server publishes, rebuilt from a decision the client received.
fn expected_json(d: &pb::Decision) -> Value {
    exogate::telemetry::decision_json(d)
}

pub(crate) async fn until<T>(
    what: &str,
    limit: Duration,
    mut f: impl AsyncFnMut() -> Option<T>,
) -> T {
    let t0 = Instant::now();
    loop {
        if let Some(x) = f().await {
            return x;
        }
        assert!(t0.elapsed() < limit, "timed out waiting for {what}");
        tokio::time::sleep(Duration::from_millis(200)).await;
    }
}

/// Waits until the subscriber session sees a stats sample: then the server knows the
/// subscription and will route every later decision to it.
async fn wait_subscribed(
    sub: &zenoh::pubsub::Subscriber<zenoh::handlers::FifoChannelHandler<zenoh::sample::Sample>>,
) {
    let t0 = Instant::now();
    loop {
        let s = tokio::time::timeout(Duration::from_secs(20), sub.recv_async())
            .await
            .expect("a stats sample within 20 s")
            .unwrap();
        if s.key_expr().as_str().ends_with("/stats") {
            return;
        }
        assert!(t0.elapsed() < Duration::from_secs(20));
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn zenoh_subscribers_receive_exactly_the_streamed_decisions() {
    let port = free_port();
    // MODEL is routed to a group of its name with a shadow: the decisions carry shadow results.
    let mut cfg = obs_config(Some(server_zenoh(port)), DecisionEncoding::Json);
    cfg.routing
        .groups
        .insert(MODEL.into(), shadowed_group("ae-lof"));
    let server = start(cfg).await;
    let session = zenoh::open(client_zenoh(port)).await.unwrap();
    let sub = session
        .declare_subscriber(format!("exogate/{SERVER_ID}/**"))
        .await
        .unwrap();
    wait_subscribed(&sub).await;

    // The Python subscriber (eclipse-zenoh) on the same keys.
    let py = root().join(".venv/bin/python");
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/py/zenoh_subscriber.py");
    let mut python = Guard(
        Command::new(&py)
            .arg(&script)
            .args(["--connect", &format!("tcp/127.0.0.1:{port}")])
            .args(["--key", &format!("exogate/{SERVER_ID}/decision/**")])
            .args(["--ready-key", &format!("exogate/{SERVER_ID}/stats")])
            .stdout(Stdio::piped())
            .stderr(Stdio::inherit())
            .spawn()
            .unwrap_or_else(|e| panic!("{} (run models/setup-venv.sh): {e}", py.display())),
    );
    let mut py_out = BufReader::new(python.0.stdout.take().unwrap());
    let mut line = String::new();
    let ready = tokio::task::spawn_blocking(move || {
        py_out.read_line(&mut line).unwrap();
        (line, py_out)
    });
    let (line, mut py_out) = tokio::time::timeout(Duration::from_secs(60), ready)
        .await
        .expect("the Python subscriber becomes ready")
        .unwrap();
    assert_eq!(line.trim(), "ready", "python said {line:?}");

    // Two devices streaming at once.
    let (a, b) = tokio::join!(
        stream_all(&server, "exo-left", 5, 700),
        stream_all(&server, "exo/right 2", 7, 600)
    );
    assert!(a.len() > 100 && b.len() > 50, "{} {}", a.len(), b.len());
    let want: usize = a.len() + b.len();

    // Rust: every decision, per device in order, equal to what the clients got.
    let mut got: BTreeMap<String, Vec<Value>> = BTreeMap::new();
    let mut events = Vec::new();
    let mut n = 0;
    let t0 = Instant::now();
    while n < want
        || events
            .iter()
            .filter(|e: &&Value| e["kind"] == "stream_close")
            .count()
            < 2
    {
        let s = tokio::time::timeout(Duration::from_secs(30), sub.recv_async())
            .await
            .unwrap_or_else(|_| panic!("only {n} of {want} decisions after {:?}", t0.elapsed()))
            .unwrap();
        let key = s.key_expr().as_str().to_string();
        assert_eq!(
            s.encoding(),
            &zenoh::bytes::Encoding::APPLICATION_JSON,
            "{key}"
        );
        let v: Value = serde_json::from_slice(&s.payload().to_bytes()).unwrap();
        if let Some(dev) = key.strip_prefix(&format!("exogate/{SERVER_ID}/decision/")) {
            got.entry(dev.to_string()).or_default().push(v);
            n += 1;
        } else if key.ends_with("/event") {
            events.push(v);
        }
    }
    assert_eq!(n, want);
    let a_json: Vec<Value> = a.iter().map(expected_json).collect();
    let b_json: Vec<Value> = b.iter().map(expected_json).collect();
    assert_eq!(got["exo-left"], a_json);
    // '/' and ' ' cannot sit in a key chunk: they become '_'.
    assert_eq!(got["exo%2Fright%202"], b_json);
    // The shadow results went out with their decisions, as the client got them.
    let mut shadows = 0;
    for (d, v) in a.iter().zip(&got["exo-left"]) {
        assert_eq!(v["group"], MODEL);
        let on_wire = v["shadows"].as_array().unwrap();
        assert_eq!(on_wire.len(), d.shadows.len());
        for (sh, w) in d.shadows.iter().zip(on_wire) {
            assert_eq!(w["model"], "ae-lof");
            assert_eq!(w["seq"], sh.seq);
            assert_eq!(w["would_assist"], sh.would_assist);
            assert_eq!(w["agrees_with_primary"], sh.agrees_with_primary);
            shadows += 1;
        }
    }
    // Shadows are best effort at background priority: alone this stream carries ~22, and when
    // the rest of the suite loads the two cores some are skipped by design (one CI run: 8). A
    // few must ride along for the comparison above to mean anything.
    assert!(
        shadows >= 3,
        "{shadows} shadow results on exo-left's decisions"
    );
    for (kind, device) in [
        ("stream_open", "exo-left"),
        ("stream_close", "exo-left"),
        ("stream_open", "exo/right 2"),
        ("stream_close", "exo/right 2"),
    ] {
        assert!(
            events
                .iter()
                .any(|e| e["kind"] == kind && e["device"] == device),
            "{kind} {device} missing from {events:?}"
        );
    }

    // The status queryable.
    let replies = session
        .get(format!("exogate/{SERVER_ID}/status"))
        .await
        .unwrap();
    let reply = tokio::time::timeout(Duration::from_secs(10), replies.recv_async())
        .await
        .unwrap()
        .unwrap();
    let status: Value =
        serde_json::from_slice(&reply.result().unwrap().payload().to_bytes()).unwrap();
    assert_eq!(status["server"], SERVER_ID);
    assert_eq!(status["grpc_addr"], server.grpc_addr.to_string());
    assert!(
        status["models"]
            .as_array()
            .unwrap()
            .iter()
            .any(|m| m["name"] == MODEL),
        "{status}"
    );
    assert_eq!(status["active_streams"], 0);
    assert_eq!(status["telemetry"]["published_decisions"], want as u64);
    assert_eq!(status["telemetry"]["dropped"], 0);

    // Stats: one sample per model, with the decision rate and the OOD rate.
    let stats = until(
        "a stats sample counting the decisions",
        Duration::from_secs(10),
        async || {
            let s = sub.recv_async().await.unwrap();
            if !s.key_expr().as_str().ends_with("/stats") {
                return None;
            }
            let v: Value = serde_json::from_slice(&s.payload().to_bytes()).unwrap();
            let total =
                v["decisions"]["assist"].as_u64()? + v["decisions"]["disengage"].as_u64()?;
            (total == want as u64).then_some(v)
        },
    )
    .await;
    assert_eq!(stats["model"], MODEL);
    assert!(stats["latency_ms"]["p99"].is_number(), "{stats}");

    // Python got the same decisions.
    let py_lines = tokio::task::spawn_blocking(move || {
        let mut v = Vec::new();
        let mut line = String::new();
        while v.len() < want {
            line.clear();
            if py_out.read_line(&mut line).unwrap() == 0 {
                break;
            }
            v.push(line.trim().to_string());
        }
        v
    });
    let py_lines = tokio::time::timeout(Duration::from_secs(60), py_lines)
        .await
        .expect("the Python subscriber prints every decision")
        .unwrap();
    let mut py_got: BTreeMap<String, Vec<Value>> = BTreeMap::new();
    for l in &py_lines {
        let v: Value = serde_json::from_str(l).unwrap();
        py_got
            .entry(v["key"].as_str().unwrap().to_string())
            .or_default()
            .push(v["value"].clone());
    }
    assert_eq!(
        py_got[&format!("exogate/{SERVER_ID}/decision/exo-left")],
        a_json
    );
    assert_eq!(
        py_got[&format!("exogate/{SERVER_ID}/decision/exo%2Fright%202")],
        b_json
    );
    drop(python);

    session.close().await.unwrap();
    server.stop().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn protobuf_decisions_are_the_stream_messages() {
    let port = free_port();
    let server = start(obs_config(
        Some(server_zenoh(port)),
        DecisionEncoding::Protobuf,
    ))
    .await;
    let session = zenoh::open(client_zenoh(port)).await.unwrap();
    let sub = session
        .declare_subscriber(format!("exogate/{SERVER_ID}/**"))
        .await
        .unwrap();
    wait_subscribed(&sub).await;
    let sent = stream_all(&server, "exo-pb", 3, 500).await;
    let mut got = Vec::new();
    while got.len() < sent.len() {
        let s = tokio::time::timeout(Duration::from_secs(30), sub.recv_async())
            .await
            .expect("every decision")
            .unwrap();
        if s.key_expr().as_str() == format!("exogate/{SERVER_ID}/decision/exo-pb") {
            assert_eq!(
                s.encoding().to_string(),
                zenoh::bytes::Encoding::APPLICATION_PROTOBUF
                    .with_schema("exogate.v1.Decision")
                    .to_string()
            );
            got.push(
                <pb::Decision as prost::Message>::decode(s.payload().to_bytes().as_ref()).unwrap(),
            );
        }
    }
    assert_eq!(got, sent);
    session.close().await.unwrap();
    server.stop().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_full_telemetry_queue_drops_and_counts_but_the_gate_goes_on() {
    let port = free_port();
    let mut cfg = obs_config(Some(server_zenoh(port)), DecisionEncoding::Json);
    cfg.telemetry.queue = 2;
    let server = start(cfg).await;
    // One big frame: ~175 windows resolved back to back, far faster than the worker drains 2.
    let mut c = client(&server).await;
    let mut s = open(&mut c, open_device("exo-burst", 1)).await.unwrap();
    s.tx.send(frames(0, synthetic(0, 1400))).await.unwrap();
    drop(s.tx);
    let mut n = 0u64;
    while let Some(_d) = s.rx.message().await.unwrap() {
        n += 1;
    }
    assert_eq!(n, 1400 - 175 + 1, "the client got every decision");
    let dropped = until("the drop counter", Duration::from_secs(10), async || {
        let (_, m) = http_get(server.http_addr, "/metrics").await;
        let v: u64 = m
            .lines()
            .find_map(|l| l.strip_prefix("exogate_telemetry_dropped_total "))?
            .trim()
            .parse()
            .ok()?;
        (v > 0).then_some(v)
    })
    .await;
    // Into the queues went the decisions, the stream open/close events, and (into the Zenoh one)
    // the start and model events and a stats sample a second.
    assert!(dropped <= n + 20, "{dropped} > {n} + 20");
    eprintln!(
        "queue of 2: {dropped} of {} telemetry events dropped",
        n + 2
    );
    server.stop().await.unwrap();
}

/// What one `Telemetry::decision` call costs the gate path (printed; the bound is loose).
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn every_published_decision_arrives_or_is_counted_as_dropped() {
    let port = free_port();
    let metrics = exogate_core::metrics::Metrics::new();
    let facts = exogate::telemetry::ServerFacts {
        grpc_addr: "127.0.0.1:1".parse().unwrap(),
        http_addr: "127.0.0.1:2".parse().unwrap(),
        registry: exogate_core::registry::Registry::empty(&metrics),
    };
    let cfg = TelemetryConfig {
        zenoh: Some(server_zenoh(port)),
        server_id: SERVER_ID.into(),
        queue: 1 << 16,
        ..TelemetryConfig::default()
    };
    let session = zenoh::open(client_zenoh(port)).await.unwrap();
    let started = exogate::telemetry::spawn(
        &cfg,
        &metrics,
        facts,
        tokio_util::sync::CancellationToken::new(),
    )
    .await
    .unwrap();
    let sub = session
        .declare_subscriber(format!("exogate/{SERVER_ID}/decision/**"))
        .await
        .unwrap();
    let d = pb::Decision {
        seq: 1,
        device_id: "exo-bench".into(),
        model: MODEL.into(),
        version: 1,
        score: Some(0.25),
        filtered_score: Some(0.2),
        threshold: 0.5,
        p_ood: Some(0.1),
        assist: true,
        torque_scale: 1.0,
        reason: pb::Reason::InDistribution as i32,
        server_latency_us: 300,
        detail: String::new(),
        group: String::new(),
        shadows: Vec::new(),
        command: None,
    };
    // Zenoh drops samples published before the subscriber's declaration has reached the
    // publisher's routing: probe until one arrives, so every counted decision had a route.
    let probe_seq = u64::MAX;
    let routed = tokio::time::timeout(Duration::from_secs(20), async {
        loop {
            let mut p = d.clone();
            p.seq = probe_seq;
            started.telemetry.decision(&p);
            if let Ok(Ok(_)) =
                tokio::time::timeout(Duration::from_millis(100), sub.recv_async()).await
            {
                break;
            }
        }
    })
    .await;
    assert!(routed.is_ok(), "the subscriber never received a probe");
    // Late probes still in flight are skipped below.
    let dropped_before = metrics.telemetry_dropped.get();
    const N: u64 = 20_000;
    let t0 = Instant::now();
    for i in 0..N {
        let mut d = d.clone();
        d.seq = i;
        started.telemetry.decision(&d);
    }
    let per_call = t0.elapsed() / N as u32;
    let mut n = 0;
    while n < N {
        match tokio::time::timeout(Duration::from_secs(30), sub.recv_async()).await {
            Ok(Ok(sample)) => {
                let bytes = sample.payload().to_bytes();
                let v: serde_json::Value = serde_json::from_slice(&bytes).unwrap();
                if v["seq"].as_u64() != Some(probe_seq) {
                    n += 1;
                }
            }
            _ => break,
        }
    }
    let all = t0.elapsed();
    let dropped = metrics.telemetry_dropped.get() - dropped_before;
    eprintln!(
        "Telemetry::decision: {per_call:?} per call (incl. a clone); {n} of {N} received by a Zenoh subscriber in {all:?} ({:.0}/s); {dropped} dropped",
        n as f64 / all.as_secs_f64()
    );
    // The cost per call is reported, not asserted: speed is the benchmark's business.
    assert_eq!(n + dropped, N);
    drop(started.telemetry);
    started.task.await.unwrap().unwrap();
    session.close().await.unwrap();
}

#[test]
fn promtool_accepts_the_shipped_config_and_rules() {
    let promtool = need("promtool");
    for args in [
        vec!["check", "config"],
        vec!["check", "rules"],
        vec!["test", "rules"],
    ] {
        let file = match args[0..2] {
            ["check", "config"] => deploy("prometheus/prometheus.yml"),
            ["check", "rules"] => deploy("prometheus/rules.yml"),
            _ => deploy("prometheus/rules_test.yml"),
        };
        let out = Command::new(&promtool)
            .args(&args)
            .arg(&file)
            .output()
            .unwrap();
        assert!(
            out.status.success(),
            "promtool {args:?} {}: {}{}",
            file.display(),
            String::from_utf8_lossy(&out.stdout),
            String::from_utf8_lossy(&out.stderr)
        );
    }
    // The Grafana dashboard is valid JSON with panels that query exogate metrics.
    let g: Value = serde_json::from_str(
        &std::fs::read_to_string(deploy("grafana/dashboards/exogate.json")).unwrap(),
    )
    .unwrap();
    let exprs: Vec<String> = g["panels"]
        .as_array()
        .unwrap()
        .iter()
        .flat_map(|p| p["targets"].as_array().cloned().unwrap_or_default())
        .map(|t| t["expr"].as_str().unwrap_or_default().to_string())
        .collect();
    for m in [
        "exogate_ood_ratio",
        "exogate_decision_latency_seconds_bucket",
        "exogate_decisions_total",
        "exogate_active_streams",
        "exogate_telemetry_dropped_total",
    ] {
        assert!(
            exprs.iter().any(|e| e.contains(m)),
            "no Grafana panel uses {m}"
        );
    }
}

fn url_encode(s: &str) -> String {
    s.bytes()
        .map(|b| match b {
            b'A'..=b'Z' | b'a'..=b'z' | b'0'..=b'9' | b'-' | b'_' | b'.' | b'~' => {
                (b as char).to_string()
            }
            _ => format!("%{b:02X}"),
        })
        .collect()
}

async fn prom_query(addr: SocketAddr, q: &str) -> Option<Vec<Value>> {
    // Prometheus may not listen yet: a refused connection is "not yet".
    tokio::net::TcpStream::connect(addr).await.ok()?;
    let (code, body) = http_get(addr, &format!("/api/v1/query?query={q}")).await;
    if code != 200 {
        return None;
    }
    let v: Value = serde_json::from_str(&body).ok()?;
    v["data"]["result"].as_array().cloned()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn prometheus_scrapes_the_server_and_answers_the_ood_rate() {
    need("prometheus");
    let server = start(obs_config(None, DecisionEncoding::Json)).await;
    let dir = tempfile::tempdir().unwrap();
    let cfg = format!(
        "global:\n  scrape_interval: 1s\n  evaluation_interval: 1s\nrule_files:\n  - {rules}\nscrape_configs:\n  - job_name: exogate\n    static_configs:\n      - targets: [\"{target}\"]\n",
        rules = deploy("prometheus/rules.yml").display(),
        target = server.http_addr
    );
    let (_prom, prom) = prometheus(&cfg, dir.path());
    let limit = Duration::from_secs(90);
    until("Prometheus to scrape the server", limit, async || {
        let r = prom_query(prom, "up").await?;
        (r.first()?["value"][1] == "1").then_some(())
    })
    .await;
    // A simulated course (walking, then out-of-distribution activities) while Prometheus scrapes
    // every second: a first short stream creates the counter series, a second one paced over
    // ~6 s moves them.
    let data = course(24);
    let split = 300 * 16;
    let mut decisions = stream_paced(
        &server,
        "exo-prom-1",
        5,
        data[..split].to_vec(),
        Duration::ZERO,
    )
    .await;
    tokio::time::sleep(Duration::from_millis(2500)).await;
    decisions.extend(
        stream_paced(
            &server,
            "exo-prom-2",
            5,
            data[split..].to_vec(),
            Duration::from_millis(40),
        )
        .await,
    );
    let judged: Vec<&pb::Decision> = decisions
        .iter()
        .filter(|d| {
            matches!(
                pb::Reason::try_from(d.reason).unwrap(),
                pb::Reason::InDistribution | pb::Reason::OutOfDistribution | pb::Reason::Hold
            )
        })
        .collect();
    assert!(!judged.is_empty(), "no judged decision");
    let ood = judged
        .iter()
        .filter(|d| d.reason == pb::Reason::OutOfDistribution as i32)
        .count();
    let want = ood as f64 / judged.len() as f64;

    // The server updates the gauge once a second and Prometheus scrapes once a second: wait for
    // the value that covers every decision.
    let mut last = None;
    let t0 = Instant::now();
    let got = loop {
        let r = prom_query(prom, "exogate_ood_ratio")
            .await
            .unwrap_or_default();
        if let Some(s) = r.first() {
            assert_eq!(s["metric"]["model"], MODEL);
            last = s["value"][1].as_str().and_then(|v| v.parse::<f64>().ok());
        }
        match last {
            Some(v) if (v - want).abs() < 1e-9 => break v,
            _ => {}
        }
        assert!(
            t0.elapsed() < limit,
            "Prometheus says {last:?}, the client saw {want}"
        );
        tokio::time::sleep(Duration::from_millis(250)).await;
    };
    // The shipped recording rule, from the decision counters, agrees.
    let rule = until("the recording rule", limit, async || {
        let r = prom_query(prom, "exogate:ood_rate:ratio_rate1m").await?;
        let v = r.first()?["value"][1].as_str()?.parse::<f64>().ok()?;
        v.is_finite().then_some(v)
    })
    .await;
    // rate() extrapolates and misses what came before a series' first scrape: roughly equal.
    assert!((rule - want).abs() < 0.2, "rule {rule}, want {want}");
    // Every query of the Grafana dashboard is valid PromQL that Prometheus evaluates.
    let g: Value = serde_json::from_str(
        &std::fs::read_to_string(deploy("grafana/dashboards/exogate.json")).unwrap(),
    )
    .unwrap();
    let mut with_data = 0;
    for p in g["panels"].as_array().unwrap() {
        for t in p["targets"].as_array().unwrap() {
            let expr = t["expr"]
                .as_str()
                .unwrap()
                .replace("$instance", ".*")
                .replace("$model", ".*");
            let (code, body) =
                http_get(prom, &format!("/api/v1/query?query={}", url_encode(&expr))).await;
            assert_eq!(code, 200, "{} — {expr}: {body}", p["title"]);
            let v: Value = serde_json::from_str(&body).unwrap();
            assert_eq!(v["status"], "success", "{expr}: {body}");
            if !v["data"]["result"].as_array().unwrap().is_empty() {
                with_data += 1;
            }
        }
    }
    assert!(
        with_data >= 8,
        "only {with_data} Grafana queries returned data"
    );
    // And the alert rules are loaded.
    let (_, rules) = http_get(prom, "/api/v1/rules").await;
    for a in [
        "ExogateOodRateSpike",
        "ExogateDecisionLatencyOverControlPeriod",
        "ExogateTelemetryDrops",
        "ExogateNoModelLoaded",
    ] {
        assert!(rules.contains(a), "{a} not loaded: {rules}");
    }
    eprintln!(
        "OOD rate: client {want:.4}, exogate_ood_ratio {got:.4}, recording rule {rule:.4} ({} judged)",
        judged.len()
    );
    server.stop().await.unwrap();
}

// ---- headless Chromium over the DevTools protocol (--remote-debugging-pipe) ----

/// A DevTools-protocol connection on the pipe of `--remote-debugging-pipe`: JSON messages ended
/// by NUL, commands on the browser's fd 3 (our stdin pipe), replies and events on fd 4.
pub(crate) struct Cdp {
    _child: Guard,
    to: std::process::ChildStdin,
    from: std::sync::mpsc::Receiver<Value>,
    next: u64,
    events: Vec<Value>,
}

impl Cdp {
    pub(crate) fn launch(profile: &Path, log: &Path) -> Self {
        let chromium = need("chromium");
        // fds 3 and 4 are the debugging pipe; the browser's own stdout goes to stderr.
        let mut child = Command::new("bash")
            .arg("-c")
            .arg("exec \"$0\" \"$@\" 3<&0 4>&1 0</dev/null 1>&2")
            .arg(chromium)
            .args([
                "--headless",
                "--no-sandbox",
                "--disable-gpu",
                "--disable-quic",
                "--no-first-run",
                "--disable-background-networking",
                "--disable-component-update",
                "--disable-sync",
                "--disable-dev-shm-usage",
                "--remote-debugging-pipe",
                "--window-size=1280,900",
            ])
            .arg(format!("--user-data-dir={}", profile.display()))
            .arg("about:blank")
            .stdin(Stdio::piped())
            .stdout(Stdio::piped())
            .stderr(std::fs::File::create(log).unwrap())
            .spawn()
            .unwrap();
        let to = child.stdin.take().unwrap();
        let mut out = child.stdout.take().unwrap();
        let (tx, from) = std::sync::mpsc::channel();
        std::thread::spawn(move || {
            let mut buf = Vec::new();
            let mut chunk = [0u8; 65536];
            loop {
                let n = match out.read(&mut chunk) {
                    Ok(0) | Err(_) => return,
                    Ok(n) => n,
                };
                buf.extend_from_slice(&chunk[..n]);
                while let Some(i) = buf.iter().position(|&b| b == 0) {
                    let msg: Vec<u8> = buf.drain(..=i).collect();
                    let Ok(v) = serde_json::from_slice(&msg[..msg.len() - 1]) else {
                        continue;
                    };
                    if tx.send(v).is_err() {
                        return;
                    }
                }
            }
        });
        Self {
            _child: Guard(child),
            to,
            from,
            next: 0,
            events: Vec::new(),
        }
    }

    pub(crate) fn call(&mut self, session: Option<&str>, method: &str, params: Value) -> Value {
        self.next += 1;
        let id = self.next;
        let mut msg = json!({"id": id, "method": method, "params": params});
        if let Some(s) = session {
            msg["sessionId"] = s.into();
        }
        let mut bytes = serde_json::to_vec(&msg).unwrap();
        bytes.push(0);
        self.to.write_all(&bytes).unwrap();
        self.to.flush().unwrap();
        let deadline = Instant::now() + Duration::from_secs(30);
        loop {
            let left = deadline.saturating_duration_since(Instant::now());
            let v = self
                .from
                .recv_timeout(left)
                .unwrap_or_else(|_| panic!("no reply to {method}"));
            if v["id"] == id {
                assert!(v.get("error").is_none(), "{method}: {v}");
                return v["result"].clone();
            }
            self.events.push(v);
        }
    }

    /// A new tab at 1280×900 on `url`, with the runtime, log and page domains on; returns its
    /// session id.
    pub(crate) fn open_page(&mut self, url: &str) -> String {
        let target = self.call(None, "Target.createTarget", json!({"url": "about:blank"}));
        let target = target["targetId"].as_str().unwrap().to_string();
        let attached = self.call(
            None,
            "Target.attachToTarget",
            json!({"targetId": target, "flatten": true}),
        );
        let sid = attached["sessionId"].as_str().unwrap().to_string();
        let s = Some(sid.as_str());
        for m in ["Runtime.enable", "Log.enable", "Page.enable"] {
            self.call(s, m, json!({}));
        }
        self.call(
            s,
            "Emulation.setDeviceMetricsOverride",
            json!({"width": 1280, "height": 900, "deviceScaleFactor": 1, "mobile": false}),
        );
        self.call(s, "Page.navigate", json!({"url": url}));
        sid
    }

    /// Evaluates `expression` (which returns a JSON string) in the page and parses the result
    /// (`null` while the page cannot answer).
    pub(crate) fn eval_json(&mut self, session: &str, expression: &str) -> Value {
        let r = self.call(
            Some(session),
            "Runtime.evaluate",
            json!({"expression": expression, "returnByValue": true}),
        );
        serde_json::from_str(r["result"]["value"].as_str().unwrap_or("null")).unwrap_or(Value::Null)
    }

    /// A PNG screenshot of the page, written to `path`.
    pub(crate) fn screenshot(&mut self, session: &str, path: &Path) {
        let png = self.call(
            Some(session),
            "Page.captureScreenshot",
            json!({"format": "png"}),
        );
        std::fs::write(path, base64_decode(png["data"].as_str().unwrap())).unwrap();
    }

    pub(crate) fn drain_events(&mut self) {
        while let Ok(v) = self.from.try_recv() {
            self.events.push(v);
        }
    }

    /// Console errors, uncaught exceptions and failed loads seen so far.
    pub(crate) fn errors(&self) -> Vec<String> {
        self.events
            .iter()
            .filter_map(|e| match e["method"].as_str()? {
                "Runtime.exceptionThrown" => {
                    Some(format!("exception: {}", e["params"]["exceptionDetails"]))
                }
                "Runtime.consoleAPICalled"
                    if matches!(e["params"]["type"].as_str(), Some("error" | "assert")) =>
                {
                    Some(format!("console.error: {}", e["params"]["args"]))
                }
                "Log.entryAdded" if e["params"]["entry"]["level"] == "error" => {
                    Some(format!("log: {}", e["params"]["entry"]))
                }
                _ => None,
            })
            .collect()
    }
}

pub(crate) fn base64_decode(s: &str) -> Vec<u8> {
    let val = |c: u8| -> u32 {
        match c {
            b'A'..=b'Z' => (c - b'A') as u32,
            b'a'..=b'z' => (c - b'a' + 26) as u32,
            b'0'..=b'9' => (c - b'0' + 52) as u32,
            b'+' => 62,
            b'/' => 63,
            _ => panic!("not base64: {c}"),
        }
    };
    let bytes: Vec<u8> = s
        .bytes()
        .filter(|&c| c != b'=' && !c.is_ascii_whitespace())
        .collect();
    let mut out = Vec::with_capacity(bytes.len() * 3 / 4);
    for chunk in bytes.chunks(4) {
        let mut n = 0u32;
        for (i, &c) in chunk.iter().enumerate() {
            n |= val(c) << (18 - 6 * i);
        }
        let k = chunk.len() - 1;
        out.extend_from_slice(&n.to_be_bytes()[1..1 + k]);
    }
    out
}

/// Streams `device` in real time-ish (25 samples every 40 ms) until `stop` fires.
pub(crate) async fn keep_streaming(
    server_grpc: SocketAddr,
    device: String,
    start_s: u64,
    stop: tokio_util::sync::CancellationToken,
) {
    let mut c = pb::gate_client::GateClient::connect(format!("http://{server_grpc}"))
        .await
        .unwrap();
    let mut s = open(&mut c, open_device(&device, 5)).await.unwrap();
    let reader = tokio::spawn(async move { while let Ok(Some(_)) = s.rx.message().await {} });
    let course = course(24);
    let rows = (course.len() / 16) as u64;
    let mut t = start_s * 175;
    while !stop.is_cancelled() {
        let from = (t % (rows - 25)) as usize * 16;
        let data = course[from..from + 25 * 16].to_vec();
        if s.tx.send(frames(t, data)).await.is_err() {
            break;
        }
        t += 25;
        tokio::time::sleep(Duration::from_millis(40)).await;
    }
    drop(s.tx);
    let _ = reader.await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_dashboard_shows_live_devices_in_headless_chromium() {
    // The streams open MODEL, routed to a group of that name with a shadow: the A/B table fills.
    let mut cfg = obs_config(None, DecisionEncoding::Json);
    cfg.routing
        .groups
        .insert(MODEL.into(), shadowed_group("ae-lof"));
    let server = start(cfg).await;
    let stop = tokio_util::sync::CancellationToken::new();
    let streams: Vec<_> = [("exo-alpha", 0), ("exo-beta", 9)]
        .into_iter()
        .map(|(d, start_s)| {
            tokio::spawn(keep_streaming(
                server.grpc_addr,
                d.to_string(),
                start_s,
                stop.clone(),
            ))
        })
        .collect();
    let out_dir = root().join("tests/output");
    std::fs::create_dir_all(&out_dir).unwrap();
    let url = format!("http://{}/", server.http_addr);
    let profile = tempfile::tempdir().unwrap();
    let log = out_dir.join("chromium.log");
    let screenshot = out_dir.join("dashboard.png");
    let shot = screenshot.clone();
    let result = tokio::task::spawn_blocking(move || {
        let mut cdp = Cdp::launch(profile.path(), &log);
        let sid = cdp.open_page(&url);
        let read = |cdp: &mut Cdp| -> Value {
            cdp.eval_json(&sid, r#"JSON.stringify({
                    conn: document.querySelector('#conn')?.textContent,
                    updates: window.exogateDashboard ? window.exogateDashboard.updates : -1,
                    fleet_hidden: document.querySelector('#fleet').hidden,
                    devices: [...document.querySelectorAll('#devices .device')].map(e => ({
                        id: e.dataset.device,
                        box: e.dataset.box,
                        box_shown: e.querySelector('.box').textContent,
                        group: e.closest('.box-group')?.dataset.box,
                        seq: Number((e.querySelector('.seq').textContent || '').replace('seq ', '')),
                        decision: e.querySelector('.decision').textContent,
                        model: e.querySelector('.model').textContent,
                        torque: e.querySelector('.torque').textContent,
                    })),
                    models: [...document.querySelectorAll('#models tbody tr')].map(r => [...r.children].map(c => c.textContent)),
                    compare: [...document.querySelectorAll('#compare tbody tr')].map(r => [...r.children].map(c => c.textContent)),
                    no_compare_hidden: document.querySelector('#no-compare').hidden,
                })"#)
        };
        let t0 = Instant::now();
        let first = loop {
            let v = read(&mut cdp);
            let ids: Vec<&str> = v["devices"].as_array().map(|a| a.iter().filter_map(|d| d["id"].as_str()).collect()).unwrap_or_default();
            let seqs_ok = v["devices"].as_array().is_some_and(|a| a.iter().all(|d| d["seq"].as_u64().unwrap_or(0) > 0));
            let compared = v["compare"].as_array().is_some_and(|c| !c.is_empty());
            if ids.contains(&"exo-alpha") && ids.contains(&"exo-beta") && seqs_ok && compared && v["models"].as_array().is_some_and(|m| !m.is_empty()) {
                break v;
            }
            assert!(t0.elapsed() < Duration::from_secs(60), "the page never showed both devices: {v}");
            std::thread::sleep(Duration::from_millis(250));
        };
        std::thread::sleep(Duration::from_secs(2));
        let second = read(&mut cdp);
        cdp.screenshot(&sid, &shot);
        cdp.drain_events();
        let errors = cdp.errors();
        (first, second, errors, cdp)
    })
    .await
    .unwrap();
    let (first, second, errors, cdp) = result;
    assert!(errors.is_empty(), "console errors: {errors:?}");
    assert_eq!(first["conn"], "live");
    assert!(
        second["updates"].as_u64().unwrap() > first["updates"].as_u64().unwrap(),
        "{first} then {second}"
    );
    for d in ["exo-alpha", "exo-beta"] {
        let seq = |v: &Value| {
            v["devices"]
                .as_array()
                .unwrap()
                .iter()
                .find(|x| x["id"] == d)
                .unwrap()["seq"]
                .as_u64()
                .unwrap()
        };
        assert!(
            seq(&second) > seq(&first),
            "{d} did not update: {first} then {second}"
        );
    }
    // One box (the fleet view is off): every card on this box, in its group.
    assert_eq!(second["fleet_hidden"], true, "{second}");
    for dev in second["devices"].as_array().unwrap() {
        assert_eq!(dev["box"], SERVER_ID, "{dev}");
        assert_eq!(dev["box_shown"], SERVER_ID, "{dev}");
        assert_eq!(dev["group"], SERVER_ID, "{dev}");
    }
    let dev = &second["devices"][0];
    assert!(dev["model"].as_str().unwrap().starts_with(MODEL), "{dev}");
    assert!(
        matches!(dev["decision"].as_str().unwrap(), "ASSIST" | "DISENGAGED"),
        "{dev}"
    );
    assert!(
        second["models"]
            .as_array()
            .unwrap()
            .iter()
            .any(|row| row[0].as_str().unwrap().starts_with(MODEL)),
        "{second}"
    );
    // The side-by-side view: the primary against its shadow, agreement as a percentage.
    let row = &second["compare"][0];
    assert_eq!(row[0], format!("{MODEL} v1"), "{second}");
    assert_eq!(row[1], "ae-lof v1", "{second}");
    assert!(row[2].as_str().unwrap().ends_with('%'), "agreement: {row}");
    assert!(
        row[7].as_str().unwrap().parse::<u64>().unwrap() > 0,
        "compared: {row}"
    );
    assert_eq!(second["no_compare_hidden"], true);
    let png = std::fs::read(&screenshot).unwrap();
    assert!(
        png.starts_with(b"\x89PNG") && png.len() > 10_000,
        "screenshot of {} bytes",
        png.len()
    );
    // Shutdown with the page still connected: the event stream ends, the drain is not held.
    stop.cancel();
    for s in streams {
        s.await.unwrap();
    }
    let t0 = Instant::now();
    tokio::time::timeout(Duration::from_secs(4), server.stop())
        .await
        .expect("an open dashboard does not hold the shutdown")
        .unwrap();
    eprintln!(
        "dashboard: {} updates in 2 s; stopped in {:?}; screenshot {}",
        second["updates"].as_u64().unwrap() - first["updates"].as_u64().unwrap(),
        t0.elapsed(),
        screenshot.display()
    );
    drop(cdp);
}

/// `exogate_ood_ratio` covers a sliding window of 60 stats periods (a minute at the default 1 s):
/// with a 10 ms period, decisions leave it after 0.6 s and the series goes away.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_ood_ratio_slides() {
    let metrics = exogate_core::metrics::Metrics::new();
    let facts = exogate::telemetry::ServerFacts {
        grpc_addr: "127.0.0.1:1".parse().unwrap(),
        http_addr: "127.0.0.1:2".parse().unwrap(),
        registry: exogate_core::registry::Registry::empty(&metrics),
    };
    let cfg = TelemetryConfig {
        stats_period: Duration::from_millis(10),
        ..TelemetryConfig::default()
    };
    let started = exogate::telemetry::spawn(
        &cfg,
        &metrics,
        facts,
        tokio_util::sync::CancellationToken::new(),
    )
    .await
    .unwrap();
    let decision = |seq: u64, reason: pb::Reason| pb::Decision {
        seq,
        device_id: "exo-slide".into(),
        model: "m".into(),
        version: 3,
        threshold: 0.5,
        reason: reason as i32,
        ..pb::Decision::default()
    };
    // 1 OOD, 3 in distribution, 1 hold (judged), 2 warm-up (not judged): 1/5.
    for (i, r) in [
        pb::Reason::WarmUp,
        pb::Reason::WarmUp,
        pb::Reason::InDistribution,
        pb::Reason::OutOfDistribution,
        pb::Reason::InDistribution,
        pb::Reason::Hold,
        pb::Reason::InDistribution,
    ]
    .into_iter()
    .enumerate()
    {
        started.telemetry.decision(&decision(i as u64, r));
    }
    // Read through the exposition: asking the GaugeVec for a label set would create it.
    let gauge = || {
        metrics.render().lines().find_map(|l| {
            l.strip_prefix("exogate_ood_ratio{model=\"m\",version=\"3\"} ")
                .and_then(|v| v.parse::<f64>().ok())
        })
    };
    let t0 = Instant::now();
    while gauge().is_none() {
        assert!(
            t0.elapsed() < Duration::from_secs(5),
            "the gauge never appeared"
        );
        tokio::time::sleep(Duration::from_millis(5)).await;
    }
    assert!((gauge().unwrap() - 0.2).abs() < 1e-12, "{:?}", gauge());
    while gauge().is_some() {
        assert!(
            t0.elapsed() < Duration::from_secs(10),
            "the window never slid past the decisions"
        );
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    assert!(
        t0.elapsed() >= Duration::from_millis(550),
        "{:?}",
        t0.elapsed()
    );
    drop(started.telemetry);
    started.task.await.unwrap().unwrap();
}

/// The binary wires `--zenoh-config` and `--server-id`: its status queryable answers under the
/// given id on the port of the given file.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_binary_serves_zenoh_from_its_config_file_and_server_id() {
    let port = free_port();
    let dir = tempfile::tempdir().unwrap();
    let file = dir.path().join("zenoh.json5");
    let text = std::fs::read_to_string(deploy("zenoh/exogate.json5"))
        .unwrap()
        .replace("tcp/127.0.0.1:7447", &format!("tcp/127.0.0.1:{port}"));
    std::fs::write(&file, text).unwrap();
    let mut child = Guard(
        Command::new(env!("CARGO_BIN_EXE_exogate"))
            .args([
                "serve",
                "--grpc-addr",
                "127.0.0.1:0",
                "--http-addr",
                "127.0.0.1:0",
            ])
            .arg("--repository")
            .arg(repository())
            .arg("--zenoh-config")
            .arg(&file)
            .args(["--server-id", "bin-test"])
            .stdout(Stdio::piped())
            .stderr(Stdio::null())
            .spawn()
            .unwrap(),
    );
    let stdout = child.0.stdout.take().unwrap();
    let grpc = tokio::task::spawn_blocking(move || {
        let mut lines = BufReader::new(stdout).lines();
        let grpc = loop {
            let l = lines
                .next()
                .expect("the server prints its addresses")
                .unwrap();
            if let Some(a) = l.strip_prefix("grpc listening on ") {
                break a.to_string();
            }
        };
        // Keep draining stdout so the child never blocks on a full pipe.
        std::thread::spawn(move || for _ in lines {});
        grpc
    })
    .await
    .unwrap();
    let session = zenoh::open(client_zenoh(port)).await.unwrap();
    let status = until(
        "the binary's status queryable",
        Duration::from_secs(30),
        async || {
            let replies = session.get("exogate/bin-test/status").await.ok()?;
            let r = tokio::time::timeout(Duration::from_secs(2), replies.recv_async())
                .await
                .ok()?
                .ok()?;
            let v: Value = serde_json::from_slice(&r.result().ok()?.payload().to_bytes()).ok()?;
            Some(v)
        },
    )
    .await;
    assert_eq!(status["server"], "bin-test");
    assert_eq!(status["grpc_addr"], grpc);
    assert_eq!(
        status["telemetry"]["keys"]["stats"],
        "exogate/bin-test/stats"
    );
    session.close().await.unwrap();
    drop(child);
}
