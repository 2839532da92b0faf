//! Refusal log lines, rate-limited: a client that is refused thousands of times a second (a
//! flood of opens, a squatter retrying) must not flood the log, or the disk under it, or hide the
//! lines that matter. Each kind of refusal logs at most one line per [`EVERY`]; the line says
//! how many of its kind were held back since the last one. Every refusal is still counted
//! (`exogate_limit_refusals_total`): the log names an example, the metric the rate.

use std::collections::HashMap;
use std::sync::{LazyLock, Mutex};
use std::time::{Duration, Instant};

use exogate_gate::sync::lock;

/// At most one line of a kind per this period.
pub const EVERY: Duration = Duration::from_secs(1);

#[derive(Debug, Default)]
struct Kind {
    last: Option<Instant>,
    held_back: u64,
}

static KINDS: LazyLock<Mutex<HashMap<&'static str, Kind>>> = LazyLock::new(Mutex::default);

/// Whether a line of `kind` may go out at `now`, with how many were held back before it.
fn admit(kind: &'static str, now: Instant) -> Option<u64> {
    let mut kinds = lock(&KINDS);
    let k = kinds.entry(kind).or_default();
    if k.last
        .is_some_and(|t| now.saturating_duration_since(t) < EVERY)
    {
        k.held_back = k.held_back.saturating_add(1);
        return None;
    }
    k.last = Some(now);
    Some(std::mem::take(&mut k.held_back))
}

/// A refusal of `kind` (the `limit` label of its counter), logged at warn unless one of its kind
/// went out less than [`EVERY`] ago.
pub fn refusal(kind: &'static str, what: std::fmt::Arguments<'_>) {
    if let Some(held_back) = admit(kind, Instant::now()) {
        tracing::warn!(refusal = kind, held_back, "{what}");
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn one_line_per_kind_per_period_and_the_next_says_how_many_were_held_back() {
        let t0 = Instant::now();
        assert_eq!(admit("test_a", t0), Some(0));
        for k in 1..=99u64 {
            assert_eq!(admit("test_a", t0 + Duration::from_millis(k * 5)), None);
        }
        assert_eq!(admit("test_b", t0), Some(0), "kinds are apart");
        assert_eq!(admit("test_a", t0 + EVERY), Some(99));
        assert_eq!(admit("test_a", t0 + EVERY * 3), Some(0));
    }
}
