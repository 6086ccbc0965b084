//! PointNet-based extractors (thesis 5.4, appendix figures 1–2).
//!
//! Encoder (Qi et al.): shared per-point layers 64, 64 (the point-wise features), then 64, 128,
//! 1024 and a max over the points (the global feature). Layers are Linear + LayerNorm + ReLU
//! (the last one without ReLU, as in PointNet); LayerNorm stands in for PointNet's BatchNorm,
//! which would mix samples and stacked frames and needs a train/eval switch. The input and
//! feature T-Nets are left out: observations already come in the fixed arm-base frame.
//!
//! - Approach 1 ([`PointNetApproach::Global`]): global feature -> two learnable MLP blocks.
//! - Approach 2 ([`PointNetApproach::GlobalAndPointwise`]): global feature -> MLP block; point-wise
//!   features ++ XYZ (++ RGB) -> one learnable point-wise MLP block -> mixed max + average
//!   pooling; both concatenated (skip connection) -> final MLP block.
//!
//! The encoder loads pre-trained weights from a safetensors file (see [`super::pointnet_pretrain`]
//! for a pre-training run that needs no external data) and can be frozen or trained from scratch.

use std::collections::HashMap;
use std::path::Path;

use anyhow::{bail, Context};
use tch::{nn, Tensor};

use super::layers::{max_pool, mixed_pool, LayerNorm, Linear, MlpBlock};
use super::visual::{point_input, VisualBatch, VisualEncoder};
use types::config::extractor::ExtractorConfig;

/// Channels of the point-wise layers; the first `LOCAL_LAYERS` give the point-wise features.
pub const ENCODER_CHANNELS: [i64; 5] = [64, 64, 64, 128, 1024];
pub const LOCAL_LAYERS: usize = 2;
pub const GLOBAL_DIM: i64 = 1024;
pub const LOCAL_DIM: i64 = 64;

/// The PointNet encoder: points `[C, N, in]` -> point-wise `[C, N, 64]` and global `[C, 1024]`.
pub struct PointNetEncoder {
    pub blocks: Vec<MlpBlock>,
    pub last: Linear,
    pub last_norm: LayerNorm,
    pub in_dim: i64,
}

impl PointNetEncoder {
    /// `trainable = false` stores the weights without tracking gradients (a frozen encoder).
    pub fn new(path: &nn::Path, in_dim: i64, trainable: bool) -> Self {
        let mut blocks = Vec::new();
        let mut d = in_dim;
        for (i, &c) in ENCODER_CHANNELS[..4].iter().enumerate() {
            blocks.push(MlpBlock::new(&(path / format!("mlp{i}")), d, c, trainable));
            d = c;
        }
        Self {
            blocks,
            last: Linear::new(&(path / "mlp4" / "linear"), d, GLOBAL_DIM, trainable),
            last_norm: LayerNorm::new(&(path / "mlp4" / "norm"), GLOBAL_DIM, trainable),
            in_dim,
        }
    }

    /// Returns (point-wise features, global feature).
    pub fn forward(&self, points: &Tensor) -> (Tensor, Tensor) {
        let mut h = points.shallow_clone();
        let mut local = None;
        for (i, b) in self.blocks.iter().enumerate() {
            h = b.forward(&h);
            if i + 1 == LOCAL_LAYERS {
                local = Some(h.shallow_clone());
            }
        }
        let h = self.last_norm.forward(&self.last.forward(&h));
        (local.expect("LOCAL_LAYERS <= blocks"), max_pool(&h))
    }

    /// The encoder's tensors by their names in a weights file.
    pub fn named_tensors(&self) -> Vec<(String, &Tensor)> {
        let mut v = Vec::new();
        for (i, b) in self.blocks.iter().enumerate() {
            v.push((format!("mlp{i}.linear.weight"), &b.linear.ws));
            v.push((format!("mlp{i}.linear.bias"), &b.linear.bs));
            v.push((format!("mlp{i}.norm.weight"), &b.norm.ws));
            v.push((format!("mlp{i}.norm.bias"), &b.norm.bs));
        }
        v.push(("mlp4.linear.weight".into(), &self.last.ws));
        v.push(("mlp4.linear.bias".into(), &self.last.bs));
        v.push(("mlp4.norm.weight".into(), &self.last_norm.ws));
        v.push(("mlp4.norm.bias".into(), &self.last_norm.bs));
        v
    }

