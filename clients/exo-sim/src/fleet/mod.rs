//! `exo-sim fleet`: N virtual exoskeletons against a gate server, each a generated subject
//! streaming a continuous session (the outdoor course, or mixed ID/OOD movement) or a replayed
//! dataset trial, through the real client library (`exogate-client`: watchdog, reconnection).
//!
//! Every decision is recorded against the ground truth of its window's last sample and the run is
//! reported in the layout of the paper's online evaluation (Tables II and III of `METHOD.md`),
//! with the gate library's own metric functions, plus latency, deadline misses and, with faults,
//! how the faulty windows were answered. [`run`] is the library entry point (the `exo-sim fleet`
//! command and `exogate-lab demo` both call it); it returns the [`FleetReport`] including every
//! recorded decision.
//!
//! Pacing: realtime (a tokio interval per device, frames of a few samples, the sample counter
//! following the wall clock) or max-speed (as fast as the server answers, at most
//! `max_in_flight` windows pushed past the last decided one, plus a whole window while the
//! server refills its buffer after a fault). Every run is bounded by its
//! duration and every wait by a timeout.

mod cli;
mod groups;
mod report;
mod source;
mod view;

use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use anyhow::{Context, bail};
use exogate_client::{ClientConfig, Decision, GateClient, Reason, Route, Stats};
use exogate_gate::sync::lock;
use tokio::sync::Notify;
use tokio_util::sync::CancellationToken;

use crate::faults::StreamFault;
use crate::session::{CHANNELS, Sample};
pub use cli::{FleetArgs, main, profile_curve, write_json};
pub use groups::{ACTIVITY_GROUPS, Group, group_of};
pub use report::{
    AbReport, FaultKindReport, FleetReport, GroupReport, LatencyReport, ModelReport, Record,
    SetReport, Summary, Verdict, render, verdict,
};
use source::{Source, TruthLog};

/// Default model of the fleet.
pub const DEFAULT_MODEL: &str = "ensemble-gait-phase";
/// Samples per window (1 s at 175 Hz, every bundled model's window).
pub const WINDOW: u64 = 175;
/// Most samples the client coalesces into one message.
const MAX_MESSAGE_SAMPLES: usize = 256;
/// Most seconds of each device's samples generated before the run
/// ([`FleetConfig::pregenerate_mib`]).
pub const PREGENERATE_MAX_S: f64 = 60.0;
/// Half-width of a transition region, s (a labelled ID/OOD change +- 0.5 s).
pub const TRANSITION_HALF_S: f64 = 0.5;

/// How the devices pace their samples.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Pacing {
    /// At the device rate (a tokio interval; the sample counter follows the wall clock).
    Realtime,
    /// As fast as the server answers: at most `max_in_flight` windows (`hop` samples each) past
    /// the last decided sample, plus a whole window while the server (re)fills its buffer (at the
    /// start and after a fault, when it decides nothing for a window).
    MaxSpeed { max_in_flight: u64 },
}

/// Whether and how the live terminal view is drawn.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum View {
    Off,
    /// Redraw a few times a second, with these header lines above the table.
    Live {
        header: Vec<String>,
    },
}

