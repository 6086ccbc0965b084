//! Distilling a privileged teacher into the policy: DAgger (Ross et al. 2011) on the
//! distributed service. The actors run the student (the policy being trained, which sees only
//! proprioception and the perception network's estimate), so the replay buffer aggregates the
//! states the student visits; the teacher, a policy trained on the true object state
//! (`configs/state.toml`), labels each sampled state from the frames' privileged tail
//! (`env.vision.privileged_critic`); the student maximises the likelihood of those labels.

use std::path::Path;

use anyhow::{ensure, Context, Result};
use nets::extractor::ObsBatch;
use nets::policy::{Actor, Policy};
use tch::{Device, Kind, Tensor};

/// A frozen policy export and the columns of the observation vector it reads.
pub struct Teacher {
    policy: Policy,
    columns: Tensor,
}

impl Teacher {
    /// Loads the export `file`; `columns` of the learner's observation vector are its input.
    pub fn load(file: &Path, columns: &[i64], action_dim: i64, device: Device) -> Result<Self> {
        let policy = Policy::load(file, device).context("learner.teacher")?;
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
        let view = ObsBatch::flat(obs.vector.index_select(1, &self.columns));
        self.policy.act(&view, None)
    }
}

/// DAgger's loss: the squared error of the student's deterministic action `tanh(mean)`
/// against the teacher's, summed over the action's dimensions and averaged over the batch.
/// In action space a saturated teacher action is a bounded target. (The Gaussian likelihood of
/// the teacher's pre-squash action, tried first, let a few overconfident rows — error over a
/// tiny standard deviation — steer the shared layers: the imitation error rose as training
/// went on.)
pub fn imitation_loss(student: &Actor, features: &Tensor, teacher_actions: &Tensor) -> Tensor {
    (student.deterministic(features) - teacher_actions)
        .square()
        .sum_dim_intlist(-1, false, Kind::Float)
        .mean(Kind::Float)
}

#[cfg(test)]
mod tests {
    use super::*;
    use nets::policy::{ActorKind, ExtractorSpec, PolicyMeta, EXPORT_FORMAT};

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
        let direct = |v: &Tensor| own.act(&ObsBatch::flat(v.shallow_clone()), None);
        let x = Tensor::randn([3, 4], (Kind::Float, Device::Cpu));
        let expected = direct(&x.index_select(1, &Tensor::from_slice(&[0i64, 3])));
        let teacher = Teacher::new(own, &[0, 3], 2).unwrap();
        let obs = ObsBatch::flat(x.copy());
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

    /// The loss on hand-computed values: the student's mean set through its output bias
    /// (weights zeroed), so its action is known exactly.
    #[test]
    fn imitation_loss_on_hand_computed_values() {
        let p = policy(1);
        tch::no_grad(|| {
            for (name, t) in p.var_store().variables() {
                let _ = t.shallow_clone().zero_();
                if name == "mu.bias" {
                    t.shallow_clone().copy_(&Tensor::from_slice(&[0.5f32, 0.0]));
                }
            }
        });
        let features = Tensor::zeros([1, 1], (Kind::Float, Device::Cpu));
        let teacher = Tensor::from_slice(&[0.0f32, 1.0]).view([1, 2]);
        // (tanh 0.5 - 0)^2 + (tanh 0 - 1)^2.
        let loss = imitation_loss(&p.actor, &features, &teacher).double_value(&[]);
        let expected = 0.5f64.tanh().powi(2) + 1.0;
        assert!((loss - expected).abs() < 1e-5, "{loss} vs {expected}");
    }
}
