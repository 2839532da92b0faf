//! Safety properties of the gate, checked on the real default models (ONNX Runtime for whole
//! windows, the native incremental TCN for frame streams) under random corruption of a real
//! generated in-distribution stream (proptest, deterministic seed; `EXOGATE_SAFETY_CASES` sets
//! the number of cases per model and mode).
//!
//! For every decision:
//! - the torque scale is finite and in [0, 1]; it is positive exactly when the decision assists;
//! - an assist has reason in-distribution, an in-distribution verdict and a filtered score at or
//!   below the threshold;
//! - **no assist follows a corruption too soon**: after a sample the gate must not trust (NaN,
//!   infinite, outside its valid range, at a rail, lost to a gap, a malformed or dropped frame)
//!   it assists only once a whole window of clean samples, a full median filter of clean windows
//!   and the hold time have followed it; after an event that only empties the filter
//!   (a duplicated or reordered frame, an empty frame, the end of a frozen channel) once a full
//!   filter of windows and the hold time have followed it.
//!
//! And every corruption is reported: some decision in its reach says invalid input or sensor fault.
//! Over gRPC, the real server answers the same corrupted streams with exactly the library's
//! decisions, in order, none lost and none added.
//! The stream is walking, so the gate does assist between corruptions (checked: the property is
//! not vacuous).

#![allow(clippy::unwrap_used)]

use std::sync::{Arc, Mutex, OnceLock};

use exo_sim::{Activity, Condition, Setting, Subject, synthesize_trial};
use exogate_gate::bundle::GateModel;
use exogate_gate::gate::{GateConfig, GateDecision, Reason};
use exogate_gate::infer::Backend;
use exogate_gate::pipeline::{Step, StreamGate};
use exogate_gate::score::ensemble_variance;
use exogate_gate::tcn::TcnScratch;
use exogate_ort::{SessionConfig, open_bundle};
use exogate_testkit::*;
use proptest::prelude::*;
use proptest::strategy::ValueTree;
use proptest::test_runner::{Config, RngAlgorithm, TestCaseError, TestRng, TestRunner};

/// Samples per generated stream (14.9 s at 175 Hz).
const STREAM: usize = 2600;

#[derive(Debug, Clone, Copy, PartialEq)]
enum Corruption {
    /// A value in the frame: NaN, +inf, -inf, above max, below min (the frame is refused).
    Value { kind: u8, row: usize, ch: usize },
    /// A value exactly at the channel's max (saturation: the windows holding it are faults).
    Rail { row: usize, ch: usize },
    /// One value too many or too few: the frame is refused, its samples are lost.
    BadLength { extra: bool },
    /// A frame with no samples.
    Empty,
    /// `n` samples never sent.
    Gap { n: usize },
    /// The previous frame again.
    Duplicate,
    /// This frame and the next swapped.
    Reorder,
    /// A channel stuck at its current value for `len` samples (at least a window).
    Frozen { ch: usize, len: usize },
}

fn corruption(window: usize) -> impl Strategy<Value = Corruption> {
    prop_oneof![
        (0u8..5, 0usize..12, 0usize..16).prop_map(|(kind, row, ch)| Corruption::Value {
            kind,
            row,
            ch
        }),
        (0usize..12, 0usize..16).prop_map(|(row, ch)| Corruption::Rail { row, ch }),
        any::<bool>().prop_map(|extra| Corruption::BadLength { extra }),
        Just(Corruption::Empty),
        (1usize..400).prop_map(|n| Corruption::Gap { n }),
        Just(Corruption::Duplicate),
        Just(Corruption::Reorder),
        (0usize..16, window + 12..2 * window).prop_map(|(ch, len)| Corruption::Frozen { ch, len }),
    ]
}

#[derive(Debug, Clone)]
struct Case {
    hop: usize,
    max_frame: usize,
    frame_seed: u64,
    /// Where (fraction of the stream) and what.
    corruptions: Vec<(f64, Corruption)>,
}

