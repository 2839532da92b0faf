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

use rand::Rng;
use serde::{Deserialize, Serialize};

use crate::curve::{Fourier, SmoothNoise};
use crate::subject::Subject;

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

type Table = &'static [(f64, f64, f64, f64)];

fn curves(table: &[(f64, f64, f64, f64)]) -> (Fourier, Fourier, Fourier) {
    let hip: Vec<(f64, f64)> = table.iter().map(|r| (r.0, r.1)).collect();
    let knee: Vec<(f64, f64)> = table.iter().map(|r| (r.0, r.2)).collect();
    let ankle: Vec<(f64, f64)> = table.iter().map(|r| (r.0, r.3)).collect();
    (
        Fourier::from_keypoints(&hip),
        Fourier::from_keypoints(&knee),
        Fourier::from_keypoints(&ankle),
    )
}

fn leg(table: &[(f64, f64, f64, f64)]) -> LegCurves {
    let (hip, knee, ankle) = curves(table);
    LegCurves {
        hip,
        knee,
        ankle,
        abd: Fourier::constant(0.0),
        axial: Fourier::constant(0.0),
    }
}

fn kp(points: &[(f64, f64)]) -> Fourier {
    Fourier::from_keypoints(points)
}

// ---------------------------------------------------------------------------------------------
// Templates.

/// Level walking at ~1.2 m/s, natural cadence. Hip (thigh) and knee: Winter, "The Biomechanics
/// and Motor Control of Human Gait" (1991), normative sagittal angles (hip ~+22 deg at heel
/// strike, ~-10 deg at 50-55 %, knee ~17 deg loading-response flexion at ~14 %, ~60 deg peak
/// swing flexion at ~72 %). Ankle: Winter 1991 / Perry 1992: ~5 deg plantarflexion at foot flat
/// (~7 %), ~10 deg peak dorsiflexion at ~45 %, peak plantarflexion ~18-20 deg at toe-off (60 %),
/// back to neutral by mid swing; push-off ~250-300 deg/s. Toe-off (peak plantarflexion) of the
/// template at 61 %.
pub const WALK: Table = &[
    (0.0, 22.0, 4.0, 0.0),
    (6.0, 21.0, 11.0, -5.0),
    (14.0, 17.0, 17.0, -2.5),
    (22.0, 12.0, 14.0, 2.0),
    (30.0, 5.0, 8.0, 5.0),
    (40.0, -3.0, 5.0, 8.5),
    (46.0, -7.0, 6.0, 9.5),
    (50.0, -9.5, 10.0, 7.5),
    (54.0, -10.0, 16.0, 2.0),
    (57.0, -8.0, 25.0, -7.0),
    (61.0, -5.0, 38.0, -19.0),
    (64.0, -1.0, 47.0, -16.0),
    (67.0, 3.0, 54.0, -12.0),
    (72.0, 9.0, 61.0, -7.0),
    (78.0, 16.0, 56.0, -3.0),
    (85.0, 23.0, 36.0, 0.0),
    (92.0, 25.0, 14.0, 1.0),
    (97.0, 23.0, 5.0, 0.5),
];
pub const WALK_TOE_OFF: f64 = 0.61;

/// Jogging ~2.5-3 m/s: Novacheck, "The biomechanics of running", Gait & Posture 1998 (stance
/// ~38 % of the cycle at jogging speed; hip ~30 deg at contact, ~-8 deg at toe-off, ~40 deg peak;
/// knee ~20 deg at contact, ~40 deg mid-stance, ~90 deg peak swing; ankle ~+3 at contact, ~+17
/// peak dorsiflexion mid-stance, ~-20 at toe-off).
pub const JOG: Table = &[
    (0.0, 30.0, 18.0, 3.0),
    (5.0, 28.0, 28.0, 0.0),
    (16.0, 18.0, 40.0, 16.0),
    (26.0, 6.0, 30.0, 10.0),
    (38.0, -8.0, 18.0, -20.0),
    (46.0, -5.0, 40.0, -12.0),
    (58.0, 10.0, 75.0, 0.0),
    (70.0, 30.0, 90.0, 7.0),
    (82.0, 40.0, 70.0, 7.0),
    (92.0, 36.0, 35.0, 5.0),
];
pub const JOG_TOE_OFF: f64 = 0.38;

/// Stair ascent (standard 17-18 cm risers): McFadyen & Winter 1988; Riener et al. 2002
/// (hip ~60 deg and knee ~60 deg flexed at foot contact, stance ~62 %, knee ~90 deg in swing,
/// ankle ~+15 deg at contact, ~-15 deg at toe-off).
pub const STAIR_UP: Table = &[
    (0.0, 58.0, 60.0, 12.0),
    (15.0, 48.0, 45.0, 17.0),
    (35.0, 24.0, 14.0, 8.0),
    (50.0, 8.0, 8.0, -5.0),
    (60.0, 10.0, 18.0, -15.0),
    (68.0, 32.0, 58.0, -8.0),
    (78.0, 58.0, 90.0, 8.0),
    (88.0, 66.0, 80.0, 14.0),
];

/// Stair descent: Riener et al. 2002 (toe contact with ~20 deg plantarflexion, ankle up to
/// ~25 deg dorsiflexion late stance, knee ~90 deg flexion at 60-65 %).
pub const STAIR_DOWN: Table = &[
    (0.0, 15.0, 8.0, -20.0),
    (10.0, 13.0, 18.0, 4.0),
    (25.0, 12.0, 35.0, 15.0),
    (45.0, 15.0, 65.0, 25.0),
    (58.0, 28.0, 90.0, 10.0),
    (66.0, 35.0, 95.0, -15.0),
    (78.0, 28.0, 65.0, -25.0),
    (90.0, 20.0, 25.0, -28.0),
];

