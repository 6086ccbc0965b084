use std::sync::Arc;

use super::*;
use crate::pointnet::PointNetEncoder;
use crate::synthetic::{surface_cloud, surface_octree};
use tch::Kind;
use types::obs::{Frame, PointCloud, STACK};

fn obs_of(visuals: Vec<Visual>, seed: f32) -> Observation {
    let frames = visuals
        .into_iter()
        .enumerate()
        .map(|(f, visual)| {
            Arc::new(Frame {
                visual,
                vector: (0..PROPRIO_DIM)
                    .map(|k| seed + f as f32 + 0.1 * k as f32)
                    .collect(),
            })
        })
        .collect();
    Observation { frames }
}

fn octree_obs(batch: usize) -> Vec<Observation> {
    (0..batch)
        .map(|i| {
            obs_of(
                (0..STACK)
                    .map(|f| Visual::Octree(surface_octree((i * STACK + f) as u64)))
                    .collect(),
                i as f32,
            )
        })
        .collect()
}

fn cloud_obs(batch: usize, colour: bool) -> Vec<Observation> {
    (0..batch)
        .map(|i| {
            let clouds = (0..STACK)
                .map(|f| Visual::Points(surface_cloud((i * 7 + f) as u64, 40 + 13 * i + f, colour)))
                .collect();
            obs_of(clouds, i as f32)
        })
        .collect()
}

fn batch(obs: &[Observation]) -> ObsBatch {
    let refs: Vec<&Observation> = obs.iter().collect();
    ObsBatch::from_observations(&refs, Device::Cpu).unwrap()
}

fn build(kind: ExtractorKind, colour: bool) -> (nn::VarStore, Box<dyn FeatureExtractor>) {
    tch::manual_seed(0);
    let vs = nn::VarStore::new(Device::Cpu);
    let cfg = ExtractorConfig {
        kind,
        colour,
        ..Default::default()
    };
    let e = build_extractor(
        &(vs.root() / "extractor"),
        &cfg,
        (STACK * PROPRIO_DIM) as i64,
    )
    .unwrap();
    (vs, e)
}

#[test]
fn every_extractor_gives_512_features_for_stacked_frames() {
    let b = 3;
    for (kind, colour) in [
        (ExtractorKind::Octree, true),
        (ExtractorKind::Pointnet1, false),
        (ExtractorKind::Pointnet2, true),
        (ExtractorKind::Dp3, false),
        (ExtractorKind::Dp3, true),
    ] {
        let (_vs, e) = build(kind, colour);
        let obs = if kind == ExtractorKind::Octree {
            octree_obs(b)
        } else {
            cloud_obs(b, colour)
        };
        let y = e.forward(&batch(&obs));
        assert_eq!(y.size(), [b as i64, 512], "{kind:?}");
        assert_eq!(e.features_dim(), 512);
        assert!(y.isfinite().all().int64_value(&[]) == 1, "{kind:?}");
    }
    let (_vs, flat) = build(ExtractorKind::Flat, false);
    let obs = octree_obs(2);
    assert_eq!(flat.forward(&batch(&obs)).size(), [2, 20]);
}

#[test]
fn features_are_ordered_visual_then_aux_newest_first() {
    let (_vs, e) = build(ExtractorKind::Octree, true);
    let obs = octree_obs(2);
    let y = e.forward(&batch(&obs));
    // Swapping the two frames of every observation swaps the halves of both parts.
    let swapped: Vec<Observation> = obs
        .iter()
        .map(|o| Observation {
            frames: vec![o.frames[1].clone(), o.frames[0].clone()],
        })
        .collect();
    let z = e.forward(&batch(&swapped));
    let part = |t: &Tensor, a: i64, n: i64| t.narrow(1, a, n);
    assert!(part(&y, 0, 248).allclose(&part(&z, 248, 248), 1e-5, 1e-6, false));
    assert!(part(&y, 496, 8).allclose(&part(&z, 504, 8), 1e-5, 1e-6, false));
    assert!(!part(&y, 0, 248).allclose(&part(&y, 248, 248), 1e-5, 1e-6, false));
}

