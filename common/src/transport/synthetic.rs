//! Seeded synthetic episodes with realistic octree frames, for benchmarks and tests of the
//! transports and the replay service (no simulator needed).

use std::sync::Arc;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::obs::{Frame, Observation, Stages, Transition, Visual, ACTION_DIM, PROPRIO_DIM, STACK};
use crate::octree::{Octree, CHANNELS, RESOLUTION};

/// A random octree frame with `leaves` occupied leaves (distinct sorted keys).
pub fn octree_frame(rng: &mut impl Rng, leaves: usize) -> Frame {
    let total = RESOLUTION * RESOLUTION * RESOLUTION;
    let leaves = leaves.min(total);
    // Floyd's sampling of distinct keys, then sort.
    let mut keys: Vec<u16> = Vec::with_capacity(leaves);
    let mut taken = vec![false; total];
    for j in total - leaves..total {
        let t = rng.random_range(0..=j);
        let k = if taken[t] { j } else { t };
        taken[k] = true;
        keys.push(k as u16);
    }
    keys.sort_unstable();
    let features = (0..leaves).map(|_| std::array::from_fn::<f32, CHANNELS, _>(|_| rng.random_range(-1.0..1.0))).collect();
    let vector = (0..PROPRIO_DIM).map(|_| rng.random_range(-1.0..1.0)).collect();
    Frame { visual: Visual::Octree(Octree { keys, features }), vector }
}

/// Generates the transitions of successive episodes of one actor, sharing frames the way
/// the environment does (`next_obs` of step t is `obs` of step t + 1).
pub struct SyntheticActor {
    rng: ChaCha8Rng,
    pub actor_id: u32,
    pub leaves: usize,
    pub episode_len: u32,
    episode: u64,
    step: u32,
    obs: Observation,
}

impl SyntheticActor {
    pub fn new(actor_id: u32, seed: u64, leaves: usize, episode_len: u32) -> Self {
        let mut rng = ChaCha8Rng::seed_from_u64(seed ^ ((actor_id as u64) << 32));
        let first = Arc::new(octree_frame(&mut rng, leaves));
        Self { rng, actor_id, leaves, episode_len: episode_len.max(1), episode: 0, step: 0, obs: Observation::after_reset(first, STACK) }
    }

    /// The next transition; starts a new episode after `episode_len` steps.
    pub fn next_transition(&mut self) -> Transition {
        let newest = Arc::new(octree_frame(&mut self.rng, self.leaves));
        let next_obs = self.obs.push(newest);
        let truncated = self.step + 1 == self.episode_len;
        let action = std::array::from_fn::<f32, ACTION_DIM, _>(|_| self.rng.random_range(-1.0..1.0));
        let t = Transition {
            actor_id: self.actor_id,
            episode_id: self.episode,
            step: self.step,
            policy_version: 0,
            obs: self.obs.clone(),
            action,
            reward: self.rng.random_range(-1.0..1.0),
            terminated: false,
            truncated,
            next_obs: next_obs.clone(),
            stages: Stages(Stages::REACH),
        };
        if truncated {
            self.episode += 1;
            self.step = 0;
            let first = Arc::new(octree_frame(&mut self.rng, self.leaves));
            self.obs = Observation::after_reset(first, STACK);
        } else {
            self.step += 1;
            self.obs = next_obs;
        }
        t
    }
}
