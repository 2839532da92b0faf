//! The wire form (`exogate.v1`) of the gate's and the serving core's types: conversions in one place, so the
//! core (`exogate_core`) stays free of the transport.

use std::collections::BTreeMap;

use exogate_control::{Command, LegCommand, Limit};
use exogate_core::routing::{Arm, Group, RoutingError, Shadow, check_groups};
use exogate_core::session::{
    Decision, End, EndKind, OpenError, OpenErrorKind, OpenRequest, ShadowResult, StreamCtx,
};
use exogate_gate::gate::Reason;
use exogate_gate::intake::Message;
use exogate_proto::v1 as pb;

/// The wire form of a gate reason.
pub fn reason_to_pb(r: Reason) -> pb::Reason {
    match r {
        Reason::InDistribution => pb::Reason::InDistribution,
        Reason::OutOfDistribution => pb::Reason::OutOfDistribution,
        Reason::WarmUp => pb::Reason::WarmUp,
        Reason::SensorFault => pb::Reason::SensorFault,
        Reason::InvalidInput => pb::Reason::InvalidInput,
        Reason::Deadline => pb::Reason::Deadline,
        Reason::ModelError => pb::Reason::ModelError,
        Reason::Draining => pb::Reason::Draining,
        Reason::Hold => pb::Reason::Hold,
        Reason::Overload => pb::Reason::Overload,
    }
}

/// The wire form of the groups.
pub fn groups_to_pb(groups: &BTreeMap<String, Group>) -> pb::Routing {
    pb::Routing {
        groups: groups
            .iter()
            .map(|(name, g)| pb::RouteGroup {
                name: name.clone(),
                primaries: g
                    .primaries
                    .iter()
                    .map(|a| pb::RouteArm {
                        model: a.model.clone(),
                        version: a.version,
                        weight: a.weight,
                    })
                    .collect(),
                shadows: g
                    .shadows
                    .iter()
                    .map(|s| pb::RouteShadow {
                        model: s.model.clone(),
                        version: s.version,
                        hop: s.hop,
                    })
                    .collect(),
            })
            .collect(),
    }
}

/// Groups from the wire form (duplicate names are refused).
pub fn groups_from_pb(r: &pb::Routing) -> Result<BTreeMap<String, Group>, RoutingError> {
    let mut out = BTreeMap::new();
    for g in &r.groups {
        let group = Group {
            primaries: g
                .primaries
                .iter()
                .map(|a| Arm {
                    model: a.model.clone(),
                    version: a.version,
                    weight: a.weight,
                })
                .collect(),
            shadows: g
                .shadows
                .iter()
                .map(|s| Shadow {
                    model: s.model.clone(),
                    version: s.version,
                    hop: s.hop,
                })
                .collect(),
        };
        if out.insert(g.name.clone(), group).is_some() {
            return Err(RoutingError::DuplicateGroup {
                group: g.name.clone(),
            });
        }
    }
    check_groups(&out)?;
    Ok(out)
}

/// The wire form of a session's decision, bound to the stream `ctx`.
pub fn decision_to_pb(ctx: &StreamCtx, d: Decision) -> pb::Decision {
    let g = d.gate;
    pb::Decision {
        seq: g.seq,
        device_id: ctx.device_id.clone(),
        model: ctx.model.clone(),
        version: d.version,
        score: g.score,
        filtered_score: g.filtered_score,
        threshold: g.threshold,
        p_ood: g.p_ood,
        assist: g.assist,
        torque_scale: g.torque_scale,
        reason: reason_to_pb(g.reason) as i32,
        server_latency_us: d.latency.as_micros() as u64,
        detail: g.detail,
        group: ctx.group.clone(),
        shadows: d.shadows.into_iter().map(shadow_to_pb).collect(),
        command: d.command.map(command_to_pb),
    }
}

