//! The whole system on one host: `lunar-grasp train` starts replay, learner, two actors and
//! the evaluator over iceoryx2; training status over gRPC must show env and gradient steps
//! advancing and both actors; the run ends with checkpoints, metrics, an evaluation and the
//! best evaluation's policy and every evaluated one; a SIGTERM'd run resumes with the learner's counters intact.

use std::path::{Path, PathBuf};
use std::process::{Child, Command};
use std::time::{Duration, Instant};

use transport::auth::{ClientOptions, Token};
use transport::grpc::GrpcStatusClient;

const CONFIG: &str = r#"
[run]
actors = 2
eval_every = 300
eval_episodes = 2
eval_protocol = "final"
save_best = true
save_evaluated = true
checkpoint_every = 20
log_every = 100

[learner]
total_timesteps = 700
learning_starts = 120
buffer_size = 1000
batch_size = 8
gradient_steps = 4
learning_rate = 3e-4
lr_schedule = "constant"
tau = 0.005
net_arch = [32, 32]

[env.physics]
max_episode_steps = 20

[env.rocks]
count = 1
"#;

fn scratch(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("lg-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

/// `resume` also captures the launcher's output (the end-of-run summary).
fn launch(dir: &Path, run_id: &str, resume: bool) -> Child {
    std::fs::write(dir.join("run.toml"), CONFIG).unwrap();
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_lunar-grasp"));
    cmd.current_dir(dir).args([
        "train", "--quiet", "--config", "run.toml", "--run-id", run_id,
    ]);
    if resume {
        cmd.arg("--resume")
            .stdout(std::process::Stdio::piped())
            .stderr(std::process::Stdio::piped());
    }
    cmd.spawn().expect("lunar-grasp runs")
}

/// The status endpoint the launcher wrote into the run directory.
fn endpoint(dir: &Path, run_id: &str) -> Option<String> {
    let text = std::fs::read_to_string(dir.join("runs").join(run_id).join("endpoint")).ok()?;
    Some(text.trim().to_string())
}

/// A status client holding the run's operator token (the launcher writes it).
fn operator(dir: &Path, run_id: &str, ep: &str) -> GrpcStatusClient {
    let file = dir.join("runs").join(run_id).join("secrets/operator.token");
    let token = wait_for("the run's operator token", Duration::from_secs(30), || {
        Token::read(&file, "operator token").ok()
    });
    GrpcStatusClient::connect_with(ep, &ClientOptions::with_token(token)).unwrap()
}

/// The launcher's credentials are its user's alone, and so is iceoryx2's shared memory: no file
/// of theirs may be read by the group or others.
fn credentials_and_shared_memory_are_private(run: &Path) {
    use std::os::unix::fs::PermissionsExt;
    let mode = |p: &Path| std::fs::metadata(p).unwrap().permissions().mode() & 0o777;
    assert_eq!(mode(&run.join("secrets")), 0o700);
    let mut files: Vec<PathBuf> = ["actor", "evaluator", "learner", "operator"]
        .iter()
        .map(|r| run.join(format!("secrets/{r}.token")))
        .chain([run.join("secrets/shm.secret")])
        .collect();
    let shm: Vec<PathBuf> = std::fs::read_dir("/dev/shm")
        .unwrap()
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| {
            p.file_name()
                .unwrap()
                .to_string_lossy()
                .starts_with("iox2_")
        })
        // iceoryx2's global node counter is world-writable by design (it numbers the nodes of
        // every user); it holds that counter and nothing of any run.
        .filter(|p| {
            let global = p.to_string_lossy().ends_with(".global_mgmt");
            assert!(
                !global || std::fs::metadata(p).unwrap().len() <= 64,
                "{}",
                p.display()
            );
            !global
        })
        .collect();
    assert!(!shm.is_empty(), "no iceoryx2 shared memory under /dev/shm");
    files.extend(shm);
    for f in files {
        assert_eq!(
            mode(&f) & 0o077,
            0,
            "{} is mode {:o}",
            f.display(),
            mode(&f)
        );
    }
}

fn wait_for<T>(what: &str, timeout: Duration, mut f: impl FnMut() -> Option<T>) -> T {
    let start = Instant::now();
    loop {
        if let Some(v) = f() {
            return v;
        }
        assert!(start.elapsed() < timeout, "timed out waiting for {what}");
        std::thread::sleep(Duration::from_millis(250));
    }
}

/// Everything a captured pipe of an exited child holds.
fn read_all(pipe: Option<impl std::io::Read>) -> String {
    let mut text = String::new();
    pipe.expect("captured").read_to_string(&mut text).unwrap();
    text
}

/// The summary's final evaluation table has a complete `policy` and `random` row: a report
/// that failed (the random baseline's `actor eval --random`, say) shows as `-` cells.
fn final_table_is_complete(out: &str) {
    let mut lines = out
        .lines()
        .skip_while(|l| !l.starts_with("final evaluation ("));
    assert!(lines.next().is_some(), "no final evaluation table:\n{out}");
    let header = lines.next().unwrap_or_default();
    assert!(
        header.contains("success"),
        "table header `{header}`:\n{out}"
    );
    // success, mean reward, reach, touch, grasp, lift
    let columns = 6;
    let rows: Vec<&str> = lines.take_while(|l| l.starts_with("  ")).collect();
    for label in ["policy", "random"] {
        let row = rows
            .iter()
            .find(|r| r.split_whitespace().next() == Some(label))
            .unwrap_or_else(|| panic!("final evaluation table has no `{label}` row:\n{out}"));
        // Each cell is `value [lo, hi]`; a missing report or estimate is a lone `-`.
        let cells: Vec<&str> = row.split_whitespace().skip(1).collect();
        assert!(
            !cells.contains(&"-") && cells.len() == 3 * columns,
            "the `{label}` row of the final evaluation table is incomplete (`-` cells: its \
             report is missing or lacks estimates): `{row}`\n{out}"
        );
    }
}

fn sigterm(child: &Child) {
    nix::sys::signal::kill(
        nix::unistd::Pid::from_raw(child.id() as i32),
        nix::sys::signal::Signal::SIGTERM,
    )
    .unwrap();
}

#[test]
fn local_run_trains_evaluates_checkpoints_and_resumes() {
    let bin_dir = PathBuf::from(env!("CARGO_BIN_EXE_lunar-grasp"))
        .parent()
        .unwrap()
        .to_path_buf();
    for b in ["actor", "learner", "replay"] {
        assert!(
            bin_dir.join(b).exists(),
            "{b} binary missing: run `cargo build --release --workspace` first"
        );
    }
    let dir = scratch("local-run");
    let mut child = launch(&dir, "e2e", false);
    let ep = wait_for("the replay service", Duration::from_secs(60), || {
        endpoint(&dir, "e2e")
    });
    let mut status = operator(&dir, "e2e", &ep);
    let first = wait_for("env steps", Duration::from_secs(60), || {
        status.get().ok().filter(|s| s.global_env_steps > 0)
    });
    // The run's endpoint serves its own processes only: no token, or a made-up one, is refused.
    let made_up = ClientOptions::with_token(Token::generate().unwrap());
    for (who, opts) in [
        ("no token", ClientOptions::default()),
        ("a made-up token", made_up),
    ] {
        let e = GrpcStatusClient::connect_with(&ep, &opts)
            .unwrap()
            .get()
            .unwrap_err();
        let code = e.downcast_ref::<tonic::Status>().map(|s| s.code());
        assert_eq!(code, Some(tonic::Code::Unauthenticated), "{who}: {e:?}");
    }
    credentials_and_shared_memory_are_private(&dir.join("runs/e2e"));
    let cli = Command::new(env!("CARGO_BIN_EXE_lunar-grasp"))
        .current_dir(&dir)
        .args(["status", "--run", "runs/e2e", "--json"])
        .env_remove(transport::auth::TOKEN_ENV)
        .env_remove(transport::auth::TOKEN_FILE_ENV)
        .output()
        .unwrap();
    assert!(
        cli.status.success(),
        "{}",
        String::from_utf8_lossy(&cli.stderr)
    );
    // The first answer may already show a trained run: wait for the env steps to advance too.
    let trained = wait_for(
        "gradient steps, two actors and env steps advancing",
        Duration::from_secs(180),
        || {
            status.get().ok().filter(|s| {
                s.gradient_steps > 0
                    && s.actors.len() == 2
                    && s.policy_version > 0
                    && s.global_env_steps > first.global_env_steps
            })
        },
    );
    assert!(trained.episodes > 0);

    // Stop mid-run: checkpoints are written on SIGTERM; the status says a signal stopped it.
    sigterm(&child);
    let exit = child.wait().unwrap();
    assert_eq!(
        exit.code(),
        Some(128 + nix::sys::signal::Signal::SIGTERM as i32),
        "launcher exit {exit}"
    );
    let ckpt = dir.join("runs/e2e/checkpoints/learner/manifest.json");
    let manifest: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&ckpt).unwrap()).unwrap();
    let updates_at_stop = manifest["n_updates"].as_u64().unwrap();
    assert!(updates_at_stop > 0);

    // Resume: the learner continues from its counters and the run finishes.
    let mut child = launch(&dir, "e2e", true);
    let ep = wait_for("the restarted run", Duration::from_secs(60), || {
        endpoint(&dir, "e2e").filter(|e| *e != ep)
    });
    let mut status = operator(&dir, "e2e", &ep);
    let resumed = wait_for("the resumed learner", Duration::from_secs(120), || {
        status.get().ok().filter(|s| s.gradient_steps > 0)
    });
    assert!(
        resumed.gradient_steps >= updates_at_stop,
        "{} < {updates_at_stop}",
        resumed.gradient_steps
    );
    let exit = wait_for("the run to finish", Duration::from_secs(300), || {
        child.try_wait().unwrap()
    });
    let out = read_all(child.stdout.take());
    let err = read_all(child.stderr.take());
    assert!(exit.success(), "launcher exit {exit}: {err}");
    // A normal end: the summary with the final evaluation beside the random policy, and no
    // process had to be killed.
    for want in [
        "final evaluation",
        "policy ",
        "random ",
        "policy export:",
        "best policy:   runs/e2e/checkpoints/best/policy.safetensors",
        "next:",
    ] {
        assert!(out.contains(want), "no `{want}` in the summary:\n{out}");
    }
    assert!(!err.contains("did not stop in time"), "{err}");
    final_table_is_complete(&out);

    let run = dir.join("runs/e2e");
    assert!(run.join("checkpoints/learner/policy.safetensors").exists());
    let csv = std::fs::read_to_string(run.join("tb/progress.csv")).unwrap();
    assert!(csv.lines().count() > 2, "{csv}");
    let has_events = std::fs::read_dir(run.join("tb")).unwrap().any(|e| {
        e.unwrap()
            .file_name()
            .to_string_lossy()
            .starts_with("events.out.tfevents")
    });
    assert!(has_events);
    let evals = csv.lines().skip(1).filter(|l| {
        let header: Vec<&str> = csv.lines().next().unwrap().split(',').collect();
        let col = header
            .iter()
            .position(|h| *h == "eval/success_rate")
            .unwrap();
        l.split(',').nth(col).is_some_and(|v| !v.is_empty())
    });
    assert!(evals.count() >= 1, "no evaluation logged: {csv}");

    // The best evaluation's weights (`run.save_best`) load in a plain `actor eval`.
    let best: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(run.join("checkpoints/best/evaluation.json")).unwrap(),
    )
    .unwrap();
    assert_eq!(best["protocol"], "final");
    assert!(
        best["at_timesteps"].as_u64().is_some_and(|at| at > 0),
        "{best}"
    );
    let eval = |extra: &[&str]| {
        let out = Command::new(bin_dir.join("actor"))
            .current_dir(&dir)
            .args(["--config", "run.toml", "eval", "--checkpoint"])
            .arg(run.join("checkpoints/best"))
            .args(["--episodes", "2", "--json"])
            .args(extra)
            .output()
            .unwrap();
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert!(out.status.success(), "{stderr}");
        serde_json::from_slice::<serde_json::Value>(&out.stdout).unwrap()
    };
    let deterministic = eval(&[]);
    assert_eq!(deterministic["deterministic"], true);
    let steps_by_stage = deterministic["actions_by_stage"].as_array().unwrap().iter();
    let steps: u64 = steps_by_stage
        .map(|s| s[1]["steps"].as_u64().unwrap())
        .sum();
    assert!(steps >= 2, "every step is summarised: {deterministic}");
    // Sampled actions (`--stochastic`) are seeded: the same seed, the same episodes.
    let (a, b) = (eval(&["--stochastic"]), eval(&["--stochastic"]));
    assert_eq!(a["deterministic"], false);
    assert_eq!(a["mean_reward"], b["mean_reward"]);
    // Every evaluated export is kept (`run.save_evaluated`), the best one among them.
    let evaluated: Vec<PathBuf> = std::fs::read_dir(run.join("checkpoints/evaluated"))
        .unwrap()
        .map(|e| e.unwrap().path())
        .collect();
    let at = |dir: &Path| {
        let text = std::fs::read_to_string(dir.join("evaluation.json")).unwrap();
        serde_json::from_str::<serde_json::Value>(&text).unwrap()["at_timesteps"].clone()
    };
    assert!(!evaluated.is_empty());
    assert!(
        evaluated.iter().any(|d| at(d) == best["at_timesteps"]),
        "{evaluated:?}"
    );
    let _ = std::fs::remove_dir_all(&dir);
}

