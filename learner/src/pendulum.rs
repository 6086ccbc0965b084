//! Gymnasium's Pendulum-v1 in Rust and an SB3-style training loop on it: the algorithms
//! validated apart from grasping, with rl-baselines3-zoo's hyperparameters.

use std::f64::consts::PI;
use std::sync::Arc;
use std::time::Instant;

use anyhow::Result;
use nets::extractor::ObsBatch;
use nets::policy::ExtractorSpec;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::Serialize;
use tch::{Device, Tensor};
use tracing::info;
use types::config::learner::{Algo, LearnerConfig, LrSchedule, TrainFreqUnit};
use types::obs::{Frame, Observation, Transition, Visual, ACTION_DIM};

use crate::agent::Agent;
use crate::batch::NoiseRng;
use crate::buffer::ReplayBuffer;
use crate::round::TrainStats;

pub const MAX_SPEED: f64 = 8.0;
pub const MAX_TORQUE: f64 = 2.0;
pub const DT: f64 = 0.05;
pub const G: f64 = 10.0;
pub const MASS: f64 = 1.0;
pub const LENGTH: f64 = 1.0;
pub const MAX_EPISODE_STEPS: u32 = 200;

/// Pendulum-v1 with its 200-step time limit.
pub struct Pendulum {
    theta: f64,
    theta_dot: f64,
    steps: u32,
    rng: ChaCha8Rng,
}

/// One step's outcome. Pendulum never terminates; it truncates at 200 steps.
pub struct StepResult {
    pub obs: [f32; 3],
    pub reward: f64,
    pub truncated: bool,
}

impl Pendulum {
    pub fn new(seed: u64) -> Self {
        Self {
            theta: 0.0,
            theta_dot: 0.0,
            steps: 0,
            rng: ChaCha8Rng::seed_from_u64(seed),
        }
    }

    /// Uniform initial state in [-pi, pi] x [-1, 1].
    pub fn reset(&mut self) -> [f32; 3] {
        self.theta = self.rng.random_range(-PI..=PI);
        self.theta_dot = self.rng.random_range(-1.0..=1.0);
        self.steps = 0;
        self.obs()
    }

    pub fn obs(&self) -> [f32; 3] {
        [
            self.theta.cos() as f32,
            self.theta.sin() as f32,
            self.theta_dot as f32,
        ]
    }

    /// Applies `torque` (clipped to ±2 N m).
    pub fn step(&mut self, torque: f64) -> StepResult {
        let u = torque.clamp(-MAX_TORQUE, MAX_TORQUE);
        let (th, thdot) = (self.theta, self.theta_dot);
        let cost = angle_normalize(th).powi(2) + 0.1 * thdot * thdot + 0.001 * u * u;
        let new_thdot =
            thdot + (3.0 * G / (2.0 * LENGTH) * th.sin() + 3.0 / (MASS * LENGTH * LENGTH) * u) * DT;
        let new_thdot = new_thdot.clamp(-MAX_SPEED, MAX_SPEED);
        self.theta = th + new_thdot * DT;
        self.theta_dot = new_thdot;
        self.steps += 1;
        StepResult {
            obs: self.obs(),
            reward: -cost,
            truncated: self.steps >= MAX_EPISODE_STEPS,
        }
    }
}

/// Python's `((x + pi) % (2 pi)) - pi` (floored modulo).
pub fn angle_normalize(x: f64) -> f64 {
    (x + PI).rem_euclid(2.0 * PI) - PI
}

/// rl-baselines3-zoo's Pendulum-v1 hyperparameters on top of the SB3 / sb3-contrib defaults.
pub fn zoo_config(algo: Algo, seed: u64, total_timesteps: u64) -> LearnerConfig {
    let base = LearnerConfig {
        algo,
        seed,
        learning_rate: 1e-3,
        lr_schedule: LrSchedule::Constant,
        total_timesteps,
        batch_size: 256,
        buffer_size: 1_000_000,
        learning_starts: 100,
        train_freq: 1,
        train_freq_unit: TrainFreqUnit::Step,
        gradient_steps: 1,
        gamma: 0.99,
        tau: 0.005,
        target_update_interval: 1,
        net_arch: vec![256, 256],
        action_noise_std: 0.0,
        // The rest (2 critics, automatic entropy coefficient from 1.0, Adam's eps) are SB3's
        // defaults, which the run's defaults already are.
        ..LearnerConfig::default()
    };
    match algo {
        Algo::Tqc => LearnerConfig {
            tqc: types::config::learner::TqcConfig {
                n_quantiles: 25,
                top_quantiles_to_drop_per_net: 2,
            },
            ..base
        },
        Algo::Sac => base,
        // td3.yml: gamma 0.98, buffer 200k, learning_starts 10k, normal noise 0.1, [400, 300].
        Algo::Td3 => LearnerConfig {
            gamma: 0.98,
            buffer_size: 200_000,
            learning_starts: 10_000,
            action_noise_std: 0.1,
            net_arch: vec![400, 300],
            ..base
        },
    }
}

