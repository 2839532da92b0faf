//! The harness shared by the fuzz targets (`fuzz_targets/`):
//!
//! - a small synthetic model built in code ([`build_model`]: any channel count, window, filter,
//!   full-window or with incremental TCN weights), no bundle files;
//! - a [`Driver`] that runs the server's own stream session (`exogate_core::session::Session`:
//!   intake, the gate, steps in flight answered in stream order, moves to a new default version)
//!   over a model version of the harness's ([`Scripted`]: the session hands it every step, the
//!   fuzzer picks each one's score), synchronously and on a clock the fuzzer sets;
//! - an [`Oracle`] that follows the same stream on its own and checks every step and every
//!   decision against the safety invariants of `server/exogate/tests/it/safety.rs` that need no
//!   real model. A violated invariant panics, which libFuzzer reports as a crash.
//!
//! # Invariants checked
//! Per decision:
//! - its `seq` is its step's; the torque scale is finite, in [0, 1], and positive exactly when it
//!   assists; the threshold is the model's;
//! - an assist has reason in-distribution, an in-distribution verdict (`ood == Some(false)`), a
//!   filtered score at or below the threshold and a p(OOD) in [0, 1];
//! - a problem step disengages with the problem's reason; a failed score (deadline, late,
//!   overload, model, unscored, non-finite) disengages with the mapped reason;
//! - the filtered score is the median of the last `filter_len` clean scores since the last
//!   reset, computed here independently, and the verdict is that median against the threshold;
//! - **no assist too soon**: every problem, failure, refusal and rebind empties the oracle's
//!   filter; an assist needs a full filter of clean scores after it, then in-distribution verdicts
//!   spanning the hold time (counted in verdicts, `hop` samples apart, so it cannot be shortened by
//!   a jump in the device's sequence numbers); in incremental mode a failed step (not a late one)
//!   also makes the scores of the next window of samples untrusted;
//! - in-distribution verdicts in a row are one hop apart and all from frames or all from whole
//!   windows;
//! - the hold and ramp exactly as specified, at any sequence number: stream time is
//!   `(seq - origin) / rate`, `origin` the first verdict since the gate last disengaged for a
//!   problem, failure or warm-up (an out-of-distribution verdict keeps it) or was rebound; the
//!   hold passes at the first in-distribution verdict `hold_s` after the run's first, the torque
//!   scale then ramps from 0 to 1 over `ramp_s`, and the gate assists exactly when it is positive.
//!
//! Per step:
//! - a window scored from frames (`Score` or `Advance`) ends where the oracle's own window
//!   schedule says (`window` samples after a restart, then every `hop`), covers `window`
//!   contiguous samples that the stream sent and the gate accepted, none invalid, none at a rail,
//!   no channel frozen; a `Score` carries exactly those samples, standardised, channel-major;
//! - incremental mode: an `Advance` carries the standardised samples since the previous advance
//!   (each sample exactly once), and after a reset the model state has seen at least the whole
//!   window before it is scored;
//! - a window that is not scored is a problem the oracle agrees with (gap, reorder, ragged,
//!   invalid value, saturation, frozen channel, window spacing, length);
//! - whole-window messages are checked like frames;
//! - a frame whose samples run past `u64::MAX` (`seq + n` overflows: the last may end at
//!   `u64::MAX - 1`) is one invalid-input problem at its `seq`, whatever came before, and the
//!   stream starts over with no expected sequence number;
//! - frames after a whole window, or a whole window after frames, start with an invalid-input
//!   problem at the message's `seq` (the two kinds' sequence numbers are unrelated), before the
//!   message's own steps;
//! - intake: a second `Open` or an empty message is invalid input, an oversized frame is invalid
//!   input and lost, a frame or window over the real-time budget is an overload refusal (none
//!   without a budget).
//!
//! Memory: the gate exposes no buffer sizes, so the harness counts the bytes its process holds
//! ([`live_bytes`], a counting global allocator) and checks, whenever nothing is in flight, that
//! the growth since the driver was built stays under a bound that depends on the model and the
//! frame limit only, never on how much input went through.

use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::RefCell;
use std::collections::VecDeque;
use std::rc::Rc;
use std::sync::Arc;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::task::Poll;
use std::time::{Duration, Instant};

use arbitrary::{Arbitrary, Unstructured};
use exogate_core::batcher::ScoreReply;
use exogate_core::replies::Reply;
use exogate_core::session::{
    EventKind, Output, Session, SessionConfig, SessionSpec, Version, problem_reply,
};
use exogate_gate::bundle::{GateModel, Golden, Incremental};
use exogate_gate::gate::{GateConfig, GateDecision, GateOverrides, Reason};
use exogate_gate::intake::{Admitted, Intake, IntakeLimits, Message};
use exogate_gate::manifest::{
    Architecture, Calibration, ChannelSpec, GoldenSpec, Manifest, MedianSpec, OnnxSpec, Scaler,
    ScoreSpec,
};
use exogate_gate::pipeline::{ScoreFailure, Step};
use exogate_gate::score::Scorer;
use exogate_gate::tcn::{TcnModel, TcnSpec};
use exogate_proto::v1 as pb;
use tokio::sync::oneshot;

pub use exogate_proto::v1::StreamRequest;
pub use prost::Message as ProstMessage;

// ---------------------------------------------------------------------------------------------
// Memory accounting

/// The system allocator, counting the bytes currently allocated.
#[derive(Debug)]
pub struct Counting;

static LIVE: AtomicUsize = AtomicUsize::new(0);

// SAFETY: every call is forwarded to `System` unchanged; only a counter is updated beside it.
unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        let p = unsafe { System.alloc(layout) };
        if !p.is_null() {
            LIVE.fetch_add(layout.size(), Ordering::Relaxed);
        }
        p
    }
    unsafe fn alloc_zeroed(&self, layout: Layout) -> *mut u8 {
        let p = unsafe { System.alloc_zeroed(layout) };
        if !p.is_null() {
            LIVE.fetch_add(layout.size(), Ordering::Relaxed);
        }
        p
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        unsafe { System.dealloc(ptr, layout) };
        LIVE.fetch_sub(layout.size(), Ordering::Relaxed);
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        let p = unsafe { System.realloc(ptr, layout, new_size) };
        if !p.is_null() {
            LIVE.fetch_add(new_size, Ordering::Relaxed);
            LIVE.fetch_sub(layout.size(), Ordering::Relaxed);
        }
        p
    }
}

#[global_allocator]
static ALLOCATOR: Counting = Counting;

/// Bytes currently allocated by this process through Rust's global allocator.
pub fn live_bytes() -> usize {
    LIVE.load(Ordering::Relaxed)
}

// ---------------------------------------------------------------------------------------------
// The synthetic model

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

// ---------------------------------------------------------------------------------------------
// The driver

/// Counts over one stream (to check that the fuzzing is not vacuous).
#[derive(Debug, Default, Clone, Copy, PartialEq, Eq)]
pub struct Stats {
    pub messages: u64,
    pub refused: u64,
    pub steps: u64,
    pub decisions: u64,
    pub assists: u64,
    pub rebinds: u64,
    /// Whether the last decision assisted.
    pub assisting: bool,
}

/// What the session hands the harness's model version: every step, in order, kept as the server
/// keeps it while it is scored (its kind and seq: the samples went to the model), with where its
/// answer goes.
#[derive(Debug, Default)]
struct Submitted {
    /// The steps of the message being taken in, whole (for the oracle), in order.
    fresh: Vec<Step>,
    /// Every step in flight, oldest first: kept, and its reply (none for a problem).
    in_flight: VecDeque<(Step, Option<oneshot::Sender<ScoreReply>>)>,
}

/// The harness's model version: the session's steps go here, and the fuzzer answers them.
#[derive(Debug, Clone)]
pub struct Scripted {
    model: Arc<GateModel>,
    submitted: Rc<RefCell<Submitted>>,
}

impl Version for Scripted {
    /// The harness steps no real model: its "state" is a token that the model is incremental.
    type State = ();

    fn model(&self) -> &Arc<GateModel> {
        &self.model
    }

    fn is(&self, other: &Self) -> bool {
        Arc::ptr_eq(&self.model, &other.model)
    }

    fn new_state(&self) -> Option<()> {
        Some(())
    }

