//! Settings of the lunar grasping environment (the `actor` simulator).
//!
//! Defaults are the thesis / reference values (see `shared/reference/drl_grasping.md`).
//! Frames: everything is in the arm base frame (x forward, z up), metres, radians, seconds.

use serde::{Deserialize, Serialize};

use super::vision::VisionConfig;
use super::{check_range, join, ConfigError, Validate};

/// The whole environment: physics, world, robot, action, curriculum, randomisation, camera.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct EnvConfig {
    pub physics: PhysicsConfig,
    pub world: WorldConfig,
    pub rocks: RockConfig,
    pub robot: RobotConfig,
    pub action: ActionConfig,
    pub curriculum: CurriculumConfig,
    pub randomize: RandomizeConfig,
    pub vision: VisionConfig,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PhysicsConfig {
    /// Physics step (s); 5 ms = the reference's 200 Hz.
    pub dt: f32,
    /// Simulated time per agent step (s).
    pub agent_step: f32,
    /// Agent steps per episode; reaching it is a truncation.
    pub max_episode_steps: u32,
    /// Velocity solver iterations per physics step.
    pub solver_iterations: usize,
    /// Longest settling time of the rocks after a reset (s).
    pub settle_time: f32,
}

impl Default for PhysicsConfig {
    fn default() -> Self {
        Self {
            dt: 0.005,
            agent_step: 0.4,
            max_episode_steps: 100,
            solver_iterations: 4,
            settle_time: 3.0,
        }
    }
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct WorldConfig {
    /// Mean and standard deviation of the gravity's z component (m/s^2).
    pub gravity_mean: f32,
    pub gravity_std: f32,
    /// Edge of the square terrain patch (m) and its grid cells per edge.
    pub terrain_size: f32,
    pub terrain_cells: usize,
    /// Terrain height at the spawn centre, in the arm base frame (m).
    pub ground_z: f32,
    /// Amplitude of the rolling noise (m).
    pub terrain_roughness: f32,
    /// Number of craters drawn per terrain (upper bound).
    pub craters: usize,
    /// Range of the robot base position on the terrain, +- this in x and y (m).
    pub base_xy_range: f32,
}

impl Default for WorldConfig {
    fn default() -> Self {
        Self {
            gravity_mean: -1.625,
            gravity_std: 0.0084,
            terrain_size: 3.0,
            terrain_cells: 64,
            ground_z: -0.2,
            terrain_roughness: 0.03,
            craters: 6,
            base_xy_range: 0.5,
        }
    }
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RockConfig {
    /// Rocks per episode (1..=4); with `randomize.rock_count` the most, each episode drawing
    /// uniformly from 1 to it (the thesis randomises the rocks' "amount", §4.2).
    pub count: usize,
    /// Range of a rock's mean radius (m).
    pub radius: [f32; 2],
    /// Range of the density (kg/m^3).
    pub density: [f32; 2],
    /// Range of the friction coefficient.
    pub friction: [f32; 2],
    /// Spawn box centre and size in the arm base frame (m).
    pub spawn_center: [f32; 3],
    pub spawn_size: [f32; 3],
    /// Minimum distance between rocks at spawn (m), relaxed x0.95 per failed try.
    pub min_separation: f32,
}

impl Default for RockConfig {
    fn default() -> Self {
        Self {
            count: 4,
            radius: [0.018, 0.026],
            density: [1500.0, 3000.0],
            friction: [0.6, 1.0],
            spawn_center: [0.5, 0.0, -0.12],
            spawn_size: [0.25, 0.25, 0.1],
            min_separation: 0.2,
        }
    }
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RobotConfig {
    /// Initial arm joints (rad).
    pub initial_joints: [f32; 7],
    /// Std of the Gaussian noise on the initial joints (rad); used when `randomize.joint_noise`.
    pub joint_noise_std: f32,
    /// Finger joint angle when open / closed (rad).
    pub finger_open: f32,
    pub finger_closed: f32,
    /// Most force of a finger motor (N at the joint frame, i.e. N m for the revolute motor).
    pub finger_max_force: f32,
    /// Stiffness and damping of the finger position motors.
    pub finger_stiffness: f32,
    pub finger_damping: f32,
    /// Fastest arm joint speed while tracking the joint targets (rad/s).
    pub max_joint_speed: f32,
}

impl Default for RobotConfig {
    fn default() -> Self {
        Self {
            initial_joints: [0.0, 2.356, 0.0, 4.712, 0.0, 2.356, 0.0],
            joint_noise_std: std::f32::consts::PI / 20.0,
            finger_open: 0.2,
            finger_closed: 1.3,
            finger_max_force: 0.3,
            finger_stiffness: 20.0,
            finger_damping: 0.5,
            max_joint_speed: 1.5,
        }
    }
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ActionConfig {
    /// Metres per unit of the translation actions.
    pub translation_scale: f32,
    /// Radians per unit of the yaw action.
    pub yaw_scale: f32,
    /// Workspace the TCP goal is clipped to: centre and size (m).
    pub workspace_center: [f32; 3],
    pub workspace_size: [f32; 3],
}

impl Default for ActionConfig {
    fn default() -> Self {
        Self {
            translation_scale: 0.1,
            yaw_scale: std::f32::consts::FRAC_PI_4,
            // z from -0.19 m, just above the nominal ground (-0.2 m): the kinematic hand never
            // digs into the terrain or squeezes a rock into it.
            workspace_center: [0.45, 0.0, 0.07],
            workspace_size: [0.35, 0.35, 0.52],
        }
    }
}

/// A curriculum stage, as named in configs.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum StageName {
    Reach,
    Touch,
    Grasp,
    Lift,
}

/// How the persistent (per-step) reward develops with the training-step count `t`. The thesis'
/// growing penalties (section 5.3.2) are the stepped `linear` and `exponential`; the `_ramp`
/// forms grow smoothly between the steps instead.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum PersistentSchedule {
    /// The initial value throughout.
    Constant,
    /// One more initial value at every full interval: initial * (1 + floor(t / interval));
    /// -0.1 until 125k, -0.2 from 125k, -0.3 from 250k, ...
    Linear,
    /// Doubling at every full interval: initial * 2^floor(t / interval); -0.1 until 125k,
    /// -0.2 from 125k, -0.4 from 250k, -0.8 from 375k.
    Exponential,
    /// initial * (1 + t / interval), growing continuously (-0.15 at 62.5k).
    LinearRamp,
    /// initial * 2^(t / interval), growing continuously.
    ExponentialRamp,
}

/// The conditions of an evaluation (thesis sections 5.1.1, 5.3.3). Both use the initial
/// persistent penalty and leave the success rate alone.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum EvalProtocol {
    /// During training (thesis: 50 episodes every 25k steps): the training curriculum's
    /// current state, i.e. its dynamic lift height and its single-object focus.
    Periodic,
    /// The final figures (thesis: 200 episodes): the full lift height `lift_height_max`
    /// whatever the lift mode, no single-object focus.
    #[default]
    Final,
}

impl std::str::FromStr for EvalProtocol {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "periodic" => Ok(Self::Periodic),
            "final" => Ok(Self::Final),
            _ => Err(format!(
                "unknown evaluation protocol `{s}` (periodic or final)"
            )),
        }
    }
}

