//! Adam over plain tensors, the update of `torch.optim.Adam` (single-tensor path, no weight
//! decay, no amsgrad). Its moments and step counter are visible, so checkpoints can hold them.

use std::collections::HashMap;

use anyhow::Result;
use nets::deferred::DeferredGrads;
use tch::{Device, Kind, Tensor};

use nets::simd::Isa;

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
    /// Weight gradients a network of these parameters computes itself ([`nets::deferred`]).
    deferred: Option<DeferredGrads>,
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
            deferred: None,
        }
    }

    /// Also takes, at each step, the gradients `deferred`'s records compute.
    pub fn deferring(mut self, deferred: Option<DeferredGrads>) -> Self {
        self.deferred = deferred;
        self
    }

    /// Drops the records of forward passes whose loss will not be minimised.
    pub fn discard_deferred(&self) {
        if let Some(d) = &self.deferred {
            d.take();
        }
    }

    pub fn params(&self) -> &[Tensor] {
        &self.params
    }

    /// One Adam step down the gradient of `loss` with respect to the parameters. The gradients
    /// are computed as fresh tensors (`torch.autograd.grad`), never accumulated into `.grad`:
    /// what `zero_grad(set_to_none=True)` + `backward()` give in PyTorch, without zeroing and
    /// re-adding 1.6M gradient values per step.
    /// Frozen parameters (`requires_grad` off, e.g. a pre-trained encoder) are left alone.
    /// The deferred records' boundaries are differentiated along with the parameters, and each
    /// record turns its boundary's gradient into the gradients of its weights.
    pub fn minimise(&mut self, loss: &Tensor) {
        let pending = self
            .deferred
            .as_ref()
            .map(DeferredGrads::take)
            .unwrap_or_default();
        let trained: Vec<&Tensor> = self.params.iter().filter(|p| p.requires_grad()).collect();
        let inputs: Vec<&Tensor> = trained
            .iter()
            .copied()
            .chain(pending.iter().map(|d| &d.boundary))
            .collect();
        let mut fresh = Tensor::run_backward(&[loss], &inputs, false, false);
        let at_boundaries = fresh.split_off(trained.len());
        let mut fresh = fresh.into_iter();
        let mut grads: Vec<Tensor> = self
            .params
            .iter()
            .map(|p| match p.requires_grad() {
                true => fresh.next().unwrap_or_default(),
                false => Tensor::new(),
            })
            .collect();
        for (record, grad) in pending.into_iter().zip(at_boundaries) {
            if !grad.defined() {
                continue; // a forward pass this loss does not depend on
            }
            for (param, g) in (record.finish)(&grad) {
                let at = self
                    .params
                    .iter()
                    .position(|p| p.data_ptr() == param.data_ptr());
                let Some(i) = at.filter(|&i| self.params[i].requires_grad()) else {
                    continue;
                };
                grads[i] = if grads[i].defined() { &grads[i] + g } else { g };
            }
        }
        self.step(&grads);
    }

    /// One Adam step with `grads` (one per parameter; undefined ones are skipped).
    fn step(&mut self, grads: &[Tensor]) {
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
        let mut fused = Vec::with_capacity(self.params.len());
        tch::no_grad(|| {
            for (((p, m), v), g) in self
                .params
                .iter_mut()
                .zip(&mut self.exp_avg)
                .zip(&mut self.exp_avg_sq)
                .zip(grads)
            {
                if !g.defined() {
                    continue;
                }
                match FusedJob::new(p, g, m, v) {
                    Some(job) => fused.push(job),
                    None => {
                        let _ = m.lerp_(g, 1.0 - BETA1);
                        let _ = v.g_mul_scalar_(BETA2);
                        let _ = v.addcmul_(&(g * (1.0 - BETA2)), g);
                        let denom = (v.sqrt() / bias_correction2_sqrt) + self.eps;
                        let _ = p.addcdiv_(&(&*m * -step_size), &denom);
                    }
                }
            }
        });
        run_fused(&fused, lr1, lr2, eps);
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
                    nets::policy::copy_checked(dst, &key, tensors.get(&key), "checkpoint")?;
                }
            }
            Ok(())
        })?;
        self.step = step;
        Ok(())
    }
}

/// One parameter's update in one pass over contiguous f32 CPU tensors (no temporaries): the
/// parameter, its gradient and the two moments, as raw parts.
struct FusedJob {
    p: *mut f32,
    g: *const f32,
    m: *mut f32,
    v: *mut f32,
    n: usize,
}

// SAFETY: each job's four buffers are distinct live tensors that nothing else touches during
// `run_fused`, and threads write disjoint ranges of them.
unsafe impl Sync for FusedJob {}

