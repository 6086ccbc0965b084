//! Starts the training processes of a local run, each in a process group of its own (a
//! terminal's Ctrl-C reaches only the launcher), keeps their logs, restarts crashed actors with
//! backoff, and stops everything in order (SIGTERM, then SIGKILL after a grace period or when
//! told to hurry).

use std::fs::File;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use anyhow::Context;
use nix::sys::prctl;
use nix::sys::signal::{killpg, Signal};
use nix::unistd::Pid;
use types::backoff::Backoff;

/// What to start: a program with its arguments; `restart` for processes whose crash the run
/// survives (actors).
#[derive(Clone, Debug)]
pub struct ProcessSpec {
    pub name: String,
    pub program: PathBuf,
    pub args: Vec<String>,
    /// Environment variables set for it (beside the launcher's own).
    pub env: Vec<(String, String)>,
    pub restart: bool,
}

struct Running {
    spec: ProcessSpec,
    child: Option<Child>,
    restarts: u32,
    /// Waits before restarts: 1, 2, 4 .. 30 s.
    backoff: Backoff,
    next_start: Option<Instant>,
}

/// The processes of one run.
pub struct Supervisor {
    log_dir: PathBuf,
    procs: Vec<Running>,
}

/// A process that is not restartable exited; the run cannot go on.
#[derive(Debug)]
pub struct Fatal {
    pub name: String,
    pub status: std::process::ExitStatus,
}

fn spawn(spec: &ProcessSpec, log_dir: &Path) -> anyhow::Result<Child> {
    let log = File::options()
        .create(true)
        .append(true)
        .open(log_dir.join(format!("{}.log", spec.name)))
        .with_context(|| format!("opening log of {}", spec.name))?;
    use std::os::unix::process::CommandExt;
    let mut cmd = Command::new(&spec.program);
    // SAFETY: prctl(2) only, between fork and exec: a child gets SIGTERM (and writes its
    // checkpoint) if the launcher dies without stopping it.
    unsafe {
        cmd.pre_exec(|| Ok(prctl::set_pdeathsig(Signal::SIGTERM)?));
    }
    cmd.args(&spec.args)
        .envs(spec.env.iter().cloned())
        .process_group(0)
        .stdin(Stdio::null())
        .stdout(log.try_clone()?)
        .stderr(log)
        .spawn()
        .with_context(|| format!("starting {} ({})", spec.name, spec.program.display()))
}

/// Signals the child's process group (it leads one: everything it started gets it too); a
/// group already gone (ESRCH) is no error.
fn signal(child: &Child, sig: Signal) {
    let _ = killpg(Pid::from_raw(child.id() as i32), sig);
}

fn kill(child: &mut Child) {
    signal(child, Signal::SIGKILL);
    let _ = child.wait();
}

impl Supervisor {
    pub fn new(log_dir: &Path) -> anyhow::Result<Self> {
        std::fs::create_dir_all(log_dir)?;
        Ok(Self {
            log_dir: log_dir.to_path_buf(),
            procs: Vec::new(),
        })
    }

    pub fn start(&mut self, spec: ProcessSpec) -> anyhow::Result<()> {
        tracing::info!(name = %spec.name, "starting");
        let child = spawn(&spec, &self.log_dir)?;
        self.procs.push(Running {
            spec,
            child: Some(child),
            restarts: 0,
            backoff: Backoff::new(Duration::from_secs(1), Duration::from_secs(30)),
            next_start: None,
        });
        Ok(())
    }

    /// Reaps exited processes and restarts the restartable ones (backoff 1, 2, 4 .. 30 s).
    /// Returns the first non-restartable process that exited.
    pub fn poll(&mut self) -> Result<(), Fatal> {
        for p in &mut self.procs {
            if let Some(child) = &mut p.child {
                if let Ok(Some(status)) = child.try_wait() {
                    p.child = None;
                    if !p.spec.restart {
                        return Err(Fatal {
                            name: p.spec.name.clone(),
                            status,
                        });
                    }
                    let backoff = p.backoff.next_wait();
                    tracing::warn!(name = %p.spec.name, %status, ?backoff, "process exited; restarting");
                    p.next_start = Some(Instant::now() + backoff);
                }
            } else if p.next_start.is_some_and(|t| Instant::now() >= t) {
                p.next_start = None;
                p.restarts += 1;
                match spawn(&p.spec, &self.log_dir) {
                    Ok(child) => p.child = Some(child),
                    Err(e) => tracing::error!(name = %p.spec.name, "restart failed: {e:#}"),
                }
            }
        }
        Ok(())
    }

