//! One report row: the service's stats and `/proc` figures, and the clients' counters.

use std::collections::HashMap;
use std::sync::atomic::Ordering;
use std::time::Instant;

use anyhow::Result;

use super::clients::Shared;
use super::report::Row;
use super::service::Service;
use crate::procfs;

/// Values of the previous poll that rates and deltas are computed from.
pub struct Prev {
    pub t: f64,
    pub inserted: u64,
    pub batches: u64,
    pub replay_cpu_s: f64,
    pub clients_cpu_s: f64,
    pub per_actor: HashMap<u32, u64>,
}

/// One row: the service's stats and /proc figures, the clients' counters.
pub fn poll(
    svc: &mut Service,
    shared: &Shared,
    prev: &mut Prev,
    start: Instant,
    batch_size: usize,
) -> Result<(Row, Vec<f64>)> {
    let stats = svc.stats()?;
    let t = start.elapsed().as_secs_f64();
    let dt = (t - prev.t).max(1e-3);
    let replay = procfs::sample(Some(svc.pid())).unwrap_or_default();
    let me = procfs::sample(None).unwrap_or_default();
    let batches = shared.batches.load(Ordering::Relaxed);
    let limiter = stats.rate_limiter.unwrap_or_default();
    let per_actor: HashMap<u32, u64> = stats
        .actors
        .iter()
        .map(|a| (a.actor_id, a.inserted))
        .collect();
    let actors_active = per_actor
        .iter()
        .filter(|(id, n)| prev.per_actor.get(id).is_none_or(|p| *n > p))
        .count();
    let published = shared.weights_published.load(Ordering::Relaxed);
    let stalest = shared
        .actors
        .iter()
        .map(|a| a.weights_version.load(Ordering::Relaxed))
        .min();
    let lat = shared.take_latencies();
    let row = Row {
        t_s: t,
        inserts_per_sec: stats.total_inserted.saturating_sub(prev.inserted) as f64 / dt,
        batches_per_sec: batches.saturating_sub(prev.batches) as f64 / dt,
        samples_per_sec: (batches.saturating_sub(prev.batches) * batch_size as u64) as f64 / dt,
        table_size: stats.size,
        frames: stats.frames,
        frame_mib: stats.frame_bytes as f64 / (1 << 20) as f64,
        replay_rss_mib: replay.rss_mb,
        replay_threads: replay.threads,
        replay_fds: replay.fds,
        replay_cpu_pct: (replay.cpu_s - prev.replay_cpu_s) / dt * 100.0,
        clients_rss_mib: me.rss_mb,
        clients_cpu_pct: (me.cpu_s - prev.clients_cpu_s) / dt * 100.0,
        blocked_inserts: limiter.blocked_inserts,
        blocked_samples: limiter.blocked_samples,
        prefetched: stats.prefetched_batches,
        pending_acks: shared
            .actors
            .iter()
            .map(|a| a.pending.load(Ordering::Relaxed))
            .sum(),
        max_pending_acks_per_actor: shared
            .actors
            .iter()
            .map(|a| a.max_pending.swap(0, Ordering::Relaxed))
            .max()
            .unwrap_or(0),
        actors_active,
        weights_published: published,
        weights_lag: published.saturating_sub(stalest.unwrap_or(0)),
        weights_latency_p50_ms: types::stats::percentile(&lat, 50.0),
        weights_latency_max_ms: types::stats::percentile(&lat, 100.0),
        errors: shared.actor_errors()
            + shared.learner_errors.load(Ordering::Relaxed)
            + stats.total_rejected,
        load_avg_1m: procfs::load_avg_1m().unwrap_or(f64::NAN),
    };
    *prev = Prev {
        t,
        inserted: stats.total_inserted,
        batches,
        replay_cpu_s: replay.cpu_s,
        clients_cpu_s: me.cpu_s,
        per_actor,
    };
    Ok((row, lat))
}
