//! Perception: a network that estimates the privileged object state (the nearest rock's offset
//! from the TCP and its lift, [`types::obs::OBJECT_STATE_DIM`] values) from what the thesis'
//! agent sees, one frame's visual part and the proprioception. Trained by supervised regression
//! on labels the simulator gives for free (`actor dataset`, then `learner pretrain-perception`),
//! then frozen: with `env.vision.observation = "estimated_state"` the actors run it on every
//! frame and the policy learns on the estimate (a frozen pre-trained encoder whose features the
//! actors compute, so the learner trains at flat speed).
//!
//! The visual encoder is one of the thesis' three representations (Table 5.7,
//! [`PerceptionExtractor`]): the octree CNN (Table 4.1) with the leaf's voxel centre appended
//! to its seven features (CoordConv, Liu et al. 2018: max pooling keeps *what* is in a region,
//! the coordinate channels let it keep *where*, which a position regression needs); PointNet's
//! encoder with approach 1's two layers; or the DP3 encoder, both on XYZRGB point clouds whose
//! coordinates are already positions. Then the same head: with the proprioception, one hidden
//! layer, the 4 values. A weights file says which encoder it holds by its tensor names.

use std::path::Path;

use anyhow::{bail, Context, Result};
use tch::nn;
use tch::{Device, Kind, Tensor};

use super::dp3::Dp3Encoder;
use super::layers::Linear;
use super::octree_cnn::{OctreeBatch, OctreeCnn};
use super::octree_index::{morton_decode, OctreeIndex};
use super::pointnet::{PointNetApproach, PointNetExtractor};
use super::visual::{visual_batch, VisualBatch, VisualEncoder};
use types::config::extractor::ExtractorConfig;
use types::config::vision::{ObservationKind, PerceptionExtractor};
use types::obs::{PointCloud, Visual, OBJECT_STATE_DIM, PROPRIO_DIM};
use types::octree::{Octree, CHANNELS, DEPTH, RESOLUTION};

/// Input channels per octree leaf: the octree's features and the voxel centre in [-1, 1]^3.
pub const INPUT_CHANNELS: i64 = CHANNELS as i64 + 3;
/// Width of the encoder's output and of the hidden layer.
pub const HIDDEN: i64 = 256;
/// The network predicts labels divided by this (m): offsets of a few decimetres become O(1).
pub const LABEL_SCALE: f64 = 0.1;

/// The variable-store prefix of each encoder, by which a weights file names its kind.
fn prefix(kind: PerceptionExtractor) -> &'static str {
    match kind {
        PerceptionExtractor::Octree => "cnn",
        PerceptionExtractor::Pointnet => "pointnet",
        PerceptionExtractor::Dp3 => "dp3",
    }
}

enum Encoder {
    /// Reads [`PerceptionBatch`]'s leaf rows (features and voxel centres).
    Octree(OctreeCnn),
    /// PointNet or DP3 on XYZRGB points.
    Points(Box<dyn VisualEncoder>),
}

/// The perception network: one frame's visual part + proprioception -> estimated object state.
pub struct ObjectEstimator {
    vs: nn::VarStore,
    kind: PerceptionExtractor,
    encoder: Encoder,
    hidden: Linear,
    out: Linear,
}

impl ObjectEstimator {
    pub fn new(kind: PerceptionExtractor, device: Device) -> Self {
        let vs = nn::VarStore::new(device);
        let p = vs.root();
        let path = &p / prefix(kind);
        let encoder = match kind {
            PerceptionExtractor::Octree => Encoder::Octree(OctreeCnn::with_input_channels(
                &path,
                INPUT_CHANNELS,
                HIDDEN,
            )),
            PerceptionExtractor::Pointnet => {
                let cfg = ExtractorConfig {
                    colour: true,
                    pretrained: None,
                    freeze_encoder: false,
                    hidden_dim: HIDDEN,
                    visual_dim: HIDDEN,
                    ..Default::default()
                };
                Encoder::Points(Box::new(
                    PointNetExtractor::new(&path, PointNetApproach::Global, &cfg)
                        .expect("no pre-trained file to read"),
                ))
            }
            PerceptionExtractor::Dp3 => {
                Encoder::Points(Box::new(Dp3Encoder::new(&path, true, HIDDEN)))
            }
        };
        Self {
            encoder,
            hidden: Linear::new(&(&p / "hidden"), HIDDEN + PROPRIO_DIM as i64, HIDDEN, true),
            out: Linear::new(&(&p / "out"), HIDDEN, OBJECT_STATE_DIM as i64, true),
            kind,
            vs,
        }
    }

