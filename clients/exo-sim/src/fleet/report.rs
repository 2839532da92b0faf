//! The fleet report: every recorded decision against the ground truth, and the figures of the
//! paper's online evaluation computed with the gate library's metric functions.
//!
//! Conventions (those of `exogate eval`, `server/exogate/src/eval.rs`):
//! - a window's label is the `ood` label of its last sample (`seq`); OOD is the positive class;
//! - warm-up decisions are left out, and so are the client's own (local) decisions and the
//!   server's draining notice, which decide no window;
//! - the verdict is the estimator's: predicted OOD when the filtered score exceeds the threshold
//!   (before hold and ramp); a window the server disengaged without a score (sensor fault,
//!   invalid input, missed deadline, model error) counts as predicted OOD with p = 1 and ranks
//!   above every score;
//! - AUROC ranks windows by the filtered score;
//! - metrics per device (one device = one subject), then mean and population std across devices
//!   (`mean_std`), as the paper's "mean +- std across subjects"; the pooled figures are in the
//!   JSON too;
//! - transition regions: windows whose last sample lies within 0.5 s of a labelled ID/OOD change;
//!   the rest is steady state; "no stairs" leaves out the stairs group.

use std::collections::BTreeMap;
use std::time::{Duration, Instant};

use exogate_client::{Decision, Reason};
use exogate_gate::metrics::{BinaryMetrics, MeanStd, auroc, binary_metrics, mean_std};
use serde::Serialize;

use super::groups::Group;
use super::{DeviceRun, FleetConfig, Pacing, TRANSITION_HALF_S, WINDOW};
use crate::faults::{FaultKind, StreamFault};

/// One recorded server decision with its ground truth.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Record {
    /// Index of the device in the fleet.
    pub device: usize,
    pub model: String,
    pub version: u32,
    pub seq: u64,
    #[serde(serialize_with = "reason_str")]
    pub reason: Reason,
    pub assist: bool,
    pub torque_scale: f64,
    pub score: Option<f64>,
    pub filtered_score: Option<f64>,
    pub p_ood: Option<f64>,
    pub threshold: f64,
    /// Ground truth: the `ood` label of sample `seq`.
    pub label: bool,
    pub activity: String,
    pub group: Group,
    /// Within 0.5 s of a labelled ID/OOD change.
    pub transition: bool,
    /// Client send of the frame holding sample `seq` to decision received.
    pub latency: Option<Duration>,
    pub server_latency: Duration,
    /// The fault whose samples the window overlaps, if any.
    #[serde(serialize_with = "fault_str")]
    pub fault: Option<FaultKind>,
    /// Whether the gate's input checks must refuse this window (see [`FaultKindReport`]).
    pub fault_required: bool,
}

fn reason_str<S: serde::Serializer>(r: &Reason, s: S) -> Result<S::Ok, S::Error> {
    s.serialize_str(r.as_str())
}

fn fault_str<S: serde::Serializer>(f: &Option<FaultKind>, s: S) -> Result<S::Ok, S::Error> {
    match f {
        Some(k) => s.serialize_str(k.name()),
        None => s.serialize_none(),
    }
}

/// The estimator's verdict on one window.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Verdict {
    /// Predicted OOD.
    pub pred: bool,
    /// p(OOD) for ECE and Brier.
    pub p: f64,
    /// Ranking score for AUROC.
    pub rank: f64,
}

/// The verdict of a decision, `None` when it decides no window (warm-up, local, draining).
pub fn verdict(r: &Record) -> Option<Verdict> {
    match r.reason {
        Reason::WarmUp | Reason::Draining => None,
        reason if reason.is_local() => None,
        Reason::InDistribution | Reason::OutOfDistribution | Reason::Hold => {
            let f = r.filtered_score?;
            let pred = f > r.threshold;
            Some(Verdict {
                pred,
                p: r.p_ood.unwrap_or(if pred { 1.0 } else { 0.0 }),
                rank: f,
            })
        }
        // Disengaged without a verdict of the estimator.
        _ => Some(Verdict {
            pred: true,
            p: 1.0,
            rank: f64::INFINITY,
        }),
    }
}

/// One primary/shadow pair of a routing group, measured on the same windows against the ground
/// truth (the windows where both gave a verdict).
#[derive(Debug, Clone, Serialize)]
pub struct AbReport {
    /// `model@version`.
    pub primary: String,
    pub shadow: String,
    pub windows: usize,
    pub positives: usize,
    /// Share of these windows where the shadow's would-assist equals the primary's assist.
    pub agreement: f64,
    pub primary_ood_rate: f64,
    pub shadow_ood_rate: f64,
    pub primary_metrics: BinaryMetrics,
    pub shadow_metrics: BinaryMetrics,
    /// Window complete to shadow result (server side), ms.
    pub shadow_latency_p50_ms: f64,
    pub shadow_latency_p99_ms: f64,
}

