//! The learner's state (networks, targets, optimisers, entropy coefficient, noise stream,
//! counters) and the pieces of a gradient step every algorithm shares; the algorithms
//! (`tqc`, `sac`, `td3`) build on it, and `round` drives them.

use anyhow::{Context, Result};
use nets::extractor::ObsBatch;
use nets::policy::{export_policy, Actor, ActorKind, ExtractorSpec, Policy, PolicyMeta};
use tch::{nn, Device, Kind, Tensor};
use types::config::learner::{Algo, LearnerConfig};

use crate::adam::Adam;
use crate::batch::NoiseRng;
use crate::critics::{polyak_update, Critics};
use crate::teacher::Teacher;

pub struct Agent {
    pub cfg: LearnerConfig,
    pub device: Device,
    pub meta: PolicyMeta,
    /// The actor and the extractor it owns (`extractor.*`): exactly what a policy export holds.
    pub actor_vs: nn::VarStore,
    pub actor: Actor,
    pub critic_vs: nn::VarStore,
    pub critic: Critics,
    /// The critics' extractor where it is not the actor's: an asymmetric critic (Pinto et al.
    /// 2018) that also reads privileged values the policy never sees.
    pub critic_extractor: Option<ExtractorSpec>,
    /// Target critics, always with their own extractor copy.
    pub critic_target_vs: nn::VarStore,
    pub critic_target: Critics,
    /// TD3 only.
    pub actor_target: Option<(nn::VarStore, Actor)>,
    /// The Polyak average of the policy (`learner.policy_average_tau > 0`): what is exported.
    pub policy_average: Option<nn::VarStore>,
    /// log of the entropy coefficient, [1] (SAC, TQC).
    pub log_ent_coef: Tensor,
    pub actor_opt: Adam,
    pub critic_opt: Adam,
    pub ent_coef_opt: Option<Adam>,
    /// Noise of the updates (policy samples, TD3's target smoothing).
    pub noise: NoiseRng,
    /// `learner.teacher`: the actor step distils it (DAgger) instead of the RL objective.
    pub teacher: Option<Teacher>,
    /// Gradient steps done.
    pub n_updates: u64,
    critic_params: Vec<Tensor>,
    critic_polyak: Vec<(Tensor, Tensor)>,
    actor_polyak: Vec<(Tensor, Tensor)>,
    average_polyak: Vec<(Tensor, Tensor)>,
}

/// One gradient step's losses (scalar tensors, read only when a round is summarised).
pub struct StepStats {
    pub critic_loss: Tensor,
    pub actor_loss: Option<Tensor>,
    pub ent_coef: Option<Tensor>,
    pub ent_coef_loss: Option<Tensor>,
    /// Further `train/*` values of this step (scalar tensors), by metric name.
    pub diagnostics: Vec<(&'static str, Tensor)>,
}

impl Agent {
    /// Fresh networks for `action_dim` actions; torch's global seed is set from `cfg.seed`.
    pub fn new(
        cfg: LearnerConfig,
        extractor: ExtractorSpec,
        action_dim: i64,
        device: Device,
    ) -> Result<Self> {
        Self::with_critic_extractor(cfg, extractor, None, action_dim, device)
    }

