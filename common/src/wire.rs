//! Conversion between [`crate::obs`] types and the v1 wire messages (`proto::v1`), with the
//! validation every receiver applies, and the frame de-duplication of transition streams.
//!
//! The encoding is described in `proto/v1/transition.proto` and `docs/wire.md`: large
//! arrays travel as packed little-endian bytes, a transition whose `obs` equals the previous
//! transition's `next_obs` (same actor and episode) omits it, and `next_obs` usually travels
//! as its newest frame only.

use std::collections::HashMap;
use std::sync::Arc;

use bytes::Bytes;
use proto::v1 as pb;
pub use proto::v1::RejectReason;
use thiserror::Error;

use crate::obs::{Frame, Observation, PointCloud, Stages, Transition, Visual, ACTION_DIM, STACK};
use crate::octree::{Octree, CHANNELS, RESOLUTION};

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
        Self { reason, message: message.into() }
    }
    fn shape(message: impl Into<String>) -> Self {
        Self::new(RejectReason::BadShape, message)
    }
    /// The gRPC status code for this rejection.
    pub fn code(&self) -> tonic::Code {
        reason_code(self.reason)
    }
    pub fn to_status(&self) -> tonic::Status {
        tonic::Status::new(self.code(), format!("{}: {}", self.reason.as_str_name(), self.message))
    }
    /// Prefixes the field path, e.g. `obs[1]` + `.octree.keys: ...`.
    fn at(mut self, prefix: &str) -> Self {
        self.message = format!("{prefix}{}", self.message);
        self
    }
}

/// The gRPC status code of each rejection reason (documented in `replay.proto`).
pub fn reason_code(reason: RejectReason) -> tonic::Code {
    match reason {
        RejectReason::BadShape | RejectReason::NonFinite | RejectReason::Unspecified => {
            tonic::Code::InvalidArgument
        }
        RejectReason::UnknownVersion => tonic::Code::Unimplemented,
        RejectReason::Oversized => tonic::Code::ResourceExhausted,
        RejectReason::MissingFrames => tonic::Code::FailedPrecondition,
    }
}

fn f32_bytes(values: &[f32]) -> Bytes {
    let mut out = Vec::with_capacity(values.len() * 4);
    for v in values {
        out.extend_from_slice(&v.to_le_bytes());
    }
    Bytes::from(out)
}

fn read_f32s(field: &str, bytes: &[u8], out: &mut Vec<f32>) -> Result<(), WireError> {
    if bytes.len() % 4 != 0 {
        return Err(WireError::shape(format!("{field}: {} bytes is not a multiple of 4", bytes.len())));
    }
    out.reserve(bytes.len() / 4);
    for (i, c) in bytes.chunks_exact(4).enumerate() {
        let v = f32::from_le_bytes([c[0], c[1], c[2], c[3]]);
        if !v.is_finite() {
            return Err(WireError::new(RejectReason::NonFinite, format!("{field}[{i}] = {v}")));
        }
        out.push(v);
    }
    Ok(())
}

fn check_finite(field: &str, values: &[f32]) -> Result<(), WireError> {
    match values.iter().position(|v| !v.is_finite()) {
        Some(i) => Err(WireError::new(RejectReason::NonFinite, format!("{field}[{i}] = {}", values[i]))),
        None => Ok(()),
    }
}

/// Encodes one frame.
pub fn frame_to_proto(frame: &Frame) -> pb::Frame {
    let visual = match &frame.visual {
        Visual::Octree(o) => {
            let mut keys = Vec::with_capacity(o.keys.len() * 2);
            for k in &o.keys {
                keys.extend_from_slice(&k.to_le_bytes());
            }
            let flat: &[f32] = o.features.as_flattened();
            Some(pb::frame::Visual::Octree(pb::OctreeFrame { keys: Bytes::from(keys), features: f32_bytes(flat) }))
        }
        Visual::Points(p) => {
            Some(pb::frame::Visual::Points(pb::PointCloudFrame { xyz: f32_bytes(&p.xyz), rgb: f32_bytes(&p.rgb) }))
        }
        Visual::None => None,
    };
    pb::Frame { visual, vector: frame.vector.clone() }
}

