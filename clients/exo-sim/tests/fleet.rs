//! `exo-sim fleet` against the real server in-process on 127.0.0.1:0 (real bundles, ONNX Runtime):
//! the report is complete, its metrics are what the gate library's metric functions give on the
//! recorded decisions, fault windows are all disengaged, the JSON has every figure, realtime
//! pacing follows the device rate, an unknown model fails clearly, the fleet streams over
//! mTLS with a certificate per device, and with a token per device (`--device-token-dir`); on two
//! boxes at max speed, the devices of a stopped box fail over and keep streaming.
//!
//! `EXOGATE_TEST_REPOSITORY` points the tests at another model repository (default
//! `models/repository`), `EXOGATE_TEST_MODEL` at another model (default `ensemble-gait-phase`).

#![allow(clippy::unwrap_used)]

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};
use std::time::Duration;

use exo_sim::fleet::{self, FleetConfig, FleetReport, Group, Pacing, Record};
use exogate::server::RunningServer;
use exogate_client::Reason;
use exogate_gate::evaluation::{BinaryMetrics, MeanStd, auroc, binary_metrics, mean_std};
use exogate_testkit::{config, repository, sha256_hex, start};
use tokio_util::sync::CancellationToken;

fn model() -> String {
    std::env::var("EXOGATE_TEST_MODEL").unwrap_or_else(|_| fleet::DEFAULT_MODEL.to_string())
}

async fn start_server() -> RunningServer {
    start_routed(Default::default()).await
}

async fn start_routed(routing: exogate_core::routing::RoutingConfig) -> RunningServer {
    start_with(routing, None).await
}

async fn start_with(
    routing: exogate_core::routing::RoutingConfig,
    tls: Option<exogate::tls::TlsFiles>,
) -> RunningServer {
    start_full(routing, tls, None).await
}

async fn start_full(
    routing: exogate_core::routing::RoutingConfig,
    tls: Option<exogate::tls::TlsFiles>,
    device_tokens: Option<PathBuf>,
) -> RunningServer {
    let mut cfg = config(&repository());
    cfg.max_message_bytes = 4 << 20;
    cfg.drain = Duration::from_secs(2);
    cfg.routing = routing;
    cfg.tls = tls;
    cfg.device_tokens = device_tokens;
    let s = start(cfg).await;
    assert!(
        s.registry
            .snapshot()
            .infos()
            .iter()
            .any(|i| i.name == model()),
        "model {} is not in {} (set EXOGATE_TEST_REPOSITORY / EXOGATE_TEST_MODEL)",
        model(),
        repository().display()
    );
    s
}

/// The fleet's verdict rule, restated: warm-up, draining and local decisions decide nothing; a
/// score is judged by filtered score > threshold; everything else disengaged counts as OOD.
fn verdict(r: &Record) -> Option<(bool, f64, f64)> {
    match r.reason {
        Reason::WarmUp | Reason::Draining => None,
        x if x.is_local() => None,
        Reason::InDistribution | Reason::OutOfDistribution | Reason::Hold => {
            let f = r
                .filtered_score
                .expect("a scored decision has a filtered score");
            Some((f > r.threshold, r.p_ood.unwrap(), f))
        }
        _ => Some((true, 1.0, f64::INFINITY)),
    }
}

fn same(a: f64, b: f64) -> bool {
    (a.is_nan() && b.is_nan()) || (a - b).abs() <= 1e-12
}

fn same_ms(a: &MeanStd, b: &MeanStd) -> bool {
    same(a.mean, b.mean) && same(a.std, b.std)
}

fn metrics(rows: &[&Record]) -> BinaryMetrics {
    let v: Vec<(bool, f64, f64)> = rows.iter().map(|r| verdict(r).unwrap()).collect();
    let pred: Vec<bool> = v.iter().map(|x| x.0).collect();
    let p: Vec<f64> = v.iter().map(|x| x.1).collect();
    let rank: Vec<f64> = v.iter().map(|x| x.2).collect();
    let label: Vec<bool> = rows.iter().map(|r| r.label).collect();
    let mut m = binary_metrics(&pred, &p, &label);
    m.auroc = auroc(&rank, &label);
    m
}

