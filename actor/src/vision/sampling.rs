//! Point-cloud acquisition: uniform random subsets, farthest point sampling, and
//! area-weighted sampling of the scene's surfaces (thesis 2.1.2).

use nalgebra::{Point3, Vector3};
use rand::Rng;
use types::octree::Volume;

use super::raster::lambert;
use super::scene::Scene;
use super::Camera;

/// `n` indices into `0..len`: without repetition when `len >= n`, otherwise all of them
/// followed by random repeats (so the observation always has `n` points). Empty for `len = 0`.
pub fn random_subset<R: Rng>(len: usize, n: usize, rng: &mut R, out: &mut Vec<u32>) {
    out.clear();
    if len == 0 {
        return;
    }
    if len >= n {
        // Partial Fisher-Yates over a scratch permutation.
        let mut perm: Vec<u32> = (0..len as u32).collect();
        for i in 0..n {
            let j = rng.random_range(i..len);
            perm.swap(i, j);
        }
        out.extend_from_slice(&perm[..n]);
    } else {
        out.extend(0..len as u32);
        out.extend((len..n).map(|_| rng.random_range(0..len) as u32));
    }
}

/// Farthest point sampling: a random first point, then repeatedly the point whose distance
/// to the chosen set is largest. `n` indices; padded with random repeats if `points` has
/// fewer than `n`.
pub fn farthest_point_sampling<R: Rng>(
    points: &[[f32; 3]],
    n: usize,
    rng: &mut R,
    out: &mut Vec<u32>,
) {
    out.clear();
    let len = points.len();
    if len == 0 {
        return;
    }
    if len <= n {
        return random_subset(len, n, rng, out);
    }
    // Structure of arrays padded to whole lanes; padding never wins (distance -inf).
    const LANES: usize = 8;
    let padded = len.div_ceil(LANES) * LANES;
    let soa = |a: usize| {
        let mut v: Vec<f32> = points.iter().map(|p| p[a]).collect();
        v.resize(padded, 0.0);
        v
    };
    let (xs, ys, zs) = (soa(0), soa(1), soa(2));
    let mut dist = vec![f32::INFINITY; padded];
    dist[len..].fill(f32::NEG_INFINITY);
    let mut current = rng.random_range(0..len);
    out.push(current as u32);
    for _ in 1..n {
        let (cx, cy, cz) = (xs[current], ys[current], zs[current]);
        // Lane-wise running maximum (vectorises), then a reduction over the lanes.
        let mut best = [f32::NEG_INFINITY; LANES];
        let mut best_i = [0u32; LANES];
        let lanes = xs
            .chunks_exact(LANES)
            .zip(ys.chunks_exact(LANES))
            .zip(zs.chunks_exact(LANES));
        for (chunk, ((x, y), z)) in lanes.enumerate() {
            let d: &mut [f32; LANES] = (&mut dist[chunk * LANES..chunk * LANES + LANES])
                .try_into()
                .unwrap();
            let (x, y, z): (&[f32; LANES], &[f32; LANES], &[f32; LANES]) = (
                x.try_into().unwrap(),
                y.try_into().unwrap(),
                z.try_into().unwrap(),
            );
            for l in 0..LANES {
                let e = (x[l] - cx) * (x[l] - cx)
                    + (y[l] - cy) * (y[l] - cy)
                    + (z[l] - cz) * (z[l] - cz);
                // A plain compare-select (unlike f32::min) vectorises.
                let m = if e < d[l] { e } else { d[l] };
                d[l] = m;
                let better = m > best[l];
                best[l] = if better { m } else { best[l] };
                best_i[l] = if better {
                    (chunk * LANES + l) as u32
                } else {
                    best_i[l]
                };
            }
        }
        // Ties go to the lowest index, whatever lane holds it.
        let mut far = 0;
        for l in 1..LANES {
            if best[l] > best[far] || (best[l] == best[far] && best_i[l] < best_i[far]) {
                far = l;
            }
        }
        current = best_i[far] as usize;
        out.push(current as u32);
    }
}

/// A base-frame triangle with its lit vertex colours.
type LitTriangle = ([Point3<f32>; 3], [[f32; 3]; 3]);

