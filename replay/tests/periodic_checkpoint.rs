//! `replay.checkpoint_every_s`: after a `kill -9` the restarted service restores what the
//! periodic writer saved, i.e. every transition acknowledged more than a period before the
//! kill.

mod support;

use std::time::{Duration, Instant};

use support::*;
use transport::grpc::{GrpcBatchSource, GrpcReplayAdmin, GrpcTransitionSink};
use transport::{BatchSource, TransitionSink};

#[test]
fn kill_9_loses_at_most_one_period() {
    let ckpt = temp_dir("periodic");
    let dir = ckpt.display().to_string();
    let args = [
        "--checkpoint-dir",
        dir.as_str(),
        "--checkpoint-every-s",
        "1",
    ];
    let mut server = Server::start("grpc", &unique("p"), free_port(), &args);
    let sent = actor_transitions(0, 50);
    let mut sink = GrpcTransitionSink::connect(&server.endpoint).unwrap();
    for t in &sent {
        sink.send(t).unwrap();
    }
    assert_eq!(sink.flush(Duration::from_secs(20)).unwrap().accepted, 50);
    drop(sink);
    // Within a period (plus the write itself) the checkpoint holds all 50.
    let meta = ckpt.join("replay-checkpoint").join("meta.json");
    let start = Instant::now();
    loop {
        let items = std::fs::read(&meta)
            .ok()
            .and_then(|b| serde_json::from_slice::<serde_json::Value>(&b).ok())
            .and_then(|m| m["items"].as_u64());
        if items == Some(50) {
            break;
        }
        assert!(
            start.elapsed() < Duration::from_secs(10),
            "no periodic checkpoint of 50 items: {items:?}"
        );
        std::thread::sleep(Duration::from_millis(50));
    }
    server.child.kill().unwrap(); // SIGKILL: no shutdown checkpoint.
    server.child.wait().unwrap();

    let server = Server::start(
        "grpc",
        &unique("p"),
        free_port(),
        &["--checkpoint-dir", dir.as_str()],
    );
    let stats = GrpcReplayAdmin::connect(&server.endpoint)
        .unwrap()
        .info()
        .unwrap();
    assert_eq!(stats.size, 50, "restored after kill -9");
    let expected = expected(1, 50);
    let mut learner = GrpcBatchSource::connect(&server.endpoint).unwrap();
    for t in learner.sample(32).unwrap() {
        assert_eq!(&t, &expected[&(t.actor_id, t.episode_id, t.step)]);
    }
    drop(server);
    let _ = std::fs::remove_dir_all(ckpt);
}
