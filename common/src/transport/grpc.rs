//! gRPC (tonic) clients of the replay, weights and training-status services. Each client
//! owns a small tokio runtime so callers stay synchronous; streams reconnect with backoff.

use std::collections::BTreeMap;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use anyhow::{Context, Result};
use proto::v1 as pb;
use tokio::runtime::Runtime;
use tokio::sync::mpsc;
use tokio_stream::wrappers::ReceiverStream;
use tonic::transport::{Channel, Endpoint};

use super::{BatchSource, InsertAck, PolicyWeights, TransitionSink, WeightsPublisher, WeightsSubscriber};
use crate::obs::Transition;
use crate::wire::{self, RejectReason, TransitionEncoder};

/// Largest gRPC message either side accepts by default (batches and weights are large).
pub const MAX_MESSAGE_BYTES: usize = 64 << 20;
/// HTTP/2 windows for bulk streams (the 64 KiB default throttles 20 KB items).
pub const STREAM_WINDOW: u32 = 8 << 20;
pub const CONNECTION_WINDOW: u32 = 32 << 20;
/// Transition requests in flight per insert stream before `send` blocks.
pub const INSERT_WINDOW: usize = 256;
/// Most transitions coalesced into one insert request.
const MAX_PER_REQUEST: usize = 64;

fn runtime(name: &str) -> Result<Runtime> {
    tokio::runtime::Builder::new_multi_thread()
        .worker_threads(1)
        .thread_name(name)
        .enable_all()
        .build()
        .context("tokio runtime")
}

/// A lazily connecting channel with the windows and timeouts tuned for bulk transfer.
pub fn channel(endpoint: &str) -> Result<Channel> {
    let ep = Endpoint::from_shared(endpoint.to_string())
        .with_context(|| format!("bad endpoint {endpoint}"))?
        .initial_stream_window_size(STREAM_WINDOW)
        .initial_connection_window_size(CONNECTION_WINDOW)
        .tcp_nodelay(true)
        .connect_timeout(Duration::from_secs(5))
        .http2_keep_alive_interval(Duration::from_secs(20))
        .keep_alive_while_idle(true);
    Ok(ep.connect_lazy())
}

fn replay_client(ch: Channel) -> pb::replay_client::ReplayClient<Channel> {
    pb::replay_client::ReplayClient::new(ch)
        .max_decoding_message_size(MAX_MESSAGE_BYTES)
        .max_encoding_message_size(MAX_MESSAGE_BYTES)
}

/// Exponential backoff 50 ms .. 2 s.
struct Backoff(Duration);
impl Backoff {
    fn new() -> Self {
        Self(Duration::from_millis(50))
    }
    async fn wait(&mut self) {
        tokio::time::sleep(self.0).await;
        self.0 = (self.0 * 2).min(Duration::from_secs(2));
    }
}

#[derive(Default)]
struct SinkShared {
    accepted: AtomicU64,
    rejected: AtomicU64,
    should_wait: AtomicBool,
    /// Transitions handed to the stream and not acknowledged yet.
    pending: AtomicU64,
    last_error: Mutex<Option<String>>,
}

/// The actor's end of the insert stream. `send` encodes (with frame de-duplication) and
/// queues; a background task batches, streams, resends on MISSING_FRAMES or reconnect.
pub struct GrpcTransitionSink {
    rt: Runtime,
    tx: Option<mpsc::Sender<(Transition, pb::Transition)>>,
    encoder: TransitionEncoder,
    shared: Arc<SinkShared>,
}

impl GrpcTransitionSink {
    pub fn connect(endpoint: &str) -> Result<Self> {
        let rt = runtime("grpc-sink")?;
        let ch = {
            let _g = rt.enter();
            channel(endpoint)?
        };
        let (tx, rx) = mpsc::channel(INSERT_WINDOW);
        let shared = Arc::new(SinkShared::default());
        rt.spawn(drive_inserts(ch, rx, shared.clone()));
        Ok(Self { rt, tx: Some(tx), encoder: TransitionEncoder::new(), shared })
    }

    fn ack(&self) -> InsertAck {
        InsertAck {
            accepted: self.shared.accepted.load(Ordering::Relaxed),
            rejected: self.shared.rejected.load(Ordering::Relaxed),
            should_wait: self.shared.should_wait.load(Ordering::Relaxed),
        }
    }

