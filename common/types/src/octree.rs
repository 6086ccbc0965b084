//! The octree observation: layout, construction from an oriented coloured point cloud,
//! compact encoding and validation.
//!
//! Layout (the thesis' Table 4.1 configuration): depth 4 over the 0.4 m observation cube,
//! so leaves are 2.5 cm voxels on a 16^3 grid; full depth 2 (all 64 depth-2 nodes exist).
//! Only *occupied* leaves are stored, sorted by their Morton key
//! (`key = interleave(x, y, z)`, 12 bits, x in the lowest bit of each triple).
//! Everything else is implied: depth-3 nodes are the parents of occupied leaves, depth-4
//! nodes are all 8 children of those (empty siblings carry zero features), depth 2 is full.
//! Per-leaf features are [nx, ny, nz, d, r, g, b] (see `FEATURES`).
//!
//! * construction: [`Octree::from_points`] / [`OctreeBuilder`] (reusable buffers),
//! * the implied tree for octree convolutions: [`structure`],
//! * the wire format: [`encoding`] ([`Octree::encode`], [`Octree::decode`]),
//! * checks of untrusted input: [`Octree::validate`].

pub mod encoding;
pub mod structure;

use serde::{Deserialize, Serialize};
use thiserror::Error;

pub use encoding::Precision;

/// Octree depth (leaf level).
pub const DEPTH: u32 = 4;
/// Depth up to which every node exists.
pub const FULL_DEPTH: u32 = 2;
/// Leaves per axis at `DEPTH`.
pub const RESOLUTION: usize = 1 << DEPTH;
/// Number of possible leaves (keys are `< LEAF_COUNT`).
pub const LEAF_COUNT: usize = RESOLUTION * RESOLUTION * RESOLUTION;
/// Per-leaf feature channels.
pub const CHANNELS: usize = 7;
/// Names of the feature channels, in order.
pub const FEATURES: [&str; CHANNELS] = ["nx", "ny", "nz", "d", "r", "g", "b"];
/// Tolerance of [`Octree::validate`] on unit-bounded values (covers f16 rounding).
pub const VALIDATION_EPS: f32 = 2e-3;

/// An octree observation: occupied leaves with their Morton keys and features.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Octree {
    /// Morton keys of the occupied leaves, strictly increasing, each < RESOLUTION^3.
    pub keys: Vec<u16>,
    /// Features of each occupied leaf, same order as `keys`.
    pub features: Vec<[f32; CHANNELS]>,
}

/// Why an octree (or its encoding) was rejected.
#[derive(Debug, Error, PartialEq)]
pub enum OctreeError {
    #[error("octree has {keys} keys but {features} feature rows")]
    LengthMismatch { keys: usize, features: usize },
    #[error("octree has no leaves (an empty cloud must become one leaf at the volume centre)")]
    Empty,
    #[error("leaf {index}: key {key} is not below {LEAF_COUNT}")]
    KeyOutOfRange { index: usize, key: u16 },
    #[error(
        "leaf {index}: key {key} does not follow {previous} (keys must be strictly increasing)"
    )]
    KeysNotIncreasing {
        index: usize,
        key: u16,
        previous: u16,
    },
    #[error("leaf {index}: feature `{channel}` = {value} is not finite")]
    NotFinite {
        index: usize,
        channel: &'static str,
        value: f32,
    },
    #[error("leaf {index}: normal norm {norm} exceeds 1")]
    NormalTooLong { index: usize, norm: f32 },
    #[error("leaf {index}: displacement d = {value} is outside [-1, 1]")]
    DisplacementOutOfRange { index: usize, value: f32 },
    #[error("leaf {index}: colour `{channel}` = {value} is outside [0, 1]")]
    ColorOutOfRange {
        index: usize,
        channel: &'static str,
        value: f32,
    },
    #[error("encoded octree: {0}")]
    Format(String),
}

/// The axis-aligned cube the octree covers (the observation volume), in the arm base frame.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Volume {
    /// Minimum corner (m).
    pub min: [f32; 3],
    /// Edge length (m).
    pub edge: f32,
}

impl Volume {
    /// The reference's observation cube: x in [0.3, 0.7], y in [-0.2, 0.2], z in [-0.28, 0.12].
    pub const OBSERVATION: Volume = Volume {
        min: [0.3, -0.2, -0.28],
        edge: 0.4,
    };

    pub fn max(&self) -> [f32; 3] {
        [
            self.min[0] + self.edge,
            self.min[1] + self.edge,
            self.min[2] + self.edge,
        ]
    }

