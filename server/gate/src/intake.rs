//! A stream's front door: every message a device sends passes here before any of it reaches a
//! gate, and what cannot be taken in is answered with a disengaging [`Step::Problem`].
//!
//! The checks, in order:
//! - the message kind: a second `Open`, or an empty message, is invalid input (the stream stays
//!   open on what it opened with);
//! - the size: a frame of more than `max_frame_samples` samples is invalid input;
//! - **real time**: a stream may not send more samples than its sample rate allows. The budget is
//!   a token bucket in samples, refilled at `sample_rate_hz` by the server's clock and holding at
//!   most `burst` samples (it starts full: a device may open with a whole window at once). A frame
//!   (its sample count) or a whole window (the stream's hop: the new samples it carries) that the
//!   bucket cannot pay for is refused with reason [`Reason::Overload`], not queued: a device that
//!   floods (or a firmware that replays a backlog) disengages itself and takes no inference time
//!   from the other streams, and samples that arrive late in a burst could only produce stale
//!   decisions.
//!
//! A refused frame's samples are lost: the caller tells every gate of the stream with
//! [`StreamGate::skip_frame`](crate::pipeline::StreamGate::skip_frame), so the signal restarts
//! after it and the refusal is its only report.
//!
//! Time enters as seconds since the stream opened, read by the caller, so this module is as
//! deterministic as its input (the fuzz targets drive it with made-up clocks).

use crate::gate::Reason;
use crate::pipeline::Step;

/// One decoded stream message, borrowed from the transport's buffer.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Message<'a> {
    /// Another `Open` on an open stream.
    Open,
    /// `samples` (row-major `n x channels`), the first one at `seq`.
    Frames { seq: u64, samples: &'a [f32] },
    /// A whole window (row-major `window x channels`) whose last sample is `seq`.
    Window { seq: u64, data: &'a [f32] },
    /// A message with no content.
    Empty,
}

/// Limits of one stream's intake.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct IntakeLimits {
    /// Most samples in one `Frames` message.
    pub max_frame_samples: usize,
    /// Samples the stream may send ahead of real time, in seconds of its own rate, on top of one
    /// window (`None`: no real-time check).
    pub burst_s: Option<f64>,
}

impl Default for IntakeLimits {
    fn default() -> Self {
        Self {
            max_frame_samples: 4096,
            burst_s: Some(0.5),
        }
    }
}

