//! Truncated Quantile Critics (Kuznetsov et al. 2020), step for step as sb3-contrib's
//! `TQC.train()`: entropy coefficient, truncated targets, critic step, actor step on the
//! freshly updated critics, Polyak update.

use tch::{Kind, Tensor};

use crate::agent::{Agent, StepStats};
use crate::batch::Batch;

pub fn update(agent: &mut Agent, batch: &Batch) -> StepStats {
    let n_critics = agent.cfg.n_critics;
    let n_quantiles = agent.cfg.tqc.n_quantiles;
    let n_target = n_critics * (n_quantiles - agent.cfg.tqc.top_quantiles_to_drop_per_net);

    // 1. Actions and log-probs of the current policy at s (kept for the actor loss).
    let (features, actions_pi, log_prob) = agent.sample_policy(&batch.obs);

    // 2. Entropy coefficient, read before its update.
    let (ent_coef, ent_coef_loss) = agent.entropy_step(&log_prob);

    // 3. Targets from the target critics at (s', a' ~ pi(s')).
    let target = tch::no_grad(|| {
        let (_, next_actions, next_log_prob) = agent.sample_policy(&batch.next_obs);
        let next_features = agent.critic_target.features(&batch.next_obs, &Tensor::new());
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

    // 5. Actor step on the mean of all atoms of the updated critics (no truncation).
    let critic_features = tch::no_grad(|| agent.critic.features(&batch.obs, &features));
    let actor_loss = agent.actor_step(|a| {
        let qf_pi = a.critic.forward(&critic_features, &actions_pi).mean_dim(2, false, Kind::Float).mean_dim(
            1,
            true,
            Kind::Float,
        );
        (&ent_coef * &log_prob - qf_pi).mean(Kind::Float)
    });

    // 6. Target update.
    if agent.n_updates % agent.cfg.target_update_interval as u64 == 0 {
        agent.polyak_critics();
    }
    agent.n_updates += 1;
    StepStats { critic_loss: critic_loss.detach(), actor_loss: Some(actor_loss), ent_coef: Some(ent_coef), ent_coef_loss }
}

/// Pools the target atoms [B, n_critics, n_quantiles] into [B, n_critics * n_quantiles], sorts
/// them ascending and keeps the lowest `n_target`.
pub fn truncated_target_atoms(atoms: &Tensor, n_target: i64) -> Tensor {
    let b = atoms.size()[0];
    let (sorted, _) = atoms.reshape([b, -1]).sort(1, false);
    sorted.narrow(1, 0, n_target)
}

/// Quantile Huber loss (kappa = 1), mean over all axes: `current` [B, C, Q] against `target`
/// [B, 1, T], with weights `|tau_i - 1{target - current_i < 0}|`, `tau_i = (i + 0.5) / Q`.
pub fn quantile_huber_loss(current: &Tensor, target: &Tensor) -> Tensor {
    let n_quantiles = current.size()[2];
    let opts = (Kind::Float, current.device());
    let tau = (Tensor::arange(n_quantiles, opts) + 0.5) / n_quantiles as f64;
    let tau = tau.view([1, 1, -1, 1]);
    let delta = target.unsqueeze(-2) - current.unsqueeze(-1);
    let abs_delta = delta.abs();
    let huber = (&abs_delta - 0.5).where_self(&abs_delta.gt(1.0), &(delta.square() * 0.5));
    let weight = (tau - delta.detach().lt(0.0).to_kind(Kind::Float)).abs();
    (weight * huber).mean(Kind::Float)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn truncation_keeps_the_lowest_pooled_atoms() {
        // Two critics x 3 quantiles; pooled sorted: [-1, 0, 2, 3, 5, 9]; keep 4.
        let atoms = Tensor::from_slice(&[3.0f32, 9.0, 0.0, 5.0, -1.0, 2.0]).view([1, 2, 3]);
        let kept = truncated_target_atoms(&atoms, 4);
        assert_eq!(Vec::<f32>::try_from(&kept.flatten(0, 1)).unwrap(), vec![-1.0, 0.0, 2.0, 3.0]);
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
        assert!((loss - expected).abs() < 1e-7, "{loss} vs {expected}");
    }

    #[test]
    fn quantile_huber_gradient_points_towards_targets() {
        let current = Tensor::zeros([1, 1, 1], (Kind::Float, tch::Device::Cpu)).set_requires_grad(true);
        let target = Tensor::from_slice(&[0.25f32]).view([1, 1, 1]);
        quantile_huber_loss(&current, &target).backward();
        // d/dc of 0.5 * 0.5 * (0.25 - c)^2 at 0 = -0.125.
        assert!((current.grad().double_value(&[0, 0, 0]) + 0.125).abs() < 1e-7);
    }
}