    fn submit(&self, _: Option<&()>, step: Step, _deadline: Instant) -> Reply {
        let mut sub = self.submitted.borrow_mut();
        sub.fresh.push(step.clone());
        // What the server keeps of a step while it is scored: its kind and seq.
        let kept = match &step {
            Step::Score { seq, .. } => Step::Score {
                seq: *seq,
                input: Vec::new(),
            },
            Step::Advance { seq, reset, .. } => Step::Advance {
                seq: *seq,
                reset: *reset,
                samples: Vec::new(),
            },
            problem => problem.clone(),
        };
        match step {
            Step::Score { seq, .. } | Step::Advance { seq, .. } => {
                let (tx, rx) = oneshot::channel();
                sub.in_flight.push_back((kept, Some(tx)));
                Reply::Waiting { seq, rx }
            }
            problem => {
                sub.in_flight.push_back((kept, None));
                problem_reply(problem)
            }
        }
    }

    /// Refused: every advance carries all the samples since the previous one (the oracle's
    /// check; the feed's own are the pipeline's and batcher's tests).
    fn feed(&self, _: &(), reset: bool, samples: Vec<f32>) -> Result<(), (bool, Vec<f32>)> {
        Err((reset, samples))
    }

    fn submit_shadow(&self, step: Step, _deadline: Instant) -> Reply {
        problem_reply(step)
    }
}

/// No result of the harness is late on the session's clock: lateness is a score the fuzzer
/// picks ([`ScoreChoice::Late`]).
const NEVER_LATE: Duration = Duration::from_secs(10_000_000_000_000);

/// One stream through the server's [`Session`] (intake, gate, steps in flight in stream order,
/// moves between versions), every step and decision checked by an [`Oracle`].
#[derive(Debug)]
pub struct Driver {
    pub cfg: StreamConfig,
    session: Session<Scripted>,
    submitted: Rc<RefCell<Submitted>>,
    /// The intake's admissions as the session makes them (the same limits and clock), for
    /// the oracle's checks of the intake.
    pub intake: Intake,
    opened: Instant,
    oracle: Oracle,
    /// Whether each step in flight came from a whole-window message.
    from_window: VecDeque<bool>,
    targets: Vec<(Scripted, bool)>,
    base_bytes: usize,
    bound_bytes: usize,
    pub stats: Stats,
}

impl Driver {
    pub fn new(cfg: StreamConfig) -> Self {
        let model = build_model(&cfg.model);
        let submitted = Rc::new(RefCell::new(Submitted::default()));
        let version = |model: Arc<GateModel>| Scripted {
            model,
            submitted: submitted.clone(),
        };
        let opened = Instant::now();
        let rules = SessionConfig {
            gate: GateOverrides {
                hold_s: Some(cfg.gate.hold_s),
                ramp_s: Some(cfg.gate.ramp_s),
            },
            deadline: Some(NEVER_LATE),
            intake: cfg.limits,
            incremental: cfg.incremental,
            shadow_budget: None,
        };
        let spec = SessionSpec {
            device_id: "fuzz".into(),
            group: String::new(),
            primary: version(model.clone()),
            follow: Some("fuzz".into()),
            hop: cfg.hop,
            shadows: Vec::new(),
            peer: "fuzz".into(),
        };
        let mut session = Session::new(spec, rules, None, opened);
        session.take_output().for_each(drop);
        let gate = session.gate();
        assert_eq!(
            gate.is_incremental(),
            cfg.incremental && cfg.model.incremental
        );
        let m = &model.manifest;
        let intake = Intake::new(
            m.channels.len(),
            m.sample_rate_hz,
            m.window,
            cfg.hop,
            cfg.limits,
            0.0,
        );
        let targets: Vec<(Scripted, bool)> = cfg
            .rebind_targets()
            .into_iter()
            .map(|(t, ok)| (version(t), ok))
            .collect();
        let oracle = Oracle::new(
            model.clone(),
            &cfg,
            gate.is_incremental(),
            gate.filter_len(),
        );
        // Memory: what may grow after this point, none of it with the amount of input (see
        // the module docs): the gate's scratch list of window items and its incremental feed
        // (both at most one frame plus one window), filters of another version, the session's
        // queues of steps in flight and the oracle's own history. Generous factors for Vec
        // doubling.
        let (c, w, hop) = (cfg.model.channels, cfg.model.window, cfg.hop.max(1));
        let frame = cfg.limits.max_frame_samples;
        let lmax = targets
            .iter()
            .map(|(t, _)| t.model.manifest.median_len(hop))
            .chain([gate.filter_len()])
            .max()
            .unwrap_or(1);
        let item = size_of::<exogate_gate::window::Item>();
        let queued = 4 * (4 + frame / hop + cfg.lag) * 96;
        let bound_bytes = 8192
            + queued
            + 4 * (4 + frame / hop) * item
            + 4 * (w + frame) * c * size_of::<f32>() * 2
            + 4 * lmax * size_of::<f64>() * 2;
        let mut d = Self {
            cfg,
            session,
            submitted,
            intake,
            opened,
            oracle,
            from_window: VecDeque::new(),
            targets,
            base_bytes: 0,
            bound_bytes,
            stats: Stats::default(),
        };
        d.base_bytes = live_bytes();
        d
    }

    pub fn model(&self) -> &Arc<GateModel> {
        self.session.gate().model()
    }

    pub fn pending(&self) -> usize {
        self.from_window.len()
    }

    fn clock(&self, now_s: f64) -> Instant {
        self.opened + Duration::from_secs_f64(now_s.max(0.0))
    }

    /// One message from the device, received `now_s` after the stream opened, into the
    /// session, with every step checked.
    pub fn on_message(&mut self, req: &pb::StreamRequest, now_s: f64) {
        self.stats.messages += 1;
        let msg = match &req.msg {
            Some(pb::stream_request::Msg::Frames(f)) => Message::Frames {
                seq: f.seq,
                samples: &f.samples,
            },
            Some(pb::stream_request::Msg::Window(w)) => Message::Window {
                seq: w.seq,
                data: &w.data,
            },
            Some(pb::stream_request::Msg::Open(_)) => Message::Open,
            None => Message::Empty,
        };
        let at = self.clock(now_s);
        let admitted = self
            .intake
            .admit(msg, at.duration_since(self.opened).as_secs_f64());
        self.oracle.admission(&msg, &admitted);
        self.session.on_message(msg, at);
        let fresh = std::mem::take(&mut self.submitted.borrow_mut().fresh);
        let from_window = matches!(admitted, Admitted::Window { .. });
        match admitted {
            Admitted::Frames { seq, samples } => self.oracle.frames(seq, samples, &fresh),
            Admitted::Window { seq, data } => self.oracle.window(seq, data, &fresh),
            Admitted::Refused { problem, lost } => {
                self.stats.refused += 1;
                if let Some((seq, n)) = lost {
                    self.oracle.lost(seq, n);
                }
                assert_eq!(fresh, [problem], "a refusal is its problem alone");
            }
        }
        self.stats.steps += fresh.len() as u64;
        self.from_window
            .extend(std::iter::repeat_n(from_window, fresh.len()));
        self.submitted.borrow_mut().fresh = fresh;
        self.submitted.borrow_mut().fresh.clear();
        assert_eq!(self.session.in_flight(), self.from_window.len());
    }

    /// Resolves the oldest step in flight with `choice` (problems get no score, as in the
    /// server). `None` when nothing is in flight.
    pub fn resolve_one(&mut self, choice: ScoreChoice) -> Option<GateDecision> {
        let from_window = self.from_window.pop_front()?;
        let (step, reply) = self
            .submitted
            .borrow_mut()
            .in_flight
            .pop_front()
            .expect("every step the session has in flight was submitted");
        let score = match step {
            Step::Problem { .. } => None,
            _ => choice.result(self.model().manifest.threshold),
        };
        if let (Some(reply), Some(score)) = (reply, score.clone()) {
            let _ = reply.send(score);
        }
        // No score: the reply is dropped unanswered, which the session reads as a model failure.
        let now = self.opened;
        assert_eq!(
            self.session.try_result(now),
            Poll::Ready(true),
            "the oldest step is answered"
        );
        let d = self
            .session
            .take_output()
            .find_map(|o| match o {
                Output::Decision(d) => Some(d.gate),
                Output::Event(_) => None,
            })
            .expect("a result is a decision");
        if trace() {
            let what = match &step {
                Step::Problem { reason, detail, .. } => format!("problem {reason} ({detail})"),
                _ => format!("{score:?}"),
            };
            eprintln!(
                "  decision at {}: {what} -> {} scale {} (filtered {:?})",
                d.seq, d.reason, d.torque_scale, d.filtered_score
            );
        }
        self.oracle.decision(&step, from_window, &score, &d);
        self.stats.decisions += 1;
        self.stats.assisting = d.assist;
        if d.assist {
            self.stats.assists += 1;
        }
        Some(d)
    }

