//! The replay service's state shared by both transports: the table, the rate limiter, the
//! frame references of received transitions, per-actor counters, and the background
//! prefetcher that cuts batches ahead of the learner. The state is private: transports insert
//! ([`Core::insert`]) and sample ([`Core::sample`]), checkpoints take a [`Snapshot`] and
//! restore one, and everything else reads [`Core::stats`] or a named counter.

use std::collections::{BTreeMap, HashMap, HashSet, VecDeque};
use std::path::Path;
use std::sync::atomic::{AtomicBool, AtomicU32, Ordering};
use std::sync::{Arc, Condvar, Mutex, MutexGuard};
use std::time::{Duration, Instant};

use proto::v1 as pb;
use serde::{Deserialize, Serialize};
use transport::backend::{Cut, SampleError, Wait, MAX_BATCH};
use types::clock::unix_ms;
use types::config::replay::ReplayConfig;
use types::obs::Transition;
use types::obs::Visual;
use types::wire::{self, TransitionHeader, WireError, WireTransition};

use crate::episodes::Episodes;
use crate::frame_refs::FrameRefs;
use crate::limiter::RateLimiter;
use crate::recent::RecentKeys;
use crate::table::{Limits, Table};

/// The service keeps the state of at most this many times `replay.max_actors` actor ids.
pub const KEPT_ACTORS_PER_MAX_ACTORS: usize = 4;

/// How often a waiting insert re-checks the limiter, shutdown and its cancel flag.
const INSERT_POLL: Duration = Duration::from_millis(50);
/// How often a waiting sample re-checks the limiter (or the prefetch queue) and its deadline.
const SAMPLE_POLL: Duration = Duration::from_millis(20);
/// How often the prefetcher, with its queue full, re-checks for shutdown.
const PREFETCH_POLL: Duration = Duration::from_millis(50);

#[derive(Clone, Debug, Default)]
pub struct ActorStats {
    pub inserted: u64,
    pub rejected: u64,
    pub last_seen_unix_ms: u64,
    pub last_policy_version: u64,
    pub episodes: u64,
    pub host: String,
    /// gRPC insert streams open from this actor now.
    pub open_streams: u32,
    /// Its iceoryx2 node is alive (checked by the iceoryx2 thread).
    pub shm_node_alive: bool,
}

impl ActorStats {
    /// Connected (an open stream or live node), or heard from within `timeout_ms`.
    pub fn alive(&self, now_ms: u64, timeout_ms: u64) -> bool {
        self.open_streams > 0
            || self.shm_node_alive
            || (self.last_seen_unix_ms > 0
                && now_ms.saturating_sub(self.last_seen_unix_ms) < timeout_ms)
    }
}

/// Inserts and samples per second over a sliding window of about 5 s.
#[derive(Default)]
struct Rates {
    marks: VecDeque<(Instant, u64, u64)>,
}

impl Rates {
    fn rates(&mut self, inserted: u64, sampled: u64) -> (f64, f64) {
        let now = Instant::now();
        self.marks.push_back((now, inserted, sampled));
        while self.marks.len() > 2 && now.duration_since(self.marks[0].0) > Duration::from_secs(5) {
            self.marks.pop_front();
        }
        let (t0, i0, s0) = self.marks[0];
        let dt = now.duration_since(t0).as_secs_f64();
        if dt < 1e-3 {
            return (0.0, 0.0);
        }
        ((inserted - i0) as f64 / dt, (sampled - s0) as f64 / dt)
    }
}

struct Inner {
    table: Table,
    limiter: RateLimiter,
    frames: FrameRefs,
    recent: RecentKeys,
    episodes: Episodes,
    actors: BTreeMap<u32, ActorStats>,
    /// Which insert stream holds each actor id (see [`Core::claim_actor`]).
    leases: HashMap<u32, u64>,
    total_inserted: u64,
    total_rejected: u64,
    rejected_by_reason: HashMap<String, u64>,
    sampled_batches: u64,
    blocked_inserts: u32,
    blocked_samples: u32,
    duplicates: u64,
    last_checkpoint: String,
    /// Refusals by the `replay.*` limit that refused them.
    refused_by_limit: HashMap<&'static str, u64>,
    rates: Rates,
}

