//! iceoryx2 publish-subscribe transport for one host. Payloads are `[u8]` slices holding the
//! same protobuf messages as gRPC, encoded straight into the loaned shared-memory sample.
//!
//! Services (all under `lunar_grasp/<run_id>/`):
//! - `transitions`: actors publish `InsertRequest`s (one transition each); the replay service
//!   subscribes. Lossless: no safe overflow, publishers retry until delivered, so a replay
//!   service that stops reading (rate limiter) blocks the actors.
//! - `stats`: the replay service publishes `ReplayStats` (history 1); actors read their
//!   counters and the rate limiter's `should_wait` from it.
//! - `sample_requests` / `batches`: the learner asks for batches, the service answers
//!   `SampleResponse`s tagged with the request id.
//! - `weights`: the learner publishes `PolicyWeights` (history 1: a late joiner gets the latest).
//!
//! Every message is sealed with the run's secret ([`seal`]): receivers drop and count what a
//! process without it publishes. iceoryx2 creates the run's shared memory and files for its
//! user alone (mode 0600). iceoryx2 has no background threads: receivers poll on their own
//! thread.

use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::mpsc as std_mpsc;
use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::{anyhow, Context, Result};
use iceoryx2::node::NodeView;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::port::BackpressureAction;
use iceoryx2::prelude::*;
use iceoryx2::service::port_factory::publish_subscribe::PortFactory as PubSubFactory;
use prost::Message;
use proto::v1 as pb;

use super::weights_gate::WeightsGate;
use super::{
    Ahead, BatchSource, InsertAck, PolicyWeights, TransitionSink, WeightsPublisher,
    WeightsSubscriber,
};
use types::obs::Transition;
use types::wire::{self, TransitionEncoder};

mod learner;
pub mod seal;
pub mod server;
pub use learner::{ShmBatchSource, ShmWeightsPublisher};
pub use seal::{OpenError, RunSecret};
use seal::{Opener, Sealer, TRAILER_LEN};

/// The service type: thread-safe ports so sinks can move between threads.
pub type Svc = ipc_threadsafe::Service;
pub type BytesPublisher = Publisher<Svc, [u8], ()>;
pub type BytesSubscriber = Subscriber<Svc, [u8], ()>;
pub type BytesService = PubSubFactory<Svc, [u8], ()>;

/// The topics of one run.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Topic {
    Transitions,
    Stats,
    SampleRequests,
    Batches,
    Weights,
}

impl Topic {
    pub(crate) fn name(self) -> &'static str {
        match self {
            Topic::Transitions => "transitions",
            Topic::Stats => "stats",
            Topic::SampleRequests => "sample_requests",
            Topic::Batches => "batches",
            Topic::Weights => "weights",
        }
    }
}

/// `lunar_grasp/<run_id>/<topic>`.
pub fn service_name(run_id: &str, topic: Topic) -> String {
    format!("lunar_grasp/{run_id}/{}", topic.name())
}

/// A node without iceoryx2's own signal handling (the processes handle SIGTERM), after
/// removing resources left by crashed processes.
pub fn node(name: &str) -> Result<Node<Svc>> {
    // iceoryx2 logs through its own logger; keep its start-up chatter out of ours.
    static QUIET: std::sync::Once = std::sync::Once::new();
    QUIET.call_once(|| set_log_level_from_env_or(LogLevel::Error));
    let node = NodeBuilder::new()
        .name(&NodeName::new(name).map_err(|e| anyhow!("node name {name}: {e:?}"))?)
        .signal_handling_mode(SignalHandlingMode::Disabled)
        .create::<Svc>()
        .map_err(|e| anyhow!("iceoryx2 node: {e:?}"))?;
    let state = node.try_cleanup_dead_nodes();
    if state.cleanups > 0 || state.failed_cleanups > 0 {
        tracing::info!(
            "iceoryx2: removed {} dead nodes ({} failed)",
            state.cleanups,
            state.failed_cleanups
        );
    }
    Ok(node)
}

/// The iceoryx2 node name of actor `actor_id`'s transition sink in run `run_id`.
pub fn actor_node_name(run_id: &str, actor_id: u32) -> String {
    format!("lunar_grasp/{run_id}/actor-{actor_id}")
}

