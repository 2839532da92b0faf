//! The figures: per model the metrics of each set of Table II and the accuracy per group of
//! Table III (per device, then mean and std across devices, and pooled), latency quantiles
//! (the gate library's `exogate_gate::stats::quantile`), the A/B comparison of each primary with
//! its shadows, and the per-kind fault tally.

use std::collections::{BTreeMap, BTreeSet};
use std::time::Duration;

use exogate_client::Reason;
use exogate_gate::evaluation::{BinaryMetrics, auroc, binary_metrics, mean_std};

use super::record::{Record, Verdict, verdict};
use super::{
    AbReport, FaultKindReport, GroupReport, LatencyReport, ModelReport, SetReport, Summary,
};
use crate::faults::FaultKind;
use crate::fleet::DeviceRun;
use crate::fleet::groups::Group;

/// The gate library's quantile ([`exogate_gate::stats::quantile`]: numpy's default, linear
/// interpolation) of sorted values, NaN (null in the JSON) when there are none.
fn quantile(sorted: &[f64], q: f64) -> f64 {
    exogate_gate::stats::quantile(sorted, q).unwrap_or(f64::NAN)
}

pub(super) fn ms(d: Duration) -> f64 {
    d.as_secs_f64() * 1e3
}

/// p50, p90, p99 and max of sorted values in ms.
pub(super) fn quantiles_ms(sorted: &[f64]) -> super::QuantilesMs {
    super::QuantilesMs {
        n: sorted.len(),
        p50: quantile(sorted, 0.5),
        p90: quantile(sorted, 0.9),
        p99: quantile(sorted, 0.99),
        max: sorted.last().copied().unwrap_or(f64::NAN),
    }
}

pub(super) fn latency_report(recs: &[&Record], deadline: Duration, watchdog: u64) -> LatencyReport {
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

/// The report of `model` from its records `recs`.
fn model_report(model: &str, recs: &[&Record], deadline: Duration, watchdog: u64) -> ModelReport {
    let rows: Vec<(&Record, Verdict)> = recs
        .iter()
        .filter_map(|r| verdict(r).map(|v| (*r, v)))
        .collect();
    let devices: BTreeSet<usize> = recs.iter().map(|r| r.device).collect();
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
        sets: set_reports(&rows, &devices),
        groups: group_reports(&rows, &devices),
        latency: latency_report(recs, deadline, watchdog),
        reasons,
        excluded: (recs.len() - rows.len()) as u64,
        torque: None,
    }
}

/// Table II: the metrics of each set of [`SETS`], per device and pooled.
fn set_reports(rows: &[(&Record, Verdict)], devices: &BTreeSet<usize>) -> Vec<SetReport> {
    SETS.iter()
        .map(|&(name, title)| {
            let set: Vec<(&Record, Verdict)> = rows
                .iter()
                .filter(|(r, _)| in_set(name, r))
                .copied()
                .collect();
            let mut per_device = BTreeMap::new();
            for &d in devices {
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
        .collect()
}

/// Table III: the accuracy of each group with windows, per device (mean +- std) and pooled.
fn group_reports(rows: &[(&Record, Verdict)], devices: &BTreeSet<usize>) -> Vec<GroupReport> {
    Group::ALL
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
        .collect()
}

/// One report per model of the configuration (each once, in the configuration's order), with
/// the client watchdog disengagements of its devices.
pub(super) fn model_reports(
    models: &[String],
    records: &[Record],
    deadline: Duration,
    watchdog_by_model: &BTreeMap<String, u64>,
) -> Vec<ModelReport> {
    let mut out = Vec::new();
    for m in models {
        if out.iter().any(|x: &ModelReport| &x.model == m) {
            continue;
        }
        let recs: Vec<&Record> = records.iter().filter(|r| &r.model == m).collect();
        let wd = watchdog_by_model.get(m).copied().unwrap_or(0);
        out.push(model_report(m, &recs, deadline, wd));
    }
    out
}

/// Client watchdog disengagements of a device.
pub(super) fn watchdog_count(run: &DeviceRun) -> u64 {
    run.decisions
        .iter()
        .filter(|d| d.reason == Reason::Watchdog)
        .count() as u64
}

/// Adds device `run`'s faults to the per-kind tally: the faults injected while it streamed, and
/// how its records `recs` that overlap one were answered.
pub(super) fn count_faults(
    faults: &mut BTreeMap<FaultKind, FaultKindReport>,
    run: &DeviceRun,
    recs: &[Record],
) {
    let pushed_end = run.pushes.last().map_or(0, |&(s, n, _)| s + u64::from(n));
    for f in &run.faults {
        let e = faults.entry(f.kind).or_default();
        e.kind = f.kind.name().to_string();
        if f.start < pushed_end {
            e.injected += 1;
        }
    }
    for r in recs {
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
}

/// A record with its verdict.
type Judged<'a> = (&'a Record, Verdict);

pub(super) fn ab_reports(rows: &[((String, String), Record, Record)]) -> Vec<AbReport> {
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
