//! Index structures of a batch of octrees for the octree CNN, built on the CPU in plain Rust.
//!
//! The octrees of a batch are concatenated (O-CNN style): the rows of every level are the
//! nodes of octree 0, then octree 1, ... Two levels are convolved:
//! - level 4: input rows are the occupied leaves; the convolution is evaluated at all 8
//!   children of every occupied depth-3 node ("octets"), i.e. at every depth-4 node present;
//! - level 3: input rows are the occupied depth-3 nodes (the level-4 octets, same order); the
//!   convolution is evaluated at all 8 children of every depth-2 node that has children.
//!
//! Present nodes without data (empty siblings) and absent nodes both read as zero, so only
//! occupied nodes need rows; every other neighbour points at a sentinel zero row (index
//! `num_rows`). For each octet, `block` lists the 4x4x4 neighbourhood of its 8 children
//! (z-major: `z * 16 + y * 4 + x`, covering child coordinates `2p - 1 ..= 2p + 2`).
//!
//! Each level ends with one extra *zero octet* whose block is all sentinels: its convolution
//! is exactly zero (no bias), so after pooling it is the zero row the next level needs as its
//! sentinel, without any concatenation in the network.

use thiserror::Error;

use types::octree::{Octree, CHANNELS, DEPTH, FULL_DEPTH, RESOLUTION};

/// Nodes of depth 2 per octree (the full level that is flattened).
pub const FULL_NODES: usize = 1 << (3 * FULL_DEPTH);

/// An octree that violates the layout of [`types::octree`].
#[derive(Debug, Error, PartialEq)]
pub enum OctreeIndexError {
    #[error("octree {octree}: {keys} keys but {features} feature rows")]
    LengthMismatch {
        octree: usize,
        keys: usize,
        features: usize,
    },
    #[error(
        "octree {octree}: keys must be strictly increasing and < {max}, found {key} at {position}"
    )]
    BadKey {
        octree: usize,
        position: usize,
        key: u16,
        max: usize,
    },
}

/// Index of one convolved level (see the module docs).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct LevelIndex {
    /// Input rows; the sentinel zero row is `num_rows`.
    pub num_rows: usize,
    /// Octets (parents whose 8 children are convolved); the next level's rows, same order.
    /// The zero octet comes on top: it is octet `num_octets`.
    pub num_octets: usize,
    /// `[(num_octets + 1) * 64]` rows of the 4x4x4 neighbourhood of each octet.
    pub block: Vec<i64>,
}

/// Everything the octree CNN needs about a batch, on the CPU.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct OctreeIndex {
    pub num_octrees: usize,
    /// `[leaves * CHANNELS]` features of the occupied leaves, row-major.
    pub leaf_features: Vec<f32>,
    pub level4: LevelIndex,
    pub level3: LevelIndex,
    /// `[num_octrees * 64]`: for each depth-2 node (Morton order), its level-3 octet or the
    /// zero octet `level3.num_octets` when it has no children.
    pub full: Vec<i64>,
}

/// Morton key of `(x, y, z)` with `bits` bits per axis (x in the lowest bit of each triple).
pub fn morton_encode(x: usize, y: usize, z: usize, bits: u32) -> usize {
    (0..bits).fold(0, |k, i| {
        k | ((x >> i) & 1) << (3 * i)
            | ((y >> i) & 1) << (3 * i + 1)
            | ((z >> i) & 1) << (3 * i + 2)
    })
}

/// Inverse of [`morton_encode`].
pub fn morton_decode(key: usize, bits: u32) -> (usize, usize, usize) {
    (0..bits).fold((0, 0, 0), |(x, y, z), i| {
        (
            x | ((key >> (3 * i)) & 1) << i,
            y | ((key >> (3 * i + 1)) & 1) << i,
            z | ((key >> (3 * i + 2)) & 1) << i,
        )
    })
}

