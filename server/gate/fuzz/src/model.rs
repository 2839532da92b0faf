//! The synthetic model built in code (any channel count, window, filter; full-window or with
//! incremental TCN weights), a stream's configuration, and the scores the fuzzer picks.

use super::*;

/// What [`build_model`] makes.
#[derive(Debug, Clone, PartialEq)]
pub struct ModelSpec {
    pub channels: usize,
    pub window: usize,
    /// The bundle's median filter: `length` at `at_hop`.
    pub median: usize,
    pub at_hop: usize,
    pub rate_hz: f64,
    pub threshold: f64,
    pub version: u32,
    /// Whether the model carries (verified) incremental TCN weights.
    pub incremental: bool,
    /// Added to the scaler's means (a compatible version may standardise differently).
    pub mean_shift: f64,
}

/// The valid range of channel `ch` (asymmetric, different per channel).
pub fn channel_range(ch: usize) -> (f64, f64) {
    (-(50.0 + 25.0 * ch as f64), 40.0 + 30.0 * ch as f64)
}

/// A clean, varying value of channel `ch` at sample `seq`: well inside the range, never at a
/// rail, not constant over any two consecutive samples (the signal is periodic in `seq`, so it
/// stays varied at sequence numbers past f32's precision).
pub fn clean_value(seq: u64, ch: usize) -> f32 {
    let (lo, hi) = channel_range(ch);
    let mid = (lo + hi) / 2.0;
    let amp = (hi - lo) * 0.3;
    let t = (seq % 1_000_003) as f64;
    (mid + amp * (t * (0.37 + 0.11 * ch as f64) + ch as f64).sin()) as f32
}

/// A `GateModel` without files: a 1 - D(x) scorer (the scores come from the harness anyway),
/// logistic calibration, and optionally a small incremental TCN (2 branches, 1 head, 2 filters,
/// kernel 2, one layer) marked verified.
pub fn build_model(s: &ModelSpec) -> Arc<GateModel> {
    let channels: Vec<ChannelSpec> = (0..s.channels)
        .map(|i| {
            let (min, max) = channel_range(i);
            ChannelSpec {
                name: format!("c{i}"),
                unit: "u".into(),
                min,
                max,
            }
        })
        .collect();
    let mean: Vec<f64> = (0..s.channels)
        .map(|i| i as f64 * 1.5 - 1.0 + s.mean_shift)
        .collect();
    let std: Vec<f64> = (0..s.channels).map(|i| 2.0 + i as f64).collect();
    let tcn_spec = TcnSpec {
        kind: "tcn".into(),
        weights: "tcn_weights.npy".into(),
        branches: 2,
        heads: 1,
        channels: s.channels,
        filters: 2,
        kernel: 2,
        dilations: vec![1],
        order: "conv_relu_bn".into(),
        tanh: false,
    };
    let manifest = Manifest {
        format: "exogate-bundle".into(),
        format_version: 1,
        name: "fuzz".into(),
        version: s.version,
        architecture: Architecture::Gan,
        sample_rate_hz: s.rate_hz,
        window: s.window,
        channels,
        scaler: Scaler {
            mean: mean.clone(),
            std: std.clone(),
        },
        onnx: OnnxSpec {
            file: "model.onnx".into(),
            input: "window".into(),
        },
        score: ScoreSpec::OneMinusD { output: "d".into() },
        threshold: s.threshold,
        median_filter: MedianSpec::Samples {
            length: s.median,
            at_hop: s.at_hop,
        },
        window_s: None,
        decision: None,
        calibration: Calibration::Logistic { steepness: 10.0 },
        golden: GoldenSpec {
            inputs: String::new(),
            scores: String::new(),
            rtol: 0.0,
            atol: 0.0,
        },
        incremental: s.incremental.then(|| tcn_spec.clone()),
        provenance: serde_json::Value::Null,
        evaluation: serde_json::Value::Null,
    };
    let incremental = if s.incremental {
        // Per branch: conv F x C x K + bias, BN scale, BN shift (F each); head H x F + H.
        let (f, k, h, c) = (2, 2, 1, s.channels);
        let n = 2 * (f * c * k + 3 * f + h * f + h);
        let tcn = TcnModel::from_flat(tcn_spec, &vec![0.1; n])
            .unwrap_or_else(|e| panic!("synthetic TCN: {e}"));
        Incremental::Ready {
            model: Arc::new(tcn),
            max_deviation: 0.0,
        }
    } else {
        Incremental::Unavailable
    };
    Arc::new(GateModel {
        dir: "/nonexistent".into(),
        scorer: Scorer::OneMinusD { output: "d".into() },
        mean: mean.iter().map(|&m| m as f32).collect(),
        inv_std: std.iter().map(|&s| (1.0 / s) as f32).collect(),
        golden: Golden {
            inputs: Vec::new(),
            n: 0,
            scores: Vec::new(),
        },
        incremental,
        manifest,
    })
}

// ---------------------------------------------------------------------------------------------
// One stream's configuration

