//! The building blocks every motion is made of: curves from keypoint tables, the standing
//! skeleton a motion starts from ([`base`]), and the subject's and the exoskeleton's effects on
//! the joint curves (amplitude, gait style, actuation at push-off).

use crate::curve::Fourier;
use crate::subject::Subject;

use super::{Activity, LegCurves, Motion, Vertical};

pub(super) fn curves(table: &[(f64, f64, f64, f64)]) -> (Fourier, Fourier, Fourier) {
    let hip: Vec<(f64, f64)> = table.iter().map(|r| (r.0, r.1)).collect();
    let knee: Vec<(f64, f64)> = table.iter().map(|r| (r.0, r.2)).collect();
    let ankle: Vec<(f64, f64)> = table.iter().map(|r| (r.0, r.3)).collect();
    (
        Fourier::from_keypoints(&hip),
        Fourier::from_keypoints(&knee),
        Fourier::from_keypoints(&ankle),
    )
}

pub(super) fn leg(table: &[(f64, f64, f64, f64)]) -> LegCurves {
    let (hip, knee, ankle) = curves(table);
    LegCurves {
        hip,
        knee,
        ankle,
        abd: Fourier::constant(0.0),
        axial: Fourier::constant(0.0),
    }
}

pub(super) fn kp(points: &[(f64, f64)]) -> Fourier {
    Fourier::from_keypoints(points)
}

pub(super) fn constant_leg(hip: f64, knee: f64, ankle: f64) -> LegCurves {
    leg(&[(0.0, hip, knee, ankle)])
}

/// Stance-weight over the walking cycle: 1 in mid stance, 0 in swing (for incline effects).
pub(super) fn stance_weight() -> Fourier {
    kp(&[
        (0.0, 0.6),
        (10.0, 1.0),
        (50.0, 1.0),
        (62.0, 0.4),
        (75.0, 0.0),
        (90.0, 0.0),
    ])
}

pub(super) fn warp_for(template_to: f64, to: f64) -> Fourier {
    crate::curve::stance_warp(template_to, to)
}

/// Actuation: the exoskeleton's plantarflexion torque at push-off adds plantarflexion around
/// toe-off (ExoBoot studies report ~5-8 deg more peak plantarflexion; e.g. Galle et al. 2017,
/// Mooney & Herr 2016) and slightly less late-stance dorsiflexion.
pub(super) fn actuation_bump(template_to: f64, depth: f64) -> Fourier {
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

pub(super) fn bilateral(l: LegCurves) -> [LegCurves; 2] {
    [l.clone(), l]
}

/// A default motion skeleton (standing still) to fill in.
pub(super) fn base(activity: Activity, period: f64) -> Motion {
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

pub(super) fn apply_subject(legs: &mut [LegCurves; 2], subj: &Subject, ankle_rom: bool) {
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

pub(super) fn apply_style(legs: &mut [LegCurves; 2], subj: &Subject) {
    let st = subject_style(subj);
    for (l, s) in legs.iter_mut().zip(st.iter()) {
        l.hip = l.hip.blend(1.0, &s[0], 1.0);
        l.knee = l.knee.blend(1.0, &s[1], 1.0);
        l.ankle = l.ankle.blend(1.0, &s[2], 1.0);
    }
}
