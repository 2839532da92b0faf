//! exogate: the uncertainty gate server for exoskeleton fleets, the transports around the
//! serving core.
//!
//! The binary (`src/main.rs`: `serve`, `eval`) is a thin shell over this library so integration
//! tests can start the real server in-process on ephemeral loopback ports.
//!
//! # The crates, by role (dependencies point down; `exogate_core` and `exogate_ort` sit side by side,
//! both on `exogate_gate`: the core reaches ONNX Runtime only through the factory this crate gives it)
//! | crate | path | role |
//! |---|---|---|
//! | `exogate` (this one) | `server/exogate` | transports: gRPC streams and admin, HTTP, dashboard, Zenoh telemetry, TLS (the binary's `eval` is `exogate_eval`, which this library does not use) |
//! | `exogate_eval` | `server/eval` | offline evaluation: every model over a labelled dataset, each trial through a session |
//! | `exogate_core` | `server/core` | the serving core: registry, routing, batcher, the stream session, the controllers, metrics (no transport, no runtime) |
//! | `exogate_control` | `server/control` | the base controller: the phase model, torque profiles, the limited, gated command |
//! | `exogate_ort` | `server/ort` | ONNX Runtime as a [`Backend`](exogate_gate::infer::Backend) and a [`BackendFactory`](exogate_gate::bundle::BackendFactory) (`OrtBackends`) |
//! | `exogate_gate` | `server/gate` | the gate itself: windows, checks, heads, filter, calibration, decisions |
//! | `exogate_proto` | `proto` | the wire API `exogate.v1` |
//!
//! The demo and the benchmark (`exogate-lab`, `clients/lab`), the fleet simulator and the clients
//! drive a server from outside; this crate links none of them.
//!
//! # Modules
//! | module | what | imports (within the crate) |
//! |---|---|---|
//! | [`server`] | start-up, listeners, drain: wires everything below | all |
//! | [`grpc`] | `exogate.v1.Gate` over a [`Session`](exogate_core::session::Session) per stream (its loop in `grpc/stream.rs`), the unary `Score` (`grpc/score.rs`) | `auth`, `telemetry`, `tls`, `device_tokens`, `drive`, `wire` |
//! | [`drive`] | a stream's work driven by its response body (no task or channel of its own) (leaf) | |
//! | [`admin`] | `exogate.v1.Models` and `/v1/` over HTTP: model lifecycle, routing | `auth`, `http_state`, `wire` |
//! | [`profiles`] | `/v1/profiles`: the torque profiles listed and published | `admin`, `http_state` |
//! | [`http`] | the HTTP router: probes, `/metrics`, `/v1/`, the dashboard | `http_state`, `admin`, `profiles`, `dashboard` |
//! | [`dashboard`] | the built-in live page and its event feed | `http_state`, `telemetry` |
//! | [`telemetry`] | decisions, stats and events on Zenoh, and the dashboard's feed (and, with `--dashboard-fleet`, the other boxes') | `wire` |
//! | [`http_state`] | what every HTTP handler shares | `auth`, `telemetry` |
//! | [`auth`] | the admin bearer token (leaf) | |
//! | [`logs`] | refusal log lines, at most one a second of each kind (leaf) | |
//! | [`incoming`] | the listeners' accept loop: connections per peer and in all, accept backoff | `logs` |
//! | [`wire`] | conversions between core types and `exogate.v1` (leaf) | |
//! | [`tls`], [`device_tokens`] | TLS/mTLS identities; per-device tokens | |
//!
//! # Life of a frame
//! A stream's whole life between a decoded message and its decision is its session,
//! [`exogate_core::session`], whose module docs hold the life of a frame step by step. This crate
//! does what is left at either end: tonic decodes the `StreamRequest` and [`grpc`] hands it to the
//! session (as an `intake::Message` borrowed from the decoded buffer, stamped with the wake that
//! brought it in, [`drive`]); the session's decisions come back as [`exogate_core::session::Output`],
//! which [`wire`] maps onto `exogate.v1.Decision`, copied to [`telemetry`] (`try_send`, never
//! blocking) and put in the stream's bounded outbox, handed to the response body in the same task.
//! Model changes reach the session at the top of the stream's loop (`Session::follow`).

pub mod admin;
pub mod auth;
pub mod dashboard;
pub mod device_tokens;
pub mod drive;
pub mod grpc;
pub mod http;
pub mod http_state;
pub mod incoming;
pub mod logs;
pub mod profiles;
pub mod server;
pub mod telemetry;
pub mod tls;
pub mod wire;

pub use server::{RunningServer, ServerConfig};
