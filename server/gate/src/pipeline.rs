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
use crate::manifest::Manifest;
use crate::median::MedianFilter;
use crate::window::{Item, Problem, WindowBuffer};

/// A unit of work produced by pushing input; resolve each in order.
#[derive(Debug, Clone, PartialEq)]
pub enum Step {
    /// Score this window (standardised, channel-major `[channels, window]`) ending at `seq`.
    Score { seq: u64, input: Vec<f32> },
    /// Incremental mode: advance the stream's model state by `samples` (standardised, row-major
    /// `n x channels`, the last one at `seq`), after restarting it when `reset`, and score the
    /// last sample.
    Advance {
        seq: u64,
        reset: bool,
        samples: Vec<f32>,
    },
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
            Self::Score { seq, .. } | Self::Advance { seq, .. } | Self::Problem { seq, .. } => *seq,
        }
    }

    /// The outcome of this step given its score (`None`: it was not scored), for callers that
    /// score a step where it is made (offline evaluation, tests).
    pub fn outcome(self, score: Option<Result<f64, ScoreFailure>>) -> Outcome {
        match self {
            Self::Score { seq, .. } | Self::Advance { seq, .. } => Outcome::Scored {
                seq,
                score: score
                    .unwrap_or_else(|| Err(ScoreFailure::Model("window was not scored".into()))),
            },
            Self::Problem {
                seq,
                reason,
                detail,
            } => Outcome::Problem {
                seq,
                reason,
                detail,
            },
        }
    }
}

/// What came of a [`Step`], for [`StreamGate::resolve`]: a scored step's raw score (or why it has
/// none), or the problem a step was. The input of a scored step is gone by then (consumed by the
/// model); only its sequence number comes back.
#[derive(Debug, Clone, PartialEq)]
pub enum Outcome {
    Scored {
        seq: u64,
        score: Result<f64, ScoreFailure>,
    },
    Problem {
        seq: u64,
        reason: Reason,
        detail: String,
    },
}

impl Outcome {
    pub fn seq(&self) -> u64 {
        match self {
            Self::Scored { seq, .. } | Self::Problem { seq, .. } => *seq,
        }
    }
}

/// Why a stream cannot move to another model version without reopening
/// ([`StreamGate::same_input`]): `model` v`version` is the candidate, `theirs` its value and
/// `ours` the stream's.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum InputMismatch {
    #[error("{model} v{version} takes channels {theirs:?}, the stream was opened for {ours:?}")]
    Channels {
        model: String,
        version: u32,
        theirs: Vec<String>,
        ours: Vec<String>,
    },
    #[error("{model} v{version} runs at {theirs} Hz, the stream at {ours} Hz")]
    SampleRate {
        model: String,
        version: u32,
        theirs: f64,
        ours: f64,
    },
    #[error("{model} v{version} scores windows of {theirs} samples, the stream's model {ours}")]
    Window {
        model: String,
        version: u32,
        theirs: usize,
        ours: usize,
    },
}

/// Why a window that was sent to be scored has no score.
#[derive(Debug, Clone, PartialEq)]
pub enum ScoreFailure {
    /// Not scored within its deadline (dropped or refused: an incremental state missed samples).
    Deadline(String),
    /// Scored, but the result came after its deadline: it is not used (the decision is stale),
    /// though the model state did advance.
    Late(String),
    /// Refused before scoring under overload (the stream's samples were not taken in).
    Overload(String),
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
    /// Incremental mode: standardised samples (row-major `n x C`) accepted since the last
    /// `Advance` step, and whether the model state must restart before them.
    incremental: bool,
    feed: Vec<f32>,
    feed_reset: bool,
    /// Incremental mode: no advance since the feed last restarted (the stream's first window,
    /// or the first after a restart, is still coming in); see [`StreamGate::take_feed`].
    warming: bool,
    /// Incremental mode: after a failed step the model state may have missed samples; scores
    /// before this sample are not trusted (it heals once a window of samples went through).
    untrusted_until: u64,
    /// The sample the hold and ramp count from: the first verdict since the gate last
    /// disengaged for a problem or failure. Stream time is `(seq - origin) / rate`, exact in an
    /// f64 for any stream shorter than 2^53 samples, whatever sequence numbers the device uses.
    origin: Option<u64>,
    /// Which kind of message the stream sent last: frames and whole windows carry sequence
    /// numbers of their own, so a switch between them is a break (the filter and hold restart).
    track: Option<Track>,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Track {
    Frames,
    Windows,
}

impl StreamGate {
    /// `hop` is the number of samples between evaluated windows (>= 1).
    pub fn new(model: Arc<GateModel>, hop: usize, cfg: GateConfig) -> Self {
        let hop = hop.max(1);
        let m = &model.manifest;
        let buffer = WindowBuffer::new(&m.channels, m.window, hop);
        let filter = MedianFilter::new(m.median_len(hop));
        Self {
            model,
            cfg,
            hop,
            buffer,
            filter,
            state: GateState::default(),
            last_window_seq: None,
            scratch: Vec::new(),
            incremental: false,
            feed: Vec::new(),
            feed_reset: true,
            warming: true,
            untrusted_until: 0,
            origin: None,
            track: None,
        }
    }

