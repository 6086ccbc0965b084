use std::sync::Arc;

use nalgebra::{Isometry3, Point3, Vector3};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use types::config::vision::{Acquisition, ObservationKind, VisionConfig};
use types::obs::Visual;

use super::raster::Rasterizer;
use super::scene::{Mesh, ObjectId, Scene, SceneObject, Sun};
use super::synthetic::demo_scene;
use super::*;

fn forward_camera(size: usize) -> Camera {
    Camera::look_at(
        Point3::origin(),
        Point3::new(1.0, 0.0, 0.0),
        size,
        size,
        90.0,
    )
}

fn single(mesh: Mesh, sun: Vector3<f32>) -> Scene {
    Scene {
        objects: vec![SceneObject {
            id: ObjectId::Terrain,
            mesh: Arc::new(mesh),
            pose: Isometry3::identity(),
        }],
        sun: Sun {
            direction: sun.normalize(),
            color: [1.0; 3],
        },
    }
}

fn mesh(vertices: Vec<[f32; 3]>, triangles: Vec<[u32; 3]>, colors: Vec<[f32; 3]>) -> Mesh {
    Mesh {
        vertices: vertices.into_iter().map(Point3::from).collect(),
        triangles,
        colors,
    }
}

#[test]
fn small_triangle_lands_on_the_hand_computed_pixel() {
    // Camera at the origin looking along +x, fx = fy = 64, c = (64, 64). The world point
    // (1, -0.5078125, 0.2421875) has x_c = 0.5078125, y_c = -0.2421875, z_c = 1, so
    // u = 64 + 64 * 0.5078125 = 96.5 and v = 64 - 64 * 0.2421875 = 48.5: the centre of pixel
    // (96, 48). A triangle of +-0.5 px around it covers that pixel only.
    let (y, z, e) = (-0.5078125, 0.2421875, 0.004);
    let tri = mesh(
        vec![
            [1.0, y + e, z + e],
            [1.0, y + e, z - 2.0 * e],
            [1.0, y - 2.0 * e, z + e],
        ],
        vec![[0, 1, 2]],
        vec![[1.0; 3]; 3],
    );
    let mut r = Rasterizer::default();
    r.render(
        &single(tri, Vector3::x()),
        &forward_camera(128),
        0.05,
        10.0,
        0.0,
    );
    let hit: Vec<(usize, usize)> = (0..128 * 128)
        .filter(|i| r.depth[*i].is_finite())
        .map(|i| (i % 128, i / 128))
        .collect();
    assert_eq!(hit, vec![(96, 48)]);
    assert!((r.depth[48 * 128 + 96] - 1.0).abs() < 1e-5);
    // Facing the camera with the sun behind the camera: full albedo.
    assert!((r.color[48 * 128 + 96][0] - 1.0).abs() < 1e-5);
}

#[test]
fn depth_and_colour_are_perspective_correct() {
    // A slanted plane x = 1 + 0.5 y from y = -2 to 2, colour red = (z + 2) / 4.
    let v = |y: f32, z: f32| [1.0 + 0.5 * y, y, z];
    let c = |z: f32| [(z + 2.0) / 4.0, 0.5, 0.5];
    let quad = mesh(
        vec![v(-2.0, -2.0), v(2.0, -2.0), v(2.0, 2.0), v(-2.0, 2.0)],
        vec![[0, 1, 2], [0, 2, 3]],
        vec![c(-2.0), c(-2.0), c(2.0), c(2.0)],
    );
    let cam = forward_camera(64);
    let mut r = Rasterizer::default();
    // Ambient 1: colour is the albedo, whatever the sun.
    r.render(&single(quad, Vector3::x()), &cam, 0.05, 10.0, 1.0);
    let mut checked = 0;
    for (i, d) in r.depth.iter().enumerate() {
        if !d.is_finite() {
            continue;
        }
        let p = cam.unproject((i % 64) as f32 + 0.5, (i / 64) as f32 + 0.5, *d);
        assert!(
            (p.x - (1.0 + 0.5 * p.y)).abs() < 1e-3,
            "pixel {i}: {p} is off the plane"
        );
        assert!(
            (r.color[i][0] - (p.z + 2.0) / 4.0).abs() < 2e-3,
            "pixel {i}"
        );
        checked += 1;
    }
    assert!(checked > 2000, "{checked}");
}

