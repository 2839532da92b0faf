//! The report of a synthetic fleet run against digests of its JSON, text and records, recorded
//! with the report as it was before the split into record / aggregate / render (the outputs were
//! compared byte for byte then). A change meant to alter the report must update the digests
//! (the failure prints them). The figures use no transcendental functions, so the digests do not
//! depend on the platform's libm.

use std::time::{Duration, Instant};

use exogate_client::{Decision, Reason, ShadowResult, Stats};

use super::{FleetReport, build, render};
use crate::faults::{FaultKind, StreamFault};
use crate::fleet::groups::Group;
use crate::fleet::source::{Truth, TruthLog};
use crate::fleet::{DeviceRun, FleetConfig, Pacing};

/// A small deterministic generator (64-bit LCG, the high bits).
struct Lcg(u64);

impl Lcg {
    fn next(&mut self) -> u64 {
        self.0 = self
            .0
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        self.0 >> 33
    }
    fn unit(&mut self) -> f64 {
        (self.next() % 1_000_000) as f64 / 1_000_000.0
    }
}

const REASONS: [Reason; 15] = [
    Reason::InDistribution,
    Reason::OutOfDistribution,
    Reason::WarmUp,
    Reason::SensorFault,
    Reason::InvalidInput,
    Reason::Deadline,
    Reason::ModelError,
    Reason::Draining,
    Reason::Hold,
    Reason::Overload,
    Reason::Unspecified,
    Reason::Connecting,
    Reason::Disconnected,
    Reason::Watchdog,
    Reason::QueueFull,
];

/// Samples per synthetic device run.
const SAMPLES: u64 = 3000;

/// Truth: a new group, label and activity every 400 samples.
fn truth(r: &mut Lcg) -> TruthLog {
    let names = ["walk", "jog", "stair_ascent", "sitting", "transition"];
    let mut by_seq = Vec::new();
    let mut changes = Vec::new();
    let mut cur = Truth {
        ood: false,
        group: Group::ALL[0],
        activity: 0,
        phase: [None, None],
    };
    for s in 0..SAMPLES {
        if s.is_multiple_of(400) {
            let group = Group::ALL[(r.next() as usize) % Group::ALL.len()];
            let ood = r.next().is_multiple_of(2);
            if s > 0 && ood != cur.ood {
                changes.push(s);
            }
            let activity = (r.next() % 5) as u16;
            cur = Truth {
                ood,
                group,
                activity,
                phase: [None, None],
            };
        }
        by_seq.push(cur);
    }
    TruthLog {
        by_seq,
        names: names.iter().map(|s| s.to_string()).collect(),
        changes,
        rails: vec![1210, 1250, 2600],
    }
}

/// A shadow result on window `seq` (the first model's devices, every third window).
fn shadow(seq: u64, score: Option<f64>, r: &mut Lcg) -> ShadowResult {
    ShadowResult {
        model: "sh".into(),
        version: 2,
        seq,
        score: score.map(|x| x * 0.9),
        filtered_score: score.map(|x| x * 0.8),
        p_ood: score.map(|x| (x / 2.0).min(1.0)),
        threshold: 0.9,
        would_assist: r.next().is_multiple_of(2),
        reason: if r.next().is_multiple_of(7) {
            Reason::SensorFault
        } else {
            Reason::OutOfDistribution
        },
        latency: Duration::from_micros(r.next() % 5000),
        agrees_with_primary: true,
    }
}

