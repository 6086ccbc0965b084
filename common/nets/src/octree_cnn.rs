//! The octree CNN of thesis Table 4.1 (O-CNN based), over a whole batch of octrees at once.
//!
//! depth 4: 3x3x3 octree conv 7 -> 32 (no bias, Xavier-uniform), ReLU, max-pool to depth 3;
//! depth 3: 3x3x3 octree conv 32 -> 64, ReLU, max-pool to depth 2;
//! depth 2 (full, 64 nodes): 1x1 conv 64 -> 16 (bias), ReLU, flattened (1024) -> linear 248, ReLU.
//!
//! The convolution of an octet (the 8 children of one parent) reads the 4x4x4 block of nodes
//! around it (see [`super::octree_index`]): one gather (`embedding`, whose backward is a
//! parallel row accumulation) collects all blocks of the batch, one dense `conv3d` without
//! padding turns each 4x4x4 block into its 2x2x2 children, and the max over those 8 children
//! is the pooled parent. Because the children of an octet are contiguous, pooling needs no
//! index; ReLU is applied after the max (`max(relu(x)) = relu(max(x))`, 8x fewer elements).

use tch::nn::{self, Init};
use tch::{Device, Tensor};

use super::layers::Linear;
use super::octree_index::{LevelIndex, OctreeIndex, FULL_NODES};
use types::octree::CHANNELS;

/// Channels after the depth-4, depth-3 and depth-2 convolutions (thesis Table 4.1).
pub const CONV_CHANNELS: [i64; 3] = [32, 64, 16];

/// One level of an [`OctreeIndex`] on the device.
#[derive(Debug)]
pub struct LevelTensors {
    pub num_rows: i64,
    /// Octets, the zero octet included.
    pub num_octets: i64,
    /// `[num_octets * 64]` (int64).
    pub block: Tensor,
}

impl LevelTensors {
    fn new(level: &LevelIndex, device: Device) -> Self {
        Self {
            num_rows: level.num_rows as i64,
            num_octets: level.num_octets as i64 + 1,
            block: Tensor::from_slice(&level.block).to_device(device),
        }
    }
}

/// A batch of octrees ready for the network: features and indices uploaded once.
#[derive(Debug)]
pub struct OctreeBatch {
    pub num_octrees: i64,
    /// `[leaves + 1, CHANNELS]`, the last row zero (the level-4 sentinel).
    pub leaf_features: Tensor,
    pub level4: LevelTensors,
    pub level3: LevelTensors,
    /// `[num_octrees * 64]` (int64), see [`OctreeIndex::full`].
    pub full: Tensor,
}

impl OctreeBatch {
    pub fn new(index: &OctreeIndex, device: Device) -> Self {
        let mut features = Vec::with_capacity(index.leaf_features.len() + CHANNELS);
        features.extend_from_slice(&index.leaf_features);
        features.extend_from_slice(&[0.0; CHANNELS]);
        Self {
            num_octrees: index.num_octrees as i64,
            leaf_features: Tensor::from_slice(&features)
                .view([-1, CHANNELS as i64])
                .to_device(device),
            level4: LevelTensors::new(&index.level4, device),
            level3: LevelTensors::new(&index.level3, device),
            full: Tensor::from_slice(&index.full).to_device(device),
        }
    }
}

/// 3x3x3 octree convolution at the children of each octet, before the activation:
/// `[rows + 1, Cin]` (last row zero) -> `[octets, Cout, 2, 2, 2]` (children at `[z, y, x]`).
/// `weight` is `[Cout, Cin, 3, 3, 3]` with kernel axes `(dz, dy, dx)`.
pub fn octree_conv(rows: &Tensor, level: &LevelTensors, weight: &Tensor) -> Tensor {
    let cin = rows.size()[1];
    let blocks = gather_rows(rows, &level.block, level.num_rows);
    // [octets, z, y, x, C] viewed as NCDHW: the channels-last layout conv3d handles natively.
    let blocks = blocks
        .view([level.num_octets, 4, 4, 4, cin])
        .permute([0, 4, 1, 2, 3]);
    blocks.conv3d(weight, None::<Tensor>, [1, 1, 1], [0, 0, 0], [1, 1, 1], 1)
}

