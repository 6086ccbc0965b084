//! The soak's clients, as threads of the soak process: light actors sending synthetic octree
//! transitions at a fixed rate through the real gRPC insert sink and watching the weights
//! stream, and one learner sampling batches as fast as the rate limiter allows and publishing
//! weights periodically. Counters live in [`Shared`]; a client that fails counts the error,
//! waits a second and reconnects, so the soak goes on.

use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use anyhow::Result;
use transport::grpc::{
    GrpcBatchSource, GrpcTransitionSink, GrpcWeightsPublisher, GrpcWeightsSubscriber,
};
use transport::{BatchSource, TransitionSink, WeightsPublisher, WeightsSubscriber};
use types::policy_export::PolicyWeights;
use types::synthetic::{FrameKind, SyntheticActor};

/// What every client needs to connect and what it sends.
#[derive(Clone, Debug)]
pub struct ClientConfig {
    pub endpoint: String,
    /// Transitions per second per actor.
    pub rate: f64,
    pub frames: FrameKind,
    pub episode_len: u32,
    pub batch_size: usize,
    /// Simulated gradient-step time per batch.
    pub learner_step: Duration,
    /// Publish weights this often (zero: never).
    pub weights_interval: Duration,
    pub weights_bytes: usize,
}

/// One actor's counters.
#[derive(Default)]
pub struct ActorState {
    pub sent: AtomicU64,
    pub errors: AtomicU64,
    /// Transitions queued or in flight and not acknowledged yet, after the last send.
    pub pending: AtomicU64,
    /// Most pending since the last report row (swapped to 0 by the reporter).
    pub max_pending: AtomicU64,
    /// Newest weights version this actor received.
    pub weights_version: AtomicU64,
    /// Times the actor fell more than a second behind its schedule.
    pub behind: AtomicU64,
}

#[derive(Default)]
pub struct Shared {
    pub actors: Vec<ActorState>,
    pub batches: AtomicU64,
    pub learner_errors: AtomicU64,
    pub weights_published: AtomicU64,
    /// Publish-to-receipt latencies (ms) since the last report row.
    pub weights_latency_ms: Mutex<Vec<f64>>,
    pub stop_actors: AtomicBool,
    pub stop_learner: AtomicBool,
    pub last_error: Mutex<Option<String>>,
}

impl Shared {
    pub fn new(actors: usize) -> Self {
        Self {
            actors: (0..actors).map(|_| ActorState::default()).collect(),
            ..Default::default()
        }
    }

    pub fn actor_errors(&self) -> u64 {
        self.actors
            .iter()
            .map(|a| a.errors.load(Ordering::Relaxed))
            .sum()
    }

    pub fn take_latencies(&self) -> Vec<f64> {
        std::mem::take(
            &mut *self
                .weights_latency_ms
                .lock()
                .unwrap_or_else(|p| p.into_inner()),
        )
    }

    fn record_error(&self, who: &str, e: &anyhow::Error) {
        tracing::warn!("{who}: {e:#}; reconnecting in 1 s");
        *self.last_error.lock().unwrap_or_else(|p| p.into_inner()) = Some(format!("{who}: {e:#}"));
    }
}

fn unix_us() -> u64 {
    types::clock::unix_time().as_micros() as u64
}

/// Waits until `until`, calling `tick` at least every 5 ms; false when `stop` was set.
fn wait_until(until: Instant, stop: &AtomicBool, mut tick: impl FnMut()) -> bool {
    loop {
        tick();
        if stop.load(Ordering::Relaxed) {
            return false;
        }
        let now = Instant::now();
        if now >= until {
            return true;
        }
        std::thread::sleep((until - now).min(Duration::from_millis(5)));
    }
}

/// Records newly received weights: their version and the latency from the publish stamp
/// (the export's stamp, unix µs, written by the learner in this process).
fn take_weights(w: &mut dyn WeightsSubscriber, me: &ActorState, shared: &Shared) {
    let Ok(Some(w)) = w.poll_latest() else { return };
    // A reconnected subscriber gets the latest version again: count each version once.
    if me.weights_version.fetch_max(w.version, Ordering::Relaxed) >= w.version {
        return;
    }
    if let Some(sent) = types::synthetic::export_stamp(&w.safetensors) {
        let ms = unix_us().saturating_sub(sent) as f64 / 1e3;
        shared
            .weights_latency_ms
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .push(ms);
    }
}

