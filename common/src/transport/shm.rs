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
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::port::BackpressureAction;
use iceoryx2::prelude::*;
use iceoryx2::service::port_factory::publish_subscribe::PortFactory as PubSubFactory;
use prost::Message;
use proto::v1 as pb;

use super::{BatchSource, InsertAck, PolicyWeights, TransitionSink, WeightsPublisher, WeightsSubscriber};
use crate::obs::Transition;
use crate::wire::{self, TransitionEncoder};

/// The service type: thread-safe ports so sinks can move between threads.
pub type Svc = ipc_threadsafe::Service;
pub type BytesPublisher = Publisher<Svc, [u8], ()>;
pub type BytesSubscriber = Subscriber<Svc, [u8], ()>;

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
    let node = NodeBuilder::new()
        .name(&NodeName::new(name).map_err(|e| anyhow!("node name {name}: {e:?}"))?)
        .signal_handling_mode(SignalHandlingMode::Disabled)
        .create::<Svc>()
        .map_err(|e| anyhow!("iceoryx2 node: {e:?}"))?;
    let state = node.try_cleanup_dead_nodes();
    if state.cleanups > 0 || state.failed_cleanups > 0 {
        tracing::info!("iceoryx2: removed {} dead nodes ({} failed)", state.cleanups, state.failed_cleanups);
    }
    Ok(node)
}

/// Opens (or creates) a topic with the same settings on every side. `max_actors` sizes
/// the publisher/subscriber/node limits (iceoryx2 defaults allow 2 publishers).
pub fn open(node: &Node<Svc>, run_id: &str, topic: Topic, max_actors: usize) -> Result<PubSubFactory<Svc, [u8], ()>> {
    let name = service_name(run_id, topic);
    let many = max_actors + 8;
    let b = node
        .service_builder(&ServiceName::new(&name).map_err(|e| anyhow!("service name {name}: {e:?}"))?)
        .publish_subscribe::<[u8]>()
        .max_nodes(many + 8);
    let b = match topic {
        Topic::Transitions => b.max_publishers(many).max_subscribers(4).subscriber_max_buffer_size(32).history_size(0).enable_safe_overflow(false),
        Topic::Stats | Topic::Weights => b.max_publishers(4).max_subscribers(many).subscriber_max_buffer_size(2).history_size(1).enable_safe_overflow(true),
        Topic::SampleRequests => b.max_publishers(8).max_subscribers(4).subscriber_max_buffer_size(64).history_size(0).enable_safe_overflow(false),
        Topic::Batches => b.max_publishers(4).max_subscribers(8).subscriber_max_buffer_size(16).history_size(0).enable_safe_overflow(false),
    };
    b.open_or_create().map_err(|e| anyhow!("iceoryx2 service {name}: {e:?} (stale resources? remove /tmp/iceoryx2 and /dev/shm/iox2_* of dead runs)"))
}

/// A `[u8]` publisher whose slices grow on demand; lossless topics retry up to `give_up`.
pub fn publisher(factory: &PubSubFactory<Svc, [u8], ()>, initial_len: usize, give_up: Duration) -> Result<BytesPublisher> {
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
    factory.subscriber_builder().create().map_err(|e| anyhow!("iceoryx2 subscriber: {e:?}"))
}

/// Encodes `msg` directly into a loaned sample and sends it.
pub fn publish<M: Message>(publisher: &BytesPublisher, msg: &M) -> Result<()> {
    let len = msg.encoded_len();
    let mut sample = publisher.loan_slice(len).map_err(|e| anyhow!("iceoryx2 loan {len} bytes: {e:?}"))?;
    let mut buf: &mut [u8] = sample.payload_mut();
    msg.encode(&mut buf).context("encode into sample")?;
    sample.send().map_err(|e| anyhow!("iceoryx2 send: {e:?}"))?;
    Ok(())
}

/// The next message on `sub`, if any.
pub fn receive<M: Message + Default>(sub: &BytesSubscriber) -> Result<Option<M>> {
    match sub.receive().map_err(|e| anyhow!("iceoryx2 receive: {e:?}"))? {
        None => Ok(None),
        Some(sample) => Ok(Some(M::decode(sample.payload()).context("decode message")?)),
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
        Self { run_id: run_id.into(), max_actors, timeout: Duration::from_secs(30) }
    }
}

/// An actor's transition publisher.
pub struct ShmTransitionSink {
    _node: Node<Svc>,
    _factories: (PubSubFactory<Svc, [u8], ()>, PubSubFactory<Svc, [u8], ()>),
    publisher: BytesPublisher,
    stats: BytesSubscriber,
    encoder: TransitionEncoder,
    actor_id: u32,
    seq: u64,
    ack: InsertAck,
}

