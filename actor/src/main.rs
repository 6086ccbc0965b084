//! `actor`: the lunar grasping simulator's command line (the streaming actor comes later as
//! `actor run`).

use std::path::{Path, PathBuf};
use std::time::Instant;

use actor::env::GraspEnv;
use actor::scripted;
use anyhow::Context;
use clap::{Parser, Subcommand};
use rand::{Rng, SeedableRng};
use types::config::env::{EnvConfig, EvalProtocol};
use types::config::replay::TransportKind;
use types::config::train::TrainConfig;
use types::obs::ACTION_DIM;

#[derive(Parser)]
#[command(version, about = "Headless lunar grasping simulator")]
struct Cli {
    /// Run config (TOML; the simulator reads its `[env.*]` sections); defaults to the thesis values.
    #[arg(long, global = true)]
    config: Option<PathBuf>,
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// One environment on one thread, random actions, the full observation pipeline.
    Bench {
        #[arg(long, default_value_t = 1000)]
        steps: u64,
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Print one JSON object instead of text.
        #[arg(long)]
        json: bool,
    },
    /// The privileged scripted grasping policy over seeded episodes.
    Scripted {
        #[arg(long, default_value_t = 50)]
        episodes: u32,
        /// With `observation = "estimated_state"`: aim at the rock where the perception
        /// network estimates it instead of its true position (perception's effect on grasping).
        #[arg(long)]
        perceived: bool,
        /// As for `eval`.
        #[arg(long, default_value = "final")]
        protocol: EvalProtocol,
        #[arg(long, default_value_t = 0)]
        seed: u64,
        #[arg(long)]
        json: bool,
    },
    /// Stream transitions to the replay service, acting with the newest published policy.
    Run {
        #[arg(long, default_value_t = 0)]
        actor_id: u32,
        /// Overrides `replay.transport` (iceoryx2 or grpc).
        #[arg(long)]
        transport: Option<TransportKind>,
        /// Overrides `replay.endpoint` (gRPC, `http://host:port`).
        #[arg(long)]
        endpoint: Option<String>,
        /// Stop after this many environment steps (default: until SIGTERM).
        #[arg(long)]
        max_steps: Option<u64>,
        /// Be the periodic evaluator instead (deterministic policy, fixed seeds, every
        /// `run.eval_every` steps; results to the training status), streaming nothing.
        #[arg(long)]
        evaluator: bool,
        /// File holding the replay service's bearer token (overrides the config; else the
        /// role's own, `replay.auth.roles.actor` / `.evaluator` or
        /// $LUNAR_GRASP_ACTOR_TOKEN[_FILE] / $LUNAR_GRASP_EVALUATOR_TOKEN[_FILE], else the
        /// shared `replay.auth.token_file`, $LUNAR_GRASP_TOKEN_FILE or $LUNAR_GRASP_TOKEN).
        #[arg(long)]
        token_file: Option<PathBuf>,
    },
    /// Evaluate a policy export (or a learner checkpoint directory) over seeded episodes with
    /// deterministic actions (the policy's mean) and the initial persistent penalty.
    Eval {
        #[arg(long, required_unless_present = "random")]
        checkpoint: Option<PathBuf>,
        /// Uniform random actions instead of a policy (the baseline to compare against).
        #[arg(long)]
        random: bool,
        /// `final`: the full lift height `lift_height_max` whatever the lift mode, no
        /// single-object focus, the thesis' arm-stuck rule (20 steps under pi/32 rad) whatever
        /// the config relaxed (the thesis' final figures, over 200 episodes; the report's
        /// `differs_from_thesis` names every other task rule the config changed). `periodic`: the
        /// training curriculum as configured; here a fresh one (zero success rate, so a dynamic
        /// lift requires `lift_height_min`).
        #[arg(long, default_value = "final")]
        protocol: EvalProtocol,
        #[arg(long, default_value_t = 200)]
        episodes: u32,
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Actions sampled from the policy's distribution (seeded by `--seed`, no further
        /// noise) instead of its mean: SB3's `evaluate_policy(deterministic=False)`.
        #[arg(long, conflicts_with = "random")]
        stochastic: bool,
        #[arg(long)]
        json: bool,
    },
    /// Frames labelled with the privileged object state (oracle and random behaviour, the
    /// config's task and randomisation, octrees or, for a point-cloud perception network, point
    /// clouds) for `learner pretrain-perception`.
    Dataset {
        #[arg(long, default_value_t = 20000)]
        frames: usize,
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Environments collecting at once, one thread each (seeds seed, seed + 1, ...).
        #[arg(long, default_value_t = 1)]
        workers: usize,
        /// Fraction of episodes in which the oracle aims where the configured perception
        /// network (`observation = "estimated_state"`) puts the rock: the frames its errors
        /// lead to, for training its successor.
        #[arg(long, default_value_t = 0.0)]
        perceived_fraction: f64,
        #[arg(long)]
        out: PathBuf,
    },
    /// Serve a trained policy over gRPC (`lunar_grasp.v1.Policy`): a robot's RGB-D frame, camera
    /// pose and joint state in, the simulator actor's action out (docs/wire.md). Tokens as for
    /// the replay service (`[replay.auth]`; the `robot` role, $LUNAR_GRASP_ROBOT_TOKEN_FILE).
    ServePolicy {
        /// A policy export, or a learner checkpoint directory; `--config` must be its run's.
        #[arg(long)]
        checkpoint: PathBuf,
        #[arg(long, default_value = "127.0.0.1:50061")]
        listen: std::net::SocketAddr,
        /// Prometheus `/metrics` on this address (no token: loopback unless
        /// --metrics-allow-remote).
        #[arg(long)]
        metrics_listen: Option<std::net::SocketAddr>,
        #[arg(long)]
        metrics_allow_remote: bool,
        /// Sessions held at once; a new one beyond forgets the least recently used.
        #[arg(long, default_value_t = 64)]
        max_sessions: usize,
        /// A session's previous frame older than this (ms) is not stacked with the next:
        /// the stack restarts as after a reset.
        #[arg(long, default_value_t = 2000)]
        max_frame_age_ms: u64,
        /// File holding the token robots present (else `[replay.auth]` and the environment).
        #[arg(long)]
        token_file: Option<PathBuf>,
    },
    /// Latency of `serve-policy` per Act (p50 / p99, stages broken down): the server on
    /// loopback, the simulator's frames sent one after another. One core: `taskset -c 0`.
    BenchServe {
        #[arg(long)]
        checkpoint: PathBuf,
        #[arg(long, default_value_t = 500)]
        requests: usize,
        #[arg(long, default_value_t = 20)]
        warmup: usize,
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Frames of another camera resolution, WIDTHxHEIGHT (same field of view): the server
        /// resamples them to the training camera's.
        #[arg(long, value_parser = parse_size)]
        camera: Option<(usize, usize)>,
        #[arg(long)]
        json: bool,
    },
    /// A policy's episodes written as a robot would send them to `serve-policy` (depth,
    /// colour, intrinsics, camera pose, joints, gripper) beside the simulator actor's actions.
    Record {
        #[arg(long)]
        checkpoint: PathBuf,
        #[arg(long, default_value_t = 2)]
        episodes: u32,
        /// Steps recorded per episode at most.
        #[arg(long, default_value_t = 20)]
        steps: u32,
        #[arg(long, default_value_t = 0)]
        seed: u64,
        #[arg(long)]
        out: PathBuf,
    },
    /// PNG pictures of what the agent sees after a reset.
    Render {
        #[arg(long, default_value_t = 0)]
        seed: u64,
        #[arg(long, default_value = "pictures")]
        out: PathBuf,
    },
}

