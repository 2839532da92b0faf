//! Several boxes as one fleet (issue 16), end to end with real parts: three `exogate serve`
//! processes (the built binary) on loopback, each with its own `--server-id` and a Zenoh client
//! configuration (the shipped `deploy/zenoh/exogate-fleet.json5`) joining one Zenoh router
//! opened here in-process (the shipped `deploy/zenoh/router.json5`), a real Prometheus scraping
//! all three, and an `exo_sim::fleet` run across them. One box is killed with SIGKILL mid-run.
//!
//! Asserted: the devices of the killed box reach their next box within a bound and none of them
//! assists there before a fresh warm-up and hold (`assists_before_warmup_after_failover == 0`,
//! with the servers' hold known to the report); every other device is undisturbed (one stream,
//! its home box, no disconnection, no watchdog trip); one subscriber on the router saw decisions
//! from every box, and the moved devices' decisions under their new box; Prometheus scraped
//! every box (`up == 1` for each before the kill, 0 for the killed box after it).
//!
//! Needs `prometheus` on PATH (tests/run.sh installs it). About 25 s of wall time.

#![allow(clippy::unwrap_used)]

use std::collections::{BTreeMap, BTreeSet};
use std::io::{BufRead, BufReader};
use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use exo_sim::fleet::{self, FleetConfig, Pacing};
use exogate_testkit::*;
use serde_json::Value;
use tokio_util::sync::CancellationToken;

const BIN: &str = env!("CARGO_BIN_EXE_exogate");
const BOXES: usize = 3;
/// The gate's hold on every box (`--hold-s`), told to the report's failover check.
const HOLD_S: f64 = 0.5;
const HOP: u32 = 10;
/// The fleet's run, wall clock; the kill comes once the doomed box has assisted each of its
/// devices, ~2-3 s in (a window, the filter's warm-up, the hold).
const RUN: Duration = Duration::from_secs(11);
/// The client watchdog deadline. The devices are realtime at 175 Hz (a decision every 57 ms),
/// on a machine shared with other builds: a decision later than this is a disturbance (a lost
/// or stalled box), not scheduling jitter, so every device off the killed box must see none.
const DEADLINE: Duration = Duration::from_millis(750);
/// Kill to the first decision of the next box. The client fails over at once (a lost stream
/// moves to the next box of the device's order without backoff; SIGKILL closes the box's sockets,
/// so the loss is seen at once, with HTTP/2 keepalive, 1 s + 2 s, as the backstop); the fresh
/// stream's first decision then needs one window of new samples (175 at 175 Hz, 1 s, realtime),
/// plus inference and scheduling on a loaded machine: 1 s of window + 2 s of slack.
const FIRST_DECISION_BOUND: Duration = Duration::from_secs(3);

/// A shipped Zenoh config with its one endpoint (`from`) replaced by `to`.
fn shipped_zenoh(file: &str, from: &str, to: &str) -> String {
    let text = std::fs::read_to_string(deploy(file)).unwrap();
    let out = text.replace(from, to);
    assert_ne!(out, text, "{file} has no endpoint {from}");
    out
}

/// One box: the child and its addresses.
struct ServerBox {
    id: String,
    child: Guard,
    grpc: SocketAddr,
    http: SocketAddr,
    log: PathBuf,
}

/// Starts `exogate serve` as box `id`, a Zenoh client of the router at `zenoh_cfg`.
fn spawn_box(id: &str, zenoh_cfg: &Path, dir: &Path) -> (Guard, PathBuf) {
    let log = dir.join(format!("{id}.log"));
    let child = Command::new(BIN)
        .args([
            "serve",
            "--grpc-addr",
            "127.0.0.1:0",
            "--http-addr",
            "127.0.0.1:0",
            "--worker-threads",
            "2",
            "--watch-interval-s",
            "0",
            "--hold-s",
            &HOLD_S.to_string(),
            "--server-id",
            id,
            "--repository",
        ])
        .arg(repository())
        .arg("--zenoh-config")
        .arg(zenoh_cfg)
        .stdout(Stdio::piped())
        .stderr(std::fs::File::create(&log).unwrap())
        .spawn()
        .unwrap();
    (Guard(child), log)
}

