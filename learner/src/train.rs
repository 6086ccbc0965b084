//! `learner train`: the distributed learner. Samples batches from the replay service (which
//! paces it with its rate limiter), runs gradient steps, publishes policy weights every K
//! gradient steps, reports the training status, logs SB3-named metrics, and checkpoints
//! periodically and on SIGTERM; `--resume` continues from the last checkpoint.

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::{Context, Result};
use nets::policy::{ExtractorSpec, Policy};
use proto::v1 as pb;
use tch::Device;
use transport::grpc::{GrpcBatchSource, GrpcReplayAdmin, GrpcStatusClient, GrpcWeightsPublisher};
use transport::shm::{ShmBatchSource, ShmOptions, ShmWeightsPublisher};
use transport::{BatchSource, FanoutPublisher, WeightsPublisher};
use types::config::replay::TransportKind;
use types::config::train::TrainConfig;
use types::obs::{ACTION_DIM, PROPRIO_DIM, STACK};
use types::policy_export::PolicyWeights;

use crate::agent::Agent;
use crate::checkpoint::{self, Progress};
use crate::metrics::MetricsLogger;
use crate::round::TrainStats;
use crate::teacher::Teacher;

/// Longest time between two checks of the stop flag, statistics and status.
const ROUND: Duration = Duration::from_millis(1000);

/// Where the learner keeps its state and logs.
pub struct Paths {
    pub checkpoint: PathBuf,
    pub logs: PathBuf,
}

impl Paths {
    pub fn for_run(cfg: &TrainConfig) -> Self {
        let dir = cfg.run_dir();
        Self {
            checkpoint: dir.join("checkpoints").join("learner"),
            logs: dir.join("tb"),
        }
    }
}

/// The extractor the run's config names. With `env.vision.privileged_critic`, the policy's
/// flat extractor selects each frame's vector without its privileged tail.
pub fn extractor_spec(cfg: &TrainConfig) -> Result<ExtractorSpec> {
    use types::config::extractor::ExtractorKind;
    let vision = &cfg.env.vision;
    let frame = vision.frame_vector_dim() as i64;
    let vector_dim = STACK as i64 * frame;
    Ok(match cfg.extractor.kind {
        ExtractorKind::Flat if vision.privileged_critic => {
            let seen = frame - vision.privileged_dim() as i64;
            ExtractorSpec::flat_columns(&stacked_columns(frame, 0..seen))
        }
        ExtractorKind::Flat => ExtractorSpec::flat(vector_dim),
        _ if vision.privileged_critic => {
            anyhow::bail!("env.vision.privileged_critic needs extractor.kind = \"flat\"")
        }
        _ => ExtractorSpec::configured(&cfg.extractor, vector_dim),
    })
}

/// The teacher of `learner.teacher`, reading each frame's proprioception and privileged tail
/// (the `state` observation's layout).
pub fn teacher(cfg: &TrainConfig, device: Device) -> Result<Option<Teacher>> {
    let Some(file) = &cfg.learner.teacher else {
        return Ok(None);
    };
    let vision = &cfg.env.vision;
    let frame = vision.frame_vector_dim() as i64;
    let privileged = frame - vision.privileged_dim() as i64;
    let columns = stacked_columns(frame, (0..PROPRIO_DIM as i64).chain(privileged..frame));
    Teacher::load(file, &columns, ACTION_DIM as i64, device).map(Some)
}

/// The columns `per_frame` (indices within one frame of `frame` values) of every stacked frame
/// of the observation vector, frame by frame.
fn stacked_columns(frame: i64, per_frame: impl Iterator<Item = i64> + Clone) -> Vec<i64> {
    (0..STACK as i64)
        .flat_map(|f| per_frame.clone().map(move |c| f * frame + c))
        .collect()
}

/// The critics' extractor where it differs from the policy's: the whole vector, privileged
/// tail included (an asymmetric critic, Pinto et al. 2018).
pub fn critic_extractor_spec(cfg: &TrainConfig) -> Option<ExtractorSpec> {
    let vision = &cfg.env.vision;
    vision
        .privileged_critic
        .then(|| ExtractorSpec::flat((STACK * vision.frame_vector_dim()) as i64))
}

