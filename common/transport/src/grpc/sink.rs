//! The actor's insert stream: batching, acknowledgements, resend on MISSING_FRAMES or reconnect.

use super::*;
use crate::{stopping, Stopped, STOP_POLL};
use prost::Message;

#[derive(Default)]
struct SinkShared {
    accepted: AtomicU64,
    rejected: AtomicU64,
    should_wait: AtomicBool,
    /// Transitions handed to the stream and not acknowledged yet.
    pending: AtomicU64,
    last_error: Mutex<Option<String>>,
}

/// The actor's end of the insert stream. `send` encodes (with frame de-duplication) and
/// queues; a background task batches, streams, resends on MISSING_FRAMES or reconnect.
pub struct GrpcTransitionSink {
    rt: Runtime,
    tx: Option<mpsc::Sender<(Transition, pb::Transition)>>,
    encoder: TransitionEncoder,
    shared: Arc<SinkShared>,
    task: Option<tokio::task::JoinHandle<()>>,
    stop: Option<Arc<AtomicBool>>,
}

impl GrpcTransitionSink {
    pub fn connect(endpoint: &str) -> Result<Self> {
        Self::connect_with(endpoint, &crate::auth::client_defaults()?)
    }

    pub fn connect_with(endpoint: &str, opts: &ClientOptions) -> Result<Self> {
        let rt = runtime("grpc-sink")?;
        let ch = {
            let _g = rt.enter();
            auth_channel(endpoint, opts)?
        };
        let (tx, rx) = mpsc::channel(INSERT_WINDOW);
        let shared = Arc::new(SinkShared::default());
        let task = Some(rt.spawn(reconnect::keep_streaming(InsertSession::new(
            ch,
            rx,
            shared.clone(),
        ))));
        Ok(Self {
            rt,
            tx: Some(tx),
            encoder: TransitionEncoder::new(),
            shared,
            task,
            stop: None,
        })
    }

    fn ack(&self) -> InsertAck {
        InsertAck {
            accepted: self.shared.accepted.load(Ordering::Relaxed),
            rejected: self.shared.rejected.load(Ordering::Relaxed),
            should_wait: self.shared.should_wait.load(Ordering::Relaxed),
        }
    }

    /// Waits until every queued transition is acknowledged (or `timeout` passes).
    pub fn flush(&mut self, timeout: Duration) -> Result<InsertAck> {
        let start = Instant::now();
        while self.shared.pending.load(Ordering::Acquire) > 0 {
            if self.tx.as_ref().is_none_or(|tx| tx.is_closed()) {
                anyhow::bail!("flush: {}", self.stream_ended());
            }
            if start.elapsed() > timeout {
                let err = self
                    .shared
                    .last_error
                    .lock()
                    .unwrap()
                    .clone()
                    .unwrap_or_default();
                anyhow::bail!(
                    "flush: {} transitions unacknowledged after {timeout:?} {err}",
                    self.shared.pending.load(Ordering::Acquire)
                );
            }
            std::thread::sleep(Duration::from_millis(1));
        }
        Ok(self.ack())
    }

    /// Transitions queued or in flight and not acknowledged yet.
    pub fn pending(&self) -> u64 {
        self.shared.pending.load(Ordering::Acquire)
    }

    fn stream_ended(&self) -> String {
        match self.last_error() {
            Some(e) => format!("insert stream ended: {e}"),
            None => "insert stream ended".into(),
        }
    }

    /// The last rejection or stream error reported by the service.
    pub fn last_error(&self) -> Option<String> {
        self.shared.last_error.lock().unwrap().clone()
    }
}

