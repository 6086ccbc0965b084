//! What `lunar-grasp train` prints at the end of a run: the final evaluation beside the random
//! policy on the same seeds, the run's size and wall time, where its files are and what to run
//! next.

use std::fmt::Write as _;
use std::path::Path;
use std::process::Command;
use std::time::Duration;

use serde_json::Value;

/// The run's counters at its end, from the training status.
#[derive(Clone, Copy, Debug, Default)]
pub struct Counters {
    pub env_steps: u64,
    pub gradient_steps: u64,
}

/// `value [lo, hi]` of an evaluation report's estimate (`{"value": .., "ci95": [..]}`).
fn estimate(v: &Value) -> Option<String> {
    let value = v["value"].as_f64()?;
    let ci = v["ci95"].as_array()?;
    Some(format!(
        "{value:.2} [{:.2}, {:.2}]",
        ci.first()?.as_f64()?,
        ci.get(1)?.as_f64()?
    ))
}

fn row(label: &str, report: Option<&Value>) -> String {
    let cell = |r: Option<&Value>, path: &[&str]| {
        let mut v = r?;
        for p in path {
            v = &v[*p];
        }
        estimate(v)
    };
    let cells: Vec<String> = [
        &["success_rate"][..],
        &["mean_reward"],
        &["stage_rates", "reach"],
        &["stage_rates", "touch"],
        &["stage_rates", "grasp"],
        &["stage_rates", "lift"],
    ]
    .iter()
    .map(|p| cell(report, p).unwrap_or_else(|| "-".into()))
    .collect();
    format!("  {label:<8} {}", cells.join("  "))
}

/// The random policy's report on the evaluation's seeds and protocol (`actor eval --random`).
pub fn random_baseline(actor: &Path, config: &Path, final_eval: &Value) -> Option<Value> {
    let out = Command::new(actor)
        .arg("--config")
        .arg(config)
        .args(["eval", "--random", "--json", "--protocol"])
        .arg(final_eval["protocol"].as_str().unwrap_or("final"))
        .arg("--episodes")
        .arg(final_eval["episodes"].as_u64()?.to_string())
        .arg("--seed")
        .arg(final_eval["seed"].as_u64()?.to_string())
        .env("RUST_LOG", "error")
        .output()
        .ok()?;
    out.status
        .success()
        .then(|| serde_json::from_slice(&out.stdout).ok())
        .flatten()
}

/// The evaluations a summary shows, where the run has them.
#[derive(Clone, Copy, Debug, Default)]
pub struct Reports<'a> {
    /// `<run>/final_eval.json`: the final weights.
    pub final_eval: Option<&'a Value>,
    /// The random policy on the final evaluation's seeds.
    pub random: Option<&'a Value>,
    /// `<run>/checkpoints/best/evaluation.json` (`run.save_best`).
    pub best: Option<&'a Value>,
}

