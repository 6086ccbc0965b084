//! The config's defaults and validation, and the shipped experiment configs: each valid, and
//! each reproducing the curriculum the thesis used for it (§5.2–5.5).

use super::*;
use crate::config::env::{LiftMode, PersistentSchedule, StageName};
use crate::config::extractor::ExtractorKind;
use crate::config::vision::ObservationKind;

#[test]
fn defaults_are_the_thesis_run_and_derive_the_replay_table() {
    let cfg = TrainConfig::parse("").unwrap();
    assert_eq!(cfg.replay.capacity, 50_000);
    assert_eq!(cfg.replay.min_size_to_sample, 20_000);
    // 100 gradient steps of batch 64 per 100-step episode: 64 samples per insert.
    assert_eq!(cfg.replay.samples_per_insert, 64.0);
}

#[test]
fn mismatched_extractor_and_observation_names_the_field() {
    let e = TrainConfig::parse("[extractor]\nkind = \"dp3\"\n").unwrap_err();
    assert!(e.to_string().contains("extractor.kind"), "{e}");
    let e = TrainConfig::parse("[run]\nrun_id = \"a b\"\n").unwrap_err();
    assert!(e.to_string().contains("run.run_id"), "{e}");
    let e = TrainConfig::parse("[learner]\nbogus = 1\n").unwrap_err();
    assert!(e.to_string().contains("bogus"), "{e}");
    let e = TrainConfig::parse("[replay]\ngrpc_ingest_nice = 20\n").unwrap_err();
    assert!(e.to_string().contains("replay.grpc_ingest_nice"), "{e}");
    let e = TrainConfig::parse("[run]\nmean_action_fraction = 1.5\n").unwrap_err();
    assert!(e.to_string().contains("run.mean_action_fraction"), "{e}");
    let e = TrainConfig::parse("[run]\nmean_action_noise_std = -0.1\n").unwrap_err();
    assert!(e.to_string().contains("run.mean_action_noise_std"), "{e}");
}

#[test]
fn keeping_the_best_policy_needs_evaluations_on_the_full_task() {
    assert_eq!(
        TrainConfig::parse("").unwrap().run.eval_protocol,
        EvalProtocol::Periodic
    );
    let e = TrainConfig::parse("[run]\nsave_best = true\n").unwrap_err();
    assert!(e.to_string().contains("run.save_best"), "{e}");
    let cfg = TrainConfig::parse("[run]\nsave_best = true\neval_protocol = \"final\"\n").unwrap();
    assert!(cfg.run.save_best);
}

#[test]
fn every_shipped_experiment_config_is_valid() {
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../configs");
    let mut n = 0;
    for entry in std::fs::read_dir(&dir).unwrap() {
        let path = entry.unwrap().path();
        if path.extension().is_some_and(|e| e == "toml") {
            TrainConfig::load(&path).unwrap_or_else(|e| panic!("{e:#}"));
            n += 1;
        }
    }
    assert!(
        n >= 9,
        "expected the thesis' experiment configs in {}",
        dir.display()
    );
}

#[test]
fn relative_weight_files_resolve_against_the_config_directory_with_their_fields() {
    let configs = std::fs::canonicalize(
        std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../configs"),
    )
    .unwrap();
    let files = load("vision_fast").weight_files();
    assert_eq!(
        files,
        [(
            "env.vision.perception",
            configs.join("weights/perception.safetensors")
        )]
    );
    let files = load("pointnet_e2e").weight_files();
    assert_eq!(
        files,
        [(
            "learner.teacher",
            configs.join("weights/state_teacher.safetensors")
        )]
    );
    assert!(TrainConfig::parse("").unwrap().weight_files().is_empty());
}

fn load(name: &str) -> TrainConfig {
    let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../../configs")
        .join(format!("{name}.toml"));
    TrainConfig::load(&path).unwrap_or_else(|e| panic!("{name}: {e:#}"))
}

/// (lift mode, penalty schedule, single-object focus) of a config.
fn curriculum(cfg: &TrainConfig) -> (LiftMode, PersistentSchedule, Option<StageName>) {
    let c = &cfg.env.curriculum;
    (c.lift_mode, c.persistent_schedule, c.single_object_after)
}

const REFERENCE: (LiftMode, PersistentSchedule, Option<StageName>) =
    (LiftMode::Incremental, PersistentSchedule::Linear, None);

#[test]
fn baseline_is_the_reproduced_reference_run() {
    let cfg = load("baseline");
    let defaults = TrainConfig::parse("").unwrap();
    assert_eq!(
        (&cfg.env, &cfg.learner, &cfg.extractor),
        (&defaults.env, &defaults.learner, &defaults.extractor),
        "the baseline is the defaults"
    );
    assert_eq!(
        curriculum(&cfg),
        (LiftMode::Dynamic, PersistentSchedule::Constant, None)
    );
    let r = &cfg.env.randomize;
    assert!(r.rock_count && r.joint_noise && r.camera_pose && r.terrain && r.base_pose);
    assert_eq!(cfg.env.rocks.count, 4);
    assert_eq!(cfg.env.vision.observation, ObservationKind::Octree);
}

#[test]
fn lift_comparison_section_5_3_1() {
    assert_eq!(
        curriculum(&load("incremental_lift")),
        (LiftMode::Incremental, PersistentSchedule::Constant, None)
    );
}

