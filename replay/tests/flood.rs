//! Multi-process: memory stays bounded under a flood through one actor token (issue 36 item 2).
//! `replay serve` runs with per-role tokens and small limits; a well-behaved actor holds its
//! stream, a learner samples, and then the flood (`replay::soak::flood`) opens more insert
//! streams under the same actor token than the service admits, each sending the largest
//! requests it accepts (octrees of every leaf, 1 MiB requests) without waiting for
//! acknowledgements. Twice: with the rate limiter open (the table evicts by bytes) and with it
//! holding inserts back (the streams' queues fill). The service's resident memory stays within
//! its bound (`transport::grpc::server::memory_bound`) over what it held before the flood, the
//! actor keeps inserting and the learner keeps sampling, and the refused streams are counted
//! by the limit that refused them.

mod support;

use std::path::Path;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use replay::soak::flood::{Flood, FloodConfig};
use support::{free_port, temp_dir, Server};
use transport::auth::{ClientOptions, Token};
use transport::grpc::{GrpcBatchSource, GrpcReplayAdmin, GrpcTransitionSink};
use transport::TransitionSink;
use types::config::replay::ReplayConfig;
use types::synthetic::SyntheticActor;

const MIB: u64 = 1 << 20;
/// Allocator slack over the bound: glibc's per-thread arenas keep what they freed.
const SLACK: u64 = 48 * MIB;

fn options(secret: &str) -> ClientOptions {
    ClientOptions {
        token: Some(Token::new(secret).unwrap()),
        tls_ca: None,
    }
}

/// The service's limits in this test: a 64 MiB table, 1 MiB requests, 2 MiB stream queues,
/// 12 streams per credential and 14 in all, point clouds of at most 1024 points.
fn limits() -> ReplayConfig {
    ReplayConfig {
        max_actors: 4,
        max_bytes: 64 * MIB,
        max_insert_message_mib: 1,
        max_stream_queue_mib: 2,
        max_insert_streams: 14,
        max_insert_streams_per_credential: 12,
        max_frame_points: 1024,
        ..Default::default()
    }
}

fn write_config(dir: &Path) -> std::path::PathBuf {
    let c = limits();
    for (role, secret) in [
        ("actor", "flood-actor-token-0123456789"),
        ("learner", "flood-learner-token-012345"),
    ] {
        std::fs::write(dir.join(format!("{role}.token")), format!("{secret}\n")).unwrap();
    }
    let toml = format!(
        "capacity = 100000\nmax_actors = {}\nmax_bytes = {}\nmax_insert_message_mib = {}\n\
         max_stream_queue_mib = {}\nmax_insert_streams = {}\nmax_insert_streams_per_credential = {}\nmax_frame_points = {}\n\
         [auth.roles]\nactor = \"{d}/actor.token\"\nlearner = \"{d}/learner.token\"\noperator = \"{d}/learner.token.op\"\n",
        c.max_actors,
        c.max_bytes,
        c.max_insert_message_mib,
        c.max_stream_queue_mib,
        c.max_insert_streams,
        c.max_insert_streams_per_credential,
        c.max_frame_points,
        d = dir.display()
    );
    std::fs::write(
        dir.join("learner.token.op"),
        "flood-operator-token-0123456\n",
    )
    .unwrap();
    let path = dir.join("replay.toml");
    std::fs::write(&path, toml).unwrap();
    path
}

/// Resident memory of `pid` in bytes.
fn rss(pid: u32) -> u64 {
    (replay::procfs::sample(Some(pid))
        .expect("replay serve is running")
        .rss_mb
        * MIB as f64) as u64
}

