//! exogate's test kit: what every test of the server, the clients and the simulator needs, in
//! one place. All of it is real: the real server in-process on 127.0.0.1:0 with the bundled
//! models and ONNX Runtime, raw gate streams, a minimal HTTP/1.1 client, synthetic sensor
//! samples, and [`eventually`] for conditions that hold after a while.
//!
//! - where things are: [`root`], [`repository`], [`MODEL`], [`RATE`], [`channels`];
//! - the server: [`config`] (timings for a loaded test machine), [`start`], [`any_port`];
//! - samples: [`synthetic_sample`], [`synthetic`];
//! - gRPC: [`client`], [`open`], [`open_msg`], [`frames`], [`window`], [`GateStream`];
//! - HTTP: [`http_get`], [`http_request`];
//! - bundles: [`copy_bundle`]; decisions: [`assert_same_decisions`]; device tokens: [`sha256_hex`];
//! - waiting: [`eventually`].

#![allow(clippy::unwrap_used, clippy::missing_panics_doc)]

use std::path::{Path, PathBuf};
use std::time::Duration;

use exogate::grpc::StreamConfig;
use exogate::server::{RunningServer, ServerConfig};
use exogate_core::batcher::BatchConfig;
use exogate_core::registry::LoadOptions;
use exogate_proto::v1 as pb;
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::sync::mpsc;
use tokio_stream::wrappers::ReceiverStream;

/// The repository root (this crate lives in `tests/kit`).
pub fn root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../..")
}

/// The bundled default repository (`EXOGATE_TEST_REPOSITORY` points the tests at another one).
pub fn repository() -> PathBuf {
    std::env::var_os("EXOGATE_TEST_REPOSITORY")
        .map(PathBuf::from)
        .unwrap_or_else(|| root().join("models/repository"))
}

/// The model the stream tests use.
pub const MODEL: &str = "ensemble-gait-phase";

/// The sample rate of the bundled models and of [`synthetic_sample`].
pub const RATE: f64 = 175.0;

/// The 16 standard channels.
pub fn channels() -> Vec<String> {
    exo_data::exoboot_channels()
        .into_iter()
        .map(|c| c.name)
        .collect()
}

/// A smooth, valid, never-constant 16-channel sample at time step `t` (175 Hz).
pub fn synthetic_sample(t: u64) -> Vec<f32> {
    let x = t as f32 / 175.0;
    (0..16)
        .map(|ch| {
            let amp = match ch % 8 {
                0..=2 => 0.8,
                3..=5 => 120.0,
                6 => 15.0,
                _ => 90.0,
            };
            amp * (std::f32::consts::TAU * 1.8 * x + ch as f32).sin()
                + if ch % 8 == 1 { 1.0 } else { 0.0 }
        })
        .collect()
}

/// Samples `from..from + n` of [`synthetic_sample`], interleaved (sample-major).
pub fn synthetic(from: u64, n: u64) -> Vec<f32> {
    (from..from + n).flat_map(synthetic_sample).collect()
}

/// Loads ONNX Runtime once per process (discovered in the project's venvs).
pub fn init_ort() {
    exogate_ort::init_default(None).expect("ONNX Runtime (run models/setup-venv.sh)");
}

/// A server on `repo` with loopback port 0 for gRPC and HTTP, no Zenoh, and timings that suit a
/// loaded 2-core test machine: a 30 s decision deadline and no real-time intake budget.
pub fn config(repo: &Path) -> ServerConfig {
    ServerConfig {
        repository: repo.to_path_buf(),
        grpc_addr: "127.0.0.1:0".parse().unwrap(),
        http_addr: "127.0.0.1:0".parse().unwrap(),
        load: LoadOptions {
            batch: BatchConfig::default(),
            ..LoadOptions::new(exogate_ort::OrtBackends::default())
        },
        stream: StreamConfig {
            // Generous: these tests check decisions, not timing, on a loaded 2-core machine.
            deadline: Some(Duration::from_secs(30)),
            // Streams here replay recordings faster than real time: no real-time budget.
            intake: exogate_gate::intake::IntakeLimits {
                burst_s: None,
                ..Default::default()
            },
            ..StreamConfig::default()
        },
        max_message_bytes: 1 << 20,
        drain: Duration::from_secs(5),
        telemetry: Default::default(),
        routing: Default::default(),
        routing_file: None,
        admin: Default::default(),
        tls: None,
        watch_interval: None,
        device_tokens: None,
        limits: Default::default(),
        controller: Default::default(),
    }
}

/// Starts the real server in-process (ONNX Runtime loaded first).
pub async fn start(cfg: ServerConfig) -> RunningServer {
    init_ort();
    RunningServer::start(cfg).await.expect("server starts")
}

/// A loopback address with port 0 (any free port).
pub fn any_port() -> std::net::SocketAddr {
    "127.0.0.1:0".parse().unwrap()
}

