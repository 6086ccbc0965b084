//! The headless lunar grasping simulator and the acting loop.

pub mod curriculum;
pub mod env;
pub mod robot;
pub mod scripted;
pub mod sim;
pub mod vision;
