use super::*;
use types::synthetic::SyntheticActor;
use types::wire::TransitionEncoder;

fn config(min: u64, spi: f64, eb: f64) -> ReplayConfig {
    ReplayConfig {
        capacity: 100,
        min_size_to_sample: min,
        samples_per_insert: spi,
        error_buffer: eb,
        prefetch_batch_size: 4,
        prefetch_depth: 2,
        ..Default::default()
    }
}

/// Waits until `done` holds; the deadline only guards against a hang.
fn wait_until(what: &str, mut done: impl FnMut() -> bool) {
    let deadline = Instant::now() + Duration::from_secs(60);
    while !done() {
        assert!(Instant::now() < deadline, "timed out waiting for {what}");
        std::thread::sleep(Duration::from_millis(5));
    }
}

fn blocked_inserts(core: &Core) -> u32 {
    core.stats().rate_limiter.unwrap().blocked_inserts
}

fn request(actor: &mut SyntheticActor, enc: &mut TransitionEncoder, seq: u64) -> pb::InsertRequest {
    pb::InsertRequest {
        seq,
        transitions: vec![enc.encode(&actor.next_transition())],
    }
}

#[test]
fn insert_blocks_until_the_learner_samples() {
    // spi 1, min 4, buffer 2: after 6 inserts without samples the 7th must wait.
    let core = Core::new(config(4, 1.0, 2.0));
    let (mut actor, mut enc) = (SyntheticActor::new(0, 1, 4, 100), TransitionEncoder::new());
    for s in 0..6 {
        assert!(core
            .insert(&request(&mut actor, &mut enc, s), Wait::UntilAdmitted, "")
            .rejections
            .is_empty());
    }
    let blocked = request(&mut actor, &mut enc, 6);
    let c = core.clone();
    let waiter = std::thread::spawn(move || c.insert(&blocked, Wait::UntilAdmitted, ""));
    wait_until("the insert to block", || blocked_inserts(&core) == 1);
    assert_eq!(core.size(), 6);
    assert!(core.stats().rate_limiter.is_some_and(|r| !r.can_insert));
    core.sample(2, Some(Duration::from_secs(60))).unwrap();
    let resp = waiter.join().unwrap();
    assert_eq!(resp.accepted, 7);
    assert_eq!(core.size(), 7);
}

#[test]
fn sample_waits_for_min_size_then_prefetch_serves() {
    let core = Core::new(config(3, 0.0, 0.0));
    assert!(matches!(
        core.sample(2, Some(Duration::from_millis(30))),
        Err(SampleError::Timeout(..))
    ));
    let prefetcher = core.spawn_prefetcher();
    let (mut actor, mut enc) = (SyntheticActor::new(0, 1, 4, 100), TransitionEncoder::new());
    for s in 0..3 {
        core.insert(&request(&mut actor, &mut enc, s), Wait::UntilAdmitted, "");
    }
    let b = core.sample(4, Some(Duration::from_secs(60))).unwrap();
    assert_eq!(b.items.len(), 4);
    wait_until("a full prefetch queue", || core.prefetched_len() >= 2);
    core.shutdown();
    prefetcher.join().unwrap();
}

#[test]
fn checkpoint_round_trip_restores_items_frames_and_counters() {
    let core = Core::new(config(1, 0.0, 0.0));
    let (mut actor, mut enc) = (SyntheticActor::new(4, 2, 12, 6), TransitionEncoder::new());
    for s in 0..130 {
        core.insert(&request(&mut actor, &mut enc, s), Wait::UntilAdmitted, "");
    }
    core.sample(5, None).unwrap();
    let dir = std::env::temp_dir().join(format!("replay-ckpt-unit-{}", std::process::id()));
    let w = crate::checkpoint::write(&core, &dir).unwrap();
    assert_eq!(w.items, 100);
    let restored = Core::new(config(1, 0.0, 0.0));
    let (n, _) = crate::checkpoint::restore(&restored, &dir)
        .unwrap()
        .unwrap();
    assert_eq!(n, 100);
    {
        let (a, b) = (core.lock(), restored.lock());
        assert!(a.table.iter().eq(b.table.iter()));
        assert_eq!(
            (a.table.frames(), a.table.bytes()),
            (b.table.frames(), b.table.bytes())
        );
        assert_eq!(a.limiter, b.limiter);
        assert_eq!(a.episodes.success_rate, b.episodes.success_rate);
        assert!(
            a.episodes.success_rate.episodes > 0,
            "the synthetic actor ends episodes"
        );
    }
    // The actor's next transition refers to its last stored frames, which the restore kept.
    let next = request(&mut actor, &mut enc, 130);
    assert!(matches!(
        wire::transition_from_proto(&next.transitions[0])
            .unwrap()
            .obs,
        wire::ObsFrames::FromPrevious
    ));
    let resp = restored.insert(&next, Wait::UntilAdmitted, "");
    assert!(resp.rejections.is_empty(), "{:?}", resp.rejections);
    // A truncated file is an error naming the file, not a panic.
    let items = dir
        .join(crate::checkpoint::NAME)
        .join(crate::checkpoint::BUFFER);
    let len = std::fs::metadata(&items).unwrap().len();
    std::fs::OpenOptions::new()
        .write(true)
        .open(&items)
        .unwrap()
        .set_len(len - 3)
        .unwrap();
    let e = crate::checkpoint::restore(&Core::new(config(1, 0.0, 0.0)), &dir).unwrap_err();
    assert!(
        format!("{e:#}").contains(crate::checkpoint::BUFFER),
        "{e:#}"
    );
    let _ = std::fs::remove_dir_all(dir);
}

