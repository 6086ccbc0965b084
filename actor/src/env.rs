//! The grasping environment: reset / step over the simulator, the camera and the curriculum.
//!
//! One seed drives everything of an episode (world, rocks, camera, sun, sensor noise), so the
//! same seed and actions give the identical episode on the same machine.

use std::sync::Arc;
use std::time::Instant;

use nalgebra::{Isometry3, Vector3};
use nets::perception::ObjectEstimator;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};
use types::config::env::{ActionConfig, EnvConfig};
use types::config::vision::ObservationKind;
use types::config::{ConfigError, Validate};
use types::obs::{
    Frame, Observation, Stages, Visual, ACTION_DIM, OBJECT_STATE_DIM, OBJECT_STATE_RANGE,
    PROPRIO_DIM, STACK,
};

use crate::curriculum::{Curriculum, EvalProtocol, ObjectState};
use crate::robot::kinematics::{Joints, DOF};
use crate::sim::SimWorld;
use crate::vision::scene::{Scene, SceneObject, Sun};
use crate::vision::{Camera, VisionPipeline};

/// Grasp check: contact normals of two gripper links must differ by more than this.
const GRASP_NORMAL_ANGLE: f32 = std::f32::consts::PI / 8.0;

/// What a step reports besides the observation and reward.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct StepInfo {
    /// Stages reached so far in the episode.
    pub stages: Stages,
    /// Object (rock index) of the latest stage reached.
    pub object: Option<u8>,
    pub success: bool,
    pub arm_stuck: bool,
    /// Highest lift of any grasped rock now (m) and the height success needs.
    pub lift: f32,
    pub required_lift_height: f32,
    /// Agent steps taken in this episode.
    pub steps: u32,
}

#[derive(Clone, Debug)]
pub struct StepResult {
    pub obs: Observation,
    pub reward: f32,
    pub terminated: bool,
    pub truncated: bool,
    pub info: StepInfo,
}

/// Accumulated wall time of the parts of a step (ms) and the steps it covers.
#[derive(Clone, Copy, Debug, Default)]
pub struct EnvTimings {
    pub steps: u64,
    /// Physics substeps, inverse kinematics (part of `physics_ms`) and contact analysis.
    pub physics_ms: f64,
    pub ik_ms: f64,
    pub render_ms: f64,
    pub pointcloud_ms: f64,
    pub octree_ms: f64,
    /// The perception network of `observation = "estimated_state"`.
    pub perception_ms: f64,
}

pub struct GraspEnv {
    cfg: EnvConfig,
    /// Draws the seed of every episode reset without an explicit seed.
    seeds: ChaCha8Rng,
    /// This episode's stream.
    rng: ChaCha8Rng,
    sim: SimWorld,
    vision: VisionPipeline,
    camera: Camera,
    sun: Sun,
    curriculum: Curriculum,
    obs: Observation,
    steps: u32,
    done: bool,
    gripper_closed: bool,
    scene: Vec<SceneObject>,
    /// The frozen perception network of `observation = "estimated_state"`.
    perception: Option<ObjectEstimator>,
    /// The visual part (octree or point cloud) the perception network read for the newest frame.
    perceived_visual: Option<Visual>,
    /// Evaluation: frames carry NaN where `privileged_critic` puts the true object state, so
    /// a policy that read it would fail visibly.
    hide_privileged: bool,
    pub timings: EnvTimings,
}

