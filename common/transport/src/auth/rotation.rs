//! Token rotation and revocation without a restart: the service re-reads each credential's
//! token file every [`POLL`] and at once on SIGHUP. A new valid token is taken, the previous
//! one still accepted for `replay.auth.rotation_overlap_s`, so clients can be restarted with
//! the new token without a gap. A deleted or emptied file revokes the credential: its tokens
//! are refused until a valid token is written to the file again. A file that holds no valid
//! token (or another credential's) is reported and ignored: the current token stays.
//!
//! SIGHUP never ends a process of the project: every binary calls [`handle_sighup`] first.

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, AtomicUsize, Ordering};
use std::sync::OnceLock;
use std::time::{Duration, Instant};

use super::{ServerAuth, Token};

/// How often the token files are read again.
pub const POLL: Duration = Duration::from_secs(2);

/// A file found deleted or empty is read again after this long before the credential is
/// revoked: a file rewritten in place (truncated, then written) is not taken for a revocation.
const CONFIRM: Duration = Duration::from_millis(100);

/// SIGHUPs received since [`handle_sighup`]; each watcher reads its files on a new one.
static HANGUPS: AtomicU64 = AtomicU64::new(0);
/// Watchers running (none: a SIGHUP has nothing to reload).
static WATCHERS: AtomicUsize = AtomicUsize::new(0);

/// Handles SIGHUP, whose default would end the process, for good: each one makes the token
/// watchers read their files at once, or is logged as having nothing to reload (a token from
/// an environment variable, a client). Idempotent; binaries call it before anything else.
pub fn handle_sighup() -> anyhow::Result<()> {
    static INSTALLED: OnceLock<Result<(), String>> = OnceLock::new();
    INSTALLED
        .get_or_init(|| {
            let mut signals = signal_hook::iterator::Signals::new([signal_hook::consts::SIGHUP])
                .map_err(|e| e.to_string())?;
            std::thread::Builder::new()
                .name("sighup".into())
                .spawn(move || {
                    for _ in signals.forever() {
                        HANGUPS.fetch_add(1, Ordering::SeqCst);
                        match WATCHERS.load(Ordering::SeqCst) {
                            0 => tracing::warn!(
                                "SIGHUP: nothing to reload (no token file is watched)"
                            ),
                            _ => tracing::info!("SIGHUP: reading the token files again"),
                        }
                    }
                })
                .map(drop)
                .map_err(|e| e.to_string())
        })
        .clone()
        .map_err(|e| anyhow::anyhow!("installing the SIGHUP handler: {e}"))
}