/// Skipping (step-hop on each leg, flights after the step and after the hop): hip and knee drive
/// like fast running (Minetti 1998 on skipping gait), two contacts per leg cycle (0 %, 22 %).
pub const SKIP: Table = &[
    (0.0, 30.0, 20.0, -5.0),
    (8.0, 22.0, 38.0, 10.0),
    (16.0, 18.0, 25.0, -15.0),
    (22.0, 16.0, 32.0, 0.0),
    (30.0, 8.0, 22.0, 8.0),
    (38.0, 0.0, 15.0, -25.0),
    (55.0, 35.0, 60.0, -8.0),
    (70.0, 65.0, 95.0, 3.0),
    (85.0, 50.0, 45.0, -3.0),
];

/// Jumping in place, both feet: contact 0-55 % (crouch: hip ~35, knee ~55, ankle ~+20 deg), push
/// to a plantarflexed flight (ankle ~-30 deg); countermovement jump kinematics, Bobbert & van
/// Ingen Schenau 1988.
pub const JUMP: Table = &[
    (0.0, 12.0, 18.0, -12.0),
    (25.0, 35.0, 55.0, 20.0),
    (50.0, 10.0, 12.0, -20.0),
    (62.0, 2.0, 6.0, -30.0),
    (82.0, 6.0, 12.0, -25.0),
];

/// Jumping jack: two hops per cycle (out at 0 %, in at 50 %), legs abduct ~15 deg while out.
pub const JACK: Table = &[
    (0.0, 10.0, 22.0, 10.0),
    (15.0, 6.0, 10.0, -10.0),
    (30.0, 8.0, 14.0, -20.0),
    (50.0, 10.0, 22.0, 10.0),
    (65.0, 6.0, 10.0, -10.0),
    (80.0, 8.0, 14.0, -20.0),
];

/// Squat to thigh horizontal: hip (thigh) ~75 deg, knee ~105 deg, ankle ~+30 deg (foot flat: ankle
/// dorsiflexion = forward shank tilt = knee - hip); Hemmerich et al. 2006.
pub const SQUAT: Table = &[
    (0.0, 0.0, 2.0, 2.0),
    (15.0, 40.0, 55.0, 15.0),
    (35.0, 75.0, 105.0, 30.0),
    (50.0, 75.0, 105.0, 30.0),
    (70.0, 35.0, 50.0, 15.0),
    (85.0, 2.0, 4.0, 2.0),
];

/// Alternating forward lunges, left leg: front at 0-40 % (hip ~80, knee ~95, ankle ~+15), rear at
/// 50-90 % (thigh ~-15 deg behind, knee ~90 deg, heel up); Riemann et al. 2012.
pub const LUNGE: Table = &[
    (0.0, 0.0, 3.0, 0.0),
    (10.0, 50.0, 60.0, 8.0),
    (18.0, 80.0, 95.0, 15.0),
    (28.0, 80.0, 95.0, 15.0),
    (38.0, 30.0, 30.0, 4.0),
    (45.0, 0.0, 3.0, 0.0),
    (55.0, -8.0, 40.0, 8.0),
    (65.0, -15.0, 90.0, 5.0),
    (75.0, -15.0, 90.0, 5.0),
    (85.0, -5.0, 30.0, 3.0),
    (95.0, 0.0, 3.0, 0.0),
];

/// Toe raises (heel raises): ~25 deg plantarflexion at the top, held ~1 s.
pub const TOE_RAISE: Table = &[
    (0.0, 0.0, 2.0, 2.0),
    (30.0, 2.0, 3.0, -26.0),
    (55.0, 2.0, 3.0, -26.0),
    (80.0, 0.0, 2.0, 2.0),
];

/// Alternating front kicks, left leg kicks at 0-30 %: backswing with knee flexed, fast hip
/// flexion to ~65 deg with knee extension, plantarflexed foot; stands on it at 50-80 % while the
/// right leg kicks.
pub const KICK: Table = &[
    (0.0, 0.0, 5.0, 0.0),
    (6.0, -15.0, 60.0, -15.0),
    (12.0, 55.0, 25.0, -25.0),
    (16.0, 65.0, 8.0, -25.0),
    (24.0, 12.0, 20.0, -5.0),
    (30.0, 0.0, 5.0, 0.0),
    (50.0, 0.0, 10.0, 3.0),
    (60.0, 4.0, 16.0, 6.0),
    (70.0, 4.0, 16.0, 6.0),
    (80.0, 0.0, 8.0, 2.0),
];

/// Chair loop: sitting 0-30 %, sit-to-stand 30-45 %, standing 45-75 %, stand-to-sit 75-90 %,
/// sitting 90-100 %. Thigh horizontal (90 deg) and knee ~90 deg sitting; at seat-off the knees
/// move over the feet (ankle ~+15 deg); Schenkman et al. 1990.
pub const CHAIR: Table = &[
    (0.0, 88.0, 88.0, 4.0),
    (30.0, 88.0, 90.0, 5.0),
    (35.0, 85.0, 98.0, 15.0),
    (39.0, 55.0, 65.0, 12.0),
    (45.0, 2.0, 4.0, 2.0),
    (75.0, 2.0, 4.0, 2.0),
    (80.0, 40.0, 52.0, 12.0),
    (85.0, 80.0, 95.0, 15.0),
    (90.0, 88.0, 90.0, 6.0),
];

/// Seated heel-on-floor toe tapping, alternating feet: ankle ~+15 deg dorsiflexion then tap.
pub const FOOT_TAP: Table = &[
    (0.0, 88.0, 88.0, 3.0),
    (20.0, 88.0, 87.0, 16.0),
    (40.0, 88.0, 88.0, 2.0),
    (100.0, 88.0, 88.0, 3.0),
];

