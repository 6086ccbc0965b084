//! A robot's RGB-D frame as the observation pipeline reads it: the depth image in metres (a
//! hole: +inf), colours in [0, 1], the camera from the request's intrinsics (OpenCV convention,
//! pixel centres at integer coordinates) and pose, and — for another resolution or field of view
//! than the training camera's — the frame resampled into the training camera at the same pose.

use nalgebra::{Isometry3, Quaternion, Translation3, UnitQuaternion};
use proto::v1 as pb;

use crate::robot::kinematics::{Joints, DOF};
use crate::vision::camera::Intrinsics;
use crate::vision::Camera;

/// The largest image accepted (pixels): 8 MP, e.g. 4096 × 2048.
pub const MAX_PIXELS: usize = 1 << 23;
/// How far from 1 a pose quaternion's norm may be.
const QUATERNION_NORM_TOLERANCE: f64 = 1e-3;
/// Intrinsics this close (px) to the training camera's are the training camera's.
const SAME_INTRINSICS_PX: f32 = 1e-3;

/// A request field that cannot be read, and why.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
#[error("{field}: {reason}")]
pub struct BadField {
    pub field: &'static str,
    pub reason: String,
}

fn bad(field: &'static str, reason: impl Into<String>) -> BadField {
    BadField {
        field,
        reason: reason.into(),
    }
}

/// One decoded frame.
#[derive(Clone, Debug)]
pub struct SensorFrame {
    pub camera: Camera,
    /// Metres along the optical axis, row-major; +inf where the sensor gave no return.
    pub depth: Vec<f32>,
    /// In [0, 1]; grey where the request carried no colour.
    pub color: Vec<[f32; 3]>,
    pub joints: Joints,
    pub gripper_closed: bool,
}

/// Decodes `req` (all but the session); `needs_color`: the policy reads colour.
pub fn decode(req: &pb::ActRequest, needs_color: bool) -> Result<SensorFrame, BadField> {
    let d = req.depth.as_ref().ok_or_else(|| bad("depth", "missing"))?;
    let (width, height) = image_size(d.width, d.height)?;
    let pixels = width * height;
    let depth = match &d.data {
        Some(pb::depth_image::Data::U16Mm(b)) => {
            expect_len("depth.u16_mm", b.len(), 2 * pixels, width, height)?;
            b.chunks_exact(2)
                .map(|c| match u16::from_le_bytes([c[0], c[1]]) {
                    0 => f32::INFINITY,
                    mm => mm as f32 / 1000.0,
                })
                .collect()
        }
        Some(pb::depth_image::Data::F32M(b)) => {
            expect_len("depth.f32_m", b.len(), 4 * pixels, width, height)?;
            b.chunks_exact(4)
                .map(|c| match f32::from_le_bytes([c[0], c[1], c[2], c[3]]) {
                    v if v.is_finite() && v > 0.0 => v,
                    _ => f32::INFINITY,
                })
                .collect()
        }
        None => return Err(bad("depth.data", "neither u16_mm nor f32_m is set")),
    };
    let color = match (&req.color, needs_color) {
        (_, false) => vec![[0.5; 3]; pixels],
        (None, true) => {
            return Err(bad(
                "color",
                "missing: this policy reads colour (env.vision.color)",
            ))
        }
        (Some(c), true) => decode_color(c, width, height)?,
    };
    let k = req
        .intrinsics
        .as_ref()
        .ok_or_else(|| bad("intrinsics", "missing"))?;
    for (field, v) in [("intrinsics.fx", k.fx), ("intrinsics.fy", k.fy)] {
        if !(v.is_finite() && v > 0.0) {
            return Err(bad(
                field,
                format!("{v} (must be a positive focal length in pixels)"),
            ));
        }
    }
    for (field, v) in [("intrinsics.cx", k.cx), ("intrinsics.cy", k.cy)] {
        if !v.is_finite() {
            return Err(bad(field, format!("{v} is not finite")));
        }
    }
    // OpenCV puts pixel (u, v)'s centre at (u, v); this crate's cameras at (u + 0.5, v + 0.5).
    let intrinsics = Intrinsics {
        fx: k.fx as f32,
        fy: k.fy as f32,
        cx: (k.cx + 0.5) as f32,
        cy: (k.cy + 0.5) as f32,
    };
    let pose = camera_pose(req.camera_pose.as_ref())?;
    let joints = joints(&req.joint_positions)?;
    let gripper_closed = match pb::GripperState::try_from(req.gripper) {
        Ok(pb::GripperState::Open) => false,
        Ok(pb::GripperState::Closed) => true,
        _ => {
            return Err(bad(
                "gripper",
                format!(
                    "{} (must be GRIPPER_STATE_OPEN or GRIPPER_STATE_CLOSED)",
                    req.gripper
                ),
            ))
        }
    };
    Ok(SensorFrame {
        camera: Camera {
            pose,
            width,
            height,
            intrinsics,
        },
        depth,
        color,
        joints,
        gripper_closed,
    })
}

/// The depth image's size (the colour image must have the same).
fn image_size(width: u32, height: u32) -> Result<(usize, usize), BadField> {
    let (w, h) = (width as usize, height as usize);
    if w == 0 || h == 0 || w * h > MAX_PIXELS {
        return Err(bad(
            "depth.width",
            format!("{w} x {h} pixels (must be 1 to {MAX_PIXELS} pixels)"),
        ));
    }
    Ok((w, h))
}