/// How the Lift stage is judged and paid.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum LiftMode {
    /// Required height grows with the success rate from `lift_height_min` to `lift_height_max`.
    Dynamic,
    /// Fixed `lift_height_max`; 40% of the Lift reward at 40% of it, then 10% per 10%.
    Incremental,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct CurriculumConfig {
    /// Stage reward r0 * rb^(s-1).
    pub stage_reward_base: f32,
    pub stage_reward_multiplier: f32,
    /// Reward of every non-success step at training step 0 (negative: a penalty).
    pub persistent_reward: f32,
    /// `constant`, the thesis' stepped `linear` / `exponential` (another initial value /
    /// doubling at every `persistent_interval`), or the smooth `linear_ramp` /
    /// `exponential_ramp`. Evaluations always use the initial value.
    pub persistent_schedule: PersistentSchedule,
    /// Training steps per growth interval of the persistent reward.
    pub persistent_interval: u64,
    /// Reach: TCP within this distance of an object's origin (m).
    pub reach_distance: f32,
    /// Until Reach: this times the decrease of the TCP's distance to the nearest object (per
    /// metre) is paid each step, as the reference's `reach_dense_reward_multiplier`. 0 (the
    /// thesis): the stage rewards alone, sparse.
    pub reach_dense_reward: f32,
    pub lift_mode: LiftMode,
    pub lift_height_min: f32,
    pub lift_height_max: f32,
    /// Success rate at which the dynamic lift height reaches its maximum.
    pub lift_success_rate_full: f32,
    /// Episodes averaged plainly before the success rate becomes an EMA.
    pub success_rate_warmup: u32,
    pub success_rate_ema: f32,
    /// After this stage, later stages count only with the same object; none: any object.
    pub single_object_after: Option<StageName>,
    /// Arm stuck: joints moved less than `arm_stuck_threshold` (norm, rad) in each of the last
    /// `arm_stuck_steps` steps; the episode then fails with `arm_stuck_reward`.
    pub arm_stuck_steps: u32,
    pub arm_stuck_threshold: f32,
    pub arm_stuck_reward: f32,
}

