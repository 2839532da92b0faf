//! The torque command: the profile's torque at each leg's phase, switched off by the gate, then
//! held to the caps and the rise rate. One safety policy, enforced here for every decision:
//!
//! | rule | how |
//! |---|---|
//! | 0 N·m exactly while disengaged, at once | `assist = false` gives 0.0 before anything else; falls are never rate-limited |
//! | never negative | the curve is >= 0 and the result is clamped at 0 |
//! | never above the smallest of profile peak × mass, device cap, server cap | `min` of the three, the one that bound named |
//! | never rises faster than the profile's rate | against the last command, over the samples between the two decisions |
//! | a leg whose phase is unsure gets 0 N·m with the reason | no estimate (warm-up, a gap, a bad sample), spread or amplitude out of bounds, stride period outside the profile's range, phase running backwards |
//! | valid until the next decision, never past it | `valid_until_seq = seq + hop`; the clients drop to 0 N·m past it |
//!
//! A new version of the stream's profile fades in over the longest stride either version
//! accepts (at least one stride): the curve is the blend of both, every limit the stricter of
//! the two, and each command names both versions and the blend.

use std::sync::Arc;

use exogate_gate::gate::GateDecision;
use serde::Serialize;

use crate::phase::{Estimate, LegPhase, PhaseModel, PhaseTracker};
use crate::profile::{Leg, TorqueProfile};

/// What bound a leg's command (or why it is zero).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Limit {
    /// The profile's torque at the phase, times the gate's torque scale.
    None,
    /// The gate disengaged: 0 N·m.
    Disengaged,
    /// No phase estimate at this sample (the model's warm-up, a gap, a sample it could not use,
    /// or an estimate dropped before its decision): 0 N·m.
    NoPhase,
    /// The branches disagree (spread or amplitude out of bounds): 0 N·m.
    PhaseSpread,
    /// The stride period is outside the profile's range (or not measured yet): 0 N·m.
    StridePeriod,
    /// The phase runs backwards: 0 N·m.
    Backwards,
    /// Held at the profile's peak × body mass.
    ProfilePeak,
    /// Held at the device's cap.
    DeviceCap,
    /// Held at the server's `--max-torque-nm`.
    ServerCap,
    /// Held to the profile's rise rate.
    RiseRate,
}

impl Limit {
    pub const ALL: [Limit; 10] = [
        Limit::None,
        Limit::Disengaged,
        Limit::NoPhase,
        Limit::PhaseSpread,
        Limit::StridePeriod,
        Limit::Backwards,
        Limit::ProfilePeak,
        Limit::DeviceCap,
        Limit::ServerCap,
        Limit::RiseRate,
    ];

    pub fn as_str(self) -> &'static str {
        match self {
            Limit::None => "none",
            Limit::Disengaged => "disengaged",
            Limit::NoPhase => "no_phase",
            Limit::PhaseSpread => "phase_spread",
            Limit::StridePeriod => "stride_period",
            Limit::Backwards => "backwards",
            Limit::ProfilePeak => "profile_peak",
            Limit::DeviceCap => "device_cap",
            Limit::ServerCap => "server_cap",
            Limit::RiseRate => "rise_rate",
        }
    }

    pub fn index(self) -> usize {
        self as usize
    }

    /// Whether the leg gets no torque at all because of it.
    pub fn zeroes(self) -> bool {
        matches!(
            self,
            Limit::Disengaged
                | Limit::NoPhase
                | Limit::PhaseSpread
                | Limit::StridePeriod
                | Limit::Backwards
        )
    }
}

/// One leg's command.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct LegCommand {
    pub phase: Option<f64>,
    pub phase_spread: Option<f64>,
    pub stride_hz: Option<f64>,
    /// The profile's torque at the phase (the blend during a fade), before the gate and limits.
    pub profile_torque_nm: f64,
    /// What the device is to apply.
    pub torque_nm: f64,
    pub limit: Limit,
}

impl LegCommand {
    fn zero(limit: Limit, phase: Option<&LegPhase>) -> Self {
        Self {
            phase: phase.map(|p| p.phase),
            phase_spread: phase.map(|p| p.spread),
            stride_hz: phase.and_then(|p| p.stride_hz),
            profile_torque_nm: 0.0,
            torque_nm: 0.0,
            limit,
        }
    }
}

/// Which profile version(s) a command's torque came from.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ProfileUse {
    pub name: String,
    pub version: u32,
    /// During a fade: the version it fades from.
    pub from_version: Option<u32>,
    /// The weight of `version` in the curve (1 outside a fade).
    pub blend: f64,
}

