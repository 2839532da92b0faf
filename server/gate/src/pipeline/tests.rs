use super::*;
use crate::bundle::Golden;
use crate::manifest::Architecture;
use crate::manifest::{
    Calibration, ChannelSpec, GoldenSpec, Manifest, MedianSpec, OnnxSpec, Scaler, ScoreSpec,
};
use crate::score::Scorer;

fn model(window: usize, median: usize) -> Arc<GateModel> {
    model_with(window, median, |_| {})
}

fn model_with(window: usize, median: usize, edit: impl FnOnce(&mut Manifest)) -> Arc<GateModel> {
    let channels: Vec<ChannelSpec> = (0..2)
        .map(|i| ChannelSpec {
            name: format!("c{i}"),
            unit: "u".into(),
            min: -100.0,
            max: 100.0,
        })
        .collect();
    let manifest = Manifest {
        format: "exogate-bundle".into(),
        format_version: 1,
        name: "m".into(),
        version: 1,
        architecture: Architecture::Gan,
        sample_rate_hz: 100.0,
        window,
        channels,
        scaler: Scaler {
            mean: vec![1.0, -2.0],
            std: vec![2.0, 4.0],
        },
        onnx: OnnxSpec {
            file: "model.onnx".into(),
            input: "window".into(),
        },
        score: ScoreSpec::OneMinusD { output: "d".into() },
        threshold: 0.5,
        median_filter: MedianSpec::Samples {
            length: median,
            at_hop: 1,
        },
        window_s: None,
        decision: None,
        calibration: Calibration::Logistic { steepness: 10.0 },
        golden: GoldenSpec {
            inputs: String::new(),
            scores: String::new(),
            rtol: 0.0,
            atol: 0.0,
        },
        provenance: serde_json::Value::Null,
        evaluation: serde_json::Value::Null,
        incremental: None,
    };
    let mut manifest = manifest;
    edit(&mut manifest);
    Arc::new(GateModel {
        dir: "/nonexistent".into(),
        scorer: Scorer::OneMinusD { output: "d".into() },
        mean: vec![1.0, -2.0],
        inv_std: vec![0.5, 0.25],
        golden: Golden {
            inputs: Vec::new(),
            n: 0,
            scores: Vec::new(),
        },
        incremental: crate::bundle::Incremental::Unavailable,
        manifest,
    })
}

fn samples(from: u64, n: u64) -> Vec<f32> {
    (from..from + n)
        .flat_map(|t| [(t as f32 * 0.3).sin() * 5.0, (t as f32 * 0.7).cos() * 9.0])
        .collect()
}

#[test]
fn the_filter_and_the_hold_follow_the_bundle_in_seconds() {
    // A 10 Hz bundle with a 0.5 s filter and its own hold: 5 scores at hop 1, the bundle's
    // hold unless the server overrides it.
    let m = model_with(10, 1, |m| {
        m.sample_rate_hz = 10.0;
        m.median_filter = MedianSpec::Seconds(0.5);
        m.decision = Some(GateConfig {
            hold_s: 1.5,
            ramp_s: 0.25,
        });
    });
    let cfg = crate::gate::GateOverrides::NONE.resolve(&m.manifest);
    assert_eq!((cfg.hold_s, cfg.ramp_s), (1.5, 0.25));
    let over = crate::gate::GateOverrides {
        hold_s: Some(0.0),
        ramp_s: None,
    };
    assert_eq!(over.resolve(&m.manifest).hold_s, 0.0);
    assert_eq!(over.resolve(&m.manifest).ramp_s, 0.25);
    assert_eq!(StreamGate::new(m.clone(), 1, cfg).filter_len(), 5);
    assert_eq!(StreamGate::new(m, 2, cfg).filter_len(), 3);
    // Without `decision` the gate's defaults apply.
    let plain = model(3, 1);
    let d = crate::gate::GateOverrides::NONE.resolve(&plain.manifest);
    assert_eq!(d, GateConfig::default());
}

