//! `replay bench`: end-to-end throughput through the real clients and servers, with actor
//! threads inserting synthetic transitions (octree, point-cloud or flat state frames) and one
//! learner thread sampling batches.
//! `replay memory`: resident memory of a full table, and checkpoint write/restore times.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::Result;
use prost::Message;
use serde::Serialize;
use transport::grpc::{GrpcBatchSource, GrpcTransitionSink};
use transport::shm::{ShmBatchSource, ShmOptions, ShmTransitionSink};
use transport::{BatchSource, TransitionSink};
use types::config::replay::{ReplayConfig, TransportKind};
use types::obs::Transition;
use types::stats::percentile;
use types::synthetic::{FrameKind, SyntheticActor};
use types::wire::{encode_transition, TransitionEncoder};

use crate::procfs::rss_mb;

#[derive(Clone, Debug)]
pub struct BenchArgs {
    pub transport: TransportKind,
    pub actors: usize,
    pub seconds: f64,
    pub frames: FrameKind,
    pub episode_len: u32,
    pub batch_size: usize,
    pub port: u16,
    /// Simulated gradient-step time of the learner while sample latency is measured.
    pub learner_step_ms: f64,
    /// Transitions per second each actor sends; 0: as fast as it can.
    pub actor_rate: f64,
    /// gRPC: the learner's sample-stream frame cache, MiB (0: none).
    pub frame_cache_mib: u32,
    /// `replay.grpc_ingest_nice` of the service.
    pub grpc_ingest_nice: i32,
}

#[derive(Debug, Serialize)]
pub struct BenchReport {
    pub transport: String,
    pub actors: usize,
    pub seconds: f64,
    /// What each frame carries, e.g. `octree, 300 leaves`.
    pub frame: String,
    /// Octree frames: occupied leaves per frame (0 for the other kinds).
    pub leaves_per_frame: usize,
    /// Encoded size of one transition with all its frames (obs stack + next frame).
    pub transition_bytes_full: usize,
    /// Mean encoded size on the wire with frame de-duplication.
    pub transition_bytes_wire: usize,
    /// Over the whole run: half of it with the learner sampling as fast as it can.
    pub inserts_per_sec: f64,
    /// While the learner samples one batch per `learner_step_ms` (second half).
    pub inserts_per_sec_paced: f64,
    pub batches_per_sec: f64,
    pub batch_size: usize,
    /// Latency of `sample` while the learner spends `learner_step_ms` per gradient step
    /// (batches come from the prefetch queues).
    pub learner_step_ms: f64,
    /// Each actor's send rate (0: unpaced).
    pub actor_rate: f64,
    pub frame_cache_mib: u32,
    pub grpc_ingest_nice: i32,
    pub sample_p50_ms: f64,
    pub sample_p99_ms: f64,
    pub replay_size: u64,
    pub rejected_by_reason: std::collections::HashMap<String, u64>,
    pub rss_mb: f64,
}

/// A pool of one actor's transitions, replayed with fresh episode ids (cheap `Arc` clones).
fn pool(actor: u32, frames: FrameKind, episode_len: u32) -> Vec<Transition> {
    let mut a = SyntheticActor::with_frames(actor, 11, frames, episode_len);
    (0..2 * episode_len).map(|_| a.next_transition()).collect()
}