fn load_config(path: Option<&Path>) -> anyhow::Result<TrainConfig> {
    match path {
        None => Ok(TrainConfig::parse("")?),
        Some(p) => TrainConfig::load(p),
    }
}

/// CPU time this process has run (s), from the scheduler's ns counter: robust to other
/// processes sharing the cores, unlike wall time.
fn cpu_seconds() -> Option<f64> {
    let ns = procfs::process::Process::myself()
        .ok()?
        .schedstat()
        .ok()?
        .sum_exec_runtime;
    Some(ns as f64 * 1e-9)
}

/// Resident set size of this process (MB).
fn rss_mb() -> Option<f64> {
    let kb = procfs::process::Process::myself()
        .ok()?
        .status()
        .ok()?
        .vmrss?;
    Some(kb as f64 / 1024.0)
}

fn bench(cfg: EnvConfig, steps: u64, seed: u64, json: bool) -> anyhow::Result<serde_json::Value> {
    let rss_before = rss_mb().unwrap_or(0.0);
    let mut env = GraspEnv::new(cfg, seed)?;
    let rss_env = rss_mb().unwrap_or(0.0);
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed ^ 0x5eed);
    let (mut episodes, mut reset_ms) = (0u64, 0.0f64);
    env.timings = Default::default();
    let start = Instant::now();
    let cpu_start = cpu_seconds().unwrap_or(0.0);
    for _ in 0..steps {
        let action: [f32; ACTION_DIM] = std::array::from_fn(|_| rng.random_range(-1.0..1.0));
        let r = env.step(action);
        if r.terminated || r.truncated {
            let t = Instant::now();
            env.reset(None);
            reset_ms += t.elapsed().as_secs_f64() * 1e3;
            episodes += 1;
        }
    }
    let wall = start.elapsed().as_secs_f64();
    let cpu = cpu_seconds().unwrap_or(0.0) - cpu_start;
    let t = env.timings;
    let per = |ms: f64| ms / steps.max(1) as f64;
    let value = serde_json::json!({
        "steps": steps,
        "episodes": episodes,
        "wall_s": wall,
        "steps_per_sec": steps as f64 / wall,
        "cpu_s": cpu,
        "steps_per_cpu_sec": if cpu > 0.0 { steps as f64 / cpu } else { 0.0 },
        "breakdown_ms": {
            "physics": per(t.physics_ms),
            "ik": per(t.ik_ms),
            "render": per(t.render_ms),
            "pointcloud": per(t.pointcloud_ms),
            "octree": per(t.octree_ms),
            "perception": per(t.perception_ms),
            "reset": per(reset_ms),
        },
        "physics_substeps_per_step": (env.config().physics.agent_step / env.config().physics.dt).round(),
        "rss_mb": rss_mb().unwrap_or(0.0),
        "env_mb": rss_env - rss_before,
    });
    if !json {
        tracing::info!("{value}");
    }
    Ok(value)
}

