//! The session on its own: a bundled model's manifest and scaler (read from the repository, no
//! ONNX Runtime), a [`Version`] whose steps the test answers, a clock the test sets. No network,
//! no thread: the session is polled with a no-op waker.

#![allow(clippy::unwrap_used)]

use std::cell::RefCell;
use std::collections::VecDeque;
use std::path::Path;
use std::rc::Rc;
use std::task::{Context, Poll, Waker};

use exogate_gate::bundle::GateModel;
use tokio::sync::oneshot;

use super::*;
use crate::batcher::ScoreReply;
use crate::registry::BUNDLED_REPOSITORY;
use crate::replies::Reply;

/// Every step submitted, in order: its seq, and the reply of a window.
type Submitted = Rc<RefCell<VecDeque<(u64, Option<oneshot::Sender<ScoreReply>>)>>>;

/// A version whose steps wait for the test's answer.
#[derive(Debug, Clone)]
struct Answers {
    model: Arc<GateModel>,
    steps: Submitted,
}

impl Answers {
    fn new() -> Self {
        let dir = Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("../..")
            .join(BUNDLED_REPOSITORY)
            .join("gan/1");
        Self {
            model: Arc::new(GateModel::load(dir).unwrap()),
            steps: Rc::default(),
        }
    }

    fn submitted(&self) -> Vec<(u64, bool)> {
        self.steps
            .borrow()
            .iter()
            .map(|(s, r)| (*s, r.is_some()))
            .collect()
    }

    /// Answers the oldest waiting window with `score`.
    fn answer(&self, score: ScoreReply) {
        let mut steps = self.steps.borrow_mut();
        let i = steps.iter().position(|(_, r)| r.is_some()).unwrap();
        let (_, reply) = steps.remove(i).unwrap();
        reply.unwrap().send(score).unwrap();
    }
}

impl Version for Answers {
    type State = ();

    fn model(&self) -> &Arc<GateModel> {
        &self.model
    }

    fn is(&self, other: &Self) -> bool {
        Rc::ptr_eq(&self.steps, &other.steps)
    }

    fn new_state(&self) -> Option<()> {
        None
    }

    fn submit(&self, _: Option<&()>, step: Step, _: Instant) -> Reply {
        match step {
            Step::Score { seq, .. } => {
                let (tx, rx) = oneshot::channel();
                self.steps.borrow_mut().push_back((seq, Some(tx)));
                Reply::Waiting { seq, rx }
            }
            other => {
                self.steps.borrow_mut().push_back((other.seq(), None));
                problem_reply(other)
            }
        }
    }

    fn feed(&self, _: &(), reset: bool, samples: Vec<f32>) -> Result<(), (bool, Vec<f32>)> {
        Err((reset, samples))
    }

    fn submit_shadow(&self, step: Step, deadline: Instant) -> Reply {
        self.submit(None, step, deadline)
    }
}

const HOP: usize = 25;

fn samples(from: u64, n: u64) -> Vec<f32> {
    (from..from + n)
        .flat_map(|t| {
            (0..16).map(move |ch| {
                let amp = if ch % 8 < 3 { 0.8 } else { 40.0 };
                amp * ((t as f32 / 175.0) * 11.0 + ch as f32).sin()
            })
        })
        .collect()
}

fn session(v: &Answers, t0: Instant) -> Session<Answers> {
    let cfg = SessionConfig {
        incremental: false,
        ..SessionConfig::default()
    };
    let spec = SessionSpec {
        device_id: "exo-1".into(),
        group: String::new(),
        primary: v.clone(),
        follow: Some("gan".into()),
        hop: HOP,
        shadows: Vec::new(),
        peer: "test".into(),
        control: None,
    };
    let mut s = Session::new(spec, cfg, None, t0);
    let opened: Vec<Output> = s.take_output().collect();
    assert_eq!(
        opened,
        [Output::Event(Event {
            kind: EventKind::Opened,
            version: 1
        })]
    );
    s
}

fn poll(s: &mut Session<Answers>, now: Instant) -> Poll<bool> {
    s.try_result(now)
}

/// The decisions put out since the last call.
fn decisions(s: &mut Session<Answers>) -> Vec<Decision> {
    s.take_output()
        .filter_map(|o| match o {
            Output::Decision(d) => Some(d),
            Output::Event(_) => None,
        })
        .collect()
}

fn frames(s: &mut Session<Answers>, seq: u64, n: u64, at: Instant) {
    let x = samples(seq, n);
    s.on_message(Message::Frames { seq, samples: &x }, at);
}

#[test]
fn decisions_come_in_stream_order_and_a_problem_waits_for_the_windows_before_it() {
    let v = Answers::new();
    let t0 = Instant::now();
    let mut s = session(&v, t0);
    frames(&mut s, 0, 175, t0);
    // A gap: samples 175..200 never came.
    frames(&mut s, 200, 25, t0 + Duration::from_millis(5));
    assert_eq!(v.submitted(), [(174, true), (200, false)]);
    assert_eq!(
        poll(&mut s, t0),
        Poll::Pending,
        "the window is being scored"
    );
    let mut cx = Context::from_waker(Waker::noop());
    assert_eq!(s.poll_result(&mut cx, t0), Poll::Pending);
    v.answer(Ok(0.0));
    let t1 = t0 + Duration::from_millis(1);
    assert_eq!(
        s.poll_result(&mut cx, t1),
        Poll::Ready(true),
        "the task's way in"
    );
    assert_eq!(
        poll(&mut s, t0 + Duration::from_millis(1)),
        Poll::Ready(true)
    );
    assert_eq!(poll(&mut s, t0), Poll::Ready(false), "nothing in flight");
    let d = decisions(&mut s);
    assert_eq!(d.len(), 2);
    assert_eq!((d[0].gate.seq, d[0].gate.reason), (174, Reason::WarmUp));
    assert_eq!(d[0].gate.score, Some(0.0));
    assert_eq!(d[0].latency, Duration::from_millis(1));
    assert_eq!(d[1].gate.seq, 200);
    assert!(!d[1].gate.assist && d[1].gate.torque_scale == 0.0);
    assert_ne!(d[1].gate.reason, Reason::WarmUp, "{:?}", d[1].gate);
}

