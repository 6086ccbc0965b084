//! The actor network, shared by the learner (training) and the actors (CPU inference).
//!
//! `extractor -> latent MLP (ReLU) -> mean` and, for SAC and TQC, a state-dependent log-std
//! (clamped to [-20, 2]) giving a tanh-squashed Gaussian; TD3's actor is `tanh(mean)`.
//! A policy export is one safetensors blob: the actor's and extractor's variables plus a JSON
//! [`PolicyMeta`] under the metadata key `policy`, so an actor rebuilds the network from it alone.

use std::collections::HashMap;

use anyhow::{bail, Context, Result};
use safetensors::{Dtype, SafeTensors, View};
use serde::{Deserialize, Serialize};
use tch::nn::{self, Module};
use tch::{Device, Kind, Tensor};

use super::extractor::{FeatureExtractor, ObsBatch};
use super::mlp::{torch_linear, Mlp};

pub const LOG_STD_MIN: f64 = -20.0;
pub const LOG_STD_MAX: f64 = 2.0;
/// Added inside the log of the tanh correction (SB3's epsilon).
pub const SQUASH_EPS: f64 = 1e-6;
/// Version of the export format this code writes and reads.
pub const EXPORT_FORMAT: u32 = 1;
use types::policy_export::META_KEY;

/// Which feature extractor, with its configuration (as the extractor's own serde form).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ExtractorSpec {
    pub kind: String,
    #[serde(default)]
    pub config: serde_json::Value,
}

impl ExtractorSpec {
    /// One of the configured extractors (octree CNN, PointNet, DP3) over stacked frames whose
    /// vectors total `vector_dim` values (2 frames x 10 proprioceptive values when grasping).
    pub fn configured(cfg: &types::config::extractor::ExtractorConfig, vector_dim: i64) -> Self {
        Self {
            kind: "extractor".into(),
            config: serde_json::json!({ "extractor": cfg, "vector_dim": vector_dim }),
        }
    }

    /// [`ExtractorSpec::configured`] whose proprioception layer reads `columns` of the
    /// observation vector, frame by frame (a policy kept off privileged values).
    pub fn configured_columns(
        cfg: &types::config::extractor::ExtractorConfig,
        columns: &[i64],
    ) -> Self {
        let mut spec = Self::configured(cfg, columns.len() as i64);
        spec.config["columns"] = serde_json::json!(columns);
        spec
    }

    /// The identity on `ObsBatch::vector` of width `dim`.
    pub fn flat(dim: i64) -> Self {
        Self {
            kind: "flat".into(),
            config: serde_json::json!({ "dim": dim }),
        }
    }

    /// `columns` of `ObsBatch::vector`, in that order (a policy kept off privileged values).
    pub fn flat_columns(columns: &[i64]) -> Self {
        Self {
            kind: "flat".into(),
            config: serde_json::json!({ "dim": columns.len(), "columns": columns }),
        }
    }
}

/// Builds the extractor a spec names, with its variables under `p`.
pub fn build_extractor(p: &nn::Path, spec: &ExtractorSpec) -> Result<Box<dyn FeatureExtractor>> {
    use types::config::extractor::{ExtractorConfig, ExtractorKind};
    let columns: Option<Vec<i64>> = spec
        .config
        .get("columns")
        .map(|c| serde_json::from_value(c.clone()))
        .transpose()
        .with_context(|| {
            format!(
                "{} extractor: `columns` must be a list of indices",
                spec.kind
            )
        })?;
    let read = |cfg: &ExtractorConfig, dim: i64| {
        crate::extractor::build_extractor_reading(p, cfg, dim, columns.as_deref())
    };
    match spec.kind.as_str() {
        "flat" => {
            let dim = spec
                .config
                .get("dim")
                .and_then(|d| d.as_i64())
                .context("flat extractor needs `dim`")?;
            if dim <= 0 {
                bail!("flat extractor: dim must be positive, got {dim}");
            }
            let flat = ExtractorConfig {
                kind: ExtractorKind::Flat,
                ..ExtractorConfig::default()
            };
            read(&flat, dim)
        }
        "extractor" => {
            let cfg: ExtractorConfig =
                serde_json::from_value(spec.config.get("extractor").cloned().unwrap_or_default())
                    .context("bad extractor config in the policy metadata")?;
            let vector_dim = spec
                .config
                .get("vector_dim")
                .and_then(|d| d.as_i64())
                .context("extractor needs `vector_dim`")?;
            read(&cfg, vector_dim)
        }
        other => bail!("unknown feature extractor `{other}`"),
    }
}