#[derive(Clone, Debug, Serialize)]
pub struct PendulumReport {
    pub algo: String,
    pub seed: u64,
    pub steps: u64,
    pub mean_return: f64,
    pub std_return: f64,
    pub eval_returns: Vec<f64>,
    pub train_seconds: f64,
    pub wall_seconds: f64,
    pub last_train: TrainStats,
}

fn obs_of(o: [f32; 3]) -> Observation {
    Observation::after_reset(
        Arc::new(Frame {
            visual: Visual::None,
            vector: o.to_vec(),
        }),
        1,
    )
}

fn single(o: &[f32; 3], device: Device) -> ObsBatch {
    ObsBatch::flat(Tensor::from_slice(o).view([1, 3]).to_device(device))
}

/// Trains like SB3's `learn()` (uniform random actions before `learning_starts`, then policy
/// samples plus optional Gaussian noise; a training round after every step once past
/// `learning_starts`), then evaluates 10 deterministic episodes.
pub fn train_and_evaluate(cfg: LearnerConfig, device: Device) -> Result<PendulumReport> {
    let start = Instant::now();
    let mut agent = Agent::new(cfg.clone(), ExtractorSpec::flat(3), 1, device)?;
    let mut buffer = ReplayBuffer::new(cfg.buffer_size, cfg.seed.wrapping_add(1));
    let mut env = Pendulum::new(cfg.seed);
    let mut rng = ChaCha8Rng::seed_from_u64(cfg.seed.wrapping_add(2));
    let mut explore = NoiseRng::new(cfg.seed.wrapping_add(3));
    let mut obs = env.reset();
    let (mut episodes, mut episode_return, mut last_train) = (0u64, 0.0, TrainStats::default());
    let mut train_seconds = 0.0;
    for t in 1..=cfg.total_timesteps {
        let action = if t <= cfg.learning_starts {
            rng.random_range(-1.0f32..=1.0)
        } else {
            let noise = explore.normal([1, 1], device);
            let mut a = agent
                .act(&single(&obs, device), Some(&noise))
                .double_value(&[0, 0]) as f32;
            if cfg.action_noise_std > 0.0 {
                let n: f32 =
                    rand_distr::Distribution::sample(&rand_distr::StandardNormal, &mut rng);
                a = (a + n * cfg.action_noise_std as f32).clamp(-1.0, 1.0);
            }
            a
        };
        let r = env.step(MAX_TORQUE * action as f64);
        episode_return += r.reward;
        let mut stored = [0.0f32; ACTION_DIM];
        stored[0] = action;
        buffer.push(Transition {
            actor_id: 0,
            episode_id: episodes,
            step: 0,
            policy_version: 0,
            obs: obs_of(obs),
            action: stored,
            reward: r.reward as f32,
            terminated: false,
            truncated: r.truncated,
            next_obs: obs_of(r.obs),
            stages: Default::default(),
        });
        obs = r.obs;
        if r.truncated {
            episodes += 1;
            if episodes % 10 == 0 {
                info!(
                    t,
                    episodes,
                    episode_return,
                    ent_coef = last_train.ent_coef,
                    "pendulum"
                );
            }
            episode_return = 0.0;
            obs = env.reset();
        }
        let round_due = match cfg.train_freq_unit {
            TrainFreqUnit::Step => t % cfg.train_freq as u64 == 0,
            TrainFreqUnit::Episode => r.truncated && episodes % cfg.train_freq as u64 == 0,
        };
        if t > cfg.learning_starts && round_due {
            let s = Instant::now();
            last_train = agent.train(&mut buffer, cfg.gradient_steps as usize, t)?;
            train_seconds += s.elapsed().as_secs_f64();
        }
    }
    let eval_returns = evaluate(&agent, cfg.seed.wrapping_add(1000), 10, device);
    let mean = eval_returns.iter().sum::<f64>() / eval_returns.len() as f64;
    let var =
        eval_returns.iter().map(|r| (r - mean).powi(2)).sum::<f64>() / eval_returns.len() as f64;
    Ok(PendulumReport {
        algo: cfg.algo.name().into(),
        seed: cfg.seed,
        steps: cfg.total_timesteps,
        mean_return: mean,
        std_return: var.sqrt(),
        eval_returns,
        train_seconds,
        wall_seconds: start.elapsed().as_secs_f64(),
        last_train,
    })
}

