//! `replay serve` over iceoryx2 with several actor processes and one learner client.

mod support;

use std::time::{Duration, Instant};

use proto::v1 as pb;
use support::*;
use transport::grpc::GrpcReplayAdmin;
use transport::shm::{
    self, ShmBatchSource, ShmTransitionSink, ShmWeightsPublisher, ShmWeightsSubscriber, Topic,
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
    let mut sink = ShmTransitionSink::connect(&shm_options(&run_id, MAX_ACTORS), id).unwrap();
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
    let mut learner = ShmBatchSource::connect(&shm_options(&run_id, MAX_ACTORS), 2).unwrap();
    for n in [64, 64, 7] {
        let batch = learner.sample(n).unwrap();
        assert_eq!(batch.len(), n);
        for t in batch {
            assert_eq!(&t, &expected[&(t.actor_id, t.episode_id, t.step)]);
        }
    }
}

/// Raw bytes as a sample's payload (a message that is not protobuf).
struct Raw<'a>(&'a [u8]);

impl shm::Encode for Raw<'_> {
    fn payload_len(&self) -> usize {
        self.0.len()
    }
    fn write_payload(&self, buf: &mut &mut [std::mem::MaybeUninit<u8>]) -> anyhow::Result<()> {
        for (b, v) in buf.iter_mut().zip(self.0) {
            b.write(*v);
        }
        Ok(())
    }
}

#[test]
fn bad_payloads_are_counted_and_nothing_is_lost() {
    let run_id = unique("sb");
    let server = Server::start("iceoryx2", &run_id, free_port(), &[]);
    let mut sink = ShmTransitionSink::connect(&shm_options(&run_id, MAX_ACTORS), 9).unwrap();
    let ts = actor_transitions(9, 4);
    sink.send(&ts[0]).unwrap();
    // A raw publisher of the run sends garbage and a non-finite transition; one without the
    // run's secret sends garbage and a good transition.
    let node = shm::node("bad-actor").unwrap();
    let factory = shm::open(&node, &run_id, Topic::Transitions, MAX_ACTORS).unwrap();
    let give_up = Duration::from_secs(5);
    let raw = shm::publisher(&factory, (&secret(), Topic::Transitions), 1024, give_up).unwrap();
    shm::publish(&raw, &Raw(&[0xFF; 16])).unwrap();
    let mut nan = encode_transition(&ts[1], false);
    nan.action[0] = f32::INFINITY;
    let request = |t| pb::InsertRequest {
        seq: 1,
        transitions: vec![t],
    };
    shm::publish(&raw, &request(nan)).unwrap();
    let other = shm::RunSecret::generate().unwrap();
    let foreign = shm::publisher(&factory, (&other, Topic::Transitions), 1024, give_up).unwrap();
    shm::publish(&foreign, &Raw(&[0xFF; 16])).unwrap();
    shm::publish(&foreign, &request(encode_transition(&ts[3], false))).unwrap();
    let mut unsealed = foreign.port().loan_slice(16).unwrap();
    unsealed.payload_mut().copy_from_slice(&[0xFF; 16]);
    unsealed.send().unwrap();
    sink.send(&ts[2]).unwrap();
    let mut admin = GrpcReplayAdmin::connect(&server.endpoint).unwrap();
    let start = Instant::now();
    let stats = loop {
        let s = admin.info().unwrap();
        if s.total_rejected >= 5 && s.size >= 2 {
            break s;
        }
        assert!(start.elapsed() < Duration::from_secs(10), "{s:?}");
        std::thread::sleep(Duration::from_millis(20));
    };
    assert_eq!((stats.size, stats.total_rejected), (2, 5));
    assert_eq!(stats.rejected_by_reason["BAD_SHAPE"], 1);
    assert_eq!(stats.rejected_by_reason["NON_FINITE"], 1);
    assert_eq!(stats.rejected_by_reason["UNAUTHENTICATED"], 3);
}