/// The wire form of a torque command.
pub fn command_to_pb(c: Command) -> pb::TorqueCommand {
    let leg = |l: &LegCommand| pb::LegCommand {
        phase: l.phase,
        phase_spread: l.phase_spread,
        stride_hz: l.stride_hz,
        profile_torque_nm: l.profile_torque_nm,
        torque_nm: l.torque_nm,
        limit: limit_to_pb(l.limit) as i32,
    };
    pb::TorqueCommand {
        valid_until_seq: c.valid_until_seq,
        left: Some(leg(&c.left)),
        right: Some(leg(&c.right)),
        profile: c.profile.name,
        profile_version: c.profile.version,
        fading_from_version: c.profile.from_version,
        blend: c.profile.blend,
    }
}

pub fn limit_to_pb(l: Limit) -> pb::TorqueLimit {
    match l {
        Limit::None => pb::TorqueLimit::None,
        Limit::Disengaged => pb::TorqueLimit::Disengaged,
        Limit::NoPhase => pb::TorqueLimit::NoPhase,
        Limit::PhaseSpread => pb::TorqueLimit::PhaseSpread,
        Limit::StridePeriod => pb::TorqueLimit::StridePeriod,
        Limit::Backwards => pb::TorqueLimit::Backwards,
        Limit::ProfilePeak => pb::TorqueLimit::ProfilePeak,
        Limit::DeviceCap => pb::TorqueLimit::DeviceCap,
        Limit::ServerCap => pb::TorqueLimit::ServerCap,
        Limit::RiseRate => pb::TorqueLimit::RiseRate,
    }
}

/// The wire form of a shadow result.
pub fn shadow_to_pb(s: ShadowResult) -> pb::ShadowResult {
    pb::ShadowResult {
        model: s.model,
        version: s.version,
        seq: s.seq,
        score: s.score,
        filtered_score: s.filtered_score,
        p_ood: s.p_ood,
        threshold: s.threshold,
        would_assist: s.would_assist,
        reason: reason_to_pb(s.reason) as i32,
        latency_us: s.latency.as_micros() as u64,
        agrees_with_primary: s.agrees_with_primary,
    }
}

/// The status a refused `Open` is answered with.
pub fn open_error_status(e: &OpenError) -> tonic::Status {
    let text = e.to_string();
    match e.kind() {
        OpenErrorKind::Invalid => tonic::Status::invalid_argument(text),
        OpenErrorKind::Precondition => tonic::Status::failed_precondition(text),
        OpenErrorKind::NotFound => tonic::Status::not_found(text),
        OpenErrorKind::Unavailable => tonic::Status::unavailable(text),
        OpenErrorKind::PermissionDenied => tonic::Status::permission_denied(text),
    }
}

/// The status a session's own end is answered with (after its last decision).
pub fn end_status(end: &End) -> tonic::Status {
    let detail = end.detail.clone();
    match end.kind {
        EndKind::Unloaded => tonic::Status::failed_precondition(detail),
        EndKind::MoveFailed => tonic::Status::internal(detail),
        EndKind::Superseded => tonic::Status::aborted(detail),
        EndKind::Idle => tonic::Status::deadline_exceeded(detail),
    }
}

/// An `Open` from the wire, borrowed.
pub fn open_from_pb(open: &pb::Open) -> OpenRequest<'_> {
    OpenRequest {
        device_id: &open.device_id,
        model: &open.model,
        version: open.version,
        channels: &open.channels,
        sample_rate_hz: open.sample_rate_hz,
        hop: open.hop,
        profile: &open.profile,
    }
}

/// A stream request as the session's intake takes it, borrowed from the decoded message.
pub fn message_from_pb(req: &pb::StreamRequest) -> Message<'_> {
    match &req.msg {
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
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use exogate_core::routing::RoutingConfig;

    fn cfg(text: &str) -> RoutingConfig {
        toml::from_str(text).expect("parses")
    }

    #[test]
    fn wire_form_round_trips() {
        let c = cfg(r#"
[groups.gait]
primaries = [ { model = "x", version = 2, weight = 5 } ]
shadows = [ { model = "y", hop = 25 } ]
"#);
        let pb = groups_to_pb(&c.groups);
        assert_eq!(groups_from_pb(&pb).expect("valid"), c.groups);
    }
}