#[test]
fn windows_are_standardised_channel_major() {
    let mut g = StreamGate::new(model(3, 1), 1, GateConfig::default());
    let mut steps = Vec::new();
    g.push_frames(0, &[1.0, -2.0, 3.0, 2.0], &mut steps);
    assert!(steps.is_empty(), "no full window yet");
    g.push_frames(2, &[5.0, 6.0], &mut steps);
    // channel 0: (1, 3, 5) -> (0, 1, 2); channel 1: (-2, 2, 6) -> (0, 1, 2)
    assert_eq!(
        steps,
        vec![Step::Score {
            seq: 2,
            input: vec![0.0, 1.0, 2.0, 0.0, 1.0, 2.0]
        }]
    );
}

#[test]
fn warm_up_threshold_calibration_and_hold() {
    let cfg = GateConfig {
        hold_s: 0.02,
        ramp_s: 0.0,
    };
    let mut g = StreamGate::new(model(4, 3), 1, cfg);
    // Scores 0.1 x3 warm up the 3-long filter: two warm-up decisions, then a verdict.
    let d: Vec<GateDecision> = (0..8u64).map(|s| g.resolve_score(s, Ok(0.1))).collect();
    assert_eq!(d[0].reason, Reason::WarmUp);
    assert_eq!(d[1].reason, Reason::WarmUp);
    assert_eq!(d[2].filtered_score, Some(0.1));
    let p = 1.0 / (1.0 + (-10.0f64 * (0.1 - 0.5)).exp());
    assert!((d[2].p_ood.unwrap_or(0.0) - p).abs() < 1e-12);
    assert_eq!(d[2].ood, Some(false));
    // Hold 0.02 s = 2 samples at 100 Hz: held from seq 2, engaged at seq 4.
    assert_eq!(d[3].reason, Reason::Hold);
    assert!(d[4].assist && d[4].torque_scale == 1.0, "{:?}", d[4]);
    // One high score does not move the median of 3; two do.
    assert!(g.resolve_score(8, Ok(0.9)).assist);
    let d = g.resolve_score(9, Ok(0.9));
    assert_eq!(
        (d.assist, d.reason, d.ood),
        (false, Reason::OutOfDistribution, Some(true))
    );
    assert_eq!(d.filtered_score, Some(0.9));
}

#[test]
fn problems_reset_the_filter_and_failures_disengage() {
    let cfg = GateConfig {
        hold_s: 0.0,
        ramp_s: 0.0,
    };
    let mut g = StreamGate::new(model(4, 2), 1, cfg);
    g.resolve_score(0, Ok(0.1));
    assert!(g.resolve_score(1, Ok(0.1)).assist);
    let d = g.resolve_problem(2, Reason::SensorFault, "frozen".into());
    assert_eq!(
        (d.assist, d.torque_scale, d.reason),
        (false, 0.0, Reason::SensorFault)
    );
    assert_eq!(
        g.resolve_score(3, Ok(0.1)).reason,
        Reason::WarmUp,
        "the filter starts over"
    );
    assert!(g.resolve_score(4, Ok(0.1)).assist);
    let d = g.resolve_score(5, Ok(f64::NAN));
    assert_eq!((d.assist, d.reason), (false, Reason::ModelError));
    g.resolve_score(6, Ok(0.1));
    assert!(g.resolve_score(7, Ok(0.1)).assist);
    let d = g.resolve_score(8, Err(ScoreFailure::Deadline("late".into())));
    assert_eq!(
        (d.assist, d.reason, d.detail.as_str()),
        (false, Reason::Deadline, "late")
    );
    assert_eq!(g.draining(9).reason, Reason::Draining);
}

#[test]
fn whole_windows_must_advance_by_the_hop() {
    let mut g = StreamGate::new(model(4, 1), 2, GateConfig::default());
    let mut steps = Vec::new();
    g.push_window(3, &samples(0, 4), &mut steps);
    g.push_window(5, &samples(2, 4), &mut steps);
    g.push_window(5, &samples(2, 4), &mut steps); // duplicate
    g.push_window(6, &samples(3, 4), &mut steps); // advanced by 1, hop is 2
    g.push_window(20, &samples(17, 4), &mut steps); // gap
    let kinds: Vec<(u64, Option<Reason>)> = steps
        .iter()
        .map(|s| match s {
            Step::Score { seq, .. } | Step::Advance { seq, .. } => (*seq, None),
            Step::Problem { seq, reason, .. } => (*seq, Some(*reason)),
        })
        .collect();
    assert_eq!(
        kinds,
        vec![
            (3, None),
            (5, None),
            (5, Some(Reason::InvalidInput)),
            (6, Some(Reason::InvalidInput)),
            (20, Some(Reason::SensorFault)),
        ]
    );
}