impl Inner {
    /// Keeps a resolved transition: in the table, as its actor's last one for references, and
    /// among the recent keys. Returns the number of items removed to make room.
    fn keep(&mut self, t: Transition) -> usize {
        self.frames.stored(&t);
        self.recent.insert(t.actor_id, t.episode_id, t.step);
        self.table.insert(t)
    }

    /// [`keep`](Self::keep) for a received transition, counted in the limiter, the totals,
    /// its actor's stats (`seen_ms`: its arrival, when the transport does not note it) and
    /// the episodes.
    fn store(&mut self, h: &TransitionHeader, t: Transition, host: &str, seen_ms: Option<u64>) {
        let removed = self.keep(t);
        self.limiter
            .record_insert(1, (h.terminated || h.truncated) as u64);
        self.limiter.record_delete(removed as u64);
        self.total_inserted += 1;
        let a = self.actors.entry(h.actor_id).or_default();
        a.inserted += 1;
        if let Some(ms) = seen_ms {
            a.last_seen_unix_ms = ms;
        }
        if h.policy_version != types::obs::DEMO_POLICY_VERSION {
            a.last_policy_version = h.policy_version;
        }
        // The latest address: an actor rescheduled onto another node shows where it runs now.
        if !host.is_empty() && a.host != host {
            a.host = host.to_string();
        }
        if h.step == 0 {
            self.episodes.drop_open(h.actor_id, h.episode_id);
        }
        if self.episodes.record(h) {
            self.actors.entry(h.actor_id).or_default().episodes += 1;
        }
    }

    /// Counts a refusal by the `replay.*` limit `limit`.
    fn count_limit(&mut self, limit: &'static str) {
        *self.refused_by_limit.entry(limit).or_default() += 1;
    }

    /// Room for the state of one more actor id: beyond [`KEPT_ACTORS_PER_MAX_ACTORS`] ×
    /// `max_actors` known ids the longest-silent actor without a lease or live node is
    /// forgotten (stats, frame references, recent keys, episodes); `false` when every known
    /// actor is connected.
    fn make_room_for_actor(&mut self, max_actors: usize) -> bool {
        if self.actors.len() < KEPT_ACTORS_PER_MAX_ACTORS * max_actors {
            return true;
        }
        let idle = self
            .actors
            .iter()
            .filter(|(id, a)| {
                !self.leases.contains_key(id) && a.open_streams == 0 && !a.shm_node_alive
            })
            .min_by_key(|(_, a)| a.last_seen_unix_ms)
            .map(|(&id, _)| id);
        let Some(id) = idle else {
            return false;
        };
        self.actors.remove(&id);
        self.frames.forget(id);
        self.recent.forget(id);
        self.episodes.forget(id);
        true
    }

    /// Counts a refused transition or message by reason and against its actor.
    fn reject(&mut self, actor_id: u32, e: &WireError) -> &mut ActorStats {
        self.total_rejected += 1;
        *self
            .rejected_by_reason
            .entry(e.reason.as_str_name().to_string())
            .or_default() += 1;
        let a = self.actors.entry(actor_id).or_default();
        a.rejected += 1;
        a
    }
}

/// What a checkpoint keeps: the items, oldest first, and the counters that go on across a
/// restart.
pub struct Snapshot {
    pub items: Vec<Transition>,
    pub counters: Counters,
}

/// The rate limiter's counts, the curriculum's success rate and the insert totals. Fields
/// added after the first checkpoint format default to 0 when read from older ones.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Counters {
    pub inserts: u64,
    pub deletes: u64,
    pub samples: u64,
    /// Episodes the rate limiter credited.
    #[serde(default)]
    pub episodes: u64,
    #[serde(default)]
    pub success_episodes: u64,
    #[serde(default)]
    pub success_rate: f32,
    pub total_inserted: u64,
    pub total_rejected: u64,
}

