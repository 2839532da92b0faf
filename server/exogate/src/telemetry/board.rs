//! The dashboard's state: the [`Board`] (devices with their score traces, per-model one-second
//! buckets, the live primary/shadow comparisons, the latest events and, with the fleet view, the
//! other boxes' devices and stats), which the worker writes and the dashboard and the status
//! queryable read, and the read side of it, the [`Feed`] (the board plus the broadcast of
//! [`Push`]es). Uses `keys` (a decision's JSON, the clock).
//!
//! The fleet view's memory is bounded: at most [`FLEET_BOXES`] other boxes and [`FLEET_DEVICES`]
//! of their devices (in all) are tracked, each like a local device (a trace of [`TRACE_POINTS`]);
//! what comes from past the caps is counted (`untracked`), not kept. A remote device without a
//! decision for 5 s counts as closed, and like a closed local device it is forgotten 30 s later; a
//! box goes when it has no device left and has been silent for 30 s.
//!
//! This box's own devices are bounded too: at most [`LOCAL_DEVICES`] (past it a new device is
//! counted, `untracked_local`, not kept), and a device with an open stream that has had no
//! decision and no event for [`LOCAL_QUIET`] counts as closed: its `stream_closed` was lost (the
//! telemetry queue drops when full), since a stream that sends nothing is ended by the server's
//! idle timeout long before.

use std::collections::{BTreeMap, VecDeque};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use exogate_gate::sync::lock;
use exogate_proto::v1 as pb;
use serde::Serialize;
use serde_json::{Value, json};
use tokio::sync::broadcast;
use tokio_util::sync::CancellationToken;

use super::keys::{decision_json, reason_name, unix_ms};

/// Points of score trace kept per device for the dashboard.
pub const TRACE_POINTS: usize = 400;
/// Most trace points of one device in one dashboard push.
const PUSH_POINTS: usize = 200;
/// Latency samples kept per model per second (for the quantiles).
const LATENCY_SAMPLES_PER_S: usize = 4096;
/// Events kept for the dashboard's snapshot.
const RECENT_EVENTS: usize = 50;
/// How long a device whose streams all closed stays on the dashboard (and a silent box with no
/// device left, in the fleet view).
const CLOSED_LINGER: Duration = Duration::from_secs(30);
/// Silence after which a local device with an open stream counts as closed.
const LOCAL_QUIET: Duration = Duration::from_secs(30);
/// Most local devices on the board.
pub const LOCAL_DEVICES: usize = 8192;
/// Other boxes the fleet view tracks at most.
pub const FLEET_BOXES: usize = 64;
/// Devices of other boxes the fleet view tracks at most, over all boxes.
pub const FLEET_DEVICES: usize = 1024;
/// Models of one other box whose stats the fleet view keeps at most.
const FLEET_BOX_MODELS: usize = 64;
/// A device of another box without a decision this long counts as closed; a model of another box
/// without a stats sample this long is no longer shown.
const REMOTE_QUIET: Duration = Duration::from_secs(5);

/// One point of a device's score trace.
#[derive(Debug, Clone, Copy, Serialize)]
pub struct TracePoint {
    pub seq: u64,
    pub score: Option<f64>,
    pub filtered: Option<f64>,
    pub threshold: f64,
    pub assist: bool,
    pub torque: f64,
    /// The commanded torque, left and right (N·m), when the stream has a controller.
    pub nm: Option<[f64; 2]>,
}

#[derive(Debug)]
pub(super) struct DeviceState {
    pub(super) model: String,
    pub(super) version: u32,
    pub(super) open: i64,
    closed_at: Option<Instant>,
    /// Its latest decision or event.
    last_seen: Instant,
    pub(super) decisions: u64,
    /// The latest decision (JSON is made only when the dashboard is sent it).
    last: Option<pb::Decision>,
    trace: VecDeque<TracePoint>,
    fresh: Vec<TracePoint>,
    dirty: bool,
}

impl DeviceState {
    /// Whether the device stays on the board at `now`: streaming, or closed less than
    /// [`CLOSED_LINGER`] ago.
    fn lingers(&self, now: Instant) -> bool {
        let quiet = now.saturating_duration_since(self.last_seen);
        if self.open > 0 && quiet < LOCAL_QUIET {
            return true;
        }
        // Closed; or open but silent so long that its close was lost (closed then); or only
        // ever seen in decisions (its open was lost: closed at its latest).
        let closed_for = match (self.open > 0, self.closed_at) {
            (true, _) => quiet - LOCAL_QUIET,
            (false, Some(t)) => now.saturating_duration_since(t),
            (false, None) => quiet,
        };
        closed_for < CLOSED_LINGER
    }

