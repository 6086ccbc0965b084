//! `learner summary`: the final figures of several runs (seeds) of one config, and their mean,
//! sample standard deviation and 95% confidence interval across runs (see [`crate::stats`]),
//! from each run's `progress.csv`.

use std::path::{Path, PathBuf};

use anyhow::{bail, Context};
use serde::Serialize;

use crate::plot::read_column;
use crate::stats;

/// The metrics summarised, without their `eval/` or `rollout/` prefix.
const METRICS: &[&str] = &[
    "success_rate",
    "reward",
    "reach_rate",
    "touch_rate",
    "grasp_rate",
    "lift_rate",
];

#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct MetricSummary {
    pub name: String,
    /// The last logged value of each run, in the order the runs were given.
    pub per_run: Vec<f64>,
    pub mean: f64,
    /// Sample standard deviation (n - 1); 0 for one run.
    pub std: f64,
    /// 95% confidence interval of the mean (Student's t); null for one run.
    pub ci95: [f64; 2],
}

#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Summary {
    pub runs: Vec<PathBuf>,
    /// `eval` when every run has evaluation rows, else `rollout`.
    pub source: String,
    /// Timesteps of each run's last row.
    pub timesteps: Vec<f64>,
    pub metrics: Vec<MetricSummary>,
}

fn column_name(source: &str, metric: &str) -> String {
    match (source, metric) {
        ("eval", "reward") => "eval/mean_reward".into(),
        ("rollout", "reward") => "rollout/ep_rew_mean".into(),
        _ => format!("{source}/{metric}"),
    }
}

fn last_value(csv: &Path, column: &str) -> anyhow::Result<(f64, f64)> {
    read_column(csv, column)?
        .last()
        .copied()
        .with_context(|| format!("{}: no `{column}` values", csv.display()))
}

/// Summarises `runs` (directories holding `progress.csv`, e.g. `runs/<id>/tb`).
pub fn summarize(runs: &[PathBuf]) -> anyhow::Result<Summary> {
    if runs.is_empty() {
        bail!("no runs given");
    }
    let csvs: Vec<PathBuf> = runs.iter().map(|r| r.join("progress.csv")).collect();
    let has_eval = csvs
        .iter()
        .all(|c| read_column(c, "eval/success_rate").is_ok_and(|s| !s.is_empty()));
    let source = if has_eval { "eval" } else { "rollout" };
    let mut timesteps = Vec::new();
    let mut metrics = Vec::new();
    for metric in METRICS {
        let column = column_name(source, metric);
        let values = csvs
            .iter()
            .map(|c| last_value(c, &column))
            .collect::<anyhow::Result<Vec<_>>>()?;
        if timesteps.is_empty() {
            timesteps = values.iter().map(|v| v.0).collect();
        }
        let per_run: Vec<f64> = values.iter().map(|v| v.1).collect();
        metrics.push(MetricSummary {
            name: column,
            mean: stats::mean(&per_run),
            std: stats::sample_std(&per_run),
            ci95: stats::ci95(&per_run),
            per_run,
        });
    }
    Ok(Summary {
        runs: runs.to_vec(),
        source: source.into(),
        timesteps,
        metrics,
    })
}

/// A readable table: one row per metric, mean ± std, the 95% CI and each run's value.
pub fn render(s: &Summary) -> String {
    let mut out = format!(
        "{} run(s), final {} rows at timesteps {:?}\n",
        s.runs.len(),
        s.source,
        s.timesteps
    );
    out += &format!(
        "{:<22} {:>18}  {:>19}  per run\n",
        "metric", "mean ± std", "95% CI"
    );
    for m in &s.metrics {
        let runs: Vec<String> = m.per_run.iter().map(|v| format!("{v:.3}")).collect();
        let ci = if m.ci95[0].is_nan() {
            "-".to_string()
        } else {
            format!("[{:.3}, {:.3}]", m.ci95[0], m.ci95[1])
        };
        out += &format!(
            "{:<22} {:>9.3} ± {:<6.3}  {ci:>19}  {}\n",
            m.name,
            m.mean,
            m.std,
            runs.join("  ")
        );
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    fn run_dir(name: &str, rows: &[&str]) -> PathBuf {
        let dir = std::env::temp_dir().join(format!("lg-summary-{}-{name}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let header = "step,eval/mean_reward,eval/success_rate,eval/reach_rate,eval/touch_rate,eval/grasp_rate,eval/lift_rate";
        std::fs::write(
            dir.join("progress.csv"),
            format!("{header}\n{}\n", rows.join("\n")),
        )
        .unwrap();
        dir
    }

    #[test]
    fn final_values_with_mean_and_sample_std() {
        let a = run_dir("a", &["100,-5,0,0.5,0.1,0,0", "200,-3,0.2,0.9,0.5,0.3,0.2"]);
        let b = run_dir("b", &["100,-9,0,0.1,0,0,0", "200,-1,0.4,0.7,0.3,0.1,0.0"]);
        let s = summarize(&[a, b]).unwrap();
        assert_eq!(s.source, "eval");
        assert_eq!(s.timesteps, vec![200.0, 200.0]);
        let reward = s
            .metrics
            .iter()
            .find(|m| m.name == "eval/mean_reward")
            .unwrap();
        assert_eq!(reward.per_run, vec![-3.0, -1.0]);
        assert!((reward.mean + 2.0).abs() < 1e-12);
        assert!((reward.std - 2f64.sqrt()).abs() < 1e-12);
        // t(0.975, 1) = 12.706; ± 12.706 · √2 / √2.
        assert!(
            (reward.ci95[1] + 2.0 - 12.7062).abs() < 1e-3,
            "{:?}",
            reward.ci95
        );
        assert!(render(&s).contains("eval/success_rate"));
    }

    #[test]
    fn a_run_without_the_metric_is_an_error() {
        let dir = std::env::temp_dir().join(format!("lg-summary-{}-empty", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        std::fs::write(dir.join("progress.csv"), "step,train/actor_loss\n1,0.5\n").unwrap();
        assert!(summarize(&[dir]).is_err());
    }
}
