//! Client behaviour that needs no model: the watchdog against a scripted server that stops
//! answering, and the push path when the queue is full.

#![allow(clippy::unwrap_used)]

mod common;

use std::pin::Pin;
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::{Duration, Instant};

use common::*;
use exogate_client::{Backoff, ClientConfig, GateClient, PushError, Reason};
use exogate_proto::v1 as pb;
use tokio::sync::mpsc;
use tokio_stream::wrappers::{ReceiverStream, TcpListenerStream};
use tonic::{Request, Response, Status, Streaming};

/// A scripted gate: answers every `hop`-th sample with an assisting decision; the first stream
/// goes silent (open, reading, answering nothing) from sample `silent_from` on.
#[derive(Clone)]
struct Scripted {
    streams: Arc<AtomicU64>,
    silent_from: u64,
}

type Out = Pin<Box<dyn futures::Stream<Item = Result<pb::Decision, Status>> + Send>>;

#[tonic::async_trait]
impl pb::gate_server::Gate for Scripted {
    type StreamStream = Out;

    async fn stream(
        &self,
        request: Request<Streaming<pb::StreamRequest>>,
    ) -> Result<Response<Out>, Status> {
        let mut inbound = request.into_inner();
        let Some(pb::StreamRequest {
            msg: Some(pb::stream_request::Msg::Open(open)),
        }) = inbound.message().await?
        else {
            return Err(Status::invalid_argument("open first"));
        };
        let stream = self.streams.fetch_add(1, Ordering::SeqCst) + 1;
        let limit = if stream == 1 {
            self.silent_from
        } else {
            u64::MAX
        };
        let hop = u64::from(open.hop.max(1));
        let c = open.channels.len();
        let (tx, rx) = mpsc::channel(64);
        tokio::spawn(async move {
            while let Ok(Some(req)) = inbound.message().await {
                let Some(pb::stream_request::Msg::Frames(f)) = req.msg else {
                    continue;
                };
                for s in f.seq..f.seq + (f.samples.len() / c) as u64 {
                    if (s + 1) % hop == 0 && s < limit {
                        let d = pb::Decision {
                            seq: s,
                            device_id: open.device_id.clone(),
                            model: open.model.clone(),
                            version: 1,
                            assist: true,
                            torque_scale: 1.0,
                            reason: pb::Reason::InDistribution as i32,
                            ..Default::default()
                        };
                        if tx.send(Ok(d)).await.is_err() {
                            return;
                        }
                    }
                }
            }
        });
        Ok(Response::new(Box::pin(ReceiverStream::new(rx))))
    }

    async fn score(
        &self,
        _: Request<pb::ScoreRequest>,
    ) -> Result<Response<pb::ScoreResponse>, Status> {
        Err(Status::unimplemented("scripted"))
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_watchdog_disengages_a_silent_stream_within_its_deadline_and_the_client_reconnects() {
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let addr = listener.local_addr().unwrap();
    let streams = Arc::new(AtomicU64::new(0));
    let gate = Scripted {
        streams: streams.clone(),
        silent_from: 100,
    };
    tokio::spawn(
        tonic::transport::Server::builder()
            .add_service(pb::gate_server::GateServer::new(gate))
            .serve_with_incoming(TcpListenerStream::new(listener)),
    );
    let hop = 5; // a decision every 28.6 ms
    let deadline = Duration::from_millis(100);
    let mut cfg = client_config(addr, hop);
    cfg.deadline = Some(deadline);
    cfg.silence_timeout = Duration::from_secs(3);
    let client = GateClient::spawn(cfg).unwrap();
    let mut rx = client.decisions();
    // Open before the first sample, so that the scripted server sees samples 0..100.
    tokio::time::timeout(LONG, client.ready())
        .await
        .unwrap()
        .unwrap();
    let _pusher = Pusher::start(client.clone(), RATE, Duration::from_secs(120));

    let last = next_matching(&mut rx, LONG, "the last decision before the silence", |d| {
        !d.reason.is_local() && d.seq == 20 * 5 - 1
    })
    .await;
    assert!(last.assist);
    // The next window (seq 104) completes ~29 ms later; its decision never comes: disengaged
    // `deadline` after that, by `current()` itself.
    let start = Instant::now();
    let mut first_off = None;
    while start.elapsed() < Duration::from_secs(5) {
        let st = client.current();
        if !st.assist {
            first_off = Some((st, last.received_at.elapsed()));
            break;
        }
        tokio::time::sleep(Duration::from_micros(500)).await;
    }
    let (st, after) = first_off.expect("the watchdog disengages");

    assert_eq!(st.reason, Reason::Watchdog, "{st:?}");
    assert_eq!(st.seq, 104, "{st:?}");
    assert_eq!(st.torque_scale, 0.0);
    // Due ~29 ms (next window) + 100 ms (deadline) after the last decision; slack for a loaded
    // machine, but well below the 3 s silence timeout.
    assert!(after < Duration::from_millis(1500), "{after:?}");
    eprintln!("watchdog: disengaged {after:?} after the last decision (due ~129 ms)");
    let trip = next_matching(&mut rx, LONG, "watchdog event", |d| {
        d.reason == Reason::Watchdog
    })
    .await;
    assert!(!trip.assist && trip.detail.contains("104"), "{trip:?}");

    // Silence for 3 s while sending: the client drops the stream and opens a new one.
    let back = next_matching(&mut rx, LONG, "an assisting decision on stream 2", |d| {
        !d.reason.is_local() && d.stream == 2
    })
    .await;
    assert!(back.assist);
    assert!(client.current().assist || client.current().reason == Reason::Watchdog);
    assert_eq!(streams.load(Ordering::SeqCst), 2);
    let stats = client.stats();
    assert!(stats.watchdog_trips >= 1, "{stats:?}");
    assert_eq!(stats.streams_opened, 2, "{stats:?}");
}

#[test]
fn push_never_blocks_when_the_queue_is_full() {
    // A runtime that is never driven: the worker never runs, nothing drains the queue.
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .unwrap();
    let mut cfg = ClientConfig::new("http://127.0.0.1:9", "exo-q", MODEL, channels(), RATE);
    cfg.queue_capacity = 8;
    cfg.backoff = Backoff::deterministic(Duration::from_millis(10), Duration::from_millis(10));
    let client = GateClient::spawn_on(rt.handle(), cfg).unwrap();
    let sample = synthetic_sample(0);
    let mut slowest = Duration::ZERO;
    let mut results = Vec::new();
    let start = Instant::now();
    for seq in 0..10_000u64 {
        let t = Instant::now();
        results.push(client.push_samples(seq, &sample));
        let st = client.current();
        slowest = slowest.max(t.elapsed());
        assert!(!st.assist);
    }
    let total = start.elapsed();
    assert!(results[..8].iter().all(Result::is_ok));
    assert!(results[8..].iter().all(|r| *r == Err(PushError::QueueFull)));
    let stats = client.stats();
    assert_eq!(stats.pushed_samples, 8);
    assert_eq!(stats.dropped_samples, 10_000 - 8);
    // Microseconds each in practice; the bounds only catch a push that waits.
    assert!(
        slowest < Duration::from_millis(500),
        "slowest push+current {slowest:?}"
    );
    assert!(total < Duration::from_secs(10), "10k pushes took {total:?}");
    assert_eq!(
        client.push_samples(0, &sample[..5]),
        Err(PushError::BadLength {
            values: 5,
            channels: 16
        })
    );
    eprintln!("10k push+current: total {total:?}, slowest {slowest:?}");
}
