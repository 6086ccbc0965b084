//! The camera and what is made of its images: RGB-D rendering, point clouds, normals, octrees.
//!
//! Per observation ([`VisionPipeline::observe`]): rasterise the [`Scene`] (depth + sun-lit
//! colour) -> Gaussian depth noise -> back-project, base frame, crop to the observation cube
//! -> colour noise -> either normals + octree, or a fixed-size point cloud (surface sampling,
//! random subset or farthest point sampling). All randomness comes from the caller's RNG.

pub mod camera;
pub mod cloud;
pub mod clusters;
pub mod noise;
pub mod normals;
pub mod pictures;
pub mod raster;
pub mod sampling;
pub mod scene;
pub mod synthetic;

use std::path::{Path, PathBuf};
use std::time::Instant;

use nalgebra::{Isometry3, Point3};
use rand::Rng;
use rand_distr::StandardNormal;
use types::config::vision::{Acquisition, NormalMethod, ObservationKind, VisionConfig};
use types::obs::{PointCloud, Visual};
use types::octree::{Octree, OctreeBuilder, Volume};

use cloud::Cloud;
use noise::NoiseRng;
use raster::Rasterizer;
use scene::Scene;

/// Depth tolerance (m) of the visibility test of surface samples against the depth image.
const SURFACE_VISIBILITY_TOLERANCE: f32 = 0.01;

/// A pinhole RGB-D camera. Camera frame: z forward (optical axis), x right, y down.
#[derive(Clone, Debug)]
pub struct Camera {
    /// Camera frame -> arm base frame.
    pub pose: Isometry3<f32>,
    pub width: usize,
    pub height: usize,
    pub intrinsics: camera::Intrinsics,
}

/// Milliseconds spent in each part of one observation.
#[derive(Clone, Copy, Debug, Default)]
pub struct Timings {
    pub render_ms: f64,
    /// Back-projection and crop (and the point sampling of a point-cloud observation).
    pub pointcloud_ms: f64,
    pub normals_ms: f64,
    pub octree_ms: f64,
}

/// Turns a scene into the agent's visual observation; owns reusable buffers.
pub struct VisionPipeline {
    cfg: VisionConfig,
    volume: Volume,
    raster: Rasterizer,
    /// Depth with sensor noise (what the agent's cloud is made of); `raster.depth` is clean.
    depth: Vec<f32>,
    cloud: Cloud,
    builder: OctreeBuilder,
    indices: Vec<u32>,
    scratch: Vec<[f32; 3]>,
    scratch_colors: Vec<[f32; 3]>,
}

impl VisionPipeline {
    /// A pipeline for `cfg` (assumed validated: see `VisionConfig::validate`).
    pub fn new(cfg: &types::config::vision::VisionConfig) -> Self {
        Self {
            volume: Volume {
                min: cfg.volume_min,
                edge: cfg.volume_edge,
            },
            cfg: cfg.clone(),
            raster: Rasterizer::default(),
            depth: Vec::new(),
            cloud: Cloud::default(),
            builder: OctreeBuilder::default(),
            indices: Vec::new(),
            scratch: Vec::new(),
            scratch_colors: Vec::new(),
        }
    }

    pub fn config(&self) -> &VisionConfig {
        &self.cfg
    }

    /// The observation cube.
    pub fn volume(&self) -> &Volume {
        &self.volume
    }

    /// Draws this episode's camera (mount position, aim at the spawn centre).
    pub fn random_camera<R: Rng>(&self, rng: &mut R) -> Camera {
        let i = if self.cfg.randomize_camera {
            rng.random_range(0..self.cfg.mounts.len())
        } else {
            self.cfg.fixed_mount
        };
        self.camera_at(i)
    }

    /// The camera at mount `i`, aimed at the target.
    pub fn camera_at(&self, i: usize) -> Camera {
        let c = &self.cfg;
        Camera::look_at(
            Point3::from(c.mounts[i]),
            Point3::from(c.target),
            c.width,
            c.height,
            c.fov_deg,
        )
    }

    /// Renders the scene and builds the configured visual observation.
    pub fn observe<R: Rng>(
        &mut self,
        scene: &Scene,
        camera: &Camera,
        rng: &mut R,
    ) -> (Visual, Timings) {
        let mut t = Timings::default();
        if !self.cfg.observation.renders() {
            return (Visual::None, t);
        }
        let mut noise = NoiseRng::new(rng.random());
        let start = Instant::now();
        self.render(scene, camera, &mut noise);
        t.render_ms = ms_since(start);
        let visual = if let (ObservationKind::PointCloud, Acquisition::Surface) =
            (self.cfg.rendered_visual(), self.cfg.acquisition)
        {
            let start = Instant::now();
            let pc = self.point_cloud(scene, camera, &mut noise);
            t.pointcloud_ms = ms_since(start);
            Visual::Points(pc)
        } else {
            let start = Instant::now();
            self.crop_own_render(camera, &mut noise);
            t.pointcloud_ms = ms_since(start);
            self.visual_of_cloud(camera, &mut noise, &mut t)
        };
        (visual, t)
    }

