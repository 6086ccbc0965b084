//! The networks a run's config asks for beyond the policy itself: the policy's extractor
//! (under `env.vision.privileged_critic` it reads each frame without its privileged tail), the
//! critics' extractor where it differs (an asymmetric critic), and the teacher.

use anyhow::Result;
use nets::policy::ExtractorSpec;
use tch::Device;
use types::config::train::TrainConfig;
use types::obs::{ACTION_DIM, PROPRIO_DIM, STACK};

use crate::teacher::Teacher;

/// The extractor the run's config names. With `env.vision.privileged_critic`, the policy's
/// extractor reads each frame's vector without its privileged tail (a flat policy: the
/// proprioception and the estimate; a visual one: the proprioception beside the visual part).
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

/// The teacher of `learner.teacher`, reading each frame's proprioception and privileged tail
/// (the `state` observation's layout).
pub fn teacher(cfg: &TrainConfig, device: Device) -> Result<Option<Teacher>> {
    let Some(file) = &cfg.learner.teacher else {
        return Ok(None);
    };
    let vision = &cfg.env.vision;
    let frame = vision.frame_vector_dim() as i64;
    let privileged = frame - vision.privileged_dim() as i64;
    let columns = stacked_columns(frame, (0..PROPRIO_DIM as i64).chain(privileged..frame));
    Teacher::load(file, &columns, ACTION_DIM as i64, device).map(Some)
}

/// The columns `per_frame` (indices within one frame of `frame` values) of every stacked frame
/// of the observation vector, frame by frame.
fn stacked_columns(frame: i64, per_frame: impl Iterator<Item = i64> + Clone) -> Vec<i64> {
    (0..STACK as i64)
        .flat_map(|f| per_frame.clone().map(move |c| f * frame + c))
        .collect()
}

/// The critics' extractor where it differs from the policy's: the whole vector, privileged
/// tail included (an asymmetric critic, Pinto et al. 2018).
pub fn critic_extractor_spec(cfg: &TrainConfig) -> Option<ExtractorSpec> {
    let vision = &cfg.env.vision;
    vision
        .privileged_critic
        .then(|| ExtractorSpec::flat((STACK * vision.frame_vector_dim()) as i64))
}
