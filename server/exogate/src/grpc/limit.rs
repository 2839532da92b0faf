//! `Gate/Stream`'s own route: its message size limit and its lenient codec
//! ([`super::lenient`]); every other `Gate` method goes to the generated server.
//!
//! A message size limit for `Gate/Stream` alone. tonic sets one decoding limit per service, and
//! `Gate/Score` carries thousands of windows in a message; a stream's message needs at most a
//! burst of samples. Under one limit, every stream could declare a 4 MiB message and send all but
//! its last byte: tonic buffers each partial message until it is whole, and 256 such streams held
//! a gigabyte. This layer reads the gRPC length prefix of every message of a `Stream` request as
//! its bytes arrive and fails the request body the moment a prefix declares more than the limit:
//! the stream's loop then sends its disengaging last word and `OUT_OF_RANGE`, and nothing of the
//! message is buffered. The route's own tonic decoder is given the same limit and would refuse
//! the same prefix; this layer comes first, and its refusal says what the limit is for.

use std::convert::Infallible;
use std::pin::Pin;
use std::sync::Arc;
use std::task::{Context, Poll};

use bytes::{Buf, Bytes};
use exogate_proto::v1 as pb;
use http_body::{Body, Frame, SizeHint};
use tonic::body::Body as TonicBody;
use tonic::codegen::BoxFuture;
use tonic::server::NamedService;

use super::lenient::{Incoming, LenientCodec};
use super::{DecisionStream, GateService, Inbound};

/// The path of the stream method.
pub const STREAM_PATH: &str = "/exogate.v1.Gate/Stream";

/// The limit a new stream gets, in bytes (read when the stream starts: the loaded models decide).
pub type LimitFn = Arc<dyn Fn() -> usize + Send + Sync>;

/// The `Gate` service: `Stream` with its message limit and lenient codec, the rest generated.
#[derive(Clone)]
pub struct GateRoutes {
    inner: pb::gate_server::GateServer<GateService>,
    gate: GateService,
    limit: LimitFn,
    max_encoding: usize,
}

impl std::fmt::Debug for GateRoutes {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("GateRoutes")
            .field("stream_limit", &(self.limit)())
            .finish_non_exhaustive()
    }
}

impl GateRoutes {
    /// `gate`'s routes; the generated server takes `max_message_bytes` (`Score`), a stream
    /// `limit()` per message.
    pub fn new(gate: GateService, max_message_bytes: usize, limit: LimitFn) -> Self {
        let inner = pb::gate_server::GateServer::new(gate.clone())
            .max_decoding_message_size(max_message_bytes)
            .max_encoding_message_size(max_message_bytes);
        Self {
            inner,
            gate,
            limit,
            max_encoding: max_message_bytes,
        }
    }
}

impl NamedService for GateRoutes {
    const NAME: &'static str = <pb::gate_server::GateServer<GateService> as NamedService>::NAME;
}

impl tower_service::Service<http::Request<TonicBody>> for GateRoutes {
    type Response = http::Response<TonicBody>;
    type Error = Infallible;
    type Future = BoxFuture<Self::Response, Infallible>;

    fn poll_ready(&mut self, cx: &mut Context<'_>) -> Poll<Result<(), Self::Error>> {
        tower_service::Service::<http::Request<TonicBody>>::poll_ready(&mut self.inner, cx)
    }

    fn call(&mut self, req: http::Request<TonicBody>) -> Self::Future {
        if req.uri().path() != STREAM_PATH {
            return tower_service::Service::<http::Request<TonicBody>>::call(&mut self.inner, req);
        }
        let limit = (self.limit)();
        let req = req.map(|b| TonicBody::new(Limited::new(b, limit)));
        let gate = self.gate.clone();
        let max_encoding = self.max_encoding;
        Box::pin(async move {
            let mut grpc = tonic::server::Grpc::new(LenientCodec)
                .apply_max_message_size_config(Some(limit), Some(max_encoding));
            Ok(grpc.streaming(LenientStream(gate), req).await)
        })
    }
}

/// `Gate/Stream` over [`LenientCodec`].
struct LenientStream(GateService);

impl tonic::server::StreamingService<Incoming> for LenientStream {
    type Response = pb::Decision;
    type ResponseStream = DecisionStream;
    type Future = BoxFuture<tonic::Response<DecisionStream>, tonic::Status>;

