//! `manifest.json` of a model bundle (see `models/BUNDLE.md`, the contract with the training
//! pipeline).

use serde::{Deserialize, Serialize};

/// The paper's four uncertainty-estimator architectures, and the baseline every deep model is
/// judged against: `baseline-lof`, the LOF of each window's per-channel mean and standard
/// deviation (its "network" computes those statistics; the head is the same LOF as `ae-lof`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Architecture {
    EnsembleGaitPhase,
    EnsembleSynthetic,
    AeLof,
    Gan,
    BaselineLof,
}

impl Architecture {
    pub fn as_str(self) -> &'static str {
        match self {
            Self::EnsembleGaitPhase => "ensemble-gait-phase",
            Self::EnsembleSynthetic => "ensemble-synthetic",
            Self::AeLof => "ae-lof",
            Self::Gan => "gan",
            Self::BaselineLof => "baseline-lof",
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

/// The causal median filter's span. The method defines it in seconds (0.5 s); older bundles give
/// it in samples at a hop. Either way the filter holds, at a stream hop of `hop` samples,
/// `round(samples / hop)` scores, where `samples` is the span in samples at hop 1: for
/// `{"seconds": s}` that is `max(1, round(s * sample_rate_hz))` (88 at 175 Hz, 50 at 100 Hz, 5 at
/// 10 Hz), for `{"length": n, "at_hop": h}` it is `n * h`. Both roundings are half away from zero,
/// so `{"seconds": 0.5}` at 175 Hz and the older `{"length": 88, "at_hop": 1}` give the same
/// filter at every hop.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(try_from = "MedianSpecJson", into = "MedianSpecJson")]
pub enum MedianSpec {
    /// The span in seconds of stream time (the method's definition).
    Seconds(f64),
    /// The span as `length` scores at a hop of `at_hop` samples (bundles before the span was
    /// given in seconds).
    Samples { length: usize, at_hop: usize },
}

/// Why a `median_filter` entry is refused.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum MedianSpecError {
    #[error("median_filter seconds must be positive and finite, got {0}")]
    Seconds(f64),
    #[error(
        "median_filter length and at_hop must be positive (got length {length}, at_hop {at_hop})"
    )]
    Samples { length: usize, at_hop: usize },
    #[error(
        "median_filter needs either `seconds` (e.g. {{\"seconds\": 0.5}}) or, in older bundles, \
         both `length` and `at_hop`"
    )]
    Form,
}

impl MedianSpec {
    /// A positive, finite span: `seconds > 0`, or `length` and `at_hop` both at least 1.
    pub fn validate(&self) -> Result<(), MedianSpecError> {
        match *self {
            Self::Seconds(s) if !(s.is_finite() && s > 0.0) => Err(MedianSpecError::Seconds(s)),
            Self::Samples { length, at_hop } if length == 0 || at_hop == 0 => {
                Err(MedianSpecError::Samples { length, at_hop })
            }
            _ => Ok(()),
        }
    }

    /// Filter length (scores, at least 1) for a stream evaluated every `hop` samples of a model
    /// sampled at `sample_rate_hz`.
    pub fn length_at(&self, hop: usize, sample_rate_hz: f64) -> usize {
        crate::median::hop_len(self.samples(sample_rate_hz), 1, hop)
    }

    /// The span in samples at hop 1.
    pub fn samples(&self, sample_rate_hz: f64) -> usize {
        match *self {
            Self::Seconds(s) => {
                let n = (s * sample_rate_hz).round();
                if n.is_finite() && n >= 1.0 {
                    n as usize
                } else {
                    1
                }
            }
            Self::Samples { length, at_hop } => length.saturating_mul(at_hop).max(1),
        }
    }

    /// The span in seconds at `sample_rate_hz`.
    pub fn seconds(&self, sample_rate_hz: f64) -> f64 {
        match *self {
            Self::Seconds(s) => s,
            Self::Samples { length, at_hop } => (length * at_hop) as f64 / sample_rate_hz,
        }
    }
}

/// `median_filter` as JSON: `{"seconds": 0.5}`, or the older `{"length": 88, "at_hop": 1}`.
#[derive(Debug, Clone, Copy, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct MedianSpecJson {
    #[serde(default, skip_serializing_if = "Option::is_none")]
    seconds: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    length: Option<usize>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    at_hop: Option<usize>,
}

