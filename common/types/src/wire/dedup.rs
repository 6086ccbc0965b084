//! Frame de-duplication on transition streams (sender and receiver ends).

use super::*;

/// True when `next` is `obs` shifted by one new frame (so only that frame must travel).
fn is_shifted(obs: &Observation, next: &Observation) -> bool {
    let n = obs.frames.len();
    next.frames.len() == n
        && (1..n).all(|i| {
            Arc::ptr_eq(&next.frames[i], &obs.frames[i - 1]) || next.frames[i] == obs.frames[i - 1]
        })
}

fn same_stack(a: &Observation, b: &Observation) -> bool {
    a.frames.len() == b.frames.len()
        && a.frames
            .iter()
            .zip(&b.frames)
            .all(|(x, y)| Arc::ptr_eq(x, y) || x == y)
}

/// Wraps decoded frames in `Arc`s, reusing an `Arc` from `pool` or from earlier in the
/// stack for an equal frame (a reset repeats its first frame; an explicit next stack
/// repeats obs frames), so each distinct frame is held once.
pub fn share_frames(frames: Vec<Frame>, pool: &[Arc<Frame>]) -> Vec<Arc<Frame>> {
    let mut out: Vec<Arc<Frame>> = Vec::with_capacity(frames.len());
    for f in frames {
        let found = out.iter().chain(pool).find(|a| ***a == f).cloned();
        out.push(found.unwrap_or_else(|| Arc::new(f)));
    }
    out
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
                *ep == t.episode_id
                    && t.step.checked_sub(1) == Some(*step)
                    && same_stack(next, &t.obs)
            });
        self.last
            .insert(t.actor_id, (t.episode_id, t.step, t.next_obs.clone()));
        encode_transition(t, from_previous)
    }
}

/// Encodes `t`; `obs_from_previous` omits its observation stack (see the module docs).
pub fn encode_transition(t: &Transition, obs_from_previous: bool) -> pb::Transition {
    let obs = if obs_from_previous {
        Vec::new()
    } else {
        t.obs.frames.iter().map(|f| frame_to_proto(f)).collect()
    };
    let (next_frame, next_obs_stack) = if is_shifted(&t.obs, &t.next_obs) {
        (Some(frame_to_proto(t.next_obs.newest())), Vec::new())
    } else {
        (
            None,
            t.next_obs
                .frames
                .iter()
                .map(|f| frame_to_proto(f))
                .collect(),
        )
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
            ObsFrames::Stack(frames) => Observation {
                frames: share_frames(frames, &[]),
            },
            ObsFrames::FromPrevious => match self.last.get(&h.actor_id) {
                Some((ep, step, next))
                    if *ep == h.episode_id && h.step.checked_sub(1) == Some(*step) =>
                {
                    next.clone()
                }
                _ => return Err(missing_frames(&h)),
            },
        };
        let next_obs = match w.next {
            NextFrames::Newest(f) => obs.push(Arc::new(f)),
            NextFrames::Stack(frames) => Observation {
                frames: share_frames(frames, &obs.frames),
            },
        };
        self.last
            .insert(h.actor_id, (h.episode_id, h.step, next_obs.clone()));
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
