//! `actor run`: the acting loop of distributed training. Runs the simulator with the newest
//! policy weights (uniform random actions until the learner publishes its first weights, i.e.
//! until learning starts), streams transitions to the replay service and switches weights at
//! episode boundaries. A lost replay connection is re-established with backoff; the episode
//! goes on and its next transition is sent with full frames.

use std::time::{Duration, Instant};

use anyhow::{Context, Result};
use nets::extractor::ObsBatch;
use nets::policy::{Policy, PolicyMeta};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal, StandardNormal};
use tch::{Device, Tensor};
use transport::grpc::{GrpcTransitionSink, GrpcWeightsSubscriber};
use transport::shm::{RunSecret, ShmOptions, ShmTransitionSink, ShmWeightsSubscriber};
use transport::{TransitionSink, WeightsSubscriber};
use types::backoff::Backoff;
use types::config::replay::TransportKind;
use types::config::train::TrainConfig;
use types::obs::{Observation, Transition, ACTION_DIM, DEMO_POLICY_VERSION};
use types::policy_export::PolicyWeights;

use crate::best::BestPolicy;
use crate::curriculum::EvalProtocol;
use crate::env::GraspEnv;

/// How an actor reaches the replay service.
#[derive(Clone, Debug)]
pub struct Connection {
    pub transport: TransportKind,
    /// gRPC endpoint (`http://host:port`).
    pub endpoint: String,
    /// iceoryx2: the run's services, sealed with its secret.
    pub shm: Option<ShmOptions>,
}

impl Connection {
    /// From the config; on iceoryx2 the run's secret must be in the environment
    /// ([`RunSecret::required`]), so an actor without it fails at start.
    pub fn new(cfg: &TrainConfig, transport: TransportKind, endpoint: String) -> Result<Self> {
        let shm = match transport {
            TransportKind::Grpc => None,
            _ => {
                let r = &cfg.replay;
                let mut o = ShmOptions::new(&cfg.run.run_id, r.max_actors, RunSecret::required()?);
                o.max_version_gap = r.max_version_gap;
                Some(o)
            }
        };
        Ok(Self {
            transport,
            endpoint,
            shm,
        })
    }

    pub fn sink(&self, actor_id: u32) -> Result<Box<dyn TransitionSink>> {
        Ok(match &self.shm {
            None => Box::new(GrpcTransitionSink::connect(&self.endpoint)?),
            Some(o) => Box::new(ShmTransitionSink::connect(o, actor_id)?),
        })
    }

    pub fn weights(&self, actor_id: u32) -> Result<Box<dyn WeightsSubscriber>> {
        Ok(match &self.shm {
            None => Box::new(GrpcWeightsSubscriber::connect(&self.endpoint)?),
            Some(o) => Box::new(ShmWeightsSubscriber::connect(o, actor_id)?),
        })
    }

    /// Connects, retrying with exponential backoff (0.5 s doubling to 10 s) until `deadline`.
    pub fn with_backoff<T>(
        &self,
        what: &str,
        deadline: Duration,
        mut f: impl FnMut() -> Result<T>,
    ) -> Result<T> {
        let start = Instant::now();
        let mut backoff = Backoff::new(Duration::from_millis(500), Duration::from_secs(10));
        loop {
            let wait = backoff.next_wait();
            match f() {
                Ok(v) => return Ok(v),
                Err(e) if start.elapsed() + wait < deadline => {
                    tracing::warn!("connecting {what}: {e:#}; retrying in {wait:?}");
                    std::thread::sleep(wait);
                }
                Err(e) => return Err(e.context(format!("connecting {what}"))),
            }
        }
    }
}

/// The export file of `path`: itself, or a learner checkpoint directory's `policy.safetensors`.
pub fn export_file(path: &std::path::Path) -> std::path::PathBuf {
    match path.is_dir() {
        true => path.join("policy.safetensors"),
        false => path.to_path_buf(),
    }
}

/// The policy currently acting, with its version (0 before the first weights).
pub struct ActingPolicy {
    policy: Option<Policy>,
    pub version: u64,
    /// The policy the actor's config implies: weights of any other are refused unbuilt.
    expected: Option<PolicyMeta>,
    /// Weights refused so far (another layout, or an export that does not load).
    pub refused: u64,
    noise_rng: ChaCha8Rng,
    action_noise: Normal<f32>,
}