#[test]
fn padding_point_clouds_does_not_change_features() {
    let (_vs, e) = build(ExtractorKind::Pointnet2, true);
    let obs = cloud_obs(3, true);
    let all = e.forward(&batch(&obs));
    for (i, o) in obs.iter().enumerate() {
        let one = e.forward(&batch(std::slice::from_ref(o)));
        assert!(
            one.get(0).allclose(&all.get(i as i64), 1e-4, 1e-5, false),
            "sample {i}"
        );
    }
}

/// Sum of |grad| of the variables whose name contains `part`.
fn grad_norm(vs: &nn::VarStore, part: &str) -> f64 {
    vs.variables()
        .iter()
        .filter(|(n, _)| n.contains(part))
        .map(|(_, t)| {
            let g = t.grad();
            if g.defined() {
                g.abs().sum(Kind::Float).double_value(&[])
            } else {
                0.0
            }
        })
        .sum()
}

#[test]
fn gradients_reach_every_octree_layer() {
    let (vs, e) = build(ExtractorKind::Octree, true);
    e.forward(&batch(&octree_obs(2)))
        .sum(Kind::Float)
        .backward();
    for part in ["conv_d4", "conv_d3", "conv1x1_d2", "octree.fc", "aux"] {
        assert!(grad_norm(&vs, part) > 0.0, "{part}");
    }
}

