//! Feature extractors: observation batch -> feature tensor.
//!
//! Every visual extractor sends all stacked frames through the same weights and returns
//! `[visual(t), visual(t-1), aux(t), aux(t-1)]` (thesis Table 4.1: 2 x 248 + 2 x 8 = 512).
//! Visual data of a batch is stored frame-major: entry `f * B + i` is frame `f` of sample `i`.

use std::collections::HashMap;
use std::sync::Arc;

use tch::{nn, Device, Tensor};

use super::deferred::DeferredGrads;
use super::dp3::Dp3Encoder;
use super::layers::Linear;
use super::octree_cnn::OctreeCnn;
use super::pointnet::{PointNetApproach, PointNetExtractor};
use super::visual::{visual_batch, ObsBatchError, VisualBatch, VisualEncoder};
use types::config::extractor::{ExtractorConfig, ExtractorKind};
use types::obs::{Frame, Observation, Visual, PROPRIO_DIM};

/// A batch of observations in the form the extractors consume.
pub struct ObsBatch {
    /// Proprioception of the stacked frames, newest first, concatenated: [B, STACK * PROPRIO_DIM];
    /// or the flat state for tasks without vision: [B, D].
    pub vector: Tensor,
    /// The batch's distinct frames (one entry per `Arc<Frame>`, however many slots hold it),
    /// in the order they first occur frame-major.
    pub visual: VisualBatch,
    /// `[frames * B]` (int64): the entry of `visual` at each frame-major slot; `None` when
    /// every slot holds its own frame.
    pub visual_rows: Option<Tensor>,
    /// Set by [`ObsBatch::following`]: what a network that has just encoded an earlier batch's
    /// frames still has to encode for this one.
    pub after: Option<Following>,
}

/// A batch's frames relative to an earlier batch (`next_obs` after `obs`: of each stack of
/// two, one frame is new), so a network encodes each distinct frame once per update.
pub struct Following {
    /// The distinct frames the earlier batch does not hold (`VisualBatch::None` if none).
    pub visual: VisualBatch,
    /// `[frames * B]` (int64): each slot's row in `cat(earlier's encoded frames, encoded
    /// visual)`.
    pub rows: Tensor,
}

