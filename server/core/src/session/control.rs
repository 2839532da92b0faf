//! The session's controller stage: between the gate's decision and the decision that goes out,
//! the same for every arm of an A/B group (it is the stream's, not the gate version's).

use exogate_control::{Command, Leg, Limit};
use exogate_gate::gate::GateDecision;

use crate::controllers::{ControlPlan, Controllers};
use crate::metrics::Metrics;

/// One leg's Prometheus children, looked up once.
#[derive(Debug)]
struct LegCounters {
    torque: prometheus::Histogram,
    limits: [prometheus::IntCounter; Limit::ALL.len()],
}

#[derive(Debug)]
pub(super) struct ControlStage {
    plan: ControlPlan,
    seen_generation: u64,
    counters: Option<[LegCounters; 2]>,
}

impl ControlStage {
    pub(super) fn new(plan: ControlPlan, metrics: Option<&Metrics>) -> Self {
        let counters = metrics.map(|m| {
            Leg::BOTH.map(|leg| LegCounters {
                torque: m.torque_commanded.with_label_values(&[leg.as_str()]),
                limits: Limit::ALL.map(|l| {
                    m.torque_limits
                        .with_label_values(&[leg.as_str(), l.as_str()])
                }),
            })
        });
        Self {
            plan,
            seen_generation: 0,
            counters,
        }
    }

    pub(super) fn push_frames(&mut self, seq: u64, samples: &[f32]) {
        self.plan.controller.push_frames(seq, samples);
    }

    pub(super) fn push_window(&mut self, seq: u64, data: &[f32]) {
        self.plan.controller.push_window(seq, data);
    }

    /// The command that rides on `d`, counted.
    pub(super) fn command(&mut self, d: &GateDecision) -> Command {
        let cmd = self.plan.controller.command(d);
        if let Some(counters) = &self.counters {
            for (c, leg) in counters.iter().zip(cmd.legs()) {
                c.torque.observe(leg.torque_nm);
                c.limits[leg.limit.index()].inc();
            }
        }
        cmd
    }

    /// 0 N·m on both legs at `seq`: the stream's last word.
    pub(super) fn last_word(&self, seq: u64) -> Command {
        self.plan.controller.last_word(seq)
    }

    /// Moves to the newest version of the followed profile when one was published.
    pub(super) fn follow(&mut self, controllers: &Controllers) {
        let g = controllers.generation();
        if g == self.seen_generation {
            return;
        }
        self.seen_generation = g;
        let Some(name) = &self.plan.follow else {
            return;
        };
        if let Some(newest) = controllers.profiles().get(name, 0) {
            let before = self.plan.controller.profile().version;
            if newest.version != before {
                tracing::info!(profile = %name, from = before, to = newest.version, "stream fades to the newest version of its torque profile");
                self.plan.controller.set_profile(newest);
            }
        }
    }
}
