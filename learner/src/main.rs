//! `learner train | pendulum | bench | plot | summary | init-policy | …`.

use anyhow::Result;
use clap::{Parser, Subcommand};
use std::path::PathBuf;

use learner::{bench, pendulum};
use types::config::learner::Algo;
use types::config::replay::TransportKind;
use types::config::train::TrainConfig;

#[derive(Parser)]
#[command(about = "TQC / SAC / TD3 learner on libtorch")]
struct Cli {
    /// `cpu`, `cuda` or `cuda:N`.
    #[arg(long, global = true, default_value = "cpu")]
    device: String,
    /// Torch intra-op threads.
    #[arg(long, global = true, default_value_t = 2)]
    threads: i32,
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Train on Pendulum-v1 with rl-baselines3-zoo's hyperparameters, then evaluate 10 episodes.
    Pendulum {
        #[arg(long, default_value_t = 20_000)]
        steps: u64,
        #[arg(long, default_value_t = 0)]
        seed: u64,
        #[arg(long, default_value = "tqc")]
        algo: Algo,
        /// Print the report as JSON.
        #[arg(long)]
        json: bool,
    },
    /// The distributed learner: batches from the replay service, weights to the actors.
    Train {
        /// Run config (TOML); default: the thesis configuration.
        #[arg(long)]
        config: Option<PathBuf>,
        /// Overrides `replay.endpoint` (the replay service's gRPC address).
        #[arg(long)]
        endpoint: Option<String>,
        /// Overrides `replay.transport` for batches and weights (iceoryx2 or grpc).
        #[arg(long)]
        transport: Option<TransportKind>,
        /// Continue from the run's last checkpoint.
        #[arg(long)]
        resume: bool,
        /// Checkpoint directory (default: runs/<run_id>/checkpoints/learner).
        #[arg(long)]
        checkpoint_dir: Option<PathBuf>,
        /// TensorBoard / CSV directory (default: runs/<run_id>/tb).
        #[arg(long)]
        log_dir: Option<PathBuf>,
        /// At the end, wait up to this many seconds for the evaluator's report on the final
        /// weights (`lunar-grasp train` sets it when it starts an evaluator).
        #[arg(long, default_value_t = 0)]
        await_evaluation_s: u64,
    },
    /// Gradient steps per second (flat 520-dimensional observation and octree observations)
    /// and the octree extractor's forward / backward times.
    Bench {
        #[arg(long, default_value_t = 300)]
        steps: usize,
        /// Full octree TQC gradient steps to time (0: skip).
        #[arg(long, default_value_t = 20)]
        octree_steps: usize,
        /// Also time `--config-steps` gradient steps of the agent this run config builds
        /// (its extractors, asymmetric critic, teacher and batch size) on synthetic frames of
        /// its observation's shape.
        #[arg(long, value_name = "FILE")]
        config: Option<PathBuf>,
        #[arg(long, default_value_t = 50)]
        config_steps: usize,
        #[arg(long)]
        json: bool,
        /// Only write the octree benchmark's 128 octrees (batch 64 x 2 frames, frame-major)
        /// with each frame's proprioception to this JSON file, for
        /// scripts/ocnn_octree_bench.py, then exit without benchmarking.
        #[arg(long, value_name = "PATH")]
        dump_octrees: Option<PathBuf>,
    },
    /// Pre-trains the PointNet encoder on synthetic shapes (sphere, box, cylinder, cone, torus,
    /// slab; nothing downloaded) and writes its weights for `extractor.pretrained`.
    PretrainPointnet {
        /// Output safetensors file.
        #[arg(long)]
        out: PathBuf,
        #[arg(long, default_value_t = 2000)]
        steps: usize,
        #[arg(long, default_value_t = 32)]
        batch: usize,
        /// Points per cloud.
        #[arg(long, default_value_t = 256)]
        points: usize,
        /// XYZRGB input (pointnet with colour) instead of XYZ.
        #[arg(long)]
        colour: bool,
        #[arg(long, default_value_t = 0)]
        seed: u64,
        #[arg(long)]
        json: bool,
    },
    /// Trains the perception network (octree + proprioception -> object state) on frames from
    /// `actor dataset` and writes its weights for `env.vision.perception`.
    PretrainPerception {
        /// Labelled frames (`actor dataset --out`).
        #[arg(long)]
        data: PathBuf,
        /// Output safetensors file.
        #[arg(long)]
        out: PathBuf,
        #[arg(long, default_value_t = 6000)]
        steps: usize,
        #[arg(long, default_value_t = 64)]
        batch: usize,
        #[arg(long, default_value_t = 1e-3)]
        lr: f64,
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// The network's visual encoder: octree, pointnet or dp3 (point-cloud frames); the
        /// dataset's frames must be its input (`env.vision.perception_extractor` of `actor dataset`).
        #[arg(long, default_value = "octree")]
        extractor: types::config::vision::PerceptionExtractor,
    },
    /// Errors of trained perception weights on labelled frames they were not trained on.
    EvalPerception {
        #[arg(long)]
        weights: PathBuf,
        /// Labelled frames (`actor dataset --out`).
        #[arg(long)]
        data: PathBuf,
    },
    /// Learning curves (success rate, mean reward, stage rates) of one or more runs to PNG.
    Plot {
        /// Run directories (each holding progress.csv, e.g. runs/<id>/tb); several = seeds.
        #[arg(required = true)]
        runs: Vec<PathBuf>,
        #[arg(long, default_value = "plots")]
        out: PathBuf,
    },
    /// A freshly initialised policy export of the config's network (torch seeded by --seed):
    /// what `actor eval`, `actor record` and `actor serve-policy` load, before any training
    /// (smoke tests of the serving path).
    InitPolicy {
        #[arg(long)]
        config: PathBuf,
        #[arg(long, default_value_t = 0)]
        seed: i64,
        #[arg(long)]
        out: PathBuf,
    },
    /// Final evaluation figures of several runs (seeds) of one config: per run, mean ± std.
    Summary {
        /// Run directories (each holding progress.csv, e.g. runs/<id>/tb).
        #[arg(required = true)]
        runs: Vec<PathBuf>,
        #[arg(long)]
        json: bool,
    },
}

