//! Vision pipeline cost on a synthetic scene (3 x 3 m terrain of 128^2 vertices = 32k
//! triangles, 4 rocks, a gripper box), 128 x 128 camera: `cargo bench -p actor --bench vision`.

use std::time::Duration;

use actor::vision::{synthetic::demo_scene, VisionPipeline};
use criterion::{criterion_group, criterion_main, Criterion};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use types::config::vision::{Acquisition, ObservationKind, VisionConfig};

fn bench(c: &mut Criterion) {
    let scene = demo_scene(1, 128);
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    let mut g = c.benchmark_group("vision");
    g.warm_up_time(Duration::from_millis(500))
        .measurement_time(Duration::from_secs(2))
        .sample_size(30);

    let mut pipe = VisionPipeline::default();
    let cam = pipe.camera_at(4);
    g.bench_function("render", |b| b.iter(|| pipe.render(&scene, &cam, &mut rng)));
    g.bench_function("cloud_normals", |b| {
        b.iter(|| pipe.oriented_cloud(&cam, &mut rng))
    });
    g.bench_function("octree_build", |b| b.iter(|| pipe.octree_of_cloud()));
    let tree = pipe.octree_of_cloud();
    g.bench_function("octree_encode", |b| b.iter(|| tree.encode()));
    g.bench_function("observe_octree", |b| {
        b.iter(|| pipe.observe(&scene, &cam, &mut rng))
    });

    for (name, acquisition) in [
        ("observe_points_random", Acquisition::DepthRandom),
        ("observe_points_fps", Acquisition::DepthFps),
        ("observe_points_surface", Acquisition::Surface),
    ] {
        let cfg = VisionConfig {
            observation: ObservationKind::PointCloud,
            acquisition,
            ..Default::default()
        };
        let mut pipe = VisionPipeline::new(&cfg);
        g.bench_function(name, |b| b.iter(|| pipe.observe(&scene, &cam, &mut rng)));
    }
    g.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
