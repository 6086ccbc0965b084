//! `lunar-grasp experiment --build-perception` on a tiny recipe: every run of an octree and a
//! DP3 perception config builds its own network (of its config's kind), trains on it and is
//! evaluated by `actor eval`; the table reads those evaluations; a second call finds nothing
//! to run and gives the same table.

#![cfg(feature = "experiment")]

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

mod support;

const BUILD: &str = r#"
[perception_build]
first_frames = 60
first_steps = 3
second_frames = 60
second_steps = 3
perceived_fraction = 0.5
workers = 1
"#;

fn scratch() -> PathBuf {
    let dir = std::env::temp_dir().join(format!("lg-experiment-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    let run = support::tiny::ESTIMATED_STATE_RUN;
    std::fs::write(dir.join("octree.toml"), format!("{run}{BUILD}")).unwrap();
    let dp3 = "perception_extractor = \"dp3\"\npoints = 48\n";
    std::fs::write(dir.join("dp3.toml"), format!("{run}{dp3}{BUILD}")).unwrap();
    dir
}

fn experiment(dir: &Path) -> Output {
    Command::new(env!("CARGO_BIN_EXE_lunar-grasp"))
        .current_dir(dir)
        .args([
            "experiment",
            "--configs",
            "octree.toml,dp3.toml",
            "--seeds",
            "2",
            "--parallel",
            "1",
            "--build-perception",
            "--eval-episodes",
            "3",
            "--out",
            "exp",
            "--json",
        ])
        .output()
        .expect("lunar-grasp runs")
}

#[test]
fn experiment_builds_each_runs_perception_and_compares_final_evaluations() {
    let dir = scratch();
    let out = experiment(&dir);
    let err = String::from_utf8_lossy(&out.stderr).into_owned();
    assert!(out.status.success(), "{err}");
    let result: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(result["final_eval"]["episodes"], 3, "{result}");
    for (config, kind) in [("octree", "cnn."), ("dp3", "dp3.")] {
        for seed in [0, 1] {
            let run = dir.join(format!("exp/{config}-s{seed}"));
            let built = std::fs::read(run.join("perception/perception.safetensors")).unwrap();
            // A safetensors header names the tensors: the network is of the config's kind.
            assert!(
                String::from_utf8_lossy(&built[..4096.min(built.len())]).contains(kind),
                "{config}-s{seed}"
            );
            let report: serde_json::Value = serde_json::from_str(
                &std::fs::read_to_string(run.join("final-evaluation.json")).unwrap(),
            )
            .unwrap();
            assert_eq!(
                (report["episodes"].as_u64(), report["protocol"].as_str()),
                (Some(3), Some("final"))
            );
        }
    }
    let configs = result["configs"].as_array().unwrap();
    assert_eq!(configs.len(), 2);
    for c in configs {
        assert_eq!(c["success_pooled"]["episodes"], 6, "{c}");
    }
    assert_eq!(result["comparisons"].as_array().unwrap().len(), 1);
    assert!(
        err.matches("final evaluation, 3 episodes").count() == 4,
        "{err}"
    );

    // Nothing left to do: no run starts, and the table is the same.
    let again = experiment(&dir);
    let err = String::from_utf8_lossy(&again.stderr).into_owned();
    assert!(again.status.success(), "{err}");
    assert!(
        err.contains("0 to run") && !err.contains("starting run"),
        "{err}"
    );
    let second: serde_json::Value = serde_json::from_slice(&again.stdout).unwrap();
    assert_eq!(second["configs"], result["configs"]);
    let _ = std::fs::remove_dir_all(&dir);
}
