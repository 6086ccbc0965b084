//! The replay service under test: `replay serve` as a child process on a loopback port, so
//! its memory, threads and descriptors are measured apart from the clients.

use std::path::PathBuf;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use anyhow::{Context, Result};
use nix::sys::signal::{kill, Signal};
use nix::unistd::Pid;
use proto::v1 as pb;
use transport::grpc::GrpcReplayAdmin;

/// How to start the service.
#[derive(Clone, Debug)]
pub struct ServiceConfig {
    /// `[replay]` limits written to the service's config file (the fields below override).
    pub limits: types::config::replay::ReplayConfig,
    /// The `replay` binary (None: this executable).
    pub binary: Option<PathBuf>,
    /// Loopback port (0: a free one).
    pub port: u16,
    pub capacity: usize,
    pub min_size_to_sample: u64,
    pub samples_per_insert: f64,
    pub error_buffer: f64,
}

pub struct Service {
    child: Child,
    pub endpoint: String,
    admin: GrpcReplayAdmin,
}

fn free_port() -> Result<u16> {
    let l = std::net::TcpListener::bind("127.0.0.1:0").context("find a free loopback port")?;
    Ok(l.local_addr()?.port())
}

impl Service {
    pub fn start(c: &ServiceConfig) -> Result<Self> {
        let bin = match &c.binary {
            Some(b) => b.clone(),
            None => std::env::current_exe().context("path of this executable")?,
        };
        let port = if c.port == 0 { free_port()? } else { c.port };
        let config =
            std::env::temp_dir().join(format!("lunar_grasp_soak_{}.toml", std::process::id()));
        let limits = toml::to_string(&c.limits).context("the service's limits")?;
        std::fs::write(&config, limits).with_context(|| format!("write {}", config.display()))?;
        let mut child = Command::new(&bin)
            .arg("serve")
            .arg("--config")
            .arg(&config)
            .args(["--transport", "grpc", "--listen"])
            .arg(format!("127.0.0.1:{port}"))
            .arg("--run-id")
            .arg(format!("soak-{}", std::process::id()))
            .arg("--capacity")
            .arg(c.capacity.to_string())
            .arg("--min-size-to-sample")
            .arg(c.min_size_to_sample.to_string())
            .arg("--samples-per-insert")
            .arg(c.samples_per_insert.to_string())
            .arg("--error-buffer")
            .arg(c.error_buffer.to_string())
            .env(
                "RUST_LOG",
                std::env::var("RUST_LOG").unwrap_or_else(|_| "warn".into()),
            )
            .stdin(Stdio::null())
            .stdout(Stdio::null())
            .spawn()
            .with_context(|| format!("start {} serve", bin.display()))?;
        let endpoint = format!("http://127.0.0.1:{port}");
        let ready = GrpcReplayAdmin::connect(&endpoint).and_then(|mut admin| {
            // Fail fast when the child exits (bad flags, port taken) instead of waiting.
            let start = Instant::now();
            loop {
                if let Some(status) = child.try_wait()? {
                    anyhow::bail!("replay serve exited at start-up: {status}");
                }
                match admin.info() {
                    Ok(_) => return Ok(admin),
                    Err(e) if start.elapsed() > Duration::from_secs(20) => {
                        return Err(e.context("replay serve not ready after 20 s"))
                    }
                    Err(_) => std::thread::sleep(Duration::from_millis(50)),
                }
            }
        });
        match ready {
            Ok(admin) => {
                tracing::info!(pid = child.id(), %endpoint, "replay serve ready");
                Ok(Self {
                    child,
                    endpoint,
                    admin,
                })
            }
            Err(e) => {
                let _ = child.kill();
                let _ = child.wait();
                Err(e)
            }
        }
    }

    pub fn pid(&self) -> u32 {
        self.child.id()
    }

    pub fn stats(&mut self) -> Result<pb::ReplayStats> {
        self.admin.info()
    }

    /// Why the service is gone, if it is.
    pub fn exited(&mut self) -> Option<String> {
        match self.child.try_wait() {
            Ok(Some(status)) => Some(format!("replay serve exited: {status}")),
            Ok(None) => None,
            Err(e) => Some(format!("replay serve: {e}")),
        }
    }

    /// SIGTERM, then SIGKILL after `grace`.
    pub fn stop(mut self, grace: Duration) {
        self.terminate(grace);
    }

    fn terminate(&mut self, grace: Duration) {
        if self.child.try_wait().ok().flatten().is_some() {
            return;
        }
        if let Ok(pid) = i32::try_from(self.child.id()) {
            let _ = kill(Pid::from_raw(pid), Signal::SIGTERM);
        }
        let start = Instant::now();
        while start.elapsed() < grace {
            if self.child.try_wait().ok().flatten().is_some() {
                return;
            }
            std::thread::sleep(Duration::from_millis(20));
        }
        tracing::warn!("replay serve did not exit within {grace:?} of SIGTERM: killing it");
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

impl Drop for Service {
    fn drop(&mut self) {
        self.terminate(Duration::from_secs(5));
    }
}
