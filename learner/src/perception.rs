//! `learner pretrain-perception`: supervised regression of the object state (the labels of
//! `actor dataset`) by the perception network, Adam on the Huber loss in centimetres, with the
//! last tenth of the frames (whole episodes) held out for the report. The trained network is
//! frozen afterwards (`env.vision.perception`).

use std::path::Path;

use anyhow::{ensure, Result};
use nets::perception::{ObjectEstimator, PerceptionBatch, PerceptionDataset};
use rand::seq::SliceRandom;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::Serialize;
use tch::nn::OptimizerConfig;
use tch::{Device, Kind, Reduction, Tensor};
use types::config::vision::PerceptionExtractor;
use types::obs::{OBJECT_STATE_DIM, PROPRIO_DIM};

#[derive(Clone, Debug)]
pub struct PerceptionTraining {
    pub steps: usize,
    pub batch: usize,
    pub lr: f64,
    pub seed: u64,
    /// The network's visual encoder; the dataset's frames must be its input.
    pub extractor: PerceptionExtractor,
}

impl Default for PerceptionTraining {
    fn default() -> Self {
        Self {
            steps: 6000,
            batch: 64,
            lr: 1e-3,
            seed: 0,
            extractor: PerceptionExtractor::Octree,
        }
    }
}

/// Held-out errors of the estimate (m): per component, and of the 3D offset.
#[derive(Clone, Debug, Default, Serialize)]
pub struct PerceptionReport {
    pub train_frames: usize,
    pub test_frames: usize,
    pub steps: usize,
    /// Mean training loss over the first and the last tenth of the steps.
    pub initial_loss: f64,
    pub final_loss: f64,
    /// Root mean squared error of dx, dy, dz, lift on the held-out frames.
    pub rmse: [f64; OBJECT_STATE_DIM],
    /// Median and 90th percentile of the 3D offset error.
    pub offset_error_median: f64,
    pub offset_error_p90: f64,
    /// The same figures for predicting the training mean (what the network must beat).
    pub baseline_rmse: [f64; OBJECT_STATE_DIM],
}

fn batch_of(
    net: &ObjectEstimator,
    data: &PerceptionDataset,
    idx: &[usize],
    device: Device,
) -> Result<(PerceptionBatch, Tensor)> {
    let visuals: Vec<_> = idx.iter().map(|&i| &data.visuals[i]).collect();
    let mut proprio = Vec::with_capacity(idx.len() * PROPRIO_DIM);
    let mut labels = Vec::with_capacity(idx.len() * OBJECT_STATE_DIM);
    for &i in idx {
        proprio.extend_from_slice(&data.proprio[i * PROPRIO_DIM..(i + 1) * PROPRIO_DIM]);
        labels.extend_from_slice(&data.labels[i * OBJECT_STATE_DIM..(i + 1) * OBJECT_STATE_DIM]);
    }
    let batch = net.batch(&visuals, &proprio)?;
    let labels = Tensor::from_slice(&labels)
        .view([idx.len() as i64, OBJECT_STATE_DIM as i64])
        .to_device(device);
    Ok((batch, labels))
}