#[test]
fn weights_over_iceoryx2_reach_late_joiners() {
    let opts = shm_options(&unique("sw"), MAX_ACTORS);
    let mut publisher = ShmWeightsPublisher::connect(&opts).unwrap();
    publisher
        .publish(&PolicyWeights {
            version: 1,
            num_timesteps: 10,
            safetensors: types::synthetic::policy_export(200_000, 1),
            curriculum: None,
        })
        .unwrap();
    publisher
        .publish(&PolicyWeights {
            version: 2,
            num_timesteps: 20,
            safetensors: types::synthetic::policy_export(200_000, 2),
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
    assert_eq!((w.version, w.num_timesteps), (2, 20));
    assert_eq!(types::synthetic::export_stamp(&w.safetensors), Some(2));
}

#[test]
fn weights_from_a_shm_learner_reach_grpc_and_shm_actors() {
    use transport::grpc::{GrpcWeightsPublisher, GrpcWeightsSubscriber};
    use transport::FanoutPublisher;
    let run_id = unique("swb");
    let server = Server::start("both", &run_id, free_port(), &[]);
    let opts = shm_options(&run_id, MAX_ACTORS);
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
    let opts = shm_options(&run_id, MAX_ACTORS);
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

/// Child role: a process of the test's user without the run's secret (it makes its own) that
/// forges, every 2 ms until killed, weights of a newer version, stats holding every actor
/// back, transitions of actor 3 and sample requests.
#[test]
#[ignore = "child role: run by its parent test (support::spawn_child)"]
fn child_foreign_process() {
    let run_id = child_env("LG_RUN_ID");
    let own = shm::RunSecret::generate().unwrap();
    let node = shm::node("foreign").unwrap();
    let port = |topic, len| {
        let f = shm::open(&node, &run_id, topic, MAX_ACTORS).unwrap();
        let p = shm::publisher(&f, (&own, topic), len, Duration::from_millis(100)).unwrap();
        (f, p)
    };
    let (_w, weights) = port(Topic::Weights, 1 << 16);
    let (_s, stats) = port(Topic::Stats, 4096);
    let (_t, transitions) = port(Topic::Transitions, 1 << 16);
    let (_r, requests) = port(Topic::SampleRequests, 64);
    let held = pb::ReplayStats {
        rate_limiter: Some(pb::RateLimiterState {
            can_insert: false,
            ..Default::default()
        }),
        ..Default::default()
    };
    let forged = actor_transitions(3, 1)[0].clone();
    // Bounded, so that a parent that died without killing it leaves nothing running for long.
    for version in 1..30_000 {
        let w = pb::PolicyWeights {
            version,
            num_timesteps: 1,
            safetensors: types::synthetic::policy_export(1000, 666).into(),
            curriculum: None,
        };
        let insert = pb::InsertRequest {
            seq: version,
            transitions: vec![encode_transition(&forged, false)],
        };
        let request = pb::SampleRequest {
            batch_size: 4,
            request_id: version,
            ..Default::default()
        };
        let _ = shm::publish(&weights, &w);
        let _ = shm::publish(&stats, &held);
        let _ = shm::publish(&transitions, &insert);
        let _ = shm::publish(&requests, &request);
        std::thread::sleep(Duration::from_millis(2));
    }
}

#[test]
fn a_process_without_the_run_secret_cannot_feed_weights_hold_actors_or_insert() {
    let run_id = unique("sf");
    let server = Server::start("iceoryx2", &run_id, free_port(), &[]);
    let mut admin = GrpcReplayAdmin::connect(&server.endpoint).unwrap();
    /// Kills the forger however the test ends.
    struct Forger(std::process::Child);
    impl Drop for Forger {
        fn drop(&mut self) {
            let _ = self.0.kill();
            let _ = self.0.wait();
        }
    }
    let _forger = Forger(spawn_child(
        "child_foreign_process",
        &[("LG_RUN_ID", run_id.clone())],
    ));
    let unauthenticated = |admin: &mut GrpcReplayAdmin| {
        let s = admin.info().unwrap();
        (
            s.rejected_by_reason
                .get("UNAUTHENTICATED")
                .copied()
                .unwrap_or(0),
            s,
        )
    };
    // The forger is at work once the service drops its messages.
    let start = Instant::now();
    while unauthenticated(&mut admin).0 < 20 {
        assert!(
            start.elapsed() < Duration::from_secs(20),
            "the forger never published"
        );
        std::thread::sleep(Duration::from_millis(20));
    }

    let opts = shm_options(&run_id, MAX_ACTORS);
    let mut weights = ShmWeightsSubscriber::connect(&opts, 1).unwrap();
    let mut sink = ShmTransitionSink::connect(&opts, 1).unwrap();
    // Its `can_insert = false` stats hold no one back: every send goes through at once.
    for t in actor_transitions(1, 40) {
        assert!(!sink.send(&t).unwrap().should_wait);
    }
    // Its weights never reach the actor ...
    let start = Instant::now();
    while weights.refused() < 5 {
        assert_eq!(
            weights.poll_latest().unwrap(),
            None,
            "a forged version got through"
        );
        assert!(
            start.elapsed() < Duration::from_secs(20),
            "no forged weights seen"
        );
        std::thread::sleep(Duration::from_millis(5));
    }
    // ... while the run's learner's do.
    let mut learner = ShmWeightsPublisher::connect(&opts).unwrap();
    let real = PolicyWeights {
        version: 1,
        num_timesteps: 5,
        safetensors: types::synthetic::policy_export(1000, 1),
        curriculum: None,
    };
    learner.publish(&real).unwrap();
    let start = Instant::now();
    let got = loop {
        if let Some(w) = weights.poll_latest().unwrap() {
            break w;
        }
        assert!(
            start.elapsed() < Duration::from_secs(10),
            "the learner's weights never came"
        );
        std::thread::sleep(Duration::from_millis(5));
    };
    assert_eq!(got, real);
    // Only the actor's own transitions are stored; the forger's are counted.
    let start = Instant::now();
    let stats = loop {
        let (n, s) = unauthenticated(&mut admin);
        if s.size >= 40 && n > 20 {
            break s;
        }
        assert!(start.elapsed() < Duration::from_secs(10), "{s:?}");
        std::thread::sleep(Duration::from_millis(20));
    };
    assert_eq!(stats.size, 40);
    assert!(
        stats
            .actors
            .iter()
            .all(|a| a.actor_id != 3 || a.inserted == 0),
        "{:?}",
        stats.actors
    );
}
