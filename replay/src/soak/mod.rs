//! `replay soak`: a bounded load test on loopback. `replay serve` runs as a child process;
//! light actor threads stream synthetic transitions through the real gRPC insert sink and
//! subscribe to weights; a learner thread samples as the rate limiter allows and publishes
//! weights periodically. Every interval the service's memory, threads, descriptors, stats
//! and the clients' queues are recorded; the report holds the rows and their summary.

mod clients;
pub mod flood;
mod poll;
pub mod report;
mod service;
mod table;

use std::path::PathBuf;
use std::sync::atomic::Ordering;
use std::sync::Arc;
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use anyhow::Result;
use serde::Serialize;

use crate::procfs;
use clients::{ClientConfig, Shared};
use poll::{poll, Prev};
pub use report::{Row, Summary};
use service::{Service, ServiceConfig};
pub use table::render;

/// `replay soak` options (also the report's record of what ran).
#[derive(Clone, Debug, Serialize, clap::Args)]
pub struct SoakArgs {
    #[arg(long, default_value_t = 64)]
    pub actors: usize,
    /// Seconds from the clients' start to the end, filling the table included.
    #[arg(long = "duration", default_value_t = 600.0)]
    pub duration_s: f64,
    /// Seconds between rows.
    #[arg(long = "interval", default_value_t = 5.0)]
    pub interval_s: f64,
    /// Transitions per second per actor.
    #[arg(long, default_value_t = 20.0)]
    pub rate: f64,
    /// What each frame carries (as `replay bench --frame`).
    #[arg(long, value_enum, default_value = "octree")]
    pub frame: crate::bench::FrameChoice,
    /// Occupied octree leaves per frame.
    #[arg(long, default_value_t = 300)]
    pub leaves: usize,
    /// Points per point-cloud frame.
    #[arg(long, default_value_t = 1024)]
    pub points: usize,
    #[arg(long, default_value_t = 100)]
    pub episode_len: u32,
    #[arg(long, default_value_t = 64)]
    pub batch_size: usize,
    /// Learner's simulated gradient-step time per batch.
    #[arg(long, default_value_t = 0.0)]
    pub learner_step_ms: f64,
    #[arg(long, default_value_t = 20_000)]
    pub capacity: usize,
    #[arg(long, default_value_t = 1_000)]
    pub min_size_to_sample: u64,
    /// Rate limiter samples per insert (0: MinSize only).
    #[arg(long, default_value_t = 2.0)]
    pub samples_per_insert: f64,
    #[arg(long, default_value_t = 6_400.0)]
    pub error_buffer: f64,
    /// Seconds between weight publishes (0: none).
    #[arg(long = "weights-interval", default_value_t = 2.0)]
    pub weights_interval_s: f64,
    /// Size of each published weights blob.
    #[arg(long, default_value_t = 2048)]
    pub weights_kib: usize,
    /// Service port on 127.0.0.1 (0: a free one).
    #[arg(long, default_value_t = 0)]
    pub port: u16,
    /// The `replay` binary to start as the service (default: this one).
    #[arg(long)]
    pub replay_bin: Option<PathBuf>,
    /// Also flood the service with this many insert streams sending the largest requests it
    /// admits, never waiting for acknowledgements (`soak::flood`); the report then holds the
    /// service's resident memory beside its bound.
    #[arg(long, default_value_t = 0)]
    pub flood: usize,
    /// The table's byte budget, `replay.max_bytes`, in MiB.
    #[arg(long, default_value_t = 4096)]
    pub max_bytes_mib: u64,
}

#[derive(Debug, Serialize)]
pub struct SoakReport {
    pub args: SoakArgs,
    pub offered_inserts_per_sec: f64,
    /// Why the run ended early (the service exited), if it did.
    pub service_exit: Option<String>,
    pub last_error: Option<String>,
    pub summary: Summary,
    /// With `--flood`: what it sent and the memory bound the service's RSS is held to.
    pub flood: Option<FloodReport>,
    pub rows: Vec<Row>,
}

