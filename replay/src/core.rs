//! The replay service's state shared by both transports: table, rate limiter, per-actor
//! counters, and the background prefetcher that cuts batches ahead of the learner.

use crate::episodes::Episodes;
use std::collections::{BTreeMap, HashMap, VecDeque};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Condvar, Mutex, MutexGuard};
use std::time::{Duration, Instant};

use proto::v1 as pb;
use types::config::replay::ReplayConfig;
use types::obs::Transition;
use types::wire::{self, RejectReason, WireError};

use crate::limiter::RateLimiter;
use crate::recent::RecentKeys;
use crate::table::Table;
use types::clock::unix_ms;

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

/// An open insert stream; dropping it closes the stream in the per-actor counters.
pub struct StreamGuard {
    core: Arc<Core>,
    actor_id: u32,
}

impl Drop for StreamGuard {
    fn drop(&mut self) {
        let mut inner = self.core.lock();
        let a = inner.actors.entry(self.actor_id).or_default();
        // `last_seen` stays at its last transition: a peer found dead by keepalive is gone at once.
        a.open_streams = a.open_streams.saturating_sub(1);
        tracing::info!(
            actor_id = self.actor_id,
            open_streams = a.open_streams,
            "actor insert stream closed"
        );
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

pub struct Inner {
    pub table: Table,
    pub limiter: RateLimiter,
    pub actors: BTreeMap<u32, ActorStats>,
    pub total_inserted: u64,
    pub total_rejected: u64,
    pub rejected_by_reason: HashMap<String, u64>,
    pub sampled_batches: u64,
    pub blocked_inserts: u32,
    pub blocked_samples: u32,
    pub last_checkpoint: String,
    pub episodes: Episodes,
    pub recent: RecentKeys,
    pub duplicates: u64,
    census: Option<(Instant, (usize, usize))>,
    rates: Rates,
}

/// Why a sample did not produce a batch.
#[derive(Debug, thiserror::Error)]
pub enum SampleError {
    #[error("rate limiter did not allow sampling within {0:?} (size {1}, see stats)")]
    Timeout(Duration, u64),
    #[error("batch_size {0} must be in [1, {1}]")]
    BadSize(usize, usize),
    #[error("replay service shutting down")]
    Shutdown,
}

/// A batch as cut from the table: the sampled items (sharing the stored frames) and the rate
/// limiter's state then. It is encoded only when sent: as a `pb::Batch` over gRPC, straight
/// into the shared-memory sample over iceoryx2 (`wire::SampleReply`).
pub struct Cut {
    pub items: Vec<Transition>,
    pub rate_limiter: pb::RateLimiterState,
}

impl Cut {
    pub fn to_proto(&self) -> pb::Batch {
        Self::to_batch(&self.items, self.rate_limiter)
    }

    pub fn to_batch(items: &[Transition], rate_limiter: pb::RateLimiterState) -> pb::Batch {
        let mut batch = wire::encode_batch(items);
        batch.rate_limiter = Some(rate_limiter);
        batch
    }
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
}

pub const MAX_BATCH: usize = 65_536;

impl Core {
    pub fn new(config: ReplayConfig) -> Arc<Self> {
        let inner = Inner {
            table: Table::new(config.capacity, config.seed),
            limiter: RateLimiter::from_config(&config),
            actors: BTreeMap::new(),
            total_inserted: 0,
            total_rejected: 0,
            rejected_by_reason: HashMap::new(),
            sampled_batches: 0,
            blocked_inserts: 0,
            blocked_samples: 0,
            last_checkpoint: String::new(),
            episodes: Episodes::new(config.success_rate_warmup, config.success_rate_ema),
            recent: RecentKeys::default(),
            duplicates: 0,
            census: None,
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
        })
    }

    pub fn lock(&self) -> MutexGuard<'_, Inner> {
        self.inner.lock().unwrap_or_else(|p| p.into_inner())
    }

    pub fn shutdown(&self) {
        self.shutdown.store(true, Ordering::SeqCst);
        self.changed.notify_all();
        self.prefetch_changed.notify_all();
    }
    pub fn is_shutdown(&self) -> bool {
        self.shutdown.load(Ordering::SeqCst)
    }

    /// Counts an insert stream of `actor_id` as open until the guard drops.
    pub fn open_stream(self: &Arc<Self>, actor_id: u32) -> StreamGuard {
        let mut inner = self.lock();
        let a = inner.actors.entry(actor_id).or_default();
        a.open_streams += 1;
        a.last_seen_unix_ms = unix_ms();
        tracing::info!(actor_id, open_streams = a.open_streams, "actor connected");
        StreamGuard {
            core: self.clone(),
            actor_id,
        }
    }

    /// Marks which actors' iceoryx2 nodes are alive (all others are not).
    pub fn set_shm_nodes_alive(&self, alive: &std::collections::HashSet<u32>) {
        let mut inner = self.lock();
        for (id, a) in inner.actors.iter_mut() {
            let now = alive.contains(id);
            if a.shm_node_alive && !now {
                tracing::info!(actor_id = *id, "actor's iceoryx2 node gone");
            }
            a.shm_node_alive = now;
        }
    }