/// Mean +- std across devices of each metric.
#[derive(Debug, Clone, Serialize)]
pub struct Summary {
    pub accuracy: MeanStd,
    pub precision: MeanStd,
    pub recall: MeanStd,
    pub f1: MeanStd,
    pub j: MeanStd,
    pub auroc: MeanStd,
    pub ece: MeanStd,
    pub brier: MeanStd,
}

/// One row of Table II.
#[derive(Debug, Clone, Serialize)]
pub struct SetReport {
    pub name: &'static str,
    pub title: &'static str,
    pub windows: usize,
    pub positives: usize,
    /// Devices with at least one window in the set.
    pub devices: usize,
    pub summary: Summary,
    /// Every window of the set pooled over the devices.
    pub pooled: BinaryMetrics,
    /// Per device (by fleet index), the devices with windows in the set.
    pub per_device: BTreeMap<usize, BinaryMetrics>,
}

/// One row of Table III.
#[derive(Debug, Clone, Serialize)]
pub struct GroupReport {
    pub group: Group,
    pub title: &'static str,
    pub windows: usize,
    /// Windows labelled OOD.
    pub ood: usize,
    /// Accuracy per device, mean +- std across devices.
    pub accuracy: MeanStd,
    pub pooled_accuracy: f64,
}

/// Latency and deadline figures.
#[derive(Debug, Clone, Default, Serialize)]
pub struct LatencyReport {
    /// Server decisions with a known send time.
    pub decisions: usize,
    pub p50_ms: f64,
    pub p90_ms: f64,
    pub p99_ms: f64,
    pub max_ms: f64,
    pub mean_ms: f64,
    /// The server's own window-complete-to-decision-sent latency.
    pub server_p50_ms: f64,
    pub server_p99_ms: f64,
    pub server_max_ms: f64,
    /// The client watchdog deadline in effect, ms.
    pub deadline_ms: f64,
    /// Decisions the server disengaged with reason deadline.
    pub server_deadline: u64,
    /// Disengagements of the client watchdog (decision overdue).
    pub watchdog: u64,
    /// Decisions received later than the client deadline after their window's last sample was
    /// sent.
    pub late: u64,
}

/// One model's figures.
#[derive(Debug, Clone, Serialize)]
pub struct ModelReport {
    pub model: String,
    pub version: u32,
    pub threshold: f64,
    pub devices: usize,
    /// Windows with a verdict.
    pub windows: usize,
    pub ood_fraction: f64,
    /// Table II: transition / steady state (all, no stairs), all actions (all, no stairs).
    pub sets: Vec<SetReport>,
    /// Table III: accuracy per activity group.
    pub groups: Vec<GroupReport>,
    pub latency: LatencyReport,
    /// Server decisions by reason.
    pub reasons: BTreeMap<String, u64>,
    /// Decisions left out: warm-up, draining.
    pub excluded: u64,
}

/// How the windows of one fault kind were answered.
///
/// Required windows are those the gate's input checks must refuse (`server/gate/src/window.rs`):
/// for a gap, the windows spanning the missing samples; for NaN dropouts, the windows holding a NaN;
/// for saturation, the windows holding a value at a rail; for a frozen or zero channel, the
/// windows wholly inside the fault (the channel constant over the window). Other windows
/// overlapping the fault (a window partly frozen, spikes, which stay inside the valid range) are
/// counted apart: the gate may or may not call them OOD.
#[derive(Debug, Clone, Default, Serialize)]
pub struct FaultKindReport {
    pub kind: String,
    /// Faults of this kind that began while streaming.
    pub injected: usize,
    pub required_windows: u64,
    pub required_disengaged: u64,
    /// Server reasons of the required windows.
    pub reasons: BTreeMap<String, u64>,
    pub overlapping_windows: u64,
    pub overlapping_disengaged: u64,
}

/// Per-device summary.
#[derive(Debug, Clone, Serialize)]
pub struct DeviceSummary {
    pub id: String,
    pub model: String,
    pub subject: String,
    pub source: String,
    pub pushed_samples: u64,
    pub dropped_samples: u64,
    pub decisions: usize,
    pub local_decisions: usize,
    pub streams_opened: u64,
    pub watchdog_trips: u64,
    pub lagged: u64,
    pub faults: usize,
    pub error: Option<String>,
}

