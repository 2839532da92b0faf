//! Still and seated postures and slow whole-body tasks: standing, standing on one leg, sitting,
//! the chair loop, seated foot tapping and leg swings, weight shifting, hanging, lying down.

use rand::Rng;

use super::shape::{apply_subject, base, bilateral, constant_leg, kp, leg};
use super::tables::{CHAIR, FOOT_TAP, LEG_SWING};
use super::{Activity, LegCurves, Motion, Vertical};
use crate::curve::Fourier;
use crate::subject::Subject;

/// Quiet standing in a posture drawn per trial.
pub(super) fn standing(rng: &mut impl Rng) -> Motion {
    let mut m = base(Activity::Standing, rng.random_range(8.0..12.0));
    let h = rng.random_range(-2.0..3.0);
    let k = rng.random_range(0.0..6.0);
    m.legs = bilateral(constant_leg(h, k, k - h + rng.random_range(-1.0..2.0)));
    m.joint_noise_deg = 0.6;
    m.sway_m = 0.005;
    m
}

/// Standing on one leg (standing pose), switching legs halfway.
pub(super) fn single_leg_stance(rng: &mut impl Rng) -> Motion {
    let mut m = base(Activity::SingleLegStance, rng.random_range(10.0..14.0));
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

/// Sitting, thigh near horizontal, knee angle drawn per trial.
pub(super) fn sitting(rng: &mut impl Rng) -> Motion {
    let mut m = base(Activity::Sitting, rng.random_range(8.0..12.0));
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

/// The chair loop (sitting, sit-to-stand, standing, stand-to-sit), labelled by part.
pub(super) fn chair(subj: &Subject, rng: &mut impl Rng) -> Motion {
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

/// Seated toe tapping, alternating feet.
pub(super) fn seated_foot_tapping(subj: &Subject, rng: &mut impl Rng) -> Motion {
    let imp = subj.impact_scale;
    let mut m = base(Activity::SeatedFootTapping, rng.random_range(0.7..1.1));
    m.legs = bilateral(leg(FOOT_TAP));
    m.offsets = [0.0, 0.5];
    m.impacts = vec![(0.40, 0.3 * imp)];
    m.joint_noise_deg = 1.5;
    m.freq_var = 0.05;
    m
}

/// Seated knee extensions, alternating legs.
pub(super) fn seated_leg_swing(rng: &mut impl Rng) -> Motion {
    let mut m = base(Activity::SeatedLegSwing, rng.random_range(3.0..4.5));
    m.legs = bilateral(leg(LEG_SWING));
    m.offsets = [0.0, 0.5];
    m.joint_noise_deg = 2.0;
    m.freq_var = 0.04;
    m
}

/// Weight shifting from leg to leg while standing.
pub(super) fn weight_shift(rng: &mut impl Rng) -> Motion {
    let mut m = base(Activity::WeightShift, rng.random_range(2.5..4.0));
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

/// Hanging from a bar by the arms, feet off the ground: legs dangle with relaxed
/// plantarflexed ankles (~-20 deg, the passive resting angle; Riener & Edrich 1999),
/// the body swings slowly like a pendulum (~0.4-0.6 Hz).
pub(super) fn hanging(rng: &mut impl Rng) -> Motion {
    let mut m = base(Activity::Hanging, rng.random_range(1.8..2.6));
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

/// Lying supine, legs extended or knees bent, ankles relaxed.
pub(super) fn lying_down(rng: &mut impl Rng) -> Motion {
    let mut m = base(Activity::LyingDown, rng.random_range(8.0..12.0));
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
