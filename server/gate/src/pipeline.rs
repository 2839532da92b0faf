//! One stream's gate: frames in, windows to score out, scores in, decisions out.
//!
//! Inference happens outside (batched across streams by the server, in bulk by `exogate eval`),
//! so the pipeline is split in two halves that the caller drives **in stream order**:
//! 1. [`StreamGate::push_frames`] / [`StreamGate::push_window`] turn input into [`Step`]s: a
//!    standardised window to score, or a problem that needs no model;
//! 2. [`StreamGate::resolve`] turns each step, with its score where it had one, into a
//!    [`GateDecision`]: filter, threshold, calibration, hold and ramp.
//!
//! Keeping filter and gate updates in the second half means a fault found while earlier windows
//! are still being scored takes effect after them, exactly where it happened in the signal.

use std::sync::Arc;

use crate::bundle::GateModel;
use crate::gate::{GateConfig, GateDecision, GateState, Reason};
use crate::median::MedianFilter;
use crate::window::{Item, Problem, WindowBuffer};

/// A unit of work produced by pushing input; resolve each in order.
#[derive(Debug, Clone, PartialEq)]
pub enum Step {
    /// Score this window (standardised, channel-major `[channels, window]`) ending at `seq`.
    Score { seq: u64, input: Vec<f32> },
    /// No window to score: a problem at `seq`.
    Problem {
        seq: u64,
        reason: Reason,
        detail: String,
    },
}

impl Step {
    pub fn seq(&self) -> u64 {
        match self {
            Self::Score { seq, .. } | Self::Problem { seq, .. } => *seq,
        }
    }
}

/// Why a window that was sent to be scored has no score.
#[derive(Debug, Clone, PartialEq)]
pub enum ScoreFailure {
    /// Not scored within its deadline.
    Deadline(String),
    /// Inference failed.
    Model(String),
}

#[derive(Debug)]
pub struct StreamGate {
    model: Arc<GateModel>,
    cfg: GateConfig,
    hop: usize,
    buffer: WindowBuffer,
    filter: MedianFilter,
    state: GateState,
    last_window_seq: Option<u64>,
    scratch: Vec<Item>,
}

impl StreamGate {
    /// `hop` is the number of samples between evaluated windows (>= 1).
    pub fn new(model: Arc<GateModel>, hop: usize, cfg: GateConfig) -> Self {
        let hop = hop.max(1);
        let m = &model.manifest;
        let buffer = WindowBuffer::new(&m.channels, m.window, hop);
        let filter = MedianFilter::new(m.median_filter.length_at(hop));
        Self {
            model,
            cfg,
            hop,
            buffer,
            filter,
            state: GateState::default(),
            last_window_seq: None,
            scratch: Vec::new(),
        }
    }

    pub fn model(&self) -> &Arc<GateModel> {
        &self.model
    }
    pub fn hop(&self) -> usize {
        self.hop
    }
    pub fn filter_len(&self) -> usize {
        self.filter.len()
    }

    /// Pushes consecutive samples (row-major `n x channels`) starting at sample `seq`.
    pub fn push_frames(&mut self, seq: u64, samples: &[f32], out: &mut Vec<Step>) {
        let mut items = std::mem::take(&mut self.scratch);
        items.clear();
        self.buffer.push(seq, samples, &mut items);
        for item in items.drain(..) {
            out.push(self.to_step(item));
        }
        self.scratch = items;
    }

    /// Pushes a whole window (row-major `window x channels`) whose last sample is `seq`.
    /// Consecutive windows must be exactly `hop` samples apart.
    pub fn push_window(&mut self, seq: u64, samples: &[f32], out: &mut Vec<Step>) {
        if let Some(last) = self.last_window_seq {
            if seq <= last {
                out.push(Step::Problem {
                    seq,
                    reason: Reason::InvalidInput,
                    detail: format!(
                        "window ends at sample {seq}, not after the previous window's {last} \
                         (reordered or duplicated, dropped)"
                    ),
                });
                return;
            }
            let step = seq - last;
            if step != self.hop as u64 {
                self.last_window_seq = Some(seq);
                let (reason, detail) = if step > self.hop as u64 {
                    (
                        Reason::SensorFault,
                        format!(
                            "gap: window ends {step} samples after the previous one, the stream hop is {}",
                            self.hop
                        ),
                    )
                } else {
                    (
                        Reason::InvalidInput,
                        format!(
                            "window ends {step} samples after the previous one, the stream hop is {}",
                            self.hop
                        ),
                    )
                };
                out.push(Step::Problem {
                    seq,
                    reason,
                    detail,
                });
                return;
            }
        }
        self.last_window_seq = Some(seq);
        match self.buffer.check_window(seq, samples) {
            Ok(()) => out.push(self.to_step(Item::Window {
                seq,
                samples: samples.to_vec(),
            })),
            Err(item) => out.push(self.to_step(item)),
        }
    }

