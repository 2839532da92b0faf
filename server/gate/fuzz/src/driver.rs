//! The [`Driver`]: one stream through the server's own session, every step answered by the
//! fuzzer and checked by the oracle.

use super::*;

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
pub(crate) struct Submitted {
    /// The steps of the message being taken in, whole (for the oracle), in order.
    pub(crate) fresh: Vec<Step>,
    /// Every step in flight, oldest first: kept, and its reply (none for a problem).
    pub(crate) in_flight: VecDeque<(Step, Option<oneshot::Sender<ScoreReply>>)>,
}

/// The harness's model version: the session's steps go here, and the fuzzer answers them.
#[derive(Debug, Clone)]
pub struct Scripted {
    pub(crate) model: Arc<GateModel>,
    pub(crate) submitted: Rc<RefCell<Submitted>>,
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
pub(crate) const NEVER_LATE: Duration = Duration::from_secs(10_000_000_000_000);

/// One stream through the server's [`Session`] (intake, gate, steps in flight in stream order,
/// moves between versions), every step and decision checked by an [`Oracle`].
#[derive(Debug)]
pub struct Driver {
    pub cfg: StreamConfig,
    pub(crate) session: Session<Scripted>,
    pub(crate) submitted: Rc<RefCell<Submitted>>,
    /// The intake's admissions as the session makes them (the same limits and clock), for
    /// the oracle's checks of the intake.
    pub intake: Intake,
    pub(crate) opened: Instant,
    pub(crate) oracle: Oracle,
    /// Whether each step in flight came from a whole-window message.
    pub(crate) from_window: VecDeque<bool>,
    pub(crate) targets: Vec<(Scripted, bool)>,
    pub(crate) base_bytes: usize,
    pub(crate) bound_bytes: usize,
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
            deadline_ceiling_samples: exogate_core::session::DEADLINE_CEILING_SAMPLES,
            // The harness's clock is the fuzzer's: no idle end (tested in the session's own
            // tests and against the server).
            idle_timeout: None,
        };
        let spec = SessionSpec {
            device_id: "fuzz".into(),
            group: String::new(),
            primary: version(model.clone()),
            follow: Some("fuzz".into()),
            hop: cfg.hop,
            shadows: Vec::new(),
            peer: "fuzz".into(),
            control: None,
        };
        let mut session = Session::new(spec, rules, None, opened);
        session.take_output().for_each(drop);
        let gate = session.gate();
        assert_eq!(
            gate.is_incremental(),
            cfg.incremental && cfg.model.incremental
        );
        let m = &model.manifest;
        let mut intake = Intake::new(
            m.channels.len(),
            m.sample_rate_hz,
            m.window,
            cfg.hop,
            cfg.limits,
            0.0,
        );
        // As the session's: on a stream stepped incrementally a whole window costs a window.
        if gate.is_incremental() {
            intake.charge_windows_whole(m.window);
        }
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

    pub(crate) fn clock(&self, now_s: f64) -> Instant {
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
        let mut fresh = std::mem::take(&mut self.submitted.borrow_mut().fresh);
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
        // Handed back empty, its capacity kept for the next message.
        fresh.clear();
        self.submitted.borrow_mut().fresh = fresh;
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
    pub(crate) fn current(&self) -> Scripted {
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
