//! PNG pictures of what the agent sees: the RGB and depth images (4x enlarged), and the
//! octree leaves and the point cloud rendered as small cubes from an oblique view.

use std::path::{Path, PathBuf};
use std::sync::Arc;

use anyhow::Context;
use nalgebra::{Isometry3, Point3, Vector3};
use rand::Rng;
use types::obs::PointCloud;
use types::octree::{Octree, Volume};

use super::noise::NoiseRng;
use super::raster::Rasterizer;
use super::scene::{Mesh, ObjectId, Scene, SceneObject, Sun};
use super::synthetic::cuboid;
use super::{Camera, VisionPipeline};

const ENLARGE: usize = 4;
const VIEW_SIZE: usize = 512;

/// Renders the scene once and writes `rgb.png`, `depth.png`, `octree_rgb.png`,
/// `octree_normals.png` and `pointcloud.png` into `out` (created if missing).
pub fn write<R: Rng>(
    pipeline: &mut VisionPipeline,
    scene: &Scene,
    camera: &Camera,
    rng: &mut R,
    out: &Path,
) -> anyhow::Result<Vec<PathBuf>> {
    std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
    let mut noise = NoiseRng::new(rng.random());
    pipeline.render(scene, camera, &mut noise);
    let (w, h) = (camera.width, camera.height);
    let mut written = Vec::new();
    let mut save = |name: &str, w: usize, h: usize, rgb: Vec<u8>| -> anyhow::Result<()> {
        let path = out.join(name);
        let img =
            image::RgbImage::from_raw(w as u32, h as u32, rgb).context("image buffer size")?;
        img.save(&path)
            .with_context(|| format!("writing {}", path.display()))?;
        written.push(path);
        Ok(())
    };
    let rgb: Vec<[f32; 3]> = pipeline.rgb().to_vec();
    save("rgb.png", w * ENLARGE, h * ENLARGE, enlarge(&rgb, w, h))?;
    save(
        "depth.png",
        w * ENLARGE,
        h * ENLARGE,
        enlarge(&depth_colors(pipeline.depth()), w, h),
    )?;

    pipeline.oriented_cloud(camera, &mut noise);
    let tree = pipeline.octree_of_cloud();
    let volume = *pipeline.volume();
    let view = oblique_view(&volume);
    let leaf_rgb = |i: usize| {
        [
            tree.features[i][4],
            tree.features[i][5],
            tree.features[i][6],
        ]
    };
    let leaf_normal = |i: usize| [0, 1, 2].map(|a| 0.5 + 0.5 * tree.features[i][a]);
    save(
        "octree_rgb.png",
        VIEW_SIZE,
        VIEW_SIZE,
        render_leaves(&tree, &volume, &view, leaf_rgb),
    )?;
    save(
        "octree_normals.png",
        VIEW_SIZE,
        VIEW_SIZE,
        render_leaves(&tree, &volume, &view, leaf_normal),
    )?;

    let pc = pipeline.point_cloud(scene, camera, &mut noise);
    save(
        "pointcloud.png",
        VIEW_SIZE,
        VIEW_SIZE,
        render_points(&pc, &volume, &view),
    )?;
    Ok(written)
}

/// A camera looking at the cube from the front left, above.
fn oblique_view(volume: &Volume) -> Camera {
    let c = Point3::from(volume.center());
    let eye = c + Vector3::new(-0.45, -0.55, 0.45) * (volume.edge / 0.4);
    Camera::look_at(eye, c, VIEW_SIZE, VIEW_SIZE, 50.0)
}

fn leaf_meshes(
    tree: &Octree,
    volume: &Volume,
    color: impl Fn(usize) -> [f32; 3],
) -> Vec<SceneObject> {
    let edge = volume.leaf_edge();
    let mut mesh = Mesh::default();
    for i in 0..tree.len() {
        let c = tree.leaf_coords(i);
        let centre = Vector3::from([0, 1, 2].map(|a| volume.min[a] + (c[a] as f32 + 0.5) * edge));
        append(
            &mut mesh,
            &cuboid(Vector3::repeat(0.45 * edge), color(i)),
            centre,
        );
    }
    vec![SceneObject {
        id: ObjectId::Terrain,
        mesh: Arc::new(mesh),
        pose: Isometry3::identity(),
    }]
}

fn render_leaves(
    tree: &Octree,
    volume: &Volume,
    view: &Camera,
    color: impl Fn(usize) -> [f32; 3],
) -> Vec<u8> {
    render_objects(leaf_meshes(tree, volume, color), volume, view)
}

