//! `Replay`: the actors' insert stream, sampling, stats and checkpoints, served from a
//! [`ReplayBackend`] (the bulk `SampleStream` is answered by [`super::sample_stream`]).

use std::collections::HashMap;
use std::pin::Pin;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use prost::Message;
use proto::v1 as pb;
use tokio::sync::{mpsc, OwnedSemaphorePermit, Semaphore};
use tokio_stream::wrappers::ReceiverStream;
use tokio_stream::{Stream, StreamExt};
use tonic::{Request, Response, Status, Streaming};

use crate::auth::server::Caller;
use crate::backend::{
    lower_ingest_priority, CheckpointError, Cut, OpenStream, ReplayBackend, Wait,
};

pub(super) type BoxStream<T> = Pin<Box<dyn Stream<Item = Result<T, Status>> + Send>>;

pub struct ReplayService {
    pub backend: Arc<dyn ReplayBackend>,
    pub insert_streams: Arc<InsertStreams>,
}

fn timeout_of(ms: u32) -> Option<Duration> {
    (ms > 0).then(|| Duration::from_millis(ms as u64))
}

/// The insert streams open now, in all and per credential, held against
/// `replay.max_insert_streams` and `max_insert_streams_per_credential`.
#[derive(Default)]
pub struct InsertStreams {
    open: Mutex<HashMap<&'static str, usize>>,
    refused: std::sync::atomic::AtomicU64,
}

/// An open insert stream's place; dropping it frees the place.
struct StreamSlot {
    streams: Arc<InsertStreams>,
    caller: &'static str,
    backend: Arc<dyn ReplayBackend>,
}

