//! The model repository: `<repository>/<model-name>/<version>/` bundles, validated (manifest, ONNX
//! input/output shapes, golden vectors) before they serve. A bundle that fails is refused with its
//! reason and the server keeps serving the others.
//!
//! The registry changes at run time (load, unload, set default, routing, the repository watch):
//! every change builds a new immutable [`Snapshot`] and swaps it in, bumping the generation.
//! Readers take the current snapshot (an `Arc` clone) and never wait on a change in progress.
//! Streams hear of every change (a watch channel) and act on it at their window boundaries (see
//! the `exogate` crate's stream task). Windows in flight
//! hold an `Arc` of the version they started on, so an unload never cuts them short.

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex, OnceLock, RwLock};
use std::time::SystemTime;

use exogate_gate::bundle::{BundleError, GateModel};
use exogate_gate::infer::Backend;
use exogate_gate::sync::lock;
use exogate_ort::{OrtBackend, OrtError, SessionConfig};
use serde::{Serialize, Serializer};

use crate::batcher::{BatchConfig, Batcher};
use crate::events::{EventSink, LifecycleEvent};
use crate::metrics::Metrics;
use crate::routing::{Group, ModelPolicy, RoutingConfig, RoutingError, VersionPolicy};

#[derive(Debug)]
pub struct LoadedModel {
    pub model: Arc<GateModel>,
    pub batcher: Batcher,
    /// Largest deviation of the golden scores seen on load.
    pub golden_max_deviation: f64,
    /// The model's second inference thread, at background priority, for its shadow work (made on
    /// first use: its own ONNX Runtime session).
    shadow: OnceLock<Result<Batcher, BackgroundError>>,
    /// A third, for `Gate/Score` calls: their own bounded queue at background priority, so that
    /// batch scoring never queues in front of a stream's window.
    score: OnceLock<Result<Batcher, BackgroundError>>,
    opts: LoadOptions,
    metrics: Metrics,
}

impl LoadedModel {
    /// The batcher for this model's shadow windows (background priority). Falls back to the
    /// primary batcher, with a warning, if its session cannot be opened.
    pub fn shadow_batcher(&self) -> &Batcher {
        self.background_batcher(&self.shadow, self.opts.batch, "shadow windows", || {
            &self.batcher
        })
    }

    /// The batcher for `Gate/Score` windows (background priority, a queue of its own of
    /// [`SCORE_QUEUE`] windows). Falls back to the shadow batcher if it cannot start.
    pub fn score_batcher(&self) -> &Batcher {
        let cfg = BatchConfig {
            queue: SCORE_QUEUE,
            ..self.opts.batch
        };
        self.background_batcher(&self.score, cfg, "score windows", || self.shadow_batcher())
    }

    fn spawn_background(&self, cfg: BatchConfig) -> Result<Batcher, BackgroundError> {
        let backend = open_backend(&self.model, self.opts.session)?;
        Batcher::spawn_background(
            self.model.clone(),
            self.opts.wrap(Box::new(backend)),
            cfg,
            self.metrics.clone(),
        )
        .map_err(BackgroundError::Thread)
    }

    /// The background batcher in `slot`, started on first use; `fallback` (with a warning) if it
    /// cannot start.
    fn background_batcher<'a>(
        &'a self,
        slot: &'a OnceLock<Result<Batcher, BackgroundError>>,
        cfg: BatchConfig,
        what: &str,
        fallback: impl FnOnce() -> &'a Batcher,
    ) -> &'a Batcher {
        match slot.get_or_init(|| self.spawn_background(cfg)) {
            Ok(b) => b,
            Err(e) => {
                tracing::warn!(model = %self.model.manifest.name, %e, "{what} fall back to another inference thread");
                fallback()
            }
        }
    }

    /// Whether this version's primary inference thread is healthy (see [`Batcher::healthy`]).
    pub fn healthy(&self) -> bool {
        self.batcher.healthy()
    }
}

/// Queue of a model's `Gate/Score` batcher: a call waits for room rather than overflow it.
pub const SCORE_QUEUE: usize = 256;

#[derive(Debug, Default, Clone)]
pub struct ModelVersions {
    pub versions: BTreeMap<u32, Arc<LoadedModel>>,
    /// The version `version = 0` resolves to.
    pub default: u32,
    /// Set by `SetDefault` or the routing file's `default`; otherwise the highest loaded wins.
    pub pinned_default: Option<u32>,
}

impl ModelVersions {
    fn settle_default(&mut self) {
        self.default = match self.pinned_default {
            Some(v) if self.versions.contains_key(&v) => v,
            _ => self.versions.keys().next_back().copied().unwrap_or(0),
        };
    }
}

/// A bundle that was not loaded, and why (serialised as its message).
#[derive(Debug, Clone, Serialize)]
pub struct Refusal {
    pub path: PathBuf,
    #[serde(serialize_with = "as_message")]
    pub reason: Arc<LoadError>,
}

fn as_message<S: Serializer>(e: &Arc<LoadError>, s: S) -> Result<S::Ok, S::Error> {
    s.collect_str(e)
}

