//! `actor dataset`: frames labelled with the privileged object state, for pre-training the
//! perception network ([`common::nn::perception`]). The behaviour mixes the scripted oracle
//! with action noise of a per-episode scale (approach, descent, grasp and lift states, near
//! and far from the rocks) and uniform random actions, so the labels cover what a learning
//! policy visits. Every value comes from the seed: the same seed gives the same file.

use anyhow::Result;
use common::config::env::EnvConfig;
use common::config::vision::ObservationKind;
use common::nn::perception::PerceptionDataset;
use common::obs::{Visual, ACTION_DIM};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};

use crate::env::GraspEnv;
use crate::scripted::ScriptedPolicy;

/// Scales of the Gaussian noise on the oracle's actions; one is drawn per episode.
const ORACLE_NOISE: [f32; 4] = [0.0, 0.1, 0.3, 0.6];
/// Fraction of episodes with uniform random actions.
const RANDOM_EPISODES: f64 = 0.15;

/// `frames` labelled frames from environments seeded `seed + w` for `workers` threads.
pub fn collect(
    cfg: &EnvConfig,
    frames: usize,
    seed: u64,
    workers: usize,
) -> Result<PerceptionDataset> {
    let mut cfg = cfg.clone();
    cfg.vision.observation = ObservationKind::Octree;
    cfg.vision.perception = None;
    let workers = workers.max(1);
    let parts: Vec<Result<PerceptionDataset>> = std::thread::scope(|s| {
        let handles: Vec<_> = (0..workers)
            .map(|w| {
                let cfg = cfg.clone();
                let n = frames / workers + usize::from(w < frames % workers);
                s.spawn(move || collect_one(cfg, n, seed.wrapping_add(w as u64)))
            })
            .collect();
        handles
            .into_iter()
            .map(|h| h.join().expect("dataset worker panicked"))
            .collect()
    });
    let mut all = PerceptionDataset::default();
    for p in parts {
        let p = p?;
        all.octrees.extend(p.octrees);
        all.proprio.extend(p.proprio);
        all.labels.extend(p.labels);
    }
    Ok(all)
}

fn collect_one(cfg: EnvConfig, frames: usize, seed: u64) -> Result<PerceptionDataset> {
    let mut env = GraspEnv::new(cfg, seed)?;
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0xda7a);
    let mut oracle = ScriptedPolicy::default();
    let mut data = PerceptionDataset::default();
    let record = |env: &GraspEnv, data: &mut PerceptionDataset| {
        let frame = env.observation().newest();
        if let Visual::Octree(tree) = &frame.visual {
            data.push(tree.clone(), &frame.vector, &env.object_state());
        }
    };
    while data.len() < frames {
        env.reset(Some(rng.random()));
        oracle.reset();
        record(&env, &mut data);
        let random = rng.random_bool(RANDOM_EPISODES);
        let noise = Normal::new(0.0, ORACLE_NOISE[rng.random_range(0..ORACLE_NOISE.len())])?;
        while data.len() < frames {
            let action: [f32; ACTION_DIM] = if random {
                std::array::from_fn(|_| rng.random_range(-1.0..=1.0))
            } else {
                oracle
                    .act(&env)
                    .map(|a| (a + noise.sample(&mut rng)).clamp(-1.0, 1.0))
            };
            let r = env.step(action);
            record(&env, &mut data);
            if r.terminated || r.truncated {
                break;
            }
        }
    }
    Ok(data)
}
