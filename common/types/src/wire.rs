//! Conversion between [`crate::obs`] types and the v1 wire messages (`proto::v1`), with the
//! validation every receiver applies, and the frame de-duplication of transition streams.
//!
//! The encoding is described in `proto/v1/transition.proto` and `docs/wire.md`: large
//! arrays travel as packed little-endian bytes, a transition whose `obs` equals the previous
//! transition's `next_obs` (same actor and episode) omits it, and `next_obs` usually travels
//! as its newest frame only.

// `usize::is_multiple_of` needs Rust 1.87; the workspace supports 1.86.
#![allow(clippy::manual_is_multiple_of)]

use std::collections::HashMap;
use std::sync::Arc;

use bytes::Bytes;
use proto::v1 as pb;
pub use proto::v1::RejectReason;
use thiserror::Error;

use crate::obs::{Frame, Observation, PointCloud, Stages, Transition, Visual, ACTION_DIM, STACK};
use crate::octree::{Octree, CHANNELS, RESOLUTION};

mod batch;
mod dedup;
mod frame;
mod reply;
mod stream_frames;

pub use batch::{
    decode_batch, decode_batch_with, encode_batch, weights_from_proto, weights_to_proto,
};
pub use dedup::{
    encode_transition, missing_frames, share_frames, TransitionDecoder, TransitionEncoder,
};
use frame::{check_finite, encode_frame, frame_from_parts, frame_len, nested_len, VisualBytes};
pub use frame::{frame_from_proto, frame_to_proto};
pub use reply::{decode_sample_response, decode_sample_response_with, DecodedReply, SampleReply};
pub use stream_frames::{ReceivedFrames, SentFrames};

/// Most occupied leaves an octree can have (every depth-4 voxel).
pub const MAX_LEAVES: usize = RESOLUTION * RESOLUTION * RESOLUTION;
/// Most points a point-cloud frame may carry.
pub const MAX_POINTS: usize = 1 << 20;
/// Longest proprioception / state vector.
pub const MAX_VECTOR: usize = 4096;

/// Why a message was refused, naming the offending field.
#[derive(Clone, Debug, Error, PartialEq, Eq)]
#[error("{message}")]
pub struct WireError {
    pub reason: RejectReason,
    pub message: String,
}

impl WireError {
    pub fn new(reason: RejectReason, message: impl Into<String>) -> Self {
        Self {
            reason,
            message: message.into(),
        }
    }

    /// The rejection of a message that did not even decode.
    pub fn undecodable(e: &prost::DecodeError) -> Self {
        Self::new(
            RejectReason::BadShape,
            format!("message does not decode: {e}"),
        )
    }
    fn shape(message: impl Into<String>) -> Self {
        Self::new(RejectReason::BadShape, message)
    }
    /// Prefixes the field path, e.g. `obs[1]` + `.octree.keys: ...`.
    fn at(mut self, prefix: &str) -> Self {
        self.message = format!("{prefix}{}", self.message);
        self
    }
}

/// The scalar part of a transition (everything but the frames).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct TransitionHeader {
    pub actor_id: u32,
    pub episode_id: u64,
    pub step: u32,
    pub policy_version: u64,
    pub action: [f32; ACTION_DIM],
    pub reward: f32,
    pub terminated: bool,
    pub truncated: bool,
    pub stages: Stages,
}

/// Where a received transition's observation comes from.
#[derive(Clone, Debug, PartialEq)]
pub enum ObsFrames {
    /// The full stack, newest first.
    Stack(Vec<Frame>),
    /// The previous transition's `next_obs` (same actor, episode, step - 1).
    FromPrevious,
}

/// Where a received transition's next observation comes from.
#[derive(Clone, Debug, PartialEq)]
pub enum NextFrames {
    /// `next_obs` = this frame, then `obs` without its oldest frame.
    Newest(Frame),
    /// The full stack, newest first.
    Stack(Vec<Frame>),
}

/// A validated transition as it arrived: frames decoded, references not yet resolved.
#[derive(Clone, Debug, PartialEq)]
pub struct WireTransition {
    pub header: TransitionHeader,
    pub obs: ObsFrames,
    pub next: NextFrames,
}