/// Per-octree scratch: which global row each node of a level occupies. One entry past the
/// nodes stays -1: the key [`Neighbourhoods`] gives for a neighbour outside the grid.
struct Lookup {
    rows: Vec<i64>,
    touched: Vec<usize>,
}

impl Lookup {
    fn new(nodes: usize) -> Self {
        Self {
            rows: vec![-1; nodes + 1],
            touched: Vec::new(),
        }
    }
    fn set(&mut self, key: usize, row: i64) {
        self.rows[key] = row;
        self.touched.push(key);
    }
    fn clear(&mut self) {
        for &k in &self.touched {
            self.rows[k] = -1;
        }
        self.touched.clear();
    }
}

/// For every parent of a level (key at `bits - 1` bits), the keys (at `bits` bits) of the
/// 4x4x4 neighbourhood of its 8 children in block order, or `8^bits` (the [`Lookup`]'s
/// always-missing entry) outside the grid: computed once, so a block is 64 table reads.
struct Neighbourhoods {
    keys: Vec<u16>,
}

impl Neighbourhoods {
    fn new(bits: u32) -> Self {
        let res = 1i64 << bits;
        let outside = 1u16 << (3 * bits);
        let mut keys = Vec::with_capacity((1 << (3 * (bits - 1))) * 64);
        for parent in 0..1usize << (3 * (bits - 1)) {
            let (px, py, pz) = morton_decode(parent, bits - 1);
            keys.extend((0..64).map(|b: usize| {
                let (x, y, z) = (
                    2 * px as i64 - 1 + (b & 3) as i64,
                    2 * py as i64 - 1 + ((b >> 2) & 3) as i64,
                    2 * pz as i64 - 1 + (b >> 4) as i64,
                );
                let inside = [x, y, z].iter().all(|c| (0..res).contains(c));
                if inside {
                    morton_encode(x as usize, y as usize, z as usize, bits) as u16
                } else {
                    outside
                }
            }));
        }
        Self { keys }
    }

    /// The tables of the two convolved levels (depth 4 and depth 3).
    fn levels() -> &'static [Neighbourhoods; 2] {
        static TABLES: std::sync::OnceLock<[Neighbourhoods; 2]> = std::sync::OnceLock::new();
        TABLES.get_or_init(|| [Self::new(DEPTH), Self::new(DEPTH - 1)])
    }

    fn of(&self, parent: usize) -> &[u16] {
        &self.keys[parent * 64..(parent + 1) * 64]
    }
}

/// Appends the block rows of one octet at `parent`, reading the rows of its neighbours from
/// `lookup`; missing nodes get -1 (patched to the sentinel later).
fn push_octet(level: &mut LevelIndex, lookup: &Lookup, table: &Neighbourhoods, parent: usize) {
    let mut block = [0i64; 64];
    for (slot, &k) in block.iter_mut().zip(table.of(parent)) {
        *slot = lookup.rows[k as usize];
    }
    level.block.extend_from_slice(&block);
}

/// Missing entries (-1) become `sentinel`; a select, not a branch (about half the entries
/// are missing, in no pattern a branch predictor learns).
fn patch_sentinel(v: &mut [i64], sentinel: usize) {
    let s = sentinel as i64;
    for r in v.iter_mut() {
        *r = if *r < 0 { s } else { *r };
    }
}

