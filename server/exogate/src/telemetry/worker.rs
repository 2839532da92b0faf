//! The telemetry worker: one task that drains the handles' queue of [`Event`]s, writes the
//! [`Board`], once a second rolls the statistics (publishing them and setting
//! `exogate_ood_ratio` and `exogate_shadow_agreement_ratio`), a few times a second pushes the
//! changed devices to the dashboard, answers the status queryable, folds the other boxes'
//! samples into the board (fleet view), and hands what goes on Zenoh to the bus's publishing
//! task. Uses `config`, `keys`, `board` and `bus`.

use std::collections::BTreeMap;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use exogate_core::metrics::{Metrics, OOD_WINDOW};
use exogate_gate::stats::quantile;
use exogate_gate::sync::lock;
use exogate_proto::v1 as pb;
use serde_json::{Value, json};
use tokio::sync::{broadcast, mpsc};
use zenoh::bytes::Encoding;

use super::board::{Board, ModelState, PairBucket, PairState, Push, sorted_ms};
use super::bus::{Bus, Out, Remote, next_query, next_remote};
use super::config::{DecisionEncoding, ServerFacts};
use super::keys::{Keys, decision_json, unix_ms};

/// Window of the latency quantiles and the decision rate in the stats.
const RATE_WINDOW_S: usize = 10;

/// What the handles (`Telemetry`, `WeakTelemetry`) queue for the worker.
// Decisions are nearly every event, queued by value in a bounded channel: boxing them would add
// an allocation per decision on the stream's path.
#[allow(clippy::large_enum_variant)]
pub(super) enum Event {
    Decision(pb::Decision),
    StreamOpened {
        device: String,
        model: String,
        version: u32,
    },
    StreamClosed {
        device: String,
        model: String,
        version: u32,
    },
    /// A model lifecycle event (load, unload, refusal, default, routing) as JSON.
    Lifecycle(Value),
}

impl std::fmt::Debug for Event {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Event::Decision(d) => write!(f, "Decision({}, {})", d.device_id, d.seq),
            Event::StreamOpened { device, .. } => write!(f, "StreamOpened({device})"),
            Event::StreamClosed { device, .. } => write!(f, "StreamClosed({device})"),
            Event::Lifecycle(v) => write!(f, "Lifecycle({})", v["kind"]),
        }
    }
}

/// What one stats period's samples share.
struct Tick<'a> {
    /// Seconds of the OOD ratio's window.
    window: usize,
    now_ms: u64,
    /// Open streams per model.
    streams: &'a BTreeMap<(String, u32), i64>,
    /// The shadow comparisons of each primary (`model@version`).
    comparisons: &'a BTreeMap<String, Vec<Value>>,
}

/// How often the worker takes what is queued.
const DRAIN_PERIOD: Duration = Duration::from_millis(5);

/// The worker's state; [`Worker::run`] consumes it.
pub(super) struct Worker {
    pub(super) keys: Keys,
    pub(super) encoding: DecisionEncoding,
    pub(super) server_id: String,
    pub(super) metrics: Metrics,
    pub(super) facts: ServerFacts,
    pub(super) started: Instant,
    pub(super) started_ms: u64,
    pub(super) board: Arc<Mutex<Board>>,
    /// Open streams per model (the handles count them as they open and close).
    pub(super) streams: Arc<Mutex<BTreeMap<(String, u32), i64>>>,
    pub(super) updates: broadcast::Sender<Arc<Push>>,
    pub(super) bus: Option<Bus>,
    pub(super) published: Arc<AtomicU64>,
    /// The queue's capacity (for `status`).
    pub(super) queue: usize,
}

impl Worker {
    /// Announces the start, then serves until every handle is dropped and the queue is drained;
    /// announces the unloads and the stop and closes the bus.
    pub(super) async fn run(
        mut self,
        mut rx: mpsc::Receiver<Event>,
        stats_period: Duration,
        push_period: Duration,
    ) -> anyhow::Result<()> {
        self.announce_start().await;
        let mut stats_tick = tokio::time::interval(stats_period);
        stats_tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
        stats_tick.tick().await;
        let mut push_tick = tokio::time::interval(push_period);
        push_tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
        // The queue is drained on a tick, not per event: a decision's `try_send` then wakes no
        // one (one wake-up per tick instead of one per decision on the gate path's threads), and
        // telemetry is at most a tick late.
        let mut drain_tick = tokio::time::interval(DRAIN_PERIOD);
        drain_tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
        loop {
            tokio::select! {
                _ = drain_tick.tick() => {
                    if !self.drain(&mut rx).await {
                        break;
                    }
                }
                _ = stats_tick.tick() => self.stats().await,
                _ = push_tick.tick() => self.push(),
                Some(q) = next_query(&self.bus) => self.status(q).await,
                Some(r) = next_remote(&self.bus) => self.remote(r),
            }
        }
        self.push();
        self.announce_stop().await;
        if let Some(bus) = self.bus.take() {
            bus.close().await?;
        }
        Ok(())
    }