fn main() -> Result<()> {
    types::malloc::keep_freed_memory();
    types::logging::init("info");
    // Before anything else: SIGHUP (nothing to reload here) must never end the process.
    transport::auth::rotation::handle_sighup()?;
    let cli = Cli::parse();
    let device = learner::device::parse(&cli.device)?;
    tch::set_num_threads(cli.threads);
    match cli.command {
        Command::Pendulum {
            steps,
            seed,
            algo,
            json,
        } => {
            let report =
                pendulum::train_and_evaluate(pendulum::zoo_config(algo, seed, steps), device)?;
            if json {
                println!("{}", serde_json::to_string(&report)?);
            } else {
                println!(
                    "{} seed {}: mean_return {:.1} ± {:.1} after {} steps, {:.0} s",
                    report.algo,
                    report.seed,
                    report.mean_return,
                    report.std_return,
                    report.steps,
                    report.wall_seconds
                );
            }
        }
        Command::Train {
            config,
            endpoint,
            transport,
            resume,
            checkpoint_dir,
            log_dir,
            await_evaluation_s,
        } => {
            let cfg = match config {
                Some(p) => TrainConfig::load(&p)?,
                None => TrainConfig::parse("")?,
            };
            let endpoint = endpoint.unwrap_or_else(|| cfg.replay.endpoint.clone());
            let transport = transport.unwrap_or(cfg.replay.transport);
            let stop = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
            for sig in [signal_hook::consts::SIGTERM, signal_hook::consts::SIGINT] {
                signal_hook::flag::register(sig, stop.clone())?;
            }
            let defaults = learner::train::Paths::for_run(&cfg);
            let paths = learner::train::Paths {
                checkpoint: checkpoint_dir.unwrap_or(defaults.checkpoint),
                logs: log_dir.unwrap_or(defaults.logs),
            };
            let opts = learner::train::Options {
                transport,
                endpoint,
                device,
                resume,
                await_evaluation: std::time::Duration::from_secs(await_evaluation_s),
            };
            learner::train::train(&cfg, &paths, &opts, &stop)?;
        }
        Command::PretrainPointnet {
            out,
            steps,
            batch,
            points,
            colour,
            seed,
            json,
        } => {
            use learner::pointnet_pretrain::{pretrain_pointnet, PretrainConfig};
            let cfg = PretrainConfig {
                colour,
                steps,
                batch,
                points,
                seed,
                ..Default::default()
            };
            let t = std::time::Instant::now();
            let r = pretrain_pointnet(&cfg, &out)?;
            let report = serde_json::json!({
                "out": out.display().to_string(), "steps": steps, "seed": seed, "colour": colour,
                "initial_loss": r.initial_loss, "final_loss": r.final_loss,
                "test_accuracy": r.test_accuracy, "chance": 1.0 / learner::pointnet_pretrain::SHAPE_CLASSES as f64,
                "wall_seconds": t.elapsed().as_secs_f64(),
            });
            if json {
                println!("{report}");
            } else {
                println!(
                    "{}: loss {:.3} -> {:.3}, test accuracy {:.3} (chance {:.3}), {:.0} s",
                    out.display(),
                    r.initial_loss,
                    r.final_loss,
                    r.test_accuracy,
                    1.0 / learner::pointnet_pretrain::SHAPE_CLASSES as f64,
                    t.elapsed().as_secs_f64()
                );
            }
        }
        Command::PretrainPerception {
            data,
            out,
            steps,
            batch,
            lr,
            seed,
            extractor,
        } => {
            let t = std::time::Instant::now();
            let frames = nets::perception::PerceptionDataset::load(&data)?;
            let cfg = learner::perception::PerceptionTraining {
                steps,
                batch,
                lr,
                seed,
                extractor,
            };
            let report = learner::perception::pretrain(&frames, &cfg, &out)?;
            let mut v = serde_json::to_value(&report)?;
            (v["out"], v["wall_s"]) = (
                out.display().to_string().into(),
                t.elapsed().as_secs_f64().into(),
            );
            println!("{v}");
        }
        Command::EvalPerception { weights, data } => {
            let frames = nets::perception::PerceptionDataset::load(&data)?;
            let report = learner::perception::evaluate_weights(&weights, &frames)?;
            println!("{}", serde_json::to_value(&report)?);
        }
        Command::Plot { runs, out } => {
            for f in learner::plot::plot_runs(&runs, &out)? {
                println!("{}", f.display());
            }
        }
        Command::InitPolicy { config, seed, out } => {
            tch::manual_seed(seed);
            let cfg = TrainConfig::load(&config)?;
            let meta = nets::configured::policy_meta(&cfg)?;
            let policy = nets::policy::Policy::new(meta.clone(), tch::Device::Cpu)?;
            let bytes = nets::policy::export_policy(policy.var_store(), &meta)?;
            std::fs::write(&out, bytes)
                .map_err(|e| anyhow::anyhow!("--out {}: {e}", out.display()))?;
            println!("{}", out.display());
        }
        Command::Summary { runs, json } => {
            let summary = learner::summary::summarize(&runs)?;
            if json {
                println!("{}", serde_json::to_string(&summary)?);
            } else {
                print!("{}", learner::summary::render(&summary));
            }
        }
        Command::Bench {
            steps,
            octree_steps,
            config,
            config_steps,
            json,
            dump_octrees,
        } => {
            if let Some(path) = dump_octrees {
                let n = learner::octree_bench::dump_octrees(&path)?;
                eprintln!("{n} octrees written to {}", path.display());
                return Ok(());
            }
            let flat = bench::flat(steps, device)?;
            let mut out = serde_json::to_value(&flat)?;
            out["device"] = format!("{device:?}").into();
            out["threads"] = cli.threads.into();
            if let serde_json::Value::Object(extra) = learner::octree_bench::run(device)? {
                for (k, v) in extra {
                    out[k.as_str()] = v;
                }
            }
            if octree_steps > 0 {
                out["octree_steps_per_sec"] =
                    learner::octree_bench::octree_steps_per_sec(device, octree_steps)?.into();
            }
            if let Some(file) = config {
                let cfg = TrainConfig::load(&file)?;
                out["config"] = file.display().to_string().into();
                out["config_steps_per_sec"] =
                    learner::octree_bench::config_steps_per_sec(&cfg, device, config_steps)?.into();
            }
            if json {
                println!("{out}");
            } else {
                println!("{}", serde_json::to_string_pretty(&out)?);
            }
        }
    }
    Ok(())
}
