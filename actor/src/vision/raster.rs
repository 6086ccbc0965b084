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
use super::clusters::ClusterCache;
use super::scene::Scene;
use super::Camera;

/// Colour of vertices whose mesh has no colours.
const DEFAULT_ALBEDO: [f32; 3] = [0.5, 0.5, 0.5];

/// Depth and colour images with the scratch space to render them.
#[derive(Debug, Default)]
pub struct Rasterizer {
    pub width: usize,
    pub height: usize,
    /// Depth along the optical axis (m), row-major, `f32::INFINITY` where nothing was hit.
    pub depth: Vec<f32>,
    /// Lit colour in [0, 1], row-major (black where nothing was hit).
    pub color: Vec<[f32; 3]>,
    clusters: ClusterCache,
    /// Camera-frame vertices and their projections, of the cluster being drawn.
    cam_vertices: Vec<Vector3<f32>>,
    screen: Vec<Projected>,
}

/// Screen x, y, 1/z and frustum outcode of a vertex.
type Projected = (f32, f32, f32, u8);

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
        let mut cache = std::mem::take(&mut self.clusters);
        if cache.len() > 2 * scene.objects.len() + 16 {
            cache.prune();
        }
        let (mut vertices, mut screen) = (
            std::mem::take(&mut self.cam_vertices),
            std::mem::take(&mut self.screen),
        );
        for obj in &scene.objects {
            let m = cam_from_base * obj.pose;
            let (rot, shift) = (
                m.rotation.to_rotation_matrix().into_inner(),
                m.translation.vector,
            );
            let mesh = &*obj.mesh;
            let colors = &mesh.colors;
            let has_colors = colors.len() == mesh.vertices.len();
            let clusters = cache.get(&obj.mesh);
            for cluster in &clusters.clusters {
                let code = cluster.corners().iter().fold(0xff, |c, p| {
                    c & outcode(&(rot * p + shift), near, far, &frustum)
                });
                if code != 0 {
                    continue;
                }
                let ids = &clusters.vertices
                    [cluster.vertices.start as usize..cluster.vertices.end as usize];
                // Per vertex once: camera position, frustum outcode and projection.
                vertices.clear();
                vertices.extend(
                    ids.iter()
                        .map(|&g| rot * mesh.vertices[g as usize].coords + shift),
                );
                screen.clear();
                screen.extend(vertices.iter().map(|p| {
                    let code = outcode(p, near, far, &frustum);
                    let w = 1.0 / p.z;
                    let (x, y) = if code & NEAR == 0 {
                        (k.fx * p.x * w + k.cx, k.fy * p.y * w + k.cy)
                    } else {
                        (0.0, 0.0)
                    };
                    (x, y, w, code)
                }));
                for t in &clusters.triangles
                    [cluster.triangles.start as usize..cluster.triangles.end as usize]
                {
                    let [ia, ib, ic] = t.map(|i| i as usize);
                    let (sa, sb, sc) = (screen[ia], screen[ib], screen[ic]);
                    if sa.3 & sb.3 & sc.3 != 0 {
                        continue;
                    }
                    let clipped = (sa.3 | sb.3 | sc.3) & NEAR != 0;
                    if !clipped && !covers_a_pixel_centre(&[sa, sb, sc], self.width, self.height) {
                        continue;
                    }
                    let [a, b, c] = [vertices[ia], vertices[ib], vertices[ic]];
                    let mut normal = (b - a).cross(&(c - a));
                    if normal.dot(&a) > 0.0 {
                        normal = -normal;
                    }
                    let Some(normal) = normal.try_normalize(1e-20) else {
                        continue;
                    };
                    let light = ambient + (1.0 - ambient) * normal.dot(&to_sun).max(0.0);
                    let shade = |i: usize| {
                        let albedo = if has_colors {
                            colors[ids[i] as usize]
                        } else {
                            DEFAULT_ALBEDO
                        };
                        [0, 1, 2]
                            .map(|ch| (albedo[ch] * scene.sun.color[ch] * light).clamp(0.0, 1.0))
                    };
                    if clipped {
                        self.clip_and_draw(
                            [(a, shade(ia)), (b, shade(ib)), (c, shade(ic))],
                            &k,
                            near,
                            far,
                        );
                    } else {
                        let sv = |s: Projected, c: [f32; 3]| ScreenVertex {
                            x: s.0,
                            y: s.1,
                            w: s.2,
                            cw: c.map(|v| v * s.2),
                        };
                        self.draw(
                            [sv(sa, shade(ia)), sv(sb, shade(ib)), sv(sc, shade(ic))],
                            far,
                        );
                    }
                }
            }
        }
        self.clusters = cache;
        self.cam_vertices = vertices;
        self.screen = screen;
    }

    /// Clips a camera-frame triangle against z = near and rasterises the pieces.
    fn clip_and_draw(
        &mut self,
        tri: [(Vector3<f32>, [f32; 3]); 3],
        k: &Intrinsics,
        near: f32,
        far: f32,
    ) {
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
        let s: Vec<ScreenVertex> = poly[..len]
            .iter()
            .map(|(p, c)| to_screen(*p, *c, k))
            .collect();
        for i in 1..len.saturating_sub(1) {
            self.draw([s[0], s[i], s[i + 1]], far);
        }
    }

    /// Rasterises one triangle with pixel centres at (i + 0.5, j + 0.5).
    fn draw(&mut self, v: [ScreenVertex; 3], far: f32) {
        // Coordinates relative to the first vertex keep the f32 edge functions precise.
        let (x1, y1) = (v[1].x - v[0].x, v[1].y - v[0].y);
        let (x2, y2) = (v[2].x - v[0].x, v[2].y - v[0].y);
        let area = x1 * y2 - y1 * x2;
        if area.abs() < 1e-8 {
            return;
        }
        let min_x = v[0].x.min(v[1].x).min(v[2].x);
        let max_x = v[0].x.max(v[1].x).max(v[2].x);
        let min_y = v[0].y.min(v[1].y).min(v[2].y);
        let max_y = v[0].y.max(v[1].y).max(v[2].y);
        // Clamped to the image first so the integer conversions cannot overflow.
        let (wf, hf) = (self.width as f32, self.height as f32);
        let px_lo = ceil(min_x.max(0.0) - 0.5).max(0);
        let py_lo = ceil(min_y.max(0.0) - 0.5).max(0);
        let px_hi = floor(max_x.min(wf) - 0.5).min(self.width as i32 - 1);
        let py_hi = floor(max_y.min(hf) - 0.5).min(self.height as i32 - 1);
        if px_hi < px_lo || py_hi < py_lo {
            return;
        }
        let (px_lo, py_lo, px_hi, py_hi) = (
            px_lo as usize,
            py_lo as usize,
            px_hi as usize,
            py_hi as usize,
        );
        // Barycentrics from p - v0 = l1 (v1 - v0) + l2 (v2 - v0) (Cramer's rule), linear in
        // the pixel position; l0 = 1 - l1 - l2.
        let inv = 1.0 / area;
        let (a1, b1) = (y2 * inv, -x2 * inv);
        let (a2, b2) = (-y1 * inv, x1 * inv);
        let ox = px_lo as f32 + 0.5 - v[0].x;
        let oy = py_lo as f32 + 0.5 - v[0].y;
        for py in py_lo..=py_hi {
            let dy = oy + (py - py_lo) as f32;
            let (r1, r2) = (a1 * ox + b1 * dy, a2 * ox + b2 * dy);
            let base = py * self.width;
            for px in px_lo..=px_hi {
                let dx = (px - px_lo) as f32;
                let (l1, l2) = (r1 + a1 * dx, r2 + a2 * dx);
                let l0 = 1.0 - l1 - l2;
                if l0 < 0.0 || l1 < 0.0 || l2 < 0.0 {
                    continue;
                }
                let w = l0 * v[0].w + l1 * v[1].w + l2 * v[2].w;
                let z = 1.0 / w;
                let idx = base + px;
                if z >= self.depth[idx] || z > far {
                    continue;
                }
                self.depth[idx] = z;
                self.color[idx] = [0, 1, 2].map(|ch| {
                    ((l0 * v[0].cw[ch] + l1 * v[1].cw[ch] + l2 * v[2].cw[ch]) * z).clamp(0.0, 1.0)
                });
            }
        }
    }
}

