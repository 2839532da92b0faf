//! Physical plausibility of generated data (issue 2). Numbers and their sources:
//! - cadence 100-125 steps/min at 1.2 m/s (Grieve & Gear 1966; Kirtley 1985: ~105-120);
//! - stance ~60 % of the cycle (Perry 1992: 60-62 % at natural speed); tolerance 0.56-0.66 covers
//!   the speed/subject spread of normative data (Hebenstreit 2015);
//! - ankle range of motion 20-35 deg over the cycle (Winter 1991: ~30 deg, SD ~5);
//! - peak plantarflexion at toe-off ~20-25 deg: Winter's unassisted ~18-20 deg, plus ~5 deg when
//!   the exoskeleton assists push-off; tolerance 14-30 deg (about +-2 inter-subject SD);
//! - shank angular velocity peak in swing 200-450 deg/s (Aminian 2002; Tong & Granat 1999);
//! - accelerometer norm ~1 g standing still (gravity; bias and noise of +-0.05 g allowed).

use exo_sim::{Activity, CHANNELS, Condition, RATE_HZ, Setting, Subject, synthesize_trial};

const L_GZ: usize = 5;
const L_ANG: usize = 6;
const L_VEL: usize = 7;

struct GaitStats {
    cadence_labels: f64,
    cadence_signal: f64,
    stance: f64,
    rom: f64,
    pf_at_to: f64,
    swing_peak: f64,
}

fn col(data: &[f32], c: usize) -> Vec<f64> {
    data.iter()
        .skip(c)
        .step_by(CHANNELS)
        .map(|&v| v as f64)
        .collect()
}

fn gait_stats(subject: &Subject, actuated: bool) -> GaitStats {
    let dur = 30.0;
    let td = synthesize_trial(
        subject,
        Activity::Walk,
        Condition::new(Setting::Treadmill, actuated, 1.2, 0.0),
        dur,
        7,
    );
    let ang = col(&td.data, L_ANG);
    let gz = col(&td.data, L_GZ);
    let ph: Vec<f32> = td
        .labels
        .l_phase
        .iter()
        .map(|p| p.expect("walking has phase"))
        .collect();
    // heel strikes: phase wraps
    let hs: Vec<usize> = (1..ph.len()).filter(|&i| ph[i] < ph[i - 1] - 0.5).collect();
    let strides = (hs.len() - 1) as f64;
    let span = (hs[hs.len() - 1] - hs[0]) as f64 / RATE_HZ;
    let cadence_labels = 2.0 * strides / span * 60.0;
    // swing peaks of the gyro (signal-based cadence)
    let mut peaks = Vec::new();
    let mut last = 0usize;
    for i in 1..gz.len() - 1 {
        if gz[i] > 150.0
            && gz[i] >= gz[i - 1]
            && gz[i] > gz[i + 1]
            && (peaks.is_empty() || i - last > 70)
        {
            peaks.push(i);
            last = i;
        }
    }
    let cadence_signal = 2.0 * (peaks.len() - 1) as f64
        / ((peaks[peaks.len() - 1] - peaks[0]) as f64 / RATE_HZ)
        * 60.0;
    let (mut st, mut rom, mut pf, mut sw) = (0.0, 0.0, 0.0, 0.0);
    for w in hs.windows(2) {
        let (a, b) = (w[0], w[1]);
        let cyc = &ang[a..b];
        let (imin, &mn) = cyc
            .iter()
            .enumerate()
            .min_by(|x, y| x.1.total_cmp(y.1))
            .unwrap_or((0, &0.0));
        let mx = cyc.iter().cloned().fold(f64::MIN, f64::max);
        st += imin as f64 / (b - a) as f64;
        rom += mx - mn;
        pf += -mn;
        sw += gz[a..b].iter().cloned().fold(f64::MIN, f64::max);
    }
    let n = strides;
    GaitStats {
        cadence_labels,
        cadence_signal,
        stance: st / n,
        rom: rom / n,
        pf_at_to: pf / n,
        swing_peak: sw / n,
    }
}

#[test]
fn level_walking_at_1_2_mps_is_plausible() {
    for seed in [42u64, 7, 1234] {
        for i in 1..=4 {
            let subj = Subject::from_seed(&format!("s{i:02}"), seed);
            for actuated in [false, true] {
                let g = gait_stats(&subj, actuated);
                let msg = format!(
                    "seed {seed} s{i:02} actuated {actuated}: cadence {:.1}/{:.1} steps/min, stance {:.3}, ROM {:.1}, PF@TO {:.1}, swing peak {:.0}",
                    g.cadence_labels, g.cadence_signal, g.stance, g.rom, g.pf_at_to, g.swing_peak
                );
                println!("{msg}");
                assert!((100.0..=125.0).contains(&g.cadence_labels), "{msg}");
                assert!((g.cadence_signal - g.cadence_labels).abs() < 3.0, "{msg}");
                assert!((0.56..=0.66).contains(&g.stance), "{msg}");
                assert!((20.0..=35.0).contains(&g.rom), "{msg}");
                assert!((14.0..=30.0).contains(&g.pf_at_to), "{msg}");
                assert!((200.0..=450.0).contains(&g.swing_peak), "{msg}");
            }
        }
    }
}

#[test]
fn actuation_adds_plantarflexion_at_push_off() {
    let subj = Subject::from_seed("s01", 42);
    let u = gait_stats(&subj, false);
    let a = gait_stats(&subj, true);
    println!(
        "PF@TO unactuated {:.1}, actuated {:.1}",
        u.pf_at_to, a.pf_at_to
    );
    assert!(a.pf_at_to > u.pf_at_to + 3.0);
    assert!(a.pf_at_to < u.pf_at_to + 8.0);
}

#[test]
fn accel_norm_is_one_g_standing_still() {
    for i in 1..=3 {
        let subj = Subject::from_seed(&format!("v{i:02}"), 42);
        let td = synthesize_trial(
            &subj,
            Activity::Standing,
            Condition::still(Setting::Lab, false),
            10.0,
            3,
        );
        for leg in 0..2 {
            let b = leg * 8;
            let n = td.samples();
            let mut mean = 0.0;
            for r in 0..n {
                let row = &td.data[r * CHANNELS..(r + 1) * CHANNELS];
                let (x, y, z) = (row[b] as f64, row[b + 1] as f64, row[b + 2] as f64);
                mean += (x * x + y * y + z * z).sqrt();
            }
            mean /= n as f64;
            println!("v{i:02} leg {leg}: mean |a| standing {mean:.4} g");
            assert!((mean - 1.0).abs() < 0.05, "mean |a| {mean}");
        }
    }
}

#[test]
fn ankle_velocity_is_the_finite_difference_of_the_angle() {
    let subj = Subject::from_seed("s03", 42);
    for act in [Activity::Walk, Activity::Jog, Activity::JumpInPlace] {
        let td = synthesize_trial(
            &subj,
            act,
            Condition::new(Setting::Treadmill, true, 1.5, 0.0),
            5.0,
            1,
        );
        for leg in 0..2 {
            let ang = col(&td.data, leg * 8 + L_ANG);
            let vel = col(&td.data, leg * 8 + L_VEL);
            for i in 1..ang.len() {
                let fd = (ang[i] - ang[i - 1]) * RATE_HZ;
                assert!(
                    (fd - vel[i]).abs() < 0.02,
                    "{act:?} leg {leg} sample {i}: {fd} vs {}",
                    vel[i]
                );
            }
        }
    }
}
