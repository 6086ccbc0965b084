//! The networks both the actor (inference) and the learner (training) use.

pub mod dp3;
pub mod extractor;
pub mod layers;
pub mod octree_cnn;
pub mod octree_index;
pub mod pointnet;
pub mod pointnet_pretrain;
pub mod synthetic;
pub mod mlp;
pub mod policy;