fn render_points(pc: &PointCloud, volume: &Volume, view: &Camera) -> Vec<u8> {
    let mut mesh = Mesh::default();
    for i in 0..pc.len() {
        let p = Vector3::new(pc.xyz[3 * i], pc.xyz[3 * i + 1], pc.xyz[3 * i + 2]);
        // Without colour: points shaded by height.
        let col = if pc.rgb.is_empty() {
            let t = ((p.z - volume.min[2]) / volume.edge).clamp(0.0, 1.0);
            turbo(t)
        } else {
            [pc.rgb[3 * i], pc.rgb[3 * i + 1], pc.rgb[3 * i + 2]]
        };
        append(&mut mesh, &cuboid(Vector3::repeat(0.0035), col), p);
    }
    let obj = SceneObject {
        id: ObjectId::Terrain,
        mesh: Arc::new(mesh),
        pose: Isometry3::identity(),
    };
    render_objects(vec![obj], volume, view)
}

/// Renders with a light from behind the viewer plus ambient, on a dark blue background,
/// with the observation cube's edges drawn as thin bars.
fn render_objects(mut objects: Vec<SceneObject>, volume: &Volume, view: &Camera) -> Vec<u8> {
    objects.push(cube_frame(volume));
    let sun = Sun {
        direction: (Point3::from(volume.center()) - view.position()).normalize(),
        color: [1.0; 3],
    };
    let mut r = Rasterizer::default();
    r.render(&Scene { objects, sun }, view, 0.01, 10.0, 0.4);
    let bg = [0.08, 0.09, 0.14];
    let pix: Vec<[f32; 3]> = r
        .depth
        .iter()
        .zip(&r.color)
        .map(|(d, c)| if d.is_finite() { *c } else { bg })
        .collect();
    to_bytes(&pix)
}

fn cube_frame(volume: &Volume) -> SceneObject {
    let (lo, e) = (volume.min, volume.edge);
    let t = 0.0015;
    let mut mesh = Mesh::default();
    for axis in 0..3 {
        for k in 0..4 {
            let mut centre = [0.0; 3];
            let mut half = [t; 3];
            let others: Vec<usize> = (0..3).filter(|a| *a != axis).collect();
            centre[axis] = lo[axis] + 0.5 * e;
            half[axis] = 0.5 * e;
            centre[others[0]] = lo[others[0]] + e * (k & 1) as f32;
            centre[others[1]] = lo[others[1]] + e * (k >> 1) as f32;
            append(
                &mut mesh,
                &cuboid(Vector3::from(half), [0.7, 0.7, 0.75]),
                Vector3::from(centre),
            );
        }
    }
    SceneObject {
        id: ObjectId::Robot,
        mesh: Arc::new(mesh),
        pose: Isometry3::identity(),
    }
}

fn append(mesh: &mut Mesh, part: &Mesh, offset: Vector3<f32>) {
    let base = mesh.vertices.len() as u32;
    mesh.vertices
        .extend(part.vertices.iter().map(|v| v + offset));
    mesh.colors.extend_from_slice(&part.colors);
    mesh.triangles
        .extend(part.triangles.iter().map(|t| t.map(|i| i + base)));
}

/// Depth colour-mapped (turbo, near = blue, far = red) over its valid range; black: no return.
fn depth_colors(depth: &[f32]) -> Vec<[f32; 3]> {
    let valid = depth.iter().filter(|d| d.is_finite());
    let lo = valid.clone().fold(f32::INFINITY, |a, &b| a.min(b));
    let hi = valid.fold(f32::NEG_INFINITY, |a, &b| a.max(b));
    let span = (hi - lo).max(1e-6);
    depth
        .iter()
        .map(|d| {
            if d.is_finite() {
                turbo((d - lo) / span)
            } else {
                [0.0; 3]
            }
        })
        .collect()
}

/// Polynomial approximation of the Turbo colour map (published coefficients).
#[allow(clippy::excessive_precision)]
fn turbo(t: f32) -> [f32; 3] {
    let t = t.clamp(0.0, 1.0);
    let poly = |c: [f32; 6]| {
        (c[0] + t * (c[1] + t * (c[2] + t * (c[3] + t * (c[4] + t * c[5]))))).clamp(0.0, 1.0)
    };
    [
        poly([
            0.135_721_38,
            4.615_392_6,
            -42.660_322,
            132.131_08,
            -152.942_4,
            59.286_38,
        ]),
        poly([
            0.091_402_61,
            2.194_188_4,
            4.842_966_6,
            -14.185_033,
            4.277_298_6,
            2.829_566,
        ]),
        poly([
            0.106_673_3,
            12.641_946,
            -60.582_047,
            110.362_77,
            -89.903_11,
            27.348_25,
        ]),
    ]
}

fn enlarge(pix: &[[f32; 3]], w: usize, h: usize) -> Vec<u8> {
    let mut big = Vec::with_capacity(pix.len() * ENLARGE * ENLARGE);
    for y in 0..h * ENLARGE {
        for x in 0..w * ENLARGE {
            big.push(pix[(y / ENLARGE) * w + x / ENLARGE]);
        }
    }
    to_bytes(&big)
}

fn to_bytes(pix: &[[f32; 3]]) -> Vec<u8> {
    pix.iter()
        .flat_map(|c| c.map(|v| (v.clamp(0.0, 1.0) * 255.0 + 0.5) as u8))
        .collect()
}