impl InsertStreams {
    fn lock(&self) -> std::sync::MutexGuard<'_, HashMap<&'static str, usize>> {
        self.open.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// A place for one more stream of `caller`, or RESOURCE_EXHAUSTED naming the limit (counted).
    #[allow(clippy::manual_is_multiple_of)] // the workspace supports Rust 1.86
    fn admit(
        self: &Arc<Self>,
        caller: Caller,
        backend: &Arc<dyn ReplayBackend>,
    ) -> Result<StreamSlot, Status> {
        let c = backend.config();
        let mut open = self.lock();
        let total: usize = open.values().sum();
        let own = open.get(caller.0).copied().unwrap_or(0);
        let full = if total >= c.max_insert_streams {
            Some((
                "max_insert_streams",
                c.max_insert_streams,
                "in all".to_string(),
            ))
        } else if own >= c.max_insert_streams_per_credential {
            let scope = format!("under the {} credential", caller.0);
            let limit = c.max_insert_streams_per_credential;
            Some(("max_insert_streams_per_credential", limit, scope))
        } else {
            None
        };
        if let Some((name, limit, scope)) = full {
            drop(open);
            backend.count_limit_refusal(name);
            let why = format!("{limit} insert streams are open {scope} (replay.{name})");
            let n = self.refused.fetch_add(1, Ordering::Relaxed) + 1;
            if n == 1 || n % 1000 == 0 {
                tracing::warn!(
                    caller = caller.0,
                    refused_total = n,
                    "insert stream refused: {why}"
                );
            }
            return Err(Status::resource_exhausted(why));
        }
        *open.entry(caller.0).or_default() += 1;
        backend.set_open_insert_streams(total as u32 + 1);
        Ok(StreamSlot {
            streams: self.clone(),
            caller: caller.0,
            backend: backend.clone(),
        })
    }
}

impl Drop for StreamSlot {
    fn drop(&mut self) {
        let mut open = self.streams.lock();
        if let Some(n) = open.get_mut(self.caller) {
            *n = n.saturating_sub(1);
        }
        let total: usize = open.values().sum();
        self.backend.set_open_insert_streams(total as u32);
    }
}

/// Bytes a queued request is counted as: its encoding and the request's own allocation (so
/// empty requests cannot queue without bound either).
fn queued_bytes(req: &pb::InsertRequest, budget: u32) -> u32 {
    let overhead = std::mem::size_of::<pb::InsertRequest>() + 64;
    (req.encoded_len() + overhead).min(budget as usize) as u32
}

/// One insert stream. The reader keeps polling the connection while requests wait for the rate
/// limiter, so a peer that goes away, or is found cut off by keepalive, closes its stream (and
/// counts as gone) at once; what it sent and was not stored yet is dropped: the client resends
/// every unacknowledged transition on its next stream. What the stream holds unstored is
/// bounded by `replay.max_stream_queue_mib`: beyond it the reader waits, and HTTP/2 flow
/// control holds the sender back.
async fn insert_stream(
    backend: Arc<dyn ReplayBackend>,
    mut incoming: Streaming<pb::InsertRequest>,
    host: String,
    tx: mpsc::Sender<Result<pb::InsertResponse, Status>>,
    slot: StreamSlot,
) {
    let budget = (backend.config().max_stream_queue_mib << 20) as u32;
    let queue_bytes = Arc::new(Semaphore::new(budget as usize));
    let (queue_tx, mut queue_rx) =
        mpsc::unbounded_channel::<(pb::InsertRequest, OwnedSemaphorePermit)>();
    let broken = Arc::new(AtomicBool::new(false));
    // Validation, storage and rate-limiter waits block: on the stream's own thread, at the
    // ingest priority, so the learner's batches are served first.
    let storer = {
        let (backend, broken, tx) = (backend.clone(), broken.clone(), tx.clone());
        std::thread::Builder::new()
            .name("ingest".into())
            .spawn(move || {
                lower_ingest_priority(backend.config().grpc_ingest_nice);
                while let Some((req, held)) = queue_rx.blocking_recv() {
                    let resp = backend.insert(&req, Wait::Cancellable(&broken), &host);
                    drop((req, held));
                    if broken.load(Ordering::Acquire) || tx.blocking_send(Ok(resp)).is_err() {
                        break;
                    }
                }
            })
    };
    if let Err(e) = storer {
        let _ = tx
            .send(Err(Status::internal(format!("insert thread: {e}"))))
            .await;
        return;
    }
    let mut open: Option<OpenStream> = None;
    loop {
        match incoming.next().await {
            None => break,
            Some(Ok(req)) => {
                // Every request is stored and acknowledged, an empty one too (as before). The
                // first transition leases its actor id to the stream (an arrival too); a stream
                // that carries another actor's transition, or whose lease a newer stream took
                // over, ends with the reason, counted, before anything of it is stored.
                if let Some(actor_id) = req.transitions.first().map(|t| t.actor_id) {
                    if open.is_none() {
                        match OpenStream::claim(backend.clone(), actor_id) {
                            Ok(stream) => open = Some(stream),
                            Err(e) => {
                                // A refusal by a limit is counted by the limit, not the actor.
                                if e.reason != types::wire::RejectReason::StreamLimit {
                                    backend.count_rejection(actor_id, &e);
                                }
                                end(&e, &broken, &tx).await;
                                break;
                            }
                        }
                    }
                    let stream = open.as_ref().expect("claimed above");
                    if let Some(e) = stream.refusal(&req) {
                        backend.count_rejection(stream.actor_id, &e);
                        end(&e, &broken, &tx).await;
                        break;
                    }
                    backend.heard_from(actor_id);
                }
                let n = queued_bytes(&req, budget);
                let held = tokio::select! {
                    held = queue_bytes.clone().acquire_many_owned(n) => held,
                    // The peer went away while this stream's queue was full.
                    _ = tx.closed() => break,
                };
                let Ok(held) = held else { break };
                if queue_tx.send((req, held)).is_err() {
                    break;
                }
            }
            Some(Err(status)) => {
                // Undecodable or oversized messages end the stream with that status; a client
                // that went away shows up here as a transport error.
                if matches!(status.code(), tonic::Code::Unknown | tonic::Code::Cancelled) {
                    tracing::debug!("insert stream closed: {status}");
                } else {
                    tracing::warn!("insert stream: {status}");
                }
                if status.code() == tonic::Code::OutOfRange
                    && status.message().contains("too large")
                {
                    backend.count_limit_refusal("max_insert_message_mib");
                }
                broken.store(true, Ordering::Release);
                let _ = tx.send(Err(status)).await;
                break;
            }
        }
    }
    drop(open);
    drop(slot);
    // A clean end of the client's side: the storer still stores and acknowledges its last
    // requests, and the response stream ends when it does.
    drop(queue_tx);
}

/// Ends an insert stream with `e` as its status.
async fn end(
    e: &types::wire::WireError,
    broken: &AtomicBool,
    tx: &mpsc::Sender<Result<pb::InsertResponse, Status>>,
) {
    tracing::warn!("insert stream refused: {e}");
    broken.store(true, Ordering::Release);
    let code = crate::grpc::reason_code(e.reason);
    let _ = tx.send(Err(Status::new(code, e.to_string()))).await;
}

#[tonic::async_trait]
impl pb::replay_server::Replay for ReplayService {
    type InsertStream = BoxStream<pb::InsertResponse>;