    fn count_rejection(inner: &mut Inner, actor_id: u32, e: &WireError) {
        inner.total_rejected += 1;
        *inner
            .rejected_by_reason
            .entry(e.reason.as_str_name().to_string())
            .or_default() += 1;
        let a = inner.actors.entry(actor_id).or_default();
        a.rejected += 1;
        a.last_seen_unix_ms = unix_ms();
    }

    /// Validates and stores the transitions of one request, waiting while the rate limiter
    /// blocks inserts (`wait`) or until shutdown. Returns the response for the sender.
    pub fn insert_request(&self, req: &pb::InsertRequest, wait: bool) -> pb::InsertResponse {
        self.insert_from(req, wait, "")
    }

    /// [`insert_request`](Self::insert_request) from a known peer (shown in the per-actor stats).
    pub fn insert_from(
        &self,
        req: &pb::InsertRequest,
        wait: bool,
        host: &str,
    ) -> pb::InsertResponse {
        self.insert_inner(req, wait, host, None)
    }

    /// A waiting insert from a stream that may die meanwhile: once `cancelled` is set, the
    /// rest of the request is left unstored (its sender resends it, unacknowledged, in full).
    pub fn insert_cancellable(
        &self,
        req: &pb::InsertRequest,
        host: &str,
        cancelled: &AtomicBool,
    ) -> pb::InsertResponse {
        self.insert_inner(req, true, host, Some(cancelled))
    }

    /// Notes that something arrived from `actor_id` now (liveness).
    pub fn heard_from(&self, actor_id: u32) {
        self.lock()
            .actors
            .entry(actor_id)
            .or_default()
            .last_seen_unix_ms = unix_ms();
    }