#[derive(Debug, Serialize)]
pub struct FloodReport {
    pub streams: usize,
    pub sent_mib: f64,
    pub refused_streams: u64,
    pub acknowledged_requests: u64,
    /// `transport::grpc::server::memory_bound` of the service's config, beside its RSS before
    /// the flood began.
    pub memory_bound_mib: f64,
    pub rss_before_mib: f64,
    /// The service's `refused_by_limit` at the end.
    pub refused_by_limit: std::collections::BTreeMap<String, u64>,
}

fn check(a: &SoakArgs) -> Result<()> {
    let positive = |v: f64| v.is_finite() && v > 0.0;
    anyhow::ensure!(
        (1..=1024).contains(&a.actors),
        "--actors must be in 1..=1024"
    );
    anyhow::ensure!(positive(a.duration_s), "--duration must be > 0 seconds");
    anyhow::ensure!(positive(a.interval_s), "--interval must be > 0 seconds");
    anyhow::ensure!(
        positive(a.rate) && a.rate <= 10_000.0,
        "--rate must be in (0, 10000]"
    );
    anyhow::ensure!(a.batch_size >= 1, "--batch-size must be >= 1");
    anyhow::ensure!(
        a.learner_step_ms.is_finite() && a.learner_step_ms >= 0.0,
        "--learner-step-ms must be >= 0"
    );
    anyhow::ensure!(
        a.weights_interval_s.is_finite() && a.weights_interval_s >= 0.0,
        "--weights-interval must be >= 0 seconds"
    );
    anyhow::ensure!(
        a.weights_kib < 64 * 1024,
        "--weights-kib must be below 64 MiB"
    );
    Ok(())
}

/// Stops the clients when the run ends early (an error or a panic in the reporter).
struct StopClients(Arc<Shared>);
impl Drop for StopClients {
    fn drop(&mut self) {
        self.0.stop_actors.store(true, Ordering::Relaxed);
        self.0.stop_learner.store(true, Ordering::Relaxed);
    }
}

/// Joins the threads that finish within `timeout`; the rest (a learner blocked on the rate
/// limiter once the actors stopped) are left to end with the process.
fn join_within(threads: Vec<JoinHandle<()>>, timeout: Duration) -> usize {
    let deadline = Instant::now() + timeout;
    while Instant::now() < deadline && threads.iter().any(|t| !t.is_finished()) {
        std::thread::sleep(Duration::from_millis(20));
    }
    let mut left = 0;
    for t in threads {
        if t.is_finished() {
            let _ = t.join();
        } else {
            left += 1;
        }
    }
    left
}

