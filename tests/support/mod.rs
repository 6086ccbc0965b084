//! Helpers of the multi-process tests: a `replay serve` child process on a free loopback
//! port, raw gRPC-over-HTTP/2 calls with arbitrary bodies, and a seeded byte generator.

#![allow(dead_code)]

pub mod cases;
pub mod tiny;

use std::net::SocketAddr;
use std::path::PathBuf;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use bytes::Bytes;
use proto::v1 as pb;

/// The `replay` binary of this build: `target/release/deps/<test>` → `target/release/replay`.
pub fn replay_binary() -> PathBuf {
    binary("replay")
}

/// A binary of this workspace's build (`replay`, `learner`, `actor`), beside the test's
/// `deps` directory.
pub fn binary(name: &str) -> PathBuf {
    let exe = std::env::current_exe().expect("test executable path");
    let dir = exe
        .parent()
        .and_then(|d| d.parent())
        .expect("target/<profile>/deps");
    let bin = dir.join(name);
    if !bin.exists() {
        panic!(
            "{name} binary not found at {}: build it first with `cargo build --release \
             --workspace`",
            bin.display()
        );
    }
    bin
}

fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

/// A running `replay serve --transport grpc` child; killed on drop.
pub struct ReplayProcess {
    child: Child,
    pub addr: SocketAddr,
    config: PathBuf,
    log: PathBuf,
}

impl ReplayProcess {
    /// Starts the service with a MinSize rate limiter (sampling from one item, inserts never
    /// blocked) and the given largest accepted message.
    pub fn start(name: &str, max_message_mib: usize) -> Self {
        Self::start_with(name, max_message_mib, "")
    }

    /// [`ReplayProcess::start`] with more TOML appended to the config (e.g. an `[auth]` table).
    pub fn start_with(name: &str, max_message_mib: usize, extra_toml: &str) -> Self {
        Self::start_with_args(name, max_message_mib, extra_toml, &[])
    }

    /// [`ReplayProcess::start_with`] and more arguments of `replay serve`.
    pub fn start_with_args(
        name: &str,
        max_message_mib: usize,
        extra_toml: &str,
        args: &[&std::ffi::OsStr],
    ) -> Self {
        Self::start_full(name, max_message_mib, extra_toml, args, &[])
    }

    /// [`ReplayProcess::start_with_args`] with environment variables set (after the token
    /// variables of the test's own environment are removed).
    pub fn start_full(
        name: &str,
        max_message_mib: usize,
        extra_toml: &str,
        args: &[&std::ffi::OsStr],
        envs: &[(String, String)],
    ) -> Self {
        let bin = replay_binary();
        let tmp = std::env::temp_dir();
        let tag = format!("lunar_grasp_{name}_{}", std::process::id());
        for _attempt in 0..5 {
            let addr: SocketAddr = format!("127.0.0.1:{}", free_port()).parse().unwrap();
            let config = tmp.join(format!("{tag}.toml"));
            let log = tmp.join(format!("{tag}.log"));
            let toml = format!(
                "listen = \"{addr}\"\nendpoint = \"http://{addr}\"\ntransport = \"grpc\"\ncapacity = 100000\n\
                 min_size_to_sample = 1\nsamples_per_insert = 0.0\nmax_message_mib = {max_message_mib}\n\
                 run_id = \"{tag}\"\nseed = 7\n{extra_toml}"
            );
            std::fs::write(&config, toml).unwrap();
            let mut command = Command::new(&bin);
            command
                .args(["serve", "--config"])
                .arg(&config)
                .args(args)
                .env_remove(transport::auth::TOKEN_ENV)
                .env_remove(transport::auth::TOKEN_FILE_ENV);
            for (file, value) in types::config::auth::Role::ALL.map(types::config::auth::Role::env)
            {
                command.env_remove(file).env_remove(value);
            }
            command.envs(envs.iter().cloned());
            let child = command
                .env("RUST_LOG", "warn")
                .stdout(Stdio::null())
                .stderr(std::fs::File::create(&log).unwrap())
                .spawn()
                .expect("spawn replay");
            let mut p = Self {
                child,
                addr,
                config,
                log,
            };
            if p.wait_ready(Duration::from_secs(15)) {
                return p;
            }
            // Most likely the port was taken between probing and binding: try another.
            let _ = p.child.kill();
        }
        panic!(
            "replay service did not start; see logs in {}",
            tmp.display()
        );
    }

    fn wait_ready(&mut self, timeout: Duration) -> bool {
        let start = Instant::now();
        while start.elapsed() < timeout {
            if self.child.try_wait().unwrap().is_some() {
                return false;
            }
            if std::net::TcpStream::connect_timeout(&self.addr, Duration::from_millis(100)).is_ok()
            {
                // Another test's service may hold the port (probed free, then taken): ours
                // then fails to bind and exits, so it must still be alive a moment later.
                std::thread::sleep(Duration::from_millis(200));
                return self.child.try_wait().unwrap().is_none();
            }
            std::thread::sleep(Duration::from_millis(50));
        }
        false
    }

    pub fn endpoint(&self) -> String {
        format!("http://{}", self.addr)
    }

    /// The service's process id (to signal it).
    pub fn pid(&self) -> u32 {
        self.child.id()
    }

    /// The service's log so far.
    pub fn log(&self) -> String {
        std::fs::read_to_string(&self.log).unwrap_or_default()
    }

    /// Panics with the service's log when the process has exited.
    pub fn assert_alive(&mut self) {
        if let Some(status) = self.child.try_wait().unwrap() {
            let log = std::fs::read_to_string(&self.log).unwrap_or_default();
            panic!("replay service exited ({status}):\n{log}");
        }
    }
}