impl FusedJob {
    /// `None` for tensors the fused pass cannot take (device, dtype, layout), which take the
    /// tensor-op path.
    fn new(p: &Tensor, g: &Tensor, m: &Tensor, v: &Tensor) -> Option<Self> {
        let n = p.numel();
        let ok = [p, g, m, v].iter().all(|t| {
            t.device() == Device::Cpu
                && t.kind() == Kind::Float
                && t.is_contiguous()
                && t.numel() == n
        });
        ok.then(|| Self {
            p: p.data_ptr() as *mut f32,
            g: g.data_ptr() as *const f32,
            m: m.data_ptr() as *mut f32,
            v: v.data_ptr() as *mut f32,
            n,
        })
    }
}

/// Runs the jobs on libtorch's threads, each thread taking its share of every tensor (below
/// 32k values in all, on the caller alone). Every element's result is the same however the
/// work is split.
fn run_fused(jobs: &[FusedJob], step_size: f32, bc2_sqrt: f32, eps: f32) {
    let total: usize = jobs.iter().map(|j| j.n).sum();
    let threads = if total < 1 << 15 {
        1
    } else {
        tch::get_num_threads().max(1) as usize
    };
    nets::omp::parallel(threads, |t, threads| {
        for j in jobs {
            let (lo, hi) = nets::omp::share(j.n, t, threads);
            let len = hi - lo;
            // SAFETY: see `FusedJob`: `[lo, hi)` is this thread's own range of each buffer.
            unsafe {
                adam_kernel(
                    Isa::best(),
                    std::slice::from_raw_parts_mut(j.p.add(lo), len),
                    std::slice::from_raw_parts(j.g.add(lo), len),
                    std::slice::from_raw_parts_mut(j.m.add(lo), len),
                    std::slice::from_raw_parts_mut(j.v.add(lo), len),
                    step_size,
                    bc2_sqrt,
                    eps,
                )
            };
        }
    });
}

