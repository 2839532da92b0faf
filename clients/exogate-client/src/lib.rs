//! Client for the exogate gate server: one exoskeleton's gate stream, made safe for a control
//! loop.
//!
//! [`GateClient::spawn`] starts a background task that connects, opens the stream (`Open` with the
//! device id, model, version, channels, rate and hop), sends the samples the control loop pushes,
//! and publishes every decision. The control loop never waits on the network:
//!
//! ```no_run
//! # async fn demo(channels: Vec<String>) -> Result<(), exogate_client::ClientError> {
//! use exogate_client::{ClientConfig, GateClient};
//! let mut cfg = ClientConfig::new("http://127.0.0.1:50051", "exo-7", "ensemble-gait-phase", channels, 175.0);
//! cfg.hop = 35;
//! let client = GateClient::spawn(cfg)?;
//! let mut seq = 0u64;
//! # let sample = vec![0.0f32; 16];
//! loop {
//!     // every 1/175 s, in the control loop:
//!     let _ = client.push_samples(seq, &sample); // never blocks; a full queue drops and disengages
//!     seq += 1;
//!     let gate = client.current(); // lock-free
//!     let torque_scale = if gate.assist { gate.torque_scale } else { 0.0 };
//!     # let _ = torque_scale; break;
//! }
//! # Ok(()) }
//! ```
//!
//! Safety: [`GateClient::current`] assists only while the latest server decision assists and it is
//! fresh. It disengages by itself, with a local [`Reason`], when
//! - the decision for the window after the last decided one has not arrived `deadline` after that
//!   window's last sample was pushed (default deadline: one control period, `hop / rate`), or the
//!   last decision is older than one period plus the deadline ([`Reason::Watchdog`]);
//! - samples were dropped because the push queue was full ([`Reason::QueueFull`]);
//! - the stream is lost ([`Reason::Disconnected`]); the client then reconnects with exponential
//!   backoff and reopens the stream. Sequence numbers continue, so the server reports the gap as a
//!   sensor fault and warms up again before it assists;
//! - the server refuses the stream permanently (NOT_FOUND, FAILED_PRECONDITION, INVALID_ARGUMENT,
//!   UNAUTHENTICATED, PERMISSION_DENIED, ...: [`Reason::Refused`] and [`ClientError::Refused`]);
//!   that is not retried ([`is_permanent`]).
//!
//! The watchdog is evaluated inside `current()` from the samples' push times, so it holds even if
//! the client's task is starved.
//!
//! Several servers (a fleet of boxes): give the list with [`ClientConfig::fleet`] (or set
//! [`ClientConfig::endpoints`]). The device streams to its home box, picked by a stable
//! rendezvous hash of its device id over the list ([`rendezvous_order`]; the Python client
//! computes the same), so each device lands on the same box while that box is up and removing a
//! box moves only its devices. When the stream is lost (the box died, drained or answered
//! UNAVAILABLE), the client disengages ([`Reason::Disconnected`]) and at once opens a fresh
//! stream on the next box of its order; it backs off only once every box has failed in a row.
//! The fresh stream is disengaged ([`Reason::Connecting`]) until the new box's first decision,
//! and that box warms the stream up (a full filter, then the hold) before it assists: the
//! client never reports an assist the new box has not sent. A working stream is not moved back
//! when the home box returns (no fail-back: it would cost the wearer a second gap and warm-up);
//! the device goes home at its next reconnection, whose attempt order puts the box just lost
//! last. [`GateClient::route`] says which server the handle is on, the servers it used in order
//! and how often it failed over; [`Decision::server`] names each decision's server.
//!
//! ```no_run
//! # fn demo(channels: Vec<String>) -> exogate_client::ClientConfig {
//! use exogate_client::ClientConfig;
//! ClientConfig::fleet(
//!     [
//!         "http://exogate-0.exogate-headless.exogate.svc:50051",
//!         "http://exogate-1.exogate-headless.exogate.svc:50051",
//!     ],
//!     "exo-7",
//!     "ensemble-gait-phase",
//!     channels,
//!     175.0,
//! )
//! # }
//! ```
//!
//! TLS: set [`ClientConfig::tls`] (a [`ClientTls`] with the CA that signed the server's
//! certificate, and for mTLS this device's certificate and key) and use an `https://` endpoint.
//! A server started with `--tls-client-ca` refuses a stream whose device id the certificate does
//! not name (PERMISSION_DENIED: permanent, not retried).
//!
//! Per-device tokens: for a server started with `--device-tokens FILE`, set this device's token
//! with [`ClientConfig::device_token`]. It is sent as the metadata
//! [`DEVICE_TOKEN_METADATA_KEY`] (`x-exogate-device-token`) on every stream open, reconnections
//! included, and is never logged (`Debug` shows `<redacted>`). Without it the server refuses the
//! stream with UNAUTHENTICATED, with another device's token with PERMISSION_DENIED: both
//! permanent. Use it over TLS; in plaintext the token crosses the network in the clear.
//!
//! ```no_run
//! # fn demo(channels: Vec<String>) -> exogate_client::ClientConfig {
//! use exogate_client::ClientConfig;
//! let token = std::fs::read_to_string("/etc/exo/exo-7.token").unwrap_or_default();
//! ClientConfig::new("https://exogate:50051", "exo-7", "ensemble-gait-phase", channels, 175.0)
//!     .device_token(token.trim())
//! # }
//! ```

mod client;
mod config;
mod error;
mod fleet;
mod state;
mod worker;

pub use client::{Decisions, GateClient, Route};
pub use config::{Backoff, ClientConfig, ClientTls, DEVICE_TOKEN_METADATA_KEY};
pub use error::{ClientError, PushError, is_permanent};
pub use fleet::{endpoint_key, home_index, rendezvous_order, rendezvous_weight};
pub use state::{
    Connection, Decision, GateState, LegTorque, Reason, ShadowResult, Stats, TorqueCommand,
};
