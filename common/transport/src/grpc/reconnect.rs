//! The one reconnect loop of the clients' long-lived streams (the actor's inserts, the
//! learner's batches, the actor's weights): a [`Session`] opens its stream and runs it until it
//! breaks; [`keep_streaming`] opens the next after a wait of 50 ms doubling to 2 s, back to
//! 50 ms after a session that delivered something.

use std::future::Future;
use std::time::Duration;

use types::backoff::Backoff;

/// How one connection of a stream ended.
pub(crate) enum Ended {
    /// It delivered messages, then broke: reconnect after the shortest wait.
    AfterProgress,
    /// It did not open, or broke before delivering anything: wait longer each time.
    Failed,
    /// Nothing more to do: its owner is gone, or the service refused it for good (reported).
    Finished,
}

impl Ended {
    /// A stream that broke, having delivered something or not.
    pub(crate) fn broke(progressed: bool) -> Self {
        if progressed {
            Self::AfterProgress
        } else {
            Self::Failed
        }
    }
}

/// One stream's connections, each opened by [`run`](Self::run); what must survive a
/// reconnect (unacknowledged transitions, the newest weights) lives in the session.
pub(crate) trait Session: Send {
    /// Opens the stream and runs it until it breaks.
    fn run(&mut self) -> impl Future<Output = Ended> + Send;
}

/// Runs `session` again and again, with the backoff between connections, until it finishes.
pub(crate) async fn keep_streaming(mut session: impl Session) {
    let mut backoff = Backoff::new(Duration::from_millis(50), Duration::from_secs(2));
    loop {
        match session.run().await {
            Ended::Finished => return,
            Ended::AfterProgress => backoff.reset(),
            Ended::Failed => {}
        }
        tokio::time::sleep(backoff.next_wait()).await;
    }
}
