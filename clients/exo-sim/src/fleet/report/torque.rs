//! The controller's torque in the fleet report, per action group of Table III: what the gate's
//! misses delivered during OOD (the impulse, N·m·s, both legs, each decision's torque held for
//! a hop), the phase error against the generator's truth on ID, the torque error against the
//! profile's curve at the true phase on ID (when the profile file is known), and the largest
//! torque of a disengaged decision (0). Conventions of `exogate eval` (`server/eval/src/control.rs`).

use exogate_client::Reason;
use exogate_control::{Leg, TorqueProfile};
use serde::Serialize;

use super::Record;
use crate::fleet::groups::Group;

/// One action group's torque figures.
#[derive(Debug, Clone, Serialize)]
pub struct TorqueGroup {
    pub group: Group,
    pub title: &'static str,
    pub decisions: usize,
    pub ood_impulse_nms: f64,
    pub ood_seconds: f64,
    /// Circular phase RMSE on ID decisions, % of a stride (`None`: no labelled phase).
    pub id_phase_rmse_pct: Option<f64>,
    /// Torque RMSE against the profile at the true phase on ID decisions after warm-up, % of
    /// the profile's peak (`None`: the profile's curve is not known to the simulator).
    pub id_torque_rmse_pct_of_peak: Option<f64>,
}

/// A model's torque figures.
#[derive(Debug, Clone, Serialize)]
pub struct TorqueReport {
    pub profile: String,
    pub groups: Vec<TorqueGroup>,
    pub ood_impulse_total_nms: f64,
    pub id_phase_rmse_pct: Option<f64>,
    pub id_torque_rmse_pct_of_peak: Option<f64>,
    /// The largest torque of any disengaged decision (the server's promise: 0).
    pub max_disengaged_nm: f64,
}

#[derive(Debug, Default, Clone, Copy)]
struct Sums {
    n: usize,
    impulse: f64,
    ood_s: f64,
    phase_sq: f64,
    phase_n: usize,
    torque_sq: f64,
    torque_n: usize,
}

impl Sums {
    fn add(&mut self, r: &Record, t: [f64; 2], held_s: f64, curve: Option<&TorqueProfile>) {
        self.n += 1;
        if r.label {
            self.impulse += (t[0] + t[1]) * held_s;
            self.ood_s += held_s;
            return;
        }
        for (k, leg) in Leg::BOTH.into_iter().enumerate() {
            let Some(truth) = r.true_phase[k] else {
                continue;
            };
            let truth = f64::from(truth);
            if let Some(est) = r.phase[k] {
                self.phase_sq += exogate_control::phase::wrap(est - truth).powi(2);
                self.phase_n += 1;
            }
            if let Some(p) = curve
                && r.reason != Reason::WarmUp
            {
                self.torque_sq += (t[k] - p.torque_at(leg, truth)).powi(2);
                self.torque_n += 1;
            }
        }
    }

    fn merge(&mut self, o: &Sums) {
        self.n += o.n;
        self.impulse += o.impulse;
        self.ood_s += o.ood_s;
        self.phase_sq += o.phase_sq;
        self.phase_n += o.phase_n;
        self.torque_sq += o.torque_sq;
        self.torque_n += o.torque_n;
    }

    fn phase_rmse(&self) -> Option<f64> {
        (self.phase_n > 0).then(|| 100.0 * (self.phase_sq / self.phase_n as f64).sqrt())
    }

    fn torque_rmse(&self, curve: Option<&TorqueProfile>) -> Option<f64> {
        let p = curve?;
        (self.torque_n > 0)
            .then(|| 100.0 * (self.torque_sq / self.torque_n as f64).sqrt() / p.peak_nm())
    }
}

