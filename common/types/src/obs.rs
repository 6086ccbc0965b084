//! Observations as the environment produces them and the replay service stores them.
//!
//! One [`Frame`] is what the agent perceives at one step: the visual part (an octree or a
//! point cloud, in the arm base frame) and the 10 proprioceptive values. An [`Observation`]
//! stacks the current and the previous frame (newest first); frames are shared through `Arc`
//! so a stack and the next stack refer to the same stored frame instead of copying it.

use std::sync::Arc;

use serde::{Deserialize, Serialize};

use crate::octree::Octree;

/// Dimension of the action space: gripper, dx, dy, dz, dyaw (all in [-1, 1]).
pub const ACTION_DIM: usize = 5;
/// Proprioception: gripper state (+1 open, -1 closed), TCP xyz, 6D rotation.
pub const PROPRIO_DIM: usize = 10;
/// Privileged object state (observation kind `state`): the nearest rock's position relative
/// to the TCP (x, y, z, in the arm base frame) and its height above its resting height.
pub const OBJECT_STATE_DIM: usize = 4;
/// Bound of each object-state value (m).
pub const OBJECT_STATE_RANGE: f32 = 1.0;
/// Frames per observation (current and previous).
pub const STACK: usize = 2;

/// The `policy_version` of a transition whose action the scripted oracle chose (a
/// demonstration, `run.demo_fraction`); 0 is the random warm-up, others the learner's versions.
pub const DEMO_POLICY_VERSION: u64 = u64::MAX;

/// A point cloud in the arm base frame: `xyz` always, `rgb` in [0, 1] when colour is on.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct PointCloud {
    /// x, y, z of each point, flattened (len = 3 * n).
    pub xyz: Vec<f32>,
    /// r, g, b of each point, flattened (len = 3 * n), or empty without colour.
    pub rgb: Vec<f32>,
}

impl PointCloud {
    pub fn len(&self) -> usize {
        self.xyz.len() / 3
    }
    pub fn is_empty(&self) -> bool {
        self.xyz.is_empty()
    }
}

/// The visual part of a frame.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub enum Visual {
    Octree(Octree),
    Points(PointCloud),
    /// No visual input: proprioception (or a flat state vector) only.
    None,
}

/// What the agent perceives at one step.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Frame {
    pub visual: Visual,
    /// Proprioception, or a flat state vector for tasks without vision (e.g. Pendulum).
    pub vector: Vec<f32>,
}

impl Frame {
    pub fn schema(&self) -> FrameSchema {
        FrameSchema {
            visual: match self.visual {
                Visual::Octree(_) => "octree",
                Visual::Points(_) => "point cloud",
                Visual::None => "no visual",
            },
            vector_len: self.vector.len(),
        }
    }
}

/// The shape every frame of a run shares: its kind of visual input and its vector length.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct FrameSchema {
    pub visual: &'static str,
    pub vector_len: usize,
}

impl std::fmt::Display for FrameSchema {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{} + {} values", self.visual, self.vector_len)
    }
}

/// A stack of [`STACK`] frames, newest first. After a reset the first frame is repeated.
#[derive(Clone, Debug, PartialEq)]
pub struct Observation {
    pub frames: Vec<Arc<Frame>>,
}

impl Observation {
    /// The stack right after a reset: the first frame repeated.
    pub fn after_reset(first: Arc<Frame>, stack: usize) -> Self {
        Self {
            frames: vec![first; stack],
        }
    }

    /// The next stack: `newest` in front, the oldest frame dropped.
    pub fn push(&self, newest: Arc<Frame>) -> Self {
        let mut frames = Vec::with_capacity(self.frames.len());
        frames.push(newest);
        frames.extend(
            self.frames
                .iter()
                .take(self.frames.len().saturating_sub(1))
                .cloned(),
        );
        Self { frames }
    }

    pub fn newest(&self) -> &Arc<Frame> {
        &self.frames[0]
    }
}

/// Curriculum stages as a bit set (bit 0 Reach, 1 Touch, 2 Grasp, 3 Lift).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub struct Stages(pub u8);

impl Stages {
    pub const REACH: u8 = 1;
    pub const TOUCH: u8 = 2;
    pub const GRASP: u8 = 4;
    pub const LIFT: u8 = 8;
    pub const NAMES: [&'static str; 4] = ["reach", "touch", "grasp", "lift"];

    pub fn contains(self, bit: u8) -> bool {
        self.0 & bit != 0
    }
    /// Number of stages reached in order (0..=4).
    pub fn count(self) -> usize {
        (0..4).take_while(|i| self.0 & (1 << i) != 0).count()
    }
}

/// One environment transition as an actor streams it.
#[derive(Clone, Debug, PartialEq)]
pub struct Transition {
    pub actor_id: u32,
    pub episode_id: u64,
    /// Index of the step within its episode (0 for the first action after a reset).
    pub step: u32,
    /// Version of the policy weights that chose the action (0: random warm-up actions).
    pub policy_version: u64,
    pub obs: Observation,
    pub action: [f32; ACTION_DIM],
    pub reward: f32,
    /// A terminal state (success or failure): no bootstrapping from `next_obs`.
    pub terminated: bool,
    /// The step limit was hit: bootstrap from `next_obs`.
    pub truncated: bool,
    pub next_obs: Observation,
    /// Stages reached so far in the episode.
    pub stages: Stages,
}

#[cfg(test)]
mod tests {
    use super::*;

    fn frame(v: f32) -> Arc<Frame> {
        Arc::new(Frame {
            visual: Visual::None,
            vector: vec![v],
        })
    }

    #[test]
    fn stacking_repeats_first_frame_then_shifts() {
        let o = Observation::after_reset(frame(0.0), 2);
        assert_eq!(o.frames[0].vector, vec![0.0]);
        assert_eq!(o.frames[1].vector, vec![0.0]);
        let o = o.push(frame(1.0));
        assert_eq!(o.frames[0].vector, vec![1.0]);
        assert_eq!(o.frames[1].vector, vec![0.0]);
        let o = o.push(frame(2.0));
        assert_eq!(o.frames[0].vector, vec![2.0]);
        assert_eq!(o.frames[1].vector, vec![1.0]);
    }

    #[test]
    fn stage_count_is_in_order() {
        assert_eq!(Stages(0b0000).count(), 0);
        assert_eq!(Stages(0b0011).count(), 2);
        assert_eq!(Stages(0b0101).count(), 1);
        assert_eq!(Stages(0b1111).count(), 4);
    }
}