/// Trains a fresh network on `data` and writes it to `out`.
pub fn pretrain(
    data: &PerceptionDataset,
    cfg: &PerceptionTraining,
    out: &Path,
) -> Result<PerceptionReport> {
    ensure!(
        data.len() >= 20,
        "{} frames: too few to train and test on",
        data.len()
    );
    ensure!(
        data.visual_kind() == Some(cfg.extractor.input()),
        "--extractor {}: the dataset's frames are {:?}, not its input (`actor dataset` with \
         env.vision.perception_extractor = \"{}\")",
        cfg.extractor,
        data.visual_kind().unwrap_or_default(),
        cfg.extractor
    );
    let _init = nets::init::Seeded::new(cfg.seed);
    let device = Device::Cpu;
    let mut rng = ChaCha8Rng::seed_from_u64(cfg.seed);
    // The last tenth of the frames, whole episodes: frames of one episode are nearly alike,
    // so a random split would test on the training episodes (1.7 cm median error there
    // against 4.2 cm on unseen ones, measured).
    let test_n = (data.len() / 10).max(1);
    let order: Vec<usize> = (0..data.len()).collect();
    let (train, test) = order.split_at(data.len() - test_n);
    let net = ObjectEstimator::new(cfg.extractor, device);
    let mut opt = tch::nn::Adam::default().build(net.var_store(), cfg.lr)?;
    let tenth = (cfg.steps / 10).max(1);
    let (mut first, mut last) = (0.0, 0.0);
    let mut pool: Vec<usize> = Vec::new();
    for step in 0..cfg.steps {
        if pool.len() < cfg.batch {
            pool = train.to_vec();
            pool.shuffle(&mut rng);
        }
        let idx: Vec<usize> = pool.split_off(pool.len() - cfg.batch.min(train.len()));
        let (batch, labels) = batch_of(&net, data, &idx, device)?;
        // Cosine decay to a tenth of the rate.
        let progress = step as f64 / cfg.steps as f64;
        opt.set_lr(cfg.lr * (0.1 + 0.9 * 0.5 * (1.0 + (std::f64::consts::PI * progress).cos())));
        // Huber loss in centimetres: robust to the few frames whose nearest rock switches.
        let loss =
            (net.forward(&batch) * 100.0).huber_loss(&(labels * 100.0), Reduction::Mean, 1.0);
        opt.backward_step(&loss);
        let l = loss.double_value(&[]);
        if step < tenth {
            first += l / tenth as f64;
        }
        if step >= cfg.steps - tenth {
            last += l / tenth as f64;
        }
        if step % 500 == 0 {
            tracing::info!(step, loss = l, "pretrain-perception");
        }
    }
    net.save(out)?;
    let mut report = evaluate(&net, data, test, train)?;
    (report.steps, report.initial_loss, report.final_loss) = (cfg.steps, first, last);
    Ok(report)
}

/// Errors of trained `weights` on every frame of `data` (a dataset it has not seen), with the
/// dataset's own mean as the baseline.
pub fn evaluate_weights(weights: &Path, data: &PerceptionDataset) -> Result<PerceptionReport> {
    ensure!(!data.is_empty(), "no frames to evaluate on");
    let net = ObjectEstimator::load(weights, Device::Cpu)?;
    let all: Vec<usize> = (0..data.len()).collect();
    let mut report = evaluate(&net, data, &all, &all)?;
    report.train_frames = 0;
    Ok(report)
}