fn set_filter(name: &str) -> fn(&Record) -> bool {
    match name {
        "transition" => |r| r.transition,
        "steady" => |r| !r.transition,
        "transition_no_stairs" => |r| r.transition && r.group != Group::Stairs,
        "steady_no_stairs" => |r| !r.transition && r.group != Group::Stairs,
        "all" => |_| true,
        "all_no_stairs" => |r| r.group != Group::Stairs,
        other => panic!("unknown set {other}"),
    }
}

/// Recomputes every figure of Tables II and III from the recorded decisions.
fn check_metrics(report: &FleetReport) {
    assert_eq!(report.models.len(), 1);
    let m = &report.models[0];
    let scored: Vec<&Record> = report
        .records
        .iter()
        .filter(|r| verdict(r).is_some())
        .collect();
    assert!(scored.len() > 50, "too few windows: {}", scored.len());
    assert_eq!(m.windows, scored.len());
    assert_eq!(
        m.excluded as usize,
        report.records.len() - scored.len(),
        "warm-up and draining are left out"
    );
    let devices: BTreeSet<usize> = scored.iter().map(|r| r.device).collect();
    let names: Vec<&str> = m.sets.iter().map(|s| s.name).collect();
    assert_eq!(
        names,
        [
            "transition",
            "steady",
            "transition_no_stairs",
            "steady_no_stairs",
            "all",
            "all_no_stairs"
        ]
    );
    for set in &m.sets {
        let keep = set_filter(set.name);
        let rows: Vec<&Record> = scored.iter().copied().filter(|r| keep(r)).collect();
        assert_eq!(set.windows, rows.len(), "{}", set.name);
        let mut per = BTreeMap::new();
        for &d in &devices {
            let dev: Vec<&Record> = rows.iter().copied().filter(|r| r.device == d).collect();
            if !dev.is_empty() {
                per.insert(d, metrics(&dev));
            }
        }
        let ms = |f: fn(&BinaryMetrics) -> f64| mean_std(&per.values().map(f).collect::<Vec<_>>());
        let s = &set.summary;
        for (what, got, want) in [
            ("accuracy", &s.accuracy, ms(|m| m.accuracy)),
            ("precision", &s.precision, ms(|m| m.precision)),
            ("recall", &s.recall, ms(|m| m.recall)),
            ("f1", &s.f1, ms(|m| m.f1)),
            ("j", &s.j, ms(|m| m.j)),
            ("auroc", &s.auroc, ms(|m| m.auroc)),
            ("ece", &s.ece, ms(|m| m.ece)),
            ("brier", &s.brier, ms(|m| m.brier)),
        ] {
            assert!(
                same_ms(got, &want),
                "{} {what}: report {got:?}, recomputed {want:?}",
                set.name
            );
        }
        if !rows.is_empty() {
            let pooled = metrics(&rows);
            assert!(same(set.pooled.f1, pooled.f1), "{} pooled F1", set.name);
            assert!(
                same(set.pooled.auroc, pooled.auroc),
                "{} pooled AUROC",
                set.name
            );
            assert!(same(set.pooled.j, pooled.j), "{} pooled J", set.name);
        }
    }
    let all = &m.sets[4];
    assert_eq!(all.windows, scored.len());
    assert_eq!(
        m.sets[0].windows + m.sets[1].windows,
        scored.len(),
        "transition + steady = all"
    );
    // Table III: accuracy per group, per device, then mean +- std.
    let mut groups_seen = 0;
    for g in Group::ALL {
        let rows: Vec<&Record> = scored.iter().copied().filter(|r| r.group == g).collect();
        let rep = m.groups.iter().find(|x| x.group == g);
        if rows.is_empty() {
            assert!(rep.is_none(), "{g:?} has no windows");
            continue;
        }
        groups_seen += 1;
        let rep = rep.unwrap_or_else(|| panic!("group {g:?} missing"));
        assert_eq!(rep.windows, rows.len());
        let acc: Vec<f64> = devices
            .iter()
            .filter_map(|&d| {
                let xs: Vec<&&Record> = rows.iter().filter(|r| r.device == d).collect();
                (!xs.is_empty()).then(|| {
                    xs.iter()
                        .filter(|r| verdict(r).unwrap().0 == r.label)
                        .count() as f64
                        / xs.len() as f64
                })
            })
            .collect();
        assert!(same_ms(&rep.accuracy, &mean_std(&acc)), "{g:?} accuracy");
        // Each group is wholly ID or wholly OOD.
        let ood = rows.iter().filter(|r| r.label).count();
        assert!(
            ood == 0 || ood == rows.len(),
            "{g:?}: {ood} of {}",
            rows.len()
        );
    }
    assert!(groups_seen >= 2, "the course covers several groups");
    // Latency.
    let l = &m.latency;
    assert!(l.decisions > 0);
    assert!(l.p50_ms <= l.p90_ms && l.p90_ms <= l.p99_ms && l.p99_ms <= l.max_ms);
    assert!(l.p50_ms > 0.0 && l.max_ms < 60_000.0, "{l:?}");
    let mut lat: Vec<f64> = report
        .records
        .iter()
        .filter_map(|r| r.latency.map(|d| d.as_secs_f64() * 1e3))
        .collect();
    lat.sort_by(f64::total_cmp);
    assert!(same(l.max_ms, *lat.last().unwrap()));
    assert_eq!(
        l.server_deadline as usize,
        report
            .records
            .iter()
            .filter(|r| r.reason == Reason::Deadline)
            .count()
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_short_fleet_reports_what_the_gate_library_computes_and_disengages_every_fault() {
    let server = start_server().await;
    let dir = tempfile::tempdir().unwrap();
    let json = dir.path().join("fleet.json");
    let mut cfg = FleetConfig::new(
        format!("127.0.0.1:{}", server.grpc_addr.port()),
        4,
        Duration::from_secs(5),
    );
    cfg.models = vec![model()];
    cfg.course = true;
    cfg.faults = true;
    cfg.pacing = Pacing::MaxSpeed { max_in_flight: 4 };
    cfg.frame_samples = 10;
    let report = tokio::time::timeout(
        Duration::from_secs(120),
        fleet::run(&cfg, CancellationToken::new()),
    )
    .await
    .expect("the fleet finishes in time")
    .expect("the fleet runs");
    assert!(report.errors.is_empty(), "{:?}", report.errors);
    assert_eq!(report.per_device.len(), 4);
    for d in &report.per_device {
        assert!(d.decisions > 0, "{d:?}");
        assert_eq!(d.streams_opened, 1, "{d:?}");
    }
    check_metrics(&report);
    // Every record is a server decision at a sent sample, on the ground truth of its device.
    for r in &report.records {
        assert!(!r.reason.is_local());
        assert_eq!(r.model, model());
        assert!(r.torque_scale == 0.0 || r.assist);
    }

    // Faults: devices 2 and 4 carry them; every window the gate must refuse was disengaged.
    assert!(report.faults_injected);
    let required: Vec<&Record> = report.records.iter().filter(|r| r.fault_required).collect();
    assert!(!required.is_empty(), "no fault window was streamed");
    assert!(required.iter().all(|r| r.device % 2 == 1));
    for r in &required {
        assert!(!r.assist, "fault window answered with assist: {r:?}");
        assert!(
            matches!(r.reason, Reason::SensorFault | Reason::InvalidInput),
            "{r:?}"
        );
    }
    assert!(report.faults_all_disengaged);
    let total: u64 = report.faults.iter().map(|f| f.required_windows).sum();
    assert_eq!(total as usize, required.len());
    for f in &report.faults {
        assert_eq!(f.required_windows, f.required_disengaged, "{f:?}");
    }
    assert!(
        report
            .faults
            .iter()
            .filter(|f| f.required_windows > 0)
            .count()
            >= 3,
        "{:?}",
        report.faults
    );

    // The JSON has every figure.
    fleet::write_json(&report, &json).unwrap();
    let v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).expect("the JSON parses");
    for k in [
        "devices",
        "elapsed_s",
        "samples_pushed",
        "decisions",
        "decisions_per_s",
        "latency",
        "faults",
        "faults_all_disengaged",
        "per_device",
        "models",
    ] {
        assert!(v.get(k).is_some(), "JSON lacks {k}");
    }
    let m = &v["models"][0];
    assert_eq!(m["model"], model());
    let sets = m["sets"].as_array().unwrap();
    assert_eq!(sets.len(), 6);
    for s in sets {
        for k in [
            "accuracy",
            "precision",
            "recall",
            "f1",
            "j",
            "auroc",
            "ece",
            "brier",
        ] {
            assert!(s["summary"][k].get("mean").is_some(), "{} {k}", s["name"]);
            assert!(s["summary"][k].get("std").is_some(), "{} {k}", s["name"]);
        }
        assert!(s["pooled"].get("f1").is_some());
    }
    assert!(!m["groups"].as_array().unwrap().is_empty());
    for k in [
        "p50_ms",
        "p90_ms",
        "p99_ms",
        "max_ms",
        "server_deadline",
        "watchdog",
        "late",
    ] {
        assert!(m["latency"][k].is_number(), "latency {k}");
    }
    let faults = v["faults"].as_array().unwrap();
    assert!(!faults.is_empty());
    for f in faults {
        assert_eq!(f["required_windows"], f["required_disengaged"]);
    }
    // The text report renders every table.
    let text = fleet::render(&report);
    for s in [
        "Table II",
        "Table III",
        "Transition",
        "Steady state",
        "p99",
        "dropout_nan",
    ] {
        assert!(text.contains(s), "report lacks {s}:\n{text}");
    }
    server.stop().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn realtime_devices_stream_at_the_device_rate() {
    let server = start_server().await;
    let mut cfg = FleetConfig::new(
        format!("http://{}", server.grpc_addr),
        2,
        Duration::from_secs(3),
    );
    cfg.models = vec![model()];
    let report = tokio::time::timeout(
        Duration::from_secs(60),
        fleet::run(&cfg, CancellationToken::new()),
    )
    .await
    .expect("finishes in time")
    .expect("runs");
    assert!(report.errors.is_empty(), "{:?}", report.errors);
    for d in &report.per_device {
        // 3 s at 175 Hz = 525 samples (the stream opens within the 3 s).
        let n = d.pushed_samples as f64;
        assert!((350.0..=560.0).contains(&n), "{d:?}");
        assert!(d.decisions > 0, "{d:?}");
    }
    // Decisions come every hop (10) samples once a window is full.
    let per_device = report.decisions as f64 / 2.0;
    assert!(per_device >= 15.0, "{}", report.decisions);
    assert!(report.latency.decisions > 0);
    server.stop().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_unknown_model_fails_with_the_servers_refusal() {
    let server = start_server().await;
    let mut cfg = FleetConfig::new(
        format!("127.0.0.1:{}", server.grpc_addr.port()),
        2,
        Duration::from_secs(5),
    );
    cfg.models = vec!["no-such-model".into()];
    let err = tokio::time::timeout(
        Duration::from_secs(30),
        fleet::run(&cfg, CancellationToken::new()),
    )
    .await
    .expect("finishes in time")
    .expect_err("an unknown model cannot stream");
    let msg = format!("{err:#}");
    assert!(msg.contains("no-such-model"), "{msg}");
    assert!(msg.contains("refused"), "{msg}");
    server.stop().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn replayed_trials_are_recorded_against_their_own_labels() {
    // A short course split with the generator's recorded faults (one per trial).
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("course");
    let mut g = exo_sim::GenerateConfig::new(&data, 11, exo_sim::Split::Course);
    g.subjects = Some(2);
    g.duration_s = Some(2.0);
    g.faults = true;
    exo_sim::generate_split(&g).unwrap();
    let ds = exo_data::Dataset::open(&data).unwrap();

    let server = start_server().await;
    let mut cfg = FleetConfig::new(
        format!("127.0.0.1:{}", server.grpc_addr.port()),
        2,
        Duration::from_secs(20),
    );
    cfg.models = vec![model()];
    cfg.replay = Some(data.clone());
    cfg.pacing = Pacing::MaxSpeed { max_in_flight: 4 };
    let report = tokio::time::timeout(
        Duration::from_secs(120),
        fleet::run(&cfg, CancellationToken::new()),
    )
    .await
    .expect("finishes in time")
    .expect("runs");
    assert!(report.errors.is_empty(), "{:?}", report.errors);
    assert!(report.records.len() > 100);
    for (i, d) in report.per_device.iter().enumerate() {
        let trial = ds.load_trial(i).unwrap();
        // Each trial is replayed once, whole (the run ends early when both are done).
        assert_eq!(d.pushed_samples as usize, trial.samples(), "{d:?}");
    }
    // Every decision carries the label, activity and transition flag of its sample in the file.
    let half = 0.5 * 175.0;
    for i in 0..2 {
        let trial = ds.load_trial(i).unwrap();
        let labels = trial.labels.as_ref().unwrap();
        let seq: Vec<u64> = trial
            .seq
            .clone()
            .unwrap_or_else(|| (0..trial.samples() as u64).collect());
        let changes: Vec<u64> = (1..seq.len())
            .filter(|&r| labels.ood[r] != labels.ood[r - 1])
            .map(|r| seq[r])
            .collect();
        let mut n = 0;
        for r in report.records.iter().filter(|r| r.device == i) {
            let row = seq
                .binary_search(&r.seq)
                .expect("a decision at a sent sample");
            assert_eq!(r.label, labels.ood[row], "seq {}", r.seq);
            assert_eq!(r.activity, labels.activity[row], "seq {}", r.seq);
            let near = changes
                .iter()
                .any(|&c| (c as f64 - r.seq as f64).abs() <= half);
            assert_eq!(r.transition, near, "seq {}", r.seq);
            n += 1;
        }
        assert!(n > 50, "device {i}: {n} decisions");
    }
    // The dataset's recorded faults are reported, and their windows disengaged.
    assert!(report.faults_injected);
    assert!(report.faults.iter().any(|f| f.injected > 0));
    assert!(report.faults_all_disengaged, "{:?}", report.faults);
    check_metrics(&report);
    server.stop().await.unwrap();
}

/// A routing group with shadows: the report gives each arm's metrics on the same windows, and
/// they are what the gate library's metric functions give on the paired records.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_report_compares_each_arm_on_the_same_windows() {
    let routing: exogate_core::routing::RoutingConfig = toml::from_str(&format!(
        r#"
[groups.ab]
primaries = [{{ model = "{m}" }}]
shadows = [{{ model = "ae-lof", hop = 25 }}]
"#,
        m = model()
    ))
    .unwrap();
    let server = start_routed(routing).await;
    let mut cfg = FleetConfig::new(
        format!("127.0.0.1:{}", server.grpc_addr.port()),
        2,
        Duration::from_secs(4),
    );
    cfg.models = vec!["ab".into()];
    cfg.course = true;
    cfg.hop = 5;
    cfg.pacing = Pacing::MaxSpeed { max_in_flight: 8 };
    let report = tokio::time::timeout(
        Duration::from_secs(120),
        fleet::run(&cfg, CancellationToken::new()),
    )
    .await
    .expect("the fleet finishes")
    .unwrap();
    assert!(report.errors.is_empty(), "{:?}", report.errors);
    assert_eq!(report.ab.len(), 1, "{:?}", report.ab);
    let a = &report.ab[0];
    assert_eq!(a.primary, format!("{}@1", model()));
    assert_eq!(a.shadow, "ae-lof@1");
    assert!(a.windows >= 20, "{} paired windows", a.windows);
    assert!((0.0..=1.0).contains(&a.agreement));
    for m in [&a.primary_metrics, &a.shadow_metrics] {
        assert!((0.0..=1.0).contains(&m.accuracy), "{m:?}");
    }
    // Both arms are measured against the same labels: the positives are one count.
    assert!(a.positives <= a.windows);
    let text = fleet::render(&report);
    assert!(text.contains("A/B: primary vs shadow"), "{text}");
    assert!(text.contains("ae-lof@1"), "{text}");
    server.stop().await.unwrap();
}

/// A CA made at test time (rcgen) and certificates it signs, written as PEM files into `dir`.
struct Pki {
    issuer: rcgen::Issuer<'static, rcgen::KeyPair>,
}

impl Pki {
    fn new(dir: &Path) -> Self {
        use rcgen::{BasicConstraints, CertificateParams, DnType, IsCa, KeyPair, KeyUsagePurpose};
        let mut params = CertificateParams::new(Vec::<String>::new()).unwrap();
        params.is_ca = IsCa::Ca(BasicConstraints::Unconstrained);
        params.key_usages = vec![KeyUsagePurpose::KeyCertSign, KeyUsagePurpose::CrlSign];
        params
            .distinguished_name
            .push(DnType::CommonName, "fleet test CA");
        let key = KeyPair::generate().unwrap();
        let cert = params.self_signed(&key).unwrap();
        std::fs::write(dir.join("ca.pem"), cert.pem()).unwrap();
        Self {
            issuer: rcgen::Issuer::new(params, key),
        }
    }

    /// `<stem>.pem` and `<stem>.key` in `dir` for `names` (common name: the first).
    fn issue(&self, dir: &Path, stem: &str, names: &[&str]) -> (PathBuf, PathBuf) {
        let mut params =
            rcgen::CertificateParams::new(names.iter().map(|s| s.to_string()).collect::<Vec<_>>())
                .unwrap();
        params
            .distinguished_name
            .push(rcgen::DnType::CommonName, names[0]);
        let key = rcgen::KeyPair::generate().unwrap();
        let cert = params.signed_by(&key, &self.issuer).unwrap();
        let (c, k) = (
            dir.join(format!("{stem}.pem")),
            dir.join(format!("{stem}.key")),
        );
        std::fs::write(&c, cert.pem()).unwrap();
        std::fs::write(&k, key.serialize_pem()).unwrap();
        (c, k)
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_fleet_streams_over_mtls_with_a_certificate_per_device() {
    let tmp = tempfile::tempdir().unwrap();
    let pki = Pki::new(tmp.path());
    let (cert, key) = pki.issue(tmp.path(), "server", &["localhost", "127.0.0.1"]);
    let devices = tmp.path().join("devices");
    std::fs::create_dir(&devices).unwrap();
    for id in ["exo-001", "exo-002"] {
        pki.issue(&devices, id, &[id]);
    }
    let server = start_with(
        Default::default(),
        Some(exogate::tls::TlsFiles {
            cert,
            key,
            client_ca: Some(tmp.path().join("ca.pem")),
        }),
    )
    .await;
    let mut cfg = FleetConfig::new(
        format!("127.0.0.1:{}", server.grpc_addr.port()),
        2,
        Duration::from_secs(3),
    );
    cfg.models = vec![model()];
    cfg.tls = Some(fleet::FleetTls {
        ca: tmp.path().join("ca.pem"),
        domain: Some("localhost".into()),
        identity: fleet::FleetIdentity::PerDevice(devices.clone()),
    });
    let report = tokio::time::timeout(
        Duration::from_secs(60),
        fleet::run(&cfg, CancellationToken::new()),
    )
    .await
    .expect("finishes in time")
    .expect("runs over mTLS");
    assert!(report.errors.is_empty(), "{:?}", report.errors);
    assert_eq!(report.per_device.len(), 2);
    for d in &report.per_device {
        assert!(d.decisions > 0, "{d:?}");
    }

    // A device without its certificate: the run fails before any device connects, naming the file.
    cfg.devices = 3;
    let err = fleet::run(&cfg, CancellationToken::new())
        .await
        .expect_err("exo-003 has no certificate");
    let msg = format!("{err:#}");
    assert!(msg.contains("exo-003.pem"), "{msg}");

    // One certificate for every device that names only exo-001: exo-002 is refused by the
    // server (its id is not in the certificate); the report says so.
    let (shared_cert, shared_key) = pki.issue(tmp.path(), "shared", &["exo-001"]);
    cfg.devices = 2;
    cfg.tls = Some(fleet::FleetTls {
        ca: tmp.path().join("ca.pem"),
        domain: Some("localhost".into()),
        identity: fleet::FleetIdentity::Shared {
            cert: shared_cert,
            key: shared_key,
        },
    });
    let report = fleet::run(&cfg, CancellationToken::new())
        .await
        .expect("one device streams");
    let refused = report.errors.join("\n");
    assert!(refused.contains("exo-002"), "{refused}");
    let ok = report
        .per_device
        .iter()
        .find(|d| d.id == "exo-001")
        .unwrap();
    assert!(ok.decisions > 0, "{ok:?}");
    server.stop().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_fleet_streams_with_a_token_per_device() {
    let tmp = tempfile::tempdir().unwrap();
    let tokens = [
        ("exo-001", "3c0f9a1e5b7d4f22a8e6c1d0b9f3a7e4"),
        ("exo-002", "e81b2d6f0a4c9e3752d1f8a6b0c4e297"),
    ];
    // The server's file: hashes only.
    let file = tmp.path().join("device-tokens.sha256");
    let lines: String = tokens
        .iter()
        .map(|(id, t)| format!("{id} {}\n", sha256_hex(t)))
        .collect();
    std::fs::write(&file, lines).unwrap();
    // The devices' files: one a device; a trailing newline (an editor's, `echo`'s) is trimmed.
    let dir = tmp.path().join("device-tokens");
    std::fs::create_dir(&dir).unwrap();
    for (id, t) in tokens {
        std::fs::write(dir.join(format!("{id}.token")), format!("{t}\n")).unwrap();
    }
    let server = start_full(Default::default(), None, Some(file)).await;
    let mut cfg = FleetConfig::new(
        format!("127.0.0.1:{}", server.grpc_addr.port()),
        2,
        Duration::from_secs(3),
    );
    cfg.models = vec![model()];
    cfg.device_token_dir = Some(dir.clone());
    let report = tokio::time::timeout(
        Duration::from_secs(60),
        fleet::run(&cfg, CancellationToken::new()),
    )
    .await
    .expect("finishes in time")
    .expect("runs with the tokens");
    assert!(report.errors.is_empty(), "{:?}", report.errors);
    assert_eq!(report.per_device.len(), 2);
    for d in &report.per_device {
        assert!(d.decisions > 0, "{d:?}");
    }

    // A device without its token file: the run fails before any device connects, naming the
    // file (not with the server's refusal).
    cfg.devices = 3;
    let err = tokio::time::timeout(
        Duration::from_secs(10),
        fleet::run(&cfg, CancellationToken::new()),
    )
    .await
    .expect("fails at once")
    .expect_err("exo-003 has no token");
    let msg = format!("{err:#}");
    assert!(msg.contains("exo-003.token"), "{msg}");
    assert!(!msg.contains("refused"), "{msg}");
    // An empty token file is refused the same way.
    std::fs::write(dir.join("exo-003.token"), "  \n").unwrap();
    let msg = format!(
        "{:#}",
        fleet::run(&cfg, CancellationToken::new())
            .await
            .unwrap_err()
    );
    assert!(
        msg.contains("exo-003.token") && msg.contains("empty"),
        "{msg}"
    );
    std::fs::remove_file(dir.join("exo-003.token")).unwrap();

    // No tokens at all: the server refuses every stream (UNAUTHENTICATED).
    cfg.devices = 2;
    cfg.device_token_dir = None;
    let err = fleet::run(&cfg, CancellationToken::new())
        .await
        .expect_err("no device has a token");
    let msg = format!("{err:#}");
    assert!(
        msg.contains("Unauthenticated") && msg.contains("x-exogate-device-token"),
        "{msg}"
    );

    // exo-002's token in exo-001's file: exo-001 is refused (PERMISSION_DENIED), exo-002 streams.
    let swapped = tmp.path().join("swapped");
    std::fs::create_dir(&swapped).unwrap();
    std::fs::write(swapped.join("exo-001.token"), tokens[1].1).unwrap();
    std::fs::write(swapped.join("exo-002.token"), tokens[1].1).unwrap();
    cfg.device_token_dir = Some(swapped);
    let report = fleet::run(&cfg, CancellationToken::new())
        .await
        .expect("one device streams");
    let refused = report.errors.join("\n");
    assert!(
        refused.contains("exo-001") && refused.contains("PermissionDenied"),
        "{refused}"
    );
    assert!(!refused.contains(tokens[1].1), "{refused}");
    let ok = report
        .per_device
        .iter()
        .find(|d| d.id == "exo-002")
        .unwrap();
    assert!(ok.decisions > 0, "{ok:?}");

    // The command line: `exo-sim fleet --device-token-dir DIR` streams; a missing file fails
    // with its name.
    let exe = env!("CARGO_BIN_EXE_exo-sim");
    let addr = format!("127.0.0.1:{}", server.grpc_addr.port());
    let model = model();
    let fleet_cmd = move |devices: &str| {
        std::process::Command::new(exe)
            .args(["fleet", "--server", &addr])
            .args(["--devices", devices, "--duration", "2", "--quiet"])
            .args(["--model", &model])
            .arg("--device-token-dir")
            .arg(&dir)
            .output()
            .expect("exo-sim runs")
    };
    let out = tokio::task::spawn_blocking(move || (fleet_cmd("2"), fleet_cmd("3")))
        .await
        .unwrap();
    let (ok, missing) = out;
    let stdout = String::from_utf8_lossy(&ok.stdout);
    let stderr = String::from_utf8_lossy(&ok.stderr);
    assert!(ok.status.success(), "{stdout}\n{stderr}");
    for (_, t) in tokens {
        assert!(
            !stdout.contains(t) && !stderr.contains(t),
            "the token is printed"
        );
    }
    assert!(!missing.status.success());
    let stderr = String::from_utf8_lossy(&missing.stderr);
    assert!(stderr.contains("exo-003.token"), "{stderr}");
    server.stop().await.unwrap();
}

/// Two boxes in-process; the one with more home devices is stopped mid-run (it drains: its
/// streams end). At max speed its devices fail over, refill the new box's window (the pacing
/// counts in-flight samples from the reopened stream, else it would wait forever on samples
/// the client discarded) and keep streaming there; the report has the multi-box figures.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_max_speed_fleet_fails_over_when_a_box_stops_and_reports_it() {
    let boxes = [start_server().await, start_server().await];
    let addrs: Vec<String> = boxes
        .iter()
        .map(|b| format!("127.0.0.1:{}", b.grpc_addr.port()))
        .collect();
    let mut cfg = FleetConfig::fleet(addrs.clone(), 4, Duration::from_secs(6));
    cfg.models = vec![model()];
    cfg.course = true;
    cfg.pacing = Pacing::MaxSpeed { max_in_flight: 4 };
    let endpoints = cfg.endpoints();
    let home = |cfg: &FleetConfig, i: usize| {
        let h = cfg.server_order(i).remove(0);
        endpoints.iter().position(|e| *e == h).unwrap()
    };
    while (0..2).any(|b| (0..cfg.devices).all(|i| home(&cfg, i) != b)) {
        cfg.devices += 1;
        assert!(cfg.devices <= 16);
    }
    let on = |b: usize| (0..cfg.devices).filter(|&i| home(&cfg, i) == b).count();
    let stopped = usize::from(on(1) > on(0));
    let run_cfg = cfg.clone();
    let run = tokio::spawn(async move {
        tokio::time::timeout(
            Duration::from_secs(60),
            fleet::run(&run_cfg, CancellationToken::new()),
        )
        .await
    });
    tokio::time::sleep(Duration::from_secs(2)).await;
    let [a, b] = boxes;
    let (gone, _kept) = if stopped == 0 { (a, b) } else { (b, a) };
    gone.stop().await.unwrap();
    let report = run.await.unwrap().expect("in time").expect("runs");
    let text = fleet::render(&report);
    let bx = report.boxes.as_ref().expect("several boxes");
    let moved: Vec<usize> = (0..cfg.devices)
        .filter(|&i| home(&cfg, i) == stopped)
        .collect();
    assert_eq!(bx.failovers, moved.len(), "{text}");
    assert_eq!(bx.assists_before_warmup_after_failover, 0, "{text}");
    assert_eq!(bx.failover_first_decision_ms.n, moved.len(), "{text}");
    assert!(text.contains("## Boxes: 2"), "{text}");
    for &i in &moved {
        let d = &report.per_device[i];
        assert_eq!(
            d.servers.as_deref(),
            Some(&cfg.server_order(i)[..]),
            "{text}"
        );
        let e = bx
            .failover_events
            .iter()
            .find(|e| e.device == d.id)
            .unwrap();
        assert!(
            e.warm_up_decisions > 0 && e.first_decision_ms.is_some(),
            "{e:?}"
        );
    }
    // The other devices stayed on the other box, so what else it decided is the moved
    // devices': at max speed, for seconds, far more than the handful a stalled pacing gets.
    let mut theirs = 0;
    for i in (0..cfg.devices).filter(|&i| home(&cfg, i) != stopped) {
        let d = &report.per_device[i];
        assert_eq!(
            (d.streams_opened, d.failovers, d.disconnects),
            (1, Some(0), Some(0)),
            "{d:?}"
        );
        theirs += d.decisions;
    }
    let moved_there = bx.decisions_by_server[&endpoints[1 - stopped]] - theirs;
    assert!(moved_there >= 20 * moved.len(), "{moved_there}: {text}");
}
