//! `manifest.json` of a model bundle (see `models/BUNDLE.md`, the contract with the training
//! pipeline).

use serde::{Deserialize, Serialize};

/// The four uncertainty-estimator architectures.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Architecture {
    EnsembleGaitPhase,
    EnsembleSynthetic,
    AeLof,
    Gan,
}

impl Architecture {
    pub fn as_str(self) -> &'static str {
        match self {
            Self::EnsembleGaitPhase => "ensemble-gait-phase",
            Self::EnsembleSynthetic => "ensemble-synthetic",
            Self::AeLof => "ae-lof",
            Self::Gan => "gan",
        }
    }
}

impl std::fmt::Display for Architecture {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

/// One input channel: name, unit and physical valid range (the sensor's rails).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ChannelSpec {
    pub name: String,
    pub unit: String,
    pub min: f64,
    pub max: f64,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Scaler {
    pub mean: Vec<f64>,
    pub std: Vec<f64>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct OnnxSpec {
    pub file: String,
    pub input: String,
}

/// The scoring head: how a raw score is computed from the network's outputs.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "head", rename_all = "snake_case")]
pub enum ScoreSpec {
    /// Mean over heads of the population variance (ddof 0) across branches.
    EnsembleVariance {
        output: String,
        branches: usize,
        heads: usize,
    },
    /// Local Outlier Factor of the latent (scikit-learn novelty mode).
    Lof {
        output: String,
        latent_dim: usize,
        k: usize,
        reference: String,
        #[serde(default, skip_serializing_if = "Option::is_none")]
        subsample: Option<serde_json::Value>,
    },
    /// 1 - D(x) of a discriminator.
    OneMinusD { output: String },
}

impl ScoreSpec {
    /// Name of the ONNX output the head reads.
    pub fn output(&self) -> &str {
        match self {
            Self::EnsembleVariance { output, .. }
            | Self::Lof { output, .. }
            | Self::OneMinusD { output } => output,
        }
    }

    /// Expected shape of that output, batch axis excluded.
    pub fn output_shape(&self) -> Vec<usize> {
        match self {
            Self::EnsembleVariance {
                branches, heads, ..
            } => vec![*branches, *heads],
            Self::Lof { latent_dim, .. } => vec![*latent_dim],
            Self::OneMinusD { .. } => vec![1],
        }
    }
}

/// Median filter length: `round(length * at_hop / hop)` scores at a stream hop of `hop` samples.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct MedianSpec {
    pub length: usize,
    pub at_hop: usize,
}

impl MedianSpec {
    /// Filter length for a stream evaluated every `hop` samples (at least 1).
    pub fn length_at(&self, hop: usize) -> usize {
        crate::median::hop_len(self.length, self.at_hop, hop)
    }
}

/// Calibration of the filtered score into p(OOD).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum Calibration {
    /// p = 1 / (1 + exp(-s (f - threshold))).
    Logistic { steepness: f64 },
    /// p = f (the score is already a probability, e.g. 1 - D(x)).
    Identity,
}