    fn new(model: &str, version: u32) -> Self {
        Self {
            model: model.into(),
            version,
            open: 0,
            closed_at: None,
            last_seen: Instant::now(),
            decisions: 0,
            last: None,
            trace: VecDeque::with_capacity(TRACE_POINTS),
            fresh: Vec::new(),
            dirty: true,
        }
    }

    /// Adds `d` to the trace and to the points of the next push; it becomes the latest.
    fn record(&mut self, d: pb::Decision) {
        self.decisions += 1;
        self.last_seen = Instant::now();
        self.dirty = true;
        let p = TracePoint {
            seq: d.seq,
            score: d.score.filter(|x| x.is_finite()),
            filtered: d.filtered_score.filter(|x| x.is_finite()),
            threshold: d.threshold,
            assist: d.assist,
            torque: d.torque_scale,
            nm: d.command.as_ref().map(|c| {
                let t = |l: &Option<pb::LegCommand>| l.as_ref().map_or(0.0, |l| l.torque_nm);
                [t(&c.left), t(&c.right)]
            }),
        };
        if self.trace.len() == TRACE_POINTS {
            self.trace.pop_front();
        }
        self.trace.push_back(p);
        if self.fresh.len() == PUSH_POINTS {
            self.fresh.remove(0);
        }
        self.fresh.push(p);
        self.last = Some(d);
    }

    /// The device on box `server` as the dashboard draws it.
    fn json(&self, server: &str, device: &str, points: &[TracePoint], full: bool) -> Value {
        json!({
            "server": server,
            "device": device,
            "model": self.model,
            "version": self.version,
            "streaming": self.open > 0,
            "decisions": self.decisions,
            "last": self.last.as_ref().map(decision_json),
            "trace": points,
            "full": full,
        })
    }
}

/// Whether a decision of `reason` was judged against the threshold, and if so whether it was
/// out of distribution.
fn judged(reason: &str) -> (bool, bool) {
    let judged = matches!(reason, "in_distribution" | "out_of_distribution" | "hold");
    (judged, judged && reason == "out_of_distribution")
}

#[derive(Debug, Default, Clone)]
pub(super) struct Bucket {
    pub(super) decisions: u64,
    judged: u64,
    ood: u64,
    pub(super) latencies_us: Vec<u64>,
}

#[derive(Debug)]
pub(super) struct ModelState {
    pub(super) architecture: String,
    /// Completed one-second buckets, newest last (at most `OOD_WINDOW` of them).
    pub(super) buckets: VecDeque<Bucket>,
    current: Bucket,
    pub(super) by_reason: BTreeMap<&'static str, u64>,
    pub(super) assist: u64,
    pub(super) disengage: u64,
    pub(super) last_stats: Value,
}

impl ModelState {
    pub(super) fn new(architecture: String) -> Self {
        Self {
            architecture,
            buckets: VecDeque::new(),
            current: Bucket::default(),
            by_reason: BTreeMap::new(),
            assist: 0,
            disengage: 0,
            last_stats: Value::Null,
        }
    }

    fn record(&mut self, d: &pb::Decision, reason: &'static str) {
        let c = &mut self.current;
        c.decisions += 1;
        let (judged, ood) = judged(reason);
        c.judged += u64::from(judged);
        c.ood += u64::from(ood);
        if c.latencies_us.len() < LATENCY_SAMPLES_PER_S {
            c.latencies_us.push(d.server_latency_us);
        }
        *self.by_reason.entry(reason).or_default() += 1;
        if d.assist {
            self.assist += 1;
        } else {
            self.disengage += 1;
        }
    }

    /// Closes the current second (keeping the last `window` of them); returns the decisions
    /// judged and those out of distribution over the window.
    pub(super) fn roll(&mut self, window: usize) -> (u64, u64) {
        let done = std::mem::take(&mut self.current);
        self.buckets.push_back(done);
        while self.buckets.len() > window {
            self.buckets.pop_front();
        }
        self.buckets
            .iter()
            .fold((0, 0), |(j, o), k| (j + k.judged, o + k.ood))
    }
}

