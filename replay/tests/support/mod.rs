//! Helpers for the multi-process tests: start `replay serve`, spawn actor processes (this
//! test binary re-executed with a role in the environment), expected transitions.

#![allow(dead_code)]

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use transport::shm::seal::SECRET_FILE_ENV;
use transport::shm::RunSecret;

use types::obs::Transition;
use types::synthetic::SyntheticActor;

pub const LEAVES: usize = 40;
pub const EPISODE_LEN: u32 = 9;
pub const SEED: u64 = 77;

/// A free loopback port (bound and released; tests use distinct run ids as well).
pub fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

pub fn unique(name: &str) -> String {
    format!(
        "{name}-{}-{}",
        std::process::id(),
        Instant::now().elapsed().subsec_nanos() ^ rand_suffix()
    )
}

fn rand_suffix() -> u32 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .unwrap()
        .subsec_nanos()
}

pub fn temp_dir(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(unique(name));
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// The shared-memory secret of every run these tests start: the test process makes it (a
/// 0600 file), the replay binary and child roles get it through `$LUNAR_GRASP_SHM_SECRET_FILE`.
pub fn secret_file() -> &'static Path {
    static FILE: std::sync::OnceLock<PathBuf> = std::sync::OnceLock::new();
    FILE.get_or_init(|| {
        if let Some(p) = std::env::var_os(SECRET_FILE_ENV) {
            return p.into();
        }
        let p = std::env::temp_dir().join(format!("lg_replay_tests_{}.secret", std::process::id()));
        RunSecret::generate().unwrap().write(&p).unwrap();
        p
    })
}

pub fn secret() -> RunSecret {
    RunSecret::read(secret_file(), "the tests' secret").unwrap()
}

/// [`ShmOptions`](transport::shm::ShmOptions) of `run_id` with the tests' secret.
pub fn shm_options(run_id: &str, max_actors: usize) -> transport::shm::ShmOptions {
    transport::shm::ShmOptions::new(run_id, max_actors, secret())
}

pub struct Server {
    pub child: Child,
    pub endpoint: String,
    pub port: u16,
}

impl Server {
    pub fn start(transport: &str, run_id: &str, port: u16, extra: &[&str]) -> Self {
        Self::start_as(transport, run_id, port, extra, &Default::default())
    }

    /// [`Server::start`] for a service with tokens: its readiness is asked with `client`'s.
    pub fn start_as(
        transport: &str,
        run_id: &str,
        port: u16,
        extra: &[&str],
        client: &transport::auth::ClientOptions,
    ) -> Self {
        let mut child = Command::new(env!("CARGO_BIN_EXE_replay"))
            .args([
                "serve",
                "--transport",
                transport,
                "--listen",
                &format!("127.0.0.1:{port}"),
                "--run-id",
                run_id,
            ])
            .args(if extra.contains(&"--min-size-to-sample") {
                &[][..]
            } else {
                &["--min-size-to-sample", "20"][..]
            })
            .args(if extra.contains(&"--samples-per-insert") {
                &[][..]
            } else {
                &["--samples-per-insert", "0"][..]
            })
            .args(extra)
            .env(SECRET_FILE_ENV, secret_file())
            .env("RUST_LOG", "warn")
            .stdout(Stdio::null())
            .spawn()
            .expect("start replay serve");
        let endpoint = format!("http://127.0.0.1:{port}");
        let mut admin = transport::grpc::GrpcReplayAdmin::connect_with(&endpoint, client).unwrap();
        if let Err(e) = admin.wait_ready(Duration::from_secs(20)) {
            let _ = child.kill();
            let _ = child.wait();
            panic!("replay serve did not come up: {e:#}");
        }
        Self {
            child,
            endpoint,
            port,
        }
    }

    /// SIGTERM, then wait for the process (it writes its checkpoint first).
    pub fn terminate(mut self) -> std::process::ExitStatus {
        let pid = self.child.id().to_string();
        Command::new("kill").args(["-TERM", &pid]).status().unwrap();
        let start = Instant::now();
        loop {
            if let Some(s) = self.child.try_wait().unwrap() {
                return s;
            }
            assert!(
                start.elapsed() < Duration::from_secs(20),
                "replay serve did not exit after SIGTERM"
            );
            std::thread::sleep(Duration::from_millis(20));
        }
    }
}

impl Drop for Server {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// What actor `id` sends: `n` transitions of a seeded synthetic actor.
pub fn actor_transitions(id: u32, n: usize) -> Vec<Transition> {
    let mut a = SyntheticActor::new(id, SEED, LEAVES, EPISODE_LEN);
    (0..n).map(|_| a.next_transition()).collect()
}

pub fn expected(actors: u32, n: usize) -> HashMap<(u32, u64, u32), Transition> {
    (0..actors)
        .flat_map(|a| actor_transitions(a, n))
        .map(|t| ((t.actor_id, t.episode_id, t.step), t))
        .collect()
}

/// Runs the test function `test_name` of this binary as a child process with `env`. Child
/// roles are `#[ignore]`d (a normal run lists them as ignored, not as passing empty tests), so
/// the child runs exactly that one with `--ignored --exact`.
pub fn spawn_child(test_name: &str, env: &[(&str, String)]) -> Child {
    let mut cmd = Command::new(std::env::current_exe().unwrap());
    cmd.args([
        test_name,
        "--exact",
        "--ignored",
        "--nocapture",
        "--test-threads",
        "1",
    ]);
    for (k, v) in env {
        cmd.env(k, v);
    }
    cmd.env(SECRET_FILE_ENV, secret_file());
    cmd.stdout(Stdio::piped())
        .spawn()
        .expect("spawn child actor")
}

/// Waits for a child of [`spawn_child`]: it must succeed having run its one test (a name that
/// matches no test would exit 0 having run nothing).
pub fn wait_ok(child: Child, what: &str) {
    let out = child.wait_with_output().unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "{what} failed: {}\n{stdout}",
        out.status
    );
    assert!(
        stdout.contains("test result: ok. 1 passed"),
        "{what} ran no test:\n{stdout}"
    );
}

/// A child role's input from the environment [`spawn_child`] sets; a child role run any other
/// way (`cargo test -- --ignored`) fails saying so.
pub fn child_env(key: &str) -> String {
    std::env::var(key).unwrap_or_else(|_| {
        panic!("{key} is unset: this is a child role, run only by its parent test's spawn_child")
    })
}
