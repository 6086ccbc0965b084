//! `lunar-grasp train`: a whole training run on this machine — the replay service, the learner
//! and N actor processes over iceoryx2 (control and status over gRPC on loopback), with a
//! progress bar; Ctrl-C stops everything in order and leaves checkpoints to resume from.

use std::net::TcpListener;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use anyhow::{bail, Context, Result};
use indicatif::{ProgressBar, ProgressStyle};
use transport::grpc::GrpcStatusClient;
use types::config::auth::{Role, RoleTokens};
use types::config::train::{TrainConfig, BEST_EVALUATION_FILE};

use crate::interrupt::Interrupt;
use crate::run_summary;
use crate::supervisor::{ProcessSpec, Supervisor};

/// Options of a local run besides its config file.
pub struct LaunchOptions {
    pub actors: Option<usize>,
    pub run_id: Option<String>,
    /// Seeds the actors, replay (`run.seed`) and the learner's initialisation (`learner.seed`).
    pub seed: Option<u64>,
    pub resume: bool,
    pub transport: String,
    pub device: String,
    pub quiet: bool,
    /// Print the end-of-run summary (`lunar-grasp experiment` prints its own table instead).
    pub summary: bool,
    /// Build the perception network first (`--build-perception`, [`crate::perception_build`]).
    pub build_perception: bool,
}

/// The `actor`, `learner` and `replay` binaries next to this one.
pub(crate) fn sibling(name: &str) -> Result<PathBuf> {
    let exe = std::env::current_exe()?;
    let path = exe.parent().context("binary has no directory")?.join(name);
    if !path.exists() {
        bail!(
            "{} not found: build the workspace first (`cargo build --release --workspace`)",
            path.display()
        );
    }
    Ok(path)
}

/// A free loopback port, so parallel runs never collide.
fn free_port() -> Result<u16> {
    Ok(TcpListener::bind("127.0.0.1:0")?.local_addr()?.port())
}

/// A local run's credentials, made fresh by each launch in `<run>/secrets/` (mode 0700, each
/// file 0600): a bearer token per role, so its gRPC endpoint serves its own processes (and
/// `lunar-grasp status --run`) only, and the shared-memory secret that seals every iceoryx2
/// message. A config that names tokens of its own (`[replay.auth]`) keeps them instead.
pub struct RunCredentials {
    dir: PathBuf,
    own_tokens: bool,
}

/// The directory of a run's credentials.
pub fn secrets_dir(run_dir: &Path) -> PathBuf {
    run_dir.join("secrets")
}

impl RunCredentials {
    fn create(run_dir: &Path, cfg: &TrainConfig) -> Result<Self> {
        use std::os::unix::fs::PermissionsExt;
        use transport::auth::Token;
        let dir = secrets_dir(run_dir);
        std::fs::create_dir_all(&dir)?;
        std::fs::set_permissions(&dir, std::fs::Permissions::from_mode(0o700))?;
        let auth = &cfg.replay.auth;
        let own_tokens = auth.token_file.is_none() && auth.roles == RoleTokens::default();
        if own_tokens {
            for role in Role::ALL {
                Token::generate()?.write(&dir.join(format!("{}.token", role.name())))?;
            }
        }
        transport::shm::RunSecret::generate()?.write(&dir.join("shm.secret"))?;
        Ok(Self { dir, own_tokens })
    }

    /// The environment of a process in `role` (the replay service: `None`, holding every
    /// role's token file).
    fn env(&self, role: Option<Role>) -> Vec<(String, String)> {
        let file = |name: &str| self.dir.join(name).display().to_string();
        let roles = match role {
            Some(r) => vec![r],
            None => Role::ALL.to_vec(),
        };
        let mut env = vec![(
            transport::shm::seal::SECRET_FILE_ENV.to_string(),
            file("shm.secret"),
        )];
        if self.own_tokens {
            for r in roles {
                env.push((r.env().0, file(&format!("{}.token", r.name()))));
            }
        }
        env
    }

