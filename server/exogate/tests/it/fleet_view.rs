//! The dashboard's fleet view (`--dashboard-fleet`) with real parts: two servers ("boxes")
//! in-process on loopback, each with its own Zenoh session joined as a client to a Zenoh router
//! session opened here (router mode on `tcp/127.0.0.1:<free port>`, no multicast or gossip
//! scouting), as a multi-box fleet runs with `deploy/zenoh/router.json5`. Only `box-b` has the
//! fleet view on. Devices stream to both; `box-b`'s feed (`GET /v1/events`) shows every device of
//! both boxes with its server id, every decision of `box-a` arrives in it, and `box-a`'s own feed
//! stays its own; headless Chromium draws `box-b`'s page with the devices grouped by box and the
//! fleet table (needs `chromium`, as the observability tests).

#![allow(clippy::unwrap_used)]

use std::net::SocketAddr;
use std::time::{Duration, Instant};

use exogate::telemetry::TelemetryConfig;
use exogate_testkit::*;
use serde_json::{Value, json};
use tokio::io::{AsyncReadExt, AsyncWriteExt};

use crate::observability::{Cdp, keep_streaming, until};

fn zenoh_cfg(pairs: &[(&str, String)]) -> zenoh::Config {
    let mut c = zenoh::Config::default();
    for (k, v) in pairs {
        c.insert_json5(k, v).unwrap();
    }
    for k in ["scouting/multicast/enabled", "scouting/gossip/enabled"] {
        c.insert_json5(k, "false").unwrap();
    }
    c
}

/// The fleet's router, as `deploy/zenoh/router.json5` but on loopback and a free port.
fn router(port: u16) -> zenoh::Config {
    zenoh_cfg(&[
        ("mode", "\"router\"".into()),
        ("listen/endpoints", format!("[\"tcp/127.0.0.1:{port}\"]")),
        ("connect/endpoints", "[]".into()),
    ])
}

/// A box's session, as `deploy/zenoh/exogate-fleet.json5`: a client of the router.
fn box_zenoh(port: u16) -> zenoh::Config {
    zenoh_cfg(&[
        ("mode", "\"client\"".into()),
        ("listen/endpoints", "[]".into()),
        ("connect/endpoints", format!("[\"tcp/127.0.0.1:{port}\"]")),
    ])
}

fn box_config(router_port: u16, server_id: &str, fleet: bool) -> exogate::ServerConfig {
    let mut cfg = config(&repository());
    cfg.telemetry = TelemetryConfig {
        zenoh: Some(box_zenoh(router_port)),
        server_id: server_id.into(),
        fleet,
        ..TelemetryConfig::default()
    };
    cfg
}

/// The first event of the dashboard's feed at `addr`: the snapshot, as JSON.
async fn feed_snapshot(addr: SocketAddr) -> Value {
    let mut s = tokio::net::TcpStream::connect(addr).await.unwrap();
    let req =
        format!("GET /v1/events HTTP/1.1\r\nHost: {addr}\r\nAccept: text/event-stream\r\n\r\n");
    s.write_all(req.as_bytes()).await.unwrap();
    let mut text = String::new();
    let mut buf = vec![0u8; 1 << 16];
    let deadline = Instant::now() + Duration::from_secs(10);
    loop {
        // SSE: "event: snapshot\ndata: {...}\n\n" (the body is chunked: the data line is whole).
        if let Some(i) = text.find("event: snapshot") {
            let rest = &text[i..];
            if let Some(data) = rest.lines().nth(1).and_then(|l| l.strip_prefix("data: "))
                && rest.contains("\n\n")
            {
                return serde_json::from_str(data).unwrap();
            }
        }
        let left = deadline.saturating_duration_since(Instant::now());
        let n = tokio::time::timeout(left, s.read(&mut buf))
            .await
            .expect("the snapshot within 10 s")
            .unwrap();
        assert!(n > 0, "the feed closed before its snapshot: {text}");
        text.push_str(&String::from_utf8_lossy(&buf[..n]));
    }
}

