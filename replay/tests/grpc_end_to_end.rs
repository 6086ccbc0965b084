//! `replay serve` over gRPC with several actor processes and one learner client.

mod support;

use std::time::Duration;

use support::*;
use transport::grpc::{
    GrpcBatchSource, GrpcReplayAdmin, GrpcStatusClient, GrpcTransitionSink, GrpcWeightsPublisher,
    GrpcWeightsSubscriber,
};
use transport::{BatchSource, TransitionSink, WeightsPublisher, WeightsSubscriber};
use types::policy_export::PolicyWeights;

const ACTORS: u32 = 3;
const PER_ACTOR: usize = 60;

/// Child role: one actor process streaming its transitions.
#[test]
#[ignore = "child role: run by its parent test (support::spawn_child)"]
fn child_grpc_actor() {
    let endpoint = child_env("LG_ENDPOINT");
    let id: u32 = child_env("LG_ACTOR").parse().unwrap();
    let mut sink = GrpcTransitionSink::connect(&endpoint).unwrap();
    for t in actor_transitions(id, PER_ACTOR) {
        sink.send(&t).unwrap();
    }
    let ack = sink.flush(Duration::from_secs(20)).unwrap();
    assert_eq!(
        (ack.accepted, ack.rejected),
        (PER_ACTOR as u64, 0),
        "{:?}",
        sink.last_error()
    );
}

#[test]
fn actors_learner_checkpoint_and_restart_over_grpc() {
    let port = free_port();
    let ckpt = temp_dir("grpc-ckpt");
    let ckpt_s = ckpt.display().to_string();
    let server = Server::start("grpc", &unique("g"), port, &["--checkpoint-dir", &ckpt_s]);
    let children: Vec<_> = (0..ACTORS)
        .map(|a| {
            spawn_child(
                "child_grpc_actor",
                &[
                    ("LG_ENDPOINT", server.endpoint.clone()),
                    ("LG_ACTOR", a.to_string()),
                ],
            )
        })
        .collect();
    for c in children {
        wait_ok(c, "actor process");
    }
    let expected = expected(ACTORS, PER_ACTOR);
    let mut admin = GrpcReplayAdmin::connect(&server.endpoint).unwrap();
    let stats = admin.info().unwrap();
    assert_eq!(stats.size, ACTORS as u64 * PER_ACTOR as u64);
    assert_eq!(stats.actors.len(), ACTORS as usize);
    assert!(stats
        .actors
        .iter()
        .all(|a| a.inserted == PER_ACTOR as u64 && a.rejected == 0 && a.last_seen_unix_ms > 0));
    // Each frame stored once: per actor one frame per step plus one per episode reset.
    let episodes = PER_ACTOR.div_ceil(EPISODE_LEN as usize) as u64;
    assert_eq!(stats.frames, ACTORS as u64 * (PER_ACTOR as u64 + episodes));

    // The learner: every sampled obs and next_obs equals what the actor sent.
    let mut learner = GrpcBatchSource::connect(&server.endpoint).unwrap();
    for _ in 0..5 {
        for t in learner.sample(64).unwrap() {
            assert_eq!(&t, &expected[&(t.actor_id, t.episode_id, t.step)]);
        }
    }
    for t in learner.sample_once(10, Duration::from_secs(5)).unwrap() {
        assert_eq!(&t, &expected[&(t.actor_id, t.episode_id, t.step)]);
    }
    drop(learner);

    // Checkpoint on request, then SIGTERM (final checkpoint) and restore on start.
    let c = admin.checkpoint("").unwrap();
    assert_eq!(c.items, ACTORS as u64 * PER_ACTOR as u64);
    assert!(server.terminate().success());
    let server = Server::start(
        "grpc",
        &unique("g"),
        free_port(),
        &["--checkpoint-dir", &ckpt_s],
    );
    let mut admin = GrpcReplayAdmin::connect(&server.endpoint).unwrap();
    let restored = admin.info().unwrap();
    assert_eq!((restored.size, restored.frames), (stats.size, stats.frames));
    let mut learner = GrpcBatchSource::connect(&server.endpoint).unwrap();
    for t in learner.sample(64).unwrap() {
        assert_eq!(&t, &expected[&(t.actor_id, t.episode_id, t.step)]);
    }
    // The restored service accepts more transitions.
    let mut sink = GrpcTransitionSink::connect(&server.endpoint).unwrap();
    let more = actor_transitions(0, PER_ACTOR + 5);
    for t in &more[PER_ACTOR..] {
        sink.send(t).unwrap();
    }
    let ack = sink.flush(Duration::from_secs(10)).unwrap();
    assert_eq!(ack.rejected, 0);
    assert_eq!(admin.info().unwrap().size, stats.size + 5);
    let _ = std::fs::remove_dir_all(ckpt);
}

