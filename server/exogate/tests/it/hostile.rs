//! A hostile network around a stream's own budget (RELIABILITY.md, "a hostile network"): device
//! ids that others try to take, streams that hold a slot and send nothing, results a client's
//! hop would let grow stale. Each case against the real server, real bundles, real ONNX Runtime,
//! with clients on connections of their own.

#![allow(clippy::unwrap_used)]

use std::error::Error as _;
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
    // sample every 66 ms (15 Hz, just under a tenth of 175 Hz).
    let mut c = other_connection(&server).await;
    let squat = open(&mut c, open_as(MODEL, "exo-victim", 0, 25))
        .await
        .unwrap();
    let trickle = tokio::spawn(async move {
        for t in 0..100u64 {
            if squat.tx.send(frames(t, walk(t, 1))).await.is_err() {
                break;
            }
            tokio::time::sleep(Duration::from_millis(66)).await;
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
        locked_out >= Duration::from_millis(500)
            && locked_out < idle * 5 / 4 + Duration::from_millis(500),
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

/// A client of the gate from the loopback address `from` (127.0.0.x: another peer).
async fn client_from(
    server: &exogate::RunningServer,
    from: [u8; 4],
) -> Result<pb::gate_client::GateClient<tonic::transport::Channel>, tonic::transport::Error> {
    let channel = tonic::transport::Endpoint::from_shared(format!("http://{}", server.grpc_addr))?
        .local_address(Some(std::net::IpAddr::from(from)))
        .connect()
        .await?;
    Ok(pb::gate_client::GateClient::new(channel))
}

/// A call on a connection the server closed at once: a transport error, not an answer.
fn assert_closed(st: &tonic::Status) {
    // No status from the server: the client's own word for a dead connection.
    let transport = st
        .source()
        .is_some_and(|e| e.downcast_ref::<tonic::transport::Error>().is_some());
    assert!(
        matches!(
            st.code(),
            Code::Unavailable | Code::Unknown | Code::Cancelled
        ) && transport,
        "{st:?}"
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn connections_and_streams_are_bounded_per_peer_address_and_in_all() {
    let _timing = TIMING.read().await;
    let mut cfg = config(&repository());
    cfg.limits.max_connections_per_peer = 2;
    cfg.limits.max_connections = 3;
    cfg.limits.max_streams_per_peer = 2;
    let server = start(cfg).await;
    // Two connections from 127.0.0.2; a third from there is closed at once.
    let mut a1 = client_from(&server, [127, 0, 0, 2]).await.unwrap();
    let _a2 = client_from(&server, [127, 0, 0, 2]).await.unwrap();
    let mut a3 = client_from(&server, [127, 0, 0, 2]).await.unwrap();
    let st = open(&mut a3, open_as(MODEL, "exo-a3", 0, 25))
        .await
        .unwrap_err();
    assert_closed(&st);
    // Another peer gets in, until the total is reached.
    let mut b1 = client_from(&server, [127, 0, 0, 3]).await.unwrap();
    let mut s = open(&mut b1, open_as(MODEL, "exo-b1", 0, 25))
        .await
        .unwrap();
    s.tx.send(frames(0, walk(0, 175))).await.unwrap();
    assert_eq!(s.next().await.seq, 174);
    let mut c1 = client_from(&server, [127, 0, 0, 4]).await.unwrap();
    let st = open(&mut c1, open_as(MODEL, "exo-c1", 0, 25))
        .await
        .unwrap_err();
    assert_closed(&st);
    // Streams per peer: two from 127.0.0.2 (over one connection), a third refused.
    let _s1 = open(&mut a1, open_as(MODEL, "exo-a-1", 0, 25))
        .await
        .unwrap();
    let _s2 = open(&mut a1, open_as(MODEL, "exo-a-2", 0, 25))
        .await
        .unwrap();
    let st = open(&mut a1, open_as(MODEL, "exo-a-3", 0, 25))
        .await
        .unwrap_err();
    assert_eq!(st.code(), Code::ResourceExhausted, "{st:?}");
    assert!(st.message().contains("this address"), "{}", st.message());
    let text = http_get(server.http_addr, "/metrics").await.1;
    for (limit, at_least) in [
        ("peer_connections", 1.0),
        ("connections", 1.0),
        ("peer_streams", 1.0),
    ] {
        let v = metric(
            &text,
            &format!("exogate_limit_refusals_total{{limit=\"{limit}\"}}"),
        );
        assert!(v >= at_least, "{limit}: {v}\n{text}");
    }
    server.stop().await.unwrap();
}

/// A raw HTTP/2 connection to the server's gRPC port.
async fn h2_connect(addr: std::net::SocketAddr) -> h2::client::SendRequest<bytes::Bytes> {
    let tcp = tokio::net::TcpStream::connect(addr).await.unwrap();
    let (h2, conn) = h2::client::handshake(tcp).await.unwrap();
    tokio::spawn(conn);
    h2
}

/// The headers of a `Gate/Stream` call.
fn stream_call(addr: std::net::SocketAddr) -> http::Request<()> {
    http::Request::post(format!("http://{addr}/exogate.v1.Gate/Stream"))
        .header("content-type", "application/grpc")
        .header("te", "trailers")
        .body(())
        .unwrap()
}

/// This process's resident memory, in MB.
fn rss_mb() -> f64 {
    let status = std::fs::read_to_string("/proc/self/status").unwrap();
    let kb: f64 = status
        .lines()
        .find_map(|l| l.strip_prefix("VmRSS:"))
        .and_then(|v| v.trim().trim_end_matches("kB").trim().parse().ok())
        .unwrap();
    kb / 1024.0
}

/// One gRPC message: its 5-byte prefix and its bytes.
fn grpc_message(m: &impl prost::Message) -> bytes::Bytes {
    let body = m.encode_to_vec();
    let mut out = vec![0u8];
    out.extend_from_slice(&(body.len() as u32).to_be_bytes());
    out.extend_from_slice(&body);
    out.into()
}

/// Sends `n` bytes on `send` as flow control lets it, until they are all sent or the stream is
/// closed.
async fn send_as_allowed(send: &mut h2::SendStream<bytes::Bytes>, mut n: usize) {
    while n > 0 {
        send.reserve_capacity(n.min(64 << 10));
        match futures::future::poll_fn(|cx| send.poll_capacity(cx)).await {
            Some(Ok(k)) if k > 0 => {
                let k = k.min(n);
                if send
                    .send_data(bytes::Bytes::from(vec![0u8; k]), false)
                    .is_err()
                {
                    return;
                }
                n -= k;
            }
            Some(Ok(_)) => {}
            _ => return,
        }
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn partial_giant_stream_messages_are_refused_at_their_prefix() {
    // Alone in this binary: the process's RSS (server and clients) is the measure.
    let _timing = TIMING.write().await;
    let server = start(config(&repository())).await;
    let rss_before = rss_mb();
    let addr = server.grpc_addr;
    let mut streams = Vec::new();
    for c in 0..4 {
        let mut h2 = h2_connect(addr).await;
        for k in 0..64 {
            h2 = h2.ready().await.unwrap();
            let req = stream_call(addr);
            let (resp, mut send) = h2.send_request(req, false).unwrap();
            let open = open_as(MODEL, &format!("giant-{c}-{k}"), 0, 25);
            send.send_data(grpc_message(&open), false).unwrap();
            // A message that declares 4 MiB, and all of it but its last byte.
            let mut prefix = vec![0u8];
            prefix.extend_from_slice(&(4u32 << 20).to_be_bytes());
            send.send_data(prefix.into(), false).unwrap();
            let sender = tokio::spawn(async move {
                send_as_allowed(&mut send, (4 << 20) - 1).await;
                send
            });
            streams.push((resp, sender));
        }
    }
    for (resp, _sender) in streams {
        let resp = tokio::time::timeout(Duration::from_secs(30), resp)
            .await
            .expect("an answer while the message is still coming")
            .unwrap();
        let mut body = resp.into_body();
        let mut data = Vec::new();
        while let Some(chunk) = body.data().await {
            let chunk = chunk.unwrap();
            let _ = body.flow_control().release_capacity(chunk.len());
            data.extend_from_slice(&chunk);
        }
        let trailers = body.trailers().await.unwrap().expect("trailers");
        assert_eq!(trailers["grpc-status"], "11", "OUT_OF_RANGE: {trailers:?}");
        // The stream's last word, before the status: disengaging.
        let d = <pb::Decision as prost::Message>::decode(&data[5..]).unwrap();
        assert!(!d.assist, "{d:?}");
        assert!(d.detail.contains("at most"), "{}", d.detail);
    }
    let grown = rss_mb() - rss_before;
    eprintln!("figure: 256 partial 4 MiB messages: RSS {rss_before:.0} MB, grown {grown:.1} MB");
    assert!(grown < 100.0, "RSS grew {grown:.0} MB");
    let text = http_get(server.http_addr, "/metrics").await.1;
    assert!(
        metric(&text, "exogate_stream_errors_total{code=\"OutOfRange\"}") >= 256.0,
        "{text}"
    );
    server.stop().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_rapid_reset_flood_closes_its_connection() {
    let _timing = TIMING.read().await;
    let server = start(config(&repository())).await;
    let addr = server.grpc_addr;
    let tcp = tokio::net::TcpStream::connect(addr).await.unwrap();
    let (mut h2, conn) = h2::client::handshake(tcp).await.unwrap();
    let conn = tokio::spawn(conn);
    // Open a stream and reset it at once, again and again (CVE-2023-44487).
    let mut sent = 0;
    for _ in 0..10_000 {
        let Ok(ready) = h2.ready().await else { break };
        h2 = ready;
        let req = stream_call(addr);
        let Ok((_resp, mut send)) = h2.send_request(req, false) else {
            break;
        };
        send.send_reset(h2::Reason::CANCEL);
        sent += 1;
    }
    let end = tokio::time::timeout(Duration::from_secs(10), conn)
        .await
        .expect("the server closes the connection")
        .unwrap();
    assert!(sent < 10_000, "all {sent} resets taken");
    let e = end.expect_err("GOAWAY");
    assert!(e.is_go_away() || e.is_io(), "{e:?}");
    // The server serves on.
    let mut c = client(&server).await;
    let mut s = open(&mut c, open_as(MODEL, "exo-after", 0, 25))
        .await
        .unwrap();
    s.tx.send(frames(0, walk(0, 175))).await.unwrap();
    assert_eq!(s.next().await.seq, 174);
    server.stop().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_client_that_sends_its_http_headers_slowly_is_closed() {
    use tokio::io::{AsyncReadExt, AsyncWriteExt};
    let _timing = TIMING.read().await;
    let mut cfg = config(&repository());
    cfg.limits.http_header_timeout = Duration::from_secs(1);
    cfg.limits.tls_handshake_timeout = Duration::from_secs(1);
    let server = start(cfg).await;
    // Headers begun and never finished (slowloris): the connection is closed.
    let mut tcp = tokio::net::TcpStream::connect(server.http_addr)
        .await
        .unwrap();
    tcp.write_all(b"GET /live HTTP/1.1\r\nHost: x\r\n")
        .await
        .unwrap();
    let t0 = Instant::now();
    let mut buf = Vec::new();
    let read = tokio::time::timeout(Duration::from_secs(8), tcp.read_to_end(&mut buf)).await;
    assert!(read.is_ok(), "still open after 8 s");
    let took = t0.elapsed();
    assert!(took >= Duration::from_millis(900), "closed after {took:?}");
    // A connection that sends nothing at all, on either port, is closed too.
    for addr in [server.http_addr, server.grpc_addr] {
        let mut tcp = tokio::net::TcpStream::connect(addr).await.unwrap();
        let t0 = Instant::now();
        let read = tokio::time::timeout(Duration::from_secs(8), tcp.read_to_end(&mut buf)).await;
        assert!(read.is_ok(), "{addr}: still open after 8 s");
        assert!(
            t0.elapsed() >= Duration::from_millis(900),
            "{addr}: {:?}",
            t0.elapsed()
        );
    }
    // A whole request is answered.
    let (code, body) = http_get(server.http_addr, "/live").await;
    assert_eq!(code, 200, "{body}");
    server.stop().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_flood_of_whole_windows_is_charged_their_cost_and_paced_devices_keep_their_deadlines() {
    use crate::hardening::{late_ones, load_runtime, paced_beside};
    use std::sync::Arc;
    use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
    let _timing = TIMING.write().await;
    let mut cfg = config(&repository());
    cfg.stream.deadline = None; // the real deadline
    cfg.stream.intake.burst_s = Some(0.5); // the default budget
    let server = start(cfg).await;
    let addr = server.grpc_addr;
    let clients = load_runtime(false);
    let flood_rt = load_runtime(true);
    let stop = Arc::new(AtomicBool::new(false));
    let (taken, refused) = (Arc::new(AtomicUsize::new(0)), Arc::new(AtomicUsize::new(0)));
    let run_for = Duration::from_secs(8);
    // 12 streams at hop 1 sending a whole window per sample, at 175 Hz: each window is a
    // whole window's inference (the model runs incrementally for frames).
    let mut floods = Vec::new();
    for k in 0..12 {
        let (stop, taken, refused) = (stop.clone(), taken.clone(), refused.clone());
        floods.push(flood_rt.spawn(async move {
            let mut c = pb::gate_client::GateClient::connect(format!("http://{addr}"))
                .await
                .unwrap();
            let mut s = open(&mut c, open_as(MODEL, &format!("windows-{k}"), 0, 1))
                .await
                .unwrap();
            let drain = tokio::spawn(async move {
                while let Ok(Some(d)) = s.rx.message().await {
                    if reason(&d) == pb::Reason::Overload {
                        refused.fetch_add(1, Ordering::Relaxed);
                    } else {
                        taken.fetch_add(1, Ordering::Relaxed);
                    }
                }
            });
            let mut tick = tokio::time::interval(Duration::from_secs_f64(1.0 / 175.0));
            let mut seq = 174u64;
            let t0 = Instant::now();
            while !stop.load(Ordering::Relaxed) && t0.elapsed() < Duration::from_secs(20) {
                tick.tick().await;
                let from = (seq - 174) % (30 * 175);
                if s.tx.send(window(seq, walk(from, 175))).await.is_err() {
                    break;
                }
                seq += 1;
            }
            drop(s.tx);
            let _ = drain.await;
        }));
    }
    let first_after = Duration::from_millis(300);
    let all = paced_beside(addr, &clients, 2, first_after, run_for, &stop, floods).await;
    let late = late_ones(&all).len();
    let (taken, refused) = (
        taken.load(Ordering::Relaxed),
        refused.load(Ordering::Relaxed),
    );
    eprintln!(
        "figure: window flood: paced decisions {}, deadline {late}; flooders' windows taken {taken}, refused {refused}",
        all.len()
    );
    assert!(all.len() > 300, "{} paced decisions", all.len());
    assert!(
        (late as f64) < 0.01 * all.len() as f64,
        "{late} of {} paced decisions late",
        all.len()
    );
    // The flooders were refused what their budget could not pay: a window's worth of samples
    // per window of real time, about one window a second each.
    assert!(refused > 10 * taken, "taken {taken}, refused {refused}");
    clients.shutdown_background();
    flood_rt.shutdown_background();
    server.stop().await.unwrap();
}

/// Reads one gRPC message from `body` into `buf` (what is left over stays in `buf`); `None` at
/// the end of the data.
async fn next_message(body: &mut h2::RecvStream, buf: &mut Vec<u8>) -> Option<Vec<u8>> {
    loop {
        if buf.len() >= 5 {
            let n = u32::from_be_bytes([buf[1], buf[2], buf[3], buf[4]]) as usize;
            if buf.len() >= 5 + n {
                let m = buf[5..5 + n].to_vec();
                buf.drain(..5 + n);
                return Some(m);
            }
        }
        let chunk = body.data().await?.unwrap();
        let _ = body.flow_control().release_capacity(chunk.len());
        buf.extend_from_slice(&chunk);
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_undecodable_message_inside_an_assisting_stream_is_answered_and_the_stream_goes_on() {
    let _timing = TIMING.read().await;
    let server = start(config(&repository())).await;
    let addr = server.grpc_addr;
    let mut h2 = h2_connect(addr).await.ready().await.unwrap();
    let req = stream_call(addr);
    let (resp, mut send) = h2.send_request(req, false).unwrap();
    send.send_data(grpc_message(&open_as(MODEL, "exo-bad-bytes", 0, 25)), false)
        .unwrap();
    let mut body = resp.await.unwrap().into_body();
    let mut buf = Vec::new();
    let decision = |m: Vec<u8>| <pb::Decision as prost::Message>::decode(&m[..]).unwrap();
    // Walking until the gate assists.
    send.send_data(grpc_message(&frames(0, walk(0, 175))), false)
        .unwrap();
    let mut d = decision(next_message(&mut body, &mut buf).await.unwrap());
    let mut t = 175u64;
    while !d.assist && t < 30 * 175 {
        send.send_data(grpc_message(&frames(t, walk(t, 25))), false)
            .unwrap();
        t += 25;
        d = decision(next_message(&mut body, &mut buf).await.unwrap());
    }
    assert!(d.assist, "the gate assists on walking: {d:?}");
    // A framed message whose bytes are no StreamRequest (a length-delimited field that
    // promises 64 bytes and holds 1).
    let mut garbage = vec![0u8, 0, 0, 0, 3];
    garbage.extend_from_slice(&[0x12, 0x40, 0x01]);
    send.send_data(garbage.into(), false).unwrap();
    let d = decision(next_message(&mut body, &mut buf).await.unwrap());
    assert_eq!(
        (reason(&d), d.assist, d.torque_scale),
        (pb::Reason::InvalidInput, false, 0.0),
        "{d:?}"
    );
    assert!(d.detail.contains("undecodable"), "{}", d.detail);
    // The stream goes on: the next frames are decided.
    send.send_data(grpc_message(&frames(t, walk(t, 25))), false)
        .unwrap();
    let d = decision(next_message(&mut body, &mut buf).await.unwrap());
    assert_eq!(d.seq, t + 24, "{d:?}");
    assert!(d.score.is_some(), "scored again: {d:?}");
    let text = http_get(server.http_addr, "/metrics").await.1;
    assert_eq!(
        metric(&text, "exogate_limit_refusals_total{limit=\"undecodable\"}"),
        1.0
    );
    server.stop().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_long_model_name_is_refused_without_being_echoed() {
    let _timing = TIMING.read().await;
    let server = start(config(&repository())).await;
    let mut c = client(&server).await;
    for field in ["model", "profile", "channel"] {
        let mut m = open_as(MODEL, "exo-long", 0, 25);
        if let Some(pb::stream_request::Msg::Open(o)) = &mut m.msg {
            let long = "m".repeat(8_000);
            match field {
                "model" => o.model = long,
                "profile" => o.profile = long,
                _ => o.channels[0] = long,
            }
        }
        let st = open(&mut c, m).await.unwrap_err();
        assert_eq!(st.code(), Code::InvalidArgument, "{field}: {st:?}");
        assert!(
            st.message().len() < 200 && st.message().contains("at most 128"),
            "{field}: {}",
            st.message()
        );
    }
    server.stop().await.unwrap();
}
