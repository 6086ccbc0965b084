//! Both ends of `Replay.SampleStream` without `pb::Frame`s in between, as on the iceoryx2
//! path: the service encodes each `SampleResponse` from the stored frames straight into
//! tonic's buffer ([`wire::SampleReply`]), the learner decodes it straight into frames
//! ([`wire::decode_sample_response`]). The bytes are prost's, so any gRPC client reads them.
//! A learner that asks for a frame cache (`SampleRequest.frame_cache_mib`) gets each frame
//! once while it holds it: both codecs keep the stream's ledger ([`wire::SentFrames`],
//! [`wire::ReceivedFrames`]).

use bytes::Buf;
use proto::v1 as pb;
use tonic::codec::{BufferSettings, Codec, DecodeBuf, Decoder, EncodeBuf, Encoder};
use tonic::Status;

use types::obs::Transition;
use types::wire::{self, DecodedReply, ReceivedFrames, SampleReply, SentFrames};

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
    /// The stream's frame cache budget (`SampleRequest.frame_cache_mib` in bytes; 0: none).
    pub frame_cache_bytes: usize,
}

/// `SampleRequest.frame_cache_mib` in bytes.
pub fn frame_cache_bytes(r: &pb::SampleRequest) -> usize {
    (r.frame_cache_mib as usize) << 20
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
        ReplyEncoder::default()
    }

    fn decoder(&mut self) -> Self::Decoder {
        proto::codec::StrictDecoder::default()
    }
}

/// One stream's encoder; it keeps the stream's ledger of sent frames (from its first reply).
#[derive(Debug, Default)]
pub struct ReplyEncoder {
    sent: Option<SentFrames>,
}

impl Encoder for ReplyEncoder {
    type Item = BatchReply;
    type Error = Status;

    fn encode(&mut self, item: BatchReply, dst: &mut EncodeBuf<'_>) -> Result<(), Status> {
        if self.sent.is_none() && item.frame_cache_bytes > 0 {
            self.sent = Some(SentFrames::new(item.frame_cache_bytes));
        }
        let reply = SampleReply::batch_with(
            item.request_id,
            &item.items,
            Some(item.rate_limiter),
            self.sent.as_mut(),
        );
        dst.reserve(reply.encoded_len());
        reply.encode(dst);
        Ok(())
    }

    fn buffer_settings(&self) -> BufferSettings {
        BufferSettings::new(BUFFER_BYTES, BUFFER_BYTES)
    }
}

type RequestCodec = proto::codec::StrictCodec<pb::SampleRequest, pb::SampleResponse>;

/// The learner's codec: `SampleRequest`s out (prost), decoded replies in, with a frame cache
/// of this many bytes (0: none; it must match the request's `frame_cache_mib`).
#[derive(Debug, Default, Clone)]
pub struct DecodedReplyCodec {
    pub frame_cache_bytes: usize,
}

impl Codec for DecodedReplyCodec {
    type Encode = pb::SampleRequest;
    type Decode = DecodedReply;
    type Encoder = <RequestCodec as Codec>::Encoder;
    type Decoder = ReplyDecoder;

    fn encoder(&mut self) -> Self::Encoder {
        RequestCodec::default().encoder()
    }

    fn decoder(&mut self) -> ReplyDecoder {
        ReplyDecoder {
            received: (self.frame_cache_bytes > 0)
                .then(|| ReceivedFrames::new(self.frame_cache_bytes)),
        }
    }
}

/// One stream's decoder, with the stream's frame cache.
#[derive(Debug)]
pub struct ReplyDecoder {
    received: Option<ReceivedFrames>,
}

impl Decoder for ReplyDecoder {
    type Item = DecodedReply;
    type Error = Status;

    fn decode(&mut self, src: &mut DecodeBuf<'_>) -> Result<Option<DecodedReply>, Status> {
        let len = src.remaining();
        // tonic hands over a whole message; it is contiguous unless tonic changes that.
        let cache = self.received.as_mut();
        let reply = if src.chunk().len() == len {
            wire::decode_sample_response_with(src.chunk(), cache)
        } else {
            wire::decode_sample_response_with(&src.copy_to_bytes(len), cache)
        }
        .map_err(|e| Status::invalid_argument(format!("malformed SampleResponse: {e}")))?;
        src.advance(src.remaining());
        if let (Some(_), (_, Err(e))) = (&self.received, &reply) {
            // The two ledgers may differ now: end the stream (a new one starts empty).
            return Err(Status::data_loss(format!(
                "sample stream with a frame cache: {e}"
            )));
        }
        Ok(Some(reply))
    }

    fn buffer_settings(&self) -> BufferSettings {
        BufferSettings::new(BUFFER_BYTES, BUFFER_BYTES)
    }
}