/// The two actor heads.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ActorKind {
    /// SAC, TQC: tanh-squashed Gaussian with state-dependent log-std.
    SquashedGaussian,
    /// TD3: `tanh(mean)`.
    Deterministic,
}

/// What an actor needs to rebuild the network of an export.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct PolicyMeta {
    pub format: u32,
    /// The algorithm that trained it (`tqc`, `sac`, `td3`), informative.
    pub algo: String,
    pub kind: ActorKind,
    pub action_dim: i64,
    pub net_arch: Vec<i64>,
    pub extractor: ExtractorSpec,
}

impl PolicyMeta {
    /// The metadata of an export, read from its header alone (no tensors are built).
    pub fn of_export(bytes: &[u8]) -> Result<Self> {
        let (_, header) = SafeTensors::read_metadata(bytes).context("not a safetensors file")?;
        let json = header
            .metadata()
            .as_ref()
            .and_then(|m| m.get(META_KEY))
            .context("policy export lacks its `policy` metadata")?;
        serde_json::from_str(json).context("bad policy metadata")
    }

    /// How `export` differs from this policy in what its network is built from (the name of
    /// the algorithm that trained it aside), if it does: the first differing field, named.
    pub fn mismatch(&self, export: &PolicyMeta) -> Option<String> {
        let (mine, theirs) = (self.normalized(), export.normalized());
        let field = |name: &str, a: String, b: String| {
            (a != b).then(|| format!("{name} is {b} in the export, {a} in this config"))
        };
        field("format", mine.format.to_string(), theirs.format.to_string())
            .or_else(|| {
                field(
                    "kind",
                    format!("{:?}", mine.kind),
                    format!("{:?}", theirs.kind),
                )
            })
            .or_else(|| {
                field(
                    "action_dim",
                    mine.action_dim.to_string(),
                    theirs.action_dim.to_string(),
                )
            })
            .or_else(|| {
                field(
                    "net_arch",
                    format!("{:?}", mine.net_arch),
                    format!("{:?}", theirs.net_arch),
                )
            })
            .or_else(|| {
                field(
                    "extractor.kind",
                    mine.extractor.kind.clone(),
                    theirs.extractor.kind.clone(),
                )
            })
            .or_else(|| {
                first_difference(
                    &mine.extractor.config,
                    &theirs.extractor.config,
                    "extractor.config",
                )
            })
    }

    /// The extractor's config as this build writes it (defaults filled in), so an export
    /// written before a field existed compares equal to the same network.
    fn normalized(&self) -> Self {
        use types::config::extractor::ExtractorConfig;
        let mut out = self.clone();
        if let Some(cfg) = out.extractor.config.get_mut("extractor") {
            if let Ok(parsed) = serde_json::from_value::<ExtractorConfig>(cfg.clone()) {
                *cfg = serde_json::to_value(parsed).unwrap_or_default();
            }
        }
        out
    }
}

/// The first path under `at` where two JSON values differ, with both values.
fn first_difference(
    mine: &serde_json::Value,
    theirs: &serde_json::Value,
    at: &str,
) -> Option<String> {
    use serde_json::Value;
    match (mine, theirs) {
        (Value::Object(a), Value::Object(b)) => a.keys().chain(b.keys()).find_map(|k| {
            let (x, y) = (
                a.get(k).unwrap_or(&Value::Null),
                b.get(k).unwrap_or(&Value::Null),
            );
            first_difference(x, y, &format!("{at}.{k}"))
        }),
        (a, b) if a == b => None,
        (a, b) => Some(format!("{at} is {b} in the export, {a} in this config")),
    }
}

/// The actor network. Variables: `extractor.*`, `latent.{i}.*`, `mu.*`, `log_std.*`.
pub struct Actor {
    pub extractor: Box<dyn FeatureExtractor>,
    latent: Mlp,
    mu: nn::Linear,
    log_std: Option<nn::Linear>,
    pub kind: ActorKind,
}

