//! Speed of the octree feature extractor (for `learner bench`): 128 realistic depth-4 octrees
//! (batch 64 x 2 stacked frames) of terrain-with-rocks surfaces, about 600 depth-4 nodes each.
//! Reports medians after warm-up: batch building (index construction on the CPU, then upload),
//! forward, and forward + backward of the whole extractor (octree CNN + proprioception layer).
//! [`dump_octrees`] writes the same octrees to JSON for the ocnn baseline
//! (`scripts/ocnn_octree_bench.py`).

use std::path::Path;
use std::sync::Arc;
use std::time::Instant;

use anyhow::Context;
use nets::deferred::DeferredGrads;
use nets::extractor::{build_extractor, ObsBatch};
use nets::octree_index::OctreeIndex;
use nets::synthetic::surface_octree;
use nets::visual::VisualBatch;
use serde_json::json;
use tch::{nn, Device, Kind, Tensor};
use types::config::extractor::ExtractorConfig;
use types::obs::{Frame, Observation, Visual, PROPRIO_DIM, STACK};
use types::octree::{Octree, DEPTH, FEATURES, FULL_DEPTH};

/// Observations in a training batch (thesis Table 5.1).
pub const BATCH: usize = 64;

/// Benchmark sizes.
#[derive(Clone, Copy, Debug)]
pub struct BenchSize {
    pub batch: usize,
    pub warmup: usize,
    pub repeats: usize,
}

impl Default for BenchSize {
    fn default() -> Self {
        Self {
            batch: BATCH,
            warmup: 3,
            repeats: 10,
        }
    }
}

pub fn run(device: Device) -> anyhow::Result<serde_json::Value> {
    run_with(device, BenchSize::default())
}

fn sync(device: Device) {
    if let Device::Cuda(i) = device {
        tch::Cuda::synchronize(i as i64);
    }
}

/// CPU time (user + system) of this process in milliseconds.
fn process_cpu_ms() -> Option<f64> {
    let stat = procfs::process::Process::myself().ok()?.stat().ok()?;
    Some((stat.utime + stat.stime) as f64 * 1e3 / procfs::ticks_per_second() as f64)
}

/// A timed operation: median wall time and mean CPU time per call (both ms).
struct Timing {
    wall_ms: f64,
    cpu_ms: Option<f64>,
}

/// Times `f` after `warmup` untimed calls.
fn time_it(
    size: BenchSize,
    device: Device,
    mut f: impl FnMut() -> anyhow::Result<()>,
) -> anyhow::Result<Timing> {
    for _ in 0..size.warmup {
        f()?;
    }
    sync(device);
    let repeats = size.repeats.max(1);
    let mut times = Vec::with_capacity(repeats);
    let cpu0 = process_cpu_ms();
    for _ in 0..repeats {
        let t = Instant::now();
        f()?;
        sync(device);
        times.push(t.elapsed().as_secs_f64() * 1e3);
    }
    let cpu_ms = cpu0
        .zip(process_cpu_ms())
        .map(|(a, b)| (b - a) / repeats as f64);
    times.sort_by(f64::total_cmp);
    Ok(Timing {
        wall_ms: times[times.len() / 2],
        cpu_ms,
    })
}

fn observations(batch: usize) -> Vec<Observation> {
    (0..batch)
        .map(|i| {
            let frames = (0..STACK)
                .map(|f| {
                    let visual = Visual::Octree(surface_octree((i * STACK + f) as u64));
                    Arc::new(Frame {
                        visual,
                        vector: (0..PROPRIO_DIM).map(|k| (k as f32 * 0.1).sin()).collect(),
                    })
                })
                .collect();
            Observation { frames }
        })
        .collect()
}

/// All frames of `obs`, frame-major (entry `f * batch + i` is frame `f` of observation `i`),
/// the order in which [`ObsBatch::from_observations`] hands octrees to the extractor.
fn frame_major(obs: &[Observation]) -> impl Iterator<Item = &Frame> {
    (0..STACK).flat_map(move |f| obs.iter().map(move |o| &*o.frames[f]))
}

fn octree_of(frame: &Frame) -> &Octree {
    match &frame.visual {
        Visual::Octree(t) => t,
        _ => unreachable!("octree observations"),
    }
}

/// Writes the octrees of the benchmark's default batch (and each frame's proprioception) to
/// `path` as JSON, frame-major, for an outside baseline on exactly the same inputs. Returns
/// the number of octrees written.
pub fn dump_octrees(path: &Path) -> anyhow::Result<usize> {
    let obs = observations(BenchSize::default().batch);
    let octrees: Vec<serde_json::Value> = frame_major(&obs)
        .map(|f| {
            let t = octree_of(f);
            let s = t.structure();
            json!({
                "keys": t.keys, "features": t.features, "vector": f.vector,
                // The implied node counts, for the baseline to check its own octree against.
                "depth4_nodes": s.depth4.len(), "depth3_nodes": s.depth3.len(),
            })
        })
        .collect();
    let n = octrees.len();
    let doc = json!({
        "depth": DEPTH,
        "full_depth": FULL_DEPTH,
        "batch": obs.len(),
        "stack": STACK,
        "order": "frame-major: entry f * batch + i is stacked frame f of observation i",
        "key_order": "Morton keys of the occupied depth-4 leaves, x in the lowest bit of each triple",
        "channels": FEATURES,
        "octrees": octrees,
    });
    std::fs::write(path, serde_json::to_vec(&doc)?)
        .with_context(|| format!("writing {}", path.display()))?;
    Ok(n)
}