    /// Handles what is queued, at most a queue's worth per tick (the stats, the dashboard push
    /// and status queries are not starved by a flood); false once every handle is gone and the
    /// queue is empty.
    async fn drain(&mut self, rx: &mut mpsc::Receiver<Event>) -> bool {
        for _ in 0..self.queue.max(1) {
            match rx.try_recv() {
                Ok(ev) => self.handle(ev).await,
                Err(mpsc::error::TryRecvError::Empty) => return true,
                Err(mpsc::error::TryRecvError::Disconnected) => return false,
            }
        }
        true
    }

    /// `server_start`, then a `model_load` per loaded model and a `model_refused` per refusal.
    async fn announce_start(&mut self) {
        self.event(json!({"kind": "server_start", "grpc_addr": self.facts.grpc_addr.to_string(), "http_addr": self.facts.http_addr.to_string()}))
            .await;
        let snapshot = self.facts.registry.snapshot();
        for m in snapshot.infos() {
            self.event(json!({"kind": "model_load", "model": m.name, "version": m.version, "architecture": m.architecture, "default": m.default}))
                .await;
        }
        for r in snapshot.refused.clone() {
            self.event(
                json!({"kind": "model_refused", "path": r.path, "reason": r.reason.to_string()}),
            )
            .await;
        }
    }

    /// A `model_unload` per model still loaded, then `server_stop`.
    async fn announce_stop(&mut self) {
        for m in self.facts.registry.snapshot().infos() {
            self.event(json!({"kind": "model_unload", "model": m.name, "version": m.version}))
                .await;
        }
        self.event(json!({"kind": "server_stop"})).await;
    }

    /// Hands `out` to the publishing task, or counts it dropped when its queue is full.
    fn send_out(&self, out: Out) {
        let full = self.bus.as_ref().is_some_and(|b| !b.send(out));
        if full {
            self.metrics.telemetry_dropped.inc();
        }
    }

    /// Stamps an event with the server and the time, publishes it, keeps it for the dashboard's
    /// snapshot and pushes it to the open pages.
    async fn event(&mut self, mut ev: Value) {
        ev["server"] = self.server_id.clone().into();
        ev["time_ms"] = unix_ms().into();
        self.send_out(Out::Json {
            key: self.keys.event(),
            body: ev.to_string(),
        });
        lock(&self.board).remember(ev.clone());
        let _ = self.updates.send(Arc::new(Push {
            event: "event",
            data: ev.to_string(),
        }));
    }

    async fn handle(&mut self, ev: Event) {
        match ev {
            Event::Decision(d) => {
                self.publish_decision(&d);
                lock(&self.board).record(d);
            }
            Event::StreamOpened {
                device,
                model,
                version,
            } => {
                lock(&self.board).stream_opened(&device, &model, version);
                self.event(json!({"kind": "stream_open", "device": device, "model": model, "version": version}))
                    .await;
            }
            Event::StreamClosed {
                device,
                model,
                version,
            } => {
                let last = lock(&self.board).stream_closed(&device);
                if last {
                    self.send_out(Out::Forget(device.clone()));
                }
                self.event(json!({"kind": "stream_close", "device": device, "model": model, "version": version}))
                    .await;
            }
            Event::Lifecycle(v) => {
                self.lifecycle(&v);
                self.event(v).await;
            }
        }
    }

    /// A model load adds the model to the board; an unload removes it and its
    /// `exogate_ood_ratio` series.
    fn lifecycle(&mut self, v: &Value) {
        let (Some(model), Some(version)) = (v["model"].as_str(), v["version"].as_u64()) else {
            return;
        };
        let key = (model.to_string(), version as u32);
        if v["kind"] == "model_load" {
            let arch = v["architecture"].as_str().unwrap_or_default().to_string();
            lock(&self.board)
                .models
                .entry(key)
                .or_insert_with(|| ModelState::new(arch));
        } else if v["kind"] == "model_unload" {
            lock(&self.board).models.remove(&key);
            let _ = self
                .metrics
                .ood_ratio
                .remove_label_values(&[model, &version.to_string()]);
        }
    }