/// Sorted latencies in milliseconds from microsecond samples, for
/// [`quantile`](exogate_gate::stats::quantile) (the gate library's: numpy's default, linear
/// interpolation).
pub(super) fn sorted_ms(us: impl Iterator<Item = u64>) -> Vec<f64> {
    let mut ms: Vec<f64> = us.map(|us| us as f64 / 1000.0).collect();
    ms.sort_by(f64::total_cmp);
    ms
}

/// One second of a primary/shadow pair.
#[derive(Debug, Default, Clone)]
pub(super) struct PairBucket {
    /// Shadow results compared with the primary.
    pub(super) results: u64,
    pub(super) agree: u64,
    /// Shadow results judged against the threshold, and of those out of distribution.
    pub(super) judged: u64,
    pub(super) ood: u64,
    pub(super) latencies_us: Vec<u64>,
}

/// The live comparison of one shadow with one primary, over a sliding minute.
#[derive(Debug, Default)]
pub(super) struct PairState {
    pub(super) buckets: VecDeque<PairBucket>,
    current: PairBucket,
    pub(super) total: u64,
}

impl PairState {
    fn record(&mut self, sh: &pb::ShadowResult) {
        let c = &mut self.current;
        c.results += 1;
        self.total += 1;
        if sh.agrees_with_primary {
            c.agree += 1;
        }
        let (judged, ood) = judged(reason_name(sh.reason));
        c.judged += u64::from(judged);
        c.ood += u64::from(ood);
        if c.latencies_us.len() < LATENCY_SAMPLES_PER_S {
            c.latencies_us.push(sh.latency_us);
        }
    }

    /// Closes the current second, keeping the last `window` of them.
    pub(super) fn roll(&mut self, window: usize) {
        let done = std::mem::take(&mut self.current);
        self.buckets.push_back(done);
        while self.buckets.len() > window {
            self.buckets.pop_front();
        }
    }
}

/// What the dashboard and the status queryable read; the worker writes it.
#[derive(Debug)]
pub struct Board {
    /// This box's server id.
    server: String,
    pub(super) devices: BTreeMap<String, DeviceState>,
    pub(super) models: BTreeMap<(String, u32), ModelState>,
    /// Live comparisons, by (primary, shadow) as `model@version`.
    pub(super) pairs: BTreeMap<(String, String), PairState>,
    /// The latest events, oldest first (for the dashboard's snapshot).
    events: VecDeque<Value>,
    /// The other boxes, with the fleet view on.
    fleet: Option<Fleet>,
    /// Local devices past [`LOCAL_DEVICES`] (not kept).
    untracked_local: u64,
}

impl Board {
    /// The board of box `server` with these models (by name and version, with their
    /// architecture) and nothing else; with `fleet`, it tracks the other boxes too.
    pub(super) fn new(
        server: &str,
        models: impl IntoIterator<Item = ((String, u32), String)>,
        fleet: bool,
    ) -> Self {
        Self {
            server: server.to_string(),
            fleet: fleet.then(Fleet::default),
            devices: BTreeMap::new(),
            models: models
                .into_iter()
                .map(|(key, arch)| (key, ModelState::new(arch)))
                .collect(),
            pairs: BTreeMap::new(),
            events: VecDeque::new(),
            untracked_local: 0,
        }
    }

    /// Folds one decision into the board: its model's bucket, its shadows' comparisons, its
    /// device's trace.
    pub(super) fn record(&mut self, d: pb::Decision) {
        let reason = reason_name(d.reason);
        if !d.shadows.is_empty() {
            let primary = format!("{}@{}", d.model, d.version);
            for sh in &d.shadows {
                self.pairs
                    .entry((primary.clone(), format!("{}@{}", sh.model, sh.version)))
                    .or_default()
                    .record(sh);
            }
        }
        let Some(m) = self.model_mut(&d.model, d.version) else {
            return;
        };
        m.record(&d, reason);
        let Some(dev) = self.device_mut(&d.device_id, &d.model, d.version) else {
            return;
        };
        dev.record(d);
    }

    /// The model's state, added if new. Per decision: looks up without allocating keys (a
    /// handful of models, many devices).
    fn model_mut(&mut self, model: &str, version: u32) -> Option<&mut ModelState> {
        if !self
            .models
            .keys()
            .any(|(n, v)| *n == model && *v == version)
        {
            self.models
                .insert((model.to_string(), version), ModelState::new(String::new()));
        }
        self.models
            .iter_mut()
            .find(|((n, v), _)| *n == model && *v == version)
            .map(|(_, m)| m)
    }

