//! Weight initialisation from a seeded stream owned by the building thread.
//!
//! torch's generator is one per process: a network built right after `tch::manual_seed` gets
//! other weights whenever another thread draws in between (parallel tests, two agents in one
//! process). Networks built while a [`Seeded`] guard lives draw from this thread's own ChaCha
//! stream instead, so the same seed gives the same weights whatever other threads do. Without
//! a guard the draws come from torch's generator, as `nn::Init` does.

use std::cell::RefCell;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use tch::nn::{self, Init};
use tch::{Device, Tensor};

thread_local! {
    static STREAM: RefCell<Option<ChaCha8Rng>> = const { RefCell::new(None) };
}

/// While alive, this thread's initialisations draw from a stream seeded by `seed`; dropping
/// it restores the stream that was active before (guards nest).
#[must_use = "the seed applies only while the guard lives"]
pub struct Seeded {
    previous: Option<ChaCha8Rng>,
}

impl Seeded {
    pub fn new(seed: u64) -> Self {
        let previous = STREAM.replace(Some(ChaCha8Rng::seed_from_u64(seed)));
        Self { previous }
    }
}

impl Drop for Seeded {
    fn drop(&mut self) {
        STREAM.set(self.previous.take());
    }
}

/// A `dims` tensor uniform in ±`bound` on `device`.
pub fn uniform(dims: &[i64], bound: f64, device: Device) -> Tensor {
    STREAM.with_borrow_mut(|stream| match stream {
        Some(rng) => {
            let n: i64 = dims.iter().product();
            let b = bound as f32;
            let v: Vec<f32> = (0..n).map(|_| rng.random_range(-b..b)).collect();
            Tensor::from_slice(&v).view(dims).to_device(device)
        }
        None => nn::init(
            Init::Uniform {
                lo: -bound,
                up: bound,
            },
            dims,
            device,
        ),
    })
}

/// A trainable variable `name` under `path`, uniform in ±`bound`.
pub fn uniform_var(path: &nn::Path, name: &str, dims: &[i64], bound: f64) -> Tensor {
    path.var_copy(name, &uniform(dims, bound, path.device()))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_seed_gives_the_same_weights_whatever_torch_draws_meanwhile() {
        let draw = |seed, disturb: bool| {
            let _seed = Seeded::new(seed);
            let a = uniform(&[3, 4], 0.5, Device::Cpu);
            if disturb {
                let _ = Tensor::randn([100], (tch::Kind::Float, Device::Cpu));
            }
            (a, uniform(&[5], 0.5, Device::Cpu))
        };
        let (a, b) = draw(7, false);
        let (c, d) = draw(7, true);
        assert!(a.equal(&c) && b.equal(&d));
        assert!(!a.equal(&draw(8, false).0), "another seed, other weights");
        assert!(a.abs().max().double_value(&[]) < 0.5);
        assert!(!a.equal(&b.narrow(0, 0, 1).expand([3, 4], false)));
    }

    #[test]
    fn guards_nest_and_restore_the_outer_stream() {
        let outer = |inner: bool| {
            let _seed = Seeded::new(1);
            let first = uniform(&[4], 1.0, Device::Cpu);
            if inner {
                let _inner = Seeded::new(2);
                let _ = uniform(&[4], 1.0, Device::Cpu);
            }
            (first, uniform(&[4], 1.0, Device::Cpu))
        };
        let (a, b) = outer(false);
        let (c, d) = outer(true);
        assert!(a.equal(&c) && b.equal(&d));
    }
}