/// Everything a fleet run needs.
#[derive(Debug, Clone, PartialEq)]
pub struct FleetConfig {
    /// The gate servers (boxes), each `http://127.0.0.1:50051` or a bare `host:port` (which gets
    /// `http://`, or `https://` with TLS). Every device's client is given the whole list: it
    /// streams to its home box (a rendezvous hash of its device id, `exogate_client::home_index`)
    /// and fails over to the next on a lost stream (see `exogate_client`). One entry: one box.
    pub servers: Vec<String>,
    pub devices: usize,
    /// How many device numbers come before this fleet's first: its devices are
    /// `device_id(first_device)`, ... (0: `exo-001`, ...). Simulators run side by side against
    /// the same servers need ids of their own (a second stream under a streaming device id is
    /// refused until the first has been silent for the server's supersede grace).
    pub first_device: usize,
    /// Wall-clock length of the run.
    pub duration: Duration,
    /// Models, assigned to the devices round-robin.
    pub models: Vec<String>,
    pub rate_hz: f64,
    pub hop: u32,
    /// Generated devices run the outdoor course (otherwise a mixed ID/OOD session).
    pub course: bool,
    pub pacing: Pacing,
    /// Replay the trials of this exo-data dataset instead of generating (device i plays trial
    /// i mod trials, once).
    pub replay: Option<PathBuf>,
    /// Inject the generator's sensor faults into every other device.
    pub faults: bool,
    pub seed: u64,
    /// Samples per frame.
    pub frame_samples: usize,
    /// The client's watchdog deadline (None: one control period, the client's default).
    pub deadline: Option<Duration>,
    pub view: View,
    /// TLS to the server (the endpoint becomes `https://`), with each device's identity for mTLS.
    pub tls: Option<FleetTls>,
    /// Per-device tokens (a server with `--device-tokens`): `DIR/<device-id>.token` per device,
    /// its content trimmed. Every file is read before any device connects.
    pub device_token_dir: Option<PathBuf>,
    /// The gate's hold in seconds (the servers' `--hold-s`, else the bundle's `decision.hold_s`),
    /// for the failover check of a run on several boxes: an assist on a failover stream counts
    /// as premature when less than this much stream time has passed since its in-distribution
    /// run began (see `report::failover`). `None`: only the order of the reasons is checked.
    pub hold_s: Option<f64>,
    /// Memory for samples generated before the run (MiB, all devices together; 0: none). The
    /// generator costs ~18 us a sample on one core (AMD EPYC), as much as the client: generated
    /// during the run it competes with the clients (and, on one box, the server) for the cores
    /// and the simulator measures itself. Pregenerated on every core before any device
    /// connects, each device's first `budget / devices` samples (up to the run's length and at
    /// most [`PREGENERATE_MAX_S`]) are sent from memory, the rest generated as it goes; the
    /// samples are the same either way.
    pub pregenerate_mib: usize,
    /// The torque profile every device opens (`Open.profile`; "": no controller).
    pub profile: String,
    /// That profile's curve, read from the profile directory, for the torque error against the
    /// truth (`None`: the report gives the OOD impulse and the phase error only).
    pub profile_curve: Option<std::sync::Arc<exogate_control::TorqueProfile>>,
}

/// The id of device `i` (0-based) of a fleet: `exo-001`, `exo-002`, ...
pub fn device_id(i: usize) -> String {
    format!("exo-{:03}", i + 1)
}

/// Each device's token from `dir/<id>.token` (the file's content, trimmed), in the order of
/// `ids`. A missing, unreadable or empty file fails, naming it.
fn read_device_tokens<'a>(
    dir: &std::path::Path,
    ids: impl Iterator<Item = &'a str>,
) -> anyhow::Result<Vec<String>> {
    ids.map(|id| {
        let path = dir.join(format!("{id}.token"));
        let text = std::fs::read_to_string(&path).with_context(|| {
            format!(
                "device {id}: cannot read its device token file {}",
                path.display()
            )
        })?;
        let token = text.trim();
        if token.is_empty() {
            bail!(
                "device {id}: the device token file {} is empty",
                path.display()
            );
        }
        Ok(token.to_string())
    })
    .collect()
}

/// TLS of a fleet: the CA that signed the server's certificate, and where each device's
/// certificate comes from (a server with `--tls-client-ca` checks that it names the device id).
#[derive(Debug, Clone, PartialEq)]
pub struct FleetTls {
    pub ca: PathBuf,
    /// Name to check in the server's certificate (default: the host of `server`).
    pub domain: Option<String>,
    pub identity: FleetIdentity,
}

#[derive(Debug, Clone, PartialEq)]
pub enum FleetIdentity {
    /// Server authentication only.
    None,
    /// One certificate and key for every device (its names must cover every device id).
    Shared { cert: PathBuf, key: PathBuf },
    /// `DIR/<device-id>.pem` and `DIR/<device-id>.key` per device.
    PerDevice(PathBuf),
}

