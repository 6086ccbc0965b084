//! One file configures a whole training run: every process reads the same TOML and takes its
//! sections (`[run]`, `[env.*]`, `[learner]`, `[extractor]`, `[replay]`, `[perception_build]`).
//!
//! The replay table's parameters follow from `[learner]` (one source of truth): capacity =
//! `buffer_size`, sampling starts at `learning_starts`, and the samples-per-insert ratio is
//! SB3's update-to-data ratio, `batch_size * gradient_steps / env steps per training round`.

use serde::{Deserialize, Serialize};

use super::env::{EnvConfig, EvalProtocol};
use super::extractor::{ExtractorConfig, ExtractorKind};
use super::learner::{LearnerConfig, TrainFreqUnit};
use super::perception_build::PerceptionBuildConfig;
use super::replay::ReplayConfig;
use super::vision::ObservationKind;
use super::{check_range, join, ConfigError, Validate};

/// The report of the best policy's evaluation, in [`TrainConfig::best_policy_dir`].
pub const BEST_EVALUATION_FILE: &str = "evaluation.json";

/// [`TrainConfig::best_policy_dir`] of the run in `run_dir`.
pub fn best_policy_dir(run_dir: &std::path::Path) -> std::path::PathBuf {
    run_dir.join("checkpoints").join("best")
}

/// Settings of the run as a whole.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RunConfig {
    /// Namespaces iceoryx2 services, ports and the run directory: runs never interfere.
    pub run_id: String,
    /// Where runs keep checkpoints, logs and metrics (`<dir>/<run_id>/`).
    pub dir: String,
    /// Actor processes of a local run.
    pub actors: usize,
    /// Seed of the run; actor `i` seeds its environment with `seed * 1000 + i`.
    pub seed: u64,
    /// Evaluate the policy every this many environment steps (0: never).
    pub eval_every: u64,
    pub eval_episodes: u32,
    /// Evaluation episodes use the seeds `eval_seed, eval_seed + 1, ...` every time.
    pub eval_seed: u64,
    /// Conditions of the periodic evaluations: `periodic` (the thesis: the training
    /// curriculum's lift height) or `final` (the full task, as the run's last evaluation).
    pub eval_protocol: EvalProtocol,
    /// Keep the export of the best evaluation (success rate, then mean reward) in
    /// `<run dir>/checkpoints/best` (SB3's `EvalCallback(best_model_save_path=...)`).
    /// Needs `eval_protocol = "final"`: a score on a lower lift height is not the task's.
    pub save_best: bool,
    /// Keep every evaluated export and its report in `<run dir>/checkpoints/evaluated/<env
    /// steps>/` (SB3's `CheckpointCallback`, at the evaluations), so any evaluation's policy can
    /// be loaded again (`actor eval --checkpoint`).
    pub save_evaluated: bool,
    /// Learner checkpoint every this many gradient steps (and on SIGTERM).
    pub checkpoint_every: u64,
    /// Log `rollout/*` and `train/*` metrics every this many environment steps.
    pub log_every: u64,
    /// Demonstrations in replay (DDPGfD, Večerík et al. 2017; Nair et al. 2018): the fraction of
    /// each actor's training episodes driven by the scripted grasping oracle, which uses the
    /// simulator's privileged state (the policy never sees it). 0 (the thesis): none.
    pub demo_fraction: f64,
    /// Std of the Gaussian noise on the oracle's actions in demonstrations (action units).
    pub demo_action_noise_std: f64,
    /// The fraction of each actor's policy episodes (those not demonstrations) that act with
    /// the policy's mean action plus Gaussian noise of `mean_action_noise_std` (TD3's
    /// exploration) instead of sampling it, so replay holds the states the deterministic
    /// policy, the one evaluated and deployed, visits. 0 (SB3): every episode samples.
    pub mean_action_fraction: f64,
    /// Std of that noise (action units; TD3's default 0.1).
    pub mean_action_noise_std: f64,
}

impl Default for RunConfig {
    fn default() -> Self {
        Self {
            run_id: "default".into(),
            dir: "runs".into(),
            actors: 2,
            seed: 0,
            eval_every: 25_000,
            eval_episodes: 50,
            eval_seed: 1_000_000,
            eval_protocol: EvalProtocol::Periodic,
            save_best: false,
            save_evaluated: false,
            checkpoint_every: 5_000,
            log_every: 1_000,
            demo_fraction: 0.0,
            demo_action_noise_std: 0.03,
            mean_action_fraction: 0.0,
            mean_action_noise_std: 0.1,
        }
    }
}