/// What a token file holds now.
enum Contents {
    Token(Token),
    /// Deleted or emptied (how): the credential is revoked.
    Revoked(&'static str),
    /// Unreadable, or no valid token: nothing changes.
    Unusable(String),
}

fn contents(path: &Path, field: &str) -> Contents {
    let read = || match std::fs::read_to_string(path) {
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Contents::Revoked("deleted"),
        Err(e) => Contents::Unusable(format!("{field} {}: {e}", path.display())),
        Ok(text) if text.trim().is_empty() => Contents::Revoked("emptied"),
        Ok(text) => match Token::new(&text) {
            Ok(token) => Contents::Token(token),
            Err(e) => Contents::Unusable(format!("{field} {}: {e:#}", path.display())),
        },
    };
    match read() {
        Contents::Revoked(_) => {
            std::thread::sleep(CONFIRM);
            read()
        }
        c => c,
    }
}

/// Starts the watcher of `files` (credential name, token file); it ends once `stopped`.
pub fn watch(
    auth: ServerAuth,
    files: Vec<(&'static str, PathBuf)>,
    overlap: Duration,
    stopped: impl Fn() -> bool + Send + 'static,
) -> anyhow::Result<std::thread::JoinHandle<()>> {
    handle_sighup()?;
    for (name, path) in &files {
        tracing::info!(credential = name, file = %path.display(), ?overlap, "auth token rotation: on SIGHUP or when the file changes; deleting or emptying it revokes the token");
    }
    let mut seen = HANGUPS.load(Ordering::SeqCst);
    WATCHERS.fetch_add(1, Ordering::SeqCst);
    Ok(std::thread::Builder::new()
        .name("token-rotation".into())
        .spawn(move || {
            let mut last_read = Instant::now();
            let mut last_error = vec![String::new(); files.len()];
            let mut revoked = vec![false; files.len()];
            while !stopped() {
                std::thread::sleep(Duration::from_millis(50));
                let hangups = HANGUPS.load(Ordering::SeqCst);
                if hangups == seen && last_read.elapsed() < POLL {
                    continue;
                }
                (seen, last_read) = (hangups, Instant::now());
                for (((name, path), last_error), revoked) in
                    files.iter().zip(&mut last_error).zip(&mut revoked)
                {
                    let file = path.display();
                    let rotated = match contents(path, &format!("the {name} token file")) {
                        Contents::Token(token) => auth.rotate(name, token, overlap),
                        Contents::Revoked(how) => {
                            if auth.revoke(name) {
                                tracing::warn!(credential = name, %file, "auth token revoked (its file was {how}): every call with it is refused until a new token is written to the file");
                            }
                            *revoked = true;
                            Ok(false)
                        }
                        Contents::Unusable(e) => Err(e),
                    };
                    match rotated {
                        Ok(changed) => {
                            last_error.clear();
                            if changed && std::mem::take(revoked) {
                                tracing::warn!(credential = name, %file, "auth token restored: the token now in the file is accepted");
                            } else if changed {
                                tracing::info!(
                                    credential = name,
                                    %file,
                                    "auth token rotated; the previous one is accepted for {overlap:?}"
                                );
                            }
                        }
                        Err(e) if e != *last_error => {
                            let stays = if *revoked { "the credential stays revoked" } else { "the current one stays" };
                            tracing::warn!(credential = name, "auth token not rotated, {stays}: {e}");
                            *last_error = e;
                        }
                        Err(_) => {}
                    }
                }
            }
            WATCHERS.fetch_sub(1, Ordering::SeqCst);
        })?)
}

#[cfg(test)]
mod tests {
    use std::sync::atomic::AtomicBool;
    use std::sync::Arc;

    use super::*;
    use crate::auth::Credential;

    const FIRST: &str = "0123456789abcdef-first";
    const SECOND: &str = "0123456789abcdef-second";

    fn wait_until(what: &str, done: impl Fn() -> bool) {
        let deadline = Instant::now() + Duration::from_secs(60);
        while !done() {
            assert!(Instant::now() < deadline, "timed out waiting for {what}");
            std::thread::sleep(Duration::from_millis(20));
        }
    }

    #[test]
    fn a_deleted_or_emptied_token_file_revokes_until_a_new_token_is_written() {
        let dir = std::env::temp_dir().join(format!("lg_revoke_unit_{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let file = dir.join("token");
        std::fs::write(&file, format!("{FIRST}\n")).unwrap();
        let credential = Credential {
            role: None,
            token: Token::new(FIRST).unwrap(),
            file: Some(file.clone()),
        };
        let auth = ServerAuth::new(vec![credential], Arc::default());
        let stop = Arc::new(AtomicBool::new(false));
        let stopped = stop.clone();
        let watcher = watch(
            auth.clone(),
            vec![("shared", file.clone())],
            Duration::from_secs(600),
            move || stopped.load(Ordering::Relaxed),
        )
        .unwrap();
        let path = format!("/{}/Info", proto::v1::replay_server::SERVICE_NAME);
        let accepted = |t: &str| {
            let header = format!("Bearer {t}");
            auth.check(&path, Some(header.as_bytes()), None).is_ok()
        };
        assert!(accepted(FIRST));
        std::fs::remove_file(&file).unwrap();
        wait_until("the deleted file to revoke", || !accepted(FIRST));
        std::fs::write(&file, format!("{SECOND}\n")).unwrap();
        wait_until("the new token", || accepted(SECOND));
        assert!(!accepted(FIRST), "a revoked token has no overlap");
        // Emptied, and read at once on SIGHUP (the process lives on).
        std::fs::write(&file, "\n").unwrap();
        signal_hook::low_level::raise(signal_hook::consts::SIGHUP).unwrap();
        wait_until("the emptied file to revoke", || !accepted(SECOND));
        // A file without a valid token keeps it revoked.
        std::fs::write(&file, "short\n").unwrap();
        std::thread::sleep(POLL + Duration::from_millis(200));
        assert!(!accepted(SECOND) && !accepted("short"));
        stop.store(true, Ordering::Relaxed);
        watcher.join().unwrap();
        let _ = std::fs::remove_dir_all(&dir);
    }
}
