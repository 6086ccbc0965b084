//! `actor dataset`: frames labelled with the privileged object state, for pre-training the
//! perception network ([`nets::perception`]): octrees, or point clouds for a PointNet or DP3
//! network (`env.vision.perception_extractor`). The behaviour mixes the scripted oracle
//! with action noise of a per-episode scale (approach, descent, grasp and lift states, near
//! and far from the rocks) and uniform random actions, so the labels cover what a learning
//! policy visits. With a perception network configured (`observation = "estimated_state"`), a
//! fraction of the episodes is driven by the oracle aiming where that network puts the rock,
//! so the next network also learns the frames its predecessor's errors lead to (DAgger's
//! aggregation, Ross et al. 2011, applied to the perception). Every value comes from the seed:
//! the same seed gives the same file.

use anyhow::{bail, Result};
use nets::perception::PerceptionDataset;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};
use types::config::env::EnvConfig;
use types::config::vision::{ObservationKind, PerceptionExtractor};
use types::obs::{Visual, ACTION_DIM, PROPRIO_DIM};

use crate::env::GraspEnv;
use crate::scripted::ScriptedPolicy;

/// Scales of the Gaussian noise on the oracle's actions; one is drawn per episode.
const ORACLE_NOISE: [f32; 4] = [0.0, 0.1, 0.3, 0.6];
/// Fraction of episodes with uniform random actions.
const RANDOM_EPISODES: f64 = 0.15;

/// `frames` labelled frames from environments seeded `seed + w` for `workers` threads;
/// `perceived_fraction` of the episodes aim where the configured perception network puts the
/// rock (0 without one).
pub fn collect(
    cfg: &EnvConfig,
    frames: usize,
    seed: u64,
    workers: usize,
    perceived_fraction: f64,
) -> Result<PerceptionDataset> {
    let mut cfg = cfg.clone();
    cfg.vision.privileged_critic = false;
    if !(0.0..=1.0).contains(&perceived_fraction) {
        bail!("--perceived-fraction {perceived_fraction}: must be in [0, 1]");
    }
    if perceived_fraction > 0.0 {
        if cfg.vision.observation != ObservationKind::EstimatedState
            || cfg.vision.perception.is_none()
        {
            bail!("--perceived-fraction needs env.vision.observation = \"estimated_state\" and env.vision.perception");
        }
    } else {
        cfg.vision.observation = cfg.vision.perception_extractor.input();
        cfg.vision.perception_extractor = PerceptionExtractor::Octree;
        cfg.vision.perception = None;
    }
    let workers = workers.max(1);
    let parts: Vec<Result<PerceptionDataset>> = std::thread::scope(|s| {
        let handles: Vec<_> = (0..workers)
            .map(|w| {
                let cfg = cfg.clone();
                let n = frames / workers + usize::from(w < frames % workers);
                s.spawn(move || {
                    let seed = seed.wrapping_add(w as u64);
                    collect_one(cfg, n, seed, perceived_fraction)
                })
            })
            .collect();
        handles
            .into_iter()
            .map(|h| h.join().expect("dataset worker panicked"))
            .collect()
    });
    let mut all = PerceptionDataset::default();
    for p in parts {
        all.append(p?);
    }
    Ok(all)
}

fn collect_one(
    cfg: EnvConfig,
    frames: usize,
    seed: u64,
    perceived_fraction: f64,
) -> Result<PerceptionDataset> {
    let mut env = GraspEnv::new(cfg, seed)?;
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0xda7a);
    let mut oracle = ScriptedPolicy::default();
    let mut data = PerceptionDataset::default();
    let record = |env: &GraspEnv, data: &mut PerceptionDataset| {
        let frame = env.observation().newest();
        let visual = match &frame.visual {
            Visual::None => env.perceived_visual(),
            visual => Some(visual),
        };
        if let Some(visual) = visual {
            let proprio = &frame.vector[..PROPRIO_DIM];
            data.push(visual.clone(), proprio, &env.object_state());
        }
    };
    while data.len() < frames {
        env.reset(Some(rng.random()));
        oracle.perceived = rng.random_bool(perceived_fraction);
        oracle.reset();
        record(&env, &mut data);
        let random = !oracle.perceived && rng.random_bool(RANDOM_EPISODES);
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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_same_seed_gives_the_same_frames() {
        let cfg = EnvConfig::default();
        let a = collect(&cfg, 24, 3, 2, 0.0).unwrap();
        assert_eq!(a.len(), 24);
        assert_eq!(a.proprio.len(), 24 * PROPRIO_DIM);
        assert_eq!(a, collect(&cfg, 24, 3, 2, 0.0).unwrap());
        assert_ne!(a, collect(&cfg, 24, 4, 2, 0.0).unwrap());
    }

    /// Point clouds for a point-cloud perception network, of `points` coloured points.
    #[test]
    fn a_point_cloud_network_gets_point_cloud_frames() {
        let mut cfg = EnvConfig::default();
        cfg.vision.observation = ObservationKind::EstimatedState;
        cfg.vision.perception = Some("unused-without-perceived-episodes.safetensors".into());
        cfg.vision.perception_extractor = PerceptionExtractor::Dp3;
        cfg.vision.points = 64;
        let d = collect(&cfg, 6, 3, 1, 0.0).unwrap();
        assert_eq!(d.visual_kind(), Some(ObservationKind::PointCloud));
        for v in &d.visuals {
            let Visual::Points(c) = v else { unreachable!() };
            assert_eq!((c.len(), c.rgb.len()), (64, 64 * 3));
        }
    }

    /// Perceived episodes record the octree the perception read, with the proprioception
    /// alone (not the estimate) beside it.
    #[test]
    fn perceived_episodes_record_the_perceived_octrees() {
        let mut cfg = EnvConfig::default();
        cfg.vision.observation = ObservationKind::EstimatedState;
        cfg.vision.perception = Some(crate::env::shipped_perception());
        cfg.vision.privileged_critic = true;
        let d = collect(&cfg, 12, 5, 1, 1.0).unwrap();
        assert_eq!((d.len(), d.proprio.len()), (12, 12 * PROPRIO_DIM));
        assert!(d
            .visuals
            .iter()
            .all(|v| matches!(v, Visual::Octree(o) if o.validate().is_ok())));
        let mut octree_cfg = cfg.clone();
        octree_cfg.vision.perception = None;
        octree_cfg.vision.observation = ObservationKind::Octree;
        octree_cfg.vision.privileged_critic = false;
        let e = collect(&octree_cfg, 12, 5, 1, 0.5).unwrap_err();
        assert!(e.to_string().contains("estimated_state"), "{e}");
        let e = collect(&cfg, 12, 5, 1, 1.5).unwrap_err();
        assert!(e.to_string().contains("[0, 1]"), "{e}");
    }
}
