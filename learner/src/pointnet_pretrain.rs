//! Pre-training of the PointNet encoder without external data: classification of synthetic
//! shapes (sphere, box, cylinder, cone, torus, flat slab) of a few centimetres, randomly scaled,
//! turned (any yaw, small tilt) and placed inside the observation volume (arm-base frame, as the extractor sees
//! clouds), with sensor-like noise and uninformative random colours.

use std::path::Path;

use nalgebra::{UnitQuaternion, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use tch::nn::{self, OptimizerConfig};
use tch::{Device, Kind, Tensor};

use nets::layers::{Linear, MlpBlock};
use nets::pointnet::{PointNetEncoder, GLOBAL_DIM};
use nets::visual::point_input;

pub const SHAPE_CLASSES: usize = 6;

#[derive(Clone, Debug)]
pub struct PretrainConfig {
    pub colour: bool,
    pub steps: usize,
    pub batch: usize,
    pub points: usize,
    pub lr: f64,
    pub seed: u64,
    /// Train on one batch over and over (a quick check that the loop fits data).
    pub fixed_batch: bool,
}

impl Default for PretrainConfig {
    fn default() -> Self {
        Self {
            colour: false,
            steps: 400,
            batch: 32,
            points: 256,
            lr: 1e-3,
            seed: 0,
            fixed_batch: false,
        }
    }
}

#[derive(Clone, Debug, PartialEq)]
pub struct PretrainReport {
    /// Mean loss over the first and the last tenth of the steps.
    pub initial_loss: f64,
    pub final_loss: f64,
    /// Accuracy on freshly drawn shapes (chance is 1 / 6).
    pub test_accuracy: f64,
}

/// A standard normal sample (Box-Muller).
fn gauss(rng: &mut ChaCha8Rng) -> f32 {
    let u: f32 = 1.0 - rng.random::<f32>();
    (-2.0 * u.ln()).sqrt() * (std::f32::consts::TAU * rng.random::<f32>()).cos()
}

/// One point on the surface of a unit shape of class `c`.
fn shape_point(c: usize, rng: &mut ChaCha8Rng) -> Vector3<f32> {
    let u: f32 = rng.random();
    let v: f32 = rng.random::<f32>() * std::f32::consts::TAU;
    match c {
        0 => {
            let n: Vector3<f32> = Vector3::from_fn(|_, _| gauss(rng));
            n.normalize()
        }
        1 => {
            let mut p: Vector3<f32> = Vector3::from_fn(|_, _| rng.random_range(-1.0..1.0));
            let axis = rng.random_range(0..3);
            p[axis] = if rng.random::<bool>() { 1.0 } else { -1.0 };
            p
        }
        2 => {
            if u < 0.7 {
                Vector3::new(v.cos(), v.sin(), rng.random_range(-1.0..1.0))
            } else {
                let r = rng.random::<f32>().sqrt();
                Vector3::new(r * v.cos(), r * v.sin(), if u < 0.85 { 1.0 } else { -1.0 })
            }
        }
        3 => {
            let r = rng.random::<f32>().sqrt();
            if u < 0.75 {
                Vector3::new(r * v.cos(), r * v.sin(), 1.0 - 2.0 * r)
            } else {
                Vector3::new(r * v.cos(), r * v.sin(), -1.0)
            }
        }
        4 => {
            let w: f32 = rng.random::<f32>() * std::f32::consts::TAU;
            let (big, small) = (0.7, 0.3);
            Vector3::new(
                (big + small * w.cos()) * v.cos(),
                (big + small * w.cos()) * v.sin(),
                small * w.sin(),
            )
        }
        _ => Vector3::new(
            rng.random_range(-1.0..1.0),
            rng.random_range(-1.0..1.0),
            rng.random_range(-0.1..0.1),
        ),
    }
}

/// A batch of shapes: points `[batch, points, 3 or 6]` and labels `[batch]`.
pub fn shape_batch(
    rng: &mut ChaCha8Rng,
    batch: usize,
    points: usize,
    colour: bool,
) -> (Tensor, Tensor) {
    let dim = if colour { 6 } else { 3 };
    let mut data = Vec::with_capacity(batch * points * dim);
    let mut labels = Vec::with_capacity(batch);
    for _ in 0..batch {
        let c = rng.random_range(0..SHAPE_CLASSES);
        labels.push(c as i64);
        // Resting shapes: random yaw, a small tilt.
        let tilt: Vector3<f32> = Vector3::new(0.2 * gauss(rng), 0.2 * gauss(rng), 0.0);
        let rot = UnitQuaternion::from_axis_angle(
            &Vector3::z_axis(),
            rng.random::<f32>() * std::f32::consts::TAU,
        ) * UnitQuaternion::from_scaled_axis(tilt);
        let size = rng.random_range(0.03..0.07f32);
        let scale: Vector3<f32> = Vector3::from_fn(|_, _| size * rng.random_range(0.85..1.15f32));
        let centre = Vector3::new(
            rng.random_range(0.38..0.62),
            rng.random_range(-0.12..0.12),
            rng.random_range(-0.2..0.04),
        );
        let tint: [f32; 3] = std::array::from_fn(|_| rng.random());
        for _ in 0..points {
            let p = centre
                + rot * shape_point(c, rng).component_mul(&scale)
                + Vector3::from_fn(|_, _| 0.001 * rng.random_range(-1.0..1.0f32));
            data.extend_from_slice(p.as_slice());
            if colour {
                data.extend(
                    tint.iter()
                        .map(|t| (t + 0.05 * rng.random::<f32>()).min(1.0)),
                );
            }
        }
    }
    (
        Tensor::from_slice(&data).view([batch as i64, points as i64, dim as i64]),
        Tensor::from_slice(&labels),
    )
}

/// Trains a fresh encoder plus a classification head on synthetic shapes and saves the
/// encoder's weights to `out` (safetensors, loadable through `ExtractorConfig::pretrained`).
pub fn pretrain_pointnet(cfg: &PretrainConfig, out: &Path) -> anyhow::Result<PretrainReport> {
    let _init = nets::init::Seeded::new(cfg.seed);
    let mut rng = ChaCha8Rng::seed_from_u64(cfg.seed);
    let vs = nn::VarStore::new(Device::Cpu);
    let encoder = PointNetEncoder::new(
        &(vs.root() / "encoder"),
        if cfg.colour { 6 } else { 3 },
        true,
    );
    let hidden = MlpBlock::new(&(vs.root() / "cls_hidden"), GLOBAL_DIM, 256, true);
    let logits_layer = Linear::new(&(vs.root() / "cls_out"), 256, SHAPE_CLASSES as i64, true);
    // The same input normalisation as the extractors apply.
    let input = |x: &Tensor| {
        let rgb = cfg.colour.then(|| x.narrow(-1, 3, 3));
        point_input(&x.narrow(-1, 0, 3), rgb.as_ref(), cfg.colour)
    };
    let logits = |x: &Tensor| logits_layer.forward(&hidden.forward(&encoder.forward(&input(x)).1));
    let mut opt = nn::Adam::default().build(&vs, cfg.lr)?;
    let mut losses = Vec::with_capacity(cfg.steps);
    let fixed = shape_batch(&mut rng, cfg.batch, cfg.points, cfg.colour);
    for _ in 0..cfg.steps {
        let (x, y) = if cfg.fixed_batch {
            (fixed.0.shallow_clone(), fixed.1.shallow_clone())
        } else {
            shape_batch(&mut rng, cfg.batch, cfg.points, cfg.colour)
        };
        let loss = logits(&x).cross_entropy_for_logits(&y);
        opt.backward_step(&loss);
        losses.push(loss.double_value(&[]));
    }
    let tenth = (cfg.steps / 10).max(1).min(losses.len().max(1));
    let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len().max(1) as f64;
    let (initial_loss, final_loss) = (
        mean(&losses[..tenth.min(losses.len())]),
        mean(&losses[losses.len().saturating_sub(tenth)..]),
    );
    let (x, y) = shape_batch(&mut rng, 256, cfg.points, cfg.colour);
    let predicted = tch::no_grad(|| logits(&x).argmax(-1, false));
    let test_accuracy = predicted
        .eq_tensor(&y)
        .to_kind(Kind::Float)
        .mean(Kind::Float)
        .double_value(&[]);
    encoder.save(out)?;
    tracing::info!(final_loss, test_accuracy, file = %out.display(), "PointNet encoder pre-trained");
    Ok(PretrainReport {
        initial_loss,
        final_loss,
        test_accuracy,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use nets::extractor::build_extractor;
    use types::config::extractor::{ExtractorConfig, ExtractorKind};

    #[test]
    fn shapes_are_inside_the_observation_volume() {
        let mut rng = ChaCha8Rng::seed_from_u64(0);
        let (x, y) = shape_batch(&mut rng, 12, 50, true);
        assert_eq!(x.size(), [12, 50, 6]);
        assert_eq!(y.size(), [12]);
        let v = Vec::<f32>::try_from(x.view([-1])).unwrap();
        for p in v.chunks(6) {
            assert!(
                (0.25..0.75).contains(&p[0])
                    && (-0.25..0.25).contains(&p[1])
                    && (-0.3..0.15).contains(&p[2]),
                "{p:?}"
            );
            assert!(p[3..].iter().all(|c| (0.0..=1.0).contains(c)));
        }
    }

    /// The real pre-training run (about a minute of CPU):
    /// `cargo test --release -p common --features nn pretraining_generalises -- --ignored`.
    #[test]
    #[ignore]
    fn pretraining_generalises() {
        let file =
            std::env::temp_dir().join(format!("pointnet_full_{}.safetensors", std::process::id()));
        let r = pretrain_pointnet(
            &PretrainConfig {
                steps: 300,
                batch: 16,
                points: 64,
                lr: 2e-3,
                ..Default::default()
            },
            &file,
        )
        .unwrap();
        assert!(r.test_accuracy > 2.0 / SHAPE_CLASSES as f64, "{r:?}");
        std::fs::remove_file(&file).ok();
    }

    #[test]
    fn pretraining_fits_and_its_weights_load_into_a_frozen_extractor() {
        let file = std::env::temp_dir().join(format!(
            "pointnet_pretrain_{}.safetensors",
            std::process::id()
        ));
        let cfg = PretrainConfig {
            steps: 40,
            batch: 12,
            points: 32,
            lr: 2e-3,
            fixed_batch: true,
            ..Default::default()
        };
        let r = pretrain_pointnet(&cfg, &file).unwrap();
        assert!(r.final_loss < 0.5 * r.initial_loss, "{r:?}");
        let vs = nn::VarStore::new(Device::Cpu);
        let ecfg = ExtractorConfig {
            kind: ExtractorKind::Pointnet1,
            colour: false,
            pretrained: Some(file.clone()),
            freeze_encoder: true,
            ..Default::default()
        };
        build_extractor(&vs.root(), &ecfg, 20).unwrap();
        assert_eq!(
            vs.trainable_variables().len(),
            2 * 4 + 2,
            "only the two head blocks and the aux layer train"
        );
        std::fs::remove_file(&file).ok();
    }
}