fn to_screen(p: Vector3<f32>, c: [f32; 3], k: &Intrinsics) -> ScreenVertex {
    let w = 1.0 / p.z;
    ScreenVertex {
        x: k.fx * p.x * w + k.cx,
        y: k.fy * p.y * w + k.cy,
        w,
        cw: c.map(|v| v * w),
    }
}

const NEAR: u8 = 1;

/// Bit set of the frustum planes a camera-frame point is outside of (near, far, left,
/// right, top, bottom); a triangle whose vertices share a bit is invisible.
fn outcode(p: &Vector3<f32>, near: f32, far: f32, f: &[f32; 4]) -> u8 {
    (p.z < near) as u8
        | ((p.z > far) as u8) << 1
        | ((p.x < -f[0] * p.z) as u8) << 2
        | ((p.x > f[1] * p.z) as u8) << 3
        | ((p.y < -f[2] * p.z) as u8) << 4
        | ((p.y > f[3] * p.z) as u8) << 5
}

/// Whether the screen bounding box of a projected triangle contains a pixel centre (most
/// distant triangles are smaller than a pixel and fall between centres).
fn covers_a_pixel_centre(v: &[Projected; 3], width: usize, height: usize) -> bool {
    let min_x = v[0].0.min(v[1].0).min(v[2].0).max(0.0);
    let max_x = v[0].0.max(v[1].0).max(v[2].0).min(width as f32);
    let min_y = v[0].1.min(v[1].1).min(v[2].1).max(0.0);
    let max_y = v[0].1.max(v[1].1).max(v[2].1).min(height as f32);
    ceil(min_x - 0.5) <= floor(max_x - 0.5) && ceil(min_y - 0.5) <= floor(max_y - 0.5)
}

/// floor / ceil without a libm call (baseline x86-64 has no rounding instruction); exact for
/// |x| < 2^31.
fn floor(x: f32) -> i32 {
    let t = x as i32;
    t - ((x < t as f32) as i32)
}

fn ceil(x: f32) -> i32 {
    let t = x as i32;
    t + ((x > t as f32) as i32)
}

/// Lambert factor of a base-frame surface with normal `n` at `p` seen from `eye`, with the
/// normal turned towards the eye (the renderer's rule, for samplers that must match it).
pub fn lambert(
    n: Vector3<f32>,
    p: Point3<f32>,
    eye: Point3<f32>,
    sun_direction: Vector3<f32>,
) -> f32 {
    let n = if n.dot(&(eye - p)) < 0.0 { -n } else { n };
    n.try_normalize(1e-12)
        .map_or(0.0, |n| n.dot(&-sun_direction.normalize()).max(0.0))
}
