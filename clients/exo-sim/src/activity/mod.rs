//! Activities, conditions, and the kinematic templates ("motions") they are built from.
//!
//! Angles are in degrees. Per leg: `hip` is the thigh angle from the downward vertical (+ = knee
//! forward, i.e. hip flexion with an upright trunk), `knee` the knee flexion (+), `ankle` the
//! ankle angle (+ dorsiflexion, - plantarflexion, 0 = neutral standing, the device convention),
//! `abd` the leg abduction (+ = foot outwards), `axial` the shank's rotation about its long axis.
//! The shank angle from vertical is `hip - knee` (+ = ankle ahead of the knee).
//!
//! Keypoint tables give `(percent of cycle, hip, knee, ankle)`; 0 % is the foot contact (heel
//! strike) of that leg for gaits. Sources are named at each table.
//!
//! Layout: this module holds the types ([`Activity`], [`Condition`], [`Motion`], ...) and
//! [`build_motion`], which hands each activity to its own function, one file per family:
//! `gait` (walking, jogging, skipping, side shuffle, stairs), `posture` (standing, sitting, the
//! chair loop, seated tasks, hanging, lying), `exercise` (squats, lunges, jumps, kicks, everyday
//! tasks). `tables` has the keypoint tables (re-exported here), `shape` the building blocks they
//! share (the standing skeleton, subject amplitude and style, actuation).

mod exercise;
mod gait;
mod posture;
mod shape;
mod tables;

use rand::Rng;
use serde::{Deserialize, Serialize};

use crate::curve::{Fourier, SmoothNoise};
use crate::subject::Subject;

pub use shape::subject_style;
pub use tables::*;

/// What the subject does. `name()` is the label written to the data.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Activity {
    Walk,
    Jog,
    Standing,
    Sitting,
    SitToStand,
    StandToSit,
    SeatedFootTapping,
    SeatedLegSwing,
    Squat,
    Lunge,
    ToeRaise,
    JumpInPlace,
    JumpingJack,
    Skipping,
    BackwardWalk,
    SideShuffle,
    WeightShift,
    Kick,
    StairAscent,
    StairDescent,
    LowStairAscent,
    LowStairDescent,
    Hanging,
    LyingDown,
    ObjectPickup,
    PedalBin,
    CurbStep,
    SingleLegStance,
    /// A composite chair task: sitting, sit-to-stand, standing, stand-to-sit in a loop. Its
    /// samples are labelled with those four activities, never with `chair`.
    Chair,
    /// The blend between two course stations (label only).
    Transition,
}

impl Activity {
    /// Every activity that can be generated (all but the label-only `Transition`).
    pub const ALL: [Activity; 29] = [
        Activity::Walk,
        Activity::Jog,
        Activity::Standing,
        Activity::Sitting,
        Activity::SitToStand,
        Activity::StandToSit,
        Activity::SeatedFootTapping,
        Activity::SeatedLegSwing,
        Activity::Squat,
        Activity::Lunge,
        Activity::ToeRaise,
        Activity::JumpInPlace,
        Activity::JumpingJack,
        Activity::Skipping,
        Activity::BackwardWalk,
        Activity::SideShuffle,
        Activity::WeightShift,
        Activity::Kick,
        Activity::StairAscent,
        Activity::StairDescent,
        Activity::LowStairAscent,
        Activity::LowStairDescent,
        Activity::Hanging,
        Activity::LyingDown,
        Activity::ObjectPickup,
        Activity::PedalBin,
        Activity::CurbStep,
        Activity::SingleLegStance,
        Activity::Chair,
    ];