impl FleetTls {
    /// The client TLS settings of each device in `ids`, in order. Every file is read now (the CA
    /// and a shared identity once), so a missing one fails the run before any device connects.
    fn clients<'a>(
        &self,
        ids: impl Iterator<Item = &'a str>,
    ) -> anyhow::Result<Vec<exogate_client::ClientTls>> {
        let read = |p: &std::path::Path| {
            std::fs::read(p).with_context(|| format!("cannot read {}", p.display()))
        };
        let ca_pem = read(&self.ca)?;
        let shared = match &self.identity {
            FleetIdentity::Shared { cert, key } => Some((read(cert)?, read(key)?)),
            FleetIdentity::None | FleetIdentity::PerDevice(_) => None,
        };
        ids.map(|id| {
            let identity = match &self.identity {
                FleetIdentity::None => None,
                FleetIdentity::Shared { .. } => shared.clone(),
                FleetIdentity::PerDevice(dir) => Some((
                    read(&dir.join(format!("{id}.pem")))?,
                    read(&dir.join(format!("{id}.key")))?,
                )),
            };
            Ok(exogate_client::ClientTls {
                ca_pem: ca_pem.clone(),
                identity,
                domain: self.domain.clone(),
            })
        })
        .collect()
    }
}

impl FleetConfig {
    /// One box. Defaults: 175 Hz, hop 10, mixed session, realtime, frames of 5 samples, no view.
    pub fn new(server: impl Into<String>, devices: usize, duration: Duration) -> Self {
        Self::fleet([server.into()], devices, duration)
    }

    /// Several boxes (see [`FleetConfig::servers`]), with the defaults of [`FleetConfig::new`].
    pub fn fleet<I, S>(servers: I, devices: usize, duration: Duration) -> Self
    where
        I: IntoIterator<Item = S>,
        S: Into<String>,
    {
        Self {
            servers: servers.into_iter().map(Into::into).collect(),
            devices,
            first_device: 0,
            duration,
            models: vec![DEFAULT_MODEL.to_string()],
            rate_hz: crate::RATE_HZ,
            hop: 10,
            course: false,
            pacing: Pacing::Realtime,
            replay: None,
            faults: false,
            seed: 42,
            frame_samples: 5,
            deadline: None,
            view: View::Off,
            tls: None,
            device_token_dir: None,
            hold_s: None,
            pregenerate_mib: 256,
            profile: String::new(),
            profile_curve: None,
        }
    }

    /// Device `i`'s box order over [`FleetConfig::endpoints`] (the client's rendezvous order,
    /// `exogate_client::rendezvous_order`): its home box first, then the boxes it fails over to.
    pub fn server_order(&self, i: usize) -> Vec<String> {
        let endpoints = self.endpoints();
        exogate_client::rendezvous_order(&self.device_id(i), &endpoints)
            .into_iter()
            .map(|k| endpoints[k].clone())
            .collect()
    }

    /// The id of this fleet's device `i` (0-based).
    pub fn device_id(&self, i: usize) -> String {
        device_id(self.first_device + i)
    }

    /// Whether the fleet spans several boxes (the report then adds the failover figures).
    pub fn multibox(&self) -> bool {
        self.servers.len() > 1
    }

    /// The servers with their scheme: `https://` with TLS, else `http://` (a bare `host:port`
    /// gets it), in the order given.
    pub fn endpoints(&self) -> Vec<String> {
        self.servers
            .iter()
            .map(|s| {
                let s = s.trim();
                if s.contains("://") {
                    s.to_string()
                } else if self.tls.is_some() {
                    format!("https://{s}")
                } else {
                    format!("http://{s}")
                }
            })
            .collect()
    }

