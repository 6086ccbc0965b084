//! Triangle clusters with bounding boxes, so the renderer skips whole parts of a mesh
//! (most of a 3 x 3 m terrain, rocks out of view) with one frustum test.
//!
//! Clusters are built once per mesh and cached by identity: the cache keeps a `Weak` to the
//! mesh, which keeps its allocation (and address) from being reused while the entry lives,
//! and a mesh cannot be changed in place while a `Weak` to it exists (`Arc::get_mut` fails).

use std::collections::HashMap;
use std::sync::{Arc, Weak};

use nalgebra::Vector3;

use super::scene::Mesh;

/// Triangles per cluster at most (roughly); small meshes are one cluster.
const CLUSTER_TRIANGLES: usize = 128;

/// A group of nearby triangles, the vertices they use and their local-frame bounding box.
#[derive(Clone, Debug)]
pub struct Cluster {
    pub lo: Vector3<f32>,
    pub hi: Vector3<f32>,
    /// Range in [`MeshClusters::vertices`].
    pub vertices: std::ops::Range<u32>,
    /// Range in [`MeshClusters::triangles`].
    pub triangles: std::ops::Range<u32>,
}

impl Cluster {
    pub fn corners(&self) -> [Vector3<f32>; 8] {
        std::array::from_fn(|i| {
            Vector3::new(
                if i & 1 == 0 { self.lo.x } else { self.hi.x },
                if i & 2 == 0 { self.lo.y } else { self.hi.y },
                if i & 4 == 0 { self.lo.z } else { self.hi.z },
            )
        })
    }
}

/// A mesh split into clusters (vertices shared by two clusters appear in both).
#[derive(Debug)]
pub struct MeshClusters {
    mesh: Weak<Mesh>,
    pub clusters: Vec<Cluster>,
    /// Mesh vertex index of each cluster-local vertex.
    pub vertices: Vec<u32>,
    /// Triangles with indices local to their cluster's vertex range.
    pub triangles: Vec<[u32; 3]>,
}

impl MeshClusters {
    /// Buckets triangles by their centroid on a square grid over the two longest axes of
    /// the mesh's bounding box.
    pub fn build(mesh: &Arc<Mesh>) -> Self {
        let m = &**mesh;
        let (lo, hi) = bounds(m.vertices.iter().map(|v| v.coords));
        let cells = ((m.triangles.len() / CLUSTER_TRIANGLES) as f32)
            .sqrt()
            .ceil()
            .max(1.0) as usize;
        let extent = hi - lo;
        let mut axes = [0usize, 1, 2];
        axes.sort_by(|a, b| extent[*b].total_cmp(&extent[*a]));
        let (u, v) = (axes[0], axes[1]);
        let cell_of = |t: &[u32; 3]| {
            let c = t
                .iter()
                .map(|&i| m.vertices[i as usize].coords)
                .sum::<Vector3<f32>>()
                / 3.0;
            let f = |a: usize| {
                let span = extent[a].max(1e-9);
                (((c[a] - lo[a]) / span * cells as f32) as usize).min(cells - 1)
            };
            f(u) * cells + f(v)
        };
        let keys: Vec<usize> = m.triangles.iter().map(cell_of).collect();
        let mut order: Vec<u32> = (0..m.triangles.len() as u32).collect();
        order.sort_by_key(|&t| keys[t as usize]);
        let mut clusters = Vec::new();
        let (mut vertices, mut triangles) = (Vec::new(), Vec::with_capacity(order.len()));
        // Local index of each mesh vertex in the cluster being built (u32::MAX: not yet).
        let mut local = vec![u32::MAX; m.vertices.len()];
        let mut start = 0;
        while start < order.len() {
            let key = keys[order[start] as usize];
            let end = start
                + order[start..]
                    .iter()
                    .take_while(|&&t| keys[t as usize] == key)
                    .count();
            let (v0, t0) = (vertices.len() as u32, triangles.len() as u32);
            for &t in &order[start..end] {
                triangles.push(m.triangles[t as usize].map(|g| {
                    if local[g as usize] == u32::MAX {
                        local[g as usize] = vertices.len() as u32 - v0;
                        vertices.push(g);
                    }
                    local[g as usize]
                }));
            }
            let ids = &vertices[v0 as usize..];
            ids.iter().for_each(|&g| local[g as usize] = u32::MAX);
            let (lo, hi) = bounds(ids.iter().map(|&g| m.vertices[g as usize].coords));
            clusters.push(Cluster {
                lo,
                hi,
                vertices: v0..vertices.len() as u32,
                triangles: t0..triangles.len() as u32,
            });
            start = end;
        }
        Self {
            mesh: Arc::downgrade(mesh),
            clusters,
            vertices,
            triangles,
        }
    }
}