    /// Like [`new`](Self::new), but frames are scored incrementally ([`Step::Advance`]) when the
    /// model has verified incremental weights. Whole windows are always scored as windows.
    pub fn with_incremental(model: Arc<GateModel>, hop: usize, cfg: GateConfig) -> Self {
        let ready = model.incremental.model().is_some();
        let mut g = Self::new(model, hop, cfg);
        g.incremental = ready;
        g.buffer.set_copy_windows(!ready);
        g
    }

    /// Whether frames are scored incrementally.
    pub fn is_incremental(&self) -> bool {
        self.incremental
    }

    /// Appends standardised rows to the incremental feed, keeping at most one window of samples
    /// (the model state depends only on the last receptive field, which fits in a window; older
    /// samples are dropped and the state restarts from the kept ones, which gives the same output).
    fn feed_rows(&mut self, rows: &[f32]) {
        let c = self.model.channels();
        for row in rows.chunks_exact(c) {
            for (ch, &v) in row.iter().enumerate() {
                self.feed.push(self.model.standardise(ch, v));
            }
        }
        self.cap_feed();
    }

    /// Keeps at most one window of samples in the feed (see [`StreamGate::feed_rows`]).
    fn cap_feed(&mut self) {
        let cap = self.model.window() * self.model.channels();
        if self.feed.len() > cap {
            let excess = self.feed.len() - cap;
            self.feed.drain(..excess);
            self.feed_reset = true;
        }
    }

    /// Incremental mode, while a window is still coming in (a stream's first, or the first
    /// after a restart): the samples accepted so far that no step carries, to advance the model
    /// state through now, with no score and no decision; whether the state restarts before
    /// them. Taken, they are not in the next `Advance`, which carries only what came after.
    /// Without it the window's samples reach the model as one advance of a whole window at its
    /// end (175 steps of one stream: most of a 175 Hz period of the inference thread); taken
    /// after each frame, they reach it as they arrive. The model state, and every score, is
    /// the same either way. `None` when there is nothing to take, and once the window is whole.
    pub fn take_feed(&mut self) -> Option<(bool, Vec<f32>)> {
        if !self.incremental || !self.warming || self.feed.is_empty() {
            return None;
        }
        Some((
            std::mem::replace(&mut self.feed_reset, false),
            std::mem::take(&mut self.feed),
        ))
    }

    /// Samples from [`StreamGate::take_feed`] that the model could not take (its queue was
    /// full): they go back ahead of the feed, for the next step to carry.
    pub fn feed_refused(&mut self, reset: bool, samples: Vec<f32>) {
        let mut feed = samples;
        feed.extend_from_slice(&self.feed);
        self.feed = feed;
        self.feed_reset |= reset;
        self.cap_feed();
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
        self.switch_track(Track::Frames, seq, out);
        let mut items = std::mem::take(&mut self.scratch);
        items.clear();
        let pushed = self.buffer.push(seq, samples, &mut items);
        if !self.incremental {
            for item in items.drain(..) {
                out.push(self.to_step(item));
            }
            self.scratch = items;
            return;
        }
        if pushed.restarted {
            self.feed.clear();
            self.feed_reset = true;
            self.warming = true;
        }
        let c = self.model.channels();
        let mut fed = 0;
        for item in items.drain(..) {
            match item {
                Item::Window { seq: end, .. } if pushed.accepted => {
                    let upto = (end - seq + 1) as usize;
                    self.feed_rows(&samples[fed * c..upto * c]);
                    fed = upto;
                    self.warming = false;
                    out.push(Step::Advance {
                        seq: end,
                        reset: std::mem::replace(&mut self.feed_reset, false),
                        samples: std::mem::take(&mut self.feed),
                    });
                }
                other => out.push(self.to_step(other)),
            }
        }
        if pushed.accepted {
            self.feed_rows(&samples[fed * c..]);
        }
        self.scratch = items;
    }

    /// A switch between frames and whole windows: their sequence numbers are unrelated, so the
    /// verdict so far cannot count towards the hold (a problem step empties the filter).
    fn switch_track(&mut self, to: Track, seq: u64, out: &mut Vec<Step>) {
        let from = self.track.replace(to);
        if from.is_some_and(|f| f != to) {
            let (a, b) = match to {
                Track::Frames => ("whole windows", "frames"),
                Track::Windows => ("frames", "whole windows"),
            };
            out.push(Step::Problem {
                seq,
                reason: Reason::InvalidInput,
                detail: format!(
                    "the stream switched from {a} to {b}: their sample numbers are unrelated, \
                     so the filter and the hold start over"
                ),
            });
        }
    }