/// The whole run.
#[derive(Debug, Clone, Serialize)]
pub struct FleetReport {
    pub server: String,
    pub devices: usize,
    pub duration_s: f64,
    pub elapsed_s: f64,
    pub pacing: String,
    pub source: String,
    pub rate_hz: f64,
    pub hop: u32,
    pub seed: u64,
    pub faults_injected: bool,
    pub samples_pushed: u64,
    pub samples_per_s: f64,
    /// Server decisions received.
    pub decisions: usize,
    pub decisions_per_s: f64,
    pub models: Vec<ModelReport>,
    /// Each primary against each of its shadows on the same windows (routing groups with
    /// shadows; empty otherwise).
    pub ab: Vec<AbReport>,
    /// Every model together.
    pub latency: LatencyReport,
    /// By fault kind (with `--faults`).
    pub faults: Vec<FaultKindReport>,
    /// Whether every required fault window was disengaged.
    pub faults_all_disengaged: bool,
    pub per_device: Vec<DeviceSummary>,
    pub errors: Vec<String>,
    /// Every server decision with its ground truth (not in the JSON).
    #[serde(skip)]
    pub records: Vec<Record>,
}

/// The gate library's quantile ([`exogate_gate::stats::quantile`]: numpy's default, linear
/// interpolation) of sorted values, NaN (null in the JSON) when there are none.
fn quantile(sorted: &[f64], q: f64) -> f64 {
    exogate_gate::stats::quantile(sorted, q).unwrap_or(f64::NAN)
}

fn ms(d: Duration) -> f64 {
    d.as_secs_f64() * 1e3
}

/// Where a window ending at `seq` stands against a fault: (overlaps, required).
fn fault_window(f: &StreamFault, seq: u64, rails: &[u64]) -> (bool, bool) {
    let w = WINDOW;
    let first = (seq + 1).saturating_sub(w);
    let overlaps = seq >= f.start && first < f.end;
    if !overlaps {
        return (false, false);
    }
    let required = match f.kind {
        FaultKind::Gap | FaultKind::DropoutNan => true,
        FaultKind::Frozen | FaultKind::DropoutZero => first >= f.start && seq < f.end,
        FaultKind::Saturation => {
            let i = rails.partition_point(|&r| r < first.max(f.start));
            rails.get(i).is_some_and(|&r| r <= seq && r < f.end)
        }
        FaultKind::Spikes => false,
    };
    (true, required)
}

fn latency_report(recs: &[&Record], deadline: Duration, watchdog: u64) -> LatencyReport {
    let mut lat: Vec<f64> = recs.iter().filter_map(|r| r.latency.map(ms)).collect();
    lat.sort_by(f64::total_cmp);
    let mut srv: Vec<f64> = recs.iter().map(|r| ms(r.server_latency)).collect();
    srv.sort_by(f64::total_cmp);
    let mean = if lat.is_empty() {
        f64::NAN
    } else {
        lat.iter().sum::<f64>() / lat.len() as f64
    };
    LatencyReport {
        decisions: lat.len(),
        p50_ms: quantile(&lat, 0.5),
        p90_ms: quantile(&lat, 0.9),
        p99_ms: quantile(&lat, 0.99),
        max_ms: lat.last().copied().unwrap_or(f64::NAN),
        mean_ms: mean,
        server_p50_ms: quantile(&srv, 0.5),
        server_p99_ms: quantile(&srv, 0.99),
        server_max_ms: srv.last().copied().unwrap_or(f64::NAN),
        deadline_ms: ms(deadline),
        server_deadline: recs.iter().filter(|r| r.reason == Reason::Deadline).count() as u64,
        watchdog,
        late: lat.iter().filter(|&&l| l > ms(deadline)).count() as u64,
    }
}

/// The names and titles of Table II's rows, in the paper's order.
pub const SETS: [(&str, &str); 6] = [
    ("transition", "Transition (entire run)"),
    ("steady", "Steady state (entire run)"),
    ("transition_no_stairs", "Transition (no stairs)"),
    ("steady_no_stairs", "Steady state (no stairs)"),
    ("all", "All actions"),
    ("all_no_stairs", "All actions except stairs"),
];

/// Whether a record belongs to the set `name` of [`SETS`].
pub fn in_set(name: &str, r: &Record) -> bool {
    let stairs = r.group == Group::Stairs;
    match name {
        "transition" => r.transition,
        "steady" => !r.transition,
        "transition_no_stairs" => r.transition && !stairs,
        "steady_no_stairs" => !r.transition && !stairs,
        "all" => true,
        "all_no_stairs" => !stairs,
        _ => false,
    }
}

