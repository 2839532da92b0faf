//! `exo-sim fleet`'s command line: its flags, how they become a [`FleetConfig`], and the
//! command's run (report to the terminal and, with `--json`, to a file).

use super::*;

/// `exo-sim fleet` arguments.
#[derive(Debug, Clone, clap::Args)]
pub struct FleetArgs {
    /// Gate server address (host:port or http://host:port); several boxes as a comma-separated
    /// list (or the flag repeated): each device streams to its home box by a rendezvous hash of
    /// its id and fails over to the next box when its box is lost.
    #[arg(
        long = "server",
        value_delimiter = ',',
        default_value = "127.0.0.1:50051"
    )]
    pub servers: Vec<String>,
    /// Number of virtual exoskeletons.
    #[arg(long, default_value_t = 4)]
    pub devices: usize,
    /// Number of the fleet's first device: its ids are exo-NNN from it. Simulators run side by
    /// side against the same servers need ids of their own (a second stream under a streaming device id
    /// is refused until the first is silent).
    #[arg(long, default_value_t = 1, value_parser = clap::value_parser!(u32).range(1..))]
    pub first_device: u32,
    /// Seconds to run (wall clock).
    #[arg(long, default_value_t = 30.0)]
    pub duration: f64,
    /// Model (repeatable: devices are assigned round-robin).
    #[arg(long = "model", default_value = DEFAULT_MODEL)]
    pub models: Vec<String>,
    /// Device sample rate, Hz.
    #[arg(long, default_value_t = crate::RATE_HZ)]
    pub rate: f64,
    /// Samples between evaluated windows.
    #[arg(long, default_value_t = 10)]
    pub hop: u32,
    /// Generated devices run the outdoor course (default: a mixed ID/OOD session).
    #[arg(long)]
    pub course: bool,
    /// Stream at the device rate (the default).
    #[arg(long, conflicts_with = "max_speed")]
    pub realtime: bool,
    /// Stream as fast as the server answers.
    #[arg(long)]
    pub max_speed: bool,
    /// With --max-speed: most windows pushed past the last decided sample (plus a window while
    /// the server refills its buffer).
    #[arg(long, default_value_t = 4)]
    pub max_in_flight: u64,
    /// Replay the trials of this exo-data dataset (device i plays trial i mod trials, once).
    #[arg(long)]
    pub replay: Option<PathBuf>,
    /// Inject the generator's sensor faults into every other device.
    #[arg(long)]
    pub faults: bool,
    /// Seed of the subjects, sessions and faults.
    #[arg(long, default_value_t = 42)]
    pub seed: u64,
    /// Samples per frame (message). Default: the hop, at most 5. A frame longer than the hop
    /// makes every decision stale before the next frame comes (decisions cannot come more often
    /// than frames): the client's watchdog then disengages once per frame, by design.
    #[arg(long)]
    pub frame: Option<usize>,
    /// Client watchdog deadline, ms (default: one control period, hop / rate).
    #[arg(long)]
    pub deadline_ms: Option<f64>,
    /// Write every figure of the report as JSON here.
    #[arg(long)]
    pub json: Option<PathBuf>,
    /// No live view.
    #[arg(long)]
    pub quiet: bool,
    /// TLS: the CA (PEM) that signed the server's certificate; the server address gets https://.
    #[arg(long)]
    pub tls_ca: Option<PathBuf>,
    /// TLS: the name to check in the server's certificate (default: the host of --server).
    #[arg(long, requires = "tls_ca")]
    pub tls_domain: Option<String>,
    /// mTLS: one client certificate (PEM) for every device; its names must cover every device id.
    #[arg(long, requires_all = ["tls_ca", "tls_key"], conflicts_with = "tls_identity_dir")]
    pub tls_cert: Option<PathBuf>,
    /// mTLS: the key of --tls-cert.
    #[arg(long, requires = "tls_cert")]
    pub tls_key: Option<PathBuf>,
    /// mTLS: a directory with `<device-id>.pem` and `<device-id>.key` per device (exo-001, ...).
    #[arg(long, requires = "tls_ca")]
    pub tls_identity_dir: Option<PathBuf>,
    /// Per-device tokens (a server with --device-tokens): a directory with `<device-id>.token`
    /// per device (exo-001, ...), the token being the file's content trimmed; sent as the
    /// metadata x-exogate-device-token. Use with TLS: tokens travel in the clear without it.
    #[arg(long)]
    pub device_token_dir: Option<PathBuf>,
    /// The servers' gate hold, s (their --hold-s, else the bundle's decision.hold_s), for the
    /// failover check on several boxes: an assist on a failover stream less than this much stream
    /// time into its in-distribution run counts as premature. Default: only the order of the
    /// reasons (warm-up, then hold, then assist) is checked.
    #[arg(long)]
    pub hold_s: Option<f64>,
    /// The torque profile every device opens (name or name@version; the server's controller then
    /// puts a torque command in every decision). Default: none.
    #[arg(long, default_value = "")]
    pub profile: String,
    /// Where the profile's file is, for the torque error against the truth in the report
    /// (default: models/profiles of the current directory or its nearest parent that has one).
    #[arg(long)]
    pub profiles: Option<PathBuf>,
    /// Memory (MiB, all devices together) for samples generated on every core before the run
    /// starts (at most 60 s of each device's), so that the generator does not compete with the
    /// streams for the CPU; past it, samples are generated as they are sent. 0: generate
    /// everything during the run.
    #[arg(long, default_value_t = 256)]
    pub pregenerate_mib: usize,
}

