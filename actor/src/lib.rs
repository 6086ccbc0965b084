//! The headless lunar grasping simulator and the acting loop.

pub mod vision;