impl Drop for ReplayProcess {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
        let _ = std::fs::remove_file(&self.config);
        let _ = std::fs::remove_file(&self.log);
    }
}

/// A gRPC message frame: uncompressed flag, big-endian length, payload.
pub fn grpc_frame(payload: &[u8]) -> Vec<u8> {
    let mut out = Vec::with_capacity(5 + payload.len());
    out.push(0);
    out.extend_from_slice(&(payload.len() as u32).to_be_bytes());
    out.extend_from_slice(payload);
    out
}

/// What a raw call got back: the HTTP status, the gRPC status and message (from the
/// headers of a trailers-only response or from the trailers), and the response bytes.
#[derive(Debug)]
pub struct RawReply {
    pub http: u16,
    pub grpc_status: Option<i32>,
    pub grpc_message: String,
    pub body: Vec<u8>,
}

impl RawReply {
    pub fn is_error(&self) -> bool {
        self.http != 200 || self.grpc_status.is_some_and(|s| s != 0)
    }
}

/// One HTTP/2 connection to the service, on which raw gRPC calls are made one stream each.
pub struct RawConnection {
    send: h2::client::SendRequest<Bytes>,
    authority: SocketAddr,
}

impl RawConnection {
    pub async fn connect(addr: SocketAddr) -> Self {
        let tcp = tokio::net::TcpStream::connect(addr).await.expect("connect");
        let (send, conn) = h2::client::handshake(tcp).await.expect("HTTP/2 handshake");
        tokio::spawn(async move {
            let _ = conn.await;
        });
        Self {
            send,
            authority: addr,
        }
    }

    /// POSTs `body` verbatim (no framing added) to `path`, e.g. `/lunar_grasp.v1.Replay/Insert`.
    pub async fn call(&mut self, path: &str, body: Vec<u8>) -> Result<RawReply, h2::Error> {
        let request = http::Request::builder()
            .method("POST")
            .uri(format!("http://{}{path}", self.authority))
            .header("content-type", "application/grpc")
            .header("te", "trailers")
            .body(())
            .unwrap();
        let mut send = self.send.clone().ready().await?;
        let (response, mut stream) = send.send_request(request, false)?;
        stream.send_data(Bytes::from(body), true)?;
        let response = response.await?;
        let http = response.status().as_u16();
        let (parts, mut recv) = response.into_parts();
        let mut body = Vec::new();
        while let Some(chunk) = recv.data().await {
            let chunk = chunk?;
            let _ = recv.flow_control().release_capacity(chunk.len());
            body.extend_from_slice(&chunk);
        }
        let trailers = recv.trailers().await?.unwrap_or_default();
        let header = |name: &str| {
            parts
                .headers
                .get(name)
                .or_else(|| trailers.get(name))
                .and_then(|v| v.to_str().ok())
                .map(str::to_string)
        };
        Ok(RawReply {
            http,
            grpc_status: header("grpc-status").and_then(|s| s.parse().ok()),
            grpc_message: header("grpc-message").unwrap_or_default(),
            body,
        })
    }
}

/// splitmix64: a seeded generator for garbage bytes (no dependency needed).
pub struct Rng(pub u64);

impl Rng {
    pub fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }
    pub fn below(&mut self, n: usize) -> usize {
        (self.next_u64() % n as u64) as usize
    }
    pub fn bytes(&mut self, len: usize) -> Vec<u8> {
        (0..len).map(|_| self.next_u64() as u8).collect()
    }
}

/// Tonic client of the replay service (large messages allowed on our side).
pub async fn replay_client(
    endpoint: String,
) -> pb::replay_client::ReplayClient<tonic::transport::Channel> {
    pb::replay_client::ReplayClient::connect(endpoint)
        .await
        .expect("connect replay")
        .max_decoding_message_size(256 << 20)
        .max_encoding_message_size(256 << 20)
}

/// `n` transitions of a synthetic actor (20 leaves per octree, episodes of 25 steps).
pub fn synthetic_transitions(actor_id: u32, seed: u64, n: usize) -> Vec<types::obs::Transition> {
    let mut actor = types::synthetic::SyntheticActor::new(actor_id, seed, 20, 25);
    (0..n).map(|_| actor.next_transition()).collect()
}

/// An insert request carrying `ts` in full (no frame references).
pub fn insert_request(seq: u64, ts: &[types::obs::Transition]) -> pb::InsertRequest {
    pb::InsertRequest {
        seq,
        transitions: ts
            .iter()
            .map(|t| types::wire::encode_transition(t, false))
            .collect(),
    }
}

/// Runs an async test body on a small runtime, failing if it takes longer than `limit`.
pub fn run_bounded<F: std::future::Future<Output = ()>>(limit: Duration, body: F) {
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .unwrap();
    rt.block_on(async {
        tokio::time::timeout(limit, body)
            .await
            .expect("test exceeded its time bound");
    });
}

/// A generous bound for what tests wait on (a hang guard on a loaded machine).
pub const PATIENCE: Duration = Duration::from_secs(60);

/// Polls `done` every 20 ms until it holds, panicking naming `what` after `timeout`: a hang
/// guard only (make it generous), never a check of speed.
pub fn wait_until(what: &str, timeout: Duration, mut done: impl FnMut() -> bool) {
    let deadline = Instant::now() + timeout;
    while !done() {
        assert!(Instant::now() < deadline, "timed out waiting for {what}");
        std::thread::sleep(Duration::from_millis(20));
    }
}
