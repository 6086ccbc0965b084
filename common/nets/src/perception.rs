//! Perception: a network that estimates the privileged object state (the nearest rock's offset
//! from the TCP and its lift, [`types::obs::OBJECT_STATE_DIM`] values) from what the thesis'
//! agent sees, one octree and the proprioception. Trained by supervised regression on labels
//! the simulator gives for free (`actor dataset`, then `learner pretrain-perception`), then
//! frozen: with `env.vision.observation = "estimated_state"` the actors run it on every frame
//! and the policy learns on the estimate (a frozen pre-trained encoder whose features the actors
//! compute, so the learner trains at flat speed).
//!
//! The octree CNN is the thesis' (Table 4.1) with the leaf's voxel centre appended to its seven
//! features (CoordConv, Liu et al. 2018): max pooling keeps *what* is in a region, the
//! coordinate channels let it keep *where*, which a position regression needs.

use std::path::Path;

use anyhow::{bail, Context, Result};
use tch::nn;
use tch::{Device, Kind, Tensor};

use super::layers::Linear;
use super::octree_cnn::{OctreeBatch, OctreeCnn};
use super::octree_index::{morton_decode, OctreeIndex};
use types::obs::{OBJECT_STATE_DIM, PROPRIO_DIM};
use types::octree::{Octree, CHANNELS, DEPTH, RESOLUTION};

/// Input channels per leaf: the octree's features and the voxel centre in [-1, 1]^3.
pub const INPUT_CHANNELS: i64 = CHANNELS as i64 + 3;
/// Width of the CNN's output and of the hidden layer.
pub const HIDDEN: i64 = 256;
/// The network predicts labels divided by this (m): offsets of a few decimetres become O(1).
pub const LABEL_SCALE: f64 = 0.1;

/// The perception network: octree + proprioception -> estimated object state.
pub struct ObjectEstimator {
    vs: nn::VarStore,
    cnn: OctreeCnn,
    hidden: Linear,
    out: Linear,
}

impl ObjectEstimator {
    pub fn new(device: Device) -> Self {
        let vs = nn::VarStore::new(device);
        let p = vs.root();
        Self {
            cnn: OctreeCnn::with_input_channels(&(&p / "cnn"), INPUT_CHANNELS, HIDDEN),
            hidden: Linear::new(&(&p / "hidden"), HIDDEN + PROPRIO_DIM as i64, HIDDEN, true),
            out: Linear::new(&(&p / "out"), HIDDEN, OBJECT_STATE_DIM as i64, true),
            vs,
        }
    }

    /// Loads weights written by [`Self::save`]; every tensor must be there with its shape.
    pub fn load(file: &Path, device: Device) -> Result<Self> {
        let mut e = Self::new(device);
        e.vs.load(file)
            .with_context(|| format!("loading perception weights {}", file.display()))?;
        e.vs.freeze();
        Ok(e)
    }

    pub fn save(&self, file: &Path) -> Result<()> {
        self.vs
            .save(file)
            .with_context(|| format!("writing {}", file.display()))
    }

    pub fn var_store(&self) -> &nn::VarStore {
        &self.vs
    }

    /// `[N, OBJECT_STATE_DIM]` estimates (m) for a batch: `proprio` is `[N, PROPRIO_DIM]`.
    pub fn forward(&self, batch: &PerceptionBatch) -> Tensor {
        let visual = self
            .cnn
            .forward_rows(&batch.leaf_rows, &batch.octrees)
            .view([batch.octrees.num_octrees, HIDDEN]);
        let x = Tensor::cat(&[visual, batch.proprio.shallow_clone()], 1);
        self.out.forward(&self.hidden.forward(&x).relu()) * LABEL_SCALE
    }

    /// The estimate for one frame (inference, no gradient).
    pub fn estimate(&self, octree: &Octree, proprio: &[f32]) -> Result<[f32; OBJECT_STATE_DIM]> {
        let batch = PerceptionBatch::new(&[octree], proprio, self.vs.device())?;
        let y = tch::no_grad(|| self.forward(&batch));
        let mut out = [0f32; OBJECT_STATE_DIM];
        y.to_kind(Kind::Float)
            .view([-1])
            .copy_data(&mut out, OBJECT_STATE_DIM);
        Ok(out)
    }
}

/// Octrees with their coordinate channels and proprioception, uploaded once.
pub struct PerceptionBatch {
    pub octrees: OctreeBatch,
    /// `[leaves + 1, INPUT_CHANNELS]`, the last row zero (the sentinel).
    pub leaf_rows: Tensor,
    pub proprio: Tensor,
}

