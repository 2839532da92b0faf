//! The base controller against the real server: the committed phase model, profiles written
//! here, real bundles and ONNX Runtime. Every limit of the safety policy is held on a real stream
//! (RELIABILITY.md, "The torque command"); refusals say why.

use std::path::{Path, PathBuf};
use std::sync::OnceLock;
use std::time::Duration;

use exo_sim::{Activity, Condition, Setting, Subject, synthesize_trial};
use exogate::server::ControllerSetup;
use exogate_proto::v1 as pb;
use exogate_testkit::{RATE, channels, client, copy_bundle, frames, repository, root, start};
use tonic::Code;

const HOP: u32 = 5;

fn phase_model() -> PathBuf {
    root().join("models/controller/phase/1")
}

fn reference() -> serde_json::Value {
    let text = std::fs::read_to_string(root().join("models/profiles/reference/1.json"))
        .expect("the committed reference profile");
    serde_json::from_str(&text).expect("JSON")
}

/// Writes `name@version` (the reference profile with `changes`) into `dir`.
fn write_profile(dir: &Path, name: &str, version: u32, changes: serde_json::Value) {
    let mut p = reference();
    p["name"] = name.into();
    p["version"] = version.into();
    if let serde_json::Value::Object(m) = changes {
        for (k, v) in m {
            p[k] = v;
        }
    }
    std::fs::create_dir_all(dir.join(name)).expect("mkdir");
    std::fs::write(
        dir.join(name).join(format!("{version}.json")),
        p.to_string(),
    )
    .expect("write");
}

/// A repository with the gait-phase ensemble and the baseline (fewer bundles to load).
fn small_repository(dir: &Path) -> PathBuf {
    let repo = dir.join("repository");
    for m in ["ensemble-gait-phase", "baseline-lof"] {
        copy_bundle(&repository(), &repo, m, 1, 1);
    }
    repo
}

/// 14 s of treadmill walking (labelled with its phase), shared by the tests.
fn walking() -> &'static exo_sim::TrialData {
    static DATA: OnceLock<exo_sim::TrialData> = OnceLock::new();
    DATA.get_or_init(|| {
        let s = Subject::from_seed("controller", 77);
        synthesize_trial(
            &s,
            Activity::Walk,
            Condition::new(Setting::Treadmill, true, 1.2, 0.0),
            14.0,
            5,
        )
    })
}

struct Served {
    _dir: tempfile::TempDir,
    /// The server's profile directory.
    profiles: PathBuf,
    server: exogate::server::RunningServer,
}

async fn serve(max_torque_nm: f64, profiles: &[(&str, u32, serde_json::Value)]) -> Served {
    serve_with(max_torque_nm, profiles, phase_model(), None).await
}

/// A server of the gait-phase ensemble and the baseline with the controller: the phase model
/// in `phase`, `profiles` written into its profile directory beside a file that fails its checks,
/// and the admin token `admin`.
async fn serve_with(
    max_torque_nm: f64,
    profiles: &[(&str, u32, serde_json::Value)],
    phase: PathBuf,
    admin: Option<&str>,
) -> Served {
    let dir = tempfile::tempdir().expect("tempdir");
    let repo = small_repository(dir.path());
    let pdir = dir.path().join("profiles");
    std::fs::create_dir_all(&pdir).expect("mkdir");
    for (name, v, changes) in profiles {
        write_profile(&pdir, name, *v, changes.clone());
    }
    // A file that is not a valid profile is refused on load; the others serve.
    std::fs::create_dir_all(pdir.join("broken")).expect("mkdir");
    std::fs::write(
        pdir.join("broken/1.json"),
        r#"{"format": "exogate-torque-profile"}"#,
    )
    .expect("write");
    let mut cfg = exogate_testkit::config(&repo);
    if let Some(token) = admin {
        cfg.admin = exogate::auth::AdminAuth::new(Some(token.into()), false).expect("token");
    }
    cfg.controller = ControllerSetup {
        phase_model: Some(phase),
        profiles: Some(pdir.clone()),
        config: exogate_control::ControllerConfig {
            max_torque_nm,
            ..Default::default()
        },
    };
    Served {
        server: start(cfg).await,
        profiles: pdir,
        _dir: dir,
    }
}

