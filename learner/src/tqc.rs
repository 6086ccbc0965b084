//! Truncated Quantile Critics (Kuznetsov et al. 2020), step for step as sb3-contrib's
//! `TQC.train()`: entropy coefficient, truncated targets, critic step, actor step on the
//! freshly updated critics, Polyak update.

use tch::{Device, Kind, Tensor};

use crate::agent::{Agent, StepStats};
use crate::batch::Batch;
use crate::teacher::imitation_loss;

pub fn update(agent: &mut Agent, batch: &Batch) -> StepStats {
    let n_critics = agent.cfg.n_critics;
    let n_quantiles = agent.cfg.tqc.n_quantiles;
    let n_target = n_critics * (n_quantiles - agent.cfg.tqc.top_quantiles_to_drop_per_net);

    // 1. Actions and log-probs of the current policy at s (kept for the actor loss), and the
    //    actor's encoding of the frames of s, which s' shares.
    let ((features, actions_pi, log_prob), encoded) = agent.sample_policy_keeping(&batch.obs);

    let mut diagnostics = agent.policy_diagnostics(&features, &actions_pi, &log_prob);

    // 2. Entropy coefficient, read before its update.
    let (ent_coef, ent_coef_loss) = agent.entropy_step(&log_prob);

    // 3. Targets from the target critics at (s', a' ~ pi(s')).
    let target = tch::no_grad(|| {
        let encoded = encoded.as_ref().map(Tensor::detach);
        let (_, next_actions, next_log_prob) =
            agent.sample_policy_following(&batch.next_obs, encoded.as_ref());
        let next_features = agent
            .critic_target
            .features(&batch.next_obs, &Tensor::new());
        let next_atoms = agent.critic_target.forward(&next_features, &next_actions);
        let kept = truncated_target_atoms(&next_atoms, n_target);
        let soft = kept - &ent_coef * next_log_prob;
        (&batch.rewards + (1.0f64 - &batch.terminated) * agent.cfg.gamma * soft).unsqueeze(1)
    });

    // 4. Critic step: quantile Huber loss of every current atom against every target atom.
    let critic_features = agent.critic.features(&batch.obs, &features);
    let current = agent.critic.forward(&critic_features, &batch.actions);
    let critic_loss = quantile_huber_loss(&current, &target);
    agent.critic_step(&critic_loss);

    // 5. Actor step on the mean of all atoms of the updated critics (no truncation), plus
    //    the Q-filtered behaviour cloning of demonstrations when `bc_coef > 0`; with a
    //    teacher, the cloning of its actions on every state (kickstarting), or with
    //    `bc_coef = 0` DAgger's imitation of them instead of the RL objective (and the
    //    `policy_mean_reg` / `policy_std_reg` penalties where set, see `Agent::actor_step`).
    let critic_features = tch::no_grad(|| agent.critic.features(&batch.obs, &features));
    let bc_coef = agent.cfg.bc_coef;
    let actor_loss = agent.actor_step(Some(&features), |a| {
        let q = |actions: &Tensor| {
            a.critic
                .forward(&critic_features, actions)
                .mean_dim(2, false, Kind::Float)
                .mean_dim(1, true, Kind::Float)
        };
        let qf_pi = q(&actions_pi);
        let rl = (&ent_coef * &log_prob - &qf_pi).mean(Kind::Float);
        let q_pi = qf_pi.detach();
        diagnostics.push(("train/q_pi_mean", q_pi.mean(Kind::Float)));
        let mean_action = a.actor.deterministic(&features);
        // The behaviour-cloning targets: the teacher's actions at every sampled state, or the
        // demonstrations' own actions.
        let (targets, cloned) = match &a.teacher {
            Some(teacher) => {
                let target = tch::no_grad(|| teacher.actions(&batch.obs));
                let mse = tch::no_grad(|| (&mean_action - &target).square().mean(Kind::Float));
                diagnostics.push(("train/teacher_mse", mse));
                if bc_coef == 0.0 {
                    // DAgger: the teacher's actions at the states the student visited.
                    return imitation_loss(&a.actor, &features, &target);
                }
                // Kickstarting (Schmitt et al. 2018): the RL objective plus the Q-filtered
                // cloning of the teacher.
                (target, Tensor::ones_like(&batch.demo))
            }
            None if bc_coef == 0.0 => return rl,
            None => {
                diagnostics.push(("train/demo_fraction", batch.demo.mean(Kind::Float)));
                (batch.actions.shallow_clone(), batch.demo.shallow_clone())
            }
        };
        let q_target = tch::no_grad(|| q(&targets));
        let (bc, kept) = q_filtered_bc(&mean_action, &targets, &cloned, &q_target, &q_pi);
        diagnostics.push(("train/bc_loss", bc.detach()));
        diagnostics.push(("train/bc_kept", kept));
        rl + bc_coef * q_pi.abs().mean(Kind::Float) * bc
    });

    // 6. Target update.
    let mut stats = agent.finish_entropy_step(critic_loss, actor_loss, ent_coef, ent_coef_loss);
    stats.diagnostics = diagnostics;
    stats
}

