//! Sampled transitions as tensors, and the seeded noise generator of the updates.

use anyhow::{bail, Result};
use nets::extractor::ObsBatch;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};
use serde::{Deserialize, Serialize};
use tch::{Device, Tensor};
use types::obs::{Observation, Transition, DEMO_POLICY_VERSION};

/// A training batch: `actions` [B, A], `rewards`, `terminated` and `demo` [B, 1] (float 0/1;
/// `demo`: the scripted oracle chose the action).
pub struct Batch {
    pub obs: ObsBatch,
    pub actions: Tensor,
    pub rewards: Tensor,
    pub terminated: Tensor,
    pub demo: Tensor,
    pub next_obs: ObsBatch,
}

impl Batch {
    pub fn len(&self) -> i64 {
        self.actions.size()[0]
    }
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

/// Collates transitions into tensors on `device`. Only truncation-free terminal states cut the
/// bootstrap: `terminated` is kept, `truncated` is not a done flag. Tasks with fewer than
/// `ACTION_DIM` action dimensions use the leading `action_dim` entries of `Transition::action`.
pub fn collate(transitions: &[Transition], action_dim: usize, device: Device) -> Result<Batch> {
    if transitions.is_empty() {
        bail!("empty batch");
    }
    let b = transitions.len() as i64;
    let mut actions = Vec::with_capacity(transitions.len() * action_dim);
    let mut rewards = Vec::with_capacity(transitions.len());
    let mut terminated = Vec::with_capacity(transitions.len());
    let mut demo = Vec::with_capacity(transitions.len());
    let flag = |b: bool| if b { 1.0f32 } else { 0.0 };
    for t in transitions {
        actions.extend_from_slice(&t.action[..action_dim]);
        rewards.push(t.reward);
        terminated.push(flag(t.terminated));
        demo.push(flag(t.policy_version == DEMO_POLICY_VERSION));
    }
    let col = |v: Vec<f32>| Tensor::from_slice(&v).view([b, 1]).to_device(device);
    Ok(Batch {
        obs: obs_batch(transitions.iter().map(|t| &t.obs), device)?,
        actions: Tensor::from_slice(&actions)
            .view([b, action_dim as i64])
            .to_device(device),
        rewards: col(rewards),
        terminated: col(terminated),
        demo: col(demo),
        next_obs: next_obs_batch(transitions, device)?,
    })
}

/// The next observations, built to follow the observations: a network that has encoded the
/// frames of s encodes only the new frame of each s' (`ObsBatch::following`).
fn next_obs_batch(transitions: &[Transition], device: Device) -> Result<ObsBatch> {
    let obs: Vec<&Observation> = transitions.iter().map(|t| &t.obs).collect();
    let next: Vec<&Observation> = transitions.iter().map(|t| &t.next_obs).collect();
    Ok(ObsBatch::following(&next, &obs, device)?)
}

/// Stacks observations through the extractors' own collation (`ObsBatch::from_observations`).
pub fn obs_batch<'a>(
    obs: impl ExactSizeIterator<Item = &'a Observation>,
    device: Device,
) -> Result<ObsBatch> {
    let obs: Vec<&Observation> = obs.collect();
    Ok(ObsBatch::from_observations(&obs, device)?)
}

/// Standard-normal noise from a seeded ChaCha stream (not torch's global generator), so a
/// checkpoint can hold its exact position and CPU and CUDA runs draw the same numbers.
#[derive(Clone, Debug)]
pub struct NoiseRng {
    rng: ChaCha8Rng,
}

/// A [`NoiseRng`]'s position, for checkpoints (`word_pos` as a decimal string: it is a u128).
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct RngState {
    pub seed: [u8; 32],
    pub stream: u64,
    pub word_pos: String,
}

impl NoiseRng {
    pub fn new(seed: u64) -> Self {
        Self {
            rng: ChaCha8Rng::seed_from_u64(seed),
        }
    }

    pub fn normal(&mut self, shape: [i64; 2], device: Device) -> Tensor {
        let n = (shape[0] * shape[1]) as usize;
        let v: Vec<f32> = (0..n)
            .map(|_| StandardNormal.sample(&mut self.rng))
            .collect();
        Tensor::from_slice(&v).view(shape).to_device(device)
    }

    pub fn state(&self) -> RngState {
        RngState {
            seed: self.rng.get_seed(),
            stream: self.rng.get_stream(),
            word_pos: self.rng.get_word_pos().to_string(),
        }
    }

    pub fn from_state(s: &RngState) -> Result<Self> {
        let mut rng = ChaCha8Rng::from_seed(s.seed);
        rng.set_stream(s.stream);
        rng.set_word_pos(s.word_pos.parse()?);
        Ok(Self { rng })
    }
}

/// A scalar float tensor's value (a float for logs).
pub fn scalar(t: &Tensor) -> f64 {
    t.double_value(&[])
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::sync::Arc;
    use types::obs::{Frame, Visual};

    fn transition(v: f32, terminated: bool) -> Transition {
        let f = |x: f32| {
            Arc::new(Frame {
                visual: Visual::None,
                vector: vec![x, x + 0.5],
            })
        };
        Transition {
            actor_id: 0,
            episode_id: 0,
            step: 0,
            policy_version: 0,
            obs: Observation {
                frames: vec![f(v), f(v - 1.0)],
            },
            action: [v, 2.0, 3.0, 4.0, 5.0],
            reward: v * 10.0,
            terminated,
            truncated: !terminated,
            next_obs: Observation {
                frames: vec![f(v + 1.0), f(v)],
            },
            stages: Default::default(),
        }
    }

    #[test]
    fn collate_stacks_frames_and_keeps_only_terminations() {
        let b = collate(
            &[transition(1.0, true), transition(2.0, false)],
            2,
            Device::Cpu,
        )
        .unwrap();
        assert_eq!(b.obs.vector.size(), vec![2, 4]);
        assert_eq!(
            Vec::<f32>::try_from(&b.obs.vector.get(1)).unwrap(),
            vec![2.0, 2.5, 1.0, 1.5]
        );
        assert_eq!(
            Vec::<f32>::try_from(&b.actions.flatten(0, 1)).unwrap(),
            vec![1.0, 2.0, 2.0, 2.0]
        );
        assert_eq!(
            Vec::<f32>::try_from(&b.terminated.flatten(0, 1)).unwrap(),
            vec![1.0, 0.0]
        );
        assert_eq!(
            Vec::<f32>::try_from(&b.rewards.flatten(0, 1)).unwrap(),
            vec![10.0, 20.0]
        );
        assert!(collate(&[], 2, Device::Cpu).is_err());
    }

    #[test]
    fn noise_state_round_trips() {
        let mut a = NoiseRng::new(7);
        let _ = a.normal([3, 5], Device::Cpu);
        let mut b = NoiseRng::from_state(&a.state()).unwrap();
        assert!(a
            .normal([4, 2], Device::Cpu)
            .equal(&b.normal([4, 2], Device::Cpu)));
    }
}
