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
//! iceoryx2 has no background threads: receivers poll on their own thread.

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

use super::{
    Ahead, BatchSource, InsertAck, PolicyWeights, TransitionSink, WeightsPublisher,
    WeightsSubscriber,
};
use types::obs::Transition;
use types::wire::{self, TransitionEncoder};

mod learner;
pub mod server;
pub use learner::{ShmBatchSource, ShmWeightsPublisher};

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
    fn name(self) -> &'static str {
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

/// A `[u8]` publisher whose slices grow on demand; lossless topics retry up to `give_up`.
pub fn publisher(
    factory: &PubSubFactory<Svc, [u8], ()>,
    initial_len: usize,
    give_up: Duration,
) -> Result<BytesPublisher> {
    factory
        .publisher_builder()
        .initial_max_slice_len(initial_len.max(64))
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
        .map_err(|e| anyhow!("iceoryx2 publisher: {e:?}"))
}

pub fn subscriber(factory: &PubSubFactory<Svc, [u8], ()>) -> Result<BytesSubscriber> {
    factory
        .subscriber_builder()
        .create()
        .map_err(|e| anyhow!("iceoryx2 subscriber: {e:?}"))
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

/// Encodes `msg` directly into a loaned sample and sends it; returns how many subscribers
/// received it. The sample is loaned uninitialised: zero-filling it first would write every
/// byte twice (a batch is ~1.7 MB).
pub fn publish(publisher: &BytesPublisher, msg: &impl Encode) -> Result<usize> {
    let len = msg.payload_len();
    let mut sample = publisher
        .loan_slice_uninit(len)
        .map_err(|e| anyhow!("iceoryx2 loan {len} bytes: {e:?}"))?;
    let mut buf: &mut [std::mem::MaybeUninit<u8>] = sample.payload_mut();
    msg.write_payload(&mut buf)?;
    // The encoders write exactly `encoded_len` bytes; zero whatever they might have left.
    buf.iter_mut().for_each(|b| {
        b.write(0);
    });
    // SAFETY: every byte of the payload has been written above.
    let sample = unsafe { sample.assume_init() };
    sample.send().map_err(|e| anyhow!("iceoryx2 send: {e:?}"))
}

/// Publishes until at least one subscriber received the message. iceoryx2 silently skips
/// a subscriber whose buffer is full while it has not attached the publisher's channel yet
/// (a new actor under load), so lossless topics check the delivery count.
pub fn publish_delivered(
    publisher: &BytesPublisher,
    msg: &impl Encode,
    timeout: Duration,
) -> Result<()> {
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

/// The next message on `sub`, if any.
pub fn receive<M: Message + Default>(sub: &BytesSubscriber) -> Result<Option<M>> {
    match sub
        .receive()
        .map_err(|e| anyhow!("iceoryx2 receive: {e:?}"))?
    {
        None => Ok(None),
        // One copy into `Bytes`: the message's bytes fields become slices of it (decoding
        // from the sample itself would allocate and copy each of them apart).
        Some(sample) => Ok(Some(
            M::decode(bytes::Bytes::copy_from_slice(sample.payload())).context("decode message")?,
        )),
    }
}

/// The newest message on `sub`, dropping older ones.
pub fn receive_latest<M: Message + Default>(sub: &BytesSubscriber) -> Result<Option<M>> {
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
    /// How long to wait for the replay service at connect, and for a blocked send.
    pub timeout: Duration,
}

impl ShmOptions {
    pub fn new(run_id: &str, max_actors: usize) -> Self {
        Self {
            run_id: run_id.into(),
            max_actors,
            timeout: Duration::from_secs(30),
        }
    }
}

/// An actor's transition publisher.
pub struct ShmTransitionSink {
    _node: Node<Svc>,
    _factories: (BytesService, BytesService),
    publisher: BytesPublisher,
    stats: BytesSubscriber,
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
        let publisher = publisher(&tf, 32 << 10, PUBLISH_ATTEMPT)?;
        let stats = subscriber(&sf)?;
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
        if let Some(s) = receive_latest::<pb::ReplayStats>(&self.stats)? {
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

/// An actor's weights subscriber (non-blocking: drains to the newest version).
pub struct ShmWeightsSubscriber {
    _node: Node<Svc>,
    _factory: PubSubFactory<Svc, [u8], ()>,
    sub: BytesSubscriber,
    returned: u64,
}

impl ShmWeightsSubscriber {
    pub fn connect(opts: &ShmOptions, actor_id: u32) -> Result<Self> {
        let node = node(&format!(
            "{}-weights",
            actor_node_name(&opts.run_id, actor_id)
        ))?;
        let factory = open(&node, &opts.run_id, Topic::Weights, opts.max_actors)?;
        let sub = subscriber(&factory)?;
        Ok(Self {
            _node: node,
            _factory: factory,
            sub,
            returned: 0,
        })
    }
}

impl WeightsSubscriber for ShmWeightsSubscriber {
    fn poll_latest(&mut self) -> Result<Option<PolicyWeights>> {
        match receive_latest::<pb::PolicyWeights>(&self.sub)? {
            Some(w) if w.version > self.returned => {
                self.returned = w.version;
                Ok(Some(wire::weights_from_proto(&w)))
            }
            _ => Ok(None),
        }
    }
}
