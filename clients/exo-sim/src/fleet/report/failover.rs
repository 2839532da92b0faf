//! Fail-overs of a fleet on several boxes: from each device's decisions (server and local, in the
//! order the client published them), every stream the client opened on another box than the
//! stream before, how long the device went without a decision, and whether the new box assisted
//! before it had warmed the fresh stream up and held it.
//!
//! Definitions (the client's [`Decision::stream`] numbers its streams; the local `connecting`
//! decision with a new stream number marks each open, naming its box in [`Decision::server`]):
//! - a **failover** is a stream opened on another box than the previous stream (the client's
//!   `Route::failovers` counts the same opens);
//! - the **loss** is the first local `disconnected` decision of the previous stream (the client
//!   saw its stream end); `lost_at_s` is its time since the fleet started;
//! - `open_ms`: loss to the new stream open; `first_decision_ms`: loss to the first server
//!   decision of the new stream; `first_assist_ms`: loss to its first assist; `gap_ms`: the old
//!   box's last server decision to the new box's first (the wearer's time without any server
//!   decision, loss detection included);
//! - a **premature assist** is an assist of a failover stream for which one of these fails:
//!   1. the new box warmed this stream up: an earlier decision of the stream has reason
//!      `warm_up` (its median filter started empty; the first non-warm-up decision is the first
//!      with the filter full);
//!   2. the box held before it engaged: the assist's *in-distribution run* (the longest run of
//!      consecutive decisions of the stream ending at it whose reasons are `hold` or
//!      `in_distribution`) begins with a `hold` decision;
//!   3. with the gate's hold known ([`FleetConfig::hold_s`](crate::fleet::FleetConfig)), the
//!      run has lasted that long in stream time: `(seq - first seq of the run) / rate >=
//!      hold_s`, stream time being the sample counter over the rate, as the gate counts it.
//!
//!   `assists_before_warmup_after_failover` is the number of premature assists over the run;
//!   the gate (`exogate_gate::gate`) can never produce one, so anything but 0 is a fault of
//!   the box or the client.

use std::time::Instant;

use exogate_client::{Decision, Reason};
use serde::Serialize;

use super::aggregate::ms;

/// One fail-over of one device.
#[derive(Debug, Clone, Serialize)]
pub struct FailoverEvent {
    pub device: String,
    /// The box lost and the box the fresh stream opened on (endpoints as given to the client).
    pub from: String,
    pub to: String,
    /// The stream number on the new box.
    pub stream: u64,
    /// The loss, seconds since the fleet started.
    pub lost_at_s: f64,
    pub open_ms: Option<f64>,
    pub first_decision_ms: Option<f64>,
    pub first_assist_ms: Option<f64>,
    pub gap_ms: Option<f64>,
    /// Warm-up decisions of the new stream.
    pub warm_up_decisions: u64,
    /// Hold decisions of the new stream before its first assist.
    pub hold_decisions: u64,
    /// Assists of the new stream before its warm-up and hold (see the module documentation).
    pub premature_assists: u64,
    /// When the client saw the loss (not in the JSON).
    #[serde(skip)]
    pub lost_at: Option<Instant>,
    /// When the new box's first decision arrived (not in the JSON).
    #[serde(skip)]
    pub first_decision_at: Option<Instant>,
}

