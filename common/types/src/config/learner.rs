//! Learner hyperparameters. Defaults are the thesis' Table 5.1 (TQC on the octree grasp task).

use serde::{Deserialize, Serialize};

use super::{check_range, join, ConfigError, Validate};

/// The off-policy algorithm.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Algo {
    #[default]
    Tqc,
    Sac,
    Td3,
}

impl Algo {
    pub fn name(self) -> &'static str {
        match self {
            Algo::Tqc => "tqc",
            Algo::Sac => "sac",
            Algo::Td3 => "td3",
        }
    }
}

impl std::str::FromStr for Algo {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s.to_ascii_lowercase().as_str() {
            "tqc" => Ok(Algo::Tqc),
            "sac" => Ok(Algo::Sac),
            "td3" => Ok(Algo::Td3),
            other => Err(format!("unknown algorithm `{other}` (tqc, sac or td3)")),
        }
    }
}

/// How the learning rate evolves with `progress_remaining = 1 - num_timesteps / total_timesteps`.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum LrSchedule {
    Constant,
    /// `learning_rate * progress_remaining` (rl-baselines3-zoo's `lin_<lr>`), reaching 0 at the end.
    #[default]
    Linear,
}

/// When gradient steps happen: every `train_freq` environment steps or episodes.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum TrainFreqUnit {
    Step,
    #[default]
    Episode,
}

/// TQC's distributional critics.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct TqcConfig {
    pub n_quantiles: i64,
    /// Top quantiles dropped per critic from the pooled target atoms.
    pub top_quantiles_to_drop_per_net: i64,
}

impl Default for TqcConfig {
    fn default() -> Self {
        Self {
            n_quantiles: 25,
            top_quantiles_to_drop_per_net: 3,
        }
    }
}

/// TD3's delayed policy updates and target policy smoothing (SB3 defaults).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Td3Config {
    pub policy_delay: u32,
    pub target_policy_noise: f64,
    pub target_noise_clip: f64,
}

