//! An actor stays `alive` in the stats while connected, even when silent past
//! `replay.actor_timeout_s`, and turns gone within a bounded time after `kill -9`, over
//! both transports.

mod support;

use std::time::{Duration, Instant};

use proto::v1 as pb;
use support::*;
use transport::grpc::{GrpcReplayAdmin, GrpcTransitionSink};
use transport::shm::ShmTransitionSink;
use transport::TransitionSink;

const ACTOR: u32 = 5;
const SENT: usize = 12;
const TIMEOUT_S: &str = "1";

/// Child role: sends a few transitions, then stays connected and silent until killed.
#[test]
#[ignore = "child role: run by its parent test (support::spawn_child)"]
fn child_silent_actor() {
    let transport = child_env("LG_LIVENESS_TRANSPORT");
    let mut sink: Box<dyn TransitionSink> = if transport == "grpc" {
        Box::new(GrpcTransitionSink::connect(&child_env("LG_ENDPOINT")).unwrap())
    } else {
        let run_id = child_env("LG_RUN_ID");
        Box::new(ShmTransitionSink::connect(&shm_options(&run_id, 8), ACTOR).unwrap())
    };
    for t in actor_transitions(ACTOR, SENT) {
        sink.send(&t).unwrap();
    }
    std::thread::sleep(Duration::from_secs(60));
}

fn actor_row(admin: &mut GrpcReplayAdmin) -> Option<pb::ActorCounters> {
    admin
        .info()
        .unwrap()
        .actors
        .into_iter()
        .find(|a| a.actor_id == ACTOR)
}

/// Polls until `done` holds for this actor's row, for at most `limit`; returns the time taken.
fn wait_for(
    admin: &mut GrpcReplayAdmin,
    limit: Duration,
    what: &str,
    done: impl Fn(&pb::ActorCounters) -> bool,
) -> Duration {
    let start = Instant::now();
    loop {
        let row = actor_row(admin);
        if row.as_ref().is_some_and(&done) {
            return start.elapsed();
        }
        assert!(
            start.elapsed() < limit,
            "{what} not within {limit:?}: {row:?}"
        );
        std::thread::sleep(Duration::from_millis(50));
    }
}

fn killed_actor_turns_gone(transport: &str) {
    let run_id = unique("live");
    let server = Server::start(
        transport,
        &run_id,
        free_port(),
        &["--actor-timeout-s", TIMEOUT_S],
    );
    let mut admin = GrpcReplayAdmin::connect(&server.endpoint).unwrap();
    let mut child = spawn_child(
        "child_silent_actor",
        &[
            ("LG_LIVENESS_TRANSPORT", transport.to_string()),
            ("LG_ENDPOINT", server.endpoint.clone()),
            ("LG_RUN_ID", run_id.clone()),
        ],
    );
    wait_for(
        &mut admin,
        Duration::from_secs(20),
        "all transitions in",
        |a| a.inserted == SENT as u64 && a.alive,
    );
    // Silent for three timeouts, yet connected: still alive.
    std::thread::sleep(Duration::from_secs(3));
    let row = actor_row(&mut admin).unwrap();
    assert!(
        row.alive,
        "{transport}: a connected silent actor was marked gone: {row:?}"
    );
    child.kill().unwrap();
    child.wait().unwrap();
    let took = wait_for(
        &mut admin,
        Duration::from_secs(8),
        "gone after kill -9",
        |a| !a.alive,
    );
    eprintln!("{transport}: actor gone {took:?} after kill -9");
    let row = actor_row(&mut admin).unwrap();
    assert_eq!(row.inserted, SENT as u64, "its counters stay: {row:?}");
}

#[test]
fn grpc_actor_killed_turns_gone() {
    killed_actor_turns_gone("grpc");
}

#[test]
fn shm_actor_killed_turns_gone() {
    killed_actor_turns_gone("iceoryx2");
}