pub struct Core {
    pub config: ReplayConfig,
    inner: Mutex<Inner>,
    /// Signalled on every insert, sample and shutdown.
    changed: Condvar,
    prefetched: Mutex<VecDeque<Cut>>,
    prefetch_changed: Condvar,
    shutdown: AtomicBool,
    /// Requests the access control refused (counted by `transport::auth::ServerAuth`).
    pub auth_refusals: Arc<transport::auth::server::Refusals>,
    /// gRPC insert streams open now (the transport keeps the count).
    open_insert_streams: AtomicU32,
}

/// The one wait of the service: holds `guard`'s lock except while waiting on `cv`, until
/// `blocked` no longer holds, re-checked on every notification and at least every `poll`
/// (it may read what changes without one: a cancel flag, a deadline).
fn wait_while<'a, T>(
    mut guard: MutexGuard<'a, T>,
    cv: &Condvar,
    poll: Duration,
    mut blocked: impl FnMut(&T) -> bool,
) -> MutexGuard<'a, T> {
    while blocked(&guard) {
        guard = cv
            .wait_timeout(guard, poll)
            .unwrap_or_else(|p| p.into_inner())
            .0;
    }
    guard
}

fn passed(deadline: Option<Instant>) -> bool {
    deadline.is_some_and(|d| Instant::now() >= d)
}

impl Core {
    pub fn new(config: ReplayConfig) -> Arc<Self> {
        let inner = Inner {
            table: Table::uniform_fifo(
                Limits {
                    items: config.capacity,
                    bytes: config.max_bytes,
                },
                config.seed,
            ),
            limiter: RateLimiter::from_config(&config),
            frames: FrameRefs::default(),
            recent: RecentKeys::default(),
            episodes: Episodes::new(config.success_rate_warmup, config.success_rate_ema),
            actors: BTreeMap::new(),
            leases: HashMap::new(),
            total_inserted: 0,
            total_rejected: 0,
            rejected_by_reason: HashMap::new(),
            sampled_batches: 0,
            blocked_inserts: 0,
            blocked_samples: 0,
            duplicates: 0,
            last_checkpoint: String::new(),
            refused_by_limit: HashMap::new(),
            rates: Rates::default(),
        };
        Arc::new(Self {
            config,
            inner: Mutex::new(inner),
            changed: Condvar::new(),
            prefetched: Mutex::new(VecDeque::new()),
            prefetch_changed: Condvar::new(),
            shutdown: AtomicBool::new(false),
            auth_refusals: Arc::default(),
            open_insert_streams: AtomicU32::new(0),
        })
    }