    fn call(&mut self, request: tonic::Request<tonic::Streaming<Incoming>>) -> Self::Future {
        let gate = self.0.clone();
        Box::pin(async move {
            let request = request.map(|s| Box::pin(s) as Inbound);
            gate.open_and_drive(request).await
        })
    }
}

/// Where the body is in its gRPC framing.
#[derive(Debug, Clone, Copy)]
enum At {
    /// This many bytes of the 5-byte prefix read so far, and the length bytes among them.
    Prefix { read: usize, len: [u8; 4] },
    /// This many bytes of the message left.
    Message(u64),
}

/// A request body that fails once a message prefix declares more than `limit` bytes.
struct Limited<B> {
    inner: B,
    limit: usize,
    at: At,
    failed: bool,
}

impl<B> Limited<B> {
    fn new(inner: B, limit: usize) -> Self {
        Self {
            inner,
            limit,
            at: At::Prefix {
                read: 0,
                len: [0; 4],
            },
            failed: false,
        }
    }

    /// Walks `data` through the framing; `Err` with the declared length past the limit.
    fn check(&mut self, mut data: &[u8]) -> Result<(), u64> {
        while !data.is_empty() {
            match &mut self.at {
                At::Prefix { read, len } => {
                    // Byte 0 is the compressed flag; bytes 1..5 the big-endian length.
                    if *read > 0 {
                        len[*read - 1] = data[0];
                    }
                    *read += 1;
                    data = &data[1..];
                    if *read == 5 {
                        let n = u64::from(u32::from_be_bytes(*len));
                        if n > self.limit as u64 {
                            return Err(n);
                        }
                        self.at = if n == 0 {
                            At::Prefix {
                                read: 0,
                                len: [0; 4],
                            }
                        } else {
                            At::Message(n)
                        };
                    }
                }
                At::Message(left) => {
                    let take = (*left).min(data.len() as u64);
                    *left -= take;
                    data = &data[take as usize..];
                    if *left == 0 {
                        self.at = At::Prefix {
                            read: 0,
                            len: [0; 4],
                        };
                    }
                }
            }
        }
        Ok(())
    }
}

impl<B> Body for Limited<B>
where
    B: Body<Data = Bytes, Error = tonic::Status> + Unpin,
{
    type Data = Bytes;
    type Error = tonic::Status;

    fn poll_frame(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
    ) -> Poll<Option<Result<Frame<Bytes>, Self::Error>>> {
        if self.failed {
            return Poll::Ready(None);
        }
        let polled = Pin::new(&mut self.inner).poll_frame(cx);
        if let Poll::Ready(Some(Ok(frame))) = &polled
            && let Some(data) = frame.data_ref()
            && let Err(n) = self.check(data.chunk())
        {
            self.failed = true;
            let limit = self.limit;
            return Poll::Ready(Some(Err(tonic::Status::out_of_range(format!(
                "message too large: a Stream message of {n} bytes, at most {limit} are allowed \
                 here (a window and a burst of samples of the loaded models): send smaller frames"
            )))));
        }
        polled
    }

    fn is_end_stream(&self) -> bool {
        self.failed || self.inner.is_end_stream()
    }

    fn size_hint(&self) -> SizeHint {
        self.inner.size_hint()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn prefix(n: u32) -> Vec<u8> {
        let mut v = vec![0u8];
        v.extend_from_slice(&n.to_be_bytes());
        v
    }

    #[test]
    fn the_framing_is_followed_across_any_split_and_a_long_prefix_fails() {
        let mut wire = prefix(3);
        wire.extend_from_slice(b"abc");
        wire.extend(prefix(0));
        wire.extend(prefix(10));
        wire.extend_from_slice(&[7u8; 10]);
        wire.extend(prefix(11));
        for split in 1..wire.len() {
            let mut l = Limited::new((), 10);
            let r = wire.chunks(split).try_for_each(|c| l.check(c));
            assert_eq!(r, Err(11), "split {split}");
        }
        let mut l = Limited::new((), 10);
        assert_eq!(l.check(&wire[..wire.len() - 5]), Ok(()));
        assert_eq!(l.check(&prefix(u32::MAX)), Err(u64::from(u32::MAX)));
    }
}
