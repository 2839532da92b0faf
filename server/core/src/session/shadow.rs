//! A session's shadows: each its own gate on the same frames, full-window, at its own hop, and
//! the primary's recent verdicts to compare them with.

use std::collections::VecDeque;
use std::time::{Duration, Instant};

use exogate_gate::pipeline::{Outcome, ScoreFailure, StreamGate};

use super::{SessionConfig, ShadowResult, Version};
use crate::metrics::Metrics;

/// One shadow of a stream.
#[derive(Debug)]
pub(super) struct ShadowLane<V> {
    pub(super) version: V,
    pub(super) gate: StreamGate,
    pub(super) budget: Duration,
    name: String,
    number: u32,
    counters: Option<LaneCounters>,
}

#[derive(Debug)]
struct LaneCounters {
    metrics: Metrics,
    label_version: String,
    skipped: prometheus::IntCounter,
}

impl<V: Version> ShadowLane<V> {
    pub(super) fn new(
        version: V,
        hop: usize,
        cfg: &SessionConfig,
        metrics: Option<&Metrics>,
        primary: &str,
    ) -> Self {
        let m = &version.model().manifest;
        let budget = cfg
            .shadow_budget
            .unwrap_or_else(|| Duration::from_secs_f64(hop as f64 / m.sample_rate_hz));
        let shadow = format!("{}@{}", m.name, m.version);
        Self {
            gate: StreamGate::new(version.model().clone(), hop, cfg.gate.resolve(m)),
            name: m.name.clone(),
            number: m.version,
            budget,
            counters: metrics.map(|metrics| LaneCounters {
                skipped: metrics
                    .shadow_skipped
                    .with_label_values(&[primary, &shadow]),
                label_version: m.version.to_string(),
                metrics: metrics.clone(),
            }),
            version,
        }
    }

    /// One result of this shadow: what it would have decided (`None`: skipped, past its budget).
    pub(super) fn resolve(
        &mut self,
        outcome: Outcome,
        received: Instant,
        now: Instant,
    ) -> Option<ShadowResult> {
        let skipped = matches!(
            outcome,
            Outcome::Scored {
                score: Err(ScoreFailure::Deadline(_)),
                ..
            }
        );
        let d = self.gate.resolve(outcome);
        if skipped {
            if let Some(c) = &self.counters {
                c.skipped.inc();
            }
            return None;
        }
        if let Some(c) = &self.counters {
            let outcome = if d.assist { "assist" } else { "disengage" };
            c.metrics
                .decisions
                .with_label_values(&[
                    self.name.as_str(),
                    &c.label_version,
                    "shadow",
                    outcome,
                    d.reason.as_str(),
                ])
                .inc();
        }
        Some(ShadowResult {
            model: self.name.clone(),
            version: self.number,
            seq: d.seq,
            score: d.score,
            filtered_score: d.filtered_score,
            p_ood: d.p_ood,
            threshold: d.threshold,
            would_assist: d.assist,
            reason: d.reason,
            latency: now.saturating_duration_since(received),
            agrees_with_primary: false,
        })
    }
}

/// Recent primary verdicts, to compare shadow results with the primary's verdict at their seq.
#[derive(Debug, Default)]
pub(super) struct Verdicts(VecDeque<(u64, bool)>);

impl Verdicts {
    pub(super) const KEEP: usize = 2048;

    pub(super) fn push(&mut self, seq: u64, assist: bool) {
        if self.0.len() == Self::KEEP {
            self.0.pop_front();
        }
        self.0.push_back((seq, assist));
    }

    /// The primary's verdict in force at `seq` (its latest decision at or before it).
    pub(super) fn at(&self, seq: u64) -> Option<bool> {
        let i = self.0.partition_point(|&(s, _)| s <= seq);
        (i > 0).then(|| self.0[i - 1].1)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_shadow_is_compared_with_the_primary_verdict_in_force_at_its_window() {
        let mut v = Verdicts::default();
        assert_eq!(v.at(5), None, "no primary decision yet");
        v.push(10, false);
        v.push(20, true);
        v.push(30, false);
        assert_eq!(v.at(9), None);
        assert_eq!(v.at(10), Some(false));
        assert_eq!(v.at(19), Some(false));
        assert_eq!(v.at(20), Some(true));
        assert_eq!(v.at(29), Some(true));
        assert_eq!(v.at(1_000), Some(false));
        // Bounded: the oldest verdicts go first.
        for s in 0..(Verdicts::KEEP as u64 + 10) {
            v.push(100 + s, s % 2 == 0);
        }
        assert_eq!(v.0.len(), Verdicts::KEEP);
        assert_eq!(v.at(50), None, "older than what is kept");
    }
}
