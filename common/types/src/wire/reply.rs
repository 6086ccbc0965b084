//! The iceoryx2 batch path, without `pb::Frame`s in between: a `SampleResponse` encoded from
//! the stored frames straight into the shared-memory sample ([`SampleReply`]), and decoded
//! from the sample straight into frames ([`decode_sample_response`]). Each frame's payload is
//! copied once on each side. Both agree with prost byte for byte and value for value.

use super::batch::{index_frames, sampled_transitions};
use super::*;
use prost::encoding::{decode_key, decode_varint, skip_field, DecodeContext, WireType};
use prost::Message;

/// A `SampleResponse` encoded straight from the stored frames: each frame's payload is copied
/// once, into the output buffer, with no `pb::Frame` in between (the iceoryx2 batch path, where
/// the output is the shared-memory sample). The bytes are exactly those of encoding
/// `SampleResponse { request_id, batch: Some(encode_batch(..) + rate_limiter), error }`.
pub struct SampleReply<'a> {
    request_id: u64,
    /// The batch without its frames, which `frames` holds.
    batch: Option<pb::Batch>,
    frames: Vec<(&'a Frame, usize)>,
    batch_len: usize,
    error: String,
}

impl<'a> SampleReply<'a> {
    pub fn batch(
        request_id: u64,
        transitions: &'a [Transition],
        rate_limiter: Option<pb::RateLimiterState>,
    ) -> Self {
        Self::batch_with(request_id, transitions, rate_limiter, None)
    }

    /// [`SampleReply::batch`] on a stream with a frame cache: frames the learner holds go as
    /// their numbers (`Batch.cached_frames`, indexed after the reply's new frames), and the
    /// new frames are then noted as sent.
    pub fn batch_with(
        request_id: u64,
        transitions: &'a [Transition],
        rate_limiter: Option<pb::RateLimiterState>,
        cache: Option<&mut SentFrames>,
    ) -> Self {
        let (mut frames, mut transitions) = index_frames(transitions);
        let mut cached_frames = Vec::new();
        if let Some(cache) = cache {
            let held: Vec<Option<u64>> = frames.iter().map(|f| cache.number_of(f)).collect();
            let fresh = held.iter().filter(|h| h.is_none()).count() as u32;
            let mut new = Vec::with_capacity(fresh as usize);
            let index: Vec<u32> = frames
                .iter()
                .zip(&held)
                .map(|(f, h)| match h {
                    None => {
                        new.push(*f);
                        new.len() as u32 - 1
                    }
                    Some(n) => {
                        cached_frames.push(*n);
                        fresh + cached_frames.len() as u32 - 1
                    }
                })
                .collect();
            for t in &mut transitions {
                for i in t.obs.iter_mut().chain(t.next_obs.iter_mut()) {
                    *i = index[*i as usize];
                }
            }
            for f in &new {
                cache.admit(f);
            }
            frames = new;
        }
        let frames: Vec<_> = frames.into_iter().map(|f| (&**f, frame_len(f))).collect();
        let batch = pb::Batch {
            frames: Vec::new(),
            transitions,
            rate_limiter,
            cached_frames,
        };
        let batch_len =
            batch.encoded_len() + frames.iter().map(|&(_, n)| nested_len(1, n)).sum::<usize>();
        Self {
            request_id,
            batch: Some(batch),
            frames,
            batch_len,
            error: String::new(),
        }
    }

    pub fn error(request_id: u64, error: String) -> Self {
        Self {
            request_id,
            batch: None,
            frames: Vec::new(),
            batch_len: 0,
            error,
        }
    }

    pub fn encoded_len(&self) -> usize {
        use prost::encoding::{string, uint64};
        let mut n = 0;
        if self.request_id != 0 {
            n += uint64::encoded_len(1, &self.request_id);
        }
        if self.batch.is_some() {
            n += nested_len(2, self.batch_len);
        }
        if !self.error.is_empty() {
            n += string::encoded_len(3, &self.error);
        }
        n
    }