impl Default for CurriculumConfig {
    fn default() -> Self {
        Self {
            stage_reward_base: 1.0,
            stage_reward_multiplier: 8.0,
            persistent_reward: -0.1,
            persistent_schedule: PersistentSchedule::Constant,
            persistent_interval: 125_000,
            reach_distance: 0.1,
            reach_dense_reward: 0.0,
            lift_mode: LiftMode::Dynamic,
            lift_height_min: 0.075,
            lift_height_max: 0.15,
            lift_success_rate_full: 0.33,
            success_rate_warmup: 100,
            success_rate_ema: 0.01,
            single_object_after: None,
            arm_stuck_steps: 20,
            arm_stuck_threshold: std::f32::consts::PI / 32.0,
            arm_stuck_reward: -0.001,
        }
    }
}

/// Domain randomisation, piece by piece; off means the nominal value.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RandomizeConfig {
    pub gravity: bool,
    pub terrain: bool,
    pub base_pose: bool,
    pub rock_shape: bool,
    pub rock_pose: bool,
    pub rock_physics: bool,
    pub rock_color: bool,
    pub sun: bool,
    pub camera_pose: bool,
    /// The number of rocks, uniform in 1..=`rocks.count` (§4.2: the objects' amount).
    pub rock_count: bool,
    /// Gaussian noise of `robot.joint_noise_std` on the initial joints (§4.2: "the initial
    /// joint configuration of its robotic arm"; the reference's intended std pi/20, which its
    /// code never applied).
    pub joint_noise: bool,
}

impl Default for RandomizeConfig {
    fn default() -> Self {
        Self {
            gravity: true,
            terrain: true,
            base_pose: true,
            rock_shape: true,
            rock_pose: true,
            rock_physics: true,
            rock_color: true,
            sun: true,
            camera_pose: true,
            rock_count: true,
            joint_noise: true,
        }
    }
}

impl RandomizeConfig {
    /// Every piece off: the nominal world.
    pub fn none() -> Self {
        Self {
            gravity: false,
            terrain: false,
            base_pose: false,
            rock_shape: false,
            rock_pose: false,
            rock_physics: false,
            rock_color: false,
            sun: false,
            camera_pose: false,
            rock_count: false,
            joint_noise: false,
        }
    }
}

fn check_interval(
    prefix: &str,
    name: &str,
    v: [f32; 2],
    lo: f32,
    hi: f32,
) -> Result<(), ConfigError> {
    check_range(prefix, &format!("{name}[0]"), v[0], lo, hi)?;
    check_range(prefix, &format!("{name}[1]"), v[1], v[0], hi)
}