impl PerceptionBatch {
    /// `proprio` holds `PROPRIO_DIM` values per octree, concatenated.
    pub fn new(octrees: &[&Octree], proprio: &[f32], device: Device) -> Result<Self> {
        if proprio.len() != octrees.len() * PROPRIO_DIM {
            bail!(
                "{} proprioception values for {} octrees (expected {} each)",
                proprio.len(),
                octrees.len(),
                PROPRIO_DIM
            );
        }
        let index = OctreeIndex::build(octrees)?;
        let leaves: usize = octrees.iter().map(|o| o.keys.len()).sum();
        let mut rows = Vec::with_capacity((leaves + 1) * INPUT_CHANNELS as usize);
        for o in octrees {
            for (&key, f) in o.keys.iter().zip(&o.features) {
                rows.extend_from_slice(f);
                rows.extend_from_slice(&voxel_centre(key));
            }
        }
        rows.extend_from_slice(&[0.0; INPUT_CHANNELS as usize]);
        Ok(Self {
            octrees: OctreeBatch::new(&index, device),
            leaf_rows: Tensor::from_slice(&rows)
                .view([-1, INPUT_CHANNELS])
                .to_device(device),
            proprio: Tensor::from_slice(proprio)
                .view([octrees.len() as i64, PROPRIO_DIM as i64])
                .to_device(device),
        })
    }
}

/// Centre of leaf `key`'s voxel in the observation cube, each coordinate in [-1, 1].
pub fn voxel_centre(key: u16) -> [f32; 3] {
    let (x, y, z) = morton_decode(key as usize, DEPTH);
    let c = |i: usize| (2.0 * i as f32 + 1.0) / RESOLUTION as f32 - 1.0;
    [c(x), c(y), c(z)]
}

/// Frames with their labels: what `actor dataset` writes and `learner pretrain-perception`
/// reads, as one safetensors file (`keys` `[L]` int32, `features` `[L, 7]`, `offsets` `[N + 1]`
/// int64 into the leaves, `proprio` `[N, 10]`, `object_state` `[N, 4]`).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct PerceptionDataset {
    pub octrees: Vec<Octree>,
    /// `PROPRIO_DIM` values per sample.
    pub proprio: Vec<f32>,
    /// `OBJECT_STATE_DIM` values per sample: the true object state.
    pub labels: Vec<f32>,
}

impl PerceptionDataset {
    pub fn len(&self) -> usize {
        self.octrees.len()
    }
    pub fn is_empty(&self) -> bool {
        self.octrees.is_empty()
    }

    pub fn push(&mut self, octree: Octree, proprio: &[f32], label: &[f32]) {
        assert_eq!(
            (proprio.len(), label.len()),
            (PROPRIO_DIM, OBJECT_STATE_DIM)
        );
        self.octrees.push(octree);
        self.proprio.extend_from_slice(proprio);
        self.labels.extend_from_slice(label);
    }

    pub fn save(&self, file: &Path) -> Result<()> {
        let n = self.len() as i64;
        let mut keys = Vec::new();
        let mut features: Vec<f32> = Vec::new();
        let mut offsets = vec![0i64];
        for o in &self.octrees {
            keys.extend(o.keys.iter().map(|&k| k as i32));
            features.extend(o.features.iter().flatten());
            offsets.push(keys.len() as i64);
        }
        let tensors = [
            ("keys", Tensor::from_slice(&keys)),
            (
                "features",
                Tensor::from_slice(&features).view([-1, CHANNELS as i64]),
            ),
            ("offsets", Tensor::from_slice(&offsets)),
            (
                "proprio",
                Tensor::from_slice(&self.proprio).view([n, PROPRIO_DIM as i64]),
            ),
            (
                "object_state",
                Tensor::from_slice(&self.labels).view([n, OBJECT_STATE_DIM as i64]),
            ),
        ];
        Tensor::write_safetensors(&tensors, file)
            .with_context(|| format!("writing {}", file.display()))
    }

