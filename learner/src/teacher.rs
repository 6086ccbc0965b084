//! Distilling a privileged teacher into the policy: DAgger (Ross et al. 2011) on the
//! distributed service. The actors run the student (the policy being trained, which sees only
//! proprioception and the perception network's estimate), so the replay buffer aggregates the
//! states the student visits; the teacher, a policy trained on the true object state
//! (`configs/state.toml`), labels each sampled state from the frames' privileged tail
//! (`env.vision.privileged_critic`); the student maximises the likelihood of those labels.

use std::path::Path;

use anyhow::{ensure, Context, Result};
use common::nn::extractor::{ObsBatch, VisualBatch};
use common::nn::policy::{Actor, Policy};
use tch::{Device, Kind, Tensor};

/// A frozen policy export and the columns of the observation vector it reads.
pub struct Teacher {
    policy: Policy,
    columns: Tensor,
}

/// A teacher action this close to ±1 is moved inside, so its pre-squash value stays finite
/// (atanh(0.999) = 3.8).
const ACTION_BOUND: f64 = 0.999;

impl Teacher {
    /// Loads the export `file`; `columns` of the learner's observation vector are its input.
    pub fn load(file: &Path, columns: &[i64], action_dim: i64, device: Device) -> Result<Self> {
        let bytes = std::fs::read(file)
            .with_context(|| format!("learner.teacher: cannot read {}", file.display()))?;
        let policy = Policy::from_safetensors(&bytes, device)
            .with_context(|| format!("learner.teacher: {}", file.display()))?;
        Self::new(policy, columns, action_dim)
    }

    pub fn new(policy: Policy, columns: &[i64], action_dim: i64) -> Result<Self> {
        let wants = policy.actor.extractor.features_dim();
        ensure!(
            wants == columns.len() as i64 && policy.meta.action_dim == action_dim,
            "learner.teacher: a policy on {wants} values with {} actions, but the frames give it {} \
             values and the task has {action_dim} actions (a teacher is a `state` policy)",
            policy.meta.action_dim,
            columns.len()
        );
        let device = policy.var_store().device();
        Ok(Self {
            policy,
            columns: Tensor::from_slice(columns).to_device(device),
        })
    }

    /// The teacher's deterministic actions at the batch's states: [B, A].
    pub fn actions(&self, obs: &ObsBatch) -> Tensor {
        let view = ObsBatch {
            vector: obs.vector.index_select(1, &self.columns),
            visual: VisualBatch::None,
        };
        self.policy.act(&view, None)
    }
}

/// DAgger's loss for a squashed-Gaussian student: the mean over the batch of the negative
/// log-likelihood of the teacher's pre-squash action `atanh(a_teacher)` under the student's
/// Gaussian, without the constant `log sqrt(2 pi)` and tanh-correction terms. It trains the
/// mean towards the teacher and the standard deviation towards the remaining error.
pub fn imitation_loss(student: &Actor, features: &Tensor, teacher_actions: &Tensor) -> Tensor {
    let (mean, log_std) = student.mean_log_std(features);
    let target = teacher_actions.clamp(-ACTION_BOUND, ACTION_BOUND).atanh();
    let nll = match log_std {
        Some(log_std) => (&target - &mean).square() / (log_std.exp().square() * 2.0) + log_std,
        // A deterministic head: the squared error.
        None => (&target - &mean).square(),
    };
    nll.sum_dim_intlist(-1, false, Kind::Float)
        .mean(Kind::Float)
}

#[cfg(test)]
mod tests {
    use super::*;
    use common::nn::policy::{ActorKind, ExtractorSpec, PolicyMeta, EXPORT_FORMAT};

    fn policy(inputs: i64) -> Policy {
        Policy::new(
            PolicyMeta {
                format: EXPORT_FORMAT,
                algo: "tqc".into(),
                kind: ActorKind::SquashedGaussian,
                action_dim: 2,
                net_arch: vec![8],
                extractor: ExtractorSpec::flat(inputs),
            },
            Device::Cpu,
        )
        .unwrap()
    }

    /// The teacher reads only its columns: its labels equal its own actions on those values,
    /// whatever the other columns (the student's estimate) hold.
    #[test]
    fn teacher_labels_come_from_its_columns() {
        tch::manual_seed(1);
        let own = policy(2);
        let direct = |v: &Tensor| {
            own.act(
                &ObsBatch {
                    vector: v.shallow_clone(),
                    visual: VisualBatch::None,
                },
                None,
            )
        };
        let x = Tensor::randn([3, 4], (Kind::Float, Device::Cpu));
        let expected = direct(&x.index_select(1, &Tensor::from_slice(&[0i64, 3])));
        let teacher = Teacher::new(own, &[0, 3], 2).unwrap();
        let obs = ObsBatch {
            vector: x.copy(),
            visual: VisualBatch::None,
        };
        assert!(teacher.actions(&obs).equal(&expected));
        let _ = obs.vector.narrow(1, 1, 2).fill_(7.0);
        assert!(teacher.actions(&obs).equal(&expected));
        assert!(
            Teacher::new(policy(2), &[0, 1, 2], 2).is_err(),
            "width mismatch"
        );
        assert!(
            Teacher::new(policy(2), &[0, 1], 3).is_err(),
            "action mismatch"
        );
    }

    /// The loss on hand-computed values: the student's mean and log-std set through its
    /// output biases (weights zeroed), so they are known exactly.
    #[test]
    fn imitation_loss_on_hand_computed_values() {
        let p = policy(1);
        tch::no_grad(|| {
            for (name, t) in p.var_store().variables() {
                let _ = t.shallow_clone().zero_();
                let bias = match name.as_str() {
                    "mu.bias" => Some([0.5f32, 0.0]),
                    "log_std.bias" => Some([0.0f32, 2.0f32.ln()]),
                    _ => None,
                };
                if let Some(b) = bias {
                    let _ = t.shallow_clone().copy_(&Tensor::from_slice(&b));
                }
            }
        });
        let features = Tensor::zeros([1, 1], (Kind::Float, Device::Cpu));
        let teacher = Tensor::from_slice(&[0.0f32, 3.0f32.tanh()]).view([1, 2]);
        // dim 0: (0 - 0.5)^2 / 2 + 0 = 0.125; dim 1: (3 - 0)^2 / (2 * 4) + ln 2 = 1.125 + 0.693.
        let loss = imitation_loss(&p.actor, &features, &teacher).double_value(&[]);
        let expected = 0.125 + 1.125 + 2.0f64.ln();
        assert!((loss - expected).abs() < 1e-4, "{loss} vs {expected}");
        // At ±1 the label is moved inside: finite.
        let saturated = Tensor::from_slice(&[1.0f32, -1.0]).view([1, 2]);
        assert!(imitation_loss(&p.actor, &features, &saturated)
            .double_value(&[])
            .is_finite());
    }
}