    fn validate(&self) -> anyhow::Result<()> {
        if self.servers.is_empty() || self.servers.iter().any(|s| s.trim().is_empty()) {
            bail!("--server must name at least one gate server (host:port[,host:port...])");
        }
        let mut keys = std::collections::HashSet::new();
        for s in &self.servers {
            if !keys.insert(exogate_client::endpoint_key(s)) {
                bail!("--server names {s} twice");
            }
        }
        if let Some(h) = self.hold_s
            && !(h.is_finite() && h >= 0.0)
        {
            bail!("--hold-s must be a non-negative number of seconds");
        }
        if self.devices == 0 {
            bail!("--devices must be at least 1");
        }
        if self.models.is_empty() || self.models.iter().any(|m| m.trim().is_empty()) {
            bail!("--model must name a model");
        }
        if !(self.rate_hz.is_finite() && self.rate_hz > 0.0) {
            bail!("--rate must be a positive number of Hz");
        }
        if self.hop == 0 {
            bail!("--hop must be at least 1");
        }
        if self.frame_samples == 0 {
            bail!("frames must hold at least one sample");
        }
        if self.duration.is_zero() {
            bail!("--duration must be positive");
        }
        if let Pacing::MaxSpeed { max_in_flight } = self.pacing
            && max_in_flight == 0
        {
            bail!("--max-in-flight must be at least 1 window");
        }
        Ok(())
    }
}

/// What the live view shows of a device.
#[derive(Debug, Clone, Default)]
pub(crate) struct Live {
    pub id: String,
    pub model: String,
    pub subject: String,
    pub activity: String,
    pub truth_ood: bool,
    pub pushed: u64,
    pub decisions: u64,
    pub filtered: Option<f64>,
    pub threshold: f64,
    pub reason: Option<Reason>,
    pub done: bool,
    pub error: Option<String>,
}

/// State shared by a device's pusher, its recorder and the view.
#[derive(Debug, Default)]
pub(crate) struct DeviceShared {
    pub live: Mutex<Live>,
    pub client: Mutex<Option<GateClient>>,
    /// One past the seq of the last server decision (0: none yet).
    decided: AtomicU64,
    /// The server's window buffer is (re)filling: no decision yet, the last one was a sensor
    /// fault or invalid input (the buffer restarts), or the stream was lost or reopened.
    refill: AtomicBool,
    /// A stream (re)opened since the pusher last looked: what was pushed before it was
    /// discarded or decided on the old stream, so the in-flight bound counts from here.
    reopened: AtomicBool,
    notify: Notify,
}

/// One device's run, for the report.
#[derive(Debug)]
pub(crate) struct DeviceRun {
    pub id: String,
    pub model: String,
    pub subject: String,
    pub source: String,
    pub decisions: Vec<Decision>,
    /// `(first seq, samples, pushed at)` of every frame.
    pub pushes: Vec<(u64, u32, Instant)>,
    pub truth: TruthLog,
    pub faults: Vec<StreamFault>,
    pub stats: Stats,
    /// The servers the client used, in order, and its fail-overs.
    pub route: Route,
    /// When the fleet started (the zero of the report's times).
    pub started: Instant,
    pub lagged: u64,
    pub push_errors: u64,
    pub error: Option<String>,
}

