use std::sync::Arc;

use exogate_gate::gate::{GateDecision, Reason};
use proptest::prelude::*;

use super::*;
use crate::phase::{Estimate, LegPhase};
use crate::profile::TorqueProfile;
use crate::testutil::{RATE, profile, profile_json, tiny_model};

fn decision(seq: u64, assist: bool, torque_scale: f64) -> GateDecision {
    GateDecision {
        seq,
        score: Some(0.0),
        filtered_score: Some(0.0),
        threshold: 1.0,
        p_ood: Some(0.0),
        ood: Some(!assist),
        assist,
        torque_scale,
        reason: if assist {
            Reason::InDistribution
        } else {
            Reason::OutOfDistribution
        },
        detail: String::new(),
    }
}

fn walking(seq: u64, phase: f64) -> Estimate {
    let leg = LegPhase {
        phase,
        spread: 0.01,
        amplitude: 0.95,
        stride_hz: Some(1.0),
    };
    Estimate {
        seq,
        legs: Some([leg, leg]),
    }
}

fn controller(cfg: ControllerConfig) -> Controller {
    Controller::new(tiny_model(), Arc::new(profile()), cfg, 1)
}

const PEAK_PHASE: f64 = 0.529;

#[test]
fn disengaged_is_exactly_zero_at_once_from_any_torque() {
    let mut c = controller(ControllerConfig::default());
    let mut torque = 0.0;
    for seq in 0..200 {
        torque = c
            .command_at(&decision(seq, true, 1.0), Some(&walking(seq, PEAK_PHASE)))
            .left
            .torque_nm;
    }
    assert!(torque > 20.0, "ramped up to the peak: {torque}");
    let cmd = c.command_at(&decision(200, false, 0.0), Some(&walking(200, PEAK_PHASE)));
    for leg in cmd.legs() {
        assert_eq!(leg.torque_nm, 0.0);
        assert_eq!(leg.limit, Limit::Disengaged);
    }
    // Engaged again, with torque scale 1 straight away: the rise starts from 0.
    let cmd = c.command_at(&decision(201, true, 1.0), Some(&walking(201, PEAK_PHASE)));
    assert_eq!(cmd.left.limit, Limit::RiseRate);
    assert!((cmd.left.torque_nm - 200.0 / RATE).abs() < 1e-9);
}

#[test]
fn the_rise_is_held_to_the_profiles_rate_and_the_torque_to_the_smallest_cap() {
    let mut c = controller(ControllerConfig {
        max_torque_nm: 30.0,
        ..ControllerConfig::default()
    });
    let mut prev = 0.0;
    let mut limits = Vec::new();
    for seq in 0..400 {
        let cmd = c.command_at(&decision(seq, true, 1.0), Some(&walking(seq, PEAK_PHASE)));
        let t = cmd.left.torque_nm;
        assert!(
            t - prev <= 200.0 / RATE + 1e-9,
            "rate at {seq}: {prev} -> {t}"
        );
        assert!(t <= 25.0, "device cap 25 below the profile's 28");
        limits.push(cmd.left.limit);
        prev = t;
    }
    assert_eq!(limits[0], Limit::RiseRate);
    assert_eq!(*limits.last().expect("some"), Limit::DeviceCap);
    assert!((prev - 25.0).abs() < 1e-9);
    // The server's cap below the device's.
    let mut c = controller(ControllerConfig {
        max_torque_nm: 10.0,
        ..ControllerConfig::default()
    });
    let mut last = None;
    for seq in 0..400 {
        last = Some(c.command_at(&decision(seq, true, 1.0), Some(&walking(seq, PEAK_PHASE))));
    }
    let last = last.expect("commands");
    assert_eq!(last.left.limit, Limit::ServerCap);
    assert_eq!(last.left.torque_nm, 10.0);
    assert_eq!(
        last.valid_until_seq, 400,
        "valid until the next decision, one hop on"
    );
}

#[test]
fn the_profile_peak_binds_when_it_is_the_smallest() {
    let mut j = profile_json();
    j["device_cap_nm"] = serde_json::json!(100.0);
    j["spline"] = serde_json::json!({"peak_time": 0.5, "rise_time": 0.2, "fall_time": 0.1});
    let p = TorqueProfile::parse(&j.to_string(), "p1/1.json").expect("valid");
    let mut c = Controller::new(tiny_model(), Arc::new(p), ControllerConfig::default(), 1);
    let mut last = None;
    for seq in 0..400 {
        last = Some(c.command_at(&decision(seq, true, 1.0), Some(&walking(seq, 0.5))));
    }
    let last = last.expect("commands");
    assert!((last.left.torque_nm - 28.0).abs() < 1e-9, "{last:?}");
    assert_eq!(
        last.left.limit,
        Limit::None,
        "at the peak the curve is the peak"
    );
}