/// Seated knee extensions, alternating legs: knee 90 -> ~20 deg, ankle relaxed plantarflexion.
pub const LEG_SWING: Table = &[
    (0.0, 88.0, 88.0, 3.0),
    (20.0, 92.0, 25.0, -10.0),
    (35.0, 92.0, 25.0, -12.0),
    (50.0, 88.0, 88.0, 3.0),
];

/// Object pick-up (lift from the floor with a split stance; Burgess-Limerick 2003): left leg
/// forward with knee flexed, right leg back with the heel up.
pub const PICKUP_L: Table = &[
    (0.0, 2.0, 4.0, 2.0),
    (15.0, 45.0, 60.0, 15.0),
    (28.0, 65.0, 95.0, 28.0),
    (40.0, 65.0, 95.0, 28.0),
    (55.0, 20.0, 25.0, 8.0),
    (65.0, 2.0, 4.0, 2.0),
    (80.0, 10.0, 15.0, -2.0),
    (88.0, 2.0, 4.0, 2.0),
];
pub const PICKUP_R: Table = &[
    (0.0, -2.0, 4.0, 2.0),
    (15.0, 5.0, 50.0, -5.0),
    (28.0, 10.0, 95.0, -10.0),
    (40.0, 10.0, 95.0, -10.0),
    (55.0, 2.0, 25.0, 0.0),
    (65.0, -2.0, 4.0, 2.0),
    (72.0, 12.0, 20.0, -2.0),
    (80.0, -2.0, 4.0, 2.0),
];

/// Trash can with a foot pedal: the right foot presses the pedal (ankle -> -12 deg) and holds it.
pub const PEDAL_R: Table = &[
    (0.0, 0.0, 4.0, 2.0),
    (12.0, 18.0, 25.0, 8.0),
    (20.0, 12.0, 15.0, -12.0),
    (60.0, 12.0, 15.0, -12.0),
    (68.0, 16.0, 22.0, 6.0),
    (78.0, 0.0, 4.0, 2.0),
];

/// Step up onto a curb (~15 cm) and down again, left leg leads both ways.
pub const CURB_L: Table = &[
    (0.0, 2.0, 4.0, 2.0),
    (8.0, 45.0, 60.0, 10.0),
    (16.0, 35.0, 35.0, 12.0),
    (28.0, 4.0, 6.0, 3.0),
    (45.0, 2.0, 4.0, 2.0),
    (52.0, 20.0, 12.0, -20.0),
    (60.0, 12.0, 25.0, 10.0),
    (70.0, 2.0, 6.0, 2.0),
];
pub const CURB_R: Table = &[
    (0.0, 2.0, 4.0, 2.0),
    (14.0, -5.0, 20.0, 15.0),
    (22.0, 40.0, 70.0, 5.0),
    (32.0, 4.0, 6.0, 3.0),
    (50.0, 2.0, 4.0, 2.0),
    (58.0, -5.0, 30.0, 20.0),
    (66.0, 20.0, 40.0, -15.0),
    (76.0, 2.0, 6.0, 2.0),
];

fn constant_leg(hip: f64, knee: f64, ankle: f64) -> LegCurves {
    leg(&[(0.0, hip, knee, ankle)])
}

/// Stance-weight over the walking cycle: 1 in mid stance, 0 in swing (for incline effects).
fn stance_weight() -> Fourier {
    kp(&[
        (0.0, 0.6),
        (10.0, 1.0),
        (50.0, 1.0),
        (62.0, 0.4),
        (75.0, 0.0),
        (90.0, 0.0),
    ])
}

fn warp_for(template_to: f64, to: f64) -> Fourier {
    crate::curve::stance_warp(template_to, to)
}

/// Actuation: the exoskeleton's plantarflexion torque at push-off adds plantarflexion around
/// toe-off (ExoBoot studies report ~5-8 deg more peak plantarflexion; e.g. Galle et al. 2017,
/// Mooney & Herr 2016) and slightly less late-stance dorsiflexion.
fn actuation_bump(template_to: f64, depth: f64) -> Fourier {
    let c = template_to * 100.0;
    kp(&[
        (0.0, 0.0),
        (c - 16.0, 0.0),
        (c - 8.0, -0.3 * depth),
        (c - 3.0, -0.8 * depth),
        (c + 1.0, -depth),
        (c + 6.0, -0.5 * depth),
        (c + 13.0, 0.0),
    ])
}

fn bilateral(l: LegCurves) -> [LegCurves; 2] {
    [l.clone(), l]
}

/// A default motion skeleton (standing still) to fill in.
fn base(activity: Activity, period: f64) -> Motion {
    Motion {
        activity,
        period,
        offsets: [0.0, 0.0],
        legs: bilateral(constant_leg(1.0, 3.0, 2.0)),
        warp: Fourier::constant(0.0),
        vertical: Vertical::Curve(Fourier::constant(0.0)),
        lateral: Fourier::constant(0.0),
        fore: Fourier::constant(0.0),
        pitch: Fourier::constant(0.0),
        impacts: Vec::new(),
        impacts_leg: Vec::new(),
        toe_off: None,
        freq_var: 0.0,
        joint_noise_deg: 1.5,
        sway_m: 0.004,
        sub_labels: Vec::new(),
    }
}

fn apply_subject(legs: &mut [LegCurves; 2], subj: &Subject, ankle_rom: bool) {
    for (i, l) in legs.iter_mut().enumerate() {
        let amp = subj.legs[i].amp;
        l.hip = l.hip.scaled(subj.joint_scale * amp, 0.0, 0.0);
        l.knee = l.knee.scaled(subj.joint_scale * amp, 0.0, 0.0);
        if ankle_rom {
            l.ankle = l.ankle.scaled(subj.rom_scale * amp, 0.0, 0.0);
        }
    }
}

