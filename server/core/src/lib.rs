//! exogate's serving core: what the server does between a decoded window and its score, with no
//! transport in it (no tonic, axum or zenoh: everything here is tested without a network).
//!
//! | module | what it holds | may import |
//! |---|---|---|
//! | [`routing`] | the routing config: groups of primaries and shadows, version policies, the sticky device hash | (leaf) |
//! | [`metrics`] | every Prometheus metric of the server: names, help texts, buckets | (leaf) |
//! | [`events`] | the typed lifecycle event and the sink trait the registry reports to | (leaf) |
//! | [`niceness`] | thread priority for background (shadow) inference | (leaf) |
//! | [`batcher`] | one model version's inference thread: the cross-stream batch in front of a [`Backend`](exogate_gate::infer::Backend) | `metrics`, `niceness` |
//! | [`replies`] | a stream's steps in flight, answered in submission order | `batcher` |
//! | [`registry`] | the model repository: validated bundles, immutable snapshots swapped on change, resolution of a stream's model | all of the above |
//! | [`session`] | one stream's session: intake, gates, steps in flight, deadlines, following the registry; decisions and events out | all of the above |
//!
//! The scoring itself (windows, input checks, heads, filter, calibration, decisions) is the gate
//! library, `exogate_gate`. The core opens inference backends only through the
//! [`BackendFactory`](exogate_gate::bundle::BackendFactory) it is given (the server gives it ONNX
//! Runtime's, `exogate_ort::OrtBackends`): it links no runtime. The transports
//! (gRPC streams, HTTP, admin, telemetry) are the `exogate` crate, which depends on this one and
//! never the other way.

pub mod batcher;
pub mod controllers;
pub mod events;
pub mod metrics;
pub mod niceness;
pub mod registry;
pub mod replies;
pub mod routing;
pub mod session;