#[test]
fn weights_reach_late_joiners_and_status_round_trips() {
    use types::synthetic::{export_stamp, policy_export};
    let server = Server::start("grpc", &unique("w"), free_port(), &[]);
    let mut publisher = GrpcWeightsPublisher::connect(&server.endpoint).unwrap();
    for v in 1..=2u64 {
        publisher
            .publish(&PolicyWeights {
                version: v,
                num_timesteps: v * 100,
                safetensors: policy_export(3 << 20, v),
                curriculum: None,
            })
            .unwrap();
    }
    let mut late = GrpcWeightsSubscriber::connect(&server.endpoint).unwrap();
    let start = std::time::Instant::now();
    let w = loop {
        if let Some(w) = late.poll_latest().unwrap() {
            break w;
        }
        assert!(
            start.elapsed() < Duration::from_secs(10),
            "late joiner got no weights"
        );
        std::thread::sleep(Duration::from_millis(10));
    };
    assert_eq!(
        (w.version, w.num_timesteps, export_stamp(&w.safetensors)),
        (2, 200, Some(2))
    );
    assert!(late.poll_latest().unwrap().is_none());
    publisher
        .publish(&PolicyWeights {
            version: 3,
            num_timesteps: 300,
            safetensors: policy_export(3 << 20, 3),
            curriculum: None,
        })
        .unwrap();
    let start = std::time::Instant::now();
    loop {
        if let Some(w) = late.poll_latest().unwrap() {
            assert_eq!(w.version, 3);
            break;
        }
        assert!(start.elapsed() < Duration::from_secs(10));
        std::thread::sleep(Duration::from_millis(10));
    }
    // Stale versions are refused.
    assert!(publisher
        .publish(&PolicyWeights {
            version: 2,
            num_timesteps: 0,
            safetensors: policy_export(3 << 20, 0),
            curriculum: None,
        })
        .is_err());

    let mut status = GrpcStatusClient::connect(&server.endpoint).unwrap();
    let s = proto::v1::TrainingStatus {
        global_env_steps: 1234,
        gradient_steps: 56,
        run_id: "r".into(),
        ..Default::default()
    };
    status.update(s).unwrap();
    let got = status.get().unwrap();
    assert_eq!(
        (
            got.global_env_steps,
            got.gradient_steps,
            got.run_id.as_str()
        ),
        (1234, 56, "r")
    );
    assert!(got.updated_unix_ms > 0);
}

