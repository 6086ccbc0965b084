//! `actor record`: a policy's episodes in the simulator, written as a robot would send them to
//! `actor serve-policy` — per step the depth image the agent saw (f32 metres, sensor noise
//! included), its colours (f32, with the noise the point cloud got), the camera's intrinsics
//! (OpenCV convention) and pose, the joint positions and the gripper state — beside the action
//! the simulator actor took on them. Replaying them through the server must give the same
//! actions (`clients/python/replay_frames.py`, `tests/policy_server.rs`).
//!
//! Layout: `OUT/frames.jsonl`, one [`RecordedFrame`] a line, in order, and per frame
//! `OUT/<name>.depth.f32` (height × width little-endian f32, +inf: no return) and
//! `OUT/<name>.color.f32` (height × width × 3 little-endian f32 in [0, 1]).

use std::io::Write;
use std::path::Path;

use anyhow::{Context, Result};
use proto::v1 as pb;
use serde::{Deserialize, Serialize};
use types::obs::ACTION_DIM;

use crate::curriculum::EvalProtocol;
use crate::env::{clip_action, GraspEnv};
use crate::run::ActingPolicy;

/// One line of `frames.jsonl`.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct RecordedFrame {
    /// One session per episode (`episode-<seed>`); the first frame of a session starts its stack.
    pub session: String,
    pub step: u32,
    pub width: u32,
    pub height: u32,
    /// OpenCV convention: pixel centres at integer coordinates.
    pub fx: f64,
    pub fy: f64,
    pub cx: f64,
    pub cy: f64,
    /// The camera's optical frame in the arm's base frame: x, y, z, qx, qy, qz, qw.
    pub camera_pose: [f64; 7],
    pub joint_positions: Vec<f64>,
    pub gripper_closed: bool,
    /// File names beside `frames.jsonl`.
    pub depth: String,
    pub color: String,
    /// The simulator actor's action on this frame's stack (clipped, as applied).
    pub action: [f32; ACTION_DIM],
}

/// Records `episodes` episodes (seeds `seed`, `seed + 1`, …) of at most `steps` steps each of
/// the deterministic `policy`, under the final evaluation protocol (frames as served: no
/// privileged state). Returns the number of frames written.
pub fn record(
    env: &mut GraspEnv,
    policy: &mut ActingPolicy,
    episodes: u32,
    steps: u32,
    seed: u64,
    out: &Path,
) -> Result<usize> {
    std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
    let index = out.join("frames.jsonl");
    let mut lines = std::io::BufWriter::new(
        std::fs::File::create(&index).with_context(|| format!("creating {}", index.display()))?,
    );
    anyhow::ensure!(
        env.config().vision.observation.renders(),
        "env.vision.observation renders no camera frame: record a vision policy's episodes"
    );
    env.set_evaluation(Some(EvalProtocol::Final));
    let mut frames = 0;
    for e in 0..episodes as u64 {
        let episode_seed = seed + e;
        env.reset(Some(episode_seed));
        for step in 0..steps {
            let action = clip_action(policy.act(env.observation(), true)?);
            let name = format!("e{episode_seed}_s{step:03}");
            let session = format!("episode-{episode_seed}");
            let (frame, depth, color) = capture(env, &name, action, session, step);
            write_f32(&out.join(&frame.depth), &depth)?;
            write_f32(&out.join(&frame.color), &color)?;
            serde_json::to_writer(&mut lines, &frame)?;
            lines.write_all(b"\n")?;
            frames += 1;
            let r = env.step(action);
            if r.terminated || r.truncated {
                break;
            }
        }
    }
    lines.flush()?;
    Ok(frames)
}

/// The newest frame of `env` as a robot would send it (the frame's index line, its depth
/// image and its colour image as f32), with `action` the simulator actor's on it.
pub fn capture(
    env: &mut GraspEnv,
    name: &str,
    action: [f32; ACTION_DIM],
    session: String,
    step: u32,
) -> (RecordedFrame, Vec<f32>, Vec<f32>) {
    let camera = env.camera();
    let k = camera.intrinsics();
    let t = camera.pose.translation.vector;
    let q = camera.pose.rotation.quaternion().coords;
    let frame = RecordedFrame {
        session,
        step,
        width: camera.width as u32,
        height: camera.height as u32,
        fx: k.fx as f64,
        fy: k.fy as f64,
        cx: k.cx as f64 - 0.5,
        cy: k.cy as f64 - 0.5,
        camera_pose: [t.x, t.y, t.z, q.x, q.y, q.z, q.w].map(f64::from),
        joint_positions: env.sim().robot.joints.to_vec(),
        gripper_closed: env.observation().newest().vector[0] < 0.0,
        depth: format!("{name}.depth.f32"),
        color: format!("{name}.color.f32"),
        action,
    };
    let depth = env.vision_mut().depth().to_vec();
    (frame, depth, seen_colors(env).concat())
}

impl RecordedFrame {
    /// The `Act` request of this frame, with its depth (m) and colour (RGB in [0, 1]) images.
    pub fn request(&self, depth: &[f32], color: &[f32]) -> pb::ActRequest {
        let bytes = |v: &[f32]| -> Vec<u8> { v.iter().flat_map(|x| x.to_le_bytes()).collect() };
        let [x, y, z, qx, qy, qz, qw] = self.camera_pose;
        pb::ActRequest {
            session_id: self.session.clone(),
            depth: Some(pb::DepthImage {
                width: self.width,
                height: self.height,
                data: Some(pb::depth_image::Data::F32M(bytes(depth).into())),
            }),
            color: Some(pb::ColorImage {
                width: self.width,
                height: self.height,
                data: Some(pb::color_image::Data::RgbF32(bytes(color).into())),
            }),
            intrinsics: Some(pb::CameraIntrinsics {
                fx: self.fx,
                fy: self.fy,
                cx: self.cx,
                cy: self.cy,
            }),
            camera_pose: Some(pb::Pose {
                x,
                y,
                z,
                qx,
                qy,
                qz,
                qw,
            }),
            joint_positions: self.joint_positions.clone(),
            gripper: if self.gripper_closed {
                pb::GripperState::Closed
            } else {
                pb::GripperState::Open
            } as i32,
        }
    }
}

/// The colour image of the newest frame with each point's colour as the cloud got it (the
/// sensor's colour noise is drawn per point, after the crop).
fn seen_colors(env: &mut GraspEnv) -> Vec<[f32; 3]> {
    let pipeline = env.vision_mut();
    let mut image = pipeline.rgb().to_vec();
    let cloud = pipeline.cloud();
    for (point, &pixel) in cloud.pixels.iter().enumerate() {
        image[pixel as usize] = cloud.colors[point];
    }
    image
}

fn write_f32(path: &Path, values: &[f32]) -> Result<()> {
    let bytes: Vec<u8> = values.iter().flat_map(|v| v.to_le_bytes()).collect();
    std::fs::write(path, bytes).with_context(|| format!("writing {}", path.display()))
}
