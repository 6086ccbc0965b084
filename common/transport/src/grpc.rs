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
use tonic::service::interceptor::InterceptedService;
use tonic::transport::{Channel, Endpoint};

use super::{
    Ahead, BatchSource, InsertAck, PolicyWeights, TransitionSink, WeightsPublisher,
    WeightsSubscriber,
};
use crate::auth::{ClientAuth, ClientOptions};
use types::obs::Transition;
use types::wire::{self, RejectReason, TransitionEncoder};

pub mod batch_codec;
mod reconnect;
use reconnect::Ended;
pub mod health;
pub mod server;
mod sink;
pub use sink::GrpcTransitionSink;

/// Largest gRPC message either side accepts by default (batches and weights are large).
pub const MAX_MESSAGE_BYTES: usize = 64 << 20;
/// HTTP/2 windows for bulk streams (the 64 KiB default throttles 20 KB items).
pub const STREAM_WINDOW: u32 = 8 << 20;
pub const CONNECTION_WINDOW: u32 = 32 << 20;
/// Largest HTTP/2 frame either side accepts (16 KiB by default: a 1 MiB batch took 64 frames).
pub const MAX_FRAME_BYTES: u32 = 1 << 20;
/// Transition requests in flight per insert stream before `send` blocks.
pub const INSERT_WINDOW: usize = 256;
/// Most transitions coalesced into one insert request.
const MAX_PER_REQUEST: usize = 64;
/// Coalescing stops before a request passes this size (the least `replay.max_insert_message_mib`
/// a service may have); a single larger transition travels alone.
const MAX_REQUEST_BYTES: usize = 1 << 20;

fn runtime(name: &str) -> Result<Runtime> {
    tokio::runtime::Builder::new_multi_thread()
        .worker_threads(1)
        .thread_name(name)
        .enable_all()
        .build()
        .context("tokio runtime")
}

/// A channel that attaches the bearer token (when one is configured) to every request.
pub type AuthChannel = InterceptedService<Channel, ClientAuth>;

/// A lazily connecting channel with the windows and timeouts tuned for bulk transfer.
pub fn channel(endpoint: &str) -> Result<Channel> {
    endpoint_of(endpoint, None).map(|ep| ep.connect_lazy())
}

fn endpoint_of(endpoint: &str, tls_ca: Option<&[u8]>) -> Result<Endpoint> {
    let mut ep = Endpoint::from_shared(endpoint.to_string())
        .with_context(|| format!("bad endpoint {endpoint}"))?
        .initial_stream_window_size(STREAM_WINDOW)
        .initial_connection_window_size(CONNECTION_WINDOW)
        .max_frame_size(MAX_FRAME_BYTES)
        .tcp_nodelay(true)
        .connect_timeout(Duration::from_secs(5))
        // A dead connection (peer gone, network cut) is found within ~20 s, then redialled.
        .http2_keep_alive_interval(Duration::from_secs(10))
        .keep_alive_timeout(Duration::from_secs(10))
        .keep_alive_while_idle(true);
    if let Some(tls) = crate::auth::tls::client_config(endpoint, tls_ca)? {
        ep = ep
            .tls_config(tls)
            .with_context(|| format!("TLS for {endpoint}"))?;
    }
    Ok(ep)
}

/// [`channel`] with `opts`: TLS for `https://` endpoints, the token on every request.
pub fn auth_channel(endpoint: &str, opts: &ClientOptions) -> Result<AuthChannel> {
    let ep = endpoint_of(endpoint, opts.tls_ca.as_deref())?;
    if opts.token.is_some() && endpoint.starts_with("http://") && !is_loopback(ep.uri().host()) {
        tracing::warn!("sending the auth token to {endpoint} unencrypted: use https:// (TLS)");
    }
    Ok(InterceptedService::new(
        ep.connect_lazy(),
        ClientAuth::new(opts.token.clone()),
    ))
}