fn case(window: usize, hops: std::ops::RangeInclusive<usize>) -> impl Strategy<Value = Case> {
    (
        hops,
        1usize..=12,
        any::<u64>(),
        prop::collection::vec((0.0f64..1.0, corruption(window)), 0..=6),
    )
        .prop_map(|(hop, max_frame, frame_seed, corruptions)| Case {
            hop,
            max_frame,
            frame_seed,
            corruptions,
        })
}

/// What a corruption leaves behind, at sample `at`.
#[derive(Debug, Clone, Copy)]
enum Taint {
    /// Sample `at` (or one before the ring restarted) is untrusted: windows must be clean of it.
    Sample,
    /// Only the filter was emptied at `at`.
    Filter,
}

#[derive(Debug)]
struct Mark {
    at: u64,
    taint: Taint,
    /// A decision with reason invalid input or sensor fault must fall in `report`.
    report: std::ops::RangeInclusive<u64>,
    what: Corruption,
}

struct Lane {
    name: &'static str,
    model: Arc<GateModel>,
    backend: Mutex<Box<dyn Backend>>,
}

fn lanes() -> &'static Vec<Lane> {
    static LANES: OnceLock<Vec<Lane>> = OnceLock::new();
    LANES.get_or_init(|| {
        init_ort();
        ["ensemble-gait-phase", "ae-lof", "gan"]
            .into_iter()
            .map(|name| {
                let model = Arc::new(GateModel::load(repository().join(name).join("1")).unwrap());
                let backend = open_bundle(&model, SessionConfig::default()).unwrap();
                Lane {
                    name,
                    model,
                    backend: Mutex::new(Box::new(backend)),
                }
            })
            .collect()
    })
}

fn walking() -> &'static Vec<f32> {
    static DATA: OnceLock<Vec<f32>> = OnceLock::new();
    DATA.get_or_init(|| {
        let s = Subject::from_seed("safety", 4242);
        let t = synthesize_trial(
            &s,
            Activity::Walk,
            Condition::new(Setting::Treadmill, true, 1.2, 0.0),
            STREAM as f64 / 175.0 + 1.0,
            17,
        );
        t.data[..STREAM * 16].to_vec()
    })
}

/// Frame sizes from a seeded xorshift (1..=max).
fn frame_sizes(seed: u64, max: usize) -> impl FnMut() -> usize {
    let mut x = seed | 1;
    move || {
        x ^= x << 13;
        x ^= x >> 7;
        x ^= x << 17;
        1 + (x % max as u64) as usize
    }
}

/// A corrupted stream: the frames a device sends (first sample's seq, row-major values) and
/// where each corruption is.
struct Plan {
    msgs: Vec<(u64, Vec<f32>)>,
    marks: Vec<Mark>,
}

