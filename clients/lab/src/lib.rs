//! exogate-lab: the demo and the benchmark, which drive an exogate server as its users do (the
//! demo through the client library and the fleet simulator, the benchmark against `exogate serve`
//! child processes). Kept out of the serving binary: `exogate` links neither the simulator nor
//! the client.
//!
//! - [`demo`]: the server in-process on the bundled models and a simulated fleet on the outdoor
//!   course, live in the terminal, the fleet report at the end;
//! - [`bench`]: the in-process ceiling (ONNX Runtime, the incremental step kernels) and the server
//!   under fleet load, with the Python peer beside it;
//! - [`floor`]: the transport floor, a server that answers without a model, under the same load.

pub mod bench;
pub mod demo;
pub mod floor;