    /// Waits until every queued transition is acknowledged (or `timeout` passes).
    pub fn flush(&mut self, timeout: Duration) -> Result<InsertAck> {
        let start = Instant::now();
        while self.shared.pending.load(Ordering::Acquire) > 0 {
            if start.elapsed() > timeout {
                let err = self.shared.last_error.lock().unwrap().clone().unwrap_or_default();
                anyhow::bail!("flush: {} transitions unacknowledged after {timeout:?} {err}", self.shared.pending.load(Ordering::Acquire));
            }
            std::thread::sleep(Duration::from_millis(1));
        }
        Ok(self.ack())
    }

    /// The last rejection or stream error reported by the service.
    pub fn last_error(&self) -> Option<String> {
        self.shared.last_error.lock().unwrap().clone()
    }
}

impl TransitionSink for GrpcTransitionSink {
    fn send(&mut self, transition: &Transition) -> Result<InsertAck> {
        let msg = self.encoder.encode(transition);
        self.shared.pending.fetch_add(1, Ordering::AcqRel);
        let tx = self.tx.as_ref().context("sink closed")?;
        tx.blocking_send((transition.clone(), msg)).map_err(|_| anyhow::anyhow!("insert stream task ended"))?;
        Ok(self.ack())
    }
}

impl Drop for GrpcTransitionSink {
    fn drop(&mut self) {
        let _ = self.flush(Duration::from_secs(5));
        self.tx = None;
        let _ = &self.rt;
    }
}

type Queued = (Transition, pb::Transition);

/// The insert stream: reconnects with backoff and resends unacknowledged transitions in full.
async fn drive_inserts(ch: Channel, mut rx: mpsc::Receiver<Queued>, shared: Arc<SinkShared>) {
    let mut client = replay_client(ch);
    let mut in_flight: BTreeMap<u64, Vec<Queued>> = BTreeMap::new();
    let mut resend: Vec<Queued> = Vec::new();
    let mut seq = 0u64;
    let mut backoff = Backoff::new();
    let mut closed = false;
    loop {
        // Everything unacknowledged travels again, in full, on the new stream.
        for (_, items) in std::mem::take(&mut in_flight) {
            resend.extend(items.into_iter().map(|(t, _)| {
                let full = wire::encode_transition(&t, false);
                (t, full)
            }));
        }
        if closed && resend.is_empty() {
            return;
        }
        let (req_tx, req_rx) = mpsc::channel::<pb::InsertRequest>(16);
        let mut responses = match client.insert(ReceiverStream::new(req_rx)).await {
            Ok(r) => r.into_inner(),
            Err(e) => {
                *shared.last_error.lock().unwrap() = Some(e.to_string());
                tracing::debug!("insert stream: {e}; retrying");
                backoff.wait().await;
                continue;
            }
        };
        let mut window_items = 0usize;
        loop {
            let want_more = !closed && window_items < INSERT_WINDOW;
            if !resend.is_empty() && window_items < INSERT_WINDOW {
                let items: Vec<Queued> = resend.drain(..resend.len().min(MAX_PER_REQUEST)).collect();
                seq += 1;
                window_items += items.len();
                let req = pb::InsertRequest { seq, transitions: items.iter().map(|(_, m)| m.clone()).collect() };
                in_flight.insert(seq, items);
                if req_tx.send(req).await.is_err() {
                    break;
                }
                continue;
            }
            tokio::select! {
                item = rx.recv(), if want_more => match item {
                    None => { closed = true; if in_flight.is_empty() { return; } }
                    Some(first) => {
                        let mut items = vec![first];
                        while items.len() < MAX_PER_REQUEST {
                            match rx.try_recv() { Ok(i) => items.push(i), Err(_) => break }
                        }
                        seq += 1;
                        window_items += items.len();
                        let req = pb::InsertRequest { seq, transitions: items.iter().map(|(_, m)| m.clone()).collect() };
                        in_flight.insert(seq, items);
                        if req_tx.send(req).await.is_err() { break; }
                    }
                },
                resp = responses.message() => match resp {
                    Ok(Some(r)) => {
                        backoff = Backoff::new();
                        shared.accepted.store(r.accepted, Ordering::Relaxed);
                        shared.rejected.store(r.rejected, Ordering::Relaxed);
                        shared.should_wait.store(r.should_wait, Ordering::Relaxed);
                        let Some(items) = in_flight.remove(&r.seq) else { continue };
                        window_items -= items.len();
                        let mut done = items.len() as u64;
                        for rej in &r.rejections {
                            let Some((t, _)) = items.get(rej.index as usize) else { continue };
                            if rej.reason == RejectReason::MissingFrames as i32 {
                                resend.push((t.clone(), wire::encode_transition(t, false)));
                                done -= 1;
                            } else {
                                tracing::warn!("replay rejected transition (actor {} episode {} step {}): {}", t.actor_id, t.episode_id, t.step, rej.message);
                                *shared.last_error.lock().unwrap() = Some(rej.message.clone());
                            }
                        }
                        shared.pending.fetch_sub(done, Ordering::AcqRel);
                        if closed && in_flight.is_empty() && resend.is_empty() { return; }
                    }
                    Ok(None) => break,
                    Err(status) => {
                        tracing::warn!("insert stream ended: {status}");
                        *shared.last_error.lock().unwrap() = Some(status.to_string());
                        break;
                    }
                },
            }
        }
        backoff.wait().await;
    }
}

