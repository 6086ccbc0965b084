//! Procedural rocks: irregular convex hulls of jittered, stretched sphere samples, with random
//! size, density, friction and colour, spawned with a minimum separation.

use std::sync::Arc;

use nalgebra::{Point3, UnitQuaternion, Vector3};
use rand::Rng;
use rapier3d::math::Vector;
use types::config::env::RockConfig;

use crate::vision::scene::Mesh;

/// One rock before it enters the world.
#[derive(Clone, Debug)]
pub struct RockSpec {
    /// Hull vertices in the rock's frame (centred near its centre of mass).
    pub hull: Vec<Vector3<f32>>,
    pub mesh: Arc<Mesh>,
    pub density: f32,
    pub friction: f32,
    pub position: Vector3<f32>,
    pub rotation: UnitQuaternion<f32>,
    /// Largest distance of a hull vertex from the origin (m).
    pub extent: f32,
}

fn lerp(r: [f32; 2], t: f32) -> f32 {
    r[0] + t * (r[1] - r[0])
}

/// Draws the shape, material and colour of a rock (position and rotation are set by
/// [`place_rocks`]).
pub fn random_rock<R: Rng>(
    cfg: &RockConfig,
    rng: &mut R,
    shape: bool,
    physics: bool,
    color: bool,
) -> RockSpec {
    let radius = if shape {
        rng.random_range(cfg.radius[0]..=cfg.radius[1])
    } else {
        lerp(cfg.radius, 0.5)
    };
    // Anisotropic stretch, kept mild so every rock fits between the fingers.
    let stretch = if shape {
        Vector3::new(
            rng.random_range(0.85..1.15),
            rng.random_range(0.8..1.1),
            rng.random_range(0.65..0.95),
        )
    } else {
        Vector3::new(1.0, 0.95, 0.8)
    };
    let mut points = Vec::with_capacity(24);
    let count = 24;
    for k in 0..count {
        // Fibonacci sphere directions, jittered radially.
        let z = 1.0 - 2.0 * (k as f32 + 0.5) / count as f32;
        let phi = k as f32 * 2.399_963;
        let r = (1.0 - z * z).sqrt();
        let dir = Vector3::new(r * phi.cos(), r * phi.sin(), z);
        let jitter = if shape {
            rng.random_range(0.75..1.1)
        } else {
            1.0
        };
        points.push(dir.component_mul(&stretch) * radius * jitter);
    }
    let centroid = points.iter().sum::<Vector3<f32>>() / points.len() as f32;
    for p in &mut points {
        *p -= centroid;
    }
    let glam: Vec<Vector> = points.iter().map(|p| Vector::new(p.x, p.y, p.z)).collect();
    let (verts, tris) = rapier3d::parry::transformation::convex_hull(&glam);
    let hull: Vec<Vector3<f32>> = verts.iter().map(|v| Vector3::new(v.x, v.y, v.z)).collect();
    let extent = hull.iter().map(|v| v.norm()).fold(0.0, f32::max);
    let base = if color {
        let g = rng.random_range(0.3..0.7);
        [
            g * rng.random_range(0.9..1.1),
            g,
            g * rng.random_range(0.85..1.05),
        ]
    } else {
        [0.5, 0.48, 0.45]
    };
    let colors = hull
        .iter()
        .enumerate()
        .map(|(i, _)| {
            // Per-vertex mottling baked into the colour.
            let m = if color {
                rng.random_range(0.85..1.15)
            } else {
                1.0 + 0.1 * ((i % 3) as f32 - 1.0)
            };
            base.map(|c| (c * m).clamp(0.0, 1.0))
        })
        .collect();
    let mesh = Mesh {
        vertices: hull.iter().map(|v| Point3::from(*v)).collect(),
        triangles: tris,
        colors,
    };
    let (density, friction) = if physics {
        (
            rng.random_range(cfg.density[0]..=cfg.density[1]),
            rng.random_range(cfg.friction[0]..=cfg.friction[1]),
        )
    } else {
        (lerp(cfg.density, 0.5), lerp(cfg.friction, 0.5))
    };
    RockSpec {
        hull,
        mesh: Arc::new(mesh),
        density,
        friction,
        position: Vector3::zeros(),
        rotation: UnitQuaternion::identity(),
        extent,
    }
}