nets::simd::kernel! {
    /// The element-wise update, compiled for each vector unit (see [`nets::simd`]): every lane
    /// does the same IEEE operations in the same order, so the result is the same bit for bit
    /// on any of them.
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
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::approx::assert_tensors_close;

    /// Adam's first step moves each parameter by lr * sign(grad) (bias-corrected moments).
    #[test]
    fn first_step_is_lr_times_sign() {
        let p = Tensor::from_slice(&[1.0f32, -2.0, 3.0]).set_requires_grad(true);
        let mut opt = Adam::new(vec![("p".into(), p.shallow_clone())], 0.1, 1e-8);
        let loss = (&p * Tensor::from_slice(&[2.0f32, -3.0, 0.5])).sum(Kind::Float);
        opt.minimise(&loss);
        let got = Vec::<f32>::try_from(&p.detach()).unwrap();
        for (g, e) in got.iter().zip([0.9f32, -1.9, 2.9]) {
            assert!((g - e).abs() < 1e-6, "{got:?}");
        }
        // Second step with the same gradient: still lr per step (m/sqrt(v) = 1 for constant g).
        opt.minimise(&(&p * Tensor::from_slice(&[2.0f32, -3.0, 0.5])).sum(Kind::Float));
        let got = Vec::<f32>::try_from(&p.detach()).unwrap();
        assert!((got[0] - 0.8).abs() < 1e-5, "{got:?}");
        assert_eq!(opt.step, 2);
    }

    /// libtorch's tensor ops and the fused pass agree to a few ulps on any vector unit.
    #[test]
    fn fused_path_matches_tensor_ops() {
        let p = Tensor::from_slice(&[0.5f32, -1.5, 2.0, 0.0]);
        let g = Tensor::from_slice(&[0.3f32, -0.2, 1e-4, 5.0]);
        let (m, v) = (
            Tensor::from_slice(&[0.1f32, 0.0, -0.2, 1.0]),
            Tensor::from_slice(&[0.01f32, 0.2, 0.0, 3.0]),
        );
        let (pf, mf, vf) = (p.copy(), m.copy(), v.copy());
        run_fused(
            &[FusedJob::new(&pf, &g, &mf, &vf).unwrap()],
            0.01,
            0.3,
            1e-8,
        );
        let mut mt = m.copy();
        let _ = mt.lerp_(&g, 1.0 - BETA1);
        let vt = &v * BETA2 + &g * &g * (1.0 - BETA2);
        let pt = &p - &mt * 0.01 / (vt.sqrt() / 0.3 + 1e-8);
        for (a, b, what) in [(&pf, &pt, "p"), (&mf, &mt, "m"), (&vf, &vt, "v")] {
            assert_tensors_close(a, b, 4.0, what);
        }
        let strided = Tensor::zeros([4, 2], (Kind::Float, Device::Cpu)).select(1, 0);
        assert!(FusedJob::new(&strided, &g, &m, &v).is_none());
    }

    /// A deferred record's gradient takes the place of the one autograd cannot see, and a
    /// record this loss does not depend on is dropped unrun.
    #[test]
    fn deferred_records_give_their_weights_gradients() {
        use nets::deferred::{Deferred, DeferredGrads};
        let start = [0.5f32, -1.0, 2.0];
        let (p, q) = (
            Tensor::from_slice(&start).set_requires_grad(true),
            Tensor::from_slice(&start).set_requires_grad(true),
        );
        let deferred = DeferredGrads::default();
        let mut opt = Adam::new(vec![("p".into(), p.shallow_clone())], 0.1, 1e-8)
            .deferring(Some(deferred.clone()));
        let mut reference = Adam::new(vec![("q".into(), q.shallow_clone())], 0.1, 1e-8);
        let record = |scale: f64| {
            // y = 2p computed outside autograd; d loss / d p = 2 d loss / d y.
            let boundary = tch::no_grad(|| &p * 2.0).set_requires_grad(true);
            let param = p.shallow_clone();
            let ran = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
            let flag = ran.clone();
            let finish = Box::new(move |g: &Tensor| {
                flag.store(true, std::sync::atomic::Ordering::SeqCst);
                vec![(param, g * 2.0 * scale)]
            });
            (Deferred { boundary, finish }, ran)
        };
        let (stale, stale_ran) = record(100.0);
        deferred.push(stale);
        let (live, _) = record(1.0);
        let boundary = live.boundary.shallow_clone();
        deferred.push(live);
        opt.minimise(&(&boundary * Tensor::from_slice(&[1.0f32, -3.0, 0.5])).sum(Kind::Float));
        reference.minimise(&(&q * Tensor::from_slice(&[2.0f32, -6.0, 1.0])).sum(Kind::Float));
        assert!(!stale_ran.load(std::sync::atomic::Ordering::SeqCst));
        assert!(deferred.is_empty());
        assert_eq!(
            Vec::<f32>::try_from(&p).unwrap(),
            Vec::<f32>::try_from(&q).unwrap()
        );
        assert_ne!(Vec::<f32>::try_from(&p).unwrap(), start.to_vec());
    }

    #[test]
    fn frozen_parameters_are_left_alone() {
        let p = Tensor::from_slice(&[1.0f32, -2.0]).set_requires_grad(true);
        let frozen = Tensor::from_slice(&[3.0f32]);
        let mut opt = Adam::new(
            vec![
                ("a".into(), frozen.shallow_clone()),
                ("b".into(), p.shallow_clone()),
            ],
            0.1,
            1e-8,
        );
        opt.minimise(&((&p * 2.0).sum(Kind::Float) + frozen.sum(Kind::Float)));
        assert_eq!(Vec::<f32>::try_from(&frozen).unwrap(), vec![3.0]);
        let moved = Vec::<f32>::try_from(&p.detach()).unwrap();
        assert!(
            (moved[0] - 0.9).abs() < 1e-6 && (moved[1] + 2.1).abs() < 1e-6,
            "{moved:?}"
        );
    }

    /// Split over libtorch's threads, the update is bit for bit the serial one.
    #[test]
    fn parallel_fused_step_equals_the_serial_one() {
        tch::manual_seed(3);
        let rand = || Tensor::randn([100_003], (Kind::Float, Device::Cpu));
        let (p, g, m, v) = (rand(), rand(), rand(), rand().abs());
        let [mut ps, mut ms, mut vs] = [&p, &m, &v].map(|t| Vec::<f32>::try_from(t).unwrap());
        let gs = Vec::<f32>::try_from(&g).unwrap();
        adam_kernel(Isa::best(), &mut ps, &gs, &mut ms, &mut vs, 1e-3, 0.7, 1e-8);
        run_fused(&[FusedJob::new(&p, &g, &m, &v).unwrap()], 1e-3, 0.7, 1e-8);
        for (t, serial) in [(&p, &ps), (&m, &ms), (&v, &vs)] {
            let bits = |x: &[f32]| x.iter().map(|v| v.to_bits()).collect::<Vec<_>>();
            assert_eq!(bits(&Vec::<f32>::try_from(t).unwrap()), bits(serial));
        }
    }

    /// Each vector unit this processor runs gives the plain kernel's bits.
    #[test]
    fn every_supported_vector_unit_gives_the_plain_update() {
        tch::manual_seed(4);
        let rand =
            || Vec::<f32>::try_from(Tensor::randn([1_037], (Kind::Float, Device::Cpu))).unwrap();
        let (p, g, m) = (rand(), rand(), rand());
        let v: Vec<f32> = rand().iter().map(|x| x.abs()).collect();
        let run = |isa| {
            let (mut p, mut m, mut v) = (p.clone(), m.clone(), v.clone());
            adam_kernel(isa, &mut p, &g, &mut m, &mut v, 1e-3, 0.7, 1e-8);
            [p, m, v].map(|x| x.iter().map(|v| v.to_bits()).collect::<Vec<_>>())
        };
        let plain = run(Isa::Baseline);
        let units = Isa::coverage("adam kernel");
        for &isa in &units.covered {
            assert_eq!(run(isa), plain, "{isa:?} ({units})");
        }
    }
}