    /// Resolves everything in flight, each step's score drawn from `u`.
    pub fn resolve_all(&mut self, u: &mut Unstructured<'_>) {
        while !self.from_window.is_empty() {
            let choice = ScoreChoice::draw(u);
            self.resolve_one(choice);
        }
    }

    /// Resolves the oldest steps until at most `lag` are in flight.
    pub fn resolve_to_lag(&mut self, u: &mut Unstructured<'_>) {
        while self.from_window.len() > self.cfg.lag {
            let choice = ScoreChoice::draw(u);
            self.resolve_one(choice);
        }
    }

    /// The followed default becomes rebind target `which`: the session moves to it at its
    /// window boundary (the rest is resolved first) when it takes the same input, and stays
    /// otherwise. (The server's `--full-window` is one setting for every move, so a move keeps
    /// the session's mode: `_incremental`, which once picked it per rebind, is read and unused.)
    pub fn rebind(&mut self, which: usize, _incremental: bool, u: &mut Unstructured<'_>) {
        self.resolve_all(u);
        let Some((target, compatible)) =
            self.targets.get(which % self.targets.len().max(1)).cloned()
        else {
            return;
        };
        let ours = target.is(&self.current());
        assert!(
            self.session
                .versions_changed(true, Some(target.clone()))
                .is_none()
        );
        assert!(self.session.at_boundary().is_none());
        let moved = self
            .session
            .take_output()
            .filter_map(|o| match o {
                Output::Event(e) => Some(e.kind),
                Output::Decision(d) => panic!("a decision from a rebind: {d:?}"),
            })
            .filter(|k| matches!(k, EventKind::Moved { .. }))
            .count();
        assert_eq!(
            moved == 1,
            compatible && !ours,
            "rebind to v{} (compatible: {compatible}, already on it: {ours})",
            target.model.manifest.version
        );
        if moved == 1 {
            self.stats.rebinds += 1;
            let gate = self.session.gate();
            let inc = self.cfg.incremental && target.model.incremental.model().is_some();
            assert_eq!(gate.is_incremental(), inc);
            self.oracle
                .rebound(target.model.clone(), inc, gate.filter_len());
        }
    }

    /// The version the session is on.
    fn current(&self) -> Scripted {
        Scripted {
            model: self.model().clone(),
            submitted: self.submitted.clone(),
        }
    }

    /// With nothing in flight: the memory held has not grown past the bound.
    pub fn check_memory(&mut self) {
        if !self.from_window.is_empty() {
            return;
        }
        {
            let mut sub = self.submitted.borrow_mut();
            sub.fresh.shrink_to_fit();
            sub.in_flight.shrink_to_fit();
        }
        self.from_window.shrink_to_fit();
        self.oracle.shrink();
        let grown = live_bytes().saturating_sub(self.base_bytes);
        assert!(
            grown <= self.bound_bytes,
            "memory grew by {grown} bytes over the stream (bound {} for window {}, {} channels, \
             frames of {})",
            self.bound_bytes,
            self.cfg.model.window,
            self.cfg.model.channels,
            self.cfg.limits.max_frame_samples
        );
    }
}

// ---------------------------------------------------------------------------------------------
// The oracle

/// Follows one stream on its own and checks the gate's steps and decisions (see the module
/// docs for the invariants).
#[derive(Debug)]
struct Oracle {
    model: Arc<GateModel>,
    c: usize,
    w: usize,
    hop: usize,
    lo: Vec<f32>,
    hi: Vec<f32>,
    gate: GateConfig,
    incremental: bool,
    max_frame: usize,
    budget: bool,
    // Frames: the contiguous accepted samples since the last restart (row-major, the first at
    // `hist_start`), the window schedule, and what the incremental state has seen since its
    // last reset (first and last sample).
    next: Option<u64>,
    hist_start: u128,
    hist: VecDeque<f32>,
    filled: usize,
    since_emit: usize,
    inc: Option<(u128, u128)>,
    // Whole windows.
    last_window: Option<u64>,
    /// Which kind of message the gate was last given (`true`: a whole window), if any.
    track: Option<bool>,
    // Decisions: the clean scores since the last reset (at most `filter_len`), the
    // in-distribution verdicts in a row, and the incremental resynchronisation.
    filter_len: usize,
    filter: VecDeque<f64>,
    verdicts: u64,
    untrusted_until: u64,
    /// The run of in-distribution verdicts: whether it came from whole windows, and its last
    /// verdict's `seq` (each is `hop` samples after the one before).
    run_window: bool,
    run_last: u64,
    // The hold and ramp, as specified: stream time is `(seq - origin) / rate`, `origin` the
    // first verdict's `seq` since the gate last disengaged for a problem, a failure or a warm-up
    // (not for an out-of-distribution verdict) or was rebound; `id_since` the time of the first
    // in-distribution verdict of the run, `engaged_at` the time the hold had passed.
    origin: Option<u64>,
    id_since: Option<f64>,
    engaged_at: Option<f64>,
}

fn problem_of(step: &Step) -> Option<(u64, Reason)> {
    match step {
        Step::Problem {
            seq,
            reason,
            detail,
        } => {
            assert!(!detail.is_empty(), "a problem without a detail: {step:?}");
            Some((*seq, *reason))
        }
        _ => None,
    }
}

#[track_caller]
fn expect_problem(step: Option<&Step>, seq: u128, reason: Reason, why: &str) {
    match step.and_then(problem_of) {
        Some((s, r)) if u128::from(s) == seq && r == reason => {}
        _ => panic!("{why}: expected a {reason} problem at {seq}, got {step:?}"),
    }
}

/// Like [`expect_problem`], and the detail says `words` (compared with runs of whitespace taken
/// as one space).
#[track_caller]
fn expect_problem_saying(step: Option<&Step>, seq: u128, reason: Reason, why: &str, words: &str) {
    expect_problem(step, seq, reason, why);
    if let Some(Step::Problem { detail, .. }) = step {
        let said = detail.split_whitespace().collect::<Vec<_>>().join(" ");
        assert!(
            said.contains(words),
            "{why}: the problem's detail does not say \"{words}\": {detail:?}"
        );
    }
}

impl Oracle {
    fn new(
        model: Arc<GateModel>,
        cfg: &StreamConfig,
        incremental: bool,
        filter_len: usize,
    ) -> Self {
        let m = &model.manifest;
        Self {
            c: m.channels.len(),
            w: m.window,
            hop: cfg.hop.max(1),
            lo: m.channels.iter().map(|c| c.min as f32).collect(),
            hi: m.channels.iter().map(|c| c.max as f32).collect(),
            gate: cfg.gate,
            incremental,
            max_frame: cfg.limits.max_frame_samples,
            budget: cfg.limits.burst_s.is_some(),
            next: None,
            hist_start: 0,
            hist: VecDeque::new(),
            filled: 0,
            since_emit: 0,
            inc: None,
            last_window: None,
            track: None,
            filter_len,
            filter: VecDeque::new(),
            verdicts: 0,
            untrusted_until: 0,
            run_window: false,
            run_last: 0,
            origin: None,
            id_since: None,
            engaged_at: None,
            model,
        }
    }

    fn shrink(&mut self) {
        self.hist.shrink_to_fit();
        self.filter.shrink_to_fit();
    }

