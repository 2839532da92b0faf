//! A generated session streamed to the real server, as frames and as whole windows, gets the same
//! decisions as the offline path (`exogate eval`'s `run_trial`: same gate library, same ONNX
//! Runtime session type, no server). Plus the unary `Score` RPC and server reflection.

#![allow(clippy::unwrap_used)]

use std::sync::Arc;

use exo_sim::{GenerateConfig, Split, generate_split};
use exogate_eval::run_trial;
use exogate_gate::bundle::GateModel;
use exogate_gate::gate::GateDecision;
use exogate_ort::{SessionConfig, open_bundle};
use exogate_proto::v1 as pb;
use exogate_testkit::*;

const HOP: usize = 5;
/// Seconds of the course streamed (keeps the test quick in a debug build).
const SECONDS: usize = 24;

/// The first `SECONDS` of a generated course session (continuous, with ID/OOD transitions).
fn course_samples() -> Vec<f32> {
    let dir = tempfile::tempdir().unwrap();
    let mut cfg = GenerateConfig::new(dir.path(), 7, Split::Course);
    cfg.subjects = Some(1);
    cfg.duration_s = Some(4.0);
    generate_split(&cfg).unwrap();
    let ds = exo_data::Dataset::open(dir.path()).unwrap();
    let trial = ds.load_trial(0).unwrap();
    let n = (SECONDS * 175).min(trial.samples());
    trial.data[..n * trial.channels].to_vec()
}

fn offline(samples: &[f32]) -> Vec<GateDecision> {
    init_ort();
    let model = Arc::new(GateModel::load(repository().join(MODEL).join("1")).unwrap());
    let mut backend = open_bundle(&model, SessionConfig::default()).unwrap();
    run_trial(&model, &mut backend, samples, None, HOP, 64).unwrap()
}

