//! `learner train`: the distributed learner. Samples batches from the replay service (which
//! paces it with its rate limiter), runs gradient steps, publishes policy weights every K
//! gradient steps, reports the training status, logs SB3-named metrics, and checkpoints
//! periodically and on SIGTERM; `--resume` continues from the last checkpoint.

// `u64::is_multiple_of` needs Rust 1.87; the workspace supports 1.86.
#![allow(clippy::manual_is_multiple_of)]

use std::collections::BTreeSet;
use std::ops::Add;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::{Context, Result};
use nets::policy::Policy;
use proto::v1 as pb;
use tch::Device;
use transport::grpc::{GrpcBatchSource, GrpcReplayAdmin, GrpcStatusClient, GrpcWeightsPublisher};
use transport::shm::{ShmBatchSource, ShmOptions, ShmWeightsPublisher};
use transport::{BatchSource, FanoutPublisher, WeightsPublisher};
use types::config::replay::TransportKind;
use types::config::train::TrainConfig;
use types::obs::ACTION_DIM;
use types::policy_export::PolicyWeights;

use crate::agent::Agent;
use crate::checkpoint::{self, Progress};
use crate::metrics::MetricsLogger;
use crate::networks::teacher;
use crate::report::{log_evaluations, log_metrics, status_message, Window};
use crate::round::TrainStats;
use nets::configured::{critic_extractor_spec, extractor_spec};

/// Longest time between two checks of the stop flag, statistics and status.
const ROUND: Duration = Duration::from_millis(1000);
/// How often the status goes to the replay service.
const STATUS_EVERY: Duration = Duration::from_secs(1);
/// The window of the reported step rates.
const RATE_WINDOW: Duration = Duration::from_secs(5);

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

/// How `learner train` reaches the replay service and ends.
pub struct Options {
    pub transport: TransportKind,
    pub endpoint: String,
    pub device: Device,
    /// Continue from the checkpoint in `Paths::checkpoint`, if there is one.
    pub resume: bool,
    /// At the end of the run, how long to wait for an evaluator (started beside this
    /// learner) to report the evaluation of the final weights; zero: no wait.
    pub await_evaluation: Duration,
}

/// Trains until `learner.total_timesteps` environment steps or until `stop` is set, then
/// writes the checkpoint (and, at a normal end, waits for the final evaluation).
pub fn train(
    cfg: &TrainConfig,
    paths: &Paths,
    opts: &Options,
    stop: &Arc<AtomicBool>,
) -> Result<()> {
    let mut agent = initial_agent(cfg, paths, opts)?;
    let Some(ends) = connect(cfg, opts.transport, &opts.endpoint, stop)? else {
        tracing::info!("stopped before the replay service answered");
        return Ok(());
    };
    let mut run = Run::start(cfg, ends, paths, &agent, stop)?;
    tracing::info!(algo = ?cfg.learner.algo, device = ?opts.device, "learner ready; waiting for learning_starts transitions");
    run.warm_up(&agent, stop)?;
    run.learn(&mut agent, paths, stop)?;
    save(&agent, run.stats.total_inserted, &paths.checkpoint)?;
    if !stop.load(Ordering::Relaxed) && !opts.await_evaluation.is_zero() && cfg.run.eval_every > 0 {
        run.await_final_evaluation(&agent, opts.await_evaluation, stop)?;
    }
    tracing::info!(
        n_updates = agent.n_updates,
        num_timesteps = run.stats.total_inserted,
        "learner stopped"
    );
    Ok(())
}

/// The agent of a new run (warm-started from `learner.init_policy` if set), or the one in the
/// checkpoint with `--resume`; with the configured teacher either way.
fn initial_agent(cfg: &TrainConfig, paths: &Paths, opts: &Options) -> Result<Agent> {
    let mut agent = if opts.resume && paths.checkpoint.join(checkpoint::MANIFEST_FILE).exists() {
        let (agent, manifest) = checkpoint::load(&paths.checkpoint, opts.device)?;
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
            opts.device,
        )?;
        if let Some(file) = &cfg.learner.init_policy {
            agent.warm_start(&Policy::load(file, opts.device).context("learner.init_policy")?)?;
            tracing::info!(file = %file.display(), "policy warm-started");
        }
        agent
    };
    agent.teacher = teacher(cfg, opts.device)?;
    Ok(agent)
}

/// Due every `every` (steps, or time): once the counter reaches the next mark, which then
/// moves `every` past it.
struct Every<T, D> {
    every: D,
    next: T,
}

