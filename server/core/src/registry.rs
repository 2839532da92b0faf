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

use exogate_gate::sync::lock;
use serde::{Serialize, Serializer};

use crate::events::{EventSink, LifecycleEvent};
use crate::metrics::Metrics;
use crate::routing::{Group, ModelPolicy, RoutingConfig, RoutingError, VersionPolicy};

mod loaded;

pub use loaded::{BackgroundError, LoadError, LoadOptions, LoadedModel, SCORE_QUEUE};
use loaded::{NoBackends, load_one};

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

    /// Every loaded version.
    pub fn loaded(&self) -> impl Iterator<Item = &Arc<LoadedModel>> {
        self.models.values().flat_map(|mv| mv.versions.values())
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
            opts: opts.clone(),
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
            opts: LoadOptions::new(NoBackends),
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