impl Actor {
    pub fn new(p: &nn::Path, meta: &PolicyMeta) -> Result<Self> {
        if meta.net_arch.is_empty() || meta.action_dim <= 0 {
            bail!("actor needs hidden layers and a positive action_dim");
        }
        let extractor = build_extractor(&(p / "extractor"), &meta.extractor)?;
        let latent = Mlp::latent(&(p / "latent"), extractor.features_dim(), &meta.net_arch);
        let last = latent.out_dim();
        let mu = torch_linear(p / "mu", last, meta.action_dim);
        let log_std = match meta.kind {
            ActorKind::SquashedGaussian => Some(torch_linear(p / "log_std", last, meta.action_dim)),
            ActorKind::Deterministic => None,
        };
        Ok(Self {
            extractor,
            latent,
            mu,
            log_std,
            kind: meta.kind,
        })
    }

    pub fn features(&self, obs: &ObsBatch) -> Tensor {
        self.extractor.forward(obs)
    }

    /// [`Self::features`] and the encoded distinct frames ([`FeatureExtractor::forward_keeping`]).
    pub fn features_keeping(&self, obs: &ObsBatch) -> (Tensor, Option<Tensor>) {
        self.extractor.forward_keeping(obs)
    }

    /// The features of a batch that follows one whose frames these weights encoded
    /// ([`FeatureExtractor::forward_following`]).
    pub fn features_following(&self, obs: &ObsBatch, earlier: Option<&Tensor>) -> Tensor {
        self.extractor.forward_following(obs, earlier)
    }

    /// Mean and clamped log-std (`None` for the deterministic head) of the pre-squash Gaussian.
    pub fn mean_log_std(&self, features: &Tensor) -> (Tensor, Option<Tensor>) {
        let latent = self.latent.forward(features);
        let mean = self.mu.forward(&latent);
        let log_std = self
            .log_std
            .as_ref()
            .map(|l| l.forward(&latent).clamp(LOG_STD_MIN, LOG_STD_MAX));
        (mean, log_std)
    }

    /// The action without exploration: `tanh(mean)`, in [-1, 1].
    pub fn deterministic(&self, features: &Tensor) -> Tensor {
        self.mean_log_std(features).0.tanh()
    }

    /// A reparameterised squashed-Gaussian sample from standard-normal `noise` [B, A]:
    /// `(action [B, A], log_prob [B])`. Panics for the deterministic head.
    pub fn sample(&self, features: &Tensor, noise: &Tensor) -> (Tensor, Tensor) {
        let (mean, log_std) = self.mean_log_std(features);
        squashed_gaussian(
            &mean,
            &log_std.expect("sample() needs the squashed-Gaussian head"),
            noise,
        )
    }
}

/// `u = mean + exp(log_std) * noise`, `a = tanh(u)`,
/// `log_prob = sum_i N(u_i; mean_i, std_i) - sum_i log(1 - a_i^2 + 1e-6)` (SB3's formulas).
pub fn squashed_gaussian(mean: &Tensor, log_std: &Tensor, noise: &Tensor) -> (Tensor, Tensor) {
    let std = log_std.exp();
    let u = mean + &std * noise;
    let var = std.square();
    let normal_lp =
        -(&u - mean).square() / (var * 2.0) - log_std - (2.0 * std::f64::consts::PI).sqrt().ln();
    let action = u.tanh();
    let correction = ((action.square().neg() + 1.0) + SQUASH_EPS)
        .log()
        .sum_dim_intlist(-1, false, Kind::Float);
    let log_prob = normal_lp.sum_dim_intlist(-1, false, Kind::Float) - correction;
    (action, log_prob)
}

/// A policy loaded for inference (actors): its own variables, no gradients.
pub struct Policy {
    pub meta: PolicyMeta,
    pub actor: Actor,
    vs: nn::VarStore,
}

impl Policy {
    /// A freshly initialised policy (torch's global seed decides the weights).
    pub fn new(meta: PolicyMeta, device: Device) -> Result<Self> {
        let vs = nn::VarStore::new(device);
        let actor = Actor::new(&vs.root(), &meta)?;
        Ok(Self { meta, actor, vs })
    }

