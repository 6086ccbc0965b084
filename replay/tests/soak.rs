//! `replay soak` end to end, small and short: the real `replay serve` binary as the child
//! service, 4 actors for 3 s, a table that fills in about a second.

use replay::soak::{render, run, SoakArgs};

#[test]
fn soak_runs_end_to_end_and_reports() {
    let args = SoakArgs {
        actors: 4,
        duration_s: 3.0,
        interval_s: 0.5,
        rate: 50.0,
        leaves: 40,
        episode_len: 20,
        batch_size: 16,
        learner_step_ms: 0.0,
        capacity: 200,
        min_size_to_sample: 50,
        samples_per_insert: 1.0,
        error_buffer: 200.0,
        weights_interval_s: 0.25,
        weights_kib: 64,
        port: 0,
        replay_bin: Some(env!("CARGO_BIN_EXE_replay").into()),
    };
    let r = run(&args).expect("soak run");
    let s = &r.summary;
    let text = render(&r);
    assert!(r.service_exit.is_none() && r.last_error.is_none(), "{text}");
    assert!(r.rows.len() >= 5, "{text}");
    assert!(
        s.fill_s.is_some_and(|t| t < 2.5) && s.post_fill_intervals >= 2,
        "{text}"
    );
    assert!(
        s.inserts_per_sec_mean > 0.3 * r.offered_inserts_per_sec,
        "{text}"
    );
    assert!(
        s.samples_per_sec_mean > 0.0 && s.inserts_per_sec_cv.is_finite(),
        "{text}"
    );
    assert!(
        s.rss_slope_mib_per_min.is_finite() && s.rss_end_mib > 1.0,
        "{text}"
    );
    assert!(
        r.rows
            .iter()
            .all(|w| w.replay_threads > 0 && w.replay_fds > 0),
        "{text}"
    );
    assert!(r.rows.iter().all(|w| w.table_size <= 200), "{text}");
    assert_eq!(s.errors, 0, "{text}");
    assert!(s.weights_published >= 3 && s.max_weights_lag <= 4, "{text}");
    assert!(
        s.weights_latency_p50_ms.is_finite() && s.weights_latency_p50_ms >= 0.0,
        "{text}"
    );
    // Every actor's inserts arrive (an interval of a starved thread on a busy machine aside).
    assert!(r.rows.iter().any(|w| w.actors_active == 4), "{text}");
    // The sinks' queues stay within their window (256 queued + 256 in flight).
    assert!(s.max_pending_acks_per_actor <= 512, "{text}");
    let json: serde_json::Value =
        serde_json::from_str(&serde_json::to_string(&r).unwrap()).unwrap();
    assert_eq!(json["rows"].as_array().map(Vec::len), Some(r.rows.len()));
    assert!(json["summary"]["rss_slope_mib_per_min"].is_number());
}