    /// [`Agent::new`] with critics that read the observation through `critic_extractor`
    /// instead of the actor's extractor (asymmetric actor-critic; needs
    /// `share_features_extractor = false`).
    pub fn with_critic_extractor(
        cfg: LearnerConfig,
        extractor: ExtractorSpec,
        critic_extractor: Option<ExtractorSpec>,
        action_dim: i64,
        device: Device,
    ) -> Result<Self> {
        use types::config::Validate;
        cfg.validate("learner")?;
        anyhow::ensure!(
            critic_extractor.is_none() || !cfg.share_features_extractor,
            "learner.share_features_extractor: an asymmetric critic needs its own extractor"
        );
        let critic_spec = critic_extractor
            .clone()
            .unwrap_or_else(|| extractor.clone());
        // The networks' initial weights come from the seed alone (not from torch's process-wide
        // generator, which other threads may draw from meanwhile).
        let _init = nets::init::Seeded::new(cfg.seed);
        let meta = nets::configured::meta(cfg.algo, &cfg.net_arch, extractor.clone(), action_dim);
        let kind = meta.kind;
        let actor_vs = nn::VarStore::new(device);
        let mut actor = Actor::new(&actor_vs.root(), &meta)?;
        let features_dim = actor.extractor.features_dim();
        let out_dim = if cfg.algo == Algo::Tqc {
            cfg.tqc.n_quantiles
        } else {
            1
        };
        let own = (!cfg.share_features_extractor).then_some(&critic_spec);
        let new_critics = |vs: &nn::VarStore, ext| {
            Critics::new(
                &vs.root(),
                features_dim,
                action_dim,
                &cfg.net_arch,
                cfg.n_critics,
                out_dim,
                ext,
            )
        };
        let critic_vs = nn::VarStore::new(device);
        let mut critic = new_critics(&critic_vs, own)?;
        let critic_target_vs = nn::VarStore::new(device);
        let critic_target = new_critics(&critic_target_vs, Some(&critic_spec))?;

        // Target critics track the critics and the extractor the critics read (SB3 Polyak-averages
        // `critic.parameters()`, which include the shared extractor).
        let actor_vars = actor_vs.variables();
        let critic_vars = critic_vs.variables();
        let critic_polyak = pair_by_name(&critic_target_vs, |name| {
            let from_actor = cfg.share_features_extractor && name.starts_with("extractor.");
            if from_actor {
                actor_vars.get(name)
            } else {
                critic_vars.get(name)
            }
        })?;
        let actor_target = match kind {
            ActorKind::Deterministic => {
                let vs = nn::VarStore::new(device);
                let a = Actor::new(&vs.root(), &meta)?;
                Some((vs, a))
            }
            ActorKind::SquashedGaussian => None,
        };
        let actor_polyak = match &actor_target {
            Some((vs, _)) => pair_by_name(vs, |name| actor_vars.get(name))?,
            None => Vec::new(),
        };
        // Made last: the variables it creates take no draws from the seeded initialisation
        // that the other networks' weights come from.
        let policy_average = (cfg.policy_average_tau > 0.0)
            .then(|| -> Result<_> {
                let vs = nn::VarStore::new(device);
                Actor::new(&vs.root(), &meta)?;
                Ok(vs)
            })
            .transpose()?;
        let average_polyak = match &policy_average {
            Some(vs) => pair_by_name(vs, |name| actor_vars.get(name))?,
            None => Vec::new(),
        };
        let all_polyak = critic_polyak.iter().chain(&actor_polyak);
        for (source, target) in all_polyak.chain(&average_polyak) {
            tch::no_grad(|| target.shallow_clone().copy_(source));
        }

        let lr = cfg.learning_rate_at(0);
        let named = |vs: &nn::VarStore| vs.variables().into_iter().collect::<Vec<_>>();
        // The octree CNN's own conv backward (`learner.pooled_conv_backward`): each optimiser
        // takes the records of the extractor whose weights it holds.
        let pooled = cfg.pooled_conv_backward;
        let actor_deferred = pooled.then(|| actor.extractor.defer_gradients()).flatten();
        let critic_deferred = pooled
            .then(|| critic.extractor.as_mut().and_then(|e| e.defer_gradients()))
            .flatten();
        let actor_opt = Adam::new(named(&actor_vs), lr, cfg.adam_eps).deferring(actor_deferred);
        let critic_opt = Adam::new(named(&critic_vs), lr, cfg.adam_eps).deferring(critic_deferred);
        let log_ent_coef = Tensor::from_slice(&[cfg.ent_coef_init.ln() as f32]).to_device(device);
        let learn_ent = cfg.ent_coef_auto && kind == ActorKind::SquashedGaussian;
        let log_ent_coef = log_ent_coef.set_requires_grad(learn_ent);
        let ent_coef_opt = learn_ent.then(|| {
            Adam::new(
                vec![("log_ent_coef".into(), log_ent_coef.shallow_clone())],
                lr,
                cfg.adam_eps,
            )
        });
        let critic_params = critic_vs.trainable_variables();
        Ok(Self {
            noise: NoiseRng::new(cfg.seed.wrapping_add(0x5EED)),
            teacher: None,
            cfg,
            device,
            meta,
            actor_vs,
            actor,
            critic_vs,
            critic,
            critic_extractor,
            critic_target_vs,
            critic_target,
            actor_target,
            policy_average,
            log_ent_coef,
            actor_opt,
            critic_opt,
            ent_coef_opt,
            n_updates: 0,
            critic_params,
            critic_polyak,
            actor_polyak,
            average_polyak,
        })
    }