/// A stream: its model, hop, gate timing, intake limits and mode.
#[derive(Debug, Clone)]
pub struct StreamConfig {
    pub model: ModelSpec,
    pub hop: usize,
    pub gate: GateConfig,
    pub limits: IntakeLimits,
    /// The server's default (`--full-window` off): frames are scored incrementally when the
    /// model has verified weights.
    pub incremental: bool,
    /// Steps in flight before the oldest is resolved (the server's `--max-in-flight`); 0:
    /// every message's steps are resolved before the next message.
    pub lag: usize,
}

impl StreamConfig {
    /// The stream the decode target uses: 2 channels at 100 Hz, window 8, hop 2, a filter of 2,
    /// hold 0.02 s and ramp 0.04 s (it assists after 48 clean samples), frames of at most 64.
    pub fn small(incremental: bool) -> Self {
        Self {
            model: ModelSpec {
                channels: 2,
                window: 8,
                median: 3,
                at_hop: 1,
                rate_hz: 100.0,
                threshold: 0.5,
                version: 1,
                incremental,
                mean_shift: 0.0,
            },
            hop: 2,
            gate: GateConfig {
                hold_s: 0.02,
                ramp_s: 0.04,
            },
            limits: IntakeLimits {
                max_frame_samples: 64,
                burst_s: Some(0.5),
            },
            incremental,
            lag: 0,
        }
    }

    /// Versions a stream of this model may be moved to (same channels, ranges, rate and window:
    /// `true`) and some it may not (`false`).
    pub fn rebind_targets(&self) -> Vec<(Arc<GateModel>, bool)> {
        let m = &self.model;
        let compatible = [
            ModelSpec {
                version: m.version + 1,
                median: m.median + 1,
                threshold: m.threshold * 0.5 + 0.25,
                incremental: !m.incremental,
                mean_shift: 0.25,
                ..m.clone()
            },
            ModelSpec {
                version: m.version + 2,
                median: (m.median / 2).max(1),
                incremental: true,
                mean_shift: -3.0,
                ..m.clone()
            },
        ];
        let incompatible = [
            ModelSpec {
                version: m.version + 3,
                window: m.window + 1,
                ..m.clone()
            },
            ModelSpec {
                version: m.version + 4,
                rate_hz: m.rate_hz * 2.0,
                ..m.clone()
            },
            ModelSpec {
                version: m.version + 5,
                channels: m.channels % 3 + 1,
                ..m.clone()
            },
        ];
        compatible
            .iter()
            .map(|s| (build_model(s), true))
            .chain(incompatible.iter().map(|s| (build_model(s), false)))
            .collect()
    }
}

// ---------------------------------------------------------------------------------------------
// Scores

/// The result a step gets from "inference", chosen by the fuzzer.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum ScoreChoice {
    /// Well below the threshold (in distribution).
    Low,
    /// Well above it.
    High,
    /// Within 0.01 of it (either side, or exactly at it for 128).
    Near(u8),
    Raw(f64),
    Nan,
    Inf(bool),
    /// +-f64::MAX (the mean of two of them overflows).
    Huge(bool),
    Deadline,
    Late,
    Overload,
    Model,
    /// No result at all (`resolve(step, None)`).
    Unscored,
}

impl ScoreChoice {
    /// One byte picks the kind (an exhausted input gives `Low`: clean streams run on).
    pub fn draw(u: &mut Unstructured<'_>) -> Self {
        let b = u.arbitrary::<u8>().unwrap_or(0);
        match b % 16 {
            0..=7 => Self::Low,
            8 => Self::High,
            9 => Self::Near(u.arbitrary().unwrap_or(128)),
            10 => Self::Raw(u.arbitrary().unwrap_or(0.0)),
            11 => Self::Nan,
            12 => Self::Inf(u.arbitrary().unwrap_or(false)),
            13 => Self::Huge(u.arbitrary().unwrap_or(false)),
            14 => match u.arbitrary::<u8>().unwrap_or(0) % 4 {
                0 => Self::Deadline,
                1 => Self::Late,
                2 => Self::Overload,
                _ => Self::Model,
            },
            _ => Self::Unscored,
        }
    }

    pub fn result(self, threshold: f64) -> Option<Result<f64, ScoreFailure>> {
        let scale = threshold.abs().max(1.0);
        Some(Ok(match self {
            Self::Low => threshold - 0.4 * scale,
            Self::High => threshold + 0.5 * scale,
            Self::Near(b) => threshold + (f64::from(b) - 128.0) / 128.0 * 0.01,
            Self::Raw(x) => x,
            Self::Nan => f64::NAN,
            Self::Inf(neg) => {
                if neg {
                    f64::NEG_INFINITY
                } else {
                    f64::INFINITY
                }
            }
            Self::Huge(neg) => {
                if neg {
                    -f64::MAX
                } else {
                    f64::MAX
                }
            }
            Self::Deadline => return Some(Err(ScoreFailure::Deadline("dropped".into()))),
            Self::Late => return Some(Err(ScoreFailure::Late("after its deadline".into()))),
            Self::Overload => return Some(Err(ScoreFailure::Overload("shed".into()))),
            Self::Model => return Some(Err(ScoreFailure::Model("inference failed".into()))),
            Self::Unscored => return None,
        }))
    }
}