impl ActingPolicy {
    pub fn new(seed: u64, action_noise_std: f64) -> Self {
        Self {
            policy: None,
            version: 0,
            expected: None,
            refused: 0,
            noise_rng: ChaCha8Rng::seed_from_u64(seed),
            action_noise: Normal::new(0.0, action_noise_std.max(0.0) as f32).expect("finite std"),
        }
    }

    /// [`ActingPolicy::new`] that loads only the policy `cfg` implies ([`nets::configured`]).
    pub fn for_run(cfg: &TrainConfig, seed: u64, action_noise_std: f64) -> Result<Self> {
        let mut p = Self::new(seed, action_noise_std);
        p.expected = Some(nets::configured::policy_meta(cfg)?);
        Ok(p)
    }

    /// Switches to `weights` (a policy export); an export whose network is not the one the
    /// config implies is refused before any network is built, and the current policy stays.
    pub fn load(&mut self, weights: &PolicyWeights) -> Result<()> {
        let built = self
            .build(&weights.safetensors)
            .with_context(|| format!("weights version {}", weights.version));
        match built {
            Ok(policy) => {
                self.policy = Some(policy);
                self.version = weights.version;
                Ok(())
            }
            Err(e) => {
                self.refused += 1;
                Err(e)
            }
        }
    }

    /// Loads a policy export file, or the export of a learner checkpoint directory.
    pub fn load_file(&mut self, path: &std::path::Path) -> Result<()> {
        let file = export_file(path);
        let bytes = std::fs::read(&file).with_context(|| format!("reading {}", file.display()))?;
        self.load_export(&bytes)
            .with_context(|| file.display().to_string())
    }

    /// Loads the policy export `bytes` (checked against the config's network).
    pub fn load_export(&mut self, bytes: &[u8]) -> Result<()> {
        self.policy = Some(self.build(bytes)?);
        Ok(())
    }

    fn build(&self, export: &[u8]) -> Result<Policy> {
        if let Some(expected) = &self.expected {
            let meta = PolicyMeta::of_export(export)?;
            if let Some(e) = expected.mismatch(&meta) {
                anyhow::bail!("not the policy this actor's config implies: {e}");
            }
        }
        Policy::from_safetensors(export, Device::Cpu)
    }

    /// Exploration: the stochastic policy plus Gaussian action noise, clipped to [-1, 1];
    /// uniform random actions without weights. `deterministic`: the policy's mean action.
    pub fn act(&mut self, obs: &Observation, deterministic: bool) -> Result<[f32; ACTION_DIM]> {
        let Some(policy) = &self.policy else {
            return Ok(std::array::from_fn(|_| {
                self.noise_rng.random_range(-1.0..=1.0)
            }));
        };
        let batch = ObsBatch::from_observations(&[obs], Device::Cpu)?;
        let noise = (!deterministic).then(|| {
            let n: Vec<f32> = (0..ACTION_DIM)
                .map(|_| StandardNormal.sample(&mut self.noise_rng))
                .collect();
            Tensor::from_slice(&n).view([1, ACTION_DIM as i64])
        });
        let action = policy.act(&batch, noise.as_ref());
        let mut out = [0f32; ACTION_DIM];
        action.view([-1]).copy_data(&mut out, ACTION_DIM);
        if !deterministic {
            for a in &mut out {
                *a = (*a + self.action_noise.sample(&mut self.noise_rng)).clamp(-1.0, 1.0);
            }
        }
        Ok(out)
    }
}

/// A seeded draw of which episodes are special, and the Gaussian noise on their actions (one
/// stream for both, so a seed fixes the whole sequence).
struct NoisyEpisodes {
    fraction: f64,
    rng: ChaCha8Rng,
    noise: Normal<f32>,
}

impl NoisyEpisodes {
    fn new(fraction: f64, noise_std: f64, seed: u64) -> Self {
        Self {
            fraction,
            rng: ChaCha8Rng::seed_from_u64(seed),
            noise: Normal::new(0.0, noise_std as f32).expect("validated std"),
        }
    }

    /// Whether the episode starting now is one of the `fraction`.
    fn start_episode(&mut self) -> bool {
        self.fraction > 0.0 && self.rng.random_bool(self.fraction)
    }

