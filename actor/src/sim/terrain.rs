//! Procedural lunar terrain: rolling value noise plus craters (bowl with a raised rim) on a
//! square grid, turned by a random multiple of 90 degrees, shaded regolith grey.

use std::sync::Arc;

use nalgebra::{Isometry3, Point3, Translation3, UnitQuaternion, Vector3};
use rand::Rng;
use types::config::env::WorldConfig;

use crate::vision::scene::Mesh;

/// A heightfield in its local frame (z up, centred on the origin) placed in the base frame.
#[derive(Clone, Debug)]
pub struct Terrain {
    /// Grid points per edge (cells + 1).
    pub n: usize,
    /// Edge length (m).
    pub size: f32,
    /// heights[iy * n + ix] at local (x, y) = (-size/2 + ix * step, -size/2 + iy * step).
    pub heights: Vec<f32>,
    /// Terrain local frame -> arm base frame.
    pub pose: Isometry3<f32>,
    pub mesh: Arc<Mesh>,
}

struct Crater {
    x: f32,
    y: f32,
    radius: f32,
    depth: f32,
}

/// Smooth value noise from a lattice of random values (one octave).
struct ValueNoise {
    cells: usize,
    values: Vec<f32>,
}

impl ValueNoise {
    fn new<R: Rng>(rng: &mut R, cells: usize) -> Self {
        let values = (0..(cells + 1) * (cells + 1))
            .map(|_| rng.random_range(-1.0..1.0))
            .collect();
        Self { cells, values }
    }

    /// u, v in [0, 1].
    fn sample(&self, u: f32, v: f32) -> f32 {
        let (fx, fy) = (u * self.cells as f32, v * self.cells as f32);
        let (ix, iy) = (
            (fx as usize).min(self.cells - 1),
            (fy as usize).min(self.cells - 1),
        );
        let smooth = |t: f32| t * t * (3.0 - 2.0 * t);
        let (tx, ty) = (smooth(fx - ix as f32), smooth(fy - iy as f32));
        let at = |x: usize, y: usize| self.values[y * (self.cells + 1) + x];
        let a = at(ix, iy) + tx * (at(ix + 1, iy) - at(ix, iy));
        let b = at(ix, iy + 1) + tx * (at(ix + 1, iy + 1) - at(ix, iy + 1));
        a + ty * (b - a)
    }
}

impl Terrain {
    /// Draws a terrain. `base_xy`, `base_yaw`: the robot base pose on the terrain; the terrain is
    /// shifted so its height under the spawn centre is `cfg.ground_z` in the base frame.
    pub fn generate<R: Rng>(
        cfg: &WorldConfig,
        rng: &mut R,
        random_shape: bool,
        base_xy: [f32; 2],
        base_yaw: f32,
        spawn_xy: [f32; 2],
    ) -> Self {
        let n = cfg.terrain_cells + 1;
        let size = cfg.terrain_size;
        let step = size / cfg.terrain_cells as f32;
        let mut heights = vec![0.0f32; n * n];
        if random_shape {
            let octaves = [(4usize, 1.0f32), (12, 0.35), (40, 0.1)];
            let noises: Vec<_> = octaves
                .iter()
                .map(|&(c, a)| (ValueNoise::new(rng, c), a))
                .collect();
            let craters: Vec<Crater> = (0..rng.random_range(cfg.craters / 2..=cfg.craters))
                .map(|_| {
                    let radius = rng.random_range(0.1..0.6);
                    Crater {
                        x: rng.random_range(-0.5..0.5) * size,
                        y: rng.random_range(-0.5..0.5) * size,
                        radius,
                        depth: radius * rng.random_range(0.08..0.2),
                    }
                })
                .collect();
            for iy in 0..n {
                for ix in 0..n {
                    let (u, v) = (ix as f32 / (n - 1) as f32, iy as f32 / (n - 1) as f32);
                    let (x, y) = (
                        -size / 2.0 + ix as f32 * step,
                        -size / 2.0 + iy as f32 * step,
                    );
                    let mut h: f32 = noises
                        .iter()
                        .map(|(nz, a)| a * nz.sample(u, v))
                        .sum::<f32>()
                        * cfg.terrain_roughness;
                    for c in &craters {
                        h += crater_profile(
                            ((x - c.x).powi(2) + (y - c.y).powi(2)).sqrt() / c.radius,
                        ) * c.depth;
                    }
                    heights[iy * n + ix] = h;
                }
            }
            // Random yaw of the patch in 90 degree steps (rotating the grid itself).
            let turns = rng.random_range(0..4);
            for _ in 0..turns {
                let old = heights.clone();
                for iy in 0..n {
                    for ix in 0..n {
                        heights[iy * n + ix] = old[ix * n + (n - 1 - iy)];
                    }
                }
            }
        }
        // Base frame -> terrain frame is the base pose; invert it to place the terrain.
        let base = Isometry3::from_parts(
            Translation3::new(base_xy[0], base_xy[1], 0.0),
            UnitQuaternion::from_axis_angle(&Vector3::z_axis(), base_yaw),
        );
        let mut pose = base.inverse();
        let mut terrain = Self {
            n,
            size,
            heights,
            pose,
            mesh: Arc::new(Mesh::default()),
        };
        let h0 = terrain.height_at(spawn_xy[0], spawn_xy[1]);
        pose.translation.vector.z = cfg.ground_z - h0;
        terrain.pose = pose;
        terrain.mesh = Arc::new(terrain.build_mesh(rng, random_shape));
        terrain
    }