    /// Rebuilds a policy from an export made by [`export_policy`].
    pub fn from_safetensors(bytes: &[u8], device: Device) -> Result<Self> {
        let (tensors, metadata) = read_tensors(bytes)?;
        let json = metadata
            .get(META_KEY)
            .context("policy export lacks its `policy` metadata")?;
        let meta: PolicyMeta = serde_json::from_str(json).context("bad policy metadata")?;
        if meta.format != EXPORT_FORMAT {
            bail!(
                "policy export format {} (this build reads {EXPORT_FORMAT})",
                meta.format
            );
        }
        let mut policy = Self::new(meta, device)?;
        policy.load_tensors(&tensors)?;
        policy.vs.freeze();
        Ok(policy)
    }

    /// Reads a policy export file, or the export inside a learner checkpoint directory
    /// (`policy.safetensors`).
    pub fn load(path: &std::path::Path, device: Device) -> Result<Self> {
        let file = if path.is_dir() {
            path.join("policy.safetensors")
        } else {
            path.to_path_buf()
        };
        let bytes = std::fs::read(&file).with_context(|| format!("reading {}", file.display()))?;
        Self::from_safetensors(&bytes, device).with_context(|| file.display().to_string())
    }

    /// Copies exported tensors into the variables; every variable must be present with its shape.
    pub fn load_tensors(&mut self, tensors: &[(String, Tensor)]) -> Result<()> {
        let by_name: HashMap<&str, &Tensor> =
            tensors.iter().map(|(n, t)| (n.as_str(), t)).collect();
        for (name, mut var) in self.vs.variables() {
            copy_checked(
                &mut var,
                &name,
                by_name.get(name.as_str()).copied(),
                "export",
            )?;
        }
        Ok(())
    }

    /// Actions in [-1, 1] for a batch. `noise` (standard normal, [B, A]) samples the squashed
    /// Gaussian; `None` gives the deterministic action.
    pub fn act(&self, obs: &ObsBatch, noise: Option<&Tensor>) -> Tensor {
        tch::no_grad(|| {
            let f = self.actor.features(obs);
            match (noise, self.actor.kind) {
                (Some(n), ActorKind::SquashedGaussian) => self.actor.sample(&f, n).0,
                _ => self.actor.deterministic(&f),
            }
        })
    }

    pub fn var_store(&self) -> &nn::VarStore {
        &self.vs
    }
}

/// The export of an actor's variables (`vs` holds exactly the actor) with its metadata.
pub fn export_policy(vs: &nn::VarStore, meta: &PolicyMeta) -> Result<Vec<u8>> {
    let mut named: Vec<(String, Tensor)> = vs.variables().into_iter().collect();
    named.sort_by(|a, b| a.0.cmp(&b.0));
    let metadata = HashMap::from([(META_KEY.to_string(), serde_json::to_string(meta)?)]);
    write_tensors(&named, Some(metadata))
}

/// Serialises named tensors (moved to CPU) to safetensors bytes, with optional string metadata.
pub fn write_tensors(
    named: &[(String, Tensor)],
    metadata: Option<HashMap<String, String>>,
) -> Result<Vec<u8>> {
    let views: Vec<(String, CpuView)> = named
        .iter()
        .map(|(n, t)| Ok((n.clone(), CpuView::new(t)?)))
        .collect::<Result<_>>()?;
    Ok(safetensors::serialize(views, metadata)?)
}

/// Tensors with their names, sorted by name.
pub type NamedTensors = Vec<(String, Tensor)>;

/// Parses safetensors bytes into CPU tensors and the string metadata.
pub fn read_tensors(bytes: &[u8]) -> Result<(NamedTensors, HashMap<String, String>)> {
    let st = SafeTensors::deserialize(bytes).context("not a safetensors file")?;
    let (_, header) = SafeTensors::read_metadata(bytes)?;
    let mut out = Vec::new();
    for (name, view) in st.tensors() {
        let kind = match view.dtype() {
            Dtype::F32 => Kind::Float,
            Dtype::F64 => Kind::Double,
            Dtype::I64 => Kind::Int64,
            Dtype::I32 => Kind::Int,
            Dtype::U8 => Kind::Uint8,
            d => bail!("`{name}`: unsupported dtype {d:?}"),
        };
        let shape: Vec<i64> = view.shape().iter().map(|&s| s as i64).collect();
        out.push((name, Tensor::f_from_data_size(view.data(), &shape, kind)?));
    }
    out.sort_by(|a, b| a.0.cmp(&b.0));
    Ok((out, header.metadata().clone().unwrap_or_default()))
}

