//! The exogate gate as a transport-free library.
//!
//! Everything between "samples arrive" and "decision leaves" lives here, so the server, the fleet
//! simulator and the evaluation tools share one implementation.

pub mod lof;
pub mod median;
pub mod metrics;