/// Runs the fleet until `cfg.duration` has passed or `stop` fires, and reports.
pub async fn run(cfg: &FleetConfig, stop: CancellationToken) -> anyhow::Result<FleetReport> {
    cfg.validate()?;
    let dataset = match &cfg.replay {
        Some(dir) => Some(source::open_dataset(dir)?),
        None => None,
    };
    let horizon_s = match cfg.pacing {
        Pacing::Realtime => cfg.duration.as_secs_f64() + 10.0,
        Pacing::MaxSpeed { .. } => (cfg.duration.as_secs_f64() * 60.0).clamp(60.0, 7200.0),
    };
    let mut sources = Vec::with_capacity(cfg.devices);
    let mut nth_faulty = 0;
    for i in 0..cfg.devices {
        let id = cfg.device_id(i);
        let mut src = match &dataset {
            Some(ds) => source::replay(ds, i, cfg.rate_hz)?,
            None => {
                let prefix = if cfg.course { "c" } else { "m" };
                let kind = if cfg.course {
                    source::Kind::Course
                } else {
                    source::Kind::Mixed
                };
                source::generated(
                    &format!("{prefix}{:02}", i + 1),
                    cfg.seed,
                    kind,
                    cfg.rate_hz,
                )
            }
        };
        if cfg.faults && (i % 2 == 1 || cfg.devices == 1) {
            let f = source::fault_schedule(cfg.seed, &id, nth_faulty, cfg.rate_hz, horizon_s);
            nth_faulty += 1;
            src = source::with_faults(src, f);
        }
        sources.push((id, src));
    }
    // Up to the budget, the run's samples are generated now, on every core.
    let need = match cfg.pacing {
        // The sample counter follows the wall clock from t0.
        Pacing::Realtime => (cfg.duration.as_secs_f64() * cfg.rate_hz).ceil() as usize + 2,
        // At least that many (faster than realtime); the rest is generated as it goes.
        Pacing::MaxSpeed { .. } => (cfg.duration.as_secs_f64() * cfg.rate_hz).ceil() as usize,
    };
    let per_device =
        (cfg.pregenerate_mib << 20) / std::mem::size_of::<Sample>() / cfg.devices.max(1);
    // At most a minute each: the start waits for it (~18 us a sample on one core); a longer
    // run (the demo runs until Ctrl-C) generates the rest as it goes.
    let minute = (PREGENERATE_MAX_S * cfg.rate_hz) as usize;
    let sources = source::pregenerate(sources, need.min(per_device).min(minute)).await?;
    // Every device's TLS material is read before any device connects.
    let tls: Vec<Option<exogate_client::ClientTls>> = match &cfg.tls {
        Some(t) => t
            .clients(sources.iter().map(|(id, _)| id.as_str()))?
            .into_iter()
            .map(Some)
            .collect(),
        None => vec![None; sources.len()],
    };
    // So is every device's token.
    let tokens: Vec<Option<String>> = match &cfg.device_token_dir {
        Some(dir) => read_device_tokens(dir, sources.iter().map(|(id, _)| id.as_str()))?
            .into_iter()
            .map(Some)
            .collect(),
        None => vec![None; sources.len()],
    };
    let shared: Arc<Vec<Arc<DeviceShared>>> = Arc::new(
        sources
            .iter()
            .enumerate()
            .map(|(i, (id, src))| {
                let d = DeviceShared::default();
                *lock(&d.live) = Live {
                    id: id.clone(),
                    model: cfg.models[i % cfg.models.len()].clone(),
                    subject: src.subject.clone(),
                    ..Live::default()
                };
                Arc::new(d)
            })
            .collect(),
    );
    let t0 = Instant::now();
    let finished = Arc::new(AtomicBool::new(false));
    let view = match &cfg.view {
        View::Live { header } => Some(tokio::spawn(view::run(
            shared.clone(),
            header.clone(),
            t0,
            cfg.duration,
            finished.clone(),
        ))),
        View::Off => None,
    };
    let mut tasks = Vec::with_capacity(cfg.devices);
    for (i, (((id, src), tls), token)) in sources.into_iter().zip(tls).zip(tokens).enumerate() {
        let model = cfg.models[i % cfg.models.len()].clone();
        let phase = frame_phase(i, cfg);
        let cfg = cfg.clone();
        let sh = shared[i].clone();
        let stop = stop.clone();
        tasks.push(tokio::spawn(async move {
            device(id, model, src, tls, token, cfg, sh, stop, t0, phase).await
        }));
    }
    let mut runs = Vec::with_capacity(tasks.len());
    for t in tasks {
        runs.push(t.await.context("a device task panicked")?);
    }
    let elapsed = t0.elapsed();
    finished.store(true, Ordering::Release);
    if let Some(v) = view {
        let _ = v.await;
    }
    let refused: Vec<&DeviceRun> = runs.iter().filter(|r| r.error.is_some()).collect();
    if !refused.is_empty() && refused.len() == runs.len() {
        bail!(
            "no device could stream: {}",
            refused[0].error.as_deref().unwrap_or("?")
        );
    }
    Ok(report::build(cfg, runs, elapsed))
}

