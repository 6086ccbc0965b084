//! Small building blocks shared by the extractors: linear and layer-norm layers that can be
//! created frozen (stored in the var store, so they travel with checkpoints and exports, but
//! outside the trainable set), and the mixed max + average pooling over points.

use tch::nn;
use tch::{Kind, Tensor};

use crate::init;

/// `y = x W^T + b`, initialised like `torch.nn.Linear` (uniform in ±1/sqrt(fan_in)).
#[derive(Debug)]
pub struct Linear {
    pub ws: Tensor,
    pub bs: Tensor,
}

impl Linear {
    pub fn new(path: &nn::Path, in_dim: i64, out_dim: i64, trainable: bool) -> Self {
        let bound = 1.0 / (in_dim as f64).sqrt();
        let ws = init::uniform(&[out_dim, in_dim], bound, path.device());
        let bs = init::uniform(&[out_dim], bound, path.device());
        Self {
            ws: path.add("weight", ws, trainable),
            bs: path.add("bias", bs, trainable),
        }
    }

    pub fn forward(&self, x: &Tensor) -> Tensor {
        x.linear(&self.ws, Some(&self.bs))
    }
}

/// Layer normalisation over the last dimension, with learnable gain and bias.
#[derive(Debug)]
pub struct LayerNorm {
    pub ws: Tensor,
    pub bs: Tensor,
    dim: i64,
}

impl LayerNorm {
    pub fn new(path: &nn::Path, dim: i64, trainable: bool) -> Self {
        let ws = Tensor::ones([dim], (Kind::Float, path.device()));
        let bs = Tensor::zeros([dim], (Kind::Float, path.device()));
        Self {
            ws: path.add("weight", ws, trainable),
            bs: path.add("bias", bs, trainable),
            dim,
        }
    }

    pub fn forward(&self, x: &Tensor) -> Tensor {
        x.layer_norm([self.dim], Some(&self.ws), Some(&self.bs), 1e-5, true)
    }
}

/// Linear -> LayerNorm -> ReLU (the "MLP block" of the thesis' appendix figures).
#[derive(Debug)]
pub struct MlpBlock {
    pub linear: Linear,
    pub norm: LayerNorm,
}

impl MlpBlock {
    pub fn new(path: &nn::Path, in_dim: i64, out_dim: i64, trainable: bool) -> Self {
        Self {
            linear: Linear::new(&(path / "linear"), in_dim, out_dim, trainable),
            norm: LayerNorm::new(&(path / "norm"), out_dim, trainable),
        }
    }

    pub fn forward(&self, x: &Tensor) -> Tensor {
        self.norm.forward(&self.linear.forward(x)).relu()
    }
}

/// Mixed pooling over the point axis: `[max, mean]` concatenated on the channel axis.
///
/// `x` is `[C, N, F]` (clouds, points, features); `weights` is `[C, N]` with 1 for real points
/// and 0 for padding. Padding repeats a real point, so the max is exact without masking.
pub fn mixed_pool(x: &Tensor, weights: &Tensor) -> Tensor {
    let max = x.amax([1], false);
    let w = weights.unsqueeze(-1);
    let mean = (x * &w).sum_dim_intlist(&[1i64][..], false, Kind::Float)
        / w.sum_dim_intlist(&[1i64][..], false, Kind::Float);
    Tensor::cat(&[max, mean], -1)
}

/// Max over the point axis of `[C, N, F]` (padding repeats real points, so no mask is needed).
pub fn max_pool(x: &Tensor) -> Tensor {
    x.amax([1], false)
}

#[cfg(test)]
mod tests {
    use super::*;
    use tch::Device;

    #[test]
    fn mixed_pool_ignores_padding_in_the_mean() {
        // One cloud of 2 real points padded with a copy of the first.
        let x = Tensor::from_slice(&[1.0f32, 4.0, 3.0, 2.0, 1.0, 4.0]).view([1, 3, 2]);
        let w = Tensor::from_slice(&[1.0f32, 1.0, 0.0]).view([1, 3]);
        let y = Vec::<f32>::try_from(mixed_pool(&x, &w).view([-1])).unwrap();
        assert_eq!(y, vec![3.0, 4.0, 2.0, 3.0]);
    }

    #[test]
    fn frozen_layers_are_stored_but_not_trainable() {
        let vs = nn::VarStore::new(Device::Cpu);
        let frozen = MlpBlock::new(&(vs.root() / "a"), 3, 4, false);
        let _trained = MlpBlock::new(&(vs.root() / "b"), 3, 4, true);
        assert_eq!(vs.variables().len(), 8);
        assert_eq!(vs.trainable_variables().len(), 4);
        assert!(!frozen.linear.ws.requires_grad());
    }
}