fn is_loopback(host: Option<&str>) -> bool {
    match host {
        Some("localhost") => true,
        Some(h) => h
            .trim_start_matches('[')
            .trim_end_matches(']')
            .parse::<std::net::IpAddr>()
            .is_ok_and(|ip| ip.is_loopback()),
        None => false,
    }
}

/// An unauthenticated service: retrying cannot help, the token must be fixed.
fn fatal(s: &tonic::Status) -> bool {
    matches!(
        s.code(),
        tonic::Code::Unauthenticated | tonic::Code::PermissionDenied
    )
}

fn replay_client(ch: AuthChannel) -> pb::replay_client::ReplayClient<AuthChannel> {
    pb::replay_client::ReplayClient::new(ch)
        .max_decoding_message_size(MAX_MESSAGE_BYTES)
        .max_encoding_message_size(MAX_MESSAGE_BYTES)
}

type BatchResult = Result<Vec<Transition>, String>;

/// How often the stream task checks whether the learner has taken a batch, while `depth`
/// are waiting.
const AHEAD_POLL: Duration = Duration::from_micros(500);

/// The learner's end: a server stream of batches decoded in the background, so `sample`
/// pops a ready batch. The task polls how many batches wait instead of blocking on a full
/// queue: a task woken by `sample` would take the learner's core for its next decode.
pub struct GrpcBatchSource {
    rt: Runtime,
    ch: AuthChannel,
    stream: Option<BatchStream>,
    /// Batches decoded ahead on this side, and the most the stream asks for beyond those
    /// `sample` took (its credits). 16 hides the stream's latency on a loaded 2-core machine
    /// (`replay bench --transport grpc --actors 4`: 268 batches/s at 4, 580 at 16, 598 at 32)
    /// and is far inside the rate limiter's error buffer (one training round, 100 batches).
    pub depth: usize,
    /// `SampleRequest.frame_cache_mib` of the stream (0: every frame in full every time).
    pub frame_cache_mib: u32,
    stop: Option<Arc<AtomicBool>>,
}

struct BatchStream {
    batch_size: usize,
    rx: mpsc::UnboundedReceiver<BatchResult>,
    ahead: Ahead,
}

impl GrpcBatchSource {
    pub fn connect(endpoint: &str) -> Result<Self> {
        Self::connect_with(endpoint, &crate::auth::client_defaults()?)
    }

    pub fn connect_with(endpoint: &str, opts: &ClientOptions) -> Result<Self> {
        let rt = runtime("grpc-batches")?;
        let ch = {
            let _g = rt.enter();
            auth_channel(endpoint, opts)?
        };
        Ok(Self {
            rt,
            ch,
            stream: None,
            depth: 16,
            frame_cache_mib: 0,
            stop: None,
        })
    }

    /// One batch through the unary `Sample` call (no client-side prefetch).
    pub fn sample_once(&mut self, batch_size: usize, timeout: Duration) -> Result<Vec<Transition>> {
        let mut client = replay_client(self.ch.clone());
        let req = pb::SampleRequest {
            batch_size: batch_size as u32,
            timeout_ms: timeout.as_millis() as u32,
            request_id: 0,
            frame_cache_mib: 0,
            ..Default::default()
        };
        let resp = self.rt.block_on(client.sample(req))?.into_inner();
        Ok(wire::decode_batch(&resp.batch.unwrap_or_default())?)
    }
}

impl BatchSource for GrpcBatchSource {
    fn sample(&mut self, batch_size: usize) -> Result<Vec<Transition>> {
        if self.stream.as_ref().map(|s| s.batch_size) != Some(batch_size) {
            let (tx, rx) = mpsc::unbounded_channel();
            let ahead = Ahead::default();
            self.rt.spawn(reconnect::keep_streaming(BatchSession {
                ch: self.ch.clone(),
                req: pb::SampleRequest {
                    batch_size: batch_size as u32,
                    timeout_ms: 0,
                    request_id: 0,
                    frame_cache_mib: self.frame_cache_mib,
                    ..Default::default()
                },
                queue: BatchQueue {
                    tx,
                    ahead: ahead.clone(),
                    depth: self.depth.max(1),
                },
            }));
            self.stream = Some(BatchStream {
                batch_size,
                rx,
                ahead,
            });
        }
        let stream = self.stream.as_mut().expect("stream set");
        let next = loop {
            let wait = async { tokio::time::timeout(super::STOP_POLL, stream.rx.recv()).await };
            if let Ok(next) = self.rt.block_on(wait) {
                break next;
            }
            if super::stopping(&self.stop) {
                return Err(super::Stopped.into());
            }
        };
        stream.ahead.taken();
        match next {
            Some(Ok(batch)) => Ok(batch),
            Some(Err(e)) => anyhow::bail!("sample: {e}"),
            None => anyhow::bail!("sample stream task ended"),
        }
    }