/// Device `i`'s phase of the frame period (realtime pacing): the fleet's devices spread evenly
/// over one period.
fn frame_phase(i: usize, cfg: &FleetConfig) -> Duration {
    let period = cfg.frame_samples as f64 / cfg.rate_hz;
    Duration::from_secs_f64(period * i as f64 / cfg.devices.max(1) as f64)
}

/// Connects, streams, records; returns what happened.
#[allow(clippy::too_many_arguments)]
async fn device(
    id: String,
    model: String,
    src: Source,
    tls: Option<exogate_client::ClientTls>,
    token: Option<String>,
    cfg: FleetConfig,
    shared: Arc<DeviceShared>,
    stop: CancellationToken,
    t0: Instant,
    phase: Duration,
) -> DeviceRun {
    let channels: Vec<String> = exo_data::exoboot_channels()
        .into_iter()
        .map(|c| c.name)
        .collect();
    let mut ccfg = ClientConfig::fleet(
        cfg.endpoints(),
        id.clone(),
        model.clone(),
        channels,
        cfg.rate_hz,
    );
    ccfg.hop = cfg.hop;
    ccfg.profile = cfg.profile.clone();
    ccfg.deadline = cfg.deadline;
    ccfg.decision_buffer = 1 << 14;
    ccfg.queue_capacity = 4096;
    ccfg.max_frame_samples = MAX_MESSAGE_SAMPLES;
    ccfg.tls = tls;
    if let Some(t) = token {
        ccfg = ccfg.device_token(t);
    }
    let Source {
        samples,
        truth,
        faults,
        subject,
        description,
    } = src;
    let mut out = DeviceRun {
        id: id.clone(),
        model,
        subject,
        source: description,
        decisions: Vec::new(),
        pushes: Vec::new(),
        truth: TruthLog::default(),
        faults,
        stats: Stats::default(),
        route: Route::default(),
        started: t0,
        lagged: 0,
        push_errors: 0,
        error: None,
    };
    let client = match GateClient::spawn(ccfg) {
        Ok(c) => c,
        Err(e) => {
            out.error = Some(format!("{id}: {e}"));
            lock(&shared.live).error = out.error.clone();
            return out;
        }
    };
    *lock(&shared.client) = Some(client.clone());
    // Subscribe before anything is sent: no decision is missed.
    let mut rx = client.decisions();
    let sh = shared.clone();
    let recorder = tokio::spawn(async move {
        let mut got = Vec::new();
        while let Some(d) = rx.recv().await {
            if !d.reason.is_local() {
                sh.decided.fetch_max(d.seq + 1, Ordering::AcqRel);
                let restart = matches!(d.reason, Reason::SensorFault | Reason::InvalidInput);
                sh.refill.store(restart, Ordering::Release);
                let mut l = lock(&sh.live);
                l.decisions += 1;
                l.filtered = d.filtered_score;
                l.threshold = d.threshold;
                l.reason = Some(d.reason);
                drop(l);
                sh.notify.notify_one();
            } else if matches!(d.reason, Reason::Connecting | Reason::Disconnected) {
                // Lost, or a fresh stream (on this box or the next): its buffer starts empty.
                sh.refill.store(true, Ordering::Release);
                if d.reason == Reason::Connecting {
                    sh.reopened.store(true, Ordering::Release);
                }
                sh.notify.notify_one();
            }
            got.push(d);
        }
        (got, rx.lagged())
    });
    let opened = tokio::select! {
        r = tokio::time::timeout(Duration::from_secs(15), client.ready()) => r,
        () = stop.cancelled() => Ok(Err(exogate_client::ClientError::Closed)),
    };
    match opened {
        Ok(Ok(())) => {
            let (pushes, errors) =
                push_loop(samples, &client, &cfg, &shared, &stop, &truth, t0, phase).await;
            out.pushes = pushes;
            out.push_errors = errors;
            drain(&shared, &out.pushes, cfg.hop).await;
        }
        Ok(Err(e)) => out.error = Some(format!("{id}: {e}")),
        Err(_) => out.error = Some(format!("{id}: the stream did not open within 15 s")),
    }
    out.stats = client.stats();
    out.route = client.route();
    client.close();
    *lock(&shared.client) = None;
    drop(client);
    match tokio::time::timeout(Duration::from_secs(10), recorder).await {
        Ok(Ok((d, lagged))) => {
            out.decisions = d;
            out.lagged = lagged;
        }
        _ => {
            out.error
                .get_or_insert_with(|| format!("{id}: the decision recorder did not finish"));
        }
    }
    out.truth = std::mem::take(&mut *lock(&truth));
    let mut l = lock(&shared.live);
    l.done = true;
    l.error = out.error.clone();
    out
}