/// The learner's end: a server stream of batches decoded in the background, so `sample`
/// pops a ready batch.
pub struct GrpcBatchSource {
    rt: Runtime,
    ch: Channel,
    stream: Option<(usize, mpsc::Receiver<Result<Vec<Transition>, String>>)>,
    /// Batches decoded ahead on this side.
    pub depth: usize,
}

impl GrpcBatchSource {
    pub fn connect(endpoint: &str) -> Result<Self> {
        let rt = runtime("grpc-batches")?;
        let ch = {
            let _g = rt.enter();
            channel(endpoint)?
        };
        Ok(Self { rt, ch, stream: None, depth: 4 })
    }

    /// One batch through the unary `Sample` call (no client-side prefetch).
    pub fn sample_once(&mut self, batch_size: usize, timeout: Duration) -> Result<Vec<Transition>> {
        let mut client = replay_client(self.ch.clone());
        let req = pb::SampleRequest { batch_size: batch_size as u32, timeout_ms: timeout.as_millis() as u32, request_id: 0 };
        let resp = self.rt.block_on(client.sample(req))?.into_inner();
        Ok(wire::decode_batch(&resp.batch.unwrap_or_default())?)
    }
}

impl BatchSource for GrpcBatchSource {
    fn sample(&mut self, batch_size: usize) -> Result<Vec<Transition>> {
        if self.stream.as_ref().map(|s| s.0) != Some(batch_size) {
            let (tx, rx) = mpsc::channel(self.depth);
            self.rt.spawn(drive_batches(replay_client(self.ch.clone()), batch_size, tx));
            self.stream = Some((batch_size, rx));
        }
        let rx = &mut self.stream.as_mut().expect("stream set").1;
        match rx.blocking_recv() {
            Some(Ok(batch)) => Ok(batch),
            Some(Err(e)) => anyhow::bail!("sample: {e}"),
            None => anyhow::bail!("sample stream task ended"),
        }
    }
}

async fn drive_batches(
    mut client: pb::replay_client::ReplayClient<Channel>,
    batch_size: usize,
    tx: mpsc::Sender<Result<Vec<Transition>, String>>,
) {
    let mut backoff = Backoff::new();
    loop {
        let req = pb::SampleRequest { batch_size: batch_size as u32, timeout_ms: 0, request_id: 0 };
        match client.sample_stream(req).await {
            Ok(resp) => {
                let mut stream = resp.into_inner();
                loop {
                    match stream.message().await {
                        Ok(Some(r)) => {
                            backoff = Backoff::new();
                            let batch = wire::decode_batch(&r.batch.unwrap_or_default()).map_err(|e| e.to_string());
                            if tx.send(batch).await.is_err() {
                                return;
                            }
                        }
                        Ok(None) => break,
                        Err(s) if s.code() == tonic::Code::InvalidArgument => {
                            let _ = tx.send(Err(s.to_string())).await;
                            return;
                        }
                        Err(s) => {
                            tracing::debug!("sample stream: {s}");
                            break;
                        }
                    }
                }
            }
            Err(s) if s.code() == tonic::Code::InvalidArgument => {
                let _ = tx.send(Err(s.to_string())).await;
                return;
            }
            Err(s) => tracing::debug!("sample stream: {s}"),
        }
        if tx.is_closed() {
            return;
        }
        backoff.wait().await;
    }
}

/// Operator calls on the replay service: stats and checkpoints.
pub struct GrpcReplayAdmin {
    rt: Runtime,
    client: pb::replay_client::ReplayClient<Channel>,
}