/// Held-out errors of `net` on `test`, and of the mean of `train` as a baseline.
fn evaluate(
    net: &ObjectEstimator,
    data: &PerceptionDataset,
    test: &[usize],
    train: &[usize],
) -> Result<PerceptionReport> {
    let label = |i: usize, k: usize| data.labels[i * OBJECT_STATE_DIM + k] as f64;
    let mean: Vec<f64> = (0..OBJECT_STATE_DIM)
        .map(|k| train.iter().map(|&i| label(i, k)).sum::<f64>() / train.len() as f64)
        .collect();
    let mut sq = [0.0; OBJECT_STATE_DIM];
    let mut base = [0.0; OBJECT_STATE_DIM];
    let mut offset_errors = Vec::with_capacity(test.len());
    for chunk in test.chunks(128) {
        let (batch, _) = batch_of(net, data, chunk, Device::Cpu)?;
        let y = tch::no_grad(|| net.forward(&batch)).to_kind(Kind::Double);
        let y = Vec::<f64>::try_from(y.view([-1]))?;
        for (j, &i) in chunk.iter().enumerate() {
            let mut o = 0.0;
            for k in 0..OBJECT_STATE_DIM {
                let e = y[j * OBJECT_STATE_DIM + k] - label(i, k);
                sq[k] += e * e;
                base[k] += (mean[k] - label(i, k)).powi(2);
                if k < 3 {
                    o += e * e;
                }
            }
            offset_errors.push(o.sqrt());
        }
    }
    let n = test.len() as f64;
    let rmse = |s: [f64; OBJECT_STATE_DIM]| s.map(|v| (v / n).sqrt());
    Ok(PerceptionReport {
        train_frames: train.len(),
        test_frames: test.len(),
        rmse: rmse(sq),
        baseline_rmse: rmse(base),
        offset_error_median: crate::stats::percentile(&offset_errors, 50.0),
        offset_error_p90: crate::stats::percentile(&offset_errors, 90.0),
        ..Default::default()
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use types::obs::{PointCloud, Visual};
    use types::octree::Octree;

    /// A small "rock" at a place that follows from frame `i`, as an octree (one voxel at key
    /// `k` on a fixed floor) or as a coloured point cloud (8 points around the voxel's centre);
    /// the label is that place, so a working loop must fit it far better than the mean.
    fn toy(kind: PerceptionExtractor, n: usize) -> PerceptionDataset {
        let mut d = PerceptionDataset::default();
        let unit = 1.0 / 3f32.sqrt();
        for i in 0..n {
            let k = (i * 37 % 4096) as u16;
            let c = nets::perception::voxel_centre(k);
            let visual = if kind == PerceptionExtractor::Octree {
                let mut keys: Vec<u16> = (0..16).map(|j| j * 256).collect();
                if !keys.contains(&k) {
                    keys.push(k);
                }
                keys.sort_unstable();
                let features = keys
                    .iter()
                    .map(|_| [unit, unit, unit, 0.0, 0.5, 0.5, 0.5])
                    .collect();
                Visual::Octree(Octree { keys, features })
            } else {
                // The rock alone: a floor would leave max pooling to learn colour gating
                // first, more than this test's few steps teach.
                let centre = nets::visual::OBS_CENTRE;
                let half = nets::visual::OBS_HALF_EXTENT as f32;
                let mut xyz = Vec::new();
                for j in 0..8 {
                    let o = |b: usize| if j >> b & 1 == 1 { 0.01 } else { -0.01 };
                    xyz.extend((0..3).map(|a| centre[a] + c[a] * half + o(a)));
                }
                let rgb = vec![0.8; xyz.len()];
                Visual::Points(PointCloud { xyz, rgb })
            };
            d.push(
                visual,
                &[0.0; PROPRIO_DIM],
                &[c[0] * 0.2, c[1] * 0.2, c[2] * 0.2, 0.0],
            );
        }
        d
    }

    #[test]
    fn regression_beats_the_mean_on_a_toy_task_with_every_encoder() {
        for extractor in [
            PerceptionExtractor::Octree,
            PerceptionExtractor::Pointnet,
            PerceptionExtractor::Dp3,
        ] {
            let data = toy(extractor, 400);
            let out = std::env::temp_dir().join(format!(
                "perception_toy_{extractor}_{}.safetensors",
                std::process::id()
            ));
            let cfg = PerceptionTraining {
                steps: 300,
                batch: 32,
                lr: 3e-3,
                seed: 1,
                extractor,
            };
            let r = pretrain(&data, &cfg, &out).unwrap();
            let net = ObjectEstimator::load(&out, Device::Cpu).unwrap();
            assert_eq!(net.kind(), extractor);
            // The written weights, on the training frames and 50 more: they beat the mean there.
            let unseen = evaluate_weights(&out, &toy(extractor, 450)).unwrap();
            std::fs::remove_file(&out).ok();
            assert_eq!(unseen.test_frames, 450);
            assert!(
                unseen.rmse[0] < 0.5 * unseen.baseline_rmse[0],
                "{extractor}: {unseen:?}"
            );
            assert!(r.final_loss < r.initial_loss, "{extractor}: {r:?}");
            for k in 0..3 {
                assert!(r.rmse[k] < 0.5 * r.baseline_rmse[k], "{extractor}: {r:?}");
            }
            // The written file is the trained network.
            let e = net
                .estimate(&data.visuals[0], &data.proprio[..PROPRIO_DIM])
                .unwrap();
            assert!(e.iter().all(|v| v.is_finite()));
        }
    }

    #[test]
    fn the_extractor_must_read_the_datasets_frames() {
        let data = toy(PerceptionExtractor::Octree, 40);
        let cfg = PerceptionTraining {
            extractor: PerceptionExtractor::Dp3,
            ..Default::default()
        };
        let out = std::env::temp_dir().join("never_written.safetensors");
        let e = pretrain(&data, &cfg, &out).unwrap_err().to_string();
        assert!(e.contains("--extractor dp3"), "{e}");
        assert!(!out.exists());
    }
}
