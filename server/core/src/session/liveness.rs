//! Whether a stream still streams: a stream that holds its slot (and its device id) while it
//! sends less than a tenth of its sample rate's worth for longer than the idle timeout is idle,
//! and the session ends it ([`super::Session::check_idle`]).
//!
//! Samples are counted in quarters of the timeout, in a ring of five: the quarter under way and
//! the four before it. The stream is idle once four whole quarters have passed since it opened
//! and the ring holds fewer samples than a tenth of the rate over the time it spans (between one
//! and one and a quarter timeouts), so a stream that stops is found within one and a quarter
//! timeouts of its last sample (its transport checks every quarter), and one that sends less
//! than a tenth of its rate is found however its samples fall. The ring is a fixed size: what a
//! stream sends cannot grow it.

use std::time::{Duration, Instant};

/// Quarters of the timeout in the ring, the one under way included.
const SLOTS: usize = 5;

/// A stream's recent sample counts, in quarters of its idle timeout.
#[derive(Debug, Clone)]
pub(super) struct Liveness {
    timeout: Duration,
    quarter: Duration,
    /// Samples within a timeout below which the stream is idle.
    floor: u64,
    /// A tenth of the sample rate (samples per second).
    tenth_hz: f64,
    /// Start of the quarter under way.
    start: Instant,
    counts: [u64; SLOTS],
    /// The quarter under way, in `counts`.
    at: usize,
    /// Quarters completed since the stream opened (at most `SLOTS - 1`).
    completed: usize,
}

impl Liveness {
    /// A stream of `sample_rate_hz` opened at `opened`, idle after `timeout` below a tenth of
    /// its rate (at least one sample).
    pub(super) fn new(timeout: Duration, sample_rate_hz: f64, opened: Instant) -> Self {
        let timeout = timeout.max(Duration::from_millis(4));
        let floor = (sample_rate_hz * timeout.as_secs_f64() / 10.0).ceil();
        Self {
            timeout,
            quarter: timeout / 4,
            floor: if floor.is_finite() && floor >= 1.0 {
                floor as u64
            } else {
                1
            },
            tenth_hz: if sample_rate_hz.is_finite() {
                sample_rate_hz.max(0.0) / 10.0
            } else {
                0.0
            },
            start: opened,
            counts: [0; SLOTS],
            at: 0,
            completed: 0,
        }
    }

    /// The period at which the transport should check ([`Liveness::idle`]).
    pub(super) fn check_every(&self) -> Duration {
        self.quarter
    }

    pub(super) fn timeout(&self) -> Duration {
        self.timeout
    }

    pub(super) fn floor(&self) -> u64 {
        self.floor
    }

    /// `n` samples arrived at `at`.
    pub(super) fn saw(&mut self, n: u64, at: Instant) {
        self.roll(at);
        self.counts[self.at] = self.counts[self.at].saturating_add(n);
    }

    /// The samples within the ring if the stream is idle at `now`.
    pub(super) fn idle(&mut self, now: Instant) -> Option<u64> {
        self.roll(now);
        if self.completed < SLOTS - 1 {
            return None;
        }
        let seen: u64 = self.counts.iter().fold(0, |a, &c| a.saturating_add(c));
        // The ring spans its four whole quarters and what has passed of the one under way.
        let span = self.quarter * 4 + now.saturating_duration_since(self.start);
        let floor = (self.tenth_hz * span.as_secs_f64()).ceil().max(1.0);
        ((seen as f64) < floor).then_some(seen)
    }

    /// Moves the ring on to the quarter that holds `now` (a clock that runs backwards moves
    /// nothing; a long pause clears the ring at once instead of turning it quarter by quarter).
    fn roll(&mut self, now: Instant) {
        let Some(behind) = now.checked_duration_since(self.start) else {
            return;
        };
        let quarters = (behind.as_nanos() / self.quarter.as_nanos().max(1)) as u64;
        if quarters == 0 {
            return;
        }
        if quarters >= SLOTS as u64 {
            self.counts = [0; SLOTS];
        } else {
            for _ in 0..quarters {
                self.at = (self.at + 1) % SLOTS;
                self.counts[self.at] = 0;
            }
        }
        self.completed = (self.completed + quarters.min(SLOTS as u64) as usize).min(SLOTS - 1);
        // The start of the quarter that holds `now`: `now` less what of it has passed.
        let into = behind.as_nanos() % self.quarter.as_nanos().max(1);
        self.start = now - Duration::from_nanos(into as u64);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const T: Duration = Duration::from_secs(4);

    fn ms(t0: Instant, ms: u64) -> Instant {
        t0 + Duration::from_millis(ms)
    }

    #[test]
    fn a_silent_stream_is_idle_between_one_and_one_and_a_quarter_timeouts() {
        let t0 = Instant::now();
        let mut l = Liveness::new(T, 100.0, t0);
        assert_eq!(l.floor(), 40, "a tenth of 100 Hz over 4 s");
        assert_eq!(l.idle(ms(t0, 3_999)), None, "not before one timeout");
        let at = (0..=5_000)
            .step_by(10)
            .find(|&m| l.idle(ms(t0, m)).is_some());
        let at = at.expect("idle within 1.25 timeouts");
        assert!((4_000..=5_000).contains(&at), "idle at {at} ms");
    }

    #[test]
    fn a_stream_at_its_rate_or_above_a_tenth_of_it_is_never_idle() {
        // 100 Hz: its rate, 12 a second one at a time, 12 a second in bursts.
        for (every_ms, per) in [(10, 1), (83, 1), (1_000, 12)] {
            let t0 = Instant::now();
            let mut l = Liveness::new(T, 100.0, t0);
            for k in 0..200u64 {
                let t = ms(t0, k * every_ms);
                l.saw(per, t);
                assert_eq!(l.idle(t), None, "every {every_ms} ms x {per}: idle at {k}");
            }
        }
    }

    #[test]
    fn less_than_a_tenth_of_the_rate_is_idle_and_a_stop_is_found_within_the_bound() {
        let t0 = Instant::now();
        let mut l = Liveness::new(T, 100.0, t0);
        // 8 samples a second, in one burst: under the 10/s floor.
        let mut idle_at = None;
        for k in 0..100u64 {
            let t = ms(t0, k * 1_000);
            l.saw(8, t);
            if l.idle(t + Duration::from_millis(500)).is_some() {
                idle_at = Some(k);
                break;
            }
        }
        assert!(idle_at.is_some_and(|k| k <= 5), "{idle_at:?}");
        // A stream at its rate that stops: idle 4 to 5 s after its last sample.
        let mut l = Liveness::new(T, 100.0, t0);
        for k in 0..1_000u64 {
            l.saw(1, ms(t0, k * 10));
        }
        let last = 9_990;
        assert_eq!(l.idle(ms(t0, last + 3_900)), None);
        assert!(l.idle(ms(t0, last + 5_000)).is_some());
    }

    #[test]
    fn a_clock_that_runs_backwards_or_jumps_far_breaks_nothing() {
        let t0 = Instant::now() + Duration::from_secs(10);
        let mut l = Liveness::new(T, 100.0, t0);
        l.saw(100, t0 - Duration::from_secs(5));
        assert_eq!(l.idle(t0 - Duration::from_secs(1)), None);
        assert!(l.idle(t0 + Duration::from_secs(100_000)).is_some());
        l.saw(1_000, t0 + Duration::from_secs(100_001));
        assert_eq!(l.idle(t0 + Duration::from_secs(100_001)), None);
    }
}
