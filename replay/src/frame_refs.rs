//! Received transitions made whole: the frames a transition refers to instead of sending
//! (`obs_from_previous`: its actor's last stored `next_obs`) are looked up, a stack and the
//! next stack share their common frames, and every frame must have the run's schema. The
//! result shares its frames (`Arc`) with the stored items, so the table holds each once.

use std::collections::HashMap;
use std::sync::Arc;

use types::obs::{FrameSchema, Observation, Transition};
use types::wire::{self, NextFrames, ObsFrames, RejectReason, WireError, WireTransition};

/// An actor's last stored transition: what its next one may refer to.
#[derive(Clone, Debug)]
struct ActorTail {
    episode_id: u64,
    step: u32,
    next_obs: Observation,
}

#[derive(Default)]
pub struct FrameRefs {
    tails: HashMap<u32, ActorTail>,
    /// Fixed by the first stored transition: a frame of another shape is refused, so one
    /// misconfigured actor cannot put frames in the buffer that the learner cannot batch.
    schema: Option<FrameSchema>,
}

impl FrameRefs {
    /// The transition `w` stands for, or why it cannot be stored (another schema, a
    /// reference to a predecessor not held).
    pub fn resolve(&self, w: WireTransition) -> Result<Transition, WireError> {
        self.check_schema(&w)?;
        let h = w.header;
        let obs = match w.obs {
            ObsFrames::Stack(frames) => Observation {
                frames: wire::share_frames(frames, &[]),
            },
            ObsFrames::FromPrevious => match self.tails.get(&h.actor_id) {
                Some(t)
                    if t.episode_id == h.episode_id && h.step.checked_sub(1) == Some(t.step) =>
                {
                    t.next_obs.clone()
                }
                _ => return Err(wire::missing_frames(&h)),
            },
        };
        let next_obs = match w.next {
            NextFrames::Newest(f) => obs.push(Arc::new(f)),
            NextFrames::Stack(frames) => Observation {
                frames: wire::share_frames(frames, &obs.frames),
            },
        };
        Ok(wire::transition_from_parts(&h, obs, next_obs))
    }

    /// Notes a stored transition (also at checkpoint restore, so the actors' next transitions
    /// can still refer to the frames of their last stored one).
    pub fn stored(&mut self, t: &Transition) {
        if self.schema.is_none() {
            self.schema = t.obs.frames.first().map(|f| f.schema());
        }
        // Keep the newest tail per actor (a resend of an older step must not replace it).
        let newer = self
            .tails
            .get(&t.actor_id)
            .is_none_or(|tail| (t.episode_id, t.step) >= (tail.episode_id, tail.step));
        if newer {
            self.tails.insert(
                t.actor_id,
                ActorTail {
                    episode_id: t.episode_id,
                    step: t.step,
                    next_obs: t.next_obs.clone(),
                },
            );
        }
    }

    /// Forgets an actor's last stored transition (its next one must bring its frames).
    pub fn forget(&mut self, actor_id: u32) {
        self.tails.remove(&actor_id);
    }

    /// Every frame the transition brings has the schema of the stored ones.
    fn check_schema(&self, w: &WireTransition) -> Result<(), WireError> {
        let mut expected = self.schema;
        for (field, frame) in w.frames() {
            let got = frame.schema();
            match expected {
                Some(want) if want != got => {
                    let source = if self.schema.is_some() {
                        "the run's frames (fixed by the first stored transition)"
                    } else {
                        "this transition's other frames"
                    };
                    return Err(WireError::new(
                        RejectReason::SchemaMismatch,
                        format!("{field}: a frame of {got}, where {source} are {want}"),
                    ));
                }
                _ => expected = Some(got),
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use types::obs::{Frame, Visual};
    use types::synthetic::SyntheticActor;
    use types::wire::{transition_from_proto, TransitionEncoder};

    fn resolve(refs: &FrameRefs, t: &Transition, enc: &mut TransitionEncoder) -> Transition {
        refs.resolve(transition_from_proto(&enc.encode(t)).unwrap())
            .unwrap()
    }

    #[test]
    fn reference_to_unknown_predecessor_is_rejected() {
        let mut actor = SyntheticActor::new(0, 1, 8, 100);
        let mut enc = TransitionEncoder::new();
        let _ = enc.encode(&actor.next_transition());
        let w = transition_from_proto(&enc.encode(&actor.next_transition())).unwrap();
        let e = FrameRefs::default().resolve(w).unwrap_err();
        assert_eq!(e.reason, RejectReason::MissingFrames);
    }

    /// A reference resolves to the stored `next_obs` itself, and a stack shares the frames
    /// it has in common with the next stack.
    #[test]
    fn references_share_the_stored_frames() {
        let mut refs = FrameRefs::default();
        let mut actor = SyntheticActor::new(0, 1, 8, 100);
        let mut enc = TransitionEncoder::new();
        let first = resolve(&refs, &actor.next_transition(), &mut enc);
        refs.stored(&first);
        let sent = actor.next_transition();
        let second = resolve(&refs, &sent, &mut enc);
        assert_eq!(second, sent);
        assert!(Arc::ptr_eq(
            &second.obs.frames[0],
            &first.next_obs.frames[0]
        ));
        assert!(Arc::ptr_eq(
            &second.obs.frames[0],
            &second.next_obs.frames[1]
        ));
    }

    /// The first stored transition fixes the frame schema; a frame of another vector length
    /// or visual kind is refused, naming both.
    #[test]
    fn frames_of_another_schema_are_refused() {
        let mut refs = FrameRefs::default();
        let mut actor = SyntheticActor::new(0, 1, 8, 100);
        let mut enc = TransitionEncoder::new();
        let sent: Vec<_> = (0..2).map(|_| actor.next_transition()).collect();
        for t in &sent {
            let t = resolve(&refs, t, &mut enc);
            refs.stored(&t);
        }
        let want = sent[0].obs.frames[0].schema();
        assert_eq!(refs.schema, Some(want));
        let reshaped = |t: &Transition, f: &dyn Fn(&mut Frame)| {
            let mut t = t.clone();
            for o in [&mut t.obs, &mut t.next_obs] {
                for frame in &mut o.frames {
                    let mut copy = (**frame).clone();
                    f(&mut copy);
                    *frame = Arc::new(copy);
                }
            }
            t.episode_id += 1;
            t
        };
        for (t, got) in [
            (
                reshaped(&sent[1], &|f| f.vector.truncate(3)),
                "octree + 3 values",
            ),
            (
                reshaped(&sent[1], &|f| f.visual = Visual::None),
                "no visual",
            ),
        ] {
            let w = transition_from_proto(&TransitionEncoder::new().encode(&t)).unwrap();
            let e = refs.resolve(w).unwrap_err();
            assert_eq!(e.reason, RejectReason::SchemaMismatch);
            assert!(
                e.message.contains(got) && e.message.contains(&want.to_string()),
                "{e}"
            );
        }
        // Before anything is stored, whatever schema comes first is taken.
        let mut other = FrameRefs::default();
        let t = reshaped(&sent[1], &|f| f.vector.truncate(3));
        let t = resolve(&other, &t, &mut TransitionEncoder::new());
        other.stored(&t);
        assert_eq!(other.schema.unwrap().vector_len, 3);
    }
}
