//! The teacher a run's config names (the policy's and critics' networks: `nets::configured`).

use anyhow::Result;
use nets::configured::stacked_columns;
use tch::Device;
use types::config::train::TrainConfig;
use types::obs::{ACTION_DIM, PROPRIO_DIM};

use crate::teacher::Teacher;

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
