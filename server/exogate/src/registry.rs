//! The model repository: `<repository>/<model-name>/<version>/` bundles, loaded and validated
//! (manifest, ONNX input/output shapes, golden vectors) at start. A bundle that fails is refused
//! with its reason and the server keeps serving the others.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use exogate_gate::bundle::GateModel;
use exogate_ort::{OrtBackend, SessionConfig};
use serde::Serialize;

use crate::batcher::{BatchConfig, Batcher};
use crate::metrics::Metrics;

#[derive(Debug)]
pub struct LoadedModel {
    pub model: Arc<GateModel>,
    pub batcher: Batcher,
    /// Largest deviation of the golden scores seen on load.
    pub golden_max_deviation: f64,
}

#[derive(Debug, Default)]
pub struct ModelVersions {
    pub versions: BTreeMap<u32, Arc<LoadedModel>>,
    pub default: u32,
}

/// A bundle that was not loaded, and why.
#[derive(Debug, Clone, Serialize)]
pub struct Refusal {
    pub path: PathBuf,
    pub reason: String,
}

#[derive(Debug, Default)]
pub struct Registry {
    pub models: BTreeMap<String, ModelVersions>,
    pub refused: Vec<Refusal>,
}

#[derive(Debug, thiserror::Error)]
pub enum ResolveError {
    #[error("unknown model {0:?}")]
    UnknownModel(String),
    #[error("model {0:?} has no version {1}")]
    UnknownVersion(String, u32),
}

#[derive(Debug, Clone, Copy, Default)]
pub struct LoadOptions {
    pub session: SessionConfig,
    pub batch: BatchConfig,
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
    pub median_filter: usize,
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

impl Registry {
    /// Loads every bundle under `repo`. Fails only when the directory cannot be read.
    pub fn load(repo: &Path, opts: &LoadOptions, metrics: &Metrics) -> std::io::Result<Self> {
        let mut reg = Registry::default();
        let mut names: Vec<PathBuf> = std::fs::read_dir(repo)?
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter(|p| p.is_dir())
            .collect();
        names.sort();
        for name_dir in names {
            let Some(name) = name_dir
                .file_name()
                .and_then(|n| n.to_str())
                .map(str::to_string)
            else {
                continue;
            };
            let Ok(entries) = std::fs::read_dir(&name_dir) else {
                continue;
            };
            let mut versions: Vec<(u32, PathBuf)> = entries
                .filter_map(|e| e.ok().map(|e| e.path()))
                .filter(|p| p.is_dir())
                .filter_map(|p| {
                    let v = p.file_name()?.to_str()?.parse::<u32>().ok()?;
                    Some((v, p))
                })
                .collect();
            versions.sort();
            for (version, dir) in versions {
                match load_one(&dir, &name, version, opts, metrics) {
                    Ok(loaded) => {
                        tracing::info!(
                            model = %name, version, architecture = %loaded.model.manifest.architecture,
                            golden_max_deviation = loaded.golden_max_deviation,
                            mode = loaded.model.incremental.mode(), "model loaded"
                        );
                        if let exogate_gate::bundle::Incremental::Refused(why) =
                            &loaded.model.incremental
                        {
                            tracing::warn!(model = %name, version, %why, "incremental mode refused; scoring full windows");
                        }
                        metrics
                            .models_loaded
                            .with_label_values(&[
                                name.as_str(),
                                &version.to_string(),
                                loaded.model.manifest.architecture.as_str(),
                            ])
                            .set(1);
                        let entry = reg.models.entry(name.clone()).or_default();
                        entry.versions.insert(version, Arc::new(loaded));
                        entry.default = entry.default.max(version);
                    }
                    Err(reason) => {
                        tracing::error!(path = %dir.display(), %reason, "model bundle refused");
                        metrics
                            .model_refusals
                            .with_label_values(&[name.as_str(), &version.to_string()])
                            .inc();
                        reg.refused.push(Refusal { path: dir, reason });
                    }
                }
            }
        }
        Ok(reg)
    }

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

    pub fn is_empty(&self) -> bool {
        self.models.is_empty()
    }

    pub fn infos(&self) -> Vec<ModelInfo> {
        let mut out = Vec::new();
        for (name, mv) in &self.models {
            for (&version, l) in &mv.versions {
                let m = &l.model.manifest;
                out.push(ModelInfo {
                    name: name.clone(),
                    version,
                    default: version == mv.default,
                    architecture: m.architecture.to_string(),
                    channels: m.channels.iter().map(|c| c.name.clone()).collect(),
                    sample_rate_hz: m.sample_rate_hz,
                    window: m.window,
                    threshold: m.threshold,
                    median_filter: m.median_filter.length,
                    golden_max_deviation: l.golden_max_deviation,
                    mode: l.model.incremental.mode().to_string(),
                    incremental_refused: match &l.model.incremental {
                        exogate_gate::bundle::Incremental::Refused(why) => Some(why.clone()),
                        _ => None,
                    },
                    stream_state_bytes: l.batcher.state_bytes(),
                    path: l.model.dir.clone(),
                });
            }
        }
        out
    }
}

/// Opens the ONNX Runtime session of a bundle.
pub fn open_backend(model: &GateModel, session: SessionConfig) -> Result<OrtBackend, String> {
    OrtBackend::open(
        &model.onnx_path(),
        &model.manifest.onnx.input,
        model.channels(),
        model.window(),
        session,
    )
    .map_err(|e| e.to_string())
}

fn load_one(
    dir: &Path,
    name: &str,
    version: u32,
    opts: &LoadOptions,
    metrics: &Metrics,
) -> Result<LoadedModel, String> {
    let model = GateModel::load(dir).map_err(|e| e.to_string())?;
    let m = &model.manifest;
    if m.name != name || m.version != version {
        return Err(format!(
            "manifest says {} version {}, but the bundle sits at {name}/{version}",
            m.name, m.version
        ));
    }
    let mut backend = open_backend(&model, opts.session)?;
    let golden_max_deviation = model
        .verify_golden(&mut backend)
        .map_err(|e| e.to_string())?;
    let model = Arc::new(model);
    let batcher = Batcher::spawn(
        model.clone(),
        Box::new(backend),
        opts.batch,
        metrics.clone(),
    )
    .map_err(|e| format!("cannot start the inference thread: {e}"))?;
    Ok(LoadedModel {
        model,
        batcher,
        golden_max_deviation,
    })
}
