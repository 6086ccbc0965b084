//! The headless lunar grasping simulator and the acting loop.

pub mod best;
pub mod curriculum;
pub mod dataset;
pub mod env;
pub mod evaluate;
pub mod record;
pub mod robot;
pub mod run;
pub mod scripted;
pub mod serve;
pub mod sim;
pub mod vision;