fn main() -> anyhow::Result<()> {
    types::logging::init("info");
    // Before anything else: SIGHUP (nothing to reload here) must never end the process.
    transport::auth::rotation::handle_sighup()?;
    let cli = Cli::parse();
    let train_cfg = load_config(cli.config.as_deref())?;
    let cfg = train_cfg.env.clone();
    match cli.command {
        Command::Run {
            actor_id,
            transport,
            endpoint,
            max_steps,
            evaluator,
            token_file,
        } => {
            use types::config::auth::Role;
            let mut auth = train_cfg.replay.auth.clone();
            // An explicit --token-file wins over the role's own token.
            let role = match (&token_file, evaluator) {
                (Some(_), _) => None,
                (None, true) => Some(Role::Evaluator),
                (None, false) => Some(Role::Actor),
            };
            if token_file.is_some() {
                auth.token_file = token_file;
            }
            transport::auth::set_client_defaults(transport::auth::ClientOptions::load(
                &auth, role,
            )?);
            let endpoint = endpoint.unwrap_or_else(|| train_cfg.replay.endpoint.clone());
            let route = (
                transport.unwrap_or(train_cfg.replay.transport),
                endpoint.as_str(),
            );
            let stop = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
            for sig in [signal_hook::consts::SIGTERM, signal_hook::consts::SIGINT] {
                signal_hook::flag::register(sig, stop.clone())?;
            }
            if evaluator {
                actor::run::evaluate_loop(&train_cfg, route, &stop)?;
            } else {
                actor::run::run(&train_cfg, route, actor_id, max_steps, &stop)?;
            }
        }
        Command::Eval {
            checkpoint,
            random,
            protocol,
            episodes,
            seed,
            stochastic,
            json,
        } => {
            tch::set_num_threads(1);
            let mut acting = actor::run::ActingPolicy::for_run(&train_cfg, seed, 0.0)?;
            if let Some(c) = checkpoint.filter(|_| !random) {
                acting.load_file(&c).context(
                    "--checkpoint (evaluate a run's policy with its own config: runs/ID/config.toml)",
                )?;
            }
            let mut env = GraspEnv::new(cfg, seed)?;
            let start = Instant::now();
            let report = actor::evaluate::evaluate(&mut env, protocol, episodes, seed, |env, _| {
                acting
                    .act(env.observation(), !stochastic)
                    .unwrap_or_else(|e| panic!("policy inference: {e:#}"))
            });
            let mut v = serde_json::to_value(&report)?;
            v["deterministic"] = (!stochastic).into();
            v["wall_s"] = start.elapsed().as_secs_f64().into();
            print_report(&v, json)?;
        }
        Command::Bench { steps, seed, json } => {
            print_report(&bench(cfg, steps, seed, json)?, json)?;
        }
        Command::Scripted {
            episodes,
            perceived,
            protocol,
            seed,
            json,
        } => {
            if perceived
                && cfg.vision.observation != types::config::vision::ObservationKind::EstimatedState
            {
                anyhow::bail!("--perceived needs env.vision.observation = \"estimated_state\"");
            }
            let mut env = GraspEnv::new(cfg, seed)?;
            let start = Instant::now();
            let report = scripted::evaluate(&mut env, protocol, episodes, seed, perceived);
            let mut v = serde_json::to_value(&report)?;
            v["wall_s"] = start.elapsed().as_secs_f64().into();
            print_report(&v, json)?;
        }
        Command::Dataset {
            frames,
            seed,
            workers,
            perceived_fraction,
            out,
        } => {
            let start = Instant::now();
            let data = actor::dataset::collect(&cfg, frames, seed, workers, perceived_fraction)?;
            data.save(&out)?;
            // Leaves per octree, or points per cloud.
            let elements: usize = data
                .visuals
                .iter()
                .map(|v| match v {
                    types::obs::Visual::Octree(o) => o.keys.len(),
                    types::obs::Visual::Points(c) => c.len(),
                    types::obs::Visual::None => 0,
                })
                .sum();
            let size_name = match data.visual_kind() {
                Some(types::config::vision::ObservationKind::PointCloud) => "mean_points",
                _ => "mean_leaves",
            };
            let mut report = serde_json::json!({
                "frames": data.len(),
                "out": out,
                "wall_s": start.elapsed().as_secs_f64(),
            });
            report[size_name] = (elements as f64 / data.len().max(1) as f64).into();
            print_report(&report, false)?;
        }
        Command::ServePolicy {
            checkpoint,
            listen,
            metrics_listen,
            metrics_allow_remote,
            max_sessions,
            max_frame_age_ms,
            token_file,
        } => {
            if let Some(addr) = metrics_listen.filter(|a| !a.ip().is_loopback()) {
                if !metrics_allow_remote {
                    anyhow::bail!(
                        "--metrics-listen {addr}: /metrics asks no token; listen on loopback or \
                         pass --metrics-allow-remote"
                    );
                }
            }
            let mut train_cfg = train_cfg;
            if token_file.is_some() {
                train_cfg.replay.auth.token_file = token_file;
            }
            actor::serve::serve(
                &train_cfg,
                actor::serve::ServeOptions {
                    checkpoint,
                    listen,
                    metrics_listen,
                    limits: actor::serve::engine::SessionLimits {
                        max_sessions,
                        max_frame_age: std::time::Duration::from_millis(max_frame_age_ms),
                    },
                },
            )?;
        }
        Command::BenchServe {
            checkpoint,
            requests,
            warmup,
            seed,
            camera,
            json,
        } => {
            let v = actor::serve::bench::bench(
                &train_cfg,
                &checkpoint,
                requests,
                warmup,
                seed,
                camera,
            )?;
            print_report(&v, json)?;
        }
        Command::Record {
            checkpoint,
            episodes,
            steps,
            seed,
            out,
        } => {
            tch::set_num_threads(1);
            let mut acting = actor::run::ActingPolicy::for_run(&train_cfg, seed, 0.0)?;
            acting.load_file(&checkpoint).context("--checkpoint")?;
            let mut env = GraspEnv::new(cfg, seed)?;
            let frames = actor::record::record(&mut env, &mut acting, episodes, steps, seed, &out)?;
            print_report(&serde_json::json!({ "frames": frames, "out": out }), false)?;
        }
        Command::Render { seed, out } => {
            std::fs::create_dir_all(&out).with_context(|| format!("creating {}", out.display()))?;
            let mut env = GraspEnv::new(cfg, seed)?;
            env.reset(Some(seed));
            let scene = env.scene();
            let camera = env.camera().clone();
            // A separate stream for the pictures' noise, so rendering does not disturb the episode.
            let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
            let files =
                actor::vision::write_pictures(env.vision_mut(), &scene, &camera, &mut rng, &out)?;
            for f in files {
                println!("{}", f.display());
            }
        }
    }
    Ok(())
}

/// `640x480` -> (640, 480).
fn parse_size(s: &str) -> Result<(usize, usize), String> {
    let (w, h) = s
        .split_once('x')
        .ok_or_else(|| format!("{s}: expected WIDTHxHEIGHT"))?;
    let parse = |v: &str| v.parse::<usize>().map_err(|e| format!("{s}: {e}"));
    Ok((parse(w)?, parse(h)?))
}

/// One JSON line with `--json`, indented JSON for a reader otherwise.
fn print_report(v: &serde_json::Value, json: bool) -> anyhow::Result<()> {
    if json {
        println!("{v}");
    } else {
        println!("{}", serde_json::to_string_pretty(v)?);
    }
    Ok(())
}
