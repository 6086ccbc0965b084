//! `lunar-grasp train --build-perception`: an `estimated_state` run's perception network built
//! from scratch before the policy trains on it, in four stages under `runs/<id>/perception/`
//! (the recipe of docs/operations.md, "The perception network", sized by `[perception_build]`):
//!
//! 1. `actor dataset`: frames of oracle, noisy-oracle and random episodes, labelled with the
//!    simulator's object state;
//! 2. `learner pretrain-perception`: a first network on them;
//! 3. `actor dataset --perceived-fraction`: the aggregation round, a fraction of the episodes
//!    aiming where the first network puts the rock (DAgger's aggregation for the perception);
//! 4. `learner pretrain-perception`: the network the run's policy trains with.
//!
//! A stage writes its output under a `.partial.` name and renames it when the tool succeeds,
//! then records its command and report in `<stage>.json`; a stage whose record matches its
//! command is not run again, so an interrupted build continues where it stopped.

use std::os::unix::process::CommandExt;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use anyhow::{bail, ensure, Context, Result};
use serde_json::{json, Value};
use types::config::train::TrainConfig;
use types::config::vision::ObservationKind;

use crate::interrupt::Interrupt;

/// The network the run's policy trains with, in the run's perception directory.
pub const PERCEPTION_FILE: &str = "perception.safetensors";

/// One tool invocation of the build.
#[derive(Debug, PartialEq)]
struct Stage {
    name: &'static str,
    what: String,
    program: &'static str,
    args: Vec<String>,
    /// What the tool writes (at [`partial`]`(out)` while it runs).
    out: PathBuf,
    /// The task the datasets come from (`[env]` as TOML): another camera, rock set or arm
    /// builds everything again.
    task: String,
}

impl Stage {
    fn record_file(&self, dir: &Path) -> PathBuf {
        dir.join(format!("{}.json", self.name))
    }

    fn command(&self) -> Value {
        json!({ "program": self.program, "args": self.args, "task": self.task })
    }

    /// True when an earlier build recorded this very command as finished.
    fn recorded(&self, dir: &Path) -> bool {
        let Ok(text) = std::fs::read_to_string(self.record_file(dir)) else {
            return false;
        };
        let Ok(record) = serde_json::from_str::<Value>(&text) else {
            return false;
        };
        record["command"] == self.command()
    }
}

/// Which stages need not run again: this one and every one before it recorded as finished
/// with the same command (each stage reads what the one before wrote), and its output still
/// there or no longer needed (the next stage is done too: a dataset removed after its network
/// was trained).
fn done_stages(stages: &[Stage], dir: &Path) -> Vec<bool> {
    let mut chain = true;
    let recorded: Vec<bool> = stages
        .iter()
        .map(|s| {
            chain &= s.recorded(dir);
            chain
        })
        .collect();
    let mut done = vec![false; stages.len()];
    for i in (0..stages.len()).rev() {
        let next_done = done.get(i + 1).copied().unwrap_or(false);
        done[i] = recorded[i] && (stages[i].out.exists() || next_done);
    }
    done
}

/// Where a stage's tool writes `out` until it succeeds: `x.partial.safetensors` for
/// `x.safetensors` (the extension picks the weights' format).
fn partial(out: &Path) -> PathBuf {
    let stem = out.file_stem().unwrap_or_default().to_string_lossy();
    match out.extension() {
        Some(ext) => out.with_file_name(format!("{stem}.partial.{}", ext.to_string_lossy())),
        None => out.with_file_name(format!("{stem}.partial")),
    }
}

