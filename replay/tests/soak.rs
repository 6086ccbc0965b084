//! `replay soak` end to end, small and short: the real `replay serve` binary as the child
//! service, 4 actors, a table that fills in about a second on an idle machine. A run that
//! ends before the table filled and the steady state was seen (a loaded machine) is repeated
//! longer; the bound on those runs only guards against a hang.

use replay::soak::{render, run, SoakArgs, SoakReport};

/// Whether the run saw what the test is about: the table filled and stayed in service
/// (inserts and samples after the fill), and weights were published and reached every actor.
fn steady_state_seen(r: &SoakReport) -> bool {
    let s = &r.summary;
    s.fill_s.is_some()
        && s.post_fill_intervals >= 2
        && s.inserts_per_sec_mean > 0.0
        && s.samples_per_sec_mean > 0.0
        && s.weights_published >= 3
        && s.weights_latency_p50_ms.is_finite()
        && r.rows.iter().any(|w| w.actors_active == 4)
        // Versions start at 1: every actor holds some weights.
        && r
            .rows
            .iter()
            .any(|w| w.weights_published > 0 && w.weights_lag < w.weights_published)
}

/// What holds for every run, however short: no errors, nothing rejected, bounded queues.
fn check_consistent(r: &SoakReport) {
    let s = &r.summary;
    let text = render(r);
    assert!(r.service_exit.is_none() && r.last_error.is_none(), "{text}");
    assert_eq!(s.errors, 0, "{text}");
    // One row per interval.
    let expected_rows = (r.args.duration_s / r.args.interval_s).ceil() as usize;
    assert_eq!(r.rows.len(), expected_rows, "{text}");
    assert!(
        r.rows
            .iter()
            .all(|w| w.replay_threads > 0 && w.replay_fds > 0),
        "{text}"
    );
    assert!(
        r.rows
            .iter()
            .all(|w| w.table_size <= r.args.capacity as u64),
        "{text}"
    );
    // The sinks' queues stay within their window (256 queued + 256 in flight).
    assert!(s.max_pending_acks_per_actor <= 512, "{text}");
    let json: serde_json::Value = serde_json::from_str(&serde_json::to_string(r).unwrap()).unwrap();
    assert_eq!(json["rows"].as_array().map(Vec::len), Some(r.rows.len()));
    assert!(json["summary"].is_object());
}

#[test]
fn soak_runs_end_to_end_and_reports() {
    let args = SoakArgs {
        actors: 4,
        duration_s: 3.0,
        interval_s: 0.5,
        rate: 50.0,
        frame: replay::bench::FrameChoice::Octree,
        leaves: 40,
        points: 0,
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
        flood: 0,
        max_bytes_mib: 4096,
    };
    // 3 + 6 + 12 + 24 + 48 s at most.
    let mut last = None;
    for duration_s in [3.0, 6.0, 12.0, 24.0, 48.0] {
        let r = run(&SoakArgs {
            duration_s,
            ..args.clone()
        })
        .expect("soak run");
        check_consistent(&r);
        if steady_state_seen(&r) {
            last = Some(r);
            break;
        }
        eprintln!(
            "{duration_s} s soak ended before the steady state, again longer:\n{}",
            render(&r)
        );
    }
    let r = last.expect("no soak run of up to 48 s reached the steady state");
    let (s, text) = (&r.summary, render(&r));
    // Figures over the rows after the fill exist.
    assert!(
        s.inserts_per_sec_cv.is_finite()
            && s.rss_slope_mib_per_min.is_finite()
            && s.rss_end_mib > 1.0,
        "{text}"
    );
    let json: serde_json::Value =
        serde_json::from_str(&serde_json::to_string(&r).unwrap()).unwrap();
    assert!(json["summary"]["rss_slope_mib_per_min"].is_number());
}
