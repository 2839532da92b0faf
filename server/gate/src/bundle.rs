//! Loading and validating model bundles (`models/repository/<name>/<version>/`).

use std::path::{Path, PathBuf};
use std::sync::Arc;

use ndarray_npy::ReadNpyError;

use crate::infer::{Backend, InferError, IoSpec};
use crate::lof::{LofError, LofReference};
use crate::manifest::{Manifest, ManifestError, ScoreSpec};
use crate::score::{Scorer, ScorerError, ensemble_variance};
use crate::tcn::{TcnModel, TcnScratch, within_tolerance};

/// Why a bundle is refused. Every message starts with the bundle's directory.
#[derive(Debug, thiserror::Error)]
pub enum BundleError {
    #[error("{}: cannot read manifest.json: {source}", dir.display())]
    ReadManifest {
        dir: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("{}: manifest.json is malformed: {source}", dir.display())]
    MalformedManifest {
        dir: PathBuf,
        #[source]
        source: serde_json::Error,
    },
    #[error("{}: manifest.json: {source}", dir.display())]
    Manifest {
        dir: PathBuf,
        #[source]
        source: ManifestError,
    },
    #[error("{}: {file} is missing", dir.display())]
    MissingOnnx { dir: PathBuf, file: String },
    #[error("{}: LOF reference {file} is missing", dir.display())]
    MissingLofReference { dir: PathBuf, file: String },
    #[error("{}: LOF reference {file}: {source}", dir.display())]
    LofReference {
        dir: PathBuf,
        file: String,
        #[source]
        source: Box<LofError>,
    },
    #[error("{}: {source}", dir.display())]
    Scorer {
        dir: PathBuf,
        #[source]
        source: ScorerError,
    },
    #[error("{}: golden inputs {file}: {source} (expected float32 [n, channels, window])", dir.display())]
    ReadGoldenInputs {
        dir: PathBuf,
        file: String,
        #[source]
        source: ReadNpyError,
    },
    #[error("{}: golden scores {file}: {source} (expected float64 [n])", dir.display())]
    ReadGoldenScores {
        dir: PathBuf,
        file: String,
        #[source]
        source: ReadNpyError,
    },
    #[error(
        "{}: golden inputs have shape [{n}, {c}, {w}], the manifest says [n, {channels}, {window}]",
        dir.display()
    )]
    GoldenShape {
        dir: PathBuf,
        n: usize,
        c: usize,
        w: usize,
        channels: usize,
        window: usize,
    },
    #[error("{}: {inputs} golden inputs but {scores} golden scores", dir.display())]
    GoldenCount {
        dir: PathBuf,
        inputs: usize,
        scores: usize,
    },
    #[error("{}: golden tolerances must be non-negative", dir.display())]
    GoldenTolerance { dir: PathBuf, rtol: f64, atol: f64 },
    #[error("{}: model.onnx has no input {input:?} (it has {inputs:?})", dir.display())]
    NoInput {
        dir: PathBuf,
        input: String,
        inputs: Vec<String>,
    },
    #[error(
        "{}: model.onnx input {input:?} has shape {}, the manifest says [batch, {channels}, {window}]",
        dir.display(),
        fmt_shape(shape)
    )]
    InputShape {
        dir: PathBuf,
        input: String,
        shape: Vec<Option<usize>>,
        channels: usize,
        window: usize,
    },
    #[error("{}: model.onnx has no output {output:?} (it has {outputs:?})", dir.display())]
    NoOutput {
        dir: PathBuf,
        output: String,
        outputs: Vec<String>,
    },
    #[error(
        "{}: model.onnx output {output:?} has shape {}, the manifest implies {}",
        dir.display(),
        fmt_shape(shape),
        fmt_shape(expected)
    )]
    OutputShape {
        dir: PathBuf,
        output: String,
        shape: Vec<Option<usize>>,
        expected: Vec<Option<usize>>,
    },
    /// The golden vectors did not run through the network and the score head.
    #[error("{}: golden vectors: {source}", dir.display())]
    GoldenRun {
        dir: PathBuf,
        #[source]
        source: InferError,
    },
    #[error(
        "{}: golden vector {index} scored {got}, expected {expected} (tolerance {tol:.3e})",
        dir.display()
    )]
    Golden {
        dir: PathBuf,
        index: usize,
        got: f64,
        expected: f64,
        tol: f64,
    },
}