fn assert_same(online: &[pb::Decision], offline: &[GateDecision]) {
    assert_same_decisions(online, offline, 1e-5, "online vs offline eval");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn streamed_frames_and_windows_decide_like_offline_eval() {
    let samples = course_samples();
    let c = 16;
    let n = samples.len() / c;
    let expected = offline(&samples);
    assert!(expected.len() > 100, "{} decisions", expected.len());
    let verdicts: Vec<bool> = expected.iter().filter_map(|d| d.ood).collect();
    assert!(
        verdicts.contains(&true) && verdicts.contains(&false),
        "the session must cross the threshold both ways"
    );

    let server = start(config(&repository())).await;

    // As frames of 7 samples (not a multiple of the hop, to exercise the ring).
    let mut c1 = client(&server).await;
    let mut s = open(&mut c1, open_msg(MODEL, channels(), 175.0, HOP as u32))
        .await
        .unwrap();
    let sender = s.tx.clone();
    let frames_data = samples.clone();
    tokio::spawn(async move {
        for start in (0..n).step_by(7) {
            let end = (start + 7).min(n);
            sender
                .send(frames(
                    start as u64,
                    frames_data[start * c..end * c].to_vec(),
                ))
                .await
                .unwrap();
        }
    });
    let mut online = Vec::new();
    for _ in 0..expected.len() {
        online.push(s.next().await);
    }
    assert_same(&online, &expected);

    // As whole windows, hop samples apart (a second device: the first stream is still open,
    // and one device id streams once).
    let mut c2 = client(&server).await;
    let mut open2 = open_msg(MODEL, channels(), 175.0, HOP as u32);
    if let Some(pb::stream_request::Msg::Open(o)) = &mut open2.msg {
        o.device_id = "dev-2".into();
    }
    let mut s = open(&mut c2, open2).await.unwrap();
    let sender = s.tx.clone();
    let window_data = samples.clone();
    tokio::spawn(async move {
        for end in (174..n).step_by(HOP) {
            let start = end + 1 - 175;
            sender
                .send(window(
                    end as u64,
                    window_data[start * c..(end + 1) * c].to_vec(),
                ))
                .await
                .unwrap();
        }
    });
    let mut online = Vec::new();
    for _ in 0..expected.len() {
        online.push(s.next().await);
    }
    assert_same(&online, &expected);

    // The unary Score RPC over the first 80 windows (one message stays under the size limit).
    let expected = &expected[..80];
    let windows: Vec<pb::WindowData> = (174..n)
        .step_by(HOP)
        .take(expected.len())
        .map(|end| pb::WindowData {
            data: samples[(end + 1 - 175) * c..(end + 1) * c].to_vec(),
        })
        .collect();
    let resp = client(&server)
        .await
        .score(pb::ScoreRequest {
            model: MODEL.into(),
            version: 0,
            channels: channels(),
            hop: HOP as u32,
            windows,
        })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(resp.scores.len(), expected.len());
    for (s, d) in resp.scores.iter().zip(expected) {
        let want = d.score.unwrap();
        assert!(
            (s - want).abs() <= 1e-5 * want.abs().max(1e-6),
            "{s} vs {want}"
        );
    }
    assert_same(&resp.decisions, expected);
    server.stop().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn score_rpc_errors_and_reflection() {
    let server = start(config(&repository())).await;
    let mut c = client(&server).await;
    let err = c
        .score(pb::ScoreRequest {
            model: "nope".into(),
            ..Default::default()
        })
        .await
        .unwrap_err();
    assert_eq!(err.code(), tonic::Code::NotFound);
    let err = c
        .score(pb::ScoreRequest {
            model: MODEL.into(),
            channels: channels()[1..].to_vec(),
            ..Default::default()
        })
        .await
        .unwrap_err();
    assert_eq!(err.code(), tonic::Code::FailedPrecondition);
    // A malformed window inside a valid request is a disengaging decision with NaN score.
    let resp = c
        .score(pb::ScoreRequest {
            model: MODEL.into(),
            channels: channels(),
            hop: 1,
            windows: vec![pb::WindowData { data: vec![0.0; 3] }],
            ..Default::default()
        })
        .await
        .unwrap()
        .into_inner();
    assert!(resp.scores[0].is_nan());
    assert_eq!(resp.decisions[0].reason, pb::Reason::InvalidInput as i32);
    assert!(!resp.decisions[0].assist);

    // Reflection lists the gate and health services.
    use tonic_reflection::pb::v1::server_reflection_client::ServerReflectionClient;
    use tonic_reflection::pb::v1::{
        ServerReflectionRequest, server_reflection_request::MessageRequest,
        server_reflection_response::MessageResponse,
    };
    let channel = tonic::transport::Channel::from_shared(format!("http://{}", server.grpc_addr))
        .unwrap()
        .connect()
        .await
        .unwrap();
    let mut r = ServerReflectionClient::new(channel);
    let req = ServerReflectionRequest {
        host: String::new(),
        message_request: Some(MessageRequest::ListServices(String::new())),
    };
    let mut stream = r
        .server_reflection_info(tokio_stream::iter(vec![req]))
        .await
        .unwrap()
        .into_inner();
    let resp = stream.message().await.unwrap().unwrap();
    let Some(MessageResponse::ListServicesResponse(list)) = resp.message_response else {
        panic!("unexpected reflection answer {resp:?}");
    };
    let names: Vec<String> = list.service.into_iter().map(|s| s.name).collect();
    assert!(names.contains(&"exogate.v1.Gate".to_string()), "{names:?}");
    assert!(
        names.contains(&"grpc.health.v1.Health".to_string()),
        "{names:?}"
    );
    server.stop().await.unwrap();
}

/// The baseline every deep model is judged against is served like the others: `Gate/Score` on
/// `baseline-lof` gives, for each golden window, the score the training pipeline recorded, which
/// is scikit-learn's `-LocalOutlierFactor(novelty=True).score_samples` of the window's per-channel
/// mean and std (`models/tests/test_bundle.py` holds that equality): here the server's path
/// (standardisation, ONNX Runtime for the statistics, the gate library's LOF head) reproduces it.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_baseline_lof_is_served_and_scores_as_scikit_learn() {
    let dir = repository().join("baseline-lof").join("1");
    let model = GateModel::load(&dir).unwrap();
    let m = &model.manifest;
    assert_eq!(m.architecture.as_str(), "baseline-lof");
    let (c, w) = (model.channels(), model.window());
    let g = &model.golden;
    // Golden inputs are [n, channels, samples]; a window on the wire is row-major [samples, channels].
    let windows: Vec<pb::WindowData> = (0..g.n)
        .map(|i| {
            let item = &g.inputs[i * c * w..(i + 1) * c * w];
            pb::WindowData {
                data: (0..w)
                    .flat_map(|t| (0..c).map(move |ch| item[ch * w + t]))
                    .collect(),
            }
        })
        .collect();
    let server = start(config(&repository())).await;
    let resp = client(&server)
        .await
        .score(pb::ScoreRequest {
            model: "baseline-lof".into(),
            version: 0,
            channels: m.channel_names().iter().map(|s| s.to_string()).collect(),
            hop: 1,
            windows,
        })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(resp.scores.len(), g.n);
    for (i, (got, want)) in resp.scores.iter().zip(&g.scores).enumerate() {
        assert!(
            (got - want).abs() <= 1e-5 + 1e-4 * want.abs(),
            "golden window {i}: served {got}, pipeline (scikit-learn) {want}"
        );
    }
    server.stop().await.unwrap();
}
