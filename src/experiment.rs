//! `lunar-grasp experiment`: every config × seed as a local run (the launcher of `train`), a few
//! at a time and resumable, then the comparison of the thesis' Tables 5.2–5.3 — per config the
//! final evaluation's success rate and mean reward over seeds (mean ± sample std, 95% CI) and
//! the average across-seed variance of the evaluation curves; per pair of configs the difference
//! in success (bootstrap 95% CI, Welch's t-test) — and learning curves as PNG.

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Mutex;
use std::time::Instant;

use anyhow::{bail, Context, Result};
use learner::plot::read_column;
use learner::stats;
use serde::Serialize;
use types::config::train::TrainConfig;

use crate::final_eval::{self, FinalEval};
use crate::launch::{self, LaunchOptions};
use types::config::vision::ObservationKind;

/// Resamples and seed of the bootstrap of the pairwise differences (fixed: the same table on
/// every call).
const BOOTSTRAP_RESAMPLES: usize = 10_000;
const BOOTSTRAP_SEED: u64 = 0;

/// What `lunar-grasp experiment` was asked for.
pub struct ExperimentOptions {
    pub configs: Vec<PathBuf>,
    pub seeds: u64,
    pub steps: Option<u64>,
    pub parallel: Option<usize>,
    pub out: PathBuf,
    pub json: bool,
    pub dry_run: bool,
    pub transport: String,
    pub device: String,
    /// `estimated_state` configs build each run's perception network first (`train
    /// --build-perception`, seeded by the run's seed).
    pub build_perception: bool,
    /// Each run's final evaluation (`actor eval`), which the table reads; `None`: the runs'
    /// last in-training evaluation.
    pub final_eval: Option<FinalEval>,
}

/// Where a run stands on disk.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum RunState {
    /// Nothing to continue from: started afresh.
    New,
    /// Checkpoints but no final evaluation: continued with `--resume`.
    Resume,
    /// Trained to `total_timesteps` with the evaluation due at the end logged: not run again.
    Finished,
}

/// One run of the experiment.
#[derive(Clone, Debug, Serialize)]
pub struct PlannedRun {
    /// The config's name (its file stem).
    pub config: String,
    pub seed: u64,
    /// Which of the config's seeds (0 for `run.seed`, 1 for the next, ...).
    pub replicate: u64,
    pub run_id: String,
    pub dir: PathBuf,
    pub state: RunState,
    /// Its final evaluation is on disk (always false without one).
    pub evaluated: bool,
    /// Builds its perception network (`--build-perception` and an `estimated_state` config).
    pub builds_perception: bool,
    pub total_timesteps: u64,
    pub learning_starts: u64,
    pub eval_every: u64,
    #[serde(skip)]
    pub cfg: TrainConfig,
}

/// `--steps K`: `total_timesteps = K`. Below the config's total, `learning_starts`,
/// `run.eval_every` (to K / the config's number of evaluations), `run.log_every`,
/// `run.checkpoint_every` and `env.curriculum.persistent_interval` shrink by the same factor,
/// so a scaled run keeps the config's warm-up share, evaluation count and penalty growth.
pub fn scale_steps(cfg: &mut TrainConfig, steps: u64) -> Result<()> {
    let batch = cfg.learner.batch_size as u64;
    if steps < 2 * batch {
        bail!("--steps {steps} is below two batches ({})", 2 * batch);
    }
    let total = cfg.learner.total_timesteps;
    cfg.learner.total_timesteps = steps;
    if steps >= total {
        return Ok(());
    }
    let scale = |v: u64| (v as u128 * steps as u128 / total as u128) as u64;
    cfg.learner.learning_starts = scale(cfg.learner.learning_starts);
    if let Some(evaluations) = total.checked_div(cfg.run.eval_every) {
        cfg.run.eval_every = steps / evaluations.max(1);
    }
    cfg.run.log_every = scale(cfg.run.log_every).max(1);
    cfg.run.checkpoint_every = scale(cfg.run.checkpoint_every).max(1);
    let c = &mut cfg.env.curriculum;
    c.persistent_interval = scale(c.persistent_interval).max(1);
    Ok(())
}

/// A run id from a config name: characters outside `[A-Za-z0-9_-]` become `_`.
fn run_id(config: &str, seed: u64) -> String {
    let stem: String = config
        .chars()
        .map(|c| {
            if c.is_ascii_alphanumeric() || c == '-' || c == '_' {
                c
            } else {
                '_'
            }
        })
        .collect();
    format!("{stem}-s{seed}")
}

/// Reads a run's state from its files: finished when the learner's checkpoint has seen
/// `total_timesteps` and `tb/progress.csv` holds the evaluation due then (as the learner
/// awaits it); else resumable when it has checkpoints; else new.
pub fn run_state(dir: &Path, cfg: &TrainConfig) -> RunState {
    let trained = learner::checkpoint::trained_timesteps(&dir.join("checkpoints").join("learner"))
        .filter(|&n| n >= cfg.learner.total_timesteps);
    if let Some(n) = trained {
        let every = cfg.run.eval_every.max(1);
        let due = (n / every * every) as f64;
        let evals = read_column(&dir.join("tb").join("progress.csv"), "eval/success_rate");
        if evals.is_ok_and(|e| e.iter().any(|&(at, _)| at >= due)) {
            return RunState::Finished;
        }
    }
    if dir.join("checkpoints").exists() {
        RunState::Resume
    } else {
        RunState::New
    }
}