    fn set_stop(&mut self, stop: Arc<AtomicBool>) {
        self.stop = Some(stop);
    }
}

/// The stream task's end of the queue to `sample`.
struct BatchQueue {
    tx: mpsc::UnboundedSender<BatchResult>,
    ahead: Ahead,
    depth: usize,
}

impl BatchQueue {
    fn send(&self, batch: BatchResult) -> bool {
        self.ahead.add();
        self.tx.send(batch).is_ok()
    }

    fn closed(&self) -> bool {
        self.tx.is_closed()
    }

    /// Batches `sample` has room for beyond those waiting.
    fn room_left(&self) -> usize {
        self.depth.saturating_sub(self.ahead.count())
    }

    /// Waits until fewer than `depth` batches wait; false once `sample`'s side is gone.
    async fn room(&self) -> bool {
        while self.ahead.count() >= self.depth {
            if self.closed() {
                return false;
            }
            tokio::time::sleep(AHEAD_POLL).await;
        }
        true
    }
}

/// `SampleStream` through [`batch_codec::DecodedReplyCodec`]: each reply decoded straight
/// from tonic's buffer; `requests` carries the opening request, then the credits.
async fn sample_stream(
    ch: &AuthChannel,
    req: pb::SampleRequest,
    requests: mpsc::UnboundedReceiver<pb::SampleRequest>,
) -> Result<tonic::Streaming<wire::DecodedReply>, tonic::Status> {
    let codec = batch_codec::DecodedReplyCodec {
        frame_cache_bytes: batch_codec::frame_cache_bytes(&req),
    };
    let mut grpc =
        tonic::client::Grpc::new(ch.clone()).max_decoding_message_size(MAX_MESSAGE_BYTES);
    grpc.ready()
        .await
        .map_err(|e| tonic::Status::unavailable(format!("replay not ready: {e}")))?;
    let path =
        tonic::codegen::http::uri::PathAndQuery::from_static(batch_codec::SAMPLE_STREAM_PATH);
    let requests = tokio_stream::wrappers::UnboundedReceiverStream::new(requests);
    let resp = grpc
        .streaming(tonic::Request::new(requests), path, codec)
        .await?;
    Ok(resp.into_inner())
}

/// The learner's batch stream: batches of one size into the queue to `sample`.
struct BatchSession {
    ch: AuthChannel,
    req: pb::SampleRequest,
    queue: BatchQueue,
}

/// A refusal that no reconnect can change: a bad request, or a wrong or missing token.
fn refused_for_good(s: &tonic::Status) -> bool {
    s.code() == tonic::Code::InvalidArgument || fatal(s)
}

