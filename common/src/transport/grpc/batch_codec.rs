//! Both ends of `Replay.SampleStream` without `pb::Frame`s in between, as on the iceoryx2
//! path: the service encodes each `SampleResponse` from the stored frames straight into
//! tonic's buffer ([`wire::SampleReply`]), the learner decodes it straight into frames
//! ([`wire::decode_sample_response`]). The bytes are prost's, so any gRPC client reads them.

use bytes::Buf;
use proto::v1 as pb;
use tonic::codec::{BufferSettings, Codec, DecodeBuf, Decoder, EncodeBuf, Encoder};
use tonic::Status;

use crate::obs::Transition;
use crate::wire::{self, DecodedReply, SampleReply};

/// The path of the method both ends serve with these codecs.
pub const SAMPLE_STREAM_PATH: &str = "/lunar_grasp.v1.Replay/SampleStream";

/// Grows tonic's buffer in steps of this size (a batch of 64 octree transitions is ~1 MiB).
const BUFFER_BYTES: usize = 1 << 20;

/// One sampled batch, encoded when tonic writes it.
#[derive(Debug)]
pub struct BatchReply {
    pub request_id: u64,
    pub items: Vec<Transition>,
    pub rate_limiter: pb::RateLimiterState,
}

/// The service's codec: [`BatchReply`]s out, `SampleRequest`s in (strict: a message that
/// does not parse is `INVALID_ARGUMENT`).
#[derive(Debug, Default, Clone)]
pub struct ReplyCodec;

impl Codec for ReplyCodec {
    type Encode = BatchReply;
    type Decode = pb::SampleRequest;
    type Encoder = ReplyEncoder;
    type Decoder = proto::codec::StrictDecoder<pb::SampleRequest>;

    fn encoder(&mut self) -> ReplyEncoder {
        ReplyEncoder
    }

    fn decoder(&mut self) -> Self::Decoder {
        proto::codec::StrictDecoder::default()
    }
}

#[derive(Debug)]
pub struct ReplyEncoder;

impl Encoder for ReplyEncoder {
    type Item = BatchReply;
    type Error = Status;

    fn encode(&mut self, item: BatchReply, dst: &mut EncodeBuf<'_>) -> Result<(), Status> {
        let reply = SampleReply::batch(item.request_id, &item.items, Some(item.rate_limiter));
        dst.reserve(reply.encoded_len());
        reply.encode(dst);
        Ok(())
    }

    fn buffer_settings(&self) -> BufferSettings {
        BufferSettings::new(BUFFER_BYTES, BUFFER_BYTES)
    }
}

type RequestCodec = proto::codec::StrictCodec<pb::SampleRequest, pb::SampleResponse>;

/// The learner's codec: `SampleRequest`s out (prost), decoded replies in.
#[derive(Debug, Default, Clone)]
pub struct DecodedReplyCodec;

impl Codec for DecodedReplyCodec {
    type Encode = pb::SampleRequest;
    type Decode = DecodedReply;
    type Encoder = <RequestCodec as Codec>::Encoder;
    type Decoder = ReplyDecoder;

    fn encoder(&mut self) -> Self::Encoder {
        RequestCodec::default().encoder()
    }

    fn decoder(&mut self) -> ReplyDecoder {
        ReplyDecoder
    }
}

#[derive(Debug)]
pub struct ReplyDecoder;

impl Decoder for ReplyDecoder {
    type Item = DecodedReply;
    type Error = Status;

    fn decode(&mut self, src: &mut DecodeBuf<'_>) -> Result<Option<DecodedReply>, Status> {
        let len = src.remaining();
        // tonic hands over a whole message; it is contiguous unless tonic changes that.
        let reply = if src.chunk().len() == len {
            wire::decode_sample_response(src.chunk())
        } else {
            wire::decode_sample_response(&src.copy_to_bytes(len))
        }
        .map_err(|e| Status::invalid_argument(format!("malformed SampleResponse: {e}")))?;
        src.advance(src.remaining());
        Ok(Some(reply))
    }

    fn buffer_settings(&self) -> BufferSettings {
        BufferSettings::new(BUFFER_BYTES, BUFFER_BYTES)
    }
}
