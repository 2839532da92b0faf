//! A stream's steps in flight, answered in the order they were submitted.
//!
//! Every step a stream submits becomes one [`Reply`]: the inference thread's answer to come (the
//! receiver of its job), or an outcome known at once (an input problem). A stream's decisions
//! go out in its steps' order, so only the oldest step is ever waited on: [`InOrder`] is a plain
//! queue polled at its front, with no allocation per step beyond the job's own reply channel (a
//! boxed future and a task node per step was what `FuturesOrdered` cost, on every decision).

use std::collections::VecDeque;
use std::future::Future;
use std::pin::Pin;
use std::task::{Context, Poll, ready};

use exogate_gate::pipeline::{Outcome, ScoreFailure};
use tokio::sync::oneshot;

use crate::batcher::ScoreReply;

/// What a submitted step will come to.
#[derive(Debug)]
pub enum Reply {
    /// Known at submission (the step was a problem, or could not be submitted).
    Ready(Outcome),
    /// The model's answer for the window or advance ending at `seq`.
    Waiting {
        seq: u64,
        rx: oneshot::Receiver<ScoreReply>,
    },
}

impl Reply {
    /// The scored outcome of `seq` from the model's answer; a reply channel closed without an
    /// answer (`None`: the inference thread stopped, or its batch panicked) is a model failure.
    fn scored(seq: u64, answer: Option<ScoreReply>) -> Outcome {
        Outcome::Scored {
            seq,
            score: answer
                .unwrap_or_else(|| Err(ScoreFailure::Model("inference thread stopped".into()))),
        }
    }
}

/// Steps in flight with a tag each (what the stream needs back with the outcome), yielded in
/// submission order.
#[derive(Debug)]
pub struct InOrder<T> {
    queue: VecDeque<(Reply, T)>,
}

impl<T> Default for InOrder<T> {
    fn default() -> Self {
        Self {
            queue: VecDeque::new(),
        }
    }
}

impl<T: Unpin> InOrder<T> {
    pub fn push(&mut self, reply: Reply, tag: T) {
        self.queue.push_back((reply, tag));
    }

    pub fn len(&self) -> usize {
        self.queue.len()
    }

    pub fn is_empty(&self) -> bool {
        self.queue.is_empty()
    }

    /// The oldest step's outcome once it has one (`None`: nothing in flight). Only the oldest
    /// step's reply is polled, so only it wakes the task: the ones behind it cannot go out first.
    pub fn poll_next(&mut self, cx: &mut Context<'_>) -> Poll<Option<(Outcome, T)>> {
        self.take_front(|rx| Pin::new(rx).poll(cx).map(Result::ok))
    }

    /// [`InOrder::poll_next`] without a task: whether the oldest step is answered now. For
    /// callers that drive a stream synchronously (offline evaluation, the fuzzers); it takes
    /// nothing of a runtime's cooperative budget, so it answers the same inside a runtime.
    pub fn try_next(&mut self) -> Poll<Option<(Outcome, T)>> {
        self.take_front(|rx| match rx.try_recv() {
            Ok(answer) => Poll::Ready(Some(answer)),
            Err(oneshot::error::TryRecvError::Empty) => Poll::Pending,
            Err(oneshot::error::TryRecvError::Closed) => Poll::Ready(None),
        })
    }

    /// Pops the oldest step once `answer` says its reply is in (`None`: closed unanswered).
    fn take_front(
        &mut self,
        answer: impl FnOnce(&mut oneshot::Receiver<ScoreReply>) -> Poll<Option<ScoreReply>>,
    ) -> Poll<Option<(Outcome, T)>> {
        let Some((front, _)) = self.queue.front_mut() else {
            return Poll::Ready(None);
        };
        let answered = match front {
            Reply::Ready(_) => None,
            Reply::Waiting { seq, rx } => Some(Reply::scored(*seq, ready!(answer(rx)))),
        };
        Poll::Ready(self.queue.pop_front().map(|(reply, tag)| {
            let outcome = match (answered, reply) {
                (Some(o), _) | (None, Reply::Ready(o)) => o,
                // Not reached: a waiting front was answered above or returned pending.
                (None, Reply::Waiting { seq, .. }) => {
                    Reply::scored(seq, Some(Err(ScoreFailure::Model("reply lost".into()))))
                }
            };
            (outcome, tag)
        }))
    }

    /// [`InOrder::poll_next`] as a future: cancel-safe (nothing is taken from the queue until it
    /// is returned).
    pub fn next_outcome(&mut self) -> Next<'_, T> {
        Next { queue: self }
    }
}