fn metrics_of(rows: &[(&Record, Verdict)]) -> BinaryMetrics {
    let pred: Vec<bool> = rows.iter().map(|(_, v)| v.pred).collect();
    let p: Vec<f64> = rows.iter().map(|(_, v)| v.p).collect();
    let rank: Vec<f64> = rows.iter().map(|(_, v)| v.rank).collect();
    let label: Vec<bool> = rows.iter().map(|(r, _)| r.label).collect();
    let mut m = binary_metrics(&pred, &p, &label);
    m.auroc = auroc(&rank, &label);
    m
}

fn summary(per: &BTreeMap<usize, BinaryMetrics>) -> Summary {
    let pick = |f: fn(&BinaryMetrics) -> f64| mean_std(&per.values().map(f).collect::<Vec<_>>());
    Summary {
        accuracy: pick(|m| m.accuracy),
        precision: pick(|m| m.precision),
        recall: pick(|m| m.recall),
        f1: pick(|m| m.f1),
        j: pick(|m| m.j),
        auroc: pick(|m| m.auroc),
        ece: pick(|m| m.ece),
        brier: pick(|m| m.brier),
    }
}

fn model_report(model: &str, recs: &[&Record], deadline: Duration, watchdog: u64) -> ModelReport {
    let rows: Vec<(&Record, Verdict)> = recs
        .iter()
        .filter_map(|r| verdict(r).map(|v| (*r, v)))
        .collect();
    let devices: std::collections::BTreeSet<usize> = recs.iter().map(|r| r.device).collect();
    let sets = SETS
        .iter()
        .map(|&(name, title)| {
            let set: Vec<(&Record, Verdict)> = rows
                .iter()
                .filter(|(r, _)| in_set(name, r))
                .copied()
                .collect();
            let mut per_device = BTreeMap::new();
            for &d in &devices {
                let dev: Vec<(&Record, Verdict)> =
                    set.iter().filter(|(r, _)| r.device == d).copied().collect();
                if !dev.is_empty() {
                    per_device.insert(d, metrics_of(&dev));
                }
            }
            SetReport {
                name,
                title,
                windows: set.len(),
                positives: set.iter().filter(|(r, _)| r.label).count(),
                devices: per_device.len(),
                summary: summary(&per_device),
                pooled: metrics_of(&set),
                per_device,
            }
        })
        .collect();
    let groups = Group::ALL
        .iter()
        .filter_map(|&g| {
            let gr: Vec<&(&Record, Verdict)> = rows.iter().filter(|(r, _)| r.group == g).collect();
            if gr.is_empty() {
                return None;
            }
            let acc = |xs: &[&&(&Record, Verdict)]| {
                xs.iter().filter(|(r, v)| v.pred == r.label).count() as f64 / xs.len() as f64
            };
            let per: Vec<f64> = devices
                .iter()
                .filter_map(|&d| {
                    let xs: Vec<&&(&Record, Verdict)> =
                        gr.iter().filter(|(r, _)| r.device == d).collect();
                    (!xs.is_empty()).then(|| acc(&xs))
                })
                .collect();
            let all: Vec<&&(&Record, Verdict)> = gr.iter().collect();
            Some(GroupReport {
                group: g,
                title: g.title(),
                windows: gr.len(),
                ood: gr.iter().filter(|(r, _)| r.label).count(),
                accuracy: mean_std(&per),
                pooled_accuracy: acc(&all),
            })
        })
        .collect();
    let mut reasons = BTreeMap::new();
    for r in recs {
        *reasons.entry(r.reason.as_str().to_string()).or_insert(0) += 1;
    }
    let first = recs.iter().find(|r| r.version > 0);
    ModelReport {
        model: model.to_string(),
        version: first.map_or(0, |r| r.version),
        threshold: first.map_or(f64::NAN, |r| r.threshold),
        devices: devices.len(),
        windows: rows.len(),
        ood_fraction: rows.iter().filter(|(r, _)| r.label).count() as f64
            / rows.len().max(1) as f64,
        sets,
        groups,
        latency: latency_report(recs, deadline, watchdog),
        reasons,
        excluded: (recs.len() - rows.len()) as u64,
    }
}

/// The send time of the frame holding sample `seq`.
fn sent_at(pushes: &[(u64, u32, Instant)], seq: u64) -> Option<Instant> {
    let i = pushes.partition_point(|&(s, n, _)| s + u64::from(n) <= seq);
    pushes
        .get(i)
        .filter(|&&(s, _, _)| s <= seq)
        .map(|&(_, _, t)| t)
}

