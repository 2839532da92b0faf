//! What the registry tells the rest of the server about model lifecycle changes: a typed event
//! and the sink it goes to. The telemetry worker is one sink (it publishes the events on the bus
//! and the dashboard); the registry knows only this trait, so the core has no telemetry in it.

use std::path::PathBuf;

use serde::Serialize;

/// A change of what the registry serves. Serialised (`kind` = the variant in snake case) it is
/// the JSON published on `exogate/<server_id>/event`.
#[derive(Debug, Clone, PartialEq, Serialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum LifecycleEvent {
    /// A version was validated and now serves; `why` names what loaded it (startup, admin, watch).
    ModelLoad {
        model: String,
        version: u32,
        architecture: String,
        why: String,
    },
    /// A bundle failed validation and does not serve.
    ModelRefused {
        model: String,
        version: u32,
        path: PathBuf,
        reason: String,
    },
    /// A version stopped serving (windows in flight finish on it).
    ModelUnload {
        model: String,
        version: u32,
        why: String,
    },
    /// The default version of a model changed (`from`/`to` 0: none loaded).
    ModelDefault { model: String, from: u32, to: u32 },
    /// The routing groups were replaced; their names.
    Routing { groups: Vec<String> },
}

/// Where lifecycle events go. Never blocks: a sink that cannot keep up drops and counts.
pub trait EventSink: Send + Sync + std::fmt::Debug {
    fn lifecycle(&self, event: LifecycleEvent);
}

#[cfg(test)]
mod tests {
    use super::*;
    use serde_json::json;

    #[test]
    fn events_serialise_as_the_published_json() {
        let ev = LifecycleEvent::ModelLoad {
            model: "gan".into(),
            version: 2,
            architecture: "gan".into(),
            why: "startup".into(),
        };
        assert_eq!(
            serde_json::to_value(&ev).expect("serialises"),
            json!({"kind": "model_load", "model": "gan", "version": 2, "architecture": "gan", "why": "startup"})
        );
        let ev = LifecycleEvent::Routing {
            groups: vec!["gait".into()],
        };
        assert_eq!(
            serde_json::to_value(&ev).expect("serialises"),
            json!({"kind": "routing", "groups": ["gait"]})
        );
        let ev = LifecycleEvent::ModelDefault {
            model: "m".into(),
            from: 1,
            to: 0,
        };
        assert_eq!(
            serde_json::to_value(&ev).expect("serialises"),
            json!({"kind": "model_default", "model": "m", "from": 1, "to": 0})
        );
    }
}