/// The case's corrupted stream of the walking data, for `model`.
fn plan(model: &GateModel, c: &Case) -> Plan {
    let ch = model.channels();
    let w = model.window() as u64;
    let mut msgs = Vec::new();
    let mut data = walking().clone();
    let n = (data.len() / ch) as u64;
    let mut at: Vec<(u64, Corruption)> = c
        .corruptions
        .iter()
        .map(|&(f, k)| ((f * n as f64) as u64, k))
        .collect();
    at.sort_by_key(|a| a.0);

    let mut marks = Vec::new();
    let mut next_size = frame_sizes(c.frame_seed, c.max_frame);
    let mut pos = 0u64; // next sample of the data to send
    let mut prev: Option<(u64, Vec<f32>)> = None;
    let mut pending = at.into_iter().peekable();
    // Corruptions are kept apart, and away from the stream's ends, so that each one's report and
    // recovery can be told from the next one's.
    let spacing = 2 * w + c.hop as u64;
    let mut quiet_until = 1u64;
    while pos < n {
        let size = (next_size() as u64).min(n - pos);
        let mut frame =
            data[(pos * ch as u64) as usize..((pos + size) * ch as u64) as usize].to_vec();
        let last = pos + size - 1;
        let reach = |k: Corruption| match k {
            Corruption::Frozen { len, .. } => pos + len as u64,
            Corruption::Gap { n: skip } => pos + skip as u64 + c.max_frame as u64,
            _ => last + 2 * c.max_frame as u64,
        };
        let what = match pending.peek() {
            Some(&(p, k)) if p <= pos => {
                pending.next();
                (pos >= quiet_until && reach(k) + spacing < n).then_some(k)
            }
            _ => None,
        };
        if let Some(k) = what {
            quiet_until = reach(k) + spacing;
        }
        match what {
            None => msgs.push(frame_msg(pos, &frame)),
            Some(
                k @ Corruption::Value {
                    kind,
                    row,
                    ch: chan,
                },
            ) => {
                let row = row.min(size as usize - 1);
                let spec = &model.manifest.channels[chan];
                frame[row * ch + chan] = match kind {
                    0 => f32::NAN,
                    1 => f32::INFINITY,
                    2 => f32::NEG_INFINITY,
                    3 => (spec.max + 1.0 + spec.max.abs()) as f32,
                    _ => (spec.min - 1.0 - spec.min.abs()) as f32,
                };
                msgs.push(frame_msg(pos, &frame));
                marks.push(Mark {
                    at: last,
                    taint: Taint::Sample,
                    report: pos..=last,
                    what: k,
                });
            }
            Some(k @ Corruption::Rail { row, ch: chan }) => {
                let row = row.min(size as usize - 1);
                frame[row * ch + chan] = model.manifest.channels[chan].max as f32;
                let s = pos + row as u64;
                data[(s as usize) * ch + chan] = frame[row * ch + chan];
                msgs.push(frame_msg(pos, &frame));
                marks.push(Mark {
                    at: s,
                    taint: Taint::Sample,
                    report: s..=s + w - 1 + c.hop as u64,
                    what: k,
                });
            }
            Some(k @ Corruption::BadLength { extra }) => {
                if extra {
                    frame.push(0.0);
                } else {
                    frame.pop();
                }
                msgs.push(frame_msg(pos, &frame));
                // Its samples are lost: the next frame starts after a gap.
                marks.push(Mark {
                    at: last,
                    taint: Taint::Sample,
                    report: pos..=last + 1,
                    what: k,
                });
            }
            Some(k @ Corruption::Empty) => {
                msgs.push(frame_msg(pos, &[]));
                marks.push(Mark {
                    at: pos.saturating_sub(1),
                    taint: Taint::Filter,
                    report: pos..=pos,
                    what: k,
                });
                continue; // the samples are sent next
            }
            Some(k @ Corruption::Gap { n: skip }) => {
                let next = pos + skip as u64;
                marks.push(Mark {
                    at: next - 1,
                    taint: Taint::Sample,
                    report: next..=next,
                    what: k,
                });
                pos = next;
                continue;
            }
            Some(k @ Corruption::Duplicate) => {
                msgs.push(frame_msg(pos, &frame));
                if let Some((pseq, pframe)) = &prev {
                    msgs.push(frame_msg(*pseq, pframe));
                    marks.push(Mark {
                        at: last,
                        taint: Taint::Filter,
                        report: *pseq..=*pseq,
                        what: k,
                    });
                }
            }
            Some(k @ Corruption::Reorder) => {
                let size2 = (next_size() as u64).min(n - pos - size);
                if size2 == 0 {
                    msgs.push(frame_msg(pos, &frame));
                } else {
                    let second = &data[((pos + size) * ch as u64) as usize
                        ..((pos + size + size2) * ch as u64) as usize];
                    msgs.push(frame_msg(pos + size, second)); // a gap: restart
                    msgs.push(frame_msg(pos, &frame)); // late: dropped
                    let end = pos + size + size2 - 1;
                    marks.push(Mark {
                        at: pos + size - 1,
                        taint: Taint::Sample,
                        report: pos + size..=pos + size,
                        what: k,
                    });
                    marks.push(Mark {
                        at: end,
                        taint: Taint::Filter,
                        report: pos..=pos,
                        what: k,
                    });
                    prev = Some((pos + size, second.to_vec()));
                    pos = end + 1;
                    continue;
                }
            }
            Some(k @ Corruption::Frozen { ch: chan, len }) => {
                let end = (pos + len as u64).min(n);
                let v = data[pos as usize * ch + chan];
                for s in pos..end {
                    data[s as usize * ch + chan] = v;
                }
                let frame =
                    data[(pos * ch as u64) as usize..((pos + size) * ch as u64) as usize].to_vec();
                msgs.push(frame_msg(pos, &frame));
                if end - pos >= w + c.hop as u64 {
                    marks.push(Mark {
                        at: end - 1,
                        taint: Taint::Filter,
                        report: pos + w - 1..=end - 1,
                        what: k,
                    });
                }
            }
        }
        prev = Some((pos, frame));
        pos += size;
    }
    Plan { msgs, marks }
}