fn bounds(points: impl Iterator<Item = Vector3<f32>>) -> (Vector3<f32>, Vector3<f32>) {
    points.fold(
        (
            Vector3::repeat(f32::INFINITY),
            Vector3::repeat(f32::NEG_INFINITY),
        ),
        |(lo, hi), p| (lo.inf(&p), hi.sup(&p)),
    )
}

/// Clusters of the meshes seen recently, by mesh identity.
#[derive(Debug, Default)]
pub struct ClusterCache {
    entries: HashMap<usize, MeshClusters>,
}

impl ClusterCache {
    /// The clusters of `mesh`, built on first sight.
    pub fn get(&mut self, mesh: &Arc<Mesh>) -> &MeshClusters {
        let key = Arc::as_ptr(mesh) as usize;
        let fresh = self
            .entries
            .get(&key)
            .is_some_and(|e| e.mesh.ptr_eq(&Arc::downgrade(mesh)));
        if !fresh {
            self.entries.insert(key, MeshClusters::build(mesh));
        }
        &self.entries[&key]
    }

    /// Drops entries of meshes that no longer exist (call now and then).
    pub fn prune(&mut self) {
        self.entries.retain(|_, e| e.mesh.strong_count() > 0);
    }

    pub fn len(&self) -> usize {
        self.entries.len()
    }

    pub fn is_empty(&self) -> bool {
        self.entries.is_empty()
    }
}

#[cfg(test)]
mod tests {
    use super::super::synthetic::heightfield;
    use super::*;

    #[test]
    fn clusters_partition_the_triangles_and_bound_them() {
        let mesh = Arc::new(heightfield(50, 3.0, |x, y| 0.1 * x * y, |_, _| [0.5; 3]));
        let c = MeshClusters::build(&mesh);
        assert!(c.clusters.len() > 10);
        let mut all = vec![];
        for cl in &c.clusters {
            let ids = &c.vertices[cl.vertices.start as usize..cl.vertices.end as usize];
            for t in &c.triangles[cl.triangles.start as usize..cl.triangles.end as usize] {
                let global = t.map(|l| ids[l as usize]);
                all.push(global);
                for &i in &global {
                    let p = mesh.vertices[i as usize].coords;
                    assert!((0..3).all(|a| p[a] >= cl.lo[a] && p[a] <= cl.hi[a]));
                }
            }
        }
        all.sort();
        let mut orig = mesh.triangles.clone();
        orig.sort();
        assert_eq!(all, orig);
    }

    #[test]
    fn cache_follows_mesh_identity() {
        let mut cache = ClusterCache::default();
        let a = Arc::new(heightfield(10, 1.0, |_, _| 0.0, |_, _| [0.5; 3]));
        assert_eq!(cache.get(&a).triangles.len(), 162);
        let b = Arc::new(heightfield(5, 1.0, |_, _| 0.0, |_, _| [0.5; 3]));
        assert_eq!(cache.get(&b).triangles.len(), 32);
        assert_eq!(cache.len(), 2);
        drop(b);
        cache.prune();
        assert_eq!(cache.len(), 1);
    }
}
