//! The replay service's end of iceoryx2, on two polling threads with their own nodes:
//! - ingest: drains the actors' transitions (pausing while the rate limiter blocks inserts,
//!   which back-pressures the publishers) and publishes stats for the actors;
//! - batches: answers the learner's sample requests from the prefetch queue, so a batch
//!   never waits behind a round of inserts.

use std::collections::VecDeque;
use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::Result;
use prost::Message;
use proto::v1 as pb;
use types::wire::{SampleReply, WireError};

use crate::backend::{ReplayBackend, SampleError, Wait};
use crate::shm::{self, RunSecret, Topic};

const STATS_EVERY: Duration = Duration::from_millis(20);
/// How often the actors' iceoryx2 nodes are checked for liveness.
const NODES_EVERY: Duration = Duration::from_secs(1);
/// Transitions drained per loop iteration before serving the learner again.
const DRAIN_PER_ROUND: usize = 512;
/// How long a batch waits for its learner to attach before it is dropped.
const BATCH_DELIVERY: Duration = Duration::from_millis(200);
/// How long the batch thread waits on the prefetch queue before polling requests again.
const BATCH_WAIT: Duration = Duration::from_millis(2);
/// Poll interval while traffic flows, and after [`IDLE_AFTER`] without any.
const POLL_BUSY: Duration = Duration::from_micros(50);
const POLL_IDLE: Duration = Duration::from_millis(1);
const IDLE_AFTER: Duration = Duration::from_millis(100);

/// Sleeps between polls: briefly while messages arrive, longer once the topic has been quiet
/// for [`IDLE_AFTER`], so an idle service does not wake 20,000 times a second per thread.
struct PollPacer {
    last_busy: Instant,
}

impl PollPacer {
    fn new() -> Self {
        Self {
            last_busy: Instant::now(),
        }
    }

    fn busy(&mut self) {
        self.last_busy = Instant::now();
    }

    fn interval(&self) -> Duration {
        if self.last_busy.elapsed() < IDLE_AFTER {
            POLL_BUSY
        } else {
            POLL_IDLE
        }
    }

    fn idle(&self) {
        std::thread::sleep(self.interval());
    }
}

/// Marks which actors' iceoryx2 nodes are alive, every [`NODES_EVERY`] until shutdown (on its
/// own thread: listing nodes reads the file system, which the polling thread must not wait on).
fn watch_nodes(backend: Arc<dyn ReplayBackend>) {
    while !backend.is_shutdown() {
        match shm::alive_actor_nodes(&backend.config().run_id) {
            Ok(alive) => backend.set_shm_nodes_alive(&alive),
            Err(e) => tracing::debug!("{e:#}"),
        }
        std::thread::sleep(NODES_EVERY);
    }
}

/// Starts the two polling threads (and the node watcher) and waits until their ports are open.
/// Every message is sealed and checked with the run's `secret`.
pub fn spawn(
    backend: Arc<dyn ReplayBackend>,
    secret: RunSecret,
) -> Result<Vec<std::thread::JoinHandle<()>>> {
    let watched = backend.clone();
    std::thread::Builder::new()
        .name("iceoryx2-nodes".into())
        .spawn(move || watch_nodes(watched))?;
    let ingest = spawn_polling("iceoryx2", backend.clone(), secret.clone(), ingest)?;
    let batches = spawn_polling("iceoryx2-batches", backend, secret, serve_batches)?;
    Ok(vec![ingest, batches])
}

type Polling =
    fn(&dyn ReplayBackend, &RunSecret, &std::sync::mpsc::Sender<Result<(), String>>) -> Result<()>;

/// Starts one polling thread and waits until its ports are open.
fn spawn_polling(
    name: &str,
    backend: Arc<dyn ReplayBackend>,
    secret: RunSecret,
    body: Polling,
) -> Result<std::thread::JoinHandle<()>> {
    let (ready_tx, ready_rx) = std::sync::mpsc::channel();
    let thread = name.to_string();
    let handle = std::thread::Builder::new()
        .name(thread.clone())
        .spawn(move || {
            if let Err(e) = body(backend.as_ref(), &secret, &ready_tx) {
                tracing::error!("{thread} transport stopped: {e:#}");
                let _ = ready_tx.send(Err(format!("{e:#}")));
            }
        })?;
    match ready_rx.recv() {
        Ok(Ok(())) => Ok(handle),
        Ok(Err(e)) => anyhow::bail!(e),
        Err(_) => anyhow::bail!("{name} thread ended before it was ready"),
    }
}

