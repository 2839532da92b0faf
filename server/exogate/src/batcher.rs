//! Cross-stream batching in front of one model version's [`Backend`].
//!
//! The backend lives on its own OS thread, fed by a bounded channel. The thread takes the first
//! waiting window, then gathers more until `max_batch` windows or `max_wait` have passed, but never
//! waits past the earliest deadline in the batch minus the recent inference time: batching never
//! holds a window past its deadline. Windows already past their deadline are answered with
//! [`ScoreFailure::Deadline`] without running. Submitting never blocks: a full queue is answered at
//! once (the stream disengages with reason deadline) instead of stalling the gate.

use std::sync::Arc;
use std::sync::mpsc::{Receiver, RecvTimeoutError, SyncSender, TrySendError, sync_channel};
use std::time::{Duration, Instant};

use exogate_gate::bundle::GateModel;
use exogate_gate::infer::Backend;
use exogate_gate::pipeline::ScoreFailure;
use tokio::sync::oneshot;

use crate::metrics::Metrics;

#[derive(Debug, Clone, Copy)]
pub struct BatchConfig {
    pub max_batch: usize,
    pub max_wait: Duration,
    pub queue: usize,
}

impl Default for BatchConfig {
    fn default() -> Self {
        Self {
            max_batch: 64,
            max_wait: Duration::from_micros(500),
            queue: 4096,
        }
    }
}

pub type ScoreReply = Result<f64, ScoreFailure>;

struct Request {
    input: Vec<f32>,
    deadline: Instant,
    reply: oneshot::Sender<ScoreReply>,
}

/// Handle to a model version's inference thread. Cloning is cheap; the thread ends when every
/// handle is dropped.
#[derive(Debug, Clone)]
pub struct Batcher {
    tx: SyncSender<Request>,
}

impl Batcher {
    pub fn spawn(
        model: Arc<GateModel>,
        backend: Box<dyn Backend>,
        cfg: BatchConfig,
        metrics: Metrics,
    ) -> std::io::Result<Self> {
        let (tx, rx) = sync_channel(cfg.queue.max(1));
        let name = format!("infer-{}-v{}", model.manifest.name, model.manifest.version);
        std::thread::Builder::new()
            .name(name)
            .spawn(move || run(model, backend, cfg, metrics, rx))?;
        Ok(Self { tx })
    }

    /// Queues a standardised window; the receiver yields its raw score.
    pub fn submit(&self, input: Vec<f32>, deadline: Instant) -> oneshot::Receiver<ScoreReply> {
        let (reply, rx) = oneshot::channel();
        let req = Request {
            input,
            deadline,
            reply,
        };
        match self.tx.try_send(req) {
            Ok(()) => {}
            Err(TrySendError::Full(req)) => {
                let _ = req.reply.send(Err(ScoreFailure::Deadline(
                    "inference queue is full (server overloaded)".into(),
                )));
            }
            Err(TrySendError::Disconnected(req)) => {
                let _ = req.reply.send(Err(ScoreFailure::Model(
                    "the model's inference thread has stopped".into(),
                )));
            }
        }
        rx
    }
}

fn run(
    model: Arc<GateModel>,
    mut backend: Box<dyn Backend>,
    cfg: BatchConfig,
    metrics: Metrics,
    rx: Receiver<Request>,
) {
    let labels = [
        model.manifest.name.clone(),
        model.manifest.version.to_string(),
    ];
    let duration = metrics.inference_duration.with_label_values(&labels);
    let sizes = metrics.batch_size.with_label_values(&labels);
    let per_window = model.window_len();
    let max_batch = cfg.max_batch.max(1);
    let mut batch: Vec<Request> = Vec::with_capacity(max_batch);
    let mut input: Vec<f32> = Vec::with_capacity(max_batch * per_window);
    // Recent cost of one inference call, to leave room before the earliest deadline.
    let mut recent = Duration::from_micros(200);
    while let Ok(first) = rx.recv() {
        let opened = Instant::now();
        let mut earliest = first.deadline;
        batch.push(first);
        while batch.len() < max_batch {
            let until = (opened + cfg.max_wait).min(earliest.checked_sub(recent).unwrap_or(opened));
            let now = Instant::now();
            let next = if until > now {
                rx.recv_timeout(until - now)
            } else {
                rx.try_recv().map_err(|e| match e {
                    std::sync::mpsc::TryRecvError::Empty => RecvTimeoutError::Timeout,
                    std::sync::mpsc::TryRecvError::Disconnected => RecvTimeoutError::Disconnected,
                })
            };
            match next {
                Ok(r) => {
                    earliest = earliest.min(r.deadline);
                    batch.push(r);
                }
                Err(_) => break,
            }
        }
        let now = Instant::now();
        input.clear();
        let mut live = Vec::with_capacity(batch.len());
        for r in batch.drain(..) {
            if r.deadline <= now {
                let _ = r.reply.send(Err(ScoreFailure::Deadline(
                    "window expired in the inference queue".into(),
                )));
            } else {
                input.extend_from_slice(&r.input);
                live.push(r.reply);
            }
        }
        if live.is_empty() {
            continue;
        }
        let n = live.len();
        let started = Instant::now();
        let result = backend
            .run(&input, n)
            .and_then(|outputs| model.scorer.scores(&outputs, n));
        let took = started.elapsed();
        recent = (recent * 3 + took) / 4;
        duration.observe(took.as_secs_f64());
        sizes.observe(n as f64);
        match result {
            Ok(scores) => {
                for (reply, s) in live.into_iter().zip(scores) {
                    let _ = reply.send(Ok(s));
                }
            }
            Err(e) => {
                let msg = e.to_string();
                for reply in live {
                    let _ = reply.send(Err(ScoreFailure::Model(msg.clone())));
                }
            }
        }
    }
}