    pub fn name(self) -> &'static str {
        match self {
            Activity::Walk => "walk",
            Activity::Jog => "jog",
            Activity::Standing => "standing",
            Activity::Sitting => "sitting",
            Activity::SitToStand => "sit_to_stand",
            Activity::StandToSit => "stand_to_sit",
            Activity::SeatedFootTapping => "seated_foot_tapping",
            Activity::SeatedLegSwing => "seated_leg_swing",
            Activity::Squat => "squat",
            Activity::Lunge => "lunge",
            Activity::ToeRaise => "toe_raise",
            Activity::JumpInPlace => "jump_in_place",
            Activity::JumpingJack => "jumping_jack",
            Activity::Skipping => "skipping",
            Activity::BackwardWalk => "backward_walk",
            Activity::SideShuffle => "side_shuffle",
            Activity::WeightShift => "weight_shift",
            Activity::Kick => "kick",
            Activity::StairAscent => "stair_ascent",
            Activity::StairDescent => "stair_descent",
            Activity::LowStairAscent => "low_stair_ascent",
            Activity::LowStairDescent => "low_stair_descent",
            Activity::Hanging => "hanging",
            Activity::LyingDown => "lying_down",
            Activity::ObjectPickup => "object_pickup",
            Activity::PedalBin => "pedal_bin",
            Activity::CurbStep => "curb_step",
            Activity::SingleLegStance => "single_leg_stance",
            Activity::Chair => "chair",
            Activity::Transition => "transition",
        }
    }

    pub fn from_name(name: &str) -> Option<Activity> {
        Activity::ALL
            .iter()
            .copied()
            .chain(std::iter::once(Activity::Transition))
            .find(|a| a.name() == name)
    }

    /// Ground truth as in the paper: walking or jogging (two or more steps) is ID, all else OOD.
    pub fn is_ood(self) -> bool {
        !matches!(self, Activity::Walk | Activity::Jog)
    }

    /// Frequency band (Hz) of the slow random joint perturbations: for gaits 0.1-1.5 Hz
    /// (stride-to-stride differences), for still postures 0.03-0.3 Hz (postural drift: quiet
    /// standing sway is mostly below 0.5 Hz, Winter 1995), for exercises 0.05-0.6 Hz.
    pub fn noise_band(self) -> (f64, f64) {
        match self {
            a if a.is_cyclic() => (0.1, 1.5),
            Activity::Standing
            | Activity::Sitting
            | Activity::LyingDown
            | Activity::Hanging
            | Activity::SingleLegStance
            | Activity::WeightShift
            | Activity::PedalBin
            | Activity::Chair
            | Activity::SeatedFootTapping => (0.03, 0.3),
            _ => (0.05, 0.6),
        }
    }

    /// Whether per-sample gait phase is labelled (cyclic locomotion with foot contacts).
    pub fn is_cyclic(self) -> bool {
        matches!(
            self,
            Activity::Walk
                | Activity::Jog
                | Activity::BackwardWalk
                | Activity::Skipping
                | Activity::SideShuffle
                | Activity::StairAscent
                | Activity::StairDescent
                | Activity::LowStairAscent
                | Activity::LowStairDescent
        )
    }
}

/// Where a trial was recorded.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Setting {
    Treadmill,
    Overground,
    Lab,
    Course,
}

impl Setting {
    pub fn name(self) -> &'static str {
        match self {
            Setting::Treadmill => "treadmill",
            Setting::Overground => "overground",
            Setting::Lab => "lab",
            Setting::Course => "course",
        }
    }
}

/// The condition of a trial or station.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Condition {
    pub setting: Setting,
    pub actuated: bool,
    /// Walking/jogging speed, m/s (0 for stationary tasks; the natural speed for stairs etc.).
    pub speed_mps: f64,
    /// Surface incline, deg (+ uphill).
    pub incline_deg: f64,
}

impl Condition {
    pub fn new(setting: Setting, actuated: bool, speed_mps: f64, incline_deg: f64) -> Self {
        Condition {
            setting,
            actuated,
            speed_mps,
            incline_deg,
        }
    }
    pub fn still(setting: Setting, actuated: bool) -> Self {
        Condition::new(setting, actuated, 0.0, 0.0)
    }
}

/// Per-leg joint curves over the leg's cycle phase.
#[derive(Debug, Clone, PartialEq)]
pub struct LegCurves {
    pub hip: Fourier,
    pub knee: Fourier,
    pub ankle: Fourier,
    pub abd: Fourier,
    pub axial: Fourier,
}

/// Body vertical displacement.
#[derive(Debug, Clone, PartialEq)]
pub enum Vertical {
    /// A smooth curve over the cycle (m).
    Curve(Fourier),
    /// Hopping: ballistic flights `(takeoff, landing)` in cycle phase (all of equal duration),
    /// half-sine ground contacts between them.
    Hop(Vec<(f64, f64)>),
}

/// A kinematic motion: what an activity looks like for one subject in one condition.
#[derive(Debug, Clone, PartialEq)]
pub struct Motion {
    pub activity: Activity,
    /// Cycle duration, s.
    pub period: f64,
    /// Cycle-phase offsets of the left and right leg.
    pub offsets: [f64; 2],
    pub legs: [LegCurves; 2],
    /// Phase warp `psi = phi + warp(phi)` that moves the template's toe-off to the subject's
    /// stance fraction (see `curve::stance_warp`).
    pub warp: Fourier,
    pub vertical: Vertical,
    /// Body lateral (+ right) and fore-aft displacement (m) over the (left leg's) cycle.
    pub lateral: Fourier,
    pub fore: Fourier,
    /// Whole-body pitch over the cycle, deg (90 = lying supine, feet forward).
    pub pitch: Fourier,
    /// Foot impacts per leg: (leg cycle phase, peak g).
    pub impacts: Vec<(f64, f64)>,
    /// Impacts of the left leg only / right only (for asymmetric tasks): (phase, g, leg).
    pub impacts_leg: Vec<(f64, f64, usize)>,
    /// Toe-off in cycle phase (gaits), for tests and documentation.
    pub toe_off: Option<f64>,
    /// Stride-to-stride variability of the cycle frequency (relative RMS).
    pub freq_var: f64,
    /// RMS of the smooth random perturbation added to each joint angle (deg).
    pub joint_noise_deg: f64,
    /// RMS of the smooth random body sway (m).
    pub sway_m: f64,
    /// Activity by cycle phase for composite tasks: (end phase, activity), increasing ends.
    pub sub_labels: Vec<(f64, Activity)>,
}

