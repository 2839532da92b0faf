//! Cross-stream batching in front of one model version.
//!
//! The model lives on its own OS thread, fed by a bounded channel. Batching is continuous: the
//! thread runs as soon as it is idle, with the first waiting job and whatever else is queued, and
//! what arrives while a batch runs forms the next batch. So a job on an idle model waits for
//! nothing (light load pays no batching delay), and under load the batches fill by themselves
//! (a bigger batch is cheaper per item, so the thread catches up instead of falling behind). A
//! fixed wait for company can be configured (`max_wait` for incremental advances,
//! `window_max_wait` for whole windows; both 0 by default): it trades latency for fewer, larger
//! batches at medium load, and never runs past the earliest deadline in the batch minus the
//! recent inference time, so batching never holds a window past its deadline. Submitting never
//! blocks: a full queue is answered at once (the stream disengages with reason overload) instead
//! of stalling the gate.
//!
//! A panic in inference (the backend or the score head) costs the batch it happened in, not the
//! thread: its jobs are answered `model_error` (their reply channels close) and the thread takes
//! the next batch, which is the restart. Batches that keep panicking mark the batcher unhealthy
//! ([`Batcher::healthy`]), which turns the server's health NOT_SERVING and `/ready` 503 until a
//! batch succeeds again.
//!
//! Two kinds of job:
//! - a whole standardised window, scored by the [`Backend`] (ONNX Runtime): windows of all
//!   streams in the batch go into one call; a window already past its deadline is answered with
//!   [`ScoreFailure::Deadline`] without running (expired work is dropped before it costs
//!   anything);
//! - an incremental advance (ensembles with verified TCN weights): a stream's new samples are
//!   pushed through its [`TcnState`]; the streams in the batch step together, one matrix product
//!   per layer and sample round. An advance past its deadline is still computed, because the
//!   stream's state must not lose samples: one sample's step at the batch's size costs far less
//!   than the whole-window resynchronisation that dropping it would force on the stream. It is
//!   answered [`ScoreFailure::Late`] (a deadline decision; the state stays trusted).

use std::collections::VecDeque;
use std::panic::AssertUnwindSafe;
use std::sync::atomic::{AtomicU32, Ordering};
use std::sync::mpsc::{Receiver, SyncSender, TrySendError, sync_channel};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use exogate_gate::bundle::GateModel;
use exogate_gate::infer::Backend;
use exogate_gate::pipeline::ScoreFailure;
use exogate_gate::score::ensemble_variance;
use exogate_gate::tcn::{TcnModel, TcnScratch, TcnState};
use tokio::sync::oneshot;

use crate::metrics::Metrics;

#[derive(Debug, Clone, Copy)]
pub struct BatchConfig {
    pub max_batch: usize,
    /// Longest wait for more jobs when the batch holds incremental advances (0: continuous
    /// batching, run at once with what is queued).
    pub max_wait: Duration,
    /// Longest wait for more jobs when the batch holds only whole windows (0: continuous).
    pub window_max_wait: Duration,
    pub queue: usize,
}

impl Default for BatchConfig {
    fn default() -> Self {
        Self {
            max_batch: 64,
            max_wait: Duration::ZERO,
            window_max_wait: Duration::ZERO,
            queue: 4096,
        }
    }
}

pub type ScoreReply = Result<f64, ScoreFailure>;

/// One stream's incremental model state, shared between its stream task (which owns it) and the
/// inference thread (which steps it). The lock is uncontended: one stream's jobs run in order on
/// one thread.
pub type SharedState = Arc<Mutex<TcnState>>;

enum Job {
    Window {
        input: Vec<f32>,
        deadline: Instant,
        reply: oneshot::Sender<ScoreReply>,
    },
    Advance {
        state: SharedState,
        reset: bool,
        samples: Vec<f32>,
        deadline: Instant,
        reply: oneshot::Sender<ScoreReply>,
    },
}

impl Job {
    fn deadline(&self) -> Instant {
        match self {
            Self::Window { deadline, .. } | Self::Advance { deadline, .. } => *deadline,
        }
    }
}

/// Handle to a model version's inference thread. Cloning is cheap; the thread ends when every
/// handle is dropped.
#[derive(Debug, Clone)]
pub struct Batcher {
    tx: SyncSender<Job>,
    tcn: Option<Arc<TcnModel>>,
    /// Batches in a row whose inference panicked (0 after any batch that did not).
    panics_in_a_row: Arc<AtomicU32>,
    metrics: Metrics,
}

/// Batches in a row that must panic before a batcher counts as unhealthy.
pub const UNHEALTHY_AFTER_PANICS: u32 = 3;