/// The command of one decision.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Command {
    pub seq: u64,
    /// The last sample the command holds for; past it the device applies 0 N·m.
    pub valid_until_seq: u64,
    pub left: LegCommand,
    pub right: LegCommand,
    pub profile: ProfileUse,
}

impl Command {
    pub fn legs(&self) -> [&LegCommand; 2] {
        [&self.left, &self.right]
    }
}

/// The server's own limits, over every profile.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ControllerConfig {
    /// `--max-torque-nm`: no command is ever above it.
    pub max_torque_nm: f64,
    /// Phase estimates kept waiting for their decision (see [`PhaseTracker::new`]).
    pub max_pending: usize,
    /// Smallest mean-vector length of the branches' (sin, cos) at which a phase is used.
    pub min_amplitude: f64,
}

impl Default for ControllerConfig {
    fn default() -> Self {
        Self {
            max_torque_nm: 30.0,
            // 11.7 s at 175 Hz: far more than a stream's real-time budget lets it send ahead of
            // its decisions (a window and --burst-s), about 100 KB of estimates at most.
            max_pending: 1024,
            min_amplitude: 0.5,
        }
    }
}

#[derive(Debug, Clone)]
struct Fade {
    from: Arc<TorqueProfile>,
    /// The first sample of the fade (set by the first decision after the change).
    start: Option<u64>,
    samples: u64,
}

/// One stream's controller: its phase tracker, its profile, and the last command.
#[derive(Debug)]
pub struct Controller {
    tracker: PhaseTracker,
    profile: Arc<TorqueProfile>,
    fade: Option<Fade>,
    cfg: ControllerConfig,
    hop: u64,
    fs: f64,
    /// The last command's sample and torques (for the rise rate).
    last: Option<(u64, [f64; 2])>,
}

impl Controller {
    pub fn new(
        model: Arc<PhaseModel>,
        profile: Arc<TorqueProfile>,
        cfg: ControllerConfig,
        hop: usize,
    ) -> Self {
        let fs = model.sample_rate_hz();
        Self {
            tracker: PhaseTracker::new(model, cfg.max_pending),
            profile,
            fade: None,
            cfg,
            hop: hop.max(1) as u64,
            fs,
            last: None,
        }
    }

    pub fn tracker(&self) -> &PhaseTracker {
        &self.tracker
    }

    pub fn profile(&self) -> &Arc<TorqueProfile> {
        &self.profile
    }

    /// Samples as they arrive (before the gate has decided on them).
    pub fn push_frames(&mut self, seq: u64, samples: &[f32]) {
        self.tracker.push_frames(seq, samples);
    }

    /// A whole window as it arrives.
    pub fn push_window(&mut self, seq: u64, data: &[f32]) {
        self.tracker.push_window(seq, data);
    }

    /// Moves to `next` (a new version of the profile, or another profile), fading over the
    /// longest stride either accepts. A change during a fade fades from where the curve is
    /// going (the newer version), so no version is ever blended with more than one other.
    pub fn set_profile(&mut self, next: Arc<TorqueProfile>) {
        if Arc::ptr_eq(&next, &self.profile) || *next == *self.profile {
            return;
        }
        let longest = self
            .profile
            .stride_period_s
            .max
            .max(next.stride_period_s.max);
        let from = std::mem::replace(&mut self.profile, next);
        self.fade = Some(Fade {
            from,
            start: None,
            samples: (longest * self.fs).ceil().max(1.0) as u64,
        });
    }

    /// The command that goes with the gate's decision `d`.
    pub fn command(&mut self, d: &GateDecision) -> Command {
        let estimate = self.tracker.take_at(d.seq);
        self.command_at(d, estimate.as_ref())
    }

    /// The command for `d` given the phase estimate at its sample (what [`Controller::command`]
    /// looks up in the tracker; tests give their own).
    pub fn command_at(&mut self, d: &GateDecision, estimate: Option<&Estimate>) -> Command {
        let seq = d.seq;
        let (blend, from) = self.blend_at(seq);
        let profile = ProfileUse {
            name: self.profile.name.clone(),
            version: self.profile.version,
            from_version: from.as_ref().map(|f| f.version),
            blend,
        };
        let dt = match self.last {
            Some((last_seq, _)) if seq > last_seq => (seq - last_seq) as f64 / self.fs,
            Some(_) => 0.0,
            // The stream starts at 0 N·m, one hop before its first command.
            None => self.hop as f64 / self.fs,
        };
        let prev = self.last.map_or([0.0; 2], |(_, t)| t);
        let mut legs = [LegCommand::zero(Limit::Disengaged, None); 2];
        for (k, leg) in Leg::BOTH.into_iter().enumerate() {
            legs[k] = self.leg(d, leg, estimate, from.as_deref(), blend, prev[k], dt);
        }
        self.last = Some((seq, [legs[0].torque_nm, legs[1].torque_nm]));
        Command {
            seq,
            valid_until_seq: seq.saturating_add(self.hop),
            left: legs[0],
            right: legs[1],
            profile,
        }
    }

