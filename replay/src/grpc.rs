//! The gRPC servers: replay (insert stream, sampling, stats, checkpoints), weights
//! (publish / subscribe with the latest version for late joiners), training status.

use std::path::PathBuf;
use std::pin::Pin;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use proto::v1 as pb;
use tokio::sync::{mpsc, watch};
use tokio_stream::wrappers::ReceiverStream;
use tokio_stream::{Stream, StreamExt};
use tonic::{Request, Response, Status, Streaming};

use transport::auth::{Credential, ServerAuth};
use types::config::auth::AuthConfig;
use types::policy_export::PolicyLayout;

use crate::core::{Core, Cut, Wait};

type BoxStream<T> = Pin<Box<dyn Stream<Item = Result<T, Status>> + Send>>;

pub struct ReplayService {
    pub core: Arc<Core>,
    pub checkpoint_dir: Option<PathBuf>,
}

fn timeout_of(ms: u32) -> Option<Duration> {
    (ms > 0).then(|| Duration::from_millis(ms as u64))
}

/// Requests a stream holds received and not stored yet (our clients keep at most
/// `INSERT_WINDOW` transitions, so at most as many requests, unacknowledged).
const MAX_QUEUED_REQUESTS: usize = transport::grpc::INSERT_WINDOW;

/// One insert stream. The reader keeps polling the connection while requests wait for the rate
/// limiter, so a peer that goes away, or is found cut off by keepalive, closes its stream (and
/// counts as gone) at once; what it sent and was not stored yet is dropped: the client resends
/// every unacknowledged transition on its next stream.
async fn insert_stream(
    core: Arc<Core>,
    mut incoming: Streaming<pb::InsertRequest>,
    host: String,
    tx: mpsc::Sender<Result<pb::InsertResponse, Status>>,
) {
    let (queue_tx, mut queue_rx) = mpsc::channel::<pb::InsertRequest>(MAX_QUEUED_REQUESTS);
    let broken = Arc::new(AtomicBool::new(false));
    let storer = {
        let (core, broken, tx) = (core.clone(), broken.clone(), tx.clone());
        tokio::spawn(async move {
            while let Some(req) = queue_rx.recv().await {
                let (c, host, flag) = (core.clone(), host.clone(), broken.clone());
                // Validation, storage and rate-limiter waits block: keep them off the reactor.
                let stored = tokio::task::spawn_blocking(move || {
                    c.insert(&req, Wait::Cancellable(&flag), &host)
                })
                .await;
                if broken.load(Ordering::Acquire) {
                    break;
                }
                let resp = stored.map_err(|e| Status::internal(format!("insert task: {e}")));
                let failed = resp.is_err();
                if tx.send(resp).await.is_err() || failed {
                    break;
                }
            }
        })
    };
    let mut open = None;
    loop {
        match incoming.next().await {
            None => break,
            Some(Ok(req)) => {
                // Every request is stored and acknowledged, an empty one too (as before).
                if let Some(actor_id) = req.transitions.first().map(|t| t.actor_id) {
                    match open {
                        None => open = Some(core.open_stream(actor_id)), // notes the arrival too
                        Some(_) => core.heard_from(actor_id),
                    }
                }
                // Beyond the window (a client that ignores acknowledgements) HTTP/2 flow control
                // holds it back; our clients never get here, so their streams stay watched.
                if queue_tx.send(req).await.is_err() {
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
                broken.store(true, Ordering::Release);
                let _ = tx.send(Err(status)).await;
                break;
            }
        }
    }
    drop(open);
    // A clean end of the client's side: its last requests are still stored and acknowledged.
    drop(queue_tx);
    let _ = storer.await;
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
        let (tx, rx) = mpsc::channel(64);
        tokio::spawn(insert_stream(
            self.core.clone(),
            request.into_inner(),
            host,
            tx,
        ));
        Ok(Response::new(Box::pin(ReceiverStream::new(rx))))
    }

    async fn sample(
        &self,
        request: Request<pb::SampleRequest>,
    ) -> Result<Response<pb::SampleResponse>, Status> {
        let r = request.into_inner();
        let core = self.core.clone();
        let batch = tokio::task::spawn_blocking(move || {
            core.sample(r.batch_size as usize, timeout_of(r.timeout_ms))
                .map(|cut| cut.to_proto())
        })
        .await
        .map_err(|e| Status::internal(e.to_string()))?
        .map_err(crate::sample_stream::sample_status)?;
        Ok(Response::new(pb::SampleResponse {
            request_id: r.request_id,
            batch: Some(batch),
            error: String::new(),
        }))
    }

    type SampleStreamStream = BoxStream<pb::SampleResponse>;

    /// Served by [`crate::sample_stream::SampleStreamRoute`] (no `pb::Frame` copies); this
    /// prost path answers the same bytes where the route is not in front.
    async fn sample_stream(
        &self,
        request: Request<pb::SampleRequest>,
    ) -> Result<Response<Self::SampleStreamStream>, Status> {
        let replies = crate::sample_stream::spawn(self.core.clone(), request.into_inner())?;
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
        let core = self.core.clone();
        let stats = tokio::task::spawn_blocking(move || core.stats(true))
            .await
            .map_err(|e| Status::internal(e.to_string()))?;
        Ok(Response::new(stats))
    }

    async fn checkpoint(
        &self,
        request: Request<pb::CheckpointRequest>,
    ) -> Result<Response<pb::CheckpointResponse>, Status> {
        let name = request.into_inner().dir;
        let root = self.checkpoint_dir.as_ref().ok_or_else(|| {
            Status::failed_precondition("no --checkpoint-dir configured: checkpoints are off")
        })?;
        let dir = crate::checkpoint::confined_dir(root, &name).map_err(|e| {
            tracing::warn!("refused Checkpoint: {e}");
            Status::invalid_argument(e)
        })?;
        let core = self.core.clone();
        let w = tokio::task::spawn_blocking(move || crate::checkpoint::write(&core, &dir))
            .await
            .map_err(|e| Status::internal(e.to_string()))?
            .map_err(|e| Status::internal(format!("checkpoint failed: {e:#}")))?;
        tracing::info!(
            "checkpoint: {} items, {} frames, {} MB in {:.2} s",
            w.items,
            w.frames,
            w.bytes >> 20,
            w.seconds
        );
        Ok(Response::new(pb::CheckpointResponse {
            path: w.path.display().to_string(),
            items: w.items,
            frames: w.frames,
            bytes: w.bytes,
            seconds: w.seconds,
        }))
    }
}

