//! A device given several real servers (in-process on 127.0.0.1, each on its own runtime, the
//! bundled models): it streams to its home box by the rendezvous hash; when that box dies
//! mid-stream (its runtime dropped: sockets reset, no drain, as with SIGKILL) or drains
//! (SIGTERM), it reaches the next box of its order within a bounded time, is disengaged through
//! the gap, and never assists before the new box has warmed the fresh stream up (its own warm-up
//! and hold decisions) and sent an assist. A working stream is not moved back when the home box
//! returns; the next loss sends the device home.

#![allow(clippy::unwrap_used)]

mod common;

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use common::*;
use exogate_client::{ClientConfig, Decision, GateClient, GateState, Reason, home_index};

/// How long a device may take from losing its box to the first decision of the next: the
/// failover itself is immediate (connection reset seen, fresh stream on the next box); the rest
/// is the new box filling a whole window (1 s of samples) and the scheduler of a loaded machine.
const FAILOVER_BOUND: Duration = Duration::from_secs(10);

fn runtime() -> tokio::runtime::Runtime {
    tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .unwrap()
}

/// A device id whose home box among `endpoints` is `want`.
fn device_homed_at(endpoints: &[String], want: usize) -> String {
    (0..)
        .map(|i| format!("exo-failover-{i}"))
        .find(|id| home_index(id, endpoints) == Some(want))
        .unwrap()
}

fn config(endpoints: &[String], device: &str) -> ClientConfig {
    // The timings of `client_config` (a loaded test machine), a fleet of endpoints.
    let mut cfg = client_config("127.0.0.1:1".parse().unwrap(), 35);
    cfg.endpoints = endpoints.to_vec();
    cfg.device_id = device.into();
    cfg.deadline = Some(Duration::from_millis(800));
    cfg
}

/// Reads `current()` every millisecond from a plain thread, like the control loop, and keeps
/// every assisting state with the time it was seen.
struct Monitor {
    stop: Arc<AtomicBool>,
    seen: Arc<Mutex<Vec<(Instant, GateState)>>>,
    handle: Option<std::thread::JoinHandle<()>>,
}

impl Monitor {
    fn start(client: GateClient) -> Self {
        let stop = Arc::new(AtomicBool::new(false));
        let seen = Arc::new(Mutex::new(Vec::new()));
        let (flag, out) = (stop.clone(), seen.clone());
        let handle = std::thread::spawn(move || {
            while !flag.load(Ordering::Relaxed) {
                let st = client.current();
                if st.assist {
                    out.lock().unwrap().push((Instant::now(), st));
                }
                std::thread::sleep(Duration::from_millis(1));
            }
        });
        Self {
            stop,
            seen,
            handle: Some(handle),
        }
    }

    /// The assisting states seen after `t`.
    fn assists_after(&self, t: Instant) -> Vec<(Instant, GateState)> {
        self.seen
            .lock()
            .unwrap()
            .iter()
            .filter(|(at, _)| *at > t)
            .copied()
            .collect()
    }
}

impl Drop for Monitor {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        if let Some(h) = self.handle.take() {
            let _ = h.join();
        }
    }
}

/// The server decisions from `server` up to and including its first assist.
async fn until_first_assist_from(
    rx: &mut exogate_client::Decisions,
    server: &str,
    lost_at: Instant,
) -> Vec<Decision> {
    let mut got = Vec::new();
    loop {
        let d = next_matching(rx, LONG, "a server decision from the next box", |d| {
            !d.reason.is_local()
        })
        .await;
        if &*d.server != server {
            // Decisions of the dead box that were in flight when it died.
            assert!(
                d.received_at <= lost_at + Duration::from_millis(50),
                "{d:?}"
            );
            continue;
        }
        let assist = d.assist;
        got.push(d);
        if assist {
            return got;
        }
    }
}

