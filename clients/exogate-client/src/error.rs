//! Errors of the client: permanent ones end it, the rest are retried.

use tonic::Code;

/// Why the client stopped (or could not start).
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum ClientError {
    /// The configuration cannot work (empty device id, bad endpoint, ...).
    #[error("invalid client configuration: {0}")]
    Config(String),
    /// The server refused the stream for a reason retrying cannot fix (unknown model or version,
    /// channel layout or rate that does not match the model, bad `Open`; a device id its client
    /// certificate does not name; a missing device token (UNAUTHENTICATED) or one that is not
    /// this device's (PERMISSION_DENIED)). Not retried.
    #[error(
        "the server refused the gate stream for model {model:?} v{version} ({code:?}): {message}"
    )]
    Refused {
        code: Code,
        message: String,
        model: String,
        version: u32,
    },
    /// `Backoff::max_retries` consecutive attempts failed.
    #[error("gave up after {attempts} failed connection attempts; last error: {last}")]
    GaveUp { attempts: u32, last: String },
    /// The client was closed (or all its handles dropped).
    #[error("the client is closed")]
    Closed,
}

/// Why a push was not queued. The control loop never waits: a refused push returns at once.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum PushError {
    /// The queue is full: the samples were dropped (counted) and the gate disengages until the
    /// server has answered past them.
    #[error("push queue full: samples dropped, gate disengaged")]
    QueueFull,
    /// The sample buffer is not a whole number of samples.
    #[error("{values} values is not a positive multiple of {channels} channels")]
    BadLength { values: usize, channels: usize },
    /// The client has stopped.
    #[error("the client is closed")]
    Closed,
}

/// Whether a status refusing the stream is permanent: retrying with the same `Open` cannot
/// succeed. NOT_FOUND, FAILED_PRECONDITION and INVALID_ARGUMENT come from the server's checks of
/// `Open`; UNIMPLEMENTED, UNAUTHENTICATED and PERMISSION_DENIED mean a server that will not take
/// this API from this client. Everything else (UNAVAILABLE, DEADLINE_EXCEEDED, RESOURCE_EXHAUSTED,
/// UNKNOWN, INTERNAL, ...) is retried.
pub fn is_permanent(code: Code) -> bool {
    matches!(
        code,
        Code::NotFound
            | Code::FailedPrecondition
            | Code::InvalidArgument
            | Code::Unimplemented
            | Code::Unauthenticated
            | Code::PermissionDenied
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn open_errors_are_permanent_transport_errors_are_not() {
        for c in [
            Code::NotFound,
            Code::FailedPrecondition,
            Code::InvalidArgument,
            Code::Unimplemented,
            // A missing device token, or another device's (and mTLS's wrong certificate).
            Code::Unauthenticated,
            Code::PermissionDenied,
        ] {
            assert!(is_permanent(c), "{c:?}");
        }
        for c in [
            Code::Unavailable,
            Code::DeadlineExceeded,
            Code::ResourceExhausted,
            Code::Unknown,
            Code::Internal,
            Code::Cancelled,
            Code::Aborted,
            // Another stream holds the device id; it is taken over once that one is silent.
            Code::AlreadyExists,
        ] {
            assert!(!is_permanent(c), "{c:?}");
        }
    }
}