impl std::fmt::Debug for Job {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Self::Window { .. } => f.write_str("Job::Window"),
            Self::Advance { .. } => f.write_str("Job::Advance"),
        }
    }
}

impl Batcher {
    pub fn spawn(
        model: Arc<GateModel>,
        backend: Box<dyn Backend>,
        cfg: BatchConfig,
        metrics: Metrics,
    ) -> std::io::Result<Self> {
        Self::spawn_with(model, backend, cfg, metrics, false)
    }

    /// A batcher whose thread runs at background priority (nice +10): shadow work, which must
    /// not take the CPU from the primaries' inference and the streams' I/O when they contend.
    pub fn spawn_background(
        model: Arc<GateModel>,
        backend: Box<dyn Backend>,
        cfg: BatchConfig,
        metrics: Metrics,
    ) -> std::io::Result<Self> {
        Self::spawn_with(model, backend, cfg, metrics, true)
    }

    fn spawn_with(
        model: Arc<GateModel>,
        backend: Box<dyn Backend>,
        cfg: BatchConfig,
        metrics: Metrics,
        background: bool,
    ) -> std::io::Result<Self> {
        let (tx, rx) = sync_channel(cfg.queue.max(1));
        let role = if background { "shadow" } else { "infer" };
        let name = format!("{role}-{}-v{}", model.manifest.name, model.manifest.version);
        let tcn = model.incremental.model().cloned();
        let thread_tcn = tcn.clone();
        let panics_in_a_row = Arc::new(AtomicU32::new(0));
        let thread_panics = panics_in_a_row.clone();
        let thread_metrics = metrics.clone();
        std::thread::Builder::new().name(name).spawn(move || {
            if background && let Err(e) = crate::niceness::lower_current_thread() {
                tracing::warn!(%e, "cannot lower the shadow inference thread's priority");
            }
            run(
                model,
                backend,
                thread_tcn,
                cfg,
                thread_metrics,
                rx,
                thread_panics,
            )
        })?;
        Ok(Self {
            tx,
            tcn,
            panics_in_a_row,
            metrics,
        })
    }

    /// False once [`UNHEALTHY_AFTER_PANICS`] batches in a row panicked, until one succeeds.
    pub fn healthy(&self) -> bool {
        self.panics_in_a_row.load(Ordering::Relaxed) < UNHEALTHY_AFTER_PANICS
    }

    /// A fresh incremental state for a new stream, when the model runs incrementally.
    pub fn new_state(&self) -> Option<SharedState> {
        self.tcn
            .as_ref()
            .map(|t| Arc::new(Mutex::new(t.new_state())))
    }

    /// Bytes of one stream's incremental state (0 in full-window mode).
    pub fn state_bytes(&self) -> usize {
        self.tcn.as_ref().map_or(0, |t| t.state_bytes())
    }

    fn send(&self, job: Job, reply_of: impl FnOnce(Job) -> oneshot::Sender<ScoreReply>) {
        match self.tx.try_send(job) {
            Ok(()) => {}
            Err(TrySendError::Full(job)) => {
                self.metrics
                    .overload
                    .with_label_values(&["queue_full"])
                    .inc();
                let _ = reply_of(job).send(Err(ScoreFailure::Overload(
                    "the model's inference queue is full (server overloaded)".into(),
                )));
            }
            Err(TrySendError::Disconnected(job)) => {
                let _ = reply_of(job).send(Err(ScoreFailure::Model(
                    "the model's inference thread has stopped".into(),
                )));
            }
        }
    }

    /// Queues a standardised window (`[channels, window]`); the receiver yields its raw score.
    pub fn submit(&self, input: Vec<f32>, deadline: Instant) -> oneshot::Receiver<ScoreReply> {
        let (reply, rx) = oneshot::channel();
        self.send(
            Job::Window {
                input,
                deadline,
                reply,
            },
            reply_of,
        );
        rx
    }

    /// Queues an incremental advance of `state` by `samples` (standardised, `n x channels`); the
    /// receiver yields the raw score at the last sample. A state that lost samples (a queue-full
    /// refusal) must be advanced with `reset` next time; the stream's gate does that by resetting
    /// its filter and feeding a whole window after any failure.
    pub fn submit_advance(
        &self,
        state: SharedState,
        reset: bool,
        samples: Vec<f32>,
        deadline: Instant,
    ) -> oneshot::Receiver<ScoreReply> {
        let (reply, rx) = oneshot::channel();
        self.send(
            Job::Advance {
                state,
                reset,
                samples,
                deadline,
                reply,
            },
            reply_of,
        );
        rx
    }
}

