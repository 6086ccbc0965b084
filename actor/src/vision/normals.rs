//! Point normals, oriented towards the camera.
//!
//! * [`image_normals`]: uses the image organisation. The normal of a pixel's point is the
//!   area-weighted normal of the fan of triangles to its 8 neighbouring pixels (neighbours
//!   that are in the cloud and within `radius`), i.e. a local plane fit over the 3 x 3 window.
//!   About 9 points, like the reference's 10 nearest neighbours, at a fraction of the cost.
//! * [`radius_normals`]: the reference's method (Open3D hybrid search): PCA of the nearest
//!   points within `radius`, at most `max_neighbours` including the point itself; the normal
//!   is the eigenvector of the smallest covariance eigenvalue.
//!
//! Points with too few neighbours get a zero normal (they add nothing to a leaf's mean).

use nalgebra::{Matrix3, Point3, SymmetricEigen, Vector3};

use super::cloud::Cloud;

/// Ring of the 8 neighbouring pixels in angular order (du, dv).
const RING: [(i32, i32); 8] = [(1, 0), (1, 1), (0, 1), (-1, 1), (-1, 0), (-1, -1), (0, -1), (1, -1)];

/// Fills `cloud.normals` from the pixel neighbourhoods.
pub fn image_normals(cloud: &mut Cloud, eye: Point3<f32>, radius: f32) {
    let (w, h) = (cloud.width as i32, cloud.height as i32);
    let r2 = radius * radius;
    let mut normals = std::mem::take(&mut cloud.normals);
    normals.clear();
    normals.reserve(cloud.len());
    for (i, &pix) in cloud.pixels.iter().enumerate() {
        let (u, v) = ((pix as i32) % w, (pix as i32) / w);
        let p = Vector3::from(cloud.points[i]);
        // Offsets to the usable neighbours, by ring position.
        let mut d: [Option<Vector3<f32>>; 8] = [None; 8];
        for (k, (du, dv)) in RING.iter().enumerate() {
            let (x, y) = (u + du, v + dv);
            if x < 0 || y < 0 || x >= w || y >= h {
                continue;
            }
            let j = cloud.index[(y * w + x) as usize];
            if j >= 0 {
                let q = Vector3::from(cloud.points[j as usize]) - p;
                if q.norm_squared() <= r2 {
                    d[k] = Some(q);
                }
            }
        }
        // Cross products of consecutive usable neighbours less than 180 degrees apart.
        let mut n = Vector3::zeros();
        for k in 0..8 {
            let Some(a) = d[k] else { continue };
            if let Some((_, b)) = (1..4).map(|s| (s, d[(k + s) % 8])).find_map(|(s, b)| b.map(|b| (s, b))) {
                n += a.cross(&b);
            }
        }
        normals.push(orient(n, p, eye));
    }
    cloud.normals = normals;
}

/// Unit normal turned towards `eye`, or zero if degenerate.
fn orient(n: Vector3<f32>, p: Vector3<f32>, eye: Point3<f32>) -> [f32; 3] {
    let Some(n) = n.try_normalize(1e-20) else { return [0.0; 3] };
    let n = if n.dot(&(eye.coords - p)) < 0.0 { -n } else { n };
    [n.x, n.y, n.z]
}

/// Fills `cloud.normals` with the reference's radius / nearest-neighbour PCA normals.
pub fn radius_normals(cloud: &mut Cloud, eye: Point3<f32>, radius: f32, max_neighbours: usize) {
    let grid = Grid::new(&cloud.points, radius / 4.0);
    let mut best: Vec<(f32, u32)> = Vec::with_capacity(max_neighbours + 1);
    let mut normals = std::mem::take(&mut cloud.normals);
    normals.clear();
    for p in &cloud.points {
        grid.nearest(&cloud.points, *p, radius, max_neighbours, &mut best);
        let n = if best.len() < 3 {
            Vector3::zeros()
        } else {
            let pts = best.iter().map(|(_, j)| Vector3::from(cloud.points[*j as usize]).cast::<f64>());
            let mean = pts.clone().sum::<Vector3<f64>>() / best.len() as f64;
            let cov = pts.map(|q| (q - mean) * (q - mean).transpose()).sum::<Matrix3<f64>>();
            let eig = SymmetricEigen::new(cov);
            eig.eigenvectors.column(eig.eigenvalues.imin()).into_owned().cast::<f32>()
        };
        normals.push(orient(n, Vector3::from(*p), eye));
    }
    cloud.normals = normals;
}