/// Whether an evaluation under `protocol` ignores the curriculum field `name`: it never uses
/// the training-only schedules and the success-rate average, and the final protocol replaces
/// the lift height, focus and arm-stuck rule by the thesis' values.
fn overridden_in_evaluation(protocol: EvalProtocol, name: &str) -> bool {
    const TRAINING_ONLY: [&str; 5] = [
        "persistent_schedule",
        "persistent_interval",
        "lift_success_rate_full",
        "success_rate_warmup",
        "success_rate_ema",
    ];
    const FINAL_ONLY: [&str; 5] = [
        "lift_mode",
        "lift_height_min",
        "single_object_after",
        "arm_stuck_steps",
        "arm_stuck_threshold",
    ];
    TRAINING_ONLY.contains(&name) || (protocol == EvalProtocol::Final && FINAL_ONLY.contains(&name))
}

impl EnvConfig {
    /// The task rules of an evaluation under `protocol` that differ from the thesis' (the
    /// defaults), as `env.FIELD = VALUE (thesis VALUE)`, sorted by field; empty: the thesis'
    /// task. The observation (`env.vision`) is the agent's, not the task's, and is left out.
    pub fn differences_from_thesis(&self, protocol: EvalProtocol) -> Vec<String> {
        fn leaves(
            prefix: String,
            v: serde_json::Value,
            out: &mut Vec<(String, serde_json::Value)>,
        ) {
            match v {
                serde_json::Value::Object(m) => {
                    for (k, v) in m {
                        leaves(join(&prefix, &k), v, out);
                    }
                }
                v => out.push((prefix, v)),
            }
        }
        let flat = |c: &EnvConfig| {
            let mut out = Vec::new();
            let mut v = serde_json::to_value(c).expect("the config serialises");
            v.as_object_mut().expect("a table").remove("vision");
            leaves("env".into(), v, &mut out);
            out
        };
        flat(self)
            .into_iter()
            .zip(flat(&EnvConfig::default()))
            .filter(|((field, ours), (_, thesis))| {
                let name = field.rsplit('.').next().unwrap_or(field);
                ours != thesis
                    && !(field.starts_with("env.curriculum.")
                        && overridden_in_evaluation(protocol, name))
            })
            .map(|((field, ours), (_, thesis))| format!("{field} = {ours} (thesis {thesis})"))
            .collect()
    }
}

impl Validate for EnvConfig {
    fn validate(&self, prefix: &str) -> Result<(), ConfigError> {
        self.physics.validate(&join(prefix, "physics"))?;
        self.world.validate(&join(prefix, "world"))?;
        self.rocks.validate(&join(prefix, "rocks"))?;
        self.robot.validate(&join(prefix, "robot"))?;
        self.action.validate(&join(prefix, "action"))?;
        self.curriculum.validate(&join(prefix, "curriculum"))?;
        self.vision.validate(&join(prefix, "vision"))
    }
}

impl Validate for PhysicsConfig {
    fn validate(&self, p: &str) -> Result<(), ConfigError> {
        check_range(p, "dt", self.dt, 0.0005, 0.02)?;
        check_range(p, "agent_step", self.agent_step, self.dt, 5.0)?;
        check_range(p, "max_episode_steps", self.max_episode_steps, 1, 100_000)?;
        check_range(p, "solver_iterations", self.solver_iterations, 1, 64)?;
        check_range(p, "settle_time", self.settle_time, 0.0, 10.0)
    }
}

impl Validate for WorldConfig {
    fn validate(&self, p: &str) -> Result<(), ConfigError> {
        check_range(p, "gravity_mean", self.gravity_mean, -20.0, 0.0)?;
        check_range(p, "gravity_std", self.gravity_std, 0.0, 1.0)?;
        check_range(p, "terrain_size", self.terrain_size, 1.0, 20.0)?;
        check_range(p, "terrain_cells", self.terrain_cells, 4, 512)?;
        check_range(p, "ground_z", self.ground_z, -1.0, 0.0)?;
        check_range(p, "terrain_roughness", self.terrain_roughness, 0.0, 0.2)?;
        check_range(p, "craters", self.craters, 0, 100)?;
        check_range(
            p,
            "base_xy_range",
            self.base_xy_range,
            0.0,
            0.25 * self.terrain_size,
        )
    }
}

