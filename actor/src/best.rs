//! The best policy of a run (SB3's `EvalCallback(best_model_save_path=...)`): of the run's
//! evaluations on the full task (`run.save_best`), the export that scored highest — success
//! rate, ties broken by mean reward — is kept as `policy.safetensors` in
//! [`TrainConfig::best_policy_dir`](types::config::train::TrainConfig::best_policy_dir) beside
//! `evaluation.json` (its report, environment steps and policy version). The selection
//! uses the evaluator's seeds (`run.eval_seed..`), so a test on other seeds (`actor eval --seed
//! 7000000`) stays unbiased. A resumed run competes against the best kept so far.
//! `run.save_evaluated` keeps every evaluated export the same way, one directory each.

use std::path::PathBuf;

use anyhow::{Context, Result};
use types::config::train::BEST_EVALUATION_FILE as EVALUATION_FILE;
use types::policy_export::PolicyWeights;

use crate::evaluate::EvalReport;

/// The export file of the best policy (the name `actor eval --checkpoint DIR` reads).
const POLICY_FILE: &str = "policy.safetensors";

/// Success rate, then mean reward: compared lexicographically.
#[derive(Clone, Copy, Debug, PartialEq, PartialOrd)]
struct Score(f64, f64);

impl Score {
    fn of(report: &EvalReport) -> Self {
        Self(report.success_rate.value, report.mean_reward.value)
    }
}

/// The best policy kept so far in one directory.
#[derive(Debug)]
pub struct BestPolicy {
    dir: PathBuf,
    best: Option<Score>,
}

impl BestPolicy {
    /// Opens `dir`, reading the score of a policy kept there before (an unreadable report counts
    /// as none kept: the next evaluation replaces it).
    pub fn open(dir: PathBuf) -> Self {
        let best = std::fs::read_to_string(dir.join(EVALUATION_FILE))
            .ok()
            .and_then(|t| serde_json::from_str::<serde_json::Value>(&t).ok())
            .and_then(|v| {
                Some(Score(
                    v["success_rate"]["value"].as_f64()?,
                    v["mean_reward"]["value"].as_f64()?,
                ))
            });
        Self { dir, best }
    }

    /// Keeps `weights` if `report` (their evaluation at `at` environment steps) beats the best
    /// so far; says whether it did. Each file is written whole, then renamed into place.
    pub fn offer(&mut self, report: &EvalReport, at: u64, weights: &PolicyWeights) -> Result<bool> {
        let score = Score::of(report);
        if self.best.is_some_and(|b| score <= b) {
            return Ok(false);
        }
        write_evaluated(&self.dir, report, at, weights)?;
        self.best = Some(score);
        Ok(true)
    }
}

/// Writes `weights` and `report` (their evaluation at `at` environment steps) into `dir` as
/// `actor eval --checkpoint DIR` reads it, each file written whole, then renamed into place.
/// Also what `run.save_evaluated` keeps of every evaluation, in
/// [`evaluated_policy_dir`](types::config::train::TrainConfig::evaluated_policy_dir).
pub fn write_evaluated(
    dir: &std::path::Path,
    report: &EvalReport,
    at: u64,
    weights: &PolicyWeights,
) -> Result<()> {
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    let mut v = serde_json::to_value(report)?;
    (v["at_timesteps"], v["policy_version"]) = (at.into(), weights.version.into());
    let write = |name: &str, bytes: &[u8]| {
        let (tmp, file) = (dir.join(format!("{name}.tmp")), dir.join(name));
        std::fs::write(&tmp, bytes).with_context(|| format!("writing {}", tmp.display()))?;
        std::fs::rename(&tmp, &file).with_context(|| format!("renaming to {}", file.display()))
    };
    write(POLICY_FILE, &weights.safetensors)?;
    write(EVALUATION_FILE, format!("{v:#}\n").as_bytes())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::evaluate::Estimate;

    fn report(success: f64, reward: f64) -> EvalReport {
        let est = |value| Estimate {
            value,
            ci95: [value, value],
        };
        EvalReport {
            episodes: 20,
            success_rate: est(success),
            mean_reward: est(reward),
            ..Default::default()
        }
    }

    fn weights(version: u64) -> PolicyWeights {
        PolicyWeights {
            version,
            num_timesteps: version * 100,
            safetensors: vec![version as u8; 4],
            curriculum: None,
        }
    }

    fn temp_dir(name: &str) -> PathBuf {
        let dir = std::env::temp_dir().join(format!("lg-best-{}-{name}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        dir
    }

    #[test]
    fn keeps_the_highest_success_then_the_highest_reward() {
        let dir = temp_dir("order");
        let mut best = BestPolicy::open(dir.clone());
        assert!(best.offer(&report(0.5, 10.0), 1000, &weights(1)).unwrap());
        assert!(
            !best.offer(&report(0.4, 90.0), 2000, &weights(2)).unwrap(),
            "less success"
        );
        assert!(
            !best.offer(&report(0.5, 10.0), 3000, &weights(3)).unwrap(),
            "a tie keeps the first"
        );
        assert!(
            best.offer(&report(0.5, 12.0), 4000, &weights(4)).unwrap(),
            "same success, more reward"
        );
        assert!(best.offer(&report(0.9, -5.0), 5000, &weights(5)).unwrap());
        assert_eq!(std::fs::read(dir.join(POLICY_FILE)).unwrap(), vec![5u8; 4]);
        let kept: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(dir.join(EVALUATION_FILE)).unwrap())
                .unwrap();
        assert_eq!(
            (
                kept["at_timesteps"].as_u64(),
                kept["policy_version"].as_u64()
            ),
            (Some(5000), Some(5))
        );
        assert_eq!(kept["success_rate"]["value"], 0.9);
        assert!(!dir.join(format!("{POLICY_FILE}.tmp")).exists());
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn a_reopened_directory_competes_against_what_it_holds() {
        let dir = temp_dir("reopen");
        BestPolicy::open(dir.clone())
            .offer(&report(0.7, 3.0), 1000, &weights(1))
            .unwrap();
        let mut again = BestPolicy::open(dir.clone());
        assert!(!again.offer(&report(0.6, 50.0), 2000, &weights(2)).unwrap());
        assert_eq!(std::fs::read(dir.join(POLICY_FILE)).unwrap(), vec![1u8; 4]);
        assert!(again.offer(&report(0.75, 0.0), 3000, &weights(3)).unwrap());
        std::fs::write(dir.join(EVALUATION_FILE), "not json").unwrap();
        let mut broken = BestPolicy::open(dir.clone());
        assert!(
            broken.offer(&report(0.0, -9.0), 4000, &weights(4)).unwrap(),
            "unreadable: none kept"
        );
        let _ = std::fs::remove_dir_all(&dir);
    }
}
