//! Multi-layer perceptrons initialised like PyTorch's `nn.Linear` (what SB3 uses).

use tch::nn::{self, Module};
use tch::Tensor;

use crate::init;

/// `nn.Linear(in_dim, out_dim)` with PyTorch's default initialisation:
/// weight and bias uniform in ±1/sqrt(in_dim) (kaiming_uniform with a = sqrt(5)).
pub fn torch_linear(p: nn::Path, in_dim: i64, out_dim: i64) -> nn::Linear {
    let bound = 1.0 / (in_dim as f64).sqrt();
    nn::Linear {
        ws: init::uniform_var(&p, "weight", &[out_dim, in_dim], bound),
        bs: Some(init::uniform_var(&p, "bias", &[out_dim], bound)),
    }
}

/// Linear layers with ReLU after each hidden layer (SB3's `create_mlp`). Layers are named
/// `0`, `1`, ... under the given path.
#[derive(Debug)]
pub struct Mlp {
    layers: Vec<nn::Linear>,
    /// ReLU after the last layer too (a latent network) or not (an output head).
    relu_last: bool,
}

impl Mlp {
    /// `in_dim -> hidden[0] -> ReLU -> ... -> hidden[n-1] -> ReLU`.
    pub fn latent(p: &nn::Path, in_dim: i64, hidden: &[i64]) -> Self {
        Self::build(p, in_dim, hidden, true)
    }

    /// `in_dim -> hidden... (ReLU) -> out_dim`, no activation on the output.
    pub fn head(p: &nn::Path, in_dim: i64, hidden: &[i64], out_dim: i64) -> Self {
        let widths: Vec<i64> = hidden.iter().copied().chain([out_dim]).collect();
        Self::build(p, in_dim, &widths, false)
    }

    fn build(p: &nn::Path, in_dim: i64, widths: &[i64], relu_last: bool) -> Self {
        let mut layers = Vec::with_capacity(widths.len());
        let mut last = in_dim;
        for (i, &w) in widths.iter().enumerate() {
            layers.push(torch_linear(p / i.to_string(), last, w));
            last = w;
        }
        Self { layers, relu_last }
    }

    /// Width of the output.
    pub fn out_dim(&self) -> i64 {
        self.layers.last().map_or(0, |l| l.ws.size()[0])
    }
}

impl Module for Mlp {
    fn forward(&self, xs: &Tensor) -> Tensor {
        let mut x = self.layers[0].forward(xs);
        for layer in &self.layers[1..] {
            x = layer.forward(&x.relu());
        }
        if self.relu_last {
            x = x.relu();
        }
        x
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use tch::{Device, Kind};

    #[test]
    fn shapes_and_init_bounds() {
        tch::manual_seed(0);
        let vs = nn::VarStore::new(Device::Cpu);
        let head = Mlp::head(&(vs.root() / "q"), 4, &[8, 8], 3);
        assert_eq!(head.out_dim(), 3);
        let y = head.forward(&Tensor::ones([2, 4], (Kind::Float, Device::Cpu)));
        assert_eq!(y.size(), vec![2, 3]);
        let vars = vs.variables();
        let w0 = &vars["q.0.weight"];
        assert!(w0.abs().max().double_value(&[]) <= 0.5 + 1e-6);
        let w1 = &vars["q.1.weight"];
        assert!(w1.abs().max().double_value(&[]) <= 1.0 / 8f64.sqrt() + 1e-6);
        let latent = Mlp::latent(&(vs.root() / "l"), 4, &[8]);
        let z = latent.forward(&Tensor::randn([5, 4], (Kind::Float, Device::Cpu)));
        assert!(z.min().double_value(&[]) >= 0.0);
    }
}