/// A decision every 10 samples with every reason, scored or not, some shadows.
fn decisions(i: usize, model: &str, base: Instant, r: &mut Lcg) -> Vec<Decision> {
    let mut out = Vec::new();
    for seq in (0..SAMPLES).step_by(10) {
        let reason = if seq < 175 {
            Reason::WarmUp
        } else {
            REASONS[(r.next() as usize) % REASONS.len()]
        };
        let scored = matches!(
            reason,
            Reason::InDistribution | Reason::OutOfDistribution | Reason::Hold
        ) || r.next().is_multiple_of(5);
        let score = scored.then(|| r.unit() * 2.0);
        let shadows = if model == "m1" && seq.is_multiple_of(30) {
            vec![shadow(seq, score, r)]
        } else {
            Vec::new()
        };
        out.push(Decision {
            seq,
            assist: !r.next().is_multiple_of(3),
            torque_scale: r.unit(),
            reason,
            detail: String::new(),
            score,
            filtered_score: score.map(|x| x * 1.01),
            p_ood: if r.next().is_multiple_of(4) {
                None
            } else {
                score.map(|x| (x / 2.0).min(1.0))
            },
            threshold: 1.0,
            model: model.into(),
            version: 1 + i as u32 % 2,
            server_latency: Duration::from_micros(r.next() % 9000),
            received_at: base + Duration::from_micros(seq * 5714 + r.next() % 80_000),
            stream: 1,
            server: "http://127.0.0.1:1".into(),
            group: String::new(),
            shadows,
            command: None,
        });
    }
    out
}

/// Device `i` of the synthetic fleet: frames of 5 samples, three faults, counters, and for
/// device 1 an error, for device 2 lost decisions.
fn device(i: usize, model: &str, base: Instant, r: &mut Lcg) -> DeviceRun {
    let kinds = [
        FaultKind::Gap,
        FaultKind::DropoutNan,
        FaultKind::Frozen,
        FaultKind::DropoutZero,
        FaultKind::Saturation,
        FaultKind::Spikes,
    ];
    let truth = truth(r);
    let pushes = (0..SAMPLES / 5)
        .map(|k| (k * 5, 5, base + Duration::from_micros(k * 28571)))
        .collect();
    let decisions = decisions(i, model, base, r);
    let faults = (0..3)
        .map(|k| StreamFault {
            kind: kinds[(i * 3 + k) % 6],
            channel: k,
            start: 500 + 800 * k as u64,
            end: 800 + 800 * k as u64 + 50 * i as u64,
        })
        .collect();
    DeviceRun {
        id: format!("exo-{i:03}"),
        model: model.into(),
        subject: format!("c{i:02}"),
        source: "course".into(),
        decisions,
        pushes,
        truth,
        faults,
        stats: Stats {
            pushed_samples: SAMPLES,
            dropped_samples: i as u64,
            dropped_outbound_samples: 2,
            streams_opened: 1 + i as u64,
            watchdog_trips: i as u64,
            ..Stats::default()
        },
        route: exogate_client::Route::default(),
        started: base,
        lagged: if i == 2 { 3 } else { 0 },
        push_errors: 0,
        error: (i == 1).then(|| "boom".to_string()),
    }
}

/// 64-bit FNV-1a.
fn fnv(bytes: &[u8]) -> u64 {
    bytes.iter().fold(0xcbf2_9ce4_8422_2325, |h, &b| {
        (h ^ u64::from(b)).wrapping_mul(0x0000_0100_0000_01b3)
    })
}

/// (JSON, text, records) digests of a report.
fn digests(rep: &FleetReport) -> [u64; 3] {
    let json = serde_json::to_string_pretty(rep).unwrap_or_else(|e| panic!("json: {e}"));
    [
        fnv(json.as_bytes()),
        fnv(render(rep).as_bytes()),
        fnv(format!("{:?}", rep.records).as_bytes()),
    ]
}

