//! The networks a run's config implies, for both ends: the learner builds them, and an actor
//! checks every policy export against [`policy_meta`] before it builds a network from it (an
//! export of another layout would fail inside a forward pass).
//!
//! With `env.vision.privileged_critic`, the policy's extractor reads each frame's vector
//! without its privileged tail (a flat policy: the proprioception and the estimate; a visual
//! one: the proprioception beside the visual part); the critics read the whole vector.

use anyhow::Result;
use types::config::learner::Algo;
use types::config::train::TrainConfig;
use types::obs::{ACTION_DIM, STACK};

use crate::policy::{ActorKind, ExtractorSpec, PolicyMeta, EXPORT_FORMAT};

/// The policy's extractor.
pub fn extractor_spec(cfg: &TrainConfig) -> Result<ExtractorSpec> {
    use types::config::extractor::ExtractorKind;
    let vision = &cfg.env.vision;
    let frame = vision.frame_vector_dim() as i64;
    let vector_dim = STACK as i64 * frame;
    let seen = stacked_columns(frame, 0..frame - vision.privileged_dim() as i64);
    Ok(match cfg.extractor.kind {
        ExtractorKind::Flat if vision.privileged_critic => ExtractorSpec::flat_columns(&seen),
        ExtractorKind::Flat => ExtractorSpec::flat(vector_dim),
        _ if vision.privileged_critic => ExtractorSpec::configured_columns(&cfg.extractor, &seen),
        _ => ExtractorSpec::configured(&cfg.extractor, vector_dim),
    })
}

/// The critics' extractor where it differs from the policy's: the whole vector, privileged
/// tail included (an asymmetric critic, Pinto et al. 2018).
pub fn critic_extractor_spec(cfg: &TrainConfig) -> Option<ExtractorSpec> {
    let vision = &cfg.env.vision;
    vision
        .privileged_critic
        .then(|| ExtractorSpec::flat((STACK * vision.frame_vector_dim()) as i64))
}

/// The description of the policy a learner with `algo`, `net_arch` and `extractor` exports.
pub fn meta(algo: Algo, net_arch: &[i64], extractor: ExtractorSpec, action_dim: i64) -> PolicyMeta {
    PolicyMeta {
        format: EXPORT_FORMAT,
        algo: algo.name().into(),
        kind: match algo {
            Algo::Td3 => ActorKind::Deterministic,
            Algo::Tqc | Algo::Sac => ActorKind::SquashedGaussian,
        },
        action_dim,
        net_arch: net_arch.to_vec(),
        extractor,
    }
}

/// The policy the run's config implies.
pub fn policy_meta(cfg: &TrainConfig) -> Result<PolicyMeta> {
    Ok(meta(
        cfg.learner.algo,
        &cfg.learner.net_arch,
        extractor_spec(cfg)?,
        ACTION_DIM as i64,
    ))
}

/// The columns `per_frame` (indices within one frame of `frame` values) of every stacked frame
/// of the observation vector, frame by frame.
pub fn stacked_columns(frame: i64, per_frame: impl Iterator<Item = i64> + Clone) -> Vec<i64> {
    (0..STACK as i64)
        .flat_map(|f| per_frame.clone().map(move |c| f * frame + c))
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_preset_implies_the_policy_its_learner_exports_and_no_other_preset_s() {
        let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../configs");
        let mut metas = Vec::new();
        for name in ["quick", "baseline", "octree_e2e", "vision_fast"] {
            let cfg = TrainConfig::load(&dir.join(format!("{name}.toml"))).unwrap();
            let m = policy_meta(&cfg).unwrap();
            assert_eq!(m.mismatch(&m), None, "{name}");
            metas.push((name, m));
        }
        for (a, ma) in &metas {
            for (b, mb) in &metas {
                if a != b && ma != mb {
                    assert!(ma.mismatch(mb).is_some(), "{a} vs {b}");
                }
            }
        }
    }
}
