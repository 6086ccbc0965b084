//! The replay table, shaped like DeepMind Reverb's: it holds the items and delegates which
//! item a sample draws to a [`Selector`] and which item leaves a full table to a [`Remover`];
//! the rate limiter beside it ([`crate::limiter`]) decides when either may happen. Each
//! observation frame is stored once: items hold `Arc<Frame>`s (see [`crate::frame_refs`] for
//! how received frames come to be shared), and removing the last item that refers to a frame
//! frees it.

use std::collections::{HashMap, VecDeque};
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

/// Bytes a held frame takes: its payload and the frame's own allocation.
pub fn frame_footprint(f: &Frame) -> usize {
    frame_bytes(f) + std::mem::size_of::<Frame>() + FRAME_ALLOCATIONS_OVERHEAD
}

/// The `Arc`'s counts and the allocator's headers of a frame's three allocations.
const FRAME_ALLOCATIONS_OVERHEAD: usize = 64;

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

/// The table's limits: items, and bytes of the distinct frames they hold.
#[derive(Clone, Copy, Debug)]
pub struct Limits {
    pub items: usize,
    pub bytes: u64,
}

pub struct Table<S = Uniform, R = Fifo> {
    limits: Limits,
    items: VecDeque<Transition>,
    selector: S,
    remover: R,
    /// Each distinct frame held (by address) and how many of its items' slots refer to it.
    frames: HashMap<usize, u32>,
    /// [`frame_footprint`]s of those frames.
    bytes: u64,
    /// Items removed to keep `limits.bytes` (not counting those for `limits.items`).
    evicted_for_bytes: u64,
}

impl Table {
    /// SB3's and the service's buffer: uniform sampling, FIFO removal.
    pub fn uniform_fifo(limits: Limits, seed: u64) -> Self {
        Self::new(limits, Uniform::new(seed), Fifo)
    }
}

fn address(f: &Arc<Frame>) -> usize {
    Arc::as_ptr(f) as usize
}

impl<S: Selector, R: Remover> Table<S, R> {
    pub fn new(limits: Limits, selector: S, remover: R) -> Self {
        Self {
            limits,
            items: VecDeque::with_capacity(limits.items.min(1 << 20)),
            selector,
            remover,
            frames: HashMap::new(),
            bytes: 0,
            evicted_for_bytes: 0,
        }
    }

    /// Distinct frames held.
    pub fn frames(&self) -> usize {
        self.frames.len()
    }
    /// Bytes of the distinct frames held ([`frame_footprint`]); at most `limits.bytes` but
    /// for the newest item.
    pub fn bytes(&self) -> u64 {
        self.bytes
    }
    pub fn max_bytes(&self) -> u64 {
        self.limits.bytes
    }
    pub fn evicted_for_bytes(&self) -> u64 {
        self.evicted_for_bytes
    }

    fn hold(&mut self, t: &Transition) {
        for f in t.obs.frames.iter().chain(&t.next_obs.frames) {
            let n = self.frames.entry(address(f)).or_insert(0);
            if *n == 0 {
                self.bytes += frame_footprint(f) as u64;
            }
            *n += 1;
        }
    }

    fn release(&mut self, t: &Transition) {
        for f in t.obs.frames.iter().chain(&t.next_obs.frames) {
            let key = address(f);
            let Some(n) = self.frames.get_mut(&key) else {
                continue;
            };
            *n -= 1;
            if *n == 0 {
                self.frames.remove(&key);
                self.bytes -= frame_footprint(f) as u64;
            }
        }
    }

    /// Removes the item the remover picks among the oldest `candidates`.
    fn remove_one(&mut self, candidates: usize) {
        let i = self.remover.remove(candidates);
        if let Some(t) = self.items.remove(i) {
            self.release(&t);
        }
    }

    pub fn len(&self) -> usize {
        self.items.len()
    }
    pub fn is_empty(&self) -> bool {
        self.items.is_empty()
    }
    pub fn capacity(&self) -> usize {
        self.limits.items
    }

    /// Stores a transition, first removing what the remover picks while the table is full,
    /// then while its frames take more than the byte budget (never the new item itself).
    /// Returns the number of removed items.
    pub fn insert(&mut self, t: Transition) -> usize {
        let mut removed = 0;
        while !self.items.is_empty() && self.items.len() >= self.limits.items {
            self.remove_one(self.items.len());
            removed += 1;
        }
        self.hold(&t);
        self.items.push_back(t);
        while self.bytes > self.limits.bytes && self.items.len() > 1 {
            // Never the newest item (the last).
            self.remove_one(self.items.len() - 1);
            removed += 1;
            self.evicted_for_bytes += 1;
        }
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
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::frame_refs::FrameRefs;
    use std::collections::{HashMap, HashSet};
    use types::synthetic::SyntheticActor;
    use types::wire::{transition_from_proto, TransitionEncoder};

    fn limits(items: usize) -> Limits {
        Limits {
            items,
            bytes: u64::MAX,
        }
    }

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
        let mut table = Table::uniform_fifo(limits(10), 0);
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
        assert_eq!(table.frames(), 12);
    }

    #[test]
    fn dedup_every_sample_equals_what_was_sent() {
        let mut table = Table::uniform_fifo(limits(1000), 3);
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
        assert_eq!(table.frames(), 3 * (40 + 6));
        for s in table.sample(500) {
            assert_eq!(&s, &sent[&(s.actor_id, s.episode_id, s.step)]);
        }
    }

    /// The byte budget removes the oldest items until the distinct frames fit, and the
    /// held bytes are exactly those of the frames the remaining items refer to.
    #[test]
    fn the_byte_budget_evicts_oldest_and_counts_shared_frames_once() {
        let mut actor = SyntheticActor::new(0, 1, 8, 1000);
        let (mut refs, mut enc) = (FrameRefs::default(), TransitionEncoder::new());
        let mut probe = Table::uniform_fifo(limits(100), 0);
        feed(&mut probe, &mut refs, &mut actor, &mut enc, 1);
        // The first item holds 2 distinct frames (the reset frame repeated, the next one).
        let frame = probe.bytes() / 2;
        assert_eq!(probe.frames(), 2);
        let mut table = Table::uniform_fifo(
            Limits {
                items: 100,
                bytes: 10 * frame,
            },
            0,
        );
        let (mut refs, mut enc) = (FrameRefs::default(), TransitionEncoder::new());
        let mut actor = SyntheticActor::new(0, 1, 8, 1000);
        feed(&mut table, &mut refs, &mut actor, &mut enc, 30);
        // Item `s` refers to frames s - 1, s and s + 1: 10 frames hold the 8 newest items.
        assert_eq!(table.frames(), 10);
        assert_eq!(table.bytes(), 10 * frame);
        assert_eq!(table.len(), 8);
        assert_eq!(table.evicted_for_bytes(), 22);
        let kept: Vec<_> = table.iter().map(|t| t.step).collect();
        assert_eq!(kept, (22..30).collect::<Vec<_>>());
        let distinct: HashSet<_> = table
            .iter()
            .flat_map(|t| t.obs.frames.iter().chain(&t.next_obs.frames))
            .map(address)
            .collect();
        assert_eq!(distinct.len(), table.frames());
    }

    #[test]
    fn sampling_is_seeded() {
        let mk = || {
            let mut table = Table::uniform_fifo(limits(100), 42);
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