/// What the intake made of a message.
#[derive(Debug, Clone, PartialEq)]
pub enum Admitted<'a> {
    /// Push these samples into the stream's gates.
    Frames { seq: u64, samples: &'a [f32] },
    /// Push this window into the stream's gates.
    Window { seq: u64, data: &'a [f32] },
    /// Refused: resolve this problem. When `lost` is `Some((seq, n))`, the `n` samples from
    /// `seq` never entered the stream: call `skip_frame(seq, n)` on every gate.
    Refused {
        problem: Step,
        lost: Option<(u64, u64)>,
    },
}

/// A token bucket in samples (see the module docs).
#[derive(Debug, Clone, PartialEq)]
pub struct SampleBudget {
    rate_hz: f64,
    capacity: f64,
    tokens: f64,
    at_s: f64,
}

impl SampleBudget {
    /// A full bucket of `capacity` samples refilled at `rate_hz`, at time `now_s`.
    pub fn new(rate_hz: f64, capacity: f64, now_s: f64) -> Self {
        Self {
            rate_hz,
            capacity,
            tokens: capacity,
            at_s: now_s,
        }
    }

    /// Takes `n` samples at time `now_s` if the bucket holds them; otherwise takes nothing.
    pub fn take(&mut self, n: u64, now_s: f64) -> bool {
        // A clock that runs backwards (it should not) refills nothing.
        if now_s > self.at_s {
            self.tokens = (self.tokens + (now_s - self.at_s) * self.rate_hz).min(self.capacity);
            self.at_s = now_s;
        }
        let n = n as f64;
        if n <= self.tokens {
            self.tokens -= n;
            true
        } else {
            false
        }
    }

    /// Samples the bucket holds now (as of the last `take`).
    pub fn tokens(&self) -> f64 {
        self.tokens
    }

    pub fn capacity(&self) -> f64 {
        self.capacity
    }
}

/// One stream's intake: limits and the real-time budget.
#[derive(Debug, Clone)]
pub struct Intake {
    channels: usize,
    /// What a `Window` message costs the budget, in samples: its hop where every decision is a
    /// whole window's inference anyway (full-window mode), the whole window where the stream's
    /// frames are stepped a sample at a time ([`Intake::charge_windows_whole`]).
    window_cost: u64,
    max_frame_samples: usize,
    budget: Option<SampleBudget>,
    /// Highest sequence number seen, for problems that carry none of their own.
    last_seq: u64,
}

impl Intake {
    /// The intake of a stream of `channels` at `sample_rate_hz` whose model scores `window`
    /// samples every `hop`, opened at `now_s`.
    pub fn new(
        channels: usize,
        sample_rate_hz: f64,
        window: usize,
        hop: usize,
        limits: IntakeLimits,
        now_s: f64,
    ) -> Self {
        let budget = limits.burst_s.map(|b| {
            let capacity = window as f64 + (b.max(0.0) * sample_rate_hz).ceil();
            SampleBudget::new(sample_rate_hz, capacity, now_s)
        });
        Self {
            channels: channels.max(1),
            window_cost: hop.max(1) as u64,
            max_frame_samples: limits.max_frame_samples,
            budget,
            last_seq: 0,
        }
    }

    /// The highest sequence number the stream has sent.
    pub fn last_seq(&self) -> u64 {
        self.last_seq
    }

    /// Charges every `Window` message the whole window, `window` samples, not its hop: on a
    /// stream whose frames are stepped incrementally (one sample's step a sample), a window is
    /// a whole window's inference. Sent at hop 1, windows cost the model 175 times what the
    /// same stream's frames would; charged their hop, 12 such streams took a paced device's
    /// deadlines. Charged their cost, they get a window's worth of budget per window of real
    /// time, and the rest is refused (overload) for that stream alone.
    pub fn charge_windows_whole(&mut self, window: usize) {
        self.window_cost = self.window_cost.max(window.max(1) as u64);
    }

    /// The real-time budget, if checked.
    pub fn budget(&self) -> Option<&SampleBudget> {
        self.budget.as_ref()
    }

    fn refused(
        &self,
        seq: u64,
        reason: Reason,
        detail: String,
        lost: Option<(u64, u64)>,
    ) -> Admitted<'static> {
        Admitted::Refused {
            problem: Step::Problem {
                seq,
                reason,
                detail,
            },
            lost,
        }
    }

    /// Checks one message received at `now_s` (seconds since the stream opened).
    pub fn admit<'a>(&mut self, msg: Message<'a>, now_s: f64) -> Admitted<'a> {
        match msg {
            Message::Open => self.refused(
                self.last_seq,
                Reason::InvalidInput,
                "the stream is already open (a second open message is ignored)".into(),
                None,
            ),
            Message::Empty => self.refused(
                self.last_seq,
                Reason::InvalidInput,
                "empty stream message".into(),
                None,
            ),
            Message::Frames { seq, samples } => {
                let n = (samples.len() / self.channels) as u64;
                let end = seq.saturating_add(n.saturating_sub(1));
                self.last_seq = self.last_seq.max(if n == 0 { seq } else { end });
                if samples.len() > self.max_frame_samples.saturating_mul(self.channels) {
                    return self.refused(
                        seq,
                        Reason::InvalidInput,
                        format!(
                            "frame of {} values exceeds the limit of {} samples x {} channels",
                            samples.len(),
                            self.max_frame_samples,
                            self.channels
                        ),
                        Some((seq, n)),
                    );
                }
                // A malformed frame (no whole sample) costs nothing: the gate refuses it.
                if n > 0 && !self.pay(n, now_s) {
                    let detail = self.over_budget(n, "frame");
                    return self.refused(end, Reason::Overload, detail, Some((seq, n)));
                }
                Admitted::Frames { seq, samples }
            }
            Message::Window { seq, data } => {
                self.last_seq = self.last_seq.max(seq);
                if !self.pay(self.window_cost, now_s) {
                    let detail = self.over_budget(self.window_cost, "window");
                    return self.refused(seq, Reason::Overload, detail, None);
                }
                Admitted::Window { seq, data }
            }
        }
    }

    fn pay(&mut self, n: u64, now_s: f64) -> bool {
        self.budget.as_mut().is_none_or(|b| b.take(n, now_s))
    }

    fn over_budget(&self, n: u64, what: &str) -> String {
        let (tokens, capacity) = self
            .budget
            .as_ref()
            .map_or((0.0, 0.0), |b| (b.tokens(), b.capacity()));
        format!(
            "faster than real time: a {what} of {n} samples, {tokens:.0} of {capacity:.0} left in \
             the stream's budget (sample rate x elapsed time + burst); refused, not queued"
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_budget_refills_at_the_sample_rate_and_caps_at_its_capacity() {
        let mut b = SampleBudget::new(100.0, 50.0, 0.0);
        assert!(b.take(50, 0.0));
        assert!(!b.take(1, 0.0), "empty");
        assert!(!b.take(11, 0.1), "0.1 s refills 10 samples, not 11");
        assert!(b.take(10, 0.1));
        assert!(
            b.take(50, 100.0),
            "a long pause refills to the capacity only"
        );
        assert!(!b.take(1, 100.0));
        assert!(
            !b.take(1, 50.0),
            "a clock that runs backwards refills nothing"
        );
    }

    fn intake(burst_s: Option<f64>) -> Intake {
        let limits = IntakeLimits {
            max_frame_samples: 64,
            burst_s,
        };
        // 2 channels at 100 Hz, window 10, hop 2: capacity 10 + 5 = 15 samples.
        Intake::new(2, 100.0, 10, 2, limits, 0.0)
    }

    fn frame(n: usize) -> Vec<f32> {
        vec![0.5; 2 * n]
    }

    #[test]
    fn frames_faster_than_real_time_are_refused_and_lost() {
        let mut i = intake(Some(0.05));
        let f = frame(15);
        assert!(matches!(
            i.admit(
                Message::Frames {
                    seq: 0,
                    samples: &f
                },
                0.0
            ),
            Admitted::Frames { seq: 0, .. }
        ));
        let f = frame(3);
        match i.admit(
            Message::Frames {
                seq: 15,
                samples: &f,
            },
            0.01,
        ) {
            Admitted::Refused {
                problem:
                    Step::Problem {
                        seq,
                        reason,
                        detail,
                    },
                lost,
            } => {
                assert_eq!((seq, reason, lost), (17, Reason::Overload, Some((15, 3))));
                assert!(detail.contains("faster than real time"), "{detail}");
            }
            other => panic!("{other:?}"),
        }
        // Real time catches up: 0.05 s later 5 samples are allowed again.
        assert!(matches!(
            i.admit(
                Message::Frames {
                    seq: 18,
                    samples: &f
                },
                0.06
            ),
            Admitted::Frames { .. }
        ));
        assert_eq!(i.last_seq(), 20);
    }

    #[test]
    fn windows_charged_whole_get_a_windows_worth_of_budget_per_window_of_time() {
        // 100 Hz, window 10, hop 2, burst 0.05 s: capacity 15 samples.
        let w = vec![0.5; 2 * 10];
        let window = |i: &mut Intake, seq: u64, t: f64| {
            matches!(
                i.admit(Message::Window { seq, data: &w }, t),
                Admitted::Window { .. }
            )
        };
        // Charged the hop: a window every 2 samples of time is real time.
        let mut by_hop = intake(Some(0.05));
        assert!((0..100u64).all(|k| window(&mut by_hop, 9 + 2 * k, k as f64 * 0.02)));
        // Charged whole: the same windows are 5x over; about one in five is taken, the rest
        // refused as overload, and the budget never goes below empty.
        let mut whole = intake(Some(0.05));
        whole.charge_windows_whole(10);
        let taken = (0..100u64)
            .filter(|&k| window(&mut whole, 9 + 2 * k, k as f64 * 0.02))
            .count();
        assert!((20..=22).contains(&taken), "{taken} of 100 taken");
        match whole.admit(Message::Window { seq: 500, data: &w }, 2.0) {
            Admitted::Refused {
                problem: Step::Problem { reason, detail, .. },
                ..
            } => {
                assert_eq!(reason, Reason::Overload);
                assert!(detail.contains("a window of 10 samples"), "{detail}");
            }
            other => panic!("{other:?}"),
        }
    }

    #[test]
    fn a_paced_stream_is_never_refused() {
        let mut i = intake(Some(0.0));
        let f = frame(1);
        // Exactly real time, forever: one sample every 10 ms (with some jitter).
        for k in 0..10_000u64 {
            let jitter = if k % 7 == 0 { 0.004 } else { 0.0 };
            let t = k as f64 * 0.01 + jitter;
            assert!(
                matches!(
                    i.admit(
                        Message::Frames {
                            seq: k,
                            samples: &f
                        },
                        t
                    ),
                    Admitted::Frames { .. }
                ),
                "refused at {k}"
            );
        }
    }

    #[test]
    fn windows_pay_their_hop_and_oversized_frames_are_invalid() {
        let mut i = intake(Some(0.0));
        let w = frame(10);
        // Capacity 10 = five windows of hop 2 at once, then one per 20 ms.
        for k in 0..5 {
            assert!(matches!(
                i.admit(
                    Message::Window {
                        seq: 9 + 2 * k,
                        data: &w
                    },
                    0.0
                ),
                Admitted::Window { .. }
            ));
        }
        assert!(matches!(
            i.admit(Message::Window { seq: 19, data: &w }, 0.0),
            Admitted::Refused { lost: None, .. }
        ));
        let big = frame(65);
        match i.admit(
            Message::Frames {
                seq: 100,
                samples: &big,
            },
            10.0,
        ) {
            Admitted::Refused {
                problem: Step::Problem { reason, .. },
                lost,
            } => assert_eq!((reason, lost), (Reason::InvalidInput, Some((100, 65)))),
            other => panic!("{other:?}"),
        }
        assert!(matches!(
            i.admit(Message::Open, 10.0),
            Admitted::Refused {
                problem: Step::Problem {
                    reason: Reason::InvalidInput,
                    ..
                },
                lost: None
            }
        ));
    }

    #[test]
    fn without_a_budget_only_the_size_is_checked() {
        let mut i = intake(None);
        let f = frame(64);
        for k in 0..100 {
            assert!(matches!(
                i.admit(
                    Message::Frames {
                        seq: k * 64,
                        samples: &f
                    },
                    0.0
                ),
                Admitted::Frames { .. }
            ));
        }
    }

    #[test]
    fn extreme_sequence_numbers_do_not_overflow() {
        let mut i = intake(Some(1.0));
        let f = frame(4);
        let _ = i.admit(
            Message::Frames {
                seq: u64::MAX - 1,
                samples: &f,
            },
            0.0,
        );
        assert_eq!(i.last_seq(), u64::MAX);
        let _ = i.admit(
            Message::Window {
                seq: u64::MAX,
                data: &f,
            },
            0.0,
        );
    }
}
