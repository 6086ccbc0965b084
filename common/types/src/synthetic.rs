//! Seeded synthetic episodes with realistic frames (octrees, point clouds or flat state
//! vectors), for benchmarks and tests of the transports and the replay service (no simulator
//! needed).

use std::sync::Arc;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::obs::{
    Frame, Observation, PointCloud, Stages, Transition, Visual, ACTION_DIM, OBJECT_STATE_DIM,
    PROPRIO_DIM, STACK,
};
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
    let features = (0..leaves)
        .map(|_| std::array::from_fn::<f32, CHANNELS, _>(|_| rng.random_range(-1.0..1.0)))
        .collect();
    let vector = (0..PROPRIO_DIM)
        .map(|_| rng.random_range(-1.0..1.0))
        .collect();
    Frame {
        visual: Visual::Octree(Octree { keys, features }),
        vector,
    }
}

/// What a synthetic frame carries: the observation kinds the presets send.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum FrameKind {
    /// An octree with this many occupied leaves (about 300 for the default camera).
    Octree { leaves: usize },
    /// A coloured point cloud (xyz and rgb) of this many points (`env.vision.points`).
    Points { points: usize },
    /// No visual input: proprioception and this many more values (the object state of
    /// `state`; the estimate and the privileged state of `estimated_state`).
    Flat { extra: usize },
}

impl FrameKind {
    /// `vision_fast`'s frame: proprioception, the perception estimate and the privileged state.
    pub const ESTIMATED_STATE: Self = Self::Flat {
        extra: 2 * OBJECT_STATE_DIM,
    };
}

/// `octree, 300 leaves`, `point cloud, 1024 points (xyz + rgb)`, `flat, 18 values`.
impl std::fmt::Display for FrameKind {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Self::Octree { leaves } => write!(f, "octree, {leaves} leaves"),
            Self::Points { points } => write!(f, "point cloud, {points} points (xyz + rgb)"),
            Self::Flat { extra } => write!(f, "flat, {} values", PROPRIO_DIM + extra),
        }
    }
}

/// A random frame of `kind`.
pub fn frame(rng: &mut impl Rng, kind: FrameKind) -> Frame {
    fn uniform(rng: &mut impl Rng, n: usize) -> Vec<f32> {
        (0..n).map(|_| rng.random_range(-1.0..1.0)).collect()
    }
    match kind {
        FrameKind::Octree { leaves } => octree_frame(rng, leaves),
        FrameKind::Points { points } => Frame {
            visual: Visual::Points(PointCloud {
                xyz: uniform(rng, 3 * points),
                rgb: uniform(rng, 3 * points),
            }),
            vector: uniform(rng, PROPRIO_DIM),
        },
        FrameKind::Flat { extra } => Frame {
            visual: Visual::None,
            vector: uniform(rng, PROPRIO_DIM + extra),
        },
    }
}

/// Generates the transitions of successive episodes of one actor, sharing frames the way
/// the environment does (`next_obs` of step t is `obs` of step t + 1).
pub struct SyntheticActor {
    rng: ChaCha8Rng,
    pub actor_id: u32,
    pub frames: FrameKind,
    pub episode_len: u32,
    episode: u64,
    step: u32,
    obs: Observation,
}

impl SyntheticActor {
    /// An actor sending octree frames of `leaves` occupied leaves.
    pub fn new(actor_id: u32, seed: u64, leaves: usize, episode_len: u32) -> Self {
        Self::with_frames(actor_id, seed, FrameKind::Octree { leaves }, episode_len)
    }

    pub fn with_frames(actor_id: u32, seed: u64, frames: FrameKind, episode_len: u32) -> Self {
        let mut rng = ChaCha8Rng::seed_from_u64(seed ^ ((actor_id as u64) << 32));
        let first = Arc::new(frame(&mut rng, frames));
        Self {
            rng,
            actor_id,
            frames,
            episode_len: episode_len.max(1),
            episode: 0,
            step: 0,
            obs: Observation::after_reset(first, STACK),
        }
    }

    /// The next transition; starts a new episode after `episode_len` steps.
    pub fn next_transition(&mut self) -> Transition {
        let newest = Arc::new(frame(&mut self.rng, self.frames));
        let next_obs = self.obs.push(newest);
        let truncated = self.step + 1 == self.episode_len;
        let action =
            std::array::from_fn::<f32, ACTION_DIM, _>(|_| self.rng.random_range(-1.0..1.0));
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
            let first = Arc::new(frame(&mut self.rng, self.frames));
            self.obs = Observation::after_reset(first, STACK);
        } else {
            self.step += 1;
            self.obs = next_obs;
        }
        t
    }
}

/// A policy export of about `bytes` bytes (one f32 tensor `w`) that carries `stamp` in its
/// policy metadata: what benchmarks and tests publish in place of a trained policy. Exports of
/// one size have one layout, so the replay service accepts them like a run's versions.
pub fn policy_export(bytes: usize, stamp: u64) -> Vec<u8> {
    use crate::policy_export::META_KEY;
    let n = (bytes / 4).max(1);
    let data: Vec<u8> = (0..n)
        .flat_map(|i| ((i % 251) as f32 / 251.0).to_le_bytes())
        .collect();
    let view = safetensors::tensor::TensorView::new(safetensors::Dtype::F32, vec![n], &data)
        .expect("shape matches the data");
    let meta = serde_json::json!({"synthetic": true, "stamp": stamp}).to_string();
    let metadata = std::collections::HashMap::from([(META_KEY.to_string(), meta)]);
    safetensors::serialize([("w", view)], Some(metadata)).expect("serialise a synthetic export")
}

/// The stamp of a [`policy_export`].
pub fn export_stamp(bytes: &[u8]) -> Option<u64> {
    let (_, header) = safetensors::SafeTensors::read_metadata(bytes).ok()?;
    let meta = header
        .metadata()
        .as_ref()?
        .get(crate::policy_export::META_KEY)?;
    serde_json::from_str::<serde_json::Value>(meta).ok()?["stamp"].as_u64()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn each_frame_kind_has_its_shape() {
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let f = frame(&mut rng, FrameKind::Points { points: 7 });
        match &f.visual {
            Visual::Points(p) => assert_eq!((p.xyz.len(), p.rgb.len()), (21, 21)),
            v => panic!("{v:?}"),
        }
        let f = frame(&mut rng, FrameKind::ESTIMATED_STATE);
        assert_eq!((&f.visual, f.vector.len()), (&Visual::None, 18));
        let mut a = SyntheticActor::with_frames(0, 1, FrameKind::Flat { extra: 4 }, 3);
        assert_eq!(a.next_transition().obs.newest().vector.len(), 14);
    }

    #[test]
    fn synthetic_exports_are_policy_exports_with_their_stamp() {
        let bytes = super::policy_export(1000, 42);
        let layout = crate::policy_export::PolicyLayout::of_export(&bytes).unwrap();
        let again = crate::policy_export::PolicyLayout::of_export(&super::policy_export(1000, 7));
        assert_eq!(layout.mismatch(&again.unwrap()), None);
        assert_eq!(super::export_stamp(&bytes), Some(42));
    }
}
