//! Cross-stream batching in front of one model version.
//!
//! The model lives on its own OS thread, fed by a bounded channel. Batching is continuous: the
//! thread runs as soon as it is idle, with the first waiting job and whatever else is queued, and
//! what arrives while a batch runs forms the next batch. Under load the batches fill by
//! themselves (a bigger batch is cheaper per item, so the thread catches up instead of falling
//! behind). Between the two, a short wait for company pays: an incremental step at batch 16
//! costs about a third per stream of batch 1, and one wake-up of the thread serves the whole
//! batch. So a batch waits up to `max_wait` (incremental advances; `window_max_wait` for whole
//! windows) **only when the recent arrival rate is expected to bring at least [`COMPANY`] more
//! jobs in that time**: a job on a lightly loaded model runs at once (no batching delay at light
//! load), at medium load the wait gathers a batch, and it never runs past the earliest deadline
//! in the batch minus the recent inference time, so batching never holds a window past its
//! deadline. Whole windows do not wait by default (`window_max_wait` 0): a full-window ONNX
//! Runtime call is compute-bound and costs the same per window at batch 1 or 64. Submitting
//! never blocks: a full queue is answered at once (the stream disengages with reason overload)
//! instead of stalling the gate.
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
use std::sync::mpsc::{Receiver, SyncSender, TryRecvError, TrySendError, sync_channel};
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
    /// Longest wait for more jobs when the batch holds incremental advances, taken only when
    /// the recent arrival rate is expected to bring [`COMPANY`] more within it (0: never wait).
    pub max_wait: Duration,
    /// The same for a batch of whole windows only (default 0: never wait).
    pub window_max_wait: Duration,
    pub queue: usize,
}