    /// The encoder a weights file holds, by its tensor names.
    pub fn stored_kind(file: &Path) -> Result<PerceptionExtractor> {
        let names: Vec<String> = Tensor::read_safetensors(file)
            .with_context(|| format!("reading perception weights {}", file.display()))?
            .into_iter()
            .map(|(n, _)| n)
            .collect();
        [
            PerceptionExtractor::Octree,
            PerceptionExtractor::Pointnet,
            PerceptionExtractor::Dp3,
        ]
        .into_iter()
        .find(|&k| {
            names
                .iter()
                .any(|n| n.starts_with(&format!("{}.", prefix(k))))
        })
        .with_context(|| {
            format!(
                "{}: not a perception network (no cnn.*, pointnet.* or dp3.* tensors)",
                file.display()
            )
        })
    }

    /// Loads weights written by [`Self::save`], of the encoder the file holds; every tensor
    /// must be there with its shape.
    pub fn load(file: &Path, device: Device) -> Result<Self> {
        Self::load_as(file, Self::stored_kind(file)?, device)
    }

    fn load_as(file: &Path, kind: PerceptionExtractor, device: Device) -> Result<Self> {
        let mut e = Self::new(kind, device);
        e.vs.load(file)
            .with_context(|| format!("loading perception weights {}", file.display()))?;
        e.vs.freeze();
        Ok(e)
    }

    /// [`Self::load`], failing unless the file holds an `expected` network (what
    /// `env.vision.perception_extractor` renders for).
    pub fn load_expecting(
        file: &Path,
        expected: PerceptionExtractor,
        device: Device,
    ) -> Result<Self> {
        let found = Self::stored_kind(file)?;
        if found != expected {
            bail!(
                "{} holds a {found} perception network, and env.vision.perception_extractor is {expected}",
                file.display()
            );
        }
        Self::load_as(file, found, device)
    }

    pub fn save(&self, file: &Path) -> Result<()> {
        self.vs
            .save(file)
            .with_context(|| format!("writing {}", file.display()))
    }

    pub fn kind(&self) -> PerceptionExtractor {
        self.kind
    }

    pub fn var_store(&self) -> &nn::VarStore {
        &self.vs
    }

    /// The batch of `visuals` for this network: `proprio` holds `PROPRIO_DIM` values each.
    pub fn batch(&self, visuals: &[&Visual], proprio: &[f32]) -> Result<PerceptionBatch> {
        PerceptionBatch::new(self.kind, visuals, proprio, self.vs.device())
    }

    /// `[N, OBJECT_STATE_DIM]` estimates (m) for a batch built by [`Self::batch`].
    pub fn forward(&self, batch: &PerceptionBatch) -> Tensor {
        let visual = match (&self.encoder, &batch.visual) {
            (Encoder::Octree(cnn), PerceptionVisual::Octree { octrees, leaf_rows }) => cnn
                .forward_rows(leaf_rows, octrees)
                .view([octrees.num_octrees, HIDDEN]),
            (Encoder::Points(encoder), PerceptionVisual::Points(points)) => encoder.encode(points),
            _ => {
                panic!("a perception batch built for another network (use ObjectEstimator::batch)")
            }
        };
        let x = Tensor::cat(&[visual, batch.proprio.shallow_clone()], 1);
        self.out.forward(&self.hidden.forward(&x).relu()) * LABEL_SCALE
    }

