//! `replay serve`: configuration, start-up restore, the transports, graceful shutdown with
//! a final checkpoint on SIGTERM / Ctrl-C.

use std::path::PathBuf;
use std::sync::Arc;
use std::time::Duration;

use anyhow::{Context, Result};
use common::config::replay::{ReplayConfig, TransportKind};
use common::config::{ConfigError, Validate};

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
        return Ok(common::config::train::TrainConfig::parse(&text)?.replay);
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
    health: tonic_health::server::HealthReporter,
    grpc: Option<tokio::task::JoinHandle<Result<()>>>,
    stop_grpc: Option<tokio::sync::oneshot::Sender<()>>,
    threads: Vec<std::thread::JoinHandle<()>>,
}

pub fn start(config: ReplayConfig, checkpoint_dir: Option<PathBuf>) -> Result<Running> {
    config.validate("replay")?;
    let addr: std::net::SocketAddr = config.listen.parse().context("listen address")?;
    // Access control first: a bad token file, certificate or open bind fails start-up.
    let security = crate::grpc::Security::load(&config.auth)?;
    common::auth::check_bind(&addr, &security.token)?;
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
    let mut threads = Vec::new();
    if config.prefetch_depth > 0 {
        threads.push(core.spawn_prefetcher());
    }
    if matches!(
        config.transport,
        TransportKind::Iceoryx2 | TransportKind::Both
    ) {
        threads.extend(crate::shm::spawn(core.clone())?);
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
        token = security.token.is_some(),
        tls = security.tls.is_some(),
        "access control"
    );
    let served = rt.block_on(crate::grpc::router(
        core.clone(),
        checkpoint_dir.clone(),
        security,
    ))?;
    if !config.metrics_listen.is_empty() {
        let addr = &config.metrics_listen;
        let metrics = rt
            .block_on(tokio::net::TcpListener::bind(addr.as_str()))
            .with_context(|| format!("bind replay.metrics_listen {addr}"))?;
        let sources = crate::metrics::Sources {
            core: core.clone(),
            training: served.training.clone(),
        };
        rt.spawn(async move {
            if let Err(e) = crate::metrics::serve(metrics, sources).await {
                tracing::error!("metrics endpoint: {e:#}");
            }
        });
    }
    let health = served.health;
    let grpc = rt.spawn(crate::grpc::serve_router(served.router, listener, async {
        let _ = stop_rx.await;
    }));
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
        self.rt.block_on(async {
            for service in ["", crate::grpc::HEALTH_SERVICE] {
                self.health
                    .set_service_status(service, tonic_health::ServingStatus::NotServing)
                    .await;
            }
        });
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
