//! `replay serve` over iceoryx2 with several actor processes and one learner client.

mod support;

use std::time::{Duration, Instant};

use proto::v1 as pb;
use support::*;
use transport::grpc::GrpcReplayAdmin;
use transport::shm::{
    self, ShmBatchSource, ShmOptions, ShmTransitionSink, ShmWeightsPublisher, ShmWeightsSubscriber,
    Topic,
};
use transport::{BatchSource, TransitionSink, WeightsPublisher, WeightsSubscriber};
use types::policy_export::PolicyWeights;
use types::wire::encode_transition;

const ACTORS: u32 = 4;
const PER_ACTOR: usize = 50;
const MAX_ACTORS: usize = 64;

/// Child role: one actor process publishing over shared memory.
#[test]
#[ignore = "child role: run by its parent test (support::spawn_child)"]
fn child_shm_actor() {
    let run_id = child_env("LG_RUN_ID");
    let id: u32 = child_env("LG_ACTOR").parse().unwrap();
    let mut sink = ShmTransitionSink::connect(&ShmOptions::new(&run_id, MAX_ACTORS), id).unwrap();
    for t in actor_transitions(id, PER_ACTOR) {
        sink.send(&t).unwrap();
    }
}

fn wait_size(admin: &mut GrpcReplayAdmin, size: u64) -> pb::ReplayStats {
    let start = Instant::now();
    loop {
        let s = admin.info().unwrap();
        if s.size >= size {
            return s;
        }
        assert!(
            start.elapsed() < Duration::from_secs(20),
            "size {} of {size}",
            s.size
        );
        std::thread::sleep(Duration::from_millis(20));
    }
}

#[test]
fn actors_and_learner_over_iceoryx2() {
    let run_id = unique("s");
    let server = Server::start("iceoryx2", &run_id, free_port(), &[]);
    let children: Vec<_> = (0..ACTORS)
        .map(|a| {
            spawn_child(
                "child_shm_actor",
                &[("LG_RUN_ID", run_id.clone()), ("LG_ACTOR", a.to_string())],
            )
        })
        .collect();
    for c in children {
        wait_ok(c, "actor process");
    }
    let mut admin = GrpcReplayAdmin::connect(&server.endpoint).unwrap();
    let stats = wait_size(&mut admin, ACTORS as u64 * PER_ACTOR as u64);
    assert_eq!(stats.size, ACTORS as u64 * PER_ACTOR as u64);
    assert!(stats
        .actors
        .iter()
        .all(|a| a.inserted == PER_ACTOR as u64 && a.rejected == 0));
    let expected = expected(ACTORS, PER_ACTOR);
    let mut learner = ShmBatchSource::connect(&ShmOptions::new(&run_id, MAX_ACTORS), 2).unwrap();
    for n in [64, 64, 7] {
        let batch = learner.sample(n).unwrap();
        assert_eq!(batch.len(), n);
        for t in batch {
            assert_eq!(&t, &expected[&(t.actor_id, t.episode_id, t.step)]);
        }
    }
}

#[test]
fn bad_payloads_are_counted_and_nothing_is_lost() {
    let run_id = unique("sb");
    let server = Server::start("iceoryx2", &run_id, free_port(), &[]);
    let mut sink = ShmTransitionSink::connect(&ShmOptions::new(&run_id, MAX_ACTORS), 9).unwrap();
    let ts = actor_transitions(9, 4);
    sink.send(&ts[0]).unwrap();
    // A raw publisher sends garbage and a non-finite transition.
    let node = shm::node("bad-actor").unwrap();
    let factory = shm::open(&node, &run_id, Topic::Transitions, MAX_ACTORS).unwrap();
    let raw = shm::publisher(&factory, 1024, Duration::from_secs(5)).unwrap();
    let mut garbage = raw.loan_slice(16).unwrap();
    garbage.payload_mut().copy_from_slice(&[0xFF; 16]);
    garbage.send().unwrap();
    let mut nan = encode_transition(&ts[1], false);
    nan.action[0] = f32::INFINITY;
    shm::publish(
        &raw,
        &pb::InsertRequest {
            seq: 1,
            transitions: vec![nan],
        },
    )
    .unwrap();
    sink.send(&ts[2]).unwrap();
    let mut admin = GrpcReplayAdmin::connect(&server.endpoint).unwrap();
    let start = Instant::now();
    let stats = loop {
        let s = admin.info().unwrap();
        if s.total_rejected >= 2 && s.size >= 2 {
            break s;
        }
        assert!(start.elapsed() < Duration::from_secs(10), "{s:?}");
        std::thread::sleep(Duration::from_millis(20));
    };
    assert_eq!((stats.size, stats.total_rejected), (2, 2));
    assert_eq!(stats.rejected_by_reason["BAD_SHAPE"], 1);
    assert_eq!(stats.rejected_by_reason["NON_FINITE"], 1);
}