    pub fn encode(&self, buf: &mut impl bytes::BufMut) {
        use prost::encoding::{encode_key, encode_varint, string, uint64, WireType};
        if self.request_id != 0 {
            uint64::encode(1, &self.request_id, buf);
        }
        if let Some(rest) = &self.batch {
            encode_key(2, WireType::LengthDelimited, buf);
            encode_varint(self.batch_len as u64, buf);
            // Batch.frames is field 1: the frames first, then the rest as prost encodes it.
            for &(f, len) in &self.frames {
                encode_key(1, WireType::LengthDelimited, buf);
                encode_varint(len as u64, buf);
                encode_frame(f, buf);
            }
            rest.encode_raw(buf);
        }
        if !self.error.is_empty() {
            string::encode(3, &self.error, buf);
        }
    }
}

/// A decoded `SampleResponse`: its request id and the batch's transitions, or the error the
/// service sent (or why the batch was invalid).
pub type DecodedReply = (u64, Result<Vec<Transition>, String>);

/// Decodes a `SampleResponse` (the batch checked like [`decode_batch`]). Canonical encodings
/// (each field once, packed floats: what prost and [`SampleReply`] write) are read straight
/// from `buf`; anything else goes through prost, so the result is always prost's.
pub fn decode_sample_response(buf: &[u8]) -> Result<DecodedReply, prost::DecodeError> {
    decode_sample_response_with(buf, None)
}

/// [`decode_sample_response`] of a stream's reply with the stream's frame cache.
pub fn decode_sample_response_with(
    buf: &[u8],
    mut cache: Option<&mut ReceivedFrames>,
) -> Result<DecodedReply, prost::DecodeError> {
    if let Some(reply) = direct_response(buf, cache.as_deref_mut()) {
        return Ok(reply);
    }
    let resp = pb::SampleResponse::decode(buf)?;
    let batch = if resp.error.is_empty() {
        super::decode_batch_with(&resp.batch.unwrap_or_default(), cache).map_err(|e| e.to_string())
    } else {
        Err(resp.error)
    };
    Ok((resp.request_id, batch))
}

/// Reads protobuf fields from a byte slice; `None` on anything not canonical or malformed.
struct Fields<'a>(&'a [u8]);

impl<'a> Fields<'a> {
    fn next(&mut self) -> Option<Option<(u32, WireType)>> {
        if self.0.is_empty() {
            return Some(None);
        }
        decode_key(&mut self.0).ok().map(Some)
    }

    fn varint(&mut self) -> Option<u64> {
        decode_varint(&mut self.0).ok()
    }

    fn bytes(&mut self) -> Option<&'a [u8]> {
        let n = usize::try_from(self.varint()?).ok()?;
        if n > self.0.len() {
            return None;
        }
        let (field, rest) = self.0.split_at(n);
        self.0 = rest;
        Some(field)
    }

    fn skip(&mut self, tag: u32, wire_type: WireType) -> Option<()> {
        skip_field(wire_type, tag, &mut self.0, DecodeContext::default()).ok()
    }
}

/// Sets a field seen for the first time; a repeated one is not canonical.
fn once<T>(slot: &mut Option<T>, value: T) -> Option<()> {
    slot.replace(value).is_none().then_some(())
}

fn direct_response(buf: &[u8], cache: Option<&mut ReceivedFrames>) -> Option<DecodedReply> {
    use WireType::{LengthDelimited as Len, Varint};
    let (mut id, mut batch, mut error) = (None, None, None);
    let mut r = Fields(buf);
    while let Some((tag, wt)) = r.next()? {
        match (tag, wt) {
            (1, Varint) => once(&mut id, r.varint()?)?,
            (2, Len) => once(&mut batch, r.bytes()?)?,
            (3, Len) => once(&mut error, std::str::from_utf8(r.bytes()?).ok()?)?,
            (1..=3, _) => return None,
            _ => r.skip(tag, wt)?,
        }
    }
    let id = id.unwrap_or(0);
    match error.filter(|e| !e.is_empty()) {
        // prost would also check the batch's encoding; ours never sends both.
        Some(_) if batch.is_some() => None,
        Some(e) => Some((id, Err(e.to_string()))),
        None => Some((
            id,
            direct_batch(batch.unwrap_or_default(), cache)?.map_err(|e| e.to_string()),
        )),
    }
}