    /// The device's state, added (on `model` v`version`) if new.
    fn device_mut(&mut self, device: &str, model: &str, version: u32) -> Option<&mut DeviceState> {
        if !self.devices.contains_key(device) {
            if self.devices.len() >= LOCAL_DEVICES {
                self.untracked_local += 1;
                crate::logs::refusal(
                    "board_devices",
                    format_args!(
                        "dashboard board full ({LOCAL_DEVICES} devices): device {device:?} is not shown"
                    ),
                );
                return None;
            }
            self.devices
                .insert(device.to_string(), DeviceState::new(model, version));
        }
        self.devices.get_mut(device)
    }

    /// A stream of `device` opened on `model` v`version`.
    pub(super) fn stream_opened(&mut self, device: &str, model: &str, version: u32) {
        let Some(dev) = self.device_mut(device, model, version) else {
            return;
        };
        dev.model = model.to_string();
        dev.version = version;
        dev.open += 1;
        dev.closed_at = None;
        dev.last_seen = Instant::now();
        dev.dirty = true;
    }

    /// A stream of `device` closed; true when it was its last (or the device is unknown).
    pub(super) fn stream_closed(&mut self, device: &str) -> bool {
        match self.devices.get_mut(device) {
            Some(dev) => {
                dev.open -= 1;
                dev.dirty = true;
                if dev.open <= 0 {
                    dev.closed_at = Some(Instant::now());
                    true
                } else {
                    false
                }
            }
            None => true,
        }
    }

    /// Keeps `ev` among the latest events.
    pub(super) fn remember(&mut self, ev: Value) {
        if self.events.len() == RECENT_EVENTS {
            self.events.pop_front();
        }
        self.events.push_back(ev);
    }

    /// Forgets the devices whose streams all closed more than [`CLOSED_LINGER`] ago (and, in the
    /// fleet view, closes the other boxes' silent devices and forgets the silent boxes).
    pub(super) fn expire(&mut self, now: Instant) {
        self.devices.retain(|_, d| d.lingers(now));
        if let Some(f) = &mut self.fleet {
            f.expire(now);
        }
    }

    /// The devices that changed since the last call, with their new trace points (as JSON).
    pub(super) fn take_changed(&mut self) -> Vec<Value> {
        let mut out: Vec<Value> = take_changed(&self.server, self.devices.iter_mut());
        if let Some(f) = &mut self.fleet {
            for (server, b) in f.boxes.iter_mut() {
                out.extend(take_changed(
                    server,
                    b.devices.iter_mut().map(|(id, d)| (id, &mut d.state)),
                ));
            }
        }
        out
    }

    /// Marks every device unchanged and drops the points of the next push, unserialised: with
    /// no page open nobody would receive them, and a page that opens gets the whole board (its
    /// snapshot) first.
    pub(super) fn forget_changed(&mut self) {
        let mut forget = |d: &mut DeviceState| {
            d.dirty = false;
            d.fresh.clear();
        };
        self.devices.values_mut().for_each(&mut forget);
        if let Some(f) = &mut self.fleet {
            for b in f.boxes.values_mut() {
                b.devices.values_mut().for_each(|d| forget(&mut d.state));
            }
        }
    }

    /// A decision `server` (another box) published, for the fleet view.
    pub(super) fn remote_decision(&mut self, server: &str, d: pb::Decision, now: Instant) {
        if let Some(f) = &mut self.fleet {
            f.decision(server, d, now);
        }
    }

    /// A stats sample `server` (another box) published, for the fleet view.
    pub(super) fn remote_stats(&mut self, server: &str, stats: Value, now: Instant) {
        if let Some(f) = &mut self.fleet {
            f.stats(server, stats, now);
        }
    }