    /// The intake's answer to one message.
    fn admission(&self, msg: &Message<'_>, a: &Admitted<'_>) {
        let refused = |a: &Admitted<'_>| match a {
            Admitted::Refused { problem, lost } => {
                let (_, r) = problem_of(problem)
                    .unwrap_or_else(|| panic!("a refusal that is not a problem: {problem:?}"));
                Some((r, *lost))
            }
            _ => None,
        };
        match *msg {
            Message::Open | Message::Empty => {
                assert_eq!(
                    refused(a),
                    Some((Reason::InvalidInput, None)),
                    "{msg:?} -> {a:?}"
                );
            }
            Message::Frames { seq, samples } => {
                let n = (samples.len() / self.c) as u64;
                if samples.len() > self.max_frame.saturating_mul(self.c) {
                    assert_eq!(
                        refused(a),
                        Some((Reason::InvalidInput, Some((seq, n)))),
                        "an oversized frame of {} values",
                        samples.len()
                    );
                    return;
                }
                match refused(a) {
                    None => {
                        assert!(
                            matches!(a, Admitted::Frames { seq: s, samples: x } if *s == seq && x.len() == samples.len())
                        );
                    }
                    Some(r) => {
                        assert!(self.budget && n > 0, "refused without a budget: {a:?}");
                        assert_eq!(r, (Reason::Overload, Some((seq, n))), "{a:?}");
                    }
                }
            }
            Message::Window { seq, data } => match refused(a) {
                None => {
                    assert!(
                        matches!(a, Admitted::Window { seq: s, data: x } if *s == seq && x.len() == data.len())
                    );
                }
                Some(r) => {
                    assert!(self.budget, "refused without a budget: {a:?}");
                    assert_eq!(r, (Reason::Overload, None), "{a:?}");
                }
            },
        }
    }

    fn restart(&mut self) {
        self.hist.clear();
        self.filled = 0;
        self.since_emit = 0;
        self.inc = None;
    }

    /// A frame the intake refused: its samples are lost.
    fn lost(&mut self, seq: u64, n: u64) {
        self.restart();
        let end = seq.saturating_add(n);
        self.next = Some(self.next.map_or(end, |e| e.max(end)));
    }

    fn invalid(&self, row: &[f32]) -> bool {
        row.iter()
            .enumerate()
            .any(|(ch, &v)| v.is_nan() || v < self.lo[ch] || v > self.hi[ch])
    }

    fn at_rail(&self, row: &[f32]) -> bool {
        row.iter()
            .enumerate()
            .any(|(ch, &v)| v <= self.lo[ch] || v >= self.hi[ch])
    }

    /// Whether a sample-major window is a sensor fault (a sample at a rail, a frozen channel).
    fn faulty(&self, rows: &[f32]) -> bool {
        let c = self.c;
        rows.chunks_exact(c).any(|r| self.at_rail(r))
            || (0..c).any(|ch| {
                rows.chunks_exact(c)
                    .all(|r| r[ch].to_bits() == rows[ch].to_bits())
            })
    }

    fn standardise(&self, v: f32, ch: usize) -> f32 {
        (v - self.model.mean[ch]) * self.model.inv_std[ch]
    }

    /// The accepted rows `from..=to` (row-major), which must all be in the history.
    fn rows(&self, from: u128, to: u128, what: &str) -> Vec<f32> {
        let end = self.hist_start + (self.hist.len() / self.c) as u128;
        assert!(
            from >= self.hist_start && to < end && from <= to,
            "{what}: samples {from}..={to} were not all accepted contiguously since the last \
             restart (accepted: {}..{end})",
            self.hist_start
        );
        let a = ((from - self.hist_start) as usize) * self.c;
        let b = ((to - self.hist_start + 1) as usize) * self.c;
        self.hist.range(a..b).copied().collect()
    }

    /// The gate was given a frame (`window` false) or a whole window at `seq`: after the other
    /// kind, the first step is a problem (the two kinds' sequence numbers are unrelated, so the
    /// filter and the hold start over). The steps after it.
    fn switch_track<'s>(&mut self, window: bool, seq: u64, steps: &'s [Step]) -> &'s [Step] {
        if self.track.replace(window).is_none_or(|w| w == window) {
            return steps;
        }
        let words = if window {
            "the stream switched from frames to whole windows"
        } else {
            "the stream switched from whole windows to frames"
        };
        expect_problem_saying(
            steps.first(),
            seq.into(),
            Reason::InvalidInput,
            "a switch between frames and whole windows",
            words,
        );
        &steps[1..]
    }

    /// An admitted frame and the steps the gate made of it.
    fn frames(&mut self, seq: u64, samples: &[f32], steps: &[Step]) {
        let c = self.c;
        let w = self.w as u128;
        let steps = self.switch_track(false, seq, steps);
        if samples.is_empty() || !samples.len().is_multiple_of(c) {
            assert_eq!(steps.len(), 1, "{steps:?}");
            expect_problem(
                steps.first(),
                seq.into(),
                Reason::InvalidInput,
                "ragged frame",
            );
            return;
        }
        let n = samples.len() / c;
        // The end of the sequence space: a frame's samples must leave a next sequence number
        // (the last may be u64::MAX - 1). Refused whatever came before; the stream starts over
        // and any next frame is a fresh start.
        if seq.checked_add(n as u64).is_none() {
            assert_eq!(steps.len(), 1, "a frame past u64::MAX: {steps:?}");
            expect_problem_saying(
                steps.first(),
                seq.into(),
                Reason::InvalidInput,
                "a frame past u64::MAX",
                "runs past the last sequence number (2^64 - 1)",
            );
            self.restart();
            self.next = None;
            return;
        }
        let mut steps = steps.iter().peekable();
        if let Some(next) = self.next {
            if seq < next {
                expect_problem(
                    steps.next(),
                    seq.into(),
                    Reason::InvalidInput,
                    "reordered frame",
                );
                assert!(steps.next().is_none(), "a dropped frame made windows");
                return;
            }
            if seq > next {
                expect_problem(steps.next(), seq.into(), Reason::SensorFault, "gap");
                self.restart();
            }
        }
        self.next = Some(seq + n as u64);
        if let Some(i) = samples.chunks_exact(c).position(|r| self.invalid(r)) {
            self.restart();
            expect_problem(
                steps.next(),
                u128::from(seq) + i as u128,
                Reason::InvalidInput,
                "invalid value",
            );
            assert!(steps.next().is_none(), "an invalid frame made windows");
            return;
        }
        // Accepted: keep at most a window of older rows, then the frame.
        let keep = self.w * c;
        while self.hist.len() > keep {
            for _ in 0..c {
                self.hist.pop_front();
            }
            self.hist_start += 1;
        }
        if self.hist.is_empty() {
            self.hist_start = seq.into();
        }
        let expected = self.hist_start + (self.hist.len() / c) as u128;
        assert_eq!(
            expected,
            u128::from(seq),
            "a frame at {seq} is taken as the continuation of samples that end at {} (a \
             duplicate or a jump accepted as contiguous)",
            expected - 1
        );
        self.hist.extend(samples.iter().copied());
        let mut ends = Vec::new();
        for i in 0..n {
            self.filled = (self.filled + 1).min(self.w);
            self.since_emit += 1;
            if self.filled == self.w && self.since_emit >= self.hop {
                self.since_emit = 0;
                ends.push(u128::from(seq) + i as u128);
            }
        }
        let rest: Vec<&Step> = steps.collect();
        assert_eq!(
            rest.iter().map(|s| u128::from(s.seq())).collect::<Vec<_>>(),
            ends,
            "windows of a frame of {n} at {seq} (window {}, hop {}): {rest:?}",
            self.w,
            self.hop
        );
        for (step, &end) in rest.into_iter().zip(&ends) {
            let from = end + 1 - w;
            let rows = self.rows(from, end, "a window from frames");
            let faulty = self.faulty(&rows);
            match step {
                Step::Problem { reason, .. } => {
                    assert!(
                        faulty && *reason == Reason::SensorFault,
                        "a window at {end} reported as {reason} (faulty: {faulty})"
                    );
                }
                _ if faulty => {
                    panic!("a faulty window (rail or frozen) at {end} is scored: {step:?}")
                }
                Step::Score { input, .. } => {
                    assert!(!self.incremental, "a full-window step in incremental mode");
                    let want = self.channel_major(&rows);
                    assert!(
                        bits_eq(input, &want),
                        "the window at {end} does not carry its samples, standardised"
                    );
                }
                Step::Advance { reset, samples, .. } => {
                    assert!(self.incremental, "an advance in full-window mode");
                    assert!(
                        !samples.is_empty()
                            && samples.len() % c == 0
                            && samples.len() / c <= self.w,
                        "an advance of {} values (window {}, {c} channels)",
                        samples.len(),
                        self.w
                    );
                    let k = (samples.len() / c) as u128;
                    let first = end + 1 - k;
                    let fed = self.rows(first, end, "an advance");
                    let want: Vec<f32> = fed
                        .chunks_exact(c)
                        .flat_map(|r| r.iter().enumerate().map(|(ch, &v)| self.standardise(v, ch)))
                        .collect();
                    assert!(
                        bits_eq(samples, &want),
                        "the advance at {end} does not carry its samples"
                    );
                    let start = if *reset {
                        first
                    } else {
                        let (start, last) = self.inc.unwrap_or_else(|| {
                            panic!("an advance at {end} without reset after a restart")
                        });
                        assert_eq!(
                            last + 1,
                            first,
                            "the advance at {end} does not continue the model state (fed up to {last})"
                        );
                        start
                    };
                    assert!(
                        start <= from,
                        "the model state scored at {end} has seen samples {start}..={end} only, \
                         not the whole window from {from}"
                    );
                    self.inc = Some((start, end));
                }
            }
        }
    }

    fn channel_major(&self, rows: &[f32]) -> Vec<f32> {
        let (c, w) = (self.c, self.w);
        let mut out = vec![0.0; c * w];
        for (t, r) in rows.chunks_exact(c).enumerate() {
            for (ch, &v) in r.iter().enumerate() {
                out[ch * w + t] = self.standardise(v, ch);
            }
        }
        out
    }

    /// An admitted whole window and the step the gate made of it.
    fn window(&mut self, seq: u64, data: &[f32], steps: &[Step]) {
        let steps = self.switch_track(true, seq, steps);
        assert_eq!(steps.len(), 1, "a window makes one step: {steps:?}");
        let step = &steps[0];
        let hop = self.hop as u64;
        if let Some(last) = self.last_window {
            if seq <= last {
                return expect_problem(
                    Some(step),
                    seq.into(),
                    Reason::InvalidInput,
                    "window reordered",
                );
            }
            if seq - last != hop {
                self.last_window = Some(seq);
                let r = if seq - last > hop {
                    Reason::SensorFault
                } else {
                    Reason::InvalidInput
                };
                return expect_problem(Some(step), seq.into(), r, "window spacing");
            }
        }
        self.last_window = Some(seq);
        if data.len() != self.w * self.c {
            return expect_problem(
                Some(step),
                seq.into(),
                Reason::InvalidInput,
                "window length",
            );
        }
        if data.chunks_exact(self.c).any(|r| self.invalid(r)) {
            return expect_problem(Some(step), seq.into(), Reason::InvalidInput, "window value");
        }
        if self.faulty(data) {
            return expect_problem(Some(step), seq.into(), Reason::SensorFault, "window fault");
        }
        match step {
            Step::Score { seq: s, input } => {
                assert_eq!(*s, seq);
                assert!(
                    bits_eq(input, &self.channel_major(data)),
                    "the window at {seq} is not its data, standardised"
                );
            }
            other => panic!("a clean window at {seq} is not scored: {other:?}"),
        }
    }

    /// The stream moved to `model` (compatible).
    fn rebound(&mut self, model: Arc<GateModel>, incremental: bool, filter_len: usize) {
        self.model = model;
        self.incremental = incremental;
        self.filter_len = filter_len;
        self.filter.clear();
        self.disengage();
        self.untrusted_until = 0;
        // The incremental state starts over on the kept samples.
        self.inc = None;
    }

    fn median(&self) -> f64 {
        let mut v: Vec<f64> = self.filter.iter().copied().collect();
        v.sort_by(f64::total_cmp);
        let n = v.len();
        if n % 2 == 1 {
            v[n / 2]
        } else {
            (v[n / 2 - 1] + v[n / 2]) / 2.0
        }
    }

    /// One decision, for `step` resolved with `score`.
    fn decision(
        &mut self,
        step: &Step,
        from_window: bool,
        score: &Option<Result<f64, ScoreFailure>>,
        d: &GateDecision,
    ) {
        let seq = step.seq();
        let m = &self.model.manifest;
        assert_eq!(d.seq, seq, "{d:?}");
        assert!(
            d.torque_scale.is_finite() && (0.0..=1.0).contains(&d.torque_scale),
            "torque scale {}",
            d.torque_scale
        );
        assert_eq!(
            d.assist,
            d.torque_scale > 0.0,
            "assist and torque scale disagree: {d:?}"
        );
        assert_eq!(d.threshold.to_bits(), m.threshold.to_bits());
        if let Some(p) = d.p_ood {
            assert!((0.0..=1.0).contains(&p), "p_ood {p}");
        }
        if d.assist {
            assert_eq!(d.reason, Reason::InDistribution, "{d:?}");
            assert_eq!(d.ood, Some(false), "{d:?}");
            let f = d.filtered_score.unwrap_or(f64::NAN);
            assert!(
                f <= d.threshold,
                "an assist with filtered score {f} over {}",
                d.threshold
            );
            assert!(d.p_ood.is_some(), "{d:?}");
        }
        let expect = |want: Reason| {
            assert!(
                !d.assist && d.reason == want && d.torque_scale == 0.0,
                "expected a disengaging {want} decision for {step:?} / {score:?}, got {d:?}"
            );
        };
        let Step::Problem { reason, .. } = step else {
            return self.scored(seq, from_window, score, d);
        };
        expect(*reason);
        assert!(d.filtered_score.is_none() && d.ood.is_none(), "{d:?}");
        self.filter.clear();
        self.disengage();
    }

    fn scored(
        &mut self,
        seq: u64,
        from_window: bool,
        score: &Option<Result<f64, ScoreFailure>>,
        d: &GateDecision,
    ) {
        let expect = |want: Reason| {
            assert!(
                !d.assist && d.reason == want && d.torque_scale == 0.0,
                "expected a disengaging {want} decision at {seq} for {score:?}, got {d:?}"
            );
        };
        let sc = score
            .clone()
            .unwrap_or_else(|| Err(ScoreFailure::Model("window was not scored".into())));
        if sc.is_err() {
            self.filter.clear();
        }
        if self.incremental && matches!(sc, Err(ref e) if !matches!(e, ScoreFailure::Late(_))) {
            self.untrusted_until = seq.saturating_add(self.w as u64);
        }
        match sc {
            Ok(_) if self.incremental && seq < self.untrusted_until => {
                expect(Reason::WarmUp);
                self.disengage();
            }
            Ok(s) if s.is_finite() => {
                self.filter.push_back(s);
                while self.filter.len() > self.filter_len {
                    self.filter.pop_front();
                }
                if self.filter.len() < self.filter_len {
                    expect(Reason::WarmUp);
                    assert_eq!(d.score, Some(s));
                    self.disengage();
                    return;
                }
                let med = self.median();
                assert!(
                    d.filtered_score == Some(med),
                    "filtered score {:?}, the median of the last {} clean scores {:?} is {med}",
                    d.filtered_score,
                    self.filter_len,
                    self.filter
                );
                let ood = med > self.model.manifest.threshold;
                assert_eq!(d.ood, Some(ood), "{d:?}");
                // A verdict: the stream time counts from here if it does not already.
                let t = self.time(seq);
                if ood {
                    expect(Reason::OutOfDistribution);
                    self.verdicts = 0;
                    self.id_since = None;
                    self.engaged_at = None;
                    return;
                }
                let k = self.verdicts + 1;
                if k > 1 {
                    assert_eq!(
                        from_window, self.run_window,
                        "in-distribution verdicts in a row at {} and {seq}, one from frames and \
                         one from a whole window",
                        self.run_last
                    );
                    assert_eq!(
                        u128::from(seq),
                        u128::from(self.run_last) + self.hop as u128,
                        "in-distribution verdicts in a row at {} and {seq}, not one hop ({}) apart",
                        self.run_last,
                        self.hop
                    );
                }
                self.run_window = from_window;
                self.run_last = seq;
                self.verdicts = k;
                self.hold(seq, t, k, d);
            }
            Ok(_) => {
                expect(Reason::ModelError);
                self.filter.clear();
                self.disengage();
            }
            Err(ScoreFailure::Deadline(_) | ScoreFailure::Late(_)) => {
                expect(Reason::Deadline);
                self.disengage();
            }
            Err(ScoreFailure::Overload(_)) => {
                expect(Reason::Overload);
                self.disengage();
            }
            Err(ScoreFailure::Model(_)) => {
                expect(Reason::ModelError);
                self.disengage();
            }
        }
    }

    /// A problem, a failure, a warm-up or a rebind: the run of verdicts ends and the stream
    /// time's origin is forgotten (the next verdict is the new origin).
    fn disengage(&mut self) {
        self.verdicts = 0;
        self.origin = None;
        self.id_since = None;
        self.engaged_at = None;
    }

    /// Stream time of a verdict at `seq`: `(seq - origin) / rate`, the origin the first verdict
    /// since the last [`disengage`](Self::disengage).
    fn time(&mut self, seq: u64) -> f64 {
        let origin = *self.origin.get_or_insert(seq);
        assert!(
            seq >= origin,
            "a verdict at {seq} before the first one ({origin}) since the gate disengaged"
        );
        (seq - origin) as f64 / self.model.manifest.sample_rate_hz
    }

    /// The `k`-th in-distribution verdict in a row, at `seq` (stream time `t`), decided `d`.
    ///
    /// Counted in verdicts, whatever the sequence numbers: `k` verdicts `hop` samples apart
    /// span `(k - 1) * hop` samples, and an assist needs that to reach the hold time. Timed as
    /// specified: the hold passes at the first verdict `hold_s` after the run's first, and the
    /// torque scale then ramps from 0 (at that verdict) to 1 over `ramp_s` (at once without a
    /// ramp); the gate assists exactly when the scale is positive.
    fn hold(&mut self, seq: u64, t: f64, k: u64, d: &GateDecision) {
        let rate = self.model.manifest.sample_rate_hz;
        let (hold, ramp) = (self.gate.hold_s, self.gate.ramp_s);
        let span = (k - 1) as f64 * self.hop as f64 / rate;
        assert!(
            !d.assist || span >= hold - 1e-9 * hold.max(1.0),
            "assist at {seq} after {k} in-distribution verdicts ({span} s at hop {} and {rate} Hz), \
             before the hold time of {hold} s",
            self.hop
        );
        let since = *self.id_since.get_or_insert(t);
        if self.engaged_at.is_none() && t - since >= hold {
            self.engaged_at = Some(t);
        }
        let scale = match self.engaged_at {
            None => 0.0,
            Some(_) if ramp <= 0.0 => 1.0,
            Some(e) => ((t - e) / ramp).clamp(0.0, 1.0),
        };
        let reason = if scale > 0.0 {
            Reason::InDistribution
        } else {
            Reason::Hold
        };
        assert!(
            d.torque_scale.to_bits() == scale.to_bits() && d.reason == reason,
            "in-distribution verdict {k} in a row at {seq} (origin {:?}, t {t} s, in distribution \
             since {since} s, hold {hold} s, engaged at {:?}, ramp {ramp} s): expected torque \
             scale {scale} ({reason}), got {d:?}",
            self.origin,
            self.engaged_at
        );
    }
}