#[test]
fn rate_limiter_holds_actors_back_until_the_learner_samples() {
    // spi 2, min 20, buffer 40: min_diff 0, max_diff 80, so with no samples inserts stop at
    // 40. No prefetch, so only the learner's samples count (Reverb's semantics exactly).
    let dir = temp_dir("rl");
    let cfg = dir.join("run.toml");
    std::fs::write(&cfg, "[replay]\nprefetch_depth = 0\nerror_buffer = 40.0\n").unwrap();
    let extra = [
        "--config",
        cfg.to_str().unwrap(),
        "--samples-per-insert",
        "2",
        "--min-size-to-sample",
        "20",
    ];
    let server = Server::start("grpc", &unique("rl"), free_port(), &extra);
    let endpoint = server.endpoint.clone();
    let actor = std::thread::spawn(move || {
        let mut sink = GrpcTransitionSink::connect(&endpoint).unwrap();
        for t in actor_transitions(0, 200) {
            sink.send(&t).unwrap();
        }
        sink.flush(Duration::from_secs(30)).unwrap()
    });
    let mut admin = GrpcReplayAdmin::connect(&server.endpoint).unwrap();
    let start = std::time::Instant::now();
    loop {
        let s = admin.info().unwrap();
        if s.size >= 40
            && s.rate_limiter
                .as_ref()
                .is_some_and(|r| r.blocked_inserts == 1)
        {
            break;
        }
        assert!(start.elapsed() < Duration::from_secs(10), "{s:?}");
        std::thread::sleep(Duration::from_millis(10));
    }
    std::thread::sleep(Duration::from_millis(200));
    let s = admin.info().unwrap();
    assert_eq!(s.size, 40, "inserts went past the limiter");
    assert!(!s.rate_limiter.unwrap().can_insert);
    // All 200 need 2 * 200 - 80 = 320 samples; take 6 batches of 64 (384).
    let mut learner = GrpcBatchSource::connect(&server.endpoint).unwrap();
    for _ in 0..6 {
        assert_eq!(
            learner
                .sample_once(64, Duration::from_secs(10))
                .unwrap()
                .len(),
            64
        );
    }
    let ack = actor.join().unwrap();
    assert_eq!((ack.accepted, ack.rejected), (200, 0));
    let r = admin.info().unwrap().rate_limiter.unwrap();
    assert_eq!((r.inserts, r.samples), (200, 384));
    // 2 * 200 - 384 - 64 < min_diff 0: the learner is ahead and must wait now.
    assert!(!r.can_sample);
    let e = learner
        .sample_once(64, Duration::from_millis(100))
        .unwrap_err();
    assert!(format!("{e:#}").contains("rate limiter"), "{e:#}");
    let _ = std::fs::remove_dir_all(dir);
}

#[test]
fn sink_reconnects_to_a_restarted_service_and_resends() {
    let port = free_port();
    let ckpt = temp_dir("grpc-reconnect");
    let ckpt_s = ckpt.display().to_string();
    let extra = [
        "--checkpoint-dir",
        ckpt_s.as_str(),
        "--min-size-to-sample",
        "1",
    ];
    let server = Server::start("grpc", &unique("rc"), port, &extra);
    let sent = actor_transitions(4, 40);
    let mut sink = GrpcTransitionSink::connect(&server.endpoint).unwrap();
    for t in &sent[..30] {
        sink.send(t).unwrap();
    }
    sink.flush(Duration::from_secs(10)).unwrap();
    assert!(server.terminate().success());
    // Sent while the service is down: they wait in the sink and travel after reconnecting;
    // the restored service holds no per-actor tail, so references are resent in full.
    for t in &sent[30..] {
        sink.send(t).unwrap();
    }
    let server = Server::start("grpc", &unique("rc"), port, &extra);
    let ack = sink.flush(Duration::from_secs(20)).unwrap();
    assert_eq!(ack.accepted, 10, "{ack:?} {:?}", sink.last_error());
    let mut admin = GrpcReplayAdmin::connect(&server.endpoint).unwrap();
    assert_eq!(admin.info().unwrap().size, 40);
    let mut learner = GrpcBatchSource::connect(&server.endpoint).unwrap();
    for t in learner.sample_once(200, Duration::from_secs(5)).unwrap() {
        assert_eq!(&t, &sent[t.step as usize + 9 * t.episode_id as usize]);
    }
    let _ = std::fs::remove_dir_all(ckpt);
}