/// One phase: a service with `limiter` flags, the actor, the learner, then the flood until
/// it sent `flood_bytes` and both clients made progress beside it.
fn flood_phase(name: &str, limiter: &[&str], flood_bytes: u64) {
    let dir = temp_dir(name);
    let config = write_config(&dir);
    let mut args = vec![
        "--config",
        config.to_str().unwrap(),
        "--min-size-to-sample",
        "64",
    ];
    args.extend_from_slice(limiter);
    let actor = options("flood-actor-token-0123456789");
    let learner = options("flood-learner-token-012345");
    let server = Server::start_as("grpc", &support::unique(name), free_port(), &args, &learner);
    let endpoint = server.endpoint.clone();
    let pid = server.child.id();

    let stop = Arc::new(AtomicBool::new(false));
    let accepted = Arc::new(AtomicU64::new(0));
    let sampled = Arc::new(AtomicU64::new(0));
    let well_behaved = {
        let (stop, accepted, endpoint, actor) = (
            stop.clone(),
            accepted.clone(),
            endpoint.clone(),
            actor.clone(),
        );
        std::thread::spawn(move || {
            let mut sink = GrpcTransitionSink::connect_with(&endpoint, &actor).unwrap();
            let mut a = SyntheticActor::new(1, 3, 300, 100);
            while !stop.load(Ordering::Relaxed) {
                let Ok(ack) = sink.send(&a.next_transition()) else {
                    break;
                };
                accepted.store(ack.accepted, Ordering::Relaxed);
            }
        })
    };
    let sampler = {
        let (stop, sampled, endpoint, learner) = (
            stop.clone(),
            sampled.clone(),
            endpoint.clone(),
            learner.clone(),
        );
        std::thread::spawn(move || {
            let mut source = GrpcBatchSource::connect_with(&endpoint, &learner).unwrap();
            while !stop.load(Ordering::Relaxed) {
                if source.sample_once(16, Duration::from_millis(500)).is_ok() {
                    sampled.fetch_add(1, Ordering::Relaxed);
                }
                std::thread::sleep(Duration::from_millis(50));
            }
        })
    };
    let wait = |what: &str, done: &dyn Fn() -> bool| {
        let start = Instant::now();
        while !done() {
            assert!(start.elapsed() < Duration::from_secs(120), "{name}: {what}");
            std::thread::sleep(Duration::from_millis(50));
        }
    };
    wait("the actor's stream and the learner's samples", &|| {
        accepted.load(Ordering::Relaxed) > 100 && sampled.load(Ordering::Relaxed) > 0
    });
    let before = rss(pid);
    let bound = transport::grpc::server::memory_bound(&limits());
    let (accepted_then, sampled_then) = (
        accepted.load(Ordering::Relaxed),
        sampled.load(Ordering::Relaxed),
    );
    let flood = Flood::start(FloodConfig {
        endpoint: endpoint.clone(),
        client: actor.clone(),
        streams: 16,
        first_actor_id: 100,
        request_bytes: (MIB - 64 * 1024) as usize,
    })
    .unwrap();
    let mut peak = before;
    let start = Instant::now();
    loop {
        peak = peak.max(rss(pid));
        let done = flood.sent_bytes() >= flood_bytes
            && accepted.load(Ordering::Relaxed) >= accepted_then + 100
            && sampled.load(Ordering::Relaxed) >= sampled_then + 10;
        if done {
            break;
        }
        assert!(
            start.elapsed() < Duration::from_secs(180),
            "{name}: the flood sent {} MiB, the actor's acknowledged transitions {} -> {}, the \
             learner's batches {} -> {}",
            flood.sent_bytes() / MIB,
            accepted_then,
            accepted.load(Ordering::Relaxed),
            sampled_then,
            sampled.load(Ordering::Relaxed)
        );
        std::thread::sleep(Duration::from_millis(20));
    }
    let sent = flood.sent_bytes();
    let mut admin = GrpcReplayAdmin::connect_with(&endpoint, &learner).unwrap();
    let stats = admin.info().unwrap();
    flood.stop();
    stop.store(true, Ordering::Relaxed);
    eprintln!(
        "{name}: flood sent {} MiB; replay RSS {} MiB before, {} MiB peak, bound {} MiB over before \
         (+{} slack); table {} MiB of {} MiB, {} evicted for bytes; refused by limit {:?}",
        sent / MIB,
        before / MIB,
        peak / MIB,
        bound / MIB,
        SLACK / MIB,
        stats.frame_bytes / MIB,
        stats.max_bytes / MIB,
        stats.evicted_for_bytes,
        stats.refused_by_limit
    );
    assert!(
        peak <= before + bound + SLACK,
        "{name}: peak RSS {} MiB above {} MiB before + {} MiB bound + slack",
        peak / MIB,
        before / MIB,
        bound / MIB
    );
    // 1 actor + 16 flood streams under one credential of 12 places.
    assert!(
        stats
            .refused_by_limit
            .get("max_insert_streams_per_credential")
            .copied()
            .unwrap_or(0)
            > 0,
        "{stats:?}"
    );
    // The table holds at most its budget but for the newest item (under 1 MiB).
    assert!(stats.frame_bytes <= stats.max_bytes + MIB, "{stats:?}");
    // The clients end with the service (a send blocked on a full window gives up then).
    drop(server);
    drop((well_behaved, sampler));
}

/// With the limiter open (MinSize only) the flood is stored: the table keeps its byte budget by
/// evicting, with four times the budget sent. With the limiter holding inserts back (one sample
/// per insert, a learner sampling 16 every 50 ms) the flood's requests wait in the streams'
/// bounded queues, then in HTTP/2. One after the other: each phase's figures are its own.
#[test]
fn a_flood_through_one_actor_token_stays_within_the_memory_bound() {
    flood_phase(
        "flood_open",
        &["--samples-per-insert", "0"],
        4 * limits().max_bytes,
    );
    flood_phase(
        "flood_held",
        &["--samples-per-insert", "1", "--error-buffer", "64"],
        96 * MIB,
    );
}
