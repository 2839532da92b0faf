//! ONNX Runtime backend for the exogate gate (`ort` 2.0.0-rc.15, `load-dynamic`).
//!
//! The runtime library is loaded once per process from an explicit path: the binary's
//! `--ort-dylib` flag / `ORT_DYLIB_PATH`, or [`discover_dylib`], which finds the
//! `onnxruntime==1.31.1` wheel installed in the project's venv (`.venv/`, made by
//! `models/setup-venv.sh`).

use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use exogate_gate::infer::{Backend, InferError, IoSpec, Tensor};
use ort::session::Session;
use ort::session::builder::GraphOptimizationLevel;
use ort::value::{TensorRef, ValueType};

#[derive(Debug, thiserror::Error)]
pub enum OrtError {
    #[error(
        "ONNX Runtime library not found. Set ORT_DYLIB_PATH (or --ort-dylib) to libonnxruntime.so.1.31.1, \
         or run `models/setup-venv.sh` to install onnxruntime==1.31.1 into .venv/ (searched: {searched})"
    )]
    NotFound { searched: String },
    #[error("cannot load ONNX Runtime from {path}: {message}")]
    Load { path: PathBuf, message: String },
    #[error("cannot open {path}: {message}")]
    Session { path: PathBuf, message: String },
}

/// The library file name the project pins.
pub const DYLIB_NAME: &str = "libonnxruntime.so.1.31.1";

/// Finds `libonnxruntime.so.1.31.1` inside a `.venv` in `start` or any of its ancestors.
pub fn discover_dylib(starts: &[PathBuf]) -> Result<PathBuf, OrtError> {
    let mut searched = Vec::new();
    for start in starts {
        for dir in start.ancestors() {
            let lib = dir.join(".venv").join("lib");
            searched.push(lib.display().to_string());
            let Ok(entries) = std::fs::read_dir(&lib) else {
                continue;
            };
            let mut pythons: Vec<PathBuf> = entries
                .filter_map(|e| e.ok().map(|e| e.path()))
                .filter(|p| {
                    p.file_name()
                        .and_then(|n| n.to_str())
                        .is_some_and(|n| n.starts_with("python3"))
                })
                .collect();
            pythons.sort();
            for py in pythons {
                let candidate = py
                    .join("site-packages")
                    .join("onnxruntime")
                    .join("capi")
                    .join(DYLIB_NAME);
                if candidate.is_file() {
                    return Ok(candidate);
                }
            }
        }
    }
    Err(OrtError::NotFound {
        searched: if searched.is_empty() {
            "nothing".into()
        } else {
            searched.join(", ")
        },
    })
}

struct Runtime {
    env: ort::environment::Environment,
    path: PathBuf,
}

static RUNTIME: OnceLock<Result<Runtime, String>> = OnceLock::new();

/// Loads the runtime (once per process). Later calls return the first outcome.
pub fn init(path: &Path) -> Result<PathBuf, OrtError> {
    let r = RUNTIME.get_or_init(|| {
        let env = ort::init_from(path)
            .map_err(|e| e.to_string())?
            .with_name("exogate")
            .build()
            .map_err(|e| e.to_string())?;
        Ok(Runtime {
            env,
            path: path.to_path_buf(),
        })
    });
    match r {
        Ok(rt) => Ok(rt.path.clone()),
        Err(message) => Err(OrtError::Load {
            path: path.to_path_buf(),
            message: message.clone(),
        }),
    }
}

/// The runtime from `explicit` (flag or env) or discovered from the working directory and the
/// executable's location.
pub fn init_default(explicit: Option<&Path>) -> Result<PathBuf, OrtError> {
    let path = match explicit {
        Some(p) => p.to_path_buf(),
        None => {
            let mut starts = Vec::new();
            if let Ok(cwd) = std::env::current_dir() {
                starts.push(cwd);
            }
            if let Ok(exe) = std::env::current_exe() {
                starts.push(exe);
            }
            starts.push(PathBuf::from(env!("CARGO_MANIFEST_DIR")));
            discover_dylib(&starts)?
        }
    };
    init(&path)
}

/// Session options for one model.
#[derive(Debug, Clone, Copy)]
pub struct SessionConfig {
    /// Intra-op threads of this session.
    pub intra_threads: usize,
}

impl Default for SessionConfig {
    fn default() -> Self {
        Self { intra_threads: 1 }
    }
}

/// One ONNX Runtime session behind the gate's [`Backend`] trait.
pub struct OrtBackend {
    session: Session,
    input: String,
    shape: [usize; 2],
    io: IoSpec,
    path: PathBuf,
}

