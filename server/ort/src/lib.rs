//! ONNX Runtime backend for the exogate gate (`ort` 2.0.0-rc.15, `load-dynamic`).
//!
//! The runtime library is loaded once per process from an explicit path: the binary's
//! `--ort-dylib` flag / `ORT_DYLIB_PATH`, or [`discover_dylib`], which finds the
//! `onnxruntime==1.31.1` wheel installed in one of the project's venvs: `.venv-ort/` (ONNX Runtime
//! alone, made by `deploy/setup-ort.sh`, what `make demo` uses) or `.venv/` (the full Python venv,
//! made by `models/setup-venv.sh`, what `make test` uses).

use std::path::{Path, PathBuf};
use std::sync::{Arc, OnceLock};

use exogate_gate::bundle::{BackendFactory, BackendOpenError, GateModel};
use exogate_gate::infer::{Backend, InferError, IoSpec, Tensor};
use ort::session::Session;
use ort::session::builder::GraphOptimizationLevel;
use ort::value::{TensorRef, ValueType};

#[derive(Debug, thiserror::Error)]
pub enum OrtError {
    #[error(
        "ONNX Runtime library not found. Set ORT_DYLIB_PATH (or --ort-dylib) to libonnxruntime.so.1.31.1, \
         or run `deploy/setup-ort.sh` to install onnxruntime==1.31.1 into .venv-ort/ (searched: {searched})"
    )]
    NotFound { searched: String },
    /// The library did not load, or its environment did not build. The first attempt's outcome is
    /// kept for the process, so the source is shared.
    #[error("cannot load ONNX Runtime from {}: {source}", path.display())]
    Load {
        path: PathBuf,
        #[source]
        source: Arc<RuntimeError>,
    },
    #[error("cannot open {}: ONNX Runtime is not initialised", path.display())]
    NotInitialised { path: PathBuf },
    #[error("cannot open {}: {source}", path.display())]
    Session {
        path: PathBuf,
        #[source]
        source: ort::Error,
    },
}