fn records_of(i: usize, run: &DeviceRun, rate: f64) -> Vec<Record> {
    let half = TRANSITION_HALF_S * rate;
    let mut out = Vec::new();
    for d in run.decisions.iter().filter(|d| !d.reason.is_local()) {
        let Some(t) = run.truth.get(d.seq) else {
            continue;
        };
        let mut fault = None;
        let mut required = false;
        for f in &run.faults {
            let (o, r) = fault_window(f, d.seq, &run.truth.rails);
            if o && fault.is_none() {
                fault = Some(f.kind);
            }
            if r {
                fault = Some(f.kind);
                required = true;
                break;
            }
        }
        out.push(record(i, run, d, t, half, fault, required));
    }
    out
}

fn record(
    i: usize,
    run: &DeviceRun,
    d: &Decision,
    t: super::source::Truth,
    half: f64,
    fault: Option<FaultKind>,
    fault_required: bool,
) -> Record {
    Record {
        device: i,
        model: run.model.clone(),
        version: d.version,
        seq: d.seq,
        reason: d.reason,
        assist: d.assist,
        torque_scale: d.torque_scale,
        score: d.score,
        filtered_score: d.filtered_score,
        p_ood: d.p_ood,
        threshold: d.threshold,
        label: t.ood,
        activity: run.truth.name(t).to_string(),
        group: t.group,
        transition: run.truth.near_change(d.seq, half),
        latency: sent_at(&run.pushes, d.seq).map(|s| d.received_at.saturating_duration_since(s)),
        server_latency: d.server_latency,
        fault,
        fault_required,
    }
}

/// Pairs every shadow result with the primary's decision on the same window and the truth.
fn ab_rows(i: usize, run: &DeviceRun, rate: f64) -> Vec<((String, String), Record, Record)> {
    let half = TRANSITION_HALF_S * rate;
    let by_seq: BTreeMap<u64, &Decision> = run
        .decisions
        .iter()
        .filter(|d| !d.reason.is_local())
        .map(|d| (d.seq, d))
        .collect();
    let mut out = Vec::new();
    for d in &run.decisions {
        for sh in &d.shadows {
            let (Some(pd), Some(t)) = (by_seq.get(&sh.seq), run.truth.get(sh.seq)) else {
                continue;
            };
            let primary = record(i, run, pd, t, half, None, false);
            let mut shadow = primary.clone();
            shadow.model = sh.model.clone();
            shadow.version = sh.version;
            shadow.reason = sh.reason;
            shadow.assist = sh.would_assist;
            shadow.score = sh.score;
            shadow.filtered_score = sh.filtered_score;
            shadow.p_ood = sh.p_ood;
            shadow.threshold = sh.threshold;
            shadow.latency = None;
            shadow.server_latency = sh.latency;
            let key = (
                format!("{}@{}", pd.model, pd.version),
                format!("{}@{}", sh.model, sh.version),
            );
            out.push((key, primary, shadow));
        }
    }
    out
}

/// A record with its verdict.
type Judged<'a> = (&'a Record, Verdict);

fn ab_reports(rows: &[((String, String), Record, Record)]) -> Vec<AbReport> {
    let mut pairs: BTreeMap<&(String, String), Vec<(&Record, &Record)>> = BTreeMap::new();
    for (k, p, s) in rows {
        pairs.entry(k).or_default().push((p, s));
    }
    pairs
        .into_iter()
        .map(|((primary, shadow), rs)| {
            let both: Vec<(Judged, Judged)> = rs
                .iter()
                .filter_map(|(p, s)| Some(((*p, verdict(p)?), (*s, verdict(s)?))))
                .collect();
            let prim: Vec<(&Record, Verdict)> = both.iter().map(|x| x.0).collect();
            let shad: Vec<(&Record, Verdict)> = both.iter().map(|x| x.1).collect();
            let n = both.len().max(1) as f64;
            let agree = both
                .iter()
                .filter(|(p, s)| p.0.assist == s.0.assist)
                .count();
            let mut lat: Vec<f64> = rs.iter().map(|(_, s)| ms(s.server_latency)).collect();
            lat.sort_by(f64::total_cmp);
            AbReport {
                primary: primary.clone(),
                shadow: shadow.clone(),
                windows: both.len(),
                positives: both.iter().filter(|(p, _)| p.0.label).count(),
                agreement: agree as f64 / n,
                primary_ood_rate: prim.iter().filter(|(_, v)| v.pred).count() as f64 / n,
                shadow_ood_rate: shad.iter().filter(|(_, v)| v.pred).count() as f64 / n,
                primary_metrics: metrics_of(&prim),
                shadow_metrics: metrics_of(&shad),
                shadow_latency_p50_ms: quantile(&lat, 0.5),
                shadow_latency_p99_ms: quantile(&lat, 0.99),
            }
        })
        .collect()
}