/// The actors of `run_id` whose transition-sink nodes are alive on this host (a process
/// killed with its node still registered shows up as dead, not alive).
pub fn alive_actor_nodes(run_id: &str) -> Result<std::collections::HashSet<u32>> {
    let prefix = format!("lunar_grasp/{run_id}/actor-");
    let mut alive = std::collections::HashSet::new();
    Node::<Svc>::list(Config::global_config(), |state| {
        if let NodeState::Alive(view) = state {
            let id = view.details().as_ref().and_then(|d| {
                d.name()
                    .as_str()
                    .strip_prefix(&prefix)
                    .and_then(|id| id.parse::<u32>().ok())
            });
            alive.extend(id);
        }
        CallbackProgression::Continue
    })
    .map_err(|e| anyhow!("iceoryx2 node list: {e:?}"))?;
    Ok(alive)
}

/// Opens (or creates) a topic with the same settings on every side. `max_actors` sizes
/// the publisher/subscriber/node limits (iceoryx2 defaults allow 2 publishers).
pub fn open(
    node: &Node<Svc>,
    run_id: &str,
    topic: Topic,
    max_actors: usize,
) -> Result<PubSubFactory<Svc, [u8], ()>> {
    let name = service_name(run_id, topic);
    let many = max_actors + 8;
    let b = node
        .service_builder(
            &ServiceName::new(&name).map_err(|e| anyhow!("service name {name}: {e:?}"))?,
        )
        .publish_subscribe::<[u8]>()
        .max_nodes(many + 8);
    let b = match topic {
        Topic::Transitions => b
            .max_publishers(many)
            .max_subscribers(4)
            .subscriber_max_buffer_size(32)
            .history_size(0)
            .enable_safe_overflow(false),
        Topic::Stats | Topic::Weights => b
            .max_publishers(4)
            .max_subscribers(many)
            .subscriber_max_buffer_size(2)
            .history_size(1)
            .enable_safe_overflow(true),
        Topic::SampleRequests => b
            .max_publishers(8)
            .max_subscribers(4)
            .subscriber_max_buffer_size(64)
            .history_size(0)
            .enable_safe_overflow(false),
        Topic::Batches => b
            .max_publishers(4)
            .max_subscribers(8)
            .subscriber_max_buffer_size(16)
            .history_size(0)
            .enable_safe_overflow(false),
    };
    b.open_or_create().map_err(|e| anyhow!("iceoryx2 service {name}: {e:?} (stale resources? remove /tmp/iceoryx2 and /dev/shm/iox2_* of dead runs)"))
}

/// A run's publisher: an iceoryx2 port and the seal of its topic.
pub struct Sender {
    port: BytesPublisher,
    sealer: Sealer,
}

impl Sender {
    pub fn port(&self) -> &BytesPublisher {
        &self.port
    }
}

/// A run's subscriber: an iceoryx2 port, the opener of its topic and the messages it dropped.
pub struct Receiver {
    port: BytesSubscriber,
    opener: Opener,
    refused: u64,
}

impl Receiver {
    /// Messages dropped so far: not sealed with the run's secret, or replayed.
    pub fn refused(&self) -> u64 {
        self.refused
    }

    /// Runs `f` on the next message's payload, verified, while the sample is held: `None` when
    /// there is none, `Some(Err)` for a message dropped (and counted) by the seal.
    pub fn with_next<R>(
        &mut self,
        f: impl FnOnce(&[u8]) -> R,
    ) -> Result<Option<Result<R, OpenError>>> {
        let Some(sample) = self
            .port
            .receive()
            .map_err(|e| anyhow!("iceoryx2 receive: {e:?}"))?
        else {
            return Ok(None);
        };
        Ok(Some(match self.opener.open(sample.payload()) {
            Ok(payload) => Ok(f(payload)),
            Err(e) => {
                self.refused += 1;
                // The first of a kind and then every 1000th: a flood must not flood the log.
                if self.refused == 1 || self.refused.is_multiple_of(1000) {
                    tracing::warn!(refused = self.refused, "iceoryx2: dropped {e}");
                }
                Err(e)
            }
        }))
    }
}