/// How runs are made and judged beyond their configs.
#[derive(Clone, Copy, Debug, Default)]
pub struct RunRules {
    pub steps: Option<u64>,
    pub build_perception: bool,
    pub final_eval: Option<FinalEval>,
}

/// Every config × seed: seeds `run.seed + i` (and `learner.seed + i`) for i < `seeds`, run id
/// `<config>-s<seed>` under `out`, `--steps` applied, an evaluation at the end of every run
/// (`eval_every` 0 or beyond the run becomes `total_timesteps`), and each run's state.
pub fn plan(
    configs: &[(String, TrainConfig)],
    seeds: u64,
    rules: RunRules,
    out: &Path,
) -> Result<Vec<PlannedRun>> {
    if seeds == 0 || configs.is_empty() {
        bail!("an experiment needs at least one config and one seed");
    }
    let mut runs: Vec<PlannedRun> = Vec::new();
    for (name, base) in configs {
        for i in 0..seeds {
            let mut cfg = base.clone();
            if let Some(k) = rules.steps {
                scale_steps(&mut cfg, k)?;
            }
            let total = cfg.learner.total_timesteps;
            if cfg.run.eval_every == 0 || cfg.run.eval_every > total {
                cfg.run.eval_every = total;
            }
            cfg.run.seed = base.run.seed + i;
            cfg.learner.seed = base.learner.seed + i;
            cfg.run.run_id = run_id(name, cfg.run.seed);
            cfg.run.dir = out.display().to_string();
            if runs.iter().any(|r| r.run_id == cfg.run.run_id) {
                bail!("two configs map to run id `{}`: rename one", cfg.run.run_id);
            }
            cfg.derive();
            types::config::Validate::validate(&cfg, "")
                .map_err(|e| anyhow::anyhow!("config {name}: {e}"))?;
            let dir = cfg.run_dir();
            // A final evaluation of the fully trained policy is the run's result, with or
            // without its checkpoints.
            let evaluated = rules
                .final_eval
                .and_then(|spec| final_eval::read(&dir, spec))
                .is_some_and(|o| o.num_timesteps >= total);
            let state = if evaluated {
                RunState::Finished
            } else {
                run_state(&dir, &cfg)
            };
            runs.push(PlannedRun {
                config: name.clone(),
                seed: cfg.run.seed,
                replicate: i,
                run_id: cfg.run.run_id.clone(),
                state,
                evaluated,
                builds_perception: rules.build_perception
                    && cfg.env.vision.observation == ObservationKind::EstimatedState,
                dir,
                total_timesteps: total,
                learning_starts: cfg.learner.learning_starts,
                eval_every: cfg.run.eval_every,
                cfg,
            });
        }
    }
    Ok(runs)
}

/// Whether `r` still has work: training, or its final evaluation.
fn unfinished(r: &PlannedRun, final_eval: Option<FinalEval>) -> bool {
    r.state != RunState::Finished || (final_eval.is_some() && !r.evaluated)
}

/// Trains the unfinished runs and evaluates them, `parallel` at a time, seed by seed across
/// the configs (every config's first seed, then every config's second, ...: an experiment
/// stopped part-way compares every config); Ctrl-C stops the running ones (they keep their
/// checkpoints) and starts no more. Returns the ids of the runs that failed.
fn run_all(runs: &[PlannedRun], parallel: usize, opts: &ExperimentOptions) -> Result<Vec<String>> {
    let mut todo: Vec<&PlannedRun> = runs
        .iter()
        .filter(|r| unfinished(r, opts.final_eval))
        .collect();
    todo.sort_by_key(|r| r.replicate);
    let interrupt = crate::interrupt::Interrupt::global()?;
    let (next, failed) = (AtomicUsize::new(0), Mutex::new(Vec::new()));
    std::thread::scope(|s| {
        for _ in 0..parallel.min(todo.len()) {
            s.spawn(|| loop {
                let i = next.fetch_add(1, Ordering::SeqCst);
                if interrupt.requested() || i >= todo.len() {
                    break;
                }
                let r = todo[i];
                eprintln!(
                    "[{}/{}] {} run {} ({} steps{})",
                    i + 1,
                    todo.len(),
                    match r.state {
                        RunState::Resume => "resuming",
                        RunState::New => "starting",
                        RunState::Finished => "evaluating",
                    },
                    r.run_id,
                    r.total_timesteps,
                    if r.builds_perception && r.state == RunState::New {
                        ", its perception network first"
                    } else {
                        ""
                    }
                );
                if let Err(e) = run_one(r, opts) {
                    eprintln!("run {} failed: {e:#}", r.run_id);
                    failed.lock().unwrap().push(r.run_id.clone());
                }
            });
        }
    });
    Ok(failed.into_inner().unwrap())
}