    /// What the launcher's own status client presents: the operator's token.
    fn operator(&self, cfg: &TrainConfig) -> Result<transport::auth::ClientOptions> {
        match self.own_tokens {
            true => Ok(transport::auth::ClientOptions::with_token(
                transport::auth::Token::read(&self.dir.join("operator.token"), "operator token")?,
            )),
            false => transport::auth::ClientOptions::load(&cfg.replay.auth, Some(Role::Operator)),
        }
    }
}

fn specs(
    cfg_file: &Path,
    cfg: &TrainConfig,
    opts: &LaunchOptions,
    port: u16,
    credentials: &RunCredentials,
) -> Result<Vec<ProcessSpec>> {
    let endpoint = format!("http://127.0.0.1:{port}");
    let config = cfg_file.display().to_string();
    let run_dir = cfg.run_dir();
    let replay_args = vec![
        "serve".into(),
        "--config".into(),
        config.clone(),
        "--transport".into(),
        if opts.transport == "grpc" {
            "grpc".into()
        } else {
            "both".into()
        },
        "--listen".into(),
        format!("127.0.0.1:{port}"),
        "--checkpoint-dir".into(),
        run_dir
            .join("checkpoints")
            .join("replay")
            .display()
            .to_string(),
    ];
    let mut learner_args = vec![
        "train".into(),
        "--config".into(),
        config.clone(),
        "--endpoint".into(),
        endpoint.clone(),
        "--transport".into(),
        opts.transport.clone(),
        "--device".into(),
        opts.device.clone(),
    ];
    if opts.resume {
        learner_args.push("--resume".into());
    }
    if cfg.run.eval_every > 0 {
        learner_args.extend(["--await-evaluation-s".into(), "60".into()]);
    }
    let mut out = vec![
        ProcessSpec {
            name: "replay".into(),
            program: sibling("replay")?,
            args: replay_args,
            env: credentials.env(None),
            restart: false,
        },
        ProcessSpec {
            name: "learner".into(),
            program: sibling("learner")?,
            args: learner_args,
            env: credentials.env(Some(Role::Learner)),
            restart: false,
        },
    ];
    for i in 0..cfg.run.actors {
        out.push(ProcessSpec {
            name: format!("actor-{i}"),
            program: sibling("actor")?,
            args: vec![
                "--config".into(),
                config.clone(),
                "run".into(),
                "--actor-id".into(),
                i.to_string(),
                "--transport".into(),
                opts.transport.clone(),
                "--endpoint".into(),
                endpoint.clone(),
            ],
            env: credentials.env(Some(Role::Actor)),
            restart: true,
        });
    }
    if cfg.run.eval_every > 0 {
        out.push(ProcessSpec {
            name: "actor-evaluator".into(),
            program: sibling("actor")?,
            args: vec![
                "--config".into(),
                config,
                "run".into(),
                "--evaluator".into(),
                "--transport".into(),
                opts.transport.clone(),
                "--endpoint".into(),
                endpoint,
            ],
            env: credentials.env(Some(Role::Evaluator)),
            restart: true,
        });
    }
    Ok(out)
}

/// Fails when a weight file the config names is missing, naming the field: before any
/// process starts, rather than as an actor that exits at start again and again.
fn check_weight_files(cfg: &TrainConfig, built_perception: bool) -> Result<()> {
    for (field, file) in cfg.weight_files() {
        let built_later = built_perception && field == "env.vision.perception";
        if built_later || file.is_file() {
            continue;
        }
        let hint = match field {
            "env.vision.perception" => {
                " (`lunar-grasp train --build-perception` builds one; docs/operations.md)"
            }
            _ => "",
        };
        bail!("{field} = {}: no such file{hint}", file.display());
    }
    Ok(())
}

/// How a run ended.
pub struct RunEnd {
    /// The status to exit with when a signal stopped the run (130 after Ctrl-C).
    pub exit_code: Option<i32>,
    /// Processes that had to be killed at the stop.
    pub killed: Vec<String>,
}