#[test]
fn lambert_shading_without_ambient() {
    let wall = |x: f32| {
        mesh(
            vec![
                [x, 2.0, 2.0],
                [x, -2.0, 2.0],
                [x, -2.0, -2.0],
                [x, 2.0, -2.0],
            ],
            vec![[0, 1, 2], [0, 2, 3]],
            vec![[0.8, 0.6, 0.4]; 4],
        )
    };
    let mut r = Rasterizer::default();
    let centre = 16 * 32 + 16;
    r.render(
        &single(wall(1.0), Vector3::new(1.0, 0.0, -1.0)),
        &forward_camera(32),
        0.05,
        10.0,
        0.0,
    );
    let k = std::f32::consts::FRAC_1_SQRT_2;
    assert!(
        (r.color[centre][0] - 0.8 * k).abs() < 1e-4 && (r.color[centre][2] - 0.4 * k).abs() < 1e-4
    );
    // Sun behind the wall: black, no ambient.
    r.render(
        &single(wall(1.0), Vector3::new(-1.0, 0.0, 0.0)),
        &forward_camera(32),
        0.05,
        10.0,
        0.0,
    );
    assert_eq!(r.color[centre], [0.0; 3]);
    // Beyond the far clip: no return.
    r.render(
        &single(wall(12.0), Vector3::x()),
        &forward_camera(32),
        0.05,
        10.0,
        0.0,
    );
    assert!(r.depth.iter().all(|d| d.is_infinite()));
}

#[test]
fn near_plane_clipping_keeps_the_visible_part() {
    // A floor z = -0.5 from behind the camera to far in front.
    let floor = mesh(
        vec![
            [-3.0, -3.0, -0.5],
            [5.0, -3.0, -0.5],
            [5.0, 3.0, -0.5],
            [-3.0, 3.0, -0.5],
        ],
        vec![[0, 1, 2], [0, 2, 3]],
        vec![[0.5; 3]; 4],
    );
    let cam = forward_camera(64);
    let mut r = Rasterizer::default();
    r.render(
        &single(floor, Vector3::new(0.0, 0.0, -1.0)),
        &cam,
        0.05,
        10.0,
        0.0,
    );
    // The upper half sees nothing; the lower half sees the floor (within its extent).
    for v in 0..64 {
        for u in 0..64 {
            let d = r.depth[v * 64 + u];
            if v < 32 {
                assert!(d.is_infinite());
            } else if v > 40 && (16..48).contains(&u) {
                assert!(d.is_finite(), "pixel {u} {v}");
                let p = cam.unproject(u as f32 + 0.5, v as f32 + 0.5, d);
                assert!((p.z + 0.5).abs() < 1e-3, "{p}");
            }
        }
    }
}

#[test]
fn depth_noise_has_the_configured_std() {
    let cfg = VisionConfig {
        width: 64,
        height: 64,
        ..Default::default()
    };
    let mut pipe = VisionPipeline::new(&cfg);
    let wall = mesh(
        vec![
            [1.0, 2.0, 2.0],
            [1.0, -2.0, 2.0],
            [1.0, -2.0, -2.0],
            [1.0, 2.0, -2.0],
        ],
        vec![[0, 1, 2], [0, 2, 3]],
        vec![[0.5; 3]; 4],
    );
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    pipe.render(&single(wall, Vector3::x()), &forward_camera(64), &mut rng);
    let err: Vec<f32> = pipe
        .depth()
        .iter()
        .zip(pipe.clean_depth())
        .map(|(a, b)| a - b)
        .collect();
    let std = (err.iter().map(|e| e * e).sum::<f32>() / err.len() as f32).sqrt();
    assert!((std - 0.001).abs() < 0.0001, "{std}");
}