/// The fail-overs of device `id` from its decisions, in order. `started`: the fleet's start;
/// `rate`: the device's sample rate; `hold_s`: the gate's hold when known.
pub(super) fn events(
    id: &str,
    decisions: &[Decision],
    started: Instant,
    rate: f64,
    hold_s: Option<f64>,
) -> Vec<FailoverEvent> {
    // The stream opens: (index of the `connecting` decision, stream number, box).
    let mut opens: Vec<(usize, u64, &str)> = Vec::new();
    for (i, d) in decisions.iter().enumerate() {
        if d.reason == Reason::Connecting && opens.last().is_none_or(|&(_, s, _)| s != d.stream) {
            opens.push((i, d.stream, &d.server));
        }
    }
    let mut out = Vec::new();
    for pair in opens.windows(2) {
        let ((prev_i, prev_stream, from), (open_i, stream, to)) = (pair[0], pair[1]);
        if from == to {
            continue;
        }
        let between = &decisions[prev_i..open_i];
        let lost = between
            .iter()
            .find(|d| d.reason == Reason::Disconnected && d.stream == prev_stream);
        let last_old = between
            .iter()
            .rev()
            .find(|d| !d.reason.is_local() && d.stream == prev_stream);
        let open_at = decisions[open_i].received_at;
        let fresh: Vec<&Decision> = decisions[open_i..]
            .iter()
            .filter(|d| !d.reason.is_local() && d.stream == stream)
            .collect();
        let first = fresh.first();
        let first_assist = fresh.iter().find(|d| d.assist);
        let lost_at = lost.map(|d| d.received_at);
        let since = |t: Instant| lost_at.map(|l| ms(t.saturating_duration_since(l)));
        let hold_decisions = fresh
            .iter()
            .take_while(|d| !d.assist)
            .filter(|d| d.reason == Reason::Hold)
            .count() as u64;
        out.push(FailoverEvent {
            device: id.to_string(),
            from: from.to_string(),
            to: to.to_string(),
            stream,
            lost_at_s: lost_at
                .unwrap_or(open_at)
                .saturating_duration_since(started)
                .as_secs_f64(),
            open_ms: since(open_at),
            first_decision_ms: first.and_then(|d| since(d.received_at)),
            first_assist_ms: first_assist.and_then(|d| since(d.received_at)),
            gap_ms: match (last_old, first) {
                (Some(a), Some(b)) => {
                    Some(ms(b.received_at.saturating_duration_since(a.received_at)))
                }
                _ => None,
            },
            warm_up_decisions: fresh.iter().filter(|d| d.reason == Reason::WarmUp).count() as u64,
            hold_decisions,
            premature_assists: premature_assists(&fresh, rate, hold_s),
            lost_at,
            first_decision_at: first.map(|d| d.received_at),
        });
    }
    out
}

/// The premature assists among the server decisions `fresh` of one failover stream, in order
/// (rules 1 to 3 of the module documentation).
pub(super) fn premature_assists(fresh: &[&Decision], rate: f64, hold_s: Option<f64>) -> u64 {
    let mut warmed = false;
    // The first decision of the current in-distribution run.
    let mut run_start: Option<&Decision> = None;
    let mut n = 0;
    for d in fresh {
        match d.reason {
            Reason::Hold | Reason::InDistribution => {
                run_start.get_or_insert(d);
            }
            _ => run_start = None,
        }
        if d.assist {
            let held = run_start.is_some_and(|s| {
                s.reason == Reason::Hold
                    && hold_s.is_none_or(|h| {
                        // The gate's own comparison, up to rounding.
                        d.seq.saturating_sub(s.seq) as f64 / rate >= h - 1e-9
                    })
            });
            if !(warmed && held) {
                n += 1;
            }
        }
        if d.reason == Reason::WarmUp {
            warmed = true;
        }
    }
    n
}

#[cfg(test)]
mod tests {
    use std::sync::Arc;
    use std::time::Duration;

    use super::*;

    const A: &str = "http://127.0.0.1:1";
    const B: &str = "http://127.0.0.1:2";

    /// A decision at `ms` after `t0` on `stream` of `server`.
    fn dec(t0: Instant, ms: u64, stream: u64, server: &str, seq: u64, reason: Reason) -> Decision {
        let assist = reason == Reason::InDistribution;
        Decision {
            seq,
            assist,
            torque_scale: if assist { 0.5 } else { 0.0 },
            reason,
            detail: String::new(),
            score: None,
            filtered_score: None,
            p_ood: None,
            threshold: 1.0,
            model: if reason.is_local() { "" } else { "m" }.into(),
            version: 1,
            server_latency: Duration::ZERO,
            received_at: t0 + Duration::from_millis(ms),
            stream,
            server: Arc::from(server),
            group: String::new(),
            shadows: Vec::new(),
            command: None,
        }
    }

    /// Stream 1 on A assisting, lost at 1000 ms; stream 2 on B opened at 1005 ms, then `tail`
    /// (reasons every 10 samples from sample 400, 57 ms apart from 2000 ms).
    fn run(t0: Instant, tail: &[Reason]) -> Vec<Decision> {
        let mut v = vec![
            dec(t0, 0, 1, A, 0, Reason::Connecting),
            dec(t0, 900, 1, A, 174, Reason::WarmUp),
            dec(t0, 950, 1, A, 184, Reason::InDistribution),
            dec(t0, 1000, 1, A, 184, Reason::Disconnected),
            dec(t0, 1005, 2, B, 184, Reason::Connecting),
        ];
        for (k, &r) in tail.iter().enumerate() {
            let k = k as u64;
            v.push(dec(t0, 2000 + 57 * k, 2, B, 400 + 10 * k, r));
        }
        v
    }