/// Trains `r` unless it is finished, then evaluates it when the experiment asks for a final
/// evaluation and training reached its end (not when Ctrl-C stopped it).
fn run_one(r: &PlannedRun, opts: &ExperimentOptions) -> Result<()> {
    if r.state != RunState::Finished {
        // Metrics of an attempt that left no checkpoint would precede the new run's.
        if r.state == RunState::New {
            let _ = std::fs::remove_dir_all(r.dir.join("tb"));
        }
        let launch = LaunchOptions {
            actors: None,
            run_id: None,
            seed: None,
            resume: r.state == RunState::Resume,
            transport: opts.transport.clone(),
            device: opts.device.clone(),
            quiet: true,
            summary: false,
            build_perception: r.builds_perception,
        };
        let started = Instant::now();
        launch::train(r.cfg.clone(), &launch)?;
        eprintln!(
            "run {} ended after {:.0} s",
            r.run_id,
            started.elapsed().as_secs_f64()
        );
    }
    let Some(spec) = opts.final_eval else {
        return Ok(());
    };
    if run_state(&r.dir, &r.cfg) != RunState::Finished
        || crate::interrupt::Interrupt::global()?.requested()
    {
        return Ok(());
    }
    let started = Instant::now();
    let o = final_eval::evaluate(&r.dir, spec)?;
    eprintln!(
        "run {}: final evaluation, {} episodes: success {:.3}, mean reward {:.2} ({:.0} s)",
        r.run_id,
        o.episodes,
        o.success_rate,
        o.mean_reward,
        started.elapsed().as_secs_f64()
    );
    Ok(())
}

/// Mean, sample standard deviation and 95% confidence interval of per-seed values.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Spread {
    pub mean: f64,
    pub std: f64,
    pub ci95: [f64; 2],
}

impl Spread {
    fn of(x: &[f64]) -> Self {
        Self {
            mean: stats::mean(x),
            std: stats::sample_std(x),
            ci95: stats::ci95(x),
        }
    }

    /// Of rates: the interval cut to [0, 1].
    fn rate_of(x: &[f64]) -> Self {
        let mut s = Self::of(x);
        s.ci95 = s.ci95.map(|v| v.clamp(0.0, 1.0));
        s
    }
}

/// One config's figures, per seed, from its runs' final evaluations.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct ConfigResult {
    pub config: String,
    pub seeds: Vec<u64>,
    /// Episodes of each seed's final evaluation (`run.eval_episodes`).
    pub episodes_per_seed: Vec<u32>,
    pub success_per_seed: Vec<f64>,
    pub reward_per_seed: Vec<f64>,
    /// Table 5.3: the across-seed sample variance at each evaluation point of the runs,
    /// averaged over the points [success rate, mean reward].
    pub curve_variance: [f64; 2],
}

/// A row of the table.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct ConfigRow {
    #[serde(flatten)]
    pub result: ConfigResult,
    /// Across seeds; a rate, so its t-interval is cut to [0, 1].
    pub success_rate: Spread,
    /// Every evaluation episode of every seed together.
    pub success_pooled: Pooled,
    pub mean_reward: Spread,
}

/// Successes over all evaluation episodes of a config's seeds, with the Wilson score 95%
/// interval: what the episodes say about this config's runs, beside the across-seed interval,
/// which says what another seed would give.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Pooled {
    pub successes: u64,
    pub episodes: u64,
    pub rate: f64,
    pub wilson_ci95: [f64; 2],
}

impl Pooled {
    fn of(success_per_seed: &[f64], episodes_per_seed: &[u32]) -> Self {
        let (successes, episodes) = success_per_seed
            .iter()
            .zip(episodes_per_seed)
            .fold((0u64, 0u64), |(k, n), (&rate, &eps)| {
                (k + (rate * eps as f64).round() as u64, n + eps as u64)
            });
        Self {
            successes,
            episodes,
            rate: successes as f64 / episodes.max(1) as f64,
            wilson_ci95: types::stats::wilson_ci95(successes, episodes),
        }
    }
}

/// Config `a` against config `b` on per-seed final success rates.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Comparison {
    pub a: String,
    pub b: String,
    /// mean(success a) − mean(success b).
    pub success_diff: f64,
    /// Percentile bootstrap (10,000 resamples, seed 0) of that difference.
    pub bootstrap_ci95: [f64; 2],
    /// Welch's t-test; null with fewer than two seeds.
    pub welch: Option<stats::Welch>,
}

#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Table {
    pub configs: Vec<ConfigRow>,
    pub comparisons: Vec<Comparison>,
}

/// The table of per-config figures and of every pair of configs.
pub fn table(results: Vec<ConfigResult>) -> Table {
    let mut comparisons = Vec::new();
    for (i, a) in results.iter().enumerate() {
        for b in &results[i + 1..] {
            let (sa, sb) = (&a.success_per_seed, &b.success_per_seed);
            comparisons.push(Comparison {
                a: a.config.clone(),
                b: b.config.clone(),
                success_diff: stats::mean(sa) - stats::mean(sb),
                bootstrap_ci95: stats::bootstrap_diff_ci95(
                    sa,
                    sb,
                    BOOTSTRAP_RESAMPLES,
                    BOOTSTRAP_SEED,
                ),
                welch: stats::welch_t_test(sa, sb),
            });
        }
    }
    let configs = results
        .into_iter()
        .map(|r| ConfigRow {
            success_rate: Spread::rate_of(&r.success_per_seed),
            success_pooled: Pooled::of(&r.success_per_seed, &r.episodes_per_seed),
            mean_reward: Spread::of(&r.reward_per_seed),
            result: r,
        })
        .collect();
    Table {
        configs,
        comparisons,
    }
}