impl BundleError {
    /// The bundle directory the error is about.
    pub fn dir(&self) -> &Path {
        match self {
            Self::ReadManifest { dir, .. }
            | Self::MalformedManifest { dir, .. }
            | Self::Manifest { dir, .. }
            | Self::MissingOnnx { dir, .. }
            | Self::MissingLofReference { dir, .. }
            | Self::LofReference { dir, .. }
            | Self::Scorer { dir, .. }
            | Self::ReadGoldenInputs { dir, .. }
            | Self::ReadGoldenScores { dir, .. }
            | Self::GoldenShape { dir, .. }
            | Self::GoldenCount { dir, .. }
            | Self::GoldenTolerance { dir, .. }
            | Self::NoInput { dir, .. }
            | Self::InputShape { dir, .. }
            | Self::NoOutput { dir, .. }
            | Self::OutputShape { dir, .. }
            | Self::GoldenRun { dir, .. }
            | Self::Golden { dir, .. } => dir,
        }
    }
}

/// Why a bundle's incremental weights do not stand in for its network ([`TcnModel::verify`]).
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum TcnVerifyError {
    #[error("incremental weights take {weights} channels, the model {model}")]
    Channels { weights: usize, model: usize },
    #[error(
        "incremental weights have {weights_branches} x {weights_heads} outputs, the score head {branches} x {heads}"
    )]
    Outputs {
        weights_branches: usize,
        weights_heads: usize,
        branches: usize,
        heads: usize,
    },
    #[error("incremental mode needs the ensemble_variance head")]
    Head,
    #[error(
        "receptive field {field} exceeds the window {window}: streaming would not equal the padded window"
    )]
    ReceptiveField { field: usize, window: usize },
    #[error(
        "golden window {index}: incremental score {got:.6e}, full-window {expected:.6e} (beyond 1e-4 relative)"
    )]
    Golden {
        index: usize,
        got: f64,
        expected: f64,
    },
}

/// Golden vectors: raw windows `[n, channels, window]` and their expected raw scores.
#[derive(Debug, Clone)]
pub struct Golden {
    pub inputs: Vec<f32>,
    pub n: usize,
    pub scores: Vec<f64>,
}

/// Whether a model can be evaluated sample by sample (see [`crate::tcn`]).
#[derive(Debug, Clone)]
pub enum Incremental {
    /// Verified against the golden vectors: largest relative deviation.
    Ready {
        model: Arc<TcnModel>,
        max_deviation: f64,
    },
    /// The bundle has incremental weights but they failed to load or to match: full-window mode.
    Refused(String),
    /// The bundle has none (not an ensemble, or exported without them): full-window mode.
    Unavailable,
}

impl Incremental {
    pub fn mode(&self) -> &'static str {
        match self {
            Self::Ready { .. } => "incremental",
            Self::Refused(_) | Self::Unavailable => "full-window",
        }
    }
    pub fn model(&self) -> Option<&Arc<TcnModel>> {
        match self {
            Self::Ready { model, .. } => Some(model),
            _ => None,
        }
    }
}

/// Everything the gate needs to score with one model version, shared by all its streams.
#[derive(Debug)]
pub struct GateModel {
    pub dir: PathBuf,
    pub manifest: Manifest,
    pub scorer: Scorer,
    /// Per-channel mean and 1/std as f32, for standardisation ([`GateModel::standardise`]).
    pub mean: Vec<f32>,
    pub inv_std: Vec<f32>,
    pub golden: Golden,
    pub incremental: Incremental,
}

