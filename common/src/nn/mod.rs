//! The networks both the actor (inference) and the learner (training) use.

pub mod dp3;
pub mod extractor;
pub mod layers;
pub mod mlp;
pub mod octree_cnn;
pub mod octree_index;
pub mod perception;
pub mod pointnet;
pub mod pointnet_pretrain;
pub mod policy;
pub mod synthetic;