fn open(device: &str, model: &str, profile: &str) -> pb::StreamRequest {
    pb::StreamRequest {
        msg: Some(pb::stream_request::Msg::Open(pb::Open {
            device_id: device.into(),
            model: model.into(),
            version: 0,
            channels: channels(),
            sample_rate_hz: RATE,
            hop: HOP,
            profile: profile.into(),
        })),
    }
}

/// Streams `data` (row-major, 16 channels) as fast as it goes and returns every decision until
/// the stream ends.
async fn stream(
    server: &exogate::server::RunningServer,
    first: pb::StreamRequest,
    data: &[f32],
) -> Result<Vec<pb::Decision>, tonic::Status> {
    stream_at(server, first, data, None).await
}

/// [`stream`], paced at `speed` x real time when given (so that something can happen
/// mid-stream).
async fn stream_at(
    server: &exogate::server::RunningServer,
    first: pb::StreamRequest,
    data: &[f32],
    speed: Option<f64>,
) -> Result<Vec<pb::Decision>, tonic::Status> {
    let mut c = client(server).await;
    let mut s = exogate_testkit::open(&mut c, first).await?;
    let tx = s.tx.clone();
    let data = data.to_vec();
    let period = speed.map(|x| Duration::from_secs_f64(25.0 / RATE / x));
    let sender = tokio::spawn(async move {
        let mut tick = period.map(tokio::time::interval);
        for (i, chunk) in data.chunks(16 * 25).enumerate() {
            if let Some(t) = &mut tick {
                t.tick().await;
            }
            if tx
                .send(frames(i as u64 * 25, chunk.to_vec()))
                .await
                .is_err()
            {
                return;
            }
        }
    });
    drop(s.tx);
    let mut out = Vec::new();
    loop {
        match tokio::time::timeout(Duration::from_secs(60), s.rx.message()).await {
            Ok(Ok(Some(d))) => out.push(d),
            Ok(Ok(None)) => break,
            Ok(Err(status)) => return Err(status),
            Err(_) => panic!("no decision within 60 s"),
        }
    }
    sender.await.expect("sender");
    Ok(out)
}

fn legs(d: &pb::Decision) -> [&pb::LegCommand; 2] {
    let c = d
        .command
        .as_ref()
        .expect("every decision carries a command");
    [
        c.left.as_ref().expect("left"),
        c.right.as_ref().expect("right"),
    ]
}