/// Why a backend did not open (the runtime's own error, kept as the source).
pub type BackendOpenError = Box<dyn std::error::Error + Send + Sync>;

/// How a bundle's network is opened for inference: the one way the serving core reaches a
/// runtime, so that it links none (ONNX Runtime's is `exogate_ort::OrtBackends`; a test's wraps
/// it to inject faults).
pub trait BackendFactory: Send + Sync + std::fmt::Debug {
    /// Opens `model`'s network.
    fn open(&self, model: &GateModel) -> Result<Box<dyn Backend>, BackendOpenError>;

    /// What serves a version once its golden vectors passed on `backend`: `backend` itself for
    /// a runtime; a test's factory wraps it here, so that faults reach serving, not the check.
    fn serving(&self, backend: Box<dyn Backend>) -> Box<dyn Backend> {
        backend
    }
}

impl GateModel {
    pub fn channels(&self) -> usize {
        self.manifest.channels.len()
    }
    pub fn window(&self) -> usize {
        self.manifest.window
    }
    /// Values per window (channels x samples).
    pub fn window_len(&self) -> usize {
        self.channels() * self.window()
    }
    pub fn onnx_path(&self) -> PathBuf {
        self.dir.join(&self.manifest.onnx.file)
    }

    /// Loads `manifest.json` and the files it names; checks everything that needs no network.
    pub fn load(dir: impl AsRef<Path>) -> Result<Self, BundleError> {
        let dir = dir.as_ref();
        let path = dir.join("manifest.json");
        let dir_buf = || dir.to_path_buf();
        let text = std::fs::read_to_string(&path).map_err(|source| BundleError::ReadManifest {
            dir: dir_buf(),
            source,
        })?;
        let manifest: Manifest =
            serde_json::from_str(&text).map_err(|source| BundleError::MalformedManifest {
                dir: dir_buf(),
                source,
            })?;
        manifest.check().map_err(|source| BundleError::Manifest {
            dir: dir_buf(),
            source,
        })?;
        let onnx = dir.join(&manifest.onnx.file);
        if !onnx.is_file() {
            return Err(BundleError::MissingOnnx {
                dir: dir_buf(),
                file: manifest.onnx.file.clone(),
            });
        }
        let lof = match &manifest.score {
            ScoreSpec::Lof {
                reference,
                latent_dim,
                k,
                ..
            } => {
                let p = dir.join(reference);
                if !p.is_file() {
                    return Err(BundleError::MissingLofReference {
                        dir: dir_buf(),
                        file: reference.clone(),
                    });
                }
                Some(Arc::new(
                    LofReference::from_npy(&p, *latent_dim, *k).map_err(|source| {
                        BundleError::LofReference {
                            dir: dir_buf(),
                            file: reference.clone(),
                            source: Box::new(source),
                        }
                    })?,
                ))
            }
            _ => None,
        };
        let scorer = Scorer::new(&manifest.score, lof).map_err(|source| BundleError::Scorer {
            dir: dir_buf(),
            source,
        })?;
        let golden = load_golden(dir, &manifest)?;
        let mean = manifest.scaler.mean.iter().map(|&m| m as f32).collect();
        let inv_std = manifest
            .scaler
            .std
            .iter()
            .map(|&s| (1.0 / s) as f32)
            .collect();
        let mut model = Self {
            dir: dir.to_path_buf(),
            manifest,
            scorer,
            mean,
            inv_std,
            golden,
            incremental: Incremental::Unavailable,
        };
        if let Some(spec) = model.manifest.incremental.clone() {
            model.incremental = match TcnModel::load(dir, &spec) {
                Err(e) => Incremental::Refused(e.to_string()),
                Ok(tcn) => match tcn.verify(&model) {
                    Ok(max_deviation) => Incremental::Ready {
                        model: Arc::new(tcn),
                        max_deviation,
                    },
                    Err(e) => Incremental::Refused(e.to_string()),
                },
            };
        }
        Ok(model)
    }

