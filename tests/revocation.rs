//! Revocation and safe defaults, on child processes: a deleted or emptied token file revokes
//! its token while the service keeps running; SIGHUP never ends the replay service (its token
//! in the environment: nothing to reload), the learner or an actor; `/metrics` beyond loopback
//! fails at start unless allowed; a wild weights version and endless evaluations are bounded
//! and counted.
//!
//! Needs the `replay`, `learner` and `actor` binaries: `cargo build --release --workspace` first.

mod support;

use std::path::PathBuf;
use std::process::{Child, Command, ExitStatus, Stdio};
use std::time::{Duration, Instant};

use nix::sys::signal::Signal;
use proto::v1 as pb;
use support::{binary, replay_binary, wait_until, ReplayProcess, PATIENCE};
use transport::auth::{ClientOptions, Token, TOKEN_ENV, TOKEN_FILE_ENV};
use transport::grpc::{
    GrpcReplayAdmin, GrpcStatusClient, GrpcTransitionSink, GrpcWeightsPublisher,
};
use transport::{TransitionSink, WeightsPublisher};
use types::policy_export::PolicyWeights;

const FIRST: &str = "revocation-first-0123456789abcdef";
const SECOND: &str = "revocation-second-0123456789abcdef";
const THIRD: &str = "revocation-third-0123456789abcdef";