/// Each run's final evaluation (its report with `final_eval`, else its last in-training
/// evaluation as `learner summary` reads it) and the curve variances.
fn collect(runs: &[PlannedRun], final_eval: Option<FinalEval>) -> Result<Vec<ConfigResult>> {
    let mut names: Vec<&str> = runs.iter().map(|r| r.config.as_str()).collect();
    names.dedup();
    names
        .into_iter()
        .map(|name| {
            let mine: Vec<&PlannedRun> = runs.iter().filter(|r| r.config == name).collect();
            let tbs: Vec<PathBuf> = mine.iter().map(|r| r.dir.join("tb")).collect();
            let s = learner::summary::summarize(&tbs)?;
            if s.source != "eval" {
                bail!("config {name}: a run has no evaluation rows");
            }
            let finals = |metric: &str| {
                s.metrics
                    .iter()
                    .find(|m| m.name == metric)
                    .map(|m| m.per_run.clone())
                    .with_context(|| format!("no {metric} in the summary"))
            };
            let variance = |column: &str| -> Result<f64> {
                let series = tbs
                    .iter()
                    .map(|t| read_column(&t.join("progress.csv"), column))
                    .collect::<Result<Vec<_>>>()?;
                let band = learner::plot::mean_std(&series);
                Ok(stats::mean(
                    &band.iter().map(|p| p.2 * p.2).collect::<Vec<_>>(),
                ))
            };
            let (episodes_per_seed, success_per_seed, reward_per_seed) = match final_eval {
                Some(spec) => {
                    let outcomes = mine
                        .iter()
                        .map(|r| {
                            final_eval::read(&r.dir, spec)
                                .with_context(|| format!("run {}: no final evaluation", r.run_id))
                        })
                        .collect::<Result<Vec<_>>>()?;
                    (
                        outcomes.iter().map(|o| o.episodes).collect(),
                        outcomes.iter().map(|o| o.success_rate).collect(),
                        outcomes.iter().map(|o| o.mean_reward).collect(),
                    )
                }
                None => (
                    mine.iter().map(|r| r.cfg.run.eval_episodes).collect(),
                    finals("eval/success_rate")?,
                    finals("eval/mean_reward")?,
                ),
            };
            Ok(ConfigResult {
                config: name.to_string(),
                seeds: mine.iter().map(|r| r.seed).collect(),
                episodes_per_seed,
                success_per_seed,
                reward_per_seed,
                curve_variance: [
                    variance("eval/success_rate")?,
                    variance("eval/mean_reward")?,
                ],
            })
        })
        .collect()
}

fn interval(ci: [f64; 2], scale: f64, digits: usize) -> String {
    if ci[0].is_nan() {
        "-".into()
    } else {
        format!("[{:.digits$}, {:.digits$}]", ci[0] * scale, ci[1] * scale)
    }
}

/// The table as text; success rates in percent (variances in %²), as in the thesis.
pub fn render(t: &Table) -> String {
    let w = t
        .configs
        .iter()
        .map(|c| c.result.config.len())
        .max()
        .unwrap_or(6)
        .max(6);
    let mut out = format!(
        "{:<w$}  {:>5}  {:>8}  {:>15}  {:>16}  {:>16}  {:>16}  {:>18}  {:>11}  {:>11}\n",
        "config",
        "seeds",
        "episodes",
        "success %",
        "95% CI episodes",
        "95% CI seeds",
        "mean reward",
        "95% CI seeds",
        "var succ %²",
        "var reward"
    );
    for c in &t.configs {
        let (s, p, r) = (&c.success_rate, &c.success_pooled, &c.mean_reward);
        out += &format!(
            "{:<w$}  {:>5}  {:>8}  {:>15}  {:>16}  {:>16}  {:>16}  {:>18}  {:>11.2}  {:>11.2}\n",
            c.result.config,
            c.result.seeds.len(),
            p.episodes,
            format!("{:.2} ± {:.2}", s.mean * 100.0, s.std * 100.0),
            interval(p.wilson_ci95, 100.0, 2),
            interval(s.ci95, 100.0, 2),
            format!("{:.2} ± {:.2}", r.mean, r.std),
            interval(r.ci95, 1.0, 2),
            c.result.curve_variance[0] * 1e4,
            c.result.curve_variance[1],
        );
    }
    out += "95% CI episodes: Wilson over every evaluation episode; seeds: Student's t across seeds (success cut to [0, 100]).\n";
    out += "per seed (success %, mean reward):\n";
    for c in &t.configs {
        let r = &c.result;
        let cells: Vec<String> = (0..r.seeds.len())
            .map(|i| {
                format!(
                    "s{} {:.1}% {:.2}",
                    r.seeds[i],
                    r.success_per_seed[i] * 100.0,
                    r.reward_per_seed[i]
                )
            })
            .collect();
        out += &format!("  {:<w$}  {}\n", r.config, cells.join(" | "));
    }
    if !t.comparisons.is_empty() {
        let pw = 2 * w + 3;
        out += &format!(
            "\n{:<pw$}  {:>13}  {:>18}  {:>8}  {:>6}  {:>7}\n",
            "success a − b", "diff (pp)", "bootstrap 95% CI", "Welch t", "df", "p"
        );
        for c in &t.comparisons {
            let (tt, df, p) = c.welch.map_or(("-".into(), "-".into(), "-".into()), |w| {
                (
                    format!("{:.3}", w.t),
                    format!("{:.2}", w.df),
                    format!("{:.4}", w.p),
                )
            });
            out += &format!(
                "{:<pw$}  {:>13.2}  {:>18}  {tt:>8}  {df:>6}  {p:>7}\n",
                format!("{} − {}", c.a, c.b),
                c.success_diff * 100.0,
                interval(c.bootstrap_ci95, 100.0, 2),
            );
        }
    }
    out
}