impl<T: Copy + PartialOrd + Add<D, Output = T>, D: Copy> Every<T, D> {
    /// First due at `first`.
    fn starting_at(first: T, every: D) -> Self {
        Self { every, next: first }
    }

    /// First due `every` after `now`.
    fn after(now: T, every: D) -> Self {
        Self::starting_at(now + every, every)
    }

    fn due(&mut self, now: T) -> bool {
        let due = now >= self.next;
        if due {
            self.next = now + self.every;
        }
        due
    }
}

/// Environment and gradient steps per second over the last [`RATE_WINDOW`].
struct Rates {
    since: Instant,
    env: u64,
    grad: u64,
    per_sec: (f64, f64),
}

impl Rates {
    fn new(env: u64, grad: u64) -> Self {
        Self {
            since: Instant::now(),
            env,
            grad,
            per_sec: (0.0, 0.0),
        }
    }

    fn update(&mut self, env: u64, grad: u64) {
        let dt = self.since.elapsed().as_secs_f64();
        if dt >= RATE_WINDOW.as_secs_f64() {
            let rate = |now: u64, then: u64| now.saturating_sub(then) as f64 / dt;
            self.per_sec = (rate(env, self.env), rate(grad, self.grad));
            (self.since, self.env, self.grad) = (Instant::now(), env, grad);
        }
    }
}

/// What the learner keeps between rounds: the replay service's ends and latest stats, the
/// published policy version, the metrics and their cadences.
struct Run<'a> {
    cfg: &'a TrainConfig,
    ends: Endpoints,
    log: MetricsLogger,
    stats: pb::ReplayStats,
    /// `train/*` means since the last metrics dump, and the last round's values.
    window: Window,
    latest: TrainStats,
    version: u64,
    rates: Rates,
    logged_evals: BTreeSet<u64>,
    metrics_every: Every<u64, u64>,
    status_every: Every<Instant, Duration>,
}

impl<'a> Run<'a> {
    fn start(
        cfg: &'a TrainConfig,
        mut ends: Endpoints,
        paths: &Paths,
        agent: &Agent,
        stop: &AtomicBool,
    ) -> Result<Self> {
        let stats = replay_info(&mut ends.admin, stop, &pb::ReplayStats::default())?;
        let mut run = Self {
            cfg,
            log: MetricsLogger::create(&paths.logs)?,
            version: agent.n_updates / cfg.replay.weights_every_gradient_steps.max(1),
            window: Window::default(),
            latest: TrainStats::default(),
            rates: Rates::new(stats.total_inserted, agent.n_updates),
            logged_evals: BTreeSet::new(),
            metrics_every: Every::after(stats.total_inserted, cfg.run.log_every),
            status_every: Every::starting_at(Instant::now(), STATUS_EVERY),
            stats,
            ends,
        };
        if cfg.learner.init_policy.is_some() && run.version == 0 {
            // A warm-started policy acts from the first step instead of random actions.
            run.publish(agent, 1)?;
        }
        Ok(run)
    }

    /// Until replay holds `min_size_to_sample` transitions (actors act randomly until the
    /// first weights), reporting progress meanwhile.
    fn warm_up(&mut self, agent: &Agent, stop: &AtomicBool) -> Result<()> {
        while !stop.load(Ordering::Relaxed)
            && self.stats.size < self.cfg.replay.min_size_to_sample
            && agent.n_updates == 0
        {
            std::thread::sleep(Duration::from_millis(500));
            self.refresh(agent, stop)?;
            if self.metrics_every.due(self.stats.total_inserted) {
                log_metrics(
                    &mut self.log,
                    &self.stats,
                    &self.latest,
                    self.rates.per_sec.0,
                )?;
            }
        }
        Ok(())
    }