impl reconnect::Session for BatchSession {
    async fn run(&mut self) -> Ended {
        // Credits keep (batches asked for and not yet received) + (batches waiting for
        // `sample`) at `depth`: the service cuts no batch the learner has no room for.
        let mut asked = (self.queue.room_left() as u32).max(1);
        let (credits, requests) = mpsc::unbounded_channel();
        let first = pb::SampleRequest {
            credits: asked,
            ..self.req
        };
        let _ = credits.send(first);
        let mut stream = match sample_stream(&self.ch, first, requests).await {
            Ok(stream) => stream,
            Err(s) if refused_for_good(&s) => {
                if fatal(&s) {
                    tracing::error!("sample stream refused: {}", s.message());
                }
                self.queue.send(Err(s.to_string()));
                return Ended::Finished;
            }
            Err(s) => {
                tracing::debug!("sample stream: {s}");
                return self.unless_closed(Ended::Failed);
            }
        };
        let mut progressed = false;
        loop {
            if !self.queue.room().await {
                return Ended::Finished;
            }
            let more = (self.queue.room_left() as u32).saturating_sub(asked);
            if more > 0 {
                let _ = credits.send(pb::SampleRequest {
                    credits: more,
                    ..Default::default()
                });
                asked += more;
            }
            // Waits in steps of AHEAD_POLL, so credits follow the batches `sample` takes.
            let Ok(next) = tokio::time::timeout(AHEAD_POLL, stream.message()).await else {
                continue;
            };
            match next {
                Ok(Some((_, batch))) => {
                    progressed = true;
                    asked = asked.saturating_sub(1);
                    if !self.queue.send(batch) {
                        return Ended::Finished;
                    }
                }
                Ok(None) => break,
                Err(s) if refused_for_good(&s) => {
                    self.queue.send(Err(s.to_string()));
                    return Ended::Finished;
                }
                Err(s) => {
                    tracing::debug!("sample stream: {s}");
                    break;
                }
            }
        }
        self.unless_closed(Ended::broke(progressed))
    }
}

impl BatchSession {
    /// `ended`, or finished when `sample`'s side is gone.
    fn unless_closed(&self, ended: Ended) -> Ended {
        if self.queue.closed() {
            Ended::Finished
        } else {
            ended
        }
    }
}

/// Operator calls on the replay service: stats and checkpoints.
pub struct GrpcReplayAdmin {
    rt: Runtime,
    client: pb::replay_client::ReplayClient<AuthChannel>,
}

impl GrpcReplayAdmin {
    pub fn connect(endpoint: &str) -> Result<Self> {
        Self::connect_with(endpoint, &crate::auth::client_defaults()?)
    }

    pub fn connect_with(endpoint: &str, opts: &ClientOptions) -> Result<Self> {
        let rt = runtime("grpc-admin")?;
        let client = {
            let _g = rt.enter();
            replay_client(auth_channel(endpoint, opts)?)
        };
        Ok(Self { rt, client })
    }
    pub fn info(&mut self) -> Result<pb::ReplayStats> {
        Ok(self
            .rt
            .block_on(self.client.info(pb::InfoRequest {}))?
            .into_inner())
    }
    /// Writes a checkpoint (into `dir`, or the service's checkpoint directory when empty).
    pub fn checkpoint(&mut self, dir: &str) -> Result<pb::CheckpointResponse> {
        Ok(self
            .rt
            .block_on(
                self.client
                    .checkpoint(pb::CheckpointRequest { dir: dir.into() }),
            )?
            .into_inner())
    }
    /// Waits until the service answers (e.g. right after starting it).
    pub fn wait_ready(&mut self, timeout: Duration) -> Result<pb::ReplayStats> {
        self.wait_ready_unless(timeout, &|| false)
            .map(|s| s.expect("never stopped"))
    }

    /// [`wait_ready`](Self::wait_ready) that gives up, with `None`, as soon as `stop` says
    /// so (a SIGTERM while the service is away).
    pub fn wait_ready_unless(
        &mut self,
        timeout: Duration,
        stop: &dyn Fn() -> bool,
    ) -> Result<Option<pb::ReplayStats>> {
        let start = Instant::now();
        loop {
            if stop() {
                return Ok(None);
            }
            match self.info() {
                Ok(s) => return Ok(Some(s)),
                Err(e) if e.downcast_ref::<tonic::Status>().is_some_and(fatal) => {
                    return Err(e.context("replay service refused the connection"))
                }
                Err(e) if start.elapsed() > timeout => {
                    return Err(e.context("replay service not ready"))
                }
                Err(_) => std::thread::sleep(Duration::from_millis(50)),
            }
        }
    }
}

