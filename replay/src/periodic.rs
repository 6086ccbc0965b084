//! Periodic checkpoints: every `replay.checkpoint_every_s` the buffer is written into the
//! checkpoint directory (when anything was inserted since the last write), so a crash or
//! `kill -9` loses at most that many seconds of acknowledged transitions. Each write is
//! atomic (see [`crate::checkpoint::write`]).

use std::path::PathBuf;
use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::{Context, Result};

use crate::core::Core;

/// How often the thread looks for shutdown between writes.
const POLL: Duration = Duration::from_millis(100);

/// Starts the writer thread; it ends when the core shuts down.
pub fn spawn(
    core: Arc<Core>,
    dir: PathBuf,
    every: Duration,
) -> Result<std::thread::JoinHandle<()>> {
    tracing::info!("periodic checkpoint every {every:?} into {}", dir.display());
    std::thread::Builder::new()
        .name("checkpoint".into())
        .spawn(move || run(&core, &dir, every))
        .context("spawn checkpoint thread")
}

fn run(core: &Core, dir: &std::path::Path, every: Duration) {
    // What start-up restored is on disk already; an empty new buffer needs no file.
    let mut written = if core.last_checkpoint().is_empty() {
        0
    } else {
        core.total_inserted()
    };
    let mut due = Instant::now() + every;
    while !core.is_shutdown() {
        std::thread::sleep(POLL.min(due.saturating_duration_since(Instant::now())));
        if Instant::now() < due {
            continue;
        }
        due = Instant::now() + every;
        let inserted = core.total_inserted();
        if inserted == written {
            continue;
        }
        match crate::checkpoint::write(core, dir) {
            Ok(w) => {
                written = inserted;
                tracing::info!(
                    items = w.items,
                    frames = w.frames,
                    mb = w.bytes >> 20,
                    seconds = w.seconds,
                    "periodic checkpoint written"
                );
            }
            // A full disk or similar: keep serving, try again next period.
            Err(e) => tracing::error!("periodic checkpoint into {} failed: {e:#}", dir.display()),
        }
    }
}