    /// `action` plus the noise, clipped to the action box.
    fn perturb(&mut self, action: [f32; ACTION_DIM]) -> [f32; ACTION_DIM] {
        action.map(|a| (a + self.noise.sample(&mut self.rng)).clamp(-1.0, 1.0))
    }
}

/// Demonstration episodes: a `run.demo_fraction` of the episodes, drawn from a seeded stream,
/// are driven by the privileged scripted oracle with Gaussian action noise. Their transitions
/// are ordinary ones (the policy's observation, the oracle's action), so the replay buffer
/// holds successful grasps from the start (DDPGfD's demonstrations in replay).
struct Demonstrations {
    episodes: NoisyEpisodes,
    oracle: crate::scripted::ScriptedPolicy,
}

impl Demonstrations {
    fn new(cfg: &TrainConfig, seed: u64) -> Self {
        let (fraction, std) = (cfg.run.demo_fraction, cfg.run.demo_action_noise_std);
        Self {
            episodes: NoisyEpisodes::new(fraction, std, seed),
            oracle: Default::default(),
        }
    }

    /// Whether the episode starting now is a demonstration.
    fn start_episode(&mut self) -> bool {
        self.oracle.reset();
        self.episodes.start_episode()
    }

    fn act(&mut self, env: &GraspEnv) -> [f32; ACTION_DIM] {
        self.episodes.perturb(self.oracle.act(env))
    }
}

/// Mean-action episodes: a `run.mean_action_fraction` of the policy's episodes, drawn from a
/// seeded stream, act with its mean action plus Gaussian noise (TD3's exploration), so replay
/// holds the states the deterministic policy visits as well as those of the sampled one.
fn mean_action_episodes(cfg: &TrainConfig, seed: u64) -> NoisyEpisodes {
    let run = &cfg.run;
    NoisyEpisodes::new(run.mean_action_fraction, run.mean_action_noise_std, seed)
}

