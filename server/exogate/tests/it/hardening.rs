//! The safety promise under abuse, overload, faults and model change (RELIABILITY.md's table):
//! every case against the real server in-process, real bundles, real ONNX Runtime.

#![allow(clippy::unwrap_used)]

use std::path::Path;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use exogate::auth::AdminAuth;
use exogate_gate::bundle::{BackendFactory, BackendOpenError, GateModel};
use exogate_gate::infer::{Backend, InferError, IoSpec, Tensor};
use exogate_ort::OrtBackends;
use exogate_proto::v1 as pb;
use exogate_testkit::*;
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::sync::mpsc;
use tokio_stream::wrappers::ReceiverStream;
use tonic::Code;
use tonic::metadata::MetadataValue;

const TOKEN: &str = "test-admin-token-0123456789abcdef";

/// 40 s of generated treadmill walking (in distribution: the gate assists on it).
fn walking_data() -> &'static Vec<f32> {
    static DATA: std::sync::OnceLock<Vec<f32>> = std::sync::OnceLock::new();
    DATA.get_or_init(|| {
        let s = exo_sim::Subject::from_seed("hardening", 4242);
        let t = exo_sim::synthesize_trial(
            &s,
            exo_sim::Activity::Walk,
            exo_sim::Condition::new(exo_sim::Setting::Treadmill, true, 1.2, 0.0),
            41.0,
            17,
        );
        t.data[..40 * 175 * 16].to_vec()
    })
}

/// Samples `t..t + n` of the walking stream (`t + n` at most 40 s).
pub(crate) fn walk(t: u64, n: u64) -> Vec<f32> {
    walking_data()[t as usize * 16..(t + n) as usize * 16].to_vec()
}
const AE: &str = "ae-lof";

pub(crate) fn reason(d: &pb::Decision) -> pb::Reason {
    pb::Reason::try_from(d.reason).unwrap()
}

pub(crate) fn open_as(model: &str, device: &str, version: u32, hop: u32) -> pb::StreamRequest {
    let mut m = open_msg(model, channels(), 175.0, hop);
    if let Some(pb::stream_request::Msg::Open(o)) = &mut m.msg {
        o.device_id = device.into();
        o.version = version;
    }
    m
}

fn with_token<T>(msg: T, token: &str) -> tonic::Request<T> {
    let mut r = tonic::Request::new(msg);
    r.metadata_mut().insert(
        "authorization",
        MetadataValue::try_from(format!("Bearer {token}")).unwrap(),
    );
    r
}

async fn models_client(
    server: &exogate::RunningServer,
) -> pb::models_client::ModelsClient<tonic::transport::Channel> {
    pb::models_client::ModelsClient::connect(format!("http://{}", server.grpc_addr))
        .await
        .unwrap()
}

/// The value of an unlabelled-or-labelled sample line `name{labels} v` in a Prometheus text.
pub(crate) fn metric(text: &str, name_and_labels: &str) -> f64 {
    text.lines()
        .find(|l| l.starts_with(name_and_labels) && !l.starts_with('#'))
        .and_then(|l| l.rsplit(' ').next())
        .and_then(|v| v.parse().ok())
        .unwrap_or(0.0)
}

/// Tests that measure time take this for writing; the others for reading, so that nothing
/// runs beside a timing test in this binary.
pub(crate) static TIMING: tokio::sync::RwLock<()> = tokio::sync::RwLock::const_new(());

