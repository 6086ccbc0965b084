//! The learner binary honours SIGTERM whatever it waits on: here a replay service that went
//! away (killed while the learner waited for its warm-up transitions), which the learner would
//! otherwise wait up to 300 s for (and then fail). It must leave successfully, with its
//! checkpoint written; the test's bound is a hang guard, well below those 300 s.
//!
//! Needs the `replay` and `learner` binaries: `cargo build --release --workspace` first.

mod support;

use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use support::{wait_until, ReplayProcess};

#[test]
fn a_learner_waiting_on_a_gone_replay_service_stops_on_sigterm_with_a_checkpoint() {
    let dir = std::env::temp_dir().join(format!("lg_learner_stop_{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    let replay = ReplayProcess::start("learner_stop", 16);
    let config = concat!(env!("CARGO_MANIFEST_DIR"), "/configs/quick.toml");
    let (checkpoints, log) = (dir.join("checkpoints"), dir.join("learner.log"));
    let mut learner = Command::new(support::binary("learner"))
        .args(["train", "--config", config, "--transport", "grpc"])
        .args(["--endpoint", &replay.endpoint()])
        .arg("--checkpoint-dir")
        .arg(&checkpoints)
        .arg("--log-dir")
        .arg(dir.join("logs"))
        .env_remove(transport::auth::TOKEN_ENV)
        .env_remove(transport::auth::TOKEN_FILE_ENV)
        .env("RUST_LOG", "info")
        .env("NO_COLOR", "1")
        .stdout(Stdio::null())
        .stderr(std::fs::File::create(&log).unwrap())
        .spawn()
        .expect("learner runs");
    let logged = |what: &str| {
        std::fs::read_to_string(&log)
            .unwrap_or_default()
            .contains(what)
    };
    wait_until(
        "the learner to wait for warm-up",
        Duration::from_secs(120),
        || logged("waiting for learning_starts"),
    );
    drop(replay); // killed
    wait_until(
        "the learner to miss the replay service",
        Duration::from_secs(60),
        || logged("replay service unreachable"),
    );
    nix::sys::signal::kill(
        nix::unistd::Pid::from_raw(learner.id() as i32),
        nix::sys::signal::Signal::SIGTERM,
    )
    .unwrap();
    // Without SIGTERM it would wait out the 300 s outage: 120 s tell the two apart.
    let deadline = Instant::now() + Duration::from_secs(120);
    let status = loop {
        if let Some(s) = learner.try_wait().unwrap() {
            break s;
        }
        if Instant::now() > deadline {
            let _ = learner.kill();
            panic!(
                "the learner ignored SIGTERM for 120 s:\n{}",
                std::fs::read_to_string(&log).unwrap_or_default()
            );
        }
        std::thread::sleep(Duration::from_millis(50));
    };
    let text = std::fs::read_to_string(&log).unwrap_or_default();
    assert!(status.success(), "learner exited with {status}:\n{text}");
    assert!(text.contains("learner stopped"), "{text}");
    assert!(
        checkpoints.join("manifest.json").exists(),
        "no checkpoint at the stop in {}:\n{text}",
        checkpoints.display()
    );
    let _ = std::fs::remove_dir_all(&dir);
}