    /// Every box (this one first) with its device counts and model stats, and what the caps
    /// left out; `None` without the fleet view.
    pub(super) fn boxes_json(&self, now: Instant) -> Option<Value> {
        let f = self.fleet.as_ref()?;
        let streaming = self.devices.values().filter(|d| d.open > 0).count();
        let mut boxes = vec![json!({
            "server": self.server,
            "local": true,
            "heard_ms_ago": 0,
            "devices": self.devices.len(),
            "streaming": streaming,
            "models": self.models.values().map(|m| &m.last_stats).filter(|s| !s.is_null()).collect::<Vec<_>>(),
        })];
        boxes.extend(f.boxes.iter().map(|(server, b)| b.json(server, now)));
        Some(json!({
            "boxes": boxes,
            "untracked": f.untracked,
            "untracked_local": self.untracked_local,
            "limits": {"boxes": FLEET_BOXES, "devices": FLEET_DEVICES, "local_devices": LOCAL_DEVICES},
        }))
    }

    /// Everything the page needs to draw itself: every device (this box's and, in the fleet
    /// view, the others') with its full trace, the model stats, the latest events, the boxes.
    fn snapshot_json(&self, now: Instant) -> Value {
        let full = |server: &str, id: &str, d: &DeviceState| {
            let pts: Vec<TracePoint> = d.trace.iter().copied().collect();
            d.json(server, id, &pts, true)
        };
        let mut devices: Vec<Value> = self
            .devices
            .iter()
            .map(|(id, d)| full(&self.server, id, d))
            .collect();
        if let Some(f) = &self.fleet {
            for (server, b) in &f.boxes {
                devices.extend(b.devices.iter().map(|(id, d)| full(server, id, &d.state)));
            }
        }
        let models: Vec<Value> = self.models.values().map(|m| m.last_stats.clone()).collect();
        json!({
            "server": self.server,
            "time_ms": unix_ms(),
            "devices": devices,
            "models": models,
            "events": self.events,
            "fleet": self.boxes_json(now),
        })
    }
}

/// The changed ones of `devices` (on box `server`), with their new trace points.
fn take_changed<'a>(
    server: &str,
    devices: impl Iterator<Item = (&'a String, &'a mut DeviceState)>,
) -> Vec<Value> {
    devices
        .filter(|(_, d)| d.dirty)
        .map(|(id, d)| {
            d.dirty = false;
            let pts = std::mem::take(&mut d.fresh);
            d.json(server, id, &pts, false)
        })
        .collect()
}

/// The other boxes on the bus (the fleet view), within the caps.
#[derive(Debug, Default)]
struct Fleet {
    boxes: BTreeMap<String, RemoteBox>,
    /// Devices tracked, over all boxes.
    devices: usize,
    /// Samples from boxes, devices or models past the caps (not kept).
    untracked: u64,
}

#[derive(Debug)]
struct RemoteBox {
    /// When its last sample came.
    heard: Instant,
    /// The last stats sample of each of its models, and when it came.
    stats: BTreeMap<(String, u64), (Value, Instant)>,
    devices: BTreeMap<String, RemoteDevice>,
}

#[derive(Debug)]
struct RemoteDevice {
    state: DeviceState,
    /// When its last decision came.
    heard: Instant,
}

impl Fleet {
    /// The box `server`, added if new and the cap allows; `None` (counted) past the cap.
    fn box_mut(&mut self, server: &str, now: Instant) -> Option<&mut RemoteBox> {
        if !self.boxes.contains_key(server) {
            if self.boxes.len() >= FLEET_BOXES {
                self.refuse(server, "boxes");
                return None;
            }
            self.boxes.insert(
                server.to_string(),
                RemoteBox {
                    heard: now,
                    stats: BTreeMap::new(),
                    devices: BTreeMap::new(),
                },
            );
        }
        let b = self.boxes.get_mut(server)?;
        b.heard = now;
        Some(b)
    }

    fn refuse(&mut self, server: &str, cap: &str) {
        if self.untracked == 0 {
            tracing::warn!(%server, cap, boxes = FLEET_BOXES, devices = FLEET_DEVICES, models = FLEET_BOX_MODELS, "dashboard fleet view full: samples past the cap are not shown");
        }
        self.untracked += 1;
    }

    fn decision(&mut self, server: &str, d: pb::Decision, now: Instant) {
        let known = self
            .boxes
            .get(server)
            .is_some_and(|b| b.devices.contains_key(&d.device_id));
        if !known && self.devices >= FLEET_DEVICES {
            self.refuse(server, "devices");
            return;
        }
        let Some(b) = self.box_mut(server, now) else {
            return;
        };
        let dev = b
            .devices
            .entry(d.device_id.clone())
            .or_insert_with(|| RemoteDevice {
                state: DeviceState::new(&d.model, d.version),
                heard: now,
            });
        dev.heard = now;
        let s = &mut dev.state;
        s.model.clone_from(&d.model);
        s.version = d.version;
        s.open = 1;
        s.closed_at = None;
        s.record(d);
        if !known {
            self.devices += 1;
        }
    }

