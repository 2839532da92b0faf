//! Exercises and everyday tasks: squats, lunges, toe raises, jumps, jumping jacks, kicks, picking
//! an object up, a pedal bin, a curb step.

use rand::Rng;

use super::shape::{apply_subject, base, bilateral, constant_leg, kp, leg};
use super::tables::{
    CURB_L, CURB_R, JACK, JUMP, KICK, LUNGE, PEDAL_R, PICKUP_L, PICKUP_R, SQUAT, TOE_RAISE,
};
use super::{Activity, Motion, Vertical};
use crate::subject::Subject;

/// Squats to thigh horizontal.
pub(super) fn squat(subj: &Subject, rng: &mut impl Rng) -> Motion {
    let mut m = base(Activity::Squat, rng.random_range(2.8..4.0));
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

/// Alternating forward lunges.
pub(super) fn lunge(subj: &Subject, rng: &mut impl Rng) -> Motion {
    let imp = subj.impact_scale;
    let mut m = base(Activity::Lunge, rng.random_range(4.5..6.0));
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

/// Toe (heel) raises, both feet.
pub(super) fn toe_raise(subj: &Subject, rng: &mut impl Rng) -> Motion {
    let mut m = base(Activity::ToeRaise, rng.random_range(2.0..3.0));
    m.legs = bilateral(leg(TOE_RAISE));
    apply_subject(&mut m.legs, subj, true);
    m.vertical = Vertical::Curve(kp(&[(0.0, 0.0), (30.0, 0.07), (55.0, 0.07), (80.0, 0.0)]));
    m.joint_noise_deg = 1.0;
    m.freq_var = 0.04;
    m
}

/// Jumping in place, both feet together.
pub(super) fn jump_in_place(subj: &Subject, rng: &mut impl Rng) -> Motion {
    let imp = subj.impact_scale;
    let mut m = base(Activity::JumpInPlace, rng.random_range(0.75..0.95));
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

/// Jumping jacks: two hops per cycle, legs out and in.
pub(super) fn jumping_jack(subj: &Subject, rng: &mut impl Rng) -> Motion {
    let imp = subj.impact_scale;
    let mut m = base(Activity::JumpingJack, rng.random_range(1.0..1.3));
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

/// Alternating front kicks.
pub(super) fn kick(subj: &Subject, rng: &mut impl Rng) -> Motion {
    let imp = subj.impact_scale;
    let mut m = base(Activity::Kick, rng.random_range(2.6..3.4));
    m.legs = bilateral(leg(KICK));
    apply_subject(&mut m.legs, subj, false);
    m.offsets = [0.0, 0.5];
    m.impacts_leg = vec![(0.28, 0.8 * imp, 0), (0.78, 0.8 * imp, 1)];
    m.joint_noise_deg = 2.5;
    m.freq_var = 0.05;
    m
}

/// Picking an object up from the floor with a split stance.
pub(super) fn object_pickup(subj: &Subject, rng: &mut impl Rng) -> Motion {
    let imp = subj.impact_scale;
    let mut m = base(Activity::ObjectPickup, rng.random_range(4.0..5.5));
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

/// Opening a pedal bin with the right foot.
pub(super) fn pedal_bin(subj: &Subject, rng: &mut impl Rng) -> Motion {
    let imp = subj.impact_scale;
    let mut m = base(Activity::PedalBin, rng.random_range(3.5..5.0));
    m.legs = [constant_leg(0.0, 4.0, 2.0), leg(PEDAL_R)];
    m.impacts_leg = vec![(0.20, 0.4 * imp, 1)];
    m.joint_noise_deg = 2.0;
    m.freq_var = 0.05;
    m
}

/// Stepping up onto a curb and down again.
pub(super) fn curb_step(subj: &Subject, rng: &mut impl Rng) -> Motion {
    let imp = subj.impact_scale;
    let mut m = base(Activity::CurbStep, rng.random_range(3.0..4.0));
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