    /// The estimate for one frame (inference, no gradient).
    pub fn estimate(&self, visual: &Visual, proprio: &[f32]) -> Result<[f32; OBJECT_STATE_DIM]> {
        let batch = self.batch(&[visual], proprio)?;
        let y = tch::no_grad(|| self.forward(&batch));
        let mut out = [0f32; OBJECT_STATE_DIM];
        y.to_kind(Kind::Float)
            .view([-1])
            .copy_data(&mut out, OBJECT_STATE_DIM);
        Ok(out)
    }
}

enum PerceptionVisual {
    Octree {
        octrees: OctreeBatch,
        /// `[leaves + 1, INPUT_CHANNELS]`, the last row zero (the sentinel).
        leaf_rows: Tensor,
    },
    Points(VisualBatch),
}

/// Frames' visual parts in the form one network reads, with the proprioception, uploaded once.
pub struct PerceptionBatch {
    visual: PerceptionVisual,
    proprio: Tensor,
}

impl PerceptionBatch {
    /// `proprio` holds `PROPRIO_DIM` values per frame, concatenated; every visual must be the
    /// input of `kind` (an octree, or a coloured point cloud).
    pub fn new(
        kind: PerceptionExtractor,
        visuals: &[&Visual],
        proprio: &[f32],
        device: Device,
    ) -> Result<Self> {
        if proprio.len() != visuals.len() * PROPRIO_DIM {
            bail!(
                "{} proprioception values for {} frames (expected {} each)",
                proprio.len(),
                visuals.len(),
                PROPRIO_DIM
            );
        }
        let wrong = |i: usize, v: &Visual| {
            anyhow::anyhow!(
                "frame {i}: {} where the {kind} perception network reads {}",
                describe(v),
                describe_kind(kind.input())
            )
        };
        let visual = if kind.input() == ObservationKind::Octree {
            let mut octrees = Vec::with_capacity(visuals.len());
            for (i, v) in visuals.iter().enumerate() {
                match v {
                    Visual::Octree(t) => octrees.push(t),
                    v => return Err(wrong(i, v)),
                }
            }
            octree_rows(&octrees, device)?
        } else {
            for (i, v) in visuals.iter().enumerate() {
                match v {
                    Visual::Points(c) if !c.rgb.is_empty() || c.is_empty() => {}
                    v => return Err(wrong(i, v)),
                }
            }
            let indexed: Vec<(usize, &Visual)> = visuals.iter().copied().enumerate().collect();
            PerceptionVisual::Points(visual_batch(&indexed, device)?)
        };
        Ok(Self {
            visual,
            proprio: Tensor::from_slice(proprio)
                .view([visuals.len() as i64, PROPRIO_DIM as i64])
                .to_device(device),
        })
    }
}

fn describe(v: &Visual) -> &'static str {
    match v {
        Visual::Octree(_) => "an octree",
        Visual::Points(c) if c.rgb.is_empty() => "a point cloud without colour",
        Visual::Points(_) => "a point cloud",
        Visual::None => "no visual part",
    }
}

fn describe_kind(k: ObservationKind) -> &'static str {
    if k == ObservationKind::Octree {
        "octrees"
    } else {
        "coloured point clouds"
    }
}

fn octree_rows(octrees: &[&Octree], device: Device) -> Result<PerceptionVisual> {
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
    Ok(PerceptionVisual::Octree {
        octrees: OctreeBatch::new(&index, device),
        leaf_rows: Tensor::from_slice(&rows)
            .view([-1, INPUT_CHANNELS])
            .to_device(device),
    })
}

/// Centre of leaf `key`'s voxel in the observation cube, each coordinate in [-1, 1].
pub fn voxel_centre(key: u16) -> [f32; 3] {
    let (x, y, z) = morton_decode(key as usize, DEPTH);
    let c = |i: usize| (2.0 * i as f32 + 1.0) / RESOLUTION as f32 - 1.0;
    [c(x), c(y), c(z)]
}