/// The summary block.
pub fn render(
    run_dir: &Path,
    run_id: &str,
    config: &Path,
    wall: Duration,
    counters: Counters,
    reports: Reports,
) -> String {
    let Reports {
        final_eval,
        random,
        best,
    } = reports;
    let mut s = String::new();
    let dir = run_dir.display();
    let _ = writeln!(
        s,
        "run {run_id} finished in {:.1} min: {} env steps, {} gradient steps",
        wall.as_secs_f64() / 60.0,
        counters.env_steps,
        counters.gradient_steps
    );
    match final_eval {
        Some(e) => {
            let _ = writeln!(
                s,
                "final evaluation ({} episodes, seeds {}.., protocol {}, at {} env steps; 95% CIs):",
                e["episodes"], e["seed"], e["protocol"].as_str().unwrap_or("?"), e["at_timesteps"]
            );
            let _ = writeln!(
                s,
                "  {:<8} {:<18}  {:<22}  {:<18}  {:<18}  {:<18}  {:<18}",
                "", "success", "mean reward", "reach", "touch", "grasp", "lift"
            );
            let _ = writeln!(s, "{}", row("policy", Some(e)));
            let _ = writeln!(s, "{}", row("random", random));
        }
        None => {
            let _ = writeln!(
                s,
                "no final evaluation (run.eval_every = 0, or the run stopped early)"
            );
        }
    }
    let learner = run_dir.join("checkpoints").join("learner");
    let _ = writeln!(
        s,
        "policy export: {}",
        learner.join("policy.safetensors").display()
    );
    let mut ckpt = learner;
    if let Some(b) = best {
        ckpt = types::config::train::best_policy_dir(run_dir);
        let _ = writeln!(
            s,
            "best policy:   {} (success {} on the evaluation seeds at {} env steps)",
            ckpt.join("policy.safetensors").display(),
            estimate(&b["success_rate"]).unwrap_or_else(|| "?".into()),
            b["at_timesteps"]
        );
    }
    let _ = writeln!(
        s,
        "checkpoints:   {dir}/checkpoints (learner, replay); logs: {dir}/logs"
    );
    let _ = writeln!(s, "next:");
    let _ = writeln!(
        s,
        "  target/release/actor --config {} eval --checkpoint {} --episodes 200 --seed 7000000",
        config.display(),
        ckpt.display()
    );
    let _ = writeln!(
        s,
        "  target/release/learner plot {dir}/tb --out {dir}/plots"
    );
    let _ = writeln!(
        s,
        "  target/release/lunar-grasp train --config {} --run-id {run_id} --resume   # with a larger learner.total_timesteps",
        config.display()
    );
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn renders_the_evaluation_beside_the_random_policy() {
        let est = |v: f64| serde_json::json!({"value": v, "ci95": [v - 0.1, v + 0.1]});
        let report = |v: f64| {
            serde_json::json!({
                "episodes": 20, "seed": 1000000, "protocol": "final", "at_timesteps": 20000,
                "success_rate": est(v), "mean_reward": est(100.0 * v),
                "stage_rates": {"reach": est(v), "touch": est(v), "grasp": est(v), "lift": est(v)},
            })
        };
        let (e, r) = (report(0.9), report(0.0));
        let s = render(
            Path::new("runs/q"),
            "q",
            Path::new("configs/quick.toml"),
            Duration::from_secs(270),
            Counters {
                env_steps: 20000,
                gradient_steps: 28000,
            },
            Reports {
                final_eval: Some(&e),
                random: Some(&r),
                best: None,
            },
        );
        assert!(
            s.contains("finished in 4.5 min: 20000 env steps, 28000 gradient steps"),
            "{s}"
        );
        assert!(
            s.contains("policy   0.90 [0.80, 1.00]  90.00 [89.90, 90.10]"),
            "{s}"
        );
        assert!(s.contains("random   0.00 [-0.10, 0.10]"), "{s}");
        assert!(
            s.contains("runs/q/checkpoints/learner/policy.safetensors"),
            "{s}"
        );
        assert!(
            s.contains("eval --checkpoint runs/q/checkpoints/learner "),
            "{s}"
        );
        let mut b = report(0.95);
        b["at_timesteps"] = 16000.into();
        let with_best = render(
            Path::new("runs/q"),
            "q",
            Path::new("configs/quick.toml"),
            Duration::from_secs(270),
            Counters::default(),
            Reports {
                final_eval: Some(&e),
                random: None,
                best: Some(&b),
            },
        );
        assert!(
            with_best.contains("best policy:   runs/q/checkpoints/best/policy.safetensors (success 0.95 [0.85, 1.05] on the evaluation seeds at 16000 env steps)"),
            "{with_best}"
        );
        assert!(
            with_best.contains("eval --checkpoint runs/q/checkpoints/best "),
            "{with_best}"
        );
        let none = render(
            Path::new("r"),
            "r",
            Path::new("c.toml"),
            Duration::ZERO,
            Counters::default(),
            Reports::default(),
        );
        assert!(none.contains("no final evaluation"), "{none}");
    }
}