impl ShmTransitionSink {
    /// Connects and waits until the replay service subscribes.
    pub fn connect(opts: &ShmOptions, actor_id: u32) -> Result<Self> {
        let node = node(&format!("actor-{actor_id}"))?;
        let tf = open(&node, &opts.run_id, Topic::Transitions, opts.max_actors)?;
        let sf = open(&node, &opts.run_id, Topic::Stats, opts.max_actors)?;
        let publisher = publisher(&tf, 32 << 10, opts.timeout)?;
        let stats = subscriber(&sf)?;
        wait_until(opts.timeout, "the replay service on iceoryx2", || tf.dynamic_config().number_of_subscribers() > 0)?;
        Ok(Self { _node: node, _factories: (tf, sf), publisher, stats, encoder: TransitionEncoder::new(), actor_id, seq: 0, ack: InsertAck::default() })
    }

    fn refresh_ack(&mut self) -> Result<()> {
        if let Some(s) = receive_latest::<pb::ReplayStats>(&self.stats)? {
            let should_wait = s.rate_limiter.as_ref().is_some_and(|r| !r.can_insert);
            let row = s.actors.iter().find(|a| a.actor_id == self.actor_id);
            let (accepted, rejected) = row.map_or((self.ack.accepted, self.ack.rejected), |r| (r.inserted, r.rejected));
            if rejected > self.ack.rejected {
                // A rejected transition breaks the chain of frame references: send in full.
                self.encoder.reset();
            }
            self.ack = InsertAck { accepted, rejected, should_wait };
        }
        Ok(())
    }
}

impl TransitionSink for ShmTransitionSink {
    fn send(&mut self, transition: &Transition) -> Result<InsertAck> {
        self.refresh_ack()?;
        self.seq += 1;
        let req = pb::InsertRequest { seq: self.seq, transitions: vec![self.encoder.encode(transition)] };
        publish(&self.publisher, &req).context("publish transition (replay service gone or blocked?)")?;
        Ok(self.ack)
    }
}

type BatchResult = Result<Vec<Transition>, String>;

/// The learner's batch source: a polling thread keeps `depth` requests outstanding and
/// decodes the answers, so `sample` pops a ready batch.
pub struct ShmBatchSource {
    rx: std_mpsc::Receiver<BatchResult>,
    batch_size: Arc<AtomicUsize>,
    stop: Arc<AtomicBool>,
    thread: Option<std::thread::JoinHandle<()>>,
}

impl ShmBatchSource {
    pub fn connect(opts: &ShmOptions, depth: usize) -> Result<Self> {
        let (tx, rx) = std_mpsc::sync_channel(depth.max(1));
        let (ready_tx, ready_rx) = std_mpsc::channel();
        let batch_size = Arc::new(AtomicUsize::new(0));
        let stop = Arc::new(AtomicBool::new(false));
        let (o, bs, st) = (opts.clone(), batch_size.clone(), stop.clone());
        let thread = std::thread::Builder::new()
            .name("shm-batches".into())
            .spawn(move || {
                if let Err(e) = batch_loop(&o, depth.max(1), &bs, &st, &tx, &ready_tx) {
                    let _ = ready_tx.send(Err(e.to_string()));
                    let _ = tx.send(Err(e.to_string()));
                }
            })?;
        match ready_rx.recv_timeout(opts.timeout + Duration::from_secs(1)) {
            Ok(Ok(())) => {}
            Ok(Err(e)) => anyhow::bail!(e),
            Err(_) => anyhow::bail!("iceoryx2 batch source did not connect"),
        }
        Ok(Self { rx, batch_size, stop, thread: Some(thread) })
    }
}