#[test]
fn pretrained_weights_round_trip_and_a_frozen_encoder_gets_no_gradient() {
    let dir = std::env::temp_dir().join(format!("pointnet_rt_{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let file = dir.join("encoder.safetensors");
    tch::manual_seed(5);
    let src_vs = nn::VarStore::new(Device::Cpu);
    let src = PointNetEncoder::new(&src_vs.root(), 6, true);
    src.save(&file).unwrap();

    tch::manual_seed(6);
    let vs = nn::VarStore::new(Device::Cpu);
    let cfg = ExtractorConfig {
        kind: ExtractorKind::Pointnet2,
        pretrained: Some(file.clone()),
        freeze_encoder: true,
        ..Default::default()
    };
    let e = build_extractor(&vs.root(), &cfg, 20).unwrap();
    let loaded: Vec<Tensor> = vs
        .variables()
        .into_iter()
        .filter(|(n, _)| n.contains("encoder"))
        .map(|(_, t)| t)
        .collect();
    assert_eq!(loaded.len(), src.named_tensors().len());
    for (name, t) in src.named_tensors() {
        let v = &vs.variables()[&format!("pointnet.encoder.{name}")];
        assert!(v.equal(t), "{name}");
        assert!(!v.requires_grad(), "{name} is frozen");
    }
    e.forward(&batch(&cloud_obs(2, true)))
        .sum(Kind::Float)
        .backward();
    assert_eq!(grad_norm(&vs, "encoder"), 0.0);
    for part in [
        "pointnet.global",
        "pointnet.pointwise",
        "pointnet.fc",
        "aux",
    ] {
        assert!(grad_norm(&vs, part) > 0.0, "{part}");
    }
    // An encoder trained from scratch gets gradients.
    let vs2 = nn::VarStore::new(Device::Cpu);
    let cfg2 = ExtractorConfig {
        kind: ExtractorKind::Pointnet1,
        colour: false,
        ..Default::default()
    };
    let e2 = build_extractor(&vs2.root(), &cfg2, 20).unwrap();
    e2.forward(&batch(&cloud_obs(2, false)))
        .sum(Kind::Float)
        .backward();
    assert!(grad_norm(&vs2, "encoder") > 0.0);
    // Weights for the wrong number of input channels are rejected with a clear message.
    let bad = ExtractorConfig {
        colour: false,
        ..cfg
    };
    let err = build_extractor(&nn::VarStore::new(Device::Cpu).root(), &bad, 20)
        .err()
        .unwrap();
    assert!(err.to_string().contains("input channels"), "{err}");
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn bad_batches_are_errors() {
    assert!(matches!(
        ObsBatch::from_observations(&[], Device::Cpu),
        Err(ObsBatchError::Empty)
    ));
    let mut obs = octree_obs(2);
    obs[1] = cloud_obs(1, false).remove(0);
    let refs: Vec<&Observation> = obs.iter().collect();
    assert!(matches!(
        ObsBatch::from_observations(&refs, Device::Cpu),
        Err(ObsBatchError::Inconsistent(1, _))
    ));
    let mut bad = octree_obs(1);
    let mut f = (*bad[0].frames[0]).clone();
    f.visual = Visual::Octree(types::octree::Octree {
        keys: vec![3, 2],
        features: vec![[0.0; 7]; 2],
    });
    bad[0].frames[0] = Arc::new(f);
    let refs: Vec<&Observation> = bad.iter().collect();
    assert!(matches!(
        ObsBatch::from_observations(&refs, Device::Cpu),
        Err(ObsBatchError::Octree(_))
    ));
    let empty = obs_of(
        vec![
            Visual::Points(PointCloud::default()),
            Visual::Points(PointCloud::default()),
        ],
        0.0,
    );
    let b = ObsBatch::from_observations(&[&empty], Device::Cpu).unwrap();
    let (_vs, e) = build(ExtractorKind::Dp3, false);
    assert_eq!(e.forward(&b).size(), [1, 512]);
}

#[test]
fn the_shipped_pointnet_weights_load_frozen_into_the_thesis_configs() {
    let configs = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../configs");
    for name in ["pointnet1.toml", "pointnet2.toml"] {
        let cfg = types::config::train::TrainConfig::load(&configs.join(name)).unwrap();
        let file = cfg
            .extractor
            .pretrained
            .clone()
            .expect("pretrained weights configured");
        let vs = nn::VarStore::new(Device::Cpu);
        build_extractor(&vs.root(), &cfg.extractor, 20).unwrap();
        let shipped = Tensor::read_safetensors(&file).unwrap();
        assert!(!shipped.is_empty(), "{}", file.display());
        let vars = vs.variables();
        for (key, t) in &shipped {
            let v = &vars[&format!("pointnet.encoder.{key}")];
            assert!(v.equal(t), "{name}: {key} differs from {}", file.display());
            assert!(!v.requires_grad(), "{name}: {key} is not frozen");
        }
    }
}

/// Transitions of one episode as actors send them: obs (t, t-1) and next_obs (t+1, t) share
/// frames by `Arc`; `deep` copies the same observations with no frame shared.
fn episode(steps: usize, kind: ExtractorKind) -> (Vec<Observation>, Vec<Observation>) {
    let frames: Vec<Arc<Frame>> = (0..steps + 2)
        .map(|t| {
            Arc::new(Frame {
                visual: match kind {
                    ExtractorKind::Octree => Visual::Octree(surface_octree(t as u64)),
                    _ => Visual::Points(surface_cloud(t as u64, 30 + t, false)),
                },
                vector: (0..PROPRIO_DIM)
                    .map(|k| t as f32 + 0.1 * k as f32)
                    .collect(),
            })
        })
        .collect();
    let stack = |t: usize| Observation {
        frames: vec![frames[t + 1].clone(), frames[t].clone()],
    };
    (
        (0..steps).map(stack).collect(),
        (1..=steps).map(stack).collect(),
    )
}

fn deep(obs: &[Observation]) -> Vec<Observation> {
    obs.iter()
        .map(|o| Observation {
            frames: o.frames.iter().map(|f| Arc::new((**f).clone())).collect(),
        })
        .collect()
}

#[test]
fn shared_frames_are_encoded_once_with_the_plain_paths_features() {
    for kind in [ExtractorKind::Octree, ExtractorKind::Pointnet1] {
        let (_vs, e) = build(kind, false);
        // Consecutive steps: step t's obs holds frame t, which step t-1's obs also holds.
        let (obs, next) = episode(6, kind);
        let shared = batch(&obs);
        let plain = batch(&deep(&obs));
        assert!(plain.visual_rows.is_none());
        let rows = shared.visual_rows.as_ref().expect("repeated frames");
        assert_eq!(rows.size(), vec![12]);
        assert_eq!(
            rows.max().int64_value(&[]),
            6,
            "7 distinct frames of 12 slots"
        );
        let diff = (e.forward(&shared) - e.forward(&plain))
            .abs()
            .max()
            .double_value(&[]);
        assert!(diff < 1e-5, "{kind:?}: {diff}");

        // next_obs after obs: only the newest frame is new; the features equal the plain path.
        let (next_refs, obs_refs): (Vec<_>, Vec<_>) = (next.iter().collect(), obs.iter().collect());
        let following = ObsBatch::following(&next_refs, &obs_refs, Device::Cpu).unwrap();
        let after = following.after.as_ref().expect("visual batch");
        let new = match (&after.visual, kind) {
            (VisualBatch::Octree(b), _) => b.num_octrees,
            (VisualBatch::Points { xyz, .. }, _) => xyz.size()[0],
            (VisualBatch::None, _) => 0,
        };
        assert_eq!(
            new, 1,
            "{kind:?}: of next's 7 distinct frames only frame 7 is new"
        );
        let (_, encoded) = e.forward_keeping(&shared);
        let reused = e.forward_following(&following, encoded.as_ref());
        let alone = e.forward(&batch(&deep(&next)));
        let diff = (reused - &alone).abs().max().double_value(&[]);
        assert!(diff < 1e-5, "{kind:?}: {diff}");
        // Without the earlier encoding the batch stands alone.
        let diff = (e.forward_following(&following, None) - alone)
            .abs()
            .max()
            .double_value(&[]);
        assert!(diff < 1e-5, "{kind:?}: {diff}");
    }
}

#[test]
fn gradients_through_shared_frames_equal_the_plain_paths() {
    let (vs, e) = build(ExtractorKind::Octree, false);
    let (obs, _) = episode(4, ExtractorKind::Octree);
    let grads = |b: &ObsBatch| {
        vs.variables().values().for_each(|v| {
            let mut g = v.grad();
            if g.defined() {
                let _ = g.zero_();
            }
        });
        // A loss that weighs the two frames of each stack differently.
        let f = e.forward(b);
        let w = Tensor::arange(f.size()[1], (Kind::Float, Device::Cpu)) / 100.0;
        (f * w).sum(Kind::Float).backward();
        let mut named: Vec<(String, Tensor)> = vs
            .variables()
            .into_iter()
            .map(|(n, v)| (n, v.grad().copy()))
            .collect();
        named.sort_by(|a, b| a.0.cmp(&b.0));
        named
    };
    let shared = grads(&batch(&obs));
    let plain = grads(&batch(&deep(&obs)));
    for ((name, a), (_, b)) in shared.iter().zip(&plain) {
        let scale = b.abs().max().double_value(&[]).max(1e-6);
        let diff = (a - b).abs().max().double_value(&[]) / scale;
        assert!(diff < 1e-4, "{name}: relative difference {diff}");
    }
}

/// Frames with a privileged tail (4 values after each frame's proprioception): an extractor
/// reading only the proprioception's columns gives exactly the features of the same weights
/// on frames without the tail, and a tail of NaN (evaluation) never reaches them.
#[test]
fn an_extractor_on_columns_never_reads_the_privileged_tail() {
    let plain = octree_obs(3);
    let with_tail = |tail: f32| -> Vec<Observation> {
        plain
            .iter()
            .map(|o| Observation {
                frames: o
                    .frames
                    .iter()
                    .map(|f| {
                        let mut vector = f.vector.clone();
                        vector.extend([tail; 4]);
                        Arc::new(Frame {
                            visual: f.visual.clone(),
                            vector,
                        })
                    })
                    .collect(),
            })
            .collect()
    };
    let frame = (PROPRIO_DIM + 4) as i64;
    let columns: Vec<i64> = (0..STACK as i64)
        .flat_map(|f| (0..PROPRIO_DIM as i64).map(move |c| f * frame + c))
        .collect();
    let cfg = ExtractorConfig::default();
    let (reference_vs, reference) = build(ExtractorKind::Octree, true);
    let mut vs = nn::VarStore::new(Device::Cpu);
    let e = build_extractor_reading(
        &(vs.root() / "extractor"),
        &cfg,
        columns.len() as i64,
        Some(&columns),
    )
    .unwrap();
    vs.copy(&reference_vs).unwrap();
    let expected = reference.forward(&batch(&plain));
    for tail in [7.0, f32::NAN] {
        let got = e.forward(&batch(&with_tail(tail)));
        assert!(got.allclose(&expected, 1e-6, 1e-6, false), "tail {tail}");
    }
    let short = &columns[..3];
    assert!(build_extractor_reading(&vs.root(), &cfg, 20, Some(short)).is_err());
}