    pub fn load(file: &Path) -> Result<Self> {
        let named: std::collections::HashMap<String, Tensor> = Tensor::read_safetensors(file)
            .with_context(|| format!("reading {}", file.display()))?
            .into_iter()
            .collect();
        let get = |name: &str| {
            named
                .get(name)
                .with_context(|| format!("{}: no tensor `{name}`", file.display()))
        };
        let keys = Vec::<i32>::try_from(get("keys")?.view([-1]))?;
        let features = Vec::<f32>::try_from(get("features")?.view([-1]))?;
        let offsets = Vec::<i64>::try_from(get("offsets")?.view([-1]))?;
        let proprio = Vec::<f32>::try_from(get("proprio")?.view([-1]))?;
        let labels = Vec::<f32>::try_from(get("object_state")?.view([-1]))?;
        let n = offsets.len().saturating_sub(1);
        if features.len() != keys.len() * CHANNELS
            || proprio.len() != n * PROPRIO_DIM
            || labels.len() != n * OBJECT_STATE_DIM
            || offsets.last().copied() != Some(keys.len() as i64)
        {
            bail!("{}: inconsistent tensor sizes", file.display());
        }
        let mut octrees = Vec::with_capacity(n);
        for w in offsets.windows(2) {
            let (a, b) = (w[0] as usize, w[1] as usize);
            if a > b || b > keys.len() {
                bail!("{}: offsets not increasing", file.display());
            }
            let o = Octree {
                keys: keys[a..b].iter().map(|&k| k as u16).collect(),
                features: features[a * CHANNELS..b * CHANNELS]
                    .chunks_exact(CHANNELS)
                    .map(|c| c.try_into().expect("CHANNELS values"))
                    .collect(),
            };
            o.validate()
                .with_context(|| format!("{}: octree {}", file.display(), octrees.len()))?;
            octrees.push(o);
        }
        Ok(Self {
            octrees,
            proprio,
            labels,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn octree(seed: u16) -> Octree {
        let keys: Vec<u16> = (0..20).map(|i| i * 7 + seed).collect();
        let features = keys
            .iter()
            .map(|&k| {
                let n = 1.0 / 3f32.sqrt();
                [n, n, n, 0.1, (k % 7) as f32 / 7.0, 0.5, 0.25]
            })
            .collect();
        Octree { keys, features }
    }

    #[test]
    fn voxel_centres_span_the_cube() {
        assert_eq!(voxel_centre(0), [-15.0 / 16.0; 3]);
        let last = (RESOLUTION * RESOLUTION * RESOLUTION - 1) as u16;
        assert_eq!(voxel_centre(last), [15.0 / 16.0; 3]);
        // Bit 0 of the key is x.
        assert_eq!(voxel_centre(1), [-13.0 / 16.0, -15.0 / 16.0, -15.0 / 16.0]);
    }

    #[test]
    fn dataset_round_trips_through_its_file() {
        let mut d = PerceptionDataset::default();
        d.push(octree(0), &[0.5; PROPRIO_DIM], &[0.1, -0.2, 0.3, 0.0]);
        d.push(octree(3), &[-0.5; PROPRIO_DIM], &[0.0, 0.2, -0.1, 0.05]);
        let file =
            std::env::temp_dir().join(format!("perception_{}.safetensors", std::process::id()));
        d.save(&file).unwrap();
        let back = PerceptionDataset::load(&file).unwrap();
        std::fs::remove_file(&file).ok();
        assert_eq!(back, d);
    }

    #[test]
    fn estimates_batch_and_single_agree_and_weights_round_trip() {
        tch::manual_seed(0);
        let e = ObjectEstimator::new(Device::Cpu);
        let (a, b) = (octree(0), octree(5));
        let proprio: Vec<f32> = (0..2 * PROPRIO_DIM).map(|i| i as f32 / 20.0).collect();
        let batch = PerceptionBatch::new(&[&a, &b], &proprio, Device::Cpu).unwrap();
        let y = tch::no_grad(|| e.forward(&batch));
        assert_eq!(y.size(), [2, OBJECT_STATE_DIM as i64]);
        let single = e.estimate(&b, &proprio[PROPRIO_DIM..]).unwrap();
        let row: Vec<f32> = Vec::try_from(y.get(1)).unwrap();
        for (r, s) in row.iter().zip(&single) {
            assert!(
                (r - s).abs() <= 1e-5 * r.abs().max(1.0),
                "{row:?} vs {single:?}"
            );
        }
        let file =
            std::env::temp_dir().join(format!("estimator_{}.safetensors", std::process::id()));
        e.save(&file).unwrap();
        let back = ObjectEstimator::load(&file, Device::Cpu).unwrap();
        std::fs::remove_file(&file).ok();
        assert_eq!(back.estimate(&b, &proprio[PROPRIO_DIM..]).unwrap(), single);
        assert!(PerceptionBatch::new(&[&a], &proprio, Device::Cpu).is_err());
    }
}