impl OctreeIndex {
    /// Builds the index of a batch; fails on octrees that break the layout.
    pub fn build(octrees: &[&Octree]) -> Result<Self, OctreeIndexError> {
        let leaves: usize = octrees.iter().map(|o| o.keys.len()).sum();
        let mut idx = OctreeIndex {
            num_octrees: octrees.len(),
            ..Default::default()
        };
        idx.leaf_features.reserve(leaves * CHANNELS);
        let mut lut4 = Lookup::new(RESOLUTION.pow(3));
        let mut lut3 = Lookup::new((RESOLUTION / 2).pow(3));
        let mut parents3 = Vec::new();
        let mut parents2 = Vec::new();
        let [table4, table3] = Neighbourhoods::levels();
        for (o, tree) in octrees.iter().enumerate() {
            validate(o, tree)?;
            // Level 4: rows are the leaves; octets are their distinct parents.
            parents3.clear();
            for (&key, f) in tree.keys.iter().zip(&tree.features) {
                lut4.set(key as usize, idx.level4.num_rows as i64);
                idx.level4.num_rows += 1;
                idx.leaf_features.extend_from_slice(f);
                let p = key as usize >> 3;
                if parents3.last() != Some(&p) {
                    parents3.push(p);
                }
            }
            // Level 3: rows are those parents (the level-4 octets, in the same order).
            parents2.clear();
            for &p in &parents3 {
                push_octet(&mut idx.level4, &lut4, table4, p);
                lut3.set(p, idx.level4.num_octets as i64);
                idx.level4.num_octets += 1;
                idx.level3.num_rows += 1;
                if parents2.last() != Some(&(p >> 3)) {
                    parents2.push(p >> 3);
                }
            }
            let mut full = [-1i64; FULL_NODES];
            for &q in &parents2 {
                push_octet(&mut idx.level3, &lut3, table3, q);
                full[q] = idx.level3.num_octets as i64;
                idx.level3.num_octets += 1;
            }
            idx.full.extend_from_slice(&full);
            lut4.clear();
            lut3.clear();
        }
        // The zero octets; level 3 reads the level-4 zero octet as its sentinel row.
        idx.level4.block.extend_from_slice(&[-1; 64]);
        idx.level3.block.extend_from_slice(&[-1; 64]);
        patch_sentinel(&mut idx.level4.block, idx.level4.num_rows);
        patch_sentinel(&mut idx.level3.block, idx.level3.num_rows);
        patch_sentinel(&mut idx.full, idx.level3.num_octets);
        Ok(idx)
    }

    /// Depth-4 nodes present in the batch (8 per occupied depth-3 node).
    pub fn depth4_nodes(&self) -> usize {
        8 * self.level4.num_octets
    }
}

