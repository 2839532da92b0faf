//! The wire names of telemetry: the Zenoh key expressions of a server ([`Keys`], [`key_chunk`],
//! and the fleet-wide ones the dashboard's fleet view subscribes to), the snake-case reason names
//! ([`reason_name`], as in `exogate_decisions_total`), a decision's JSON form ([`decision_json`],
//! on Zenoh and on the dashboard, and back: [`decision_from_json`]) and the clock of every
//! `time_ms`. A leaf: nothing else of `telemetry` is used here.

use std::time::{SystemTime, UNIX_EPOCH};

use exogate_gate::Reason;
use exogate_proto::v1 as pb;
use serde_json::{Value, json};

/// One key-expression chunk naming `s` (a device id, a server id), injectively: two names never
/// share a chunk. Letters, digits and `-_.~:+,=!` stand for themselves; every other byte (`/`,
/// the wildcards `*`, `$`, `?`, `#`, `@` (a verbatim chunk in Zenoh when it leads), `%`
/// itself, spaces and each byte of a non-ASCII character) is `%XX`, its hex, as in a URL. The
/// empty name is `%`, which no other name gives.
pub fn key_chunk(s: &str) -> String {
    if s.is_empty() {
        return "%".into();
    }
    let mut out = String::with_capacity(s.len());
    for b in s.bytes() {
        if b.is_ascii_alphanumeric() || b"-_.~:+,=!".contains(&b) {
            out.push(char::from(b));
        } else {
            out.push_str(&format!("%{b:02X}"));
        }
    }
    out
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

/// Every box's decisions (the fleet view's subscription).
pub const FLEET_DECISIONS: &str = "exogate/*/decision/**";
/// Every box's stats (the fleet view's subscription).
pub const FLEET_STATS: &str = "exogate/*/stats";

/// The box (`<server_id>` chunk) of a key `exogate/<server_id>/...`.
pub fn key_server(key: &str) -> Option<&str> {
    key.strip_prefix("exogate/")?.split('/').next()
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
        "command": d.command.as_ref().map(command_json),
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

/// The snake-case name of a wire torque limit ([`exogate_control::Limit::as_str`]).
pub fn limit_name(l: i32) -> &'static str {
    exogate_control::Limit::ALL
        .into_iter()
        .find(|&g| crate::wire::limit_to_pb(g) as i32 == l)
        .map_or("unspecified", exogate_control::Limit::as_str)
}

fn limit_from_name(name: &str) -> i32 {
    exogate_control::Limit::ALL
        .into_iter()
        .find(|l| l.as_str() == name)
        .map_or(pb::TorqueLimit::Unspecified as i32, |l| {
            crate::wire::limit_to_pb(l) as i32
        })
}

/// A torque command as JSON (inside a decision's).
pub fn command_json(c: &pb::TorqueCommand) -> Value {
    let leg = |l: &Option<pb::LegCommand>| {
        l.as_ref().map(|l| {
            json!({
                "phase": l.phase.filter(|x| x.is_finite()),
                "phase_spread": l.phase_spread.filter(|x| x.is_finite()),
                "stride_hz": l.stride_hz.filter(|x| x.is_finite()),
                "profile_torque_nm": l.profile_torque_nm,
                "torque_nm": l.torque_nm,
                "limit": limit_name(l.limit),
            })
        })
    };
    json!({
        "valid_until_seq": c.valid_until_seq,
        "left": leg(&c.left),
        "right": leg(&c.right),
        "profile": c.profile,
        "profile_version": c.profile_version,
        "fading_from_version": c.fading_from_version,
        "blend": c.blend,
    })
}

fn command_from_json(v: &Value) -> Option<pb::TorqueCommand> {
    let leg = |l: &Value| -> Option<pb::LegCommand> {
        Some(pb::LegCommand {
            phase: l["phase"].as_f64(),
            phase_spread: l["phase_spread"].as_f64(),
            stride_hz: l["stride_hz"].as_f64(),
            profile_torque_nm: l["profile_torque_nm"].as_f64()?,
            torque_nm: l["torque_nm"].as_f64()?,
            limit: limit_from_name(l["limit"].as_str()?),
        })
    };
    Some(pb::TorqueCommand {
        valid_until_seq: v["valid_until_seq"].as_u64()?,
        left: Some(leg(&v["left"])?),
        right: Some(leg(&v["right"])?),
        profile: v["profile"].as_str()?.to_string(),
        profile_version: u32::try_from(v["profile_version"].as_u64()?).ok()?,
        fading_from_version: v["fading_from_version"]
            .as_u64()
            .and_then(|x| u32::try_from(x).ok()),
        blend: v["blend"].as_f64()?,
    })
}

/// The wire reason of a [`reason_name`] (`unspecified` for a name it does not know).
pub fn reason_from_name(name: &str) -> i32 {
    (0..64)
        .find(|&i| pb::Reason::try_from(i).is_ok() && reason_name(i) == name)
        .unwrap_or(pb::Reason::Unspecified as i32)
}

/// A decision from its [`decision_json`] form (what another box published); `None` when it is
/// not one.
pub fn decision_from_json(v: &Value) -> Option<pb::Decision> {
    let f = |k: &str| v[k].as_f64();
    let s = |k: &str| v[k].as_str().unwrap_or_default().to_string();
    let shadows = match v["shadows"].as_array() {
        Some(list) => list
            .iter()
            .map(shadow_from_json)
            .collect::<Option<Vec<_>>>()?,
        None => Vec::new(),
    };
    Some(pb::Decision {
        seq: v["seq"].as_u64()?,
        device_id: v["device"].as_str()?.to_string(),
        model: v["model"].as_str()?.to_string(),
        version: u32::try_from(v["version"].as_u64()?).ok()?,
        score: f("score"),
        filtered_score: f("filtered_score"),
        threshold: f("threshold")?,
        p_ood: f("p_ood"),
        assist: v["assist"].as_bool()?,
        torque_scale: f("torque_scale")?,
        reason: reason_from_name(v["reason"].as_str()?),
        server_latency_us: v["latency_us"].as_u64().unwrap_or(0),
        detail: s("detail"),
        group: s("group"),
        shadows,
        command: match &v["command"] {
            Value::Null => None,
            c => Some(command_from_json(c)?),
        },
    })
}

fn shadow_from_json(v: &Value) -> Option<pb::ShadowResult> {
    let f = |k: &str| v[k].as_f64();
    Some(pb::ShadowResult {
        model: v["model"].as_str()?.to_string(),
        version: u32::try_from(v["version"].as_u64()?).ok()?,
        seq: v["seq"].as_u64()?,
        score: f("score"),
        filtered_score: f("filtered_score"),
        p_ood: f("p_ood"),
        threshold: f("threshold")?,
        would_assist: v["would_assist"].as_bool()?,
        reason: reason_from_name(v["reason"].as_str()?),
        latency_us: v["latency_us"].as_u64().unwrap_or(0),
        agrees_with_primary: v["agrees_with_primary"].as_bool().unwrap_or(false),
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
        assert_eq!(key_chunk("a/b*c$d?e#f g"), "a%2Fb%2Ac%24d%3Fe%23f%20g");
        assert_eq!(key_chunk(""), "%");
        assert_eq!(key_chunk("@exo"), "%40exo");
        let k = Keys::new("lab 3");
        assert_eq!(
            k.decision("left/ankle"),
            "exogate/lab%203/decision/left%2Fankle"
        );
        for s in [k.decision("x"), k.stats(), k.event(), k.status()] {
            zenoh::key_expr::KeyExpr::try_from(s.clone()).expect("valid key expression");
        }
    }

    #[test]
    fn key_chunks_are_injective_and_every_device_key_matches_the_documented_expressions() {
        // Names that the old mapping (`/`, wildcards and spaces to `_`) gave one key, and ids
        // that begin with `@` (a verbatim chunk, which `**` does not match).
        let names = [
            "exo/1",
            "exo_1",
            "exo 1",
            "exo*1",
            "exo%2F1",
            "exo%1",
            "@exo",
            "%40exo",
            "",
            "%",
            "exo-\u{e9}",
            "exo-e\u{301}",
            "exo-\u{430}",
        ];
        let chunks: std::collections::HashSet<String> =
            names.iter().map(|n| key_chunk(n)).collect();
        assert_eq!(chunks.len(), names.len(), "{chunks:?}");
        let fleet = zenoh::key_expr::KeyExpr::try_from(FLEET_DECISIONS).expect("valid");
        let own = zenoh::key_expr::KeyExpr::try_from("exogate/lab/decision/**").expect("valid");
        for n in names.into_iter().chain(["a", "a b/c", "\u{1F9BF}"]) {
            let key = Keys::new("lab").decision(n);
            let k = zenoh::key_expr::KeyExpr::try_from(key.clone())
                .unwrap_or_else(|e| panic!("{n:?}: {key} is not a key expression: {e}"));
            assert!(fleet.intersects(&k) && own.intersects(&k), "{n:?}: {key}");
            assert_eq!(key_server(&key), Some("lab"));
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
        for i in 0..64 {
            if pb::Reason::try_from(i).is_ok() {
                assert_eq!(reason_from_name(reason_name(i)), i);
            }
        }
        assert_eq!(reason_from_name("no such reason"), 0);
    }

    #[test]
    fn a_decisions_json_reads_back_as_the_decision() {
        let d = pb::Decision {
            seq: 1774,
            device_id: "exo/right 2".into(),
            model: "ensemble-gait-phase".into(),
            version: 3,
            score: Some(0.031),
            filtered_score: None,
            threshold: 0.064,
            p_ood: Some(0.12),
            assist: true,
            torque_scale: 0.5,
            reason: crate::wire::reason_to_pb(Reason::ALL[0]) as i32,
            server_latency_us: 812,
            detail: "d".into(),
            group: "g".into(),
            shadows: vec![pb::ShadowResult {
                model: "ae-lof".into(),
                version: 1,
                seq: 1770,
                score: Some(1.02),
                filtered_score: Some(1.01),
                p_ood: None,
                threshold: 1.31,
                would_assist: false,
                reason: crate::wire::reason_to_pb(Reason::ALL[1]) as i32,
                latency_us: 2400,
                agrees_with_primary: false,
            }],
            command: Some(pb::TorqueCommand {
                valid_until_seq: 1775,
                left: Some(pb::LegCommand {
                    phase: Some(0.53),
                    phase_spread: Some(0.01),
                    stride_hz: Some(0.9),
                    profile_torque_nm: 28.0,
                    torque_nm: 14.0,
                    limit: pb::TorqueLimit::RiseRate as i32,
                }),
                right: Some(pb::LegCommand {
                    phase: None,
                    phase_spread: None,
                    stride_hz: None,
                    profile_torque_nm: 0.0,
                    torque_nm: 0.0,
                    limit: pb::TorqueLimit::NoPhase as i32,
                }),
                profile: "p-7".into(),
                profile_version: 2,
                fading_from_version: Some(1),
                blend: 0.25,
            }),
        };
        let back = decision_from_json(&decision_json(&d)).expect("a decision");
        assert_eq!(back, d);
        let mut plain = d.clone();
        plain.command = None;
        assert_eq!(decision_from_json(&decision_json(&plain)), Some(plain));
        // Through text, as on the bus.
        let text = decision_json(&d).to_string();
        let v: Value = serde_json::from_str(&text).expect("JSON");
        assert_eq!(decision_from_json(&v), Some(d));
        assert_eq!(decision_from_json(&json!({"kind": "stream_open"})), None);
        assert_eq!(key_server("exogate/lab%203/decision/x"), Some("lab%203"));
        assert_eq!(key_server("other/lab_3/stats"), None);
    }
}