fn bits_eq(a: &[f32], b: &[f32]) -> bool {
    a.len() == b.len() && a.iter().zip(b).all(|(x, y)| x.to_bits() == y.to_bits())
}

// ---------------------------------------------------------------------------------------------
// Target `stream_request_decode`

/// Arbitrary bytes as one `StreamRequest`; if they decode, the message goes through four fresh
/// streams (full-window and incremental, each cold and after a clean warm-up that leaves the
/// gate assisting), every step resolved with a made-up in-distribution score, then one more
/// clean frame.
pub fn run_decode(data: &[u8]) -> Stats {
    let Ok(req) = pb::StreamRequest::decode(data) else {
        return Stats::default();
    };
    let mut total = Stats::default();
    for incremental in [false, true] {
        for warm in [false, true] {
            let mut d = Driver::new(StreamConfig::small(incremental));
            let rate = d.cfg.model.rate_hz;
            let mut now = 0.0;
            let mut next = 0u64;
            let clean = |d: &mut Driver, seq: u64, n: u64, now: f64| {
                let c = d.cfg.model.channels;
                let samples = (seq..seq + n)
                    .flat_map(|t| (0..c).map(move |ch| clean_value(t, ch)))
                    .collect();
                let req = pb::StreamRequest {
                    msg: Some(pb::stream_request::Msg::Frames(pb::Frames { seq, samples })),
                };
                d.on_message(&req, now);
                while d.resolve_one(ScoreChoice::Low).is_some() {}
            };
            if warm {
                for _ in 0..6 {
                    now += 8.0 / rate;
                    clean(&mut d, next, 8, now);
                    next += 8;
                }
                assert!(
                    d.stats.assisting,
                    "the warm-up does not reach assist: {:?}",
                    d.stats
                );
            }
            d.on_message(&req, now);
            while d.resolve_one(ScoreChoice::Low).is_some() {}
            d.check_memory();
            now += 8.0 / rate;
            let after = d.intake.last_seq().saturating_add(1).max(next);
            if after < u64::MAX - 64 {
                clean(&mut d, after, 8, now);
            }
            d.check_memory();
            total.messages += d.stats.messages;
            total.refused += d.stats.refused;
            total.steps += d.stats.steps;
            total.decisions += d.stats.decisions;
            total.assists += d.stats.assists;
        }
    }
    total
}