/// A raw gRPC gate client connected to `server`.
pub async fn client(
    server: &RunningServer,
) -> pb::gate_client::GateClient<tonic::transport::Channel> {
    pb::gate_client::GateClient::connect(format!("http://{}", server.grpc_addr))
        .await
        .expect("connect")
}

/// An open gate stream: send requests on `tx`, read decisions from `rx`.
#[derive(Debug)]
pub struct GateStream {
    pub tx: mpsc::Sender<pb::StreamRequest>,
    pub rx: tonic::Streaming<pb::Decision>,
}

/// The `Open` message of device `dev-1`.
pub fn open_msg(model: &str, channels: Vec<String>, rate: f64, hop: u32) -> pb::StreamRequest {
    pb::StreamRequest {
        msg: Some(pb::stream_request::Msg::Open(pb::Open {
            device_id: "dev-1".into(),
            model: model.into(),
            version: 0,
            channels,
            sample_rate_hz: rate,
            hop,
            profile: String::new(),
        })),
    }
}

/// A `Frames` message.
pub fn frames(seq: u64, samples: Vec<f32>) -> pb::StreamRequest {
    pb::StreamRequest {
        msg: Some(pb::stream_request::Msg::Frames(pb::Frames { seq, samples })),
    }
}

/// A `Window` message (a whole window, full-window hop mode).
pub fn window(seq: u64, data: Vec<f32>) -> pb::StreamRequest {
    pb::StreamRequest {
        msg: Some(pb::stream_request::Msg::Window(pb::Window { seq, data })),
    }
}

/// Opens a stream with `first` as its first message; `Err` is the RPC's status.
pub async fn open(
    client: &mut pb::gate_client::GateClient<tonic::transport::Channel>,
    first: pb::StreamRequest,
) -> Result<GateStream, tonic::Status> {
    let (tx, rx) = mpsc::channel(1024);
    tx.send(first).await.unwrap();
    let resp = client.stream(ReceiverStream::new(rx)).await?;
    Ok(GateStream {
        tx,
        rx: resp.into_inner(),
    })
}

impl GateStream {
    /// The next decision, within 60 s; panics if the stream fails or ends.
    pub async fn next(&mut self) -> pb::Decision {
        tokio::time::timeout(Duration::from_secs(60), self.rx.message())
            .await
            .expect("a decision within 60 s")
            .expect("stream healthy")
            .expect("stream not ended")
    }
}

/// GET `path` on `addr`; returns (status code, body).
pub async fn http_get(addr: std::net::SocketAddr, path: &str) -> (u16, String) {
    http_request(addr, "GET", path, None, "").await
}

/// One HTTP/1.1 request to `addr`; returns (status code, body). `Content-Length` bodies only.
pub async fn http_request(
    addr: std::net::SocketAddr,
    method: &str,
    path: &str,
    token: Option<&str>,
    body: &str,
) -> (u16, String) {
    let mut s = tokio::net::TcpStream::connect(addr).await.unwrap();
    let auth = token
        .map(|t| format!("Authorization: Bearer {t}\r\n"))
        .unwrap_or_default();
    let req = format!(
        "{method} {path} HTTP/1.1\r\nHost: {addr}\r\nConnection: close\r\n{auth}Content-Type: application/json\r\nContent-Length: {}\r\n\r\n{body}",
        body.len()
    );
    s.write_all(req.as_bytes()).await.unwrap();
    let mut buf = Vec::new();
    s.read_to_end(&mut buf).await.unwrap();
    let text = String::from_utf8_lossy(&buf).to_string();
    let code = text
        .split_whitespace()
        .nth(1)
        .and_then(|c| c.parse().ok())
        .unwrap_or(0);
    let body = text
        .split_once("\r\n\r\n")
        .map(|(_, b)| b.to_string())
        .unwrap_or_default();
    (code, body)
}

/// Copies bundle `<from>/<model>/<v>` to `<to>/<model>/<as_version>`, rewriting the manifest's
/// version.
pub fn copy_bundle(from: &Path, to: &Path, model: &str, v: u32, as_version: u32) -> PathBuf {
    let src = from.join(model).join(v.to_string());
    let dst = to.join(model).join(as_version.to_string());
    std::fs::create_dir_all(&dst).unwrap();
    for e in std::fs::read_dir(&src).unwrap() {
        let e = e.unwrap();
        std::fs::copy(e.path(), dst.join(e.file_name())).unwrap();
    }
    let mpath = dst.join("manifest.json");
    let mut m: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&mpath).unwrap()).unwrap();
    m["version"] = as_version.into();
    std::fs::write(&mpath, serde_json::to_string(&m).unwrap()).unwrap();
    dst
}

