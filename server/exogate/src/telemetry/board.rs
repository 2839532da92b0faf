//! The dashboard's state: the [`Board`] (devices with their score traces, per-model one-second
//! buckets, the live primary/shadow comparisons, the latest events), which the worker writes and
//! the dashboard and the status queryable read, and the read side of it, the [`Feed`] (the board
//! plus the broadcast of [`Push`]es). Uses `keys` (a decision's JSON, the clock).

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
/// How long a device whose streams all closed stays on the dashboard.
const CLOSED_LINGER: Duration = Duration::from_secs(30);

/// One point of a device's score trace.
#[derive(Debug, Clone, Copy, Serialize)]
pub struct TracePoint {
    pub seq: u64,
    pub score: Option<f64>,
    pub filtered: Option<f64>,
    pub threshold: f64,
    pub assist: bool,
    pub torque: f64,
}

#[derive(Debug)]
pub(super) struct DeviceState {
    pub(super) model: String,
    pub(super) version: u32,
    pub(super) open: i64,
    closed_at: Option<Instant>,
    pub(super) decisions: u64,
    /// The latest decision (JSON is made only when the dashboard is sent it).
    last: Option<pb::Decision>,
    trace: VecDeque<TracePoint>,
    fresh: Vec<TracePoint>,
    dirty: bool,
}

impl DeviceState {
    fn new(model: &str, version: u32) -> Self {
        Self {
            model: model.into(),
            version,
            open: 0,
            closed_at: None,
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
        self.dirty = true;
        let p = TracePoint {
            seq: d.seq,
            score: d.score.filter(|x| x.is_finite()),
            filtered: d.filtered_score.filter(|x| x.is_finite()),
            threshold: d.threshold,
            assist: d.assist,
            torque: d.torque_scale,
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

    fn json(&self, device: &str, points: &[TracePoint], full: bool) -> Value {
        json!({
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
    pub(super) devices: BTreeMap<String, DeviceState>,
    pub(super) models: BTreeMap<(String, u32), ModelState>,
    /// Live comparisons, by (primary, shadow) as `model@version`.
    pub(super) pairs: BTreeMap<(String, String), PairState>,
    /// The latest events, oldest first (for the dashboard's snapshot).
    events: VecDeque<Value>,
}

impl Board {
    /// A board with these models (by name and version, with their architecture) and nothing else.
    pub(super) fn new(models: impl IntoIterator<Item = ((String, u32), String)>) -> Self {
        Self {
            devices: BTreeMap::new(),
            models: models
                .into_iter()
                .map(|(key, arch)| (key, ModelState::new(arch)))
                .collect(),
            pairs: BTreeMap::new(),
            events: VecDeque::new(),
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

    /// Forgets the devices whose streams all closed more than [`CLOSED_LINGER`] ago.
    pub(super) fn expire(&mut self) {
        self.devices
            .retain(|_, d| d.open > 0 || d.closed_at.is_none_or(|t| t.elapsed() < CLOSED_LINGER));
    }

    /// The devices that changed since the last call, with their new trace points (as JSON).
    pub(super) fn take_changed(&mut self) -> Vec<Value> {
        self.devices
            .iter_mut()
            .filter(|(_, d)| d.dirty)
            .map(|(id, d)| {
                d.dirty = false;
                let pts = std::mem::take(&mut d.fresh);
                d.json(id, &pts, false)
            })
            .collect()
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

    /// Everything the page needs to draw itself: devices with their full traces, model stats.
    pub fn snapshot(&self) -> Push {
        let b = lock(&self.board);
        let devices: Vec<Value> = b
            .devices
            .iter()
            .map(|(id, d)| {
                let pts: Vec<TracePoint> = d.trace.iter().copied().collect();
                d.json(id, &pts, true)
            })
            .collect();
        let models: Vec<Value> = b.models.values().map(|m| m.last_stats.clone()).collect();
        Push {
            event: "snapshot",
            data: json!({
                "server": self.server_id,
                "time_ms": unix_ms(),
                "devices": devices,
                "models": models,
                "events": b.events,
            })
            .to_string(),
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
}
