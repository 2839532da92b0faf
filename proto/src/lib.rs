//! The exogate gRPC API (`exogate.v1`), generated at build time from `proto/exogate/v1/gate.proto`.

#![allow(missing_debug_implementations, clippy::unwrap_used)]

/// Package `exogate.v1`.
pub mod v1 {
    tonic::include_proto!("exogate.v1");

    /// Encoded `FileDescriptorSet` of the API, for gRPC server reflection.
    pub const FILE_DESCRIPTOR_SET: &[u8] =
        include_bytes!(concat!(env!("OUT_DIR"), "/exogate_v1_descriptor.bin"));
}