#[test]
fn frames_and_windows_give_the_same_steps() {
    let mut a = StreamGate::new(model(4, 1), 2, GateConfig::default());
    let mut b = StreamGate::new(model(4, 1), 2, GateConfig::default());
    let data = samples(0, 12);
    let (mut sa, mut sb) = (Vec::new(), Vec::new());
    a.push_frames(0, &data, &mut sa);
    for end in (3..12).step_by(2) {
        let start = (end - 3) * 2;
        b.push_window(end as u64, &data[start..start + 8], &mut sb);
    }
    assert_eq!(sa, sb);
}

fn incremental_model(window: usize) -> Arc<GateModel> {
    use crate::tcn::{TcnModel, TcnSpec};
    let spec = TcnSpec {
        kind: "tcn".into(),
        weights: String::new(),
        branches: 2,
        heads: 1,
        channels: 2,
        filters: 2,
        kernel: 2,
        dilations: vec![1],
        order: "conv_relu_bn".into(),
        tanh: false,
    };
    // per branch: conv 2x2x2 + 3x2, head 1x2 + 1 = 17; two branches.
    let tcn = TcnModel::from_flat(spec, &[0.1; 34]).unwrap_or_else(|e| panic!("{e}"));
    let base = model(window, 2);
    let mut m = GateModel {
        dir: base.dir.clone(),
        manifest: base.manifest.clone(),
        scorer: base.scorer.clone(),
        mean: base.mean.clone(),
        inv_std: base.inv_std.clone(),
        golden: base.golden.clone(),
        incremental: crate::bundle::Incremental::Unavailable,
    };
    m.incremental = crate::bundle::Incremental::Ready {
        model: Arc::new(tcn),
        max_deviation: 0.0,
    };
    Arc::new(m)
}

fn advances(steps: &[Step]) -> Vec<(u64, bool, usize)> {
    steps
        .iter()
        .filter_map(|s| match s {
            Step::Advance {
                seq,
                reset,
                samples,
            } => Some((*seq, *reset, samples.len() / 2)),
            _ => None,
        })
        .collect()
}

#[test]
fn incremental_frames_feed_every_sample_exactly_once() {
    let mut g = StreamGate::with_incremental(incremental_model(4), 2, GateConfig::default());
    assert!(g.is_incremental());
    let mut steps = Vec::new();
    // 3 + 4 + 3 samples: windows end at 3, 5, 7, 9.
    g.push_frames(0, &samples(0, 3), &mut steps);
    g.push_frames(3, &samples(3, 4), &mut steps);
    g.push_frames(7, &samples(7, 3), &mut steps);
    assert_eq!(
        advances(&steps),
        vec![(3, true, 4), (5, false, 2), (7, false, 2), (9, false, 2)]
    );
    // The samples are standardised ((x - mean) / std) in order.
    let Step::Advance { samples: fed, .. } = &steps[1] else {
        panic!()
    };
    let raw = samples(4, 2);
    let want: Vec<f32> = raw
        .chunks_exact(2)
        .flat_map(|r| [(r[0] - 1.0) * 0.5, (r[1] + 2.0) * 0.25])
        .collect();
    assert_eq!(fed, &want);
    // A gap restarts the model state: the next advance resets and carries a whole window.
    steps.clear();
    g.push_frames(20, &samples(20, 4), &mut steps);
    assert_eq!(steps.len(), 2, "{steps:?}");
    assert!(matches!(
        steps[0],
        Step::Problem {
            reason: Reason::SensorFault,
            ..
        }
    ));
    assert_eq!(advances(&steps), vec![(23, true, 4)]);
    // Whole windows are scored as windows even in incremental mode (after the switch from
    // frames, which is a break).
    steps.clear();
    g.push_window(3, &samples(0, 4), &mut steps);
    assert!(matches!(
        steps[0],
        Step::Problem {
            reason: Reason::InvalidInput,
            ..
        }
    ));
    assert!(matches!(steps[1], Step::Score { seq: 3, .. }));
}