/// A `[u8]` publisher whose slices grow on demand; lossless topics retry up to `give_up`.
/// Its messages are sealed with `secret` for `topic`.
pub fn publisher(
    factory: &PubSubFactory<Svc, [u8], ()>,
    (secret, topic): (&RunSecret, Topic),
    initial_len: usize,
    give_up: Duration,
) -> Result<Sender> {
    let port = factory
        .publisher_builder()
        .initial_max_slice_len((initial_len + TRAILER_LEN).max(64))
        .allocation_strategy(AllocationStrategy::PowerOfTwo)
        .backpressure_strategy(BackpressureStrategy::RetryUntilDelivered)
        .set_backpressure_handler(move |info: &iceoryx2::port::BackpressureInfo| {
            if info.elapsed_time > give_up {
                BackpressureAction::DiscardDataAndFail
            } else {
                std::thread::sleep(Duration::from_micros(20));
                BackpressureAction::Retry
            }
        })
        .create()
        .map_err(|e| anyhow!("iceoryx2 publisher: {e:?}"))?;
    Ok(Sender {
        port,
        sealer: Sealer::new(secret, topic),
    })
}

/// A subscriber that accepts only messages sealed with `secret` for `topic`.
pub fn subscriber(
    factory: &PubSubFactory<Svc, [u8], ()>,
    (secret, topic): (&RunSecret, Topic),
) -> Result<Receiver> {
    let port = factory
        .subscriber_builder()
        .create()
        .map_err(|e| anyhow!("iceoryx2 subscriber: {e:?}"))?;
    Ok(Receiver {
        port,
        opener: Opener::new(secret, topic),
        refused: 0,
    })
}

/// What a sample can carry: any prost message, or a sample reply encoded directly from the
/// stored frames ([`Direct`]).
pub trait Encode {
    fn payload_len(&self) -> usize;
    /// Writes exactly `payload_len` bytes.
    fn write_payload(&self, buf: &mut &mut [std::mem::MaybeUninit<u8>]) -> Result<()>;
}

impl<M: Message> Encode for M {
    fn payload_len(&self) -> usize {
        Message::encoded_len(self)
    }
    fn write_payload(&self, buf: &mut &mut [std::mem::MaybeUninit<u8>]) -> Result<()> {
        self.encode(buf).context("encode into sample")
    }
}

/// A [`wire::SampleReply`] written by its direct encoder (byte-identical to prost's).
pub struct Direct<'a, 'b>(pub &'a wire::SampleReply<'b>);

impl Encode for Direct<'_, '_> {
    fn payload_len(&self) -> usize {
        self.0.encoded_len()
    }
    fn write_payload(&self, buf: &mut &mut [std::mem::MaybeUninit<u8>]) -> Result<()> {
        anyhow::ensure!(buf.len() >= self.0.encoded_len(), "sample too small");
        self.0.encode(buf);
        Ok(())
    }
}

/// Encodes `msg` directly into a loaned sample, seals it and sends it; returns how many
/// subscribers received it. The sample is loaned uninitialised: zero-filling it first would
/// write every byte twice (a batch is ~1.7 MB).
pub fn publish(sender: &Sender, msg: &impl Encode) -> Result<usize> {
    let len = msg.payload_len();
    let mut sample = sender
        .port
        .loan_slice_uninit(len + TRAILER_LEN)
        .map_err(|e| anyhow!("iceoryx2 loan {len} bytes: {e:?}"))?;
    let mut buf: &mut [std::mem::MaybeUninit<u8>] = &mut sample.payload_mut()[..len];
    msg.write_payload(&mut buf)?;
    // The encoders write exactly `encoded_len` bytes; zero whatever they might have left.
    buf.iter_mut().for_each(|b| {
        b.write(0);
    });
    let payload = sample.payload_mut();
    // SAFETY: the first `len` bytes have been written above.
    let written = unsafe { std::slice::from_raw_parts(payload.as_ptr().cast::<u8>(), len) };
    let trailer = sender.sealer.trailer(written);
    for (b, t) in payload[len..].iter_mut().zip(trailer) {
        b.write(t);
    }
    // SAFETY: every byte of the sample has been written above.
    let sample = unsafe { sample.assume_init() };
    sample.send().map_err(|e| anyhow!("iceoryx2 send: {e:?}"))
}

/// Publishes until at least one subscriber received the message. iceoryx2 silently skips
/// a subscriber whose buffer is full while it has not attached the publisher's channel yet
/// (a new actor under load), so lossless topics check the delivery count.
pub fn publish_delivered(publisher: &Sender, msg: &impl Encode, timeout: Duration) -> Result<()> {
    let start = Instant::now();
    loop {
        if publish(publisher, msg)? > 0 {
            return Ok(());
        }
        if start.elapsed() > timeout {
            anyhow::bail!("no subscriber received the message within {timeout:?}");
        }
        std::thread::sleep(Duration::from_micros(50));
    }
}