/// Returns of `episodes` deterministic episodes.
pub fn evaluate(agent: &Agent, seed: u64, episodes: usize, device: Device) -> Vec<f64> {
    let mut env = Pendulum::new(seed);
    (0..episodes)
        .map(|_| {
            let mut obs = env.reset();
            let mut total = 0.0;
            loop {
                let a = agent.act(&single(&obs, device), None).double_value(&[0, 0]);
                let r = env.step(MAX_TORQUE * a);
                total += r.reward;
                obs = r.obs;
                if r.truncated {
                    break total;
                }
            }
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn dynamics_match_gymnasium() {
        let mut env = Pendulum::new(0);
        env.reset();
        env.theta = 0.5;
        env.theta_dot = -0.3;
        let r = env.step(5.0); // clipped to 2
        let cost = 0.25 + 0.1 * 0.09 + 0.001 * 4.0;
        assert!((r.reward + cost).abs() < 1e-12);
        let thdot = -0.3 + (15.0 * 0.5f64.sin() + 3.0 * 2.0) * 0.05;
        assert!((env.theta_dot - thdot).abs() < 1e-12);
        assert!((env.theta - (0.5 + thdot * 0.05)).abs() < 1e-12);
        env.theta_dot = 7.9;
        env.step(2.0);
        assert_eq!(env.theta_dot, MAX_SPEED);
        assert!((angle_normalize(3.0 * PI) - (-PI)).abs() < 1e-12);
        assert!((angle_normalize(-0.5) + 0.5).abs() < 1e-12);
    }

    #[test]
    fn truncates_at_200_steps_from_a_bounded_start() {
        let mut env = Pendulum::new(3);
        let o = env.reset();
        assert!(
            o[2].abs() <= 1.0 && ((o[0] as f64).powi(2) + (o[1] as f64).powi(2) - 1.0).abs() < 1e-6
        );
        for i in 1..=MAX_EPISODE_STEPS {
            assert_eq!(env.step(0.0).truncated, i == MAX_EPISODE_STEPS);
        }
    }

    /// TQC learns to swing the pendulum up: from the zoo config with small networks, 5,000
    /// steps take the deterministic policy from about -1,300 (untrained) above -500 (-161
    /// measured; solved is about -150). A sign error in the critic target, a stale next observation or a broken
    /// actor loss leaves it near the untrained return.
    #[test]
    fn tqc_learns_pendulum() {
        let mut cfg = zoo_config(Algo::Tqc, 0, 5_000);
        cfg.net_arch = vec![64, 64];
        cfg.batch_size = 64;
        let untrained = {
            let agent = Agent::new(cfg.clone(), ExtractorSpec::flat(3), 1, Device::Cpu).unwrap();
            let r = evaluate(&agent, 1000, 10, Device::Cpu);
            r.iter().sum::<f64>() / r.len() as f64
        };
        let report = train_and_evaluate(cfg, Device::Cpu).unwrap();
        eprintln!(
            "pendulum TQC: untrained {untrained:.0}, after 5,000 steps {:.0} ({:?})",
            report.mean_return, report.eval_returns
        );
        assert!(untrained < -900.0, "untrained {untrained}");
        assert!(
            report.mean_return > -500.0,
            "TQC did not learn Pendulum: mean return {:.0} after 5,000 steps (untrained {untrained:.0})",
            report.mean_return
        );
    }

    /// A short training run of each algorithm completes, learns something finite, evaluates.
    #[test]
    fn smoke_run_each_algorithm() {
        for algo in [Algo::Tqc, Algo::Sac, Algo::Td3] {
            let mut cfg = zoo_config(algo, 1, 300);
            cfg.learning_starts = 100;
            cfg.batch_size = 32;
            cfg.net_arch = vec![32, 32];
            let report = train_and_evaluate(cfg, Device::Cpu).unwrap();
            assert_eq!(report.eval_returns.len(), 10);
            assert!(report.mean_return.is_finite() && report.mean_return < 0.0);
            assert!(
                report.last_train.critic_loss.is_finite() && report.last_train.n_updates == 200,
                "{algo:?}"
            );
        }
    }
}
