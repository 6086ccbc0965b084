//! Pieces every algorithm shares: the critic ensemble and the Polyak update.

use anyhow::Result;
use nets::extractor::{FeatureExtractor, ObsBatch};
use nets::init;
use nets::policy::{build_extractor, ExtractorSpec};
use tch::nn;
use tch::Tensor;

/// `n` critics, each an MLP on `[features, action]` with `out_dim` outputs (25 quantiles for
/// TQC, one Q-value for SAC and TD3), and optionally their own feature extractor. The critics'
/// layers are stacked (`q.{k}.weight` [n, in, out], `q.{k}.bias` [n, 1, out]) and run as one
/// batched matmul per layer; each critic is initialised as its own `nn.Linear` stack would be.
pub struct Critics {
    pub extractor: Option<Box<dyn FeatureExtractor>>,
    layers: Vec<(Tensor, Tensor)>,
}

impl Critics {
    /// `extractor`: build one under `p/extractor` (separate critic extractor, or a target copy);
    /// the MLP then reads its features, otherwise `features_dim` shared ones.
    pub fn new(
        p: &nn::Path,
        features_dim: i64,
        action_dim: i64,
        net_arch: &[i64],
        n_critics: i64,
        out_dim: i64,
        extractor: Option<&ExtractorSpec>,
    ) -> Result<Self> {
        let extractor = extractor
            .map(|spec| build_extractor(&(p / "extractor"), spec))
            .transpose()?;
        let q = p / "q";
        let features_dim = extractor
            .as_ref()
            .map_or(features_dim, |e| e.features_dim());
        let mut last = features_dim + action_dim;
        let mut layers = Vec::with_capacity(net_arch.len() + 1);
        for (k, &width) in net_arch.iter().chain([&out_dim]).enumerate() {
            // PyTorch's nn.Linear default: weights and biases uniform in ±1/sqrt(fan_in).
            let bound = 1.0 / (last as f64).sqrt();
            let l = &q / k.to_string();
            layers.push((
                init::uniform_var(&l, "weight", &[n_critics, last, width], bound),
                init::uniform_var(&l, "bias", &[n_critics, 1, width], bound),
            ));
            last = width;
        }
        Ok(Self { extractor, layers })
    }

    /// Features from the critics' own extractor, or the given (shared, detached) ones.
    pub fn features(&self, obs: &ObsBatch, shared: &Tensor) -> Tensor {
        match &self.extractor {
            Some(e) => e.forward(obs),
            None => shared.detach(),
        }
    }

    /// All critics at `(features, actions)`: [B, n_critics, out_dim].
    pub fn forward(&self, features: &Tensor, actions: &Tensor) -> Tensor {
        let input = Tensor::cat(&[features, actions], 1);
        let [b, d] = input.size()[..] else {
            unreachable!("2-d input")
        };
        let mut x = input.unsqueeze(0).expand([self.len() as i64, b, d], false);
        for (k, (w, bias)) in self.layers.iter().enumerate() {
            if k > 0 {
                x = x.relu();
            }
            x = bias.baddbmm(&x, w, 1.0, 1.0);
        }
        x.transpose(0, 1)
    }

    /// The first critic only: [B, out_dim] (TD3's actor loss).
    pub fn forward_first(&self, features: &Tensor, actions: &Tensor) -> Tensor {
        let mut x = Tensor::cat(&[features, actions], 1);
        for (k, (w, bias)) in self.layers.iter().enumerate() {
            if k > 0 {
                x = x.relu();
            }
            x = bias.get(0).addmm(&x, &w.get(0));
        }
        x
    }

    pub fn len(&self) -> usize {
        self.layers.first().map_or(0, |(w, _)| w.size()[0] as usize)
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

/// `target = (1 - tau) * target + tau * source` for each pair (SB3's `polyak_update`).
pub fn polyak_update(pairs: &mut [(Tensor, Tensor)], tau: f64) {
    tch::no_grad(|| {
        for (source, target) in pairs.iter_mut() {
            // One fused (and, for large tensors, parallel) pass: target + tau * (source - target).
            let _ = target.lerp_(&*source, tau);
        }
    });
}

/// Sets `requires_grad` on every tensor (freezes critics while the actor loss backpropagates
/// through them, so their weight gradients are not computed at all).
pub fn set_requires_grad(params: &[Tensor], on: bool) {
    for p in params {
        let _ = p.set_requires_grad(on);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use tch::{Device, Kind};

    #[test]
    fn polyak_moves_targets_by_tau() {
        let source = Tensor::from_slice(&[1.0f32, 2.0]);
        let target = Tensor::from_slice(&[3.0f32, -2.0]);
        let mut pairs = vec![(source.shallow_clone(), target.shallow_clone())];
        polyak_update(&mut pairs, 0.25);
        assert_eq!(Vec::<f32>::try_from(&target).unwrap(), vec![2.5, -1.0]);
        polyak_update(&mut pairs, 1.0);
        assert!(target.equal(&source));
        polyak_update(&mut pairs, 0.0);
        assert!(target.equal(&source));
    }

    #[test]
    fn critics_output_per_critic_atoms() {
        let vs = nn::VarStore::new(Device::Cpu);
        let c = Critics::new(&vs.root(), 3, 2, &[8, 8], 2, 5, None).unwrap();
        let f = Tensor::ones([4, 3], (Kind::Float, Device::Cpu));
        let a = Tensor::zeros([4, 2], (Kind::Float, Device::Cpu));
        assert_eq!(c.forward(&f, &a).size(), vec![4, 2, 5]);
        let all = c.forward(&f, &a);
        assert!(all
            .select(1, 0)
            .allclose(&c.forward_first(&f, &a), 1e-6, 1e-6, false));
        assert!(
            !all.select(1, 0)
                .allclose(&all.select(1, 1), 1e-3, 1e-3, false),
            "critics differ"
        );
        assert_eq!(vs.variables()["q.2.weight"].size(), vec![2, 8, 5]);
        assert_eq!(vs.variables()["q.0.bias"].size(), vec![2, 1, 8]);
    }
}
