//! The replay table, shaped like DeepMind Reverb's: it holds the items and delegates which
//! item a sample draws to a [`Selector`] and which item leaves a full table to a [`Remover`];
//! the rate limiter beside it ([`crate::limiter`]) decides when either may happen. Each
//! observation frame is stored once: items hold `Arc<Frame>`s (see [`crate::frame_refs`] for
//! how received frames come to be shared), and removing the last item that refers to a frame
//! frees it.

use std::collections::{HashSet, VecDeque};
use std::sync::Arc;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use types::obs::{Frame, Transition, Visual};

/// Bytes of payload a frame holds (for stats and memory accounting).
pub fn frame_bytes(f: &Frame) -> usize {
    let visual = match &f.visual {
        Visual::Octree(o) => o.keys.len() * 2 + o.features.len() * 28,
        Visual::Points(p) => (p.xyz.len() + p.rgb.len()) * 4,
        Visual::None => 0,
    };
    visual + f.vector.len() * 4
}

/// Which item a sample draws (Reverb's selector). `select(len)` is called once per sampled
/// item, with `len >= 1` the number of items held, oldest first, and returns an index in
/// `0..len`; items are drawn with replacement, and the table tells the selector nothing of
/// inserts or removals, so it keeps no per-item state.
pub trait Selector {
    fn select(&mut self, len: usize) -> usize;
}

/// Which item leaves a full table (Reverb's remover). `remove(len)` is called before an
/// insert while the table holds `len >= capacity` items, oldest first, and returns the index
/// in `0..len` of the item to remove.
pub trait Remover {
    fn remove(&mut self, len: usize) -> usize;
}

/// Every held item equally likely, from a seeded generator (runs with one seed sample alike).
pub struct Uniform(ChaCha8Rng);

impl Uniform {
    pub fn new(seed: u64) -> Self {
        Self(ChaCha8Rng::seed_from_u64(seed))
    }
}

impl Selector for Uniform {
    fn select(&mut self, len: usize) -> usize {
        self.0.random_range(0..len)
    }
}

/// First in, first out: the oldest item leaves.
pub struct Fifo;

impl Remover for Fifo {
    fn remove(&mut self, _len: usize) -> usize {
        0
    }
}

pub struct Table<S = Uniform, R = Fifo> {
    capacity: usize,
    items: VecDeque<Transition>,
    selector: S,
    remover: R,
}

impl Table {
    /// SB3's and the service's buffer: uniform sampling, FIFO removal.
    pub fn uniform_fifo(capacity: usize, seed: u64) -> Self {
        Self::new(capacity, Uniform::new(seed), Fifo)
    }
}

impl<S: Selector, R: Remover> Table<S, R> {
    pub fn new(capacity: usize, selector: S, remover: R) -> Self {
        Self {
            capacity,
            items: VecDeque::with_capacity(capacity.min(1 << 20)),
            selector,
            remover,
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

    /// Stores a transition, first removing what the remover picks while the table is full.
    /// Returns the number of removed items (0 or 1).
    pub fn insert(&mut self, t: Transition) -> usize {
        let mut removed = 0;
        while !self.items.is_empty() && self.items.len() >= self.capacity {
            let i = self.remover.remove(self.items.len());
            self.items.remove(i);
            removed += 1;
        }
        self.items.push_back(t);
        removed
    }

    /// `n` items the selector picks (clones share the stored frames); none from an empty table.
    pub fn sample(&mut self, n: usize) -> Vec<Transition> {
        if self.items.is_empty() {
            return Vec::new();
        }
        (0..n)
            .map(|_| self.items[self.selector.select(self.items.len())].clone())
            .collect()
    }

    /// The items, oldest first.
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
    use crate::frame_refs::FrameRefs;
    use std::collections::HashMap;
    use types::synthetic::SyntheticActor;
    use types::wire::{transition_from_proto, TransitionEncoder};

    /// Sends `n` transitions of `actor` through the wire encoding into `table`.
    fn feed(
        table: &mut Table,
        refs: &mut FrameRefs,
        actor: &mut SyntheticActor,
        enc: &mut TransitionEncoder,
        n: usize,
    ) -> Vec<Transition> {
        (0..n)
            .map(|_| {
                let t = actor.next_transition();
                let stored = refs
                    .resolve(transition_from_proto(&enc.encode(&t)).unwrap())
                    .unwrap();
                refs.stored(&stored);
                table.insert(stored);
                t
            })
            .collect()
    }

    #[test]
    fn fifo_evicts_oldest_and_frees_frames() {
        let mut table = Table::uniform_fifo(10, 0);
        let mut actor = SyntheticActor::new(0, 1, 8, 1000);
        let mut refs = FrameRefs::default();
        let sent = feed(
            &mut table,
            &mut refs,
            &mut actor,
            &mut TransitionEncoder::new(),
            25,
        );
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
        let mut table = Table::uniform_fifo(1000, 3);
        let mut refs = FrameRefs::default();
        let mut sent = HashMap::new();
        let mut enc = TransitionEncoder::new();
        for a in 0..3 {
            let mut actor = SyntheticActor::new(a, 9, 16, 7);
            for t in feed(&mut table, &mut refs, &mut actor, &mut enc, 40) {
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
    fn sampling_is_seeded() {
        let mk = || {
            let mut table = Table::uniform_fifo(100, 42);
            let mut actor = SyntheticActor::new(0, 1, 4, 10);
            let (mut refs, mut enc) = (FrameRefs::default(), TransitionEncoder::new());
            feed(&mut table, &mut refs, &mut actor, &mut enc, 50);
            table
                .sample(20)
                .into_iter()
                .map(|t| (t.episode_id, t.step))
                .collect::<Vec<_>>()
        };
        assert_eq!(mk(), mk());
    }
}
