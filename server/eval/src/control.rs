//! The base controller in offline evaluation: every trial's decisions carry the command the
//! server would have sent (the phase model and a profile, per trial a fresh controller), and
//! the report says what that torque was worth.
//!
//! Convention (shared with `exogate-train evaluate`):
//! - **phase**: at every decision's sample, per leg whose true phase is labelled and whose
//!   activity is ID: the circular error `((estimate - truth + 0.5) mod 1) - 0.5`, RMSE in % of
//!   a stride, per activity and pooled over ID activities; `missing` counts labelled legs with
//!   no estimate (the model's warm-up after a start or a gap). The phase does not depend on the
//!   gate, so it is computed once.
//! - **torque**, per model: the RMSE of the commanded torque against the profile's torque at the
//!   *true* phase, over ID decisions after the gate's warm-up, in % of the profile's peak
//!   (what false disengagements, ramps, rate limits and phase errors cost together); the
//!   impulse delivered during OOD decisions (both legs, each decision's torque held for `hop`
//!   samples), in N·m·s per activity; the same RMSE over the ID decisions the gate assists at
//!   full torque scale (the controller's own tracking: phase error and rise rate): what the gate's misses put into the user; the largest
//!   torque of any disengaged decision (exactly 0); the commands by limit.

use std::collections::BTreeMap;
use std::path::Path;
use std::sync::Arc;

use anyhow::Context;
use exogate_control::{
    Command, Controller, ControllerConfig, Leg, Limit, PhaseModel, TorqueProfile,
};
use exogate_core::controllers::ControlPlan;
use exogate_gate::gate::{GateDecision, Reason};
use serde::Serialize;

/// The controller an evaluation runs beside every model.
#[derive(Debug, Clone)]
pub struct EvalController {
    pub phase: Arc<PhaseModel>,
    pub profile: Arc<TorqueProfile>,
    pub cfg: ControllerConfig,
}

impl EvalController {
    /// The phase model in `phase_dir` and the profile file `profile`.
    pub fn load(phase_dir: &Path, profile: &Path, cfg: ControllerConfig) -> anyhow::Result<Self> {
        let phase = PhaseModel::load(phase_dir)
            .with_context(|| format!("the phase model {}", phase_dir.display()))?;
        let text = std::fs::read_to_string(profile)
            .with_context(|| format!("cannot read the profile {}", profile.display()))?;
        let profile = TorqueProfile::parse(&text, &profile.display().to_string())?;
        Ok(Self {
            phase: Arc::new(phase),
            profile: Arc::new(profile),
            cfg: ControllerConfig {
                // Offline a trial's estimates all wait for their decisions.
                max_pending: usize::MAX,
                ..cfg
            },
        })
    }

    /// A fresh controller for one trial.
    pub fn plan(&self, hop: usize) -> ControlPlan {
        ControlPlan {
            controller: Controller::new(self.phase.clone(), self.profile.clone(), self.cfg, hop),
            follow: None,
        }
    }
}

/// Phase errors of one activity.
#[derive(Debug, Clone, Serialize)]
pub struct PhaseStats {
    pub left_rmse_pct: f64,
    pub right_rmse_pct: f64,
    pub rmse_pct: f64,
    pub n: usize,
    pub missing: usize,
}

#[derive(Debug, Clone, Default)]
struct PhaseSums {
    sq: [f64; 2],
    n: [usize; 2],
    missing: usize,
}

impl PhaseSums {
    fn stats(&self) -> PhaseStats {
        let rmse = |sq: f64, n: usize| {
            if n == 0 {
                f64::NAN
            } else {
                100.0 * (sq / n as f64).sqrt()
            }
        };
        PhaseStats {
            left_rmse_pct: rmse(self.sq[0], self.n[0]),
            right_rmse_pct: rmse(self.sq[1], self.n[1]),
            rmse_pct: rmse(self.sq[0] + self.sq[1], self.n[0] + self.n[1]),
            n: self.n[0] + self.n[1],
            missing: self.missing,
        }
    }

    fn merge(&mut self, o: &PhaseSums) {
        for k in 0..2 {
            self.sq[k] += o.sq[k];
            self.n[k] += o.n[k];
        }
        self.missing += o.missing;
    }
}

/// The controller's part of the report (the phase, gate-independent).
#[derive(Debug, Clone, Serialize)]
pub struct ControllerReport {
    pub phase_model: String,
    pub profile: String,
    pub phase: BTreeMap<String, PhaseStats>,
    pub id_phase_rmse_pct: f64,
}