/// `(seq, values)` of one frame.
fn frame_msg(seq: u64, values: &[f32]) -> (u64, Vec<f32>) {
    (seq, values.to_vec())
}

/// The gate library's decisions on `msgs`, scored as the server scores them: whole windows by
/// ONNX Runtime, incremental steps by the native TCN.
fn gate_decisions(
    lane: &Lane,
    incremental: bool,
    hop: usize,
    msgs: &[(u64, Vec<f32>)],
) -> Vec<GateDecision> {
    let model = &lane.model;
    let mut gate = if incremental {
        StreamGate::with_incremental(model.clone(), hop, GateConfig::default())
    } else {
        StreamGate::new(model.clone(), hop, GateConfig::default())
    };
    assert_eq!(gate.is_incremental(), incremental);
    let tcn = model.incremental.model();
    let mut state = tcn.map(|t| t.new_state());
    let mut scratch = TcnScratch::default();
    let mut decisions = Vec::new();
    let mut steps = Vec::new();
    for (seq, values) in msgs {
        gate.push_frames(*seq, values, &mut steps);
        for step in steps.drain(..) {
            let score = match &step {
                Step::Score { input, .. } => {
                    let out = lane.backend.lock().unwrap().run(input, 1).unwrap();
                    Some(Ok(model.scorer.scores(&out, 1).unwrap()[0]))
                }
                Step::Advance { reset, samples, .. } => {
                    let (t, st) = (tcn.unwrap(), state.as_mut().unwrap());
                    if *reset {
                        st.reset();
                    }
                    let out = t.advance(st, samples, &mut scratch);
                    Some(Ok(ensemble_variance(&out, t.spec.branches, t.spec.heads)))
                }
                Step::Problem { .. } => None,
            };
            decisions.push(gate.resolve(step.outcome(score)));
        }
    }
    decisions
}

/// Index of a corruption's kind (for counting which kinds a run exercised).
fn kind(c: &Corruption) -> usize {
    match c {
        Corruption::Value { .. } => 0,
        Corruption::Rail { .. } => 1,
        Corruption::BadLength { .. } => 2,
        Corruption::Empty => 3,
        Corruption::Gap { .. } => 4,
        Corruption::Duplicate => 5,
        Corruption::Reorder => 6,
        Corruption::Frozen { .. } => 7,
    }
}

#[derive(Debug, Default)]
struct Totals {
    assists: usize,
    decisions: usize,
    applied: [usize; 8],
}

