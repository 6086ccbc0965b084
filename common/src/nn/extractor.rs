//! Feature extractors: observation batch -> feature tensor.

use tch::Tensor;

/// A batch of observations in the form the extractors consume.
pub struct ObsBatch {
    /// Proprioception of the stacked frames, newest first, concatenated: [B, STACK * PROPRIO_DIM];
    /// or the flat state for tasks without vision: [B, D].
    pub vector: Tensor,
    pub visual: VisualBatch,
}

/// Visual part of an [`ObsBatch`], one entry per stacked frame (newest first).
pub enum VisualBatch {
    None,
    Octree(Vec<crate::octree::Octree>),
    Points { xyz: Tensor, rgb: Option<Tensor> },
}

/// Maps an observation batch to features for the actor and critic heads.
pub trait FeatureExtractor: Send {
    fn features_dim(&self) -> i64;
    fn forward(&self, obs: &ObsBatch) -> Tensor;
}