/// Area-weighted samples of the scene's surfaces inside `volume` that the camera sees.
///
/// A triangle is picked with probability proportional to its area (among those whose
/// bounding box meets the volume), a point is placed with
/// P = (1 - sqrt r1) V1 + sqrt r1 (1 - r2) V2 + sqrt r1 r2 V3, and kept if it lies in the
/// volume and is not hidden in the noise-free depth image (`depth`, within `tolerance` m).
/// Colours are the interpolated albedo lit like the renderer does. Returns up to `n`
/// points (fewer only if 16 n candidates did not give enough).
#[allow(clippy::too_many_arguments)]
pub fn surface_samples<R: Rng>(
    scene: &Scene,
    camera: &Camera,
    depth: &[f32],
    volume: &Volume,
    n: usize,
    tolerance: f32,
    rng: &mut R,
    points: &mut Vec<[f32; 3]>,
    colors: &mut Vec<[f32; 3]>,
) {
    points.clear();
    colors.clear();
    let (lo, hi) = (volume.min, volume.max());
    // Candidate triangles in the base frame with their lit vertex colours.
    let mut tris: Vec<LitTriangle> = Vec::new();
    let mut cumulative: Vec<f64> = Vec::new();
    let mut total = 0.0f64;
    let eye = camera.position();
    let mut world: Vec<Point3<f32>> = Vec::new();
    for obj in &scene.objects {
        let m = &obj.mesh;
        let has_colors = m.colors.len() == m.vertices.len();
        let (rot, shift) = (
            obj.pose.rotation.to_rotation_matrix().into_inner(),
            obj.pose.translation.vector,
        );
        world.clear();
        world.extend(
            m.vertices
                .iter()
                .map(|v| Point3::from(rot * v.coords + shift)),
        );
        for t in &m.triangles {
            let v = t.map(|i| world[i as usize]);
            let outside =
                (0..3).any(|a| v.iter().all(|p| p[a] < lo[a]) || v.iter().all(|p| p[a] > hi[a]));
            if outside {
                continue;
            }
            let cross: Vector3<f32> = (v[1] - v[0]).cross(&(v[2] - v[0]));
            let area = 0.5 * cross.norm() as f64;
            if area <= 0.0 {
                continue;
            }
            let centre = Point3::from((v[0].coords + v[1].coords + v[2].coords) / 3.0);
            let light = lambert(cross, centre, eye, scene.sun.direction);
            let col = t.map(|i| {
                let a = if has_colors {
                    m.colors[i as usize]
                } else {
                    [0.5; 3]
                };
                [0, 1, 2].map(|c| (a[c] * scene.sun.color[c] * light).clamp(0.0, 1.0))
            });
            total += area;
            tris.push((v, col));
            cumulative.push(total);
        }
    }
    if tris.is_empty() {
        return;
    }
    let (w, h) = (camera.width, camera.height);
    for _ in 0..16 * n {
        if points.len() == n {
            break;
        }
        let pick = rng.random::<f64>() * total;
        let ti = cumulative
            .partition_point(|c| *c < pick)
            .min(tris.len() - 1);
        let (v, col) = &tris[ti];
        let s = rng.random::<f32>().sqrt();
        let r2 = rng.random::<f32>();
        let b = [1.0 - s, s * (1.0 - r2), s * r2];
        let p = Point3::from(v[0].coords * b[0] + v[1].coords * b[1] + v[2].coords * b[2]);
        if !volume.contains([p.x, p.y, p.z]) {
            continue;
        }
        let Some((u, vv, z)) = camera.project(&p) else {
            continue;
        };
        if u < 0.0 || vv < 0.0 || u >= w as f32 || vv >= h as f32 {
            continue;
        }
        if z > depth[vv as usize * w + u as usize] + tolerance {
            continue;
        }
        points.push([p.x, p.y, p.z]);
        colors.push([0, 1, 2].map(|c| b[0] * col[0][c] + b[1] * col[1][c] + b[2] * col[2][c]));
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;

    #[test]
    fn random_subset_is_distinct_then_pads() {
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let mut out = vec![];
        random_subset(100, 40, &mut rng, &mut out);
        let mut s = out.clone();
        s.sort();
        s.dedup();
        assert_eq!(s.len(), 40);
        random_subset(10, 25, &mut rng, &mut out);
        assert_eq!(out.len(), 25);
        assert_eq!(&out[..10], &(0..10).collect::<Vec<u32>>()[..]);
        assert!(out.iter().all(|i| *i < 10));
    }

    /// FPS property: each chosen point is the farthest from those chosen before it, so the
    /// selection radii never increase, and every unselected point lies within the final one.
    #[test]
    fn fps_picks_farthest_points() {
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        let pts: Vec<[f32; 3]> = (0..2000)
            .map(|_| [rng.random(), rng.random(), 0.1 * rng.random::<f32>()])
            .collect();
        let mut out = vec![];
        farthest_point_sampling(&pts, 64, &mut rng, &mut out);
        assert_eq!(out.len(), 64);
        let d =
            |a: [f32; 3], b: [f32; 3]| (0..3).map(|i| (a[i] - b[i]).powi(2)).sum::<f32>().sqrt();
        let min_to = |p: [f32; 3], set: &[u32]| {
            set.iter()
                .map(|&j| d(p, pts[j as usize]))
                .fold(f32::INFINITY, f32::min)
        };
        let mut last = f32::INFINITY;
        for k in 1..out.len() {
            let chosen = min_to(pts[out[k] as usize], &out[..k]);
            let best = pts
                .iter()
                .map(|p| min_to(*p, &out[..k]))
                .fold(0.0, f32::max);
            assert!((chosen - best).abs() < 1e-6, "step {k}: {chosen} < {best}");
            assert!(chosen <= last + 1e-6);
            last = chosen;
        }
        let coverage = pts.iter().map(|p| min_to(*p, &out)).fold(0.0, f32::max);
        assert!(coverage <= last + 1e-6);
        // Far better spread than a random subset of the same size.
        let mut rand_idx = vec![];
        random_subset(pts.len(), 64, &mut rng, &mut rand_idx);
        let rand_cov = pts
            .iter()
            .map(|p| min_to(*p, &rand_idx))
            .fold(0.0, f32::max);
        assert!(coverage < 0.8 * rand_cov, "{coverage} vs {rand_cov}");
    }
}
