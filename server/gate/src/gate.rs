//! The gate decision: assist or disengage, with a reason and a torque scale.
//!
//! Rules (safe means disengaged):
//! - anything but an in-distribution verdict disengages at once (torque scale 0);
//! - after a disengagement, the verdict must stay in distribution for `hold_s` seconds of stream
//!   time before the gate re-engages (reason `Hold` meanwhile);
//! - once re-engaged, the torque scale ramps linearly from 0 to 1 over `ramp_s` seconds: the
//!   smooth transition the paper names as future work instead of a hard switch.
//!
//! Time is the stream's own sample clock (`seq / sample_rate`), not the wall clock, so offline
//! evaluation, the simulator and the server decide identically.

use serde::{Deserialize, Serialize};

// Hold and ramp are what a bundle's manifest carries (`decision`); the type lives there.
pub use crate::manifest::GateConfig;
use crate::manifest::Manifest;

/// Why a decision is what it is. Mirrors `exogate.v1.Reason`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Reason {
    InDistribution,
    OutOfDistribution,
    WarmUp,
    SensorFault,
    InvalidInput,
    Deadline,
    ModelError,
    Draining,
    Hold,
    /// The stream sent faster than real time, or the server refused the work under overload.
    Overload,
}

impl Reason {
    pub const ALL: [Reason; 10] = [
        Self::InDistribution,
        Self::OutOfDistribution,
        Self::WarmUp,
        Self::SensorFault,
        Self::InvalidInput,
        Self::Deadline,
        Self::ModelError,
        Self::Draining,
        Self::Hold,
        Self::Overload,
    ];

    /// The reason's place in [`Reason::ALL`] (for tables indexed by reason).
    pub fn index(self) -> usize {
        self as usize
    }

    pub fn as_str(self) -> &'static str {
        match self {
            Self::InDistribution => "in_distribution",
            Self::OutOfDistribution => "out_of_distribution",
            Self::WarmUp => "warm_up",
            Self::SensorFault => "sensor_fault",
            Self::InvalidInput => "invalid_input",
            Self::Deadline => "deadline",
            Self::ModelError => "model_error",
            Self::Draining => "draining",
            Self::Hold => "hold",
            Self::Overload => "overload",
        }
    }
}

impl std::fmt::Display for Reason {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

/// The server's say over hold and ramp: a value given here (a `--hold-s` / `--ramp-s` flag) wins;
/// otherwise the bundle's `decision` applies, and without one the defaults of [`GateConfig`].
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct GateOverrides {
    pub hold_s: Option<f64>,
    pub ramp_s: Option<f64>,
}

impl GateOverrides {
    /// No override: every model runs with its bundle's hold and ramp.
    pub const NONE: Self = Self {
        hold_s: None,
        ramp_s: None,
    };

    /// The hold and ramp in force for streams of the model with this manifest.
    pub fn resolve(&self, manifest: &Manifest) -> GateConfig {
        let bundle = manifest.decision.unwrap_or_default();
        GateConfig {
            hold_s: self.hold_s.unwrap_or(bundle.hold_s),
            ramp_s: self.ramp_s.unwrap_or(bundle.ramp_s),
        }
    }
}

/// The engagement state of one stream.
#[derive(Debug, Clone, Default)]
pub struct GateState {
    /// Stream time since which every verdict was in distribution.
    id_since: Option<f64>,
    /// Stream time at which the gate re-engaged (ramp start).
    engaged_at: Option<f64>,
}

/// What the state machine says for one verdict.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Engagement {
    pub assist: bool,
    pub torque_scale: f64,
    pub reason: Reason,
}

impl GateState {
    /// Disengages: any later in-distribution verdict starts the hold time from scratch.
    pub fn disengage(&mut self) {
        self.id_since = None;
        self.engaged_at = None;
    }