/// Runs training to the end (or Ctrl-C), prints the end-of-run summary and says how it ended.
pub fn train(mut cfg: TrainConfig, opts: &LaunchOptions) -> Result<RunEnd> {
    let started = Instant::now();
    if let Some(n) = opts.actors {
        cfg.run.actors = n;
    }
    if let Some(id) = &opts.run_id {
        cfg.run.run_id = id.clone();
    }
    if let Some(seed) = opts.seed {
        (cfg.run.seed, cfg.learner.seed) = (seed, seed);
    }
    cfg.derive();
    types::config::Validate::validate(&cfg, "").map_err(|e| anyhow::anyhow!("{e}"))?;
    let run_dir = cfg.run_dir();
    let checkpoints = run_dir.join("checkpoints");
    if !opts.resume && checkpoints.exists() {
        bail!(
            "run `{}` already has checkpoints in {}: pass --resume to continue it, or choose another --run-id",
            cfg.run.run_id,
            checkpoints.display()
        );
    }
    let built = run_dir
        .join("perception")
        .join(crate::perception_build::PERCEPTION_FILE);
    let canonical = |p: &Path| std::fs::canonicalize(p).ok();
    let names_built = cfg.env.vision.perception.as_deref().and_then(canonical) == canonical(&built);
    if opts.resume && !opts.build_perception && built.exists() && !names_built {
        bail!(
            "run `{}` trained on the perception network it built ({}): resume it with --build-perception (its finished stages are kept) or with --config {}",
            cfg.run.run_id,
            built.display(),
            run_dir.join("config.toml").display()
        );
    }
    // The perception file of a build is checked once it is built.
    check_weight_files(&cfg, opts.build_perception)?;
    std::fs::create_dir_all(&run_dir)?;
    let interrupt = Interrupt::global()?;
    if opts.build_perception {
        let built =
            crate::perception_build::build(&cfg, &run_dir, sibling, &interrupt, opts.quiet)?;
        match built {
            Some(file) => cfg.env.vision.perception = Some(file),
            None => {
                return Ok(RunEnd {
                    exit_code: interrupt.exit_code(),
                    killed: vec![],
                })
            }
        }
    }
    let cfg_file = run_dir.join("config.toml");
    std::fs::write(&cfg_file, toml::to_string(&cfg)?).context("writing the run's config")?;
    // Before the endpoint file: whoever sees the new endpoint finds the new tokens too.
    let credentials = RunCredentials::create(&run_dir, &cfg)?;
    let port = free_port()?;
    // Tools find the run's status endpoint here (`lunar-grasp status --run DIR`).
    std::fs::write(
        run_dir.join("endpoint"),
        format!("http://127.0.0.1:{port}\n"),
    )?;
    let mut sup = Supervisor::new(&run_dir.join("logs"))?;
    for spec in specs(&cfg_file, &cfg, opts, port, &credentials)? {
        sup.start(spec)?;
    }
    let total = cfg.learner.total_timesteps;
    let bar = if opts.quiet {
        ProgressBar::hidden()
    } else {
        ProgressBar::new(total)
    };
    bar.set_style(
        ProgressStyle::with_template("{elapsed_precise} [{bar:30}] {pos}/{len} env steps {msg}")?
            .progress_chars("=> "),
    );
    let header = format!(
        "run {} in {} ({} actors; logs in {}/logs; status: lunar-grasp status --endpoint http://127.0.0.1:{port})",
        cfg.run.run_id,
        run_dir.display(),
        cfg.run.actors,
        run_dir.display()
    );
    // A hidden bar (quiet, or no terminal) drops its lines: print them directly then.
    let say = |line: &str| match bar.is_hidden() {
        true => eprintln!("{line}"),
        false => bar.println(line),
    };
    say(&header);
    let client = credentials.operator(&cfg)?;
    let mut status = GrpcStatusClient::connect_with(&format!("http://127.0.0.1:{port}"), &client)?;
    let mut last_poll = Instant::now() - Duration::from_secs(5);
    // Without a terminal (a pipe, nohup, CI) the bar is hidden: a progress line every 10 s.
    let plain_progress = !opts.quiet && !std::io::IsTerminal::is_terminal(&std::io::stderr());
    let mut last_line = Instant::now();
    let mut counters = run_summary::Counters::default();
    let outcome = loop {
        if interrupt.requested() {
            say(&format!(
                "stopping ({}): actors, learner, replay; checkpoints are written (again: kill everything now)",
                interrupt.name()
            ));
            break Ok(());
        }
        match sup.poll() {
            Ok(()) => {}
            Err(f) if f.name == "learner" && f.status.success() => break Ok(()),
            Err(f) => {
                break Err(anyhow::anyhow!(
                    "{} exited with {} (see its log)",
                    f.name,
                    f.status
                ))
            }
        }
        if last_poll.elapsed() >= Duration::from_secs(1) {
            last_poll = Instant::now();
            if let Ok(s) = status.get() {
                counters = run_summary::Counters {
                    env_steps: s.global_env_steps,
                    gradient_steps: s.gradient_steps,
                };
                let fields = format!(
                    "| {} grad steps | ep_rew {:.1} | success {:.2} | reach {:.2} | {} actors",
                    s.gradient_steps,
                    s.mean_reward,
                    s.success_rate,
                    s.stage_rates.map(|r| r.reach).unwrap_or(0.0),
                    s.actors.len()
                );
                if plain_progress && last_line.elapsed() >= Duration::from_secs(10) {
                    last_line = Instant::now();
                    let t = started.elapsed().as_secs();
                    eprintln!(
                        "{:02}:{:02}:{:02} {}/{total} env steps {fields}",
                        t / 3600,
                        t / 60 % 60,
                        t % 60,
                        s.global_env_steps.min(total)
                    );
                }
                bar.set_position(s.global_env_steps.min(total));
                bar.set_message(fields);
            }
        }
        std::thread::sleep(Duration::from_millis(100));
    };
    // Clients first (a stopping actor gives up a send the rate limiter holds back), then the
    // learner (its checkpoint at the interrupt), then replay (its checkpoint).
    let hurry = || interrupt.forced();
    let mut killed = sup.stop(&["actor"], Duration::from_secs(10), &hurry);
    killed.extend(sup.stop(&["learner"], Duration::from_secs(120), &hurry));
    killed.extend(sup.stop(&["replay"], Duration::from_secs(60), &hurry));
    bar.finish_and_clear();
    outcome?;
    let end = RunEnd {
        exit_code: interrupt.exit_code(),
        killed,
    };
    if interrupt.forced() {
        eprintln!(
            "run {} killed ({} twice): checkpoints as of the last periodic ones in {}/checkpoints",
            cfg.run.run_id,
            interrupt.name(),
            run_dir.display()
        );
        return Ok(end);
    }
    if !end.killed.is_empty() {
        eprintln!(
            "run {}: {} did not stop within the grace period and had to be killed (see logs in {}/logs)",
            cfg.run.run_id,
            end.killed.join(", "),
            run_dir.display()
        );
    }
    if interrupt.requested() {
        eprintln!(
            "run {} stopped: checkpoints in {}/checkpoints; continue with --resume",
            cfg.run.run_id,
            run_dir.display()
        );
    } else if opts.summary {
        let read = |file: std::path::PathBuf| -> Option<serde_json::Value> {
            serde_json::from_str(&std::fs::read_to_string(file).ok()?).ok()
        };
        let final_eval = read(run_dir.join("final_eval.json"));
        let best = cfg
            .run
            .save_best
            .then(|| read(cfg.best_policy_dir().join(BEST_EVALUATION_FILE)))
            .flatten();
        let random = final_eval
            .as_ref()
            .and_then(|e| run_summary::random_baseline(&sibling("actor").ok()?, &cfg_file, e));
        print!(
            "{}",
            run_summary::render(
                &run_dir,
                &cfg.run.run_id,
                &cfg_file,
                started.elapsed(),
                counters,
                run_summary::Reports {
                    final_eval: final_eval.as_ref(),
                    random: random.as_ref(),
                    best: best.as_ref(),
                },
            )
        );
    }
    Ok(end)
}