pub fn run(args: &BenchArgs) -> Result<BenchReport> {
    let run_id = format!("bench-{}", std::process::id());
    let config = ReplayConfig {
        capacity: 50_000,
        min_size_to_sample: 1_000,
        samples_per_insert: 0.0,
        prefetch_batch_size: args.batch_size,
        listen: format!("127.0.0.1:{}", args.port),
        endpoint: format!("http://127.0.0.1:{}", args.port),
        transport: args.transport,
        run_id: run_id.clone(),
        max_actors: args.actors.max(1),
        grpc_ingest_nice: args.grpc_ingest_nice,
        ..Default::default()
    };
    let secret = transport::shm::RunSecret::generate()?;
    let server = crate::serve::start_with_secret(config.clone(), None, Some(secret.clone()))?;
    let shm_opts = ShmOptions::new(&run_id, config.max_actors, secret);
    let stop = Arc::new(AtomicBool::new(false));
    let ep_len = args.episode_len;
    let sample_full = pool(0, args.frames, ep_len);
    let transition_bytes_full = encode_transition(&sample_full[1], false).encoded_len();
    let mut enc = TransitionEncoder::new();
    let wire_total: usize = sample_full
        .iter()
        .map(|t| enc.encode(t).encoded_len())
        .sum();
    let transition_bytes_wire = wire_total / sample_full.len();

    let mut actors = Vec::new();
    for a in 0..args.actors {
        let (stop, transport, endpoint, opts, frames, rate) = (
            stop.clone(),
            args.transport,
            config.endpoint.clone(),
            shm_opts.clone(),
            args.frames,
            args.actor_rate,
        );
        actors.push(std::thread::spawn(move || -> Result<u64> {
            let transitions = pool(a as u32, frames, ep_len);
            let mut sink: Box<dyn TransitionSink> = match transport {
                TransportKind::Grpc => Box::new(GrpcTransitionSink::connect(&endpoint)?),
                _ => Box::new(ShmTransitionSink::connect(&opts, a as u32)?),
            };
            let mut sent = 0u64;
            let mut cycle = 0u64;
            let started = Instant::now();
            while !stop.load(Ordering::Relaxed) {
                for t in &transitions {
                    let mut t = t.clone();
                    t.episode_id += cycle * 2;
                    sink.send(&t)?;
                    sent += 1;
                    if rate > 0.0 {
                        let due = started + Duration::from_secs_f64(sent as f64 / rate);
                        std::thread::sleep(due.saturating_duration_since(Instant::now()));
                    }
                }
                cycle += 1;
            }
            Ok(sent)
        }));
    }
    let learner = {
        let core = server.core.clone();
        let (stop, transport, endpoint, opts, n, min_size) = (
            stop.clone(),
            args.transport,
            config.endpoint.clone(),
            shm_opts.clone(),
            args.batch_size,
            config.min_size_to_sample,
        );
        let frame_cache_mib = args.frame_cache_mib;
        let (half, step) = (
            Duration::from_secs_f64(args.seconds / 2.0),
            Duration::from_secs_f64(args.learner_step_ms / 1e3),
        );
        std::thread::spawn(move || -> Result<(u64, Vec<f64>, Duration, f64)> {
            let mut source: Box<dyn BatchSource> = match transport {
                TransportKind::Grpc => {
                    let mut s = GrpcBatchSource::connect(&endpoint)?;
                    s.frame_cache_mib = frame_cache_mib;
                    Box::new(s)
                }
                _ => Box::new(ShmBatchSource::connect(&opts, 4)?),
            };
            // Leaves its waits when the run ends (actors stopped before the table filled).
            source.set_stop(stop.clone());
            // The first batch waits for min_size_to_sample; time from then on.
            source
                .sample(n)
                .map_err(|e| match e.is::<transport::Stopped>() {
                    true => anyhow::anyhow!(
                        "the table never held the {min_size} transitions sampling needs within \
                     the run: raise --seconds or --actor-rate"
                    ),
                    false => e,
                })?;
            // Phase 1: as fast as possible (throughput).
            let start = Instant::now();
            let mut batches = 0u64;
            while start.elapsed() < half && !stop.load(Ordering::Relaxed) {
                let b = source.sample(n)?;
                anyhow::ensure!(b.len() == n, "batch of {} instead of {n}", b.len());
                batches += 1;
            }
            let throughput_time = start.elapsed();
            // Phase 2: paced like a learner doing gradient steps (latency).
            let (paced, inserted0) = (Instant::now(), core.total_inserted());
            let mut lat = Vec::new();
            while !stop.load(Ordering::Relaxed) {
                let t = Instant::now();
                let b = source.sample(n)?;
                lat.push(t.elapsed().as_secs_f64() * 1e3);
                anyhow::ensure!(b.len() == n, "batch of {} instead of {n}", b.len());
                let busy = Instant::now();
                while busy.elapsed() < step {
                    std::hint::spin_loop();
                }
            }
            let paced_rate =
                (core.total_inserted() - inserted0) as f64 / paced.elapsed().as_secs_f64();
            Ok((batches, lat, throughput_time, paced_rate))
        })
    };
    let start = Instant::now();
    let inserted0 = server.core.total_inserted();
    std::thread::sleep(Duration::from_secs_f64(args.seconds));
    let inserted = server.core.total_inserted() - inserted0;
    let elapsed = start.elapsed().as_secs_f64();
    let rss = rss_mb();
    stop.store(true, Ordering::Relaxed);
    for a in actors {
        a.join().map_err(|_| anyhow::anyhow!("actor panicked"))??;
    }
    let (batches, mut lat, learn_time, inserts_per_sec_paced) = learner
        .join()
        .map_err(|_| anyhow::anyhow!("learner panicked"))??;
    lat.sort_by(|a, b| a.total_cmp(b));
    let end = server.core.stats();
    server.shutdown()?;
    Ok(BenchReport {
        transport: format!("{:?}", args.transport).to_lowercase(),
        actors: args.actors,
        seconds: elapsed,
        frame: args.frames.to_string(),
        leaves_per_frame: match args.frames {
            FrameKind::Octree { leaves } => leaves,
            _ => 0,
        },
        transition_bytes_full,
        transition_bytes_wire,
        inserts_per_sec: inserted as f64 / elapsed,
        inserts_per_sec_paced,
        batches_per_sec: batches as f64 / learn_time.as_secs_f64(),
        batch_size: args.batch_size,
        learner_step_ms: args.learner_step_ms,
        actor_rate: args.actor_rate,
        frame_cache_mib: args.frame_cache_mib,
        grpc_ingest_nice: args.grpc_ingest_nice,
        sample_p50_ms: percentile(&lat, 50.0),
        sample_p99_ms: percentile(&lat, 99.0),
        replay_size: end.size,
        rejected_by_reason: end.rejected_by_reason,
        rss_mb: rss,
    })
}