impl TransitionSink for GrpcTransitionSink {
    fn send(&mut self, transition: &Transition) -> Result<InsertAck> {
        let msg = self.encoder.encode(transition);
        let tx = self.tx.as_ref().context("sink closed")?;
        // Counted before the background task can acknowledge it.
        self.shared.pending.fetch_add(1, Ordering::AcqRel);
        let unsent = |sink: &Self| sink.shared.pending.fetch_sub(1, Ordering::AcqRel);
        let item = match tx.try_send((transition.clone(), msg)) {
            Ok(()) => None,
            Err(mpsc::error::TrySendError::Full(item)) => Some(item),
            Err(mpsc::error::TrySendError::Closed(_)) => {
                unsent(self);
                anyhow::bail!("{}", self.stream_ended())
            }
        };
        // A full window (the rate limiter holds acknowledgements back): wait for room, and
        // give up within STOP_POLL once the stop flag is set.
        if let Some(item) = item {
            loop {
                let room = self
                    .rt
                    .block_on(async { tokio::time::timeout(STOP_POLL, tx.reserve()).await });
                match room {
                    Ok(Ok(permit)) => {
                        permit.send(item);
                        break;
                    }
                    Ok(Err(_)) => {
                        unsent(self);
                        anyhow::bail!("{}", self.stream_ended())
                    }
                    Err(_) if stopping(&self.stop) => {
                        unsent(self);
                        return Err(anyhow::Error::new(Stopped)
                            .context("stopping: the transition was not sent"));
                    }
                    Err(_) => {}
                }
            }
        }
        Ok(self.ack())
    }

    fn set_stop(&mut self, stop: Arc<AtomicBool>) {
        self.stop = Some(stop);
    }
}

impl Drop for GrpcTransitionSink {
    fn drop(&mut self) {
        // Stopping: acknowledgements the rate limiter holds back are not waited for long.
        let wait = match stopping(&self.stop) {
            true => Duration::from_millis(500),
            false => Duration::from_secs(5),
        };
        let _ = self.flush(wait);
        // Closing the queue ends the stream cleanly once everything is acknowledged.
        self.tx = None;
        if let Some(task) = self.task.take() {
            let _ = self
                .rt
                .block_on(async { tokio::time::timeout(Duration::from_secs(2), task).await });
        }
    }
}

type Queued = (Transition, pb::Transition);

/// The insert stream's state across reconnects: what the actor queued, what travels
/// unacknowledged (resent in full on the next connection) and what must go again.
struct InsertSession {
    client: pb::replay_client::ReplayClient<AuthChannel>,
    rx: mpsc::Receiver<Queued>,
    shared: Arc<SinkShared>,
    in_flight: BTreeMap<u64, Vec<Queued>>,
    resend: Vec<Queued>,
    seq: u64,
    /// The actor's side is gone: finish once everything is acknowledged.
    closed: bool,
}

impl InsertSession {
    fn new(ch: AuthChannel, rx: mpsc::Receiver<Queued>, shared: Arc<SinkShared>) -> Self {
        Self {
            client: replay_client(ch),
            rx,
            shared,
            in_flight: BTreeMap::new(),
            resend: Vec::new(),
            seq: 0,
            closed: false,
        }
    }
}

/// How many of `queued` (at least one) the next request carries: at most `MAX_PER_REQUEST`,
/// and no more than `MAX_REQUEST_BYTES` unless the first alone is larger.
fn fitting<'a>(queued: impl Iterator<Item = &'a pb::Transition>) -> usize {
    let mut bytes = 0;
    let n = queued
        .take(MAX_PER_REQUEST)
        .take_while(|m| {
            bytes += m.encoded_len();
            bytes <= MAX_REQUEST_BYTES
        })
        .count();
    n.max(1)
}

/// One request of `items`, numbered and kept in flight until acknowledged.
fn request(
    seq: &mut u64,
    in_flight: &mut BTreeMap<u64, Vec<Queued>>,
    items: Vec<Queued>,
) -> pb::InsertRequest {
    *seq += 1;
    let req = pb::InsertRequest {
        seq: *seq,
        transitions: items.iter().map(|(_, m)| m.clone()).collect(),
    };
    in_flight.insert(*seq, items);
    req
}

