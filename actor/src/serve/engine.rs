//! The policy server's work, transport aside: a robot's frame through the training actors'
//! pipeline (crop, normals, octree or point cloud, perception network) into the session's
//! 2-frame stack, and the policy's mean action as the simulator would apply it.

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::{bail, Context, Result};
use nets::perception::ObjectEstimator;
use proto::v1 as pb;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use sha2::{Digest, Sha256};
use types::config::train::TrainConfig;
use types::config::vision::{Acquisition, ObservationKind};
use types::obs::{Frame, Observation, ACTION_DIM, STACK};

use super::sensor::{self, BadField};
use crate::env::{
    clip_action, gripper_closes, perceive, proprioception, tcp_goal, HIDDEN_PRIVILEGED_STATE,
};
use crate::robot::kinematics::ArmKinematics;
use crate::run::{export_file, ActingPolicy};
use crate::vision::{Camera, VisionPipeline};

/// Limits of the sessions the server keeps.
#[derive(Clone, Copy, Debug)]
pub struct SessionLimits {
    /// Sessions held at once; a new one beyond forgets the least recently used.
    pub max_sessions: usize,
    /// A session's previous frame older than this is not stacked with the next.
    pub max_frame_age: Duration,
}

/// Why an `Act` was refused.
#[derive(Debug, thiserror::Error)]
pub enum Refusal {
    #[error(transparent)]
    BadField(#[from] BadField),
    /// No depth point inside the observation volume: nothing for the policy to see.
    #[error(
        "no depth point inside the observation volume (base frame, from {min:?}, edge {edge} m): \
         check camera_pose (the camera's optical frame in the arm's base frame) and the depth units"
    )]
    NoPoints { min: [f32; 3], edge: f32 },
    #[error("policy inference: {0:#}")]
    Inference(anyhow::Error),
}

impl Refusal {
    /// The metric label of the refusal.
    pub fn reason(&self) -> &'static str {
        match self {
            Refusal::BadField(_) => "bad_field",
            Refusal::NoPoints { .. } => "no_points",
            Refusal::Inference(_) => "inference",
        }
    }
}

struct Session {
    obs: Observation,
    last: Instant,
    /// The point-cloud acquisitions' sampling (seeded by the session id).
    rng: ChaCha8Rng,
}

/// The served policy and its sessions.
pub struct PolicyEngine {
    cfg: TrainConfig,
    pipeline: VisionPipeline,
    perception: Option<ObjectEstimator>,
    policy: ActingPolicy,
    kinematics: ArmKinematics,
    training_camera: Camera,
    sessions: HashMap<String, Session>,
    limits: SessionLimits,
    checkpoint: PathBuf,
    digest: String,
    /// Sessions forgotten to keep `max_sessions`.
    pub sessions_evicted: u64,
}

impl PolicyEngine {
    /// The policy export `checkpoint` (a file, or a learner checkpoint directory) of the run
    /// configured by `cfg`; fails for a config a robot cannot feed (privileged state, surface
    /// sampling) or an export of another network than `cfg` implies.
    pub fn new(cfg: &TrainConfig, checkpoint: &Path, limits: SessionLimits) -> Result<Self> {
        let v = &cfg.env.vision;
        match v.observation {
            ObservationKind::Octree | ObservationKind::EstimatedState => {}
            ObservationKind::PointCloud if v.acquisition != Acquisition::Surface => {}
            ObservationKind::PointCloud => bail!(
                "env.vision.acquisition = \"surface\" samples the simulator's meshes, which a \
                 robot does not have: serve a policy trained on depth points (depth_random, depth_fps)"
            ),
            other => bail!(
                "env.vision.observation = {:?}: this policy reads the simulator's true object \
                 state, which a robot does not have; serve a vision policy (octree, point_cloud, \
                 estimated_state)",
                format!("{other:?}").to_lowercase()
            ),
        }
        if limits.max_sessions == 0 {
            bail!("--max-sessions: must be at least 1");
        }
        let perception = match (&v.observation, &v.perception) {
            (ObservationKind::EstimatedState, Some(file)) => Some(
                ObjectEstimator::load_expecting(file, v.perception_extractor, tch::Device::Cpu)
                    .with_context(|| format!("env.vision.perception = {}", file.display()))?,
            ),
            (ObservationKind::EstimatedState, None) => {
                bail!(
                    "env.vision.perception: unset, and observation = \"estimated_state\" needs it"
                )
            }
            _ => None,
        };
        let file = export_file(checkpoint);
        let bytes = std::fs::read(&file)
            .with_context(|| format!("--checkpoint: reading {}", file.display()))?;
        let mut policy = ActingPolicy::for_run(cfg, 0, 0.0)?;
        policy.load_export(&bytes).with_context(|| {
            format!(
                "--checkpoint {} (serve a run's policy with its own config: runs/ID/config.toml)",
                file.display()
            )
        })?;
        let digest = Sha256::digest(&bytes)
            .iter()
            .take(8)
            .map(|b| format!("{b:02x}"))
            .collect();
        let pipeline = VisionPipeline::new(v);
        let training_camera = pipeline.camera_at(v.fixed_mount);
        Ok(Self {
            cfg: cfg.clone(),
            pipeline,
            perception,
            policy,
            kinematics: ArmKinematics::default(),
            training_camera,
            sessions: HashMap::new(),
            limits,
            checkpoint: file,
            digest,
            sessions_evicted: 0,
        })
    }

