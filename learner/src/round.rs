//! A training round: `gradient_steps` updates of the configured algorithm (TQC, SAC or TD3)
//! on batches from the replay service, summarised as SB3's `train/*` metrics. The algorithms
//! depend on the agent; this module, above both, picks one.

use anyhow::Result;
use serde::Serialize;
use tch::Tensor;
use transport::BatchSource;
use types::config::learner::Algo;

use crate::agent::{Agent, StepStats};
use crate::batch::{collate, scalar, Batch};
use crate::{sac, td3, tqc};

/// Means over a training round, named like SB3's `train/*` metrics.
#[derive(Clone, Debug, Default, PartialEq, Serialize)]
pub struct TrainStats {
    pub actor_loss: f64,
    pub critic_loss: f64,
    pub ent_coef: f64,
    pub ent_coef_loss: f64,
    pub learning_rate: f64,
    pub n_updates: u64,
    /// Means of the steps' [`StepStats::diagnostics`], by metric name.
    pub diagnostics: Vec<(&'static str, f64)>,
}

impl Agent {
    /// A training round: `gradient_steps` updates on batches from `source`, at the learning rate
    /// of `num_timesteps` (the environment steps consumed so far).
    pub fn train(
        &mut self,
        source: &mut dyn BatchSource,
        gradient_steps: usize,
        num_timesteps: u64,
    ) -> Result<TrainStats> {
        let lr = self.cfg.learning_rate_at(num_timesteps);
        self.set_learning_rate(lr);
        let mut steps = Vec::with_capacity(gradient_steps);
        for _ in 0..gradient_steps {
            let transitions = source.sample(self.cfg.batch_size)?;
            let batch = collate(&transitions, self.action_dim() as usize, self.device)?;
            steps.push(self.update(&batch));
        }
        Ok(summarise(&steps, lr, self.n_updates))
    }

    /// One gradient step of the configured algorithm.
    pub fn update(&mut self, batch: &Batch) -> StepStats {
        match self.cfg.algo {
            Algo::Tqc => tqc::update(self, batch),
            Algo::Sac => sac::update(self, batch),
            Algo::Td3 => td3::update(self, batch),
        }
    }
}

fn summarise(steps: &[StepStats], lr: f64, n_updates: u64) -> TrainStats {
    let mean = |xs: Vec<&Tensor>| {
        if xs.is_empty() {
            0.0
        } else {
            xs.iter().map(|t| scalar(t)).sum::<f64>() / xs.len() as f64
        }
    };
    TrainStats {
        critic_loss: mean(steps.iter().map(|s| &s.critic_loss).collect()),
        actor_loss: mean(steps.iter().filter_map(|s| s.actor_loss.as_ref()).collect()),
        ent_coef: mean(steps.iter().filter_map(|s| s.ent_coef.as_ref()).collect()),
        ent_coef_loss: mean(
            steps
                .iter()
                .filter_map(|s| s.ent_coef_loss.as_ref())
                .collect(),
        ),
        learning_rate: lr,
        n_updates,
        diagnostics: steps
            .first()
            .map(|first| {
                let names = first.diagnostics.iter().map(|(name, _)| *name);
                names
                    .enumerate()
                    .map(|(i, name)| {
                        (
                            name,
                            mean(
                                steps
                                    .iter()
                                    .filter_map(|s| s.diagnostics.get(i).map(|d| &d.1))
                                    .collect(),
                            ),
                        )
                    })
                    .collect()
            })
            .unwrap_or_default(),
    }
}