/// Decodes and validates one frame: shapes, finiteness, octree key order and range, sizes.
pub fn frame_from_proto(frame: &pb::Frame) -> Result<Frame, WireError> {
    if frame.vector.len() > MAX_VECTOR {
        return Err(WireError::new(
            RejectReason::Oversized,
            format!(".vector: {} values (at most {MAX_VECTOR})", frame.vector.len()),
        ));
    }
    check_finite(".vector", &frame.vector)?;
    let visual = match &frame.visual {
        None => Visual::None,
        Some(pb::frame::Visual::Octree(o)) => Visual::Octree(octree_from_proto(o)?),
        Some(pb::frame::Visual::Points(p)) => Visual::Points(points_from_proto(p)?),
    };
    Ok(Frame { visual, vector: frame.vector.clone() })
}

fn octree_from_proto(o: &pb::OctreeFrame) -> Result<Octree, WireError> {
    if o.keys.len() % 2 != 0 {
        return Err(WireError::shape(format!(".octree.keys: {} bytes is not a multiple of 2", o.keys.len())));
    }
    let n = o.keys.len() / 2;
    if n > MAX_LEAVES {
        return Err(WireError::new(RejectReason::Oversized, format!(".octree: {n} leaves (at most {MAX_LEAVES})")));
    }
    if o.features.len() != n * CHANNELS * 4 {
        return Err(WireError::shape(format!(
            ".octree.features: {} bytes, expected {} ({n} leaves x {CHANNELS} f32)",
            o.features.len(),
            n * CHANNELS * 4
        )));
    }
    let mut keys = Vec::with_capacity(n);
    for (i, c) in o.keys.chunks_exact(2).enumerate() {
        let k = u16::from_le_bytes([c[0], c[1]]);
        if k as usize >= MAX_LEAVES {
            return Err(WireError::shape(format!(".octree.keys[{i}]: key {k} out of range (< {MAX_LEAVES})")));
        }
        if let Some(&prev) = keys.last() {
            if k <= prev {
                return Err(WireError::shape(format!(
                    ".octree.keys[{i}]: key {k} not greater than previous key {prev} (must strictly increase)"
                )));
            }
        }
        keys.push(k);
    }
    let mut flat = Vec::new();
    read_f32s(".octree.features", &o.features, &mut flat)?;
    let features = flat.chunks_exact(CHANNELS).map(|c| c.try_into().expect("chunk of CHANNELS")).collect();
    Ok(Octree { keys, features })
}

