//! exogate: the uncertainty gate server for exoskeleton fleets.
//!
//! The binary (`src/main.rs`) is a thin shell over this library so integration tests can start
//! the real server in-process on ephemeral loopback ports.

pub mod admin;
pub mod batcher;
pub mod bench;
pub mod dashboard;
pub mod demo;
pub mod device_tokens;
pub mod eval;
pub mod grpc;
pub mod http;
pub mod metrics;
pub mod niceness;
pub mod registry;
pub mod routing;
pub mod server;
pub mod telemetry;
pub mod tls;

pub use server::{RunningServer, ServerConfig};
