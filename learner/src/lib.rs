//! The learner: TQC, SAC and TD3 on libtorch (tch), exact checkpoints, the Pendulum parity
//! check and the benchmarks.

pub mod adam;
pub mod agent;
#[cfg(test)]
mod approx;
pub mod batch;
pub mod bench;
pub mod buffer;
pub mod checkpoint;
pub mod critics;
pub mod device;
pub mod metrics;
pub mod networks;
pub mod octree_bench;
pub mod pendulum;
pub mod perception;
pub mod plot;
pub mod pointnet_pretrain;
pub mod report;
pub mod round;
pub mod sac;
pub mod stats;
pub mod summary;
pub mod td3;
pub mod teacher;
pub mod tqc;
pub mod train;