    pub fn sessions(&self) -> usize {
        self.sessions.len()
    }

    /// The action for `req`'s frame, stacked with its session's previous one.
    pub fn act(&mut self, req: &pb::ActRequest, now: Instant) -> Result<pb::ActReply, Refusal> {
        let start = Instant::now();
        let mut t = pb::StageTimings::default();
        check_session_id(&req.session_id)?;
        let vision = &self.cfg.env.vision;
        let mut frame = sensor::decode(req, vision.color)?;
        t.decode_ms = ms_since(start);
        let (mut resampled, mut filled) = (false, 1.0);
        if !sensor::is_training_camera(&frame.camera, &self.training_camera) {
            let s = Instant::now();
            filled = sensor::resample(&mut frame, &self.training_camera);
            resampled = true;
            t.resample_ms = ms_since(s);
        }
        let previous = self.sessions.remove(&req.session_id);
        let mut rng = previous
            .as_ref()
            .map_or_else(|| session_rng(&req.session_id), |s| s.rng.clone());
        let seen =
            self.pipeline
                .observe_images(&frame.depth, &frame.color, &frame.camera, &mut rng);
        let Some((visual, vt)) = seen else {
            unreachable!("checked at start: surface sampling is refused");
        };
        let points = self.pipeline.cloud().len();
        if points == 0 {
            // The session keeps its stack: this frame never happened.
            if let Some(p) = previous {
                self.sessions.insert(req.session_id.clone(), p);
            }
            let volume = self.pipeline.volume();
            return Err(Refusal::NoPoints {
                min: volume.min,
                edge: volume.edge,
            });
        }
        t.cloud_ms = vt.pointcloud_ms;
        t.normals_ms = vt.normals_ms;
        t.octree_ms = vt.octree_ms;
        if vision.observation == ObservationKind::PointCloud {
            (t.points_ms, t.cloud_ms) = (vt.pointcloud_ms, 0.0);
        }
        let tcp = self.kinematics.tcp(&frame.joints);
        let mut vector = proprioception(&tcp, frame.gripper_closed).to_vec();
        let s = Instant::now();
        let (visual, _) = perceive(self.perception.as_ref(), visual, &mut vector);
        if self.perception.is_some() {
            t.perception_ms = ms_since(s);
        }
        if vision.privileged_critic {
            vector.extend(HIDDEN_PRIVILEGED_STATE);
        }
        let newest = Arc::new(Frame { visual, vector });
        let (obs, stack) = match previous {
            None => (
                Observation::after_reset(newest, STACK),
                pb::StackState::Started,
            ),
            Some(p) if now.saturating_duration_since(p.last) > self.limits.max_frame_age => (
                Observation::after_reset(newest, STACK),
                pb::StackState::RestartedStale,
            ),
            Some(p) => (p.obs.push(newest), pb::StackState::Continued),
        };
        let s = Instant::now();
        let raw = self
            .policy
            .act(&obs, true)
            .map(clip_action)
            .map_err(Refusal::Inference)?;
        t.policy_ms = ms_since(s);
        self.keep_session(
            req.session_id.clone(),
            Session {
                obs,
                last: now,
                rng,
            },
        );
        let action = self.action(&raw, &tcp.translation.vector);
        t.total_ms = ms_since(start);
        Ok(pb::ActReply {
            action: Some(action),
            policy_digest: self.digest.clone(),
            timings: Some(t),
            stack: stack as i32,
            points: points as u32,
            resampled,
            filled,
        })
    }

