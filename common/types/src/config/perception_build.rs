//! `[perception_build]`: the recipe `lunar-grasp train --build-perception` follows to build an
//! `estimated_state` run's perception network from scratch (docs/operations.md, "The perception
//! network"): a labelled dataset of oracle, noisy-oracle and random episodes and a first network
//! pre-trained on it, then the aggregation round — a second dataset of which a fraction of the
//! episodes aim where the first network puts the rock — and the network trained on that, which
//! the policy then trains with. The defaults are the shipped network's recipe.

use serde::{Deserialize, Serialize};

use super::{check_range, ConfigError, Validate};

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PerceptionBuildConfig {
    /// Labelled frames of the first dataset (`actor dataset --frames`).
    pub first_frames: usize,
    /// Gradient steps of the first network (`learner pretrain-perception --steps`).
    pub first_steps: usize,
    /// Labelled frames of the aggregation round's dataset.
    pub second_frames: usize,
    /// Gradient steps of the network the policy trains with.
    pub second_steps: usize,
    /// Fraction of the aggregation round's episodes in which the oracle aims where the first
    /// network puts the rock (`actor dataset --perceived-fraction`).
    pub perceived_fraction: f64,
    /// Environments collecting each dataset at once, one thread each.
    pub workers: usize,
    /// Keep each dataset after its network is trained (about 0.4 GB per 40k frames; for
    /// `learner eval-perception` or another pre-training); else it is removed then.
    pub keep_datasets: bool,
}

impl Default for PerceptionBuildConfig {
    fn default() -> Self {
        Self {
            first_frames: 40_000,
            first_steps: 4_000,
            second_frames: 160_000,
            second_steps: 12_000,
            perceived_fraction: 0.25,
            workers: 2,
            keep_datasets: false,
        }
    }
}

impl Validate for PerceptionBuildConfig {
    fn validate(&self, prefix: &str) -> Result<(), ConfigError> {
        // pretrain-perception holds out a tenth of the frames and needs 20 in all.
        check_range(prefix, "first_frames", self.first_frames, 20, 10_000_000)?;
        check_range(prefix, "second_frames", self.second_frames, 20, 10_000_000)?;
        check_range(prefix, "first_steps", self.first_steps, 1, 10_000_000)?;
        check_range(prefix, "second_steps", self.second_steps, 1, 10_000_000)?;
        check_range(
            prefix,
            "perceived_fraction",
            self.perceived_fraction,
            0.0,
            1.0,
        )?;
        check_range(prefix, "workers", self.workers, 1, 256)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::from_toml;

    #[test]
    fn defaults_are_the_shipped_recipe_and_ranges_name_the_field() {
        let d: PerceptionBuildConfig = from_toml("").unwrap();
        assert_eq!((d.first_frames, d.first_steps), (40_000, 4_000));
        assert_eq!((d.second_frames, d.second_steps), (160_000, 12_000));
        assert_eq!(d.perceived_fraction, 0.25);
        let e = from_toml::<PerceptionBuildConfig>("second_frames = 5").unwrap_err();
        assert!(e.to_string().contains("`second_frames` = 5"), "{e}");
        let e = PerceptionBuildConfig {
            perceived_fraction: 1.5,
            ..d
        }
        .validate("perception_build")
        .unwrap_err();
        assert!(
            e.to_string()
                .contains("`perception_build.perceived_fraction`"),
            "{e}"
        );
    }
}