impl Validate for RockConfig {
    fn validate(&self, p: &str) -> Result<(), ConfigError> {
        check_range(p, "count", self.count, 1, 4)?;
        check_interval(p, "radius", self.radius, 0.01, 0.035)?;
        check_interval(p, "density", self.density, 100.0, 10_000.0)?;
        check_interval(p, "friction", self.friction, 0.1, 2.0)?;
        for i in 0..3 {
            check_range(
                p,
                &format!("spawn_center[{i}]"),
                self.spawn_center[i],
                -1.0,
                1.0,
            )?;
            check_range(p, &format!("spawn_size[{i}]"), self.spawn_size[i], 0.0, 1.0)?;
        }
        check_range(p, "min_separation", self.min_separation, 0.0, 1.0)
    }
}

impl Validate for RobotConfig {
    fn validate(&self, p: &str) -> Result<(), ConfigError> {
        for (i, q) in self.initial_joints.iter().enumerate() {
            check_range(p, &format!("initial_joints[{i}]"), *q, -7.0, 7.0)?;
        }
        check_range(p, "joint_noise_std", self.joint_noise_std, 0.0, 0.5)?;
        check_range(p, "finger_open", self.finger_open, 0.0, 1.0)?;
        check_range(
            p,
            "finger_closed",
            self.finger_closed,
            self.finger_open,
            1.51,
        )?;
        check_range(p, "finger_max_force", self.finger_max_force, 0.001, 100.0)?;
        check_range(p, "finger_stiffness", self.finger_stiffness, 0.0, 1.0e5)?;
        check_range(p, "finger_damping", self.finger_damping, 0.0, 1.0e4)?;
        check_range(p, "max_joint_speed", self.max_joint_speed, 0.1, 10.0)
    }
}

impl Validate for ActionConfig {
    fn validate(&self, p: &str) -> Result<(), ConfigError> {
        check_range(p, "translation_scale", self.translation_scale, 0.0, 0.5)?;
        check_range(p, "yaw_scale", self.yaw_scale, 0.0, std::f32::consts::PI)?;
        for i in 0..3 {
            check_range(
                p,
                &format!("workspace_center[{i}]"),
                self.workspace_center[i],
                -1.0,
                1.0,
            )?;
            check_range(
                p,
                &format!("workspace_size[{i}]"),
                self.workspace_size[i],
                0.0,
                1.5,
            )?;
        }
        Ok(())
    }
}

