//! The octree CNN against a dense 16^3 reference: dense conv3d with zero padding over grids
//! that are non-zero only at present nodes, masked to the present nodes, dense max-pool.

use super::*;
use crate::octree_index::morton_decode;
use crate::synthetic::surface_octree;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use tch::Kind;
use types::octree::{Octree, RESOLUTION};

/// A random octree: clusters of leaves (so neighbours exist) at random places.
fn random_octree(rng: &mut ChaCha8Rng, clusters: usize) -> Octree {
    let mut keys = std::collections::BTreeSet::new();
    for _ in 0..clusters {
        let c: [i64; 3] = [
            rng.random_range(0..16),
            rng.random_range(0..16),
            rng.random_range(0..16),
        ];
        for _ in 0..rng.random_range(1..12) {
            let v = c.map(|a| (a + rng.random_range(-2..=2)).clamp(0, 15) as usize);
            keys.insert(morton_encode(v[0], v[1], v[2], 4) as u16);
        }
    }
    let features = keys
        .iter()
        .map(|_| std::array::from_fn(|_| rng.random_range(-1.0..1.0f32)))
        .collect();
    Octree {
        keys: keys.into_iter().collect(),
        features,
    }
}

use crate::octree_index::morton_encode;

/// Dense `[B, C, 16, 16, 16]` (z, y, x) leaf features and the mask of present depth-4 nodes.
fn dense_input(trees: &[Octree]) -> (Tensor, Tensor) {
    let r = RESOLUTION;
    let mut grid = vec![0f32; trees.len() * CHANNELS * r * r * r];
    let mut mask = vec![0f32; trees.len() * r * r * r];
    for (b, t) in trees.iter().enumerate() {
        for (&k, f) in t.keys.iter().zip(&t.features) {
            let (x, y, z) = morton_decode(k as usize, 4);
            for (c, &v) in f.iter().enumerate() {
                grid[((b * CHANNELS + c) * r + z) * r * r + y * r + x] = v;
            }
            let parent = (k as usize >> 3) << 3;
            for child in 0..8 {
                let (x, y, z) = morton_decode(parent + child, 4);
                mask[(b * r + z) * r * r + y * r + x] = 1.0;
            }
        }
    }
    let n = trees.len() as i64;
    let r = r as i64;
    (
        Tensor::from_slice(&grid).view([n, CHANNELS as i64, r, r, r]),
        Tensor::from_slice(&mask).view([n, 1, r, r, r]),
    )
}

/// Present nodes at the coarser level: children of parents with any present child.
fn coarser_mask(mask: &Tensor) -> Tensor {
    let occupied = mask.max_pool3d([2, 2, 2], [2, 2, 2], [0, 0, 0], [1, 1, 1], false);
    occupied
        .max_pool3d([2, 2, 2], [2, 2, 2], [0, 0, 0], [1, 1, 1], false)
        .upsample_nearest3d([occupied.size()[2]; 3], None, None, None)
}

fn dense_conv(x: &Tensor, w: &Tensor) -> Tensor {
    x.conv3d(w, None::<Tensor>, [1, 1, 1], [1, 1, 1], [1, 1, 1], 1)
}

fn pool(x: &Tensor) -> Tensor {
    x.max_pool3d([2, 2, 2], [2, 2, 2], [0, 0, 0], [1, 1, 1], false)
}

/// Reads octet children `[octets, C, 2, 2, 2]` back into a dense grid at the octets' places.
fn scatter_octets(children: &Tensor, octets: &[(usize, usize)], batch: usize, bits: u32) -> Tensor {
    let r = 1i64 << bits;
    let c = children.size()[1];
    let out = Tensor::zeros([batch as i64, c, r, r, r], (Kind::Float, Device::Cpu));
    for (o, &(b, parent)) in octets.iter().enumerate() {
        let (px, py, pz) = morton_decode(parent, bits - 1);
        let (x, y, z) = (2 * px as i64, 2 * py as i64, 2 * pz as i64);
        out.get(b as i64)
            .narrow(1, z, 2)
            .narrow(2, y, 2)
            .narrow(3, x, 2)
            .copy_(&children.get(o as i64));
    }
    out
}