/// Nair et al. 2018's behaviour-cloning term: the mean over the rows marked in `cloned`
/// ([B, 1]: the demonstrations, or every row for a teacher) of `||mu(s) - a_target||^2`,
/// counting only those whose target the critic rates above the policy's own action
/// (`q_target > q_pi`, the Q-filter); 0 without marked rows. Also the fraction the filter kept.
pub fn q_filtered_bc(
    mean_action: &Tensor,
    targets: &Tensor,
    cloned: &Tensor,
    q_target: &Tensor,
    q_pi: &Tensor,
) -> (Tensor, Tensor) {
    let kept = cloned * q_target.gt_tensor(q_pi).to_kind(Kind::Float);
    let sq = (mean_action - targets)
        .square()
        .sum_dim_intlist(1, true, Kind::Float);
    let marked = cloned.sum(Kind::Float).clamp_min(1.0);
    let kept_fraction = kept.sum(Kind::Float).detach() / &marked;
    ((sq * kept).sum(Kind::Float) / marked, kept_fraction)
}

/// Pools the target atoms [B, n_critics, n_quantiles] into [B, n_critics * n_quantiles], sorts
/// them ascending and keeps the lowest `n_target`.
pub fn truncated_target_atoms(atoms: &Tensor, n_target: i64) -> Tensor {
    let b = atoms.size()[0];
    let (sorted, _) = atoms.reshape([b, -1]).sort(1, false);
    sorted.narrow(1, 0, n_target)
}

/// Quantile Huber loss (kappa = 1), mean over all axes: `current` [B, C, Q] against `target`
/// [B, 1, T], with weights `|tau_i - 1{target - current_i < 0}|`, `tau_i = (i + 0.5) / Q`
/// (sb3-contrib's `quantile_huber_loss(..., sum_over_quantiles=False)`). The target is a
/// constant. Value and gradient are computed in closed form (one fused pass on CPU) and
/// attached to `current` as `value + sum((current - current.detach()) * grad)`, which has that
/// value and that gradient.
pub fn quantile_huber_loss(current: &Tensor, target: &Tensor) -> Tensor {
    let (value, grad) = tch::no_grad(|| {
        quantile_huber_cpu(current, target)
            .unwrap_or_else(|| quantile_huber_tensors(current, target))
    });
    value + ((current - current.detach()) * grad).sum(Kind::Float)
}

/// Loss and d loss / d current with tensor ops (any device).
fn quantile_huber_tensors(current: &Tensor, target: &Tensor) -> (Tensor, Tensor) {
    let n_quantiles = current.size()[2];
    let tau =
        (Tensor::arange(n_quantiles, (Kind::Float, current.device())) + 0.5) / n_quantiles as f64;
    let delta = target.unsqueeze(-2) - current.unsqueeze(-1);
    let abs_delta = delta.abs();
    let huber = (&abs_delta - 0.5).where_self(&abs_delta.gt(1.0), &(delta.square() * 0.5));
    let weight = (tau.view([1, 1, -1, 1]) - delta.lt(0.0).to_kind(Kind::Float)).abs();
    let n = delta.numel() as f64;
    let value = (&weight * huber).mean(Kind::Float);
    let grad = -(weight * delta.clamp(-1.0, 1.0)).sum_dim_intlist(-1, false, Kind::Float) / n;
    (value, grad)
}