fn direct_batch(
    buf: &[u8],
    cache: Option<&mut ReceivedFrames>,
) -> Option<Result<Vec<Transition>, WireError>> {
    use WireType::LengthDelimited as Len;
    let (mut frames, mut transitions) = (Vec::new(), Vec::new());
    let (mut limiter, mut cached) = (None, None);
    let mut r = Fields(buf);
    while let Some((tag, wt)) = r.next()? {
        match (tag, wt) {
            (1, Len) => frames.push(r.bytes()?),
            (2, Len) => transitions.push(pb::SampledTransition::decode(r.bytes()?).ok()?),
            (3, Len) => once(&mut limiter, pb::RateLimiterState::decode(r.bytes()?).ok()?)?,
            (4, Len) => once(&mut cached, packed_varints(r.bytes()?)?)?,
            (1..=4, _) => return None,
            _ => r.skip(tag, wt)?,
        }
    }
    // Parse every frame first (prost rejects a malformed one before any validation).
    let parsed: Vec<_> = frames
        .into_iter()
        .map(direct_frame)
        .collect::<Option<_>>()?;
    let cached = cached.unwrap_or_default();
    Some(sampled_transitions(
        parsed.into_iter(),
        &cached,
        cache,
        &transitions,
    ))
}

/// A packed repeated varint field's values.
fn packed_varints(mut buf: &[u8]) -> Option<Vec<u64>> {
    let mut out = Vec::new();
    while !buf.is_empty() {
        out.push(decode_varint(&mut buf).ok()?);
    }
    Some(out)
}

/// A frame's fields, ready for [`frame_from_parts`].
fn direct_frame(buf: &[u8]) -> Option<Result<Frame, WireError>> {
    use WireType::LengthDelimited as Len;
    let (mut visual, mut vector) = (None, None);
    let mut r = Fields(buf);
    while let Some((tag, wt)) = r.next()? {
        match (tag, wt) {
            (1 | 2, Len) => once(&mut visual, (tag, r.bytes()?))?,
            (3, Len) => once(&mut vector, r.bytes()?)?,
            (1..=3, _) => return None,
            _ => r.skip(tag, wt)?,
        }
    }
    let visual = match visual {
        None => VisualBytes::None,
        Some((tag, nested)) => {
            let (a, b) = pair_of_bytes(nested)?;
            if tag == 1 {
                VisualBytes::Octree {
                    keys: a,
                    features: b,
                }
            } else {
                VisualBytes::Points { xyz: a, rgb: b }
            }
        }
    };
    let vector = vector.unwrap_or_default();
    if vector.len() % 4 != 0 {
        return None;
    }
    Some(frame_from_parts(visual, frame::le_f32s(vector)))
}

/// The two bytes fields (tags 1 and 2) of an `OctreeFrame` or `PointCloudFrame`.
fn pair_of_bytes(buf: &[u8]) -> Option<(&[u8], &[u8])> {
    use WireType::LengthDelimited as Len;
    let (mut a, mut b) = (None, None);
    let mut r = Fields(buf);
    while let Some((tag, wt)) = r.next()? {
        match (tag, wt) {
            (1, Len) => once(&mut a, r.bytes()?)?,
            (2, Len) => once(&mut b, r.bytes()?)?,
            (1 | 2, _) => return None,
            _ => r.skip(tag, wt)?,
        }
    }
    Some((a.unwrap_or_default(), b.unwrap_or_default()))
}