    /// A frame of `n` samples starting at `seq` was refused before reaching the gate (too large,
    /// faster than real time): its samples are lost. The signal restarts after it, and the
    /// refusal itself is the only report (the next frame is not also a gap).
    pub fn skip_frame(&mut self, seq: u64, n: u64) {
        self.buffer.skip(seq, n);
        if self.incremental {
            self.feed.clear();
            self.feed_reset = true;
            self.warming = true;
        }
    }

    /// Whether `other` takes the same input as this gate's model: channel names, order and
    /// ranges, sample rate and window. Only then may a stream move to it without reopening.
    pub fn same_input(&self, other: &GateModel) -> Result<(), InputMismatch> {
        let a = &self.model.manifest;
        let b = &other.manifest;
        let names =
            |m: &Manifest| -> Vec<String> { m.channels.iter().map(|c| c.name.clone()).collect() };
        if a.channels.len() != b.channels.len()
            || a.channels.iter().zip(&b.channels).any(|(x, y)| {
                x.name != y.name
                    || x.min.to_bits() != y.min.to_bits()
                    || x.max.to_bits() != y.max.to_bits()
            })
        {
            return Err(InputMismatch::Channels {
                model: b.name.clone(),
                version: b.version,
                theirs: names(b),
                ours: names(a),
            });
        }
        if a.sample_rate_hz.to_bits() != b.sample_rate_hz.to_bits() {
            return Err(InputMismatch::SampleRate {
                model: b.name.clone(),
                version: b.version,
                theirs: b.sample_rate_hz,
                ours: a.sample_rate_hz,
            });
        }
        if a.window != b.window {
            return Err(InputMismatch::Window {
                model: b.name.clone(),
                version: b.version,
                theirs: b.window,
                ours: a.window,
            });
        }
        Ok(())
    }

    /// Moves the stream to another version of the same input layout (see
    /// [`same_input`](Self::same_input)): the buffered raw samples stay, so windows keep coming at
    /// every hop, but the filter, the hold and the incremental state start over: every decision
    /// disengages until the new version's filter is full and the hold has passed.
    pub fn rebind(
        &mut self,
        model: Arc<GateModel>,
        incremental: bool,
    ) -> Result<(), InputMismatch> {
        self.same_input(&model)?;
        let rows = self.buffer.recent_rows();
        self.model = model;
        self.filter = MedianFilter::new(self.model.manifest.median_len(self.hop));
        self.state = GateState::default();
        self.origin = None;
        self.untrusted_until = 0;
        self.incremental = incremental && self.model.incremental.model().is_some();
        self.buffer.set_copy_windows(!self.incremental);
        self.feed.clear();
        self.feed_reset = true;
        if self.incremental {
            self.feed_rows(&rows);
        }
        Ok(())
    }

    /// Pushes a whole window (row-major `window x channels`) whose last sample is `seq`.
    /// Consecutive windows must be exactly `hop` samples apart.
    pub fn push_window(&mut self, seq: u64, samples: &[f32], out: &mut Vec<Step>) {
        self.switch_track(Track::Windows, seq, out);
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

    /// Stream time of a verdict at `seq`, from the gate's origin (see the field).
    fn time(&mut self, seq: u64) -> f64 {
        let origin = *self.origin.get_or_insert(seq);
        seq.saturating_sub(origin) as f64 / self.model.manifest.sample_rate_hz
    }

    fn disengaged(
        &mut self,
        seq: u64,
        score: Option<f64>,
        reason: Reason,
        detail: String,
    ) -> GateDecision {
        self.state.disengage();
        self.origin = None;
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
        // Any failure empties the filter, like any fault: the gate warms up again on fresh
        // scores only. In incremental mode a step that may have lost samples also makes the
        // state untrusted until a window of samples went through it.
        if score.is_err() {
            self.filter.reset();
        }
        if self.incremental && matches!(score, Err(ref e) if !matches!(e, ScoreFailure::Late(_))) {
            self.untrusted_until = seq.saturating_add(self.model.window() as u64);
        }
        let score = match score {
            Ok(s) if self.incremental && seq < self.untrusted_until => {
                return self.disengaged(
                    seq,
                    Some(s),
                    Reason::WarmUp,
                    "incremental state resynchronising after a failed step".into(),
                );
            }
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
            Err(ScoreFailure::Deadline(d) | ScoreFailure::Late(d)) => {
                return self.disengaged(seq, None, Reason::Deadline, d);
            }
            Err(ScoreFailure::Overload(d)) => {
                return self.disengaged(seq, None, Reason::Overload, d);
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
        let t = self.time(seq);
        let e = self
            .state
            .step(&self.cfg, t, !ood, Reason::OutOfDistribution);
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

    /// Resolves what came of a step (call in stream order).
    pub fn resolve(&mut self, outcome: Outcome) -> GateDecision {
        match outcome {
            Outcome::Scored { seq, score } => self.resolve_score(seq, score),
            Outcome::Problem {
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

#[cfg(test)]
mod tests;
