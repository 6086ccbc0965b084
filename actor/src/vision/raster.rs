//! A z-buffer triangle rasteriser: depth along the optical axis and sun-lit colour with
//! perspective-correct interpolation of the vertex colours.
//!
//! Shading is Lambertian with the scene's sun and a face normal turned towards the camera
//! (meshes may use either winding), `colour = albedo * sun.color * (ambient + (1 - ambient)
//! * max(0, n . -sun.direction))`, clamped to [0, 1]; the agent's camera uses no ambient
//! light, as on the Moon. Triangles are clipped against the near plane; surfaces beyond
//! `far` give no return (depth = +inf).

use nalgebra::{Point3, Vector3};

use super::camera::Intrinsics;
use super::scene::Scene;
use super::Camera;

/// Colour of vertices whose mesh has no colours.
const DEFAULT_ALBEDO: [f32; 3] = [0.5, 0.5, 0.5];

/// Depth and colour images with the scratch space to render them.
#[derive(Clone, Debug, Default)]
pub struct Rasterizer {
    pub width: usize,
    pub height: usize,
    /// Depth along the optical axis (m), row-major, `f32::INFINITY` where nothing was hit.
    pub depth: Vec<f32>,
    /// Lit colour in [0, 1], row-major (black where nothing was hit).
    pub color: Vec<[f32; 3]>,
    cam_vertices: Vec<Vector3<f32>>,
}

/// A vertex ready for rasterisation: screen position, 1/z and colour / z.
#[derive(Clone, Copy)]
struct ScreenVertex {
    x: f32,
    y: f32,
    w: f32,
    cw: [f32; 3],
}

impl Rasterizer {
    /// Renders `scene` as `camera` sees it into `depth` and `color`.
    pub fn render(&mut self, scene: &Scene, camera: &Camera, near: f32, far: f32, ambient: f32) {
        self.width = camera.width;
        self.height = camera.height;
        let n = self.width * self.height;
        self.depth.clear();
        self.depth.resize(n, f32::INFINITY);
        self.color.clear();
        self.color.resize(n, [0.0; 3]);
        let k = camera.intrinsics();
        let cam_from_base = camera.pose.inverse();
        let to_sun = cam_from_base.rotation * -scene.sun.direction.normalize();
        // Side planes of the frustum: x/z in [-cx/fx, (W-cx)/fx], y/z likewise.
        let frustum = [
            k.cx / k.fx,
            (self.width as f32 - k.cx) / k.fx,
            k.cy / k.fy,
            (self.height as f32 - k.cy) / k.fy,
        ];
        let mut vertices = std::mem::take(&mut self.cam_vertices);
        for obj in &scene.objects {
            let m = cam_from_base * obj.pose;
            vertices.clear();
            vertices.extend(obj.mesh.vertices.iter().map(|v| (m * v).coords));
            let colors = &obj.mesh.colors;
            let has_colors = colors.len() == vertices.len();
            for t in &obj.mesh.triangles {
                let [a, b, c] = t.map(|i| vertices[i as usize]);
                if outside_frustum(&[a, b, c], near, far, &frustum) {
                    continue;
                }
                let mut normal = (b - a).cross(&(c - a));
                if normal.dot(&a) > 0.0 {
                    normal = -normal;
                }
                let Some(normal) = normal.try_normalize(1e-12) else { continue };
                let light = ambient + (1.0 - ambient) * normal.dot(&to_sun).max(0.0);
                let shade = |i: u32| {
                    let albedo = if has_colors { colors[i as usize] } else { DEFAULT_ALBEDO };
                    [0, 1, 2].map(|ch| (albedo[ch] * scene.sun.color[ch] * light).clamp(0.0, 1.0))
                };
                let tri = [(a, shade(t[0])), (b, shade(t[1])), (c, shade(t[2]))];
                self.clip_and_draw(tri, &k, near, far);
            }
        }
        self.cam_vertices = vertices;
    }

    /// Clips a camera-frame triangle against z = near and rasterises the pieces.
    fn clip_and_draw(&mut self, tri: [(Vector3<f32>, [f32; 3]); 3], k: &Intrinsics, near: f32, far: f32) {
        let inside = tri.map(|(p, _)| p.z >= near);
        if inside.iter().all(|i| *i) {
            self.draw(tri.map(|(p, c)| to_screen(p, c, k)), far);
            return;
        }
        // Sutherland-Hodgman against one plane: at most 4 vertices.
        let mut poly: [(Vector3<f32>, [f32; 3]); 4] = [tri[0]; 4];
        let mut len = 0;
        for i in 0..3 {
            let (p, pc) = tri[i];
            let (q, qc) = tri[(i + 1) % 3];
            if inside[i] {
                poly[len] = (p, pc);
                len += 1;
            }
            if inside[i] != inside[(i + 1) % 3] {
                let t = (near - p.z) / (q.z - p.z);
                let col = [0, 1, 2].map(|ch| pc[ch] + t * (qc[ch] - pc[ch]));
                let mut x = p + t * (q - p);
                x.z = near;
                poly[len] = (x, col);
                len += 1;
            }
        }
        let s: Vec<ScreenVertex> = poly[..len].iter().map(|(p, c)| to_screen(*p, *c, k)).collect();
        for i in 1..len.saturating_sub(1) {
            self.draw([s[0], s[i], s[i + 1]], far);
        }
    }