impl Validate for RunConfig {
    fn validate(&self, prefix: &str) -> Result<(), ConfigError> {
        let id_ok = !self.run_id.is_empty()
            && self.run_id.len() <= 48
            && self
                .run_id
                .chars()
                .all(|c| c.is_ascii_alphanumeric() || c == '-' || c == '_');
        if !id_ok {
            return Err(ConfigError::invalid(
                join(prefix, "run_id"),
                &self.run_id,
                "1-48 characters of [A-Za-z0-9_-]",
            ));
        }
        check_range(prefix, "actors", self.actors, 1, 256)?;
        check_range(prefix, "eval_episodes", self.eval_episodes, 1, 100_000)?;
        check_range(
            prefix,
            "checkpoint_every",
            self.checkpoint_every,
            1,
            u64::MAX,
        )?;
        check_range(prefix, "demo_fraction", self.demo_fraction, 0.0, 1.0)?;
        check_range(
            prefix,
            "demo_action_noise_std",
            self.demo_action_noise_std,
            0.0,
            2.0,
        )?;
        check_range(
            prefix,
            "mean_action_fraction",
            self.mean_action_fraction,
            0.0,
            1.0,
        )?;
        check_range(
            prefix,
            "mean_action_noise_std",
            self.mean_action_noise_std,
            0.0,
            2.0,
        )?;
        if self.save_best && self.eval_protocol != EvalProtocol::Final {
            return Err(ConfigError::invalid(
                join(prefix, "save_best"),
                true,
                "needs run.eval_protocol = \"final\" (the best policy is chosen on the full task)",
            ));
        }
        check_range(prefix, "log_every", self.log_every, 1, u64::MAX)
    }
}

#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct TrainConfig {
    pub run: RunConfig,
    pub env: EnvConfig,
    pub learner: LearnerConfig,
    pub extractor: ExtractorConfig,
    pub replay: ReplayConfig,
    /// How `lunar-grasp train --build-perception` builds the perception network.
    pub perception_build: PerceptionBuildConfig,
}

impl TrainConfig {
    /// Reads, derives the replay table from `[learner]`, and validates a run config file.
    pub fn load(path: &std::path::Path) -> anyhow::Result<Self> {
        let text = std::fs::read_to_string(path)
            .map_err(|e| anyhow::anyhow!("reading {}: {e}", path.display()))?;
        let mut cfg =
            Self::parse(&text).map_err(|e| anyhow::anyhow!("config {}: {e}", path.display()))?;
        // Relative weight files are relative to the config file's directory; made absolute, so a
        // copy of the config elsewhere (a run directory's config.toml) names the same files.
        let dir = match path.parent() {
            Some(d) if !d.as_os_str().is_empty() => d,
            _ => std::path::Path::new("."),
        };
        let dir = std::fs::canonicalize(dir).unwrap_or_else(|_| dir.to_path_buf());
        for (_, file) in cfg.weight_files_mut() {
            if let Some(file) = file.as_mut().filter(|f| f.is_relative()) {
                *file = dir.join(&*file);
            }
        }
        Ok(cfg)
    }