impl GraspEnv {
    /// Validates `cfg` and resets the first episode from `seed`.
    pub fn new(cfg: EnvConfig, seed: u64) -> Result<Self, ConfigError> {
        cfg.validate("env")?;
        let mut seeds = ChaCha8Rng::seed_from_u64(seed);
        let first = seeds.random();
        let mut rng = ChaCha8Rng::seed_from_u64(first);
        let q0 = Self::initial_joints(&cfg, &mut rng);
        let sim = SimWorld::build(&cfg, &mut rng, q0);
        let vision = VisionPipeline::new(&cfg.vision);
        let camera = vision.random_camera(&mut rng);
        let perception = match (&cfg.vision.observation, &cfg.vision.perception) {
            (ObservationKind::EstimatedState, Some(file)) => {
                let kind = cfg.vision.perception_extractor;
                Some(
                    ObjectEstimator::load_expecting(file, kind, tch::Device::Cpu).map_err(|e| {
                        ConfigError::invalid(
                            "env.vision.perception",
                            file.display(),
                            format!("{e:#}"),
                        )
                    })?,
                )
            }
            _ => None,
        };
        let mut env = Self {
            curriculum: Curriculum::new(cfg.curriculum.clone()),
            sun: Sun {
                direction: -Vector3::z(),
                color: [1.0; 3],
            },
            obs: Observation { frames: Vec::new() },
            cfg,
            seeds,
            rng,
            sim,
            vision,
            camera,
            steps: 0,
            done: false,
            gripper_closed: false,
            scene: Vec::new(),
            timings: EnvTimings::default(),
            perception,
            perceived_visual: None,
            hide_privileged: false,
        };
        env.start_episode(first, false);
        Ok(env)
    }

    pub fn config(&self) -> &EnvConfig {
        &self.cfg
    }

    /// Starts a new episode: from `seed`, or from the env's own seed stream.
    pub fn reset(&mut self, seed: Option<u64>) -> Observation {
        let seed = seed.unwrap_or_else(|| self.seeds.random());
        self.start_episode(seed, true);
        self.obs.clone()
    }

    /// The training-step count that drives the persistent-reward schedule.
    pub fn set_training_step(&mut self, step: u64) {
        self.curriculum.set_training_step(step);
    }

    /// Evaluation under `protocol` (see [`Curriculum::set_evaluation`]); none: training. In
    /// evaluation, `privileged_critic` frames carry NaN instead of the true object state.
    pub fn set_evaluation(&mut self, protocol: Option<EvalProtocol>) {
        self.curriculum.set_evaluation(protocol);
        self.hide_privileged = protocol.is_some();
    }

    pub fn observation(&self) -> &Observation {
        &self.obs
    }

    pub fn curriculum(&self) -> &Curriculum {
        &self.curriculum
    }

    pub fn curriculum_mut(&mut self) -> &mut Curriculum {
        &mut self.curriculum
    }

    /// Privileged access to the simulator (scripted policies, tests, tools).
    pub fn sim(&self) -> &SimWorld {
        &self.sim
    }

    pub fn camera(&self) -> &Camera {
        &self.camera
    }

    /// The scene as the camera sees it now.
    pub fn scene(&self) -> Scene {
        let mut objects = Vec::new();
        self.sim.scene_objects(&mut objects);
        Scene {
            objects,
            sun: self.sun,
        }
    }

    pub fn vision_mut(&mut self) -> &mut VisionPipeline {
        &mut self.vision
    }

    pub fn episode_rng(&mut self) -> &mut ChaCha8Rng {
        &mut self.rng
    }

    fn initial_joints(cfg: &EnvConfig, rng: &mut ChaCha8Rng) -> Joints {
        let mut q = cfg.robot.initial_joints.map(|v| v as f64);
        if cfg.randomize.joint_noise && cfg.robot.joint_noise_std > 0.0 {
            let n = Normal::new(0.0, cfg.robot.joint_noise_std as f64).expect("validated std");
            for v in &mut q {
                *v += n.sample(rng);
            }
        }
        q
    }

    fn start_episode(&mut self, seed: u64, rebuild: bool) {
        if rebuild {
            self.rng = ChaCha8Rng::seed_from_u64(seed);
            let q0 = Self::initial_joints(&self.cfg, &mut self.rng);
            self.sim = SimWorld::build(&self.cfg, &mut self.rng, q0);
            self.camera = self.vision.random_camera(&mut self.rng);
        }
        if !self.cfg.randomize.camera_pose {
            // A fixed pick among the mounts, independent of the episode.
            self.camera = self.vision.random_camera(&mut ChaCha8Rng::seed_from_u64(0));
        }
        self.sun = self.random_sun();
        let objects = self.object_states();
        self.curriculum.reset(&objects);
        self.steps = 0;
        self.done = false;
        self.gripper_closed = false;
        let frame = self.frame();
        self.obs = Observation::after_reset(frame, STACK);
    }