/// Why a bundle was refused: it does not validate, or its inference could not start.
#[derive(Debug, thiserror::Error)]
pub enum LoadError {
    /// The bundle's files (manifest, LOF reference, golden vectors, the network's inputs and
    /// outputs) or its golden scores against the backend.
    #[error(transparent)]
    Bundle(#[from] BundleError),
    /// The manifest names another model or version than the directory it sits in.
    #[error(
        "manifest says {manifest_name} version {manifest_version}, but the bundle sits at {name}/{version}"
    )]
    Misplaced {
        name: String,
        version: u32,
        manifest_name: String,
        manifest_version: u32,
    },
    /// ONNX Runtime could not open the network.
    #[error(transparent)]
    Backend(#[from] OrtError),
    #[error("cannot start the inference thread: {0}")]
    Thread(#[source] std::io::Error),
}

/// Why a model's background (shadow or score) inference thread did not start; its work then
/// falls back to another of its threads.
#[derive(Debug, thiserror::Error)]
pub enum BackgroundError {
    #[error(transparent)]
    Backend(#[from] OrtError),
    #[error("cannot start a background inference thread: {0}")]
    Thread(#[source] std::io::Error),
}

/// One immutable state of the registry.
#[derive(Debug, Default, Clone)]
pub struct Snapshot {
    pub models: BTreeMap<String, ModelVersions>,
    pub refused: Vec<Refusal>,
    pub groups: BTreeMap<String, Group>,
    pub policies: BTreeMap<String, ModelPolicy>,
}

#[derive(Debug, thiserror::Error)]
pub enum ResolveError {
    #[error("unknown model {0:?}")]
    UnknownModel(String),
    #[error("model {0:?} has no version {1}")]
    UnknownVersion(String, u32),
}

/// Why a lifecycle operation changed nothing. [`LifecycleError::kind`] sorts the variants into
/// the three answers a transport gives (not found, refused, invalid request).
#[derive(Debug, thiserror::Error)]
pub enum LifecycleError {
    /// The model or version is not loaded.
    #[error(transparent)]
    Unknown(#[from] ResolveError),
    /// A load of "the newest version" found none on disk.
    #[error("no version of {name:?} in the repository {}", repo.display())]
    NotInRepository { name: String, repo: PathBuf },
    /// A load found no bundle directory.
    #[error("no bundle at {}", .0.display())]
    NoBundle(PathBuf),
    /// The bundle failed validation (recorded among the refusals; serving is unchanged).
    #[error("{name} v{version} refused: {reason}")]
    Refused {
        name: String,
        version: u32,
        #[source]
        reason: Arc<LoadError>,
    },
    #[error("cannot read the repository: {0}")]
    Repository(#[source] std::io::Error),
    #[error("model name {0:?}: use letters, digits, '-', '_' and '.' only")]
    BadName(String),
    /// The routing file does not read or parse, or its groups or policies are malformed.
    #[error(transparent)]
    Routing(#[from] RoutingError),
    /// A group names a model version that is not loaded.
    #[error("group {group:?}: {role} {source}")]
    GroupArm {
        group: String,
        role: &'static str,
        source: ResolveError,
    },
    /// A group mixes models that take different inputs.
    #[error("group {group:?}: {model} takes other channels or another sample rate than {first}")]
    GroupLayout {
        group: String,
        model: String,
        first: String,
    },
    #[error("the server was started without --routing")]
    NoRoutingFile,
}

/// The class of a [`LifecycleError`]: what the admin API answers (gRPC and HTTP codes).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum LifecycleErrorKind {
    /// No such model, version or bundle.
    NotFound,
    /// The bundle or the repository could not be used.
    Refused,
    /// The request itself is malformed or does not fit the loaded models.
    Invalid,
}

impl LifecycleError {
    pub fn kind(&self) -> LifecycleErrorKind {
        match self {
            Self::Unknown(_) | Self::NotInRepository { .. } | Self::NoBundle(_) => {
                LifecycleErrorKind::NotFound
            }
            Self::Refused { .. } | Self::Repository(_) => LifecycleErrorKind::Refused,
            Self::BadName(_)
            | Self::Routing(_)
            | Self::GroupArm { .. }
            | Self::GroupLayout { .. }
            | Self::NoRoutingFile => LifecycleErrorKind::Invalid,
        }
    }
}

/// See [`LoadOptions::backend_hook`].
pub type BackendHook = fn(Box<dyn Backend>) -> Box<dyn Backend>;

#[derive(Debug, Clone, Copy, Default)]
pub struct LoadOptions {
    pub session: SessionConfig,
    pub batch: BatchConfig,
    /// Wraps every inference backend the registry starts (after its golden check): the seam
    /// for fault injection in tests (a backend that errors, stalls or panics). `None` in
    /// production.
    pub backend_hook: Option<BackendHook>,
}

impl LoadOptions {
    fn wrap(&self, backend: Box<dyn Backend>) -> Box<dyn Backend> {
        match self.backend_hook {
            Some(hook) => hook(backend),
            None => backend,
        }
    }
}

/// Summary of a loaded model version, for `/v1/models` and logs.
#[derive(Debug, Clone, Serialize)]
pub struct ModelInfo {
    pub name: String,
    pub version: u32,
    pub default: bool,
    pub architecture: String,
    pub channels: Vec<String>,
    pub sample_rate_hz: f64,
    pub window: usize,
    pub threshold: f64,
    /// The median filter's span in samples at hop 1 (88 = 0.5 s at 175 Hz).
    pub median_filter: usize,
    /// The same span in seconds.
    pub median_filter_s: f64,
    /// The hold and ramp the bundle asks for (`--hold-s` / `--ramp-s` override them).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub decision: Option<exogate_gate::GateConfig>,
    pub golden_max_deviation: f64,
    /// `incremental` or `full-window` (how frame streams are scored).
    pub mode: String,
    /// Why incremental mode was refused, when the bundle has incremental weights that failed.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub incremental_refused: Option<String>,
    /// Bytes of one stream's incremental state.
    pub stream_state_bytes: usize,
    pub path: PathBuf,
}

/// A model with its versions, default and policy (the admin API's `ModelStatus`).
#[derive(Debug, Clone, Serialize)]
pub struct ModelStatus {
    pub name: String,
    pub default_version: u32,
    pub default_pinned: bool,
    pub policy: String,
    pub versions: Vec<ModelInfo>,
}

impl Snapshot {
    pub fn resolve(&self, name: &str, version: u32) -> Result<Arc<LoadedModel>, ResolveError> {
        let m = self
            .models
            .get(name)
            .ok_or_else(|| ResolveError::UnknownModel(name.to_string()))?;
        let v = if version == 0 { m.default } else { version };
        m.versions
            .get(&v)
            .cloned()
            .ok_or_else(|| ResolveError::UnknownVersion(name.to_string(), version))
    }

    /// `model@version` of every loaded version whose inference thread is unhealthy.
    pub fn unhealthy(&self) -> Vec<String> {
        self.models
            .iter()
            .flat_map(|(name, mv)| {
                mv.versions
                    .iter()
                    .filter(|(_, l)| !l.healthy())
                    .map(move |(v, _)| format!("{name}@{v}"))
            })
            .collect()
    }

    pub fn is_empty(&self) -> bool {
        self.models.is_empty()
    }

    pub fn policy(&self, name: &str) -> VersionPolicy {
        self.policies
            .get(name)
            .map(|p| p.versions.clone())
            .unwrap_or_default()
    }

    pub fn infos(&self) -> Vec<ModelInfo> {
        self.models
            .iter()
            .flat_map(|(name, mv)| {
                mv.versions
                    .iter()
                    .map(move |(&v, l)| info(name, v, v == mv.default, l))
            })
            .collect()
    }

    pub fn status(&self, name: &str) -> Option<ModelStatus> {
        let mv = self.models.get(name)?;
        Some(ModelStatus {
            name: name.to_string(),
            default_version: mv.default,
            default_pinned: mv.pinned_default.is_some(),
            policy: self.policy(name).describe(),
            versions: mv
                .versions
                .iter()
                .map(|(&v, l)| info(name, v, v == mv.default, l))
                .collect(),
        })
    }

    pub fn statuses(&self) -> Vec<ModelStatus> {
        self.models.keys().filter_map(|n| self.status(n)).collect()
    }

    /// Checks routing groups against the loaded models: every arm and shadow must resolve.
    pub fn check_groups(&self, groups: &BTreeMap<String, Group>) -> Result<(), LifecycleError> {
        crate::routing::check_groups(groups)?;
        for (name, g) in groups {
            if self.models.contains_key(name) {
                tracing::debug!(group = %name, "group shadows the model of the same name");
            }
            let arms = g.primaries.iter().map(|a| (&a.model, a.version, "primary"));
            let shadows = g.shadows.iter().map(|s| (&s.model, s.version, "shadow"));
            for (model, version, role) in arms.chain(shadows) {
                self.resolve(model, version)
                    .map_err(|source| LifecycleError::GroupArm {
                        group: name.clone(),
                        role,
                        source,
                    })?;
            }
            let first = self.resolve(&g.primaries[0].model, g.primaries[0].version)?;
            let layout = |l: &LoadedModel| {
                let names: Vec<String> = l
                    .model
                    .manifest
                    .channel_names()
                    .into_iter()
                    .map(str::to_string)
                    .collect();
                (names, l.model.manifest.sample_rate_hz)
            };
            let want = layout(&first);
            let arms = g.primaries.iter().map(|a| (&a.model, a.version));
            let shadows = g.shadows.iter().map(|s| (&s.model, s.version));
            for (model, version) in arms.chain(shadows) {
                let l = self.resolve(model, version)?;
                if layout(&l) != want {
                    return Err(LifecycleError::GroupLayout {
                        group: name.clone(),
                        model: model.clone(),
                        first: g.primaries[0].model.clone(),
                    });
                }
            }
        }
        Ok(())
    }
}

fn info(name: &str, version: u32, default: bool, l: &LoadedModel) -> ModelInfo {
    let m = &l.model.manifest;
    ModelInfo {
        name: name.to_string(),
        version,
        default,
        architecture: m.architecture.to_string(),
        channels: m.channels.iter().map(|c| c.name.clone()).collect(),
        sample_rate_hz: m.sample_rate_hz,
        window: m.window,
        threshold: m.threshold,
        median_filter: m.median_filter.samples(m.sample_rate_hz),
        median_filter_s: m.median_filter.seconds(m.sample_rate_hz),
        decision: m.decision,
        golden_max_deviation: l.golden_max_deviation,
        mode: l.model.incremental.mode().to_string(),
        incremental_refused: match &l.model.incremental {
            exogate_gate::bundle::Incremental::Refused(why) => Some(why.clone()),
            _ => None,
        },
        stream_state_bytes: l.batcher.state_bytes(),
        path: l.model.dir.clone(),
    }
}

/// How a version came to be loaded: the watch unloads only what the policy loaded.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Origin {
    Policy,
    Api,
}

#[derive(Debug, Default, Clone)]
struct Books {
    origins: BTreeMap<(String, u32), Origin>,
    /// Refused bundle directories with the newest modification time of their files when they
    /// were refused: the watch retries one only after it changes.
    refused_at: BTreeMap<PathBuf, Option<SystemTime>>,
    /// Versions unloaded through the admin API: the watch leaves them out until loaded again.
    held_out: BTreeSet<(String, u32)>,
}

/// The live model registry.
#[derive(Debug)]
pub struct Registry {
    repo: PathBuf,
    opts: LoadOptions,
    metrics: Metrics,
    routing_file: Option<PathBuf>,
    current: RwLock<Arc<Snapshot>>,
    /// The generation, bumped by every change; a watch so that an idle stream hears of an unload
    /// at once instead of at its next message.
    changes: tokio::sync::watch::Sender<u64>,
    /// Serialises changes (they are rare and may take seconds: golden vectors).
    books: Mutex<Books>,
    events: OnceLock<Arc<dyn EventSink>>,
}

/// Where the bundled models live in a checkout, relative to its root.
pub const BUNDLED_REPOSITORY: &str = "models/repository";

/// The repository of `--repository` when it is not given: [`BUNDLED_REPOSITORY`] of the current
/// directory or of its nearest parent that has one (so the commands work from anywhere in a
/// checkout), else `models/repository` relative to the current directory (which then fails to
/// load under that name). Found at run time, never a path of the machine that built the binary.
pub fn default_repository() -> PathBuf {
    let rel = Path::new(BUNDLED_REPOSITORY);
    std::env::current_dir()
        .ok()
        .and_then(|cwd| cwd.ancestors().map(|d| d.join(rel)).find(|p| p.is_dir()))
        .unwrap_or_else(|| rel.to_path_buf())
}

/// The versions on disk of each model directory under `repo`.
fn scan_disk(repo: &Path) -> std::io::Result<BTreeMap<String, BTreeSet<u32>>> {
    let mut out = BTreeMap::new();
    for e in std::fs::read_dir(repo)? {
        let Ok(e) = e else { continue };
        let p = e.path();
        let (true, Some(name)) = (p.is_dir(), p.file_name().and_then(|n| n.to_str())) else {
            continue;
        };
        let Ok(entries) = std::fs::read_dir(&p) else {
            continue;
        };
        let versions: BTreeSet<u32> = entries
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter(|p| p.is_dir())
            .filter_map(|p| p.file_name()?.to_str()?.parse::<u32>().ok())
            .filter(|&v| v > 0)
            .collect();
        out.insert(name.to_string(), versions);
    }
    Ok(out)
}

/// Newest modification time among a bundle's files (a half-copied bundle keeps changing).
fn newest_mtime(dir: &Path) -> Option<SystemTime> {
    std::fs::read_dir(dir)
        .ok()?
        .filter_map(|e| e.ok()?.metadata().ok()?.modified().ok())
        .chain(std::fs::metadata(dir).ok()?.modified().ok())
        .max()
}

/// What one repository scan changed.
#[derive(Debug, Default, Clone, Serialize)]
pub struct ScanReport {
    pub loaded: Vec<(String, u32)>,
    pub unloaded: Vec<(String, u32)>,
    pub refused: Vec<Refusal>,
}

impl ScanReport {
    pub fn is_empty(&self) -> bool {
        self.loaded.is_empty() && self.unloaded.is_empty() && self.refused.is_empty()
    }
}

impl Registry {
    /// Loads the bundles under `repo` that the routing's version policies allow. Fails only when
    /// the directory cannot be read.
    pub fn open(
        repo: &Path,
        opts: &LoadOptions,
        metrics: &Metrics,
        routing: RoutingConfig,
        routing_file: Option<PathBuf>,
    ) -> std::io::Result<Arc<Self>> {
        scan_disk(repo)?;
        let reg = Arc::new(Self {
            repo: repo.to_path_buf(),
            opts: *opts,
            metrics: metrics.clone(),
            routing_file,
            current: RwLock::new(Arc::new(Snapshot {
                policies: routing.models.clone(),
                ..Snapshot::default()
            })),
            changes: tokio::sync::watch::Sender::new(0),
            books: Mutex::new(Books::default()),
            events: OnceLock::new(),
        });
        reg.scan()?;
        {
            let _books = lock(&reg.books);
            let mut next = (*reg.snapshot()).clone();
            for (name, p) in &routing.models {
                if let (Some(v), Some(mv)) = (p.default, next.models.get_mut(name)) {
                    mv.pinned_default = Some(v);
                    mv.settle_default();
                }
            }
            if let Err(e) = next.check_groups(&routing.groups) {
                tracing::error!(%e, "routing groups refer to models that are not loaded; groups not applied");
            } else {
                next.groups = routing.groups;
            }
            reg.publish(next);
        }
        Ok(reg)
    }

    /// A registry with no model and no repository (telemetry tests, tools).
    pub fn empty(metrics: &Metrics) -> Arc<Self> {
        Arc::new(Self {
            repo: PathBuf::new(),
            opts: LoadOptions::default(),
            metrics: metrics.clone(),
            routing_file: None,
            current: RwLock::new(Arc::new(Snapshot::default())),
            changes: tokio::sync::watch::Sender::new(0),
            books: Mutex::new(Books::default()),
            events: OnceLock::new(),
        })
    }

    /// The current state (cheap: an `Arc` clone).
    pub fn snapshot(&self) -> Arc<Snapshot> {
        self.current
            .read()
            .unwrap_or_else(std::sync::PoisonError::into_inner)
            .clone()
    }

    /// A receiver that changes with every registry change.
    pub fn changes(&self) -> tokio::sync::watch::Receiver<u64> {
        self.changes.subscribe()
    }

    /// Bumped by every change; streams compare it at window boundaries.
    pub fn generation(&self) -> u64 {
        *self.changes.borrow()
    }

    pub fn repository(&self) -> &Path {
        &self.repo
    }

    /// Where lifecycle events go (set once, when the telemetry worker runs).
    pub fn set_events(&self, sink: Arc<dyn EventSink>) {
        let _ = self.events.set(sink);
    }

    fn event(&self, event: LifecycleEvent) {
        if let Some(sink) = self.events.get() {
            sink.lifecycle(event);
        }
    }

    fn publish(&self, next: Snapshot) {
        *self
            .current
            .write()
            .unwrap_or_else(std::sync::PoisonError::into_inner) = Arc::new(next);
        self.changes.send_modify(|g| *g += 1);
    }

    fn bundle_dir(&self, name: &str, version: u32) -> PathBuf {
        self.repo.join(name).join(version.to_string())
    }

    /// Validates and opens one bundle (no registry change).
    fn open_bundle(&self, name: &str, version: u32) -> Result<LoadedModel, LoadError> {
        load_one(
            &self.bundle_dir(name, version),
            name,
            version,
            &self.opts,
            &self.metrics,
        )
    }

    fn note_loaded(&self, name: &str, version: u32, loaded: &LoadedModel, why: &str) {
        let arch = loaded.model.manifest.architecture.to_string();
        tracing::info!(
            model = %name, version, architecture = %arch,
            golden_max_deviation = loaded.golden_max_deviation,
            mode = loaded.model.incremental.mode(), why, "model loaded"
        );
        if let exogate_gate::bundle::Incremental::Refused(reason) = &loaded.model.incremental {
            tracing::warn!(model = %name, version, %reason, "incremental mode refused; scoring full windows");
        }
        self.metrics
            .models_loaded
            .with_label_values(&[name, &version.to_string(), arch.as_str()])
            .set(1);
        self.event(LifecycleEvent::ModelLoad {
            model: name.to_string(),
            version,
            architecture: arch,
            why: why.to_string(),
        });
    }

    fn note_refused(
        &self,
        books: &mut Books,
        name: &str,
        version: u32,
        reason: LoadError,
    ) -> Refusal {
        let reason = Arc::new(reason);
        let path = self.bundle_dir(name, version);
        tracing::error!(path = %path.display(), %reason, "model bundle refused");
        self.metrics
            .model_refusals
            .with_label_values(&[name, &version.to_string()])
            .inc();
        books.refused_at.insert(path.clone(), newest_mtime(&path));
        self.event(LifecycleEvent::ModelRefused {
            model: name.to_string(),
            version,
            path: path.clone(),
            reason: reason.to_string(),
        });
        Refusal { path, reason }
    }

    fn note_unloaded(&self, name: &str, version: u32, arch: &str, why: &str) {
        tracing::info!(model = %name, version, why, "model unloaded");
        let _ = self
            .metrics
            .models_loaded
            .remove_label_values(&[name, &version.to_string(), arch]);
        self.event(LifecycleEvent::ModelUnload {
            model: name.to_string(),
            version,
            why: why.to_string(),
        });
    }

    /// One pass of the repository watch: loads the versions the policy wants that are not
    /// loaded (a refused bundle is retried only once its files change), unloads versions the
    /// policy loaded and no longer wants.
    pub fn scan(&self) -> std::io::Result<ScanReport> {
        let disk = scan_disk(&self.repo)?;
        let mut books = lock(&self.books);
        let mut next = (*self.snapshot()).clone();
        let (report, gone) = self.scan_into(&disk, &mut books, &mut next);
        if !report.is_empty() {
            self.publish(next);
            self.note_scan(&report, &gone, "repository", "version policy");
        }
        Ok(report)
    }

    /// The loads and unloads of `report` as logs, metrics and events, once they are published.
    fn note_scan(
        &self,
        report: &ScanReport,
        gone: &[(String, u32, String)],
        loaded_why: &str,
        gone_why: &str,
    ) {
        let snapshot = self.snapshot();
        for (name, v) in &report.loaded {
            if let Ok(l) = snapshot.resolve(name, *v) {
                self.note_loaded(name, *v, &l, loaded_why);
            }
        }
        for (name, v, arch) in gone {
            self.note_unloaded(name, *v, arch, gone_why);
        }
    }

    /// One scan's changes applied to `next` (nothing published, nothing noted but refusals):
    /// returns what changed and the (name, version, architecture) of each unloaded version.
    fn scan_into(
        &self,
        disk: &BTreeMap<String, BTreeSet<u32>>,
        books: &mut Books,
        next: &mut Snapshot,
    ) -> (ScanReport, Vec<(String, u32, String)>) {
        let mut report = ScanReport::default();
        let mut gone_arch = Vec::new();
        // Candidates: on disk, not held out by an admin unload, not refused unchanged.
        let candidates = |books: &Books, name: &str, on_disk: &BTreeSet<u32>| -> BTreeSet<u32> {
            on_disk
                .iter()
                .copied()
                .filter(|&v| !books.held_out.contains(&(name.to_string(), v)))
                .filter(|&v| {
                    let dir = self.bundle_dir(name, v);
                    books
                        .refused_at
                        .get(&dir)
                        .is_none_or(|at| *at != newest_mtime(&dir))
                })
                .collect()
        };
        for (name, on_disk) in disk {
            let want = next.policy(name).select(&candidates(books, name, on_disk));
            for &v in &want {
                if next
                    .models
                    .get(name)
                    .is_some_and(|m| m.versions.contains_key(&v))
                {
                    continue;
                }
                let dir = self.bundle_dir(name, v);
                match self.open_bundle(name, v) {
                    Ok(loaded) => {
                        books.refused_at.remove(&dir);
                        books.origins.insert((name.clone(), v), Origin::Policy);
                        next.refused.retain(|r| r.path != dir);
                        let mv = next.models.entry(name.clone()).or_default();
                        mv.versions.insert(v, Arc::new(loaded));
                        mv.settle_default();
                        report.loaded.push((name.clone(), v));
                    }
                    Err(reason) => {
                        let r = self.note_refused(books, name, v, reason);
                        next.refused.retain(|x| x.path != dir);
                        next.refused.push(r.clone());
                        report.refused.push(r);
                    }
                }
            }
        }
        // Versions the policy loaded that it no longer wants (or that left the disk). The wanted
        // set leaves out refused versions: a broken new version never pushes out a serving one.
        let mut gone = Vec::new();
        for (name, mv) in &next.models {
            let on_disk = disk.get(name).cloned().unwrap_or_default();
            let want = next.policy(name).select(&candidates(books, name, &on_disk));
            for &v in mv.versions.keys() {
                let by_policy = books.origins.get(&(name.clone(), v)) == Some(&Origin::Policy);
                if by_policy && !want.contains(&v) {
                    gone.push((name.clone(), v));
                }
            }
        }
        for (name, v) in gone {
            if let Some(mv) = next.models.get_mut(&name) {
                if let Some(l) = mv.versions.remove(&v) {
                    gone_arch.push((name.clone(), v, l.model.manifest.architecture.to_string()));
                }
                mv.settle_default();
                if mv.versions.is_empty() {
                    next.models.remove(&name);
                }
            }
            books.origins.remove(&(name.clone(), v));
            report.unloaded.push((name, v));
        }
        (report, gone_arch)
    }

    /// Loads `<repository>/<name>/<version>/` (version 0: the newest on disk). Loading a version
    /// that is already loaded changes nothing.
    pub fn load(&self, name: &str, version: u32) -> Result<ModelStatus, LifecycleError> {
        check_name(name)?;
        let mut books = lock(&self.books);
        let version = if version == 0 {
            let disk = scan_disk(&self.repo).map_err(LifecycleError::Repository)?;
            disk.get(name)
                .and_then(|v| v.last().copied())
                .ok_or_else(|| LifecycleError::NotInRepository {
                    name: name.to_string(),
                    repo: self.repo.clone(),
                })?
        } else {
            version
        };
        let dir = self.bundle_dir(name, version);
        if !dir.is_dir() {
            return Err(LifecycleError::NoBundle(dir));
        }
        let mut next = (*self.snapshot()).clone();
        if next
            .models
            .get(name)
            .is_some_and(|m| m.versions.contains_key(&version))
        {
            return next
                .status(name)
                .ok_or_else(|| ResolveError::UnknownModel(name.to_string()).into());
        }
        match self.open_bundle(name, version) {
            Ok(loaded) => {
                self.note_loaded(name, version, &loaded, "admin");
                books.refused_at.remove(&dir);
                books
                    .origins
                    .insert((name.to_string(), version), Origin::Api);
                books.held_out.remove(&(name.to_string(), version));
                next.refused.retain(|r| r.path != dir);
                let mv = next.models.entry(name.to_string()).or_default();
                mv.versions.insert(version, Arc::new(loaded));
                mv.settle_default();
                let status = next.status(name);
                self.publish(next);
                status.ok_or_else(|| ResolveError::UnknownModel(name.to_string()).into())
            }
            Err(reason) => {
                let r = self.note_refused(&mut books, name, version, reason);
                let reason = r.reason.clone();
                next.refused.retain(|x| x.path != dir);
                next.refused.push(r);
                // The refusal is recorded for List; the serving state is unchanged.
                self.publish(next);
                Err(LifecycleError::Refused {
                    name: name.to_string(),
                    version,
                    reason,
                })
            }
        }
    }

    /// Unloads one version (0: all). Streams on it finish on it (they hold it); unpinned
    /// streams move to the new default at their next window boundary.
    pub fn unload(&self, name: &str, version: u32) -> Result<Vec<u32>, LifecycleError> {
        let mut books = lock(&self.books);
        let mut next = (*self.snapshot()).clone();
        let mv = next
            .models
            .get_mut(name)
            .ok_or_else(|| ResolveError::UnknownModel(name.to_string()))?;
        let versions: Vec<u32> = if version == 0 {
            mv.versions.keys().copied().collect()
        } else if mv.versions.contains_key(&version) {
            vec![version]
        } else {
            return Err(ResolveError::UnknownVersion(name.to_string(), version).into());
        };
        for v in &versions {
            if let Some(l) = mv.versions.remove(v) {
                let arch = l.model.manifest.architecture.to_string();
                self.note_unloaded(name, *v, &arch, "admin");
            }
            // Unloaded by hand: the watch must not bring it straight back.
            books.origins.remove(&(name.to_string(), *v));
            books.held_out.insert((name.to_string(), *v));
        }
        mv.settle_default();
        if mv.versions.is_empty() {
            next.models.remove(name);
        }
        self.publish(next);
        Ok(versions)
    }

    /// Makes `version` the default of `name` (0: back to the highest loaded).
    pub fn set_default(&self, name: &str, version: u32) -> Result<ModelStatus, LifecycleError> {
        let _books = lock(&self.books);
        let mut next = (*self.snapshot()).clone();
        let mv = next
            .models
            .get_mut(name)
            .ok_or_else(|| ResolveError::UnknownModel(name.to_string()))?;
        if version != 0 && !mv.versions.contains_key(&version) {
            return Err(ResolveError::UnknownVersion(name.to_string(), version).into());
        }
        let before = mv.default;
        mv.pinned_default = (version != 0).then_some(version);
        mv.settle_default();
        let after = mv.default;
        let status = next.status(name);
        self.publish(next);
        tracing::info!(model = %name, before, after, "default version set");
        self.event(LifecycleEvent::ModelDefault {
            model: name.to_string(),
            from: before,
            to: after,
        });
        status.ok_or_else(|| ResolveError::UnknownModel(name.to_string()).into())
    }

    /// Replaces the routing groups, after checking them against the loaded models.
    pub fn set_groups(&self, groups: BTreeMap<String, Group>) -> Result<(), LifecycleError> {
        let _books = lock(&self.books);
        let mut next = (*self.snapshot()).clone();
        next.check_groups(&groups)?;
        next.groups = groups;
        self.publish(next);
        tracing::info!("routing groups replaced");
        let groups = self.snapshot().groups.keys().cloned().collect();
        self.event(LifecycleEvent::Routing { groups });
        Ok(())
    }

    /// Re-reads the routing file (`--routing`): groups, version policies and default pins. All
    /// or nothing: the policies, the scan they cause and the groups are worked out on one
    /// candidate state, and published only if the groups then name loaded models. A file that
    /// does not parse, a repository that cannot be read, or groups that do not fit change
    /// nothing (versions the candidate loaded are dropped again).
    pub fn reload_routing(&self) -> Result<ScanReport, LifecycleError> {
        let Some(path) = &self.routing_file else {
            return Err(LifecycleError::NoRoutingFile);
        };
        let cfg = RoutingConfig::from_file(path)?;
        let disk = scan_disk(&self.repo).map_err(LifecycleError::Repository)?;
        let mut books = lock(&self.books);
        let saved = books.clone();
        let mut next = (*self.snapshot()).clone();
        next.policies = cfg.models.clone();
        // The policies apply to the disk first, so that groups may name what they bring in;
        // then the pins, on every model the scan left.
        let (report, gone) = self.scan_into(&disk, &mut books, &mut next);
        for (name, mv) in next.models.iter_mut() {
            mv.pinned_default = cfg.models.get(name).and_then(|p| p.default);
            mv.settle_default();
        }
        if let Err(e) = next.check_groups(&cfg.groups) {
            *books = saved;
            tracing::warn!(%e, "routing reload refused: nothing changed");
            return Err(e);
        }
        next.groups = cfg.groups;
        let names: Vec<String> = next.groups.keys().cloned().collect();
        self.publish(next);
        drop(books);
        self.note_scan(&report, &gone, "routing", "routing");
        tracing::info!(groups = ?names, "routing reloaded");
        self.event(LifecycleEvent::Routing { groups: names });
        Ok(report)
    }
}

fn check_name(name: &str) -> Result<(), LifecycleError> {
    let ok = !name.is_empty()
        && name != "."
        && name != ".."
        && name
            .chars()
            .all(|c| c.is_ascii_alphanumeric() || matches!(c, '-' | '_' | '.'));
    if ok {
        Ok(())
    } else {
        Err(LifecycleError::BadName(name.to_string()))
    }
}

/// Opens the ONNX Runtime session of a bundle.
pub fn open_backend(model: &GateModel, session: SessionConfig) -> Result<OrtBackend, OrtError> {
    OrtBackend::open(
        &model.onnx_path(),
        &model.manifest.onnx.input,
        model.channels(),
        model.window(),
        session,
    )
}

fn load_one(
    dir: &Path,
    name: &str,
    version: u32,
    opts: &LoadOptions,
    metrics: &Metrics,
) -> Result<LoadedModel, LoadError> {
    let model = GateModel::load(dir)?;
    let m = &model.manifest;
    if m.name != name || m.version != version {
        return Err(LoadError::Misplaced {
            name: name.to_string(),
            version,
            manifest_name: m.name.clone(),
            manifest_version: m.version,
        });
    }
    let mut backend = open_backend(&model, opts.session)?;
    let golden_max_deviation = model.verify_golden(&mut backend)?;
    let model = Arc::new(model);
    let batcher = Batcher::spawn(
        model.clone(),
        opts.wrap(Box::new(backend)),
        opts.batch,
        metrics.clone(),
    )
    .map_err(LoadError::Thread)?;
    Ok(LoadedModel {
        model,
        batcher,
        golden_max_deviation,
        shadow: OnceLock::new(),
        score: OnceLock::new(),
        opts: *opts,
        metrics: metrics.clone(),
    })
}

#[cfg(test)]
mod tests {
    //! The registry on temporary repositories made of copies of the bundled models, with the
    //! real ONNX Runtime: every load runs the bundle's golden vectors.

    #![allow(clippy::unwrap_used)]

    use super::*;
    use std::path::Path;

    const GAN: &str = "gan";

    fn bundled() -> PathBuf {
        Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("../..")
            .join(BUNDLED_REPOSITORY)
    }

    /// Copies bundled `<model>/1` to `<repo>/<model>/<version>`, the manifest saying `version`.
    fn copy_bundle(repo: &Path, model: &str, version: u32) -> PathBuf {
        let dst = copy_bundle_as_is(repo, model, version);
        let path = dst.join("manifest.json");
        let mut m: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
        m["version"] = version.into();
        std::fs::write(&path, serde_json::to_string(&m).unwrap()).unwrap();
        dst
    }

    /// The same, leaving the manifest as it is (it says version 1).
    fn copy_bundle_as_is(repo: &Path, model: &str, version: u32) -> PathBuf {
        let src = bundled().join(model).join("1");
        let dst = repo.join(model).join(version.to_string());
        std::fs::create_dir_all(&dst).unwrap();
        for e in std::fs::read_dir(&src).unwrap() {
            let e = e.unwrap();
            std::fs::copy(e.path(), dst.join(e.file_name())).unwrap();
        }
        dst
    }

    /// Doubles the first golden score of a bundle (float64 `.npy`, format 1.0).
    fn corrupt_golden(dir: &Path) {
        let path = dir.join("golden_scores.npy");
        let mut b = std::fs::read(&path).unwrap();
        assert_eq!(&b[..8], b"\x93NUMPY\x01\x00");
        let start = 10 + usize::from(u16::from_le_bytes([b[8], b[9]]));
        assert!(String::from_utf8_lossy(&b[10..start]).contains("<f8"));
        let v = f64::from_le_bytes(b[start..start + 8].try_into().unwrap());
        b[start..start + 8].copy_from_slice(&(v * 2.0 + 0.1).to_le_bytes());
        std::fs::write(&path, b).unwrap();
    }

    /// Collects the lifecycle events.
    #[derive(Debug, Default)]
    struct Events(Mutex<Vec<LifecycleEvent>>);

    impl EventSink for Events {
        fn lifecycle(&self, event: LifecycleEvent) {
            self.0.lock().unwrap().push(event);
        }
    }

    impl Events {
        fn take(&self) -> Vec<LifecycleEvent> {
            std::mem::take(&mut *self.0.lock().unwrap())
        }
    }

    fn open_with(repo: &Path, routing: RoutingConfig) -> (Arc<Registry>, Arc<Events>) {
        exogate_ort::init_default(None).expect("ONNX Runtime (run models/setup-venv.sh)");
        let reg = Registry::open(
            repo,
            &LoadOptions::default(),
            &Metrics::new(),
            routing,
            None,
        )
        .unwrap();
        let events = Arc::new(Events::default());
        reg.set_events(events.clone());
        (reg, events)
    }

    fn open(repo: &Path) -> (Arc<Registry>, Arc<Events>) {
        open_with(repo, RoutingConfig::default())
    }

    fn versions(s: &Snapshot, name: &str) -> Vec<u32> {
        s.models
            .get(name)
            .map(|m| m.versions.keys().copied().collect())
            .unwrap_or_default()
    }

    fn load_event(version: u32, why: &str) -> LifecycleEvent {
        LifecycleEvent::ModelLoad {
            model: GAN.into(),
            version,
            architecture: "gan".into(),
            why: why.into(),
        }
    }

    fn unload_event(version: u32, why: &str) -> LifecycleEvent {
        LifecycleEvent::ModelUnload {
            model: GAN.into(),
            version,
            why: why.into(),
        }
    }

    /// Tests run in the crate's directory, two levels below the checkout's root: the default is
    /// found by walking up, at run time.
    #[test]
    fn the_default_repository_is_found_above_the_current_directory() {
        let found = default_repository();
        assert!(found.is_absolute() && found.is_dir(), "{}", found.display());
        assert_eq!(
            found.canonicalize().expect("found"),
            bundled().canonicalize().expect("bundled")
        );
    }

    #[test]
    fn load_unload_and_default_change_new_snapshots_and_report_events() {
        let repo = tempfile::tempdir().unwrap();
        copy_bundle(repo.path(), GAN, 1);
        let (reg, events) = open(repo.path());
        let s1 = reg.snapshot();
        assert_eq!(versions(&s1, GAN), [1]);
        assert_eq!(s1.resolve(GAN, 0).unwrap().model.manifest.version, 1);
        let info = &s1.infos()[0];
        assert_eq!((info.default, info.mode.as_str()), (true, "full-window"));
        assert!(info.golden_max_deviation.is_finite());
        let g = reg.generation();

        // Load v2: the newest serves by default; the old snapshot is untouched.
        copy_bundle(repo.path(), GAN, 2);
        let st = reg.load(GAN, 2).unwrap();
        assert_eq!(st.default_version, 2);
        assert_eq!(reg.generation(), g + 1);
        assert_eq!(events.take(), [load_event(2, "admin")]);
        let s2 = reg.snapshot();
        assert_eq!(versions(&s2, GAN), [1, 2]);
        assert_eq!(versions(&s1, GAN), [1], "a snapshot never changes");
        assert_eq!(s1.resolve(GAN, 0).unwrap().model.manifest.version, 1);
        // Loading it again changes nothing.
        reg.load(GAN, 2).unwrap();
        assert_eq!(reg.generation(), g + 1);
        assert!(events.take().is_empty());

        // Pin v1, then back to the highest.
        let st = reg.set_default(GAN, 1).unwrap();
        assert!(st.default_pinned);
        assert_eq!(
            reg.snapshot()
                .resolve(GAN, 0)
                .unwrap()
                .model
                .manifest
                .version,
            1
        );
        let st = reg.set_default(GAN, 0).unwrap();
        assert!(!st.default_pinned);
        assert_eq!(st.default_version, 2);
        assert_eq!(reg.generation(), g + 3);
        assert_eq!(
            events.take(),
            [
                LifecycleEvent::ModelDefault {
                    model: GAN.into(),
                    from: 2,
                    to: 1
                },
                LifecycleEvent::ModelDefault {
                    model: GAN.into(),
                    from: 1,
                    to: 2
                },
            ]
        );

        // A version in flight outlives its unload.
        let held = reg.snapshot().resolve(GAN, 2).unwrap();
        assert_eq!(reg.unload(GAN, 2).unwrap(), [2]);
        assert_eq!(events.take(), [unload_event(2, "admin")]);
        assert_eq!(
            reg.snapshot()
                .resolve(GAN, 0)
                .unwrap()
                .model
                .manifest
                .version,
            1
        );
        assert_eq!(held.model.manifest.version, 2);
        assert!(held.healthy());
        // An admin unload is not undone by the repository watch.
        assert!(reg.scan().unwrap().is_empty());
        assert_eq!(versions(&reg.snapshot(), GAN), [1]);
        // Unloading all versions removes the model.
        assert_eq!(reg.unload(GAN, 0).unwrap(), [1]);
        assert!(reg.snapshot().is_empty());
        assert_eq!(reg.generation(), g + 5);
        assert_eq!(events.take(), [unload_event(1, "admin")]);
        // Loading it back by hand (0: the newest on disk) works again.
        assert_eq!(reg.load(GAN, 0).unwrap().default_version, 2);
        assert_eq!(events.take(), [load_event(2, "admin")]);
    }

    #[test]
    fn lifecycle_errors_say_what_is_wrong_and_change_nothing() {
        let repo = tempfile::tempdir().unwrap();
        copy_bundle(repo.path(), GAN, 1);
        let (reg, events) = open(repo.path());
        let g = reg.generation();
        let kind = |e: LifecycleError| (e.kind(), e.to_string());
        use LifecycleErrorKind::*;
        assert_eq!(
            kind(reg.load(GAN, 9).unwrap_err()),
            (
                NotFound,
                format!("no bundle at {}", repo.path().join("gan/9").display())
            )
        );
        assert_eq!(
            kind(reg.load("absent", 0).unwrap_err()),
            (
                NotFound,
                format!(
                    "no version of \"absent\" in the repository {}",
                    repo.path().display()
                )
            )
        );
        assert!(matches!(
            reg.load("../gan", 1),
            Err(LifecycleError::BadName(_))
        ));
        assert_eq!(
            kind(reg.unload(GAN, 7).unwrap_err()),
            (NotFound, "model \"gan\" has no version 7".into())
        );
        assert_eq!(
            kind(reg.set_default("absent", 1).unwrap_err()),
            (NotFound, "unknown model \"absent\"".into())
        );
        assert_eq!(
            kind(reg.reload_routing().unwrap_err()),
            (Invalid, "the server was started without --routing".into())
        );
        let group = |model: &str| {
            BTreeMap::from([(
                "g".to_string(),
                Group {
                    primaries: vec![crate::routing::Arm {
                        model: model.into(),
                        version: 0,
                        weight: 1,
                    }],
                    shadows: Vec::new(),
                },
            )])
        };
        let e = reg.set_groups(group("absent")).unwrap_err();
        assert!(matches!(
            &e,
            LifecycleError::GroupArm { group, role: "primary", source: ResolveError::UnknownModel(m) }
                if group == "g" && m == "absent"
        ));
        assert_eq!(
            e.to_string(),
            "group \"g\": primary unknown model \"absent\""
        );
        assert_eq!(e.kind(), Invalid);
        let mut zero = group(GAN);
        zero.get_mut("g").unwrap().primaries[0].weight = 0;
        assert!(matches!(
            reg.set_groups(zero),
            Err(LifecycleError::Routing(RoutingError::ZeroWeight { .. }))
        ));
        assert_eq!(reg.generation(), g, "no failed call published anything");
        assert!(events.take().is_empty());
        // A group that fits is applied.
        reg.set_groups(group(GAN)).unwrap();
        assert_eq!(reg.generation(), g + 1);
        assert_eq!(
            events.take(),
            [LifecycleEvent::Routing {
                groups: vec!["g".into()]
            }]
        );
    }

    #[test]
    fn broken_bundles_are_refused_with_their_typed_reason_and_the_rest_serve() {
        let repo = tempfile::tempdir().unwrap();
        copy_bundle(repo.path(), GAN, 1);
        // v2: its golden scores do not match the network.
        corrupt_golden(&copy_bundle(repo.path(), GAN, 2));
        // v3: its manifest says version 1.
        copy_bundle_as_is(repo.path(), GAN, 3);
        // v4: its network is not ONNX.
        let v4 = copy_bundle(repo.path(), GAN, 4);
        std::fs::write(v4.join("model.onnx"), b"not an onnx file").unwrap();
        // v5: no network at all.
        let v5 = copy_bundle(repo.path(), GAN, 5);
        std::fs::remove_file(v5.join("model.onnx")).unwrap();
        let (reg, events) = open(repo.path());
        let s = reg.snapshot();
        assert_eq!(versions(&s, GAN), [1], "the good version serves");
        let reason = |v: u32| -> &LoadError {
            let dir = repo.path().join(GAN).join(v.to_string());
            &s.refused.iter().find(|r| r.path == dir).unwrap().reason
        };
        assert_eq!(s.refused.len(), 4);
        assert!(
            matches!(
                reason(2),
                LoadError::Bundle(BundleError::Golden { index: 0, .. })
            ),
            "{}",
            reason(2)
        );
        assert!(reason(2).to_string().contains("golden vector 0"));
        assert!(matches!(
            reason(3),
            LoadError::Misplaced {
                manifest_version: 1,
                version: 3,
                ..
            }
        ));
        assert!(
            reason(3)
                .to_string()
                .ends_with("manifest says gan version 1, but the bundle sits at gan/3")
        );
        assert!(
            matches!(reason(4), LoadError::Backend(OrtError::Session { .. })),
            "{}",
            reason(4)
        );
        assert!(matches!(
            reason(5),
            LoadError::Bundle(BundleError::MissingOnnx { .. })
        ));
        // The refusal serialises as its message.
        let json = serde_json::to_value(&s.refused[0]).unwrap();
        assert_eq!(json["reason"], s.refused[0].reason.to_string());

        // An admin load of a refused bundle fails with the same typed reason, keeping its source.
        let g = reg.generation();
        let e = reg.load(GAN, 2).unwrap_err();
        assert_eq!(e.kind(), LifecycleErrorKind::Refused);
        let LifecycleError::Refused {
            version: 2, reason, ..
        } = &e
        else {
            panic!("{e:?}")
        };
        assert!(matches!(
            **reason,
            LoadError::Bundle(BundleError::Golden { .. })
        ));
        assert!(e.to_string().starts_with("gan v2 refused: "), "{e}");
        assert!(std::error::Error::source(&e).is_some());
        // Recorded (the generation moves, for List), serving unchanged; one refusal per bundle.
        assert_eq!(reg.generation(), g + 1);
        assert_eq!(versions(&reg.snapshot(), GAN), [1]);
        assert_eq!(reg.snapshot().refused.len(), 4);
        match events.take().as_slice() {
            [
                LifecycleEvent::ModelRefused {
                    version: 2, reason, ..
                },
            ] => {
                assert!(reason.contains("golden vector 0"), "{reason}")
            }
            other => panic!("{other:?}"),
        }
        // The watch does not retry a refused bundle that has not changed.
        assert!(reg.scan().unwrap().is_empty());
        // Mended, it loads.
        std::fs::copy(
            bundled().join("gan/1/golden_scores.npy"),
            repo.path().join("gan/2/golden_scores.npy"),
        )
        .unwrap();
        let st = reg.load(GAN, 2).unwrap();
        assert_eq!(st.default_version, 2);
        assert_eq!(reg.snapshot().refused.len(), 3);
    }

    #[test]
    fn version_policies_choose_what_the_watch_loads_and_unloads() {
        let repo = tempfile::tempdir().unwrap();
        for v in [1, 2, 3] {
            copy_bundle(repo.path(), GAN, v);
        }
        let policy = |versions: VersionPolicy, default: Option<u32>| RoutingConfig {
            models: BTreeMap::from([(GAN.to_string(), ModelPolicy { versions, default })]),
            ..RoutingConfig::default()
        };
        // The newest two, v2 pinned as the default.
        let (reg, events) = open_with(
            repo.path(),
            policy(VersionPolicy::Latest { latest: 2 }, Some(2)),
        );
        let s = reg.snapshot();
        assert_eq!(versions(&s, GAN), [2, 3]);
        assert_eq!(s.status(GAN).unwrap().policy, "latest 2");
        assert_eq!(s.resolve(GAN, 0).unwrap().model.manifest.version, 2);
        assert!(s.status(GAN).unwrap().default_pinned);
        // A new version on disk: the watch loads it and drops the oldest the policy loaded.
        let g = reg.generation();
        copy_bundle(repo.path(), GAN, 4);
        let report = reg.scan().unwrap();
        assert_eq!(report.loaded, [(GAN.to_string(), 4)]);
        assert_eq!(report.unloaded, [(GAN.to_string(), 2)]);
        assert_eq!(reg.generation(), g + 1, "one scan, one change");
        assert_eq!(
            events.take(),
            [
                load_event(4, "repository"),
                unload_event(2, "version policy")
            ]
        );
        let s = reg.snapshot();
        assert_eq!(versions(&s, GAN), [3, 4]);
        // The pinned default left: the highest serves, the pin is kept for its return.
        assert_eq!(s.models[GAN].default, 4);
        assert_eq!(s.models[GAN].pinned_default, Some(2));
        // Nothing changed on disk: nothing changes.
        assert!(reg.scan().unwrap().is_empty());
        assert_eq!(reg.generation(), g + 1);
        // A version loaded by hand stays when the policy does not want it.
        reg.load(GAN, 1).unwrap();
        assert!(reg.scan().unwrap().is_empty());
        assert_eq!(versions(&reg.snapshot(), GAN), [1, 3, 4]);
        // A version leaving the disk is unloaded by the watch.
        std::fs::remove_dir_all(repo.path().join("gan/4")).unwrap();
        let report = reg.scan().unwrap();
        assert_eq!(report.unloaded, [(GAN.to_string(), 4)]);
        assert_eq!(report.loaded, [(GAN.to_string(), 2)]);
        assert_eq!(versions(&reg.snapshot(), GAN), [1, 2, 3]);
        assert_eq!(
            reg.snapshot().models[GAN].default,
            2,
            "the pin applies again"
        );

        // A list of versions.
        let repo2 = tempfile::tempdir().unwrap();
        for v in [1, 2, 3] {
            copy_bundle(repo2.path(), GAN, v);
        }
        let (reg, _) = open_with(
            repo2.path(),
            policy(VersionPolicy::Specific(BTreeSet::from([1, 3])), None),
        );
        assert_eq!(versions(&reg.snapshot(), GAN), [1, 3]);
        assert_eq!(reg.snapshot().models[GAN].default, 3);
    }
}
