//! What the camera sees: triangle meshes with poses and surface colours, in the arm base
//! frame. The simulator fills a [`Scene`] every step; the renderer and the surface sampler
//! read it. Nothing here knows about rapier.

use std::sync::Arc;

use nalgebra::{Isometry3, Point3};

/// Which simulated thing a mesh belongs to (used for per-object queries and pictures).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum ObjectId {
    Terrain,
    Rock(u8),
    Robot,
}

/// A triangle mesh in its local frame, shared between episodes where possible.
#[derive(Clone, Debug, Default)]
pub struct Mesh {
    pub vertices: Vec<Point3<f32>>,
    pub triangles: Vec<[u32; 3]>,
    /// Per-vertex albedo in [0, 1] (texture baked into vertex colours); same length as `vertices`.
    pub colors: Vec<[f32; 3]>,
}

/// One mesh placed in the world.
#[derive(Clone, Debug)]
pub struct SceneObject {
    pub id: ObjectId,
    pub mesh: Arc<Mesh>,
    /// Local -> arm base frame.
    pub pose: Isometry3<f32>,
}

/// Directional sun light; no ambient term (as on the Moon).
#[derive(Clone, Copy, Debug)]
pub struct Sun {
    /// Unit direction the light travels, in the arm base frame (z component negative).
    pub direction: nalgebra::Vector3<f32>,
    /// Irradiance multiplier and colour.
    pub color: [f32; 3],
}

#[derive(Clone, Debug)]
pub struct Scene {
    pub objects: Vec<SceneObject>,
    pub sun: Sun,
}