/// Ctrl-C the way a shell delivers it: the launcher runs in a pseudo-terminal (`script`) and
/// ^C is typed into it, so the terminal signals its foreground process group. Only the
/// launcher is in it (the children have their own groups); it stops them in order, the
/// learner writes its checkpoint at the interrupt, and the run ends within 10 s with status
/// 130 and no error line, leaving no process behind.
#[test]
fn ctrl_c_in_a_terminal_stops_the_run_in_order_with_status_130() {
    use std::io::Write;
    use std::process::Stdio;
    if Command::new("script").arg("--version").output().is_err() {
        panic!("`script` (util-linux) is needed for the pseudo-terminal");
    }
    let dir = scratch("pty");
    std::fs::write(dir.join("run.toml"), CONFIG.replace("700", "100000")).unwrap();
    let launcher = env!("CARGO_BIN_EXE_lunar-grasp");
    let mut child = Command::new("script")
        .current_dir(&dir)
        .args(["-qefc"])
        .arg(format!(
            "exec {launcher} train --config run.toml --run-id pty --transport iceoryx2"
        ))
        .arg("/dev/null")
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("script runs");
    let ep = wait_for("the replay service", Duration::from_secs(60), || {
        endpoint(&dir, "pty")
    });
    let mut status = operator(&dir, "pty", &ep);
    wait_for("gradient steps", Duration::from_secs(180), || {
        status.get().ok().filter(|s| s.gradient_steps > 0)
    });
    let mut tty = child.stdin.take().unwrap();
    tty.write_all(b"\x03").unwrap();
    tty.flush().unwrap();
    let typed = Instant::now();
    let exit = wait_for("the run to stop", Duration::from_secs(30), || {
        child.try_wait().unwrap()
    });
    let took = typed.elapsed();
    drop(tty);
    let out = read_all(child.stdout.take());
    assert!(
        took <= Duration::from_secs(10),
        "stopped after {took:?}:\n{out}"
    );
    assert_eq!(exit.code(), Some(130), "{out}");
    assert!(out.contains("stopping (Ctrl-C)"), "{out}");
    assert!(out.contains("continue with --resume"), "{out}");
    for bad in ["Error", "did not stop", "killed"] {
        assert!(!out.contains(bad), "`{bad}` in:\n{out}");
    }
    let manifest: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(dir.join("runs/pty/checkpoints/learner/manifest.json")).unwrap(),
    )
    .unwrap();
    assert!(manifest["n_updates"].as_u64().unwrap() > 0);
    assert!(dir.join("runs/pty/checkpoints/replay").exists());
    let left = Command::new("pgrep")
        .args(["-f", "runs/pty/config.toml"])
        .output()
        .unwrap();
    assert!(
        left.stdout.is_empty(),
        "left running: {}",
        String::from_utf8_lossy(&left.stdout)
    );
    let _ = std::fs::remove_dir_all(&dir);
}