impl Motion {
    /// Applies [`Fourier::lowpass`] at `fc` Hz to every curve of the motion.
    pub fn smoothed(mut self, fc: f64) -> Motion {
        let p = self.period;
        for l in self.legs.iter_mut() {
            for c in [
                &mut l.hip,
                &mut l.knee,
                &mut l.ankle,
                &mut l.abd,
                &mut l.axial,
            ] {
                *c = c.lowpass(p, fc);
            }
        }
        if let Vertical::Curve(c) = &mut self.vertical {
            *c = c.lowpass(p, fc);
        }
        self.lateral = self.lateral.lowpass(p, fc);
        self.fore = self.fore.lowpass(p, fc);
        self.pitch = self.pitch.lowpass(p, fc);
        self
    }

    /// The label of this motion at cycle phase `phi` (left leg).
    pub fn label_at(&self, phi: f64) -> Activity {
        if self.sub_labels.is_empty() {
            return self.activity;
        }
        let x = phi.rem_euclid(1.0);
        for &(end, a) in &self.sub_labels {
            if x < end {
                return a;
            }
        }
        self.sub_labels[self.sub_labels.len() - 1].1
    }
}

/// Builds the motion of `activity` for `subj` in `cond`. `rng` draws the trial's own variation
/// (period within the activity's usual range, variant of a posture, ...).
pub fn build_motion(
    activity: Activity,
    cond: &Condition,
    subj: &Subject,
    rng: &mut impl Rng,
) -> Motion {
    match activity {
        Activity::Walk => gait::walk(cond, subj),
        Activity::BackwardWalk => gait::backward_walk(cond, subj),
        Activity::Jog => gait::jog(cond, subj),
        Activity::Standing => posture::standing(rng),
        Activity::SingleLegStance => posture::single_leg_stance(rng),
        Activity::Sitting => posture::sitting(rng),
        Activity::SitToStand | Activity::StandToSit | Activity::Chair => posture::chair(subj, rng),
        Activity::SeatedFootTapping => posture::seated_foot_tapping(subj, rng),
        Activity::SeatedLegSwing => posture::seated_leg_swing(rng),
        Activity::Squat => exercise::squat(subj, rng),
        Activity::Lunge => exercise::lunge(subj, rng),
        Activity::ToeRaise => exercise::toe_raise(subj, rng),
        Activity::JumpInPlace => exercise::jump_in_place(subj, rng),
        Activity::JumpingJack => exercise::jumping_jack(subj, rng),
        Activity::Skipping => gait::skipping(subj, rng),
        Activity::SideShuffle => gait::side_shuffle(subj, rng),
        Activity::WeightShift => posture::weight_shift(rng),
        Activity::Kick => exercise::kick(subj, rng),
        Activity::StairAscent
        | Activity::StairDescent
        | Activity::LowStairAscent
        | Activity::LowStairDescent => gait::stairs(activity, cond, subj, rng),
        Activity::Hanging => posture::hanging(rng),
        Activity::LyingDown => posture::lying_down(rng),
        Activity::ObjectPickup => exercise::object_pickup(subj, rng),
        Activity::PedalBin => exercise::pedal_bin(subj, rng),
        Activity::CurbStep => exercise::curb_step(subj, rng),
        Activity::Transition => shape::base(Activity::Standing, 10.0),
    }
}

/// A smooth perturbation set for one leg (hip, knee, ankle, abd, axial), deg.
#[derive(Debug, Clone, PartialEq)]
pub struct JointNoise {
    pub hip: SmoothNoise,
    pub knee: SmoothNoise,
    pub ankle: SmoothNoise,
    pub abd: SmoothNoise,
    pub axial: SmoothNoise,
}

impl JointNoise {
    /// `band`: frequency range in Hz (see [`Activity::noise_band`]).
    pub fn new(rng: &mut impl Rng, rms: f64, band: (f64, f64)) -> JointNoise {
        let mut f = |r: f64| SmoothNoise::new(rng, 5, band.0, band.1, r);
        JointNoise {
            hip: f(rms),
            knee: f(rms * 1.2),
            ankle: f(rms * 0.8),
            abd: f(rms * 0.5),
            axial: f(rms * 0.7),
        }
    }
}
