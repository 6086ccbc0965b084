//! Depth image -> point cloud in the arm base frame, cropped to the observation cube
//! (thesis 2.1.2: P_cam = D(u, v) ((u - cx)/fx, (v - cy)/fy, 1), P_base = T_cam^base P_cam).

use nalgebra::Point3;
use types::octree::Volume;

use super::Camera;

/// A cropped, organised point cloud: points with their pixel, and the inverse map.
#[derive(Clone, Debug, Default)]
pub struct Cloud {
    pub points: Vec<[f32; 3]>,
    pub colors: Vec<[f32; 3]>,
    /// Row-major pixel index of each point.
    pub pixels: Vec<u32>,
    /// Per pixel: index of its point, or -1 (no return, or outside the cube).
    pub index: Vec<i32>,
    pub normals: Vec<[f32; 3]>,
    pub width: usize,
    pub height: usize,
}

impl Cloud {
    pub fn len(&self) -> usize {
        self.points.len()
    }

    pub fn is_empty(&self) -> bool {
        self.points.is_empty()
    }

    /// Back-projects every pixel with a depth in [near, far] and keeps those in `volume`.
    /// Normals are left empty (see `normals`).
    #[allow(clippy::too_many_arguments)]
    pub fn from_depth(
        &mut self,
        depth: &[f32],
        color: &[[f32; 3]],
        camera: &Camera,
        near: f32,
        far: f32,
        volume: &Volume,
    ) {
        let (w, h) = (camera.width, camera.height);
        assert_eq!(depth.len(), w * h, "depth image size");
        self.width = w;
        self.height = h;
        self.points.clear();
        self.colors.clear();
        self.pixels.clear();
        self.normals.clear();
        self.index.clear();
        self.index.resize(w * h, -1);
        let k = camera.intrinsics();
        let r = camera.pose.rotation.to_rotation_matrix().into_inner();
        let t = camera.pose.translation.vector;
        let (lo, hi) = (volume.min, volume.max());
        for v in 0..h {
            let ry = (v as f32 + 0.5 - k.cy) / k.fy;
            for u in 0..w {
                let i = v * w + u;
                let d = depth[i];
                if !(d >= near && d <= far) {
                    continue;
                }
                let rx = (u as f32 + 0.5 - k.cx) / k.fx;
                let p = r * nalgebra::Vector3::new(d * rx, d * ry, d) + t;
                if p.x < lo[0]
                    || p.x > hi[0]
                    || p.y < lo[1]
                    || p.y > hi[1]
                    || p.z < lo[2]
                    || p.z > hi[2]
                {
                    continue;
                }
                self.index[i] = self.points.len() as i32;
                self.points.push([p.x, p.y, p.z]);
                self.colors.push(color[i]);
                self.pixels.push(i as u32);
            }
        }
    }

    pub fn point(&self, i: usize) -> Point3<f32> {
        Point3::from(self.points[i])
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn crop_keeps_exactly_the_points_in_the_cube() {
        // A camera above the cube looking down; a depth ramp sweeps points through the cube.
        let cam = Camera::look_at(
            Point3::new(0.5, 0.0, 0.5),
            Point3::new(0.5, 0.0, -0.1),
            32,
            32,
            90.0,
        );
        let depth: Vec<f32> = (0..32 * 32)
            .map(|i| 0.3 + 0.6 * i as f32 / 1024.0)
            .collect();
        let color = vec![[0.5; 3]; 32 * 32];
        let vol = Volume::OBSERVATION;
        let mut c = Cloud::default();
        c.from_depth(&depth, &color, &cam, 0.05, 10.0, &vol);
        assert!(!c.is_empty() && c.len() < 1024);
        let k = cam.intrinsics();
        for (i, d) in depth.iter().enumerate() {
            let (u, v) = ((i % 32) as f32 + 0.5, (i / 32) as f32 + 0.5);
            let p = cam.unproject(u, v, *d);
            let inside = vol.contains([p.x, p.y, p.z]);
            assert_eq!(c.index[i] >= 0, inside, "pixel {i}");
            if inside {
                let q = c.point(c.index[i] as usize);
                assert!((p - q).norm() < 1e-5);
            }
        }
        for p in &c.points {
            assert!(vol.contains(*p));
        }
        assert!(k.fx > 0.0);
    }
}
