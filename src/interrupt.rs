//! Ctrl-C and SIGTERM for the launcher. The children run in process groups of their own, so a
//! terminal's Ctrl-C reaches only the launcher, which stops them in order; a second signal
//! asks to kill everything at once.

use std::sync::atomic::{AtomicI32, AtomicUsize, Ordering};
use std::sync::{Arc, OnceLock};

use signal_hook::consts::{SIGINT, SIGTERM};
use signal_hook::iterator::Signals;

#[derive(Default)]
pub struct Interrupt {
    /// The first signal received (0: none).
    first: AtomicI32,
    count: AtomicUsize,
}

static INTERRUPT: OnceLock<Result<Arc<Interrupt>, String>> = OnceLock::new();

impl Interrupt {
    /// The process-wide handler of SIGINT and SIGTERM, installed on first use.
    pub fn global() -> anyhow::Result<Arc<Self>> {
        INTERRUPT
            .get_or_init(|| {
                let me = Arc::new(Self::default());
                let mut signals = Signals::new([SIGINT, SIGTERM]).map_err(|e| e.to_string())?;
                let seen = me.clone();
                std::thread::Builder::new()
                    .name("signals".into())
                    .spawn(move || {
                        for sig in signals.forever() {
                            seen.note(sig);
                        }
                    })
                    .map_err(|e| e.to_string())?;
                Ok(me)
            })
            .clone()
            .map_err(|e| anyhow::anyhow!("installing the signal handlers: {e}"))
    }

    fn note(&self, sig: i32) {
        let _ = self
            .first
            .compare_exchange(0, sig, Ordering::SeqCst, Ordering::SeqCst);
        self.count.fetch_add(1, Ordering::SeqCst);
    }

    /// A signal asked for an ordered stop.
    pub fn requested(&self) -> bool {
        self.count.load(Ordering::SeqCst) >= 1
    }

    /// A second signal: kill everything now.
    pub fn forced(&self) -> bool {
        self.count.load(Ordering::SeqCst) >= 2
    }

    /// The first signal's name, for messages.
    pub fn name(&self) -> &'static str {
        match self.first.load(Ordering::SeqCst) {
            SIGINT => "Ctrl-C",
            SIGTERM => "SIGTERM",
            _ => "a signal",
        }
    }

    /// The exit status of a process that a signal stopped: 128 + its number (130 for Ctrl-C,
    /// 143 for SIGTERM), as shells report it.
    pub fn exit_code(&self) -> Option<i32> {
        match self.first.load(Ordering::SeqCst) {
            0 => None,
            sig => Some(128 + sig),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn first_signal_stops_in_order_and_a_second_forces() {
        let i = Interrupt::default();
        assert!(!i.requested() && i.exit_code().is_none());
        i.note(SIGINT);
        assert!(i.requested() && !i.forced());
        assert_eq!((i.name(), i.exit_code()), ("Ctrl-C", Some(130)));
        i.note(SIGTERM);
        assert!(i.forced());
        assert_eq!(
            i.exit_code(),
            Some(130),
            "the first signal decides the status"
        );
    }
}