    fn to_step(&self, item: Item) -> Step {
        match item {
            Item::Window { seq, samples } => {
                let mut input = vec![0.0; self.model.window_len()];
                self.model.standardise_into(&samples, &mut input);
                Step::Score { seq, input }
            }
            Item::Problem {
                seq,
                problem,
                detail,
            } => Step::Problem {
                seq,
                reason: match problem {
                    Problem::InvalidInput => Reason::InvalidInput,
                    Problem::SensorFault => Reason::SensorFault,
                },
                detail,
            },
        }
    }

    fn time(&self, seq: u64) -> f64 {
        seq as f64 / self.model.manifest.sample_rate_hz
    }

    fn disengaged(
        &mut self,
        seq: u64,
        score: Option<f64>,
        reason: Reason,
        detail: String,
    ) -> GateDecision {
        self.state.disengage();
        GateDecision {
            seq,
            score,
            filtered_score: None,
            threshold: self.model.manifest.threshold,
            p_ood: None,
            ood: None,
            assist: false,
            torque_scale: 0.0,
            reason,
            detail,
        }
    }

    /// Resolves a `Step::Problem` (call in stream order).
    pub fn resolve_problem(&mut self, seq: u64, reason: Reason, detail: String) -> GateDecision {
        // Any problem empties the filter: the gate warms up again on clean windows only.
        self.filter.reset();
        self.disengaged(seq, None, reason, detail)
    }

    /// Resolves a `Step::Score` with its raw score, or why it has none (call in stream order).
    pub fn resolve_score(&mut self, seq: u64, score: Result<f64, ScoreFailure>) -> GateDecision {
        let score = match score {
            Ok(s) if s.is_finite() => s,
            Ok(s) => {
                self.filter.reset();
                return self.disengaged(
                    seq,
                    None,
                    Reason::ModelError,
                    format!("the model returned a non-finite score ({s})"),
                );
            }
            Err(ScoreFailure::Deadline(d)) => {
                return self.disengaged(seq, None, Reason::Deadline, d);
            }
            Err(ScoreFailure::Model(d)) => {
                return self.disengaged(seq, None, Reason::ModelError, d);
            }
        };
        let m = &self.model.manifest;
        let threshold = m.threshold;
        let Some(filtered) = self.filter.push(score) else {
            let len = self.filter.len();
            return self.disengaged(
                seq,
                Some(score),
                Reason::WarmUp,
                format!("median filter warming up ({len} scores needed)"),
            );
        };
        let p = m.calibration.p_ood(filtered, threshold);
        let ood = filtered > threshold;
        let e = self
            .state
            .step(&self.cfg, self.time(seq), !ood, Reason::OutOfDistribution);
        GateDecision {
            seq,
            score: Some(score),
            filtered_score: Some(filtered),
            threshold,
            p_ood: Some(p),
            ood: Some(ood),
            assist: e.assist,
            torque_scale: e.torque_scale,
            reason: e.reason,
            detail: String::new(),
        }
    }

    /// Resolves any step given the raw score for `Score` steps.
    pub fn resolve(
        &mut self,
        step: Step,
        score: Option<Result<f64, ScoreFailure>>,
    ) -> GateDecision {
        match step {
            Step::Score { seq, .. } => self.resolve_score(
                seq,
                score.unwrap_or_else(|| Err(ScoreFailure::Model("window was not scored".into()))),
            ),
            Step::Problem {
                seq,
                reason,
                detail,
            } => self.resolve_problem(seq, reason, detail),
        }
    }

    /// A final decision that ends the stream (server shutdown).
    pub fn draining(&mut self, seq: u64) -> GateDecision {
        self.disengaged(
            seq,
            None,
            Reason::Draining,
            "the server is shutting down".into(),
        )
    }
}