    pub fn action_dim(&self) -> i64 {
        self.meta.action_dim
    }

    /// Sets the learning rate of every optimiser (once per training round, as SB3 does).
    pub fn set_learning_rate(&mut self, lr: f64) {
        self.actor_opt.lr = lr;
        self.critic_opt.lr = lr;
        if let Some(o) = &mut self.ent_coef_opt {
            o.lr = lr;
        }
    }

    /// Policy sample at the batch's observations: `(features, actions, log_prob [B, 1])`.
    pub(crate) fn sample_policy(&mut self, obs: &ObsBatch) -> (Tensor, Tensor, Tensor) {
        let features = self.actor.features(obs);
        self.sample_at(features)
    }

    /// [`Self::sample_policy`] and the actor's encoded distinct frames of `obs`, for
    /// [`Self::sample_policy_following`] on the next observations.
    pub(crate) fn sample_policy_keeping(
        &mut self,
        obs: &ObsBatch,
    ) -> ((Tensor, Tensor, Tensor), Option<Tensor>) {
        let (features, encoded) = self.actor.features_keeping(obs);
        (self.sample_at(features), encoded)
    }

    /// [`Self::sample_policy`] on a batch built by `ObsBatch::following` the one whose frames
    /// `earlier` holds, encoding only the frames that batch lacked (same actor weights).
    pub(crate) fn sample_policy_following(
        &mut self,
        obs: &ObsBatch,
        earlier: Option<&Tensor>,
    ) -> (Tensor, Tensor, Tensor) {
        let features = self.actor.features_following(obs, earlier);
        self.sample_at(features)
    }

    fn sample_at(&mut self, features: Tensor) -> (Tensor, Tensor, Tensor) {
        let b = features.size()[0];
        let noise = self.noise.normal([b, self.action_dim()], self.device);
        let (actions, log_prob) = self.actor.sample(&features, &noise);
        (features, actions, log_prob.view([-1, 1]))
    }

    /// The entropy coefficient for this step, read before its own update, and the update
    /// (SB3 order: `ent_coef = exp(log_ent_coef)`, then one Adam step on
    /// `-(log_ent_coef * (log_prob + target_entropy).detach()).mean()`).
    /// No update during `critic_warmup_steps`: the policy it would adapt to is held.
    pub(crate) fn entropy_step(&mut self, log_prob: &Tensor) -> (Tensor, Option<Tensor>) {
        let ent_coef = self.log_ent_coef.detach().exp();
        let warming_up = self.n_updates < self.cfg.critic_warmup_steps;
        let Some(opt) = self.ent_coef_opt.as_mut().filter(|_| !warming_up) else {
            return (ent_coef, None);
        };
        let target = self.cfg.target_entropy_for(self.meta.action_dim);
        let loss = -(&self.log_ent_coef * (log_prob + target).detach()).mean(Kind::Float);
        opt.minimise(&loss);
        (ent_coef, Some(loss.detach()))
    }

    /// One Adam step of the critics on `loss`.
    pub(crate) fn critic_step(&mut self, loss: &Tensor) {
        self.critic_opt.minimise(loss);
    }

