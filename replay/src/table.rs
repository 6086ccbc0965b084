//! The FIFO replay table. Each observation frame is stored once: items hold `Arc<Frame>`s,
//! a stack and the next stack share their common frame, consecutive transitions share
//! `next_obs`/`obs`, and evicting the last item that refers to a frame frees it.

use std::collections::{HashMap, HashSet, VecDeque};
use std::sync::Arc;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use types::obs::{Frame, FrameSchema, Observation, Transition, Visual};
use types::wire::{self, NextFrames, ObsFrames, RejectReason, WireError, WireTransition};

/// Per-actor state for resolving `obs_from_previous`: the last stored `next_obs`.
#[derive(Clone, Debug)]
struct ActorTail {
    episode_id: u64,
    step: u32,
    next_obs: Observation,
}

/// Bytes of payload a frame holds (for stats and memory accounting).
pub fn frame_bytes(f: &Frame) -> usize {
    let visual = match &f.visual {
        Visual::Octree(o) => o.keys.len() * 2 + o.features.len() * 28,
        Visual::Points(p) => (p.xyz.len() + p.rgb.len()) * 4,
        Visual::None => 0,
    };
    visual + f.vector.len() * 4
}

pub struct Table {
    capacity: usize,
    items: VecDeque<Transition>,
    tails: HashMap<u32, ActorTail>,
    rng: ChaCha8Rng,
    /// Fixed by the first stored transition: a frame of another shape is refused, so one
    /// misconfigured actor cannot put frames in the buffer that the learner cannot batch.
    schema: Option<FrameSchema>,
}

impl Table {
    pub fn new(capacity: usize, seed: u64) -> Self {
        Self {
            capacity,
            items: VecDeque::with_capacity(capacity.min(1 << 20)),
            tails: HashMap::new(),
            rng: ChaCha8Rng::seed_from_u64(seed),
            schema: None,
        }
    }

    pub fn len(&self) -> usize {
        self.items.len()
    }
    pub fn is_empty(&self) -> bool {
        self.items.is_empty()
    }
    pub fn capacity(&self) -> usize {
        self.capacity
    }

    /// Resolves frame references and stores the transition, evicting the oldest item at
    /// capacity. Returns the number of evicted items (0 or 1).
    pub fn insert(&mut self, w: WireTransition) -> Result<usize, WireError> {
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
        self.push(wire::transition_from_parts(&h, obs, next_obs))
    }

    /// The run's frame schema, once a transition is stored.
    pub fn schema(&self) -> Option<FrameSchema> {
        self.schema
    }

