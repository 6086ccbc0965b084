//! The soak's figures: one row per interval, and a verdict-free summary over the rows after
//! the table filled (RSS slope, throughput mean and spread, largest queues).

use serde::Serialize;
use types::stats::{self, percentile};

/// One reporting interval. Rates are over the interval; queue figures are the value at the
/// poll unless named `max_`.
#[derive(Clone, Debug, Default, Serialize)]
pub struct Row {
    /// End of the interval, seconds since the clients started.
    pub t_s: f64,
    pub inserts_per_sec: f64,
    pub batches_per_sec: f64,
    pub samples_per_sec: f64,
    pub table_size: u64,
    /// Distinct frames held, and their payload.
    pub frames: u64,
    pub frame_mib: f64,
    pub replay_rss_mib: f64,
    pub replay_threads: u64,
    pub replay_fds: u64,
    /// CPU of `replay serve` over the interval (100 = one core).
    pub replay_cpu_pct: f64,
    /// The soak process itself (all actor and learner clients).
    pub clients_rss_mib: f64,
    pub clients_cpu_pct: f64,
    /// Insert requests and sample requests waiting on the rate limiter in the service.
    pub blocked_inserts: u32,
    pub blocked_samples: u32,
    /// Batches in the service's prefetch queue.
    pub prefetched: u32,
    /// Transitions unacknowledged at the actors' sinks: sum now, and the most any one
    /// actor had during the interval.
    pub pending_acks: u64,
    pub max_pending_acks_per_actor: u64,
    /// Actors whose inserts the service counted during the interval.
    pub actors_active: usize,
    pub weights_published: u64,
    /// Versions between the newest published weights and the stalest actor's.
    pub weights_lag: u64,
    /// Publish-to-actor latency of the weights received during the interval.
    pub weights_latency_p50_ms: f64,
    pub weights_latency_max_ms: f64,
    /// Errors so far: client errors, rejected transitions, failed stats polls.
    pub errors: u64,
    pub load_avg_1m: f64,
}

#[derive(Clone, Debug, Default, Serialize)]
pub struct Summary {
    pub intervals: usize,
    /// Seconds until the table first reached capacity (None: it never did).
    pub fill_s: Option<f64>,
    /// Rows that began after the table first reached capacity; the figures below are over
    /// them (NaN, written as null, where there are too few).
    pub post_fill_intervals: usize,
    pub inserts_per_sec_mean: f64,
    pub inserts_per_sec_cv: f64,
    pub samples_per_sec_mean: f64,
    pub samples_per_sec_cv: f64,
    pub rss_at_fill_mib: f64,
    pub rss_end_mib: f64,
    pub rss_max_mib: f64,
    /// Least-squares slope of the service's RSS after fill, and over the last half of it.
    pub rss_slope_mib_per_min: f64,
    pub rss_slope_last_half_mib_per_min: f64,
    pub clients_rss_slope_mib_per_min: f64,
    pub replay_threads_at_fill: u64,
    pub replay_threads_max: u64,
    pub replay_fds_at_fill: u64,
    pub replay_fds_max: u64,
    pub replay_cpu_pct_mean: f64,
    pub clients_cpu_pct_mean: f64,
    /// Largest queues over the whole run.
    pub max_blocked_inserts: u32,
    pub max_blocked_samples: u32,
    pub max_prefetched: u32,
    pub max_pending_acks: u64,
    pub max_pending_acks_per_actor: u64,
    pub weights_published: u64,
    pub max_weights_lag: u64,
    pub weights_latency_p50_ms: f64,
    pub weights_latency_p99_ms: f64,
    pub weights_latency_max_ms: f64,
    pub min_actors_active: usize,
    pub errors: u64,
}

/// Mean and coefficient of variation (sample standard deviation / mean); CV is NaN for fewer
/// than two values or a zero mean, the mean NaN for none.
pub fn mean_cv(xs: &[f64]) -> (f64, f64) {
    if xs.is_empty() {
        return (f64::NAN, f64::NAN);
    }
    let mean = stats::mean(xs);
    if xs.len() < 2 || mean == 0.0 {
        return (mean, f64::NAN);
    }
    (mean, stats::sample_std(xs) / mean)
}

