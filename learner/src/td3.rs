//! TD3 (Fujimoto et al. 2018), step for step as SB3's `TD3.train()`: smoothed targets from the
//! target actor, clipped double-Q, and every `policy_delay` steps the actor step on the first
//! critic followed by the Polyak updates of critics and actor.

use tch::Kind;

use crate::agent::{Agent, StepStats};
use crate::batch::Batch;
use crate::sac::mse_per_critic;

pub fn update(agent: &mut Agent, batch: &Batch) -> StepStats {
    agent.n_updates += 1;
    let cfg = agent.cfg.td3.clone();
    let target = tch::no_grad(|| {
        let (_, actor_target) = agent
            .actor_target
            .as_ref()
            .expect("TD3 agent has an actor target");
        let b = batch.len();
        let noise =
            agent.noise.normal([b, agent.action_dim()], agent.device) * cfg.target_policy_noise;
        let noise = noise.clamp(-cfg.target_noise_clip, cfg.target_noise_clip);
        let next_actions = (actor_target.deterministic(&actor_target.features(&batch.next_obs))
            + noise)
            .clamp(-1.0, 1.0);
        let next_features = agent
            .critic_target
            .features(&batch.next_obs, &tch::Tensor::new());
        let next_q = agent
            .critic_target
            .forward(&next_features, &next_actions)
            .squeeze_dim(2);
        let (min_q, _) = next_q.min_dim(1, true);
        &batch.rewards + (1.0f64 - &batch.terminated) * agent.cfg.gamma * min_q
    });

    let features = tch::no_grad(|| agent.actor.features(&batch.obs));
    let critic_features = agent.critic.features(&batch.obs, &features);
    let current = agent
        .critic
        .forward(&critic_features, &batch.actions)
        .squeeze_dim(2);
    let critic_loss = mse_per_critic(&current, &target);
    agent.critic_step(&critic_loss);

    let mut actor_loss = None;
    #[allow(clippy::manual_is_multiple_of)] // is_multiple_of needs Rust 1.87 (MSRV 1.86)
    if agent.n_updates % cfg.policy_delay as u64 == 0 {
        let loss = agent.actor_step(None, |a| {
            let features = a.actor.features(&batch.obs);
            let critic_features = tch::no_grad(|| a.critic.features(&batch.obs, &features));
            let actions = a.actor.deterministic(&features);
            -a.critic
                .forward_first(&critic_features, &actions)
                .mean(Kind::Float)
        });
        actor_loss = Some(loss);
        agent.polyak_critics();
        agent.polyak_actor();
    }
    StepStats {
        critic_loss: critic_loss.detach(),
        actor_loss,
        ent_coef: None,
        ent_coef_loss: None,
        diagnostics: Vec::new(),
    }
}