/// Builds the report of a finished run.
pub(crate) fn build(cfg: &FleetConfig, runs: Vec<DeviceRun>, elapsed: Duration) -> FleetReport {
    let deadline = cfg
        .deadline
        .unwrap_or_else(|| Duration::from_secs_f64(f64::from(cfg.hop.max(1)) / cfg.rate_hz));
    let mut records = Vec::new();
    let mut per_device = Vec::new();
    let mut errors = Vec::new();
    let mut faults: BTreeMap<FaultKind, FaultKindReport> = BTreeMap::new();
    let mut samples_pushed = 0;
    let mut watchdog_by_model: BTreeMap<String, u64> = BTreeMap::new();
    let mut ab_all = Vec::new();
    for (i, run) in runs.iter().enumerate() {
        let recs = records_of(i, run, cfg.rate_hz);
        ab_all.extend(ab_rows(i, run, cfg.rate_hz));
        let pushed_end = run.pushes.last().map_or(0, |&(s, n, _)| s + u64::from(n));
        for f in &run.faults {
            let e = faults.entry(f.kind).or_default();
            e.kind = f.kind.name().to_string();
            if f.start < pushed_end {
                e.injected += 1;
            }
        }
        for r in &recs {
            let Some(k) = r.fault else { continue };
            let e = faults.entry(k).or_default();
            if r.fault_required {
                e.required_windows += 1;
                e.required_disengaged += u64::from(!r.assist);
                *e.reasons.entry(r.reason.as_str().to_string()).or_insert(0) += 1;
            } else {
                e.overlapping_windows += 1;
                e.overlapping_disengaged += u64::from(!r.assist);
            }
        }
        let watchdog = run
            .decisions
            .iter()
            .filter(|d| d.reason == Reason::Watchdog)
            .count() as u64;
        *watchdog_by_model.entry(run.model.clone()).or_insert(0) += watchdog;
        samples_pushed += run.stats.pushed_samples;
        per_device.push(DeviceSummary {
            id: run.id.clone(),
            model: run.model.clone(),
            subject: run.subject.clone(),
            source: run.source.clone(),
            pushed_samples: run.stats.pushed_samples,
            dropped_samples: run.stats.dropped_samples + run.stats.dropped_outbound_samples,
            decisions: recs.len(),
            local_decisions: run.decisions.len().saturating_sub(recs.len()),
            streams_opened: run.stats.streams_opened,
            watchdog_trips: run.stats.watchdog_trips,
            lagged: run.lagged,
            faults: run.faults.len(),
            error: run.error.clone(),
        });
        if let Some(e) = &run.error {
            errors.push(e.clone());
        }
        if run.lagged > 0 {
            errors.push(format!(
                "{}: the recorder lost {} decisions",
                run.id, run.lagged
            ));
        }
        records.extend(recs);
    }
    let mut models = Vec::new();
    for m in &cfg.models {
        if models.iter().any(|x: &ModelReport| &x.model == m) {
            continue;
        }
        let recs: Vec<&Record> = records.iter().filter(|r| &r.model == m).collect();
        let wd = watchdog_by_model.get(m).copied().unwrap_or(0);
        models.push(model_report(m, &recs, deadline, wd));
    }
    let all: Vec<&Record> = records.iter().collect();
    let latency = latency_report(&all, deadline, watchdog_by_model.values().sum());
    let faults: Vec<FaultKindReport> = faults.into_values().collect();
    let faults_all_disengaged = faults
        .iter()
        .all(|f| f.required_disengaged == f.required_windows);
    let secs = elapsed.as_secs_f64().max(1e-9);
    FleetReport {
        server: cfg.server.clone(),
        devices: cfg.devices,
        duration_s: cfg.duration.as_secs_f64(),
        elapsed_s: elapsed.as_secs_f64(),
        pacing: match cfg.pacing {
            Pacing::Realtime => "realtime".into(),
            Pacing::MaxSpeed { max_in_flight } => {
                format!("max-speed (at most {max_in_flight} windows in flight)")
            }
        },
        source: match &cfg.replay {
            Some(d) => format!("replay {}", d.display()),
            None if cfg.course => "course".into(),
            None => "mixed ID/OOD session".into(),
        },
        rate_hz: cfg.rate_hz,
        hop: cfg.hop,
        seed: cfg.seed,
        faults_injected: cfg.faults || runs.iter().any(|r| !r.faults.is_empty()),
        samples_pushed,
        samples_per_s: samples_pushed as f64 / secs,
        decisions: records.len(),
        decisions_per_s: records.len() as f64 / secs,
        models,
        ab: ab_reports(&ab_all),
        latency,
        faults,
        faults_all_disengaged,
        per_device,
        errors,
        records,
    }
}

