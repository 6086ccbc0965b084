//! Camera and observation settings (owned by the vision work; placeholder until it lands).

use serde::{Deserialize, Serialize};

use super::{ConfigError, Validate};

#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct VisionConfig {}

impl Validate for VisionConfig {
    fn validate(&self, _prefix: &str) -> Result<(), ConfigError> {
        Ok(())
    }
}