    #[test]
    fn a_failover_is_timed_from_the_loss_and_a_proper_warm_up_is_not_premature() {
        let t0 = Instant::now();
        use Reason::*;
        let tail = [
            WarmUp,
            WarmUp,
            Hold,
            Hold,
            Hold,
            InDistribution,
            InDistribution,
        ];
        let d = run(t0, &tail);
        let ev = events("exo-001", &d, t0, 100.0, Some(0.3));
        assert_eq!(ev.len(), 1);
        let e = &ev[0];
        assert_eq!((e.from.as_str(), e.to.as_str(), e.stream), (A, B, 2));
        assert!((e.lost_at_s - 1.0).abs() < 1e-9);
        assert_eq!(e.open_ms, Some(5.0));
        assert_eq!(e.first_decision_ms, Some(1000.0));
        assert_eq!(e.first_assist_ms, Some(1000.0 + 5.0 * 57.0));
        assert_eq!(e.gap_ms, Some(1050.0));
        assert_eq!((e.warm_up_decisions, e.hold_decisions), (2, 3));
        // The run begins at sample 420 (the first hold), the first assist is at 450: 0.3 s at
        // 100 Hz, exactly the hold.
        assert_eq!(e.premature_assists, 0);
        // Without the hold known only the order of the reasons counts.
        assert_eq!(events("x", &d, t0, 100.0, None)[0].premature_assists, 0);
        // A longer hold: the assist 0.3 s into the run is premature, the one 0.4 s in is not.
        assert_eq!(
            events("x", &d, t0, 100.0, Some(0.35))[0].premature_assists,
            1
        );
        assert_eq!(
            events("x", &d, t0, 100.0, Some(0.45))[0].premature_assists,
            2
        );
    }

    #[test]
    fn assists_without_a_fresh_warm_up_or_hold_are_premature() {
        let t0 = Instant::now();
        use Reason::*;
        // No warm-up at all: the new box assisted on a filter it did not fill.
        let d = run(t0, &[Hold, InDistribution, InDistribution]);
        assert_eq!(events("x", &d, t0, 175.0, None)[0].premature_assists, 2);
        // Warm-up, then an assist with no hold before it (its run, which the later hold does
        // not restart, began with it: the second assist is premature too).
        let d = run(t0, &[WarmUp, InDistribution, Hold, InDistribution]);
        assert_eq!(events("x", &d, t0, 175.0, None)[0].premature_assists, 2);
        // An out-of-distribution verdict restarts the run: its hold must be served again.
        let d = run(
            t0,
            &[
                WarmUp,
                Hold,
                Hold,
                InDistribution,
                OutOfDistribution,
                InDistribution,
            ],
        );
        assert_eq!(events("x", &d, t0, 175.0, None)[0].premature_assists, 1);
        // An assist that is not in distribution (no gate sends one) is premature too.
        let mut d = run(t0, &[WarmUp, Hold, OutOfDistribution]);
        if let Some(x) = d.last_mut() {
            x.assist = true;
        }
        assert_eq!(events("x", &d, t0, 175.0, None)[0].premature_assists, 1);
    }

    #[test]
    fn reconnecting_to_the_same_box_is_no_failover_and_each_failover_counts() {
        let t0 = Instant::now();
        let mut d = run(t0, &[Reason::WarmUp]);
        // Lost on B too; a failed attempt on A; back to B (stream 3): no failover. Then A.
        d.push(dec(t0, 3000, 2, B, 400, Reason::Disconnected));
        d.push(dec(t0, 3001, 2, A, 400, Reason::Disconnected));
        d.push(dec(t0, 3100, 3, B, 400, Reason::Connecting));
        d.push(dec(t0, 3200, 3, B, 400, Reason::Disconnected));
        d.push(dec(t0, 3210, 4, A, 400, Reason::Connecting));
        let ev = events("x", &d, t0, 175.0, None);
        assert_eq!(ev.len(), 2, "{ev:?}");
        assert_eq!(
            (ev[1].from.as_str(), ev[1].to.as_str(), ev[1].stream),
            (B, A, 4)
        );
        assert_eq!(ev[1].open_ms, Some(10.0));
        // Nothing decided on the last stream before the run ended.
        assert_eq!((ev[1].first_decision_ms, ev[1].gap_ms), (None, None));
    }
}
