//! `replay serve`: configuration, start-up restore, the transports, graceful shutdown with
//! a final checkpoint on SIGTERM / Ctrl-C.

use std::path::PathBuf;
use std::sync::Arc;
use std::time::Duration;

use anyhow::{Context, Result};
use types::config::replay::{ReplayConfig, TransportKind};
use types::config::{ConfigError, Validate};

use transport::shm::RunSecret;

use crate::core::Core;

/// Reads `[replay]` from a run's TOML file (or the whole file when it has no such table).
pub fn load_config(path: Option<&std::path::Path>) -> Result<ReplayConfig> {
    let Some(path) = path else {
        return Ok(ReplayConfig::default());
    };
    let text = std::fs::read_to_string(path).with_context(|| format!("read {}", path.display()))?;
    let table: toml::Table =
        toml::from_str(&text).map_err(|e| ConfigError::Parse(e.to_string()))?;
    // A run config (with [learner] etc.): its [replay] table with the values derived from
    // the learner's (capacity, rate limiter), as every process of the run sees them.
    if table.contains_key("learner") || table.contains_key("run") || table.contains_key("env") {
        return Ok(types::config::train::TrainConfig::parse(&text)?.replay);
    }
    let section = match table.get("replay") {
        Some(toml::Value::Table(t)) => t.clone(),
        _ => table,
    };
    let c: ReplayConfig = section
        .try_into()
        .map_err(|e: toml::de::Error| ConfigError::Parse(e.to_string()))?;
    Ok(c)
}

/// A running service (in this process): the core, its threads and the gRPC server task.
pub struct Running {
    pub core: Arc<Core>,
    pub checkpoint_dir: Option<PathBuf>,
    rt: tokio::runtime::Runtime,
    /// The `grpc.health.v1` status: NOT_SERVING from the start of the shutdown.
    health: transport::grpc::server::Health,
    grpc: Option<tokio::task::JoinHandle<Result<()>>>,
    stop_grpc: Option<tokio::sync::oneshot::Sender<()>>,
    threads: Vec<std::thread::JoinHandle<()>>,
}

pub fn start(config: ReplayConfig, checkpoint_dir: Option<PathBuf>) -> Result<Running> {
    start_with_secret(config, checkpoint_dir, None)
}