/// What one model's gate made of the controller's torque.
#[derive(Debug, Clone, Serialize)]
pub struct TorqueReport {
    pub id_rmse_pct_of_peak: f64,
    pub id_decisions: usize,
    /// The same over the ID decisions the gate assists at full torque scale: the controller's
    /// own tracking (phase error and rise rate), without what disengagements and ramps cost.
    pub assisted_rmse_pct_of_peak: f64,
    pub assisted_decisions: usize,
    /// The same over the ID decisions after each trial's first at full torque scale: every ID
    /// decision but the stream's start (warm-up, hold and ramp, which a stream pays once);
    /// false disengagements and their ramps count.
    pub engaged_rmse_pct_of_peak: f64,
    pub engaged_decisions: usize,
    pub ood_impulse_nms: BTreeMap<String, f64>,
    pub ood_impulse_total_nms: f64,
    pub ood_seconds: BTreeMap<String, f64>,
    pub max_disengaged_nm: f64,
    pub limits: BTreeMap<String, usize>,
}

/// One model's running sums over its trials' decisions.
#[derive(Debug, Clone, Default)]
pub struct ControlSums {
    phase: BTreeMap<String, PhaseSums>,
    id_sq: f64,
    id_n: usize,
    full_sq: f64,
    full_n: usize,
    engaged_sq: f64,
    engaged_n: usize,
    /// Whether the current trial has had a decision at full torque scale.
    engaged: bool,
    impulse: BTreeMap<String, f64>,
    ood_s: BTreeMap<String, f64>,
    max_disengaged: f64,
    limits: BTreeMap<&'static str, usize>,
}

/// One decision's labels at its sample.
#[derive(Debug, Clone, Copy)]
pub struct Truth<'a> {
    pub activity: &'a str,
    pub ood: bool,
    pub phase: [Option<f32>; 2],
}

impl ControlSums {
    /// A new trial begins (its stream starts over: warm-up, hold, ramp).
    pub fn start_trial(&mut self) {
        self.engaged = false;
    }

    /// Adds one decision and its command.
    pub fn add(
        &mut self,
        d: &GateDecision,
        cmd: &Command,
        truth: Truth<'_>,
        profile: &TorqueProfile,
        held_s: f64,
    ) {
        self.engaged |= d.assist && d.torque_scale >= 1.0;
        for (k, (leg, l)) in Leg::BOTH.into_iter().zip(cmd.legs()).enumerate() {
            *self.limits.entry(l.limit.as_str()).or_default() += 1;
            if !d.assist {
                self.max_disengaged = self.max_disengaged.max(l.torque_nm.abs());
            }
            if truth.ood {
                continue;
            }
            let Some(true_phase) = truth.phase[k] else {
                continue;
            };
            let true_phase = f64::from(true_phase);
            let p = self.phase.entry(truth.activity.to_string()).or_default();
            match l.phase {
                Some(est) => {
                    p.sq[k] += exogate_control::phase::wrap(est - true_phase).powi(2);
                    p.n[k] += 1;
                }
                None => p.missing += 1,
            }
            if d.reason != Reason::WarmUp {
                let e2 = (l.torque_nm - profile.torque_at(leg, true_phase)).powi(2);
                self.id_sq += e2;
                self.id_n += 1;
                if d.assist && d.torque_scale >= 1.0 {
                    self.full_sq += e2;
                    self.full_n += 1;
                }
                if self.engaged {
                    self.engaged_sq += e2;
                    self.engaged_n += 1;
                }
            }
        }
        if truth.ood {
            let nm: f64 = cmd.legs().iter().map(|l| l.torque_nm).sum();
            *self.impulse.entry(truth.activity.to_string()).or_default() += nm * held_s;
            *self.ood_s.entry(truth.activity.to_string()).or_default() += held_s;
        }
    }

    /// The model's torque report.
    pub fn torque(&self, profile: &TorqueProfile) -> TorqueReport {
        let rmse = |sq: f64, n: usize| {
            if n == 0 {
                f64::NAN
            } else {
                100.0 * (sq / n as f64).sqrt() / profile.peak_nm()
            }
        };
        TorqueReport {
            id_rmse_pct_of_peak: rmse(self.id_sq, self.id_n),
            id_decisions: self.id_n,
            assisted_rmse_pct_of_peak: rmse(self.full_sq, self.full_n),
            assisted_decisions: self.full_n,
            engaged_rmse_pct_of_peak: rmse(self.engaged_sq, self.engaged_n),
            engaged_decisions: self.engaged_n,
            ood_impulse_total_nms: self.impulse.values().sum(),
            ood_impulse_nms: self.impulse.clone(),
            ood_seconds: self.ood_s.clone(),
            max_disengaged_nm: self.max_disengaged,
            limits: Limit::ALL
                .iter()
                .filter_map(|l| {
                    self.limits
                        .get(l.as_str())
                        .map(|&n| (l.as_str().to_string(), n))
                })
                .collect(),
        }
    }

    /// The phase part of the report.
    pub fn controller(&self, c: &EvalController) -> ControllerReport {
        let mut id = PhaseSums::default();
        for p in self.phase.values() {
            id.merge(p);
        }
        ControllerReport {
            phase_model: c.phase.key(),
            profile: c.profile.key(),
            phase: self
                .phase
                .iter()
                .map(|(a, p)| (a.clone(), p.stats()))
                .collect(),
            id_phase_rmse_pct: id.stats().rmse_pct,
        }
    }
}
