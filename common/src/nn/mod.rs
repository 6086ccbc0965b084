//! The networks both the actor (inference) and the learner (training) use.

pub mod extractor;
pub mod mlp;
pub mod policy;