/// Runs the properties of the module docs on one case and adds to `totals`.
fn check(
    lane: &Lane,
    incremental: bool,
    c: &Case,
    totals: &Mutex<Totals>,
) -> Result<(), TestCaseError> {
    let Plan { msgs, marks } = plan(&lane.model, c);
    let decisions = gate_decisions(lane, incremental, c.hop, &msgs);
    let model = &lane.model;
    let w = model.window() as u64;
    let filter = model.manifest.median_len(c.hop) as u64;
    let hold = (GateConfig::default().hold_s * model.manifest.sample_rate_hz).floor() as u64;
    let threshold = model.manifest.threshold;
    for d in &decisions {
        prop_assert!(
            d.torque_scale.is_finite() && (0.0..=1.0).contains(&d.torque_scale),
            "{d:?}"
        );
        prop_assert_eq!(d.assist, d.torque_scale > 0.0, "{:?}", d);
        prop_assert_eq!(d.assist, d.reason == Reason::InDistribution, "{:?}", d);
        if d.assist {
            prop_assert_eq!(d.ood, Some(false), "{:?}", d);
            let f = d.filtered_score.unwrap();
            prop_assert!(
                f <= threshold,
                "assist with filtered score {f} > {threshold}"
            );
            for m in marks.iter().filter(|m| m.at < d.seq) {
                let clean = match m.taint {
                    Taint::Sample => w + (filter - 1) * c.hop as u64,
                    Taint::Filter => 1 + (filter - 1) * c.hop as u64,
                };
                prop_assert!(
                    d.seq >= m.at + clean + hold,
                    "assist at sample {} only {} samples after {:?} at {} (needs {} + hold {})",
                    d.seq,
                    d.seq - m.at,
                    m.what,
                    m.at,
                    clean,
                    hold
                );
            }
        }
    }
    for m in &marks {
        prop_assert!(
            decisions.iter().any(|d| m.report.contains(&d.seq)
                && !d.assist
                && matches!(d.reason, Reason::InvalidInput | Reason::SensorFault)),
            "{:?} at {} not reported as invalid input or sensor fault in {:?}",
            m.what,
            m.at,
            m.report
        );
    }
    let mut t = totals.lock().unwrap();
    t.assists += decisions.iter().filter(|d| d.assist).count();
    t.decisions += decisions.len();
    for m in &marks {
        t.applied[kind(&m.what)] += 1;
    }
    Ok(())
}

/// A fixed random generator per label: the same cases on every run.
fn seeded(label: &str) -> TestRng {
    let mut seed = [0u8; 32];
    for (i, b) in label.bytes().enumerate() {
        seed[i % 32] ^= b;
    }
    TestRng::from_seed(RngAlgorithm::ChaCha, &seed)
}

fn run(lane: &Lane, incremental: bool, hops: std::ops::RangeInclusive<usize>) {
    let cases = std::env::var("EXOGATE_SAFETY_CASES")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(24);
    let config = Config {
        cases,
        failure_persistence: None,
        ..Config::default()
    };
    let rng = seeded(&format!("{}/{incremental}", lane.name));
    let mut runner = TestRunner::new_with_rng(config, rng);
    let totals = Mutex::new(Totals::default());
    let result = runner.run(&case(lane.model.window(), hops), |c| {
        check(lane, incremental, &c, &totals)
    });
    if let Err(e) = result {
        panic!("{} (incremental: {incremental}): {e}", lane.name);
    }
    let t = totals.into_inner().unwrap();
    eprintln!("{} (incremental: {incremental}): {t:?}", lane.name);
    assert!(
        t.assists * 5 > t.decisions,
        "{}: only {} of {} decisions assisted: the walking stream should often assist, else the \
         properties say little",
        lane.name,
        t.assists,
        t.decisions
    );
    if cases >= 16 {
        assert!(
            t.applied.iter().all(|&k| k > 0),
            "every kind of corruption is exercised: {:?}",
            t.applied
        );
    }
}

fn lane(name: &str) -> &'static Lane {
    lanes().iter().find(|l| l.name == name).unwrap()
}

#[test]
fn incremental_gait_ensemble_never_assists_on_untrusted_input() {
    run(lane("ensemble-gait-phase"), true, 1..=6);
}

#[test]
fn full_window_gait_ensemble_never_assists_on_untrusted_input() {
    run(lane("ensemble-gait-phase"), false, 5..=12);
}

#[test]
fn ae_lof_never_assists_on_untrusted_input() {
    run(lane("ae-lof"), false, 3..=12);
}

#[test]
fn gan_never_assists_on_untrusted_input() {
    run(lane("gan"), false, 3..=12);
}

/// Random cases streamed through the real server, per model (beside the fixed ones).
const SERVER_RANDOM_CASES: usize = 6;