    pub fn center(&self) -> [f32; 3] {
        let h = 0.5 * self.edge;
        [self.min[0] + h, self.min[1] + h, self.min[2] + h]
    }

    /// Edge of one leaf voxel (m).
    pub fn leaf_edge(&self) -> f32 {
        self.edge / RESOLUTION as f32
    }

    /// Whether `p` lies in the closed cube.
    pub fn contains(&self, p: [f32; 3]) -> bool {
        (0..3).all(|i| p[i] >= self.min[i] && p[i] <= self.min[i] + self.edge)
    }

    /// `p` in leaf units (0..16 along each axis inside the cube).
    pub fn to_leaf_units(&self, p: [f32; 3]) -> [f32; 3] {
        let s = RESOLUTION as f32 / self.edge;
        [
            (p[0] - self.min[0]) * s,
            (p[1] - self.min[1]) * s,
            (p[2] - self.min[2]) * s,
        ]
    }

    /// Integer leaf coordinates of `p`, or `None` outside the cube. Points on the upper
    /// faces belong to the last leaf.
    pub fn leaf_of(&self, p: [f32; 3]) -> Option<[u8; 3]> {
        if !self.contains(p) {
            return None;
        }
        let u = self.to_leaf_units(p);
        let c = |v: f32| (v as i32).clamp(0, RESOLUTION as i32 - 1) as u8;
        Some([c(u[0]), c(u[1]), c(u[2])])
    }
}

impl Default for Volume {
    fn default() -> Self {
        Self::OBSERVATION
    }
}

/// Morton key of integer coordinates (4 bits each at depth 4; up to 5 bits fit a u16).
pub fn morton_encode(c: [u8; 3]) -> u16 {
    let mut key = 0u16;
    for bit in 0..5 {
        for (axis, &v) in c.iter().enumerate() {
            key |= (((v >> bit) & 1) as u16) << (3 * bit + axis);
        }
    }
    key
}

/// Integer coordinates of a Morton key (inverse of [`morton_encode`]).
pub fn morton_decode(key: u16) -> [u8; 3] {
    let mut c = [0u8; 3];
    for bit in 0..5 {
        for (axis, v) in c.iter_mut().enumerate() {
            *v |= (((key >> (3 * bit + axis)) & 1) as u8) << bit;
        }
    }
    c
}

/// Builds octrees from oriented coloured point clouds, reusing its buffers between calls.
#[derive(Clone, Debug)]
pub struct OctreeBuilder {
    /// Per-leaf sums: point (3), normal (3), colour (3), count.
    sums: Vec<[f32; 10]>,
    touched: Vec<u16>,
}

impl Default for OctreeBuilder {
    fn default() -> Self {
        Self {
            sums: vec![[0.0; 10]; LEAF_COUNT],
            touched: Vec::with_capacity(1024),
        }
    }
}

impl OctreeBuilder {
    /// The octree of the points inside `volume` (points outside are ignored).
    ///
    /// Per leaf: normal = normalised mean of the point normals (zero if they cancel),
    /// d = (2/sqrt(3)) * dot(frac(mean point in leaf units) - 0.5, normal), rgb = mean colour
    /// clamped to [0, 1] (zero without colours). No point inside: one leaf at the volume
    /// centre with zero normal, zero d and black colour (the reference's empty-cloud rule).
    pub fn build(
        &mut self,
        volume: &Volume,
        points: &[[f32; 3]],
        normals: &[[f32; 3]],
        colors: Option<&[[f32; 3]]>,
    ) -> Octree {
        assert_eq!(points.len(), normals.len(), "one normal per point");
        if let Some(c) = colors {
            assert_eq!(points.len(), c.len(), "one colour per point");
        }
        for (i, p) in points.iter().enumerate() {
            let Some(leaf) = volume.leaf_of(*p) else {
                continue;
            };
            let key = morton_encode(leaf);
            let s = &mut self.sums[key as usize];
            if s[9] == 0.0 {
                self.touched.push(key);
            }
            let n = normals[i];
            let c = colors.map_or([0.0; 3], |c| c[i]);
            let u = volume.to_leaf_units(*p);
            let vals = [u[0], u[1], u[2], n[0], n[1], n[2], c[0], c[1], c[2], 1.0];
            for (acc, v) in s.iter_mut().zip(vals) {
                *acc += v;
            }
        }
        if self.touched.is_empty() {
            // The centre lies on the corner of leaf (8, 8, 8) (rounding could pick a neighbour).
            let centre = [(RESOLUTION / 2) as u8; 3];
            return Octree {
                keys: vec![morton_encode(centre)],
                features: vec![[0.0; CHANNELS]],
            };
        }
        self.touched.sort_unstable();
        let mut tree = Octree {
            keys: Vec::with_capacity(self.touched.len()),
            features: Vec::with_capacity(self.touched.len()),
        };
        for &key in &self.touched {
            let s = std::mem::replace(&mut self.sums[key as usize], [0.0; 10]);
            tree.keys.push(key);
            tree.features.push(leaf_features(key, &s));
        }
        self.touched.clear();
        tree
    }
}