    async fn insert(
        &self,
        request: Request<Streaming<pb::InsertRequest>>,
    ) -> Result<Response<Self::InsertStream>, Status> {
        let host = request
            .remote_addr()
            .map(|a| a.ip().to_string())
            .unwrap_or_default();
        let slot = self
            .insert_streams
            .admit(Caller::of(&request), &self.backend)?;
        let (tx, rx) = mpsc::channel(64);
        tokio::spawn(insert_stream(
            self.backend.clone(),
            request.into_inner(),
            host,
            tx,
            slot,
        ));
        Ok(Response::new(Box::pin(ReceiverStream::new(rx))))
    }

    async fn sample(
        &self,
        request: Request<pb::SampleRequest>,
    ) -> Result<Response<pb::SampleResponse>, Status> {
        let r = request.into_inner();
        let backend = self.backend.clone();
        let batch = tokio::task::spawn_blocking(move || {
            backend
                .sample(r.batch_size as usize, timeout_of(r.timeout_ms))
                .map(|cut| cut.to_proto())
        })
        .await
        .map_err(|e| Status::internal(e.to_string()))?
        .map_err(super::sample_stream::sample_status)?;
        Ok(Response::new(pb::SampleResponse {
            request_id: r.request_id,
            batch: Some(batch),
            error: String::new(),
        }))
    }

    type SampleStreamStream = BoxStream<pb::SampleResponse>;

    /// Served by [`super::sample_stream::SampleStreamRoute`] (no `pb::Frame` copies); this
    /// prost path answers the same bytes where the route is not in front.
    async fn sample_stream(
        &self,
        request: Request<Streaming<pb::SampleRequest>>,
    ) -> Result<Response<Self::SampleStreamStream>, Status> {
        let replies =
            super::sample_stream::open(self.backend.clone(), request.into_inner()).await?;
        Ok(Response::new(Box::pin(replies.map(|r| {
            r.map(|b| pb::SampleResponse {
                request_id: b.request_id,
                batch: Some(
                    Cut {
                        items: b.items,
                        rate_limiter: b.rate_limiter,
                    }
                    .to_proto(),
                ),
                error: String::new(),
            })
        }))))
    }

    async fn info(&self, _: Request<pb::InfoRequest>) -> Result<Response<pb::ReplayStats>, Status> {
        let backend = self.backend.clone();
        let stats = tokio::task::spawn_blocking(move || backend.stats())
            .await
            .map_err(|e| Status::internal(e.to_string()))?;
        Ok(Response::new(stats))
    }

    async fn checkpoint(
        &self,
        request: Request<pb::CheckpointRequest>,
    ) -> Result<Response<pb::CheckpointResponse>, Status> {
        let name = request.into_inner().dir;
        let backend = self.backend.clone();
        let written = tokio::task::spawn_blocking(move || backend.checkpoint(&name))
            .await
            .map_err(|e| Status::internal(e.to_string()))?;
        match written {
            Ok(w) => {
                tracing::info!(
                    "checkpoint: {} items, {} frames, {} MB in {:.2} s",
                    w.items,
                    w.frames,
                    w.bytes >> 20,
                    w.seconds
                );
                Ok(Response::new(w))
            }
            Err(e @ CheckpointError::Off) => Err(Status::failed_precondition(e.to_string())),
            Err(e @ CheckpointError::Refused(_)) => {
                tracing::warn!("refused Checkpoint: {e}");
                Err(Status::invalid_argument(e.to_string()))
            }
            Err(e @ CheckpointError::Failed(_)) => Err(Status::internal(e.to_string())),
        }
    }
}
