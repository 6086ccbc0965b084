//! Adam over plain tensors, the update of `torch.optim.Adam` (single-tensor path, no weight
//! decay, no amsgrad). Its moments and step counter are visible, so checkpoints can hold them.

use std::collections::HashMap;

use anyhow::{bail, Context, Result};
use tch::Tensor;

pub const BETA1: f64 = 0.9;
pub const BETA2: f64 = 0.999;

pub struct Adam {
    names: Vec<String>,
    params: Vec<Tensor>,
    exp_avg: Vec<Tensor>,
    exp_avg_sq: Vec<Tensor>,
    /// Steps taken (torch's per-parameter `step`; all parameters step together here).
    pub step: u64,
    pub lr: f64,
    pub eps: f64,
}

impl Adam {
    /// An optimiser over named parameters (sorted by name for a stable checkpoint layout).
    pub fn new(mut named: Vec<(String, Tensor)>, lr: f64, eps: f64) -> Self {
        named.sort_by(|a, b| a.0.cmp(&b.0));
        let (names, params): (Vec<_>, Vec<_>) = named.into_iter().unzip();
        let exp_avg = params.iter().map(|p| p.zeros_like()).collect();
        let exp_avg_sq = params.iter().map(|p| p.zeros_like()).collect();
        Self { names, params, exp_avg, exp_avg_sq, step: 0, lr, eps }
    }

    pub fn params(&self) -> &[Tensor] {
        &self.params
    }

    pub fn zero_grad(&mut self) {
        for p in &mut self.params {
            p.zero_grad();
        }
    }

    /// One Adam step on the parameters' current gradients (parameters without one are skipped).
    pub fn step(&mut self) {
        self.step += 1;
        let t = self.step as f64;
        let bias_correction1 = 1.0 - BETA1.powf(t);
        let bias_correction2_sqrt = (1.0 - BETA2.powf(t)).sqrt();
        let step_size = self.lr / bias_correction1;
        tch::no_grad(|| {
            for ((p, m), v) in self.params.iter_mut().zip(&mut self.exp_avg).zip(&mut self.exp_avg_sq) {
                let g = p.grad();
                if !g.defined() {
                    continue;
                }
                let _ = m.lerp_(&g, 1.0 - BETA1);
                let _ = v.g_mul_scalar_(BETA2);
                let _ = v.addcmul_(&(&g * (1.0 - BETA2)), &g);
                let denom = (v.sqrt() / bias_correction2_sqrt) + self.eps;
                let _ = p.addcdiv_(&(&*m * -step_size), &denom);
            }
        });
    }

    /// The moments as named tensors `{prefix}.exp_avg.{name}` and `{prefix}.exp_avg_sq.{name}`.
    pub fn state_tensors(&self, prefix: &str) -> Vec<(String, Tensor)> {
        let mut out = Vec::with_capacity(2 * self.names.len());
        for (i, name) in self.names.iter().enumerate() {
            out.push((format!("{prefix}.exp_avg.{name}"), self.exp_avg[i].shallow_clone()));
            out.push((format!("{prefix}.exp_avg_sq.{name}"), self.exp_avg_sq[i].shallow_clone()));
        }
        out
    }

    /// Restores moments written by [`Adam::state_tensors`] and the step counter.
    pub fn load_state(&mut self, tensors: &HashMap<String, Tensor>, prefix: &str, step: u64) -> Result<()> {
        tch::no_grad(|| -> Result<()> {
            for (i, name) in self.names.iter().enumerate() {
                for (kind, dst) in [("exp_avg", &mut self.exp_avg[i]), ("exp_avg_sq", &mut self.exp_avg_sq[i])] {
                    let key = format!("{prefix}.{kind}.{name}");
                    let src = tensors.get(&key).with_context(|| format!("checkpoint lacks `{key}`"))?;
                    if src.size() != dst.size() {
                        bail!("`{key}`: shape {:?} in the checkpoint, {:?} here", src.size(), dst.size());
                    }
                    dst.copy_(src);
                }
            }
            Ok(())
        })?;
        self.step = step;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use tch::Kind;

    /// Adam's first step moves each parameter by lr * sign(grad) (bias-corrected moments).
    #[test]
    fn first_step_is_lr_times_sign() {
        let p = Tensor::from_slice(&[1.0f32, -2.0, 3.0]).set_requires_grad(true);
        let mut opt = Adam::new(vec![("p".into(), p.shallow_clone())], 0.1, 1e-8);
        let loss = (&p * Tensor::from_slice(&[2.0f32, -3.0, 0.5])).sum(Kind::Float);
        opt.zero_grad();
        loss.backward();
        opt.step();
        let got = Vec::<f32>::try_from(&p.detach()).unwrap();
        for (g, e) in got.iter().zip([0.9f32, -1.9, 2.9]) {
            assert!((g - e).abs() < 1e-6, "{got:?}");
        }
        // Second step with the same gradient: still lr per step (m/sqrt(v) = 1 for constant g).
        opt.zero_grad();
        (&p * Tensor::from_slice(&[2.0f32, -3.0, 0.5])).sum(Kind::Float).backward();
        opt.step();
        let got = Vec::<f32>::try_from(&p.detach()).unwrap();
        assert!((got[0] - 0.8).abs() < 1e-5, "{got:?}");
        assert_eq!(opt.step, 2);
    }
}