#[test]
fn a_leg_whose_phase_is_unsure_gets_zero_with_the_reason() {
    let mut c = controller(ControllerConfig::default());
    let ok = LegPhase {
        phase: PEAK_PHASE,
        spread: 0.01,
        amplitude: 0.9,
        stride_hz: Some(1.0),
    };
    let cases = [
        (LegPhase { spread: 0.2, ..ok }, Limit::PhaseSpread),
        (
            LegPhase {
                amplitude: 0.1,
                ..ok
            },
            Limit::PhaseSpread,
        ),
        (
            LegPhase {
                stride_hz: None,
                ..ok
            },
            Limit::StridePeriod,
        ),
        (
            LegPhase {
                stride_hz: Some(0.1),
                ..ok
            },
            Limit::StridePeriod,
        ),
        (
            LegPhase {
                stride_hz: Some(5.0),
                ..ok
            },
            Limit::StridePeriod,
        ),
        (
            LegPhase {
                stride_hz: Some(-1.0),
                ..ok
            },
            Limit::Backwards,
        ),
    ];
    for (seq, (bad, why)) in cases.into_iter().enumerate() {
        let e = Estimate {
            seq: seq as u64,
            legs: Some([bad, ok]),
        };
        let cmd = c.command_at(&decision(seq as u64, true, 1.0), Some(&e));
        assert_eq!(cmd.left.torque_nm, 0.0, "{why:?}");
        assert_eq!(cmd.left.limit, why);
        assert_ne!(cmd.right.limit, why, "the other leg is judged on its own");
    }
    let cmd = c.command_at(&decision(10, true, 1.0), None);
    assert_eq!(cmd.left.limit, Limit::NoPhase);
    let e = Estimate {
        seq: 11,
        legs: None,
    };
    assert_eq!(
        c.command_at(&decision(11, true, 1.0), Some(&e)).right.limit,
        Limit::NoPhase
    );
}

#[test]
fn a_new_profile_version_fades_in_over_at_least_a_stride_naming_both() {
    let mut c = controller(ControllerConfig {
        max_torque_nm: 100.0,
        ..ControllerConfig::default()
    });
    let mut j = profile_json();
    j["version"] = serde_json::json!(2);
    j["peak_torque_nm_per_kg"] = serde_json::json!(0.2);
    let v2 = Arc::new(TorqueProfile::parse(&j.to_string(), "p1/2.json").expect("valid"));
    for seq in 0..300 {
        c.command_at(&decision(seq, true, 1.0), Some(&walking(seq, PEAK_PHASE)));
    }
    c.set_profile(v2);
    let longest = (2.0 * RATE) as u64; // stride_period_s.max, default 2 s
    let mut blends = Vec::new();
    for seq in 300..300 + longest + 5 {
        let cmd = c.command_at(&decision(seq, true, 1.0), Some(&walking(seq, PEAK_PHASE)));
        assert_eq!(cmd.profile.version, 2);
        if seq < 300 + longest {
            assert_eq!(cmd.profile.from_version, Some(1), "at {seq}");
            let want = (1.0 - cmd.profile.blend) * 28.0 + cmd.profile.blend * 14.0;
            assert!(
                (cmd.left.profile_torque_nm
                    - want * crate::profile::Spline::ZHANG_2017.at(PEAK_PHASE))
                .abs()
                    < 1e-9
            );
        } else {
            assert_eq!(cmd.profile.from_version, None);
            assert_eq!(cmd.profile.blend, 1.0);
        }
        blends.push(cmd.profile.blend);
    }
    assert!(
        blends.windows(2).all(|w| w[1] >= w[0]),
        "the blend only grows"
    );
}

#[test]
fn the_last_word_is_zero() {
    let mut c = controller(ControllerConfig::default());
    for seq in 0..100 {
        c.command_at(&decision(seq, true, 1.0), Some(&walking(seq, PEAK_PHASE)));
    }
    let w = c.last_word(100);
    assert!(
        w.legs()
            .iter()
            .all(|l| l.torque_nm == 0.0 && l.limit == Limit::Disengaged)
    );
}

/// A leg's draw: phase, spread, amplitude, stride frequency.
type LegDraw = (f64, f64, f64, Option<f64>);

/// One decision of a random stream: a step of 1-8 samples, the gate's verdict and scale, the
/// phase estimate (or none) per leg, and sometimes a new profile version.
#[derive(Debug, Clone)]
struct Event {
    step: u64,
    assist: bool,
    scale: f64,
    legs: Option<[LegDraw; 2]>,
    new_profile: Option<(f64, f64, f64, f64)>,
}