    /// The configured visual observation of a depth image (m along the optical axis; no
    /// return: any value outside [near, far]) and its colours, seen by `camera`: what a real
    /// camera's frame gives (the policy server). No noise is added: the sensor has its own.
    /// Surface sampling needs the scene's meshes: with `acquisition = "surface"` it is `None`.
    pub fn observe_images<R: Rng>(
        &mut self,
        depth: &[f32],
        color: &[[f32; 3]],
        camera: &Camera,
        rng: &mut R,
    ) -> Option<(Visual, Timings)> {
        let mut t = Timings::default();
        if let (ObservationKind::PointCloud, Acquisition::Surface) =
            (self.cfg.rendered_visual(), self.cfg.acquisition)
        {
            return None;
        }
        let start = Instant::now();
        self.cropped_cloud(depth, color, camera, false, rng);
        t.pointcloud_ms = ms_since(start);
        let visual = self.visual_of_cloud(camera, rng, &mut t);
        Some((visual, t))
    }

    /// The configured visual observation of the cropped cloud.
    fn visual_of_cloud<R: Rng>(&mut self, camera: &Camera, rng: &mut R, t: &mut Timings) -> Visual {
        match self.cfg.rendered_visual() {
            ObservationKind::Octree => {
                let start = Instant::now();
                self.orient_normals(camera);
                t.normals_ms = ms_since(start);
                let start = Instant::now();
                let tree = self.octree_of_cloud();
                t.octree_ms = ms_since(start);
                Visual::Octree(tree)
            }
            ObservationKind::PointCloud => {
                let start = Instant::now();
                let pc = self.sampled_cloud(rng);
                t.pointcloud_ms += ms_since(start);
                Visual::Points(pc)
            }
            ObservationKind::None | ObservationKind::State | ObservationKind::EstimatedState => {
                Visual::None
            }
        }
    }

    /// Rasterises the scene and adds depth noise; fills [`Self::rgb`] and [`Self::depth`].
    pub fn render<R: Rng>(&mut self, scene: &Scene, camera: &Camera, rng: &mut R) {
        self.raster
            .render(scene, camera, self.cfg.near, self.cfg.far, 0.0);
        self.depth.clone_from(&self.raster.depth);
        let std = self.cfg.depth_noise_std;
        if self.cfg.noise && std > 0.0 {
            for d in self.depth.iter_mut().filter(|d| d.is_finite()) {
                *d += std * rng.sample::<f32, _>(StandardNormal);
            }
        }
    }

    /// Lit colour image of the last render, row-major, in [0, 1] (without colour noise).
    pub fn rgb(&self) -> &[[f32; 3]] {
        &self.raster.color
    }

    /// Noisy depth image of the last render (m along the optical axis; +inf: no return).
    pub fn depth(&self) -> &[f32] {
        &self.depth
    }

    /// Noise-free depth image of the last render.
    pub fn clean_depth(&self) -> &[f32] {
        &self.raster.depth
    }

    /// The cropped cloud of the last [`Self::oriented_cloud`] (or depth-based point cloud).
    pub fn cloud(&self) -> &Cloud {
        &self.cloud
    }

    /// Depth -> cropped cloud with colour noise and (for the octree) camera-facing normals.
    pub fn oriented_cloud<R: Rng>(&mut self, camera: &Camera, rng: &mut R) {
        self.crop_own_render(camera, rng);
        self.orient_normals(camera);
    }

    /// The cropped cloud of the last render, with colour noise.
    fn crop_own_render<R: Rng>(&mut self, camera: &Camera, rng: &mut R) {
        let depth = std::mem::take(&mut self.depth);
        let color = std::mem::take(&mut self.raster.color);
        self.cropped_cloud(&depth, &color, camera, true, rng);
        (self.depth, self.raster.color) = (depth, color);
    }

    fn orient_normals(&mut self, camera: &Camera) {
        let eye = camera.position();
        match self.cfg.normals {
            NormalMethod::Image => {
                normals::image_normals(&mut self.cloud, eye, self.cfg.normal_radius)
            }
            NormalMethod::Radius => normals::radius_normals(
                &mut self.cloud,
                eye,
                self.cfg.normal_radius,
                self.cfg.normal_max_neighbours,
            ),
        }
    }

    /// The octree of the last oriented cloud (rgb zero with colour off).
    pub fn octree_of_cloud(&mut self) -> Octree {
        let colors = self.cfg.color.then_some(&self.cloud.colors[..]);
        self.builder.build(
            &self.volume,
            &self.cloud.points,
            &self.cloud.normals,
            colors,
        )
    }

