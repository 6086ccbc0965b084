//! Camera and visual-observation settings; defaults are the reference's (drl_grasping).

use serde::{Deserialize, Serialize};

use super::{check_range, join, ConfigError, Validate};

/// What the visual part of a frame is.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ObservationKind {
    /// Octree of depth 4 with [nx, ny, nz, d, r, g, b] per leaf (the reference).
    #[default]
    Octree,
    /// A fixed-size point cloud (XYZ or XYZRGB).
    PointCloud,
    /// No visual input (proprioception only); nothing is rendered.
    None,
    /// No visual input; proprioception plus privileged simulator state of the nearest rock
    /// (see [`crate::obs::OBJECT_STATE_DIM`]). A sanity and quick-check setting: it removes
    /// perception from the problem, so it is not the thesis' vision-based task.
    State,
    /// The octree is rendered and the frozen perception network `perception` estimates the
    /// object state from it and the proprioception ([`crate::nn::perception`]); the frame
    /// carries proprioception plus that estimate, laid out like `State`. The policy sees only
    /// what the thesis' agent sees; the privileged state is used in training labels only.
    EstimatedState,
}

impl ObservationKind {
    /// Values in one frame's vector: proprioception, plus the object state for `State`.
    pub fn frame_vector_dim(self) -> usize {
        crate::obs::PROPRIO_DIM
            + if matches!(self, Self::State | Self::EstimatedState) {
                crate::obs::OBJECT_STATE_DIM
            } else {
                0
            }
    }

    /// Whether frames carry an image-derived visual part (octree or point cloud).
    pub fn renders(self) -> bool {
        matches!(self, Self::Octree | Self::PointCloud | Self::EstimatedState)
    }
}

/// How a point-cloud observation is acquired (the thesis' future-work variants).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Acquisition {
    /// Area-weighted samples of the simulated surfaces inside the observation cube that the
    /// camera sees (a perfect sensor without pixel grid).
    Surface,
    /// Depth image -> point cloud -> crop -> uniform random subset.
    DepthRandom,
    /// Depth image -> point cloud -> crop -> farthest point sampling.
    #[default]
    DepthFps,
}

/// The visual representation a perception network (`observation = "estimated_state"`) reads
/// beside the proprioception: the thesis' three (Table 5.7).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum PerceptionExtractor {
    /// The octree CNN (Table 4.1) with voxel-centre channels.
    #[default]
    Octree,
    /// PointNet's encoder (approach 1: global feature, two layers) on `points` XYZRGB points.
    Pointnet,
    /// The 3D Diffusion Policy encoder on `points` XYZRGB points.
    Dp3,
}

impl PerceptionExtractor {
    /// The visual part the simulator renders for it: an octree or a point cloud.
    pub fn input(self) -> ObservationKind {
        match self {
            Self::Octree => ObservationKind::Octree,
            Self::Pointnet | Self::Dp3 => ObservationKind::PointCloud,
        }
    }
}

impl std::str::FromStr for PerceptionExtractor {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "octree" => Ok(Self::Octree),
            "pointnet" => Ok(Self::Pointnet),
            "dp3" => Ok(Self::Dp3),
            other => Err(format!("{other:?}: one of octree, pointnet, dp3")),
        }
    }
}

impl std::fmt::Display for PerceptionExtractor {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Self::Octree => "octree",
            Self::Pointnet => "pointnet",
            Self::Dp3 => "dp3",
        })
    }
}