/// (octree, parent key) of every octet of level 4 and of level 3, in batch order.
/// (octree, parent key) pairs.
type Octets = Vec<(usize, usize)>;

fn octets(trees: &[Octree]) -> (Octets, Octets) {
    let (mut o4, mut o3) = (Vec::new(), Vec::new());
    for (b, t) in trees.iter().enumerate() {
        let mut p3: Vec<usize> = t.keys.iter().map(|&k| k as usize >> 3).collect();
        p3.dedup();
        let mut p2: Vec<usize> = p3.iter().map(|p| p >> 3).collect();
        p2.dedup();
        o4.extend(p3.iter().map(|&p| (b, p)));
        o3.extend(p2.iter().map(|&p| (b, p)));
    }
    (o4, o3)
}

fn max_abs_diff(a: &Tensor, b: &Tensor) -> f64 {
    (a - b).abs().max().double_value(&[])
}

fn trees_of_different_sizes() -> Vec<Octree> {
    let mut rng = ChaCha8Rng::seed_from_u64(7);
    let mut trees: Vec<Octree> = [1, 3, 8, 20]
        .iter()
        .map(|&c| random_octree(&mut rng, c))
        .collect();
    trees.push(surface_octree(1));
    trees.push(Octree::default());
    trees
}

#[test]
fn conv_pool_and_depth2_match_the_dense_reference() {
    tch::manual_seed(0);
    let trees = trees_of_different_sizes();
    let refs: Vec<&Octree> = trees.iter().collect();
    let batch = OctreeBatch::new(&OctreeIndex::build(&refs).unwrap(), Device::Cpu);
    let vs = nn::VarStore::new(Device::Cpu);
    let net = OctreeCnn::new(&vs.root(), 248);
    let (o4, o3) = octets(&trees);
    let n = trees.len();

    let (grid, mask4) = dense_input(&trees);
    // Depth-4 convolution, compared at the present nodes only.
    let conv4 = octree_conv(&batch.leaf_features, &batch.level4, &net.conv4);
    let dense4 = dense_conv(&grid, &net.conv4) * &mask4;
    assert!(max_abs_diff(&scatter_octets(&conv4, &o4, n, 4), &dense4) < 1e-5);
    // Pooling: dense max-pool of the masked activations.
    let dense3 = pool(&dense4.relu());
    let pooled3 = pool_children(&conv4).relu();
    assert_eq!(pooled3.size()[0], o4.len() as i64 + 1);
    assert_eq!(
        pooled3
            .get(o4.len() as i64)
            .abs()
            .sum(Kind::Float)
            .double_value(&[]),
        0.0,
        "zero octet"
    );
    let octet_children = pooled3
        .view([-1, 1, 1, 1, CONV_CHANNELS[0]])
        .permute([0, 4, 1, 2, 3])
        .repeat([1, 1, 2, 2, 2]);
    let at_octets = scatter_octets(&octet_children, &o4, n, 4);
    let occupied3 = pool(&mask4);
    assert!(max_abs_diff(&pool(&at_octets), &(&dense3 * &occupied3)) < 1e-5);
    assert!(max_abs_diff(&(&dense3 * (1.0 - &occupied3)), &dense3.zeros_like()) < 1e-9);
    // Depth-3 convolution and pooling, then the depth-2 level after the 1x1 convolution.
    let mask3 = coarser_mask(&mask4);
    let conv3 = octree_conv(&pooled3, &batch.level3, &net.conv3);
    let dense3c = dense_conv(&dense3, &net.conv3) * &mask3;
    assert!(max_abs_diff(&scatter_octets(&conv3, &o3, n, 3), &dense3c) < 1e-5);
    let dense2 = pool(&dense3c.relu());
    let dense_out = dense2
        .permute([0, 2, 3, 4, 1])
        .linear(&net.conv1x1.ws, Some(&net.conv1x1.bs))
        .relu();
    let ours = net.depth2(&batch);
    for q in 0..FULL_NODES {
        let (x, y, z) = morton_decode(q, 2);
        let expected = dense_out
            .narrow(1, z as i64, 1)
            .narrow(2, y as i64, 1)
            .narrow(3, x as i64, 1)
            .view([n as i64, 16]);
        assert!(max_abs_diff(&ours.narrow(1, q as i64, 1).view([n as i64, 16]), &expected) < 1e-5);
    }
    assert!(
        dense2.abs().sum(Kind::Float).double_value(&[]) > 0.0,
        "the test must exercise non-zero values"
    );
}

