//! `actor serve-policy`: a trained policy as a gRPC service (`lunar_grasp.v1.Policy`) for a
//! robot controller — its RGB-D frame, camera and joint state in, the simulator actor's action
//! out ([`engine`]) — behind the access control of the other services (the `robot` role), with
//! health, reflection and Prometheus metrics.

pub mod bench;
pub mod engine;
pub mod sensor;

use std::net::SocketAddr;
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Instant;

use anyhow::Result;
use prometheus_client::encoding::EncodeLabelSet;
use prometheus_client::metrics::counter::Counter;
use prometheus_client::metrics::family::Family;
use prometheus_client::metrics::gauge::Gauge;
use prometheus_client::metrics::histogram::Histogram;
use prometheus_client::registry::Registry;
use proto::v1 as pb;
use tonic::{Request, Response, Status};
use transport::auth::server::Refusals;
use transport::grpc::server::{base_router, serve_router, Security};
use types::config::train::TrainConfig;

use engine::{PolicyEngine, Refusal, SessionLimits};

/// The health service name of the policy server (`grpc.health.v1`).
pub const HEALTH_SERVICE: &str = pb::policy_server::SERVICE_NAME;
/// The largest request accepted: an 8 MP f32 depth image with f32 colour, and room.
pub const MAX_REQUEST_BYTES: usize = 16 * sensor::MAX_PIXELS + (1 << 20);

/// What `actor serve-policy` was asked for.
pub struct ServeOptions {
    pub checkpoint: PathBuf,
    pub listen: SocketAddr,
    /// Prometheus `/metrics` (none: no metrics port).
    pub metrics_listen: Option<SocketAddr>,
    pub limits: SessionLimits,
}

#[derive(Clone, Debug, Hash, PartialEq, Eq, EncodeLabelSet)]
struct ReasonLabel {
    reason: String,
}

#[derive(Clone, Debug, Hash, PartialEq, Eq, EncodeLabelSet)]
struct StageLabel {
    stage: String,
}

/// The server's metrics (`lunar_grasp_policy_*`).
struct Metrics {
    registry: Registry,
    acts: Counter,
    refused: Family<ReasonLabel, Counter>,
    latency: Histogram,
    stage_seconds: Family<StageLabel, Counter<f64, std::sync::atomic::AtomicU64>>,
    sessions: Gauge,
    sessions_evicted: Gauge,
}

impl Metrics {
    fn new() -> Self {
        let mut registry = Registry::with_prefix("lunar_grasp_policy");
        let acts = Counter::default();
        let refused = Family::<ReasonLabel, Counter>::default();
        // 0.5 ms .. ~1 s.
        let latency = Histogram::new(prometheus_client::metrics::histogram::exponential_buckets(
            0.0005, 2.0, 12,
        ));
        let stage_seconds = Family::default();
        let sessions = Gauge::default();
        let sessions_evicted = Gauge::default();
        registry.register("acts", "Act calls answered with an action.", acts.clone());
        registry.register("refused", "Act calls refused, by reason.", refused.clone());
        registry.register(
            "act_seconds",
            "Server time of an answered Act.",
            latency.clone(),
        );
        registry.register(
            "stage_seconds",
            "Server time spent in each stage of the answered Acts.",
            stage_seconds.clone(),
        );
        registry.register("sessions", "Sessions holding a frame.", sessions.clone());
        registry.register(
            "sessions_evicted",
            "Sessions forgotten to keep --max-sessions (total).",
            sessions_evicted.clone(),
        );
        Self {
            registry,
            acts,
            refused,
            latency,
            stage_seconds,
            sessions,
            sessions_evicted,
        }
    }

    fn answered(&self, t: &pb::StageTimings) {
        self.acts.inc();
        self.latency.observe(t.total_ms * 1e-3);
        for (stage, ms) in [
            ("decode", t.decode_ms),
            ("resample", t.resample_ms),
            ("cloud", t.cloud_ms),
            ("normals", t.normals_ms),
            ("octree", t.octree_ms),
            ("points", t.points_ms),
            ("perception", t.perception_ms),
            ("policy", t.policy_ms),
        ] {
            self.stage_seconds
                .get_or_create(&StageLabel {
                    stage: stage.into(),
                })
                .inc_by(ms * 1e-3);
        }
    }
}

/// The gRPC service: one engine, one `Act` at a time (the policy runs on one core).
pub struct PolicyService {
    engine: Arc<Mutex<PolicyEngine>>,
    metrics: Arc<Metrics>,
}

impl PolicyService {
    fn refuse(&self, r: Refusal) -> Status {
        self.metrics
            .refused
            .get_or_create(&ReasonLabel {
                reason: r.reason().into(),
            })
            .inc();
        tracing::warn!(reason = r.reason(), "Act refused: {r}");
        match r {
            Refusal::BadField(_) => Status::invalid_argument(r.to_string()),
            Refusal::NoPoints { .. } => Status::failed_precondition(r.to_string()),
            Refusal::Inference(_) => Status::internal(r.to_string()),
        }
    }

