//! The client against the real server in-process on 127.0.0.1 (bundled models, ONNX Runtime):
//! decisions arrive; stopping the server disengages the client, which recovers when a server is
//! back on the same port; an unknown model is a permanent, unretried error.

#![allow(clippy::unwrap_used)]

mod common;

use std::time::Duration;

use common::*;
use exogate_client::{ClientError, Connection, GateClient, PushError, Reason};
use tonic::Code;

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn decisions_arrive_for_the_pushed_windows() {
    let server = start_server(any_port()).await;
    let client = GateClient::spawn(client_config(server.grpc_addr, 35)).unwrap();
    tokio::time::timeout(LONG, client.ready())
        .await
        .expect("stream opens in time")
        .expect("stream opens");
    let mut rx = client.decisions();
    let pusher = Pusher::start(client.clone(), RATE, LONG);
    let mut seqs = Vec::new();
    while seqs.len() < 4 {
        let d = next_matching(&mut rx, LONG, "server decision", |d| !d.reason.is_local()).await;
        assert_eq!(d.model, MODEL);
        assert!(d.version >= 1);
        assert_eq!(d.stream, 1);
        assert!(d.torque_scale >= 0.0 && d.torque_scale <= 1.0);
        assert!(d.assist || d.torque_scale == 0.0);
        seqs.push(d.seq);
        // Fresh: the control loop sees this decision (its next window is not due yet).
        let now = client.current();
        assert!(!now.reason.is_local() || now.seq > d.seq, "{now:?}");
    }
    let pushed = pusher.stop();
    // The first window ends at the first sample that completes a window; then one every hop.
    assert!(seqs[0] >= 34, "{seqs:?}");
    for w in seqs.windows(2) {
        assert_eq!(w[1] - w[0], 35, "{seqs:?}");
    }
    let stats = client.stats();
    assert_eq!(stats.streams_opened, 1, "{stats:?}");
    assert_eq!(stats.connect_attempts, 1, "{stats:?}");
    assert_eq!(stats.dropped_samples, 0, "{stats:?}");
    assert!(
        stats.decisions >= 4 && stats.pushed_samples <= pushed,
        "{stats:?}"
    );
    client.close();
    eventually(Duration::from_secs(5), "closed", || {
        client.current().reason == Reason::Closed
    })
    .await;
    server.stop().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn stopping_the_server_disengages_and_the_client_recovers_when_it_is_back() {
    let server = start_server(any_port()).await;
    let addr = server.grpc_addr;
    let mut cfg = client_config(addr, 35);
    cfg.deadline = Some(Duration::from_millis(500));
    let client = GateClient::spawn(cfg).unwrap();
    let mut rx = client.decisions();
    let _pusher = Pusher::start(client.clone(), RATE, Duration::from_secs(300));
    let before = next_matching(&mut rx, LONG, "a server decision on stream 1", |d| {
        !d.reason.is_local()
    })
    .await;
    assert_eq!(before.stream, 1);

    // Stop mid-stream: the client disengages by itself (the server's last word is a draining
    // decision, then the stream and the port close).
    server.stop().await.unwrap();
    let lost = next_matching(&mut rx, LONG, "disconnected", |d| {
        d.reason == Reason::Disconnected
    })
    .await;
    assert!(!lost.assist && lost.torque_scale == 0.0);
    let now = client.current();
    assert!(!now.assist, "{now:?}");
    assert!(
        matches!(
            now.reason,
            Reason::Disconnected | Reason::Draining | Reason::Watchdog
        ),
        "{now:?}"
    );
    // Reconnection attempts fail while nothing listens; the gate stays disengaged.
    eventually(LONG, "a failed reconnection attempt", || {
        client.stats().connect_attempts >= 2
    })
    .await;
    assert_eq!(client.current().reason, Reason::Disconnected);
    assert!(matches!(client.connection(), Connection::Connecting { .. }));

    // A server on the same port again: the client reopens the stream and decisions flow.
    let server = start_server(addr).await;
    let after = next_matching(&mut rx, LONG, "a server decision on stream 2", |d| {
        !d.reason.is_local()
    })
    .await;
    assert_eq!(after.stream, 2);
    assert!(after.seq > before.seq, "sequence numbers continue");
    assert_eq!(client.connection(), Connection::Open { stream: 2 });
    let stats = client.stats();
    assert_eq!(stats.streams_opened, 2, "{stats:?}");
    assert!(
        stats.discarded_samples > 0,
        "samples pushed while down are discarded: {stats:?}"
    );
    client.close();
    server.stop().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_unknown_model_or_wrong_layout_is_refused_clearly_and_not_retried() {
    let server = start_server(any_port()).await;
    let mut cfg = client_config(server.grpc_addr, 35);
    cfg.model = "no-such-model".into();
    let client = GateClient::spawn(cfg).unwrap();
    let err = tokio::time::timeout(LONG, client.ready())
        .await
        .expect("answer in time")
        .expect_err("refused");
    let ClientError::Refused { code, message, .. } = &err else {
        panic!("{err:?}");
    };
    assert_eq!(*code, Code::NotFound);
    assert!(message.contains("no-such-model"), "{message}");
    assert!(err.to_string().contains("no-such-model"), "{err}");
    tokio::time::sleep(Duration::from_millis(500)).await;
    assert_eq!(client.stats().connect_attempts, 1, "not retried");
    assert_eq!(client.connection(), Connection::Failed(err.clone()));
    let now = client.current();
    assert!(!now.assist);
    assert_eq!(now.reason, Reason::Refused);
    assert_eq!(
        client.push_samples(0, &synthetic_sample(0)),
        Err(PushError::Closed)
    );

    // A channel layout the model does not take: FAILED_PRECONDITION, also permanent.
    let mut cfg = client_config(server.grpc_addr, 35);
    cfg.channels.swap(0, 1);
    let client = GateClient::spawn(cfg).unwrap();
    let err = tokio::time::timeout(LONG, client.ready())
        .await
        .unwrap()
        .unwrap_err();
    assert!(
        matches!(&err, ClientError::Refused { code: Code::FailedPrecondition, message, .. } if message.contains("l_accel_y")),
        "{err:?}"
    );
    assert_eq!(client.stats().connect_attempts, 1);
    server.stop().await.unwrap();
}