/// The new box warmed the fresh stream up before it assisted: its first decision is a warm-up,
/// a hold came before the assist, and nothing before the assist assisted.
fn assert_warmed_up(decisions: &[Decision]) {
    let reasons: Vec<Reason> = decisions.iter().map(|d| d.reason).collect();
    assert_eq!(reasons[0], Reason::WarmUp, "{reasons:?}");
    let (last, before) = decisions.split_last().unwrap();
    assert!(
        last.assist && last.reason == Reason::InDistribution,
        "{last:?}"
    );
    assert!(before.iter().all(|d| !d.assist), "{reasons:?}");
    assert!(
        before.iter().any(|d| d.reason == Reason::Hold),
        "no hold before the first assist: {reasons:?}"
    );
    let stream = decisions[0].stream;
    assert!(decisions.iter().all(|d| d.stream == stream));
}

#[test]
fn the_device_fails_over_when_its_box_is_killed_and_never_assists_before_the_new_boxs_warm_up() {
    let data = Arc::new(walking(90.0));
    let boxes = [GateBox::start(any_port()), GateBox::start(any_port())];
    let endpoints: Vec<String> = boxes.iter().map(GateBox::endpoint).collect();
    // A device whose home is box 1 (so the list's order is not what picks it).
    let device = device_homed_at(&endpoints, 1);
    let (home, other) = (endpoints[1].clone(), endpoints[0].clone());
    let rt = runtime();
    let client = GateClient::spawn_on(rt.handle(), config(&endpoints, &device)).unwrap();
    let mut rx = rt.block_on(async { client.decisions() });
    let monitor = Monitor::start(client.clone());
    let _pusher = Pusher::start_data(client.clone(), RATE, data);

    // On its home box, assisting (walking).
    let first = rt.block_on(next_matching(
        &mut rx,
        LONG,
        "an assist from the home box",
        |d| d.assist,
    ));
    assert_eq!(&*first.server, home);
    assert_eq!(client.server().as_deref(), Some(home.as_str()));

    // The home box dies mid-stream.
    let [b0, b1] = boxes;
    let lost_at = Instant::now();
    b1.kill();
    let lost = rt.block_on(next_matching(&mut rx, LONG, "disconnected", |d| {
        d.reason == Reason::Disconnected
    }));
    assert!(!lost.assist && lost.torque_scale == 0.0);
    assert_eq!(&*lost.server, home);
    assert!(
        lost.detail.contains(&format!("failing over to {other}")),
        "{}",
        lost.detail
    );
    assert!(!client.current().assist);

    let after = rt.block_on(until_first_assist_from(&mut rx, &other, lost_at));
    let gap = after[0].received_at.duration_since(lost_at);
    assert!(
        gap < FAILOVER_BOUND,
        "first decision of the next box {gap:?} after the loss"
    );
    assert_warmed_up(&after);
    let assist = after.last().unwrap();
    // The control loop saw no assist from the moment the client saw the loss until the new
    // box's first assist arrived, and then only that box's decisions. Before the client saw
    // it, the dead box's last decision may still have been fresh: at most a period and the
    // deadline (the watchdog's bound) after the kill.
    let early: Vec<_> = monitor
        .assists_after(lost.received_at)
        .into_iter()
        .filter(|(at, st)| *at < assist.received_at || st.seq < assist.seq)
        .collect();
    assert!(
        early.is_empty(),
        "assisted during the gap or before the warm-up: {early:?}"
    );
    let period = Duration::from_secs_f64(35.0 / RATE);
    let stale: Vec<_> = monitor
        .assists_after(lost_at + period + Duration::from_millis(800))
        .into_iter()
        .filter(|(at, _)| *at < assist.received_at)
        .collect();
    assert!(
        stale.is_empty(),
        "the dead box's decision outlived the watchdog: {stale:?}"
    );

    let route = client.route();
    assert_eq!(route.current.as_deref(), Some(other.as_str()));
    assert_eq!(route.servers, vec![home.clone(), other.clone()]);
    assert_eq!(route.failovers, 1);
    let stats = client.stats();
    assert_eq!((stats.failovers, stats.streams_opened), (1, 2), "{stats:?}");
    // Straight to the other box: one attempt on it, none on the dead one in between.
    assert_eq!(stats.connect_attempts, 2, "{stats:?}");
    eprintln!(
        "failover: first decision of the next box {gap:?} after the kill, first assist {:?} after",
        assist.received_at.duration_since(lost_at)
    );
    client.close();
    drop(monitor);
    b0.stop();
}