impl Default for Td3Config {
    fn default() -> Self {
        Self {
            policy_delay: 2,
            target_policy_noise: 0.2,
            target_noise_clip: 0.5,
        }
    }
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct LearnerConfig {
    pub algo: Algo,
    pub seed: u64,
    /// Initial learning rate of every optimiser (actor, critics, entropy coefficient).
    pub learning_rate: f64,
    pub lr_schedule: LrSchedule,
    /// Length of the run; the linear schedule reaches 0 here.
    pub total_timesteps: u64,
    pub batch_size: usize,
    pub buffer_size: usize,
    /// Environment steps of uniformly random actions before the first gradient step.
    pub learning_starts: u64,
    pub train_freq: u32,
    pub train_freq_unit: TrainFreqUnit,
    /// Gradient steps per training round (every `train_freq` steps or episodes).
    pub gradient_steps: u32,
    pub gamma: f64,
    /// Polyak coefficient of the target networks.
    pub tau: f64,
    /// Target networks are updated every this many gradient steps (SAC, TQC).
    pub target_update_interval: u32,
    /// Hidden layers of the actor and of each critic.
    pub net_arch: Vec<i64>,
    pub n_critics: i64,
    /// Std of the Gaussian exploration noise added to actions (0: none).
    pub action_noise_std: f64,
    /// Learn the entropy coefficient (SAC, TQC); otherwise it stays at `ent_coef_init`.
    pub ent_coef_auto: bool,
    pub ent_coef_init: f64,
    /// Target entropy of the automatic entropy coefficient; `None`: -dim(A).
    pub target_entropy: Option<f64>,
    /// Behaviour cloning of demonstrations (`run.demo_fraction`) in the actor loss, filtered by
    /// the critic (Nair et al. 2018's Q-filter: only where Q(s, a_demo) > Q(s, pi(s))) and
    /// weighted by mean |Q| as TD3+BC (Fujimoto & Gu 2021) does, so this coefficient does not
    /// depend on the reward scale: `bc_coef * mean|Q| * mean_demo ||mu(s) - a_demo||^2`.
    /// 0 (the thesis): pure TQC.
    pub bc_coef: f64,
    /// A privileged teacher to distil into the policy: a policy export trained on the true
    /// object state (`configs/state.toml`). The actors run the student, the replay buffer
    /// aggregates what it visits, and the teacher labels every sampled state from the frames'
    /// privileged tail (`env.vision.privileged_critic`). With `bc_coef = 0` the actor step
    /// maximises the likelihood of the teacher's actions instead of the RL objective (DAgger,
    /// Ross et al. 2011; the critics still train, for the logged values); with `bc_coef > 0`
    /// the teacher's actions replace the demonstrations' as the Q-filtered cloning targets, on
    /// every sampled state, beside the RL objective (kickstarting, Schmitt et al. 2018). A
    /// relative path is relative to the config file. `None`: no teacher.
    pub teacher: Option<std::path::PathBuf>,
    /// A warm start: a policy export whose weights initialise the policy (same `net_arch`,
    /// action and input widths), e.g. a `state` policy for a vision run, which reads the
    /// perception's estimate where the `state` policy read the true object state. Used when a
    /// run starts, not when it resumes. A relative path is relative to the config file.
    /// `None`: random initial weights.
    pub init_policy: Option<std::path::PathBuf>,
    /// Gradient steps at the start of a run in which only the critics learn: the policy and
    /// the entropy coefficient keep their values, so a warm-started policy is not moved by
    /// untrained critics (nor the coefficient driven by a policy that cannot respond). 0: none.
    pub critic_warmup_steps: u64,
    /// Polyak averaging of the policy (Polyak & Juditsky 1992): after every actor step the
    /// averaged weights move this fraction of the way to the actor's, and the averaged policy
    /// is the one exported (what the actors run, evaluations score and checkpoints keep); the
    /// actor's own weights go on learning. 0: the actor's own weights are exported.
    pub policy_average_tau: f64,
    /// Weight of the penalty `mean(mu^2)` on the policy's pre-squash means in the actor loss
    /// (the first SAC implementations': rlkit's `policy_mean_reg_weight` = 1e-3, Haarnoja et
    /// al. 2018's code 0.5e-3): keeps the means off tanh's flat tails. 0: none (SB3).
    pub policy_mean_reg: f64,
    /// Weight of the penalty `mean(log_std^2)` on the policy's log-stds in the actor loss
    /// (rlkit's `policy_std_reg_weight` = 1e-3). 0: none.
    pub policy_std_reg: f64,
    /// One feature extractor owned by the actor, critics get detached features (the reference);
    /// `false`: the critics own a second extractor trained by the critic loss.
    pub share_features_extractor: bool,
    /// On the CPU, the octree convolutions' backward pass sends each pooled value's gradient
    /// to the one child it came from (`nets::octree_kernels`, 8x less arithmetic than libtorch's
    /// conv3d backward, same gradients); `false`: libtorch's autograd (always so on a GPU).
    pub pooled_conv_backward: bool,
    pub adam_eps: f64,
    pub tqc: TqcConfig,
    pub td3: Td3Config,
}

impl Default for LearnerConfig {
    fn default() -> Self {
        Self {
            algo: Algo::Tqc,
            seed: 0,
            learning_rate: 2e-4,
            lr_schedule: LrSchedule::Linear,
            total_timesteps: 500_000,
            batch_size: 64,
            buffer_size: 50_000,
            learning_starts: 20_000,
            train_freq: 1,
            train_freq_unit: TrainFreqUnit::Episode,
            gradient_steps: 100,
            gamma: 0.99,
            tau: 4e-5,
            target_update_interval: 1,
            net_arch: vec![512, 512],
            n_critics: 2,
            action_noise_std: 0.025,
            bc_coef: 0.0,
            teacher: None,
            init_policy: None,
            critic_warmup_steps: 0,
            policy_average_tau: 0.0,
            policy_mean_reg: 0.0,
            policy_std_reg: 0.0,
            ent_coef_auto: true,
            ent_coef_init: 1.0,
            target_entropy: None,
            share_features_extractor: true,
            pooled_conv_backward: true,
            adam_eps: 1e-8,
            tqc: TqcConfig::default(),
            td3: Td3Config::default(),
        }
    }
}

impl LearnerConfig {
    /// The learning rate at `num_timesteps` of the run.
    pub fn learning_rate_at(&self, num_timesteps: u64) -> f64 {
        match self.lr_schedule {
            LrSchedule::Constant => self.learning_rate,
            LrSchedule::Linear => {
                let done = num_timesteps as f64 / self.total_timesteps as f64;
                self.learning_rate * (1.0 - done).max(0.0)
            }
        }
    }

