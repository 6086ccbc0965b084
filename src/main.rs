//! `lunar-grasp`: runs distributed grasping training on this machine and reports its status.

#[cfg(feature = "experiment")]
mod experiment;
#[cfg(feature = "experiment")]
mod final_eval;
mod interrupt;
mod launch;
mod perception_build;
mod run_summary;
mod status;
mod supervisor;

use std::path::PathBuf;
use std::time::Duration;

use anyhow::Result;
use clap::{Parser, Subcommand};
use transport::auth::ClientOptions;
use transport::grpc::{GrpcReplayAdmin, GrpcStatusClient};
use types::config::auth::AuthConfig;
use types::config::train::TrainConfig;

/// The quick preset: a whole run in about 8 minutes on a 2-core machine.
const QUICK: &str = include_str!("../configs/quick.toml");

#[derive(Parser)]
#[command(
    version,
    about = "Distributed actor-learner training for vision-based lunar rock grasping"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// A local training run: replay, learner and actor processes on this machine.
    Train {
        /// Run config (TOML); default: the embedded quick preset (configs/quick.toml).
        #[arg(long)]
        config: Option<PathBuf>,
        /// Actor processes (overrides run.actors).
        #[arg(long)]
        actors: Option<usize>,
        /// Run id (overrides run.run_id): namespaces services, ports and the run directory.
        #[arg(long)]
        run_id: Option<String>,
        /// Seed of the run (overrides run.seed and learner.seed): a run id alone does not
        /// change the seeds.
        #[arg(long)]
        seed: Option<u64>,
        /// Continue from the run's checkpoints.
        #[arg(long)]
        resume: bool,
        /// iceoryx2 (shared memory) or grpc.
        #[arg(long, default_value = "iceoryx2")]
        transport: String,
        /// Learner device: cpu or cuda.
        #[arg(long, default_value = "cpu")]
        device: String,
        /// No progress bar.
        #[arg(long)]
        quiet: bool,
        /// Build the perception network of an `estimated_state` config from scratch first
        /// (datasets, pre-training, the aggregation round; `[perception_build]`) into
        /// runs/<id>/perception/, then train the policy on it instead of the config's
        /// `env.vision.perception` file. Finished stages are kept: the same command continues
        /// an interrupted build.
        #[arg(long)]
        build_perception: bool,
    },
    #[cfg(feature = "experiment")]
    /// Every config × seed as a local run (a few at a time; a second call resumes), then a
    /// comparison table: per config the final evaluation's success rate and mean reward over
    /// seeds (mean ± sample std, 95% CI); per pair the difference in success (bootstrap 95% CI,
    /// Welch's t-test p-value); learning curves (mean ± std) as PNG.
    ///
    /// Runs are `<config stem>-s<seed>` under --out; finished runs (trained to the end, final
    /// evaluation logged) are not run again, half-done ones continue with --resume. Writes
    /// experiment.txt, experiment.json and plots/ there.
    Experiment {
        /// Run configs (TOML), comma-separated; each file's stem names its runs.
        #[arg(long, value_delimiter = ',', required = true)]
        configs: Vec<PathBuf>,
        /// Seeds per config: run.seed + 0, 1, ..., N - 1 (learner.seed likewise).
        #[arg(long, default_value_t = 3)]
        seeds: u64,
        /// Scale runs to K environment steps: total_timesteps = K; when K is below a config's
        /// total, learning_starts, eval_every (keeping the number of evaluations), log_every,
        /// checkpoint_every and env.curriculum.persistent_interval shrink by the same factor.
        #[arg(long, value_name = "K")]
        steps: Option<u64>,
        /// Runs at once (default: max(1, cores / 2)).
        #[arg(long)]
        parallel: Option<usize>,
        /// Print the result (or, with --dry-run, the plan) as JSON.
        #[arg(long)]
        json: bool,
        /// Directory of the runs and the results.
        #[arg(long, default_value = "runs/experiment")]
        out: PathBuf,
        /// Print the plan (runs, configs, seeds, steps, state) and exit.
        #[arg(long)]
        dry_run: bool,
        /// iceoryx2 (shared memory) or grpc.
        #[arg(long, default_value = "iceoryx2")]
        transport: String,
        /// Learner device: cpu or cuda.
        #[arg(long, default_value = "cpu")]
        device: String,
        /// `estimated_state` configs build each run's perception network from scratch first
        /// (`train --build-perception`, seeded by the run's seed; `[perception_build]`).
        #[arg(long)]
        build_perception: bool,
        /// Evaluate each trained run's last policy with `actor eval` (final protocol, the
        /// thesis' rules) on this many episodes, and compare those; 0: compare the runs' last
        /// in-training evaluations (`run.eval_episodes` each).
        #[arg(long, default_value_t = 200)]
        eval_episodes: u32,
        /// First episode seed of the final evaluation (the same episodes for every run).
        #[arg(long, default_value_t = 7_000_000)]
        eval_seed: u64,
    },
    /// Fresh bearer tokens, one file per role (`<role>.token`, mode 0600, 64 hex characters
    /// from the operating system's generator), and the variables that hand them to the
    /// service and to each role's clients.
    Tokens {
        /// Directory to write into (created).
        #[arg(long, default_value = "secrets")]
        dir: PathBuf,
        /// Roles, comma-separated: actor, evaluator, learner, operator, robot; `shm` adds the
        /// shared-memory secret of an iceoryx2 run (`shm.secret`).
        #[arg(long, value_delimiter = ',', default_value = "actor,learner,operator")]
        roles: Vec<String>,
        /// Replace existing token files (the service takes a rotated file without a restart).
        #[arg(long)]
        force: bool,
    },
    /// The training status of a run, as a table or JSON.
    Status {
        #[arg(
            long,
            default_value = "http://127.0.0.1:50051",
            env = "LUNAR_GRASP_ENDPOINT"
        )]
        endpoint: String,
        /// A local run's directory (runs/<id>): its endpoint instead of --endpoint, and its
        /// operator token (secrets/operator.token) unless --token-file is given.
        #[arg(long)]
        run: Option<PathBuf>,
        #[arg(long)]
        json: bool,
        /// Refresh every second.
        #[arg(long)]
        watch: bool,
        /// File holding the replay service's bearer token (else the operator's,
        /// $LUNAR_GRASP_OPERATOR_TOKEN_FILE or $LUNAR_GRASP_OPERATOR_TOKEN, else the shared
        /// $LUNAR_GRASP_TOKEN_FILE or $LUNAR_GRASP_TOKEN).
        #[arg(long)]
        token_file: Option<PathBuf>,
        /// CA certificate (PEM) of an `https://` endpoint (else $LUNAR_GRASP_TLS_CA).
        #[arg(long)]
        tls_ca: Option<PathBuf>,
    },
}