impl WireTransition {
    /// The frames it brings, with the field each is in (`obs`, `next_obs`).
    pub fn frames(&self) -> impl Iterator<Item = (&'static str, &Frame)> {
        let obs = match &self.obs {
            ObsFrames::Stack(frames) => frames.as_slice(),
            ObsFrames::FromPrevious => &[],
        };
        let next = match &self.next {
            NextFrames::Newest(f) => std::slice::from_ref(f),
            NextFrames::Stack(frames) => frames.as_slice(),
        };
        let obs = obs.iter().map(|f| ("obs", f));
        obs.chain(next.iter().map(|f| ("next_obs", f)))
    }
}

fn decode_stack(field: &str, frames: &[pb::Frame]) -> Result<Vec<Frame>, WireError> {
    if frames.len() != STACK {
        return Err(WireError::shape(format!(
            "{field}: {} frames, expected {STACK}",
            frames.len()
        )));
    }
    frames
        .iter()
        .enumerate()
        .map(|(i, f)| frame_from_proto(f).map_err(|e| e.at(&format!("{field}[{i}]"))))
        .collect()
}

/// Decodes and validates a wire transition (shapes, finiteness, version, sizes).
pub fn transition_from_proto(t: &pb::Transition) -> Result<WireTransition, WireError> {
    if t.wire_version != proto::WIRE_VERSION {
        return Err(WireError::new(
            RejectReason::UnknownVersion,
            format!(
                "wire_version {} (this service reads {})",
                t.wire_version,
                proto::WIRE_VERSION
            ),
        ));
    }
    let action: [f32; ACTION_DIM] = t.action.as_slice().try_into().map_err(|_| {
        WireError::shape(format!(
            "action: {} values, expected {ACTION_DIM}",
            t.action.len()
        ))
    })?;
    check_finite("action", &action)?;
    if let Some(i) = action.iter().position(|a| a.abs() > 1.0) {
        return Err(WireError::new(
            RejectReason::OutOfRange,
            format!("action[{i}] = {} is outside [-1, 1]", action[i]),
        ));
    }
    if !t.reward.is_finite() {
        return Err(WireError::new(
            RejectReason::NonFinite,
            format!("reward = {}", t.reward),
        ));
    }
    if t.stages > 0xF {
        return Err(WireError::shape(format!(
            "stages: {:#x} has bits above the 4 stages",
            t.stages
        )));
    }
    let obs = match (t.obs_from_previous, t.obs.is_empty()) {
        (true, true) if t.step > 0 => ObsFrames::FromPrevious,
        (true, true) => {
            return Err(WireError::shape(
                "obs_from_previous at step 0 (there is no previous transition)",
            ))
        }
        (true, false) => return Err(WireError::shape("obs_from_previous with a non-empty obs")),
        (false, _) => ObsFrames::Stack(decode_stack("obs", &t.obs)?),
    };
    let next = match (&t.next_frame, t.next_obs_stack.is_empty()) {
        (Some(f), true) => NextFrames::Newest(frame_from_proto(f).map_err(|e| e.at("next_frame"))?),
        (None, false) => NextFrames::Stack(decode_stack("next_obs_stack", &t.next_obs_stack)?),
        _ => {
            return Err(WireError::shape(
                "set exactly one of next_frame and next_obs_stack",
            ))
        }
    };
    let header = TransitionHeader {
        actor_id: t.actor_id,
        episode_id: t.episode_id,
        step: t.step,
        policy_version: t.policy_version,
        action,
        reward: t.reward,
        terminated: t.terminated,
        truncated: t.truncated,
        stages: Stages(t.stages as u8),
    };
    Ok(WireTransition { header, obs, next })
}

/// The header of a [`Transition`].
pub fn header_of(t: &Transition) -> TransitionHeader {
    TransitionHeader {
        actor_id: t.actor_id,
        episode_id: t.episode_id,
        step: t.step,
        policy_version: t.policy_version,
        action: t.action,
        reward: t.reward,
        terminated: t.terminated,
        truncated: t.truncated,
        stages: t.stages,
    }
}

/// Builds a [`Transition`] from a header and its two stacks.
pub fn transition_from_parts(
    h: &TransitionHeader,
    obs: Observation,
    next_obs: Observation,
) -> Transition {
    Transition {
        actor_id: h.actor_id,
        episode_id: h.episode_id,
        step: h.step,
        policy_version: h.policy_version,
        obs,
        action: h.action,
        reward: h.reward,
        terminated: h.terminated,
        truncated: h.truncated,
        next_obs,
        stages: h.stages,
    }
}

#[cfg(test)]
mod properties;
#[cfg(test)]
mod tests;
