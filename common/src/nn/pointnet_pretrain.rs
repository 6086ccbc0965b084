//! Pre-training of the PointNet encoder without external data: classification of synthetic
//! shapes (sphere, box, cylinder, cone, torus, flat slab) of a few centimetres, randomly scaled,
//! rotated and placed inside the observation volume (arm-base frame, as the extractor sees
//! clouds), with sensor-like noise and uninformative random colours.

use std::path::Path;

use nalgebra::{UnitQuaternion, Vector3, Vector4};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use tch::nn::{self, OptimizerConfig};
use tch::{Device, Kind, Tensor};

use super::layers::{Linear, MlpBlock};
use super::pointnet::{PointNetEncoder, GLOBAL_DIM};

pub const SHAPE_CLASSES: usize = 6;

#[derive(Clone, Debug)]
pub struct PretrainConfig {
    pub colour: bool,
    pub steps: usize,
    pub batch: usize,
    pub points: usize,
    pub lr: f64,
    pub seed: u64,
}

impl Default for PretrainConfig {
    fn default() -> Self {
        Self { colour: false, steps: 400, batch: 32, points: 256, lr: 1e-3, seed: 0 }
    }
}

#[derive(Clone, Debug, PartialEq)]
pub struct PretrainReport {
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
            Vector3::new((big + small * w.cos()) * v.cos(), (big + small * w.cos()) * v.sin(), small * w.sin())
        }
        _ => Vector3::new(rng.random_range(-1.0..1.0), rng.random_range(-1.0..1.0), rng.random_range(-0.1..0.1)),
    }
}

/// A batch of shapes: points `[batch, points, 3 or 6]` and labels `[batch]`.
pub fn shape_batch(rng: &mut ChaCha8Rng, batch: usize, points: usize, colour: bool) -> (Tensor, Tensor) {
    let dim = if colour { 6 } else { 3 };
    let mut data = Vec::with_capacity(batch * points * dim);
    let mut labels = Vec::with_capacity(batch);
    for _ in 0..batch {
        let c = rng.random_range(0..SHAPE_CLASSES);
        labels.push(c as i64);
        let q: Vector4<f32> = Vector4::from_fn(|_, _| gauss(rng));
        let rot = UnitQuaternion::from_quaternion(nalgebra::Quaternion::from(q));
        let size = rng.random_range(0.02..0.07f32);
        let scale: Vector3<f32> = Vector3::from_fn(|_, _| size * rng.random_range(0.7..1.3f32));
        let centre = Vector3::new(rng.random_range(0.38..0.62), rng.random_range(-0.12..0.12), rng.random_range(-0.2..0.04));
        let tint: [f32; 3] = std::array::from_fn(|_| rng.random());
        for _ in 0..points {
            let p = centre + rot * shape_point(c, rng).component_mul(&scale) + Vector3::from_fn(|_, _| 0.001 * rng.random_range(-1.0..1.0f32));
            data.extend_from_slice(p.as_slice());
            if colour {
                data.extend(tint.iter().map(|t| (t + 0.05 * rng.random::<f32>()).min(1.0)));
            }
        }
    }
    (Tensor::from_slice(&data).view([batch as i64, points as i64, dim as i64]), Tensor::from_slice(&labels))
}

/// Trains a fresh encoder plus a classification head on synthetic shapes and saves the
/// encoder's weights to `out` (safetensors, loadable through `ExtractorConfig::pretrained`).
pub fn pretrain_pointnet(cfg: &PretrainConfig, out: &Path) -> anyhow::Result<PretrainReport> {
    tch::manual_seed(cfg.seed as i64);
    let mut rng = ChaCha8Rng::seed_from_u64(cfg.seed);
    let vs = nn::VarStore::new(Device::Cpu);
    let encoder = PointNetEncoder::new(&(vs.root() / "encoder"), if cfg.colour { 6 } else { 3 }, true);
    let hidden = MlpBlock::new(&(vs.root() / "cls_hidden"), GLOBAL_DIM, 256, true);
    let logits_layer = Linear::new(&(vs.root() / "cls_out"), 256, SHAPE_CLASSES as i64, true);
    let logits = |x: &Tensor| logits_layer.forward(&hidden.forward(&encoder.forward(x).1));
    let mut opt = nn::Adam::default().build(&vs, cfg.lr)?;
    let mut final_loss = f64::NAN;
    for _ in 0..cfg.steps {
        let (x, y) = shape_batch(&mut rng, cfg.batch, cfg.points, cfg.colour);
        let loss = logits(&x).cross_entropy_for_logits(&y);
        opt.backward_step(&loss);
        final_loss = loss.double_value(&[]);
    }
    let (x, y) = shape_batch(&mut rng, 256, cfg.points, cfg.colour);
    let predicted = tch::no_grad(|| logits(&x).argmax(-1, false));
    let test_accuracy = predicted.eq_tensor(&y).to_kind(Kind::Float).mean(Kind::Float).double_value(&[]);
    encoder.save(out)?;
    tracing::info!(final_loss, test_accuracy, file = %out.display(), "PointNet encoder pre-trained");
    Ok(PretrainReport { final_loss, test_accuracy })
}