fn validate(o: usize, tree: &Octree) -> Result<(), OctreeIndexError> {
    if tree.keys.len() != tree.features.len() {
        return Err(OctreeIndexError::LengthMismatch {
            octree: o,
            keys: tree.keys.len(),
            features: tree.features.len(),
        });
    }
    let max = RESOLUTION.pow(3);
    let mut prev: Option<u16> = None;
    for (i, &k) in tree.keys.iter().enumerate() {
        if k as usize >= max || prev.is_some_and(|p| k <= p) {
            return Err(OctreeIndexError::BadKey {
                octree: o,
                position: i,
                key: k,
                max,
            });
        }
        prev = Some(k);
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tree(keys: &[u16]) -> Octree {
        Octree {
            keys: keys.to_vec(),
            features: keys.iter().map(|&k| [k as f32; CHANNELS]).collect(),
        }
    }

    #[test]
    fn morton_round_trip() {
        for key in 0..4096 {
            let (x, y, z) = morton_decode(key, 4);
            assert_eq!(morton_encode(x, y, z, 4), key);
        }
        assert_eq!(morton_encode(1, 0, 0, 4), 1);
        assert_eq!(morton_encode(0, 1, 0, 4), 2);
        assert_eq!(morton_encode(0, 0, 1, 4), 4);
    }

    #[test]
    fn neighbours_are_found_by_key() {
        // Leaves (0,0,0) and (1,0,0) share a parent; (2,0,0) has another.
        let k = |x, y, z| morton_encode(x, y, z, 4) as u16;
        let mut keys = vec![k(0, 0, 0), k(1, 0, 0), k(2, 0, 0)];
        keys.sort();
        let idx = OctreeIndex::build(&[&tree(&keys)]).unwrap();
        assert_eq!(idx.level4.num_rows, 3);
        assert_eq!(idx.level4.num_octets, 2);
        assert_eq!(idx.level3.num_rows, 2);
        assert_eq!(idx.level3.num_octets, 1);
        // Block of octet 0 covers x, y, z in -1..=2: leaves at local (1,1,1), (2,1,1), (3,1,1).
        let b = &idx.level4.block[..64];
        assert_eq!((b[21], b[22], b[23]), (0, 1, 2));
        assert_eq!(b[0], 3); // (-1,-1,-1) is outside: sentinel
        assert_eq!(b.iter().filter(|&&r| r != 3).count(), 3);
        // Octet 1 (parent (1,0,0)) sees leaf (1,0,0) at local (0,1,1) and (2,0,0) at (1,1,1).
        assert_eq!(
            (idx.level4.block[64 + 20], idx.level4.block[64 + 21]),
            (1, 2)
        );
        assert!(
            idx.level4.block[128..].iter().all(|&r| r == 3),
            "the zero octet"
        );
        let full_row = idx.full.iter().filter(|&&r| r != 1).count();
        assert_eq!(full_row, 1);
    }

    #[test]
    fn rows_of_a_batch_are_concatenated() {
        let a = tree(&[0, 9]);
        let b = tree(&[4095]);
        let idx = OctreeIndex::build(&[&a, &b]).unwrap();
        assert_eq!(idx.level4.num_rows, 3);
        assert_eq!(idx.level4.num_octets, 3);
        assert_eq!(idx.full.len(), 2 * FULL_NODES);
        assert_eq!(idx.level3.num_octets, 2);
        assert_eq!(idx.full[0], 0);
        assert_eq!(idx.full[FULL_NODES + 63], 1);
        assert_eq!(idx.full[1], 2); // sentinel
        assert_eq!(idx.level4.block.len(), 4 * 64);
        assert!(idx.level4.block.iter().all(|&r| (0..=3).contains(&r)));
        assert!(idx.level3.block.iter().all(|&r| (0..=3).contains(&r)));
    }

    /// Every level-4 block entry is the row of the leaf at that neighbour's coordinates, found
    /// by searching the keys (or the sentinel), on an octree with leaves at the grid's faces.
    #[test]
    fn blocks_hold_the_rows_of_the_neighbours() {
        let keys: Vec<u16> = (0..4096u32)
            .filter(|k| (k * 37 + 11) % 7 < 2)
            .map(|k| k as u16)
            .collect();
        let idx = OctreeIndex::build(&[&tree(&keys)]).unwrap();
        let mut parents: Vec<usize> = keys.iter().map(|&k| k as usize >> 3).collect();
        parents.dedup();
        assert_eq!(idx.level4.num_octets, parents.len());
        let sentinel = keys.len() as i64;
        for (o, &p) in parents.iter().enumerate() {
            let (px, py, pz) = morton_decode(p, 3);
            for b in 0..64 {
                let c = [
                    2 * px as i64 - 1 + (b & 3) as i64,
                    2 * py as i64 - 1 + ((b >> 2) & 3) as i64,
                    2 * pz as i64 - 1 + (b >> 4) as i64,
                ];
                let expected = if c.iter().all(|v| (0..16).contains(v)) {
                    let key = morton_encode(c[0] as usize, c[1] as usize, c[2] as usize, 4);
                    keys.binary_search(&(key as u16))
                        .map_or(sentinel, |row| row as i64)
                } else {
                    sentinel
                };
                assert_eq!(
                    idx.level4.block[o * 64 + b],
                    expected,
                    "octet {o}, entry {b}"
                );
            }
        }
    }

    #[test]
    fn bad_octrees_are_rejected() {
        let e = OctreeIndex::build(&[&tree(&[5, 5])]).unwrap_err();
        assert!(matches!(e, OctreeIndexError::BadKey { position: 1, .. }));
        let e = OctreeIndex::build(&[&tree(&[4096])]).unwrap_err();
        assert!(matches!(e, OctreeIndexError::BadKey { position: 0, .. }));
        let mut t = tree(&[1]);
        t.features.clear();
        assert!(matches!(
            OctreeIndex::build(&[&t]).unwrap_err(),
            OctreeIndexError::LengthMismatch { .. }
        ));
    }
}
