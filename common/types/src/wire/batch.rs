//! Sampled batches (a frame table plus indices) and policy weights.

use super::*;

/// The distinct frames of `transitions` (by identity, in first-use order) and the transitions
/// referring to them by index.
pub(crate) fn index_frames<'a>(
    transitions: &'a [Transition],
) -> (Vec<&'a Arc<Frame>>, Vec<pb::SampledTransition>) {
    let mut index: HashMap<*const Frame, u32> = HashMap::new();
    let mut frames: Vec<&'a Arc<Frame>> = Vec::new();
    let mut refer = |f: &'a Arc<Frame>| -> u32 {
        *index.entry(Arc::as_ptr(f)).or_insert_with(|| {
            frames.push(f);
            (frames.len() - 1) as u32
        })
    };
    let out = transitions
        .iter()
        .map(|t| pb::SampledTransition {
            actor_id: t.actor_id,
            episode_id: t.episode_id,
            step: t.step,
            policy_version: t.policy_version,
            obs: t.obs.frames.iter().map(&mut refer).collect(),
            next_obs: t.next_obs.frames.iter().map(&mut refer).collect(),
            action: t.action.to_vec(),
            reward: t.reward,
            terminated: t.terminated,
            truncated: t.truncated,
            stages: t.stages.0 as u32,
        })
        .collect();
    (frames, out)
}

/// Encodes sampled transitions as a batch: each distinct frame (by identity) travels once.
pub fn encode_batch(transitions: &[Transition]) -> pb::Batch {
    let (frames, transitions) = index_frames(transitions);
    pb::Batch {
        frames: frames.into_iter().map(|f| frame_to_proto(f)).collect(),
        transitions,
        rate_limiter: None,
        cached_frames: Vec::new(),
    }
}

/// Decodes a batch; transitions sharing a frame share its `Arc`.
pub fn decode_batch(batch: &pb::Batch) -> Result<Vec<Transition>, WireError> {
    decode_batch_with(batch, None)
}

/// [`decode_batch`] of a stream's reply with the stream's frame cache (see
/// [`ReceivedFrames`](super::ReceivedFrames)).
pub fn decode_batch_with(
    batch: &pb::Batch,
    cache: Option<&mut super::ReceivedFrames>,
) -> Result<Vec<Transition>, WireError> {
    let frames = batch.frames.iter().map(frame_from_proto);
    sampled_transitions(frames, &batch.cached_frames, cache, &batch.transitions)
}

/// The transitions of a batch from its decoded `frames` (each a `frame_from_proto` result)
/// and, with a frame cache, the held frames it refers to by number (`cached`); the new frames
/// are then admitted to the cache.
pub(crate) fn sampled_transitions(
    frames: impl Iterator<Item = Result<Frame, WireError>>,
    cached: &[u64],
    cache: Option<&mut super::ReceivedFrames>,
    transitions: &[pb::SampledTransition],
) -> Result<Vec<Transition>, WireError> {
    let mut frames: Vec<Arc<Frame>> = frames
        .enumerate()
        .map(|(i, f)| f.map(Arc::new).map_err(|e| e.at(&format!("frames[{i}]"))))
        .collect::<Result<_, _>>()?;
    match cache {
        None if !cached.is_empty() => {
            return Err(WireError::shape(
                "cached_frames: references to held frames, but this reader keeps no frame cache"
                    .to_string(),
            ))
        }
        None => {}
        Some(cache) => {
            let new = frames.len();
            for (j, &n) in cached.iter().enumerate() {
                let f = cache.get(n).ok_or_else(|| {
                    WireError::shape(format!("cached_frames[{j}]: frame {n} is not held"))
                })?;
                frames.push(f);
            }
            for f in &frames[..new] {
                cache.admit(f.clone());
            }
        }
    }
    let stack = |field: &str, idx: &[u32]| -> Result<Observation, WireError> {
        let frames = idx
            .iter()
            .map(|&i| {
                frames.get(i as usize).cloned().ok_or_else(|| {
                    WireError::shape(format!(
                        "{field}: frame index {i} out of range ({} frames)",
                        frames.len()
                    ))
                })
            })
            .collect::<Result<_, _>>()?;
        Ok(Observation { frames })
    };
    transitions
        .iter()
        .map(|s| {
            let action = s.action.as_slice().try_into().map_err(|_| {
                WireError::shape(format!(
                    "action: {} values, expected {ACTION_DIM}",
                    s.action.len()
                ))
            })?;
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
            Ok(transition_from_parts(
                &h,
                stack("obs", &s.obs)?,
                stack("next_obs", &s.next_obs)?,
            ))
        })
        .collect()
}

/// Converts policy weights to the wire message.
pub fn weights_to_proto(w: &crate::policy_export::PolicyWeights) -> pb::PolicyWeights {
    pb::PolicyWeights {
        version: w.version,
        num_timesteps: w.num_timesteps,
        safetensors: Bytes::copy_from_slice(&w.safetensors),
        curriculum: w.curriculum.map(|c| c.to_proto()),
    }
}

pub fn weights_from_proto(w: &pb::PolicyWeights) -> crate::policy_export::PolicyWeights {
    crate::policy_export::PolicyWeights {
        version: w.version,
        num_timesteps: w.num_timesteps,
        safetensors: w.safetensors.to_vec(),
        curriculum: w
            .curriculum
            .as_ref()
            .map(crate::curriculum::SuccessRate::from_proto),
    }
}
