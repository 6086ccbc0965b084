use nalgebra::{Point3, Vector3};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use types::config::vision::VisionConfig;

use super::super::scene::{ObjectId, Scene, SceneObject, Sun};
use super::super::synthetic::{demo_scene, heightfield};
use super::super::VisionPipeline;
use super::*;

fn angle_deg(a: [f32; 3], b: [f32; 3]) -> f32 {
    let d = Vector3::from(a).dot(&Vector3::from(b)).clamp(-1.0, 1.0);
    d.acos().to_degrees()
}

fn percentile(mut v: Vec<f32>, q: f32) -> f32 {
    v.sort_by(|a, b| a.partial_cmp(b).unwrap());
    v[((v.len() - 1) as f32 * q) as usize]
}

/// Renders `scene` and returns the cropped cloud with image normals and with radius normals.
fn both_methods(scene: &Scene, noise: bool, seed: u64) -> (Cloud, Vec<[f32; 3]>) {
    let cfg = VisionConfig {
        noise,
        ..Default::default()
    };
    let mut pipe = VisionPipeline::new(&cfg);
    let cam = pipe.camera_at(seed as usize % 9);
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    pipe.render(scene, &cam, &mut rng);
    pipe.oriented_cloud(&cam, &mut rng);
    let mut cloud = pipe.cloud().clone();
    let image = cloud.normals.clone();
    radius_normals(&mut cloud, cam.position(), 0.05, 10);
    (cloud, image)
}

fn tilted_plane() -> Scene {
    // z = -0.2 + 0.3 x - 0.2 y: normal (-0.3, 0.2, 1) normalised.
    let mesh = heightfield(41, 2.0, |x, y| -0.2 + 0.3 * x - 0.2 * y, |_, _| [0.5; 3]);
    Scene {
        objects: vec![SceneObject {
            id: ObjectId::Terrain,
            mesh: std::sync::Arc::new(mesh),
            pose: nalgebra::Isometry3::identity(),
        }],
        sun: Sun {
            direction: Vector3::new(0.0, 0.0, -1.0),
            color: [1.0; 3],
        },
    }
}

#[test]
fn both_methods_recover_a_plane_exactly_without_noise() {
    let truth = Vector3::new(-0.3f32, 0.2, 1.0).normalize();
    let (cloud, image) = both_methods(&tilted_plane(), false, 4);
    assert!(cloud.len() > 3000, "{}", cloud.len());
    for (i, (r, m)) in cloud.normals.iter().zip(&image).enumerate() {
        assert!(angle_deg(*m, truth.into()) < 0.5, "image normal {i}: {m:?}");
        assert!(
            angle_deg(*r, truth.into()) < 0.5,
            "radius normal {i}: {r:?}"
        );
    }
}

#[test]
fn methods_agree_on_a_noisy_plane_and_are_equally_accurate() {
    let truth: [f32; 3] = Vector3::new(-0.3f32, 0.2, 1.0).normalize().into();
    let (cloud, image) = both_methods(&tilted_plane(), true, 4);
    let err_image: Vec<f32> = image.iter().map(|n| angle_deg(*n, truth)).collect();
    let err_radius: Vec<f32> = cloud.normals.iter().map(|n| angle_deg(*n, truth)).collect();
    let (mi, mr) = (
        percentile(err_image.clone(), 0.5),
        percentile(err_radius.clone(), 0.5),
    );
    // 1 mm depth noise over ~6 mm pixel spacing: both are a few degrees off the truth.
    assert!(
        mi < 8.0 && mr < 8.0,
        "median errors: image {mi}, radius {mr}"
    );
    assert!(mi < 1.5 * mr, "image method much worse: {mi} vs {mr}");
}

#[test]
fn methods_agree_on_the_demo_scene() {
    for seed in [1, 2] {
        let (cloud, image) = both_methods(&demo_scene(seed, 96), true, seed);
        let diff: Vec<f32> = cloud
            .normals
            .iter()
            .zip(&image)
            .map(|(r, m)| angle_deg(*r, *m))
            .collect();
        let (median, p90) = (percentile(diff.clone(), 0.5), percentile(diff, 0.9));
        assert!(
            median < 5.0 && p90 < 15.0,
            "seed {seed}: median {median}, p90 {p90}"
        );
    }
}

#[test]
fn normals_face_the_camera() {
    let (cloud, image) = both_methods(&demo_scene(3, 64), true, 3);
    let eye = VisionPipeline::default().camera_at(3).position();
    for ((p, r), m) in cloud.points.iter().zip(&cloud.normals).zip(&image) {
        let to_eye = eye - Point3::from(*p);
        assert!(Vector3::from(*r).dot(&to_eye) >= 0.0 && Vector3::from(*m).dot(&to_eye) >= 0.0);
    }
}
