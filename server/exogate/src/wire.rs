//! The wire form (`exogate.v1`) of the gate's and the serving core's types: conversions in one place, so the
//! core (`exogate_core`) stays free of the transport.

use std::collections::BTreeMap;

use exogate_core::routing::{Arm, Group, RoutingError, Shadow, check_groups};
use exogate_gate::gate::Reason;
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