#[test]
fn a_result_past_its_deadline_is_a_deadline_decision() {
    let v = Answers::new();
    let t0 = Instant::now();
    let mut s = session(&v, t0);
    frames(&mut s, 0, 175, t0);
    v.answer(Ok(0.0));
    // The default deadline is one control period (25 / 175 s), at most 8 sample periods:
    // 8 / 175 s = 45.7 ms.
    assert_eq!(
        poll(&mut s, t0 + Duration::from_millis(46)),
        Poll::Ready(true)
    );
    let d = decisions(&mut s);
    assert_eq!(d[0].gate.reason, Reason::Deadline, "{:?}", d[0].gate);
    assert_eq!(d[0].gate.score, None, "a stale score is not used");
    frames(&mut s, 175, 25, t0 + Duration::from_millis(150));
    v.answer(Ok(0.0));
    assert_eq!(
        poll(&mut s, t0 + Duration::from_millis(195)),
        Poll::Ready(true)
    );
    assert_eq!(decisions(&mut s)[0].gate.reason, Reason::WarmUp, "in time");
}

#[test]
fn the_default_deadline_is_a_hop_at_most_the_ceiling_and_an_operators_deadline_stands() {
    let cfg = SessionConfig::default();
    let period = |n: f64| Duration::from_secs_f64(n / 175.0);
    assert_eq!(cfg.deadline_for(1, 175.0), period(1.0));
    assert_eq!(cfg.deadline_for(4, 175.0), period(4.0));
    assert_eq!(cfg.deadline_for(25, 175.0), period(8.0));
    // A hop of a whole window: no result older than the ceiling assists.
    assert_eq!(cfg.deadline_for(175, 175.0), period(8.0));
    let fixed = SessionConfig {
        deadline: Some(Duration::from_secs(1)),
        ..cfg
    };
    assert_eq!(fixed.deadline_for(175, 175.0), Duration::from_secs(1));
}

#[test]
fn samples_faster_than_real_time_are_refused_without_reaching_the_model() {
    let v = Answers::new();
    let t0 = Instant::now();
    let mut s = session(&v, t0);
    // The budget holds a window and 0.5 s: 175 + 88 samples at once, no more.
    frames(&mut s, 0, 175, t0);
    frames(&mut s, 175, 100, t0);
    assert_eq!(v.submitted(), [(174, true), (274, false)]);
    v.answer(Ok(0.0));
    while poll(&mut s, t0) == Poll::Ready(true) {}
    let d = decisions(&mut s);
    assert_eq!(d[1].gate.reason, Reason::Overload, "{:?}", d[1].gate);
    assert!(d[1].gate.detail.contains("faster than real time"));
}

#[test]
fn a_compatible_default_is_followed_at_the_next_window_boundary() {
    let v1 = Answers::new();
    let v2 = Answers::new();
    let t0 = Instant::now();
    let mut s = session(&v1, t0);
    frames(&mut s, 0, 175, t0);
    assert!(s.versions_changed(true, Some(v2.clone())).is_none());
    assert!(
        !s.reading(16),
        "no input while a move waits for its boundary"
    );
    assert!(s.at_boundary().is_none());
    assert!(s.take_output().next().is_none(), "a window is in flight");
    v1.answer(Ok(0.0));
    assert_eq!(poll(&mut s, t0), Poll::Ready(true));
    assert_eq!(
        decisions(&mut s).len(),
        1,
        "the window finishes on its version"
    );
    assert!(s.at_boundary().is_none());
    let events: Vec<EventKind> = s
        .take_output()
        .filter_map(|o| match o {
            Output::Event(e) => Some(e.kind),
            Output::Decision(_) => None,
        })
        .collect();
    assert_eq!(
        events,
        [
            EventKind::Closed,
            EventKind::Opened,
            EventKind::Moved { from: 1 }
        ]
    );
    assert!(s.reading(16));
    frames(&mut s, 175, 25, t0 + Duration::from_millis(143));
    assert_eq!(
        v2.submitted(),
        [(199, true)],
        "samples kept: a window at once"
    );
    assert!(v1.submitted().is_empty());
    // Followed once: the same candidate again is no move.
    assert!(s.versions_changed(true, Some(v2.clone())).is_none());
    assert!(s.reading(16));
}

#[test]
fn an_unloaded_version_with_nothing_to_move_to_ends_with_a_disengaging_last_word() {
    let v = Answers::new();
    let t0 = Instant::now();
    let mut s = session(&v, t0);
    frames(&mut s, 0, 175, t0);
    let end = s.versions_changed(false, None).expect("the session ends");
    assert_eq!(end.kind, EndKind::Unloaded);
    assert_eq!(end.last.gate.seq, 174, "at the last sample taken in");
    assert!(!end.last.gate.assist && end.last.gate.torque_scale == 0.0);
    assert_eq!(end.last.gate.reason, Reason::ModelError);
    assert!(end.detail.contains("was unloaded"), "{}", end.detail);
    assert!(matches!(
        s.take_output().next_back(),
        Some(Output::Event(Event {
            kind: EventKind::Ended { .. },
            ..
        }))
    ));
    let end = s.superseded();
    assert_eq!(
        (end.kind, end.last.gate.reason, end.last.gate.assist),
        (EndKind::Superseded, Reason::Draining, false)
    );
}
