//! Recording: every server decision of a device paired with the ground truth of its window's
//! last sample ([`Record`]), the fault the window overlaps, the primary/shadow pairs of A/B
//! routing, and the estimator's [`Verdict`] on a record.

use std::collections::BTreeMap;
use std::time::{Duration, Instant};

use exogate_client::{Decision, Reason};
use serde::Serialize;

use super::DeviceSummary;
use crate::faults::{FaultKind, StreamFault};
use crate::fleet::groups::Group;
use crate::fleet::source::Truth;
use crate::fleet::{DeviceRun, TRANSITION_HALF_S, WINDOW};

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
    /// Whether the gate's input checks must refuse this window (see
    /// [`FaultKindReport`](super::FaultKindReport)).
    pub fault_required: bool,
    /// The command's torque (left, right; N·m), when the stream opened a profile.
    pub torque_nm: Option<[f64; 2]>,
    /// The command's phase estimate per leg.
    pub phase: [Option<f64>; 2],
    /// Ground truth: the gait phase of each leg at sample `seq`.
    pub true_phase: [Option<f32>; 2],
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

/// The send time of the frame holding sample `seq`.
fn sent_at(pushes: &[(u64, u32, Instant)], seq: u64) -> Option<Instant> {
    let i = pushes.partition_point(|&(s, n, _)| s + u64::from(n) <= seq);
    pushes
        .get(i)
        .filter(|&&(s, _, _)| s <= seq)
        .map(|&(_, _, t)| t)
}

pub(super) fn records_of(i: usize, run: &DeviceRun, rate: f64) -> Vec<Record> {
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
    t: Truth,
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
        torque_nm: d
            .command
            .as_ref()
            .map(|c| [c.left.torque_nm, c.right.torque_nm]),
        phase: d
            .command
            .as_ref()
            .map_or([None; 2], |c| [c.left.phase, c.right.phase]),
        true_phase: t.phase,
    }
}

/// Pairs every shadow result with the primary's decision on the same window and the truth.
pub(super) fn ab_rows(
    i: usize,
    run: &DeviceRun,
    rate: f64,
) -> Vec<((String, String), Record, Record)> {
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

/// The summary of device `run` whose server decisions are `recs`; `multibox`: the fleet has
/// several boxes (the summary then names the device's servers).
pub(super) fn device_summary(run: &DeviceRun, recs: &[Record], multibox: bool) -> DeviceSummary {
    DeviceSummary {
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
        servers: multibox.then(|| run.route.servers.clone()),
        failovers: multibox.then_some(run.route.failovers),
        disconnects: multibox.then(|| {
            run.decisions
                .iter()
                .filter(|d| d.reason == Reason::Disconnected)
                .count() as u64
        }),
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;

    pub(crate) fn rec(reason: Reason, filtered: Option<f64>) -> Record {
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
            torque_nm: None,
            phase: [None; 2],
            true_phase: [None; 2],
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