    /// A disengaging last word at `seq` (the stream ends): 0 N·m on both legs.
    pub fn last_word(&self, seq: u64) -> Command {
        let zero = LegCommand::zero(Limit::Disengaged, None);
        Command {
            seq,
            valid_until_seq: seq,
            left: zero,
            right: zero,
            profile: ProfileUse {
                name: self.profile.name.clone(),
                version: self.profile.version,
                from_version: None,
                blend: 1.0,
            },
        }
    }

    /// The blend weight of the current profile at `seq`, and the version it fades from.
    fn blend_at(&mut self, seq: u64) -> (f64, Option<Arc<TorqueProfile>>) {
        let Some(fade) = &mut self.fade else {
            return (1.0, None);
        };
        let start = *fade.start.get_or_insert(seq);
        let w = (seq.saturating_sub(start) as f64 / fade.samples as f64).min(1.0);
        if w >= 1.0 {
            self.fade = None;
            return (1.0, None);
        }
        (w, Some(fade.from.clone()))
    }

    #[allow(clippy::too_many_arguments)]
    fn leg(
        &self,
        d: &GateDecision,
        leg: Leg,
        estimate: Option<&Estimate>,
        from: Option<&TorqueProfile>,
        blend: f64,
        prev: f64,
        dt: f64,
    ) -> LegCommand {
        let k = leg as usize;
        let phase = estimate.and_then(|e| e.legs.as_ref()).map(|l| l[k]);
        if !d.assist {
            return LegCommand::zero(Limit::Disengaged, phase.as_ref());
        }
        let Some(p) = phase else {
            return LegCommand::zero(Limit::NoPhase, None);
        };
        let now = &*self.profile;
        // During a fade every limit is the stricter of the two versions'.
        let strict = |f: fn(&TorqueProfile) -> f64, pick: fn(f64, f64) -> f64| match from {
            Some(old) => pick(f(now), f(old)),
            None => f(now),
        };
        let max_spread = strict(|pr| pr.max_phase_spread, f64::min);
        if p.spread > max_spread || p.amplitude < self.cfg.min_amplitude || !p.spread.is_finite() {
            return LegCommand::zero(Limit::PhaseSpread, Some(&p));
        }
        let Some(hz) = p.stride_hz else {
            return LegCommand::zero(Limit::StridePeriod, Some(&p));
        };
        let shortest = strict(|pr| pr.stride_period_s.min, f64::max);
        let longest = strict(|pr| pr.stride_period_s.max, f64::min);
        if hz <= -1.0 / longest {
            return LegCommand::zero(Limit::Backwards, Some(&p));
        }
        if !(hz > 0.0 && (shortest..=longest).contains(&(1.0 / hz))) {
            return LegCommand::zero(Limit::StridePeriod, Some(&p));
        }
        let curve = |prof: &TorqueProfile| prof.torque_at(leg, p.phase);
        let profile_torque = match from {
            Some(old) => (1.0 - blend) * curve(old) + blend * curve(now),
            None => curve(now),
        };
        let peak = match from {
            Some(old) => (1.0 - blend) * old.peak_nm() + blend * now.peak_nm(),
            None => now.peak_nm(),
        };
        let scale = if d.torque_scale.is_finite() {
            d.torque_scale.clamp(0.0, 1.0)
        } else {
            0.0
        };
        let mut torque = profile_torque * scale;
        let mut limit = Limit::None;
        for (cap, why) in [
            (peak, Limit::ProfilePeak),
            (strict(|pr| pr.device_cap_nm, f64::min), Limit::DeviceCap),
            (self.cfg.max_torque_nm, Limit::ServerCap),
        ] {
            if torque > cap {
                torque = cap;
                limit = why;
            }
        }
        let rate = strict(|pr| pr.rise_rate_nm_per_s, f64::min);
        let ceiling = prev + rate * dt;
        if torque > ceiling {
            torque = ceiling;
            limit = Limit::RiseRate;
        }
        // `max` also turns a NaN into 0.
        let torque = torque.max(0.0);
        LegCommand {
            phase: Some(p.phase),
            phase_spread: Some(p.spread),
            stride_hz: Some(hz),
            profile_torque_nm: profile_torque,
            torque_nm: torque,
            limit,
        }
    }
}

#[cfg(test)]
#[path = "command_tests.rs"]
mod tests;
