//! The admin surface and model lifecycle against the real server: bearer-token access control on
//! every admin call (gRPC and HTTP), load / unload / set default at run time with streams open,
//! atomic swaps at window boundaries, failed loads, the repository watch and version policies.

#![allow(clippy::unwrap_used)]

use std::path::Path;
use std::time::{Duration, Instant};

use exogate::auth::AdminAuth;
use exogate_core::routing::{ModelPolicy, RoutingConfig, VersionPolicy};
use exogate_proto::v1 as pb;
use exogate_testkit::*;
use tonic::Code;
use tonic::metadata::MetadataValue;

const TOKEN: &str = "test-admin-token-0123456789abcdef";

fn admin_config(repo: &Path, protect_read: bool) -> exogate::ServerConfig {
    let mut cfg = config(repo);
    cfg.admin = AdminAuth::new(Some(TOKEN.into()), protect_read).unwrap();
    cfg
}

async fn models_client(
    server: &exogate::server::RunningServer,
) -> pb::models_client::ModelsClient<tonic::transport::Channel> {
    pb::models_client::ModelsClient::connect(format!("http://{}", server.grpc_addr))
        .await
        .unwrap()
}

fn with_token<T>(msg: T, token: Option<&str>) -> tonic::Request<T> {
    let mut r = tonic::Request::new(msg);
    if let Some(t) = token {
        r.metadata_mut().insert(
            "authorization",
            MetadataValue::try_from(format!("Bearer {t}")).unwrap(),
        );
    }
    r
}

