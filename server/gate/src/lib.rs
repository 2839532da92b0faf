//! The exogate gate as a transport-free library.
//!
//! Everything between "samples arrive" and "decision leaves" lives here, so the server, the fleet
//! simulator and the evaluation tools share one implementation.

pub mod lof;
pub mod median;
pub mod metrics;

pub mod bundle;
pub mod gate;
pub mod infer;
pub mod intake;
pub mod manifest;
pub mod pipeline;
pub mod score;
pub mod stats;
pub mod sync;
pub mod tcn;
pub mod window;

pub use bundle::{BundleError, GateModel};
pub use gate::{GateConfig, GateDecision, GateOverrides, Reason};
pub use pipeline::{ScoreFailure, Step, StreamGate};
