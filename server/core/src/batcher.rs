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
//! the next batch, which is the restart. Batches that keep failing, by a panic or by an error of
//! the backend (every decision `model_error`), mark the batcher unhealthy ([`Batcher::healthy`]),
//! which turns the server's health NOT_SERVING and `/ready` 503 until a batch succeeds again.
//!
//! Streams share a batch fairly. A whole window belongs to its stream's lane (its session's
//! [`Lane`] id): a batch takes at most one window of each lane, round by round, and a lane's
//! further windows wait, in order, for the next batches (ahead of what queued after them). A
//! stream that queues many windows (up to its in-flight share) therefore gets one window a
//! batch, like every other stream, instead of filling a batch of 64 while the others wait
//! behind it; and what waits past its deadline is dropped before it costs anything. Incremental
//! advances have the same rule by their state: one stream's steps go round by round with every
//! other stream's ([`EXTRA_STEPS`]). Windows without a lane (a `Gate/Score` call's, on its own
//! batcher) batch as they come.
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
        /// The stream's lane: one window of it per batch.
        lane: Option<Lane>,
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
    fn adds_item(&self, batch: &[Job], carry: &[StreamLane]) -> bool {
        let Some(state) = self.state() else {
            return true;
        };
        !carry.iter().any(|l| Arc::ptr_eq(&l.state, state))
            && !batch
                .iter()
                .any(|j| j.state().is_some_and(|s| Arc::ptr_eq(s, state)))
    }

    /// The lane of a whole window.
    fn lane(&self) -> Option<Lane> {
        match self {
            Self::Window { lane, .. } => *lane,
            Self::Advance { .. } | Self::Feed { .. } => None,
        }
    }

    /// When the job's answer is due; `None` for a feed.
    fn deadline(&self) -> Option<Instant> {
        match self {
            Self::Window { deadline, .. } | Self::Advance { deadline, .. } => Some(*deadline),
            Self::Feed { .. } => None,
        }
    }
}

/// A stream's lane id among a batcher's windows ([`Batcher::submit_in_lane`]).
pub type Lane = u64;

/// A new lane id, unique in the process.
pub fn new_lane() -> Lane {
    static NEXT: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(1);
    NEXT.fetch_add(1, Ordering::Relaxed)
}

/// Handle to a model version's inference thread. Cloning is cheap; the thread ends when every
/// handle is dropped.
#[derive(Debug, Clone)]
pub struct Batcher {
    tx: SyncSender<Job>,
    tcn: Option<Arc<TcnModel>>,
    /// Batches in a row whose inference failed, by a panic or an error (0 after any batch that
    /// did not).
    failures_in_a_row: Arc<AtomicU32>,
    metrics: Metrics,
}