/// Every corruption kind, in two streams (they must stand apart, see [`plan`]).
fn fixed_cases(window: usize) -> Vec<Case> {
    let at = [0.08, 0.3, 0.55, 0.8];
    let a = [
        Corruption::Value {
            kind: 0,
            row: 2,
            ch: 3,
        },
        Corruption::Rail { row: 1, ch: 6 },
        Corruption::BadLength { extra: false },
        Corruption::Gap { n: 60 },
    ];
    let b = [
        Corruption::Duplicate,
        Corruption::Reorder,
        Corruption::Frozen {
            ch: 9,
            len: window + 30,
        },
        Corruption::Empty,
    ];
    [a, b]
        .into_iter()
        .enumerate()
        .map(|(i, ks)| Case {
            hop: 5,
            max_frame: 7,
            frame_seed: 99 + i as u64,
            corruptions: at.iter().copied().zip(ks).collect(),
        })
        .collect()
}

/// The real server answers corrupted streams exactly as the gate library does: the same
/// decisions, in order, none lost, none added (gait-phase ensemble incremental, AE-LOF and GAN
/// whole windows, as the server picks them for frame streams); every corruption kind in fixed
/// streams, then random streams of the property test's strategy.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_server_answers_corrupted_streams_like_the_gate_library() {
    let server = start(config(&repository())).await;
    for (name, incremental) in [
        ("ensemble-gait-phase", true),
        ("ae-lof", false),
        ("gan", false),
    ] {
        let lane = lane(name);
        // The fixed cases (every kind, all applied), then random ones from the property test's
        // strategy (seeded: the same on every run).
        let fixed = fixed_cases(lane.model.window());
        let mut runner =
            TestRunner::new_with_rng(Config::default(), seeded(&format!("server/{name}")));
        let strategy = case(lane.model.window(), 3..=12);
        let random: Vec<Case> = (0..SERVER_RANDOM_CASES)
            .map(|_| strategy.new_tree(&mut runner).unwrap().current())
            .collect();
        let (mut assists, mut random_marks) = (0, 0);
        for (i, c) in fixed.iter().chain(&random).enumerate() {
            let Plan { msgs, marks } = plan(&lane.model, c);
            if i >= fixed.len() {
                random_marks += marks.len();
            }
            if i < fixed.len() {
                assert_eq!(
                    marks.len(),
                    c.corruptions.len()
                        + usize::from(c.corruptions.iter().any(|(_, k)| *k == Corruption::Reorder)),
                    "every corruption applied: {marks:?}"
                );
            }
            let want = gate_decisions(lane, incremental, c.hop, &msgs);
            let mut client = client(&server).await;
            let s = open(&mut client, open_msg(name, channels(), 175.0, c.hop as u32))
                .await
                .unwrap();
            let GateStream { tx, mut rx } = s;
            tokio::spawn(async move {
                for (seq, values) in msgs {
                    if tx.send(frames(seq, values)).await.is_err() {
                        break;
                    }
                }
            });
            let mut got = Vec::new();
            while let Ok(Ok(Some(d))) =
                tokio::time::timeout(std::time::Duration::from_secs(60), rx.message()).await
            {
                got.push(d);
            }
            assert_same_decisions(&got, &want, 1e-6, name);
            let faults = got
                .iter()
                .filter(|d| {
                    d.reason == exogate_proto::v1::Reason::InvalidInput as i32
                        || d.reason == exogate_proto::v1::Reason::SensorFault as i32
                })
                .count();
            assert!(
                faults >= marks.len(),
                "{name}: {faults} fault decisions for {} corruptions",
                marks.len()
            );
            assists += got.iter().filter(|d| d.assist).count();
        }
        assert!(
            assists > 0,
            "{name}: the walking stream assists between corruptions"
        );
        eprintln!("{name}: {random_marks} corruptions in the random streams");
        assert!(
            random_marks >= SERVER_RANDOM_CASES,
            "{name}: {random_marks}"
        );
    }
    server.stop().await.unwrap();
}
