//! An in-process replay buffer: FIFO of fixed capacity, uniform sampling with replacement
//! (SB3's `ReplayBuffer`). Serves Pendulum, the benchmark and tests through [`BatchSource`].

use anyhow::{bail, Result};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use transport::BatchSource;
use types::obs::Transition;

#[derive(Clone, Debug)]
pub struct ReplayBuffer {
    capacity: usize,
    items: Vec<Transition>,
    /// Where the next insert goes once full (the oldest item).
    next: usize,
    rng: ChaCha8Rng,
}

impl ReplayBuffer {
    pub fn new(capacity: usize, seed: u64) -> Self {
        assert!(capacity > 0, "replay buffer capacity must be positive");
        Self {
            capacity,
            items: Vec::with_capacity(capacity.min(1 << 16)),
            next: 0,
            rng: ChaCha8Rng::seed_from_u64(seed),
        }
    }

    /// Inserts a transition, overwriting the oldest one when full.
    pub fn push(&mut self, t: Transition) {
        if self.items.len() < self.capacity {
            self.items.push(t);
        } else {
            self.items[self.next] = t;
            self.next = (self.next + 1) % self.capacity;
        }
    }

    pub fn len(&self) -> usize {
        self.items.len()
    }

    pub fn is_empty(&self) -> bool {
        self.items.is_empty()
    }
}

impl BatchSource for ReplayBuffer {
    fn sample(&mut self, batch_size: usize) -> Result<Vec<Transition>> {
        if self.items.is_empty() {
            bail!("cannot sample from an empty replay buffer");
        }
        let n = self.items.len();
        Ok((0..batch_size)
            .map(|_| self.items[self.rng.random_range(0..n)].clone())
            .collect())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::sync::Arc;
    use types::obs::{Frame, Observation, Visual};

    fn t(reward: f32) -> Transition {
        let obs = Observation::after_reset(
            Arc::new(Frame {
                visual: Visual::None,
                vector: vec![reward],
            }),
            1,
        );
        Transition {
            actor_id: 0,
            episode_id: 0,
            step: 0,
            policy_version: 0,
            obs: obs.clone(),
            action: [0.0; 5],
            reward,
            terminated: false,
            truncated: false,
            next_obs: obs,
            stages: Default::default(),
        }
    }

    #[test]
    fn fifo_overwrites_oldest_and_samples_uniformly() {
        let mut b = ReplayBuffer::new(3, 0);
        assert!(b.sample(1).is_err());
        for r in 0..5 {
            b.push(t(r as f32));
        }
        assert_eq!(b.len(), 3);
        let mut counts = [0usize; 5];
        for x in b.sample(3000).unwrap() {
            counts[x.reward as usize] += 1;
        }
        assert_eq!(&counts[..2], &[0, 0], "oldest two were overwritten");
        assert!(
            counts[2..].iter().all(|&c| (800..1200).contains(&c)),
            "{counts:?}"
        );
    }
}