struct CpuView {
    tensor: Tensor,
    shape: Vec<usize>,
    dtype: Dtype,
}

impl CpuView {
    fn new(t: &Tensor) -> Result<Self> {
        let tensor = t.detach().to_device(Device::Cpu).contiguous();
        let dtype = match tensor.kind() {
            Kind::Float => Dtype::F32,
            Kind::Double => Dtype::F64,
            Kind::Int64 => Dtype::I64,
            Kind::Int => Dtype::I32,
            Kind::Uint8 => Dtype::U8,
            k => bail!("unsupported tensor kind {k:?}"),
        };
        let shape = tensor.size().iter().map(|&s| s as usize).collect();
        Ok(Self {
            tensor,
            shape,
            dtype,
        })
    }
}

impl View for CpuView {
    fn dtype(&self) -> Dtype {
        self.dtype
    }
    fn shape(&self) -> &[usize] {
        &self.shape
    }
    fn data(&self) -> std::borrow::Cow<'_, [u8]> {
        let mut data = vec![0u8; self.data_len()];
        self.tensor.copy_data_u8(&mut data, self.tensor.numel());
        data.into()
    }
    fn data_len(&self) -> usize {
        self.tensor.numel() * self.tensor.kind().elt_size_in_bytes()
    }
}

/// Copies `src`, the tensor saved as `key` in `source` (an export, a checkpoint), into `dst`
/// without recording gradients; an error names the key when it is missing or of another shape.
pub fn copy_checked(dst: &mut Tensor, key: &str, src: Option<&Tensor>, source: &str) -> Result<()> {
    let src = src.with_context(|| format!("{source} lacks `{key}`"))?;
    if src.size() != dst.size() {
        bail!(
            "`{key}`: shape {:?} in the {source}, {:?} here",
            src.size(),
            dst.size()
        );
    }
    tch::no_grad(|| dst.copy_(src));
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn meta(kind: ActorKind) -> PolicyMeta {
        PolicyMeta {
            format: EXPORT_FORMAT,
            algo: "tqc".into(),
            kind,
            action_dim: 2,
            net_arch: vec![16, 16],
            extractor: ExtractorSpec::flat(3),
        }
    }

    #[test]
    fn squashed_gaussian_log_prob_matches_closed_form() {
        let mean = Tensor::from_slice(&[0.3f32, -1.2]).view([1, 2]);
        let log_std = Tensor::from_slice(&[-0.5f32, 0.4]).view([1, 2]);
        let noise = Tensor::from_slice(&[0.7f32, -0.2]).view([1, 2]);
        let (a, lp) = squashed_gaussian(&mean, &log_std, &noise);
        let mut expected = 0.0f64;
        let (m, s, e) = ([0.3f64, -1.2], [-0.5f64, 0.4], [0.7f64, -0.2]);
        for i in 0..2 {
            let u = m[i] + s[i].exp() * e[i];
            let ai = u.tanh();
            assert!((a.double_value(&[0, i as i64]) - ai).abs() < 1e-6);
            // log N(u; m, σ) = -e²/2 - log σ - log √(2π); tanh Jacobian 1 - tanh²(u).
            expected += -e[i] * e[i] / 2.0 - s[i] - (2.0 * std::f64::consts::PI).sqrt().ln();
            expected -= (1.0 - ai * ai + SQUASH_EPS).ln();
        }
        assert!(
            (lp.double_value(&[0]) - expected).abs() < 1e-5,
            "{} vs {expected}",
            lp.double_value(&[0])
        );
    }

    #[test]
    fn export_round_trip_gives_the_same_actions() {
        tch::manual_seed(3);
        let policy = Policy::new(meta(ActorKind::SquashedGaussian), Device::Cpu).unwrap();
        let bytes = export_policy(policy.var_store(), &policy.meta).unwrap();
        tch::manual_seed(4);
        let loaded = Policy::from_safetensors(&bytes, Device::Cpu).unwrap();
        assert_eq!(loaded.meta, policy.meta);
        let obs = ObsBatch::flat(Tensor::randn([4, 3], (Kind::Float, Device::Cpu)));
        let noise = Tensor::randn([4, 2], (Kind::Float, Device::Cpu));
        assert!(policy.act(&obs, None).equal(&loaded.act(&obs, None)));
        let a = loaded.act(&obs, Some(&noise));
        assert!(policy.act(&obs, Some(&noise)).equal(&a));
        assert!(a.abs().max().double_value(&[]) <= 1.0);
        assert!(Policy::from_safetensors(&bytes[..bytes.len() - 4], Device::Cpu).is_err());
        // What the replay service checks before any actor sees an export: one layout per run.
        let layout = types::policy_export::PolicyLayout::of_export(&bytes).unwrap();
        let retrained = export_policy(loaded.var_store(), &loaded.meta).unwrap();
        let again = types::policy_export::PolicyLayout::of_export(&retrained).unwrap();
        assert_eq!(layout.mismatch(&again), None);
        let other = Policy::new(
            PolicyMeta {
                net_arch: vec![8],
                ..meta(ActorKind::SquashedGaussian)
            },
            Device::Cpu,
        )
        .unwrap();
        let other = export_policy(other.var_store(), &other.meta).unwrap();
        let other = types::policy_export::PolicyLayout::of_export(&other).unwrap();
        assert!(layout.mismatch(&other).is_some());
    }

    /// A policy over chosen columns acts the same whatever the other columns hold (NaN
    /// included), before and after an export round trip.
    #[test]
    fn column_policy_never_reads_the_other_columns() {
        tch::manual_seed(5);
        let meta = PolicyMeta {
            extractor: ExtractorSpec::flat_columns(&[0, 2, 3]),
            ..meta(ActorKind::SquashedGaussian)
        };
        let policy = Policy::new(meta, Device::Cpu).unwrap();
        let loaded = Policy::from_safetensors(
            &export_policy(policy.var_store(), &policy.meta).unwrap(),
            Device::Cpu,
        )
        .unwrap();
        let clean = Tensor::randn([4, 5], (Kind::Float, Device::Cpu));
        let hidden = clean.copy();
        let _ = hidden.narrow(1, 1, 1).fill_(f64::NAN);
        let _ = hidden.narrow(1, 4, 1).fill_(f64::NAN);
        let obs = |v: &Tensor| ObsBatch::flat(v.shallow_clone());
        let a = policy.act(&obs(&clean), None);
        assert!(a.isfinite().all().int64_value(&[]) == 1);
        assert!(a.equal(&policy.act(&obs(&hidden), None)));
        assert!(a.equal(&loaded.act(&obs(&hidden), None)));
        let bad = ExtractorSpec {
            kind: "flat".into(),
            config: serde_json::json!({ "dim": 2, "columns": [0, -1] }),
        };
        let vs = nn::VarStore::new(Device::Cpu);
        assert!(build_extractor(&vs.root(), &bad).is_err());
    }

    #[test]
    fn log_std_is_clamped_and_td3_head_has_none() {
        tch::manual_seed(0);
        let vs = nn::VarStore::new(Device::Cpu);
        let actor = Actor::new(&vs.root(), &meta(ActorKind::SquashedGaussian)).unwrap();
        let f = Tensor::full([2, 3], 1e4, (Kind::Float, Device::Cpu));
        let (_, log_std) = actor.mean_log_std(&f);
        let ls = log_std.unwrap();
        assert!(
            ls.max().double_value(&[]) <= LOG_STD_MAX && ls.min().double_value(&[]) >= LOG_STD_MIN
        );
        let vs = nn::VarStore::new(Device::Cpu);
        let td3 = Actor::new(&vs.root(), &meta(ActorKind::Deterministic)).unwrap();
        assert!(td3.mean_log_std(&f).1.is_none());
        assert!(!vs.variables().keys().any(|k| k.starts_with("log_std")));
    }
}