/// Distinct frames of `obs` in frame-major order of first occurrence, with the observation
/// each was first seen in, and each frame-major slot's index among them.
fn distinct_frames<'a>(
    obs: &[&'a Observation],
    known: &HashMap<*const Frame, usize>,
) -> (Vec<(usize, &'a Visual)>, Vec<i64>) {
    let frames = obs.first().map_or(0, |o| o.frames.len());
    let mut index: HashMap<*const Frame, usize> = known.clone();
    let mut distinct = Vec::new();
    let mut rows = Vec::with_capacity(frames * obs.len());
    for f in 0..frames {
        for (i, o) in obs.iter().enumerate() {
            let frame = &o.frames[f];
            let row = *index.entry(Arc::as_ptr(frame)).or_insert_with(|| {
                distinct.push((i, &frame.visual));
                known.len() + distinct.len() - 1
            });
            rows.push(row as i64);
        }
    }
    (distinct, rows)
}

fn frame_index(obs: &[&Observation]) -> HashMap<*const Frame, usize> {
    let mut index = HashMap::new();
    let frames = obs.first().map_or(0, |o| o.frames.len());
    for f in 0..frames {
        for o in obs {
            let n = index.len();
            index.entry(Arc::as_ptr(&o.frames[f])).or_insert(n);
        }
    }
    index
}

impl ObsBatch {
    /// A batch of flat observations (no visual data): `[B, D]`.
    pub fn flat(vector: Tensor) -> Self {
        Self {
            vector,
            visual: VisualBatch::None,
            visual_rows: None,
            after: None,
        }
    }

    /// [`ObsBatch::from_observations`] plus what a network must still encode after it has
    /// encoded the distinct frames of `earlier` ([`FeatureExtractor::forward_following`]).
    pub fn following(
        obs: &[&Observation],
        earlier: &[&Observation],
        device: Device,
    ) -> Result<Self, ObsBatchError> {
        let mut batch = Self::from_observations(obs, device)?;
        if matches!(batch.visual, VisualBatch::None) {
            return Ok(batch);
        }
        let (new, rows) = distinct_frames(obs, &frame_index(earlier));
        batch.after = Some(Following {
            visual: if new.is_empty() {
                VisualBatch::None
            } else {
                visual_batch(&new, device)?
            },
            rows: Tensor::from_slice(&rows).to_device(device),
        });
        Ok(batch)
    }

    /// Builds a batch from observations: vectors concatenated newest first, visual data
    /// frame-major, each distinct frame once (octree indices built here, on the CPU, then
    /// uploaded to `device`).
    pub fn from_observations(obs: &[&Observation], device: Device) -> Result<Self, ObsBatchError> {
        let first = obs.first().ok_or(ObsBatchError::Empty)?;
        let frames = first.frames.len();
        let dim = first
            .frames
            .first()
            .map(|f| f.vector.len())
            .ok_or(ObsBatchError::Empty)?;
        let mut vector = Vec::with_capacity(obs.len() * frames * dim);
        for (i, o) in obs.iter().enumerate() {
            if o.frames.len() != frames {
                return Err(ObsBatchError::Inconsistent(
                    i,
                    format!("{} frames, expected {frames}", o.frames.len()),
                ));
            }
            for f in &o.frames {
                if f.vector.len() != dim {
                    return Err(ObsBatchError::Inconsistent(
                        i,
                        format!("vector of {}, expected {dim}", f.vector.len()),
                    ));
                }
                vector.extend_from_slice(&f.vector);
            }
        }
        let vector = Tensor::from_slice(&vector)
            .view([obs.len() as i64, (frames * dim) as i64])
            .to_device(device);
        let (visuals, rows) = distinct_frames(obs, &HashMap::new());
        let visual = visual_batch(&visuals, device)?;
        let repeats = visuals.len() < rows.len();
        Ok(Self {
            vector,
            visual_rows: (repeats && !matches!(visual, VisualBatch::None))
                .then(|| Tensor::from_slice(&rows).to_device(device)),
            visual,
            after: None,
        })
    }
}

/// Maps an observation batch to features for the actor and critic heads.
pub trait FeatureExtractor: Send {
    fn features_dim(&self) -> i64;
    fn forward(&self, obs: &ObsBatch) -> Tensor;

    /// [`Self::forward`] and, for a visual extractor, the batch's encoded distinct frames
    /// (`[distinct, out]`) for a following batch to reuse.
    fn forward_keeping(&self, obs: &ObsBatch) -> (Tensor, Option<Tensor>) {
        (self.forward(obs), None)
    }

    /// The features of a batch built by [`ObsBatch::following`], encoding only the frames the
    /// earlier batch lacked: `earlier` is that batch's [`Self::forward_keeping`] output, from
    /// these same weights. As [`Self::forward`] without either.
    fn forward_following(&self, obs: &ObsBatch, earlier: Option<&Tensor>) -> Tensor {
        let _ = earlier;
        self.forward(obs)
    }

    /// See [`VisualEncoder::defer_gradients`]; `None` for extractors without one.
    fn defer_gradients(&mut self) -> Option<DeferredGrads> {
        None
    }
}

/// The observation vector itself (tasks without vision), or the chosen columns of it (a
/// policy that must not read a privileged part of the vector).
pub struct FlatExtractor {
    dim: i64,
    /// Indices into `ObsBatch::vector`, in order; `None`: all of it.
    columns: Option<Tensor>,
}

impl FlatExtractor {
    /// The identity on a vector of `dim` values.
    pub fn new(dim: i64) -> Self {
        Self { dim, columns: None }
    }
}

impl FeatureExtractor for FlatExtractor {
    fn features_dim(&self) -> i64 {
        self.dim
    }
    fn forward(&self, obs: &ObsBatch) -> Tensor {
        match &self.columns {
            Some(c) => obs.vector.index_select(1, c),
            None => obs.vector.shallow_clone(),
        }
    }
}

/// A visual encoder plus the proprioception layer (10 -> 8, ReLU), both shared by all frames.
pub struct StackedExtractor {
    pub visual: Box<dyn VisualEncoder>,
    pub aux: Linear,
    pub frames: i64,
    /// The proprioception's columns of the observation vector where frames carry more (a
    /// privileged tail the policy must not read); `None`: the whole vector.
    pub columns: Option<Tensor>,
}

impl FeatureExtractor for StackedExtractor {
    fn features_dim(&self) -> i64 {
        self.frames * (self.visual.out_dim() + self.aux.ws.size()[0])
    }

    fn forward(&self, obs: &ObsBatch) -> Tensor {
        self.forward_keeping(obs).0
    }

    fn forward_keeping(&self, obs: &ObsBatch) -> (Tensor, Option<Tensor>) {
        let encoded = self.visual.encode(&obs.visual);
        let slots = match &obs.visual_rows {
            Some(rows) => encoded.index_select(0, rows),
            None => encoded.shallow_clone(),
        };
        (self.assemble(obs, &slots), Some(encoded))
    }

    fn forward_following(&self, obs: &ObsBatch, earlier: Option<&Tensor>) -> Tensor {
        let (Some(after), Some(earlier)) = (&obs.after, earlier) else {
            return self.forward(obs);
        };
        let known = match &after.visual {
            VisualBatch::None => earlier.shallow_clone(),
            new => Tensor::cat(&[earlier, &self.visual.encode(new)], 0),
        };
        self.assemble(obs, &known.index_select(0, &after.rows))
    }

    fn defer_gradients(&mut self) -> Option<DeferredGrads> {
        self.visual.defer_gradients()
    }
}

impl StackedExtractor {
    /// `[visual(t), visual(t-1), aux(t), aux(t-1)]` from the encoded frame-major slots.
    fn assemble(&self, obs: &ObsBatch, slots: &Tensor) -> Tensor {
        let b = obs.vector.size()[0];
        let proprio = match &self.columns {
            Some(c) => obs.vector.index_select(1, c),
            None => obs.vector.shallow_clone(),
        };
        let aux = self
            .aux
            .forward(&proprio.view([b, self.frames, PROPRIO_DIM as i64]))
            .relu()
            .view([b, -1]);
        let v = slots
            .view([self.frames, b, -1])
            .permute([1, 0, 2])
            .reshape([b, -1]);
        Tensor::cat(&[v, aux], 1)
    }
}

/// Builds the extractor that `cfg` describes under `path`. `vector_dim` is the length of an
/// observation's vector (all frames): the flat feature size, or `frames * PROPRIO_DIM`.
pub fn build_extractor(
    path: &nn::Path,
    cfg: &ExtractorConfig,
    vector_dim: i64,
) -> anyhow::Result<Box<dyn FeatureExtractor>> {
    build_extractor_reading(path, cfg, vector_dim, None)
}

/// [`build_extractor`] whose proprioception layer reads only `columns` of the observation
/// vector (`vector_dim` of them, frame by frame), where frames carry more than proprioception.
pub fn build_extractor_reading(
    path: &nn::Path,
    cfg: &ExtractorConfig,
    vector_dim: i64,
    columns: Option<&[i64]>,
) -> anyhow::Result<Box<dyn FeatureExtractor>> {
    use types::config::Validate;
    cfg.validate("extractor")?;
    if let Some(c) = columns {
        anyhow::ensure!(
            c.len() as i64 == vector_dim && c.iter().all(|&i| i >= 0),
            "extractor: {vector_dim} non-negative `columns` expected, got {c:?}"
        );
    }
    let columns = columns.map(|c| Tensor::from_slice(c).to_device(path.device()));
    if cfg.kind == ExtractorKind::Flat {
        return Ok(Box::new(FlatExtractor {
            dim: vector_dim,
            columns,
        }));
    }
    let p = PROPRIO_DIM as i64;
    anyhow::ensure!(
        vector_dim > 0 && vector_dim % p == 0,
        "a visual extractor needs frames x {p} proprioceptive values, got {vector_dim}"
    );
    let visual: Box<dyn VisualEncoder> = match cfg.kind {
        ExtractorKind::Octree => Box::new(OctreeCnn::new(&(path / "octree"), cfg.visual_dim)),
        ExtractorKind::Dp3 => {
            Box::new(Dp3Encoder::new(&(path / "dp3"), cfg.colour, cfg.visual_dim))
        }
        ExtractorKind::Pointnet1 | ExtractorKind::Pointnet2 => {
            let approach = if cfg.kind == ExtractorKind::Pointnet1 {
                PointNetApproach::Global
            } else {
                PointNetApproach::GlobalAndPointwise
            };
            Box::new(PointNetExtractor::new(&(path / "pointnet"), approach, cfg)?)
        }
        ExtractorKind::Flat => unreachable!(),
    };
    let aux = Linear::new(&(path / "aux"), p, cfg.aux_dim, true);
    Ok(Box::new(StackedExtractor {
        visual,
        aux,
        frames: vector_dim / p,
        columns,
    }))
}

#[cfg(test)]
mod tests;