struct Endpoints {
    source: Box<dyn BatchSource>,
    publisher: Box<dyn WeightsPublisher>,
    admin: GrpcReplayAdmin,
    status: GrpcStatusClient,
}

/// The replay service's endpoints once it answers; `None` when `stop` is set first.
fn connect(
    cfg: &TrainConfig,
    transport: TransportKind,
    endpoint: &str,
    stop: &Arc<AtomicBool>,
) -> Result<Option<Endpoints>> {
    transport::auth::set_client_defaults(transport::auth::ClientOptions::load(
        &cfg.replay.auth,
        Some(types::config::auth::Role::Learner),
    )?);
    let mut admin = GrpcReplayAdmin::connect(endpoint)?;
    let ready = admin
        .wait_ready_unless(Duration::from_secs(120), &|| stop.load(Ordering::Relaxed))
        .context("waiting for the replay service")?;
    if ready.is_none() {
        return Ok(None);
    }
    let opts = ShmOptions::new(&cfg.run.run_id, cfg.replay.max_actors);
    let (mut source, publisher): (Box<dyn BatchSource>, Box<dyn WeightsPublisher>) = match transport
    {
        TransportKind::Grpc => (
            Box::new({
                let mut s = GrpcBatchSource::connect(endpoint)?;
                s.frame_cache_mib = cfg.replay.sample_frame_cache_mib;
                s
            }),
            Box::new(GrpcWeightsPublisher::connect(endpoint)?),
        ),
        // Weights also go to replay's gRPC stream, for actors that run on gRPC.
        _ => (
            Box::new(ShmBatchSource::connect(&opts, cfg.replay.prefetch_depth)?),
            Box::new(FanoutPublisher(vec![
                Box::new(ShmWeightsPublisher::connect(&opts)?),
                Box::new(GrpcWeightsPublisher::connect(endpoint)?),
            ])),
        ),
    };
    source.set_stop(stop.clone());
    Ok(Some(Endpoints {
        source,
        publisher,
        admin,
        status: GrpcStatusClient::connect(endpoint)?,
    }))
}

/// Running means of the `train/*` values between two metric dumps.
#[derive(Default)]
struct Window {
    sum: TrainStats,
    rounds: u32,
}

