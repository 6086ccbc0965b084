//! The implied tree of an [`Octree`], as an O-CNN style network walks it.
//!
//! * depth 2 is full: 64 nodes, node `k` has Morton key `k` (4 x 4 x 4 grid);
//! * depth 3: the 8 children of every depth-2 node that has a leaf below it;
//! * depth 4: the 8 children of every depth-3 node that has a leaf below it; the occupied ones
//!   are the stored leaves, their empty siblings carry zero features.
//!
//! Every level is sorted by Morton key, and children of one parent are 8 consecutive nodes in
//! child-index order (`key & 7`), so pooling children into parents is a reshape to
//! `[parents, 8, channels]` followed by a max over the middle axis.

use super::{morton_decode, morton_encode, Octree, CHANNELS, RESOLUTION};

/// The node lists of depths 3 and 4 below the full depth 2.
#[derive(Clone, Debug, PartialEq)]
pub struct Structure {
    /// Depth-3 nodes (8 per occupied depth-2 node), sorted Morton keys (< 512).
    pub depth3: Vec<u16>,
    /// Per depth-3 node: whether it has leaves below (is a parent of a depth-4 group).
    pub depth3_occupied: Vec<bool>,
    /// Depth-4 nodes (8 per occupied depth-3 node), sorted Morton keys (< 4096).
    pub depth4: Vec<u16>,
    /// Per depth-4 node: the index of its leaf in `Octree::keys`, or `None` for an empty sibling.
    pub depth4_leaf: Vec<Option<u32>>,
    /// Per group of 8 depth-4 nodes: the index of their parent in `depth3`.
    pub depth4_parent: Vec<u32>,
    /// Per group of 8 depth-3 nodes: their parent's depth-2 key (= index in the full level).
    pub depth3_parent: Vec<u32>,
}

impl Structure {
    /// The structure implied by the leaf keys of a valid octree (keys strictly increasing,
    /// as [`Octree::validate`] checks).
    pub fn of(tree: &Octree) -> Self {
        let occupied3 = dedup_parents(&tree.keys);
        let occupied2 = dedup_parents(&occupied3);
        let depth3 = children(&occupied2);
        let depth4 = children(&occupied3);
        let depth3_occupied = depth3
            .iter()
            .map(|k| occupied3.binary_search(k).is_ok())
            .collect();
        let mut leaf = tree.keys.iter().enumerate().peekable();
        let depth4_leaf = depth4
            .iter()
            .map(|k| match leaf.peek() {
                Some((i, lk)) if *lk == k => {
                    let i = *i as u32;
                    leaf.next();
                    Some(i)
                }
                _ => None,
            })
            .collect();
        let depth4_parent = occupied3
            .iter()
            .map(|p| {
                depth3
                    .binary_search(p)
                    .expect("occupied depth-3 node is listed") as u32
            })
            .collect();
        let depth3_parent = occupied2.iter().map(|&p| p as u32).collect();
        Self {
            depth3,
            depth3_occupied,
            depth4,
            depth4_leaf,
            depth4_parent,
            depth3_parent,
        }
    }
}

/// Sorted unique parent keys of sorted child keys.
fn dedup_parents(keys: &[u16]) -> Vec<u16> {
    let mut parents: Vec<u16> = keys.iter().map(|k| k >> 3).collect();
    parents.dedup();
    parents
}

/// All 8 children of each parent, in order.
fn children(parents: &[u16]) -> Vec<u16> {
    parents
        .iter()
        .flat_map(|p| (0..8).map(move |c| (p << 3) | c))
        .collect()
}

impl Octree {
    /// The implied tree below the full depth (see [`Structure`]).
    pub fn structure(&self) -> Structure {
        Structure::of(self)
    }

    /// Features of the depth-4 node list of [`Structure::depth4`]: the leaf's features for
    /// occupied nodes, zeros for empty siblings (8 rows per occupied depth-3 node).
    pub fn depth4_features(&self, structure: &Structure) -> Vec<[f32; CHANNELS]> {
        structure
            .depth4_leaf
            .iter()
            .map(|l| l.map_or([0.0; CHANNELS], |i| self.features[i as usize]))
            .collect()
    }

    /// The leaves as a dense channel-major grid `[CHANNELS][z][y][x]` of 16^3 cells each
    /// (`out[c * 4096 + z * 256 + y * 16 + x]`), zeros where empty. `out.len()` must be 7 * 4096.
    pub fn to_dense(&self, out: &mut [f32]) {
        let cells = RESOLUTION * RESOLUTION * RESOLUTION;
        assert_eq!(out.len(), CHANNELS * cells, "dense grid size");
        out.fill(0.0);
        for (k, f) in self.keys.iter().zip(&self.features) {
            let [x, y, z] = morton_decode(*k).map(|v| v as usize);
            let cell = (z * RESOLUTION + y) * RESOLUTION + x;
            for (c, v) in f.iter().enumerate() {
                out[c * cells + cell] = *v;
            }
        }
    }
}

/// For each node of a sorted key list at `depth`, the index in that list of each of its 27
/// neighbours (itself included) or -1 where absent. Offset index `(dx+1) + 3(dy+1) + 9(dz+1)`
/// for dx, dy, dz in {-1, 0, 1}: the kernel layout of a 3x3x3 octree convolution.
pub fn neighbours(keys: &[u16], depth: u32) -> Vec<[i32; 27]> {
    let side = 1i32 << depth;
    keys.iter()
        .map(|&k| {
            let c = morton_decode(k).map(|v| v as i32);
            let mut row = [-1i32; 27];
            for dz in -1..=1 {
                for dy in -1..=1 {
                    for dx in -1..=1 {
                        let n = [c[0] + dx, c[1] + dy, c[2] + dz];
                        if n.iter().all(|v| (0..side).contains(v)) {
                            let key = morton_encode(n.map(|v| v as u8));
                            if let Ok(i) = keys.binary_search(&key) {
                                row[((dx + 1) + 3 * (dy + 1) + 9 * (dz + 1)) as usize] = i as i32;
                            }
                        }
                    }
                }
            }
            row
        })
        .collect()
}
