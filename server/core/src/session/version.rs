//! Where a session's steps go: a model version as a stream sees it. The server's is a loaded
//! version of the registry, whose steps go to that version's batchers ([`LoadedModel`]);
//! `exogate eval` scores them in bulk on one backend, the fuzz targets answer them with scores
//! of their choosing. The session's logic is the same over all three.

use std::sync::Arc;
use std::time::Instant;

use exogate_gate::bundle::GateModel;
use exogate_gate::pipeline::{Outcome, ScoreFailure, Step};

use crate::batcher::SharedState;
use crate::registry::LoadedModel;
use crate::replies::Reply;

/// One model version that a session's gates score on.
///
/// A session hands it **every step of its primary gate, in stream order**, problems included
/// ([`Version::submit`]): an implementation that checks steps (the fuzzers' oracle) sees exactly
/// what the server's batcher would.
pub trait Version: Clone + Unpin + std::fmt::Debug {
    /// One stream's incremental model state at this version.
    type State: std::fmt::Debug;

    /// The bundle.
    fn model(&self) -> &Arc<GateModel>;

    /// Whether `other` is this very version (not an equal copy: a reloaded bundle is another).
    fn is(&self, other: &Self) -> bool;

    /// A fresh incremental state for a new stream (`None`: this version scores whole windows).
    fn new_state(&self) -> Option<Self::State>;

    /// Submits one of the primary's steps, its input moved into the job: what will come of it.
    /// A problem step is its own outcome ([`problem_reply`]).
    fn submit(&self, state: Option<&Self::State>, step: Step, deadline: Instant) -> Reply;

    /// [`Version::submit`] for the stream of `lane`: a model that batches whole windows of many
    /// streams takes at most one of each lane per batch ([`crate::batcher`]). By default the
    /// lane is not used.
    fn submit_in_lane(
        &self,
        lane: crate::batcher::Lane,
        state: Option<&Self::State>,
        step: Step,
        deadline: Instant,
    ) -> Reply {
        let _ = lane;
        self.submit(state, step, deadline)
    }

    /// Steps the state by samples of a window still coming in, whose score nobody waits for;
    /// a refusal hands them back for the stream's next step to carry.
    fn feed(
        &self,
        state: &Self::State,
        reset: bool,
        samples: Vec<f32>,
    ) -> Result<(), (bool, Vec<f32>)>;

    /// Submits one of a shadow's steps (background priority, full windows).
    fn submit_shadow(&self, step: Step, deadline: Instant) -> Reply;
}

/// The outcome of a step that needs no model (a problem), or of an advance without a state.
pub fn problem_reply(step: Step) -> Reply {
    match step {
        problem @ Step::Problem { .. } => Reply::Ready(problem.outcome(None)),
        Step::Score { seq, .. } | Step::Advance { seq, .. } => Reply::Ready(Outcome::Scored {
            seq,
            score: Err(ScoreFailure::Model(
                "no incremental state for this stream".into(),
            )),
        }),
    }
}

impl Version for Arc<LoadedModel> {
    type State = SharedState;

    fn model(&self) -> &Arc<GateModel> {
        &self.model
    }

    fn is(&self, other: &Self) -> bool {
        Arc::ptr_eq(self, other)
    }

    fn new_state(&self) -> Option<SharedState> {
        self.batcher.new_state()
    }

    fn submit(&self, state: Option<&SharedState>, step: Step, deadline: Instant) -> Reply {
        match (step, state) {
            (Step::Score { seq, input }, _) => Reply::Waiting {
                seq,
                rx: self.batcher.submit(input, deadline),
            },
            (
                Step::Advance {
                    seq,
                    reset,
                    samples,
                },
                Some(state),
            ) => Reply::Waiting {
                seq,
                rx: self
                    .batcher
                    .submit_advance(state.clone(), reset, samples, deadline),
            },
            (other, _) => problem_reply(other),
        }
    }

    fn submit_in_lane(
        &self,
        lane: crate::batcher::Lane,
        state: Option<&SharedState>,
        step: Step,
        deadline: Instant,
    ) -> Reply {
        match step {
            Step::Score { seq, input } => Reply::Waiting {
                seq,
                rx: self.batcher.submit_in_lane(input, deadline, lane),
            },
            other => self.submit(state, other, deadline),
        }
    }

    fn feed(
        &self,
        state: &SharedState,
        reset: bool,
        samples: Vec<f32>,
    ) -> Result<(), (bool, Vec<f32>)> {
        self.batcher.submit_feed(state.clone(), reset, samples)
    }

    fn submit_shadow(&self, step: Step, deadline: Instant) -> Reply {
        match step {
            Step::Score { seq, input } => Reply::Waiting {
                seq,
                rx: self.shadow_batcher().submit(input, deadline),
            },
            other => problem_reply(other),
        }
    }
}

/// A loaded version whose windows go to its `Gate/Score` batcher (background priority, a queue
/// of its own): the session of a unary batch-scoring call.
#[derive(Debug, Clone)]
pub struct ScoreCall(pub Arc<LoadedModel>);

impl Version for ScoreCall {
    type State = ();

    fn model(&self) -> &Arc<GateModel> {
        &self.0.model
    }

    fn is(&self, other: &Self) -> bool {
        Arc::ptr_eq(&self.0, &other.0)
    }

    fn new_state(&self) -> Option<()> {
        None
    }

    fn submit(&self, _: Option<&()>, step: Step, deadline: Instant) -> Reply {
        match step {
            Step::Score { seq, input } => Reply::Waiting {
                seq,
                rx: self.0.score_batcher().submit(input, deadline),
            },
            other => problem_reply(other),
        }
    }

    fn feed(&self, _: &(), reset: bool, samples: Vec<f32>) -> Result<(), (bool, Vec<f32>)> {
        Err((reset, samples))
    }

    fn submit_shadow(&self, step: Step, deadline: Instant) -> Reply {
        self.submit(None, step, deadline)
    }
}