/// How point normals are estimated for the octree.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum NormalMethod {
    /// From the image organisation: the fan of the 8 neighbouring pixels (fast).
    #[default]
    Image,
    /// The reference's: PCA of the nearest neighbours within `normal_radius` (at most
    /// `normal_max_neighbours`), like Open3D's hybrid search.
    Radius,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct VisionConfig {
    /// Image width and height in pixels.
    pub width: usize,
    pub height: usize,
    /// Horizontal field of view (degrees); the vertical one follows from the aspect ratio
    /// with square pixels.
    pub fov_deg: f32,
    /// Depth clip range (m): nearer or farther surfaces give no return.
    pub near: f32,
    pub far: f32,
    /// Gaussian noise on depth (m) and on colour (in [0, 1] units).
    pub depth_noise_std: f32,
    pub color_noise_std: f32,
    /// Add the noise above (switch off for noise-free observations).
    pub noise: bool,
    /// Candidate camera positions in the arm base frame (m); one is drawn per episode.
    pub mounts: Vec<[f32; 3]>,
    /// Draw the mount at random; otherwise always use `mounts[fixed_mount]`.
    pub randomize_camera: bool,
    pub fixed_mount: usize,
    /// The point every camera is aimed at (the object spawn centre), arm base frame.
    pub target: [f32; 3],
    /// Observation cube: minimum corner and edge (m), arm base frame.
    pub volume_min: [f32; 3],
    pub volume_edge: f32,
    pub observation: ObservationKind,
    /// Points of a point-cloud observation.
    pub points: usize,
    /// Colour channels: XYZRGB point clouds, octree rgb (zeros when off).
    pub color: bool,
    pub acquisition: Acquisition,
    /// Farthest point sampling starts from at most this many random candidates (0: all).
    pub fps_max_candidates: usize,
    pub normals: NormalMethod,
    /// Neighbour radius (m) of both normal methods and neighbour limit of the radius method.
    pub normal_radius: f32,
    pub normal_max_neighbours: usize,
    /// Perception network weights (`learner pretrain-perception`) for
    /// `observation = "estimated_state"`; never downloaded.
    pub perception: Option<std::path::PathBuf>,
    /// What the perception network reads (with `estimated_state`): `octree`, or a point cloud
    /// of `points` points for `pointnet` and `dp3`; its weights file must be of that kind.
    pub perception_extractor: PerceptionExtractor,
    /// With a rendered observation (`octree`, `point_cloud`, `estimated_state`): each frame's
    /// vector also carries the true object state at its end, for an asymmetric actor-critic
    /// (Pinto et al. 2018) and a privileged teacher: the learner's critics and teacher read it,
    /// the policy never does (its extractor selects the proprioception, and the estimate),
    /// and evaluation episodes carry NaN in its place.
    pub privileged_critic: bool,
    /// With `observation = "state"`: Gaussian noise of this standard deviation (m) on each of
    /// the 4 object-state values, to measure how precisely a policy needs the rock's position
    /// (the perception network's 3D offset error has median 1.65 cm). 0: exact.
    pub state_noise_std: f32,
}

impl VisionConfig {
    /// Values in one frame's vector: [`ObservationKind::frame_vector_dim`], plus the true
    /// object state with `privileged_critic`.
    pub fn frame_vector_dim(&self) -> usize {
        self.observation.frame_vector_dim() + self.privileged_dim()
    }

    /// The visual part the simulator builds from each render: the observation's own, or the
    /// perception network's input with `estimated_state` (an octree or a point cloud).
    pub fn rendered_visual(&self) -> ObservationKind {
        match self.observation {
            ObservationKind::EstimatedState => self.perception_extractor.input(),
            o => o,
        }
    }

    /// Values at the end of each frame's vector that only the critics read.
    pub fn privileged_dim(&self) -> usize {
        if self.privileged_critic {
            crate::obs::OBJECT_STATE_DIM
        } else {
            0
        }
    }
}

impl Default for VisionConfig {
    fn default() -> Self {
        let mut mounts = Vec::with_capacity(9);
        for y in [-0.05, 0.0, 0.05] {
            for z in [0.06, 0.07, 0.08] {
                mounts.push([0.13, y, z]);
            }
        }
        Self {
            width: 128,
            height: 128,
            fov_deg: 90.0,
            near: 0.05,
            far: 10.0,
            depth_noise_std: 0.001,
            color_noise_std: 0.001,
            noise: true,
            mounts,
            randomize_camera: true,
            fixed_mount: 4,
            target: [0.5, 0.0, -0.12],
            volume_min: [0.3, -0.2, -0.28],
            volume_edge: 0.4,
            observation: ObservationKind::Octree,
            points: 1024,
            color: true,
            acquisition: Acquisition::DepthFps,
            fps_max_candidates: 4096,
            normals: NormalMethod::Image,
            normal_radius: 0.05,
            normal_max_neighbours: 10,
            perception: None,
            perception_extractor: PerceptionExtractor::Octree,
            privileged_critic: false,
            state_noise_std: 0.0,
        }
    }
}