/// The safety policy over one stream's decisions; returns the limits seen.
fn check_policy(ds: &[pb::Decision], cap: f64, rate: f64) -> Vec<pb::TorqueLimit> {
    assert!(!ds.is_empty());
    let mut seen = Vec::new();
    let mut prev: Option<(u64, [f64; 2])> = None;
    for d in ds {
        let c = d.command.as_ref().expect("a command");
        assert_eq!(
            c.valid_until_seq,
            d.seq + u64::from(HOP),
            "valid until the next decision"
        );
        for (k, l) in legs(d).into_iter().enumerate() {
            let t = l.torque_nm;
            assert!(t >= 0.0 && t.is_finite(), "{d:?}");
            assert!(t <= cap + 1e-9, "above the cap {cap}: {d:?}");
            if !d.assist {
                assert_eq!(t, 0.0, "disengaged is exactly 0: {d:?}");
                assert_eq!(l.limit(), pb::TorqueLimit::Disengaged);
            }
            let (last_seq, last) = prev.unwrap_or((d.seq.saturating_sub(u64::from(HOP)), [0.0; 2]));
            let dt = (d.seq - last_seq) as f64 / RATE;
            assert!(
                t <= last[k] + rate * dt + 1e-9,
                "rise {} -> {t} over {dt} s at {rate} N·m/s: {d:?}",
                last[k]
            );
            seen.push(l.limit());
        }
        let [l, r] = legs(d);
        prev = Some((d.seq, [l.torque_nm, r.torque_nm]));
    }
    seen
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn every_decision_carries_a_command_within_the_safety_policy() {
    let b = serve(30.0, &[("walker", 1, serde_json::json!({}))]).await;
    let data = &walking().data;
    let ds = stream(
        &b.server,
        open("exo-ctl-1", "ensemble-gait-phase", "walker"),
        data,
    )
    .await
    .expect("stream");
    // Reference: 70 kg x 0.3 N·m/kg = 21 N·m peak, device cap 25, rate 150 N·m/s.
    let seen = check_policy(&ds, 21.0, 150.0);
    assert!(seen.contains(&pb::TorqueLimit::Disengaged), "warm-up");
    assert!(
        seen.contains(&pb::TorqueLimit::None),
        "the profile's torque once engaged"
    );
    let assisted: Vec<_> = ds.iter().filter(|d| d.assist).collect();
    assert!(assisted.len() > ds.len() / 2, "walking is assisted");
    let peak = assisted
        .iter()
        .flat_map(|d| legs(d).map(|l| l.torque_nm))
        .fold(0.0, f64::max);
    assert!(
        peak > 15.0,
        "the curve reaches near its 21 N·m peak: {peak}"
    );
    // The phase is the labelled one (circular error, in strides), on assisted decisions.
    let labels = &walking().labels;
    let mut err = Vec::new();
    for d in &assisted {
        let t = d.seq as usize;
        for (l, truth) in legs(d)
            .into_iter()
            .zip([labels.l_phase[t], labels.r_phase[t]])
        {
            if let (Some(p), Some(truth)) = (l.phase, truth) {
                err.push(exogate_control::phase::wrap(p - f64::from(truth)).powi(2));
            }
        }
    }
    let rmse = (err.iter().sum::<f64>() / err.len() as f64).sqrt();
    assert!(rmse < 0.05, "phase RMSE {:.2} % of a stride", rmse * 100.0);
    let c = ds.last().and_then(|d| d.command.as_ref()).expect("command");
    assert_eq!((c.profile.as_str(), c.profile_version), ("walker", 1));
    // Prometheus counts the commands by limit.
    let (code, text) = exogate_testkit::http_get(b.server.http_addr, "/metrics").await;
    assert_eq!(code, 200);
    assert!(text.contains("exogate_torque_limits_total{leg=\"left\",limit=\"none\"}"));
    assert!(text.contains("exogate_torque_commanded_nm_bucket{leg=\"right\",le=\"0\"}"));
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_caps_and_the_rise_rate_bind_and_say_so() {
    let b = serve(
        8.0,
        &[
            ("dev-cap", 1, serde_json::json!({"device_cap_nm": 5.0})),
            ("slow", 1, serde_json::json!({"rise_rate_nm_per_s": 20.0})),
            ("plain", 1, serde_json::json!({})),
        ],
    )
    .await;
    let data = &walking().data;
    let run = |profile: &'static str| {
        let server = &b.server;
        async move {
            stream(
                server,
                open("exo-caps", "ensemble-gait-phase", profile),
                data,
            )
            .await
            .expect("stream")
        }
    };
    let device = run("dev-cap").await;
    let seen = check_policy(&device, 5.0, 150.0);
    assert!(seen.contains(&pb::TorqueLimit::DeviceCap), "{seen:?}");
    let server_cap = run("plain").await;
    let seen = check_policy(&server_cap, 8.0, 150.0);
    assert!(
        seen.contains(&pb::TorqueLimit::ServerCap),
        "--max-torque-nm 8 binds"
    );
    let slow = run("slow").await;
    let seen = check_policy(&slow, 8.0, 20.0);
    assert!(seen.contains(&pb::TorqueLimit::RiseRate), "{seen:?}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_unsure_phase_gets_zero_with_its_reason() {
    let b = serve(
        30.0,
        &[
            ("strict", 1, serde_json::json!({"max_phase_spread": 0.0001})),
            (
                "jogger",
                1,
                serde_json::json!({"stride_period_s": {"min": 0.2, "max": 0.6}}),
            ),
            ("plain", 1, serde_json::json!({})),
        ],
    )
    .await;
    let data = &walking().data;
    for (profile, limit) in [
        ("strict", pb::TorqueLimit::PhaseSpread),
        ("jogger", pb::TorqueLimit::StridePeriod),
    ] {
        let ds = stream(
            &b.server,
            open("exo-unsure", "ensemble-gait-phase", profile),
            data,
        )
        .await
        .expect("stream");
        check_policy(&ds, 21.0, 150.0);
        let assisted: Vec<_> = ds.iter().filter(|d| d.assist).collect();
        assert!(!assisted.is_empty());
        for d in assisted {
            for l in legs(d) {
                assert_eq!(l.torque_nm, 0.0, "{profile}: {d:?}");
                assert!(
                    l.limit() == limit || l.limit() == pb::TorqueLimit::NoPhase,
                    "{profile}: {:?}",
                    l.limit()
                );
            }
        }
    }
    // Walking played backwards, under a gate that cannot tell (the baseline's window statistics
    // are those of walking): the phase model's branches disagree, and at the reference profile's
    // spread limit no leg gets torque. (With the spread limit at 0.5 some legs would: the
    // model reads a forward phase into part of it.)
    let mut reversed: Vec<f32> = data.chunks_exact(16).rev().flatten().copied().collect();
    reversed.truncate(data.len());
    let ds = stream(
        &b.server,
        open("exo-back", "baseline-lof", "plain"),
        &reversed,
    )
    .await
    .expect("stream");
    let mut why = std::collections::BTreeMap::new();
    for d in ds.iter().filter(|d| d.assist) {
        for l in legs(d) {
            *why.entry(format!("{:?}", l.limit())).or_insert(0) += 1;
        }
    }
    assert!(
        why.values().sum::<usize>() > 50,
        "the baseline assists it: {why:?}"
    );
    for d in &ds {
        for l in legs(d) {
            assert_eq!(l.torque_nm, 0.0, "{why:?}");
        }
    }
}

/// The committed phase model with its sin heads negated: on real walking its phase runs
/// backwards with the same confidence (tanh is odd: the golden outputs negate exactly).
fn backwards_phase_model(dir: &Path) -> PathBuf {
    let out = dir.join("phase-backwards");
    std::fs::create_dir_all(&out).expect("mkdir");
    for f in ["manifest.json", "golden_inputs.npy"] {
        std::fs::copy(phase_model().join(f), out.join(f)).expect("copy");
    }
    let m: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(phase_model().join("manifest.json")).expect("manifest"),
    )
    .expect("JSON");
    let spec: exogate_gate::manifest::TcnSpec =
        serde_json::from_value(m["incremental"].clone()).expect("spec");
    let w: ndarray::Array1<f32> =
        ndarray_npy::read_npy(phase_model().join("tcn_weights.npy")).expect("weights");
    let mut w = w.to_vec();
    let per = w.len() / spec.branches;
    let (f, h) = (spec.filters, spec.heads);
    for b in 0..spec.branches {
        let head = (b + 1) * per - (h * f + h);
        for sin in [0, 1] {
            for x in &mut w[head + sin * f..head + (sin + 1) * f] {
                *x = -*x;
            }
            w[head + h * f + sin] = -w[head + h * f + sin];
        }
    }
    ndarray_npy::write_npy(out.join("tcn_weights.npy"), &ndarray::Array1::from(w)).expect("npy");
    let mut g: ndarray::Array3<f32> =
        ndarray_npy::read_npy(phase_model().join("golden_outputs.npy")).expect("golden");
    g.slice_mut(ndarray::s![.., .., 0..2]).mapv_inplace(|x| -x);
    ndarray_npy::write_npy(out.join("golden_outputs.npy"), &g).expect("npy");
    out
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_phase_that_runs_backwards_gets_zero() {
    let model = tempfile::tempdir().expect("tempdir");
    let b = serve_with(
        30.0,
        &[("plain", 1, serde_json::json!({}))],
        backwards_phase_model(model.path()),
        None,
    )
    .await;
    let ds = stream(
        &b.server,
        open("exo-moonwalk", "ensemble-gait-phase", "plain"),
        &walking().data,
    )
    .await
    .expect("stream");
    check_policy(&ds, 21.0, 150.0);
    let mut backwards = 0;
    for d in ds.iter().filter(|d| d.assist) {
        for l in legs(d) {
            assert_eq!(l.torque_nm, 0.0, "{d:?}");
            backwards += usize::from(l.limit() == pb::TorqueLimit::Backwards);
            if let Some(hz) = l.stride_hz {
                assert!(hz < 0.0, "the phase runs backwards: {hz}");
            }
        }
    }
    assert!(
        backwards > 100,
        "{backwards} legs held at 0 for a backwards phase"
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_phase_does_not_depend_on_the_gate() {
    let b = serve(30.0, &[("walker", 1, serde_json::json!({}))]).await;
    let data = &walking().data;
    let a = stream(
        &b.server,
        open("exo-a", "ensemble-gait-phase", "walker"),
        data,
    )
    .await
    .expect("stream");
    let z = stream(&b.server, open("exo-b", "baseline-lof", "walker"), data)
        .await
        .expect("stream");
    let by_seq: std::collections::HashMap<u64, &pb::Decision> =
        z.iter().map(|d| (d.seq, d)).collect();
    let mut compared = 0;
    for d in &a {
        let Some(o) = by_seq.get(&d.seq) else {
            continue;
        };
        for (x, y) in legs(d).into_iter().zip(legs(o)) {
            if x.limit() == pb::TorqueLimit::Disengaged || y.limit() == pb::TorqueLimit::Disengaged
            {
                continue;
            }
            assert_eq!(x.phase, y.phase, "seq {}", d.seq);
            assert_eq!(x.phase_spread, y.phase_spread);
            assert_eq!(x.stride_hz, y.stride_hz);
            assert_eq!(x.profile_torque_nm, y.profile_torque_nm);
            compared += 1;
        }
    }
    assert!(compared > 100, "{compared} legs compared");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_profile_that_is_not_the_devices_is_refused_with_why() {
    let b = serve(
        30.0,
        &[("lab-a", 1, serde_json::json!({"devices": ["lab-a-7"]}))],
    )
    .await;
    // The broken file `serve` writes was refused on load.
    let e = stream(
        &b.server,
        open("exo-1", "ensemble-gait-phase", "broken"),
        &walking().data[..16],
    )
    .await
    .expect_err("refused on load");
    assert_eq!(e.code(), Code::NotFound);
    let data = &walking().data[..16 * 400];
    let cases = [
        ("exo-1", "nobody", Code::NotFound, "not published"),
        ("exo-1", "lab-a", Code::PermissionDenied, "not for device"),
        ("exo-1", "lab-a@x", Code::InvalidArgument, "version"),
        ("lab-a-7", "lab-a@2", Code::NotFound, "v2"),
    ];
    for (device, profile, code, says) in cases {
        let e = stream(
            &b.server,
            open(device, "ensemble-gait-phase", profile),
            data,
        )
        .await
        .expect_err(profile);
        assert_eq!(e.code(), code, "{profile}: {e:?}");
        assert!(e.message().contains(says), "{profile}: {}", e.message());
    }
    let ok = stream(
        &b.server,
        open("lab-a-7", "ensemble-gait-phase", "lab-a@1"),
        data,
    )
    .await
    .expect("its own profile");
    assert!(ok.iter().all(|d| d.command.is_some()));
    // Without a profile, no command.
    let plain = stream(&b.server, open("exo-1", "ensemble-gait-phase", ""), data)
        .await
        .expect("no profile");
    assert!(plain.iter().all(|d| d.command.is_none()));

    // A server without a controller refuses a profile, and says why.
    let dir = tempfile::tempdir().expect("tempdir");
    let plain_server = start(exogate_testkit::config(&small_repository(dir.path()))).await;
    let e = stream(
        &plain_server,
        open("exo-1", "ensemble-gait-phase", "walker"),
        data,
    )
    .await
    .expect_err("no controller");
    assert_eq!(e.code(), Code::FailedPrecondition);
    assert!(e.message().contains("no controller"), "{}", e.message());
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_stream_that_fails_ends_on_zero_torque() {
    let b = serve(30.0, &[("walker", 1, serde_json::json!({}))]).await;
    let data = &walking().data;
    let mut c = client(&b.server).await;
    let mut s = exogate_testkit::open(&mut c, open("exo-fail", "ensemble-gait-phase", "walker"))
        .await
        .expect("open");
    let n = 16 * 1200;
    for (i, chunk) in data[..n].chunks(16 * 25).enumerate() {
        s.tx.send(frames(i as u64 * 25, chunk.to_vec()))
            .await
            .expect("send");
    }
    let last = loop {
        let d = s.next().await;
        if d.seq + u64::from(HOP) >= 1200 {
            break d;
        }
    };
    assert!(
        last.assist && legs(&last)[0].torque_nm + legs(&last)[1].torque_nm > 0.0,
        "{last:?}"
    );
    // A message over the server's size limit (1 MiB here): the stream cannot go on.
    s.tx.send(frames(1200, vec![0.5; 300_000]))
        .await
        .expect("send");
    let mut words = Vec::new();
    let status = loop {
        match tokio::time::timeout(Duration::from_secs(30), s.rx.message()).await {
            Ok(Ok(Some(d))) => words.push(d),
            Ok(Ok(None)) => panic!("the stream ended without a status"),
            Ok(Err(status)) => break status,
            Err(_) => panic!("no end within 30 s"),
        }
    };
    let w = words.last().expect("a last word before the status");
    assert!(!w.assist, "{w:?}");
    for l in legs(w) {
        assert_eq!(l.torque_nm, 0.0);
        assert_eq!(l.limit(), pb::TorqueLimit::Disengaged);
    }
    assert_ne!(status.code(), Code::Ok);
}

async fn paced(
    server: &exogate::server::RunningServer,
    first: pb::StreamRequest,
    data: &[f32],
    speed: f64,
) -> Vec<pb::Decision> {
    stream_at(server, first, data, Some(speed))
        .await
        .expect("stream")
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_new_profile_version_fades_in_under_load_and_every_decision_names_its_versions() {
    const TOKEN: &str = "fade-test-admin-token-0123456789abcdef";
    let b = std::sync::Arc::new(
        serve_with(
            30.0,
            &[("walker", 1, serde_json::json!({}))],
            phase_model(),
            Some(TOKEN),
        )
        .await,
    );
    let (server, pdir) = (&b.server, b.profiles.clone());
    let data = &walking().data;
    // Six followers and one stream pinned to v1, at twice real time (7 s each).
    let mut runs = Vec::new();
    for i in 0..7 {
        let b = b.clone();
        let profile = if i == 6 { "walker@1" } else { "walker" };
        let first = open(&format!("exo-fade-{i}"), "ensemble-gait-phase", profile);
        runs.push(tokio::spawn(async move {
            paced(&b.server, first, data, 2.0).await
        }));
    }
    tokio::time::sleep(Duration::from_secs(3)).await;
    let mut v2 = reference();
    v2["name"] = "walker".into();
    v2["version"] = 2.into();
    v2["peak_torque_nm_per_kg"] = 0.15.into();
    let (code, body) = exogate_testkit::http_request(
        server.http_addr,
        "POST",
        "/v1/profiles",
        Some(TOKEN),
        &v2.to_string(),
    )
    .await;
    assert_eq!(code, 201, "{body}");
    assert!(pdir.join("walker/2.json").is_file(), "written beside v1");
    // Not newer, invalid, unauthenticated: refused, nothing changes.
    for (token, body, want) in [
        (Some(TOKEN), v2.to_string(), 409),
        (
            Some(TOKEN),
            r#"{"format": "exogate-torque-profile"}"#.to_string(),
            422,
        ),
        (None, v2.to_string(), 401),
    ] {
        let (code, text) =
            exogate_testkit::http_request(server.http_addr, "POST", "/v1/profiles", token, &body)
                .await;
        assert_eq!(code, want, "{text}");
    }
    let (code, listed) = exogate_testkit::http_get(server.http_addr, "/v1/profiles").await;
    assert_eq!(code, 200);
    let listed: serde_json::Value = serde_json::from_str(&listed).expect("JSON");
    let versions: Vec<u64> = listed["profiles"]
        .as_array()
        .expect("profiles")
        .iter()
        .map(|p| p["version"].as_u64().expect("version"))
        .collect();
    assert_eq!(versions, [1, 2]);
    assert_eq!(listed["phase_model"]["name"], "gait-phase");

    let fade_samples = (2.0 * RATE).ceil() as u64; // the longest stride either version accepts
    for (i, run) in runs.into_iter().enumerate() {
        let ds = run.await.expect("stream");
        check_policy(&ds, 21.0, 150.0);
        let cmds: Vec<(u64, &pb::TorqueCommand)> = ds
            .iter()
            .map(|d| (d.seq, d.command.as_ref().expect("a command")))
            .collect();
        if i == 6 {
            assert!(
                cmds.iter()
                    .all(|(_, c)| c.profile_version == 1 && c.fading_from_version.is_none())
            );
            continue;
        }
        let fading: Vec<&(u64, &pb::TorqueCommand)> = cmds
            .iter()
            .filter(|(_, c)| c.fading_from_version.is_some())
            .collect();
        assert!(!fading.is_empty(), "stream {i} faded");
        let (first, last) = (fading[0].0, fading[fading.len() - 1].0);
        assert!(
            last - first + u64::from(HOP) >= fade_samples - u64::from(HOP),
            "over a stride and more: {first}..{last}"
        );
        let mut blend = 0.0;
        let mut phase = 0;
        for (seq, c) in &cmds {
            // Before: v1 alone; during: v2 fading from v1, the blend rising; after: v2 alone.
            let now = match (c.profile_version, c.fading_from_version) {
                (1, None) => 0,
                (2, Some(1)) => 1,
                (2, None) => 2,
                other => panic!("stream {i} at {seq}: {other:?}"),
            };
            assert!(
                now >= phase,
                "stream {i} at {seq}: back from {phase} to {now}"
            );
            phase = now;
            if now == 1 {
                assert!(
                    c.blend >= blend && c.blend < 1.0,
                    "{} after {blend}",
                    c.blend
                );
                blend = c.blend;
            } else {
                assert_eq!(c.blend, 1.0);
            }
        }
        assert_eq!(phase, 2, "stream {i} ends on v2 alone");
        // After the fade the torque follows v2's peak, 10.5 N·m.
        let after: f64 = ds
            .iter()
            .filter(|d| d.seq > last)
            .flat_map(|d| legs(d).map(|l| l.torque_nm))
            .fold(0.0, f64::max);
        assert!(after <= 10.5 + 1e-9 && after > 7.0, "stream {i}: {after}");
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_dashboard_draws_each_devices_torque_in_headless_chromium() {
    let b = std::sync::Arc::new(serve(30.0, &[("walker", 1, serde_json::json!({}))]).await);
    let data = &walking().data;
    let s = b.clone();
    let stream = tokio::spawn(async move {
        paced(
            &s.server,
            open("exo-dash", "ensemble-gait-phase", "walker"),
            data,
            1.0,
        )
        .await
    });
    let url = format!("http://{}/", b.server.http_addr);
    let out_dir = root().join("tests/output");
    std::fs::create_dir_all(&out_dir).expect("mkdir");
    let log = out_dir.join("chromium-torque.log");
    let shot = out_dir.join("dashboard-torque.png");
    let profile = tempfile::tempdir().expect("tempdir");
    let (seen, errors) = tokio::task::spawn_blocking(move || {
        let mut cdp = crate::observability::Cdp::launch(profile.path(), &log);
        let sid = cdp.open_page(&url);
        let t0 = std::time::Instant::now();
        let seen = loop {
            let v = cdp.eval_json(
                &sid,
                r#"JSON.stringify([...document.querySelectorAll('#devices .device')].map(e => ({
                    id: e.dataset.device,
                    torque: e.querySelector('.torque').textContent,
                    drawn: !e.querySelector('canvas.torque-trace').hidden,
                    peak: Number(e.querySelector('canvas.torque-trace').dataset.peak || 0),
                })))"#,
            );
            let ok = v.as_array().is_some_and(|a| {
                a.iter().any(|d| {
                    d["id"] == "exo-dash"
                        && d["drawn"] == true
                        && d["peak"].as_f64().unwrap_or(0.0) > 5.0
                        && d["torque"]
                            .as_str()
                            .is_some_and(|t| t.contains("N·m") && t.contains("walker v1"))
                })
            });
            if ok {
                break v;
            }
            assert!(
                t0.elapsed() < Duration::from_secs(60),
                "the page never drew the torque: {v}"
            );
            std::thread::sleep(Duration::from_millis(250));
        };
        cdp.screenshot(&sid, &shot);
        cdp.drain_events();
        (seen, cdp.errors())
    })
    .await
    .expect("browser");
    assert!(errors.is_empty(), "console errors: {errors:?}");
    eprintln!("dashboard: {seen}");
    let ds = stream.await.expect("stream");
    check_policy(&ds, 21.0, 150.0);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn profiles_are_listed_and_published_over_grpc_too() {
    const TOKEN: &str = "grpc-profiles-admin-token-0123456789abcdef";
    let b = serve_with(
        30.0,
        &[("walker", 1, serde_json::json!({}))],
        phase_model(),
        Some(TOKEN),
    )
    .await;
    let (server, pdir) = (&b.server, &b.profiles);
    let mut admin =
        pb::models_client::ModelsClient::connect(format!("http://{}", server.grpc_addr))
            .await
            .expect("connect");
    let listed = admin
        .list_profiles(pb::ListProfilesRequest {})
        .await
        .expect("reads are open")
        .into_inner();
    assert_eq!(listed.phase_model, "gait-phase@1");
    assert_eq!(listed.max_torque_nm, 30.0);
    assert_eq!(listed.profiles.len(), 1);
    assert_eq!(
        (listed.profiles[0].name.as_str(), listed.profiles[0].version),
        ("walker", 1)
    );
    assert!((listed.profiles[0].peak_nm - 21.0).abs() < 1e-9);
    let mut v2 = reference();
    v2["name"] = "walker".into();
    v2["version"] = 2.into();
    let publish = |json: String, token: Option<&str>| {
        let mut r = tonic::Request::new(pb::PublishProfileRequest { json });
        if let Some(t) = token {
            r.metadata_mut().insert(
                "authorization",
                format!("Bearer {t}").parse().expect("ascii"),
            );
        }
        r
    };
    let e = admin
        .publish_profile(publish(v2.to_string(), None))
        .await
        .expect_err("the admin token is needed");
    assert_eq!(e.code(), Code::Unauthenticated);
    let p = admin
        .publish_profile(publish(v2.to_string(), Some(TOKEN)))
        .await
        .expect("published")
        .into_inner();
    assert_eq!((p.name.as_str(), p.version), ("walker", 2));
    assert!(pdir.join("walker/2.json").is_file());
    let e = admin
        .publish_profile(publish(v2.to_string(), Some(TOKEN)))
        .await
        .expect_err("not newer");
    assert_eq!(e.code(), Code::AlreadyExists, "{e:?}");
    let mut bad = v2.clone();
    bad["version"] = 3.into();
    bad["device_cap_nm"] = (-1.0).into();
    let e = admin
        .publish_profile(publish(bad.to_string(), Some(TOKEN)))
        .await
        .expect_err("invalid");
    assert_eq!(e.code(), Code::InvalidArgument);
    assert!(e.message().contains("device_cap_nm"), "{}", e.message());
    let versions: Vec<u32> = admin
        .list_profiles(pb::ListProfilesRequest {})
        .await
        .expect("list")
        .into_inner()
        .profiles
        .iter()
        .map(|p| p.version)
        .collect();
    assert_eq!(versions, [1, 2]);
}
