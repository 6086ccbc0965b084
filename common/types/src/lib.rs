//! What every process of a run agrees on, with no network dependencies: the run's
//! configuration, observations and transitions, the octree, the curriculum's bookkeeping, the
//! conversion to and from the v1 wire messages (prost and the direct sample-reply codec),
//! what a policy export must look like, and descriptive statistics.

pub mod backoff;
pub mod clock;
pub mod config;
pub mod curriculum;
pub mod logging;
pub mod malloc;
pub mod obs;
pub mod octree;
pub mod policy_export;
pub mod stats;
#[cfg(any(test, feature = "synthetic"))]
pub mod synthetic;
pub mod wire;