    /// Checks the network's declared inputs and outputs against the manifest.
    pub fn check_io(&self, io: &IoSpec) -> Result<(), BundleError> {
        let m = &self.manifest;
        let want_in = [None, Some(self.channels()), Some(self.window())];
        let Some((_, shape)) = io.inputs.iter().find(|(n, _)| *n == m.onnx.input) else {
            return Err(BundleError::NoInput {
                dir: self.dir.clone(),
                input: m.onnx.input.clone(),
                inputs: io.inputs.iter().map(|(n, _)| n.clone()).collect(),
            });
        };
        if !shape_matches(shape, &want_in) {
            return Err(BundleError::InputShape {
                dir: self.dir.clone(),
                input: m.onnx.input.clone(),
                shape: shape.clone(),
                channels: self.channels(),
                window: self.window(),
            });
        }
        let out = m.score.output();
        let Some((_, shape)) = io.outputs.iter().find(|(n, _)| n == out) else {
            return Err(BundleError::NoOutput {
                dir: self.dir.clone(),
                output: out.to_string(),
                outputs: io.outputs.iter().map(|(n, _)| n.clone()).collect(),
            });
        };
        let mut want: Vec<Option<usize>> = vec![None];
        want.extend(m.score.output_shape().into_iter().map(Some));
        if !shape_matches(shape, &want) {
            return Err(BundleError::OutputShape {
                dir: self.dir.clone(),
                output: out.to_string(),
                shape: shape.clone(),
                expected: want,
            });
        }
        Ok(())
    }

    /// Standardises one raw sample `v` of channel `ch`: `(v - mean[ch]) * inv_std[ch]`, in f32,
    /// with `inv_std = 1 / std` computed in f64 from the manifest's scaler and rounded to f32 once
    /// at load (a multiplication, not a division by `std`). Every standardised value the gate
    /// feeds a model comes from here, so the window path, the incremental path and the golden
    /// check agree to the bit.
    #[inline]
    pub fn standardise(&self, ch: usize, v: f32) -> f32 {
        (v - self.mean[ch]) * self.inv_std[ch]
    }

    /// Standardises a raw window given sample-major (`[window, channels]`, as devices send it)
    /// into the network's channel-major layout `[channels, window]`.
    pub fn standardise_into(&self, samples_major: &[f32], out: &mut [f32]) {
        let c = self.channels();
        let w = self.window();
        debug_assert_eq!(samples_major.len(), c * w);
        debug_assert_eq!(out.len(), c * w);
        for (t, row) in samples_major.chunks_exact(c).enumerate() {
            for (ch, &v) in row.iter().enumerate() {
                out[ch * w + t] = self.standardise(ch, v);
            }
        }
    }

    /// Standardises a channel-major raw window (`[channels, window]`) in place.
    pub fn standardise_channel_major(&self, window: &mut [f32]) {
        let w = self.window();
        for (ch, row) in window.chunks_exact_mut(w).enumerate() {
            for v in row {
                *v = self.standardise(ch, *v);
            }
        }
    }

    /// Runs the golden vectors through standardisation, the backend and the score head; refuses the
    /// bundle when a score is out of tolerance. Returns the largest absolute deviation.
    pub fn verify_golden(&self, backend: &mut dyn Backend) -> Result<f64, BundleError> {
        self.check_io(backend.io())?;
        let g = &self.golden;
        let mut input = g.inputs.clone();
        for w in input.chunks_exact_mut(self.window_len()) {
            self.standardise_channel_major(w);
        }
        let run_error = |source| BundleError::GoldenRun {
            dir: self.dir.clone(),
            source,
        };
        let outputs = backend.run(&input, g.n).map_err(run_error)?;
        let got = self.scorer.scores(&outputs, g.n).map_err(run_error)?;
        let (rtol, atol) = (self.manifest.golden.rtol, self.manifest.golden.atol);
        let mut worst: f64 = 0.0;
        for (index, (&got, &expected)) in got.iter().zip(&g.scores).enumerate() {
            let tol = atol + rtol * expected.abs();
            let dev = (got - expected).abs();
            // NaN deviations fail too.
            if dev.is_nan() || dev > tol {
                return Err(BundleError::Golden {
                    dir: self.dir.clone(),
                    index,
                    got,
                    expected,
                    tol,
                });
            }
            worst = worst.max(dev);
        }
        Ok(worst)
    }
}