/// The future of [`InOrder::next_outcome`].
#[derive(Debug)]
pub struct Next<'a, T> {
    queue: &'a mut InOrder<T>,
}

impl<T: Unpin> Future for Next<'_, T> {
    type Output = Option<(Outcome, T)>;

    fn poll(self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<Self::Output> {
        self.get_mut().queue.poll_next(cx)
    }
}

#[cfg(test)]
mod tests {
    use std::task::Waker;

    use exogate_gate::gate::Reason;

    use super::*;

    fn poll(q: &mut InOrder<&'static str>) -> Poll<Option<(Outcome, &'static str)>> {
        q.poll_next(&mut Context::from_waker(Waker::noop()))
    }

    fn waiting(seq: u64) -> (oneshot::Sender<ScoreReply>, Reply) {
        let (tx, rx) = oneshot::channel();
        (tx, Reply::Waiting { seq, rx })
    }

    fn scored(seq: u64, score: f64) -> Poll<Option<(Outcome, &'static str)>> {
        Poll::Ready(Some((
            Outcome::Scored {
                seq,
                score: Ok(score),
            },
            "",
        )))
    }

    fn untagged(p: Poll<Option<(Outcome, &'static str)>>) -> Poll<Option<(Outcome, &'static str)>> {
        p.map(|o| o.map(|(o, _)| (o, "")))
    }

    #[test]
    fn outcomes_come_in_submission_order_whatever_order_the_answers_arrive_in() {
        let mut q = InOrder::default();
        assert_eq!(poll(&mut q), Poll::Ready(None));
        let (a, ra) = waiting(1);
        let (b, rb) = waiting(2);
        q.push(ra, "a");
        q.push(rb, "b");
        let problem = Outcome::Problem {
            seq: 3,
            reason: Reason::InvalidInput,
            detail: "channel 0 is NaN".into(),
        };
        q.push(Reply::Ready(problem.clone()), "c");
        assert_eq!(q.len(), 3);
        // The second answer comes first: nothing goes out before the first.
        b.send(Ok(0.2)).expect("receiver open");
        assert_eq!(poll(&mut q), Poll::Pending);
        a.send(Ok(0.1)).expect("receiver open");
        assert_eq!(
            poll(&mut q),
            Poll::Ready(Some((
                Outcome::Scored {
                    seq: 1,
                    score: Ok(0.1)
                },
                "a"
            )))
        );
        assert_eq!(untagged(poll(&mut q)), scored(2, 0.2));
        assert_eq!(poll(&mut q), Poll::Ready(Some((problem, "c"))));
        assert!(q.is_empty());
        assert_eq!(poll(&mut q), Poll::Ready(None));
    }

    #[test]
    fn a_reply_dropped_unanswered_is_a_model_failure_and_the_queue_goes_on() {
        let mut q = InOrder::default();
        let (a, ra) = waiting(7);
        let (b, rb) = waiting(8);
        q.push(ra, "a");
        q.push(rb, "b");
        drop(a); // the inference thread's batch panicked: its reply senders were dropped
        match poll(&mut q) {
            Poll::Ready(Some((
                Outcome::Scored {
                    seq: 7,
                    score: Err(ScoreFailure::Model(m)),
                },
                "a",
            ))) => assert!(m.contains("stopped"), "{m}"),
            other => panic!("expected a model failure for seq 7, got {other:?}"),
        }
        b.send(Err(ScoreFailure::Deadline("expired".into())))
            .expect("receiver open");
        assert_eq!(
            untagged(poll(&mut q)),
            Poll::Ready(Some((
                Outcome::Scored {
                    seq: 8,
                    score: Err(ScoreFailure::Deadline("expired".into()))
                },
                ""
            )))
        );
    }

    #[test]
    fn a_pending_front_keeps_its_place_when_the_wait_is_dropped() {
        // `next_outcome()` in a select loop is dropped whenever another branch wins: the step stays.
        let mut q = InOrder::default();
        let (a, ra) = waiting(1);
        q.push(ra, "a");
        {
            let mut next = q.next_outcome();
            let pinned = Pin::new(&mut next);
            assert_eq!(
                pinned.poll(&mut Context::from_waker(Waker::noop())),
                Poll::Pending
            );
        }
        assert_eq!(q.len(), 1);
        a.send(Ok(0.5)).expect("receiver open");
        assert_eq!(untagged(poll(&mut q)), scored(1, 0.5));
    }
}
