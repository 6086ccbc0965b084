//! `learner bench`: TQC gradient steps per second on a flat observation (the thesis'
//! network sizes), the figure compared with sb3-contrib.

use std::sync::Arc;
use std::time::Instant;

use anyhow::Result;
use nets::policy::ExtractorSpec;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::Serialize;
use tch::Device;
use types::config::learner::{LearnerConfig, LrSchedule};
use types::obs::{Frame, Observation, Transition, Visual, ACTION_DIM};

use crate::agent::Agent;
use crate::buffer::ReplayBuffer;

pub const FLAT_OBS_DIM: usize = 520;

#[derive(Clone, Debug, Serialize)]
pub struct FlatBench {
    pub flat_steps_per_sec: f64,
    pub flat_ms_per_step: f64,
    pub flat_steps_timed: usize,
}

/// Random transitions with a flat `dim`-wide observation and 5 actions.
pub fn random_transitions(n: usize, dim: usize, seed: u64) -> Vec<Transition> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let frame = |rng: &mut ChaCha8Rng| {
        let vector = (0..dim).map(|_| rng.random_range(-1.0f32..1.0)).collect();
        Observation::after_reset(
            Arc::new(Frame {
                visual: Visual::None,
                vector,
            }),
            1,
        )
    };
    (0..n)
        .map(|i| {
            let mut action = [0.0f32; ACTION_DIM];
            action
                .iter_mut()
                .for_each(|a| *a = rng.random_range(-1.0..1.0));
            Transition {
                actor_id: 0,
                episode_id: i as u64 / 100,
                step: (i % 100) as u32,
                policy_version: 0,
                obs: frame(&mut rng),
                action,
                reward: rng.random_range(-1.0..1.0),
                terminated: rng.random_bool(0.01),
                truncated: false,
                next_obs: frame(&mut rng),
                stages: Default::default(),
            }
        })
        .collect()
}

/// Times `steps` TQC gradient steps (after 10 warm-up steps) with Table 5.1's sizes:
/// batch 64, [512, 512], 2 critics x 25 quantiles, drop 3; 520-dim flat observation.
pub fn flat(steps: usize, device: Device) -> Result<FlatBench> {
    let cfg = LearnerConfig {
        lr_schedule: LrSchedule::Constant,
        ..LearnerConfig::default()
    };
    let mut agent = Agent::new(
        cfg,
        ExtractorSpec::flat(FLAT_OBS_DIM as i64),
        ACTION_DIM as i64,
        device,
    )?;
    let mut buffer = ReplayBuffer::new(4096, 0);
    random_transitions(4096, FLAT_OBS_DIM, 1)
        .into_iter()
        .for_each(|t| buffer.push(t));
    agent.train(&mut buffer, 10, 0)?;
    let start = Instant::now();
    let stats = agent.train(&mut buffer, steps, 0)?;
    let secs = start.elapsed().as_secs_f64();
    anyhow::ensure!(stats.critic_loss.is_finite(), "benchmark diverged");
    Ok(FlatBench {
        flat_steps_per_sec: steps as f64 / secs,
        flat_ms_per_step: 1e3 * secs / steps as f64,
        flat_steps_timed: steps,
    })
}
