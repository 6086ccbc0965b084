//! Access control of a `replay serve` child process: requests without the bearer token or with
//! a wrong one are refused (Unauthenticated), counted and logged while good clients keep
//! working; TLS with a test-time self-signed certificate carries the same traffic; a service
//! that would listen openly without a token, or with a bad token file, refuses to start.
//!
//! Needs the `replay` binary: `cargo build --release -p replay` (or `cargo test --release`
//! of the workspace) first.

mod support;

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use common::auth::{ClientOptions, Token};
use common::transport::grpc::{
    GrpcBatchSource, GrpcReplayAdmin, GrpcStatusClient, GrpcTransitionSink, GrpcWeightsPublisher,
    GrpcWeightsSubscriber,
};
use common::transport::synthetic::SyntheticActor;
use common::transport::{
    BatchSource, PolicyWeights, TransitionSink, WeightsPublisher, WeightsSubscriber,
};
use proto::v1 as pb;
use support::ReplayProcess;

const SECRET: &str = "test-secret-0123456789abcdef";

fn temp_dir(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("lg_auth_{name}_{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn write_token(dir: &Path, secret: &str) -> PathBuf {
    let path = dir.join("token");
    std::fs::write(&path, format!("{secret}\n")).unwrap();
    path
}

fn code(e: &anyhow::Error) -> Option<tonic::Code> {
    e.chain()
        .find_map(|c| c.downcast_ref::<tonic::Status>())
        .map(|s| s.code())
}

fn assert_refused<T: std::fmt::Debug>(r: anyhow::Result<T>, what: &str) {
    let e = r.expect_err(&format!("{what}: accepted without the right token"));
    assert_eq!(
        code(&e),
        Some(tonic::Code::Unauthenticated),
        "{what}: {e:#}"
    );
}

fn inserts(sink: &mut GrpcTransitionSink, actor: u32, n: usize) {
    let mut a = SyntheticActor::new(actor, 5, 20, 6);
    for _ in 0..n {
        sink.send(&a.next_transition()).unwrap();
    }
    let ack = sink.flush(Duration::from_secs(20)).unwrap();
    assert_eq!(ack.accepted, n as u64, "{ack:?}");
}

/// Every kind of client, once, with `opts`; each call refused.
fn all_refused(ep: &str, opts: &ClientOptions) -> u64 {
    let mut admin = GrpcReplayAdmin::connect_with(ep, opts).unwrap();
    assert_refused(admin.info(), "Info");
    assert_refused(admin.checkpoint(""), "Checkpoint");
    let mut status = GrpcStatusClient::connect_with(ep, opts).unwrap();
    assert_refused(status.get(), "status Get");
    let mut publisher = GrpcWeightsPublisher::connect_with(ep, opts).unwrap();
    let w = PolicyWeights {
        version: 99,
        num_timesteps: 1,
        safetensors: vec![0; 16],
        curriculum: None,
    };
    assert_refused(publisher.publish(&w), "Publish");
    let mut source = GrpcBatchSource::connect_with(ep, opts).unwrap();
    let e = source
        .sample(2)
        .expect_err("SampleStream accepted without the right token");
    assert!(e.to_string().contains("bearer token"), "{e:#}");
    // The actor's sink ends its stream on the refusal, so sending or flushing fails.
    let mut sink = GrpcTransitionSink::connect_with(ep, opts).unwrap();
    let t = SyntheticActor::new(9, 1, 10, 5).next_transition();
    let e = sink
        .send(&t)
        .and_then(|_| sink.flush(Duration::from_secs(10)))
        .expect_err("insert accepted without the right token");
    assert!(e.to_string().contains("bearer token"), "{e:#}");
    let mut sub = GrpcWeightsSubscriber::connect_with(ep, opts).unwrap();
    let start = Instant::now();
    let e = loop {
        match sub.poll_latest() {
            Err(e) => break e,
            Ok(_) => assert!(
                start.elapsed() < Duration::from_secs(10),
                "subscriber not refused"
            ),
        }
        std::thread::sleep(Duration::from_millis(20));
    };
    assert!(e.to_string().contains("bearer token"), "{e:#}");
    // Info, Checkpoint, Get, Publish, SampleStream, Insert, Subscribe.
    7
}

/// Everything works with the right token: inserts, samples, weights, status, checkpoints.
fn all_work(ep: &str, opts: &ClientOptions) {
    let mut sink = GrpcTransitionSink::connect_with(ep, opts).unwrap();
    inserts(&mut sink, 1, 12);
    let mut source = GrpcBatchSource::connect_with(ep, opts).unwrap();
    assert_eq!(source.sample(4).unwrap().len(), 4);
    let mut publisher = GrpcWeightsPublisher::connect_with(ep, opts).unwrap();
    let w = PolicyWeights {
        version: 1,
        num_timesteps: 7,
        safetensors: common::transport::synthetic::policy_export(64, 3),
        curriculum: None,
    };
    publisher.publish(&w).unwrap();
    let mut sub = GrpcWeightsSubscriber::connect_with(ep, opts).unwrap();
    let start = Instant::now();
    let got = loop {
        if let Some(w) = sub.poll_latest().unwrap() {
            break w;
        }
        assert!(
            start.elapsed() < Duration::from_secs(10),
            "no weights with the right token"
        );
        std::thread::sleep(Duration::from_millis(10));
    };
    assert_eq!(got.version, 1);
    let mut status = GrpcStatusClient::connect_with(ep, opts).unwrap();
    status
        .update(pb::TrainingStatus {
            global_env_steps: 42,
            ..Default::default()
        })
        .unwrap();
    assert_eq!(status.get().unwrap().global_env_steps, 42);
}

#[test]
fn missing_and_wrong_tokens_are_refused_counted_and_logged() {
    let dir = temp_dir("token");
    let file = write_token(&dir, SECRET);
    let mut server = ReplayProcess::start_with(
        "auth_token",
        16,
        &format!("[auth]\ntoken_file = {file:?}\n"),
    );
    let ep = server.endpoint();
    let right = ClientOptions::with_token(Token::new(SECRET).unwrap());
    let wrong = ClientOptions::with_token(Token::new("test-secret-0123456789abcdeX").unwrap());

    let mut refused = all_refused(&ep, &ClientOptions::default());
    refused += all_refused(&ep, &wrong);
    // Good clients are served alongside the refused ones.
    all_work(&ep, &right);
    server.assert_alive();

    let stats = GrpcReplayAdmin::connect_with(&ep, &right)
        .unwrap()
        .info()
        .unwrap();
    assert_eq!(
        stats.auth_refused, refused,
        "refusals counted in ReplayStats.auth_refused"
    );
    assert_eq!(
        stats.size, 12,
        "only the authenticated actor's transitions are stored"
    );
    let log = server.log();
    let logged = log
        .lines()
        .filter(|l| l.contains("refused request") && l.contains("127.0.0.1"))
        .count();
    assert_eq!(
        logged as u64, refused,
        "refusals logged with the peer address:\n{log}"
    );
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn tls_and_token_round_trip() {
    let dir = temp_dir("tls");
    let file = write_token(&dir, SECRET);
    let cert =
        rcgen::generate_simple_self_signed(vec!["localhost".into(), "127.0.0.1".into()]).unwrap();
    let (cert_pem, key_pem) = (cert.cert.pem(), cert.signing_key.serialize_pem());
    let (cert_file, key_file) = (dir.join("cert.pem"), dir.join("key.pem"));
    std::fs::write(&cert_file, &cert_pem).unwrap();
    std::fs::write(&key_file, &key_pem).unwrap();
    let mut server = ReplayProcess::start_with(
        "auth_tls",
        16,
        &format!(
            "[auth]\ntoken_file = {file:?}\ntls_cert = {cert_file:?}\ntls_key = {key_file:?}\n"
        ),
    );
    let https = format!("https://{}", server.addr);
    let ca: std::sync::Arc<[u8]> = cert_pem.into_bytes().into();
    let right = ClientOptions {
        token: Some(Token::new(SECRET).unwrap()),
        tls_ca: Some(ca.clone()),
    };

    // Plain HTTP/2 to a TLS port fails; https without a CA fails before connecting.
    let plain = ClientOptions::with_token(Token::new(SECRET).unwrap());
    assert!(GrpcReplayAdmin::connect_with(&server.endpoint(), &plain)
        .unwrap()
        .info()
        .is_err());
    let e = GrpcReplayAdmin::connect_with(&https, &plain)
        .err()
        .expect("https without a CA");
    assert!(e.to_string().contains("tls_ca"), "{e:#}");
    // TLS without the token is still refused.
    let anonymous = ClientOptions {
        token: None,
        tls_ca: Some(ca),
    };
    assert_refused(
        GrpcReplayAdmin::connect_with(&https, &anonymous)
            .unwrap()
            .info(),
        "Info over TLS",
    );

    all_work(&https, &right);
    server.assert_alive();
    let stats = GrpcReplayAdmin::connect_with(&https, &right)
        .unwrap()
        .info()
        .unwrap();
    assert_eq!((stats.size, stats.auth_refused), (12, 1));
    let _ = std::fs::remove_dir_all(&dir);
}

/// Runs `replay serve` with `args`, expecting it to exit with an error; returns its stderr.
fn serve_fails(args: &[&str]) -> String {
    let mut child = Command::new(support::replay_binary())
        .arg("serve")
        .args(args)
        .env_remove(common::auth::TOKEN_ENV)
        .env_remove(common::auth::TOKEN_FILE_ENV)
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let start = Instant::now();
    let status = loop {
        if let Some(s) = child.try_wait().unwrap() {
            break s;
        }
        if start.elapsed() > Duration::from_secs(15) {
            let _ = child.kill();
            panic!("replay serve {args:?} kept running");
        }
        std::thread::sleep(Duration::from_millis(20));
    };
    let mut err = String::new();
    std::io::Read::read_to_string(child.stderr.as_mut().unwrap(), &mut err).unwrap();
    assert!(
        !status.success(),
        "replay serve {args:?} exited successfully:\n{err}"
    );
    err
}

#[test]
fn open_bind_without_token_and_bad_token_files_fail_at_start() {
    let port = std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port();
    let open = format!("0.0.0.0:{port}");
    let err = serve_fails(&["--transport", "grpc", "--listen", &open]);
    assert!(err.contains("without an auth token"), "{err}");
    let dir = temp_dir("bad");
    let missing = dir.join("missing").display().to_string();
    let err = serve_fails(&[
        "--transport",
        "grpc",
        "--listen",
        &open,
        "--token-file",
        &missing,
    ]);
    assert!(err.contains("replay.auth.token_file"), "{err}");
    let short = write_token(&dir, "short");
    let err = serve_fails(&[
        "--transport",
        "grpc",
        "--token-file",
        short.to_str().unwrap(),
    ]);
    assert!(err.contains("at least 16 characters"), "{err}");
    let _ = std::fs::remove_dir_all(&dir);
}

/// `Weights.Publish` takes only a policy export with the run's tensors and a newer version;
/// anything else is INVALID_ARGUMENT naming the problem, and subscribers never see it.
#[test]
fn weights_that_are_not_the_runs_policy_are_refused_and_never_reach_actors() {
    use common::transport::synthetic::{export_stamp, policy_export};
    let service = ReplayProcess::start("weights_integrity", 64);
    let ep = service.endpoint();
    let opts = ClientOptions::default();
    let mut publisher = GrpcWeightsPublisher::connect_with(&ep, &opts).unwrap();
    let weights = |version, safetensors| PolicyWeights {
        version,
        num_timesteps: version * 10,
        safetensors,
        curriculum: None,
    };
    publisher
        .publish(&weights(5, policy_export(256, 5)))
        .unwrap();
    let refused = [
        (
            weights(999_999, b"not a safetensors file".to_vec()),
            "not a safetensors file",
        ),
        (weights(6, policy_export(512, 6)), "the run's policy has"),
        (
            weights(5, policy_export(256, 55)),
            "not newer than the last published, 5",
        ),
        (weights(4, policy_export(256, 4)), "not newer"),
    ];
    for (w, why) in &refused {
        let e = publisher.publish(w).expect_err(why);
        let status = e
            .chain()
            .find_map(|c| c.downcast_ref::<tonic::Status>())
            .unwrap();
        assert_eq!(
            status.code(),
            tonic::Code::InvalidArgument,
            "{why}: {status}"
        );
        assert!(
            status.message().contains(why),
            "{why}: {}",
            status.message()
        );
    }
    publisher
        .publish(&weights(7, policy_export(256, 7)))
        .unwrap();
    // A late subscriber gets the newest good version; nothing refused ever came in between.
    let mut sub = GrpcWeightsSubscriber::connect_with(&ep, &opts).unwrap();
    let start = Instant::now();
    let got = loop {
        if let Some(w) = sub.poll_latest().unwrap() {
            break w;
        }
        assert!(start.elapsed() < Duration::from_secs(10), "no weights");
        std::thread::sleep(Duration::from_millis(10));
    };
    assert_eq!((got.version, export_stamp(&got.safetensors)), (7, Some(7)));
    assert!(
        service.log().contains("refused Publish"),
        "refusals are logged: {}",
        service.log()
    );
}

/// A rotated token file is taken without a restart (on SIGHUP at once, else within the poll);
/// the previous token keeps working for `rotation_overlap_s`, then is refused.
#[test]
fn tokens_rotate_without_a_restart_with_an_overlap() {
    let dir = temp_dir("rotation");
    let file = write_token(&dir, SECRET);
    let mut server = ReplayProcess::start_with(
        "auth_rotation",
        16,
        &format!("[auth]\ntoken_file = {file:?}\nrotation_overlap_s = 4\n"),
    );
    let ep = server.endpoint();
    let info = |secret: &str| {
        let opts = ClientOptions::with_token(Token::new(secret).unwrap());
        GrpcReplayAdmin::connect_with(&ep, &opts).unwrap().info()
    };
    let wait_accepted = |secret: &str, within: Duration| {
        let start = Instant::now();
        while info(secret).is_err() {
            assert!(
                start.elapsed() < within,
                "{secret} not accepted within {within:?}"
            );
            std::thread::sleep(Duration::from_millis(20));
        }
        start.elapsed()
    };
    info(SECRET).unwrap();
    let second = "rotated-secret-0123456789abcdef";
    assert_refused(info(second), "Info with a token not rotated in yet");
    // SIGHUP: taken at once (the file poll is 2 s).
    std::fs::write(&file, format!("{second}\n")).unwrap();
    let hup = Command::new("kill")
        .args(["-HUP", &server.pid().to_string()])
        .status()
        .unwrap();
    assert!(hup.success());
    let took = wait_accepted(second, Duration::from_millis(1500));
    assert!(
        took < Duration::from_millis(1000),
        "SIGHUP rotation took {took:?}"
    );
    info(SECRET).expect("the previous token is accepted during the overlap");
    // A changed file without a signal: taken by the poll.
    let third = "third-secret-0123456789abcdefgh";
    std::fs::write(&file, format!("{third}\n")).unwrap();
    wait_accepted(third, Duration::from_secs(5));
    info(second).expect("the previous token is accepted during the overlap");
    // A file without a valid token changes nothing.
    std::fs::write(&file, "short\n").unwrap();
    std::thread::sleep(Duration::from_millis(2500));
    info(third).expect("a bad token file keeps the current token");
    // After the overlap only the current token works.
    std::thread::sleep(Duration::from_secs(3));
    assert_refused(info(second), "Info with a token rotated out");
    assert_refused(info(SECRET), "Info with the first token");
    info(third).unwrap();
    let log = server.log(); // warnings only (RUST_LOG=warn)
    assert!(log.contains("auth token not rotated"), "{log}");
    server.assert_alive();
    let _ = std::fs::remove_dir_all(dir);
}