/// Features of one leaf from its sums (point in leaf units, normal, colour, count).
fn leaf_features(key: u16, s: &[f32; 10]) -> [f32; CHANNELS] {
    let inv = 1.0 / s[9];
    let leaf = morton_decode(key);
    let mut n = [s[3] * inv, s[4] * inv, s[5] * inv];
    let norm = (n[0] * n[0] + n[1] * n[1] + n[2] * n[2]).sqrt();
    if norm > 1e-6 {
        n.iter_mut().for_each(|v| *v /= norm);
    } else {
        n = [0.0; 3];
    }
    let mut d = 0.0;
    for a in 0..3 {
        // The mean of points inside a leaf lies inside it, so this is its fractional part.
        let frac = (s[a] * inv - leaf[a] as f32).clamp(0.0, 1.0);
        d += (frac - 0.5) * n[a];
    }
    d = (d * 2.0 / 3f32.sqrt()).clamp(-1.0, 1.0);
    let c = |v: f32| (v * inv).clamp(0.0, 1.0);
    [n[0], n[1], n[2], d, c(s[6]), c(s[7]), c(s[8])]
}

impl Octree {
    /// The octree of an oriented (optionally coloured) point cloud; see [`OctreeBuilder::build`].
    pub fn from_points(
        volume: &Volume,
        points: &[[f32; 3]],
        normals: &[[f32; 3]],
        colors: Option<&[[f32; 3]]>,
    ) -> Self {
        OctreeBuilder::default().build(volume, points, normals, colors)
    }

    /// Number of occupied leaves.
    pub fn len(&self) -> usize {
        self.keys.len()
    }

    pub fn is_empty(&self) -> bool {
        self.keys.is_empty()
    }

    /// Integer coordinates (0..16 per axis) of leaf `i`.
    pub fn leaf_coords(&self, i: usize) -> [u8; 3] {
        morton_decode(self.keys[i])
    }

    /// Index of the leaf with `key`, if occupied.
    pub fn find(&self, key: u16) -> Option<usize> {
        self.keys.binary_search(&key).ok()
    }

    /// Checks an octree from an untrusted source: matching lengths, at least one leaf, keys
    /// strictly increasing and < 4096, finite features, normal norm <= 1 + eps,
    /// |d| <= 1 + eps, colours in [0, 1] (eps = [`VALIDATION_EPS`]).
    pub fn validate(&self) -> Result<(), OctreeError> {
        if self.keys.len() != self.features.len() {
            return Err(OctreeError::LengthMismatch {
                keys: self.keys.len(),
                features: self.features.len(),
            });
        }
        if self.keys.is_empty() {
            return Err(OctreeError::Empty);
        }
        let eps = VALIDATION_EPS;
        for (index, (&key, f)) in self.keys.iter().zip(&self.features).enumerate() {
            if key as usize >= LEAF_COUNT {
                return Err(OctreeError::KeyOutOfRange { index, key });
            }
            if index > 0 && key <= self.keys[index - 1] {
                return Err(OctreeError::KeysNotIncreasing {
                    index,
                    key,
                    previous: self.keys[index - 1],
                });
            }
            if let Some(c) = f.iter().position(|v| !v.is_finite()) {
                return Err(OctreeError::NotFinite {
                    index,
                    channel: FEATURES[c],
                    value: f[c],
                });
            }
            let norm = (f[0] * f[0] + f[1] * f[1] + f[2] * f[2]).sqrt();
            if norm > 1.0 + eps {
                return Err(OctreeError::NormalTooLong { index, norm });
            }
            if f[3].abs() > 1.0 + eps {
                return Err(OctreeError::DisplacementOutOfRange { index, value: f[3] });
            }
            if let Some(c) = (4..7).find(|&c| !(0.0..=1.0).contains(&f[c])) {
                return Err(OctreeError::ColorOutOfRange {
                    index,
                    channel: FEATURES[c],
                    value: f[c],
                });
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests;