/// The same in one pass over contiguous f32 CPU tensors; `None` for other tensors.
fn quantile_huber_cpu(current: &Tensor, target: &Tensor) -> Option<(Tensor, Tensor)> {
    let ok = |t: &Tensor| t.device() == Device::Cpu && t.kind() == Kind::Float;
    if !ok(current) || !ok(target) {
        return None;
    }
    let cur = Vec::<f32>::try_from(&current.detach().contiguous().view([-1])).ok()?;
    let tgt = Vec::<f32>::try_from(&target.contiguous().view([-1])).ok()?;
    let [b, c, q] = current.size()[..] else {
        return None;
    };
    let (b, c, q) = (b as usize, c as usize, q as usize);
    let t = tgt.len() / b;
    let inv_n = 1.0 / (b * c * q * t) as f64;
    let tau: Vec<f32> = (0..c * q)
        .map(|k| ((k % q) as f32 + 0.5) / q as f32)
        .collect();
    let mut grad = vec![0f32; cur.len()];
    let mut total = 0f64;
    let (mut loss, mut g) = (vec![0f32; c * q], vec![0f32; c * q]);
    for bi in 0..b {
        let rows = bi * c * q..(bi + 1) * c * q;
        huber_row(
            nets::simd::Isa::best(),
            &cur[rows.clone()],
            &tgt[bi * t..(bi + 1) * t],
            &tau,
            &mut loss,
            &mut g,
        );
        for (k, idx) in rows.enumerate() {
            total += loss[k] as f64;
            grad[idx] = (-(g[k] as f64) * inv_n) as f32;
        }
    }
    let value = Tensor::from_slice(&[(total * inv_n) as f32]).squeeze();
    Some((
        value,
        Tensor::from_slice(&grad).view([b as i64, c as i64, q as i64]),
    ))
}