    /// Number of processes currently running.
    #[cfg(test)]
    pub fn running(&self) -> usize {
        self.procs.iter().filter(|p| p.child.is_some()).count()
    }

    /// Stops processes whose names start with each prefix in turn (e.g. actors first, then the
    /// learner, then replay), SIGTERM first and SIGKILL after `grace`, or at once when `hurry`
    /// says so. Returns the names of the processes that had to be killed.
    pub fn stop(
        &mut self,
        order: &[&str],
        grace: Duration,
        hurry: &dyn Fn() -> bool,
    ) -> Vec<String> {
        let mut killed = Vec::new();
        for prefix in order {
            let group: Vec<&mut Running> = self
                .procs
                .iter_mut()
                .filter(|p| p.spec.name.starts_with(prefix))
                .collect();
            for p in &group {
                if let Some(c) = &p.child {
                    signal(c, Signal::SIGTERM);
                }
            }
            let deadline = Instant::now() + grace;
            for p in group {
                p.next_start = None;
                if let Some(mut c) = p.child.take() {
                    loop {
                        match c.try_wait() {
                            Ok(Some(_)) => break,
                            _ if hurry() || Instant::now() >= deadline => {
                                if !hurry() {
                                    tracing::warn!(name = %p.spec.name, "did not stop in time; killing");
                                }
                                kill(&mut c);
                                killed.push(p.spec.name.clone());
                                break;
                            }
                            _ => std::thread::sleep(Duration::from_millis(50)),
                        }
                    }
                }
            }
        }
        killed
    }
}

impl Drop for Supervisor {
    fn drop(&mut self) {
        for p in &mut self.procs {
            if let Some(c) = &mut p.child {
                kill(c);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sh(name: &str, script: &str, restart: bool) -> ProcessSpec {
        ProcessSpec {
            name: name.into(),
            program: "/bin/sh".into(),
            args: vec!["-c".into(), script.into()],
            env: Vec::new(),
            restart,
        }
    }

    /// Polls `done` until it holds; the deadline only guards against a hang.
    fn wait_until(what: &str, mut done: impl FnMut() -> bool) {
        let deadline = Instant::now() + Duration::from_secs(60);
        while !done() {
            assert!(Instant::now() < deadline, "timed out waiting for {what}");
            std::thread::sleep(Duration::from_millis(20));
        }
    }

    #[test]
    fn crashed_restartable_process_comes_back_and_fatal_exit_is_reported() {
        let dir = std::env::temp_dir().join(format!("supervisor-test-{}", std::process::id()));
        let mut sup = Supervisor::new(&dir).unwrap();
        sup.start(sh("actor-0", "echo started; exit 3", true))
            .unwrap();
        sup.start(sh("learner", "sleep 30", false)).unwrap();
        let log = |name: &str| std::fs::read_to_string(dir.join(name)).unwrap_or_default();
        wait_until("the actor's restart", || {
            sup.poll().unwrap();
            log("actor-0.log").matches("started").count() >= 2
        });
        // Both end on SIGTERM: none is killed however long they take.
        assert!(sup
            .stop(&["actor", "learner"], Duration::from_secs(60), &|| false)
            .is_empty());
        assert_eq!(sup.running(), 0);
        // One that ignores SIGTERM (it says so once the trap is set) is killed after the grace
        // period, or at once when hurried; were it not, `sleep 30` would end it unkilled.
        let stubborn = sh("learner", "trap '' TERM; echo trapped; sleep 30", false);
        sup.start(stubborn.clone()).unwrap();
        wait_until("the trap", || {
            log("learner.log").matches("trapped").count() >= 1
        });
        assert_eq!(
            sup.stop(&["learner"], Duration::from_millis(300), &|| false),
            ["learner"]
        );
        sup.start(stubborn).unwrap();
        wait_until("the trap", || {
            log("learner.log").matches("trapped").count() >= 2
        });
        assert_eq!(
            sup.stop(&["learner"], Duration::from_secs(60), &|| true),
            ["learner"]
        );
        sup.start(sh("replay", "exit 7", false)).unwrap();
        let mut fatal = None;
        wait_until("the fatal exit", || {
            fatal = sup.poll().err();
            fatal.is_some()
        });
        let fatal = fatal.unwrap();
        assert_eq!(fatal.name, "replay");
        assert_eq!(fatal.status.code(), Some(7));
        let _ = std::fs::remove_dir_all(&dir);
    }
}