    /// Sun: random azimuth, z component of the direction in [-0.5, -0.1], random intensity and tint.
    fn random_sun(&mut self) -> Sun {
        if !self.cfg.randomize.sun {
            return Sun {
                direction: Vector3::new(0.6, 0.2, -0.3).normalize(),
                color: [1.0; 3],
            };
        }
        let az = self.rng.random_range(0.0..std::f32::consts::TAU);
        let z = -self.rng.random_range(0.1f32..0.5);
        let h = (1.0 - z * z).sqrt();
        let intensity = self.rng.random_range(0.7..1.3);
        let tint = [
            self.rng.random_range(0.95..1.05),
            1.0,
            self.rng.random_range(0.9..1.1),
        ];
        Sun {
            direction: Vector3::new(h * az.cos(), h * az.sin(), z),
            color: tint.map(|t| t * intensity),
        }
    }

    /// Proprioception of the current state ([`proprioception`]).
    pub fn proprioception(&self) -> [f32; PROPRIO_DIM] {
        proprioception(&self.sim.robot.tcp(), self.gripper_closed)
    }

    fn frame(&mut self) -> Arc<Frame> {
        let mut objects = std::mem::take(&mut self.scene);
        self.sim.scene_objects(&mut objects);
        let scene = Scene {
            objects,
            sun: self.sun,
        };
        let (visual, t) = self.vision.observe(&scene, &self.camera, &mut self.rng);
        self.scene = scene.objects;
        self.timings.render_ms += t.render_ms;
        self.timings.pointcloud_ms += t.pointcloud_ms + t.normals_ms;
        self.timings.octree_ms += t.octree_ms;
        let mut vector = self.proprioception().to_vec();
        let visual = match (self.cfg.vision.observation, &self.perception, visual) {
            (ObservationKind::State, _, visual) => {
                let mut state = self.object_state();
                let std = self.cfg.vision.state_noise_std;
                if std > 0.0 {
                    let noise = Normal::new(0.0, std).expect("validated std");
                    state
                        .iter_mut()
                        .for_each(|v| *v += noise.sample(&mut self.rng));
                }
                vector.extend(state);
                visual
            }
            (_, perception, visual) => {
                let start = Instant::now();
                let (visual, perceived) = perceive(perception.as_ref(), visual, &mut vector);
                if perceived.is_some() {
                    self.timings.perception_ms += start.elapsed().as_secs_f64() * 1e3;
                    self.perceived_visual = perceived;
                }
                visual
            }
        };
        if self.cfg.vision.privileged_critic {
            vector.extend(if self.hide_privileged {
                HIDDEN_PRIVILEGED_STATE
            } else {
                self.object_state()
            });
        }
        Arc::new(Frame { visual, vector })
    }

    /// With `observation = "estimated_state"`: the octree or point cloud the perception network
    /// turned into the newest frame's estimate (the frame itself carries only the estimate).
    pub fn perceived_visual(&self) -> Option<&Visual> {
        self.perceived_visual.as_ref()
    }

    /// Privileged state of the rock nearest to the TCP (each value within
    /// +-[`OBJECT_STATE_RANGE`] m): its offset from the TCP and its lift.
    pub fn object_state(&self) -> [f32; OBJECT_STATE_DIM] {
        let tcp = self.sim.robot.tcp().translation.vector.cast::<f32>();
        let nearest = (0..self.sim.rocks.len()).min_by(|&a, &b| {
            let da = (self.sim.rock_position(a) - tcp).norm();
            let db = (self.sim.rock_position(b) - tcp).norm();
            da.total_cmp(&db)
        });
        match nearest {
            Some(i) => {
                // Clipped: a rock knocked off the terrain patch must not feed the networks
                // coordinates hundreds of metres away.
                let d = self.sim.rock_position(i) - tcp;
                [d.x, d.y, d.z, self.sim.rock_lift(i)]
                    .map(|v| v.clamp(-OBJECT_STATE_RANGE, OBJECT_STATE_RANGE))
            }
            None => [0.0; OBJECT_STATE_DIM],
        }
    }

    /// The TCP goal of an action: the position after the relative translation, clipped to
    /// the workspace, and the yaw turn.
    fn goal(&self, action: &[f32; ACTION_DIM]) -> (Vector3<f64>, f64) {
        tcp_goal(
            &self.cfg.action,
            &self.sim.robot.tcp().translation.vector,
            action,
        )
    }