    fn insert_inner(
        &self,
        req: &pb::InsertRequest,
        wait: bool,
        host: &str,
        cancelled: Option<&AtomicBool>,
    ) -> pb::InsertResponse {
        let is_cancelled = || cancelled.is_some_and(|c| c.load(Ordering::Acquire));
        // Decode and validate outside the lock.
        let decoded: Vec<_> = req
            .transitions
            .iter()
            .map(wire::transition_from_proto)
            .collect();
        let mut rejections = Vec::new();
        let now_ms = unix_ms();
        let mut inner = self.lock();
        let mut actor_id = req.transitions.first().map_or(0, |t| t.actor_id);
        for (i, d) in decoded.into_iter().enumerate() {
            actor_id = req.transitions[i].actor_id;
            let w = match d {
                Ok(w) => w,
                Err(e) => {
                    tracing::debug!("rejected transition from actor {actor_id}: {e}");
                    Self::count_rejection(&mut inner, actor_id, &e);
                    rejections.push(rejection(i, &e));
                    continue;
                }
            };
            if inner
                .recent
                .contains(actor_id, w.header.episode_id, w.header.step)
            {
                inner.duplicates += 1;
                continue;
            }
            let ends_episode = (w.header.terminated || w.header.truncated) as u64;
            if wait {
                let mut counted = false;
                while !inner.limiter.can_insert(1, ends_episode)
                    && !self.is_shutdown()
                    && !is_cancelled()
                {
                    if !counted {
                        inner.blocked_inserts += 1;
                        counted = true;
                    }
                    inner = self
                        .changed
                        .wait_timeout(inner, Duration::from_millis(50))
                        .unwrap_or_else(|p| p.into_inner())
                        .0;
                }
                if counted {
                    inner.blocked_inserts -= 1;
                }
                if is_cancelled() {
                    break;
                }
            }
            let header = w.header;
            match inner.table.insert(w) {
                Ok(evicted) => {
                    inner.limiter.record_insert(1, ends_episode);
                    inner.limiter.record_delete(evicted as u64);
                    inner.total_inserted += 1;
                    let a = inner.actors.entry(actor_id).or_default();
                    a.inserted += 1;
                    if cancelled.is_none() {
                        // Stored on receipt (iceoryx2, tests); gRPC streams note arrivals themselves.
                        a.last_seen_unix_ms = now_ms;
                    }
                    if header.policy_version != types::obs::DEMO_POLICY_VERSION {
                        a.last_policy_version = header.policy_version;
                    }
                    if a.host.is_empty() && !host.is_empty() {
                        a.host = host.to_string();
                    }
                    inner
                        .recent
                        .insert(actor_id, header.episode_id, header.step);
                    if header.step == 0 {
                        inner.episodes.drop_open(actor_id, header.episode_id);
                    }
                    if inner.episodes.record(&header) {
                        inner.actors.entry(actor_id).or_default().episodes += 1;
                    }
                }
                Err(e) => {
                    Self::count_rejection(&mut inner, actor_id, &e);
                    rejections.push(rejection(i, &e));
                }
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

    /// Samples `n` transitions as soon as the rate limiter allows (or `timeout`).
    pub fn sample_now(
        &self,
        n: usize,
        timeout: Option<Duration>,
    ) -> Result<pb::Batch, SampleError> {
        self.cut_now(n, timeout).map(|c| c.to_proto())
    }

    /// [`sample_now`](Self::sample_now) without the encoding.
    pub fn cut_now(&self, n: usize, timeout: Option<Duration>) -> Result<Cut, SampleError> {
        if n == 0 || n > MAX_BATCH {
            return Err(SampleError::BadSize(n, MAX_BATCH));
        }
        let start = Instant::now();
        let mut inner = self.lock();
        let mut counted = false;
        while !inner.limiter.can_sample(n as u64) {
            if self.is_shutdown() {
                return Err(SampleError::Shutdown);
            }
            if timeout.is_some_and(|t| start.elapsed() >= t) {
                if counted {
                    inner.blocked_samples -= 1;
                }
                return Err(SampleError::Timeout(
                    timeout.unwrap_or_default(),
                    inner.table.len() as u64,
                ));
            }
            if !counted {
                inner.blocked_samples += 1;
                counted = true;
            }
            inner = self
                .changed
                .wait_timeout(inner, Duration::from_millis(20))
                .unwrap_or_else(|p| p.into_inner())
                .0;
        }
        if counted {
            inner.blocked_samples -= 1;
        }
        let items = inner.table.sample(n);
        inner.limiter.record_sample(n as u64);
        inner.sampled_batches += 1;
        let state = inner
            .limiter
            .state(n as u64, inner.blocked_inserts, inner.blocked_samples);
        drop(inner);
        self.changed.notify_all();
        Ok(Cut {
            items,
            rate_limiter: state,
        })
    }

    /// A batch: from the prefetch queue when `n` is the prefetch size, else cut now.
    pub fn take_batch(
        &self,
        n: usize,
        timeout: Option<Duration>,
    ) -> Result<pb::Batch, SampleError> {
        self.take_cut(n, timeout).map(|c| c.to_proto())
    }

    /// [`take_batch`](Self::take_batch) without the encoding.
    pub fn take_cut(&self, n: usize, timeout: Option<Duration>) -> Result<Cut, SampleError> {
        if n != self.config.prefetch_batch_size || self.config.prefetch_depth == 0 {
            return self.cut_now(n, timeout);
        }
        let start = Instant::now();
        let mut q = self.prefetched.lock().unwrap_or_else(|p| p.into_inner());
        loop {
            if let Some(b) = q.pop_front() {
                drop(q);
                self.prefetch_changed.notify_all();
                return Ok(b);
            }
            if self.is_shutdown() {
                return Err(SampleError::Shutdown);
            }
            if let Some(t) = timeout {
                if start.elapsed() >= t {
                    return Err(SampleError::Timeout(t, self.lock().table.len() as u64));
                }
            }
            q = self
                .prefetch_changed
                .wait_timeout(q, Duration::from_millis(20))
                .unwrap_or_else(|p| p.into_inner())
                .0;
        }
    }

    pub fn prefetched_len(&self) -> usize {
        self.prefetched.lock().map_or(0, |q| q.len())
    }

    /// The prefetcher: keeps `prefetch_depth` batches of `prefetch_batch_size` ready.
    pub fn spawn_prefetcher(self: &Arc<Self>) -> std::thread::JoinHandle<()> {
        let core = self.clone();
        std::thread::Builder::new()
            .name("prefetch".into())
            .spawn(move || {
                let (n, depth) = (core.config.prefetch_batch_size, core.config.prefetch_depth);
                while !core.is_shutdown() {
                    {
                        let mut q = core.prefetched.lock().unwrap_or_else(|p| p.into_inner());
                        while q.len() >= depth && !core.is_shutdown() {
                            q = core
                                .prefetch_changed
                                .wait_timeout(q, Duration::from_millis(50))
                                .unwrap_or_else(|p| p.into_inner())
                                .0;
                        }
                    }
                    match core.cut_now(n, Some(Duration::from_millis(100))) {
                        Ok(b) => {
                            core.prefetched
                                .lock()
                                .unwrap_or_else(|p| p.into_inner())
                                .push_back(b);
                            core.prefetch_changed.notify_all();
                        }
                        Err(SampleError::Timeout(..)) => {}
                        Err(_) => break,
                    }
                }
            })
            .expect("spawn prefetch thread")
    }

    /// Stats. The frame census walks the table (a few ms at 50k items): `fresh_census`
    /// forces it, otherwise it is recomputed at most once a second.
    pub fn stats(&self, fresh_census: bool) -> pb::ReplayStats {
        let prefetched = self.prefetched_len() as u32;
        let mut inner = self.lock();
        let census = match inner.census {
            Some((t, c)) if !fresh_census && t.elapsed() < Duration::from_secs(1) => c,
            _ => {
                let c = inner.table.frame_census();
                inner.census = Some((Instant::now(), c));
                c
            }
        };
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
            frames: census.0 as u64,
            frame_bytes: census.1 as u64,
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

/// The rejection for a message that did not even decode.
pub fn undecodable(e: &prost::DecodeError) -> WireError {
    WireError::new(
        RejectReason::BadShape,
        format!("message does not decode: {e}"),
    )
}

#[cfg(test)]
#[path = "core_tests.rs"]
mod tests;