nets::simd::kernel! {
    /// One batch row: for each current atom `x[k]`, the sums over all targets of the weighted
    /// Huber loss and of its weighted clamped residual. The loop over atoms is innermost, so it runs
    /// on vector lanes (compiled for each vector unit, see [`nets::simd`]) while each atom still sums its
    /// targets in order: the same values bit for bit as a scalar loop.
    fn huber_row(x: &[f32], targets: &[f32], tau: &[f32], loss: &mut [f32], g: &mut [f32]) {
        loss.fill(0.0);
        g.fill(0.0);
        for &y in targets {
            for (((&x, &tau), l), g) in x.iter().zip(tau).zip(loss.iter_mut()).zip(g.iter_mut()) {
                let delta = y - x;
                let w = if delta < 0.0 { 1.0 - tau } else { tau };
                let a = delta.abs();
                *l += w * if a > 1.0 {
                    a - 0.5
                } else {
                    0.5 * delta * delta
                };
                *g += w * delta.clamp(-1.0, 1.0);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::approx::{assert_close, assert_tensors_close};
    use nets::simd::Isa;

    #[test]
    fn truncation_keeps_the_lowest_pooled_atoms() {
        // Two critics x 3 quantiles; pooled sorted: [-1, 0, 2, 3, 5, 9]; keep 4.
        let atoms = Tensor::from_slice(&[3.0f32, 9.0, 0.0, 5.0, -1.0, 2.0]).view([1, 2, 3]);
        let kept = truncated_target_atoms(&atoms, 4);
        assert_eq!(
            Vec::<f32>::try_from(&kept.flatten(0, 1)).unwrap(),
            vec![-1.0, 0.0, 2.0, 3.0]
        );
    }

    #[test]
    fn quantile_huber_loss_on_hand_computed_values() {
        // One critic, two quantiles (tau = 0.25, 0.75) at [0, 2]; target atoms [0.5, 3].
        let current = Tensor::from_slice(&[0.0f32, 2.0]).view([1, 1, 2]);
        let target = Tensor::from_slice(&[0.5f32, 3.0]).view([1, 1, 2]);
        // deltas (target - current): q0: [0.5, 3], q1: [-1.5, 1].
        // huber: 0.125, 2.5, 1.0, 0.5; weights: 0.25, 0.25, |0.75-1| = 0.25, 0.75.
        let expected = (0.25 * 0.125 + 0.25 * 2.5 + 0.25 * 1.0 + 0.75 * 0.5) / 4.0;
        let loss = quantile_huber_loss(&current, &target).double_value(&[]);
        assert_close(&[loss as f32], &[expected as f32], 4.0, "loss");
    }

    #[test]
    fn quantile_huber_gradient_points_towards_targets() {
        let current =
            Tensor::zeros([1, 1, 1], (Kind::Float, tch::Device::Cpu)).set_requires_grad(true);
        let target = Tensor::from_slice(&[0.25f32]).view([1, 1, 1]);
        quantile_huber_loss(&current, &target).backward();
        // d/dc of 0.5 * 0.5 * (0.25 - c)^2 at 0 = -0.125.
        assert_close(
            &[current.grad().double_value(&[0, 0, 0]) as f32],
            &[-0.125],
            4.0,
            "grad",
        );
    }

    #[test]
    fn fused_cpu_loss_matches_tensor_ops_and_autograd() {
        tch::manual_seed(0);
        let mut current =
            (Tensor::randn([3, 2, 5], (Kind::Float, Device::Cpu)) * 2.0).set_requires_grad(true);
        let target = Tensor::randn([3, 1, 7], (Kind::Float, Device::Cpu)) * 2.0;
        let (v_cpu, g_cpu) = quantile_huber_cpu(&current, &target).unwrap();
        let (v_t, g_t) = tch::no_grad(|| quantile_huber_tensors(&current, &target));
        assert_tensors_close(&v_cpu, &v_t, 16.0, "loss");
        assert_tensors_close(&g_cpu, &g_t, 16.0, "gradient");
        // Plain autograd through sb3-contrib's formula gives the same gradient.
        let tau = ((Tensor::arange(5, (Kind::Float, Device::Cpu)) + 0.5) / 5.0).view([1, 1, -1, 1]);
        let delta = target.unsqueeze(-2) - current.unsqueeze(-1);
        let a = delta.abs();
        let huber = (&a - 0.5).where_self(&a.gt(1.0), &(delta.square() * 0.5));
        let loss =
            ((tau - delta.detach().lt(0.0).to_kind(Kind::Float)).abs() * huber).mean(Kind::Float);
        loss.backward();
        let reference = current.grad().copy();
        current.zero_grad();
        let ours = quantile_huber_loss(&current, &target);
        assert_tensors_close(&ours, &loss, 16.0, "loss against autograd");
        ours.backward();
        assert_tensors_close(
            &current.grad(),
            &reference,
            16.0,
            "gradient against autograd",
        );
    }

    /// Each vector unit this processor runs gives the plain row's bits.
    #[test]
    fn every_supported_vector_unit_gives_the_plain_huber_row() {
        let x: Vec<f32> = (0..75).map(|i| (i as f32 * 0.61).sin() * 2.0).collect();
        let targets: Vec<f32> = (0..46).map(|i| (i as f32 * 0.23).cos() * 3.0).collect();
        let tau: Vec<f32> = (0..75).map(|k| ((k % 25) as f32 + 0.5) / 25.0).collect();
        let run = |isa| {
            let (mut loss, mut g) = (vec![0f32; 75], vec![0f32; 75]);
            huber_row(isa, &x, &targets, &tau, &mut loss, &mut g);
            [loss, g].map(|x| x.iter().map(|v| v.to_bits()).collect::<Vec<_>>())
        };
        let plain = run(Isa::Baseline);
        let units = Isa::coverage("tqc huber row");
        for &isa in &units.covered {
            assert_eq!(run(isa), plain, "{isa:?} ({units})");
        }
    }

    /// The BC term on hand-computed values: two demonstrations, one rejected by the Q-filter,
    /// and one non-demonstration that never counts.
    #[test]
    fn q_filtered_bc_on_hand_computed_values() {
        let t = |v: &[f32], cols: i64| Tensor::from_slice(v).view([-1, cols]);
        let batch = Batch {
            obs: nets::extractor::ObsBatch::flat(Tensor::zeros([3, 1], (Kind::Float, Device::Cpu))),
            actions: t(&[1.0, 0.0, 0.0, 1.0, 0.5, 0.5], 2),
            rewards: t(&[0.0; 3], 1),
            terminated: t(&[0.0; 3], 1),
            demo: t(&[1.0, 1.0, 0.0], 1),
            next_obs: nets::extractor::ObsBatch::flat(Tensor::zeros(
                [3, 1],
                (Kind::Float, Device::Cpu),
            )),
        };
        let mean_action = t(&[0.0, 0.0, 0.0, 0.0, 0.0, 0.0], 2);
        // Demo 0: Q 2 > 1, kept, ||(0,0)-(1,0)||^2 = 1; demo 1: Q 0 < 1, filtered; row 2: no demo.
        let (q_demo, q_pi) = (t(&[2.0, 0.0, 9.0], 1), t(&[1.0, 1.0, 1.0], 1));
        let (bc, kept) = q_filtered_bc(&mean_action, &batch.actions, &batch.demo, &q_demo, &q_pi);
        assert_eq!((bc.double_value(&[]), kept.double_value(&[])), (0.5, 0.5));
    }
}