impl TryFrom<MedianSpecJson> for MedianSpec {
    type Error = MedianSpecError;

    fn try_from(j: MedianSpecJson) -> Result<Self, MedianSpecError> {
        let spec = match (j.seconds, j.length, j.at_hop) {
            (Some(s), None, None) => Self::Seconds(s),
            (None, Some(length), Some(at_hop)) => Self::Samples { length, at_hop },
            _ => return Err(MedianSpecError::Form),
        };
        spec.validate()?;
        Ok(spec)
    }
}

impl From<MedianSpec> for MedianSpecJson {
    fn from(m: MedianSpec) -> Self {
        match m {
            MedianSpec::Seconds(s) => Self {
                seconds: Some(s),
                length: None,
                at_hop: None,
            },
            MedianSpec::Samples { length, at_hop } => Self {
                seconds: None,
                length: Some(length),
                at_hop: Some(at_hop),
            },
        }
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

/// Re-engagement timing. Defaults: hold 0.5 s (one filter length of clean scores after the filter
/// itself is clean again), ramp 0.5 s.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct GateConfig {
    pub hold_s: f64,
    pub ramp_s: f64,
}

impl Default for GateConfig {
    fn default() -> Self {
        Self {
            hold_s: 0.5,
            ramp_s: 0.5,
        }
    }
}

/// The manifest's `incremental` entry.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TcnSpec {
    pub kind: String,
    pub weights: String,
    pub branches: usize,
    pub heads: usize,
    pub channels: usize,
    pub filters: usize,
    pub kernel: usize,
    pub dilations: Vec<usize>,
    pub order: String,
    pub tanh: bool,
}

impl TcnSpec {
    /// Samples one output at the last sample depends on.
    pub fn receptive_field(&self) -> usize {
        1 + (self.kernel - 1) * self.dilations.iter().sum::<usize>()
    }

    /// Weights in `tcn_weights.npy` that this architecture implies.
    pub fn expected_len(&self) -> usize {
        let (f, k, h) = (self.filters, self.kernel, self.heads);
        let mut cin = self.channels;
        let mut per = 0;
        for _ in &self.dilations {
            per += f * cin * k + 3 * f;
            cin = f;
        }
        self.branches * (per + h * f + h)
    }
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
    /// The window's span in seconds as trained (`window` = `round(window_s * sample_rate_hz)`);
    /// optional, informational (older bundles lack it).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub window_s: Option<f64>,
    /// The hold and ramp the bundle was judged with (seconds of stream time); a server flag
    /// overrides them, and without either the gate's defaults (0.5 s, 0.5 s) apply.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub decision: Option<GateConfig>,
    pub calibration: Calibration,
    pub golden: GoldenSpec,
    /// Weights for incremental (sample-by-sample) evaluation of an ensemble; optional.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub incremental: Option<TcnSpec>,
    #[serde(default)]
    pub provenance: serde_json::Value,
    #[serde(default)]
    pub evaluation: serde_json::Value,
}

pub const BUNDLE_FORMAT: &str = "exogate-bundle";
pub const BUNDLE_FORMAT_VERSION: u32 = 1;