    fn publish_decision(&mut self, d: &pb::Decision) {
        if self.bus.is_none() {
            return;
        }
        let payload: Vec<u8> = match self.encoding {
            DecisionEncoding::Json => decision_json(d).to_string().into_bytes(),
            DecisionEncoding::Protobuf => prost::Message::encode_to_vec(d),
        };
        self.send_out(Out::Decision {
            device: d.device_id.clone(),
            payload,
        });
    }

    /// Once a second: rotate the buckets, update `exogate_ood_ratio`, publish the stats.
    async fn stats(&mut self) {
        let streams = lock(&self.streams).clone();
        let mut out = Vec::new();
        {
            let mut b = lock(&self.board);
            let window = OOD_WINDOW.as_secs() as usize;
            let comparisons = self.compare(&mut b.pairs, window);
            let tick = Tick {
                window,
                now_ms: unix_ms(),
                streams: &streams,
                comparisons: &comparisons,
            };
            for ((name, version), m) in b.models.iter_mut() {
                m.last_stats = self.model_stats(name, *version, m, &tick);
                out.push(m.last_stats.clone());
            }
            b.expire(Instant::now());
        }
        for s in &out {
            self.send_out(Out::Json {
                key: self.keys.stats(),
                body: s.to_string(),
            });
        }
        let _ = self.updates.send(Arc::new(Push {
            event: "stats",
            data: Value::Array(out).to_string(),
        }));
        let fleet = lock(&self.board).boxes_json(Instant::now());
        if let Some(f) = fleet {
            let _ = self.updates.send(Arc::new(Push {
                event: "fleet",
                data: f.to_string(),
            }));
        }
    }

    /// A sample of another box (fleet view) goes on the board.
    fn remote(&mut self, r: Remote) {
        let now = Instant::now();
        let mut b = lock(&self.board);
        match r {
            Remote::Decision { server, decision } => b.remote_decision(&server, decision, now),
            Remote::Stats { server, stats } => b.remote_stats(&server, stats, now),
        }
    }

    /// Rolls one model's second, sets its `exogate_ood_ratio` and returns its stats sample.
    fn model_stats(&self, name: &str, version: u32, m: &mut ModelState, tick: &Tick) -> Value {
        let window = tick.window;
        let (judged, ood) = m.roll(window);
        let v = version.to_string();
        let ratio = (judged > 0).then(|| ood as f64 / judged as f64);
        match ratio {
            Some(r) => self.metrics.ood_ratio.with_label_values(&[name, &v]).set(r),
            None => {
                let _ = self.metrics.ood_ratio.remove_label_values(&[name, &v]);
            }
        }
        let recent: Vec<_> = m.buckets.iter().rev().take(RATE_WINDOW_S).collect();
        let n_recent = recent.len().max(1) as f64;
        let rate = recent.iter().map(|k| k.decisions).sum::<u64>() as f64 / n_recent;
        let lat = sorted_ms(recent.iter().flat_map(|k| k.latencies_us.iter().copied()));
        let ms = |q: f64| quantile(&lat, q);
        let active_streams = tick
            .streams
            .get(&(name.to_string(), version))
            .copied()
            .unwrap_or(0);
        let shadows = tick
            .comparisons
            .get(&format!("{name}@{version}"))
            .cloned()
            .unwrap_or_default();
        json!({
            "server": self.server_id,
            "time_ms": tick.now_ms,
            "model": name,
            "version": version,
            "architecture": m.architecture,
            "windows_per_s": rate,
            "ood_rate": ratio,
            "ood_window_s": window,
            "judged": judged,
            "latency_ms": {"p50": ms(0.5), "p90": ms(0.9), "p99": ms(0.99), "max": lat.last()},
            "active_streams": active_streams,
            "decisions": {"assist": m.assist, "disengage": m.disengage, "by_reason": m.by_reason},
            "shadows": shadows,
        })
    }