#[test]
fn a_batch_gives_the_same_features_as_one_octree_at_a_time() {
    tch::manual_seed(1);
    let trees = trees_of_different_sizes();
    let vs = nn::VarStore::new(Device::Cpu);
    let net = OctreeCnn::new(&vs.root(), 248);
    let refs: Vec<&Octree> = trees.iter().collect();
    let all = net.forward(&OctreeBatch::new(
        &OctreeIndex::build(&refs).unwrap(),
        Device::Cpu,
    ));
    assert_eq!(all.size(), [trees.len() as i64, 248]);
    for (i, t) in trees.iter().enumerate() {
        let one = net.forward(&OctreeBatch::new(
            &OctreeIndex::build(&[t]).unwrap(),
            Device::Cpu,
        ));
        assert!(max_abs_diff(&one.get(0), &all.get(i as i64)) < 1e-5);
    }
}

#[test]
fn parameter_count_matches_table_4_1() {
    let vs = nn::VarStore::new(Device::Cpu);
    let _net = OctreeCnn::new(&vs.root(), 248);
    let params: i64 = vs
        .trainable_variables()
        .iter()
        .map(|t| t.numel() as i64)
        .sum();
    // 27*7*32 + 27*32*64 + (64*16 + 16) + (1024*248 + 248)
    assert_eq!(params, 6048 + 55296 + 1040 + 254200);
}

/// The backward pass (which skips the zero sentinel rows) gives the dense reference's weight
/// gradients.
#[test]
fn weight_gradients_match_the_dense_reference() {
    tch::manual_seed(2);
    let trees = trees_of_different_sizes();
    let refs: Vec<&Octree> = trees.iter().collect();
    let batch = OctreeBatch::new(&OctreeIndex::build(&refs).unwrap(), Device::Cpu);
    let vs = nn::VarStore::new(Device::Cpu);
    let net = OctreeCnn::new(&vs.root(), 248);
    let n = trees.len() as i64;
    let (grid, mask4) = dense_input(&trees);
    let mask3 = coarser_mask(&mask4);
    let dense3 = pool(&(dense_conv(&grid, &net.conv4) * &mask4).relu());
    let dense2 = pool(&(dense_conv(&dense3, &net.conv3) * &mask3).relu());
    // [n, z, y, x, 16] in Morton order of the depth-2 nodes, as `depth2` returns it.
    let morton: Vec<i64> = (0..FULL_NODES)
        .map(|q| {
            let (x, y, z) = morton_decode(q, 2);
            (z * 16 + y * 4 + x) as i64
        })
        .collect();
    let dense_out = dense2
        .permute([0, 2, 3, 4, 1])
        .linear(&net.conv1x1.ws, Some(&net.conv1x1.bs))
        .relu()
        .reshape([n, FULL_NODES as i64, 16])
        .index_select(1, &Tensor::from_slice(&morton));
    let weights = Tensor::randn([n, FULL_NODES as i64, 16], (Kind::Float, Device::Cpu));
    let grads = |out: Tensor| {
        for mut p in vs.trainable_variables() {
            p.zero_grad();
        }
        (out * &weights).sum(Kind::Float).backward();
        [&net.conv4, &net.conv3].map(|w| w.grad().copy())
    };
    let dense = grads(dense_out);
    let ours = grads(net.depth2(&batch));
    for (d, o) in dense.iter().zip(&ours) {
        let scale = d.abs().max().double_value(&[]);
        assert!(scale > 0.0, "the test must exercise non-zero gradients");
        assert!(
            max_abs_diff(d, o) < 1e-4 * scale,
            "{} vs {scale}",
            max_abs_diff(d, o)
        );
    }
}