    /// One Adam step of the actor on `loss`; `critic_forward` builds the loss with the critics
    /// frozen, so no critic weight gradients are computed. With the policy's `features` (SAC,
    /// TQC), [`Self::policy_regularization`] is added to it.
    /// During the first `critic_warmup_steps` gradient steps the loss is only computed (and
    /// logged): the policy keeps its weights.
    pub(crate) fn actor_step(
        &mut self,
        features: Option<&Tensor>,
        loss: impl FnOnce(&Self) -> Tensor,
    ) -> Tensor {
        crate::critics::set_requires_grad(&self.critic_params, false);
        let mut loss = loss(self);
        if let Some(penalty) = features.and_then(|f| self.policy_regularization(f)) {
            loss += penalty;
        }
        crate::critics::set_requires_grad(&self.critic_params, true);
        if self.n_updates >= self.cfg.critic_warmup_steps {
            self.actor_opt.minimise(&loss);
            polyak_update(&mut self.average_polyak, self.cfg.policy_average_tau);
        } else {
            self.actor_opt.discard_deferred();
        }
        loss.detach()
    }

    /// A warm start (`learner.init_policy`): the policy takes the weights of `policy`, an
    /// export of the same architecture (kind, `net_arch`, actions, input width); TD3's target
    /// actor too. Its input columns may differ (a `state` policy for an estimate of the state).
    pub fn warm_start(&mut self, policy: &Policy) -> Result<()> {
        let (theirs, ours) = (&policy.meta, &self.meta);
        anyhow::ensure!(
            theirs.kind == ours.kind
                && theirs.net_arch == ours.net_arch
                && theirs.action_dim == ours.action_dim
                && policy.actor.extractor.features_dim() == self.actor.extractor.features_dim(),
            "learner.init_policy: a {:?} policy of net_arch {:?} on {} values with {} actions; \
             this run's is a {:?} policy of net_arch {:?} on {} values with {} actions",
            theirs.kind,
            theirs.net_arch,
            policy.actor.extractor.features_dim(),
            theirs.action_dim,
            ours.kind,
            ours.net_arch,
            self.actor.extractor.features_dim(),
            ours.action_dim
        );
        let source = policy.var_store().variables();
        let pairs =
            pair_by_name(&self.actor_vs, |name| source.get(name)).context("learner.init_policy")?;
        tch::no_grad(|| -> Result<()> {
            for (src, mut dst) in pairs {
                anyhow::ensure!(
                    src.size() == dst.size(),
                    "learner.init_policy: shape {:?} where this run has {:?}",
                    src.size(),
                    dst.size()
                );
                dst.copy_(&src.to_device(self.device));
            }
            if let Some((vs, _)) = &mut self.actor_target {
                vs.copy(&self.actor_vs)?;
            }
            if let Some(vs) = &mut self.policy_average {
                vs.copy(&self.actor_vs)?;
            }
            Ok(())
        })
    }

    /// The end of a SAC / TQC step: the Polyak target update every `target_update_interval`
    /// gradient steps, the step counter, the step's statistics.
    pub(crate) fn finish_entropy_step(
        &mut self,
        critic_loss: Tensor,
        actor_loss: Tensor,
        ent_coef: Tensor,
        ent_coef_loss: Option<Tensor>,
    ) -> StepStats {
        #[allow(clippy::manual_is_multiple_of)] // is_multiple_of needs Rust 1.87 (MSRV 1.86)
        if self.n_updates % self.cfg.target_update_interval as u64 == 0 {
            self.polyak_critics();
        }
        self.n_updates += 1;
        StepStats {
            critic_loss: critic_loss.detach(),
            actor_loss: Some(actor_loss),
            ent_coef: Some(ent_coef),
            ent_coef_loss,
            diagnostics: Vec::new(),
        }
    }

    pub(crate) fn polyak_critics(&mut self) {
        polyak_update(&mut self.critic_polyak, self.cfg.tau);
    }

    pub(crate) fn polyak_actor(&mut self) {
        polyak_update(&mut self.actor_polyak, self.cfg.tau);
    }

