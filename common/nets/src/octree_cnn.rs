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
//!
//! On the CPU, where no gradient is wanted (inference, target networks), both levels run the
//! written-out kernel of [`super::octree_kernels`], which skips the blocks' empty entries; in
//! training, the two levels' backward can be that module's too (only the pooled child of each
//! octet gets a gradient) instead of libtorch's conv3d backward: [`OctreeCnn::defer_gradients`],
//! see [`super::deferred`].

use tch::nn;
use tch::{Device, Kind, Tensor};

use super::deferred::{Deferred, DeferredGrads};
use super::init;
use super::layers::Linear;
use super::octree_index::{LevelIndex, OctreeIndex, FULL_NODES};
use super::octree_kernels::{pooled_level_backward, pooled_level_forward, LevelInput, PooledLevel};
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
    /// Set by [`Self::defer_gradients`]: where forward passes record their conv gradients.
    deferred: Option<DeferredGrads>,
}

/// Xavier-uniform initialisation of a `[Cout, Cin, 3, 3, 3]` kernel (as torch computes fans).
fn xavier_conv(path: &nn::Path, name: &str, cin: i64, cout: i64) -> Tensor {
    let bound = (6.0 / (27 * (cin + cout)) as f64).sqrt();
    init::uniform_var(path, name, &[cout, cin, 3, 3, 3], bound)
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
            deferred: None,
        }
    }

    /// From now on, forward passes that track gradients leave the two convolutions' weight
    /// gradients to the returned records (computed by [`super::octree_kernels`], for the
    /// optimiser to run): autograd gives none for `conv4` and `conv3`. `None` off the CPU.
    pub fn defer_gradients(&mut self) -> Option<DeferredGrads> {
        if self.conv4.device() != Device::Cpu {
            return None;
        }
        Some(
            self.deferred
                .get_or_insert_with(DeferredGrads::default)
                .clone(),
        )
    }

    /// The full depth-2 level after the 1x1 convolution: `[octrees, 64 nodes, 16]`.
    pub fn depth2(&self, batch: &OctreeBatch) -> Tensor {
        self.depth2_rows(&batch.leaf_features, batch)
    }

    /// [`Self::depth2`] with the leaf rows given (`[leaves + 1, in_channels]`, last row zero).
    fn depth2_rows(&self, leaf_rows: &Tensor, batch: &OctreeBatch) -> Tensor {
        let cpu = self.conv4.device() == Device::Cpu
            && leaf_rows.kind() == Kind::Float
            && !leaf_rows.requires_grad();
        // Written-out kernels where no gradient is wanted (inference, targets) or where the
        // kernels' gradients are deferred; libtorch's autograd otherwise.
        if cpu && (self.deferred.is_some() || !self.trains_kernels()) {
            return self.depth2_cpu(leaf_rows, batch);
        }
        let d3 = pool_children(&octree_conv(leaf_rows, &batch.level4, &self.conv4)).relu();
        let d2 = pool_children(&octree_conv(&d3, &batch.level3, &self.conv3)).relu();
        self.full_level(&d2, batch)
    }

    /// The depth-2 head on the pooled depth-3 output `d2` (`[level-3 octets, 64]`).
    fn full_level(&self, d2: &Tensor, batch: &OctreeBatch) -> Tensor {
        let full = gather_rows(d2, &batch.full, batch.level3.num_octets - 1);
        self.conv1x1.forward(&full).relu().view([
            batch.num_octrees,
            FULL_NODES as i64,
            CONV_CHANNELS[2],
        ])
    }

    /// [`Self::depth2_rows`] with both convolutions run without autograd, by
    /// [`pooled_level_forward`], which skips the blocks' empty entries. Where
    /// the kernels train (deferred gradients), the head starts at a detached copy of their
    /// output, and the forward leaves a record that computes their gradients from that copy's
    /// gradient.
    fn depth2_cpu(&self, leaf_rows: &Tensor, batch: &OctreeBatch) -> Tensor {
        let (l4, l3) = (&batch.level4, &batch.level3);
        let leaf_rows = leaf_rows.contiguous();
        let threads = tch::get_num_threads().max(1) as usize;
        let (pooled4, argmax4, d3, pooled3, argmax3) = tch::no_grad(|| {
            let (pooled4, argmax4) = pooled_forward(&leaf_rows, l4, &self.conv4, threads);
            let d3 = pooled4.relu();
            let (pooled3, argmax3) = pooled_forward(&d3, l3, &self.conv3, threads);
            (pooled4, argmax4, d3, pooled3, argmax3)
        });
        let d2 = tch::no_grad(|| pooled3.relu());
        let deferred = match &self.deferred {
            Some(deferred) if self.trains_kernels() => deferred,
            _ => return self.full_level(&d2, batch),
        };
        let boundary = d2.set_requires_grad(true);
        let out = self.full_level(&boundary, batch);
        let (conv4, conv3) = (self.conv4.shallow_clone(), self.conv3.shallow_clone());
        let (weight4, weight3) =
            tch::no_grad(|| (input_innermost(&conv4), input_innermost(&conv3)));
        let (block4, block3) = (l4.block.shallow_clone(), l3.block.shallow_clone());
        let (sentinel4, sentinel3) = (l4.num_rows, l3.num_rows);
        let finish = move |grad_d2: &Tensor| {
            tch::no_grad(|| {
                let level3 = PooledGrads {
                    weight: weight3,
                    rows: d3,
                    block_rows: block3,
                    sentinel: sentinel3,
                    argmax: argmax3,
                    grad: (grad_d2 * pooled3.gt(0.0)).contiguous(),
                };
                let (grad_conv3, grad_d3) = level3.backward(threads, true);
                let level4 = PooledGrads {
                    weight: weight4,
                    rows: leaf_rows,
                    block_rows: block4,
                    sentinel: sentinel4,
                    argmax: argmax4,
                    grad: (grad_d3.expect("rows asked for") * pooled4.gt(0.0)).contiguous(),
                };
                let (grad_conv4, _) = level4.backward(threads, false);
                vec![(conv4, grad_conv4), (conv3, grad_conv3)]
            })
        };
        deferred.push(Deferred {
            boundary,
            finish: Box::new(finish),
        });
        out
    }

    /// Whether autograd is on and the two kernels train (an operation on a weight tracks
    /// gradients only where autograd is on, not in `no_grad`; one value is enough to ask).
    fn trains_kernels(&self) -> bool {
        self.conv3.requires_grad() && (self.conv4.view([-1]).narrow(0, 0, 1) * 1.0).requires_grad()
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

/// What one level's forward pass keeps for [`pooled_level_backward`] (CPU tensors).
struct PooledGrads {
    /// The kernel as the forward pass used it, `[Cout, 3, 3, 3, Cin]` ([`input_innermost`]).
    weight: Tensor,
    /// `[rows, Cin]`: the level's input rows, the `sentinel` row zero.
    rows: Tensor,
    /// `[octets * 64]` int64.
    block_rows: Tensor,
    sentinel: i64,
    /// `[octets, Cout]` int64.
    argmax: Tensor,
    /// `[octets, Cout]`: d loss / d pooled value, zero where the ReLU was off.
    grad: Tensor,
}

impl PooledGrads {
    /// The gradient of the kernel (`[Cout, Cin, 3, 3, 3]`) and, if `rows`, of the level's
    /// input rows (`[rows, Cin]`).
    fn backward(&self, threads: usize, rows: bool) -> (Tensor, Option<Tensor>) {
        let [cout, .., cin] = self.weight.size()[..] else {
            unreachable!("a 3x3x3 kernel")
        };
        let level = PooledLevel {
            input: LevelInput {
                octets: self.argmax.size()[0] as usize,
                cin: cin as usize,
                rows: floats(&self.rows),
                block_rows: int64s(&self.block_rows),
                sentinel: self.sentinel,
            },
            cout: cout as usize,
            argmax: int64s(&self.argmax),
            grad: floats(&self.grad),
            weight: floats(&self.weight),
        };
        let mut grad_weight = vec![0f32; (cout * 27 * cin) as usize];
        let mut grad_rows = rows.then(|| vec![0f32; self.rows.numel()]);
        pooled_level_backward(&level, threads, &mut grad_weight, grad_rows.as_deref_mut());
        let grad_weight = Tensor::from_slice(&grad_weight)
            .view([cout, 3, 3, 3, cin])
            .permute([0, 4, 1, 2, 3])
            .contiguous();
        (
            grad_weight,
            grad_rows.map(|g| Tensor::from_slice(&g).view([-1, cin])),
        )
    }
}

/// [`pooled_level_forward`] of `rows` (`[rows, Cin]`, contiguous) through `level` and `weight`
/// (`[Cout, Cin, 3, 3, 3]`): the pooled values `[octets, Cout]` and their children (int64).
fn pooled_forward(
    rows: &Tensor,
    level: &LevelTensors,
    weight: &Tensor,
    threads: usize,
) -> (Tensor, Tensor) {
    let [cout, cin, ..] = weight.size()[..] else {
        unreachable!("a 3x3x3 kernel")
    };
    let weight = weight.permute([2, 3, 4, 1, 0]).contiguous();
    let octets = level.num_octets as usize;
    let input = LevelInput {
        octets,
        cin: cin as usize,
        rows: floats(rows),
        block_rows: int64s(&level.block),
        sentinel: level.num_rows,
    };
    let mut pooled = vec![0f32; octets * cout as usize];
    let mut argmax = vec![0i64; octets * cout as usize];
    pooled_level_forward(
        &input,
        floats(&weight),
        cout as usize,
        threads,
        &mut pooled,
        &mut argmax,
    );
    let shape = [level.num_octets, cout];
    (
        Tensor::from_slice(&pooled).view(shape),
        Tensor::from_slice(&argmax).view(shape),
    )
}

/// A `[Cout, Cin, 3, 3, 3]` kernel as `[Cout, 3, 3, 3, Cin]`, contiguous.
fn input_innermost(weight: &Tensor) -> Tensor {
    weight.permute([0, 2, 3, 4, 1]).contiguous()
}

/// The values of a contiguous CPU float tensor.
fn floats(t: &Tensor) -> &[f32] {
    assert!(t.device() == Device::Cpu && t.kind() == Kind::Float && t.is_contiguous());
    // SAFETY: a contiguous CPU tensor of `numel` f32 values, borrowed for as long as `t`.
    unsafe { std::slice::from_raw_parts(t.data_ptr() as *const f32, t.numel()) }
}

/// The values of a contiguous CPU int64 tensor.
fn int64s(t: &Tensor) -> &[i64] {
    assert!(t.device() == Device::Cpu && t.kind() == Kind::Int64 && t.is_contiguous());
    // SAFETY: as in `floats`.
    unsafe { std::slice::from_raw_parts(t.data_ptr() as *const i64, t.numel()) }
}

#[cfg(test)]
mod tests;