    fn keep_session(&mut self, id: String, session: Session) {
        if self.sessions.len() >= self.limits.max_sessions {
            let oldest = self
                .sessions
                .iter()
                .min_by_key(|(_, s)| s.last)
                .map(|(k, _)| k.clone());
            if let Some(k) = oldest {
                self.sessions.remove(&k);
                self.sessions_evicted += 1;
            }
        }
        self.sessions.insert(id, session);
    }

    /// The action as the simulator applies it, from the TCP at `tcp`.
    fn action(&self, raw: &[f32; ACTION_DIM], tcp: &nalgebra::Vector3<f64>) -> pb::Action {
        let a = &self.cfg.env.action;
        let (goal, yaw) = tcp_goal(a, tcp, raw);
        let gripper = match gripper_closes(raw[0]) {
            None => pb::GripperCommand::Keep,
            Some(true) => pb::GripperCommand::Close,
            Some(false) => pb::GripperCommand::Open,
        };
        let step = |i: usize| (raw[i] * a.translation_scale) as f64;
        pb::Action {
            raw: raw.to_vec(),
            gripper: gripper as i32,
            dx: step(1),
            dy: step(2),
            dz: step(3),
            goal_x: goal.x,
            goal_y: goal.y,
            goal_z: goal.z,
            yaw,
        }
    }

    /// Forgets `session`'s frames; whether it had any.
    pub fn reset(&mut self, session: &str) -> Result<bool, Refusal> {
        check_session_id(session)?;
        Ok(self.sessions.remove(session).is_some())
    }

    pub fn describe(&self) -> pb::PolicyDescription {
        let v = &self.cfg.env.vision;
        let a = &self.cfg.env.action;
        let k = self.training_camera.intrinsics;
        pb::PolicyDescription {
            observation: match v.observation {
                ObservationKind::Octree => "octree",
                ObservationKind::PointCloud => "point_cloud",
                _ => "estimated_state",
            }
            .into(),
            width: self.training_camera.width as u32,
            height: self.training_camera.height as u32,
            intrinsics: Some(pb::CameraIntrinsics {
                fx: k.fx as f64,
                fy: k.fy as f64,
                cx: k.cx as f64 - 0.5,
                cy: k.cy as f64 - 0.5,
            }),
            near: v.near,
            far: v.far,
            volume_min: v.volume_min.to_vec(),
            volume_edge: v.volume_edge,
            uses_color: v.color,
            joints: crate::robot::kinematics::DOF as u32,
            checkpoint: self.checkpoint.display().to_string(),
            policy_digest: self.digest.clone(),
            max_frame_age_ms: self.limits.max_frame_age.as_millis() as u64,
            translation_scale: a.translation_scale,
            yaw_scale: a.yaw_scale,
            workspace_center: a.workspace_center.to_vec(),
            workspace_size: a.workspace_size.to_vec(),
        }
    }
}

/// Session ids are 1 to 128 bytes.
pub const MAX_SESSION_ID_BYTES: usize = 128;

fn check_session_id(id: &str) -> Result<(), BadField> {
    if id.is_empty() || id.len() > MAX_SESSION_ID_BYTES {
        return Err(BadField {
            field: "session_id",
            reason: format!("{} bytes (must be 1 to {MAX_SESSION_ID_BYTES})", id.len()),
        });
    }
    Ok(())
}

/// A session's sampling stream, from its id (FNV-1a): the same session, the same draws.
fn session_rng(id: &str) -> ChaCha8Rng {
    let seed = id.bytes().fold(0xcbf2_9ce4_8422_2325u64, |h, b| {
        (h ^ b as u64).wrapping_mul(0x0100_0000_01b3)
    });
    ChaCha8Rng::seed_from_u64(seed)
}

fn ms_since(t: Instant) -> f64 {
    t.elapsed().as_secs_f64() * 1e3
}

#[cfg(test)]
mod tests;