/// [`start`] with the run's shared-memory secret given (else, on iceoryx2, the environment's:
/// [`RunSecret::required`]).
pub fn start_with_secret(
    config: ReplayConfig,
    checkpoint_dir: Option<PathBuf>,
    secret: Option<RunSecret>,
) -> Result<Running> {
    config.validate("replay")?;
    let addr: std::net::SocketAddr = config.listen.parse().context("listen address")?;
    // Access control first: a bad token file, certificate or open bind fails start-up.
    let security = transport::grpc::server::Security::load(&config.auth)?;
    transport::auth::check_bind(&addr, &security.credentials)?;
    let shm = matches!(
        config.transport,
        TransportKind::Iceoryx2 | TransportKind::Both
    );
    let secret = match (shm, secret) {
        (false, _) => None,
        (true, Some(s)) => Some(s),
        (true, None) => Some(RunSecret::required()?),
    };
    let core = Core::new(config.clone());
    if let Some(dir) = &checkpoint_dir {
        match crate::checkpoint::restore(&core, dir)? {
            Some((n, s)) => tracing::info!(
                "restored {n} transitions from {} in {s:.2} s",
                dir.display()
            ),
            None => tracing::info!("no checkpoint in {}: starting empty", dir.display()),
        }
    }
    let backend = crate::backend::Backend::new(core.clone(), checkpoint_dir.clone());
    let mut threads = Vec::new();
    if config.prefetch_depth > 0 {
        threads.push(core.spawn_prefetcher());
    }
    if let Some(secret) = secret {
        threads.extend(transport::shm::server::spawn(backend.clone(), secret)?);
    }
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .thread_name("grpc")
        .build()?;
    let (stop_tx, stop_rx) = tokio::sync::oneshot::channel::<()>();
    // Bind first so a port clash fails start-up instead of a background task.
    let listener = rt
        .block_on(tokio::net::TcpListener::bind(addr))
        .with_context(|| format!("bind {addr}"))?;
    tracing::info!(
        credentials = ?security.credentials.iter().map(|c| c.name()).collect::<Vec<_>>(),
        tls = security.tls.is_some(),
        "access control"
    );
    let served = rt.block_on(transport::grpc::server::router(backend, security))?;
    if !config.metrics_listen.is_empty() {
        let addr = &config.metrics_listen;
        let metrics = rt
            .block_on(tokio::net::TcpListener::bind(addr.as_str()))
            .with_context(|| format!("bind replay.metrics_listen {addr}"))?;
        let sources = crate::metrics::Sources {
            core: core.clone(),
            training: served.training.clone(),
            counters: served.counters.clone(),
        };
        rt.spawn(async move {
            if let Err(e) = crate::metrics::serve(metrics, sources).await {
                tracing::error!("metrics endpoint: {e:#}");
            }
        });
    }
    let health = served.health;
    let grpc = rt.spawn(transport::grpc::server::serve_router(
        served.router,
        listener,
        async {
            let _ = stop_rx.await;
        },
    ));
    if let Some(dir) = &checkpoint_dir {
        if config.checkpoint_every_s > 0 {
            threads.push(crate::periodic::spawn(
                core.clone(),
                dir.clone(),
                Duration::from_secs(config.checkpoint_every_s),
            )?);
        }
    }
    Ok(Running {
        core,
        checkpoint_dir,
        rt,
        health,
        grpc: Some(grpc),
        stop_grpc: Some(stop_tx),
        threads,
    })
}

