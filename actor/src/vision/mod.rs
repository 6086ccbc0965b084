//! The camera and what is made of its images: RGB-D rendering, point clouds, normals, octrees.
//!
//! CONTRACT (lead): the signatures below are what the simulator calls. The bodies are a
//! placeholder until the vision work lands; the vision helper replaces them.

pub mod scene;

use std::path::{Path, PathBuf};

use common::obs::Visual;
use nalgebra::Isometry3;
use rand::Rng;

use scene::Scene;

/// A pinhole RGB-D camera. Camera frame: z forward (optical axis), x right, y down.
#[derive(Clone, Debug)]
pub struct Camera {
    /// Camera frame -> arm base frame.
    pub pose: Isometry3<f32>,
    pub width: usize,
    pub height: usize,
    pub fov_deg: f32,
}

/// Milliseconds spent in each part of one observation.
#[derive(Clone, Copy, Debug, Default)]
pub struct Timings {
    pub render_ms: f64,
    pub pointcloud_ms: f64,
    pub octree_ms: f64,
}

/// Turns a scene into the agent's visual observation; owns reusable buffers.
pub struct VisionPipeline {}

impl VisionPipeline {
    pub fn new(_cfg: &common::config::vision::VisionConfig) -> Self {
        Self {}
    }

    /// Draws this episode's camera (mount position, aim at the spawn centre).
    pub fn random_camera<R: Rng>(&self, _rng: &mut R) -> Camera {
        Camera { pose: Isometry3::identity(), width: 128, height: 128, fov_deg: 90.0 }
    }

    /// Renders the scene and builds the configured visual observation.
    pub fn observe<R: Rng>(&mut self, _scene: &Scene, _camera: &Camera, _rng: &mut R) -> (Visual, Timings) {
        (Visual::None, Timings::default())
    }
}

impl Default for VisionPipeline {
    fn default() -> Self {
        Self::new(&Default::default())
    }
}

/// Writes PNG pictures of what the agent sees (RGB, depth, octree / point cloud) into `out`.
pub fn write_pictures<R: Rng>(
    _pipeline: &mut VisionPipeline,
    _scene: &Scene,
    _camera: &Camera,
    _rng: &mut R,
    _out: &Path,
) -> anyhow::Result<Vec<PathBuf>> {
    anyhow::bail!("vision pictures not implemented yet")
}
