//! How actors, the replay service and the learner talk, independent of the transport
//! (iceoryx2 shared memory on one host, gRPC across hosts). All calls are blocking; the
//! gRPC implementations drive their own tokio runtime, the iceoryx2 ones poll on a thread.

use crate::obs::Transition;

/// Versioned policy weights as the learner publishes them.
#[derive(Clone, Debug, PartialEq)]
pub struct PolicyWeights {
    /// Monotonic version (the learner's publish counter); actors report it per transition.
    pub version: u64,
    /// The learner's count of environment steps consumed, which drives curriculum schedules.
    pub num_timesteps: u64,
    /// The policy export: a safetensors file (actor network + feature extractor).
    pub safetensors: Vec<u8>,
}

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
}

/// The learner's end: sampled batches, paced by the replay service's rate limiter.
pub trait BatchSource: Send {
    /// Blocks until the rate limiter allows a batch of `batch_size` uniformly sampled transitions.
    fn sample(&mut self, batch_size: usize) -> anyhow::Result<Vec<Transition>>;
}

/// The learner publishes weights; actors subscribe.
pub trait WeightsPublisher: Send {
    fn publish(&mut self, weights: &PolicyWeights) -> anyhow::Result<()>;
}

pub trait WeightsSubscriber: Send {
    /// The newest weights published since the last call, if any (non-blocking).
    /// A late joiner gets the latest version on its first call.
    fn poll_latest(&mut self) -> anyhow::Result<Option<PolicyWeights>>;
}

pub mod grpc;
pub mod shm;
pub mod synthetic;