// ---------------------------------------------------------------------------------------------
// Target `stream_sequence`

/// The stream's configuration, one byte per choice (all zero: 2 channels at 100 Hz, window 8,
/// hop 2, a filter of 2, hold 0.02 s, no ramp, frames of at most 32, burst 0.5 s, full-window,
/// threshold 0.5, every step resolved at once).
#[derive(Debug, Clone, Copy, Arbitrary)]
pub struct Header {
    pub channels: u8,
    pub window: u8,
    pub median: u8,
    pub at_hop: u8,
    pub hop: u8,
    pub rate: u8,
    pub hold: u8,
    pub ramp: u8,
    pub max_frame: u8,
    pub burst: u8,
    pub threshold: u8,
    /// 0: a model without incremental weights; 1: incremental; 2: weights, but full-window.
    pub mode: u8,
    pub lag: u8,
}

fn pick<T: Copy>(x: u8, from: &[T]) -> T {
    from[x as usize % from.len()]
}

impl Header {
    pub const LEN: usize = 13;

    pub fn config(&self) -> StreamConfig {
        let window = pick(self.window, &[8, 4, 2, 16, 3, 5, 32, 12]);
        let mode = self.mode % 3;
        StreamConfig {
            model: ModelSpec {
                channels: pick(self.channels, &[2, 1, 3]),
                window,
                median: pick(self.median, &[3, 1, 2, 4, 6, 9]),
                at_hop: pick(self.at_hop, &[1, 2, 3]),
                rate_hz: pick(self.rate, &[100.0, 175.0, 1000.0, 1.0, 33.3]),
                threshold: pick(self.threshold, &[0.5, 0.0, 1e-3, 100.0, -1.0]),
                version: 1,
                incremental: mode != 0,
                mean_shift: 0.0,
            },
            hop: pick(self.hop, &[2, 1, 3, 4, 5, 8, window, window + 1]),
            gate: GateConfig {
                hold_s: pick(self.hold, &[0.02, 0.0, 0.05, 0.5, 0.011]),
                ramp_s: pick(self.ramp, &[0.0, 0.02, 0.5, 1e-9]),
            },
            limits: IntakeLimits {
                max_frame_samples: pick(self.max_frame, &[32, 1, 2, 4, 8, 16, 64, 5]),
                burst_s: pick(
                    self.burst,
                    &[Some(0.5), None, Some(0.0), Some(0.1), Some(10.0)],
                ),
            },
            incremental: mode == 1,
            lag: pick(self.lag, &[0, 1, 4, 16, 64]),
        }
    }
}

/// How long before a message arrives (the server's clock since the stream opened).
#[derive(Debug, Clone, Copy, Arbitrary)]
pub enum Dt {
    /// As long as the message's samples take at the sample rate (a real-time device).
    Paced,
    None,
    Samples(u16),
    Millis(u16),
    /// 10^6 s.
    Huge,
    /// 10^12 s (the clock is capped there).
    Enormous,
}

/// Which sequence number a frame starts at.
#[derive(Debug, Clone, Copy, Arbitrary)]
pub enum FrameSeq {
    /// Right after the previous frame.
    Next,
    Zero,
    /// `k + 1` before the next one (a duplicate or reordered frame).
    Back(u8),
    /// `k + 1` samples missing.
    Skip(u8),
    /// `u64::MAX - k`.
    NearMax(u8),
    /// Around 2^53 (past f64's integer precision), plus `k`.
    Big(u8),
    Raw(u64),
}

/// How many samples (and values) a message has.
#[derive(Debug, Clone, Copy, Arbitrary)]
pub enum FrameLen {
    /// The intake's limit.
    MaxFrame,
    /// One hop.
    Hop,
    One,
    /// `k % (2 * max_frame + 1)` samples.
    Any(u16),
    /// Over the limit, up to twice it.
    Oversized(u8),
    /// `k % (max_frame + 1)` samples and a partial one.
    Ragged(u16, u8),
    Empty,
}

/// Which sequence number a whole window ends at.
#[derive(Debug, Clone, Copy, Arbitrary)]
pub enum WindowSeq {
    /// One hop after the previous window (the first: where the frames are).
    NextHop,
    /// At the last frame sample sent.
    AtFrames,
    Same,
    Back(u8),
    Skip(u8),
    Zero,
    NearMax(u8),
    Raw(u64),
}

