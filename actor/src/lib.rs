//! The headless lunar grasping simulator and the acting loop.

pub mod curriculum;
pub mod robot;
pub mod sim;
pub mod vision;
