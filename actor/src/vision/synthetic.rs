//! Synthetic scenes for tests, benchmarks and pictures before (or without) the simulator:
//! a cratered heightfield, rock-like meshes and boxes, in the arm base frame.

use std::sync::Arc;

use nalgebra::{Isometry3, Point3, Translation3, UnitQuaternion, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::scene::{Mesh, ObjectId, Scene, SceneObject, Sun};

/// A square heightfield of `n` x `n` vertices spanning `size` m centred on the origin,
/// `height(x, y)` giving z, vertex colour `color(x, y)`.
pub fn heightfield(
    n: usize,
    size: f32,
    height: impl Fn(f32, f32) -> f32,
    color: impl Fn(f32, f32) -> [f32; 3],
) -> Mesh {
    let mut m = Mesh::default();
    for j in 0..n {
        for i in 0..n {
            let x = -0.5 * size + size * i as f32 / (n - 1) as f32;
            let y = -0.5 * size + size * j as f32 / (n - 1) as f32;
            m.vertices.push(Point3::new(x, y, height(x, y)));
            m.colors.push(color(x, y));
        }
    }
    for j in 0..n as u32 - 1 {
        for i in 0..n as u32 - 1 {
            let a = j * n as u32 + i;
            let (b, c, d) = (a + 1, a + n as u32, a + n as u32 + 1);
            m.triangles.push([a, b, d]);
            m.triangles.push([a, d, c]);
        }
    }
    m
}

/// A rock-like closed mesh: a latitude-longitude sphere of `radius` with random radial
/// bumps and anisotropic scale, vertex colours around `albedo`.
pub fn rock<R: Rng>(rng: &mut R, radius: f32, albedo: [f32; 3]) -> Mesh {
    let (rings, segments) = (7u32, 10u32);
    let scale = Vector3::new(rng.random_range(0.8..1.2), rng.random_range(0.8..1.2), rng.random_range(0.6..1.0));
    let mut m = Mesh::default();
    let mut push = |dir: Vector3<f32>, rng: &mut R| {
        let r = radius * rng.random_range(0.85..1.1);
        m.vertices.push(Point3::from(dir.component_mul(&scale) * r));
        let k = rng.random_range(0.85..1.15);
        m.colors.push(albedo.map(|c| (c * k).clamp(0.0, 1.0)));
    };
    push(Vector3::z(), rng);
    for ring in 1..rings {
        let theta = std::f32::consts::PI * ring as f32 / rings as f32;
        for s in 0..segments {
            let phi = std::f32::consts::TAU * s as f32 / segments as f32;
            push(Vector3::new(theta.sin() * phi.cos(), theta.sin() * phi.sin(), theta.cos()), rng);
        }
    }
    push(-Vector3::z(), rng);
    let bottom = 1 + (rings - 1) * segments;
    let at = |ring: u32, s: u32| 1 + (ring - 1) * segments + s % segments;
    for s in 0..segments {
        m.triangles.push([0, at(1, s), at(1, s + 1)]);
        m.triangles.push([bottom, at(rings - 1, s + 1), at(rings - 1, s)]);
        for ring in 1..rings - 1 {
            let (a, b, c, d) = (at(ring, s), at(ring, s + 1), at(ring + 1, s), at(ring + 1, s + 1));
            m.triangles.push([a, c, d]);
            m.triangles.push([a, d, b]);
        }
    }
    m
}

/// An axis-aligned box with half extents `half` and one colour.
pub fn cuboid(half: Vector3<f32>, color: [f32; 3]) -> Mesh {
    let mut m = Mesh::default();
    for i in 0..8 {
        let s = |bit: u32| if i & (1 << bit) != 0 { 1.0 } else { -1.0 };
        m.vertices.push(Point3::new(s(0) * half.x, s(1) * half.y, s(2) * half.z));
        m.colors.push(color);
    }
    const FACES: [[u32; 4]; 6] = [[0, 2, 6, 4], [1, 5, 7, 3], [0, 4, 5, 1], [2, 3, 7, 6], [0, 1, 3, 2], [4, 6, 7, 5]];
    for f in FACES {
        m.triangles.push([f[0], f[1], f[2]]);
        m.triangles.push([f[0], f[2], f[3]]);
    }
    m
}

/// Lunar-looking terrain height: a gentle swell, ripples and two craters; z = -0.19 m at
/// the spawn area.
pub fn lunar_height(x: f32, y: f32) -> f32 {
    let crater = |cx: f32, cy: f32, r: f32, depth: f32| {
        let d = ((x - cx).powi(2) + (y - cy).powi(2)).sqrt() / r;
        if d < 1.0 {
            -depth * (1.0 - d * d)
        } else if d < 1.5 {
            0.3 * depth * (1.0 - (d - 1.25).abs() * 4.0).max(0.0)
        } else {
            0.0
        }
    };
    -0.19 + 0.01 * (3.1 * x).sin() * (2.3 * y).cos() + 0.003 * (17.0 * x + 11.0 * y).sin()
        + crater(0.62, 0.12, 0.09, 0.025)
        + crater(0.9, -0.4, 0.3, 0.06)
}

/// A demo scene: 3 x 3 m terrain (`terrain_n`^2 vertices), 4 rocks around the spawn centre,
/// a gripper-sized box above them, a low sun. Deterministic in `seed`.
pub fn demo_scene(seed: u64, terrain_n: usize) -> Scene {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let terrain = heightfield(terrain_n, 3.0, lunar_height, |x, y| {
        let g = 0.55 + 0.08 * (23.0 * x).sin() * (19.0 * y).cos();
        [g, g, 0.97 * g]
    });
    let mut objects = vec![SceneObject { id: ObjectId::Terrain, mesh: Arc::new(terrain), pose: Isometry3::identity() }];
    for i in 0..4u8 {
        let radius = rng.random_range(0.02..0.03);
        let albedo = [rng.random_range(0.35..0.6), rng.random_range(0.3..0.5), rng.random_range(0.25..0.45)];
        let mesh = Arc::new(rock(&mut rng, radius, albedo));
        let (x, y) = (0.5 + rng.random_range(-0.1..0.1), rng.random_range(-0.1..0.1));
        let rot = UnitQuaternion::from_euler_angles(rng.random(), rng.random(), rng.random::<f32>() * 6.0);
        let pose = Isometry3::from_parts(Translation3::new(x, y, lunar_height(x, y) + 0.6 * radius), rot);
        objects.push(SceneObject { id: ObjectId::Rock(i), mesh, pose });
    }
    let gripper = Arc::new(cuboid(Vector3::new(0.03, 0.05, 0.04), [0.15, 0.15, 0.17]));
    let pose = Isometry3::translation(0.48, 0.04, 0.0);
    objects.push(SceneObject { id: ObjectId::Robot, mesh: gripper, pose });
    let sun = Sun { direction: Vector3::new(0.5, 0.6, -0.45).normalize(), color: [1.1, 1.05, 1.0] };
    Scene { objects, sun }
}