/// Positions in the spawn box with minimum separation (relaxed x0.95 per failed try), random
/// orientations; `ground(x, y)` keeps each rock above the terrain.
pub fn place_rocks<R: Rng>(
    cfg: &RockConfig,
    rng: &mut R,
    rocks: &mut [RockSpec],
    random_pose: bool,
    ground: impl Fn(f32, f32) -> f32,
) {
    let c = Vector3::from(cfg.spawn_center);
    let h = Vector3::from(cfg.spawn_size) / 2.0;
    let mut min_sep = cfg.min_separation;
    let mut placed: Vec<Vector3<f32>> = Vec::with_capacity(rocks.len());
    for (i, rock) in rocks.iter_mut().enumerate() {
        let mut p;
        loop {
            p = if random_pose {
                c + Vector3::new(
                    rng.random_range(-h.x..=h.x),
                    rng.random_range(-h.y..=h.y),
                    rng.random_range(-h.z..=h.z),
                )
            } else {
                // Nominal layout: a ring around the spawn centre.
                let a = i as f32 * std::f32::consts::TAU / 4.0;
                c + Vector3::new(h.x * 0.8 * a.cos(), h.y * 0.8 * a.sin(), 0.0)
            };
            if !random_pose || placed.iter().all(|q| (q.xy() - p.xy()).norm() >= min_sep) {
                break;
            }
            min_sep *= 0.95;
        }
        p.z = p.z.max(ground(p.x, p.y) + rock.extent + 0.005);
        placed.push(p);
        rock.position = p;
        rock.rotation = if random_pose {
            // Uniform random rotation (Shoemake).
            let (u1, u2, u3): (f32, f32, f32) = (rng.random(), rng.random(), rng.random());
            let (s1, s2) = ((1.0 - u1).sqrt(), u1.sqrt());
            let t = std::f32::consts::TAU;
            UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(
                s2 * (t * u3).cos(),
                s1 * (t * u2).sin(),
                s1 * (t * u2).cos(),
                s2 * (t * u3).sin(),
            ))
        } else {
            UnitQuaternion::identity()
        };
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    #[test]
    fn rocks_are_graspable_and_separated() {
        let cfg = RockConfig::default();
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(11);
        let mut rocks: Vec<_> = (0..4)
            .map(|_| random_rock(&cfg, &mut rng, true, true, true))
            .collect();
        place_rocks(&cfg, &mut rng, &mut rocks, true, |_, _| -0.3);
        for r in &rocks {
            assert!(r.extent > 0.01 && r.extent < 0.035, "extent {}", r.extent);
            assert!(r.hull.len() >= 8 && r.mesh.triangles.len() >= 12);
            assert!(r.density >= cfg.density[0] && r.density <= cfg.density[1]);
            let d = r.position - Vector3::from(cfg.spawn_center);
            assert!(d.x.abs() <= 0.125 + 1e-6 && d.y.abs() <= 0.125 + 1e-6);
        }
        for i in 0..4 {
            for j in 0..i {
                assert!((rocks[i].position.xy() - rocks[j].position.xy()).norm() > 0.05);
            }
        }
    }

    #[test]
    fn rocks_never_start_inside_the_ground() {
        let cfg = RockConfig::default();
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
        let mut rocks: Vec<_> = (0..2)
            .map(|_| random_rock(&cfg, &mut rng, true, true, true))
            .collect();
        place_rocks(&cfg, &mut rng, &mut rocks, true, |_, _| -0.1);
        for r in &rocks {
            assert!(r.position.z - r.extent >= -0.1);
        }
    }
}
