//! Synthetic observations for tests and benchmarks: a terrain-with-rocks surface seen from
//! above, sampled like a 128 x 128 depth camera and voxelised into a depth-4 octree the way
//! the simulator's pipeline does (mean normal, O-CNN displacement, mean colour per leaf).

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use types::obs::PointCloud;
use types::octree::{Octree, CHANNELS, RESOLUTION};

use super::octree_index::morton_encode;

/// A rock: a half-buried ellipsoid on the terrain.
struct Rock {
    centre: [f32; 3],
    radii: [f32; 3],
}

/// A surface patch in the unit observation cube: height field plus rocks, with normals and
/// colours. Points are `(x, y, z)` in [0, 1)^3.
pub struct SurfaceSample {
    pub points: Vec<[f32; 3]>,
    pub normals: Vec<[f32; 3]>,
    pub colours: Vec<[f32; 3]>,
}

/// Samples a random terrain-with-rocks surface on a `grid x grid` raster (like a depth image).
pub fn surface(seed: u64, grid: usize) -> SurfaceSample {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let base = rng.random_range(0.25..0.55f32);
    let (sx, sy) = (
        rng.random_range(-0.3..0.3f32),
        rng.random_range(-0.3..0.3f32),
    );
    let (fx, fy, phase) = (
        rng.random_range(3.0..9.0f32),
        rng.random_range(3.0..9.0f32),
        rng.random_range(0.0..std::f32::consts::TAU),
    );
    let rocks: Vec<Rock> = (0..4)
        .map(|_| {
            let r = rng.random_range(0.05..0.14f32);
            Rock {
                centre: [
                    rng.random_range(0.15..0.85),
                    rng.random_range(0.15..0.85),
                    0.0,
                ],
                radii: [
                    r * rng.random_range(0.7..1.3),
                    r * rng.random_range(0.7..1.3),
                    r * rng.random_range(0.5..1.0),
                ],
            }
        })
        .collect();
    let terrain = |x: f32, y: f32| {
        base + sx * (x - 0.5) + sy * (y - 0.5) + 0.03 * (fx * x + phase).sin() * (fy * y).cos()
    };
    // Height of the surface and whether a rock is on top.
    let height = |x: f32, y: f32| -> (f32, bool) {
        let mut h = terrain(x, y);
        let mut on_rock = false;
        for r in &rocks {
            let (u, v) = (
                (x - r.centre[0]) / r.radii[0],
                (y - r.centre[1]) / r.radii[1],
            );
            let q = 1.0 - u * u - v * v;
            if q > 0.0 {
                let top = terrain(r.centre[0], r.centre[1]) + r.radii[2] * (q.sqrt() - 0.3);
                if top > h {
                    h = top;
                    on_rock = true;
                }
            }
        }
        (h, on_rock)
    };
    let mut s = SurfaceSample {
        points: Vec::new(),
        normals: Vec::new(),
        colours: Vec::new(),
    };
    let eps = 1e-3;
    for i in 0..grid {
        for j in 0..grid {
            let x = (i as f32 + rng.random::<f32>()) / grid as f32;
            let y = (j as f32 + rng.random::<f32>()) / grid as f32;
            let (z, on_rock) = height(x, y);
            if !(0.0..1.0).contains(&z) {
                continue;
            }
            let dx = (height(x + eps, y).0 - height(x - eps, y).0) / (2.0 * eps);
            let dy = (height(x, y + eps).0 - height(x, y - eps).0) / (2.0 * eps);
            let n = normalize([-dx, -dy, 1.0]);
            let grey = if on_rock { 0.3 } else { 0.55 } + 0.05 * rng.random::<f32>();
            s.points.push([x, y, z]);
            s.normals.push(n);
            s.colours.push([grey, grey, grey * 0.95]);
        }
    }
    s
}

fn normalize(v: [f32; 3]) -> [f32; 3] {
    let n = (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt();
    if n > 0.0 {
        [v[0] / n, v[1] / n, v[2] / n]
    } else {
        [0.0; 3]
    }
}

/// Per-leaf sums of positions (leaf units), normals, colours, and the point count.
type LeafSums = ([f32; 3], [f32; 3], [f32; 3], f32);

/// Voxelises oriented coloured points in the unit cube into depth-4 leaves: per leaf the
/// normalised mean normal, the displacement `(2/sqrt(3)) * dot(frac(mean) - 0.5, n)` and the mean colour.
pub fn voxelise(s: &SurfaceSample) -> Octree {
    let res = RESOLUTION as f32;
    let mut acc: std::collections::BTreeMap<u16, LeafSums> = Default::default();
    for ((p, n), c) in s.points.iter().zip(&s.normals).zip(&s.colours) {
        let v = p.map(|a| ((a * res) as usize).min(RESOLUTION - 1));
        let e = acc
            .entry(morton_encode(v[0], v[1], v[2], 4) as u16)
            .or_default();
        for k in 0..3 {
            e.0[k] += p[k] * res;
            e.1[k] += n[k];
            e.2[k] += c[k];
        }
        e.3 += 1.0;
    }
    let mut tree = Octree::default();
    for (key, (p, n, c, count)) in acc {
        let n = normalize(n);
        let d: f32 = (0..3)
            .map(|k| ((p[k] / count).fract() - 0.5) * n[k])
            .sum::<f32>()
            * 2.0
            / 3f32.sqrt();
        let f: [f32; CHANNELS] = [
            n[0],
            n[1],
            n[2],
            d,
            c[0] / count,
            c[1] / count,
            c[2] / count,
        ];
        tree.keys.push(key);
        tree.features.push(f);
    }
    tree
}

/// A realistic octree observation (about 600 depth-4 nodes present).
pub fn surface_octree(seed: u64) -> Octree {
    voxelise(&surface(seed, 128))
}

/// A point cloud of `n` points from the same kind of surface, in the arm-base frame (the
/// observation volume x 0.3..0.7, y -0.2..0.2, z -0.28..0.12 m), with rgb when `colour`.
pub fn surface_cloud(seed: u64, n: usize, colour: bool) -> PointCloud {
    let s = surface(seed, 64);
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x5eed);
    let mut cloud = PointCloud::default();
    for _ in 0..n.min(s.points.len()) {
        let i = rng.random_range(0..s.points.len());
        let [x, y, z] = s.points[i];
        cloud
            .xyz
            .extend([0.3 + 0.4 * x, -0.2 + 0.4 * y, -0.28 + 0.4 * z]);
        if colour {
            cloud.rgb.extend(s.colours[i]);
        }
    }
    cloud
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::octree_index::OctreeIndex;

    #[test]
    fn surface_octrees_are_realistic_and_deterministic() {
        assert_eq!(surface_octree(3), surface_octree(3));
        let trees: Vec<Octree> = (0..8).map(surface_octree).collect();
        let refs: Vec<&Octree> = trees.iter().collect();
        let idx = OctreeIndex::build(&refs).unwrap();
        let per_tree = idx.depth4_nodes() as f64 / 8.0;
        assert!(
            (300.0..1200.0).contains(&per_tree),
            "{per_tree} depth-4 nodes per octree"
        );
        for f in trees.iter().flat_map(|t| &t.features) {
            let n = (f[0] * f[0] + f[1] * f[1] + f[2] * f[2]).sqrt();
            assert!((n - 1.0).abs() < 1e-4 && f[3].abs() <= 1.0);
        }
    }
}