#[test]
fn weights_over_iceoryx2_reach_late_joiners() {
    let opts = ShmOptions::new(&unique("sw"), MAX_ACTORS);
    let mut publisher = ShmWeightsPublisher::connect(&opts).unwrap();
    publisher
        .publish(&PolicyWeights {
            version: 1,
            num_timesteps: 10,
            safetensors: vec![1; 1000],
            curriculum: None,
        })
        .unwrap();
    publisher
        .publish(&PolicyWeights {
            version: 2,
            num_timesteps: 20,
            safetensors: vec![2; 200_000],
            curriculum: None,
        })
        .unwrap();
    std::thread::sleep(Duration::from_millis(50));
    let mut late = ShmWeightsSubscriber::connect(&opts, 0).unwrap();
    let start = Instant::now();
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
        (w.version, w.num_timesteps, w.safetensors.len()),
        (2, 20, 200_000)
    );
}

#[test]
fn weights_from_a_shm_learner_reach_grpc_and_shm_actors() {
    use transport::grpc::{GrpcWeightsPublisher, GrpcWeightsSubscriber};
    use transport::FanoutPublisher;
    let run_id = unique("swb");
    let server = Server::start("both", &run_id, free_port(), &[]);
    let opts = ShmOptions::new(&run_id, MAX_ACTORS);
    let mut learner = FanoutPublisher(vec![
        Box::new(ShmWeightsPublisher::connect(&opts).unwrap()),
        Box::new(GrpcWeightsPublisher::connect(&server.endpoint).unwrap()),
    ]);
    let w = PolicyWeights {
        version: 3,
        num_timesteps: 30,
        // A policy export: the replay service refuses anything else on its gRPC stream.
        safetensors: types::synthetic::policy_export(50_000, 3),
        curriculum: None,
    };
    learner.publish(&w).unwrap();
    let mut subscribers: Vec<(&str, Box<dyn WeightsSubscriber>)> = vec![
        (
            "grpc",
            Box::new(GrpcWeightsSubscriber::connect(&server.endpoint).unwrap()),
        ),
        (
            "iceoryx2",
            Box::new(ShmWeightsSubscriber::connect(&opts, 1).unwrap()),
        ),
    ];
    for (name, sub) in &mut subscribers {
        let start = Instant::now();
        let got = loop {
            if let Some(got) = sub.poll_latest().unwrap() {
                break got;
            }
            assert!(
                start.elapsed() < Duration::from_secs(10),
                "{name} actor got no weights"
            );
            std::thread::sleep(Duration::from_millis(10));
        };
        assert_eq!(got, w, "{name}");
    }
}

#[test]
fn rate_limiter_back_pressures_shm_actors() {
    // As the gRPC case: spi 2, min 20, buffer 40, no prefetch: inserts stop at 40.
    let dir = temp_dir("srl");
    let cfg = dir.join("run.toml");
    std::fs::write(&cfg, "[replay]\nprefetch_depth = 0\nerror_buffer = 40.0\n").unwrap();
    let run_id = unique("srl");
    let extra = [
        "--config",
        cfg.to_str().unwrap(),
        "--samples-per-insert",
        "2",
        "--min-size-to-sample",
        "20",
    ];
    let server = Server::start("iceoryx2", &run_id, free_port(), &extra);
    let opts = ShmOptions::new(&run_id, MAX_ACTORS);
    let o = opts.clone();
    let actor = std::thread::spawn(move || {
        let mut sink = ShmTransitionSink::connect(&o, 3).unwrap();
        // The longest send: it blocks while the service holds the actor back.
        let mut longest = Duration::ZERO;
        for t in actor_transitions(3, 200) {
            let start = Instant::now();
            sink.send(&t).unwrap();
            longest = longest.max(start.elapsed());
        }
        longest
    });
    let mut admin = GrpcReplayAdmin::connect(&server.endpoint).unwrap();
    wait_size(&mut admin, 40);
    std::thread::sleep(Duration::from_millis(300));
    let s = admin.info().unwrap();
    assert_eq!(s.size, 40, "inserts went past the limiter");
    assert!(!s.rate_limiter.unwrap().can_insert);
    let mut learner = ShmBatchSource::connect(&opts, 1).unwrap();
    for _ in 0..6 {
        assert_eq!(learner.sample(64).unwrap().len(), 64);
    }
    let longest = actor.join().unwrap();
    assert!(
        longest >= Duration::from_millis(300),
        "no send was held back: {longest:?}"
    );
    let s = wait_size(&mut admin, 200);
    let r = s.rate_limiter.unwrap();
    assert_eq!((s.size, r.inserts, r.samples), (200, 200, 384));
    let _ = std::fs::remove_dir_all(dir);
}