fn render_plan(runs: &[PlannedRun], parallel: usize, opts: &ExperimentOptions) -> String {
    let out = &opts.out;
    let configs = {
        let mut c: Vec<&str> = runs.iter().map(|r| r.config.as_str()).collect();
        c.dedup();
        c.len()
    };
    let todo = runs
        .iter()
        .filter(|r| unfinished(r, opts.final_eval))
        .count();
    let w = runs
        .iter()
        .map(|r| r.run_id.len())
        .max()
        .unwrap_or(6)
        .max(6);
    let mut s = format!(
        "{} configs × {} seeds = {} runs in {} ({todo} to run, {parallel} at a time)\n",
        configs,
        runs.len() / configs.max(1),
        runs.len(),
        out.display()
    );
    s += &format!(
        "{:<w$}  {:<20}  {:>6}  {:>10}  {:>15}  {:>10}  state\n",
        "run id", "config", "seed", "steps", "learning_starts", "eval_every"
    );
    for r in runs {
        let evaluated = if r.evaluated { ", evaluated" } else { "" };
        let builds = if r.builds_perception {
            ", builds its perception"
        } else {
            ""
        };
        s += &format!(
            "{:<w$}  {:<20}  {:>6}  {:>10}  {:>15}  {:>10}  {}{evaluated}{builds}\n",
            r.run_id,
            r.config,
            r.seed,
            r.total_timesteps,
            r.learning_starts,
            r.eval_every,
            format!("{:?}", r.state).to_lowercase(),
        );
    }
    s
}

/// `lunar-grasp experiment`: plans, runs what is unfinished, and writes `experiment.json`,
/// `experiment.txt` and `plots/` into the output directory. Returns the exit status of a
/// signal that stopped it (130 for Ctrl-C), after saying what is left.
pub fn run(opts: &ExperimentOptions) -> Result<Option<i32>> {
    let mut configs = Vec::new();
    for path in &opts.configs {
        let name = path
            .file_stem()
            .with_context(|| format!("{}: no file name", path.display()))?
            .to_string_lossy()
            .into_owned();
        configs.push((name, TrainConfig::load(path)?));
    }
    let parallel = opts.parallel.unwrap_or_else(|| {
        let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
        (cores / 2).max(1)
    });
    let rules = RunRules {
        steps: opts.steps,
        build_perception: opts.build_perception,
        final_eval: opts.final_eval,
    };
    let runs = plan(&configs, opts.seeds, rules, &opts.out)?;
    if opts.dry_run {
        if opts.json {
            let v = serde_json::json!({ "parallel": parallel, "out": opts.out, "runs": runs });
            println!("{v}");
        } else {
            print!("{}", render_plan(&runs, parallel, opts));
        }
        return Ok(None);
    }
    eprint!("{}", render_plan(&runs, parallel, opts));
    let failed = run_all(&runs, parallel.max(1), opts)?;
    let runs = plan(&configs, opts.seeds, rules, &opts.out)?;
    write_results(&runs, opts)?;
    let unfinished: Vec<&str> = runs
        .iter()
        .filter(|r| unfinished(r, opts.final_eval))
        .map(|r| r.run_id.as_str())
        .collect();
    let interrupt = crate::interrupt::Interrupt::global()?;
    if let (Some(code), false) = (interrupt.exit_code(), unfinished.is_empty()) {
        eprintln!(
            "stopped by {}: {} run(s) not finished ({}); they keep their checkpoints: run the same command again to resume",
            interrupt.name(),
            unfinished.len(),
            unfinished.join(", ")
        );
        return Ok(Some(code));
    }
    if !unfinished.is_empty() {
        bail!(
            "{} run(s) not finished ({}; failed: {failed:?}; logs in <run>/logs): run the same command again to resume them",
            unfinished.len(),
            unfinished.join(", ")
        );
    }
    Ok(interrupt.exit_code())
}