/// With deferred gradients, the features are the plain path's (rounding aside), autograd gives the head's
/// gradients and none for the convolutions, and the record gives the convolutions' own.
#[test]
fn deferred_gradients_match_the_plain_backward() {
    tch::manual_seed(3);
    let trees = trees_of_different_sizes();
    let refs: Vec<&Octree> = trees.iter().collect();
    let batch = OctreeBatch::new(&OctreeIndex::build(&refs).unwrap(), Device::Cpu);
    let vs = nn::VarStore::new(Device::Cpu);
    let mut net = OctreeCnn::new(&vs.root(), 248);
    let weights = Tensor::randn([trees.len() as i64, 248], (Kind::Float, Device::Cpu));
    let params = [&net.conv4, &net.conv3, &net.conv1x1.ws, &net.fc.ws].map(|p| p.shallow_clone());
    let plain_out = net.forward(&batch);
    let plain = Tensor::run_backward(
        &[(&plain_out * &weights).sum(Kind::Float)],
        &params,
        false,
        false,
    );

    let deferred = net.defer_gradients().expect("a CPU network defers");
    let _ = tch::no_grad(|| net.forward(&batch));
    assert!(
        deferred.is_empty(),
        "a forward pass without gradients records nothing"
    );
    let out = net.forward(&batch);
    // The same features up to the summation order of the depth-4 convolution.
    let scale = plain_out.abs().max().double_value(&[]);
    assert!(
        max_abs_diff(&out, &plain_out) < 1e-5 * scale,
        "the same features"
    );
    let mut records = deferred.take();
    assert_eq!(records.len(), 1);
    let record = records.pop().unwrap();
    let mut inputs: Vec<&Tensor> = params.iter().collect();
    inputs.push(&record.boundary);
    let got = Tensor::run_backward(&[(&out * &weights).sum(Kind::Float)], &inputs, false, false);
    assert!(
        !got[0].defined() && !got[1].defined(),
        "autograd leaves the convolutions alone"
    );
    for i in 2..4 {
        assert!(max_abs_diff(&got[i], &plain[i]) < 1e-6 * plain[i].abs().max().double_value(&[]));
    }
    let conv_grads = (record.finish)(&got[4]);
    assert_eq!(conv_grads.len(), 2);
    for ((param, grad), (expected_param, expected)) in
        conv_grads.iter().zip(params.iter().zip(&plain))
    {
        assert_eq!(
            param.data_ptr(),
            expected_param.data_ptr(),
            "the gradient's parameter"
        );
        let scale = expected.abs().max().double_value(&[]);
        assert!(scale > 0.0);
        assert!(
            max_abs_diff(grad, expected) < 1e-5 * scale,
            "{} vs {scale}",
            max_abs_diff(grad, expected)
        );
    }

    // Frozen convolutions take the plain path: nothing to defer.
    for p in [&net.conv4, &net.conv3] {
        let _ = p.shallow_clone().set_requires_grad(false);
    }
    let _ = net.forward(&batch);
    assert!(deferred.is_empty());
}

/// Without gradients (inference, target networks) the CPU kernels give the autograd path's
/// features.
#[test]
fn inference_features_match_the_autograd_path() {
    tch::manual_seed(4);
    let trees = trees_of_different_sizes();
    let refs: Vec<&Octree> = trees.iter().collect();
    let batch = OctreeBatch::new(&OctreeIndex::build(&refs).unwrap(), Device::Cpu);
    let vs = nn::VarStore::new(Device::Cpu);
    let net = OctreeCnn::new(&vs.root(), 248);
    let with_grad = net.forward(&batch);
    assert!(with_grad.requires_grad(), "the autograd path");
    let inference = tch::no_grad(|| net.forward(&batch));
    let scale = with_grad.abs().max().double_value(&[]);
    assert!(scale > 0.0);
    assert!(max_abs_diff(&inference, &with_grad) < 1e-5 * scale);
}