fn main() -> Result<()> {
    types::logging::init("warn");
    match Cli::parse().command {
        Command::Train {
            config,
            actors,
            run_id,
            seed,
            resume,
            transport,
            device,
            quiet,
            build_perception,
        } => {
            let cfg = match config {
                Some(p) => TrainConfig::load(&p)?,
                None => TrainConfig::parse(QUICK)?,
            };
            let opts = launch::LaunchOptions {
                actors,
                run_id,
                seed,
                resume,
                transport,
                device,
                quiet,
                summary: true,
                build_perception,
            };
            let end = launch::train(cfg, &opts)?;
            if let Some(code) = end.exit_code {
                std::process::exit(code);
            }
            if !end.killed.is_empty() {
                std::process::exit(1);
            }
        }
        #[cfg(feature = "experiment")]
        Command::Experiment {
            configs,
            seeds,
            steps,
            parallel,
            json,
            out,
            dry_run,
            transport,
            device,
            build_perception,
            eval_episodes,
            eval_seed,
        } => {
            let stopped = experiment::run(&experiment::ExperimentOptions {
                configs,
                seeds,
                steps,
                parallel,
                out,
                json,
                dry_run,
                transport,
                device,
                build_perception,
                final_eval: (eval_episodes > 0).then_some(final_eval::FinalEval {
                    episodes: eval_episodes,
                    seed: eval_seed,
                }),
            })?;
            if let Some(code) = stopped {
                std::process::exit(code);
            }
        }
        Command::Tokens { dir, roles, force } => write_tokens(&dir, &roles, force)?,
        Command::Status {
            endpoint,
            run,
            json,
            watch,
            token_file,
            tls_ca,
        } => {
            let endpoint = match &run {
                Some(dir) => std::fs::read_to_string(dir.join("endpoint"))?
                    .trim()
                    .to_string(),
                None => endpoint,
            };
            // A local run's own operator token (`lunar-grasp train` writes it).
            let run_token = run
                .map(|dir| launch::secrets_dir(&dir).join("operator.token"))
                .filter(|f| f.exists());
            let token_file = token_file.or(run_token);
            let auth = AuthConfig {
                token_file,
                tls_ca,
                ..Default::default()
            };
            // An explicit --token-file wins over the operator's own token.
            let role = auth
                .token_file
                .is_none()
                .then_some(types::config::auth::Role::Operator);
            let opts = ClientOptions::load(&auth, role)?;
            let mut client = GrpcStatusClient::connect_with(&endpoint, &opts)?;
            let mut replay = GrpcReplayAdmin::connect_with(&endpoint, &opts)?;
            loop {
                let s = client.get()?;
                // The replay service's own counters (not part of the learner's status).
                let replay_stats = replay.info().ok();
                if json {
                    let mut v = status::to_json(&s);
                    if let Some(r) = replay_stats {
                        let sorted = |m: std::collections::HashMap<String, u64>| {
                            serde_json::json!(m
                                .into_iter()
                                .collect::<std::collections::BTreeMap<_, _>>())
                        };
                        v["auth_refused"] = r.auth_refused.into();
                        v["permission_denied"] = sorted(r.permission_denied);
                        v["refused_by_limit"] = sorted(r.refused_by_limit);
                        v["replay_frame_bytes"] = r.frame_bytes.into();
                        v["replay_max_bytes"] = r.max_bytes.into();
                        v["open_insert_streams"] = r.open_insert_streams.into();
                    }
                    println!("{v}");
                } else {
                    if watch {
                        print!("\x1b[2J\x1b[H");
                    }
                    print!("{}", status::to_table(&s));
                    if let Some(r) = replay_stats {
                        print!("{}", status::replay_counters_table(&r));
                    }
                }
                if !watch {
                    break;
                }
                std::thread::sleep(Duration::from_secs(1));
            }
        }
    }
    Ok(())
}

