//! The fleet report: every recorded decision against the ground truth, and the figures of the
//! paper's online evaluation computed with the gate library's metric functions.
//!
//! Conventions (those of `exogate eval`, `server/eval/src/lib.rs`):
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
//!
//! Layout: `record` pairs each decision with its ground truth (and a device's summary),
//! `aggregate` computes the figures, `render` writes the text; `build` runs them over a
//! finished fleet run. The report types here are the JSON as written (`Serialize`, field order
//! = key order).

mod aggregate;
mod failover;
mod record;
mod render;
mod torque;

use std::collections::BTreeMap;
use std::time::Duration;

use exogate_gate::evaluation::{BinaryMetrics, MeanStd};
use serde::Serialize;

use super::groups::Group;
use super::{DeviceRun, FleetConfig, Pacing};
use crate::faults::FaultKind;

pub use failover::FailoverEvent;
pub use record::{Record, Verdict, verdict};
pub use render::render;
pub use torque::TorqueReport;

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
    /// The controller's torque per action group (when the devices opened a profile).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub torque: Option<TorqueReport>,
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
    /// With several boxes: the servers the device's streams opened on, in order (a server
    /// again only when the device came back to it from another).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub servers: Option<Vec<String>>,
    /// With several boxes: streams opened on another server than the stream before.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub failovers: Option<u64>,
    /// With several boxes: the client's local `disconnected` decisions (streams lost, and
    /// attempts to open one that failed).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub disconnects: Option<u64>,
}

/// Quantiles of a duration over events, ms (null in the JSON when there were none).
#[derive(Debug, Clone, Default, Serialize)]
pub struct QuantilesMs {
    /// Events with a value.
    pub n: usize,
    pub p50: f64,
    pub p90: f64,
    pub p99: f64,
    pub max: f64,
}