/// Frames with their labels: what `actor dataset` writes and `learner pretrain-perception`
/// reads, as one safetensors file. Octree frames: `keys` `[L]` int32, `features` `[L, 7]`,
/// `offsets` `[N + 1]` int64 into the leaves; point-cloud frames: `xyz` and `rgb` `[P, 3]`,
/// `point_offsets` `[N + 1]` int64 into the points; both: `proprio` `[N, 10]`,
/// `object_state` `[N, 4]`.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct PerceptionDataset {
    /// Octrees or coloured point clouds, all of one kind.
    pub visuals: Vec<Visual>,
    /// `PROPRIO_DIM` values per sample.
    pub proprio: Vec<f32>,
    /// `OBJECT_STATE_DIM` values per sample: the true object state.
    pub labels: Vec<f32>,
}

impl PerceptionDataset {
    pub fn len(&self) -> usize {
        self.visuals.len()
    }
    pub fn is_empty(&self) -> bool {
        self.visuals.is_empty()
    }

    /// `Octree` or `PointCloud`: what the frames are (`None` when empty).
    pub fn visual_kind(&self) -> Option<ObservationKind> {
        self.visuals.first().map(|v| match v {
            Visual::Points(_) => ObservationKind::PointCloud,
            _ => ObservationKind::Octree,
        })
    }

    pub fn push(&mut self, visual: Visual, proprio: &[f32], label: &[f32]) {
        assert_eq!(
            (proprio.len(), label.len()),
            (PROPRIO_DIM, OBJECT_STATE_DIM)
        );
        assert!(
            !matches!(visual, Visual::None),
            "a perception frame has a visual part"
        );
        self.visuals.push(visual);
        self.proprio.extend_from_slice(proprio);
        self.labels.extend_from_slice(label);
    }

    pub fn append(&mut self, other: PerceptionDataset) {
        self.visuals.extend(other.visuals);
        self.proprio.extend(other.proprio);
        self.labels.extend(other.labels);
    }

    pub fn save(&self, file: &Path) -> Result<()> {
        let n = self.len() as i64;
        let mut tensors = match self.visual_kind() {
            Some(ObservationKind::PointCloud) => self.point_tensors()?,
            _ => self.octree_tensors()?,
        };
        tensors.push((
            "proprio",
            Tensor::from_slice(&self.proprio).view([n, PROPRIO_DIM as i64]),
        ));
        tensors.push((
            "object_state",
            Tensor::from_slice(&self.labels).view([n, OBJECT_STATE_DIM as i64]),
        ));
        Tensor::write_safetensors(&tensors, file)
            .with_context(|| format!("writing {}", file.display()))
    }

    fn octree_tensors(&self) -> Result<Vec<(&'static str, Tensor)>> {
        let mut keys = Vec::new();
        let mut features: Vec<f32> = Vec::new();
        let mut offsets = vec![0i64];
        for v in &self.visuals {
            let Visual::Octree(o) = v else {
                bail!("a dataset mixes octrees and point clouds")
            };
            keys.extend(o.keys.iter().map(|&k| k as i32));
            features.extend(o.features.iter().flatten());
            offsets.push(keys.len() as i64);
        }
        Ok(vec![
            ("keys", Tensor::from_slice(&keys)),
            (
                "features",
                Tensor::from_slice(&features).view([-1, CHANNELS as i64]),
            ),
            ("offsets", Tensor::from_slice(&offsets)),
        ])
    }

    fn point_tensors(&self) -> Result<Vec<(&'static str, Tensor)>> {
        let points: usize = self
            .visuals
            .iter()
            .map(|v| match v {
                Visual::Points(c) => c.len(),
                _ => 0,
            })
            .sum();
        let (mut xyz, mut rgb) = (
            Vec::with_capacity(3 * points),
            Vec::with_capacity(3 * points),
        );
        let mut offsets = vec![0i64];
        for v in &self.visuals {
            let Visual::Points(c) = v else {
                bail!("a dataset mixes octrees and point clouds")
            };
            if c.rgb.len() != c.xyz.len() {
                bail!("a point cloud without colour (perception reads XYZRGB)");
            }
            xyz.extend_from_slice(&c.xyz);
            rgb.extend_from_slice(&c.rgb);
            offsets.push((xyz.len() / 3) as i64);
        }
        Ok(vec![
            ("xyz", Tensor::from_slice(&xyz).view([-1, 3])),
            ("rgb", Tensor::from_slice(&rgb).view([-1, 3])),
            ("point_offsets", Tensor::from_slice(&offsets)),
        ])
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
        let proprio = Vec::<f32>::try_from(get("proprio")?.view([-1]))?;
        let labels = Vec::<f32>::try_from(get("object_state")?.view([-1]))?;
        let visuals = if named.contains_key("xyz") {
            Self::load_points(file, &get)?
        } else {
            Self::load_octrees(file, &get)?
        };
        let n = visuals.len();
        if proprio.len() != n * PROPRIO_DIM || labels.len() != n * OBJECT_STATE_DIM {
            bail!("{}: inconsistent tensor sizes", file.display());
        }
        Ok(Self {
            visuals,
            proprio,
            labels,
        })
    }