/// The torque report of one model's records (`None` when no decision carried a command).
pub(super) fn report(
    recs: &[&Record],
    profile: &str,
    held_s: f64,
    curve: Option<&TorqueProfile>,
) -> Option<TorqueReport> {
    let mut by = [Sums::default(); Group::ALL.len()];
    let mut max_disengaged: f64 = 0.0;
    let mut any = false;
    for r in recs {
        let Some(t) = r.torque_nm else { continue };
        any = true;
        if !r.assist {
            max_disengaged = max_disengaged.max(t[0].abs()).max(t[1].abs());
        }
        let g = Group::ALL.iter().position(|&g| g == r.group).unwrap_or(0);
        by[g].add(r, t, held_s, curve);
    }
    if !any {
        return None;
    }
    let mut all = Sums::default();
    let groups = Group::ALL
        .iter()
        .zip(&by)
        .filter(|(_, s)| s.n > 0)
        .map(|(&g, s)| {
            all.merge(s);
            TorqueGroup {
                group: g,
                title: g.title(),
                decisions: s.n,
                ood_impulse_nms: s.impulse,
                ood_seconds: s.ood_s,
                id_phase_rmse_pct: s.phase_rmse(),
                id_torque_rmse_pct_of_peak: s.torque_rmse(curve),
            }
        })
        .collect();
    Some(TorqueReport {
        profile: profile.to_string(),
        groups,
        ood_impulse_total_nms: all.impulse,
        id_phase_rmse_pct: all.phase_rmse(),
        id_torque_rmse_pct_of_peak: all.torque_rmse(curve),
        max_disengaged_nm: max_disengaged,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::fleet::report::record::tests::rec;

    #[test]
    fn impulse_phase_and_torque_errors_by_group() {
        let profile: TorqueProfile = serde_json::from_str(
            r#"{"format": "exogate-torque-profile", "format_version": 1, "name": "p", "version": 1,
                "devices": ["*"], "body_mass_kg": 70, "peak_torque_nm_per_kg": 0.3,
                "rise_rate_nm_per_s": 150, "device_cap_nm": 25}"#,
        )
        .expect("profile");
        // An OOD decision the gate missed: 10 + 6 N·m held 10 / 175 s.
        let mut ood = rec(Reason::InDistribution, Some(0.1));
        ood.assist = true;
        ood.torque_nm = Some([10.0, 6.0]);
        ood.group = Group::Stairs;
        // An ID decision: the phase 0.02 off on the left, the torque 1 N·m off the curve.
        let mut id = rec(Reason::InDistribution, Some(0.1));
        id.label = false;
        id.assist = true;
        let t = profile.torque_at(Leg::Left, 0.5);
        id.torque_nm = Some([t + 1.0, t + 1.0]);
        id.phase = [Some(0.52), Some(0.5)];
        id.true_phase = [Some(0.5), Some(0.5)];
        // A disengaged one: 0 N·m.
        let mut off = rec(Reason::OutOfDistribution, Some(2.0));
        off.torque_nm = Some([0.0, 0.0]);
        let recs = [&ood, &id, &off];
        let r = report(&recs, "p", 10.0 / 175.0, Some(&profile)).expect("a report");
        assert!((r.ood_impulse_total_nms - 16.0 * 10.0 / 175.0).abs() < 1e-12);
        let stairs = r
            .groups
            .iter()
            .find(|g| g.group == Group::Stairs)
            .expect("stairs");
        assert_eq!(stairs.decisions, 1);
        let walking = r
            .groups
            .iter()
            .find(|g| g.group == Group::LevelWalking)
            .expect("walk");
        let phase = walking.id_phase_rmse_pct.expect("phase");
        assert!(
            (phase - 100.0 * (0.02f64.powi(2) / 2.0).sqrt()).abs() < 1e-9,
            "{phase}"
        );
        let torque = walking.id_torque_rmse_pct_of_peak.expect("torque");
        assert!((torque - 100.0 / 21.0).abs() < 1e-9, "{torque}");
        assert_eq!(r.max_disengaged_nm, 0.0);
        // Without commands, no report.
        assert!(report(&[&rec(Reason::Hold, None)], "p", 0.05, None).is_none());
    }
}
