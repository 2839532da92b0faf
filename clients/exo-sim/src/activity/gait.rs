//! Cyclic locomotion: walking (forward and backward), jogging, skipping, the side shuffle,
//! stairs. Their samples carry a gait phase label.

use rand::Rng;

use super::shape::{
    actuation_bump, apply_style, apply_subject, base, bilateral, constant_leg, curves, kp, leg,
    stance_weight, warp_for,
};
use super::tables::{JOG, JOG_TOE_OFF, SKIP, STAIR_DOWN, STAIR_UP, WALK, WALK_TOE_OFF};
use super::{Activity, Condition, LegCurves, Motion, Setting, Vertical};
use crate::curve::Fourier;
use crate::subject::Subject;

/// The walking speed of a condition: its own, or 1.2 m/s for a condition without one.
fn walk_speed(cond: &Condition) -> f64 {
    let v = cond.speed_mps;
    if v > 0.0 { v } else { 1.2 }
}

/// Level, uphill or downhill walking at the condition's speed.
pub(super) fn walk(cond: &Condition, subj: &Subject) -> Motion {
    let v = walk_speed(cond);
    let imp = subj.impact_scale;
    let legs = walk_legs(v, cond.incline_deg, cond.actuated, subj);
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
    m
}

/// The walking joint curves of both legs at speed `v` (m/s) on incline `inc` (deg): the
/// template scaled for speed, the incline's changes, the subject's amplitude and style, and
/// with `actuated` the exoskeleton's push-off.
fn walk_legs(v: f64, inc: f64, actuated: bool, subj: &Subject) -> [LegCurves; 2] {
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
        if actuated {
            l.ankle = l.ankle.blend(1.0, &actuation_bump(WALK_TOE_OFF, 4.5), 1.0);
        }
    }
    legs
}

/// Backward walking: close to forward walking played backwards (Thorstensson 1986; Grasso et
/// al. 1998), slower, toe contact first. Cycle phase 0 is the contact = the forward template's
/// toe-off.
pub(super) fn backward_walk(cond: &Condition, subj: &Subject) -> Motion {
    let v = walk_speed(cond);
    let imp = subj.impact_scale;
    let mut m = walk(cond, subj);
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
    m
}

/// Jogging: the running template scaled for speed and incline.
pub(super) fn jog(cond: &Condition, subj: &Subject) -> Motion {
    let v = if cond.speed_mps > 0.0 {
        cond.speed_mps
    } else {
        2.4
    };
    let inc = cond.incline_deg;
    let act = cond.actuated;
    let imp = subj.impact_scale;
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

/// Skipping, close to jogging on purpose (as in the paper): the step-hop template blended
/// 50/50 with the jogging template, a smooth bounce with one dip per contact. Skip stride
/// frequency ~1.2-1.4 Hz (Minetti 1998), close to jogging's.
pub(super) fn skipping(subj: &Subject, rng: &mut impl Rng) -> Motion {
    let imp = subj.impact_scale;
    let mut m = base(Activity::Skipping, rng.random_range(0.72..0.85));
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

/// Side shuffle: lateral steps with the knees bent.
pub(super) fn side_shuffle(subj: &Subject, rng: &mut impl Rng) -> Motion {
    let imp = subj.impact_scale;
    let mut m = base(Activity::SideShuffle, rng.random_range(0.6..0.85));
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

/// Stair ascent and descent, standard steps or low ones (a blend with ramp walking).
pub(super) fn stairs(
    activity: Activity,
    cond: &Condition,
    subj: &Subject,
    rng: &mut impl Rng,
) -> Motion {
    let act = cond.actuated;
    let imp = subj.impact_scale;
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
        let w = if up { 0.35 } else { 0.3 };
        l = blend_with_ramp(&l, w, up, cond, subj);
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

/// `w` of the stair leg `l` blended with `1 - w` of walking at 1 m/s on an 8 deg ramp, up or
/// down (the walking part brings the subject's amplitude, style and actuation with it).
fn blend_with_ramp(l: &LegCurves, w: f64, up: bool, cond: &Condition, subj: &Subject) -> LegCurves {
    let ramp = Condition::new(
        cond.setting,
        cond.actuated,
        1.0,
        if up { 8.0 } else { -8.0 },
    );
    let walking = walk(&ramp, subj);
    let r = &walking.legs[0];
    LegCurves {
        hip: l.hip.blend(w, &r.hip, 1.0 - w),
        knee: l.knee.blend(w, &r.knee, 1.0 - w),
        ankle: l.ankle.blend(w, &r.ankle, 1.0 - w),
        abd: l.abd.blend(w, &r.abd, 1.0 - w),
        axial: l.axial.blend(w, &r.axial, 1.0 - w),
    }
}