    /// Actions in [-1, 1] from the current actor: sampled with `noise` ([B, A], standard
    /// normal) for SAC and TQC, `tanh(mean)` without it (and always for TD3).
    pub fn act(&self, obs: &ObsBatch, noise: Option<&Tensor>) -> Tensor {
        tch::no_grad(|| {
            let f = self.actor.features(obs);
            match (noise, self.meta.kind) {
                (Some(n), ActorKind::SquashedGaussian) => self.actor.sample(&f, n).0,
                _ => self.actor.deterministic(&f),
            }
        })
    }

    /// The first SAC implementations' penalty on the policy's distribution at `features`
    /// (`learner.policy_mean_reg * mean(mu^2) + learner.policy_std_reg * mean(log_std^2)`,
    /// differentiable), for the actor loss; `None` when both weights are 0.
    pub(crate) fn policy_regularization(&self, features: &Tensor) -> Option<Tensor> {
        let (mean_reg, std_reg) = (self.cfg.policy_mean_reg, self.cfg.policy_std_reg);
        if mean_reg == 0.0 && std_reg == 0.0 {
            return None;
        }
        let (mean, log_std) = self.actor.mean_log_std(features);
        let penalty = mean.square().mean(Kind::Float) * mean_reg;
        Some(match log_std {
            Some(log_std) => penalty + log_std.square().mean(Kind::Float) * std_reg,
            None => penalty,
        })
    }

    /// `train/*` diagnostics of the policy's distribution at a batch's `features`, given the
    /// `actions` and `log_prob` sampled there ([`policy_diagnostics`]).
    pub(crate) fn policy_diagnostics(
        &self,
        features: &Tensor,
        actions: &Tensor,
        log_prob: &Tensor,
    ) -> Vec<(&'static str, Tensor)> {
        tch::no_grad(|| {
            let (mean, log_std) = self.actor.mean_log_std(&features.detach());
            match log_std {
                Some(log_std) => policy_diagnostics(&mean, &log_std, actions, log_prob),
                None => Vec::new(),
            }
        })
    }

    /// The policy export (actor + extractor, with metadata) that actors load: the Polyak
    /// average of the policy where there is one.
    pub fn export_policy(&self) -> Result<Vec<u8>> {
        export_policy(
            self.policy_average.as_ref().unwrap_or(&self.actor_vs),
            &self.meta,
        )
    }
}

/// Where a squashed-Gaussian policy stands: `train/std` (the mean of `exp(log_std)`, SB3's
/// name), `train/entropy` (`-mean log_prob`, the estimate the entropy coefficient steers
/// towards `-action_dim`), and the shares of action components within 0.01 of the tanh bounds,
/// where the squashing's gradient has all but vanished: of the sampled actions
/// (`train/action_saturation`) and of the mean action `tanh(mean)` (`train/mean_action_saturation`).
pub fn policy_diagnostics(
    mean: &Tensor,
    log_std: &Tensor,
    actions: &Tensor,
    log_prob: &Tensor,
) -> Vec<(&'static str, Tensor)> {
    let at_bound = |a: &Tensor| a.abs().gt(SATURATED).to_kind(Kind::Float).mean(Kind::Float);
    vec![
        ("train/std", log_std.exp().mean(Kind::Float)),
        ("train/entropy", -log_prob.mean(Kind::Float)),
        ("train/action_saturation", at_bound(actions)),
        ("train/mean_action_saturation", at_bound(&mean.tanh())),
    ]
}

/// An action component beyond this magnitude counts as saturated (there tanh' < 0.02).
const SATURATED: f64 = 0.99;

/// For each variable of `target`, the source that `source_of` names: `(source, target)` pairs.
fn pair_by_name<'a>(
    target: &nn::VarStore,
    source_of: impl Fn(&str) -> Option<&'a Tensor>,
) -> Result<Vec<(Tensor, Tensor)>> {
    let mut vars: Vec<(String, Tensor)> = target.variables().into_iter().collect();
    vars.sort_by(|a, b| a.0.cmp(&b.0));
    vars.into_iter()
        .map(|(name, t)| {
            let s = source_of(&name)
                .with_context(|| format!("no source for target variable `{name}`"))?;
            Ok((s.shallow_clone(), t))
        })
        .collect()
}

#[cfg(test)]
mod tests;
