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

/// `serve` on loopback, any free ports.
const SERVE: [&str; 5] = [
    "serve",
    "--grpc-addr",
    "127.0.0.1:0",
    "--http-addr",
    "127.0.0.1:0",
];

struct Serve {
    child: Child,
    grpc: String,
    http: String,
    /// What the server logged (stderr), when asked for.
    log: Option<std::sync::Arc<std::sync::Mutex<Vec<String>>>>,
}

impl Drop for Serve {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

fn serve() -> Serve {
    serve_with(&[], false)
}

/// The server with `extra` flags; with `log`, its stderr is kept.
fn serve_with(extra: &[&str], log: bool) -> Serve {
    serve_under(&[], extra, log)
}

/// [`serve_with`] run by `wrap` (a command that execs the server, as `prlimit ... --`).
fn serve_under(wrap: &[&str], extra: &[&str], log: bool) -> Serve {
    let mut cmd = match wrap.split_first() {
        Some((first, rest)) => {
            let mut c = Command::new(first);
            c.args(rest).arg(BIN);
            c
        }
        None => Command::new(BIN),
    };
    let mut child = cmd
        .args(SERVE)
        .args(["--no-zenoh", "--repository"])
        .arg(repository())
        .args(extra)
        .stdout(Stdio::piped())
        .stderr(if log { Stdio::piped() } else { Stdio::null() })
        .spawn()
        .unwrap();
    let log = log.then(|| {
        let lines = std::sync::Arc::new(std::sync::Mutex::new(Vec::new()));
        let into = lines.clone();
        let stderr = BufReader::new(child.stderr.take().unwrap());
        std::thread::spawn(move || {
            for l in stderr.lines().map_while(Result::ok) {
                into.lock().unwrap().push(l);
            }
        });
        lines
    });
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
    Serve {
        child,
        grpc,
        http,
        log,
    }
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
fn bad_numbers_on_the_command_line_are_one_clear_error_not_a_panic() {
    for (flag, value) in [
        ("--deadline-ms", "-5"),
        ("--deadline-ms", "inf"),
        ("--shadow-budget-ms", "nan"),
        ("--drain-s", "-1"),
        ("--drain-s", "inf"),
        ("--watch-interval-s", "1e300"),
        ("--idle-timeout-s", "-1"),
        ("--deadline-ceiling-samples", "0"),
        ("--max-streams", "0"),
    ] {
        let out = Command::new(BIN)
            .args(SERVE)
            .args(["--no-zenoh", &format!("{flag}={value}")])
            .output()
            .unwrap();
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(1), "{flag} {value}: {stderr}");
        assert!(!stderr.contains("panicked"), "{flag} {value}: {stderr}");
        let errors: Vec<&str> = stderr.lines().filter(|l| l.starts_with("Error:")).collect();
        assert_eq!(errors.len(), 1, "{flag} {value}: {stderr}");
        assert!(errors[0].contains(flag), "{flag} {value}: {stderr}");
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn refusals_are_logged_at_most_once_a_second_and_all_counted() {
    let server = serve_with(&["--max-streams", "1"], true);
    let mut c = pb::gate_client::GateClient::connect(format!("http://{}", server.grpc))
        .await
        .unwrap();
    let mut held = open(&mut c, open_msg(MODEL, channels(), 175.0, 25))
        .await
        .unwrap();
    held.tx.send(frames(0, synthetic(0, 175))).await.unwrap();
    held.next().await;
    let t0 = Instant::now();
    let mut refused = 0u32;
    while refused < 300 && t0.elapsed() < Duration::from_secs(20) {
        let st = open(&mut c, open_msg(MODEL, channels(), 175.0, 25))
            .await
            .unwrap_err();
        assert_eq!(st.code(), tonic::Code::ResourceExhausted, "{st:?}");
        refused += 1;
    }
    let took = t0.elapsed();
    let counted = http_get(server.http.parse().unwrap(), "/metrics").await.1;
    let counted: f64 = counted
        .lines()
        .find(|l| l.starts_with("exogate_limit_refusals_total{limit=\"streams\"}"))
        .and_then(|l| l.rsplit(' ').next()?.parse().ok())
        .unwrap_or(0.0);
    assert_eq!(counted, f64::from(refused), "every refusal is counted");
    std::thread::sleep(Duration::from_millis(200));
    let log = server.log.as_ref().unwrap().lock().unwrap().clone();
    let lines = log.iter().filter(|l| l.contains("stream refused")).count();
    eprintln!("figure: {refused} refusals in {took:?}: {lines} log lines");
    let most = took.as_secs() as usize + 2;
    assert!(
        (1..=most).contains(&lines),
        "{lines} log lines for {refused} refusals in {took:?}: {log:#?}"
    );
    // A second later, the next refusal's line says how many were held back since the last.
    tokio::time::sleep(Duration::from_millis(1100)).await;
    let st = open(&mut c, open_msg(MODEL, channels(), 175.0, 25))
        .await
        .unwrap_err();
    assert_eq!(st.code(), tonic::Code::ResourceExhausted);
    let held_back = format!("held_back={}", refused as usize - lines);
    let mut found = false;
    for _ in 0..50 {
        let log = server.log.as_ref().unwrap().lock().unwrap().clone();
        found = log
            .iter()
            .any(|l| l.contains("stream refused") && l.contains(&held_back));
        if found {
            break;
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    assert!(found, "no line with {held_back}");
}

/// CPU seconds `pid` has used (user + system).
fn cpu_s(pid: u32) -> f64 {
    let stat = std::fs::read_to_string(format!("/proc/{pid}/stat")).unwrap();
    // Fields after the command's closing parenthesis: state is field 3; utime, stime 14, 15.
    let after = &stat[stat.rfind(')').unwrap() + 2..];
    let f: Vec<&str> = after.split_whitespace().collect();
    let ticks: f64 = f[11].parse::<f64>().unwrap() + f[12].parse::<f64>().unwrap();
    ticks / 100.0
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn accepting_with_no_descriptors_left_backs_off_and_recovers() {
    // Descriptors for what the server opens at start (its models, runtime, sockets) and 16 more.
    let probe = serve_with(&[], false);
    let used = std::fs::read_dir(format!("/proc/{}/fd", probe.child.id()))
        .unwrap()
        .count();
    drop(probe);
    let limit = format!("--nofile={0}:{0}", used + 16);
    let server = serve_under(&["prlimit", &limit, "--"], &[], true);
    let pid = server.child.id();
    // More connections than descriptors: the server's accept fails (EMFILE) while they stay.
    let mut held = Vec::new();
    for _ in 0..64 {
        if let Ok(c) = std::net::TcpStream::connect(&server.grpc) {
            held.push(c);
        }
    }
    std::thread::sleep(Duration::from_millis(300));
    let cpu0 = cpu_s(pid);
    std::thread::sleep(Duration::from_secs(2));
    let spent = cpu_s(pid) - cpu0;
    eprintln!("figure: out of descriptors, the server used {spent:.2} s of CPU in 2 s");
    assert!(
        spent < 0.5,
        "the accept loop spins: {spent:.2} s of CPU in 2 s"
    );
    let log = server.log.as_ref().unwrap().lock().unwrap().clone();
    assert!(
        log.iter()
            .any(|l| l.contains("accepting a connection failed")),
        "the descriptors never ran out: {log:#?}"
    );
    // Once descriptors are free again, devices get in.
    drop(held);
    let t0 = Instant::now();
    loop {
        if let Ok(mut c) =
            pb::gate_client::GateClient::connect(format!("http://{}", server.grpc)).await
            && let Ok(mut s) = open(&mut c, open_msg(MODEL, channels(), 175.0, 25)).await
        {
            s.tx.send(frames(0, synthetic(0, 175))).await.unwrap();
            assert_eq!(s.next().await.seq, 174);
            break;
        }
        assert!(
            t0.elapsed() < Duration::from_secs(20),
            "the server did not recover"
        );
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
}

#[test]
fn missing_onnx_runtime_is_one_clear_error() {
    let out = Command::new(BIN)
        .args(SERVE)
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