/// Batches in a row that must fail (panic, or an error of the backend) before a batcher counts
/// as unhealthy.
pub const UNHEALTHY_AFTER_FAILURES: u32 = 3;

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
        let failures_in_a_row = Arc::new(AtomicU32::new(0));
        let thread_failures = failures_in_a_row.clone();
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
                thread_failures,
            )
        })?;
        Ok(Self {
            tx,
            tcn,
            failures_in_a_row,
            metrics,
        })
    }

    /// False once [`UNHEALTHY_AFTER_FAILURES`] batches in a row failed (panicked, or the
    /// backend returned an error), until one succeeds.
    pub fn healthy(&self) -> bool {
        self.failures_in_a_row.load(Ordering::Relaxed) < UNHEALTHY_AFTER_FAILURES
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
        self.submit_window(input, deadline, None)
    }

    /// [`Batcher::submit`] for a stream's window: at most one of `lane`'s windows goes in a
    /// batch (see the module docs).
    pub fn submit_in_lane(
        &self,
        input: Vec<f32>,
        deadline: Instant,
        lane: Lane,
    ) -> oneshot::Receiver<ScoreReply> {
        self.submit_window(input, deadline, Some(lane))
    }

    fn submit_window(
        &self,
        input: Vec<f32>,
        deadline: Instant,
        lane: Option<Lane>,
    ) -> oneshot::Receiver<ScoreReply> {
        let (reply, rx) = oneshot::channel();
        self.send(
            Job::Window {
                input,
                deadline,
                reply,
                lane,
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
struct StreamLane {
    state: SharedState,
    head: Option<AdvanceJob>,
    rest: VecDeque<AdvanceJob>,
    pos: usize,
}

impl StreamLane {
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
    failures_in_a_row: Arc<AtomicU32>,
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
    let mut lanes: Vec<StreamLane> = Vec::with_capacity(max_batch);
    // Lanes whose advances the last batch left unfinished (see [`MAX_ROUNDS`]): the next batch
    // starts with them, so a stream's jobs still run in order.
    let mut carry: Vec<StreamLane> = Vec::new();
    // Windows of lanes that already had one in their batch, oldest first: the next batches
    // start with them.
    let mut deferred: VecDeque<Job> = VecDeque::new();
    let mut disconnected = false;
    let step_channels = tcn.as_ref().map(|t| t.spec.channels);
    // Recent cost of one batch, to leave room before the earliest deadline.
    let mut recent = Duration::from_micros(200);
    let mut arrivals = ArrivalRate::default();
    loop {
        // With work carried over the thread does not block: a batch runs at once with it and
        // whatever queued meanwhile.
        let first = if carry.is_empty() && deferred.is_empty() {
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
        // The deferred windows first (they are older), one per lane.
        for _ in 0..deferred.len() {
            let Some(j) = deferred.pop_front() else { break };
            if gathered >= max_batch || lane_taken(&batch, j.lane()) {
                deferred.push_back(j);
                continue;
            }
            earliest = min_deadline(earliest, j.deadline());
            gathered += 1;
            batch.push(j);
        }
        if let Some(first) = first {
            arrivals.batch_opened(opened);
            if lane_taken(&batch, first.lane()) {
                deferred.push_back(first);
            } else {
                if first.adds_item(&batch, &carry) {
                    gathered += 1;
                }
                earliest = min_deadline(earliest, first.deadline());
                batch.push(first);
            }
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
                    Ok(j) if lane_taken(&batch, j.lane()) => deferred.push_back(j),
                    Ok(j) => {
                        earliest = min_deadline(earliest, j.deadline());
                        if j.adds_item(&batch, &carry) {
                            gathered += 1;
                        }
                        batch.push(j);
                    }
                    Err(_) => break,
                }
            }
            if gathered >= max_batch || !carry.is_empty() || !deferred.is_empty() {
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
                        ..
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
                        let mut lane = StreamLane::new(state);
                        lane.push(job);
                        lanes.push(lane);
                    }
                }
            }
            let mut items = 0;
            let mut failed = false;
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
                        failed = true;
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
            (items, failed)
        }));
        // A panic may leave jobs behind in the buffers: drop them (closing their replies).
        batch.clear();
        windows.clear();
        lanes.clear();
        if ran.is_err() {
            carry.clear();
        }
        let items = match ran {
            Ok((items, failed)) => {
                if failed {
                    let n = failures_in_a_row.fetch_add(1, Ordering::Relaxed) + 1;
                    if n == UNHEALTHY_AFTER_FAILURES {
                        tracing::error!(model = %labels[0], version = %labels[1], in_a_row = n, "inference keeps failing: the model is unhealthy until a batch succeeds");
                    }
                } else {
                    failures_in_a_row.store(0, Ordering::Relaxed);
                }
                items
            }
            Err(panic) => {
                panics.inc();
                let n = failures_in_a_row.fetch_add(1, Ordering::Relaxed) + 1;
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

/// Whether `batch` already holds a window of `lane` (never, for a window without a lane).
fn lane_taken(batch: &[Job], lane: Option<Lane>) -> bool {
    lane.is_some_and(|l| batch.iter().any(|j| j.lane() == Some(l)))
}

/// The earlier of two deadlines, either possibly absent.
fn min_deadline(a: Option<Instant>, b: Option<Instant>) -> Option<Instant> {
    match (a, b) {
        (Some(a), Some(b)) => Some(a.min(b)),
        (a, b) => a.or(b),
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
    lanes: &mut [StreamLane],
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
mod tests;