    /// The weight files a config may name, with their fields.
    pub fn weight_files_mut(&mut self) -> [(&'static str, &mut Option<std::path::PathBuf>); 4] {
        [
            ("extractor.pretrained", &mut self.extractor.pretrained),
            ("env.vision.perception", &mut self.env.vision.perception),
            ("learner.teacher", &mut self.learner.teacher),
            ("learner.init_policy", &mut self.learner.init_policy),
        ]
    }

    /// The weight files this config names, with their fields.
    pub fn weight_files(&self) -> Vec<(&'static str, std::path::PathBuf)> {
        let mut cfg = self.clone();
        cfg.weight_files_mut()
            .into_iter()
            .filter_map(|(field, file)| Some((field, file.take()?)))
            .collect()
    }

    pub fn parse(text: &str) -> Result<Self, ConfigError> {
        let mut cfg: Self = toml::from_str(text).map_err(|e| ConfigError::Parse(e.to_string()))?;
        cfg.derive();
        cfg.validate("")?;
        Ok(cfg)
    }

    /// Environment steps per training round of the learner.
    pub fn steps_per_round(&self) -> u64 {
        let unit = match self.learner.train_freq_unit {
            TrainFreqUnit::Step => 1,
            TrainFreqUnit::Episode => self.env.physics.max_episode_steps as u64,
        };
        self.learner.train_freq as u64 * unit
    }

    /// Sets what follows from other sections: the replay table from `[learner]`, the run id.
    pub fn derive(&mut self) {
        let l = &self.learner;
        self.replay.capacity = l.buffer_size;
        self.replay.min_size_to_sample = l.learning_starts.max(l.batch_size as u64);
        let per_round = l.batch_size as f64 * l.gradient_steps as f64;
        self.replay.samples_per_insert = per_round / self.steps_per_round() as f64;
        // SB3's `train_freq = (n, "episode")`: every episode earns its share of a round,
        // however many steps it took.
        self.replay.samples_per_episode = match l.train_freq_unit {
            TrainFreqUnit::Episode => per_round / l.train_freq as f64,
            TrainFreqUnit::Step => 0.0,
        };
        // The learner may lag by at most one training round of samples (as in SB3's loop).
        self.replay.error_buffer =
            (l.batch_size as f64 * l.gradient_steps as f64).max(l.batch_size as f64 * 2.0);
        self.replay.prefetch_batch_size = l.batch_size;
        self.replay.run_id = self.run.run_id.clone();
        let c = &self.env.curriculum;
        (
            self.replay.success_rate_warmup,
            self.replay.success_rate_ema,
        ) = (c.success_rate_warmup, c.success_rate_ema);
        self.replay.seed = self.run.seed;
        // No frame of the run's cameras carries more points than its pipeline samples.
        self.replay.max_frame_points = self.env.vision.points;
    }

    /// The directory of this run.
    pub fn run_dir(&self) -> std::path::PathBuf {
        std::path::Path::new(&self.run.dir).join(&self.run.run_id)
    }

    /// Where `run.save_best` keeps the best policy: its export `policy.safetensors` (so
    /// `actor eval --checkpoint` reads the directory like a learner checkpoint) and its report
    /// [`BEST_EVALUATION_FILE`].
    pub fn best_policy_dir(&self) -> std::path::PathBuf {
        best_policy_dir(&self.run_dir())
    }

    /// Where `run.save_evaluated` keeps the export evaluated at `at` environment steps (laid out
    /// as [`Self::best_policy_dir`]).
    pub fn evaluated_policy_dir(&self, at: u64) -> std::path::PathBuf {
        let dir = self.run_dir().join("checkpoints").join("evaluated");
        dir.join(format!("{at:09}"))
    }
}

impl Validate for TrainConfig {
    fn validate(&self, prefix: &str) -> Result<(), ConfigError> {
        self.run.validate(&join(prefix, "run"))?;
        self.env.validate(&join(prefix, "env"))?;
        self.learner.validate(&join(prefix, "learner"))?;
        self.extractor.validate(&join(prefix, "extractor"))?;
        self.replay.validate(&join(prefix, "replay"))?;
        self.perception_build
            .validate(&join(prefix, "perception_build"))?;
        let wants = match self.env.vision.observation {
            ObservationKind::Octree => "octree",
            ObservationKind::PointCloud => "pointnet1, pointnet2 or dp3",
            ObservationKind::None | ObservationKind::State | ObservationKind::EstimatedState => {
                "flat"
            }
        };
        let fits = matches!(
            (self.env.vision.observation, self.extractor.kind),
            (ObservationKind::Octree, ExtractorKind::Octree)
                | (
                    ObservationKind::PointCloud,
                    ExtractorKind::Pointnet1 | ExtractorKind::Pointnet2 | ExtractorKind::Dp3
                )
                | (
                    ObservationKind::None
                        | ObservationKind::State
                        | ObservationKind::EstimatedState,
                    ExtractorKind::Flat
                )
        );
        if !fits {
            return Err(ConfigError::invalid(
                join(prefix, "extractor.kind"),
                format!("{:?}", self.extractor.kind).to_lowercase(),
                format!(
                    "must be {wants} for env.vision.observation = {:?}",
                    self.env.vision.observation
                ),
            ));
        }
        if self.extractor.kind.uses_points() && self.extractor.colour != self.env.vision.color {
            return Err(ConfigError::invalid(
                join(prefix, "extractor.colour"),
                self.extractor.colour,
                format!(
                    "must equal env.vision.color = {} (the points' channels)",
                    self.env.vision.color
                ),
            ));
        }
        if self.learner.teacher.is_some() && !self.env.vision.privileged_critic {
            return Err(ConfigError::invalid(
                join(prefix, "learner.teacher"),
                "set",
                "needs env.vision.privileged_critic = true (the teacher reads the true object state)",
            ));
        }
        if self.env.vision.privileged_critic && self.learner.share_features_extractor {
            return Err(ConfigError::invalid(
                join(prefix, "learner.share_features_extractor"),
                true,
                "must be false with env.vision.privileged_critic (the critics read the privileged state through their own extractor)",
            ));
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests;