/// Consecutive samples being assembled into one frame.
struct FrameBuf {
    seq: u64,
    values: Vec<f32>,
}

impl FrameBuf {
    fn len(&self) -> usize {
        self.values.len() / CHANNELS
    }
}

/// Pushes samples until the duration is over, `stop` fires or the source ends; realtime frames
/// go out at `phase` into each frame period.
#[allow(clippy::too_many_arguments)]
async fn push_loop(
    mut samples: Box<dyn Iterator<Item = Sample> + Send>,
    client: &GateClient,
    cfg: &FleetConfig,
    shared: &DeviceShared,
    stop: &CancellationToken,
    truth: &Mutex<TruthLog>,
    t0: Instant,
    phase: Duration,
) -> (Vec<(u64, u32, Instant)>, u64) {
    let rails: Vec<(f32, f32)> = exo_data::exoboot_channels()
        .iter()
        .map(|c| (c.min as f32, c.max as f32))
        .collect();
    let watch_rails = cfg.faults;
    let mut pushes: Vec<(u64, u32, Instant)> = Vec::new();
    let mut errors = 0u64;
    let mut pending: Option<Sample> = None;
    let mut frame = FrameBuf {
        seq: 0,
        values: Vec::with_capacity(cfg.frame_samples * CHANNELS),
    };
    let frame_n = cfg.frame_samples;
    let period = Duration::from_secs_f64(frame_n as f64 / cfg.rate_hz);
    // Devices are independent: each sends its frames at its own phase of the frame period
    // (spread evenly over the fleet), not all in the same instant. In step, the whole fleet's
    // frames would reach the server as one burst per period and the last of the burst would wait
    // for all the others' steps: a load no fleet of real devices makes.
    // The phase counts from the run's start, whenever this device's stream opened.
    let first = {
        let (start, now) = (t0 + phase, Instant::now());
        if start >= now {
            start
        } else {
            let behind = (now - start).as_secs_f64() / period.as_secs_f64();
            start + period.mul_f64(behind.ceil())
        }
    };
    let mut tick = tokio::time::interval_at(tokio::time::Instant::from_std(first), period);
    tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Skip);
    let mut next_seq = 0u64;
    let mut floor = 0u64;
    let mut ended = false;
    let mut flush = |frame: &mut FrameBuf, pushes: &mut Vec<(u64, u32, Instant)>| {
        if frame.values.is_empty() {
            return;
        }
        let n = frame.len() as u32;
        pushes.push((frame.seq, n, Instant::now()));
        if client.push_samples(frame.seq, &frame.values).is_err() {
            errors += 1;
        }
        frame.values.clear();
    };
    let mut live_every = 0u32;
    loop {
        if stop.is_cancelled() || t0.elapsed() >= cfg.duration || ended {
            break;
        }
        // How many samples to send now (realtime: up to the wall clock; max-speed: up to the
        // in-flight bound).
        let (limit, mut budget) = match cfg.pacing {
            Pacing::Realtime => {
                let at = tokio::select! {
                    at = tick.tick() => at.into_std(),
                    () = stop.cancelled() => break,
                };
                // The samples due by the tick's own instant, as a device's control loop on a
                // hardware timer sends them. tokio's timer wakes up to a millisecond late: read
                // then, the wall clock put the next sample into this frame whenever the phase
                // sat within that of a sample's time (a frame of two, then none: two periods
                // without a decision, past the client's watchdog).
                let due = (at.saturating_duration_since(t0).as_secs_f64() * cfg.rate_hz) as u64 + 1;
                (due, 4096usize)
            }
            Pacing::MaxSpeed { max_in_flight } => {
                // Samples in flight: pushed past the last decided one (a gap in the stream
                // counts from its end: nothing before it will be decided; so does a reopened
                // stream: what was pushed before it was discarded or decided on the old one).
                if shared.reopened.swap(false, Ordering::AcqRel) {
                    floor = floor.max(next_seq);
                }
                let decided = shared.decided.load(Ordering::Acquire).max(floor);
                let mut bound = max_in_flight * u64::from(cfg.hop);
                if decided == 0 || shared.refill.load(Ordering::Acquire) {
                    // A restarted buffer decides nothing for a window after the end of the
                    // refused message, which the client may have coalesced from several frames.
                    bound += WINDOW + MAX_MESSAGE_SAMPLES as u64;
                }
                if next_seq.saturating_sub(decided) + frame_n as u64 > bound.max(frame_n as u64) {
                    let _ =
                        tokio::time::timeout(Duration::from_millis(20), shared.notify.notified())
                            .await;
                    continue;
                }
                (u64::MAX, frame_n)
            }
        };
        loop {
            let s = match pending.take() {
                Some(s) => s,
                None => match samples.next() {
                    Some(s) => s,
                    None => {
                        ended = true;
                        break;
                    }
                },
            };
            if s.seq >= limit || budget == 0 {
                pending = Some(s);
                break;
            }
            budget -= 1;
            // A jump in seq (a gap) or a full frame ends the frame.
            if !frame.values.is_empty()
                && (s.seq != frame.seq + frame.len() as u64 || frame.len() >= frame_n)
            {
                flush(&mut frame, &mut pushes);
            }
            if frame.values.is_empty() {
                frame.seq = s.seq;
            }
            if s.seq != next_seq {
                floor = s.seq;
            }
            if watch_rails
                && s.values
                    .iter()
                    .zip(&rails)
                    .any(|(&v, &(lo, hi))| v <= lo || v >= hi)
            {
                lock(truth).rails.push(s.seq);
            }
            frame.values.extend_from_slice(&s.values);
            next_seq = s.seq + 1;
        }
        flush(&mut frame, &mut pushes);
        live_every += 1;
        if live_every.is_multiple_of(4) || ended {
            let l = lock(truth);
            let t = next_seq.checked_sub(1).and_then(|s| l.get(s));
            let (act, ood) = t.map_or((String::new(), false), |t| (l.name(t).to_string(), t.ood));
            drop(l);
            let mut live = lock(&shared.live);
            live.activity = act;
            live.truth_ood = ood;
            live.pushed = next_seq;
        }
        if matches!(cfg.pacing, Pacing::MaxSpeed { .. }) && live_every.is_multiple_of(16) {
            tokio::task::yield_now().await;
        }
    }
    (pushes, errors)
}

/// Waits (bounded) for the decisions of the last pushed windows.
async fn drain(shared: &DeviceShared, pushes: &[(u64, u32, Instant)], hop: u32) {
    let Some(&(s, n, _)) = pushes.last() else {
        return;
    };
    let end = s + u64::from(n);
    let t = Instant::now();
    let mut last = shared.decided.load(Ordering::Acquire);
    let mut quiet = Instant::now();
    while t.elapsed() < Duration::from_secs(3) {
        let d = shared.decided.load(Ordering::Acquire);
        if d + u64::from(hop) > end {
            return;
        }
        if d != last {
            last = d;
            quiet = Instant::now();
        } else if quiet.elapsed() > Duration::from_millis(500) {
            return;
        }
        let _ = tokio::time::timeout(Duration::from_millis(20), shared.notify.notified()).await;
    }
}

#[cfg(test)]
mod tests;
