//! What the learner reports: the training status it sends to the replay service (read by
//! `lunar-grasp status`), and the SB3-named metrics it logs (`rollout/*`, `train/*`,
//! `time/*`, and the evaluator's `eval/*`).

use std::collections::BTreeSet;

use anyhow::Result;
use proto::v1 as pb;
use transport::grpc::GrpcStatusClient;
use types::config::train::TrainConfig;

use crate::metrics::MetricsLogger;
use crate::round::TrainStats;

/// Running means of the `train/*` values between two metric dumps.
#[derive(Default)]
pub struct Window {
    sum: TrainStats,
    rounds: u32,
}

impl Window {
    pub fn add(&mut self, s: &TrainStats) {
        self.sum.actor_loss += s.actor_loss;
        self.sum.critic_loss += s.critic_loss;
        self.sum.ent_coef += s.ent_coef;
        self.sum.ent_coef_loss += s.ent_coef_loss;
        self.sum.learning_rate = s.learning_rate;
        self.sum.n_updates = s.n_updates;
        for &(name, v) in &s.diagnostics {
            match self.sum.diagnostics.iter_mut().find(|d| d.0 == name) {
                Some(d) => d.1 += v,
                None => self.sum.diagnostics.push((name, v)),
            }
        }
        self.rounds += 1;
    }

    pub fn mean(&self) -> TrainStats {
        let n = self.rounds.max(1) as f64;
        TrainStats {
            actor_loss: self.sum.actor_loss / n,
            critic_loss: self.sum.critic_loss / n,
            ent_coef: self.sum.ent_coef / n,
            ent_coef_loss: self.sum.ent_coef_loss / n,
            learning_rate: self.sum.learning_rate,
            n_updates: self.sum.n_updates,
            diagnostics: (self.sum.diagnostics.iter())
                .map(|&(name, v)| (name, v / n))
                .collect(),
        }
    }
}

pub fn status_message(
    cfg: &TrainConfig,
    stats: &pb::ReplayStats,
    latest: &TrainStats,
    version: u64,
    rates: (f64, f64),
) -> pb::TrainingStatus {
    let ep = stats.episodes.unwrap_or_default();
    pb::TrainingStatus {
        run_id: cfg.run.run_id.clone(),
        global_env_steps: stats.total_inserted,
        gradient_steps: latest.n_updates,
        episodes: ep.episodes,
        env_steps_per_sec: rates.0,
        gradient_steps_per_sec: rates.1,
        replay_size: stats.size,
        replay_insert_rate: stats.insert_rate,
        replay_sample_rate: stats.sample_rate,
        rate_limiter: stats.rate_limiter,
        success_rate: ep.success_rate,
        mean_reward: ep.ep_rew_mean,
        mean_ep_length: ep.ep_len_mean,
        stage_rates: ep.stage_rates,
        losses: Some(pb::Losses {
            actor_loss: latest.actor_loss,
            critic_loss: latest.critic_loss,
            ent_coef: latest.ent_coef,
            ent_coef_loss: latest.ent_coef_loss,
            learning_rate: latest.learning_rate,
        }),
        policy_version: version,
        actors: stats
            .actors
            .iter()
            .map(|a| pb::ActorRow {
                actor_id: a.actor_id,
                host: a.host.clone(),
                steps: a.inserted,
                episodes: a.episodes,
                last_seen_unix_ms: a.last_seen_unix_ms,
                policy_version: a.last_policy_version,
                alive: a.alive,
            })
            .collect(),
        live_actors: stats.actors.iter().filter(|a| a.alive).count() as u32,
        evaluations: Vec::new(),
        updated_unix_ms: types::clock::unix_ms(),
    }
}

const ROLLOUT_STAGES: [&str; 4] = [
    "rollout/reach_rate",
    "rollout/touch_rate",
    "rollout/grasp_rate",
    "rollout/lift_rate",
];
const EVAL_STAGES: [&str; 4] = [
    "eval/reach_rate",
    "eval/touch_rate",
    "eval/grasp_rate",
    "eval/lift_rate",
];

/// Records the four per-stage rates under `names` (reach, touch, grasp, lift).
fn record_stages(
    log: &mut MetricsLogger,
    names: [&'static str; 4],
    rates: &Option<pb::StageRates>,
) {
    if let Some(r) = rates {
        for (name, value) in names.into_iter().zip([r.reach, r.touch, r.grasp, r.lift]) {
            log.record(name, value);
        }
    }
}

pub fn log_metrics(
    log: &mut MetricsLogger,
    stats: &pb::ReplayStats,
    train: &TrainStats,
    fps: f64,
) -> Result<()> {
    if let Some(ep) = &stats.episodes {
        if ep.episodes > 0 {
            log.record("rollout/ep_rew_mean", ep.ep_rew_mean);
            log.record("rollout/ep_len_mean", ep.ep_len_mean);
            log.record("rollout/success_rate", ep.success_rate);
            record_stages(log, ROLLOUT_STAGES, &ep.stage_rates);
        }
        log.record("time/episodes", ep.episodes as f64);
    }
    log.record("time/fps", fps);
    log.record("time/total_timesteps", stats.total_inserted as f64);
    if train.n_updates > 0 {
        log.record("train/actor_loss", train.actor_loss);
        log.record("train/critic_loss", train.critic_loss);
        log.record("train/ent_coef", train.ent_coef);
        log.record("train/ent_coef_loss", train.ent_coef_loss);
        log.record("train/learning_rate", train.learning_rate);
        log.record("train/n_updates", train.n_updates as f64);
        for &(name, v) in &train.diagnostics {
            log.record(name, v);
        }
    }
    log.dump(stats.total_inserted)
}

/// Logs the evaluator's results (`eval/*`) that are new since the last call.
pub fn log_evaluations(
    log: &mut MetricsLogger,
    status: &mut GrpcStatusClient,
    logged: &mut BTreeSet<u64>,
) -> Result<()> {
    let Ok(s) = status.get() else { return Ok(()) };
    for e in &s.evaluations {
        if logged.contains(&e.at_timesteps) {
            continue;
        }
        log.record("eval/mean_reward", e.mean_reward);
        log.record("eval/mean_ep_length", e.mean_ep_length);
        log.record("eval/success_rate", e.success_rate);
        record_stages(log, EVAL_STAGES, &e.stage_rates);
        log.dump(e.at_timesteps)?;
        logged.insert(e.at_timesteps);
        tracing::info!(
            at = e.at_timesteps,
            success_rate = e.success_rate,
            mean_reward = e.mean_reward,
            "evaluation logged"
        );
    }
    Ok(())
}