#[test]
fn octree_observation_of_the_demo_scene() {
    let scene = demo_scene(1, 96);
    let mut pipe = VisionPipeline::default();
    let mut rng = ChaCha8Rng::seed_from_u64(2);
    let cam = pipe.random_camera(&mut rng);
    let (visual, t) = pipe.observe(&scene, &cam, &mut rng);
    let Visual::Octree(tree) = visual else {
        panic!("octree expected")
    };
    tree.validate().unwrap();
    assert!((100..1500).contains(&tree.len()), "{} leaves", tree.len());
    assert!(t.render_ms > 0.0 && t.octree_ms > 0.0);
    // Every cropped point is inside the cube, lies in a stored leaf, and most have a normal
    // facing the camera.
    let cloud = pipe.cloud();
    assert!(cloud.len() > 1000, "{} points", cloud.len());
    let vol = *pipe.volume();
    let eye = cam.position();
    let mut facing = 0;
    for (p, n) in cloud.points.iter().zip(&cloud.normals) {
        assert!(vol.contains(*p));
        assert!(tree
            .find(types::octree::morton_encode(vol.leaf_of(*p).unwrap()))
            .is_some());
        let to_eye = eye - Point3::from(*p);
        if Vector3::from(*n).dot(&to_eye) > 0.0 {
            facing += 1;
        }
    }
    assert!(facing as f32 > 0.98 * cloud.len() as f32);
    // Same seed, same observation.
    let mut rng = ChaCha8Rng::seed_from_u64(2);
    let cam2 = pipe.random_camera(&mut rng);
    let (again, _) = pipe.observe(&scene, &cam2, &mut rng);
    assert_eq!(again, Visual::Octree(tree));
}

#[test]
fn point_cloud_modes_give_fixed_size_clouds_in_the_cube() {
    let scene = demo_scene(3, 96);
    for acquisition in [
        Acquisition::Surface,
        Acquisition::DepthRandom,
        Acquisition::DepthFps,
    ] {
        for color in [true, false] {
            let cfg = VisionConfig {
                observation: ObservationKind::PointCloud,
                acquisition,
                color,
                points: 512,
                ..Default::default()
            };
            let mut pipe = VisionPipeline::new(&cfg);
            let mut rng = ChaCha8Rng::seed_from_u64(4);
            let cam = pipe.camera_at(4);
            let (visual, _) = pipe.observe(&scene, &cam, &mut rng);
            let Visual::Points(pc) = visual else {
                panic!("points expected")
            };
            assert_eq!(pc.len(), 512, "{acquisition:?}");
            assert_eq!(pc.rgb.len(), if color { 3 * 512 } else { 0 });
            let vol = pipe.volume();
            let slack = 0.005; // surface samples carry 1 mm position noise
            for p in pc.xyz.chunks(3) {
                assert!(
                    (0..3).all(|a| p[a] >= vol.min[a] - slack && p[a] <= vol.max()[a] + slack),
                    "{p:?}"
                );
            }
            assert!(pc.rgb.iter().all(|c| (0.0..=1.0).contains(c)));
            let mut distinct: Vec<[u32; 3]> = pc
                .xyz
                .chunks(3)
                .map(|p| [0, 1, 2].map(|a| p[a].to_bits()))
                .collect();
            distinct.sort();
            distinct.dedup();
            assert!(
                distinct.len() > 500,
                "{acquisition:?}: {} distinct",
                distinct.len()
            );
        }
    }
}