/// Actor `id` of `n`: starts are staggered over one period so sends do not arrive in bursts.
pub fn spawn_actor(
    c: Arc<ClientConfig>,
    shared: Arc<Shared>,
    id: u32,
    n: usize,
) -> std::io::Result<std::thread::JoinHandle<()>> {
    std::thread::Builder::new()
        .name(format!("soak-actor-{id}"))
        .spawn(move || {
            let me = &shared.actors[id as usize];
            let stop = &shared.stop_actors;
            let period = Duration::from_secs_f64(1.0 / c.rate);
            let mut synthetic = SyntheticActor::with_frames(id, 29, c.frames, c.episode_len);
            let mut next = Instant::now() + period.mul_f64(id as f64 / n as f64);
            while !stop.load(Ordering::Relaxed) {
                let connected = GrpcTransitionSink::connect(&c.endpoint)
                    .and_then(|s| Ok((s, GrpcWeightsSubscriber::connect(&c.endpoint)?)));
                let (mut sink, mut weights) = match connected {
                    Ok(s) => s,
                    Err(e) => {
                        me.errors.fetch_add(1, Ordering::Relaxed);
                        shared.record_error(&format!("actor {id} connect"), &e);
                        wait_until(Instant::now() + Duration::from_secs(1), stop, || {});
                        continue;
                    }
                };
                while wait_until(next, stop, || take_weights(&mut weights, me, &shared)) {
                    let mut t = synthetic.next_transition();
                    t.policy_version = me.weights_version.load(Ordering::Relaxed);
                    if let Err(e) = sink.send(&t) {
                        me.errors.fetch_add(1, Ordering::Relaxed);
                        shared.record_error(&format!("actor {id} send"), &e);
                        wait_until(Instant::now() + Duration::from_secs(1), stop, || {});
                        break;
                    }
                    me.sent.fetch_add(1, Ordering::Relaxed);
                    let pending = sink.pending();
                    me.pending.store(pending, Ordering::Relaxed);
                    me.max_pending.fetch_max(pending, Ordering::Relaxed);
                    next += period;
                    // A fixed schedule, but no catching up after a stall of over a second.
                    let now = Instant::now();
                    if now > next + Duration::from_secs(1) {
                        me.behind.fetch_add(1, Ordering::Relaxed);
                        next = now;
                    }
                }
                // Dropping the sink flushes what is unacknowledged (up to a few seconds).
                drop(sink);
                me.pending.store(0, Ordering::Relaxed);
            }
        })
}

/// The learner: batches of `batch_size` at the rate limiter's pace, a `weights_bytes` blob
/// (standing in for the policy export) every `weights_interval`.
pub fn spawn_learner(
    c: Arc<ClientConfig>,
    shared: Arc<Shared>,
) -> std::io::Result<std::thread::JoinHandle<()>> {
    std::thread::Builder::new()
        .name("soak-learner".into())
        .spawn(move || {
            let stop = &shared.stop_learner;
            while !stop.load(Ordering::Relaxed) {
                if let Err(e) = learn(&c, &shared) {
                    if stop.load(Ordering::Relaxed) {
                        return;
                    }
                    shared.learner_errors.fetch_add(1, Ordering::Relaxed);
                    shared.record_error("learner", &e);
                    wait_until(Instant::now() + Duration::from_secs(1), stop, || {});
                }
            }
        })
}

fn learn(c: &ClientConfig, shared: &Shared) -> Result<()> {
    let mut source = GrpcBatchSource::connect(&c.endpoint)?;
    let mut publisher = GrpcWeightsPublisher::connect(&c.endpoint)?;
    let mut last_publish = Instant::now();
    while !shared.stop_learner.load(Ordering::Relaxed) {
        let batch = source.sample(c.batch_size)?;
        anyhow::ensure!(
            batch.len() == c.batch_size,
            "batch of {} instead of {}",
            batch.len(),
            c.batch_size
        );
        drop(batch);
        if !c.learner_step.is_zero() {
            std::thread::sleep(c.learner_step);
        }
        let n = shared.batches.fetch_add(1, Ordering::Relaxed) + 1;
        if !c.weights_interval.is_zero() && last_publish.elapsed() >= c.weights_interval {
            last_publish = Instant::now();
            let version = shared.weights_published.load(Ordering::Relaxed) + 1;
            publisher.publish(&PolicyWeights {
                version,
                num_timesteps: n * c.batch_size as u64,
                safetensors: types::synthetic::policy_export(c.weights_bytes, unix_us()),
                curriculum: None,
            })?;
            shared.weights_published.store(version, Ordering::Relaxed);
        }
    }
    Ok(())
}