/// Least-squares slope of `(x, y)` points (NaN for fewer than two distinct x).
pub fn slope(points: &[(f64, f64)]) -> f64 {
    let n = points.len() as f64;
    let mx = points.iter().map(|p| p.0).sum::<f64>() / n;
    let my = points.iter().map(|p| p.1).sum::<f64>() / n;
    let sxx: f64 = points.iter().map(|p| (p.0 - mx).powi(2)).sum();
    let sxy: f64 = points.iter().map(|p| (p.0 - mx) * (p.1 - my)).sum();
    if sxx > 0.0 {
        sxy / sxx
    } else {
        f64::NAN
    }
}

/// Slope in MiB per minute of `y(row)` against the rows' times.
fn slope_per_min(rows: &[Row], y: impl Fn(&Row) -> f64) -> f64 {
    slope(&rows.iter().map(|r| (r.t_s, y(r))).collect::<Vec<_>>()) * 60.0
}

/// The summary of `rows` for a table of `capacity`; `latencies_ms` are all weights receipts.
pub fn summarize(rows: &[Row], capacity: u64, latencies_ms: &[f64]) -> Summary {
    // A row "after fill" starts with the table full: the previous row already saw capacity.
    let first_full = rows.iter().position(|r| r.table_size >= capacity);
    let post: &[Row] = first_full.map_or(&[], |i| &rows[i + 1..]);
    let col = |f: fn(&Row) -> f64| post.iter().map(f).collect::<Vec<_>>();
    let (ins_mean, ins_cv) = mean_cv(&col(|r| r.inserts_per_sec));
    let (smp_mean, smp_cv) = mean_cv(&col(|r| r.samples_per_sec));
    let at_fill = first_full.map(|i| &rows[i]);
    let max_u64 = |f: fn(&Row) -> u64| rows.iter().map(f).max().unwrap_or(0);
    let max_u32 = |f: fn(&Row) -> u32| rows.iter().map(f).max().unwrap_or(0);
    Summary {
        intervals: rows.len(),
        fill_s: at_fill.map(|r| r.t_s),
        post_fill_intervals: post.len(),
        inserts_per_sec_mean: ins_mean,
        inserts_per_sec_cv: ins_cv,
        samples_per_sec_mean: smp_mean,
        samples_per_sec_cv: smp_cv,
        rss_at_fill_mib: at_fill.map_or(f64::NAN, |r| r.replay_rss_mib),
        rss_end_mib: rows.last().map_or(f64::NAN, |r| r.replay_rss_mib),
        rss_max_mib: rows
            .iter()
            .map(|r| r.replay_rss_mib)
            .fold(f64::NAN, f64::max),
        rss_slope_mib_per_min: slope_per_min(post, |r| r.replay_rss_mib),
        rss_slope_last_half_mib_per_min: slope_per_min(&post[post.len() / 2..], |r| {
            r.replay_rss_mib
        }),
        clients_rss_slope_mib_per_min: slope_per_min(post, |r| r.clients_rss_mib),
        replay_threads_at_fill: at_fill.map_or(0, |r| r.replay_threads),
        replay_threads_max: max_u64(|r| r.replay_threads),
        replay_fds_at_fill: at_fill.map_or(0, |r| r.replay_fds),
        replay_fds_max: max_u64(|r| r.replay_fds),
        replay_cpu_pct_mean: mean_cv(&col(|r| r.replay_cpu_pct)).0,
        clients_cpu_pct_mean: mean_cv(&col(|r| r.clients_cpu_pct)).0,
        max_blocked_inserts: max_u32(|r| r.blocked_inserts),
        max_blocked_samples: max_u32(|r| r.blocked_samples),
        max_prefetched: max_u32(|r| r.prefetched),
        max_pending_acks: max_u64(|r| r.pending_acks),
        max_pending_acks_per_actor: max_u64(|r| r.max_pending_acks_per_actor),
        weights_published: max_u64(|r| r.weights_published),
        max_weights_lag: max_u64(|r| r.weights_lag),
        weights_latency_p50_ms: percentile(latencies_ms, 50.0),
        weights_latency_p99_ms: percentile(latencies_ms, 99.0),
        weights_latency_max_ms: percentile(latencies_ms, 100.0),
        min_actors_active: post.iter().map(|r| r.actors_active).min().unwrap_or(0),
        errors: max_u64(|r| r.errors),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn statistics() {
        let (m, cv) = mean_cv(&[9.0, 10.0, 11.0]);
        assert_eq!(m, 10.0);
        assert!((cv - 0.1).abs() < 1e-12, "{cv}");
        assert!(mean_cv(&[5.0]).1.is_nan() && mean_cv(&[]).0.is_nan());
        assert!(mean_cv(&[0.0, 0.0]).1.is_nan());
        assert!((slope(&[(0.0, 1.0), (1.0, 3.0), (2.0, 5.0)]) - 2.0).abs() < 1e-12);
        // Noise around a line: the least-squares fit, not the end points.
        assert!((slope(&[(0.0, 0.0), (1.0, 2.0), (2.0, 1.0), (3.0, 3.0)]) - 0.8).abs() < 1e-12);
        assert!(slope(&[(1.0, 1.0), (1.0, 2.0)]).is_nan() && slope(&[]).is_nan());
    }

    /// Rows every 10 s; the table fills at t = 30 s; RSS grows 6 MiB per 10 s while filling,
    /// then 0.5 MiB per 10 s (3 MiB/min).
    fn rows() -> Vec<Row> {
        (1..=10)
            .map(|i| {
                let t = i as f64 * 10.0;
                let full = i >= 3;
                Row {
                    t_s: t,
                    table_size: if full { 1000 } else { i * 300 },
                    inserts_per_sec: if i % 2 == 0 { 90.0 } else { 110.0 },
                    samples_per_sec: 200.0,
                    replay_rss_mib: if full {
                        118.0 + (i - 3) as f64 * 0.5
                    } else {
                        100.0 + 6.0 * i as f64
                    },
                    clients_rss_mib: 50.0,
                    replay_threads: 10 + i % 3,
                    pending_acks: i * 2,
                    max_pending_acks_per_actor: 7,
                    actors_active: if i == 1 { 2 } else { 4 },
                    ..Default::default()
                }
            })
            .collect()
    }

    #[test]
    fn summary_excludes_the_filling_rows() {
        let s = summarize(&rows(), 1000, &[1.0, 5.0, 2.0]);
        assert_eq!(
            (s.intervals, s.post_fill_intervals, s.fill_s),
            (10, 7, Some(30.0))
        );
        assert!(
            (s.rss_slope_mib_per_min - 3.0).abs() < 1e-9,
            "{}",
            s.rss_slope_mib_per_min
        );
        assert!((s.rss_slope_last_half_mib_per_min - 3.0).abs() < 1e-9);
        assert_eq!(s.clients_rss_slope_mib_per_min, 0.0);
        assert_eq!(
            (s.rss_at_fill_mib, s.rss_end_mib, s.rss_max_mib),
            (118.0, 121.5, 121.5)
        );
        // Post-fill inserts: 90, 110, 90, 110, 90, 110, 90 (rows 4..=10).
        let mean = 690.0 / 7.0;
        assert!((s.inserts_per_sec_mean - mean).abs() < 1e-9);
        let var = [90.0, 110.0, 90.0, 110.0, 90.0, 110.0, 90.0]
            .iter()
            .map(|x: &f64| (x - mean).powi(2))
            .sum::<f64>()
            / 6.0;
        assert!((s.inserts_per_sec_cv - var.sqrt() / mean).abs() < 1e-12);
        assert_eq!(s.samples_per_sec_cv, 0.0);
        assert_eq!((s.max_pending_acks, s.max_pending_acks_per_actor), (20, 7));
        assert_eq!((s.replay_threads_max, s.min_actors_active), (12, 4));
        assert_eq!(
            (s.weights_latency_p50_ms, s.weights_latency_max_ms),
            (2.0, 5.0)
        );
    }

    #[test]
    fn summary_of_a_run_that_never_filled_is_unmeasured() {
        let mut r = rows();
        r.iter_mut().for_each(|r| r.table_size = 10);
        let s = summarize(&r, 1000, &[]);
        assert_eq!((s.fill_s, s.post_fill_intervals), (None, 0));
        assert!(s.rss_slope_mib_per_min.is_nan() && s.inserts_per_sec_mean.is_nan());
        assert!(s.rss_at_fill_mib.is_nan() && s.weights_latency_p50_ms.is_nan());
        assert_eq!(s.rss_end_mib, 121.5);
    }
}