    /// The entropy target for an action space of `action_dim` dimensions.
    pub fn target_entropy_for(&self, action_dim: i64) -> f64 {
        self.target_entropy.unwrap_or(-(action_dim as f64))
    }
}

impl Validate for TqcConfig {
    fn validate(&self, prefix: &str) -> Result<(), ConfigError> {
        check_range(prefix, "n_quantiles", self.n_quantiles, 1, 1000)?;
        check_range(
            prefix,
            "top_quantiles_to_drop_per_net",
            self.top_quantiles_to_drop_per_net,
            0,
            self.n_quantiles - 1,
        )
    }
}

impl Validate for Td3Config {
    fn validate(&self, prefix: &str) -> Result<(), ConfigError> {
        check_range(prefix, "policy_delay", self.policy_delay, 1, 1000)?;
        check_range(
            prefix,
            "target_policy_noise",
            self.target_policy_noise,
            0.0,
            10.0,
        )?;
        check_range(
            prefix,
            "target_noise_clip",
            self.target_noise_clip,
            0.0,
            10.0,
        )
    }
}

impl Validate for LearnerConfig {
    fn validate(&self, prefix: &str) -> Result<(), ConfigError> {
        check_range(prefix, "learning_rate", self.learning_rate, 1e-8, 1.0)?;
        check_range(prefix, "total_timesteps", self.total_timesteps, 1, u64::MAX)?;
        check_range(prefix, "batch_size", self.batch_size, 1, 1 << 20)?;
        check_range(prefix, "buffer_size", self.buffer_size, 1, 1 << 30)?;
        check_range(prefix, "train_freq", self.train_freq, 1, 1_000_000)?;
        check_range(prefix, "gradient_steps", self.gradient_steps, 1, 1_000_000)?;
        check_range(prefix, "gamma", self.gamma, 0.0, 1.0)?;
        check_range(prefix, "tau", self.tau, 0.0, 1.0)?;
        check_range(
            prefix,
            "target_update_interval",
            self.target_update_interval,
            1,
            1_000_000,
        )?;
        if self.net_arch.is_empty() {
            return Err(ConfigError::invalid(
                join(prefix, "net_arch"),
                "[]",
                "needs at least one hidden layer",
            ));
        }
        for (i, &width) in self.net_arch.iter().enumerate() {
            check_range(prefix, &format!("net_arch[{i}]"), width, 1, 1 << 16)?;
        }
        check_range(prefix, "n_critics", self.n_critics, 1, 100)?;
        if let (Some(t), false) = (&self.teacher, self.algo == Algo::Tqc) {
            return Err(ConfigError::invalid(
                join(prefix, "teacher"),
                t.display(),
                "is distilled by the TQC update only (algo = \"tqc\")",
            ));
        }
        check_range(prefix, "action_noise_std", self.action_noise_std, 0.0, 10.0)?;
        check_range(prefix, "bc_coef", self.bc_coef, 0.0, 1e3)?;
        check_range(
            prefix,
            "policy_average_tau",
            self.policy_average_tau,
            0.0,
            1.0,
        )?;
        check_range(prefix, "policy_mean_reg", self.policy_mean_reg, 0.0, 1e3)?;
        check_range(prefix, "policy_std_reg", self.policy_std_reg, 0.0, 1e3)?;
        if self.algo == Algo::Td3 && self.policy_mean_reg + self.policy_std_reg > 0.0 {
            return Err(ConfigError::invalid(
                join(prefix, "policy_mean_reg"),
                self.policy_mean_reg,
                "penalises the squashed-Gaussian policy of SAC and TQC only",
            ));
        }
        check_range(prefix, "ent_coef_init", self.ent_coef_init, 1e-12, 1e6)?;
        if let Some(t) = self.target_entropy {
            check_range(prefix, "target_entropy", t, -1e6, 1e6)?;
        }
        check_range(prefix, "adam_eps", self.adam_eps, 1e-16, 1.0)?;
        self.tqc.validate(&join(prefix, "tqc"))?;
        self.td3.validate(&join(prefix, "td3"))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::from_toml;

    #[test]
    fn defaults_are_table_5_1_and_valid() {
        let c: LearnerConfig = from_toml("").unwrap();
        assert_eq!(c, LearnerConfig::default());
        assert_eq!(
            (
                c.batch_size,
                c.buffer_size,
                c.learning_starts,
                c.gradient_steps
            ),
            (64, 50_000, 20_000, 100)
        );
        assert_eq!(
            (
                c.tqc.n_quantiles,
                c.tqc.top_quantiles_to_drop_per_net,
                c.n_critics
            ),
            (25, 3, 2)
        );
        assert_eq!(c.target_entropy_for(5), -5.0);
    }

    #[test]
    fn bad_values_name_the_field() {
        let e = from_toml::<LearnerConfig>("gamma = 1.5").unwrap_err();
        assert_eq!(
            e.to_string(),
            "invalid config value `gamma` = 1.5: must be in [0, 1]"
        );
        let e =
            from_toml::<LearnerConfig>("[tqc]\ntop_quantiles_to_drop_per_net = 25").unwrap_err();
        assert!(
            e.to_string()
                .contains("`tqc.top_quantiles_to_drop_per_net` = 25"),
            "{e}"
        );
        let e = from_toml::<LearnerConfig>("net_arch = [256, 0]").unwrap_err();
        assert!(e.to_string().contains("`net_arch[1]` = 0"), "{e}");
        let e = from_toml::<LearnerConfig>("batch_sise = 3").unwrap_err();
        assert!(matches!(e, ConfigError::Parse(_)), "{e}");
        let e =
            from_toml::<LearnerConfig>("algo = \"sac\"\nteacher = \"t.safetensors\"").unwrap_err();
        assert!(e.to_string().contains("`teacher`"), "{e}");
        let e = from_toml::<LearnerConfig>("algo = \"td3\"\npolicy_mean_reg = 0.1").unwrap_err();
        assert!(e.to_string().contains("`policy_mean_reg`"), "{e}");
        let e = from_toml::<LearnerConfig>("policy_std_reg = -1").unwrap_err();
        assert!(e.to_string().contains("`policy_std_reg`"), "{e}");
        let e = from_toml::<LearnerConfig>("policy_average_tau = 1.5").unwrap_err();
        assert!(e.to_string().contains("`policy_average_tau` = 1.5"), "{e}");
        let e = LearnerConfig::default().validate("learner").map(|_| ());
        assert!(e.is_ok());
        let bad = LearnerConfig {
            tau: -0.1,
            ..Default::default()
        };
        assert!(bad
            .validate("learner")
            .unwrap_err()
            .to_string()
            .contains("`learner.tau`"));
    }

    #[test]
    fn linear_schedule_reaches_zero() {
        let c = LearnerConfig {
            total_timesteps: 1000,
            ..Default::default()
        };
        assert_eq!(c.learning_rate_at(0), 2e-4);
        assert!((c.learning_rate_at(250) - 1.5e-4).abs() < 1e-15);
        assert_eq!(c.learning_rate_at(1000), 0.0);
        assert_eq!(c.learning_rate_at(2000), 0.0);
        let c = LearnerConfig {
            lr_schedule: LrSchedule::Constant,
            ..c
        };
        assert_eq!(c.learning_rate_at(999), 2e-4);
    }
}
