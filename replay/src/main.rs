//! `replay serve | bench | memory | soak`.

use std::path::PathBuf;

use anyhow::{Context, Result};
use clap::{Parser, Subcommand, ValueEnum};
use replay::bench::FrameChoice;
use types::config::replay::TransportKind;

#[derive(Parser)]
#[command(
    name = "replay",
    about = "Replay-buffer service for distributed actor-learner training"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Clone, Copy, ValueEnum)]
enum Transport {
    Iceoryx2,
    Grpc,
    Both,
}

impl From<Transport> for TransportKind {
    fn from(t: Transport) -> Self {
        match t {
            Transport::Iceoryx2 => TransportKind::Iceoryx2,
            Transport::Grpc => TransportKind::Grpc,
            Transport::Both => TransportKind::Both,
        }
    }
}

#[derive(Subcommand)]
enum Command {
    /// Run the service until SIGTERM / Ctrl-C (then write a checkpoint if configured).
    Serve {
        /// TOML file with a [replay] table (or the table's fields at top level).
        #[arg(long)]
        config: Option<PathBuf>,
        /// gRPC listen address (overrides the config), e.g. 0.0.0.0:50051.
        #[arg(long)]
        listen: Option<String>,
        /// Prometheus `/metrics` address (overrides the config), e.g. 127.0.0.1:9464.
        #[arg(long)]
        metrics_listen: Option<String>,
        /// Allows a `--metrics-listen` beyond loopback, e.g. 0.0.0.0:9464 inside a container
        /// network (`/metrics` has no token; sets `replay.metrics_allow_remote`).
        #[arg(long)]
        metrics_allow_remote: bool,
        /// Data path for actors and learner; gRPC always serves stats, checkpoints,
        /// weights and training status.
        #[arg(long, value_enum)]
        transport: Option<Transport>,
        /// Restore from and checkpoint into this directory.
        #[arg(long)]
        checkpoint_dir: Option<PathBuf>,
        /// Namespace of the iceoryx2 services (overrides the config).
        #[arg(long)]
        run_id: Option<String>,
        /// Table capacity (overrides the config).
        #[arg(long)]
        capacity: Option<usize>,
        /// Rate limiter minimum size (overrides the config).
        #[arg(long)]
        min_size_to_sample: Option<u64>,
        /// Rate limiter samples per insert, 0 = MinSize only (overrides the config).
        #[arg(long)]
        samples_per_insert: Option<f64>,
        /// Rate limiter error buffer (overrides the config).
        #[arg(long)]
        error_buffer: Option<f64>,
        /// Seconds between periodic checkpoints, 0 = off (overrides the config).
        #[arg(long)]
        checkpoint_every_s: Option<u64>,
        /// Seconds of silence after which an actor without an open stream or live node
        /// counts as gone (overrides the config).
        #[arg(long)]
        actor_timeout_s: Option<u64>,
        /// File holding the bearer token every client must send (overrides
        /// `replay.auth.token_file`; else $LUNAR_GRASP_TOKEN_FILE or $LUNAR_GRASP_TOKEN).
        #[arg(long)]
        token_file: Option<PathBuf>,
    },
    /// The standard gRPC health check (`grpc.health.v1`) of a running service: exit status 0
    /// when it answers SERVING (the containers' healthcheck).
    Health {
        #[arg(long, default_value = "http://127.0.0.1:50051")]
        addr: String,
        /// The service asked about: "" is the whole server.
        #[arg(long, default_value = transport::grpc::server::HEALTH_SERVICE)]
        service: String,
        #[arg(long, default_value_t = 3.0)]
        timeout_s: f64,
    },
    /// End-to-end throughput with actor threads and one learner thread.
    Bench {
        #[arg(long, value_enum, default_value = "iceoryx2")]
        transport: Transport,
        #[arg(long, default_value_t = 4)]
        actors: usize,
        #[arg(long, default_value_t = 3.0)]
        seconds: f64,
        /// What each frame carries: an octree (`--leaves`), a coloured point cloud
        /// (`--points`), or flat state (`vision_fast`'s 18 values: proprioception, the
        /// perception's estimate, the privileged state).
        #[arg(long, value_enum, default_value = "octree")]
        frame: FrameChoice,
        /// Occupied octree leaves per frame (~300 for the default observation).
        #[arg(long, default_value_t = 300)]
        leaves: usize,
        /// Points per point-cloud frame (`env.vision.points`).
        #[arg(long, default_value_t = 1024)]
        points: usize,
        #[arg(long, default_value_t = 100)]
        episode_len: u32,
        #[arg(long, default_value_t = 64)]
        batch_size: usize,
        #[arg(long, default_value_t = 50_199)]
        port: u16,
        /// Learner's simulated gradient-step time while sample latency is measured.
        #[arg(long, default_value_t = 3.0)]
        learner_step_ms: f64,
        /// Transitions per second each actor thread sends (0: as fast as it can).
        #[arg(long, default_value_t = 0.0)]
        actor_rate: f64,
        /// gRPC: the learner's frame cache of its sample stream, MiB (0: none; as
        /// `replay.sample_frame_cache_mib`, whose default this is).
        #[arg(long, default_value_t = 256)]
        frame_cache_mib: u32,
        /// gRPC: the service's insert-stream threads' nice (as `replay.grpc_ingest_nice`,
        /// whose default this is).
        #[arg(long, default_value_t = 10)]
        grpc_ingest_nice: i32,
        #[arg(long)]
        json: bool,
    },
    /// Resident memory of a full table, and checkpoint write/restore times.
    Memory {
        #[arg(long, default_value_t = 50_000)]
        items: usize,
        #[arg(long, default_value_t = 300)]
        leaves: usize,
        #[arg(long, default_value_t = 100)]
        episode_len: u32,
        #[arg(long)]
        checkpoint_dir: Option<PathBuf>,
        #[arg(long)]
        json: bool,
    },
    /// Bounded load test on loopback: `replay serve` as a child, actors and a learner over
    /// gRPC; memory, throughput and queue depths every interval, and their summary.
    Soak {
        #[command(flatten)]
        args: replay::soak::SoakArgs,
        /// Print the report as JSON instead of a table.
        #[arg(long)]
        json: bool,
        /// Also write the JSON report to this file.
        #[arg(long)]
        out: Option<PathBuf>,
    },
}