/// Latest weights; subscribers watch it. Only a policy export with the tensors of the run's
/// policy (fixed by the first one accepted) and a newer version is published.
pub struct WeightsService {
    latest: watch::Sender<Option<Arc<pb::PolicyWeights>>>,
    layout: Mutex<Option<PolicyLayout>>,
    /// Publishes refused as invalid.
    pub refused: Arc<std::sync::atomic::AtomicU64>,
}

impl Default for WeightsService {
    fn default() -> Self {
        Self {
            latest: watch::channel(None).0,
            layout: Mutex::new(None),
            refused: Arc::default(),
        }
    }
}

impl WeightsService {
    /// Why `w` must not reach the actors, if it must not.
    fn refusal(&self, w: &pb::PolicyWeights) -> Option<String> {
        let current = self.latest.borrow().as_ref().map_or(0, |w| w.version);
        if w.version <= current {
            return Some(format!(
                "weights version {} is not newer than the last published, {current}",
                w.version
            ));
        }
        let layout = match PolicyLayout::of_export(&w.safetensors) {
            Ok(l) => l,
            Err(e) => return Some(format!("weights version {}: {e}", w.version)),
        };
        let mut run = self.layout.lock().unwrap_or_else(|p| p.into_inner());
        match run.as_ref().and_then(|r| r.mismatch(&layout)) {
            Some(e) => Some(format!("weights version {}: {e}", w.version)),
            None => {
                run.get_or_insert(layout);
                None
            }
        }
    }
}

#[tonic::async_trait]
impl pb::weights_server::Weights for WeightsService {
    async fn publish(
        &self,
        request: Request<pb::PolicyWeights>,
    ) -> Result<Response<pb::PublishResponse>, Status> {
        let peer = request.remote_addr();
        let w = request.into_inner();
        if let Some(why) = self.refusal(&w) {
            self.refused.fetch_add(1, Ordering::Relaxed);
            tracing::warn!(?peer, "refused Publish: {why}");
            return Err(Status::invalid_argument(why));
        }
        let version = w.version;
        self.latest.send_replace(Some(Arc::new(w)));
        Ok(Response::new(pb::PublishResponse {
            version,
            subscribers: self.latest.receiver_count() as u32,
        }))
    }