fn expect_len(
    field: &'static str,
    got: usize,
    want: usize,
    w: usize,
    h: usize,
) -> Result<(), BadField> {
    if got != want {
        return Err(bad(
            field,
            format!("{got} bytes, {w} x {h} pixels need {want}"),
        ));
    }
    Ok(())
}

fn decode_color(c: &pb::ColorImage, w: usize, h: usize) -> Result<Vec<[f32; 3]>, BadField> {
    if (c.width as usize, c.height as usize) != (w, h) {
        return Err(bad(
            "color.width",
            format!(
                "{} x {} pixels; the colour image must be registered to the {w} x {h} depth image",
                c.width, c.height
            ),
        ));
    }
    let pixels = w * h;
    match &c.data {
        Some(pb::color_image::Data::Rgb8(b)) => {
            expect_len("color.rgb8", b.len(), 3 * pixels, w, h)?;
            Ok(b.chunks_exact(3)
                .map(|p| [p[0], p[1], p[2]].map(|v| v as f32 / 255.0))
                .collect())
        }
        Some(pb::color_image::Data::RgbF32(b)) => {
            expect_len("color.rgb_f32", b.len(), 12 * pixels, w, h)?;
            Ok(b.chunks_exact(12)
                .map(|p| {
                    std::array::from_fn(|i| {
                        let v = f32::from_le_bytes([
                            p[4 * i],
                            p[4 * i + 1],
                            p[4 * i + 2],
                            p[4 * i + 3],
                        ]);
                        if v.is_finite() {
                            v.clamp(0.0, 1.0)
                        } else {
                            0.0
                        }
                    })
                })
                .collect())
        }
        None => Err(bad("color.data", "neither rgb8 nor rgb_f32 is set")),
    }
}

fn camera_pose(p: Option<&pb::Pose>) -> Result<Isometry3<f32>, BadField> {
    let p = p.ok_or_else(|| bad("camera_pose", "missing"))?;
    let values = [p.x, p.y, p.z, p.qx, p.qy, p.qz, p.qw];
    if values.iter().any(|v| !v.is_finite()) {
        return Err(bad("camera_pose", format!("{values:?}: not all finite")));
    }
    let q = Quaternion::new(p.qw, p.qx, p.qy, p.qz);
    let norm = q.norm();
    if (norm - 1.0).abs() > QUATERNION_NORM_TOLERANCE {
        return Err(bad(
            "camera_pose",
            format!("the quaternion's norm is {norm} (must be 1 ± {QUATERNION_NORM_TOLERANCE})"),
        ));
    }
    // A quaternion of unit norm in f32 is taken as it is (the simulator's own poses round-trip
    // bit for bit); others are normalised.
    let q32 = Quaternion::new(p.qw as f32, p.qx as f32, p.qy as f32, p.qz as f32);
    let rotation = if (q32.norm() - 1.0).abs() <= f32::EPSILON {
        UnitQuaternion::new_unchecked(q32)
    } else {
        UnitQuaternion::new_normalize(q32)
    };
    Ok(Isometry3::from_parts(
        Translation3::new(p.x as f32, p.y as f32, p.z as f32),
        rotation,
    ))
}

fn joints(q: &[f64]) -> Result<Joints, BadField> {
    if q.len() != DOF {
        return Err(bad(
            "joint_positions",
            format!("{} values; the arm has {DOF} joints", q.len()),
        ));
    }
    if let Some(v) = q.iter().find(|v| !v.is_finite()) {
        return Err(bad("joint_positions", format!("{v} is not finite")));
    }
    Ok(std::array::from_fn(|i| q[i]))
}

/// Whether `frame` was taken with the training camera's resolution and intrinsics.
pub fn is_training_camera(frame: &Camera, training: &Camera) -> bool {
    let (a, b) = (frame.intrinsics, training.intrinsics);
    frame.width == training.width
        && frame.height == training.height
        && [a.fx - b.fx, a.fy - b.fy, a.cx - b.cx, a.cy - b.cy]
            .iter()
            .all(|d| d.abs() <= SAME_INTRINSICS_PX)
}

/// `frame` seen by a camera at the same pose with `training`'s resolution and intrinsics: each
/// depth pixel's point is projected into the training image, the nearest per pixel kept with its
/// colour (a z-buffer; depth along the optical axis is unchanged, the pose being the same).
/// Returns the fraction of the training image's pixels that got a depth.
pub fn resample(frame: &mut SensorFrame, training: &Camera) -> f32 {
    let (src, dst) = (frame.camera.intrinsics, training.intrinsics);
    let (w, h) = (training.width, training.height);
    let mut depth = vec![f32::INFINITY; w * h];
    let mut color = vec![[0.5; 3]; w * h];
    for v in 0..frame.camera.height {
        let ry = (v as f32 + 0.5 - src.cy) / src.fy;
        for u in 0..frame.camera.width {
            let i = v * frame.camera.width + u;
            let d = frame.depth[i];
            if !d.is_finite() {
                continue;
            }
            let rx = (u as f32 + 0.5 - src.cx) / src.fx;
            let (x, y) = (dst.fx * rx + dst.cx, dst.fy * ry + dst.cy);
            if x < 0.0 || y < 0.0 || x >= w as f32 || y >= h as f32 {
                continue;
            }
            let j = y as usize * w + x as usize;
            if d < depth[j] {
                depth[j] = d;
                color[j] = frame.color[i];
            }
        }
    }
    let filled = depth.iter().filter(|d| d.is_finite()).count();
    frame.camera = Camera {
        pose: frame.camera.pose,
        ..training.clone()
    };
    frame.depth = depth;
    frame.color = color;
    filled as f32 / (w * h) as f32
}

#[cfg(test)]
mod tests;