    fn stats(&mut self, server: &str, stats: Value, now: Instant) {
        let (Some(model), Some(version)) = (stats["model"].as_str(), stats["version"].as_u64())
        else {
            return;
        };
        let key = (model.to_string(), version);
        let Some(b) = self.box_mut(server, now) else {
            return;
        };
        if !b.stats.contains_key(&key) && b.stats.len() >= FLEET_BOX_MODELS {
            self.refuse(server, "models");
            return;
        }
        b.stats.insert(key, (stats, now));
    }

    fn expire(&mut self, now: Instant) {
        for b in self.boxes.values_mut() {
            for d in b.devices.values_mut() {
                let s = &mut d.state;
                if s.open > 0 && now.saturating_duration_since(d.heard) >= REMOTE_QUIET {
                    s.open = 0;
                    // Closed when it fell silent, whenever this pass notices.
                    s.closed_at = Some(d.heard + REMOTE_QUIET);
                    s.dirty = true;
                }
            }
            b.devices.retain(|_, d| d.state.lingers(now));
            b.stats
                .retain(|_, (_, t)| now.saturating_duration_since(*t) < REMOTE_QUIET);
        }
        self.boxes.retain(|_, b| {
            !b.devices.is_empty() || now.saturating_duration_since(b.heard) < CLOSED_LINGER
        });
        self.devices = self.boxes.values().map(|b| b.devices.len()).sum();
    }
}

impl RemoteBox {
    fn json(&self, server: &str, now: Instant) -> Value {
        let streaming = self.devices.values().filter(|d| d.state.open > 0).count();
        json!({
            "server": server,
            "local": false,
            "heard_ms_ago": now.saturating_duration_since(self.heard).as_millis() as u64,
            "devices": self.devices.len(),
            "streaming": streaming,
            "models": self.stats.values().map(|(s, _)| s).collect::<Vec<_>>(),
        })
    }
}

/// The read side for the dashboard: the current board and the stream of pushes.
#[derive(Debug, Clone)]
pub struct Feed {
    pub server_id: String,
    board: Arc<Mutex<Board>>,
    updates: broadcast::Sender<Arc<Push>>,
    pub shutdown: CancellationToken,
}

/// One dashboard push: an SSE event name and its JSON data.
#[derive(Debug)]
pub struct Push {
    pub event: &'static str,
    pub data: String,
}

impl Feed {
    pub(super) fn new(
        server_id: String,
        board: Arc<Mutex<Board>>,
        updates: broadcast::Sender<Arc<Push>>,
        shutdown: CancellationToken,
    ) -> Self {
        Self {
            server_id,
            board,
            updates,
            shutdown,
        }
    }

    /// Subscribes to the pushes; call before [`Feed::snapshot`] so nothing falls in between.
    pub fn subscribe(&self) -> broadcast::Receiver<Arc<Push>> {
        self.updates.subscribe()
    }

    /// Everything the page needs to draw itself: devices with their full traces, model stats,
    /// the latest events and, in the fleet view, the boxes.
    pub fn snapshot(&self) -> Push {
        Push {
            event: "snapshot",
            data: lock(&self.board).snapshot_json(Instant::now()).to_string(),
        }
    }
}

#[cfg(test)]
mod tests {
    use exogate_gate::stats::quantile;

    use super::*;

    #[test]
    fn latency_quantiles_are_the_gate_librarys() {
        let lat = sorted_ms((1..=100).rev().map(|ms| ms * 1000));
        assert_eq!(quantile(&lat, 0.5), Some(50.5));
        assert_eq!(quantile(&lat, 0.99), Some(99.01));
        assert_eq!(lat.last(), Some(&100.0));
        assert_eq!(quantile(&sorted_ms(std::iter::empty()), 0.5), None);
    }

    fn decision(device: &str, seq: u64) -> pb::Decision {
        pb::Decision {
            seq,
            device_id: device.into(),
            model: "m".into(),
            version: 1,
            threshold: 1.0,
            assist: true,
            torque_scale: 1.0,
            ..Default::default()
        }
    }

