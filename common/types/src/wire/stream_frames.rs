//! The frame cache of one `SampleStream`, kept alike on both ends: the frames the stream
//! delivered are numbered 0, 1, … in the order they were sent, and the oldest are dropped once
//! their encoded sizes exceed the budget the learner named (`SampleRequest.frame_cache_mib`).
//! The service sends a frame the learner still holds as its number (`Batch.cached_frames`)
//! instead of its bytes. Both ends resolve a reply's numbers before they admit its new frames,
//! so they always agree; a new stream starts empty.

use std::collections::{HashMap, VecDeque};
use std::sync::Arc;

use super::frame::frame_len;
use crate::obs::Frame;

/// The numbering and the FIFO byte budget both ends keep.
#[derive(Debug)]
struct Ledger {
    budget: usize,
    held: usize,
    next: u64,
    order: VecDeque<(u64, usize)>,
}

impl Ledger {
    fn new(budget: usize) -> Self {
        Self {
            budget,
            held: 0,
            next: 0,
            order: VecDeque::new(),
        }
    }

    /// Numbers the next frame sent, of `bytes`; also the numbers it pushes out (its own when
    /// it alone exceeds the budget).
    fn admit(&mut self, bytes: usize) -> (u64, Vec<u64>) {
        let n = self.next;
        self.next += 1;
        self.order.push_back((n, bytes));
        self.held += bytes;
        let mut evicted = Vec::new();
        while self.held > self.budget {
            let Some((old, b)) = self.order.pop_front() else {
                break;
            };
            self.held -= b;
            evicted.push(old);
        }
        (n, evicted)
    }
}

fn key(f: &Arc<Frame>) -> usize {
    Arc::as_ptr(f) as usize
}

/// The service's end: which stored frames the learner holds, by identity. It keeps them alive
/// while they are held, so no other frame can take a held one's address.
#[derive(Debug)]
pub struct SentFrames {
    ledger: Ledger,
    numbers: HashMap<usize, u64>,
    frames: HashMap<u64, Arc<Frame>>,
}

impl SentFrames {
    pub fn new(budget_bytes: usize) -> Self {
        Self {
            ledger: Ledger::new(budget_bytes),
            numbers: HashMap::new(),
            frames: HashMap::new(),
        }
    }

    /// The number of `frame` if the learner holds it.
    pub fn number_of(&self, frame: &Arc<Frame>) -> Option<u64> {
        self.numbers.get(&key(frame)).copied()
    }

    /// Notes `frame` as sent (after the reply's references were decided).
    pub fn admit(&mut self, frame: &Arc<Frame>) {
        let (n, evicted) = self.ledger.admit(frame_len(frame));
        self.numbers.insert(key(frame), n);
        self.frames.insert(n, frame.clone());
        for old in evicted {
            if let Some(f) = self.frames.remove(&old) {
                self.numbers.remove(&key(&f));
            }
        }
    }

    pub fn len(&self) -> usize {
        self.frames.len()
    }

    pub fn is_empty(&self) -> bool {
        self.frames.is_empty()
    }
}

/// The learner's end: the frames it holds, by number.
#[derive(Debug)]
pub struct ReceivedFrames {
    ledger: Ledger,
    frames: HashMap<u64, Arc<Frame>>,
}

impl ReceivedFrames {
    pub fn new(budget_bytes: usize) -> Self {
        Self {
            ledger: Ledger::new(budget_bytes),
            frames: HashMap::new(),
        }
    }

    pub fn get(&self, number: u64) -> Option<Arc<Frame>> {
        self.frames.get(&number).cloned()
    }

    /// Keeps a frame that arrived (after the reply's references were resolved).
    pub fn admit(&mut self, frame: Arc<Frame>) {
        let (n, evicted) = self.ledger.admit(frame_len(&frame));
        self.frames.insert(n, frame);
        for old in evicted {
            self.frames.remove(&old);
        }
    }