impl reconnect::Session for InsertSession {
    async fn run(&mut self) -> Ended {
        let Self {
            client,
            rx,
            shared,
            in_flight,
            resend,
            seq,
            closed,
        } = self;
        // Everything unacknowledged travels again, in full, on the new stream.
        for (_, items) in std::mem::take(in_flight) {
            resend.extend(items.into_iter().map(|(t, _)| {
                let full = wire::encode_transition(&t, false);
                (t, full)
            }));
        }
        if *closed && resend.is_empty() {
            return Ended::Finished;
        }
        let (req_tx, req_rx) = mpsc::channel::<pb::InsertRequest>(16);
        let mut responses = match client.insert(ReceiverStream::new(req_rx)).await {
            Ok(r) => r.into_inner(),
            Err(e) if fatal(&e) => {
                // A wrong or missing token: retrying cannot help.
                tracing::error!("insert stream refused: {}", e.message());
                *shared.last_error.lock().unwrap() = Some(e.to_string());
                return Ended::Finished;
            }
            Err(e) => {
                *shared.last_error.lock().unwrap() = Some(e.to_string());
                tracing::debug!("insert stream: {e}; retrying");
                return Ended::Failed;
            }
        };
        let mut window_items = 0usize;
        let mut progressed = false;
        loop {
            let want_more = !*closed && window_items < INSERT_WINDOW;
            if !resend.is_empty() && window_items < INSERT_WINDOW {
                let n = fitting(resend.iter().map(|(_, m)| m));
                let items: Vec<Queued> = resend.drain(..n).collect();
                window_items += items.len();
                if req_tx.send(request(seq, in_flight, items)).await.is_err() {
                    break;
                }
                continue;
            }
            tokio::select! {
                item = rx.recv(), if want_more => match item {
                    None => { *closed = true; if in_flight.is_empty() { return Ended::Finished; } }
                    Some(first) => {
                        let mut bytes = first.1.encoded_len();
                        let mut items = vec![first];
                        while items.len() < MAX_PER_REQUEST {
                            let Ok(next) = rx.try_recv() else { break };
                            bytes += next.1.encoded_len();
                            if bytes > MAX_REQUEST_BYTES {
                                resend.push(next); // first in the next request
                                break;
                            }
                            items.push(next);
                        }
                        window_items += items.len();
                        if req_tx.send(request(seq, in_flight, items)).await.is_err() { break; }
                    }
                },
                resp = responses.message() => match resp {
                    Ok(Some(r)) => {
                        progressed = true;
                        shared.accepted.store(r.accepted, Ordering::Relaxed);
                        shared.rejected.store(r.rejected, Ordering::Relaxed);
                        shared.should_wait.store(r.should_wait, Ordering::Relaxed);
                        let Some(items) = in_flight.remove(&r.seq) else { continue };
                        window_items -= items.len();
                        let mut done = items.len() as u64;
                        for rej in &r.rejections {
                            let Some((t, _)) = items.get(rej.index as usize) else { continue };
                            if rej.reason == RejectReason::MissingFrames as i32 {
                                resend.push((t.clone(), wire::encode_transition(t, false)));
                                done -= 1;
                            } else {
                                tracing::warn!("replay rejected transition (actor {} episode {} step {}): {}", t.actor_id, t.episode_id, t.step, rej.message);
                                *shared.last_error.lock().unwrap() = Some(rej.message.clone());
                            }
                        }
                        shared.pending.fetch_sub(done, Ordering::AcqRel);
                        if *closed && in_flight.is_empty() && resend.is_empty() { return Ended::Finished; }
                    }
                    Ok(None) => break,
                    Err(status) => {
                        tracing::warn!("insert stream ended: {status}");
                        *shared.last_error.lock().unwrap() = Some(status.to_string());
                        break;
                    }
                },
            }
        }
        Ended::broke(progressed)
    }
}