/// The table check itself, on the summary's format: a complete table passes, a `-` row fails.
#[test]
fn final_table_check_rejects_a_row_with_dash_cells() {
    let cell = "0.50 [0.10, 0.90]";
    let row = |label: &str, c: &str| format!("  {label:<8} {}", [c; 6].join("  "));
    let table = |random: String| {
        format!(
            "run e2e finished in 0.5 min: 700 env steps, 2000 gradient steps\n\
             final evaluation (2 episodes, seeds 1000000.., protocol final, at 600 env steps; 95% CIs):\n\
             \x20          success             mean reward\n{}\n{random}\npolicy export: x\n",
            row("policy", "-1.00 [-2.00, -0.50]")
        )
    };
    final_table_is_complete(&table(row("random", cell)));
    let failed = std::panic::catch_unwind(|| final_table_is_complete(&table(row("random", "-"))));
    let msg = *failed
        .expect_err("a `-` row passed")
        .downcast::<String>()
        .unwrap();
    assert!(msg.contains("the `random` row"), "{msg}");
    let failed = std::panic::catch_unwind(|| final_table_is_complete(&table(String::new())));
    let msg = *failed
        .expect_err("a missing row passed")
        .downcast::<String>()
        .unwrap();
    assert!(msg.contains("no `random` row"), "{msg}");
}
