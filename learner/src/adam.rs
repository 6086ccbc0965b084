//! Adam over plain tensors, the update of `torch.optim.Adam` (single-tensor path, no weight
//! decay, no amsgrad). Its moments and step counter are visible, so checkpoints can hold them.

use std::collections::HashMap;

use anyhow::{bail, Context, Result};
use tch::{Device, Kind, Tensor};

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
        Self {
            names,
            params,
            exp_avg,
            exp_avg_sq,
            step: 0,
            lr,
            eps,
        }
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
        let (lr1, lr2, eps) = (
            step_size as f32,
            bias_correction2_sqrt as f32,
            self.eps as f32,
        );
        tch::no_grad(|| {
            for ((p, m), v) in self
                .params
                .iter_mut()
                .zip(&mut self.exp_avg)
                .zip(&mut self.exp_avg_sq)
            {
                let g = p.grad();
                if !g.defined() {
                    continue;
                }
                if !fused_cpu_step(p, &g, m, v, lr1, lr2, eps) {
                    let _ = m.lerp_(&g, 1.0 - BETA1);
                    let _ = v.g_mul_scalar_(BETA2);
                    let _ = v.addcmul_(&(&g * (1.0 - BETA2)), &g);
                    let denom = (v.sqrt() / bias_correction2_sqrt) + self.eps;
                    let _ = p.addcdiv_(&(&*m * -step_size), &denom);
                }
            }
        });
    }

    /// The moments as named tensors `{prefix}.exp_avg.{name}` and `{prefix}.exp_avg_sq.{name}`.
    pub fn state_tensors(&self, prefix: &str) -> Vec<(String, Tensor)> {
        let mut out = Vec::with_capacity(2 * self.names.len());
        for (i, name) in self.names.iter().enumerate() {
            out.push((
                format!("{prefix}.exp_avg.{name}"),
                self.exp_avg[i].shallow_clone(),
            ));
            out.push((
                format!("{prefix}.exp_avg_sq.{name}"),
                self.exp_avg_sq[i].shallow_clone(),
            ));
        }
        out
    }

    /// Restores moments written by [`Adam::state_tensors`] and the step counter.
    pub fn load_state(
        &mut self,
        tensors: &HashMap<String, Tensor>,
        prefix: &str,
        step: u64,
    ) -> Result<()> {
        tch::no_grad(|| -> Result<()> {
            for (i, name) in self.names.iter().enumerate() {
                for (kind, dst) in [
                    ("exp_avg", &mut self.exp_avg[i]),
                    ("exp_avg_sq", &mut self.exp_avg_sq[i]),
                ] {
                    let key = format!("{prefix}.{kind}.{name}");
                    let src = tensors
                        .get(&key)
                        .with_context(|| format!("checkpoint lacks `{key}`"))?;
                    if src.size() != dst.size() {
                        bail!(
                            "`{key}`: shape {:?} in the checkpoint, {:?} here",
                            src.size(),
                            dst.size()
                        );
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

/// The same element-wise update in one pass over contiguous f32 CPU tensors (no temporaries);
/// `false` (nothing done) for other tensors, which take the tensor-op path.
fn fused_cpu_step(
    p: &Tensor,
    g: &Tensor,
    m: &Tensor,
    v: &Tensor,
    step_size: f32,
    bc2_sqrt: f32,
    eps: f32,
) -> bool {
    let all = [p, g, m, v];
    let n = p.numel();
    if all.iter().any(|t| {
        t.device() != Device::Cpu || t.kind() != Kind::Float || !t.is_contiguous() || t.numel() != n
    }) {
        return false;
    }
    // SAFETY: four distinct live contiguous f32 CPU tensors of `n` elements (a parameter, its
    // gradient and two moment buffers), not accessed elsewhere during this call.
    let (p, g, m, v) = unsafe {
        (
            std::slice::from_raw_parts_mut(p.data_ptr() as *mut f32, n),
            std::slice::from_raw_parts(g.data_ptr() as *const f32, n),
            std::slice::from_raw_parts_mut(m.data_ptr() as *mut f32, n),
            std::slice::from_raw_parts_mut(v.data_ptr() as *mut f32, n),
        )
    };
    adam_kernel(p, g, m, v, step_size, bc2_sqrt, eps);
    true
}

/// The element-wise update, compiled for the widest vector unit the CPU has (chosen at run
/// time; every lane does the same IEEE operations in the same order, so the result is the same
/// bit for bit on any of them).
#[multiversion::multiversion(targets("x86_64+avx512f", "x86_64+avx2"))]
fn adam_kernel(
    p: &mut [f32],
    g: &[f32],
    m: &mut [f32],
    v: &mut [f32],
    step_size: f32,
    bc2_sqrt: f32,
    eps: f32,
) {
    let (w1, b2, w2) = ((1.0 - BETA1) as f32, BETA2 as f32, (1.0 - BETA2) as f32);
    for (((p, &g), m), v) in p.iter_mut().zip(g).zip(m.iter_mut()).zip(v.iter_mut()) {
        let mi = *m + w1 * (g - *m);
        let vi = *v * b2 + w2 * g * g;
        *m = mi;
        *v = vi;
        *p -= step_size * (mi / (vi.sqrt() / bc2_sqrt + eps));
    }
}

#[cfg(test)]
mod tests {
    use super::*;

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
        (&p * Tensor::from_slice(&[2.0f32, -3.0, 0.5]))
            .sum(Kind::Float)
            .backward();
        opt.step();
        let got = Vec::<f32>::try_from(&p.detach()).unwrap();
        assert!((got[0] - 0.8).abs() < 1e-5, "{got:?}");
        assert_eq!(opt.step, 2);
    }

    #[test]
    fn fused_path_matches_tensor_ops() {
        let p = Tensor::from_slice(&[0.5f32, -1.5, 2.0, 0.0]);
        let g = Tensor::from_slice(&[0.3f32, -0.2, 1e-4, 5.0]);
        let (m, v) = (
            Tensor::from_slice(&[0.1f32, 0.0, -0.2, 1.0]),
            Tensor::from_slice(&[0.01f32, 0.2, 0.0, 3.0]),
        );
        let (pf, mf, vf) = (p.copy(), m.copy(), v.copy());
        assert!(fused_cpu_step(&pf, &g, &mf, &vf, 0.01, 0.3, 1e-8));
        let mut mt = m.copy();
        let _ = mt.lerp_(&g, 1.0 - BETA1);
        let vt = &v * BETA2 + &g * &g * (1.0 - BETA2);
        let pt = &p - &mt * 0.01 / (vt.sqrt() / 0.3 + 1e-8);
        for (a, b) in [(&pf, &pt), (&mf, &mt), (&vf, &vt)] {
            assert!((a - b).abs().max().double_value(&[]) < 1e-6);
        }
        let strided = Tensor::zeros([4, 2], (Kind::Float, Device::Cpu)).select(1, 0);
        assert!(!fused_cpu_step(&strided, &g, &m, &v, 0.01, 0.3, 1e-8));
    }
}
