//! Soft Actor-Critic, step for step as SB3's `SAC.train()` (clipped double-Q targets,
//! `0.5 * sum` of the critics' MSE, actor loss on the minimum of the updated critics).

use tch::{Kind, Tensor};

use crate::agent::{Agent, StepStats};
use crate::batch::Batch;

pub fn update(agent: &mut Agent, batch: &Batch) -> StepStats {
    let (features, actions_pi, log_prob) = agent.sample_policy(&batch.obs);
    let diagnostics = agent.policy_diagnostics(&features, &actions_pi, &log_prob);
    let (ent_coef, ent_coef_loss) = agent.entropy_step(&log_prob);

    let target = tch::no_grad(|| {
        let (_, next_actions, next_log_prob) = agent.sample_policy(&batch.next_obs);
        let next_features = agent
            .critic_target
            .features(&batch.next_obs, &Tensor::new());
        let next_q = agent
            .critic_target
            .forward(&next_features, &next_actions)
            .squeeze_dim(2);
        let (min_q, _) = next_q.min_dim(1, true);
        let soft = min_q - &ent_coef * next_log_prob;
        &batch.rewards + (1.0f64 - &batch.terminated) * agent.cfg.gamma * soft
    });

    let critic_features = agent.critic.features(&batch.obs, &features);
    let current = agent
        .critic
        .forward(&critic_features, &batch.actions)
        .squeeze_dim(2);
    let critic_loss = mse_per_critic(&current, &target) * 0.5;
    agent.critic_step(&critic_loss);

    let critic_features = tch::no_grad(|| agent.critic.features(&batch.obs, &features));
    let actor_loss = agent.actor_step(Some(&features), |a| {
        let q_pi = a
            .critic
            .forward(&critic_features, &actions_pi)
            .squeeze_dim(2);
        let (min_q_pi, _) = q_pi.min_dim(1, true);
        (&ent_coef * &log_prob - min_q_pi).mean(Kind::Float)
    });

    let mut stats = agent.finish_entropy_step(critic_loss, actor_loss, ent_coef, ent_coef_loss);
    stats.diagnostics = diagnostics;
    stats
}

/// `sum_i mse(current[:, i], target)` for `current` [B, n_critics] and `target` [B, 1].
pub fn mse_per_critic(current: &Tensor, target: &Tensor) -> Tensor {
    (current - target)
        .square()
        .mean_dim(0, false, Kind::Float)
        .sum(Kind::Float)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn mse_is_summed_over_critics() {
        let current = Tensor::from_slice(&[1.0f32, 2.0, 3.0, 5.0]).view([2, 2]);
        let target = Tensor::from_slice(&[0.0f32, 1.0]).view([2, 1]);
        // critic 0: ((1-0)^2 + (3-1)^2)/2 = 2.5; critic 1: ((2-0)^2 + (5-1)^2)/2 = 10.
        assert!((mse_per_critic(&current, &target).double_value(&[]) - 12.5).abs() < 1e-6);
    }
}
