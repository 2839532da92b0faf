//! The real server in-process on 127.0.0.1:0 with the real bundles and ONNX Runtime: RPC error
//! paths, bad input inside a healthy stream, health, HTTP endpoints, golden-vector refusal, drain.

#![allow(clippy::unwrap_used)]

use std::time::Duration;

use exogate_proto::v1 as pb;
use exogate_testkit::*;
use tonic::Code;

fn reason(d: &pb::Decision) -> pb::Reason {
    pb::Reason::try_from(d.reason).unwrap()
}

async fn open_default(server: &exogate::RunningServer, hop: u32) -> GateStream {
    let mut c = client(server).await;
    open(&mut c, open_msg(MODEL, channels(), 175.0, hop))
        .await
        .expect("stream opens")
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn rpc_errors_name_the_problem() {
    let server = start(config(&repository())).await;
    let mut c = client(&server).await;
    let cases: Vec<(pb::StreamRequest, Code, &str)> = vec![
        (
            frames(0, synthetic(0, 1)),
            Code::InvalidArgument,
            "first message",
        ),
        (
            open_msg("no-such-model", channels(), 175.0, 1),
            Code::NotFound,
            "no-such-model",
        ),
        (
            {
                let mut m = open_msg(MODEL, channels(), 175.0, 1);
                if let Some(pb::stream_request::Msg::Open(o)) = &mut m.msg {
                    o.version = 999;
                }
                m
            },
            Code::NotFound,
            "version 999",
        ),
        (
            open_msg(MODEL, channels()[..15].to_vec(), 175.0, 1),
            Code::FailedPrecondition,
            "channels",
        ),
        (
            {
                let mut ch = channels();
                ch.swap(0, 1);
                open_msg(MODEL, ch, 175.0, 1)
            },
            Code::FailedPrecondition,
            "l_accel_y",
        ),
        (
            open_msg(MODEL, channels(), 100.0, 1),
            Code::FailedPrecondition,
            "175 Hz",
        ),
        (
            open_msg(MODEL, channels(), 175.0, 500),
            Code::InvalidArgument,
            "hop 500",
        ),
        (
            {
                let mut m = open_msg(MODEL, channels(), 175.0, 1);
                if let Some(pb::stream_request::Msg::Open(o)) = &mut m.msg {
                    o.device_id = " ".into();
                }
                m
            },
            Code::InvalidArgument,
            "device_id",
        ),
    ];
    for (first, code, needle) in cases {
        let err = match open(&mut c, first).await {
            Ok(mut s) => s.rx.message().await.expect_err("the RPC must fail"),
            Err(status) => status,
        };
        assert_eq!(err.code(), code, "{err:?}");
        assert!(
            err.message().contains(needle),
            "{needle:?} not in {:?}",
            err.message()
        );
    }
    let (_, metrics) = http_get(server.http_addr, "/metrics").await;
    assert!(
        metrics.contains("exogate_stream_errors_total{code=\"NotFound\"} 2"),
        "{metrics}"
    );
    server.stop().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn bad_messages_disengage_and_the_stream_stays_open() {
    let server = start(config(&repository())).await;
    let mut s = open_default(&server, 25).await;
    let c = 16;
    // A full clean window first: one decision (warm-up).
    s.tx.send(frames(0, synthetic(0, 175))).await.unwrap();
    let d = s.next().await;
    assert_eq!(
        (d.seq, reason(&d), d.assist),
        (174, pb::Reason::WarmUp, false)
    );
    assert!(d.score.is_some() && d.filtered_score.is_none());

    // Ragged frame.
    s.tx.send(frames(175, vec![0.0; c + 3])).await.unwrap();
    let d = s.next().await;
    assert_eq!(
        (reason(&d), d.assist, d.torque_scale),
        (pb::Reason::InvalidInput, false, 0.0)
    );
    assert!(d.detail.contains("multiple of 16"), "{}", d.detail);

    // NaN in r_gyro_z at the second sample of a frame.
    let mut bad = synthetic(175, 2);
    bad[c + 13] = f32::NAN;
    s.tx.send(frames(175, bad)).await.unwrap();
    let d = s.next().await;
    assert_eq!(
        (d.seq, reason(&d), d.assist),
        (176, pb::Reason::InvalidInput, false)
    );
    assert!(
        d.detail.contains("r_gyro_z") && d.detail.contains("NaN"),
        "{}",
        d.detail
    );

    // Out of range (accelerometer beyond its 4 g rail... well beyond any valid range).
    let mut bad = synthetic(177, 1);
    bad[0] = 1.0e6;
    s.tx.send(frames(177, bad)).await.unwrap();
    let d = s.next().await;
    assert_eq!(reason(&d), pb::Reason::InvalidInput);
    assert!(
        d.detail.contains("l_accel_x") && d.detail.contains("valid range"),
        "{}",
        d.detail
    );

    // Reordered (sample 100 again).
    s.tx.send(frames(100, synthetic(100, 1))).await.unwrap();
    let d = s.next().await;
    assert_eq!(reason(&d), pb::Reason::InvalidInput);
    assert!(d.detail.contains("reordered"), "{}", d.detail);

    // Gap: the next expected sample is 178; send 300 (l_ankle_angle stuck from here on).
    let mut stuck = synthetic(300, 1);
    stuck[6] = 3.25;
    s.tx.send(frames(300, stuck)).await.unwrap();
    let d = s.next().await;
    assert_eq!(reason(&d), pb::Reason::SensorFault);
    assert!(d.detail.contains("gap of 122"), "{}", d.detail);

    // A wrong-length whole window: first the switch from frames to windows (a break: their
    // sample numbers are unrelated), then the window itself.
    s.tx.send(window(1000, vec![0.5; 10])).await.unwrap();
    let d = s.next().await;
    assert_eq!(reason(&d), pb::Reason::InvalidInput);
    assert!(
        d.detail.contains("switched from frames to whole windows"),
        "{}",
        d.detail
    );
    let d = s.next().await;
    assert_eq!(reason(&d), pb::Reason::InvalidInput);
    assert!(d.detail.contains("window has 10 values"), "{}", d.detail);

    // A frozen channel over a whole window (after the switch back to frames).
    let mut frozen = synthetic(301, 175);
    for row in frozen.chunks_exact_mut(c) {
        row[6] = 3.25;
    }
    s.tx.send(frames(301, frozen)).await.unwrap();
    let d = s.next().await;
    assert!(
        d.detail.contains("switched from whole windows to frames"),
        "{}",
        d.detail
    );
    let d = s.next().await;
    assert_eq!(reason(&d), pb::Reason::SensorFault);
    assert!(d.detail.contains("l_ankle_angle is frozen"), "{}", d.detail);

    // Still alive: clean samples produce scored (warm-up) decisions again.
    s.tx.send(frames(476, synthetic(476, 175))).await.unwrap();
    let mut got_scored = false;
    for _ in 0..8 {
        let d = s.next().await;
        assert!(!d.assist);
        if d.score.is_some() {
            got_scored = true;
            break;
        }
    }
    assert!(
        got_scored,
        "the stream scores windows again after bad input"
    );
    server.stop().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn oversized_stream_message_is_refused_with_the_configured_limit() {
    let mut cfg = config(&repository());
    cfg.limits.max_stream_message_bytes = Some(64 * 1024);
    let server = start(cfg).await;
    let mut s = open_default(&server, 1).await;
    // 20,000 samples x 16 floats = 1.28 MB > 64 KiB.
    s.tx.send(frames(0, vec![0.1; 16 * 20_000])).await.unwrap();
    // The stream cannot go on: its last word disengages and says why, then the status.
    let last = tokio::time::timeout(Duration::from_secs(30), s.rx.message())
        .await
        .unwrap()
        .expect("a last decision before the status")
        .expect("a decision");
    assert!(!last.assist, "{last:?}");
    assert_eq!(reason(&last), pb::Reason::InvalidInput);
    assert!(last.detail.contains("too large"), "{}", last.detail);
    assert!(last.detail.contains("at most 65536"), "{}", last.detail);
    let err = tokio::time::timeout(Duration::from_secs(30), s.rx.message())
        .await
        .unwrap()
        .expect_err("oversized message fails the stream");
    assert_eq!(err.code(), Code::OutOfRange, "{err:?}");
    // The server is unharmed.
    let mut s2 = open_default(&server, 1).await;
    s2.tx.send(frames(0, synthetic(0, 175))).await.unwrap();
    assert_eq!(reason(&s2.next().await), pb::Reason::WarmUp);
    server.stop().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn frame_sample_limit_disengages() {
    let mut cfg = config(&repository());
    cfg.stream.intake.max_frame_samples = 100;
    let server = start(cfg).await;
    let mut s = open_default(&server, 1).await;
    s.tx.send(frames(0, synthetic(0, 101))).await.unwrap();
    let d = s.next().await;
    assert_eq!(reason(&d), pb::Reason::InvalidInput);
    assert!(d.detail.contains("limit of 100 samples"), "{}", d.detail);
    server.stop().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn missed_deadlines_disengage() {
    let mut cfg = config(&repository());
    cfg.stream.deadline = Some(Duration::from_nanos(1));
    let server = start(cfg).await;
    let mut s = open_default(&server, 5).await;
    s.tx.send(frames(0, synthetic(0, 200))).await.unwrap();
    for _ in 0..6 {
        let d = s.next().await;
        assert_eq!(
            (reason(&d), d.assist),
            (pb::Reason::Deadline, false),
            "{d:?}"
        );
    }
    server.stop().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn health_http_and_model_list() {
    let server = start(config(&repository())).await;
    let channel = tonic::transport::Channel::from_shared(format!("http://{}", server.grpc_addr))
        .unwrap()
        .connect()
        .await
        .unwrap();
    let mut health = tonic_health::pb::health_client::HealthClient::new(channel);
    let resp = health
        .check(tonic_health::pb::HealthCheckRequest {
            service: "exogate.v1.Gate".into(),
        })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(
        resp.status,
        tonic_health::pb::health_check_response::ServingStatus::Serving as i32
    );

    assert_eq!(http_get(server.http_addr, "/live").await.0, 200);
    assert_eq!(http_get(server.http_addr, "/ready").await.0, 200);
    let (code, body) = http_get(server.http_addr, "/v1/models").await;
    assert_eq!(code, 200);
    let v: serde_json::Value = serde_json::from_str(&body).unwrap();
    let names: Vec<&str> = v["models"]
        .as_array()
        .unwrap()
        .iter()
        .map(|m| m["name"].as_str().unwrap())
        .collect();
    assert!(names.contains(&MODEL), "{names:?}");
    let (code, metrics) = http_get(server.http_addr, "/metrics").await;
    assert_eq!(code, 200);
    for name in [
        "exogate_build_info",
        "exogate_models_loaded",
        "exogate_active_streams",
    ] {
        assert!(metrics.contains(name), "{name} missing");
    }
    assert_eq!(http_get(server.http_addr, "/nope").await.0, 404);
    server.stop().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn empty_repository_is_not_ready() {
    let dir = tempfile::tempdir().unwrap();
    let server = start(config(dir.path())).await;
    assert_eq!(http_get(server.http_addr, "/ready").await.0, 503);
    let mut c = client(&server).await;
    let err = match open(&mut c, open_msg(MODEL, channels(), 175.0, 1)).await {
        Ok(mut s) => s.rx.message().await.unwrap_err(),
        Err(e) => e,
    };
    assert_eq!(err.code(), Code::NotFound);
    server.stop().await.unwrap();
}

/// Copies the default bundle of `MODEL` into a fresh repository, twice: version 1 intact,
/// version 2 with its golden scores shifted.
fn repo_with_corrupted_version() -> tempfile::TempDir {
    let dir = tempfile::tempdir().unwrap();
    let src = repository().join(MODEL).join("1");
    for v in ["1", "2"] {
        let dst = dir.path().join(MODEL).join(v);
        std::fs::create_dir_all(&dst).unwrap();
        for e in std::fs::read_dir(&src).unwrap() {
            let e = e.unwrap();
            std::fs::copy(e.path(), dst.join(e.file_name())).unwrap();
        }
    }
    let v2 = dir.path().join(MODEL).join("2");
    let manifest = std::fs::read_to_string(v2.join("manifest.json")).unwrap();
    let mut m: serde_json::Value = serde_json::from_str(&manifest).unwrap();
    m["version"] = 2.into();
    std::fs::write(v2.join("manifest.json"), serde_json::to_string(&m).unwrap()).unwrap();
    let scores: ndarray::Array1<f64> = ndarray_npy::read_npy(v2.join("golden_scores.npy")).unwrap();
    let shifted = scores.mapv(|s| s * 1.5 + 0.01);
    ndarray_npy::write_npy(v2.join("golden_scores.npy"), &shifted).unwrap();
    dir
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_bundle_failing_its_golden_vectors_is_refused_and_the_rest_serve() {
    let repo = repo_with_corrupted_version();
    let server = start(config(repo.path())).await;
    assert_eq!(server.registry.snapshot().refused.len(), 1);
    let why = server.registry.snapshot().refused[0].reason.to_string();
    assert!(why.contains("golden vector 0"), "{why}");
    let infos = server.registry.snapshot().infos();
    assert_eq!(infos.len(), 1);
    assert_eq!((infos[0].version, infos[0].default), (1, true));
    // Asking for the refused version explicitly is NOT_FOUND; the default serves.
    let mut c = client(&server).await;
    let mut first = open_msg(MODEL, channels(), 175.0, 1);
    if let Some(pb::stream_request::Msg::Open(o)) = &mut first.msg {
        o.version = 2;
    }
    let err = match open(&mut c, first).await {
        Ok(mut s) => s.rx.message().await.unwrap_err(),
        Err(e) => e,
    };
    assert_eq!(err.code(), Code::NotFound);
    let mut s = open_default(&server, 1).await;
    s.tx.send(frames(0, synthetic(0, 175))).await.unwrap();
    assert_eq!(s.next().await.version, 1);
    let (_, metrics) = http_get(server.http_addr, "/metrics").await;
    assert!(
        metrics.contains("exogate_model_refusals_total"),
        "{metrics}"
    );
    server.stop().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_malformed_bundle_is_refused_with_a_message() {
    let repo = repo_with_corrupted_version();
    let v2 = repo.path().join(MODEL).join("2");
    std::fs::remove_file(v2.join("model.onnx")).unwrap();
    let v3 = repo.path().join(MODEL).join("3");
    std::fs::create_dir_all(&v3).unwrap();
    std::fs::write(v3.join("manifest.json"), "{ not json").unwrap();
    // Manifest and ONNX disagree: the manifest claims 6 branches, the network has 7.
    let src = repo.path().join(MODEL).join("1");
    let v4 = repo.path().join(MODEL).join("4");
    std::fs::create_dir_all(&v4).unwrap();
    for e in std::fs::read_dir(&src).unwrap() {
        let e = e.unwrap();
        std::fs::copy(e.path(), v4.join(e.file_name())).unwrap();
    }
    let mut m: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(v4.join("manifest.json")).unwrap()).unwrap();
    m["version"] = 4.into();
    m["score"]["branches"] = 6.into();
    std::fs::write(v4.join("manifest.json"), serde_json::to_string(&m).unwrap()).unwrap();
    let server = start(config(repo.path())).await;
    let snapshot = server.registry.snapshot();
    let reasons: Vec<String> = snapshot
        .refused
        .iter()
        .map(|r| r.reason.to_string())
        .collect();
    assert!(
        reasons
            .iter()
            .any(|r| r.contains("output \"branches\"") && r.contains("6, 2]")),
        "{reasons:?}"
    );
    assert!(
        reasons.iter().any(|r| r.contains("model.onnx is missing")),
        "{reasons:?}"
    );
    assert!(
        reasons
            .iter()
            .any(|r| r.contains("manifest.json is malformed")),
        "{reasons:?}"
    );
    assert_eq!(server.registry.snapshot().infos().len(), 1);
    server.stop().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn shutdown_drains_open_streams_with_a_final_decision() {
    let server = start(config(&repository())).await;
    let mut s = open_default(&server, 25).await;
    s.tx.send(frames(0, synthetic(0, 200))).await.unwrap();
    let _ = s.next().await;
    let token = server.shutdown_token();
    let stopping = tokio::spawn(server.wait());
    token.cancel();
    let mut last = None;
    while let Ok(Some(d)) = tokio::time::timeout(Duration::from_secs(10), s.rx.message())
        .await
        .unwrap()
    {
        last = Some(d);
    }
    let last = last.expect("a final decision");
    assert_eq!((reason(&last), last.assist), (pb::Reason::Draining, false));
    tokio::time::timeout(Duration::from_secs(10), stopping)
        .await
        .unwrap()
        .unwrap()
        .unwrap();
}