/// Runs actor `actor_id` until `stop` is set (SIGTERM) or `max_steps` env steps are done.
/// The environment is built before the connection: a config error is named first.
pub fn run(
    cfg: &TrainConfig,
    (transport, endpoint): (TransportKind, &str),
    actor_id: u32,
    max_steps: Option<u64>,
    stop: &std::sync::Arc<std::sync::atomic::AtomicBool>,
) -> Result<()> {
    tch::set_num_threads(1);
    let seed = cfg.run.seed * 1000 + actor_id as u64;
    let mut env = GraspEnv::new(cfg.env.clone(), seed).context("environment config")?;
    let conn = &Connection::new(cfg, transport, endpoint.to_string())?;
    let deadline = Duration::from_secs(120);
    let connect_sink = || -> Result<Box<dyn TransitionSink>> {
        let mut sink = conn.sink(actor_id)?;
        sink.set_stop(stop.clone());
        Ok(sink)
    };
    let mut sink = conn.with_backoff("the replay service", deadline, &connect_sink)?;
    let mut weights =
        conn.with_backoff("the weights stream", deadline, || conn.weights(actor_id))?;
    let mut policy = ActingPolicy::for_run(cfg, seed ^ 0xac70, cfg.learner.action_noise_std)?;
    let mut demos = Demonstrations::new(cfg, seed ^ 0xde70);
    let mut mean_episodes = mean_action_episodes(cfg, seed ^ 0x3ea7);
    let (mut steps, mut episode) = (0u64, 0u64);
    let started = Instant::now();
    let mut obs = env.reset(None);
    'episodes: while !stop.load(std::sync::atomic::Ordering::Relaxed) {
        match weights.poll_latest() {
            Ok(Some(w)) => {
                if let Err(e) = policy.load(&w) {
                    // A broken export never replaces a working policy.
                    tracing::warn!(
                        version = w.version,
                        kept = policy.version,
                        refused = policy.refused,
                        "published weights refused, keeping the current policy: {e:#}"
                    );
                    continue 'episodes;
                }
                // The run's curriculum state: the penalty schedule follows its environment
                // steps, the dynamic lift height its success rate (a restarted actor resumes it).
                env.set_training_step(w.num_timesteps);
                if let Some(rate) = w.curriculum {
                    env.curriculum_mut().set_run_success_rate(rate);
                }
                tracing::info!(
                    version = w.version,
                    num_timesteps = w.num_timesteps,
                    "switched policy weights"
                );
            }
            Ok(None) => {}
            Err(e) => {
                tracing::warn!("weights stream: {e:#}; reconnecting");
                weights =
                    conn.with_backoff("the weights stream", deadline, || conn.weights(actor_id))?;
            }
        }
        let episode_id = ((actor_id as u64) << 40) | episode;
        let mut ret = 0.0f64;
        let demo = demos.start_episode();
        let mean_action = !demo && mean_episodes.start_episode();
        for step in 0.. {
            let action = if demo {
                demos.act(&env)
            } else if mean_action {
                mean_episodes.perturb(policy.act(&obs, true)?)
            } else {
                policy.act(&obs, false)?
            };
            let r = env.step(action);
            ret += r.reward as f64;
            let t = Transition {
                actor_id,
                episode_id,
                step,
                policy_version: match demo {
                    true => DEMO_POLICY_VERSION,
                    false => policy.version,
                },
                obs,
                action,
                reward: r.reward,
                terminated: r.terminated,
                truncated: r.truncated,
                next_obs: r.obs.clone(),
                stages: r.info.stages,
            };
            let mut ack = sink.send(&t);
            while let Err(e) = ack {
                if stop.load(std::sync::atomic::Ordering::Relaxed) {
                    break 'episodes;
                }
                tracing::warn!("sending transition: {e:#}; reconnecting");
                sink = conn.with_backoff("the replay service", deadline, &connect_sink)?;
                ack = sink.send(&t);
            }
            if ack.is_ok_and(|a| a.should_wait) {
                std::thread::sleep(Duration::from_millis(5));
            }
            steps += 1;
            obs = r.obs;
            if r.terminated || r.truncated {
                tracing::info!(
                    episode,
                    ep_rew = ret,
                    ep_len = r.info.steps,
                    success = r.info.success,
                    stages = r.info.stages.count(),
                    demo,
                    mean_action,
                    fps = steps as f64 / started.elapsed().as_secs_f64(),
                    "episode"
                );
                break;
            }
            if stop.load(std::sync::atomic::Ordering::Relaxed)
                || max_steps.is_some_and(|m| steps >= m)
            {
                break 'episodes;
            }
        }
        episode += 1;
        if max_steps.is_some_and(|m| steps >= m) {
            break;
        }
        obs = env.reset(None);
    }
    tracing::info!(steps, episodes = episode, "actor stopping");
    Ok(())
}