    /// Applies an action in Box[-1, 1]^5 ([`clip_action`]).
    pub fn step(&mut self, action: [f32; ACTION_DIM]) -> StepResult {
        let action = clip_action(action);
        if self.done {
            tracing::warn!("step after the episode ended; call reset");
            return StepResult {
                obs: self.obs.clone(),
                reward: 0.0,
                terminated: true,
                truncated: false,
                info: StepInfo {
                    stages: self.curriculum.stages(),
                    steps: self.steps,
                    ..Default::default()
                },
            };
        }
        let t0 = Instant::now();
        if let Some(closed) = gripper_closes(action[0]) {
            self.gripper_closed = closed;
        }
        self.sim.robot.command_gripper(self.gripper_closed);
        let (position, yaw_delta) = self.goal(&action);
        let q_start = self.sim.robot.joints;
        let rest = self.cfg.robot.initial_joints.map(|v| v as f64);
        let q_goal = self
            .sim
            .robot
            .kinematics
            .move_tcp(&q_start, &position, yaw_delta, &rest)
            .joints;
        self.timings.ik_ms += t0.elapsed().as_secs_f64() * 1e3;
        self.track(q_start, q_goal);
        let motion = (0..DOF)
            .map(|i| (self.sim.robot.joints[i] - q_start[i]).powi(2))
            .sum::<f64>()
            .sqrt() as f32;
        let objects = self.object_states();
        let outcome = self.curriculum.step(&objects, motion);
        self.timings.physics_ms += t0.elapsed().as_secs_f64() * 1e3;
        self.timings.steps += 1;

        self.steps += 1;
        let terminated = outcome.success || outcome.arm_stuck;
        let truncated = !terminated && self.steps >= self.cfg.physics.max_episode_steps;
        if terminated || truncated {
            self.done = true;
            self.curriculum.end_episode(outcome.success);
        }
        let frame = self.frame();
        self.obs = self.obs.push(frame);
        let lift = objects
            .iter()
            .filter(|o| o.grasped)
            .map(|o| o.lift)
            .fold(0.0, f32::max);
        StepResult {
            obs: self.obs.clone(),
            reward: outcome.reward,
            terminated,
            truncated,
            info: StepInfo {
                stages: outcome.stages,
                object: outcome.object,
                success: outcome.success,
                arm_stuck: outcome.arm_stuck,
                lift,
                required_lift_height: self.curriculum.required_lift_height(),
                steps: self.steps,
            },
        }
    }

    /// Moves the arm from `q_start` to `q_goal` along a straight joint-space line with smooth
    /// start and stop, within the speed limit (done by 75% of the step), over the physics
    /// substeps of one agent step. The motion stops where it would drive a link deeper into
    /// the terrain (as a real arm stops at contact; the thesis' arm was planned by MoveIt).
    fn track(&mut self, q_start: Joints, q_goal: Joints) {
        let p = &self.cfg.physics;
        let substeps = (p.agent_step / p.dt).round().max(1.0) as usize;
        let dt = p.dt as f64;
        let max_delta = (0..DOF)
            .map(|i| (q_goal[i] - q_start[i]).abs())
            .fold(0.0, f64::max);
        let duration =
            (max_delta / self.cfg.robot.max_joint_speed as f64).max(0.75 * p.agent_step as f64);
        let (mut q, mut clearance, mut stopped) =
            (q_start, self.sim.ground_clearance(&q_start), false);
        for k in 1..=substeps {
            if !stopped {
                // Smoothstep timing: no velocity jumps for the fingers to absorb.
                let tau = ((k as f64 * dt) / duration).min(1.0);
                let s = tau * tau * (3.0 - 2.0 * tau);
                let next: Joints =
                    std::array::from_fn(|i| q_start[i] + s * (q_goal[i] - q_start[i]));
                let c = self.sim.ground_clearance(&next);
                if c < 0.0 && c < clearance {
                    stopped = true;
                } else {
                    (q, clearance) = (next, c);
                }
            }
            self.sim.step(q);
        }
    }

