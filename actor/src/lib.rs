//! The headless lunar grasping simulator and the acting loop.

pub mod robot;
pub mod sim;
pub mod vision;