    /// Rotates the comparison buckets and sets `exogate_shadow_agreement_ratio`; returns the
    /// comparison figures of each primary (`model@version`) for its stats.
    fn compare(
        &self,
        pairs: &mut BTreeMap<(String, String), PairState>,
        window: usize,
    ) -> BTreeMap<String, Vec<Value>> {
        let mut out: BTreeMap<String, Vec<Value>> = BTreeMap::new();
        for ((primary, shadow), p) in pairs.iter_mut() {
            p.roll(window);
            out.entry(primary.clone())
                .or_default()
                .push(self.comparison(primary, shadow, p));
        }
        out
    }

    /// One primary/shadow pair's figures over the window; sets its agreement gauge.
    fn comparison(&self, primary: &str, shadow: &str, p: &PairState) -> Value {
        let sum = |f: fn(&PairBucket) -> u64| p.buckets.iter().map(f).sum::<u64>();
        let (results, agree, judged, ood) = (
            sum(|k| k.results),
            sum(|k| k.agree),
            sum(|k| k.judged),
            sum(|k| k.ood),
        );
        let agreement = (results > 0).then(|| agree as f64 / results as f64);
        let labels = [primary, shadow];
        match agreement {
            Some(r) => self
                .metrics
                .shadow_agreement
                .with_label_values(&labels)
                .set(r),
            None => {
                let _ = self.metrics.shadow_agreement.remove_label_values(&labels);
            }
        }
        let lat = sorted_ms(
            p.buckets
                .iter()
                .rev()
                .take(RATE_WINDOW_S)
                .flat_map(|k| k.latencies_us.iter().copied()),
        );
        let ms = |q: f64| quantile(&lat, q);
        let skipped = self
            .metrics
            .shadow_skipped
            .get_metric_with_label_values(&labels)
            .map(|c| c.get())
            .unwrap_or(0);
        json!({
            "shadow": shadow,
            "agreement": agreement,
            "results": results,
            "total": p.total,
            "skipped": skipped,
            "ood_rate": (judged > 0).then(|| ood as f64 / judged as f64),
            "latency_ms": {"p50": ms(0.5), "p99": ms(0.99), "max": lat.last()},
        })
    }

    /// A few times a second: the devices that changed, with their new trace points.
    fn push(&mut self) {
        if self.updates.receiver_count() == 0 {
            // No page open: nothing is serialised for nobody (a page that opens starts from a
            // snapshot of the whole board).
            lock(&self.board).forget_changed();
            return;
        }
        let devices = lock(&self.board).take_changed();
        if devices.is_empty() {
            return;
        }
        let _ = self.updates.send(Arc::new(Push {
            event: "devices",
            data: json!({"time_ms": unix_ms(), "devices": devices}).to_string(),
        }));
    }

    async fn status(&mut self, q: zenoh::query::Query) {
        let body = self.status_json().to_string();
        if let Err(e) = q
            .reply(q.key_expr().clone(), body)
            .encoding(Encoding::APPLICATION_JSON)
            .await
        {
            tracing::warn!(%e, "answering a status query");
        }
    }

    fn status_json(&self) -> Value {
        let snapshot = self.facts.registry.snapshot();
        let b = lock(&self.board);
        let streams = lock(&self.streams);
        let devices: Vec<Value> = b
            .devices
            .iter()
            .filter(|(_, d)| d.open > 0)
            .map(|(id, d)| json!({"device": id, "model": d.model, "version": d.version, "decisions": d.decisions}))
            .collect();
        let active: i64 = streams.values().sum();
        json!({
            "server": self.server_id,
            "version": env!("CARGO_PKG_VERSION"),
            "started_ms": self.started_ms,
            "uptime_s": self.started.elapsed().as_secs_f64(),
            "grpc_addr": self.facts.grpc_addr.to_string(),
            "http_addr": self.facts.http_addr.to_string(),
            "ready": !snapshot.is_empty(),
            "models": snapshot.infos(),
            "refused": snapshot.refused,
            "routing": snapshot.groups,
            "active_streams": active,
            "devices": devices,
            "stats": b.models.values().map(|m| m.last_stats.clone()).collect::<Vec<_>>(),
            "telemetry": {
                "queue": self.queue,
                "published_decisions": self.published.load(Ordering::Relaxed),
                "dropped": self.metrics.telemetry_dropped.get(),
                "keys": {
                    "decision": format!("{}/decision/<device_id>", self.keys.prefix),
                    "stats": self.keys.stats(),
                    "event": self.keys.event(),
                    "status": self.keys.status(),
                },
            },
        })
    }
}
