//! exogate: the uncertainty gate server for exoskeleton fleets, the transports around the
//! serving core.
//!
//! The binary (`src/main.rs`: `serve`, `eval`) is a thin shell over this library so integration
//! tests can start the real server in-process on ephemeral loopback ports.
//!
//! # The crates, by role (dependencies point down)
//! | crate | path | role |
//! |---|---|---|
//! | `exogate` (this one) | `server/exogate` | transports: gRPC streams and admin, HTTP, dashboard, Zenoh telemetry, TLS; `eval` |
//! | `exogate_core` | `server/core` | the serving core: registry, routing, batcher, metrics (no transport) |
//! | `exogate_ort` | `server/ort` | ONNX Runtime as a [`Backend`](exogate_gate::infer::Backend) |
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
//! | [`grpc`] | `exogate.v1.Gate`: one stream task per stream, the unary `Score` | `auth`, `telemetry`, `tls`, `device_tokens`, `drive` |
//! | [`drive`] | a stream's work driven by its response body (no task or channel of its own) (leaf) | |
//! | [`admin`] | `exogate.v1.Models` and `/v1/` over HTTP: model lifecycle, routing | `auth`, `http_state`, `wire` |
//! | [`http`] | the HTTP router: probes, `/metrics`, `/v1/`, the dashboard | `http_state`, `admin`, `dashboard` |
//! | [`dashboard`] | the built-in live page and its event feed | `http_state`, `telemetry` |
//! | [`telemetry`] | decisions, stats and events on Zenoh, and the dashboard's feed (and, with `--dashboard-fleet`, the other boxes') | `wire` |
//! | [`http_state`] | what every HTTP handler shares | `auth`, `telemetry` |
//! | [`auth`] | the admin bearer token (leaf) | |
//! | [`wire`] | conversions between core types and `exogate.v1` (leaf) | |
//! | [`tls`], [`device_tokens`] | TLS/mTLS identities; per-device tokens | |
//! | [`eval`] | offline evaluation on a labelled dataset (the gate library only) | |
//!
//! # Life of a frame
//! A `Frames` message of one device, from the socket to its decision (the stream's work runs in
//! hyper's task for the HTTP/2 stream, polled through its response body; one thread hop to the
//! model's inference thread and back):
//!
//! | # | where | what happens |
//! |---|---|---|
//! | 1 | hyper / tonic (runtime worker) | the HTTP/2 DATA frame is decoded into a `StreamRequest` |
//! | 2 | `grpc.rs` `StreamTask::serve` | the stream's only loop takes it from its inbound stream (`Outbox::poll_input`); the decision's deadline counts from the wake that brought it (`Outbox::arrival`, `drive.rs`), not from when the loop ran |
//! | 3 | `grpc.rs` `StreamTask::on_message` → `gate/src/intake.rs` `Intake::admit` | sequence, size and real-time budget checked; a refusal is a disengaging step, never queued |
//! | 4 | `gate/src/pipeline.rs` `StreamGate::push_frames` | samples into the window buffer (`gate/src/window.rs`), input checks, standardisation; out come steps: an incremental advance, a whole window, or a problem |
//! | 5 | `grpc.rs` `submit_step` → `core/src/batcher.rs` `Batcher::submit_advance` / `submit` | the step goes on the model's bounded queue with its deadline (a full queue answers `overload` at once); the shadows' gates take the same samples (step 4 for each) |
//! | 6 | `core/src/batcher.rs` inference thread | the step runs batched with other streams': the native incremental TCN (`gate/src/tcn.rs`) or ONNX Runtime (`ort/src/lib.rs`) and the score head (`gate/src/score.rs`, `gate/src/lof.rs`); the score returns on the step's reply channel |
//! | 7 | `grpc.rs` `StreamTask::on_result` → `gate/src/pipeline.rs` `StreamGate::resolve` | a result past its deadline becomes a `deadline` decision; otherwise the median filter, threshold, calibration and hold-and-ramp gate (`gate/src/gate.rs`) decide |
//! | 8 | `grpc.rs` `StreamCtx::decision` → `telemetry/` | the `Decision` message, with shadow results that are ready riding along; a copy to telemetry (`try_send`, never blocking) |
//! | 9 | the stream's bounded outbox (`drive.rs`) → tonic / hyper | handed to the response body in the same task, encoded and written to the socket |
//!
//! Model changes reach the stream at step 2 (the registry's watch channel), and act at a window
//! boundary (`StreamTask::on_registry_change`); see [`grpc`] for the rules.

pub mod admin;
pub mod auth;
pub mod dashboard;
pub mod device_tokens;
pub mod drive;
pub mod eval;
pub mod grpc;
pub mod http;
pub mod http_state;
pub mod server;
pub mod telemetry;
pub mod tls;
pub mod wire;

pub use server::{RunningServer, ServerConfig};
