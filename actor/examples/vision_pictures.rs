//! Pictures of the vision pipeline on a synthetic scene (no simulator needed):
//! `cargo run --release -p actor --example vision_pictures -- OUT_DIR [SEED]`.

use actor::vision::{synthetic::demo_scene, write_pictures, VisionPipeline};
use rand::SeedableRng;

fn main() -> anyhow::Result<()> {
    let mut args = std::env::args().skip(1);
    let out = std::path::PathBuf::from(args.next().unwrap_or_else(|| "vision_pictures".into()));
    let seed: u64 = args.next().map(|s| s.parse()).transpose()?.unwrap_or(1);
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let mut pipeline = VisionPipeline::default();
    let camera = pipeline.random_camera(&mut rng);
    for path in write_pictures(
        &mut pipeline,
        &demo_scene(seed, 128),
        &camera,
        &mut rng,
        &out,
    )? {
        println!("{}", path.display());
    }
    Ok(())
}