    /// The `[a, b)` ranges of `offsets` (`[N + 1]`, ending at `total`).
    fn ranges(file: &Path, offsets: &[i64], total: usize) -> Result<Vec<(usize, usize)>> {
        if offsets.first() != Some(&0) || offsets.last().copied() != Some(total as i64) {
            bail!("{}: inconsistent tensor sizes", file.display());
        }
        offsets
            .windows(2)
            .map(|w| {
                if w[0] > w[1] {
                    bail!("{}: offsets not increasing", file.display());
                }
                Ok((w[0] as usize, w[1] as usize))
            })
            .collect()
    }

    fn load_octrees<'a>(
        file: &Path,
        get: &impl Fn(&str) -> Result<&'a Tensor>,
    ) -> Result<Vec<Visual>> {
        let keys = Vec::<i32>::try_from(get("keys")?.view([-1]))?;
        let features = Vec::<f32>::try_from(get("features")?.view([-1]))?;
        let offsets = Vec::<i64>::try_from(get("offsets")?.view([-1]))?;
        if features.len() != keys.len() * CHANNELS {
            bail!("{}: inconsistent tensor sizes", file.display());
        }
        let mut octrees = Vec::with_capacity(offsets.len().saturating_sub(1));
        for (a, b) in Self::ranges(file, &offsets, keys.len())? {
            let o = Octree {
                keys: keys[a..b].iter().map(|&k| k as u16).collect(),
                features: features[a * CHANNELS..b * CHANNELS]
                    .chunks_exact(CHANNELS)
                    .map(|c| c.try_into().expect("CHANNELS values"))
                    .collect(),
            };
            o.validate()
                .with_context(|| format!("{}: octree {}", file.display(), octrees.len()))?;
            octrees.push(Visual::Octree(o));
        }
        Ok(octrees)
    }

    fn load_points<'a>(
        file: &Path,
        get: &impl Fn(&str) -> Result<&'a Tensor>,
    ) -> Result<Vec<Visual>> {
        let xyz = Vec::<f32>::try_from(get("xyz")?.view([-1]))?;
        let rgb = Vec::<f32>::try_from(get("rgb")?.view([-1]))?;
        let offsets = Vec::<i64>::try_from(get("point_offsets")?.view([-1]))?;
        if rgb.len() != xyz.len() || xyz.len() % 3 != 0 {
            bail!("{}: inconsistent tensor sizes", file.display());
        }
        Ok(Self::ranges(file, &offsets, xyz.len() / 3)?
            .into_iter()
            .map(|(a, b)| {
                Visual::Points(PointCloud {
                    xyz: xyz[3 * a..3 * b].to_vec(),
                    rgb: rgb[3 * a..3 * b].to_vec(),
                })
            })
            .collect())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn octree(seed: u16) -> Visual {
        let keys: Vec<u16> = (0..20).map(|i| i * 7 + seed).collect();
        let features = keys
            .iter()
            .map(|&k| {
                let n = 1.0 / 3f32.sqrt();
                [n, n, n, 0.1, (k % 7) as f32 / 7.0, 0.5, 0.25]
            })
            .collect();
        Visual::Octree(Octree { keys, features })
    }

    fn cloud(seed: usize, n: usize) -> Visual {
        let f = |i: usize| ((i * 37 + seed * 11) % 101) as f32 / 101.0;
        Visual::Points(PointCloud {
            xyz: (0..3 * n).map(|i| 0.3 + 0.4 * f(i)).collect(),
            rgb: (0..3 * n).map(|i| f(i + 5)).collect(),
        })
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
    fn datasets_of_octrees_and_of_points_round_trip_through_their_files() {
        for (name, frames) in [
            ("octree", [octree(0), octree(3)]),
            ("points", [cloud(0, 16), cloud(1, 9)]),
        ] {
            let mut d = PerceptionDataset::default();
            d.push(
                frames[0].clone(),
                &[0.5; PROPRIO_DIM],
                &[0.1, -0.2, 0.3, 0.0],
            );
            d.push(
                frames[1].clone(),
                &[-0.5; PROPRIO_DIM],
                &[0.0, 0.2, -0.1, 0.05],
            );
            let file = std::env::temp_dir().join(format!(
                "perception_{name}_{}.safetensors",
                std::process::id()
            ));
            d.save(&file).unwrap();
            let back = PerceptionDataset::load(&file).unwrap();
            std::fs::remove_file(&file).ok();
            assert_eq!(back, d, "{name}");
        }
        let mut mixed = PerceptionDataset::default();
        mixed.push(octree(0), &[0.0; PROPRIO_DIM], &[0.0; 4]);
        mixed.push(cloud(0, 4), &[0.0; PROPRIO_DIM], &[0.0; 4]);
        let file = std::env::temp_dir().join(format!("mixed_{}.safetensors", std::process::id()));
        let e = mixed.save(&file).unwrap_err();
        assert!(e.to_string().contains("mixes"), "{e}");
    }

    /// Every encoder: a batch and a single frame agree, the weights round-trip and name their
    /// kind, and frames of the other representation are refused.
    #[test]
    fn estimates_batch_and_single_agree_and_weights_round_trip() {
        use PerceptionExtractor::*;
        for (kind, a, b, other) in [
            (Octree, octree(0), octree(5), cloud(0, 8)),
            (Pointnet, cloud(0, 32), cloud(1, 20), octree(0)),
            (Dp3, cloud(2, 32), cloud(3, 20), octree(0)),
        ] {
            tch::manual_seed(0);
            let e = ObjectEstimator::new(kind, Device::Cpu);
            let proprio: Vec<f32> = (0..2 * PROPRIO_DIM).map(|i| i as f32 / 20.0).collect();
            let batch = e.batch(&[&a, &b], &proprio).unwrap();
            let y = tch::no_grad(|| e.forward(&batch));
            assert_eq!(y.size(), [2, OBJECT_STATE_DIM as i64]);
            let single = e.estimate(&b, &proprio[PROPRIO_DIM..]).unwrap();
            let row: Vec<f32> = Vec::try_from(y.get(1)).unwrap();
            for (r, s) in row.iter().zip(&single) {
                assert!(
                    (r - s).abs() <= 1e-5 * r.abs().max(1.0),
                    "{kind}: {row:?} vs {single:?}"
                );
            }
            let file = std::env::temp_dir().join(format!(
                "estimator_{kind}_{}.safetensors",
                std::process::id()
            ));
            e.save(&file).unwrap();
            assert_eq!(ObjectEstimator::stored_kind(&file).unwrap(), kind);
            let back = ObjectEstimator::load(&file, Device::Cpu).unwrap();
            assert_eq!(back.kind(), kind);
            let wrong = if kind == Dp3 { Pointnet } else { Dp3 };
            let mismatch = ObjectEstimator::load_expecting(&file, wrong, Device::Cpu);
            std::fs::remove_file(&file).ok();
            let msg = mismatch.err().unwrap().to_string();
            assert!(msg.contains("perception_extractor"), "{msg}");
            assert_eq!(back.estimate(&b, &proprio[PROPRIO_DIM..]).unwrap(), single);
            assert!(e.batch(&[&a], &proprio).is_err());
            let msg = e
                .estimate(&other, &proprio[..PROPRIO_DIM])
                .unwrap_err()
                .to_string();
            assert!(msg.contains("perception network reads"), "{kind}: {msg}");
        }
    }
}