    /// One verdict at stream time `t` (seconds). `reason` is used when `in_distribution` is false.
    pub fn step(
        &mut self,
        cfg: &GateConfig,
        t: f64,
        in_distribution: bool,
        reason: Reason,
    ) -> Engagement {
        if !in_distribution {
            self.disengage();
            return Engagement {
                assist: false,
                torque_scale: 0.0,
                reason,
            };
        }
        let since = *self.id_since.get_or_insert(t);
        if self.engaged_at.is_none() && t - since >= cfg.hold_s {
            self.engaged_at = Some(t);
        }
        let scale = match self.engaged_at {
            None => 0.0,
            Some(_) if cfg.ramp_s <= 0.0 => 1.0,
            Some(e) => ((t - e) / cfg.ramp_s).clamp(0.0, 1.0),
        };
        if scale > 0.0 {
            Engagement {
                assist: true,
                torque_scale: scale,
                reason: Reason::InDistribution,
            }
        } else {
            Engagement {
                assist: false,
                torque_scale: 0.0,
                reason: Reason::Hold,
            }
        }
    }
}

/// One gate decision, transport-free (the server maps it onto `exogate.v1.Decision`).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct GateDecision {
    pub seq: u64,
    pub score: Option<f64>,
    pub filtered_score: Option<f64>,
    pub threshold: f64,
    pub p_ood: Option<f64>,
    /// The estimator's verdict alone (filtered score > threshold), before hold and ramp; `None`
    /// when there is no filtered score. Offline metrics use this.
    pub ood: Option<bool>,
    pub assist: bool,
    pub torque_scale: f64,
    pub reason: Reason,
    pub detail: String,
}

#[cfg(test)]
mod tests {
    use super::*;

    const RATE: f64 = 175.0;

    fn run(cfg: GateConfig, verdicts: &[bool]) -> Vec<Engagement> {
        let mut g = GateState::default();
        verdicts
            .iter()
            .enumerate()
            .map(|(i, &id)| g.step(&cfg, i as f64 / RATE, id, Reason::OutOfDistribution))
            .collect()
    }

    #[test]
    fn ood_disengages_at_once() {
        let cfg = GateConfig {
            hold_s: 0.0,
            ramp_s: 0.0,
        };
        let e = run(cfg, &[true, true, false, true]);
        assert!(e[1].assist && e[1].torque_scale == 1.0);
        assert_eq!(
            (e[2].assist, e[2].torque_scale, e[2].reason),
            (false, 0.0, Reason::OutOfDistribution)
        );
        assert!(e[3].assist, "hold 0 re-engages at the next ID verdict");
    }

    #[test]
    fn hold_then_linear_ramp_timing() {
        let cfg = GateConfig::default(); // hold 0.5 s, ramp 0.5 s
        let e = run(cfg, &[true; 200]);
        let hold_samples = (0.5 * RATE).ceil() as usize; // 88: first t >= 0.5 s is sample 88
        for (i, x) in e.iter().enumerate().take(hold_samples + 1) {
            assert_eq!((x.assist, x.reason), (false, Reason::Hold), "sample {i}");
        }
        // Ramp starts at sample 88 (t = 0.502857 s) and reaches 1 after 0.5 s more.
        let t_e = hold_samples as f64 / RATE;
        for (i, x) in e.iter().enumerate().skip(hold_samples + 1) {
            let want = ((i as f64 / RATE - t_e) / 0.5).clamp(0.0, 1.0);
            assert!(
                (x.torque_scale - want).abs() < 1e-12,
                "sample {i}: {} vs {want}",
                x.torque_scale
            );
            assert!(x.assist);
        }
        assert_eq!(e[199].torque_scale, 1.0);
        assert!(
            e[hold_samples + 44].torque_scale < 0.51 && e[hold_samples + 44].torque_scale > 0.49
        );
    }

    #[test]
    fn a_single_ood_verdict_restarts_the_hold() {
        let cfg = GateConfig {
            hold_s: 0.1,
            ramp_s: 0.0,
        };
        let mut v = vec![true; 30];
        v[20] = false;
        let e = run(cfg, &v);
        let first_assist = e.iter().position(|x| x.assist).unwrap_or(usize::MAX);
        assert_eq!(first_assist, 18); // 18 / 175 = 0.1029 >= 0.1
        assert!(!e[20].assist);
        assert!(!e[21].assist && e[21].reason == Reason::Hold);
        assert!(
            e[29].reason == Reason::Hold,
            "0.1 s = 17.5 samples not yet elapsed since 21"
        );
    }
}