/// The samples a gate handed to the model (advances, and feeds when `take` is set), as the
/// runs of samples between two restarts of the model state.
fn fed_runs(g: &mut StreamGate, frames: &[(u64, u64)], take: bool) -> Vec<Vec<f32>> {
    let (mut steps, mut runs) = (Vec::new(), Vec::<Vec<f32>>::new());
    let piece = |reset: bool, s: Vec<f32>, runs: &mut Vec<Vec<f32>>| {
        if reset || runs.is_empty() {
            runs.push(Vec::new());
        }
        if let Some(r) = runs.last_mut() {
            r.extend(s);
        }
    };
    for &(seq, n) in frames {
        g.push_frames(seq, &samples(seq, n), &mut steps);
        for step in steps.drain(..) {
            if let Step::Advance { reset, samples, .. } = step {
                piece(reset, samples, &mut runs);
            }
        }
        if take && let Some((reset, s)) = g.take_feed() {
            assert!(!s.is_empty());
            piece(reset, s, &mut runs);
        }
    }
    runs
}

#[test]
fn a_window_coming_in_is_fed_as_it_arrives_and_the_model_sees_the_same_samples() {
    // Hop 2, window 4: the first window comes in over three frames, then a gap restarts it.
    let frames = [
        (0, 1),
        (1, 2),
        (3, 3),
        (6, 1),
        (7, 2),
        (20, 2),
        (22, 3),
        (25, 1),
    ];
    let m = incremental_model(4);
    let mut whole = StreamGate::with_incremental(m.clone(), 2, GateConfig::default());
    let mut fed = StreamGate::with_incremental(m.clone(), 2, GateConfig::default());
    assert_eq!(
        fed_runs(&mut fed, &frames, true),
        fed_runs(&mut whole, &frames, false),
        "the same samples, in the same order, restarting at the same places"
    );
    // Fed as they come, no advance carries a window that was still coming in.
    let mut g = StreamGate::with_incremental(m, 2, GateConfig::default());
    let mut steps = Vec::new();
    g.push_frames(0, &samples(0, 3), &mut steps);
    assert!(steps.is_empty());
    let (reset, first) = g.take_feed().expect("the window so far");
    assert!(reset, "the first piece restarts the state");
    assert_eq!(first.len(), 3 * 2);
    assert_eq!(g.take_feed(), None, "taken once");
    g.push_frames(3, &samples(3, 1), &mut steps);
    assert_eq!(advances(&steps), vec![(3, false, 1)]);
    // Once the window is whole, the feed waits for the next advance as before (hop 2).
    steps.clear();
    g.push_frames(4, &samples(4, 1), &mut steps);
    assert!(steps.is_empty());
    assert_eq!(g.take_feed(), None);
    g.push_frames(5, &samples(5, 1), &mut steps);
    assert_eq!(advances(&steps), vec![(5, false, 2)]);
}

#[test]
fn a_refused_feed_goes_back_ahead_of_the_next_samples() {
    let mut g = StreamGate::with_incremental(incremental_model(4), 1, GateConfig::default());
    let mut steps = Vec::new();
    g.push_frames(0, &samples(0, 2), &mut steps);
    let (reset, s) = g.take_feed().expect("the window so far");
    // The model's queue was full: the samples come back.
    g.feed_refused(reset, s);
    g.push_frames(2, &samples(2, 1), &mut steps);
    let (reset, s) = g.take_feed().expect("the window so far");
    assert!(reset, "the restart the refused piece carried is kept");
    assert_eq!(s.len(), 3 * 2, "the refused samples, then the new one");
    g.feed_refused(reset, s);
    g.push_frames(3, &samples(3, 1), &mut steps);
    assert_eq!(
        advances(&steps),
        vec![(3, true, 4)],
        "the advance carries them all"
    );
    let Step::Advance { samples: all, .. } = &steps[0] else {
        panic!("an advance")
    };
    let mut reference =
        StreamGate::with_incremental(incremental_model(4), 1, GateConfig::default());
    let mut want = Vec::new();
    reference.push_frames(0, &samples(0, 4), &mut want);
    let Some(Step::Advance { samples: want, .. }) = want.pop() else {
        panic!("an advance")
    };
    assert_eq!(all, &want);
}