fn reply_of(job: Job) -> oneshot::Sender<ScoreReply> {
    match job {
        Job::Window { reply, .. } | Job::Advance { reply, .. } => reply,
    }
}

struct Lane {
    state: SharedState,
    jobs: VecDeque<(bool, Vec<f32>, bool, oneshot::Sender<ScoreReply>)>,
    pos: usize,
}

/// Longest sleep of the inference thread while it gathers a batch.
const SLICE: Duration = Duration::from_micros(200);

fn run(
    model: Arc<GateModel>,
    mut backend: Box<dyn Backend>,
    tcn: Option<Arc<TcnModel>>,
    cfg: BatchConfig,
    metrics: Metrics,
    rx: Receiver<Job>,
    panics_in_a_row: Arc<AtomicU32>,
) {
    let labels = [
        model.manifest.name.clone(),
        model.manifest.version.to_string(),
    ];
    let duration = metrics.inference_duration.with_label_values(&labels);
    let panics = metrics.inference_panics.with_label_values(&labels);
    let expired_windows = metrics.overload.with_label_values(&["expired"]);
    let sizes = metrics.batch_size.with_label_values(&labels);
    let per_window = model.window_len();
    let max_batch = cfg.max_batch.max(1);
    let mut batch: Vec<Job> = Vec::with_capacity(max_batch);
    let mut input: Vec<f32> = Vec::with_capacity(max_batch * per_window);
    let mut scratch = TcnScratch::default();
    let mut step_in: Vec<f32> = Vec::new();
    let mut step_out: Vec<f32> = Vec::new();
    // Recent cost of one batch, to leave room before the earliest deadline.
    let mut recent = Duration::from_micros(200);
    while let Ok(first) = rx.recv() {
        let opened = Instant::now();
        let mut earliest = first.deadline();
        batch.push(first);
        // Gather more jobs until the batch is full or its window closes. The thread sleeps
        // through the window and drains the queue when it wakes, instead of blocking on the
        // queue: a job queued while the thread sleeps wakes no one, so a batch costs the thread
        // one wake-up per slice instead of one per job (each a cross-CPU interrupt, a VM exit on
        // a virtual machine). A slice is at most `SLICE`, so a full batch or a job with an
        // earlier deadline closes the window within a slice.
        loop {
            while batch.len() < max_batch {
                match rx.try_recv() {
                    Ok(j) => {
                        earliest = earliest.min(j.deadline());
                        batch.push(j);
                    }
                    Err(_) => break,
                }
            }
            if batch.len() >= max_batch {
                break;
            }
            let wait = if batch.iter().any(|j| matches!(j, Job::Advance { .. })) {
                cfg.max_wait
            } else {
                cfg.window_max_wait
            };
            let until = (opened + wait).min(earliest.checked_sub(recent).unwrap_or(opened));
            let now = Instant::now();
            if until <= now {
                break;
            }
            std::thread::sleep((until - now).min(SLICE));
        }
        let now = Instant::now();
        let started = Instant::now();
        // One batch, with a panic contained to it: the jobs' reply senders are dropped while
        // unwinding, so their streams hear "inference thread stopped" (model_error), and the
        // thread goes on with the next batch.
        let ran = std::panic::catch_unwind(AssertUnwindSafe(|| {
            input.clear();
            let mut windows = Vec::new();
            let mut lanes: Vec<Lane> = Vec::new();
            for job in batch.drain(..) {
                match job {
                    Job::Window {
                        input: w,
                        deadline,
                        reply,
                    } => {
                        if deadline <= now {
                            expired_windows.inc();
                            let _ = reply.send(Err(ScoreFailure::Deadline(
                                "window expired in the inference queue".into(),
                            )));
                        } else {
                            input.extend_from_slice(&w);
                            windows.push(reply);
                        }
                    }
                    Job::Advance {
                        state,
                        reset,
                        samples,
                        deadline,
                        reply,
                    } => {
                        let expired = deadline <= now;
                        match lanes.iter_mut().find(|l| Arc::ptr_eq(&l.state, &state)) {
                            Some(lane) => lane.jobs.push_back((reset, samples, expired, reply)),
                            None => lanes.push(Lane {
                                state,
                                jobs: VecDeque::from([(reset, samples, expired, reply)]),
                                pos: 0,
                            }),
                        }
                    }
                }
            }
            let mut items = 0;
            if !windows.is_empty() {
                let n = windows.len();
                items += n;
                let result = backend
                    .run(&input, n)
                    .and_then(|outputs| model.scorer.scores(&outputs, n));
                match result {
                    Ok(scores) => {
                        for (reply, s) in windows.into_iter().zip(scores) {
                            let _ = reply.send(Ok(s));
                        }
                    }
                    Err(e) => {
                        let msg = e.to_string();
                        for reply in windows {
                            let _ = reply.send(Err(ScoreFailure::Model(msg.clone())));
                        }
                    }
                }
            }
            if !lanes.is_empty() {
                items += lanes.len();
                match &tcn {
                    Some(tcn) => {
                        advance_lanes(tcn, &mut lanes, &mut scratch, &mut step_in, &mut step_out)
                    }
                    None => {
                        for lane in lanes {
                            for (_, _, _, reply) in lane.jobs {
                                let _ = reply.send(Err(ScoreFailure::Model(
                                    "this model has no incremental mode".into(),
                                )));
                            }
                        }
                    }
                }
            }
            items
        }));
        // A panic may leave jobs behind in the batch buffer: drop them (closing their replies).
        batch.clear();
        let items = match ran {
            Ok(items) => {
                panics_in_a_row.store(0, Ordering::Relaxed);
                items
            }
            Err(panic) => {
                panics.inc();
                let n = panics_in_a_row.fetch_add(1, Ordering::Relaxed) + 1;
                let what = panic_text(&*panic);
                tracing::error!(model = %labels[0], version = %labels[1], panic = %what, in_a_row = n, "inference panicked; its batch is answered model_error");
                0
            }
        };
        let took = started.elapsed();
        recent = (recent * 3 + took) / 4;
        duration.observe(took.as_secs_f64());
        sizes.observe(items as f64);
    }
}