fn weights_client(ch: AuthChannel) -> pb::weights_client::WeightsClient<AuthChannel> {
    pb::weights_client::WeightsClient::new(ch)
        .max_decoding_message_size(MAX_MESSAGE_BYTES)
        .max_encoding_message_size(MAX_MESSAGE_BYTES)
}

/// The learner publishes weights to the weights service (hosted by `replay serve`).
pub struct GrpcWeightsPublisher {
    rt: Runtime,
    client: pb::weights_client::WeightsClient<AuthChannel>,
}

impl GrpcWeightsPublisher {
    pub fn connect(endpoint: &str) -> Result<Self> {
        Self::connect_with(endpoint, &crate::auth::client_defaults()?)
    }

    pub fn connect_with(endpoint: &str, opts: &ClientOptions) -> Result<Self> {
        let rt = runtime("grpc-weights-pub")?;
        let client = {
            let _g = rt.enter();
            weights_client(auth_channel(endpoint, opts)?)
        };
        Ok(Self { rt, client })
    }
}

impl WeightsPublisher for GrpcWeightsPublisher {
    fn publish(&mut self, weights: &PolicyWeights) -> Result<()> {
        self.rt
            .block_on(self.client.publish(wire::weights_to_proto(weights)))?;
        Ok(())
    }
}

/// Actors receive the newest weights; a background stream keeps only the latest version.
pub struct GrpcWeightsSubscriber {
    _rt: Runtime,
    latest: Arc<Mutex<Option<PolicyWeights>>>,
    /// Set when the service refuses the subscription (wrong or missing token).
    refused: Arc<Mutex<Option<String>>>,
    returned: u64,
}

impl GrpcWeightsSubscriber {
    pub fn connect(endpoint: &str) -> Result<Self> {
        Self::connect_with(endpoint, &crate::auth::client_defaults()?)
    }

    pub fn connect_with(endpoint: &str, opts: &ClientOptions) -> Result<Self> {
        let rt = runtime("grpc-weights-sub")?;
        let client = {
            let _g = rt.enter();
            weights_client(auth_channel(endpoint, opts)?)
        };
        let latest = Arc::new(Mutex::new(None));
        let refused = Arc::new(Mutex::new(None));
        rt.spawn(reconnect::keep_streaming(WeightsSession {
            client,
            latest: latest.clone(),
            refused: refused.clone(),
        }));
        Ok(Self {
            _rt: rt,
            latest,
            refused,
            returned: 0,
        })
    }
}

/// The actor's weights stream: keeps the newest version it received.
struct WeightsSession {
    client: pb::weights_client::WeightsClient<AuthChannel>,
    latest: Arc<Mutex<Option<PolicyWeights>>>,
    refused: Arc<Mutex<Option<String>>>,
}

impl reconnect::Session for WeightsSession {
    async fn run(&mut self) -> Ended {
        let after = self
            .latest
            .lock()
            .unwrap()
            .as_ref()
            .map_or(0, |w| w.version);
        let request = pb::SubscribeRequest {
            after_version: after,
        };
        match self.client.subscribe(request).await {
            Ok(resp) => {
                let mut stream = resp.into_inner();
                let mut progressed = false;
                while let Ok(Some(w)) = stream.message().await {
                    progressed = true;
                    *self.latest.lock().unwrap() = Some(wire::weights_from_proto(&w));
                }
                Ended::broke(progressed)
            }
            Err(s) if fatal(&s) => {
                tracing::error!("weights subscription refused: {}", s.message());
                *self.refused.lock().unwrap() = Some(s.to_string());
                Ended::Finished
            }
            Err(s) => {
                tracing::debug!("weights stream: {s}");
                Ended::Failed
            }
        }
    }
}

impl WeightsSubscriber for GrpcWeightsSubscriber {
    fn poll_latest(&mut self) -> Result<Option<PolicyWeights>> {
        if let Some(e) = self.refused.lock().unwrap().as_ref() {
            anyhow::bail!("weights subscription: {e}");
        }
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
    client: pb::training_status_service_client::TrainingStatusServiceClient<AuthChannel>,
}

impl GrpcStatusClient {
    pub fn connect(endpoint: &str) -> Result<Self> {
        Self::connect_with(endpoint, &crate::auth::client_defaults()?)
    }

