//! `exogate-lab demo` in-process on loopback: the server comes up on the bundled models with the
//! dashboard on its HTTP port, the simulated fleet streams the course in real time and the report
//! covers every device; a model that is not loaded and a non-loopback address are refused.
//!
//! `EXOGATE_TEST_REPOSITORY` / `EXOGATE_TEST_MODEL` point the test at another repository / model.

#![allow(clippy::unwrap_used)]

use std::net::SocketAddr;
use std::time::{Duration, Instant};

use exogate_lab::demo::{DemoArgs, run};
use exogate_testkit::*;
use tokio_util::sync::CancellationToken;

fn model() -> String {
    std::env::var("EXOGATE_TEST_MODEL").unwrap_or_else(|_| MODEL.to_string())
}

fn args(http: SocketAddr, duration: f64) -> DemoArgs {
    DemoArgs {
        repository: repository(),
        grpc_addr: "127.0.0.1:0".parse().unwrap(),
        http_addr: http,
        devices: 3,
        duration: Some(duration),
        model: Some(model()),
        hop: 10,
        seed: 7,
        faults: false,
        quiet: true,
        json: None,
        intra_threads: 1,
        profile: "reference".into(),
    }
}

/// A loopback port free a moment ago (the demo binds it right after).
fn free_port() -> SocketAddr {
    let l = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
    l.local_addr().unwrap()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_demo_serves_the_dashboard_and_reports_the_fleet() {
    init_ort();
    let http = free_port();
    let a = args(http, 5.0);
    let stop = CancellationToken::new();
    let task = tokio::spawn(async move { run(&a, stop, false).await });
    // The dashboard and the model list answer while the fleet runs.
    let t = Instant::now();
    let mut page = (0, String::new());
    while t.elapsed() < Duration::from_secs(30) {
        if tokio::net::TcpStream::connect(http).await.is_ok() {
            page = http_get(http, "/").await;
            if page.0 == 200 {
                break;
            }
        }
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    assert_eq!(page.0, 200, "dashboard at http://{http}/");
    let (code, models) = http_get(http, "/v1/models").await;
    assert_eq!(code, 200);
    assert!(models.contains(&model()), "{models}");
    let out = tokio::time::timeout(Duration::from_secs(60), task)
        .await
        .expect("the demo ends after --duration")
        .unwrap()
        .expect("the demo runs");
    assert_eq!(out.http_addr, http);
    let r = &out.report;
    assert!(r.errors.is_empty(), "{:?}", r.errors);
    assert_eq!(r.devices, 3);
    assert_eq!(r.source, "course");
    assert!(r.pacing.starts_with("realtime"));
    for d in &r.per_device {
        assert!(d.decisions > 0, "{d:?}");
        // Realtime: about 5 s at 175 Hz.
        assert!((500..=900).contains(&d.pushed_samples), "{d:?}");
    }
    assert_eq!(r.models.len(), 1);
    assert_eq!(r.models[0].model, model());
    assert!(r.models[0].windows > 0);
    // The bundled repository has its controller beside it: the demo's devices get torque.
    if std::env::var_os("EXOGATE_TEST_REPOSITORY").is_none() {
        let t = r.models[0]
            .torque
            .as_ref()
            .expect("the demo reports torque");
        assert_eq!(t.profile, "reference");
        assert_eq!(t.max_disengaged_nm, 0.0);
        assert!(t.id_phase_rmse_pct.is_some_and(|p| p < 5.0), "{t:?}");
    }
    // The server is stopped when the demo returns.
    assert!(tokio::net::TcpStream::connect(out.grpc_addr).await.is_err());
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_demo_refuses_a_missing_model_and_a_public_address() {
    init_ort();
    let mut a = args("127.0.0.1:0".parse().unwrap(), 2.0);
    a.model = Some("no-such-model".into());
    let err = run(&a, CancellationToken::new(), false)
        .await
        .expect_err("no such model");
    let msg = format!("{err:#}");
    assert!(
        msg.contains("no-such-model") && msg.contains("not loaded"),
        "{msg}"
    );
    let mut a = args("127.0.0.1:0".parse().unwrap(), 2.0);
    a.grpc_addr = "0.0.0.0:0".parse().unwrap();
    let err = run(&a, CancellationToken::new(), false)
        .await
        .expect_err("not loopback");
    assert!(format!("{err:#}").contains("loopback"));
}