impl Window {
    fn add(&mut self, s: &TrainStats) {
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

    fn mean(&self) -> TrainStats {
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

fn status_message(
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

fn log_metrics(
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
fn log_evaluations(
    log: &mut MetricsLogger,
    status: &mut GrpcStatusClient,
    logged: &mut std::collections::BTreeSet<u64>,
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

/// How long the learner waits for a restarting replay service before it gives up.
const REPLAY_OUTAGE: Duration = Duration::from_secs(300);

/// The replay service's stats; while it is unreachable (restarting), waits up to
/// [`REPLAY_OUTAGE`] for it to come back, or until `stop` is set (then the stats before).
fn replay_info(
    admin: &mut GrpcReplayAdmin,
    stop: &AtomicBool,
    before: &pb::ReplayStats,
) -> Result<pb::ReplayStats> {
    admin.info().or_else(|e| {
        tracing::warn!("replay service unreachable ({e:#}); waiting up to {REPLAY_OUTAGE:?}");
        match admin.wait_ready_unless(REPLAY_OUTAGE, &|| stop.load(Ordering::Relaxed))? {
            Some(stats) => {
                tracing::info!(size = stats.size, "replay service back");
                Ok(stats)
            }
            None => Ok(before.clone()),
        }
    })
}

fn save(agent: &Agent, num_timesteps: u64, dir: &Path) -> Result<()> {
    let t = Instant::now();
    checkpoint::save(
        agent,
        &Progress {
            num_timesteps,
            episodes: 0,
        },
        dir,
    )?;
    std::fs::write(dir.join("policy.safetensors"), agent.export_policy()?)?;
    tracing::info!(
        n_updates = agent.n_updates,
        num_timesteps,
        ms = t.elapsed().as_millis() as u64,
        "checkpoint written"
    );
    Ok(())
}

/// Publishes the policy as `version`. A failure is only logged: while the replay service
/// restarts, the next version goes out once it is back.
/// Publishes the policy with the run's progress as replay last reported it: environment steps
/// and the curriculum state.
fn publish_weights(
    agent: &Agent,
    publisher: &mut dyn WeightsPublisher,
    version: u64,
    stats: &pb::ReplayStats,
) -> Result<()> {
    let w = PolicyWeights {
        version,
        num_timesteps: stats.total_inserted,
        safetensors: agent.export_policy()?,
        curriculum: stats
            .curriculum
            .as_ref()
            .map(types::curriculum::SuccessRate::from_proto),
    };
    match publisher.publish(&w) {
        Ok(()) => tracing::debug!(version, "published weights"),
        Err(e) => tracing::warn!(version, "publishing weights failed: {e:#}"),
    }
    Ok(())
}

/// Trains until `learner.total_timesteps` environment steps or until `stop` is set.
/// `await_evaluation`: at the end of the run, how long to wait for an evaluator (started
/// beside this learner) to report the evaluation of the final weights; zero: no wait.
#[allow(clippy::too_many_arguments)]
pub fn train(
    cfg: &TrainConfig,
    paths: &Paths,
    transport: TransportKind,
    endpoint: &str,
    device: Device,
    resume: bool,
    await_evaluation: Duration,
    stop: &Arc<AtomicBool>,
) -> Result<()> {
    let mut agent = if resume && paths.checkpoint.join(checkpoint::MANIFEST_FILE).exists() {
        let (agent, manifest) = checkpoint::load(&paths.checkpoint, device)?;
        tracing::info!(
            n_updates = agent.n_updates,
            num_timesteps = manifest.progress.num_timesteps,
            "resumed"
        );
        agent
    } else {
        let mut agent = Agent::with_critic_extractor(
            cfg.learner.clone(),
            extractor_spec(cfg)?,
            critic_extractor_spec(cfg),
            ACTION_DIM as i64,
            device,
        )?;
        if let Some(file) = &cfg.learner.init_policy {
            agent.warm_start(&Policy::load(file, device).context("learner.init_policy")?)?;
            tracing::info!(file = %file.display(), "policy warm-started");
        }
        agent
    };
    agent.teacher = teacher(cfg, device)?;
    let Some(mut ends) = connect(cfg, transport, endpoint, stop)? else {
        tracing::info!("stopped before the replay service answered");
        return Ok(());
    };
    let mut log = MetricsLogger::create(&paths.logs)?;
    let weights_every = cfg.replay.weights_every_gradient_steps.max(1);
    let mut version = agent.n_updates / weights_every;
    let mut stats = replay_info(&mut ends.admin, stop, &pb::ReplayStats::default())?;
    let (mut window, mut latest) = (Window::default(), TrainStats::default());
    let mut last_log_step = stats.total_inserted;
    let mut last_ckpt = agent.n_updates;
    let (mut rate_t, mut rate_env, mut rate_grad) =
        (Instant::now(), stats.total_inserted, agent.n_updates);
    let mut rates = (0.0, 0.0);
    let mut last_status = Instant::now() - Duration::from_secs(10);
    let mut logged_evals = std::collections::BTreeSet::new();
    tracing::info!(algo = ?cfg.learner.algo, ?device, "learner ready; waiting for learning_starts transitions");
    if cfg.learner.init_policy.is_some() && version == 0 {
        // A warm-started policy acts from the first step instead of random actions.
        version = 1;
        publish_weights(&agent, ends.publisher.as_mut(), version, &stats)?;
    }
    // Warm-up: actors act randomly until the first weights; report progress meanwhile.
    while !stop.load(Ordering::Relaxed)
        && stats.size < cfg.replay.min_size_to_sample
        && agent.n_updates == 0
    {
        std::thread::sleep(Duration::from_millis(500));
        stats = replay_info(&mut ends.admin, stop, &stats)?;
        let dt = rate_t.elapsed().as_secs_f64();
        if dt >= 5.0 {
            rates = ((stats.total_inserted - rate_env) as f64 / dt, 0.0);
            (rate_t, rate_env) = (Instant::now(), stats.total_inserted);
        }
        if let Err(e) = ends
            .status
            .update(status_message(cfg, &stats, &latest, version, rates))
        {
            tracing::warn!("status update failed: {e:#}");
        }
        if stats.total_inserted >= last_log_step + cfg.run.log_every {
            log_metrics(&mut log, &stats, &latest, rates.0)?;
            last_log_step = stats.total_inserted;
        }
    }
    'training: while !stop.load(Ordering::Relaxed)
        && stats.total_inserted < cfg.learner.total_timesteps
    {
        let started = Instant::now();
        while started.elapsed() < ROUND {
            let step = match agent.train(ends.source.as_mut(), 1, stats.total_inserted) {
                Ok(step) => step,
                // SIGTERM while waiting for a batch: stop here and write the checkpoint.
                Err(e) if e.is::<transport::Stopped>() => break 'training,
                Err(e) => return Err(e),
            };
            window.add(&step);
            latest = step;
            if agent.n_updates % weights_every == 0 {
                break;
            }
        }
        if agent.n_updates / weights_every > version || version == 0 {
            version = (agent.n_updates / weights_every).max(1);
            publish_weights(&agent, ends.publisher.as_mut(), version, &stats)?;
        }
        if last_status.elapsed() >= Duration::from_secs(1) {
            stats = replay_info(&mut ends.admin, stop, &stats)?;
            let dt = rate_t.elapsed().as_secs_f64();
            if dt >= 5.0 {
                rates = (
                    (stats.total_inserted - rate_env) as f64 / dt,
                    (agent.n_updates - rate_grad) as f64 / dt,
                );
                (rate_t, rate_env, rate_grad) =
                    (Instant::now(), stats.total_inserted, agent.n_updates);
            }
            if let Err(e) = ends
                .status
                .update(status_message(cfg, &stats, &latest, version, rates))
            {
                tracing::warn!("status update failed: {e:#}");
            }
            log_evaluations(&mut log, &mut ends.status, &mut logged_evals)?;
            last_status = Instant::now();
        }
        if stats.total_inserted >= last_log_step + cfg.run.log_every {
            log_metrics(&mut log, &stats, &window.mean(), rates.0)?;
            window = Window::default();
            last_log_step = stats.total_inserted;
        }
        if agent.n_updates >= last_ckpt + cfg.run.checkpoint_every {
            save(&agent, stats.total_inserted, &paths.checkpoint)?;
            last_ckpt = agent.n_updates;
        }
    }
    save(&agent, stats.total_inserted, &paths.checkpoint)?;
    if !stop.load(Ordering::Relaxed) && !await_evaluation.is_zero() && cfg.run.eval_every > 0 {
        // The final weights, then the evaluation that they make due.
        publish_weights(&agent, ends.publisher.as_mut(), version + 1, &stats)?;
        // The evaluator judges the final weights (at the run's last step) under the final
        // protocol, whatever the periodic cadence.
        let last_due = stats.total_inserted;
        let waited = Instant::now();
        while !logged_evals.iter().any(|&at| at >= last_due)
            && waited.elapsed() < await_evaluation
            && !stop.load(Ordering::Relaxed)
        {
            std::thread::sleep(Duration::from_millis(250));
            log_evaluations(&mut log, &mut ends.status, &mut logged_evals)?;
        }
        if !logged_evals.iter().any(|&at| at >= last_due) {
            tracing::warn!(
                last_due,
                "no evaluation of the final weights within {await_evaluation:?}"
            );
        }
    }
    tracing::info!(
        n_updates = agent.n_updates,
        num_timesteps = stats.total_inserted,
        "learner stopped"
    );
    Ok(())
}