    pub fn connect_with(endpoint: &str, opts: &ClientOptions) -> Result<Self> {
        let rt = runtime("grpc-status")?;
        let client = {
            let _g = rt.enter();
            pb::training_status_service_client::TrainingStatusServiceClient::new(auth_channel(
                endpoint, opts,
            )?)
        };
        Ok(Self { rt, client })
    }
    pub fn get(&mut self) -> Result<pb::TrainingStatus> {
        Ok(self
            .rt
            .block_on(self.client.get(pb::GetStatusRequest {}))?
            .into_inner())
    }
    pub fn update(&mut self, status: pb::TrainingStatus) -> Result<()> {
        self.rt.block_on(self.client.update(status))?;
        Ok(())
    }
    pub fn report_evaluation(&mut self, evaluation: pb::Evaluation) -> Result<()> {
        self.rt
            .block_on(self.client.report_evaluation(evaluation))?;
        Ok(())
    }
}

/// The gRPC status code of each rejection reason (documented in `replay.proto`).
pub fn reason_code(reason: types::wire::RejectReason) -> tonic::Code {
    match reason {
        types::wire::RejectReason::BadShape
        | types::wire::RejectReason::NonFinite
        | types::wire::RejectReason::OutOfRange
        | types::wire::RejectReason::SchemaMismatch
        | types::wire::RejectReason::Unspecified => tonic::Code::InvalidArgument,
        types::wire::RejectReason::UnknownVersion => tonic::Code::Unimplemented,
        types::wire::RejectReason::Oversized | types::wire::RejectReason::StreamLimit => {
            tonic::Code::ResourceExhausted
        }
        types::wire::RejectReason::MissingFrames => tonic::Code::FailedPrecondition,
        types::wire::RejectReason::ActorIdHeld => tonic::Code::AlreadyExists,
        types::wire::RejectReason::ForeignActor => tonic::Code::PermissionDenied,
        types::wire::RejectReason::Unauthenticated => tonic::Code::Unauthenticated,
    }
}

#[cfg(test)]
mod tests {
    #[test]
    fn rejections_map_to_the_documented_status_codes() {
        use types::wire::RejectReason;
        assert_eq!(
            super::reason_code(RejectReason::MissingFrames),
            tonic::Code::FailedPrecondition
        );
        assert_eq!(
            super::reason_code(RejectReason::UnknownVersion),
            tonic::Code::Unimplemented
        );
        assert_eq!(
            super::reason_code(RejectReason::OutOfRange),
            tonic::Code::InvalidArgument
        );
        assert_eq!(
            super::reason_code(RejectReason::Oversized),
            tonic::Code::ResourceExhausted
        );
        assert_eq!(
            super::reason_code(RejectReason::ActorIdHeld),
            tonic::Code::AlreadyExists
        );
        assert_eq!(
            super::reason_code(RejectReason::ForeignActor),
            tonic::Code::PermissionDenied
        );
        assert_eq!(
            super::reason_code(RejectReason::Unauthenticated),
            tonic::Code::Unauthenticated
        );
    }

    use super::*;

    /// A stop request ends the wait for a service that is not there at once, and the wait
    /// otherwise ends at its timeout with an error.
    #[test]
    fn waiting_for_an_absent_service_ends_on_stop_or_timeout() {
        let port = std::net::TcpListener::bind("127.0.0.1:0")
            .unwrap()
            .local_addr()
            .unwrap()
            .port();
        let mut admin = GrpcReplayAdmin::connect(&format!("http://127.0.0.1:{port}")).unwrap();
        let t = Instant::now();
        let stopped = admin.wait_ready_unless(Duration::from_secs(60), &|| {
            t.elapsed() > Duration::from_millis(200)
        });
        assert!(matches!(stopped, Ok(None)));
        assert!(t.elapsed() < Duration::from_secs(5));
        assert!(admin.wait_ready(Duration::from_millis(200)).is_err());
    }
}