pub fn run(args: &SoakArgs) -> Result<SoakReport> {
    check(args)?;
    // Every client uses the same (absent) credential: room for all of them.
    let streams = (args.actors + args.flood).clamp(96, 4096);
    let limits = types::config::replay::ReplayConfig {
        max_bytes: args.max_bytes_mib << 20,
        max_insert_streams: streams,
        max_insert_streams_per_credential: streams,
        ..Default::default()
    };
    let mut svc = Service::start(&ServiceConfig {
        limits: limits.clone(),
        binary: args.replay_bin.clone(),
        port: args.port,
        capacity: args.capacity,
        min_size_to_sample: args.min_size_to_sample,
        samples_per_insert: args.samples_per_insert,
        error_buffer: args.error_buffer,
    })?;
    let config = Arc::new(ClientConfig {
        endpoint: svc.endpoint.clone(),
        rate: args.rate,
        frames: args.frame.kind(args.leaves, args.points),
        episode_len: args.episode_len,
        batch_size: args.batch_size,
        learner_step: Duration::from_secs_f64(args.learner_step_ms / 1e3),
        weights_interval: Duration::from_secs_f64(args.weights_interval_s),
        weights_bytes: args.weights_kib << 10,
    });
    let shared = Arc::new(Shared::new(args.actors));
    let stop_guard = StopClients(shared.clone());
    let learner = clients::spawn_learner(config.clone(), shared.clone())?;
    let mut actors = Vec::with_capacity(args.actors);
    for id in 0..args.actors {
        actors.push(clients::spawn_actor(
            config.clone(),
            shared.clone(),
            id as u32,
            args.actors,
        )?);
    }
    tracing::info!(
        actors = args.actors,
        rate = args.rate,
        "soak clients started"
    );

    let rss_before_mib = procfs::sample(Some(svc.pid())).map_or(0.0, |s| s.rss_mb);
    let flood = match args.flood {
        0 => None,
        streams => Some(flood::Flood::start(flood::FloodConfig {
            endpoint: svc.endpoint.clone(),
            client: transport::auth::ClientOptions::default(),
            streams,
            first_actor_id: args.actors as u32 + 1000,
            request_bytes: limits.insert_message_bytes() - (64 << 10),
        })?),
    };
    let start = Instant::now();
    let mut prev = Prev {
        t: 0.0,
        inserted: 0,
        batches: 0,
        replay_cpu_s: procfs::sample(Some(svc.pid())).map_or(0.0, |s| s.cpu_s),
        clients_cpu_s: procfs::sample(None).map_or(0.0, |s| s.cpu_s),
        per_actor: Default::default(),
    };
    let (mut rows, mut latencies, mut poll_errors) = (Vec::new(), Vec::new(), 0u64);
    let mut service_exit = None;
    let mut k = 1u32;
    loop {
        let tick = (args.interval_s * k as f64).min(args.duration_s);
        let due = start + Duration::from_secs_f64(tick);
        while Instant::now() < due && service_exit.is_none() {
            std::thread::sleep((due - Instant::now()).min(Duration::from_millis(200)));
            service_exit = svc.exited();
        }
        if let Some(why) = &service_exit {
            tracing::error!("{why}: ending the soak early");
            break;
        }
        k += 1;
        match poll(&mut svc, &shared, &mut prev, start, args.batch_size) {
            Ok((mut row, lat)) => {
                row.errors += poll_errors;
                tracing::info!(
                    "t {:.0} s: size {}, {:.0} inserts/s, {:.0} samples/s, rss {:.1} MiB, \
                     {} threads, {} fds, {} pending acks, errors {}",
                    row.t_s,
                    row.table_size,
                    row.inserts_per_sec,
                    row.samples_per_sec,
                    row.replay_rss_mib,
                    row.replay_threads,
                    row.replay_fds,
                    row.pending_acks,
                    row.errors
                );
                latencies.extend(lat);
                rows.push(row);
            }
            Err(e) => {
                poll_errors += 1;
                tracing::warn!("stats poll failed: {e:#}");
            }
        }
        if tick >= args.duration_s {
            break;
        }
    }

    let flood = flood.map(|f| {
        let c = &f.counters;
        let report = FloodReport {
            streams: args.flood,
            sent_mib: f.sent_bytes() as f64 / (1u64 << 20) as f64,
            refused_streams: c.refused.load(Ordering::Relaxed),
            acknowledged_requests: c.acknowledged.load(Ordering::Relaxed),
            memory_bound_mib: transport::grpc::server::memory_bound(&limits) as f64
                / (1u64 << 20) as f64,
            rss_before_mib,
            refused_by_limit: svc
                .stats()
                .map(|s| s.refused_by_limit.into_iter().collect())
                .unwrap_or_default(),
        };
        f.stop();
        report
    });
    // Actors first, while the learner still drains the rate limiter (their sinks flush).
    shared.stop_actors.store(true, Ordering::Relaxed);
    let stuck_actors = join_within(actors, Duration::from_secs(10));
    shared.stop_learner.store(true, Ordering::Relaxed);
    drop(stop_guard);
    svc.stop(Duration::from_secs(5));
    let stuck = stuck_actors + join_within(vec![learner], Duration::from_secs(2));
    if stuck > 0 {
        tracing::debug!("{stuck} client threads still blocked at the end; left to exit");
    }
    let last_error = shared
        .last_error
        .lock()
        .unwrap_or_else(|p| p.into_inner())
        .clone();
    Ok(SoakReport {
        summary: report::summarize(&rows, args.capacity as u64, &latencies),
        args: args.clone(),
        offered_inserts_per_sec: args.actors as f64 * args.rate,
        service_exit,
        last_error,
        flood,
        rows,
    })
}
