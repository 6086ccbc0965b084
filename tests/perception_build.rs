//! `lunar-grasp train --build-perception` on a tiny recipe: the four stages (dataset, first
//! network, aggregation round, the run's network) run as processes, the policy trains on the
//! network they built, a second call keeps every finished stage, and a config naming a missing
//! perception file without the option fails before any process starts, naming the field.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

mod support;

const BUILD: &str = r#"
[perception_build]
first_frames = 150
first_steps = 4
second_frames = 150
second_steps = 4
perceived_fraction = 0.5
workers = 1
"#;

fn scratch() -> PathBuf {
    let dir = std::env::temp_dir().join(format!("lg-perception-build-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    std::fs::write(
        dir.join("run.toml"),
        format!("{}{BUILD}", support::tiny::ESTIMATED_STATE_RUN),
    )
    .unwrap();
    dir
}

/// `extra` without `--quiet` gets the progress lines (on stderr, no terminal).
fn train(dir: &Path, extra: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_lunar-grasp"))
        .current_dir(dir)
        .args(["train", "--config", "run.toml", "--run-id", "pb"])
        .args(extra)
        .output()
        .expect("lunar-grasp runs")
}

fn stderr(out: &Output) -> String {
    String::from_utf8_lossy(&out.stderr).into_owned()
}

#[test]
fn build_perception_trains_the_policy_on_the_network_it_built() {
    let dir = scratch();
    let run = dir.join("runs/pb");

    // Without the option, the missing file fails at start, naming the field and the way out.
    let out = train(&dir, &["--quiet"]);
    let err = stderr(&out);
    assert!(!out.status.success(), "{err}");
    assert!(
        err.contains("env.vision.perception") && err.contains("no such file"),
        "{err}"
    );
    assert!(err.contains("--build-perception"), "{err}");
    assert!(!run.join("logs").exists(), "no process may have started");

    let out = train(&dir, &["--quiet", "--build-perception"]);
    let err = stderr(&out);
    assert!(out.status.success(), "{err}");
    let built = std::fs::canonicalize(run.join("perception/perception.safetensors")).unwrap();
    for stage in ["1-dataset", "2-pretrain", "3-dataset", "4-pretrain"] {
        let record: serde_json::Value = serde_json::from_str(
            &std::fs::read_to_string(run.join(format!("perception/{stage}.json"))).unwrap(),
        )
        .unwrap();
        assert!(record["wall_s"].as_f64().is_some(), "{stage}: {record}");
    }
    let frames: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(run.join("perception/3-dataset.json")).unwrap(),
    )
    .unwrap();
    assert_eq!(frames["report"]["frames"], 150);
    // The run's config names the built network, and the policy trained to the end on it.
    let cfg = types::config::train::TrainConfig::load(&run.join("config.toml")).unwrap();
    assert_eq!(cfg.env.vision.perception.as_deref(), Some(built.as_path()));
    assert!(run.join("checkpoints/learner").exists(), "{err}");
    assert!(
        !run.join("perception/perception.partial.safetensors")
            .exists(),
        "no partial output is left"
    );

    // Resuming without the option would switch networks: refused, naming the option.
    let out = train(&dir, &["--quiet", "--resume"]);
    let err = stderr(&out);
    assert!(
        !out.status.success() && err.contains("--build-perception"),
        "{err}"
    );
    // With it, every stage is kept and the finished run resumes at its end.
    let out = train(&dir, &["--resume", "--build-perception"]);
    let err = stderr(&out);
    assert!(out.status.success(), "{err}");
    assert_eq!(err.matches("done earlier, kept").count(), 4, "{err}");
    let _ = std::fs::remove_dir_all(&dir);
}