/// A subject's gait "style": smooth shape deviations from the normative curves (harmonics 1-4),
/// shared by both legs plus a smaller per-leg part. Inter-subject SDs of normative gait curves are
/// ~3-5 deg (Winter 1991, Kadaba 1989); this adds ~1-2.5 deg RMS on top of the amplitude and
/// timing differences drawn elsewhere. Returns (hip, knee, ankle) per leg.
pub fn subject_style(subj: &Subject) -> [[Fourier; 3]; 2] {
    use rand_distr::{Distribution, Normal};
    let mut rng = crate::subject::rng_for(subj.seed, &["style", &subj.id]);
    let sds = [1.5, 2.5, 0.8];
    let mut draw = |sd: f64| -> Vec<(f64, f64)> {
        (1..=4)
            .map(|k| {
                let d = Normal::new(0.0, sd / k as f64).unwrap_or_else(|_| unreachable!());
                (d.sample(&mut rng), d.sample(&mut rng))
            })
            .collect()
    };
    let shared: Vec<Vec<(f64, f64)>> = sds.iter().map(|&sd| draw(sd)).collect();
    let mut out: [[Fourier; 3]; 2] =
        std::array::from_fn(|_| std::array::from_fn(|_| Fourier::constant(0.0)));
    for leg in out.iter_mut() {
        for (j, f) in leg.iter_mut().enumerate() {
            let own = draw(sds[j] * 0.3);
            for k in 0..4 {
                f.a[k] = shared[j][k].0 + own[k].0;
                f.b[k] = shared[j][k].1 + own[k].1;
            }
        }
    }
    out
}