#[derive(Debug, Clone, Copy, Arbitrary)]
pub enum WindowLen {
    Right,
    Short(u8),
    Long(u8),
    Empty,
    /// A whole window and part of a sample more.
    Ragged(u8),
}

/// The values of a message before its patches.
#[derive(Debug, Clone, Copy, Arbitrary)]
pub enum Fill {
    /// The clean signal at each sample's sequence number.
    Clean,
    /// Clean, but channel `k` holds one value (frozen).
    Frozen(u8),
    /// Every value the same.
    Constant(f32),
    /// Every value from the input.
    Raw,
}

/// A value written over one position.
#[derive(Debug, Clone, Copy, Arbitrary)]
pub enum Special {
    Nan,
    PosInf,
    NegInf,
    /// Exactly at the channel's minimum / maximum (a rail: saturation).
    Min,
    Max,
    /// Just outside the range.
    BelowMin,
    AboveMax,
    /// Just inside it.
    InsideMin,
    InsideMax,
    NegZero,
    Zero,
    /// The same channel's value one sample earlier.
    Repeat,
    Raw(f32),
}

#[derive(Debug, Clone, Copy, Arbitrary)]
pub struct Patch {
    pub at: u16,
    pub value: Special,
}

#[derive(Debug, Clone, Arbitrary)]
pub struct Content {
    pub fill: Fill,
    pub patches: Vec<Patch>,
}

#[derive(Debug, Clone, Arbitrary)]
pub enum Op {
    Frames {
        seq: FrameSeq,
        len: FrameLen,
        content: Content,
        dt: Dt,
    },
    Window {
        seq: WindowSeq,
        len: WindowLen,
        content: Content,
        dt: Dt,
    },
    /// A second `Open`.
    Open(Dt),
    /// A message with no content.
    Empty(Dt),
    Tick(Dt),
    /// Resolve up to `k` steps in flight.
    Resolve(u8),
    /// Move to rebind target `k` (two compatible versions, three incompatible ones).
    Rebind {
        target: u8,
        incremental: bool,
    },
}

/// The device side of a sequence: its clock and where its frames and windows are.
#[derive(Debug, Default)]
struct Device {
    now_s: f64,
    frames_next: u64,
    last_frame: Option<u64>,
    last_window: Option<u64>,
}

const MAX_OPS: usize = 4096;
const MAX_CLOCK_S: f64 = 1e12;

impl Device {
    fn tick(&mut self, dt: Dt, samples: usize, rate: f64) {
        let dt = match dt {
            Dt::Paced => samples as f64 / rate,
            Dt::None => 0.0,
            Dt::Samples(k) => f64::from(k) / rate,
            Dt::Millis(k) => f64::from(k) / 1000.0,
            Dt::Huge => 1e6,
            Dt::Enormous => 1e12,
        };
        self.now_s = (self.now_s + dt).min(MAX_CLOCK_S);
    }
}

fn fill(
    content: &Content,
    rows: usize,
    c: usize,
    first: u64,
    extra: usize,
    u: &mut Unstructured<'_>,
) -> Vec<f32> {
    let len = rows * c + extra;
    let mut v = Vec::with_capacity(len);
    for i in 0..len {
        let (t, ch) = (first.wrapping_add((i / c) as u64), i % c);
        v.push(match content.fill {
            Fill::Clean => clean_value(t, ch),
            Fill::Frozen(k) if ch == k as usize % c => clean_value(first, ch),
            Fill::Frozen(_) => clean_value(t, ch),
            Fill::Constant(x) => x,
            Fill::Raw => u.arbitrary().unwrap_or(0.0),
        });
    }
    for p in content.patches.iter().take(8) {
        if v.is_empty() {
            break;
        }
        let at = p.at as usize % v.len();
        let ch = at % c;
        let (lo, hi) = channel_range(ch);
        let (lo, hi) = (lo as f32, hi as f32);
        v[at] = match p.value {
            Special::Nan => f32::NAN,
            Special::PosInf => f32::INFINITY,
            Special::NegInf => f32::NEG_INFINITY,
            Special::Min => lo,
            Special::Max => hi,
            Special::BelowMin => lo.next_down(),
            Special::AboveMax => hi.next_up(),
            Special::InsideMin => lo.next_up(),
            Special::InsideMax => hi.next_down(),
            Special::NegZero => -0.0,
            Special::Zero => 0.0,
            Special::Repeat if at >= c => v[at - c],
            Special::Repeat => v[at],
            Special::Raw(x) => x,
        };
    }
    v
}

/// `EXOGATE_FUZZ_TRACE=1`: print each operation of a sequence and each decision (to read a crash
/// input).
fn trace() -> bool {
    static ON: std::sync::OnceLock<bool> = std::sync::OnceLock::new();
    *ON.get_or_init(|| std::env::var_os("EXOGATE_FUZZ_TRACE").is_some())
}

/// The fuzzer's bytes as a stream: a [`Header`], then operations until the bytes run out, the
/// score of each step drawn from the same bytes as it is resolved.
pub fn run_sequence(data: &[u8]) -> Stats {
    let mut u = Unstructured::new(data);
    let Ok(header) = Header::arbitrary(&mut u) else {
        return Stats::default();
    };
    let mut d = Driver::new(header.config());
    if trace() {
        eprintln!("stream: {:?}", d.cfg);
    }
    let (c, w, hop) = (d.cfg.model.channels, d.cfg.model.window, d.cfg.hop.max(1));
    let rate = d.cfg.model.rate_hz;
    let max_frame = d.cfg.limits.max_frame_samples;
    let mut dev = Device::default();
    for _ in 0..MAX_OPS {
        if u.is_empty() {
            break;
        }
        let Ok(op) = Op::arbitrary(&mut u) else { break };
        if trace() {
            eprintln!("op: {op:?}");
        }
        match op {
            Op::Frames {
                seq,
                len,
                content,
                dt,
            } => {
                let seq = match seq {
                    FrameSeq::Next => dev.frames_next,
                    FrameSeq::Zero => 0,
                    FrameSeq::Back(k) => dev.frames_next.saturating_sub(u64::from(k) + 1),
                    FrameSeq::Skip(k) => dev.frames_next.saturating_add(u64::from(k) + 1),
                    FrameSeq::NearMax(k) => u64::MAX - u64::from(k),
                    FrameSeq::Big(k) => (1u64 << 53) - 32 + u64::from(k),
                    FrameSeq::Raw(x) => x,
                };
                let (rows, extra) = match len {
                    FrameLen::MaxFrame => (max_frame, 0),
                    FrameLen::Hop => (hop, 0),
                    FrameLen::One => (1, 0),
                    FrameLen::Any(k) => (k as usize % (2 * max_frame + 1), 0),
                    FrameLen::Oversized(k) => (max_frame + 1 + k as usize % max_frame, 0),
                    FrameLen::Ragged(k, e) => (
                        k as usize % (max_frame + 1),
                        if c > 1 { 1 + e as usize % (c - 1) } else { 0 },
                    ),
                    FrameLen::Empty => (0, 0),
                };
                let samples = fill(&content, rows, c, seq, extra, &mut u);
                dev.tick(dt, rows, rate);
                dev.frames_next = seq.saturating_add(rows as u64);
                dev.last_frame = Some(seq.saturating_add(rows.saturating_sub(1) as u64));
                let req = pb::StreamRequest {
                    msg: Some(pb::stream_request::Msg::Frames(pb::Frames { seq, samples })),
                };
                d.on_message(&req, dev.now_s);
            }
            Op::Window {
                seq,
                len,
                content,
                dt,
            } => {
                let seq = match seq {
                    WindowSeq::NextHop => dev
                        .last_window
                        .map_or((w - 1) as u64, |l| l.saturating_add(hop as u64)),
                    WindowSeq::AtFrames => dev.last_frame.unwrap_or((w - 1) as u64),
                    WindowSeq::Same => dev.last_window.unwrap_or(0),
                    WindowSeq::Back(k) => dev
                        .last_window
                        .unwrap_or(0)
                        .saturating_sub(u64::from(k) + 1),
                    WindowSeq::Skip(k) => dev
                        .last_window
                        .unwrap_or(0)
                        .saturating_add(hop as u64 + u64::from(k) + 1),
                    WindowSeq::Zero => 0,
                    WindowSeq::NearMax(k) => u64::MAX - u64::from(k),
                    WindowSeq::Raw(x) => x,
                };
                let (rows, extra) = match len {
                    WindowLen::Right => (w, 0),
                    WindowLen::Short(k) => (w.saturating_sub(1 + k as usize % w), 0),
                    WindowLen::Long(k) => (w + 1 + k as usize % w, 0),
                    WindowLen::Empty => (0, 0),
                    WindowLen::Ragged(e) => (w, 1 + e as usize % c.saturating_sub(1).max(1)),
                };
                let first = seq.wrapping_sub(rows.saturating_sub(1) as u64);
                let data = fill(&content, rows, c, first, extra, &mut u);
                dev.tick(dt, hop, rate);
                dev.last_window = Some(seq);
                let req = pb::StreamRequest {
                    msg: Some(pb::stream_request::Msg::Window(pb::Window { seq, data })),
                };
                d.on_message(&req, dev.now_s);
            }
            Op::Open(dt) => {
                dev.tick(dt, 0, rate);
                let req = pb::StreamRequest {
                    msg: Some(pb::stream_request::Msg::Open(pb::Open::default())),
                };
                d.on_message(&req, dev.now_s);
            }
            Op::Empty(dt) => {
                dev.tick(dt, 0, rate);
                d.on_message(&pb::StreamRequest { msg: None }, dev.now_s);
            }
            Op::Tick(dt) => dev.tick(dt, hop, rate),
            Op::Resolve(k) => {
                for _ in 0..k {
                    let choice = ScoreChoice::draw(&mut u);
                    if d.resolve_one(choice).is_none() {
                        break;
                    }
                }
            }
            Op::Rebind {
                target,
                incremental,
            } => d.rebind(target as usize, incremental, &mut u),
        }
        d.resolve_to_lag(&mut u);
        d.check_memory();
    }
    d.resolve_all(&mut u);
    d.check_memory();
    d.stats
}