/// Every Models call with `token`; the status code of each.
async fn all_calls(
    c: &mut pb::models_client::ModelsClient<tonic::transport::Channel>,
    token: Option<&str>,
) -> Vec<(&'static str, Code)> {
    let code = |r: Result<(), tonic::Status>| r.err().map_or(Code::Ok, |s| s.code());
    vec![
        (
            "list",
            code(
                c.list(with_token(pb::ListModelsRequest {}, token))
                    .await
                    .map(drop),
            ),
        ),
        (
            "get",
            code(
                c.get(with_token(
                    pb::GetModelRequest { name: MODEL.into() },
                    token,
                ))
                .await
                .map(drop),
            ),
        ),
        (
            "load",
            code(
                c.load(with_token(
                    pb::LoadModelRequest {
                        name: MODEL.into(),
                        version: 1,
                    },
                    token,
                ))
                .await
                .map(drop),
            ),
        ),
        (
            "set_default",
            code(
                c.set_default(with_token(
                    pb::SetDefaultRequest {
                        name: MODEL.into(),
                        version: 0,
                    },
                    token,
                ))
                .await
                .map(drop),
            ),
        ),
        (
            "set_routing",
            code(
                c.set_routing(with_token(
                    pb::SetRoutingRequest {
                        routing: Some(pb::Routing { groups: vec![] }),
                    },
                    token,
                ))
                .await
                .map(drop),
            ),
        ),
        (
            "unload",
            code(
                c.unload(with_token(
                    pb::UnloadModelRequest {
                        name: "no-such-model".into(),
                        version: 0,
                    },
                    token,
                ))
                .await
                .map(drop),
            ),
        ),
    ]
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn every_admin_call_without_or_with_a_wrong_token_is_refused() {
    let repo = tempfile::tempdir().unwrap();
    copy_bundle(&repository(), repo.path(), MODEL, 1, 1);
    let server = start(admin_config(repo.path(), false)).await;
    let mut c = models_client(&server).await;

    for token in [None, Some("wrong-token-0123456789abcdef"), Some("")] {
        for (call, code) in all_calls(&mut c, token).await {
            let want = if matches!(call, "list" | "get") {
                Code::Ok // reads are open unless protect_read
            } else {
                Code::Unauthenticated
            };
            assert_eq!(code, want, "{call} with {token:?}");
        }
    }
    for (call, code) in all_calls(&mut c, Some(TOKEN)).await {
        let want = if call == "unload" {
            Code::NotFound // authorised; the model does not exist
        } else {
            Code::Ok
        };
        assert_eq!(code, want, "{call} with the token");
    }

    // HTTP: every write without or with a wrong token is 401; with it, it runs.
    let a = server.http_addr;
    let writes = [
        (
            "POST",
            format!("/v1/models/{MODEL}/load"),
            r#"{"version": 1}"#,
        ),
        (
            "POST",
            format!("/v1/models/{MODEL}/default"),
            r#"{"version": 1}"#,
        ),
        ("POST", "/v1/models/none/unload".to_string(), ""),
        ("PUT", "/v1/routing".to_string(), r#"{"groups": {}}"#),
        ("POST", "/v1/routing/reload".to_string(), ""),
    ];
    for (method, path, body) in &writes {
        for token in [None, Some("wrong-token-0123456789abcdef")] {
            let (code, text) = http_request(a, method, path, token, body).await;
            assert_eq!(code, 401, "{method} {path} with {token:?}: {text}");
        }
    }
    let (code, text) = http_request(
        a,
        "POST",
        &format!("/v1/models/{MODEL}/default"),
        Some(TOKEN),
        r#"{"version": 1}"#,
    )
    .await;
    assert_eq!(code, 200, "{text}");
    let st: serde_json::Value = serde_json::from_str(&text).unwrap();
    assert_eq!(st["default_version"], 1);
    assert_eq!(st["default_pinned"], true);
    // Reading stays open; the metrics count the refusals.
    let (code, _) = http_get(a, "/v1/models").await;
    assert_eq!(code, 200);
    let (_, metrics) = http_get(a, "/metrics").await;
    assert!(
        metrics.contains(r#"exogate_admin_requests_total{op="load",result="unauthenticated"}"#),
        "{metrics}"
    );
    assert!(
        !metrics.contains(TOKEN),
        "the token never leaves the server"
    );
    server.stop().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn protected_reads_need_the_token_and_probes_stay_open() {
    let repo = tempfile::tempdir().unwrap();
    copy_bundle(&repository(), repo.path(), MODEL, 1, 1);
    let server = start(admin_config(repo.path(), true)).await;
    let a = server.http_addr;
    for path in [
        "/metrics",
        "/v1/models",
        "/v1/routing",
        "/",
        &format!("/v1/models/{MODEL}"),
    ] {
        let (code, _) = http_request(a, "GET", path, None, "").await;
        assert_eq!(code, 401, "GET {path} without a token");
        let (code, _) = http_request(a, "GET", path, Some(TOKEN), "").await;
        assert_eq!(code, 200, "GET {path} with the token");
    }
    for path in ["/live", "/ready"] {
        let (code, _) = http_get(a, path).await;
        assert_eq!(code, 200, "{path} is a probe: always open");
    }
    let mut c = models_client(&server).await;
    let codes = all_calls(&mut c, None).await;
    assert!(
        codes.iter().all(|(_, c)| *c == Code::Unauthenticated),
        "{codes:?}"
    );
    server.stop().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn without_a_configured_token_the_admin_writes_are_off() {
    let repo = tempfile::tempdir().unwrap();
    copy_bundle(&repository(), repo.path(), MODEL, 1, 1);
    let server = start(config(repo.path())).await;
    let mut c = models_client(&server).await;
    for (call, code) in all_calls(&mut c, Some("anything-at-all-0123456789")).await {
        let want = if matches!(call, "list" | "get") {
            Code::Ok
        } else {
            Code::PermissionDenied
        };
        assert_eq!(code, want, "{call}");
    }
    let (code, _) = http_request(
        server.http_addr,
        "POST",
        &format!("/v1/models/{MODEL}/load"),
        None,
        "",
    )
    .await;
    assert_eq!(code, 403);
    server.stop().await.unwrap();
}

/// Streams samples `from..from+n` in chunks of `chunk` (= the hop, so the last chunk closes a
/// window); returns the decisions up to the one for the last sample.
async fn stream_span(s: &mut GateStream, from: u64, n: u64, chunk: u64) -> Vec<pb::Decision> {
    let mut t = from;
    while t < from + n {
        s.tx.send(frames(t, synthetic(t, chunk))).await.unwrap();
        t += chunk;
    }
    let mut out = Vec::new();
    loop {
        let d = s.next().await;
        let last = d.seq >= from + n - 1;
        out.push(d);
        if last {
            return out;
        }
    }
}

fn open_as(device: &str, version: u32, hop: u32) -> pb::StreamRequest {
    let mut m = open_msg(MODEL, channels(), 175.0, hop);
    if let Some(pb::stream_request::Msg::Open(o)) = &mut m.msg {
        o.device_id = device.into();
        o.version = version;
    }
    m
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_new_default_moves_unpinned_streams_at_a_window_boundary_and_pinned_ones_stay() {
    let repo = tempfile::tempdir().unwrap();
    copy_bundle(&repository(), repo.path(), MODEL, 1, 1);
    let server = start(admin_config(repo.path(), false)).await;
    let mut gate = client(&server).await;
    let hop = 25u64;
    let mut follow = open(&mut gate, open_as("exo-follow", 0, hop as u32))
        .await
        .unwrap();
    let mut pinned = open(&mut gate, open_as("exo-pinned", 1, hop as u32))
        .await
        .unwrap();
    // Warm both up: a window plus the median filter (88), then some; spans are whole hops.
    let warm = 175 + 4 * hop + 10 * hop;
    let span = 175 + 4 * hop + 4 * hop;
    let (a, b) = tokio::join!(
        stream_span(&mut follow, 0, warm, hop),
        stream_span(&mut pinned, 0, warm, hop)
    );
    for ds in [&a, &b] {
        assert!(ds.iter().all(|d| d.version == 1));
        assert_ne!(
            ds.last().unwrap().reason,
            pb::Reason::WarmUp as i32,
            "warm after {warm} samples"
        );
    }

    // v2 appears and is loaded through the admin API: it becomes the default.
    copy_bundle(&repository(), repo.path(), MODEL, 1, 2);
    let mut admin = models_client(&server).await;
    let st = admin
        .load(with_token(
            pb::LoadModelRequest {
                name: MODEL.into(),
                version: 2,
            },
            Some(TOKEN),
        ))
        .await
        .unwrap()
        .into_inner();
    assert_eq!(st.default_version, 2);
    assert_eq!(st.versions.len(), 2);

    let (a, b) = tokio::join!(
        stream_span(&mut follow, warm, span, hop),
        stream_span(&mut pinned, warm, span, hop)
    );
    assert!(
        b.iter().all(|d| d.version == 1),
        "the pinned stream stays on v1"
    );
    let first_v2 = a
        .iter()
        .position(|d| d.version == 2)
        .expect("the unpinned stream moved to v2");
    assert!(a[..first_v2].iter().all(|d| d.version == 1));
    assert!(a[first_v2..].iter().all(|d| d.version == 2), "no way back");
    let d = &a[first_v2];
    assert_eq!(
        d.reason,
        pb::Reason::WarmUp as i32,
        "a fresh gate after the move: warm-up, disengaged: {d:?}"
    );
    assert!(!d.assist);
    assert_ne!(a.last().unwrap().reason, pb::Reason::WarmUp as i32);

    // Unloading v1 ends the pinned stream: a final disengaging decision, then
    // FAILED_PRECONDITION (a pinned stream may not move). Nothing is sent meanwhile.
    let r = admin
        .unload(with_token(
            pb::UnloadModelRequest {
                name: MODEL.into(),
                version: 1,
            },
            Some(TOKEN),
        ))
        .await
        .unwrap()
        .into_inner();
    assert_eq!(r.versions, vec![1]);
    let last = tokio::time::timeout(Duration::from_secs(10), pinned.rx.message())
        .await
        .expect("the pinned stream hears of the unload without sending anything")
        .expect("a last decision before the status")
        .expect("a decision");
    assert!(!last.assist && last.torque_scale == 0.0, "{last:?}");
    assert_eq!(last.reason, pb::Reason::ModelError as i32, "{last:?}");
    assert!(last.detail.contains("unloaded"), "{}", last.detail);
    let end = pinned.rx.message().await.expect_err("then the stream ends");
    assert_eq!(end.code(), Code::FailedPrecondition, "{end:?}");
    // The unpinned stream had moved to v2 already: unaffected.
    let t0 = warm + span;
    let a = stream_span(&mut follow, t0, 4 * hop, hop).await;
    assert!(a.iter().all(|d| d.version == 2));
    // A new stream pinned to v1 is refused: it is gone.
    let err = match open(&mut gate, open_as("exo-late", 1, hop as u32)).await {
        Ok(mut s) => s.rx.message().await.unwrap_err(),
        Err(e) => e,
    };
    assert_eq!(err.code(), Code::NotFound);
    server.stop().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_failed_load_changes_nothing_and_says_why() {
    let repo = tempfile::tempdir().unwrap();
    copy_bundle(&repository(), repo.path(), MODEL, 1, 1);
    let server = start(admin_config(repo.path(), false)).await;
    let v2 = copy_bundle(&repository(), repo.path(), MODEL, 1, 2);
    let scores: ndarray::Array1<f64> = ndarray_npy::read_npy(v2.join("golden_scores.npy")).unwrap();
    ndarray_npy::write_npy(
        v2.join("golden_scores.npy"),
        &scores.mapv(|s| s * 2.0 + 0.1),
    )
    .unwrap();
    let generation = server.registry.generation();
    let mut admin = models_client(&server).await;
    let err = admin
        .load(with_token(
            pb::LoadModelRequest {
                name: MODEL.into(),
                version: 2,
            },
            Some(TOKEN),
        ))
        .await
        .unwrap_err();
    assert_eq!(err.code(), Code::FailedPrecondition);
    assert!(err.message().contains("golden vector"), "{}", err.message());
    let list = admin
        .list(with_token(pb::ListModelsRequest {}, None))
        .await
        .unwrap()
        .into_inner();
    assert_eq!(list.models.len(), 1);
    assert_eq!(list.models[0].default_version, 1);
    assert_eq!(list.models[0].versions.len(), 1);
    assert!(
        list.refused.iter().any(|r| r.path.ends_with("/2")),
        "{:?}",
        list.refused
    );
    // Serving is unchanged (the refusal is recorded, nothing else).
    assert!(server.registry.generation() > generation);
    assert!(
        server
            .registry
            .snapshot()
            .resolve(MODEL, 0)
            .is_ok_and(|l| l.model.manifest.version == 1)
    );
    // A missing bundle is NOT_FOUND.
    let err = admin
        .load(with_token(
            pb::LoadModelRequest {
                name: MODEL.into(),
                version: 9,
            },
            Some(TOKEN),
        ))
        .await
        .unwrap_err();
    assert_eq!(err.code(), Code::NotFound);
    server.stop().await.unwrap();
}

/// Polls `f` until it holds, at most 60 s.
async fn eventually(what: &str, mut f: impl FnMut() -> bool) {
    let t0 = Instant::now();
    while !f() {
        assert!(t0.elapsed() < Duration::from_secs(60), "timed out: {what}");
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_repository_watch_loads_new_versions_under_the_version_policy() {
    let repo = tempfile::tempdir().unwrap();
    copy_bundle(&repository(), repo.path(), MODEL, 1, 1);
    copy_bundle(&repository(), repo.path(), MODEL, 1, 2);
    let mut cfg = admin_config(repo.path(), false);
    cfg.watch_interval = Some(Duration::from_millis(200));
    cfg.routing = RoutingConfig {
        models: [(
            MODEL.to_string(),
            ModelPolicy {
                versions: VersionPolicy::Latest { latest: 1 },
                default: None,
            },
        )]
        .into(),
        ..RoutingConfig::default()
    };
    let server = start(cfg).await;
    let versions = |s: &exogate::server::RunningServer| -> Vec<u32> {
        s.registry
            .snapshot()
            .infos()
            .iter()
            .map(|i| i.version)
            .collect()
    };
    assert_eq!(versions(&server), vec![2], "latest 1 of {{1, 2}} on disk");

    // A new version directory appears: validated and loaded; the policy drops v2.
    copy_bundle(&repository(), repo.path(), MODEL, 1, 3);
    eventually("v3 loaded, v2 unloaded", || versions(&server) == vec![3]).await;

    // A broken v4 is refused (and not retried until it changes); v3 keeps serving.
    let v4 = copy_bundle(&repository(), repo.path(), MODEL, 1, 4);
    std::fs::write(v4.join("model.onnx"), b"not an onnx file").unwrap();
    eventually("v4 refused", || {
        server
            .registry
            .snapshot()
            .refused
            .iter()
            .any(|r| r.path == v4)
    })
    .await;
    assert_eq!(versions(&server), vec![3]);
    let (_, metrics) = http_get(server.http_addr, "/metrics").await;
    assert!(
        metrics.contains(r#"exogate_models_loaded{architecture="ensemble-gait-phase",model="ensemble-gait-phase",version="3"} 1"#),
        "{metrics}"
    );
    assert!(
        !metrics.contains(r#"model="ensemble-gait-phase",version="2"} 1"#),
        "v2's gauge is gone"
    );
    server.stop().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_routing_file_reloads_and_a_bad_one_changes_nothing() {
    let repo = tempfile::tempdir().unwrap();
    copy_bundle(&repository(), repo.path(), MODEL, 1, 1);
    let file = repo.path().join("routing.toml");
    let group = |name: &str| format!("[groups.{name}]\nprimaries = [{{ model = \"{MODEL}\" }}]\n");
    std::fs::write(&file, group("first")).unwrap();
    let mut cfg = admin_config(repo.path(), false);
    cfg.routing = RoutingConfig::from_file(&file).unwrap();
    cfg.routing_file = Some(file.clone());
    let server = start(cfg).await;
    let a = server.http_addr;
    let groups = || {
        server
            .registry
            .snapshot()
            .groups
            .keys()
            .cloned()
            .collect::<Vec<_>>()
    };
    assert_eq!(groups(), vec!["first"]);

    std::fs::write(&file, group("second")).unwrap();
    let (code, body) = http_request(a, "POST", "/v1/routing/reload", Some(TOKEN), "").await;
    assert_eq!(code, 200, "{body}");
    assert_eq!(groups(), vec!["second"]);

    // A file that does not parse, or names a model that is not loaded: 400, nothing changes.
    for bad in [
        "[groups.third\n".to_string(),
        "[groups.third]\nprimaries = [{ model = \"no-such-model\" }]\n".to_string(),
    ] {
        std::fs::write(&file, &bad).unwrap();
        let (code, body) = http_request(a, "POST", "/v1/routing/reload", Some(TOKEN), "").await;
        assert_eq!(code, 400, "{bad}: {body}");
        assert_eq!(groups(), vec!["second"], "{bad}");
    }
    server.stop().await.unwrap();
}