    /// Gradient steps until `total_timesteps` or `stop`: a round of steps (until the next
    /// weights are due, at most [`ROUND`]), then whatever is due: weights, status and
    /// evaluations, metrics, checkpoint.
    fn learn(&mut self, agent: &mut Agent, paths: &Paths, stop: &AtomicBool) -> Result<()> {
        let weights_every = self.cfg.replay.weights_every_gradient_steps.max(1);
        let mut checkpoint_every = Every::after(agent.n_updates, self.cfg.run.checkpoint_every);
        while !stop.load(Ordering::Relaxed)
            && self.stats.total_inserted < self.cfg.learner.total_timesteps
        {
            let started = Instant::now();
            while started.elapsed() < ROUND {
                let step =
                    match agent.train(self.ends.source.as_mut(), 1, self.stats.total_inserted) {
                        Ok(step) => step,
                        // SIGTERM while waiting for a batch: stop here and write the checkpoint.
                        Err(e) if e.is::<transport::Stopped>() => return Ok(()),
                        Err(e) => return Err(e),
                    };
                self.window.add(&step);
                self.latest = step;
                if agent.n_updates % weights_every == 0 {
                    break;
                }
            }
            if agent.n_updates / weights_every > self.version || self.version == 0 {
                self.publish(agent, (agent.n_updates / weights_every).max(1))?;
            }
            if self.status_every.due(Instant::now()) {
                self.refresh(agent, stop)?;
                log_evaluations(&mut self.log, &mut self.ends.status, &mut self.logged_evals)?;
            }
            if self.metrics_every.due(self.stats.total_inserted) {
                log_metrics(
                    &mut self.log,
                    &self.stats,
                    &self.window.mean(),
                    self.rates.per_sec.0,
                )?;
                self.window = Window::default();
            }
            if checkpoint_every.due(agent.n_updates) {
                save(agent, self.stats.total_inserted, &paths.checkpoint)?;
            }
        }
        Ok(())
    }

    /// Publishes the final weights, then waits up to `wait` for the evaluation that they make
    /// due (the evaluator judges them at the run's last step, under the final protocol).
    fn await_final_evaluation(
        &mut self,
        agent: &Agent,
        wait: Duration,
        stop: &AtomicBool,
    ) -> Result<()> {
        self.publish(agent, self.version + 1)?;
        let last_due = self.stats.total_inserted;
        let waited = Instant::now();
        let evaluated = |logged: &BTreeSet<u64>| logged.iter().any(|&at| at >= last_due);
        while !evaluated(&self.logged_evals)
            && waited.elapsed() < wait
            && !stop.load(Ordering::Relaxed)
        {
            std::thread::sleep(Duration::from_millis(250));
            log_evaluations(&mut self.log, &mut self.ends.status, &mut self.logged_evals)?;
        }
        if !evaluated(&self.logged_evals) {
            tracing::warn!(
                last_due,
                "no evaluation of the final weights within {wait:?}"
            );
        }
        Ok(())
    }

    /// Replay's stats, the step rates, and the status sent on.
    fn refresh(&mut self, agent: &Agent, stop: &AtomicBool) -> Result<()> {
        self.stats = replay_info(&mut self.ends.admin, stop, &self.stats)?;
        self.rates
            .update(self.stats.total_inserted, agent.n_updates);
        let status = status_message(
            self.cfg,
            &self.stats,
            &self.latest,
            self.version,
            self.rates.per_sec,
        );
        if let Err(e) = self.ends.status.update(status) {
            tracing::warn!("status update failed: {e:#}");
        }
        Ok(())
    }

    fn publish(&mut self, agent: &Agent, version: u64) -> Result<()> {
        self.version = version;
        publish_weights(agent, self.ends.publisher.as_mut(), version, &self.stats)
    }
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
    let shm_opts = || -> Result<ShmOptions> {
        let mut o = ShmOptions::new(
            &cfg.run.run_id,
            cfg.replay.max_actors,
            transport::shm::RunSecret::required()?,
        );
        o.max_version_gap = cfg.replay.max_version_gap;
        Ok(o)
    };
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
        _ => {
            let opts = shm_opts()?;
            (
                Box::new(ShmBatchSource::connect(&opts, cfg.replay.prefetch_depth)?),
                Box::new(FanoutPublisher(vec![
                    Box::new(ShmWeightsPublisher::connect(&opts)?),
                    Box::new(GrpcWeightsPublisher::connect(endpoint)?),
                ])),
            )
        }
    };
    source.set_stop(stop.clone());
    Ok(Some(Endpoints {
        source,
        publisher,
        admin,
        status: GrpcStatusClient::connect(endpoint)?,
    }))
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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cadences_fall_due_every_n_steps_after_the_last_time() {
        let mut every = Every::after(100u64, 50);
        let due: Vec<u64> = (100..=260).step_by(10).filter(|&n| every.due(n)).collect();
        assert_eq!(due, [150, 200, 250]);
        // A counter that jumps ahead: due once, next mark from where it landed.
        let mut every = Every::starting_at(0u64, 50);
        assert!(every.due(0) && every.due(175) && !every.due(200) && every.due(225));
        let start = Instant::now();
        let mut status = Every::starting_at(start, Duration::from_secs(1));
        assert!(status.due(start));
        assert!(!status.due(start + Duration::from_millis(999)));
        assert!(status.due(start + Duration::from_secs(1)));
    }
}
