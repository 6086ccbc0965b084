//! CPU time per stage of the vision pipeline on synthetic scenes, measured as this thread's
//! time on the CPU (CLOCK_THREAD_CPUTIME_ID), so the figures hold on a busy machine:
//! `cargo run --release -p actor --example vision_timing -- [ITERATIONS]`.

use actor::vision::{synthetic::demo_scene, VisionPipeline};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use types::config::vision::{Acquisition, NormalMethod, ObservationKind, VisionConfig};

#[repr(C)]
struct Timespec {
    tv_sec: i64,
    tv_nsec: i64,
}

extern "C" {
    fn clock_gettime(clock: i32, ts: *mut Timespec) -> i32;
}

/// Nanoseconds this thread has spent on a CPU (Linux, 64-bit).
fn cpu_ns() -> u64 {
    const CLOCK_THREAD_CPUTIME_ID: i32 = 3;
    let mut ts = Timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: clock_gettime writes one timespec into valid memory.
    let rc = unsafe { clock_gettime(CLOCK_THREAD_CPUTIME_ID, &mut ts) };
    assert_eq!(rc, 0, "clock_gettime");
    ts.tv_sec as u64 * 1_000_000_000 + ts.tv_nsec as u64
}

fn per_iter_us(iters: usize, mut f: impl FnMut()) -> f64 {
    f();
    let t = cpu_ns();
    for _ in 0..iters {
        f();
    }
    (cpu_ns() - t) as f64 / iters as f64 / 1e3
}

fn main() {
    let iters: usize = std::env::args()
        .nth(1)
        .and_then(|s| s.parse().ok())
        .unwrap_or(200);
    let scene = demo_scene(1, 128);
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    let mut pipe = VisionPipeline::default();
    let cam = pipe.camera_at(4);
    let tris: usize = scene.objects.iter().map(|o| o.mesh.triangles.len()).sum();
    println!(
        "scene: {tris} triangles, camera {}x{}",
        cam.width, cam.height
    );
    println!(
        "render            {:8.1} us",
        per_iter_us(iters, || pipe.render(&scene, &cam, &mut rng))
    );
    println!(
        "cloud + normals   {:8.1} us",
        per_iter_us(iters, || pipe.oriented_cloud(&cam, &mut rng))
    );
    println!(
        "octree build      {:8.1} us",
        per_iter_us(iters, || drop(pipe.octree_of_cloud()))
    );
    let tree = pipe.octree_of_cloud();
    println!(
        "octree encode     {:8.1} us",
        per_iter_us(iters, || drop(std::hint::black_box(tree.encode())))
    );
    println!(
        "observe (octree)  {:8.1} us",
        per_iter_us(iters, || drop(pipe.observe(&scene, &cam, &mut rng)))
    );
    let cfg = VisionConfig {
        normals: NormalMethod::Radius,
        ..Default::default()
    };
    let mut radius = VisionPipeline::new(&cfg);
    println!(
        "observe (octree, radius normals) {:8.1} us",
        per_iter_us(iters / 10 + 1, || drop(
            radius.observe(&scene, &cam, &mut rng)
        ))
    );
    for (name, acquisition) in [
        ("random", Acquisition::DepthRandom),
        ("fps", Acquisition::DepthFps),
        ("surface", Acquisition::Surface),
    ] {
        let cfg = VisionConfig {
            observation: ObservationKind::PointCloud,
            acquisition,
            ..Default::default()
        };
        let mut p = VisionPipeline::new(&cfg);
        let us = per_iter_us(iters / 4 + 1, || drop(p.observe(&scene, &cam, &mut rng)));
        println!("observe (points, {name:7}) {us:8.1} us");
    }
    // Typical sizes over seeds and mounts.
    let (mut leaves, mut points) = (vec![], vec![]);
    for seed in 0..6 {
        let scene = demo_scene(seed, 128);
        for m in 0..9 {
            let cam = pipe.camera_at(m);
            if let (types::obs::Visual::Octree(t), _) = pipe.observe(&scene, &cam, &mut rng) {
                leaves.push(t.len());
                points.push(pipe.cloud().len());
            }
        }
    }
    let stats = |v: &mut Vec<usize>| {
        v.sort();
        (v[0], v[v.len() / 2], v[v.len() - 1])
    };
    println!(
        "leaves per frame (min, median, max): {:?}",
        stats(&mut leaves)
    );
    println!(
        "cropped points per frame (min, median, max): {:?}",
        stats(&mut points)
    );
    println!(
        "encoded bytes at the median: {}",
        4 + 16 * leaves[leaves.len() / 2]
    );
}