    fn step(&self) -> f32 {
        self.size / (self.n - 1) as f32
    }

    /// Height of the local heightfield at local (x, y), bilinear (clamped at the border).
    pub fn local_height(&self, x: f32, y: f32) -> f32 {
        let s = self.step();
        let fx = ((x + self.size / 2.0) / s).clamp(0.0, (self.n - 1) as f32 - 1e-4);
        let fy = ((y + self.size / 2.0) / s).clamp(0.0, (self.n - 1) as f32 - 1e-4);
        let (ix, iy) = (fx as usize, fy as usize);
        let (tx, ty) = (fx - ix as f32, fy - iy as f32);
        let h = |x: usize, y: usize| self.heights[y * self.n + x];
        let a = h(ix, iy) + tx * (h(ix + 1, iy) - h(ix, iy));
        let b = h(ix, iy + 1) + tx * (h(ix + 1, iy + 1) - h(ix, iy + 1));
        a + ty * (b - a)
    }

    /// Terrain surface height (base frame z) below the base-frame point (x, y).
    pub fn height_at(&self, x: f32, y: f32) -> f32 {
        let local = self.pose.inverse_transform_point(&Point3::new(x, y, 0.0));
        self.local_height(local.x, local.y) + self.pose.translation.vector.z
    }

    /// Heights in the layout parry's y-up heightfield expects (rows along its z, columns along
    /// its x, column-major), for a collider turned by +90 degrees about x (its z = our -y).
    pub fn parry_heights(&self) -> rapier3d::parry::utils::Array2<f32> {
        let n = self.n;
        let mut a = rapier3d::parry::utils::Array2::zeros(n, n);
        for i in 0..n {
            for j in 0..n {
                a[(i, j)] = self.heights[(n - 1 - i) * n + j];
            }
        }
        a
    }

    fn build_mesh<R: Rng>(&self, rng: &mut R, random_color: bool) -> Mesh {
        let (n, s) = (self.n, self.step());
        let tint = if random_color {
            rng.random_range(0.85..1.15)
        } else {
            1.0
        };
        let mut vertices = Vec::with_capacity(n * n);
        let mut colors = Vec::with_capacity(n * n);
        for iy in 0..n {
            for ix in 0..n {
                let (x, y) = (
                    -self.size / 2.0 + ix as f32 * s,
                    -self.size / 2.0 + iy as f32 * s,
                );
                let h = self.heights[iy * n + ix];
                vertices.push(Point3::new(x, y, h));
                // Regolith grey, darker in hollows, with a fine speckle.
                let speckle = ((ix * 7919 + iy * 104_729) % 97) as f32 / 97.0 - 0.5;
                let g = (0.42 + 2.0 * h + 0.06 * speckle).clamp(0.15, 0.75) * tint;
                colors.push([g, g * 0.98, g * 0.95]);
            }
        }
        let mut triangles = Vec::with_capacity(2 * (n - 1) * (n - 1));
        for iy in 0..n - 1 {
            for ix in 0..n - 1 {
                let i = (iy * n + ix) as u32;
                let (r, u, ru) = (i + 1, i + n as u32, i + n as u32 + 1);
                triangles.push([i, r, ru]);
                triangles.push([i, ru, u]);
            }
        }
        Mesh {
            vertices,
            triangles,
            colors,
        }
    }
}

/// Crater profile over the normalised radius: a bowl of depth 1 inside, a rim of 0.25 at the
/// edge, fading out by twice the radius.
fn crater_profile(r: f32) -> f32 {
    if r < 1.0 {
        -1.0 + 1.25 * r * r
    } else if r < 2.0 {
        let t = (2.0 - r) / 1.0;
        0.25 * t * t * t
    } else {
        0.0
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    #[test]
    fn ground_under_spawn_centre_is_configured_height() {
        let cfg = WorldConfig::default();
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        let t = Terrain::generate(&cfg, &mut rng, true, [0.3, -0.2], 1.0, [0.5, 0.0]);
        assert!((t.height_at(0.5, 0.0) - cfg.ground_z).abs() < 1e-5);
        assert_eq!(t.mesh.vertices.len(), t.n * t.n);
        assert!(t.heights.iter().any(|h| h.abs() > 1e-3));
        let flat = Terrain::generate(&cfg, &mut rng, false, [0.0, 0.0], 0.0, [0.5, 0.0]);
        assert!((flat.height_at(0.1, 0.3) - cfg.ground_z).abs() < 1e-6);
    }

    #[test]
    fn crater_profile_is_continuous() {
        assert!((crater_profile(1.0 - 1e-4) - crater_profile(1.0 + 1e-4)).abs() < 1e-3);
        assert!(crater_profile(2.0).abs() < 1e-6);
        assert_eq!(crater_profile(0.0), -1.0);
    }
}
