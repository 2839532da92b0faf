//! The wire names of telemetry: the Zenoh key expressions of a server ([`Keys`], [`key_chunk`]),
//! the snake-case reason names ([`reason_name`], as in `exogate_decisions_total`), a decision's
//! JSON form ([`decision_json`], on Zenoh and on the dashboard) and the clock of every `time_ms`.
//! A leaf: nothing else of `telemetry` is used here.

use std::time::{SystemTime, UNIX_EPOCH};

use exogate_gate::Reason;
use exogate_proto::v1 as pb;
use serde_json::{Value, json};

/// Replaces the characters a key-expression chunk cannot hold.
pub fn key_chunk(s: &str) -> String {
    let out: String = s
        .chars()
        .map(|c| match c {
            '/' | '*' | '$' | '?' | '#' => '_',
            c if c.is_whitespace() => '_',
            c => c,
        })
        .collect();
    if out.is_empty() { "_".into() } else { out }
}

/// The key expressions of one server.
#[derive(Debug, Clone)]
pub struct Keys {
    pub prefix: String,
}

impl Keys {
    pub fn new(server_id: &str) -> Self {
        Self {
            prefix: format!("exogate/{}", key_chunk(server_id)),
        }
    }
    pub fn decision(&self, device: &str) -> String {
        format!("{}/decision/{}", self.prefix, key_chunk(device))
    }
    pub fn stats(&self) -> String {
        format!("{}/stats", self.prefix)
    }
    pub fn event(&self) -> String {
        format!("{}/event", self.prefix)
    }
    pub fn status(&self) -> String {
        format!("{}/status", self.prefix)
    }
}

/// The snake-case name of a wire reason (the `reason` label of `exogate_decisions_total`): the
/// gate's [`Reason::as_str`] of the reason it is the wire form of, `unspecified` for none.
pub fn reason_name(r: i32) -> &'static str {
    Reason::ALL
        .into_iter()
        .find(|&g| crate::wire::reason_to_pb(g) as i32 == r)
        .map_or("unspecified", Reason::as_str)
}

/// A decision as JSON (the Zenoh payload and the dashboard's `last`).
pub fn decision_json(d: &pb::Decision) -> Value {
    json!({
        "device": d.device_id,
        "model": d.model,
        "version": d.version,
        "seq": d.seq,
        "score": d.score.filter(|x| x.is_finite()),
        "filtered_score": d.filtered_score.filter(|x| x.is_finite()),
        "threshold": d.threshold,
        "p_ood": d.p_ood.filter(|x| x.is_finite()),
        "assist": d.assist,
        "torque_scale": d.torque_scale,
        "reason": reason_name(d.reason),
        "latency_us": d.server_latency_us,
        "detail": d.detail,
        "group": d.group,
        "shadows": d.shadows.iter().map(|s| json!({
            "model": s.model,
            "version": s.version,
            "seq": s.seq,
            "score": s.score.filter(|x| x.is_finite()),
            "filtered_score": s.filtered_score.filter(|x| x.is_finite()),
            "threshold": s.threshold,
            "p_ood": s.p_ood.filter(|x| x.is_finite()),
            "would_assist": s.would_assist,
            "reason": reason_name(s.reason),
            "latency_us": s.latency_us,
            "agrees_with_primary": s.agrees_with_primary,
        })).collect::<Vec<_>>(),
    })
}

/// Milliseconds since the Unix epoch: the `time_ms` of stats, events and pushes.
pub(super) fn unix_ms() -> u64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map(|d| d.as_millis() as u64)
        .unwrap_or(0)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn key_chunks_are_valid() {
        assert_eq!(key_chunk("dev-1"), "dev-1");
        assert_eq!(key_chunk("a/b*c$d?e#f g"), "a_b_c_d_e_f_g");
        assert_eq!(key_chunk(""), "_");
        let k = Keys::new("lab 3");
        assert_eq!(
            k.decision("left/ankle"),
            "exogate/lab_3/decision/left_ankle"
        );
        for s in [k.decision("x"), k.stats(), k.event(), k.status()] {
            zenoh::key_expr::KeyExpr::try_from(s.clone()).expect("valid key expression");
        }
    }

    #[test]
    fn reason_names_are_the_gates_and_the_protos() {
        for g in Reason::ALL {
            assert_eq!(reason_name(crate::wire::reason_to_pb(g) as i32), g.as_str());
        }
        // Every wire reason has its proto name in snake case (REASON_WARM_UP: warm_up).
        for i in 0..64 {
            if let Ok(r) = pb::Reason::try_from(i) {
                let want = r.as_str_name().trim_start_matches("REASON_").to_lowercase();
                assert_eq!(reason_name(i), want);
            }
        }
        assert_eq!(reason_name(-1), "unspecified");
        assert_eq!(reason_name(1000), "unspecified");
    }
}