pub fn run_with(device: Device, size: BenchSize) -> anyhow::Result<serde_json::Value> {
    let _init = nets::init::Seeded::new(0);
    let obs = observations(size.batch);
    let refs: Vec<&Observation> = obs.iter().collect();
    let trees: Vec<&Octree> = frame_major(&obs).map(octree_of).collect();

    let index_build = time_it(size, Device::Cpu, || {
        OctreeIndex::build(&trees)?;
        Ok(())
    })?;
    let batch_build = time_it(size, device, || {
        ObsBatch::from_observations(&refs, device)?;
        Ok(())
    })?;
    let batch = ObsBatch::from_observations(&refs, device)?;
    let VisualBatch::Octree(octrees) = &batch.visual else {
        unreachable!("octree batch")
    };
    // Octet counts include the zero octet of each level.
    let depth4_nodes = 8 * (octrees.level4.num_octets - 1);
    let depth3_nodes = 8 * (octrees.level3.num_octets - 1);

    let vs = nn::VarStore::new(device);
    let mut extractor = build_extractor(
        &vs.root(),
        &ExtractorConfig::default(),
        (STACK * PROPRIO_DIM) as i64,
    )?;
    let params = vs.trainable_variables();
    // The plain autograd backward first, then the one training uses (deferred on the CPU).
    let forward_backward_autograd = time_it(size, device, || {
        let loss = extractor.forward(&batch).sum(Kind::Float);
        let _ = Tensor::run_backward(&[loss], &params, false, false);
        Ok(())
    })
    .context("forward + backward (autograd)")?;
    let deferred = extractor.defer_gradients();
    let forward = time_it(size, device, || {
        let _ = extractor.forward(&batch);
        Ok(())
    })?;
    let forward_nograd = time_it(size, device, || {
        let _ = tch::no_grad(|| extractor.forward(&batch));
        Ok(())
    })?;
    let forward_backward = time_it(size, device, || {
        let loss = extractor.forward(&batch).sum(Kind::Float);
        let pending = deferred
            .as_ref()
            .map(DeferredGrads::take)
            .unwrap_or_default();
        let inputs: Vec<&Tensor> = params
            .iter()
            .chain(pending.iter().map(|d| &d.boundary))
            .collect();
        let grads = Tensor::run_backward(&[loss], &inputs, false, false);
        // (Records of the untimed forward passes above are not in this loss.)
        for (record, grad) in pending.into_iter().zip(&grads[params.len()..]) {
            if grad.defined() {
                let _ = (record.finish)(grad);
            }
        }
        Ok(())
    })
    .context("forward + backward")?;
    let n = trees.len() as f64;
    Ok(json!({
        "device": format!("{device:?}"),
        "threads": tch::get_num_threads(),
        "octrees": trees.len(),
        "leaves_per_octree": trees.iter().map(|t| t.keys.len()).sum::<usize>() as f64 / n,
        "depth4_nodes_per_octree": depth4_nodes as f64 / n,
        "depth3_nodes_per_octree": depth3_nodes as f64 / n,
        "features_dim": extractor.features_dim(),
        "index_build_ms": index_build.wall_ms,
        "batch_build_ms": batch_build.wall_ms,
        "octree_forward_ms": forward.wall_ms,
        "octree_forward_nograd_ms": forward_nograd.wall_ms,
        "octree_forward_backward_ms": forward_backward.wall_ms,
        // libtorch's conv3d backward instead of `nets::octree_kernels` (the GPU's path).
        "octree_forward_backward_autograd_ms": forward_backward_autograd.wall_ms,
        "deferred_conv_backward": deferred.is_some(),
        // CPU time per call: on a machine shared with other work, cpu / threads is closer to
        // what an idle machine's wall time would be than the wall time itself.
        "cpu_ms_per_call": {
            "index_build": index_build.cpu_ms,
            "batch_build": batch_build.cpu_ms,
            "octree_forward": forward.cpu_ms,
            "octree_forward_backward": forward_backward.cpu_ms,
        },
    }))
}

/// Full TQC gradient steps per second on octree observations (thesis Table 5.1 sizes, the
/// octree CNN in actor and critics), each step sampling a batch of 64 from 512 transitions.
pub fn octree_steps_per_sec(device: Device, steps: usize) -> anyhow::Result<f64> {
    use crate::agent::Agent;
    use nets::policy::ExtractorSpec;
    use types::config::learner::LearnerConfig;
    use types::obs::ACTION_DIM;

    let cfg = LearnerConfig {
        learning_starts: 0,
        ..LearnerConfig::default()
    };
    let spec = ExtractorSpec::configured(&ExtractorConfig::default(), (STACK * PROPRIO_DIM) as i64);
    let mut agent = Agent::new(cfg, spec, ACTION_DIM as i64, device)?;
    let mut buffer = chained_buffer(|i| Frame {
        visual: Visual::Octree(surface_octree(i)),
        vector: vec![0.1; PROPRIO_DIM],
    });
    time_steps(&mut agent, &mut buffer, device, steps)
}