    type SubscribeStream = BoxStream<pb::PolicyWeights>;

    async fn subscribe(
        &self,
        request: Request<pb::SubscribeRequest>,
    ) -> Result<Response<Self::SubscribeStream>, Status> {
        let mut after = request.into_inner().after_version;
        let mut rx = self.latest.subscribe();
        let (tx, out) = mpsc::channel(1);
        tokio::spawn(async move {
            loop {
                let current = rx.borrow_and_update().clone();
                if let Some(w) = current {
                    if w.version > after {
                        after = w.version;
                        if tx.send(Ok((*w).clone())).await.is_err() {
                            return;
                        }
                    }
                }
                if rx.changed().await.is_err() {
                    return;
                }
            }
        });
        Ok(Response::new(Box::pin(ReceiverStream::new(out))))
    }
}

/// The in-memory training status: the learner writes it with `Update`, tools `Get` it (and
/// `/metrics` reads it).
#[derive(Default)]
pub struct StatusService {
    status: Arc<Mutex<pb::TrainingStatus>>,
}

#[tonic::async_trait]
impl pb::training_status_service_server::TrainingStatusService for StatusService {
    async fn get(
        &self,
        _: Request<pb::GetStatusRequest>,
    ) -> Result<Response<pb::TrainingStatus>, Status> {
        Ok(Response::new(
            self.status
                .lock()
                .unwrap_or_else(|p| p.into_inner())
                .clone(),
        ))
    }
    async fn update(
        &self,
        request: Request<pb::TrainingStatus>,
    ) -> Result<Response<pb::UpdateStatusResponse>, Status> {
        let mut s = request.into_inner();
        if s.updated_unix_ms == 0 {
            s.updated_unix_ms = types::clock::unix_ms();
        }
        let mut stored = self.status.lock().unwrap_or_else(|p| p.into_inner());
        // Evaluations arrive separately (ReportEvaluation) and survive the learner's updates.
        s.evaluations = std::mem::take(&mut stored.evaluations);
        *stored = s;
        Ok(Response::new(pb::UpdateStatusResponse {}))
    }
    async fn report_evaluation(
        &self,
        request: Request<pb::Evaluation>,
    ) -> Result<Response<pb::UpdateStatusResponse>, Status> {
        let e = request.into_inner();
        if !(e.success_rate.is_finite() && e.mean_reward.is_finite()) || e.episodes == 0 {
            return Err(Status::invalid_argument(
                "evaluation needs episodes > 0 and finite results",
            ));
        }
        let mut stored = self.status.lock().unwrap_or_else(|p| p.into_inner());
        stored
            .evaluations
            .retain(|old| old.at_timesteps != e.at_timesteps);
        stored.evaluations.push(e);
        Ok(Response::new(pb::UpdateStatusResponse {}))
    }
}

/// Access control of the servers: the credentials requests must carry and optional TLS.
#[derive(Clone, Default)]
pub struct Security {
    /// The shared token and each role's (none: every client is accepted, loopback only).
    pub credentials: Vec<Credential>,
    pub rotation_overlap: Duration,
    pub tls: Option<tonic::transport::ServerTlsConfig>,
}

impl Security {
    /// From `[replay.auth]` (and the token environment variables); fails naming the field.
    pub fn load(cfg: &AuthConfig) -> anyhow::Result<Self> {
        Ok(Self {
            credentials: Credential::load_all(cfg)?,
            rotation_overlap: Duration::from_secs(cfg.rotation_overlap_s),
            tls: transport::auth::tls::server_config(cfg)?,
        })
    }
}

const KEEPALIVE: Duration = Duration::from_secs(5);

/// Serves the three services on `listener` until `shutdown` resolves, with the security of
/// `core.config.auth`.
pub async fn serve(
    core: Arc<Core>,
    listener: tokio::net::TcpListener,
    checkpoint_dir: Option<PathBuf>,
    shutdown: impl std::future::Future<Output = ()> + Send + 'static,
) -> anyhow::Result<()> {
    let security = Security::load(&core.config.auth)?;
    transport::auth::check_bind(&listener.local_addr()?, &security.credentials)?;
    let served = router(core, checkpoint_dir, security).await?;
    serve_router(served.router, listener, shutdown).await
}