/// The four stages for `cfg`; `dataset_config` is the config the datasets are collected with
/// (the run's task, with the first network as its perception network).
fn stages(cfg: &TrainConfig, dir: &Path, dataset_config: &Path) -> Vec<Stage> {
    let b = &cfg.perception_build;
    let seed = cfg.run.seed;
    let file = |name: &str| dir.join(name);
    let s = |p: &Path| partial(p).display().to_string();
    // Whatever perception file the config names is not part of the task (the build replaces it).
    let mut env = cfg.env.clone();
    env.vision.perception = None;
    let task = toml::to_string(&env).unwrap_or_default();
    let stage = |name, what, program, args, out| Stage {
        name,
        what,
        program,
        args,
        out,
        task: task.clone(),
    };
    let config = dataset_config.display().to_string();
    let dataset = |name, what, frames: usize, seed: u64, fraction: f64, out: PathBuf| {
        let mut args = vec![
            "--config".to_string(),
            config.clone(),
            "dataset".into(),
            "--frames".into(),
            frames.to_string(),
            "--workers".into(),
            b.workers.to_string(),
            "--seed".into(),
            seed.to_string(),
        ];
        if fraction > 0.0 {
            args.extend(["--perceived-fraction".into(), fraction.to_string()]);
        }
        args.extend(["--out".into(), s(&out)]);
        stage(name, what, "actor", args, out)
    };
    let pretrain = |name, what, data: &Path, steps: usize, out: PathBuf| {
        let args = vec![
            "pretrain-perception".to_string(),
            "--data".into(),
            data.display().to_string(),
            "--steps".into(),
            steps.to_string(),
            "--seed".into(),
            seed.to_string(),
            "--extractor".into(),
            cfg.env.vision.perception_extractor.to_string(),
            "--out".into(),
            s(&out),
        ];
        stage(name, what, "learner", args, out)
    };
    // Dataset seeds apart from each other and from other run seeds' (environment seeds of a
    // dataset are seed, seed + 1, ... one per worker).
    let (seed_1, seed_2) = (seed * 1000 + 100, seed * 1000 + 200);
    let (frames_1, frames_2) = (file("frames-1.safetensors"), file("frames-2.safetensors"));
    vec![
        dataset(
            "1-dataset",
            format!(
                "dataset: {} frames of oracle, noisy-oracle and random episodes (seed {seed_1})",
                b.first_frames
            ),
            b.first_frames,
            seed_1,
            0.0,
            frames_1.clone(),
        ),
        pretrain(
            "2-pretrain",
            format!("first network: {} steps", b.first_steps),
            &frames_1,
            b.first_steps,
            file("network-1.safetensors"),
        ),
        dataset(
            "3-dataset",
            format!(
                "aggregation round: {} frames, {:.0}% of the episodes aiming with the first network (seed {seed_2})",
                b.second_frames,
                b.perceived_fraction * 100.0
            ),
            b.second_frames,
            seed_2,
            b.perceived_fraction,
            frames_2.clone(),
        ),
        pretrain(
            "4-pretrain",
            format!("the run's network: {} steps", b.second_steps),
            &frames_2,
            b.second_steps,
            file(PERCEPTION_FILE),
        ),
    ]
}

/// Builds the perception network of `cfg`'s run (`run_dir`) and returns its file; `None` when
/// Ctrl-C or SIGTERM stopped the build (finished stages are kept for the next call). `tool`
/// finds the `actor` and `learner` binaries.
pub fn build(
    cfg: &TrainConfig,
    run_dir: &Path,
    tool: impl Fn(&str) -> Result<PathBuf>,
    interrupt: &Interrupt,
    quiet: bool,
) -> Result<Option<PathBuf>> {
    ensure!(
        cfg.env.vision.observation == ObservationKind::EstimatedState,
        "--build-perception needs env.vision.observation = \"estimated_state\" (the policy reads \
         the perception network's estimate), not {:?}",
        cfg.env.vision.observation
    );
    let dir = std::fs::canonicalize(run_dir)?.join("perception");
    std::fs::create_dir_all(&dir)?;
    let plan = stages(cfg, &dir, &dir.join("dataset.toml"));
    // The datasets' config: the run's task; round 2 aims with the first network.
    let mut dataset_cfg = cfg.clone();
    dataset_cfg.env.vision.perception = Some(plan[1].out.clone());
    std::fs::write(dir.join("dataset.toml"), toml::to_string(&dataset_cfg)?)?;
    let say = |line: String| {
        if !quiet {
            eprintln!("{line}");
        }
    };
    let started = Instant::now();
    say(format!(
        "building the perception network in {} ([perception_build]; docs/operations.md)",
        dir.display()
    ));
    let n = plan.len();
    let done = done_stages(&plan, &dir);
    for (i, stage) in plan.iter().enumerate() {
        let head = format!("perception {}/{n} {}", i + 1, stage.what);
        if done[i] {
            say(format!("{head}: done earlier, kept"));
            continue;
        }
        say(format!("{head} ..."));
        let t = Instant::now();
        let report = match run_stage(stage, &dir, &tool, interrupt, &say)? {
            Some(r) => r,
            None => return Ok(None),
        };
        let wall_s = t.elapsed().as_secs_f64();
        std::fs::rename(partial(&stage.out), &stage.out)?;
        let record = json!({ "command": stage.command(), "report": report, "wall_s": wall_s });
        std::fs::write(
            stage.record_file(&dir),
            serde_json::to_string_pretty(&record)?,
        )?;
        say(format!(
            "{head}: done in {}{}",
            minutes(wall_s),
            summary(&report)
        ));
        // A dataset is read by the next stage only (0.4 GB per 40k frames).
        if stage.program == "learner" && !cfg.perception_build.keep_datasets {
            if let Some(data) = i.checked_sub(1).map(|j| &plan[j]) {
                let _ = std::fs::remove_file(&data.out);
            }
        }
    }
    say(format!(
        "perception network built in {} (this call): {}",
        minutes(started.elapsed().as_secs_f64()),
        plan[n - 1].out.display()
    ));
    Ok(Some(plan[n - 1].out.clone()))
}