// ---------------------------------------------------------------------------------------------
// The seed corpus

/// The committed seed corpus, `(target, file name, bytes)`: a few small valid inputs per target
/// (the `seed_corpus_is_current` test checks the files against this, and writes them with
/// `EXOGATE_FUZZ_WRITE_CORPUS=1`).
pub fn seeds() -> Vec<(&'static str, &'static str, Vec<u8>)> {
    let enc = |msg: pb::stream_request::Msg| pb::StreamRequest { msg: Some(msg) }.encode_to_vec();
    let frames = |seq: u64, n: u64, edit: &dyn Fn(&mut Vec<f32>)| {
        let mut samples: Vec<f32> = (seq..seq + n)
            .flat_map(|t| (0..2).map(move |ch| clean_value(t, ch)))
            .collect();
        edit(&mut samples);
        enc(pb::stream_request::Msg::Frames(pb::Frames { seq, samples }))
    };
    let window = |seq: u64, n: u64| {
        let data = (seq + 1 - n..=seq)
            .flat_map(|t| (0..2).map(move |ch| clean_value(t, ch)))
            .collect();
        enc(pb::stream_request::Msg::Window(pb::Window { seq, data }))
    };
    let (_, hi) = channel_range(1);
    let mut out = vec![
        (
            "stream_request_decode",
            "frames_next",
            frames(48, 4, &|_| {}),
        ),
        (
            "stream_request_decode",
            "frames_nan",
            frames(48, 4, &|v| v[3] = f32::NAN),
        ),
        (
            "stream_request_decode",
            "frames_rail",
            frames(48, 4, &|v| v[5] = hi as f32),
        ),
        (
            "stream_request_decode",
            "frames_gap",
            frames(100, 8, &|_| {}),
        ),
        (
            "stream_request_decode",
            "frames_reordered",
            frames(40, 8, &|_| {}),
        ),
        (
            "stream_request_decode",
            "frames_ragged",
            frames(48, 2, &|v| v.truncate(3)),
        ),
        (
            "stream_request_decode",
            "frames_over_budget",
            frames(48, 60, &|_| {}),
        ),
        (
            "stream_request_decode",
            "frames_oversized",
            frames(48, 65, &|_| {}),
        ),
        ("stream_request_decode", "window_first", window(7, 8)),
        ("stream_request_decode", "window_short", window(7, 5)),
        (
            "stream_request_decode",
            "open",
            enc(pb::stream_request::Msg::Open(pb::Open {
                device_id: "exo-1".into(),
                model: "fuzz".into(),
                version: 1,
                channels: vec!["c0".into(), "c1".into()],
                sample_rate_hz: 100.0,
                hop: 2,
            })),
        ),
        ("stream_request_decode", "empty", Vec::new()),
    ];
    // Sequences: a header, then zeros (each zero operation is a clean, paced frame of the
    // intake's limit at the next sequence number, and each zero score is in distribution).
    let seq = |header: [u8; Header::LEN]| {
        let mut v = header.to_vec();
        v.resize(Header::LEN + 400, 0);
        v
    };
    let h = |edit: &dyn Fn(&mut [u8; Header::LEN])| {
        let mut b = [0u8; Header::LEN];
        edit(&mut b);
        seq(b)
    };
    out.extend([
        ("stream_sequence", "clean_full_window", h(&|_| {})),
        ("stream_sequence", "clean_incremental", h(&|b| b[11] = 1)),
        (
            "stream_sequence",
            "clean_weights_full_window",
            h(&|b| b[11] = 2),
        ),
        ("stream_sequence", "clean_lag16", h(&|b| b[12] = 3)),
        (
            "stream_sequence",
            "clean_3ch_w16_hop1_incremental",
            h(&|b| {
                b[0] = 2; // 3 channels
                b[1] = 3; // window 16
                b[4] = 1; // hop 1
                b[8] = 6; // frames of 64
                b[11] = 1;
            }),
        ),
        (
            "stream_sequence",
            "clean_1ch_w4_ramp",
            h(&|b| {
                b[0] = 1; // 1 channel
                b[1] = 1; // window 4
                b[7] = 2; // ramp 0.5 s
                b[6] = 1; // no hold
            }),
        ),
    ]);
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::path::{Path, PathBuf};
    use std::sync::Mutex;

    /// The memory check counts the whole process: one test at a time.
    static SERIAL: Mutex<()> = Mutex::new(());

    fn here(p: &str) -> PathBuf {
        Path::new(env!("CARGO_MANIFEST_DIR")).join(p)
    }

    fn files(dir: &str) -> Vec<PathBuf> {
        let mut v: Vec<PathBuf> = std::fs::read_dir(here(dir))
            .map(|d| d.filter_map(|e| e.ok().map(|e| e.path())).collect())
            .unwrap_or_default();
        v.retain(|p| p.is_file() && p.file_name().is_some_and(|n| n != ".gitkeep"));
        v.sort();
        v
    }

    #[test]
    fn seed_corpus_is_current() {
        let _g = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
        let write = std::env::var_os("EXOGATE_FUZZ_WRITE_CORPUS").is_some();
        for (target, name, bytes) in seeds() {
            let path = here(&format!("corpus/{target}/{name}"));
            if write {
                std::fs::create_dir_all(path.parent().unwrap_or(Path::new(".")))
                    .unwrap_or_else(|e| panic!("{e}"));
                std::fs::write(&path, &bytes).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
            }
            let on_disk =
                std::fs::read(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
            assert_eq!(
                on_disk,
                bytes,
                "{} is stale: EXOGATE_FUZZ_WRITE_CORPUS=1 cargo test",
                path.display()
            );
        }
    }

    /// Every committed input (seeds, regressions) passes, and the seeds reach an assist (the
    /// invariants are not checked on streams that never engage).
    #[test]
    fn corpora_and_regressions_pass() {
        let _g = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
        for (target, run) in [
            ("stream_request_decode", run_decode as fn(&[u8]) -> Stats),
            ("stream_sequence", run_sequence),
        ] {
            let mut assists = 0;
            for f in files(&format!("corpus/{target}")) {
                let data = std::fs::read(&f).unwrap_or_else(|e| panic!("{}: {e}", f.display()));
                let s = run(&data);
                if target == "stream_sequence" {
                    assert!(s.assists > 0, "{}: no assist ({s:?})", f.display());
                }
                assists += s.assists;
            }
            assert!(assists > 0, "{target}: no seed reaches an assist");
            for f in files(&format!("regressions/{target}")) {
                let data = std::fs::read(&f).unwrap_or_else(|e| panic!("{}: {e}", f.display()));
                run(&data);
            }
        }
    }
}