impl Calibration {
    pub fn p_ood(&self, filtered: f64, threshold: f64) -> f64 {
        match *self {
            Self::Logistic { steepness } => {
                1.0 / (1.0 + (-steepness * (filtered - threshold)).exp())
            }
            Self::Identity => filtered.clamp(0.0, 1.0),
        }
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct GoldenSpec {
    pub inputs: String,
    pub scores: String,
    pub rtol: f64,
    pub atol: f64,
}

/// The whole manifest. Unknown keys are ignored; `provenance` and `evaluation` are kept verbatim.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Manifest {
    pub format: String,
    pub format_version: u32,
    pub name: String,
    pub version: u32,
    pub architecture: Architecture,
    pub sample_rate_hz: f64,
    pub window: usize,
    pub channels: Vec<ChannelSpec>,
    pub scaler: Scaler,
    pub onnx: OnnxSpec,
    pub score: ScoreSpec,
    pub threshold: f64,
    pub median_filter: MedianSpec,
    pub calibration: Calibration,
    pub golden: GoldenSpec,
    /// Weights for incremental (sample-by-sample) evaluation of an ensemble; optional.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub incremental: Option<crate::tcn::TcnSpec>,
    #[serde(default)]
    pub provenance: serde_json::Value,
    #[serde(default)]
    pub evaluation: serde_json::Value,
}

pub const BUNDLE_FORMAT: &str = "exogate-bundle";
pub const BUNDLE_FORMAT_VERSION: u32 = 1;

impl Manifest {
    /// Internal consistency: everything that can be checked without the ONNX file.
    pub fn check(&self) -> Result<(), String> {
        if self.format != BUNDLE_FORMAT {
            return Err(format!(
                "format is {:?}, expected {BUNDLE_FORMAT:?}",
                self.format
            ));
        }
        if self.format_version != BUNDLE_FORMAT_VERSION {
            return Err(format!(
                "format_version {} is not supported (this server reads {BUNDLE_FORMAT_VERSION})",
                self.format_version
            ));
        }
        if self.version == 0 {
            return Err("version must be a positive integer".into());
        }
        let c = self.channels.len();
        if c == 0 {
            return Err("channels is empty".into());
        }
        if self.window < 2 {
            return Err(format!("window {} is too short", self.window));
        }
        if !(self.sample_rate_hz.is_finite() && self.sample_rate_hz > 0.0) {
            return Err(format!(
                "sample_rate_hz {} is not positive",
                self.sample_rate_hz
            ));
        }
        for ch in &self.channels {
            if !(ch.min.is_finite() && ch.max.is_finite() && ch.min < ch.max) {
                return Err(format!(
                    "channel {} has an empty or non-finite valid range [{}, {}]",
                    ch.name, ch.min, ch.max
                ));
            }
        }
        if self.scaler.mean.len() != c || self.scaler.std.len() != c {
            return Err(format!(
                "scaler has {} means and {} stds for {c} channels",
                self.scaler.mean.len(),
                self.scaler.std.len()
            ));
        }
        if let Some(i) = self
            .scaler
            .std
            .iter()
            .position(|s| !(s.is_finite() && *s > 0.0))
        {
            return Err(format!(
                "scaler std of channel {} is {} (must be positive)",
                self.channels[i].name, self.scaler.std[i]
            ));
        }
        if let Some(i) = self.scaler.mean.iter().position(|m| !m.is_finite()) {
            return Err(format!(
                "scaler mean of channel {} is not finite",
                self.channels[i].name
            ));
        }
        if !self.threshold.is_finite() {
            return Err("threshold is not finite".into());
        }
        if self.median_filter.length == 0 || self.median_filter.at_hop == 0 {
            return Err("median_filter length and at_hop must be positive".into());
        }
        if let Calibration::Logistic { steepness } = self.calibration
            && !(steepness.is_finite() && steepness > 0.0)
        {
            return Err(format!(
                "calibration steepness {steepness} must be positive"
            ));
        }
        match (&self.architecture, &self.score) {
            (
                Architecture::EnsembleGaitPhase | Architecture::EnsembleSynthetic,
                ScoreSpec::EnsembleVariance {
                    branches, heads, ..
                },
            ) => {
                if *branches < 2 || *heads == 0 {
                    return Err(format!(
                        "ensemble_variance needs >= 2 branches and >= 1 head, got {branches} x {heads}"
                    ));
                }
            }
            (Architecture::AeLof, ScoreSpec::Lof { k, latent_dim, .. }) => {
                if *k == 0 || *latent_dim == 0 {
                    return Err("lof needs k >= 1 and latent_dim >= 1".into());
                }
            }
            (Architecture::Gan, ScoreSpec::OneMinusD { .. }) => {}
            (a, s) => {
                return Err(format!(
                    "architecture {a} cannot use the score head {:?}",
                    s.output()
                ));
            }
        }
        Ok(())
    }

    pub fn channel_names(&self) -> Vec<&str> {
        self.channels.iter().map(|c| c.name.as_str()).collect()
    }
}
