//! The `exogate` binary itself: start-up output, SIGTERM drain, `eval`, and the one-line error
//! for a missing ONNX Runtime.

#![allow(clippy::unwrap_used)]

use std::io::{BufRead, BufReader};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use exo_sim::{GenerateConfig, Split, generate_split};
use exogate_proto::v1 as pb;
use exogate_testkit::*;

const BIN: &str = env!("CARGO_BIN_EXE_exogate");

struct Serve {
    child: Child,
    grpc: String,
    http: String,
}

impl Drop for Serve {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

fn serve() -> Serve {
    let mut child = Command::new(BIN)
        .args([
            "serve",
            "--grpc-addr",
            "127.0.0.1:0",
            "--http-addr",
            "127.0.0.1:0",
            "--repository",
        ])
        .arg(repository())
        .stdout(Stdio::piped())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let mut lines = BufReader::new(child.stdout.take().unwrap()).lines();
    let (mut grpc, mut http) = (String::new(), String::new());
    while grpc.is_empty() || http.is_empty() {
        let line = lines
            .next()
            .expect("the server prints its addresses")
            .unwrap();
        if let Some(a) = line.strip_prefix("grpc listening on ") {
            grpc = a.to_string();
        }
        if let Some(a) = line.strip_prefix("http listening on ") {
            http = a.to_string();
        }
    }
    // Keep draining stdout so the child never blocks on a full pipe.
    std::thread::spawn(move || for _ in lines {});
    Serve { child, grpc, http }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn sigterm_drains_streams_and_exits_cleanly() {
    let mut server = serve();
    assert!(server.http.starts_with("127.0.0.1:"));
    let mut c = pb::gate_client::GateClient::connect(format!("http://{}", server.grpc))
        .await
        .unwrap();
    let mut s = open(&mut c, open_msg(MODEL, channels(), 175.0, 25))
        .await
        .unwrap();
    s.tx.send(frames(0, synthetic(0, 200))).await.unwrap();
    let first = s.next().await;
    assert_eq!(first.reason, pb::Reason::WarmUp as i32);
    let status = Command::new("kill")
        .args(["-TERM", &server.child.id().to_string()])
        .status()
        .unwrap();
    assert!(status.success());
    let mut last = None;
    while let Ok(Some(d)) = tokio::time::timeout(Duration::from_secs(20), s.rx.message())
        .await
        .unwrap()
    {
        last = Some(d);
    }
    let last = last.expect("a final decision");
    assert_eq!(
        (last.reason, last.assist),
        (pb::Reason::Draining as i32, false)
    );
    let started = Instant::now();
    loop {
        if let Some(code) = server.child.try_wait().unwrap() {
            assert!(code.success(), "exit status {code:?}");
            break;
        }
        assert!(
            started.elapsed() < Duration::from_secs(20),
            "the server did not exit after SIGTERM"
        );
        std::thread::sleep(Duration::from_millis(50));
    }
}

#[test]
fn missing_onnx_runtime_is_one_clear_error() {
    let out = Command::new(BIN)
        .args([
            "serve",
            "--grpc-addr",
            "127.0.0.1:0",
            "--http-addr",
            "127.0.0.1:0",
        ])
        .env("ORT_DYLIB_PATH", "/nonexistent/libonnxruntime.so.1.31.1")
        .output()
        .unwrap();
    assert!(!out.status.success());
    let stderr = String::from_utf8_lossy(&out.stderr);
    let errors: Vec<&str> = stderr.lines().filter(|l| l.starts_with("Error:")).collect();
    assert_eq!(errors.len(), 1, "{stderr}");
    assert!(
        errors[0].contains("cannot load ONNX Runtime from /nonexistent/libonnxruntime.so.1.31.1"),
        "{stderr}"
    );
}

#[test]
fn eval_prints_table_one_and_writes_json() {
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("test");
    let mut cfg = GenerateConfig::new(&data, 3, Split::Test);
    cfg.subjects = Some(2);
    cfg.duration_s = Some(3.0);
    generate_split(&cfg).unwrap();
    let json = dir.path().join("eval.json");
    let out = Command::new(BIN)
        .args(["eval", "--model", MODEL, "--data"])
        .arg(&data)
        .arg("--repository")
        .arg(repository())
        .arg("--json")
        .arg(&json)
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(
        stdout.contains("| method | acc | prec | rec | F1 | J | ECE | Brier | AUROC |"),
        "{stdout}"
    );
    assert!(stdout.contains(&format!("| {MODEL} v1 |")), "{stdout}");
    let report: serde_json::Value = serde_json::from_slice(&std::fs::read(&json).unwrap()).unwrap();
    let m = &report["models"][0];
    assert_eq!(m["model"], MODEL);
    assert_eq!(m["per_subject"].as_object().unwrap().len(), 2);
    let acc = m["summary"]["accuracy"]["mean"].as_f64().unwrap();
    assert!((0.0..=1.0).contains(&acc));
    assert!(m["per_activity"].as_object().unwrap().contains_key("walk"));

    // An unknown model is an error naming it.
    let out = Command::new(BIN)
        .args(["eval", "--model", "nope", "--data"])
        .arg(&data)
        .arg("--repository")
        .arg(repository())
        .output()
        .unwrap();
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("no model \"nope\""));
}