/// Runs one stage to its end; `None` when interrupted (the tool is killed, its partial output
/// removed). The tool's JSON report is returned.
fn run_stage(
    stage: &Stage,
    dir: &Path,
    tool: &impl Fn(&str) -> Result<PathBuf>,
    interrupt: &Interrupt,
    say: &impl Fn(String),
) -> Result<Option<Value>> {
    let log = dir.join(format!("{}.log", stage.name));
    let stdout = dir.join(format!("{}.out", stage.name));
    // In a process group of its own, like the run's processes: a terminal's Ctrl-C reaches the
    // launcher only, which stops the stage.
    let mut child = Command::new(tool(stage.program)?)
        .process_group(0)
        .args(&stage.args)
        .stdin(Stdio::null())
        .stdout(std::fs::File::create(&stdout)?)
        .stderr(std::fs::File::create(&log)?)
        .spawn()
        .with_context(|| format!("starting {}", stage.program))?;
    let t = Instant::now();
    let mut last_line = Instant::now();
    let status = loop {
        if let Some(status) = child.try_wait()? {
            break status;
        }
        if interrupt.requested() {
            let _ = child.kill();
            let _ = child.wait();
            let _ = std::fs::remove_file(partial(&stage.out));
            say(format!(
                "perception build stopped ({}) in stage {}; the same command continues it",
                interrupt.name(),
                stage.name
            ));
            return Ok(None);
        }
        if last_line.elapsed() >= Duration::from_secs(60) {
            last_line = Instant::now();
            say(format!(
                "  ... {} running",
                minutes(t.elapsed().as_secs_f64())
            ));
        }
        std::thread::sleep(Duration::from_millis(200));
    };
    if !status.success() {
        // The tool's error, without the backtrace that follows it.
        let text = std::fs::read_to_string(&log).unwrap_or_default();
        let error = text.split("\nStack backtrace:").next().unwrap_or_default();
        let tail: Vec<&str> = error.lines().rev().take(5).collect();
        let tail: Vec<&str> = tail.into_iter().rev().collect();
        bail!(
            "perception build: {} {} exited with {status} (log {}):\n{}",
            stage.program,
            stage.name,
            log.display(),
            tail.join("\n")
        );
    }
    // The tool's report: its stdout, one JSON document (pretty-printed or not).
    let text = std::fs::read_to_string(&stdout)?;
    let mut report: Value = serde_json::from_str(&text).unwrap_or(Value::Null);
    if report.get("out").is_some() {
        report["out"] = stage.out.display().to_string().into();
    }
    Ok(Some(report))
}

fn minutes(s: f64) -> String {
    format!("{}:{:02}", (s / 60.0) as u64, s as u64 % 60)
}