impl Default for BatchConfig {
    fn default() -> Self {
        Self {
            max_batch: 64,
            max_wait: Duration::from_micros(500),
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
    /// An advance whose score nobody waits for ([`Batcher::submit_feed`]): no reply, and no
    /// deadline (the state must see every sample; there is no decision to be late).
    Feed {
        state: SharedState,
        reset: bool,
        samples: Vec<f32>,
    },
}

impl Job {
    /// The stream state an advance or feed steps.
    fn state(&self) -> Option<&SharedState> {
        match self {
            Self::Advance { state, .. } | Self::Feed { state, .. } => Some(state),
            Self::Window { .. } => None,
        }
    }

    /// Whether the job adds an item to a batch of `batch` with `carry` carried over: a window,
    /// or a stream not yet in it. A stream's further advances ride along in its lane: what
    /// [`BatchConfig::max_batch`] bounds is the windows of a call and the streams of a step, not
    /// how many of a stream's samples queued (a connection storm's riders kept the next
    /// streams' jobs waiting behind them, a batch of 64 jobs at a time).
    fn adds_item(&self, batch: &[Job], carry: &[Lane]) -> bool {
        let Some(state) = self.state() else {
            return true;
        };
        !carry.iter().any(|l| Arc::ptr_eq(&l.state, state))
            && !batch
                .iter()
                .any(|j| j.state().is_some_and(|s| Arc::ptr_eq(s, state)))
    }

    /// When the job's answer is due; `None` for a feed.
    fn deadline(&self) -> Option<Instant> {
        match self {
            Self::Window { deadline, .. } | Self::Advance { deadline, .. } => Some(*deadline),
            Self::Feed { .. } => None,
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
            Self::Feed { .. } => f.write_str("Job::Feed"),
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

    fn send(&self, job: Job, reply_of: impl FnOnce(Job) -> Option<oneshot::Sender<ScoreReply>>) {
        match self.tx.try_send(job) {
            Ok(()) => {}
            Err(TrySendError::Full(job)) => {
                self.metrics
                    .overload
                    .with_label_values(&["queue_full"])
                    .inc();
                if let Some(reply) = reply_of(job) {
                    let _ = reply.send(Err(ScoreFailure::Overload(
                        "the model's inference queue is full (server overloaded)".into(),
                    )));
                }
            }
            Err(TrySendError::Disconnected(job)) => {
                if let Some(reply) = reply_of(job) {
                    let _ = reply.send(Err(ScoreFailure::Model(
                        "the model's inference thread has stopped".into(),
                    )));
                }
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

    /// Queues an advance of `state` by `samples` whose score nobody waits for: a window still
    /// coming in (`StreamGate::take_feed`), stepped as it arrives, in order with the stream's
    /// other jobs. A refusal (the queue is full, or the thread stopped) hands `(reset,
    /// samples)` back, for the stream's next step to carry: the state loses none of them.
    pub fn submit_feed(
        &self,
        state: SharedState,
        reset: bool,
        samples: Vec<f32>,
    ) -> Result<(), (bool, Vec<f32>)> {
        let refused = |job| match job {
            Job::Feed { reset, samples, .. } => Err((reset, samples)),
            // Not what this sends: nothing of a feed to hand back.
            Job::Window { .. } | Job::Advance { .. } => Err((true, Vec::new())),
        };
        match self.tx.try_send(Job::Feed {
            state,
            reset,
            samples,
        }) {
            Ok(()) => Ok(()),
            Err(TrySendError::Full(job)) => {
                self.metrics
                    .overload
                    .with_label_values(&["queue_full"])
                    .inc();
                refused(job)
            }
            Err(TrySendError::Disconnected(job)) => refused(job),
        }
    }
}

fn reply_of(job: Job) -> Option<oneshot::Sender<ScoreReply>> {
    match job {
        Job::Window { reply, .. } | Job::Advance { reply, .. } => Some(reply),
        Job::Feed { .. } => None,
    }
}

/// One incremental advance of a batch: (reset, samples, expired, reply; none for a feed).
type AdvanceJob = (bool, Vec<f32>, bool, Option<oneshot::Sender<ScoreReply>>);

/// One stream's advances in a batch, oldest first. A stream almost always has one per batch: it
/// is held inline, and only a stream with several queued behind it uses the deque (an empty
/// `VecDeque` does not allocate).
struct Lane {
    state: SharedState,
    head: Option<AdvanceJob>,
    rest: VecDeque<AdvanceJob>,
    pos: usize,
}

impl Lane {
    fn new(state: SharedState) -> Self {
        Self {
            state,
            head: None,
            rest: VecDeque::new(),
            pos: 0,
        }
    }

    fn push(&mut self, job: AdvanceJob) {
        if self.head.is_none() {
            self.head = Some(job);
        } else {
            self.rest.push_back(job);
        }
    }

    /// The oldest advance, and the next one moved up behind it.
    fn pop(&mut self) -> Option<AdvanceJob> {
        let job = self.head.take();
        self.head = self.rest.pop_front();
        job
    }

    fn drain(&mut self) -> impl Iterator<Item = AdvanceJob> + '_ {
        self.head.take().into_iter().chain(self.rest.drain(..))
    }
}

/// Jobs a batching wait must be expected to gather (at the recent arrival rate) to be taken.
pub const COMPANY: f64 = 2.0;

/// The recent arrival rate of jobs, from the batches: the jobs of a batch arrived over the time
/// since the batch before it opened. An exponential moving average over batches (1/8).
#[derive(Debug, Default)]
struct ArrivalRate {
    last_open: Option<Instant>,
    /// Seconds since the previous batch opened, at this batch's open.
    interval: f64,
    /// Jobs per second.
    rate: f64,
}

impl ArrivalRate {
    fn batch_opened(&mut self, now: Instant) {
        self.interval = self
            .last_open
            .map_or(0.0, |t| now.duration_since(t).as_secs_f64());
        self.last_open = Some(now);
    }

    /// The batch that opened last held `jobs` jobs.
    fn batch_ran(&mut self, jobs: usize) {
        if self.interval > 0.0 {
            let sample = jobs as f64 / self.interval;
            self.rate += (sample - self.rate) / 8.0;
        }
    }

    /// Jobs expected to arrive within `wait`.
    fn expected_within(&self, wait: Duration) -> f64 {
        self.rate * wait.as_secs_f64()
    }
}

/// Stream-steps a batch runs past its first round, at most. The first round steps every stream
/// of the batch by one sample (a stream whose advance is one sample, as at hop 1, is answered
/// in it); rounds go on for the streams with samples left only within this budget, and what is
/// left goes on in the next batches, beside every other stream's next samples. Without it a
/// long advance (a stream's first window, 175 samples; the re-feed after a model swap; a large
/// frame) held the thread for all its steps: 48 devices connecting at once brought 8,400 steps
/// in one batch, ~170 ms, and every job queued behind them missed its deadline. With it a
/// batch costs at most its first round and this many steps (~3 ms on AMD EPYC at 64 streams).
pub const EXTRA_STEPS: usize = 128;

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
    // A batch's whole windows' replies and its incremental lanes, reused from batch to batch.
    let mut windows: Vec<oneshot::Sender<ScoreReply>> = Vec::with_capacity(max_batch);
    let mut lanes: Vec<Lane> = Vec::with_capacity(max_batch);
    // Lanes whose advances the last batch left unfinished (see [`MAX_ROUNDS`]): the next batch
    // starts with them, so a stream's jobs still run in order.
    let mut carry: Vec<Lane> = Vec::new();
    let mut disconnected = false;
    let step_channels = tcn.as_ref().map(|t| t.spec.channels);
    // Recent cost of one batch, to leave room before the earliest deadline.
    let mut recent = Duration::from_micros(200);
    let mut arrivals = ArrivalRate::default();
    loop {
        // With work carried over the thread does not block: a batch runs at once with it and
        // whatever queued meanwhile.
        let first = if carry.is_empty() {
            match rx.recv() {
                Ok(j) => Some(j),
                Err(_) => break,
            }
        } else if disconnected {
            None
        } else {
            match rx.try_recv() {
                Ok(j) => Some(j),
                Err(TryRecvError::Empty) => None,
                Err(TryRecvError::Disconnected) => {
                    disconnected = true;
                    None
                }
            }
        };
        let opened = Instant::now();
        // The earliest deadline in the batch (feeds have none).
        let mut earliest: Option<Instant> = None;
        // The arrival rate is read from the batches new jobs open (one made of carried work
        // alone says nothing about arrivals).
        let opened_by_job = first.is_some();
        // Windows and streams in the batch (see `Job::adds_item`).
        let mut gathered = 0usize;
        if let Some(first) = first {
            if first.adds_item(&batch, &carry) {
                gathered += 1;
            }
            arrivals.batch_opened(opened);
            earliest = first.deadline();
            batch.push(first);
        }
        // Gather more jobs until the batch is full or its window closes. The thread sleeps
        // through the window and drains the queue when it wakes, instead of blocking on the
        // queue: a job queued while the thread sleeps wakes no one, so a batch costs the thread
        // one wake-up per slice instead of one per job (each a cross-CPU interrupt, a VM exit on
        // a virtual machine). A slice is at most `SLICE`, so a full batch or a job with an
        // earlier deadline closes the window within a slice.
        loop {
            while gathered < max_batch {
                match rx.try_recv() {
                    Ok(j) => {
                        earliest = match (earliest, j.deadline()) {
                            (Some(a), Some(b)) => Some(a.min(b)),
                            (a, b) => a.or(b),
                        };
                        if j.adds_item(&batch, &carry) {
                            gathered += 1;
                        }
                        batch.push(j);
                    }
                    Err(_) => break,
                }
            }
            if gathered >= max_batch || !carry.is_empty() {
                break;
            }
            let wait = if batch.iter().any(|j| matches!(j, Job::Advance { .. })) {
                cfg.max_wait
            } else {
                cfg.window_max_wait
            };
            // Wait only where company is coming: at light load a job runs at once.
            let wait = if arrivals.expected_within(wait) >= COMPANY {
                wait
            } else {
                Duration::ZERO
            };
            let until = match earliest {
                Some(e) => (opened + wait).min(e.checked_sub(recent).unwrap_or(opened)),
                None => opened + wait,
            };
            let now = Instant::now();
            if until <= now {
                break;
            }
            std::thread::sleep((until - now).min(SLICE));
        }
        let now = Instant::now();
        let started = Instant::now();
        let jobs = batch.len();
        // One batch, with a panic contained to it: the jobs' reply senders are dropped while
        // unwinding, so their streams hear "inference thread stopped" (model_error), and the
        // thread goes on with the next batch.
        let ran = std::panic::catch_unwind(AssertUnwindSafe(|| {
            input.clear();
            windows.clear();
            lanes.clear();
            lanes.append(&mut carry);
            for job in batch.drain(..) {
                let (state, job): (SharedState, AdvanceJob) = match job {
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
                        continue;
                    }
                    Job::Advance {
                        state,
                        reset,
                        samples,
                        deadline,
                        reply,
                    } => (state, (reset, samples, deadline <= now, Some(reply))),
                    Job::Feed {
                        state,
                        reset,
                        samples,
                    } => (state, (reset, samples, false, None)),
                };
                let samples = &job.1;
                if let Some(c) = step_channels
                    && (samples.is_empty() || !samples.len().is_multiple_of(c))
                {
                    // Empty or ragged: cannot advance; answered now (a feed is made of whole
                    // samples by the gate, so this is never one).
                    if let Some(reply) = job.3 {
                        let _ = reply.send(Err(ScoreFailure::Model(format!(
                            "incremental advance of {} values is not a whole number of {c}-channel samples",
                            job.1.len()
                        ))));
                    }
                    continue;
                }
                match lanes.iter_mut().find(|l| Arc::ptr_eq(&l.state, &state)) {
                    Some(lane) => lane.push(job),
                    None => {
                        let mut lane = Lane::new(state);
                        lane.push(job);
                        lanes.push(lane);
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
                        for (reply, s) in windows.drain(..).zip(scores) {
                            let _ = reply.send(Ok(s));
                        }
                    }
                    Err(e) => {
                        let msg = e.to_string();
                        for reply in windows.drain(..) {
                            let _ = reply.send(Err(ScoreFailure::Model(msg.clone())));
                        }
                    }
                }
            }
            if !lanes.is_empty() {
                items += lanes.len();
                match &tcn {
                    Some(tcn) => {
                        advance_lanes(tcn, &mut lanes, &mut scratch, &mut step_in, &mut step_out);
                        // What is left goes on in the next batch.
                        carry.extend(lanes.drain(..).filter(|l| l.head.is_some()));
                    }
                    None => {
                        for lane in &mut lanes {
                            for (_, _, _, reply) in lane.drain() {
                                let Some(reply) = reply else { continue };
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
        // A panic may leave jobs behind in the buffers: drop them (closing their replies).
        batch.clear();
        windows.clear();
        lanes.clear();
        if ran.is_err() {
            carry.clear();
        }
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
        if opened_by_job {
            arrivals.batch_ran(jobs);
        }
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

/// Steps the lanes' pending samples in rounds: each round advances every lane with samples left
/// by one sample, in one batched [`TcnModel::step`]; a job whose last sample is done is answered
/// with the score of that sample. After the first round, rounds go on within [`EXTRA_STEPS`];
/// lanes with samples left then keep their place (`pos`) for the next batch.
fn advance_lanes(
    tcn: &TcnModel,
    lanes: &mut [Lane],
    scratch: &mut TcnScratch,
    step_in: &mut Vec<f32>,
    step_out: &mut Vec<f32>,
) {
    // Every job is a whole, non-empty number of samples (checked when the batch formed).
    let c = tcn.spec.channels;
    let per = tcn.spec.branches * tcn.spec.heads;
    let mut active: Vec<usize> = Vec::with_capacity(lanes.len());
    let mut budget: Option<usize> = None;
    let mut spent = 0usize;
    while budget.is_none_or(|b| spent < b) {
        // This round: every lane with an advance left, its next sample, its state locked.
        active.clear();
        step_in.clear();
        let mut guards = Vec::with_capacity(lanes.len());
        for (i, lane) in lanes.iter().enumerate() {
            let Some((reset, samples, _, _)) = &lane.head else {
                continue;
            };
            let mut g = match lane.state.lock() {
                Ok(g) => g,
                Err(poisoned) => poisoned.into_inner(),
            };
            if lane.pos == 0 && *reset {
                g.reset();
            }
            step_in.extend_from_slice(&samples[lane.pos * c..(lane.pos + 1) * c]);
            guards.push(g);
            active.push(i);
        }
        if active.is_empty() {
            break;
        }
        spent += active.len();
        budget.get_or_insert(active.len() + EXTRA_STEPS);
        {
            let mut refs: Vec<&mut TcnState> = guards.iter_mut().map(|g| &mut **g).collect();
            tcn.step(&mut refs, step_in, step_out, scratch);
        }
        drop(guards);
        for (k, &i) in active.iter().enumerate() {
            let lane = &mut lanes[i];
            lane.pos += 1;
            let rows = lane.head.as_ref().map_or(0, |j| j.1.len() / c);
            if lane.pos >= rows {
                lane.pos = 0;
                if let Some((_, _, expired, Some(reply))) = lane.pop() {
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

#[cfg(test)]
mod tests {
    //! The batcher against a scripted fake backend: every call of the fake is a rendezvous with
    //! the test (it reports the batch it got, then waits to be told to answer, fail or panic), so
    //! what queues while the thread is inside a call is known exactly, with no sleeps.

    #![allow(clippy::unwrap_used)]

    use super::*;

    #[test]
    fn the_batching_wait_is_taken_only_when_company_is_coming() {
        let wait = Duration::from_micros(500);
        let mut a = ArrivalRate::default();
        assert_eq!(a.expected_within(wait), 0.0, "no history: run at once");
        // 16 devices at 175 Hz: a job every 357 us, each batch one job.
        let t0 = Instant::now();
        let light = Duration::from_micros(357);
        for k in 0..64 {
            a.batch_opened(t0 + light * k);
            a.batch_ran(1);
        }
        let e = a.expected_within(wait);
        assert!((e - 1.4).abs() < 0.05, "{e}");
        assert!(e < COMPANY, "light load runs at once");
        // 64 devices: a job every 89 us; batches of 6 every 534 us.
        let t1 = t0 + light * 64;
        for k in 0..64 {
            a.batch_opened(t1 + Duration::from_micros(534) * k);
            a.batch_ran(6);
        }
        let e = a.expected_within(wait);
        assert!((e - 5.6).abs() < 0.1, "{e}");
        assert!(e >= COMPANY, "medium load waits for company");
        // Idle again: one job after a second's pause brings the estimate down within batches.
        let t2 = t1 + Duration::from_micros(534) * 64;
        for k in 1..=24 {
            a.batch_opened(t2 + Duration::from_secs(k));
            a.batch_ran(1);
        }
        assert!(a.expected_within(wait) < COMPANY);
    }
    use std::sync::OnceLock;
    use std::sync::mpsc::{Receiver, Sender, channel};

    use exogate_gate::infer::{InferError, IoSpec, Tensor};
    use exogate_gate::manifest::ScoreSpec;

    /// Bound of every wait in these tests.
    const LIMIT: Duration = Duration::from_secs(20);

    fn bundle(model: &str) -> Arc<GateModel> {
        let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("../..")
            .join(crate::registry::BUNDLED_REPOSITORY)
            .join(model)
            .join("1");
        Arc::new(GateModel::load(&dir).unwrap())
    }

    /// The bundled incremental ensemble (its TCN weights verified on load).
    fn ensemble() -> Arc<GateModel> {
        static MODEL: OnceLock<Arc<GateModel>> = OnceLock::new();
        MODEL.get_or_init(|| bundle("ensemble-gait-phase")).clone()
    }

    /// What the fake does with the call it reported.
    enum Act {
        Answer,
        Fail,
        Panic,
    }

    /// One call of the fake, as the test sees it.
    #[derive(Debug)]
    struct Call {
        batch: usize,
        /// The first value of each window in the call, in order.
        firsts: Vec<f32>,
        thread: String,
        nice: i32,
    }

    /// A backend for an ensemble-variance head of `branches x heads`: branch `b` of every head
    /// outputs `x * b`, `x` the window's first value, so a window's score is the population
    /// variance of `0..branches` times `x^2` (see [`expected`]).
    struct Fake {
        io: IoSpec,
        per_window: usize,
        branches: usize,
        heads: usize,
        output: String,
        calls: Sender<Call>,
        acts: Receiver<Act>,
    }

    fn thread_nice() -> i32 {
        let stat = std::fs::read_to_string("/proc/thread-self/stat").unwrap();
        let rest = stat.rsplit_once(')').unwrap().1.to_string();
        rest.split_whitespace().nth(16).unwrap().parse().unwrap()
    }

    impl Backend for Fake {
        fn run(&mut self, input: &[f32], batch: usize) -> Result<Vec<Tensor>, InferError> {
            assert_eq!(input.len(), batch * self.per_window);
            let firsts: Vec<f32> = input.chunks_exact(self.per_window).map(|w| w[0]).collect();
            let _ = self.calls.send(Call {
                batch,
                firsts: firsts.clone(),
                thread: std::thread::current().name().unwrap_or("").to_string(),
                nice: thread_nice(),
            });
            match self.acts.recv_timeout(LIMIT) {
                Ok(Act::Answer) => {}
                Ok(Act::Fail) => return Err(InferError::Run("scripted failure".into())),
                Ok(Act::Panic) => panic!("scripted panic"),
                Err(_) => return Err(InferError::Run("the test stopped scripting".into())),
            }
            let mut data = Vec::with_capacity(batch * self.branches * self.heads);
            for x in firsts {
                for b in 0..self.branches {
                    data.extend(std::iter::repeat_n(x * b as f32, self.heads));
                }
            }
            Ok(vec![Tensor {
                name: self.output.clone(),
                shape: vec![batch, self.branches, self.heads],
                data,
            }])
        }

        fn io(&self) -> &IoSpec {
            &self.io
        }
    }

    /// The fake's score of a window whose first value is `x`.
    fn expected(x: f32) -> f64 {
        let model = ensemble();
        let ScoreSpec::EnsembleVariance {
            branches, heads, ..
        } = model.manifest.score
        else {
            unreachable!("the bundled ensemble has an ensemble_variance head")
        };
        let item: Vec<f32> = (0..branches)
            .flat_map(|b| std::iter::repeat_n(x * b as f32, heads))
            .collect();
        ensemble_variance(&item, branches, heads)
    }

    struct Rig {
        batcher: Batcher,
        calls: Receiver<Call>,
        acts: Sender<Act>,
        metrics: Metrics,
        model: Arc<GateModel>,
        rt: tokio::runtime::Runtime,
    }

    fn rig_with(model: Arc<GateModel>, cfg: BatchConfig, background: bool) -> Rig {
        let (calls_tx, calls) = channel();
        let (acts, acts_rx) = channel();
        let (branches, heads, output) = match &model.manifest.score {
            ScoreSpec::EnsembleVariance {
                branches,
                heads,
                output,
            } => (*branches, *heads, output.clone()),
            // Models of other heads are only sent advances here (never windows).
            _ => (1, 1, String::new()),
        };
        let fake = Fake {
            io: IoSpec {
                inputs: Vec::new(),
                outputs: Vec::new(),
            },
            per_window: model.window_len(),
            branches,
            heads,
            output,
            calls: calls_tx,
            acts: acts_rx,
        };
        let metrics = Metrics::new();
        let spawn = if background {
            Batcher::spawn_background
        } else {
            Batcher::spawn
        };
        let batcher = spawn(model.clone(), Box::new(fake), cfg, metrics.clone()).unwrap();
        let rt = tokio::runtime::Builder::new_current_thread()
            .enable_time()
            .build()
            .unwrap();
        Rig {
            batcher,
            calls,
            acts,
            metrics,
            model,
            rt,
        }
    }

    fn rig(cfg: BatchConfig) -> Rig {
        rig_with(ensemble(), cfg, false)
    }

    impl Rig {
        /// The next backend call (the inference thread is then inside it until [`Rig::act`]).
        fn call(&self) -> Call {
            self.calls
                .recv_timeout(LIMIT)
                .expect("a backend call in time")
        }

        fn act(&self, a: Act) {
            self.acts.send(a).unwrap();
        }

        /// A window whose first value is `x` (the rest zero), due in [`LIMIT`].
        fn submit(&self, x: f32) -> oneshot::Receiver<ScoreReply> {
            self.submit_by(x, Instant::now() + LIMIT)
        }

        fn submit_by(&self, x: f32, deadline: Instant) -> oneshot::Receiver<ScoreReply> {
            let mut w = vec![0.0; self.model.window_len()];
            w[0] = x;
            self.batcher.submit(w, deadline)
        }

        /// The reply; `None` when the reply channel closed unanswered (a stream reads that as
        /// model_error).
        fn reply(&self, rx: oneshot::Receiver<ScoreReply>) -> Option<ScoreReply> {
            self.rt
                .block_on(async { tokio::time::timeout(LIMIT, rx).await })
                .expect("a reply in time")
                .ok()
        }

        fn score(&self, rx: oneshot::Receiver<ScoreReply>) -> f64 {
            match self.reply(rx) {
                Some(Ok(s)) => s,
                other => panic!("expected a score, got {other:?}"),
            }
        }

        fn overload(&self, kind: &str) -> u64 {
            self.metrics.overload.with_label_values(&[kind]).get()
        }
    }

    fn cfg(max_batch: usize, queue: usize) -> BatchConfig {
        BatchConfig {
            max_batch,
            queue,
            ..BatchConfig::default()
        }
    }

    fn assert_score(got: f64, x: f32) {
        let want = expected(x);
        assert!(
            (got - want).abs() <= 1e-12 * want.abs().max(1.0),
            "{got} != {want}"
        );
    }

    #[test]
    fn what_queues_during_a_call_is_the_next_batch() {
        let r = rig(cfg(64, 64));
        let first = r.submit(0.5);
        let c = r.call();
        assert_eq!((c.batch, c.firsts.as_slice()), (1, &[0.5][..]));
        // The thread is inside the first call: these three queue behind it.
        let xs = [1.0, 1.5, 2.0];
        let rest: Vec<_> = xs.iter().map(|&x| r.submit(x)).collect();
        r.act(Act::Answer);
        assert_score(r.score(first), 0.5);
        let c = r.call();
        assert_eq!((c.batch, c.firsts.as_slice()), (3, &xs[..]));
        r.act(Act::Answer);
        for (rx, x) in rest.into_iter().zip(xs) {
            assert_score(r.score(rx), x);
        }
    }

    #[test]
    fn a_batch_never_exceeds_the_max_batch() {
        let r = rig(cfg(2, 64));
        let first = r.submit(0.25);
        assert_eq!(r.call().batch, 1);
        let xs = [1.0, 2.0, 3.0, 4.0, 5.0];
        let rest: Vec<_> = xs.iter().map(|&x| r.submit(x)).collect();
        r.act(Act::Answer);
        let mut seen = Vec::new();
        for want in [2, 2, 1] {
            let c = r.call();
            assert_eq!(c.batch, want, "{c:?}");
            seen.extend(c.firsts);
            r.act(Act::Answer);
        }
        assert_eq!(seen, xs, "queue order is kept across batches");
        assert_score(r.score(first), 0.25);
        for (rx, x) in rest.into_iter().zip(xs) {
            assert_score(r.score(rx), x);
        }
    }

    #[test]
    fn an_expired_window_is_answered_deadline_without_running() {
        let r = rig(cfg(64, 64));
        // Alone: no backend call at all.
        let expired = r.submit_by(9.0, Instant::now());
        assert!(
            matches!(r.reply(expired), Some(Err(ScoreFailure::Deadline(_)))),
            "expired window"
        );
        // Beside a live window, behind a call in progress: only the live one runs.
        let first = r.submit(0.5);
        let c = r.call();
        assert_eq!(
            c.firsts,
            [0.5],
            "the expired window never reached the backend"
        );
        let expired = r.submit_by(7.0, Instant::now());
        let live = r.submit(1.5);
        r.act(Act::Answer);
        assert_score(r.score(first), 0.5);
        let c = r.call();
        assert_eq!(c.firsts, [1.5]);
        r.act(Act::Answer);
        assert_score(r.score(live), 1.5);
        match r.reply(expired) {
            Some(Err(ScoreFailure::Deadline(m))) => assert!(m.contains("expired"), "{m}"),
            other => panic!("expected Deadline, got {other:?}"),
        }
        assert_eq!(r.overload("expired"), 2);
    }

    #[test]
    fn a_full_queue_answers_overload_at_once() {
        let r = rig(cfg(64, 1));
        let first = r.submit(0.5);
        let _inside = r.call();
        let queued = r.submit(1.0);
        // The queue (1) is full: answered before the thread is free.
        let mut refused = r.submit(2.0);
        match refused.try_recv() {
            Ok(Err(ScoreFailure::Overload(m))) => assert!(m.contains("queue is full"), "{m}"),
            other => panic!("expected an immediate Overload, got {other:?}"),
        }
        assert_eq!(r.overload("queue_full"), 1);
        r.act(Act::Answer);
        assert_score(r.score(first), 0.5);
        assert_eq!(r.call().firsts, [1.0]);
        r.act(Act::Answer);
        assert_score(r.score(queued), 1.0);
    }

    #[test]
    fn a_failing_backend_answers_model_error_and_stays_healthy() {
        let r = rig(cfg(64, 64));
        let a = r.submit(0.5);
        r.call();
        let b = r.submit(1.0);
        let c = r.submit(1.5);
        r.act(Act::Fail);
        match r.reply(a) {
            Some(Err(ScoreFailure::Model(m))) => assert!(m.contains("scripted failure"), "{m}"),
            other => panic!("expected Model, got {other:?}"),
        }
        assert_eq!(r.call().batch, 2);
        r.act(Act::Fail);
        for rx in [b, c] {
            assert!(matches!(r.reply(rx), Some(Err(ScoreFailure::Model(_)))));
        }
        let d = r.submit(2.0);
        r.call();
        assert!(r.batcher.healthy(), "errors are not panics");
        r.act(Act::Answer);
        assert_score(r.score(d), 2.0);
    }

    #[test]
    fn a_panicking_batch_costs_its_jobs_and_the_thread_serves_the_next() {
        let r = rig(cfg(64, 64));
        let a = r.submit(0.5);
        r.call();
        let b = r.submit(1.0);
        r.act(Act::Panic);
        assert_eq!(
            r.reply(a),
            None,
            "the panicked batch's reply closes (model_error)"
        );
        let c = r.call();
        assert_eq!(c.firsts, [1.0]);
        // The thread finished the panicked batch before it took this one.
        assert_eq!(
            r.metrics
                .inference_panics
                .with_label_values(&["ensemble-gait-phase", "1"])
                .get(),
            1
        );
        assert!(r.batcher.healthy(), "one panic is not unhealthy");
        r.act(Act::Answer);
        assert_score(r.score(b), 1.0);
    }

    #[test]
    fn panics_in_a_row_mark_the_batcher_unhealthy_until_a_batch_succeeds() {
        let r = rig(cfg(64, 64));
        // Panics that are not in a row do not add up.
        for act in [Act::Panic, Act::Panic, Act::Answer, Act::Panic, Act::Panic] {
            let rx = r.submit(1.0);
            r.call();
            assert!(r.batcher.healthy());
            let panicked = matches!(act, Act::Panic);
            r.act(act);
            assert_eq!(r.reply(rx).is_none(), panicked);
        }
        let rx = r.submit(1.0);
        r.call();
        // Two in a row so far: still healthy; this third one tips it.
        assert!(r.batcher.healthy());
        r.act(Act::Panic);
        assert_eq!(r.reply(rx), None);
        let rx = r.submit(2.0);
        r.call();
        assert!(
            !r.batcher.healthy(),
            "{UNHEALTHY_AFTER_PANICS} panics in a row"
        );
        r.act(Act::Answer);
        assert_score(r.score(rx), 2.0);
        let rx = r.submit(3.0);
        r.call();
        assert!(r.batcher.healthy(), "a good batch heals it");
        r.act(Act::Answer);
        assert_score(r.score(rx), 3.0);
    }

    /// Runs one window through `r` and returns the call it made.
    fn one_call(r: &Rig, x: f32) -> Call {
        let rx = r.submit(x);
        let c = r.call();
        r.act(Act::Answer);
        assert_score(r.score(rx), x);
        c
    }

    #[test]
    fn background_batchers_run_at_background_priority_and_score_alike() {
        let shadow = rig_with(ensemble(), cfg(64, 64), true);
        let c = one_call(&shadow, 1.5);
        assert_eq!(c.thread, "shadow-ensemble-gait-phase-v1");
        assert_eq!(c.nice, crate::niceness::BACKGROUND_NICE);
        // It batches like a primary.
        let first = shadow.submit(0.5);
        shadow.call();
        let queued: Vec<_> = [1.0, 2.0].iter().map(|&x| shadow.submit(x)).collect();
        shadow.act(Act::Answer);
        assert_score(shadow.score(first), 0.5);
        assert_eq!(shadow.call().batch, 2);
        shadow.act(Act::Answer);
        for (rx, x) in queued.into_iter().zip([1.0, 2.0]) {
            assert_score(shadow.score(rx), x);
        }
        let primary = rig(cfg(64, 64));
        let c = one_call(&primary, 1.5);
        assert_eq!(c.thread, "infer-ensemble-gait-phase-v1");
        assert_eq!(
            c.nice,
            thread_nice(),
            "a primary keeps the caller's priority"
        );
    }

    /// Standardised-looking samples (`n x channels`), different for each `seed`.
    fn samples(seed: u32, n: usize, channels: usize) -> Vec<f32> {
        (0..n * channels)
            .map(|i| ((i as f32 + 1.0) * 0.37 + seed as f32 * 1.3).sin())
            .collect()
    }

    /// The score the TCN gives when `state` is advanced by `s` alone (the reference).
    fn advanced(tcn: &TcnModel, state: &mut TcnState, s: &[f32]) -> f64 {
        let out = tcn.advance(state, s, &mut TcnScratch::default());
        ensemble_variance(&out, tcn.spec.branches, tcn.spec.heads)
    }

    fn assert_close(got: f64, want: f64) {
        assert!(
            (got - want).abs() <= 1e-5 * want.abs() + 1e-9,
            "{got} != {want}"
        );
    }

    #[test]
    fn incremental_advances_of_several_streams_step_together_like_one_by_one() {
        let r = rig(cfg(64, 64));
        let tcn = r.model.incremental.model().expect("incremental").clone();
        let c = tcn.spec.channels;
        let (sa, sb) = (
            r.batcher.new_state().unwrap(),
            r.batcher.new_state().unwrap(),
        );
        assert_eq!(r.batcher.state_bytes(), tcn.state_bytes());
        let (a1, a2, b1) = (samples(1, 5, c), samples(2, 2, c), samples(3, 3, c));
        let due = || Instant::now() + LIMIT;
        // Held behind a window call, the three advances form one batch: two lanes, one of them
        // with two jobs that must run in order.
        let w = r.submit(0.5);
        r.call();
        let ra1 = r
            .batcher
            .submit_advance(sa.clone(), false, a1.clone(), due());
        let rb1 = r
            .batcher
            .submit_advance(sb.clone(), false, b1.clone(), due());
        let ra2 = r
            .batcher
            .submit_advance(sa.clone(), false, a2.clone(), due());
        r.act(Act::Answer);
        assert_score(r.score(w), 0.5);
        let (mut ref_a, mut ref_b) = (tcn.new_state(), tcn.new_state());
        assert_close(r.score(ra1), advanced(&tcn, &mut ref_a, &a1));
        assert_close(r.score(rb1), advanced(&tcn, &mut ref_b, &b1));
        assert_close(r.score(ra2), advanced(&tcn, &mut ref_a, &a2));
        assert_eq!(lock(&sa).samples_seen(), 7);
        assert_eq!(lock(&sb).samples_seen(), 3);
        // Inside the next call, the thread has recorded the batches before it.
        let w = r.submit(1.0);
        r.call();
        let sizes = r
            .metrics
            .batch_size
            .with_label_values(&["ensemble-gait-phase", "1"]);
        assert_eq!(
            (sizes.get_sample_count(), sizes.get_sample_sum()),
            (2, 1.0 + 2.0),
            "one window, then one batch of two lanes"
        );
        r.act(Act::Answer);
        assert_score(r.score(w), 1.0);

        // An expired advance is still computed (the state must not lose samples), answered Late.
        let b2 = samples(4, 4, c);
        match r.reply(
            r.batcher
                .submit_advance(sb.clone(), false, b2.clone(), Instant::now()),
        ) {
            Some(Err(ScoreFailure::Late(_))) => {}
            other => panic!("expected Late, got {other:?}"),
        }
        assert_eq!(lock(&sb).samples_seen(), 7);
        let b3 = samples(5, 1, c);
        advanced(&tcn, &mut ref_b, &b2);
        assert_close(
            r.score(
                r.batcher
                    .submit_advance(sb.clone(), false, b3.clone(), due()),
            ),
            advanced(&tcn, &mut ref_b, &b3),
        );

        // A reset starts the state afresh.
        let again = r.score(
            r.batcher
                .submit_advance(sa.clone(), true, a1.clone(), due()),
        );
        assert_close(again, advanced(&tcn, &mut tcn.new_state(), &a1));
        assert_eq!(lock(&sa).samples_seen(), 5);

        // Empty or ragged advances are refused, and leave the state alone.
        for bad in [Vec::new(), vec![0.0; c + 1]] {
            match r.reply(r.batcher.submit_advance(sa.clone(), false, bad, due())) {
                Some(Err(ScoreFailure::Model(m))) => assert!(m.contains("whole number"), "{m}"),
                other => panic!("expected Model, got {other:?}"),
            }
        }
        assert_eq!(lock(&sa).samples_seen(), 5);
    }

    #[test]
    fn a_long_advance_goes_on_over_batches_beside_the_others_and_in_order() {
        let r = rig(cfg(64, 64));
        let tcn = r.model.incremental.model().expect("incremental").clone();
        let c = tcn.spec.channels;
        let (sa, sb) = (
            r.batcher.new_state().unwrap(),
            r.batcher.new_state().unwrap(),
        );
        let due = || Instant::now() + LIMIT;
        // A stream's first window: far more samples than one batch steps a stream by.
        let long = samples(6, 2 * EXTRA_STEPS + 3, c);
        let w1 = r.submit(0.1);
        r.call();
        let ra = r
            .batcher
            .submit_advance(sa.clone(), true, long.clone(), due());
        let w2 = r.submit(0.2);
        r.act(Act::Answer);
        assert_score(r.score(w1), 0.1);
        // Batch 2 holds the long advance and a window; windows run first.
        r.call();
        assert_eq!(lock(&sa).samples_seen(), 0);
        // Queued while batch 2 runs: another stream's one sample, and the long stream's next.
        let w3 = r.submit(0.3);
        let b = samples(7, 1, c);
        let rb = r
            .batcher
            .submit_advance(sb.clone(), false, b.clone(), due());
        let a2 = samples(8, 1, c);
        let ra2 = r
            .batcher
            .submit_advance(sa.clone(), false, a2.clone(), due());
        r.act(Act::Answer);
        assert_score(r.score(w2), 0.2);
        // Batch 3: batch 2 stepped the long advance by its first round and the extra steps only.
        r.call();
        assert_eq!(lock(&sa).samples_seen(), 1 + EXTRA_STEPS as u64);
        r.act(Act::Answer);
        assert_score(r.score(w3), 0.3);
        // The other stream's sample did not wait for the rest of the long advance; both come
        // out as stepped one by one, and the long stream's next sample after its first window.
        assert_close(r.score(rb), advanced(&tcn, &mut tcn.new_state(), &b));
        let mut ref_a = tcn.new_state();
        assert_close(r.score(ra), advanced(&tcn, &mut ref_a, &long));
        assert_close(r.score(ra2), advanced(&tcn, &mut ref_a, &a2));
        assert_eq!(lock(&sa).samples_seen(), (long.len() / c + 1) as u64);
        assert_eq!(lock(&sb).samples_seen(), 1);
    }

    #[test]
    fn a_full_window_model_refuses_advances() {
        let gan = bundle("gan");
        assert!(gan.incremental.model().is_none());
        let r = rig_with(gan, cfg(64, 64), false);
        assert!(r.batcher.new_state().is_none());
        assert_eq!(r.batcher.state_bytes(), 0);
        let tcn = ensemble().incremental.model().unwrap().clone();
        let state = Arc::new(Mutex::new(tcn.new_state()));
        let rx = r.batcher.submit_advance(
            state,
            false,
            samples(1, 1, tcn.spec.channels),
            Instant::now() + LIMIT,
        );
        match r.reply(rx) {
            Some(Err(ScoreFailure::Model(m))) => assert!(m.contains("no incremental mode"), "{m}"),
            other => panic!("expected Model, got {other:?}"),
        }
    }

    fn lock(s: &SharedState) -> std::sync::MutexGuard<'_, TcnState> {
        s.lock().unwrap()
    }
}