/// The incremental check lives here, beside the golden check, so that `tcn` needs nothing of
/// `bundle`.
impl TcnModel {
    /// Streams each golden window (raw, channel-major `[C, W]`) sample by sample through a fresh
    /// state and compares the ensemble-variance score at its last sample with the golden
    /// (full-window ONNX) score. Returns the largest relative deviation, or why it is refused.
    pub fn verify(&self, model: &GateModel) -> Result<f64, TcnVerifyError> {
        let m = &model.manifest;
        let c = m.channels.len();
        let w = m.window;
        if self.spec.channels != c {
            return Err(TcnVerifyError::Channels {
                weights: self.spec.channels,
                model: c,
            });
        }
        match &m.score {
            ScoreSpec::EnsembleVariance {
                branches, heads, ..
            } => {
                if *branches != self.spec.branches || *heads != self.spec.heads {
                    return Err(TcnVerifyError::Outputs {
                        weights_branches: self.spec.branches,
                        weights_heads: self.spec.heads,
                        branches: *branches,
                        heads: *heads,
                    });
                }
            }
            _ => return Err(TcnVerifyError::Head),
        }
        if self.spec.receptive_field() > w {
            return Err(TcnVerifyError::ReceptiveField {
                field: self.spec.receptive_field(),
                window: w,
            });
        }
        let g = &model.golden;
        let mut scratch = TcnScratch::default();
        let mut worst: f64 = 0.0;
        for (i, win) in g.inputs.chunks_exact(c * w).enumerate() {
            let mut state = self.new_state();
            let mut samples = vec![0.0f32; c * w];
            for t in 0..w {
                for ch in 0..c {
                    samples[t * c + ch] = model.standardise(ch, win[ch * w + t]);
                }
            }
            let out = self.advance(&mut state, &samples, &mut scratch);
            let got = ensemble_variance(&out, self.spec.branches, self.spec.heads);
            let want = g.scores[i];
            if !within_tolerance(got, want) {
                return Err(TcnVerifyError::Golden {
                    index: i,
                    got,
                    expected: want,
                });
            }
            worst = worst.max((got - want).abs() / want.abs().max(1e-3));
        }
        Ok(worst)
    }
}

fn shape_matches(got: &[Option<usize>], want: &[Option<usize>]) -> bool {
    got.len() == want.len()
        && got.iter().zip(want).all(|(g, w)| match (g, w) {
            (Some(g), Some(w)) => g == w,
            // A dynamic axis in the ONNX file is fine where we need a fixed size; the run
            // itself checks the actual output shape.
            _ => true,
        })
}

fn fmt_shape(s: &[Option<usize>]) -> String {
    let parts: Vec<String> = s
        .iter()
        .map(|d| d.map_or_else(|| "?".to_string(), |d| d.to_string()))
        .collect();
    format!("[{}]", parts.join(", "))
}