/// Why a manifest is inconsistent ([`Manifest::check`]).
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ManifestError {
    #[error("format is {0:?}, expected {BUNDLE_FORMAT:?}")]
    Format(String),
    #[error("format_version {0} is not supported (this server reads {BUNDLE_FORMAT_VERSION})")]
    FormatVersion(u32),
    #[error("version must be a positive integer")]
    ZeroVersion,
    #[error("channels is empty")]
    NoChannels,
    #[error("window {0} is too short")]
    WindowTooShort(usize),
    #[error("sample_rate_hz {0} is not positive")]
    SampleRate(f64),
    #[error("channel {name} has an empty or non-finite valid range [{min}, {max}]")]
    ChannelRange { name: String, min: f64, max: f64 },
    #[error("scaler has {means} means and {stds} stds for {channels} channels")]
    ScalerLength {
        means: usize,
        stds: usize,
        channels: usize,
    },
    #[error("scaler std of channel {channel} is {std} (must be positive)")]
    ScalerStd { channel: String, std: f64 },
    #[error("scaler mean of channel {channel} is not finite")]
    ScalerMean { channel: String },
    #[error("threshold is not finite")]
    Threshold(f64),
    #[error(transparent)]
    MedianFilter(#[from] MedianSpecError),
    #[error("window_s {window_s} at {sample_rate_hz} Hz is not the window of {window} samples")]
    WindowSeconds {
        window_s: f64,
        sample_rate_hz: f64,
        window: usize,
    },
    #[error("decision hold_s {hold_s} and ramp_s {ramp_s} must be finite and non-negative")]
    Decision { hold_s: f64, ramp_s: f64 },
    #[error("calibration steepness {0} must be positive")]
    Steepness(f64),
    #[error("ensemble_variance needs >= 2 branches and >= 1 head, got {branches} x {heads}")]
    EnsembleShape { branches: usize, heads: usize },
    #[error("lof needs k >= 1 and latent_dim >= 1")]
    LofShape { k: usize, latent_dim: usize },
    #[error("architecture {architecture} cannot use the score head {output:?}")]
    Head {
        architecture: Architecture,
        output: String,
    },
}

impl Manifest {
    /// Internal consistency: everything that can be checked without the ONNX file.
    pub fn check(&self) -> Result<(), ManifestError> {
        use ManifestError as E;
        if self.format != BUNDLE_FORMAT {
            return Err(E::Format(self.format.clone()));
        }
        if self.format_version != BUNDLE_FORMAT_VERSION {
            return Err(E::FormatVersion(self.format_version));
        }
        if self.version == 0 {
            return Err(E::ZeroVersion);
        }
        let c = self.channels.len();
        if c == 0 {
            return Err(E::NoChannels);
        }
        if self.window < 2 {
            return Err(E::WindowTooShort(self.window));
        }
        if !(self.sample_rate_hz.is_finite() && self.sample_rate_hz > 0.0) {
            return Err(E::SampleRate(self.sample_rate_hz));
        }
        for ch in &self.channels {
            if !(ch.min.is_finite() && ch.max.is_finite() && ch.min < ch.max) {
                return Err(E::ChannelRange {
                    name: ch.name.clone(),
                    min: ch.min,
                    max: ch.max,
                });
            }
        }
        if self.scaler.mean.len() != c || self.scaler.std.len() != c {
            return Err(E::ScalerLength {
                means: self.scaler.mean.len(),
                stds: self.scaler.std.len(),
                channels: c,
            });
        }
        if let Some(i) = self
            .scaler
            .std
            .iter()
            .position(|s| !(s.is_finite() && *s > 0.0))
        {
            return Err(E::ScalerStd {
                channel: self.channels[i].name.clone(),
                std: self.scaler.std[i],
            });
        }
        if let Some(i) = self.scaler.mean.iter().position(|m| !m.is_finite()) {
            return Err(E::ScalerMean {
                channel: self.channels[i].name.clone(),
            });
        }
        if !self.threshold.is_finite() {
            return Err(E::Threshold(self.threshold));
        }
        self.median_filter.validate()?;
        if let Some(ws) = self.window_s
            && !(ws.is_finite() && (ws * self.sample_rate_hz - self.window as f64).abs() <= 0.5)
        {
            return Err(E::WindowSeconds {
                window_s: ws,
                sample_rate_hz: self.sample_rate_hz,
                window: self.window,
            });
        }
        if let Some(d) = self.decision
            && !(d.hold_s.is_finite() && d.hold_s >= 0.0 && d.ramp_s.is_finite() && d.ramp_s >= 0.0)
        {
            return Err(E::Decision {
                hold_s: d.hold_s,
                ramp_s: d.ramp_s,
            });
        }
        if let Calibration::Logistic { steepness } = self.calibration
            && !(steepness.is_finite() && steepness > 0.0)
        {
            return Err(E::Steepness(steepness));
        }
        match (&self.architecture, &self.score) {
            (
                Architecture::EnsembleGaitPhase | Architecture::EnsembleSynthetic,
                ScoreSpec::EnsembleVariance {
                    branches, heads, ..
                },
            ) => {
                if *branches < 2 || *heads == 0 {
                    return Err(E::EnsembleShape {
                        branches: *branches,
                        heads: *heads,
                    });
                }
            }
            (
                Architecture::AeLof | Architecture::BaselineLof,
                ScoreSpec::Lof { k, latent_dim, .. },
            ) => {
                if *k == 0 || *latent_dim == 0 {
                    return Err(E::LofShape {
                        k: *k,
                        latent_dim: *latent_dim,
                    });
                }
            }
            (Architecture::Gan, ScoreSpec::OneMinusD { .. }) => {}
            (a, s) => {
                return Err(E::Head {
                    architecture: *a,
                    output: s.output().to_string(),
                });
            }
        }
        Ok(())
    }

    pub fn channel_names(&self) -> Vec<&str> {
        self.channels.iter().map(|c| c.name.as_str()).collect()
    }

    /// The median filter's length in scores for a stream evaluated every `hop` samples.
    pub fn median_len(&self, hop: usize) -> usize {
        self.median_filter.length_at(hop, self.sample_rate_hz)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn parse(json: &str) -> Result<MedianSpec, serde_json::Error> {
        serde_json::from_str(json)
    }

    #[test]
    fn median_filter_in_seconds_at_any_rate() {
        let half = parse(r#"{"seconds": 0.5}"#).expect("parses");
        assert_eq!(half, MedianSpec::Seconds(0.5));
        // The method's 0.5 s: 88 samples at 175 Hz, 50 at 100 Hz, 5 at 10 Hz, 250 at 500 Hz.
        assert_eq!(half.length_at(1, 175.0), 88);
        assert_eq!(half.length_at(1, 100.0), 50);
        assert_eq!(half.length_at(1, 10.0), 5);
        assert_eq!(half.length_at(1, 500.0), 250);
        assert_eq!(half.length_at(10, 100.0), 5);
        assert_eq!(half.length_at(25, 10.0), 1, "never less than one score");
        assert!((half.seconds(64.0) - 0.5).abs() < 1e-12);
        let back = serde_json::to_string(&half).expect("serialises");
        assert_eq!(back, r#"{"seconds":0.5}"#);
    }

    #[test]
    fn older_bundles_in_samples_give_the_same_filter_at_every_hop() {
        let old = parse(r#"{"length": 88, "at_hop": 1}"#).expect("parses");
        let new = MedianSpec::Seconds(0.5);
        for hop in 1..=200 {
            assert_eq!(
                old.length_at(hop, 175.0),
                new.length_at(hop, 175.0),
                "hop {hop}"
            );
            assert_eq!(
                old.length_at(hop, 175.0),
                crate::median::hop_len(88, 1, hop),
                "hop {hop}"
            );
        }
        assert_eq!(
            serde_json::to_string(&old).expect("serialises"),
            r#"{"length":88,"at_hop":1}"#
        );
    }

    #[test]
    fn a_malformed_median_filter_is_refused_with_a_reason() {
        for (json, needle) in [
            (r#"{}"#, "needs either `seconds`"),
            (r#"{"length": 88}"#, "needs either `seconds`"),
            (
                r#"{"seconds": 0.5, "length": 88, "at_hop": 1}"#,
                "needs either",
            ),
            (r#"{"seconds": -0.5}"#, "must be positive"),
            (r#"{"seconds": 0}"#, "must be positive"),
            (r#"{"length": 0, "at_hop": 1}"#, "must be positive"),
            (r#"{"secs": 0.5}"#, "unknown field"),
        ] {
            let err = parse(json).expect_err(json).to_string();
            assert!(err.contains(needle), "{json}: {err}");
        }
    }

    /// A consistent ensemble manifest; each test breaks one thing.
    fn valid() -> Manifest {
        Manifest {
            format: BUNDLE_FORMAT.into(),
            format_version: BUNDLE_FORMAT_VERSION,
            name: "m".into(),
            version: 1,
            architecture: Architecture::EnsembleGaitPhase,
            sample_rate_hz: 175.0,
            window: 175,
            channels: ["a", "b"]
                .map(|name| ChannelSpec {
                    name: name.into(),
                    unit: "u".into(),
                    min: -10.0,
                    max: 10.0,
                })
                .to_vec(),
            scaler: Scaler {
                mean: vec![0.0, 1.0],
                std: vec![1.0, 2.0],
            },
            onnx: OnnxSpec {
                file: "model.onnx".into(),
                input: "window".into(),
            },
            score: ScoreSpec::EnsembleVariance {
                output: "branches".into(),
                branches: 7,
                heads: 2,
            },
            threshold: 0.01,
            median_filter: MedianSpec::Seconds(0.5),
            window_s: Some(1.0),
            decision: None,
            calibration: Calibration::Logistic { steepness: 100.0 },
            golden: GoldenSpec {
                inputs: "golden_inputs.npy".into(),
                scores: "golden_scores.npy".into(),
                rtol: 1e-4,
                atol: 1e-6,
            },
            incremental: None,
            provenance: serde_json::Value::Null,
            evaluation: serde_json::Value::Null,
        }
    }

    fn broken(edit: impl FnOnce(&mut Manifest)) -> ManifestError {
        let mut m = valid();
        edit(&mut m);
        m.check()
            .expect_err("the edit makes the manifest inconsistent")
    }

    #[test]
    fn an_inconsistent_manifest_says_what_is_wrong() {
        assert_eq!(valid().check(), Ok(()));
        let e = broken(|m| m.format_version = 2);
        assert_eq!(e, ManifestError::FormatVersion(2));
        assert_eq!(
            e.to_string(),
            "format_version 2 is not supported (this server reads 1)"
        );
        let e = broken(|m| m.format = "other".into());
        assert_eq!(
            e.to_string(),
            r#"format is "other", expected "exogate-bundle""#
        );
        assert_eq!(broken(|m| m.version = 0), ManifestError::ZeroVersion);
        assert_eq!(broken(|m| m.channels.clear()), ManifestError::NoChannels);
        assert_eq!(broken(|m| m.window = 1), ManifestError::WindowTooShort(1));
        assert!(matches!(
            broken(|m| m.channels[1].max = f64::NAN),
            ManifestError::ChannelRange { ref name, .. } if name == "b"
        ));
        assert_eq!(
            broken(|m| {
                m.scaler.std.pop();
            }),
            ManifestError::ScalerLength {
                means: 2,
                stds: 1,
                channels: 2
            }
        );
        let e = broken(|m| m.scaler.std[1] = 0.0);
        assert_eq!(
            e,
            ManifestError::ScalerStd {
                channel: "b".into(),
                std: 0.0
            }
        );
        assert_eq!(
            e.to_string(),
            "scaler std of channel b is 0 (must be positive)"
        );
        assert!(matches!(
            broken(|m| m.threshold = f64::INFINITY),
            ManifestError::Threshold(_)
        ));
        assert!(matches!(
            broken(|m| m.window_s = Some(0.5)),
            ManifestError::WindowSeconds { window: 175, .. }
        ));
        assert_eq!(
            broken(|m| m.calibration = Calibration::Logistic { steepness: -1.0 }),
            ManifestError::Steepness(-1.0)
        );
        let e = broken(|m| {
            m.score = ScoreSpec::EnsembleVariance {
                output: "branches".into(),
                branches: 1,
                heads: 2,
            }
        });
        assert_eq!(
            e.to_string(),
            "ensemble_variance needs >= 2 branches and >= 1 head, got 1 x 2"
        );
        let e = broken(|m| m.architecture = Architecture::Gan);
        assert_eq!(
            e,
            ManifestError::Head {
                architecture: Architecture::Gan,
                output: "branches".into()
            }
        );
        assert_eq!(
            e.to_string(),
            r#"architecture gan cannot use the score head "branches""#
        );
    }

    /// A median filter built in code (not parsed) is checked by the same rule as a parsed one.
    #[test]
    fn check_refuses_a_median_filter_that_would_not_parse() {
        let e = broken(|m| {
            m.median_filter = MedianSpec::Samples {
                length: 0,
                at_hop: 1,
            }
        });
        assert_eq!(
            e,
            ManifestError::MedianFilter(MedianSpecError::Samples {
                length: 0,
                at_hop: 1
            })
        );
        let e = broken(|m| m.median_filter = MedianSpec::Seconds(f64::NAN));
        assert!(matches!(
            e,
            ManifestError::MedianFilter(MedianSpecError::Seconds(s)) if s.is_nan()
        ));
        assert!(e.to_string().contains("must be positive"), "{e}");
    }
}