    pub fn save(&self, file: &Path) -> anyhow::Result<()> {
        let named = self.named_tensors();
        let cpu: Vec<(String, Tensor)> = named
            .iter()
            .map(|(n, t)| (n.clone(), t.to_device(tch::Device::Cpu)))
            .collect();
        Tensor::write_safetensors(&cpu, file).with_context(|| format!("writing {}", file.display()))
    }

    /// Copies weights from a safetensors file; every tensor must be present with its shape.
    pub fn load(&self, file: &Path) -> anyhow::Result<()> {
        let stored: HashMap<String, Tensor> = Tensor::read_safetensors(file)
            .with_context(|| format!("reading PointNet weights {}", file.display()))?
            .into_iter()
            .collect();
        for (name, var) in self.named_tensors() {
            let Some(t) = stored.get(&name) else {
                bail!("{}: no tensor `{name}`", file.display())
            };
            if t.size() != var.size() {
                bail!(
                    "{}: `{name}` has shape {:?}, the encoder needs {:?} ({} input channels: check `colour`)",
                    file.display(),
                    t.size(),
                    var.size(),
                    self.in_dim
                );
            }
            tch::no_grad(|| var.shallow_clone().copy_(&t.to_device(var.device())));
        }
        Ok(())
    }
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum PointNetApproach {
    Global,
    GlobalAndPointwise,
}

/// Learnable layers after the encoder.
enum Head {
    Global {
        fc1: MlpBlock,
        fc2: MlpBlock,
    },
    Pointwise {
        global: MlpBlock,
        pointwise: MlpBlock,
        fc: MlpBlock,
    },
}

pub struct PointNetExtractor {
    pub encoder: PointNetEncoder,
    head: Head,
    colour: bool,
    out_dim: i64,
}

impl PointNetExtractor {
    pub fn new(
        path: &nn::Path,
        approach: PointNetApproach,
        cfg: &ExtractorConfig,
    ) -> anyhow::Result<Self> {
        let in_dim = if cfg.colour { 6 } else { 3 };
        let encoder = PointNetEncoder::new(&(path / "encoder"), in_dim, !cfg.freeze_encoder);
        if let Some(file) = &cfg.pretrained {
            encoder.load(file)?;
        }
        let (h, out) = (cfg.hidden_dim, cfg.visual_dim);
        let head = match approach {
            PointNetApproach::Global => Head::Global {
                fc1: MlpBlock::new(&(path / "fc1"), GLOBAL_DIM, h, true),
                fc2: MlpBlock::new(&(path / "fc2"), h, out, true),
            },
            PointNetApproach::GlobalAndPointwise => Head::Pointwise {
                global: MlpBlock::new(&(path / "global"), GLOBAL_DIM, h, true),
                pointwise: MlpBlock::new(&(path / "pointwise"), LOCAL_DIM + in_dim, h, true),
                fc: MlpBlock::new(&(path / "fc"), 3 * h, out, true),
            },
        };
        Ok(Self {
            encoder,
            head,
            colour: cfg.colour,
            out_dim: out,
        })
    }
}

impl VisualEncoder for PointNetExtractor {
    fn out_dim(&self) -> i64 {
        self.out_dim
    }

    fn encode(&self, visual: &VisualBatch) -> Tensor {
        let VisualBatch::Points { xyz, rgb, weights } = visual else {
            panic!("the PointNet extractor needs point-cloud observations");
        };
        let input = point_input(xyz, rgb.as_ref(), self.colour);
        let (local, global) = self.encoder.forward(&input);
        match &self.head {
            Head::Global { fc1, fc2 } => fc2.forward(&fc1.forward(&global)),
            Head::Pointwise {
                global: g,
                pointwise,
                fc,
            } => {
                let p = pointwise.forward(&Tensor::cat(&[local, input], -1));
                fc.forward(&Tensor::cat(
                    &[g.forward(&global), mixed_pool(&p, weights)],
                    -1,
                ))
            }
        }
    }
}