impl GrpcReplayAdmin {
    pub fn connect(endpoint: &str) -> Result<Self> {
        let rt = runtime("grpc-admin")?;
        let client = {
            let _g = rt.enter();
            replay_client(channel(endpoint)?)
        };
        Ok(Self { rt, client })
    }
    pub fn info(&mut self) -> Result<pb::ReplayStats> {
        Ok(self.rt.block_on(self.client.info(pb::InfoRequest {}))?.into_inner())
    }
    /// Writes a checkpoint (into `dir`, or the service's checkpoint directory when empty).
    pub fn checkpoint(&mut self, dir: &str) -> Result<pb::CheckpointResponse> {
        Ok(self.rt.block_on(self.client.checkpoint(pb::CheckpointRequest { dir: dir.into() }))?.into_inner())
    }
    /// Waits until the service answers (e.g. right after starting it).
    pub fn wait_ready(&mut self, timeout: Duration) -> Result<pb::ReplayStats> {
        let start = Instant::now();
        loop {
            match self.info() {
                Ok(s) => return Ok(s),
                Err(e) if start.elapsed() > timeout => return Err(e.context("replay service not ready")),
                Err(_) => std::thread::sleep(Duration::from_millis(50)),
            }
        }
    }
}

fn weights_client(ch: Channel) -> pb::weights_client::WeightsClient<Channel> {
    pb::weights_client::WeightsClient::new(ch)
        .max_decoding_message_size(MAX_MESSAGE_BYTES)
        .max_encoding_message_size(MAX_MESSAGE_BYTES)
}

/// The learner publishes weights to the weights service (hosted by `replay serve`).
pub struct GrpcWeightsPublisher {
    rt: Runtime,
    client: pb::weights_client::WeightsClient<Channel>,
}

impl GrpcWeightsPublisher {
    pub fn connect(endpoint: &str) -> Result<Self> {
        let rt = runtime("grpc-weights-pub")?;
        let client = {
            let _g = rt.enter();
            weights_client(channel(endpoint)?)
        };
        Ok(Self { rt, client })
    }
}

impl WeightsPublisher for GrpcWeightsPublisher {
    fn publish(&mut self, weights: &PolicyWeights) -> Result<()> {
        self.rt.block_on(self.client.publish(wire::weights_to_proto(weights)))?;
        Ok(())
    }
}

/// Actors receive the newest weights; a background stream keeps only the latest version.
pub struct GrpcWeightsSubscriber {
    _rt: Runtime,
    latest: Arc<Mutex<Option<PolicyWeights>>>,
    returned: u64,
}

impl GrpcWeightsSubscriber {
    pub fn connect(endpoint: &str) -> Result<Self> {
        let rt = runtime("grpc-weights-sub")?;
        let client = {
            let _g = rt.enter();
            weights_client(channel(endpoint)?)
        };
        let latest = Arc::new(Mutex::new(None));
        rt.spawn(drive_weights(client, latest.clone()));
        Ok(Self { _rt: rt, latest, returned: 0 })
    }
}

async fn drive_weights(mut client: pb::weights_client::WeightsClient<Channel>, latest: Arc<Mutex<Option<PolicyWeights>>>) {
    let mut backoff = Backoff::new();
    loop {
        let after = latest.lock().unwrap().as_ref().map_or(0, |w| w.version);
        if let Ok(resp) = client.subscribe(pb::SubscribeRequest { after_version: after }).await {
            let mut stream = resp.into_inner();
            while let Ok(Some(w)) = stream.message().await {
                backoff = Backoff::new();
                *latest.lock().unwrap() = Some(wire::weights_from_proto(&w));
            }
        }
        backoff.wait().await;
    }
}

impl WeightsSubscriber for GrpcWeightsSubscriber {
    fn poll_latest(&mut self) -> Result<Option<PolicyWeights>> {
        let guard = self.latest.lock().unwrap();
        match guard.as_ref() {
            Some(w) if w.version > self.returned => {
                self.returned = w.version;
                Ok(Some(w.clone()))
            }
            _ => Ok(None),
        }
    }
}

/// Reads and updates the training status (the learner updates, tools read).
pub struct GrpcStatusClient {
    rt: Runtime,
    client: pb::training_status_service_client::TrainingStatusServiceClient<Channel>,
}

impl GrpcStatusClient {
    pub fn connect(endpoint: &str) -> Result<Self> {
        let rt = runtime("grpc-status")?;
        let client = {
            let _g = rt.enter();
            pb::training_status_service_client::TrainingStatusServiceClient::new(channel(endpoint)?)
        };
        Ok(Self { rt, client })
    }
    pub fn get(&mut self) -> Result<pb::TrainingStatus> {
        Ok(self.rt.block_on(self.client.get(pb::GetStatusRequest {}))?.into_inner())
    }
    pub fn update(&mut self, status: pb::TrainingStatus) -> Result<()> {
        self.rt.block_on(self.client.update(status))?;
        Ok(())
    }
}