    fn cropped_cloud<R: Rng>(
        &mut self,
        depth: &[f32],
        color: &[[f32; 3]],
        camera: &Camera,
        color_noise: bool,
        rng: &mut R,
    ) {
        let c = &self.cfg;
        self.cloud
            .from_depth(depth, color, camera, c.near, c.far, &self.volume);
        if color_noise && c.noise && c.color_noise_std > 0.0 {
            add_color_noise(&mut self.cloud.colors, c.color_noise_std, rng);
        }
    }

    /// A point-cloud observation of `cfg.points` points by the configured acquisition mode
    /// (needs the current render). No point in the cube: all points at the cube centre.
    pub fn point_cloud<R: Rng>(
        &mut self,
        scene: &Scene,
        camera: &Camera,
        rng: &mut R,
    ) -> PointCloud {
        let c = &self.cfg;
        if c.acquisition != Acquisition::Surface {
            self.crop_own_render(camera, rng);
            return self.sampled_cloud(rng);
        }
        let (n, depth_std, color_std) = (c.points, c.depth_noise_std, c.color_noise_std);
        let noise = c.noise;
        sampling::surface_samples(
            scene,
            camera,
            &self.raster.depth,
            &self.volume,
            n,
            SURFACE_VISIBILITY_TOLERANCE,
            rng,
            &mut self.scratch,
            &mut self.scratch_colors,
        );
        if noise && depth_std > 0.0 {
            for p in self.scratch.iter_mut() {
                p.iter_mut()
                    .for_each(|v| *v += depth_std * rng.sample::<f32, _>(StandardNormal));
            }
        }
        if noise && color_std > 0.0 {
            add_color_noise(&mut self.scratch_colors, color_std, rng);
        }
        sampling::random_subset(self.scratch.len(), n, rng, &mut self.indices);
        self.gather(&self.scratch, &self.scratch_colors)
    }

    /// `cfg.points` points of the cropped cloud, by random subset or farthest point sampling.
    fn sampled_cloud<R: Rng>(&mut self, rng: &mut R) -> PointCloud {
        let n = self.cfg.points;
        if self.cfg.acquisition == Acquisition::DepthRandom {
            sampling::random_subset(self.cloud.len(), n, rng, &mut self.indices);
            return self.gather(&self.cloud.points, &self.cloud.colors);
        }
        // Optional random pre-selection bounds the O(n K) cost of FPS.
        let cap = self.cfg.fps_max_candidates;
        if cap > 0 && self.cloud.len() > cap {
            sampling::random_subset(self.cloud.len(), cap, rng, &mut self.indices);
            self.scratch.clear();
            self.scratch_colors.clear();
            for &i in &self.indices {
                self.scratch.push(self.cloud.points[i as usize]);
                self.scratch_colors.push(self.cloud.colors[i as usize]);
            }
            sampling::farthest_point_sampling(&self.scratch, n, rng, &mut self.indices);
            self.gather(&self.scratch, &self.scratch_colors)
        } else {
            sampling::farthest_point_sampling(&self.cloud.points, n, rng, &mut self.indices);
            self.gather(&self.cloud.points, &self.cloud.colors)
        }
    }

    /// The points (and colours) at `self.indices`; none: `cfg.points` copies of the cube centre.
    fn gather(&self, points: &[[f32; 3]], colors: &[[f32; 3]]) -> PointCloud {
        let (n, color) = (self.cfg.points, self.cfg.color);
        let mut pc = PointCloud {
            xyz: Vec::with_capacity(3 * n),
            rgb: Vec::new(),
        };
        if self.indices.is_empty() {
            let centre = self.volume.center();
            (0..n).for_each(|_| pc.xyz.extend_from_slice(&centre));
            if color {
                pc.rgb = vec![0.0; 3 * n];
            }
            return pc;
        }
        for &i in &self.indices {
            pc.xyz.extend_from_slice(&points[i as usize]);
        }
        if color {
            pc.rgb.reserve(3 * n);
            for &i in &self.indices {
                pc.rgb.extend_from_slice(&colors[i as usize]);
            }
        }
        pc
    }
}

fn add_color_noise<R: Rng>(colors: &mut [[f32; 3]], std: f32, rng: &mut R) {
    for c in colors.iter_mut().flatten() {
        *c = (*c + std * rng.sample::<f32, _>(StandardNormal)).clamp(0.0, 1.0);
    }
}

fn ms_since(t: Instant) -> f64 {
    t.elapsed().as_secs_f64() * 1e3
}

impl Default for VisionPipeline {
    fn default() -> Self {
        Self::new(&Default::default())
    }
}

/// Writes PNG pictures of what the agent sees (RGB, depth, octree / point cloud) into `out`.
pub fn write_pictures<R: Rng>(
    pipeline: &mut VisionPipeline,
    scene: &Scene,
    camera: &Camera,
    rng: &mut R,
    out: &Path,
) -> anyhow::Result<Vec<PathBuf>> {
    pictures::write(pipeline, scene, camera, rng, out)
}

#[cfg(test)]
mod tests;