    /// Rasterises one triangle with pixel centres at (i + 0.5, j + 0.5).
    fn draw(&mut self, v: [ScreenVertex; 3], far: f32) {
        let (x0, y0) = (v[0].x as f64, v[0].y as f64);
        let (x1, y1) = (v[1].x as f64, v[1].y as f64);
        let (x2, y2) = (v[2].x as f64, v[2].y as f64);
        let area = (x1 - x0) * (y2 - y0) - (y1 - y0) * (x2 - x0);
        if area.abs() < 1e-9 {
            return;
        }
        let min_x = x0.min(x1).min(x2);
        let max_x = x0.max(x1).max(x2);
        let min_y = y0.min(y1).min(y2);
        let max_y = y0.max(y1).max(y2);
        let px_lo = ((min_x - 0.5).ceil().max(0.0)) as usize;
        let py_lo = ((min_y - 0.5).ceil().max(0.0)) as usize;
        let px_hi = (max_x - 0.5).floor().min(self.width as f64 - 1.0);
        let py_hi = (max_y - 0.5).floor().min(self.height as f64 - 1.0);
        if px_hi < px_lo as f64 || py_hi < py_lo as f64 {
            return;
        }
        let (px_hi, py_hi) = (px_hi as usize, py_hi as usize);
        // Barycentric b_i(x, y) = a_i x + b_i y + c_i, evaluated relative to the first pixel.
        let inv = 1.0 / area;
        let edge = |ax: f64, ay: f64, bx: f64, by: f64| -> [f64; 3] {
            let a = -(by - ay) * inv;
            let b = (bx - ax) * inv;
            let c = ((bx - ax) * (-ay) + (by - ay) * ax) * inv;
            [a, b, c]
        };
        let e = [edge(x1, y1, x2, y2), edge(x2, y2, x0, y0), edge(x0, y0, x1, y1)];
        let ox = px_lo as f64 + 0.5;
        let oy = py_lo as f64 + 0.5;
        let origin = e.map(|[a, b, c]| a * ox + b * oy + c);
        let step_x = e.map(|[a, _, _]| a as f32);
        let step_y = e.map(|[_, b, _]| b);
        for py in py_lo..=py_hi {
            let dy = (py - py_lo) as f64;
            let row = [0, 1, 2].map(|i| (origin[i] + step_y[i] * dy) as f32);
            let base = py * self.width;
            for px in px_lo..=px_hi {
                let dx = (px - px_lo) as f32;
                let b = [0, 1, 2].map(|i| row[i] + step_x[i] * dx);
                if b[0] < 0.0 || b[1] < 0.0 || b[2] < 0.0 {
                    continue;
                }
                let w = b[0] * v[0].w + b[1] * v[1].w + b[2] * v[2].w;
                let z = 1.0 / w;
                let idx = base + px;
                if z >= self.depth[idx] || z > far {
                    continue;
                }
                self.depth[idx] = z;
                self.color[idx] = [0, 1, 2].map(|ch| {
                    ((b[0] * v[0].cw[ch] + b[1] * v[1].cw[ch] + b[2] * v[2].cw[ch]) * z).clamp(0.0, 1.0)
                });
            }
        }
    }
}

fn to_screen(p: Vector3<f32>, c: [f32; 3], k: &Intrinsics) -> ScreenVertex {
    let w = 1.0 / p.z;
    ScreenVertex { x: k.fx * p.x * w + k.cx, y: k.fy * p.y * w + k.cy, w, cw: c.map(|v| v * w) }
}

/// Whether a camera-frame triangle lies entirely outside one plane of the view frustum.
fn outside_frustum(t: &[Vector3<f32>; 3], near: f32, far: f32, f: &[f32; 4]) -> bool {
    t.iter().all(|p| p.z < near)
        || t.iter().all(|p| p.z > far)
        || t.iter().all(|p| p.x < -f[0] * p.z)
        || t.iter().all(|p| p.x > f[1] * p.z)
        || t.iter().all(|p| p.y < -f[2] * p.z)
        || t.iter().all(|p| p.y > f[3] * p.z)
}

/// Lambert factor of a base-frame surface with normal `n` at `p` seen from `eye`, with the
/// normal turned towards the eye (the renderer's rule, for samplers that must match it).
pub fn lambert(n: Vector3<f32>, p: Point3<f32>, eye: Point3<f32>, sun_direction: Vector3<f32>) -> f32 {
    let n = if n.dot(&(eye - p)) < 0.0 { -n } else { n };
    n.try_normalize(1e-12).map_or(0.0, |n| n.dot(&-sun_direction.normalize()).max(0.0))
}