/// The table of the experiment's finished runs into `experiment.txt`, `experiment.json` and
/// `plots/`, and onto stdout; nothing without any. With runs still to do it is marked
/// partial: seed by seed, a stopped experiment still compares every config it reached.
fn write_results(all: &[PlannedRun], opts: &ExperimentOptions) -> Result<()> {
    let (finished, todo): (Vec<PlannedRun>, Vec<PlannedRun>) = all
        .iter()
        .cloned()
        .partition(|r| !unfinished(r, opts.final_eval));
    if finished.is_empty() {
        return Ok(());
    }
    let table = table(collect(&finished, opts.final_eval)?);
    let groups: Vec<(String, Vec<PathBuf>)> = table
        .configs
        .iter()
        .map(|c| {
            let dirs = finished
                .iter()
                .filter(|r| r.config == c.result.config)
                .map(|r| r.dir.join("tb"))
                .collect();
            (c.result.config.clone(), dirs)
        })
        .collect();
    let plots = learner::plot::plot_groups(&groups, &opts.out.join("plots")).unwrap_or_else(|e| {
        eprintln!("no learning-curve plots: {e:#}");
        Vec::new()
    });
    let complete = todo.is_empty();
    let mut text = String::new();
    if !complete {
        let todo: Vec<&str> = todo.iter().map(|r| r.run_id.as_str()).collect();
        text += &format!(
            "partial: {} of {} runs finished, the figures are theirs only (to do: {}; run the same command again)\n",
            finished.len(),
            all.len(),
            todo.join(", ")
        );
    }
    text += &match opts.final_eval {
        Some(f) => format!(
            "final evaluation: each run's last policy by `actor eval`, {} episodes from seed {}, the thesis' rules (final protocol)",
            f.episodes, f.seed
        ),
        None => "final evaluation: each run's last in-training evaluation (run.eval_episodes episodes)".into(),
    };
    text += &format!("\n{}", render(&table));
    let json = serde_json::json!({
        "out": opts.out,
        "steps": opts.steps,
        "seeds": opts.seeds,
        "final_eval": opts.final_eval,
        "build_perception": opts.build_perception,
        "complete": complete,
        "runs": all,
        "configs": table.configs,
        "comparisons": table.comparisons,
        "plots": plots,
    });
    std::fs::write(opts.out.join("experiment.txt"), &text)?;
    std::fs::write(
        opts.out.join("experiment.json"),
        serde_json::to_string_pretty(&json)?,
    )?;
    if opts.json {
        println!("{json}");
    } else {
        print!("{text}");
        for p in &plots {
            println!("wrote {}", p.display());
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    const QUICK: &str = include_str!("../configs/quick.toml");

    fn temp_dir(name: &str) -> PathBuf {
        let dir = std::env::temp_dir().join(format!("lg-experiment-{}-{name}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        dir
    }

    /// The files a run leaves: the learner's manifest at `trained` steps and evaluation rows.
    fn fake_run(dir: &Path, trained: u64, evals: &[(u64, f64, f64)]) {
        let ckpt = dir.join("checkpoints").join("learner");
        std::fs::create_dir_all(&ckpt).unwrap();
        let manifest =
            serde_json::json!({ "progress": { "num_timesteps": trained, "episodes": 3 } });
        std::fs::write(ckpt.join("manifest.json"), manifest.to_string()).unwrap();
        let tb = dir.join("tb");
        std::fs::create_dir_all(&tb).unwrap();
        let mut csv = "step,rollout/ep_rew_mean,eval/mean_reward,eval/success_rate,eval/reach_rate,eval/touch_rate,eval/grasp_rate,eval/lift_rate\n".to_string();
        for (step, success, reward) in evals {
            csv += &format!("{},-9,,,,,,\n", step - 1);
            csv += &format!("{step},,{reward},{success},0.9,0.5,0.3,{success}\n");
        }
        std::fs::write(tb.join("progress.csv"), csv).unwrap();
    }

    fn configs() -> Vec<(String, TrainConfig)> {
        let quick = TrainConfig::parse(QUICK).unwrap();
        let mut other = quick.clone();
        other.run.seed = 10;
        vec![("quick".into(), quick), ("other.v2".into(), other)]
    }

    #[test]
    fn steps_scale_the_warm_up_and_the_evaluations() {
        let mut cfg = TrainConfig::parse(QUICK).unwrap();
        scale_steps(&mut cfg, 3000).unwrap();
        assert_eq!(cfg.learner.total_timesteps, 3000);
        // 20k steps → 3k: a factor 0.15; ten evaluations (every 2k of 20k) stay ten.
        assert_eq!(cfg.learner.learning_starts, 300);
        assert_eq!(cfg.run.eval_every, 300);
        assert_eq!(cfg.run.log_every, 150);
        assert_eq!(cfg.run.checkpoint_every, 300);
        assert_eq!(cfg.env.curriculum.persistent_interval, 18_750);
        assert!(scale_steps(&mut cfg, 100).is_err());
        let mut longer = TrainConfig::parse(QUICK).unwrap();
        scale_steps(&mut longer, 40_000).unwrap();
        assert_eq!(longer.learner.learning_starts, 2000);
        assert_eq!(longer.run.eval_every, 2000);
    }

    fn scaled(steps: u64) -> RunRules {
        RunRules {
            steps: Some(steps),
            ..Default::default()
        }
    }

    /// Runs of `steps` with a final evaluation of `episodes` from seed 7,000,000.
    fn with_final_eval(episodes: u32, steps: u64) -> (FinalEval, RunRules) {
        let spec = FinalEval {
            episodes,
            seed: 7_000_000,
        };
        let rules = RunRules {
            final_eval: Some(spec),
            ..scaled(steps)
        };
        (spec, rules)
    }

    fn options(out: &Path, final_eval: Option<FinalEval>) -> ExperimentOptions {
        ExperimentOptions {
            configs: vec![],
            seeds: 2,
            steps: Some(3000),
            parallel: Some(1),
            out: out.to_path_buf(),
            json: false,
            dry_run: true,
            transport: "iceoryx2".into(),
            device: "cpu".into(),
            build_perception: false,
            final_eval,
        }
    }

    #[test]
    fn plan_is_configs_times_seeds_and_skips_finished_runs() {
        let out = temp_dir("plan");
        let runs = plan(&configs(), 2, scaled(3000), &out).unwrap();
        let ids: Vec<&str> = runs.iter().map(|r| r.run_id.as_str()).collect();
        assert_eq!(
            ids,
            ["quick-s0", "quick-s1", "other_v2-s10", "other_v2-s11"]
        );
        assert!(runs.iter().all(|r| r.state == RunState::New));
        assert_eq!(runs[1].dir, out.join("quick-s1"));
        assert_eq!((runs[3].cfg.run.seed, runs[3].cfg.learner.seed), (11, 1));
        assert_eq!(runs[3].cfg.replay.seed, 11);
        assert_eq!(runs[0].cfg.run.dir, out.display().to_string());
        assert!(runs
            .iter()
            .all(|r| r.total_timesteps == 3000 && r.eval_every == 300));

        // quick-s0 finished with its final evaluation; quick-s1 stopped half-way;
        // other_v2-s10 trained to the end but its final evaluation is missing.
        fake_run(
            &out.join("quick-s0"),
            3012,
            &[(1500, 0.1, -5.0), (3000, 0.2, -4.0)],
        );
        fake_run(&out.join("quick-s1"), 1400, &[]);
        fake_run(&out.join("other_v2-s10"), 3005, &[(1500, 0.1, -5.0)]);
        let runs = plan(&configs(), 2, scaled(3000), &out).unwrap();
        let states: Vec<RunState> = runs.iter().map(|r| r.state).collect();
        use RunState::*;
        assert_eq!(states, [Finished, Resume, Resume, New]);
        let text = render_plan(&runs, 1, &options(&out, None));
        assert!(
            text.contains("4 runs") && text.contains("3 to run"),
            "{text}"
        );
        // Without --steps the same files are a half-done 20k-step run.
        let full = plan(&configs(), 1, RunRules::default(), &out).unwrap();
        assert_eq!(full[0].state, Resume);

        // Once every run is finished, the table reads their final evaluations.
        fake_run(
            &out.join("quick-s1"),
            3001,
            &[(1500, 0.0, -6.0), (3000, 0.4, -2.0)],
        );
        fake_run(
            &out.join("other_v2-s10"),
            3005,
            &[(1500, 0.1, -5.0), (3000, 0.1, -3.0)],
        );
        fake_run(
            &out.join("other_v2-s11"),
            3005,
            &[(1500, 0.3, -1.0), (3000, 0.5, -1.0)],
        );
        let runs = plan(&configs(), 2, scaled(3000), &out).unwrap();
        assert!(runs.iter().all(|r| r.state == Finished));
        let results = collect(&runs, None).unwrap();
        assert_eq!(results[0].success_per_seed, [0.2, 0.4]);
        assert_eq!(results[0].reward_per_seed, [-4.0, -2.0]);
        assert_eq!(results[1].seeds, [10, 11]);
        // Variances across the two seeds at 1500 and 3000: success (0.005 + 0.02) / 2.
        assert!((results[0].curve_variance[0] - 0.0125).abs() < 1e-12);

        // With a final evaluation, a trained run still has it to do until its report is there;
        // the table then reads the reports.
        let (spec, rules) = with_final_eval(50, 3000);
        let runs = plan(&configs(), 2, rules, &out).unwrap();
        assert!(runs.iter().all(|r| r.state == Finished && !r.evaluated));
        let text = render_plan(&runs, 1, &options(&out, Some(spec)));
        assert!(text.contains("4 to run"), "{text}");
        assert!(collect(&runs, Some(spec)).is_err());
        for (i, r) in runs.iter().enumerate() {
            let report = serde_json::json!({
                "protocol": "final", "episodes": 50, "seed": 7_000_000, "num_timesteps": 3001,
                "success_rate": {"value": 0.1 * i as f64, "ci95": [0.0, 1.0]},
                "mean_reward": {"value": i as f64, "ci95": [0.0, 9.0]},
            });
            std::fs::write(r.dir.join(final_eval::FILE), report.to_string()).unwrap();
        }
        let runs = plan(&configs(), 2, rules, &out).unwrap();
        assert!(runs.iter().all(|r| r.evaluated));
        let text = render_plan(&runs, 1, &options(&out, Some(spec)));
        assert!(
            text.contains("0 to run") && text.contains("finished, evaluated"),
            "{text}"
        );
        let results = collect(&runs, Some(spec)).unwrap();
        assert_eq!(results[1].success_per_seed, [0.2, 0.30000000000000004]);
        assert_eq!(results[1].reward_per_seed, [2.0, 3.0]);
        assert_eq!(results[1].episodes_per_seed, [50, 50]);

        // The reports and the curves are the results: without its checkpoints a run stays
        // finished and evaluated; a report of a shorter training does not count.
        std::fs::remove_dir_all(out.join("quick-s0").join("checkpoints")).unwrap();
        let runs = plan(&configs(), 2, rules, &out).unwrap();
        assert!(runs.iter().all(|r| r.state == Finished && r.evaluated));
        assert_eq!(
            collect(&runs, Some(spec)).unwrap()[0].success_per_seed,
            [0.0, 0.1]
        );
        let (_, longer) = with_final_eval(50, 3003);
        let runs = plan(&configs(), 2, longer, &out).unwrap();
        let states: Vec<(RunState, bool)> = runs.iter().map(|r| (r.state, r.evaluated)).collect();
        assert_eq!(
            states,
            [
                (New, false),
                (Resume, false),
                (Finished, false),
                (Finished, false)
            ]
        );
        let _ = std::fs::remove_dir_all(&out);
    }

    #[test]
    fn a_stopped_experiment_tables_its_finished_runs_as_partial() {
        let out = temp_dir("partial");
        let (spec, rules) = with_final_eval(20, 3000);
        // Seed by seed: both configs' first seeds finished and evaluated, quick-s1 too.
        for (i, id) in ["quick-s0", "other_v2-s10", "quick-s1"].iter().enumerate() {
            let dir = out.join(id);
            fake_run(&dir, 3000, &[(1500, 0.1, -5.0), (3000, 0.2, -4.0)]);
            let report = serde_json::json!({
                "protocol": "final", "episodes": 20, "seed": 7_000_000, "num_timesteps": 3000,
                "success_rate": {"value": 0.25 * (i + 1) as f64, "ci95": [0.0, 1.0]},
                "mean_reward": {"value": 1.0, "ci95": [0.0, 2.0]},
            });
            std::fs::write(dir.join(final_eval::FILE), report.to_string()).unwrap();
        }
        let all = plan(&configs(), 2, rules, &out).unwrap();
        let finished: Vec<PlannedRun> = all.iter().filter(|r| r.evaluated).cloned().collect();
        assert_eq!(finished.len(), 3);
        write_results(&all, &options(&out, Some(spec))).unwrap();
        let text = std::fs::read_to_string(out.join("experiment.txt")).unwrap();
        assert!(
            text.starts_with("partial: 3 of 4 runs finished")
                && text.contains("to do: other_v2-s11;"),
            "{text}"
        );
        // quick: 5 + 15 of 40 episodes; other_v2: 10 of 20.
        assert!(
            text.contains("s0 25.0%") && text.contains("s1 75.0%"),
            "{text}"
        );
        let json: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(out.join("experiment.json")).unwrap())
                .unwrap();
        assert_eq!(json["complete"], false);
        assert_eq!(json["configs"][0]["success_pooled"]["successes"], 20);
        assert_eq!(json["configs"][1]["success_pooled"]["episodes"], 20);
        assert_eq!(json["runs"].as_array().unwrap().len(), 4);
        let _ = std::fs::remove_dir_all(&out);
    }

    #[test]
    fn table_from_per_seed_numbers() {
        let result = |name: &str, success: &[f64], reward: &[f64]| ConfigResult {
            config: name.into(),
            seeds: (0..success.len() as u64).collect(),
            episodes_per_seed: vec![10; success.len()],
            success_per_seed: success.to_vec(),
            reward_per_seed: reward.to_vec(),
            curve_variance: [0.0, 0.0],
        };
        let t = table(vec![
            result("a", &[0.1, 0.2, 0.3], &[10.0, 20.0, 30.0]),
            result("b", &[0.4, 0.5, 0.7], &[40.0, 50.0, 60.0]),
            result("c", &[0.5], &[1.0]),
        ]);
        let a = &t.configs[0];
        assert!((a.success_rate.mean - 0.2).abs() < 1e-12);
        assert!((a.success_rate.std - 0.1).abs() < 1e-12);
        // Reward: mean 20, s = 10, t(0.975, 2) = 4.3027: 20 ± 4.3027 · 10 / √3 = 20 ± 24.84.
        assert!((a.mean_reward.ci95[1] - (20.0 + 4.302_653 * 10.0 / 3f64.sqrt())).abs() < 1e-4);
        assert_eq!(t.comparisons.len(), 3);
        let ab = &t.comparisons[0];
        assert_eq!((ab.a.as_str(), ab.b.as_str()), ("a", "b"));
        assert!((ab.success_diff + 1.0 / 3.0).abs() < 1e-12);
        // Welch by hand (see stats::tests): t = −√10, df = 100/29, p = 0.0419.
        let w = ab.welch.unwrap();
        assert!((w.t + 10f64.sqrt()).abs() < 1e-12 && (w.df - 100.0 / 29.0).abs() < 1e-12);
        assert!((w.p - 0.041_915).abs() < 1e-5);
        // The bootstrap's resamples of three values each: every difference lies in [−0.6, −0.1].
        let [lo, hi] = ab.bootstrap_ci95;
        assert!((-0.6..=-0.1).contains(&lo) && lo < -1.0 / 3.0 && -1.0 / 3.0 < hi && hi <= -0.1);
        assert_eq!(
            table(vec![
                t.configs[0].result.clone(),
                t.configs[1].result.clone()
            ])
            .comparisons[0],
            *ab
        );
        // Pooled: 6 of 30 episodes; Wilson by hand: centre (0.2 + z²/60) / (1 + z²/30),
        // half z·√(0.16/30 + z²/3600) / (1 + z²/30) = [0.0951, 0.3731].
        assert_eq!(
            (a.success_pooled.successes, a.success_pooled.episodes),
            (6, 30)
        );
        let [lo, hi] = a.success_pooled.wilson_ci95;
        assert!(
            (lo - 0.0951).abs() < 1e-4 && (hi - 0.3731).abs() < 1e-4,
            "{lo} {hi}"
        );
        // Across three seeds the t-interval of a is 0.2 ± 0.248: cut at 0.
        assert_eq!(a.success_rate.ci95[0], 0.0);
        assert!((a.success_rate.ci95[1] - (0.2 + 4.302_653 * 0.1 / 3f64.sqrt())).abs() < 1e-4);
        // One seed: no t-test, no CI.
        assert!(t.comparisons[1].welch.is_none());
        assert!(t.configs[2].success_rate.ci95[0].is_nan());
        let text = render(&t);
        assert!(
            text.contains("20.00 ± 10.00") && text.contains("a − b") && text.contains("0.0419"),
            "{text}"
        );
        let json = serde_json::to_value(&t).unwrap();
        assert_eq!(json["configs"][0]["success_per_seed"][1], 0.2);
    }
}