/// (server, device) → the device's JSON, from a snapshot.
fn devices(snap: &Value) -> std::collections::BTreeMap<(String, String), Value> {
    snap["devices"]
        .as_array()
        .unwrap()
        .iter()
        .map(|d| {
            let key = (
                d["server"].as_str().unwrap().to_string(),
                d["device"].as_str().unwrap().to_string(),
            );
            (key, d.clone())
        })
        .collect()
}

fn key(server: &str, device: &str) -> (String, String) {
    (server.to_string(), device.to_string())
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_fleet_view_shows_every_boxs_devices_from_the_bus() {
    let port = free_port();
    let router = zenoh::open(router(port)).await.unwrap();
    let a = start(box_config(port, "box-a", false)).await;
    let b = start(box_config(port, "box-b", true)).await;
    let stop = tokio_util::sync::CancellationToken::new();
    // `exo-same` streams to both boxes: two devices, one per box.
    let streams: Vec<_> = [
        (a.grpc_addr, "exo-a1", 0),
        (a.grpc_addr, "exo-same", 3),
        (b.grpc_addr, "exo-b1", 6),
        (b.grpc_addr, "exo-same", 9),
    ]
    .into_iter()
    .map(|(addr, d, start_s)| tokio::spawn(keep_streaming(addr, d.into(), start_s, stop.clone())))
    .collect();
    let all = [
        key("box-a", "exo-a1"),
        key("box-a", "exo-same"),
        key("box-b", "exo-b1"),
        key("box-b", "exo-same"),
    ];

    // box-b's feed: every device of both boxes, with decisions, and both boxes with their stats.
    let snap = until(
        "box-b's feed shows both boxes' devices",
        Duration::from_secs(60),
        async || {
            let snap = feed_snapshot(b.http_addr).await;
            let devs = devices(&snap);
            let live = all.iter().all(|k| {
                devs.get(k)
                    .is_some_and(|d| d["streaming"] == true && d["last"]["seq"].as_u64() > Some(0))
            });
            let boxes = snap["fleet"]["boxes"].as_array()?;
            let a_stats = boxes.iter().any(|x| {
                x["server"] == "box-a" && x["models"].as_array().is_some_and(|m| !m.is_empty())
            });
            (live && a_stats).then_some(snap)
        },
    )
    .await;
    assert_eq!(snap["server"], "box-b");
    let boxes = snap["fleet"]["boxes"].as_array().unwrap();
    assert_eq!(boxes[0]["server"], "box-b", "{boxes:?}");
    assert_eq!(boxes[0]["local"], true);
    let box_a = boxes.iter().find(|x| x["server"] == "box-a").unwrap();
    assert_eq!(box_a["local"], false);
    assert_eq!(box_a["devices"], 2, "{box_a}");
    assert_eq!(box_a["models"][0]["server"], "box-a", "{box_a}");
    assert_eq!(snap["fleet"]["untracked"], 0);
    // box-a has no fleet view: its feed is its own devices only.
    let snap_a = feed_snapshot(a.http_addr).await;
    assert!(snap_a["fleet"].is_null(), "{}", snap_a["fleet"]);
    assert_eq!(
        devices(&snap_a).into_keys().collect::<Vec<_>>(),
        [key("box-a", "exo-a1"), key("box-a", "exo-same")]
    );

    // The page: both boxes' devices, grouped by box, and the fleet table.
    let url = format!("http://{}/", b.http_addr);
    let out_dir = root().join("tests/output");
    std::fs::create_dir_all(&out_dir).unwrap();
    let shot = out_dir.join("dashboard-fleet.png");
    let log = out_dir.join("chromium-fleet.log");
    let profile = tempfile::tempdir().unwrap();
    let shot_path = shot.clone();
    let (page, errors) = tokio::task::spawn_blocking(move || {
        let mut cdp = Cdp::launch(profile.path(), &log);
        let sid = cdp.open_page(&url);
        let t0 = Instant::now();
        let page = loop {
            let v = cdp.eval_json(&sid, r#"JSON.stringify({
                fleet_hidden: document.querySelector('#fleet').hidden,
                groups: [...document.querySelectorAll('#devices .box-group')].map(g => g.dataset.box),
                devices: [...document.querySelectorAll('#devices .device')].map(e => [
                    e.closest('.box-group').dataset.box, e.dataset.device, e.querySelector('.box').textContent,
                    Number((e.querySelector('.seq').textContent || '').replace('seq ', ''))]),
                boxes: [...document.querySelectorAll('#boxes tbody tr')].map(r => [...r.children].map(c => c.textContent)),
            })"#);
            let n = v["devices"].as_array().map_or(0, |d| {
                d.iter().filter(|x| x[3].as_u64().unwrap_or(0) > 0).count()
            });
            if n == 4 && v["boxes"].as_array().is_some_and(|b| b.len() == 2) {
                break v;
            }
            assert!(t0.elapsed() < Duration::from_secs(60), "the page never showed both boxes: {v}");
            std::thread::sleep(Duration::from_millis(250));
        };
        cdp.screenshot(&sid, &shot_path);
        cdp.drain_events();
        (page, cdp.errors())
    })
    .await
    .unwrap();
    assert!(errors.is_empty(), "console errors: {errors:?}");
    assert_eq!(page["fleet_hidden"], false);
    // This box first, then the others.
    assert_eq!(page["groups"], json!(["box-b", "box-a"]), "{page}");
    let mut shown: Vec<(String, String)> = page["devices"]
        .as_array()
        .unwrap()
        .iter()
        .map(|d| {
            assert_eq!(d[0], d[2], "a card shows the box of its group: {d}");
            (d[0].as_str().unwrap().into(), d[1].as_str().unwrap().into())
        })
        .collect();
    shown.sort();
    assert_eq!(shown, all);
    let rows: Vec<&str> = page["boxes"]
        .as_array()
        .unwrap()
        .iter()
        .map(|r| r[0].as_str().unwrap())
        .collect();
    assert_eq!(rows, ["box-b", "box-a"], "{page}");
    for r in page["boxes"].as_array().unwrap() {
        assert_eq!(r[1], "2", "two devices on each box: {r}");
    }
    let png = std::fs::read(&shot).unwrap();
    assert!(png.starts_with(b"\x89PNG") && png.len() > 10_000);

    // Every decision box-a made reached box-b's board: once the streams end, box-b's traces of
    // box-a's devices are box-a's own.
    stop.cancel();
    for s in streams {
        s.await.unwrap();
    }
    let traces =
        |snap: &Value, server: &str, device: &str| devices(snap)[&key(server, device)].clone();
    until(
        "box-b holds every decision of box-a",
        Duration::from_secs(20),
        async || {
            let own = feed_snapshot(a.http_addr).await;
            let seen = feed_snapshot(b.http_addr).await;
            let same = ["exo-a1", "exo-same"].iter().all(|d| {
                let (x, y) = (traces(&own, "box-a", d), traces(&seen, "box-a", d));
                x["decisions"] == y["decisions"]
                    && x["trace"] == y["trace"]
                    && x["last"] == y["last"]
            });
            same.then_some(())
        },
    )
    .await;
    let own = feed_snapshot(a.http_addr).await;
    let n = traces(&own, "box-a", "exo-a1")["decisions"]
        .as_u64()
        .unwrap();
    assert!(n > 100, "{n} decisions of exo-a1");
    eprintln!(
        "fleet view: box-b saw all {n} decisions of box-a's exo-a1; screenshot {}",
        shot.display()
    );

    a.stop().await.unwrap();
    b.stop().await.unwrap();
    router.close().await.unwrap();
}