#[test]
fn a_synthetic_run_keeps_its_recorded_report() {
    let base = Instant::now();
    // Five devices on two models (a third configured, with no device, and one repeated), with
    // faults and max-speed pacing; then one device, realtime, an explicit deadline.
    let mut cfg = FleetConfig::new("127.0.0.1:1", 5, Duration::from_secs(17));
    cfg.models = vec!["m1".into(), "m2".into(), "m3".into(), "m1".into()];
    cfg.faults = true;
    cfg.course = true;
    cfg.pacing = Pacing::MaxSpeed { max_in_flight: 4 };
    let runs = (0..5)
        .map(|i| device(i, ["m1", "m2"][i % 2], base, &mut Lcg(10 + i as u64)))
        .collect();
    let first = build(&cfg, runs, Duration::from_millis(17_345));
    cfg.faults = false;
    cfg.course = false;
    cfg.pacing = Pacing::Realtime;
    cfg.deadline = Some(Duration::from_millis(40));
    let runs = vec![device(0, "m2", base, &mut Lcg(99))];
    let second = build(&cfg, runs, Duration::from_millis(17_345));
    let got = [digests(&first), digests(&second)];
    let want: [[u64; 3]; 2] = [
        [0x1f8f25795a4087ea, 0x14942739a9890991, 0x3955adb51c49f0ac],
        [0x1e98f3e627dbad8c, 0xc4f2f67680ce952a, 0xd6c127140e10661a],
    ];
    assert!(
        got == want,
        "the report changed: (json, text, records) digests now {got:#x?}"
    );
}

/// The keys a run on several boxes adds to the report's JSON, at the top and per device.
const BOX_KEYS: [&str; 8] = [
    "servers",
    "home_devices",
    "decisions_by_server",
    "failovers",
    "failover_first_decision_ms",
    "failover_first_assist_ms",
    "assists_before_warmup_after_failover",
    "failover_events",
];
const DEVICE_BOX_KEYS: [&str; 3] = ["servers", "failovers", "disconnects"];

#[test]
fn several_boxes_only_add_keys_to_the_one_box_report() {
    let base = Instant::now();
    let runs = |n: usize| -> Vec<DeviceRun> {
        (0..n)
            .map(|i| device(i, ["m1", "m2"][i % 2], base, &mut Lcg(10 + i as u64)))
            .collect()
    };
    let mut cfg = FleetConfig::new("127.0.0.1:1", 3, Duration::from_secs(17));
    cfg.models = vec!["m1".into(), "m2".into()];
    let one = build(&cfg, runs(3), Duration::from_millis(17_345));
    assert!(one.boxes.is_none());
    cfg.servers = vec!["127.0.0.1:1".into(), "127.0.0.1:2".into()];
    let two = build(&cfg, runs(3), Duration::from_millis(17_345));
    let b = two
        .boxes
        .as_ref()
        .unwrap_or_else(|| panic!("no boxes report"));
    assert_eq!(b.servers, ["http://127.0.0.1:1", "http://127.0.0.1:2"]);
    assert_eq!(b.home_devices.values().sum::<usize>(), 3);
    // Every synthetic decision names box 1; one stream per device: no failover.
    assert_eq!(b.decisions_by_server["http://127.0.0.1:1"], two.decisions);
    assert_eq!(b.decisions_by_server["http://127.0.0.1:2"], 0);
    assert_eq!(
        (b.failovers, b.assists_before_warmup_after_failover),
        (0, 0)
    );

    let json = |r: &FleetReport| serde_json::to_value(r).unwrap_or_else(|e| panic!("{e}"));
    let (want, mut got) = (json(&one), json(&two));
    for k in BOX_KEYS {
        assert!(want.get(k).is_none(), "{k} in the one-box report");
        assert!(got.get(k).is_some(), "{k} missing");
        if let Some(o) = got.as_object_mut() {
            o.remove(k);
        }
    }
    assert_eq!(got["server"], "127.0.0.1:1,127.0.0.1:2");
    got["server"] = want["server"].clone();
    if let Some(devices) = got["per_device"].as_array_mut() {
        for d in devices {
            for k in DEVICE_BOX_KEYS {
                assert!(d.get(k).is_some(), "per_device {k} missing");
                if let Some(o) = d.as_object_mut() {
                    o.remove(k);
                }
            }
        }
    }
    assert_eq!(got, want);
    assert!(!render(&one).contains("## Boxes"));
    let text = render(&two);
    assert!(text.contains("## Boxes: 2"), "{text}");
    assert!(text.contains("assists before the new box's warm-up and hold after a failover: 0"));
}