fn ingest(
    backend: &dyn ReplayBackend,
    secret: &RunSecret,
    ready: &std::sync::mpsc::Sender<Result<(), String>>,
) -> Result<()> {
    let c = backend.config();
    let node = shm::node("replay")?;
    let give_up = Duration::from_secs(5);
    let tf = shm::open(&node, &c.run_id, Topic::Transitions, c.max_actors)?;
    let sf = shm::open(&node, &c.run_id, Topic::Stats, c.max_actors)?;
    let mut transitions = shm::subscriber(&tf, (secret, Topic::Transitions))?;
    let stats_pub = shm::publisher(&sf, (secret, Topic::Stats), 4096, give_up)?;
    let _ = ready.send(Ok(()));
    tracing::info!(
        "iceoryx2 services under lunar_grasp/{}/ (max {} actors)",
        c.run_id,
        c.max_actors
    );
    let max_bytes = c.max_message_mib << 20;
    // Each sink numbers its messages: a gap means iceoryx2 lost or reordered one.
    let mut last_seq: std::collections::HashMap<u32, u64> = std::collections::HashMap::new();
    let mut last_stats = Instant::now() - STATS_EVERY;
    let mut pacer = PollPacer::new();
    while !backend.is_shutdown() {
        let mut busy = false;
        // Inserts: only while the limiter admits them; otherwise leave samples queued in
        // shared memory so the actors' publishers wait.
        for _ in 0..DRAIN_PER_ROUND {
            if !backend.can_insert() {
                break;
            }
            // One copy into `Bytes`: the frames' bytes fields become slices of it.
            let received = transitions.with_next(|bytes| {
                (bytes.len() <= max_bytes)
                    .then(|| pb::InsertRequest::decode(bytes::Bytes::copy_from_slice(bytes)))
                    .ok_or(bytes.len())
            })?;
            let Some(received) = received else {
                break;
            };
            busy = true;
            let decoded = match received {
                Ok(Ok(decoded)) => decoded,
                Ok(Err(len)) => {
                    let e = WireError::new(
                        types::wire::RejectReason::Oversized,
                        format!("{len} bytes > {max_bytes}"),
                    );
                    count_bad(backend, 0, &e);
                    continue;
                }
                Err(e) => {
                    let e =
                        WireError::new(types::wire::RejectReason::Unauthenticated, e.to_string());
                    count_bad(backend, 0, &e);
                    continue;
                }
            };
            match decoded {
                Ok(req) => {
                    // A message is one actor's (its sink's): one that mixes actor ids is refused.
                    let first = req.transitions.first().map(|t| t.actor_id);
                    if let Some(t) = req.transitions.iter().find(|t| Some(t.actor_id) != first) {
                        let e = WireError::new(
                            types::wire::RejectReason::ForeignActor,
                            format!(
                                "one message carries transitions of actors {} and {}",
                                first.unwrap_or_default(),
                                t.actor_id
                            ),
                        );
                        count_bad(backend, first.unwrap_or_default(), &e);
                        continue;
                    }
                    if let Some(t) = req.transitions.first() {
                        let prev = last_seq.insert(t.actor_id, req.seq).unwrap_or(0);
                        if req.seq != prev + 1 {
                            tracing::warn!(
                                "iceoryx2: actor {} message {} after {prev}",
                                t.actor_id,
                                req.seq
                            );
                        }
                    }
                    let resp = backend.insert(&req, Wait::Never, "shm");
                    for r in &resp.rejections {
                        tracing::warn!(
                            "iceoryx2: rejected transition from actor {}: {}",
                            req.transitions[r.index as usize].actor_id,
                            r.message
                        );
                    }
                }
                Err(e) => count_bad(backend, 0, &WireError::undecodable(&e)),
            }
        }
        if last_stats.elapsed() >= STATS_EVERY {
            let _ = shm::publish(&stats_pub, &backend.stats())?;
            last_stats = Instant::now();
        }
        if busy {
            pacer.busy();
        } else {
            pacer.idle();
        }
    }
    Ok(())
}

/// Answers sample requests in arrival order, each from the prefetch queue as soon as a batch
/// is ready there.
fn serve_batches(
    backend: &dyn ReplayBackend,
    secret: &RunSecret,
    ready: &std::sync::mpsc::Sender<Result<(), String>>,
) -> Result<()> {
    let c = backend.config();
    let node = shm::node("replay-batches")?;
    let rf = shm::open(&node, &c.run_id, Topic::SampleRequests, c.max_actors)?;
    let bf = shm::open(&node, &c.run_id, Topic::Batches, c.max_actors)?;
    let mut requests = shm::subscriber(&rf, (secret, Topic::SampleRequests))?;
    let batches = shm::publisher(
        &bf,
        (secret, Topic::Batches),
        2 << 20,
        Duration::from_secs(5),
    )?;
    let _ = ready.send(Ok(()));
    let mut pending: VecDeque<pb::SampleRequest> = VecDeque::new();
    let mut pacer = PollPacer::new();
    while !backend.is_shutdown() {
        let refused = requests.refused();
        while let Some(req) = shm::receive::<pb::SampleRequest>(&mut requests)? {
            pending.push_back(req);
            pacer.busy();
        }
        for _ in refused..requests.refused() {
            let e = WireError::new(
                types::wire::RejectReason::Unauthenticated,
                "a sample request not sealed with the run's secret",
            );
            backend.count_rejection(0, &e);
        }
        let Some(req) = pending.front() else {
            pacer.idle();
            continue;
        };
        let cut = match backend.sample(req.batch_size as usize, Some(BATCH_WAIT)) {
            Ok(cut) => Ok(cut),
            Err(SampleError::Timeout(..)) => continue,
            Err(e) => Err(e.to_string()),
        };
        // Encoded from the stored frames straight into the sample (one copy of each frame).
        let resp = match &cut {
            Ok(c) => SampleReply::batch(req.request_id, &c.items, Some(c.rate_limiter)),
            Err(e) => SampleReply::error(req.request_id, e.clone()),
        };
        shm::publish_delivered(&batches, &shm::Direct(&resp), BATCH_DELIVERY).unwrap_or_else(|e| {
            tracing::debug!("iceoryx2: batch for request {}: {e}", req.request_id)
        });
        pending.pop_front();
    }
    Ok(())
}

fn count_bad(backend: &dyn ReplayBackend, actor_id: u32, e: &WireError) {
    tracing::warn!("iceoryx2: rejected message: {e}");
    backend.count_rejection(actor_id, e);
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn polls_fast_while_busy_and_slowly_once_idle() {
        let mut b = PollPacer::new();
        assert_eq!(b.interval(), POLL_BUSY);
        b.last_busy = Instant::now() - IDLE_AFTER;
        assert_eq!(b.interval(), POLL_IDLE);
        b.busy();
        assert_eq!(b.interval(), POLL_BUSY);
    }
}