/// Uniform grid over the points' bounding box, points bucketed by cell (counting sort).
struct Grid {
    min: [f32; 3],
    cell: f32,
    dims: [i32; 3],
    start: Vec<u32>,
    items: Vec<u32>,
}

impl Grid {
    fn new(points: &[[f32; 3]], cell: f32) -> Self {
        let mut min = [f32::INFINITY; 3];
        let mut max = [f32::NEG_INFINITY; 3];
        for p in points {
            for a in 0..3 {
                min[a] = min[a].min(p[a]);
                max[a] = max[a].max(p[a]);
            }
        }
        if points.is_empty() {
            min = [0.0; 3];
            max = [0.0; 3];
        }
        let dims = [0, 1, 2].map(|a| (((max[a] - min[a]) / cell) as i32 + 1).clamp(1, 512));
        let mut g = Self { min, cell, dims, start: vec![0; (dims[0] * dims[1] * dims[2]) as usize + 1], items: vec![] };
        let cells: Vec<u32> = points.iter().map(|p| g.flat(g.coords(*p))).collect();
        for &c in &cells {
            g.start[c as usize + 1] += 1;
        }
        for i in 1..g.start.len() {
            g.start[i] += g.start[i - 1];
        }
        let mut fill = g.start.clone();
        g.items = vec![0; points.len()];
        for (i, &c) in cells.iter().enumerate() {
            g.items[fill[c as usize] as usize] = i as u32;
            fill[c as usize] += 1;
        }
        g
    }

    fn coords(&self, p: [f32; 3]) -> [i32; 3] {
        [0, 1, 2].map(|a| (((p[a] - self.min[a]) / self.cell) as i32).clamp(0, self.dims[a] - 1))
    }

    fn flat(&self, c: [i32; 3]) -> u32 {
        ((c[2] * self.dims[1] + c[1]) * self.dims[0] + c[0]) as u32
    }

    /// The up to `k` nearest points within `radius` of `p` (itself included), by distance.
    fn nearest(&self, points: &[[f32; 3]], p: [f32; 3], radius: f32, k: usize, best: &mut Vec<(f32, u32)>) {
        best.clear();
        let c = self.coords(p);
        let r2 = radius * radius;
        let shells = (radius / self.cell).ceil() as i32 + 1;
        for r in 0..=shells {
            for dz in -r..=r {
                for dy in -r..=r {
                    for dx in -r..=r {
                        if dx.abs().max(dy.abs()).max(dz.abs()) != r {
                            continue;
                        }
                        let q = [c[0] + dx, c[1] + dy, c[2] + dz];
                        if (0..3).any(|a| q[a] < 0 || q[a] >= self.dims[a]) {
                            continue;
                        }
                        let cell = self.flat(q) as usize;
                        for &j in &self.items[self.start[cell] as usize..self.start[cell + 1] as usize] {
                            let o = points[j as usize];
                            let d2 = (0..3).map(|a| (o[a] - p[a]).powi(2)).sum::<f32>();
                            if d2 > r2 || (best.len() == k && d2 >= best[k - 1].0) {
                                continue;
                            }
                            let at = best.partition_point(|(e, _)| *e <= d2);
                            best.insert(at, (d2, j));
                            best.truncate(k);
                        }
                    }
                }
            }
            // Points in farther shells are more than r cells away.
            let reach = r as f32 * self.cell;
            if best.len() == k && best[k - 1].0 <= reach * reach {
                break;
            }
        }
    }
}

#[cfg(test)]
mod tests;
