//! Loading and validating model bundles (`models/repository/<name>/<version>/`).

use std::path::{Path, PathBuf};
use std::sync::Arc;

use crate::infer::{Backend, IoSpec};
use crate::lof::LofReference;
use crate::manifest::{Manifest, ScoreSpec};
use crate::score::Scorer;
use crate::tcn::TcnModel;

#[derive(Debug, thiserror::Error)]
pub enum BundleError {
    #[error("{dir}: {what}")]
    Invalid { dir: PathBuf, what: String },
    #[error("{dir}: golden vector {index} scored {got}, expected {expected} (tolerance {tol:.3e})")]
    Golden {
        dir: PathBuf,
        index: usize,
        got: f64,
        expected: f64,
        tol: f64,
    },
}

fn invalid(dir: &Path, what: impl Into<String>) -> BundleError {
    BundleError::Invalid {
        dir: dir.to_path_buf(),
        what: what.into(),
    }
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
        let text = std::fs::read_to_string(&path)
            .map_err(|e| invalid(dir, format!("cannot read manifest.json: {e}")))?;
        let manifest: Manifest = serde_json::from_str(&text)
            .map_err(|e| invalid(dir, format!("manifest.json is malformed: {e}")))?;
        manifest
            .check()
            .map_err(|e| invalid(dir, format!("manifest.json: {e}")))?;
        let onnx = dir.join(&manifest.onnx.file);
        if !onnx.is_file() {
            return Err(invalid(dir, format!("{} is missing", manifest.onnx.file)));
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
                    return Err(invalid(
                        dir,
                        format!("LOF reference {reference} is missing"),
                    ));
                }
                Some(Arc::new(
                    LofReference::from_npy(&p, *latent_dim, *k)
                        .map_err(|e| invalid(dir, format!("LOF reference {reference}: {e}")))?,
                ))
            }
            _ => None,
        };
        let scorer = Scorer::new(&manifest.score, lof).map_err(|e| invalid(dir, e))?;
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
                    Err(e) => Incremental::Refused(e),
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
            return Err(invalid(
                &self.dir,
                format!(
                    "model.onnx has no input {:?} (it has {:?})",
                    m.onnx.input,
                    io.inputs.iter().map(|(n, _)| n).collect::<Vec<_>>()
                ),
            ));
        };
        if !shape_matches(shape, &want_in) {
            return Err(invalid(
                &self.dir,
                format!(
                    "model.onnx input {:?} has shape {}, the manifest says [batch, {}, {}]",
                    m.onnx.input,
                    fmt_shape(shape),
                    self.channels(),
                    self.window()
                ),
            ));
        }
        let out = m.score.output();
        let Some((_, shape)) = io.outputs.iter().find(|(n, _)| n == out) else {
            return Err(invalid(
                &self.dir,
                format!(
                    "model.onnx has no output {out:?} (it has {:?})",
                    io.outputs.iter().map(|(n, _)| n).collect::<Vec<_>>()
                ),
            ));
        };
        let mut want: Vec<Option<usize>> = vec![None];
        want.extend(m.score.output_shape().into_iter().map(Some));
        if !shape_matches(shape, &want) {
            return Err(invalid(
                &self.dir,
                format!(
                    "model.onnx output {out:?} has shape {}, the manifest implies {}",
                    fmt_shape(shape),
                    fmt_shape(&want)
                ),
            ));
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
        let outputs = backend
            .run(&input, g.n)
            .map_err(|e| invalid(&self.dir, format!("golden vectors: {e}")))?;
        let got = self
            .scorer
            .scores(&outputs, g.n)
            .map_err(|e| invalid(&self.dir, format!("golden vectors: {e}")))?;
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
    let inputs: Array3<f32> = read_npy(&ip).map_err(|e| {
        invalid(
            dir,
            format!(
                "golden inputs {}: {e} (expected float32 [n, channels, window])",
                m.golden.inputs
            ),
        )
    })?;
    let scores: Array1<f64> = read_npy(&sp).map_err(|e| {
        invalid(
            dir,
            format!(
                "golden scores {}: {e} (expected float64 [n])",
                m.golden.scores
            ),
        )
    })?;
    let (n, c, w) = inputs.dim();
    if c != m.channels.len() || w != m.window {
        return Err(invalid(
            dir,
            format!(
                "golden inputs have shape [{n}, {c}, {w}], the manifest says [n, {}, {}]",
                m.channels.len(),
                m.window
            ),
        ));
    }
    if n == 0 || scores.len() != n {
        return Err(invalid(
            dir,
            format!("{n} golden inputs but {} golden scores", scores.len()),
        ));
    }
    if !(m.golden.rtol >= 0.0 && m.golden.atol >= 0.0) {
        return Err(invalid(dir, "golden tolerances must be non-negative"));
    }
    Ok(Golden {
        inputs: inputs.as_standard_layout().iter().copied().collect(),
        n,
        scores: scores.to_vec(),
    })
}
