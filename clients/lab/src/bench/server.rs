//! The servers under test as child processes (`exogate serve`, the Python peer, the transport floor): started, read, measured (CPU from `/proc`), stopped.

use super::*;

/// The routing of the shadowed sweep: the gait ensemble gates (incremental), the other three
/// architectures shadow it full-window at coarser hops.
pub(super) const BENCH_ROUTING: &str = r#"
[groups.bench-shadows]
primaries = [{ model = "ensemble-gait-phase" }]
shadows = [
    { model = "ensemble-synthetic", hop = 175 },
    { model = "ae-lof", hop = 25 },
    { model = "gan", hop = 25 },
]
"#;

/// A server under test: a child process that printed `grpc listening on ADDR`.
pub(super) struct ServerProc {
    pub(super) child: Child,
    pub(super) addr: String,
    /// The HTTP address, for servers that print one (exogate; not the peer).
    pub(super) http: Option<String>,
}

impl Drop for ServerProc {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

impl ServerProc {
    /// Starts `cmd` and waits for its `grpc listening on ADDR` line (and, with `http`, the
    /// `http listening on ADDR` line exogate prints next; the peer prints none).
    pub(super) fn spawn(cmd: Command) -> anyhow::Result<Self> {
        Self::spawn_with(cmd, false)
    }

    pub(super) fn spawn_exogate(cmd: Command) -> anyhow::Result<Self> {
        Self::spawn_with(cmd, true)
    }

    pub(super) fn spawn_with(mut cmd: Command, http: bool) -> anyhow::Result<Self> {
        let mut child = cmd
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .context("cannot start the server under test")?;
        let stdout = child.stdout.take().context("no stdout")?;
        // The child's stderr is drained (a full pipe would stall it); its last lines explain a
        // failed start.
        let stderr = child.stderr.take().context("no stderr")?;
        let drain = std::thread::spawn(move || {
            let mut tail = std::collections::VecDeque::new();
            for line in BufReader::new(stderr).lines().map_while(Result::ok) {
                if tail.len() == 20 {
                    tail.pop_front();
                }
                tail.push_back(line);
            }
            Vec::from(tail).join("\n")
        });
        let mut lines = BufReader::new(stdout).lines();
        let deadline = Instant::now() + Duration::from_secs(120);
        let addr = loop {
            let Some(line) = lines.next() else {
                // Exited: its stderr is at end of file, so the drain returns what it said.
                let _ = child.wait();
                let said = drain.join().unwrap_or_default();
                bail!("the server under test exited before listening: {cmd:?}\n{said}");
            };
            let line = line?;
            if let Some(a) = line.strip_prefix("grpc listening on ") {
                break a.trim().to_string();
            }
            if Instant::now() > deadline {
                bail!("the server under test did not start within 120 s");
            }
        };
        let http = if http {
            match lines.next() {
                Some(Ok(line)) => line
                    .strip_prefix("http listening on ")
                    .map(|a| a.trim().to_string()),
                _ => None,
            }
        } else {
            None
        };
        std::thread::spawn(move || for _ in lines {});
        Ok(Self { child, addr, http })
    }

    /// (user+system CPU seconds, RSS MB) from /proc.
    pub(super) fn usage(&self) -> (f64, f64) {
        let pid = self.child.id();
        let cpu = cpu_seconds(&format!("/proc/{pid}/stat"));
        let rss = std::fs::read_to_string(format!("/proc/{pid}/status"))
            .ok()
            .and_then(|s| {
                let line = s.lines().find(|l| l.starts_with("VmRSS:"))?.to_string();
                let kb: f64 = line.split_whitespace().nth(1)?.parse().ok()?;
                Some(kb / 1024.0)
            })
            .unwrap_or(f64::NAN);
        (cpu, rss)
    }
}

/// This process's `stat`: the load generator's (and the in-process ceiling's) CPU.
pub(super) const SELF_STAT: &str = "/proc/self/stat";

/// User + system CPU seconds of a process, from its `/proc/<pid>/stat` (NaN if unreadable).
pub(super) fn cpu_seconds(stat: &str) -> f64 {
    let ticks = 100.0; // USER_HZ on Linux
    std::fs::read_to_string(stat)
        .ok()
        .and_then(|s| {
            let rest = s.rsplit_once(')')?.1.to_string();
            let f: Vec<&str> = rest.split_whitespace().collect();
            let u: f64 = f.get(11)?.parse().ok()?;
            let k: f64 = f.get(12)?.parse().ok()?;
            Some((u + k) / ticks)
        })
        .unwrap_or(f64::NAN)
}

pub(super) fn exogate_proc(
    exe: &Path,
    cfg: &BenchConfig,
    incremental: bool,
) -> anyhow::Result<ServerProc> {
    exogate_proc_with(exe, cfg, incremental, None)
}

pub(super) fn exogate_proc_with(
    exe: &Path,
    cfg: &BenchConfig,
    incremental: bool,
    routing: Option<&Path>,
) -> anyhow::Result<ServerProc> {
    let mut cmd = Command::new(exe);
    cmd.arg("serve");
    if let Some(r) = routing {
        cmd.arg("--routing").arg(r);
    }
    cmd.args([
        "--grpc-addr",
        "127.0.0.1:0",
        "--http-addr",
        "127.0.0.1:0",
        "--deadline-ms",
        "50",
    ])
    .arg("--repository")
    .arg(&cfg.repository)
    .arg("--intra-threads")
    .arg(cfg.intra_threads.to_string())
    .env("RUST_LOG", "warn");
    if !incremental {
        cmd.arg("--full-window");
    }
    cmd.args(&cfg.server_args);
    // No Zenoh session: the bench measures the gate path (telemetry publishing is measured by the
    // observability tests).
    cmd.arg("--no-zenoh");
    ServerProc::spawn_exogate(cmd)
}

/// The peer needs the venv's grpcio and the Python client's generated stubs: checked before
/// the run, not found after the exogate sweeps.
pub(super) fn check_peer(cfg: &BenchConfig) -> anyhow::Result<()> {
    let out = Command::new(&cfg.python)
        .args([
            "-c",
            "import grpc, onnxruntime, numpy; from exogate_client._pb.exogate.v1 import gate_pb2",
        ])
        .output()
        .with_context(|| format!("cannot run {}", cfg.python.display()))?;
    if !out.status.success() {
        bail!(
            "the Python peer cannot start with {}: {}\ninstall the Python client (its stubs) into \
             the venv: {} -m pip install --no-build-isolation -e clients/python, or pass --skip-peer",
            cfg.python.display(),
            String::from_utf8_lossy(&out.stderr).trim(),
            cfg.python.display()
        );
    }
    Ok(())
}

/// The `exogate` binary of this build: cargo puts every binary of the workspace in one directory.
pub fn server_beside_this_binary() -> anyhow::Result<PathBuf> {
    let me = std::env::current_exe().context("cannot locate this binary")?;
    let exe = me.with_file_name("exogate");
    anyhow::ensure!(
        exe.is_file(),
        "no exogate server beside {} (build it: cargo build --release -p exogate), or pass --server-exe",
        me.display()
    );
    Ok(exe)
}

/// The gait ensemble: every sweep's primary.
pub(super) const BENCH_MODEL: &str = "ensemble-gait-phase";

/// The transport floor's sweeps ([`crate::floor`], its two shapes).
pub(super) const FLOOR_DIRECT: &str = "floor-direct";

pub(super) const FLOOR_TASK: &str = "floor-task";

pub(super) fn is_floor(server: &str) -> bool {
    server == FLOOR_DIRECT || server == FLOOR_TASK
}