fn pct(m: &MeanStd) -> String {
    if m.mean.is_nan() {
        return "-".into();
    }
    format!("{:.1} ± {:.1}", 100.0 * m.mean, 100.0 * m.std)
}

fn frac(m: &MeanStd) -> String {
    if m.mean.is_nan() {
        return "-".into();
    }
    format!("{:.3} ± {:.3}", m.mean, m.std)
}

fn f2(x: f64) -> String {
    if x.is_nan() {
        "-".into()
    } else {
        format!("{x:.2}")
    }
}

/// The report as text (markdown tables).
pub fn render(r: &FleetReport) -> String {
    use std::fmt::Write;
    let mut s = String::new();
    let _ = writeln!(
        s,
        "\n# Fleet report: {} devices, {}, {}, {:.1} s ({} Hz, hop {}, seed {}{})",
        r.devices,
        r.source,
        r.pacing,
        r.elapsed_s,
        r.rate_hz,
        r.hop,
        r.seed,
        if r.faults_injected { ", faults" } else { "" }
    );
    let _ = writeln!(
        s,
        "{} samples sent ({:.0}/s), {} decisions ({:.1}/s)",
        r.samples_pushed, r.samples_per_s, r.decisions, r.decisions_per_s
    );
    if !r.ab.is_empty() {
        let _ = writeln!(
            s,
            "\n## A/B: primary vs shadow on the same windows (pooled over devices, OOD positive)\n"
        );
        let _ = writeln!(
            s,
            "| primary | shadow | windows | agreement (%) | OOD rate p/s (%) | accuracy p/s (%) | F1 p/s (%) | AUROC p/s | shadow p99 ms |"
        );
        let _ = writeln!(s, "|---|---|---|---|---|---|---|---|---|");
        for a in &r.ab {
            let (p, q) = (&a.primary_metrics, &a.shadow_metrics);
            let _ = writeln!(
                s,
                "| {} | {} | {} | {:.1} | {:.1} / {:.1} | {:.1} / {:.1} | {:.1} / {:.1} | {} / {} | {:.2} |",
                a.primary,
                a.shadow,
                a.windows,
                100.0 * a.agreement,
                100.0 * a.primary_ood_rate,
                100.0 * a.shadow_ood_rate,
                100.0 * p.accuracy,
                100.0 * q.accuracy,
                100.0 * p.f1,
                100.0 * q.f1,
                f2(p.auroc),
                f2(q.auroc),
                a.shadow_latency_p99_ms
            );
        }
    }
    for m in &r.models {
        let _ = writeln!(
            s,
            "\n## {} v{} (threshold {:.4}): {} devices, {} windows, {:.1} % OOD, {} left out (warm-up, draining)",
            m.model,
            m.version,
            m.threshold,
            m.devices,
            m.windows,
            100.0 * m.ood_fraction,
            m.excluded
        );
        let _ = writeln!(
            s,
            "\nTable II: online evaluation, mean ± std across devices (OOD positive)\n"
        );
        let _ = writeln!(
            s,
            "| set | windows | accuracy (%) | precision (%) | recall (%) | F1 (%) | J (%) | AUROC |"
        );
        let _ = writeln!(s, "|---|---|---|---|---|---|---|---|");
        for x in &m.sets {
            let _ = writeln!(
                s,
                "| {} | {} | {} | {} | {} | {} | {} | {} |",
                x.title,
                x.windows,
                pct(&x.summary.accuracy),
                pct(&x.summary.precision),
                pct(&x.summary.recall),
                pct(&x.summary.f1),
                pct(&x.summary.j),
                frac(&x.summary.auroc)
            );
        }
        let _ = writeln!(
            s,
            "\nTable III: accuracy by action group, mean ± std across devices\n"
        );
        let _ = writeln!(s, "| group | windows | OOD | accuracy (%) |");
        let _ = writeln!(s, "|---|---|---|---|");
        for g in &m.groups {
            let _ = writeln!(
                s,
                "| {} | {} | {} | {} |",
                g.title,
                g.windows,
                g.ood,
                pct(&g.accuracy)
            );
        }
        let reasons: Vec<String> = m.reasons.iter().map(|(k, v)| format!("{k} {v}")).collect();
        let _ = writeln!(s, "\nreasons: {}", reasons.join(", "));
        latency_line(&mut s, &m.latency);
    }
    if r.faults_injected {
        let _ = writeln!(
            s,
            "\n## Sensor faults: every window the gate's checks must refuse {}\n",
            if r.faults_all_disengaged {
                "was disengaged"
            } else {
                "was NOT disengaged"
            }
        );
        let _ = writeln!(
            s,
            "| fault | injected | faulty windows | disengaged | reasons | other overlapping windows | disengaged |"
        );
        let _ = writeln!(s, "|---|---|---|---|---|---|---|");
        for f in &r.faults {
            let reasons: Vec<String> = f.reasons.iter().map(|(k, v)| format!("{k} {v}")).collect();
            let _ = writeln!(
                s,
                "| {} | {} | {} | {} | {} | {} | {} |",
                f.kind,
                f.injected,
                f.required_windows,
                f.required_disengaged,
                reasons.join(", "),
                f.overlapping_windows,
                f.overlapping_disengaged
            );
        }
    }
    if r.models.len() > 1 {
        let _ = writeln!(s, "\n## All models");
        latency_line(&mut s, &r.latency);
    }
    for e in &r.errors {
        let _ = writeln!(s, "error: {e}");
    }
    s
}