impl FleetArgs {
    pub fn config(&self) -> anyhow::Result<FleetConfig> {
        if !(self.duration.is_finite() && self.duration > 0.0) {
            bail!("--duration must be a positive number of seconds");
        }
        let mut cfg = FleetConfig::fleet(
            self.servers.iter().map(|s| s.trim().to_string()),
            self.devices,
            Duration::from_secs_f64(self.duration),
        );
        cfg.first_device = self.first_device as usize - 1;
        cfg.models = self.models.clone();
        cfg.rate_hz = self.rate;
        cfg.hop = self.hop;
        cfg.course = self.course;
        cfg.pacing = if self.max_speed {
            Pacing::MaxSpeed {
                max_in_flight: self.max_in_flight,
            }
        } else {
            Pacing::Realtime
        };
        cfg.replay = self.replay.clone();
        cfg.faults = self.faults;
        cfg.seed = self.seed;
        cfg.frame_samples = self
            .frame
            .unwrap_or_else(|| (self.hop as usize).clamp(1, 5));
        cfg.deadline = match self.deadline_ms {
            Some(ms) if ms.is_finite() && ms > 0.0 => Some(Duration::from_secs_f64(ms / 1e3)),
            Some(_) => bail!("--deadline-ms must be positive"),
            None => None,
        };
        if !self.max_speed && cfg.frame_samples > self.hop as usize {
            eprintln!(
                "exo-sim fleet: frames of {} samples at hop {}: a decision goes stale {:.1} ms \
                 after it comes, before the next frame; the client's watchdog will disengage \
                 once per frame",
                cfg.frame_samples,
                self.hop,
                1e3 * (f64::from(self.hop) / self.rate
                    + cfg
                        .deadline
                        .map_or(f64::from(self.hop) / self.rate, |d| d.as_secs_f64()))
            );
        }
        cfg.tls = self.tls_ca.as_ref().map(|ca| FleetTls {
            ca: ca.clone(),
            domain: self.tls_domain.clone(),
            identity: match (&self.tls_cert, &self.tls_key, &self.tls_identity_dir) {
                (Some(cert), Some(key), _) => FleetIdentity::Shared {
                    cert: cert.clone(),
                    key: key.clone(),
                },
                (_, _, Some(dir)) => FleetIdentity::PerDevice(dir.clone()),
                _ => FleetIdentity::None,
            },
        });
        cfg.device_token_dir = self.device_token_dir.clone();
        cfg.hold_s = self.hold_s;
        cfg.pregenerate_mib = self.pregenerate_mib;
        cfg.profile = self.profile.clone();
        cfg.profile_curve = profile_curve(&self.profile, self.profiles.as_deref())?;
        use std::io::IsTerminal;
        cfg.view = if self.quiet || !std::io::stdout().is_terminal() {
            View::Off
        } else {
            View::Live {
                header: vec![format!("exo-sim fleet -> {}", cfg.servers.join(", "))],
            }
        };
        Ok(cfg)
    }
}

/// Writes the report's figures as JSON.
pub fn write_json(report: &FleetReport, path: &std::path::Path) -> anyhow::Result<()> {
    let text = serde_json::to_string_pretty(report)?;
    std::fs::write(path, text).with_context(|| format!("cannot write {}", path.display()))
}

/// The `exo-sim fleet` command: runs the fleet (Ctrl-C stops it early), prints the report.
pub fn main(args: &FleetArgs) -> anyhow::Result<()> {
    let cfg = args.config()?;
    let rt = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()
        .context("cannot start the async runtime")?;
    let report = rt.block_on(async {
        let stop = CancellationToken::new();
        let s = stop.clone();
        tokio::spawn(async move {
            if tokio::signal::ctrl_c().await.is_ok() {
                s.cancel();
            }
        });
        run(&cfg, stop).await
    })?;
    print!("{}", render(&report));
    if let Some(path) = &args.json {
        write_json(&report, path)?;
        println!("report written to {}", path.display());
    }
    Ok(())
}

/// The curve of `profile` from the profile directory `dir` (default: `models/profiles` of the
/// current directory or its nearest parent that has one); `None` without a profile, or when no
/// directory holds it: the report then leaves the torque error out.
pub fn profile_curve(
    profile: &str,
    dir: Option<&std::path::Path>,
) -> anyhow::Result<Option<std::sync::Arc<exogate_control::TorqueProfile>>> {
    if profile.is_empty() {
        return Ok(None);
    }
    let (name, version) =
        exogate_control::profile::parse_ref(profile).map_err(anyhow::Error::msg)?;
    let dir = match dir {
        Some(d) => Some(d.to_path_buf()),
        None => std::env::current_dir()?
            .ancestors()
            .map(|a| a.join("models/profiles"))
            .find(|p| p.is_dir()),
    };
    let Some(dir) = dir else {
        return Ok(None);
    };
    let set = exogate_control::ProfileSet::load(&dir)?;
    Ok(set.get(name, version))
}