/// The gRPC server: every service behind the access control.
pub type Router =
    tonic::transport::server::Router<tower_layer::Stack<ServerAuth, tower_layer::Identity>>;

/// The gRPC server and the handles the process keeps.
pub struct Served {
    pub router: Router,
    /// Sets the `grpc.health.v1` status.
    pub health: tonic_health::server::HealthReporter,
    /// The learner's latest training status.
    pub training: Arc<Mutex<pb::TrainingStatus>>,
}

/// The gRPC health service's name of the replay service (`grpc.health.v1`).
pub const HEALTH_SERVICE: &str = "lunar_grasp.v1.Replay";

/// The three services behind the access control ([`ServerAuth`]: each method for its roles)
/// and TLS when configured, the standard health service (`grpc.health.v1`, open: Kubernetes'
/// gRPC probes send no token; SERVING for the server "" and [`HEALTH_SERVICE`]) and server
/// reflection (any credential). Fails on a bad certificate or key, before anything listens.
pub async fn router(
    core: Arc<Core>,
    checkpoint_dir: Option<PathBuf>,
    security: Security,
) -> anyhow::Result<Served> {
    use transport::grpc::{CONNECTION_WINDOW, MAX_FRAME_BYTES, STREAM_WINDOW};
    let max = core.config.max_message_mib << 20;
    if security.credentials.is_empty() {
        tracing::info!("no auth token configured: every client is accepted (loopback only)");
    }
    let files: Vec<_> = security
        .credentials
        .iter()
        .filter_map(|c| Some((c.name(), c.file.clone()?)))
        .collect();
    let auth = ServerAuth::new(security.credentials, core.auth_refusals.clone());
    if !files.is_empty() {
        crate::rotation::watch(auth.clone(), files, security.rotation_overlap, core.clone())?;
    }
    let replay = pb::replay_server::ReplayServer::new(ReplayService {
        core: core.clone(),
        checkpoint_dir,
    })
    .max_decoding_message_size(max)
    .max_encoding_message_size(max);
    let replay = crate::sample_stream::SampleStreamRoute::new(replay, core, max);
    let weights = pb::weights_server::WeightsServer::new(WeightsService::default())
        .max_decoding_message_size(max)
        .max_encoding_message_size(max);
    let status_service = StatusService::default();
    let training = status_service.status.clone();
    let status =
        pb::training_status_service_server::TrainingStatusServiceServer::new(status_service);
    let builder = tonic::transport::Server::builder()
        .initial_stream_window_size(STREAM_WINDOW)
        .initial_connection_window_size(CONNECTION_WINDOW)
        .max_frame_size(MAX_FRAME_BYTES)
        .tcp_nodelay(true)
        // A peer cut off the network (no FIN) is found by ping within ~10 s, ending its streams.
        .http2_keepalive_interval(Some(KEEPALIVE))
        .http2_keepalive_timeout(Some(KEEPALIVE));
    let mut builder = match security.tls {
        Some(tls) => builder
            .tls_config(tls)
            .map_err(|e| anyhow::anyhow!("replay.auth.tls_cert / tls_key: {e}"))?,
        None => builder,
    }
    .layer(auth);
    let (health, health_service) = tonic_health::server::health_reporter();
    health
        .set_service_status(HEALTH_SERVICE, tonic_health::ServingStatus::Serving)
        .await;
    let reflection = tonic_reflection::server::Builder::configure()
        .register_encoded_file_descriptor_set(proto::FILE_DESCRIPTOR_SET)
        .register_encoded_file_descriptor_set(tonic_health::pb::FILE_DESCRIPTOR_SET)
        .build_v1()?;
    let router = builder
        .add_service(health_service)
        .add_service(reflection)
        .add_service(replay)
        .add_service(weights)
        .add_service(status);
    Ok(Served {
        router,
        health,
        training,
    })
}

/// Runs `server` on `listener` until `shutdown` resolves.
pub async fn serve_router(
    server: Router,
    listener: tokio::net::TcpListener,
    shutdown: impl std::future::Future<Output = ()> + Send + 'static,
) -> anyhow::Result<()> {
    tracing::info!("gRPC listening on {}", listener.local_addr()?);
    let incoming = tonic::transport::server::TcpIncoming::from(listener).with_nodelay(Some(true));
    server
        .serve_with_incoming_shutdown(incoming, shutdown)
        .await?;
    Ok(())
}