impl Validate for CurriculumConfig {
    fn validate(&self, p: &str) -> Result<(), ConfigError> {
        check_range(p, "stage_reward_base", self.stage_reward_base, 0.0, 1.0e4)?;
        check_range(
            p,
            "stage_reward_multiplier",
            self.stage_reward_multiplier,
            0.0,
            1.0e3,
        )?;
        check_range(
            p,
            "persistent_reward",
            self.persistent_reward,
            -100.0,
            100.0,
        )?;
        check_range(
            p,
            "persistent_interval",
            self.persistent_interval,
            1,
            u64::MAX,
        )?;
        check_range(p, "reach_distance", self.reach_distance, 0.0, 1.0)?;
        check_range(
            p,
            "reach_dense_reward",
            self.reach_dense_reward,
            0.0,
            1000.0,
        )?;
        check_range(p, "lift_height_min", self.lift_height_min, 0.0, 1.0)?;
        check_range(
            p,
            "lift_height_max",
            self.lift_height_max,
            self.lift_height_min,
            1.0,
        )?;
        check_range(
            p,
            "lift_success_rate_full",
            self.lift_success_rate_full,
            0.001,
            1.0,
        )?;
        check_range(
            p,
            "success_rate_warmup",
            self.success_rate_warmup,
            0,
            1_000_000,
        )?;
        check_range(p, "success_rate_ema", self.success_rate_ema, 0.0, 1.0)?;
        check_range(p, "arm_stuck_steps", self.arm_stuck_steps, 1, 100_000)?;
        check_range(
            p,
            "arm_stuck_threshold",
            self.arm_stuck_threshold,
            0.0,
            10.0,
        )?;
        check_range(p, "arm_stuck_reward", self.arm_stuck_reward, -1.0e4, 1.0e4)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::from_toml;

    #[test]
    fn defaults_are_valid_and_thesis_values() {
        let c = EnvConfig::default();
        c.validate("env").unwrap();
        assert_eq!(c.physics.dt, 0.005);
        assert_eq!(c.physics.max_episode_steps, 100);
        assert_eq!(
            c.robot.initial_joints,
            [0.0, 2.356, 0.0, 4.712, 0.0, 2.356, 0.0]
        );
        assert_eq!(c.curriculum.stage_reward_multiplier, 8.0);
    }

    #[test]
    fn differences_from_thesis_name_the_task_rules_an_evaluation_uses() {
        let mut c = EnvConfig::default();
        assert!(c.differences_from_thesis(EvalProtocol::Final).is_empty());
        c.rocks.count = 1;
        c.randomize.joint_noise = false;
        c.curriculum.arm_stuck_steps = 100_000;
        c.curriculum.reach_dense_reward = 5.0;
        c.vision.observation = crate::config::vision::ObservationKind::State;
        assert_eq!(
            c.differences_from_thesis(EvalProtocol::Final),
            [
                "env.curriculum.reach_dense_reward = 5.0 (thesis 0.0)",
                "env.randomize.joint_noise = false (thesis true)",
                "env.rocks.count = 1 (thesis 4)",
            ]
        );
        let periodic = c.differences_from_thesis(EvalProtocol::Periodic);
        assert!(periodic.contains(&"env.curriculum.arm_stuck_steps = 100000 (thesis 20)".into()));
    }

    #[test]
    fn partial_toml_takes_defaults() {
        let c: EnvConfig =
            from_toml("[rocks]\ncount = 2\n[curriculum]\nlift_mode = \"incremental\"\n").unwrap();
        assert_eq!(c.rocks.count, 2);
        assert_eq!(c.curriculum.lift_mode, LiftMode::Incremental);
        assert_eq!(c.physics, PhysicsConfig::default());
    }

    #[test]
    fn bad_values_name_field_and_range() {
        let e = from_toml::<EnvConfig>("[rocks]\ncount = 7\n").unwrap_err();
        assert_eq!(
            e.to_string(),
            "invalid config value `rocks.count` = 7: must be in [1, 4]"
        );
        let e = from_toml::<EnvConfig>("[physics]\ndt = 0.5\n").unwrap_err();
        assert!(e.to_string().contains("`physics.dt`"), "{e}");
        let e = from_toml::<EnvConfig>("[rocks]\nradius = [0.03, 0.02]\n").unwrap_err();
        assert!(e.to_string().contains("`rocks.radius[1]`"), "{e}");
        let mut c = EnvConfig::default();
        c.robot.finger_closed = 0.1;
        let e = c.validate("env").unwrap_err();
        assert!(e.to_string().contains("`env.robot.finger_closed`"), "{e}");
    }

    #[test]
    fn unknown_fields_are_rejected() {
        assert!(matches!(
            from_toml::<EnvConfig>("[rocks]\ncuont = 2\n"),
            Err(ConfigError::Parse(_))
        ));
        assert!(matches!(
            from_toml::<EnvConfig>("[curriculum]\nlift_mode = \"sideways\"\n"),
            Err(ConfigError::Parse(_))
        ));
    }

    #[test]
    fn persistent_schedule_names() {
        for (name, s) in [
            ("linear", PersistentSchedule::Linear),
            ("exponential", PersistentSchedule::Exponential),
            ("linear_ramp", PersistentSchedule::LinearRamp),
            ("exponential_ramp", PersistentSchedule::ExponentialRamp),
        ] {
            let c: EnvConfig =
                from_toml(&format!("[curriculum]\npersistent_schedule = \"{name}\"\n")).unwrap();
            assert_eq!(c.curriculum.persistent_schedule, s);
        }
        assert_eq!("periodic".parse(), Ok(EvalProtocol::Periodic));
        assert_eq!("final".parse(), Ok(EvalProtocol::Final));
        assert!("best".parse::<EvalProtocol>().is_err());
    }
}