    /// (server, device, streaming) of every device in the snapshot.
    fn shown(b: &Board, now: Instant) -> Vec<(String, String, bool)> {
        let snap = b.snapshot_json(now);
        snap["devices"]
            .as_array()
            .into_iter()
            .flatten()
            .map(|d| {
                (
                    d["server"].as_str().unwrap_or_default().to_string(),
                    d["device"].as_str().unwrap_or_default().to_string(),
                    d["streaming"].as_bool().unwrap_or_default(),
                )
            })
            .collect()
    }

    #[test]
    fn a_local_device_whose_close_was_lost_goes_and_the_local_view_is_bounded() {
        let t0 = Instant::now();
        let mut b = Board::new("box-a", [], false);
        b.stream_opened("exo-lost", "m", 1);
        b.record(decision("exo-lost", 1));
        b.stream_opened("exo-live", "m", 1);
        // exo-lost's stream_closed never comes; exo-live keeps deciding.
        b.expire(t0 + LOCAL_QUIET - Duration::from_secs(1));
        assert_eq!(
            shown(&b, t0).len(),
            2,
            "silent less than the quiet period: still shown"
        );
        b.devices.get_mut("exo-live").expect("shown").last_seen = t0 + LOCAL_QUIET + CLOSED_LINGER;
        b.expire(t0 + LOCAL_QUIET + CLOSED_LINGER + Duration::from_secs(1));
        let left: Vec<String> = shown(&b, t0).into_iter().map(|(_, d, _)| d).collect();
        assert_eq!(
            left,
            ["exo-live"],
            "the phantom is forgotten like a closed device"
        );
        // The local view is bounded.
        for k in 0..LOCAL_DEVICES + 10 {
            b.stream_opened(&format!("d-{k}"), "m", 1);
        }
        assert_eq!(b.devices.len(), LOCAL_DEVICES);
        assert_eq!(b.untracked_local, 11);
    }

    #[test]
    fn the_fleet_view_shows_every_boxs_devices_and_expires_silent_ones() {
        let t0 = Instant::now();
        let mut b = Board::new("box-a", [], true);
        b.stream_opened("exo-1", "m", 1);
        b.record(decision("exo-1", 1));
        // The same device id on another box is another device.
        b.remote_decision("box-b", decision("exo-1", 7), t0);
        b.remote_decision("box-b", decision("exo-2", 3), t0);
        b.remote_stats(
            "box-b",
            json!({"model": "m", "version": 1, "windows_per_s": 5.0}),
            t0,
        );
        let s = |a: &str, d: &str, on| (a.to_string(), d.to_string(), on);
        assert_eq!(
            shown(&b, t0),
            [
                s("box-a", "exo-1", true),
                s("box-b", "exo-1", true),
                s("box-b", "exo-2", true)
            ]
        );
        let boxes = b.boxes_json(t0).expect("fleet view");
        assert_eq!(boxes["boxes"][0]["server"], "box-a");
        assert_eq!(boxes["boxes"][0]["local"], true);
        assert_eq!(boxes["boxes"][1]["server"], "box-b");
        assert_eq!(boxes["boxes"][1]["devices"], 2);
        assert_eq!(boxes["boxes"][1]["models"][0]["windows_per_s"], 5.0);
        // The pushes carry the box of each changed device.
        let changed = b.take_changed();
        assert_eq!(changed.len(), 3);
        assert!(
            changed
                .iter()
                .all(|d| d["full"] == false && d["trace"].as_array().is_some_and(|t| t.len() == 1))
        );

        // exo-2 goes on; exo-1 of box-b falls silent: closed after 5 s, gone 30 s later.
        let t1 = t0 + REMOTE_QUIET;
        b.remote_decision("box-b", decision("exo-2", 4), t1 - Duration::from_millis(1));
        b.expire(t1);
        assert_eq!(
            shown(&b, t1),
            [
                s("box-a", "exo-1", true),
                s("box-b", "exo-1", false),
                s("box-b", "exo-2", true)
            ]
        );
        assert!(
            b.boxes_json(t1).expect("fleet")["boxes"][1]["models"]
                .as_array()
                .is_some_and(|m| m.is_empty()),
            "stale stats go"
        );
        let t2 = t1 + CLOSED_LINGER;
        b.expire(t2);
        // exo-2 stopped at t1 too: closed at t2, still shown; exo-1 of box-b is gone.
        assert_eq!(
            shown(&b, t2),
            [s("box-a", "exo-1", true), s("box-b", "exo-2", false)]
        );
        // This box's exo-1 keeps deciding all along (as of the clock of the test).
        b.devices.get_mut("exo-1").expect("local").last_seen = t2 + CLOSED_LINGER;
        b.expire(t2 + CLOSED_LINGER);
        assert_eq!(shown(&b, t2 + CLOSED_LINGER), [s("box-a", "exo-1", true)]);
        // The box itself goes once it has no device and has been silent.
        assert_eq!(
            b.boxes_json(t2 + CLOSED_LINGER).expect("fleet")["boxes"]
                .as_array()
                .map(Vec::len),
            Some(1)
        );
    }