fn main() -> Result<()> {
    types::malloc::keep_freed_memory();
    types::logging::init("info");
    // Before anything else: SIGHUP's default would end the service without a checkpoint.
    transport::auth::rotation::handle_sighup()?;
    match Cli::parse().command {
        Command::Serve {
            config,
            listen,
            metrics_listen,
            metrics_allow_remote,
            transport,
            checkpoint_dir,
            run_id,
            capacity,
            min_size_to_sample,
            samples_per_insert,
            error_buffer,
            checkpoint_every_s,
            actor_timeout_s,
            token_file,
        } => {
            let mut c = replay::serve::load_config(config.as_deref())?;
            // Each flag given replaces the config's field of its name.
            macro_rules! set {
                ($($field:ident),*) => {
                    $(if let Some(v) = $field {
                        c.$field = v.into();
                    })*
                };
            }
            set!(
                listen,
                metrics_listen,
                transport,
                run_id,
                capacity,
                min_size_to_sample,
                error_buffer,
                checkpoint_every_s,
                actor_timeout_s
            );
            if let Some(v) = samples_per_insert {
                // An explicit per-insert ratio replaces a run config's per-episode one.
                (c.samples_per_insert, c.samples_per_episode) = (v, 0.0);
            }
            if let Some(v) = token_file {
                c.auth.token_file = Some(v);
            }
            c.metrics_allow_remote |= metrics_allow_remote;
            let dir = checkpoint_dir.or_else(|| {
                (!c.checkpoint_dir.is_empty()).then(|| PathBuf::from(&c.checkpoint_dir))
            });
            let running = replay::serve::start(c, dir)?;
            tracing::info!("replay service ready");
            running.wait_for_signal()?;
            running.shutdown()?;
        }
        Command::Health {
            addr,
            service,
            timeout_s,
        } => {
            let timeout = std::time::Duration::try_from_secs_f64(timeout_s)
                .with_context(|| format!("--timeout-s {timeout_s}"))?;
            transport::grpc::health::check(&addr, &service, timeout)?;
            println!("{addr}: {service:?} SERVING");
        }
        Command::Bench {
            transport,
            actors,
            seconds,
            frame,
            leaves,
            points,
            episode_len,
            batch_size,
            port,
            learner_step_ms,
            actor_rate,
            frame_cache_mib,
            grpc_ingest_nice,
            json,
        } => {
            let args = replay::bench::BenchArgs {
                transport: transport.into(),
                actors,
                seconds,
                frames: frame.kind(leaves, points),
                episode_len,
                batch_size,
                port,
                learner_step_ms,
                actor_rate,
                frame_cache_mib,
                grpc_ingest_nice,
            };
            let r = replay::bench::run(&args)?;
            if json {
                println!("{}", serde_json::to_string(&r)?);
            } else {
                println!("{r:#?}");
            }
        }
        Command::Memory {
            items,
            leaves,
            episode_len,
            checkpoint_dir,
            json,
        } => {
            let r = replay::bench::memory(items, leaves, episode_len, checkpoint_dir.as_deref())?;
            if json {
                println!("{}", serde_json::to_string(&r)?);
            } else {
                println!("{r:#?}");
            }
        }
        Command::Soak { args, json, out } => {
            let r = replay::soak::run(&args)?;
            let text = serde_json::to_string(&r)?;
            if let Some(path) = out {
                std::fs::write(&path, &text)
                    .with_context(|| format!("write {}", path.display()))?;
            }
            if json {
                println!("{text}");
            } else {
                print!("{}", replay::soak::render(&r));
            }
        }
    }
    Ok(())
}