    async fn with_engine<T: Send + 'static>(
        &self,
        f: impl FnOnce(&mut PolicyEngine) -> T + Send + 'static,
    ) -> Result<T, Status> {
        let engine = self.engine.clone();
        tokio::task::spawn_blocking(move || {
            let mut e = engine.lock().unwrap_or_else(|p| p.into_inner());
            f(&mut e)
        })
        .await
        .map_err(|e| Status::internal(format!("policy worker: {e}")))
    }
}

#[tonic::async_trait]
impl pb::policy_server::Policy for PolicyService {
    async fn act(&self, req: Request<pb::ActRequest>) -> Result<Response<pb::ActReply>, Status> {
        let req = req.into_inner();
        let now = Instant::now();
        let (result, sessions, evicted) = self
            .with_engine(move |e| {
                let r = e.act(&req, now);
                (r, e.sessions(), e.sessions_evicted)
            })
            .await?;
        self.metrics.sessions.set(sessions as i64);
        self.metrics.sessions_evicted.set(evicted as i64);
        match result {
            Ok(reply) => {
                if let Some(t) = &reply.timings {
                    self.metrics.answered(t);
                }
                Ok(Response::new(reply))
            }
            Err(r) => Err(self.refuse(r)),
        }
    }

    async fn reset(
        &self,
        req: Request<pb::ResetRequest>,
    ) -> Result<Response<pb::ResetReply>, Status> {
        let id = req.into_inner().session_id;
        match self.with_engine(move |e| e.reset(&id)).await? {
            Ok(existed) => Ok(Response::new(pb::ResetReply { existed })),
            Err(r) => Err(self.refuse(r)),
        }
    }

    async fn describe(
        &self,
        _: Request<pb::DescribeRequest>,
    ) -> Result<Response<pb::PolicyDescription>, Status> {
        Ok(Response::new(self.with_engine(|e| e.describe()).await?))
    }
}

/// Serves the policy until SIGINT or SIGTERM. Fails at start for a config or checkpoint the
/// server cannot serve, a bad token or certificate, or a non-loopback address without a token.
pub fn serve(cfg: &TrainConfig, opts: ServeOptions) -> Result<()> {
    // The policy's forward pass on one core; tonic's I/O on the runtime's.
    tch::set_num_threads(1);
    let engine = PolicyEngine::new(cfg, &opts.checkpoint, opts.limits)?;
    let security = Security::load(&cfg.replay.auth)?;
    transport::auth::check_bind(&opts.listen, &security.credentials)?;
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()?;
    runtime.block_on(async move {
        let listener = tokio::net::TcpListener::bind(opts.listen).await?;
        let metrics = match opts.metrics_listen {
            Some(addr) => Some(tokio::net::TcpListener::bind(addr).await?),
            None => None,
        };
        let shutdown = async {
            let mut term =
                tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate())
                    .expect("SIGTERM handler");
            tokio::select! {
                _ = tokio::signal::ctrl_c() => {}
                _ = term.recv() => {}
            }
            tracing::info!("stopping the policy server");
        };
        serve_on(engine, security, listener, metrics, shutdown).await
    })
}

/// Serves `engine` on `listener` (and `/metrics` on `metrics`) until `shutdown` resolves.
pub async fn serve_on(
    engine: PolicyEngine,
    security: Security,
    listener: tokio::net::TcpListener,
    metrics_listener: Option<tokio::net::TcpListener>,
    shutdown: impl std::future::Future<Output = ()> + Send + 'static,
) -> Result<()> {
    let stop = Arc::new(AtomicBool::new(false));
    let (router, health) = {
        let stop = stop.clone();
        base_router(
            security,
            Arc::new(Refusals::default()),
            HEALTH_SERVICE,
            move || stop.load(Ordering::Relaxed),
        )
        .await?
    };
    let metrics = Arc::new(Metrics::new());
    let service = pb::policy_server::PolicyServer::new(PolicyService {
        engine: Arc::new(Mutex::new(engine)),
        metrics: metrics.clone(),
    })
    .max_decoding_message_size(MAX_REQUEST_BYTES);
    if let Some(listener) = metrics_listener {
        tokio::spawn(serve_metrics(listener, metrics));
    }
    let shutdown = async move {
        shutdown.await;
        stop.store(true, Ordering::Relaxed);
        health.stopping().await;
    };
    serve_router(router.add_service(service), listener, shutdown).await
}

async fn serve_metrics(listener: tokio::net::TcpListener, metrics: Arc<Metrics>) {
    use axum::http::header;
    let addr = listener.local_addr().ok();
    tracing::info!("metrics on http://{addr:?}/metrics");
    let app = axum::Router::new().route(
        "/metrics",
        axum::routing::get(move || {
            let metrics = metrics.clone();
            async move {
                let mut text = String::new();
                // Writing into a String cannot fail.
                let _ = prometheus_client::encoding::text::encode(&mut text, &metrics.registry);
                (
                    [(
                        header::CONTENT_TYPE,
                        "application/openmetrics-text; version=1.0.0; charset=utf-8",
                    )],
                    text,
                )
            }
        }),
    );
    if let Err(e) = axum::serve(listener, app).await {
        tracing::warn!("metrics server: {e}");
    }
}
