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