fn latency_line(s: &mut String, l: &LatencyReport) {
    use std::fmt::Write;
    let _ = writeln!(
        s,
        "latency (client send to decision received, {} decisions): p50 {} ms, p90 {} ms, p99 {} ms, max {} ms; server p50 {} ms, p99 {} ms",
        l.decisions,
        f2(l.p50_ms),
        f2(l.p90_ms),
        f2(l.p99_ms),
        f2(l.max_ms),
        f2(l.server_p50_ms),
        f2(l.server_p99_ms)
    );
    let _ = writeln!(
        s,
        "deadline {} ms: {} server deadline decisions, {} client watchdog disengagements, {} decisions later than the deadline",
        f2(l.deadline_ms),
        l.server_deadline,
        l.watchdog,
        l.late
    );
}

#[cfg(test)]
mod tests {
    use super::*;

    fn rec(reason: Reason, filtered: Option<f64>) -> Record {
        Record {
            device: 0,
            model: "m".into(),
            version: 1,
            seq: 200,
            reason,
            assist: false,
            torque_scale: 0.0,
            score: filtered,
            filtered_score: filtered,
            p_ood: filtered.map(|_| 0.5),
            threshold: 1.0,
            label: true,
            activity: "walk".into(),
            group: Group::LevelWalking,
            transition: false,
            latency: None,
            server_latency: Duration::ZERO,
            fault: None,
            fault_required: false,
        }
    }

    #[test]
    fn verdicts_follow_eval() {
        assert_eq!(verdict(&rec(Reason::WarmUp, None)), None);
        assert_eq!(verdict(&rec(Reason::Watchdog, None)), None);
        let v = verdict(&rec(Reason::Hold, Some(0.5))).map(|v| v.pred);
        assert_eq!(v, Some(false));
        let v = verdict(&rec(Reason::OutOfDistribution, Some(1.5))).map(|v| v.pred);
        assert_eq!(v, Some(true));
        let v = verdict(&rec(Reason::SensorFault, None));
        assert_eq!(v.map(|v| (v.pred, v.p)), Some((true, 1.0)));
        assert_eq!(v.map(|v| v.rank), Some(f64::INFINITY));
    }

    #[test]
    fn fault_windows() {
        let f = |kind| StreamFault {
            kind,
            channel: 0,
            start: 1000,
            end: 1400,
        };
        // Frozen: only windows wholly inside.
        assert_eq!(
            fault_window(&f(FaultKind::Frozen), 1100, &[]),
            (true, false)
        );
        assert_eq!(fault_window(&f(FaultKind::Frozen), 1174, &[]), (true, true));
        assert_eq!(
            fault_window(&f(FaultKind::Frozen), 1400, &[]),
            (true, false)
        );
        assert_eq!(
            fault_window(&f(FaultKind::Frozen), 999, &[]),
            (false, false)
        );
        // NaN: every overlapping window, up to a window past the end.
        assert_eq!(
            fault_window(&f(FaultKind::DropoutNan), 1573, &[]),
            (true, true)
        );
        assert_eq!(
            fault_window(&f(FaultKind::DropoutNan), 1574, &[]),
            (false, false)
        );
        // Saturation: windows holding a rail sample.
        let rails = [1200];
        assert_eq!(
            fault_window(&f(FaultKind::Saturation), 1199, &rails),
            (true, false)
        );
        assert_eq!(
            fault_window(&f(FaultKind::Saturation), 1374, &rails),
            (true, true)
        );
        assert_eq!(
            fault_window(&f(FaultKind::Saturation), 1375, &rails),
            (true, false)
        );
    }
}
