//! Pieces every algorithm shares: the critic ensemble and the Polyak update.

use anyhow::Result;
use common::nn::extractor::{FeatureExtractor, ObsBatch};
use common::nn::mlp::Mlp;
use common::nn::policy::{build_extractor, ExtractorSpec};
use tch::nn::{self, Module};
use tch::Tensor;

/// `n` critics `q{i}`, each an MLP on `[features, action]` with `out_dim` outputs (25 quantiles
/// for TQC, one Q-value for SAC and TD3), and optionally their own feature extractor.
pub struct Critics {
    pub extractor: Option<Box<dyn FeatureExtractor>>,
    nets: Vec<Mlp>,
}

impl Critics {
    /// `extractor`: build one under `p/extractor` (separate critic extractor, or a target copy).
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
        let nets = (0..n_critics)
            .map(|i| {
                Mlp::head(
                    &(p / format!("q{i}")),
                    features_dim + action_dim,
                    net_arch,
                    out_dim,
                )
            })
            .collect();
        Ok(Self { extractor, nets })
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
        Tensor::stack(
            &self
                .nets
                .iter()
                .map(|q| q.forward(&input))
                .collect::<Vec<_>>(),
            1,
        )
    }

    /// The first critic only: [B, out_dim] (TD3's actor loss).
    pub fn forward_first(&self, features: &Tensor, actions: &Tensor) -> Tensor {
        self.nets[0].forward(&Tensor::cat(&[features, actions], 1))
    }

    pub fn len(&self) -> usize {
        self.nets.len()
    }

    pub fn is_empty(&self) -> bool {
        self.nets.is_empty()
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
        assert!(c
            .forward(&f, &a)
            .select(1, 0)
            .equal(&c.forward_first(&f, &a)));
        assert!(vs.variables().contains_key("q1.2.weight"));
    }
}