/// Reads the box's printed addresses (bounded), then keeps draining its stdout.
fn addresses(child: &mut Guard, log: &Path) -> (SocketAddr, SocketAddr) {
    let out = child.0.stdout.take().unwrap();
    let (tx, rx) = std::sync::mpsc::channel();
    std::thread::spawn(move || {
        for line in BufReader::new(out).lines() {
            let Ok(line) = line else { break };
            let _ = tx.send(line);
        }
    });
    let (mut grpc, mut http) = (None, None);
    let t0 = Instant::now();
    while grpc.is_none() || http.is_none() {
        let left = Duration::from_secs(30).saturating_sub(t0.elapsed());
        let line = rx.recv_timeout(left).unwrap_or_else(|e| {
            panic!(
                "the box did not print its addresses ({e}): {}",
                std::fs::read_to_string(log).unwrap_or_default()
            )
        });
        if let Some(a) = line.strip_prefix("grpc listening on ") {
            grpc = Some(a.parse().unwrap());
        }
        if let Some(a) = line.strip_prefix("http listening on ") {
            http = Some(a.parse().unwrap());
        }
    }
    (grpc.unwrap(), http.unwrap())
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

/// `up` per scrape target (`instance` label) as Prometheus answers it now; None while it does
/// not answer yet.
async fn prom_up(prom: SocketAddr) -> Option<BTreeMap<String, String>> {
    tokio::net::TcpStream::connect(prom).await.ok()?;
    let (code, body) = http_get(prom, &format!("/api/v1/query?query={}", url_encode("up"))).await;
    if code != 200 {
        return None;
    }
    let v: Value = serde_json::from_str(&body).ok()?;
    Some(
        v["data"]["result"]
            .as_array()?
            .iter()
            .filter_map(|r| {
                Some((
                    r["metric"]["instance"].as_str()?.to_string(),
                    r["value"][1].as_str()?.to_string(),
                ))
            })
            .collect(),
    )
}

/// Polls `f` every 200 ms until it gives `Some`, at most `limit`.
async fn until<T>(what: &str, limit: Duration, mut f: impl AsyncFnMut() -> Option<T>) -> T {
    let t0 = Instant::now();
    loop {
        if let Some(x) = f().await {
            return x;
        }
        assert!(
            t0.elapsed() < limit,
            "timed out after {limit:?} waiting for {what}"
        );
        tokio::time::sleep(Duration::from_millis(200)).await;
    }
}

/// What the router's subscriber saw, per box (server id): stats samples, and per device its
/// decisions and assists.
#[derive(Debug, Default)]
struct Bus {
    stats: BTreeSet<String>,
    decisions: BTreeMap<String, BTreeMap<String, (u64, u64)>>,
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_fleet_on_three_boxes_survives_the_sigkill_of_one() {
    need("prometheus");
    let dir = tempfile::tempdir().unwrap();

    // The router, in-process: the shipped router config on a loopback port.
    let zport = free_port();
    let router_cfg = shipped_zenoh(
        "zenoh/router.json5",
        "tcp/0.0.0.0:7447",
        &format!("tcp/127.0.0.1:{zport}"),
    );
    let router = zenoh::open(zenoh::Config::from_json5(&router_cfg).unwrap())
        .await
        .unwrap();
    // Every box: the shipped fleet client config, pointed at that router.
    let box_cfg = dir.path().join("exogate-fleet.json5");
    std::fs::write(
        &box_cfg,
        shipped_zenoh(
            "zenoh/exogate-fleet.json5",
            "tcp/127.0.0.1:7447",
            &format!("tcp/127.0.0.1:{zport}"),
        ),
    )
    .unwrap();

    // One subscriber, a client of the router, on every box's keys.
    let mut sub_cfg = zenoh::Config::default();
    for (k, v) in [
        ("mode", "\"client\"".to_string()),
        ("connect/endpoints", format!("[\"tcp/127.0.0.1:{zport}\"]")),
        ("scouting/multicast/enabled", "false".to_string()),
        ("scouting/gossip/enabled", "false".to_string()),
    ] {
        sub_cfg.insert_json5(k, &v).unwrap();
    }
    let session = zenoh::open(sub_cfg).await.unwrap();
    let sub = session.declare_subscriber("exogate/**").await.unwrap();
    let bus = Arc::new(Mutex::new(Bus::default()));
    let b = bus.clone();
    let listener = tokio::spawn(async move {
        while let Ok(s) = sub.recv_async().await {
            let key: Vec<String> = s
                .key_expr()
                .as_str()
                .split('/')
                .map(str::to_owned)
                .collect();
            let mut bus = b.lock().unwrap();
            match key.as_slice() {
                [_, srv, kind] if kind == "stats" => {
                    bus.stats.insert(srv.clone());
                }
                [_, srv, kind, device] if kind == "decision" => {
                    let v: Value =
                        serde_json::from_slice(&s.payload().to_bytes()).unwrap_or(Value::Null);
                    let e = bus
                        .decisions
                        .entry(srv.clone())
                        .or_default()
                        .entry(device.clone())
                        .or_default();
                    e.0 += 1;
                    e.1 += u64::from(v["assist"] == true);
                }
                _ => {}
            }
        }
    });

    // The boxes, started together.
    let t_start = Instant::now();
    let spawned: Vec<(String, Guard, PathBuf)> = (0..BOXES)
        .map(|i| {
            let id = format!("box-{i}");
            let (child, log) = spawn_box(&id, &box_cfg, dir.path());
            (id, child, log)
        })
        .collect();
    let mut boxes: Vec<ServerBox> = spawned
        .into_iter()
        .map(|(id, mut child, log)| {
            let (grpc, http) = addresses(&mut child, &log);
            ServerBox {
                id,
                child,
                grpc,
                http,
                log,
            }
        })
        .collect();

    // Prometheus, scraping all of them every second.
    let targets: Vec<String> = boxes.iter().map(|b| format!("\"{}\"", b.http)).collect();
    let prom_cfg = format!(
        "global:\n  scrape_interval: 1s\n  evaluation_interval: 1s\nscrape_configs:\n  - job_name: exogate\n    static_configs:\n      - targets: [{}]\n",
        targets.join(", ")
    );
    let (_prom, prom) = prometheus(&prom_cfg, dir.path());

    // The fleet: enough devices that every box is some device's home (the rendezvous hash of
    // the ids over the boxes' random ports decides), realtime on the course's opening walk.
    let servers: Vec<String> = boxes.iter().map(|b| b.grpc.to_string()).collect();
    let mut cfg = FleetConfig::fleet(servers.clone(), 6, RUN);
    cfg.course = true;
    cfg.hop = HOP;
    cfg.pacing = Pacing::Realtime;
    cfg.deadline = Some(DEADLINE);
    cfg.hold_s = Some(HOLD_S);
    let endpoints = cfg.endpoints();
    let box_of = |endpoint: &str| endpoints.iter().position(|e| e == endpoint).unwrap();
    let homes = |cfg: &FleetConfig| -> Vec<usize> {
        (0..cfg.devices)
            .map(|i| box_of(&cfg.server_order(i)[0]))
            .collect()
    };
    while (0..BOXES).any(|b| !homes(&cfg).contains(&b)) {
        cfg.devices += 1;
        assert!(cfg.devices <= 30, "no 30 device ids spread over the boxes");
    }
    let home = homes(&cfg);
    // The doomed box: the one with the most home devices (the first such).
    let count = |b: usize| home.iter().filter(|&&h| h == b).count();
    let doomed = (0..BOXES).max_by_key(|&b| (count(b), BOXES - b)).unwrap();
    let doomed_id = boxes[doomed].id.clone();

    // Before the kill: every box on the bus and scraped by Prometheus (`up == 1`).
    until(
        "every box's stats on the router",
        Duration::from_secs(20),
        async || {
            let bus = bus.lock().unwrap();
            boxes
                .iter()
                .all(|b| bus.stats.contains(&b.id))
                .then_some(())
        },
    )
    .await;
    let up = until(
        "Prometheus to scrape every box",
        Duration::from_secs(40),
        async || {
            let up = prom_up(prom).await?;
            boxes
                .iter()
                .all(|b| up.get(&b.http.to_string()).is_some_and(|v| v == "1"))
                .then_some(up)
        },
    )
    .await;
    assert_eq!(up.len(), BOXES, "{up:?}");
    let t_ready = t_start.elapsed();

    // Run; once the doomed box has assisted each of its devices (all engaged), SIGKILL it.
    let run_cfg = cfg.clone();
    let fleet_task = tokio::spawn(async move {
        tokio::time::timeout(
            RUN + Duration::from_secs(30),
            fleet::run(&run_cfg, CancellationToken::new()),
        )
        .await
    });
    let doomed_devices: Vec<String> = (0..cfg.devices)
        .filter(|&i| home[i] == doomed)
        .map(fleet::device_id)
        .collect();
    until(
        "the doomed box to assist each of its devices",
        Duration::from_secs(10),
        async || {
            let bus = bus.lock().unwrap();
            let seen = bus.decisions.get(&doomed_id)?;
            doomed_devices
                .iter()
                .all(|d| seen.get(d).is_some_and(|&(_, assists)| assists > 0))
                .then_some(())
        },
    )
    .await;
    let killed_at = Instant::now();
    boxes[doomed].child.0.kill().unwrap();
    let status = boxes[doomed].child.0.wait().unwrap();
    assert!(!status.success(), "{status:?}");
    let report = fleet_task
        .await
        .unwrap()
        .expect("the fleet finishes in time")
        .expect("the fleet runs");
    let failover_log = fleet::render(&report);
    let b = report.boxes.as_ref().expect("a report of several boxes");

    // The devices of the killed box: each failed over once, to its second box, within the bound,
    // warmed up and held there before any assist.
    let moved: Vec<usize> = (0..cfg.devices).filter(|&i| home[i] == doomed).collect();
    assert!(!moved.is_empty());
    assert_eq!(b.failovers, moved.len(), "{failover_log}");
    assert_eq!(b.assists_before_warmup_after_failover, 0, "{failover_log}");
    let mut assisted_again = 0;
    for &i in &moved {
        let d = &report.per_device[i];
        let order = cfg.server_order(i);
        assert_eq!(
            d.servers.as_deref(),
            Some(&order[..2]),
            "{}: {failover_log}",
            d.id
        );
        assert!(d.error.is_none(), "{d:?}");
        let e = b
            .failover_events
            .iter()
            .find(|e| e.device == d.id)
            .unwrap_or_else(|| panic!("no failover of {}: {failover_log}", d.id));
        assert_eq!((&e.from, &e.to), (&order[0], &order[1]));
        let lost = e.lost_at.unwrap();
        assert!(
            lost >= killed_at,
            "{}: lost before the kill: {failover_log}",
            d.id
        );
        let first = e
            .first_decision_at
            .unwrap_or_else(|| panic!("{}: no decision on {}: {failover_log}", d.id, e.to));
        assert!(
            first.duration_since(killed_at) <= FIRST_DECISION_BOUND,
            "{}: {:?} from the kill to the next box's first decision (bound {FIRST_DECISION_BOUND:?}): {failover_log}",
            d.id,
            first.duration_since(killed_at)
        );
        assert!(e.warm_up_decisions > 0, "{e:?}");
        assisted_again += usize::from(e.first_assist_ms.is_some());
    }
    // The check above is not vacuous: devices assisted again on their new box.
    assert!(
        assisted_again > 0,
        "no moved device assisted again: {failover_log}"
    );

    // Every other device: undisturbed.
    for i in (0..cfg.devices).filter(|&i| home[i] != doomed) {
        let d = &report.per_device[i];
        assert_eq!(
            d.servers.as_deref(),
            Some(&endpoints[home[i]..=home[i]]),
            "{d:?}"
        );
        assert_eq!(
            (
                d.streams_opened,
                d.failovers,
                d.disconnects,
                d.watchdog_trips
            ),
            (1, Some(0), Some(0), 0),
            "{d:?}"
        );
        assert!(d.error.is_none() && d.decisions > 0, "{d:?}");
    }

    // The bus: decisions from every box, the moved devices' under their new box too.
    tokio::time::sleep(Duration::from_millis(500)).await;
    {
        let bus = bus.lock().unwrap();
        for bx in &boxes {
            let n: u64 = bus
                .decisions
                .get(&bx.id)
                .map_or(0, |d| d.values().map(|x| x.0).sum());
            assert!(n > 0, "no decision from {} on the router: {bus:?}", bx.id);
        }
        for &i in &moved {
            let id = &report.per_device[i].id;
            let to = &boxes[box_of(&cfg.server_order(i)[1])].id;
            assert!(
                bus.decisions.get(to).is_some_and(|d| d.contains_key(id)),
                "{id}'s decisions on {to} not on the router: {bus:?}"
            );
        }
    }
    // Every box decided, by the report too.
    for e in &endpoints {
        assert!(b.decisions_by_server[e] > 0, "{failover_log}");
    }
    // Prometheus sees the killed box down, the others up.
    until(
        "Prometheus to see the killed box down",
        Duration::from_secs(15),
        async || {
            let up = prom_up(prom).await?;
            boxes
                .iter()
                .enumerate()
                .all(|(k, bx)| {
                    let want = if k == doomed { "0" } else { "1" };
                    up.get(&bx.http.to_string()).is_some_and(|v| v == want)
                })
                .then_some(())
        },
    )
    .await;
    for bx in &boxes {
        let log = std::fs::read_to_string(&bx.log).unwrap_or_default();
        assert!(!log.contains("panicked"), "{}: {log}", bx.id);
    }
    eprintln!(
        "multibox: ready after {t_ready:?}, {} devices, killed {doomed_id}; whole test {:?}\n{failover_log}",
        cfg.devices,
        t_start.elapsed()
    );
    listener.abort();
    drop(session);
    drop(router);
}
