//! The replay process's gRPC server: the replay service ([`replay`]: insert stream, sampling,
//! stats, checkpoints; its bulk `SampleStream` through [`sample_stream`]), the weights service
//! ([`weights`]) and the training status ([`status`]), behind the access control, with the
//! standard health and reflection services.

use std::sync::atomic::AtomicU64;
use std::sync::{Arc, Mutex};
use std::time::Duration;

use proto::v1 as pb;
use types::config::auth::AuthConfig;
use types::config::replay::ReplayConfig;

use crate::auth::server::Refusals;
use crate::auth::{Credential, ServerAuth};
use crate::backend::ReplayBackend;

pub mod replay;
pub mod sample_stream;
pub mod status;
pub mod weights;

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
            tls: crate::auth::tls::server_config(cfg)?,
        })
    }
}

const KEEPALIVE: Duration = Duration::from_secs(5);

/// Serves the three services on `listener` until `shutdown` resolves, with the security of
/// the backend's `auth`.
pub async fn serve(
    backend: Arc<dyn ReplayBackend>,
    listener: tokio::net::TcpListener,
    shutdown: impl std::future::Future<Output = ()> + Send + 'static,
) -> anyhow::Result<()> {
    let security = Security::load(&backend.config().auth)?;
    crate::auth::check_bind(&listener.local_addr()?, &security.credentials)?;
    let served = router(backend, security).await?;
    serve_router(served.router, listener, shutdown).await
}

/// The gRPC server: every service behind the access control.
pub type Router =
    tonic::transport::server::Router<tower_layer::Stack<ServerAuth, tower_layer::Identity>>;

/// The gRPC server and the handles the process keeps.
pub struct Served {
    pub router: Router,
    /// The `grpc.health.v1` status.
    pub health: Health,
    /// The learner's latest training status.
    pub training: Arc<Mutex<pb::TrainingStatus>>,
    /// What the weights and status services refused or dropped.
    pub counters: Arc<Counters>,
}

/// What the weights and status services refused or dropped since start (`/metrics`).
#[derive(Debug, Default)]
pub struct Counters {
    /// `Weights.Publish` calls refused, whatever the reason.
    pub weights_refused: AtomicU64,
    /// Of those, versions more than `replay.max_version_gap` above the last published.
    pub weights_version_gap: AtomicU64,
    /// The oldest evaluations dropped to keep `replay.max_evaluations`.
    pub evaluations_dropped: AtomicU64,
}

/// The server's `grpc.health.v1` status: SERVING from the start, for the server and its
/// named service.
pub struct Health(tonic_health::server::HealthReporter, &'static str);

impl Health {
    /// NOT_SERVING for the server and its service: probes see a stopping service.
    pub async fn stopping(&self) {
        for service in ["", self.1] {
            self.0
                .set_service_status(service, tonic_health::ServingStatus::NotServing)
                .await;
        }
    }
}

/// The most bytes one open insert stream makes the service hold: HTTP/2's receive window, the
/// message being decoded, its queue of received requests and the request being stored.
pub fn insert_stream_bound(config: &ReplayConfig) -> u64 {
    let message = config.insert_message_bytes() as u64;
    super::STREAM_WINDOW as u64 + 2 * message + ((config.max_stream_queue_mib as u64) << 20)
}

/// The most bytes the table and the insert streams may hold together, whatever clients send:
/// `replay.max_bytes` and `max_insert_streams` × [`insert_stream_bound`]. Beside it the process
/// holds its base (code, threads, the learner's prefetched batches and sample streams).
pub fn memory_bound(config: &ReplayConfig) -> u64 {
    config.max_bytes + config.max_insert_streams as u64 * insert_stream_bound(config)
}

/// The gRPC health service's name of the replay service (`grpc.health.v1`).
pub const HEALTH_SERVICE: &str = "lunar_grasp.v1.Replay";

/// The three services behind the access control ([`ServerAuth`]: each method for its roles)
/// and TLS when configured, the standard health service (`grpc.health.v1`, open: Kubernetes'
/// gRPC probes send no token; SERVING for the server "" and [`HEALTH_SERVICE`]) and server
/// reflection, v1 and v1alpha (any credential). Fails on a bad certificate or key, before
/// anything listens.
pub async fn router(backend: Arc<dyn ReplayBackend>, security: Security) -> anyhow::Result<Served> {
    let config = backend.config();
    let max = config.max_message_mib << 20;
    let counters = Arc::new(Counters::default());
    let weights = weights::WeightsService::new(config.max_version_gap, counters.clone());
    let status_service = status::StatusService::new(config.max_evaluations, counters.clone());
    let watched = backend.clone();
    let (router, health) = base_router(
        security,
        backend.auth_refusals(),
        HEALTH_SERVICE,
        move || watched.is_shutdown(),
    )
    .await?;
    // What clients send the Replay service are insert requests (and small ones): a larger
    // message ends its stream before it is buffered (OUT_OF_RANGE, counted).
    let replay = pb::replay_server::ReplayServer::new(replay::ReplayService {
        backend: backend.clone(),
        insert_streams: Arc::default(),
    })
    .max_decoding_message_size(config.insert_message_bytes())
    .max_encoding_message_size(max);
    let replay = sample_stream::SampleStreamRoute::new(replay, backend, max);
    let weights = pb::weights_server::WeightsServer::new(weights)
        .max_decoding_message_size(max)
        .max_encoding_message_size(max);
    let training = status_service.status();
    let status =
        pb::training_status_service_server::TrainingStatusServiceServer::new(status_service);
    let router = router
        .add_service(replay)
        .add_service(weights)
        .add_service(status);
    Ok(Served {
        router,
        health,
        training,
        counters,
    })
}

/// A server with this project's HTTP/2 settings, TLS when configured and the access control
/// ([`ServerAuth`], token files watched for rotation until `stopped`), serving the standard
/// health service (`grpc.health.v1`, open: Kubernetes' gRPC probes send no token; SERVING for
/// the server "" and `health_service`) and server reflection, v1 and v1alpha (any credential):
/// the services of a process are added to it. Fails on a bad certificate or key.
pub async fn base_router(
    security: Security,
    refusals: Arc<Refusals>,
    health_service: &'static str,
    stopped: impl Fn() -> bool + Send + 'static,
) -> anyhow::Result<(Router, Health)> {
    use super::{CONNECTION_WINDOW, MAX_FRAME_BYTES, STREAM_WINDOW};
    if security.credentials.is_empty() {
        tracing::info!("no auth token configured: every client is accepted (loopback only)");
    }
    let files: Vec<_> = security
        .credentials
        .iter()
        .filter_map(|c| Some((c.name(), c.file.clone()?)))
        .collect();
    let auth = ServerAuth::new(security.credentials, refusals);
    if !files.is_empty() {
        crate::auth::rotation::watch(auth.clone(), files, security.rotation_overlap, stopped)?;
    }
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
    let (health, health_reporter) = tonic_health::server::health_reporter();
    health
        .set_service_status(health_service, tonic_health::ServingStatus::Serving)
        .await;
    // Both versions: grpcurl asks v1, Python's grpcio-reflection v1alpha.
    let reflection = || {
        tonic_reflection::server::Builder::configure()
            .register_encoded_file_descriptor_set(proto::FILE_DESCRIPTOR_SET)
            .register_encoded_file_descriptor_set(tonic_health::pb::FILE_DESCRIPTOR_SET)
    };
    let router = builder
        .add_service(health_reporter)
        .add_service(reflection().build_v1()?)
        .add_service(reflection().build_v1alpha()?);
    Ok((router, Health(health, health_service)))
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