fn points_from_proto(p: &pb::PointCloudFrame) -> Result<PointCloud, WireError> {
    if p.xyz.len() % 12 != 0 {
        return Err(WireError::shape(format!(".points.xyz: {} bytes is not a multiple of 12", p.xyz.len())));
    }
    let n = p.xyz.len() / 12;
    if n > MAX_POINTS {
        return Err(WireError::new(RejectReason::Oversized, format!(".points: {n} points (at most {MAX_POINTS})")));
    }
    if !p.rgb.is_empty() && p.rgb.len() != p.xyz.len() {
        return Err(WireError::shape(format!(
            ".points.rgb: {} bytes, expected 0 or {} (3 f32 per point)",
            p.rgb.len(),
            p.xyz.len()
        )));
    }
    let mut xyz = Vec::new();
    read_f32s(".points.xyz", &p.xyz, &mut xyz)?;
    let mut rgb = Vec::new();
    read_f32s(".points.rgb", &p.rgb, &mut rgb)?;
    Ok(PointCloud { xyz, rgb })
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

fn decode_stack(field: &str, frames: &[pb::Frame]) -> Result<Vec<Frame>, WireError> {
    if frames.len() != STACK {
        return Err(WireError::shape(format!("{field}: {} frames, expected {STACK}", frames.len())));
    }
    frames.iter().enumerate().map(|(i, f)| frame_from_proto(f).map_err(|e| e.at(&format!("{field}[{i}]")))).collect()
}

/// Decodes and validates a wire transition (shapes, finiteness, version, sizes).
pub fn transition_from_proto(t: &pb::Transition) -> Result<WireTransition, WireError> {
    if t.wire_version != proto::WIRE_VERSION {
        return Err(WireError::new(
            RejectReason::UnknownVersion,
            format!("wire_version {} (this service reads {})", t.wire_version, proto::WIRE_VERSION),
        ));
    }
    let action: [f32; ACTION_DIM] = t
        .action
        .as_slice()
        .try_into()
        .map_err(|_| WireError::shape(format!("action: {} values, expected {ACTION_DIM}", t.action.len())))?;
    check_finite("action", &action)?;
    if !t.reward.is_finite() {
        return Err(WireError::new(RejectReason::NonFinite, format!("reward = {}", t.reward)));
    }
    if t.stages > 0xF {
        return Err(WireError::shape(format!("stages: {:#x} has bits above the 4 stages", t.stages)));
    }
    let obs = match (t.obs_from_previous, t.obs.is_empty()) {
        (true, true) if t.step > 0 => ObsFrames::FromPrevious,
        (true, true) => return Err(WireError::shape("obs_from_previous at step 0 (there is no previous transition)")),
        (true, false) => return Err(WireError::shape("obs_from_previous with a non-empty obs")),
        (false, _) => ObsFrames::Stack(decode_stack("obs", &t.obs)?),
    };
    let next = match (&t.next_frame, t.next_obs_stack.is_empty()) {
        (Some(f), true) => NextFrames::Newest(frame_from_proto(f).map_err(|e| e.at("next_frame"))?),
        (None, false) => NextFrames::Stack(decode_stack("next_obs_stack", &t.next_obs_stack)?),
        _ => return Err(WireError::shape("set exactly one of next_frame and next_obs_stack")),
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
pub fn transition_from_parts(h: &TransitionHeader, obs: Observation, next_obs: Observation) -> Transition {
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

/// True when `next` is `obs` shifted by one new frame (so only that frame must travel).
fn is_shifted(obs: &Observation, next: &Observation) -> bool {
    let n = obs.frames.len();
    next.frames.len() == n
        && (1..n).all(|i| Arc::ptr_eq(&next.frames[i], &obs.frames[i - 1]) || next.frames[i] == obs.frames[i - 1])
}

fn same_stack(a: &Observation, b: &Observation) -> bool {
    a.frames.len() == b.frames.len()
        && a.frames.iter().zip(&b.frames).all(|(x, y)| Arc::ptr_eq(x, y) || x == y)
}

/// The sender's end of frame de-duplication: remembers each actor's last `next_obs` and
/// omits `obs` when it equals it.
#[derive(Default)]
pub struct TransitionEncoder {
    last: HashMap<u32, (u64, u32, Observation)>,
}

impl TransitionEncoder {
    pub fn new() -> Self {
        Self::default()
    }

    /// Forget what the receiver holds (after a reconnect or a MISSING_FRAMES rejection):
    /// the next transition of each actor travels in full.
    pub fn reset(&mut self) {
        self.last.clear();
    }

    /// Encodes `t`, referring to the previous transition's frames where possible.
    pub fn encode(&mut self, t: &Transition) -> pb::Transition {
        let from_previous = t.step > 0
            && self.last.get(&t.actor_id).is_some_and(|(ep, step, next)| {
                *ep == t.episode_id && *step + 1 == t.step && same_stack(next, &t.obs)
            });
        self.last.insert(t.actor_id, (t.episode_id, t.step, t.next_obs.clone()));
        encode_transition(t, from_previous)
    }
}

/// Encodes `t`; `obs_from_previous` omits its observation stack (see the module docs).
pub fn encode_transition(t: &Transition, obs_from_previous: bool) -> pb::Transition {
    let obs = if obs_from_previous { Vec::new() } else { t.obs.frames.iter().map(|f| frame_to_proto(f)).collect() };
    let (next_frame, next_obs_stack) = if is_shifted(&t.obs, &t.next_obs) {
        (Some(frame_to_proto(t.next_obs.newest())), Vec::new())
    } else {
        (None, t.next_obs.frames.iter().map(|f| frame_to_proto(f)).collect())
    };
    pb::Transition {
        wire_version: proto::WIRE_VERSION,
        actor_id: t.actor_id,
        episode_id: t.episode_id,
        step: t.step,
        policy_version: t.policy_version,
        obs,
        obs_from_previous,
        next_frame,
        next_obs_stack,
        action: t.action.to_vec(),
        reward: t.reward,
        terminated: t.terminated,
        truncated: t.truncated,
        stages: t.stages.0 as u32,
    }
}

/// `next_obs` from `obs` and the newest frame.
pub fn shift(obs: &Observation, newest: Arc<Frame>) -> Observation {
    obs.push(newest)
}

/// The receiver's end of frame de-duplication for clients and tests: resolves references
/// against each actor's last `next_obs`. (The replay service does the same on its frame store.)
#[derive(Default)]
pub struct TransitionDecoder {
    last: HashMap<u32, (u64, u32, Observation)>,
}

impl TransitionDecoder {
    pub fn new() -> Self {
        Self::default()
    }

    pub fn decode(&mut self, t: &pb::Transition) -> Result<Transition, WireError> {
        let w = transition_from_proto(t)?;
        let h = w.header;
        let obs = match w.obs {
            ObsFrames::Stack(frames) => Observation { frames: frames.into_iter().map(Arc::new).collect() },
            ObsFrames::FromPrevious => match self.last.get(&h.actor_id) {
                Some((ep, step, next)) if *ep == h.episode_id && *step + 1 == h.step => next.clone(),
                _ => return Err(missing_frames(&h)),
            },
        };
        let next_obs = match w.next {
            NextFrames::Newest(f) => obs.push(Arc::new(f)),
            NextFrames::Stack(frames) => Observation { frames: frames.into_iter().map(Arc::new).collect() },
        };
        self.last.insert(h.actor_id, (h.episode_id, h.step, next_obs.clone()));
        Ok(transition_from_parts(&h, obs, next_obs))
    }
}

/// The MISSING_FRAMES rejection for a transition whose predecessor is not held.
pub fn missing_frames(h: &TransitionHeader) -> WireError {
    WireError::new(
        RejectReason::MissingFrames,
        format!(
            "obs_from_previous: actor {} episode {} step {} is not held; resend the transition in full",
            h.actor_id,
            h.episode_id,
            h.step.saturating_sub(1)
        ),
    )
}

/// Encodes sampled transitions as a batch: each distinct frame (by identity) travels once.
pub fn encode_batch(transitions: &[Transition]) -> pb::Batch {
    let mut index: HashMap<*const Frame, u32> = HashMap::new();
    let mut frames = Vec::new();
    let mut refer = |f: &Arc<Frame>| -> u32 {
        *index.entry(Arc::as_ptr(f)).or_insert_with(|| {
            frames.push(frame_to_proto(f));
            (frames.len() - 1) as u32
        })
    };
    let mut out = Vec::with_capacity(transitions.len());
    for t in transitions {
        let obs = t.obs.frames.iter().map(&mut refer).collect();
        let next_obs = t.next_obs.frames.iter().map(&mut refer).collect();
        out.push(pb::SampledTransition {
            actor_id: t.actor_id,
            episode_id: t.episode_id,
            step: t.step,
            policy_version: t.policy_version,
            obs,
            next_obs,
            action: t.action.to_vec(),
            reward: t.reward,
            terminated: t.terminated,
            truncated: t.truncated,
            stages: t.stages.0 as u32,
        });
    }
    pb::Batch { frames, transitions: out, rate_limiter: None }
}

/// Decodes a batch; transitions sharing a frame share its `Arc`.
pub fn decode_batch(batch: &pb::Batch) -> Result<Vec<Transition>, WireError> {
    let frames: Vec<Arc<Frame>> = batch
        .frames
        .iter()
        .enumerate()
        .map(|(i, f)| frame_from_proto(f).map(Arc::new).map_err(|e| e.at(&format!("frames[{i}]"))))
        .collect::<Result<_, _>>()?;
    let stack = |field: &str, idx: &[u32]| -> Result<Observation, WireError> {
        let frames = idx
            .iter()
            .map(|&i| {
                frames.get(i as usize).cloned().ok_or_else(|| {
                    WireError::shape(format!("{field}: frame index {i} out of range ({} frames)", frames.len()))
                })
            })
            .collect::<Result<_, _>>()?;
        Ok(Observation { frames })
    };
    batch
        .transitions
        .iter()
        .map(|s| {
            let action = s
                .action
                .as_slice()
                .try_into()
                .map_err(|_| WireError::shape(format!("action: {} values, expected {ACTION_DIM}", s.action.len())))?;
            let h = TransitionHeader {
                actor_id: s.actor_id,
                episode_id: s.episode_id,
                step: s.step,
                policy_version: s.policy_version,
                action,
                reward: s.reward,
                terminated: s.terminated,
                truncated: s.truncated,
                stages: Stages(s.stages as u8),
            };
            Ok(transition_from_parts(&h, stack("obs", &s.obs)?, stack("next_obs", &s.next_obs)?))
        })
        .collect()
}

/// Converts policy weights to the wire message.
pub fn weights_to_proto(w: &crate::transport::PolicyWeights) -> pb::PolicyWeights {
    pb::PolicyWeights {
        version: w.version,
        num_timesteps: w.num_timesteps,
        safetensors: Bytes::copy_from_slice(&w.safetensors),
    }
}

pub fn weights_from_proto(w: &pb::PolicyWeights) -> crate::transport::PolicyWeights {
    crate::transport::PolicyWeights {
        version: w.version,
        num_timesteps: w.num_timesteps,
        safetensors: w.safetensors.to_vec(),
    }
}

#[cfg(test)]
#[path = "wire_tests.rs"]
mod tests;