/// The next message on `sub` sealed with the run's secret, if any (others are dropped).
pub fn receive<M: Message + Default>(sub: &mut Receiver) -> Result<Option<M>> {
    loop {
        // One copy into `Bytes`: the message's bytes fields become slices of it (decoding
        // from the sample itself would allocate and copy each of them apart).
        match sub.with_next(|p| M::decode(bytes::Bytes::copy_from_slice(p)))? {
            None => return Ok(None),
            Some(Ok(m)) => return Ok(Some(m.context("decode message")?)),
            Some(Err(_)) => continue,
        }
    }
}

/// The newest message on `sub`, dropping older ones.
pub fn receive_latest<M: Message + Default>(sub: &mut Receiver) -> Result<Option<M>> {
    let mut latest = None;
    while let Some(m) = receive(sub)? {
        latest = Some(m);
    }
    Ok(latest)
}

fn wait_until(timeout: Duration, what: &str, mut ready: impl FnMut() -> bool) -> Result<()> {
    let start = Instant::now();
    while !ready() {
        if start.elapsed() > timeout {
            anyhow::bail!("timed out after {timeout:?} waiting for {what}");
        }
        std::thread::sleep(Duration::from_millis(5));
    }
    Ok(())
}

/// Connection settings of a shared-memory client.
#[derive(Clone, Debug)]
pub struct ShmOptions {
    pub run_id: String,
    pub max_actors: usize,
    /// The run's secret: every message is sealed and checked with it.
    pub secret: RunSecret,
    /// How long to wait for the replay service at connect, and for a blocked send.
    pub timeout: Duration,
    /// `replay.max_version_gap`: an actor refuses weights that jump further.
    pub max_version_gap: u64,
}

impl ShmOptions {
    pub fn new(run_id: &str, max_actors: usize, secret: RunSecret) -> Self {
        Self {
            run_id: run_id.into(),
            max_actors,
            secret,
            timeout: Duration::from_secs(30),
            max_version_gap: types::config::replay::ReplayConfig::default().max_version_gap,
        }
    }

    fn seal(&self, topic: Topic) -> (&RunSecret, Topic) {
        (&self.secret, topic)
    }
}

/// An actor's transition publisher.
pub struct ShmTransitionSink {
    _node: Node<Svc>,
    _factories: (BytesService, BytesService),
    publisher: Sender,
    stats: Receiver,
    encoder: TransitionEncoder,
    actor_id: u32,
    seq: u64,
    ack: InsertAck,
    timeout: Duration,
    last_stats: Instant,
    stop: Option<std::sync::Arc<std::sync::atomic::AtomicBool>>,
}

/// How long one publish attempt waits on a full buffer before the sink checks that the
/// replay service is still alive (it publishes stats every 20 ms even while it holds
/// actors back).
const PUBLISH_ATTEMPT: Duration = Duration::from_secs(1);

impl ShmTransitionSink {
    /// Connects and waits until the replay service subscribes.
    pub fn connect(opts: &ShmOptions, actor_id: u32) -> Result<Self> {
        let node = node(&actor_node_name(&opts.run_id, actor_id))?;
        let tf = open(&node, &opts.run_id, Topic::Transitions, opts.max_actors)?;
        let sf = open(&node, &opts.run_id, Topic::Stats, opts.max_actors)?;
        let publisher = publisher(
            &tf,
            opts.seal(Topic::Transitions),
            32 << 10,
            PUBLISH_ATTEMPT,
        )?;
        let stats = subscriber(&sf, opts.seal(Topic::Stats))?;
        wait_until(opts.timeout, "the replay service on iceoryx2", || {
            tf.dynamic_config().number_of_subscribers() > 0
        })?;
        Ok(Self {
            _node: node,
            _factories: (tf, sf),
            publisher,
            stats,
            encoder: TransitionEncoder::new(),
            actor_id,
            seq: 0,
            ack: InsertAck::default(),
            timeout: opts.timeout,
            last_stats: Instant::now(),
            stop: None,
        })
    }