#[test]
fn incremental_feed_survives_window_faults_and_is_capped() {
    let mut g = StreamGate::with_incremental(incremental_model(4), 1, GateConfig::default());
    let mut steps = Vec::new();
    // A frozen channel for 8 samples: windows are faults, the samples keep flowing into the
    // feed (capped at one window), and the first clean window's advance resets onto them.
    let frozen: Vec<f32> = (0..8u64).flat_map(|t| [2.0, (t as f32).sin()]).collect();
    g.push_frames(0, &frozen, &mut steps);
    assert!(advances(&steps).is_empty());
    assert_eq!(steps.len(), 5, "windows at 3..=7 are all frozen faults");
    steps.clear();
    g.push_frames(8, &samples(8, 1), &mut steps);
    assert_eq!(advances(&steps), vec![(8, true, 4)], "{steps:?}");
    // A failed step makes the next scores untrusted for a window of samples.
    let d = g.resolve_score(8, Err(ScoreFailure::Deadline("late".into())));
    assert_eq!(d.reason, Reason::Deadline);
    let d = g.resolve_score(9, Ok(0.1));
    assert_eq!(d.reason, Reason::WarmUp);
    assert!(d.detail.contains("resynchronising"));
    let d = g.resolve_score(12, Ok(0.1));
    assert_eq!(d.reason, Reason::WarmUp, "filter of 2 warming up again");
    assert!(!d.detail.contains("resynchronising"));
}
#[test]
fn every_failure_empties_the_filter_and_late_results_are_deadlines() {
    let cfg = GateConfig {
        hold_s: 0.0,
        ramp_s: 0.0,
    };
    let mut g = StreamGate::new(model(4, 2), 1, cfg);
    g.resolve_score(0, Ok(0.1));
    assert!(g.resolve_score(1, Ok(0.1)).assist);
    for (k, failure) in [
        ScoreFailure::Late("result after its deadline".into()),
        ScoreFailure::Deadline("dropped".into()),
        ScoreFailure::Overload("shed".into()),
        ScoreFailure::Model("boom".into()),
    ]
    .into_iter()
    .enumerate()
    {
        let seq = 2 + 3 * k as u64;
        let want = match failure {
            ScoreFailure::Late(_) | ScoreFailure::Deadline(_) => Reason::Deadline,
            ScoreFailure::Overload(_) => Reason::Overload,
            ScoreFailure::Model(_) => Reason::ModelError,
        };
        let d = g.resolve_score(seq, Err(failure));
        assert_eq!((d.assist, d.reason), (false, want));
        let d = g.resolve_score(seq + 1, Ok(0.1));
        assert_eq!(
            d.reason,
            Reason::WarmUp,
            "after {want}: the filter starts over"
        );
        assert!(g.resolve_score(seq + 2, Ok(0.1)).assist);
    }
}

#[test]
fn a_late_incremental_result_does_not_distrust_the_state() {
    let mut g = StreamGate::with_incremental(
        incremental_model(4),
        1,
        GateConfig {
            hold_s: 0.0,
            ramp_s: 0.0,
        },
    );
    let d = g.resolve_score(10, Err(ScoreFailure::Late("late".into())));
    assert_eq!(d.reason, Reason::Deadline);
    // Filter of 2: one warm-up, then a verdict (no resynchronisation: no samples were lost).
    assert_eq!(g.resolve_score(11, Ok(0.1)).reason, Reason::WarmUp);
    assert!(g.resolve_score(12, Ok(0.1)).assist);
}

#[test]
fn a_skipped_frame_restarts_the_signal_without_a_second_report() {
    let mut g = StreamGate::new(model(3, 1), 1, GateConfig::default());
    let mut steps = Vec::new();
    g.push_frames(0, &samples(0, 5), &mut steps);
    assert_eq!(steps.len(), 3);
    steps.clear();
    g.skip_frame(5, 4);
    g.push_frames(9, &samples(9, 3), &mut steps);
    // No gap reported at 9; the window needs 3 new samples.
    assert_eq!(steps.len(), 1, "{steps:?}");
    assert!(matches!(steps[0], Step::Score { seq: 11, .. }));
}

