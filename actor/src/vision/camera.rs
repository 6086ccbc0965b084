//! Pinhole camera geometry: intrinsics from the field of view (thesis 2.1.2), aiming, and
//! the projection / back-projection between the arm base frame and pixels.
//!
//! Pixel convention: continuous image coordinates (u right, v down) with the principal point
//! at (W/2, H/2); pixel (i, j) covers [i, i+1) x [j, j+1) and is sampled at its centre
//! (i + 0.5, j + 0.5). Depth is the distance along the optical axis (camera z).

use nalgebra::{Isometry3, Matrix3, Point3, Rotation3, Translation3, UnitQuaternion, Vector3};

use super::Camera;

/// Focal lengths and principal point in pixels.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Intrinsics {
    pub fx: f32,
    pub fy: f32,
    pub cx: f32,
    pub cy: f32,
}

impl Intrinsics {
    /// f_x = W / (2 tan(fov_x / 2)); square pixels, so f_y = f_x (the vertical field of view
    /// follows from the aspect ratio; both are `fov` for a square image); c = (W/2, H/2).
    pub fn from_fov(width: usize, height: usize, fov_deg: f32) -> Self {
        let fx = width as f32 / (2.0 * (0.5 * fov_deg.to_radians()).tan());
        Self {
            fx,
            fy: fx,
            cx: 0.5 * width as f32,
            cy: 0.5 * height as f32,
        }
    }

    /// Camera-frame point -> (u, v) image coordinates; `None` behind the camera.
    pub fn project(&self, p: &Point3<f32>) -> Option<(f32, f32)> {
        (p.z > 0.0).then(|| (self.fx * p.x / p.z + self.cx, self.fy * p.y / p.z + self.cy))
    }

    /// (u, v, depth) -> camera-frame point: P = D * ((u - cx)/fx, (v - cy)/fy, 1).
    pub fn unproject(&self, u: f32, v: f32, depth: f32) -> Point3<f32> {
        Point3::new(
            depth * (u - self.cx) / self.fx,
            depth * (v - self.cy) / self.fy,
            depth,
        )
    }
}

impl Camera {
    /// A camera at `eye` looking at `target`, image x to the right and y down, with the base
    /// frame's z axis up (image rows go downwards in the world).
    pub fn look_at(
        eye: Point3<f32>,
        target: Point3<f32>,
        width: usize,
        height: usize,
        fov_deg: f32,
    ) -> Self {
        let z = (target - eye).normalize();
        let up = Vector3::z();
        // Looking straight up or down: any horizontal axis can be "right".
        let x = z.cross(&up).try_normalize(1e-6).unwrap_or_else(Vector3::y);
        let y = z.cross(&x);
        let rot = Rotation3::from_matrix_unchecked(Matrix3::from_columns(&[x, y, z]));
        let pose = Isometry3::from_parts(
            Translation3::from(eye.coords),
            UnitQuaternion::from_rotation_matrix(&rot),
        );
        Self {
            pose,
            width,
            height,
            intrinsics: Intrinsics::from_fov(width, height, fov_deg),
        }
    }

    pub fn intrinsics(&self) -> Intrinsics {
        self.intrinsics
    }

    /// Position of the optical centre in the base frame.
    pub fn position(&self) -> Point3<f32> {
        Point3::from(self.pose.translation.vector)
    }

    /// Base-frame point -> (u, v, depth); `None` behind the camera.
    pub fn project(&self, p: &Point3<f32>) -> Option<(f32, f32, f32)> {
        let c = self.pose.inverse_transform_point(p);
        self.intrinsics().project(&c).map(|(u, v)| (u, v, c.z))
    }

    /// (u, v, depth) -> base-frame point: P_base = T_cam^base * P_cam.
    pub fn unproject(&self, u: f32, v: f32, depth: f32) -> Point3<f32> {
        self.pose * self.intrinsics().unproject(u, v, depth)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn forward_camera() -> Camera {
        // At the origin looking along +x: image right = -y, image down = -z.
        Camera::look_at(Point3::origin(), Point3::new(1.0, 0.0, 0.0), 128, 128, 90.0)
    }

    #[test]
    fn intrinsics_from_fov() {
        let k = Intrinsics::from_fov(128, 128, 90.0);
        assert!((k.fx - 64.0).abs() < 1e-4 && (k.fy - 64.0).abs() < 1e-4);
        assert_eq!((k.cx, k.cy), (64.0, 64.0));
        let k = Intrinsics::from_fov(200, 100, 60.0);
        assert!((k.fx - 100.0 / (30f32).to_radians().tan()).abs() < 1e-3);
        assert_eq!((k.cx, k.cy), (100.0, 50.0));
    }

    #[test]
    fn projection_matches_hand_computed_pixels() {
        let cam = forward_camera();
        // On the axis: the principal point.
        let (u, v, d) = cam.project(&Point3::new(2.0, 0.0, 0.0)).unwrap();
        assert!((u - 64.0).abs() < 1e-4 && (v - 64.0).abs() < 1e-4 && (d - 2.0).abs() < 1e-6);
        // 0.5 m to the right (-y) and 0.25 m up at 1 m: x_c = 0.5, y_c = -0.25 ->
        // u = 64 + 64 * 0.5 = 96, v = 64 - 64 * 0.25 = 48.
        let (u, v, d) = cam.project(&Point3::new(1.0, -0.5, 0.25)).unwrap();
        assert!(
            (u - 96.0).abs() < 1e-4 && (v - 48.0).abs() < 1e-4 && (d - 1.0).abs() < 1e-6,
            "{u} {v} {d}"
        );
        // 45 degrees to the left lands on the left image border.
        let (u, _, _) = cam.project(&Point3::new(1.0, 1.0, 0.0)).unwrap();
        assert!(u.abs() < 1e-4);
        assert!(cam.project(&Point3::new(-1.0, 0.0, 0.0)).is_none());
    }

    #[test]
    fn unprojection_inverts_projection() {
        let cam = Camera::look_at(
            Point3::new(0.13, 0.05, 0.08),
            Point3::new(0.5, 0.0, -0.12),
            128,
            128,
            90.0,
        );
        let p = Point3::new(0.55, -0.07, -0.15);
        let (u, v, d) = cam.project(&p).unwrap();
        let q = cam.unproject(u, v, d);
        assert!((p - q).norm() < 1e-5, "{p} vs {q}");
        // The aim point projects to the image centre.
        let (u, v, _) = cam.project(&Point3::new(0.5, 0.0, -0.12)).unwrap();
        assert!((u - 64.0).abs() < 1e-3 && (v - 64.0).abs() < 1e-3);
    }
}