    pub fn len(&self) -> usize {
        self.frames.len()
    }

    pub fn is_empty(&self) -> bool {
        self.frames.is_empty()
    }
}

#[cfg(test)]
mod tests {
    use prost::Message;
    use proto::v1 as pb;
    use rand::{Rng, SeedableRng};

    use super::*;
    use crate::obs::Transition;
    use crate::synthetic::SyntheticActor;
    use crate::wire::{decode_batch_with, decode_sample_response_with, SampleReply};

    /// Transitions sharing frames the way the table's do (consecutive steps share `Arc`s).
    fn pool(n: usize) -> Vec<Transition> {
        let mut a = SyntheticActor::new(1, 3, 20, 8);
        (0..n).map(|_| a.next_transition()).collect()
    }

    /// Replies of random batches from `pool` through both ends' ledgers of `budget` bytes:
    /// every decoded batch equals what was sent, through the direct decoder and through
    /// prost; returns the bytes sent with the cache and without.
    fn stream(pool: &[Transition], budget: usize, replies: usize, seed: u64) -> (usize, usize) {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let (mut sent, mut direct, mut prost) = (
            SentFrames::new(budget),
            ReceivedFrames::new(budget),
            ReceivedFrames::new(budget),
        );
        let (mut with, mut without) = (0, 0);
        for _ in 0..replies {
            let batch: Vec<Transition> = (0..rng.random_range(1..12))
                .map(|_| pool[rng.random_range(0..pool.len())].clone())
                .collect();
            let reply = SampleReply::batch_with(9, &batch, None, Some(&mut sent));
            let mut buf = Vec::with_capacity(reply.encoded_len());
            reply.encode(&mut buf);
            assert_eq!(buf.len(), reply.encoded_len());
            with += buf.len();
            without += SampleReply::batch(9, &batch, None).encoded_len();
            let (id, got) = decode_sample_response_with(&buf, Some(&mut direct)).unwrap();
            assert_eq!((id, got.unwrap()), (9, batch.clone()));
            let resp = pb::SampleResponse::decode(buf.as_slice()).unwrap();
            let got = decode_batch_with(&resp.batch.unwrap(), Some(&mut prost)).unwrap();
            assert_eq!(got, batch);
        }
        assert_eq!((direct.len(), prost.len()), (sent.len(), sent.len()));
        (with, without)
    }

    #[test]
    fn both_ends_agree_under_eviction_and_held_frames_cross_once() {
        let pool = pool(60);
        let frame = frame_len(&pool[0].obs.frames[0]);
        // Room for everything: each distinct frame crosses once.
        let (with, without) = stream(&pool, 64 << 20, 200, 1);
        assert!(
            with * 5 < without,
            "{with} bytes with the cache, {without} without"
        );
        // A few frames' room (eviction on nearly every reply), one frame's, none.
        for budget in [7 * frame, frame, 1] {
            stream(&pool, budget, 200, 2);
        }
    }

    #[test]
    fn a_number_the_reader_does_not_hold_is_an_error() {
        let pool = pool(10);
        let mut sent = SentFrames::new(64 << 20);
        let first = SampleReply::batch_with(1, &pool[..2], None, Some(&mut sent));
        let mut buf = Vec::new();
        first.encode(&mut buf);
        let again = SampleReply::batch_with(2, &pool[..2], None, Some(&mut sent));
        let mut second = Vec::new();
        again.encode(&mut second);
        // The first reply never arrived at this reader: the second one's numbers are unknown.
        let mut fresh = ReceivedFrames::new(64 << 20);
        let e = decode_sample_response_with(&second, Some(&mut fresh))
            .unwrap()
            .1
            .unwrap_err();
        assert!(e.contains("is not held"), "{e}");
        // Without a cache at all.
        let e = crate::wire::decode_sample_response(&second)
            .unwrap()
            .1
            .unwrap_err();
        assert!(e.contains("no frame cache"), "{e}");
    }
}