/// Gradient steps per second of the agent a run's config builds (extractors, asymmetric
/// critic, teacher, batch size), on synthetic frames of its observation's shape: realistic
/// octrees or point clouds, and each frame's vector as long as the config's.
pub fn config_steps_per_sec(
    cfg: &types::config::train::TrainConfig,
    device: Device,
    steps: usize,
) -> anyhow::Result<f64> {
    use types::config::vision::ObservationKind;
    let vision = &cfg.env.vision;
    let vector_len = vision.frame_vector_dim();
    let (observation, points, colour) = (vision.observation, vision.points, vision.color);
    anyhow::ensure!(
        observation != ObservationKind::EstimatedState,
        "env.vision.observation = \"estimated_state\": the learner sees flat frames; bench its \
         config with observation = \"state\""
    );
    let mut buffer = chained_buffer(|i| Frame {
        visual: match observation {
            ObservationKind::Octree => Visual::Octree(surface_octree(i)),
            ObservationKind::PointCloud => {
                Visual::Points(nets::synthetic::surface_cloud(i, points, colour))
            }
            _ => Visual::None,
        },
        vector: (0..vector_len)
            .map(|k| (0.1 * (k as u64 + i) as f32).sin())
            .collect(),
    });
    let mut learner = cfg.learner.clone();
    learner.learning_starts = 0;
    let mut agent = crate::agent::Agent::with_critic_extractor(
        learner,
        nets::configured::extractor_spec(cfg)?,
        nets::configured::critic_extractor_spec(cfg),
        types::obs::ACTION_DIM as i64,
        device,
    )?;
    agent.teacher = crate::networks::teacher(cfg, device)?;
    time_steps(&mut agent, &mut buffer, device, steps)
}

/// A replay buffer of 512 transitions chained one frame per environment step, as actors send
/// them: a transition's obs holds frames (t, t-1) and its next_obs (t+1, t), so a batch of 64
/// has about 192 distinct frames.
fn chained_buffer(frame: impl Fn(u64) -> Frame) -> crate::buffer::ReplayBuffer {
    use types::obs::{Stages, Transition, ACTION_DIM};
    const TRANSITIONS: usize = 512;
    let frames: Vec<Arc<Frame>> = (0..TRANSITIONS as u64 + 2)
        .map(|i| Arc::new(frame(i)))
        .collect();
    let mut buffer = crate::buffer::ReplayBuffer::new(1024, 0);
    for i in 0..TRANSITIONS {
        let f = |k: usize| frames[k].clone();
        buffer.push(Transition {
            actor_id: 0,
            episode_id: 0,
            step: i as u32,
            policy_version: 0,
            obs: Observation {
                frames: vec![f(i + 1), f(i)],
            },
            action: [0.1; ACTION_DIM],
            reward: -0.1,
            terminated: false,
            truncated: false,
            next_obs: Observation {
                frames: vec![f(i + 2), f(i + 1)],
            },
            stages: Stages::default(),
        });
    }
    buffer
}

/// Steps per second of `steps` gradient steps, after untimed ones (the allocator's pools and,
/// on CUDA, cuBLAS's handles and workspaces).
fn time_steps(
    agent: &mut crate::agent::Agent,
    buffer: &mut crate::buffer::ReplayBuffer,
    device: Device,
    steps: usize,
) -> anyhow::Result<f64> {
    let warmup = if device.is_cuda() { 20 } else { 2 };
    agent.train(buffer, warmup, 0)?;
    sync(device);
    let start = Instant::now();
    agent.train(buffer, steps, 0)?;
    sync(device);
    Ok(steps as f64 / start.elapsed().as_secs_f64())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bench_reports_every_figure() {
        let v = run_with(
            Device::Cpu,
            BenchSize {
                batch: 4,
                warmup: 0,
                repeats: 1,
            },
        )
        .unwrap();
        assert_eq!(v["octrees"], 8);
        assert_eq!(v["features_dim"], 512);
        for k in [
            "index_build_ms",
            "batch_build_ms",
            "octree_forward_ms",
            "octree_forward_backward_ms",
        ] {
            assert!(v[k].as_f64().unwrap() > 0.0, "{k}");
        }
        let nodes = v["depth4_nodes_per_octree"].as_f64().unwrap();
        assert!((300.0..1200.0).contains(&nodes), "{nodes}");
    }

    /// The published figures: `cargo test --release -p learner octree_bench -- --ignored --nocapture`.
    #[test]
    #[ignore]
    fn octree_bench_full() {
        tch::set_num_threads(2);
        println!("{}", run(Device::Cpu).unwrap());
        if tch::Cuda::is_available() {
            println!("{}", run(Device::Cuda(0)).unwrap());
        }
    }
}