impl std::fmt::Debug for OrtBackend {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("OrtBackend")
            .field("path", &self.path)
            .field("io", &self.io)
            .finish()
    }
}

fn dims(v: &ValueType) -> Vec<Option<usize>> {
    match v {
        ValueType::Tensor { shape, .. } => shape
            .iter()
            .map(|&d| if d < 0 { None } else { Some(d as usize) })
            .collect(),
        _ => Vec::new(),
    }
}

impl OrtBackend {
    /// Opens `model` with input `input` of per-item shape `[channels, samples]`. The runtime must be
    /// initialised ([`init`] / [`init_default`]).
    pub fn open(
        model: &Path,
        input: &str,
        channels: usize,
        samples: usize,
        cfg: SessionConfig,
    ) -> Result<Self, OrtError> {
        let err = |message: String| OrtError::Session {
            path: model.to_path_buf(),
            message,
        };
        let rt = match RUNTIME.get() {
            Some(Ok(rt)) => rt,
            _ => return Err(err("ONNX Runtime is not initialised".into())),
        };
        let session = Session::builder(&rt.env)
            .map_err(|e| err(e.to_string()))?
            .with_optimization_level(GraphOptimizationLevel::Level3)
            .map_err(|e| err(e.to_string()))?
            .with_intra_threads(cfg.intra_threads.max(1))
            .map_err(|e| err(e.to_string()))?
            .with_inter_threads(1)
            .map_err(|e| err(e.to_string()))?
            .commit_from_file(model)
            .map_err(|e| err(e.to_string()))?;
        let io = IoSpec {
            inputs: session
                .inputs()
                .iter()
                .map(|o| (o.name().to_string(), dims(o.dtype())))
                .collect(),
            outputs: session
                .outputs()
                .iter()
                .map(|o| (o.name().to_string(), dims(o.dtype())))
                .collect(),
        };
        Ok(Self {
            session,
            input: input.to_string(),
            shape: [channels, samples],
            io,
            path: model.to_path_buf(),
        })
    }
}

impl Backend for OrtBackend {
    fn run(&mut self, input: &[f32], batch: usize) -> Result<Vec<Tensor>, InferError> {
        let [c, w] = self.shape;
        if input.len() != batch * c * w {
            return Err(InferError::Run(format!(
                "input has {} values, expected {batch} x {c} x {w}",
                input.len()
            )));
        }
        let tensor = TensorRef::from_array_view(([batch, c, w], input))
            .map_err(|e| InferError::Run(e.to_string()))?;
        let outputs = self
            .session
            .run(ort::inputs![self.input.as_str() => tensor])
            .map_err(|e| InferError::Run(e.to_string()))?;
        let mut result = Vec::with_capacity(outputs.len());
        for (name, value) in &outputs {
            let (shape, data) = value
                .try_extract_tensor::<f32>()
                .map_err(|e| InferError::Run(format!("output {name}: {e}")))?;
            result.push(Tensor {
                name: name.to_string(),
                shape: shape.iter().map(|&d| d.max(0) as usize).collect(),
                data: data.to_vec(),
            });
        }
        Ok(result)
    }

    fn io(&self) -> &IoSpec {
        &self.io
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn discovery_finds_the_venv_library_in_an_ancestor() {
        let root =
            std::env::temp_dir().join(format!("exogate-ort-discover-{}", std::process::id()));
        let capi = root.join(".venv/lib/python3.11/site-packages/onnxruntime/capi");
        std::fs::create_dir_all(&capi).expect("tempdir");
        std::fs::write(capi.join(DYLIB_NAME), b"").expect("write");
        let deep = root.join("a/b/c");
        std::fs::create_dir_all(&deep).expect("tempdir");
        let found = discover_dylib(&[deep]).expect("found");
        assert_eq!(found, capi.join(DYLIB_NAME));
        std::fs::remove_dir_all(&root).expect("cleanup");
    }

    #[test]
    fn discovery_failure_says_how_to_fix_it() {
        let root = std::env::temp_dir().join(format!("exogate-ort-none-{}", std::process::id()));
        std::fs::create_dir_all(&root).expect("tempdir");
        let err = discover_dylib(std::slice::from_ref(&root))
            .expect_err("nothing there")
            .to_string();
        assert!(
            err.contains("ORT_DYLIB_PATH") && err.contains("models/setup-venv.sh"),
            "{err}"
        );
        std::fs::remove_dir_all(&root).expect("cleanup");
    }
}