#[test]
fn penalty_comparison_section_5_3_2_uses_the_incremental_lift_in_all_three_runs() {
    for (name, schedule) in [
        ("constant_penalty", PersistentSchedule::Constant),
        ("linear_penalty", PersistentSchedule::Linear),
        ("exponential_penalty", PersistentSchedule::Exponential),
    ] {
        let cfg = load(name);
        assert_eq!(
            curriculum(&cfg),
            (LiftMode::Incremental, schedule, None),
            "{name}"
        );
        assert_eq!(cfg.env.curriculum.persistent_interval, 125_000, "{name}");
        assert_eq!(cfg.env.curriculum.persistent_reward, -0.1, "{name}");
    }
}

#[test]
fn single_object_focus_section_5_3_3_on_the_linear_penalty_reference() {
    assert_eq!(
        curriculum(&load("single_object")),
        (
            LiftMode::Incremental,
            PersistentSchedule::Linear,
            Some(StageName::Touch)
        )
    );
}

#[test]
fn point_cloud_runs_sections_5_4_and_5_5_use_the_linear_penalty_reference() {
    for (name, kind, colour, pretrained) in [
        ("pointnet_scratch", ExtractorKind::Pointnet1, true, None),
        (
            "pointnet1_xyz",
            ExtractorKind::Pointnet1,
            false,
            Some("pointnet_encoder_xyz"),
        ),
        (
            "pointnet1",
            ExtractorKind::Pointnet1,
            true,
            Some("pointnet_encoder_xyzrgb"),
        ),
        (
            "pointnet2",
            ExtractorKind::Pointnet2,
            true,
            Some("pointnet_encoder_xyzrgb"),
        ),
        ("dp3", ExtractorKind::Dp3, true, None),
    ] {
        let cfg = load(name);
        assert_eq!(curriculum(&cfg), REFERENCE, "{name}");
        assert_eq!(
            cfg.env.vision.observation,
            ObservationKind::PointCloud,
            "{name}"
        );
        assert_eq!(cfg.env.vision.points, 1024, "{name}");
        let x = &cfg.extractor;
        assert_eq!(
            (x.kind, x.colour, cfg.env.vision.color),
            (kind, colour, colour),
            "{name}"
        );
        let file = x
            .pretrained
            .as_ref()
            .map(|p| p.file_stem().unwrap().to_str().unwrap().to_string());
        assert_eq!(file.as_deref(), pretrained, "{name}");
        assert_eq!(x.freeze_encoder, pretrained.is_some(), "{name}");
        if let Some(p) = &x.pretrained {
            assert!(p.exists(), "{name}: {} is shipped", p.display());
        }
    }
}

#[test]
fn state_and_vision_presets_keep_the_full_task() {
    let defaults = TrainConfig::parse("").unwrap().env;
    for (name, observation) in [
        ("state", ObservationKind::State),
        ("vision_fast", ObservationKind::EstimatedState),
        ("vision_dagger", ObservationKind::EstimatedState),
        ("vision_warm", ObservationKind::EstimatedState),
        ("vision_plain", ObservationKind::EstimatedState),
        ("octree_e2e", ObservationKind::Octree),
    ] {
        let cfg = load(name);
        let env = &cfg.env;
        assert_eq!(env.vision.observation, observation, "{name}");
        assert_eq!(
            (
                &env.randomize,
                &env.rocks,
                &env.robot,
                &env.world,
                &env.action
            ),
            (
                &defaults.randomize,
                &defaults.rocks,
                &defaults.robot,
                &defaults.world,
                &defaults.action
            ),
            "{name}: the thesis' randomisation and rocks"
        );
        let extractor = match observation {
            ObservationKind::Octree => ExtractorKind::Octree,
            _ => ExtractorKind::Flat,
        };
        assert_eq!(cfg.extractor.kind, extractor, "{name}");
    }
    // The end-to-end agent: the thesis' octree CNN (Table 4.1), trained (no pre-trained or
    // frozen part), distilling the shipped teacher, with the true state for critics only.
    let e2e = load("octree_e2e");
    assert_eq!(
        e2e.extractor,
        crate::config::extractor::ExtractorConfig::default()
    );
    assert!(e2e.env.vision.perception.is_none() && e2e.env.vision.privileged_critic);
    assert!(e2e.learner.teacher.as_ref().is_some_and(|t| t.exists()));
    let vision = load("vision_fast");
    let weights = vision.env.vision.perception.as_ref().unwrap();
    assert!(
        weights.is_absolute(),
        "{}: resolved against the config's directory",
        weights.display()
    );
    assert!(weights.exists(), "{} is shipped", weights.display());
    assert!(
        vision.env.vision.privileged_critic && !vision.learner.share_features_extractor,
        "vision_fast: the asymmetric critic reads the true state through its own extractor"
    );
    assert!(!load("state").env.vision.privileged_critic);
    assert!(!load("vision_plain").env.vision.privileged_critic);
    let dagger = load("vision_dagger");
    let teacher = dagger.learner.teacher.as_ref().unwrap();
    assert!(
        teacher.is_absolute() && teacher.exists(),
        "{}",
        teacher.display()
    );
    assert!(dagger.env.vision.privileged_critic);
    let warm = load("vision_warm");
    let init = warm.learner.init_policy.as_ref().unwrap();
    assert!(init.is_absolute() && init.exists(), "{}", init.display());
    assert!(warm.learner.critic_warmup_steps > 0);
}