/// `--frame` of `replay bench` and `replay soak`: what a synthetic transition's frames carry.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum FrameChoice {
    /// An octree of `--leaves` occupied leaves.
    Octree,
    /// A coloured point cloud of `--points` points.
    Points,
    /// Flat state: `vision_fast`'s 18 values (proprioception, the perception's estimate, the
    /// privileged state).
    State,
}

impl FrameChoice {
    pub fn kind(self, leaves: usize, points: usize) -> FrameKind {
        match self {
            Self::Octree => FrameKind::Octree { leaves },
            Self::Points => FrameKind::Points { points },
            Self::State => FrameKind::ESTIMATED_STATE,
        }
    }
}

#[derive(Debug, Serialize)]
pub struct MemoryReport {
    pub items: u64,
    pub leaves_per_frame: usize,
    pub frames: u64,
    pub frame_payload_mb: f64,
    pub rss_before_mb: f64,
    pub rss_full_mb: f64,
    pub checkpoint_write_s: Option<f64>,
    pub checkpoint_restore_s: Option<f64>,
    pub checkpoint_mb: Option<f64>,
}

/// Fills a table through the insert path (encode, decode, validate, store) and measures
/// resident memory; with `checkpoint_dir`, also writes and restores a checkpoint.
pub fn memory(
    items: usize,
    leaves: usize,
    episode_len: u32,
    checkpoint_dir: Option<&std::path::Path>,
) -> Result<MemoryReport> {
    let rss_before_mb = rss_mb();
    let config = ReplayConfig {
        capacity: items,
        min_size_to_sample: 1,
        samples_per_insert: 0.0,
        ..Default::default()
    };
    let core = crate::core::Core::new(config.clone());
    let mut actor = SyntheticActor::new(0, 5, leaves, episode_len);
    let mut enc = TransitionEncoder::new();
    for seq in 0..items as u64 {
        let req = proto::v1::InsertRequest {
            seq,
            transitions: vec![enc.encode(&actor.next_transition())],
        };
        let resp = core.insert(&req, transport::backend::Wait::Never, "");
        anyhow::ensure!(
            resp.rejections.is_empty(),
            "rejected: {:?}",
            resp.rejections
        );
    }
    let stats = core.stats();
    let rss_full_mb = rss_mb();
    let (mut w_s, mut r_s, mut mb) = (None, None, None);
    if let Some(dir) = checkpoint_dir {
        let w = crate::checkpoint::write(&core, dir)?;
        w_s = Some(w.seconds);
        mb = Some(w.bytes as f64 / (1 << 20) as f64);
        drop(core);
        let fresh = crate::core::Core::new(config);
        let (n, s) = crate::checkpoint::restore(&fresh, dir)?
            .ok_or_else(|| anyhow::anyhow!("no checkpoint written"))?;
        anyhow::ensure!(n == items as u64, "restored {n} of {items}");
        r_s = Some(s);
    }
    Ok(MemoryReport {
        items: stats.size,
        leaves_per_frame: leaves,
        frames: stats.frames,
        frame_payload_mb: stats.frame_bytes as f64 / (1 << 20) as f64,
        rss_before_mb,
        rss_full_mb,
        checkpoint_write_s: w_s,
        checkpoint_restore_s: r_s,
        checkpoint_mb: mb,
    })
}