fn load_golden(dir: &Path, m: &Manifest) -> Result<Golden, BundleError> {
    use ndarray::{Array1, Array3};
    use ndarray_npy::read_npy;
    let ip = dir.join(&m.golden.inputs);
    let sp = dir.join(&m.golden.scores);
    let inputs: Array3<f32> = read_npy(&ip).map_err(|source| BundleError::ReadGoldenInputs {
        dir: dir.to_path_buf(),
        file: m.golden.inputs.clone(),
        source,
    })?;
    let scores: Array1<f64> = read_npy(&sp).map_err(|source| BundleError::ReadGoldenScores {
        dir: dir.to_path_buf(),
        file: m.golden.scores.clone(),
        source,
    })?;
    let (n, c, w) = inputs.dim();
    if c != m.channels.len() || w != m.window {
        return Err(BundleError::GoldenShape {
            dir: dir.to_path_buf(),
            n,
            c,
            w,
            channels: m.channels.len(),
            window: m.window,
        });
    }
    if n == 0 || scores.len() != n {
        return Err(BundleError::GoldenCount {
            dir: dir.to_path_buf(),
            inputs: n,
            scores: scores.len(),
        });
    }
    if !(m.golden.rtol >= 0.0 && m.golden.atol >= 0.0) {
        return Err(BundleError::GoldenTolerance {
            dir: dir.to_path_buf(),
            rtol: m.golden.rtol,
            atol: m.golden.atol,
        });
    }
    Ok(Golden {
        inputs: inputs.as_standard_layout().iter().copied().collect(),
        n,
        scores: scores.to_vec(),
    })
}

#[cfg(test)]
mod tests {
    use std::error::Error as _;

    use super::*;
    use crate::manifest::TcnSpec;

    /// A copy of `models/repository/<name>/1` in a temporary directory, to break.
    fn copy_bundle(name: &str) -> tempfile::TempDir {
        let src = Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("../../models/repository")
            .join(name)
            .join("1");
        let dir = tempfile::tempdir().expect("tempdir");
        for e in std::fs::read_dir(&src).expect("the bundle is in the repository") {
            let e = e.expect("entry");
            std::fs::copy(e.path(), dir.path().join(e.file_name())).expect("copy");
        }
        dir
    }