    /// Every frame the transition brings has the schema of the stored ones.
    fn check_schema(&self, w: &WireTransition) -> Result<(), WireError> {
        let obs = match &w.obs {
            ObsFrames::Stack(frames) => frames.as_slice(),
            ObsFrames::FromPrevious => &[],
        };
        let next = match &w.next {
            NextFrames::Newest(f) => std::slice::from_ref(f),
            NextFrames::Stack(frames) => frames.as_slice(),
        };
        let frames = obs
            .iter()
            .map(|f| ("obs", f))
            .chain(next.iter().map(|f| ("next_obs", f)));
        let mut expected = self.schema;
        for (field, frame) in frames {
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

    /// Stores an already resolved transition (also at checkpoint restore, so the actors' next
    /// transitions can still refer to the frames of their last stored one).
    pub fn push(&mut self, t: Transition) -> Result<usize, WireError> {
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
        let mut evicted = 0;
        while self.items.len() >= self.capacity {
            self.items.pop_front();
            evicted += 1;
        }
        self.items.push_back(t);
        Ok(evicted)
    }

    /// `n` items drawn uniformly with replacement (clones share the stored frames).
    pub fn sample(&mut self, n: usize) -> Vec<Transition> {
        if self.items.is_empty() {
            return Vec::new();
        }
        (0..n)
            .map(|_| self.items[self.rng.random_range(0..self.items.len())].clone())
            .collect()
    }

    pub fn iter(&self) -> impl Iterator<Item = &Transition> {
        self.items.iter()
    }

    /// Distinct frames held and their payload bytes (O(size): call sparingly).
    pub fn frame_census(&self) -> (usize, usize) {
        let mut seen: HashSet<*const Frame> = HashSet::with_capacity(self.items.len() * 2);
        let mut bytes = 0;
        for t in &self.items {
            for f in t.obs.frames.iter().chain(&t.next_obs.frames) {
                if seen.insert(Arc::as_ptr(f)) {
                    bytes += frame_bytes(f);
                }
            }
        }
        (seen.len(), bytes)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use types::synthetic::SyntheticActor;
    use types::wire::{transition_from_proto, TransitionEncoder};

    fn feed(
        table: &mut Table,
        actor: &mut SyntheticActor,
        enc: &mut TransitionEncoder,
        n: usize,
    ) -> Vec<Transition> {
        (0..n)
            .map(|_| {
                let t = actor.next_transition();
                table
                    .insert(transition_from_proto(&enc.encode(&t)).unwrap())
                    .unwrap();
                t
            })
            .collect()
    }

    #[test]
    fn fifo_evicts_oldest_and_frees_frames() {
        let mut table = Table::new(10, 0);
        let mut actor = SyntheticActor::new(0, 1, 8, 1000);
        let sent = feed(&mut table, &mut actor, &mut TransitionEncoder::new(), 25);
        assert_eq!(table.len(), 10);
        let kept: Vec<_> = table.iter().map(|t| t.step).collect();
        assert_eq!(kept, (15..25).collect::<Vec<_>>());
        for (stored, sent) in table.iter().zip(&sent[15..]) {
            assert_eq!(stored, sent);
        }
        // Steps 15..24 refer to frames 14..=25 only: evicted items freed the older ones.
        assert_eq!(table.frame_census().0, 12);
    }

    #[test]
    fn dedup_every_sample_equals_what_was_sent() {
        let mut table = Table::new(1000, 3);
        let mut sent = HashMap::new();
        let mut enc = TransitionEncoder::new();
        for a in 0..3 {
            let mut actor = SyntheticActor::new(a, 9, 16, 7);
            for t in feed(&mut table, &mut actor, &mut enc, 40) {
                sent.insert((t.actor_id, t.episode_id, t.step), t);
            }
        }
        // Per actor: one new frame per step plus one reset frame for each of 6 episodes.
        assert_eq!(table.frame_census().0, 3 * (40 + 6));
        for s in table.sample(500) {
            assert_eq!(&s, &sent[&(s.actor_id, s.episode_id, s.step)]);
        }
    }

    #[test]
    fn reference_to_unknown_predecessor_is_rejected_and_nothing_stored() {
        let mut table = Table::new(10, 0);
        let mut actor = SyntheticActor::new(0, 1, 8, 100);
        let mut enc = TransitionEncoder::new();
        let _ = enc.encode(&actor.next_transition());
        let w = transition_from_proto(&enc.encode(&actor.next_transition())).unwrap();
        let e = table.insert(w).unwrap_err();
        assert_eq!(e.reason, types::wire::RejectReason::MissingFrames);
        assert!(table.is_empty());
    }

    /// The first stored transition fixes the frame schema; a frame of another vector length
    /// or visual kind is refused, naming both, and nothing is stored.
    #[test]
    fn frames_of_another_schema_are_refused() {
        let mut table = Table::new(10, 0);
        let mut actor = SyntheticActor::new(0, 1, 8, 100);
        let sent = feed(&mut table, &mut actor, &mut TransitionEncoder::new(), 2);
        let want = sent[0].obs.frames[0].schema();
        assert_eq!(table.schema(), Some(want));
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
            let e = table.insert(w).unwrap_err();
            assert_eq!(e.reason, types::wire::RejectReason::SchemaMismatch);
            assert!(
                e.message.contains(got) && e.message.contains(&want.to_string()),
                "{e}"
            );
            assert_eq!(table.len(), 2);
        }
        // A fresh table takes whatever schema comes first.
        let mut other = Table::new(10, 0);
        let t = reshaped(&sent[1], &|f| f.vector.truncate(3));
        other
            .insert(transition_from_proto(&TransitionEncoder::new().encode(&t)).unwrap())
            .unwrap();
        assert_eq!(other.schema().unwrap().vector_len, 3);
    }

    #[test]
    fn sampling_is_seeded() {
        let mk = || {
            let mut table = Table::new(100, 42);
            let mut actor = SyntheticActor::new(0, 1, 4, 10);
            feed(&mut table, &mut actor, &mut TransitionEncoder::new(), 50);
            table
                .sample(20)
                .into_iter()
                .map(|t| (t.episode_id, t.step))
                .collect::<Vec<_>>()
        };
        assert_eq!(mk(), mk());
    }
}
