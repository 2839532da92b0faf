//! A hostile network around a stream's own budget (RELIABILITY.md, "a hostile network"): device
//! ids that others try to take, streams that hold a slot and send nothing, results a client's
//! hop would let grow stale. Each case against the real server, real bundles, real ONNX Runtime,
//! with clients on connections of their own.

#![allow(clippy::unwrap_used)]

use std::time::{Duration, Instant};

use exogate_gate::infer::{Backend, InferError, IoSpec, Tensor};
use exogate_proto::v1 as pb;
use exogate_testkit::*;
use tokio::sync::mpsc;
use tokio_stream::wrappers::ReceiverStream;
use tonic::Code;

use crate::hardening::{TIMING, faulty, metric, open_as, reason, walk};

/// A client on a connection of its own (a second device, a squatter).
async fn other_connection(
    server: &exogate::RunningServer,
) -> pb::gate_client::GateClient<tonic::transport::Channel> {
    client(server).await
}

/// Streams `device` at real time (hop 25 frames every 25 / 175 s) until `stop` is set, then
/// keeps the stream open but silent; returns every decision and how the stream ended.
fn paced(
    mut s: GateStream,
    seconds: f64,
) -> tokio::task::JoinHandle<(Vec<pb::Decision>, Option<tonic::Status>, GateStream)> {
    tokio::spawn(async move {
        let period = Duration::from_secs_f64(25.0 / 175.0);
        s.tx.send(frames(0, walk(0, 175))).await.unwrap();
        let mut out = vec![s.next().await];
        let mut t = 175u64;
        let t0 = Instant::now();
        let mut tick = tokio::time::interval(period);
        while t0.elapsed().as_secs_f64() < seconds {
            tick.tick().await;
            s.tx.send(frames(t, walk(t, 25))).await.unwrap();
            t += 25;
            match s.rx.message().await {
                Ok(Some(d)) => out.push(d),
                Ok(None) => return (out, None, s),
                Err(e) => return (out, Some(e), s),
            }
        }
        (out, None, s)
    })
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_streaming_device_id_is_not_taken_over_and_a_silent_one_is() {
    let _timing = TIMING.read().await;
    let mut cfg = config(&repository());
    let grace = Duration::from_millis(600);
    cfg.stream.supersede_grace = grace;
    let server = start(cfg).await;
    let mut device = client(&server).await;
    let s = open(&mut device, open_as(MODEL, "exo-real", 0, 25))
        .await
        .unwrap();
    let real = paced(s, 5.0);
    // Another client under the device's id (ids are public: the dashboard, the bus), every
    // 300 ms from its own connection, as in the probe.
    let mut squatter = other_connection(&server).await;
    let mut refused = 0;
    tokio::time::sleep(Duration::from_millis(300)).await;
    for _ in 0..6 {
        match open(&mut squatter, open_as(MODEL, "exo-real", 0, 25)).await {
            Err(st) => {
                assert_eq!(st.code(), Code::AlreadyExists, "{st:?}");
                assert!(st.message().contains("silent"), "{}", st.message());
                refused += 1;
            }
            Ok(_) => panic!("a streaming device's id was taken over"),
        }
        tokio::time::sleep(Duration::from_millis(300)).await;
    }
    let (ds, ended, mut s) = real.await.unwrap();
    assert!(ended.is_none(), "the real device's stream ended: {ended:?}");
    assert!(ds.len() >= 25, "{} decisions", ds.len());
    assert!(
        ds.iter().all(|d| reason(d) != pb::Reason::Draining),
        "never superseded: {:?}",
        ds.iter().map(|d| &d.detail).collect::<Vec<_>>()
    );
    assert_eq!(refused, 6);
    let text = http_get(server.http_addr, "/metrics").await.1;
    assert!(
        metric(
            &text,
            "exogate_limit_refusals_total{limit=\"device_in_use\"}"
        ) >= 6.0,
        "{text}"
    );
    // The device's connection dies without a word (its stream stays open and silent): once it
    // has been silent for the grace, the device's new stream takes the id over.
    let t0 = Instant::now();
    let mut again = loop {
        match open(&mut squatter, open_as(MODEL, "exo-real", 0, 25)).await {
            Ok(s) => break s,
            Err(st) => assert_eq!(st.code(), Code::AlreadyExists),
        }
        assert!(
            t0.elapsed() < grace * 3,
            "not taken over within {:?}",
            t0.elapsed()
        );
        tokio::time::sleep(Duration::from_millis(50)).await;
    };
    eprintln!(
        "figure: a silent device id taken over {:?} after the last try (grace {grace:?})",
        t0.elapsed()
    );
    let last = s.next().await;
    assert_eq!((reason(&last), last.assist), (pb::Reason::Draining, false));
    assert!(last.detail.contains("superseded"), "{}", last.detail);
    assert_eq!(s.rx.message().await.unwrap_err().code(), Code::Aborted);
    again.tx.send(frames(0, walk(0, 175))).await.unwrap();
    assert_eq!(again.next().await.seq, 174);
    server.stop().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn with_device_tokens_the_devices_own_newer_stream_supersedes_at_once() {
    let _timing = TIMING.read().await;
    let dir = tempfile::tempdir().unwrap();
    let tokens = dir.path().join("device-tokens");
    std::fs::write(
        &tokens,
        format!(
            "exo-tok {}\nexo-other {}\n",
            sha256_hex("tok-one"),
            sha256_hex("tok-two")
        ),
    )
    .unwrap();
    let mut cfg = config(&repository());
    cfg.device_tokens = Some(tokens);
    cfg.stream.supersede_grace = Duration::from_secs(60);
    let server = start(cfg).await;
    let open_with = async |token: &str| {
        let mut c = client(&server).await;
        let (tx, rx) = mpsc::channel(16);
        tx.send(open_as(MODEL, "exo-tok", 0, 25)).await.unwrap();
        let mut req = tonic::Request::new(ReceiverStream::new(rx));
        req.metadata_mut()
            .insert("x-exogate-device-token", token.parse().unwrap());
        c.stream(req).await.map(|r| GateStream {
            tx,
            rx: r.into_inner(),
        })
    };
    let mut old = open_with("tok-one").await.unwrap();
    old.tx.send(frames(0, walk(0, 175))).await.unwrap();
    old.next().await;
    // Another device's token cannot even open the id; the device's own takes over at once,
    // though the older stream streamed a moment ago.
    assert_eq!(
        open_with("tok-two").await.unwrap_err().code(),
        Code::PermissionDenied
    );
    let mut new = open_with("tok-one").await.unwrap();
    let last = old.next().await;
    assert_eq!(reason(&last), pb::Reason::Draining, "{last:?}");
    assert_eq!(old.rx.message().await.unwrap_err().code(), Code::Aborted);
    new.tx.send(frames(0, walk(0, 175))).await.unwrap();
    assert_eq!(new.next().await.seq, 174);
    server.stop().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn streams_that_open_and_send_nothing_are_closed_and_free_their_slots() {
    let _timing = TIMING.read().await;
    let mut cfg = config(&repository());
    let idle = Duration::from_secs(1);
    cfg.stream.max_streams = 6;
    cfg.stream.idle_timeout = Some(idle);
    let server = start(cfg).await;
    let mut squatters = Vec::new();
    for k in 0..6 {
        let mut c = other_connection(&server).await;
        let s = open(&mut c, open_as(MODEL, &format!("squat-{k}"), 0, 25))
            .await
            .unwrap();
        squatters.push((c, s));
    }
    let mut device = client(&server).await;
    let t0 = Instant::now();
    let st = open(&mut device, open_as(MODEL, "exo-late", 0, 25))
        .await
        .unwrap_err();
    assert_eq!(st.code(), Code::ResourceExhausted, "{st:?}");
    // Each squatter gets a disengaging last word and DEADLINE_EXCEEDED, within 1.25 timeouts
    // (and a margin for this loaded machine).
    for (_, s) in &mut squatters {
        let last = tokio::time::timeout(Duration::from_secs(10), s.rx.message())
            .await
            .expect("a last word in time")
            .unwrap()
            .expect("a last word before the end");
        assert!(!last.assist && last.torque_scale == 0.0, "{last:?}");
        assert_eq!(reason(&last), pb::Reason::SensorFault);
        assert!(
            last.detail.starts_with("idle: 0 samples"),
            "{}",
            last.detail
        );
        let end = s.rx.message().await.unwrap_err();
        assert_eq!(end.code(), Code::DeadlineExceeded, "{end:?}");
    }
    let waited = t0.elapsed();
    eprintln!("figure: 6 silent squatters ended after {waited:?} (idle timeout {idle:?})");
    assert!(waited < idle * 3, "squatters held their slots {waited:?}");
    // Their slots are free once their ends are done (just after their last status).
    let mut s = loop {
        match open(&mut device, open_as(MODEL, "exo-late", 0, 25)).await {
            Ok(s) => break s,
            Err(st) => assert_eq!(st.code(), Code::ResourceExhausted, "{st:?}"),
        }
        assert!(t0.elapsed() < idle * 4, "no slot freed");
        tokio::time::sleep(Duration::from_millis(20)).await;
    };
    s.tx.send(frames(0, walk(0, 175))).await.unwrap();
    assert_eq!(s.next().await.seq, 174);
    let text = http_get(server.http_addr, "/metrics").await.1;
    assert!(
        metric(&text, "exogate_limit_refusals_total{limit=\"idle\"}") >= 6.0,
        "{text}"
    );
    server.stop().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_squatter_trickling_samples_locks_the_device_out_no_longer_than_the_idle_timeout() {
    let _timing = TIMING.read().await;
    let mut cfg = config(&repository());
    let idle = Duration::from_secs(1);
    cfg.stream.idle_timeout = Some(idle);
    cfg.stream.supersede_grace = Duration::from_millis(500);
    let server = start(cfg).await;
    // The squatter opens first under the device's id and keeps the grace from running out: a
    // sample every 100 ms (10 Hz, under a tenth of 175 Hz).
    let mut c = other_connection(&server).await;
    let squat = open(&mut c, open_as(MODEL, "exo-victim", 0, 25))
        .await
        .unwrap();
    let trickle = tokio::spawn(async move {
        for t in 0..100u64 {
            if squat.tx.send(frames(t, walk(t, 1))).await.is_err() {
                break;
            }
            tokio::time::sleep(Duration::from_millis(100)).await;
        }
        squat
    });
    let mut device = client(&server).await;
    let t0 = Instant::now();
    let mut s = loop {
        match open(&mut device, open_as(MODEL, "exo-victim", 0, 25)).await {
            Ok(s) => break s,
            Err(st) => assert_eq!(st.code(), Code::AlreadyExists, "{st:?}"),
        }
        tokio::time::sleep(Duration::from_millis(100)).await;
    };
    let locked_out = t0.elapsed();
    eprintln!(
        "figure: a trickling squatter locked the device out {locked_out:?} (idle timeout {idle:?})"
    );
    assert!(
        locked_out >= Duration::from_millis(500) && locked_out < idle * 5 / 2,
        "locked out {locked_out:?}"
    );
    s.tx.send(frames(0, walk(0, 175))).await.unwrap();
    assert_eq!(s.next().await.seq, 174);
    trickle.abort();
    server.stop().await.unwrap();
}

/// Wraps the real backend: every call takes 150 ms first.
struct Sluggish(Box<dyn Backend>);

impl Backend for Sluggish {
    fn run(&mut self, input: &[f32], batch: usize) -> Result<Vec<Tensor>, InferError> {
        std::thread::sleep(Duration::from_millis(150));
        self.0.run(input, batch)
    }
    fn io(&self) -> &IoSpec {
        self.0.io()
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_hop_of_a_whole_window_does_not_let_stale_results_assist() {
    let _timing = TIMING.read().await;
    for (deadline, stale_ok) in [(None, false), (Some(Duration::from_secs(2)), true)] {
        let mut cfg = config(&repository());
        cfg.stream.deadline = deadline;
        cfg.stream.incremental = false;
        cfg.load.backends = faulty(|b| Box::new(Sluggish(b)));
        let server = start(cfg).await;
        let mut c = client(&server).await;
        // Hop = the window: the client's hop alone would give each result a second.
        let mut s = open(&mut c, open_as(MODEL, "exo-hop", 0, 175))
            .await
            .unwrap();
        s.tx.send(frames(0, walk(0, 175 * 4))).await.unwrap();
        let mut ds = Vec::new();
        for _ in 0..4 {
            ds.push(s.next().await);
        }
        if stale_ok {
            // The operator's --deadline-ms stays the operator's choice.
            assert!(ds.iter().all(|d| d.score.is_some()), "{ds:?}");
        } else {
            // 8 sample periods at most: 45.7 ms, not the hop's 1 s.
            assert!(
                ds[0].detail.contains("45714 us deadline"),
                "{}",
                ds[0].detail
            );
            for d in &ds {
                assert_eq!(
                    (reason(d), d.assist),
                    (pb::Reason::Deadline, false),
                    "{d:?}"
                );
            }
        }
        server.stop().await.unwrap();
    }
}