fn apply_style(legs: &mut [LegCurves; 2], subj: &Subject) {
    let st = subject_style(subj);
    for (l, s) in legs.iter_mut().zip(st.iter()) {
        l.hip = l.hip.blend(1.0, &s[0], 1.0);
        l.knee = l.knee.blend(1.0, &s[1], 1.0);
        l.ankle = l.ankle.blend(1.0, &s[2], 1.0);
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
    let v = cond.speed_mps;
    let inc = cond.incline_deg;
    let act = cond.actuated;
    let imp = subj.impact_scale;
    match activity {
        Activity::Walk | Activity::BackwardWalk => {
            let v = if v > 0.0 { v } else { 1.2 };
            // Speed scales excursions (Winter 1991 slow/natural/fast cadence curves: hip and
            // knee ranges grow ~10 % from natural to fast), ankle push-off grows with speed.
            let sv = (0.8 + 0.2 * v / 1.2).clamp(0.8, 1.15);
            let sa = (0.85 + 0.125 * v).clamp(0.85, 1.1);
            let (hip, knee, ankle) = curves(WALK);
            let sw = stance_weight();
            // Incline (Lay et al. 2006; McIntosh et al. 2006): uphill ~+1 deg hip flexion per
            // degree of slope, more knee flexion at contact, ankle dorsiflexion in stance ~ the
            // slope (foot flat on the slope); downhill the mirror image with more knee flexion
            // in loading response.
            let hip = hip.scaled(sv, 0.0, 0.9 * inc);
            let knee_inc = if inc >= 0.0 {
                kp(&[
                    (0.0, 1.0),
                    (12.0, 0.8),
                    (30.0, 0.2),
                    (50.0, 0.0),
                    (95.0, 0.5),
                ])
                .scaled(inc, 0.0, 0.0)
            } else {
                kp(&[
                    (0.0, 0.3),
                    (15.0, 1.0),
                    (35.0, 0.6),
                    (55.0, 0.0),
                    (95.0, 0.1),
                ])
                .scaled(-inc, 0.0, 0.0)
            };
            let knee = knee.scaled(sv, 0.0, 0.0).blend(1.0, &knee_inc, 1.0);
            let ankle = ankle.scaled(sa, 0.0, 0.0);
            let mut legs = bilateral(LegCurves {
                hip,
                knee,
                ankle,
                abd: kp(&[(0.0, 1.0), (15.0, 2.0), (50.0, 0.0), (70.0, -1.0)]),
                axial: kp(&[
                    (0.0, 3.0),
                    (15.0, -2.0),
                    (50.0, 5.0),
                    (70.0, 8.0),
                    (90.0, 4.0),
                ]),
            });
            apply_subject(&mut legs, subj, true);
            apply_style(&mut legs, subj);
            for l in legs.iter_mut() {
                l.ankle = l.ankle.blend(1.0, &sw, 0.9 * inc);
                if act {
                    l.ankle = l.ankle.blend(1.0, &actuation_bump(WALK_TOE_OFF, 4.5), 1.0);
                }
            }
            // Stance ~61 % at 1.2 m/s (Perry 1992: 60-62 %), ~64 % at 0.6, ~58-59 % at 1.8 m/s (Andriacchi et al.
            // 1977; Hebenstreit et al. 2015).
            let to = (0.61 - 0.035 * (v - 1.2) / 0.6 + subj.stance_shift).clamp(0.55, 0.68);
            let cadence = subj.walk_cadence(v);
            let mut m = base(Activity::Walk, 120.0 / cadence);
            m.offsets = [0.0, 0.5 + subj.right_phase_offset];
            m.legs = legs;
            m.warp = warp_for(WALK_TOE_OFF, to);
            m.toe_off = Some(to);
            // Pelvis/COM: vertical excursion ~4 cm peak to peak, lowest at each heel strike
            // (double support), Winter 1991 / Saunders 1953; lateral sway ~+-2 cm per stride.
            let a = 0.010 + 0.008 * v;
            m.vertical = Vertical::Curve(kp(&[(0.0, -a), (25.0, a), (50.0, -a), (75.0, a)]));
            m.lateral = kp(&[(10.0, -0.02), (60.0, 0.02)]);
            m.fore = kp(&[(0.0, 0.01), (25.0, -0.01), (50.0, 0.01), (75.0, -0.01)]);
            // Heel-strike transient ~1-2 g at 1.2 m/s for a boot strapped to the lower shank,
            // growing with speed (Lafortune & Hennig 1991 report 2-4 g tibial shock walking).
            m.impacts = vec![(0.0, 1.3 * (v / 1.2).powf(1.5) * imp)];
            m.freq_var = 0.015;
            m.joint_noise_deg = 1.0;
            m.sway_m = 0.002;
            if cond.setting == Setting::Overground || cond.setting == Setting::Course {
                m.freq_var = 0.025;
                m.joint_noise_deg = 1.4;
            }
            if activity == Activity::BackwardWalk {
                // Backward walking is close to forward walking played backwards (Thorstensson
                // 1986; Grasso et al. 1998), slower, toe contact first. Cycle phase 0 is the
                // contact = the forward template's toe-off.
                let to_tpl = WALK_TOE_OFF;
                for l in m.legs.iter_mut() {
                    l.hip = l.hip.reversed(to_tpl);
                    l.knee = l.knee.reversed(to_tpl);
                    l.ankle = l.ankle.reversed(to_tpl);
                    l.abd = l.abd.reversed(to_tpl);
                    l.axial = l.axial.reversed(to_tpl);
                }
                m.activity = Activity::BackwardWalk;
                m.warp = Fourier::constant(0.0);
                m.toe_off = Some(to_tpl);
                m.period = 120.0 / (subj.walk_cadence(v) * 0.9);
                m.impacts = vec![(0.0, 1.0 * imp)];
                m.joint_noise_deg = 2.0;
                m.freq_var = 0.04;
            }
            m
        }
        Activity::Jog => {
            let v = if v > 0.0 { v } else { 2.4 };
            let (hip, knee, ankle) = curves(JOG);
            let sv = (0.85 + 0.15 * v / 2.4).clamp(0.85, 1.1);
            let hip = hip.scaled(sv, 0.0, 0.8 * inc);
            let knee = knee.scaled(sv, 0.0, if inc < 0.0 { -0.5 * inc } else { 0.3 * inc });
            let sw = kp(&[
                (0.0, 0.8),
                (8.0, 1.0),
                (30.0, 1.0),
                (40.0, 0.3),
                (50.0, 0.0),
                (92.0, 0.0),
            ]);
            let mut legs = bilateral(LegCurves {
                hip,
                knee,
                ankle,
                abd: kp(&[(0.0, 1.0), (15.0, 3.0), (40.0, 0.0), (70.0, -2.0)]),
                axial: kp(&[
                    (0.0, 3.0),
                    (15.0, -4.0),
                    (40.0, 6.0),
                    (70.0, 9.0),
                    (90.0, 4.0),
                ]),
            });
            apply_subject(&mut legs, subj, true);
            apply_style(&mut legs, subj);
            for l in legs.iter_mut() {
                l.ankle = l.ankle.blend(1.0, &sw, 0.8 * inc);
                if act {
                    l.ankle = l.ankle.blend(1.0, &actuation_bump(JOG_TOE_OFF, 4.0), 1.0);
                }
            }
            // Stance (contact) ~40 % of the cycle at slow jogging, ~35 % at 3 m/s (Novacheck
            // 1998; Dugan & Bhat 2005).
            let to = (0.40 - 0.05 * (v - 1.8) / 1.2 + subj.stance_shift).clamp(0.32, 0.44);
            let mut m = base(Activity::Jog, 120.0 / subj.jog_cadence(v));
            m.offsets = [0.0, 0.5 + subj.right_phase_offset];
            m.legs = legs;
            m.warp = warp_for(JOG_TOE_OFF, to);
            m.toe_off = Some(to);
            // COM vertical oscillation ~6-9 cm peak to peak, lowest at mid-stance (Cavanagh 1989).
            let a = 0.03 + 0.005 * v;
            let ms = to / 2.0 * 100.0;
            m.vertical = Vertical::Curve(kp(&[
                (ms, -a),
                (ms + 25.0, a),
                (ms + 50.0, -a),
                (ms + 75.0 - 100.0, a),
            ]));
            m.lateral = kp(&[(15.0, -0.015), (65.0, 0.015)]);
            // Tibial shock while running 3-6 g (Lafortune 1996; Milner 2006), a boot cuff damps it.
            m.impacts = vec![(0.0, 2.0 * (v / 2.4) * imp)];
            m.freq_var = 0.015;
            m.joint_noise_deg = 1.2;
            m.sway_m = 0.002;
            m
        }
        Activity::Standing => {
            let mut m = base(activity, rng.random_range(8.0..12.0));
            let h = rng.random_range(-2.0..3.0);
            let k = rng.random_range(0.0..6.0);
            m.legs = bilateral(constant_leg(h, k, k - h + rng.random_range(-1.0..2.0)));
            m.joint_noise_deg = 0.6;
            m.sway_m = 0.005;
            m
        }
        Activity::SingleLegStance => {
            // Standing on one leg (standing pose), switching legs halfway.
            let mut m = base(activity, rng.random_range(10.0..14.0));
            let lift = leg(&[
                (0.0, 2.0, 4.0, 2.0),
                (5.0, 30.0, 65.0, -12.0),
                (45.0, 30.0, 65.0, -12.0),
                (50.0, 2.0, 4.0, 2.0),
                (100.0, 2.0, 4.0, 2.0),
            ]);
            m.legs = [lift.clone(), lift];
            m.offsets = [0.0, 0.5];
            m.lateral = kp(&[
                (0.0, 0.0),
                (5.0, 0.05),
                (45.0, 0.05),
                (50.0, 0.0),
                (55.0, -0.05),
                (95.0, -0.05),
            ]);
            m.joint_noise_deg = 2.0;
            m.sway_m = 0.008;
            m
        }
        Activity::Sitting => {
            let mut m = base(activity, rng.random_range(8.0..12.0));
            let k = rng.random_range(75.0..100.0);
            let h = rng.random_range(82.0..92.0);
            m.legs = bilateral(constant_leg(
                h,
                k,
                (k - h).clamp(-5.0, 15.0) + rng.random_range(-3.0..3.0),
            ));
            m.joint_noise_deg = 2.0;
            m.sway_m = 0.002;
            m
        }
        Activity::SitToStand | Activity::StandToSit | Activity::Chair => {
            let mut m = base(Activity::Chair, rng.random_range(9.0..12.0));
            m.legs = bilateral(leg(CHAIR));
            apply_subject(&mut m.legs, subj, false);
            m.vertical = Vertical::Curve(kp(&[
                (0.0, -0.45),
                (30.0, -0.45),
                (35.0, -0.42),
                (45.0, 0.0),
                (75.0, 0.0),
                (85.0, -0.40),
                (90.0, -0.45),
            ]));
            m.fore = kp(&[
                (0.0, 0.0),
                (30.0, 0.0),
                (36.0, 0.10),
                (45.0, 0.15),
                (75.0, 0.15),
                (85.0, 0.08),
                (90.0, 0.0),
            ]);
            m.joint_noise_deg = 1.5;
            m.sub_labels = vec![
                (0.30, Activity::Sitting),
                (0.45, Activity::SitToStand),
                (0.75, Activity::Standing),
                (0.90, Activity::StandToSit),
                (1.0, Activity::Sitting),
            ];
            m
        }
        Activity::SeatedFootTapping => {
            let mut m = base(activity, rng.random_range(0.7..1.1));
            m.legs = bilateral(leg(FOOT_TAP));
            m.offsets = [0.0, 0.5];
            m.impacts = vec![(0.40, 0.3 * imp)];
            m.joint_noise_deg = 1.5;
            m.freq_var = 0.05;
            m
        }
        Activity::SeatedLegSwing => {
            let mut m = base(activity, rng.random_range(3.0..4.5));
            m.legs = bilateral(leg(LEG_SWING));
            m.offsets = [0.0, 0.5];
            m.joint_noise_deg = 2.0;
            m.freq_var = 0.04;
            m
        }
        Activity::Squat => {
            let mut m = base(activity, rng.random_range(2.8..4.0));
            m.legs = bilateral(leg(SQUAT));
            apply_subject(&mut m.legs, subj, false);
            let d = subj.thigh * 0.8;
            m.vertical = Vertical::Curve(kp(&[
                (0.0, 0.0),
                (15.0, -0.35 * d),
                (35.0, -d),
                (50.0, -d),
                (70.0, -0.35 * d),
                (85.0, 0.0),
            ]));
            m.fore = kp(&[(0.0, 0.0), (35.0, -0.12), (50.0, -0.12), (85.0, 0.0)]);
            m.joint_noise_deg = 2.0;
            m.freq_var = 0.05;
            m
        }
        Activity::Lunge => {
            let mut m = base(activity, rng.random_range(4.5..6.0));
            m.legs = bilateral(leg(LUNGE));
            apply_subject(&mut m.legs, subj, false);
            m.offsets = [0.0, 0.5];
            let d = 0.35;
            m.vertical = Vertical::Curve(kp(&[
                (0.0, 0.0),
                (10.0, -0.3 * d),
                (20.0, -d),
                (28.0, -d),
                (40.0, 0.0),
                (50.0, 0.0),
                (60.0, -0.3 * d),
                (70.0, -d),
                (78.0, -d),
                (90.0, 0.0),
            ]));
            m.impacts = vec![(0.08, 0.8 * imp)];
            m.joint_noise_deg = 2.0;
            m.freq_var = 0.05;
            m
        }
        Activity::ToeRaise => {
            let mut m = base(activity, rng.random_range(2.0..3.0));
            m.legs = bilateral(leg(TOE_RAISE));
            apply_subject(&mut m.legs, subj, true);
            m.vertical =
                Vertical::Curve(kp(&[(0.0, 0.0), (30.0, 0.07), (55.0, 0.07), (80.0, 0.0)]));
            m.joint_noise_deg = 1.0;
            m.freq_var = 0.04;
            m
        }
        Activity::JumpInPlace => {
            let mut m = base(activity, rng.random_range(0.75..0.95));
            m.legs = bilateral(leg(JUMP));
            apply_subject(&mut m.legs, subj, true);
            m.offsets = [0.0, rng.random_range(-0.01..0.01)];
            m.vertical = Vertical::Hop(vec![(0.55, 1.0)]);
            // Landing from a ~10-15 cm jump: 3-5 g at the shank (Milner 2006 for drop landings).
            m.impacts = vec![(0.0, 3.0 * imp)];
            m.joint_noise_deg = 2.0;
            m.freq_var = 0.03;
            m
        }
        Activity::JumpingJack => {
            let mut m = base(activity, rng.random_range(1.0..1.3));
            let mut l = leg(JACK);
            l.abd = kp(&[
                (0.0, 14.0),
                (30.0, 14.0),
                (45.0, 10.0),
                (50.0, 2.0),
                (80.0, 2.0),
                (95.0, 10.0),
            ]);
            m.legs = bilateral(l);
            apply_subject(&mut m.legs, subj, true);
            m.vertical = Vertical::Hop(vec![(0.30, 0.48), (0.80, 0.98)]);
            m.impacts = vec![(0.0, 2.0 * imp), (0.5, 2.0 * imp)];
            m.joint_noise_deg = 2.0;
            m.freq_var = 0.03;
            m
        }
        Activity::Skipping => {
            // Close to jogging on purpose (as in the paper): the step-hop template blended
            // 50/50 with the jogging template, a smooth bounce with one dip per contact.
            // Skip stride frequency ~1.2-1.4 Hz (Minetti 1998), close to jogging's.
            let mut m = base(activity, rng.random_range(0.72..0.85));
            let skip = leg(SKIP);
            let jog = leg(JOG);
            let w = 0.5;
            m.legs = bilateral(LegCurves {
                hip: skip.hip.blend(w, &jog.hip, 1.0 - w),
                knee: skip.knee.blend(w, &jog.knee, 1.0 - w),
                ankle: skip.ankle.blend(w, &jog.ankle, 1.0 - w),
                abd: kp(&[(0.0, 1.0), (15.0, 3.0), (40.0, 0.0), (70.0, -2.0)]),
                axial: kp(&[
                    (0.0, 3.0),
                    (15.0, -4.0),
                    (40.0, 6.0),
                    (70.0, 9.0),
                    (90.0, 4.0),
                ]),
            });
            apply_subject(&mut m.legs, subj, true);
            m.offsets = [0.0, 0.5 + subj.right_phase_offset];
            let a = 0.008;
            m.vertical = Vertical::Curve(kp(&[
                (8.0, -a),
                (18.0, a),
                (30.0, -a),
                (44.0, a),
                (58.0, -a),
                (68.0, a),
                (80.0, -a),
                (94.0, a),
            ]));
            m.impacts = vec![(0.0, 1.8 * imp), (0.22, 1.2 * imp)];
            m.toe_off = Some(0.38);
            m.joint_noise_deg = 2.0;
            m.freq_var = 0.03;
            m
        }
        Activity::SideShuffle => {
            let mut m = base(activity, rng.random_range(0.6..0.85));
            let mut l = constant_leg(25.0, 35.0, 12.0);
            l.hip = kp(&[(0.0, 25.0), (20.0, 30.0), (50.0, 22.0)]);
            l.knee = kp(&[(0.0, 35.0), (20.0, 45.0), (50.0, 30.0)]);
            l.ankle = kp(&[(0.0, 12.0), (20.0, 5.0), (40.0, 18.0), (60.0, 14.0)]);
            l.abd = kp(&[(0.0, 2.0), (20.0, 16.0), (45.0, 5.0), (60.0, 2.0)]);
            m.legs = bilateral(l);
            apply_subject(&mut m.legs, subj, true);
            m.offsets = [0.0, 0.35];
            m.vertical = Vertical::Curve(kp(&[
                (0.0, -0.02),
                (25.0, 0.02),
                (50.0, -0.02),
                (75.0, 0.02),
            ]));
            m.lateral = kp(&[(0.0, -0.05), (50.0, 0.05)]);
            m.impacts = vec![(0.45, 1.2 * imp)];
            m.toe_off = Some(0.2);
            m.joint_noise_deg = 2.0;
            m.freq_var = 0.04;
            m
        }
        Activity::WeightShift => {
            let mut m = base(activity, rng.random_range(2.5..4.0));
            let mut l = constant_leg(1.0, 4.0, 3.0);
            l.abd = kp(&[(0.0, 0.0), (25.0, 4.0), (50.0, 0.0), (75.0, -4.0)]);
            l.knee = kp(&[(0.0, 4.0), (25.0, 10.0), (50.0, 4.0), (75.0, 2.0)]);
            l.ankle = kp(&[(0.0, 3.0), (25.0, 6.0), (50.0, 3.0), (75.0, 1.0)]);
            m.legs = bilateral(l);
            m.offsets = [0.0, 0.5];
            m.lateral = kp(&[(0.0, 0.0), (25.0, -0.07), (50.0, 0.0), (75.0, 0.07)]);
            m.joint_noise_deg = 1.0;
            m.freq_var = 0.06;
            m
        }
        Activity::Kick => {
            let mut m = base(activity, rng.random_range(2.6..3.4));
            m.legs = bilateral(leg(KICK));
            apply_subject(&mut m.legs, subj, false);
            m.offsets = [0.0, 0.5];
            m.impacts_leg = vec![(0.28, 0.8 * imp, 0), (0.78, 0.8 * imp, 1)];
            m.joint_noise_deg = 2.5;
            m.freq_var = 0.05;
            m
        }
        Activity::StairAscent
        | Activity::StairDescent
        | Activity::LowStairAscent
        | Activity::LowStairDescent => {
            let up = matches!(activity, Activity::StairAscent | Activity::LowStairAscent);
            let low = matches!(
                activity,
                Activity::LowStairAscent | Activity::LowStairDescent
            );
            let mut l = leg(if up { STAIR_UP } else { STAIR_DOWN });
            l.axial = kp(&[(0.0, 2.0), (30.0, -3.0), (70.0, 6.0)]);
            // Stair cadence ~90-100 steps/min (Riener 2002; Protopapadaki 2007).
            let mut cadence =
                if up { 92.0 } else { 100.0 } * subj.cadence_factor * rng.random_range(0.93..1.07);
            let mut to = if up { 0.62 } else { 0.60 };
            if low {
                // Low-incline steps (~8-10 cm risers, deep treads): between ramp walking and
                // stairs on purpose (the paper's low stairs were confused with ramps). Blend
                // 35 % (descent 30 %) stair template with walking on an ~8 deg ramp.
                let ramp = build_motion(
                    Activity::Walk,
                    &Condition::new(cond.setting, act, 1.0, if up { 8.0 } else { -8.0 }),
                    subj,
                    rng,
                );
                let w = if up { 0.35 } else { 0.3 };
                let r = &ramp.legs[0];
                l = LegCurves {
                    hip: l.hip.blend(w, &r.hip, 1.0 - w),
                    knee: l.knee.blend(w, &r.knee, 1.0 - w),
                    ankle: l.ankle.blend(w, &r.ankle, 1.0 - w),
                    abd: l.abd.blend(w, &r.abd, 1.0 - w),
                    axial: l.axial.blend(w, &r.axial, 1.0 - w),
                };
                cadence = w * cadence + (1.0 - w) * subj.walk_cadence(1.0);
                to = 0.61;
            }
            let mut m = base(activity, 120.0 / cadence);
            m.legs = bilateral(l);
            apply_subject(&mut m.legs, subj, !low);
            if !low {
                apply_style(&mut m.legs, subj); // the ramp part of low stairs has it already
            }
            if act {
                for l in m.legs.iter_mut() {
                    l.ankle = l.ankle.blend(1.0, &actuation_bump(to, 4.0), 1.0);
                }
            }
            m.offsets = [0.0, 0.5 + subj.right_phase_offset];
            m.toe_off = Some(to);
            m.vertical = Vertical::Curve(kp(&[
                (0.0, -0.015),
                (25.0, 0.015),
                (50.0, -0.015),
                (75.0, 0.015),
            ]));
            m.lateral = kp(&[(10.0, -0.025), (60.0, 0.025)]);
            m.impacts = vec![(
                0.0,
                if up { 0.8 } else { 1.6 } * imp * if low { 1.1 } else { 1.0 },
            )];
            m.freq_var = 0.03;
            m.joint_noise_deg = 1.5;
            m
        }
        Activity::Hanging => {
            // Hanging from a bar by the arms, feet off the ground: legs dangle with relaxed
            // plantarflexed ankles (~-20 deg, the passive resting angle; Riener & Edrich 1999),
            // the body swings slowly like a pendulum (~0.4-0.6 Hz).
            let mut m = base(activity, rng.random_range(1.8..2.6));
            let k = rng.random_range(5.0..40.0);
            m.legs = bilateral(LegCurves {
                hip: kp(&[(0.0, 8.0), (50.0, 14.0)]),
                knee: kp(&[(0.0, k), (50.0, k + 6.0)]),
                ankle: kp(&[(0.0, -18.0), (50.0, -22.0)]),
                abd: Fourier::constant(2.0),
                axial: Fourier::constant(0.0),
            });
            m.offsets = [0.0, 0.1];
            m.pitch = kp(&[(0.0, -4.0), (50.0, 4.0)]);
            m.fore = kp(&[(0.0, -0.06), (50.0, 0.06)]);
            m.joint_noise_deg = 3.0;
            m.freq_var = 0.05;
            m
        }
        Activity::LyingDown => {
            // Supine, legs extended or knees bent, ankles relaxed.
            let mut m = base(activity, rng.random_range(8.0..12.0));
            if rng.random_bool(0.5) {
                m.legs = bilateral(constant_leg(0.0, 5.0, -15.0));
            } else {
                m.legs = bilateral(constant_leg(45.0, 90.0, 8.0));
            }
            m.pitch = Fourier::constant(90.0 + rng.random_range(-5.0..5.0));
            m.joint_noise_deg = 2.0;
            m.sway_m = 0.001;
            m
        }
        Activity::ObjectPickup => {
            let mut m = base(activity, rng.random_range(4.0..5.5));
            let (a, b) = (leg(PICKUP_L), leg(PICKUP_R));
            m.legs = if rng.random_bool(0.5) { [a, b] } else { [b, a] };
            apply_subject(&mut m.legs, subj, false);
            m.vertical = Vertical::Curve(kp(&[
                (0.0, 0.0),
                (15.0, -0.15),
                (28.0, -0.4),
                (40.0, -0.4),
                (55.0, -0.1),
                (65.0, 0.0),
            ]));
            m.impacts = vec![(0.80, 0.5 * imp)];
            m.joint_noise_deg = 2.5;
            m.freq_var = 0.06;
            m
        }
        Activity::PedalBin => {
            let mut m = base(activity, rng.random_range(3.5..5.0));
            m.legs = [constant_leg(0.0, 4.0, 2.0), leg(PEDAL_R)];
            m.impacts_leg = vec![(0.20, 0.4 * imp, 1)];
            m.joint_noise_deg = 2.0;
            m.freq_var = 0.05;
            m
        }
        Activity::CurbStep => {
            let mut m = base(activity, rng.random_range(3.0..4.0));
            m.legs = [leg(CURB_L), leg(CURB_R)];
            apply_subject(&mut m.legs, subj, false);
            m.vertical = Vertical::Curve(kp(&[
                (0.0, 0.0),
                (12.0, 0.02),
                (28.0, 0.15),
                (48.0, 0.15),
                (58.0, 0.05),
                (66.0, 0.0),
            ]));
            m.impacts_leg = vec![
                (0.16, 0.8 * imp, 0),
                (0.24, 0.8 * imp, 1),
                (0.56, 1.8 * imp, 0),
                (0.68, 1.4 * imp, 1),
            ];
            m.joint_noise_deg = 2.0;
            m.freq_var = 0.05;
            m
        }
        Activity::Transition => base(Activity::Standing, 10.0),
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