#[test]
fn rebind_keeps_the_samples_and_restarts_the_verdict() {
    let cfg = GateConfig {
        hold_s: 0.0,
        ramp_s: 0.0,
    };
    let mut g = StreamGate::new(model(3, 2), 1, cfg);
    let mut steps = Vec::new();
    g.push_frames(0, &samples(0, 4), &mut steps);
    for s in steps.drain(..) {
        g.resolve(Outcome::Scored {
            seq: s.seq(),
            score: Ok(0.1),
        });
    }
    assert!(g.resolve_score(4, Ok(0.1)).assist);
    // Another layout is refused and changes nothing.
    let other = model_with(3, 2, |m| m.channels[1].name = "other".into());
    let e = g.rebind(other, false).expect_err("other channels");
    assert!(
        matches!(&e, InputMismatch::Channels { theirs, ours, .. }
            if theirs[1] == "other" && ours[1] == "c1"),
        "{e:?}"
    );
    assert_eq!(
        e.to_string(),
        r#"m v1 takes channels ["c0", "other"], the stream was opened for ["c0", "c1"]"#
    );
    let faster = model_with(3, 2, |m| m.sample_rate_hz = 200.0);
    assert_eq!(
        g.rebind(faster, false),
        Err(InputMismatch::SampleRate {
            model: "m".into(),
            version: 1,
            theirs: 200.0,
            ours: 100.0
        })
    );
    let longer = model_with(4, 2, |_| {});
    assert!(matches!(
        g.rebind(longer, false),
        Err(InputMismatch::Window {
            theirs: 4,
            ours: 3,
            ..
        })
    ));
    assert!(g.resolve_score(5, Ok(0.1)).assist);
    // The same layout: the next frame gives a window at once (samples kept), warm-up first.
    let next = model_with(3, 2, |m| m.version = 2);
    g.rebind(next, false).unwrap_or_else(|e| panic!("{e}"));
    g.push_frames(4, &samples(4, 1), &mut steps);
    assert_eq!(steps.len(), 1);
    let d = g.resolve(steps.remove(0).outcome(Some(Ok(0.1))));
    assert_eq!((d.assist, d.reason), (false, Reason::WarmUp));
    assert_eq!(g.model().manifest.version, 2);
}
#[test]
fn frames_at_the_end_of_the_sequence_space_are_refused_not_wrapped() {
    let mut g = StreamGate::new(model(3, 1), 1, GateConfig::default());
    let mut steps = Vec::new();
    g.push_frames(u64::MAX - 1, &samples(0, 2), &mut steps);
    assert_eq!(steps.len(), 1, "{steps:?}");
    assert!(
        matches!(&steps[0], Step::Problem { reason: Reason::InvalidInput, detail, .. } if detail.contains("2^64"))
    );
    steps.clear();
    // The last frame that fits ends at u64::MAX - 1.
    g.push_frames(u64::MAX - 4, &samples(0, 3), &mut steps);
    assert!(
        matches!(steps[..], [Step::Score { seq, .. }] if seq == u64::MAX - 2),
        "{steps:?}"
    );
}

#[test]
fn the_hold_is_exact_at_any_sequence_number() {
    // 100 Hz, hold 0.02 s = 2 samples: at hop 1 the third in-distribution verdict assists,
    // at seq 2^56 as at seq 0 (seq / rate in an f64 steps by many samples up there).
    let cfg = GateConfig {
        hold_s: 0.02,
        ramp_s: 0.0,
    };
    for base in [0u64, 1 << 40, (1 << 56) - 1, u64::MAX - 1000] {
        let mut g = StreamGate::new(model(3, 1), 1, cfg);
        let d: Vec<bool> = (0..4)
            .map(|k| g.resolve_score(base + k, Ok(0.1)).assist)
            .collect();
        assert_eq!(d, [false, false, true, true], "from {base}");
    }
}

#[test]
fn switching_between_frames_and_windows_restarts_the_hold() {
    let mut g = StreamGate::new(model(4, 1), 2, GateConfig::default());
    let mut steps = Vec::new();
    g.push_frames(0, &samples(0, 6), &mut steps);
    g.push_window(255, &samples(252, 4), &mut steps);
    g.push_frames(6, &samples(6, 2), &mut steps);
    let kinds: Vec<Option<Reason>> = steps
        .iter()
        .map(|s| match s {
            Step::Problem { reason, .. } => Some(*reason),
            _ => None,
        })
        .collect();
    assert_eq!(
        kinds,
        vec![
            None,
            None,
            Some(Reason::InvalidInput),
            None,
            Some(Reason::InvalidInput),
            None
        ]
    );
    assert!(
        matches!(&steps[2], Step::Problem { detail, .. } if detail.contains("switched from frames to whole windows"))
    );
}