/// One line of what a stage's report says: a dataset's size, a network's held-out error.
fn summary(report: &Value) -> String {
    if let Some(frames) = report["frames"].as_u64() {
        return format!(", {frames} frames");
    }
    match (
        report["offset_error_median"].as_f64(),
        report["offset_error_p90"].as_f64(),
    ) {
        (Some(median), Some(p90)) => format!(
            ", held-out 3D offset error median {:.1} cm, p90 {:.1} cm",
            median * 100.0,
            p90 * 100.0
        ),
        _ => String::new(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn stages_follow_the_recipe_and_chain_their_files() {
        let mut cfg = TrainConfig::default();
        cfg.run.seed = 3;
        let dir = Path::new("/r/perception");
        let s = stages(&cfg, dir, &dir.join("dataset.toml"));
        let names: Vec<_> = s.iter().map(|s| s.name).collect();
        assert_eq!(
            names,
            ["1-dataset", "2-pretrain", "3-dataset", "4-pretrain"]
        );
        let arg = |s: &Stage, flag: &str| {
            let i = s.args.iter().position(|a| a == flag)?;
            Some(s.args[i + 1].clone())
        };
        // Round 1: no perceived episodes; round 2: a quarter, aiming with network 1.
        assert_eq!(arg(&s[0], "--perceived-fraction"), None);
        assert_eq!(arg(&s[2], "--perceived-fraction").as_deref(), Some("0.25"));
        assert_eq!(arg(&s[0], "--frames").as_deref(), Some("40000"));
        assert_eq!(arg(&s[2], "--frames").as_deref(), Some("160000"));
        assert_eq!(arg(&s[1], "--steps").as_deref(), Some("4000"));
        assert_eq!(arg(&s[3], "--steps").as_deref(), Some("12000"));
        assert_eq!(arg(&s[0], "--seed").as_deref(), Some("3100"));
        assert_eq!(arg(&s[2], "--seed").as_deref(), Some("3200"));
        // Each network trains on the dataset before it; tools write `.partial` files.
        assert_eq!(arg(&s[1], "--data"), Some(s[0].out.display().to_string()));
        assert_eq!(arg(&s[3], "--data"), Some(s[2].out.display().to_string()));
        assert_eq!(
            arg(&s[0], "--out").as_deref(),
            Some("/r/perception/frames-1.partial.safetensors")
        );
        assert_eq!(s[3].out, dir.join(PERCEPTION_FILE));
    }

    #[test]
    fn stages_are_kept_only_for_the_same_task_and_recipe_in_order() {
        let dir = std::env::temp_dir().join(format!("pb-done-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let cfg = TrainConfig::default();
        let all = stages(&cfg, &dir, &dir.join("dataset.toml"));
        let finish = |s: &Stage| {
            let record = json!({ "command": s.command() });
            std::fs::write(s.record_file(&dir), record.to_string()).unwrap();
        };
        assert_eq!(done_stages(&all, &dir), [false; 4]);
        finish(&all[0]);
        assert!(!done_stages(&all, &dir)[0], "the output is missing");
        std::fs::write(&all[0].out, b"x").unwrap();
        assert_eq!(done_stages(&all, &dir), [true, false, false, false]);
        // The first network trained: its dataset may go.
        finish(&all[1]);
        std::fs::write(&all[1].out, b"x").unwrap();
        std::fs::remove_file(&all[0].out).unwrap();
        assert_eq!(done_stages(&all, &dir), [true, true, false, false]);
        let mut other = TrainConfig::default();
        other.perception_build.first_frames = 1000;
        let changed = stages(&other, &dir, &dir.join("dataset.toml"));
        assert_eq!(
            done_stages(&changed, &dir),
            [false, false, false, false],
            "another recipe is built again, and so is what follows it"
        );
        let mut other = TrainConfig::default();
        other.env.vision.width += 16;
        let changed = stages(&other, &dir, &dir.join("dataset.toml"));
        assert_eq!(
            done_stages(&changed, &dir),
            [false; 4],
            "another camera too"
        );
        let mut longer = TrainConfig::default();
        longer.learner.total_timesteps *= 2;
        longer.env.vision.perception = Some(dir.join(PERCEPTION_FILE));
        let same = stages(&longer, &dir, &dir.join("dataset.toml"));
        assert_eq!(done_stages(&same, &dir), [true, true, false, false]);
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn summaries_read_the_tools_reports() {
        assert_eq!(summary(&json!({"frames": 400})), ", 400 frames");
        assert_eq!(
            summary(&json!({"offset_error_median": 0.024, "offset_error_p90": 0.149})),
            ", held-out 3D offset error median 2.4 cm, p90 14.9 cm"
        );
        assert_eq!(summary(&Value::Null), "");
        assert_eq!(minutes(754.2), "12:34");
    }
}