/// `rows[index]`, whose backward skips the references to the zero row `sentinel` (half of
/// all block entries): that row is a ReLU output at zero, so no gradient flows through it.
fn gather_rows(rows: &Tensor, index: &Tensor, sentinel: i64) -> Tensor {
    Tensor::embedding(rows, index, sentinel, false, false)
}

/// Max over the 8 children of each octet: `[octets, C, 2, 2, 2]` -> `[octets, C]`. One
/// vectorised pooling kernel over the conv's channels-last output (a permute, copy and
/// `max_dim` over 8 took a fifth of the forward).
pub fn pool_children(children: &Tensor) -> Tensor {
    let octets = children.size()[0];
    children
        .max_pool3d([2, 2, 2], [2, 2, 2], [0, 0, 0], [1, 1, 1], false)
        .view([octets, -1])
}

/// The octree feature extractor's visual branch: a batch of octrees -> `[octrees, out_dim]`.
#[derive(Debug)]
pub struct OctreeCnn {
    pub conv4: Tensor,
    pub conv3: Tensor,
    pub conv1x1: Linear,
    pub fc: Linear,
}

/// Xavier-uniform initialisation of a `[Cout, Cin, 3, 3, 3]` kernel (as torch computes fans).
fn xavier_conv(path: &nn::Path, name: &str, cin: i64, cout: i64) -> Tensor {
    let bound = (6.0 / (27 * (cin + cout)) as f64).sqrt();
    path.var(
        name,
        &[cout, cin, 3, 3, 3],
        Init::Uniform {
            lo: -bound,
            up: bound,
        },
    )
}

impl OctreeCnn {
    pub fn new(path: &nn::Path, out_dim: i64) -> Self {
        Self::with_input_channels(path, CHANNELS as i64, out_dim)
    }

    /// The same network over leaf rows of `in_channels` values (e.g. the features plus
    /// coordinates, [`super::perception`]); feed it with [`Self::forward_rows`].
    pub fn with_input_channels(path: &nn::Path, in_channels: i64, out_dim: i64) -> Self {
        let [c4, c3, c2] = CONV_CHANNELS;
        Self {
            conv4: xavier_conv(path, "conv_d4", in_channels, c4),
            conv3: xavier_conv(path, "conv_d3", c4, c3),
            conv1x1: Linear::new(&(path / "conv1x1_d2"), c3, c2, true),
            fc: Linear::new(&(path / "fc"), c2 * FULL_NODES as i64, out_dim, true),
        }
    }

    /// The full depth-2 level after the 1x1 convolution: `[octrees, 64 nodes, 16]`.
    pub fn depth2(&self, batch: &OctreeBatch) -> Tensor {
        self.depth2_rows(&batch.leaf_features, batch)
    }

    /// [`Self::depth2`] with the leaf rows given (`[leaves + 1, in_channels]`, last row zero).
    fn depth2_rows(&self, leaf_rows: &Tensor, batch: &OctreeBatch) -> Tensor {
        let d3 = pool_children(&octree_conv(leaf_rows, &batch.level4, &self.conv4)).relu();
        let d2 = pool_children(&octree_conv(&d3, &batch.level3, &self.conv3)).relu();
        let full = gather_rows(&d2, &batch.full, batch.level3.num_octets - 1);
        self.conv1x1.forward(&full).relu().view([
            batch.num_octrees,
            FULL_NODES as i64,
            CONV_CHANNELS[2],
        ])
    }

    pub fn forward(&self, batch: &OctreeBatch) -> Tensor {
        self.forward_rows(&batch.leaf_features, batch)
    }

    /// [`Self::forward`] with the leaf rows given instead of `batch.leaf_features`.
    pub fn forward_rows(&self, leaf_rows: &Tensor, batch: &OctreeBatch) -> Tensor {
        self.fc
            .forward(
                &self
                    .depth2_rows(leaf_rows, batch)
                    .view([batch.num_octrees, -1]),
            )
            .relu()
    }
}

#[cfg(test)]
mod tests;