/// The figures of a fleet on several boxes (their keys are in the report's JSON only then).
#[derive(Debug, Clone, Serialize)]
pub struct BoxesReport {
    /// Every box given to the clients (endpoints as the clients were given them).
    pub servers: Vec<String>,
    /// Devices whose home box (the rendezvous hash of their id) each box is.
    pub home_devices: BTreeMap<String, usize>,
    /// Server decisions received from each box.
    pub decisions_by_server: BTreeMap<String, usize>,
    /// Fail-overs over the fleet (streams opened on another box than the stream before).
    pub failovers: usize,
    /// Loss to the first decision of the next box, over the fail-overs.
    pub failover_first_decision_ms: QuantilesMs,
    /// Loss to the first assist of the next box, over the fail-overs that assisted again.
    pub failover_first_assist_ms: QuantilesMs,
    /// Assists on a failover stream before the new box's warm-up and hold (must be 0; see
    /// `report::failover`).
    pub assists_before_warmup_after_failover: u64,
    /// Every fail-over, by device, in order.
    pub failover_events: Vec<FailoverEvent>,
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
    /// With several boxes: fail-overs and decisions per box (flattened into the JSON).
    #[serde(flatten)]
    pub boxes: Option<BoxesReport>,
    /// Every server decision with its ground truth (not in the JSON).
    #[serde(skip)]
    pub records: Vec<Record>,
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
    let multibox = cfg.multibox();
    let mut events = Vec::new();
    for (i, run) in runs.iter().enumerate() {
        let recs = record::records_of(i, run, cfg.rate_hz);
        ab_all.extend(record::ab_rows(i, run, cfg.rate_hz));
        aggregate::count_faults(&mut faults, run, &recs);
        *watchdog_by_model.entry(run.model.clone()).or_insert(0) += aggregate::watchdog_count(run);
        samples_pushed += run.stats.pushed_samples;
        per_device.push(record::device_summary(run, &recs, multibox));
        if multibox {
            events.extend(failover::events(
                &run.id,
                &run.decisions,
                run.started,
                cfg.rate_hz,
                cfg.hold_s,
            ));
        }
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
    let mut models = aggregate::model_reports(&cfg.models, &records, deadline, &watchdog_by_model);
    let held_s = f64::from(cfg.hop.max(1)) / cfg.rate_hz;
    for m in &mut models {
        let recs: Vec<&Record> = records.iter().filter(|r| r.model == m.model).collect();
        m.torque = torque::report(&recs, &cfg.profile, held_s, cfg.profile_curve.as_deref());
    }
    let all: Vec<&Record> = records.iter().collect();
    let latency = aggregate::latency_report(&all, deadline, watchdog_by_model.values().sum());
    let faults: Vec<FaultKindReport> = faults.into_values().collect();
    let faults_all_disengaged = faults
        .iter()
        .all(|f| f.required_disengaged == f.required_windows);
    let boxes = multibox.then(|| boxes_report(cfg, &runs, events));
    let secs = elapsed.as_secs_f64().max(1e-9);
    FleetReport {
        server: cfg.servers.join(","),
        devices: cfg.devices,
        duration_s: cfg.duration.as_secs_f64(),
        elapsed_s: elapsed.as_secs_f64(),
        pacing: pacing_name(cfg.pacing),
        source: source_name(cfg),
        rate_hz: cfg.rate_hz,
        hop: cfg.hop,
        seed: cfg.seed,
        faults_injected: cfg.faults || runs.iter().any(|r| !r.faults.is_empty()),
        samples_pushed,
        samples_per_s: samples_pushed as f64 / secs,
        decisions: records.len(),
        decisions_per_s: records.len() as f64 / secs,
        models,
        ab: aggregate::ab_reports(&ab_all),
        latency,
        faults,
        faults_all_disengaged,
        per_device,
        errors,
        boxes,
        records,
    }
}

/// The figures of a run on several boxes from its devices' runs and fail-overs.
fn boxes_report(cfg: &FleetConfig, runs: &[DeviceRun], events: Vec<FailoverEvent>) -> BoxesReport {
    let servers = cfg.endpoints();
    let mut home_devices: BTreeMap<String, usize> =
        servers.iter().map(|s| (s.clone(), 0)).collect();
    let mut decisions_by_server: BTreeMap<String, usize> =
        servers.iter().map(|s| (s.clone(), 0)).collect();
    for (i, run) in runs.iter().enumerate() {
        if let Some(home) = cfg.server_order(i).into_iter().next() {
            *home_devices.entry(home).or_insert(0) += 1;
        }
        for d in run.decisions.iter().filter(|d| !d.reason.is_local()) {
            *decisions_by_server.entry(d.server.to_string()).or_insert(0) += 1;
        }
    }
    let quantiles = |f: fn(&FailoverEvent) -> Option<f64>| {
        let mut v: Vec<f64> = events.iter().filter_map(f).collect();
        v.sort_by(f64::total_cmp);
        aggregate::quantiles_ms(&v)
    };
    BoxesReport {
        servers,
        home_devices,
        decisions_by_server,
        failovers: events.len(),
        failover_first_decision_ms: quantiles(|e| e.first_decision_ms),
        failover_first_assist_ms: quantiles(|e| e.first_assist_ms),
        assists_before_warmup_after_failover: events.iter().map(|e| e.premature_assists).sum(),
        failover_events: events,
    }
}

/// The report's words for a pacing.
fn pacing_name(pacing: Pacing) -> String {
    match pacing {
        Pacing::Realtime => "realtime".into(),
        Pacing::MaxSpeed { max_in_flight } => {
            format!("max-speed (at most {max_in_flight} windows in flight)")
        }
    }
}

/// The report's words for the devices' source.
fn source_name(cfg: &FleetConfig) -> String {
    match &cfg.replay {
        Some(d) => format!("replay {}", d.display()),
        None if cfg.course => "course".into(),
        None => "mixed ID/OOD session".into(),
    }
}

#[cfg(test)]
mod tests;