/// The message of a caught panic.
pub fn panic_text(p: &(dyn std::any::Any + Send)) -> String {
    p.downcast_ref::<&str>()
        .map(|s| s.to_string())
        .or_else(|| p.downcast_ref::<String>().cloned())
        .unwrap_or_else(|| "unknown panic".into())
}

/// Steps every lane's pending samples in rounds: each round advances every lane with samples
/// left by one sample, in one batched [`TcnModel::step`]; a job whose last sample is done is
/// answered with the score of that sample.
fn advance_lanes(
    tcn: &TcnModel,
    lanes: &mut [Lane],
    scratch: &mut TcnScratch,
    step_in: &mut Vec<f32>,
    step_out: &mut Vec<f32>,
) {
    let c = tcn.spec.channels;
    let per = tcn.spec.branches * tcn.spec.heads;
    // Empty or ragged jobs cannot advance: answer them now.
    for lane in lanes.iter_mut() {
        let jobs = std::mem::take(&mut lane.jobs);
        for job in jobs {
            if job.1.is_empty() || !job.1.len().is_multiple_of(c) {
                let _ = job.3.send(Err(ScoreFailure::Model(format!(
                    "incremental advance of {} values is not a whole number of {c}-channel samples",
                    job.1.len()
                ))));
            } else {
                lane.jobs.push_back(job);
            }
        }
    }
    loop {
        let active: Vec<usize> = (0..lanes.len())
            .filter(|&i| !lanes[i].jobs.is_empty())
            .collect();
        if active.is_empty() {
            break;
        }
        step_in.clear();
        let mut guards = Vec::with_capacity(active.len());
        for &i in &active {
            let lane = &lanes[i];
            let mut g = match lane.state.lock() {
                Ok(g) => g,
                Err(poisoned) => poisoned.into_inner(),
            };
            let (reset, samples, _, _) = &lane.jobs[0];
            if lane.pos == 0 && *reset {
                g.reset();
            }
            step_in.extend_from_slice(&samples[lane.pos * c..(lane.pos + 1) * c]);
            guards.push(g);
        }
        {
            let mut refs: Vec<&mut TcnState> = guards.iter_mut().map(|g| &mut **g).collect();
            tcn.step(&mut refs, step_in, step_out, scratch);
        }
        drop(guards);
        for (k, &i) in active.iter().enumerate() {
            let lane = &mut lanes[i];
            lane.pos += 1;
            let rows = lane.jobs[0].1.len() / c;
            if lane.pos == rows {
                lane.pos = 0;
                if let Some((_, _, expired, reply)) = lane.jobs.pop_front() {
                    let score = ensemble_variance(
                        &step_out[k * per..(k + 1) * per],
                        tcn.spec.branches,
                        tcn.spec.heads,
                    );
                    let _ = reply.send(if expired {
                        Err(ScoreFailure::Late(
                            "advance expired in the inference queue (computed, result not used)"
                                .into(),
                        ))
                    } else {
                        Ok(score)
                    });
                }
            }
        }
    }
}
