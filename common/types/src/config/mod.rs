//! Configuration, read from TOML, with the thesis' values as defaults.
//!
//! Every section validates itself; a bad value fails at start with a [`ConfigError`]
//! naming the field (dotted path) and the allowed range.

use thiserror::Error;

/// A configuration value outside its allowed range, or a file that does not parse.
#[derive(Debug, Error, PartialEq)]
pub enum ConfigError {
    #[error("invalid config value `{field}` = {value}: {expected}")]
    Invalid {
        field: String,
        value: String,
        expected: String,
    },
    #[error("cannot parse config: {0}")]
    Parse(String),
}

impl ConfigError {
    pub fn invalid(
        field: impl Into<String>,
        value: impl std::fmt::Display,
        expected: impl Into<String>,
    ) -> Self {
        Self::Invalid {
            field: field.into(),
            value: value.to_string(),
            expected: expected.into(),
        }
    }
}

/// Checks of a config section. `prefix` is the section's dotted path, e.g. `env.camera`.
pub trait Validate {
    fn validate(&self, prefix: &str) -> Result<(), ConfigError>;
}

/// Fails unless `lo <= value <= hi`.
pub fn check_range<T: PartialOrd + std::fmt::Display>(
    prefix: &str,
    name: &str,
    value: T,
    lo: T,
    hi: T,
) -> Result<(), ConfigError> {
    if value >= lo && value <= hi {
        Ok(())
    } else {
        Err(ConfigError::invalid(
            join(prefix, name),
            &value,
            format!("must be in [{lo}, {hi}]"),
        ))
    }
}

/// `prefix.name`, or `name` at the top level.
pub fn join(prefix: &str, name: &str) -> String {
    if prefix.is_empty() {
        name.to_string()
    } else {
        format!("{prefix}.{name}")
    }
}

/// Parses a TOML document into `T` (missing fields take defaults) and validates it.
/// Unknown fields are errors, so typos do not silently fall back to defaults.
pub fn from_toml<T: serde::de::DeserializeOwned + Validate>(text: &str) -> Result<T, ConfigError> {
    let value: T = toml::from_str(text).map_err(|e| ConfigError::Parse(e.to_string()))?;
    value.validate("")?;
    Ok(value)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn range_error_names_the_field() {
        let e = check_range("env.camera", "width", 0, 16, 1024).unwrap_err();
        assert_eq!(
            e.to_string(),
            "invalid config value `env.camera.width` = 0: must be in [16, 1024]"
        );
    }
}
pub mod auth;
pub mod env;
pub mod extractor;
pub mod learner;
pub mod perception_build;
pub mod replay;
pub mod train;
pub mod vision;