/// Why the runtime did not start ([`OrtError::Load`]).
#[derive(Debug, thiserror::Error)]
pub enum RuntimeError {
    /// `dlopen` failed, the library lacks the ONNX Runtime API, or its version is too old.
    #[error(transparent)]
    Library(#[from] ort::LoadDynamicError),
    /// The library loaded but the environment did not build.
    #[error(transparent)]
    Environment(#[from] ort::Error),
}

/// Why a batch did not run ([`InferError::Backend`] of [`OrtBackend`]'s `run`).
#[derive(Debug, thiserror::Error)]
pub enum RunError {
    #[error("input has {got} values, expected {batch} x {channels} x {samples}")]
    InputLength {
        got: usize,
        batch: usize,
        channels: usize,
        samples: usize,
    },
    #[error(transparent)]
    Ort(#[from] ort::Error),
    #[error("output {name}: {source}")]
    Output {
        name: String,
        #[source]
        source: ort::Error,
    },
}

/// The library file name the project pins.
pub const DYLIB_NAME: &str = "libonnxruntime.so.1.31.1";

/// The venv directories searched, in this order, in each directory: ONNX Runtime alone
/// (`deploy/setup-ort.sh`), then the full Python venv (`models/setup-venv.sh`).
pub const VENV_DIRS: [&str; 2] = [".venv-ort", ".venv"];

/// Finds `libonnxruntime.so.1.31.1` inside a `.venv-ort` or `.venv` in `start` or any of its
/// ancestors; the nearest directory wins, and within one directory `.venv-ort` before `.venv`.
pub fn discover_dylib(starts: &[PathBuf]) -> Result<PathBuf, OrtError> {
    let mut searched = Vec::new();
    for start in starts {
        for dir in start.ancestors() {
            for venv in VENV_DIRS {
                let lib = dir.join(venv).join("lib");
                searched.push(lib.display().to_string());
                if let Some(found) = find_in_venv_lib(&lib) {
                    return Ok(found);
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

/// `<lib>/python3*/site-packages/onnxruntime/capi/libonnxruntime.so.1.31.1`, the first Python
/// directory in name order that has it.
fn find_in_venv_lib(lib: &Path) -> Option<PathBuf> {
    let entries = std::fs::read_dir(lib).ok()?;
    let mut pythons: Vec<PathBuf> = entries
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| {
            p.file_name()
                .and_then(|n| n.to_str())
                .is_some_and(|n| n.starts_with("python3"))
        })
        .collect();
    pythons.sort();
    pythons
        .into_iter()
        .map(|py| {
            py.join("site-packages")
                .join("onnxruntime")
                .join("capi")
                .join(DYLIB_NAME)
        })
        .find(|candidate| candidate.is_file())
}

struct Runtime {
    env: ort::environment::Environment,
    path: PathBuf,
}

static RUNTIME: OnceLock<Result<Runtime, Arc<RuntimeError>>> = OnceLock::new();

/// Loads the runtime (once per process). Later calls return the first outcome.
pub fn init(path: &Path) -> Result<PathBuf, OrtError> {
    let r = RUNTIME.get_or_init(|| {
        let start = || -> Result<ort::environment::Environment, RuntimeError> {
            Ok(ort::init_from(path)?.with_name("exogate").build()?)
        };
        Ok(Runtime {
            env: start().map_err(Arc::new)?,
            path: path.to_path_buf(),
        })
    });
    match r {
        Ok(rt) => Ok(rt.path.clone()),
        Err(source) => Err(OrtError::Load {
            path: path.to_path_buf(),
            source: source.clone(),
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
        let rt = match RUNTIME.get() {
            Some(Ok(rt)) => rt,
            _ => {
                return Err(OrtError::NotInitialised {
                    path: model.to_path_buf(),
                });
            }
        };
        let build = || -> Result<Session, ort::Error> {
            Session::builder(&rt.env)?
                .with_optimization_level(GraphOptimizationLevel::Level3)?
                .with_intra_threads(cfg.intra_threads.max(1))?
                .with_inter_threads(1)?
                .commit_from_file(model)
        };
        let session = build().map_err(|source| OrtError::Session {
            path: model.to_path_buf(),
            source,
        })?;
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
        self.run_batch(input, batch)
            .map_err(|e| InferError::Backend(Box::new(e)))
    }

    fn io(&self) -> &IoSpec {
        &self.io
    }
}

/// Opens the ONNX Runtime session of a bundle (its network, input name and window shape).
pub fn open_bundle(model: &GateModel, session: SessionConfig) -> Result<OrtBackend, OrtError> {
    OrtBackend::open(
        &model.onnx_path(),
        &model.manifest.onnx.input,
        model.channels(),
        model.window(),
        session,
    )
}

/// ONNX Runtime as the serving core's [`BackendFactory`]: every bundle opened as its own session
/// with this configuration.
#[derive(Debug, Clone, Copy, Default)]
pub struct OrtBackends {
    pub session: SessionConfig,
}

impl BackendFactory for OrtBackends {
    fn open(&self, model: &GateModel) -> Result<Box<dyn Backend>, BackendOpenError> {
        Ok(Box::new(open_bundle(model, self.session)?))
    }
}

impl OrtBackend {
    fn run_batch(&mut self, input: &[f32], batch: usize) -> Result<Vec<Tensor>, RunError> {
        let [c, w] = self.shape;
        if input.len() != batch * c * w {
            return Err(RunError::InputLength {
                got: input.len(),
                batch,
                channels: c,
                samples: w,
            });
        }
        let tensor = TensorRef::from_array_view(([batch, c, w], input))?;
        let outputs = self
            .session
            .run(ort::inputs![self.input.as_str() => tensor])?;
        let mut result = Vec::with_capacity(outputs.len());
        for (name, value) in &outputs {
            let (shape, data) =
                value
                    .try_extract_tensor::<f32>()
                    .map_err(|source| RunError::Output {
                        name: name.to_string(),
                        source,
                    })?;
            result.push(Tensor {
                name: name.to_string(),
                shape: shape.iter().map(|&d| d.max(0) as usize).collect(),
                data: data.to_vec(),
            });
        }
        Ok(result)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A fake wheel install: an empty `libonnxruntime.so.1.31.1` under `<root>/<venv>/lib/<python>/...`.
    fn fake_wheel(root: &Path, venv: &str, python: &str) -> PathBuf {
        let capi = root
            .join(venv)
            .join("lib")
            .join(python)
            .join("site-packages/onnxruntime/capi");
        std::fs::create_dir_all(&capi).expect("tempdir");
        std::fs::write(capi.join(DYLIB_NAME), b"").expect("write");
        capi.join(DYLIB_NAME)
    }

    fn temp_root(name: &str) -> PathBuf {
        let root = std::env::temp_dir().join(format!("exogate-ort-{name}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&root);
        std::fs::create_dir_all(&root).expect("tempdir");
        root
    }

    #[test]
    fn discovery_finds_the_venv_library_in_an_ancestor() {
        let root = temp_root("discover");
        let lib = fake_wheel(&root, ".venv", "python3.11");
        let deep = root.join("a/b/c");
        std::fs::create_dir_all(&deep).expect("tempdir");
        let found = discover_dylib(&[deep]).expect("found");
        assert_eq!(found, lib);
        std::fs::remove_dir_all(&root).expect("cleanup");
    }

    #[test]
    fn discovery_finds_the_ort_only_venv_in_an_ancestor() {
        let root = temp_root("discover-ort");
        let lib = fake_wheel(&root, ".venv-ort", "python3.12");
        let deep = root.join("a/b");
        std::fs::create_dir_all(&deep).expect("tempdir");
        let found = discover_dylib(&[deep]).expect("found");
        assert_eq!(found, lib);
        std::fs::remove_dir_all(&root).expect("cleanup");
    }

    #[test]
    fn discovery_prefers_the_ort_only_venv_then_the_nearest_directory() {
        let root = temp_root("discover-order");
        let full = fake_wheel(&root, ".venv", "python3.11");
        let ort_only = fake_wheel(&root, ".venv-ort", "python3.11");
        let found = discover_dylib(std::slice::from_ref(&root)).expect("found");
        assert_eq!(found, ort_only, "same directory: .venv-ort first");
        // A venv in a nearer directory wins over both.
        let sub = root.join("sub");
        let nearer = fake_wheel(&sub, ".venv", "python3.11");
        let found = discover_dylib(&[sub.join("x")]).expect("found");
        assert_eq!(found, nearer);
        // A .venv-ort without the library does not hide the .venv beside it.
        std::fs::remove_file(&ort_only).expect("remove");
        let found = discover_dylib(std::slice::from_ref(&root)).expect("found");
        assert_eq!(found, full);
        std::fs::remove_dir_all(&root).expect("cleanup");
    }

    #[test]
    fn discovery_failure_says_how_to_fix_it() {
        let root = temp_root("none");
        let err = discover_dylib(std::slice::from_ref(&root))
            .expect_err("nothing there")
            .to_string();
        assert!(
            err.contains("ORT_DYLIB_PATH") && err.contains("deploy/setup-ort.sh"),
            "{err}"
        );
        for venv in VENV_DIRS {
            let lib = root.join(venv).join("lib").display().to_string();
            assert!(err.contains(&lib), "{lib} not in {err}");
        }
        std::fs::remove_dir_all(&root).expect("cleanup");
    }

    /// A library that does not load gives [`OrtError::Load`] with the loader's error as its
    /// source, and sessions cannot open before the runtime does.
    #[test]
    fn a_runtime_that_does_not_load_keeps_the_reason() {
        let root = temp_root("no-runtime");
        let model = root.join("model.onnx");
        let e = OrtBackend::open(&model, "window", 2, 10, SessionConfig::default())
            .expect_err("no runtime");
        assert!(
            matches!(&e, OrtError::NotInitialised { path } if path == &model),
            "{e:?}"
        );
        assert!(
            e.to_string().ends_with("ONNX Runtime is not initialised"),
            "{e}"
        );
        // Not a library: dlopen refuses it. (This process never loads a real runtime.)
        let fake = fake_wheel(&root, ".venv", "python3.11");
        let e = init(&fake).expect_err("an empty file is no library");
        let OrtError::Load { path, source } = &e else {
            panic!("{e:?}")
        };
        assert_eq!(path, &fake);
        assert!(matches!(**source, RuntimeError::Library(_)), "{source:?}");
        assert!(
            e.to_string().starts_with(&format!(
                "cannot load ONNX Runtime from {}: ",
                fake.display()
            )),
            "{e}"
        );
        assert!(std::error::Error::source(&e).is_some());
        // The first outcome stands for the process.
        assert!(matches!(init(&fake), Err(OrtError::Load { .. })));
        std::fs::remove_dir_all(&root).expect("cleanup");
    }
}
