//! What the service's ends of both transports ([`crate::grpc::server`], [`crate::shm::server`])
//! need from the replay service, so a transport change touches this crate alone: insert a
//! request (meeting the rate limiter as [`Wait`] says), cut a batch ([`Cut`]), read the stats,
//! write a checkpoint, and note the actors' liveness. The replay crate's core implements it.

use std::collections::HashSet;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Arc;
use std::time::Duration;

use proto::v1 as pb;
use types::config::replay::ReplayConfig;
use types::obs::Transition;
use types::wire::{self, WireError};

use crate::auth::server::Refusals;

/// The largest batch a sample may ask for.
pub const MAX_BATCH: usize = 65_536;

/// The replay service as its transports see it. Every method may block (on the table's lock,
/// the rate limiter or the disk): async servers call them off the reactor.
pub trait ReplayBackend: Send + Sync + 'static {
    /// The service's configuration (limits, run id, access control).
    fn config(&self) -> &ReplayConfig;
    /// Whether the service is stopping: polling threads end, waits give up.
    fn is_shutdown(&self) -> bool;

    /// Validates and stores the transitions of one request from `host` (shown in the
    /// per-actor stats), meeting the rate limiter as `wait` says; a transition already stored
    /// (a resend) is acknowledged without being stored twice.
    fn insert(&self, req: &pb::InsertRequest, wait: Wait<'_>, host: &str) -> pb::InsertResponse;
    /// Whether the rate limiter admits an insert now (of a transition that ends an episode).
    fn can_insert(&self) -> bool;
    /// Counts a message that never became a request (it did not decode) against `actor_id`.
    fn count_rejection(&self, actor_id: u32, e: &WireError);
    /// Counts a refusal by the configured limit `limit` (a `replay.*` field's name).
    fn count_limit_refusal(&self, limit: &'static str);
    /// gRPC insert streams open now (kept by the transport, shown in the stats).
    fn set_open_insert_streams(&self, open: u32);

    /// A batch of `n` items as soon as the rate limiter allows, or an error after `timeout`.
    fn sample(&self, n: usize, timeout: Option<Duration>) -> Result<Cut, SampleError>;
    fn stats(&self) -> pb::ReplayStats;
    /// Writes a checkpoint into `dir`, a client's name below the checkpoint root.
    fn checkpoint(&self, dir: &str) -> Result<pb::CheckpointResponse, CheckpointError>;

    /// An insert stream of `actor_id` opened (an arrival too); see [`OpenStream`].
    fn stream_opened(&self, actor_id: u32);
    fn stream_closed(&self, actor_id: u32);
    /// Leases `actor_id` to insert stream `stream`: refused (the reason) while another stream
    /// holds it and its actor was heard from within `replay.actor_timeout_s`; a lease whose
    /// actor fell silent that long (a peer cut off, not yet found dead) is taken over.
    /// A new actor id is refused (STREAM_LIMIT) when the service keeps state for as many
    /// actors as it may and all are connected.
    fn claim_actor(&self, actor_id: u32, stream: u64) -> Result<(), WireError>;
    /// Whether `stream` still holds `actor_id`'s lease (a takeover ends the old stream).
    fn holds_actor(&self, actor_id: u32, stream: u64) -> bool;
    /// Ends `stream`'s lease of `actor_id`, if it still holds it.
    fn release_actor(&self, actor_id: u32, stream: u64);
    /// Something arrived from `actor_id` now.
    fn heard_from(&self, actor_id: u32);
    /// Which actors' iceoryx2 nodes are alive (all others are not).
    fn set_shm_nodes_alive(&self, alive: &HashSet<u32>);
    /// Where the access control counts the requests it refused (shown in the stats).
    fn auth_refusals(&self) -> Arc<Refusals>;
}

/// Lowers the calling thread's CPU priority to `nice` (`replay.grpc_ingest_nice`; 0, or a
/// process already as nice: unchanged).
/// A gRPC insert stream's thread calls it first, so the learner's batches win the CPU over inserts; a
/// thread cannot raise its priority again, so only threads that do nothing else call it.
pub fn lower_ingest_priority(nice: i32) {
    if nice <= 0 {
        return;
    }
    #[cfg(target_os = "linux")]
    {
        // SAFETY: gettid and setpriority only read and set the calling thread's scheduling
        // priority (on Linux a `PRIO_PROCESS` of a thread id is that thread's).
        let tid = unsafe { libc::gettid() } as libc::id_t;
        // Already as nice (the whole process runs niced): nothing to lower.
        if unsafe { libc::getpriority(libc::PRIO_PROCESS, tid) } >= nice {
            return;
        }
        if unsafe { libc::setpriority(libc::PRIO_PROCESS, tid, nice) } != 0 {
            let e = std::io::Error::last_os_error();
            tracing::warn!("ingest thread keeps its priority (nice {nice}: {e})");
        }
    }
}

/// An open insert stream holding its actor id's lease, counted in its actor's stats until
/// dropped: every transition it carries must be that actor's.
pub struct OpenStream {
    backend: Arc<dyn ReplayBackend>,
    pub actor_id: u32,
    stream: u64,
}

impl OpenStream {
    /// Opens a stream for `actor_id` if its lease is free (see [`ReplayBackend::claim_actor`]).
    pub fn claim(backend: Arc<dyn ReplayBackend>, actor_id: u32) -> Result<Self, WireError> {
        static NEXT: AtomicU64 = AtomicU64::new(1);
        let stream = NEXT.fetch_add(1, Ordering::Relaxed);
        backend.claim_actor(actor_id, stream)?;
        backend.stream_opened(actor_id);
        Ok(Self {
            backend,
            actor_id,
            stream,
        })
    }

    /// Why a request may not go on this stream: a transition of another actor, or the lease
    /// taken over by a newer stream of this actor.
    pub fn refusal(&self, req: &pb::InsertRequest) -> Option<WireError> {
        use types::wire::RejectReason;
        if let Some((i, t)) = req
            .transitions
            .iter()
            .enumerate()
            .find(|(_, t)| t.actor_id != self.actor_id)
        {
            return Some(WireError::new(
                RejectReason::ForeignActor,
                format!(
                    "transition {i} claims actor id {}, but this insert stream holds actor id {}",
                    t.actor_id, self.actor_id
                ),
            ));
        }
        (!self.backend.holds_actor(self.actor_id, self.stream)).then(|| {
            WireError::new(
                RejectReason::ActorIdHeld,
                format!(
                    "actor id {} was taken over by a newer insert stream after this one fell silent",
                    self.actor_id
                ),
            )
        })
    }
}

impl Drop for OpenStream {
    fn drop(&mut self) {
        self.backend.release_actor(self.actor_id, self.stream);
        self.backend.stream_closed(self.actor_id);
    }
}

/// How an insert meets a rate limiter that holds inserts back.
#[derive(Clone, Copy)]
pub enum Wait<'a> {
    /// Store at once (the iceoryx2 drain takes a message only while the limiter admits
    /// inserts; benchmarks and tests fill tables).
    Never,
    /// Wait until the limiter admits each transition, or shutdown.
    UntilAdmitted,
    /// Wait as [`UntilAdmitted`](Self::UntilAdmitted) for a stream that may die meanwhile:
    /// once the flag is set the rest of the request is left unstored (its sender resends it,
    /// unacknowledged, in full). The stream notes its actor's arrivals itself.
    Cancellable(&'a AtomicBool),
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

/// Why a requested checkpoint was not written.
#[derive(Debug, thiserror::Error)]
pub enum CheckpointError {
    #[error("no --checkpoint-dir configured: checkpoints are off")]
    Off,
    /// The name leaves the checkpoint root (absolute, `..`, a symbolic link).
    #[error("{0}")]
    Refused(String),
    #[error("checkpoint failed: {0}")]
    Failed(String),
}

/// A batch as cut from the table: the sampled items (sharing the stored frames) and the rate
/// limiter's state then. It is encoded only when sent: as a `pb::Batch` over gRPC
/// ([`to_proto`](Self::to_proto)), straight into the shared-memory sample over iceoryx2
/// (`wire::SampleReply`) or the stream's reply (`batch_codec::BatchReply`).
pub struct Cut {
    pub items: Vec<Transition>,
    pub rate_limiter: pb::RateLimiterState,
}

impl Cut {
    pub fn to_proto(&self) -> pb::Batch {
        let mut batch = wire::encode_batch(&self.items);
        batch.rate_limiter = Some(self.rate_limiter);
        batch
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[cfg(target_os = "linux")]
    fn own_nice() -> i32 {
        // SAFETY: reads the calling thread's priority.
        unsafe { libc::getpriority(libc::PRIO_PROCESS, libc::gettid() as libc::id_t) }
    }

    #[cfg(target_os = "linux")]
    #[test]
    fn an_ingest_thread_runs_nicer_and_the_others_keep_their_priority() {
        let before = own_nice();
        let (ingest, other) = std::thread::scope(|s| {
            let ingest = s.spawn(|| {
                lower_ingest_priority((before + 5).min(19));
                own_nice()
            });
            let other = s.spawn(own_nice);
            (ingest.join().unwrap(), other.join().unwrap())
        });
        assert_eq!(ingest, (before + 5).min(19));
        assert_eq!(other, before);
        assert_eq!(own_nice(), before);
    }
}
