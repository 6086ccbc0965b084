//! Types shared by two or more of the `actor`, `replay` and `learner` crates.

pub mod auth;
pub mod config;
pub mod curriculum;
pub mod logging;
#[cfg(feature = "nn")]
pub mod nn;
pub mod obs;
pub mod octree;
pub mod policy_export;
pub mod stats;
pub mod transport;
pub mod wire;
