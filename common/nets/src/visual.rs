//! The visual half of an observation batch: every distinct frame of a batch in one tensor
//! form ([`VisualBatch`]: octrees with their network indices, or padded point clouds), and the
//! networks that encode it ([`VisualEncoder`]: the octree CNN, PointNet, DP3).

use tch::{Device, Tensor};
use thiserror::Error;

use super::deferred::DeferredGrads;
use super::octree_cnn::{OctreeBatch, OctreeCnn};
use super::octree_index::{OctreeIndex, OctreeIndexError};
use types::obs::Visual;
use types::octree::Octree;

/// Visual part of an [`ObsBatch`], all stacked frames of all samples, frame-major.
pub enum VisualBatch {
    None,
    /// `frames * B` octrees with their network indices, uploaded once.
    Octree(OctreeBatch),
    /// `frames * B` clouds padded to the largest one by repeating its first point.
    Points {
        /// `[frames * B, N, 3]`.
        xyz: Tensor,
        /// `[frames * B, N, 3]` in [0, 1], when colour is on.
        rgb: Option<Tensor>,
        /// `[frames * B, N]`: 1 for real points, 0 for padding (for mean pooling).
        weights: Tensor,
    },
}

/// Observations that cannot form a batch.
#[derive(Debug, Error, PartialEq)]
pub enum ObsBatchError {
    #[error("empty batch")]
    Empty,
    #[error("observation {0}: {1}")]
    Inconsistent(usize, String),
    #[error(transparent)]
    Octree(#[from] OctreeIndexError),
}

/// A network from the visual part of a batch to `[frames * B, out_dim]` features.
pub trait VisualEncoder: Send {
    fn out_dim(&self) -> i64;
    /// Panics when given a kind of visual data it was not built for (a programming error:
    /// inputs are checked when the batch is built).
    fn encode(&self, visual: &VisualBatch) -> Tensor;
    /// Leave weight gradients to records its forward passes push (see [`super::deferred`]),
    /// where the encoder has a faster backward of its own; `None` (the default): autograd.
    fn defer_gradients(&mut self) -> Option<DeferredGrads> {
        None
    }
}

impl VisualEncoder for OctreeCnn {
    fn out_dim(&self) -> i64 {
        self.fc.ws.size()[0]
    }
    fn encode(&self, visual: &VisualBatch) -> Tensor {
        match visual {
            VisualBatch::Octree(batch) => self.forward(batch),
            _ => panic!("the octree extractor needs octree observations"),
        }
    }
    fn defer_gradients(&mut self) -> Option<DeferredGrads> {
        OctreeCnn::defer_gradients(self)
    }
}

/// Centre of the observation volume in the arm-base frame (x 0.3..0.7, y -0.2..0.2,
/// z -0.28..0.12 m) and its half edge: point coordinates are mapped to [-1, 1]^3.
pub const OBS_CENTRE: [f32; 3] = [0.5, 0.0, -0.08];
pub const OBS_HALF_EXTENT: f64 = 0.2;

/// Normalised `[xyz]` or `[xyz, rgb]` on the channel axis; panics without colour when
/// `colour` is asked for.
pub fn point_input(xyz: &Tensor, rgb: Option<&Tensor>, colour: bool) -> Tensor {
    let centre = Tensor::from_slice(&OBS_CENTRE).to_device(xyz.device());
    let xyz = (xyz - centre) / OBS_HALF_EXTENT;
    match (colour, rgb) {
        (false, _) => xyz,
        (true, Some(rgb)) => Tensor::cat(&[&xyz, rgb], -1),
        (true, None) => panic!("this encoder was built for coloured point clouds"),
    }
}

/// The visual batch of `visuals` (observation index, frame), of the kind the first one is.
pub(crate) fn visual_batch(
    visuals: &[(usize, &Visual)],
    device: Device,
) -> Result<VisualBatch, ObsBatchError> {
    let Some((_, first)) = visuals.first() else {
        return Ok(VisualBatch::None);
    };
    Ok(match first {
        Visual::None => {
            if let Some((i, _)) = visuals.iter().find(|(_, v)| !matches!(v, Visual::None)) {
                return Err(ObsBatchError::Inconsistent(
                    *i,
                    "visual data in a batch without".into(),
                ));
            }
            VisualBatch::None
        }
        Visual::Octree(_) => {
            let mut trees: Vec<&Octree> = Vec::with_capacity(visuals.len());
            for (i, v) in visuals {
                match v {
                    Visual::Octree(t) => trees.push(t),
                    _ => return Err(ObsBatchError::Inconsistent(*i, "not an octree".into())),
                }
            }
            VisualBatch::Octree(OctreeBatch::new(&OctreeIndex::build(&trees)?, device))
        }
        Visual::Points(_) => points_batch(visuals, device)?,
    })
}

fn points_batch(
    visuals: &[(usize, &Visual)],
    device: Device,
) -> Result<VisualBatch, ObsBatchError> {
    let mut clouds = Vec::with_capacity(visuals.len());
    for (i, v) in visuals {
        match v {
            Visual::Points(c) => clouds.push((*i, c)),
            _ => return Err(ObsBatchError::Inconsistent(*i, "not a point cloud".into())),
        }
    }
    let colour = !clouds[0].1.rgb.is_empty();
    let n = clouds
        .iter()
        .map(|(_, c)| c.len())
        .max()
        .unwrap_or(0)
        .max(1);
    let (mut xyz, mut rgb, mut weights) = (Vec::new(), Vec::new(), Vec::new());
    for (i, c) in &clouds {
        if c.xyz.len() % 3 != 0
            || (colour && c.rgb.len() != c.xyz.len())
            || (!colour && !c.rgb.is_empty())
        {
            return Err(ObsBatchError::Inconsistent(
                *i,
                "xyz / rgb lengths do not match the batch".into(),
            ));
        }
        for p in 0..n {
            // Padding repeats the first point (an empty cloud is one point at the origin).
            let src = if p < c.len() { p } else { 0 };
            weights.push(if p < c.len() || (c.is_empty() && p == 0) {
                1f32
            } else {
                0.0
            });
            for k in 0..3 {
                xyz.push(c.xyz.get(3 * src + k).copied().unwrap_or(0.0));
                if colour {
                    rgb.push(c.rgb.get(3 * src + k).copied().unwrap_or(0.0));
                }
            }
        }
    }
    let m = clouds.len() as i64;
    let shape = [m, n as i64, 3];
    Ok(VisualBatch::Points {
        xyz: Tensor::from_slice(&xyz).view(shape).to_device(device),
        rgb: colour.then(|| Tensor::from_slice(&rgb).view(shape).to_device(device)),
        weights: Tensor::from_slice(&weights)
            .view([m, n as i64])
            .to_device(device),
    })
}
