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
fn a_batch_takes_one_window_per_stream_lane_round_by_round() {
    let r = rig(cfg(64, 64));
    let first = r.submit(0.25);
    assert_eq!(r.call().batch, 1);
    // While the thread is inside a call, one stream queues four windows and two others one
    // each, after it.
    let (flood, a, b) = (new_lane(), new_lane(), new_lane());
    let window = |x: f32, lane| {
        let mut w = vec![0.0; r.model.window_len()];
        w[0] = x;
        r.batcher.submit_in_lane(w, Instant::now() + LIMIT, lane)
    };
    let flooded: Vec<_> = [1.0, 2.0, 3.0, 4.0].map(|x| window(x, flood)).into();
    let others = [window(10.0, a), window(20.0, b)];
    r.act(Act::Answer);
    assert_score(r.score(first), 0.25);
    // Each batch: one window of every lane that has one, oldest first.
    for want in [&[1.0, 10.0, 20.0][..], &[2.0], &[3.0], &[4.0]] {
        let c = r.call();
        assert_eq!(c.firsts, want, "{c:?}");
        r.act(Act::Answer);
    }
    for (rx, x) in flooded.into_iter().zip([1.0, 2.0, 3.0, 4.0]) {
        assert_score(r.score(rx), x);
    }
    for (rx, x) in others.into_iter().zip([10.0, 20.0]) {
        assert_score(r.score(rx), x);
    }
}

#[test]
fn a_laned_window_that_waits_past_its_deadline_is_dropped_uncomputed() {
    let r = rig(cfg(64, 64));
    let first = r.submit(0.25);
    assert_eq!(r.call().batch, 1);
    let lane = new_lane();
    let mut w = vec![0.0; r.model.window_len()];
    w[0] = 1.0;
    let soon = r
        .batcher
        .submit_in_lane(w.clone(), Instant::now() + LIMIT, lane);
    w[0] = 2.0;
    let late = r
        .batcher
        .submit_in_lane(w, Instant::now() + Duration::from_millis(50), lane);
    std::thread::sleep(Duration::from_millis(100));
    r.act(Act::Answer);
    assert_score(r.score(first), 0.25);
    assert_eq!(r.call().firsts, [1.0]);
    r.act(Act::Answer);
    assert_score(r.score(soon), 1.0);
    assert!(matches!(
        r.reply(late),
        Some(Err(ScoreFailure::Deadline(_)))
    ));
    assert_eq!(r.overload("expired"), 1);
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
fn a_failing_backend_answers_model_error_and_failing_batches_in_a_row_mark_it_unhealthy() {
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
    assert!(
        r.batcher.healthy(),
        "two failed batches in a row are not yet sustained"
    );
    r.act(Act::Fail);
    assert!(matches!(r.reply(d), Some(Err(ScoreFailure::Model(_)))));
    let e = r.submit(2.5);
    r.call();
    assert!(
        !r.batcher.healthy(),
        "{UNHEALTHY_AFTER_FAILURES} failed batches in a row: every decision model_error"
    );
    r.act(Act::Answer);
    assert_score(r.score(e), 2.5);
    let f = r.submit(3.0);
    r.call();
    assert!(r.batcher.healthy(), "a good batch heals it");
    r.act(Act::Answer);
    assert_score(r.score(f), 3.0);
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
        "{UNHEALTHY_AFTER_FAILURES} panics in a row"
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