impl Running {
    /// Blocks until SIGTERM or Ctrl-C.
    pub fn wait_for_signal(&self) -> Result<()> {
        self.rt.block_on(async {
            let mut term =
                tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate())?;
            tokio::select! {
                _ = term.recv() => tracing::info!("SIGTERM: shutting down"),
                _ = tokio::signal::ctrl_c() => tracing::info!("interrupt: shutting down"),
            }
            Ok::<_, anyhow::Error>(())
        })
    }

    /// Stops the transports, then writes the final checkpoint (when configured).
    pub fn shutdown(mut self) -> Result<()> {
        self.rt.block_on(self.health.stopping());
        self.core.shutdown();
        if let Some(tx) = self.stop_grpc.take() {
            let _ = tx.send(());
        }
        if let Some(h) = self.grpc.take() {
            // Open client streams may hold a graceful shutdown: give them a moment only.
            let _ = self
                .rt
                .block_on(async { tokio::time::timeout(Duration::from_secs(2), h).await });
        }
        for t in self.threads.drain(..) {
            let _ = t.join();
        }
        if let Some(dir) = &self.checkpoint_dir {
            let w = crate::checkpoint::write(&self.core, dir)?;
            tracing::info!(
                "final checkpoint: {} items, {} frames in {:.2} s at {}",
                w.items,
                w.frames,
                w.seconds,
                w.path.display()
            );
        }
        self.rt.shutdown_timeout(Duration::from_secs(1));
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use std::sync::atomic::{AtomicBool, Ordering};
    use std::time::Instant;

    use transport::grpc::GrpcBatchSource;
    use transport::shm::{ShmBatchSource, ShmOptions};
    use transport::{BatchSource, Stopped};

    use super::*;

    /// A service that never has enough transitions to sample from: `sample` waits.
    /// The service and the run secret its iceoryx2 end uses.
    fn empty_service(transport: TransportKind) -> (Running, ReplayConfig, RunSecret) {
        let config = empty_service_config(transport);
        let secret = RunSecret::generate().unwrap();
        let running = start_with_secret(config.clone(), None, Some(secret.clone())).unwrap();
        (running, config, secret)
    }

    fn empty_service_config(transport: TransportKind) -> ReplayConfig {
        let port = std::net::TcpListener::bind("127.0.0.1:0")
            .and_then(|l| l.local_addr())
            .map(|a| a.port())
            .unwrap();
        ReplayConfig {
            min_size_to_sample: 1_000,
            listen: format!("127.0.0.1:{port}"),
            endpoint: format!("http://127.0.0.1:{port}"),
            transport,
            run_id: format!("stop-test-{}-{port}", std::process::id()),
            ..Default::default()
        }
    }

    /// `sample` returns [`Stopped`] soon after the flag is set, though no batch ever comes.
    fn gives_up_on_stop(mut source: Box<dyn BatchSource>) {
        let stop = Arc::new(AtomicBool::new(false));
        source.set_stop(stop.clone());
        let (tx, rx) = std::sync::mpsc::channel();
        std::thread::spawn(move || {
            let result = source.sample(8).map(|b| b.len());
            let _ = tx.send((result, Instant::now()));
        });
        std::thread::sleep(Duration::from_millis(300));
        let set_at = Instant::now();
        stop.store(true, Ordering::Relaxed);
        let (result, returned_at) = rx
            .recv_timeout(Duration::from_secs(5))
            .expect("sample still waiting 5 s after the stop flag was set");
        let err = result.expect_err("no batch can be sampled");
        assert!(err.is::<Stopped>(), "{err:#}");
        assert!(returned_at >= set_at, "returned before the flag was set");
        assert!(
            returned_at - set_at < Duration::from_secs(1),
            "{:?}",
            returned_at - set_at
        );
    }

    /// Both gRPC ends of `SampleStream` agree with prost: the route's replies decode with the
    /// generated client, and the learner's source decodes them into the stored transitions.
    #[test]
    fn sample_stream_batches_are_the_stored_transitions_for_every_client() {
        use types::synthetic::SyntheticActor;
        use types::wire::{decode_batch, TransitionEncoder};
        let (running, config, _) = empty_service(TransportKind::Grpc);
        let mut actor = SyntheticActor::new(0, 3, 120, 50);
        let mut enc = TransitionEncoder::new();
        let mut stored = std::collections::HashMap::new();
        for seq in 0..config.min_size_to_sample {
            let t = actor.next_transition();
            let req = proto::v1::InsertRequest {
                seq,
                transitions: vec![enc.encode(&t)],
            };
            assert!(running
                .core
                .insert(&req, transport::backend::Wait::Never, "")
                .rejections
                .is_empty());
            stored.insert((t.episode_id, t.step), t);
        }
        let check = |batch: &[types::obs::Transition]| {
            assert_eq!(batch.len(), 8);
            for t in batch {
                assert_eq!(Some(t), stored.get(&(t.episode_id, t.step)));
            }
        };
        let rt = tokio::runtime::Runtime::new().unwrap();
        let prost_batch = rt.block_on(async {
            let mut client =
                proto::v1::replay_client::ReplayClient::connect(config.endpoint.clone())
                    .await
                    .unwrap()
                    .max_decoding_message_size(64 << 20);
            let req = proto::v1::SampleRequest {
                batch_size: 8,
                credits: 1,
                ..Default::default()
            };
            let mut stream = client
                .sample_stream(tokio_stream::once(req))
                .await
                .unwrap()
                .into_inner();
            let reply = stream.message().await.unwrap().unwrap();
            assert!(reply.batch.as_ref().unwrap().rate_limiter.is_some());
            decode_batch(&reply.batch.unwrap()).unwrap()
        });
        check(&prost_batch);
        let mut source = GrpcBatchSource::connect(&config.endpoint).unwrap();
        for _ in 0..3 {
            check(&source.sample(8).unwrap());
        }
        drop(source);
        running.shutdown().unwrap();
    }

    /// `Checkpoint(dir)` over gRPC writes below the checkpoint root only.
    #[test]
    fn checkpoints_named_by_clients_stay_in_the_checkpoint_root() {
        use transport::grpc::GrpcReplayAdmin;
        let root = std::env::temp_dir().join(format!("lg_ckpt_root_{}", std::process::id()));
        let outside = std::env::temp_dir().join(format!("lg_ckpt_out_{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&root);
        let _ = std::fs::remove_dir_all(&outside);
        let config = empty_service_config(TransportKind::Grpc);
        let running = start(config.clone(), Some(root.clone())).unwrap();
        let mut admin = GrpcReplayAdmin::connect(&config.endpoint).unwrap();
        let escape = format!("../{}", outside.file_name().unwrap().to_string_lossy());
        for name in [outside.to_string_lossy().to_string(), escape] {
            let e = admin.checkpoint(&name).expect_err(&name);
            let status = e.downcast_ref::<tonic::Status>().expect("a gRPC status");
            assert_eq!(
                status.code(),
                tonic::Code::InvalidArgument,
                "{name}: {status}"
            );
            assert!(!outside.exists(), "{name} created {}", outside.display());
        }
        let w = admin.checkpoint("named").unwrap();
        assert!(
            std::path::Path::new(&w.path).starts_with(root.join("named")),
            "{}",
            w.path
        );
        assert!(admin
            .checkpoint("")
            .unwrap()
            .path
            .starts_with(&*root.to_string_lossy()));
        running.shutdown().unwrap();
        std::fs::remove_dir_all(&root).unwrap();
    }

    /// Server reflection answers both versions (grpcurl asks v1, Python's grpcio-reflection
    /// v1alpha) to any credential, here the actor's; health answers without a token.
    #[test]
    fn reflection_answers_v1_and_v1alpha_to_any_credential_and_health_to_anyone() {
        use tonic_reflection::pb::{v1, v1alpha};
        use transport::auth::{ClientOptions, Token};
        const ACTOR: &str = "reflection-actor-0123456789abcdef";
        let file = std::env::temp_dir().join(format!("lg_reflection_{}", std::process::id()));
        std::fs::write(&file, format!("{ACTOR}\n")).unwrap();
        let mut config = empty_service_config(TransportKind::Grpc);
        config.auth.roles.actor = Some(file.clone());
        let running = start(config.clone(), None).unwrap();
        let opts = ClientOptions::with_token(Token::new(ACTOR).unwrap());
        tokio::runtime::Runtime::new().unwrap().block_on(async {
            let channel = transport::grpc::auth_channel(&config.endpoint, &opts).unwrap();
            let list = String::new();
            let request = v1::ServerReflectionRequest {
                host: String::new(),
                message_request: Some(v1::server_reflection_request::MessageRequest::ListServices(list.clone())),
            };
            let reply = v1::server_reflection_client::ServerReflectionClient::new(channel.clone())
                .server_reflection_info(tokio_stream::iter([request]))
                .await
                .expect("v1 reflection")
                .into_inner()
                .message()
                .await
                .unwrap()
                .unwrap();
            let Some(v1::server_reflection_response::MessageResponse::ListServicesResponse(l)) =
                reply.message_response
            else {
                panic!("v1: no service list");
            };
            assert!(l.service.iter().any(|s| s.name == "lunar_grasp.v1.Replay"), "{l:?}");
            let request = v1alpha::ServerReflectionRequest {
                host: String::new(),
                message_request: Some(v1alpha::server_reflection_request::MessageRequest::ListServices(list)),
            };
            let reply = v1alpha::server_reflection_client::ServerReflectionClient::new(channel)
                .server_reflection_info(tokio_stream::iter([request]))
                .await
                .expect("v1alpha reflection")
                .into_inner()
                .message()
                .await
                .unwrap()
                .unwrap();
            let Some(v1alpha::server_reflection_response::MessageResponse::ListServicesResponse(l)) =
                reply.message_response
            else {
                panic!("v1alpha: no service list");
            };
            assert!(l.service.iter().any(|s| s.name == "lunar_grasp.v1.Weights"), "{l:?}");
            let mut health = tonic_health::pb::health_client::HealthClient::new(
                transport::grpc::channel(&config.endpoint).unwrap(),
            );
            let status = health
                .check(tonic_health::pb::HealthCheckRequest {
                    service: String::new(),
                })
                .await
                .expect("health without a token")
                .into_inner()
                .status();
            assert_eq!(status, tonic_health::pb::health_check_response::ServingStatus::Serving);
        });
        running.shutdown().unwrap();
        let _ = std::fs::remove_file(file);
    }

    /// `/metrics` has no token: an address beyond loopback fails at start, naming the field.
    #[test]
    fn metrics_beyond_loopback_need_the_explicit_allowance() {
        let config = ReplayConfig {
            metrics_listen: "0.0.0.0:0".into(),
            ..empty_service_config(TransportKind::Grpc)
        };
        let e = format!("{:#}", start(config.clone(), None).err().expect("started"));
        assert!(e.contains("replay.metrics_allow_remote"), "{e}");
        let allowed = start(
            ReplayConfig {
                metrics_allow_remote: true,
                ..config
            },
            None,
        )
        .unwrap();
        allowed.shutdown().unwrap();
    }

    #[test]
    fn a_waiting_grpc_sample_gives_up_on_the_stop_flag() {
        let (running, config, _) = empty_service(TransportKind::Grpc);
        gives_up_on_stop(Box::new(
            GrpcBatchSource::connect(&config.endpoint).unwrap(),
        ));
        running.shutdown().unwrap();
    }

    /// An actor's gRPC `send` held back by the rate limiter (no learner samples, so inserts
    /// stop being acknowledged and the window fills) returns [`Stopped`] soon after the flag
    /// is set, instead of blocking until the actor is killed.
    #[test]
    fn a_grpc_send_held_by_the_rate_limiter_gives_up_on_the_stop_flag() {
        use transport::grpc::GrpcTransitionSink;
        use transport::TransitionSink;
        use types::synthetic::SyntheticActor;
        let config = ReplayConfig {
            min_size_to_sample: 10,
            samples_per_insert: 1.0,
            error_buffer: 5.0,
            ..empty_service_config(TransportKind::Grpc)
        };
        let running = start(config.clone(), None).unwrap();
        let mut sink = GrpcTransitionSink::connect(&config.endpoint).unwrap();
        let stop = Arc::new(AtomicBool::new(false));
        sink.set_stop(stop.clone());
        let (tx, rx) = std::sync::mpsc::channel();
        std::thread::spawn(move || {
            let mut actor = SyntheticActor::new(1, 2, 4, 10);
            let mut sent = 0u64;
            let err = loop {
                match sink.send(&actor.next_transition()) {
                    Ok(_) => sent += 1,
                    Err(e) => break e,
                }
            };
            let _ = tx.send((sent, err, Instant::now()));
        });
        std::thread::sleep(Duration::from_millis(1500));
        let set_at = Instant::now();
        stop.store(true, Ordering::Relaxed);
        let (sent, err, returned_at) = rx
            .recv_timeout(Duration::from_secs(5))
            .expect("send still blocked 5 s after the stop flag was set");
        assert!(err.is::<Stopped>(), "{err:#}");
        assert!(
            returned_at >= set_at,
            "gave up before the flag was set ({sent} sent)"
        );
        assert!(
            returned_at - set_at < Duration::from_secs(1),
            "{:?}",
            returned_at - set_at
        );
        assert!(running.core.size() < 100, "the limiter held inserts back");
        running.shutdown().unwrap();
    }

    #[test]
    fn a_waiting_iceoryx2_sample_gives_up_on_the_stop_flag() {
        let (running, config, secret) = empty_service(TransportKind::Iceoryx2);
        let opts = ShmOptions::new(&config.run_id, config.max_actors, secret);
        gives_up_on_stop(Box::new(ShmBatchSource::connect(&opts, 2).unwrap()));
        running.shutdown().unwrap();
    }
}
