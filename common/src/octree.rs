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

use serde::{Deserialize, Serialize};

/// Octree depth (leaf level).
pub const DEPTH: u32 = 4;
/// Depth up to which every node exists.
pub const FULL_DEPTH: u32 = 2;
/// Leaves per axis at `DEPTH`.
pub const RESOLUTION: usize = 1 << DEPTH;
/// Per-leaf feature channels.
pub const CHANNELS: usize = 7;

/// An octree observation: occupied leaves with their Morton keys and features.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Octree {
    /// Morton keys of the occupied leaves, strictly increasing, each < RESOLUTION^3.
    pub keys: Vec<u16>,
    /// Features of each occupied leaf, same order as `keys`.
    pub features: Vec<[f32; CHANNELS]>,
}
