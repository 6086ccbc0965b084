//! The soak report for people: the rows as a compact table, then the summary.

use std::fmt::Write;

use super::SoakReport;

/// A figure with `prec` decimals, "-" when unmeasured.
fn f(x: f64, prec: usize) -> String {
    if x.is_finite() {
        format!("{x:.prec$}")
    } else {
        "-".into()
    }
}

pub fn render(r: &SoakReport) -> String {
    let a = &r.args;
    let s = &r.summary;
    let mut o = String::new();
    let _ = writeln!(
        o,
        "{:>6} {:>7} {:>7} {:>7} {:>8} {:>4} {:>4} {:>5} {:>5} {:>6} {:>5} {:>5} {:>4} {:>4} {:>7} {:>4}",
        "t_s", "size", "ins/s", "smp/s", "rss_MiB", "thr", "fds", "cpu%", "pend", "pend1", "blk_i",
        "blk_s", "pref", "wlag", "w_p50ms", "err"
    );
    for w in &r.rows {
        let _ = writeln!(
            o,
            "{:>6.0} {:>7} {:>7.0} {:>7.0} {:>8.1} {:>4} {:>4} {:>5.0} {:>5} {:>6} {:>5} {:>5} {:>4} {:>4} {:>7} {:>4}",
            w.t_s, w.table_size, w.inserts_per_sec, w.samples_per_sec, w.replay_rss_mib,
            w.replay_threads, w.replay_fds, w.replay_cpu_pct, w.pending_acks,
            w.max_pending_acks_per_actor, w.blocked_inserts, w.blocked_samples, w.prefetched,
            w.weights_lag, f(w.weights_latency_p50_ms, 1), w.errors
        );
    }
    let _ = writeln!(
        o,
        "\n{} actors x {}/s ({:.0}/s offered), {} s, capacity {}, samples_per_insert {}",
        a.actors, a.rate, r.offered_inserts_per_sec, a.duration_s, a.capacity, a.samples_per_insert
    );
    let fill = s.fill_s.map_or("never".into(), |t| format!("at {t:.0} s"));
    let _ = writeln!(
        o,
        "filled {fill}; {} of {} intervals after fill",
        s.post_fill_intervals, s.intervals
    );
    let _ = writeln!(
        o,
        "after fill: inserts/s {} (CV {}), samples/s {} (CV {})",
        f(s.inserts_per_sec_mean, 0),
        f(s.inserts_per_sec_cv, 3),
        f(s.samples_per_sec_mean, 0),
        f(s.samples_per_sec_cv, 3)
    );
    let _ = writeln!(
        o,
        "replay RSS: {} MiB at fill, {} at end, {} max; slope {} MiB/min (last half {}); clients {} MiB/min",
        f(s.rss_at_fill_mib, 1),
        f(s.rss_end_mib, 1),
        f(s.rss_max_mib, 1),
        f(s.rss_slope_mib_per_min, 2),
        f(s.rss_slope_last_half_mib_per_min, 2),
        f(s.clients_rss_slope_mib_per_min, 2)
    );
    let _ = writeln!(
        o,
        "replay threads {} at fill, {} max; fds {} at fill, {} max; cpu {}% (clients {}%)",
        s.replay_threads_at_fill,
        s.replay_threads_max,
        s.replay_fds_at_fill,
        s.replay_fds_max,
        f(s.replay_cpu_pct_mean, 0),
        f(s.clients_cpu_pct_mean, 0)
    );
    let _ = writeln!(
        o,
        "queues (max): pending acks {} (one actor {}), blocked inserts {}, blocked samples {}, prefetched {}",
        s.max_pending_acks,
        s.max_pending_acks_per_actor,
        s.max_blocked_inserts,
        s.max_blocked_samples,
        s.max_prefetched
    );
    let _ = writeln!(
        o,
        "weights: {} published, lag max {}, latency p50 {} ms, p99 {}, max {}",
        s.weights_published,
        s.max_weights_lag,
        f(s.weights_latency_p50_ms, 1),
        f(s.weights_latency_p99_ms, 1),
        f(s.weights_latency_max_ms, 1)
    );
    let _ = writeln!(
        o,
        "errors {}; min actors active after fill {}",
        s.errors, s.min_actors_active
    );
    if let Some(fl) = &r.flood {
        let _ = writeln!(
            o,
            "flood: {} streams sent {} MiB ({} streams refused, {} requests acknowledged); \
             replay RSS max {} MiB against {} before + {} bound; refused by limit {:?}",
            fl.streams,
            f(fl.sent_mib, 0),
            fl.refused_streams,
            fl.acknowledged_requests,
            f(s.rss_max_mib, 1),
            f(fl.rss_before_mib, 1),
            f(fl.memory_bound_mib, 0),
            fl.refused_by_limit
        );
    }
    if let Some(e) = &r.service_exit {
        let _ = writeln!(o, "ended early: {e}");
    }
    if let Some(e) = &r.last_error {
        let _ = writeln!(o, "last client error: {e}");
    }
    o
}