    fn refresh_ack(&mut self) -> Result<()> {
        if let Some(s) = receive_latest::<pb::ReplayStats>(&mut self.stats)? {
            self.last_stats = Instant::now();
            let should_wait = s.rate_limiter.as_ref().is_some_and(|r| !r.can_insert);
            let row = s.actors.iter().find(|a| a.actor_id == self.actor_id);
            let (accepted, rejected) = row.map_or((self.ack.accepted, self.ack.rejected), |r| {
                (r.inserted, r.rejected)
            });
            if rejected > self.ack.rejected {
                // A rejected transition breaks the chain of frame references: send in full.
                self.encoder.reset();
            }
            self.ack = InsertAck {
                accepted,
                rejected,
                should_wait,
            };
        }
        Ok(())
    }
}

impl TransitionSink for ShmTransitionSink {
    fn send(&mut self, transition: &Transition) -> Result<InsertAck> {
        self.refresh_ack()?;
        // While the rate limiter holds actors back, wait for it here rather than block in
        // the publish: the service reads its publishers in a fixed order, so blocked
        // publishers would be admitted in that order and the last ones starved. Waiting
        // actors race when it opens, each with one transition at a time.
        while self.ack.should_wait {
            self.check_stop()?;
            if self.last_stats.elapsed() > self.timeout {
                anyhow::bail!("no stats from the replay service for {:?}", self.timeout);
            }
            std::thread::sleep(FAIR_WAIT_POLL);
            self.refresh_ack()?;
        }
        self.seq += 1;
        let req = pb::InsertRequest {
            seq: self.seq,
            transitions: vec![self.encoder.encode(transition)],
        };
        // Blocks while the rate limiter holds actors back (the service stops reading);
        // fails only when the service stopped publishing stats for `timeout`.
        loop {
            match publish_delivered(&self.publisher, &req, PUBLISH_ATTEMPT) {
                Ok(()) => break,
                Err(e) => {
                    self.check_stop()?;
                    self.refresh_ack()?;
                    if self.last_stats.elapsed() > self.timeout {
                        return Err(e.context(format!(
                            "publish transition: no stats from the replay service for {:?}",
                            self.timeout
                        )));
                    }
                }
            }
        }
        self.refresh_ack()?;
        Ok(self.ack)
    }

    fn set_stop(&mut self, stop: std::sync::Arc<std::sync::atomic::AtomicBool>) {
        self.stop = Some(stop);
    }
}

impl ShmTransitionSink {
    fn check_stop(&self) -> Result<()> {
        match &self.stop {
            Some(s) if s.load(std::sync::atomic::Ordering::Relaxed) => {
                anyhow::bail!("stopping: the transition was not sent")
            }
            _ => Ok(()),
        }
    }
}

/// How often a held-back actor looks at the rate limiter again.
const FAIR_WAIT_POLL: Duration = Duration::from_millis(1);

/// An actor's weights subscriber (non-blocking: drains to the newest version). Weights pass
/// the same gate as a `Publish` over gRPC ([`WeightsGate`]) before the actor sees them.
pub struct ShmWeightsSubscriber {
    _node: Node<Svc>,
    _factory: PubSubFactory<Svc, [u8], ()>,
    sub: Receiver,
    gate: WeightsGate,
    refused: u64,
}

impl ShmWeightsSubscriber {
    pub fn connect(opts: &ShmOptions, actor_id: u32) -> Result<Self> {
        let node = node(&format!(
            "{}-weights",
            actor_node_name(&opts.run_id, actor_id)
        ))?;
        let factory = open(&node, &opts.run_id, Topic::Weights, opts.max_actors)?;
        let sub = subscriber(&factory, opts.seal(Topic::Weights))?;
        Ok(Self {
            _node: node,
            _factory: factory,
            sub,
            gate: WeightsGate::new(opts.max_version_gap),
            refused: 0,
        })
    }

    /// Weights messages dropped so far: unsealed or replayed, or refused by the gate.
    pub fn refused(&self) -> u64 {
        self.sub.refused() + self.refused
    }
}

impl WeightsSubscriber for ShmWeightsSubscriber {
    fn poll_latest(&mut self) -> Result<Option<PolicyWeights>> {
        let mut latest = None;
        while let Some(w) = receive::<pb::PolicyWeights>(&mut self.sub)? {
            if w.version <= self.gate.last() {
                continue; // history 1: a reconnected port sees the last one again
            }
            match self.gate.admit(w.version, &w.safetensors) {
                Ok(()) => latest = Some(w),
                Err(r) => {
                    self.refused += 1;
                    tracing::warn!(
                        refused = self.refused,
                        "iceoryx2: refused weights: {}",
                        r.why
                    );
                }
            }
        }
        Ok(latest.map(|w| wire::weights_from_proto(&w)))
    }
}