#[test]
fn a_drained_box_moves_its_devices_on_without_fail_back_and_the_next_loss_sends_them_home() {
    let data = Arc::new(walking(120.0));
    let mut boxes: Vec<Option<GateBox>> =
        (0..3).map(|_| Some(GateBox::start(any_port()))).collect();
    let endpoints: Vec<String> = boxes
        .iter()
        .map(|b| b.as_ref().unwrap().endpoint())
        .collect();
    let device = device_homed_at(&endpoints, 0);
    let cfg = config(&endpoints, &device);
    let order: Vec<String> = cfg.server_order().into_iter().map(str::to_owned).collect();
    let index = |e: &str| endpoints.iter().position(|x| x == e).unwrap();
    let (home, second, third) = (order[0].clone(), order[1].clone(), order[2].clone());
    assert_eq!(home, endpoints[0]);
    let rt = runtime();
    let client = GateClient::spawn_on(rt.handle(), cfg).unwrap();
    let mut rx = rt.block_on(async { client.decisions() });
    let _pusher = Pusher::start_data(client.clone(), RATE, data);
    let server_decision = |rx: &mut exogate_client::Decisions, from: &str| {
        let from = from.to_owned();
        rt.block_on(next_matching(
            rx,
            LONG,
            &format!("a decision from {from}"),
            move |d| !d.reason.is_local() && *d.server == *from,
        ))
    };
    server_decision(&mut rx, &home);

    // The home box drains (SIGTERM): its devices move to their second choice.
    let home_addr = boxes[0].as_ref().unwrap().addr;
    boxes[0].take().unwrap().stop();
    let on_second = server_decision(&mut rx, &second);
    assert_eq!(on_second.stream, 2);

    // The home box is back; the working stream stays where it is (no fail-back).
    boxes[0] = Some(GateBox::start(home_addr));
    let until = Instant::now() + Duration::from_secs(3);
    while Instant::now() < until {
        let d = server_decision(&mut rx, &second);
        assert_eq!(d.stream, 2);
    }
    assert_eq!(client.server().as_deref(), Some(second.as_str()));

    // The second box dies: the device goes home (the first of its order that it did not just
    // lose), not to its third choice.
    boxes[index(&second)].take().unwrap().kill();
    let back = server_decision(&mut rx, &home);
    assert_eq!(back.stream, 3);
    let route = client.route();
    assert_eq!(
        route.servers,
        vec![home.clone(), second.clone(), home.clone()]
    );
    assert_eq!(route.failovers, 2);
    assert!(!route.servers.contains(&third));
    client.close();
}

#[test]
fn a_home_box_that_is_down_at_start_costs_one_attempt() {
    // Box 0 is a port nothing listens on.
    let dead = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
    let dead_endpoint = format!("http://{}", dead.local_addr().unwrap());
    drop(dead);
    let live = GateBox::start(any_port());
    let endpoints = vec![dead_endpoint.clone(), live.endpoint()];
    let device = device_homed_at(&endpoints, 0);
    let rt = runtime();
    let client = GateClient::spawn_on(rt.handle(), config(&endpoints, &device)).unwrap();
    rt.block_on(async { tokio::time::timeout(LONG, client.ready()).await })
        .unwrap()
        .unwrap();
    assert_eq!(client.server(), Some(live.endpoint()));
    let stats = client.stats();
    assert_eq!(stats.connect_attempts, 2, "{stats:?}");
    // Never streamed on the dead box: it is not among the servers used, and no failover.
    assert_eq!(client.route().servers, vec![live.endpoint()]);
    assert_eq!(stats.failovers, 0);
    client.close();
}