fn temp_dir(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("lg_revocation_{name}_{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .and_then(|l| l.local_addr())
        .map(|a| a.port())
        .unwrap()
}

fn opts(secret: &str) -> ClientOptions {
    ClientOptions::with_token(Token::new(secret).unwrap())
}

fn code(e: &anyhow::Error) -> Option<tonic::Code> {
    e.chain()
        .find_map(|c| c.downcast_ref::<tonic::Status>())
        .map(|s| s.code())
}

/// Whether `r` is a refusal as unauthenticated (not, say, a connection error).
fn unauthenticated<T>(r: anyhow::Result<T>) -> bool {
    r.is_err_and(|e| code(&e) == Some(tonic::Code::Unauthenticated))
}

/// A child process of this build logging to a file, without the test's token variables
/// (but `envs`); killed on drop.
struct Proc {
    child: Child,
    log: PathBuf,
}

impl Proc {
    fn spawn(mut command: Command, log: PathBuf, envs: &[(&str, &str)]) -> Self {
        command.env_remove(TOKEN_ENV).env_remove(TOKEN_FILE_ENV);
        for (file, value) in types::config::auth::Role::ALL.map(types::config::auth::Role::env) {
            command.env_remove(file).env_remove(value);
        }
        let child = command
            .envs(envs.iter().copied())
            .env("NO_COLOR", "1")
            .stdout(Stdio::null())
            .stderr(std::fs::File::create(&log).unwrap())
            .spawn()
            .expect("spawn");
        Self { child, log }
    }

    fn log(&self) -> String {
        std::fs::read_to_string(&self.log).unwrap_or_default()
    }

    fn signal(&self, sig: Signal) {
        nix::sys::signal::kill(nix::unistd::Pid::from_raw(self.child.id() as i32), sig).unwrap();
    }

    fn assert_alive(&mut self, what: &str) {
        if let Some(status) = self.child.try_wait().unwrap() {
            panic!("{what} exited ({status}):\n{}", self.log());
        }
    }

    /// Its exit status; panics with its log if it still runs after `timeout`.
    fn wait_exit(&mut self, timeout: Duration) -> ExitStatus {
        let deadline = Instant::now() + timeout;
        loop {
            if let Some(s) = self.child.try_wait().unwrap() {
                return s;
            }
            if Instant::now() > deadline {
                let _ = self.child.kill();
                panic!("still running after {timeout:?}:\n{}", self.log());
            }
            std::thread::sleep(Duration::from_millis(50));
        }
    }

    /// SIGHUP: logged as nothing to reload; the process lives on.
    fn survives_sighup(&mut self, what: &str) {
        self.signal(Signal::SIGHUP);
        wait_until(&format!("{what}'s SIGHUP to be logged"), PATIENCE, || {
            self.log().contains("SIGHUP: nothing to reload")
        });
        std::thread::sleep(Duration::from_millis(300));
        self.assert_alive(what);
    }

    /// SIGTERM: a successful, orderly stop.
    fn stops_on_sigterm(&mut self, what: &str) -> String {
        self.signal(Signal::SIGTERM);
        let status = self.wait_exit(Duration::from_secs(120));
        let log = self.log();
        assert!(status.success(), "{what} exited with {status}:\n{log}");
        log
    }
}

impl Drop for Proc {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// Deleting the token file revokes its token (and emptying it, at once on SIGHUP): calls with
/// it are UNAUTHENTICATED, counted, while the service runs on; a new token in the file is taken
/// without an overlap for the revoked one.
#[test]
fn a_deleted_or_emptied_token_file_revokes_its_token_and_the_service_runs_on() {
    let dir = temp_dir("file");
    let file = dir.join("token");
    std::fs::write(&file, format!("{FIRST}\n")).unwrap();
    let envs = [(TOKEN_FILE_ENV.to_string(), file.display().to_string())];
    let mut server = ReplayProcess::start_full("revocation", 16, "", &[], &envs);
    let ep = server.endpoint();
    let info = |secret: &str| {
        GrpcReplayAdmin::connect_with(&ep, &opts(secret))
            .unwrap()
            .info()
    };
    info(FIRST).unwrap();

    std::fs::remove_file(&file).unwrap();
    wait_until("the deleted file to revoke the token", PATIENCE, || {
        unauthenticated(info(FIRST))
    });
    assert!(
        server.log().contains("auth token revoked"),
        "{}",
        server.log()
    );
    // Nothing brings the revoked token back: the polls go on finding no file.
    std::thread::sleep(transport::auth::rotation::POLL * 2);
    assert!(unauthenticated(info(FIRST)), "the revoked token came back");
    server.assert_alive();

    std::fs::write(&file, format!("{SECOND}\n")).unwrap();
    wait_until("the new token to be taken", PATIENCE, || {
        info(SECOND).is_ok()
    });
    assert!(
        unauthenticated(info(FIRST)),
        "a revoked token has no overlap"
    );

    std::fs::write(&file, "").unwrap();
    server.assert_alive();
    let hup = Command::new("kill")
        .args(["-HUP", &server.pid().to_string()])
        .status()
        .unwrap();
    assert!(hup.success());
    wait_until("the emptied file to revoke the token", PATIENCE, || {
        unauthenticated(info(SECOND))
    });
    server.assert_alive();

    std::fs::write(&file, format!("{THIRD}\n")).unwrap();
    let mut stats = None;
    wait_until("the third token to be taken", PATIENCE, || {
        stats = info(THIRD).ok();
        stats.is_some()
    });
    assert!(
        stats.unwrap().auth_refused >= 3,
        "the revoked tokens' calls are counted"
    );
    server.assert_alive();
    let _ = std::fs::remove_dir_all(dir);
}

/// A service whose token comes from `$LUNAR_GRASP_TOKEN` has nothing to reload: SIGHUP is
/// logged and changes nothing; SIGTERM still stops it with its final checkpoint.
#[test]
fn sighup_never_ends_a_replay_service_whose_token_is_in_the_environment() {
    let dir = temp_dir("env");
    let addr = format!("127.0.0.1:{}", free_port());
    let mut command = Command::new(replay_binary());
    command
        .args(["serve", "--transport", "grpc", "--listen", &addr])
        .args(["--min-size-to-sample", "1", "--run-id"])
        .arg(format!("revocation_env_{}", std::process::id()))
        .arg("--checkpoint-dir")
        .arg(dir.join("checkpoint"));
    let envs = [(TOKEN_ENV, FIRST), ("RUST_LOG", "info")];
    let mut replay = Proc::spawn(command, dir.join("replay.log"), &envs);
    let ep = format!("http://{addr}");
    wait_until("the replay service to listen", PATIENCE, || {
        replay.assert_alive("replay");
        std::net::TcpStream::connect(&addr).is_ok()
    });
    let mut sink = GrpcTransitionSink::connect_with(&ep, &opts(FIRST)).unwrap();
    let mut actor = types::synthetic::SyntheticActor::new(1, 5, 20, 6);
    for _ in 0..5 {
        sink.send(&actor.next_transition()).unwrap();
    }
    assert_eq!(sink.flush(PATIENCE).unwrap().accepted, 5);

    replay.survives_sighup("replay");
    replay.survives_sighup("replay");
    let stats = GrpcReplayAdmin::connect_with(&ep, &opts(FIRST))
        .unwrap()
        .info()
        .unwrap();
    assert_eq!(stats.size, 5);
    drop(sink);
    let log = replay.stops_on_sigterm("replay");
    assert!(log.contains("final checkpoint: 5 items"), "{log}");
    let _ = std::fs::remove_dir_all(dir);
}

/// The learner (waiting for its warm-up transitions) and an actor (streaming) have nothing to
/// reload: SIGHUP is logged, they carry on, and SIGTERM still stops them in order.
#[test]
fn sighup_never_ends_a_learner_or_an_actor() {
    let dir = temp_dir("clients");
    let replay = ReplayProcess::start("revocation_clients", 16);
    let ep = replay.endpoint();
    let config = concat!(env!("CARGO_MANIFEST_DIR"), "/configs/quick.toml");

    let mut command = Command::new(binary("learner"));
    command
        .args(["train", "--config", config, "--transport", "grpc"])
        .args(["--endpoint", &ep])
        .arg("--checkpoint-dir")
        .arg(dir.join("checkpoints"))
        .arg("--log-dir")
        .arg(dir.join("logs"));
    let mut learner = Proc::spawn(command, dir.join("learner.log"), &[("RUST_LOG", "info")]);
    wait_until(
        "the learner to wait for warm-up",
        Duration::from_secs(120),
        || {
            learner.assert_alive("learner");
            learner.log().contains("waiting for learning_starts")
        },
    );
    learner.survives_sighup("learner");
    let log = learner.stops_on_sigterm("learner");
    assert!(log.contains("learner stopped"), "{log}");

    let mut command = Command::new(binary("actor"));
    command
        .args(["--config", config, "run", "--transport", "grpc"])
        .args(["--endpoint", &ep, "--actor-id", "3"]);
    let mut actor = Proc::spawn(command, dir.join("actor.log"), &[("RUST_LOG", "info")]);
    let mut admin = GrpcReplayAdmin::connect_with(&ep, &ClientOptions::default()).unwrap();
    let mut size = || admin.info().unwrap().size;
    wait_until(
        "the actor's first transitions",
        Duration::from_secs(120),
        || {
            actor.assert_alive("actor");
            size() > 0
        },
    );
    actor.survives_sighup("actor");
    let before = size();
    wait_until("the actor to go on streaming", PATIENCE, || size() > before);
    let log = actor.stops_on_sigterm("actor");
    assert!(log.contains("actor stopping"), "{log}");
    let _ = std::fs::remove_dir_all(dir);
}

/// `/metrics` has no token: beyond loopback it fails at start naming the field and the flag,
/// unless `--metrics-allow-remote` allows it.
#[test]
fn metrics_beyond_loopback_fail_at_start_unless_allowed() {
    let dir = temp_dir("metrics");
    let serve = |extra: &[&str], log: &str| {
        let mut command = Command::new(replay_binary());
        command
            .args(["serve", "--transport", "grpc", "--listen", "127.0.0.1:0"])
            .args(["--metrics-listen", "0.0.0.0:0", "--run-id"])
            .arg(format!("revocation_metrics_{}", std::process::id()))
            .args(extra);
        Proc::spawn(command, dir.join(log), &[("RUST_LOG", "info")])
    };
    let mut refused = serve(&[], "refused.log");
    let status = refused.wait_exit(PATIENCE);
    let log = refused.log();
    assert!(!status.success(), "{log}");
    assert!(
        log.contains("replay.metrics_listen") && log.contains("--metrics-allow-remote"),
        "{log}"
    );
    let mut allowed = serve(&["--metrics-allow-remote"], "allowed.log");
    wait_until("the allowed metrics endpoint", PATIENCE, || {
        allowed.assert_alive("replay with --metrics-allow-remote");
        allowed.log().contains("metrics on http://0.0.0.0:")
    });
    drop(allowed);
    let _ = std::fs::remove_dir_all(dir);
}

/// `GET /metrics`: the body.
fn scrape(addr: &str) -> String {
    use std::io::{Read, Write};
    let mut tcp = std::net::TcpStream::connect(addr).unwrap();
    write!(
        tcp,
        "GET /metrics HTTP/1.1\r\nHost: {addr}\r\nConnection: close\r\n\r\n"
    )
    .unwrap();
    let mut reply = String::new();
    tcp.read_to_string(&mut reply).unwrap();
    reply.split_once("\r\n\r\n").unwrap().1.to_string()
}

/// A weights version far above the last is INVALID_ARGUMENT naming the bound and blocks
/// nothing; evaluations beyond `max_evaluations` drop the oldest; both counted in `/metrics`.
#[test]
fn a_wild_weights_version_and_endless_evaluations_are_bounded_and_counted() {
    let metrics = format!("127.0.0.1:{}", free_port());
    let server = ReplayProcess::start_with(
        "revocation_bounds",
        16,
        &format!("metrics_listen = \"{metrics}\"\nmax_version_gap = 1000\nmax_evaluations = 2\n"),
    );
    let ep = server.endpoint();
    let none = ClientOptions::default();
    let mut publisher = GrpcWeightsPublisher::connect_with(&ep, &none).unwrap();
    let weights = |version| PolicyWeights {
        version,
        num_timesteps: 1,
        safetensors: types::synthetic::policy_export(64, 3),
        curriculum: None,
    };
    publisher.publish(&weights(1)).unwrap();
    let e = publisher.publish(&weights(u64::MAX)).unwrap_err();
    assert_eq!(code(&e), Some(tonic::Code::InvalidArgument), "{e:#}");
    assert!(
        format!("{e:#}").contains("replay.max_version_gap = 1000"),
        "{e:#}"
    );
    publisher
        .publish(&weights(2))
        .expect("later versions still go out");

    let mut status = GrpcStatusClient::connect_with(&ep, &none).unwrap();
    for at in 1..=5 {
        status
            .report_evaluation(pb::Evaluation {
                at_timesteps: at * 1000,
                episodes: 10,
                ..Default::default()
            })
            .unwrap();
    }
    let kept: Vec<_> = status
        .get()
        .unwrap()
        .evaluations
        .iter()
        .map(|e| e.at_timesteps)
        .collect();
    assert_eq!(kept, [4000, 5000]);

    let body = scrape(&metrics);
    for line in [
        "lunar_grasp_weights_version_gap_refused_total 1",
        "lunar_grasp_weights_refused_total 1",
        "lunar_grasp_training_evaluations_dropped_total 3",
    ] {
        assert!(body.lines().any(|l| l == line), "no `{line}` in:\n{body}");
    }
}
