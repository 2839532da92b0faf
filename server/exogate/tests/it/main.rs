//! The server's integration tests, one binary (one link of tonic, zenoh and ONNX Runtime): each
//! module is one area, against the real server in-process on loopback (`exogate_testkit`), the
//! real bundles and real ONNX Runtime; `binary` runs the built `exogate` executable.
//!
//! `cargo test -p exogate --test it <module>::` runs one area.

mod binary;
mod controller;
mod equivalence;
mod fleet_view;
mod hardening;
mod hostile;
mod incremental;
mod lifecycle;
mod multibox;
mod observability;
mod registry;
mod routing;
mod safety;
mod server;
mod tls;