/// `lunar-grasp tokens`: a token file per role (and with `shm`, the shared-memory secret of
/// an iceoryx2 run); refuses to overwrite one without `force`.
fn write_tokens(dir: &std::path::Path, roles: &[String], force: bool) -> Result<()> {
    use transport::auth::Token;
    use transport::shm::seal::SECRET_FILE_ENV;
    use types::config::auth::Role;
    let shm = roles.iter().any(|r| r.trim() == "shm");
    let roles: Vec<Role> = roles
        .iter()
        .filter(|r| r.trim() != "shm")
        .map(|name| {
            Role::ALL
                .into_iter()
                .find(|r| r.name() == name.trim())
                .ok_or_else(|| {
                    anyhow::anyhow!(
                        "--roles: unknown role `{name}` (actor, evaluator, learner, operator, robot, shm)"
                    )
                })
        })
        .collect::<Result<_>>()?;
    std::fs::create_dir_all(dir).map_err(|e| anyhow::anyhow!("--dir {}: {e}", dir.display()))?;
    let fresh = |file: &std::path::Path| {
        anyhow::ensure!(
            force || !file.exists(),
            "{} exists (--force replaces it)",
            file.display()
        );
        Ok(())
    };
    for role in &roles {
        let file = dir.join(format!("{}.token", role.name()));
        fresh(&file)?;
        Token::generate()?.write(&file)?;
    }
    println!("# the service (replay serve) accepts each token for its role only:");
    for role in &roles {
        let file = std::fs::canonicalize(dir.join(format!("{}.token", role.name())))?;
        println!("export {}={}", role.env().0, file.display());
    }
    if shm {
        let file = dir.join("shm.secret");
        fresh(&file)?;
        transport::shm::RunSecret::generate()?.write(&file)?;
        println!(
            "# every process of an iceoryx2 run (replay, learner, actors) needs the same secret:"
        );
        println!(
            "export {SECRET_FILE_ENV}={}",
            std::fs::canonicalize(&file)?.display()
        );
    }
    println!("# each client reads its own role's variable (or --token-file FILE)");
    Ok(())
}