fn batch_loop(
    o: &ShmOptions,
    depth: usize,
    batch_size: &AtomicUsize,
    stop: &AtomicBool,
    tx: &std_mpsc::SyncSender<BatchResult>,
    ready: &std_mpsc::Sender<Result<(), String>>,
) -> Result<()> {
    let node = node("learner-batches")?;
    let rf = open(&node, &o.run_id, Topic::SampleRequests, o.max_actors)?;
    let bf = open(&node, &o.run_id, Topic::Batches, o.max_actors)?;
    let requests = publisher(&rf, 64, o.timeout)?;
    let batches = subscriber(&bf)?;
    wait_until(o.timeout, "the replay service's sample subscriber", || rf.dynamic_config().number_of_subscribers() > 0)?;
    let _ = ready.send(Ok(()));
    // Request ids: this client's tag in the upper half, a counter in the lower.
    let tag = (std::process::id() as u64) << 32 ^ (Instant::now().elapsed().subsec_nanos() as u64) << 48;
    let mut next_id = 0u64;
    let mut outstanding: Vec<(u64, usize)> = Vec::new();
    let mut current = 0usize;
    while !stop.load(Ordering::Relaxed) {
        let want = batch_size.load(Ordering::Acquire);
        if want != current {
            current = want;
        }
        let mut idle = true;
        while current > 0 && outstanding.len() < depth {
            next_id += 1;
            let id = tag | (next_id & 0xFFFF_FFFF);
            publish(&requests, &pb::SampleRequest { batch_size: current as u32, timeout_ms: 0, request_id: id })?;
            outstanding.push((id, current));
        }
        while let Some(resp) = receive::<pb::SampleResponse>(&batches)? {
            let Some(pos) = outstanding.iter().position(|(id, _)| *id == resp.request_id) else { continue };
            let (_, size) = outstanding.swap_remove(pos);
            idle = false;
            if size != current {
                continue;
            }
            let result = if resp.error.is_empty() {
                wire::decode_batch(&resp.batch.unwrap_or_default()).map_err(|e| e.to_string())
            } else {
                Err(resp.error)
            };
            if tx.send(result).is_err() {
                return Ok(());
            }
        }
        if idle {
            std::thread::sleep(Duration::from_micros(50));
        }
    }
    Ok(())
}

impl BatchSource for ShmBatchSource {
    fn sample(&mut self, batch_size: usize) -> Result<Vec<Transition>> {
        self.batch_size.store(batch_size, Ordering::Release);
        loop {
            let batch = self.rx.recv().map_err(|_| anyhow!("iceoryx2 batch thread ended"))?.map_err(|e| anyhow!(e))?;
            if batch.len() == batch_size {
                return Ok(batch);
            }
        }
    }
}

impl Drop for ShmBatchSource {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        // Unblock a thread waiting on a full channel.
        while self.rx.try_recv().is_ok() {}
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

/// The learner's weights publisher: a thread owns the port and keeps its connections
/// fresh, so subscribers that join late receive the latest weights (history 1).
pub struct ShmWeightsPublisher {
    tx: Option<std_mpsc::Sender<pb::PolicyWeights>>,
    thread: Option<std::thread::JoinHandle<Result<()>>>,
}

impl ShmWeightsPublisher {
    pub fn connect(opts: &ShmOptions) -> Result<Self> {
        let (tx, rx) = std_mpsc::channel::<pb::PolicyWeights>();
        let o = opts.clone();
        let thread = std::thread::Builder::new().name("shm-weights".into()).spawn(move || -> Result<()> {
            let node = node("learner-weights")?;
            let wf = open(&node, &o.run_id, Topic::Weights, o.max_actors)?;
            let mut publisher_port: Option<BytesPublisher> = None;
            loop {
                match rx.recv_timeout(Duration::from_millis(10)) {
                    Ok(w) => {
                        let p = match publisher_port.take() {
                            Some(p) => p,
                            None => publisher(&wf, w.encoded_len(), o.timeout)?,
                        };
                        publish(&p, &w)?;
                        publisher_port = Some(p);
                    }
                    Err(std_mpsc::RecvTimeoutError::Timeout) => {}
                    Err(std_mpsc::RecvTimeoutError::Disconnected) => return Ok(()),
                }
                if let Some(p) = &publisher_port {
                    use iceoryx2::port::update_connections::UpdateConnections;
                    let _ = p.update_connections();
                }
            }
        })?;
        Ok(Self { tx: Some(tx), thread: Some(thread) })
    }
}

impl WeightsPublisher for ShmWeightsPublisher {
    fn publish(&mut self, weights: &PolicyWeights) -> Result<()> {
        let tx = self.tx.as_ref().context("publisher closed")?;
        if tx.send(wire::weights_to_proto(weights)).is_err() {
            let err = self.thread.take().map(|t| t.join());
            anyhow::bail!("weights thread ended: {err:?}");
        }
        Ok(())
    }
}

impl Drop for ShmWeightsPublisher {
    fn drop(&mut self) {
        self.tx = None;
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

/// An actor's weights subscriber (non-blocking: drains to the newest version).
pub struct ShmWeightsSubscriber {
    _node: Node<Svc>,
    _factory: PubSubFactory<Svc, [u8], ()>,
    sub: BytesSubscriber,
    returned: u64,
}

impl ShmWeightsSubscriber {
    pub fn connect(opts: &ShmOptions, actor_id: u32) -> Result<Self> {
        let node = node(&format!("actor-{actor_id}-weights"))?;
        let factory = open(&node, &opts.run_id, Topic::Weights, opts.max_actors)?;
        let sub = subscriber(&factory)?;
        Ok(Self { _node: node, _factory: factory, sub, returned: 0 })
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
