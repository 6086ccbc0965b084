//! Access control of a `replay serve` child process: requests without the bearer token or with
//! a wrong one are refused (Unauthenticated), counted and logged while good clients keep
//! working; TLS with a test-time self-signed certificate carries the same traffic; a service
//! that would listen openly without a token, or with a bad token file, refuses to start; each
//! role's token calls its own methods only; weights that are not the run's policy, and checkpoints
//! outside the checkpoint directory, are refused.
//!
//! Needs the `replay` binary: `cargo build --release -p replay` (or `cargo test --release`
//! of the workspace) first.

mod support;

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use proto::v1 as pb;
use support::{wait_until, ReplayProcess, PATIENCE};
use transport::auth::{ClientOptions, Token};
use transport::grpc::{
    GrpcBatchSource, GrpcReplayAdmin, GrpcStatusClient, GrpcTransitionSink, GrpcWeightsPublisher,
    GrpcWeightsSubscriber,
};
use transport::{BatchSource, TransitionSink, WeightsPublisher, WeightsSubscriber};
use types::policy_export::PolicyWeights;
use types::synthetic::SyntheticActor;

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
    let ack = sink.flush(PATIENCE).unwrap();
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
        .and_then(|_| sink.flush(PATIENCE))
        .expect_err("insert accepted without the right token");
    assert!(e.to_string().contains("bearer token"), "{e:#}");
    let mut sub = GrpcWeightsSubscriber::connect_with(ep, opts).unwrap();
    let mut refusal = None;
    wait_until("the subscriber's refusal", PATIENCE, || {
        refusal = sub.poll_latest().err();
        refusal.is_some()
    });
    let e = refusal.unwrap();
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
        safetensors: types::synthetic::policy_export(64, 3),
        curriculum: None,
    };
    publisher.publish(&w).unwrap();
    let mut sub = GrpcWeightsSubscriber::connect_with(ep, opts).unwrap();
    let mut got = None;
    wait_until("weights with the right token", PATIENCE, || {
        got = sub.poll_latest().unwrap();
        got.is_some()
    });
    assert_eq!(got.unwrap().version, 1);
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
        .env_remove(transport::auth::TOKEN_ENV)
        .env_remove(transport::auth::TOKEN_FILE_ENV)
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let deadline = Instant::now() + PATIENCE;
    let status = loop {
        if let Some(s) = child.try_wait().unwrap() {
            break s;
        }
        if Instant::now() > deadline {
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
    use types::synthetic::{export_stamp, policy_export};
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
    let mut got = None;
    wait_until("the newest weights", PATIENCE, || {
        got = sub.poll_latest().unwrap();
        got.is_some()
    });
    let got = got.unwrap();
    assert_eq!((got.version, export_stamp(&got.safetensors)), (7, Some(7)));
    assert!(
        service.log().contains("refused Publish"),
        "refusals are logged: {}",
        service.log()
    );
}

/// Whether `r` is a refusal as unauthenticated (not, say, a connection error).
fn unauthenticated<T>(r: anyhow::Result<T>) -> bool {
    r.is_err_and(|e| code(&e) == Some(tonic::Code::Unauthenticated))
}

/// `r`, a call with the previous token, must be served while the overlap lasts: until
/// `overlap` after its successor was written at `written` (the service cannot have taken it
/// earlier). A check that comes later (a slow machine) shows nothing either way.
fn served_in_overlap<T>(r: anyhow::Result<T>, written: Instant, overlap: Duration, what: &str) {
    if let Err(e) = r {
        assert!(
            written.elapsed() >= overlap,
            "{what}: refused during the overlap: {e:#}"
        );
    }
}

/// A rotated token file is taken without a restart (on SIGHUP, else by the file poll); the
/// previous token keeps working for `rotation_overlap_s`, then is refused.
#[test]
fn tokens_rotate_without_a_restart_with_an_overlap() {
    let dir = temp_dir("rotation");
    let file = write_token(&dir, SECRET);
    let overlap = Duration::from_secs(4);
    let mut server = ReplayProcess::start_with(
        "auth_rotation",
        16,
        &format!(
            "[auth]\ntoken_file = {file:?}\nrotation_overlap_s = {}\n",
            overlap.as_secs()
        ),
    );
    let ep = server.endpoint();
    let info = |secret: &str| {
        let opts = ClientOptions::with_token(Token::new(secret).unwrap());
        GrpcReplayAdmin::connect_with(&ep, &opts).unwrap().info()
    };
    let rotate = |secret: &str| {
        let written = Instant::now();
        std::fs::write(&file, format!("{secret}\n")).unwrap();
        written
    };
    let wait_accepted = |secret: &str| {
        wait_until(&format!("{secret} to be accepted"), PATIENCE, || {
            info(secret).is_ok()
        })
    };
    info(SECRET).unwrap();
    let second = "rotated-secret-0123456789abcdef";
    assert_refused(info(second), "Info with a token not rotated in yet");
    // SIGHUP (whose default would end the service).
    let written = rotate(second);
    let hup = Command::new("kill")
        .args(["-HUP", &server.pid().to_string()])
        .status()
        .unwrap();
    assert!(hup.success());
    wait_accepted(second);
    served_in_overlap(info(SECRET), written, overlap, "the first token");
    // A changed file without a signal: taken by the poll.
    let third = "third-secret-0123456789abcdefgh";
    let written = rotate(third);
    wait_accepted(third);
    served_in_overlap(info(second), written, overlap, "the second token");
    // A file without a valid token changes nothing; the poll reports it.
    std::fs::write(&file, "short\n").unwrap();
    wait_until("the bad token file to be reported", PATIENCE, || {
        server.log().contains("auth token not rotated") // warnings only (RUST_LOG=warn)
    });
    info(third).expect("a bad token file keeps the current token");
    // After the overlap only the current token works.
    wait_until("the second token to expire", overlap + PATIENCE, || {
        unauthenticated(info(second))
    });
    assert_refused(info(SECRET), "Info with the first token");
    info(third).unwrap();
    server.assert_alive();
    let _ = std::fs::remove_dir_all(dir);
}

/// What one call came to.
#[derive(Debug, PartialEq)]
enum Outcome {
    Served,
    Denied,
}

fn outcome<T>(r: anyhow::Result<T>, role: &str, method: &str) -> Outcome {
    let Err(e) = r else {
        return Outcome::Served;
    };
    let text = format!("{e:#}");
    assert_ne!(
        code(&e),
        Some(tonic::Code::Unauthenticated),
        "{role} {method}: {text}"
    );
    // Streams report the status in their error's text.
    if code(&e) == Some(tonic::Code::PermissionDenied) || text.contains("may not call") {
        assert!(
            text.contains(&format!("the {role} credential")),
            "{role} {method}: {text}"
        );
        return Outcome::Denied;
    }
    // Allowed, and failed for another reason (no checkpoint directory configured).
    assert!(
        method == "Checkpoint" && code(&e) == Some(tonic::Code::FailedPrecondition),
        "{role} {method}: {text}"
    );
    Outcome::Served
}

/// One call of `method` with `opts`.
fn call(ep: &str, opts: &ClientOptions, method: &str, version: u64) -> anyhow::Result<()> {
    match method {
        "Insert" => {
            let mut sink = GrpcTransitionSink::connect_with(ep, opts)?;
            let mut a = SyntheticActor::new(3, 5, 20, 6);
            for _ in 0..4 {
                sink.send(&a.next_transition())?;
            }
            sink.flush(PATIENCE).map(drop)
        }
        "Sample" => GrpcBatchSource::connect_with(ep, opts)?
            .sample_once(2, PATIENCE)
            .map(drop),
        "SampleStream" => GrpcBatchSource::connect_with(ep, opts)?.sample(2).map(drop),
        "Info" => GrpcReplayAdmin::connect_with(ep, opts)?.info().map(drop),
        "Checkpoint" => GrpcReplayAdmin::connect_with(ep, opts)?
            .checkpoint("")
            .map(drop),
        "Publish" => GrpcWeightsPublisher::connect_with(ep, opts)?.publish(&PolicyWeights {
            version,
            num_timesteps: 7,
            safetensors: types::synthetic::policy_export(64, 3),
            curriculum: None,
        }),
        "Subscribe" => {
            let mut sub = GrpcWeightsSubscriber::connect_with(ep, opts)?;
            let deadline = Instant::now() + PATIENCE;
            loop {
                if sub.poll_latest()?.is_some() {
                    return Ok(());
                }
                anyhow::ensure!(Instant::now() < deadline, "no weights");
                std::thread::sleep(Duration::from_millis(10));
            }
        }
        "Get" => GrpcStatusClient::connect_with(ep, opts)?.get().map(drop),
        "Update" => GrpcStatusClient::connect_with(ep, opts)?.update(pb::TrainingStatus {
            run_id: "roles".into(),
            ..Default::default()
        }),
        "ReportEvaluation" => {
            GrpcStatusClient::connect_with(ep, opts)?.report_evaluation(pb::Evaluation {
                at_timesteps: version,
                episodes: 4,
                success_rate: 0.5,
                ..Default::default()
            })
        }
        _ => unreachable!("{method}"),
    }
}

/// Each role's credential against every method of the API (the table, written out
/// here rather than read from the service's): its own calls are served, every other one is
/// PERMISSION_DENIED naming the role, counted by role and logged with the peer and method;
/// the shared token still does everything, and the service serves on throughout.
#[test]
fn each_role_calls_its_own_methods_and_nothing_else() {
    let dir = temp_dir("roles");
    let roles = ["actor", "evaluator", "learner", "operator"];
    let mut table = String::from("[auth]\n");
    table += &format!(
        "token_file = {:?}\n[auth.roles]\n",
        write_token(&dir, SECRET)
    );
    for role in roles {
        let file = dir.join(role);
        std::fs::write(&file, format!("{role}-secret-0123456789abcdef\n")).unwrap();
        table += &format!("{role} = {file:?}\n");
    }
    let mut server = ReplayProcess::start_with("auth_roles", 16, &table);
    let ep = server.endpoint();
    let opts = |role: &str| {
        ClientOptions::with_token(Token::new(&format!("{role}-secret-0123456789abcdef")).unwrap())
    };
    // In an order where each allowed call finds what it needs (transitions, weights).
    let allowed: [(&str, &[&str]); 10] = [
        ("Insert", &["actor"]),
        ("Publish", &["learner"]),
        ("Sample", &["learner"]),
        ("SampleStream", &["learner"]),
        ("Info", &["learner", "operator"]),
        ("Checkpoint", &["learner", "operator"]),
        ("Subscribe", &["actor", "evaluator"]),
        ("Get", &["learner", "operator"]),
        ("Update", &["learner"]),
        ("ReportEvaluation", &["evaluator", "learner"]),
    ];
    let mut version = 0;
    let mut denied = std::collections::HashMap::<&str, u64>::new();
    for (method, who) in allowed {
        for role in roles {
            version += 1;
            let got = outcome(call(&ep, &opts(role), method, version), role, method);
            let expected = match who.contains(&role) {
                true => Outcome::Served,
                false => Outcome::Denied,
            };
            assert_eq!(got, expected, "{role} calling {method}");
            if got == Outcome::Denied {
                *denied.entry(role).or_default() += 1;
            }
        }
    }
    server.assert_alive();
    let shared = ClientOptions::with_token(Token::new(SECRET).unwrap());
    for (method, _) in allowed {
        version += 1;
        let got = outcome(call(&ep, &shared, method, version), "shared", method);
        assert_eq!(got, Outcome::Served, "the shared token calling {method}");
    }
    let stats = GrpcReplayAdmin::connect_with(&ep, &opts("operator"))
        .unwrap()
        .info()
        .unwrap();
    for role in roles {
        assert_eq!(
            stats.permission_denied.get(role).copied().unwrap_or(0),
            denied.get(role).copied().unwrap_or(0),
            "{role}'s refusals in ReplayStats.permission_denied: {:?}",
            stats.permission_denied
        );
    }
    assert_eq!(stats.auth_refused, 0, "no request was unauthenticated");
    let log = server.log();
    let logged = |role: &str| {
        log.lines()
            .filter(|l| {
                l.contains("permission denied")
                    && l.contains("127.0.0.1")
                    && l.contains(&format!("role=\"{role}\""))
                    && l.contains("method=")
            })
            .count() as u64
    };
    for role in roles {
        assert_eq!(
            logged(role),
            denied.get(role).copied().unwrap_or(0),
            "{role}'s refusals logged with peer and method:\n{log}"
        );
    }
    let _ = std::fs::remove_dir_all(&dir);
}

/// A role's token file that is missing, malformed or another role's fails start-up naming the
/// field; a rotated role token is taken without a restart and keeps its role.
#[test]
fn role_tokens_fail_at_start_when_bad_and_rotate_like_the_shared_one() {
    let dir = temp_dir("role_files");
    let actor = dir.join("actor");
    std::fs::write(&actor, "actor-secret-0123456789abcdef\n").unwrap();
    let short = dir.join("short");
    std::fs::write(&short, "short\n").unwrap();
    let config = |roles: &str| {
        let path = dir.join("replay.toml");
        std::fs::write(
            &path,
            format!("listen = \"127.0.0.1:0\"\ntransport = \"grpc\"\n[auth.roles]\n{roles}"),
        )
        .unwrap();
        path
    };
    for (roles, field) in [
        (
            format!("learner = {:?}\n", dir.join("nope")),
            "replay.auth.roles.learner",
        ),
        (
            format!("operator = {short:?}\n"),
            "replay.auth.roles.operator",
        ),
        (
            format!("actor = {actor:?}\nlearner = {actor:?}\n"),
            "replay.auth.roles.learner",
        ),
        ("admin = \"x\"\n".to_string(), "admin"),
    ] {
        let path = config(&roles);
        let e = serve_fails(&["--config", path.to_str().unwrap()]);
        assert!(e.contains(field), "{roles}: {e}");
    }

    let mut server = ReplayProcess::start_with(
        "auth_role_rotation",
        16,
        &format!("[auth]\nrotation_overlap_s = 30\n[auth.roles]\nactor = {actor:?}\n"),
    );
    let ep = server.endpoint();
    let opts = |s: &str| ClientOptions::with_token(Token::new(s).unwrap());
    let second = "actor-secret-rotated-0123456789";
    let written = Instant::now();
    std::fs::write(&actor, format!("{second}\n")).unwrap();
    wait_until("the rotated actor token to be taken", PATIENCE, || {
        call(&ep, &opts(second), "Insert", 0).is_ok()
    });
    served_in_overlap(
        call(&ep, &opts("actor-secret-0123456789abcdef"), "Insert", 0),
        written,
        Duration::from_secs(30),
        "the previous actor token",
    );
    let e = call(&ep, &opts(second), "Info", 0).unwrap_err();
    assert_eq!(outcome::<()>(Err(e), "actor", "Info"), Outcome::Denied);
    server.assert_alive();
    let _ = std::fs::remove_dir_all(&dir);
}

/// `Checkpoint` writes only below the service's `--checkpoint-dir`: a relative name is created
/// there; `..`, an absolute path or a symbolic link out is INVALID_ARGUMENT and writes nothing.
#[test]
fn checkpoints_stay_inside_the_checkpoint_directory() {
    let dir = temp_dir("confined");
    let (root, outside) = (dir.join("root"), dir.join("outside"));
    std::fs::create_dir_all(&root).unwrap();
    std::fs::create_dir_all(&outside).unwrap();
    std::os::unix::fs::symlink(&outside, root.join("out")).unwrap();
    let server = ReplayProcess::start_with_args(
        "auth_confined",
        16,
        "",
        &["--checkpoint-dir".as_ref(), root.as_os_str()],
    );
    let ep = server.endpoint();
    let opts = ClientOptions::default();
    inserts(
        &mut GrpcTransitionSink::connect_with(&ep, &opts).unwrap(),
        1,
        5,
    );
    let mut admin = GrpcReplayAdmin::connect_with(&ep, &opts).unwrap();
    let written = admin.checkpoint("runs/a").unwrap();
    assert_eq!(written.items, 5);
    assert!(
        Path::new(&written.path).starts_with(root.join("runs/a")),
        "{}",
        written.path
    );
    let absolute = dir.join("absolute");
    for name in [
        "../outside/x",
        "runs/../../outside/y",
        absolute.to_str().unwrap(),
        "out/z",
    ] {
        let e = admin.checkpoint(name).unwrap_err();
        assert_eq!(
            code(&e),
            Some(tonic::Code::InvalidArgument),
            "{name}: {e:#}"
        );
    }
    assert_eq!(
        std::fs::read_dir(&outside).unwrap().count(),
        0,
        "nothing written outside"
    );
    assert!(!absolute.exists(), "no absolute path created");
    let _ = std::fs::remove_dir_all(&dir);
}

/// `lunar-grasp tokens` writes a token per role; the service takes them from the variables it
/// prints (`$LUNAR_GRASP_<ROLE>_TOKEN_FILE`) and holds each to its role.
#[test]
fn generated_role_tokens_work_through_the_environment() {
    let dir = temp_dir("generated");
    let tokens = || {
        Command::new(env!("CARGO_BIN_EXE_lunar-grasp"))
            .args(["tokens", "--dir"])
            .arg(&dir)
            .output()
            .unwrap()
    };
    let out = tokens();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let envs: Vec<(String, String)> = String::from_utf8(out.stdout)
        .unwrap()
        .lines()
        .filter_map(|l| l.strip_prefix("export ")?.split_once('='))
        .map(|(k, v)| (k.to_string(), v.to_string()))
        .collect();
    assert_eq!(envs.len(), 3, "{envs:?}");
    let server = ReplayProcess::start_full("auth_generated", 16, "", &[], &envs);
    let ep = server.endpoint();
    let token = |role: &str| {
        let text = std::fs::read_to_string(dir.join(format!("{role}.token"))).unwrap();
        ClientOptions::with_token(Token::new(&text).unwrap())
    };
    assert_eq!(
        outcome(call(&ep, &token("actor"), "Insert", 1), "actor", "Insert"),
        Outcome::Served
    );
    assert_eq!(
        outcome(call(&ep, &token("actor"), "Publish", 1), "actor", "Publish"),
        Outcome::Denied
    );
    assert_eq!(
        outcome(call(&ep, &token("operator"), "Info", 1), "operator", "Info"),
        Outcome::Served
    );
    assert_refused(
        GrpcReplayAdmin::connect_with(&ep, &ClientOptions::default())
            .unwrap()
            .info(),
        "Info without a token",
    );
    assert!(
        !tokens().status.success(),
        "existing token files are not overwritten"
    );
    let _ = std::fs::remove_dir_all(&dir);
}