/// Polls `f` until it holds, for at most `within`.
pub(crate) async fn eventually(within: Duration, what: &str, mut f: impl AsyncFnMut() -> bool) {
    let t0 = Instant::now();
    while t0.elapsed() < within {
        if f().await {
            return;
        }
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    panic!("not within {within:?}: {what}");
}

/// Reads decisions until one at or past `last_seq`, or the stream ends (then `Err`).
async fn decisions_until(
    s: &mut GateStream,
    last_seq: u64,
) -> Result<Vec<pb::Decision>, tonic::Status> {
    let mut out = Vec::new();
    loop {
        match tokio::time::timeout(Duration::from_secs(60), s.rx.message()).await {
            Ok(Ok(Some(d))) => {
                let done = d.seq >= last_seq;
                out.push(d);
                if done {
                    return Ok(out);
                }
            }
            Ok(Ok(None)) => return Ok(out),
            Ok(Err(status)) => return Err(status),
            Err(_) => panic!("no decision within 60 s"),
        }
    }
}

// ---------------------------------------------------------------------------------------------
// Limits on what a client may send.

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn open_fields_are_checked_before_anything_else() {
    let _timing = TIMING.read().await;
    let server = start(config(&repository())).await;
    let mut c = client(&server).await;
    let long = "x".repeat(129);
    let ok = "d".repeat(128);
    let cases: Vec<(String, f64, Code)> = vec![
        (long, 175.0, Code::InvalidArgument),
        ("exo\n1".into(), 175.0, Code::InvalidArgument),
        ("exo\u{0}1".into(), 175.0, Code::InvalidArgument),
        (" exo-1".into(), 175.0, Code::InvalidArgument),
        // Look-alikes of "exo-1": Cyrillic letters, bidirectional overrides, zero-width marks.
        ("ex\u{43e}-1".into(), 175.0, Code::InvalidArgument),
        ("exo-\u{202E}1".into(), 175.0, Code::InvalidArgument),
        ("exo\u{2066}-1\u{2069}".into(), 175.0, Code::InvalidArgument),
        ("exo\u{200B}-1".into(), 175.0, Code::InvalidArgument),
        ("exo-1\u{FE0F}".into(), 175.0, Code::InvalidArgument),
        ("exo-1".into(), f64::NAN, Code::InvalidArgument),
        ("exo-1".into(), f64::INFINITY, Code::InvalidArgument),
        ("exo-1".into(), -175.0, Code::InvalidArgument),
        (ok.clone(), 175.0, Code::Ok),
    ];
    for (device, rate, want) in cases {
        let mut m = open_msg(MODEL, channels(), rate, 5);
        if let Some(pb::stream_request::Msg::Open(o)) = &mut m.msg {
            o.device_id = device.clone();
        }
        let got = match open(&mut c, m).await {
            Ok(mut s) => {
                s.tx.send(frames(0, synthetic(0, 175))).await.unwrap();
                match s.rx.message().await {
                    Ok(Some(d)) => {
                        assert_eq!(d.device_id, device);
                        Code::Ok
                    }
                    Ok(None) => Code::Unknown,
                    Err(e) => e.code(),
                }
            }
            Err(e) => {
                assert!(
                    e.message().len() < 300,
                    "the error does not echo the input: {}",
                    e.message()
                );
                e.code()
            }
        };
        assert_eq!(
            got,
            want,
            "device {:?} rate {rate}",
            &device[..device.len().min(12)]
        );
    }
    let text = http_get(server.http_addr, "/metrics").await.1;
    assert!(
        metric(&text, "exogate_limit_refusals_total{limit=\"device_id\"}") >= 9.0,
        "{text}"
    );
    server.stop().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_stream_that_never_opens_is_closed_by_the_server() {
    let _timing = TIMING.read().await;
    let mut cfg = config(&repository());
    cfg.stream.open_timeout = Duration::from_millis(300);
    let server = start(cfg).await;
    let mut c = client(&server).await;
    let (_tx, rx) = mpsc::channel::<pb::StreamRequest>(1);
    let t0 = Instant::now();
    let err = tokio::time::timeout(Duration::from_secs(10), c.stream(ReceiverStream::new(rx)))
        .await
        .expect("the server ends it, not the client's patience")
        .expect_err("refused");
    assert_eq!(err.code(), Code::DeadlineExceeded, "{err:?}");
    assert!(t0.elapsed() < Duration::from_secs(5));
    let text = http_get(server.http_addr, "/metrics").await.1;
    assert_eq!(
        metric(
            &text,
            "exogate_limit_refusals_total{limit=\"open_timeout\"}"
        ),
        1.0
    );
    assert_eq!(metric(&text, "exogate_active_streams"), 0.0);
    server.stop().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn open_streams_are_capped_and_a_closed_one_frees_its_slot() {
    let _timing = TIMING.read().await;
    let mut cfg = config(&repository());
    cfg.stream.max_streams = 2;
    let server = start(cfg).await;
    let mut c = client(&server).await;
    let a = open(&mut c, open_as(MODEL, "a", 0, 5)).await.unwrap();
    let mut b = open(&mut c, open_as(MODEL, "b", 0, 5)).await.unwrap();
    b.tx.send(frames(0, synthetic(0, 175))).await.unwrap();
    b.next().await;
    let err = match open(&mut c, open_as(MODEL, "c", 0, 5)).await {
        Ok(mut s) => s.rx.message().await.unwrap_err(),
        Err(e) => e,
    };
    assert_eq!(err.code(), Code::ResourceExhausted, "{err:?}");
    drop(a);
    eventually(
        Duration::from_secs(10),
        "a slot frees",
        async || match open(&mut c, open_as(MODEL, "d", 0, 5)).await {
            Ok(mut s) => {
                s.tx.send(frames(0, synthetic(0, 175))).await.unwrap();
                matches!(s.rx.message().await, Ok(Some(_)))
            }
            Err(_) => false,
        },
    )
    .await;
    server.stop().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_stream_faster_than_real_time_is_refused_not_queued() {
    let _timing = TIMING.read().await;
    let mut cfg = config(&repository());
    cfg.stream.intake.burst_s = Some(0.5);
    let server = start(cfg).await;
    let mut c = client(&server).await;
    let hop = 5u64;
    let mut s = open(&mut c, open_as(MODEL, "flood", 0, hop as u32))
        .await
        .unwrap();
    // Four seconds of samples at once, in frames of one hop: the budget holds a window and
    // 0.5 s (263 samples); the rest is refused.
    let n = 4 * 175;
    for t in (0..n).step_by(hop as usize) {
        s.tx.send(frames(t, synthetic(t, hop))).await.unwrap();
    }
    let ds = decisions_until(&mut s, n - 1).await.unwrap();
    let refused: Vec<_> = ds
        .iter()
        .filter(|d| reason(d) == pb::Reason::Overload)
        .collect();
    assert!(!refused.is_empty());
    assert!(
        ds.iter().all(|d| !d.assist),
        "nothing assists during a flood"
    );
    assert!(
        refused[0].detail.contains("faster than real time"),
        "{}",
        refused[0].detail
    );
    // Most of the flood never reached the model: at most the budget's worth of windows did.
    let scored = ds.iter().filter(|d| d.score.is_some()).count();
    assert!(scored <= (175 + 88) / hop as usize + 2, "{scored} scored");
    let text = http_get(server.http_addr, "/metrics").await.1;
    assert!(metric(&text, "exogate_overload_total{kind=\"rate\"}") >= refused.len() as f64);
    // Paced at real time afterwards, the stream is taken in again (a fresh warm-up).
    tokio::time::sleep(Duration::from_millis(1600)).await;
    let t = n;
    s.tx.send(frames(t, synthetic(t, 175))).await.unwrap();
    let d = s.next().await;
    assert_eq!(reason(&d), pb::Reason::WarmUp, "{d:?}");
    server.stop().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn dashboard_event_streams_are_capped() {
    let _timing = TIMING.read().await;
    let mut cfg = config(&repository());
    cfg.limits.max_sse_clients = 1;
    let server = start(cfg).await;
    async fn status_of_events(addr: std::net::SocketAddr) -> (u16, tokio::net::TcpStream) {
        let mut s = tokio::net::TcpStream::connect(addr).await.unwrap();
        let req =
            format!("GET /v1/events HTTP/1.1\r\nHost: {addr}\r\nAccept: text/event-stream\r\n\r\n");
        s.write_all(req.as_bytes()).await.unwrap();
        let mut buf = [0u8; 64];
        let n = s.read(&mut buf).await.unwrap();
        let head = String::from_utf8_lossy(&buf[..n]).to_string();
        let code = head
            .split_whitespace()
            .nth(1)
            .and_then(|c| c.parse().ok())
            .unwrap_or(0);
        (code, s)
    }
    let (first, held) = status_of_events(server.http_addr).await;
    assert_eq!(first, 200);
    let (second, _) = status_of_events(server.http_addr).await;
    assert_eq!(second, 503);
    drop(held);
    eventually(Duration::from_secs(10), "the slot frees", async || {
        status_of_events(server.http_addr).await.0 == 200
    })
    .await;
    server.stop().await.unwrap();
}

// ---------------------------------------------------------------------------------------------
// Fresh or disengaging.

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn no_assisting_decision_is_later_than_its_deadline() {
    // The case: full-window scoring, a deadline, three devices streaming a walking
    // signal at once; late results used to be sent as ordinary decisions. Which results are late
    // must not depend on this machine's speed: every 60th inference call stalls for 60 ms past
    // a 30 ms deadline (the others take a few ms), so some results are late and most are not.
    let three_devices = async |deadline: Duration| {
        let mut cfg = config(&repository());
        cfg.stream.incremental = false;
        cfg.stream.deadline = Some(deadline);
        cfg.load.backends = faulty(|b| Box::new(Hiccup(b, 0)));
        let server = start(cfg).await;
        let mut tasks = Vec::new();
        for dev in 0..3 {
            let addr = server.grpc_addr;
            tasks.push(tokio::spawn(async move {
                let mut c = pb::gate_client::GateClient::connect(format!("http://{addr}"))
                    .await
                    .unwrap();
                let hop = 5u64;
                let mut s = open(&mut c, open_as(MODEL, &format!("dev-{dev}"), 0, hop as u32))
                    .await
                    .unwrap();
                let n = 6 * 175;
                let mut out = Vec::new();
                for t in (0..n).step_by(hop as usize) {
                    s.tx.send(frames(t, walk(t, hop))).await.unwrap();
                    if t >= 175 {
                        out.push(s.next().await);
                    }
                }
                out
            }));
        }
        let mut all = Vec::new();
        for t in tasks {
            all.extend(t.await.unwrap());
        }
        server.stop().await.unwrap();
        all
    };
    let _timing = TIMING.write().await;
    let deadline_us = 30_000;
    let all = three_devices(Duration::from_micros(deadline_us)).await;
    let assists = all.iter().filter(|d| d.assist).count();
    let late = all
        .iter()
        .filter(|d| d.server_latency_us > deadline_us)
        .count();
    let deadline = all
        .iter()
        .filter(|d| reason(d) == pb::Reason::Deadline)
        .count();
    eprintln!(
        "deadline {deadline_us} us: {} decisions, {assists} assist, {late} later, {deadline} deadline",
        all.len()
    );
    assert!(assists > 0, "the signal is walking: the gate does assist");
    assert!(late > 0 && deadline >= late, "the stalls make results late");
    for d in &all {
        if d.server_latency_us > deadline_us {
            assert!(!d.assist, "a late decision assisted: {d:?}");
        }
    }
}

/// ONNX Runtime with every serving backend wrapped by `wrap` (the golden check on load runs on
/// the plain one): how these tests inject faults into inference.
#[derive(Debug)]
struct Faulty(fn(Box<dyn Backend>) -> Box<dyn Backend>);

impl BackendFactory for Faulty {
    fn open(&self, model: &GateModel) -> Result<Box<dyn Backend>, BackendOpenError> {
        OrtBackends::default().open(model)
    }

    fn serving(&self, backend: Box<dyn Backend>) -> Box<dyn Backend> {
        (self.0)(backend)
    }
}

pub(crate) fn faulty(wrap: fn(Box<dyn Backend>) -> Box<dyn Backend>) -> Arc<dyn BackendFactory> {
    Arc::new(Faulty(wrap))
}

/// Wraps the real backend: every 60th call stalls for 60 ms first.
struct Hiccup(Box<dyn Backend>, u64);

impl Backend for Hiccup {
    fn run(&mut self, input: &[f32], batch: usize) -> Result<Vec<Tensor>, InferError> {
        self.1 += 1;
        if self.1.is_multiple_of(60) {
            std::thread::sleep(Duration::from_millis(60));
        }
        self.0.run(input, batch)
    }
    fn io(&self) -> &IoSpec {
        self.0.io()
    }
}

/// Wraps the real backend: sleeps 20 ms a window before every call.
struct Slow(Box<dyn Backend>);

impl Backend for Slow {
    fn run(&mut self, input: &[f32], batch: usize) -> Result<Vec<Tensor>, InferError> {
        std::thread::sleep(Duration::from_millis(20) * batch as u32);
        self.0.run(input, batch)
    }
    fn io(&self) -> &IoSpec {
        self.0.io()
    }
}

/// Fails every call while `FAIL` is set.
static FAIL: AtomicBool = AtomicBool::new(true);

struct Failing(Box<dyn Backend>);

impl Backend for Failing {
    fn run(&mut self, input: &[f32], batch: usize) -> Result<Vec<Tensor>, InferError> {
        if FAIL.load(Ordering::SeqCst) {
            return Err(InferError::Run("injected failure".into()));
        }
        self.0.run(input, batch)
    }
    fn io(&self) -> &IoSpec {
        self.0.io()
    }
}

/// Panics on every call while `PANIC` is set.
static PANIC: AtomicBool = AtomicBool::new(true);

struct Panicking(Box<dyn Backend>);

impl Backend for Panicking {
    fn run(&mut self, input: &[f32], batch: usize) -> Result<Vec<Tensor>, InferError> {
        assert!(!PANIC.load(Ordering::SeqCst), "injected panic in inference");
        self.0.run(input, batch)
    }
    fn io(&self) -> &IoSpec {
        self.0.io()
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_slow_backend_gives_deadline_decisions_not_stale_ones() {
    let _timing = TIMING.read().await;
    let mut cfg = config(&repository());
    cfg.stream.incremental = false;
    cfg.stream.deadline = Some(Duration::from_millis(10));
    cfg.load.backends = faulty(|b| Box::new(Slow(b)));
    let server = start(cfg).await;
    let mut c = client(&server).await;
    let hop = 25u64;
    let mut s = open(&mut c, open_as(MODEL, "slow", 0, hop as u32))
        .await
        .unwrap();
    s.tx.send(frames(0, synthetic(0, 175 + 4 * hop)))
        .await
        .unwrap();
    let ds = decisions_until(&mut s, 174 + 4 * hop).await.unwrap();
    assert_eq!(ds.len(), 5);
    for d in &ds {
        assert_eq!(
            (reason(d), d.assist),
            (pb::Reason::Deadline, false),
            "{d:?}"
        );
    }
    assert!(ds.iter().any(|d| d.detail.contains("past the")), "{ds:?}");
    server.stop().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_failing_backend_gives_model_errors_and_turns_readiness_off_until_it_recovers() {
    let _timing = TIMING.read().await;
    let mut cfg = config(&repository());
    cfg.stream.incremental = false;
    cfg.load.backends = faulty(|b| Box::new(Failing(b)));
    FAIL.store(true, Ordering::SeqCst);
    let server = start(cfg).await;
    assert_eq!(http_get(server.http_addr, "/ready").await.0, 200);
    let mut c = client(&server).await;
    let mut s = open(&mut c, open_as(MODEL, "f", 0, 25)).await.unwrap();
    // Windows one at a time: a batch each, and each fails.
    let mut ds = Vec::new();
    s.tx.send(frames(0, synthetic(0, 175))).await.unwrap();
    ds.push(s.next().await);
    let mut t = 175;
    for _ in 0..3 {
        s.tx.send(frames(t, synthetic(t, 25))).await.unwrap();
        t += 25;
        ds.push(s.next().await);
    }
    assert!(
        ds.iter()
            .all(|d| reason(d) == pb::Reason::ModelError && !d.assist),
        "{ds:?}"
    );
    assert!(
        ds[0].detail.contains("injected failure"),
        "{}",
        ds[0].detail
    );
    // Every decision model_error is not a box to route devices to: not ready, until it recovers.
    eventually(Duration::from_secs(5), "/ready 503", async || {
        http_get(server.http_addr, "/ready").await.0 == 503
    })
    .await;
    let body = http_get(server.http_addr, "/ready").await.1;
    assert!(body.contains("ensemble-gait-phase"), "{body}");
    FAIL.store(false, Ordering::SeqCst);
    s.tx.send(frames(t, synthetic(t, 25))).await.unwrap();
    let d = s.next().await;
    assert!(d.score.is_some(), "scored again: {d:?}");
    eventually(Duration::from_secs(5), "/ready 200 again", async || {
        http_get(server.http_addr, "/ready").await.0 == 200
    })
    .await;
    server.stop().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_panicking_backend_turns_health_off_until_it_recovers() {
    let _timing = TIMING.read().await;
    let mut cfg = config(&repository());
    cfg.stream.incremental = false;
    cfg.load.backends = faulty(|b| Box::new(Panicking(b)));
    PANIC.store(true, Ordering::SeqCst);
    let server = start(cfg).await;
    let channel = tonic::transport::Channel::from_shared(format!("http://{}", server.grpc_addr))
        .unwrap()
        .connect()
        .await
        .unwrap();
    let mut health = tonic_health::pb::health_client::HealthClient::new(channel.clone());
    let serving =
        async |h: &mut tonic_health::pb::health_client::HealthClient<tonic::transport::Channel>| {
            h.check(tonic_health::pb::HealthCheckRequest {
                service: "exogate.v1.Gate".into(),
            })
            .await
            .unwrap()
            .into_inner()
            .status
                == tonic_health::pb::health_check_response::ServingStatus::Serving as i32
        };
    let mut gate = pb::gate_client::GateClient::new(channel);
    let hop = 25u64;
    let mut s = open(&mut gate, open_as(MODEL, "p", 0, hop as u32))
        .await
        .unwrap();
    // Windows one at a time: each is a batch of its own, and each panics.
    let mut t = 0;
    s.tx.send(frames(0, synthetic(0, 175))).await.unwrap();
    t += 175;
    let mut ds = vec![s.next().await];
    for _ in 0..3 {
        s.tx.send(frames(t, synthetic(t, hop))).await.unwrap();
        t += hop;
        ds.push(s.next().await);
    }
    for d in &ds {
        assert_eq!(
            (reason(d), d.assist),
            (pb::Reason::ModelError, false),
            "{d:?}"
        );
    }
    eventually(
        Duration::from_secs(5),
        "NOT_SERVING and /ready 503",
        async || !serving(&mut health).await && http_get(server.http_addr, "/ready").await.0 == 503,
    )
    .await;
    let text = http_get(server.http_addr, "/metrics").await.1;
    assert!(
        metric(
            &text,
            "exogate_inference_panics_total{model=\"ensemble-gait-phase\",version=\"1\"}"
        ) >= 4.0,
        "{text}"
    );
    // The thread survived: once inference works again, the stream is scored and health is back.
    PANIC.store(false, Ordering::SeqCst);
    s.tx.send(frames(t, synthetic(t, hop))).await.unwrap();
    let d = s.next().await;
    assert!(d.score.is_some(), "scored again: {d:?}");
    assert_eq!(reason(&d), pb::Reason::WarmUp);
    eventually(Duration::from_secs(5), "SERVING again", async || {
        serving(&mut health).await && http_get(server.http_addr, "/ready").await.0 == 200
    })
    .await;
    server.stop().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_drain_turns_health_off_before_the_streams_end() {
    let _timing = TIMING.read().await;
    let server = start(config(&repository())).await;
    let channel = tonic::transport::Channel::from_shared(format!("http://{}", server.grpc_addr))
        .unwrap()
        .connect()
        .await
        .unwrap();
    let mut health = tonic_health::pb::health_client::HealthClient::new(channel.clone());
    let mut gate = pb::gate_client::GateClient::new(channel);
    let mut s = open(&mut gate, open_as(MODEL, "d", 0, 5)).await.unwrap();
    s.tx.send(frames(0, synthetic(0, 175))).await.unwrap();
    s.next().await;
    let token = server.shutdown_token();
    let http = server.http_addr;
    let stopping = tokio::spawn(server.stop());
    let _ = token;
    let d = s.next().await;
    assert_eq!((reason(&d), d.assist), (pb::Reason::Draining, false));
    let st = health
        .check(tonic_health::pb::HealthCheckRequest {
            service: "exogate.v1.Gate".into(),
        })
        .await;
    // The listener may already be gone; if the health service still answers, it says so.
    if let Ok(r) = st {
        assert_eq!(
            r.into_inner().status,
            tonic_health::pb::health_check_response::ServingStatus::NotServing as i32
        );
    }
    let _ = http;
    stopping.await.unwrap().unwrap();
}

// ---------------------------------------------------------------------------------------------
// Score: below streaming priority, bounded.

fn score_request(n: usize) -> pb::ScoreRequest {
    pb::ScoreRequest {
        model: MODEL.into(),
        version: 0,
        channels: channels(),
        hop: 5,
        windows: (0..n)
            .map(|i| pb::WindowData {
                data: synthetic(i as u64 * 5, 175),
            })
            .collect(),
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn score_calls_are_limited_and_protected() {
    let _timing = TIMING.read().await;
    let mut cfg = config(&repository());
    cfg.stream.score.max_windows = 20;
    cfg.stream.score.concurrency = 1;
    cfg.admin = AdminAuth::new(Some(TOKEN.into()), true).unwrap();
    cfg.load.backends = faulty(|b| Box::new(Slow(b)));
    let server = start(cfg).await;
    let mut c = client(&server).await;
    let err = c.score(score_request(2)).await.unwrap_err();
    assert_eq!(
        err.code(),
        Code::Unauthenticated,
        "protected reads: {err:?}"
    );
    let err = c
        .score(with_token(score_request(21), TOKEN))
        .await
        .unwrap_err();
    assert_eq!(err.code(), Code::ResourceExhausted, "{err:?}");
    assert!(err.message().contains("at most 20"), "{}", err.message());
    // One call at a time: a second call while the first runs (20 windows x 20 ms) is refused.
    let mut c2 = c.clone();
    let first = tokio::spawn(async move { c2.score(with_token(score_request(20), TOKEN)).await });
    tokio::time::sleep(Duration::from_millis(100)).await;
    let err = c
        .score(with_token(score_request(1), TOKEN))
        .await
        .unwrap_err();
    assert_eq!(err.code(), Code::ResourceExhausted, "{err:?}");
    let r = first.await.unwrap().unwrap().into_inner();
    assert_eq!(r.scores.len(), 20);
    assert!(r.scores.iter().all(|s| s.is_finite()));
    c.score(with_token(score_request(1), TOKEN))
        .await
        .expect("free again");
    let text = http_get_auth(server.http_addr, "/metrics").await;
    assert_eq!(
        metric(
            &text,
            "exogate_limit_refusals_total{limit=\"score_concurrency\"}"
        ),
        1.0
    );
    assert_eq!(
        metric(
            &text,
            "exogate_limit_refusals_total{limit=\"score_windows\"}"
        ),
        1.0
    );
    assert_eq!(
        metric(&text, "exogate_limit_refusals_total{limit=\"score_auth\"}"),
        1.0
    );
    server.stop().await.unwrap();
}

async fn http_get_auth(addr: std::net::SocketAddr, path: &str) -> String {
    http_request(addr, "GET", path, Some(TOKEN), "").await.1
}

/// The overload test: a flooder of every kind beside paced devices; the paced devices keep
/// their deadlines.
/// A runtime for a test's load, apart from the server's async workers (as on other machines).
/// `background`: at background priority, for load whose own work would run elsewhere (a flood,
/// a storm): the timing tests measure what the server lets it do to the others, not the load
/// generator sharing the two cores.
pub(crate) fn load_runtime(background: bool) -> tokio::runtime::Runtime {
    let mut b = tokio::runtime::Builder::new_multi_thread();
    b.worker_threads(2).enable_all();
    if background {
        b.on_thread_start(|| {
            let _ = exogate_core::niceness::lower_current_thread();
        });
    }
    b.build().unwrap()
}

/// A device at 175 Hz, hop 5 (a decision every 28.6 ms, its deadline), opening `after` the
/// start, then sending its first window and a hop's frame every period for `run_for`: every
/// decision it got.
pub(crate) async fn paced_device(
    addr: std::net::SocketAddr,
    device: String,
    after: Duration,
    run_for: Duration,
) -> Vec<pb::Decision> {
    tokio::time::sleep(after).await;
    let mut c = pb::gate_client::GateClient::connect(format!("http://{addr}"))
        .await
        .unwrap();
    let hop = 5u64;
    let mut s = open(&mut c, open_as(MODEL, &device, 0, hop as u32))
        .await
        .unwrap();
    let (dtx, mut drx) = mpsc::unbounded_channel();
    let reader = tokio::spawn(async move {
        while let Ok(Some(d)) = s.rx.message().await {
            let _ = dtx.send(d);
        }
    });
    s.tx.send(frames(0, walk(0, 175))).await.unwrap();
    let mut t = 175u64;
    let mut tick = tokio::time::interval(Duration::from_secs_f64(hop as f64 / 175.0));
    let t0 = Instant::now();
    while t0.elapsed() < run_for {
        tick.tick().await;
        s.tx.send(frames(t, walk(t, hop))).await.unwrap();
        t += hop;
    }
    drop(s.tx);
    let _ = reader.await;
    let mut ds = Vec::new();
    while let Ok(d) = drx.try_recv() {
        ds.push(d);
    }
    ds
}

/// `n` paced devices ([`paced_device`], on `clients`) opening 150 ms apart from `first_after`,
/// for `run_for`; then `stop` is set and the `floods` are waited for. Every paced decision
/// from each stream's first second on: its first window (a whole window through the
/// incremental state at once) and the filter's warm-up are disengaged whatever their timing;
/// from then on every decision could assist, and those are the ones a flood must not delay.
pub(crate) async fn paced_beside(
    addr: std::net::SocketAddr,
    clients: &tokio::runtime::Runtime,
    n: u64,
    first_after: Duration,
    run_for: Duration,
    stop: &AtomicBool,
    floods: Vec<tokio::task::JoinHandle<()>>,
) -> Vec<pb::Decision> {
    let paced: Vec<_> = (0..n)
        .map(|dev| {
            clients.spawn(paced_device(
                addr,
                format!("paced-{dev}"),
                first_after + Duration::from_millis(150 * dev),
                run_for,
            ))
        })
        .collect();
    let mut all = Vec::new();
    for p in paced {
        all.extend(p.await.unwrap().into_iter().filter(|d| d.seq >= 2 * 175));
    }
    stop.store(true, Ordering::Relaxed);
    for f in floods {
        let _ = tokio::time::timeout(Duration::from_secs(30), f).await;
    }
    all
}

/// The `deadline` decisions of `all`, each printed.
pub(crate) fn late_ones(all: &[pb::Decision]) -> Vec<&pb::Decision> {
    let late: Vec<_> = all
        .iter()
        .filter(|d| reason(d) == pb::Reason::Deadline)
        .collect();
    for d in &late {
        eprintln!(
            "late: {} seq {} {} us {}",
            d.device_id, d.seq, d.server_latency_us, d.detail
        );
    }
    late
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn flooders_do_not_push_paced_devices_past_their_deadlines() {
    let _timing = TIMING.write().await;
    let mut cfg = config(&repository());
    cfg.stream.deadline = None; // one control period: the real deadline
    cfg.stream.intake.burst_s = Some(0.5);
    cfg.max_message_bytes = 8 << 20; // 300-window Score calls (3.4 MB) are served, as by default
    let server = start(cfg).await;
    let addr = server.grpc_addr;
    // The clients run on a runtime of their own, as they would on other machines: they share
    // the CPU with the server, not its async workers. The flooders' own work (encoding 3.4 MB
    // calls, a message every 1.4 ms) runs at background priority.
    let clients = load_runtime(false);
    let flood_rt = load_runtime(true);
    let stop = Arc::new(AtomicBool::new(false));
    let run_for = Duration::from_secs(12);
    let mut floods = Vec::new();
    let kinds = std::env::var("EXOGATE_FLOODS").unwrap_or_else(|_| "score,big,fast".into());
    // Two Score callers with 300 windows each, over and over.
    for _ in 0..if kinds.contains("score") { 2 } else { 0 } {
        let stop = stop.clone();
        floods.push(flood_rt.spawn(async move {
            let mut c = pb::gate_client::GateClient::connect(format!("http://{addr}"))
                .await
                .unwrap();
            let mut calls = 0;
            while !stop.load(Ordering::Relaxed) && calls < 100 {
                let _ = c.score(score_request(300)).await;
                calls += 1;
            }
        }));
    }
    // One device sending 4096-sample frames back to back, one a hop at a time but 20x real time.
    for (dev, chunk) in [("big-frames", 4096u64), ("fast", 5)] {
        if !kinds.contains(if chunk == 5 { "fast" } else { "big" }) {
            continue;
        }
        let stop = stop.clone();
        floods.push(flood_rt.spawn(async move {
            let mut c = pb::gate_client::GateClient::connect(format!("http://{addr}"))
                .await
                .unwrap();
            let mut s = open(&mut c, open_as(MODEL, dev, 0, 5)).await.unwrap();
            let drain =
                tokio::spawn(async move { while let Ok(Some(_)) = s.rx.message().await {} });
            let mut t = 0u64;
            let t0 = Instant::now();
            while !stop.load(Ordering::Relaxed) && t0.elapsed() < Duration::from_secs(30) {
                if s.tx
                    .send(frames(t, synthetic(t % 1000, chunk)))
                    .await
                    .is_err()
                {
                    break;
                }
                t += chunk;
                if chunk == 5 {
                    // 5 samples every 1.4 ms: 20x the 175 Hz rate.
                    tokio::time::sleep(Duration::from_micros(1400)).await;
                } else {
                    tokio::task::yield_now().await;
                }
            }
            drop(s.tx);
            let _ = drain.await;
        }));
    }
    // Four paced devices at 175 Hz, hop 5; they do not all open at the same instant.
    let all = paced_beside(addr, &clients, 4, Duration::ZERO, run_for, &stop, floods).await;
    let late = late_ones(&all).len();
    let refused = all
        .iter()
        .filter(|d| reason(d) == pb::Reason::Overload)
        .count();
    eprintln!(
        "paced decisions {}, deadline {late}, overload {refused}",
        all.len()
    );
    assert!(all.len() >= 4 * 250, "{} decisions", all.len());
    assert_eq!(refused, 0, "paced devices are never refused");
    assert!(
        (late as f64) < 0.01 * all.len() as f64,
        "{late} of {} paced decisions missed their deadline",
        all.len()
    );
    assert!(
        all.iter().any(|d| d.assist),
        "the paced devices are walking and assisted"
    );
    let text = http_get(server.http_addr, "/metrics").await.1;
    if kinds.contains("fast") || kinds.contains("big") {
        assert!(metric(&text, "exogate_overload_total{kind=\"rate\"}") > 0.0);
    }
    server.stop().await.unwrap();
    clients.shutdown_background();
    flood_rt.shutdown_background();
}

/// Devices connecting all at once (a fleet booting, another box's devices failing over here)
/// bring their first windows together: each a whole window through the incremental state. The
/// devices already streaming must keep their deadlines meanwhile.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
#[ignore = "timing: `make test` runs it alone (tests/run.sh); beside the other tests of this \
            binary it measures their CPU, not the server's scheduling"]
async fn a_connection_storm_does_not_push_streaming_devices_past_their_deadlines() {
    let _timing = TIMING.write().await;
    let mut cfg = config(&repository());
    cfg.stream.deadline = None; // one control period: the real deadline
    let server = start(cfg).await;
    let addr = server.grpc_addr;
    // The storm's own work runs at background priority.
    let clients = load_runtime(false);
    let storm_rt = load_runtime(true);
    let run_for = Duration::from_secs(9);
    // Four paced devices at 175 Hz, hop 5, opening 100 ms apart.
    let paced: Vec<_> = (0..4u64)
        .map(|dev| {
            clients.spawn(paced_device(
                addr,
                format!("steady-{dev}"),
                Duration::from_millis(100 * dev),
                run_for,
            ))
        })
        .collect();
    // Three storms, 2 s apart once the steady devices assist: 48 devices open at once, each
    // with its first window in one frame, stream at hop 1 for a few frames and leave (what is
    // tested is their first windows, not a sustained load past the server's capacity).
    let mut storms = Vec::new();
    for wave in 0..3u64 {
        for dev in 0..48u64 {
            storms.push(storm_rt.spawn(async move {
                tokio::time::sleep(Duration::from_millis(2500 + 2000 * wave)).await;
                let Ok(mut c) =
                    pb::gate_client::GateClient::connect(format!("http://{addr}")).await
                else {
                    return 0;
                };
                let Ok(mut s) =
                    open(&mut c, open_as(MODEL, &format!("storm-{wave}-{dev}"), 0, 1)).await
                else {
                    return 0;
                };
                let drain = tokio::spawn(async move {
                    let mut n = 0usize;
                    while let Ok(Some(_)) = s.rx.message().await {
                        n += 1;
                    }
                    n
                });
                let _ = s.tx.send(frames(0, walk(dev * 7, 175))).await;
                let mut tick = tokio::time::interval(Duration::from_secs_f64(5.0 / 175.0));
                for t in (175..200u64).step_by(5) {
                    tick.tick().await;
                    if s.tx.send(frames(t, walk(dev * 7 + t, 5))).await.is_err() {
                        break;
                    }
                }
                drop(s.tx);
                drain.await.unwrap_or(0)
            }));
        }
    }
    // From each steady stream's second window on (its first is disengaged whatever its timing).
    let mut all = Vec::new();
    for p in paced {
        all.extend(p.await.unwrap().into_iter().filter(|d| d.seq >= 2 * 175));
    }
    let mut storm_decisions = 0;
    for s in storms {
        storm_decisions += tokio::time::timeout(Duration::from_secs(30), s)
            .await
            .map_or(0, |r| r.unwrap_or(0));
    }
    let late = late_ones(&all);
    eprintln!(
        "steady decisions {}, deadline {}; storm decisions {storm_decisions}",
        all.len(),
        late.len()
    );
    assert!(all.len() >= 4 * 250, "{} decisions", all.len());
    // A first window and 25 samples at hop 1: 26 decisions per storm device.
    assert!(
        storm_decisions >= 3 * 48 * 26,
        "the storms were served ({storm_decisions} decisions)"
    );
    // What a storm must not do: hold the inference thread. Unbounded, one batch stepped all 48
    // first windows (8,400 steps: 0.1-1 s here); bounded, batches stay under 25 ms (under 12 ms
    // but for a few preempted ones), and 100 ms leaves room for a loaded machine.
    let text = http_get(server.http_addr, "/metrics").await.1;
    let series = format!("{{model=\"{MODEL}\",version=\"1\"");
    let batches = metric(
        &text,
        &format!("exogate_inference_duration_seconds_count{series}"),
    );
    let within = metric(
        &text,
        &format!("exogate_inference_duration_seconds_bucket{series},le=\"0.1\"}}"),
    );
    assert!(batches > 0.0, "no batches counted:\n{text}");
    assert_eq!(
        batches - within,
        0.0,
        "{} of {batches} batches took longer than 100 ms:\n{}",
        batches - within,
        text.lines()
            .filter(|l| l.starts_with("exogate_inference_duration_seconds_bucket"))
            .collect::<Vec<_>>()
            .join("\n")
    );
    // End to end, with this machine's two cores shared by the test's own clients and the
    // storms' (the server's share varies from run to run): the steady devices keep nearly
    // every deadline (unbounded batches: ~11 % late, run alone).
    assert!(
        (late.len() as f64) < 0.05 * all.len() as f64,
        "{} of {} steady decisions missed their deadline while devices connected",
        late.len(),
        all.len()
    );
    assert!(
        all.iter().any(|d| d.assist),
        "the steady devices are walking and assisted"
    );
    server.stop().await.unwrap();
    clients.shutdown_background();
    storm_rt.shutdown_background();
}

/// A device that keeps sending but stops reading its decisions (a stalled reader in the firmware):
/// HTTP/2 flow control holds its decisions, and its stream's loop, which runs as its response is
/// read, waits with them. Nothing of it reaches the other devices. When it reads again, the
/// samples held in the stream's buffer meanwhile count their deadline from the wake that brought
/// them in, seconds ago: they disengage (`deadline`, or `overload` past the real-time budget),
/// none assists; it assists again once fresh samples have refilled its filter, and when it goes
/// its slot is freed.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_device_that_stops_reading_holds_up_only_itself() {
    let _timing = TIMING.write().await;
    let mut cfg = config(&repository());
    cfg.stream.deadline = None; // one control period: the real deadline
    let server = start(cfg).await;
    let addr = server.grpc_addr;
    let clients = load_runtime(false);
    let reads = clients.spawn(paced_device(
        addr,
        "reads".into(),
        Duration::ZERO,
        Duration::from_secs(7),
    ));
    // The stalled device's connection takes 8 KiB of decisions (~80) before flow control holds
    // the rest: the stall comes within half a second, not after the default 2 MiB.
    let channel = tonic::transport::Endpoint::from_shared(format!("http://{addr}"))
        .unwrap()
        .initial_stream_window_size(Some(8 << 10))
        .connect()
        .await
        .unwrap();
    let mut c = pb::gate_client::GateClient::new(channel);
    let GateStream { tx, mut rx } = open(&mut c, open_as(MODEL, "stalls", 0, 1)).await.unwrap();
    let period = Duration::from_secs_f64(1.0 / 175.0);
    tx.send(frames(0, walk(0, 175))).await.unwrap();
    let mut t = 175u64;
    let mut tick = tokio::time::interval(period);
    // 4 s sending, reading nothing; then 3 s more, reading.
    let t0 = Instant::now();
    while t0.elapsed() < Duration::from_secs(4) {
        tick.tick().await;
        // Never blocks the test: a frame the full queue refuses is a frame the device lost.
        let _ = tx.try_send(frames(t, walk(t, 1)));
        t += 1;
    }
    let reader = tokio::spawn(async move {
        let mut ds = Vec::new();
        while let Ok(Some(d)) = rx.message().await {
            ds.push(d);
        }
        ds
    });
    let t1 = Instant::now();
    while t1.elapsed() < Duration::from_secs(3) {
        tick.tick().await;
        let _ = tx.try_send(frames(t, walk(t, 1)));
        t += 1;
    }
    drop(tx);
    let stalled = tokio::time::timeout(Duration::from_secs(30), reader)
        .await
        .unwrap()
        .unwrap();
    let read: Vec<_> = reads
        .await
        .unwrap()
        .into_iter()
        .filter(|d| d.seq >= 2 * 175)
        .collect();
    let count = |r: pb::Reason| stalled.iter().filter(|d| reason(d) == r).count();
    eprintln!(
        "stalled device: {} decisions, deadline {}, overload {}, assist {}; the reading device: {}",
        stalled.len(),
        count(pb::Reason::Deadline),
        count(pb::Reason::Overload),
        stalled.iter().filter(|d| d.assist).count(),
        read.len()
    );
    // The other device kept its deadlines.
    let late = late_ones(&read).len();
    assert!(read.len() >= 150, "{} decisions", read.len());
    assert!(
        (late as f64) < 0.01 * read.len() as f64,
        "{late} of {} decisions of the reading device missed their deadline",
        read.len()
    );
    assert!(read.iter().any(|d| d.assist), "the reading device assists");
    // The stalled one: ~600 samples held (3.5 s at 175 Hz after its 8 KiB of decisions), each
    // disengaged; no assist later than its deadline; every sample answered once; assisting
    // again at the end.
    let held = count(pb::Reason::Deadline) + count(pb::Reason::Overload);
    assert!(
        held >= 300,
        "the samples held while the device did not read disengage: {held}"
    );
    let deadline_us = period.as_micros() as u64;
    for d in stalled.iter().filter(|d| d.assist) {
        assert!(
            d.server_latency_us <= deadline_us,
            "an assist {} us after its message (deadline {deadline_us} us): {d:?}",
            d.server_latency_us
        );
    }
    let seqs: Vec<u64> = stalled.iter().map(|d| d.seq).collect();
    assert!(
        seqs.windows(2).all(|w| w[1] == w[0] + 1),
        "one decision a sample, in order, across the stall"
    );
    assert_eq!(seqs.first(), Some(&174));
    let last_second = &stalled[stalled.len().saturating_sub(175)..];
    assert!(
        last_second.iter().any(|d| d.assist),
        "the device assists again once it reads"
    );
    // Its slot is free: the only stream left was the reading device's, now gone too.
    eventually(Duration::from_secs(10), "both slots free", async || {
        server.metrics.active_streams.get() == 0
    })
    .await;
    server.stop().await.unwrap();
    clients.shutdown_background();
}

// ---------------------------------------------------------------------------------------------
// Model change.

/// Copies `<repo>/<model>/1` to `<dir>/<model>/<as_version>` with `edit` applied to its manifest.
fn copy_edited(
    dir: &Path,
    model: &str,
    as_version: u32,
    edit: impl FnOnce(&mut serde_json::Value),
) {
    let dst = copy_bundle(&repository(), dir, model, 1, as_version);
    let p = dst.join("manifest.json");
    let mut m: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&p).unwrap()).unwrap();
    edit(&mut m);
    std::fs::write(&p, serde_json::to_string(&m).unwrap()).unwrap();
}

async fn load(server: &exogate::RunningServer, model: &str, version: u32) -> pb::ModelStatus {
    models_client(server)
        .await
        .load(with_token(
            pb::LoadModelRequest {
                name: model.into(),
                version,
            },
            TOKEN,
        ))
        .await
        .unwrap()
        .into_inner()
}

fn admin_config(repo: &Path) -> exogate::ServerConfig {
    let mut cfg = config(repo);
    cfg.admin = AdminAuth::new(Some(TOKEN.into()), false).unwrap();
    cfg
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_stream_stays_on_its_version_when_the_new_default_takes_other_input() {
    let _timing = TIMING.read().await;
    let repo = tempfile::tempdir().unwrap();
    copy_bundle(&repository(), repo.path(), AE, 1, 1);
    let server = start(admin_config(repo.path())).await;
    let mut c = client(&server).await;
    let hop = 25u64;
    let mut s = open(&mut c, open_as(AE, "stay", 0, hop as u32))
        .await
        .unwrap();
    s.tx.send(frames(0, synthetic(0, 175 + 4 * hop)))
        .await
        .unwrap();
    let ds = decisions_until(&mut s, 174 + 4 * hop).await.unwrap();
    assert!(ds.iter().all(|d| d.version == 1));
    // v2: the same network, but its manifest names other channels; v3: another rate.
    copy_edited(repo.path(), AE, 2, |m| {
        m["channels"][0]["name"] = "left_accel_x_other".into()
    });
    assert_eq!(load(&server, AE, 2).await.default_version, 2);
    let mut t = 175 + 4 * hop;
    s.tx.send(frames(t, synthetic(t, 4 * hop))).await.unwrap();
    t += 4 * hop;
    let ds = decisions_until(&mut s, t - 1).await.unwrap();
    assert_eq!(ds.len(), 4, "a decision at every hop: {ds:?}");
    assert!(
        ds.iter().all(|d| d.version == 1),
        "scored by the version it opened with: {ds:?}"
    );
    copy_edited(repo.path(), AE, 3, |m| {
        // 175 samples at 100 Hz: a 1.75 s window (a manifest's window_s must match its window)
        m["sample_rate_hz"] = 100.0.into();
        m["window_s"] = 1.75.into();
    });
    assert_eq!(load(&server, AE, 3).await.default_version, 3);
    s.tx.send(frames(t, synthetic(t, 4 * hop))).await.unwrap();
    t += 4 * hop;
    let ds = decisions_until(&mut s, t - 1).await.unwrap();
    assert_eq!(ds.len(), 4);
    assert!(ds.iter().all(|d| d.version == 1));
    server.stop().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn across_a_swap_every_hop_gets_a_disengaging_decision_until_the_new_filter_is_full() {
    let _timing = TIMING.read().await;
    let repo = tempfile::tempdir().unwrap();
    copy_bundle(&repository(), repo.path(), MODEL, 1, 1);
    let server = start(admin_config(repo.path())).await;
    let mut c = client(&server).await;
    let hop = 5u64;
    let mut s = open(&mut c, open_as(MODEL, "swap", 0, hop as u32))
        .await
        .unwrap();
    let warm = 175 + 2 * 175;
    s.tx.send(frames(0, walk(0, warm))).await.unwrap();
    let before = decisions_until(&mut s, warm - 1).await.unwrap();
    assert!(
        before.last().unwrap().assist,
        "walking: assisting before the swap"
    );
    copy_bundle(&repository(), repo.path(), MODEL, 1, 2);
    assert_eq!(load(&server, MODEL, 2).await.default_version, 2);
    let n = 2 * 175;
    for t in (warm..warm + n).step_by(hop as usize) {
        s.tx.send(frames(t, walk(t, hop))).await.unwrap();
    }
    let after = decisions_until(&mut s, warm + n - 1).await.unwrap();
    // One decision per hop, none missing, in order.
    let seqs: Vec<u64> = after.iter().map(|d| d.seq).collect();
    let want: Vec<u64> = (warm..warm + n)
        .step_by(hop as usize)
        .map(|t| t + hop - 1)
        .collect();
    assert_eq!(seqs, want);
    let first_v2 = after
        .iter()
        .position(|d| d.version == 2)
        .expect("moved to v2");
    // From the move: warm-up for the filter (88/5 -> 18 windows), then the hold (0.5 s).
    let filter = (88.0f64 / hop as f64).round() as usize;
    let hold = (0.5 * 175.0 / hop as f64).floor() as usize;
    for d in &after[first_v2..first_v2 + filter - 1] {
        assert_eq!((reason(d), d.assist), (pb::Reason::WarmUp, false), "{d:?}");
    }
    assert!(
        after[first_v2..first_v2 + filter - 1 + hold]
            .iter()
            .all(|d| !d.assist)
    );
    assert!(
        after.last().unwrap().assist,
        "assisting again on v2 once warm and held"
    );
    server.stop().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn model_control_under_load_gives_each_window_one_decision_from_one_version() {
    let _timing = TIMING.read().await;
    let repo = tempfile::tempdir().unwrap();
    copy_bundle(&repository(), repo.path(), MODEL, 1, 1);
    copy_bundle(&repository(), repo.path(), MODEL, 1, 2);
    let server = start(admin_config(repo.path())).await;
    let addr = server.grpc_addr;
    let hop = 5u64;
    let total = 6 * 175u64;
    let mut streams = Vec::new();
    for dev in 0..3 {
        streams.push(tokio::spawn(async move {
            let mut c = pb::gate_client::GateClient::connect(format!("http://{addr}"))
                .await
                .unwrap();
            let mut s = open(
                &mut c,
                open_as(MODEL, &format!("load-{dev}"), 0, hop as u32),
            )
            .await
            .unwrap();
            let (dtx, mut drx) = mpsc::unbounded_channel();
            let reader = tokio::spawn(async move {
                let mut end = None;
                loop {
                    match s.rx.message().await {
                        Ok(Some(d)) => {
                            let _ = dtx.send(d);
                        }
                        Ok(None) => break,
                        Err(e) => {
                            end = Some(e);
                            break;
                        }
                    }
                }
                end
            });
            s.tx.send(frames(0, walk(0, 175))).await.unwrap();
            let mut tick = tokio::time::interval(Duration::from_secs_f64(hop as f64 / 175.0 / 4.0));
            let mut t = 175;
            while t < total {
                tick.tick().await;
                if s.tx.send(frames(t, walk(t, hop))).await.is_err() {
                    break;
                }
                t += hop;
            }
            drop(s.tx);
            let end = reader.await.unwrap();
            let mut ds = Vec::new();
            while let Ok(d) = drx.try_recv() {
                ds.push(d);
            }
            (ds, end)
        }));
    }
    // Meanwhile: set the default back and forth, unload and load v2.
    let mut admin = models_client(&server).await;
    for round in 0..6 {
        tokio::time::sleep(Duration::from_millis(150)).await;
        let v = if round % 2 == 0 { 1 } else { 2 };
        admin
            .set_default(with_token(
                pb::SetDefaultRequest {
                    name: MODEL.into(),
                    version: v,
                },
                TOKEN,
            ))
            .await
            .unwrap();
        tokio::time::sleep(Duration::from_millis(150)).await;
        if round == 3 {
            admin
                .unload(with_token(
                    pb::UnloadModelRequest {
                        name: MODEL.into(),
                        version: 2,
                    },
                    TOKEN,
                ))
                .await
                .unwrap();
            tokio::time::sleep(Duration::from_millis(150)).await;
            admin
                .load(with_token(
                    pb::LoadModelRequest {
                        name: MODEL.into(),
                        version: 2,
                    },
                    TOKEN,
                ))
                .await
                .unwrap();
        }
    }
    let filter = (88.0f64 / hop as f64).round() as usize;
    let hold = (0.5 * 175.0 / hop as f64).floor() as usize;
    let mut moves = 0;
    for s in streams {
        let (ds, end) = s.await.unwrap();
        assert!(
            end.is_none(),
            "following streams move, they do not end: {end:?}"
        );
        let seqs: Vec<u64> = ds.iter().map(|d| d.seq).collect();
        let want: Vec<u64> = (174..total).step_by(hop as usize).collect();
        assert_eq!(seqs, want, "exactly one decision per window, in order");
        // After every change of version: no assist before a full filter and the hold.
        let mut since = usize::MAX;
        for (i, d) in ds.iter().enumerate() {
            if i > 0 && d.version != ds[i - 1].version {
                since = 0;
                moves += 1;
            }
            if d.assist && since != usize::MAX {
                assert!(
                    since >= filter - 1 + hold,
                    "assisted {since} windows after a move: {d:?}"
                );
            }
            since = since.saturating_add(1);
        }
    }
    assert!(moves >= 3, "the streams did move ({moves} moves)");
    server.stop().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_unloaded_version_ends_its_pinned_streams_and_moves_the_others() {
    let _timing = TIMING.read().await;
    let repo = tempfile::tempdir().unwrap();
    copy_bundle(&repository(), repo.path(), MODEL, 1, 1);
    copy_bundle(&repository(), repo.path(), MODEL, 1, 2);
    let server = start(admin_config(repo.path())).await;
    let mut c = client(&server).await;
    let mut admin = models_client(&server).await;
    admin
        .set_default(with_token(
            pb::SetDefaultRequest {
                name: MODEL.into(),
                version: 1,
            },
            TOKEN,
        ))
        .await
        .unwrap();
    let mut pinned = open(&mut c, open_as(MODEL, "pinned", 1, 25)).await.unwrap();
    let mut follow = open(&mut c, open_as(MODEL, "follow", 0, 25)).await.unwrap();
    for s in [&mut pinned, &mut follow] {
        s.tx.send(frames(0, synthetic(0, 175))).await.unwrap();
        assert_eq!(s.next().await.version, 1);
    }
    admin
        .unload(with_token(
            pb::UnloadModelRequest {
                name: MODEL.into(),
                version: 1,
            },
            TOKEN,
        ))
        .await
        .unwrap();
    let last = pinned.next().await;
    assert_eq!(
        (reason(&last), last.assist),
        (pb::Reason::ModelError, false)
    );
    assert_eq!(
        pinned.rx.message().await.unwrap_err().code(),
        Code::FailedPrecondition
    );
    follow
        .tx
        .send(frames(175, synthetic(175, 25)))
        .await
        .unwrap();
    let d = follow.next().await;
    assert_eq!(
        (d.version, reason(&d), d.assist),
        (2, pb::Reason::WarmUp, false),
        "{d:?}"
    );
    server.stop().await.unwrap();
}

// ---------------------------------------------------------------------------------------------
// Vanished devices.

/// A loopback TCP proxy that can go silent (drop everything, both ways) like a lost network.
async fn silent_proxy(to: std::net::SocketAddr) -> (std::net::SocketAddr, Arc<AtomicBool>) {
    /// Copies `from` to `to` until muted; then keeps both open and forwards nothing.
    async fn pump(
        mut from: tokio::net::tcp::OwnedReadHalf,
        mut to: tokio::net::tcp::OwnedWriteHalf,
        mute: Arc<AtomicBool>,
    ) {
        let mut buf = vec![0u8; 16384];
        while let Ok(n) = from.read(&mut buf).await {
            if n == 0 || (!mute.load(Ordering::SeqCst) && to.write_all(&buf[..n]).await.is_err()) {
                break;
            }
        }
        std::future::pending::<()>().await;
    }
    let l = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let addr = l.local_addr().unwrap();
    let mute = Arc::new(AtomicBool::new(false));
    let m = mute.clone();
    tokio::spawn(async move {
        while let Ok((inbound, _)) = l.accept().await {
            let outbound = tokio::net::TcpStream::connect(to).await.unwrap();
            let (ri, wi) = inbound.into_split();
            let (ro, wo) = outbound.into_split();
            tokio::spawn(pump(ri, wo, m.clone()));
            tokio::spawn(pump(ro, wi, m.clone()));
        }
    });
    (addr, mute)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_device_that_vanishes_is_reaped_by_the_keepalive() {
    let _timing = TIMING.read().await;
    let mut cfg = config(&repository());
    cfg.limits.http2_keepalive_interval = Duration::from_millis(300);
    cfg.limits.http2_keepalive_timeout = Duration::from_millis(300);
    let server = start(cfg).await;
    let (proxy, mute) = silent_proxy(server.grpc_addr).await;
    let mut c = pb::gate_client::GateClient::connect(format!("http://{proxy}"))
        .await
        .unwrap();
    let mut s = open(&mut c, open_as(MODEL, "gone", 0, 5)).await.unwrap();
    s.tx.send(frames(0, synthetic(0, 175))).await.unwrap();
    s.next().await;
    let active = async || {
        metric(
            &http_get(server.http_addr, "/metrics").await.1,
            "exogate_active_streams",
        )
    };
    assert_eq!(active().await, 1.0);
    mute.store(true, Ordering::SeqCst);
    eventually(
        Duration::from_secs(10),
        "the server reaps the vanished stream",
        async || active().await == 0.0,
    )
    .await;
    server.stop().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_routing_reload_that_fails_changes_nothing_at_all() {
    let _timing = TIMING.read().await;
    let repo = tempfile::tempdir().unwrap();
    copy_bundle(&repository(), repo.path(), MODEL, 1, 1);
    copy_bundle(&repository(), repo.path(), MODEL, 1, 2);
    let file = repo.path().join("routing.toml");
    std::fs::write(
        &file,
        format!("[groups.g]\nprimaries = [{{ model = \"{MODEL}\" }}]\n"),
    )
    .unwrap();
    let mut cfg = admin_config(repo.path());
    cfg.routing = exogate_core::routing::RoutingConfig::from_file(&file).unwrap();
    cfg.routing_file = Some(file.clone());
    let server = start(cfg).await;
    let state = || {
        let s = server.registry.snapshot();
        let versions: Vec<u32> = s.models[MODEL].versions.keys().copied().collect();
        (
            versions,
            s.models[MODEL].default,
            s.groups.keys().cloned().collect::<Vec<_>>(),
            s.policies.len(),
        )
    };
    let before = state();
    assert_eq!(before, (vec![1, 2], 2, vec!["g".to_string()], 0));
    let generation = server.registry.generation();
    // Valid policies that would unload v2 and pin v1, with a group that names no loaded model:
    // refused as a whole (the policies used to apply before the groups failed).
    std::fs::write(
        &file,
        format!(
            "[models.{MODEL}]\nversions = [1]\ndefault = 1\n\n[groups.h]\nprimaries = [{{ model = \"no-such-model\" }}]\n"
        ),
    )
    .unwrap();
    let (code, body) = http_request(
        server.http_addr,
        "POST",
        "/v1/routing/reload",
        Some(TOKEN),
        "",
    )
    .await;
    assert_eq!(code, 400, "{body}");
    assert_eq!(state(), before, "nothing changed");
    assert_eq!(
        server.registry.generation(),
        generation,
        "nothing was published"
    );
    // The same policies with a valid group apply together.
    std::fs::write(
        &file,
        format!("[models.{MODEL}]\nversions = [1]\ndefault = 1\n\n[groups.h]\nprimaries = [{{ model = \"{MODEL}\" }}]\n"),
    )
    .unwrap();
    let (code, body) = http_request(
        server.http_addr,
        "POST",
        "/v1/routing/reload",
        Some(TOKEN),
        "",
    )
    .await;
    assert_eq!(code, 200, "{body}");
    assert_eq!(state(), (vec![1], 1, vec!["h".to_string()], 1));
    server.stop().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_newer_stream_under_a_silent_device_id_supersedes_the_older() {
    let _timing = TIMING.read().await;
    let mut cfg = config(&repository());
    let grace = Duration::from_millis(300);
    cfg.stream.supersede_grace = grace;
    let server = start(cfg).await;
    let mut c = client(&server).await;
    let mut old = open(&mut c, open_as(MODEL, "exo-7", 0, 25)).await.unwrap();
    old.tx.send(frames(0, walk(0, 175))).await.unwrap();
    old.next().await;
    // The older stream has gone silent (its connection died, say) for the grace.
    tokio::time::sleep(grace + Duration::from_millis(100)).await;
    let mut new = open(&mut c, open_as(MODEL, "exo-7", 0, 25)).await.unwrap();
    let last = old.next().await;
    assert_eq!(
        (reason(&last), last.assist),
        (pb::Reason::Draining, false),
        "{last:?}"
    );
    assert!(last.detail.contains("superseded"), "{}", last.detail);
    assert_eq!(old.rx.message().await.unwrap_err().code(), Code::Aborted);
    new.tx.send(frames(0, walk(0, 175))).await.unwrap();
    assert_eq!(new.next().await.seq, 174);
    // The older stream's end does not unregister the newer one: a third supersedes the second
    // once that one is silent.
    tokio::time::sleep(grace + Duration::from_millis(100)).await;
    let mut third = open(&mut c, open_as(MODEL, "exo-7", 0, 25)).await.unwrap();
    assert_eq!(reason(&new.next().await), pb::Reason::Draining);
    third.tx.send(frames(0, walk(0, 175))).await.unwrap();
    assert_eq!(third.next().await.seq, 174);
    eventually(Duration::from_secs(5), "one stream left", async || {
        metric(
            &http_get(server.http_addr, "/metrics").await.1,
            "exogate_active_streams",
        ) == 1.0
    })
    .await;
    server.stop().await.unwrap();
}
