//! Token rotation without a restart: the service re-reads each credential's token file when
//! the file changes (checked every [`POLL`]) or at once on SIGHUP, takes a new valid token and
//! keeps accepting the previous one for `replay.auth.rotation_overlap_s`, so clients can be
//! restarted with the new token without a gap. A file that holds no valid token (or another
//! credential's) is reported and ignored: the current token stays.

use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use super::{ServerAuth, Token};

/// How often the token files are read again.
pub const POLL: Duration = Duration::from_secs(2);

/// Starts the watcher of `files` (credential name, token file); it ends once `stopped`.
pub fn watch(
    auth: ServerAuth,
    files: Vec<(&'static str, PathBuf)>,
    overlap: Duration,
    stopped: impl Fn() -> bool + Send + 'static,
) -> anyhow::Result<std::thread::JoinHandle<()>> {
    let hangup = Arc::new(AtomicBool::new(false));
    signal_hook::flag::register(signal_hook::consts::SIGHUP, hangup.clone())?;
    for (name, path) in &files {
        tracing::info!(credential = name, file = %path.display(), ?overlap, "auth token rotation: on SIGHUP or when the file changes");
    }
    Ok(std::thread::Builder::new()
        .name("token-rotation".into())
        .spawn(move || {
            let mut last_read = Instant::now();
            let mut last_error = vec![String::new(); files.len()];
            while !stopped() {
                std::thread::sleep(Duration::from_millis(50));
                let signalled = hangup.swap(false, Ordering::Relaxed);
                if !signalled && last_read.elapsed() < POLL {
                    continue;
                }
                last_read = Instant::now();
                for ((name, path), last_error) in files.iter().zip(&mut last_error) {
                    let field = format!("the {name} token file");
                    let rotated = Token::read(path, &field)
                        .map_err(|e| format!("{e:#}"))
                        .and_then(|token| auth.rotate(name, token, overlap));
                    match rotated {
                        Ok(changed) => {
                            last_error.clear();
                            if changed {
                                tracing::info!(
                                    credential = name,
                                    file = %path.display(),
                                    "auth token rotated; the previous one is accepted for {overlap:?}"
                                );
                            }
                        }
                        Err(e) if e != *last_error => {
                            tracing::warn!(credential = name, "auth token not rotated, the current one stays: {e}");
                            *last_error = e;
                        }
                        Err(_) => {}
                    }
                }
            }
        })?)
}