    fn edit_manifest(dir: &Path, edit: impl FnOnce(&mut serde_json::Value)) {
        let path = dir.join("manifest.json");
        let mut m: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(&path).expect("read")).expect("json");
        edit(&mut m);
        std::fs::write(&path, m.to_string()).expect("write");
    }

    fn load_err(dir: &Path) -> BundleError {
        GateModel::load(dir).expect_err("the bundle is broken")
    }

    #[test]
    fn a_bad_manifest_gives_the_typed_error_with_its_source() {
        let b = copy_bundle("gan");
        assert!(GateModel::load(b.path()).is_ok(), "the copy loads");
        edit_manifest(b.path(), |m| m["format_version"] = 2.into());
        let e = load_err(b.path());
        assert!(
            matches!(
                &e,
                BundleError::Manifest {
                    source: ManifestError::FormatVersion(2),
                    ..
                }
            ),
            "{e:?}"
        );
        assert_eq!(e.dir(), b.path());
        assert_eq!(
            e.to_string(),
            format!(
                "{}: manifest.json: format_version 2 is not supported (this server reads 1)",
                b.path().display()
            )
        );
        let source = e.source().and_then(|s| s.downcast_ref::<ManifestError>());
        assert_eq!(source, Some(&ManifestError::FormatVersion(2)));

        edit_manifest(b.path(), |m| {
            m["format_version"] = 1.into();
            m["median_filter"] = serde_json::json!({"seconds": 0});
        });
        let e = load_err(b.path());
        assert!(matches!(e, BundleError::MalformedManifest { .. }), "{e:?}");
        assert!(e.to_string().contains("manifest.json is malformed"), "{e}");
        assert!(e.to_string().contains("must be positive"), "{e}");
        assert!(e.source().is_some_and(|s| s.is::<serde_json::Error>()));

        std::fs::write(b.path().join("manifest.json"), "{ not json").expect("write");
        assert!(matches!(
            load_err(b.path()),
            BundleError::MalformedManifest { .. }
        ));
        std::fs::remove_file(b.path().join("manifest.json")).expect("remove");
        let e = load_err(b.path());
        assert!(
            matches!(&e, BundleError::ReadManifest { source, .. } if source.kind() == std::io::ErrorKind::NotFound),
            "{e:?}"
        );
    }

    #[test]
    fn missing_and_mismatched_files_give_their_variants() {
        let b = copy_bundle("gan");
        std::fs::remove_file(b.path().join("model.onnx")).expect("remove");
        let e = load_err(b.path());
        assert!(
            matches!(&e, BundleError::MissingOnnx { file, .. } if file == "model.onnx"),
            "{e:?}"
        );
        assert!(e.to_string().ends_with(": model.onnx is missing"), "{e}");

        let b = copy_bundle("gan");
        let scores = ndarray::Array1::<f64>::zeros(3);
        ndarray_npy::write_npy(b.path().join("golden_scores.npy"), &scores).expect("write");
        let e = load_err(b.path());
        assert!(
            matches!(
                e,
                BundleError::GoldenCount {
                    inputs: 32,
                    scores: 3,
                    ..
                }
            ),
            "{e:?}"
        );

        std::fs::write(b.path().join("golden_inputs.npy"), b"not npy").expect("write");
        let e = load_err(b.path());
        assert!(matches!(e, BundleError::ReadGoldenInputs { .. }), "{e:?}");
        assert!(e.source().is_some_and(|s| s.is::<ReadNpyError>()));
        assert!(
            e.to_string()
                .contains("(expected float32 [n, channels, window])"),
            "{e}"
        );
    }

    #[test]
    fn a_bad_lof_reference_gives_its_variant() {
        let b = copy_bundle("ae-lof");
        let wide = ndarray::Array2::<f64>::zeros((40, 5));
        ndarray_npy::write_npy(b.path().join("lof_reference.npy"), &wide).expect("write");
        let e = load_err(b.path());
        let BundleError::LofReference { file, source, .. } = &e else {
            panic!("{e:?}")
        };
        assert_eq!(file, "lof_reference.npy");
        assert!(
            matches!(
                **source,
                LofError::FileShape {
                    m: 40,
                    cols: 5,
                    dim: 28,
                    ..
                }
            ),
            "{source:?}"
        );
        assert!(
            e.source()
                .is_some_and(|s| s.to_string() == source.to_string())
        );
        assert!(
            e.to_string().contains("shape [40, 5], expected [m, 30]"),
            "{e}"
        );
        std::fs::remove_file(b.path().join("lof_reference.npy")).expect("remove");
        assert!(matches!(
            load_err(b.path()),
            BundleError::MissingLofReference { .. }
        ));
    }

    #[test]
    fn check_io_names_the_mismatch() {
        let b = copy_bundle("gan");
        let model = GateModel::load(b.path()).expect("loads");
        let input = model.manifest.onnx.input.clone();
        let io = |inputs: Vec<(&str, Vec<Option<usize>>)>,
                  outputs: Vec<(&str, Vec<Option<usize>>)>| {
            let named = |v: Vec<(&str, Vec<Option<usize>>)>| {
                v.into_iter().map(|(n, s)| (n.to_string(), s)).collect()
            };
            IoSpec {
                inputs: named(inputs),
                outputs: named(outputs),
            }
        };
        let good_in = vec![None, Some(16), Some(175)];
        let good = io(
            vec![(&input, good_in.clone())],
            vec![("d", vec![None, Some(1)])],
        );
        assert!(model.check_io(&good).is_ok());
        let e = model
            .check_io(&io(vec![("x", good_in.clone())], vec![]))
            .expect_err("no such input");
        assert!(
            matches!(&e, BundleError::NoInput { inputs, .. } if inputs == &["x".to_string()]),
            "{e:?}"
        );
        let e = model
            .check_io(&io(vec![(&input, vec![None, Some(15), Some(175)])], vec![]))
            .expect_err("wrong input shape");
        assert!(matches!(e, BundleError::InputShape { .. }), "{e:?}");
        assert!(
            e.to_string()
                .contains("has shape [?, 15, 175], the manifest says [batch, 16, 175]"),
            "{e}"
        );
        let e = model
            .check_io(&io(
                vec![(&input, good_in)],
                vec![("d", vec![None, Some(2)])],
            ))
            .expect_err("wrong output shape");
        assert!(matches!(e, BundleError::OutputShape { .. }), "{e:?}");
        assert!(
            e.to_string()
                .ends_with("model.onnx output \"d\" has shape [?, 2], the manifest implies [?, 1]"),
            "{e}"
        );
    }

    fn tcn(channels: usize, branches: usize, kernel: usize) -> TcnModel {
        let spec = TcnSpec {
            kind: "tcn".into(),
            weights: "tcn_weights.npy".into(),
            branches,
            heads: 1,
            channels,
            filters: 2,
            kernel,
            dilations: vec![1, 2],
            order: "conv_relu_bn".into(),
            tanh: true,
        };
        let n = spec.expected_len();
        TcnModel::from_flat(spec, &vec![0.01; n]).unwrap_or_else(|e| panic!("{e}"))
    }

    #[test]
    fn incremental_verification_says_why_it_refuses() {
        let b = copy_bundle("gan");
        let mut model = GateModel::load(b.path()).expect("loads");
        assert!(matches!(model.incremental, Incremental::Unavailable));
        assert_eq!(
            tcn(3, 2, 2).verify(&model),
            Err(TcnVerifyError::Channels {
                weights: 3,
                model: 16
            })
        );
        assert_eq!(tcn(16, 2, 2).verify(&model), Err(TcnVerifyError::Head));
        model.manifest.score = ScoreSpec::EnsembleVariance {
            output: "d".into(),
            branches: 2,
            heads: 1,
        };
        let e = tcn(16, 3, 2).verify(&model).expect_err("3 branches, not 2");
        assert_eq!(
            e.to_string(),
            "incremental weights have 3 x 1 outputs, the score head 2 x 1"
        );
        assert_eq!(
            tcn(16, 2, 60).verify(&model),
            Err(TcnVerifyError::ReceptiveField {
                field: 178,
                window: 175
            })
        );
        // Identical branches: variance 0, far from the discriminator's golden scores.
        let e = tcn(16, 2, 2).verify(&model).expect_err("other scores");
        assert!(
            matches!(e, TcnVerifyError::Golden { index: 0, got, .. } if got == 0.0),
            "{e:?}"
        );
        assert!(
            e.to_string().contains("golden window 0: incremental score"),
            "{e}"
        );
    }

    #[test]
    fn unusable_incremental_weights_are_refused_with_the_reason() {
        let b = copy_bundle("ensemble-gait-phase");
        let w = ndarray::Array1::<f32>::zeros(10);
        ndarray_npy::write_npy(b.path().join("tcn_weights.npy"), &w).expect("write");
        let model = GateModel::load(b.path()).expect("loads in full-window mode");
        let Incremental::Refused(why) = &model.incremental else {
            panic!("{:?}", model.incremental)
        };
        assert!(
            why.ends_with("tcn_weights.npy: incremental spec: 10 weights, the spec implies 321524"),
            "{why}"
        );
        std::fs::remove_file(b.path().join("tcn_weights.npy")).expect("remove");
        let model = GateModel::load(b.path()).expect("loads in full-window mode");
        assert_eq!(model.incremental.mode(), "full-window");
        let spec = model.manifest.incremental.clone().expect("spec");
        let e = TcnModel::load(b.path(), &spec).expect_err("no file");
        assert!(matches!(e, crate::tcn::TcnError::Read { .. }), "{e:?}");
        assert!(e.source().is_some_and(|s| s.is::<ReadNpyError>()));
    }
}
