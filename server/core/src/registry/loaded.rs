//! One loaded version: its bundle, its inference threads, and how a bundle becomes one (the
//! backend opened through the registry's [`BackendFactory`], its golden vectors checked).

use std::path::Path;
use std::sync::{Arc, OnceLock};

use exogate_gate::bundle::{BackendFactory, BackendOpenError, BundleError, GateModel};
use exogate_gate::infer::Backend;

use crate::batcher::{BatchConfig, Batcher};
use crate::metrics::Metrics;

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
        let backends = &self.opts.backends;
        let backend = backends
            .open(&self.model)
            .map_err(BackgroundError::Backend)?;
        Batcher::spawn_background(
            self.model.clone(),
            backends.serving(backend),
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
    /// The inference backend could not open the network (its error, e.g. ONNX Runtime's, as
    /// the source).
    #[error("{0}")]
    Backend(#[source] BackendOpenError),
    #[error("cannot start the inference thread: {0}")]
    Thread(#[source] std::io::Error),
}

/// Why a model's background (shadow or score) inference thread did not start; its work then
/// falls back to another of its threads.
#[derive(Debug, thiserror::Error)]
pub enum BackgroundError {
    #[error("{0}")]
    Backend(#[source] BackendOpenError),
    #[error("cannot start a background inference thread: {0}")]
    Thread(#[source] std::io::Error),
}

/// How the registry loads: where its backends come from, and how each version batches.
#[derive(Debug, Clone)]
pub struct LoadOptions {
    /// Opens every inference backend the registry starts (the server's: ONNX Runtime; a test's
    /// may wrap it to inject faults into serving, see [`BackendFactory::serving`]).
    pub backends: Arc<dyn BackendFactory>,
    pub batch: BatchConfig,
}

impl LoadOptions {
    /// Backends from `backends`, the default batching.
    pub fn new(backends: impl BackendFactory + 'static) -> Self {
        Self {
            backends: Arc::new(backends),
            batch: BatchConfig::default(),
        }
    }
}

/// The backends of a registry that loads nothing ([`Registry::empty`]): every open is refused.
#[derive(Debug)]
pub(super) struct NoBackends;

impl BackendFactory for NoBackends {
    fn open(&self, model: &GateModel) -> Result<Box<dyn Backend>, BackendOpenError> {
        Err(format!(
            "{}: this registry has no inference backend",
            model.manifest.name
        )
        .into())
    }
}

pub(super) fn load_one(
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
    let mut backend = opts.backends.open(&model).map_err(LoadError::Backend)?;
    let golden_max_deviation = model.verify_golden(backend.as_mut())?;
    let model = Arc::new(model);
    let batcher = Batcher::spawn(
        model.clone(),
        opts.backends.serving(backend),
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
        opts: opts.clone(),
        metrics: metrics.clone(),
    })
}