#[test]
fn surface_samples_lie_on_visible_surfaces() {
    let scene = demo_scene(5, 96);
    let cfg = VisionConfig {
        noise: false,
        ..Default::default()
    };
    let mut pipe = VisionPipeline::new(&cfg);
    let cam = pipe.camera_at(0);
    let mut rng = ChaCha8Rng::seed_from_u64(6);
    pipe.render(&scene, &cam, &mut rng);
    let (mut pts, mut cols) = (vec![], vec![]);
    let depth = pipe.clean_depth().to_vec();
    sampling::surface_samples(
        &scene,
        &cam,
        &depth,
        pipe.volume(),
        1000,
        0.01,
        &mut rng,
        &mut pts,
        &mut cols,
    );
    assert_eq!(pts.len(), 1000);
    let mut on_terrain = 0;
    for p in &pts {
        let (u, v, z) = cam.project(&Point3::from(*p)).unwrap();
        let d = depth[v as usize * cam.width + u as usize];
        assert!(z <= d + 0.01, "hidden sample {p:?}: {z} behind {d}");
        if (p[2] - synthetic::lunar_height(p[0], p[1])).abs() < 2e-3 {
            on_terrain += 1;
        }
    }
    // Most of the cube is terrain; rocks and the gripper take the rest.
    assert!(on_terrain > 600, "{on_terrain}");
}

#[test]
fn no_visual_observation_renders_nothing() {
    let cfg = VisionConfig {
        observation: ObservationKind::None,
        ..Default::default()
    };
    let mut pipe = VisionPipeline::new(&cfg);
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    let cam = pipe.random_camera(&mut rng);
    let (v, t) = pipe.observe(&demo_scene(0, 16), &cam, &mut rng);
    assert_eq!(v, Visual::None);
    assert_eq!(t.render_ms, 0.0);
}

#[test]
fn random_camera_uses_the_nine_mounts() {
    let pipe = VisionPipeline::default();
    let mut rng = ChaCha8Rng::seed_from_u64(9);
    let mut seen = std::collections::BTreeSet::new();
    for _ in 0..200 {
        let cam = pipe.random_camera(&mut rng);
        let p = cam.position();
        seen.insert(((p.y * 100.0).round() as i32, (p.z * 100.0).round() as i32));
        assert!((p.x - 0.13).abs() < 1e-6);
        let (u, v, _) = cam.project(&Point3::new(0.5, 0.0, -0.12)).unwrap();
        assert!((u - 64.0).abs() < 1e-3 && (v - 64.0).abs() < 1e-3);
    }
    assert_eq!(seen.len(), 9);
}

#[test]
fn pictures_are_written() {
    let dir = std::env::temp_dir().join(format!("vision_pictures_{}", std::process::id()));
    let mut pipe = VisionPipeline::default();
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    let cam = pipe.camera_at(4);
    let files = write_pictures(&mut pipe, &demo_scene(1, 64), &cam, &mut rng, &dir).unwrap();
    assert_eq!(files.len(), 5);
    for f in &files {
        assert!(
            std::fs::metadata(f).unwrap().len() > 1000,
            "{}",
            f.display()
        );
    }
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn octree_without_colour_has_zero_rgb_and_same_leaves() {
    let scene = demo_scene(2, 64);
    let observe = |color: bool| {
        let mut pipe = VisionPipeline::new(&VisionConfig {
            color,
            ..Default::default()
        });
        let cam = pipe.camera_at(1);
        let mut rng = ChaCha8Rng::seed_from_u64(8);
        match pipe.observe(&scene, &cam, &mut rng).0 {
            Visual::Octree(t) => t,
            v => panic!("octree expected, got {v:?}"),
        }
    };
    let (with, without) = (observe(true), observe(false));
    assert_eq!(with.keys, without.keys);
    assert!(with.features.iter().any(|f| f[4] > 0.0));
    assert!(without.features.iter().all(|f| f[4..] == [0.0; 3]));
    assert!(with
        .features
        .iter()
        .zip(&without.features)
        .all(|(a, b)| a[..4] == b[..4]));
}
