//! The 3D Diffusion Policy point encoder (Ze et al. 2024) in the thesis' variant (section 5.5,
//! appendix figure 3): per point Linear + LayerNorm + ReLU blocks (64, 128, 256; with colour
//! 64, 128, 256, 512), mixed max + average pooling over the points, Linear + LayerNorm.
//! Coordinates enter normalised to the observation volume ([`super::visual::point_input`]).

use tch::{nn, Tensor};

use super::layers::{mixed_pool, LayerNorm, Linear, MlpBlock};
use super::visual::{point_input, VisualBatch, VisualEncoder};

/// Point-wise channels without and with colour.
pub const DP3_CHANNELS: [&[i64]; 2] = [&[64, 128, 256], &[64, 128, 256, 512]];

pub struct Dp3Encoder {
    pub blocks: Vec<MlpBlock>,
    pub out: Linear,
    pub out_norm: LayerNorm,
    pub colour: bool,
}

impl Dp3Encoder {
    pub fn new(path: &nn::Path, colour: bool, out_dim: i64) -> Self {
        let channels = DP3_CHANNELS[colour as usize];
        let mut in_dim = if colour { 6 } else { 3 };
        let mut blocks = Vec::new();
        for (i, &c) in channels.iter().enumerate() {
            blocks.push(MlpBlock::new(&(path / format!("mlp{i}")), in_dim, c, true));
            in_dim = c;
        }
        Self {
            blocks,
            out: Linear::new(&(path / "out"), 2 * in_dim, out_dim, true),
            out_norm: LayerNorm::new(&(path / "out_norm"), out_dim, true),
            colour,
        }
    }
}

impl VisualEncoder for Dp3Encoder {
    fn out_dim(&self) -> i64 {
        self.out.ws.size()[0]
    }

    fn encode(&self, visual: &VisualBatch) -> Tensor {
        let VisualBatch::Points { xyz, rgb, weights } = visual else {
            panic!("the DP3 encoder needs point-cloud observations");
        };
        let mut h = point_input(xyz, rgb.as_ref(), self.colour);
        for b in &self.blocks {
            h = b.forward(&h);
        }
        self.out_norm
            .forward(&self.out.forward(&mixed_pool(&h, weights)))
    }
}