    #[test]
    fn changes_forgotten_while_no_page_is_open_are_not_pushed_later_but_stay_in_the_snapshot() {
        let t0 = Instant::now();
        let mut b = Board::new("box-a", [], true);
        b.stream_opened("exo-1", "m", 1);
        b.record(decision("exo-1", 1));
        b.remote_decision("box-b", decision("exo-2", 3), t0);
        b.forget_changed();
        assert!(b.take_changed().is_empty(), "nothing left to push");
        // The board itself keeps every point: the snapshot a new page starts from has them.
        let snap = b.snapshot_json(t0);
        let traces: Vec<usize> = snap["devices"]
            .as_array()
            .into_iter()
            .flatten()
            .map(|d| d["trace"].as_array().map_or(0, Vec::len))
            .collect();
        assert_eq!(traces, [1, 1]);
        // What changes after it is pushed as before, without the forgotten points.
        b.record(decision("exo-1", 2));
        let changed = b.take_changed();
        assert_eq!(changed.len(), 1);
        assert_eq!(changed[0]["device"], "exo-1");
        assert_eq!(changed[0]["trace"].as_array().map(Vec::len), Some(1));
        assert_eq!(changed[0]["trace"][0]["seq"], 2);
    }

    #[test]
    fn the_fleet_view_is_bounded() {
        let t0 = Instant::now();
        let mut b = Board::new("box-a", [], true);
        for i in 0..FLEET_DEVICES + 10 {
            b.remote_decision(
                &format!("box-{}", i % 8),
                decision(&format!("exo-{i}"), 1),
                t0,
            );
        }
        let f = b.fleet.as_ref().expect("fleet view");
        assert_eq!(f.devices, FLEET_DEVICES);
        assert_eq!(
            f.boxes.values().map(|b| b.devices.len()).sum::<usize>(),
            FLEET_DEVICES
        );
        assert_eq!(f.untracked, 10);
        // A tracked device goes on; a new box past the cap is not taken.
        b.remote_decision("box-0", decision("exo-0", 2), t0);
        for i in 0..FLEET_BOXES + 5 {
            b.remote_stats(
                &format!("stats-only-{i}"),
                json!({"model": "m", "version": 1}),
                t0,
            );
        }
        let f = b.fleet.as_ref().expect("fleet view");
        assert_eq!(f.boxes.len(), FLEET_BOXES);
        assert_eq!(f.untracked, 10 + 8 + 5);
        assert_eq!(f.boxes["box-0"].devices["exo-0"].state.decisions, 2);
        // Once they expire, room is made again.
        b.expire(t0 + REMOTE_QUIET + CLOSED_LINGER);
        let f = b.fleet.as_ref().expect("fleet view");
        assert_eq!((f.devices, f.boxes.len()), (0, 0));
        b.remote_decision(
            "box-new",
            decision("exo-new", 1),
            t0 + REMOTE_QUIET + CLOSED_LINGER,
        );
        assert_eq!(b.fleet.as_ref().map(|f| f.devices), Some(1));
    }

    #[test]
    fn without_the_fleet_view_other_boxes_are_ignored() {
        let t0 = Instant::now();
        let mut b = Board::new("box-a", [], false);
        b.remote_decision("box-b", decision("exo-1", 1), t0);
        b.remote_stats("box-b", json!({"model": "m", "version": 1}), t0);
        assert!(shown(&b, t0).is_empty());
        assert!(b.boxes_json(t0).is_none());
        assert!(b.snapshot_json(t0)["fleet"].is_null());
    }
}
