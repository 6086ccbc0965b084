//! Feature-extractor settings (thesis Table 4.1 for the octree CNN, sections 5.4–5.5 for the
//! point-cloud encoders).

use std::path::PathBuf;

use serde::{Deserialize, Serialize};

use super::{check_range, join, ConfigError, Validate};

/// Which extractor turns observations into features.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ExtractorKind {
    /// No visual input: the observation vector is the feature vector (e.g. Pendulum).
    Flat,
    /// The O-CNN based octree CNN (the thesis' baseline).
    #[default]
    Octree,
    /// PointNet, approach 1: global encoder features -> two learnable layers.
    Pointnet1,
    /// PointNet, approach 2: global + point-wise features, mixed pooling, skip connection.
    Pointnet2,
    /// The 3D Diffusion Policy encoder.
    Dp3,
}

impl ExtractorKind {
    pub fn is_pointnet(self) -> bool {
        matches!(self, Self::Pointnet1 | Self::Pointnet2)
    }
    pub fn uses_points(self) -> bool {
        matches!(self, Self::Pointnet1 | Self::Pointnet2 | Self::Dp3)
    }
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ExtractorConfig {
    pub kind: ExtractorKind,
    /// Visual features per stacked frame (248 in Table 4.1).
    pub visual_dim: i64,
    /// Proprioceptive features per stacked frame (8 in Table 4.1).
    pub aux_dim: i64,
    /// Width of the learnable point-cloud layers (PointNet heads).
    pub hidden_dim: i64,
    /// Point clouds carry RGB as well as XYZ (point-cloud kinds; octrees always carry colour).
    pub colour: bool,
    /// Safetensors file with pre-trained PointNet encoder weights (never downloaded).
    pub pretrained: Option<PathBuf>,
    /// Keep the PointNet encoder fixed (the thesis froze its pre-trained encoder).
    pub freeze_encoder: bool,
    /// One extractor shared by actor and critics and trained by the actor loss only (the
    /// reference's rule); `false` gives the critics their own extractor, trained by the critic loss.
    pub shared: bool,
}

impl Default for ExtractorConfig {
    fn default() -> Self {
        Self {
            kind: ExtractorKind::Octree,
            visual_dim: 248,
            aux_dim: 8,
            hidden_dim: 256,
            colour: true,
            pretrained: None,
            freeze_encoder: false,
            shared: true,
        }
    }
}

impl Validate for ExtractorConfig {
    fn validate(&self, prefix: &str) -> Result<(), ConfigError> {
        check_range(prefix, "visual_dim", self.visual_dim, 1, 4096)?;
        check_range(prefix, "aux_dim", self.aux_dim, 1, 1024)?;
        check_range(prefix, "hidden_dim", self.hidden_dim, 1, 4096)?;
        if let Some(p) = &self.pretrained {
            if !self.kind.is_pointnet() {
                return Err(ConfigError::invalid(
                    join(prefix, "pretrained"),
                    p.display(),
                    "pre-trained weights exist only for kind = \"pointnet1\" or \"pointnet2\"",
                ));
            }
        }
        if self.freeze_encoder && !(self.kind.is_pointnet() && self.pretrained.is_some()) {
            return Err(ConfigError::invalid(
                join(prefix, "freeze_encoder"),
                true,
                "needs a PointNet kind and `pretrained` weights (a frozen random encoder cannot learn)",
            ));
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::from_toml;

    #[test]
    fn defaults_are_table_4_1_and_valid() {
        let c: ExtractorConfig = from_toml("").unwrap();
        assert_eq!(c, ExtractorConfig::default());
        assert_eq!(
            (c.kind, c.visual_dim, c.aux_dim),
            (ExtractorKind::Octree, 248, 8)
        );
    }

    #[test]
    fn parses_kinds_and_rejects_bad_values() {
        let c: ExtractorConfig = from_toml(
            "kind = \"pointnet2\"\npretrained = \"w.safetensors\"\nfreeze_encoder = true",
        )
        .unwrap();
        assert_eq!(c.kind, ExtractorKind::Pointnet2);
        let e = c.clone();
        assert!(e.validate("learner.extractor").is_ok());
        let bad = ExtractorConfig {
            visual_dim: 0,
            ..Default::default()
        };
        assert_eq!(
            bad.validate("learner.extractor").unwrap_err().to_string(),
            "invalid config value `learner.extractor.visual_dim` = 0: must be in [1, 4096]"
        );
        let bad = ExtractorConfig {
            freeze_encoder: true,
            kind: ExtractorKind::Dp3,
            ..Default::default()
        };
        assert!(bad
            .validate("x")
            .unwrap_err()
            .to_string()
            .contains("x.freeze_encoder"));
        let bad = ExtractorConfig {
            pretrained: Some("a".into()),
            ..Default::default()
        };
        assert!(bad
            .validate("")
            .unwrap_err()
            .to_string()
            .contains("`pretrained`"));
        assert!(from_toml::<ExtractorConfig>("kind = \"voxnet\"").is_err());
    }
}
