//! The inference seam: one small synchronous trait. ONNX Runtime (crate `exogate-ort`) is the
//! implementation the server uses; batching and threading live in front of it.

/// One named output tensor of a batch, row-major, batch axis first.
#[derive(Debug, Clone, PartialEq)]
pub struct Tensor {
    pub name: String,
    pub shape: Vec<usize>,
    pub data: Vec<f32>,
}

/// Input/output description of a loaded network (batch axis reported as `None` when dynamic).
#[derive(Debug, Clone, PartialEq)]
pub struct IoSpec {
    pub inputs: Vec<(String, Vec<Option<usize>>)>,
    pub outputs: Vec<(String, Vec<Option<usize>>)>,
}

#[derive(Debug, thiserror::Error)]
pub enum InferError {
    #[error("inference failed: {0}")]
    Run(String),
    /// The backend's own error (e.g. ONNX Runtime's), kept as the source.
    #[error("inference failed: {0}")]
    Backend(#[source] Box<dyn std::error::Error + Send + Sync>),
    #[error("output {name:?} has shape {got:?}, expected {expected:?}")]
    Shape {
        name: String,
        got: Vec<usize>,
        expected: Vec<usize>,
    },
    #[error("the network has no output named {0:?}")]
    MissingOutput(String),
}

/// A network that maps a batch of standardised windows `[batch, channels, samples]` to its outputs.
pub trait Backend: Send {
    /// `input.len() == batch * channels * samples`.
    fn run(&mut self, input: &[f32], batch: usize) -> Result<Vec<Tensor>, InferError>;
    fn io(&self) -> &IoSpec;
}
