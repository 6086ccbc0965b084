//! `SampleStream` with the learner's frame cache, against a `replay serve` child process:
//! every sampled transition is exactly one that was inserted, frames and all, while the cache
//! is far smaller than the table (frames are evicted and sent again all the time).
//!
//! Needs the `replay` binary: `cargo build --release --workspace` first.

mod support;

use std::collections::HashMap;
use std::time::Duration;

use support::ReplayProcess;
use transport::auth::ClientOptions;
use transport::grpc::{GrpcBatchSource, GrpcTransitionSink};
use transport::{BatchSource, TransitionSink};
use types::synthetic::SyntheticActor;

#[test]
fn batches_through_a_small_frame_cache_are_the_stored_transitions() {
    let server = ReplayProcess::start("sample_stream_cache", 16);
    let ep = server.endpoint();
    let opts = ClientOptions::default();
    // 400 transitions of 300-leaf frames (~10 KB each): ~4 MB of frames for a 1 MiB cache.
    let mut actor = SyntheticActor::new(2, 17, 300, 25);
    let sent: Vec<_> = (0..400).map(|_| actor.next_transition()).collect();
    let mut sink = GrpcTransitionSink::connect_with(&ep, &opts).unwrap();
    for t in &sent {
        sink.send(t).unwrap();
    }
    assert_eq!(sink.flush(Duration::from_secs(20)).unwrap().accepted, 400);
    let by_key: HashMap<_, _> = sent
        .iter()
        .map(|t| ((t.actor_id, t.episode_id, t.step), t))
        .collect();
    let mut source = GrpcBatchSource::connect_with(&ep, &opts).unwrap();
    source.frame_cache_mib = 1;
    let mut seen = 0;
    for _ in 0..60 {
        for t in source.sample(32).unwrap() {
            let original = by_key[&(t.actor_id, t.episode_id, t.step)];
            assert_eq!(
                &t, original,
                "a sampled transition differs from the stored one"
            );
            seen += 1;
        }
    }
    assert_eq!(seen, 60 * 32);
}

/// The stream cuts a batch only for a credit the learner's queue grants: however fast the
/// service could cut, the rate limiter counts at most the batches taken, the queue's depth and
/// the service's prefetch (before credits, HTTP/2's window let hundreds run ahead, and actors
/// over gRPC trained at a fraction of the configured update-to-data ratio).
#[test]
fn the_stream_samples_no_more_than_the_learner_takes() {
    let server = ReplayProcess::start("sample_stream_credits", 16);
    let ep = server.endpoint();
    let opts = ClientOptions::default();
    let mut actor = SyntheticActor::new(3, 19, 20, 25);
    let mut sink = GrpcTransitionSink::connect_with(&ep, &opts).unwrap();
    for _ in 0..200 {
        sink.send(&actor.next_transition()).unwrap();
    }
    assert_eq!(sink.flush(Duration::from_secs(20)).unwrap().accepted, 200);
    let mut admin = transport::grpc::GrpcReplayAdmin::connect_with(&ep, &opts).unwrap();
    // A status without the rate limiter's state fails here (a default would read 0 samples).
    let mut samples = || {
        admin
            .info()
            .unwrap()
            .rate_limiter
            .expect("replay's Info has no `rate_limiter` field")
            .samples
    };
    let before = samples();
    let mut source = GrpcBatchSource::connect_with(&ep, &opts).unwrap();
    const BATCH: u64 = 8;
    const TAKEN: u64 = 10;
    for _ in 0..TAKEN {
        assert_eq!(source.sample(BATCH as usize).unwrap().len(), BATCH as usize);
    }
    std::thread::sleep(Duration::from_millis(700));
    let sampled = samples() - before;
    let config = types::config::replay::ReplayConfig::default();
    let bound = (TAKEN + source.depth as u64) * BATCH
        + (config.prefetch_depth * config.prefetch_batch_size) as u64;
    assert!(
        sampled >= TAKEN * BATCH,
        "the rate limiter counted {sampled} samples for {} taken",
        TAKEN * BATCH
    );
    assert!(
        sampled <= bound,
        "{sampled} transitions sampled for {} taken (at most {bound} expected)",
        TAKEN * BATCH
    );
}
