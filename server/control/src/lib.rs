//! exogate's base controller, beside the gate: a gait-phase estimate becomes an ankle torque
//! through the user's profile, and the gate's decision switches it off.
//!
//! | module | what |
//! |---|---|
//! | [`phase`] | the phase model (its bundle, verified on load) and one stream's [`phase::PhaseTracker`] |
//! | [`profile`] | torque profiles: the file, its validation, the curve, a directory of them |
//! | [`command`] | one stream's [`command::Controller`]: the command of each decision under one safety policy |
//!
//! Transport-free and clock-free like the gate: samples and decisions in, commands out; the
//! session (`exogate-core`) runs one controller per stream that opened a profile, the same
//! whatever model gates the stream.

pub mod command;
pub mod phase;
pub mod profile;

pub use command::{Command, Controller, ControllerConfig, LegCommand, Limit, ProfileUse};
pub use phase::{PhaseModel, PhaseModelError, PhaseTracker};
pub use profile::{Leg, ProfileError, ProfileSet, TorqueProfile};

#[cfg(test)]
mod testutil;
