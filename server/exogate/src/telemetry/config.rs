//! What telemetry is told at start: its configuration ([`TelemetryConfig`], the Zenoh session's
//! settings and the decision encoding) and the server's facts ([`ServerFacts`]) for the status
//! queryable and the events. A leaf: nothing else of `telemetry` is used here.

use std::net::SocketAddr;
use std::str::FromStr;
use std::sync::Arc;
use std::time::Duration;

use exogate_core::registry::Registry;

/// The default Zenoh configuration (peer mode, scouting off, listening on 127.0.0.1:7447), used
/// when no `--zenoh-config` is given. The same text as `deploy/zenoh/exogate.json5`.
pub const DEFAULT_ZENOH_CONFIG: &str = include_str!("../../../../deploy/zenoh/exogate.json5");

/// How decisions are encoded on `exogate/<server_id>/decision/<device_id>`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum DecisionEncoding {
    #[default]
    Json,
    /// The `exogate.v1.Decision` message, as on the gRPC stream.
    Protobuf,
}

impl FromStr for DecisionEncoding {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "json" => Ok(Self::Json),
            "protobuf" | "proto" => Ok(Self::Protobuf),
            other => Err(format!(
                "unknown decision encoding {other:?} (json or protobuf)"
            )),
        }
    }
}

#[derive(Debug, Clone)]
pub struct TelemetryConfig {
    /// The Zenoh session's configuration; `None` publishes nothing on Zenoh (the dashboard and
    /// `exogate_ood_ratio` still work).
    pub zenoh: Option<zenoh::Config>,
    /// Whether the server must not start when the session cannot open (an explicit
    /// `--zenoh-config`); otherwise it serves without Zenoh and logs an error.
    pub zenoh_required: bool,
    /// This server's name in the key expressions.
    pub server_id: String,
    /// Capacity of the telemetry queue (events).
    pub queue: usize,
    pub encoding: DecisionEncoding,
    /// Period of the stats samples and of `exogate_ood_ratio` updates.
    pub stats_period: Duration,
    /// Period of the dashboard pushes.
    pub push_period: Duration,
    /// The dashboard's fleet view (`--dashboard-fleet`): the session also subscribes to the
    /// other boxes' decisions and stats on the bus (`exogate/*/decision/**`, `exogate/*/stats`)
    /// and the dashboard shows every box's devices. Needs a Zenoh session.
    pub fleet: bool,
}

impl Default for TelemetryConfig {
    fn default() -> Self {
        Self {
            zenoh: None,
            zenoh_required: true,
            server_id: "exogate".into(),
            queue: 8192,
            encoding: DecisionEncoding::Json,
            stats_period: Duration::from_secs(1),
            push_period: Duration::from_millis(250),
            fleet: false,
        }
    }
}

/// Parses a Zenoh JSON5 configuration and turns multicast scouting off unless `allow_multicast`:
/// exogate never sends multicast unless told to.
pub fn zenoh_config(json5: &str, allow_multicast: bool) -> anyhow::Result<zenoh::Config> {
    let mut cfg = zenoh::Config::from_json5(json5)
        .map_err(|e| anyhow::anyhow!("invalid Zenoh configuration: {e}"))?;
    if !allow_multicast {
        cfg.insert_json5("scouting/multicast/enabled", "false")
            .map_err(|e| anyhow::anyhow!("{e}"))?;
    }
    Ok(cfg)
}

/// The facts for `status` and the events.
#[derive(Debug, Clone)]
pub struct ServerFacts {
    pub grpc_addr: SocketAddr,
    pub http_addr: SocketAddr,
    /// The live registry: `status` reports its current models.
    pub registry: Arc<Registry>,
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_default_config_never_multicasts() {
        let cfg = zenoh_config(DEFAULT_ZENOH_CONFIG, false).expect("valid default");
        assert_eq!(
            cfg.get_json("scouting/multicast/enabled").expect("key"),
            "false"
        );
        assert_eq!(
            cfg.get_json("scouting/gossip/enabled").expect("key"),
            "false"
        );
        assert!(
            cfg.get_json("listen/endpoints")
                .expect("key")
                .contains("tcp/127.0.0.1:7447")
        );
        // Even a config asking for multicast gets it turned off unless allowed.
        let cfg = zenoh_config("{scouting: {multicast: {enabled: true}}}", false).expect("valid");
        assert_eq!(
            cfg.get_json("scouting/multicast/enabled").expect("key"),
            "false"
        );
    }
}