    fn object_states(&self) -> Vec<ObjectState> {
        let tcp = self.sim.robot.tcp().translation.vector.cast::<f32>();
        (0..self.sim.rocks.len())
            .map(|i| {
                let contact = self.sim.rock_contact(i);
                ObjectState {
                    tcp_distance: (self.sim.rock_position(i) - tcp).norm(),
                    touched: contact.finger_touch(),
                    grasped: self.gripper_closed && contact.opposing(GRASP_NORMAL_ANGLE),
                    lift: self.sim.rock_lift(i),
                }
            })
            .collect()
    }
}

/// The TCP goal of an (already clipped) action from the TCP at `tcp`: the position after the
/// relative translation (`action[1..4]` × `translation_scale`), clipped to the workspace, and
/// the yaw turn (`action[4]` × `yaw_scale`).
pub fn tcp_goal(
    a: &ActionConfig,
    tcp: &Vector3<f64>,
    action: &[f32; ACTION_DIM],
) -> (Vector3<f64>, f64) {
    let mut p = *tcp;
    for i in 0..3 {
        let lo = (a.workspace_center[i] - a.workspace_size[i] / 2.0) as f64;
        let hi = (a.workspace_center[i] + a.workspace_size[i] / 2.0) as f64;
        p[i] = (p[i] + (action[i + 1] * a.translation_scale) as f64).clamp(lo, hi);
    }
    (p, (action[4] * a.yaw_scale) as f64)
}

/// The gripper command of an action's first value: close below 0, open above, keep at 0.
pub fn gripper_closes(value: f32) -> Option<bool> {
    (value != 0.0).then_some(value < 0.0)
}

/// Proprioception: gripper (+1 open, -1 closed), TCP xyz, first two rotation columns.
pub fn proprioception(tcp: &Isometry3<f64>, gripper_closed: bool) -> [f32; PROPRIO_DIM] {
    let p = tcp.translation.vector;
    let m = tcp.rotation.to_rotation_matrix().into_inner();
    let g = if gripper_closed { -1.0 } else { 1.0 };
    [
        g,
        p.x as f32,
        p.y as f32,
        p.z as f32,
        m[(0, 0)] as f32,
        m[(1, 0)] as f32,
        m[(2, 0)] as f32,
        m[(0, 1)] as f32,
        m[(1, 1)] as f32,
        m[(2, 1)] as f32,
    ]
}

/// What a frame carries in place of the true object state outside training
/// (`privileged_critic`): a policy that read it would fail visibly.
pub const HIDDEN_PRIVILEGED_STATE: [f32; OBJECT_STATE_DIM] = [f32::NAN; OBJECT_STATE_DIM];

/// With a perception network (`observation = "estimated_state"`) the octree or point cloud
/// becomes its estimate, appended to `vector` (proprioception first): replay stores and the
/// learner sees only that; the visual part read is returned beside. Without one the visual is
/// the observation.
pub fn perceive(
    perception: Option<&ObjectEstimator>,
    visual: Visual,
    vector: &mut Vec<f32>,
) -> (Visual, Option<Visual>) {
    match (perception, visual) {
        (Some(net), visual @ (Visual::Octree(_) | Visual::Points(_))) => {
            // A frame the network cannot read (it validated when built) estimates zeros.
            let estimate = net.estimate(&visual, vector).unwrap_or_else(|e| {
                tracing::warn!("perception: {e:#}");
                [0.0; OBJECT_STATE_DIM]
            });
            vector.extend(estimate.map(|v| v.clamp(-OBJECT_STATE_RANGE, OBJECT_STATE_RANGE)));
            (Visual::None, Some(visual))
        }
        (_, visual) => (visual, None),
    }
}

/// An action as the environment applies it: clipped to [-1, 1], a non-finite value read as 0.
pub fn clip_action(action: [f32; ACTION_DIM]) -> [f32; ACTION_DIM] {
    action.map(|v| {
        if v.is_finite() {
            v.clamp(-1.0, 1.0)
        } else {
            0.0
        }
    })
}

/// The shipped perception network (`configs/weights`), for tests of `estimated_state`.
#[cfg(test)]
pub(crate) fn shipped_perception() -> std::path::PathBuf {
    concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../configs/weights/perception.safetensors"
    )
    .into()
}

#[cfg(test)]
mod tests;
