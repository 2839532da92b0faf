//! The keypoint tables of the motions: `(percent of cycle, hip, knee, ankle)` per row, 0 % the
//! foot contact (heel strike) of that leg for gaits, with the source of each table.

/// A keypoint table.
pub(super) type Table = &'static [(f64, f64, f64, f64)];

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
