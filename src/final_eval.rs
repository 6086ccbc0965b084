//! An experiment run's final evaluation: `actor eval` of the run's last policy
//! (`checkpoints/learner`, not the best one, which was picked on evaluation episodes) with the
//! run's own config on `episodes` unseen episode seeds from `seed`, under the final protocol
//! (the thesis' rules, whatever training relaxed). Written to `<run>/final-evaluation.json`
//! and kept: a later call with the same episodes and seed reads it instead of evaluating again.
//! The report names the steps the policy was trained for (`num_timesteps`), so it stands for
//! the finished run on its own: with it and `tb/`, a run's `checkpoints/` may be deleted.

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};

use anyhow::{bail, Context, Result};
use serde::Serialize;
use serde_json::Value;

/// The report's file in the run's directory.
pub const FILE: &str = "final-evaluation.json";

/// How every run of an experiment is evaluated at the end.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
pub struct FinalEval {
    pub episodes: u32,
    /// The first episode seed: the same episodes for every run.
    pub seed: u64,
}

/// What a run's final evaluation found.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct Outcome {
    pub success_rate: f64,
    pub mean_reward: f64,
    pub episodes: u32,
    /// The environment steps the evaluated policy had been trained for.
    pub num_timesteps: u64,
}

fn file(dir: &Path) -> PathBuf {
    dir.join(FILE)
}

/// The run's report when it was made with `spec`'s episodes and seed.
pub fn read(dir: &Path, spec: FinalEval) -> Option<Outcome> {
    let text = std::fs::read_to_string(file(dir)).ok()?;
    outcome(&serde_json::from_str(&text).ok()?, spec)
}

fn outcome(report: &Value, spec: FinalEval) -> Option<Outcome> {
    let same = report["episodes"].as_u64() == Some(spec.episodes.into())
        && report["seed"].as_u64() == Some(spec.seed)
        && report["protocol"].as_str() == Some("final");
    same.then_some(Outcome {
        success_rate: report["success_rate"]["value"].as_f64()?,
        mean_reward: report["mean_reward"]["value"].as_f64()?,
        episodes: spec.episodes,
        num_timesteps: report["num_timesteps"].as_u64()?,
    })
}

/// Evaluates the run in `dir` (its `config.toml` and learner checkpoint) and writes the report.
pub fn evaluate(dir: &Path, spec: FinalEval) -> Result<Outcome> {
    let config = dir.join("config.toml");
    let checkpoint = dir.join("checkpoints").join("learner");
    let trained = learner::checkpoint::trained_timesteps(&checkpoint).with_context(|| {
        format!(
            "{}: no learner checkpoint to evaluate",
            checkpoint.display()
        )
    })?;
    let out = Command::new(crate::launch::sibling("actor")?)
        .arg("--config")
        .arg(&config)
        .args(["eval", "--protocol", "final", "--checkpoint"])
        .arg(&checkpoint)
        .args(["--episodes", &spec.episodes.to_string()])
        .args(["--seed", &spec.seed.to_string(), "--json"])
        .stdin(Stdio::null())
        .output()
        .context("starting `actor eval`")?;
    if !out.status.success() {
        let err = String::from_utf8_lossy(&out.stderr);
        let tail: Vec<&str> = err.lines().rev().take(5).collect();
        bail!(
            "actor eval of {} failed ({}): {}",
            dir.display(),
            out.status,
            tail.into_iter().rev().collect::<Vec<_>>().join(" | ")
        );
    }
    let mut report: Value = serde_json::from_slice(&out.stdout)
        .with_context(|| format!("actor eval of {}: not a JSON report", dir.display()))?;
    report["num_timesteps"] = trained.into();
    let found = outcome(&report, spec).with_context(|| {
        format!(
            "actor eval of {}: a report without the run's episodes, seed or final protocol",
            dir.display()
        )
    })?;
    std::fs::write(file(dir), serde_json::to_string_pretty(&report)?)
        .with_context(|| format!("writing {}", file(dir).display()))?;
    Ok(found)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_report_counts_only_for_its_episodes_seed_and_protocol() {
        let spec = FinalEval {
            episodes: 200,
            seed: 7_000_000,
        };
        let report = serde_json::json!({
            "protocol": "final", "episodes": 200, "seed": 7_000_000, "num_timesteps": 60_000,
            "success_rate": {"value": 0.52, "ci95": [0.45, 0.59]},
            "mean_reward": {"value": 61.5, "ci95": [55.0, 68.0]},
        });
        assert_eq!(
            outcome(&report, spec),
            Some(Outcome {
                success_rate: 0.52,
                mean_reward: 61.5,
                episodes: 200,
                num_timesteps: 60_000,
            })
        );
        let other_seed = FinalEval { seed: 1, ..spec };
        assert_eq!(outcome(&report, other_seed), None);
        let mut periodic = report.clone();
        periodic["protocol"] = "periodic".into();
        assert_eq!(outcome(&periodic, spec), None);
        let mut unknown_training = report.clone();
        unknown_training
            .as_object_mut()
            .unwrap()
            .remove("num_timesteps");
        assert_eq!(outcome(&unknown_training, spec), None);
        let dir = std::env::temp_dir().join(format!("lg-final-eval-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        assert_eq!(read(&dir, spec), None);
        std::fs::write(dir.join(FILE), report.to_string()).unwrap();
        assert_eq!(read(&dir, spec).map(|o| o.success_rate), Some(0.52));
        std::fs::remove_dir_all(&dir).ok();
    }
}