/// Asserts that the server's decisions are the gate library's, one for one: the same sample,
/// reason, assist and torque scale, and scores and p(OOD) within `rel` (relative, with a floor).
pub fn assert_same_decisions(
    online: &[pb::Decision],
    offline: &[exogate_gate::gate::GateDecision],
    rel: f64,
    what: &str,
) {
    assert_eq!(online.len(), offline.len(), "{what}: decisions");
    let close = |a: Option<f64>, b: Option<f64>| match (a, b) {
        (Some(a), Some(b)) => (a - b).abs() <= rel * b.abs().max(1e-6),
        (None, None) => true,
        _ => false,
    };
    for (on, off) in online.iter().zip(offline) {
        let ctx = format!("{what}\nserver  {on:?}\nlibrary {off:?}");
        assert_eq!(on.seq, off.seq, "{ctx}");
        assert_eq!(
            on.reason,
            exogate::wire::reason_to_pb(off.reason) as i32,
            "{ctx}"
        );
        assert_eq!(on.assist, off.assist, "{ctx}");
        assert!((on.torque_scale - off.torque_scale).abs() < 1e-12, "{ctx}");
        assert!(close(on.score, off.score), "{ctx}");
        assert!(close(on.filtered_score, off.filtered_score), "{ctx}");
        // p(OOD) is a steep sigmoid of the filtered score (slope s/4 at the threshold, s in the
        // thousands): a filtered score within `rel` moves it by more than `rel`, so it is held to
        // an absolute 1e-5 (a probability; the decision itself is compared exactly above).
        assert!(
            close(on.p_ood, off.p_ood)
                || (on.p_ood.unwrap_or(0.0) - off.p_ood.unwrap_or(0.0)).abs() < 1e-5,
            "{ctx}"
        );
    }
}

/// SHA-256 (hex) of `token`'s bytes, by the coreutils command, as docs/DEPLOY.md makes the
/// server's device token file (`<device_id> <sha256 hex>` lines).
pub fn sha256_hex(token: &str) -> String {
    use std::io::Write;
    let mut child = std::process::Command::new("sha256sum")
        .stdin(std::process::Stdio::piped())
        .stdout(std::process::Stdio::piped())
        .spawn()
        .expect("sha256sum runs");
    child
        .stdin
        .take()
        .unwrap()
        .write_all(token.as_bytes())
        .unwrap();
    let out = child.wait_with_output().unwrap();
    assert!(out.status.success(), "sha256sum failed");
    let text = String::from_utf8(out.stdout).unwrap();
    text.split_whitespace().next().unwrap().to_string()
}

/// Polls `cond` every millisecond until it holds, within `limit`; panics naming `what` otherwise.
pub async fn eventually(limit: Duration, what: &str, mut cond: impl FnMut() -> bool) {
    let start = std::time::Instant::now();
    while !cond() {
        assert!(start.elapsed() < limit, "not within {limit:?}: {what}");
        tokio::time::sleep(Duration::from_millis(1)).await;
    }
}

/// A free loopback port (bound, then released for the caller to bind).
pub fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

/// The path of a system tool the test needs (tests/run.sh installs them); panics naming it when
/// it is not installed.
pub fn need(tool: &str) -> PathBuf {
    let out = std::process::Command::new("sh")
        .args(["-c", &format!("command -v {tool}")])
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{tool} is not installed (tests/run.sh installs it: apt-get install -y prometheus chromium)"
    );
    PathBuf::from(String::from_utf8(out.stdout).unwrap().trim())
}

/// A shipped deployment file, `deploy/<p>`.
pub fn deploy(p: &str) -> PathBuf {
    root().join("deploy").join(p)
}

/// A child process killed (SIGKILL) and reaped when the guard goes.
#[derive(Debug)]
pub struct Guard(pub std::process::Child);

impl Drop for Guard {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

/// A real Prometheus (the binary tests/run.sh installs) serving `config` (prometheus.yml text)
/// from `dir` on a free loopback port; its log is `dir/prometheus.log`. Killed with the guard.
pub fn prometheus(config: &str, dir: &Path) -> (Guard, std::net::SocketAddr) {
    let bin = need("prometheus");
    let web = free_port();
    std::fs::write(dir.join("prometheus.yml"), config).unwrap();
    let child = std::process::Command::new(bin)
        .arg(format!(
            "--config.file={}",
            dir.join("prometheus.yml").display()
        ))
        .arg(format!(
            "--storage.tsdb.path={}",
            dir.join("data").display()
        ))
        .arg(format!("--web.listen-address=127.0.0.1:{web}"))
        .stdout(std::process::Stdio::null())
        .stderr(std::fs::File::create(dir.join("prometheus.log")).unwrap())
        .spawn()
        .unwrap();
    let addr = format!("127.0.0.1:{web}").parse().unwrap();
    (Guard(child), addr)
}
