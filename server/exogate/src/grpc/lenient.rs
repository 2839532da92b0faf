//! `Gate/Stream`'s own codec: a message whose bytes are framed (its gRPC length prefix arrived
//! and so did that many bytes) but are not a `StreamRequest` is handed to the stream as
//! [`Incoming::Undecodable`] instead of failing the stream. The session answers it with a
//! disengaging decision that says why, and the stream goes on, as the proto promises for every
//! bad message. (tonic's prost codec fails the whole stream on one undecodable message.) Only
//! what cannot be framed (a message over the stream's limit, a broken connection) ends it.

use bytes::Buf;
use exogate_proto::v1 as pb;
use prost::Message as _;
use tonic::Status;
use tonic::codec::{Codec, DecodeBuf, Decoder};

/// A `Gate/Stream` request message as decoded.
#[derive(Debug, Clone, PartialEq)]
pub enum Incoming {
    Message(pb::StreamRequest),
    /// Framed bytes that are not a `StreamRequest`: why.
    Undecodable(String),
}

/// Decisions out as prost encodes them; requests in as [`Incoming`].
#[derive(Debug, Default, Clone, Copy)]
pub struct LenientCodec;

impl Codec for LenientCodec {
    type Encode = pb::Decision;
    type Decode = Incoming;
    type Encoder = tonic_prost::ProstEncoder<pb::Decision>;
    type Decoder = LenientDecoder;

    fn encoder(&mut self) -> Self::Encoder {
        tonic_prost::ProstEncoder::default()
    }

    fn decoder(&mut self) -> Self::Decoder {
        LenientDecoder
    }
}

#[derive(Debug, Default, Clone, Copy)]
pub struct LenientDecoder;

impl Decoder for LenientDecoder {
    type Item = Incoming;
    type Error = Status;

    fn decode(&mut self, buf: &mut DecodeBuf<'_>) -> Result<Option<Incoming>, Status> {
        Ok(Some(decode(buf)))
    }
}

/// One framed message: a `StreamRequest`, or why not. All of its bytes are consumed either way,
/// so the next message starts where it should.
fn decode(buf: &mut impl Buf) -> Incoming {
    let len = buf.remaining();
    match pb::StreamRequest::decode(&mut *buf) {
        Ok(m) => Incoming::Message(m),
        Err(e) => {
            let left = buf.remaining();
            buf.advance(left);
            Incoming::Undecodable(format!(
                "a message of {len} bytes is not a StreamRequest ({e}); it is dropped"
            ))
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_good_message_decodes_and_a_bad_one_is_consumed_whole() {
        let good = pb::StreamRequest {
            msg: Some(pb::stream_request::Msg::Frames(pb::Frames {
                seq: 7,
                samples: vec![0.5; 16],
            })),
        };
        let bytes = good.encode_to_vec();
        assert_eq!(decode(&mut &bytes[..]), Incoming::Message(good));
        // A field header that promises more than there is, and a wire type that does not exist.
        for bad in [&[0x12u8, 0x40, 0x01][..], &[0x0f, 0x01, 0x02, 0x03][..]] {
            let mut b = bad;
            match decode(&mut b) {
                Incoming::Undecodable(why) => {
                    assert!(why.contains(&format!("{} bytes", bad.len())), "{why}")
                }
                other => panic!("{other:?}"),
            }
            assert!(b.is_empty(), "consumed whole");
        }
    }
}
