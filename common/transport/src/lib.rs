//! How actors, the replay service and the learner talk: the transport-independent traits
//! (transitions in, batches out, weights back), both ends of gRPC ([`grpc`], across hosts;
//! the service's in [`grpc::server`]) and of iceoryx2 shared memory ([`shm`], one host; the
//! service's in [`shm::server`]), what those service ends need from the replay service
//! ([`backend`]), the API's access control ([`auth`]) and what weights must be to reach the
//! actors on either transport ([`weights_gate`]).
//! All calls are blocking; the gRPC implementations drive their own tokio runtime, the
//! iceoryx2 ones poll on a thread.

use types::obs::Transition;
use types::policy_export::PolicyWeights;

/// What the replay service answered to inserted transitions.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct InsertAck {
    /// Transitions accepted so far on this stream.
    pub accepted: u64,
    /// Transitions rejected so far on this stream (bad input).
    pub rejected: u64,
    /// The rate limiter asks the actor to wait (actors are too far ahead of the learner).
    pub should_wait: bool,
}

/// The actor's end of the transition stream.
pub trait TransitionSink: Send {
    fn send(&mut self, transition: &Transition) -> anyhow::Result<InsertAck>;
    /// A flag that, once set (SIGTERM), makes a `send` waiting on the rate limiter give up
    /// with an error instead of waiting on: a stopping actor never hangs in a send.
    fn set_stop(&mut self, _stop: std::sync::Arc<std::sync::atomic::AtomicBool>) {}
}

/// How many batches a batch source's background side holds ahead of `sample` (requested,
/// in flight or decoded). The producer checks it instead of blocking on a full queue: a
/// producer woken by `sample` would take the learner's core and run its next decode there.
#[derive(Clone, Debug, Default)]
pub(crate) struct Ahead(std::sync::Arc<std::sync::atomic::AtomicUsize>);

impl Ahead {
    pub(crate) fn count(&self) -> usize {
        self.0.load(std::sync::atomic::Ordering::Acquire)
    }

    pub(crate) fn add(&self) {
        self.0.fetch_add(1, std::sync::atomic::Ordering::AcqRel);
    }

    /// One fewer (saturating: a failed producer's error message was never counted).
    pub(crate) fn taken(&self) {
        use std::sync::atomic::Ordering;
        let _ = self
            .0
            .fetch_update(Ordering::AcqRel, Ordering::Acquire, |a| {
                Some(a.saturating_sub(1))
            });
    }
}

/// The learner's end: sampled batches, paced by the replay service's rate limiter.
pub trait BatchSource: Send {
    /// Blocks until the rate limiter allows a batch of `batch_size` uniformly sampled transitions.
    fn sample(&mut self, batch_size: usize) -> anyhow::Result<Vec<Transition>>;
    /// A flag that, once set (SIGTERM), makes a waiting `sample` give up with [`Stopped`]
    /// within [`STOP_POLL`]: a stopping learner never hangs on the rate limiter or on a
    /// replay service that is gone.
    fn set_stop(&mut self, _stop: std::sync::Arc<std::sync::atomic::AtomicBool>) {}
}

/// How often a waiting [`BatchSource::sample`] checks its stop flag.
pub const STOP_POLL: std::time::Duration = std::time::Duration::from_millis(50);

/// The error of a `sample` that gave up because its stop flag was set.
#[derive(Debug, thiserror::Error)]
#[error("stopped while waiting for a batch")]
pub struct Stopped;

/// Whether the stop flag, if any, is set.
pub(crate) fn stopping(stop: &Option<std::sync::Arc<std::sync::atomic::AtomicBool>>) -> bool {
    stop.as_ref()
        .is_some_and(|s| s.load(std::sync::atomic::Ordering::Relaxed))
}

/// The learner publishes weights; actors subscribe.
pub trait WeightsPublisher: Send {
    fn publish(&mut self, weights: &PolicyWeights) -> anyhow::Result<()>;
}

/// Publishes to several transports at once: a learner on shared memory also feeds the replay
/// service's gRPC weights stream, so actors on other hosts (or on gRPC by choice) get every
/// version too. Fails only when every publisher failed.
pub struct FanoutPublisher(pub Vec<Box<dyn WeightsPublisher>>);

impl WeightsPublisher for FanoutPublisher {
    fn publish(&mut self, weights: &PolicyWeights) -> anyhow::Result<()> {
        let mut errors = Vec::new();
        for p in &mut self.0 {
            if let Err(e) = p.publish(weights) {
                errors.push(format!("{e:#}"));
            }
        }
        match errors.len() {
            0 => Ok(()),
            n if n == self.0.len() => {
                anyhow::bail!("every weights publisher failed: {}", errors.join("; "))
            }
            _ => {
                tracing::warn!(
                    version = weights.version,
                    "a weights publisher failed: {}",
                    errors.join("; ")
                );
                Ok(())
            }
        }
    }
}

pub trait WeightsSubscriber: Send {
    /// The newest weights published since the last call, if any (non-blocking).
    /// A late joiner gets the latest version on its first call.
    fn poll_latest(&mut self) -> anyhow::Result<Option<PolicyWeights>>;
}

pub mod auth;
pub mod backend;
pub mod grpc;
pub mod shm;
pub mod weights_gate;