    fn lock(&self) -> MutexGuard<'_, Inner> {
        self.inner.lock().unwrap_or_else(|p| p.into_inner())
    }

    fn queue(&self) -> MutexGuard<'_, VecDeque<Cut>> {
        self.prefetched.lock().unwrap_or_else(|p| p.into_inner())
    }

    pub fn shutdown(&self) {
        self.shutdown.store(true, Ordering::SeqCst);
        self.changed.notify_all();
        self.prefetch_changed.notify_all();
    }
    pub fn is_shutdown(&self) -> bool {
        self.shutdown.load(Ordering::SeqCst)
    }

    /// Items held (Reverb's and SB3's size).
    pub fn size(&self) -> usize {
        self.lock().table.len()
    }
    /// Transitions stored since the buffer began (across restores).
    pub fn total_inserted(&self) -> u64 {
        self.lock().total_inserted
    }
    /// Where the last checkpoint was written or restored from; empty before any.
    pub fn last_checkpoint(&self) -> String {
        self.lock().last_checkpoint.clone()
    }
    pub fn set_last_checkpoint(&self, path: &Path) {
        self.lock().last_checkpoint = path.display().to_string();
    }
    /// Whether the rate limiter admits an insert now (of a transition that ends an episode).
    pub fn can_insert(&self) -> bool {
        self.lock().limiter.can_insert(1, 1)
    }

    /// Leases `actor_id` to insert stream `stream`. Refused while another stream holds it
    /// and the actor was heard from within `actor_timeout_s` (two actors started with one
    /// `--actor-id`, or one token holder claiming another's id); taken over from a stream
    /// whose actor fell silent that long (a peer cut off and reconnecting before keepalive
    /// found its old stream dead).
    pub fn claim_actor(&self, actor_id: u32, stream: u64) -> Result<(), WireError> {
        let mut inner = self.lock();
        let timeout_ms = self.config.actor_timeout_s * 1000;
        let max_actors = self.config.max_actors;
        if !inner.actors.contains_key(&actor_id) && !inner.make_room_for_actor(max_actors) {
            inner.count_limit("max_actors");
            let why = format!(
                "actor id {actor_id} is new, and the {} actor ids the service keeps state for \
                 (replay.max_actors × {KEPT_ACTORS_PER_MAX_ACTORS}) are all connected",
                inner.actors.len()
            );
            return Err(WireError::new(wire::RejectReason::StreamLimit, why));
        }
        if let Some(&holder) = inner.leases.get(&actor_id) {
            let silent_ms = inner
                .actors
                .get(&actor_id)
                .map_or(u64::MAX, |a| unix_ms().saturating_sub(a.last_seen_unix_ms));
            if holder != stream && silent_ms < timeout_ms {
                let why = format!(
                    "actor id {actor_id} is held by another live insert stream (heard from \
                     {silent_ms} ms ago): is a second actor running with --actor-id {actor_id}?"
                );
                return Err(WireError::new(wire::RejectReason::ActorIdHeld, why));
            }
            if holder != stream {
                tracing::warn!(
                    actor_id,
                    silent_ms,
                    "actor id taken over from a silent stream"
                );
            }
        }
        inner.leases.insert(actor_id, stream);
        Ok(())
    }

    pub fn holds_actor(&self, actor_id: u32, stream: u64) -> bool {
        self.lock().leases.get(&actor_id) == Some(&stream)
    }

    pub fn release_actor(&self, actor_id: u32, stream: u64) {
        let mut inner = self.lock();
        if inner.leases.get(&actor_id) == Some(&stream) {
            inner.leases.remove(&actor_id);
        }
    }

    /// Counts an insert stream of `actor_id` as open (and notes the arrival).
    pub fn stream_opened(&self, actor_id: u32) {
        let mut inner = self.lock();
        let a = inner.actors.entry(actor_id).or_default();
        a.open_streams += 1;
        a.last_seen_unix_ms = unix_ms();
        tracing::info!(actor_id, open_streams = a.open_streams, "actor connected");
    }

    /// Counts an insert stream of `actor_id` as closed; its `last_seen` stays at its last
    /// transition, so a peer found dead by keepalive is gone at once.
    pub fn stream_closed(&self, actor_id: u32) {
        let mut inner = self.lock();
        let a = inner.actors.entry(actor_id).or_default();
        a.open_streams = a.open_streams.saturating_sub(1);
        tracing::info!(
            actor_id,
            open_streams = a.open_streams,
            "actor insert stream closed"
        );
    }

    /// Marks which actors' iceoryx2 nodes are alive (all others are not).
    pub fn set_shm_nodes_alive(&self, alive: &HashSet<u32>) {
        let mut inner = self.lock();
        for (id, a) in inner.actors.iter_mut() {
            let now = alive.contains(id);
            if a.shm_node_alive && !now {
                tracing::info!(actor_id = *id, "actor's iceoryx2 node gone");
            }
            a.shm_node_alive = now;
        }
    }

    /// Notes that something arrived from `actor_id` now (liveness).
    pub fn heard_from(&self, actor_id: u32) {
        self.lock()
            .actors
            .entry(actor_id)
            .or_default()
            .last_seen_unix_ms = unix_ms();
    }

    /// Counts a message that never became a request (it did not decode) against `actor_id`.
    pub fn count_rejection(&self, actor_id: u32, e: &WireError) {
        self.lock().reject(actor_id, e);
    }

    pub fn count_limit_refusal(&self, limit: &'static str) {
        self.lock().count_limit(limit);
    }

    pub fn set_open_insert_streams(&self, open: u32) {
        self.open_insert_streams.store(open, Ordering::Relaxed);
    }

    /// Validates and stores the transitions of one request from `host` (shown in the
    /// per-actor stats; may be empty), meeting the rate limiter as `wait` says. A transition
    /// already stored (a resend) is acknowledged without being stored twice. Returns the
    /// response for the sender.
    pub fn insert(
        &self,
        req: &pb::InsertRequest,
        wait: Wait<'_>,
        host: &str,
    ) -> pb::InsertResponse {
        let cancelled = || matches!(wait, Wait::Cancellable(c) if c.load(Ordering::Acquire));
        // Decoding and validation happen outside the lock; resolving frame references (they
        // need the stored frames) under it.
        let decoded: Vec<_> = req
            .transitions
            .iter()
            .map(wire::transition_from_proto)
            .collect();
        let mut rejections = Vec::new();
        let now_ms = unix_ms();
        let seen_ms = (!matches!(wait, Wait::Cancellable(_))).then_some(now_ms);
        let mut inner = self.lock();
        let mut actor_id = req.transitions.first().map_or(0, |t| t.actor_id);
        for (i, d) in decoded.into_iter().enumerate() {
            actor_id = req.transitions[i].actor_id;
            let stored = match d.and_then(|w| self.within_frame_limits(w, &mut inner)) {
                Ok(w) => {
                    let h = w.header;
                    if inner.recent.contains(actor_id, h.episode_id, h.step) {
                        inner.duplicates += 1;
                        continue;
                    }
                    if !matches!(wait, Wait::Never) {
                        let ends = (h.terminated || h.truncated) as u64;
                        inner = self.wait_counted(
                            inner,
                            INSERT_POLL,
                            |i| &mut i.blocked_inserts,
                            |i| {
                                !i.limiter.can_insert(1, ends)
                                    && !self.is_shutdown()
                                    && !cancelled()
                            },
                        );
                        if cancelled() {
                            break;
                        }
                    }
                    inner
                        .frames
                        .resolve(w)
                        .map(|t| inner.store(&h, t, host, seen_ms))
                }
                Err(e) => Err(e),
            };
            if let Err(e) = stored {
                tracing::debug!("rejected transition from actor {actor_id}: {e}");
                inner.reject(actor_id, &e).last_seen_unix_ms = now_ms;
                rejections.push(rejection(i, &e));
            }
        }
        let a = inner.actors.get(&actor_id).cloned().unwrap_or_default();
        // Whether the next episode's end would wait (per insert: the next transition).
        let should_wait = !inner.limiter.can_insert(1, 1);
        drop(inner);
        self.changed.notify_all();
        pb::InsertResponse {
            seq: req.seq,
            accepted: a.inserted,
            rejected: a.rejected,
            should_wait,
            rejections,
        }
    }

    /// `w`, or OVERSIZED when a frame is larger than the run's frames can be
    /// (`replay.max_frame_points`), counted by that limit.
    fn within_frame_limits(
        &self,
        w: WireTransition,
        inner: &mut Inner,
    ) -> Result<WireTransition, WireError> {
        let max = self.config.max_frame_points;
        let too_large = w.frames().find_map(|(field, f)| match &f.visual {
            Visual::Points(p) if p.len() > max => Some((field, p.len())),
            _ => None,
        });
        let Some((field, n)) = too_large else {
            return Ok(w);
        };
        inner.count_limit("max_frame_points");
        Err(WireError::new(
            wire::RejectReason::Oversized,
            format!("{field}: a point cloud of {n} points, above replay.max_frame_points = {max}"),
        ))
    }

    /// [`wait_while`] on the state, counted in the stats' blocked inserts or samples
    /// (`count`) while it waits.
    fn wait_counted<'a>(
        &self,
        mut inner: MutexGuard<'a, Inner>,
        poll: Duration,
        count: fn(&mut Inner) -> &mut u32,
        mut blocked: impl FnMut(&Inner) -> bool,
    ) -> MutexGuard<'a, Inner> {
        if !blocked(&inner) {
            return inner;
        }
        *count(&mut inner) += 1;
        let mut inner = wait_while(inner, &self.changed, poll, blocked);
        *count(&mut inner) -= 1;
        inner
    }

    /// A batch of `n` items as soon as the rate limiter allows, or an error after `timeout`:
    /// from the prefetch queue when `n` is the prefetch size, else cut now. Over gRPC it
    /// travels as [`Cut::to_proto`].
    pub fn sample(&self, n: usize, timeout: Option<Duration>) -> Result<Cut, SampleError> {
        if n != self.config.prefetch_batch_size || self.config.prefetch_depth == 0 {
            return self.cut(n, timeout);
        }
        let deadline = timeout.map(|t| Instant::now() + t);
        let mut q = wait_while(self.queue(), &self.prefetch_changed, SAMPLE_POLL, |q| {
            q.is_empty() && !self.is_shutdown() && !passed(deadline)
        });
        if let Some(cut) = q.pop_front() {
            drop(q);
            self.prefetch_changed.notify_all();
            return Ok(cut);
        }
        drop(q);
        Err(self.unserved(timeout))
    }

    /// Why a sample that waited got nothing: shutdown, else its timeout.
    fn unserved(&self, timeout: Option<Duration>) -> SampleError {
        if self.is_shutdown() {
            SampleError::Shutdown
        } else {
            SampleError::Timeout(timeout.unwrap_or_default(), self.size() as u64)
        }
    }

    /// Cuts `n` items from the table as soon as the rate limiter allows (or `timeout`).
    fn cut(&self, n: usize, timeout: Option<Duration>) -> Result<Cut, SampleError> {
        if n == 0 || n > MAX_BATCH {
            return Err(SampleError::BadSize(n, MAX_BATCH));
        }
        let deadline = timeout.map(|t| Instant::now() + t);
        let mut inner = self.wait_counted(
            self.lock(),
            SAMPLE_POLL,
            |i| &mut i.blocked_samples,
            |i| !i.limiter.can_sample(n as u64) && !self.is_shutdown() && !passed(deadline),
        );
        if !inner.limiter.can_sample(n as u64) {
            drop(inner);
            return Err(self.unserved(timeout));
        }
        let items = inner.table.sample(n);
        inner.limiter.record_sample(n as u64);
        inner.sampled_batches += 1;
        let rate_limiter =
            inner
                .limiter
                .state(n as u64, inner.blocked_inserts, inner.blocked_samples);
        drop(inner);
        self.changed.notify_all();
        Ok(Cut {
            items,
            rate_limiter,
        })
    }

    pub fn prefetched_len(&self) -> usize {
        self.queue().len()
    }

    /// The prefetcher: keeps `prefetch_depth` batches of `prefetch_batch_size` ready.
    pub fn spawn_prefetcher(self: &Arc<Self>) -> std::thread::JoinHandle<()> {
        let core = self.clone();
        std::thread::Builder::new()
            .name("prefetch".into())
            .spawn(move || {
                let (n, depth) = (core.config.prefetch_batch_size, core.config.prefetch_depth);
                while !core.is_shutdown() {
                    drop(wait_while(
                        core.queue(),
                        &core.prefetch_changed,
                        PREFETCH_POLL,
                        |q| q.len() >= depth && !core.is_shutdown(),
                    ));
                    match core.cut(n, Some(Duration::from_millis(100))) {
                        Ok(cut) => {
                            core.queue().push_back(cut);
                            core.prefetch_changed.notify_all();
                        }
                        Err(SampleError::Timeout(..)) => {}
                        Err(_) => break,
                    }
                }
            })
            .expect("spawn prefetch thread")
    }

    /// The items and counters a checkpoint keeps (the lock is held only to copy references).
    pub fn snapshot(&self) -> Snapshot {
        let inner = self.lock();
        let st = inner.limiter.state(0, 0, 0);
        Snapshot {
            items: inner.table.iter().cloned().collect(),
            counters: Counters {
                inserts: st.inserts,
                deletes: st.deletes,
                samples: st.samples,
                episodes: st.episodes,
                success_episodes: inner.episodes.success_rate.episodes,
                success_rate: inner.episodes.success_rate.value,
                total_inserted: inner.total_inserted,
                total_rejected: inner.total_rejected,
            },
        }
    }

    /// Restores a snapshot read from the checkpoint at `from` into this (empty) core: the
    /// items with their frame references and recent keys, and the counters.
    pub fn restore(&self, snapshot: Snapshot, from: &Path) {
        let mut inner = self.lock();
        for t in snapshot.items {
            inner.keep(t);
        }
        let c = snapshot.counters;
        inner
            .limiter
            .restore(c.inserts, c.deletes, c.samples, c.episodes);
        inner
            .episodes
            .restore_success_rate(types::curriculum::SuccessRate {
                episodes: c.success_episodes,
                value: c.success_rate,
            });
        inner.total_inserted = c.total_inserted;
        inner.total_rejected = c.total_rejected;
        inner.last_checkpoint = from.display().to_string();
    }

    pub fn stats(&self) -> pb::ReplayStats {
        let prefetched = self.prefetched_len() as u32;
        let mut inner = self.lock();
        let sampled = inner.limiter.state(0, 0, 0).samples;
        let (insert_rate, sample_rate) = {
            let total = inner.total_inserted;
            inner.rates.rates(total, sampled)
        };
        let batch = self.config.prefetch_batch_size as u64;
        let now_ms = unix_ms();
        pb::ReplayStats {
            size: inner.table.len() as u64,
            capacity: inner.table.capacity() as u64,
            frames: inner.table.frames() as u64,
            frame_bytes: inner.table.bytes(),
            max_bytes: inner.table.max_bytes(),
            evicted_for_bytes: inner.table.evicted_for_bytes(),
            refused_by_limit: (inner.refused_by_limit.iter())
                .map(|(k, v)| (k.to_string(), *v))
                .collect(),
            open_insert_streams: self.open_insert_streams.load(Ordering::Relaxed),
            total_inserted: inner.total_inserted,
            total_rejected: inner.total_rejected,
            total_sampled_batches: inner.sampled_batches,
            rejected_by_reason: inner.rejected_by_reason.clone(),
            rate_limiter: Some(inner.limiter.state(
                batch,
                inner.blocked_inserts,
                inner.blocked_samples,
            )),
            actors: inner
                .actors
                .iter()
                .map(|(&id, a)| pb::ActorCounters {
                    alive: a.alive(now_ms, self.config.actor_timeout_s * 1000),
                    actor_id: id,
                    inserted: a.inserted,
                    rejected: a.rejected,
                    last_seen_unix_ms: a.last_seen_unix_ms,
                    last_policy_version: a.last_policy_version,
                    episodes: a.episodes,
                    host: a.host.clone(),
                })
                .collect(),
            insert_rate,
            sample_rate,
            prefetched_batches: prefetched,
            last_checkpoint: inner.last_checkpoint.clone(),
            episodes: Some(inner.episodes.summary()),
            auth_refused: self.auth_refusals.unauthenticated.load(Ordering::Relaxed),
            permission_denied: types::config::auth::Role::ALL
                .iter()
                .map(|r| (r.name().to_string(), self.auth_refusals.denied(*r)))
                .collect(),
            duplicates: inner.duplicates,
            curriculum: Some(inner.episodes.success_rate.to_proto()),
        }
    }
}

fn rejection(index: usize, e: &WireError) -> pb::Rejection {
    pb::Rejection {
        index: index as u32,
        reason: e.reason as i32,
        code: transport::grpc::reason_code(e.reason) as i32,
        message: e.message.clone(),
    }
}

#[cfg(test)]
mod tests;