#[test]
fn periodic_writer_leaves_a_restorable_checkpoint_and_a_crash_mid_write_keeps_the_last() {
    let core = Core::new(config(1, 0.0, 0.0));
    let (mut actor, mut enc) = (SyntheticActor::new(2, 3, 12, 6), TransitionEncoder::new());
    for s in 0..40 {
        core.insert(&request(&mut actor, &mut enc, s), Wait::UntilAdmitted, "");
    }
    let dir = std::env::temp_dir().join(format!("replay-periodic-unit-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let writer =
        crate::periodic::spawn(core.clone(), dir.clone(), Duration::from_millis(200)).unwrap();
    let meta = dir.join(crate::checkpoint::NAME).join("meta.json");
    wait_until("a periodic checkpoint", || meta.exists());
    // Nothing new inserted: the writer does not rewrite (the file stays the same).
    let first = std::fs::metadata(&meta).unwrap().modified().unwrap();
    std::thread::sleep(Duration::from_millis(600));
    assert_eq!(std::fs::metadata(&meta).unwrap().modified().unwrap(), first);
    core.shutdown();
    writer.join().unwrap();
    let restored = Core::new(config(1, 0.0, 0.0));
    let (n, _) = crate::checkpoint::restore(&restored, &dir)
        .unwrap()
        .unwrap();
    assert_eq!(n, 40);
    assert!(core.lock().table.iter().eq(restored.lock().table.iter()));

    // A crash between a write's two renames: only `.old` and a half-written `.tmp` remain.
    let name = crate::checkpoint::NAME;
    std::fs::rename(dir.join(name), dir.join(format!("{name}.old"))).unwrap();
    std::fs::create_dir_all(dir.join(format!("{name}.tmp"))).unwrap();
    std::fs::write(
        dir.join(format!("{name}.tmp"))
            .join(crate::checkpoint::BUFFER),
        b"partial",
    )
    .unwrap();
    let again = Core::new(config(1, 0.0, 0.0));
    let (n, _) = crate::checkpoint::restore(&again, &dir).unwrap().unwrap();
    assert_eq!(n, 40, "the previous checkpoint survives a crash mid-write");
    // The next write replaces both.
    crate::checkpoint::write(&again, &dir).unwrap();
    assert!(dir.join(name).join("meta.json").exists());
    assert!(!dir.join(format!("{name}.old")).exists());
    let _ = std::fs::remove_dir_all(dir);
}

#[test]
fn resent_transitions_are_acknowledged_once_stored_even_across_a_restore() {
    let core = Core::new(config(1, 0.0, 0.0));
    let mut actor = SyntheticActor::new(3, 5, 8, 6);
    let sent: Vec<_> = (0..10).map(|_| actor.next_transition()).collect();
    let full = |ts: &[types::obs::Transition], seq| pb::InsertRequest {
        seq,
        transitions: ts
            .iter()
            .map(|t| wire::encode_transition(t, false))
            .collect(),
    };
    core.insert(&full(&sent[..6], 1), Wait::UntilAdmitted, "");
    // The acknowledgement was lost: the client resends 4..6 with the new 6..10.
    let resp = core.insert(&full(&sent[4..], 2), Wait::UntilAdmitted, "");
    assert!(resp.rejections.is_empty(), "{:?}", resp.rejections);
    assert_eq!(resp.accepted, 10);
    assert_eq!(core.stats().duplicates, 2);
    assert_eq!(core.size(), 10);
    // After a restart from a checkpoint the stored keys are known again.
    let dir = std::env::temp_dir().join(format!("replay-dup-unit-{}", std::process::id()));
    crate::checkpoint::write(&core, &dir).unwrap();
    let restored = Core::new(config(1, 0.0, 0.0));
    crate::checkpoint::restore(&restored, &dir)
        .unwrap()
        .unwrap();
    restored.insert(&full(&sent[7..], 3), Wait::UntilAdmitted, "");
    assert_eq!(restored.stats().duplicates, 3);
    assert_eq!(restored.size(), 10);
    let _ = std::fs::remove_dir_all(dir);
}

#[test]
fn a_cancelled_waiting_insert_stores_nothing_more() {
    // spi 1, min 4, buffer 2: the 7th insert waits for a sample that never comes.
    let core = Core::new(config(4, 1.0, 2.0));
    let (mut actor, mut enc) = (SyntheticActor::new(0, 1, 4, 100), TransitionEncoder::new());
    let mut reqs: Vec<_> = (0..7).map(|s| request(&mut actor, &mut enc, s)).collect();
    let waiting = reqs.pop().unwrap();
    for r in &reqs {
        core.insert(r, Wait::UntilAdmitted, "");
    }
    let cancelled = Arc::new(AtomicBool::new(false));
    let (c, flag) = (core.clone(), cancelled.clone());
    let waiter = std::thread::spawn(move || c.insert(&waiting, Wait::Cancellable(&flag), "peer"));
    wait_until("the insert to block", || blocked_inserts(&core) == 1);
    cancelled.store(true, Ordering::Release);
    waiter.join().unwrap();
    assert_eq!(core.size(), 6);
    assert_eq!(core.stats().rate_limiter.unwrap().blocked_inserts, 0);
}

/// A point cloud above `replay.max_frame_points` is refused (OVERSIZED, naming the limit) and
/// counted by that limit; one at the limit is stored.
#[test]
fn a_frame_above_the_configured_points_is_refused_and_counted_by_its_limit() {
    use types::obs::{Frame, Observation, PointCloud, Visual};
    let core = Core::new(ReplayConfig {
        max_frame_points: 100,
        ..config(1, 0.0, 0.0)
    });
    let cloud = |n: usize| {
        Arc::new(Frame {
            visual: Visual::Points(PointCloud {
                xyz: vec![0.5; 3 * n],
                rgb: vec![],
            }),
            vector: vec![0.0; 4],
        })
    };
    let transition = |actor_id: u32, points: usize| Transition {
        actor_id,
        obs: Observation::after_reset(cloud(points), types::obs::STACK),
        next_obs: Observation::after_reset(cloud(points), types::obs::STACK),
        ..SyntheticActor::new(actor_id, 1, 4, 100).next_transition()
    };
    let send = |t: &Transition| {
        let req = pb::InsertRequest {
            seq: 0,
            transitions: vec![wire::encode_transition(t, false)],
        };
        core.insert(&req, Wait::Never, "")
    };
    assert!(send(&transition(1, 100)).rejections.is_empty());
    let r = send(&transition(2, 101));
    assert_eq!(r.rejections.len(), 1);
    assert_eq!(r.rejections[0].reason, wire::RejectReason::Oversized as i32);
    assert!(
        r.rejections[0].message.contains("101 points")
            && r.rejections[0]
                .message
                .contains("replay.max_frame_points = 100"),
        "{}",
        r.rejections[0].message
    );
    let stats = core.stats();
    assert_eq!(stats.size, 1);
    assert_eq!(stats.refused_by_limit.get("max_frame_points"), Some(&1));
    assert_eq!(stats.rejected_by_reason.get("OVERSIZED"), Some(&1));
}

/// The service keeps state for at most 4 × `max_actors` actor ids: a new id then forgets the
/// longest-silent unconnected actor, and is refused (STREAM_LIMIT, counted) while every known
/// actor holds a lease.
#[test]
fn new_actor_ids_beyond_what_the_service_keeps_forget_idle_ones_or_are_refused() {
    let core = Core::new(ReplayConfig {
        max_actors: 1,
        ..config(1, 0.0, 0.0)
    });
    let kept = KEPT_ACTORS_PER_MAX_ACTORS as u32;
    for id in 0..kept {
        core.claim_actor(id, 100 + id as u64).unwrap();
        core.stream_opened(id);
    }
    let e = core.claim_actor(kept, 999).unwrap_err();
    assert_eq!(e.reason, wire::RejectReason::StreamLimit);
    assert!(e.message.contains("replay.max_actors"), "{e}");
    assert_eq!(core.stats().refused_by_limit.get("max_actors"), Some(&1));
    // Actor 0 disconnects: the new id takes its place, and actor 0's state is gone.
    core.release_actor(0, 100);
    core.stream_closed(0);
    core.claim_actor(kept, 999).unwrap();
    core.stream_opened(kept);
    let ids: Vec<u32> = core.stats().actors.iter().map(|a| a.actor_id).collect();
    assert_eq!(ids, (1..=kept).collect::<Vec<_>>());
}