/// The periodic evaluator: whenever the published weights have seen another `run.eval_every`
/// environment steps, runs `run.eval_episodes` deterministic episodes on the fixed seeds
/// `run.eval_seed, +1, ...` and reports them to the status service. These follow the
/// [`EvalProtocol::Periodic`] protocol, with the run's curriculum state as the weights carry
/// it (the success rate, so a dynamic lift height, of the training episodes; without it the
/// evaluator's own curriculum, which evaluations never advance: `lift_height_min`).
/// The final weights (`learner.total_timesteps` reached, published at the end of the run) are
/// evaluated once, under [`EvalProtocol::Final`] instead: that evaluation is the run's last
/// `eval/` row and is also written to `<run dir>/final_eval.json`. With `run.eval_protocol =
/// "final"` every evaluation is on the full task, and `run.save_best` keeps the best one's
/// weights ([`BestPolicy`]); `run.save_evaluated` keeps every evaluated one.
pub fn evaluate_loop(
    cfg: &TrainConfig,
    (transport, endpoint): (TransportKind, &str),
    stop: &std::sync::atomic::AtomicBool,
) -> Result<()> {
    use proto::v1 as pb;
    use transport::grpc::GrpcStatusClient;
    tch::set_num_threads(1);
    let id = u32::MAX;
    let mut env =
        GraspEnv::new(cfg.env.clone(), cfg.run.eval_seed).context("environment config")?;
    let conn = &Connection::new(cfg, transport, endpoint.to_string())?;
    let mut weights = conn.with_backoff("the weights stream", Duration::from_secs(120), || {
        conn.weights(id)
    })?;
    let mut status = GrpcStatusClient::connect(&conn.endpoint)?;
    let mut next = cfg.run.eval_every.max(1);
    let mut latest: Option<PolicyWeights> = None;
    let mut final_done = false;
    let mut best = cfg
        .run
        .save_best
        .then(|| BestPolicy::open(cfg.best_policy_dir()));
    let is_final = |w: &PolicyWeights| w.num_timesteps >= cfg.learner.total_timesteps;
    while !stop.load(std::sync::atomic::Ordering::Relaxed) {
        if let Some(w) = weights.poll_latest()? {
            latest = Some(w);
        }
        let due = latest
            .as_ref()
            .filter(|w| w.num_timesteps >= next || (is_final(w) && !final_done));
        let Some(w) = due else {
            std::thread::sleep(Duration::from_millis(500));
            continue;
        };
        let at = w.num_timesteps;
        let protocol = if is_final(w) {
            final_done = true;
            EvalProtocol::Final
        } else {
            if let Some(rate) = w.curriculum {
                env.curriculum_mut().set_run_success_rate(rate);
            }
            cfg.run.eval_protocol
        };
        let mut policy = ActingPolicy::for_run(cfg, 0, 0.0)?;
        if let Err(e) = policy.load(w) {
            tracing::warn!(
                version = w.version,
                "published weights cannot be loaded, not evaluated: {e:#}"
            );
            latest = None;
            continue;
        }
        let started = Instant::now();
        let report = crate::evaluate::evaluate(
            &mut env,
            protocol,
            cfg.run.eval_episodes,
            cfg.run.eval_seed,
            |env, _| {
                policy
                    .act(env.observation(), true)
                    .unwrap_or([0.0; ACTION_DIM])
            },
        );
        let s = &report.stage_rates;
        tracing::info!(
            at,
            version = w.version,
            protocol = ?protocol,
            episodes = report.episodes,
            success_rate = report.success_rate.value,
            success_ci_low = report.success_rate.ci95[0],
            success_ci_high = report.success_rate.ci95[1],
            mean_reward = report.mean_reward.value,
            mean_ep_length = report.mean_ep_length,
            reach = s.reach.value,
            touch = s.touch.value,
            grasp = s.grasp.value,
            lift = s.lift.value,
            secs = started.elapsed().as_secs_f64(),
            "evaluation"
        );
        if let Some(best) = best.as_mut().filter(|_| protocol == EvalProtocol::Final) {
            match best.offer(&report, at, w) {
                Ok(true) => tracing::info!(
                    at,
                    version = w.version,
                    success_rate = report.success_rate.value,
                    "new best policy"
                ),
                Ok(false) => {}
                Err(e) => tracing::warn!("keeping the best policy: {e:#}"),
            }
        }
        if cfg.run.save_evaluated {
            let dir = cfg.evaluated_policy_dir(at);
            if let Err(e) = crate::best::write_evaluated(&dir, &report, at, w) {
                tracing::warn!("keeping the evaluated policy: {e:#}");
            }
        }
        if protocol == EvalProtocol::Final && is_final(w) {
            let mut v = serde_json::to_value(&report)?;
            (v["at_timesteps"], v["policy_version"]) = (at.into(), w.version.into());
            let file = cfg.run_dir().join("final_eval.json");
            if let Err(e) = std::fs::write(&file, format!("{v:#}\n")) {
                tracing::warn!("writing {}: {e}", file.display());
            }
        }
        let e = pb::Evaluation {
            at_timesteps: at,
            episodes: report.episodes,
            mean_reward: report.mean_reward.value,
            mean_ep_length: report.mean_ep_length,
            success_rate: report.success_rate.value,
            unix_ms: types::clock::unix_ms(),
            stage_rates: Some(pb::StageRates {
                reach: s.reach.value,
                touch: s.touch.value,
                grasp: s.grasp.value,
                lift: s.lift.value,
            }),
            success_rate_ci_low: report.success_rate.ci95[0],
            success_rate_ci_high: report.success_rate.ci95[1],
            mean_reward_ci_low: report.mean_reward.ci95[0],
            mean_reward_ci_high: report.mean_reward.ci95[1],
        };
        if let Err(e) = status.report_evaluation(e) {
            tracing::warn!("reporting the evaluation: {e:#}");
        }
        while next <= at {
            next += cfg.run.eval_every.max(1);
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn episodes(fraction: f64, noise_std: f64, seed: u64) -> NoisyEpisodes {
        let mut cfg = TrainConfig::default();
        (cfg.run.mean_action_fraction, cfg.run.mean_action_noise_std) = (fraction, noise_std);
        mean_action_episodes(&cfg, seed)
    }

    #[test]
    fn mean_action_episodes_are_the_configured_seeded_fraction() {
        let draws =
            |e: &mut NoisyEpisodes| (0..1000).map(|_| e.start_episode()).collect::<Vec<_>>();
        assert!(
            draws(&mut episodes(0.0, 0.1, 1)).iter().all(|m| !m),
            "0: none"
        );
        let half = draws(&mut episodes(0.5, 0.1, 1));
        let n = half.iter().filter(|m| **m).count();
        assert!((430..570).contains(&n), "{n} of 1000");
        assert_eq!(half, draws(&mut episodes(0.5, 0.1, 1)), "seeded");
        assert_ne!(half, draws(&mut episodes(0.5, 0.1, 2)));
    }

    #[test]
    fn the_mean_action_is_perturbed_within_the_action_box() {
        let mean = [1.0, -1.0, 0.0, 0.5, -0.25];
        assert_eq!(
            episodes(1.0, 0.0, 3).perturb(mean),
            mean,
            "no noise: the mean"
        );
        let mut e = episodes(1.0, 0.1, 3);
        let perturbed: Vec<_> = (0..200).map(|_| e.perturb(mean)).collect();
        assert!(perturbed.iter().flatten().all(|a| (-1.0..=1.0).contains(a)));
        let spread = perturbed.iter().map(|p| (p[2] as f64).powi(2)).sum::<f64>() / 200.0;
        assert!(
            (0.005..0.02).contains(&spread),
            "variance {spread} of N(0, 0.1^2)"
        );
    }

    /// The export of a freshly initialised policy described by `meta`, as version `version`.
    fn weights_of(meta: &PolicyMeta, version: u64) -> PolicyWeights {
        let policy = Policy::new(meta.clone(), Device::Cpu).unwrap();
        PolicyWeights {
            version,
            num_timesteps: 0,
            safetensors: nets::policy::export_policy(policy.var_store(), meta).unwrap(),
            curriculum: None,
        }
    }

    #[test]
    fn weights_of_another_layout_are_refused_before_any_network_is_built() {
        let quick = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../configs/quick.toml");
        let mut cfg = TrainConfig::load(&quick).unwrap();
        cfg.learner.net_arch = vec![16, 16];
        let meta = nets::configured::policy_meta(&cfg).unwrap();
        let mut acting = ActingPolicy::for_run(&cfg, 1, 0.0).unwrap();
        acting.load(&weights_of(&meta, 1)).unwrap();
        let obs = GraspEnv::new(cfg.env.clone(), 1).unwrap().reset(None);
        let before = acting.act(&obs, true).unwrap();

        // The panic this guards against: a network of another input width fed this actor's
        // observations fails inside the forward pass.
        let wider = PolicyMeta {
            extractor: nets::policy::ExtractorSpec::flat(36),
            ..meta.clone()
        };
        let e = format!("{:#}", acting.load(&weights_of(&wider, 2)).unwrap_err());
        assert!(
            e.contains("weights version 2")
                && e.contains("extractor.config.dim is 36 in the export"),
            "{e}"
        );
        let deeper = PolicyMeta {
            net_arch: vec![32, 32],
            ..meta.clone()
        };
        let e = format!("{:#}", acting.load(&weights_of(&deeper, 3)).unwrap_err());
        assert!(
            e.contains("net_arch is [32, 32] in the export, [16, 16]"),
            "{e}"
        );
        let junk = PolicyWeights {
            safetensors: b"junk".to_vec(),
            ..weights_of(&meta, 4)
        };
        assert!(acting.load(&junk).is_err());
        assert_eq!((acting.refused, acting.version), (3, 1));
        assert_eq!(
            acting.act(&obs, true).unwrap(),
            before,
            "the first policy acts on"
        );
        // The algorithm's name is informative only: the same network from SAC loads.
        let sac = PolicyMeta {
            algo: "sac".into(),
            ..meta
        };
        acting.load(&weights_of(&sac, 5)).unwrap();
        assert_eq!(acting.version, 5);
    }
}