/// Mostly a leg the controller assists (so torque rises, hits caps and fades), sometimes
/// anything.
fn leg_strategy() -> impl Strategy<Value = LegDraw> {
    prop_oneof![
        3 => (0.3f64..0.65, 0.0f64..0.04, 0.6f64..1.0, (0.6f64..1.9).prop_map(Some)),
        1 => (0.0f64..1.0, 0.0f64..0.2, 0.0f64..1.0, prop::option::of(-3.0f64..3.0)),
    ]
}

fn event_strategy() -> impl Strategy<Value = Event> {
    (
        1u64..8,
        any::<bool>(),
        prop_oneof![Just(1.0), 0.0f64..1.0, Just(f64::NAN)],
        prop::option::of([leg_strategy(), leg_strategy()]),
        prop::option::weighted(
            0.02,
            (0.0f64..1.5, 1.0f64..500.0, 1.0f64..60.0, 30.0f64..150.0),
        ),
    )
        .prop_map(|(step, assist, scale, legs, new_profile)| Event {
            step,
            assist,
            scale,
            legs,
            new_profile,
        })
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 64, .. ProptestConfig::default() })]

    /// Over random streams, profiles and fades: no command above its cap, no rise above its
    /// rate, no torque while disengaged, never negative, never NaN.
    #[test]
    fn no_stream_breaks_the_safety_policy(
        events in prop::collection::vec(event_strategy(), 1..400),
        server_cap in 1.0f64..60.0,
    ) {
        let model = tiny_model();
        let mut profile = Arc::new(profile());
        let mut c = Controller::new(model, profile.clone(), ControllerConfig {
            max_torque_nm: server_cap,
            ..ControllerConfig::default()
        }, 1);
        let mut seq = 0u64;
        let mut prev: Option<(u64, [f64; 2])> = None;
        let mut version = 1;
        let mut peak_seen: f64 = 0.0;
        // The strictest cap and rate of any version the stream has seen lately (a fade takes
        // the stricter of two; this bounds both).
        let mut cap = profile.device_cap_nm.min(profile.peak_nm());
        let mut rate = profile.rise_rate_nm_per_s;
        for ev in events {
            if let Some((peak, r, dev, mass)) = ev.new_profile {
                version += 1;
                let mut j = profile_json();
                j["version"] = serde_json::json!(version);
                j["peak_torque_nm_per_kg"] = serde_json::json!(peak);
                j["rise_rate_nm_per_s"] = serde_json::json!(r);
                j["device_cap_nm"] = serde_json::json!(dev);
                j["body_mass_kg"] = serde_json::json!(mass);
                let p = Arc::new(TorqueProfile::parse(&j.to_string(), "p").expect("valid"));
                cap = cap.max(p.device_cap_nm.min(p.peak_nm()));
                rate = rate.max(p.rise_rate_nm_per_s);
                profile = p.clone();
                c.set_profile(p);
            }
            seq += ev.step;
            let legs = ev.legs.map(|l| l.map(|(phase, spread, amplitude, stride_hz)| LegPhase {
                phase, spread, amplitude, stride_hz,
            }));
            let e = Estimate { seq, legs };
            let cmd = c.command_at(&decision(seq, ev.assist, ev.scale), Some(&e));
            prop_assert_eq!(cmd.valid_until_seq, seq + 1);
            for (k, leg) in cmd.legs().into_iter().enumerate() {
                let t = leg.torque_nm;
                prop_assert!(t.is_finite() && t >= 0.0, "{:?}", leg);
                prop_assert!(t <= server_cap + 1e-9, "server cap: {:?}", leg);
                prop_assert!(t <= cap + 1e-9, "profile caps: {:?}", leg);
                if !ev.assist {
                    prop_assert_eq!(t, 0.0);
                    prop_assert_eq!(leg.limit, Limit::Disengaged);
                }
                if leg.limit.zeroes() {
                    prop_assert_eq!(t, 0.0);
                }
                let (last_seq, last) = prev.unwrap_or((seq - 1, [0.0; 2]));
                let dt = (seq - last_seq) as f64 / RATE;
                prop_assert!(t <= last[k] + rate * dt + 1e-9, "rise {} -> {} in {} s", last[k], t, dt);
            }
            prev = Some((seq, [cmd.left.torque_nm, cmd.right.torque_nm]));
            peak_seen = peak_seen.max(cmd.left.torque_nm);
        }
        let _ = profile;
        // Not a vacuous pass: streams long enough to assist do command torque.
        if seq > 300 {
            prop_assert!(peak_seen > 0.0);
        }
    }
}