impl Validate for VisionConfig {
    fn validate(&self, prefix: &str) -> Result<(), ConfigError> {
        check_range(prefix, "width", self.width, 8, 1024)?;
        check_range(prefix, "height", self.height, 8, 1024)?;
        check_range(prefix, "fov_deg", self.fov_deg, 10.0, 170.0)?;
        check_range(prefix, "near", self.near, 0.001, 1.0)?;
        check_range(prefix, "far", self.far, self.near + 0.01, 100.0)?;
        check_range(prefix, "depth_noise_std", self.depth_noise_std, 0.0, 0.1)?;
        check_range(prefix, "color_noise_std", self.color_noise_std, 0.0, 0.5)?;
        if self.mounts.is_empty() {
            return Err(ConfigError::invalid(
                join(prefix, "mounts"),
                "[]",
                "must list at least one position",
            ));
        }
        for (i, m) in self.mounts.iter().enumerate() {
            let field = format!("mounts[{i}]");
            for v in m {
                check_range(prefix, &field, *v, -5.0, 5.0)?;
            }
            let d: f32 = (0..3)
                .map(|a| (m[a] - self.target[a]).powi(2))
                .sum::<f32>()
                .sqrt();
            if d < 0.05 {
                return Err(ConfigError::invalid(
                    join(prefix, &field),
                    format!("{m:?}"),
                    "must be at least 0.05 m from `target`",
                ));
            }
        }
        check_range(
            prefix,
            "fixed_mount",
            self.fixed_mount,
            0,
            self.mounts.len() - 1,
        )?;
        for v in self.target.iter().chain(&self.volume_min) {
            if !v.is_finite() {
                return Err(ConfigError::invalid(
                    join(prefix, "target / volume_min"),
                    v,
                    "must be finite",
                ));
            }
        }
        check_range(prefix, "volume_edge", self.volume_edge, 0.05, 5.0)?;
        match (self.observation, &self.perception) {
            (ObservationKind::EstimatedState, None) => {
                return Err(ConfigError::invalid(
                    join(prefix, "perception"),
                    "(unset)",
                    "observation = \"estimated_state\" needs the perception network's weights file",
                ))
            }
            (ObservationKind::EstimatedState, Some(_)) | (_, None) => {}
            (_, Some(p)) => {
                return Err(ConfigError::invalid(
                    join(prefix, "perception"),
                    p.display(),
                    "is only used with observation = \"estimated_state\"",
                ))
            }
        }
        if self.perception_extractor != PerceptionExtractor::Octree {
            if self.observation != ObservationKind::EstimatedState {
                return Err(ConfigError::invalid(
                    join(prefix, "perception_extractor"),
                    self.perception_extractor,
                    "is only used with observation = \"estimated_state\"",
                ));
            }
            if self.acquisition == Acquisition::Surface {
                return Err(ConfigError::invalid(
                    join(prefix, "acquisition"),
                    "surface",
                    "a point-cloud perception network reads depth-image clouds (depth_fps or depth_random)",
                ));
            }
        }
        if self.privileged_critic && !self.observation.renders() {
            return Err(ConfigError::invalid(
                join(prefix, "privileged_critic"),
                true,
                "needs a rendered observation (octree, point_cloud or estimated_state; with `state` the policy already sees it)",
            ));
        }
        check_range(prefix, "state_noise_std", self.state_noise_std, 0.0, 1.0)?;
        if self.state_noise_std > 0.0 && self.observation != ObservationKind::State {
            return Err(ConfigError::invalid(
                join(prefix, "state_noise_std"),
                self.state_noise_std,
                "needs observation = \"state\"",
            ));
        }
        check_range(prefix, "points", self.points, 1, 65536)?;
        check_range(
            prefix,
            "fps_max_candidates",
            self.fps_max_candidates,
            0,
            1 << 20,
        )?;
        check_range(prefix, "normal_radius", self.normal_radius, 0.001, 1.0)?;
        check_range(
            prefix,
            "normal_max_neighbours",
            self.normal_max_neighbours,
            3,
            100,
        )?;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::from_toml;

    #[test]
    fn defaults_are_valid_and_the_reference() {
        let c = VisionConfig::default();
        c.validate("vision").unwrap();
        assert_eq!((c.width, c.height, c.fov_deg), (128, 128, 90.0));
        assert_eq!(c.mounts.len(), 9);
        assert!(c.mounts.contains(&[0.13, 0.05, 0.08]));
        assert_eq!(c.mounts[c.fixed_mount], [0.13, 0.0, 0.07]);
    }

    #[test]
    fn toml_overrides_and_rejects() {
        let c: VisionConfig =
            from_toml("observation = \"point_cloud\"\nacquisition = \"surface\"\npoints = 512")
                .unwrap();
        assert_eq!(c.observation, ObservationKind::PointCloud);
        assert_eq!(c.acquisition, Acquisition::Surface);
        assert_eq!(c.points, 512);
        let e = from_toml::<VisionConfig>("fov_deg = 200.0").unwrap_err();
        assert_eq!(
            e.to_string(),
            "invalid config value `fov_deg` = 200: must be in [10, 170]"
        );
        let e = VisionConfig {
            fixed_mount: 9,
            ..Default::default()
        }
        .validate("env.vision")
        .unwrap_err();
        assert!(
            e.to_string().contains("`env.vision.fixed_mount` = 9"),
            "{e}"
        );
        let e = VisionConfig {
            mounts: vec![],
            ..Default::default()
        }
        .validate("v")
        .unwrap_err();
        assert!(e.to_string().contains("`v.mounts`"), "{e}");
        assert!(from_toml::<VisionConfig>("colour = true").is_err());
    }

    #[test]
    fn estimated_state_needs_perception_weights_and_only_it_takes_them() {
        let e = from_toml::<VisionConfig>("observation = \"estimated_state\"").unwrap_err();
        assert!(e.to_string().contains("`perception`"), "{e}");
        let c: VisionConfig =
            from_toml("observation = \"estimated_state\"\nperception = \"p.safetensors\"").unwrap();
        assert!(c.observation.renders());
        assert_eq!(
            c.observation.frame_vector_dim(),
            ObservationKind::State.frame_vector_dim()
        );
        let e = from_toml::<VisionConfig>("perception = \"p.safetensors\"").unwrap_err();
        assert!(e.to_string().contains("only used with"), "{e}");
    }

    #[test]
    fn a_point_cloud_perception_network_renders_depth_clouds() {
        let est = "observation = \"estimated_state\"\nperception = \"p.safetensors\"\n";
        let c: VisionConfig = from_toml(est).unwrap();
        assert_eq!(c.rendered_visual(), ObservationKind::Octree);
        let c: VisionConfig = from_toml(&format!("{est}perception_extractor = \"dp3\"")).unwrap();
        assert_eq!(c.rendered_visual(), ObservationKind::PointCloud);
        assert_eq!(
            c.frame_vector_dim(),
            ObservationKind::State.frame_vector_dim()
        );
        let e = from_toml::<VisionConfig>(&format!(
            "{est}perception_extractor = \"pointnet\"\nacquisition = \"surface\""
        ))
        .unwrap_err();
        assert!(e.to_string().contains("acquisition"), "{e}");
        let e = from_toml::<VisionConfig>("perception_extractor = \"pointnet\"").unwrap_err();
        assert!(e.to_string().contains("perception_extractor"), "{e}");
        assert_eq!(
            from_toml::<VisionConfig>("observation = \"point_cloud\"")
                .unwrap()
                .rendered_visual(),
            ObservationKind::PointCloud
        );
    }

    #[test]
    fn state_noise_needs_the_state_observation_and_a_sane_std() {
        assert!(
            from_toml::<VisionConfig>("observation = \"state\"\nstate_noise_std = 0.01").is_ok()
        );
        for bad in [
            "observation = \"state\"\nstate_noise_std = -0.01",
            "observation = \"state\"\nstate_noise_std = 2.0",
            "state_noise_std = 0.01",
        ] {
            let e = from_toml::<VisionConfig>(bad).unwrap_err();
            assert!(e.to_string().contains("`state_noise_std`"), "{bad}: {e}");
        }
    }

    #[test]
    fn privileged_critic_adds_the_true_state_to_rendered_frames_only() {
        let c: VisionConfig = from_toml(
            "observation = \"estimated_state\"\nperception = \"p.safetensors\"\nprivileged_critic = true",
        )
        .unwrap();
        assert_eq!(c.frame_vector_dim(), 18);
        assert_eq!(c.privileged_dim(), 4);
        let octree: VisionConfig = from_toml("privileged_critic = true").unwrap();
        assert_eq!(
            (octree.frame_vector_dim(), octree.privileged_dim()),
            (14, 4)
        );
        for flat in ["state", "none"] {
            let toml = format!("observation = \"{flat}\"\nprivileged_critic = true");
            let e = from_toml::<VisionConfig>(&toml).unwrap_err();
            assert!(e.to_string().contains("`privileged_critic`"), "{e}");
        }
    }
}
