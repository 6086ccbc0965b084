//! `learner pendulum | bench` (the distributed `train` loop comes with the replay service).

use anyhow::{bail, Result};
use clap::{Parser, Subcommand};
use common::config::learner::Algo;
use learner::{bench, pendulum};
use tch::Device;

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
    /// Gradient steps per second with a flat 520-dimensional observation.
    Bench {
        #[arg(long, default_value_t = 300)]
        steps: usize,
        #[arg(long)]
        json: bool,
    },
}

fn parse_device(s: &str) -> Result<Device> {
    match s {
        "cpu" => Ok(Device::Cpu),
        "cuda" => Ok(Device::cuda_if_available()).and_then(|d| {
            if d == Device::Cpu { bail!("--device cuda: no CUDA device available") } else { Ok(d) }
        }),
        other => match other.strip_prefix("cuda:").and_then(|n| n.parse().ok()) {
            Some(n) => Ok(Device::Cuda(n)),
            None => bail!("unknown device `{other}` (cpu, cuda or cuda:N)"),
        },
    }
}

fn main() -> Result<()> {
    tracing_subscriber::fmt()
        .with_env_filter(tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "info".into()))
        .with_writer(std::io::stderr)
        .init();
    let cli = Cli::parse();
    let device = parse_device(&cli.device)?;
    tch::set_num_threads(cli.threads);
    match cli.command {
        Command::Pendulum { steps, seed, algo, json } => {
            let report = pendulum::train_and_evaluate(pendulum::zoo_config(algo, seed, steps), device)?;
            if json {
                println!("{}", serde_json::to_string(&report)?);
            } else {
                println!(
                    "{} seed {}: mean_return {:.1} ± {:.1} after {} steps, {:.0} s",
                    report.algo, report.seed, report.mean_return, report.std_return, report.steps, report.wall_seconds
                );
            }
        }
        Command::Bench { steps, json } => {
            let flat = bench::flat(steps, device)?;
            let mut out = serde_json::to_value(&flat)?;
            out["device"] = format!("{device:?}").into();
            out["threads"] = cli.threads.into();
            // Call site of the octree benchmark (learner/src/octree_bench.rs, written separately):
            // merge the JSON fields of `octree_bench::run(device)` into `out` here once it exists.
            if json {
                println!("{out}");
            } else {
                println!("{}", serde_json::to_string_pretty(&out)?);
            }
        }
    }
    Ok(())
}
