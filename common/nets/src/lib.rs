//! The networks that actor inference and learner training share: feature extractors (octree
//! CNN, PointNet, DP3, flat), the policy and its export, the perception network.

pub mod configured;
pub mod deferred;
pub mod dp3;
pub mod extractor;
pub mod init;
pub mod layers;
pub mod mlp;
pub mod octree_cnn;
pub mod octree_index;
pub mod octree_kernels;
pub mod omp;
pub mod perception;
pub mod pointnet;
pub mod policy;
pub mod simd;
pub mod synthetic;
pub mod visual;
